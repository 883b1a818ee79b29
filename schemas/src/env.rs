//! Environment specs: the factored state layout of an environment (docs/METHOD.md section 1).
//!
//! A spec is a TOML file under `schemas/envs/`. It names the observation and action
//! dimensions, the action box, the entities (exactly one agent) with their observation slices,
//! which of each entity's dims the world model predicts, their slices of the simulator state
//! (`qpos`/`qvel`) when a simulator model exists, the goal layout and the reward. Loading a
//! spec validates it; every error names the file and the offending key.
//!
//! Slices are half-open `[start, end]` index pairs. Entity `obs`, `qpos` and `qvel` slices
//! are absolute indices into the observation / simulator state; `predicted` is relative to the
//! entity's own observation slice (`[0, 3]` = the entity's first three dims).

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// The specs shipped in `schemas/envs/`, embedded so the program knows them by name.
const BUILTIN: &[(&str, &str)] = &[
    ("push2", include_str!("../envs/push2.toml")),
    ("picklift4", include_str!("../envs/picklift4.toml")),
    ("kitchen", include_str!("../envs/kitchen.toml")),
    ("kitchen-minari", include_str!("../envs/kitchen-minari.toml")),
    ("fetch-push", include_str!("../envs/fetch-push.toml")),
    ("fetch-pick-and-place", include_str!("../envs/fetch-pick-and-place.toml")),
    ("pusht-keypoints", include_str!("../envs/pusht-keypoints.toml")),
];

/// A half-open index range `[start, end)`, written `[start, end]` in TOML.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(from = "[usize; 2]", into = "[usize; 2]")]
pub struct Slice {
    pub start: usize,
    pub end: usize,
}

impl From<[usize; 2]> for Slice {
    fn from([start, end]: [usize; 2]) -> Self {
        Slice { start, end }
    }
}
impl From<Slice> for [usize; 2] {
    fn from(s: Slice) -> Self {
        [s.start, s.end]
    }
}

impl Slice {
    pub fn len(&self) -> usize {
        self.end.saturating_sub(self.start)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn range(&self) -> std::ops::Range<usize> {
        self.start..self.end
    }
    fn overlaps(&self, other: &Slice) -> bool {
        self.start < other.end && other.start < self.end
    }
}

impl std::fmt::Display for Slice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "[{}, {}]", self.start, self.end)
    }
}

/// One factor of the state: the agent (robot) or an object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Entity {
    /// Unique name, used as the `entity` value in the influence and swap-plan tables.
    pub name: String,
    /// True for the one entity the actions drive directly; it is never swapped.
    #[serde(default)]
    pub agent: bool,
    /// Absolute slice of the observation vector.
    pub obs: Slice,
    /// Slices of the entity's own observation dims that the world model predicts (relative to
    /// `obs.start`).
    pub predicted: Vec<Slice>,
    /// Absolute slice of the simulator's `qpos`, when the env has a simulator model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qpos: Option<Slice>,
    /// Absolute slice of the simulator's `qvel`, when the env has a simulator model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qvel: Option<Slice>,
}

impl Entity {
    /// Absolute observation indices of the predicted dims, in order.
    pub fn predicted_indices(&self) -> Vec<usize> {
        self.predicted.iter().flat_map(|s| s.range().map(|i| self.obs.start + i)).collect()
    }
}

/// Simulator state dimensions (MuJoCo `nq`, `nv`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Simulator {
    /// Name of the scene the collector builds (see the collection stage).
    pub scene: String,
    /// Task the collector runs in that scene (`push`, `picklift`).
    pub task: String,
    pub nq: usize,
    pub nv: usize,
    /// Number of mocap bodies; their positions are part of the restorable state.
    #[serde(default)]
    pub nmocap: usize,
    /// Revision of the scene's physics the spec was written for (absent: the first). Part of
    /// the spec's hash, so tables collected under other physics are refused; the simulator
    /// refuses a revision it does not build.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene_version: Option<u32>,
}

/// How the report's support measure bins object states (docs/METHOD.md section 6), when an
/// object's first observation dim is not the right one: for each object of the spec, in
/// order, the canonical observation index binned, split at the midpoint of its range in the
/// real data. Without it every object's first dim is binned at one pooled boundary (the cube
/// scenes' x positions).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Support {
    pub dims: Vec<usize>,
}

/// Goal layout: the achieved goal is the concatenation of these observation slices; the
/// desired goal has the same layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Goal {
    pub achieved: Vec<Slice>,
}

/// The sparse goal reward of docs/METHOD.md section 1: `0` when every goal part (3 dims each) of the
/// achieved goal is within `threshold` (Euclidean) of the desired goal, else `-1`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reward {
    pub threshold: f64,
    /// Dimensions of one goal part (3 for a cube position).
    #[serde(default = "default_part_dim")]
    pub part_dim: usize,
}

fn default_part_dim() -> usize {
    3
}

/// Per-env CAI settings (docs/METHOD.md section 3, step 7-8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Influence {
    /// Threshold theta on the smoothed CAI.
    pub threshold: f64,
    /// Moving-average width w.
    pub smoothing_width: usize,
}

/// Reference world-model settings (docs/METHOD.md section 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelDefaults {
    pub hidden: Vec<usize>,
    pub lr: f64,
    pub batch_size: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_clip: Option<f64>,
}

/// One canonical observation part, read from the source observation: a copy of a source range,
/// or the element-wise sum of two equally long source ranges (`{ from = [14, 17], plus = [20, 23] }`:
/// Fetch stores the object's velocity relative to the gripper's, the canonical object entity
/// holds its own velocity, so a swapped object does not carry the donor gripper's motion).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum SourcePart {
    Copy(Slice),
    Sum { from: Slice, plus: Slice },
}

impl SourcePart {
    /// The source range this part's values come from (the first term of a sum).
    pub fn from(&self) -> Slice {
        match self {
            SourcePart::Copy(s) | SourcePart::Sum { from: s, .. } => *s,
        }
    }
}

/// Source dims that are a function of other source dims and are therefore not kept: at ingest
/// they are checked against `equals - minus` and dropped; wherever a source-layout observation
/// is written (the Minari export) they are recomputed from the canonical values. Fetch's
/// `object_rel_pos = object_pos - grip_pos` depends on two entities, so a swap would leave a
/// stored copy stale.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DerivedDims {
    /// What the dims are called in the source (error messages, docs).
    pub name: String,
    /// The derived dims, a source range.
    pub dims: Slice,
    /// Source range of the minuend; not derived, not dropped.
    pub equals: Slice,
    /// Source range of the subtrahend; not derived, not dropped.
    pub minus: Slice,
    /// Largest accepted |stored - recomputed| at ingest, scaled by max(1, |value|).
    #[serde(default = "default_derived_tolerance")]
    pub tolerance: f64,
}

fn default_derived_tolerance() -> f64 {
    1e-4
}

/// The per-task goal datasets of a dict goal (Franka-Kitchen's `achieved_goal/microwave`, ...):
/// their names in the goal vector's order, each as wide as its goal slice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalGroup {
    pub name: String,
    pub dim: usize,
}

