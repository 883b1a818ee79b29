//! Score: causal action influence per transition and entity into the influence table.
//!
//! For every transition's state `s` (METHOD.md section 3):
//! 1. draw K actions uniformly from the action box, seeded by `(seed, episode, t)`, so a
//!    state's score does not depend on how the work is partitioned;
//! 2. run the world model on `(s, a_k)`. The first layer splits into a state part, computed
//!    once per state, and an action part: `W1 [s; a] + b = (W_s s + b) + W_a a`;
//! 3-6. compute `C_j(s)` per entity with the fused estimator in [`crate::cai`]. On the CPU,
//!    batches of states run in parallel, one worker per core, each doing its batch's forward
//!    passes and estimator single-threaded ([`score_many`]);
//! 7. smooth each entity's scores over time within each episode (width `w` from the spec);
//! 8. `controlled = smoothed > theta`.
//!
//! Partitions: the influence table has one shard per input file (`part-NNNNN.parquet`, same
//! name as the input file; episodes never span files, so smoothing never needs a neighbour
//! file). `--partition i/n` scores the i-th of n contiguous ranges of input files, so several
//! processes can share the work. Each shard is written atomically with a sidecar
//! `part-NNNNN.json` fingerprint (input file hash, model card hash, K, seed, precision); a
//! shard whose fingerprint matches is skipped, so reruns resume. The manifest is written by
//! whichever run finds every shard present and matching: until then the table is incomplete.

use crate::cai;
use crate::mlp_cpu::CpuMlp;
use crate::model::{self, ModelCard, ModelError, WorldModel};
use crate::sim::Rng;
use crate::table::{MANIFEST, Manifest, ManifestFile, TableError, io_err, pq_err, sha256_file};
use arrow::array::{ArrayRef, AsArray, BooleanArray, DictionaryArray, Float32Array, Int32Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Float32Type, Int32Type, Schema, UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tch::{Device, Kind, Tensor};

/// Numeric precision of the model's hidden layers during scoring. The KL math is f32 in every
/// precision.
///
/// On the CPU the forward pass runs on MKL's GEMMs ([`crate::mlp_cpu`]), where the first
/// layer, the heads and the variance transform stay f32 in every precision. On CUDA it runs
/// through libtorch, where `Bf16` runs the hidden layers and heads in bfloat16; `Bf16x3` is
/// CPU-only (refused on CUDA).
///
/// Measured on push2's 2M transitions with the 100k-step model (`caiac score --precision P`,
/// release, this 2-core machine): f32 200 s (10.0k transitions/s), ROC AUC 0.9727 against the
/// exact oracle; bf16x3 176 s (11.4k/s), AUC 0.9727, CAI within 7e-4 of f32 (mean 2e-5); bf16
/// 133 s (15.0k/s), AUC 0.9608, but CAI shifted up by 0.096 on average (mean 0.115 in f32), so
/// a threshold calibrated on f32 scores does not carry over.
/// IEEE f16 is not offered: this CPU has AVX-512 FP16 but no AMX-FP16, and libtorch's f16
/// matmul peaked at 199 GFLOP/s against f32's 275 (2048^3).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    /// Hidden layers' GEMMs on bf16 inputs and weights (AMX on this CPU), accumulating and
    /// returning f32. bf16's 8-bit mantissa adds noise that differs between the K actions and
    /// reads as influence: the ranking survives, the scale does not.
    Bf16,
    /// Hidden layers' GEMMs in three bf16 products: each f32 activation and weight split into a
    /// bf16 high part and a bf16 remainder, `A W = A_hi W_hi + A_lo W_hi + A_hi W_lo` with f32
    /// accumulation (about 16 mantissa bits instead of f32's 24, at bf16's AMX rate). Needs a
    /// CPU with AMX or AVX-512 BF16 to be faster than f32.
    Bf16x3,
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            "bf16x3" => Ok(Precision::Bf16x3),
            _ => Err(format!("unknown precision `{s}`: expected f32, bf16 or bf16x3")),
        }
    }
}

/// What to score.
#[derive(Debug, Clone)]
pub struct ScoreConfig {
    pub model_dir: PathBuf,
    pub data: PathBuf,
    pub out: PathBuf,
    /// Number of uniform actions K (METHOD.md: 64).
    pub actions: usize,
    /// States per forward batch (rows = states x K).
    pub batch_states: usize,
    pub seed: u64,
    /// `Some((i, n))`: only the i-th of n partitions (0-based).
    pub partition: Option<(usize, usize)>,
    pub precision: Precision,
    pub device: Device,
    pub progress: bool,
    /// CAI threshold theta; `None` takes the env spec's `[influence] threshold`. The spec's
    /// value is the paper's; a model's CAI scale differs, so jobs calibrate it against the
    /// oracle (see [`crate::calibrate`]).
    pub threshold: Option<f64>,
}

