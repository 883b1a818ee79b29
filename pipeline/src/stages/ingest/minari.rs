//! Minari dataset directories.
//!
//! Layout: `DIR/data/main_data.hdf5` with one group `episode_{i}` per episode, each holding
//! `observations` (T+1 rows: a dataset, or for dict observation spaces a group with datasets
//! `observation`, `achieved_goal`, `desired_goal`), `actions` (T), `rewards` (T),
//! `terminations` (T) and `truncations` (T) (booleans, stored by h5py as int8 enums).
//! `DIR/data/metadata.json` (Minari 0.5; `DIR/metadata.json` is read when that is absent), when
//! present, gives `dataset_id` and `total_episodes` (checked).
//!
//! The episode id is `i` from the group name. The observation vector's key inside a dict is the
//! spec's `source.observation_key` (default `observation`); it is mapped onto the canonical
//! layout with the spec's source layout. When the spec lists `source.goal_groups`, the dict goals
//! are groups of per-task datasets (Franka-Kitchen), concatenated in the declared order. For
//! goal envs without stored achieved goals, they are computed from the observations with the
//! env spec's goal layout.
//!
//! The checks and the assembly of an episode from its arrays ([`EpisodeObs`], [`EpisodeSteps`],
//! [`build_episode`]) are shared with the Arrow/Parquet storage's reader
//! ([`super::minari_arrow`]), so both storages of one dataset give the same transitions.

use super::hdf5util::{self, F32Array};
use super::{ColumnKeys, InputError, Locator, ReadResult, canonical_obs, check_finite};
use crate::data::episodes::Episode;
use caiac_schemas::{EnvSpec, GoalGroup, TransitionsLayout};
use hdf5_reader::group::Group;
use std::path::{Path, PathBuf};

/// The column names errors about an episode's values use (both storages name them alike).
pub(super) const KEYS: ColumnKeys = ColumnKeys {
    obs: "observations",
    action: "actions",
    next_obs: "observations",
    reward: "rewards",
    achieved_goal: "observations/achieved_goal",
    desired_goal: "observations/desired_goal",
};

/// The dataset directory and its `data/main_data.hdf5` for a dataset directory or the file.
fn dataset_paths(path: &Path) -> Result<(PathBuf, PathBuf), InputError> {
    let (dir, h5) = if path.is_dir() {
        (path.to_path_buf(), path.join("data").join("main_data.hdf5"))
    } else {
        (path.parent().and_then(|p| p.parent()).map(Path::to_path_buf).unwrap_or_default(), path.to_path_buf())
    };
    if !h5.exists() {
        return Err(InputError {
            file: h5,
            key: None,
            episode: None,
            message: "is missing: a Minari dataset directory holds data/main_data.hdf5".into(),
        });
    }
    Ok((dir, h5))
}

/// The file's `episode_{id}` groups as (id, group name), by id: every such name parses, each
/// id appears once (`episode_1` and `episode_01` name one id), and there is at least one.
fn episode_groups(root: &Group, loc: &Locator) -> Result<Vec<(u64, String)>, InputError> {
    let (mut names, _) = hdf5util::members(root, loc, "/")?;
    names.retain(|n| n.starts_with("episode_"));
    let mut ids: Vec<(u64, String)> = Vec::new();
    for name in names {
        let id =
            name["episode_".len()..].parse::<u64>().map_err(|_| loc.err(&name, "is not named episode_{integer}"))?;
        ids.push((id, name));
    }
    ids.sort();
    if let Some(w) = ids.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(loc
            .err(&w[1].1, format!("names episode {} as `{}` does; each episode id must appear once", w[0].0, w[0].1)));
    }
    if ids.is_empty() {
        return Err(loc.file_err("has no episode_{i} groups; is this a Minari main_data.hdf5?"));
    }
    Ok(ids)
}

