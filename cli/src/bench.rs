//! `caiac bench ...`: throughput figures (build with --release for real numbers). The figures
//! measured so far, with the command and machine, are in docs/BENCHMARKS.md.

use crate::Failure;
use crate::commands::spec_by_name;
use caiac_pipeline::bench;
use caiac_pipeline::data::table::TableOptions;
use caiac_pipeline::engines::scoring::Precision;
use caiac_pipeline::stages::{augment, collect};
use clap::Subcommand;
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Collection throughput: env steps/s and transitions/s written, into a temporary table.
    Collect {
        #[arg(long, default_value = "push2")]
        env: String,
        #[arg(long, default_value_t = 200)]
        episodes: u64,
        #[arg(long, default_value_t = collect::CollectConfig::default().expert_fraction)]
        expert_fraction: f64,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Success rates of the scripted policies (expert without and with the collection noise,
    /// uniform random) over seeded episodes, per initial placement.
    Experts {
        #[arg(long, value_delimiter = ',', default_value = "push2,picklift4")]
        env: Vec<String>,
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        #[arg(long, default_value_t = collect::CollectConfig::default().expert_noise)]
        expert_noise: f64,
        #[arg(long, default_value_t = collect::CollectConfig::default().seed)]
        seed: u64,
    },
    /// Augmentation throughput (swap plan + materialization) and peak memory on a synthetic
    /// push2-layout table of `episodes` x 100 transitions.
    Augment {
        #[arg(long, default_value = "push2")]
        env: String,
        #[arg(long, default_value_t = 20000)]
        episodes: u64,
        #[arg(long, default_value_t = augment::AugmentConfig::default().window)]
        window: u32,
        #[arg(long, default_value_t = augment::AugmentConfig::default().copies)]
        copies: u32,
        /// Keep the inputs and outputs here instead of a temporary directory.
        #[arg(long)]
        dir: Option<PathBuf>,
        /// Rows per file of the synthetic input and of the output (memory scales with it).
        #[arg(long, default_value_t = TableOptions::default().rows_per_file)]
        rows_per_file: usize,
        /// Memory the swap plan's SQL may use before spilling (as `caiac augment --memory-mib`).
        #[arg(long, default_value_t = augment::AugmentConfig::default().memory_mib)]
        memory_mib: usize,
        /// Also copy the base transitions table (read every file, write it again): what reading
        /// and writing that many rows costs on this machine, the ceiling for materializing.
        #[arg(long)]
        copy_ceiling: bool,
        /// The materialization path (as `caiac augment --materialize`).
        #[arg(long, value_enum, default_value_t = augment::AugmentConfig::default().materialize)]
        materialize: augment::Materializer,
        /// Run the SQL on the Ballista scheduler at df://HOST:PORT (as `caiac augment --cluster`).
        #[arg(long, value_parser = caiac_pipeline::data::cluster::parse_cluster_url)]
        cluster: Option<String>,
        /// Partitions per stage on --cluster.
        #[arg(long, default_value_t = augment::AugmentConfig::default().cluster_partitions)]
        cluster_partitions: usize,
        /// Skip the exact replay of the Arrow path (the SQL path never replays).
        #[arg(long)]
        no_replay: bool,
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
    /// Policy training throughput: TD3(+BC) gradient steps/s on random batches of the env's
    /// shapes, and the time per part of a step; on a kitchen spec, the skill model's.
    Policy {
        #[arg(long, default_value = "picklift4")]
        env: String,
        #[arg(long, default_value_t = 512)]
        batch_size: usize,
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        /// A job directory with tables of the env (transitions, influence, counterfactuals):
        /// also time drawing batches from them per variant (caiac: fresh counterfactuals).
        #[arg(long)]
        dir: Option<PathBuf>,
    },
    /// The entity transformer of the CoDA baselines (docs/METHOD.md section 12): gradient
    /// steps/s at the reference's shape on random rows of the env's layout, and attention
    /// masks scored per second.
    Transformer {
        #[arg(long, default_value = "picklift4")]
        env: String,
        #[arg(long, default_value_t = 500)]
        batch_size: usize,
        #[arg(long, default_value_t = 200)]
        steps: usize,
    },
}

fn temp_dir(prefix: &str) -> Result<tempfile::TempDir, Failure> {
    tempfile::Builder::new()
        .prefix(prefix)
        .tempdir()
        .map_err(|e| Failure::failed(format!("a temporary directory: {e}")))
}

pub(crate) fn execute(command: BenchCommand) -> Result<(), Failure> {
    match command {
        BenchCommand::Collect { env, episodes, expert_fraction, threads } => {
            collect(&env, episodes, expert_fraction, threads)
        }
        BenchCommand::Experts { env, episodes, expert_noise, seed } => experts(&env, episodes, expert_noise, seed),
        BenchCommand::Augment {
            env,
            episodes,
            window,
            copies,
            dir,
            rows_per_file,
            memory_mib,
            copy_ceiling,
            materialize,
            cluster,
            cluster_partitions,
            no_replay,
        } => augment(AugmentBench {
            env,
            episodes,
            window,
            copies,
            dir,
            rows_per_file,
            memory_mib,
            copy_ceiling,
            materialize,
            cluster,
            cluster_partitions,
            no_replay,
        }),
        BenchCommand::Policy { env, batch_size, steps, dir } => policy(&env, batch_size, steps, dir),
        BenchCommand::Transformer { env, batch_size, steps } => transformer(&env, batch_size, steps),
        BenchCommand::Score { env, states, actions, batch_states } => score(&env, states, actions, batch_states),
    }
}

/// Collects `episodes` into a temporary table on a pool of `threads` (default: all cores) and
/// prints the env steps/s and transitions/s written.
fn collect(env: &str, episodes: u64, expert_fraction: f64, threads: Option<usize>) -> Result<(), Failure> {
    let spec = spec_by_name(env)?;
    let tmp = temp_dir("caiac-bench-collect-")?;
    let config =
        collect::CollectConfig { episodes, expert_fraction, out: tmp.path().join("transitions"), ..Default::default() };
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(t) = threads {
        pool = pool.num_threads(t);
    }
    let pool = pool.build().map_err(|e| Failure::failed(e.to_string()))?;
    let threads = pool.current_num_threads();
    let started = std::time::Instant::now();
    let result = pool.install(|| collect::run(&spec, &config));
    let wall = started.elapsed().as_secs_f64();
    let (m, s) = result?;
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

/// Prints each scripted policy's success rate per env and per initial placement of its task.
fn experts(envs: &[String], episodes: u64, expert_noise: f64, seed: u64) -> Result<(), Failure> {
    use caiac_pipeline::sim::InitMode;
    for name in envs {
        let spec = spec_by_name(name)?;
        let task = caiac_pipeline::sim::task_for_spec(&spec).map_err(|e| Failure::bad_input(e.to_string()))?;
        let inits: &[InitMode] = match task.kind {
            caiac_pipeline::sim::TaskKind::Push => &[InitMode::Uniform],
            caiac_pipeline::sim::TaskKind::PickLift => &[InitMode::Line, InitMode::Independent],
        };
        for &init in inits {
            for policy in [
                bench::ScriptedPolicy::Expert(0.0),
                bench::ScriptedPolicy::Expert(expert_noise),
                bench::ScriptedPolicy::Random,
            ] {
                let started = std::time::Instant::now();
                let ok = bench::scripted_success(&spec, init, policy, episodes, seed).map_err(Failure::failed)?;
                let label = match policy {
                    bench::ScriptedPolicy::Expert(s) => format!("expert (noise {s})"),
                    bench::ScriptedPolicy::Random => "random".to_string(),
                };
                println!(
                    "bench experts {name} {init:?}: {label}: {ok}/{episodes} successes ({:.0}%) in {:.1} s",
                    100.0 * ok as f64 / episodes as f64,
                    started.elapsed().as_secs_f64()
                );
            }
        }
    }
    Ok(())
}

/// The flags of `caiac bench augment` (see [`BenchCommand::Augment`]).
struct AugmentBench {
    env: String,
    episodes: u64,
    window: u32,
    copies: u32,
    dir: Option<PathBuf>,
    rows_per_file: usize,
    memory_mib: usize,
    copy_ceiling: bool,
    materialize: augment::Materializer,
    cluster: Option<String>,
    cluster_partitions: usize,
    no_replay: bool,
}

/// Augments a synthetic table (generated unless the directory already holds one) and prints the
/// rows/s, the time per phase and the peak memory; with `copy_ceiling`, also the cost of copying
/// the base table.
fn augment(b: AugmentBench) -> Result<(), Failure> {
    let AugmentBench {
        env,
        episodes,
        window,
        copies,
        dir,
        rows_per_file,
        memory_mib,
        copy_ceiling,
        materialize,
        cluster,
        cluster_partitions,
        no_replay,
    } = b;
    let spec = spec_by_name(&env)?;
    // Without --dir, a temporary directory that is removed whatever happens (a failed run
    // can leave gigabytes).
    let tmp = if dir.is_none() { Some(temp_dir("caiac-bench-augment-")?) } else { None };
    let dir = match (&dir, &tmp) {
        (Some(d), _) => d.clone(),
        (None, Some(t)) => t.path().to_path_buf(),
        (None, None) => unreachable!("a temporary directory exists without --dir"),
    };
    let started = std::time::Instant::now();
    let options = TableOptions { rows_per_file, ..TableOptions::default() };
    if !caiac_pipeline::data::table::Manifest::exists(&dir.join("influence")) {
        bench::synthetic_augment_inputs(&spec, &dir, episodes, 100, 0, options)?;
    }
    let generated = started.elapsed().as_secs_f64();
    let rss_before = bench::peak_rss_mib();
    let cfg = augment::AugmentConfig {
        data: dir.join("transitions"),
        influence: dir.join("influence"),
        out: dir.join("out"),
        window,
        copies,
        memory_mib,
        rows_per_file,
        materialize,
        cluster: cluster.clone(),
        cluster_partitions,
        // The SQL path does not replay.
        replay: materialize == augment::Materializer::Arrow && !no_replay,
        ..Default::default()
    };
    let started = std::time::Instant::now();
    let s = augment::run(&spec, &cfg)?;
    let wall = started.elapsed().as_secs_f64();
    println!(
        "bench augment {env} ({materialize:?} materialization, {}): {} base transitions in files of {rows_per_file} rows (generated in {generated:.1} s), window {window}, copies {copies}: {} swaps, {} counterfactual rows in {wall:.1} s (plan {:.1} s of which counts {:.1} s, materialize {:.1} s) = {:.0} rows/s; peak RSS {:.0} MiB (before augment {:.0} MiB)",
        cluster.as_deref().unwrap_or("in-process"),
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
        copy_ceiling_bench(&dir, options)?;
    }
    Ok(())
}

/// Copies the base transitions table in `dir` (read every file, write it again) and prints the
/// rows/s: the ceiling for materializing.
fn copy_ceiling_bench(dir: &std::path::Path, options: TableOptions) -> Result<(), Failure> {
    let c = bench::table_copy(&dir.join("transitions"), &dir.join("copy"), options)?;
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
    Ok(())
}

/// Fits the reference-shaped transformer for `steps` steps on random rows of the env's layout
/// and prints the gradient steps/s, then times the mask of 10,000 rows.
fn transformer(env: &str, batch_size: usize, steps: usize) -> Result<(), Failure> {
    use caiac_pipeline::engines::transformer::{FitSettings, TokenLayout, TransformerShape, fit};
    let spec = spec_by_name(env)?;
    let layout = TokenLayout::for_spec(&spec);
    let (in_dim, out_dim) = (spec.obs_dim + spec.action_dim, layout.outputs.last().map_or(0, |o| o.2.end));
    let rows = 10_000;
    let mut rng = caiac_pipeline::rng::Rng::seed_from_u64(0);
    let x: Vec<f32> = (0..rows * in_dim).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
    let y: Vec<f32> = (0..rows * out_dim).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
    let settings = FitSettings { steps, batch_size, lr: 1e-3, grad_clip: Some(5.0), seed: 0 };
    let shape = TransformerShape::default();
    let started = std::time::Instant::now();
    let (model, _) =
        fit(layout, shape, &x, &y, &settings, tch::Device::Cpu, false).map_err(|e| Failure::failed(e.to_string()))?;
    let fit_seconds = started.elapsed().as_secs_f64();
    let xt = tch::Tensor::from_slice(&x).view([rows as i64, in_dim as i64]);
    let started = std::time::Instant::now();
    let _ = tch::no_grad(|| model.mask(&xt));
    let mask_seconds = started.elapsed().as_secs_f64();
    println!(
        "bench transformer {env}: {} tokens, {} layers x width {}, batch {batch_size}, {} threads: {:.1} gradient steps/s ({steps} in {fit_seconds:.1} s); 150k steps would take {:.1} h; masks: {:.0} rows/s",
        model.layout.inputs.len(),
        shape.layers,
        shape.width,
        tch::get_num_threads(),
        steps as f64 / fit_seconds,
        150_000.0 * fit_seconds / steps as f64 / 3600.0,
        rows as f64 / mask_seconds
    );
    Ok(())
}

/// Prints the TD3(+BC) gradient steps/s on random batches and the fraction of the GEMM peak;
/// with a job directory, also the time to draw batches per variant.
fn policy(env: &str, batch_size: usize, steps: usize, dir: Option<PathBuf>) -> Result<(), Failure> {
    let spec = spec_by_name(env)?;
    if caiac_pipeline::stages::train_policy::is_kitchen(&spec) {
        return skill_policy(&spec, batch_size, steps, dir);
    }
    let b = bench::policy_throughput(&spec, batch_size, steps).map_err(|e| Failure::failed(e.to_string()))?;
    println!(
        "bench policy {env}: batch {batch_size}, {} threads: {:.0} gradient steps/s ({steps} steps in {:.1} s); 120k steps would take {:.1} min",
        tch::get_num_threads(),
        b.steps_per_second,
        b.seconds,
        120_000.0 / b.steps_per_second / 60.0
    );
    let achieved = b.flops_per_step * b.steps_per_second;
    println!(
        "  {:.2} GFLOP per step (network shapes), {:.0} GFLOP/s achieved; libtorch GEMM [{batch_size}, 256] x [256, 256] here: {:.0} GFLOP/s ({:.0}% of it); at that ceiling: {:.0} steps/s",
        b.flops_per_step / 1e9,
        achieved / 1e9,
        b.gemm_flops_per_second / 1e9,
        100.0 * achieved / b.gemm_flops_per_second,
        b.gemm_flops_per_second / b.flops_per_step
    );
    let Some(dir) = dir else { return Ok(()) };
    policy_sampling(&spec, &dir, batch_size, 1.0 / b.steps_per_second)
}

/// The kitchen's skill model: gradient steps/s at `batch_size` on random batches of the spec's
/// widths (skill length 10); with a job directory, also batches drawn from its tables per
/// variant, each drawn and then trained on.
fn skill_policy(
    spec: &caiac_schemas::EnvSpec,
    batch_size: usize,
    steps: usize,
    dir: Option<PathBuf>,
) -> Result<(), Failure> {
    use caiac_pipeline::stages::train_policy::{TrainPolicyConfig, Variant, skill};
    let k = TrainPolicyConfig::default().skill_length;
    let (rate, seconds) =
        bench::skill_throughput(spec, batch_size, k, steps).map_err(|e| Failure::failed(e.to_string()))?;
    println!(
        "bench policy {}: skill model, batch {batch_size}, skill length {k}, {} threads: {rate:.1} gradient steps/s ({steps} steps in {seconds:.1} s); the reference's 40k steps would take {:.1} min",
        spec.name,
        tch::get_num_threads(),
        40_000.0 / rate / 60.0
    );
    let Some(dir) = dir else { return Ok(()) };
    for variant in [Variant::None, Variant::Caiac, Variant::CaiacShards, Variant::RandomSwap] {
        let cfg = TrainPolicyConfig { dir: dir.clone(), variant, batch_size, ..TrainPolicyConfig::default() };
        let (sampling, training) = skill::time_steps(spec, &cfg, steps.min(200))?;
        println!(
            "  {variant} from {}: {sampling:.0} batches/s drawn, {training:.1} gradient steps/s on them",
            dir.display()
        );
    }
    Ok(())
}

/// Prints the time to draw a batch from the job directory's tables per variant, against an
/// update that takes `step_seconds`.
fn policy_sampling(
    spec: &caiac_schemas::EnvSpec,
    dir: &std::path::Path,
    batch_size: usize,
    step_seconds: f64,
) -> Result<(), Failure> {
    use caiac_pipeline::stages::train_policy::{self, TrainPolicyConfig, Variant};
    for variant in [Variant::None, Variant::Caiac, Variant::CaiacShards, Variant::RandomSwap] {
        let cfg = TrainPolicyConfig { dir: dir.to_path_buf(), variant, batch_size, ..TrainPolicyConfig::default() };
        let t = train_policy::time_sampling(spec, &cfg, 200)?;
        println!(
            "  sampling {variant} from {}: {:.2} ms per batch of {batch_size} ({:.1}% of an update's {:.1} ms): {:.0} gradient steps/s with sampling; tables read and pools built in {:.1} s",
            dir.display(),
            1e3 * t.seconds_per_batch,
            100.0 * t.seconds_per_batch / step_seconds,
            1e3 * step_seconds,
            1.0 / (step_seconds + t.seconds_per_batch),
            t.load_seconds
        );
    }
    Ok(())
}

/// Prints the matmul peaks, then the CAI scoring throughput per precision against them.
fn score(env: &str, states: usize, actions: usize, batch_states: usize) -> Result<(), Failure> {
    let spec = spec_by_name(env)?;
    let peak32 = bench::matmul_peak(tch::Kind::Float, 2048, 10);
    let peak16 = bench::matmul_peak(tch::Kind::BFloat16, 2048, 10);
    println!(
        "matmul peak (2048^3, libtorch, {} threads): f32 {peak32:.0} GFLOP/s, bf16 {peak16:.0} GFLOP/s",
        tch::get_num_threads()
    );
    for (precision, peak) in [(Precision::F32, peak32), (Precision::Bf16, peak16), (Precision::Bf16x3, peak16)] {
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
            if b.precision == Precision::Bf16x3 {
                " (counting the model's FLOPs once; bf16x3's hidden-layer GEMMs do three times as many)"
            } else {
                ""
            },
            2e6 / b.transitions_per_second / 60.0,
            b.shared_threads_transitions_per_second
        );
    }
    Ok(())
}
