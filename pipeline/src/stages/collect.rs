//! Collect: run scripted experts and a uniform random policy in our MuJoCo scene and write
//! the transitions table, with simulator state (`qpos`, `qvel`, `next_qpos`, `next_qvel`).
//!
//! Episode `i` is fully determined by `(seed, i)`: its initial state, its policy (expert or
//! random) and any policy randomness come from [`Rng::for_episode`]. Episodes run in parallel
//! with rayon (one shared model, one `MjData` per worker) in chunks, and are written in episode
//! order, so the table is identical whatever the thread count.
//!
//! `--partition i/n` ([`run_partition`]) collects a contiguous i-th of n shares of the
//! episodes into a staged table `.NAME.partial/part-I-of-N`; the partition that finds every
//! share staged (with the same run's fingerprint) writes the table by feeding the staged rows
//! to the writer in the batches an unpartitioned run writes, so the files are the same bytes.
//!
//! Expert episodes are spread evenly: episode `i` is an expert episode when
//! `floor((i+1) F) > floor(i F)` for expert fraction `F`, so exactly `floor(N F)` of `N`
//! episodes are expert ones (paper: push 30%, pick&lift 50%).
//!
//! In the `franka_kitchen` scene (the `kitchen-minari` spec) every episode starts from the
//! environment's reset state and runs `episode_length` steps or until every goal task is
//! complete; rewards and termination follow FrankaKitchen-v1 (docs/METHOD.md section 10). An
//! expert episode runs the scripted controllers of `sim::kitchen_expert` over the spec's goal
//! tasks that have a script, in an order shuffled per episode, with Gaussian action noise of
//! `expert_noise`; the others are uniform random actions (the paper adds random-action data
//! to the expert data for the world model). With `demos` (`--demo`), expert episodes are
//! single-task demonstrations instead, taken in turn: one scripted task from the reset state
//! with chosen elements already at their goal states (`microwave with slide cabinet`), ending
//! when the task is complete (the kitchen downstream's motivating experiment, docs/METHOD.md
//! section 13). The table's source and stats record the demonstrations.

use crate::data::episodes::{Episode, episodes_to_batch};
use crate::data::partition::{parse_partition, partition_range};
use crate::data::table::{
    Manifest, OutputKind, TableError, TableOptions, TableWriter, check_output, io_err, read_file, sibling,
};
use crate::rng::Rng;
use crate::sim::kitchen::{self, KitchenEnv};
use crate::sim::kitchen_expert::{KitchenExpert, KitchenTask};
use crate::sim::{self, FetchEnv, InitMode, PickLiftExpert, Policy, PushExpert, RandomPolicy, SimModel, TaskKind};
use arrow::array::RecordBatch;
use caiac_schemas::{EnvSpec, TransitionsLayout};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::time::Instant;

/// What to collect: the flags of `caiac collect` and the `[collect]` table of a job file, with
/// one set of defaults ([`Default`]) for both.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct CollectConfig {
    /// Episodes to collect.
    #[arg(long, default_value_t = CollectConfig::default().episodes)]
    pub episodes: u64,
    /// Fraction of episodes run by the scripted expert, in [0, 1]; the rest use the uniform
    /// random policy (push reference: 0.3; pick&lift: 0.5).
    #[arg(long, default_value_t = CollectConfig::default().expert_fraction)]
    pub expert_fraction: f64,
    /// Standard deviation of Gaussian noise added to the expert's actions. Without noise the
    /// expert's action is nearly its previous one (visible as the grip velocity in the state),
    /// so a world model cannot tell the action's effect from the state's.
    #[arg(long, default_value_t = CollectConfig::default().expert_noise)]
    pub expert_noise: f64,
    #[arg(long, default_value_t = CollectConfig::default().seed)]
    pub seed: u64,
    /// Initial cube placement; default: the task's (push: uniform, pick&lift: line).
    #[arg(long, value_enum)]
    pub init: Option<InitMode>,
    /// Kitchen: single-task demonstrations instead of the all-tasks script, `TASK` or
    /// `TASK with OTHER+OTHER` (those tasks' elements start at their goal states, e.g.
    /// `microwave with slide cabinet`: the microwave opened with the cabinet already open).
    /// Expert episodes take them in turn; each ends when its task is complete.
    #[arg(long = "demo")]
    pub demos: Vec<String>,
    /// Start a new Parquet file after this many rows (files end on episode boundaries).
    #[arg(long, default_value_t = CollectConfig::default().rows_per_file)]
    pub rows_per_file: usize,
    /// End a row group after this many rows (on an episode boundary).
    #[arg(long, default_value_t = CollectConfig::default().rows_per_group)]
    pub rows_per_group: usize,
    /// Output table directory.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    /// Show a progress bar on stderr (hidden when stderr is not a terminal).
    #[arg(skip = true)]
    #[serde(skip)]
    pub progress: bool,
    /// Collect only partition i of n (0-based) of the episodes, e.g. 0/4; other processes
    /// collect the rest, and the one that completes the set writes the table.
    #[arg(long, value_parser = parse_partition)]
    #[serde(skip)]
    pub partition: Option<(usize, usize)>,
}

