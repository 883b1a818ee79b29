//! The swap plan in SQL (docs/METHOD.md section 4), run by DataFusion.
//!
//! Only built-in functions, window functions and equi-joins are used, so the same query runs
//! unchanged on a distributed DataFusion engine (Ballista). The steps, each a CTE named after
//! the quantity it computes:
//!
//! 1. `flags`: `controlled_j(t)` per (episode, t, object entity).
//! 2. `stepwise`: `U_j(t) = not controlled_j(t) and not controlled_j(t+1)` (with `LEAD`; the
//!    last transition of an episode has no `t+1` in the table and is not uncontrollable).
//! 3. `uncontrollable`: `U_j(t:t+K)`, the K-step windows fully inside the episode where every
//!    step is uncontrollable (a `ROWS` window sum).
//! 4. `pool`: the donor pool per entity, numbered `slot = 0..pool_size`.
//! 5. `base`: the base windows, every R steps, fully inside the episode.
//! 6. `candidates`: base window x copy x entity uncontrollable over the base window, kept with
//!    probability P (a seeded hash).
//! 7. `draws`: a donor slot drawn uniformly from the entity's pool *other than the base window
//!    itself*: `slot = (own_slot + 1 + h mod (pool_size - 1)) mod pool_size`; an entity whose
//!    pool holds only the base window has no donor (`slot` is NULL) and stays unswapped.
//!    Each candidate gets `1 + redraws` draws (`draw = 0, 1, ...`, each its own hash): the
//!    first that does not make two objects interpenetrate is used (see `collisions`).
//! 8. the plan: `draws` equi-joined with `pool` on (entity, slot).
//!
//! The seeded hash ([`sql_mix`], mirrored by [`mix`]) uses only `|`, `&`, `-`, `*`, `%` and `>>`
//! on values below 2^47, so it never relies on integer overflow behaviour: xor is written as
//! `(a | b) - (a & b)`, and each round multiplies by the MINSTD constant modulo 2^31 - 1.

/// The multiplier and modulus of each mixing round (Park-Miller MINSTD).
const MUL: i64 = 48271;
const MODULUS: i64 = 2_147_483_647;
const MASK31: i64 = 0x7fff_ffff;

/// One mixing round: `((h xor (x mod 2^31)) * 48271) mod (2^31 - 1)`.
pub fn mix_round(h: i64, x: i64) -> i64 {
    let x = x & MASK31;
    (((h | x) - (h & x)) * MUL) % MODULUS
}

/// The seeded hash of a key tuple, as the SQL computes it: one round per key (a 64-bit key
/// contributes its low and high 31-bit halves), then two finishing rounds with `h >> 11`.
pub fn mix(seed: u64, tag: i64, keys: &[u64]) -> i64 {
    let mut h = mix_round(mix_round((seed & MASK31 as u64) as i64, (seed >> 31) as i64), tag);
    for &k in keys {
        h = mix_round(mix_round(h, k as i64 & MASK31), (k >> 31) as i64);
    }
    h = mix_round(h, h >> 11);
    mix_round(h, h >> 11)
}

/// SQL for the seeded hash of `keys` (column expressions, each a non-negative integer), as a
/// chain of nested subqueries over `from` so that each round refers to the previous one by
/// name. Returns a `SELECT *, ... AS {out}` query.
pub fn sql_mix(from: &str, out: &str, seed: u64, tag: i64, keys: &[&str]) -> String {
    let round = |h: &str, x: &str| {
        format!("(((({h}) | (({x}) & {MASK31})) - (({h}) & (({x}) & {MASK31}))) * {MUL}) % {MODULUS}")
    };
    let seed_lo = (seed & MASK31 as u64) as i64;
    let seed_hi = (seed >> 31) as i64;
    let h0 = round(&round(&seed_lo.to_string(), &seed_hi.to_string()), &tag.to_string());
    let mut sql = format!("SELECT *, CAST({h0} AS BIGINT) AS {out}_0 FROM ({from})");
    let mut n = 0;
    let step = |sql: String, n: &mut usize, x: &str| {
        let next = format!("SELECT *, {} AS {out}_{} FROM ({sql})", round(&format!("{out}_{n}"), x), *n + 1);
        *n += 1;
        next
    };
    for k in keys {
        let k64 = format!("CAST({k} AS BIGINT)");
        sql = step(sql, &mut n, &k64);
        sql = step(sql, &mut n, &format!("({k64} >> 31)"));
    }
    for _ in 0..2 {
        let prev = format!("{out}_{n}");
        sql = step(sql, &mut n, &format!("({prev} >> 11)"));
    }
    format!("SELECT *, {out}_{n} AS {out} FROM ({sql})")
}

