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