impl ScoreConfig {
    /// The threshold in effect.
    pub fn threshold(&self, spec: &EnvSpec) -> f64 {
        self.threshold.unwrap_or(spec.influence.threshold)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ScoreError {
    #[error("{0}")]
    Config(String),
    #[error("{0}")]
    Model(#[from] ModelError),
    #[error("{0}")]
    Table(#[from] TableError),
}

/// The fingerprint a shard is written with; equal fingerprints mean equal shards.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardFingerprint {
    pub input_file: String,
    pub input_sha256: String,
    pub model_hash: String,
    pub actions: usize,
    pub seed: u64,
    pub precision: Precision,
    pub threshold: f64,
    pub smoothing_width: usize,
}

/// A shard's sidecar: its fingerprint and what it holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardSidecar {
    pub fingerprint: ShardFingerprint,
    pub file: ManifestFile,
}

/// Summary of a score run.
#[derive(Debug, Clone, Serialize)]
pub struct ScoreSummary {
    pub shards_scored: usize,
    pub shards_skipped: usize,
    pub transitions: u64,
    pub seconds: f64,
    pub transitions_per_second: f64,
    /// True when the manifest was written (every shard is present).
    pub complete: bool,
}

/// The influence table's schema (long format: one row per transition and entity).
pub fn influence_schema(spec: &EnvSpec, source: &str, model_hash: &str) -> Arc<Schema> {
    let mut meta = caiac_schemas::transitions::table_metadata("influence", spec, source);
    meta.insert("caiac.model.hash".into(), model_hash.into());
    Arc::new(
        Schema::new(vec![
            Field::new("episode", DataType::UInt64, false),
            Field::new("t", DataType::UInt32, false),
            Field::new("entity", DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8)), false),
            Field::new("cai", DataType::Float32, false),
            Field::new("cai_smoothed", DataType::Float32, false),
            Field::new("controlled", DataType::Boolean, false),
        ])
        .with_metadata(meta),
    )
}

/// One influence batch for `keys.len()` states: row `s * entities + j` is state `keys[s]` and
/// entity `j` (spec order); `cai`, `smoothed` and `controlled` are laid out the same way.
pub fn influence_batch(schema: &Arc<Schema>, entities: &[String], keys: &[(u64, u32)], cai: Vec<f32>, smoothed: Vec<f32>, controlled: Vec<bool>) -> Result<RecordBatch, arrow::error::ArrowError> {
    let n_ent = entities.len();
    let rows = keys.len() * n_ent;
    let names = Arc::new(StringArray::from(entities.to_vec()));
    let entity: ArrayRef = Arc::new(DictionaryArray::<Int32Type>::try_new(Int32Array::from_iter_values((0..rows).map(|r| (r % n_ent) as i32)), names)?);
    RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(UInt64Array::from_iter_values(keys.iter().flat_map(|k| std::iter::repeat_n(k.0, n_ent)))),
            Arc::new(UInt32Array::from_iter_values(keys.iter().flat_map(|k| std::iter::repeat_n(k.1, n_ent)))),
            entity,
            Arc::new(Float32Array::from(cai)),
            Arc::new(Float32Array::from(smoothed)),
            Arc::new(BooleanArray::from(controlled)),
        ],
    )
}

/// The model prepared for scoring at a precision: on the CPU, its weights copied for MKL's
/// GEMMs ([`CpuMlp`]); elsewhere (CUDA), libtorch's ops on (shallow) handles to the model's
/// tensors. A copy per worker thread ([`ScoringNet::shallow_clone`]) shares the weights and
/// can move to that thread.
pub enum ScoringNet {
    Cpu(Arc<CpuMlp>),
    Torch(TorchNet),
}

impl ScoringNet {
    pub fn new(model: &WorldModel, precision: Precision) -> Self {
        if model.input_mean.device() == Device::Cpu { ScoringNet::Cpu(Arc::new(CpuMlp::new(model, precision))) } else { ScoringNet::Torch(TorchNet::new(model, precision)) }
    }

    /// Another handle to the same weights (no copy), for another thread.
    pub fn shallow_clone(&self) -> Self {
        match self {
            ScoringNet::Cpu(net) => ScoringNet::Cpu(Arc::clone(net)),
            ScoringNet::Torch(net) => ScoringNet::Torch(net.shallow_clone()),
        }
    }
}

