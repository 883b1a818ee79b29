//! Feasibility of counterfactuals in the simulator (docs/METHOD.md section 5): `caiac validate`.
//!
//! Three methods, N windows each, all of the counterfactuals' window length K:
//! - `caiac`: sampled counterfactual windows;
//! - `real`: their base windows, unswapped (the reference);
//! - `random_swap`: the foil, a swap that ignores influence: per CAIAC window, a base window
//!   drawn uniformly from all windows of the dataset, the same number of object entities drawn
//!   uniformly from the spec's objects, and each donor drawn uniformly from all windows. (With
//!   the CAIAC windows' own bases the foil would mostly swap the same at-rest cubes as CAIAC:
//!   those bases were chosen because their cubes are uncontrollable.)
//!
//! Per window: reset the simulator to the window's start state (qpos/qvel with the swapped
//! entities' slices), apply the window's actions with seeded Gaussian action
//! noise, `rollouts` times; fit a Gaussian to the final predicted dims (every entity's
//! `predicted` slices) with covariance `S + ridge I`; score the window's recorded final state.

use crate::data::columns::{check_finite, column, fixed_size_list, primitive};
use crate::data::episode_index::EpisodeIndex;
use crate::data::partition::{parse_partition, partition_range};
use crate::data::table::{Manifest, TableError, TableOptions, TableWriter, io_err, read_file};
use crate::data::table::{OutputKind, check_output, sibling};
use crate::engines::metrics::quantile;
use crate::rng::Rng;
use crate::rng::sample_indices;
use crate::sim::{self, SimModel, SimState, Simulator};
use arrow::array::{
    Array, ArrayRef, AsArray, DictionaryArray, FixedSizeListArray, Float64Array, Int32Array, ListArray, RecordBatch,
    StringArray, UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Float32Type, Float64Type, Int32Type, Schema, UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use caiac_schemas::env::Entity;
use caiac_schemas::transitions as tcols;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// How to validate: the flags of `caiac validate` and the `[validate]` table of a job file,
/// with one set of defaults ([`Default`]) for both. The table paths are set by the caller
/// (`caiac validate --dir JOB`, or the job runner).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct ValidateConfig {
    #[arg(skip)]
    #[serde(skip)]
    pub data: PathBuf,
    #[arg(skip)]
    #[serde(skip)]
    pub counterfactuals: PathBuf,
    /// The validation table's directory.
    #[arg(skip)]
    #[serde(skip)]
    pub out: PathBuf,
    /// Windows per method.
    #[arg(long, default_value_t = ValidateConfig::default().sample)]
    pub sample: usize,
    /// Noisy rollouts per window (docs/METHOD.md section 5: 50).
    #[arg(long, default_value_t = ValidateConfig::default().rollouts)]
    pub rollouts: usize,
    /// Standard deviation of the Gaussian noise added to each action component.
    #[arg(long, default_value_t = ValidateConfig::default().action_noise)]
    pub action_noise: f64,
    /// Added to the fitted covariance's diagonal.
    #[arg(long, default_value_t = ValidateConfig::default().ridge)]
    pub ridge: f64,
    #[arg(long, default_value_t = ValidateConfig::default().seed)]
    pub seed: u64,
    /// Simulate only partition i of n (0-based) of the sampled windows, e.g. 0/4; other
    /// processes simulate the rest, and the one that completes the set writes the table.
    #[arg(long, value_parser = parse_partition)]
    #[serde(skip)]
    pub partition: Option<(usize, usize)>,
}

impl Default for ValidateConfig {
    fn default() -> Self {
        ValidateConfig {
            data: PathBuf::new(),
            counterfactuals: PathBuf::new(),
            out: PathBuf::new(),
            sample: 200,
            rollouts: 50,
            action_noise: 0.05,
            ridge: 1e-6,
            seed: 0,
            partition: None,
        }
    }
}

impl ValidateConfig {
    /// Checks every numeric setting's domain (the CLI and job files alike): a NaN or negative
    /// ridge or noise would give NaN log-likelihoods that compare as "not above" anything.
    pub fn check(&self) -> Result<(), String> {
        if self.sample == 0 || self.rollouts < 2 {
            return Err("--sample must be positive and --rollouts at least 2".into());
        }
        if !(self.ridge.is_finite() && self.ridge > 0.0) {
            return Err(format!("--ridge {}: expected a finite number above 0 (default 1e-6)", self.ridge));
        }
        if !(self.action_noise.is_finite() && self.action_noise >= 0.0) {
            return Err(format!(
                "--action-noise {}: expected a finite number of at least 0 (default 0.05)",
                self.action_noise
            ));
        }
        Ok(())
    }

