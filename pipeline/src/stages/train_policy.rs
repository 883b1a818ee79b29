//! Offline goal-conditioned RL on a job directory's tables (docs/METHOD.md section 9):
//! `caiac train-policy`. On kitchen specs it trains the goal-conditioned skill model instead
//! ([`skill`], section 13).
//!
//! Reads `transitions` and, for the augmented variants, `influence` (and for `caiac-shards`
//! `counterfactuals`) through their manifests (every file checked against its hash), the way
//! any trainer would, and trains TD3+BC (pick&lift) or TD3 (push) ([`crate::engines::td3`]).
//! Each batch:
//!
//! - **Real rows** (share `1 - cf_ratio`): the row's goal is relabelled with HER "future" with
//!   probability `her_ratio`: the next achieved goal of step `t + floor(U * (T - t))` of the same
//!   episode; with probability `random_goals` (0.25) the next achieved goal of a uniformly drawn
//!   row of the dataset. Other rows keep their desired goal.
//! - **Counterfactual samples** (share `cf_ratio`), `caiac`: drawn fresh, as the reference
//!   does ([`Sampler::fresh_sample`]): a base row uniformly, a future step `f`, and per object
//!   entity uncontrolled at the base step, the next one, `f` and the one after, a donor drawn
//!   uniformly from that entity's uncontrolled steps, redrawn by augment's collision test
//!   ([`crate::engines::collisions`]). The goal is the achieved goal after `f` with the swapped
//!   entities' parts the donors' (`--cf-goals future`, the reference's; `mixed`: the desired
//!   goal with probability `1 - her_ratio`, an entity controlled later not swapped).
//! - `caiac-shards`: the same from the materialized `counterfactuals` table: a base row
//!   uniformly, then one of its counterfactual rows (copies); a base row without any serves
//!   unswapped; an entity controlled at the goal's step is put back.
//! - `random-swap`: the foil `validate` uses, built on the fly: a base row drawn uniformly, as
//!   many object entities as a fresh CAIAC sample swaps, drawn uniformly, each from a
//!   uniformly drawn donor row, ignoring influence.
//! - `coda-action`: `caiac`'s fresh sampling on the attention-mask scores of the
//!   `influence_mask` table (`caiac score --scorer mask`; docs/METHOD.md section 12).
//! - `coda`: CoDA's fresh sampling ([`Sampler::coda_sample`]): a base row uniformly, a future
//!   step `f`, and for every component of the mask shared by the base step and `f` that does
//!   not hold the action (it may hold the agent, as in the reference), a donor row drawn
//!   uniformly from the dataset; when the set is a component there too, its entities are
//!   copied from the donor, else it stays.
//! - Counterfactual samples get a random goal with probability `random_goals` too: a real
//!   row's next achieved goal, or with `--random-goals-from counterfactuals` another sample's
//!   of the batch. (The reference relabels with random goals only without augmentation;
//!   docs/METHOD.md section 9 gives the measurements behind ours.)
//!
//! Rewards are recomputed from the (counterfactual) next achieved goal and the sample's goal
//! with the env spec's sparse reward. The output is a policy directory (`policy.safetensors`
//! with the actor, `card.json` with the data hashes, settings, normalizers and the training
//! curve), written to a hidden sibling and moved into place when complete; with
//! `--snapshot-every N` it also holds the actor every `N` steps as policy directories of their
//! own (`snapshots/step-NNNNNNN`), for success against training steps.

use crate::data::columns::{column, dictionary_names, finite_f32_list, fixed_size_list, primitive};
use crate::data::episode_index::EpisodeIndex;
use crate::data::output::Staging;
use crate::data::table::{Manifest, OutputKind, TableError, check_output, move_into_place, read_file};
use crate::engines::collisions::{self, DEFAULT_REDRAWS, Draw, Geometry, Positions};
use crate::engines::td3::{Batch, Normalizer, Td3, Td3Settings};
pub use crate::engines::td3::{
    CARD, CfGoals, CurvePoint, PolicyCard, RandomGoalsFrom, SNAPSHOTS, Variant, WEIGHTS, load_card, snapshot_path,
};
use crate::rng::Rng;
use arrow::array::{Array, AsArray, BooleanArray, ListArray};
use arrow::datatypes::{Float32Type, UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{Device, Tensor};

/// The flags of `caiac train-policy` and the `[policy]` table of a job file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct TrainPolicyConfig {
    /// Job directory holding `transitions` (and `counterfactuals`, `influence` for the
    /// augmented variants).
    #[arg(long)]
    #[serde(skip)]
    pub dir: PathBuf,
    /// Policy directory to write.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = Variant::Caiac)]
    #[serde(skip)]
    pub variant: Variant,
    /// Gradient steps (METHOD 9: 120k pick&lift, 1.2M push).
    #[arg(long, default_value_t = TrainPolicyConfig::default().steps)]
    pub steps: usize,
    #[arg(long, default_value_t = TrainPolicyConfig::default().batch_size)]
    pub batch_size: usize,
    /// Counterfactual share of each batch; default by task (METHOD 9: 0.9 pick&lift, 0.5 push).
    #[arg(long)]
    pub cf_ratio: Option<f64>,
    /// Share of real rows relabelled with a future achieved goal (HER "future").
    #[arg(long, default_value_t = TrainPolicyConfig::default().her_ratio)]
    pub her_ratio: f64,
    /// Goals of the counterfactual samples: `future` (the reference: always a future achieved
    /// goal) or `mixed` (as the real rows: future with probability `her_ratio`, else the
    /// desired goal).
    #[arg(long, value_enum, default_value_t = TrainPolicyConfig::default().cf_goals)]
    pub cf_goals: CfGoals,
    /// Share of samples whose goal is the next achieved goal of a uniformly drawn real row
    /// (real rows: instead of their desired goal; counterfactual samples: instead of the goal
    /// above), for every variant. The reference uses 0.25 without augmentation and 0 with
    /// (`--random-goals 0` for its augmented runs); docs/METHOD.md section 9 says why ours
    /// does not.
    #[arg(long, default_value_t = TrainPolicyConfig::default().random_goals)]
    pub random_goals: f64,
    /// Where the counterfactual samples' random goals come from: `real` rows or other
    /// `counterfactuals` of the same batch (real rows always draw from real rows).
    #[arg(long, value_enum, default_value_t = TrainPolicyConfig::default().random_goals_from)]
    pub random_goals_from: RandomGoalsFrom,
    /// TD3+BC's alpha; default by task (2.5 pick&lift; push trains plain TD3). 0 = plain TD3.
    #[arg(long)]
    pub bc_alpha: Option<f64>,
    /// Record the training curve every this many steps.
    #[arg(long, default_value_t = TrainPolicyConfig::default().log_every)]
    pub log_every: usize,
    /// Also keep the actor every this many steps, each a complete policy directory
    /// `snapshots/step-NNNNNNN` inside the output (evaluate it like the final policy, for
    /// success against training steps). 0 = none.
    #[arg(long, default_value_t = TrainPolicyConfig::default().snapshot_every)]
    pub snapshot_every: usize,
    /// Kitchen skill model: actions per latent, `K` (METHOD 13: 10). The kitchen keys are
    /// recorded (in a job's fingerprint too) only when they differ from the defaults, so adding
    /// them left the Fetch jobs' fingerprints as they were.
    #[arg(long, default_value_t = TrainPolicyConfig::default().skill_length)]
    #[serde(skip_serializing_if = "is_default_skill_length")]
    pub skill_length: usize,
    /// Kitchen: probability an uncontrolled object is swapped in a counterfactual sample.
    #[arg(long, default_value_t = TrainPolicyConfig::default().swap_prob)]
    #[serde(skip_serializing_if = "is_default_swap_prob")]
    pub swap_prob: f64,
    /// Kitchen: `p` of the goal's geometric offset past the window.
    #[arg(long, default_value_t = TrainPolicyConfig::default().goal_p)]
    #[serde(skip_serializing_if = "is_default_goal_p")]
    pub goal_p: f64,
    #[arg(long, default_value_t = 0)]
    #[serde(skip)]
    pub seed: u64,
    /// cpu or cuda.
    #[arg(long, value_parser = crate::engines::world_model::parse_device, default_value = "cpu")]
    #[serde(skip, default = "crate::engines::world_model::cpu")]
    pub device: Device,
    #[arg(skip = true)]
    #[serde(skip)]
    pub progress: bool,
}

impl Default for TrainPolicyConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::new(),
            out: PathBuf::new(),
            variant: Variant::Caiac,
            steps: 120_000,
            batch_size: 512,
            cf_ratio: None,
            her_ratio: 0.5,
            cf_goals: CfGoals::Future,
            random_goals: 0.25,
            random_goals_from: RandomGoalsFrom::Real,
            bc_alpha: None,
            log_every: 1000,
            snapshot_every: 0,
            skill_length: 10,
            swap_prob: 0.8,
            goal_p: 0.05,
            seed: 0,
            device: Device::Cpu,
            progress: false,
        }
    }
}