impl Default for CollectConfig {
    fn default() -> Self {
        let table = TableOptions::default();
        CollectConfig {
            episodes: 1000,
            expert_fraction: 0.3,
            expert_noise: 0.1,
            seed: 0,
            init: None,
            demos: Vec::new(),
            rows_per_file: table.rows_per_file,
            rows_per_group: table.rows_per_group,
            out: PathBuf::new(),
            progress: false,
            partition: None,
        }
    }
}

impl CollectConfig {
    /// File and row-group sizes of the output table.
    pub fn table(&self) -> TableOptions {
        TableOptions { rows_per_file: self.rows_per_file, rows_per_group: self.rows_per_group }
    }
}

/// Why collection failed.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error("{0}")]
    Config(String),
    #[error("simulator: {0}")]
    Sim(String),
    #[error("{0}")]
    Table(#[from] TableError),
    /// A failure of ours (a bug or a library failure), not of the input.
    #[error("internal error: {0}")]
    Internal(String),
}

crate::blame!(CollectError { user: [Config], wrapped: [Table] });

/// Facts about a collection run (also stored in the manifest's stats).
#[derive(Debug, Clone, Serialize)]
pub struct CollectSummary {
    pub episodes: u64,
    pub transitions: u64,
    pub expert_episodes: u64,
    pub expert_successes: u64,
    pub random_successes: u64,
    pub seconds: f64,
    pub env_steps_per_second: f64,
    /// Kitchen only: per goal task, (name, random episodes, expert episodes) that completed it.
    pub tasks_completed: Vec<(String, u64, u64)>,
}

/// Whether episode `i` uses the expert, for expert fraction `f`.
pub fn is_expert_episode(i: u64, f: f64) -> bool {
    ((i + 1) as f64 * f).floor() > (i as f64 * f).floor()
}

/// One collected episode and whether it ended in success.
struct Collected {
    episode: Episode,
    expert: bool,
    success: bool,
    /// Kitchen only: per goal task of the spec, whether the episode completed it.
    tasks_completed: Vec<bool>,
    /// Kitchen only: an expert episode that did what it was scripted to ([`Counts`]).
    demonstration: bool,
}

fn collect_episode(env: &mut FetchEnv<'_>, spec: &EnvSpec, cfg: &CollectConfig, init: InitMode, i: u64) -> Collected {
    let expert = is_expert_episode(i, cfg.expert_fraction);
    let mut policy: Box<dyn Policy> = match (expert, env.task().kind) {
        (false, _) => Box::new(RandomPolicy),
        (true, TaskKind::Push) => Box::new(PushExpert::with_noise(cfg.expert_noise)),
        (true, TaskKind::PickLift) => Box::new(PickLiftExpert::with_noise(cfg.expert_noise)),
    };
    let steps = env.task().max_steps;
    let mut ep = Episode { episode: i, ..Default::default() };
    let summary = sim::run_episode(env, policy.as_mut(), init, cfg.seed, i, |tr| {
        ep.achieved_goal.extend(spec.achieved_goal(&tr.obs));
        ep.next_achieved_goal.extend(spec.achieved_goal(&tr.next_obs));
        ep.reward.push(tr.reward);
        ep.terminated.push(false);
        ep.truncated.push(ep.reward.len() == steps);
        ep.obs.extend_from_slice(&tr.obs);
        // The env clips actions to the box; record what was applied.
        ep.action.extend(sim::clip_action(tr.action));
        ep.next_obs.extend_from_slice(&tr.next_obs);
        ep.qpos.extend_from_slice(&tr.state.qpos);
        ep.qvel.extend_from_slice(&tr.state.qvel);
        ep.next_qpos.extend_from_slice(&tr.next_state.qpos);
        ep.next_qvel.extend_from_slice(&tr.next_state.qvel);
    });
    for _ in 0..steps {
        ep.desired_goal.extend_from_slice(&summary.desired_goal);
    }
    Collected { episode: ep, expert, success: summary.success, tasks_completed: Vec::new(), demonstration: false }
}

