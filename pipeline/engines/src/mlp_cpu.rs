//! The scoring forward pass on the CPU, on the GEMMs of the MKL that libtorch's x86-64 build
//! carries (`libtorch_cpu.so` exports `sgemm_` and `cblas_gemm_bf16bf16f32`).
//!
//! Why not libtorch's ops here: the tch forward reached well under half of the f32 matmul peak
//! (`caiac bench score`; figures in docs/BENCHMARKS.md), because every op allocates and passes
//! over the whole `b*K x 256` activation (16 MiB at 256 states) separately (bias, ReLU, copies), and
//! libtorch's CPU bf16 matmul rounds its *outputs* to bf16, which is what made bf16 CAI
//! meaningless. This module instead
//! - runs the rows in tiles of [`TILE_STATES`] states, so a tile's activations stay in L2;
//! - reuses one set of activation buffers per thread (no allocation, no page faults per tile);
//! - fuses the first layer's action part (`W_a a`, A multiply-adds per unit), its state part
//!   (once per state), bias and ReLU into one pass, and bias + ReLU into one pass after each
//!   GEMM;
//! - in [`Precision::Bf16`], feeds the hidden layers' GEMMs bf16 inputs with f32 accumulation
//!   and f32 outputs (AMX where the CPU has it); in [`Precision::Bf16x3`], splits each f32 activation
//!   and weight into a bf16 high part and a bf16 remainder and computes
//!   `A W = A_hi W_hi + A_lo W_hi + A_hi W_lo` as one GEMM over a three times longer inner
//!   dimension, which keeps about 16 mantissa bits. The first layer, the heads, the residual
//!   and the variance transform stay in f32 in every precision.
//!
//! Computes exactly the network of [`crate::world_model::WorldModel`]: `h_1 = relu(W_s s' + b_1 +
//! W_a a')` on standardized inputs, `h_{i+1} = relu(W_i h_i + b_i)`, `mu = s_D + W_mu h + b_mu`
//! (residual) and `v = clamp(softplus(W_v h + b_v + c) + 1e-8, 1e-8, 200)`.

use crate::scoring::Precision;
use crate::world_model::{self as model, WorldModel};
use std::cell::RefCell;
use std::os::raw::{c_char, c_int};

/// States per row tile: `16 x K=64 = 1024` rows, 1 MiB of f32 activations per buffer.
pub const TILE_STATES: usize = 16;

unsafe extern "C" {
    /// Fortran BLAS `sgemm` (column-major), as MKL exports it.
    fn sgemm_(
        transa: *const c_char,
        transb: *const c_char,
        m: *const c_int,
        n: *const c_int,
        k: *const c_int,
        alpha: *const f32,
        a: *const f32,
        lda: *const c_int,
        b: *const f32,
        ldb: *const c_int,
        beta: *const f32,
        c: *mut f32,
        ldc: *const c_int,
    );
    /// MKL's `C = alpha op(A) op(B) + beta C` with bf16 `A`, `B` and f32 `C`.
    fn cblas_gemm_bf16bf16f32(
        layout: c_int,
        transa: c_int,
        transb: c_int,
        m: c_int,
        n: c_int,
        k: c_int,
        alpha: f32,
        a: *const u16,
        lda: c_int,
        b: *const u16,
        ldb: c_int,
        beta: f32,
        c: *mut f32,
        ldc: c_int,
    );
}

const CBLAS_ROW_MAJOR: c_int = 101;
const CBLAS_NO_TRANS: c_int = 111;
const CBLAS_TRANS: c_int = 112;

/// `c (m x n) = a (m x k) w^T` for row-major `a` and a row-major `n x k` weight `w` (the layout
/// of a linear layer's weight).
fn gemm_f32(a: &[f32], w: &[f32], c: &mut [f32], m: usize, n: usize, k: usize) {
    assert!(a.len() >= m * k && w.len() >= n * k && c.len() >= m * n);
    let (mi, ni, ki) = dims(m, n, k);
    let (one, zero) = (1f32, 0f32);
    // Row-major c^T = w a^T in column-major terms: sgemm('T', 'N', n, m, k, w, a).
    // SAFETY: the slices hold the dimensions passed (asserted above); MKL reads a and w and
    // writes only the m x n block of c.
    unsafe {
        sgemm_(
            c"T".as_ptr(),
            c"N".as_ptr(),
            &ni,
            &mi,
            &ki,
            &one,
            w.as_ptr(),
            &ki,
            a.as_ptr(),
            &ki,
            &zero,
            c.as_mut_ptr(),
            &ni,
        )
    }
}