/// The tasks of a dataset whose dict goals are per-task groups (FrankaKitchen-v1's), read from
/// its first episode's `observations/desired_goal`; `None` when its goals are not such groups.
/// Every episode is checked against them as it is read. A dataset in Minari's Arrow or Parquet
/// storage is asked through [`super::minari_arrow::goal_tasks`].
pub(crate) fn goal_tasks(path: &Path) -> Result<Option<Vec<String>>, InputError> {
    if super::minari_arrow::is_arrow_storage(path) {
        return super::minari_arrow::goal_tasks(path);
    }
    let (_, h5) = dataset_paths(path)?;
    let loc = Locator { file: h5.clone() };
    let file = hdf5util::open(&loc)?;
    let root = file.root_group().map_err(|e| loc.file_err(format!("cannot read the root group: {e}")))?;
    let ids = episode_groups(&root, &loc)?;
    let first = &ids[0].1;
    let key = format!("{first}/observations");
    let group = root.group(first).map_err(|e| loc.err(first, format!("cannot open: {e}")))?;
    let (groups, _) = hdf5util::members(&group, &loc, first)?;
    if !groups.iter().any(|g| g == "observations") {
        return Ok(None);
    }
    let obs = group.group("observations").map_err(|e| loc.err(&key, format!("cannot open: {e}")))?;
    let (goal_groups, _) = hdf5util::members(&obs, &loc, &key)?;
    if !goal_groups.iter().any(|g| g == "desired_goal") {
        return Ok(None);
    }
    let key = format!("{key}/desired_goal");
    let goals = obs.group("desired_goal").map_err(|e| loc.err(&key, format!("cannot open: {e}")))?;
    let (_, tasks) = hdf5util::members(&goals, &loc, &key)?;
    Ok(Some(tasks))
}

pub(crate) fn read(path: &Path, spec: &EnvSpec) -> Result<ReadResult, InputError> {
    let (dir, h5) = dataset_paths(path)?;
    // metadata.json is optional; when present it must parse and agree with the file.
    let meta_path = [dir.join("data").join("metadata.json"), dir.join("metadata.json")]
        .into_iter()
        .find(|p| p.exists())
        .unwrap_or_else(|| dir.join("data").join("metadata.json"));
    let metadata = if meta_path.exists() { Some(read_metadata(&meta_path)?) } else { None };

    let loc = Locator { file: h5.clone() };
    let file = hdf5util::open(&loc)?;
    let root = file.root_group().map_err(|e| loc.file_err(format!("cannot read the root group: {e}")))?;
    let ids = episode_groups(&root, &loc)?;
    if let Some(m) = &metadata {
        check_metadata(m, &meta_path, spec, ids.len(), &format!("{} has", h5.display()))?;
    }
    let layout = TransitionsLayout::for_spec(spec, spec.source_carries_state());
    let mut episodes = Vec::new();
    for (id, name) in &ids {
        let group = root.group(name).map_err(|e| loc.err(name, format!("cannot open: {e}")))?;
        episodes.push(read_episode(&group, name, *id, spec, &layout, &loc)?);
    }
    let dataset_id = dataset_id(metadata.as_ref(), &dir);
    Ok(ReadResult { source: format!("ingest:minari:{dataset_id}"), episodes, terminal_rows_dropped: 0 })
}

/// Reads and parses a `metadata.json`.
pub(crate) fn read_metadata(path: &Path) -> Result<serde_json::Value, InputError> {
    let err = |message: String| InputError { file: path.to_path_buf(), key: None, episode: None, message };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| err(format!("is not valid JSON: {e}")))
}

/// Checks a dataset's metadata against what was found and the spec: `total_episodes` must
/// count the `episodes` found (`found` says where, e.g. "data/ has"), and the spaces must fit
/// the spec ([`check_spaces`]).
pub(crate) fn check_metadata(
    metadata: &serde_json::Value,
    path: &Path,
    spec: &EnvSpec,
    episodes: usize,
    found: &str,
) -> Result<(), InputError> {
    if let Some(total) = metadata.get("total_episodes").and_then(|v| v.as_u64())
        && total != episodes as u64
    {
        return Err(InputError {
            file: path.to_path_buf(),
            key: Some("total_episodes".into()),
            episode: None,
            message: format!("says {total} but {found} {episodes} episodes; is the dataset complete?"),
        });
    }
    check_spaces(metadata, spec, path)
}