/// The scoring network on libtorch's ops (the CUDA path).
pub struct TorchNet {
    obs_dim: i64,
    action_dim: i64,
    input_mean: Tensor,
    input_std: Tensor,
    /// `Some(indices of the predicted dims in obs)` when the mean head predicts the change.
    residual: Option<Tensor>,
    w_state: Tensor,
    w_action: Tensor,
    b1: Tensor,
    /// Layers after the first and the two heads, in the scoring precision.
    rest: Vec<(Tensor, Tensor)>,
    /// The mean and variance heads stacked into one layer (one pass over the last hidden
    /// activations instead of two): rows `0..out` are the mean head, `out..2 out` the variance's.
    heads: (Tensor, Tensor),
    out: i64,
    kind: Kind,
}

impl TorchNet {
    fn new(model: &WorldModel, precision: Precision) -> Self {
        let kind = match precision {
            Precision::F32 | Precision::Bf16x3 => Kind::Float,
            Precision::Bf16 => Kind::BFloat16,
        };
        let o = model.obs_dim as i64;
        let first = &model.hidden[0];
        let conv = |l: &tch::nn::Linear| (l.ws.detach().to_kind(kind), l.bs.as_ref().expect("bias").detach().to_kind(kind));
        TorchNet {
            obs_dim: o,
            action_dim: model.action_dim as i64,
            input_mean: model.input_mean.shallow_clone(),
            input_std: model.input_std.shallow_clone(),
            residual: model.residual.then(|| model.predicted.shallow_clone()),
            w_state: first.ws.detach().narrow(1, 0, o),
            w_action: first.ws.detach().narrow(1, o, model.action_dim as i64),
            b1: first.bs.as_ref().expect("bias").detach(),
            rest: model.hidden[1..].iter().map(conv).collect(),
            heads: {
                // The mean head with its target standardization folded in.
                let (wm, bm) = model.mean_head_weights();
                let ((wm, bm), (wv, bv)) = ((wm.to_kind(kind), bm.to_kind(kind)), conv(&model.var_head));
                (Tensor::cat(&[wm, wv], 0), Tensor::cat(&[bm, bv], 0))
            },
            out: model.mean_head.ws.size()[0],
            kind,
        }
    }

    fn shallow_clone(&self) -> Self {
        let pair = |(w, b): &(Tensor, Tensor)| (w.shallow_clone(), b.shallow_clone());
        TorchNet {
            obs_dim: self.obs_dim,
            action_dim: self.action_dim,
            input_mean: self.input_mean.shallow_clone(),
            input_std: self.input_std.shallow_clone(),
            residual: self.residual.as_ref().map(Tensor::shallow_clone),
            w_state: self.w_state.shallow_clone(),
            w_action: self.w_action.shallow_clone(),
            b1: self.b1.shallow_clone(),
            rest: self.rest.iter().map(pair).collect(),
            heads: pair(&self.heads),
            out: self.out,
            kind: self.kind,
        }
    }

    /// Means and variances for `b` states x `k` actions: (`b*k x out`, `b*k x out`), f32.
    fn forward(&self, obs: &Tensor, actions: &Tensor, b: i64, k: i64) -> (Tensor, Tensor) {
        let (o, a_dim) = (self.obs_dim, self.action_dim);
        let (mean, std) = (&self.input_mean, &self.input_std);
        // state part of the first layer, once per state
        let s = (obs - mean.narrow(0, 0, o)) / std.narrow(0, 0, o);
        let h_s = s.matmul(&self.w_state.tr()) + &self.b1; // b x H
        // action part, once per (state, action)
        let a = (actions - mean.narrow(0, o, a_dim)) / std.narrow(0, o, a_dim);
        let h_a = a.matmul(&self.w_action.tr()); // b*k x H
        let hidden = h_s.size()[1];
        // In place: each b*k x H activation is written once, not once per elementwise op.
        let mut pre = h_a.view([b, k, hidden]);
        pre += h_s.unsqueeze(1);
        let _ = pre.relu_();
        let mut h = pre.view([b * k, hidden]).to_kind(self.kind);
        for (w, bias) in &self.rest {
            h = h.linear(w, Some(bias));
            let _ = h.relu_();
        }
        let both = h.linear(&self.heads.0, Some(&self.heads.1)).to_kind(Kind::Float);
        let mut mu = both.narrow(1, 0, self.out);
        if let Some(predicted) = &self.residual {
            // mu = s_D + head(h): the same state term for all K actions of a state.
            let s_d = obs.index_select(1, predicted);
            let d = s_d.size()[1];
            mu = mu + s_d.unsqueeze(1).expand([b, k, d], false).reshape([b * k, d]);
        }
        let v = model::variance(&both.narrow(1, self.out, self.out));
        (mu, v)
    }
}

