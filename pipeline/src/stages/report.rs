//! The job report (docs/METHOD.md section 6): `JOB/report/` with `summary.json` (every figure),
//! `index.md`, and SVG plots drawn with plotters.
//!
//! - Influence: ROC AUC of CAI against the simulator oracle, and the ROC curve.
//! - CAI over one episode per entity with the threshold line (like the paper's figure).
//! - Feasibility: log-likelihood distributions per validation method.
//! - Support: each object's state in 2 bins (its x position below or above one boundary),
//!   support = distinct joint bins seen / 2^N_objects, for a sample of real rows and a sample of
//!   real + counterfactual rows. The boundary is the middle of the widest gap between the real
//!   sample's pooled object x positions within their interquartile range: near the median for
//!   continuous positions, and between two of the discrete start positions for `line` data, so
//!   a cube nudged by a millimetre does not change bin. A spec with a `[support]` table (the
//!   kitchen) names one dim per object instead (a joint position), each split at the midpoint
//!   of its own range in the real sample: closed or open, in place or moved.
//! - Baselines (docs/METHOD.md section 12), where the job built them: per method (CAIAC,
//!   CoDA-action, CoDA) the ROC AUC of its influence judgment against the oracle, the
//!   counterfactual rows, the share of validated windows above the real windows' 5th
//!   log-likelihood percentile, and the shares with an exact replay error above 1 cm.
//! - Downstream: per evaluation table and variant, success and final success (mean over seeds
//!   of each seed's rate, 95% bootstrap interval over seeds) and the policies' training curves.
//!
//! Plots are SVG rather than PNG: plotters' bitmap backend needs a font rasterizer and fonts,
//! which this project does not ship; SVG text needs neither.

