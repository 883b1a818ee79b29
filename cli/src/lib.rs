//! The `caiac` command-line program. `main.rs` only calls [`run`]; keeping the commands in a
//! library lets the integration tests drive the real argument parsing and exit codes.
//!
//! Every command's flags are its stage's config (`caiac_pipeline::stages::*::*Config`, which
//! also reads the job file's table of that stage), so the CLI and job files share one set of
//! defaults. Exit codes: 0 success, 2 bad input or configuration (the user's to fix), 1 any
//! other failure; both come from the stage error's [`Blamed::blame`].

mod bench;
mod commands;
pub mod job;

use caiac_pipeline::engines::scoring::Precision;
use caiac_pipeline::engines::transformer::TransformerShape;
use caiac_pipeline::engines::world_model::{Arch, TrainConfig};
use caiac_pipeline::error::{Blame, Blamed};
use caiac_pipeline::stages::{
    augment::AugmentConfig, collect::CollectConfig, ingest::IngestConfig, oracle::OracleConfig,
};
use caiac_pipeline::stages::{evaluate_policy::EvaluatePolicyConfig, train_policy::TrainPolicyConfig};
use caiac_pipeline::stages::{score::ScoreConfig, validate::ValidateConfig};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

const ABOUT: &str = "Causal Action Influence Aware Counterfactual data augmentation (CAIAC), as a batch pipeline.";
const LONG_ABOUT: &str = "Causal Action Influence Aware Counterfactual data augmentation (CAIAC), as a batch pipeline.

