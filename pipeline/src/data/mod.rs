//! The data layer: table directories with manifests, the tables' formats, episodes in memory,
//! and SQL over a job directory. Stages read and write tables only through this layer.

pub mod cluster;
pub mod columns;
pub mod episodes;
pub mod influence;
pub mod partition;
pub mod sql;
pub mod table;
pub mod validation;
