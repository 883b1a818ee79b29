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

use super::hdf5util::{self, F32Array};
use super::{ColumnKeys, InputError, Locator, ReadResult, canonical_obs, check_finite};
use crate::data::episodes::Episode;
use caiac_schemas::{EnvSpec, GoalGroup, TransitionsLayout};
use hdf5_reader::group::Group;
use std::path::{Path, PathBuf};

const KEYS: ColumnKeys = ColumnKeys {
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
/// Every episode is checked against them as it is read.
pub(crate) fn goal_tasks(path: &Path) -> Result<Option<Vec<String>>, InputError> {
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
    let metadata: Option<serde_json::Value> = if meta_path.exists() {
        let text = std::fs::read_to_string(&meta_path).map_err(|e| InputError {
            file: meta_path.clone(),
            key: None,
            episode: None,
            message: e.to_string(),
        })?;
        Some(serde_json::from_str(&text).map_err(|e| InputError {
            file: meta_path.clone(),
            key: None,
            episode: None,
            message: format!("is not valid JSON: {e}"),
        })?)
    } else {
        None
    };

    let loc = Locator { file: h5.clone() };
    let file = hdf5util::open(&loc)?;
    let root = file.root_group().map_err(|e| loc.file_err(format!("cannot read the root group: {e}")))?;
    let ids = episode_groups(&root, &loc)?;
    if let Some(total) = metadata.as_ref().and_then(|m| m.get("total_episodes")).and_then(|v| v.as_u64())
        && total != ids.len() as u64
    {
        return Err(InputError {
            file: meta_path.clone(),
            key: Some("total_episodes".into()),
            episode: None,
            message: format!("says {total} but {} has {} episode groups", h5.display(), ids.len()),
        });
    }

    if let Some(m) = &metadata {
        check_spaces(m, spec, &meta_path)?;
    }
    let layout = TransitionsLayout::for_spec(spec, spec.source_carries_state());
    let mut episodes = Vec::new();
    for (id, name) in &ids {
        let group = root.group(name).map_err(|e| loc.err(name, format!("cannot open: {e}")))?;
        episodes.push(read_episode(&group, name, *id, spec, &layout, &loc)?);
    }
    let dataset_id = metadata
        .as_ref()
        .and_then(|m| m.get("dataset_id"))
        .and_then(|v| v.as_str())
        .map(str::to_string)
        .unwrap_or_else(|| dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default());
    Ok(ReadResult { source: format!("ingest:minari:{dataset_id}"), episodes, terminal_rows_dropped: 0 })
}

/// Checks the spaces metadata.json declares against the spec the data is read with: a
/// dataset whose metadata contradicts its data is refused instead of read on trust. Minari
/// stores each space as a JSON string (or object) with `type`, `shape` and, for Dict spaces,
/// `subspaces`; only Box spaces carry a flat shape to compare.
fn check_spaces(metadata: &serde_json::Value, spec: &EnvSpec, path: &Path) -> Result<(), InputError> {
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
    let episode = EpisodeGroup { group, name, id, loc, datasets };
    let obs = read_observations(&episode, spec, &sub_groups)?;
    let steps = read_steps(&episode, spec)?;
    let t = steps.t;
    // Lengths within the episode must agree: T+1 observations for T actions.
    let mut lengths = vec![
        ("observations", obs.rows, t + 1),
        ("rewards", steps.rewards.values.len(), t),
        ("terminations", steps.terminated.len(), t),
        ("truncations", steps.truncated.len(), t),
    ];
    lengths.extend(check_goals(&episode, spec, layout, &obs, t)?);
    if let Some(problem) = ragged(&episode, &lengths, t) {
        return Ok(Err(problem));
    }
    Ok(assemble(&episode, spec, layout, obs, steps).and_then(|ep| check_finite(&ep, layout, loc, &KEYS).map(|_| ep)))
}

/// One `episode_{id}` group as it is read: its datasets, and the id and file its errors name.
struct EpisodeGroup<'a> {
    group: &'a Group,
    /// The group's name, the prefix of every key an error names.
    name: &'a str,
    id: u64,
    loc: &'a Locator,
    /// The group's member datasets.
    datasets: Vec<String>,
}

impl EpisodeGroup<'_> {
    /// The full key of member `k`.
    fn key(&self, k: &str) -> String {
        format!("{}/{k}", self.name)
    }

    /// Member dataset `k`, read as f32; its absence is an error.
    fn dataset(&self, k: &str) -> Result<F32Array, InputError> {
        if !self.datasets.iter().any(|d| d == k) {
            return Err(self.loc.episode_err(&self.key(k), self.id, format!("is missing; an episode group has observations, actions, rewards, terminations, truncations (found: {})", self.datasets.join(", "))));
        }
        let ds = self.group.dataset(k).map_err(|e| self.loc.err(&self.key(k), format!("cannot open: {e}")))?;
        hdf5util::read_f32(&ds, self.loc, &self.key(k))
    }
}

