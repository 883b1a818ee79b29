//! Export: a job directory's transitions and counterfactuals as a dataset other tools load,
//! real and counterfactual episodes side by side, each counterfactual with its provenance
//! (docs/METHOD.md section 7, "Exports"). Three formats, one writer module each:
//! - [`minari`]: Minari 0.5's HDF5 storage (`minari.load_dataset`);
//! - [`minari_arrow`]: Minari's Arrow storage (`data_format = "arrow"`, minari >= 0.5.3);
//! - [`lerobot`]: a LeRobot v3.0 dataset (`meta/info.json`, `data/chunk-*/file-*.parquet`).
//!
//! What every format shares lives here: the flags, the tables read whole and checked (kind,
//! spec, counterfactuals derived from these transitions), the episodes (a real episode whole,
//! a counterfactual window as one episode, `--max-windows` thinning the windows evenly), and
//! each episode's arrays ([`EpisodeArrays`]): its T+1 observations in the chosen layout (the
//! first row's `obs`, then every row's `next_obs`: a table's rows chain, so each transition is
//! kept exactly), its T actions, rewards and flags, its goals and its provenance. The output
//! is built beside `--out` and moved into place whole; it replaces only an earlier export.

pub mod lerobot;
pub mod minari;
pub mod minari_arrow;

use crate::data::columns::{check_finite, column, fixed_size_list, primitive};
use crate::data::episode_index::EpisodeIndex;
use crate::data::table::{Manifest, OutputKind, TableError, check_output, read_table};
use arrow::array::{AsArray, BooleanArray, RecordBatch};
use arrow::datatypes::{Float32Type, UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use caiac_schemas::transitions as cols;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Output formats of `caiac export`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ExportFormat {
    /// Minari's HDF5 storage (`data/main_data.hdf5`).
    Minari,
    /// Minari's Arrow storage (`data/{episode}/` Arrow IPC files).
    MinariArrow,
    /// LeRobot v3.0 (`meta/`, `data/chunk-*/file-*.parquet`).
    Lerobot,
}

/// Which tables become episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Include {
    Real,
    Counterfactuals,
    Both,
}

/// The observation layout written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ObsLayout {
    /// The raw dataset's layout, from the spec's `[source]` table (canonical when it has none).
    Source,
    /// The pipeline's canonical entity layout.
    Canonical,
}

/// The flags of `caiac export`, with their defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields)]
pub struct ExportConfig {
    /// Output format.
    #[arg(long, value_enum, default_value_t = ExportFormat::Minari)]
    pub format: ExportFormat,
    /// Job directory holding `transitions/` (and `counterfactuals/`).
    #[arg(long)]
    pub dir: PathBuf,
    /// Output dataset directory (Minari: `OUT/data/main_data.hdf5` and `OUT/data/metadata.json`;
    /// Minari Arrow: `OUT/data/{episode}/`; LeRobot: `OUT/meta/` and `OUT/data/`).
    #[arg(long)]
    pub out: PathBuf,
    /// Which rows become episodes: the real transitions, the counterfactual windows, or both.
    #[arg(long, value_enum, default_value_t = Include::Both)]
    pub include: Include,
    /// Observation layout: the dataset's source layout or the canonical one.
    #[arg(long, value_enum, default_value_t = ObsLayout::Source)]
    pub layout: ObsLayout,
    /// Dataset id (`namespace/name-vN`); default `caiac/{env}-{job directory name}-v0` (LeRobot
    /// records it as the dataset's repo id, without the version).
    #[arg(long)]
    pub dataset_id: Option<String>,
    /// Export at most this many counterfactual windows, evenly spaced in table order (every
    /// episode costs about 12 kB of HDF5 metadata, on disk and in memory while the file is built).
    #[arg(long)]
    pub max_windows: Option<usize>,
    /// LeRobot: frames per second recorded in `meta/info.json`; default the spec's
    /// `[lerobot] fps`, else the simulator's step rate.
    #[arg(long)]
    #[serde(default)]
    pub fps: Option<u32>,
}

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{0}")]
    Table(#[from] TableError),
    /// Bad input or output path: the message names it and what to do.
    #[error("{0}")]
    Input(String),
    #[error("cannot write the exported dataset {path}: {message}")]
    Write { path: PathBuf, message: String },
}

