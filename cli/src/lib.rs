//! The `caiac` command-line program. `main.rs` only calls [`run`]; keeping the commands in a
//! library lets the integration tests drive the real argument parsing and exit codes.
//!
//! Exit codes: 0 success, 2 bad input or configuration, 1 any other failure.

pub mod job;

use caiac_pipeline::stages::ingest::{self, Format, IngestConfig, IngestError};
use caiac_pipeline::data::table::TableOptions;
use caiac_schemas::EnvSpec;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

const ABOUT: &str = "Causal Action Influence Aware Counterfactual data augmentation (CAIAC), as a batch pipeline.";
const LONG_ABOUT: &str = "Causal Action Influence Aware Counterfactual data augmentation (CAIAC), as a batch pipeline.

Stages, each Parquet in and Parquet out:
  ingest        raw datasets (D4RL HDF5, Minari, NumPy .npz) -> transitions table   [available]
  collect       MuJoCo data collection -> transitions table with simulator state   [available]
  oracle        exact influence ground truth from the simulator -> oracle table   [available]
  train-model   Gaussian world model (tch) -> model directory                        [available]
  score         CAI per entity -> influence table                                   [available]
  calibrate     CAI threshold theta from the oracle                                 [available]
  augment       SQL swap plan and counterfactual shards                             [available]
  validate      feasibility of counterfactuals in MuJoCo                            [available]
  report        summary.json, index.md and plots of a job directory                 [available]
  run           a job file (jobs/*.toml): every stage, resumable                    [available]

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
    /// Collect episodes in the MuJoCo scene with scripted experts and a random policy.
    Collect(CollectArgs),
    /// Exact influence ground truth: per sampled state, the spread of each entity's next
    /// state across many actions.
    Oracle(OracleArgs),
    /// Train the Gaussian world model on a transitions table.
    TrainModel(TrainArgs),
    /// Score causal action influence per transition and entity into the influence table.
    Score(ScoreArgs),
    /// Pick the CAI threshold theta that best separates the oracle's influenced states
    /// (Youden's J on the model's CAI); pass it to `score --threshold`.
    Calibrate {
        #[arg(long)]
        env: String,
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        oracle: PathBuf,
        #[arg(long, default_value_t = 64)]
        actions: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The precision the threshold is for: f32, bf16x3 or bf16 (as `caiac score`).
        #[arg(long, default_value = "f32")]
        precision: String,
    },
    /// Swap plan in SQL and counterfactual windows (METHOD.md section 4).
    Augment(AugmentArgs),
    /// Feasibility of counterfactual windows in MuJoCo against real windows and random swaps.
    Validate {
        #[arg(long)]
        env: String,
        /// Job directory holding `transitions` and `counterfactuals`; writes `validation`.
        #[arg(long)]
        dir: PathBuf,
        /// Windows per method.
        #[arg(long, default_value_t = 200)]
        sample: usize,
        #[arg(long, default_value_t = 50)]
        rollouts: usize,
        #[arg(long, default_value_t = 0.05)]
        action_noise: f64,
        #[arg(long, default_value_t = 1e-6)]
        ridge: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Write `report/` (summary.json, index.md, SVG plots) for a job directory.
    Report {
        #[arg(long)]
        env: String,
        #[arg(long)]
        dir: PathBuf,
    },
    /// Run a job file: collect -> train-model -> oracle -> calibrate -> score -> augment ->
    /// validate -> report, skipping stages whose inputs and outputs are unchanged.
    Run {
        /// The job file, e.g. jobs/push2-demo.toml.
        job: PathBuf,
        /// Redo these stages even when current (repeatable).
        #[arg(long)]
        force: Vec<String>,
    },
    /// ROC AUC of an influence table's CAI against an oracle table.
    EvaluateInfluence {
        #[arg(long)]
        env: String,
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
        /// The query, e.g. "SELECT entity, avg(cai) FROM influence GROUP BY entity".
        query: String,
    },
    /// Benchmarks that print throughput figures (build with --release for real numbers).
    #[command(subcommand)]
    Bench(BenchCommand),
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

#[derive(clap::Args, Debug)]
pub struct CollectArgs {
    /// Env spec with a [simulator] table (push2, picklift4, or a path).
    #[arg(long)]
    pub env: String,
    #[arg(long)]
    pub episodes: u64,
    /// Fraction of episodes run by the scripted expert; the rest are uniform random.
    #[arg(long, default_value_t = 0.3)]
    pub expert_fraction: f64,
    /// Standard deviation of Gaussian noise on the expert's actions (0.1 keeps push
    /// success at about 95%; larger values decorrelate actions more but fail more).
    #[arg(long, default_value_t = 0.1)]
    pub expert_noise: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Initial cube placement: uniform, line (all cubes share one x), independent.
    /// Default: uniform for push, line for picklift.
    #[arg(long)]
    pub init: Option<String>,
    /// Output table directory (replaced atomically when it exists).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = TableOptions::default().rows_per_file)]
    pub rows_per_file: usize,
    #[arg(long, default_value_t = TableOptions::default().rows_per_group)]
    pub rows_per_group: usize,
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    #[arg(long)]
    pub env: String,
    /// Transitions table directory.
    #[arg(long)]
    pub data: PathBuf,
    /// Model directory to write (model.safetensors, card.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Gradient steps (the reference's 100k). CAI's ROC AUC against the exact oracle, with the
    /// default target standardization: 0.985 after 100k steps on 2M push2 transitions; 0.971
    /// after 15k and 0.980 after 30k on 100k transitions (the demo).
    #[arg(long, default_value_t = 100_000)]
    pub steps: usize,
    /// Learning rate (default: the spec's model.lr).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Batch size (default: the spec's model.batch_size).
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Hidden layer widths, comma separated (default: the spec's model.hidden).
    #[arg(long, value_delimiter = ',')]
    pub hidden: Option<Vec<usize>>,
    #[arg(long, default_value_t = 0.1)]
    pub val_fraction: f64,
    #[arg(long, default_value_t = 500)]
    pub eval_every: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Predict the absolute next value as the state plus a learned change (default), or
    /// directly (`--absolute-mean`, the reference code's parametrization).
    #[arg(long)]
    pub absolute_mean: bool,
    /// Keep the learning rate constant instead of the default cosine decay to 0.
    #[arg(long)]
    pub constant_lr: bool,
    /// Train the mean head on raw targets (metres) instead of the default target
    /// standardization (the head learns the change in units of its standard deviation over the
    /// training rows; see the README for the measured effect on CAI's AUC)
    #[arg(long)]
    pub raw_targets: bool,
    /// cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

#[derive(clap::Args, Debug)]
pub struct ScoreArgs {
    #[arg(long)]
    pub env: String,
    /// Model directory written by train-model.
    #[arg(long)]
    pub model: PathBuf,
    /// Transitions table directory.
    #[arg(long)]
    pub data: PathBuf,
    /// Influence table directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Uniform actions per state (K).
    #[arg(long, default_value_t = 64)]
    pub actions: usize,
    /// States per forward batch.
    #[arg(long, default_value_t = 256)]
    pub batch_states: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Score only partition i of n (0-based), e.g. 0/4; other processes can score the rest.
    #[arg(long)]
    pub partition: Option<String>,
    /// f32, bf16x3 or bf16 (the hidden layers' GEMMs; see the README for measured speed and
    /// AUC). bf16x3 matches f32's AUC; bf16 is fastest but shifts CAI, so calibrate its
    /// threshold on bf16 scores.
    #[arg(long, default_value = "f32")]
    pub precision: String,
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// CAI threshold theta for `controlled`; default: the env spec's (see `caiac calibrate`).
    #[arg(long)]
    pub threshold: Option<f64>,
}

#[derive(clap::Args, Debug)]
pub struct AugmentArgs {
    #[arg(long)]
    pub env: String,
    /// Transitions table directory.
    #[arg(long)]
    pub data: PathBuf,
    /// Influence table directory scored from it.
    #[arg(long)]
    pub influence: PathBuf,
    /// Output directory; `swap_plan/` and `counterfactuals/` are written in it.
    #[arg(long)]
    pub out: PathBuf,
    /// Window length kappa.
    #[arg(long, default_value_t = 1)]
    pub window: u32,
    /// Base windows start every R steps (default: the window length).
    #[arg(long)]
    pub stride: Option<u32>,
    /// Counterfactual copies per base window.
    #[arg(long, default_value_t = 1)]
    pub copies: u32,
    /// Probability of swapping each uncontrollable entity.
    #[arg(long, default_value_t = 1.0)]
    pub swap_prob: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Re-threshold `cai_smoothed` at this theta instead of using the table's `controlled`.
    #[arg(long)]
    pub threshold: Option<f64>,
    /// Memory for the SQL plan's sorts and windows before they spill to disk, in MiB.
    #[arg(long, default_value_t = 1024)]
    pub memory_mib: usize,
    #[arg(long, default_value_t = TableOptions::default().rows_per_file)]
    pub rows_per_file: usize,
    #[arg(long, default_value_t = TableOptions::default().rows_per_group)]
    pub rows_per_group: usize,
}

/// Writes a query result to `.csv` or `.parquet`, under a temporary name first.
fn write_result(path: &std::path::Path, batches: &[arrow::array::RecordBatch]) -> Result<(), Failure> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let tmp = path.with_extension(format!("{ext}.tmp"));
    let file = std::fs::File::create(&tmp).map_err(|e| Failure::failed(format!("{}: {e}", tmp.display())))?;
    let fail = |e: String| Failure::failed(format!("{}: {e}", path.display()));
    match ext {
        "csv" => {
            let mut w = arrow::csv::Writer::new(file);
            for b in batches {
                w.write(b).map_err(|e| fail(e.to_string()))?;
            }
        }
        "parquet" => {
            let schema = batches.first().map(|b| b.schema()).ok_or_else(|| fail("the query returned no batches".into()))?;
            let mut w = parquet::arrow::ArrowWriter::try_new(file, schema, None).map_err(|e| fail(e.to_string()))?;
            for b in batches {
                w.write(b).map_err(|e| fail(e.to_string()))?;
            }
            w.close().map_err(|e| fail(e.to_string()))?;
        }
        other => {
            let _ = std::fs::remove_file(&tmp);
            return Err(Failure::bad_input(format!("--out {}: extension `{other}`, expected .csv or .parquet", path.display())));
        }
    }
    std::fs::rename(&tmp, path).map_err(|e| fail(e.to_string()))
}

fn parse_device(s: &str) -> Result<tch::Device, Failure> {
    match s {
        "cpu" => Ok(tch::Device::Cpu),
        "cuda" if tch::Cuda::is_available() => Ok(tch::Device::Cuda(0)),
        "cuda" => Err(Failure::bad_input("--device cuda: libtorch sees no CUDA device (see README, CUDA mode)")),
        other => Err(Failure::bad_input(format!("--device is `{other}`, expected cpu or cuda"))),
    }
}

fn parse_partition(s: &str) -> Result<(usize, usize), Failure> {
    let bad = || Failure::bad_input(format!("--partition is `{s}`, expected i/n with 0 <= i < n, e.g. 0/4"));
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let (i, n): (usize, usize) = (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
    if n == 0 || i >= n {
        return Err(bad());
    }
    Ok((i, n))
}

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Collection throughput: env steps/s and transitions/s written, into a temporary table.
    Collect {
        #[arg(long, default_value = "push2")]
        env: String,
        #[arg(long, default_value_t = 200)]
        episodes: u64,
        #[arg(long, default_value_t = 0.3)]
        expert_fraction: f64,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Augmentation throughput (swap plan + materialization) and peak memory on a synthetic
    /// push2-layout table of `episodes` x 100 transitions.
    Augment {
        #[arg(long, default_value = "push2")]
        env: String,
        #[arg(long, default_value_t = 20000)]
        episodes: u64,
        #[arg(long, default_value_t = 1)]
        window: u32,
        #[arg(long, default_value_t = 1)]
        copies: u32,
        /// Keep the inputs and outputs here instead of a temporary directory.
        #[arg(long)]
        dir: Option<PathBuf>,
        /// Rows per file of the synthetic input and of the output (memory scales with it).
        #[arg(long, default_value_t = TableOptions::default().rows_per_file)]
        rows_per_file: usize,
        /// Memory the swap plan's SQL may use before spilling (as `caiac augment --memory-mib`).
        #[arg(long, default_value_t = 1024)]
        memory_mib: usize,
        /// Also copy the base transitions table (read every file, write it again): what reading
        /// and writing that many rows costs on this machine, the ceiling for materializing.
        #[arg(long)]
        copy_ceiling: bool,
    },
    /// CAI scoring throughput (f32, bf16, bf16x3), FLOPs per transition, the fraction of the
    /// measured matmul peak and the estimator's time alone.
    Score {
        #[arg(long, default_value = "push2")]
        env: String,
        #[arg(long, default_value_t = 8192)]
        states: usize,
        #[arg(long, default_value_t = 64)]
        actions: usize,
        #[arg(long, default_value_t = 256)]
        batch_states: usize,
    },
}

#[derive(clap::Args, Debug)]
pub struct OracleArgs {
    /// Env spec the data was collected with.
    #[arg(long)]
    pub env: String,
    /// Collected transitions table directory.
    #[arg(long)]
    pub data: PathBuf,
    /// Number of transitions to sample.
    #[arg(long, default_value_t = 2000)]
    pub sample: usize,
    /// Uniform actions applied per sampled state.
    #[arg(long, default_value_t = 32)]
    pub actions: usize,
    /// Spread (observation units) above which an entity counts as influenced.
    #[arg(long, default_value_t = 1e-4)]
    pub epsilon: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub out: PathBuf,
}

fn parse_init(s: &str) -> Result<caiac_pipeline::sim::InitMode, Failure> {
    use caiac_pipeline::sim::InitMode;
    match s {
        "uniform" => Ok(InitMode::Uniform),
        "line" => Ok(InitMode::Line),
        "independent" => Ok(InitMode::Independent),
        other => Err(Failure::bad_input(format!("--init is `{other}`, expected uniform, line or independent"))),
    }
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

/// The one-screen summary at the end of `caiac run`.
fn print_job_summary(job: &job::JobFile, runs: &[job::StageRun], seconds: f64) {
    println!("job `{}` finished in {:.1} s; directory {}", job.name, seconds, job.dir.display());
    for r in runs {
        println!("  {:<12} {}", r.stage, if r.skipped { "up to date".to_string() } else { format!("{:.1} s", r.seconds) });
    }
    let summary = std::fs::read_to_string(job.dir.join("report/summary.json")).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
    if let Some(s) = summary {
        println!("  influence ROC AUC {} (vs the paper's 7 cm ground truth {}) at theta {}", s["influence"]["auc_objects"], s["influence"]["auc_proximity"], s["influence"]["threshold"]);
        println!("  counterfactual rows {}, swaps {}", s["augment"]["counterfactual_rows"], s["augment"]["swaps"]);
        for m in s["validation"]["methods"].as_array().into_iter().flatten() {
            println!("  {:<12} median log-lik {:.1}, above real 5%: {:.2}", m["method"].as_str().unwrap_or("?"), m["median"].as_f64().unwrap_or(f64::NAN), m["above_real_q05"].as_f64().unwrap_or(f64::NAN));
        }
        for v in s["support"]["values"].as_array().into_iter().flatten() {
            println!("  support ({}) {:.3}", v["data"].as_str().unwrap_or("?"), v["support"].as_f64().unwrap_or(f64::NAN));
        }
        println!("  report: {}", job.dir.join("report/index.md").display());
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
        Command::Collect(a) => {
            use caiac_pipeline::stages::collect::{self, CollectConfig, CollectError};
            let spec = load_spec(&a.env)?;
            let config = CollectConfig {
                episodes: a.episodes,
                expert_fraction: a.expert_fraction,
                expert_noise: a.expert_noise,
                seed: a.seed,
                init: a.init.as_deref().map(parse_init).transpose()?,
                out: a.out,
                table: TableOptions { rows_per_file: a.rows_per_file.max(1), rows_per_group: a.rows_per_group.max(1) },
                progress: true,
            };
            let (_, s) = collect::run(&spec, &config).map_err(|e| match e {
                CollectError::Config(m) => Failure::bad_input(m),
                other => Failure::failed(other.to_string()),
            })?;
            println!(
                "collected {} episodes, {} transitions into {} in {:.1} s ({:.0} env steps/s); expert {}/{} successful, random {}/{}",
                s.episodes,
                s.transitions,
                config.out.display(),
                s.seconds,
                s.env_steps_per_second,
                s.expert_successes,
                s.expert_episodes,
                s.random_successes,
                s.episodes - s.expert_episodes
            );
            Ok(())
        }
        Command::Oracle(a) => {
            use caiac_pipeline::stages::oracle::{self, OracleConfig, OracleError};
            let spec = load_spec(&a.env)?;
            let config = OracleConfig { data: a.data, sample: a.sample, actions: a.actions, epsilon: a.epsilon, seed: a.seed, out: a.out };
            let m = oracle::run(&spec, &config).map_err(|e| match e {
                OracleError::Config(m) => Failure::bad_input(m),
                OracleError::Table(t) => Failure::bad_input(t.to_string()),
            })?;
            let fractions: Vec<String> = m
                .stats
                .iter()
                .filter_map(|(k, v)| k.strip_prefix("influenced_fraction.").map(|e| format!("{e} {:.2}", v.as_f64().unwrap_or(0.0))))
                .collect();
            println!("oracle: {} rows into {}; influenced fraction: {}", m.rows, config.out.display(), fractions.join(", "));
            Ok(())
        }
        Command::TrainModel(a) => {
            use caiac_pipeline::engines::world_model::{self as model, ModelError, TrainConfig};
            let spec = load_spec(&a.env)?;
            let mut cfg = TrainConfig::for_spec(&spec, a.steps);
            if let Some(lr) = a.lr {
                cfg.lr = lr;
            }
            if let Some(b) = a.batch_size {
                cfg.batch_size = b;
            }
            if let Some(h) = a.hidden {
                cfg.hidden = h;
            }
            cfg.val_fraction = a.val_fraction;
            cfg.eval_every = a.eval_every;
            cfg.seed = a.seed;
            cfg.residual = !a.absolute_mean;
            cfg.cosine_lr = !a.constant_lr;
            cfg.standardize_targets = !a.raw_targets;
            let device = parse_device(&a.device)?;
            let t = model::train(&spec, &a.data, &a.out, &cfg, device, true).map_err(|e| match e {
                ModelError::Config(m) => Failure::bad_input(m),
                ModelError::Table(t) => Failure::bad_input(t.to_string()),
                other => Failure::failed(other.to_string()),
            })?;
            let per: Vec<String> = t.card.val_nll_per_entity.iter().map(|(n, v)| format!("{n} {v:.3}")).collect();
            println!(
                "trained {} steps in {:.1} s on {} rows; best validation NLL {:.3} at step {} ({}); model in {}",
                cfg.steps,
                t.card.seconds,
                t.card.train_rows,
                t.card.val_nll,
                t.card.best_step,
                per.join(", "),
                a.out.display()
            );
            Ok(())
        }
        Command::Score(a) => {
            use caiac_pipeline::stages::score::{self, ScoreConfig, ScoreError};
            let spec = load_spec(&a.env)?;
            let cfg = ScoreConfig {
                model_dir: a.model,
                data: a.data,
                out: a.out,
                actions: a.actions,
                batch_states: a.batch_states,
                seed: a.seed,
                partition: a.partition.as_deref().map(parse_partition).transpose()?,
                precision: a.precision.parse().map_err(Failure::bad_input)?,
                device: parse_device(&a.device)?,
                progress: true,
                threshold: a.threshold,
            };
            let (m, s) = score::run(&spec, &cfg).map_err(|e| match e {
                ScoreError::Config(m) => Failure::bad_input(m),
                ScoreError::Table(t) => Failure::bad_input(t.to_string()),
                ScoreError::Model(m) => Failure::bad_input(m.to_string()),
            })?;
            println!(
                "scored {} shards ({} already current), {} transitions in {:.1} s ({:.0} transitions/s); {}",
                s.shards_scored,
                s.shards_skipped,
                s.transitions,
                s.seconds,
                s.transitions_per_second,
                match m {
                    Some(m) => format!("influence table complete: {} rows in {}", m.rows, cfg.out.display()),
                    None => "table incomplete until every partition is scored".to_string(),
                }
            );
            Ok(())
        }
        Command::Calibrate { env, model, data, oracle, actions, seed, precision } => {
            use caiac_pipeline::stages::calibrate::{CalibrateError, calibrate};
            let spec = load_spec(&env)?;
            let precision: caiac_pipeline::engines::scoring::Precision = precision.parse().map_err(Failure::bad_input)?;
            let c = calibrate(&spec, &model, &data, &oracle, actions, seed, precision, tch::Device::Cpu).map_err(|e| match e {
                CalibrateError::Model(m) => Failure::bad_input(m.to_string()),
                CalibrateError::Table(t) => Failure::bad_input(t.to_string()),
                CalibrateError::Config(m) => Failure::bad_input(m),
            })?;
            println!(
                "threshold {:.6} for {:?} scores (true positive rate {:.3}, false positive rate {:.3} over {} object pairs; AUC {}); spec default {}",
                c.threshold,
                c.precision,
                c.tpr,
                c.fpr,
                c.pairs,
                c.auc.map_or("n/a".into(), |a| format!("{a:.4}")),
                spec.influence.threshold
            );
            Ok(())
        }
        Command::Augment(a) => {
            use caiac_pipeline::stages::augment::{self, AugmentConfig, AugmentError};
            let spec = load_spec(&a.env)?;
            let cfg = AugmentConfig {
                data: a.data,
                influence: a.influence,
                out: a.out,
                window: a.window,
                stride: a.stride,
                copies: a.copies,
                swap_prob: a.swap_prob,
                seed: a.seed,
                threshold: a.threshold,
                memory_limit: a.memory_mib.max(16) << 20,
                plan_block_candidates: None,
                options: TableOptions { rows_per_file: a.rows_per_file.max(1), rows_per_group: a.rows_per_group.max(1) },
                progress: true,
            };
            let s = augment::run(&spec, &cfg).map_err(|e| match e {
                AugmentError::Config(m) => Failure::bad_input(m),
                AugmentError::Table(t) => Failure::bad_input(t.to_string()),
                other => Failure::failed(other.to_string()),
            })?;
            println!(
                "augment: {} base windows, {} swaps, {} counterfactual windows ({} rows) into {} (plan {:.1} s, materialize {:.1} s)",
                s.base_windows, s.swaps, s.counterfactual_windows, s.counterfactual_rows, cfg.out.display(), s.plan_seconds, s.materialize_seconds
            );
            for e in &s.entities {
                println!("  {:<10} pool {:>8}  candidates {:>8}  without donor {}", e.entity, e.pool_size, e.candidates, e.without_donor);
            }
            Ok(())
        }
        Command::Validate { env, dir, sample, rollouts, action_noise, ridge, seed } => {
            use caiac_pipeline::stages::validate::{self, ValidateConfig, ValidateError};
            let spec = load_spec(&env)?;
            let cfg = ValidateConfig { data: dir.join("transitions"), counterfactuals: dir.join("counterfactuals"), out: dir.join("validation"), sample, rollouts, action_noise, ridge, seed };
            let s = validate::run(&spec, &cfg).map_err(|e| match e {
                ValidateError::Config(m) => Failure::bad_input(m),
                ValidateError::Table(t) => Failure::bad_input(t.to_string()),
            })?;
            println!("validated windows of length {} in {:.1} s; log-likelihood of the final state:", s.window, s.seconds);
            for m in &s.methods {
                println!("  {:<12} median {:>10.1}  5% {:>10.1}  95% {:>10.1}  above real 5%: {:.2} ({} windows)", m.method, m.median, m.q05, m.q95, m.above_real_q05, m.windows);
            }
            Ok(())
        }
        Command::Report { env, dir } => {
            let spec = load_spec(&env)?;
            let cfg = caiac_pipeline::stages::report::ReportConfig { job_dir: dir.clone(), job_name: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(), support_sample: 1000, seed: 0 };
            caiac_pipeline::stages::report::run(&spec, &cfg).map_err(|e| Failure::failed(e.to_string()))?;
            println!("report written to {}", dir.join("report").display());
            Ok(())
        }
        Command::Run { job, force } => {
            let started = std::time::Instant::now();
            let (loaded, runs) = job::run(&job, &force).map_err(|(code, message)| Failure { code, message })?;
            print_job_summary(&loaded, &runs, started.elapsed().as_secs_f64());
            Ok(())
        }
        Command::EvaluateInfluence { env, influence, oracle } => {
            let spec = load_spec(&env)?;
            let e = caiac_pipeline::engines::metrics::evaluate_influence(&influence, &oracle, &spec.agent().name)
                .map_err(|e| Failure::bad_input(e.to_string()))?;
            let fmt = |a: Option<f64>| a.map(|x| format!("{x:.4}")).unwrap_or_else(|| "n/a (one class)".into());
            println!("ROC AUC of CAI vs the simulator oracle over {} object (state, entity) pairs: {}", e.pairs, fmt(e.auc_objects));
            println!("ROC AUC vs the paper's ground truth (gripper within {} m of the object): {}", caiac_pipeline::engines::metrics::PROXIMITY, fmt(e.auc_proximity));
            for (name, auc, n) in &e.per_entity {
                println!("  {name:<10} {} ({n} pairs)", fmt(*auc));
            }
            Ok(())
        }
        Command::Sql { dir, out, query } => {
            let batches = caiac_pipeline::data::sql::query(&dir, &query).map_err(|e| Failure::bad_input(e.to_string()))?;
            match out {
                None => {
                    let table = arrow::util::pretty::pretty_format_batches(&batches).map_err(|e| Failure::failed(e.to_string()))?;
                    println!("{table}");
                }
                Some(path) => write_result(&path, &batches)?,
            }
            Ok(())
        }
        Command::Bench(BenchCommand::Collect { env, episodes, expert_fraction, threads }) => {
            use caiac_pipeline::stages::collect::{self, CollectConfig};
            let spec = load_spec(&env)?;
            let tmp = tempfile::Builder::new().prefix("caiac-bench-collect-").tempdir().map_err(|e| Failure::failed(format!("a temporary directory: {e}")))?;
            let dir = tmp.path().to_path_buf();
            let config = CollectConfig {
                episodes,
                expert_fraction,
                expert_noise: 0.1,
                seed: 0,
                init: None,
                out: dir.join("transitions"),
                table: TableOptions::default(),
                progress: false,
            };
            let mut pool = rayon::ThreadPoolBuilder::new();
            if let Some(t) = threads {
                pool = pool.num_threads(t);
            }
            let pool = pool.build().map_err(|e| Failure::failed(e.to_string()))?;
            let threads = pool.current_num_threads();
            let started = std::time::Instant::now();
            let result = pool.install(|| collect::run(&spec, &config));
            let wall = started.elapsed().as_secs_f64();
            let (m, s) = result.map_err(|e| Failure::failed(e.to_string()))?;
            let per_2m = 2_000_000.0 / (s.transitions as f64 / wall) / 60.0;
            println!(
                "bench collect {env}: {} episodes, {} transitions, {threads} threads, {wall:.2} s wall: {:.0} env steps/s ({:.0} transitions/s written); 2M transitions would take {per_2m:.1} min ({} files)",
                s.episodes,
                s.transitions,
                s.env_steps_per_second,
                s.transitions as f64 / wall,
                m.files.len()
            );
            Ok(())
        }
        Command::Bench(BenchCommand::Augment { env, episodes, window, copies, dir, rows_per_file, memory_mib, copy_ceiling }) => {
            use caiac_pipeline::{bench, stages::augment};
            let spec = load_spec(&env)?;
            // Without --dir, a temporary directory that is removed whatever happens (a failed run
            // can leave gigabytes).
            let tmp = match dir {
                Some(_) => None,
                None => Some(tempfile::Builder::new().prefix("caiac-bench-augment-").tempdir().map_err(|e| Failure::failed(format!("a temporary directory: {e}")))?),
            };
            let dir = dir.unwrap_or_else(|| tmp.as_ref().expect("temporary directory").path().to_path_buf());
            let started = std::time::Instant::now();
            if !dir.join("influence/manifest.json").exists() {
                bench::synthetic_augment_inputs(&spec, &dir, episodes, 100, 0, TableOptions { rows_per_file, ..TableOptions::default() }).map_err(|e| Failure::failed(e.to_string()))?;
            }
            let generated = started.elapsed().as_secs_f64();
            let rss_before = bench::peak_rss_mib();
            let cfg = augment::AugmentConfig {
                data: dir.join("transitions"),
                influence: dir.join("influence"),
                out: dir.join("out"),
                window,
                stride: None,
                copies,
                swap_prob: 1.0,
                seed: 0,
                threshold: None,
                memory_limit: memory_mib.max(16) << 20,
                plan_block_candidates: None,
                options: TableOptions { rows_per_file, ..TableOptions::default() },
                progress: false,
            };
            let started = std::time::Instant::now();
            let s = augment::run(&spec, &cfg).map_err(|e| Failure::failed(e.to_string()))?;
            let wall = started.elapsed().as_secs_f64();
            println!(
                "bench augment {env}: {} base transitions in files of {rows_per_file} rows (generated in {generated:.1} s), window {window}, copies {copies}: {} swaps, {} counterfactual rows in {wall:.1} s (plan {:.1} s of which counts {:.1} s, materialize {:.1} s) = {:.0} rows/s; peak RSS {:.0} MiB (before augment {:.0} MiB)",
                episodes * 100,
                s.swaps,
                s.counterfactual_rows,
                s.plan_seconds,
                s.counts_seconds,
                s.materialize_seconds,
                s.counterfactual_rows as f64 / wall,
                bench::peak_rss_mib(),
                rss_before
            );
            let m = &s.materialize;
            println!(
                "  materialize (CPU seconds per phase; the writer thread and the parallel donor gather overlap): index {:.1} s, read {:.1} s, take {:.1} s, spill {:.1} s, splice {:.1} s, write {:.1} s",
                m.index_seconds, m.read_seconds, m.take_seconds, m.spill_seconds, m.splice_seconds, m.write_seconds
            );
            if copy_ceiling {
                let c = bench::table_copy(&dir.join("transitions"), &dir.join("copy"), TableOptions { rows_per_file, ..TableOptions::default() }).map_err(|e| Failure::failed(e.to_string()))?;
                println!(
                    "  copy ceiling: the {} base transitions read and written again in {:.1} s = {:.0} rows/s (CPU seconds: read {:.1}, write {:.1})",
                    c.rows,
                    c.seconds,
                    c.rows as f64 / c.seconds,
                    c.read_seconds,
                    c.write_seconds
                );
                // The copy is only a measurement: never left in a kept --dir.
                let _ = std::fs::remove_dir_all(dir.join("copy"));
            }
            Ok(())
        }
        Command::Bench(BenchCommand::Score { env, states, actions, batch_states }) => {
            use caiac_pipeline::bench;
            let spec = load_spec(&env)?;
            let peak32 = bench::matmul_peak(tch::Kind::Float, 2048, 10);
            let peak16 = bench::matmul_peak(tch::Kind::BFloat16, 2048, 10);
            println!("matmul peak (2048^3, libtorch, {} threads): f32 {peak32:.0} GFLOP/s, bf16 {peak16:.0} GFLOP/s", tch::get_num_threads());
            for (precision, peak) in [(caiac_pipeline::engines::scoring::Precision::F32, peak32), (caiac_pipeline::engines::scoring::Precision::Bf16, peak16), (caiac_pipeline::engines::scoring::Precision::Bf16x3, peak16)] {
                let b = bench::score_throughput(&spec, precision, states, actions, batch_states);
                println!(
                    "bench score {env} {:?}: {:.0} transitions/s ({} states, K={}, batch {}); CPU seconds: model {:.2} s, KL {:.2} s (the estimator alone on one idle thread: {:.1} us per state); {:.2} MFLOP/transition, model at {:.0} GFLOP/s = {:.0}% of the {:?} matmul peak{}; 2M transitions would take {:.1} min (one batch at a time on shared threads instead of one worker per thread: {:.0} transitions/s)",
                    b.precision,
                    b.transitions_per_second,
                    b.states,
                    b.actions,
                    b.batch_states,
                    b.model_seconds,
                    b.kl_seconds,
                    b.estimator_us_per_state,
                    b.mlp_flops_per_transition / 1e6,
                    b.mlp_gflops,
                    100.0 * b.mlp_gflops / peak,
                    b.precision,
                    if b.precision == caiac_pipeline::engines::scoring::Precision::Bf16x3 { " (counting the model's FLOPs once; bf16x3's hidden-layer GEMMs do three times as many)" } else { "" },
                    2e6 / b.transitions_per_second / 60.0,
                    b.shared_threads_transitions_per_second
                );
            }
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