use crate::data::influence::{Theta, ThetaSource};
use crate::data::output::{OutputKind, REPORT_SUMMARY, Staging, check_output, move_into_place};
use crate::data::table::{Manifest, TableError, read_file};
use crate::engines::metrics::{InfluenceScore, evaluate_influence, evaluate_influence_score, roc_curve};
use crate::rng::Rng;
use crate::rng::sample_indices;
use arrow::array::AsArray;
use arrow::datatypes::{Float32Type, Float64Type, Int32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use plotters::prelude::*;
use serde_json::{Value, json};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

/// What the report covers. `job_dir` holds the tables; `job_name` titles the report.
#[derive(Debug, Clone)]
pub struct ReportConfig {
    pub job_dir: PathBuf,
    pub job_name: String,
    /// Rows per support sample.
    pub support_sample: usize,
    pub seed: u64,
    /// Stages the job left out, with the reason (e.g. no simulator for an ingested dataset).
    pub left_out: Vec<(String, String)>,
}

impl ReportConfig {
    /// The report of job directory `dir`, titled with its name, with the default sample (1000
    /// rows per support sample, docs/METHOD.md section 6) and seed.
    pub fn for_dir(dir: &Path) -> Self {
        ReportConfig {
            job_dir: dir.to_path_buf(),
            job_name: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            support_sample: 1000,
            seed: 0,
            left_out: Vec::new(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{0}")]
    Table(#[from] TableError),
    /// The job directory or its tables are not what the report needs.
    #[error("{0}")]
    Config(String),
    /// Writing the report failed (plots, files).
    #[error("{0}")]
    Other(String),
}

crate::blame!(ReportError { user: [Config], wrapped: [Table] });

fn other(e: impl std::fmt::Display) -> ReportError {
    ReportError::Other(e.to_string())
}

/// Support of a set of rows' object states: distinct joint bins / 2^N.
pub fn support(x_positions: &[Vec<f32>], boundaries: &[f32]) -> f64 {
    let bins: HashSet<Vec<bool>> =
        x_positions.iter().map(|row| row.iter().zip(boundaries).map(|(x, m)| x > m).collect()).collect();
    bins.len() as f64 / 2f64.powi(boundaries.len() as i32)
}

/// The binned dim of each object: the spec's `[support]` dims, else each object's first obs
/// dim (its x position in the cube scenes).
fn support_dims(spec: &EnvSpec) -> Vec<usize> {
    match &spec.support {
        Some(s) => s.dims.clone(),
        None => spec.objects().map(|e| e.obs.start).collect(),
    }
}

/// Per object, the midpoint of its values' range (a dim that never moves gets its maximum,
/// so all its rows share one bin).
pub fn range_midpoints(rows: &[Vec<f32>]) -> Vec<f32> {
    let n = rows.first().map_or(0, Vec::len);
    (0..n)
        .map(|j| {
            let (lo, hi) =
                rows.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), r| (lo.min(r[j]), hi.max(r[j])));
            if hi - lo > 1e-6 { 0.5 * (lo + hi) } else { hi }
        })
        .collect()
}

/// Each object's binned dim ([`support_dims`]) of sampled rows of a table.
fn sample_x(dir: &Path, spec: &EnvSpec, m: usize, rng: &mut Rng) -> Result<Vec<Vec<f32>>, ReportError> {
    let manifest = Manifest::load(dir)?;
    let wanted = sample_indices(manifest.rows as usize, m, rng);
    let starts = support_dims(spec);
    let (mut out, mut row0, mut next) = (Vec::new(), 0usize, 0usize);
    for (f, path) in manifest.files.iter().zip(manifest.file_paths(dir)) {
        let end = row0 + f.rows as usize;
        if next < wanted.len() && wanted[next] < end {
            let b = read_file(&path, Some(&["obs"]))?;
            let o = b.column(0).as_fixed_size_list();
            while next < wanted.len() && wanted[next] < end {
                let row = o.value(wanted[next] - row0);
                let v = row.as_primitive::<Float32Type>().values();
                out.push(starts.iter().map(|&s| v[s]).collect());
                next += 1;
            }
        }
        row0 = end;
    }
    Ok(out)
}

/// The bin boundary: the middle of the widest gap between sorted values within their
/// interquartile range.
pub fn split_point(values: &[f32]) -> f32 {
    let mut v = values.to_vec();
    v.sort_by(f32::total_cmp);
    if v.len() < 2 {
        return v.first().copied().unwrap_or(0.0);
    }
    let (lo, hi) = (v.len() / 4, (3 * v.len() / 4).max(v.len() / 4 + 1).min(v.len() - 1));
    let mut best = (0f32, (v[lo] + v[hi]) / 2.0);
    for i in lo..hi {
        let gap = v[i + 1] - v[i];
        if gap > best.0 {
            best = (gap, (v[i] + v[i + 1]) / 2.0);
        }
    }
    best.1
}

/// The report as it is built: `summary.json`'s object, `index.md`'s text and the staging
/// directory the plots are drawn into.
struct Draft {
    summary: Value,
    md: String,
    tmp: PathBuf,
}

/// Writes `report/` in the job directory (atomically: a temporary directory, then renamed).
pub fn run(spec: &EnvSpec, cfg: &ReportConfig) -> Result<Value, ReportError> {
    let dir = &cfg.job_dir;
    check_job(spec, dir)?;
    let out = dir.join("report");
    let _lock = check_output(&out, OutputKind::Report, &[])?;
    let staging = Staging::dir(&out)?;
    let tmp = staging.as_path().to_path_buf();
    let mut draft = Draft::new(spec, cfg, tmp.clone());
    draft.influence(spec, dir)?;
    draft.augmentation(dir);
    draft.feasibility(dir)?;
    draft.support(spec, cfg)?;
    draft.baselines(spec, dir)?;
    draft.downstream(dir)?;
    let summary = draft.write()?;
    move_into_place(&tmp, &out, OutputKind::Report)?;
    staging.keep();
    Ok(summary)
}

/// Checks that `dir` is a job directory whose every table is of this env spec (or the figures
/// would be misread).
fn check_job(spec: &EnvSpec, dir: &Path) -> Result<(), ReportError> {
    crate::ensure!(
        dir.is_dir(),
        ReportError::Config,
        "{}: not a directory; pass the job directory that holds the tables",
        dir.display()
    );
    for (_, table) in crate::data::sql::job_tables(dir).map_err(|e| ReportError::Config(e.to_string()))? {
        Manifest::load_verified(&table)?.check_spec(spec, &table)?;
    }
    Ok(())
}

impl Draft {
    /// The report's title, and the stages the job left out.
    fn new(spec: &EnvSpec, cfg: &ReportConfig, tmp: PathBuf) -> Self {
        let mut summary = json!({ "job": cfg.job_name, "env": spec.name });
        let mut md = format!(
            "# CAIAC report: {}\n\nEnv spec `{}`. Every figure is also in `summary.json`.\n\n",
            cfg.job_name, spec.name
        );
        if !cfg.left_out.is_empty() {
            summary["left_out"] = json!(
                cfg.left_out.iter().map(|(stage, why)| json!({"stage": stage, "reason": why})).collect::<Vec<_>>()
            );
            md.push_str("Stages left out of this job, so their sections are missing:\n\n");
            for (stage, why) in &cfg.left_out {
                md.push_str(&format!("- `{stage}`: {why}\n"));
            }
            md.push('\n');
        }
        Draft { summary, md, tmp }
    }

    /// Influence detection: CAI against the simulator oracle, where both tables are there.
    fn influence(&mut self, spec: &EnvSpec, dir: &Path) -> Result<(), ReportError> {
        // The theta the influence table was thresholded at, as its metadata records it.
        let theta = match Manifest::load(&dir.join("influence")) {
            Ok(m) => Some(Theta::from_metadata(&m.metadata, &dir.join("influence"))?),
            Err(_) => None,
        };
        // calibration.json describes the applied theta only when the table says it came from there.
        let calibration = match theta {
            Some(t) if t.source == ThetaSource::Oracle => std::fs::read_to_string(dir.join("calibration.json"))
                .ok()
                .and_then(|t| serde_json::from_str::<Value>(&t).ok()),
            _ => None,
        };
        let Some(theta) = theta else { return Ok(()) };
        if !Manifest::exists(&dir.join("oracle")) {
            return Ok(());
        }
        let theta_value = theta.value;
        let e = evaluate_influence(&dir.join("influence"), &dir.join("oracle"), &spec.agent().name)?;
        let curve = roc_curve(&e.scores, &e.labels);
        self.summary["influence"] = json!({ "auc_objects": e.auc_objects, "auc_proximity": e.auc_proximity, "per_entity": e.per_entity, "pairs": e.pairs, "threshold": theta_value, "threshold_source": theta.source, "calibration": calibration });
        self.md += &format!(
            "## Influence detection\n\nROC AUC of CAI against the simulator oracle over {} object (state, entity) pairs: **{}**. Against the paper's ground truth (gripper within {} m of the object; the paper reports about 0.9): {}. Threshold theta = {:.4}.\n\n![ROC curve](roc.svg)\n\n",
            e.pairs,
            e.auc_objects.map_or("n/a".into(), |a| format!("{a:.3}")),
            crate::engines::metrics::PROXIMITY,
            e.auc_proximity.map_or("n/a".into(), |a| format!("{a:.3}")),
            theta_value
        );
        plot_roc(&self.tmp.join("roc.svg"), &curve)?;
        let (episode, series) = episode_cai(&dir.join("influence"), spec)?;
        plot_episode(&self.tmp.join("cai_episode.svg"), episode, &series, theta_value)?;
        self.md += &format!(
            "CAI over episode {episode} per entity, with the threshold:\n\n![CAI over one episode](cai_episode.svg)\n\n"
        );
        Ok(())
    }

    /// Augmentation: the counterfactual rows, windows and swaps, and their exact replay.
    fn augmentation(&mut self, dir: &Path) {
        let Ok(m) = Manifest::load(&dir.join("counterfactuals")) else { return };
        let plan = Manifest::load(&dir.join("swap_plan")).ok();
        self.summary["augment"] = json!({
            "theta": Theta::from_metadata(&m.metadata, &dir.join("counterfactuals")).ok(),
            "counterfactual_rows": m.rows,
            "windows": m.stats.get("windows"),
            "swaps": plan.as_ref().map(|p| p.rows),
            "entities": plan.as_ref().and_then(|p| p.stats.get("entities").cloned()),
        });
        self.md += &format!(
            "## Augmentation\n\n{} counterfactual rows in {} windows; {} swaps.\n\n",
            m.rows,
            m.stats.get("windows").cloned().unwrap_or(Value::Null),
            plan.map_or(0, |p| p.rows)
        );
        let Some(r) = m.stats.get("replay") else { return };
        self.summary["augment"]["replay"] = r.clone();
        self.md += &format!(
            "Exact replay of all {} windows (docs/METHOD.md section 5): {:.2}% end more than 1 mm and {:.2}% more than 1 cm from the simulator's result",
            r["windows"],
            100.0 * r["above_1mm"].as_f64().unwrap_or(f64::NAN),
            100.0 * r["above_1cm"].as_f64().unwrap_or(f64::NAN)
        );
        match r["max_replay_error"].as_f64() {
            // Stored as f32: print it as one.
            Some(mx) => {
                self.md += &format!("; {} windows above {} m were dropped.\n\n", r["dropped_windows"], mx as f32)
            }
            None => self.md += ".\n\n",
        }
    }

    /// Feasibility in the simulator: the validation's per-method summary and log-likelihoods.
    fn feasibility(&mut self, dir: &Path) -> Result<(), ReportError> {
        let Ok(m) = Manifest::load(&dir.join("validation")) else { return Ok(()) };
        let methods = m.stats.get("methods").cloned().unwrap_or(Value::Null);
        self.summary["validation"] = json!({ "methods": methods });
        self.md += "## Feasibility in the simulator\n\n| method | windows | median log-lik | 5% | 95% | above real 5% | replay > 1 mm | replay > 1 cm |\n|---|---|---|---|---|---|---|---|\n";
        for mth in methods.as_array().into_iter().flatten() {
            self.md += &format!(
                "| {} | {} | {:.1} | {:.1} | {:.1} | {:.2} | {:.3} | {:.3} |\n",
                mth["method"].as_str().unwrap_or("?"),
                mth["windows"],
                mth["median"].as_f64().unwrap_or(f64::NAN),
                mth["q05"].as_f64().unwrap_or(f64::NAN),
                mth["q95"].as_f64().unwrap_or(f64::NAN),
                mth["above_real_q05"].as_f64().unwrap_or(f64::NAN),
                mth["replay_above_1mm"].as_f64().unwrap_or(f64::NAN),
                mth["replay_above_1cm"].as_f64().unwrap_or(f64::NAN)
            );
        }
        let logliks = read_logliks(&dir.join("validation"))?;
        plot_logliks(&self.tmp.join("loglik.svg"), &logliks)?;
        self.md += "\nThe log-likelihood columns are the paper's protocol (noisy rollouts, final state); the replay columns restore each window's first state, apply its actions without noise and give the share of windows whose entities end more than 1 mm / 1 cm from the recorded states at some step.\n";
        self.md += "\nShare of windows at least a given distance below the best log-likelihood (log axis; the tails are where the methods differ):\n\n![log-likelihood per method](loglik.svg)\n\n";
        Ok(())
    }

    /// The methods side by side: CAIAC from the job's own tables, each baseline from
    /// `JOB/METHOD/` and the mask-scored `influence_mask`.
    fn baselines(&mut self, spec: &EnvSpec, dir: &Path) -> Result<(), ReportError> {
        let mask = dir.join("influence_mask");
        let present: Vec<&str> = ["coda-action", "coda"].into_iter().filter(|m| dir.join(m).is_dir()).collect();
        if present.is_empty() || !Manifest::exists(&mask) {
            return Ok(());
        }
        let oracle = dir.join("oracle");
        let agent = spec.agent().name.clone();
        let auc = |influence: &Path, which: InfluenceScore| -> Result<Option<f64>, ReportError> {
            if !Manifest::exists(&oracle) || !Manifest::exists(influence) {
                return Ok(None);
            }
            Ok(evaluate_influence_score(influence, &oracle, &agent, which)?.auc_objects)
        };
        let action_bit = crate::data::influence::ComponentBits::for_spec(spec).action;
        let mut rows = vec![("caiac", auc(&dir.join("influence"), InfluenceScore::Cai)?, dir.to_path_buf())];
        for m in present {
            let which = if m == "coda" { InfluenceScore::ActionComponent(action_bit) } else { InfluenceScore::Cai };
            rows.push((m, auc(&mask, which)?, dir.join(m)));
        }
        self.md += "## Baselines\n\nEach method's influence judgment against the simulator oracle (ROC AUC over object states: CAI for CAIAC, the mask entry action -> object for CoDA-action, whether the object shares the action's component for CoDA, a single threshold), its counterfactuals, and their feasibility (validate's sample: share above the real windows' 5th log-likelihood percentile, share whose exact replay ends more than 1 cm away; the last column replays every window).\n\n| method | influence AUC | counterfactual rows | above real 5% | replay > 1 cm (sample) | replay > 1 cm (all) |\n|---|---|---|---|---|---|\n";
        let mut out = Vec::new();
        let fmt = |v: Option<f64>, d: usize| v.map_or("n/a".to_string(), |x| format!("{x:.d$}"));
        for (name, auc, mdir) in rows {
            let cf = Manifest::load(&mdir.join("counterfactuals")).ok();
            let validation = Manifest::load(&mdir.join("validation")).ok();
            let v = validation.as_ref().and_then(|m| m.stats.get("methods")).and_then(|x| x.get(1)).cloned();
            let above = v.as_ref().and_then(|x| x["above_real_q05"].as_f64());
            let sample_1cm = v.as_ref().and_then(|x| x["replay_above_1cm"].as_f64());
            let all_1cm = cf
                .as_ref()
                .filter(|m| m.rows > 0)
                .and_then(|m| m.stats.get("replay"))
                .and_then(|r| r["above_1cm"].as_f64());
            let cf_rows = cf.as_ref().map(|m| m.rows);
            self.md += &format!(
                "| {name} | {} | {} | {} | {} | {} |\n",
                fmt(auc, 3),
                cf_rows.map_or("n/a".to_string(), |r| r.to_string()),
                fmt(above, 2),
                fmt(sample_1cm, 3),
                fmt(all_1cm, 3)
            );
            out.push(json!({"method": name, "influence_auc": auc, "counterfactual_rows": cf_rows, "above_real_q05": above, "replay_above_1cm_sample": sample_1cm, "replay_above_1cm_all": all_1cm}));
        }
        let agent_apart = Self::agent_outside_action_component(&mask, &agent, action_bit)?;
        if let Some(share) = agent_apart {
            self.md += &format!(
                "\nThe agent is outside the action's component of the mask in {:.1}% of the steps; CoDA's shards do not swap components holding the agent (train-policy's fresh CoDA sampling does, as the reference; docs/METHOD.md section 12), so this bounds the swaps the shards leave out.\n",
                100.0 * share
            );
        }
        self.md += "\n";
        self.summary["baselines"] = json!(out);
        self.summary["baselines_agent_outside_action_component"] = json!(agent_apart);
        Ok(())
    }

    /// The share of a mask-scored table's agent rows whose component lacks the action token
    /// (`None` for a table without agent rows).
    fn agent_outside_action_component(mask: &Path, agent: &str, action_bit: u64) -> Result<Option<f64>, ReportError> {
        let m = Manifest::load(mask)?;
        let (mut apart, mut total) = (0u64, 0u64);
        for path in m.file_paths(mask) {
            let b = read_file(&path, Some(&["entity", crate::data::influence::COMPONENT]))?;
            let names = crate::data::columns::dictionary_names(&b, "entity", &path)?;
            let comp = crate::data::columns::primitive::<UInt64Type>(&b, crate::data::influence::COMPONENT, &path)?;
            for (i, name) in names.iter().enumerate() {
                if name == agent {
                    total += 1;
                    apart += u64::from(comp.value(i) & action_bit == 0);
                }
            }
        }
        Ok((total > 0).then(|| apart as f64 / total as f64))
    }

    /// Support: the share of joint object bins a sample of real rows covers, and a sample of
    /// real plus counterfactual rows.
    fn support(&mut self, spec: &EnvSpec, cfg: &ReportConfig) -> Result<(), ReportError> {
        let dir = &cfg.job_dir;
        if !Manifest::exists(&dir.join("transitions")) {
            return Ok(());
        }
        let mut rng = Rng::seed_from_u64(cfg.seed);
        let real = sample_x(&dir.join("transitions"), spec, cfg.support_sample, &mut rng)?;
        let n_obj = spec.objects().count();
        let boundary = split_point(&real.iter().flatten().copied().collect::<Vec<_>>());
        let boundaries = if spec.support.is_some() { range_midpoints(&real) } else { vec![boundary; n_obj] };
        let real_support = support(&real, &boundaries);
        let mut bars = vec![("real".to_string(), real_support)];
        if let Ok(cf) = Manifest::load(&dir.join("counterfactuals")) {
            let real_m = Manifest::load(&dir.join("transitions"))?;
            let total = (real_m.rows + cf.rows) as f64;
            let n_cf = ((cfg.support_sample as f64) * cf.rows as f64 / total).round() as usize;
            let mut mixed = sample_x(&dir.join("transitions"), spec, cfg.support_sample - n_cf, &mut rng)?;
            if n_cf > 0 {
                mixed.extend(sample_x(&dir.join("counterfactuals"), spec, n_cf, &mut rng)?);
            }
            bars.push(("real + counterfactual".to_string(), support(&mixed, &boundaries)));
        }
        self.summary["support"] = json!({ "sample": cfg.support_sample, "bins": 1u64 << n_obj, "dims": support_dims(spec), "boundaries": boundaries, "values": bars.iter().map(|(n, v)| json!({"data": n, "support": v})).collect::<Vec<_>>() });
        let binned = if spec.support.is_some() {
            let named: Vec<String> = spec
                .objects()
                .zip(support_dims(spec))
                .zip(&boundaries)
                .map(|((e, d), b)| format!("{} dim {d} at {b:.3}", e.name))
                .collect();
            format!("one dim per object in 2 bins, split at the midpoint of its range ({})", named.join(", "))
        } else {
            format!("each object's x position in 2 bins (split at x = {boundary:.3})")
        };
        self.md += &format!(
            "## Support\n\nEach object's state: {binned}; {} joint bins, samples of {} rows:\n\n",
            1u64 << n_obj,
            cfg.support_sample
        );
        for (n, v) in &bars {
            self.md += &format!("- {n}: {v:.3}\n");
        }
        plot_bars(&self.tmp.join("support.svg"), &bars)?;
        self.md += "\n![support](support.svg)\n";
        Ok(())
    }

    /// Downstream: policies trained on the tables and evaluated in the simulator.
    fn downstream(&mut self, dir: &Path) -> Result<(), ReportError> {
        let Downstream { results: downstream, curves: success_curves } = downstream(dir)?;
        if downstream.is_empty() {
            return Ok(());
        }
        self.md += "## Downstream: policies trained on the data\n\nSuccess (reward 0 at any step) and final success (at the last step) per variant: the mean over seeds of each seed's rate, with a 95% bootstrap interval over seeds.\n\n| evaluation | variant | seeds | episodes per seed | success | 95% CI | final success | 95% CI |\n|---|---|---|---|---|---|---|---|\n";
        for d in &downstream {
            self.md += &format!(
                "| {} | {} | {} | {} | {:.2} | [{:.2}, {:.2}] | {:.2} | [{:.2}, {:.2}] |\n",
                d["evaluation"].as_str().unwrap_or("?"),
                d["variant"].as_str().unwrap_or("?"),
                d["seeds"],
                d["episodes_per_seed"],
                d["success"].as_f64().unwrap_or(f64::NAN),
                d["success_ci"][0].as_f64().unwrap_or(f64::NAN),
                d["success_ci"][1].as_f64().unwrap_or(f64::NAN),
                d["final_success"].as_f64().unwrap_or(f64::NAN),
                d["final_success_ci"][0].as_f64().unwrap_or(f64::NAN),
                d["final_success_ci"][1].as_f64().unwrap_or(f64::NAN),
            );
        }
        self.summary["downstream"] = Value::Array(downstream);
        self.success_plots(&success_curves)?;
        if !success_curves.is_empty() {
            self.summary["downstream_curve"] = Value::Array(success_curves);
        }
        let curves = training_curves(&dir.join("policies"))?;
        if !curves.is_empty() {
            plot_curves(&self.tmp.join("policy_training.svg"), &curves)?;
            self.md += "\nCritic loss during training per variant (kitchen skill models: the action MSE; mean over seeds):\n\n![training curves](policy_training.svg)\n\n";
        }
        Ok(())
    }

    /// Per evaluation, success against training steps per variant (one plot each).
    fn success_plots(&mut self, success_curves: &[Value]) -> Result<(), ReportError> {
        let mut evaluations: Vec<&str> = success_curves.iter().filter_map(|c| c["evaluation"].as_str()).collect();
        evaluations.dedup();
        for evaluation in evaluations {
            let mut series: Vec<(String, Vec<SpreadPoint>)> = Vec::new();
            for c in success_curves.iter().filter(|c| c["evaluation"] == evaluation) {
                let variant = c["variant"].as_str().unwrap_or("?").to_string();
                let f = |k: &str| c[k].as_f64().unwrap_or(f64::NAN);
                let point =
                    SpreadPoint { x: f("steps"), mean: f("success"), lo: f("success_min"), hi: f("success_max") };
                match series.last_mut() {
                    Some((v, points)) if *v == variant => points.push(point),
                    _ => series.push((variant, vec![point])),
                }
            }
            let slug: String = evaluation.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect();
            let file = format!("policy_success_{slug}.svg");
            plot_success(&self.tmp.join(&file), &format!("success ({evaluation}) against training steps"), &series)?;
            self.md += &format!(
                "\nSuccess ({evaluation}) against gradient steps per variant: the mean over seeds, the bars from the worst to the best seed (snapshots of each policy):\n\n![success against steps]({file})\n"
            );
        }
        Ok(())
    }

    /// Writes `index.md` and then `summary.json`, which lists the report's files: they are what
    /// a rerun may replace. Returns the summary.
    fn write(self) -> Result<Value, ReportError> {
        let Draft { mut summary, md, tmp } = self;
        std::fs::write(tmp.join("index.md"), md).map_err(other)?;
        let mut files: Vec<String> = std::fs::read_dir(&tmp)
            .map_err(other)?
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        files.sort();
        summary["files"] = json!(files);
        std::fs::write(tmp.join(REPORT_SUMMARY), serde_json::to_string_pretty(&summary).expect("serializes") + "\n")
            .map_err(other)?;
        Ok(summary)
    }
}

/// The downstream figures of a job's evaluation tables.
struct Downstream {
    /// Per evaluation and variant, the final policies' success (`summary.json`'s `downstream`).
    results: Vec<Value>,
    /// Per evaluation, variant and step count, success against training steps, where the
    /// tables hold snapshots (`downstream_curve`).
    curves: Vec<Value>,
}

/// Per evaluation table (`evaluation_*`) and variant: success and final success of the final
/// policies, the mean over seeds of each seed's rate with a 95% bootstrap interval over seeds;
/// and, where the table also holds snapshots (fewer steps, same variant and seed), success against training steps
/// per variant (the mean over seeds at each step count, the final policies included).
fn downstream(dir: &Path) -> Result<Downstream, ReportError> {
    use crate::data::columns::column;
    use arrow::array::{BooleanArray, StringArray};
    use std::collections::BTreeMap;
    let mut tables: Vec<(String, PathBuf)> = std::fs::read_dir(dir)
        .map_err(other)?
        .flatten()
        .map(|e| (e.file_name().to_string_lossy().into_owned(), e.path()))
        .filter(|(n, p)| n.starts_with("evaluation_") && Manifest::exists(p))
        .collect();
    tables.sort();
    let (mut out, mut curves) = (Vec::new(), Vec::new());
    for (name, path) in tables {
        let evaluation = name.trim_start_matches("evaluation_");
        let (_, batches) = crate::data::table::read_table(&path)?;
        // (task, variant, seed) -> steps -> (episodes, successes, final successes); kitchen
        // tables are reported per task (`INIT: TASK`), others under the init alone.
        type Counts = (usize, usize, usize);
        let mut by: BTreeMap<(String, String, u64), BTreeMap<u64, Counts>> = BTreeMap::new();
        for b in &batches {
            let task = b.column_by_name("task").map(|_| column::<StringArray>(b, "task", &path)).transpose()?;
            let variant = column::<StringArray>(b, "variant", &path)?;
            let seed = crate::data::columns::primitive::<UInt64Type>(b, "seed", &path)?;
            // Tables written before the column: every row a final policy.
            let steps = b
                .column_by_name("steps")
                .map(|_| crate::data::columns::primitive::<UInt64Type>(b, "steps", &path))
                .transpose()?;
            let success = column::<BooleanArray>(b, "success", &path)?;
            let fin = column::<BooleanArray>(b, "final_success", &path)?;
            for i in 0..b.num_rows() {
                let label = task.map_or_else(|| evaluation.to_string(), |t| format!("{evaluation}: {}", t.value(i)));
                let key = (label, variant.value(i).to_string(), seed.value(i));
                let e = by.entry(key).or_default().entry(steps.map_or(0, |s| s.value(i))).or_default();
                e.0 += 1;
                e.1 += success.value(i) as usize;
                e.2 += fin.value(i) as usize;
            }
        }
        // The final policy of each (variant, seed) is the one trained longest; its snapshots
        // come before it.
        let mut finals: BTreeMap<(String, String), BTreeMap<u64, Counts>> = BTreeMap::new();
        // (task, variant) -> steps -> per-seed success rates
        let mut curve: BTreeMap<(String, String), BTreeMap<u64, Vec<f64>>> = BTreeMap::new();
        let mut has_snapshots = false;
        for ((label, variant, seed), per_steps) in &by {
            let variant = &(label.clone(), variant.clone());
            has_snapshots |= per_steps.len() > 1;
            for (&steps, &c) in per_steps {
                curve
                    .entry(variant.clone())
                    .or_default()
                    .entry(steps)
                    .or_default()
                    .push(c.1 as f64 / c.0.max(1) as f64);
            }
            if let Some((_, &c)) = per_steps.last_key_value() {
                finals.entry(variant.clone()).or_default().insert(*seed, c);
            }
        }
        for ((label, variant), seeds) in finals {
            let rates =
                |k: usize| -> Vec<f64> { seeds.values().map(|c| [c.1, c.2][k] as f64 / c.0.max(1) as f64).collect() };
            let (s, f) = (rates(0), rates(1));
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
            let ci =
                |v: &[f64]| crate::engines::metrics::bootstrap_mean_ci(v, 10_000, 0).unwrap_or((f64::NAN, f64::NAN));
            let (sci, fci) = (ci(&s), ci(&f));
            out.push(json!({
                "evaluation": label,
                "variant": variant,
                "seeds": seeds.len(),
                "episodes_per_seed": seeds.values().map(|c| c.0).max().unwrap_or(0),
                "success": mean(&s),
                "success_ci": [sci.0, sci.1],
                "final_success": mean(&f),
                "final_success_ci": [fci.0, fci.1],
                "success_per_seed": seeds.keys().zip(&s).map(|(k, v)| json!({"seed": k, "success": v})).collect::<Vec<_>>(),
            }));
        }
        if has_snapshots {
            for ((label, variant), points) in curve {
                for (steps, rates) in points {
                    curves.push(json!({
                        "evaluation": label,
                        "variant": variant,
                        "steps": steps,
                        "seeds": rates.len(),
                        "success": rates.iter().sum::<f64>() / rates.len().max(1) as f64,
                        "success_min": rates.iter().copied().fold(f64::INFINITY, f64::min),
                        "success_max": rates.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                    }));
                }
            }
        }
    }
    Ok(Downstream { results: out, curves })
}

/// Mean critic loss (a kitchen skill model: action MSE) over seeds per variant and logged
/// step, from `policies/*/card.json`.
fn training_curves(dir: &Path) -> Result<Vec<(String, Vec<(f64, f64)>)>, ReportError> {
    use std::collections::BTreeMap;
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(vec![]) };
    let mut by: BTreeMap<String, BTreeMap<usize, (f64, usize)>> = BTreeMap::new();
    for e in entries.flatten() {
        if e.file_name().to_string_lossy().starts_with('.') {
            continue;
        }
        // A kitchen skill model's card: its action MSE takes the critic loss's place.
        let (variant, points): (String, Vec<(usize, f64)>) = match crate::engines::skill::load_card(&e.path()) {
            Ok(card) => (card.variant.to_string(), card.curve.iter().map(|p| (p.step, p.mse)).collect()),
            Err(_) => {
                let card = crate::engines::td3::load_card(&e.path())?;
                (card.variant.to_string(), card.curve.iter().map(|p| (p.step, p.critic_loss)).collect())
            }
        };
        let v = by.entry(variant).or_default();
        for (step, loss) in points {
            let s = v.entry(step).or_default();
            s.0 += loss;
            s.1 += 1;
        }
    }
    Ok(by
        .into_iter()
        .map(|(k, v)| (k, v.into_iter().map(|(step, (sum, n))| (step as f64, sum / n as f64)).collect()))
        .collect())
}

fn plot_curves(path: &Path, curves: &[(String, Vec<(f64, f64)>)]) -> Result<(), ReportError> {
    let max_y = curves.iter().flat_map(|(_, c)| c.iter().map(|p| p.1)).filter(|v| v.is_finite()).fold(1e-6, f64::max);
    plot_lines(path, "critic loss during policy training", "critic loss", curves, max_y * 1.05, &[])
}

/// A success rate at a step count: the mean over seeds and the range the seeds span.
#[derive(Debug, Clone, Copy)]
struct SpreadPoint {
    x: f64,
    mean: f64,
    lo: f64,
    hi: f64,
}

/// Success against gradient steps: a line per variant through the seeds' mean, a vertical bar
/// from the worst to the best seed at each step count (offset a little per variant so the bars
/// do not hide each other).
fn plot_success(path: &Path, caption: &str, series: &[(String, Vec<SpreadPoint>)]) -> Result<(), ReportError> {
    let lines: Vec<(String, Vec<(f64, f64)>)> =
        series.iter().map(|(n, p)| (n.clone(), p.iter().map(|q| (q.x, q.mean)).collect())).collect();
    let bars: Vec<Vec<SpreadPoint>> = series.iter().map(|(_, p)| p.clone()).collect();
    plot_lines(path, caption, "success", &lines, 1.0, &bars)
}

/// One line per series against the gradient step, from 0 to `max_y`; where `bars` holds a
/// series' spread, a vertical bar per point from its `lo` to its `hi`.
fn plot_lines(
    path: &Path,
    caption: &str,
    y_desc: &str,
    curves: &[(String, Vec<(f64, f64)>)],
    max_y: f64,
    bars: &[Vec<SpreadPoint>],
) -> Result<(), ReportError> {
    let max_x = curves.iter().flat_map(|(_, c)| c.iter().map(|p| p.0)).fold(1.0, f64::max);
    let root = SVGBackend::new(path, (640, 360)).into_drawing_area();
    root.fill(&WHITE).map_err(other)?;
    let x_end = if bars.is_empty() { max_x } else { max_x * 1.03 };
    let mut chart = ChartBuilder::on(&root)
        .caption(caption, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(0f64..x_end, 0f64..max_y)
        .map_err(other)?;
    chart.configure_mesh().x_desc("gradient step").y_desc(y_desc).draw().map_err(other)?;
    for (i, (name, points)) in curves.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        chart
            .draw_series(LineSeries::new(points.iter().copied(), &color))
            .map_err(other)?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], color));
        let Some(spread) = bars.get(i) else { continue };
        let shift = max_x * 0.006 * (i as f64 - (curves.len() as f64 - 1.0) / 2.0);
        chart
            .draw_series(
                spread
                    .iter()
                    .filter(|p| p.lo.is_finite() && p.hi.is_finite())
                    .map(|p| PathElement::new(vec![(p.x + shift, p.lo), (p.x + shift, p.hi)], color.stroke_width(2))),
            )
            .map_err(other)?;
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(other)?;
    root.present().map_err(other)
}

