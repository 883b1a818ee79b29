//! Benchmarks behind `caiac bench`: figures printed for the notes, never asserted in tests.

use crate::engines::scoring::{Precision, ScoringNet, score_many, score_many_timed, score_states};
use crate::engines::world_model::WorldModel;
use crate::rng::Rng;
use caiac_schemas::EnvSpec;
use serde::Serialize;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// Throughput of CAI scoring and where the time goes.
#[derive(Debug, Clone, Serialize)]
pub struct ScoreBench {
    pub precision: Precision,
    pub states: usize,
    pub actions: usize,
    pub batch_states: usize,
    pub seconds: f64,
    pub transitions_per_second: f64,
    /// The same states one batch at a time on shared threads (libtorch's, then rayon's).
    pub shared_threads_transitions_per_second: f64,
    /// Model FLOPs per scored transition (K forward passes with the split first layer).
    pub mlp_flops_per_transition: f64,
    /// The model's FLOP rate over all workers: per-worker rate times the thread count.
    pub mlp_gflops: f64,
    /// CPU seconds (summed over the scoring workers) spent in the model (actions, forward
    /// passes, copying the outputs out) and in the CAI estimator (steps 3-6).
    pub model_seconds: f64,
    pub kl_seconds: f64,
    /// The estimator alone on one thread, with nothing else running: microseconds per state
    /// (all entities), best of several passes over one batch's model outputs.
    pub estimator_us_per_state: f64,
}

/// FLOPs of scoring one state with K actions: the state part of the first layer once, the
/// action part and the other layers and heads K times (multiply-adds count 2).
pub fn mlp_flops(obs_dim: usize, action_dim: usize, hidden: &[usize], out: usize, k: usize) -> f64 {
    let h0 = hidden[0] as f64;
    let mut per_action = 2.0 * action_dim as f64 * h0;
    for w in hidden.windows(2) {
        per_action += 2.0 * w[0] as f64 * w[1] as f64;
    }
    per_action += 2.0 * 2.0 * *hidden.last().unwrap() as f64 * out as f64;
    2.0 * obs_dim as f64 * h0 + k as f64 * per_action
}

/// Scores `states` random states of `spec` with a freshly initialized model of the spec's
/// architecture (throughput does not depend on the weights).
pub fn score_throughput(
    spec: &EnvSpec,
    precision: Precision,
    states: usize,
    k: usize,
    batch_states: usize,
) -> ScoreBench {
    let (predicted, _) = crate::engines::world_model::output_layout(spec);
    let in_dim = spec.obs_dim + spec.action_dim;
    let model = WorldModel::new(
        spec.obs_dim,
        spec.action_dim,
        &predicted,
        true,
        &spec.model.hidden,
        &vec![0.0; in_dim],
        &vec![1.0; in_dim],
        Device::Cpu,
    );
    let card = crate::engines::world_model::ModelCard::untrained(spec);
    let net = ScoringNet::new(&model, precision);
    let mut rng = Rng::seed_from_u64(1);
    let obs: Vec<f32> = (0..states * spec.obs_dim).map(|_| rng.uniform(-0.5, 0.5) as f32).collect();
    let keys: Vec<(u64, u32)> = (0..states as u64).map(|i| (i / 100, (i % 100) as u32)).collect();
    // warm-up
    let warm = batch_states.min(states);
    score_many(&net, &card, spec, &obs[..warm * spec.obs_dim], &keys[..warm], k, 0, batch_states, Device::Cpu);
    // One batch's model outputs for timing the estimator alone, below.
    let (mu, v) = crate::engines::scoring::model_outputs(
        &net,
        spec,
        &obs[..warm * spec.obs_dim],
        &keys[..warm],
        k,
        0,
        Device::Cpu,
    );
    // The path `caiac score` takes, with the time per step summed over its workers.
    let started = Instant::now();
    let (_, times) = score_many_timed(&net, &card, spec, &obs, &keys, k, 0, batch_states, Device::Cpu);
    let seconds = started.elapsed().as_secs_f64();
    let threads = tch::get_num_threads().max(1) as f64;
    // After the timed run (by then the OpenMP threads of the forward pass above have stopped
    // spinning) and before the shared-threads run below, whose threads would spin again.
    let estimator_us_per_state = (0..5)
        .map(|_| {
            let started = Instant::now();
            std::hint::black_box(crate::engines::scoring::cai_of_outputs(&card, &mu, &v, warm, k, false));
            started.elapsed().as_secs_f64() * 1e6 / warm as f64
        })
        .fold(f64::INFINITY, f64::min);
    // For comparison: one batch at a time, its forward passes on MKL's (OpenMP) threads and the
    // estimator on rayon's (what `score_many` does on CUDA).
    let started = Instant::now();
    for (bk, bo) in keys.chunks(batch_states).zip(obs.chunks(batch_states * spec.obs_dim)) {
        std::hint::black_box(score_states(&net, &card, spec, bo, bk, k, 0, Device::Cpu));
    }
    let shared_seconds = started.elapsed().as_secs_f64();
    let n = states as f64;
    let flops = mlp_flops(spec.obs_dim, spec.action_dim, &spec.model.hidden, predicted.len(), k);
    ScoreBench {
        precision,
        states,
        actions: k,
        batch_states,
        seconds,
        transitions_per_second: n / seconds,
        shared_threads_transitions_per_second: n / shared_seconds,
        mlp_flops_per_transition: flops,
        mlp_gflops: flops * n / times.model_seconds * threads / 1e9,
        model_seconds: times.model_seconds,
        kl_seconds: times.cai_seconds,
        estimator_us_per_state,
    }
}