/// Source-observation indices of each goal task of a kitchen spec (its goal groups, in order),
/// for checking completion on the simulator's 59-dim observation.
fn kitchen_tasks(spec: &EnvSpec) -> Result<Vec<(String, Vec<usize>)>, CollectError> {
    let tasks = crate::kitchen::goal_tasks(spec).map_err(CollectError::Config)?;
    Ok(tasks.into_iter().map(|t| (t.name, t.source)).collect())
}

/// A single-task kitchen demonstration ([`CollectConfig::demos`]): the scripted task and the
/// tasks (name, observation indices) whose elements start at their goal states.
#[derive(Debug, Clone)]
struct Demo {
    task: KitchenTask,
    /// The task as the spec's goal task (name, observation indices).
    goal: (String, Vec<usize>),
    start: Vec<(String, Vec<usize>)>,
}

/// Parses `TASK` or `TASK with OTHER+OTHER` against the spec's goal tasks.
fn parse_demo(text: &str, tasks: &[(String, Vec<usize>)]) -> Result<Demo, CollectError> {
    let (task, start) = match text.split_once(" with ") {
        Some((t, s)) => (t.trim(), s.split('+').map(str::trim).collect::<Vec<_>>()),
        None => (text.trim(), Vec::new()),
    };
    let names = || tasks.iter().map(|(n, _)| format!("`{n}`")).collect::<Vec<_>>().join(", ");
    let find = |name: &str| {
        tasks.iter().find(|(n, _)| n == name).cloned().ok_or_else(|| {
            CollectError::Config(format!(
                "--demo `{text}`: `{name}` is not a goal task of the env spec (expected one of {}; form: `TASK` or `TASK with OTHER+OTHER`)",
                names()
            ))
        })
    };
    let goal = find(task)?;
    let script = KitchenTask::from_name(task).ok_or_else(|| {
        CollectError::Config(format!(
            "--demo `{text}`: `{task}` has no scripted controller (microwave, kettle, light switch, slide cabinet)"
        ))
    })?;
    let start = start.into_iter().map(find).collect::<Result<Vec<_>, _>>()?;
    Ok(Demo { task: script, goal, start })
}

/// The spec's goal tasks that have a scripted controller, in the spec's order.
fn scripted_tasks(tasks: &[(String, Vec<usize>)]) -> Vec<KitchenTask> {
    tasks.iter().filter_map(|(name, _)| KitchenTask::from_name(name)).collect()
}