/// K uniform actions for the state `(episode, t)`, row-major `K x A`.
pub fn state_actions(spec: &EnvSpec, seed: u64, episode: u64, t: u32, k: usize) -> Vec<f32> {
    let mut rng = Rng::for_episode(seed ^ 0x6361_6920, (episode << 24) | t as u64);
    (0..k)
        .flat_map(|_| (0..spec.action_dim).map(|a| rng.uniform(spec.action_low[a], spec.action_high[a]) as f32).collect::<Vec<_>>())
        .collect()
}

/// CAI of every entity for a run of states, as one batch: returns `states x entities`
/// (row-major). The estimator runs in parallel over states (rayon); see [`score_many`] for
/// the CPU path that runs whole batches in parallel instead.
pub fn score_states(net: &ScoringNet, card: &ModelCard, spec: &EnvSpec, obs: &[f32], keys: &[(u64, u32)], k: usize, seed: u64, device: Device) -> Vec<f32> {
    let (mu, v) = model_outputs(net, spec, obs, keys, k, seed, device);
    cai_of_outputs(card, &mu, &v, keys.len(), k, true)
}

/// Steps 1-2 for a batch of states: the K seeded actions per state and the model's means and
/// variances, `(b*k) x out` row-major each, copied to the CPU.
pub fn model_outputs(net: &ScoringNet, spec: &EnvSpec, obs: &[f32], keys: &[(u64, u32)], k: usize, seed: u64, device: Device) -> (Vec<f32>, Vec<f32>) {
    let b = keys.len();
    let actions: Vec<f32> = keys.iter().flat_map(|&(e, t)| state_actions(spec, seed, e, t, k)).collect();
    let net = match net {
        ScoringNet::Cpu(cpu) => return cpu.forward(obs, &actions, k),
        ScoringNet::Torch(net) => net,
    };
    let obs_t = Tensor::from_slice(obs).view([b as i64, spec.obs_dim as i64]).to_device(device);
    let act_t = Tensor::from_slice(&actions).view([(b * k) as i64, spec.action_dim as i64]).to_device(device);
    let (mu, v) = tch::no_grad(|| net.forward(&obs_t, &act_t, b as i64, k as i64));
    let mu: Vec<f32> = Vec::try_from(&mu.to_device(Device::Cpu).flatten(0, -1)).expect("f32 tensor");
    let v: Vec<f32> = Vec::try_from(&v.to_device(Device::Cpu).flatten(0, -1)).expect("f32 tensor");
    (mu, v)
}

/// Steps 3-6 for every state and entity of a batch of model outputs: `mu` and `v` are
/// `(b*k) x out` row-major (state-major, then action), as [`model_outputs`] returns them.
/// Returns `b x entities` (row-major); states run in parallel (rayon) when `parallel`, else on
/// the calling thread.
pub fn cai_of_outputs(card: &ModelCard, mu: &[f32], v: &[f32], b: usize, k: usize, parallel: bool) -> Vec<f32> {
    let n_ent = card.entities.len();
    let mut result = vec![0f32; b * n_ent];
    let state = |scratch: &mut StateScratch, (s, row): (usize, &mut [f32])| scratch.cai_of_state(card, mu, v, s, k, row);
    if parallel {
        result.par_chunks_mut(n_ent).enumerate().for_each_init(StateScratch::default, state);
    } else {
        let mut scratch = StateScratch::default();
        result.chunks_mut(n_ent).enumerate().for_each(|x| state(&mut scratch, x));
    }
    result
}

/// Buffers for one state's per-entity components and the estimator.
#[derive(Default)]
struct StateScratch {
    mu_j: Vec<f32>,
    v_j: Vec<f32>,
    cai: cai::CaiScratch,
}

impl StateScratch {
    /// `C_j(s)` of every entity `j` of state `s` into `row`.
    fn cai_of_state(&mut self, card: &ModelCard, mu: &[f32], v: &[f32], s: usize, k: usize, row: &mut [f32]) {
        let out = card.predicted.len();
        for (j, (_, lo, hi)) in card.entities.iter().enumerate() {
            self.mu_j.clear();
            self.v_j.clear();
            for kk in 0..k {
                let base = (s * k + kk) * out;
                self.mu_j.extend_from_slice(&mu[base + lo..base + hi]);
                self.v_j.extend_from_slice(&v[base + lo..base + hi]);
            }
            row[j] = cai::cai_parts_with(&mut self.cai, &self.mu_j, &self.v_j, k, hi - lo).0 as f32;
        }
    }
}

/// CPU seconds spent in the model (steps 1-2) and in the estimator (steps 3-6), summed over
/// the worker threads of [`score_many_timed`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ScoreTimes {
    pub model_seconds: f64,
    pub cai_seconds: f64,
}

