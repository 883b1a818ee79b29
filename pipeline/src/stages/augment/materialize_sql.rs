//! Materializing counterfactual windows in one SQL query (docs/METHOD.md section 4 and
//! section 11), so that the whole augment stage can run on a Ballista cluster.
//!
//! The query reads `transitions` and `swap_plan` and gives the rows of [`super::materialize`]
//! (the Arrow path) without the exact replay:
//! 1. `steps`: `0 .. kappa`; `windows`: the plan's windows (episode, t, copy), numbered in plan
//!    order (`ROW_NUMBER`), which are the output window ids; `window_steps` and `swap_steps`:
//!    windows and swaps expanded to their steps, with the row each step reads (`t + step`,
//!    `donor_t + step`) as a column. Joins are on columns only: DataFusion 55 dropped a join
//!    condition `d.t = p.donor_t + s.step` over a cross join's columns (every donor step matched).
//! 2. `provenance`: per window and step, the swapped entities (spec order), their donor
//!    episodes and donor steps (`array_agg ... ORDER BY`).
//! 3. `donor_j`, one per object entity: the donor transition of every swap of entity `j`.
//! 4. `spliced`: every window step's base transition, each state column rebuilt as
//!    `array_concat` of `array_slice`s: entity `j`'s slice from `donor_j` where `j` is swapped
//!    (`COALESCE` over the left join), the rest from the base.
//! 5. the result: goals recomputed from the spliced observations (the goal slices) and the
//!    sparse reward from the next achieved goal and the desired goal, in f64 as
//!    `EnvSpec::reward` computes it; sorted by window and step.
//!
//! Only built-in functions are used. List results are cast back to the table's fixed-size list
//! types as the batches arrive.

use super::AugmentError;
use super::materialize::MaterializeJob;
use crate::data::cluster::SqlEngine;
use crate::data::table::TableWriter;
use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{DataType, Schema, SchemaRef, UInt32Type};
use caiac_schemas::EnvSpec;
use caiac_schemas::env::Slice;
use caiac_schemas::transitions as tcols;
use std::path::PathBuf;

/// Quotes an identifier (`window` and `copy` are SQL keywords).
fn q(name: &str) -> String {
    format!("\"{name}\"")
}

/// `array_concat` of the pieces (or the one piece).
fn concat(pieces: Vec<String>) -> String {
    if pieces.len() == 1 {
        pieces.into_iter().next().expect("one piece")
    } else {
        format!("array_concat({})", pieces.join(", "))
    }
}

/// The spliced state column `col` (width `width`): entity `j`'s slice from `donor_j` when it is
/// swapped, every other dim from the base row `b`.
fn spliced_column(col: &str, width: usize, slices: &[Slice]) -> String {
    let mut cuts: Vec<usize> = vec![0, width];
    for s in slices {
        cuts.extend([s.start, s.end]);
    }
    cuts.sort_unstable();
    cuts.dedup();
    // Segments with their owner (None: the base), adjacent base segments merged.
    let mut segments: Vec<(usize, usize, Option<usize>)> = Vec::new();
    for w in cuts.windows(2) {
        let (a, b) = (w[0], w[1]);
        let owner = slices.iter().position(|s| s.start <= a && b <= s.end);
        match segments.last_mut() {
            Some(last) if last.2.is_none() && owner.is_none() => last.1 = b,
            _ => segments.push((a, b, owner)),
        }
    }
    let pieces = segments
        .into_iter()
        .map(|(a, b, owner)| {
            let src = match owner {
                Some(j) => format!("COALESCE(d{j}.{c}, b.{c})", c = q(col)),
                None => format!("b.{}", q(col)),
            };
            format!("array_slice({src}, {}, {b})", a + 1)
        })
        .collect();
    concat(pieces)
}

/// The achieved goal of the (spliced) observation column `obs`: its goal slices, concatenated.
fn goal_of(spec: &EnvSpec, obs: &str) -> String {
    let goal = spec.goal.as_ref().expect("a goal");
    concat(goal.achieved.iter().map(|s| format!("array_slice({}, {}, {})", q(obs), s.start + 1, s.end)).collect())
}

