//! The `caiac` command-line program. `main.rs` only calls [`run`]; keeping the commands in a
//! library lets the integration tests drive the real argument parsing and exit codes.
//!
//! Exit codes: 0 success, 2 bad input or configuration, 1 any other failure.

use caiac_pipeline::ingest::{self, Format, IngestConfig, IngestError};
use caiac_pipeline::table::TableOptions;
use caiac_schemas::EnvSpec;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

const ABOUT: &str = "Causal Action Influence Aware Counterfactual data augmentation (CAIAC), as a batch pipeline.";
const LONG_ABOUT: &str = "Causal Action Influence Aware Counterfactual data augmentation (CAIAC), as a batch pipeline.

Stages, each Parquet in and Parquet out:
  ingest        raw datasets (D4RL HDF5, Minari, NumPy .npz) -> transitions table   [available]
  collect       MuJoCo data collection -> transitions table with simulator state   [planned]
  train-model   Gaussian world model (tch)                                          [planned]
  oracle, score simulator ground truth and CAI per entity -> influence table     [planned]
  augment       SQL swap plan and counterfactual shards                             [planned]
  validate      feasibility of counterfactuals in MuJoCo, report                    [planned]

Env specs (schemas/envs/) are built in by name: push2, picklift4, kitchen; a path to a spec
TOML file works everywhere a name does.";

#[derive(Parser, Debug)]
#[command(name = "caiac", version, about = ABOUT, long_about = LONG_ABOUT)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Ingest a raw dataset into a canonical transitions table validated against an env spec.
    Ingest(IngestArgs),
    /// Validate an env spec and print its layout and content hash.
    Spec {
        /// Built-in name (push2, picklift4, kitchen) or path to a spec TOML file.
        spec: String,
    },
    /// Check that the native libraries (libtorch, libmujoco) load and compute.
    Doctor,
}

#[derive(clap::Args, Debug)]
pub struct IngestArgs {
    /// Env spec: built-in name or path to a spec TOML file.
    #[arg(long)]
    pub env: String,
    /// Input: a D4RL .hdf5 file, a Minari dataset directory, or a .npz archive.
    #[arg(long)]
    pub input: PathBuf,
    /// Input format; detected from the path when omitted.
    #[arg(long)]
    pub format: Option<Format>,
    /// Output table directory (replaced atomically when it exists).
    #[arg(long)]
    pub out: PathBuf,
    /// Drop and count episodes with non-finite values or ragged lengths instead of failing.
    #[arg(long)]
    pub drop_invalid_episodes: bool,
    /// Start a new Parquet file after this many rows (files end on episode boundaries).
    #[arg(long, default_value_t = TableOptions::default().rows_per_file)]
    pub rows_per_file: usize,
    /// End a row group after this many rows (on an episode boundary).
    #[arg(long, default_value_t = TableOptions::default().rows_per_group)]
    pub rows_per_group: usize,
}

/// A failure with its exit code.
#[derive(Debug)]
pub struct Failure {
    pub code: i32,
    pub message: String,
}

impl Failure {
    fn bad_input(message: impl Into<String>) -> Self {
        Failure { code: 2, message: message.into() }
    }
    fn failed(message: impl Into<String>) -> Self {
        Failure { code: 1, message: message.into() }
    }
}

/// Parses `args` (including the program name) and runs the command. Returns the exit code;
/// messages go to stdout (results) and stderr (errors).
pub fn run<I, T>(args: I) -> i32
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let cli = match Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return code;
        }
    };
    match execute(cli) {
        Ok(()) => 0,
        Err(f) => {
            eprintln!("error: {}", f.message);
            f.code
        }
    }
}

fn load_spec(name: &str) -> Result<EnvSpec, Failure> {
    EnvSpec::load(name).map_err(|e| Failure::bad_input(e.to_string()))
}

fn execute(cli: Cli) -> Result<(), Failure> {
    match cli.command {
        Command::Ingest(a) => {
            let spec = load_spec(&a.env)?;
            if a.rows_per_file == 0 || a.rows_per_group == 0 {
                return Err(Failure::bad_input("--rows-per-file and --rows-per-group must be at least 1"));
            }
            let config = IngestConfig {
                input: a.input,
                format: a.format,
                out: a.out,
                drop_invalid_episodes: a.drop_invalid_episodes,
                table: TableOptions { rows_per_file: a.rows_per_file, rows_per_group: a.rows_per_group },
            };
            let (_, summary) = ingest::run(&spec, &config).map_err(|e| match e {
                IngestError::Input(i) => Failure::bad_input(i.to_string()),
                IngestError::Table(t) => Failure::failed(t.to_string()),
            })?;
            println!(
                "ingested {} episodes, {} transitions ({} dropped) into {} ({} file{})",
                summary.episodes,
                summary.rows,
                summary.dropped_episodes,
                summary.out.display(),
                summary.files,
                if summary.files == 1 { "" } else { "s" }
            );
            Ok(())
        }
        Command::Spec { spec } => {
            let spec = load_spec(&spec)?;
            println!("{}: obs {} action {} (hash {})", spec.name, spec.obs_dim, spec.action_dim, spec.content_hash());
            for e in &spec.entities {
                println!(
                    "  {:<10} obs {:<9} predicted {:?}{}{}",
                    e.name,
                    e.obs.to_string(),
                    e.predicted_indices(),
                    e.qpos.map(|s| format!(" qpos {s}")).unwrap_or_default(),
                    if e.agent { " (agent)" } else { "" }
                );
            }
            Ok(())
        }
        Command::Doctor => {
            let r = caiac_pipeline::native::check().map_err(Failure::failed)?;
            println!("{}", serde_json::to_string_pretty(&r).expect("report serializes"));
            Ok(())
        }
    }
}