/// One kitchen episode, scripted or random (module docs), as table rows.
fn collect_kitchen_episode(
    env: &mut KitchenEnv<'_>,
    spec: &EnvSpec,
    tasks: &[(String, Vec<usize>)],
    demos: &[Demo],
    cfg: &CollectConfig,
    steps: usize,
    i: u64,
) -> Collected {
    let mut rng = Rng::for_episode(cfg.seed, i);
    let expert = is_expert_episode(i, cfg.expert_fraction);
    let rows = if expert && !demos.is_empty() {
        // The j-th expert episode runs demonstration j (in turn) and ends with its task.
        let j = (i as f64 * cfg.expert_fraction).floor() as usize % demos.len();
        let demo = &demos[j];
        // The controller reads the arm's state when made: make it in the reset state, not in
        // the previous episode's last one.
        env.reset();
        let mut controller = KitchenExpert::new(env, &[demo.task]).expect("checked in run");
        let noise = cfg.expert_noise;
        kitchen::run_episode_from(env, &demo.start, std::slice::from_ref(&demo.goal), steps, |env| {
            let mut action = controller.act(env);
            for a in action.iter_mut() {
                *a = (*a as f64 + noise * rng.normal()).clamp(-1.0, 1.0) as f32;
            }
            action
        })
    } else if expert {
        let mut order = scripted_tasks(tasks);
        rng.shuffle(&mut order);
        env.reset();
        let mut controller = KitchenExpert::new(env, &order).expect("checked in run");
        let noise = cfg.expert_noise;
        kitchen::run_episode(env, tasks, steps, |env| {
            let mut action = controller.act(env);
            for a in action.iter_mut() {
                *a = (*a as f64 + noise * rng.normal()).clamp(-1.0, 1.0) as f32;
            }
            action
        })
    } else {
        kitchen::random_episode(env, tasks, steps, &mut rng)
    };
    let completed: Vec<bool> =
        tasks.iter().map(|(name, idx)| rows.iter().any(|r| kitchen::task_complete(name, idx, &r.next_obs))).collect();
    let canonical = |obs: &[f64]| spec.canonical_of(&obs.iter().map(|&v| v as f32).collect::<Vec<_>>());
    let desired: Vec<f32> =
        tasks.iter().flat_map(|(name, _)| kitchen::task_goal(name).unwrap_or(&[]).iter().map(|&g| g as f32)).collect();
    let mut ep = Episode { episode: i, ..Default::default() };
    let n = rows.len();
    for (k, r) in rows.into_iter().enumerate() {
        let (obs, next) = (canonical(&r.obs), canonical(&r.next_obs));
        if spec.goal.is_some() {
            ep.achieved_goal.extend(spec.achieved_goal(&obs));
            ep.next_achieved_goal.extend(spec.achieved_goal(&next));
            ep.desired_goal.extend_from_slice(&desired);
        }
        ep.obs.extend(obs);
        ep.next_obs.extend(next);
        ep.action.extend(r.action);
        ep.reward.push(r.reward);
        ep.terminated.push(r.terminated);
        ep.truncated.push(!r.terminated && k + 1 == n);
        ep.qpos.extend(r.state.qpos);
        ep.qvel.extend(r.state.qvel);
        ep.next_qpos.extend(r.next_state.qpos);
        ep.next_qvel.extend(r.next_state.qvel);
    }
    let success = ep.terminated.last().copied().unwrap_or(false);
    let demonstration = expert && if demos.is_empty() { completed.iter().any(|&c| c) } else { success };
    Collected { episode: ep, expert, success, tasks_completed: completed, demonstration }
}

/// A worker's environment: one per rayon thread, over the shared model of the spec's scene.
enum Worker<'m> {
    Fetch(FetchEnv<'m>),
    Kitchen(KitchenEnv<'m>),
}

/// What a collection run needs before simulating: the scene, the task or kitchen tasks, and
/// the table's layout, schema and batch sizes.
struct Plan<'s> {
    spec: &'s EnvSpec,
    scene: SimModel,
    tasks: Vec<(String, Vec<usize>)>,
    demos: Vec<Demo>,
    init: InitMode,
    max_steps: usize,
    layout: TransitionsLayout,
    schema: arrow::datatypes::SchemaRef,
    /// Episodes per written batch (one row group) and per parallel chunk.
    per_group: usize,
    per_chunk: u64,
}

/// Episode counts of a run or a share of one.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
struct Counts {
    transitions: u64,
    expert_episodes: u64,
    expert_successes: u64,
    random_successes: u64,
    /// Kitchen: per goal task, episodes that completed it (random, expert).
    tasks_completed: Vec<[u64; 2]>,
    /// Kitchen: the demonstrations, expert episodes that completed what they were scripted to
    /// do (a single-task demonstration: its task; the all-tasks script: any task).
    #[serde(default)]
    demonstrations: Vec<u64>,
}