/// CAI of every entity for many states, in batches of `batch_states`: `states x entities`.
///
/// On the CPU, batches run in parallel on one worker thread per libtorch thread, each running
/// its batch's forward passes single-threaded and then its estimator. Measured on push2 (2
/// cores), this beat running each forward pass on MKL's (OpenMP) threads and the estimator on
/// rayon's: between the two, libgomp's threads keep spinning (GOMP_SPINCOUNT) and take the
/// cores from the estimator. On CUDA the batches run one after another (the forward passes on
/// the GPU, the estimator on rayon). Results do not depend on the number of workers, up to
/// the rounding differences of MKL's GEMM kernels for different row counts (measured: within
/// 1e-6).
pub fn score_many(net: &ScoringNet, card: &ModelCard, spec: &EnvSpec, obs: &[f32], keys: &[(u64, u32)], k: usize, seed: u64, batch_states: usize, device: Device) -> Vec<f32> {
    score_many_timed(net, card, spec, obs, keys, k, seed, batch_states, device).0
}

/// [`score_many`], also returning where the time went.
pub fn score_many_timed(net: &ScoringNet, card: &ModelCard, spec: &EnvSpec, obs: &[f32], keys: &[(u64, u32)], k: usize, seed: u64, batch_states: usize, device: Device) -> (Vec<f32>, ScoreTimes) {
    use std::time::Instant;
    let batch_states = batch_states.max(1);
    let od = spec.obs_dim;
    let n_ent = card.entities.len();
    let batches: Vec<(&[(u64, u32)], &[f32])> = keys.chunks(batch_states).zip(obs.chunks(batch_states * od)).collect();
    let workers = if device == Device::Cpu { (tch::get_num_threads().max(1) as usize).min(batches.len()) } else { 1 };
    // One batch: steps 1-6, timed; the estimator on rayon (`parallel`) or on this thread.
    let score_batch = |net: &ScoringNet, (bk, bo): (&[(u64, u32)], &[f32]), parallel: bool, times: &mut ScoreTimes| {
        let t0 = Instant::now();
        let (mu, v) = model_outputs(net, spec, bo, bk, k, seed, device);
        let t1 = Instant::now();
        let scores = cai_of_outputs(card, &mu, &v, bk.len(), k, parallel);
        times.model_seconds += (t1 - t0).as_secs_f64();
        times.cai_seconds += t1.elapsed().as_secs_f64();
        scores
    };
    if workers <= 1 {
        let mut times = ScoreTimes::default();
        let mut scores = Vec::with_capacity(keys.len() * n_ent);
        for batch in batches {
            scores.extend(score_batch(net, batch, true, &mut times));
        }
        return (scores, times);
    }
    let threads = tch::get_num_threads();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Vec<f32>>> = batches.iter().map(|_| std::sync::Mutex::new(Vec::new())).collect();
    let times = std::sync::Mutex::new(ScoreTimes::default());
    std::thread::scope(|scope| {
        for _ in 0..workers {
            let net = net.shallow_clone();
            let (next, results, times, batches, score_batch) = (&next, &results, &times, &batches, &score_batch);
            scope.spawn(move || {
                // This thread's OpenMP and MKL thread count: one, so its forward passes do not
                // spawn teams that compete with the other workers.
                tch::set_num_threads(1);
                let mut mine = ScoreTimes::default();
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&batch) = batches.get(i) else { break };
                    *results[i].lock().expect("no worker panicked") = score_batch(&net, batch, false, &mut mine);
                }
                let mut all = times.lock().expect("no worker panicked");
                all.model_seconds += mine.model_seconds;
                all.cai_seconds += mine.cai_seconds;
            });
        }
    });
    // Workers set their own (thread-local) counts; reset this thread's too, in case libtorch's
    // process-wide OpenMP default changed with them.
    tch::set_num_threads(threads);
    let scores = results.into_iter().flat_map(|r| r.into_inner().expect("no worker panicked")).collect();
    (scores, times.into_inner().expect("no worker panicked"))
}

