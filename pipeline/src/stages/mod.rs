//! The pipeline's stages. Each stage is a function of its input tables and its config and
//! writes its output tables atomically; a stage imports engines, data and `sim`, never another
//! stage.

pub mod augment;
pub mod calibrate;
pub mod collect;
pub mod evaluate_policy;
pub mod export;
pub mod ingest;
pub mod oracle;
pub mod report;
pub mod score;
pub mod train_policy;
pub mod validate;

/// The plan nodes of the stages' own that a cluster's scheduler and executors must decode
/// (the Arrow materialization's tasks); `caiac cluster scheduler|executor` and every client
/// session carry them.
pub fn cluster_extensions() -> crate::data::cluster::PlanExtensions {
    vec![std::sync::Arc::new(augment::materialize_tasks::Extension)]
}
