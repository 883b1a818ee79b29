//! The scoring forward pass: the world model run on K seeded uniform actions per state, and
//! the CAI estimator ([`super::cai`]) over its outputs (docs/METHOD.md section 3, steps 1-6).
//! Shared by the `score` and `calibrate` stages and the benchmarks.

use super::cai;
use super::mlp_cpu::CpuMlp;
use super::world_model::{self as model, ModelCard, WorldModel};
use crate::rng::Rng;
use caiac_schemas::EnvSpec;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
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
/// bf16 is the fastest and keeps the ranking but shifts CAI upwards, so a threshold calibrated
/// on f32 scores does not carry over; bf16x3 keeps f32's AUC (speeds and AUCs per precision are
/// in docs/BENCHMARKS.md). IEEE f16 is not offered: without AMX-FP16, libtorch's f16 matmul is
/// slower than f32 (docs/BENCHMARKS.md).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    /// Hidden layers' GEMMs on bf16 inputs and weights (AMX where the CPU has it), accumulating and
    /// returning f32. bf16's 8-bit mantissa adds noise that differs between the K actions and
    /// reads as influence: the ranking survives, the scale does not.
    Bf16,
    /// Hidden layers' GEMMs in three bf16 products: each f32 activation and weight split into a
    /// bf16 high part and a bf16 remainder, `A W = A_hi W_hi + A_lo W_hi + A_hi W_lo` with f32
    /// accumulation (about 16 mantissa bits instead of f32's 24, at bf16's AMX rate). Needs a
    /// CPU with AMX or AVX-512 BF16 to be faster than f32.
    Bf16x3,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::Bf16x3 => "bf16x3",
        })
    }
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
        if model.input_mean.device() == Device::Cpu {
            ScoringNet::Cpu(Arc::new(CpuMlp::new(model, precision)))
        } else {
            ScoringNet::Torch(TorchNet::new(model, precision))
        }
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
        let conv =
            |l: &tch::nn::Linear| (l.ws.detach().to_kind(kind), l.bs.as_ref().expect("bias").detach().to_kind(kind));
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
            mu += s_d.unsqueeze(1).expand([b, k, d], false).reshape([b * k, d]);
        }
        let v = model::variance(&both.narrow(1, self.out, self.out));
        (mu, v)
    }
}

/// K uniform actions for the state `(episode, t)`, row-major `K x A`.
pub fn state_actions(spec: &EnvSpec, seed: u64, episode: u64, t: u32, k: usize) -> Vec<f32> {
    let mut rng = Rng::for_episode(seed ^ 0x6361_6920, (episode << 24) | t as u64);
    (0..k)
        .flat_map(|_| {
            (0..spec.action_dim)
                .map(|a| rng.uniform(spec.action_low[a], spec.action_high[a]) as f32)
                .collect::<Vec<_>>()
        })
        .collect()
}

/// CAI of every entity for a run of states, as one batch: returns `states x entities`
/// (row-major). The estimator runs in parallel over states (rayon); see [`score_many`] for
/// the CPU path that runs whole batches in parallel instead.
pub fn score_states(
    net: &ScoringNet,
    card: &ModelCard,
    spec: &EnvSpec,
    obs: &[f32],
    keys: &[(u64, u32)],
    k: usize,
    seed: u64,
    device: Device,
) -> Vec<f32> {
    let (mu, v) = model_outputs(net, spec, obs, keys, k, seed, device);
    cai_of_outputs(card, &mu, &v, keys.len(), k, true)
}

/// Steps 1-2 for a batch of states: the K seeded actions per state and the model's means and
/// variances, `(b*k) x out` row-major each, copied to the CPU.
pub fn model_outputs(
    net: &ScoringNet,
    spec: &EnvSpec,
    obs: &[f32],
    keys: &[(u64, u32)],
    k: usize,
    seed: u64,
    device: Device,
) -> (Vec<f32>, Vec<f32>) {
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
    let state =
        |scratch: &mut StateScratch, (s, row): (usize, &mut [f32])| scratch.cai_of_state(card, mu, v, s, k, row);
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
/// its batch's forward passes single-threaded and then its estimator. On push2 (2 cores) this
/// beat running each forward pass on MKL's (OpenMP) threads and the estimator on
/// rayon's: between the two, libgomp's threads keep spinning (GOMP_SPINCOUNT) and take the
/// cores from the estimator. On CUDA the batches run one after another (the forward passes on
/// the GPU, the estimator on rayon). Results do not depend on the number of workers, up to
/// the rounding differences of MKL's GEMM kernels for different row counts (about 1e-6).
pub fn score_many(
    net: &ScoringNet,
    card: &ModelCard,
    spec: &EnvSpec,
    obs: &[f32],
    keys: &[(u64, u32)],
    k: usize,
    seed: u64,
    batch_states: usize,
    device: Device,
) -> Vec<f32> {
    score_many_timed(net, card, spec, obs, keys, k, seed, batch_states, device).0
}

/// [`score_many`], also returning where the time went.
pub fn score_many_timed(
    net: &ScoringNet,
    card: &ModelCard,
    spec: &EnvSpec,
    obs: &[f32],
    keys: &[(u64, u32)],
    k: usize,
    seed: u64,
    batch_states: usize,
    device: Device,
) -> (Vec<f32>, ScoreTimes) {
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