fn is_default_skill_length(v: &usize) -> bool {
    *v == TrainPolicyConfig::default().skill_length
}

fn is_default_swap_prob(v: &f64) -> bool {
    *v == TrainPolicyConfig::default().swap_prob
}

fn is_default_goal_p(v: &f64) -> bool {
    *v == TrainPolicyConfig::default().goal_p
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("{0}")]
    Config(String),
    #[error("{0}")]
    Table(#[from] TableError),
    #[error("libtorch: {}", crate::error::torch_message(.0))]
    Torch(#[from] tch::TchError),
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
}

crate::blame!(PolicyError { user: [Config], wrapped: [Table] });

/// The real transitions, row-major, with each row's episode end (exclusive row index).
struct Real {
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<f32>,
    next_ag: Vec<f32>,
    desired: Vec<f32>,
    episode_end: Vec<u32>,
    /// Each row's episode and step (the keys of a donor draw).
    episode: Vec<u64>,
    t: Vec<u32>,
    /// Each episode's rows.
    index: EpisodeIndex,
    rows: usize,
}

/// Counterfactual rows: their values, base row and swapped object entities (a bit per object).
struct Counterfactuals {
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<f32>,
    base_row: Vec<u32>,
    swapped: Vec<u32>,
    rows: usize,
    /// Counterfactual rows grouped by base row: those of base row `b` are
    /// `by_base[of_base[b]..of_base[b + 1]]`.
    of_base: Vec<u32>,
    by_base: Vec<u32>,
}

impl Counterfactuals {
    /// Group the rows by base row (a counting sort), for sampling a base row first.
    fn index_by_base(&mut self, real_rows: usize) {
        let mut of_base = vec![0u32; real_rows + 1];
        for &b in &self.base_row {
            of_base[b as usize + 1] += 1;
        }
        for b in 0..real_rows {
            of_base[b + 1] += of_base[b];
        }
        let mut next = of_base.clone();
        let mut by_base = vec![0u32; self.rows];
        for (c, &b) in self.base_row.iter().enumerate() {
            by_base[next[b as usize] as usize] = c as u32;
            next[b as usize] += 1;
        }
        (self.of_base, self.by_base) = (of_base, by_base);
    }

    /// The counterfactual rows of a base row.
    fn of(&self, base: usize) -> &[u32] {
        &self.by_base[self.of_base[base] as usize..self.of_base[base + 1] as usize]
    }
}

/// Where each object entity lives: its observation range and its goal dims (goal index,
/// observation index).
struct Objects {
    obs: Vec<std::ops::Range<usize>>,
    goal: Vec<Vec<(usize, usize)>>,
    names: Vec<String>,
}

impl Objects {
    fn of(spec: &EnvSpec) -> Self {
        let objects: Vec<_> = spec.objects().collect();
        Self {
            obs: objects.iter().map(|e| e.obs.range()).collect(),
            goal: objects.iter().map(|e| spec.goal_dims_of(e)).collect(),
            names: objects.iter().map(|e| e.name.clone()).collect(),
        }
    }
}

/// The mask's components of every row (`coda`), from a mask-scored influence table.
struct Components {
    /// `masks[row * entities + j]`: the bitmask of the tokens (entities in spec order, then
    /// the action) in entity `j`'s component at the row's step.
    masks: Vec<u64>,
    entities: usize,
    /// The action token's bit: a set holding it is never swapped.
    action: u64,
    /// Per entity token: its observation slice, and its object index (`None` for the agent,
    /// which has no goal part).
    obs: Vec<std::ops::Range<usize>>,
    object_of: Vec<Option<usize>>,
}

impl Components {
    /// The components `masks` (`masks[row * entities + j]`, entities in `spec` order) with the
    /// spec's action bit and per-entity slices.
    fn of_masks(spec: &EnvSpec, masks: Vec<u64>) -> Self {
        Components {
            masks,
            entities: spec.entities.len(),
            action: crate::data::influence::ComponentBits::for_spec(spec).action,
            obs: spec.entities.iter().map(|e| e.obs.range()).collect(),
            object_of: spec.entities.iter().map(|e| spec.objects().position(|o| o.name == e.name)).collect(),
        }
    }

    /// The row's swappable sets: its distinct components free of the action (the agent may be
    /// in one, as in the reference).
    fn sets(&self, row: usize) -> Vec<u64> {
        let mut sets: Vec<u64> = self.masks[row * self.entities..(row + 1) * self.entities]
            .iter()
            .copied()
            .filter(|m| m & self.action == 0)
            .collect();
        sets.sort_unstable();
        sets.dedup();
        sets
    }

    /// Whether `set` is a component at `row`: the component of its first member is the set.
    fn is_component(&self, row: usize, set: u64) -> bool {
        let first = set.trailing_zeros() as usize;
        first < self.entities && self.masks[row * self.entities + first] == set
    }
}

/// `Components` from a mask-scored influence table's `component` column.
fn read_components(dir: &Path, manifest: &Manifest, real: &Real, spec: &EnvSpec) -> Result<Components, PolicyError> {
    let names: Vec<&str> = spec.entities.iter().map(|e| e.name.as_str()).collect();
    let n = names.len();
    let mut masks = vec![0u64; real.rows * n];
    for path in manifest.file_paths(dir) {
        let b = read_file(&path, Some(&["episode", "t", "entity", crate::data::influence::COMPONENT]))?;
        let ep = primitive::<UInt64Type>(&b, "episode", &path)?;
        let t = primitive::<UInt32Type>(&b, "t", &path)?;
        let entity = dictionary_names(&b, "entity", &path)?;
        let comp = primitive::<UInt64Type>(&b, crate::data::influence::COMPONENT, &path)?;
        for (i, name) in entity.iter().enumerate() {
            if let (Some(row), Some(j)) =
                (real.index.row(ep.value(i), t.value(i)), names.iter().position(|x| x == name))
            {
                masks[row * n + j] = comp.value(i);
            }
        }
    }
    Ok(Components::of_masks(spec, masks))
}

/// The influence table `variant` samples from: `influence_mask` for the baselines, else
/// `influence`.
fn influence_table(variant: Variant) -> &'static str {
    if matches!(variant, Variant::Coda | Variant::CodaAction) { INFLUENCE_MASK } else { "influence" }
}

/// The influence table at `idir` was scored the way `variant` needs: by the attention mask
/// for `coda` and `coda-action`, by CAI for the rest.
fn check_scorer(iman: &Manifest, idir: &Path, variant: Variant) -> Result<(), PolicyError> {
    let mask = influence_table(variant) == INFLUENCE_MASK;
    let scorer = iman.metadata.get(crate::data::influence::SCORER).map(String::as_str);
    crate::ensure!(
        (scorer == Some("mask")) == mask,
        PolicyError::Config,
        "{}: scored by {}, but variant `{}` needs {}",
        idir.display(),
        scorer.unwrap_or("CAI"),
        variant,
        if mask { "a mask-scored table (`caiac score --scorer mask`)" } else { "CAI scores (`caiac score`)" }
    );
    Ok(())
}

fn verified(dir: &Path, table: &str, spec: &EnvSpec) -> Result<Manifest, PolicyError> {
    let manifest = Manifest::load_verified(dir)?;
    manifest.check_table(table, dir)?;
    manifest.check_spec(spec, dir)?;
    Ok(manifest)
}

fn read_real(dir: &Path, manifest: &Manifest, spec: &EnvSpec) -> Result<Real, PolicyError> {
    let (od, ad, gd) = (spec.obs_dim, spec.action_dim, spec.goal_dim());
    let mut r = Real {
        obs: vec![],
        next_obs: vec![],
        action: vec![],
        next_ag: vec![],
        desired: vec![],
        episode_end: vec![],
        episode: vec![],
        t: vec![],
        index: EpisodeIndex::new(),
        rows: 0,
    };
    let cols = ["episode", "t", "obs", "action", "next_obs", "next_achieved_goal", "desired_goal"];
    for path in manifest.file_paths(dir) {
        let b = read_file(&path, Some(&cols))?;
        let ep = primitive::<UInt64Type>(&b, "episode", &path)?;
        let t = primitive::<UInt32Type>(&b, "t", &path)?;
        r.obs.extend_from_slice(finite_f32_list(&b, "obs", &path, Some(od))?.1.values());
        r.next_obs.extend_from_slice(finite_f32_list(&b, "next_obs", &path, Some(od))?.1.values());
        r.action.extend_from_slice(finite_f32_list(&b, "action", &path, Some(ad))?.1.values());
        r.next_ag.extend_from_slice(finite_f32_list(&b, "next_achieved_goal", &path, Some(gd))?.1.values());
        r.desired.extend_from_slice(finite_f32_list(&b, "desired_goal", &path, Some(gd))?.1.values());
        r.episode.extend_from_slice(ep.values());
        r.t.extend_from_slice(t.values());
        r.index.extend(ep.values(), t.values(), &path)?;
        r.rows += b.num_rows();
    }
    // Each row's episode end (exclusive): scan backwards over the episode ids.
    let mut ends = vec![0u32; r.rows];
    let mut end = r.rows;
    for row in (0..r.rows).rev() {
        if row + 1 < r.rows && r.episode[row + 1] != r.episode[row] {
            end = row + 1;
        }
        ends[row] = end as u32;
    }
    r.episode_end = ends;
    Ok(r)
}

