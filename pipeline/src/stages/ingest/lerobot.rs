//! LeRobot datasets (huggingface/lerobot, `src/lerobot/datasets/`), read without the lerobot
//! package: its metadata is JSON and Parquet, its frames are Parquet rows.
//!
//! Layouts read (docs/METHOD.md section 1, "LeRobot layouts"):
//! - **v3.0**: `meta/info.json` (codebase version, fps, features with dtype and shape, totals,
//!   the `data_path` template `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`);
//!   `meta/episodes/chunk-*/file-*.parquet`, one row per episode: `episode_index`, `length`,
//!   `data/chunk_index`, `data/file_index`, `dataset_from_index`, `dataset_to_index`; many
//!   episodes per data file.
//! - **v2.1 / v2.0**: `meta/episodes.jsonl` (`episode_index`, `length` per line) and one data
//!   file per episode, `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`.
//!
//! Frame rows carry the feature columns plus `frame_index`, `episode_index`, `index`,
//! `timestamp`, `task_index` and, where the dataset records them, `next.reward` and
//! `next.done`. The spec's `[lerobot]` table ([`caiac_schemas::LerobotLayout`]) names the
//! features that make the raw observation, the action and the goals; 1-D features may be
//! fixed-size lists (as LeRobot writes them) or variable lists (as other writers do), of
//! float32 or float64; shape-`[1]` features may be plain numbers. Video and image features are
//! skipped with one line naming them.
//!
//! Transitions: frame t gives `obs` and `action`, frame t+1 `next_obs`; `reward` is frame t's
//! `next.reward` (the reward for its action), `terminated` its `next.terminated` or else
//! `next.done`, `truncated` its `next.truncated`, or else true on an episode's last transition
//! when it is not terminal (the episode ends there without a terminal state). An episode's last
//! frame has no next frame, so its action gives no transition: L frames give L - 1 transitions;
//! when that last frame is marked done, the dropped step is counted as a terminal step without
//! a next state. Without `next.reward` the spec's goal reward is computed; a spec without one
//! needs the column.

use super::{ColumnKeys, InputError, Locator, ReadResult, canonical_obs, check_finite};
use crate::data::episodes::Episode;
use arrow::array::{Array, ArrayRef, AsArray, RecordBatch};
use arrow::datatypes::{DataType, Float32Type, Float64Type, Int32Type, Int64Type, UInt32Type, UInt64Type};
use caiac_schemas::{EnvSpec, LerobotLayout, TransitionsLayout};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const KEYS: ColumnKeys = ColumnKeys {
    obs: "observation",
    action: "action",
    next_obs: "observation",
    reward: "next.reward",
    achieved_goal: "observation.achieved_goal",
    desired_goal: "observation.desired_goal",
};

/// `meta/info.json`, the parts ingest reads.
struct Info {
    version: String,
    features: BTreeMap<String, Feature>,
    data_path: String,
    chunks_size: u64,
    total_episodes: Option<u64>,
    total_frames: Option<u64>,
}

/// One feature of `meta/info.json`: its dtype and shape.
struct Feature {
    dtype: String,
    shape: Vec<u64>,
}

/// One episode as the episodes metadata lists it.
#[derive(Debug, Clone)]
struct EpisodeEntry {
    index: u64,
    length: u64,
    /// v3.0: the data file holding it and its global frame range `[from, to)`.
    file: Option<(u64, u64)>,
    range: Option<(u64, u64)>,
}

/// Whether `dir` looks like a LeRobot dataset (`meta/info.json`).
pub(crate) fn is_lerobot(dir: &Path) -> bool {
    dir.join("meta").join("info.json").is_file()
}