/// [`gemm_f32`] with bf16 `a` and `w` (f32 accumulation and output).
fn gemm_bf16(a: &[u16], w: &[u16], c: &mut [f32], m: usize, n: usize, k: usize) {
    assert!(a.len() >= m * k && w.len() >= n * k && c.len() >= m * n);
    let (mi, ni, ki) = dims(m, n, k);
    // SAFETY: as in gemm_f32.
    unsafe {
        cblas_gemm_bf16bf16f32(
            CBLAS_ROW_MAJOR,
            CBLAS_NO_TRANS,
            CBLAS_TRANS,
            mi,
            ni,
            ki,
            1.0,
            a.as_ptr(),
            ki,
            w.as_ptr(),
            ki,
            0.0,
            c.as_mut_ptr(),
            ni,
        )
    }
}

/// GEMM dimensions as BLAS integers (32-bit: a tile is far smaller).
fn dims(m: usize, n: usize, k: usize) -> (c_int, c_int, c_int) {
    let int = |x: usize| c_int::try_from(x).expect("GEMM dimension fits a 32-bit BLAS integer");
    (int(m), int(n), int(k))
}

/// f32 to bf16, rounding to nearest even (finite inputs; values beyond bf16's range round to
/// infinity; wrapping, so a NaN gives some bf16 value instead of an overflow panic).
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let u = x.to_bits();
    (u.wrapping_add(0x7fff + ((u >> 16) & 1)) >> 16) as u16
}

