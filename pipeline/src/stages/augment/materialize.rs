//! Materializing counterfactual windows from the swap plan (docs/METHOD.md section 4), with Arrow
//! `take` and slice copies on the typed value buffers.
//!
//! The swap plan is read back from its table, and the transition data stream through two
//! passes over the files:
//! 0. **Index**: the plan is read in order, its windows numbered (window `w` is output rows
//!    `w*k .. (w+1)*k`) and its swaps bucketed by donor file into spilled request files.
//! 1. **Donor gather** (donor files in parallel): each donor file is read once; the swapped
//!    entities' slices of the state columns that its requests need are gathered and spilled,
//!    split by the base file whose counterfactuals need them.
//! 2. **Splice**: each base file is read once; its counterfactual windows' rows are taken from
//!    it, each swapped entity's slices of the state columns are overwritten with the spilled
//!    donor slices, goals and rewards are recomputed, and a writer thread encodes the shard
//!    while the next base file is spliced. Each base file's windows are a segment of the
//!    table (its own files, [`segment_name`]).
//!
//! On a cluster the same passes run as tasks ([`TaskJob`], [`gather_task`], [`splice_task`];
//! [`super::materialize_tasks`]): gather tasks hand the donor slices over instead of spilling
//! them, splice tasks write their base files' segments into the table's staging directory.
//!
//! What is held in memory at once does not grow with the dataset: one plan file, one input
//! file per worker with its spilled donor slices, and up to three output chunks of about two
//! row groups (one being spliced, one queued, one being written). Spill files are Arrow IPC
//! (no encoding cost).

use super::AugmentError;
use crate::data::columns::{check_finite, primitive};
use crate::data::episode_index::EpisodeIndex;
use crate::data::table::{Manifest, Piece, TableError, TableOptions, TableWriter, read_file};
use arrow::array::{
    Array, ArrayRef, AsArray, FixedSizeListArray, Float32Array, Float64Array, ListBuilder, RecordBatch, StringBuilder,
    UInt16Array, UInt32Array, UInt32Builder, UInt64Array, UInt64Builder,
};
use arrow::compute::{cast, take};
use arrow::datatypes::{
    DataType, Field, Float32Type, Float64Type, Schema, SchemaRef, UInt16Type, UInt32Type, UInt64Type,
};
use caiac_schemas::EnvSpec;
use caiac_schemas::env::Slice;
use caiac_schemas::transitions as tcols;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One row of the swap plan: entity `entity` (index into the spec's object entities) of base
/// window (episode, t) in copy `copy` comes from the donor window (donor_episode, donor_t).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Swap {
    pub episode: u64,
    pub t: u32,
    pub copy: u32,
    pub entity: u16,
    pub donor_episode: u64,
    pub donor_t: u32,
}

/// A counterfactual window: consecutive plan rows with the same (episode, t, copy).
#[derive(Debug, Clone)]
struct Window {
    episode: u64,
    t: u32,
    copy: u32,
    swaps: std::ops::Range<usize>,
}

fn windows_of(plan: &[Swap]) -> Vec<Window> {
    let mut out: Vec<Window> = Vec::new();
    for (i, s) in plan.iter().enumerate() {
        match out.last_mut() {
            Some(w) if (w.episode, w.t, w.copy) == (s.episode, s.t, s.copy) => w.swaps.end = i + 1,
            _ => out.push(Window { episode: s.episode, t: s.t, copy: s.copy, swaps: i..i + 1 }),
        }
    }
    out
}

/// The state columns whose entity slices are swapped, with the spec slice that applies.
pub(super) fn state_columns(spec: &EnvSpec, has_sim: bool) -> Result<Vec<(&'static str, Vec<Slice>)>, AugmentError> {
    let objects: Vec<_> = spec.objects().collect();
    let obs: Vec<Slice> = objects.iter().map(|e| e.obs).collect();
    let mut cols = vec![(tcols::OBS, obs.clone()), (tcols::NEXT_OBS, obs)];
    if has_sim {
        let get = |f: fn(&caiac_schemas::env::Entity) -> Option<Slice>,
                   what: &str|
         -> Result<Vec<Slice>, AugmentError> {
            objects
                .iter()
                .map(|e| {
                    f(e).ok_or_else(|| {
                        AugmentError::Config(format!(
                            "env spec `{}`: entity `{}` has no `{what}` slice, but the transitions table has simulator state; add the slice to the spec so swapped states can be restored in the simulator",
                            spec.name, e.name
                        ))
                    })
                })
                .collect()
        };
        let qpos = get(|e| e.qpos, "qpos")?;
        let qvel = get(|e| e.qvel, "qvel")?;
        cols.push((tcols::QPOS, qpos.clone()));
        cols.push((tcols::NEXT_QPOS, qpos));
        cols.push((tcols::QVEL, qvel.clone()));
        cols.push((tcols::NEXT_QVEL, qvel));
    }
    Ok(cols)
}

/// Row of (episode, t) in one input file's batch ([`EpisodeIndex`], which checks the file's
/// episode layout as it is built).
struct RowIndex<'a> {
    index: EpisodeIndex,
    path: &'a Path,
}

impl<'a> RowIndex<'a> {
    fn new(batch: &RecordBatch, path: &'a Path) -> Result<RowIndex<'a>, AugmentError> {
        let episodes = primitive::<UInt64Type>(batch, tcols::EPISODE, path)?;
        let ts = primitive::<UInt32Type>(batch, tcols::T, path)?;
        Ok(RowIndex { index: EpisodeIndex::from_rows(episodes.values(), ts.values(), path)?, path })
    }

    fn row(&self, episode: u64, t: u32) -> Result<u32, AugmentError> {
        self.index.row(episode, t).map(|r| r as u32).ok_or_else(|| {
            AugmentError::Table(TableError::Invalid {
                path: self.path.to_path_buf(),
                message: format!(
                    "holds no step t = {t} of episode {episode}; the swap plan does not match this transitions table, rerun augment"
                ),
            })
        })
    }
}

/// The file of the table that holds `episode` (files hold increasing episode ranges).
pub(super) fn file_of(manifest: &Manifest, episode: u64) -> Option<usize> {
    let i = manifest.files.partition_point(|f| f.last_episode < episode);
    (i < manifest.files.len() && manifest.files[i].first_episode <= episode).then_some(i)
}

/// What the materialization wrote.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct MaterializeStats {
    pub windows: u64,
    pub rows: u64,
    pub swapped_entity_windows: u64,
    /// Seconds per phase: reading input files, `take`, writing and reading spill files,
    /// splicing and goal recomputation, writing the output table.
    pub read_seconds: f64,
    pub take_seconds: f64,
    pub spill_seconds: f64,
    pub splice_seconds: f64,
    pub write_seconds: f64,
    /// Seconds spent reading the swap plan back and bucketing its swaps by donor file.
    pub index_seconds: f64,
    /// Exact replay of every window, when the table has simulator state ([`super::replay`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replay: Option<ReplayStats>,
}

/// What the exact replay of the counterfactual windows found.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReplayStats {
    /// Windows replayed (all the plan's windows, before any were dropped).
    pub windows: u64,
    /// Shares of them whose `replay_error` exceeds 1 mm and 1 cm.
    pub above_1mm: f64,
    pub above_1cm: f64,
    /// `--max-replay-error`, when given, and the windows it dropped.
    pub max_replay_error: Option<f32>,
    pub dropped_windows: u64,
    /// Dropped windows per object entity swapped in them (spec order of the objects).
    pub dropped_by_entity: Vec<u64>,
    /// Seconds of simulation (wall time).
    pub seconds: f64,
    #[serde(skip)]
    above_1mm_count: u64,
    #[serde(skip)]
    above_1cm_count: u64,
}

