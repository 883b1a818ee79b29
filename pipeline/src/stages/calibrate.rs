//! Calibrating the CAI threshold theta against the simulator oracle.
//!
//! docs/METHOD.md section 3 thresholds the smoothed CAI at theta (the paper's push value is 0.05).
//! The scale of CAI depends on the trained model: a model whose predicted mean still moves a
//! little with the action for a cube out of reach gives that cube a CAI floor well above 0.05
//! and then nearly every step counts as controlled
//! and no uncontrollable windows exist to swap. Where an oracle table exists, this stage picks
//! the theta that best separates the oracle's influenced from uninfluenced object states
//! (Youden's J on the smoothed CAI of the oracle's sampled states, the quantity `score`
//! thresholds), and scoring uses it.

use crate::data::columns::column;
use crate::data::table::{Manifest, TableError, read_file, read_table};
use crate::engines::scoring::{Precision, ScoringNet, score_many};
use crate::engines::world_model::{self as model, ModelError};
use arrow::array::{Array, AsArray, BooleanArray, DictionaryArray, FixedSizeListArray, UInt32Array, UInt64Array};
use arrow::datatypes::{Float32Type, Int32Type};
use caiac_schemas::EnvSpec;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};
use std::path::Path;
use tch::Device;

/// The calibrated threshold and how well it separates the oracle's labels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub threshold: f64,
    /// True positive rate (influenced states above theta) on the oracle sample.
    pub tpr: f64,
    /// False positive rate (uninfluenced states above theta).
    pub fpr: f64,
    /// Object (state, entity) pairs used.
    pub pairs: usize,
    /// ROC AUC of the smoothed CAI on the same pairs.
    pub auc: Option<f64>,
    /// The scoring precision the threshold is for (bf16 shifts CAI; see `Precision`).
    pub precision: Precision,
}