/// The metadata's `dataset_id`, or the dataset directory's name.
pub(crate) fn dataset_id(metadata: Option<&serde_json::Value>, dir: &Path) -> String {
    metadata
        .and_then(|m| m.get("dataset_id"))
        .and_then(|v| v.as_str())
        .map(str::to_string)
        .unwrap_or_else(|| dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default())
}

/// Checks the spaces metadata.json declares against the spec the data is read with: a
/// dataset whose metadata contradicts its data is refused instead of read on trust. Minari
/// stores each space as a JSON string (or object) with `type`, `shape` and, for Dict spaces,
/// `subspaces`; only Box spaces carry a flat shape to compare.
pub(crate) fn check_spaces(metadata: &serde_json::Value, spec: &EnvSpec, path: &Path) -> Result<(), InputError> {
    let space = |key: &str| -> Option<serde_json::Value> {
        match metadata.get(key)? {
            serde_json::Value::String(s) => serde_json::from_str(s).ok(),
            v @ serde_json::Value::Object(_) => Some(v.clone()),
            _ => None,
        }
    };
    let err = |key: &str, message: String| InputError {
        file: path.to_path_buf(),
        key: Some(key.to_string()),
        episode: None,
        message,
    };
    let shape = |s: &serde_json::Value| -> Option<Vec<u64>> {
        s.get("shape")?.as_array()?.iter().map(|d| d.as_u64()).collect()
    };
    if let Some(a) = space("action_space") {
        let kind = a.get("type").and_then(|t| t.as_str()).unwrap_or("?");
        if kind != "Box" {
            return Err(err(
                "action_space",
                format!("is a `{kind}` space; caiac reads continuous (Box) actions of {} dims", spec.action_dim),
            ));
        }
        if let Some(s) = shape(&a).filter(|s| s.as_slice() != [spec.action_dim as u64]) {
            return Err(err(
                "action_space",
                format!("has shape {s:?}, but env spec `{}` has {} action dims", spec.name, spec.action_dim),
            ));
        }
    }
    if let Some(o) = space("observation_space")
        && o.get("type").and_then(|t| t.as_str()) == Some("Box")
    {
        let width = spec.source_obs_dim();
        if let Some(s) = shape(&o).filter(|s| s.as_slice() != [width as u64]) {
            return Err(err(
                "observation_space",
                format!("has shape {s:?}, but env spec `{}` reads observations of {width} dims", spec.name),
            ));
        }
    }
    Ok(())
}

/// Reads one episode group. Structural problems (missing key, wrong width) are returned as
/// `Err`; problems of this episode's values or lengths as `Ok(Err(..))`, so they can be dropped.
fn read_episode(
    group: &Group,
    name: &str,
    id: u64,
    spec: &EnvSpec,
    layout: &TransitionsLayout,
    loc: &Locator,
) -> Result<Result<Episode, InputError>, InputError> {
    let (sub_groups, datasets) = hdf5util::members(group, loc, name)?;
    let episode = EpisodeGroup { group, at: EpisodeAt { loc, id, prefix: format!("{name}/") }, datasets };
    let obs = read_observations(&episode, spec, &sub_groups)?;
    let steps = read_steps(&episode)?;
    build_episode(&episode.at, spec, layout, obs, steps)
}

/// Where an episode's arrays were read, as its errors name them: the file, the episode id,
/// and the prefix of every key (`episode_3/` in the HDF5 storage; none in the Arrow storage,
/// where each episode has its own file).
pub(super) struct EpisodeAt<'a> {
    pub loc: &'a Locator,
    pub id: u64,
    pub prefix: String,
}

impl EpisodeAt<'_> {
    /// The full key of member `k`.
    pub fn key(&self, k: &str) -> String {
        format!("{}{k}", self.prefix)
    }

    /// An error about member `k` of this episode.
    pub fn err(&self, k: &str, message: impl Into<String>) -> InputError {
        self.loc.episode_err(&self.key(k), self.id, message)
    }
}

