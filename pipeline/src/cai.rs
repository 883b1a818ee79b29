//! The causal action influence estimator (METHOD.md section 3), on model outputs.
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
//! `K x K` pairs, keeping only one row of `K` values at a time (no `K x K x D` temporaries),
//! with log-sum-exp in f32 and the final average in f64.
//!
//! [`smooth_episode`] and the threshold (steps 7-8) turn scores into `controlled` flags.

const LN_2PI: f32 = 1.837_877_1; // ln(2 pi)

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
/// (`D x K`: mean, variance, `1/v`, `ln v`), one row of `ln z` products and quadratic terms,
/// the symmetric `K x K` matrix of `ln z`, and one row of `-KL`. Only `O(K^2)` floats per state.
#[derive(Debug, Default, Clone)]
pub struct CaiScratch {
    mu_t: Vec<f32>,
    v_t: Vec<f32>,
    inv_t: Vec<f32>,
    ln_v_t: Vec<f32>,
    prod: Vec<f64>,
    quad: Vec<f32>,
    ln_z: Vec<f32>,
    neg_kl: Vec<f32>,
}

/// CAI of one entity in one state: `mu` and `v` are `K x D` row-major (component `k`, dim `d`).
/// Returns `(C, mean KLvar, mean KLprod)`.
pub fn cai_parts(mu: &[f32], v: &[f32], k: usize, d: usize) -> (f64, f64, f64) {
    cai_parts_with(&mut CaiScratch::default(), mu, v, k, d)
}

/// [`cai_parts`] with caller-provided buffers (no allocation once they have grown).
///
/// Inner loops run over the K components of a row with dims outermost, on dim-major copies,
/// so the compiler vectorizes them; `sum_d ln(v_kd + v_ld)` is taken as one `ln` of the f64
/// product over dims (variances lie in [1e-8, 200], so the product of up to dozens of dims
/// stays in f64 range) instead of one `ln` per dim.
pub fn cai_parts_with(sc: &mut CaiScratch, mu: &[f32], v: &[f32], k: usize, d: usize) -> (f64, f64, f64) {
    debug_assert_eq!(mu.len(), k * d);
    debug_assert_eq!(v.len(), k * d);
    let ln_k = (k as f32).ln();
    let transpose = |src: &[f32], dst: &mut Vec<f32>, f: &dyn Fn(f32) -> f32| {
        dst.clear();
        dst.resize(k * d, 0.0);
        for c in 0..k {
            for j in 0..d {
                dst[j * k + c] = f(src[c * d + j]);
            }
        }
    };
    transpose(mu, &mut sc.mu_t, &|x| x);
    transpose(v, &mut sc.v_t, &|x| x);
    transpose(v, &mut sc.inv_t, &|x| 1.0 / x);
    transpose(v, &mut sc.ln_v_t, &|x| x.ln());
    sc.ln_z.resize(k * k, 0.0);
    sc.neg_kl.resize(k, 0.0);
    sc.prod.resize(k, 1.0);
    sc.quad.resize(k, 0.0);
    let d_ln2pi = d as f32 * LN_2PI;
    // 5. ln z_ab = -1/2 [D ln 2pi + sum_d ln(v_ad + v_bd) + sum_d (mu_ad - mu_bd)^2 / (v_ad + v_bd)],
    //    symmetric in (a, b): fill the upper triangle row by row and mirror it.
    for a in 0..k {
        let (prod, quad) = (&mut sc.prod[a..k], &mut sc.quad[a..k]);
        prod.fill(1.0);
        quad.fill(0.0);
        for j in 0..d {
            let (mu_a, v_a) = (sc.mu_t[j * k + a], sc.v_t[j * k + a]);
            let (mu_row, v_row) = (&sc.mu_t[j * k + a..(j + 1) * k], &sc.v_t[j * k + a..(j + 1) * k]);
            for ((p, q), (&mb, &vb)) in prod.iter_mut().zip(quad.iter_mut()).zip(mu_row.iter().zip(v_row)) {
                let sum = v_a + vb;
                let diff = mu_a - mb;
                *p *= sum as f64;
                *q += diff * diff / sum;
            }
        }
        for (i, b) in (a..k).enumerate() {
            let z = -0.5 * (d_ln2pi + sc.prod[a + i].ln() as f32 + sc.quad[a + i]);
            sc.ln_z[a * k + b] = z;
            sc.ln_z[b * k + a] = z;
        }
    }
    let (mut sum_hat, mut sum_var, mut sum_prod) = (0f64, 0f64, 0f64);
    for a in 0..k {
        // 3. -KL(N_a || N_b) = -1/2 sum_d [(v_ad + (mu_bd - mu_ad)^2) / v_bd + ln v_bd - ln v_ad - 1]
        sc.neg_kl.fill(0.0);
        let mut h_a = 0.0f32;
        for j in 0..d {
            let (mu_a, v_a, lnv_a) = (sc.mu_t[j * k + a], sc.v_t[j * k + a], sc.ln_v_t[j * k + a]);
            h_a += 1.0 + LN_2PI + lnv_a;
            let rows = (&sc.mu_t[j * k..(j + 1) * k], &sc.inv_t[j * k..(j + 1) * k], &sc.ln_v_t[j * k..(j + 1) * k]);
            for (acc, ((&mb, &ib), &lb)) in sc.neg_kl.iter_mut().zip(rows.0.iter().zip(rows.1).zip(rows.2)) {
                let diff = mb - mu_a;
                *acc += (v_a + diff * diff) * ib + lb - lnv_a - 1.0;
            }
        }
        for x in sc.neg_kl.iter_mut() {
            *x *= -0.5;
        }
        // 4. variational approximation
        let kl_var = ln_k - logsumexp(&sc.neg_kl);
        // 5. product approximation, clamped at 0; H_a = 1/2 sum_d [1 + ln 2pi + ln v_ad]
        let kl_prod = (ln_k - 0.5 * h_a - logsumexp(&sc.ln_z[a * k..(a + 1) * k])).max(0.0);
        // 6. average of the two
        sum_hat += 0.5 * (kl_var as f64 + kl_prod as f64);
        sum_var += kl_var as f64;
        sum_prod += kl_prod as f64;
    }
    let kf = k as f64;
    (sum_hat / kf, sum_var / kf, sum_prod / kf)
}

