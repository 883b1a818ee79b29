//! Deterministic rollouts of trained policies in the MuJoCo scene (docs/METHOD.md section 9):
//! `caiac evaluate-policy`.
//!
//! Each policy runs `episodes` episodes from initial states drawn with `init` (`independent`
//! is pick&lift's out-of-distribution test for data collected in `line`); rollout `i` of every
//! policy starts from the same state (seed `(seed, i)`), so variants are compared on the same
//! episodes. Per episode: `success` = reward 0 at any step, `final_success` = reward 0 at the
//! last step, and the return. The evaluation table holds one row per (policy, episode).

use crate::data::table::{OutputKind, TableError, TableOptions, TableWriter, check_output};
use crate::engines::td3::{self, LoadedPolicy};
use crate::rng::Rng;
use crate::sim::{self, FetchEnv, InitMode, Policy, run_episode};
use arrow::array::{ArrayRef, BooleanArray, Float32Array, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};
use caiac_schemas::EnvSpec;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The flags of `caiac evaluate-policy`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct EvaluatePolicyConfig {
    /// Policy directories written by train-policy (one or more).
    #[arg(long = "policy", required = true, num_args = 1..)]
    #[serde(skip)]
    pub policies: Vec<PathBuf>,
    /// Evaluation table directory to write.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    /// How initial states are drawn: cube positions (pick&lift's OOD test: independent), or
    /// the kitchen's `reset` state or `ood` starts (other tasks done with probability 0.5).
    #[arg(long, value_enum, default_value_t = EvaluatePolicyConfig::default().init)]
    pub init: InitMode,
    /// Episodes per policy (METHOD 9: 50).
    #[arg(long, default_value_t = EvaluatePolicyConfig::default().episodes)]
    pub episodes: usize,
    /// Seed of the evaluation episodes' initial states (kept apart from collection seeds).
    #[arg(long, default_value_t = EvaluatePolicyConfig::default().seed)]
    pub seed: u64,
    /// Kitchen: evaluate these goal tasks only (default: every goal task of the spec).
    #[arg(long = "task")]
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tasks: Vec<String>,
}

