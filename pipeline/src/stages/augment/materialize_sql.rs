//! Materializing counterfactual windows in one SQL query (docs/METHOD.md section 4 and
//! section 11), so that the whole augment stage can run on a Ballista cluster.
//!
//! The query reads `transitions` and `swap_plan` and gives the rows of [`super::materialize`]
//! (the Arrow path) without the exact replay:
//! 1. `steps`: `0 .. kappa`; `windows`: the plan's windows (episode, t, copy), numbered in plan
//!    order (`ROW_NUMBER`), which are the output window ids, with per object `j` its donor
//!    episode and step (the plan's one row per swap pivoted with `MAX(CASE ...)`, NULL where `j`
//!    is not swapped); `window_steps`: every window expanded to its steps, with the rows each
//!    step reads (`t + step`, `donor_t_j + step`) as columns and the provenance lists (per
//!    object an empty or one-element list, concatenated in spec order). Joins are on columns
//!    only: DataFusion 55 dropped a join condition `d.t = p.donor_t + s.step` over a cross
//!    join's columns (every donor step matched).
//! 2. `requests`: per object `j` one left join with `transitions` cut to `j`'s slices before the
//!    join, so that only slices travel on (on a cluster, every join is a shuffle of both sides).
//! 3. `spliced`: each request's base transition, each state column rebuilt as `array_concat` of
//!    `array_slice`s: entity `j`'s slice from its donor where `j` is swapped (`COALESCE`), the
//!    rest from the base.
//! 4. the result: goals recomputed from the spliced observations (the goal slices) and the
//!    sparse reward from the next achieved goal and the desired goal, in f64 as
//!    `EnvSpec::reward` computes it; sorted by window and step.
//!
//! Only built-in functions are used. List results are cast back to the table's fixed-size list
//! types as the batches arrive.

use super::AugmentError;
use super::materialize::MaterializeJob;
use crate::data::cluster::SqlEngine;
use crate::data::table::{Manifest, Piece, TableWriter};
use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{DataType, Schema, SchemaRef, UInt32Type, UInt64Type};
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

/// The spliced state column `col` (width `width`) of the base row `b`: entity `j`'s slice from
/// its donor (`r.{col}_{j}`, NULL when `j` is not swapped), every other dim from the base.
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
            let base = format!("array_slice(b.{}, {}, {b})", q(col), a + 1);
            match owner {
                // The donor slice is the entity's whole slice; a segment is all of it (slices
                // of different entities do not overlap).
                Some(j) => format!("COALESCE(r.{}, {base})", q(&donor_column(col, j))),
                None => base,
            }
        })
        .collect();
    concat(pieces)
}

/// The column of the requests holding entity `j`'s donor slice of state column `col`.
fn donor_column(col: &str, j: usize) -> String {
    format!("donor_{col}_{j}")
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
    if objects.is_empty() {
        crate::bail!(
            AugmentError::Internal,
            "counterfactuals_sql needs an object entity (augment refuses a spec without one)"
        );
    }
    let mut sql = windows_sql(&objects, window);
    sql.push_str(&donors_sql(columns, objects.len()));
    sql.push_str(&spliced_sql(input, columns)?);
    sql.push_str(&result_sql(spec, input));
    Ok(sql)
}

/// A SQL string literal.
fn literal(s: &str) -> String {
    format!("'{}'", s.replace('\'', "''"))
}

/// Step 1: `steps`; `windows`, the plan's windows (episode, t, copy) numbered in plan order,
/// with per object `j` its donor episode and step (`donor_episode_j`, `donor_t_j`, NULL when
/// `j` is not swapped: the plan has one row per swap, pivoted with `MAX(CASE ...)`, which
/// DataFusion aggregates on typed arrays); `window_steps`, every window step with the rows it
/// reads (`row_t`, `donor_row_t_j`) and its provenance lists. The small `steps` is the left
/// side of the cross join: a cross join collects its left side and keeps its right side's
/// partitions (as in the swap plan's draws, `plan::draws_sql`).
fn windows_sql(objects: &[String], window: u32) -> String {
    let steps = (0..window).map(|s| format!("({s})")).collect::<Vec<_>>().join(", ");
    let mut pivot = Vec::new();
    let mut carried = Vec::new();
    for (j, name) in objects.iter().enumerate() {
        let is_j = format!("arrow_cast(entity, 'Utf8') = {}", literal(name));
        pivot.push(format!("MAX(CASE WHEN {is_j} THEN donor_episode END) AS donor_episode_{j}"));
        pivot.push(format!("MAX(CASE WHEN {is_j} THEN donor_t END) AS donor_t_{j}"));
        carried.push(format!("w.donor_episode_{j}, w.donor_t_{j} + s.step AS donor_row_t_{j}"));
    }
    // A provenance list in spec order: per object an empty or one-element list, concatenated.
    let list = |value: &dyn Fn(usize) -> String| {
        concat(
            (0..objects.len())
                .map(|j| {
                    format!(
                        "array_slice(make_array({}), 1, CASE WHEN w.donor_episode_{j} IS NULL THEN 0 ELSE 1 END)",
                        value(j)
                    )
                })
                .collect(),
        )
    };
    let entities = list(&|j| format!("arrow_cast({}, 'Utf8')", literal(&objects[j])));
    let donor_episodes = list(&|j| format!("w.donor_episode_{j}"));
    let donor_ts = list(&|j| format!("w.donor_t_{j} + s.step"));
    format!(
        "WITH steps AS (SELECT arrow_cast(column1, 'UInt32') AS step FROM (VALUES {steps})),
windows AS (
  SELECT *, arrow_cast(ROW_NUMBER() OVER (ORDER BY episode, t, {copy}) - 1, 'UInt64') AS {window}
  FROM (SELECT episode, t, {copy}, {pivot} FROM swap_plan GROUP BY episode, t, {copy})
),
window_steps AS (
  SELECT w.episode, w.t, w.{copy}, w.{window}, s.step, w.t + s.step AS row_t, {carried},
    {entities} AS swapped_entities,
    {donor_episodes} AS donor_episodes,
    {donor_ts} AS donor_ts
  FROM steps s CROSS JOIN windows w
)",
        copy = q("copy"),
        window = q("window"),
        pivot = pivot.join(", "),
        carried = carried.join(", "),
    )
}