/// `C_j(s)`: the CAI of one entity in one state (see [`cai_parts`]).
pub fn cai(mu: &[f32], v: &[f32], k: usize, d: usize) -> f64 {
    cai_parts(mu, v, k, d).0
}

/// 7. Moving average of width `w` over one episode's scores: the window of step `t` is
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
        // Random components: compare with kl_diag / ln_product_integral / entropy_diag.
        let (k, d) = (7, 3);
        let mut rng = crate::sim::Rng::seed_from_u64(4);
        let mu: Vec<f32> = (0..k * d).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
        let v: Vec<f32> = (0..k * d).map(|_| rng.uniform(0.05, 2.0) as f32).collect();
        let row = |x: &[f32], i: usize| x[i * d..(i + 1) * d].to_vec();
        let (mut var, mut prod) = (0f64, 0f64);
        for a in 0..k {
            let neg: Vec<f32> = (0..k).map(|b| -kl_diag(&row(&mu, a), &row(&v, a), &row(&mu, b), &row(&v, b))).collect();
            let z: Vec<f32> = (0..k).map(|b| ln_product_integral(&row(&mu, a), &row(&v, a), &row(&mu, b), &row(&v, b))).collect();
            var += ((k as f32).ln() - logsumexp(&neg)) as f64;
            prod += ((k as f32).ln() - entropy_diag(&row(&v, a)) - logsumexp(&z)).max(0.0) as f64;
        }
        let (c, v2, p2) = cai_parts(&mu, &v, k, d);
        assert!((v2 - var / k as f64).abs() < 1e-5, "{v2} vs {}", var / k as f64);
        assert!((p2 - prod / k as f64).abs() < 1e-5, "{p2} vs {}", prod / k as f64);
        assert!((c - 0.5 * (var + prod) / k as f64).abs() < 1e-5);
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
