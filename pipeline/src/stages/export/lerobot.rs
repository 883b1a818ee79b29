//! LeRobot v3.0 (huggingface/lerobot, `src/lerobot/datasets/`), written without the lerobot
//! package, file for file as `LeRobotDataset` reads it (docs/METHOD.md section 7, "Exports"):
//! - `meta/info.json`: `codebase_version` "v3.0", `fps`, `features` (dtype, shape, names),
//!   totals, `splits`, the `data_path` template, `chunks_size`, file size limits, and a `caiac`
//!   object naming the job's tables and the spec;
//! - `data/chunk-{c:03}/file-{f:03}.parquet`: the frames, many episodes per file (a new file
//!   after about `data_files_size_in_mb` = 100 MB or 1,000 episodes), **one row group per
//!   episode**;
//! - `meta/episodes/chunk-000/file-000.parquet`: one row per episode: `episode_index`,
//!   `tasks`, `length`, `data/chunk_index`, `data/file_index`, `dataset_from_index`,
//!   `dataset_to_index`, `meta/episodes/chunk_index`, `meta/episodes/file_index`, the
//!   episode's `stats/{feature}/{min,max,mean,std,count,q01,q10,q50,q90,q99}`, and its
//!   provenance: `caiac/kind` (`real` / `counterfactual`), `caiac/base_episode` (the table's
//!   episode id; a counterfactual's base episode), and for counterfactuals `caiac/window`,
//!   `caiac/t`, `caiac/copy`, `caiac/swapped_entities`, `caiac/donor_episode`, `caiac/donor_t`
//!   (null or empty for real episodes);
//! - `meta/stats.json`: the same statistics over all frames; `meta/tasks.parquet`: the one
//!   task (the spec's description) as pandas writes it (the task string as the index).
//!
//! Frames: an episode of T transitions is T+1 frames. Frame t < T holds row t's observation
//! (the features of the spec's `[lerobot]` layout, or the whole observation in
//! `observation.state`), its action, `next.reward`, `next.done` (terminated or truncated),
//! and `next.terminated` / `next.truncated` (so ingest restores both flags exactly); the last
//! frame holds the final observation, a zero action that is not a transition, reward 0 and
//! `next.done` true. Goal specs add `observation.desired_goal` and `observation.achieved_goal`
//! (the layout's names). Then `timestamp` (frame / fps), `frame_index`, `episode_index`, `index`
//! (the global frame number) and `task_index`. 1-D features are fixed-size lists of float32,
//! shape-[1] features plain columns, as LeRobot's own writer stores them.

use super::{EpisodeArrays, Export, ExportError, ListedOutput, Written};
use arrow::array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, ListBuilder, RecordBatch, StringArray,
    StringBuilder,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use caiac_schemas::LerobotLayout;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use std::sync::Arc;

/// The LeRobot codebase version whose layout the export writes.
pub const CODEBASE_VERSION: &str = "v3.0";
/// Files per chunk directory and the data file size after which a new file starts (LeRobot's
/// defaults, `DEFAULT_CHUNK_SIZE` and `DEFAULT_DATA_FILE_SIZE_IN_MB`).
const CHUNKS_SIZE: u64 = 1000;
const DATA_FILE_MB: u64 = 100;
/// Episodes (row groups) per data file at most: Parquet allows 32,767 row groups per file, and
/// each costs footer metadata every reader parses, which for short counterfactual windows
/// outweighs their data.
const EPISODES_PER_FILE: usize = 1000;
/// The quantiles LeRobot's statistics carry (`DEFAULT_QUANTILES`).
const QUANTILES: [(f64, &str); 5] = [(0.01, "q01"), (0.10, "q10"), (0.50, "q50"), (0.90, "q90"), (0.99, "q99")];

/// One frame column: its name, LeRobot dtype, width, and values (width per frame) as f64,
/// which holds float32, int64 and bool values exactly.
struct FrameColumn {
    name: String,
    dtype: &'static str,
    width: usize,
    values: Vec<f64>,
}

