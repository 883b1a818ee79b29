//! Seeded episode runner shared by data generation, evaluation and benchmarks.

use super::env::{FetchEnv, InitMode};
use super::expert::Policy;
use super::rng::Rng;

/// Summary of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSummary {
    /// Environment steps taken.
    pub steps: usize,
    /// Success (all cubes within the threshold) at the final step.
    pub success: bool,
    /// Sum of per-step rewards.
    pub return_: f32,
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
    for _ in 0..max_steps {
        let action = policy.act(&obs, &goal, &mut policy_rng);
        let next_obs = env.step(action);
        let reward = env.reward();
        return_ += reward;
        let t = Transition {
            obs,
            action,
            next_obs,
            achieved_goal: env.achieved_goal(),
            reward,
        };
        on_step(&t);
        obs = t.next_obs;
    }
    EpisodeSummary {
        steps: max_steps,
        success: env.is_success(),
        return_,
    }
}