fn read_counterfactuals(
    dir: &Path,
    manifest: &Manifest,
    spec: &EnvSpec,
    real: &Real,
    objects: &Objects,
) -> Result<Counterfactuals, PolicyError> {
    let (od, ad) = (spec.obs_dim, spec.action_dim);
    let mut c = Counterfactuals {
        obs: vec![],
        next_obs: vec![],
        action: vec![],
        base_row: vec![],
        swapped: vec![],
        rows: 0,
        of_base: vec![],
        by_base: vec![],
    };
    let cols = ["episode", "t", "obs", "action", "next_obs", "swapped_entities"];
    for path in manifest.file_paths(dir) {
        let b = read_file(&path, Some(&cols))?;
        let ep = primitive::<UInt64Type>(&b, "episode", &path)?;
        let t = primitive::<UInt32Type>(&b, "t", &path)?;
        c.obs.extend_from_slice(fixed_size_list::<Float32Type>(&b, "obs", &path, Some(od))?.1.values());
        c.next_obs.extend_from_slice(fixed_size_list::<Float32Type>(&b, "next_obs", &path, Some(od))?.1.values());
        c.action.extend_from_slice(fixed_size_list::<Float32Type>(&b, "action", &path, Some(ad))?.1.values());
        let swapped = column::<ListArray>(&b, "swapped_entities", &path)?;
        for i in 0..b.num_rows() {
            let base = real.index.row(ep.value(i), t.value(i)).ok_or_else(|| TableError::Invalid {
                path: path.clone(),
                message: format!(
                    "names step {} of base episode {}, which the transitions table does not hold",
                    t.value(i),
                    ep.value(i)
                ),
            })?;
            c.base_row.push(base as u32);
            let names = swapped.value(i);
            let names = names.as_string_opt::<i32>().ok_or_else(|| TableError::Invalid {
                path: path.clone(),
                message: "column `swapped_entities` is not a list of strings".into(),
            })?;
            let mut bits = 0u32;
            for k in 0..names.len() {
                let Some(e) = objects.names.iter().position(|n| n == names.value(k)) else {
                    return Err(TableError::Invalid {
                        path: path.clone(),
                        message: format!("swapped entity `{}` is not an object of the env spec", names.value(k)),
                    }
                    .into());
                };
                bits |= 1 << e;
            }
            c.swapped.push(bits);
        }
        c.rows += b.num_rows();
    }
    c.index_by_base(real.rows);
    Ok(c)
}

/// `controlled[row * objects + e]` from the influence table.
fn read_controlled(dir: &Path, manifest: &Manifest, real: &Real, objects: &Objects) -> Result<Vec<bool>, PolicyError> {
    let n = objects.names.len();
    let mut controlled = vec![false; real.rows * n];
    for path in manifest.file_paths(dir) {
        let b = read_file(&path, Some(&["episode", "t", "entity", "controlled"]))?;
        let ep = primitive::<UInt64Type>(&b, "episode", &path)?;
        let t = primitive::<UInt32Type>(&b, "t", &path)?;
        let entity = dictionary_names(&b, "entity", &path)?;
        let flag = column::<BooleanArray>(&b, "controlled", &path)?;
        for (i, name) in entity.iter().enumerate() {
            let (Some(row), Some(e)) =
                (real.index.row(ep.value(i), t.value(i)), objects.names.iter().position(|x| x == name))
            else {
                continue;
            };
            controlled[row * n + e] = flag.value(i);
        }
    }
    Ok(controlled)
}

/// CAIAC's counterfactuals drawn fresh for every sample, as the reference draws them
/// (docs/METHOD.md section 9, "Fresh counterfactuals"): per object entity, a donor drawn
/// uniformly from the steps where that entity is uncontrolled at the step and the next one.
struct Fresh {
    /// `swappable[row * objects + e]`: entity `e` is uncontrolled at the row's step and at the
    /// next step of its episode (at the episode's last step: at that step).
    swappable: Vec<bool>,
    /// Per object entity, the rows where it is swappable: its donor pool.
    pools: Vec<Vec<u32>>,
    /// The scene's collision test with every row's positions (`fetch_cubes`), as augment's.
    resolver: Option<(Geometry, Positions)>,
}

impl Fresh {
    fn new(spec: &EnvSpec, real: &Real, controlled: &[bool], n_obj: usize) -> Fresh {
        let mut swappable = vec![false; real.rows * n_obj];
        let mut pools = vec![Vec::new(); n_obj];
        for row in 0..real.rows {
            let next = if row + 1 < real.episode_end[row] as usize { row + 1 } else { row };
            for (e, pool) in pools.iter_mut().enumerate() {
                let free = !controlled[row * n_obj + e] && !controlled[next * n_obj + e];
                swappable[row * n_obj + e] = free;
                if free {
                    pool.push(row as u32);
                }
            }
        }
        let resolver = Geometry::for_spec(spec).map(|g| {
            let index = real.index.clone();
            let positions = Positions::from_rows(index, &real.obs, &real.next_obs, &g, spec.obs_dim);
            (g, positions)
        });
        Fresh { swappable, pools, resolver }
    }
}

/// Everything a batch is drawn from.
struct Sampler<'a> {
    spec: &'a EnvSpec,
    variant: Variant,
    real: Real,
    /// The materialized counterfactual rows (`caiac-shards`).
    cf: Option<Counterfactuals>,
    /// Donor pools for fresh counterfactuals (`caiac`, `coda-action`, and the swap counts of
    /// `random-swap`).
    fresh: Option<Fresh>,
    /// The mask's components (`coda`).
    components: Option<Components>,
    controlled: Vec<bool>,
    /// `controlled_later[row * objects + e]`: entity `e` is controlled at some step from `row`
    /// to its episode's end (the desired goal is the episode's, so it may need the entity).
    controlled_later: Vec<bool>,
    objects: Objects,
    cf_ratio: f64,
    her_ratio: f64,
    cf_goals: CfGoals,
    random_goals: f64,
    random_goals_from: RandomGoalsFrom,
}

/// `controlled_later` from `controlled` by a backward scan over each episode.
fn controlled_later(controlled: &[bool], episode_end: &[u32], n_obj: usize) -> Vec<bool> {
    let rows = episode_end.len();
    let mut later = controlled.to_vec();
    for row in (0..rows).rev() {
        if row + 1 < episode_end[row] as usize {
            for e in 0..n_obj {
                later[row * n_obj + e] |= later[(row + 1) * n_obj + e];
            }
        }
    }
    later
}

/// A batch in row-major buffers.
#[derive(Default)]
struct Rows {
    obs: Vec<f32>,
    goal: Vec<f32>,
    action: Vec<f32>,
    next_obs: Vec<f32>,
    reward: Vec<f32>,
}

/// One counterfactual sample before its random goal and reward.
struct CfSample {
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    /// The base row, whose action the sample keeps.
    base: usize,
    goal: Vec<f32>,
    /// Object entities swapped.
    swapped: usize,
}