/// One `episode_{id}` group as it is read: its datasets, and the id and file its errors name.
struct EpisodeGroup<'a> {
    group: &'a Group,
    at: EpisodeAt<'a>,
    /// The group's member datasets.
    datasets: Vec<String>,
}

impl EpisodeGroup<'_> {
    /// Member dataset `k`, read as f32; its absence is an error.
    fn dataset(&self, k: &str) -> Result<F32Array, InputError> {
        let (loc, key) = (self.at.loc, self.at.key(k));
        if !self.datasets.iter().any(|d| d == k) {
            return Err(self.at.err(k, format!("is missing; an episode group has observations, actions, rewards, terminations, truncations (found: {})", self.datasets.join(", "))));
        }
        let ds = self.group.dataset(k).map_err(|e| loc.err(&key, format!("cannot open: {e}")))?;
        hdf5util::read_f32(&ds, loc, &key)
    }
}

/// An episode's observations (T+1 rows in the source layout) and its stored goals, as either
/// storage reads them; their widths are checked by [`build_episode`].
pub(super) struct EpisodeObs {
    pub obs: F32Array,
    /// The key the observation vector was read from, as errors about its values name it.
    pub path: String,
    /// `None` where the dataset stores no achieved goals (they are computed) or no goals.
    pub achieved: Option<F32Array>,
    pub desired: Option<F32Array>,
}

/// Reads the observations, a plain dataset or a dict group.
fn read_observations(episode: &EpisodeGroup, spec: &EnvSpec, sub_groups: &[String]) -> Result<EpisodeObs, InputError> {
    let dict_obs = sub_groups.iter().any(|g| g == "observations");
    if !dict_obs {
        let obs = episode.dataset("observations")?;
        return Ok(EpisodeObs { obs, path: episode.at.key("observations"), achieved: None, desired: None });
    }
    read_dict_observations(episode, spec)
}

/// The observation vector, achieved goals and desired goals of a dict `observations` group.
fn read_dict_observations(episode: &EpisodeGroup, spec: &EnvSpec) -> Result<EpisodeObs, InputError> {
    let (loc, at) = (episode.at.loc, &episode.at);
    let og = episode
        .group
        .group("observations")
        .map_err(|e| loc.err(&at.key("observations"), format!("cannot open: {e}")))?;
    let (_, od) = hdf5util::members(&og, loc, &at.key("observations"))?;
    let sub = |k: &str| -> Result<Option<F32Array>, InputError> {
        if !od.iter().any(|d| d == k) {
            return Ok(None);
        }
        let full = at.key(&format!("observations/{k}"));
        let ds = og.dataset(k).map_err(|e| loc.err(&full, format!("cannot open: {e}")))?;
        Ok(Some(hdf5util::read_f32(&ds, loc, &full)?))
    };
    let obs_key = observation_key(spec);
    let path = at.key(&format!("observations/{obs_key}"));
    let obs = sub(obs_key)?.ok_or_else(|| {
        at.err(
            &format!("observations/{obs_key}"),
            format!("is missing from the dict observations (found: {})", od.join(", ")),
        )
    })?;
    let groups = spec.source.as_ref().map(|s| s.goal_groups.as_slice()).unwrap_or_default();
    if groups.is_empty() {
        return Ok(EpisodeObs { obs, path, achieved: sub("achieved_goal")?, desired: sub("desired_goal")? });
    }
    let achieved = goal_groups(&og, groups, &at.key("observations/achieved_goal"), at.id, loc)?;
    let desired = goal_groups(&og, groups, &at.key("observations/desired_goal"), at.id, loc)?;
    Ok(EpisodeObs { obs, path, achieved, desired })
}

/// The key of the observation vector inside dict observations: the spec's
/// `source.observation_key`, by default `observation`.
pub(crate) fn observation_key(spec: &EnvSpec) -> &str {
    spec.source.as_ref().map_or("observation", |s| s.observation_key.as_str())
}

