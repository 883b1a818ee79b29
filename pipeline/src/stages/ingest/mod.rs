//! Ingest: raw datasets into the canonical transitions table.
//!
//! Five input formats, one reader module each:
//! - [`d4rl`]: a D4RL-style HDF5 file (`observations`, `actions`, `rewards`, `terminals`,
//!   optional `timeouts` and `next_observations`), episodes split at terminals/timeouts;
//! - [`minari`]: a Minari dataset directory (`data/main_data.hdf5` with `episode_{i}` groups);
//! - [`minari_arrow`]: a Minari dataset in its Arrow or Parquet storage (`data/{episode}/`);
//! - [`lerobot`]: a LeRobot dataset (v3.0, or v2.1 with one Parquet file per episode);
//! - [`npz`]: a NumPy archive in the CAIAC Fetch layout (`o`, `ag`, `g`, `u`).
//!
//! Each reader turns the file into [`Episode`]s after checking structure (keys present, dims
//! matching the env spec). Structural problems are fatal. Problems confined to one episode
//! (non-finite values, ragged lengths) are fatal too unless `drop_invalid_episodes` is set; then
//! the episode is dropped and counted in the manifest's `stats`. Errors name the file, the key,
//! the episode and what was expected. The table is written atomically: after an error nothing
//! of the new table exists.

pub mod d4rl;
mod hdf5util;
pub mod lerobot;
pub mod minari;
pub mod minari_arrow;
pub mod npz;

use crate::data::episodes::{Episode, episodes_to_batch};
use crate::data::table::{Manifest, TableError, TableOptions, TableWriter};
use crate::data::table::{OutputKind, check_output};
use arrow::datatypes::SchemaRef;
use caiac_schemas::{EnvSpec, TransitionsLayout};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The raw formats ingest reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Format {
    D4rl,
    Minari,
    MinariArrow,
    Lerobot,
    Npz,
}

impl Format {
    /// Guesses the format from the path: `.npz` is NumPy, `.hdf5`/`.h5` is D4RL (a Minari
    /// `main_data.hdf5` inside a `data/` directory is Minari); a directory is LeRobot when it
    /// holds `meta/info.json`, Minari Arrow when its `data/metadata.json` says `data_format`
    /// `arrow` or `parquet`, else Minari (HDF5).
    pub fn detect(path: &Path) -> Result<Format, String> {
        if path.is_dir() {
            if lerobot::is_lerobot(path) {
                return Ok(Format::Lerobot);
            }
            if minari_arrow::is_arrow_storage(path) {
                return Ok(Format::MinariArrow);
            }
            return Ok(Format::Minari);
        }
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        match ext.as_str() {
            "npz" => Ok(Format::Npz),
            "hdf5" | "h5" if path.file_name().is_some_and(|n| n == "main_data.hdf5") => Ok(Format::Minari),
            "hdf5" | "h5" => Ok(Format::D4rl),
            _ => Err(format!(
                "{}: cannot tell the format from the name; pass --format d4rl, minari, minari-arrow, lerobot or npz",
                path.display()
            )),
        }
    }
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "d4rl" => Ok(Format::D4rl),
            "minari" => Ok(Format::Minari),
            "minari-arrow" => Ok(Format::MinariArrow),
            "lerobot" => Ok(Format::Lerobot),
            "npz" => Ok(Format::Npz),
            _ => Err(format!("unknown format `{s}`: expected d4rl, minari, minari-arrow, lerobot or npz")),
        }
    }
}

/// What to ingest and how: the flags of `caiac ingest`, with their defaults ([`Default`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct IngestConfig {
    /// Input: a D4RL .hdf5 file, a Minari dataset directory (HDF5 or Arrow storage), a LeRobot
    /// dataset directory, or a .npz archive; or a glob
    /// pattern (`data/*.hdf5`) matching several, ingested into one table in path order.
    #[arg(long)]
    pub input: PathBuf,
    /// Input format; detected from the path when omitted.
    #[arg(long)]
    pub format: Option<Format>,
    /// Output table directory.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    /// Drop (and count) episodes with non-finite values or ragged lengths instead of failing.
    #[arg(long)]
    pub drop_invalid_episodes: bool,
    /// Start a new Parquet file after this many rows (files end on episode boundaries).
    #[arg(long, default_value_t = IngestConfig::default().rows_per_file)]
    pub rows_per_file: usize,
    /// End a row group after this many rows (on an episode boundary).
    #[arg(long, default_value_t = IngestConfig::default().rows_per_group)]
    pub rows_per_group: usize,
}

