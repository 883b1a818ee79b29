//! The engines layer (crate `caiac-engines`), numeric engines shared by the stages: the Gaussian world model and its training
//! ([`world_model`]), the scoring forward pass and its precisions ([`scoring`], [`mlp_cpu`]),
//! the CAI estimator ([`cai`]), the non-penetration test of swapped objects ([`collisions`]), the evaluation metrics ([`metrics`]) and goal-conditioned
//! TD3 / TD3+BC ([`td3`]), the kitchen's goal-conditioned skill model ([`skill`]), the entity transformer of the attention-mask baselines ([`transformer`]). Engines import only
//! the data layer and `sim`, never a stage.

// The layers below, under the names the pipeline's modules use.
use caiac_data as data;
use caiac_data::{ensure, error, rng};
use caiac_sim as sim;

pub mod cai;
pub mod collisions;
pub mod metrics;
pub mod mlp_cpu;
pub mod scoring;
pub mod skill;
pub mod td3;
pub mod transformer;
pub mod world_model;
