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
use caiac_pipeline::engines::transformer::{self, TransformerSettings, TransformerShape};
use caiac_pipeline::engines::world_model::{self, TrainConfig};
use caiac_pipeline::sim::InitMode;
use caiac_pipeline::stages::augment::{self, AugmentConfig, Method};
use caiac_pipeline::stages::calibrate::{self, Calibration};
use caiac_pipeline::stages::collect::{self, CollectConfig};
use caiac_pipeline::stages::evaluate_policy::{self, EvaluatePolicyConfig};
use caiac_pipeline::stages::ingest::{self, IngestConfig};
use caiac_pipeline::stages::oracle::{self, OracleConfig};
use caiac_pipeline::stages::report::{self, ReportConfig};
use caiac_pipeline::stages::score::{self, ScoreConfig};
use caiac_pipeline::stages::train_policy::{self, TrainPolicyConfig, Variant};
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
    /// The paper's attention-mask baselines beside CAIAC (docs/METHOD.md section 12); left
    /// out, the job builds CAIAC's counterfactuals only.
    pub baselines: Option<BaselinesJob>,
    /// Downstream policies (train-policy, evaluate-policy); left out, the job stops at validate.
    pub policy: Option<PolicyJob>,
}

/// The `[baselines]` table: a transformer world model (`JOB/model_transformer`), its mask
/// scores (`JOB/influence_mask`), and per method its swap plan, counterfactuals and validation
/// in `JOB/METHOD/`, with CAIAC's augment and validate settings. The policy variants `coda`
/// and `coda-action` read `influence_mask`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BaselinesJob {
    /// `coda-action` and/or `coda`.
    pub methods: Vec<Method>,
    /// The transformer's gradient steps (the reference: 150k).
    pub steps: usize,
    /// Learning rate and batch size (default: the reference's 1e-3 and 500).
    pub lr: Option<f64>,
    pub batch_size: Option<usize>,
    pub seed: u64,
    /// The transformer's shape (default: the reference's 5 layers, 1 head, width 128,
    /// feed-forward 128).
    pub layers: usize,
    pub heads: usize,
    pub width: usize,
    pub feed_forward: usize,
    /// CoDA-action's threshold on the smoothed mask score: `spec` (the reference's for the
    /// task) or a number.
    pub threshold: Threshold,
    /// CoDA's binarization of the mask (default: the reference's for the task).
    pub component_threshold: Option<f64>,
}

impl Default for BaselinesJob {
    fn default() -> Self {
        Self {
            methods: vec![Method::CodaAction, Method::Coda],
            steps: 150_000,
            lr: None,
            batch_size: None,
            seed: 0,
            layers: TransformerShape::default().layers,
            heads: TransformerShape::default().heads,
            width: TransformerShape::default().width,
            feed_forward: TransformerShape::default().feed_forward,
            threshold: Threshold::Spec,
            component_threshold: None,
        }
    }
}

impl BaselinesJob {
    fn settings(&self) -> TransformerSettings {
        let cfg = TrainConfig {
            steps: self.steps,
            lr: self.lr,
            batch_size: self.batch_size,
            seed: self.seed,
            ..TrainConfig::default()
        };
        let shape = TransformerShape {
            layers: self.layers,
            heads: self.heads,
            width: self.width,
            feed_forward: self.feed_forward,
        };
        TransformerSettings::resolve(&cfg, shape)
    }
}

/// The `[policy]` table: which policies to train and how to evaluate them. Each (variant,
/// seed) is its own train-policy stage (`JOB/policies/VARIANT-sSEED`), each evaluation init its
/// own evaluate-policy stage (`JOB/evaluation_INIT`, every policy on the same episodes). The
/// training keys are `caiac train-policy`'s own config, flattened into the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyJob {
    pub variants: Vec<Variant>,
    pub seeds: Vec<u64>,
    /// Initial-state distributions to evaluate on (the first is the headline).
    pub eval_init: Vec<InitMode>,
    pub episodes: usize,
    pub eval_seed: u64,
    /// Kitchen: the goal tasks to evaluate (default: every goal task of the spec).
    pub eval_tasks: Vec<String>,
    /// train-policy's keys (`steps`, `batch_size`, `cf_ratio`, ...): the flags of the same name.
    #[serde(flatten)]
    pub train: TrainPolicyConfig,
}