/// The exact replay a materialization runs: the simulator and the optional drop threshold.
pub struct ReplayOptions {
    pub replayer: super::replay::Replayer,
    pub max_error: Option<f32>,
}

impl MaterializeStats {
    /// Adds another worker's phase times (so the phases sum CPU time across workers).
    fn add_seconds(&mut self, o: &MaterializeStats) {
        self.read_seconds += o.read_seconds;
        self.take_seconds += o.take_seconds;
        self.spill_seconds += o.spill_seconds;
        self.splice_seconds += o.splice_seconds;
        self.write_seconds += o.write_seconds;
        self.index_seconds += o.index_seconds;
    }
}

/// The counterfactual table's schema: the transitions columns, then the window's provenance,
/// then (for `replay_entities = Some(n)`, a table with simulator state) the replay columns.
pub fn counterfactual_schema(
    transitions: &Schema,
    metadata: HashMap<String, String>,
    replay_entities: Option<usize>,
) -> SchemaRef {
    let mut fields: Vec<Field> = transitions.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.push(Field::new("window", DataType::UInt64, false));
    fields.push(Field::new("step", DataType::UInt32, false));
    fields.push(Field::new("copy", DataType::UInt32, false));
    fields.push(Field::new(
        "swapped_entities",
        DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))),
        false,
    ));
    fields.push(Field::new(
        "donor_episode",
        DataType::List(Arc::new(Field::new("item", DataType::UInt64, true))),
        false,
    ));
    fields.push(Field::new("donor_t", DataType::List(Arc::new(Field::new("item", DataType::UInt32, true))), false));
    if let Some(n) = replay_entities {
        fields.extend(super::replay::fields(n));
    }
    Arc::new(Schema::new(fields).with_metadata(metadata))
}

/// Reads the swap plan table back in plan order, one base file's rows at a time, so that only
/// one plan file is held in memory.
struct PlanCursor<'a> {
    dir: &'a Path,
    manifest: &'a Manifest,
    objects: &'a [String],
    next_file: usize,
    rows: Vec<Swap>,
    pos: usize,
}

impl<'a> PlanCursor<'a> {
    fn new(dir: &'a Path, manifest: &'a Manifest, objects: &'a [String]) -> Self {
        PlanCursor { dir, manifest, objects, next_file: 0, rows: Vec::new(), pos: 0 }
    }

    /// The plan rows of episodes up to and including `last_episode` not returned yet.
    fn take_through(&mut self, last_episode: u64) -> Result<Vec<Swap>, AugmentError> {
        let mut out = Vec::new();
        loop {
            if self.pos == self.rows.len() {
                if self.next_file == self.manifest.files.len() {
                    return Ok(out);
                }
                let path = self.dir.join(&self.manifest.files[self.next_file].path);
                self.next_file += 1;
                self.rows = read_plan_file(&path, self.objects)?;
                self.pos = 0;
                continue;
            }
            let n = self.rows[self.pos..].partition_point(|s| s.episode <= last_episode);
            out.extend_from_slice(&self.rows[self.pos..self.pos + n]);
            self.pos += n;
            if self.pos < self.rows.len() {
                return Ok(out);
            }
        }
    }
}

/// One file of the swap plan table as plan rows.
fn read_plan_file(path: &Path, objects: &[String]) -> Result<Vec<Swap>, AugmentError> {
    let b = read_file(path, Some(&["episode", "t", "copy", "entity", "donor_episode", "donor_t"]))?;
    let invalid = |m: String| AugmentError::Table(TableError::Invalid { path: path.to_path_buf(), message: m });
    let entity = cast(b.column(3), &DataType::Utf8).map_err(|e| invalid(format!("column `entity`: {e}")))?;
    let names = entity.as_string::<i32>();
    let ids: HashMap<&str, u16> = objects.iter().enumerate().map(|(i, n)| (n.as_str(), i as u16)).collect();
    let (ep, t, copy, dep, dt) = (
        b.column(0).as_primitive::<UInt64Type>(),
        b.column(1).as_primitive::<UInt32Type>(),
        b.column(2).as_primitive::<UInt32Type>(),
        b.column(4).as_primitive::<UInt64Type>(),
        b.column(5).as_primitive::<UInt32Type>(),
    );
    (0..b.num_rows())
        .map(|r| {
            let entity = *ids.get(names.value(r)).ok_or_else(|| {
                invalid(format!("row {r}: entity `{}` is not an object of the env spec; rerun augment", names.value(r)))
            })?;
            Ok(Swap {
                episode: ep.value(r),
                t: t.value(r),
                copy: copy.value(r),
                entity,
                donor_episode: dep.value(r),
                donor_t: dt.value(r),
            })
        })
        .collect()
}

/// Donor requests buffered in memory before they are spilled, across all donor files.
const BUCKET_LIMIT: usize = 1 << 20;

/// One swap as the donor gather needs it: which window, entity and donor window.
#[derive(Clone, Copy)]
struct DonorRequest {
    window: u64,
    entity: u16,
    donor_episode: u64,
    donor_t: u32,
}

fn request_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("window", DataType::UInt64, false),
        Field::new("entity", DataType::UInt16, false),
        Field::new("donor_episode", DataType::UInt64, false),
        Field::new("donor_t", DataType::UInt32, false),
    ]))
}

fn requests_batch(reqs: &[DonorRequest]) -> RecordBatch {
    RecordBatch::try_new(
        request_schema(),
        vec![
            Arc::new(UInt64Array::from_iter_values(reqs.iter().map(|r| r.window))),
            Arc::new(UInt16Array::from_iter_values(reqs.iter().map(|r| r.entity))),
            Arc::new(UInt64Array::from_iter_values(reqs.iter().map(|r| r.donor_episode))),
            Arc::new(UInt32Array::from_iter_values(reqs.iter().map(|r| r.donor_t))),
        ],
    )
    .expect("request columns match the schema")
}

/// The counterfactual table a materialization builds, on either path ([`materialize`],
/// [`super::materialize_sql::materialize_sql`]): the windows of the swap plan table at
/// `plan_dir` (sorted by episode, t, copy, entity) over the transitions table at `data`,
/// written as the table at `out`.
pub struct MaterializeJob<'a> {
    pub spec: &'a EnvSpec,
    /// The transitions table directory.
    pub data: &'a Path,
    /// The swap plan table directory.
    pub plan_dir: &'a Path,
    /// The window length kappa.
    pub window: u32,
    /// The counterfactual table directory.
    pub out: &'a Path,
    /// The counterfactual table's schema ([`counterfactual_schema`]).
    pub schema: SchemaRef,
    pub options: TableOptions,
}

