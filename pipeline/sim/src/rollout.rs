//! Seeded episode runner shared by data generation, evaluation and benchmarks.

use super::env::{FetchEnv, InitMode, SimState};
use super::expert::Policy;
use crate::rng::Rng;

/// Summary of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSummary {
    /// Environment steps taken.
    pub steps: usize,
    /// Success (all cubes within the threshold) at the final step.
    pub success: bool,
    /// Sum of per-step rewards.
    pub return_: f32,
    /// The episode's desired goal.
    pub desired_goal: Vec<f32>,
}

/// One recorded transition.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// Observation before the action.
    pub obs: Vec<f32>,
    /// Action applied.
    pub action: [f32; 4],
    /// Observation after the action.
    pub next_obs: Vec<f32>,
    /// Achieved goal after the action.
    pub achieved_goal: Vec<f32>,
    /// Reward after the action.
    pub reward: f32,
    /// Simulator state before and after the action.
    pub state: SimState,
    pub next_state: SimState,
}

/// Run one full episode whose randomness (initial state, policy noise) is derived from
/// `(dataset_seed, episode_index)` only. `on_step` sees every transition.
pub fn run_episode<P: Policy + ?Sized>(
    env: &mut FetchEnv<'_>,
    policy: &mut P,
    init: InitMode,
    dataset_seed: u64,
    episode_index: u64,
    mut on_step: impl FnMut(&Transition),
) -> EpisodeSummary {
    let mut rng = Rng::for_episode(dataset_seed, episode_index);
    let mut policy_rng = rng.fork();
    let (mut obs, goal) = env.reset(&mut rng, init);
    policy.reset();
    let mut return_ = 0.0;
    let max_steps = env.task().max_steps;
    let mut state = env.state();
    for _ in 0..max_steps {
        let action = policy.act(&obs, &goal, &mut policy_rng);
        let next_obs = env.step(action);
        let reward = env.reward();
        return_ += reward;
        let next_state = env.state();
        let t = Transition { obs, action, next_obs, achieved_goal: env.achieved_goal(), reward, state, next_state };
        on_step(&t);
        obs = t.next_obs;
        state = t.next_state;
    }
    EpisodeSummary { steps: max_steps, success: env.is_success(), return_, desired_goal: goal }
}