impl Counts {
    fn add(&mut self, other: &Counts) {
        self.transitions += other.transitions;
        self.expert_episodes += other.expert_episodes;
        self.expert_successes += other.expert_successes;
        self.random_successes += other.random_successes;
        self.demonstrations.extend_from_slice(&other.demonstrations);
        for (a, b) in self.tasks_completed.iter_mut().zip(&other.tasks_completed) {
            a[0] += b[0];
            a[1] += b[1];
        }
    }
}

fn plan<'s>(spec: &'s EnvSpec, cfg: &CollectConfig) -> Result<Plan<'s>, CollectError> {
    if !(0.0..=1.0).contains(&cfg.expert_fraction) {
        return Err(CollectError::Config(format!(
            "--expert-fraction is {}, expected a number in [0, 1]",
            cfg.expert_fraction
        )));
    }
    if !(cfg.expert_noise >= 0.0 && cfg.expert_noise.is_finite()) {
        return Err(CollectError::Config(format!(
            "--expert-noise is {}, expected a non-negative number",
            cfg.expert_noise
        )));
    }
    if cfg.episodes == 0 {
        return Err(CollectError::Config("--episodes must be at least 1".into()));
    }
    // The spec's scene, loaded and checked against the spec once (not inside a worker).
    let scene = SimModel::for_spec(spec).map_err(|e| CollectError::Config(e.to_string()))?;
    let (task, tasks, demos) = match &scene {
        SimModel::Fetch { task, .. } => {
            if !cfg.demos.is_empty() {
                return Err(CollectError::Config(format!(
                    "--demo is for the kitchen; env spec `{}` runs the {} scene",
                    spec.name,
                    spec.simulator.as_ref().map_or("", |s| s.scene.as_str())
                )));
            }
            if let Some(init) = cfg.init.filter(|i| i.is_kitchen()) {
                return Err(CollectError::Config(format!(
                    "--init {init:?} is a kitchen init; the cube scene takes uniform, line or independent"
                )));
            }
            (Some(*task), Vec::new(), Vec::new())
        }
        SimModel::Kitchen { model, .. } => {
            let tasks = kitchen_tasks(spec)?;
            let demos = cfg.demos.iter().map(|d| parse_demo(d, &tasks)).collect::<Result<Vec<_>, _>>()?;
            let scripted = scripted_tasks(&tasks);
            if cfg.expert_fraction > 0.0 {
                if scripted.is_empty() {
                    return Err(CollectError::Config(format!(
                        "--expert-fraction is {}, but none of env spec `{}`'s goal tasks has a scripted controller (microwave, kettle, light switch, slide cabinet); pass --expert-fraction 0",
                        cfg.expert_fraction, spec.name
                    )));
                }
                KitchenExpert::new(&KitchenEnv::new(model), &scripted).map_err(|e| CollectError::Sim(e.to_string()))?;
            }
            (None, tasks, demos)
        }
    };
    let init = cfg.init.unwrap_or(match task.map(|t| t.kind) {
        Some(TaskKind::PickLift) => InitMode::Line,
        _ => InitMode::Uniform,
    });
    // Steps per episode: the task's, or the spec's episode length in the kitchen.
    let max_steps = match task {
        Some(t) => t.max_steps,
        None => spec.episode_length.unwrap_or(100),
    };

    let layout = TransitionsLayout::for_spec(spec, true);
    let source = format!(
        "collect:{}:seed={}:episodes={}:expert_fraction={}:expert_noise={}:init={init:?}{}",
        spec.name,
        cfg.seed,
        cfg.episodes,
        cfg.expert_fraction,
        cfg.expert_noise,
        if cfg.demos.is_empty() { String::new() } else { format!(":demos={}", cfg.demos.join(";")) }
    );
    let schema = layout.schema_with_metadata(spec, &source);
    // Episodes are simulated in parallel chunks of a fixed size and written in batches of
    // whole episodes that fill one row group each. Neither size depends on the thread
    // count, so neither do the files.
    let per_group = cfg.rows_per_group.div_ceil(max_steps.max(1)).max(1);
    let per_chunk = (per_group as u64).max(256);
    Ok(Plan { spec, scene, tasks, demos, init, max_steps, layout, schema, per_group, per_chunk })
}