/// A raw dataset's observation layout and its mapping onto the canonical one (the spec's
/// `[source]` table). Every source dim is exactly one of: read by an `obs` part, `derived`, or
/// `dropped`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceLayout {
    /// Width of the raw observation vector.
    pub obs_dim: usize,
    /// The canonical observation, part after part.
    pub obs: Vec<SourcePart>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub derived: Vec<DerivedDims>,
    /// Source dims the canonical layout does not keep and cannot restore (D4RL kitchen's 30
    /// goal dims); a source-layout export of such a spec is refused.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub dropped: Vec<Slice>,
    /// Key of the observation vector inside a dict observation.
    #[serde(default = "default_observation_key")]
    pub observation_key: String,
    /// When the dict goals are groups of per-task datasets: the tasks, in goal order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub goal_groups: Vec<GoalGroup>,
    /// Every task a dataset of this layout may carry, with the canonical dims its goal is
    /// (FrankaKitchen-v1 fixes them per task). When given, a dataset whose tasks differ from
    /// `goal_groups` is read with the spec [`EnvSpec::with_tasks`] derives for its tasks.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tasks: Vec<TaskGoal>,
    /// When the raw observation holds the whole simulator state (FrankaKitchen-v1's does): the
    /// source ranges whose concatenation is `qpos`, and those that make `qvel`. Ingest then
    /// writes the simulator-state columns, so the stages that restore states run on the data.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub qpos: Vec<Slice>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub qvel: Vec<Slice>,
}

fn default_observation_key() -> String {
    "observation".into()
}

/// One task of a source layout's catalogue (`[[source.tasks]]`): its name, as the dataset's
/// goal groups name it, and the canonical observation dims its goal is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskGoal {
    pub name: String,
    pub achieved: Slice,
}

/// A source-layout observation whose derived dims disagree with their recomputation.
#[derive(Debug, Clone, PartialEq)]
pub struct DerivedMismatch {
    pub name: String,
    /// Source dim index.
    pub dim: usize,
    pub stored: f32,
    pub recomputed: f32,
}

impl SourceLayout {
    /// Canonical observation of one source row (`src.len() == self.obs_dim`).
    pub fn to_canonical(&self, src: &[f32], out: &mut Vec<f32>) {
        for part in &self.obs {
            match part {
                SourcePart::Copy(s) => out.extend_from_slice(&src[s.range()]),
                SourcePart::Sum { from, plus } => {
                    out.extend(src[from.range()].iter().zip(&src[plus.range()]).map(|(a, b)| a + b))
                }
            }
        }
    }

    /// True when the layout names the simulator state inside the raw observation.
    pub fn carries_state(&self) -> bool {
        !self.qpos.is_empty()
    }

    /// `qpos` and `qvel` of one source row (see [`SourceLayout::qpos`]), appended to `qpos` and `qvel`.
    pub fn state_of(&self, src: &[f32], qpos: &mut Vec<f64>, qvel: &mut Vec<f64>) {
        for s in &self.qpos {
            qpos.extend(src[s.range()].iter().map(|&v| f64::from(v)));
        }
        for s in &self.qvel {
            qvel.extend(src[s.range()].iter().map(|&v| f64::from(v)));
        }
    }

    /// The first derived dim of a source row that disagrees with `equals - minus`.
    pub fn check_derived(&self, src: &[f32]) -> Option<DerivedMismatch> {
        for d in &self.derived {
            for k in 0..d.dims.len() {
                let stored = src[d.dims.start + k];
                let recomputed = src[d.equals.start + k] - src[d.minus.start + k];
                let scale = 1f64.max(recomputed.abs() as f64);
                if ((stored - recomputed).abs() as f64) > d.tolerance * scale || !stored.is_finite() {
                    return Some(DerivedMismatch { name: d.name.clone(), dim: d.dims.start + k, stored, recomputed });
                }
            }
        }
        None
    }

    /// The source row of one canonical observation: parts written back (a sum part as
    /// `canonical - plus`, after the copies), derived dims recomputed. Fails when the layout
    /// drops dims, which no write-back can restore.
    pub fn to_source(&self, canonical: &[f32]) -> Result<Vec<f32>, String> {
        if let Some(d) = self.dropped.first() {
            return Err(format!(
                "the source layout drops dims {d} at ingest, so a source-layout observation cannot be rebuilt"
            ));
        }
        let mut src = vec![0f32; self.obs_dim];
        let mut at = 0;
        let mut sums = Vec::new();
        for part in &self.obs {
            let n = part.from().len();
            match part {
                SourcePart::Copy(s) => src[s.range()].copy_from_slice(&canonical[at..at + n]),
                SourcePart::Sum { from, plus } => sums.push((*from, *plus, at)),
            }
            at += n;
        }
        for (from, plus, at) in sums {
            for k in 0..from.len() {
                src[from.start + k] = canonical[at + k] - src[plus.start + k];
            }
        }
        for d in &self.derived {
            for k in 0..d.dims.len() {
                src[d.dims.start + k] = src[d.equals.start + k] - src[d.minus.start + k];
            }
        }
        Ok(src)
    }

