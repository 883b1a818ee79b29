//! The causal action influence estimator (docs/METHOD.md section 3), on model outputs.
//!
//! For a state `s` and entity `j`, `C_j(s) = I(S'_j ; A | S = s)`. Given the world model's
//! Gaussians `N_k = N(mu_k, diag v_k)` over the entity's predicted dims for `K` actions
//! `a_1..a_K` drawn uniformly from the action box (step 1-2), the mutual information is the
//! mean KL of each component to the mixture `(1/K) sum_l N_l`, which has no closed form; it is
//! approximated two ways and averaged:
//!
//! 3. pairwise KL `KL(N_k || N_l) = 1/2 sum_d [(v_kd + (mu_ld - mu_kd)^2) / v_ld + ln v_ld - ln v_kd - 1]`;
//! 4. variational: `KLvar_k = ln K - ln sum_l exp(-KL(N_k || N_l))`;
//! 5. product: `ln z_kl = -1/2 sum_d [ln 2pi + ln(v_kd + v_ld) + (mu_kd - mu_ld)^2 / (v_kd + v_ld)]`,
//!    `H_k = 1/2 sum_d [1 + ln 2pi + ln v_kd]`, `KLprod_k = max(0, ln K - H_k - logsumexp_l ln z_kl)`;
//! 6. `KLhat_k = (KLvar_k + KLprod_k) / 2` and `C_j(s) = (1/K) sum_k KLhat_k`.
//!
//! The `l = k` term is part of the mixture. [`cai`] computes all of it in one pass over the
//! `K x K` pairs, keeping only a `K x 16` block of values at a time (no `K x K x D`
//! temporaries), with log-sum-exp in f32 and the final average in f64.
//!
//! [`smooth_episode`] and the threshold (steps 7-8) turn scores into `controlled` flags.

const LN_2PI: f32 = 1.837_877_1; // ln(2 pi)
/// ln 2 split for the `exp` and `ln` polynomials (Cephes): `LN2_HI` has few mantissa bits,
/// so `n * LN2_HI` is exact for the integer exponents `n` they see.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// `KL(N_k || N_l)` for diagonal Gaussians given as (mean, variance) slices.
pub fn kl_diag(mu_k: &[f32], v_k: &[f32], mu_l: &[f32], v_l: &[f32]) -> f32 {
    let mut s = 0.0f32;
    for d in 0..mu_k.len() {
        let diff = mu_l[d] - mu_k[d];
        s += (v_k[d] + diff * diff) / v_l[d] + v_l[d].ln() - v_k[d].ln() - 1.0;
    }
    0.5 * s
}

/// `ln z_kl = ln integral N_k N_l`, the Gaussian product integral.
pub fn ln_product_integral(mu_k: &[f32], v_k: &[f32], mu_l: &[f32], v_l: &[f32]) -> f32 {
    let mut s = 0.0f32;
    for d in 0..mu_k.len() {
        let sum = v_k[d] + v_l[d];
        let diff = mu_k[d] - mu_l[d];
        s += LN_2PI + sum.ln() + diff * diff / sum;
    }
    -0.5 * s
}

/// Entropy of a diagonal Gaussian: `H = 1/2 sum_d [1 + ln 2pi + ln v_d]`.
pub fn entropy_diag(v: &[f32]) -> f32 {
    0.5 * v.iter().map(|&x| 1.0 + LN_2PI + x.ln()).sum::<f32>()
}

/// `ln sum_i exp(x_i)`, stable.
pub fn logsumexp(x: &[f32]) -> f32 {
    let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if m == f32::NEG_INFINITY {
        return m;
    }
    m + x.iter().map(|&v| (v - m).exp()).sum::<f32>().ln()
}

/// Reusable buffers for [`cai_parts_with`]: the components transposed to dim-major order
/// (`D x K`: scaled mean, scaled variance, its inverse and log) and one row (`b = 1..K`) each of
/// `-KL(N_a || N_b)` and `ln z_ab` for [`LANES`] rows `a` (`K x LANES`). Only `O(K D)` floats
/// per state.
#[derive(Debug, Default, Clone)]
pub struct CaiScratch {
    mu_t: Vec<f32>,
    v_t: Vec<f32>,
    inv_t: Vec<f32>,
    ln_v_t: Vec<f32>,
    ln_z: Vec<f32>,
    neg_kl: Vec<f32>,
}