/// The smoothed CAI of each entity over the episode (of the first file) with the most
/// controlled object steps.
fn episode_cai(influence: &Path, spec: &EnvSpec) -> Result<(u64, Vec<(String, Vec<f32>)>), ReportError> {
    let m = Manifest::load(influence)?;
    let b = read_file(&m.file_paths(influence)[0], Some(&["episode", "entity", "cai_smoothed", "controlled"]))?;
    let ep = b.column(0).as_primitive::<UInt64Type>();
    let ent = b.column(1).as_dictionary::<Int32Type>();
    let names = ent.values().as_string::<i32>();
    let cai = b.column(2).as_primitive::<Float32Type>();
    let ctl = b.column(3).as_boolean();
    let agent = &spec.agent().name;
    let mut best: (u64, usize) = (ep.value(0), 0);
    let mut count = std::collections::HashMap::new();
    for r in 0..b.num_rows() {
        if ctl.value(r) && names.value(ent.keys().value(r) as usize) != agent {
            let c = count.entry(ep.value(r)).or_insert(0usize);
            *c += 1;
            if *c > best.1 {
                best = (ep.value(r), *c);
            }
        }
    }
    let series = spec
        .entities
        .iter()
        .map(|e| {
            let v = (0..b.num_rows())
                .filter(|&r| ep.value(r) == best.0 && names.value(ent.keys().value(r) as usize) == e.name)
                .map(|r| cai.value(r))
                .collect();
            (e.name.clone(), v)
        })
        .collect();
    Ok((best.0, series))
}