    fn validate(
        &self,
        canonical_dim: usize,
        goal_dim: Option<usize>,
        sim: Option<&Simulator>,
        origin: &str,
    ) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        self.validate_roles(origin)?;
        let kept: usize = self.obs.iter().map(|p| p.from().len()).sum();
        if kept != canonical_dim {
            return Err(bad(
                "source.obs".into(),
                format!("parts read {kept} dims, expected obs_dim = {canonical_dim}"),
            ));
        }
        self.validate_write_back(origin)?;
        if self.observation_key.is_empty() {
            return Err(bad("source.observation_key".into(), "must not be empty".into()));
        }
        self.validate_state(sim, origin)?;
        self.validate_goal_groups(goal_dim, origin)
    }

    /// Every source dim has exactly one role: read by an obs part, derived or dropped.
    fn validate_roles(&self, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        let n = self.obs_dim;
        if self.obs.is_empty() {
            return Err(bad("source.obs".into(), "must list at least one part".into()));
        }
        // Which role each source dim has (the key that claims it); every dim exactly one.
        let mut role: Vec<Option<String>> = vec![None; n];
        let mut claim = |s: &Slice, key: String| -> Result<(), SpecError> {
            check_slice(s, n, "source.obs_dim").map_err(|m| bad(key.clone(), m))?;
            for i in s.range() {
                if let Some(other) = &role[i] {
                    return Err(bad(key.clone(), format!("{s} claims source dim {i}, already claimed by {other}")));
                }
                role[i] = Some(key.clone());
            }
            Ok(())
        };
        for (k, part) in self.obs.iter().enumerate() {
            claim(&part.from(), format!("source.obs[{k}]"))?;
        }
        for (k, d) in self.derived.iter().enumerate() {
            claim(&d.dims, format!("source.derived[{k}] ({}).dims", d.name))?;
        }
        for (k, s) in self.dropped.iter().enumerate() {
            claim(s, format!("source.dropped[{k}]"))?;
        }
        if let Some(i) = role.iter().position(Option::is_none) {
            return Err(bad(
                "source".into(),
                format!(
                    "source dim {i} is neither read by an obs part, derived nor dropped; each of the {n} source dims must be exactly one"
                ),
            ));
        }
        Ok(())
    }

    /// Write-back reads `plus`, `equals` and `minus` from dims that a plain copy part restores:
    /// each of those slices lies in copied dims and is as wide as the dims it rebuilds.
    fn validate_write_back(&self, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        let n = self.obs_dim;
        let mut copied = vec![false; n];
        for part in &self.obs {
            if let SourcePart::Copy(s) = part {
                copied[s.range()].iter_mut().for_each(|c| *c = true);
            }
        }
        let is_copied = |s: &Slice| s.end <= n && copied[s.range()].iter().all(|c| *c);
        for (k, part) in self.obs.iter().enumerate() {
            if let SourcePart::Sum { from, plus } = part {
                let key = format!("source.obs[{k}].plus");
                check_slice(plus, n, "source.obs_dim").map_err(|m| bad(key.clone(), m))?;
                if plus.len() != from.len() {
                    return Err(bad(
                        key,
                        format!("{plus} has {} dims, expected {} like `from` {from}", plus.len(), from.len()),
                    ));
                }
                if !is_copied(plus) {
                    return Err(bad(key, format!("{plus} must lie in source dims that a plain copy part reads")));
                }
            }
        }
        for (k, d) in self.derived.iter().enumerate() {
            for (field, s) in [("equals", &d.equals), ("minus", &d.minus)] {
                let key = format!("source.derived[{k}] ({}).{field}", d.name);
                check_slice(s, n, "source.obs_dim").map_err(|m| bad(key.clone(), m))?;
                if s.len() != d.dims.len() {
                    return Err(bad(
                        key,
                        format!("{s} has {} dims, expected {} like `dims` {}", s.len(), d.dims.len(), d.dims),
                    ));
                }
                if !is_copied(s) {
                    return Err(bad(key, format!("{s} must lie in source dims that a plain copy part reads")));
                }
            }
            if !(d.tolerance.is_finite() && d.tolerance >= 0.0) {
                return Err(bad(
                    format!("source.derived[{k}] ({}).tolerance", d.name),
                    "must be a non-negative number".into(),
                ));
            }
        }
        Ok(())
    }

    /// `qpos` and `qvel` come together, lie in the source dims and hold the simulator's
    /// `nq` and `nv` dims.
    fn validate_state(&self, sim: Option<&Simulator>, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        if self.qpos.is_empty() != self.qvel.is_empty() {
            return Err(bad(
                "source.qpos".into(),
                "source.qpos and source.qvel go together: give both or neither".into(),
            ));
        }
        if self.qpos.is_empty() {
            return Ok(());
        }
        let Some(sim) = sim else {
            return Err(bad("source.qpos".into(), "needs a [simulator] table whose state it describes".into()));
        };
        for (field, slices, want, dim) in [("qpos", &self.qpos, sim.nq, "nq"), ("qvel", &self.qvel, sim.nv, "nv")] {
            for (k, s) in slices.iter().enumerate() {
                check_slice(s, self.obs_dim, "source.obs_dim").map_err(|m| bad(format!("source.{field}[{k}]"), m))?;
            }
            let total: usize = slices.iter().map(Slice::len).sum();
            if total != want {
                return Err(bad(
                    format!("source.{field}"),
                    format!("ranges hold {total} dims, expected simulator.{dim} = {want}"),
                ));
            }
        }
        Ok(())
    }

    /// Goal groups, where listed, are named and make up the spec's goal dims.
    fn validate_goal_groups(&self, goal_dim: Option<usize>, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        if self.goal_groups.is_empty() {
            return Ok(());
        }
        let Some(g) = goal_dim else {
            return Err(bad("source.goal_groups".into(), "needs a [goal] table".into()));
        };
        let total: usize = self.goal_groups.iter().map(|t| t.dim).sum();
        if total != g || self.goal_groups.iter().any(|t| t.dim == 0 || t.name.is_empty()) {
            return Err(bad(
                "source.goal_groups".into(),
                format!("named groups with dims summing to {total}, expected the goal dim {g} (each dim at least 1)"),
            ));
        }
        Ok(())
    }
}

/// A validated environment spec. Construct with [`EnvSpec::load`], [`EnvSpec::builtin`] or
/// [`EnvSpec::from_toml`]; all of them validate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub obs_dim: usize,
    /// How a raw dataset's observation maps onto this canonical layout, when it differs
    /// (docs/METHOD.md section 1, "Source layouts"). Without it raw observations are canonical.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<SourceLayout>,
    pub action_dim: usize,
    pub action_low: Vec<f64>,
    pub action_high: Vec<f64>,
    /// Steps per episode of the env's own tasks (collection); datasets may differ.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_length: Option<usize>,
    pub entities: Vec<Entity>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simulator: Option<Simulator>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal: Option<Goal>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward: Option<Reward>,
    pub influence: Influence,
    pub model: ModelDefaults,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub support: Option<Support>,
    /// How a LeRobot dataset's frame columns hold this spec's raw observation, action and
    /// goals; without it [`EnvSpec::lerobot_layout`] gives the default layout.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lerobot: Option<LerobotLayout>,
}

/// A LeRobot dataset's frame columns as this spec reads them (the spec's `[lerobot]` table,
/// docs/METHOD.md section 1, "LeRobot layouts"): the features whose values, concatenated in
/// order, are the raw observation vector (the spec's source layout, or its canonical one when
/// it has none), the action feature and, for goal specs, the goal features.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LerobotLayout {
    pub observation: Vec<LerobotFeature>,
    #[serde(default = "default_action_feature")]
    pub action: String,
    /// Goal specs: the feature holding the desired goal (goal dims wide).
    #[serde(default = "default_desired_goal_feature")]
    pub desired_goal: String,
    /// Goal specs: the feature holding the achieved goal, when the dataset stores it (else it
    /// is computed from the observation with the goal layout).
    #[serde(default = "default_achieved_goal_feature")]
    pub achieved_goal: String,
    /// Frames per second, as `meta/info.json` records it (used by the export; a dataset
    /// records its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fps: Option<u32>,
}

/// One feature of a LeRobot observation: its column, its width (`shape = [dim]` in
/// `meta/info.json`; a scalar feature has `dim = 1`) and, when only part of it is read, the
/// dims taken (`take = [start, end]`, half-open, within the feature).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LerobotFeature {
    pub feature: String,
    pub dim: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub take: Option<Slice>,
}

impl LerobotFeature {
    /// The feature's dims that are read.
    pub fn taken(&self) -> Slice {
        self.take.unwrap_or(Slice { start: 0, end: self.dim })
    }
}

fn default_action_feature() -> String {
    "action".into()
}
fn default_desired_goal_feature() -> String {
    "observation.desired_goal".into()
}
fn default_achieved_goal_feature() -> String {
    "observation.achieved_goal".into()
}

impl LerobotLayout {
    /// The layout of a spec without a `[lerobot]` table: the whole raw observation in
    /// `observation.state`, the action in `action`, goals in `observation.desired_goal` and
    /// `observation.achieved_goal`.
    pub fn default_for(raw_obs_dim: usize) -> LerobotLayout {
        LerobotLayout {
            observation: vec![LerobotFeature { feature: "observation.state".into(), dim: raw_obs_dim, take: None }],
            action: default_action_feature(),
            desired_goal: default_desired_goal_feature(),
            achieved_goal: default_achieved_goal_feature(),
            fps: None,
        }
    }

    /// The taken dims add up to the raw observation's width, each `take` lies within its
    /// feature, and no feature name is empty.
    fn validate(&self, raw_obs_dim: usize, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        if self.observation.is_empty() {
            return Err(bad("lerobot.observation".into(), "must name at least one feature".into()));
        }
        for (i, f) in self.observation.iter().enumerate() {
            let key = format!("lerobot.observation[{i}]");
            if f.feature.is_empty() || f.dim == 0 {
                return Err(bad(key, "needs a feature name and a dim of at least 1".into()));
            }
            if let Some(t) = &f.take {
                check_slice(t, f.dim, "its dim").map_err(|m| bad(format!("{key}.take"), m))?;
            }
        }
        let width: usize = self.observation.iter().map(|f| f.taken().len()).sum();
        if width != raw_obs_dim {
            return Err(bad(
                "lerobot.observation".into(),
                format!(
                    "takes {width} dims in all, but the raw observation has {raw_obs_dim} (source.obs_dim, or obs_dim without [source])"
                ),
            ));
        }
        if self.action.is_empty() {
            return Err(bad("lerobot.action".into(), "must not be empty".into()));
        }
        if self.fps == Some(0) {
            return Err(bad("lerobot.fps".into(), "must be at least 1".into()));
        }
        Ok(())
    }
}

