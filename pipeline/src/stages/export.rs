//! Export: a job directory's transitions and counterfactuals as a Minari dataset, so that
//! offline-RL users load real plus counterfactual episodes with `minari.load_dataset`
//! (docs/METHOD.md section 7, "Minari export").
//!
//! Layout written (Minari 0.5's HDF5 storage, key for key):
//! - `OUT/data/main_data.hdf5`: one group `episode_{i}` per episode, `i` = 0, 1, ... (real
//!   episodes first, in table order, then one episode per counterfactual window, in table order),
//!   with attributes `id` and `total_steps`, datasets `actions` (T x action_dim, float32),
//!   `rewards` (T, float64), `terminations` and `truncations` (T, bool), an empty `infos` group,
//!   and `observations`: a dataset (T+1 x obs) for specs without goals, else a group with
//!   `observation`, `achieved_goal` and `desired_goal` (float64), where the goals are themselves
//!   groups of per-task datasets when the spec declares `source.goal_groups`.
//! - `OUT/data/metadata.json`: `dataset_id`, `total_episodes`, `total_steps`, `data_format`,
//!   `observation_space` and `action_space` (Gymnasium spaces serialized as Minari does),
//!   `minari_version`, and a `caiac` object naming the job's tables and the spec.
//!
//! Observations are written in the source layout (`--layout source`, the default: derived dims
//! recomputed from the canonical values, see [`caiac_schemas::SourceLayout::to_source`]) or in
//! the canonical one. The T+1 observations of an episode are its first row's `obs` followed by
//! every row's `next_obs` (a table's rows chain, so each row's transition is kept exactly); the
//! last desired goal repeats the last row's. Each episode's provenance is in its group's
//! attributes: `caiac_kind` (`real` / `counterfactual`) and `caiac_episode` (the table's episode
//! id; for a counterfactual, its base episode), and for counterfactuals `caiac_t` (the base
//! window's first step), `caiac_window`, `caiac_copy`, `caiac_swapped_entities` (comma-separated)
//! and `caiac_donor_episode` / `caiac_donor_t` (per swapped entity, at the window's first step).
//! The whole file is built in memory (8 bytes per value plus about 12 kB of HDF5 metadata per
//! episode; `--max-windows` bounds the counterfactual episodes) and moved into place whole.

use crate::data::columns::{check_finite, column, fixed_size_list, primitive};
use crate::data::episode_index::EpisodeIndex;
use crate::data::table::{Manifest, OutputKind, TableError, check_output, io_err, move_into_place, read_table};
use arrow::array::{AsArray, BooleanArray, RecordBatch};
use arrow::datatypes::{Float32Type, UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use caiac_schemas::transitions as cols;
use hdf5_pure::{AttrValue, EnumTypeBuilder, FileBuilder, GroupBuilder, make_i8_type};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Minari version whose storage layout the export writes (and the tests read back with).
pub const MINARI_VERSION: &str = "0.5.3";

/// Output formats of `caiac export`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ExportFormat {
    Minari,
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
    /// Output dataset directory (Minari: `OUT/data/main_data.hdf5` and `OUT/data/metadata.json`).
    #[arg(long)]
    pub out: PathBuf,
    /// Which rows become episodes: the real transitions, the counterfactual windows, or both.
    #[arg(long, value_enum, default_value_t = Include::Both)]
    pub include: Include,
    /// Observation layout: the dataset's source layout or the canonical one.
    #[arg(long, value_enum, default_value_t = ObsLayout::Source)]
    pub layout: ObsLayout,
    /// Minari dataset id (`namespace/name-vN`); default `caiac/{env}-{job directory name}-v0`.
    #[arg(long)]
    pub dataset_id: Option<String>,
    /// Export at most this many counterfactual windows, evenly spaced in table order (every
    /// episode costs about 12 kB of HDF5 metadata, on disk and in memory while the file is built).
    #[arg(long)]
    pub max_windows: Option<usize>,
}

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{0}")]
    Table(#[from] TableError),
    /// Bad input or output path: the message names it and what to do.
    #[error("{0}")]
    Input(String),
    #[error("cannot write the Minari dataset {path}: {message}")]
    Write { path: PathBuf, message: String },
}