/// Parameters of the swap plan.
#[derive(Debug, Clone)]
pub struct PlanParams {
    /// Window length kappa.
    pub window: u32,
    /// Base windows start every `stride` steps.
    pub stride: u32,
    /// Counterfactual copies per base window.
    pub copies: u32,
    /// Probability of swapping an uncontrollable entity.
    pub swap_prob: f64,
    pub seed: u64,
    /// `Some(theta)`: controlled = `cai_smoothed > theta`; `None`: the influence table's
    /// `controlled` column.
    pub threshold: Option<f64>,
    /// The object entities, in spec order (the agent is never swapped, so never listed).
    pub objects: Vec<String>,
    /// Extra donor draws per candidate, tried in order when a draw collides.
    pub redraws: u32,
    /// CoDA's component swap instead of CAIAC's per-entity swap ([`super::coda`]): the
    /// bits of the mask's tokens.
    pub components: Option<super::coda::ComponentBits>,
}

/// Resolution of the keep probability: `P` is compared as `h mod 10^6 < round(P 10^6)`.
const KEEP_SCALE: f64 = 1_000_000.0;

/// Which part of the plan one query computes. A large plan runs as several queries, one per
/// block of base episodes, so that each query's final sort stays small; the donor pool is then
/// written once, part by part ([`pool_part_sql`]), and read from a table (`pool_table`) by
/// every block.
#[derive(Debug, Clone, Default)]
pub struct Block {
    /// Read the pool (`episode`, `t`, `entity_id`, `slot`) from this table instead of
    /// computing it, with the pool sizes `pool_sizes`.
    pub pool_table: Option<String>,
    /// `(entity_id, pool_size)` of every entity with a non-empty pool, when `pool_table` is
    /// set: the row counts of the pool's parts (see [`pool_part_sql`]).
    pub pool_sizes: Vec<(usize, u64)>,
    /// Only base windows of episodes in this inclusive range.
    pub episodes: Option<(u64, u64)>,
}

/// `WITH` and the CTEs of steps 1-3 (`entities`, `copies`, `flags`, `stepwise`, `windowed`),
/// over table `influence`, restricted to the episodes `lo..=hi` when given.
fn windowed_ctes(p: &PlanParams, episodes: Option<(u64, u64)>) -> String {
    let entities = p
        .objects
        .iter()
        .enumerate()
        .map(|(i, n)| format!("('{}', {i})", n.replace('\'', "''")))
        .collect::<Vec<_>>()
        .join(", ");
    let copies = (0..p.copies).map(|c| format!("({c})")).collect::<Vec<_>>().join(", ");
    let controlled = match p.threshold {
        Some(theta) => format!("i.cai_smoothed > {theta:e}"),
        None => "i.controlled".to_string(),
    };
    format!(
        "WITH
entities AS (SELECT * FROM (VALUES {entities}) AS e(entity, entity_id)),
copies AS (SELECT * FROM (VALUES {copies}) AS c(copy)),
flags AS (
  SELECT i.episode, i.t, e.entity_id, {controlled} AS controlled
  FROM entities e JOIN influence i ON CAST(i.entity AS VARCHAR) = e.entity{in_range}
),
stepwise AS (
  SELECT episode, t, entity_id,
    CASE WHEN NOT controlled
          AND NOT COALESCE(LEAD(controlled) OVER (PARTITION BY episode, entity_id ORDER BY t), TRUE)
         THEN 1 ELSE 0 END AS u
  FROM flags
),
windowed AS (
  SELECT episode, t, entity_id,
    SUM(u) OVER (PARTITION BY episode, entity_id ORDER BY t ROWS BETWEEN CURRENT ROW AND {km1} FOLLOWING) AS n_u,
    COUNT(u) OVER (PARTITION BY episode, entity_id ORDER BY t ROWS BETWEEN CURRENT ROW AND {km1} FOLLOWING) AS n
  FROM stepwise
)",
        km1 = p.window - 1,
        in_range = episodes.map_or(String::new(), |(lo, hi)| format!("\n  WHERE i.episode BETWEEN {lo} AND {hi}")),
    )
}