/// The batches of the whole table, as episode ranges: chunks of `per_chunk` episodes from
/// episode 0, each cut into groups of `per_group`. The files depend on this sequence only.
fn batch_ranges(episodes: u64, per_chunk: u64, per_group: usize) -> Vec<std::ops::Range<u64>> {
    let mut out = Vec::new();
    let mut start = 0;
    while start < episodes {
        let end = (start + per_chunk).min(episodes);
        let mut a = start;
        while a < end {
            let b = (a + per_group as u64).min(end);
            out.push(a..b);
            a = b;
        }
        start = end;
    }
    out
}

/// Simulates episodes `range` in parallel chunks and writes them to `writer` in batches of
/// [`batch_ranges`] (restricted to the range).
fn simulate(
    p: &Plan<'_>,
    cfg: &CollectConfig,
    range: std::ops::Range<u64>,
    writer: &mut TableWriter,
) -> Result<Counts, CollectError> {
    let bar = if cfg.progress {
        indicatif::ProgressBar::new(range.end - range.start)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("collect {bar:30} {pos}/{len} episodes  {per_sec}  eta {eta}")
            .expect("valid template"),
    );
    let mut counts = Counts { tasks_completed: vec![[0u64; 2]; p.tasks.len()], ..Default::default() };
    let mut start = range.start;
    while start < range.end {
        let end = (start + p.per_chunk).min(range.end);
        let collected: Vec<Collected> = (start..end)
            .into_par_iter()
            .map_init(
                || match &p.scene {
                    SimModel::Fetch { model, task } => {
                        Worker::Fetch(FetchEnv::new(model, *task).expect("checked above"))
                    }
                    SimModel::Kitchen { model, .. } => Worker::Kitchen(KitchenEnv::new(model)),
                },
                |worker, i| {
                    let c = match worker {
                        Worker::Fetch(env) => collect_episode(env, p.spec, cfg, p.init, i),
                        Worker::Kitchen(env) => {
                            collect_kitchen_episode(env, p.spec, &p.tasks, &p.demos, cfg, p.max_steps, i)
                        }
                    };
                    bar.inc(1);
                    c
                },
            )
            .collect();
        let mut episodes = Vec::with_capacity(collected.len());
        for c in collected {
            counts.transitions += c.episode.len() as u64;
            counts.expert_episodes += c.expert as u64;
            counts.expert_successes += (c.expert && c.success) as u64;
            counts.random_successes += (!c.expert && c.success) as u64;
            if c.demonstration {
                counts.demonstrations.push(c.episode.episode);
            }
            for (k, &done) in c.tasks_completed.iter().enumerate() {
                counts.tasks_completed[k][c.expert as usize] += done as u64;
            }
            episodes.push(c.episode);
        }
        for group in episodes.chunks(p.per_group) {
            let batch = episodes_to_batch(&p.layout, &p.schema, group).map_err(CollectError::Sim)?;
            writer.write_episodes(&batch)?;
        }
        start = end;
    }
    bar.finish_and_clear();
    Ok(counts)
}

/// The manifest stats of a whole run.
fn set_stats(writer: &mut TableWriter, p: &Plan<'_>, c: &Counts) {
    writer.set_stat("expert_episodes", serde_json::json!(c.expert_episodes));
    writer.set_stat("expert_successes", serde_json::json!(c.expert_successes));
    writer.set_stat("random_successes", serde_json::json!(c.random_successes));
    writer.set_stat("init", serde_json::json!(format!("{:?}", p.init)));
    if matches!(p.scene, SimModel::Kitchen { .. }) {
        let mut ids = c.demonstrations.clone();
        ids.sort_unstable();
        writer.set_stat(crate::kitchen::DEMONSTRATIONS, serde_json::json!(ids));
    }
    if !p.demos.is_empty() {
        let demos: Vec<_> = p
            .demos
            .iter()
            .map(|d| serde_json::json!({ "task": d.goal.0, "start_at_goal": d.start.iter().map(|s| &s.0).collect::<Vec<_>>() }))
            .collect();
        writer.set_stat("demos", serde_json::json!(demos));
    }
    if !p.tasks.is_empty() {
        let per_task: serde_json::Map<String, serde_json::Value> = p
            .tasks
            .iter()
            .zip(&c.tasks_completed)
            .map(|((name, _), [random, expert])| {
                (name.clone(), serde_json::json!({ "random_episodes": random, "expert_episodes": expert }))
            })
            .collect();
        writer.set_stat("tasks_completed", serde_json::Value::Object(per_task));
    }
}