/// An episode's per-step arrays (T rows each, before their lengths are compared).
pub(super) struct EpisodeSteps {
    pub actions: F32Array,
    pub rewards: F32Array,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
}

/// Reads the actions, rewards, terminations and truncations.
fn read_steps(episode: &EpisodeGroup) -> Result<EpisodeSteps, InputError> {
    let flags = |a: F32Array| a.values.iter().map(|&v| v != 0.0).collect::<Vec<bool>>();
    Ok(EpisodeSteps {
        actions: episode.dataset("actions")?,
        rewards: episode.dataset("rewards")?,
        terminated: flags(episode.dataset("terminations")?),
        truncated: flags(episode.dataset("truncations")?),
    })
}

/// The episode from the arrays either storage read: checks the observation and action widths
/// against the spec (structural: `Err`), then that every array has the rows it needs (T+1
/// observations and goals, T of the rest), builds the episode ([`assemble`]) and checks its
/// values are finite (this episode's problems: `Ok(Err(..))`, so they can be dropped).
pub(super) fn build_episode(
    at: &EpisodeAt,
    spec: &EnvSpec,
    layout: &TransitionsLayout,
    obs: EpisodeObs,
    steps: EpisodeSteps,
) -> Result<Result<Episode, InputError>, InputError> {
    let src_dim = spec.source_obs_dim();
    let (rows, d) = obs.obs.rows_cols(at.loc, &at.key("observations"), Some(at.id))?;
    if d != src_dim {
        return Err(at.err(
            "observations",
            format!("has shape {:?}, expected [T+1, {src_dim}] for env spec `{}`", obs.obs.shape, spec.name),
        ));
    }
    let (t, da) = steps.actions.rows_cols(at.loc, &at.key("actions"), Some(at.id))?;
    if da != spec.action_dim {
        return Err(at.err(
            "actions",
            format!(
                "has shape {:?}, expected [T, {}] for env spec `{}`",
                steps.actions.shape, spec.action_dim, spec.name
            ),
        ));
    }
    // Lengths within the episode must agree: T+1 observations for T actions.
    let mut lengths = vec![
        ("observations", rows, t + 1),
        ("rewards", steps.rewards.values.len(), t),
        ("terminations", steps.terminated.len(), t),
        ("truncations", steps.truncated.len(), t),
    ];
    lengths.extend(check_goals(at, spec, layout, &obs, t)?);
    if let Some(problem) = ragged(at, &lengths, t) {
        return Ok(Err(problem));
    }
    Ok(assemble(at, spec, layout, obs, steps, t).and_then(|ep| check_finite(&ep, layout, at.loc, &KEYS).map(|_| ep)))
}

