//! `caiac run jobs/NAME.toml`: the stages wired into one resumable batch job.
//!
//! collect -> train-model -> oracle -> calibrate -> score -> augment -> validate -> report, all
//! into one job directory. Each stage records, in `JOB/.stages/STAGE.json`, the fingerprint of
//! its config and input contents and the content hashes of its outputs; a rerun skips a stage
//! whose fingerprint matches and whose outputs are unchanged. Every stage writes its outputs
//! atomically (temporary name, then rename) and records its state only afterwards, so a job
//! killed at any point redoes at most the interrupted stage (scoring resumes shard by shard).

use caiac_pipeline::stages::augment::{self, AugmentConfig};
use caiac_pipeline::stages::calibrate;
use caiac_pipeline::stages::collect::{self, CollectConfig};
use caiac_pipeline::engines::world_model::{self as model, TrainConfig};
use caiac_pipeline::stages::oracle::{self, OracleConfig};
use caiac_pipeline::stages::report::{self, ReportConfig};
use caiac_pipeline::engines::scoring::Precision;
use caiac_pipeline::stages::score::{self, ScoreConfig};
use caiac_pipeline::data::table::{Manifest, TableOptions, sha256_file};
use caiac_pipeline::stages::validate::{self, ValidateConfig};
use caiac_schemas::EnvSpec;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A job file (`jobs/*.toml`). Unknown keys are errors that name the key.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobFile {
    pub name: String,
    /// Env spec: built-in name or path.
    pub env: String,
    /// Job directory, relative to the working directory.
    pub dir: PathBuf,
    pub collect: CollectStage,
    #[serde(default)]
    pub train: TrainStage,
    #[serde(default)]
    pub oracle: OracleStage,
    #[serde(default)]
    pub score: ScoreStage,
    #[serde(default)]
    pub augment: AugmentStage,
    #[serde(default)]
    pub validate: ValidateStage,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectStage {
    pub episodes: u64,
    #[serde(default = "half")]
    pub expert_fraction: f64,
    #[serde(default = "tenth")]
    pub expert_noise: f64,
    #[serde(default)]
    pub seed: u64,
    /// `uniform`, `line` or `independent`; default: the task's.
    #[serde(default)]
    pub init: Option<String>,
    #[serde(default = "rows_per_file")]
    pub rows_per_file: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainStage {
    pub steps: usize,
    pub batch_size: Option<usize>,
    pub lr: Option<f64>,
    pub eval_every: usize,
    pub seed: u64,
}
impl Default for TrainStage {
    fn default() -> Self {
        TrainStage { steps: 20_000, batch_size: None, lr: None, eval_every: 1000, seed: 0 }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OracleStage {
    pub sample: usize,
    pub actions: usize,
    pub epsilon: f64,
    pub seed: u64,
}
impl Default for OracleStage {
    fn default() -> Self {
        OracleStage { sample: 2000, actions: 32, epsilon: 1e-4, seed: 0 }
    }
}

/// `threshold`: a number, `"spec"` (the env spec's) or `"oracle"` (calibrated).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScoreStage {
    pub actions: usize,
    pub seed: u64,
    pub threshold: toml::Value,
    /// `f32` (default), `bf16x3` or `bf16` (see `caiac score --precision`); the oracle
    /// calibration scores at the same precision. Left out of the stage fingerprint when f32,
    /// so job directories made before the key existed stay current: their influence tables
    /// keep the previous scorer's f32 output (within 4e-5 of the current one on the demo).
    #[serde(default, skip_serializing_if = "is_f32")]
    pub precision: Precision,
}
impl Default for ScoreStage {
    fn default() -> Self {
        ScoreStage { actions: 64, seed: 0, threshold: toml::Value::String("oracle".into()), precision: Precision::F32 }
    }
}
fn is_f32(p: &Precision) -> bool {
    *p == Precision::F32
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentStage {
    pub window: u32,
    pub stride: Option<u32>,
    pub copies: u32,
    pub swap_prob: f64,
    pub seed: u64,
    pub memory_mib: usize,
}
impl Default for AugmentStage {
    fn default() -> Self {
        AugmentStage { window: 1, stride: None, copies: 1, swap_prob: 1.0, seed: 0, memory_mib: 1024 }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidateStage {
    pub sample: usize,
    pub rollouts: usize,
    pub action_noise: f64,
    pub ridge: f64,
    pub seed: u64,
}
impl Default for ValidateStage {
    fn default() -> Self {
        ValidateStage { sample: 200, rollouts: 50, action_noise: 0.05, ridge: 1e-6, seed: 0 }
    }
}

fn half() -> f64 {
    0.5
}
fn tenth() -> f64 {
    0.1
}
fn rows_per_file() -> usize {
    TableOptions::default().rows_per_file
}

/// The stages in order.
pub const STAGES: [&str; 8] = ["collect", "train-model", "oracle", "calibrate", "score", "augment", "validate", "report"];

impl JobFile {
    /// Reads and validates a job file; errors name the file and the key.
    pub fn load(path: &Path) -> Result<(JobFile, EnvSpec), String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let job: JobFile = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        let spec = EnvSpec::load(&job.env).map_err(|e| format!("{}: key `env`: {e}", path.display()))?;
        let bad = |key: &str, what: &str| Err(format!("{}: key `{key}`: {what}", path.display()));
        if job.collect.episodes == 0 {
            return bad("collect.episodes", "must be positive");
        }
        if !(0.0..=1.0).contains(&job.collect.expert_fraction) {
            return bad("collect.expert_fraction", "must be between 0 and 1");
        }
        if let Some(init) = &job.collect.init
            && !["uniform", "line", "independent"].contains(&init.as_str())
        {
            return bad("collect.init", "expected uniform, line or independent");
        }
        if job.train.steps == 0 || job.train.eval_every == 0 {
            return bad("train.steps", "steps and eval_every must be positive");
        }
        if job.score.actions < 2 {
            return bad("score.actions", "must be at least 2");
        }
        match &job.score.threshold {
            toml::Value::String(s) if s == "oracle" || s == "spec" => {}
            toml::Value::Float(f) if f.is_finite() => {}
            toml::Value::Integer(_) => {}
            _ => return bad("score.threshold", "expected a number, \"spec\" or \"oracle\""),
        }
        if job.augment.window == 0 || job.augment.copies == 0 || !(0.0..=1.0).contains(&job.augment.swap_prob) {
            return bad("augment", "window and copies must be positive, swap_prob between 0 and 1");
        }
        if job.validate.sample == 0 || job.validate.rollouts < 2 {
            return bad("validate.sample", "sample must be positive and rollouts at least 2");
        }
        Ok((job, spec))
    }
}

/// What `.stages/STAGE.json` records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StageState {
    fingerprint: String,
    outputs: BTreeMap<String, String>,
    seconds: f64,
}

/// Content hash of a stage output: a table's manifest hash, or a file's or model's SHA-256.
fn output_hash(path: &Path) -> Option<String> {
    if path.join("manifest.json").exists() {
        return Manifest::load(path).ok().map(|m| m.content_hash());
    }
    if path.join("model.safetensors").exists() {
        return sha256_file(&path.join("model.safetensors")).ok();
    }
    if path.join("summary.json").exists() {
        return sha256_file(&path.join("summary.json")).ok();
    }
    if path.is_file() {
        return sha256_file(path).ok();
    }
    None
}

fn sha(parts: &[String]) -> String {
    let mut h = Sha256::new();
    for p in parts {
        h.update(p.as_bytes());
        h.update([0]);
    }
    hex::encode(h.finalize())
}

/// Stage timings and outcomes, for the summary.
#[derive(Debug, Clone, Serialize)]
pub struct StageRun {
    pub stage: String,
    pub skipped: bool,
    pub seconds: f64,
}

pub type StageResult = Result<(), (i32, String)>;

fn bad(m: impl std::fmt::Display) -> (i32, String) {
    (2, m.to_string())
}
fn fail(m: impl std::fmt::Display) -> (i32, String) {
    (1, m.to_string())
}

/// Runs a job; `force` names stages to redo even when current. Returns the loaded job file and
/// what each stage did.
pub fn run(job_path: &Path, force: &[String]) -> Result<(JobFile, Vec<StageRun>), (i32, String)> {
    let (job, spec) = JobFile::load(job_path).map_err(bad)?;
    for f in force {
        if !STAGES.contains(&f.as_str()) {
            return Err(bad(format!("--force {f}: unknown stage; stages are {}", STAGES.join(", "))));
        }
    }
    let dir = job.dir.clone();
    let stages_dir = dir.join(".stages");
    std::fs::create_dir_all(&stages_dir).map_err(|e| fail(format!("{}: {e}", stages_dir.display())))?;
    let p = |name: &str| dir.join(name);
    let h = |name: &str| output_hash(&p(name)).unwrap_or_default();
    let code_version = env!("CARGO_PKG_VERSION").to_string();
    let env_hash = spec.content_hash();
    let mut runs = Vec::new();
    // Once a stage reruns, every later stage's inputs may have changed: their fingerprints
    // include the input hashes, so they rerun exactly when an input's content changed.
    let mut stage = |name: &str, inputs: Vec<String>, outputs: &[&str], body: &mut dyn FnMut() -> StageResult| -> Result<(), (i32, String)> {
        let mut parts = vec![name.to_string(), code_version.clone(), env_hash.clone()];
        parts.extend(inputs);
        let fingerprint = sha(&parts);
        let state_path = stages_dir.join(format!("{name}.json"));
        let previous: Option<StageState> = std::fs::read_to_string(&state_path).ok().and_then(|t| serde_json::from_str(&t).ok());
        let current = previous.as_ref().is_some_and(|s| {
            s.fingerprint == fingerprint && outputs.iter().all(|o| s.outputs.get(*o).is_some_and(|h| Some(h.clone()) == output_hash(&p(o))))
        });
        if current && !force.iter().any(|f| f == name) {
            eprintln!("[{name}] up to date, skipped");
            runs.push(StageRun { stage: name.to_string(), skipped: true, seconds: 0.0 });
            return Ok(());
        }
        eprintln!("[{name}] running");
        let started = std::time::Instant::now();
        body().map_err(|(code, m)| (code, format!("stage {name}: {m}")))?;
        let seconds = started.elapsed().as_secs_f64();
        let outputs = outputs.iter().map(|o| (o.to_string(), output_hash(&p(o)).unwrap_or_default())).collect();
        let state = StageState { fingerprint, outputs, seconds };
        let tmp = state_path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&state).expect("serializes")).map_err(|e| fail(format!("{}: {e}", tmp.display())))?;
        std::fs::rename(&tmp, &state_path).map_err(|e| fail(format!("{}: {e}", state_path.display())))?;
        runs.push(StageRun { stage: name.to_string(), skipped: false, seconds });
        Ok(())
    };

    let c = &job.collect;
    stage("collect", vec![json(c)], &["transitions"], &mut || {
        let init = match c.init.as_deref() {
            None => None,
            Some("line") => Some(caiac_pipeline::sim::InitMode::Line),
            Some("independent") => Some(caiac_pipeline::sim::InitMode::Independent),
            Some(_) => Some(caiac_pipeline::sim::InitMode::Uniform),
        };
        let cfg = CollectConfig {
            episodes: c.episodes,
            expert_fraction: c.expert_fraction,
            expert_noise: c.expert_noise,
            seed: c.seed,
            init,
            out: p("transitions"),
            table: TableOptions { rows_per_file: c.rows_per_file.max(1), rows_per_group: TableOptions::default().rows_per_group },
            progress: true,
        };
        collect::run(&spec, &cfg).map(|_| ()).map_err(|e| match e {
            collect::CollectError::Config(m) => bad(m),
            other => fail(other),
        })
    })?;

    let t = &job.train;
    stage("train-model", vec![json(t), h("transitions")], &["model"], &mut || {
        let mut cfg = TrainConfig::for_spec(&spec, t.steps);
        if let Some(lr) = t.lr {
            cfg.lr = lr;
        }
        if let Some(b) = t.batch_size {
            cfg.batch_size = b;
        }
        cfg.eval_every = t.eval_every;
        cfg.seed = t.seed;
        model::train(&spec, &p("transitions"), &p("model"), &cfg, tch::Device::Cpu, true).map(|_| ()).map_err(|e| match e {
            model::ModelError::Config(m) => bad(m),
            other => fail(other),
        })
    })?;

    let o = &job.oracle;
    stage("oracle", vec![json(o), h("transitions")], &["oracle"], &mut || {
        let cfg = OracleConfig { data: p("transitions"), sample: o.sample, actions: o.actions, epsilon: o.epsilon, seed: o.seed, out: p("oracle") };
        oracle::run(&spec, &cfg).map(|_| ()).map_err(|e| match e {
            oracle::OracleError::Config(m) => bad(m),
            other => fail(other),
        })
    })?;

    let s = &job.score;
    stage("calibrate", vec![json(s), h("model"), h("oracle"), h("transitions")], &["calibration.json"], &mut || {
        let threshold = match &s.threshold {
            toml::Value::String(m) if m == "oracle" => {
                let c = calibrate::calibrate(&spec, &p("model"), &p("transitions"), &p("oracle"), s.actions, s.seed, s.precision, tch::Device::Cpu).map_err(fail)?;
                serde_json::to_value(&c).expect("serializes")
            }
            toml::Value::String(_) => serde_json::json!({ "threshold": spec.influence.threshold, "source": "spec" }),
            v => serde_json::json!({ "threshold": v.as_float().or(v.as_integer().map(|i| i as f64)), "source": "job file" }),
        };
        write_atomic(&p("calibration.json"), &serde_json::to_string_pretty(&threshold).expect("serializes"))
    })?;
    let theta = read_threshold(&p("calibration.json"))?;

    stage("score", vec![json(s), h("model"), h("transitions"), theta.to_string()], &["influence"], &mut || {
        let cfg = ScoreConfig {
            model_dir: p("model"),
            data: p("transitions"),
            out: p("influence"),
            actions: s.actions,
            batch_states: 256,
            seed: s.seed,
            partition: None,
            precision: s.precision,
            device: tch::Device::Cpu,
            progress: true,
            threshold: Some(theta),
        };
        score::run(&spec, &cfg).map(|_| ()).map_err(|e| match e {
            score::ScoreError::Config(m) => bad(m),
            other => fail(other),
        })
    })?;

    let a = &job.augment;
    stage("augment", vec![json(a), h("transitions"), h("influence")], &["swap_plan", "counterfactuals"], &mut || {
        let cfg = AugmentConfig {
            data: p("transitions"),
            influence: p("influence"),
            out: dir.clone(),
            window: a.window,
            stride: a.stride,
            copies: a.copies,
            swap_prob: a.swap_prob,
            seed: a.seed,
            threshold: None,
            memory_limit: a.memory_mib.max(16) << 20,
            plan_block_candidates: None,
            options: TableOptions::default(),
            progress: true,
        };
        augment::run(&spec, &cfg).map(|_| ()).map_err(|e| match e {
            augment::AugmentError::Config(m) => bad(m),
            other => fail(other),
        })
    })?;

    let v = &job.validate;
    stage("validate", vec![json(v), h("transitions"), h("counterfactuals")], &["validation"], &mut || {
        let cfg = ValidateConfig { data: p("transitions"), counterfactuals: p("counterfactuals"), out: p("validation"), sample: v.sample, rollouts: v.rollouts, action_noise: v.action_noise, ridge: v.ridge, seed: v.seed };
        validate::run(&spec, &cfg).map(|_| ()).map_err(|e| match e {
            validate::ValidateError::Config(m) => bad(m),
            other => fail(other),
        })
    })?;

    let inputs: Vec<String> = ["transitions", "oracle", "influence", "counterfactuals", "validation", "calibration.json"].iter().map(|n| h(n)).collect();
    stage("report", inputs, &["report"], &mut || {
        let cfg = ReportConfig { job_dir: dir.clone(), job_name: job.name.clone(), support_sample: 1000, seed: 0 };
        report::run(&spec, &cfg).map(|_| ()).map_err(fail)
    })?;
    Ok((job, runs))
}

fn write_atomic(path: &Path, text: &str) -> StageResult {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).map_err(|e| fail(format!("{}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| fail(format!("{}: {e}", path.display())))
}

fn read_threshold(path: &Path) -> Result<f64, (i32, String)> {
    let text = std::fs::read_to_string(path).map_err(|e| fail(format!("{}: {e}", path.display())))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| fail(format!("{}: {e}", path.display())))?;
    v["threshold"].as_f64().ok_or_else(|| fail(format!("{}: no numeric `threshold`", path.display())))
}

/// Canonical JSON of a stage config, for fingerprints.
fn json<T: Serialize>(config: &T) -> String {
    serde_json::to_string(config).expect("stage configs serialize")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_precision_keeps_the_score_fingerprint_of_job_files_without_the_key() {
        let stage = |text: &str| -> ScoreStage { toml::from_str(text).expect("a valid [score] table") };
        let base = "actions = 64\nseed = 0\nthreshold = \"oracle\"\n";
        // The fingerprint a job directory recorded before `precision` existed.
        let before = r#"{"actions":64,"seed":0,"threshold":"oracle"}"#;
        assert_eq!(json(&stage(base)), before);
        assert_eq!(json(&stage(&format!("{base}precision = \"f32\"\n"))), before);
        let bf16 = stage(&format!("{base}precision = \"bf16\"\n"));
        assert_eq!(bf16.precision, Precision::Bf16);
        assert_ne!(json(&bf16), before);
        assert!(toml::from_str::<ScoreStage>(&format!("{base}precision = \"f16\"\n")).is_err());
    }
}