/// Writes the export as a LeRobot v3.0 dataset.
pub(crate) fn write(export: &Export) -> Result<Written, ExportError> {
    let features = observation_features(export)?;
    let fps = fps(export)?;
    let task =
        if export.spec.description.is_empty() { export.spec.name.clone() } else { export.spec.description.clone() };
    let mut out = ListedOutput::create(export.config)?;
    let mut written = Written::default();
    let mut data = DataFiles::default();
    let mut episodes = EpisodesTable::default();
    let mut global: Vec<FrameColumn> = Vec::new();
    for i in 0..export.episodes.len() {
        let arrays = export.arrays(i)?;
        let columns = frame_columns(export, &features, &arrays, i as u64, data.frames, fps);
        let (chunk, file) = data.write_episode(&mut out, export, &columns)?;
        episodes.push(i as u64, &arrays, &columns, (chunk, file), data.frames, &task);
        append_global(&mut global, columns);
        written.count(arrays.kind, arrays.steps);
    }
    data.finish(&mut out, export)?;
    written.bytes = out.bytes();
    out.write("meta/episodes/chunk-000/file-000.parquet", &episodes.parquet(export)?)?;
    out.write("meta/tasks.parquet", &tasks_parquet(&task, export)?)?;
    let stats: serde_json::Map<String, serde_json::Value> =
        global.iter().map(|c| (c.name.clone(), stats_json(&c.values, c.width))).collect();
    out.write_json("meta/stats.json", &serde_json::Value::Object(stats))?;
    out.write_json("meta/info.json", &info_json(export, &features, &global, fps, &written, data.frames))?;
    out.finish(export.config)?;
    Ok(written)
}

/// The observation features written and their widths: the spec's `[lerobot]` layout for its
/// raw observation (source layout, or a spec without one), else the whole canonical
/// observation in `observation.state`. A layout that reads only part of a feature cannot be
/// written back whole, so it is refused.
fn observation_features(export: &Export) -> Result<LerobotLayout, ExportError> {
    let spec = export.spec;
    let layout = if export.source.is_none() && spec.source.is_some() {
        LerobotLayout { observation: LerobotLayout::default_for(spec.obs_dim).observation, ..spec.lerobot_layout() }
    } else {
        spec.lerobot_layout()
    };
    if let Some(f) = layout.observation.iter().find(|f| f.taken().len() != f.dim) {
        return Err(super::input_error(
            &export.config.dir,
            format!(
                "env spec `{}` reads only dims {} of the LeRobot feature `{}`; the export cannot write the feature whole (export with --layout canonical)",
                spec.name,
                f.taken(),
                f.feature
            ),
        ));
    }
    Ok(layout)
}

/// Frames per second: `--fps`, else the spec's `[lerobot] fps`, else the simulator's step
/// rate where it is a whole number.
fn fps(export: &Export) -> Result<u32, ExportError> {
    if let Some(fps) = export.config.fps.or(export.spec.lerobot.as_ref().and_then(|l| l.fps)) {
        return Ok(fps);
    }
    let scene = export.spec.simulator.as_ref().map(|s| s.scene.as_str());
    if scene == Some("fetch_cubes") {
        let rate = 1.0 / crate::sim::scene::ENV_DT;
        if (rate - rate.round()).abs() < 1e-9 {
            return Ok(rate.round() as u32);
        }
    }
    Err(super::input_error(
        &export.config.dir,
        format!("env spec `{}` gives no whole frame rate for LeRobot's meta/info.json; pass --fps", export.spec.name),
    ))
}

