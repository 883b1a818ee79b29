//! Measures of the pipeline's outputs: ROC AUC of CAI scores against the simulator oracle.

use crate::data::columns::{column, dictionary_names, primitive};
use crate::data::table::{TableError, read_table};
use arrow::array::BooleanArray;
use arrow::datatypes::{Float32Type, UInt32Type, UInt64Type};
use serde::Serialize;
use std::collections::HashMap;
use std::path::Path;

/// Area under the ROC curve of `scores` for binary `labels` (ties count one half), by the
/// rank-sum formula. `None` when one class is empty.
pub fn roc_auc(scores: &[f32], labels: &[bool]) -> Option<f64> {
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    let (pos, neg) = (labels.iter().filter(|&&l| l).count(), labels.iter().filter(|&&l| !l).count());
    if pos == 0 || neg == 0 {
        return None;
    }
    // Average ranks over ties.
    let mut rank_sum_pos = 0f64;
    let mut i = 0;
    while i < idx.len() {
        let mut j = i + 1;
        while j < idx.len() && scores[idx[j]] == scores[idx[i]] {
            j += 1;
        }
        let avg_rank = (i + j + 1) as f64 / 2.0; // ranks are 1-based
        rank_sum_pos += idx[i..j].iter().filter(|&&k| labels[k]).count() as f64 * avg_rank;
        i = j;
    }
    Some((rank_sum_pos - (pos * (pos + 1)) as f64 / 2.0) / (pos as f64 * neg as f64))
}

/// ROC curve points (false positive rate, true positive rate), thresholds descending.
pub fn roc_curve(scores: &[f32], labels: &[bool]) -> Vec<(f64, f64)> {
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let pos = labels.iter().filter(|&&l| l).count().max(1) as f64;
    let neg = labels.iter().filter(|&&l| !l).count().max(1) as f64;
    let (mut tp, mut fp) = (0f64, 0f64);
    let mut points = vec![(0.0, 0.0)];
    for (n, &k) in idx.iter().enumerate() {
        if labels[k] {
            tp += 1.0
        } else {
            fp += 1.0
        }
        if n + 1 == idx.len() || scores[idx[n + 1]] != scores[k] {
            points.push((fp / neg, tp / pos));
        }
    }
    points
}

/// The threshold that maximizes Youden's J = TPR - FPR when `score > threshold` predicts the
/// label: the midpoint between the two neighbouring distinct scores where J peaks. Returns
/// `(threshold, tpr, fpr)`, or `None` when one class is empty.
pub fn youden_threshold(scores: &[f32], labels: &[bool]) -> Option<(f64, f64, f64)> {
    let pos = labels.iter().filter(|&&l| l).count();
    let neg = labels.len() - pos;
    if pos == 0 || neg == 0 {
        return None;
    }
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    // Start above every score: nothing predicted positive.
    let mut best = (scores[idx[0]] as f64 + 1.0, 0.0, 0.0, 0.0);
    let (mut tp, mut fp) = (0usize, 0usize);
    for (n, &k) in idx.iter().enumerate() {
        if labels[k] {
            tp += 1
        } else {
            fp += 1
        }
        let last_of_tie = n + 1 == idx.len() || scores[idx[n + 1]] != scores[k];
        if last_of_tie {
            let (tpr, fpr) = (tp as f64 / pos as f64, fp as f64 / neg as f64);
            if tpr - fpr > best.3 {
                let below = idx.get(n + 1).map_or(scores[k] as f64 - 1.0, |&b| scores[b] as f64);
                best = ((scores[k] as f64 + below) / 2.0, tpr, fpr, tpr - fpr);
            }
        }
    }
    Some((best.0, best.1, best.2))
}

/// CAI scores joined with oracle labels.
#[derive(Debug, Clone, Serialize)]
pub struct InfluenceEvaluation {
    /// AUC over all object entities' (state, entity) pairs.
    pub auc_objects: Option<f64>,
    /// AUC of the same scores against the paper's ground truth, "the gripper within
    /// [`PROXIMITY`] m of the object" (`None` for oracle tables without `distance`).
    pub auc_proximity: Option<f64>,
    pub per_entity: Vec<(String, Option<f64>, usize)>,
    pub pairs: usize,
    #[serde(skip)]
    pub scores: Vec<f32>,
    #[serde(skip)]
    pub labels: Vec<bool>,
}