/// Builds the counterfactual table of `job` (`manifest`: the transitions table's). `spill` is a
/// scratch directory, removed afterwards.
///
/// The three phases of the module doc, in order: [`index_windows`], [`gather_donors`],
/// [`splice_counterfactuals`]. Memory is bounded by the file sizes, not the dataset; at most
/// [`BUCKET_LIMIT`] donor requests are buffered before they are spilled.
pub fn materialize(
    job: &MaterializeJob,
    manifest: &Manifest,
    spill: &Path,
    replay: Option<&ReplayOptions>,
    progress: bool,
) -> Result<MaterializeStats, AugmentError> {
    let run = Run::new(job, manifest, spill, replay, progress)?;
    if spill.exists() {
        std::fs::remove_dir_all(spill).map_err(crate::data::table::io_err(spill))?;
    }
    std::fs::create_dir_all(spill).map_err(crate::data::table::io_err(spill))?;
    let mut stats = MaterializeStats::default();
    if let Some(r) = replay {
        stats.replay = Some(ReplayStats {
            max_replay_error: r.max_error,
            dropped_by_entity: vec![0; run.objects.len()],
            ..Default::default()
        });
    }
    let index = index_windows(&run, 0..manifest.files.len(), &mut stats)?;
    let spill_files = gather_donors(&run, &index, &mut stats)?;
    splice_counterfactuals(&run, &index, &spill_files, job.out, job.schema.clone(), job.options, &mut stats)?;
    std::fs::remove_dir_all(spill).map_err(crate::data::table::io_err(spill))?;
    Ok(stats)
}

/// The name of base file `b`'s segment of the counterfactual table: its files are
/// `part-BBBBB-00000.parquet`, ... The table's files are cut where a base file's windows end,
/// so that a cluster task that splices some base files writes exactly the files this process
/// would ([`super::materialize_tasks`]).
pub(super) fn segment_name(b: usize) -> String {
    format!("part-{b:05}")
}

/// What every phase of [`materialize`] reads.
struct Run<'a> {
    spec: &'a EnvSpec,
    data: &'a Path,
    manifest: &'a Manifest,
    plan_dir: &'a Path,
    plan_manifest: Manifest,
    /// The window length kappa.
    k: usize,
    /// The state columns and each object entity's slice of them.
    columns: Vec<(&'static str, Vec<Slice>)>,
    objects: Vec<String>,
    spill: &'a Path,
    replay: Option<&'a ReplayOptions>,
    progress: bool,
}

impl<'a> Run<'a> {
    fn new(
        job: &'a MaterializeJob,
        manifest: &'a Manifest,
        spill: &'a Path,
        replay: Option<&'a ReplayOptions>,
        progress: bool,
    ) -> Result<Run<'a>, AugmentError> {
        let has_sim = job.schema.field_with_name(tcols::QPOS).is_ok();
        Ok(Run {
            spec: job.spec,
            data: job.data,
            manifest,
            plan_dir: job.plan_dir,
            plan_manifest: Manifest::load(job.plan_dir)?,
            k: job.window as usize,
            columns: state_columns(job.spec, has_sim)?,
            objects: job.spec.objects().map(|e| e.name.clone()).collect(),
            spill,
            replay,
            progress,
        })
    }

    /// The base file that holds `episode`, or an error when the plan names an episode the
    /// transitions table does not hold.
    fn locate(&self, episode: u64) -> Result<usize, AugmentError> {
        file_of(self.manifest, episode).ok_or_else(|| {
            AugmentError::Config(format!(
                "{}: the swap plan names episode {episode}, which the transitions table does not hold; rerun augment",
                self.data.display()
            ))
        })
    }

    fn bar(&self, len: u64, what: &str) -> indicatif::ProgressBar {
        let b = if self.progress { indicatif::ProgressBar::new(len) } else { indicatif::ProgressBar::hidden() };
        b.set_style(
            indicatif::ProgressStyle::with_template(&format!("{what} {{bar:30}} {{pos}}/{{len}} files  eta {{eta}}"))
                .expect("template"),
        );
        b
    }

    fn plan_cursor(&self) -> PlanCursor<'_> {
        PlanCursor::new(self.plan_dir, &self.plan_manifest, &self.objects)
    }
}

/// Phase 0's result: window numbering and the spilled donor requests.
struct WindowIndex {
    /// `window_start[b]`: the first window id of base file `b` (one more entry at the end).
    window_start: Vec<u64>,
    /// Per donor file, the spilled request files that name it.
    request_files: Vec<Vec<PathBuf>>,
}

impl WindowIndex {
    /// The base file of window `w`.
    fn base_of_window(&self, w: u64) -> usize {
        self.window_start.partition_point(|&s| s <= w) - 1
    }
}

/// Phase 0, index: number the windows in plan order (window ids are the output rows / k),
/// note each base file's window range, and bucket the swaps by donor file (those of the donor
/// files `donors` only: a cluster task gathers some donor files), spilling the buckets whenever
/// [`BUCKET_LIMIT`] requests are buffered.
fn index_windows(
    run: &Run,
    donors: std::ops::Range<usize>,
    stats: &mut MaterializeStats,
) -> Result<WindowIndex, AugmentError> {
    let clock = std::time::Instant::now();
    let n_files = run.manifest.files.len();
    let mut window_start = vec![0u64; n_files + 1];
    let mut buckets: Vec<Vec<DonorRequest>> = vec![Vec::new(); n_files];
    let mut request_files: Vec<Vec<PathBuf>> = vec![Vec::new(); n_files];
    let mut buffered = 0usize;
    let flush =
        |buckets: &mut Vec<Vec<DonorRequest>>, request_files: &mut Vec<Vec<PathBuf>>| -> Result<(), AugmentError> {
            for (d, reqs) in buckets.iter_mut().enumerate() {
                if !reqs.is_empty() {
                    let path = run.spill.join(format!("requests-d{d:05}-{:05}.arrow", request_files[d].len()));
                    write_spill(&path, &requests_batch(reqs))?;
                    request_files[d].push(path);
                    reqs.clear();
                }
            }
            Ok(())
        };
    let mut cursor = run.plan_cursor();
    let mut next_window = 0u64;
    for (b, file) in run.manifest.files.iter().enumerate() {
        window_start[b] = next_window;
        let rows = cursor.take_through(file.last_episode)?;
        if let Some(s) = rows.first().filter(|s| s.episode < file.first_episode) {
            run.locate(s.episode)?;
        }
        for w in windows_of(&rows) {
            for s in &rows[w.swaps.clone()] {
                let d = run.locate(s.donor_episode)?;
                if !donors.contains(&d) {
                    continue;
                }
                buffered += 1;
                buckets[d].push(DonorRequest {
                    window: next_window,
                    entity: s.entity,
                    donor_episode: s.donor_episode,
                    donor_t: s.donor_t,
                });
            }
            next_window += 1;
        }
        if buffered >= BUCKET_LIMIT {
            flush(&mut buckets, &mut request_files)?;
            buffered = 0;
        }
    }
    window_start[n_files] = next_window;
    if let Some(s) = cursor.take_through(u64::MAX)?.first() {
        run.locate(s.episode)?;
    }
    flush(&mut buckets, &mut request_files)?;
    stats.index_seconds += clock.elapsed().as_secs_f64();
    Ok(WindowIndex { window_start, request_files })
}

/// Per base file: the donor spill files holding its sections, and their batch indices.
type SpillFiles = Vec<Vec<(PathBuf, Vec<usize>)>>;

/// Phase 1, donor gather, donor files in parallel. Each donor file is read once (state columns
/// only); the swapped entities' slices of every requested step are gathered and spilled,
/// split by the base file whose counterfactuals need them.
fn gather_donors(run: &Run, index: &WindowIndex, stats: &mut MaterializeStats) -> Result<SpillFiles, AugmentError> {
    let layout = SpillLayout::of(run)?;
    let pb = run.bar(run.manifest.files.len() as u64, "augment: gather donors");
    let gathered: Vec<(Sections, MaterializeStats)> = {
        use rayon::prelude::*;
        index
            .request_files
            .par_iter()
            .enumerate()
            .map(|(d, requests)| {
                pb.inc(1);
                gather_donor_file(run, index, &layout, d, requests)
            })
            .collect::<Result<_, _>>()?
    };
    pb.finish_and_clear();
    let mut spill_files: SpillFiles = vec![Vec::new(); run.manifest.files.len()];
    for (sections, timing) in gathered {
        stats.add_seconds(&timing);
        if let Some((path, sections)) = sections {
            for (b, batch) in sections {
                match spill_files[b].last_mut() {
                    Some((p, batches)) if *p == path => batches.push(batch),
                    _ => spill_files[b].push((path.clone(), vec![batch])),
                }
            }
        }
    }
    Ok(spill_files)
}