/// One episode's frame columns (T+1 frames), in the order they are written.
fn frame_columns(
    export: &Export,
    layout: &LerobotLayout,
    ep: &EpisodeArrays,
    episode_index: u64,
    first_index: u64,
    fps: u32,
) -> Vec<FrameColumn> {
    let (t, frames) = (ep.steps, ep.steps + 1);
    let widen = |v: &[f32]| -> Vec<f64> { v.iter().map(|&x| f64::from(x)).collect() };
    let col = |name: &str, dtype: &'static str, width: usize, values: Vec<f64>| FrameColumn {
        name: name.to_string(),
        dtype,
        width,
        values,
    };
    let width = export.obs_width();
    let mut columns = Vec::new();
    let mut at = 0;
    for f in &layout.observation {
        let values = ep.observation.chunks_exact(width).flat_map(|row| widen(&row[at..at + f.dim])).collect();
        columns.push(col(&f.feature, "float32", f.dim, values));
        at += f.dim;
    }
    let ad = export.spec.action_dim;
    let mut action = widen(&ep.actions);
    action.resize(frames * ad, 0.0);
    columns.push(col(&layout.action, "float32", ad, action));
    if export.spec.goal.is_some() {
        let g = export.spec.goal_dim();
        columns.push(col(&layout.desired_goal, "float32", g, widen(&ep.desired_goal)));
        columns.push(col(&layout.achieved_goal, "float32", g, widen(&ep.achieved_goal)));
    }
    let mut reward = widen(&ep.rewards);
    reward.push(0.0);
    columns.push(col("next.reward", "float32", 1, reward));
    let flag = |f: &dyn Fn(usize) -> bool, last: bool| -> Vec<f64> {
        (0..frames).map(|i| if i == t { f64::from(u8::from(last)) } else { f64::from(u8::from(f(i))) }).collect()
    };
    columns.push(col("next.done", "bool", 1, flag(&|i| ep.terminated[i] || ep.truncated[i], true)));
    columns.push(col("next.terminated", "bool", 1, flag(&|i| ep.terminated[i], false)));
    columns.push(col("next.truncated", "bool", 1, flag(&|i| ep.truncated[i], false)));
    let seq = |f: &dyn Fn(usize) -> f64| -> Vec<f64> { (0..frames).map(f).collect() };
    columns.push(col("timestamp", "float32", 1, seq(&|i| f64::from(i as f32 / fps as f32))));
    columns.push(col("frame_index", "int64", 1, seq(&|i| i as f64)));
    columns.push(col("episode_index", "int64", 1, seq(&|_| episode_index as f64)));
    columns.push(col("index", "int64", 1, seq(&|i| (first_index + i as u64) as f64)));
    columns.push(col("task_index", "int64", 1, seq(&|_| 0.0)));
    columns
}

/// Adds an episode's columns to the dataset-wide ones (for `meta/stats.json`).
fn append_global(global: &mut Vec<FrameColumn>, columns: Vec<FrameColumn>) {
    if global.is_empty() {
        *global = columns;
        return;
    }
    for (g, c) in global.iter_mut().zip(columns) {
        g.values.extend(c.values);
    }
}

/// The Arrow field of a frame column: fixed-size lists for 1-D features, plain columns for
/// shape-[1] ones (LeRobot's `datasets.Value`).
fn field(c: &FrameColumn) -> Field {
    let scalar = match c.dtype {
        "float32" => DataType::Float32,
        "int64" => DataType::Int64,
        _ => DataType::Boolean,
    };
    if c.width == 1 {
        Field::new(&c.name, scalar, false)
    } else {
        Field::new(&c.name, DataType::FixedSizeList(Arc::new(Field::new("item", scalar, true)), c.width as i32), false)
    }
}

fn array(c: &FrameColumn) -> ArrayRef {
    let values: ArrayRef = match c.dtype {
        "float32" => Arc::new(Float32Array::from_iter_values(c.values.iter().map(|&v| v as f32))),
        "int64" => Arc::new(Int64Array::from_iter_values(c.values.iter().map(|&v| v as i64))),
        _ => Arc::new(BooleanArray::from_iter(c.values.iter().map(|&v| Some(v != 0.0)))),
    };
    match field(c).data_type() {
        DataType::FixedSizeList(item, n) => {
            Arc::new(FixedSizeListArray::try_new(item.clone(), *n, values, None).expect("width divides the values"))
        }
        _ => values,
    }
}

/// The data files being written: the open Parquet writer, where it is, and the frames so far.
#[derive(Default)]
struct DataFiles {
    writer: Option<(String, ArrowWriter<Vec<u8>>)>,
    /// (chunk, file) of the open file.
    at: (u64, u64),
    frames: u64,
}