    /// The config with the tables of job directory `dir`.
    pub fn in_dir(mut self, dir: &Path) -> Self {
        self.data = dir.join("transitions");
        self.counterfactuals = dir.join("counterfactuals");
        self.out = dir.join("validation");
        self
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ValidateError {
    #[error("{0}")]
    Config(String),
    #[error("{0}")]
    Table(#[from] TableError),
    /// A failure of ours (a bug or a library failure), not of the input.
    #[error("internal error: {0}")]
    Internal(String),
}

crate::blame!(ValidateError { user: [Config], wrapped: [Table] });

/// Distribution of one method's log-likelihoods.
#[derive(Debug, Clone, Serialize)]
pub struct MethodSummary {
    pub method: String,
    pub windows: usize,
    pub median: f64,
    pub q05: f64,
    pub q25: f64,
    pub q75: f64,
    pub q95: f64,
    /// Fraction of windows above the 5th percentile of the real windows' log-likelihood.
    pub above_real_q05: f64,
    /// Exact replay (docs/METHOD.md section 5): median replay error (metres) and the shares
    /// of windows above 1 mm and 1 cm.
    pub replay_median: f64,
    pub replay_above_1mm: f64,
    pub replay_above_1cm: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ValidateSummary {
    pub window: u32,
    /// Empty until the table is complete (every partition simulated).
    pub methods: Vec<MethodSummary>,
    pub seconds: f64,
    /// Whether the validation table was written (false while partitions are missing).
    pub complete: bool,
}

/// One partition's results, staged in `.NAME.partial/part-I-of-N.json` beside the table.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct PartitionShard {
    /// The run's inputs and settings; shards of another run are not assembled.
    fingerprint: String,
    /// Sampled windows `[start, end)` of this partition (each simulated for all 3 methods).
    windows: (usize, usize),
    /// Per simulated window, `f64::to_bits` of its log-likelihood and replay error (bits, so
    /// the JSON round trip is exact and the assembled table equals an unpartitioned run's).
    loglik: Vec<u64>,
    replay: Vec<u64>,
}

fn shard_path(staging: &Path, i: usize, n: usize) -> PathBuf {
    staging.join(format!("part-{i}-of-{n}.json"))
}

/// A window to simulate: start state, actions, recorded next observations per step and the
/// final predicted dims.
#[derive(Debug, Clone)]
struct SimWindow {
    method: usize,
    window: u64,
    episode: u64,
    t: u32,
    start: SimState,
    actions: Vec<Vec<f32>>,
    next_obs: Vec<Vec<f32>>,
    target: Vec<f64>,
}

/// The columns of a row the validation needs.
#[derive(Debug, Clone)]
struct Row {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    action: Vec<f32>,
    next_obs: Vec<f32>,
}

/// The columns [`Row`] is read from, checked once per batch (types and widths).
struct RowColumns<'a> {
    qpos: &'a FixedSizeListArray,
    qvel: &'a FixedSizeListArray,
    action: &'a FixedSizeListArray,
    next_obs: &'a FixedSizeListArray,
}

impl<'a> RowColumns<'a> {
    fn new(b: &'a RecordBatch, path: &Path, action_dim: usize) -> Result<Self, TableError> {
        Ok(RowColumns {
            qpos: fixed_size_list::<Float64Type>(b, tcols::QPOS, path, None)?.0,
            qvel: fixed_size_list::<Float64Type>(b, tcols::QVEL, path, None)?.0,
            action: fixed_size_list::<Float32Type>(b, tcols::ACTION, path, Some(action_dim))?.0,
            next_obs: fixed_size_list::<Float32Type>(b, tcols::NEXT_OBS, path, None)?.0,
        })
    }

    fn row(&self, r: usize) -> Row {
        let f64s = |c: &FixedSizeListArray| c.value(r).as_primitive::<Float64Type>().values().to_vec();
        Row {
            qpos: f64s(self.qpos),
            qvel: f64s(self.qvel),
            action: self.action.value(r).as_primitive::<Float32Type>().values().to_vec(),
            next_obs: self.next_obs.value(r).as_primitive::<Float32Type>().values().to_vec(),
        }
    }
}

const ROW_COLUMNS: [&str; 6] = [tcols::EPISODE, tcols::T, tcols::QPOS, tcols::QVEL, tcols::ACTION, tcols::NEXT_OBS];

/// Streams the transitions table once and keeps the rows with the wanted keys.
fn fetch_rows(
    dir: &Path,
    manifest: &Manifest,
    wanted: &HashSet<(u64, u32)>,
    action_dim: usize,
) -> Result<HashMap<(u64, u32), Row>, ValidateError> {
    let mut out = HashMap::with_capacity(wanted.len());
    for path in manifest.file_paths(dir) {
        let b = read_file(&path, Some(&ROW_COLUMNS)).map_err(|e| {
            ValidateError::Config(format!("{e}; validation needs simulator state (a table from caiac collect)"))
        })?;
        check_finite(&b, &path)?;
        let ep = primitive::<UInt64Type>(&b, tcols::EPISODE, &path)?;
        let t = primitive::<UInt32Type>(&b, tcols::T, &path)?;
        let rows = RowColumns::new(&b, &path, action_dim)?;
        for r in 0..b.num_rows() {
            let key = (ep.value(r), t.value(r));
            if wanted.contains(&key) {
                out.insert(key, rows.row(r));
            }
        }
    }
    Ok(out)
}

/// A transition's key in the transitions table: its episode and its step `t`.
type StepKey = (u64, u32);

/// One row of a sampled counterfactual window: its step within the window, the base
/// transition it was made from, the columns the simulation needs and the entities swapped in.
#[derive(Debug, Clone)]
struct CounterfactualRow {
    step: u32,
    episode: u64,
    t: u32,
    row: Row,
    swapped: Vec<String>,
}

/// The checked inputs of a run: the spec's scene and both tables' manifests, with the
/// counterfactuals' window length and count.
struct Inputs {
    scene: SimModel,
    counterfactuals: Manifest,
    data: Manifest,
    /// The counterfactuals' window length K.
    window: u32,
    /// Counterfactual windows in the table: the windows are sampled from `0..windows`.
    windows: usize,
}

/// What one sampled window is simulated from: its CAIAC base window, and the random swap's
/// base window, object entities and one donor window per entity.
struct WindowPlan {
    window: u64,
    base: StepKey,
    foil_base: StepKey,
    foil_entities: Vec<String>,
    foil_donors: Vec<StepKey>,
}

/// This process's share of the sampled windows: partition `i` of `n`, the range of window
/// plans it simulates, and the fingerprint its shard is staged with.
struct Partition {
    i: usize,
    n: usize,
    /// Window plans in all (each simulated for the 3 methods).
    plans: usize,
    range: std::ops::Range<usize>,
    fingerprint: String,
}

/// Per simulated window, in window order: its log-likelihood and its exact-replay error.
struct Scores {
    loglik: Vec<f64>,
    replay: Vec<f64>,
}

/// One simulated window's log-likelihood and exact-replay error (metres).
struct WindowScore {
    loglik: f64,
    replay: f64,
}

/// Runs the validation and writes the validation table.
pub fn run(spec: &EnvSpec, cfg: &ValidateConfig) -> Result<ValidateSummary, ValidateError> {
    let _lock = check_output(&cfg.out, OutputKind::Table("validation"), &[&cfg.data, &cfg.counterfactuals])?;
    let started = std::time::Instant::now();
    let inputs = load_inputs(spec, cfg)?;
    let k = inputs.window;
    let objects: Vec<&Entity> = spec.objects().collect();
    let dims: Vec<usize> = spec.entities.iter().flat_map(|e| e.predicted_indices()).collect();
    let mut rng = Rng::seed_from_u64(cfg.seed);
    let chosen: HashSet<u64> =
        sample_indices(inputs.windows, cfg.sample, &mut rng).into_iter().map(|w| w as u64).collect();
    let cf_rows = read_counterfactual_rows(spec, cfg, &inputs.counterfactuals, &chosen)?;
    let eligible = eligible_windows(&cfg.data, &inputs.data, k)?;
    let plans = plan_windows(&cf_rows, &eligible, &objects, cfg.seed);
    let rows = fetch_rows(&cfg.data, &inputs.data, &wanted_steps(&plans, k), spec.action_dim)?;
    let builder = WindowBuilder { rows: &rows, data: &cfg.data, dims: &dims, objects: &objects, spec, k };
    let windows = builder.windows(&plans, &cf_rows)?;
    let source = validation_source(&inputs.counterfactuals, cfg);
    let part = partition(cfg, &source, &inputs.data, windows.len() / 3)?;
    let mine = &windows[3 * part.range.start..3 * part.range.end];
    let mut scores = simulate(&inputs.scene, spec, cfg, &dims, mine);
    // Partitioned: stage this partition's results; assemble when every partition's are there.
    let staging = sibling(&cfg.out, "partial");
    if cfg.partition.is_some() {
        stage_shard(&staging, &part, &scores)?;
        let Some(all) = assemble_shards(&staging, &part) else {
            return Ok(ValidateSummary {
                window: k,
                methods: Vec::new(),
                seconds: started.elapsed().as_secs_f64(),
                complete: false,
            });
        };
        scores = all;
    }
    let names = crate::data::validation::methods_for(
        inputs.counterfactuals.metadata.get("caiac.augment.method").map(String::as_str),
    );
    let methods = write_table(spec, cfg, &source, &windows, &scores, &names)?;
    if cfg.partition.is_some() {
        // The staged shards are ours and now in the table.
        std::fs::remove_dir_all(&staging).map_err(io_err(&staging))?;
    }
    Ok(ValidateSummary { window: k, methods, seconds: started.elapsed().as_secs_f64(), complete: true })
}

/// Checks the settings, loads the spec's scene (checked against the spec before anything is
/// read) and both tables' manifests, and checks that the counterfactuals hold windows and were
/// made from these transitions.
fn load_inputs(spec: &EnvSpec, cfg: &ValidateConfig) -> Result<Inputs, ValidateError> {
    cfg.check().map_err(ValidateError::Config)?;
    let scene = SimModel::for_spec(spec).map_err(|e| ValidateError::Config(e.to_string()))?;
    let counterfactuals = Manifest::load_verified(&cfg.counterfactuals)?;
    counterfactuals.check_table("counterfactuals", &cfg.counterfactuals)?;
    let window: u32 =
        counterfactuals.metadata.get("caiac.augment.window").and_then(|v| v.parse().ok()).ok_or_else(|| {
            ValidateError::Config(format!(
                "{}: no `caiac.augment.window` metadata; expected a counterfactuals table from caiac augment",
                cfg.counterfactuals.display()
            ))
        })?;
    let windows = counterfactuals.stats.get("windows").and_then(|v| v.as_u64()).unwrap_or(0) as usize;
    crate::ensure!(
        windows != 0,
        ValidateError::Config,
        "{}: holds no counterfactual windows; nothing to validate (check the influence threshold)",
        cfg.counterfactuals.display()
    );
    let data = Manifest::load_verified(&cfg.data)?;
    data.check_table("transitions", &cfg.data)?;
    counterfactuals.check_derived_from(&cfg.counterfactuals, "transitions", &data.content_hash(), &cfg.data)?;
    Ok(Inputs { scene, counterfactuals, data, window, windows })
}

/// The rows of the chosen counterfactual windows, per window in step order.
fn read_counterfactual_rows(
    spec: &EnvSpec,
    cfg: &ValidateConfig,
    manifest: &Manifest,
    chosen: &HashSet<u64>,
) -> Result<BTreeMap<u64, Vec<CounterfactualRow>>, ValidateError> {
    let mut cf_rows: BTreeMap<u64, Vec<CounterfactualRow>> = BTreeMap::new();
    for path in manifest.file_paths(&cfg.counterfactuals) {
        let cols: Vec<&str> = ROW_COLUMNS.iter().copied().chain(["window", "step", "swapped_entities"]).collect();
        let b = read_file(&path, Some(&cols))?;
        check_finite(&b, &path)?;
        let win = primitive::<UInt64Type>(&b, "window", &path)?;
        let step = primitive::<UInt32Type>(&b, "step", &path)?;
        let ep = primitive::<UInt64Type>(&b, tcols::EPISODE, &path)?;
        let t = primitive::<UInt32Type>(&b, tcols::T, &path)?;
        let swapped = column::<ListArray>(&b, "swapped_entities", &path)?;
        let rows = RowColumns::new(&b, &path, spec.action_dim)?;
        for r in 0..b.num_rows() {
            if chosen.contains(&win.value(r)) {
                let list = swapped.value(r);
                let names = list.as_string_opt::<i32>().ok_or_else(|| {
                    crate::invalid!(
                        &path,
                        "column `swapped_entities` does not hold names; expected a counterfactuals table"
                    )
                })?;
                cf_rows.entry(win.value(r)).or_default().push(CounterfactualRow {
                    step: step.value(r),
                    episode: ep.value(r),
                    t: t.value(r),
                    row: rows.row(r),
                    swapped: (0..names.len()).map(|i| names.value(i).to_string()).collect(),
                });
            }
        }
    }
    for rows in cf_rows.values_mut() {
        rows.sort_by_key(|r| r.step);
    }
    Ok(cf_rows)
}

/// Every window of K steps of the transitions table (its first step), for the random-swap
/// bases and donors. (The episode index also checks the table's episode layout.)
fn eligible_windows(dir: &Path, data: &Manifest, k: u32) -> Result<Vec<StepKey>, ValidateError> {
    let mut index = EpisodeIndex::new();
    for path in data.file_paths(dir) {
        let b = read_file(&path, Some(&[tcols::EPISODE, tcols::T]))?;
        let ep = primitive::<UInt64Type>(&b, tcols::EPISODE, &path)?;
        let t = primitive::<UInt32Type>(&b, tcols::T, &path)?;
        index.extend(ep.values(), t.values(), &path)?;
    }
    Ok(index
        .lengths()
        .into_iter()
        .map(|(e, n)| (e, n as u32))
        .filter(|&(_, n)| n >= k)
        .flat_map(|(e, n)| (0..=n - k).map(move |t| (e, t)))
        .collect())
}

/// Per sampled window, in window order: its CAIAC base, and the random swap's base, entities
/// and donors drawn with the window's own seed.
fn plan_windows(
    cf_rows: &BTreeMap<u64, Vec<CounterfactualRow>>,
    eligible: &[StepKey],
    objects: &[&Entity],
    seed: u64,
) -> Vec<WindowPlan> {
    let object_names: Vec<String> = objects.iter().map(|o| o.name.clone()).collect();
    let draw = |r: &mut Rng| eligible[r.below(eligible.len() as u64) as usize];
    cf_rows
        .iter()
        .map(|(&w, rows)| {
            let mut r = Rng::for_episode(seed ^ 0x7261_6e64, w);
            let foil_base = draw(&mut r);
            let mut names = object_names.clone();
            r.shuffle(&mut names);
            names.truncate(rows[0].swapped.len());
            let foil_donors: Vec<StepKey> = names.iter().map(|_| draw(&mut r)).collect();
            WindowPlan { window: w, base: (rows[0].episode, rows[0].t), foil_base, foil_entities: names, foil_donors }
        })
        .collect()
}

/// The transitions rows the plans' windows are built from: every step of each base and donor
/// window.
fn wanted_steps(plans: &[WindowPlan], k: u32) -> HashSet<StepKey> {
    let mut wanted = HashSet::new();
    for p in plans {
        for s in 0..k {
            wanted.insert((p.base.0, p.base.1 + s));
            wanted.insert((p.foil_base.0, p.foil_base.1 + s));
            for d in &p.foil_donors {
                wanted.insert((d.0, d.1 + s));
            }
        }
    }
    wanted
}

/// Builds the windows to simulate from the fetched transitions rows.
struct WindowBuilder<'a> {
    rows: &'a HashMap<StepKey, Row>,
    /// The transitions table's directory, named when a row is missing.
    data: &'a Path,
    /// The predicted dims of every entity: a window's target.
    dims: &'a [usize],
    objects: &'a [&'a Entity],
    spec: &'a EnvSpec,
    k: u32,
}

