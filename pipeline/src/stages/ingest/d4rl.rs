//! D4RL-style HDF5: flat arrays over all steps of all episodes.
//!
//! Keys: `observations` (N, obs), `actions` (N, act), `rewards` (N), `terminals` (N),
//! optional `timeouts` (N), optional `next_observations` (N, obs); for goal envs the desired
//! goal comes from `infos/goal` or `desired_goals` (N, goal). An episode ends at a row whose
//! terminal or timeout flag is set; rows after the last flag form a final, truncated episode.
//!
//! Without `next_observations` the next state of row i is row i+1 of the same episode, so the
//! last row of each episode has no next state in the file: it is dropped, and the new last row
//! is marked `truncated` (the terminal state itself lies beyond the kept rows). D4RL's own
//! `qlearning_dataset` instead pairs a terminal row with the next episode's first observation;
//! that is harmless for a masked TD target but teaches a world model a jump that never
//! happened, so we drop it and count the dropped terminal steps (`terminal_rows_dropped`).
//!
//! Observations are mapped onto the canonical layout with the spec's source layout (D4RL kitchen:
//! the first 30 of 60 dims are kept).

use super::hdf5util::{self, F32Array};
use super::{ColumnKeys, InputError, Locator, ReadResult, canonical_obs, check_finite};
use crate::data::episodes::Episode;
use caiac_schemas::{EnvSpec, TransitionsLayout};
use hdf5_reader::Hdf5File;
use std::path::Path;

const KEYS: ColumnKeys = ColumnKeys {
    obs: "observations",
    action: "actions",
    next_obs: "next_observations",
    reward: "rewards",
    achieved_goal: "observations",
    desired_goal: "infos/goal",
};

pub(crate) fn read(path: &Path, spec: &EnvSpec) -> Result<ReadResult, InputError> {
    let loc = Locator { file: path.to_path_buf() };
    let file = hdf5util::open(&loc)?;
    let root = file.root_group().map_err(|e| loc.file_err(format!("cannot read the root group: {e}")))?;
    let (groups, datasets) = hdf5util::members(&root, &loc, "/")?;
    let layout = TransitionsLayout::for_spec(spec, false);
    let arrays = read_arrays(&file, &loc, spec, &layout, &groups, &datasets)?;
    let (episodes, terminal_rows_dropped) = split_episodes(&arrays, spec, &layout, &loc)?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(ReadResult { source: format!("ingest:d4rl:{name}"), episodes, terminal_rows_dropped })
}

/// The file's per-step arrays, each of the shape the spec asks for and with one row per step.
/// Observations are still in the file's source layout.
struct D4rlArrays {
    /// Steps in the file (rows of `observations`).
    n: usize,
    obs: F32Array,
    actions: F32Array,
    rewards: F32Array,
    terminals: Vec<bool>,
    timeouts: Option<Vec<bool>>,
    next_obs: Option<F32Array>,
    /// Goal envs: the desired goal per step, flat.
    desired: Option<Vec<f32>>,
}