Stages, each Parquet in and Parquet out:
  ingest        raw datasets (D4RL HDF5, Minari, NumPy .npz) -> transitions table
  collect       MuJoCo data collection -> transitions table with simulator state
  oracle        exact influence ground truth from the simulator -> oracle table
  train-model   Gaussian world model (tch) -> model directory
  calibrate     CAI threshold theta from the oracle
  score         CAI per entity -> influence table (theta recorded in its metadata)
  augment       SQL swap plan and counterfactual shards
  validate      feasibility of counterfactuals in MuJoCo
  train-policy  offline goal-conditioned RL (TD3+BC / TD3, HER) on the tables -> policy directory
  evaluate-policy  deterministic rollouts of policies in MuJoCo -> evaluation table
  report        summary.json, index.md and plots of a job directory
  export        a job directory's tables as a Minari dataset (real and counterfactual episodes)
  run           a job file (jobs/*.toml): every stage, resumable

Env specs (schemas/envs/) are built in by name: push2, picklift4, kitchen, kitchen-minari,
fetch-push, fetch-pick-and-place; a path to a spec TOML file works everywhere a name does. docs/METHOD.md says what each stage computes.";

#[derive(Parser, Debug)]
#[command(name = "caiac", version, about = ABOUT, long_about = LONG_ABOUT)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// The env spec every stage command takes.
#[derive(clap::Args, Debug, Clone)]
pub struct EnvArg {
    /// Env spec: built-in name (push2, picklift4, kitchen, kitchen-minari, fetch-push,
    /// fetch-pick-and-place) or path to a spec TOML file.
    #[arg(long)]
    pub env: String,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Ingest a raw dataset into a canonical transitions table validated against an env spec.
    Ingest {
        #[command(flatten)]
        env: EnvArg,
        #[command(flatten)]
        config: IngestConfig,
    },
    /// Collect episodes in the MuJoCo scene with scripted experts and a random policy.
    Collect {
        #[command(flatten)]
        env: EnvArg,
        #[command(flatten)]
        config: CollectConfig,
    },
    /// Exact influence ground truth: per sampled state, the spread of each entity's next
    /// state across many actions.
    Oracle {
        #[command(flatten)]
        env: EnvArg,
        #[command(flatten)]
        config: OracleConfig,
    },
    /// Train the Gaussian world model (or, with --arch transformer, the entity transformer of
    /// the CoDA baselines) on a transitions table.
    TrainModel {
        #[command(flatten)]
        env: EnvArg,
        /// Transitions table directory.
        #[arg(long)]
        data: PathBuf,
        /// Model directory to write (model.safetensors, card.json).
        #[arg(long)]
        out: PathBuf,
        /// cpu or cuda.
        #[arg(long, value_parser = caiac_pipeline::engines::world_model::parse_device, default_value = "cpu")]
        device: tch::Device,
        /// gaussian (CAI) or transformer (the attention mask of CoDA and CoDA-action; it takes
        /// --steps, --lr (default 1e-3), --batch-size (default 500), --seed, --val-fraction).
        #[arg(long, value_enum, default_value_t = Arch::Gaussian)]
        arch: Arch,
        #[command(flatten)]
        config: TrainConfig,
        #[command(flatten)]
        shape: TransformerShape,
    },
    /// Score causal action influence per transition and entity into the influence table.
    Score {
        #[command(flatten)]
        env: EnvArg,
        #[command(flatten)]
        config: ScoreConfig,
    },
    /// Pick the CAI threshold theta that best separates the oracle's influenced states
    /// (Youden's J on the model's smoothed CAI); pass it to `score --threshold`.
    Calibrate {
        #[command(flatten)]
        env: EnvArg,
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        oracle: PathBuf,
        /// Uniform actions per state, as `caiac score --actions`.
        #[arg(long, default_value_t = ScoreConfig::default().actions)]
        actions: usize,
        /// As `caiac score --seed`.
        #[arg(long, default_value_t = ScoreConfig::default().seed)]
        seed: u64,
        /// The precision the threshold is for: f32, bf16x3 or bf16 (as `caiac score`).
        #[arg(long, default_value_t = ScoreConfig::default().precision)]
        precision: Precision,
    },
    /// Swap plan in SQL and counterfactual windows (docs/METHOD.md section 4).
    Augment {
        #[command(flatten)]
        env: EnvArg,
        #[command(flatten)]
        config: AugmentConfig,
    },
    /// Feasibility of counterfactual windows in MuJoCo against real windows and random swaps.
    Validate {
        #[command(flatten)]
        env: EnvArg,
        /// Job directory holding `transitions` and `counterfactuals`; writes `validation`.
        #[arg(long)]
        dir: PathBuf,
        #[command(flatten)]
        config: ValidateConfig,
    },
    /// Train a goal-conditioned policy (TD3+BC / TD3, HER) on a job directory's transitions
    /// and, for `--variant caiac` or `random-swap`, counterfactuals.
    TrainPolicy {
        #[command(flatten)]
        env: EnvArg,
        #[command(flatten)]
        config: TrainPolicyConfig,
    },
    /// Roll out trained policies deterministically in MuJoCo; writes an evaluation table.
    EvaluatePolicy {
        #[command(flatten)]
        env: EnvArg,
        #[command(flatten)]
        config: EvaluatePolicyConfig,
    },
    /// Write `report/` (summary.json, index.md, SVG plots) for a job directory.
    Report {
        #[command(flatten)]
        env: EnvArg,
        #[arg(long)]
        dir: PathBuf,
    },
    /// Export a job directory's transitions and counterfactuals as a Minari dataset (HDF5 or
    /// Arrow storage; `minari.load_dataset` / `minari.MinariDataset` read it) or a LeRobot v3.0
    /// dataset (`LeRobotDataset` reads it), in the dataset's source layout.
    Export {
        /// Env spec: built-in name or path; left out, the built-in spec the job directory's
        /// tables record.
        #[arg(long)]
        env: Option<String>,
        #[command(flatten)]
        config: caiac_pipeline::stages::export::ExportConfig,
    },
    /// Run a job file: collect -> train-model -> oracle -> calibrate -> score -> augment ->
    /// validate -> report, skipping stages whose inputs and outputs are unchanged.
    Run {
        /// The job file, e.g. jobs/push2-demo.toml.
        job: PathBuf,
        /// Redo these stages even when current (repeatable).
        #[arg(long)]
        force: Vec<String>,
        /// Where the tch stages (train-model, calibrate, score, train-policy) run: cpu or cuda.
        #[arg(long, value_parser = caiac_pipeline::engines::world_model::parse_device, default_value = "cpu")]
        device: tch::Device,
    },
    /// ROC AUC of an influence table's CAI against an oracle table.
    EvaluateInfluence {
        #[command(flatten)]
        env: EnvArg,
        #[arg(long)]
        influence: PathBuf,
        #[arg(long)]
        oracle: PathBuf,
    },
    /// Run SQL over a job directory: every subdirectory holding a table (transitions,
    /// oracle, influence, ...) is registered under its name.
    Sql {
        /// Job directory.
        #[arg(long)]
        dir: PathBuf,
        /// Write the result to a .csv or .parquet file instead of printing it.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Run the query on the Ballista scheduler at df://HOST:PORT (its executors must read
        /// the job directory at the same path).
        #[arg(long, value_parser = caiac_pipeline::data::cluster::parse_cluster_url)]
        cluster: Option<String>,
        /// Partitions per stage on --cluster (at least the executors' task slots).
        #[arg(long, default_value_t = caiac_pipeline::data::cluster::DEFAULT_CLUSTER_PARTITIONS)]
        cluster_partitions: usize,
        /// Seconds to wait for the query on --cluster before failing (a job whose executor was
        /// lost can wait on the scheduler forever).
        #[arg(long, default_value_t = caiac_pipeline::data::cluster::DEFAULT_CLUSTER_TIMEOUT_SECONDS)]
        cluster_timeout: u64,
        /// The query, e.g. "SELECT entity, avg(cai) FROM influence GROUP BY entity".
        query: String,
    },
    /// Start a Ballista scheduler or executor that runs our SQL stages (`--cluster`).
    #[command(subcommand)]
    Cluster(ClusterCommand),
    /// Benchmarks that print throughput figures (build with --release for real numbers).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Validate an env spec and print its layout and content hash.
    Spec {
        /// Built-in name (push2, picklift4, kitchen, kitchen-minari, fetch-push,
        /// fetch-pick-and-place) or path to a spec TOML file.
        spec: String,
    },
    /// Check that the native libraries (libtorch, libmujoco) load and compute.
    Doctor,
}

/// The processes of a Ballista cluster, from this binary so that executors carry the
/// client's function registry.
#[derive(Subcommand, Debug)]
pub enum ClusterCommand {
    /// Run a scheduler (until stopped); clients pass `--cluster df://THIS_HOST:PORT`.
    Scheduler {
        /// Address to listen on (0.0.0.0 for other machines).
        #[arg(long, default_value = "127.0.0.1")]
        bind: String,
        #[arg(long, default_value_t = caiac_pipeline::data::cluster::DEFAULT_SCHEDULER_PORT)]
        port: u16,
        /// The host name executors on other machines reach this scheduler by; they report
        /// their tasks' status there (default: --bind, or localhost when that is 0.0.0.0).
        #[arg(long)]
        external_host: Option<String>,
        /// Attempts per task before its query fails (a lost executor's tasks are retried).
        #[arg(long, default_value_t = 4)]
        task_max_failures: usize,
        /// Seconds without a heartbeat before an executor counts as lost and its tasks are
        /// retried elsewhere.
        #[arg(long, default_value_t = 180)]
        executor_timeout: u64,
        /// Seconds after a query ends before the executors delete its shuffle files. They
        /// hold the result until the client has fetched it, and several GB per million rows
        /// until then: lower it when runs follow each other on small disks, keeping it above
        /// the client's fetch.
        #[arg(long, default_value_t = 300)]
        shuffle_cleanup_after: u64,
    },
    /// Run an executor (until stopped) that joins the scheduler at HOST:PORT.
    Executor {
        /// The scheduler, HOST:PORT.
        #[arg(long)]
        scheduler: String,
        /// Address to listen on (0.0.0.0 for other machines).
        #[arg(long, default_value = "127.0.0.1")]
        bind: String,
        /// The host name the scheduler and other executors reach this one by (default: --bind).
        #[arg(long)]
        external_host: Option<String>,
        /// Arrow Flight port (shuffle data); the task gRPC port is --grpc-port.
        #[arg(long, default_value_t = 50051)]
        port: u16,
        #[arg(long, default_value_t = 50052)]
        grpc_port: u16,
        /// Tasks at once (0: every core).
        #[arg(long, default_value_t = 0)]
        vcores: usize,
        /// Directory for shuffle files (default: a temporary directory).
        #[arg(long)]
        work_dir: Option<PathBuf>,
        /// Seconds between heartbeats (keep it below the scheduler's --executor-timeout).
        #[arg(long, default_value_t = 60)]
        heartbeat: u64,
    },
}

/// A failure with its exit code.
#[derive(Debug)]
pub struct Failure {
    pub code: i32,
    pub message: String,
}

impl Failure {
    /// The user's to fix (exit code 2).
    pub fn bad_input(message: impl Into<String>) -> Self {
        Failure { code: Blame::User.exit_code(), message: message.into() }
    }
    /// Ours (exit code 1).
    pub fn failed(message: impl Into<String>) -> Self {
        Failure { code: Blame::Internal.exit_code(), message: message.into() }
    }
}

/// Every stage error carries its blame; the exit code follows from it.
impl<E: Blamed> From<E> for Failure {
    fn from(e: E) -> Self {
        Failure { code: e.blame().exit_code(), message: e.to_string() }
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
    match commands::execute(cli.command) {
        Ok(()) => 0,
        Err(f) => {
            eprintln!("error: {}", f.message);
            f.code
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> Command {
        Cli::try_parse_from(["caiac"].iter().chain(args)).expect("valid arguments").command
    }

    /// The flags' defaults are the stage configs' defaults, which are also what a job file's
    /// empty stage table reads as: one source for both.
    #[test]
    fn cli_and_job_file_defaults_agree() {
        let job = |table: &str| -> job::JobFile {
            toml::from_str(&format!("name = \"x\"\nenv = \"push2\"\ndir = \"out/x\"\n[collect]\n{table}"))
                .expect("a valid job file")
        };
        let empty = job("");
        let Command::Collect { config, .. } = parse(&["collect", "--env", "push2", "--out", "o"]) else { panic!() };
        assert_eq!(Some(CollectConfig { out: PathBuf::new(), progress: false, ..config }), empty.collect);
        let Command::Ingest { config, .. } = parse(&["ingest", "--env", "push2", "--input", "i", "--out", "o"]) else {
            panic!()
        };
        let ingest: job::JobFile =
            toml::from_str("name = \"x\"\nenv = \"push2\"\ndir = \"out/x\"\n[ingest]\ninput = \"i\"\n").expect("valid");
        assert_eq!(Some(IngestConfig { out: PathBuf::new(), ..config }), ingest.ingest);
        let Command::TrainModel { config, .. } = parse(&["train-model", "--env", "push2", "--data", "d", "--out", "o"])
        else {
            panic!()
        };
        assert_eq!(config, empty.train);
        let Command::Oracle { config, .. } = parse(&["oracle", "--env", "push2", "--data", "d", "--out", "o"]) else {
            panic!()
        };
        assert_eq!(OracleConfig { data: PathBuf::new(), out: PathBuf::new(), ..config }, empty.oracle);
        let Command::Score { config, .. } =
            parse(&["score", "--env", "push2", "--model", "m", "--data", "d", "--out", "o"])
        else {
            panic!()
        };
        assert_eq!(
            ScoreConfig {
                model_dir: PathBuf::new(),
                data: PathBuf::new(),
                out: PathBuf::new(),
                progress: false,
                ..config
            },
            empty.score
        );
        let Command::Augment { config, .. } =
            parse(&["augment", "--env", "push2", "--data", "d", "--influence", "i", "--out", "o"])
        else {
            panic!()
        };
        assert_eq!(
            AugmentConfig {
                data: PathBuf::new(),
                influence: PathBuf::new(),
                out: PathBuf::new(),
                progress: false,
                ..config
            },
            empty.augment
        );
        let Command::Validate { config, .. } = parse(&["validate", "--env", "push2", "--dir", "j"]) else { panic!() };
        assert_eq!(config, empty.validate);
        // `[policy]` holds train-policy's own keys: its flags' defaults, one key set takes the
        // defaults for the others.
        let Command::TrainPolicy { config, .. } =
            parse(&["train-policy", "--env", "push2", "--dir", "j", "--out", "o"])
        else {
            panic!()
        };
        let policy = job("[policy]").policy.expect("a [policy] table");
        assert_eq!(
            TrainPolicyConfig { dir: PathBuf::new(), out: PathBuf::new(), progress: false, ..config },
            policy.train
        );
        let steps = job("[policy]\nsteps = 7").policy.expect("a [policy] table").train;
        assert_eq!(steps, TrainPolicyConfig { steps: 7, ..TrainPolicyConfig::default() });
        // A stage table that sets one key takes the defaults for the others.
        assert_eq!(job("[train]\nsteps = 7").train, TrainConfig { steps: 7, ..TrainConfig::default() });
    }
}
