//! The stages of the CAIAC pipeline. Each stage is a function of its input tables and its
//! config, writing Parquet tables with a manifest (see [`table`]).
//!
//! - [`ingest`]: raw datasets (D4RL HDF5, Minari, NumPy `.npz`) into the transitions table.
//! - [`collect`]: our MuJoCo scene ([`sim`]) with scripted experts into the transitions table.
//! - [`oracle`]: exact influence ground truth from the simulator.
//! - [`episodes`]: in-memory episodes and their Arrow form.
//! - [`table`]: atomic, manifest-carrying table directories.
//! - [`native`]: checks that libtorch and libmujoco load.

pub mod cai;
pub mod collect;
pub mod episodes;
pub mod ingest;
pub mod metrics;
pub mod model;
pub mod native;
pub mod oracle;
pub mod score;
pub mod sim;
pub mod table;