impl Default for IngestConfig {
    fn default() -> Self {
        let table = TableOptions::default();
        IngestConfig {
            input: PathBuf::new(),
            format: None,
            out: PathBuf::new(),
            drop_invalid_episodes: false,
            rows_per_file: table.rows_per_file,
            rows_per_group: table.rows_per_group,
        }
    }
}

impl IngestConfig {
    /// File and row-group sizes of the output table.
    pub fn table(&self) -> TableOptions {
        TableOptions { rows_per_file: self.rows_per_file, rows_per_group: self.rows_per_group }
    }
}

/// A problem in the input, located as precisely as the format allows.
#[derive(Debug, Clone, PartialEq)]
pub struct InputError {
    pub file: PathBuf,
    /// The dataset / array / metadata key.
    pub key: Option<String>,
    pub episode: Option<u64>,
    pub message: String,
}

impl std::fmt::Display for InputError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(k) = &self.key {
            write!(f, ": key `{k}`")?;
        }
        if let Some(e) = self.episode {
            write!(f, ", episode {e}")?;
        }
        write!(f, ": {}", self.message)
    }
}

impl std::error::Error for InputError {}

/// Why ingest failed.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// Bad input: the message says where and what was expected.
    #[error("{0}")]
    Input(InputError),
    #[error("{0}")]
    Table(#[from] TableError),
}

crate::blame!(IngestError { user: [Input], wrapped: [Table] });

impl From<InputError> for IngestError {
    fn from(e: InputError) -> Self {
        IngestError::Input(e)
    }
}

/// Builds [`InputError`]s for one file.
#[derive(Debug, Clone)]
pub(crate) struct Locator {
    pub file: PathBuf,
}

impl Locator {
    pub fn err(&self, key: &str, message: impl Into<String>) -> InputError {
        InputError { file: self.file.clone(), key: Some(key.to_string()), episode: None, message: message.into() }
    }
    pub fn episode_err(&self, key: &str, episode: u64, message: impl Into<String>) -> InputError {
        InputError {
            file: self.file.clone(),
            key: Some(key.to_string()),
            episode: Some(episode),
            message: message.into(),
        }
    }
    pub fn file_err(&self, message: impl Into<String>) -> InputError {
        InputError { file: self.file.clone(), key: None, episode: None, message: message.into() }
    }
}

/// A reader's output: episodes that passed the structural checks, each either built or
/// rejected with the problem found in it.
pub(crate) struct ReadResult {
    pub source: String,
    pub episodes: Vec<Result<Episode, InputError>>,
    /// Terminal transitions the file holds no next state for (D4RL files without
    /// `next_observations`, LeRobot episodes whose last frame is done): dropped, counted and
    /// warned about.
    pub terminal_rows_dropped: usize,
}

/// Checks an episode's values: every float finite. Returns the first problem found, naming
/// the column, step and dim.
pub(crate) fn check_finite(
    ep: &Episode,
    layout: &TransitionsLayout,
    loc: &Locator,
    keys: &ColumnKeys,
) -> Result<(), InputError> {
    let g = layout.goal_dim.unwrap_or(0);
    let cols: [(&str, &[f32], usize); 6] = [
        (keys.obs, &ep.obs, layout.obs_dim),
        (keys.action, &ep.action, layout.action_dim),
        (keys.next_obs, &ep.next_obs, layout.obs_dim),
        (keys.reward, &ep.reward, 1),
        (keys.achieved_goal, &ep.achieved_goal, g),
        (keys.desired_goal, &ep.desired_goal, g),
    ];
    for (key, values, dim) in cols {
        if dim == 0 {
            continue;
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(loc.episode_err(
                key,
                ep.episode,
                format!(
                    "value {} at step {} dim {}; expected finite numbers (pass --drop-invalid-episodes to drop such episodes)",
                    values[i],
                    i / dim,
                    i % dim
                ),
            ));
        }
    }
    Ok(())
}