pub(crate) fn read(path: &Path, spec: &EnvSpec) -> Result<ReadResult, InputError> {
    let info_path = path.join("meta").join("info.json");
    let info = read_info(&info_path)?;
    let layout = spec.lerobot_layout();
    let columns = check_features(&info, &layout, spec, &info_path)?;
    let entries = if info.version.starts_with("v3") { read_episodes_v3(path)? } else { read_episodes_v2(path)? };
    check_totals(&info, &entries, &info_path)?;
    let frames = read_frames(path, &info, &entries, &columns)?;
    let table_layout = TransitionsLayout::for_spec(spec, spec.source_carries_state());
    let mut episodes = Vec::with_capacity(entries.len());
    let mut terminal_rows_dropped = 0;
    for entry in &entries {
        let Some(rows) = frames.get(&entry.index) else {
            let file = data_file(path, &info, entry);
            return Err(InputError {
                file,
                key: Some("episode_index".into()),
                episode: Some(entry.index),
                message: "has no frames in this file, but the episodes metadata lists the episode here".into(),
            });
        };
        let built = build_episode(entry, rows, spec, &layout, &table_layout, &columns);
        if let Ok((_, true)) = &built {
            terminal_rows_dropped += 1;
        }
        episodes.push(built.map(|(e, _)| e));
    }
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(ReadResult { source: format!("ingest:lerobot:{name}"), episodes, terminal_rows_dropped })
}

fn json_err(file: &Path, message: String) -> InputError {
    InputError { file: file.to_path_buf(), key: None, episode: None, message }
}