impl WindowBuilder<'_> {
    /// Per plan, in order, its `caiac`, `real` and `random_swap` windows.
    fn windows(
        &self,
        plans: &[WindowPlan],
        cf_rows: &BTreeMap<u64, Vec<CounterfactualRow>>,
    ) -> Result<Vec<SimWindow>, ValidateError> {
        let mut windows = Vec::new();
        for plan in plans {
            windows.extend(self.caiac_and_real(plan, &cf_rows[&plan.window])?);
            windows.push(self.random_swap(plan)?);
        }
        Ok(windows)
    }

    fn get(&self, e: u64, t: u32) -> Result<&Row, ValidateError> {
        self.rows.get(&(e, t)).ok_or_else(|| {
            ValidateError::Config(format!(
                "{}: episode {e} step {t} is missing; the counterfactuals were not made from this transitions table",
                self.data.display()
            ))
        })
    }

    fn target_of(&self, next_obs: &[f32]) -> Vec<f64> {
        self.dims.iter().map(|&i| next_obs[i] as f64).collect()
    }

    /// The counterfactual window and its base window, unswapped; both apply the base's actions.
    fn caiac_and_real(&self, plan: &WindowPlan, cf: &[CounterfactualRow]) -> Result<[SimWindow; 2], ValidateError> {
        let (be, bt) = plan.base;
        let base: Vec<&Row> = (0..self.k).map(|s| self.get(be, bt + s)).collect::<Result<_, _>>()?;
        let actions: Vec<Vec<f32>> = base.iter().map(|r| r.action.clone()).collect();
        let first = &cf[0].row;
        let last = &cf[cf.len() - 1].row;
        let caiac = SimWindow {
            method: 1,
            window: plan.window,
            episode: be,
            t: bt,
            start: SimState { qpos: first.qpos.clone(), qvel: first.qvel.clone() },
            actions: actions.clone(),
            next_obs: cf.iter().map(|r| r.row.next_obs.clone()).collect(),
            target: self.target_of(&last.next_obs),
        };
        let real = SimWindow {
            method: 0,
            window: plan.window,
            episode: be,
            t: bt,
            start: SimState { qpos: base[0].qpos.clone(), qvel: base[0].qvel.clone() },
            actions: actions.clone(),
            next_obs: base.iter().map(|r| r.next_obs.clone()).collect(),
            target: self.target_of(&base[self.k as usize - 1].next_obs),
        };
        Ok([caiac, real])
    }

    /// The random swap: base, entities and donors all ignoring influence.
    fn random_swap(&self, plan: &WindowPlan) -> Result<SimWindow, ValidateError> {
        let (fe, ft) = plan.foil_base;
        let foil: Vec<&Row> = (0..self.k).map(|s| self.get(fe, ft + s)).collect::<Result<_, _>>()?;
        let (mut qpos, mut qvel) = (foil[0].qpos.clone(), foil[0].qvel.clone());
        let mut foil_next: Vec<Vec<f32>> = foil.iter().map(|r| r.next_obs.clone()).collect();
        for (name, d) in plan.foil_entities.iter().zip(&plan.foil_donors) {
            let ent = self.objects.iter().find(|o| &o.name == name).ok_or_else(|| {
                ValidateError::Config(format!(
                    "entity `{name}` of the counterfactuals is not an object of env spec `{}`",
                    self.spec.name
                ))
            })?;
            let d0 = self.get(d.0, d.1)?;
            let (qp, qv, o) = (
                ent.qpos.expect("validated by augment").range(),
                ent.qvel.expect("validated by augment").range(),
                ent.obs.range(),
            );
            qpos[qp.clone()].copy_from_slice(&d0.qpos[qp]);
            qvel[qv.clone()].copy_from_slice(&d0.qvel[qv]);
            for (s, next) in foil_next.iter_mut().enumerate() {
                next[o.clone()].copy_from_slice(&self.get(d.0, d.1 + s as u32)?.next_obs[o.clone()]);
            }
        }
        let final_obs = foil_next[self.k as usize - 1].clone();
        let foil_actions = foil.iter().map(|r| r.action.clone()).collect();
        Ok(SimWindow {
            method: 2,
            window: plan.window,
            episode: fe,
            t: ft,
            start: SimState { qpos, qvel },
            actions: foil_actions,
            next_obs: foil_next,
            target: self.target_of(&final_obs),
        })
    }
}