crate::blame!(ExportError { user: [Input], wrapped: [Table] });

fn input_error(path: &Path, message: String) -> ExportError {
    ExportError::Input(format!("{}: {message}", path.display()))
}

/// A failure to encode the output (HDF5, Parquet, Arrow) of the export to `config.out`.
fn write_error(config: &ExportConfig, e: impl std::fmt::Display) -> ExportError {
    ExportError::Write { path: config.out.clone(), message: e.to_string() }
}

/// What an export wrote.
#[derive(Debug, Clone, Serialize)]
pub struct ExportSummary {
    pub dataset_id: String,
    pub real_episodes: u64,
    pub counterfactual_episodes: u64,
    pub total_steps: u64,
    pub bytes: u64,
    pub out: PathBuf,
}

/// One episode to write: its rows in a table batch and where it came from.
pub(crate) struct EpisodeRows<'a> {
    batch: &'a RecordBatch,
    rows: std::ops::Range<usize>,
    kind: &'static str,
}

/// Checks a Minari dataset id: `[NAMESPACE/]NAME-vVERSION`, each part of letters, digits and
/// `_ - . :`, as `minari.load_dataset` accepts it.
fn check_dataset_id(id: &str) -> Result<(), String> {
    let (name, version) = id.rsplit_once("-v").ok_or("expected NAMESPACE/NAME-vVERSION, e.g. caiac/push2-demo-v0")?;
    if version.is_empty() || !version.bytes().all(|b| b.is_ascii_digit()) {
        return Err(format!("the version after `-v` must be a number, not `{version}`"));
    }
    for part in name.split('/') {
        let valid = !part.is_empty()
            && part != "."
            && part != ".."
            && part.bytes().all(|b| b.is_ascii_alphanumeric() || b"_-.:".contains(&b));
        if !valid {
            return Err(format!(
                "`{part}` is not a valid part of a dataset id (letters, digits and _ - . : only, no empty or dot parts)"
            ));
        }
    }
    Ok(())
}

/// One table of the export, read whole: which kind of episodes it gives (`real` or
/// `counterfactual`), where it is, its manifest and its batches (one per file).
pub(crate) struct LoadedTable {
    kind: &'static str,
    dir: PathBuf,
    manifest: Manifest,
    batches: Vec<RecordBatch>,
}

/// Runs the export of `config.dir`'s tables into `config.out`.
pub fn run(spec: &EnvSpec, config: &ExportConfig) -> Result<ExportSummary, ExportError> {
    let source = check_flags(spec, config)?;
    // Replaces only an earlier export (or an empty directory), never inside the job directory.
    let kind = match config.format {
        ExportFormat::Minari => OutputKind::MinariExport,
        ExportFormat::MinariArrow | ExportFormat::Lerobot => OutputKind::ListedExport,
    };
    let _lock = check_output(&config.out, kind, &[&config.dir])?;
    let loaded = load_tables(spec, config)?;
    let episodes = collect_episodes(&loaded, config)?;
    let dataset_id = config.dataset_id.clone().unwrap_or_else(|| {
        let job = std::fs::canonicalize(&config.dir)
            .ok()
            .and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "job".into());
        format!("caiac/{}-{job}-v0", spec.name)
    });
    let export = Export { spec, config, source, dataset_id: &dataset_id, loaded: &loaded, episodes: &episodes };
    let written = match config.format {
        ExportFormat::Minari => minari::write(&export)?,
        ExportFormat::MinariArrow => minari_arrow::write(&export)?,
        ExportFormat::Lerobot => lerobot::write(&export)?,
    };
    Ok(ExportSummary {
        dataset_id,
        real_episodes: written.real,
        counterfactual_episodes: written.counterfactual,
        total_steps: written.total_steps,
        bytes: written.bytes,
        out: config.out.clone(),
    })
}