/// The input's own key names for the columns, used in error messages.
pub(crate) struct ColumnKeys {
    pub obs: &'static str,
    pub action: &'static str,
    pub next_obs: &'static str,
    pub reward: &'static str,
    pub achieved_goal: &'static str,
    pub desired_goal: &'static str,
}

/// Turns `src_dim`-wide raw observation rows into canonical ones with the spec's source layout
/// (docs/METHOD.md section 1, "Source layouts"), after checking each row's derived dims
/// against their recomputation. A mismatch is this episode's problem (`Err`), named by key,
/// episode, step and source dim.
pub(crate) fn canonical_obs(
    values: &[f32],
    spec: &EnvSpec,
    loc: &Locator,
    key: &str,
    episode: Option<u64>,
) -> Result<Vec<f32>, InputError> {
    let Some(source) = &spec.source else {
        return Ok(values.to_vec());
    };
    let mut out = Vec::with_capacity(values.len() / source.obs_dim.max(1) * spec.obs_dim);
    for (step, row) in values.chunks_exact(source.obs_dim).enumerate() {
        if let Some(m) = source.check_derived(row) {
            let message = format!(
                "row {step} dim {}: {} is {}, but env spec `{}` declares it derived ({} recomputed from the other dims); is this the spec of the dataset?",
                m.dim, m.name, m.stored, spec.name, m.recomputed
            );
            return Err(match episode {
                Some(e) => loc.episode_err(key, e, message),
                None => loc.err(key, message),
            });
        }
        source.to_canonical(row, &mut out);
    }
    Ok(out)
}

/// Summary of one ingest run.
#[derive(Debug, Clone, Serialize)]
pub struct IngestSummary {
    pub format: Format,
    pub episodes: u64,
    pub rows: u64,
    pub dropped_episodes: u64,
    /// Transitions whose action lies outside the spec's bounds (kept, and warned about).
    pub actions_out_of_bounds: usize,
    /// Terminal steps dropped because the file holds no next state for them.
    pub terminal_rows_dropped: usize,
    pub files: usize,
    pub out: PathBuf,
    /// The env spec the table was written for (the given one, or the one for the dataset's tasks).
    pub env: String,
}

/// How many transitions of `episodes` have an action outside the spec's bounds.
pub fn actions_out_of_bounds(spec: &EnvSpec, episodes: &[Episode]) -> usize {
    let outside = |a: &[f32]| {
        a.iter().enumerate().any(|(i, &x)| (x as f64) < spec.action_low[i] || (x as f64) > spec.action_high[i])
    };
    episodes.iter().map(|e| e.action.chunks_exact(spec.action_dim).filter(|a| outside(a)).count()).sum()
}

/// The files an `input` names: itself, or for a glob pattern (`*`, `?`, `[`) every match, in
/// path order. A pattern that matches nothing is an error naming it.
pub fn expand_inputs(input: &Path) -> Result<Vec<PathBuf>, InputError> {
    let text = input.to_string_lossy();
    let err = |message: String| InputError { file: input.to_path_buf(), key: None, episode: None, message };
    if !text.contains(['*', '?', '[']) {
        return Ok(vec![input.to_path_buf()]);
    }
    let paths = glob::glob(&text).map_err(|e| err(format!("is not a valid glob pattern: {e}")))?;
    let mut out: Vec<PathBuf> = paths.collect::<Result<_, _>>().map_err(|e| err(e.to_string()))?;
    out.sort();
    if out.is_empty() {
        return Err(err("matches no file or directory".into()));
    }
    Ok(out)
}