/// One donor file's spill file and its sections: one IPC batch per (request chunk, base file)
/// section, `(base file, batch index)` per section (one file per donor file, not per section,
/// keeps the number of files small). `None` for a donor file nobody asked for.
type Sections = Option<(PathBuf, Vec<(usize, usize)>)>;

/// The rows of the donor spill files: output row, entity, then per state column only the
/// swapped entity's slice (padded to the widest object slice of that column), not the whole
/// row.
struct SpillLayout {
    schema: SchemaRef,
    /// Per state column, the widest object slice.
    widths: Vec<usize>,
    /// The columns a donor file is read with: episode, t and the state columns.
    read_columns: Vec<&'static str>,
}

impl SpillLayout {
    /// The layout for `run`'s state columns, with the item types of the first input file.
    fn of(run: &Run) -> Result<SpillLayout, AugmentError> {
        let columns = &run.columns;
        let first_path = run.data.join(&run.manifest.files[0].path);
        let read_columns = [tcols::EPISODE, tcols::T].into_iter().chain(columns.iter().map(|(c, _)| *c)).collect();
        let file_schema = crate::data::table::file_schema(&first_path)?;
        let widths: Vec<usize> =
            columns.iter().map(|(_, slices)| slices.iter().map(Slice::len).max().unwrap_or(0)).collect();
        let mut fields =
            vec![Field::new("out_row", DataType::UInt64, false), Field::new("entity", DataType::UInt16, false)];
        for ((name, _), w) in columns.iter().zip(&widths) {
            let inner = match file_schema.field_with_name(name).map(|f| f.data_type().clone()) {
                Ok(DataType::FixedSizeList(item, _)) => item.data_type().clone(),
                _ => crate::bail!(
                    AugmentError::Config,
                    "{}: column `{name}` is missing or not a vector",
                    first_path.display()
                ),
            };
            fields.push(caiac_schemas::transitions::vector_field(name, inner, *w));
        }
        Ok(SpillLayout { schema: Arc::new(Schema::new(fields)), widths, read_columns })
    }
}

/// Donor file `d`: read once, then per request file of it the requested slices gathered and
/// spilled in sections by base file. Returns the sections and the worker's phase times.
fn gather_donor_file(
    run: &Run,
    index: &WindowIndex,
    layout: &SpillLayout,
    d: usize,
    requests: &[PathBuf],
) -> Result<(Sections, MaterializeStats), AugmentError> {
    if requests.is_empty() {
        return Ok((None, MaterializeStats::default()));
    }
    let mut sections = Vec::new();
    let spill_path = run.spill.join(format!("donors-d{d:05}.arrow"));
    let mut spill_writer = SpillWriter::create(&spill_path, &layout.schema)?;
    let mut timing = gather_sections(run, index, layout, d, requests, &mut |b, section| {
        sections.push((b, spill_writer.write(&section)?));
        Ok(())
    })?;
    let clock = std::time::Instant::now();
    spill_writer.finish()?;
    timing.spill_seconds += clock.elapsed().as_secs_f64();
    Ok((Some((spill_path, sections)), timing))
}

/// Donor file `d` read once (state columns only), and per request file of it the requested
/// slices gathered and handed to `sink` in sections, one per base file `b` whose windows need
/// them (rows in output-row order). Returns the phase times.
fn gather_sections(
    run: &Run,
    index: &WindowIndex,
    layout: &SpillLayout,
    d: usize,
    requests: &[PathBuf],
    sink: &mut dyn FnMut(usize, RecordBatch) -> Result<(), AugmentError>,
) -> Result<MaterializeStats, AugmentError> {
    let mut timing = MaterializeStats::default();
    let path = run.data.join(&run.manifest.files[d].path);
    let clock = std::time::Instant::now();
    let batch = read_file(&path, Some(&layout.read_columns))?;
    check_finite(&batch, &path)?;
    timing.read_seconds += clock.elapsed().as_secs_f64();
    let rows = RowIndex::new(&batch, &path)?;
    for request_file in requests {
        let clock = std::time::Instant::now();
        let reqs = read_spill(request_file)?;
        timing.spill_seconds += clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let gathered = gather_requests(run, layout, &batch, &rows, &reqs)?;
        timing.take_seconds += clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let out_rows = gathered.column(0).as_primitive::<UInt64Type>().values();
        let mut start = 0;
        while start < out_rows.len() {
            let b = index.base_of_window(out_rows[start] / run.k as u64);
            let end_row = index.window_start[b + 1] * run.k as u64;
            let end = start + out_rows[start..].partition_point(|&r| r < end_row);
            sink(b, gathered.slice(start, end - start))?;
            start = end;
        }
        timing.spill_seconds += clock.elapsed().as_secs_f64();
    }
    Ok(timing)
}