impl Sampler<'_> {
    /// HER "future": a row of the same episode at offset `floor(U * (T - t))` (possibly 0).
    fn future(&self, row: usize, rng: &mut Rng) -> usize {
        let end = self.real.episode_end[row] as usize;
        row + ((rng.next_f64() * (end - row) as f64) as usize).min(end - row - 1)
    }

    fn obs_of<'v>(&self, v: &'v [f32], row: usize) -> &'v [f32] {
        &v[row * self.spec.obs_dim..(row + 1) * self.spec.obs_dim]
    }

    /// A counterfactual sample's goal before its swapped parts are set, and the row whose
    /// `controlled` flags say which swaps it must undo: the future achieved goal of step `f`
    /// (flags of `f`), or with `mixed` and probability `1 - her_ratio` the base's desired goal
    /// (flags of "controlled from here to the episode's end").
    fn cf_goal(&self, base: usize, rng: &mut Rng) -> (Vec<f32>, GoalStep) {
        let gd = self.spec.goal_dim();
        let future = match self.cf_goals {
            CfGoals::Future => true,
            CfGoals::Mixed => rng.next_f64() < self.her_ratio,
        };
        if future {
            let f = self.future(base, rng);
            (self.real.next_ag[f * gd..(f + 1) * gd].to_vec(), GoalStep::Future(f))
        } else {
            (self.real.desired[base * gd..(base + 1) * gd].to_vec(), GoalStep::Desired)
        }
    }

    /// Whether entity `e` of base row `base` may stay swapped for a goal of `step`: controlled
    /// at the future step (or, for the desired goal, anywhere until the episode's end) undoes
    /// the swap.
    fn controlled_at_goal(&self, base: usize, step: GoalStep, e: usize) -> bool {
        let n = self.objects.names.len();
        match step {
            GoalStep::Future(f) => self.controlled[f * n + e],
            GoalStep::Desired => self.controlled_later[base * n + e],
        }
    }

    /// Counterfactual Sampling, fresh (`caiac`): a base row uniformly over the dataset; every
    /// object entity swappable at the base step and at the goal's step gets a donor drawn
    /// uniformly from its pool, redrawn (augment's collision test, [`collisions::resolve`])
    /// while it would interpenetrate another object or a finger; the goal's parts of the
    /// swapped entities are the donor's next positions.
    fn fresh_sample(&self, fresh: &Fresh, rng: &mut Rng) -> CfSample {
        let real = &self.real;
        let n = self.objects.names.len();
        let base = rng.below(real.rows as u64) as usize;
        let (mut goal, step) = self.cf_goal(base, rng);
        let allowed = |e: usize| {
            // A swappable base entity is in its own pool, so the pool is not empty.
            fresh.swappable[base * n + e]
                && match step {
                    GoalStep::Future(f) => fresh.swappable[f * n + e],
                    GoalStep::Desired => !self.controlled_later[base * n + e],
                }
        };
        let tries = if fresh.resolver.is_some() { 1 + DEFAULT_REDRAWS } else { 1 };
        let (mut draws, mut donors) = (Vec::new(), Vec::new());
        for e in (0..n).filter(|&e| allowed(e)) {
            for _ in 0..tries {
                let pool = &fresh.pools[e];
                let donor = pool[rng.below(pool.len() as u64) as usize] as usize;
                draws.push(Draw { entity: e, donor_episode: real.episode[donor], donor_t: real.t[donor] });
                donors.push(donor);
            }
        }
        let chosen: Vec<usize> = match &fresh.resolver {
            Some((geometry, positions)) => {
                collisions::resolve(geometry, positions, real.episode[base], real.t[base], 1, &draws).chosen
            }
            None => (0..draws.len()).collect(),
        };
        let mut obs = self.obs_of(&real.obs, base).to_vec();
        let mut next_obs = self.obs_of(&real.next_obs, base).to_vec();
        for &c in &chosen {
            let (e, donor) = (draws[c].entity, donors[c]);
            let range = self.objects.obs[e].clone();
            obs[range.clone()].copy_from_slice(&self.obs_of(&real.obs, donor)[range.clone()]);
            next_obs[range.clone()].copy_from_slice(&self.obs_of(&real.next_obs, donor)[range]);
            for &(gi, oi) in &self.objects.goal[e] {
                goal[gi] = next_obs[oi];
            }
        }
        CfSample { obs, next_obs, base, goal, swapped: chosen.len() }
    }

    /// CoDA's sampling, fresh (`coda`; the reference's `compute_counterfactuals_coda`): a base
    /// row uniformly, its goal step `f`; for every action-free component shared by the base
    /// step and `f` (the agent's included), one donor row drawn uniformly from the dataset,
    /// whose entities of the set are copied when the set is a component of the donor's step too. The goal's parts of the swapped
    /// entities are the donor's next positions, as for `caiac`. (With `--cf-goals mixed` and
    /// the desired goal, the base step's sets are used.)
    fn coda_sample(&self, comps: &Components, rng: &mut Rng) -> CfSample {
        let real = &self.real;
        let base = rng.below(real.rows as u64) as usize;
        let (mut goal, step) = self.cf_goal(base, rng);
        let mut sets = comps.sets(base);
        if let GoalStep::Future(f) = step {
            let at_f = comps.sets(f);
            sets.retain(|s| at_f.contains(s));
        }
        let mut obs = self.obs_of(&real.obs, base).to_vec();
        let mut next_obs = self.obs_of(&real.next_obs, base).to_vec();
        let mut swapped = 0;
        for set in sets {
            let donor = rng.below(real.rows as u64) as usize;
            if !comps.is_component(donor, set) {
                continue;
            }
            for k in (0..comps.entities).filter(|k| set & (1 << k) != 0) {
                let range = comps.obs[k].clone();
                obs[range.clone()].copy_from_slice(&self.obs_of(&real.obs, donor)[range.clone()]);
                next_obs[range.clone()].copy_from_slice(&self.obs_of(&real.next_obs, donor)[range]);
                if let Some(e) = comps.object_of[k] {
                    for &(gi, oi) in &self.objects.goal[e] {
                        goal[gi] = next_obs[oi];
                    }
                    swapped += 1;
                }
            }
        }
        CfSample { obs, next_obs, base, goal, swapped }
    }

    /// Counterfactual Sampling from the shards (`caiac-shards`): the base row uniformly over
    /// the dataset, then one of its counterfactual rows (copies); a base with none (no entity
    /// uncontrollable at t and t+1) keeps its real slices, as the reference's buffer does.
    fn shard_sample(&self, cf: &Counterfactuals, rng: &mut Rng) -> CfSample {
        let real = &self.real;
        let od = self.spec.obs_dim;
        let base = rng.below(real.rows as u64) as usize;
        let copies = cf.of(base);
        let (mut goal, step) = self.cf_goal(base, rng);
        let Some(&c) = copies.get(rng.below(copies.len().max(1) as u64) as usize) else {
            let (obs, next_obs) = (self.obs_of(&real.obs, base).to_vec(), self.obs_of(&real.next_obs, base).to_vec());
            return CfSample { obs, next_obs, base, goal, swapped: 0 };
        };
        let c = c as usize;
        let (mut obs, mut next_obs) = (self.obs_of(&cf.obs, c).to_vec(), self.obs_of(&cf.next_obs, c).to_vec());
        let mut swapped = 0;
        for e in (0..self.objects.names.len()).filter(|e| cf.swapped[c] & (1 << e) != 0) {
            if self.controlled_at_goal(base, step, e) {
                // Controlled at the goal's step: not swapped for this sample.
                let range = self.objects.obs[e].clone();
                obs[range.clone()].copy_from_slice(&real.obs[base * od..][range.clone()]);
                next_obs[range.clone()].copy_from_slice(&real.next_obs[base * od..][range]);
            } else {
                swapped += 1;
                for &(gi, oi) in &self.objects.goal[e] {
                    goal[gi] = next_obs[oi];
                }
            }
        }
        CfSample { obs, next_obs, base, goal, swapped }
    }

    /// The foil (`random-swap`): a base row drawn uniformly, as many object entities as a
    /// fresh CAIAC sample swaps, drawn uniformly, each from a uniformly drawn donor row,
    /// ignoring influence; the goal as for `caiac`, without the controlled check.
    fn random_swap_sample(&self, fresh: &Fresh, rng: &mut Rng) -> CfSample {
        let real = &self.real;
        let od = self.spec.obs_dim;
        let n_obj = self.objects.names.len();
        let k = self.fresh_sample(fresh, rng).swapped;
        let base = rng.below(real.rows as u64) as usize;
        let (mut goal, _) = self.cf_goal(base, rng);
        let (mut obs, mut next_obs) =
            (self.obs_of(&real.obs, base).to_vec(), self.obs_of(&real.next_obs, base).to_vec());
        for e in crate::rng::sample_indices(n_obj, k.min(n_obj), rng) {
            let donor = rng.below(real.rows as u64) as usize;
            let range = self.objects.obs[e].clone();
            obs[range.clone()].copy_from_slice(&real.obs[donor * od..][range.clone()]);
            next_obs[range.clone()].copy_from_slice(&real.next_obs[donor * od..][range]);
            for &(gi, oi) in &self.objects.goal[e] {
                goal[gi] = next_obs[oi];
            }
        }
        CfSample { obs, next_obs, base, goal, swapped: k }
    }

    fn push(&self, out: &mut Rows, obs: &[f32], next_obs: &[f32], action: &[f32], goal: &[f32]) {
        let next_ag = self.spec.achieved_goal(next_obs);
        out.reward.push(self.spec.reward(&next_ag, goal).unwrap_or(-1.0));
        out.obs.extend_from_slice(obs);
        out.next_obs.extend_from_slice(next_obs);
        out.action.extend_from_slice(action);
        out.goal.extend_from_slice(goal);
    }

    fn sample(&self, n: usize, rng: &mut Rng) -> Rows {
        let (ad, gd) = (self.spec.action_dim, self.spec.goal_dim());
        let real = &self.real;
        let g = |v: &'_ [f32], r: usize| -> Vec<f32> { v[r * gd..(r + 1) * gd].to_vec() };
        let mut out = Rows::default();
        let n_cf = match self.variant {
            Variant::None => 0,
            _ => (self.cf_ratio * n as f64).round() as usize,
        };
        for _ in 0..n - n_cf {
            let r = rng.below(real.rows as u64) as usize;
            let u = rng.next_f64();
            let goal = if u < self.her_ratio {
                g(&real.next_ag, self.future(r, rng))
            } else if u < self.her_ratio + self.random_goals {
                g(&real.next_ag, rng.below(real.rows as u64) as usize)
            } else {
                g(&real.desired, r)
            };
            let action = &real.action[r * ad..(r + 1) * ad];
            self.push(&mut out, self.obs_of(&real.obs, r), self.obs_of(&real.next_obs, r), action, &goal);
        }
        let mut samples: Vec<CfSample> = (0..n_cf)
            .map(|_| match (self.variant, &self.fresh, &self.cf) {
                (Variant::Caiac | Variant::CodaAction, Some(fresh), _) => self.fresh_sample(fresh, rng),
                (Variant::Coda, _, _) if self.components.is_some() => {
                    self.coda_sample(self.components.as_ref().expect("loaded"), rng)
                }
                (Variant::CaiacShards, _, Some(cf)) => self.shard_sample(cf, rng),
                (Variant::RandomSwap, Some(fresh), _) => self.random_swap_sample(fresh, rng),
                _ => unreachable!("run() loads what variant {} samples from", self.variant),
            })
            .collect();
        // Random goals (share `random_goals`): a real row's next achieved goal, or another
        // counterfactual sample's of this batch.
        if self.random_goals > 0.0 {
            for i in 0..samples.len() {
                if rng.next_f64() < self.random_goals {
                    samples[i].goal = match self.random_goals_from {
                        RandomGoalsFrom::Real => g(&real.next_ag, rng.below(real.rows as u64) as usize),
                        RandomGoalsFrom::Counterfactuals => {
                            self.spec.achieved_goal(&samples[rng.below(samples.len() as u64) as usize].next_obs)
                        }
                    };
                }
            }
        }
        for c in &samples {
            self.push(&mut out, &c.obs, &c.next_obs, &real.action[c.base * ad..(c.base + 1) * ad], &c.goal);
        }
        out
    }
}