/// bf16 to f32 (exact).
#[inline(always)]
pub fn bf16_value(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// One hidden layer after the first: weights `n x k` row-major in f32 (f32 precision) or as
/// the GEMM's bf16 operand (the bf16 precisions).
struct Layer {
    w: Vec<f32>,
    /// Bf16: `w_hi` (`n x k`); Bf16x3: `[w_hi | w_hi | w_lo]` per row (`n x 3k`).
    w16: Vec<u16>,
    b: Vec<f32>,
    n: usize,
    k: usize,
}

/// The world model's weights, copied out of libtorch for [`CpuMlp::forward`].
pub struct CpuMlp {
    obs_dim: usize,
    action_dim: usize,
    hidden0: usize,
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    /// First layer: state part `H x O`, action part transposed `A x H`, bias `H`.
    w_state: Vec<f32>,
    w_action_t: Vec<f32>,
    b1: Vec<f32>,
    rest: Vec<Layer>,
    /// Both heads stacked: rows `0..out` mean, `out..2 out` variance; `2 out x H`.
    heads_w: Vec<f32>,
    heads_b: Vec<f32>,
    out: usize,
    /// Observation index of each output for the residual mean.
    residual: Option<Vec<usize>>,
    precision: Precision,
}

fn to_vec(t: &tch::Tensor) -> Vec<f32> {
    Vec::try_from(&t.detach().to_device(tch::Device::Cpu).to_kind(tch::Kind::Float).contiguous().flatten(0, -1))
        .expect("f32 tensor")
}

/// Per-thread buffers of [`CpuMlp::forward`], grown once and reused.
#[derive(Default)]
struct Scratch {
    s_std: Vec<f32>,
    h_s: Vec<f32>,
    act: Vec<f32>,
    gemm: Vec<f32>,
    act16: Vec<u16>,
    heads: Vec<f32>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

impl CpuMlp {
    /// Copies the weights of `model` (on any device) for CPU scoring at `precision`.
    pub fn new(model: &WorldModel, precision: Precision) -> Self {
        let (o, a) = (model.obs_dim, model.action_dim);
        let first = &model.hidden[0];
        let w1 = to_vec(&first.ws);
        let h0 = first.ws.size()[0] as usize;
        let row = o + a;
        let mut w_state = Vec::with_capacity(h0 * o);
        let mut w_action_t = vec![0f32; a * h0];
        for u in 0..h0 {
            w_state.extend_from_slice(&w1[u * row..u * row + o]);
            for j in 0..a {
                w_action_t[j * h0 + u] = w1[u * row + o + j];
            }
        }
        let rest = model.hidden[1..]
            .iter()
            .map(|l| {
                let w = to_vec(&l.ws);
                let (n, k) = (l.ws.size()[0] as usize, l.ws.size()[1] as usize);
                let w16 = match precision {
                    Precision::F32 => Vec::new(),
                    Precision::Bf16 => w.iter().map(|&x| bf16_bits(x)).collect(),
                    Precision::Bf16x3 => {
                        let mut v = Vec::with_capacity(3 * n * k);
                        for r in w.chunks(k) {
                            let hi: Vec<u16> = r.iter().map(|&x| bf16_bits(x)).collect();
                            v.extend_from_slice(&hi);
                            v.extend_from_slice(&hi);
                            v.extend(r.iter().zip(&hi).map(|(&x, &h)| bf16_bits(x - bf16_value(h))));
                        }
                        v
                    }
                };
                // The f32 weights only where the GEMM reads them.
                let w = if precision == Precision::F32 { w } else { Vec::new() };
                Layer { w, w16, b: to_vec(l.bs.as_ref().expect("bias")), n, k }
            })
            .collect();
        // The mean head with its target standardization folded in.
        let (mean_w, mean_b) = model.mean_head_weights();
        let mut heads_w = to_vec(&mean_w);
        heads_w.extend(to_vec(&model.var_head.ws));
        let mut heads_b = to_vec(&mean_b);
        heads_b.extend(to_vec(model.var_head.bs.as_ref().expect("bias")));
        let residual = model.residual.then(|| {
            Vec::<i64>::try_from(&model.predicted.to_device(tch::Device::Cpu))
                .expect("indices")
                .into_iter()
                .map(|i| i as usize)
                .collect()
        });
        CpuMlp {
            obs_dim: o,
            action_dim: a,
            hidden0: h0,
            mean: to_vec(&model.input_mean),
            inv_std: to_vec(&model.input_std).iter().map(|s| 1.0 / s).collect(),
            w_state,
            w_action_t,
            b1: to_vec(first.bs.as_ref().expect("bias")),
            rest,
            heads_w,
            heads_b,
            out: model.mean_head.ws.size()[0] as usize,
            residual,
            precision,
        }
    }

    /// Number of predicted dims (`out`).
    pub fn out(&self) -> usize {
        self.out
    }

    /// Means and variances for `b` states (`obs`, `b x O`) times `k` actions each (`actions`,
    /// `b*k x A`, state-major): `(mu, v)`, each `b*k x out` row-major.
    pub fn forward(&self, obs: &[f32], actions: &[f32], k: usize) -> (Vec<f32>, Vec<f32>) {
        let (o, a_dim) = (self.obs_dim, self.action_dim);
        let b = obs.len() / o;
        assert_eq!(actions.len(), b * k * a_dim, "actions must be b*k x A");
        let out = self.out;
        let mut mu = vec![0f32; b * k * out];
        let mut v = vec![0f32; b * k * out];
        SCRATCH.with(|sc| {
            let sc = &mut *sc.borrow_mut();
            for s0 in (0..b).step_by(TILE_STATES) {
                let ns = TILE_STATES.min(b - s0);
                let rows = ns * k;
                let r0 = s0 * k;
                self.tile(
                    sc,
                    &obs[s0 * o..(s0 + ns) * o],
                    &actions[r0 * a_dim..(r0 + rows) * a_dim],
                    k,
                    &mut mu[r0 * out..(r0 + rows) * out],
                    &mut v[r0 * out..(r0 + rows) * out],
                );
            }
        });
        (mu, v)
    }

    /// One row tile: `ns` states, `ns * k` rows.
    fn tile(&self, sc: &mut Scratch, obs: &[f32], actions: &[f32], k: usize, mu: &mut [f32], v: &mut [f32]) {
        let (o, a_dim, h0, out) = (self.obs_dim, self.action_dim, self.hidden0, self.out);
        let ns = obs.len() / o;
        let rows = ns * k;
        // Standardized state; first layer's state part once per state: h_s = W_s s' (+ b_1 below).
        sc.s_std.clear();
        sc.s_std.extend(
            obs.chunks(o).flat_map(|s| {
                s.iter().zip(&self.mean[..o]).zip(&self.inv_std[..o]).map(|((&x, &m), &is)| (x - m) * is)
            }),
        );
        sc.h_s.resize(ns * h0, 0.0);
        gemm_f32(&sc.s_std, &self.w_state, &mut sc.h_s, ns, h0, o);
        // First layer's action part, bias and ReLU, fused: h_1 = relu(h_s + W_a a').
        sc.act.resize(rows * h0.max(self.rest.iter().map(|l| l.n).max().unwrap_or(0)), 0.0);
        let (a_mean, a_inv) = (&self.mean[o..o + a_dim], &self.inv_std[o..o + a_dim]);
        for r in 0..rows {
            let hs = &sc.h_s[(r / k) * h0..(r / k + 1) * h0];
            let dst = &mut sc.act[r * h0..(r + 1) * h0];
            for ((d, &h), &bias) in dst.iter_mut().zip(hs).zip(&self.b1) {
                *d = h + bias;
            }
            for j in 0..a_dim {
                let aj = (actions[r * a_dim + j] - a_mean[j]) * a_inv[j];
                let wj = &self.w_action_t[j * h0..(j + 1) * h0];
                for (d, &w) in dst.iter_mut().zip(wj) {
                    *d += aj * w;
                }
            }
            for d in dst.iter_mut() {
                *d = d.max(0.0);
            }
        }
        // Hidden layers: GEMM, then bias + ReLU in one pass.
        let mut width = h0;
        for layer in &self.rest {
            assert_eq!(layer.k, width, "layer input width");
            let n = layer.n;
            sc.gemm.resize(rows * n, 0.0);
            match self.precision {
                Precision::F32 => gemm_f32(&sc.act, &layer.w, &mut sc.gemm, rows, n, width),
                Precision::Bf16 => {
                    sc.act16.clear();
                    sc.act16.extend(sc.act[..rows * width].iter().map(|&x| bf16_bits(x)));
                    gemm_bf16(&sc.act16, &layer.w16, &mut sc.gemm, rows, n, width);
                }
                Precision::Bf16x3 => {
                    // Each row as [hi | lo | hi] against the weights' [hi | hi | lo].
                    sc.act16.resize(rows * 3 * width, 0);
                    for (src, dst) in sc.act[..rows * width].chunks(width).zip(sc.act16.chunks_mut(3 * width)) {
                        let (hi, rest) = dst.split_at_mut(width);
                        let (lo, hi2) = rest.split_at_mut(width);
                        for (((&x, h), l), h2) in src.iter().zip(hi.iter_mut()).zip(lo.iter_mut()).zip(hi2.iter_mut()) {
                            let xh = bf16_bits(x);
                            *h = xh;
                            *h2 = xh;
                            *l = bf16_bits(x - bf16_value(xh));
                        }
                    }
                    gemm_bf16(&sc.act16, &layer.w16, &mut sc.gemm, rows, n, 3 * width);
                }
            }
            for (src, dst) in sc.gemm[..rows * n].chunks(n).zip(sc.act.chunks_mut(n)) {
                for ((&x, &bias), d) in src.iter().zip(&layer.b).zip(dst.iter_mut()) {
                    *d = (x + bias).max(0.0);
                }
            }
            width = n;
        }
        // Heads in f32: [mu_head | var_head] = W h + b.
        sc.heads.resize(rows * 2 * out, 0.0);
        gemm_f32(&sc.act, &self.heads_w, &mut sc.heads, rows, 2 * out, width);
        let offset = model::variance_offset() as f32;
        for r in 0..rows {
            let hr = &sc.heads[r * 2 * out..(r + 1) * 2 * out];
            let s = &obs[(r / k) * o..(r / k + 1) * o];
            for d in 0..out {
                let m = hr[d] + self.heads_b[d];
                mu[r * out + d] = match &self.residual {
                    Some(idx) => s[idx[d]] + m,
                    None => m,
                };
                v[r * out + d] = variance(hr[out + d] + self.heads_b[out + d] + offset);
            }
        }
    }
}

/// `clamp(softplus(z) + 1e-8, 1e-8, 200)` with `z` already offset, as [`model::variance`]
/// (libtorch's softplus: `z` itself above 20).
#[inline]
fn variance(z: f32) -> f32 {
    let sp = if z > 20.0 { z } else { z.exp().ln_1p() };
    (sp + model::VAR_MIN as f32).clamp(model::VAR_MIN as f32, model::VAR_MAX as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Tensor};

    fn random_model() -> WorldModel {
        let (o, a) = (9, 3);
        let mut rng = crate::rng::Rng::seed_from_u64(7);
        let mean: Vec<f32> = (0..o + a).map(|_| rng.uniform(-0.5, 0.5) as f32).collect();
        let std: Vec<f32> = (0..o + a).map(|_| rng.uniform(0.5, 2.0) as f32).collect();
        // A target standardization of the mean head too, so the test sees it folded in.
        let m = WorldModel::new(o, a, &[0, 1, 2, 5, 6], true, &[64, 48, 32], &mean, &std, Device::Cpu)
            .with_output_scale(&[0.1, -0.2, 0.0, 0.3, 0.05], &[0.01, 2.0, 0.5, 1e-3, 1.0]);
        // Non-zero biases, so the test sees them.
        tch::no_grad(|| {
            for l in m.hidden.iter().chain([&m.mean_head, &m.var_head]) {
                let b = l.bs.as_ref().unwrap();
                let mut b = b.shallow_clone();
                b.copy_(&(Tensor::randn(b.size(), (tch::Kind::Float, Device::Cpu)) * 0.3));
            }
        });
        m
    }

    #[test]
    fn f32_forward_matches_libtorch() {
        let m = random_model();
        let (b, k) = (37, 5); // 37 states: more than two tiles, the last one partial
        let mut rng = crate::rng::Rng::seed_from_u64(8);
        let obs: Vec<f32> = (0..b * 9).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
        let act: Vec<f32> = (0..b * k * 3).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
        let (mu_ref, v_ref) = tch::no_grad(|| {
            let s = Tensor::from_slice(&obs).view([b as i64, 9]);
            let a = Tensor::from_slice(&act).view([(b * k) as i64, 3]);
            let s_rep = s.unsqueeze(1).expand([b as i64, k as i64, 9], false).reshape([(b * k) as i64, 9]);
            m.forward_std(&m.standardize(&Tensor::cat(&[s_rep, a], 1)))
        });
        let mu_ref: Vec<f32> = Vec::try_from(&mu_ref.flatten(0, -1)).unwrap();
        let v_ref: Vec<f32> = Vec::try_from(&v_ref.flatten(0, -1)).unwrap();
        for precision in [Precision::F32, Precision::Bf16x3, Precision::Bf16] {
            let net = CpuMlp::new(&m, precision);
            let (mu, v) = net.forward(&obs, &act, k);
            // f32: rounding only; bf16x3 keeps ~16 mantissa bits; bf16 ~8.
            let tol = match precision {
                Precision::F32 => 1e-5,
                Precision::Bf16x3 => 1e-4,
                Precision::Bf16 => 3e-2,
            };
            let worst = |x: &[f32], y: &[f32]| {
                x.iter().zip(y).map(|(p, q)| (p - q).abs() / q.abs().max(1.0)).fold(0f32, f32::max)
            };
            assert!(worst(&mu, &mu_ref) < tol, "{precision:?} mu off by {}", worst(&mu, &mu_ref));
            assert!(worst(&v, &v_ref) < tol, "{precision:?} v off by {}", worst(&v, &v_ref));
        }
    }

    #[test]
    fn bf16_rounding_is_to_nearest_even() {
        assert_eq!(bf16_value(bf16_bits(1.0)), 1.0);
        // 1 + 2^-8 lies halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1.0).
        assert_eq!(bf16_value(bf16_bits(1.0 + 1.0 / 256.0)), 1.0);
        assert_eq!(bf16_value(bf16_bits(1.0 + 3.0 / 256.0)), 1.0 + 4.0 / 256.0);
        let x = 0.123_456_79f32;
        let hi = bf16_value(bf16_bits(x));
        let lo = bf16_value(bf16_bits(x - hi));
        assert!(((hi + lo) - x).abs() < x * 2f32.powi(-16));
    }
}