fn read_logliks(dir: &Path) -> Result<Vec<(String, Vec<f64>)>, ReportError> {
    let m = Manifest::load(dir)?;
    let mut out: Vec<(String, Vec<f64>)> =
        crate::data::validation::METHODS.iter().map(|n| (n.to_string(), Vec::new())).collect();
    // A baseline's validation names its own method in CAIAC's place.
    let counterfactuals = m.stats.get("methods").and_then(|v| v.get(1)).and_then(|v| v["method"].as_str());
    if let Some(name) = counterfactuals {
        out[1].0 = name.to_string();
    }
    for path in m.file_paths(dir) {
        let b = read_file(&path, Some(&["method", "loglik"]))?;
        let mth = b.column(0).as_dictionary::<Int32Type>();
        let names = mth.values().as_string::<i32>();
        let l = b.column(1).as_primitive::<Float64Type>();
        for r in 0..b.num_rows() {
            let name = names.value(mth.keys().value(r) as usize);
            if let Some(e) = out.iter_mut().find(|(n, _)| n == name) {
                e.1.push(l.value(r));
            }
        }
    }
    Ok(out)
}

const COLORS: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
];

fn plot_roc(path: &Path, curve: &[(f64, f64)]) -> Result<(), ReportError> {
    let root = SVGBackend::new(path, (480, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(other)?;
    let mut chart = ChartBuilder::on(&root)
        .caption("ROC of CAI vs the oracle", ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(0f64..1f64, 0f64..1f64)
        .map_err(other)?;
    chart.configure_mesh().x_desc("false positive rate").y_desc("true positive rate").draw().map_err(other)?;
    chart.draw_series(LineSeries::new(curve.iter().copied(), &COLORS[0])).map_err(other)?;
    chart.draw_series(LineSeries::new([(0.0, 0.0), (1.0, 1.0)], &RGBColor(180, 180, 180))).map_err(other)?;
    root.present().map_err(other)
}

fn plot_episode(path: &Path, episode: u64, series: &[(String, Vec<f32>)], theta: f64) -> Result<(), ReportError> {
    let len = series.iter().map(|(_, v)| v.len()).max().unwrap_or(1).max(1);
    let ymax = series.iter().flat_map(|(_, v)| v.iter()).fold(theta as f32 * 2.0, |a, &b| a.max(b)) as f64 * 1.05;
    let root = SVGBackend::new(path, (640, 360)).into_drawing_area();
    root.fill(&WHITE).map_err(other)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("smoothed CAI, episode {episode}"), ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(0f64..len as f64, 0f64..ymax)
        .map_err(other)?;
    chart.configure_mesh().x_desc("t").y_desc("CAI").draw().map_err(other)?;
    for (i, (name, v)) in series.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        chart
            .draw_series(LineSeries::new(v.iter().enumerate().map(|(t, &c)| (t as f64, c as f64)), &color))
            .map_err(other)?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], color));
    }
    chart
        .draw_series(LineSeries::new([(0.0, theta), (len as f64, theta)], &BLACK))
        .map_err(other)?
        .label(format!("theta = {theta:.3}"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLACK));
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(other)?;
    root.present().map_err(other)
}