/// The spill rows of one request file `reqs` from the donor file `batch` (its rows indexed by
/// `rows`): one row per (swap, step), in output-row order.
fn gather_requests(
    run: &Run,
    layout: &SpillLayout,
    batch: &RecordBatch,
    rows: &RowIndex,
    reqs: &RecordBatch,
) -> Result<RecordBatch, AugmentError> {
    let k = run.k;
    let (wins, ents, deps, dts) = (
        reqs.column(0).as_primitive::<UInt64Type>().values(),
        reqs.column(1).as_primitive::<UInt16Type>().values(),
        reqs.column(2).as_primitive::<UInt64Type>().values(),
        reqs.column(3).as_primitive::<UInt32Type>().values(),
    );
    let n = reqs.num_rows() * k;
    let (mut out_rows, mut donor_rows, mut row_ents) =
        (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 0..reqs.num_rows() {
        for step in 0..k {
            out_rows.push(wins[i] * k as u64 + step as u64);
            donor_rows.push(rows.row(deps[i], dts[i] + step as u32)?);
            row_ents.push(ents[i]);
        }
    }
    let (out_rows, row_ents) = (UInt64Array::from(out_rows), UInt16Array::from(row_ents));
    let mut cols: Vec<ArrayRef> = vec![Arc::new(out_rows), Arc::new(row_ents.clone())];
    for (((name, slices), w), field) in
        run.columns.iter().zip(&layout.widths).zip(layout.schema.fields().iter().skip(2))
    {
        let list = batch.column_by_name(name).expect("projected state column").as_fixed_size_list();
        cols.push(gather_slices(list, &donor_rows, row_ents.values(), slices, *w, field));
    }
    RecordBatch::try_new(layout.schema.clone(), cols).map_err(arrow_err(rows.path))
}

/// Phase 2, splice: per base file, in order, in chunks of windows; a writer thread encodes and
/// writes the previous chunk while the next is spliced. Each base file's windows are a
/// segment of the table ([`segment_name`]).
fn splice_counterfactuals(
    run: &Run,
    index: &WindowIndex,
    spill_files: &SpillFiles,
    out: &Path,
    schema: SchemaRef,
    options: TableOptions,
    stats: &mut MaterializeStats,
) -> Result<(), AugmentError> {
    let n_files = run.manifest.files.len();
    let writer = TableWriter::create(out, "counterfactuals", schema.clone(), options)?;
    let pb = run.bar(n_files as u64, "augment: counterfactuals");
    let mut cursor = run.plan_cursor();
    // Output window ids count the windows written (dense also when the replay drops some).
    let mut next_id = 0u64;
    let (w, write_seconds) = writer.write_behind(|tx| -> Result<(), AugmentError> {
        for (b, file) in run.manifest.files.iter().enumerate() {
            pb.inc(1);
            let plan = cursor.take_through(file.last_episode)?;
            if plan.is_empty() {
                continue;
            }
            let clock = std::time::Instant::now();
            let mut spilled: Vec<RecordBatch> = Vec::new();
            for (sp, batches) in &spill_files[b] {
                spilled.extend(read_spill_batches(sp, batches)?);
            }
            stats.spill_seconds += clock.elapsed().as_secs_f64();
            if tx.send(Piece::Segment(segment_name(b))).is_err() {
                return Ok(());
            }
            let base = SpliceBase { b, plan: &plan, spilled: &spilled, first_window: index.window_start[b] };
            splice_base_file(run, &base, options, &schema, &mut next_id, tx, stats)?;
        }
        Ok(())
    })?;
    let mut writer = w;
    stats.write_seconds = write_seconds;
    pb.finish_and_clear();
    let clock = std::time::Instant::now();
    writer.set_stat("windows", stats.windows.into());
    writer.set_stat("swapped_entity_windows", stats.swapped_entity_windows.into());
    if let Some(r) = stats.replay.as_mut() {
        let n = r.windows.max(1) as f64;
        (r.above_1mm, r.above_1cm) = (r.above_1mm_count as f64 / n, r.above_1cm_count as f64 / n);
        let mut v = serde_json::to_value(&*r).expect("serializes");
        v["dropped_by_entity"] = run.objects.iter().cloned().zip(r.dropped_by_entity.iter().copied()).collect();
        // The manifest holds what the table is, the same on every run; timings go to the summary.
        v.as_object_mut().expect("an object").remove("seconds");
        writer.set_stat("replay", v);
    }
    writer.finish()?;
    stats.write_seconds += clock.elapsed().as_secs_f64();
    Ok(())
}

/// One base file's part of the splice: its index `b`, its plan rows, the donor slices for its
/// windows (batches in output-row order) and its first window id.
struct SpliceBase<'a> {
    b: usize,
    plan: &'a [Swap],
    spilled: &'a [RecordBatch],
    first_window: u64,
}

/// Splices the windows of one base file, in chunks of about two row groups (so that memory
/// does not grow with copies x file size), and sends the chunks to `tx`. `next_id` is the next
/// output window id.
fn splice_base_file(
    run: &Run,
    base: &SpliceBase,
    options: TableOptions,
    schema: &SchemaRef,
    next_id: &mut u64,
    tx: &std::sync::mpsc::SyncSender<Piece>,
    stats: &mut MaterializeStats,
) -> Result<(), AugmentError> {
    let k = run.k;
    let windows = windows_of(base.plan);
    let path = run.data.join(&run.manifest.files[base.b].path);
    let clock = std::time::Instant::now();
    let batch = read_file(&path, None)?;
    check_finite(&batch, &path)?;
    stats.read_seconds += clock.elapsed().as_secs_f64();
    let rows = RowIndex::new(&batch, &path)?;
    let file = BaseFile { batch: &batch, rows: &rows, plan: base.plan, spilled: base.spilled };
    let per_chunk = ((2 * options.rows_per_group) / k).max(1);
    for (chunk_no, chunk) in windows.chunks(per_chunk).enumerate() {
        let first_window = base.first_window + (chunk_no * per_chunk) as u64;
        let Some(out_batch) = splice_chunk(run, &file, chunk, first_window, next_id, schema, stats)? else {
            continue;
        };
        if tx.send(Piece::Batch(out_batch)).is_err() {
            // The writer stopped on an error; write_behind reports it.
            return Ok(());
        }
    }
    Ok(())
}

/// The materialization split into tasks that run apart (cluster tasks,
/// [`super::materialize_tasks`]): a *gather task* reads some donor files and hands over the
/// donor slices each base file's windows need ([`gather_task`]); a *splice task* takes the
/// slices of some base files and writes those base files' segments of the table into its
/// staging directory ([`splice_task`]). Both read the whole swap plan (its window numbering),
/// neither replays. Together they write the files [`materialize`] writes.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub(super) struct TaskJob {
    pub spec: EnvSpec,
    pub data: PathBuf,
    pub plan_dir: PathBuf,
    pub window: u32,
    /// The counterfactual table's schema and its staging directory
    /// ([`TableWriter::staging_dir`]), on a filesystem every task sees.
    pub schema: Schema,
    pub staging: PathBuf,
    pub rows_per_file: usize,
    pub rows_per_group: usize,
}

impl TaskJob {
    fn options(&self) -> TableOptions {
        TableOptions { rows_per_file: self.rows_per_file, rows_per_group: self.rows_per_group }
    }

    /// The schema of the slices a gather task hands over: output row, entity, then per state
    /// column the swapped entity's slice ([`SpillLayout`]).
    pub(super) fn slice_schema(&self) -> Result<SchemaRef, AugmentError> {
        let manifest = Manifest::load(&self.data)?;
        self.with_run(&manifest, Path::new(""), |run| Ok(SpillLayout::of(run)?.schema))
    }

    fn with_run<R>(
        &self,
        manifest: &Manifest,
        scratch: &Path,
        f: impl FnOnce(&Run) -> Result<R, AugmentError>,
    ) -> Result<R, AugmentError> {
        let job = MaterializeJob {
            spec: &self.spec,
            data: &self.data,
            plan_dir: &self.plan_dir,
            window: self.window,
            out: &self.staging,
            schema: Arc::new(self.schema.clone()),
            options: self.options(),
        };
        f(&Run::new(&job, manifest, scratch, None, false)?)
    }
}

/// A gather task: donor files `donors` read once each, their slices handed to `sink` with
/// the base file they are for, in sections in output-row order. `scratch` is this task's own
/// directory for the bucketed requests, removed afterwards.
pub(super) fn gather_task(
    job: &TaskJob,
    donors: std::ops::Range<usize>,
    scratch: &Path,
    sink: &mut dyn FnMut(usize, RecordBatch) -> Result<(), AugmentError>,
) -> Result<MaterializeStats, AugmentError> {
    let manifest = Manifest::load(&job.data)?;
    std::fs::create_dir_all(scratch).map_err(crate::data::table::io_err(scratch))?;
    let result = job.with_run(&manifest, scratch, |run| {
        let mut stats = MaterializeStats::default();
        let index = index_windows(run, donors.clone(), &mut stats)?;
        let layout = SpillLayout::of(run)?;
        for d in donors {
            stats.add_seconds(&gather_sections(run, &index, &layout, d, &index.request_files[d], sink)?);
        }
        Ok(stats)
    });
    std::fs::remove_dir_all(scratch).map_err(crate::data::table::io_err(scratch))?;
    result
}