/// Which step a counterfactual sample's goal comes from.
#[derive(Debug, Clone, Copy)]
enum GoalStep {
    /// The achieved goal after this (future) row of the base episode.
    Future(usize),
    /// The base row's desired goal.
    Desired,
}

/// What a training run did.
#[derive(Debug, Clone, Serialize)]
pub struct TrainPolicySummary {
    pub out: PathBuf,
    pub variant: Variant,
    pub steps: usize,
    pub seconds: f64,
    pub steps_per_second: f64,
    /// TD3's critic loss at the end (a kitchen skill model: its action MSE).
    pub final_critic_loss: f64,
    /// TD3's actor loss at the end (a kitchen skill model: its KL to the prior).
    pub final_actor_loss: f64,
}

pub mod skill;

/// Whether `spec` is a kitchen spec (its policies are skill models, [`skill`]).
pub use crate::kitchen::is_kitchen;

/// The job directory's mask-scored influence table, which `coda` and `coda-action` read.
pub const INFLUENCE_MASK: &str = "influence_mask";

/// The task's defaults: (cf_ratio, bc_alpha), METHOD 9.
fn task_defaults(spec: &EnvSpec) -> (f64, Option<f64>) {
    match spec.simulator.as_ref().map(|s| s.task.as_str()) {
        Some("push") => (0.5, None),
        _ => (0.9, Some(2.5)),
    }
}

/// The tables of a job directory `variant` reads: the transitions, for the augmented variants
/// the influence table, for `caiac-shards` also the counterfactuals (the job's fingerprints
/// name the same).
pub fn tables_read(variant: Variant) -> Vec<&'static str> {
    let mut tables = vec!["transitions"];
    match variant {
        Variant::None => {}
        Variant::Coda | Variant::CodaAction => tables.push(INFLUENCE_MASK),
        _ => tables.push("influence"),
    }
    if variant == Variant::CaiacShards {
        tables.push("counterfactuals");
    }
    tables
}

/// What a batch is drawn from, with the hashes of the tables read and the normalizers.
struct Loaded<'a> {
    sampler: Sampler<'a>,
    data: HashMap<String, String>,
    obs_norm: Normalizer,
    goal_norm: Normalizer,
}

/// Reads (and checks) the tables `cfg.variant` samples from: the transitions, and for the
/// augmented variants the influence table (`caiac-shards`: also the counterfactuals).
fn load<'a>(
    spec: &'a EnvSpec,
    cfg: &TrainPolicyConfig,
    cf_ratio: f64,
    random_goals: f64,
) -> Result<Loaded<'a>, PolicyError> {
    let tdir = cfg.dir.join("transitions");
    let (cdir, idir) = (cfg.dir.join("counterfactuals"), cfg.dir.join(influence_table(cfg.variant)));
    let augmented = cfg.variant != Variant::None;
    let shards = cfg.variant == Variant::CaiacShards;
    if !tdir.is_dir() {
        return Err(PolicyError::Config(format!(
            "{}: no transitions table; pass the job directory with --dir",
            tdir.display()
        )));
    }
    let inputs = tables_read(cfg.variant).into_iter().map(|t| cfg.dir.join(t)).collect::<Vec<PathBuf>>();
    let tman = verified(&tdir, "transitions", spec)?;
    let real = read_real(&tdir, &tman, spec)?;
    if real.rows == 0 {
        return Err(PolicyError::Config(format!("{}: the transitions table is empty", tdir.display())));
    }
    let objects = Objects::of(spec);
    let mut data = HashMap::from([("transitions".to_string(), tman.content_hash())]);
    let n_obj = objects.names.len();
    if let Some(d) = inputs.iter().skip(1).find(|d| !d.is_dir()) {
        return Err(PolicyError::Config(format!(
            "{}: missing; variant `{}` needs the score stage's influence table{} (or use --variant none)",
            d.display(),
            cfg.variant,
            if shards { " and the augment stage's counterfactuals" } else { "" }
        )));
    }
    let mut components = None;
    let controlled = if augmented {
        let iman = verified(&idir, "influence", spec)?;
        iman.check_derived_from(&idir, "transitions", &tman.content_hash(), &tdir)?;
        check_scorer(&iman, &idir, cfg.variant)?;
        data.insert(influence_table(cfg.variant).into(), iman.content_hash());
        if cfg.variant == Variant::Coda {
            components = Some(read_components(&idir, &iman, &real, spec)?);
        }
        read_controlled(&idir, &iman, &real, &objects)?
    } else {
        vec![false; real.rows * n_obj]
    };
    let cf = if shards {
        let cman = verified(&cdir, "counterfactuals", spec)?;
        cman.check_derived_from(&cdir, "transitions", &tman.content_hash(), &tdir)?;
        let cf = read_counterfactuals(&cdir, &cman, spec, &real, &objects)?;
        if cf.rows == 0 {
            return Err(PolicyError::Config(format!("{}: no counterfactual rows to train on", cdir.display())));
        }
        data.insert("counterfactuals".into(), cman.content_hash());
        Some(cf)
    } else {
        None
    };
    let fresh = matches!(cfg.variant, Variant::Caiac | Variant::CodaAction | Variant::RandomSwap)
        .then(|| Fresh::new(spec, &real, &controlled, n_obj));

    // Normalizers from the data: observations, and goals (achieved and desired).
    let obs_norm = Normalizer::fit(&real.obs, spec.obs_dim);
    let mut goals = real.next_ag.clone();
    goals.extend_from_slice(&real.desired);
    let goal_norm = Normalizer::fit(&goals, spec.goal_dim());
    drop(goals);

    let later = controlled_later(&controlled, &real.episode_end, n_obj);
    let sampler = Sampler {
        spec,
        variant: cfg.variant,
        real,
        cf,
        fresh,
        components,
        controlled,
        controlled_later: later,
        objects,
        cf_ratio,
        her_ratio: cfg.her_ratio,
        cf_goals: cfg.cf_goals,
        random_goals,
        random_goals_from: cfg.random_goals_from,
    };
    Ok(Loaded { sampler, data, obs_norm, goal_norm })
}