/// Histogram densities (as lines over 30 bins) of each method's log-likelihoods, clipped to
/// the 2nd-98th percentile range of all values.
/// Per method, the share of windows whose final state's log-likelihood lies at least `u` below
/// the best of all windows, against `u` on a log axis: a density of the log-likelihood is one
/// spike near the best values and hides the tails, where the methods differ. The dashed line is
/// the real windows' 5th percentile (the feasibility table's reference).
fn plot_logliks(path: &Path, logliks: &[(String, Vec<f64>)]) -> Result<(), ReportError> {
    let all: Vec<f64> = logliks.iter().flat_map(|(_, v)| v.iter().copied()).filter(|v| v.is_finite()).collect();
    let Some(best) = all.iter().copied().reduce(f64::max) else { return Ok(()) };
    // Distance below the best, plus 1 so that it is >= 1 on the log axis.
    let below = |x: f64| best - x + 1.0;
    let worst = all.iter().map(|&x| below(x)).fold(10.0f64, f64::max) * 1.5;
    let root = SVGBackend::new(path, (640, 360)).into_drawing_area();
    root.fill(&WHITE).map_err(other)?;
    let mut chart = ChartBuilder::on(&root)
        .caption("windows at least this far below the best log-likelihood", ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d((1f64..worst).log_scale(), 0f64..1.02f64)
        .map_err(other)?;
    chart
        .configure_mesh()
        .x_desc("best log-likelihood - log-likelihood + 1 (log scale)")
        .y_desc("share of windows")
        .draw()
        .map_err(other)?;
    for (i, (name, values)) in logliks.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let mut u: Vec<f64> = values.iter().map(|&x| if x.is_finite() { below(x) } else { worst }).collect();
        u.sort_by(f64::total_cmp);
        let n = u.len().max(1) as f64;
        // The complementary ECDF: after the k-th smallest distance, (n - k - 1) / n remain.
        let points =
            std::iter::once((1.0, 1.0)).chain(u.iter().enumerate().map(|(k, &x)| (x, (n - k as f64 - 1.0) / n)));
        chart
            .draw_series(LineSeries::new(points, &color))
            .map_err(other)?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], color));
    }
    if let Some((_, real)) = logliks.iter().find(|(n, _)| n == "real") {
        let q05 = crate::engines::metrics::quantile(
            &real.iter().copied().filter(|x| x.is_finite()).collect::<Vec<_>>(),
            0.05,
        );
        if q05.is_finite() {
            let x = below(q05);
            chart
                .draw_series(DashedLineSeries::new(vec![(x, 0.0), (x, 1.02)], 4, 4, BLACK.into()))
                .map_err(other)?
                .label("real 5th percentile")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLACK));
        }
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(other)?;
    root.present().map_err(other)
}

