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
    let key = |k: &str| format!("{name}/{k}");
    let dataset = |k: &str| -> Result<F32Array, InputError> {
        if !datasets.iter().any(|d| d == k) {
            return Err(loc.episode_err(&key(k), id, format!("is missing; an episode group has observations, actions, rewards, terminations, truncations (found: {})", datasets.join(", "))));
        }
        let ds = group.dataset(k).map_err(|e| loc.err(&key(k), format!("cannot open: {e}")))?;
        hdf5util::read_f32(&ds, loc, &key(k))
    };

    // Observations: a plain dataset or a dict group.
    let src_dim = spec.source_obs_dim();
    let dict_obs = sub_groups.iter().any(|g| g == "observations");
    let obs_path = match (&spec.source, dict_obs) {
        (_, false) => key("observations"),
        (Some(s), true) => key(&format!("observations/{}", s.observation_key)),
        (None, true) => key("observations/observation"),
    };
    let (obs, ag, dg) = if dict_obs {
        let og = group.group("observations").map_err(|e| loc.err(&key("observations"), format!("cannot open: {e}")))?;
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
            (obs, ag, dg)
        } else {
            (obs, sub("achieved_goal")?, sub("desired_goal")?)
        }
    } else {
        (dataset("observations")?, None, None)
    };
    let (n_obs, d) = obs.rows_cols(loc, &key("observations"), Some(id))?;
    if d != src_dim {
        return Err(loc.episode_err(
            &key("observations"),
            id,
            format!("has shape {:?}, expected [T+1, {src_dim}] for env spec `{}`", obs.shape, spec.name),
        ));
    }
    let actions = dataset("actions")?;
    let (t, da) = actions.rows_cols(loc, &key("actions"), Some(id))?;
    if da != spec.action_dim {
        return Err(loc.episode_err(
            &key("actions"),
            id,
            format!("has shape {:?}, expected [T, {}] for env spec `{}`", actions.shape, spec.action_dim, spec.name),
        ));
    }
    let rewards = dataset("rewards")?;
    let term = {
        let a = dataset("terminations")?;
        a.values.iter().map(|&v| v != 0.0).collect::<Vec<bool>>()
    };
    let trunc = {
        let a = dataset("truncations")?;
        a.values.iter().map(|&v| v != 0.0).collect::<Vec<bool>>()
    };
    // Lengths within the episode must agree: T+1 observations for T actions.
    let mut lengths = vec![
        ("observations", n_obs, t + 1),
        ("rewards", rewards.values.len(), t),
        ("terminations", term.len(), t),
        ("truncations", trunc.len(), t),
    ];
    let g = layout.goal_dim.unwrap_or(0);
    if layout.goal_dim.is_some() {
        let Some(dg) = &dg else {
            return Err(loc.episode_err(
                &key("observations/desired_goal"),
                id,
                format!(
                    "is missing: env spec `{}` has goals, so observations must be a dict with desired_goal",
                    spec.name
                ),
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
        if let Some(ag) = &ag {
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
    }
    for (k, got, want) in lengths {
        if got != want {
            return Ok(Err(loc.episode_err(
                &key(k),
                id,
                format!("has {got} rows, expected {want} (actions has T = {t} rows; observations need T+1); the episode is ragged"),
            )));
        }
    }

    let od = spec.obs_dim;
    let obs_kept = match canonical_obs(&obs.values, spec, loc, &obs_path, Some(id)) {
        Ok(o) => o,
        Err(problem) => return Ok(Err(problem)),
    };
    // The simulator state, when the raw observation holds it (FrankaKitchen-v1).
    let (mut qpos, mut qvel) = (Vec::new(), Vec::new());
    if let Some(source) = spec.source.as_ref().filter(|s| s.carries_state()) {
        for row in obs.values.chunks_exact(source.obs_dim) {
            source.state_of(row, &mut qpos, &mut qvel);
        }
    }
    let (nq, nv) = (qpos.len() / (t + 1), qvel.len() / (t + 1));
    let mut ep = Episode {
        episode: id,
        qpos: qpos[..t * nq].to_vec(),
        qvel: qvel[..t * nv].to_vec(),
        next_qpos: qpos[nq..].to_vec(),
        next_qvel: qvel[nv..].to_vec(),
        obs: obs_kept[..t * od].to_vec(),
        next_obs: obs_kept[od..(t + 1) * od].to_vec(),
        action: actions.values,
        reward: rewards.values,
        terminated: term,
        truncated: trunc,
        ..Default::default()
    };
    if g > 0 {
        let dg = dg.expect("checked above").values;
        ep.desired_goal = dg[..t * g].to_vec();
        match ag {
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
    Ok(check_finite(&ep, layout, loc, &KEYS).map(|_| ep))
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