/// The sparse reward of the next achieved goal against the desired goal (`EnvSpec::reward`):
/// 0 when every part is within the threshold (Euclidean, in f64), else -1.
fn reward_of(spec: &EnvSpec, next_obs: &str) -> Option<String> {
    let r = spec.reward.as_ref()?;
    let goal = spec.goal.as_ref()?;
    let obs_dims: Vec<usize> = goal.achieved.iter().flat_map(|s| s.range()).collect();
    let parts: Vec<String> = obs_dims
        .chunks(r.part_dim)
        .enumerate()
        .map(|(p, dims)| {
            let squares: Vec<String> = dims
                .iter()
                .enumerate()
                .map(|(i, &o)| {
                    let g = p * r.part_dim + i + 1;
                    let a = format!("arrow_cast(array_element({}, {}), 'Float64')", q(next_obs), o + 1);
                    let d = format!("arrow_cast(array_element({}, {g}), 'Float64')", q(tcols::DESIRED_GOAL));
                    format!("(({a} - {d}) * ({a} - {d}))")
                })
                .collect();
            format!("sqrt({}) <= {:?}", squares.join(" + "), r.threshold)
        })
        .collect();
    Some(format!("arrow_cast(CASE WHEN {} THEN 0.0 ELSE -1.0 END, 'Float32')", parts.join(" AND ")))
}