/// The estimator works on the components scaled by `x -> x * 2^5` (means) and `v -> v * 2^10`
/// (variances). Powers of two scale exactly, and every quantity it returns is invariant: the
/// KL and `(mu_a - mu_b)^2 / (v_a + v_b)` are ratios, and the `ln 2^10` per dim that the scaled
/// `ln z_ab` loses, `H_a` gains. The point is the range of the variance sums: from
/// `2e-8 * 2^10` to `400 * 2^10`, the product of up to [`PRODUCT_DIMS`] of them stays inside
/// f32's normal range, so `sum_d ln(v_ad + v_bd)` takes one `ln` per [`PRODUCT_DIMS`] dims.
const MEAN_SCALE: f32 = 32.0;
const VAR_SCALE: f32 = 1024.0;
/// Dims per f32 product of scaled variance sums (see [`MEAN_SCALE`]):
/// `(2e-8 * 2^10)^6 = 7e-29` and `(400 * 2^10)^6 = 5e33`.
pub const PRODUCT_DIMS: usize = 6;

/// The most actions `K` per state that score, calibrate and the oracle accept: far above the
/// method's 64, below where the per-batch buffers exhaust memory.
pub const MAX_ACTIONS: usize = 4096;

/// CAI of one entity in one state: `mu` and `v` are `K x D` row-major (component `k`, dim `d`).
/// Returns `(C, mean KLvar, mean KLprod)`. Variances must lie in the model's range
/// `[1e-8, 200]` (see [`MEAN_SCALE`]: outside it the f32 product of variance sums can leave
/// f32's normal range).
pub fn cai_parts(mu: &[f32], v: &[f32], k: usize, d: usize) -> (f64, f64, f64) {
    cai_parts_with(&mut CaiScratch::default(), mu, v, k, d)
}

/// [`cai_parts`] with caller-provided buffers (no allocation once they have grown).
///
/// On dim-major copies of the components, [`LANES`] rows `a` at a time, one per SIMD lane (see
/// [`cai_kernel`]): every pair's KL and both `ln z` terms are accumulated in registers in one
/// pass over the dims, so the compiler vectorizes it. `sum_d ln(v_kd + v_ld)` is taken as one `ln` of the f32
/// product of [`PRODUCT_DIMS`] scaled sums (see [`MEAN_SCALE`]) instead of one `ln` per dim. The
/// `exp` of the log-sum-exps and every `ln` are branch-free polynomials ([`exp_nonpositive`],
/// [`ln_f32`]) so that they vectorize too; reductions keep a fixed lane order ([`LANES`]).
///
/// The same code is compiled for AVX-512 and AVX2 and picked at run time when the CPU has
/// them (the baseline x86-64 target only has SSE2). No step depends on the instruction set
/// (no fused multiply-adds, fixed summation order), so every path gives bit-identical results.
pub fn cai_parts_with(sc: &mut CaiScratch, mu: &[f32], v: &[f32], k: usize, d: usize) -> (f64, f64, f64) {
    assert_eq!(mu.len(), k * d, "mu must be K x D");
    assert_eq!(v.len(), k * d, "v must be K x D");
    debug_assert!(v.iter().all(|x| (0.99e-8..=200.0).contains(x)), "variances outside [1e-8, 200]");
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512() {
            // SAFETY: the CPU has the features the function is compiled for (checked above).
            return unsafe { cai_kernel_avx512(sc, mu, v, k, d) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: as above.
            return unsafe { cai_kernel_avx2(sc, mu, v, k, d) };
        }
    }
    cai_kernel(sc, mu, v, k, d)
}