impl DataFiles {
    /// Writes one episode as one row group, starting a new file when the open one has grown
    /// past the size limit or holds [`EPISODES_PER_FILE`] episodes; returns the (chunk, file)
    /// it went to.
    fn write_episode(
        &mut self,
        out: &mut ListedOutput,
        export: &Export,
        columns: &[FrameColumn],
    ) -> Result<(u64, u64), ExportError> {
        let full = self.writer.as_ref().is_some_and(|(_, w)| {
            w.bytes_written() as u64 >= DATA_FILE_MB * 1_000_000 || w.flushed_row_groups().len() >= EPISODES_PER_FILE
        });
        if full {
            self.finish(out, export)?;
            let next = self.at.1 + 1;
            self.at = if next == CHUNKS_SIZE { (self.at.0 + 1, 0) } else { (self.at.0, next) };
        }
        let schema: SchemaRef = Arc::new(Schema::new(columns.iter().map(field).collect::<Vec<_>>()));
        let batch = RecordBatch::try_new(schema.clone(), columns.iter().map(array).collect())
            .map_err(|e| super::write_error(export.config, e))?;
        if self.writer.is_none() {
            let rel = format!("data/chunk-{:03}/file-{:03}.parquet", self.at.0, self.at.1);
            let w = ArrowWriter::try_new(Vec::new(), schema, Some(properties()))
                .map_err(|e| super::write_error(export.config, e))?;
            self.writer = Some((rel, w));
        }
        let (_, w) = self.writer.as_mut().expect("opened above");
        w.write(&batch).map_err(|e| super::write_error(export.config, e))?;
        w.flush().map_err(|e| super::write_error(export.config, e))?;
        self.frames += batch.num_rows() as u64;
        Ok(self.at)
    }

    /// Closes the open file into the export.
    fn finish(&mut self, out: &mut ListedOutput, export: &Export) -> Result<(), ExportError> {
        if let Some((rel, w)) = self.writer.take() {
            let bytes = w.into_inner().map_err(|e| super::write_error(export.config, e))?;
            out.write(&rel, &bytes)?;
        }
        Ok(())
    }
}

/// Snappy (pyarrow's and LeRobot's default), row groups only where the writer flushes.
fn properties() -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_max_row_group_row_count(Some(usize::MAX / 2))
        .set_created_by(format!("caiac {}", env!("CARGO_PKG_VERSION")))
        .build()
}

/// The rows of `meta/episodes/chunk-000/file-000.parquet`, one per episode.
#[derive(Default)]
struct EpisodesTable {
    index: Vec<i64>,
    length: Vec<i64>,
    chunk: Vec<i64>,
    file: Vec<i64>,
    from: Vec<i64>,
    to: Vec<i64>,
    tasks: Vec<String>,
    /// Per feature and statistic, one list per episode.
    stats: Vec<(String, Vec<Vec<f64>>)>,
    kind: Vec<&'static str>,
    base_episode: Vec<i64>,
    window: Vec<Option<i64>>,
    t: Vec<Option<i64>>,
    copy: Vec<Option<i64>>,
    swapped: Vec<Vec<String>>,
    donor_episode: Vec<Vec<i64>>,
    donor_t: Vec<Vec<i64>>,
}

impl EpisodesTable {
    fn push(
        &mut self,
        index: u64,
        ep: &EpisodeArrays,
        columns: &[FrameColumn],
        (chunk, file): (u64, u64),
        frames_after: u64,
        task: &str,
    ) {
        let frames = (ep.steps + 1) as i64;
        self.index.push(index as i64);
        self.length.push(frames);
        self.chunk.push(chunk as i64);
        self.file.push(file as i64);
        self.to.push(frames_after as i64);
        self.from.push(frames_after as i64 - frames);
        self.tasks.push(task.to_string());
        let mut k = 0;
        for c in columns {
            let s = stats(&c.values, c.width);
            for (name, values) in s {
                let key = format!("stats/{}/{name}", c.name);
                if self.stats.len() <= k {
                    self.stats.push((key, Vec::new()));
                }
                self.stats[k].1.push(values);
                k += 1;
            }
        }
        self.kind.push(ep.kind);
        self.base_episode.push(ep.provenance.episode as i64);
        let w = ep.provenance.window.as_ref();
        self.window.push(w.map(|w| w.window as i64));
        self.t.push(w.map(|w| i64::from(w.t)));
        self.copy.push(w.map(|w| i64::from(w.copy)));
        self.swapped.push(w.map(|w| w.swapped_entities.clone()).unwrap_or_default());
        self.donor_episode.push(w.map(|w| w.donor_episode.iter().map(|&v| v as i64).collect()).unwrap_or_default());
        self.donor_t.push(w.map(|w| w.donor_t.iter().map(|&v| i64::from(v)).collect()).unwrap_or_default());
    }

