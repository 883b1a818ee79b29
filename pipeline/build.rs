//! Embeds run-time search paths for the native libraries (libtorch, libmujoco) into every
//! binary and test executable of the crate that uses this build script.
//!
//! Neither torch-sys nor mujoco-rs sets an rpath, so without this the executables fail with
//! "cannot open shared object file". The directories come from `LIBTORCH` and
//! `MUJOCO_DYNAMIC_LINK_DIR`, which `.cargo/config.toml` (written by `scripts/setup.sh`) sets
//! relative to the checkout. Emitting the rpath here rather than in `rustflags` keeps the
//! flags, and so the fingerprints of every dependency, identical wherever the checkout lives:
//! a clone in another folder relinks our crates instead of rebuilding the world.
use std::path::PathBuf;

fn main() {
    for var in ["LIBTORCH", "MUJOCO_DYNAMIC_LINK_DIR"] {
        println!("cargo:rerun-if-env-changed={var}");
    }
    let mut dirs: Vec<PathBuf> = Vec::new();
    if let Ok(libtorch) = std::env::var("LIBTORCH") {
        let lib = PathBuf::from(libtorch).join("lib");
        // CUDA mode (full torch wheel): nothing references libtorch_cuda's symbols directly, so
        // the linker's default --as-needed would drop it and tch would see no GPU.
        if lib.join("libtorch_cuda.so").exists() {
            println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
            println!("cargo:rustc-link-arg=-ltorch_cuda");
            println!("cargo:rustc-link-arg=-Wl,--as-needed");
        }
        dirs.push(lib);
    }
    if let Ok(mujoco) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        dirs.push(PathBuf::from(mujoco));
    }
    for dir in dirs {
        let dir = dir.canonicalize().unwrap_or(dir);
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
}