impl Default for PolicyJob {
    fn default() -> Self {
        let e = EvaluatePolicyConfig::default();
        Self {
            variants: vec![Variant::None, Variant::Caiac, Variant::RandomSwap],
            seeds: vec![0, 1, 2],
            eval_init: vec![e.init],
            episodes: e.episodes,
            eval_seed: e.seed,
            eval_tasks: e.tasks,
            train: TrainPolicyConfig::default(),
        }
    }
}

impl PolicyJob {
    fn train_config(&self, variant: Variant, seed: u64, dir: &Path, device: tch::Device) -> TrainPolicyConfig {
        TrainPolicyConfig {
            dir: dir.to_path_buf(),
            out: dir.join("policies").join(policy_name(variant, seed)),
            variant,
            seed,
            device,
            progress: true,
            ..self.train.clone()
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

/// A stage of the job graph, declared once: `--force`, the skip decision (the fingerprint)
/// and the summary's stage list come from [`STAGES`].
#[derive(Debug)]
pub struct StageDef {
    /// The name `--force` takes and `JOB/.stages/NAME.json` records.
    pub name: &'static str,
    /// Version of what the stage writes, part of its fingerprint. Raise it with any change that
    /// alters the stage's output, so that `caiac run` after an upgrade redoes the stage (and the
    /// stages reading it) instead of keeping outputs the new code would compute differently.
    /// `jobs::killed_jobs_resume_to_the_uninterrupted_outputs` fails when the tiny job's
    /// outputs change while no version moved (tests/fixtures/stage_outputs.json).
    pub version: u32,
    /// Job-directory outputs whose content hashes join the fingerprint (an instance, e.g. one
    /// policy, adds its own).
    pub reads: &'static [&'static str],
    /// Job-directory outputs it writes (an instance adds its own).
    pub writes: &'static [&'static str],
    /// Runs libtorch on the job's device: a device other than the CPU joins the fingerprint,
    /// since results differ in the last bits.
    pub on_device: bool,
}

const fn stage_def(
    name: &'static str,
    version: u32,
    reads: &'static [&'static str],
    writes: &'static [&'static str],
    on_device: bool,
) -> StageDef {
    StageDef { name, version, reads, writes, on_device }
}

const COLLECT: StageDef = stage_def("collect", 1, &[], &["transitions"], false);
const INGEST: StageDef = stage_def("ingest", 1, &[], &["transitions"], false);
const TRAIN_MODEL: StageDef = stage_def("train-model", 1, &["transitions"], &["model"], true);
const ORACLE: StageDef = stage_def("oracle", 1, &["transitions"], &["oracle"], false);
const CALIBRATE: StageDef = stage_def("calibrate", 1, &["model", "oracle", "transitions"], &["calibration.json"], true);
const SCORE: StageDef = stage_def("score", 1, &["model", "transitions"], &["influence"], true);
const AUGMENT: StageDef =
    stage_def("augment", 2, &["transitions", "influence"], &["swap_plan", "counterfactuals"], false);
const VALIDATE: StageDef = stage_def("validate", 2, &["transitions", "counterfactuals"], &["validation"], false);
const TRAIN_TRANSFORMER: StageDef = stage_def("train-transformer", 1, &["transitions"], &[MODEL_TRANSFORMER], true);
const SCORE_MASK: StageDef =
    stage_def("score-mask", 1, &[MODEL_TRANSFORMER, "transitions"], &[train_policy::INFLUENCE_MASK], true);