/// The paper's proximity ground truth on push: the gripper within 7 cm of the object.
pub const PROXIMITY: f32 = 0.07;

/// Joins the influence table with the oracle table on (episode, t, entity) and computes ROC
/// AUC of the raw CAI against `influenced`, for object entities (the agent is always
/// influenced, so it has one class only).
pub fn evaluate_influence(influence: &Path, oracle: &Path, agent: &str) -> Result<InfluenceEvaluation, TableError> {
    evaluate_influence_score(influence, oracle, agent, InfluenceScore::Cai)
}

/// Which column of an influence table [`evaluate_influence_score`] ranks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InfluenceScore {
    /// `cai`: CAI, or a mask-scored table's `M[action, j]` (CoDA-action's score).
    Cai,
    /// CoDA's judgment, from a mask-scored table's `component`: 1 when the entity's component
    /// holds the action token (this bit), else 0.
    ActionComponent(u64),
}

/// [`evaluate_influence`] of the chosen score.
pub fn evaluate_influence_score(
    influence: &Path,
    oracle: &Path,
    agent: &str,
    which: InfluenceScore,
) -> Result<InfluenceEvaluation, TableError> {
    let (oracle_manifest, ob) = read_table(oracle)?;
    oracle_manifest.check_table("oracle", oracle)?;
    let mut label: HashMap<(u64, u32, String), (bool, Option<bool>)> = HashMap::new();
    for b in &ob {
        let ep = primitive::<UInt64Type>(b, "episode", oracle)?;
        let t = primitive::<UInt32Type>(b, "t", oracle)?;
        let inf = column::<BooleanArray>(b, "influenced", oracle)?;
        let near = if b.column_by_name("distance").is_some() {
            Some(primitive::<Float32Type>(b, "distance", oracle)?)
        } else {
            None
        };
        for (r, name) in dictionary_names(b, "entity", oracle)?.into_iter().enumerate() {
            label.insert((ep.value(r), t.value(r), name), (inf.value(r), near.map(|d| d.value(r) < PROXIMITY)));
        }
    }
    let (influence_manifest, ib) = read_table(influence)?;
    influence_manifest.check_table("influence", influence)?;
    // Both must come from one transitions table, or the join matches rows by accident.
    let oracle_data = oracle_manifest.derived_from("transitions").unwrap_or("(not recorded)").to_string();
    influence_manifest.check_derived_from(influence, "transitions", &oracle_data, oracle)?;
    let mut per: HashMap<String, (Vec<f32>, Vec<bool>)> = HashMap::new();
    let (mut scores, mut labels, mut near) = (Vec::new(), Vec::new(), Vec::new());
    for b in &ib {
        let ep = primitive::<UInt64Type>(b, "episode", influence)?;
        let t = primitive::<UInt32Type>(b, "t", influence)?;
        let score: Vec<f32> = match which {
            InfluenceScore::Cai => primitive::<Float32Type>(b, "cai", influence)?.values().to_vec(),
            InfluenceScore::ActionComponent(bit) => {
                let c = primitive::<arrow::datatypes::UInt64Type>(b, "component", influence)?;
                c.values().iter().map(|&m| if m & bit != 0 { 1.0 } else { 0.0 }).collect()
            }
        };
        for (r, name) in dictionary_names(b, "entity", influence)?.into_iter().enumerate() {
            if let Some(&(l, close)) = label.get(&(ep.value(r), t.value(r), name.clone())) {
                let e = per.entry(name.clone()).or_default();
                e.0.push(score[r]);
                e.1.push(l);
                if name != agent {
                    scores.push(score[r]);
                    labels.push(l);
                    near.push(close);
                }
            }
        }
    }
    let mut per_entity: Vec<(String, Option<f64>, usize)> =
        per.iter().map(|(n, (s, l))| (n.clone(), roc_auc(s, l), s.len())).collect();
    per_entity.sort_by(|a, b| a.0.cmp(&b.0));
    let near: Option<Vec<bool>> = near.into_iter().collect();
    let auc_proximity = near.and_then(|n| roc_auc(&scores, &n));
    Ok(InfluenceEvaluation {
        auc_objects: roc_auc(&scores, &labels),
        auc_proximity,
        per_entity,
        pairs: scores.len(),
        scores,
        labels,
    })
}