/// The spec to read `input` with: `spec` itself, or, when `spec` has a task catalogue
/// (`source.tasks`) and the Minari dataset carries other tasks than its goal groups, the spec
/// for the dataset's tasks (`NAME[task,...]`, docs/METHOD.md section 1), said on stderr.
pub fn spec_for_tasks(spec: &EnvSpec, input: &Path, format: Option<Format>) -> Result<EnvSpec, InputError> {
    let catalogue = spec.source.as_ref().is_some_and(|s| !s.tasks.is_empty());
    let minari = match format {
        Some(f) => matches!(f, Format::Minari | Format::MinariArrow),
        None => Format::detect(input).is_ok_and(|f| matches!(f, Format::Minari | Format::MinariArrow)),
    };
    if !catalogue || !minari || !input.exists() {
        return Ok(spec.clone());
    }
    let Some(tasks) = minari::goal_tasks(input)? else { return Ok(spec.clone()) };
    let names: Vec<&str> = tasks.iter().map(String::as_str).collect();
    let derived = spec.with_tasks(&names).map_err(|why| InputError {
        file: input.to_path_buf(),
        key: Some("observations/desired_goal".into()),
        episode: None,
        message: format!("holds the tasks [{}]: {why}", tasks.join(", ")),
    })?;
    if derived.name != spec.name {
        eprintln!(
            "[ingest] {} carries the tasks [{}]: its table is written for env spec `{}` (pass that name as --env to the later stages)",
            input.display(),
            tasks.join(", "),
            derived.name
        );
    }
    Ok(derived)
}

/// Reads one input file in its format (given, or detected from the path).
fn read_one(input: &Path, format: Option<Format>, spec: &EnvSpec) -> Result<(Format, ReadResult), InputError> {
    let err = |message: String| InputError { file: input.to_path_buf(), key: None, episode: None, message };
    let format = match format {
        Some(f) => f,
        None => Format::detect(input).map_err(err)?,
    };
    if !input.exists() {
        return Err(err("no such file or directory".into()));
    }
    let read = match format {
        Format::D4rl => d4rl::read(input, spec)?,
        Format::Minari => minari::read(input, spec)?,
        Format::MinariArrow => minari_arrow::read(input, spec)?,
        Format::Lerobot => lerobot::read(input, spec)?,
        Format::Npz => npz::read(input, spec)?,
    };
    Ok((format, read))
}

/// Runs ingest: reads `config.input` (every file a glob matches), validates it against `spec`,
/// writes the transitions table at `config.out`.
///
/// A Minari dataset whose goals are per-task groups other than the spec's own is read with the
/// spec for its tasks ([`spec_for_tasks`]); the summary's `env` names the spec the table records.
pub fn run(spec: &EnvSpec, config: &IngestConfig) -> Result<(Manifest, IngestSummary), IngestError> {
    let inputs = expand_inputs(&config.input)?;
    let input_refs: Vec<&Path> = inputs.iter().map(PathBuf::as_path).collect();
    let _lock = check_output(&config.out, OutputKind::Table("transitions"), &input_refs)?;
    let spec = &spec_for_tasks(spec, &inputs[0], config.format)?;
    let Inputs { format, read, per_input } = read_inputs(&inputs, config.format, spec)?;
    check_state_source(spec, format, config)?;
    let layout = TransitionsLayout::for_spec(spec, spec.source_carries_state());
    let schema = layout.schema_with_metadata(spec, &read.source);
    // Decide on every episode before writing anything, so a fatal problem leaves no output.
    let Triage { kept, dropped } = triage(read.episodes, config)?;
    let out_of_bounds = actions_out_of_bounds(spec, &kept);
    warn_about_kept_data(spec, config, &kept, out_of_bounds, read.terminal_rows_dropped);
    let stats = TableStats {
        format,
        out_of_bounds,
        terminal_rows_dropped: read.terminal_rows_dropped,
        per_input: (inputs.len() > 1).then_some(per_input),
        dropped,
    };
    let manifest = write_table(config, &layout, schema, &kept, stats)?;
    let summary = IngestSummary {
        format,
        episodes: manifest.episodes,
        rows: manifest.rows,
        dropped_episodes: manifest.stats["dropped_episodes"].as_u64().unwrap_or(0),
        actions_out_of_bounds: out_of_bounds,
        terminal_rows_dropped: read.terminal_rows_dropped,
        files: manifest.files.len(),
        out: config.out.clone(),
        env: spec.name.clone(),
    };
    Ok((manifest, summary))
}