/// One instance per method (`augment-baseline/coda`), writing `METHOD/swap_plan` and
/// `METHOD/counterfactuals`.
const AUGMENT_BASELINE: StageDef =
    stage_def("augment-baseline", 1, &["transitions", train_policy::INFLUENCE_MASK], &[], false);
/// One instance per method, writing `METHOD/validation`.
const VALIDATE_BASELINE: StageDef = stage_def("validate-baseline", 1, &["transitions"], &[], false);
/// The transformer's model directory in a job.
const MODEL_TRANSFORMER: &str = "model_transformer";
/// Reads the tables its variant needs, writes `policies/VARIANT-sSEED`.
const TRAIN_POLICY: StageDef = stage_def("train-policy", 1, &[], &[], true);
/// Reads the policies, writes `evaluation_INIT`.
const EVALUATE_POLICY: StageDef = stage_def("evaluate-policy", 1, &[], &[], false);
const REPORT: StageDef = stage_def(
    "report",
    1,
    &["transitions", "oracle", "influence", "counterfactuals", "validation", "calibration.json"],
    &["report"],
    false,
);

/// The stages in order (a job has `collect` or `ingest`, not both).
pub const STAGES: [&StageDef; 15] = [
    &COLLECT,
    &INGEST,
    &TRAIN_MODEL,
    &ORACLE,
    &CALIBRATE,
    &SCORE,
    &AUGMENT,
    &VALIDATE,
    &TRAIN_TRANSFORMER,
    &SCORE_MASK,
    &AUGMENT_BASELINE,
    &VALIDATE_BASELINE,
    &TRAIN_POLICY,
    &EVALUATE_POLICY,
    &REPORT,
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
        if let Some(b) = &job.baselines {
            if b.methods.is_empty() || b.methods.contains(&Method::Caiac) {
                return key(
                    "baselines.methods",
                    "lists the baselines beside CAIAC: \"coda-action\", \"coda\" (at least one)",
                );
            }
            if b.steps == 0 {
                return key("baselines.steps", "must be positive");
            }
            if b.layers == 0 || b.width == 0 || b.feed_forward == 0 || b.heads == 0 || !b.width.is_multiple_of(b.heads)
            {
                return key("baselines", "layers, width and feed_forward must be positive and heads must divide width");
            }
        }
        if let Some(p) = &job.policy {
            if p.variants.is_empty() || p.seeds.is_empty() || p.eval_init.is_empty() {
                return key("policy", "variants, seeds and eval_init each need at least one entry");
            }
            if p.train.steps == 0 || p.train.batch_size == 0 || p.episodes == 0 || p.train.log_every == 0 {
                return key("policy", "steps, batch_size, episodes and log_every must be positive");
            }
            let mask_variant = p.variants.iter().find(|v| matches!(v, Variant::Coda | Variant::CodaAction));
            if let (Some(v), None) = (mask_variant, &job.baselines) {
                return key(
                    "policy.variants",
                    &format!("`{v}` reads the mask scores of the baselines' stages: add a [baselines] table"),
                );
            }
        }
        Ok((job, spec))
    }
}