/// A splice task: the segments of base files `bases` spliced from `slices` (what the gather
/// tasks handed over for them, in any order; [`TaskJob::slice_schema`]) and written into the
/// job's staging directory. Returns the files written, for the table's manifest, and the
/// counts.
pub(super) fn splice_task(
    job: &TaskJob,
    bases: std::ops::Range<usize>,
    slices: &[RecordBatch],
) -> Result<(Vec<crate::data::table::ManifestFile>, MaterializeStats), AugmentError> {
    let manifest = Manifest::load(&job.data)?;
    let schema: SchemaRef = Arc::new(job.schema.clone());
    job.with_run(&manifest, Path::new(""), |run| {
        let mut stats = MaterializeStats::default();
        let index = index_windows(run, 0..0, &mut stats)?;
        let k = run.k as u64;
        let sorted = slices_by_output_row(run, slices)?;
        let out_rows = sorted.as_ref().map(|b| b.column(0).as_primitive::<UInt64Type>().values().to_vec());
        let mut cursor = run.plan_cursor();
        let mut files = Vec::new();
        let mut matched = 0;
        for (b, file) in manifest.files.iter().enumerate() {
            let plan = cursor.take_through(file.last_episode)?;
            if !bases.contains(&b) || plan.is_empty() {
                continue;
            }
            let (lo, hi) = (index.window_start[b] * k, index.window_start[b + 1] * k);
            let spilled: Vec<RecordBatch> = match (&sorted, &out_rows) {
                (Some(all), Some(rows)) => {
                    let (i, j) = (rows.partition_point(|&r| r < lo), rows.partition_point(|&r| r < hi));
                    vec![all.slice(i, j - i)]
                }
                _ => Vec::new(),
            };
            // One slice per swap and step: anything else means the shuffle sent this task
            // another task's slices or lost some.
            let received: usize = spilled.iter().map(RecordBatch::num_rows).sum();
            if received != plan.len() * run.k {
                return Err(AugmentError::Config(format!(
                    "internal error: the splice task of {} received {received} donor slices for its windows, expected {}; rerun augment",
                    file.path,
                    plan.len() * run.k
                )));
            }
            matched += received;
            let writer = TableWriter::segment(&job.staging, schema.clone(), job.options(), &segment_name(b))?;
            let base = SpliceBase { b, plan: &plan, spilled: &spilled, first_window: index.window_start[b] };
            let mut next_id = index.window_start[b];
            let (writer, write_seconds) = writer
                .write_behind(|tx| splice_base_file(run, &base, job.options(), &schema, &mut next_id, tx, &mut stats))?;
            stats.write_seconds += write_seconds;
            files.extend(writer.finish_segment()?);
        }
        let total = sorted.as_ref().map_or(0, RecordBatch::num_rows);
        crate::ensure!(
            matched == total,
            AugmentError::Config,
            "internal error: a splice task received {} donor slices for base files it does not splice; rerun augment",
            total - matched
        );
        Ok((files, stats))
    })
}

/// The slices of a splice task as one batch sorted by output row (`None` for none).
fn slices_by_output_row(run: &Run, slices: &[RecordBatch]) -> Result<Option<RecordBatch>, AugmentError> {
    let Some(first) = slices.first() else { return Ok(None) };
    let all = arrow::compute::concat_batches(&first.schema(), slices).map_err(arrow_err(run.plan_dir))?;
    let order = arrow::compute::sort_to_indices(all.column(0), None, None).map_err(arrow_err(run.plan_dir))?;
    Ok(Some(arrow::compute::take_record_batch(&all, &order).map_err(arrow_err(run.plan_dir))?))
}

/// One base file of the splice: its rows, their index, its plan rows and the donor slices
/// spilled for its windows.
struct BaseFile<'a> {
    batch: &'a RecordBatch,
    /// The rows of `batch` by (episode, t); it names the file in errors.
    rows: &'a RowIndex<'a>,
    plan: &'a [Swap],
    spilled: &'a [RecordBatch],
}

/// One chunk of counterfactual windows of base file `base`: the base rows taken, each swapped
/// entity's slices overwritten with the spilled donor slices, goals and rewards recomputed,
/// the windows replayed (when asked) and those above the replay threshold dropped, and the
/// provenance and replay columns appended. `first_window` numbers the chunk's windows in plan
/// order (the spill's keys); `next_id` is the next output window id. `None` when every window
/// was dropped.
fn splice_chunk(
    run: &Run,
    base: &BaseFile,
    chunk: &[Window],
    first_window: u64,
    next_id: &mut u64,
    schema: &SchemaRef,
    stats: &mut MaterializeStats,
) -> Result<Option<RecordBatch>, AugmentError> {
    let (k, path) = (run.k, base.rows.path);
    let has_goal = schema.field_with_name(tcols::ACHIEVED_GOAL).is_ok();
    let clock = std::time::Instant::now();
    let mut rows = Vec::with_capacity(chunk.len() * k);
    for win in chunk {
        for step in 0..k {
            rows.push(base.rows.row(win.episode, win.t + step as u32)?);
        }
    }
    // The state columns are copied once, straight from the base rows, into buffers
    // whose entity slices the donors then overwrite; the other columns are taken.
    let mut state: Vec<StateColumn> =
        run.columns.iter().map(|(name, slices)| StateColumn::gather(base.batch, name, slices.clone(), &rows)).collect();
    stats.take_seconds += clock.elapsed().as_secs_f64();
    let row0 = first_window * k as u64;
    splice_donors(&mut state, base.spilled, row0..row0 + rows.len() as u64, stats);
    let clock = std::time::Instant::now();
    let rows = UInt32Array::from(rows);
    let mut taken: Vec<ArrayRef> = Vec::with_capacity(base.batch.num_columns());
    for (field, column) in base.batch.schema().fields().iter().zip(base.batch.columns()) {
        taken.push(match state.iter().position(|c| c.name == field.name()) {
            Some(i) => state.swap_remove(i).into_array(field),
            None => take(column, &rows, None).map_err(arrow_err(path))?,
        });
    }
    let mut cf = RecordBatch::try_new(base.batch.schema(), taken).map_err(arrow_err(path))?;
    stats.take_seconds += clock.elapsed().as_secs_f64();
    let clock = std::time::Instant::now();
    if has_goal {
        cf = recompute_goals(run.spec, cf).map_err(arrow_err(path))?;
    }
    stats.splice_seconds += clock.elapsed().as_secs_f64();
    let (keep, replay_columns) = replay_chunk(run, &cf, base, chunk, stats)?;
    if keep.is_empty() {
        return Ok(None);
    }
    let clock = std::time::Instant::now();
    if keep.len() < chunk.len() {
        let rows = UInt32Array::from_iter_values(keep.iter().flat_map(|&w| (w * k..(w + 1) * k).map(|r| r as u32)));
        cf = arrow::compute::take_record_batch(&cf, &rows).map_err(arrow_err(path))?;
    }
    let mut cols = cf.columns().to_vec();
    cols.extend(provenance_columns(run, base.plan, chunk, &keep, next_id, stats));
    cols.extend(replay_columns.into_iter().flatten());
    let out_batch = RecordBatch::try_new(schema.clone(), cols).map_err(arrow_err(path))?;
    stats.windows += keep.len() as u64;
    stats.rows += (keep.len() * k) as u64;
    stats.splice_seconds += clock.elapsed().as_secs_f64();
    Ok(Some(out_batch))
}

