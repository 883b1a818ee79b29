//! The CAIAC pipeline in layers, each a crate that imports only the layers listed after it
//! (so a change to a stage recompiles only this crate and what uses it); this crate holds the
//! stages and re-exports the layers below under their module names.
//!
//! - [`stages`]: ingest, collect, oracle, calibrate, score, augment, validate, train-policy,
//!   evaluate-policy, report, export. Each is a function of its input tables and its config,
//!   writing Parquet tables with a manifest (or a model, policy, report or Minari directory).
//! - [`engines`] (crate `caiac-engines`): the Gaussian world model, the scoring forward pass,
//!   the CAI estimator, TD3 and the metrics, shared by the stages.
//! - [`data`] (crate `caiac-data`): table directories and manifests, the output rule every
//!   writer follows, the tables' formats, typed column access, episodes and their index, SQL
//!   over a job directory, Ballista's servers.
//! - [`sim`] (crate `caiac-sim`): the `fetch_cubes` MuJoCo scene with its tasks and scripted
//!   experts, and the Franka-Kitchen model with its scripted controllers.
//! - [`error`]: whose fault an error is (the exit code); [`rng`]: the seeded random numbers
//!   every layer draws from (both in `caiac-data`).
//!
//! [`bench`] measures throughput; [`native`] checks that libtorch and libmujoco load;
//! [`kitchen`] holds what the kitchen stages share about a kitchen spec.
//! `docs/METHOD.md` says what the code computes, formula by formula.

pub mod bench;
pub mod kitchen;
pub mod native;
pub mod stages;

pub use caiac_data as data;
pub use caiac_data::{bail, blame, ensure, error, invalid, rng};
pub use caiac_engines as engines;
pub use caiac_sim as sim;

/// Keeps large activation buffers on the heap instead of mapping and unmapping them for every
/// forward pass: glibc mmaps allocations above its threshold (128 KiB by default, adapting
/// upwards only after frees) and the page faults of fresh mappings dominated batched MLP
/// inference here. Raises the mmap threshold to glibc's maximum (32 MiB), keeps freed memory
/// (no trimming) and grows the heap in 512 MiB steps. Called once at program start.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only adjusts allocator parameters; called before any threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 * 1024 * 1024);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 512 * 1024 * 1024);
    }
}