/// Reads and checks the per-step arrays: each one's presence and shape in turn, then that
/// every array has one row per step.
fn read_arrays(
    file: &Hdf5File,
    loc: &Locator,
    spec: &EnvSpec,
    layout: &TransitionsLayout,
    groups: &[String],
    datasets: &[String],
) -> Result<D4rlArrays, InputError> {
    let has = |k: &str| datasets.iter().any(|d| d == k);
    let need = |k: &str| -> Result<F32Array, InputError> {
        if !has(k) {
            return Err(loc.err(
                k,
                format!(
                    "is missing; a D4RL file has datasets observations, actions, rewards, terminals (found: {})",
                    datasets.join(", ")
                ),
            ));
        }
        let ds = file.dataset(k).map_err(|e| loc.err(k, format!("cannot open: {e}")))?;
        hdf5util::read_f32(&ds, loc, k)
    };

    let src_dim = spec.source_obs_dim();
    let obs = need("observations")?;
    let (n, d) = obs.rows_cols(loc, "observations", None)?;
    if d != src_dim {
        return Err(loc.err(
            "observations",
            format!("has shape {:?}, expected [N, {src_dim}] for env spec `{}`", obs.shape, spec.name),
        ));
    }
    let actions = need("actions")?;
    let (na, da) = actions.rows_cols(loc, "actions", None)?;
    if da != spec.action_dim {
        return Err(loc.err(
            "actions",
            format!("has shape {:?}, expected [N, {}] for env spec `{}`", actions.shape, spec.action_dim, spec.name),
        ));
    }
    let rewards = need("rewards")?;
    let (nr, dr) = rewards.rows_cols(loc, "rewards", None)?;
    if dr != 1 {
        return Err(loc.err("rewards", format!("has shape {:?}, expected [N]", rewards.shape)));
    }
    let terminals = {
        if !has("terminals") {
            return Err(
                loc.err("terminals", "is missing; a D4RL file has datasets observations, actions, rewards, terminals")
            );
        }
        let ds = file.dataset("terminals").map_err(|e| loc.err("terminals", format!("cannot open: {e}")))?;
        hdf5util::read_bool(&ds, loc, "terminals")?.0
    };
    let timeouts = if has("timeouts") {
        let ds = file.dataset("timeouts").map_err(|e| loc.err("timeouts", format!("cannot open: {e}")))?;
        Some(hdf5util::read_bool(&ds, loc, "timeouts")?.0)
    } else {
        None
    };
    let next_obs = if has("next_observations") { Some(need("next_observations")?) } else { None };

    // Every per-step array must have N rows: a mismatch means the arrays are ragged.
    let mut lengths = vec![("actions", na), ("rewards", nr), ("terminals", terminals.len())];
    if let Some(t) = &timeouts {
        lengths.push(("timeouts", t.len()));
    }
    if let Some(no) = &next_obs {
        let (nn, dn) = no.rows_cols(loc, "next_observations", None)?;
        if dn != src_dim {
            return Err(loc.err("next_observations", format!("has shape {:?}, expected [N, {src_dim}]", no.shape)));
        }
        lengths.push(("next_observations", nn));
    }
    // Goal envs: desired goals per step.
    let desired = match layout.goal_dim {
        Some(g) => {
            let goals = read_desired_goals(file, loc, spec, g, groups, has("desired_goals"))?;
            lengths.push((goals.key, goals.rows));
            Some(goals.values)
        }
        None => None,
    };
    for (key, len) in lengths {
        if len != n {
            return Err(loc.err(
                key,
                format!("has {len} rows but observations has {n}; every per-step array needs one row per step"),
            ));
        }
    }
    Ok(D4rlArrays { n, obs, actions, rewards, terminals, timeouts, next_obs, desired })
}

/// A goal env's desired goals as the file holds them.
struct DesiredGoals {
    /// The dataset they were read from: `infos/goal` or `desired_goals`.
    key: &'static str,
    rows: usize,
    values: Vec<f32>,
}

/// Reads the desired goals of `g` dims per step from `infos/goal`, or else `desired_goals`.
fn read_desired_goals(
    file: &Hdf5File,
    loc: &Locator,
    spec: &EnvSpec,
    g: usize,
    groups: &[String],
    has_desired_goals: bool,
) -> Result<DesiredGoals, InputError> {
    let key = if groups.iter().any(|k| k == "infos") && file.dataset("infos/goal").is_ok() {
        "infos/goal"
    } else if has_desired_goals {
        "desired_goals"
    } else {
        return Err(loc.err("infos/goal", format!("is missing: env spec `{}` has goals, so the file needs desired goals in `infos/goal` or `desired_goals`", spec.name)));
    };
    let ds = file.dataset(key).map_err(|e| loc.err(key, format!("cannot open: {e}")))?;
    let a = hdf5util::read_f32(&ds, loc, key)?;
    let (ng, dg) = a.rows_cols(loc, key, None)?;
    if dg != g {
        return Err(loc.err(key, format!("has shape {:?}, expected [N, {g}]", a.shape)));
    }
    Ok(DesiredGoals { key, rows: ng, values: a.values })
}