crate::blame!(ExportError { user: [Input], wrapped: [Table] });

fn input_error(path: &Path, message: String) -> ExportError {
    ExportError::Input(format!("{}: {message}", path.display()))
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
struct EpisodeRows<'a> {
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
struct LoadedTable {
    kind: &'static str,
    dir: PathBuf,
    manifest: Manifest,
    batches: Vec<RecordBatch>,
}

/// The HDF5 file, built in memory, and the episodes and steps it holds.
struct Hdf5File {
    bytes: Vec<u8>,
    episodes: usize,
    real: u64,
    counterfactual: u64,
    total_steps: u64,
}

/// Runs the export of `config.dir`'s tables into `config.out`.
pub fn run(spec: &EnvSpec, config: &ExportConfig) -> Result<ExportSummary, ExportError> {
    let source = check_flags(spec, config)?;
    // Replaces only an earlier export (or an empty directory), never inside the job directory.
    let _lock = check_output(&config.out, OutputKind::MinariExport, &[&config.dir])?;
    let loaded = load_tables(spec, config)?;
    let episodes = collect_episodes(&loaded, config)?;
    let dataset_id = config.dataset_id.clone().unwrap_or_else(|| {
        let job = std::fs::canonicalize(&config.dir)
            .ok()
            .and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "job".into());
        format!("caiac/{}-{job}-v0", spec.name)
    });
    let obs_width = source.map_or(spec.obs_dim, |s| s.obs_dim);
    let file = build_file(spec, config, source, obs_width, &loaded, &episodes)?;
    let metadata = minari_metadata(spec, config, source, obs_width, &dataset_id, &loaded, &file);
    write_dataset(config, &file.bytes, &metadata)?;
    Ok(ExportSummary {
        dataset_id,
        real_episodes: file.real,
        counterfactual_episodes: file.counterfactual,
        total_steps: file.total_steps,
        bytes: file.bytes.len() as u64,
        out: config.out.clone(),
    })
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

/// Builds the HDF5 file in memory: one `episode_{i}` group per episode, in order.
fn build_file(
    spec: &EnvSpec,
    config: &ExportConfig,
    source: Option<&caiac_schemas::SourceLayout>,
    obs_width: usize,
    loaded: &[LoadedTable],
    episodes: &[EpisodeRows],
) -> Result<Hdf5File, ExportError> {
    let mut file = FileBuilder::new();
    let bools = EnumTypeBuilder::with_base(make_i8_type())
        .value("FALSE", 0)
        .value("TRUE", 1)
        .build()
        .map_err(|e| ExportError::Write { path: config.out.clone(), message: e.to_string() })?;
    let (mut real, mut counterfactual, mut total_steps) = (0u64, 0u64, 0u64);
    for (id, ep) in episodes.iter().enumerate() {
        let table = loaded.iter().find(|t| t.kind == ep.kind).map(|t| t.dir.as_path()).unwrap_or(&config.dir);
        let group = episode_group(&mut file, spec, source, obs_width, id as u64, ep, table, &bools)?;
        file.add_group(group.finish());
        total_steps += ep.rows.len() as u64;
        if ep.kind == "real" {
            real += 1;
        } else {
            counterfactual += 1;
        }
    }
    let bytes = file.finish().map_err(|e| ExportError::Write { path: config.out.clone(), message: e.to_string() })?;
    Ok(Hdf5File { bytes, episodes: episodes.len(), real, counterfactual, total_steps })
}

/// `metadata.json`: the dataset as Minari describes it, and a `caiac` object naming the job's
/// tables and the spec.
fn minari_metadata(
    spec: &EnvSpec,
    config: &ExportConfig,
    source: Option<&caiac_schemas::SourceLayout>,
    obs_width: usize,
    dataset_id: &str,
    loaded: &[LoadedTable],
    file: &Hdf5File,
) -> serde_json::Value {
    let (real, counterfactual) = (file.real, file.counterfactual);
    serde_json::json!({
        "dataset_id": dataset_id,
        "total_episodes": file.episodes,
        "total_steps": file.total_steps,
        "data_format": "hdf5",
        "observation_space": observation_space(spec, obs_width),
        "action_space": box_space("float32", spec.action_dim, Some((&spec.action_low, &spec.action_high))),
        "minari_version": MINARI_VERSION,
        "dataset_size": (file.bytes.len() as f64 / 1e6 * 100.0).round() / 100.0,
        "algorithm_name": "caiac",
        "description": format!(
            "Exported by caiac from {} (env spec `{}`, {} layout): {real} real episodes, {counterfactual} counterfactual windows",
            config.dir.display(),
            spec.name,
            if source.is_some() { "source" } else { "canonical" }
        ),
        "caiac": {
            "env": spec.name,
            "spec_hash": spec.content_hash(),
            "layout": if source.is_some() { "source" } else { "canonical" },
            "tables": loaded.iter().map(|t| serde_json::json!({
                "kind": t.kind, "path": t.dir.display().to_string(), "content_hash": t.manifest.content_hash()
            })).collect::<Vec<_>>(),
            "real_episodes": real,
            "counterfactual_episodes": counterfactual,
        },
    })
}

/// Writes `data/main_data.hdf5` and `data/metadata.json` beside the output and moves them
/// into place whole.
fn write_dataset(config: &ExportConfig, bytes: &[u8], metadata: &serde_json::Value) -> Result<(), ExportError> {
    let staging = crate::data::output::Staging::dir(&config.out)?;
    let tmp = staging.as_path().to_path_buf();
    let data = tmp.join("data");
    std::fs::create_dir_all(&data).map_err(io_err(&data))?;
    let h5 = data.join("main_data.hdf5");
    std::fs::write(&h5, bytes).map_err(io_err(&h5))?;
    let meta = data.join("metadata.json");
    let text = serde_json::to_string_pretty(metadata).expect("metadata serializes");
    std::fs::write(&meta, text).map_err(io_err(&meta))?;
    move_into_place(&tmp, &config.out, OutputKind::MinariExport)?;
    staging.keep();
    Ok(())
}

/// One `episode_{id}` group.
#[allow(clippy::too_many_arguments)]
fn episode_group(
    file: &mut FileBuilder,
    spec: &EnvSpec,
    source: Option<&caiac_schemas::SourceLayout>,
    obs_width: usize,
    id: u64,
    ep: &EpisodeRows,
    table: &Path,
    bools: &hdf5_pure::Datatype,
) -> Result<GroupBuilder, ExportError> {
    let b = ep.batch;
    let rows = ep.rows.clone();
    let t = rows.len();
    let od = spec.obs_dim;
    let (_, obs) = fixed_size_list::<Float32Type>(b, cols::OBS, table, Some(od))?;
    let (_, next_obs) = fixed_size_list::<Float32Type>(b, cols::NEXT_OBS, table, Some(od))?;
    let (_, actions) = fixed_size_list::<Float32Type>(b, cols::ACTION, table, Some(spec.action_dim))?;
    let rewards = primitive::<Float32Type>(b, cols::REWARD, table)?.values();
    let terminated = column::<BooleanArray>(b, cols::TERMINATED, table)?;
    let truncated = column::<BooleanArray>(b, cols::TRUNCATED, table)?;

    // T+1 observations: the first row's obs, then each row's next_obs.
    let canonical_rows = std::iter::once(&obs.values()[rows.start * od..(rows.start + 1) * od])
        .chain(rows.clone().map(|r| &next_obs.values()[r * od..(r + 1) * od]));
    let mut observation = Vec::with_capacity((t + 1) * obs_width);
    for row in canonical_rows {
        match source {
            Some(s) => {
                observation.extend(s.to_source(row).map_err(|m| input_error(table, m))?.into_iter().map(f64::from))
            }
            None => observation.extend(row.iter().map(|&v| f64::from(v))),
        }
    }

    let mut group = file.create_group(&format!("episode_{id}"));
    group.set_attr("id", AttrValue::I64(id as i64));
    group.set_attr("total_steps", AttrValue::I64(t as i64));
    group.set_attr("caiac_kind", AttrValue::VarLenString(ep.kind.to_string()));
    let episode = primitive::<UInt64Type>(b, cols::EPISODE, table)?.value(rows.start);
    group.set_attr("caiac_episode", AttrValue::I64(episode as i64));
    if ep.kind == "counterfactual" {
        counterfactual_attrs(&mut group, b, rows.start, table)?;
    }

    let ad = spec.action_dim;
    group
        .create_dataset("actions")
        .with_f32_data(&actions.values()[rows.start * ad..rows.end * ad])
        .with_shape(&[t as u64, ad as u64]);
    let r: Vec<f64> = rewards[rows.clone()].iter().map(|&v| f64::from(v)).collect();
    group.create_dataset("rewards").with_f64_data(&r);
    let flags = |a: &BooleanArray| -> Vec<u8> { rows.clone().map(|i| u8::from(a.value(i))).collect() };
    group.create_dataset("terminations").with_enum_u8_data(bools.clone(), &flags(terminated));
    group.create_dataset("truncations").with_enum_u8_data(bools.clone(), &flags(truncated));
    let infos = group.create_group("infos");
    group.add_group(infos.finish());

    let shape = |n: usize| [(t + 1) as u64, n as u64];
    if spec.goal.is_none() {
        group.create_dataset("observations").with_f64_data(&observation).with_shape(&shape(obs_width));
        return Ok(group);
    }
    let g = spec.goal_dim();
    let (_, achieved) = fixed_size_list::<Float32Type>(b, cols::ACHIEVED_GOAL, table, Some(g))?;
    let (_, next_achieved) = fixed_size_list::<Float32Type>(b, cols::NEXT_ACHIEVED_GOAL, table, Some(g))?;
    let (_, desired) = fixed_size_list::<Float32Type>(b, cols::DESIRED_GOAL, table, Some(g))?;
    let mut ag: Vec<f64> = achieved.values()[rows.start * g..(rows.start + 1) * g].iter().map(|&v| v.into()).collect();
    ag.extend(next_achieved.values()[rows.start * g..rows.end * g].iter().map(|&v| f64::from(v)));
    let mut dg: Vec<f64> = desired.values()[rows.start * g..rows.end * g].iter().map(|&v| v.into()).collect();
    let last = dg[(t - 1) * g..t * g].to_vec();
    dg.extend_from_slice(&last);

    let key = source.map_or("observation", |s| s.observation_key.as_str());
    let mut o = group.create_group("observations");
    o.create_dataset(key).with_f64_data(&observation).with_shape(&shape(obs_width));
    let goal_groups = spec.source.as_ref().map(|s| s.goal_groups.as_slice()).unwrap_or_default();
    for (name, values) in [("achieved_goal", &ag), ("desired_goal", &dg)] {
        if goal_groups.is_empty() {
            o.create_dataset(name).with_f64_data(values).with_shape(&shape(g));
            continue;
        }
        let mut sub = o.create_group(name);
        let mut at = 0;
        for task in goal_groups {
            let part: Vec<f64> =
                values.chunks_exact(g).flat_map(|row| row[at..at + task.dim].iter().copied()).collect();
            sub.create_dataset(&task.name).with_f64_data(&part).with_shape(&shape(task.dim));
            at += task.dim;
        }
        o.add_group(sub.finish());
    }
    group.add_group(o.finish());
    Ok(group)
}

/// A counterfactual window's provenance, from its first row.
fn counterfactual_attrs(
    group: &mut GroupBuilder,
    b: &RecordBatch,
    row: usize,
    table: &Path,
) -> Result<(), ExportError> {
    let t = primitive::<UInt32Type>(b, cols::T, table)?.value(row);
    group.set_attr("caiac_t", AttrValue::I64(i64::from(t)));
    group.set_attr("caiac_window", AttrValue::I64(primitive::<UInt64Type>(b, "window", table)?.value(row) as i64));
    group.set_attr("caiac_copy", AttrValue::I64(i64::from(primitive::<UInt32Type>(b, "copy", table)?.value(row))));
    let list = |name: &str| -> Result<arrow::array::ArrayRef, ExportError> {
        let l = column::<arrow::array::ListArray>(b, name, table)?;
        Ok(l.value(row))
    };
    let names = list("swapped_entities")?;
    let names: Vec<String> = names.as_string::<i32>().iter().map(|s| s.unwrap_or("").to_string()).collect();
    group.set_attr("caiac_swapped_entities", AttrValue::VarLenString(names.join(",")));
    let donors = list("donor_episode")?;
    let donors: Vec<i64> = donors.as_primitive::<UInt64Type>().values().iter().map(|&v| v as i64).collect();
    let donor_t = list("donor_t")?;
    let donor_t: Vec<i64> = donor_t.as_primitive::<UInt32Type>().values().iter().map(|&v| i64::from(v)).collect();
    if !donors.is_empty() {
        group.set_attr("caiac_donor_episode", AttrValue::I64Array(donors));
        group.set_attr("caiac_donor_t", AttrValue::I64Array(donor_t));
    }
    Ok(())
}

/// A Gymnasium `Box` space serialized as Minari writes it (`minari.serialization`): JSON with
/// `-Infinity` / `Infinity` bounds, which Python's `json` reads.
fn box_space(dtype: &str, dim: usize, bounds: Option<(&[f64], &[f64])>) -> String {
    let list = |v: &mut dyn Iterator<Item = String>| v.collect::<Vec<_>>().join(", ");
    let (low, high) = match bounds {
        Some((lo, hi)) => {
            (list(&mut lo.iter().map(|x| format!("{x:?}"))), list(&mut hi.iter().map(|x| format!("{x:?}"))))
        }
        None => {
            (list(&mut (0..dim).map(|_| "-Infinity".to_string())), list(&mut (0..dim).map(|_| "Infinity".to_string())))
        }
    };
    format!("{{\"type\": \"Box\", \"dtype\": \"{dtype}\", \"shape\": [{dim}], \"low\": [{low}], \"high\": [{high}]}}")
}

/// The observation space: a `Box`, or for goal specs a `Dict` of `observation`, `achieved_goal`
/// and `desired_goal` (each goal a `Dict` of per-task boxes when the spec has goal groups).
fn observation_space(spec: &EnvSpec, obs_width: usize) -> String {
    let obs = box_space("float64", obs_width, None);
    if spec.goal.is_none() {
        return obs;
    }
    let groups = spec.source.as_ref().map(|s| s.goal_groups.as_slice()).unwrap_or_default();
    let goal = if groups.is_empty() {
        box_space("float64", spec.goal_dim(), None)
    } else {
        let mut tasks: Vec<&caiac_schemas::GoalGroup> = groups.iter().collect();
        tasks.sort_by(|a, b| a.name.cmp(&b.name));
        let subspaces: Vec<String> = tasks
            .iter()
            .map(|t| format!("{}: {}", serde_json::Value::String(t.name.clone()), box_space("float64", t.dim, None)))
            .collect();
        format!("{{\"type\": \"Dict\", \"subspaces\": {{{}}}}}", subspaces.join(", "))
    };
    let key = spec.source.as_ref().map_or("observation", |s| s.observation_key.as_str());
    let mut parts = [("achieved_goal", goal.clone()), ("desired_goal", goal), (key, obs)];
    parts.sort_by(|a, b| a.0.cmp(b.0));
    let subspaces: Vec<String> =
        parts.iter().map(|(k, v)| format!("{}: {v}", serde_json::Value::String(k.to_string()))).collect();
    format!("{{\"type\": \"Dict\", \"subspaces\": {{{}}}}}", subspaces.join(", "))
}