/// What `.stages/STAGE.json` records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageState {
    pub fingerprint: String,
    /// The stage's output version when it ran ([`StageDef::version`]).
    #[serde(default)]
    pub version: u32,
    pub outputs: BTreeMap<String, String>,
    pub seconds: f64,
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
/// `force`); returns the loaded job file and what each stage did. The tch stages (train-model,
/// calibrate, score, train-policy) run on `device`.
pub fn run(job_path: &Path, force: &[String], device: tch::Device) -> Result<(JobFile, Vec<StageRun>), Failure> {
    let (job, spec) = JobFile::load(job_path)?;
    if let Some(f) = force.iter().find(|f| !STAGES.iter().any(|s| s.name == f.as_str())) {
        let names: Vec<&str> = STAGES.iter().map(|s| s.name).collect();
        return Err(Failure::bad_input(format!("--force {f}: unknown stage; stages are {}", names.join(", "))));
    }
    let stages_dir = job.dir.join(".stages");
    std::fs::create_dir_all(&stages_dir).map_err(|e| Failure::bad_input(format!("{}: {e}", stages_dir.display())))?;
    // One writer per job directory: a second `caiac run` waits, then finds the stages done.
    let _lock = WriterLock::acquire(&stages_dir.join("lock"), &format!("the job directory {}", job.dir.display()))?;
    let mut r = Runner::new(&job.dir, force, &spec, device);
    source(&mut r, &job, &spec)?;
    let spec = spec_of_table(spec, &r.path("transitions"))?;
    // The stages that restore simulator states run only when there are states to restore.
    let no_simulator = simulator_missing(&spec, &r.path("transitions"))?;
    train_model(&mut r, &job, &spec)?;
    match &no_simulator {
        Some(why) => r.leave_out(&ORACLE, why),
        None => oracle_stage(&mut r, &job, &spec)?,
    }
    let theta = threshold(&mut r, &job, &spec, &no_simulator)?;
    score_stage(&mut r, &spec, &theta)?;
    augment_stage(&mut r, &job, &spec)?;
    match &no_simulator {
        Some(why) => r.leave_out(&VALIDATE, why),
        None => validate_stage(&mut r, &job, &spec)?,
    }
    if let Some(b) = &job.baselines {
        baseline_stages(&mut r, &job, b, &spec, &no_simulator)?;
    }
    let evaluations = match (&job.policy, policies_missing(&spec, &no_simulator)) {
        (None, _) => Vec::new(),
        (Some(_), Some(why)) => {
            r.leave_out(&TRAIN_POLICY, &why);
            r.leave_out(&EVALUATE_POLICY, &why);
            Vec::new()
        }
        (Some(pj), None) => policy_stages(&mut r, pj, &spec)?,
    };
    report_stage(&mut r, &job, &spec, &evaluations)?;
    Ok((job, r.finish()))
}

/// Runs the job's stage instances: decides from each one's fingerprint and recorded outputs
/// whether it is up to date, runs it when not, and records its state afterwards.
struct Runner<'a> {
    dir: PathBuf,
    stages_dir: PathBuf,
    force: &'a [String],
    env_hash: String,
    device: tch::Device,
    /// Each output is hashed (and its files verified) once per run, and again after the stage
    /// that writes it ran.
    hashes: BTreeMap<String, String>,
    runs: Vec<StageRun>,
    /// Stages that are not part of this job, with the reason (for the summary and the report).
    left_out: Vec<(String, String)>,
}

/// One run of a stage: its definition, the instance name (`train-policy/caiac-s0`; the
/// definition's name for a single-instance stage), the config parts of its fingerprint, and
/// the outputs it reads and writes beyond the definition's.
struct StageCall<'s> {
    def: &'static StageDef,
    instance: String,
    config: Vec<String>,
    reads: Vec<String>,
    writes: Vec<String>,
    body: Box<dyn FnOnce() -> Result<(), Failure> + 's>,
}

impl<'s> StageCall<'s> {
    fn new(def: &'static StageDef, config: Vec<String>, body: impl FnOnce() -> Result<(), Failure> + 's) -> Self {
        Self {
            def,
            instance: def.name.to_string(),
            config,
            reads: Vec::new(),
            writes: Vec::new(),
            body: Box::new(body),
        }
    }
}