/// Everything a format's writer needs: the spec and flags, the observation layout written
/// (the spec's source layout, or `None` for the canonical one), the dataset id, the tables and
/// the episodes in export order.
pub(crate) struct Export<'a> {
    pub spec: &'a EnvSpec,
    pub config: &'a ExportConfig,
    pub source: Option<&'a caiac_schemas::SourceLayout>,
    pub dataset_id: &'a str,
    pub loaded: &'a [LoadedTable],
    pub episodes: &'a [EpisodeRows<'a>],
}

impl Export<'_> {
    /// Width of the observation vector written.
    pub fn obs_width(&self) -> usize {
        self.source.map_or(self.spec.obs_dim, |s| s.obs_dim)
    }

    /// `source` or `canonical`, as the metadata records the layout.
    pub fn layout_name(&self) -> &'static str {
        if self.source.is_some() { "source" } else { "canonical" }
    }

    /// Episode `i`'s arrays, read from its table.
    pub fn arrays(&self, i: usize) -> Result<EpisodeArrays, ExportError> {
        let ep = &self.episodes[i];
        let table =
            self.loaded.iter().find(|t| t.kind == ep.kind).map_or(self.config.dir.as_path(), |t| t.dir.as_path());
        EpisodeArrays::read(self.spec, self.source, ep, table)
    }

    /// The `caiac` object every format's metadata carries: the env spec, the layout, the
    /// tables exported (path and content hash) and the episode counts.
    pub fn caiac_metadata(&self, written: &Written) -> serde_json::Value {
        serde_json::json!({
            "env": self.spec.name,
            "spec_hash": self.spec.content_hash(),
            "layout": self.layout_name(),
            "tables": self.loaded.iter().map(|t| serde_json::json!({
                "kind": t.kind, "path": t.dir.display().to_string(), "content_hash": t.manifest.content_hash()
            })).collect::<Vec<_>>(),
            "real_episodes": written.real,
            "counterfactual_episodes": written.counterfactual,
        })
    }

    /// One line saying what the dataset holds, for the formats' description fields.
    pub fn description(&self, written: &Written) -> String {
        format!(
            "Exported by caiac from {} (env spec `{}`, {} layout): {} real episodes, {} counterfactual windows",
            self.config.dir.display(),
            self.spec.name,
            self.layout_name(),
            written.real,
            written.counterfactual
        )
    }
}

/// What a writer wrote.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Written {
    pub real: u64,
    pub counterfactual: u64,
    pub total_steps: u64,
    /// Bytes of data files written.
    pub bytes: u64,
}

impl Written {
    /// Counts one episode of `kind` with `steps` transitions.
    pub fn count(&mut self, kind: &str, steps: usize) {
        self.total_steps += steps as u64;
        if kind == "real" {
            self.real += 1;
        } else {
            self.counterfactual += 1;
        }
    }
}

/// Checks the flags before anything is read: the observation layout the spec can give (its
/// source layout, or none for the canonical one) and the dataset id.
fn check_flags<'a>(
    spec: &'a EnvSpec,
    config: &ExportConfig,
) -> Result<Option<&'a caiac_schemas::SourceLayout>, ExportError> {
    let source = match config.layout {
        ObsLayout::Source => spec.source.as_ref(),
        ObsLayout::Canonical => None,
    };
    if let Some(s) = source
        && let Err(why) = s.to_source(&vec![0.0; spec.obs_dim])
    {
        return Err(input_error(
            &config.dir,
            format!("env spec `{}`: {why}; export with --layout canonical", spec.name),
        ));
    }
    if let Some(id) = &config.dataset_id
        && let Err(why) = check_dataset_id(id)
    {
        return Err(input_error(&config.dir, format!("--dataset-id `{id}`: {why}")));
    }
    Ok(source)
}