/// An episode's observations (T+1 rows in the source layout) and its stored goals.
struct EpisodeObs {
    obs: F32Array,
    /// The key the observation vector was read from, as errors about its values name it.
    path: String,
    /// Rows of `obs`.
    rows: usize,
    achieved: Option<F32Array>,
    desired: Option<F32Array>,
}

/// Reads the observations, a plain dataset or a dict group, and checks their width.
fn read_observations(episode: &EpisodeGroup, spec: &EnvSpec, sub_groups: &[String]) -> Result<EpisodeObs, InputError> {
    let (loc, id) = (episode.loc, episode.id);
    let src_dim = spec.source_obs_dim();
    let dict_obs = sub_groups.iter().any(|g| g == "observations");
    let path = match (&spec.source, dict_obs) {
        (_, false) => episode.key("observations"),
        (Some(s), true) => episode.key(&format!("observations/{}", s.observation_key)),
        (None, true) => episode.key("observations/observation"),
    };
    let StoredObs { obs, achieved, desired } = if dict_obs {
        read_dict_observations(episode, spec)?
    } else {
        StoredObs { obs: episode.dataset("observations")?, achieved: None, desired: None }
    };
    let (rows, d) = obs.rows_cols(loc, &episode.key("observations"), Some(id))?;
    if d != src_dim {
        return Err(loc.episode_err(
            &episode.key("observations"),
            id,
            format!("has shape {:?}, expected [T+1, {src_dim}] for env spec `{}`", obs.shape, spec.name),
        ));
    }
    Ok(EpisodeObs { obs, path, rows, achieved, desired })
}

/// The observation vector and goals an episode group stores; goals are `None` where it lacks
/// them.
struct StoredObs {
    obs: F32Array,
    achieved: Option<F32Array>,
    desired: Option<F32Array>,
}

/// The observation vector, achieved goals and desired goals of a dict `observations` group.
fn read_dict_observations(episode: &EpisodeGroup, spec: &EnvSpec) -> Result<StoredObs, InputError> {
    let (loc, id) = (episode.loc, episode.id);
    let key = |k: &str| episode.key(k);
    let og =
        episode.group.group("observations").map_err(|e| loc.err(&key("observations"), format!("cannot open: {e}")))?;
    let (_, od) = hdf5util::members(&og, loc, &key("observations"))?;
    let sub = |k: &str| -> Result<Option<F32Array>, InputError> {
        if !od.iter().any(|d| d == k) {
            return Ok(None);
        }
        let full = key(&format!("observations/{k}"));
        let ds = og.dataset(k).map_err(|e| loc.err(&full, format!("cannot open: {e}")))?;
        Ok(Some(hdf5util::read_f32(&ds, loc, &full)?))
    };
    let obs_key = spec.source.as_ref().map_or("observation", |s| s.observation_key.as_str());
    let obs = sub(obs_key)?.ok_or_else(|| {
        loc.episode_err(
            &key(&format!("observations/{obs_key}")),
            id,
            format!("is missing from the dict observations (found: {})", od.join(", ")),
        )
    })?;
    let groups = spec.source.as_ref().map(|s| s.goal_groups.as_slice()).unwrap_or_default();
    if !groups.is_empty() {
        let ag = goal_groups(&og, groups, &key("observations/achieved_goal"), id, loc)?;
        let dg = goal_groups(&og, groups, &key("observations/desired_goal"), id, loc)?;
        Ok(StoredObs { obs, achieved: ag, desired: dg })
    } else {
        Ok(StoredObs { obs, achieved: sub("achieved_goal")?, desired: sub("desired_goal")? })
    }
}