impl<'a> Runner<'a> {
    fn new(dir: &Path, force: &'a [String], spec: &EnvSpec, device: tch::Device) -> Self {
        Self {
            dir: dir.to_path_buf(),
            stages_dir: dir.join(".stages"),
            force,
            env_hash: spec.content_hash(),
            device,
            hashes: BTreeMap::new(),
            runs: Vec::new(),
            left_out: Vec::new(),
        }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// The content hash of a job output (empty when it does not exist).
    fn hash(&mut self, name: &str) -> String {
        let path = self.path(name);
        self.hashes.entry(name.to_string()).or_insert_with(|| output_hash(&path).unwrap_or_default()).clone()
    }

    /// The fingerprint: the stage, its output version, the spec, its config, the content of
    /// what it reads and, for a tch stage, the device unless the CPU. Once a stage reruns,
    /// every later stage whose input content changed reruns too.
    fn fingerprint(&mut self, call: &StageCall) -> String {
        let mut parts = vec![call.instance.clone(), format!("v{}", call.def.version), self.env_hash.clone()];
        parts.extend(call.config.iter().cloned());
        for read in call.def.reads.iter().map(|r| r.to_string()).chain(call.reads.iter().cloned()) {
            parts.push(self.hash(&read));
        }
        if call.def.on_device && self.device != tch::Device::Cpu {
            parts.push(format!("device={:?}", self.device));
        }
        sha(&parts)
    }

    /// Runs `call` unless it is up to date and not forced.
    fn run(&mut self, call: StageCall) -> Result<(), Failure> {
        let name = call.instance.clone();
        let writes: Vec<String> =
            call.def.writes.iter().map(|w| w.to_string()).chain(call.writes.iter().cloned()).collect();
        let fingerprint = self.fingerprint(&call);
        // One state file per stage instance (`train-policy/caiac-s0` -> `train-policy_caiac-s0.json`).
        let state_path = self.stages_dir.join(format!("{}.json", name.replace('/', "_")));
        let forced = self.force.iter().any(|f| *f == name || name.starts_with(&format!("{f}/")));
        let previous: Option<StageState> =
            std::fs::read_to_string(&state_path).ok().and_then(|t| serde_json::from_str(&t).ok());
        let current = previous.is_some_and(|s| {
            s.fingerprint == fingerprint && writes.iter().all(|o| s.outputs.get(o) == Some(&self.hash(o)))
        });
        if current && !forced {
            eprintln!("[{name}] up to date, skipped");
            self.runs.push(StageRun { stage: name, skipped: true, seconds: 0.0, left_out: None });
            return Ok(());
        }
        eprintln!("[{name}] running");
        let started = std::time::Instant::now();
        (call.body)().map_err(|f| Failure { code: f.code, message: format!("stage {name}: {}", f.message) })?;
        let seconds = started.elapsed().as_secs_f64();
        for o in &writes {
            self.hashes.remove(o);
        }
        let outputs = writes.iter().map(|o| (o.clone(), self.hash(o))).collect();
        let state = StageState { fingerprint, version: call.def.version, outputs, seconds };
        write_atomic(&state_path, &json(&state)?)?;
        self.runs.push(StageRun { stage: name, skipped: false, seconds, left_out: None });
        Ok(())
    }

    fn leave_out(&mut self, def: &StageDef, why: &str) {
        eprintln!("[{}] left out: {why}", def.name);
        self.left_out.push((def.name.to_string(), why.to_string()));
    }

    /// What each stage did, the left-out ones last.
    fn finish(self) -> Vec<StageRun> {
        let mut runs = self.runs;
        runs.extend(self.left_out.into_iter().map(|(stage, why)| StageRun {
            stage,
            skipped: false,
            seconds: 0.0,
            left_out: Some(why),
        }));
        runs
    }
}

/// The source stage: `collect` simulates episodes, `ingest` reads the raw dataset (its
/// fingerprint covers the input's contents, so a changed or added raw file reruns it).
fn source(r: &mut Runner, job: &JobFile, spec: &EnvSpec) -> Result<(), Failure> {
    let out = r.path("transitions");
    match (&job.collect, &job.ingest) {
        (Some(c), _) => {
            let cfg = CollectConfig { out, progress: true, ..c.clone() };
            r.run(StageCall::new(&COLLECT, vec![json(c)?], || Ok(collect::run(spec, &cfg).map(|_| ())?)))
        }
        (None, Some(i)) => {
            let cfg = IngestConfig { out, ..i.clone() };
            let config = vec![json(i)?, input_hash(&i.input)?];
            r.run(StageCall::new(&INGEST, config, || Ok(ingest::run(spec, &cfg).map(|_| ())?)))
        }
        (None, None) => Err(Failure::bad_input("the job has no source table ([collect] or [ingest])")),
    }
}

fn train_model(r: &mut Runner, job: &JobFile, spec: &EnvSpec) -> Result<(), Failure> {
    let settings = job.train.settings(spec);
    let (data, out, device) = (r.path("transitions"), r.path("model"), r.device);
    r.run(StageCall::new(&TRAIN_MODEL, vec![json(&job.train)?], || {
        Ok(world_model::train(spec, &data, &out, &settings, device, true).map(|_| ())?)
    }))
}

fn oracle_stage(r: &mut Runner, job: &JobFile, spec: &EnvSpec) -> Result<(), Failure> {
    let cfg = OracleConfig { data: r.path("transitions"), out: r.path("oracle"), ..job.oracle.clone() };
    r.run(StageCall::new(&ORACLE, vec![json(&job.oracle)?], || Ok(oracle::run(spec, &cfg).map(|_| ())?)))
}

/// The score stage's config and its theta: calibrated against the oracle when the job asks for
/// it (the calibrate stage, written to calibration.json), else the spec's or the given number;
/// without a simulator there is no oracle, and the spec's theta stands in.
struct ScoreJob {
    cfg: ScoreConfig,
    /// The fingerprint's form of the job's `[score]` table (as the job states it).
    config: String,
    theta: f64,
}

fn threshold(
    r: &mut Runner,
    job: &JobFile,
    spec: &EnvSpec,
    no_simulator: &Option<String>,
) -> Result<ScoreJob, Failure> {
    let s = if no_simulator.is_some() && job.score.threshold == Threshold::Oracle {
        r.leave_out(&CALIBRATE, no_simulator.as_deref().unwrap_or_default());
        ScoreConfig { threshold: Threshold::Spec, ..job.score.clone() }
    } else {
        job.score.clone()
    };
    let config = json(&s)?;
    let calibrated = if s.threshold == Threshold::Oracle {
        let (model, data, oracle, out, device) =
            (r.path("model"), r.path("transitions"), r.path("oracle"), r.path("calibration.json"), r.device);
        r.run(StageCall::new(&CALIBRATE, vec![config.clone()], || {
            let c = calibrate::calibrate(spec, &model, &data, &oracle, s.actions, s.seed, s.precision, device)?;
            write_atomic(&out, &json(&c)?)
        }))?;
        Some(read_calibration(&r.path("calibration.json"))?.threshold)
    } else {
        None
    };
    let cfg = ScoreConfig {
        model_dir: r.path("model"),
        data: r.path("transitions"),
        out: r.path("influence"),
        progress: true,
        calibrated,
        device: r.device,
        ..s
    };
    let theta = cfg.theta(spec)?.value;
    Ok(ScoreJob { cfg, config, theta })
}

fn score_stage(r: &mut Runner, spec: &EnvSpec, s: &ScoreJob) -> Result<(), Failure> {
    let config = vec![s.config.clone(), s.theta.to_string()];
    r.run(StageCall::new(&SCORE, config, || Ok(score::run(spec, &s.cfg).map(|_| ())?)))
}

fn augment_stage(r: &mut Runner, job: &JobFile, spec: &EnvSpec) -> Result<(), Failure> {
    let cfg = AugmentConfig {
        data: r.path("transitions"),
        influence: r.path("influence"),
        out: r.dir.clone(),
        progress: true,
        ..job.augment.clone()
    };
    r.run(StageCall::new(&AUGMENT, vec![json(&job.augment)?], || Ok(augment::run(spec, &cfg).map(|_| ())?)))
}

fn validate_stage(r: &mut Runner, job: &JobFile, spec: &EnvSpec) -> Result<(), Failure> {
    let cfg = job.validate.clone().in_dir(&r.dir);
    r.run(StageCall::new(&VALIDATE, vec![json(&job.validate)?], || Ok(validate::run(spec, &cfg).map(|_| ())?)))
}

/// The baselines' stages: the transformer, its mask scores, and per method the augment (and,
/// with a simulator, the validate) into `JOB/METHOD/`.
fn baseline_stages(
    r: &mut Runner,
    job: &JobFile,
    b: &BaselinesJob,
    spec: &EnvSpec,
    no_simulator: &Option<String>,
) -> Result<(), Failure> {
    let settings = b.settings();
    let (data, model, device) = (r.path("transitions"), r.path(MODEL_TRANSFORMER), r.device);
    r.run(StageCall::new(&TRAIN_TRANSFORMER, vec![json(&settings)?], || {
        Ok(transformer::train(spec, &data, &model, &settings, device, true).map(|_| ())?)
    }))?;
    let score = ScoreConfig {
        model_dir: r.path(MODEL_TRANSFORMER),
        data: r.path("transitions"),
        out: r.path(train_policy::INFLUENCE_MASK),
        progress: true,
        device: r.device,
        scorer: score::Scorer::Mask,
        threshold: b.threshold,
        component_threshold: b.component_threshold,
        ..job.score.clone()
    };
    let theta = score.theta(spec)?.value;
    let config = vec![json(&score)?, theta.to_string(), format!("{:?}", score.component_threshold(spec))];
    r.run(StageCall::new(&SCORE_MASK, config, || Ok(score::run(spec, &score).map(|_| ())?)))?;
    for &method in &b.methods {
        let name = method.name();
        let cfg = AugmentConfig {
            data: r.path("transitions"),
            influence: r.path(train_policy::INFLUENCE_MASK),
            out: r.path(name),
            method,
            progress: true,
            ..job.augment.clone()
        };
        std::fs::create_dir_all(&cfg.out).map_err(|e| Failure::failed(format!("{}: {e}", cfg.out.display())))?;
        let mut call =
            StageCall::new(&AUGMENT_BASELINE, vec![json(&cfg)?], || Ok(augment::run(spec, &cfg).map(|_| ())?));
        call.instance = format!("augment-baseline/{name}");
        call.writes = vec![format!("{name}/swap_plan"), format!("{name}/counterfactuals")];
        r.run(call)?;
        if let Some(why) = no_simulator {
            r.leave_out(&VALIDATE_BASELINE, why);
            continue;
        }
        // A mask that leaves no swappable set (CoDA where the agent joins every action-free
        // component) gives an empty table: nothing to validate, and the report says so.
        let cf = Manifest::load(&r.path(&format!("{name}/counterfactuals")))
            .map_err(|e| Failure::failed(format!("{name}/counterfactuals: {e}")))?;
        if cf.rows == 0 {
            r.leave_out(&VALIDATE_BASELINE, &format!("{name}: its counterfactuals hold no windows"));
            continue;
        }
        let vcfg = ValidateConfig {
            data: r.path("transitions"),
            counterfactuals: r.path(&format!("{name}/counterfactuals")),
            out: r.path(&format!("{name}/validation")),
            ..job.validate.clone()
        };
        let mut call = StageCall::new(&VALIDATE_BASELINE, vec![json(&job.validate)?], || {
            Ok(validate::run(spec, &vcfg).map(|_| ())?)
        });
        call.instance = format!("validate-baseline/{name}");
        call.reads = vec![format!("{name}/counterfactuals")];
        call.writes = vec![format!("{name}/validation")];
        r.run(call)?;
    }
    Ok(())
}

/// Why the policy stages cannot run, if they cannot: no simulator state to evaluate in, or a
/// scene without goal-conditioned policies (fetch_cubes: TD3; franka_kitchen: skill models).
fn policies_missing(spec: &EnvSpec, no_simulator: &Option<String>) -> Option<String> {
    no_simulator.clone().or_else(|| {
        spec.simulator.as_ref().filter(|s| s.scene != "fetch_cubes" && s.scene != "franka_kitchen").map(|s| {
            format!(
                "the {} scene has no goal-conditioned policy training or evaluation yet (fetch_cubes and franka_kitchen only)",
                s.scene
            )
        })
    })
}

/// One train-policy stage per (variant, seed), then one evaluate-policy stage per init over
/// every policy (and its snapshots); returns the evaluation tables' names.
fn policy_stages(r: &mut Runner, pj: &PolicyJob, spec: &EnvSpec) -> Result<Vec<String>, Failure> {
    let mut policies = Vec::new();
    for &variant in &pj.variants {
        for &seed in &pj.seeds {
            let cfg = pj.train_config(variant, seed, &r.dir, r.device);
            let name = format!("policies/{}", policy_name(variant, seed));
            let mut call =
                StageCall::new(&TRAIN_POLICY, vec![json(&cfg)?, variant.to_string(), seed.to_string()], || {
                    let s = train_policy::run(spec, &cfg)?;
                    eprintln!("[train-policy] {} {:.0} steps/s", s.out.display(), s.steps_per_second);
                    Ok(())
                });
            call.instance = format!("train-policy/{}", policy_name(variant, seed));
            call.reads = train_policy::tables_read(variant).into_iter().map(String::from).collect();
            call.writes = vec![name.clone()];
            r.run(call)?;
            // Snapshots are evaluated with the final policies (success against steps).
            if pj.train.snapshot_every > 0 {
                for step in (pj.train.snapshot_every..pj.train.steps).step_by(pj.train.snapshot_every) {
                    policies.push(format!("{name}/{}", train_policy::snapshot_path(step).display()));
                }
            }
            policies.push(name);
        }
    }
    let mut evaluations = Vec::new();
    for &init in &pj.eval_init {
        let name = evaluation_name(init);
        let cfg = EvaluatePolicyConfig {
            policies: policies.iter().map(|n| r.path(n)).collect(),
            out: r.path(&name),
            init,
            episodes: pj.episodes,
            seed: pj.eval_seed,
            tasks: pj.eval_tasks.clone(),
        };
        let mut call = StageCall::new(&EVALUATE_POLICY, vec![json(&cfg)?, format!("{init:?}")], || {
            Ok(evaluate_policy::run(spec, &cfg).map(|_| ())?)
        });
        call.instance = format!("evaluate-policy/{}", format!("{init:?}").to_lowercase());
        call.reads = policies.clone();
        call.writes = vec![name.clone()];
        r.run(call)?;
        evaluations.push(name);
    }
    Ok(evaluations)
}

fn report_stage(r: &mut Runner, job: &JobFile, spec: &EnvSpec, evaluations: &[String]) -> Result<(), Failure> {
    let cfg =
        ReportConfig { job_name: job.name.clone(), left_out: r.left_out.clone(), ..ReportConfig::for_dir(&r.dir) };
    let config = r.left_out.iter().map(|(stage, why)| format!("{stage}: {why}")).collect();
    let mut call = StageCall::new(&REPORT, config, || Ok(report::run(spec, &cfg).map(|_| ())?));
    call.reads = evaluations.to_vec();
    if let Some(b) = &job.baselines {
        call.reads.push(train_policy::INFLUENCE_MASK.to_string());
        for m in &b.methods {
            call.reads.extend(["counterfactuals", "validation"].map(|t| format!("{}/{t}", m.name())));
        }
    }
    r.run(call)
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