/// The validation table's `source` metadata: the counterfactuals and the settings.
fn validation_source(counterfactuals: &Manifest, cfg: &ValidateConfig) -> String {
    format!(
        "validate:counterfactuals={}:sample={}:rollouts={}:noise={}:seed={}",
        &counterfactuals.content_hash()[..16],
        cfg.sample,
        cfg.rollouts,
        cfg.action_noise,
        cfg.seed
    )
}

/// This process's partition of `plans` window plans. Partitions share the sampled windows
/// (all of them are planned by every partition, which is cheap) and simulate a contiguous
/// range; the windows' noise is seeded per window, so results do not depend on the
/// partitioning.
fn partition(cfg: &ValidateConfig, source: &str, data: &Manifest, plans: usize) -> Result<Partition, ValidateError> {
    let (i, n) = cfg.partition.unwrap_or((0, 1));
    crate::ensure!(n != 0 && i < n, ValidateError::Config, "--partition {i}/{n}: expected i/n with 0 <= i < n");
    let fingerprint = format!("{source}:ridge={}:transitions={}", cfg.ridge, data.content_hash());
    Ok(Partition { i, n, plans, range: partition_range(plans, i, n), fingerprint })
}

/// Simulates the windows, in parallel over windows, with a progress bar.
fn simulate(scene: &SimModel, spec: &EnvSpec, cfg: &ValidateConfig, dims: &[usize], windows: &[SimWindow]) -> Scores {
    let bar = indicatif::ProgressBar::new(windows.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("validate {bar:30} {pos}/{len} windows  {per_sec}  eta {eta}")
            .expect("template"),
    );
    let entity_dims = sim::entity_dims(spec);
    let results: Vec<WindowScore> = windows
        .par_iter()
        .map_init(
            || scene.env(),
            |env, w| {
                let score = simulate_window(env.as_mut(), w, cfg, dims, &entity_dims);
                bar.inc(1);
                score
            },
        )
        .collect();
    let scores = Scores {
        loglik: results.iter().map(|r| r.loglik).collect(),
        replay: results.iter().map(|r| r.replay).collect(),
    };
    bar.finish_and_clear();
    scores
}

