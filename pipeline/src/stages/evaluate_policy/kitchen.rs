//! `caiac evaluate-policy` on a kitchen spec: skill models rolled out in the Franka-Kitchen
//! model, one goal task per episode (docs/METHOD.md section 13, "Evaluation").
//!
//! `--task` restricts the tasks evaluated (each keeps its index `j` among the evaluated ones).
//! Episode `i` of task `j` starts from the reset state (`--init reset`) or, with `--init ood`,
//! with each other goal task's element at its goal state with probability 0.5, drawn from
//! `(seed, j * episodes + i)`: every policy meets the same starts. The goal is the start's
//! object positions with the task's element at its goal. Every `K` steps the policy draws
//! `z ~ p(z | s, g)` and executes the `K` decoded actions; the episode ends when the task is
//! complete (FrankaKitchen-v1's threshold) or after the spec's episode length (280).

use super::{EvaluateError, EvaluatePolicyConfig, PolicyScore, policy_name};
use crate::data::table::{OutputKind, TableOptions, TableWriter, check_output};
use crate::engines::skill::{self, SkillCard, SkillModel};
use crate::kitchen::{GoalTask, SkillLayout, goal_tasks};
use crate::rng::Rng;
use crate::sim::InitMode;
use crate::sim::kitchen::{KitchenEnv, KitchenModel, task_complete, task_goal};
use arrow::array::{ArrayRef, BooleanArray, Float32Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};
use caiac_schemas::EnvSpec;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The kitchen evaluation table's schema: the cube table's columns with the episode's task and
/// the steps it ran.
pub fn kitchen_evaluation_schema(spec: &EnvSpec, init: InitMode) -> Arc<Schema> {
    let base = super::evaluation_schema(spec, init);
    let mut fields: Vec<Field> = base.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.push(Field::new("task", DataType::Utf8, false));
    fields.push(Field::new("env_steps", DataType::UInt32, false));
    Arc::new(Schema::new(fields).with_metadata(base.metadata().clone()))
}

/// One rollout's outcome.
struct Outcome {
    success: bool,
    steps: u32,
}

/// Rolls out `model` on `task` from the start of `(seed, rollout)`.
fn rollout(
    env: &mut KitchenEnv<'_>,
    spec: &EnvSpec,
    layout: &SkillLayout,
    tasks: &[GoalTask],
    task: &GoalTask,
    model: &SkillModel,
    init: InitMode,
    (seed, rollout): (u64, u64),
) -> Outcome {
    let mut rng = Rng::for_episode(seed, rollout);
    env.reset();
    if init == InitMode::Ood {
        for other in tasks.iter().filter(|t| t.name != task.name) {
            if rng.next_f64() < 0.5 {
                env.set_object_joints(&other.source, task_goal(&other.name).unwrap_or(&[]));
            }
        }
    }
    // The prior's samples of this rollout, the same for every policy.
    tch::manual_seed((crate::rng::episode_seed(seed, rollout) >> 1) as i64);
    let canonical = |obs: &[f64]| spec.canonical_of(&obs.iter().map(|&v| v as f32).collect::<Vec<_>>());
    let mut obs = env.observation();
    let goal = layout.task_goal(&canonical(&obs), task);
    let max_steps = spec.episode_length.unwrap_or(280);
    let mut steps = 0u32;
    while (steps as usize) < max_steps {
        let actions = model.act(&layout.state(&canonical(&obs)), &goal);
        for a in actions {
            obs = env.step(&a);
            steps += 1;
            if task_complete(&task.name, &task.source, &obs) {
                return Outcome { success: true, steps };
            }
            if steps as usize >= max_steps {
                break;
            }
        }
    }
    Outcome { success: false, steps }
}