/// Step 5, the base windows (`episode`, `t`) of table `transitions`: every R steps, fully
/// inside the episode, of the episodes `lo..=hi` when given.
pub(super) fn base_windows_sql(p: &PlanParams, episodes: Option<(u64, u64)>) -> String {
    format!(
        "SELECT episode, t FROM (
    SELECT episode, t, MAX(t) OVER (PARTITION BY episode) AS last_t FROM transitions{in_range}
  ) WHERE t % {stride} = 0 AND t + {k} <= last_t + 1",
        in_range = episodes.map_or(String::new(), |(lo, hi)| format!(" WHERE episode BETWEEN {lo} AND {hi}")),
        stride = p.stride,
        k = p.window
    )
}

/// The CTEs up to `draws` (see the module doc), over tables `transitions` and `influence`.
pub fn draws_sql(p: &PlanParams, block: &Block) -> String {
    // A block's base windows only look up their own pool rows: the lookup's hash table holds
    // the block's share of the pool, not all of it.
    let own_pool = block
        .episodes
        .map_or("pool".to_string(), |(lo, hi)| format!("(SELECT * FROM pool WHERE episode BETWEEN {lo} AND {hi})"));
    let keep_hash = sql_mix(
        &format!(
            "SELECT b.episode, b.t, c.copy, u.entity_id, u.slot AS own_slot, u.pool_size FROM copies c \
             CROSS JOIN (base b JOIN {own_pool} u ON u.episode = b.episode AND u.t = b.t)"
        ),
        "keep_h",
        p.seed,
        1,
        &["episode", "t", "copy", "entity_id"],
    );
    let keep_filter = if p.swap_prob >= 1.0 {
        "TRUE".to_string()
    } else {
        format!("keep_h % {} < {}", KEEP_SCALE as i64, (p.swap_prob * KEEP_SCALE).round() as i64)
    };
    // The few redraw numbers on the cross join's left: a cross join collects its left side into
    // one build and keeps its right side's partitions, so the candidates stream through it in
    // as many partitions as they have (with the candidates on the left, Ballista ran the whole
    // block's hashing in one task: docs/BENCHMARKS.md, "Beyond one machine").
    let draw_hash = sql_mix(
        "SELECT c.episode, c.t, c.copy, c.entity_id, c.own_slot, c.pool_size, r.draw FROM redraws r CROSS JOIN candidates c",
        "draw_h",
        p.seed,
        2,
        &["episode", "t", "copy", "entity_id", "draw"],
    );
    let redraws = (0..=p.redraws).map(|r| format!("(CAST({r} AS BIGINT))")).collect::<Vec<_>>().join(", ");
    format!(
        "{windowed},
{pool},
base AS (
  {base}
),
candidates AS (SELECT episode, t, copy, entity_id, own_slot, pool_size FROM ({keep_hash}) WHERE {keep_filter}),
redraws AS (SELECT * FROM (VALUES {redraws}) AS r(draw)),
draws AS (
  SELECT episode, t, copy, entity_id, pool_size, draw,
    CASE WHEN pool_size > 1 THEN (own_slot + 1 + draw_h % (pool_size - 1)) % pool_size END AS slot
  FROM ({draw_hash})
)",
        // A block with a pool table reads its pool from there and never uses `windowed`.
        windowed = windowed_ctes(p, None),
        pool = pool_cte(p, block),
        base = base_windows_sql(p, block.episodes),
    )
}