/// The observations mapped onto the canonical layout.
struct CanonicalObs {
    obs: Vec<f32>,
    /// From `next_observations` where the file has them.
    next: Option<Vec<f32>>,
}

/// Cuts the flat arrays into episodes at each terminal or timeout flag, each episode checked
/// for finite values. Returns the episodes and the number of terminal rows dropped for want
/// of a next state.
fn split_episodes(
    arrays: &D4rlArrays,
    spec: &EnvSpec,
    layout: &TransitionsLayout,
    loc: &Locator,
) -> Result<(Vec<Result<Episode, InputError>>, usize), InputError> {
    let canonical = CanonicalObs {
        obs: canonical_obs(&arrays.obs.values, spec, loc, "observations", None)?,
        next: match &arrays.next_obs {
            Some(a) => Some(canonical_obs(&a.values, spec, loc, "next_observations", None)?),
            None => None,
        },
    };
    let n = arrays.n;
    let mut episodes = Vec::new();
    let mut start = 0usize;
    let mut id = 0u64;
    let mut terminal_rows_dropped = 0usize;
    while start < n {
        // Last row of this episode: the first terminal/timeout at or after `start`.
        let mut end = start;
        while end < n - 1 && !arrays.terminals[end] && !arrays.timeouts.as_ref().is_some_and(|t| t[end]) {
            end += 1;
        }
        let ended_terminal = arrays.terminals[end];
        if canonical.next.is_none() && ended_terminal {
            terminal_rows_dropped += 1;
        }
        let ep = episode(arrays, &canonical, spec, layout, id, start, end);
        episodes.push(check_finite(&ep, layout, loc, &KEYS).map(|_| ep));
        id += 1;
        start = end + 1;
    }
    Ok((episodes, terminal_rows_dropped))
}

/// Episode `id`, from file rows `start..=end`: without next observations in the file its last
/// row only serves as the next state of the row before, and the episode is marked truncated.
fn episode(
    arrays: &D4rlArrays,
    canonical: &CanonicalObs,
    spec: &EnvSpec,
    layout: &TransitionsLayout,
    id: u64,
    start: usize,
    end: usize,
) -> Episode {
    let od = spec.obs_dim;
    let ad = spec.action_dim;
    let g = layout.goal_dim.unwrap_or(0);
    let ended_terminal = arrays.terminals[end];
    let rows: std::ops::Range<usize> = if canonical.next.is_some() { start..end + 1 } else { start..end };
    let len = rows.len();
    let mut ep = Episode { episode: id, ..Default::default() };
    ep.obs = canonical.obs[rows.start * od..rows.end * od].to_vec();
    ep.action = arrays.actions.values[rows.start * ad..rows.end * ad].to_vec();
    ep.next_obs = match &canonical.next {
        Some(nk) => nk[rows.start * od..rows.end * od].to_vec(),
        None => canonical.obs[(rows.start + 1) * od..(rows.end + 1) * od].to_vec(),
    };
    ep.reward = arrays.rewards.values[rows.clone()].to_vec();
    ep.terminated = vec![false; len];
    ep.truncated = vec![false; len];
    if len > 0 {
        if canonical.next.is_some() && ended_terminal {
            ep.terminated[len - 1] = true;
        } else {
            ep.truncated[len - 1] = true;
        }
    }
    if let Some(dg) = &arrays.desired {
        ep.desired_goal = dg[rows.start * g..rows.end * g].to_vec();
        ep.achieved_goal = ep.obs.chunks_exact(od).flat_map(|o| spec.achieved_goal(o)).collect();
        ep.next_achieved_goal = ep.next_obs.chunks_exact(od).flat_map(|o| spec.achieved_goal(o)).collect();
    }
    ep
}
