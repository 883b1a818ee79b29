//! `caiac run jobs/NAME.toml`: the stages wired into one resumable batch job.
//!
//! collect (or ingest) -> train-model -> oracle -> calibrate -> score -> augment -> validate ->
//! report, all into one job directory. A job's source is either `[collect]` (episodes simulated
//! in MuJoCo) or `[ingest]` (a user's raw dataset); the stages that need the simulator (oracle,
//! calibrate against it, validate, and the policies, which are evaluated in it) are left out
//! when the spec has no simulator or the ingested rows carry no simulator state, and the
//! summary and report say which and why; theta then comes from the spec. A job file's stage tables (`[collect]`, `[train]`, ...) are the
//! stages' own configs, so a key means what the command-line flag of the same name means and
//! takes the same default. Each stage records, in `JOB/.stages/STAGE.json`, the fingerprint of
//! its config and input contents and the content hashes of its outputs; a rerun skips a stage
//! whose fingerprint matches and whose outputs are unchanged. Every stage writes its outputs
//! atomically (temporary name, then rename) and records its state only afterwards, so a job
//! killed at any point redoes at most the interrupted stage (scoring resumes shard by shard).

use crate::Failure;
use caiac_pipeline::data::influence::Threshold;
use caiac_pipeline::data::output::WriterLock;
use caiac_pipeline::data::table::{Manifest, sha256_file};
use caiac_pipeline::engines::world_model::{self, TrainConfig};
use caiac_pipeline::sim::InitMode;
use caiac_pipeline::stages::augment::{self, AugmentConfig};
use caiac_pipeline::stages::calibrate::{self, Calibration};
use caiac_pipeline::stages::collect::{self, CollectConfig};
use caiac_pipeline::stages::evaluate_policy::{self, EvaluatePolicyConfig};
use caiac_pipeline::stages::ingest::{self, IngestConfig};
use caiac_pipeline::stages::oracle::{self, OracleConfig};
use caiac_pipeline::stages::report::{self, ReportConfig};
use caiac_pipeline::stages::score::{self, ScoreConfig};
use caiac_pipeline::stages::train_policy::{self, CfGoals, RandomGoalsFrom, TrainPolicyConfig, Variant};
use caiac_pipeline::stages::validate::{self, ValidateConfig};
use caiac_schemas::EnvSpec;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A job file (`jobs/*.toml`). Unknown keys are errors that name the key; a stage table that
/// is left out, and every key left out of one, take the stage config's defaults.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobFile {
    pub name: String,
    /// Env spec: built-in name or path.
    pub env: String,
    /// Job directory, relative to the working directory.
    pub dir: PathBuf,
    /// The job's source, exactly one of these two: `[collect]` simulates episodes in MuJoCo,
    /// `[ingest]` reads a raw dataset (`input`, relative to the working directory, or a glob; a D4RL or
    /// Minari HDF5 file or directory, or a NumPy archive).
    pub collect: Option<CollectConfig>,
    pub ingest: Option<IngestConfig>,
    #[serde(default)]
    pub train: TrainConfig,
    #[serde(default)]
    pub oracle: OracleConfig,
    #[serde(default)]
    pub score: ScoreConfig,
    #[serde(default)]
    pub augment: AugmentConfig,
    #[serde(default)]
    pub validate: ValidateConfig,
    /// Downstream policies (train-policy, evaluate-policy); left out, the job stops at validate.
    pub policy: Option<PolicyJob>,
}