/// One window's exact replay (no noise, the recorded next observation at every step) and the
/// log-likelihood of its recorded final state under `rollouts` noisy rollouts.
fn simulate_window(
    env: &mut dyn Simulator,
    w: &SimWindow,
    cfg: &ValidateConfig,
    dims: &[usize],
    entity_dims: &[Vec<usize>],
) -> WindowScore {
    let next: Vec<&[f32]> = w.next_obs.iter().map(|o| o.as_slice()).collect();
    let replay = sim::replay_error(env, &w.start, &w.actions, &next, entity_dims).into_iter().fold(0f32, f32::max);
    let mut rng = Rng::for_episode(cfg.seed ^ 0x7661_6c69, (w.window << 2) | w.method as u64);
    let finals: Vec<Vec<f64>> = (0..cfg.rollouts)
        .map(|_| {
            env.restore(&w.start);
            let mut obs = Vec::new();
            for a in &w.actions {
                let noisy: Vec<f32> = a.iter().map(|x| x + (cfg.action_noise * rng.normal()) as f32).collect();
                obs = env.step(&noisy);
            }
            dims.iter().map(|&i| obs[i] as f64).collect()
        })
        .collect();
    WindowScore { loglik: gaussian_loglik(&finals, &w.target, cfg.ridge), replay: replay as f64 }
}