fn summary(p: &Plan<'_>, cfg: &CollectConfig, c: &Counts, seconds: f64) -> CollectSummary {
    CollectSummary {
        episodes: cfg.episodes,
        transitions: c.transitions,
        expert_episodes: c.expert_episodes,
        expert_successes: c.expert_successes,
        random_successes: c.random_successes,
        seconds,
        env_steps_per_second: c.transitions as f64 / seconds.max(1e-9),
        tasks_completed: p.tasks.iter().zip(&c.tasks_completed).map(|((n, _), [r, e])| (n.clone(), *r, *e)).collect(),
    }
}

/// Runs collection for `spec` and writes the transitions table at `cfg.out`.
pub fn run(spec: &EnvSpec, cfg: &CollectConfig) -> Result<(Manifest, CollectSummary), CollectError> {
    let p = plan(spec, cfg)?;
    let mut writer = TableWriter::create(&cfg.out, "transitions", p.schema.clone(), cfg.table())?;
    let started = Instant::now();
    let counts = simulate(&p, cfg, 0..cfg.episodes, &mut writer)?;
    let summary = summary(&p, cfg, &counts, started.elapsed().as_secs_f64());
    set_stats(&mut writer, &p, &counts);
    let manifest = writer.finish()?;
    Ok((manifest, summary))
}

/// A partition's share, recorded in its staged table's manifest (`stats.partition`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct PartitionStat {
    index: usize,
    of: usize,
    episodes: (u64, u64),
    /// The whole run's source string and table options: shares of another run are not
    /// assembled.
    fingerprint: String,
    counts: Counts,
}

/// Collects partition `i` of `n` (a contiguous share of the episodes) into the staging sibling
/// `.NAME.partial/part-I-of-N`; the partition that finds every share staged writes the table
/// at `cfg.out`, the same bytes as [`run`] writes, and removes the staging. Returns the table's
/// manifest when this call wrote it.
pub fn run_partition(
    spec: &EnvSpec,
    cfg: &CollectConfig,
    (i, n): (usize, usize),
) -> Result<(Option<Manifest>, CollectSummary), CollectError> {
    if n == 0 || i >= n {
        return Err(CollectError::Config(format!("--partition {i}/{n}: expected i/n with 0 <= i < n")));
    }
    let _lock = check_output(&cfg.out, OutputKind::Table("transitions"), &[])?;
    let p = plan(spec, cfg)?;
    let started = Instant::now();
    let fingerprint = format!(
        "{}:rows_per_file={}:rows_per_group={}:env={}",
        p.schema.metadata().get("caiac.source").cloned().unwrap_or_default(),
        cfg.rows_per_file,
        cfg.rows_per_group,
        spec.content_hash()
    );
    let share = |j: usize| {
        let r = partition_range(cfg.episodes as usize, j, n);
        (r.start as u64, r.end as u64)
    };
    let staging = sibling(&cfg.out, "partial");
    let part_dir = |j: usize| staging.join(format!("part-{j}-of-{n}"));
    let (lo, hi) = share(i);
    let mut writer = TableWriter::create(&part_dir(i), "transitions", p.schema.clone(), cfg.table())?;
    let counts = simulate(&p, cfg, lo..hi, &mut writer)?;
    let stat = PartitionStat { index: i, of: n, episodes: (lo, hi), fingerprint: fingerprint.clone(), counts };
    writer.set_stat("partition", serde_json::to_value(&stat).expect("serializes"));
    writer.finish()?;
    let mine = summary(&p, cfg, &stat.counts, started.elapsed().as_secs_f64());

    // Every share staged by this run? Then assemble.
    let mut shares = Vec::with_capacity(n);
    for j in 0..n {
        let Ok(m) = Manifest::load_verified(&part_dir(j)) else { return Ok((None, mine)) };
        let recorded: Option<PartitionStat> =
            m.stats.get("partition").and_then(|v| serde_json::from_value(v.clone()).ok());
        match recorded {
            Some(r) if r.fingerprint == fingerprint && r.index == j && r.of == n && r.episodes == share(j) => {
                shares.push((m, r))
            }
            _ => return Ok((None, mine)),
        }
    }
    let mut total = Counts { tasks_completed: vec![[0u64; 2]; p.tasks.len()], ..Default::default() };
    let mut rows = EpisodeRows::default();
    for (j, (m, r)) in shares.iter().enumerate() {
        total.add(&r.counts);
        rows.files.extend(m.file_paths(&part_dir(j)));
    }
    let mut writer = TableWriter::create(&cfg.out, "transitions", p.schema.clone(), cfg.table())?;
    for batch in batch_ranges(cfg.episodes, p.per_chunk, p.per_group) {
        writer.write_episodes(&rows.take_until(batch.end, &p.schema)?)?;
    }
    set_stats(&mut writer, &p, &total);
    let manifest = writer.finish()?;
    std::fs::remove_dir_all(&staging).map_err(|e| CollectError::Table(io_err(&staging)(e)))?;
    Ok((Some(manifest), summary(&p, cfg, &total, started.elapsed().as_secs_f64())))
}

