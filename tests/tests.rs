//! The integration tests, one module per area, in one test binary. Helpers and fixtures shared
//! by the modules are in the `caiac_integration_tests` library (`common.rs`).
// A test reads as one scenario from setup to assertions; the length limit is for the program.
#![allow(clippy::too_many_lines)]

mod cluster;
mod collect;
mod collisions;
mod demo;
mod ingest;
mod interop;
mod jobs;
mod kitchen;
mod lerobot;
mod minari;
mod minari_arrow;
mod policy;
mod score;
mod sql;
mod wrong_tables;