/// Stages this partition's results in `staging` (atomically: a temporary name, then renamed).
fn stage_shard(staging: &Path, part: &Partition, scores: &Scores) -> Result<(), ValidateError> {
    std::fs::create_dir_all(staging).map_err(io_err(staging))?;
    let shard = PartitionShard {
        fingerprint: part.fingerprint.clone(),
        windows: (part.range.start, part.range.end),
        loglik: scores.loglik.iter().map(|v| v.to_bits()).collect(),
        replay: scores.replay.iter().map(|v| v.to_bits()).collect(),
    };
    let path = shard_path(staging, part.i, part.n);
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_string(&shard).expect("serializes")).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
    Ok(())
}

/// Every partition's staged results, in window order, or `None` while one is missing (or of
/// another run).
fn assemble_shards(staging: &Path, part: &Partition) -> Option<Scores> {
    let mut all = Scores { loglik: Vec::new(), replay: Vec::new() };
    for j in 0..part.n {
        let expected = partition_range(part.plans, j, part.n);
        let shard = std::fs::read_to_string(shard_path(staging, j, part.n))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .filter(|s: &PartitionShard| {
                s.fingerprint == part.fingerprint
                    && s.windows == (expected.start, expected.end)
                    && s.loglik.len() == 3 * expected.len()
                    && s.replay.len() == 3 * expected.len()
            })?;
        all.loglik.extend(shard.loglik.into_iter().map(f64::from_bits));
        all.replay.extend(shard.replay.into_iter().map(f64::from_bits));
    }
    Some(all)
}