/// Scores one input file into influence batches (one batch per group of whole episodes).
fn score_file(path: &Path, net: &ScoringNet, card: &ModelCard, spec: &EnvSpec, cfg: &ScoreConfig, schema: &Arc<Schema>) -> Result<Vec<RecordBatch>, ScoreError> {
    let file = std::fs::File::open(path).map_err(io_err(path))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    let roots: Vec<usize> = ["episode", "t", "obs"]
        .iter()
        .map(|c| builder.schema().index_of(c).map_err(|_| ScoreError::Config(format!("{}: column `{c}` is missing; expected a transitions table", path.display()))))
        .collect::<Result<_, _>>()?;
    let mask = parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder.with_projection(mask).build().map_err(pq_err(path))?;
    let (mut keys, mut obs): (Vec<(u64, u32)>, Vec<f32>) = (Vec::new(), Vec::new());
    for batch in reader {
        let batch = batch.map_err(|e| TableError::Invalid { path: path.to_path_buf(), message: e.to_string() })?;
        let ep = batch.column(0).as_primitive::<UInt64Type>();
        let t = batch.column(1).as_primitive::<UInt32Type>();
        let o = batch.column(2).as_fixed_size_list();
        if o.value_length() as usize != spec.obs_dim {
            return Err(ScoreError::Config(format!("{}: column `obs` has {} dims, the model expects {}", path.display(), o.value_length(), spec.obs_dim)));
        }
        for r in 0..batch.num_rows() {
            keys.push((ep.value(r), t.value(r)));
        }
        obs.extend_from_slice(o.values().as_primitive::<Float32Type>().values());
    }
    // CAI per state, in batches.
    let n_ent = card.entities.len();
    let scores = score_many(net, card, spec, &obs, &keys, cfg.actions, cfg.seed, cfg.batch_states, cfg.device);
    // Smoothing and threshold per episode and entity.
    let w = spec.influence.smoothing_width;
    let theta = cfg.threshold(spec) as f32;
    let mut smoothed = vec![0f32; scores.len()];
    let mut start = 0;
    while start < keys.len() {
        let mut end = start + 1;
        while end < keys.len() && keys[end].0 == keys[start].0 {
            end += 1;
        }
        for j in 0..n_ent {
            let x: Vec<f32> = (start..end).map(|r| scores[r * n_ent + j]).collect();
            for (i, s) in cai::smooth_episode(&x, w).into_iter().enumerate() {
                smoothed[(start + i) * n_ent + j] = s;
            }
        }
        start = end;
    }
    let names: Vec<String> = card.entities.iter().map(|e| e.0.clone()).collect();
    let controlled = smoothed.iter().map(|&s| s > theta).collect();
    let batch = influence_batch(schema, &names, &keys, scores, smoothed, controlled).map_err(|e| ScoreError::Config(format!("internal error: {e}")))?;
    Ok(vec![batch])
}

/// Writes one Parquet shard atomically (temporary name, then rename).
fn write_shard(path: &Path, schema: &Arc<Schema>, batches: &[RecordBatch]) -> Result<ManifestFile, TableError> {
    let tmp = path.with_file_name(format!(".{}.tmp", path.file_name().unwrap().to_string_lossy()));
    let props = crate::table::writer_properties(schema);
    let file = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
    let mut w = ArrowWriter::try_new(std::io::BufWriter::new(file), schema.clone(), Some(props)).map_err(pq_err(&tmp))?;
    let (mut rows, mut episodes, mut first, mut last) = (0u64, 0u64, None, None);
    for b in batches {
        w.write(b).map_err(pq_err(&tmp))?;
        rows += b.num_rows() as u64;
        for &e in b.column(0).as_primitive::<UInt64Type>().values().iter() {
            if last != Some(e) {
                episodes += 1;
                first.get_or_insert(e);
                last = Some(e);
            }
        }
    }
    let meta = w.close().map_err(pq_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))?;
    Ok(ManifestFile {
        path: path.file_name().unwrap().to_string_lossy().into_owned(),
        rows,
        row_groups: meta.num_row_groups() as u64,
        episodes,
        first_episode: first.unwrap_or(0),
        last_episode: last.unwrap_or(0),
        sha256: sha256_file(path)?,
    })
}

/// The contiguous range of file indices of partition `i` of `n` over `files` files.
pub fn partition_range(files: usize, i: usize, n: usize) -> std::ops::Range<usize> {
    (i * files / n)..((i + 1) * files / n)
}

fn sidecar_path(out: &Path, shard: &str) -> PathBuf {
    out.join(shard.replace(".parquet", ".json"))
}

