//! Exact replay of a recorded or counterfactual window (docs/METHOD.md section 5, "Exact
//! replay"): restore the simulator to the window's first state, apply the window's actions
//! without noise, and measure per entity how far the simulated state ends up from the
//! recorded one.
//!
//! The simulator is deterministic in `(qpos, qvel, action)` (see [`super::env`]),
//! so a window of real transitions replays with error exactly 0, and a counterfactual window
//! replays with error 0 exactly when the simulator, started from its first state and given its
//! actions, arrives at its states. A donor cube swapped into a place where it rests replays
//! with error 0; one swapped into another cube, into a finger or into mid-air does not.

use super::env::SimState;
use super::simulator::Simulator;

/// The obs indices compared for each entity: its predicted dims (in the `fetch_cubes` scene
/// positions in metres: grip position and finger joints, cube positions).
pub fn entity_dims(spec: &caiac_schemas::EnvSpec) -> Vec<Vec<usize>> {
    spec.entities.iter().map(|e| e.predicted_indices()).collect()
}

/// Replay error per entity (order of `dims`): for each step `s` the Euclidean distance over the
/// entity's dims between the simulated observation after `actions[s]` and `next_obs[s]`, the
/// largest over the window's steps.
///
/// # Panics
/// If `actions` and `next_obs` differ in length or a dim lies outside an observation.
pub fn replay_error<A: AsRef<[f32]>>(
    env: &mut dyn Simulator,
    start: &SimState,
    actions: &[A],
    next_obs: &[&[f32]],
    dims: &[Vec<usize>],
) -> Vec<f32> {
    assert_eq!(actions.len(), next_obs.len(), "one recorded next observation per action");
    env.restore(start);
    let mut worst = vec![0f32; dims.len()];
    for (a, recorded) in actions.iter().zip(next_obs) {
        let simulated = env.step(a.as_ref());
        for (w, d) in worst.iter_mut().zip(dims) {
            let sq: f64 = d.iter().map(|&i| (simulated[i] as f64 - recorded[i] as f64).powi(2)).sum();
            *w = w.max(sq.sqrt() as f32);
        }
    }
    worst
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::{FetchEnv, InitMode, TaskSpec, load_model};

    #[test]
    fn recorded_steps_replay_with_error_zero_and_a_moved_cube_does_not() {
        let model = load_model(2).unwrap();
        let mut env = FetchEnv::new(&model, TaskSpec::push()).unwrap();
        let mut replay = FetchEnv::new(&model, TaskSpec::push()).unwrap();
        env.reset(&mut Rng::seed_from_u64(5), InitMode::Uniform);
        let spec = caiac_schemas::EnvSpec::builtin("push2").unwrap();
        let dims = entity_dims(&spec);
        let start = env.state();
        let actions = [[0.4f32, -0.2, 0.1, 0.0], [-0.3, 0.5, 0.0, 0.0], [0.1, 0.1, -0.4, 0.0]];
        let next: Vec<Vec<f32>> = actions.iter().map(|&a| env.step(a)).collect();
        let refs: Vec<&[f32]> = next.iter().map(|o| o.as_slice()).collect();
        assert_eq!(replay_error(&mut replay, &start, &actions, &refs, &dims), vec![0.0; dims.len()]);

        // The same window with cube 1 recorded 3 cm away from where it rests: the replay
        // leaves it where it was, 3 cm from the recording.
        let mut moved = next.clone();
        let c1 = spec.entities.iter().position(|e| e.name == "cube1").unwrap();
        for o in &mut moved {
            o[dims[c1][0]] += 0.03;
        }
        let refs: Vec<&[f32]> = moved.iter().map(|o| o.as_slice()).collect();
        let err = replay_error(&mut replay, &start, &actions, &refs, &dims);
        assert!((err[c1] - 0.03).abs() < 1e-5, "{err:?}");
        assert!(err.iter().enumerate().all(|(e, &x)| e == c1 || x == 0.0), "{err:?}");
    }
}
