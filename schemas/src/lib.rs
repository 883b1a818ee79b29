//! Canonical schemas of the CAIAC pipeline.
//!
//! - [`env`]: environment specs (`schemas/envs/*.toml`): dimensions, action bounds, entities
//!   with their observation and simulator-state slices, goal layout and reward. Every stage
//!   reads the state layout from a spec rather than hard-coding it.
//! - [`transitions`]: the versioned Arrow schema of the transitions table, the table every
//!   stage reads, built from a spec.
//! - [`metadata`]: the Parquet key-value metadata every table carries (schema version, env spec
//!   name and content hash, source).

pub mod env;
pub mod metadata;
pub mod transitions;

pub use env::{Entity, EnvSpec, GoalGroup, LerobotFeature, LerobotLayout, SourceLayout, SourcePart, SpecError};
pub use transitions::TransitionsLayout;