/// Every input read into one set of episodes.
struct Inputs {
    /// The first input's format.
    format: Format,
    /// The episodes of all inputs, `source` naming each input's source.
    read: ReadResult,
    /// Per input: its path, format, first episode id and episode count (for the manifest).
    per_input: Vec<serde_json::Value>,
}

/// Reads every input in path order. One input keeps its episode ids; several are numbered on
/// in path order, and the manifest records which ids came from which file.
fn read_inputs(inputs: &[PathBuf], format: Option<Format>, spec: &EnvSpec) -> Result<Inputs, InputError> {
    let mut first_format = None;
    let mut read = ReadResult { source: String::new(), episodes: Vec::new(), terminal_rows_dropped: 0 };
    let mut sources = Vec::new();
    let mut per_input = Vec::new();
    for input in inputs {
        let (f, one) = read_one(input, format, spec)?;
        first_format.get_or_insert(f);
        let first = read.episodes.len() as u64;
        let count = one.episodes.len();
        for (k, ep) in one.episodes.into_iter().enumerate() {
            read.episodes.push(match ep {
                Ok(mut e) if inputs.len() > 1 => {
                    e.episode = first + k as u64;
                    Ok(e)
                }
                other => other,
            });
        }
        read.terminal_rows_dropped += one.terminal_rows_dropped;
        sources.push(one.source);
        per_input.push(serde_json::json!({
            "input": input.display().to_string(), "format": f, "first_episode": first, "episodes": count
        }));
    }
    let format = first_format.expect("expand_inputs returns at least one input");
    read.source = sources.join(",");
    Ok(Inputs { format, read, per_input })
}

/// A spec that reads the simulator state from the observations needs the whole raw
/// observation vector each step, as Minari's observations (HDF5 or Arrow) and a LeRobot
/// dataset's observation features hold it.
fn check_state_source(spec: &EnvSpec, format: Format, config: &IngestConfig) -> Result<(), InputError> {
    if spec.source_carries_state() && !matches!(format, Format::Minari | Format::MinariArrow | Format::Lerobot) {
        return Err(InputError {
            file: config.input.clone(),
            key: None,
            episode: None,
            message: format!(
                "env spec `{}` reads the simulator state from whole raw observations (source.qpos), as Minari and LeRobot datasets hold them; this input is {format:?}",
                spec.name
            ),
        });
    }
    Ok(())
}

/// The episodes to write and the manifest entries of those dropped.
struct Triage {
    kept: Vec<Episode>,
    /// Per dropped episode: its id and the reason.
    dropped: Vec<serde_json::Value>,
}

/// Keeps the valid episodes and drops the empty ones; an invalid episode is dropped with
/// `drop_invalid_episodes` and fatal without. No episode left to write is an error.
fn triage(episodes: Vec<Result<Episode, InputError>>, config: &IngestConfig) -> Result<Triage, InputError> {
    let mut kept = Vec::new();
    let mut dropped = Vec::new();
    for ep in episodes {
        match ep {
            Ok(e) if e.is_empty() => {
                dropped.push(serde_json::json!({"episode": e.episode, "reason": "no transitions"}))
            }
            Ok(e) => kept.push(e),
            Err(problem) if config.drop_invalid_episodes => {
                dropped.push(serde_json::json!({"episode": problem.episode, "reason": problem.to_string()}))
            }
            Err(problem) => return Err(problem),
        }
    }
    if kept.is_empty() {
        return Err(InputError {
            file: config.input.clone(),
            key: None,
            episode: None,
            message: format!("no valid episode to write ({} dropped)", dropped.len()),
        });
    }
    Ok(Triage { kept, dropped })
}