/// An episode's per-step arrays (T rows each, before their lengths are compared).
struct EpisodeSteps {
    /// T: rows of `actions`.
    t: usize,
    actions: F32Array,
    rewards: F32Array,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

/// Reads the actions (checking their width), rewards, terminations and truncations.
fn read_steps(episode: &EpisodeGroup, spec: &EnvSpec) -> Result<EpisodeSteps, InputError> {
    let actions = episode.dataset("actions")?;
    let (t, da) = actions.rows_cols(episode.loc, &episode.key("actions"), Some(episode.id))?;
    if da != spec.action_dim {
        return Err(episode.loc.episode_err(
            &episode.key("actions"),
            episode.id,
            format!("has shape {:?}, expected [T, {}] for env spec `{}`", actions.shape, spec.action_dim, spec.name),
        ));
    }
    let rewards = episode.dataset("rewards")?;
    let terminated = {
        let a = episode.dataset("terminations")?;
        a.values.iter().map(|&v| v != 0.0).collect::<Vec<bool>>()
    };
    let truncated = {
        let a = episode.dataset("truncations")?;
        a.values.iter().map(|&v| v != 0.0).collect::<Vec<bool>>()
    };
    Ok(EpisodeSteps { t, actions, rewards, terminated, truncated })
}

/// One array's rows against the rows it needs: (key within the group, rows, rows wanted).
type RowCount = (&'static str, usize, usize);

/// Goal envs: checks that the desired goals (and achieved goals, where stored) are present and
/// of the spec's goal width, and returns their row counts for the length check.
fn check_goals(
    episode: &EpisodeGroup,
    spec: &EnvSpec,
    layout: &TransitionsLayout,
    obs: &EpisodeObs,
    t: usize,
) -> Result<Vec<RowCount>, InputError> {
    let (loc, id, key) = (episode.loc, episode.id, |k: &str| episode.key(k));
    let mut lengths = Vec::new();
    let Some(g) = layout.goal_dim else { return Ok(lengths) };
    let Some(dg) = &obs.desired else {
        return Err(loc.episode_err(
            &key("observations/desired_goal"),
            id,
            format!("is missing: env spec `{}` has goals, so observations must be a dict with desired_goal", spec.name),
        ));
    };
    let (_, gd) = dg.rows_cols(loc, &key("observations/desired_goal"), Some(id))?;
    if gd != g {
        return Err(loc.episode_err(
            &key("observations/desired_goal"),
            id,
            format!("has shape {:?}, expected [T+1, {g}]", dg.shape),
        ));
    }
    lengths.push(("observations/desired_goal", dg.shape[0], t + 1));
    if let Some(ag) = &obs.achieved {
        let (_, gd) = ag.rows_cols(loc, &key("observations/achieved_goal"), Some(id))?;
        if gd != g {
            return Err(loc.episode_err(
                &key("observations/achieved_goal"),
                id,
                format!("has shape {:?}, expected [T+1, {g}]", ag.shape),
            ));
        }
        lengths.push(("observations/achieved_goal", ag.shape[0], t + 1));
    }
    Ok(lengths)
}

/// The first array whose rows differ from the rows it needs, as this episode's problem.
fn ragged(episode: &EpisodeGroup, lengths: &[RowCount], t: usize) -> Option<InputError> {
    lengths.iter().find(|(_, got, want)| got != want).map(|&(k, got, want)| {
        episode.loc.episode_err(
            &episode.key(k),
            episode.id,
            format!("has {got} rows, expected {want} (actions has T = {t} rows; observations need T+1); the episode is ragged"),
        )
    })
}

/// The episode from its checked arrays: observations mapped onto the canonical layout, the
/// simulator state where the raw observation holds it, and the goals of goal envs (computed
/// from the observations when the file stores no achieved goals).
fn assemble(
    episode: &EpisodeGroup,
    spec: &EnvSpec,
    layout: &TransitionsLayout,
    obs: EpisodeObs,
    steps: EpisodeSteps,
) -> Result<Episode, InputError> {
    let (od, t, g) = (spec.obs_dim, steps.t, layout.goal_dim.unwrap_or(0));
    let obs_kept = canonical_obs(&obs.obs.values, spec, episode.loc, &obs.path, Some(episode.id))?;
    // The simulator state, when the raw observation holds it (FrankaKitchen-v1).
    let (mut qpos, mut qvel) = (Vec::new(), Vec::new());
    if let Some(source) = spec.source.as_ref().filter(|s| s.carries_state()) {
        for row in obs.obs.values.chunks_exact(source.obs_dim) {
            source.state_of(row, &mut qpos, &mut qvel);
        }
    }
    let (nq, nv) = (qpos.len() / (t + 1), qvel.len() / (t + 1));
    let mut ep = Episode {
        episode: episode.id,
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
    if g > 0 {
        let dg = obs.desired.expect("checked above").values;
        ep.desired_goal = dg[..t * g].to_vec();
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
/// group is absent; a missing or extra task, or a task of the wrong width, is an error naming it.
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
    let declared: Vec<&str> = groups.iter().map(|g| g.name.as_str()).collect();
    let mut found = tasks.clone();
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
        let ds = group.dataset(&g.name).map_err(|e| loc.err(&k, format!("cannot open: {e}")))?;
        let mut a = hdf5util::read_f32(&ds, loc, &k)?;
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
    Ok(Some(F32Array { values, shape: vec![n, dim] }))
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