/// Reads the included tables whole, each checked to be of its kind and of this env spec, and
/// counterfactuals checked to be derived from these transitions (those of another dataset
/// would be exported as if they were this one's).
fn load_tables(spec: &EnvSpec, config: &ExportConfig) -> Result<Vec<LoadedTable>, ExportError> {
    let mut tables: Vec<(&'static str, PathBuf)> = Vec::new();
    if config.include != Include::Counterfactuals {
        tables.push(("real", config.dir.join("transitions")));
    }
    if config.include != Include::Real {
        tables.push(("counterfactual", config.dir.join("counterfactuals")));
    }
    let mut loaded = Vec::new();
    for (kind, dir) in tables {
        if !Manifest::exists(&dir) {
            return Err(input_error(
                &dir,
                "has no table manifest; run the job (or `caiac augment`) first, or choose --include".into(),
            ));
        }
        let (manifest, batches) = read_table(&dir)?;
        manifest.check_table(if kind == "real" { "transitions" } else { "counterfactuals" }, &dir)?;
        manifest.check_spec(spec, &dir)?;
        loaded.push(LoadedTable { kind, dir, manifest, batches });
    }
    if let [real, cf] = loaded.as_slice() {
        cf.manifest.check_derived_from(&cf.dir, "transitions", &real.manifest.content_hash(), &real.dir)?;
    }
    Ok(loaded)
}

/// Episodes: consecutive rows of one episode (real) or one window (counterfactual), the
/// counterfactual windows thinned to `--max-windows`. The real rows' layout (each episode
/// whole, in one file, t = 0, 1, ...) and every float being finite are checked first: a
/// Minari episode is exactly one table episode.
fn collect_episodes<'a>(loaded: &'a [LoadedTable], config: &ExportConfig) -> Result<Vec<EpisodeRows<'a>>, ExportError> {
    let mut episodes = Vec::new();
    for table in loaded {
        let mut rows = table_episodes(table)?;
        let windows = rows.len();
        if table.kind == "counterfactual"
            && let Some(max) = config.max_windows
            && max < windows
        {
            rows = rows
                .into_iter()
                .enumerate()
                .filter(|(i, _)| i * max / windows != (i + 1) * max / windows)
                .map(|(_, e)| e)
                .collect();
        }
        episodes.extend(rows);
    }
    if episodes.is_empty() {
        return Err(input_error(&config.dir, "the tables hold no rows to export".into()));
    }
    Ok(episodes)
}

/// One table's episodes (real) or windows (counterfactual), in table order.
fn table_episodes(table: &LoadedTable) -> Result<Vec<EpisodeRows<'_>>, ExportError> {
    let LoadedTable { kind, dir, manifest, batches } = table;
    let key = if *kind == "real" { cols::EPISODE } else { "window" };
    let mut episodes = Vec::new();
    let mut index = EpisodeIndex::new();
    let mut windows_seen = std::collections::HashSet::new();
    for (batch, file) in batches.iter().zip(&manifest.files) {
        let path = dir.join(&file.path);
        check_finite(batch, &path)?;
        let ids = primitive::<UInt64Type>(batch, key, dir)?.values();
        if *kind == "real" {
            let ts = primitive::<UInt32Type>(batch, cols::T, &path)?.values();
            if ts.first().is_some_and(|&t| t != 0) {
                return Err(crate::invalid!(
                    path,
                    "episode {} starts at t = {} in this file; each episode lies whole in one file (redo the table)",
                    ids[0],
                    ts[0]
                )
                .into());
            }
            index.extend(ids, ts, &path)?;
        }
        let mut start = 0;
        for r in 1..=ids.len() {
            if r == ids.len() || ids[r] != ids[start] {
                // (The real rows' repeats were refused by the index above.)
                if *kind != "real" && !windows_seen.insert(ids[start]) {
                    return Err(crate::invalid!(
                        path,
                        "window {} appears again at row {start} after other windows; a counterfactual table holds each window's rows together (redo augment)",
                        ids[start]
                    )
                    .into());
                }
                episodes.push(EpisodeRows { batch, rows: start..r, kind });
                start = r;
            }
        }
    }
    Ok(episodes)
}