/// Overwrites the swapped entities' slices of the chunk's state columns (output rows `rows`)
/// with the spilled donor slices.
fn splice_donors(
    state: &mut [StateColumn],
    spilled: &[RecordBatch],
    rows: std::ops::Range<u64>,
    stats: &mut MaterializeStats,
) {
    for all in spilled {
        let clock = std::time::Instant::now();
        // Spilled rows are in output-row order: this chunk's are one range.
        let out = all.column(0).as_primitive::<UInt64Type>().values();
        let (lo, hi) = (out.partition_point(|&r| r < rows.start), out.partition_point(|&r| r < rows.end));
        if lo == hi {
            continue;
        }
        let donors = all.slice(lo, hi - lo);
        let out_rows = donors.column(0).as_primitive::<UInt64Type>();
        let ents = donors.column(1).as_primitive::<UInt16Type>();
        for col in state.iter_mut() {
            let src = donors.column_by_name(col.name).expect("spill files hold every state column");
            col.splice_from(src, out_rows, ents, rows.start);
        }
        stats.splice_seconds += clock.elapsed().as_secs_f64();
    }
}

/// The exact replay of the chunk's counterfactual rows `cf`, when asked: the windows kept (all
/// of them, or those within `--max-replay-error`) and the replay columns of the kept windows.
/// Without a replay, every window and no columns.
fn replay_chunk(
    run: &Run,
    cf: &RecordBatch,
    base: &BaseFile,
    chunk: &[Window],
    stats: &mut MaterializeStats,
) -> Result<(Vec<usize>, Option<[ArrayRef; 2]>), AugmentError> {
    let mut keep: Vec<usize> = (0..chunk.len()).collect();
    let (Some(opts), Some(rs)) = (run.replay, stats.replay.as_mut()) else {
        return Ok((keep, None));
    };
    let clock = std::time::Instant::now();
    let n_ent = opts.replayer.entities();
    let errors = opts.replayer.errors(cf, run.k, base.rows.path)?;
    let worst: Vec<f32> = errors.chunks(n_ent).map(|e| e.iter().copied().fold(0f32, f32::max)).collect();
    rs.windows += chunk.len() as u64;
    rs.above_1mm_count += worst.iter().filter(|&&x| x > 1e-3).count() as u64;
    rs.above_1cm_count += worst.iter().filter(|&&x| x > 1e-2).count() as u64;
    if let Some(m) = opts.max_error {
        keep.retain(|&w| worst[w] <= m);
        for (win, _) in chunk.iter().zip(&worst).filter(|&(_, &x)| x > m) {
            rs.dropped_windows += 1;
            for s in &base.plan[win.swaps.clone()] {
                rs.dropped_by_entity[s.entity as usize] += 1;
            }
        }
    }
    rs.seconds += clock.elapsed().as_secs_f64();
    let columns = super::replay::columns(&errors, n_ent, &keep, run.k);
    Ok((keep, Some(columns)))
}

/// The provenance columns of the kept windows `keep` of `chunk`, per row: the output window
/// id (from `next_id`, which moves past them), the step, the copy, and per swapped entity its
/// name, donor episode and donor step.
fn provenance_columns(
    run: &Run,
    plan: &[Swap],
    chunk: &[Window],
    keep: &[usize],
    next_id: &mut u64,
    stats: &mut MaterializeStats,
) -> [ArrayRef; 6] {
    let (k, n) = (run.k, keep.len() * run.k);
    let mut window_ids = UInt64Builder::with_capacity(n);
    let mut steps = UInt32Builder::with_capacity(n);
    let mut copies = UInt32Builder::with_capacity(n);
    let mut names = ListBuilder::new(StringBuilder::new());
    let mut donor_eps = ListBuilder::new(UInt64Builder::new());
    let mut donor_ts = ListBuilder::new(UInt32Builder::new());
    for win in keep.iter().map(|&w| &chunk[w]) {
        for step in 0..k {
            window_ids.append_value(*next_id);
            steps.append_value(step as u32);
            copies.append_value(win.copy);
            for s in &plan[win.swaps.clone()] {
                names.values().append_value(&run.objects[s.entity as usize]);
                donor_eps.values().append_value(s.donor_episode);
                donor_ts.values().append_value(s.donor_t + step as u32);
            }
            names.append(true);
            donor_eps.append(true);
            donor_ts.append(true);
        }
        *next_id += 1;
        stats.swapped_entity_windows += win.swaps.len() as u64;
    }
    [
        Arc::new(window_ids.finish()),
        Arc::new(steps.finish()),
        Arc::new(copies.finish()),
        Arc::new(names.finish()),
        Arc::new(donor_eps.finish()),
        Arc::new(donor_ts.finish()),
    ]
}

fn arrow_err(path: &Path) -> impl Fn(arrow::error::ArrowError) -> AugmentError + '_ {
    move |e| AugmentError::Table(TableError::Invalid { path: path.to_path_buf(), message: e.to_string() })
}

/// Spill files are Arrow IPC: the gathered buffers as they are, no Parquet encoding.
fn write_spill(path: &Path, batch: &RecordBatch) -> Result<(), AugmentError> {
    let mut w = SpillWriter::create(path, &batch.schema())?;
    w.write(batch)?;
    w.finish()
}

/// A spill file written batch by batch (Arrow IPC file format, so batches can be read back by
/// index); under a temporary name until [`SpillWriter::finish`].
struct SpillWriter {
    path: PathBuf,
    tmp: PathBuf,
    writer: arrow_ipc::writer::FileWriter<std::io::BufWriter<std::fs::File>>,
    batches: usize,
}

impl SpillWriter {
    fn create(path: &Path, schema: &SchemaRef) -> Result<SpillWriter, AugmentError> {
        let tmp = path.with_extension("arrow.tmp");
        let file = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(crate::data::table::io_err(&tmp))?);
        let writer = arrow_ipc::writer::FileWriter::try_new(file, schema).map_err(|e| spill_write_err(&tmp, e))?;
        Ok(SpillWriter { path: path.to_path_buf(), tmp, writer, batches: 0 })
    }

    /// Appends a batch; returns its index in the file.
    fn write(&mut self, batch: &RecordBatch) -> Result<usize, AugmentError> {
        self.writer.write(batch).map_err(|e| spill_write_err(&self.tmp, e))?;
        self.batches += 1;
        Ok(self.batches - 1)
    }

    fn finish(mut self) -> Result<(), AugmentError> {
        self.writer.finish().map_err(|e| spill_write_err(&self.tmp, e))?;
        drop(self.writer);
        std::fs::rename(&self.tmp, &self.path).map_err(crate::data::table::io_err(&self.path))?;
        Ok(())
    }
}

fn spill_write_err(path: &Path, e: arrow::error::ArrowError) -> AugmentError {
    AugmentError::Table(TableError::Invalid {
        path: path.to_path_buf(),
        message: format!("writing the spill file: {e}"),
    })
}

/// Reads batches `indices` of a spill file.
fn read_spill_batches(path: &Path, indices: &[usize]) -> Result<Vec<RecordBatch>, AugmentError> {
    let file = std::io::BufReader::new(std::fs::File::open(path).map_err(crate::data::table::io_err(path))?);
    let invalid = |e: arrow::error::ArrowError| {
        AugmentError::Table(TableError::Invalid {
            path: path.to_path_buf(),
            message: format!("reading the spill file: {e}; rerun augment"),
        })
    };
    let mut reader = arrow_ipc::reader::FileReader::try_new(file, None).map_err(invalid)?;
    let mut out = Vec::with_capacity(indices.len());
    for &i in indices {
        reader.set_index(i).map_err(invalid)?;
        match reader.next() {
            Some(batch) => out.push(batch.map_err(invalid)?),
            None => return Err(invalid(arrow::error::ArrowError::IpcError(format!("batch {i} is missing")))),
        }
    }
    Ok(out)
}

/// Reads a spill file written by [`write_spill`] back (its one batch).
fn read_spill(path: &Path) -> Result<RecordBatch, AugmentError> {
    Ok(read_spill_batches(path, &[0])?.remove(0))
}