/// The `pool` CTE: computed from `windowed`, or read from the block's pool table.
fn pool_cte(p: &PlanParams, block: &Block) -> String {
    match &block.pool_table {
        Some(table) => {
            let sizes = if block.pool_sizes.is_empty() {
                "SELECT * FROM (VALUES (CAST(-1 AS BIGINT), CAST(0 AS BIGINT))) AS s(entity_id, pool_size)".to_string()
            } else {
                let rows = block.pool_sizes.iter().map(|(id, n)| format!("({id}, {n})")).collect::<Vec<_>>().join(", ");
                format!("SELECT * FROM (VALUES {rows}) AS s(entity_id, pool_size)")
            };
            format!(
                "pool AS (
  SELECT u.episode, u.t, u.entity_id, u.slot, s.pool_size
  FROM ({sizes}) s JOIN {table} u ON u.entity_id = s.entity_id
)"
            )
        }
        None => format!(
            "pool AS (
  SELECT episode, t, entity_id, {slot} AS slot,
    COUNT(*) OVER (PARTITION BY entity_id) AS pool_size
  FROM windowed WHERE n_u = {k} AND n = {k}
)",
            slot = SLOT,
            k = p.window
        ),
    }
}

/// A donor window's number in its entity's pool: 0, 1, ... in (episode, t) order.
const SLOT: &str = "CAST(ROW_NUMBER() OVER (PARTITION BY entity_id ORDER BY episode, t) AS BIGINT) - 1";

/// The donor pool rows (`episode`, `t`, `entity_id`, `slot`) of the base episodes `lo..=hi`
/// alone, to be written as one part of the pool table of a blocked plan. `offsets[j]` is the
/// number of entity `j`'s pool windows in earlier episodes, so the slots match the single
/// query's. Computing the pool block by block keeps each query's sorts at the size of a block:
/// as one query over a large table, the sorts' merges exhausted the memory pool. (The pool
/// sizes come from the written parts' row counts; `COUNT(*) OVER (PARTITION BY entity_id)`
/// would buffer each entity's whole pool.)
pub fn pool_part_sql(p: &PlanParams, episodes: (u64, u64), offsets: &[u64]) -> String {
    let offset = if offsets.iter().all(|&o| o == 0) {
        String::new()
    } else {
        let arms = offsets.iter().enumerate().map(|(j, o)| format!("WHEN {j} THEN {o}")).collect::<Vec<_>>().join(" ");
        format!(" + CASE entity_id {arms} ELSE 0 END")
    };
    format!(
        "{},
pool AS (SELECT episode, t, entity_id, {SLOT}{offset} AS slot FROM windowed WHERE n_u = {k} AND n = {k})
SELECT episode, t, entity_id, slot FROM pool",
        windowed_ctes(p, Some(episodes)),
        k = p.window
    )
}

/// The swap plan query: one row per (base window, copy, candidate entity, draw) with its donor
/// window, ordered by base episode, t, copy, entity and draw. A candidate without any donor has a
/// NULL donor (a LEFT JOIN), so the caller counts candidates, candidates without a donor and
/// pool sizes (`pool_size`) while streaming, without a second pass over the CTEs.
pub fn swap_plan_sql(p: &PlanParams, block: &Block) -> String {
    if let Some(bits) = &p.components {
        return super::coda::swap_plan_sql(p, bits);
    }
    format!(
        "{}
SELECT d.episode, d.t, d.copy, e.entity, u.episode AS donor_episode, u.t AS donor_t, d.entity_id, d.pool_size, d.draw
FROM entities e
JOIN draws d ON e.entity_id = d.entity_id
LEFT JOIN pool u ON u.entity_id = d.entity_id AND u.slot = d.slot
ORDER BY d.episode, d.t, d.copy, d.entity_id, d.draw",
        draws_sql(p, block)
    )
}