/// A spec that failed to load: which file, which key, what was expected.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("cannot read env spec {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("env spec {origin} is not valid TOML for a spec: {message}")]
    Parse { origin: String, message: String },
    #[error("env spec {origin}: key `{key}`: {message}")]
    Invalid { origin: String, key: String, message: String },
    #[error(
        "unknown env spec `{0}`: pass a path to a spec TOML file or one of the built-in names: {names}",
        names = builtin_names().join(", ")
    )]
    Unknown(String),
}

/// Names of the specs embedded in the program.
pub fn builtin_names() -> Vec<&'static str> {
    BUILTIN.iter().map(|(n, _)| *n).collect()
}

impl EnvSpec {
    /// A spec shipped in `schemas/envs/`, by name (`push2`, `picklift4`, `kitchen`).
    /// `NAME[task,...]` is the built-in spec read for a dataset of those tasks
    /// ([`EnvSpec::with_tasks`]).
    pub fn builtin(name: &str) -> Result<EnvSpec, SpecError> {
        if let Some(spec) = EnvSpec::builtin_with_tasks(name) {
            return spec;
        }
        let (_, text) = BUILTIN.iter().find(|(n, _)| *n == name).ok_or_else(|| SpecError::Unknown(name.to_string()))?;
        EnvSpec::from_toml(text, &format!("schemas/envs/{name}.toml (built in)"))
    }

    /// The built-in spec `base` read for a dataset of other tasks: `base[task,task,...]` (see
    /// [`EnvSpec::with_tasks`]); `None` when `name` has no such form.
    fn builtin_with_tasks(name: &str) -> Option<Result<EnvSpec, SpecError>> {
        let (base, _) = name.split_once('[')?;
        name.ends_with(']').then(|| {
            EnvSpec::builtin(base)?.for_recorded_name(name).unwrap_or_else(|| Err(SpecError::Unknown(name.into())))
        })
    }

    /// This spec for the tasks a recorded spec name `NAME[task,...]` lists (a table's
    /// `caiac.env.name` after ingest chose the tasks, see [`EnvSpec::with_tasks`]); `None` when
    /// `recorded` is not this spec's name with tasks.
    pub fn for_recorded_name(&self, recorded: &str) -> Option<Result<EnvSpec, SpecError>> {
        let list = recorded.strip_prefix(self.name.as_str())?.strip_prefix('[')?.strip_suffix(']')?;
        let tasks: Vec<&str> = list.split(',').map(str::trim).collect();
        Some(self.with_tasks(&tasks).map_err(|message| SpecError::Invalid {
            origin: format!("`{}` for the tasks [{}]", self.name, tasks.join(", ")),
            key: "source.tasks".into(),
            message,
        }))
    }

    /// This spec for a dataset carrying `tasks` (any order, names from `source.tasks`): the goal
    /// is the tasks' dims in the catalogue's order, and the name `NAME[task,...]` says which, so
    /// [`EnvSpec::builtin`] rebuilds it from the name a table records. The spec itself when the
    /// tasks are its own goal groups.
    pub fn with_tasks(&self, tasks: &[&str]) -> Result<EnvSpec, String> {
        let Some(source) = self.source.as_ref().filter(|s| !s.tasks.is_empty()) else {
            return Err(format!("env spec `{}` lists no source.tasks to choose goals from", self.name));
        };
        if let Some(unknown) = tasks.iter().find(|t| !source.tasks.iter().any(|c| c.name == **t)) {
            let known: Vec<&str> = source.tasks.iter().map(|c| c.name.as_str()).collect();
            return Err(format!("unknown task `{unknown}`; env spec `{}` knows [{}]", self.name, known.join(", ")));
        }
        let wanted: std::collections::BTreeSet<&str> = tasks.iter().copied().collect();
        if wanted == source.goal_groups.iter().map(|g| g.name.as_str()).collect() {
            return Ok(self.clone());
        }
        let chosen: Vec<&TaskGoal> = source.tasks.iter().filter(|c| wanted.contains(c.name.as_str())).collect();
        let names: Vec<&str> = chosen.iter().map(|c| c.name.as_str()).collect();
        let mut spec = self.clone();
        spec.name = format!("{}[{}]", self.name, names.join(","));
        spec.goal = Some(Goal { achieved: chosen.iter().map(|c| c.achieved).collect() });
        let groups = chosen.iter().map(|c| GoalGroup { name: c.name.clone(), dim: c.achieved.len() }).collect();
        spec.source.as_mut().expect("cloned from a spec with a source layout").goal_groups = groups;
        spec.validate(&spec.name.clone()).map_err(|e| e.to_string())?;
        Ok(spec)
    }

    /// A task catalogue names each task once, within the observation, and the spec's own goal
    /// groups are catalogue tasks whose dims make its goal, in order.
    fn validate_tasks(&self, source: &SourceLayout) -> Result<(), (String, String)> {
        if source.tasks.is_empty() {
            return Ok(());
        }
        for (k, t) in source.tasks.iter().enumerate() {
            let key = format!("source.tasks[{k}] ({})", t.name);
            check_slice(&t.achieved, self.obs_dim, "obs_dim").map_err(|m| (key.clone(), m))?;
            if t.name.is_empty() || t.name.contains([',', '[', ']']) {
                return Err((key, "needs a name without `,`, `[` or `]`".into()));
            }
            if source.tasks[..k].iter().any(|o| o.name == t.name) {
                return Err((key, "is listed twice".into()));
            }
        }
        let achieved = self.goal.as_ref().map(|g| g.achieved.as_slice()).unwrap_or_default();
        let from_tasks: Option<Vec<Slice>> = source
            .goal_groups
            .iter()
            .map(|g| source.tasks.iter().find(|t| t.name == g.name).map(|t| t.achieved))
            .collect();
        if from_tasks.as_deref() != Some(achieved) {
            return Err((
                "source.tasks".into(),
                "must hold every source.goal_groups task, with goal.achieved their dims in the groups' order".into(),
            ));
        }
        Ok(())
    }