/// Measured matmul throughput (GFLOP/s) of libtorch on this machine for `n x n` matrices.
pub fn matmul_peak(kind: Kind, n: i64, reps: usize) -> f64 {
    let a = Tensor::randn([n, n], (Kind::Float, Device::Cpu)).to_kind(kind);
    let b = Tensor::randn([n, n], (Kind::Float, Device::Cpu)).to_kind(kind);
    let _ = a.matmul(&b);
    let started = Instant::now();
    for _ in 0..reps {
        let _ = a.matmul(&b);
    }
    2.0 * (n as f64).powi(3) * reps as f64 / started.elapsed().as_secs_f64() / 1e9
}

/// Peak resident memory of this process so far (VmHWM), in MiB.
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Writes a synthetic transitions table (random values in the spec's layout, with simulator
/// columns) and a matching influence table for the augmentation benchmark: each object is
/// controlled during one random contact interval of 5-30 steps per episode and uncontrolled
/// elsewhere, so windows of any length up to ~episode length qualify.
pub fn synthetic_augment_inputs(
    spec: &EnvSpec,
    dir: &std::path::Path,
    episodes: u64,
    len: usize,
    seed: u64,
    options: crate::data::table::TableOptions,
) -> Result<(), crate::data::table::TableError> {
    use crate::data::episodes::{episodes_to_batch, random_episode};
    use crate::data::table::{TableError, TableOptions, TableWriter};
    use caiac_schemas::TransitionsLayout;
    let layout = TransitionsLayout::for_spec(spec, true);
    let schema = layout.schema_with_metadata(spec, "bench:synthetic");
    let mut rng = Rng::seed_from_u64(seed);
    let mut tw = TableWriter::create(&dir.join("transitions"), "transitions", schema.clone(), options)?;
    let names: Vec<String> = spec.entities.iter().map(|e| e.name.clone()).collect();
    let invalid = |message: String| TableError::Invalid { path: dir.to_path_buf(), message };
    let chunk = 100u64;
    // The transitions first (the influence table records their content hash), keeping each
    // chunk's keys and controlled flags for the influence rows.
    let mut chunks = Vec::new();
    for start in (0..episodes).step_by(chunk as usize) {
        let mut eps = Vec::new();
        let (mut keys, mut controlled) = (Vec::new(), Vec::new());
        for e in start..(start + chunk).min(episodes) {
            eps.push(random_episode(&layout, e, len, &mut rng));
            let contact: Vec<(usize, usize)> = (0..names.len())
                .map(|_| {
                    let a = rng.below(len as u64) as usize;
                    (a, a + 5 + rng.below(26) as usize)
                })
                .collect();
            for t in 0..len {
                keys.push((e, t as u32));
                for (j, ent) in spec.entities.iter().enumerate() {
                    controlled.push(ent.agent || (contact[j].0..contact[j].1).contains(&t));
                }
            }
        }
        tw.write_episodes(&episodes_to_batch(&layout, &schema, &eps).map_err(invalid)?)?;
        chunks.push((keys, controlled));
    }
    let transitions = tw.finish()?;
    let ischema = crate::data::influence::influence_schema(
        spec,
        "bench:synthetic",
        "synthetic",
        &crate::data::influence::Theta {
            value: spec.influence.threshold,
            source: crate::data::influence::ThetaSource::Spec,
        },
        &transitions.content_hash(),
    );
    let mut iw = TableWriter::create(
        &dir.join("influence"),
        "influence",
        ischema.clone(),
        TableOptions { rows_per_file: options.rows_per_file * spec.entities.len(), ..options },
    )?;
    for (keys, controlled) in chunks {
        let cai: Vec<f32> = controlled.iter().map(|&c| if c { 1.0 } else { 0.0 }).collect();
        iw.write_episodes(
            &crate::data::influence::influence_batch(&ischema, &names, &keys, cai.clone(), cai, controlled)
                .map_err(|e| invalid(e.to_string()))?,
        )?;
    }
    iw.finish()?;
    Ok(())
}

/// What copying a table costs: the ceiling of any stage that reads a table and writes as
/// many rows of the same width (augment's materialization reads more, base and donor files,
/// and writes wider rows).
#[derive(Debug, Clone, Serialize)]
pub struct CopyBench {
    pub rows: u64,
    pub seconds: f64,
    /// CPU seconds reading (parallel column decode) and writing (parallel column encode).
    pub read_seconds: f64,
    pub write_seconds: f64,
}

/// Reads every file of the table at `src` with [`crate::data::table::read_file`] and writes its rows
/// to a new table at `dst` with [`crate::data::table::TableWriter`], a writer thread encoding the
/// previous file while the next is read (as augment's materialization does).
pub fn table_copy(
    src: &std::path::Path,
    dst: &std::path::Path,
    options: crate::data::table::TableOptions,
) -> Result<CopyBench, crate::data::table::TableError> {
    use crate::data::table::{Manifest, TableWriter, file_schema, read_file};
    let manifest = Manifest::load(src)?;
    let first = src.join(
        &manifest
            .files
            .first()
            .ok_or_else(|| crate::data::table::TableError::Invalid {
                path: src.to_path_buf(),
                message: "the table has no files".into(),
            })?
            .path,
    );
    let writer = TableWriter::create(dst, &manifest.table, file_schema(&first)?, options)?;
    let started = Instant::now();
    let mut read_seconds = 0.0;
    let (writer, write_seconds) = writer.write_behind(|tx| -> Result<(), crate::data::table::TableError> {
        for f in &manifest.files {
            let clock = Instant::now();
            let batch = read_file(&src.join(&f.path), None)?;
            read_seconds += clock.elapsed().as_secs_f64();
            if tx.send(batch).is_err() {
                break;
            }
        }
        Ok(())
    })?;
    let clock = Instant::now();
    let m = writer.finish()?;
    Ok(CopyBench {
        rows: m.rows,
        seconds: started.elapsed().as_secs_f64(),
        read_seconds,
        write_seconds: write_seconds + clock.elapsed().as_secs_f64(),
    })
}

/// Policy training throughput (`caiac bench policy`).
#[derive(Debug, Clone)]
pub struct PolicyBench {
    pub steps_per_second: f64,
    pub seconds: f64,
    /// Multiply-adds of one update, counted from the network shapes: per sample the target
    /// actor and both target critics forward, both critics forward and backward (backward
    /// about twice a forward), and every `policy_delay`-th update the actor and Q1 forward and
    /// backward.
    pub flops_per_step: f64,
    /// What libtorch's GEMM reaches on this machine at the hidden layers' shape
    /// (`[batch, 256] x [256, 256]`), the ceiling the updates can approach.
    pub gemm_flops_per_second: f64,
}

/// TD3+BC updates at `batch` on random batches of `spec`'s shapes (the reference networks);
/// the first 50 updates warm up and are not timed.
/// Gradient steps per second of the kitchen's skill model (`engines::skill`, the reference's
/// shape) at `batch` on random batches of a kitchen spec's state and goal widths, skill length
/// `skill_length`, after 20 warm-up updates; and the seconds `steps` took.
pub fn skill_throughput(
    spec: &caiac_schemas::EnvSpec,
    batch: usize,
    skill_length: usize,
    steps: usize,
) -> Result<(f64, f64), tch::TchError> {
    use crate::engines::skill::{SkillBatch, SkillModel, SkillSettings};
    use crate::engines::td3::Normalizer;
    let layout = crate::kitchen::SkillLayout::of(spec);
    let (sd, gd, ad) = (layout.state_dims.len(), layout.goal_dims.len(), spec.action_dim);
    let norm = |d: usize| Normalizer { mean: vec![0.0; d], std: vec![1.0; d] };
    tch::manual_seed(0);
    let settings = SkillSettings { skill_length, ..Default::default() };
    let mut model = SkillModel::new(settings, norm(sd), norm(gd), ad, tch::Device::Cpu, true)?;
    let (b, k) = (batch as i64, skill_length as i64);
    let opts = (Kind::Float, tch::Device::Cpu);
    let batch = || SkillBatch {
        states: Tensor::randn([b, k, sd as i64], opts),
        actions: Tensor::rand([b, k, ad as i64], opts) * 2.0 - 1.0,
        goals: Tensor::randn([b, gd as i64], opts),
    };
    for _ in 0..20 {
        model.train_step(&batch());
    }
    let started = std::time::Instant::now();
    for _ in 0..steps {
        model.train_step(&batch());
    }
    let seconds = started.elapsed().as_secs_f64();
    Ok((steps as f64 / seconds, seconds))
}

pub fn policy_throughput(
    spec: &caiac_schemas::EnvSpec,
    batch: usize,
    steps: usize,
) -> Result<PolicyBench, tch::TchError> {
    use crate::engines::td3::{Batch, Normalizer, Td3, Td3Settings};
    let (od, ad, gd) = (spec.obs_dim as i64, spec.action_dim as i64, spec.goal_dim().max(1) as i64);
    let norm = |d: i64| Normalizer { mean: vec![0.0; d as usize], std: vec![1.0; d as usize] };
    tch::manual_seed(0);
    let mut agent = Td3::new(Td3Settings::default(), norm(od), norm(gd), ad as usize, tch::Device::Cpu)?;
    let b = batch as i64;
    let opts = (Kind::Float, tch::Device::Cpu);
    let batch = || Batch {
        obs: Tensor::randn([b, od], opts),
        goal: Tensor::randn([b, gd], opts),
        action: Tensor::rand([b, ad], opts) * 2.0 - 1.0,
        next_obs: Tensor::randn([b, od], opts),
        reward: -Tensor::rand([b, 1], opts).round(),
    };
    for _ in 0..50 {
        agent.update(&batch());
    }
    let started = std::time::Instant::now();
    for _ in 0..steps {
        agent.update(&batch());
    }
    let seconds = started.elapsed().as_secs_f64();

    let settings = Td3Settings::default();
    let macs = |input: usize, out: usize| -> f64 {
        let mut dims = vec![input];
        dims.extend_from_slice(&settings.hidden);
        dims.push(out);
        dims.windows(2).map(|w| (w[0] * w[1]) as f64).sum()
    };
    let (actor, critic) = (macs((od + gd) as usize, ad as usize), macs((od + gd + ad) as usize, 1));
    let delay = settings.policy_delay.max(1) as f64;
    let per_sample = (actor + 2.0 * critic) + 3.0 * 2.0 * critic + 3.0 * (actor + critic) / delay;
    let flops_per_step = 2.0 * per_sample * b as f64;

    let h = *settings.hidden.first().unwrap_or(&256) as i64;
    let (x, w) = (Tensor::randn([b, h], opts), Tensor::randn([h, h], opts));
    let _ = x.matmul(&w);
    let reps = 2000;
    let gemm = std::time::Instant::now();
    for _ in 0..reps {
        let _ = x.matmul(&w);
    }
    let gemm_flops_per_second = 2.0 * (b * h * h) as f64 * reps as f64 / gemm.elapsed().as_secs_f64();
    Ok(PolicyBench { steps_per_second: steps as f64 / seconds, seconds, flops_per_step, gemm_flops_per_second })
}

/// Which scripted policy [`scripted_success`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ScriptedPolicy {
    /// The task's expert with Gaussian action noise of the given standard deviation.
    Expert(f64),
    /// Uniform random actions.
    Random,
}