/// The `[policy]` table: which policies to train and how to evaluate them. Each (variant,
/// seed) is its own train-policy stage (`JOB/policies/VARIANT-sSEED`), each evaluation init its
/// own evaluate-policy stage (`JOB/evaluation_INIT`, every policy on the same episodes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyJob {
    pub variants: Vec<Variant>,
    pub seeds: Vec<u64>,
    pub steps: usize,
    pub batch_size: usize,
    /// Counterfactual share of the batch (default by task, METHOD 9).
    pub cf_ratio: Option<f64>,
    pub her_ratio: f64,
    /// Goals of the counterfactual samples: `future` (the reference) or `mixed`.
    pub cf_goals: CfGoals,
    /// Share of samples with a random achieved goal, every variant (docs/METHOD.md section 9).
    pub random_goals: f64,
    /// Where the counterfactual samples' random goals come from: `real` or `counterfactuals`.
    pub random_goals_from: RandomGoalsFrom,
    /// TD3+BC alpha (default by task; 0 = plain TD3).
    pub bc_alpha: Option<f64>,
    pub log_every: usize,
    /// Keep the actor every this many steps (`snapshots/` in each policy directory; 0 = none).
    pub snapshot_every: usize,
    /// Initial-state distributions to evaluate on (the first is the headline).
    pub eval_init: Vec<InitMode>,
    pub episodes: usize,
    pub eval_seed: u64,
}

impl Default for PolicyJob {
    fn default() -> Self {
        let t = TrainPolicyConfig::default();
        let e = EvaluatePolicyConfig::default();
        Self {
            variants: vec![Variant::None, Variant::Caiac, Variant::RandomSwap],
            seeds: vec![0, 1, 2],
            steps: t.steps,
            batch_size: t.batch_size,
            cf_ratio: t.cf_ratio,
            her_ratio: t.her_ratio,
            cf_goals: t.cf_goals,
            random_goals: t.random_goals,
            random_goals_from: t.random_goals_from,
            bc_alpha: t.bc_alpha,
            log_every: t.log_every,
            snapshot_every: t.snapshot_every,
            eval_init: vec![e.init],
            episodes: e.episodes,
            eval_seed: e.seed,
        }
    }
}

impl PolicyJob {
    fn train_config(&self, variant: Variant, seed: u64, dir: &Path, device: tch::Device) -> TrainPolicyConfig {
        TrainPolicyConfig {
            dir: dir.to_path_buf(),
            out: dir.join("policies").join(policy_name(variant, seed)),
            variant,
            steps: self.steps,
            batch_size: self.batch_size,
            cf_ratio: self.cf_ratio,
            her_ratio: self.her_ratio,
            cf_goals: self.cf_goals,
            random_goals: self.random_goals,
            random_goals_from: self.random_goals_from,
            bc_alpha: self.bc_alpha,
            log_every: self.log_every,
            snapshot_every: self.snapshot_every,
            seed,
            device,
            progress: true,
        }
    }
}

/// A policy directory's name: `VARIANT-sSEED`.
pub fn policy_name(variant: Variant, seed: u64) -> String {
    format!("{variant}-s{seed}")
}

/// The evaluation table of one init: `evaluation_INIT`.
pub fn evaluation_name(init: InitMode) -> String {
    format!("evaluation_{}", format!("{init:?}").to_lowercase())
}

/// The stages in order (a job has `collect` or `ingest`, not both).
pub const STAGES: [&str; 11] = [
    "collect",
    "ingest",
    "train-model",
    "oracle",
    "calibrate",
    "score",
    "augment",
    "validate",
    "train-policy",
    "evaluate-policy",
    "report",
];