/// Whether the CPU has the features [`cai_kernel_avx512`] is compiled for.
#[cfg(target_arch = "x86_64")]
fn has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512dq")
        && std::arch::is_x86_feature_detected!("avx512vl")
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2")]
unsafe fn cai_kernel_avx512(sc: &mut CaiScratch, mu: &[f32], v: &[f32], k: usize, d: usize) -> (f64, f64, f64) {
    cai_kernel(sc, mu, v, k, d)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn cai_kernel_avx2(sc: &mut CaiScratch, mu: &[f32], v: &[f32], k: usize, d: usize) -> (f64, f64, f64) {
    cai_kernel(sc, mu, v, k, d)
}

/// The estimator of steps 3-6, instantiated per instruction set by [`cai_parts_with`].
///
/// The rows `a` run in blocks of [`LANES`], one row per SIMD lane: for each `b`, a pass over
/// the dims accumulates `KL(N_a || N_b)` and `ln z_ab` of the block's rows in registers and
/// stores them as row `b` of a `K x LANES` buffer; the log-sum-exps over `b` then run down the
/// buffer's columns, lane by lane, with no horizontal reductions. `K` is padded to a multiple
/// of [`LANES`] with copies of component 0, whose rows are computed and never summed.
#[inline(always)]
fn cai_kernel(sc: &mut CaiScratch, mu: &[f32], v: &[f32], k: usize, d: usize) -> (f64, f64, f64) {
    let ln_k = (k as f32).ln();
    let kp = k.div_ceil(LANES) * LANES;
    for buf in [&mut sc.mu_t, &mut sc.v_t, &mut sc.inv_t, &mut sc.ln_v_t] {
        buf.clear();
        buf.resize(kp * d, 0.0);
    }
    for c in 0..kp {
        let src = if c < k { c } else { 0 };
        for j in 0..d {
            sc.mu_t[j * kp + c] = mu[src * d + j] * MEAN_SCALE;
            sc.v_t[j * kp + c] = v[src * d + j] * VAR_SCALE;
        }
    }
    for (inv, &x) in sc.inv_t.iter_mut().zip(&sc.v_t) {
        *inv = 1.0 / x;
    }
    for (l, &x) in sc.ln_v_t.iter_mut().zip(&sc.v_t) {
        *l = ln_f32(x);
    }
    sc.ln_z.resize(k * LANES, 0.0);
    sc.neg_kl.resize(k * LANES, 0.0);
    let d_f = d as f32;
    let block = |x: &[f32], o: usize| -> [f32; LANES] { x[o..o + LANES].try_into().expect("a block of LANES") };
    let (mut sum_hat, mut sum_var, mut sum_prod) = (0f64, 0f64, 0f64);
    for a0 in (0..kp).step_by(LANES) {
        let mut ln_v_a = [0f32; LANES];
        for j in 0..d {
            let l = block(&sc.ln_v_t, j * kp + a0);
            for i in 0..LANES {
                ln_v_a[i] += l[i];
            }
        }
        for b in 0..k {
            let (mut kl, mut z, mut ln_sum) = ([0f32; LANES], [0f32; LANES], [0f32; LANES]);
            for g in (0..d).step_by(PRODUCT_DIMS) {
                let mut prod = [1f32; LANES];
                for j in g..(g + PRODUCT_DIMS).min(d) {
                    let o = j * kp;
                    let (mu_a, v_a) = (block(&sc.mu_t, o + a0), block(&sc.v_t, o + a0));
                    let (mu_b, v_b, inv_b, lnv_b) = (sc.mu_t[o + b], sc.v_t[o + b], sc.inv_t[o + b], sc.ln_v_t[o + b]);
                    for i in 0..LANES {
                        let diff = mu_b - mu_a[i];
                        let sq = diff * diff;
                        // 3. KL(N_a || N_b) summand, less the `- ln v_ad - 1` taken once per row:
                        //    (v_ad + (mu_bd - mu_ad)^2) / v_bd + ln v_bd
                        kl[i] += (v_a[i] + sq) * inv_b + lnv_b;
                        // 5. ln z_ab summands: ln(v_ad + v_bd) (as a product) and (mu_ad - mu_bd)^2 / (v_ad + v_bd)
                        let sum = v_a[i] + v_b;
                        prod[i] *= sum;
                        z[i] += sq / sum;
                    }
                }
                for i in 0..LANES {
                    ln_sum[i] += ln_f32(prod[i]);
                }
            }
            let row = b * LANES;
            for i in 0..LANES {
                sc.neg_kl[row + i] = -0.5 * (kl[i] - (ln_v_a[i] + d_f));
                sc.ln_z[row + i] = -0.5 * (d_f * LN_2PI + ln_sum[i] + z[i]);
            }
        }
        let lse_kl = logsumexp_columns(&sc.neg_kl);
        let lse_z = logsumexp_columns(&sc.ln_z);
        for i in 0..LANES.min(k.saturating_sub(a0)) {
            // 4. variational approximation
            let kl_var = ln_k - lse_kl[i];
            // 5. product approximation, clamped at 0; H_a = 1/2 sum_d [1 + ln 2pi + ln v_ad]
            let h_a = 0.5 * (d_f * (1.0 + LN_2PI) + ln_v_a[i]);
            let kl_prod = (ln_k - h_a - lse_z[i]).max(0.0);
            // 6. average of the two
            sum_hat += 0.5 * (kl_var as f64 + kl_prod as f64);
            sum_var += kl_var as f64;
            sum_prod += kl_prod as f64;
        }
    }
    let kf = k as f64;
    (sum_hat / kf, sum_var / kf, sum_prod / kf)
}

/// Per lane, `ln sum_r exp(x[r][lane])` over the rows of a row-major `rows x LANES` block of
/// finite values: a pass for the maxima, one for the sums, all lanes at once.
#[inline(always)]
fn logsumexp_columns(x: &[f32]) -> [f32; LANES] {
    let mut m = [f32::NEG_INFINITY; LANES];
    for r in x.chunks_exact(LANES) {
        for i in 0..LANES {
            m[i] = if r[i] > m[i] { r[i] } else { m[i] };
        }
    }
    let mut s = [0f32; LANES];
    for r in x.chunks_exact(LANES) {
        for i in 0..LANES {
            s[i] += exp_nonpositive(r[i] - m[i]);
        }
    }
    // s >= 1: the maximum contributes e^0.
    std::array::from_fn(|i| m[i] + ln_f32(s[i]))
}

/// Rows `a` per block of the estimator, one per SIMD lane (16 f32 lanes of AVX-512; AVX2 and
/// SSE2 run each block as several narrower vectors, in the same order, to the same bits).
pub const LANES: usize = 16;

/// `e^x` for `x <= 0` in f32 (Cephes `expf`: `x = n ln 2 + r`, a degree-6 polynomial for `e^r`,
/// relative error about 1e-7), without branches so loops over it vectorize. Arguments below
/// -87 give about 1.6e-38 instead of smaller numbers (they vanish next to the `e^0 = 1` term
/// that every log-sum-exp here contains).
#[inline(always)]
// Not `clamp`: these two compares keep the loop vectorized and pass NaN through unchanged.
#[allow(clippy::manual_clamp)]
pub fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // Round to nearest by the 1.5 * 2^23 trick (no SSE4.1 `round` on the baseline target).
    const ROUND: f32 = 12_582_912.0;
    let x = if x < -87.0 {
        -87.0
    } else if x > 0.0 {
        0.0
    } else {
        x
    };
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    // n as an integer, read from the mantissa of `shifted` (integer ops only: Rust's saturating
    // `f32 as i32` does not vectorize and made this loop scalar).
    let n_int = (shifted.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_2e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5e-1;
    let y = p * r * r + r + 1.0;
    // (wrapping: no overflow check, which would keep debug builds from vectorizing this)
    y * f32::from_bits((n_int.wrapping_add(127) as u32) << 23)
}

/// `ln x` for a positive, finite, normal f32 (exponent and mantissa split, Cephes `logf`
/// polynomial on the mantissa in [sqrt(1/2), sqrt(2))), without branches so loops over it
/// vectorize.
#[inline(always)]
pub fn ln_f32(x: f32) -> f32 {
    const SQRT_HALF_BITS: u32 = 0x3f35_04f3; // sqrt(1/2)
    let bits = x.to_bits();
    // Shift the exponent so that the mantissa lands in [sqrt(1/2), sqrt(2)).
    let shifted = bits.wrapping_sub(SQRT_HALF_BITS);
    let e = ((shifted as i32) >> 23) as f32;
    let m = f32::from_bits(bits.wrapping_sub(shifted & 0xff80_0000));
    let f = m - 1.0;
    let z = f * f;
    let mut p = 7.037_683_6e-2f32;
    p = p * f - 1.151_461e-1;
    p = p * f + 1.167_699_9e-1;
    p = p * f - 1.242_014_1e-1;
    p = p * f + 1.424_932_3e-1;
    p = p * f - 1.666_805_8e-1;
    p = p * f + 2.000_071_5e-1;
    p = p * f - 2.499_999_4e-1;
    p = p * f + 3.333_333e-1;
    let ln_m = f + (p * f * z + e * LN2_LO - 0.5 * z);
    ln_m + e * LN2_HI
}

/// `C_j(s)`: the CAI of one entity in one state (see [`cai_parts`]).
pub fn cai(mu: &[f32], v: &[f32], k: usize, d: usize) -> f64 {
    cai_parts(mu, v, k, d).0
}

/// Step 7: moving average of width `w` over one episode's scores: the window of step `t` is
/// `t - (w-1)/2 ..= t + w/2` clipped to the episode; edges average only existing neighbours.
pub fn smooth_episode(x: &[f32], w: usize) -> Vec<f32> {
    let n = x.len();
    let (back, fwd) = ((w.max(1) - 1) / 2, w.max(1) / 2);
    let mut prefix = vec![0f64; n + 1];
    for i in 0..n {
        prefix[i + 1] = prefix[i] + x[i] as f64;
    }
    (0..n)
        .map(|t| {
            let lo = t.saturating_sub(back);
            let hi = (t + fwd).min(n - 1);
            ((prefix[hi + 1] - prefix[lo]) / (hi + 1 - lo) as f64) as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_gaussians_have_zero_kl_and_zero_cai() {
        let mu = [0.3f32, -1.0];
        let v = [0.5f32, 2.0];
        assert!(kl_diag(&mu, &v, &mu, &v).abs() < 1e-7);
        // K identical components: the mixture equals each component, so C = 0.
        let k = 8;
        let mus: Vec<f32> = (0..k).flat_map(|_| mu).collect();
        let vs: Vec<f32> = (0..k).flat_map(|_| v).collect();
        let (c, var, prod) = cai_parts(&mus, &vs, k, 2);
        assert!(var.abs() < 1e-6, "{var}");
        // The product approximation gives -H - ln z_kk = (D/2)(ln 2 - 1) < 0, clamped to 0.
        assert_eq!(prod, 0.0);
        assert!(c.abs() < 1e-6, "{c}");
    }

    #[test]
    fn kl_matches_a_hand_computed_case() {
        // 1-D: KL(N(0,1) || N(1,2)) = 1/2 [(1 + 1)/2 + ln 2 - 0 - 1] = 1/2 ln 2
        let got = kl_diag(&[0.0], &[1.0], &[1.0], &[2.0]);
        assert!((got as f64 - 0.5 * 2f64.ln()).abs() < 1e-6, "{got}");
        // KL is not symmetric: KL(N(1,2) || N(0,1)) = 1/2 [(2 + 1)/1 + 0 - ln 2 - 1]
        let rev = kl_diag(&[1.0], &[2.0], &[0.0], &[1.0]);
        assert!((rev as f64 - 0.5 * (2.0 - 2f64.ln())).abs() < 1e-6, "{rev}");
        // ...but ln z is symmetric.
        let a = ln_product_integral(&[0.0], &[1.0], &[1.0], &[2.0]);
        let b = ln_product_integral(&[1.0], &[2.0], &[0.0], &[1.0]);
        assert_eq!(a, b);
        // ln z_kl = ln N(mu_k; mu_l, v_k + v_l) = -1/2 [ln 2pi + ln 3 + 1/3]
        let want = -0.5 * ((2.0 * std::f64::consts::PI).ln() + 3f64.ln() + 1.0 / 3.0);
        assert!((a as f64 - want).abs() < 1e-6);
    }

    #[test]
    fn two_component_mixture_by_hand() {
        // Two 1-D components N(-m, 1), N(m, 1): KL_12 = KL_21 = 2 m^2.
        let m = 1.5f32;
        let mu = [-m, m];
        let v = [1.0f32, 1.0];
        let kl12 = 2.0 * (m as f64).powi(2);
        let var_k = 2f64.ln() - (1.0 + (-kl12).exp()).ln(); // ln K - ln(e^0 + e^-KL)
        // product: ln z_kk = -1/2 (ln 2pi + ln 2), ln z_kl = -1/2 (ln 2pi + ln 2 + (2m)^2 / 2)
        let ln2pi = (2.0 * std::f64::consts::PI).ln();
        let zkk = -0.5 * (ln2pi + 2f64.ln());
        let zkl = -0.5 * (ln2pi + 2f64.ln() + (2.0 * m as f64).powi(2) / 2.0);
        let lse = (zkk.exp() + zkl.exp()).ln();
        let h = 0.5 * (1.0 + ln2pi);
        let prod_k = (2f64.ln() - h - lse).max(0.0);
        let (c, var, prod) = cai_parts(&mu, &v, 2, 1);
        assert!((var - var_k).abs() < 1e-5, "{var} vs {var_k}");
        assert!((prod - prod_k).abs() < 1e-5, "{prod} vs {prod_k}");
        assert!((c - 0.5 * (var_k + prod_k)).abs() < 1e-5);
        // Mutual information of an equal mixture is at most ln K.
        assert!(var <= 2f64.ln() + 1e-6 && var >= 0.0);
    }

    #[test]
    fn cai_grows_with_the_spread_of_the_means() {
        let k = 16;
        let mut last = -1.0;
        for step in 0..6 {
            let spread = step as f32 * 0.5;
            let mu: Vec<f32> = (0..k).flat_map(|i| [spread * (i as f32 / k as f32 - 0.5), 0.1]).collect();
            let v = vec![0.2f32; 2 * k];
            let c = cai(&mu, &v, k, 2);
            assert!(c > last, "step {step}: {c} <= {last}");
            assert!(c >= 0.0);
            last = c;
        }
        // Bounded by ln K (up to the product approximation's slack).
        assert!(last < (k as f64).ln() + 1.0);
    }

    #[test]
    fn fused_kernel_matches_the_pairwise_definitions() {
        // Random components: compare with kl_diag / ln_product_integral / entropy_diag, also at
        // the variance floor and cap with more dims than one f32 product of sums takes.
        for (d, v_lo, v_hi, spread) in
            [(3, 0.05, 2.0, 1.0), (13, 1e-8, 3e-8, 1e-4), (13, 150.0, 200.0, 30.0), (7, 1e-8, 200.0, 1.0)]
        {
            fused_kernel_case(37, d, v_lo, v_hi, spread);
        }
    }

    fn fused_kernel_case(k: usize, d: usize, v_lo: f64, v_hi: f64, spread: f64) {
        let mut rng = crate::rng::Rng::seed_from_u64(4);
        let mu: Vec<f32> = (0..k * d).map(|_| rng.uniform(-spread, spread) as f32).collect();
        let v: Vec<f32> = (0..k * d).map(|_| rng.uniform(v_lo, v_hi) as f32).collect();
        let row = |x: &[f32], i: usize| x[i * d..(i + 1) * d].to_vec();
        let (mut var, mut prod) = (0f64, 0f64);
        for a in 0..k {
            let neg: Vec<f32> =
                (0..k).map(|b| -kl_diag(&row(&mu, a), &row(&v, a), &row(&mu, b), &row(&v, b))).collect();
            let z: Vec<f32> =
                (0..k).map(|b| ln_product_integral(&row(&mu, a), &row(&v, a), &row(&mu, b), &row(&v, b))).collect();
            var += ((k as f32).ln() - logsumexp(&neg)) as f64;
            prod += ((k as f32).ln() - entropy_diag(&row(&v, a)) - logsumexp(&z)).max(0.0) as f64;
        }
        let (c, v2, p2) = cai_parts(&mu, &v, k, d);
        let tol = |x: f64| 1e-5 * x.abs().max(1.0);
        assert!((v2 - var / k as f64).abs() < tol(v2), "d={d} v in [{v_lo}, {v_hi}]: {v2} vs {}", var / k as f64);
        assert!((p2 - prod / k as f64).abs() < tol(p2), "d={d} v in [{v_lo}, {v_hi}]: {p2} vs {}", prod / k as f64);
        assert!((c - 0.5 * (var + prod) / k as f64).abs() < tol(c));
    }

    #[test]
    fn polynomial_exp_and_ln_are_f32_accurate() {
        let mut x = -90.0f32;
        while x <= 0.0 {
            let (got, want) = (exp_nonpositive(x) as f64, (x as f64).exp());
            if x >= -87.0 {
                assert!((got - want).abs() <= 3e-7 * want, "exp({x}) = {got}, want {want}");
            } else {
                assert!(got < 2e-38, "exp({x}) = {got}");
            }
            x += 0.0137;
        }
        assert_eq!(exp_nonpositive(0.0), 1.0);
        // Every normal f32 scale, and around 1.
        let mut rng = crate::rng::Rng::seed_from_u64(9);
        for _ in 0..20_000 {
            let p = 10f64.powf(rng.uniform(-37.5, 38.3)) as f32;
            let want = (p as f64).ln();
            let got = ln_f32(p) as f64;
            assert!((got - want).abs() <= 2e-7 * want.abs().max(1.0), "ln({p}) = {got}, want {want}");
        }
        for p in [1.0f32, 0.999_999, 1.000_001, std::f32::consts::SQRT_2, 0.5f32.sqrt(), 2.0, 0.5, 1e-8, 200.0] {
            assert!((ln_f32(p) as f64 - (p as f64).ln()).abs() < 2e-7 * (p as f64).ln().abs().max(1.0), "ln({p})");
        }
    }

    #[test]
    fn every_instruction_set_gives_the_same_bits() {
        // K = 64 (no padding) and K = 37 (a padded last block of rows)
        for k in [64, 37] {
            same_bits_on_every_instruction_set(k, 13);
        }
    }

    fn same_bits_on_every_instruction_set(k: usize, d: usize) {
        let mut rng = crate::rng::Rng::seed_from_u64(5);
        let mu: Vec<f32> = (0..k * d).map(|_| 0.5 + rng.uniform(-1e-3, 1e-3) as f32).collect();
        let v: Vec<f32> = (0..k * d).map(|_| 10f64.powf(rng.uniform(-8.0, 0.0)) as f32).collect();
        let mut sc = CaiScratch::default();
        let portable = cai_kernel(&mut sc, &mu, &v, k, d);
        assert_eq!(cai_parts(&mu, &v, k, d), portable);
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: feature checked.
                assert_eq!(unsafe { cai_kernel_avx2(&mut sc, &mu, &v, k, d) }, portable);
            }
            if has_avx512() {
                // SAFETY: features checked.
                assert_eq!(unsafe { cai_kernel_avx512(&mut sc, &mu, &v, k, d) }, portable);
            }
        }
    }

    #[test]
    fn logsumexp_is_stable() {
        assert!((logsumexp(&[1000.0, 1000.0]) - (1000.0 + 2f32.ln())).abs() < 1e-3);
        assert!((logsumexp(&[-1000.0, -1000.0]) - (-1000.0 + 2f32.ln())).abs() < 1e-3);
    }

    #[test]
    fn smoothing_stays_inside_the_episode() {
        let x = [3.0f32, 0.0, 0.0, 6.0];
        // w = 3: edges average two values, the middle three.
        assert_eq!(smooth_episode(&x, 3), vec![1.5, 1.0, 2.0, 3.0]);
        assert_eq!(smooth_episode(&x, 1), x.to_vec());
        // w = 4: window t-1 ..= t+2
        assert_eq!(smooth_episode(&x, 4), vec![1.0, 2.25, 2.0, 3.0]);
        assert_eq!(smooth_episode(&[5.0], 10), vec![5.0]);
    }
}