    /// Loads a spec from a path to a TOML file, or by built-in name when no such file exists
    /// and the argument has no path separator or extension.
    pub fn load(path_or_name: &str) -> Result<EnvSpec, SpecError> {
        let path = Path::new(path_or_name);
        if path.exists() {
            let text =
                std::fs::read_to_string(path).map_err(|source| SpecError::Io { path: path.to_path_buf(), source })?;
            return EnvSpec::from_toml(&text, &path.display().to_string());
        }
        if !path_or_name.contains('/') && !path_or_name.ends_with(".toml") {
            return EnvSpec::builtin(path_or_name);
        }
        Err(SpecError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        })
    }

    /// Parses and validates a spec; `origin` names it in errors (usually the file path).
    pub fn from_toml(text: &str, origin: &str) -> Result<EnvSpec, SpecError> {
        let spec: EnvSpec = toml::from_str(text)
            .map_err(|e| SpecError::Parse { origin: origin.to_string(), message: e.to_string() })?;
        spec.validate(origin)?;
        Ok(spec)
    }

    /// Checks every invariant the pipeline relies on. Called by all constructors.
    pub fn validate(&self, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        self.validate_dims(origin)?;
        self.validate_entities(origin)?;
        self.validate_goal(origin)?;
        if let Some(source) = &self.source {
            source.validate(
                self.obs_dim,
                self.goal.as_ref().map(|_| self.goal_dim()),
                self.simulator.as_ref(),
                origin,
            )?;
            self.validate_tasks(source).map_err(|(key, message)| bad(key, message))?;
        }
        if let Some(layout) = &self.lerobot {
            layout.validate(self.source_obs_dim(), origin)?;
        }
        self.validate_defaults(origin)
    }

    /// The name is set, the dims are at least 1 and the action bounds are finite, one pair per
    /// action dim, low below high.
    fn validate_dims(&self, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        if self.name.is_empty() {
            return Err(bad("name".into(), "must not be empty".into()));
        }
        if self.obs_dim == 0 {
            return Err(bad("obs_dim".into(), "must be at least 1".into()));
        }
        if self.episode_length == Some(0) {
            return Err(bad("episode_length".into(), "must be at least 1".into()));
        }
        if self.action_dim == 0 {
            return Err(bad("action_dim".into(), "must be at least 1".into()));
        }
        for (key, bounds) in [("action_low", &self.action_low), ("action_high", &self.action_high)] {
            if bounds.len() != self.action_dim {
                return Err(bad(
                    key.into(),
                    format!("has {} values, expected action_dim = {}", bounds.len(), self.action_dim),
                ));
            }
            if let Some(i) = bounds.iter().position(|v| !v.is_finite()) {
                return Err(bad(format!("{key}[{i}]"), "must be a finite number".into()));
            }
        }
        for i in 0..self.action_dim {
            if self.action_low[i] >= self.action_high[i] {
                return Err(bad(
                    format!("action_low[{i}]"),
                    format!("is {}, expected less than action_high[{i}] = {}", self.action_low[i], self.action_high[i]),
                ));
            }
        }
        Ok(())
    }

    /// At least one entity, exactly one of them the agent, each valid on its own
    /// ([`EnvSpec::validate_entity`]), no two sharing dims, and support dims, where given, one
    /// per object within its observation slice.
    fn validate_entities(&self, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        if self.entities.is_empty() {
            return Err(bad("entities".into(), "must list at least one entity".into()));
        }
        if let Some(support) = &self.support {
            let objects: Vec<&Entity> = self.entities.iter().filter(|e| !e.agent).collect();
            if support.dims.len() != objects.len() {
                return Err(bad(
                    "support.dims".into(),
                    format!("has {} values, expected one per object ({})", support.dims.len(), objects.len()),
                ));
            }
            for (i, (&d, e)) in support.dims.iter().zip(&objects).enumerate() {
                if !e.obs.range().contains(&d) {
                    return Err(bad(
                        format!("support.dims[{i}]"),
                        format!("is {d}, outside object `{}`'s observation slice {}", e.name, e.obs),
                    ));
                }
            }
        }
        let agents: Vec<&str> = self.entities.iter().filter(|e| e.agent).map(|e| e.name.as_str()).collect();
        if agents.len() != 1 {
            return Err(bad(
                "entities".into(),
                format!("exactly one entity must have agent = true, found {} ({})", agents.len(), agents.join(", ")),
            ));
        }
        for i in 0..self.entities.len() {
            self.validate_entity(i, origin)?;
        }
        self.validate_disjoint_entities(origin)
    }

    /// Entity `i` has a name no earlier entity has, its slices lie within the observation (and
    /// within the simulator state, which every entity has slices of exactly when the spec has
    /// a `[simulator]` table), and it predicts at least one slice.
    fn validate_entity(&self, i: usize, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        let e = &self.entities[i];
        let key = |field: &str| format!("entities[{i}] ({}).{field}", e.name);
        if e.name.is_empty() {
            return Err(bad(format!("entities[{i}].name"), "must not be empty".into()));
        }
        if let Some(j) = self.entities[..i].iter().position(|o| o.name == e.name) {
            return Err(bad(key("name"), format!("duplicates entities[{j}].name")));
        }
        check_slice(&e.obs, self.obs_dim, "obs_dim").map_err(|m| bad(key("obs"), m))?;
        if e.predicted.is_empty() {
            return Err(bad(key("predicted"), "must list at least one slice".into()));
        }
        for (k, p) in e.predicted.iter().enumerate() {
            check_slice(p, e.obs.len(), "the entity's obs length")
                .map_err(|m| bad(format!("{}[{k}]", key("predicted")), m))?;
        }
        for (field, slice, dim, dim_name) in [
            ("qpos", &e.qpos, self.simulator.as_ref().map(|s| s.nq), "simulator.nq"),
            ("qvel", &e.qvel, self.simulator.as_ref().map(|s| s.nv), "simulator.nv"),
        ] {
            match (slice, dim) {
                (Some(s), Some(n)) => check_slice(s, n, dim_name).map_err(|m| bad(key(field), m))?,
                (Some(_), None) => {
                    return Err(bad(key(field), "is set but the spec has no [simulator] table".into()));
                }
                (None, Some(_)) => {
                    return Err(bad(
                        key(field),
                        "is missing: with a [simulator] table every entity needs qpos and qvel slices".into(),
                    ));
                }
                (None, None) => {}
            }
        }
        Ok(())
    }

    /// No two entities may share observation or simulator-state dims.
    fn validate_disjoint_entities(&self, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        for i in 0..self.entities.len() {
            for j in 0..i {
                let (a, b) = (&self.entities[i], &self.entities[j]);
                let pairs = [("obs", Some(a.obs), Some(b.obs)), ("qpos", a.qpos, b.qpos), ("qvel", a.qvel, b.qvel)];
                for (field, sa, sb) in pairs {
                    if let (Some(sa), Some(sb)) = (sa, sb)
                        && !sa.is_empty()
                        && !sb.is_empty()
                        && sa.overlaps(&sb)
                    {
                        return Err(bad(
                            format!("entities[{i}] ({}).{field}", a.name),
                            format!("{sa} overlaps entities[{j}] ({}).{field} {sb}", b.name),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// The goal's slices lie within the observation; a reward needs a goal, a positive
    /// threshold and a part dim dividing the goal dim.
    fn validate_goal(&self, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        if let Some(goal) = &self.goal {
            if goal.achieved.is_empty() {
                return Err(bad("goal.achieved".into(), "must list at least one slice".into()));
            }
            for (k, s) in goal.achieved.iter().enumerate() {
                check_slice(s, self.obs_dim, "obs_dim").map_err(|m| bad(format!("goal.achieved[{k}]"), m))?;
            }
        }
        if let Some(reward) = &self.reward {
            let Some(_) = &self.goal else {
                return Err(bad("reward".into(), "needs a [goal] table to compute distances".into()));
            };
            if !(reward.threshold.is_finite() && reward.threshold > 0.0) {
                return Err(bad("reward.threshold".into(), "must be a positive number".into()));
            }
            let gdim = self.goal_dim();
            if reward.part_dim == 0 || !gdim.is_multiple_of(reward.part_dim) {
                return Err(bad(
                    "reward.part_dim".into(),
                    format!("is {}, expected a divisor of the goal dim {gdim}", reward.part_dim),
                ));
            }
        }
        Ok(())
    }

    /// The influence and model defaults are usable: a non-negative threshold, a smoothing
    /// width, positive layer widths, learning rate and batch size.
    fn validate_defaults(&self, origin: &str) -> Result<(), SpecError> {
        let bad = invalid_key(origin);
        if !(self.influence.threshold.is_finite() && self.influence.threshold >= 0.0) {
            return Err(bad("influence.threshold".into(), "must be a non-negative number".into()));
        }
        if self.influence.smoothing_width == 0 {
            return Err(bad("influence.smoothing_width".into(), "must be at least 1".into()));
        }
        if self.model.hidden.is_empty() || self.model.hidden.contains(&0) {
            return Err(bad("model.hidden".into(), "must list positive layer widths".into()));
        }
        if self.model.lr.is_nan() || self.model.lr <= 0.0 || self.model.batch_size == 0 {
            return Err(bad("model".into(), "lr and batch_size must be positive".into()));
        }
        Ok(())
    }

    /// True when ingested rows carry the simulator state (the source layout names it).
    pub fn source_carries_state(&self) -> bool {
        self.source.as_ref().is_some_and(SourceLayout::carries_state)
    }

    /// The canonical observation of one raw (source-layout) observation row; the row itself
    /// when the spec has no `[source]` table.
    pub fn canonical_of(&self, src: &[f32]) -> Vec<f32> {
        match &self.source {
            Some(l) => {
                let mut out = Vec::with_capacity(self.obs_dim);
                l.to_canonical(src, &mut out);
                out
            }
            None => src.to_vec(),
        }
    }

    /// Width of a raw dataset's observation vector.
    pub fn source_obs_dim(&self) -> usize {
        self.source.as_ref().map_or(self.obs_dim, |s| s.obs_dim)
    }

    /// How a LeRobot dataset holds this spec's data: the `[lerobot]` table, or
    /// [`LerobotLayout::default_for`] the raw observation.
    pub fn lerobot_layout(&self) -> LerobotLayout {
        self.lerobot.clone().unwrap_or_else(|| LerobotLayout::default_for(self.source_obs_dim()))
    }

    /// The agent entity (validation guarantees exactly one).
    pub fn agent(&self) -> &Entity {
        self.entities.iter().find(|e| e.agent).expect("validated spec has an agent")
    }

    /// Object entities, in spec order.
    pub fn objects(&self) -> impl Iterator<Item = &Entity> {
        self.entities.iter().filter(|e| !e.agent)
    }

    pub fn entity(&self, name: &str) -> Option<&Entity> {
        self.entities.iter().find(|e| e.name == name)
    }

    /// Dimension of the achieved / desired goal (0 without a goal).
    pub fn goal_dim(&self) -> usize {
        self.goal.as_ref().map_or(0, |g| g.achieved.iter().map(Slice::len).sum())
    }

    /// The goal dims that belong to `entity`: (index in the goal vector, index in the
    /// observation), for every goal dim inside the entity's observation slice. Used wherever an
    /// entity's part of a goal is swapped or compared (counterfactual goals, collision tests).
    pub fn goal_dims_of(&self, entity: &Entity) -> Vec<(usize, usize)> {
        let goal_obs = self.goal.iter().flat_map(|g| g.achieved.iter().flat_map(|s| s.range()));
        goal_obs.enumerate().filter(|(_, o)| entity.obs.range().contains(o)).collect()
    }

    /// The achieved goal of one observation: its goal slices, concatenated.
    pub fn achieved_goal(&self, obs: &[f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.goal_dim());
        if let Some(g) = &self.goal {
            for s in &g.achieved {
                out.extend_from_slice(&obs[s.range()]);
            }
        }
        out
    }

    /// The sparse reward: 0 when every goal part is within the threshold, else -1. `None` when
    /// the spec defines no reward (the dataset's rewards are kept then).
    pub fn reward(&self, achieved: &[f32], desired: &[f32]) -> Option<f32> {
        let r = self.reward.as_ref()?;
        let all_close = achieved.chunks(r.part_dim).zip(desired.chunks(r.part_dim)).all(|(a, d)| {
            let d2: f64 = a.iter().zip(d).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum();
            d2.sqrt() <= r.threshold
        });
        Some(if all_close { 0.0 } else { -1.0 })
    }

    /// SHA-256 of the spec's canonical JSON form: comments and formatting of the TOML file do
    /// not change it, any value does. Tables record it so a mismatch is detected.
    pub fn content_hash(&self) -> String {
        let canonical = serde_json::to_vec(self).expect("spec serializes");
        hex::encode(Sha256::digest(&canonical))
    }
}

/// The [`SpecError::Invalid`] of the spec `origin` names, for a key and what is wrong with it.
fn invalid_key(origin: &str) -> impl Fn(String, String) -> SpecError + '_ {
    move |key, message| SpecError::Invalid { origin: origin.to_string(), key, message }
}

fn check_slice(s: &Slice, dim: usize, dim_name: &str) -> Result<(), String> {
    if s.start >= s.end {
        return Err(format!("{s} is empty or reversed, expected [start, end] with start < end"));
    }
    if s.end > dim {
        return Err(format!("{s} exceeds {dim_name} = {dim}"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_specs_load_and_match_method_layouts() {
        let push = EnvSpec::builtin("push2").unwrap();
        assert_eq!(push.obs_dim, 34);
        assert_eq!(push.action_dim, 4);
        assert_eq!(push.agent().name, "agent");
        assert_eq!(push.agent().obs, Slice { start: 0, end: 10 });
        assert_eq!(push.agent().predicted_indices(), vec![0, 1, 2, 3, 4]);
        let cube1 = push.entity("cube1").unwrap();
        assert_eq!(cube1.obs, Slice { start: 22, end: 34 });
        assert_eq!(cube1.predicted_indices(), vec![22, 23, 24]);
        assert_eq!(push.goal_dim(), 6);
        let pick = EnvSpec::builtin("picklift4").unwrap();
        assert_eq!(pick.obs_dim, 58);
        assert_eq!(pick.objects().count(), 4);
        let kitchen = EnvSpec::builtin("kitchen").unwrap();
        assert_eq!(kitchen.obs_dim, 30);
        assert_eq!(kitchen.source_obs_dim(), 60);
        assert_eq!(kitchen.action_dim, 9);
        assert_eq!(kitchen.entities.len(), 10);
        assert_eq!(kitchen.entity("kettle").unwrap().obs, Slice { start: 23, end: 30 });
        // Entities tile the observation exactly in every built-in spec.
        let all: Vec<EnvSpec> = builtin_names().iter().map(|n| EnvSpec::builtin(n).unwrap()).collect();
        for spec in &all {
            let covered: usize = spec.entities.iter().map(|e| e.obs.len()).sum();
            assert_eq!(covered, spec.obs_dim, "{}", spec.name);
        }
    }

    /// A `[lerobot]` table must take exactly the raw observation's dims, each `take` inside its
    /// feature; without one the whole raw observation is `observation.state`.
    #[test]
    fn lerobot_layouts_are_checked_against_the_raw_observation() {
        let push2 = include_str!("../envs/push2.toml");
        let with = |table: &str| EnvSpec::from_toml(&format!("{push2}\n[lerobot]\n{table}\n"), "test.toml");
        let default = EnvSpec::from_toml(push2, "push2.toml").unwrap().lerobot_layout();
        assert_eq!(default.observation.len(), 1);
        assert_eq!((default.observation[0].feature.as_str(), default.observation[0].dim), ("observation.state", 34));
        let split = r#"observation = [{ feature = "observation.state", dim = 10 }, { feature = "observation.environment_state", dim = 24 }]"#;
        assert_eq!(with(split).unwrap().lerobot_layout().observation[1].dim, 24);
        let short = r#"observation = [{ feature = "observation.state", dim = 10 }]"#;
        let err = with(short).unwrap_err().to_string();
        assert!(err.contains("lerobot.observation") && err.contains("takes 10 dims") && err.contains("34"), "{err}");
        let take = r#"observation = [{ feature = "observation.state", dim = 40, take = [0, 41] }]"#;
        assert!(with(take).unwrap_err().to_string().contains("lerobot.observation[0].take"));
        let taken = r#"observation = [{ feature = "observation.state", dim = 40, take = [2, 36] }]"#;
        assert_eq!(with(taken).unwrap().lerobot_layout().observation[0].taken(), Slice { start: 2, end: 36 });
        assert!(with(&format!("{split}\nfps = 0")).unwrap_err().to_string().contains("lerobot.fps"));
        // The built-in LeRobot spec reads lerobot/pusht_keypoints' two features.
        let pusht = EnvSpec::builtin("pusht-keypoints").unwrap().lerobot_layout();
        let names: Vec<&str> = pusht.observation.iter().map(|f| f.feature.as_str()).collect();
        assert_eq!(names, ["observation.state", "observation.environment_state"]);
    }

    #[test]
    fn content_hash_ignores_formatting_but_not_values() {
        let text = include_str!("../envs/push2.toml");
        let a = EnvSpec::from_toml(text, "a").unwrap();
        let b = EnvSpec::from_toml(&format!("# a comment\n{text}\n\n"), "b").unwrap();
        assert_eq!(a.content_hash(), b.content_hash());
        let c = EnvSpec::from_toml(&text.replace("threshold = 0.05", "threshold = 0.06"), "c").unwrap();
        assert_ne!(a.content_hash(), c.content_hash());
    }

    fn invalid(edit: impl Fn(&str) -> String) -> String {
        let text = edit(include_str!("../envs/push2.toml"));
        EnvSpec::from_toml(&text, "push2-edited.toml").unwrap_err().to_string()
    }

    #[test]
    fn out_of_range_slice_names_the_key() {
        let msg = invalid(|t| t.replace("obs = [22, 34]", "obs = [22, 35]"));
        assert!(msg.contains("push2-edited.toml"), "{msg}");
        assert!(msg.contains("entities[2] (cube1).obs"), "{msg}");
        assert!(msg.contains("exceeds obs_dim = 34"), "{msg}");
    }

    #[test]
    fn overlapping_entities_are_rejected() {
        let msg = invalid(|t| t.replace("obs = [22, 34]", "obs = [20, 34]"));
        assert!(msg.contains("entities[2] (cube1).obs"), "{msg}");
        assert!(msg.contains("overlaps entities[1] (cube0).obs"), "{msg}");
    }

    #[test]
    fn support_dims_are_one_per_object_inside_it() {
        let msg = invalid(|t| format!("{t}\n[support]\ndims = [10]\n"));
        assert!(msg.contains("support.dims") && msg.contains("expected one per object (2)"), "{msg}");
        let msg = invalid(|t| format!("{t}\n[support]\ndims = [22, 23]\n"));
        assert!(msg.contains("support.dims[0]") && msg.contains("outside object `cube0`"), "{msg}");
        let ok = format!("{}\n[support]\ndims = [10, 22]\n", include_str!("../envs/push2.toml"));
        assert_eq!(EnvSpec::from_toml(&ok, "ok").unwrap().support.unwrap().dims, [10, 22]);
    }

    #[test]
    fn exactly_one_agent() {
        let msg = invalid(|t| t.replacen("agent = true", "agent = false", 1));
        assert!(msg.contains("exactly one entity must have agent = true, found 0"), "{msg}");
        let msg = invalid(|t| t.replace("name = \"cube0\"", "name = \"cube0\"\nagent = true"));
        assert!(msg.contains("found 2 (agent, cube0)"), "{msg}");
    }

    #[test]
    fn predicted_dims_stay_inside_the_entity() {
        let msg = invalid(|t| t.replacen("predicted = [[0, 3]]", "predicted = [[0, 13]]", 1));
        assert!(msg.contains("entities[1] (cube0).predicted[0]"), "{msg}");
        assert!(msg.contains("exceeds the entity's obs length = 12"), "{msg}");
    }

    #[test]
    fn simulator_slices_are_checked() {
        let msg = invalid(|t| t.replace("qpos = [12, 19]", "qpos = [12, 20]"));
        assert!(msg.contains("entities[2] (cube1).qpos"), "{msg}");
        assert!(msg.contains("exceeds simulator.nq = 19"), "{msg}");
        let msg = invalid(|t| t.replace("qvel = [11, 17]", "qvel = [10, 17]"));
        assert!(msg.contains("overlaps entities[1] (cube0).qvel"), "{msg}");
    }

    #[test]
    fn action_bounds_must_match_action_dim() {
        let msg = invalid(|t| t.replace("action_low = [-1.0, -1.0, -1.0, -1.0]", "action_low = [-1.0]"));
        assert!(msg.contains("key `action_low`: has 1 values, expected action_dim = 4"), "{msg}");
    }

    #[test]
    fn unknown_keys_and_bad_toml_are_reported() {
        let msg = invalid(|t| t.replace("obs_dim = 34", "obs_dims = 34"));
        assert!(msg.contains("push2-edited.toml"), "{msg}");
        assert!(msg.contains("obs_dims"), "{msg}");
        let msg = EnvSpec::builtin("nope").unwrap_err().to_string();
        assert!(msg.contains("push2, picklift4, kitchen, kitchen-minari, fetch-push"), "{msg}");
    }

    /// A FetchPush-v4 observation row with the given parts (object velp stored relative).
    fn fetch_row(grip: [f32; 3], object: [f32; 3], grip_velp: [f32; 3], object_velp_own: [f32; 3]) -> Vec<f32> {
        let mut row = vec![0f32; 25];
        row[0..3].copy_from_slice(&grip);
        row[3..6].copy_from_slice(&object);
        for k in 0..3 {
            row[6 + k] = object[k] - grip[k];
            row[14 + k] = object_velp_own[k] - grip_velp[k];
        }
        row[9..11].copy_from_slice(&[0.02, 0.021]);
        row[11..14].copy_from_slice(&[0.1, 0.2, 0.3]);
        row[17..20].copy_from_slice(&[0.4, 0.5, 0.6]);
        row[20..23].copy_from_slice(&grip_velp);
        row[23..25].copy_from_slice(&[0.001, -0.001]);
        row
    }

    #[test]
    fn fetch_source_layout_regroups_entities_and_round_trips() {
        let spec = EnvSpec::builtin("fetch-push").unwrap();
        let source = spec.source.as_ref().unwrap();
        let row = fetch_row([1.3, 0.7, 0.42], [1.4, 0.8, 0.425], [0.01, 0.0, -0.02], [0.03, 0.0, 0.0]);
        assert_eq!(source.check_derived(&row), None);
        let mut canon = Vec::new();
        source.to_canonical(&row, &mut canon);
        assert_eq!(canon.len(), 22);
        assert_eq!(&canon[0..3], &[1.3, 0.7, 0.42]); // grip pos
        assert_eq!(&canon[3..5], &[0.02, 0.021]); // fingers
        assert_eq!(&canon[10..13], &[1.4, 0.8, 0.425]); // object pos = the achieved goal
        // The object's own velocity, not the one relative to the gripper.
        for (k, v) in [0.03f32, 0.0, 0.0].iter().enumerate() {
            assert!((canon[16 + k] - v).abs() < 1e-7, "{canon:?}");
        }
        assert_eq!(spec.achieved_goal(&canon), vec![1.4, 0.8, 0.425]);
        let back = source.to_source(&canon).unwrap();
        for (a, b) in back.iter().zip(&row) {
            assert!((a - b).abs() < 1e-6, "{back:?} vs {row:?}");
        }
        // A swapped object: the write-back recomputes object_rel_pos and the relative velocity
        // against the base's gripper.
        canon[10..13].copy_from_slice(&[1.2, 0.9, 0.425]);
        let back = source.to_source(&canon).unwrap();
        assert!((back[6] - (1.2 - 1.3)).abs() < 1e-6 && (back[7] - (0.9 - 0.7)).abs() < 1e-6);
        // A stale derived dim is found and named.
        let mut stale = row.clone();
        stale[7] += 0.01;
        let m = source.check_derived(&stale).unwrap();
        assert_eq!((m.name.as_str(), m.dim), ("object_rel_pos", 7));
    }

    #[test]
    fn kitchen_layouts() {
        let d4rl = EnvSpec::builtin("kitchen").unwrap();
        let err = d4rl.source.as_ref().unwrap().to_source(&[0.0; 30]).unwrap_err();
        assert!(err.contains("drops dims [30, 60]"), "{err}");
        let minari = EnvSpec::builtin("kitchen-minari").unwrap();
        let source = minari.source.as_ref().unwrap();
        let row: Vec<f32> = (0..59).map(|i| i as f32).collect();
        let mut canon = Vec::new();
        source.to_canonical(&row, &mut canon);
        // Each object entity holds its joint positions, then its velocities.
        let kettle = minari.entity("kettle").unwrap();
        let want: Vec<f32> = (32..39).chain(53..59).map(|i| i as f32).collect();
        assert_eq!(&canon[kettle.obs.range()], want.as_slice());
        assert_eq!(&canon[minari.entity("microwave").unwrap().obs.range()], &[31.0, 52.0]);
        assert_eq!(source.to_source(&canon).unwrap(), row);
        // The goal is microwave, kettle, light switch, slide cabinet: their joint positions.
        assert_eq!(
            minari.achieved_goal(&canon),
            vec![31.0, 32.0, 33.0, 34.0, 35.0, 36.0, 37.0, 38.0, 26.0, 27.0, 28.0]
        );
        let names: Vec<&str> = source.goal_groups.iter().map(|g| g.name.as_str()).collect();
        assert_eq!(names, ["microwave", "kettle", "light switch", "slide cabinet"]);
    }

    #[test]
    fn source_layout_errors_name_the_key() {
        let fetch = include_str!("../envs/fetch-push.toml");
        let err = |t: String| EnvSpec::from_toml(&t, "f.toml").unwrap_err().to_string();
        // A source dim nobody claims.
        let msg = err(fetch
            .replace("dims = [6, 9]", "dims = [6, 8]")
            .replace("equals = [3, 6]", "equals = [3, 5]")
            .replace("minus = [0, 3]", "minus = [0, 2]"));
        assert!(msg.contains("source dim 8 is neither read by an obs part, derived nor dropped"), "{msg}");
        // Two claims on one dim.
        let msg = err(fetch.replace("dims = [6, 9]", "dims = [5, 8]"));
        assert!(msg.contains("source.derived[0] (object_rel_pos).dims"), "{msg}");
        assert!(msg.contains("already claimed by source.obs[4]"), "{msg}");
        // A derived term that is not a plain copy.
        let msg = err(fetch.replace("equals = [3, 6]", "equals = [14, 17]"));
        assert!(msg.contains("source.derived[0] (object_rel_pos).equals"), "{msg}");
        assert!(msg.contains("plain copy part"), "{msg}");
        // Parts that do not add up to obs_dim.
        let msg = err(fetch.replace("obs_dim = 22", "obs_dim = 23"));
        assert!(msg.contains("parts read 22 dims, expected obs_dim = 23") || msg.contains("exceeds obs_dim"), "{msg}");
        let kitchen = include_str!("../envs/kitchen-minari.toml");
        let msg = err(kitchen.replace("name = \"kettle\"\ndim = 7", "name = \"kettle\"\ndim = 6"));
        assert!(msg.contains("source.goal_groups"), "{msg}");
        let msg = err(kitchen.replace("qpos = [[0, 9], [18, 39]]", "qpos = [[0, 9], [18, 38]]"));
        assert!(msg.contains("key `source.qpos`: ranges hold 29 dims, expected simulator.nq = 30"), "{msg}");
    }

    #[test]
    fn a_kitchen_dataset_of_other_tasks_gets_the_spec_for_its_tasks() {
        let base = EnvSpec::builtin("kitchen-minari").unwrap();
        // Its own tasks, in any order: the spec itself.
        assert_eq!(base.with_tasks(&["slide cabinet", "kettle", "microwave", "light switch"]).unwrap(), base);
        // Other tasks: goal dims in the catalogue's order, a name that says which, rebuilt by name.
        let mixed = base.with_tasks(&["microwave", "kettle", "bottom burner", "light switch"]).unwrap();
        assert_eq!(mixed.name, "kitchen-minari[bottom burner,light switch,microwave,kettle]");
        let achieved: Vec<(usize, usize)> =
            mixed.goal.as_ref().unwrap().achieved.iter().map(|s| (s.start, s.end)).collect();
        assert_eq!(achieved, vec![(22, 24), (34, 36), (44, 45), (46, 53)]);
        let groups: Vec<&str> = mixed.source.as_ref().unwrap().goal_groups.iter().map(|g| g.name.as_str()).collect();
        assert_eq!(groups, ["bottom burner", "light switch", "microwave", "kettle"]);
        assert_eq!(EnvSpec::builtin(&mixed.name).unwrap(), mixed);
        assert_eq!(EnvSpec::load(&mixed.name).unwrap().content_hash(), mixed.content_hash());
        assert_ne!(mixed.content_hash(), base.content_hash());
        assert_eq!(base.for_recorded_name("kitchen-minari").map(|r| r.is_ok()), None);
        assert_eq!(base.for_recorded_name("kitchen-minari[kettle]").unwrap().unwrap().goal_dim(), 7);
        let unknown = EnvSpec::builtin("kitchen-minari[kettle,oven]").unwrap_err().to_string();
        assert!(unknown.contains("unknown task `oven`") && unknown.contains("hinge cabinet"), "{unknown}");
        let none = EnvSpec::builtin("push2").unwrap().with_tasks(&["kettle"]).unwrap_err();
        assert!(none.contains("lists no source.tasks"), "{none}");
        // The catalogue must agree with the spec's own goal.
        let text = include_str!("../envs/kitchen-minari.toml");
        let bad = text.replace("name = \"kettle\"\nachieved = [46, 53]", "name = \"kettle\"\nachieved = [46, 52]");
        let msg = EnvSpec::from_toml(&bad, "t").unwrap_err().to_string();
        assert!(msg.contains("source.tasks"), "{msg}");
    }

    #[test]
    fn reward_is_sparse_distance() {
        let push = EnvSpec::builtin("push2").unwrap();
        let goal = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];
        assert_eq!(push.reward(&[0.03, 0.0, 0.0, 1.0, 1.0, 1.04], &goal), Some(0.0));
        assert_eq!(push.reward(&[0.06, 0.0, 0.0, 1.0, 1.0, 1.0], &goal), Some(-1.0));
        assert_eq!(EnvSpec::builtin("kitchen").unwrap().reward(&[], &[]), None);
    }

    #[test]
    fn achieved_goal_concatenates_cube_positions() {
        let push = EnvSpec::builtin("push2").unwrap();
        let obs: Vec<f32> = (0..34).map(|i| i as f32).collect();
        assert_eq!(push.achieved_goal(&obs), vec![10.0, 11.0, 12.0, 22.0, 23.0, 24.0]);
    }
}
