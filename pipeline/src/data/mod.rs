//! The data layer: table directories with manifests, the tables' formats, episodes in memory,
//! and SQL over a job directory. Stages read and write tables only through this layer.

pub mod cluster;
pub mod columns;
pub mod episode_index;
pub mod episodes;
pub mod influence;
pub mod output;
pub mod partition;
pub mod sql;
pub mod table;
pub mod validation;