/// Quantile by linear interpolation between order statistics (NaN for no values).
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let pos = q * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

/// The 95% percentile-bootstrap confidence interval of the mean of `values` (e.g. one success
/// rate per seed): `resamples` draws of `values.len()` values with replacement, seeded; the
/// 2.5th and 97.5th percentiles of their means. One value gives a zero-width interval.
pub fn bootstrap_mean_ci(values: &[f64], resamples: usize, seed: u64) -> Option<(f64, f64)> {
    if values.is_empty() {
        return None;
    }
    let mut rng = crate::rng::Rng::seed_from_u64(seed);
    let n = values.len();
    let mut means: Vec<f64> = (0..resamples.max(1))
        .map(|_| (0..n).map(|_| values[rng.below(n as u64) as usize]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    Some((quantile(&means, 0.025), quantile(&means, 0.975)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auc_of_perfect_random_and_inverted_scores() {
        let labels = [false, false, true, true];
        assert_eq!(roc_auc(&[0.1, 0.2, 0.8, 0.9], &labels), Some(1.0));
        assert_eq!(roc_auc(&[0.9, 0.8, 0.2, 0.1], &labels), Some(0.0));
        assert_eq!(roc_auc(&[0.5; 4], &labels), Some(0.5));
        // One positive ranked between the negatives.
        assert_eq!(roc_auc(&[0.1, 0.3, 0.2, 0.9], &labels), Some(0.75));
        assert_eq!(roc_auc(&[0.1, 0.2], &[true, true]), None);
    }

    #[test]
    fn youden_threshold_separates_separable_scores() {
        let labels = [false, false, true, true];
        let (theta, tpr, fpr) = youden_threshold(&[0.1, 0.2, 0.8, 0.9], &labels).unwrap();
        assert!((theta - 0.5).abs() < 1e-6, "{theta}");
        assert_eq!((tpr, fpr), (1.0, 0.0));
        // Overlapping classes: the best cut keeps both positives above it and one negative.
        let (theta, tpr, fpr) =
            youden_threshold(&[0.1, 0.7, 0.6, 0.9, 0.05], &[false, false, true, true, false]).unwrap();
        assert!(theta > 0.1 && theta < 0.6, "{theta}");
        assert_eq!(tpr, 1.0);
        assert!((fpr - 1.0 / 3.0).abs() < 1e-9);
        assert!(youden_threshold(&[0.1], &[true]).is_none());
    }

    #[test]
    fn roc_curve_runs_from_origin_to_one() {
        let c = roc_curve(&[0.1, 0.4, 0.35, 0.8], &[false, false, true, true]);
        assert_eq!(c.first(), Some(&(0.0, 0.0)));
        assert_eq!(c.last(), Some(&(1.0, 1.0)));
        assert!(c.windows(2).all(|w| w[0].0 <= w[1].0 && w[0].1 <= w[1].1));
    }

    #[test]
    fn bootstrap_interval_brackets_the_mean_and_collapses_for_equal_values() {
        let (lo, hi) = bootstrap_mean_ci(&[0.2, 0.4, 0.6], 2000, 0).unwrap();
        assert!((0.2..0.4).contains(&lo) && hi > 0.4 && hi <= 0.6, "({lo}, {hi})");
        assert_eq!(bootstrap_mean_ci(&[0.5, 0.5], 100, 0), Some((0.5, 0.5)));
        assert_eq!(bootstrap_mean_ci(&[], 100, 0), None);
    }
}