/// The number of base windows (every R steps, fully inside the episode), from the
/// transitions table alone.
pub fn base_count_sql(p: &PlanParams) -> String {
    format!("SELECT COUNT(*) AS base_windows FROM ({})", base_windows_sql(p, None))
}

/// Counts for the job summary, per entity: pool size, candidates, candidates without any
/// donor; and the number of base windows. A second pass over the CTEs: only needed for the
/// pool size of an entity that has no candidate at all (its pool then never reaches the plan).
pub fn counts_sql(p: &PlanParams) -> String {
    format!(
        "{},
pool_sizes AS (SELECT entity_id, MAX(pool_size) AS pool_size FROM pool GROUP BY entity_id),
drawn AS (
  SELECT entity_id, COUNT(*) AS candidates, SUM(CASE WHEN slot IS NULL THEN 1 ELSE 0 END) AS without_donor
  FROM draws WHERE draw = 0 GROUP BY entity_id
),
base_count AS (SELECT COUNT(*) AS base_windows FROM base)
SELECT e.entity, COALESCE(p.pool_size, 0) AS pool_size, COALESCE(d.candidates, 0) AS candidates,
  COALESCE(d.without_donor, 0) AS without_donor, b.base_windows
FROM entities e
LEFT JOIN pool_sizes p ON p.entity_id = e.entity_id
LEFT JOIN drawn d ON d.entity_id = e.entity_id
CROSS JOIN base_count b
ORDER BY e.entity_id",
        draws_sql(p, &Block::default())
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mix_stays_in_range_and_depends_on_every_key() {
        let base = mix(7, 2, &[10, 3, 0, 1]);
        assert!((0..MODULUS).contains(&base));
        for changed in [
            mix(8, 2, &[10, 3, 0, 1]),
            mix(7, 1, &[10, 3, 0, 1]),
            mix(7, 2, &[11, 3, 0, 1]),
            mix(7, 2, &[10, 4, 0, 1]),
            mix(7, 2, &[10, 3, 1, 1]),
            mix(7, 2, &[10, 3, 0, 0]),
            mix(7, 2, &[10 + (1 << 31), 3, 0, 1]),
        ] {
            assert_ne!(changed, base);
        }
    }

    /// Donor draws `h mod n` over consecutive keys are close to uniform and not serially
    /// correlated (a chi-square bound far above the expected value and a lag-1 check).
    #[test]
    fn mix_draws_are_uniform_over_consecutive_keys() {
        for n in [2i64, 7, 100] {
            let mut counts = vec![0f64; n as usize];
            let mut same_as_prev = 0;
            let mut prev = -1;
            let draws = 20_000;
            for t in 0..draws {
                let d = mix(1, 2, &[(t / 100) as u64, (t % 100) as u64, 0, 1]) % n;
                counts[d as usize] += 1.0;
                same_as_prev += (d == prev) as usize;
                prev = d;
            }
            let expected = draws as f64 / n as f64;
            let chi2: f64 = counts.iter().map(|c| (c - expected).powi(2) / expected).sum();
            // The chi-square statistic has mean n - 1; 3x plus a margin is far outside chance.
            assert!(chi2 < 3.0 * (n - 1) as f64 + 20.0, "n={n}: chi2 {chi2}");
            let lag = same_as_prev as f64 / draws as f64;
            assert!((lag - 1.0 / n as f64).abs() < 0.03, "n={n}: repeats {lag}");
        }
    }
}