/// One array's rows against the rows it needs: (key within the episode, rows, rows wanted).
type RowCount = (&'static str, usize, usize);

/// Goal envs: checks that the desired goals (and achieved goals, where stored) are present and
/// of the spec's goal width, and returns their row counts for the length check.
fn check_goals(
    at: &EpisodeAt,
    spec: &EnvSpec,
    layout: &TransitionsLayout,
    obs: &EpisodeObs,
    t: usize,
) -> Result<Vec<RowCount>, InputError> {
    let mut lengths = Vec::new();
    let Some(g) = layout.goal_dim else { return Ok(lengths) };
    let Some(dg) = &obs.desired else {
        return Err(at.err(
            "observations/desired_goal",
            format!("is missing: env spec `{}` has goals, so observations must be a dict with desired_goal", spec.name),
        ));
    };
    for (key, goal) in [("observations/desired_goal", Some(dg)), ("observations/achieved_goal", obs.achieved.as_ref())]
    {
        let Some(goal) = goal else { continue };
        let (n, gd) = goal.rows_cols(at.loc, &at.key(key), Some(at.id))?;
        if gd != g {
            return Err(at.err(key, format!("has shape {:?}, expected [T+1, {g}]", goal.shape)));
        }
        lengths.push((key, n, t + 1));
    }
    Ok(lengths)
}

/// The first array whose rows differ from the rows it needs, as this episode's problem.
fn ragged(at: &EpisodeAt, lengths: &[RowCount], t: usize) -> Option<InputError> {
    lengths.iter().find(|(_, got, want)| got != want).map(|&(k, got, want)| {
        at.err(
            k,
            format!("has {got} rows, expected {want} (actions has T = {t} rows; observations need T+1); the episode is ragged"),
        )
    })
}

/// The episode from its checked arrays: observations mapped onto the canonical layout, the
/// simulator state where the raw observation holds it, and the goals of goal envs (computed
/// from the observations when the dataset stores no achieved goals).
fn assemble(
    at: &EpisodeAt,
    spec: &EnvSpec,
    layout: &TransitionsLayout,
    obs: EpisodeObs,
    steps: EpisodeSteps,
    t: usize,
) -> Result<Episode, InputError> {
    let (od, g) = (spec.obs_dim, layout.goal_dim.unwrap_or(0));
    let obs_kept = canonical_obs(&obs.obs.values, spec, at.loc, &obs.path, Some(at.id))?;
    // The simulator state, when the raw observation holds it (FrankaKitchen-v1).
    let (mut qpos, mut qvel) = (Vec::new(), Vec::new());
    if let Some(source) = spec.source.as_ref().filter(|s| s.carries_state()) {
        for row in obs.obs.values.chunks_exact(source.obs_dim) {
            source.state_of(row, &mut qpos, &mut qvel);
        }
    }
    let (nq, nv) = (qpos.len() / (t + 1), qvel.len() / (t + 1));
    let mut ep = Episode {
        episode: at.id,
        qpos: qpos[..t * nq].to_vec(),
        qvel: qvel[..t * nv].to_vec(),
        next_qpos: qpos[nq..].to_vec(),
        next_qvel: qvel[nv..].to_vec(),
        obs: obs_kept[..t * od].to_vec(),
        next_obs: obs_kept[od..(t + 1) * od].to_vec(),
        action: steps.actions.values,
        reward: steps.rewards.values,
        terminated: steps.terminated,
        truncated: steps.truncated,
        ..Default::default()
    };
    if g > 0
        && let Some(dg) = obs.desired
    {
        ep.desired_goal = dg.values[..t * g].to_vec();
        match obs.achieved {
            Some(ag) => {
                ep.achieved_goal = ag.values[..t * g].to_vec();
                ep.next_achieved_goal = ag.values[g..(t + 1) * g].to_vec();
            }
            None => {
                ep.achieved_goal = ep.obs.chunks_exact(od).flat_map(|o| spec.achieved_goal(o)).collect();
                ep.next_achieved_goal = ep.next_obs.chunks_exact(od).flat_map(|o| spec.achieved_goal(o)).collect();
            }
        }
    }
    Ok(ep)
}

/// A dict goal stored as one dataset per task (`observations/desired_goal/microwave`, ...): the
/// declared tasks' rows concatenated in order, as one `[T+1, goal_dim]` array. `None` when the
/// group is absent.
fn goal_groups(
    parent: &Group,
    groups: &[GoalGroup],
    full_key: &str,
    id: u64,
    loc: &Locator,
) -> Result<Option<F32Array>, InputError> {
    let name = full_key.rsplit('/').next().unwrap_or(full_key);
    let (sub_groups, _) = hdf5util::members(parent, loc, full_key)?;
    if !sub_groups.iter().any(|g| g == name) {
        return Ok(None);
    }
    let group = parent.group(name).map_err(|e| loc.err(full_key, format!("cannot open: {e}")))?;
    let (_, tasks) = hdf5util::members(&group, loc, full_key)?;
    let joined = join_goal_tasks(&tasks, groups, full_key, id, loc, |task, key| {
        let ds = group.dataset(task).map_err(|e| loc.err(key, format!("cannot open: {e}")))?;
        hdf5util::read_f32(&ds, loc, key)
    })?;
    Ok(Some(joined))
}

/// Per-task goal arrays (Franka-Kitchen's dict goals, in either storage) joined into one
/// `[T+1, goal_dim]` array, the spec's `source.goal_groups` in their declared order: `tasks`
/// are the task names the episode stores under `full_key`, `read(task, key)` reads one. A
/// missing or extra task, a task of the wrong width or of other rows than the rest is an error
/// naming it.
pub(super) fn join_goal_tasks(
    tasks: &[String],
    groups: &[GoalGroup],
    full_key: &str,
    id: u64,
    loc: &Locator,
    mut read: impl FnMut(&str, &str) -> Result<F32Array, InputError>,
) -> Result<F32Array, InputError> {
    let declared: Vec<&str> = groups.iter().map(|g| g.name.as_str()).collect();
    let mut found = tasks.to_vec();
    found.sort();
    let mut want: Vec<String> = declared.iter().map(|s| s.to_string()).collect();
    want.sort();
    if found != want {
        return Err(loc.episode_err(
            full_key,
            id,
            format!(
                "holds the tasks [{}], but the env spec's source.goal_groups declare [{}]; every episode carries the same tasks, and a spec without source.tasks must list them as its goal groups (see schemas/envs/kitchen-minari.toml)",
                tasks.join(", "),
                declared.join(", ")
            ),
        ));
    }
    let mut parts = Vec::with_capacity(groups.len());
    let mut rows = None;
    for g in groups {
        let k = format!("{full_key}/{}", g.name);
        let mut a = read(&g.name, &k)?;
        if a.shape.len() == 1 {
            a.shape.push(1);
        }
        let (n, d) = a.rows_cols(loc, &k, Some(id))?;
        if d != g.dim {
            return Err(loc.episode_err(&k, id, format!("has shape {:?}, expected [T+1, {}]", a.shape, g.dim)));
        }
        if *rows.get_or_insert(n) != n {
            return Err(loc.episode_err(
                &k,
                id,
                format!("has {n} rows, expected {} like the other tasks", rows.unwrap_or(0)),
            ));
        }
        parts.push(a);
    }
    let n = rows.unwrap_or(0);
    let dim: usize = groups.iter().map(|g| g.dim).sum();
    let mut values = Vec::with_capacity(n * dim);
    for r in 0..n {
        for (a, g) in parts.iter().zip(groups) {
            values.extend_from_slice(&a.values[r * g.dim..(r + 1) * g.dim]);
        }
    }
    Ok(F32Array { values, shape: vec![n, dim] })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Spaces in metadata.json that contradict the spec the data is read with are refused.
    #[test]
    fn metadata_spaces_that_contradict_the_data_are_refused() {
        let spec = EnvSpec::builtin("push2").unwrap();
        let path = Path::new("d/data/metadata.json");
        let boxed = |dims: usize| format!(r#"{{"type": "Box", "dtype": "float32", "shape": [{dims}]}}"#);
        let meta = |action: String, obs: String| serde_json::json!({"action_space": action, "observation_space": obs});
        let width = spec.source_obs_dim();
        assert!(check_spaces(&meta(boxed(spec.action_dim), boxed(width)), &spec, path).is_ok());
        let err = |m: serde_json::Value| check_spaces(&m, &spec, path).unwrap_err().to_string();
        assert!(err(meta(r#"{"type": "Discrete", "n": 4}"#.into(), boxed(width))).contains("`Discrete` space"));
        assert!(err(meta(boxed(spec.action_dim + 1), boxed(width))).contains("action dims"));
        assert!(err(meta(boxed(spec.action_dim), boxed(width + 3))).contains("observations of"));
        // A Dict observation space has no flat shape to compare; metadata without spaces passes.
        let dict = r#"{"type": "Dict", "subspaces": {}}"#.to_string();
        assert!(check_spaces(&meta(boxed(spec.action_dim), dict), &spec, path).is_ok());
        assert!(check_spaces(&serde_json::json!({}), &spec, path).is_ok());
    }
}