fn read_sidecar(path: &Path) -> Option<ShardSidecar> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// Runs scoring (all partitions, or one with `cfg.partition`).
pub fn run(spec: &EnvSpec, cfg: &ScoreConfig) -> Result<(Option<Manifest>, ScoreSummary), ScoreError> {
    if cfg.actions < 2 || cfg.batch_states == 0 {
        return Err(ScoreError::Config("--actions must be at least 2 and the batch size positive".into()));
    }
    if cfg.precision == Precision::Bf16x3 && cfg.device != Device::Cpu {
        return Err(ScoreError::Config("--precision bf16x3 runs on the CPU's bf16 GEMMs; on CUDA use f32 or bf16".into()));
    }
    let started = std::time::Instant::now();
    let (model, card) = model::load(&cfg.model_dir, cfg.device)?;
    if card.env_hash != spec.content_hash() {
        return Err(ScoreError::Config(format!(
            "{}: the model was trained for env spec `{}` with a different content hash than `{}` has now; retrain it",
            cfg.model_dir.display(),
            card.env,
            spec.name
        )));
    }
    let input = Manifest::load(&cfg.data)?;
    model::check_table_spec(&input, spec, &cfg.data)?;
    let model_hash = card.hash();
    let (part_i, part_n) = cfg.partition.unwrap_or((0, 1));
    if part_n == 0 || part_i >= part_n {
        return Err(ScoreError::Config(format!("--partition {part_i}/{part_n}: expected i/n with 0 <= i < n")));
    }
    let source = format!("score:data={}:model={}:actions={}:seed={}:precision={:?}:threshold={}", cfg.data.display(), cfg.model_dir.display(), cfg.actions, cfg.seed, cfg.precision, cfg.threshold(spec));
    let schema = influence_schema(spec, &source, &model_hash);
    std::fs::create_dir_all(&cfg.out).map_err(io_err(&cfg.out))?;
    let net = ScoringNet::new(&model, cfg.precision);
    let fingerprint = |f: &ManifestFile| ShardFingerprint {
        input_file: f.path.clone(),
        input_sha256: f.sha256.clone(),
        model_hash: model_hash.clone(),
        actions: cfg.actions,
        seed: cfg.seed,
        precision: cfg.precision,
        threshold: cfg.threshold(spec),
        smoothing_width: spec.influence.smoothing_width,
    };
    let range = partition_range(input.files.len(), part_i, part_n);
    let bar = if cfg.progress { indicatif::ProgressBar::new(input.files[range.clone()].iter().map(|f| f.rows).sum()) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("score {bar:30} {pos}/{len} transitions  {per_sec}  eta {eta}").expect("template"));
    let (mut scored, mut skipped, mut transitions) = (0, 0, 0u64);
    for f in &input.files[range] {
        let shard = cfg.out.join(&f.path);
        let side = sidecar_path(&cfg.out, &f.path);
        let fp = fingerprint(f);
        if let Some(existing) = read_sidecar(&side)
            && existing.fingerprint == fp
            && shard.exists()
        {
            skipped += 1;
            bar.inc(f.rows);
            continue;
        }
        let batches = score_file(&cfg.data.join(&f.path), &net, &card, spec, cfg, &schema)?;
        let file = write_shard(&shard, &schema, &batches)?;
        let sidecar = ShardSidecar { fingerprint: fp, file };
        let tmp = side.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&sidecar).expect("serializes")).map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, &side).map_err(io_err(&side))?;
        scored += 1;
        transitions += f.rows;
        bar.inc(f.rows);
    }
    bar.finish_and_clear();

    // Write the manifest when every shard of the table is present and current.
    let mut files = Vec::new();
    for f in &input.files {
        match read_sidecar(&sidecar_path(&cfg.out, &f.path)) {
            Some(s) if s.fingerprint == fingerprint(f) && cfg.out.join(&f.path).exists() => files.push(s.file),
            _ => break,
        }
    }
    let complete = files.len() == input.files.len();
    let manifest = if complete {
        let mut stats = BTreeMap::new();
        stats.insert("model".to_string(), serde_json::json!(cfg.model_dir.display().to_string()));
        stats.insert("model_hash".to_string(), serde_json::json!(model_hash));
        stats.insert("actions".to_string(), serde_json::json!(cfg.actions));
        stats.insert("precision".to_string(), serde_json::json!(cfg.precision));
        let m = Manifest {
            table: "influence".into(),
            metadata: schema.metadata().iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
            rows: files.iter().map(|f| f.rows).sum(),
            episodes: files.iter().map(|f| f.episodes).sum(),
            files,
            stats,
        };
        let path = cfg.out.join(MANIFEST);
        let tmp = cfg.out.join(".manifest.json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&m).expect("serializes") + "\n").map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
        Some(m)
    } else {
        // An incomplete table has no manifest, even if an older one was there.
        let _ = std::fs::remove_file(cfg.out.join(MANIFEST));
        None
    };
    let seconds = started.elapsed().as_secs_f64();
    Ok((
        manifest,
        ScoreSummary {
            shards_scored: scored,
            shards_skipped: skipped,
            transitions,
            seconds,
            transitions_per_second: transitions as f64 / seconds.max(1e-9),
            complete,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-entity toy env: entity `agent` (obs 0) and `object` (obs 1), one action.
    fn toy_spec() -> EnvSpec {
        EnvSpec::from_toml(
            r#"
name = "toy"
obs_dim = 2
action_dim = 1
action_low = [-1.0]
action_high = [1.0]
[[entities]]
name = "agent"
agent = true
obs = [0, 1]
predicted = [[0, 1]]
[[entities]]
name = "object"
obs = [1, 2]
predicted = [[0, 1]]
[influence]
threshold = 0.1
smoothing_width = 1
[model]
hidden = [4]
lr = 1e-3
batch_size = 10
"#,
            "toy",
        )
        .unwrap()
    }

    /// A hand-set network: mean of `agent` = w * a (via relu(a) - relu(-a)), mean of
    /// `object` = its own state, independent of the action; all variances 1.
    fn synthetic_model(w: f32) -> (WorldModel, ModelCard) {
        let m = WorldModel::new(2, 1, &[0, 1], false, &[4], &[0.0; 3], &[1.0; 3], Device::Cpu);
        tch::no_grad(|| {
            let w1 = Tensor::from_slice(&[0.0f32, 0.0, 1.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]).view([4, 3]);
            m.hidden[0].ws.shallow_clone().copy_(&w1);
            let wm = Tensor::from_slice(&[w, -w, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).view([2, 4]);
            m.mean_head.ws.shallow_clone().copy_(&wm);
            let _ = m.var_head.ws.shallow_clone().zero_();
        });
        let card = ModelCard::untrained(&toy_spec());
        (m, card)
    }

    #[test]
    fn synthetic_model_cai_tracks_the_action_weight() {
        let spec = toy_spec();
        let obs = [0.3f32, -0.2, 0.5, 0.7];
        let keys = [(0u64, 0u32), (0, 1)];
        let mut last = -1.0f32;
        for (i, w) in [0.0f32, 0.5, 1.0, 2.0, 4.0].into_iter().enumerate() {
            let (m, card) = synthetic_model(w);
            for precision in [Precision::F32, Precision::Bf16] {
                let net = ScoringNet::new(&m, precision);
                let c = score_states(&net, &card, &spec, &obs, &keys, 64, 3, Device::Cpu);
                // The object's prediction ignores the action: no influence, in any precision.
                assert!(c[1].abs() < 1e-5 && c[3].abs() < 1e-5, "w={w}: object CAI {c:?}");
                if precision == Precision::F32 {
                    if i == 0 {
                        assert!(c[0].abs() < 1e-5, "zero weight gives zero CAI: {c:?}");
                    } else {
                        assert!(c[0] > last, "w={w}: CAI {} not above {last}", c[0]);
                    }
                    last = c[0];
                }
            }
        }
        assert!(last > 1.0, "a strong action effect gives a large CAI: {last}");
    }

    #[test]
    fn parallel_workers_give_the_single_batch_scores() {
        let spec = toy_spec();
        let (m, card) = synthetic_model(1.5);
        let net = ScoringNet::new(&m, Precision::F32);
        let mut rng = Rng::seed_from_u64(11);
        let n = 37;
        let obs: Vec<f32> = (0..n * 2).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
        let keys: Vec<(u64, u32)> = (0..n as u32).map(|t| (u64::from(t / 10), t % 10)).collect();
        let one_batch = score_states(&net, &card, &spec, &obs, &keys, 16, 5, Device::Cpu);
        let threads = tch::get_num_threads();
        for batch in [1, 4, 36, 37, 100] {
            // Several workers (batches in parallel) or one, in every batch size: the same scores.
            let (many, times) = score_many_timed(&net, &card, &spec, &obs, &keys, 16, 5, batch, Device::Cpu);
            assert_eq!(many.len(), one_batch.len());
            for (a, b) in many.iter().zip(&one_batch) {
                assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "batch {batch}: {a} vs {b}");
            }
            assert!(times.model_seconds > 0.0 && times.cai_seconds > 0.0);
            // The caller's thread count is restored after the workers ran.
            assert_eq!(tch::get_num_threads(), threads);
        }
    }

    #[test]
    fn partitions_cover_all_files_once() {
        for files in [1, 2, 5, 17] {
            for n in 1..=6 {
                let mut covered = Vec::new();
                for i in 0..n {
                    covered.extend(partition_range(files, i, n));
                }
                assert_eq!(covered, (0..files).collect::<Vec<_>>(), "{files} files, {n} partitions");
            }
        }
    }

    #[test]
    fn actions_are_seeded_per_state_and_inside_the_box() {
        let spec = EnvSpec::builtin("push2").unwrap();
        let a = state_actions(&spec, 1, 3, 7, 64);
        assert_eq!(a.len(), 64 * 4);
        assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)));
        assert_eq!(a, state_actions(&spec, 1, 3, 7, 64));
        assert_ne!(a, state_actions(&spec, 1, 3, 8, 64));
    }
}