/// Success at the final step of `episodes` seeded episodes (seeds as `collect` draws them)
/// of `policy` on the simulator task of `spec`, started in `init`.
pub fn scripted_success(
    spec: &EnvSpec,
    init: crate::sim::InitMode,
    policy: ScriptedPolicy,
    episodes: u64,
    seed: u64,
) -> Result<u64, String> {
    use crate::sim::{self, FetchEnv, PickLiftExpert, PushExpert, RandomPolicy, TaskKind};
    use rayon::prelude::*;
    let task = sim::task_for_spec(spec).map_err(|e| e.to_string())?;
    let model = sim::load_model(task.n_cubes).map_err(|e| e.to_string())?;
    let successes = (0..episodes)
        .into_par_iter()
        .map_init(
            || FetchEnv::new(&model, task).expect("the scene was built for this task"),
            |env, i| {
                let mut p: Box<dyn sim::Policy> = match (policy, task.kind) {
                    (ScriptedPolicy::Random, _) => Box::new(RandomPolicy),
                    (ScriptedPolicy::Expert(s), TaskKind::Push) => Box::new(PushExpert::with_noise(s)),
                    (ScriptedPolicy::Expert(s), TaskKind::PickLift) => Box::new(PickLiftExpert::with_noise(s)),
                };
                u64::from(sim::run_episode(env, p.as_mut(), init, seed, i, |_| {}).success)
            },
        )
        .sum();
    Ok(successes)
}
