//! The simulation layer (crate `caiac-sim`), MuJoCo: the Fetch-like `fetch_cubes` scene (scene generation, the
//! goal-conditioned environment for `push` and `picklift`, scripted experts, a seeded episode
//! runner), the Franka-Kitchen model stepped as FrankaKitchen-v1 (`kitchen`) with its scripted
//! controllers (`kitchen_expert`), and the interface both give the stages (`simulator`).
//!
//! Typical use:
//! ```no_run
//! use caiac_sim::{load_model, FetchEnv, TaskSpec, InitMode, PushExpert, run_episode};
//! let model = load_model(2).unwrap();
//! let mut env = FetchEnv::new(&model, TaskSpec::push()).unwrap();
//! let mut expert = PushExpert::default();
//! let summary = run_episode(&mut env, &mut expert, InitMode::Uniform, 42, 0, |_t| {});
//! println!("success: {}", summary.success);
//! ```
//! The model is `Send + Sync`; create one [`FetchEnv`] per thread over a shared model.

// The seeded random numbers of the layer below.
use caiac_data::rng;

pub mod env;
pub mod expert;
pub mod kitchen;
pub mod kitchen_expert;
pub mod replay;
pub mod rollout;
pub mod scene;
pub mod simulator;
pub mod task;

#[cfg(test)]
mod tests;

pub use env::{
    FetchEnv, InitMode, SimError, SimState, TaskKind, TaskSpec, clip_action, load_model, obs_dim, quat_to_euler,
};
pub use expert::{ObsView, PickLiftExpert, Policy, PushExpert, RandomPolicy};
pub use replay::{entity_dims, replay_error};
pub use rollout::{EpisodeSummary, Transition, run_episode};
pub use scene::{SceneConfig, scene_xml};
pub use simulator::{SceneError, SimModel, Simulator};
pub use task::{SpecError, task_for_spec};