/// Warns on stderr about data that is kept but not as the file has it: actions outside the
/// spec's bounds (kept, and counted: the CAI estimator draws its K actions from the spec's box
/// only) and terminal steps dropped for want of a next state.
fn warn_about_kept_data(
    spec: &EnvSpec,
    config: &IngestConfig,
    kept: &[Episode],
    out_of_bounds: usize,
    terminal_rows_dropped: usize,
) {
    if out_of_bounds > 0 {
        eprintln!(
            "warning: {}: {out_of_bounds} of {} actions lie outside env spec `{}`'s action bounds; they are kept (see the manifest's actions_out_of_bounds)",
            config.input.display(),
            kept.iter().map(Episode::len).sum::<usize>(),
            spec.name
        );
    }
    if terminal_rows_dropped > 0 {
        eprintln!(
            "warning: {}: {} episodes end at a terminal step whose next state the input does not hold (a D4RL file without `next_observations`, a LeRobot episode whose last frame is done); those steps are dropped and no row is `terminated` (see the manifest's terminal_rows_dropped; D4RL: write `next_observations` to keep them)",
            config.input.display(),
            terminal_rows_dropped
        );
    }
}

/// What the manifest's `stats` record about the ingest beyond the table itself.
struct TableStats {
    format: Format,
    /// Transitions whose action lies outside the spec's bounds.
    out_of_bounds: usize,
    terminal_rows_dropped: usize,
    /// Per input its share of the episodes; `None` for a single input.
    per_input: Option<Vec<serde_json::Value>>,
    /// The dropped episodes' ids and reasons.
    dropped: Vec<serde_json::Value>,
}

/// Writes the kept episodes as the transitions table at `config.out`, in row groups of whole
/// episodes, with the stats in its manifest.
fn write_table(
    config: &IngestConfig,
    layout: &TransitionsLayout,
    schema: SchemaRef,
    kept: &[Episode],
    stats: TableStats,
) -> Result<Manifest, IngestError> {
    let mut writer = TableWriter::create(&config.out, "transitions", schema.clone(), config.table())?;
    writer.set_stat("actions_out_of_bounds", serde_json::json!(stats.out_of_bounds));
    writer.set_stat("terminal_rows_dropped", serde_json::json!(stats.terminal_rows_dropped));
    for group in row_groups(kept, config.rows_per_group) {
        let batch = episodes_to_batch(layout, &schema, group).map_err(|m| InputError {
            file: config.input.clone(),
            key: None,
            episode: None,
            message: m,
        })?;
        writer.write_episodes(&batch)?;
    }
    writer.set_stat("format", serde_json::json!(stats.format));
    writer.set_stat("input", serde_json::json!(config.input.display().to_string()));
    if let Some(per_input) = stats.per_input {
        writer.set_stat("inputs", serde_json::Value::Array(per_input));
    }
    let mut dropped = stats.dropped;
    writer.set_stat("dropped_episodes", serde_json::json!(dropped.len()));
    if !dropped.is_empty() {
        dropped.truncate(100);
        writer.set_stat("dropped", serde_json::Value::Array(dropped));
    }
    Ok(writer.finish()?)
}

/// Batches of whole episodes, each just reaching `rows_per_group` rows (the last one may hold
/// fewer).
fn row_groups(kept: &[Episode], rows_per_group: usize) -> Vec<&[Episode]> {
    let mut groups: Vec<&[Episode]> = Vec::new();
    let (mut start, mut rows) = (0, 0);
    for (i, e) in kept.iter().enumerate() {
        rows += e.len();
        if rows >= rows_per_group || i + 1 == kept.len() {
            groups.push(&kept[start..=i]);
            (start, rows) = (i + 1, 0);
        }
    }
    groups
}

#[cfg(test)]
mod bounds_tests {
    use super::*;

    #[test]
    fn actions_outside_the_spec_box_are_counted() {
        let spec = EnvSpec::builtin("push2").unwrap();
        let ep = |actions: Vec<f32>| Episode { action: actions, ..Default::default() };
        let inside = ep(vec![0.0, 1.0, -1.0, 0.5, 0.2, 0.2, 0.2, 0.2]);
        let outside = ep(vec![0.0, 1.5, 0.0, 0.0, 0.0, 0.0, -1.01, 0.0, 0.3, 0.3, 0.3, 0.3]);
        assert_eq!(actions_out_of_bounds(&spec, std::slice::from_ref(&inside)), 0);
        assert_eq!(actions_out_of_bounds(&spec, &[inside, outside]), 2);
    }
}