/// Rows of staged files read in order, handed out as batches of whole episodes.
#[derive(Default)]
struct EpisodeRows {
    files: std::collections::VecDeque<PathBuf>,
    /// The current file's rows not yet handed out.
    current: Option<RecordBatch>,
}

impl EpisodeRows {
    /// The next rows whose episode is below `end`, as one batch.
    fn take_until(&mut self, end: u64, schema: &arrow::datatypes::SchemaRef) -> Result<RecordBatch, CollectError> {
        let mut parts = Vec::new();
        loop {
            if self.current.as_ref().is_none_or(|b| b.num_rows() == 0) {
                match self.files.pop_front() {
                    Some(path) => {
                        let b = read_file(&path, None)?;
                        self.current =
                            Some(b.with_schema(schema.clone()).map_err(|e| CollectError::Internal(e.to_string()))?);
                    }
                    None => break,
                }
            }
            let b = self.current.take().expect("a batch is loaded");
            let ep = b
                .column_by_name(caiac_schemas::transitions::EPISODE)
                .and_then(|c| c.as_any().downcast_ref::<arrow::array::UInt64Array>())
                .ok_or_else(|| CollectError::Internal("staged transitions without a u64 episode column".into()))?;
            let k = ep.values().partition_point(|&e| e < end);
            parts.push(b.slice(0, k));
            let rest = b.slice(k, b.num_rows() - k);
            let done = rest.num_rows() > 0;
            self.current = Some(rest);
            if done {
                break;
            }
        }
        arrow::compute::concat_batches(schema, &parts).map_err(|e| CollectError::Internal(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_episodes_are_spread_evenly() {
        let n = (0..100).filter(|&i| is_expert_episode(i, 0.3)).count();
        assert_eq!(n, 30);
        assert!((0..10).all(|i| !is_expert_episode(i, 0.0)));
        assert!((0..10).all(|i| is_expert_episode(i, 1.0)));
        // No long runs: every window of 10 episodes holds 3 experts.
        for w in 0..90 {
            assert_eq!((w..w + 10).filter(|&i| is_expert_episode(i, 0.3)).count(), 3, "window at {w}");
        }
    }

    #[test]
    fn specs_map_to_tasks() {
        let push = sim::task_for_spec(&EnvSpec::builtin("push2").unwrap()).unwrap();
        assert_eq!((push.kind, push.n_cubes, push.max_steps), (TaskKind::Push, 2, 100));
        let pick = sim::task_for_spec(&EnvSpec::builtin("picklift4").unwrap()).unwrap();
        assert_eq!((pick.kind, pick.n_cubes, pick.max_steps), (TaskKind::PickLift, 4, 50));
        let err = sim::task_for_spec(&EnvSpec::builtin("kitchen").unwrap()).unwrap_err().to_string();
        assert!(err.contains("no [simulator] table"), "{err}");
    }
}
