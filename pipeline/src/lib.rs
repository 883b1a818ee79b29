//! The stages of the CAIAC pipeline. Each stage is a function of its input tables and its
//! config, writing Parquet tables with a manifest (see [`table`]).
//!
//! - [`ingest`]: raw datasets (D4RL HDF5, Minari, NumPy `.npz`) into the transitions table.
//! - [`collect`]: our MuJoCo scene ([`sim`]) with scripted experts into the transitions table.
//! - [`oracle`]: exact influence ground truth from the simulator.
//! - [`episodes`]: in-memory episodes and their Arrow form.
//! - [`table`]: atomic, manifest-carrying table directories.
//! - [`native`]: checks that libtorch and libmujoco load.

pub mod augment;
pub mod bench;
pub mod calibrate;
pub mod cai;
pub mod collect;
pub mod episodes;
pub mod ingest;
pub mod metrics;
pub mod mlp_cpu;
pub mod model;
pub mod native;
pub mod oracle;
pub mod score;
pub mod sim;
pub mod sql;
pub mod report;
pub mod table;
pub mod validate;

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