impl Default for EvaluatePolicyConfig {
    fn default() -> Self {
        Self {
            policies: vec![],
            out: PathBuf::new(),
            init: InitMode::Independent,
            episodes: 50,
            seed: 1_000_003,
            tasks: Vec::new(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    #[error("{0}")]
    Config(String),
    #[error("{0}")]
    Table(#[from] TableError),
    #[error("libtorch: {}", crate::error::torch_message(.0))]
    Torch(#[from] tch::TchError),
    #[error("{0}")]
    Sim(String),
}

crate::blame!(EvaluateError { user: [Config], wrapped: [Table] });

/// Success rates of one policy.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyScore {
    pub policy: String,
    pub variant: String,
    pub seed: u64,
    pub success: f64,
    pub final_success: f64,
    pub mean_return: f64,
}

/// The evaluation table's schema.
pub fn evaluation_schema(spec: &EnvSpec, init: InitMode) -> Arc<Schema> {
    let mut meta = caiac_schemas::transitions::table_metadata("evaluation", spec, "evaluate-policy");
    meta.insert("caiac.evaluation.init".into(), format!("{init:?}").to_lowercase());
    Arc::new(
        Schema::new(vec![
            Field::new("policy", DataType::Utf8, false),
            Field::new("variant", DataType::Utf8, false),
            Field::new("seed", DataType::UInt64, false),
            // The gradient steps the policy was trained for (a snapshot's: its step).
            Field::new("steps", DataType::UInt64, false),
            // A row id over the whole table (policy k's rollout i is k * episodes + i).
            Field::new("episode", DataType::UInt64, false),
            // The rollout's initial-state index: the same start for every policy.
            Field::new("rollout", DataType::UInt64, false),
            Field::new("success", DataType::Boolean, false),
            Field::new("final_success", DataType::Boolean, false),
            Field::new("return", DataType::Float32, false),
        ])
        .with_metadata(meta),
    )
}

/// A policy's name in the table: its directory's name, and for a snapshot
/// (`POLICY/snapshots/step-N`) `POLICY/step-N`.
fn policy_name(dir: &Path) -> String {
    let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    match dir.parent() {
        Some(parent) if name(parent) == td3::SNAPSHOTS => {
            parent.parent().map_or_else(|| name(dir), |policy| format!("{}/{}", name(policy), name(dir)))
        }
        _ => name(dir),
    }
}

/// The trained actor as a simulator policy.
struct Greedy<'a>(&'a LoadedPolicy);

impl Policy for Greedy<'_> {
    fn reset(&mut self) {}
    fn act(&mut self, obs: &[f32], desired_goal: &[f32], _rng: &mut Rng) -> [f32; 4] {
        let a = self.0.act(obs, desired_goal);
        std::array::from_fn(|k| a.get(k).copied().unwrap_or(0.0))
    }
}

pub mod kitchen;

/// Runs `caiac evaluate-policy`; returns the per-policy scores. Kitchen specs roll out skill
/// models ([`kitchen`]).
pub fn run(spec: &EnvSpec, cfg: &EvaluatePolicyConfig) -> Result<Vec<PolicyScore>, EvaluateError> {
    if crate::kitchen::is_kitchen(spec) {
        return kitchen::run(spec, cfg);
    }
    if !cfg.tasks.is_empty() {
        return Err(EvaluateError::Config("--task is for kitchen specs (one goal task per episode)".into()));
    }
    if cfg.init.is_kitchen() {
        return Err(EvaluateError::Config(format!(
            "--init {:?} is a kitchen init; the cube scene takes uniform, line or independent",
            cfg.init
        )));
    }
    let inputs: Vec<&Path> = cfg.policies.iter().map(PathBuf::as_path).collect();
    let _lock = check_output(&cfg.out, OutputKind::Table("evaluation"), &inputs)?;
    if cfg.episodes == 0 {
        return Err(EvaluateError::Config("--episodes must be positive".into()));
    }
    let task = sim::task_for_spec(spec).map_err(|e| EvaluateError::Config(e.0))?;
    // Load and check every policy before any rollout.
    let mut loaded = Vec::new();
    for dir in &cfg.policies {
        let card = td3::load_card(dir)?;
        if card.env_hash != spec.content_hash() {
            return Err(EvaluateError::Config(format!(
                "{}: trained for env spec `{}` (hash {}), not `{}`; pass the spec it was trained on",
                dir.display(),
                card.env,
                &card.env_hash[..12.min(card.env_hash.len())],
                spec.name
            )));
        }
        let policy = LoadedPolicy::load(
            &dir.join(td3::WEIGHTS),
            &card.td3,
            card.obs_norm.clone(),
            card.goal_norm.clone(),
            spec.action_dim,
        )?;
        let name = policy_name(dir);
        loaded.push((name, card, policy));
    }
    let model = sim::load_model(task.n_cubes).map_err(|e| EvaluateError::Sim(e.to_string()))?;
    let schema = evaluation_schema(spec, cfg.init);
    let mut writer = TableWriter::create(&cfg.out, "evaluation", schema.clone(), TableOptions::default())?;
    let mut scores = Vec::new();
    for (k, (name, card, policy)) in loaded.iter().enumerate() {
        let mut env = FetchEnv::new(&model, task).map_err(|e| EvaluateError::Sim(e.to_string()))?;
        let (mut success, mut final_success, mut returns) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..cfg.episodes {
            let mut any = false;
            let summary = run_episode(&mut env, &mut Greedy(policy), cfg.init, cfg.seed, i as u64, |t| {
                any |= t.reward == 0.0;
            });
            success.push(any);
            final_success.push(summary.success);
            returns.push(summary.return_);
        }
        let n = cfg.episodes;
        let columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec![name.as_str(); n])),
            Arc::new(StringArray::from(vec![card.variant.to_string(); n])),
            Arc::new(UInt64Array::from(vec![card.seed; n])),
            Arc::new(UInt64Array::from(vec![card.steps as u64; n])),
            Arc::new(UInt64Array::from_iter_values((0..n as u64).map(|i| (k * n) as u64 + i))),
            Arc::new(UInt64Array::from_iter_values(0..n as u64)),
            Arc::new(BooleanArray::from(success.clone())),
            Arc::new(BooleanArray::from(final_success.clone())),
            Arc::new(Float32Array::from(returns.clone())),
        ];
        let batch = RecordBatch::try_new(schema.clone(), columns)
            .map_err(|e| EvaluateError::Sim(format!("internal error: evaluation batch: {e}")))?;
        writer.write_episodes(&batch)?;
        let rate = |v: &[bool]| v.iter().filter(|&&b| b).count() as f64 / n as f64;
        scores.push(PolicyScore {
            policy: name.clone(),
            variant: card.variant.to_string(),
            seed: card.seed,
            success: rate(&success),
            final_success: rate(&final_success),
            mean_return: returns.iter().map(|&r| r as f64).sum::<f64>() / n as f64,
        });
    }
    writer.set_stat("scores", serde_json::to_value(&scores).expect("scores serialize"));
    writer.finish()?;
    Ok(scores)
}