    fn parquet(&self, export: &Export) -> Result<Vec<u8>, ExportError> {
        let n = self.index.len();
        let ints = |v: &[i64]| -> ArrayRef { Arc::new(Int64Array::from(v.to_vec())) };
        let opt = |v: &[Option<i64>]| -> ArrayRef { Arc::new(Int64Array::from(v.to_vec())) };
        let strings = |rows: &mut dyn Iterator<Item = Vec<String>>| -> ArrayRef {
            let mut b = ListBuilder::new(StringBuilder::new());
            for row in rows {
                b.append_value(row.into_iter().map(Some));
            }
            Arc::new(b.finish())
        };
        let int_lists = |rows: &[Vec<i64>]| -> ArrayRef {
            let mut b = ListBuilder::new(arrow::array::Int64Builder::new());
            for row in rows {
                b.append_value(row.iter().map(|&v| Some(v)));
            }
            Arc::new(b.finish())
        };
        let float_lists = |rows: &[Vec<f64>], count: bool| -> ArrayRef {
            if count {
                return int_lists(&rows.iter().map(|r| r.iter().map(|&v| v as i64).collect()).collect::<Vec<_>>());
            }
            let mut b = ListBuilder::new(arrow::array::Float64Builder::new());
            for row in rows {
                b.append_value(row.iter().map(|&v| Some(v)));
            }
            Arc::new(b.finish())
        };
        let mut cols: Vec<(String, ArrayRef)> = vec![
            ("episode_index".into(), ints(&self.index)),
            ("tasks".into(), strings(&mut self.tasks.iter().map(|t| vec![t.clone()]))),
            ("length".into(), ints(&self.length)),
            ("data/chunk_index".into(), ints(&self.chunk)),
            ("data/file_index".into(), ints(&self.file)),
            ("dataset_from_index".into(), ints(&self.from)),
            ("dataset_to_index".into(), ints(&self.to)),
            ("meta/episodes/chunk_index".into(), ints(&vec![0; n])),
            ("meta/episodes/file_index".into(), ints(&vec![0; n])),
        ];
        for (key, rows) in &self.stats {
            cols.push((key.clone(), float_lists(rows, key.ends_with("/count"))));
        }
        cols.push(("caiac/kind".into(), Arc::new(StringArray::from(self.kind.clone()))));
        cols.push(("caiac/base_episode".into(), ints(&self.base_episode)));
        cols.push(("caiac/window".into(), opt(&self.window)));
        cols.push(("caiac/t".into(), opt(&self.t)));
        cols.push(("caiac/copy".into(), opt(&self.copy)));
        cols.push(("caiac/swapped_entities".into(), strings(&mut self.swapped.iter().cloned())));
        cols.push(("caiac/donor_episode".into(), int_lists(&self.donor_episode)));
        cols.push(("caiac/donor_t".into(), int_lists(&self.donor_t)));
        let batch = RecordBatch::try_from_iter(cols).map_err(|e| super::write_error(export.config, e))?;
        parquet_bytes(&batch, export)
    }
}

/// One batch as a Parquet file in memory.
fn parquet_bytes(batch: &RecordBatch, export: &Export) -> Result<Vec<u8>, ExportError> {
    let mut w = ArrowWriter::try_new(Vec::new(), batch.schema(), Some(properties()))
        .map_err(|e| super::write_error(export.config, e))?;
    w.write(batch).map_err(|e| super::write_error(export.config, e))?;
    w.into_inner().map_err(|e| super::write_error(export.config, e))
}