/// Writes the validation table (one row per window) with each method's summary in its stats.
fn write_table(
    spec: &EnvSpec,
    cfg: &ValidateConfig,
    source: &str,
    windows: &[SimWindow],
    scores: &Scores,
    names: &[String; 3],
) -> Result<Vec<MethodSummary>, ValidateError> {
    let schema = validation_schema(spec, source);
    let batch = validation_batch(schema.clone(), windows, scores, names)?;
    std::fs::create_dir_all(cfg.out.parent().unwrap_or(Path::new("."))).map_err(io_err(&cfg.out))?;
    let mut writer = TableWriter::create(&cfg.out, "validation", schema, TableOptions::default())?;
    writer.write_episodes(&batch)?;
    let methods = method_summaries(windows, scores, names);
    writer.set_stat("methods", serde_json::to_value(&methods).expect("serializes"));
    writer.finish()?;
    Ok(methods)
}

fn validation_schema(spec: &EnvSpec, source: &str) -> Arc<Schema> {
    Arc::new(
        Schema::new(vec![
            Field::new("episode", DataType::UInt64, false),
            Field::new("t", DataType::UInt32, false),
            Field::new("method", DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8)), false),
            Field::new("window", DataType::UInt64, false),
            Field::new("loglik", DataType::Float64, false),
            Field::new("replay_error", DataType::Float64, false),
        ])
        .with_metadata(caiac_schemas::transitions::table_metadata("validation", spec, source)),
    )
}

fn validation_batch(
    schema: Arc<Schema>,
    windows: &[SimWindow],
    scores: &Scores,
    names: &[String; 3],
) -> Result<RecordBatch, ValidateError> {
    let cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(windows.iter().map(|w| w.episode))),
        Arc::new(UInt32Array::from_iter_values(windows.iter().map(|w| w.t))),
        Arc::new(
            DictionaryArray::<Int32Type>::try_new(
                Int32Array::from_iter_values(windows.iter().map(|w| w.method as i32)),
                Arc::new(StringArray::from(names.to_vec())),
            )
            .expect("keys index the methods"),
        ),
        Arc::new(UInt64Array::from_iter_values(windows.iter().map(|w| w.window))),
        Arc::new(Float64Array::from(scores.loglik.clone())),
        Arc::new(Float64Array::from(scores.replay.clone())),
    ];
    RecordBatch::try_new(schema, cols).map_err(|e| ValidateError::Internal(e.to_string()))
}