/// Step 2: `requests`, every window step with, per object `j` and state column, the
/// donor's slice of `j` (`donor_{col}_{j}`, NULL when `j` is not swapped): one left join per
/// object with `transitions` cut to that object's slices before the join, so that only
/// slices travel (on a cluster each join is a shuffle of both sides).
fn donors_sql(columns: &[(&'static str, Vec<Slice>)], n_objects: usize) -> String {
    let mut select = vec!["w.*".to_string()];
    let mut joins = Vec::new();
    for j in 0..n_objects {
        let mut cut = vec!["episode".to_string(), "t".to_string()];
        for (c, slices) in columns {
            let s = slices[j];
            cut.push(format!("array_slice({}, {}, {}) AS {}", q(c), s.start + 1, s.end, q(&donor_column(c, j))));
            select.push(format!("d{j}.{}", q(&donor_column(c, j))));
        }
        joins.push(format!(
            "  LEFT JOIN (SELECT {cut} FROM transitions) d{j} ON d{j}.episode = w.donor_episode_{j} AND d{j}.t = w.donor_row_t_{j}",
            cut = cut.join(", ")
        ));
    }
    format!(
        ",
requests AS (
  SELECT {select}
  FROM window_steps w
{joins}
)",
        select = select.join(", "),
        joins = joins.join("\n"),
    )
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

/// Step 3: `spliced`, the base row of each request with every transitions column, the state
/// columns `columns` spliced.
fn spliced_sql(input: &Schema, columns: &[(&'static str, Vec<Slice>)]) -> Result<String, AugmentError> {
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
    r.{window} AS cf_window, r.step AS cf_step, r.{copy} AS cf_copy,
    r.swapped_entities AS cf_entities, r.donor_episodes AS cf_donor_episodes, r.donor_ts AS cf_donor_ts
  FROM requests r
  JOIN transitions b ON b.episode = r.episode AND b.t = r.row_t
)",
        cols = select.join(",\n    "),
        window = q("window"),
        copy = q("copy"),
    ))
}

/// Step 4: the result, goals and the reward recomputed from the spliced observations, the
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
        let writer = TableWriter::create(&out, super::COUNTERFACTUALS, schema.clone(), options)?;
        // The table's files are cut where a base file's windows end, as on the Arrow path.
        let mut segments = Segments { transitions: Manifest::load(&data)?, current: None };
        // A writer thread encodes each batch while the next is fetched and cast (on a cluster
        // the result arrives after the job, so the two are this stage's last serial part).
        // Dropping this future (a timeout) drops the sender: the thread then ends and its
        // unfinished writer removes what it wrote.
        let (tx, rx) = std::sync::mpsc::sync_channel::<Piece>(2);
        let writing = std::thread::spawn(move || writer.write_received(rx));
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
            if crate::data::sql::blocking(|| segments.send(&batch, &tx)).is_err() {
                // The writer stopped on an error: joining it reports that error.
                break;
            }
        }
        drop(tx);
        let (mut writer, seconds) =
            crate::data::sql::blocking(|| writing.join()).expect("the writer thread does not panic")?;
        stats.write_seconds = seconds;
        writer.set_stat("windows", stats.windows.into());
        writer.set_stat("swapped_entity_windows", stats.swapped_entity_windows.into());
        let clock = std::time::Instant::now();
        writer.finish()?;
        stats.write_seconds += clock.elapsed().as_secs_f64();
        Ok::<_, AugmentError>(stats)
    })
    .map_err(AugmentError::runtime)?
    .map_err(|e| match e {
        AugmentError::Sql(e) => AugmentError::MaterializeSql(e),
        e => e,
    })
}

/// The base files of the transitions table, and the one whose windows are being written.
struct Segments {
    transitions: Manifest,
    current: Option<usize>,
}

impl Segments {
    /// Sends `batch` (rows in window order, so in episode order) to the writer thread in
    /// pieces by base file, each new base file's segment started first.
    fn send(&mut self, batch: &RecordBatch, tx: &std::sync::mpsc::SyncSender<Piece>) -> Result<(), ()> {
        let episodes = batch.column_by_name(tcols::EPISODE).expect("episode column").as_primitive::<UInt64Type>();
        let mut start = 0;
        while start < batch.num_rows() {
            let e = episodes.value(start);
            // Every counterfactual's episode is a base episode, so one of the files holds it.
            let files = &self.transitions.files;
            let b = super::materialize::file_of(&self.transitions, e).unwrap_or(files.len());
            let last = files.get(b).map_or(u64::MAX, |f| f.last_episode);
            let end = start + episodes.values()[start..].partition_point(|&x| x <= last);
            if self.current != Some(b) {
                self.current = Some(b);
                tx.send(Piece::Segment(super::materialize::segment_name(b))).map_err(|_| ())?;
            }
            tx.send(Piece::Batch(batch.slice(start, end - start))).map_err(|_| ())?;
            start = end;
        }
        Ok(())
    }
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