fn plot_bars(path: &Path, bars: &[(String, f64)]) -> Result<(), ReportError> {
    let root = SVGBackend::new(path, (480, 360)).into_drawing_area();
    root.fill(&WHITE).map_err(other)?;
    let mut chart = ChartBuilder::on(&root)
        .caption("support (distinct joint bins / 2^N)", ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(0f64..bars.len() as f64, 0f64..1.05f64)
        .map_err(other)?;
    chart.configure_mesh().disable_x_mesh().x_labels(0).y_desc("support").draw().map_err(other)?;
    for (i, (name, v)) in bars.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        chart
            .draw_series([Rectangle::new([(i as f64 + 0.15, 0.0), (i as f64 + 0.85, *v)], color.filled())])
            .map_err(other)?;
        chart
            .draw_series([Text::new(
                format!("{name}: {v:.2}"),
                (i as f64 + 0.15, (*v + 0.02).min(1.0)),
                ("sans-serif", 14),
            )])
            .map_err(other)?;
    }
    root.present().map_err(other)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_point_falls_in_the_widest_central_gap() {
        // Discrete positions with millimetre nudges: the boundary lies between two options.
        let v: Vec<f32> = [-0.1f32, -0.05, 0.0, 0.05, 0.1]
            .iter()
            .flat_map(|&x| (0..20).map(move |i| x + 0.0001 * i as f32))
            .collect();
        let b = split_point(&v);
        assert!([-0.025f32, 0.025].iter().any(|m| (b - m).abs() < 0.003), "{b}");
    }

    #[test]
    fn range_midpoints_split_each_dim_and_keep_a_still_one_in_one_bin() {
        let rows = [vec![0.0, 5.0, 1.0], vec![-0.8, 5.0, 3.0], vec![-0.4, 5.0, 2.0]];
        let m = range_midpoints(&rows);
        assert_eq!(m, [-0.4, 5.0, 2.0]);
        // Bins (above, above, above): (yes, no, no), (no, no, yes), (no, no, no); the still
        // dim is never above its boundary.
        assert_eq!(support(&rows, &m), 3.0 / 8.0);
    }

    #[test]
    fn support_counts_joint_bins() {
        let m = [0.0, 0.0];
        assert_eq!(support(&[vec![-1.0, -1.0], vec![-2.0, -0.5]], &m), 0.25);
        assert_eq!(support(&[vec![-1.0, -1.0], vec![1.0, 1.0], vec![1.0, -1.0], vec![-1.0, 1.0]], &m), 1.0);
    }
}