/// Per method, the distribution of its windows' log-likelihoods and replay errors.
fn method_summaries(windows: &[SimWindow], scores: &Scores, names: &[String; 3]) -> Vec<MethodSummary> {
    let per_method: Vec<Vec<f64>> = (0..3)
        .map(|m| windows.iter().zip(&scores.loglik).filter(|(w, _)| w.method == m).map(|(_, l)| *l).collect())
        .collect();
    let per_method_replay: Vec<Vec<f64>> = (0..3)
        .map(|m| windows.iter().zip(&scores.replay).filter(|(w, _)| w.method == m).map(|(_, r)| *r).collect())
        .collect();
    let real_q05 = quantile(&per_method[0], 0.05);
    names
        .iter()
        .zip(per_method.iter().zip(&per_method_replay))
        .map(|(name, (v, r))| MethodSummary {
            method: name.to_string(),
            windows: v.len(),
            median: quantile(v, 0.5),
            q05: quantile(v, 0.05),
            q25: quantile(v, 0.25),
            q75: quantile(v, 0.75),
            q95: quantile(v, 0.95),
            above_real_q05: v.iter().filter(|&&l| l > real_q05).count() as f64 / v.len().max(1) as f64,
            replay_median: quantile(r, 0.5),
            replay_above_1mm: r.iter().filter(|&&x| x > 1e-3).count() as f64 / r.len().max(1) as f64,
            replay_above_1cm: r.iter().filter(|&&x| x > 1e-2).count() as f64 / r.len().max(1) as f64,
        })
        .collect()
}

/// Log-density of `x` under the maximum-likelihood Gaussian of `samples` with `ridge` added to
/// the covariance's diagonal (Cholesky factorization).
pub fn gaussian_loglik(samples: &[Vec<f64>], x: &[f64], ridge: f64) -> f64 {
    let d = x.len();
    let n = samples.len() as f64;
    let mean: Vec<f64> = (0..d).map(|i| samples.iter().map(|s| s[i]).sum::<f64>() / n).collect();
    let mut cov = vec![0f64; d * d];
    for s in samples {
        for i in 0..d {
            for j in 0..=i {
                cov[i * d + j] += (s[i] - mean[i]) * (s[j] - mean[j]) / n;
            }
        }
    }
    for i in 0..d {
        cov[i * d + i] += ridge;
    }
    // Cholesky: cov = L L^T (lower triangle).
    let mut l = vec![0f64; d * d];
    for i in 0..d {
        for j in 0..=i {
            let mut sum = cov[i * d + j];
            for m in 0..j {
                sum -= l[i * d + m] * l[j * d + m];
            }
            if i == j {
                l[i * d + i] = sum.max(f64::MIN_POSITIVE).sqrt();
            } else {
                l[i * d + j] = sum / l[j * d + j];
            }
        }
    }
    // Solve L z = x - mean; log p = -0.5 |z|^2 - sum ln L_ii - d/2 ln(2 pi).
    let mut z = vec![0f64; d];
    for i in 0..d {
        let mut sum = x[i] - mean[i];
        for m in 0..i {
            sum -= l[i * d + m] * z[m];
        }
        z[i] = sum / l[i * d + i];
    }
    let log_det_half: f64 = (0..d).map(|i| l[i * d + i].ln()).sum();
    -0.5 * z.iter().map(|v| v * v).sum::<f64>() - log_det_half - 0.5 * d as f64 * (2.0 * std::f64::consts::PI).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_loglik_matches_the_closed_form() {
        // Samples of a 2-D standard normal's corners: mean 0, covariance I (ML estimate).
        let s = vec![vec![1.0, 1.0], vec![-1.0, -1.0], vec![1.0, -1.0], vec![-1.0, 1.0]];
        let l = gaussian_loglik(&s, &[0.0, 0.0], 0.0);
        assert!((l + (2.0 * std::f64::consts::PI).ln()).abs() < 1e-12, "{l}");
        let l1 = gaussian_loglik(&s, &[1.0, 0.0], 0.0);
        assert!((l - l1 - 0.5).abs() < 1e-12);
        // Degenerate samples stay finite thanks to the ridge.
        let flat = vec![vec![0.5, 0.5]; 10];
        assert!(gaussian_loglik(&flat, &[0.5, 0.6], 1e-6).is_finite());
    }

    #[test]
    fn quantiles_interpolate() {
        let v = [3.0, 1.0, 2.0, 4.0, 5.0];
        assert_eq!(quantile(&v, 0.5), 3.0);
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 0.25), 2.0);
        assert!(quantile(&[], 0.5).is_nan());
    }
}