/// Reads and checks `meta/info.json`: a codebase version this reader knows, features, and the
/// data path template.
fn read_info(path: &Path) -> Result<Info, InputError> {
    let text = std::fs::read_to_string(path).map_err(|e| json_err(path, e.to_string()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| json_err(path, format!("is not valid JSON: {e}")))?;
    let loc = Locator { file: path.to_path_buf() };
    let version = v.get("codebase_version").and_then(|x| x.as_str()).unwrap_or("").to_string();
    if !["v3.0", "v2.1", "v2.0"].contains(&version.as_str()) {
        return Err(loc.err(
            "codebase_version",
            format!("is `{version}`; caiac reads LeRobot datasets of codebase version v3.0, v2.1 or v2.0"),
        ));
    }
    let Some(raw) = v.get("features").and_then(|f| f.as_object()) else {
        return Err(loc.err("features", "is missing or not an object of feature name -> {dtype, shape}"));
    };
    let mut features = BTreeMap::new();
    for (name, f) in raw {
        let dtype = f.get("dtype").and_then(|d| d.as_str()).unwrap_or("").to_string();
        let shape = f
            .get("shape")
            .and_then(|s| s.as_array())
            .map(|s| s.iter().filter_map(|d| d.as_u64()).collect())
            .unwrap_or_default();
        features.insert(name.clone(), Feature { dtype, shape });
    }
    let default_path = if version.starts_with("v3") {
        "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    } else {
        "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    };
    let data_path = v.get("data_path").and_then(|p| p.as_str()).unwrap_or(default_path).to_string();
    Ok(Info {
        version,
        features,
        data_path,
        chunks_size: v.get("chunks_size").and_then(|c| c.as_u64()).unwrap_or(1000).max(1),
        total_episodes: v.get("total_episodes").and_then(|c| c.as_u64()),
        total_frames: v.get("total_frames").and_then(|c| c.as_u64()),
    })
}

/// The frame columns ingest reads, as checked against `meta/info.json`.
struct Columns {
    /// Per observation part: its column, its width and the dims taken.
    observation: Vec<(String, usize, std::ops::Range<usize>)>,
    action: String,
    reward: Option<String>,
    terminated: Option<String>,
    truncated: Option<String>,
    desired_goal: Option<String>,
    achieved_goal: Option<String>,
}

impl Columns {
    /// Every column read, the bookkeeping ones first.
    fn names(&self) -> Vec<&str> {
        let mut names = vec!["episode_index", "frame_index"];
        names.extend(self.observation.iter().map(|(c, _, _)| c.as_str()));
        names.push(&self.action);
        for c in [&self.reward, &self.terminated, &self.truncated, &self.desired_goal, &self.achieved_goal] {
            names.extend(c.as_deref());
        }
        names.sort();
        names.dedup();
        names
    }
}

/// Checks the spec's features against `meta/info.json` (present, numeric, of the width the
/// spec says) and picks the reward and done columns. Video and image features are named once on
/// stderr as skipped.
fn check_features(info: &Info, layout: &LerobotLayout, spec: &EnvSpec, path: &Path) -> Result<Columns, InputError> {
    let loc = Locator { file: path.to_path_buf() };
    let visual: Vec<&str> = info
        .features
        .iter()
        .filter(|(_, f)| matches!(f.dtype.as_str(), "video" | "image"))
        .map(|(n, _)| n.as_str())
        .collect();
    if !visual.is_empty() {
        eprintln!("[ingest] {}: skipping the video and image features {}", path.display(), visual.join(", "));
    }
    let numeric = |name: &str, dim: usize| -> Result<(), InputError> {
        let key = format!("features.{name}");
        let Some(f) = info.features.get(name) else {
            let known: Vec<&str> = info.features.keys().map(String::as_str).collect();
            return Err(loc.err(
                &key,
                format!(
                    "is missing; env spec `{}` reads it (its [lerobot] table, or the default layout); the dataset has: {}",
                    spec.name,
                    known.join(", ")
                ),
            ));
        };
        if !matches!(f.dtype.as_str(), "float32" | "float64") {
            return Err(loc.err(&key, format!("has dtype `{}`; expected float32 or float64", f.dtype)));
        }
        if f.shape != [dim as u64] {
            return Err(loc.err(&key, format!("has shape {:?}; env spec `{}` expects [{dim}]", f.shape, spec.name)));
        }
        Ok(())
    };
    let mut observation = Vec::new();
    for part in &layout.observation {
        numeric(&part.feature, part.dim)?;
        observation.push((part.feature.clone(), part.dim, part.taken().range()));
    }
    numeric(&layout.action, spec.action_dim)?;
    let present = |name: &str| info.features.contains_key(name).then(|| name.to_string());
    let (mut desired_goal, mut achieved_goal) = (None, None);
    if spec.goal.is_some() {
        numeric(&layout.desired_goal, spec.goal_dim())?;
        desired_goal = Some(layout.desired_goal.clone());
        if present(&layout.achieved_goal).is_some() {
            numeric(&layout.achieved_goal, spec.goal_dim())?;
            achieved_goal = Some(layout.achieved_goal.clone());
        }
    }
    let reward = present("next.reward");
    if reward.is_none() && spec.reward.is_none() {
        return Err(loc.err(
            "features.next.reward",
            format!(
                "is missing, and env spec `{}` defines no reward to compute; the dataset must record next.reward",
                spec.name
            ),
        ));
    }
    let terminated = present("next.terminated").or_else(|| present("next.done"));
    Ok(Columns {
        observation,
        action: layout.action.clone(),
        reward,
        terminated,
        truncated: present("next.truncated"),
        desired_goal,
        achieved_goal,
    })
}

/// v3.0's episodes metadata: every `meta/episodes/*/*.parquet`, in path order.
fn read_episodes_v3(dir: &Path) -> Result<Vec<EpisodeEntry>, InputError> {
    let root = dir.join("meta").join("episodes");
    let pattern = root.join("*").join("*.parquet");
    let mut files: Vec<PathBuf> = glob::glob(&pattern.to_string_lossy()).into_iter().flatten().flatten().collect();
    files.sort();
    if files.is_empty() {
        return Err(json_err(
            &root,
            "holds no chunk-*/file-*.parquet; a LeRobot v3.0 dataset lists its episodes there".into(),
        ));
    }
    let mut entries = Vec::new();
    for file in files {
        let want = [
            "episode_index",
            "length",
            "data/chunk_index",
            "data/file_index",
            "dataset_from_index",
            "dataset_to_index",
        ];
        for batch in read_parquet(&file, &want)? {
            let col = |name: &str| integers(&batch, name, &file);
            let (index, length) = (col("episode_index")?, col("length")?);
            let (chunk, fidx) = (col("data/chunk_index")?, col("data/file_index")?);
            let (from, to) = (col("dataset_from_index")?, col("dataset_to_index")?);
            for r in 0..index.len() {
                entries.push(EpisodeEntry {
                    index: index[r],
                    length: length[r],
                    file: Some((chunk[r], fidx[r])),
                    range: Some((from[r], to[r])),
                });
            }
        }
    }
    Ok(entries)
}

/// v2.x's episodes metadata: `meta/episodes.jsonl`, one JSON object per line.
fn read_episodes_v2(dir: &Path) -> Result<Vec<EpisodeEntry>, InputError> {
    let path = dir.join("meta").join("episodes.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|e| json_err(&path, format!("cannot read: {e}")))?;
    let mut entries = Vec::new();
    for (line_no, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let v: serde_json::Value = serde_json::from_str(line)
            .map_err(|e| json_err(&path, format!("line {}: is not valid JSON: {e}", line_no + 1)))?;
        let field = |k: &str| {
            v.get(k).and_then(|x| x.as_u64()).ok_or_else(|| {
                json_err(&path, format!("line {}: `{k}` is missing or not a non-negative integer", line_no + 1))
            })
        };
        entries.push(EpisodeEntry {
            index: field("episode_index")?,
            length: field("length")?,
            file: None,
            range: None,
        });
    }
    Ok(entries)
}

/// The episodes metadata lists each episode once, and agrees with info.json's totals.
fn check_totals(info: &Info, entries: &[EpisodeEntry], path: &Path) -> Result<(), InputError> {
    let loc = Locator { file: path.to_path_buf() };
    let mut seen = std::collections::HashSet::new();
    if let Some(e) = entries.iter().find(|e| !seen.insert(e.index)) {
        return Err(loc.episode_err("episode_index", e.index, "is listed twice in the episodes metadata"));
    }
    if entries.is_empty() {
        return Err(loc.file_err("the episodes metadata lists no episode"));
    }
    if let Some(total) = info.total_episodes.filter(|&t| t != entries.len() as u64) {
        return Err(
            loc.err("total_episodes", format!("says {total}, but the episodes metadata lists {}", entries.len()))
        );
    }
    if let Some(e) = entries.iter().find(|e| e.range.is_some_and(|(from, to)| to < from || to - from != e.length)) {
        let (from, to) = e.range.unwrap_or_default();
        return Err(loc.episode_err(
            "dataset_from_index",
            e.index,
            format!("the episode spans frames [{from}, {to}) but its length is {}", e.length),
        ));
    }
    let frames: u64 = entries.iter().map(|e| e.length).sum();
    if let Some(total) = info.total_frames.filter(|&t| t != frames) {
        return Err(loc.err("total_frames", format!("says {total}, but the episodes' lengths add up to {frames}")));
    }
    Ok(())
}

/// The data file an episode lies in, from the `data_path` template.
fn data_file(dir: &Path, info: &Info, entry: &EpisodeEntry) -> PathBuf {
    let (chunk, file) = entry.file.unwrap_or((entry.index / info.chunks_size, 0));
    let rel = info
        .data_path
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"))
        .replace("{episode_chunk:03d}", &format!("{chunk:03}"))
        .replace("{episode_index:06d}", &format!("{:06}", entry.index));
    dir.join(rel)
}

/// One episode's frames: its data file and, per column read, its values row after row.
struct Frames {
    file: PathBuf,
    frame_index: Vec<u64>,
    /// Per column: values, `width` per frame.
    values: BTreeMap<String, Vec<f32>>,
    flags: BTreeMap<String, Vec<bool>>,
}

/// Reads every data file the episodes lie in (each once, only the columns needed) and
/// splits the rows by `episode_index`. A data file must stay inside the dataset directory.
fn read_frames(
    dir: &Path,
    info: &Info,
    entries: &[EpisodeEntry],
    columns: &Columns,
) -> Result<BTreeMap<u64, Frames>, InputError> {
    let mut files: Vec<PathBuf> = entries.iter().map(|e| data_file(dir, info, e)).collect();
    files.sort();
    files.dedup();
    let widths: BTreeMap<&str, usize> = columns
        .observation
        .iter()
        .map(|(c, d, _)| (c.as_str(), *d))
        .chain([(columns.action.as_str(), info.features[&columns.action].shape[0] as usize)])
        .chain(columns.reward.iter().map(|c| (c.as_str(), 1)))
        .chain(
            columns
                .desired_goal
                .iter()
                .chain(&columns.achieved_goal)
                .map(|c| (c.as_str(), info.features[c].shape[0] as usize)),
        )
        .collect();
    let flag_columns: Vec<&str> = columns.terminated.iter().chain(&columns.truncated).map(String::as_str).collect();
    let mut out: BTreeMap<u64, Frames> = BTreeMap::new();
    for file in files {
        if !file.exists() {
            return Err(json_err(
                &file,
                "is missing: the episodes metadata and data_path template of meta/info.json name it".into(),
            ));
        }
        for batch in read_parquet(&file, &columns.names())? {
            let episode = integers(&batch, "episode_index", &file)?;
            let frame = integers(&batch, "frame_index", &file)?;
            let mut values = BTreeMap::new();
            for (&name, &width) in &widths {
                values.insert(name, float_rows(&batch, name, width, &file)?);
            }
            let mut flags = BTreeMap::new();
            for &name in &flag_columns {
                flags.insert(name, bool_rows(&batch, name, &file)?);
            }
            for r in 0..episode.len() {
                let frames = out.entry(episode[r]).or_insert_with(|| Frames {
                    file: file.clone(),
                    frame_index: Vec::new(),
                    values: widths.keys().map(|k| (k.to_string(), Vec::new())).collect(),
                    flags: flag_columns.iter().map(|k| (k.to_string(), Vec::new())).collect(),
                });
                frames.frame_index.push(frame[r]);
                for (&name, &width) in &widths {
                    frames
                        .values
                        .get_mut(name)
                        .expect("made above")
                        .extend_from_slice(&values[name][r * width..(r + 1) * width]);
                }
                for &name in &flag_columns {
                    frames.flags.get_mut(name).expect("made above").push(flags[name][r]);
                }
            }
        }
    }
    Ok(out)
}

/// Builds one episode's transitions from its frames (see the module doc), returning whether
/// its last frame was marked done (a terminal step dropped for want of a next frame).
/// Structural problems of this episode (frames out of order, a length that contradicts the
/// metadata, non-finite values) are its own error, so it can be dropped.
fn build_episode(
    entry: &EpisodeEntry,
    frames: &Frames,
    spec: &EnvSpec,
    layout: &LerobotLayout,
    table_layout: &TransitionsLayout,
    columns: &Columns,
) -> Result<(Episode, bool), InputError> {
    let loc = Locator { file: frames.file.clone() };
    let id = entry.index;
    let l = frames.frame_index.len();
    if l as u64 != entry.length {
        return Err(loc.episode_err(
            "frame_index",
            id,
            format!("the file holds {l} frames, but the episodes metadata says length {}", entry.length),
        ));
    }
    if let Some(bad) = (0..l).find(|&i| frames.frame_index[i] != i as u64) {
        return Err(loc.episode_err(
            "frame_index",
            id,
            format!(
                "row {bad} of the episode has frame_index {}; expected frames 0, 1, ... in order",
                frames.frame_index[bad]
            ),
        ));
    }
    // The raw observation of each frame: the taken dims of each feature, in the layout's order.
    let raw_dim = spec.source_obs_dim();
    let mut raw = Vec::with_capacity(l * raw_dim);
    for f in 0..l {
        for (name, width, take) in &columns.observation {
            let v = &frames.values[name];
            raw.extend_from_slice(&v[f * width + take.start..f * width + take.end]);
        }
    }
    let obs = canonical_obs(&raw, spec, &loc, &layout.observation[0].feature, Some(id))?;
    let (od, ad, t) = (spec.obs_dim, spec.action_dim, l.saturating_sub(1));
    let mut ep = Episode {
        episode: id,
        obs: obs[..t * od].to_vec(),
        next_obs: obs[od.min(obs.len())..].to_vec(),
        action: frames.values[&columns.action][..t * ad].to_vec(),
        ..Default::default()
    };
    if let Some(source) = spec.source.as_ref().filter(|s| s.carries_state()) {
        let (mut qpos, mut qvel) = (Vec::new(), Vec::new());
        for row in raw.chunks_exact(raw_dim) {
            source.state_of(row, &mut qpos, &mut qvel);
        }
        let (nq, nv) = (qpos.len() / l.max(1), qvel.len() / l.max(1));
        ep.qpos = qpos[..t * nq].to_vec();
        ep.qvel = qvel[..t * nv].to_vec();
        ep.next_qpos = qpos[nq.min(qpos.len())..].to_vec();
        ep.next_qvel = qvel[nv.min(qvel.len())..].to_vec();
    }
    if let Some(dg) = &columns.desired_goal {
        let g = spec.goal_dim();
        ep.desired_goal = frames.values[dg][..t * g].to_vec();
        match &columns.achieved_goal {
            Some(ag) => {
                let ag = &frames.values[ag];
                ep.achieved_goal = ag[..t * g].to_vec();
                ep.next_achieved_goal = ag[g.min(ag.len())..].to_vec();
            }
            None => {
                ep.achieved_goal = ep.obs.chunks_exact(od).flat_map(|o| spec.achieved_goal(o)).collect();
                ep.next_achieved_goal = ep.next_obs.chunks_exact(od).flat_map(|o| spec.achieved_goal(o)).collect();
            }
        }
    }
    ep.reward = match &columns.reward {
        Some(r) => frames.values[r][..t].to_vec(),
        None => (0..t)
            .map(|i| {
                let g = spec.goal_dim();
                spec.reward(&ep.next_achieved_goal[i * g..(i + 1) * g], &ep.desired_goal[i * g..(i + 1) * g])
                    .unwrap_or(0.0)
            })
            .collect(),
    };
    let flag = |c: &Option<String>| c.as_ref().map(|c| frames.flags[c].clone());
    let done = flag(&columns.terminated);
    ep.terminated = done.as_ref().map_or(vec![false; t], |d| d[..t].to_vec());
    ep.truncated = match flag(&columns.truncated) {
        Some(tr) => tr[..t].to_vec(),
        None => (0..t).map(|i| i + 1 == t && !ep.terminated[i]).collect(),
    };
    let last_done = l > 0 && done.as_ref().is_some_and(|d| d[l - 1]);
    check_finite(&ep, table_layout, &loc, &KEYS)?;
    Ok((ep, last_done))
}

/// Reads the named columns of a Parquet file (those it has; a missing one is reported by
/// the reader that needs it).
fn read_parquet(path: &Path, columns: &[&str]) -> Result<Vec<RecordBatch>, InputError> {
    let loc = Locator { file: path.to_path_buf() };
    let file = std::fs::File::open(path).map_err(|e| loc.file_err(format!("cannot open: {e}")))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| loc.file_err(format!("is not a readable Parquet file: {e}")))?;
    let schema = builder.schema().clone();
    let mut roots = Vec::new();
    for name in columns {
        match schema.index_of(name) {
            Ok(i) => roots.push(i),
            Err(_) => {
                let have: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
                return Err(loc.err(name, format!("is missing from the file's columns ({})", have.join(", "))));
            }
        }
    }
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder.with_projection(mask).build().map_err(|e| loc.file_err(format!("cannot read: {e}")))?;
    reader.collect::<Result<Vec<_>, _>>().map_err(|e| loc.file_err(format!("cannot read: {e}")))
}

/// An integer column (any signed or unsigned width; negative values and nulls refused).
fn integers(batch: &RecordBatch, name: &str, path: &Path) -> Result<Vec<u64>, InputError> {
    let loc = Locator { file: path.to_path_buf() };
    let a = batch.column_by_name(name).ok_or_else(|| loc.err(name, "is missing"))?;
    if a.null_count() > 0 {
        return Err(loc.err(name, "holds nulls; expected an integer in every row"));
    }
    let values: Vec<i128> = match a.data_type() {
        DataType::Int64 => a.as_primitive::<Int64Type>().values().iter().map(|&v| v.into()).collect(),
        DataType::Int32 => a.as_primitive::<Int32Type>().values().iter().map(|&v| v.into()).collect(),
        DataType::UInt64 => a.as_primitive::<UInt64Type>().values().iter().map(|&v| v.into()).collect(),
        DataType::UInt32 => a.as_primitive::<UInt32Type>().values().iter().map(|&v| v.into()).collect(),
        other => return Err(loc.err(name, format!("has type {other}; expected integers"))),
    };
    values
        .into_iter()
        .map(|v| u64::try_from(v).map_err(|_| loc.err(name, format!("holds {v}; expected a non-negative integer"))))
        .collect()
}

/// A numeric feature column as `width` f32 values per row: fixed-size or variable lists of
/// float32/float64 (every row `width` long), or plain numbers when `width` is 1.
fn float_rows(batch: &RecordBatch, name: &str, width: usize, path: &Path) -> Result<Vec<f32>, InputError> {
    let loc = Locator { file: path.to_path_buf() };
    let a = batch.column_by_name(name).ok_or_else(|| loc.err(name, "is missing"))?;
    if a.null_count() > 0 {
        return Err(loc.err(name, "holds nulls; expected a value in every frame"));
    }
    let (values, lengths): (ArrayRef, Vec<usize>) = match a.data_type() {
        DataType::Float32 | DataType::Float64 => (a.clone(), vec![1; a.len()]),
        DataType::FixedSizeList(_, n) => {
            let l = a.as_fixed_size_list();
            let slice = l.values().slice(l.value_offset(0) as usize, l.len() * *n as usize);
            (slice, vec![*n as usize; a.len()])
        }
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            let o = l.value_offsets();
            let slice = l.values().slice(o[0] as usize, (o[l.len()] - o[0]) as usize);
            (slice, o.windows(2).map(|w| (w[1] - w[0]) as usize).collect())
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            let o = l.value_offsets();
            let slice = l.values().slice(o[0] as usize, (o[l.len()] - o[0]) as usize);
            (slice, o.windows(2).map(|w| (w[1] - w[0]) as usize).collect())
        }
        other => return Err(loc.err(name, format!("has type {other}; expected a list of floats or a float"))),
    };
    if let Some(row) = lengths.iter().position(|&n| n != width) {
        return Err(loc.err(name, format!("row {row} holds {} values; expected {width}", lengths[row])));
    }
    if values.null_count() > 0 {
        return Err(loc.err(name, "holds null values inside its lists"));
    }
    match values.data_type() {
        DataType::Float32 => Ok(values.as_primitive::<Float32Type>().values().to_vec()),
        DataType::Float64 => Ok(values.as_primitive::<Float64Type>().values().iter().map(|&v| v as f32).collect()),
        other => Err(loc.err(name, format!("holds {other} values; expected float32 or float64"))),
    }
}

/// A flag column: booleans, or integers (non-zero is true).
fn bool_rows(batch: &RecordBatch, name: &str, path: &Path) -> Result<Vec<bool>, InputError> {
    let loc = Locator { file: path.to_path_buf() };
    let a = batch.column_by_name(name).ok_or_else(|| loc.err(name, "is missing"))?;
    if a.null_count() > 0 {
        return Err(loc.err(name, "holds nulls; expected a flag in every frame"));
    }
    match a.data_type() {
        DataType::Boolean => Ok(a.as_boolean().iter().map(|v| v.unwrap_or(false)).collect()),
        _ => Ok(integers(batch, name, path)?.into_iter().map(|v| v != 0).collect()),
    }
}