/// The counterfactual query over `transitions` (schema `input`) and `swap_plan`: the state
/// columns `columns` (name, entity slices in spec object order) are spliced, windows are
/// `window` steps long. The common table expressions of the module doc, in order.
pub fn counterfactuals_sql(
    spec: &EnvSpec,
    input: &Schema,
    columns: &[(&'static str, Vec<Slice>)],
    window: u32,
) -> Result<String, AugmentError> {
    let objects: Vec<String> = spec.objects().map(|e| e.name.clone()).collect();
    let mut sql = windows_sql(&objects, window);
    let state_names: Vec<&str> = columns.iter().map(|(c, _)| *c).collect();
    sql.push_str(&donors_sql(&objects, &state_names));
    sql.push_str(&spliced_sql(input, columns, objects.len())?);
    sql.push_str(&result_sql(spec, input));
    Ok(sql)
}

/// A SQL string literal.
fn literal(s: &str) -> String {
    format!("'{}'", s.replace('\'', "''"))
}

/// Step 1 and 2: `steps`, `windows`, `window_steps`, `swap_steps` and `provenance`, with the
/// swapped entities ordered by their index among the spec's `objects`. The small `steps` is the
/// left side of each cross join: a cross join collects its left side and keeps its right
/// side's partitions (as in the swap plan's draws, `plan::draws_sql`).
fn windows_sql(objects: &[String], window: u32) -> String {
    let entity_id = format!(
        "CASE p.entity {} END",
        objects.iter().enumerate().map(|(j, n)| format!("WHEN {} THEN {j}", literal(n))).collect::<Vec<_>>().join(" ")
    );
    let steps = (0..window).map(|s| format!("({s})")).collect::<Vec<_>>().join(", ");
    format!(
        "WITH steps AS (SELECT arrow_cast(column1, 'UInt32') AS step FROM (VALUES {steps})),
windows AS (
  SELECT episode, t, {copy}, arrow_cast(ROW_NUMBER() OVER (ORDER BY episode, t, {copy}) - 1, 'UInt64') AS {window}
  FROM (SELECT DISTINCT episode, t, {copy} FROM swap_plan)
),
window_steps AS (
  SELECT w.episode, w.t, w.{copy}, w.{window}, s.step, w.t + s.step AS row_t FROM steps s CROSS JOIN windows w
),
swap_steps AS (
  SELECT p.episode, p.t, p.{copy}, arrow_cast(p.entity, 'Utf8') AS entity, p.donor_episode, s.step,
    p.donor_t + s.step AS donor_row_t
  FROM steps s CROSS JOIN swap_plan p
),
provenance AS (
  SELECT p.episode, p.t, p.{copy}, p.step,
    array_agg(p.entity ORDER BY {entity_id}) AS swapped_entities,
    array_agg(p.donor_episode ORDER BY {entity_id}) AS donor_episodes,
    array_agg(p.donor_row_t ORDER BY {entity_id}) AS donor_ts
  FROM swap_steps p
  GROUP BY p.episode, p.t, p.{copy}, p.step
)",
        copy = q("copy"),
        window = q("window"),
    )
}

/// Step 3: `donor_j` per object entity `j`, the state columns `state_names` of the donor
/// transition of every swap step of entity `j`.
fn donors_sql(objects: &[String], state_names: &[&str]) -> String {
    let donor_cols = state_names.iter().map(|c| format!("d.{}", q(c))).collect::<Vec<_>>().join(", ");
    let mut sql = String::new();
    for (j, name) in objects.iter().enumerate() {
        sql.push_str(&format!(
            ",
donor_{j} AS (
  SELECT p.episode, p.t, p.{copy}, p.step, {donor_cols}
  FROM swap_steps p
  JOIN transitions d ON d.episode = p.donor_episode AND d.t = p.donor_row_t
  WHERE p.entity = {name}
)",
            copy = q("copy"),
            name = literal(name),
        ));
    }
    sql
}

/// The width of the fixed-size state column `name` of the transitions schema `input`.
fn column_width(input: &Schema, name: &str) -> Result<usize, AugmentError> {
    match input.field_with_name(name).map(|f| f.data_type().clone()) {
        Ok(DataType::FixedSizeList(_, n)) => Ok(n as usize),
        _ => crate::bail!(
            AugmentError::Config,
            "the transitions table's `{name}` column is not a fixed-size list; the SQL materialization splices only fixed-size state columns"
        ),
    }
}

/// Step 4: `spliced`, every transitions column of every window step with the state columns
/// `columns` spliced from the `n_objects` donor tables, and the provenance columns.
fn spliced_sql(
    input: &Schema,
    columns: &[(&'static str, Vec<Slice>)],
    n_objects: usize,
) -> Result<String, AugmentError> {
    let mut select = Vec::new();
    for field in input.fields() {
        let name = field.name().as_str();
        match columns.iter().find(|(c, _)| *c == name) {
            Some((c, slices)) => {
                select.push(format!("{} AS {}", spliced_column(c, column_width(input, c)?, slices), q(c)))
            }
            None => select.push(format!("b.{}", q(name))),
        }
    }
    Ok(format!(
        ",
spliced AS (
  SELECT {cols},
    w.{window} AS cf_window, w.step AS cf_step, w.{copy} AS cf_copy,
    pv.swapped_entities AS cf_entities, pv.donor_episodes AS cf_donor_episodes, pv.donor_ts AS cf_donor_ts
  FROM window_steps w
  JOIN transitions b ON b.episode = w.episode AND b.t = w.row_t
  JOIN provenance pv ON pv.episode = w.episode AND pv.t = w.t AND pv.{copy} = w.{copy} AND pv.step = w.step
{joins}
)",
        cols = select.join(",\n    "),
        window = q("window"),
        copy = q("copy"),
        joins = (0..n_objects)
            .map(|j| format!(
                "  LEFT JOIN donor_{j} d{j} ON d{j}.episode = w.episode AND d{j}.t = w.t AND d{j}.{copy} = w.{copy} AND d{j}.step = w.step",
                copy = q("copy")
            ))
            .collect::<Vec<_>>()
            .join("\n"),
    ))
}

/// Step 5: the result, goals and the reward recomputed from the spliced observations, the
/// provenance columns under the table's names, sorted by window and step.
fn result_sql(spec: &EnvSpec, input: &Schema) -> String {
    let has_goal = input.field_with_name(tcols::ACHIEVED_GOAL).is_ok() && spec.goal.is_some();
    let mut out = Vec::new();
    for field in input.fields() {
        let name = field.name().as_str();
        let expr = match name {
            tcols::ACHIEVED_GOAL if has_goal => goal_of(spec, tcols::OBS),
            tcols::NEXT_ACHIEVED_GOAL if has_goal => goal_of(spec, tcols::NEXT_OBS),
            tcols::REWARD if has_goal => reward_of(spec, tcols::NEXT_OBS).unwrap_or_else(|| q(name)),
            _ => q(name),
        };
        out.push(format!("{expr} AS {}", q(name)));
    }
    for (from, to) in [
        ("cf_window", "window"),
        ("cf_step", "step"),
        ("cf_copy", "copy"),
        ("cf_entities", "swapped_entities"),
        ("cf_donor_episodes", "donor_episode"),
        ("cf_donor_ts", "donor_t"),
    ] {
        out.push(format!("{from} AS {}", q(to)));
    }
    format!("\nSELECT {} FROM spliced ORDER BY cf_window, cf_step", out.join(",\n  "))
}

/// What the SQL materialization wrote.
#[derive(Debug, Default)]
pub struct SqlMaterializeStats {
    pub windows: u64,
    pub rows: u64,
    pub swapped_entity_windows: u64,
    /// Seconds spent writing the table in this process (the rest of the wall time is the
    /// query, here or on the cluster).
    pub write_seconds: f64,
}

/// Runs [`counterfactuals_sql`] on `engine` over the transitions table of `job` (schema
/// `input`) and its swap plan, and writes its rows as the job's counterfactual table (its
/// schema: [`super::materialize::counterfactual_schema`] without replay columns).
pub fn materialize_sql(
    job: &MaterializeJob,
    engine: &SqlEngine,
    input: &Schema,
    memory_limit: usize,
) -> Result<SqlMaterializeStats, AugmentError> {
    let has_sim = input.field_with_name(tcols::QPOS).is_ok();
    let columns = super::materialize::state_columns(job.spec, has_sim)?;
    let sql = counterfactuals_sql(job.spec, input, &columns, job.window)?;
    let (engine, data, plan_dir, out): (SqlEngine, PathBuf, PathBuf, PathBuf) =
        (engine.clone(), job.data.to_path_buf(), job.plan_dir.to_path_buf(), job.out.to_path_buf());
    let (schema, options) = (job.schema.clone(), job.options);
    crate::data::sql::block_on_engine(&engine.clone(), async move {
        use futures::StreamExt;
        let ctx = crate::data::sql::open_session(&engine, memory_limit).await?;
        crate::data::sql::register(&ctx, "transitions", &data).await?;
        crate::data::sql::register(&ctx, "swap_plan", &plan_dir).await?;
        let mut stream = ctx.sql(&sql).await?.execute_stream().await?;
        let mut writer = TableWriter::create(&out, super::COUNTERFACTUALS, schema.clone(), options)?;
        let mut stats = SqlMaterializeStats::default();
        while let Some(batch) = stream.next().await {
            let batch = conform(&batch?, &schema)?;
            let steps = batch.column_by_name("step").expect("step column").as_primitive::<UInt32Type>();
            let entities = batch.column_by_name("swapped_entities").expect("provenance").as_list::<i32>();
            for r in (0..batch.num_rows()).filter(|&r| steps.value(r) == 0) {
                stats.windows += 1;
                stats.swapped_entity_windows += entities.value_length(r) as u64;
            }
            stats.rows += batch.num_rows() as u64;
            let clock = std::time::Instant::now();
            writer.write_episodes(&batch)?;
            stats.write_seconds += clock.elapsed().as_secs_f64();
        }
        writer.set_stat("windows", stats.windows.into());
        writer.set_stat("swapped_entity_windows", stats.swapped_entity_windows.into());
        let clock = std::time::Instant::now();
        writer.finish()?;
        stats.write_seconds += clock.elapsed().as_secs_f64();
        Ok::<_, AugmentError>(stats)
    })
    .map_err(AugmentError::runtime)?
}

/// The query's batch with each column cast to the table's type (variable lists back to the
/// fixed-size lists, item fields and nullability as the table has them).
fn conform(batch: &RecordBatch, schema: &SchemaRef) -> Result<RecordBatch, arrow::error::ArrowError> {
    let mut cols = Vec::with_capacity(schema.fields().len());
    for (field, col) in schema.fields().iter().zip(batch.columns()) {
        cols.push(if col.data_type() == field.data_type() {
            col.clone()
        } else {
            arrow::compute::cast(col, field.data_type())?
        });
    }
    RecordBatch::try_new(schema.clone(), cols)
}
