//! The data layer (crate `caiac-data`): table directories with manifests, the rule for what a
//! command may replace, the tables' formats, typed column access, episodes in memory and their
//! index, SQL over a job directory and Ballista's servers. Stages read and write tables only
//! through this layer. It also holds what every layer above shares: whose fault an error is
//! ([`error`], with the one-line checks `ensure!`, `bail!` and `invalid!`) and the seeded
//! random numbers ([`rng`]).

pub mod cluster;
pub mod columns;
pub mod episode_index;
pub mod episodes;
pub mod error;
pub mod influence;
pub mod output;
pub mod partition;
pub mod rng;
pub mod sql;
pub mod table;
pub mod validation;