impl JobFile {
    /// Reads and validates a job file; errors name the file and the key.
    pub fn load(path: &Path) -> Result<(JobFile, EnvSpec), Failure> {
        let bad = |m: String| Failure::bad_input(format!("{}: {m}", path.display()));
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let job: JobFile = toml::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let spec = EnvSpec::load(&job.env).map_err(|e| bad(format!("key `env`: {e}")))?;
        let key = |key: &str, what: &str| Err(bad(format!("key `{key}`: {what}")));
        if job.dir.as_os_str().is_empty() {
            return key("dir", "is empty; name the job directory the tables go into (e.g. dir = \"out/my-job\")");
        }
        match (&job.collect, &job.ingest) {
            (Some(_), Some(_)) | (None, None) => {
                return key(
                    "collect / ingest",
                    "a job has exactly one source table: [collect] (simulate episodes in MuJoCo) or [ingest] (read a raw dataset: input = \"PATH\")",
                );
            }
            (Some(c), None) => {
                if c.episodes == 0 {
                    return key("collect.episodes", "must be positive");
                }
                if !(0.0..=1.0).contains(&c.expert_fraction) {
                    return key("collect.expert_fraction", "must be between 0 and 1");
                }
            }
            (None, Some(i)) => {
                if i.input.as_os_str().is_empty() {
                    return key(
                        "ingest.input",
                        "is required: the raw dataset's path (a D4RL .hdf5 file, a Minari dataset directory or a .npz archive)",
                    );
                }
            }
        }
        if job.train.steps == 0 {
            return key("train.steps", "must be positive");
        }
        if job.train.eval_every == 0 {
            return key("train.eval_every", "must be positive");
        }
        if job.score.actions < 2 {
            return key("score.actions", "must be at least 2");
        }
        if let Err(e) = job.augment.validate() {
            return key("augment", &e.to_string());
        }
        if let Err(e) = job.validate.check() {
            return key("validate", &format!("{e} (the flag's job-file key is the same name with `_`)"));
        }
        if let Some(p) = &job.policy {
            if p.variants.is_empty() || p.seeds.is_empty() || p.eval_init.is_empty() {
                return key("policy", "variants, seeds and eval_init each need at least one entry");
            }
            if p.steps == 0 || p.batch_size == 0 || p.episodes == 0 || p.log_every == 0 {
                return key("policy", "steps, batch_size, episodes and log_every must be positive");
            }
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

/// Content hash of a stage output: a table's manifest hash once its files are checked against
/// the manifest (so a deleted or changed part makes the stage rerun instead of being reported
/// up to date), or a file's or model's SHA-256.
fn output_hash(path: &Path) -> Option<String> {
    if Manifest::exists(path) {
        return Manifest::load_verified(path).ok().map(|m| m.content_hash());
    }
    if path.join(train_policy::WEIGHTS).exists() {
        return sha256_file(&path.join(train_policy::WEIGHTS)).ok();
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
    /// Up to date: its fingerprint and outputs matched, so it did not run again.
    pub skipped: bool,
    pub seconds: f64,
    /// Why the stage is not part of this job at all (no simulator), when it is not.
    pub left_out: Option<String>,
}

/// Canonical JSON of a stage config (its paths are not serialized), for fingerprints.
fn json<T: Serialize>(config: &T) -> Result<String, Failure> {
    serde_json::to_string(config).map_err(|e| Failure::failed(format!("a stage config does not serialize: {e}")))
}

/// Runs `job_path`'s stages in order, each only when its fingerprint changed (or it is in
/// `force`); returns the loaded job file and what each stage did. The tch stages (train-model, calibrate, score, train-policy) run on `device`; a
/// device other than the CPU joins their fingerprints, since results differ in the last bits.
pub fn run(job_path: &Path, force: &[String], device: tch::Device) -> Result<(JobFile, Vec<StageRun>), Failure> {
    let (job, spec) = JobFile::load(job_path)?;
    for f in force {
        if !STAGES.contains(&f.as_str()) {
            return Err(Failure::bad_input(format!("--force {f}: unknown stage; stages are {}", STAGES.join(", "))));
        }
    }
    let dir = job.dir.clone();
    let stages_dir = dir.join(".stages");
    std::fs::create_dir_all(&stages_dir).map_err(|e| Failure::bad_input(format!("{}: {e}", stages_dir.display())))?;
    // One writer per job directory: a second `caiac run` waits, then finds the stages done.
    let _lock = WriterLock::acquire(&stages_dir.join("lock"), &format!("the job directory {}", dir.display()))?;
    let p = |name: &str| dir.join(name);
    // Each output is hashed (and its files verified) once per run, and again after the stage
    // that writes it ran.
    let hashes: std::cell::RefCell<BTreeMap<String, String>> = Default::default();
    let h = |name: &str| -> String {
        hashes.borrow_mut().entry(name.to_string()).or_insert_with(|| output_hash(&p(name)).unwrap_or_default()).clone()
    };
    let code_version = env!("CARGO_PKG_VERSION").to_string();
    let env_hash = spec.content_hash();
    // The inputs of a tch stage: the device too, unless the CPU (so CPU fingerprints carry no device).
    let on_device = |mut inputs: Vec<String>| -> Vec<String> {
        if device != tch::Device::Cpu {
            inputs.push(format!("device={device:?}"));
        }
        inputs
    };
    let mut runs = Vec::new();
    // Once a stage reruns, every later stage's inputs may have changed: their fingerprints
    // include the input hashes, so they rerun exactly when an input's content changed.
    let mut stage = |name: &str,
                     inputs: Vec<String>,
                     outputs: &[&str],
                     body: &mut dyn FnMut() -> Result<(), Failure>|
     -> Result<(), Failure> {
        let mut parts = vec![name.to_string(), code_version.clone(), env_hash.clone()];
        parts.extend(inputs);
        let fingerprint = sha(&parts);
        // One state file per stage instance (`train-policy/caiac-s0` -> `train-policy_caiac-s0.json`).
        let state_path = stages_dir.join(format!("{}.json", name.replace('/', "_")));
        let forced = force.iter().any(|f| f == name || name.starts_with(&format!("{f}/")));
        let previous: Option<StageState> =
            std::fs::read_to_string(&state_path).ok().and_then(|t| serde_json::from_str(&t).ok());
        let current = previous
            .as_ref()
            .is_some_and(|s| s.fingerprint == fingerprint && outputs.iter().all(|o| s.outputs.get(*o) == Some(&h(o))));
        if current && !forced {
            eprintln!("[{name}] up to date, skipped");
            runs.push(StageRun { stage: name.to_string(), skipped: true, seconds: 0.0, left_out: None });
            return Ok(());
        }
        eprintln!("[{name}] running");
        let started = std::time::Instant::now();
        body().map_err(|f| Failure { code: f.code, message: format!("stage {name}: {}", f.message) })?;
        let seconds = started.elapsed().as_secs_f64();
        for o in outputs {
            hashes.borrow_mut().remove(*o);
        }
        let outputs = outputs.iter().map(|o| (o.to_string(), h(o))).collect();
        let state = StageState { fingerprint, outputs, seconds };
        write_atomic(&state_path, &json(&state)?)?;
        runs.push(StageRun { stage: name.to_string(), skipped: false, seconds, left_out: None });
        Ok(())
    };

    match (&job.collect, &job.ingest) {
        (Some(c), _) => {
            let collect_cfg = CollectConfig { out: p("transitions"), progress: true, ..c.clone() };
            stage("collect", vec![json(c)?], &["transitions"], &mut || {
                Ok(collect::run(&spec, &collect_cfg).map(|_| ())?)
            })?;
        }
        (None, Some(i)) => {
            // The fingerprint covers the input's contents, so a changed or added raw file reruns it.
            let ingest_cfg = IngestConfig { out: p("transitions"), ..i.clone() };
            stage("ingest", vec![json(i)?, input_hash(&i.input)?], &["transitions"], &mut || {
                Ok(ingest::run(&spec, &ingest_cfg).map(|_| ())?)
            })?;
        }
        (None, None) => return Err(Failure::bad_input("the job has no source table ([collect] or [ingest])")),
    }
    let spec = spec_of_table(spec, &p("transitions"))?;
    // The stages that restore simulator states run only when there are states to restore.
    let no_simulator = simulator_missing(&spec, &p("transitions"))?;
    // The policies train and roll out in the fetch_cubes scene only.
    let no_policies = no_simulator.clone().or_else(|| {
        spec.simulator.as_ref().filter(|s| s.scene != "fetch_cubes").map(|s| {
            format!(
                "the {} scene has no goal-conditioned policy training or evaluation yet (fetch_cubes only)",
                s.scene
            )
        })
    });
    let mut left_out: Vec<(String, String)> = Vec::new();
    let mut leave_out = |stage: &str, why: &Option<String>| {
        let why = why.clone().unwrap_or_default();
        eprintln!("[{stage}] left out: {why}");
        left_out.push((stage.to_string(), why));
    };

    let settings = job.train.settings(&spec);
    stage("train-model", on_device(vec![json(&job.train)?, h("transitions")]), &["model"], &mut || {
        Ok(world_model::train(&spec, &p("transitions"), &p("model"), &settings, device, true).map(|_| ())?)
    })?;

    let oracle_cfg = OracleConfig { data: p("transitions"), out: p("oracle"), ..job.oracle.clone() };
    if no_simulator.is_some() {
        leave_out("oracle", &no_simulator);
    } else {
        stage("oracle", vec![json(&job.oracle)?, h("transitions")], &["oracle"], &mut || {
            Ok(oracle::run(&spec, &oracle_cfg).map(|_| ())?)
        })?;
    }

    // theta: calibrated against the oracle when the job asks for it (written to
    // calibration.json, the calibrate stage's output), else the spec's or the given number;
    // without a simulator there is no oracle, and the spec's theta stands in.
    let score_job = if no_simulator.is_some() && job.score.threshold == Threshold::Oracle {
        leave_out("calibrate", &no_simulator);
        ScoreConfig { threshold: Threshold::Spec, ..job.score.clone() }
    } else {
        job.score.clone()
    };
    let s = &score_job;
    let calibrated = if s.threshold == Threshold::Oracle {
        stage(
            "calibrate",
            on_device(vec![json(s)?, h("model"), h("oracle"), h("transitions")]),
            &["calibration.json"],
            &mut || {
                let c = calibrate::calibrate(
                    &spec,
                    &p("model"),
                    &p("transitions"),
                    &p("oracle"),
                    s.actions,
                    s.seed,
                    s.precision,
                    device,
                )?;
                write_atomic(&p("calibration.json"), &json(&c)?)
            },
        )?;
        Some(read_calibration(&p("calibration.json"))?.threshold)
    } else {
        None
    };
    let score_cfg = ScoreConfig {
        model_dir: p("model"),
        data: p("transitions"),
        out: p("influence"),
        progress: true,
        calibrated,
        device,
        ..s.clone()
    };
    let theta = score_cfg.theta(&spec)?;
    let score_inputs = on_device(vec![json(s)?, h("model"), h("transitions"), theta.value.to_string()]);
    stage("score", score_inputs, &["influence"], &mut || Ok(score::run(&spec, &score_cfg).map(|_| ())?))?;

    let augment_cfg = AugmentConfig {
        data: p("transitions"),
        influence: p("influence"),
        out: dir.clone(),
        progress: true,
        ..job.augment.clone()
    };
    stage(
        "augment",
        vec![json(&job.augment)?, h("transitions"), h("influence")],
        &["swap_plan", "counterfactuals"],
        &mut || Ok(augment::run(&spec, &augment_cfg).map(|_| ())?),
    )?;

    let validate_cfg = job.validate.clone().in_dir(&dir);
    if no_simulator.is_some() {
        leave_out("validate", &no_simulator);
    } else {
        stage(
            "validate",
            vec![json(&job.validate)?, h("transitions"), h("counterfactuals")],
            &["validation"],
            &mut || Ok(validate::run(&spec, &validate_cfg).map(|_| ())?),
        )?;
    }

    let mut evaluations = Vec::new();
    if job.policy.is_some() && no_policies.is_some() {
        leave_out("train-policy", &no_policies);
        leave_out("evaluate-policy", &no_policies);
    } else if let Some(pj) = &job.policy {
        let mut policies = Vec::new();
        for &variant in &pj.variants {
            for &seed in &pj.seeds {
                let cfg = pj.train_config(variant, seed, &dir, device);
                let name = format!("policies/{}", policy_name(variant, seed));
                let mut inputs = on_device(vec![json(&cfg)?, variant.to_string(), seed.to_string()]);
                inputs.extend(train_policy::tables_read(variant).into_iter().map(h));
                stage(&format!("train-policy/{}", policy_name(variant, seed)), inputs, &[&name], &mut || {
                    let s = train_policy::run(&spec, &cfg)?;
                    eprintln!("[train-policy] {} {:.0} steps/s", s.out.display(), s.steps_per_second);
                    Ok(())
                })?;
                // Snapshots are evaluated with the final policies (success against steps).
                if pj.snapshot_every > 0 {
                    for step in (pj.snapshot_every..pj.steps).step_by(pj.snapshot_every) {
                        policies.push(format!("{name}/{}", train_policy::snapshot_path(step).display()));
                    }
                }
                policies.push(name);
            }
        }
        for &init in &pj.eval_init {
            let name = evaluation_name(init);
            let cfg = EvaluatePolicyConfig {
                policies: policies.iter().map(|n| p(n)).collect(),
                out: p(&name),
                init,
                episodes: pj.episodes,
                seed: pj.eval_seed,
            };
            let mut inputs = vec![json(&cfg)?, format!("{init:?}")];
            inputs.extend(policies.iter().map(|n| h(n)));
            stage(&format!("evaluate-policy/{}", format!("{init:?}").to_lowercase()), inputs, &[&name], &mut || {
                Ok(evaluate_policy::run(&spec, &cfg).map(|_| ())?)
            })?;
            evaluations.push(name);
        }
    }

    let mut inputs: Vec<String> =
        ["transitions", "oracle", "influence", "counterfactuals", "validation", "calibration.json"]
            .iter()
            .map(|n| h(n))
            .collect();
    inputs.extend(evaluations.iter().map(|n| h(n)));
    inputs.extend(left_out.iter().map(|(stage, why)| format!("{stage}: {why}")));
    stage("report", inputs, &["report"], &mut || {
        let cfg =
            ReportConfig { job_name: job.name.clone(), left_out: left_out.clone(), ..ReportConfig::for_dir(&dir) };
        Ok(report::run(&spec, &cfg).map(|_| ())?)
    })?;
    runs.extend(left_out.into_iter().map(|(stage, why)| StageRun {
        stage,
        skipped: false,
        seconds: 0.0,
        left_out: Some(why),
    }));
    Ok((job, runs))
}

/// The spec the job's transitions were written for: the job's own, or the job's spec for the
/// dataset's tasks when ingest chose them (a recorded name `NAME[task,...]`).
fn spec_of_table(spec: EnvSpec, transitions: &Path) -> Result<EnvSpec, Failure> {
    let recorded = Manifest::load(transitions)
        .ok()
        .and_then(|m| m.metadata.get(caiac_schemas::metadata::ENV_NAME).cloned())
        .unwrap_or_default();
    match spec.for_recorded_name(&recorded) {
        Some(derived) => derived.map_err(|e| Failure::bad_input(format!("{}: {e}", transitions.display()))),
        None => Ok(spec),
    }
}

/// Why the simulator stages cannot run on this job's transitions, if they cannot: the spec
/// declares no simulator, or the rows carry no simulator state (`qpos`, `qvel`), as ingested
/// datasets usually do not.
fn simulator_missing(spec: &EnvSpec, transitions: &Path) -> Result<Option<String>, Failure> {
    if spec.simulator.is_none() {
        return Ok(Some(format!("env spec `{}` declares no simulator", spec.name)));
    }
    let manifest = Manifest::load(transitions)?;
    let Some(first) = manifest.file_paths(transitions).into_iter().next() else {
        return Ok(Some(format!("{} has no files", transitions.display())));
    };
    let schema = caiac_pipeline::data::table::file_schema(&first)?;
    let has = |c: &str| schema.field_with_name(c).is_ok();
    if has(caiac_schemas::transitions::QPOS) && has(caiac_schemas::transitions::QVEL) {
        Ok(None)
    } else {
        Ok(Some(format!("{} carries no simulator state (qpos, qvel columns)", transitions.display())))
    }
}

/// Content hash of a job's raw input: the file's SHA-256, or for a directory (a Minari
/// dataset) the hash over every file's relative path and SHA-256, in path order; for a glob,
/// the hash over every match's path and content hash, so a file added to the glob reruns ingest.
fn input_hash(input: &Path) -> Result<String, Failure> {
    let bad = |e: String| Failure::bad_input(format!("key `ingest.input`: {}: {e}", input.display()));
    let matches = ingest::expand_inputs(input).map_err(|e| bad(e.message))?;
    if matches.len() == 1 && matches[0] == input {
        return path_hash(input);
    }
    let mut parts = Vec::new();
    for m in &matches {
        parts.push(m.display().to_string());
        parts.push(path_hash(m)?);
    }
    Ok(sha(&parts))
}

/// SHA-256 of one input file, or of a directory's files (relative path and hash, path order).
fn path_hash(input: &Path) -> Result<String, Failure> {
    let bad = |e: String| Failure::bad_input(format!("key `ingest.input`: {}: {e}", input.display()));
    if input.is_file() {
        return sha256_file(input).map_err(|e| bad(e.to_string()));
    }
    if !input.is_dir() {
        return Err(bad("no such file or directory".to_string()));
    }
    let mut files = Vec::new();
    let mut todo = vec![input.to_path_buf()];
    while let Some(d) = todo.pop() {
        for entry in std::fs::read_dir(&d).map_err(|e| bad(e.to_string()))? {
            let path = entry.map_err(|e| bad(e.to_string()))?.path();
            if path.is_dir() {
                todo.push(path);
            } else {
                files.push(path);
            }
        }
    }
    files.sort();
    let mut parts = Vec::new();
    for f in files {
        parts.push(f.strip_prefix(input).unwrap_or(&f).display().to_string());
        parts.push(sha256_file(&f).map_err(|e| bad(e.to_string()))?);
    }
    Ok(sha(&parts))
}

fn write_atomic(path: &Path, text: &str) -> Result<(), Failure> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).map_err(|e| Failure::failed(format!("{}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| Failure::failed(format!("{}: {e}", path.display())))
}

fn read_calibration(path: &Path) -> Result<Calibration, Failure> {
    let text = std::fs::read_to_string(path).map_err(|e| Failure::failed(format!("{}: {e}", path.display())))?;
    serde_json::from_str(&text).map_err(|e| Failure::failed(format!("{}: {e}", path.display())))
}

/// The one-screen summary at the end of `caiac run`.
pub fn print_summary(job: &JobFile, runs: &[StageRun], seconds: f64) {
    println!("job `{}` finished in {:.1} s; directory {}", job.name, seconds, job.dir.display());
    for r in runs {
        println!(
            "  {:<12} {}",
            r.stage,
            match (&r.left_out, r.skipped) {
                (Some(why), _) => format!("left out: {why}"),
                (None, true) => "up to date".to_string(),
                (None, false) => format!("{:.1} s", r.seconds),
            }
        );
    }
    let summary = std::fs::read_to_string(job.dir.join("report/summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
    if let Some(s) = summary {
        println!(
            "  influence ROC AUC {} (vs the paper's 7 cm ground truth {}) at theta {} ({})",
            s["influence"]["auc_objects"],
            s["influence"]["auc_proximity"],
            s["influence"]["threshold"],
            s["influence"]["threshold_source"]
        );
        println!("  counterfactual rows {}, swaps {}", s["augment"]["counterfactual_rows"], s["augment"]["swaps"]);
        for m in s["validation"]["methods"].as_array().into_iter().flatten() {
            println!(
                "  {:<12} median log-lik {:.1}, above real 5%: {:.2}",
                m["method"].as_str().unwrap_or("?"),
                m["median"].as_f64().unwrap_or(f64::NAN),
                m["above_real_q05"].as_f64().unwrap_or(f64::NAN)
            );
        }
        for v in s["support"]["values"].as_array().into_iter().flatten() {
            println!(
                "  support ({}) {:.3}",
                v["data"].as_str().unwrap_or("?"),
                v["support"].as_f64().unwrap_or(f64::NAN)
            );
        }
        println!("  report: {}", job.dir.join("report/index.md").display());
    }
}