/// Runs `caiac train-policy`: TD3 on a Fetch-like spec, the skill model on a kitchen spec.
pub fn run(spec: &EnvSpec, cfg: &TrainPolicyConfig) -> Result<TrainPolicySummary, PolicyError> {
    if is_kitchen(spec) {
        return skill::run(spec, cfg);
    }
    let inputs = tables_read(cfg.variant).into_iter().map(|t| cfg.dir.join(t)).collect::<Vec<PathBuf>>();
    let _lock = check_output(&cfg.out, OutputKind::Policy, &inputs.iter().map(PathBuf::as_path).collect::<Vec<_>>())?;
    let shares = Shares::resolve(spec, cfg)?;
    let started = std::time::Instant::now();
    let Loaded { sampler, data, obs_norm, goal_norm } = load(spec, cfg, shares.cf_ratio, shares.random_goals)?;
    let settings = Td3Settings { bc_alpha: shares.bc_alpha, ..Default::default() };
    tch::manual_seed(cfg.seed as i64);
    let mut agent = Td3::new(settings.clone(), obs_norm.clone(), goal_norm.clone(), spec.action_dim, cfg.device)?;
    let mut rng = Rng::seed_from_u64(cfg.seed ^ 0x7d3_b0c5);
    let card = CardTemplate {
        card: PolicyCard {
            env: spec.name.clone(),
            env_hash: spec.content_hash(),
            variant: cfg.variant,
            seed: cfg.seed,
            steps: 0,
            batch_size: cfg.batch_size,
            cf_ratio: if cfg.variant != Variant::None { shares.cf_ratio } else { 0.0 },
            her_ratio: cfg.her_ratio,
            cf_goals: cfg.cf_goals,
            random_goals: Some(shares.random_goals),
            random_goals_from: cfg.random_goals_from,
            td3: settings,
            obs_norm,
            goal_norm,
            data,
            real_rows: sampler.real.rows,
            counterfactual_rows: sampler.cf.as_ref().map_or(0, |c| c.rows),
            curve: Vec::new(),
            seconds: 0.0,
            steps_per_second: 0.0,
            weights_sha256: String::new(),
        },
        started,
    };
    // The policy directory is written beside its final place (snapshots as training goes),
    // then moved there whole.
    let staging = Staging::dir(&cfg.out)?;
    let tmp = staging.as_path().to_path_buf();
    let (curve, loop_seconds) = train_loop(spec, cfg, &sampler, &mut agent, &mut rng, &tmp, &card)?;
    let card = card.at(cfg.steps, &curve, loop_seconds);
    write_policy(&tmp, &agent, card.clone())?;
    if let Some(parent) = cfg.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    move_into_place(&tmp, &cfg.out, OutputKind::Policy)?;
    staging.keep();
    let last = curve.last().cloned().unwrap_or(CurvePoint { step: 0, critic_loss: 0.0, actor_loss: 0.0 });
    Ok(TrainPolicySummary {
        out: cfg.out.clone(),
        variant: cfg.variant,
        steps: cfg.steps,
        seconds: card.seconds,
        steps_per_second: card.steps_per_second,
        final_critic_loss: last.critic_loss,
        final_actor_loss: last.actor_loss,
    })
}

/// The batch shares and the BC weight a run trains with: the flags over the task's defaults
/// ([`task_defaults`]).
struct Shares {
    cf_ratio: f64,
    random_goals: f64,
    /// `None`: plain TD3 (`--bc-alpha 0`, or the task's default).
    bc_alpha: Option<f64>,
}

impl Shares {
    /// Resolves the shares and checks them and the loop's flags, with messages naming the flag;
    /// the env spec must define a goal and a reward.
    fn resolve(spec: &EnvSpec, cfg: &TrainPolicyConfig) -> Result<Shares, PolicyError> {
        let (cf_default, bc_default) = task_defaults(spec);
        let cf_ratio = cfg.cf_ratio.unwrap_or(cf_default);
        let bc_alpha = match cfg.bc_alpha {
            Some(0.0) => None,
            Some(a) => Some(a),
            None => bc_default,
        };
        crate::ensure!(
            cfg.steps != 0 && cfg.batch_size != 0 && cfg.log_every != 0,
            PolicyError::Config,
            "--steps, --batch-size and --log-every must be positive"
        );
        crate::ensure!(
            (0.0..=1.0).contains(&cf_ratio) && (0.0..=1.0).contains(&cfg.her_ratio),
            PolicyError::Config,
            "--cf-ratio {cf_ratio} and --her-ratio {} must lie in [0, 1]",
            cfg.her_ratio
        );
        let random_goals = cfg.random_goals;
        crate::ensure!(
            (0.0..=1.0).contains(&random_goals) && cfg.her_ratio + random_goals <= 1.0,
            PolicyError::Config,
            "--random-goals {random_goals} must lie in [0, 1] and leave --her-ratio {} + it at most 1",
            cfg.her_ratio
        );
        crate::ensure!(
            bc_alpha.is_none_or(|a| a.is_finite() && a > 0.0),
            PolicyError::Config,
            "--bc-alpha must be a positive number (0 = plain TD3)"
        );
        crate::ensure!(
            spec.goal.is_some() && spec.reward.is_some(),
            PolicyError::Config,
            "env spec `{}` has no goal or reward: train-policy learns goal-conditioned policies",
            spec.name
        );
        Ok(Shares { cf_ratio, random_goals, bc_alpha })
    }
}

/// The policy card of a run, complete but for what training adds: the steps, the curve and
/// the timings ([`CardTemplate::at`]; the weights' hash comes from [`write_policy`]).
struct CardTemplate {
    card: PolicyCard,
    /// When the run started loading its tables (the card's `seconds` count from here).
    started: std::time::Instant,
}

impl CardTemplate {
    /// The card after `steps` steps with `curve`, the training loop having run `loop_seconds`.
    fn at(&self, steps: usize, curve: &[CurvePoint], loop_seconds: f64) -> PolicyCard {
        PolicyCard {
            steps,
            curve: curve.to_vec(),
            seconds: self.started.elapsed().as_secs_f64(),
            steps_per_second: steps as f64 / loop_seconds.max(1e-9),
            ..self.card.clone()
        }
    }
}

/// The error of a failed filesystem call on `path`.
fn io_err(path: &Path) -> impl Fn(std::io::Error) -> PolicyError + '_ {
    move |e| PolicyError::Io { path: path.to_path_buf(), message: e.to_string() }
}