/// One episode's arrays as every format writes them: T transitions, T+1 observations.
pub(crate) struct EpisodeArrays {
    /// `real` or `counterfactual`.
    pub kind: &'static str,
    /// T, the episode's transitions.
    pub steps: usize,
    /// (T+1) x obs width, in the layout written: the first row's `obs`, then each row's
    /// `next_obs`.
    pub observation: Vec<f32>,
    /// T x action dim.
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// (T+1) x goal dim each; empty for specs without goals. The achieved goals are the first
    /// row's and then each row's next one; the last desired goal repeats the last row's.
    pub achieved_goal: Vec<f32>,
    pub desired_goal: Vec<f32>,
    pub provenance: Provenance,
}

/// Where an exported episode came from.
#[derive(Debug, Clone, Default)]
pub(crate) struct Provenance {
    /// The table's episode id; for a counterfactual, its base episode.
    pub episode: u64,
    /// Counterfactuals only: the window's id, its first step in the base episode, its copy,
    /// and per swapped entity its donor episode and the donor's step at the window's start.
    pub window: Option<Window>,
}

/// A counterfactual window's provenance, from its first row.
#[derive(Debug, Clone, Default)]
pub(crate) struct Window {
    pub window: u64,
    pub t: u32,
    pub copy: u32,
    pub swapped_entities: Vec<String>,
    pub donor_episode: Vec<u64>,
    pub donor_t: Vec<u32>,
}

impl EpisodeArrays {
    /// Reads one episode's rows from its batch, observations turned into the source layout
    /// when `source` is given.
    fn read(
        spec: &EnvSpec,
        source: Option<&caiac_schemas::SourceLayout>,
        ep: &EpisodeRows,
        table: &Path,
    ) -> Result<EpisodeArrays, ExportError> {
        let (b, rows) = (ep.batch, ep.rows.clone());
        let od = spec.obs_dim;
        let (_, obs) = fixed_size_list::<Float32Type>(b, cols::OBS, table, Some(od))?;
        let (_, next_obs) = fixed_size_list::<Float32Type>(b, cols::NEXT_OBS, table, Some(od))?;
        let (_, actions) = fixed_size_list::<Float32Type>(b, cols::ACTION, table, Some(spec.action_dim))?;
        let rewards = primitive::<Float32Type>(b, cols::REWARD, table)?.values();
        let terminated = column::<BooleanArray>(b, cols::TERMINATED, table)?;
        let truncated = column::<BooleanArray>(b, cols::TRUNCATED, table)?;
        let canonical_rows = std::iter::once(&obs.values()[rows.start * od..(rows.start + 1) * od])
            .chain(rows.clone().map(|r| &next_obs.values()[r * od..(r + 1) * od]));
        let mut observation = Vec::with_capacity((rows.len() + 1) * source.map_or(od, |s| s.obs_dim));
        for row in canonical_rows {
            match source {
                Some(s) => observation.extend(s.to_source(row).map_err(|m| input_error(table, m))?),
                None => observation.extend_from_slice(row),
            }
        }
        let ad = spec.action_dim;
        let flags = |a: &BooleanArray| -> Vec<bool> { rows.clone().map(|i| a.value(i)).collect() };
        let mut arrays = EpisodeArrays {
            kind: ep.kind,
            steps: rows.len(),
            observation,
            actions: actions.values()[rows.start * ad..rows.end * ad].to_vec(),
            rewards: rewards[rows.clone()].to_vec(),
            terminated: flags(terminated),
            truncated: flags(truncated),
            achieved_goal: Vec::new(),
            desired_goal: Vec::new(),
            provenance: Provenance {
                episode: primitive::<UInt64Type>(b, cols::EPISODE, table)?.value(rows.start),
                window: None,
            },
        };
        if ep.kind == "counterfactual" {
            arrays.provenance.window = Some(Window::read(b, rows.start, table)?);
        }
        if spec.goal.is_some() {
            let g = spec.goal_dim();
            let (_, achieved) = fixed_size_list::<Float32Type>(b, cols::ACHIEVED_GOAL, table, Some(g))?;
            let (_, next_achieved) = fixed_size_list::<Float32Type>(b, cols::NEXT_ACHIEVED_GOAL, table, Some(g))?;
            let (_, desired) = fixed_size_list::<Float32Type>(b, cols::DESIRED_GOAL, table, Some(g))?;
            arrays.achieved_goal = achieved.values()[rows.start * g..(rows.start + 1) * g].to_vec();
            arrays.achieved_goal.extend_from_slice(&next_achieved.values()[rows.start * g..rows.end * g]);
            arrays.desired_goal = desired.values()[rows.start * g..rows.end * g].to_vec();
            arrays.desired_goal.extend_from_slice(&desired.values()[(rows.end - 1) * g..rows.end * g]);
        }
        Ok(arrays)
    }
}