#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("{0}")]
    Table(#[from] TableError),
    #[error("{0}")]
    Model(#[from] ModelError),
    #[error("{0}")]
    Config(String),
    /// A failure of ours (a bug or a library failure), not of the input.
    #[error("internal error: {0}")]
    Internal(String),
}

crate::blame!(CalibrateError { user: [Config], wrapped: [Table, Model] });

/// Scores the oracle's sampled states with the model (K actions, seeded like `caiac score`)
/// at `precision` and returns the Youden-optimal threshold over object entities.
#[allow(clippy::too_many_arguments)]
pub fn calibrate(
    spec: &EnvSpec,
    model_dir: &Path,
    data: &Path,
    oracle: &Path,
    actions: usize,
    seed: u64,
    precision: Precision,
    device: Device,
) -> Result<Calibration, CalibrateError> {
    if !(2..=crate::engines::cai::MAX_ACTIONS).contains(&actions) {
        return Err(CalibrateError::Config(format!(
            "--actions {actions}: expected 2 to {} (CAI compares the predictions of K sampled actions)",
            crate::engines::cai::MAX_ACTIONS
        )));
    }
    let (wm, card) = model::load(model_dir, device)?;
    // Oracle labels per (episode, t) and entity.
    let (oracle_manifest, ob) = read_table(oracle)?;
    oracle_manifest.check_table("oracle", oracle)?;
    let mut labels: HashMap<(u64, u32), Vec<(String, bool)>> = HashMap::new();
    for b in &ob {
        let ep = column::<UInt64Array>(b, "episode", oracle)?;
        let t = column::<UInt32Array>(b, "t", oracle)?;
        let ent = column::<DictionaryArray<Int32Type>>(b, "entity", oracle)?;
        let names = ent.values().as_string_opt::<i32>().ok_or_else(|| {
            CalibrateError::Config(format!(
                "{}: column `entity` does not hold names; expected an oracle table",
                oracle.display()
            ))
        })?;
        let inf = column::<BooleanArray>(b, "influenced", oracle)?;
        for r in 0..b.num_rows() {
            let name = names.value(ent.keys().value(r) as usize).to_string();
            labels.entry((ep.value(r), t.value(r))).or_default().push((name, inf.value(r)));
        }
    }
    // The smoothing window of every sampled state (docs/METHOD.md section 3, step 7): theta
    // is chosen on the same smoothed CAI that `score` thresholds, so the neighbours within the
    // episode that the moving average reads are scored too.
    let w = spec.influence.smoothing_width.max(1);
    let (back, fwd) = ((w - 1) / 2, w / 2);
    let window = |t: u32| t.saturating_sub(back as u32)..=t.saturating_add(fwd as u32);
    let wanted: HashSet<(u64, u32)> = labels.keys().flat_map(|&(e, t)| window(t).map(move |u| (e, u))).collect();
    let manifest = Manifest::load_verified(data)?;
    manifest.check_table("transitions", data)?;
    oracle_manifest.check_derived_from(oracle, "transitions", &manifest.content_hash(), data)?;
    let (mut keys, mut obs) = (Vec::new(), Vec::new());
    for path in manifest.file_paths(data) {
        let b = read_file(&path, Some(&["episode", "t", "obs"]))?;
        let ep = column::<UInt64Array>(&b, "episode", &path)?;
        let t = column::<UInt32Array>(&b, "t", &path)?;
        let o = column::<FixedSizeListArray>(&b, "obs", &path)?;
        let values = o.values().as_primitive::<Float32Type>().values();
        let d = o.value_length() as usize;
        for r in 0..b.num_rows() {
            if wanted.contains(&(ep.value(r), t.value(r))) {
                keys.push((ep.value(r), t.value(r)));
                obs.extend_from_slice(&values[(o.offset() + r) * d..(o.offset() + r + 1) * d]);
            }
        }
    }
    let row_of: HashMap<(u64, u32), usize> = keys.iter().enumerate().map(|(i, &k)| (k, i)).collect();
    if !labels.keys().any(|k| row_of.contains_key(k)) {
        return Err(CalibrateError::Config(format!(
            "{}: none of the oracle's states are in {}; run the oracle on this transitions table",
            oracle.display(),
            data.display()
        )));
    }
    let net = ScoringNet::new(&wm, precision);
    let n_ent = card.entities.len();
    let cai = score_many(&net, &card, spec, &obs, &keys, actions, seed, 256, device);
    // The moving average over the existing neighbours of (e, t), as `cai::smooth_episode`
    // computes it: summed in f64, rounded to f32.
    let smoothed = |(e, t): (u64, u32), j: usize| -> f32 {
        let rows: Vec<usize> = window(t).filter_map(|u| row_of.get(&(e, u)).copied()).collect();
        (rows.iter().map(|&r| cai[r * n_ent + j] as f64).sum::<f64>() / rows.len() as f64) as f32
    };
    let (mut scores, mut truth) = (Vec::new(), Vec::new());
    let mut sampled: Vec<&(u64, u32)> = labels.keys().filter(|k| row_of.contains_key(k)).collect();
    sampled.sort_unstable();
    for key in sampled {
        for (name, influenced) in &labels[key] {
            let Some(j) = card.entities.iter().position(|(n, _, _)| n == name) else { continue };
            if spec.entity(name).is_some_and(|e| e.agent) {
                continue;
            }
            scores.push(smoothed(*key, j));
            truth.push(*influenced);
        }
    }
    let (threshold, tpr, fpr) = crate::engines::metrics::youden_threshold(&scores, &truth).ok_or_else(|| {
        CalibrateError::Config(format!(
            "{}: the oracle sample has only one class of object labels; sample more states",
            oracle.display()
        ))
    })?;
    Ok(Calibration {
        threshold,
        tpr,
        fpr,
        pairs: scores.len(),
        auc: crate::engines::metrics::roc_auc(&scores, &truth),
        precision,
    })
}
