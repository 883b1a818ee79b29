//! CoDA's component swap plan in SQL (docs/METHOD.md section 12, "CoDA"), run by DataFusion
//! beside CAIAC's plan ([`super::plan`]), with the same hash, the same base windows and the
//! same output columns, so the materialization, the counts and the provenance are shared.
//!
//! A mask-scored influence table (`caiac score --scorer mask`) holds, per (episode, t,
//! entity), the bitmask `component` of the input tokens in the entity's weakly connected
//! component of the attention mask binarized at CoDA's threshold (the action is a token). The
//! steps, each a CTE:
//!
//! 1. `comps`: the distinct components per step that contain neither the action nor the
//!    agent: the sets CoDA may swap as a whole. (The reference may swap the agent too when
//!    the mask leaves it out of the action's component; our materializer swaps object
//!    entities only, so such components are left out; the report counts how often the agent
//!    is outside the action's component.)
//! 2. `avail`: set `S` is swappable over the window `t..t+K` when it is such a component at
//!    every step `t, ..., t+K` (the window's steps and the next one, as CAIAC's `U_j`):
//!    `COUNT(*) OVER (PARTITION BY episode, S ORDER BY t RANGE BETWEEN CURRENT ROW AND K
//!    FOLLOWING) = K + 1`.
//! 3. `pool`: the donor windows of each set, numbered `slot = 0..pool_size`.
//! 4. `base`, `candidates`: the base windows (as CAIAC's) x copy x set swappable over the base
//!    window, kept with probability P.
//! 5. `draws`: a donor window drawn uniformly from the set's pool other than the base window
//!    itself (CAIAC's slot formula). The reference draws a donor step uniformly from all
//!    steps and swaps only when the set is also a component there; drawing within the set's
//!    pool gives the same donor distribution for every swap made, and a swap for every
//!    candidate with a donor.
//! 6. the plan: one row per (base window, copy, entity of the set), every entity of a set
//!    with the set's donor.
//!
//! No collision redraws: CoDA's reference has no such test.

use super::plan::{PlanParams, base_windows_sql, sql_mix};
pub use crate::data::influence::ComponentBits;

/// The component swap plan query: the columns and order of [`super::plan::swap_plan_sql`]
/// (`episode, t, copy, entity, donor_episode, donor_t, entity_id, pool_size, draw`), one draw
/// per candidate (`draw = 0`).
pub fn swap_plan_sql(p: &PlanParams, bits: &ComponentBits) -> String {
    let entities = p
        .objects
        .iter()
        .zip(&bits.objects)
        .enumerate()
        .map(|(i, (n, b))| format!("('{}', {i}, CAST({b} AS BIGINT))", n.replace('\'', "''")))
        .collect::<Vec<_>>()
        .join(", ");
    let copies = (0..p.copies).map(|c| format!("({c})")).collect::<Vec<_>>().join(", ");
    let keep_hash = sql_mix(
        "SELECT b.episode, b.t, c.copy, u.component, u.slot AS own_slot, u.pool_size FROM copies c \
         CROSS JOIN (base b JOIN pool u ON u.episode = b.episode AND u.t = CAST(b.t AS BIGINT))",
        "keep_h",
        p.seed,
        11,
        &["episode", "t", "copy", "component"],
    );
    let keep_filter = if p.swap_prob >= 1.0 {
        "TRUE".to_string()
    } else {
        format!("keep_h % 1000000 < {}", (p.swap_prob * 1_000_000.0).round() as i64)
    };
    let draw_hash = sql_mix(
        "SELECT episode, t, copy, component, own_slot, pool_size FROM candidates",
        "draw_h",
        p.seed,
        12,
        &["episode", "t", "copy", "component"],
    );
    format!(
        "WITH
entities AS (SELECT * FROM (VALUES {entities}) AS e(entity, entity_id, bit)),
copies AS (SELECT * FROM (VALUES {copies}) AS c(copy)),
comps AS (
  SELECT DISTINCT episode, CAST(t AS BIGINT) AS t, CAST(component AS BIGINT) AS component FROM influence
  WHERE (CAST(component AS BIGINT) & {excluded}) = 0
),
avail AS (
  SELECT episode, t, component,
    COUNT(*) OVER (PARTITION BY episode, component ORDER BY t RANGE BETWEEN CURRENT ROW AND {k} FOLLOWING) AS n
  FROM comps
),
pool AS (
  SELECT episode, t, component,
    CAST(ROW_NUMBER() OVER (PARTITION BY component ORDER BY episode, t) AS BIGINT) - 1 AS slot,
    COUNT(*) OVER (PARTITION BY component) AS pool_size
  FROM avail WHERE n = {k1}
),
base AS (
  {base}
),
candidates AS (SELECT episode, t, copy, component, own_slot, pool_size FROM ({keep_hash}) WHERE {keep_filter}),
draws AS (
  SELECT episode, t, copy, component, pool_size,
    CASE WHEN pool_size > 1 THEN (own_slot + 1 + draw_h % (pool_size - 1)) % pool_size END AS slot
  FROM ({draw_hash})
),
members AS (
  SELECT d.episode, d.t, d.copy, d.component, d.pool_size, d.slot, e.entity, e.entity_id
  FROM draws d CROSS JOIN entities e WHERE (d.component & e.bit) <> 0
)
SELECT m.episode, m.t, m.copy, m.entity, u.episode AS donor_episode, u.t AS donor_t, m.entity_id, m.pool_size,
  CAST(0 AS BIGINT) AS draw
FROM members m
LEFT JOIN pool u ON u.component = m.component AND u.slot = m.slot
ORDER BY m.episode, m.t, m.copy, m.entity_id",
        excluded = bits.excluded,
        k = p.window,
        k1 = p.window + 1,
        base = base_windows_sql(p, None),
    )
}