impl Window {
    fn read(b: &RecordBatch, row: usize, table: &Path) -> Result<Window, ExportError> {
        let list = |name: &str| -> Result<arrow::array::ArrayRef, ExportError> {
            Ok(column::<arrow::array::ListArray>(b, name, table)?.value(row))
        };
        let names = list("swapped_entities")?;
        Ok(Window {
            window: primitive::<UInt64Type>(b, "window", table)?.value(row),
            t: primitive::<UInt32Type>(b, cols::T, table)?.value(row),
            copy: primitive::<UInt32Type>(b, "copy", table)?.value(row),
            swapped_entities: names.as_string::<i32>().iter().map(|s| s.unwrap_or("").to_string()).collect(),
            donor_episode: list("donor_episode")?.as_primitive::<UInt64Type>().values().to_vec(),
            donor_t: list("donor_t")?.as_primitive::<UInt32Type>().values().to_vec(),
        })
    }
}

/// A listed export being built (Minari Arrow, LeRobot): files are written into a staging
/// directory beside `--out`; [`ListedOutput::finish`] writes the listing
/// ([`EXPORT_LISTING`](crate::data::output::EXPORT_LISTING)) and moves the whole into place,
/// replacing an earlier export whole. Dropped before that, it removes the staging directory.
pub(crate) struct ListedOutput {
    staging: crate::data::output::Staging,
    files: Vec<String>,
    bytes: u64,
}

impl ListedOutput {
    pub fn create(config: &ExportConfig) -> Result<ListedOutput, ExportError> {
        Ok(ListedOutput { staging: crate::data::output::Staging::dir(&config.out)?, files: Vec::new(), bytes: 0 })
    }

    /// Writes `bytes` at `rel` (a `/`-separated relative path) inside the export.
    pub fn write(&mut self, rel: &str, bytes: &[u8]) -> Result<(), ExportError> {
        let path = self.staging.as_path().join(rel);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(crate::data::table::io_err(parent))?;
        }
        std::fs::write(&path, bytes).map_err(crate::data::table::io_err(&path))?;
        self.files.push(rel.to_string());
        self.bytes += bytes.len() as u64;
        Ok(())
    }

    /// Writes a JSON file (pretty-printed, as the formats' own tools write theirs).
    pub fn write_json(&mut self, rel: &str, value: &serde_json::Value) -> Result<(), ExportError> {
        let text = serde_json::to_string_pretty(value).expect("JSON values serialize");
        self.write(rel, text.as_bytes())
    }

    /// Bytes written so far.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Writes the listing and moves the export into place.
    pub fn finish(mut self, config: &ExportConfig) -> Result<(), ExportError> {
        let files = std::mem::take(&mut self.files);
        let listing = serde_json::json!({ "written_by": "caiac export", "files": files });
        let path = self.staging.as_path().join(crate::data::output::EXPORT_LISTING);
        std::fs::write(&path, serde_json::to_string_pretty(&listing).expect("JSON values serialize"))
            .map_err(crate::data::table::io_err(&path))?;
        crate::data::table::move_into_place(self.staging.as_path(), &config.out, OutputKind::ListedExport)?;
        self.staging.keep();
        Ok(())
    }
}