/// The TD3 loop: per step a batch drawn from `sampler`, one update of `agent`, the losses
/// averaged into the curve every `log_every` steps (and at the last), and every
/// `snapshot_every` steps (before the last) a snapshot policy under `tmp`. Returns the curve
/// and the loop's seconds; a non-finite loss stops the run before anything is written.
fn train_loop(
    spec: &EnvSpec,
    cfg: &TrainPolicyConfig,
    sampler: &Sampler,
    agent: &mut Td3,
    rng: &mut Rng,
    tmp: &Path,
    card: &CardTemplate,
) -> Result<(Vec<CurvePoint>, f64), PolicyError> {
    let bar =
        if cfg.progress { indicatif::ProgressBar::new(cfg.steps as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("train-policy {bar:30} {pos}/{len} steps {per_sec} {msg}")
            .expect("template"),
    );
    let mut curve = Vec::new();
    let (mut critic_sum, mut actor_sum, mut since) = (0.0, 0.0, 0usize);
    let loop_started = std::time::Instant::now();
    for step in 1..=cfg.steps {
        let batch = tensors(spec, &sampler.sample(cfg.batch_size, rng), cfg.device);
        let losses = agent.update(&batch);
        crate::ensure!(
            losses.critic.is_finite() && losses.actor.is_finite(),
            PolicyError::Config,
            "training diverged at step {step} (critic loss {}, actor loss {}); nothing was written. Lower --bc-alpha or the learning rates",
            losses.critic,
            losses.actor
        );
        critic_sum += losses.critic;
        actor_sum += losses.actor;
        since += 1;
        if step % cfg.log_every == 0 || step == cfg.steps {
            let point =
                CurvePoint { step, critic_loss: critic_sum / since as f64, actor_loss: actor_sum / since as f64 };
            bar.set_message(format!("critic {:.4}  actor {:.3}", point.critic_loss, point.actor_loss));
            curve.push(point);
            (critic_sum, actor_sum, since) = (0.0, 0.0, 0);
        }
        if cfg.snapshot_every > 0 && step % cfg.snapshot_every == 0 && step < cfg.steps {
            let dir = tmp.join(snapshot_path(step));
            std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
            write_policy(&dir, agent, card.at(step, &curve, loop_started.elapsed().as_secs_f64()))?;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok((curve, loop_started.elapsed().as_secs_f64()))
}

/// A batch of sampled rows as tensors on `device`, one row per sample.
fn tensors(spec: &EnvSpec, rows: &Rows, device: Device) -> Batch {
    let (od, ad, gd) = (spec.obs_dim as i64, spec.action_dim as i64, spec.goal_dim() as i64);
    let tensor = |v: &[f32], cols: i64| Tensor::from_slice(v).view([-1, cols]).to_device(device);
    Batch {
        obs: tensor(&rows.obs, od),
        goal: tensor(&rows.goal, gd),
        action: tensor(&rows.action, ad),
        next_obs: tensor(&rows.next_obs, od),
        reward: tensor(&rows.reward, 1),
    }
}

/// How long drawing batches takes (`caiac bench policy --dir`).
#[derive(Debug, Clone)]
pub struct SamplingBench {
    /// Reading and checking the tables, building the donor pools.
    pub load_seconds: f64,
    /// Drawing one batch of `cfg.batch_size` (mean over the timed batches).
    pub seconds_per_batch: f64,
}

/// Draws `batches` batches as `run` would for `cfg` (its variant, shares and seed) and times
/// them; trains nothing and writes nothing.
pub fn time_sampling(spec: &EnvSpec, cfg: &TrainPolicyConfig, batches: usize) -> Result<SamplingBench, PolicyError> {
    let (cf_default, _) = task_defaults(spec);
    let started = std::time::Instant::now();
    let loaded = load(spec, cfg, cfg.cf_ratio.unwrap_or(cf_default), cfg.random_goals)?;
    let load_seconds = started.elapsed().as_secs_f64();
    let mut rng = Rng::seed_from_u64(cfg.seed ^ 0x7d3_b0c5);
    let clock = std::time::Instant::now();
    let mut rewards = 0.0;
    for _ in 0..batches.max(1) {
        rewards += loaded.sampler.sample(cfg.batch_size, &mut rng).reward.iter().sum::<f32>();
    }
    std::hint::black_box(rewards);
    Ok(SamplingBench { load_seconds, seconds_per_batch: clock.elapsed().as_secs_f64() / batches.max(1) as f64 })
}

/// Writes the actor's weights and `card` (with the weights' hash) into `dir`.
fn write_policy(dir: &Path, agent: &Td3, mut card: PolicyCard) -> Result<(), PolicyError> {
    let weights = dir.join(WEIGHTS);
    agent.actor.vs.save(&weights)?;
    card.weights_sha256 = crate::data::table::sha256_file(&weights)?;
    let card_path = dir.join(CARD);
    std::fs::write(&card_path, serde_json::to_string_pretty(&card).expect("card serializes") + "\n")
        .map_err(|e| PolicyError::Io { path: card_path.clone(), message: e.to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> EnvSpec {
        EnvSpec::builtin("push2").unwrap()
    }

    /// A one-episode dataset where every row's values encode (row, dim).
    fn real(spec: &EnvSpec, len: usize) -> Real {
        let (od, ad, gd) = (spec.obs_dim, spec.action_dim, spec.goal_dim());
        let obs: Vec<f32> = (0..len * od).map(|i| i as f32).collect();
        let next_obs: Vec<f32> = (0..len * od).map(|i| 1e5 + i as f32).collect();
        let next_ag = next_obs.chunks(od).flat_map(|o| spec.achieved_goal(o)).collect();
        Real {
            obs,
            next_obs,
            action: vec![0.0; len * ad],
            next_ag,
            desired: vec![9.0; len * gd],
            episode_end: vec![len as u32; len],
            episode: vec![0; len],
            t: (0..len as u32).collect(),
            index: EpisodeIndex::from_rows(&vec![0; len], &(0..len as u32).collect::<Vec<_>>(), Path::new("test"))
                .unwrap(),
            rows: len,
        }
    }

    /// A sampler over `real` with every share and flag at the tests' defaults (no
    /// counterfactual source, nothing controlled, counterfactual share 1, HER 0.5, future
    /// goals, no random goals); tests set what they exercise.
    fn test_sampler(s: &EnvSpec, real: Real, variant: Variant) -> Sampler<'_> {
        let flags = real.rows * s.objects().count();
        Sampler {
            spec: s,
            variant,
            real,
            cf: None,
            fresh: None,
            components: None,
            controlled: vec![false; flags],
            controlled_later: vec![false; flags],
            objects: Objects::of(s),
            cf_ratio: 1.0,
            her_ratio: 0.5,
            cf_goals: CfGoals::Future,
            random_goals: 0.0,
            random_goals_from: RandomGoalsFrom::Real,
        }
    }

    #[test]
    fn her_future_stays_inside_the_episode_and_can_be_the_step_itself() {
        let s = spec();
        let mut r = real(&s, 10);
        // Two episodes: rows 0..4 and 4..10.
        r.episode_end = (0..10).map(|i| if i < 4 { 4 } else { 10 }).collect();
        let sampler = Sampler { cf_ratio: 0.0, her_ratio: 1.0, ..test_sampler(&s, r, Variant::None) };
        let mut rng = Rng::seed_from_u64(1);
        let mut seen_self = false;
        for _ in 0..2000 {
            let row = rng.below(10) as usize;
            let f = sampler.future(row, &mut rng);
            let end = if row < 4 { 4 } else { 10 };
            assert!(f >= row && f < end, "row {row} future {f}");
            seen_self |= f == row;
        }
        assert!(seen_self, "offset 0 is possible");
    }

    /// Counterfactual rows whose object slices hold recognisable negative values, one per
    /// listed base row.
    fn counterfactuals(s: &EnvSpec, r: &Real, bases: &[usize]) -> Counterfactuals {
        let od = s.obs_dim;
        let objects = Objects::of(s);
        let (mut obs, mut next_obs) = (vec![], vec![]);
        for &b in bases {
            let mut o = r.obs[b * od..(b + 1) * od].to_vec();
            let mut n = r.next_obs[b * od..(b + 1) * od].to_vec();
            for k in objects.obs.iter().flat_map(|range| range.clone()) {
                o[k] = -1000.0 - k as f32;
                n[k] = -2000.0 - k as f32;
            }
            obs.extend(o);
            next_obs.extend(n);
        }
        let mut cf = Counterfactuals {
            obs,
            next_obs,
            action: vec![0.0; bases.len() * s.action_dim],
            base_row: bases.iter().map(|&b| b as u32).collect(),
            swapped: vec![0b11; bases.len()],
            rows: bases.len(),
            of_base: vec![],
            by_base: vec![],
        };
        cf.index_by_base(r.rows);
        cf
    }

    #[test]
    fn counterfactual_goals_use_donor_parts_only_for_uncontrolled_entities() {
        let s = spec();
        let len = 5;
        let r = real(&s, len);
        // A counterfactual row on every base row, both cubes swapped.
        let cf = counterfactuals(&s, &r, &(0..len).collect::<Vec<_>>());
        let cf_next: Vec<f32> = cf.next_obs[..s.obs_dim].to_vec();
        // cube0 is controlled at every step, cube1 never.
        let controlled: Vec<bool> = (0..len).flat_map(|_| [true, false]).collect();
        let sampler = Sampler {
            cf: Some(cf),
            controlled_later: controlled.clone(),
            controlled,
            ..test_sampler(&s, r, Variant::CaiacShards)
        };
        let mut rng = Rng::seed_from_u64(3);
        for _ in 0..50 {
            let rows = sampler.sample(1, &mut rng);
            let goal = &rows.goal;
            let (c0, c1) = (&sampler.objects.goal[0], &sampler.objects.goal[1]);
            // cube1 (uncontrolled): the donor's next position in the goal and in s'.
            for &(gi, oi) in c1 {
                assert_eq!(goal[gi], cf_next[oi]);
                assert_eq!(rows.next_obs[oi], cf_next[oi]);
            }
            // cube0 (controlled at the future step): base slices back, goal from the base's future.
            for &(gi, oi) in c0 {
                assert!(rows.next_obs[oi] >= 1e5, "base slice in s': {}", rows.next_obs[oi]);
                assert!(goal[gi] >= 1e5, "goal part from the base episode's future: {}", goal[gi]);
            }
            for k in sampler.objects.obs[0].clone() {
                assert!(rows.obs[k] >= 0.0, "base slice in s: {}", rows.obs[k]);
            }
            // The reward is recomputed from the sample's next achieved goal and goal.
            let want = s.reward(&s.achieved_goal(&rows.next_obs), goal).unwrap();
            assert_eq!(rows.reward[0], want);
        }
    }

    #[test]
    fn counterfactual_samples_draw_the_base_row_uniformly_over_the_dataset() {
        let s = spec();
        let len = 5;
        let r = real(&s, len);
        // Only base row 1 has a counterfactual: the other rows serve as themselves (unswapped),
        // so the counterfactual share does not lose the steps the plan could not swap.
        let cf = counterfactuals(&s, &r, &[1]);
        let sampler = Sampler { cf: Some(cf), ..test_sampler(&s, r, Variant::CaiacShards) };
        let mut rng = Rng::seed_from_u64(5);
        let n = 5000;
        let rows = sampler.sample(n, &mut rng);
        let k = sampler.objects.obs[1].start;
        let swapped = rows.obs.chunks(s.obs_dim).filter(|o| o[k] < 0.0).count();
        let share = swapped as f64 / n as f64;
        assert!((share - 0.2).abs() < 0.03, "share of samples on base row 1: {share}");
        for o in rows.obs.chunks(s.obs_dim).filter(|o| o[k] >= 0.0) {
            let row = o[0] as usize / s.obs_dim;
            assert_eq!(o, &sampler.real.obs[row * s.obs_dim..(row + 1) * s.obs_dim], "real row {row} unswapped");
        }
    }

    #[test]
    fn controlled_later_looks_ahead_to_the_episode_end_only() {
        // One object, episodes rows 0..3 and 3..6; controlled at rows 1 and 5.
        let controlled = [false, true, false, false, false, true];
        let ends = [3, 3, 3, 6, 6, 6];
        assert_eq!(controlled_later(&controlled, &ends, 1), vec![true, true, false, true, true, true]);
    }

    #[test]
    fn mixed_cf_goals_use_the_desired_goal_with_the_swapped_parts_where_the_swap_put_them() {
        let s = spec();
        let len = 5;
        let r = real(&s, len);
        let cf = counterfactuals(&s, &r, &(0..len).collect::<Vec<_>>());
        let cf_next: Vec<f32> = cf.next_obs[..s.obs_dim].to_vec();
        // cube0 is controlled from row 3 on (so "later" at every row), cube1 never.
        let controlled: Vec<bool> = (0..len).flat_map(|t| [t >= 3, false]).collect();
        let later = controlled_later(&controlled, &r.episode_end, 2);
        let sampler = Sampler {
            cf: Some(cf),
            controlled,
            controlled_later: later,
            her_ratio: 0.0,
            cf_goals: CfGoals::Mixed,
            ..test_sampler(&s, r, Variant::CaiacShards)
        };
        let mut rng = Rng::seed_from_u64(4);
        for _ in 0..50 {
            let rows = sampler.sample(1, &mut rng);
            let (c0, c1) = (&sampler.objects.goal[0], &sampler.objects.goal[1]);
            for &(gi, oi) in c1 {
                assert_eq!(rows.goal[gi], cf_next[oi], "swapped cube1: its counterfactual position");
            }
            for &(gi, oi) in c0 {
                assert_eq!(rows.goal[gi], 9.0, "cube0, controlled later: the desired goal");
                assert!(rows.next_obs[oi] >= 1e5, "cube0 not swapped: base slice in s'");
            }
        }
    }

    #[test]
    fn random_goals_replace_counterfactual_goals_with_achieved_goals_of_real_rows() {
        let s = spec();
        let len = 5;
        let r = real(&s, len);
        let cf = counterfactuals(&s, &r, &(0..len).collect::<Vec<_>>());
        let gd = s.goal_dim();
        let achieved: Vec<Vec<f32>> = r.next_ag.chunks(gd).map(|g| g.to_vec()).collect();
        let sampler =
            Sampler { cf: Some(cf), her_ratio: 0.0, random_goals: 1.0, ..test_sampler(&s, r, Variant::CaiacShards) };
        let mut rng = Rng::seed_from_u64(6);
        let rows = sampler.sample(200, &mut rng);
        for goal in rows.goal.chunks(gd) {
            // A future goal would carry the donor's (negative) parts; a random one is a real row's.
            assert!(achieved.iter().any(|a| a == goal), "goal {goal:?} is some real row's next achieved goal");
        }
    }

    #[test]
    fn coda_swaps_whole_action_free_components_shared_with_the_future_step_from_one_donor() {
        let s = spec();
        let (len, od) = (10, s.obs_dim);
        let mut r = real(&s, len);
        // The action encodes the base row (a sample keeps its base's action).
        r.action = (0..len).flat_map(|row| vec![row as f32; s.action_dim]).collect();
        // Tokens: agent bit 0, cube0 bit 1, cube1 bit 2, the action bit 3. Rows 0..5: cube0
        // alone, cube1 with the agent and the action; rows 5..10: the agent and the two cubes
        // together, the action alone.
        let masks: Vec<u64> = (0..len)
            .flat_map(|row| if row < 5 { [0b1101, 0b0010, 0b1101] } else { [0b0111, 0b0111, 0b0111] })
            .collect();
        let obs = s.entities.iter().map(|e| e.obs.range()).collect();
        let comps = Components { masks, entities: 3, action: 0b1000, obs, object_of: vec![None, Some(0), Some(1)] };
        assert_eq!(comps.sets(0), vec![0b0010]);
        assert_eq!(comps.sets(7), vec![0b0111]);
        let sampler = Sampler { components: Some(comps), ..test_sampler(&s, r, Variant::Coda) };
        let mut rng = Rng::seed_from_u64(3);
        let rows = sampler.sample(4000, &mut rng);
        let (c0, c1) = (sampler.objects.obs[0].clone(), sampler.objects.obs[1].clone());
        let (mut swapped_alone, mut swapped_together) = (0, 0);
        for (i, o) in rows.obs.chunks(od).enumerate() {
            let base = rows.action[i * s.action_dim] as usize;
            let (src_agent, src0, src1) = (o[0] as usize / od, o[c0.start] as usize / od, o[c1.start] as usize / od);
            let next = &rows.next_obs[i * od..(i + 1) * od];
            assert_eq!(next[c0.start] - 1e5, o[c0.start], "s' of cube0 from the same donor row");
            if base < 5 {
                // The agent and cube1 share the action's component: never swapped; cube0 only
                // from a step where it is a component alone.
                assert_eq!((src_agent, src1), (base, base), "agent and cube1 are in the action's component at {base}");
                if src0 != base {
                    assert!(src0 < 5, "cube0 swapped at {base} from {src0}, where it is not a component alone");
                    swapped_alone += 1;
                }
            } else {
                assert!(
                    src_agent == src0 && src0 == src1,
                    "a component moves whole at {base}: {src_agent} {src0} {src1}"
                );
                if src0 != base {
                    assert!(src0 >= 5, "from a donor where the set is a component: {src0}");
                    swapped_together += 1;
                }
            }
        }
        assert!(swapped_alone > 100 && swapped_together > 100, "{swapped_alone} {swapped_together}");
    }

    #[test]
    fn fresh_counterfactuals_swap_an_entity_only_where_it_is_uncontrolled_at_both_steps() {
        let s = spec();
        let (len, od) = (5, s.obs_dim);
        let r = real(&s, len);
        // cube0 is controlled at row 2 only: swappable (uncontrolled at the step and the next)
        // at rows 0, 3 and 4; cube1 everywhere.
        let controlled: Vec<bool> = (0..len).flat_map(|t| [t == 2, false]).collect();
        let fresh = Fresh::new(&s, &r, &controlled, 2);
        assert_eq!(fresh.pools, vec![vec![0, 3, 4], vec![0, 1, 2, 3, 4]]);
        let sampler = Sampler {
            fresh: Some(fresh),
            controlled_later: controlled_later(&controlled, &[len as u32; 5], 2),
            controlled,
            ..test_sampler(&s, r, Variant::Caiac)
        };
        let mut rng = Rng::seed_from_u64(7);
        let rows = sampler.sample(4000, &mut rng);
        let (c0, c1) = (sampler.objects.obs[0].clone(), sampler.objects.obs[1].clone());
        let mut donors1 = std::collections::BTreeSet::new();
        for (i, o) in rows.obs.chunks(od).enumerate() {
            // Values encode (row, dim): the base row from the agent's slice, each cube's source
            // row from its own.
            let base = o[0] as usize / od;
            let (src0, src1) = (o[c0.start] as usize / od, o[c1.start] as usize / od);
            if src0 != base {
                assert!([0, 3, 4].contains(&base) && [0, 3, 4].contains(&src0), "cube0 swapped at {base} from {src0}");
            }
            donors1.insert(src1);
            // s' carries the same donor as s, and the goal's parts of each cube are its s' parts
            // where it was swapped.
            let next = &rows.next_obs[i * od..(i + 1) * od];
            assert_eq!(next[c1.start] - 1e5, o[c1.start], "s' of cube1 from the same donor row");
            for &(gi, oi) in &sampler.objects.goal[1] {
                if src1 != base {
                    assert_eq!(rows.goal[i * s.goal_dim() + gi], next[oi]);
                }
            }
        }
        assert_eq!(donors1.len(), len, "cube1's donors are drawn over its whole pool: {donors1:?}");
    }

    #[test]
    fn random_goals_from_counterfactuals_are_achieved_goals_of_the_batch_s_samples() {
        let s = spec();
        let len = 5;
        let r = real(&s, len);
        let controlled = vec![false; 2 * len];
        let fresh = Fresh::new(&s, &r, &controlled, 2);
        let sampler = Sampler {
            fresh: Some(fresh),
            controlled_later: controlled.clone(),
            controlled,
            random_goals: 1.0,
            random_goals_from: RandomGoalsFrom::Counterfactuals,
            ..test_sampler(&s, r, Variant::Caiac)
        };
        let mut rng = Rng::seed_from_u64(8);
        let rows = sampler.sample(300, &mut rng);
        let gd = s.goal_dim();
        let achieved: Vec<Vec<f32>> = rows.next_obs.chunks(s.obs_dim).map(|n| s.achieved_goal(n)).collect();
        for goal in rows.goal.chunks(gd) {
            assert!(achieved.iter().any(|a| a == goal), "goal {goal:?} is a sample's next achieved goal");
        }
    }
}