/// `meta/tasks.parquet`: `task_index` and the task string, with the pandas metadata that makes
/// the task the frame's index (as `DataFrame.to_parquet` writes it and LeRobot reads it).
fn tasks_parquet(task: &str, export: &Export) -> Result<Vec<u8>, ExportError> {
    let pandas = serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "caiac", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"
    });
    let schema =
        Schema::new(vec![Field::new("task_index", DataType::Int64, false), Field::new("task", DataType::Utf8, false)])
            .with_metadata([("pandas".to_string(), pandas.to_string())].into());
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![Arc::new(Int64Array::from(vec![0])), Arc::new(StringArray::from(vec![task]))],
    )
    .map_err(|e| super::write_error(export.config, e))?;
    parquet_bytes(&batch, export)
}

/// Per-dim statistics of `values` (`width` per frame), as LeRobot names them: min, max, mean,
/// std (population), count (frames), and the quantiles (linear interpolation between order
/// statistics, numpy's default).
fn stats(values: &[f64], width: usize) -> Vec<(&'static str, Vec<f64>)> {
    let n = values.len() / width.max(1);
    let column = |d: usize| -> Vec<f64> { values.iter().skip(d).step_by(width).copied().collect() };
    let mut out: Vec<(&'static str, Vec<f64>)> =
        ["min", "max", "mean", "std"].iter().map(|&k| (k, Vec::with_capacity(width))).collect();
    let mut quantiles: Vec<Vec<f64>> = vec![Vec::with_capacity(width); QUANTILES.len()];
    for d in 0..width {
        let mut c = column(d);
        let mean = c.iter().sum::<f64>() / n.max(1) as f64;
        let var = c.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n.max(1) as f64;
        c.sort_by(f64::total_cmp);
        out[0].1.push(c.first().copied().unwrap_or(0.0));
        out[1].1.push(c.last().copied().unwrap_or(0.0));
        out[2].1.push(mean);
        out[3].1.push(var.sqrt());
        for (q, (p, _)) in quantiles.iter_mut().zip(QUANTILES) {
            q.push(quantile(&c, p));
        }
    }
    out.push(("count", vec![n as f64]));
    out.extend(QUANTILES.iter().map(|&(_, name)| name).zip(quantiles));
    out
}

/// The `p` quantile of sorted values, linearly interpolated.
fn quantile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = p * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

fn stats_json(values: &[f64], width: usize) -> serde_json::Value {
    let map: serde_json::Map<String, serde_json::Value> = stats(values, width)
        .into_iter()
        .map(|(k, v)| {
            let v = if k == "count" { serde_json::json!([v[0] as u64]) } else { serde_json::json!(v) };
            (k.to_string(), v)
        })
        .collect();
    serde_json::Value::Object(map)
}

/// `meta/info.json`.
fn info_json(
    export: &Export,
    layout: &LerobotLayout,
    columns: &[FrameColumn],
    fps: u32,
    written: &Written,
    frames: u64,
) -> serde_json::Value {
    let features: serde_json::Map<String, serde_json::Value> = columns
        .iter()
        .map(|c| (c.name.clone(), serde_json::json!({ "dtype": c.dtype, "shape": [c.width], "names": null })))
        .collect();
    let episodes = export.episodes.len();
    let repo_id = export.dataset_id.rsplit_once("-v").map_or(export.dataset_id, |(name, _)| name);
    serde_json::json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": null,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": { "train": format!("0:{episodes}") },
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": null,
        "features": features,
        "caiac": {
            "repo_id": repo_id,
            // The features whose concatenation is the observation, in order (JSON objects
            // carry no order).
            "observation_features": layout.observation.iter().map(|f| f.feature.as_str()).collect::<Vec<_>>(),
            "description": export.description(written),
            "transitions": written.total_steps,
            "tables": export.caiac_metadata(written),
        },
    })
}
