//! Calibrating the CAI threshold theta against the simulator oracle.
//!
//! METHOD.md section 3 thresholds the smoothed CAI at theta (the paper's push value is 0.05).
//! The scale of CAI depends on the trained model: a model whose predicted mean still moves a
//! little with the action for a cube out of reach gives that cube a CAI floor well above 0.05
//! (measured: about 0.2 on the demo model), and then nearly every step counts as controlled
//! and no uncontrollable windows exist to swap. Where an oracle table exists, this stage picks
//! the theta that best separates the oracle's influenced from uninfluenced object states
//! (Youden's J on the raw CAI of the oracle's sampled states), and scoring uses it.

use crate::model::{self, ModelError};
use crate::score::{Precision, ScoringNet, score_many};
use crate::table::{Manifest, TableError, read_file, read_table};
use arrow::array::{AsArray, Array};
use arrow::datatypes::{Float32Type, Int32Type, UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use serde::Serialize;
use std::collections::HashMap;
use std::path::Path;
use tch::Device;

/// The calibrated threshold and how well it separates the oracle's labels.
#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    pub threshold: f64,
    /// True positive rate (influenced states above theta) on the oracle sample.
    pub tpr: f64,
    /// False positive rate (uninfluenced states above theta).
    pub fpr: f64,
    /// Object (state, entity) pairs used.
    pub pairs: usize,
    /// ROC AUC of the raw CAI on the same pairs.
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
}

/// Scores the oracle's sampled states with the model (K actions, seeded like `caiac score`)
/// at `precision` and returns the Youden-optimal threshold over object entities.
#[allow(clippy::too_many_arguments)]
pub fn calibrate(spec: &EnvSpec, model_dir: &Path, data: &Path, oracle: &Path, actions: usize, seed: u64, precision: Precision, device: Device) -> Result<Calibration, CalibrateError> {
    let (wm, card) = model::load(model_dir, device)?;
    // Oracle labels per (episode, t) and entity.
    let (_, ob) = read_table(oracle)?;
    let mut labels: HashMap<(u64, u32), Vec<(String, bool)>> = HashMap::new();
    for b in &ob {
        let ep = b.column_by_name("episode").ok_or_else(|| CalibrateError::Config(format!("{}: no `episode` column; expected an oracle table", oracle.display())))?.as_primitive::<UInt64Type>();
        let t = b.column_by_name("t").unwrap().as_primitive::<UInt32Type>();
        let ent = b.column_by_name("entity").unwrap().as_dictionary::<Int32Type>();
        let names = ent.values().as_string::<i32>();
        let inf = b.column_by_name("influenced").unwrap().as_boolean();
        for r in 0..b.num_rows() {
            let name = names.value(ent.keys().value(r) as usize).to_string();
            labels.entry((ep.value(r), t.value(r))).or_default().push((name, inf.value(r)));
        }
    }
    // The sampled states' observations.
    let manifest = Manifest::load(data)?;
    let (mut keys, mut obs) = (Vec::new(), Vec::new());
    for path in manifest.file_paths(data) {
        let b = read_file(&path, Some(&["episode", "t", "obs"]))?;
        let ep = b.column(0).as_primitive::<UInt64Type>();
        let t = b.column(1).as_primitive::<UInt32Type>();
        let o = b.column(2).as_fixed_size_list();
        let values = o.values().as_primitive::<Float32Type>().values();
        let d = o.value_length() as usize;
        for r in 0..b.num_rows() {
            if labels.contains_key(&(ep.value(r), t.value(r))) {
                keys.push((ep.value(r), t.value(r)));
                obs.extend_from_slice(&values[(o.offset() + r) * d..(o.offset() + r + 1) * d]);
            }
        }
    }
    if keys.is_empty() {
        return Err(CalibrateError::Config(format!("{}: none of the oracle's states are in {}; run the oracle on this transitions table", oracle.display(), data.display())));
    }
    let net = ScoringNet::new(&wm, precision);
    let n_ent = card.entities.len();
    let (mut scores, mut truth) = (Vec::new(), Vec::new());
    let cai = score_many(&net, &card, spec, &obs, &keys, actions, seed, 256, device);
    for (s, key) in keys.iter().enumerate() {
        for (name, influenced) in &labels[key] {
            let Some(j) = card.entities.iter().position(|(n, _, _)| n == name) else { continue };
            if spec.entity(name).is_some_and(|e| e.agent) {
                continue;
            }
            scores.push(cai[s * n_ent + j]);
            truth.push(*influenced);
        }
    }
    let (threshold, tpr, fpr) = crate::metrics::youden_threshold(&scores, &truth).ok_or_else(|| {
        CalibrateError::Config(format!("{}: the oracle sample has only one class of object labels; sample more states", oracle.display()))
    })?;
    Ok(Calibration { threshold, tpr, fpr, pairs: scores.len(), auc: crate::metrics::roc_auc(&scores, &truth), precision })
}
