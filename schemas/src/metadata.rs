//! Parquet key-value metadata carried by every table the pipeline writes.
//!
//! Keys are namespaced `caiac.*` so they never collide with Arrow's or a writer's own keys.
//! Readers check [`SCHEMA_VERSION`] and the env spec hash before trusting a table.

/// Which canonical table a file belongs to (`transitions`, `influence`, ...).
pub const TABLE: &str = "caiac.table";
/// Version of the table's schema; bumped on any incompatible change.
pub const SCHEMA_VERSION_KEY: &str = "caiac.schema_version";
/// Name of the env spec the rows follow.
pub const ENV_NAME: &str = "caiac.env.name";
/// [`crate::EnvSpec::content_hash`] of that spec.
pub const ENV_HASH: &str = "caiac.env.hash";
/// Where the rows came from: `ingest:d4rl:<file>`, `collect:push2:seed=..`, ...
pub const SOURCE: &str = "caiac.source";

/// [`DERIVED_FROM`]`.<table>`: the content hash of the input table a table was computed from
/// (e.g. `caiac.derived_from.transitions` on the oracle and influence tables); consumers
/// that join two tables compare these instead of trusting that the user paired them right.
pub const DERIVED_FROM: &str = "caiac.derived_from";

/// The metadata key recording the content hash of the input `table` (see [`DERIVED_FROM`]).
pub fn derived_from(table: &str) -> String {
    format!("{DERIVED_FROM}.{table}")
}

/// Current version of the transitions schema.
pub const SCHEMA_VERSION: &str = "1";