/// A fixed-size-list state column's values, copied out so entity slices can be overwritten.
enum Values {
    F32(Vec<f32>),
    F64(Vec<f64>),
}

struct StateColumn {
    name: &'static str,
    dim: usize,
    slices: Vec<Slice>,
    values: Values,
}

impl StateColumn {
    /// The full rows `rows` of column `name` of `batch`.
    fn gather(batch: &RecordBatch, name: &'static str, slices: Vec<Slice>, rows: &[u32]) -> StateColumn {
        fn go<T: Copy>(src: &[T], dim: usize, rows: &[u32]) -> Vec<T> {
            let mut out = Vec::with_capacity(rows.len() * dim);
            for &r in rows {
                out.extend_from_slice(&src[r as usize * dim..(r as usize + 1) * dim]);
            }
            out
        }
        let list = batch.column_by_name(name).expect("state column").as_fixed_size_list();
        let dim = list.value_length() as usize;
        let off = list.offset() * dim;
        let values = match list.value_type() {
            DataType::Float32 => {
                Values::F32(go(&list.values().as_primitive::<Float32Type>().values()[off..], dim, rows))
            }
            _ => Values::F64(go(&list.values().as_primitive::<Float64Type>().values()[off..], dim, rows)),
        };
        StateColumn { name, dim, slices, values }
    }

    /// Copies spilled row `i` (entity `ents[i]`'s slice, at offset 0) into that entity's slice
    /// of output row `out_rows[i] - row0`.
    fn splice_from(&mut self, donors: &ArrayRef, out_rows: &UInt64Array, ents: &UInt16Array, row0: u64) {
        let list = donors.as_fixed_size_list();
        let w = list.value_length() as usize;
        let off = list.offset() * w;
        match &mut self.values {
            Values::F32(v) => {
                let src = &list.values().as_primitive::<Float32Type>().values()[off..];
                splice(v, src, self.dim, w, &self.slices, out_rows, ents, row0)
            }
            Values::F64(v) => {
                let src = &list.values().as_primitive::<Float64Type>().values()[off..];
                splice(v, src, self.dim, w, &self.slices, out_rows, ents, row0)
            }
        }
    }

    /// The column as a fixed-size-list array of `field`'s type.
    fn into_array(self, field: &Field) -> ArrayRef {
        let item = match field.data_type() {
            DataType::FixedSizeList(f, _) => f.clone(),
            _ => unreachable!("state columns are fixed-size lists"),
        };
        let values: ArrayRef = match self.values {
            Values::F32(v) => Arc::new(Float32Array::from(v)),
            Values::F64(v) => Arc::new(Float64Array::from(v)),
        };
        Arc::new(FixedSizeListArray::new(item, self.dim as i32, values, None))
    }
}

/// Copies row `i` of `src` (`width` wide, entity `ents[i]`'s slice at offset 0) into that
/// entity's slice of row `out_rows[i] - row0` of `dst` (`dim` wide).
fn splice<T: Copy>(
    dst: &mut [T],
    src: &[T],
    dim: usize,
    width: usize,
    slices: &[Slice],
    out_rows: &UInt64Array,
    ents: &UInt16Array,
    row0: u64,
) {
    for i in 0..out_rows.len() {
        let r = (out_rows.value(i) - row0) as usize;
        let s = slices[ents.value(i) as usize];
        dst[r * dim + s.start..r * dim + s.end].copy_from_slice(&src[i * width..i * width + s.len()]);
    }
}

/// Entity `ents[i]`'s slice of row `rows[i]` of `list`, at offset 0 of a `width`-wide row.
fn gather_slices(
    list: &FixedSizeListArray,
    rows: &[u32],
    ents: &[u16],
    slices: &[Slice],
    width: usize,
    field: &Field,
) -> ArrayRef {
    fn go<T: Copy + Default>(
        src: &[T],
        dim: usize,
        rows: &[u32],
        ents: &[u16],
        slices: &[Slice],
        width: usize,
    ) -> Vec<T> {
        let mut out = vec![T::default(); rows.len() * width];
        for (i, (&r, &e)) in rows.iter().zip(ents).enumerate() {
            let s = slices[e as usize];
            let r = r as usize;
            out[i * width..i * width + s.len()].copy_from_slice(&src[r * dim + s.start..r * dim + s.end]);
        }
        out
    }
    let dim = list.value_length() as usize;
    let off = list.offset() * dim;
    let item = match field.data_type() {
        DataType::FixedSizeList(item, _) => item.clone(),
        _ => unreachable!("spill state columns are fixed-size lists"),
    };
    let values: ArrayRef = match list.value_type() {
        DataType::Float32 => Arc::new(Float32Array::from(go(
            &list.values().as_primitive::<Float32Type>().values()[off..],
            dim,
            rows,
            ents,
            slices,
            width,
        ))),
        _ => Arc::new(Float64Array::from(go(
            &list.values().as_primitive::<Float64Type>().values()[off..],
            dim,
            rows,
            ents,
            slices,
            width,
        ))),
    };
    Arc::new(FixedSizeListArray::new(item, width as i32, values, None))
}

/// Recomputes `achieved_goal` and `next_achieved_goal` from the (counterfactual) states and the
/// reward from the next achieved goal and the desired goal (docs/METHOD.md section 4).
fn recompute_goals(spec: &EnvSpec, batch: RecordBatch) -> Result<RecordBatch, arrow::error::ArrowError> {
    let schema = batch.schema();
    let g = spec.goal_dim();
    let goal_of = |col: &str| -> Vec<f32> {
        let list = batch.column_by_name(col).expect("obs column").as_fixed_size_list();
        let d = list.value_length() as usize;
        let vals = &list.values().as_primitive::<Float32Type>().values()[list.offset() * d..];
        (0..list.len()).flat_map(|r| spec.achieved_goal(&vals[r * d..(r + 1) * d])).collect()
    };
    let achieved = goal_of(tcols::OBS);
    let next_achieved = goal_of(tcols::NEXT_OBS);
    let desired = batch.column_by_name(tcols::DESIRED_GOAL).expect("desired goal").as_fixed_size_list();
    let dv = &desired.values().as_primitive::<Float32Type>().values()[desired.offset() * g..];
    let old_reward = batch.column_by_name(tcols::REWARD).expect("reward").as_primitive::<Float32Type>();
    let reward: Float32Array = (0..batch.num_rows())
        .map(|r| {
            spec.reward(&next_achieved[r * g..(r + 1) * g], &dv[r * g..(r + 1) * g]).unwrap_or(old_reward.value(r))
        })
        .collect::<Vec<f32>>()
        .into();
    let list = |name: &str, v: Vec<f32>| -> ArrayRef {
        let field = match schema.field_with_name(name).expect("goal column").data_type() {
            DataType::FixedSizeList(f, _) => f.clone(),
            _ => unreachable!(),
        };
        Arc::new(FixedSizeListArray::new(field, g as i32, Arc::new(Float32Array::from(v)), None))
    };
    let mut cols = batch.columns().to_vec();
    cols[schema.index_of(tcols::ACHIEVED_GOAL)?] = list(tcols::ACHIEVED_GOAL, achieved);
    cols[schema.index_of(tcols::NEXT_ACHIEVED_GOAL)?] = list(tcols::NEXT_ACHIEVED_GOAL, next_achieved);
    cols[schema.index_of(tcols::REWARD)?] = Arc::new(reward);
    RecordBatch::try_new(schema.clone(), cols)
}