/// Runs `caiac evaluate-policy` on a kitchen spec.
pub(super) fn run(spec: &EnvSpec, cfg: &EvaluatePolicyConfig) -> Result<Vec<PolicyScore>, EvaluateError> {
    let inputs: Vec<&Path> = cfg.policies.iter().map(PathBuf::as_path).collect();
    let _lock = check_output(&cfg.out, OutputKind::Table("evaluation"), &inputs)?;
    crate::ensure!(cfg.episodes > 0, EvaluateError::Config, "--episodes must be positive");
    crate::ensure!(
        cfg.init.is_kitchen(),
        EvaluateError::Config,
        "--init {:?} is the cube scene's; kitchen specs evaluate from `reset` or `ood`",
        cfg.init
    );
    let mut tasks = goal_tasks(spec).map_err(EvaluateError::Config)?;
    if let Some(unknown) = cfg.tasks.iter().find(|t| !tasks.iter().any(|g| &g.name == *t)) {
        return Err(EvaluateError::Config(format!(
            "--task `{unknown}` is not a goal task of env spec `{}` (expected one of {})",
            spec.name,
            tasks.iter().map(|t| format!("`{}`", t.name)).collect::<Vec<_>>().join(", ")
        )));
    }
    let all = tasks.clone();
    if !cfg.tasks.is_empty() {
        tasks.retain(|t| cfg.tasks.contains(&t.name));
    }
    crate::ensure!(!tasks.is_empty(), EvaluateError::Config, "env spec `{}` has no goal tasks to evaluate", spec.name);
    let layout = SkillLayout::of(spec);
    // Load and check every policy before any rollout.
    let mut loaded: Vec<(String, SkillCard, SkillModel)> = Vec::new();
    for dir in &cfg.policies {
        let card = skill::load_card(dir)?;
        crate::ensure!(
            card.env_hash == spec.content_hash(),
            EvaluateError::Config,
            "{}: trained for env spec `{}`, not `{}`; pass the spec it was trained on",
            dir.display(),
            card.env,
            spec.name
        );
        let model = skill::load(dir, &card, spec.action_dim, tch::Device::Cpu)?;
        loaded.push((policy_name(dir), card, model));
    }
    let assets = crate::sim::kitchen::default_assets_dir();
    let kitchen = KitchenModel::load(&assets).map_err(|e| EvaluateError::Sim(e.to_string()))?;
    let schema = kitchen_evaluation_schema(spec, cfg.init);
    let mut writer = TableWriter::create(&cfg.out, "evaluation", schema.clone(), TableOptions::default())?;
    let mut scores = Vec::new();
    let per_policy = (tasks.len() * cfg.episodes) as u64;
    for (k, (name, card, model)) in loaded.iter().enumerate() {
        let mut env = KitchenEnv::new(&kitchen);
        let (mut success, mut steps, mut task_names) = (Vec::new(), Vec::new(), Vec::new());
        for (j, task) in tasks.iter().enumerate() {
            for i in 0..cfg.episodes {
                let r = (j * cfg.episodes + i) as u64;
                let o = rollout(&mut env, spec, &layout, &all, task, model, cfg.init, (cfg.seed, r));
                success.push(o.success);
                steps.push(o.steps);
                task_names.push(task.name.clone());
            }
        }
        let n = success.len();
        let columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec![name.as_str(); n])),
            Arc::new(StringArray::from(vec![card.variant.to_string(); n])),
            Arc::new(UInt64Array::from(vec![card.seed; n])),
            Arc::new(UInt64Array::from(vec![card.steps as u64; n])),
            Arc::new(UInt64Array::from_iter_values((0..n as u64).map(|i| k as u64 * per_policy + i))),
            Arc::new(UInt64Array::from_iter_values(0..n as u64)),
            Arc::new(BooleanArray::from(success.clone())),
            Arc::new(BooleanArray::from(success.clone())),
            Arc::new(Float32Array::from_iter_values(success.iter().map(|&s| s as u8 as f32))),
            Arc::new(StringArray::from(task_names)),
            Arc::new(UInt32Array::from(steps)),
        ];
        let batch = RecordBatch::try_new(schema.clone(), columns)
            .map_err(|e| EvaluateError::Sim(format!("internal error: evaluation batch: {e}")))?;
        writer.write_episodes(&batch)?;
        let rate = success.iter().filter(|&&b| b).count() as f64 / n as f64;
        scores.push(PolicyScore {
            policy: name.clone(),
            variant: card.variant.to_string(),
            seed: card.seed,
            success: rate,
            final_success: rate,
            mean_return: rate,
        });
        for (task, of) in tasks.iter().zip(success.chunks(cfg.episodes)) {
            let done = of.iter().filter(|&&b| b).count();
            eprintln!("[evaluate-policy] {name} {}: {done}/{}", task.name, of.len());
        }
    }
    writer.set_stat("scores", serde_json::to_value(&scores).expect("scores serialize"));
    writer.set_stat("tasks", serde_json::json!(tasks.iter().map(|t| &t.name).collect::<Vec<_>>()));
    writer.finish()?;
    Ok(scores)
}
