//! The goal-conditioned `fetch_cubes` environment: reset/step/state/restore.
//!
//! # Observation layout (`f32`, length `10 + 12N`)
//!
//! | index            | content                                                            |
//! |------------------|--------------------------------------------------------------------|
//! | `0..3`           | grip position (the `grip` body's slide joints, world frame, metres) |
//! | `3..5`           | finger joint positions (left, right)                               |
//! | `5..8`           | grip linear velocity (the grip joints' `qvel`, world frame)        |
//! | `8..10`          | finger joint velocities                                            |
//! | `10+12i ..+3`    | cube `i` position (world)                                          |
//! | `10+12i+3 ..+3`  | cube `i` Euler angles, see [`quat_to_euler`]                       |
//! | `10+12i+6 ..+3`  | cube `i` linear velocity (world frame, free-joint `qvel`)          |
//! | `10+12i+9 ..+3`  | cube `i` angular velocity (body frame, free-joint `qvel`)          |
//!
//! The achieved goal is the concatenation of cube positions (`3N`), the desired goal has the
//! same layout.
//!
//! # Determinism and restore
//!
//! Warm-starting is disabled in the MJCF, the actuators have no activation state and the
//! controls are fully overwritten by every [`FetchEnv::step`] from the current grip position and
//! the action, so the next physical state is a deterministic function of `(qpos, qvel, action)`,
//! which is exactly [`SimState`]. The observation is a function of `(qpos, qvel)` too, so after
//! [`FetchEnv::restore`] the environment reports exactly the observation that was current when
//! the state was captured.
//!
//! # Physics of the gripper
//!
//! Nothing in the step writes forces: the grip follows its target through its position
//! actuators, the fingers squeeze through theirs, and a pinched cube is lifted by the friction
//! MuJoCo computes at the pad contacts (see the `scene` module).

use mujoco_rs::prelude::*;

use super::scene::{
    CUBE_HALF, FINGER_HALF, FINGER_MAX, MAX_CUBES, N_SUBSTEPS, TABLE_Z, WORKSPACE_HALF, cube_body_name, scene_xml,
};
use crate::rng::Rng;

/// Largest move of the grip's setpoint per environment step for a unit action component
/// (metres); the grip follows the setpoint physically, see [`FetchEnv::step`].
pub const ACTION_SCALE: f64 = 0.05;
/// Distance under which a cube counts as being at its goal (metres).
pub const SUCCESS_THRESHOLD: f64 = 0.05;
/// Minimum centre distance between cubes (and between goals) when sampling (metres).
pub const MIN_CUBE_SEPARATION: f64 = 0.07;
/// The x positions cubes take in [`InitMode::Line`] (one shared by all cubes) and
/// [`InitMode::Independent`] (one per cube).
pub const LINE_X_OPTIONS: [f64; 5] = [-0.1, -0.05, 0.0, 0.05, 0.1];

/// Cube `i`'s lane in [`InitMode::Line`] and [`InitMode::Independent`]: its y, fixed by its index,
/// evenly spaced over the workspace (0.1 m apart for 4 cubes, wide enough for the opened fingers,
/// which open along y, to pass between neighbours).
pub fn lane_y(i: usize, n: usize) -> f64 {
    if n <= 1 { 0.0 } else { -WORKSPACE_HALF + 2.0 * WORKSPACE_HALF * i as f64 / (n - 1) as f64 }
}

/// The cube a pick&lift goal asks to lift: the one whose goal lies highest above the table.
pub fn lift_target(goal: &[f32]) -> usize {
    (0..goal.len() / 3).max_by(|&a, &b| goal[3 * a + 2].total_cmp(&goal[3 * b + 2])).unwrap_or(0)
}

/// Finger command at and above which the fingers open fully (`FetchEnv::step`): the
/// reference clips its finger command to [0, 0.2] against a 0.05 m finger range.
pub const FINGER_OPEN_CMD: f64 = 0.25;
/// Height of a pick&lift target cube's goal above its resting height (metres), the reference's.
pub const LIFT_HEIGHT: f64 = 0.2;
/// Margin around the sampling workspace inside which the grip may move (metres).
pub const GRIP_XY_MARGIN: f64 = 0.05;
/// Lowest allowed grip height: finger pads stay 3 mm above the table.
pub const GRIP_Z_MIN: f64 = TABLE_Z + FINGER_HALF[2] + 0.003;
/// Highest allowed grip height.
pub const GRIP_Z_MAX: f64 = TABLE_Z + 0.35;
/// Grip position after every reset.
pub const GRIP_HOME: [f64; 3] = [0.0, 0.0, TABLE_Z + 0.1];
/// Agent part of the observation.
pub const AGENT_OBS_DIM: usize = 10;
/// Per-cube part of the observation.
pub const CUBE_OBS_DIM: usize = 12;

/// `qpos` (and `qvel`) offset of the fingers: after the three grip joints.
const FINGER_QPOS: usize = 3;
/// `qpos` offset of cube 0: after the grip and finger joints.
const CUBE_QPOS: usize = 5;
/// `qvel` offset of cube 0.
const CUBE_QVEL: usize = 5;

/// Observation dimension for `n_cubes` cubes: `10 + 12N`.
pub fn obs_dim(n_cubes: usize) -> usize {
    AGENT_OBS_DIM + CUBE_OBS_DIM * n_cubes
}

/// Errors raised while building an environment.
#[derive(Debug)]
pub enum SimError {
    /// MuJoCo rejected the generated MJCF.
    Model(String),
    /// The model does not have the layout this module relies on.
    Layout(String),
}

impl std::fmt::Display for SimError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SimError::Model(m) => write!(f, "MuJoCo model error: {m}"),
            SimError::Layout(m) => write!(f, "unexpected model layout: {m}"),
        }
    }
}

impl std::error::Error for SimError {}

/// Compile the `fetch_cubes` scene with `n_cubes` cubes.
pub fn load_model(n_cubes: usize) -> Result<MjModel, SimError> {
    MjModel::from_xml_string(&scene_xml(n_cubes)).map_err(|e| SimError::Model(e.to_string()))
}

/// Which task an environment instance runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskKind {
    /// Push every cube to its goal on the table, fingers held closed.
    Push,
    /// Lift the target cube (drawn per episode; [`lift_target`] reads it from the goal) to a
    /// goal above the table; other cubes stay in place.
    PickLift,
}

/// Task definition: kind, scene size and episode length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskSpec {
    /// Task kind.
    pub kind: TaskKind,
    /// Number of cubes.
    pub n_cubes: usize,
    /// Episode length in environment steps.
    pub max_steps: usize,
}

impl TaskSpec {
    /// `push`: 2 cubes, 100 steps.
    pub fn push() -> Self {
        Self { kind: TaskKind::Push, n_cubes: 2, max_steps: 100 }
    }

    /// `picklift`: 4 cubes, 50 steps.
    pub fn picklift() -> Self {
        Self { kind: TaskKind::PickLift, n_cubes: 4, max_steps: 50 }
    }

    /// Same task with a different number of cubes.
    pub fn with_cubes(mut self, n_cubes: usize) -> Self {
        self.n_cubes = n_cubes;
        self
    }

    /// Whether the finger command of the action is ignored and the fingers are kept closed.
    pub fn fingers_locked_closed(&self) -> bool {
        self.kind == TaskKind::Push
    }

    /// Short name (`push2`, `picklift4`, ...).
    pub fn name(&self) -> String {
        match self.kind {
            TaskKind::Push => format!("push{}", self.n_cubes),
            TaskKind::PickLift => format!("picklift{}", self.n_cubes),
        }
    }
}

/// How initial cube positions are sampled on reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum InitMode {
    /// Cubes uniform in the workspace (rejection-sampled to keep [`MIN_CUBE_SEPARATION`]).
    Uniform,
    /// The reference's "cubes in a line": cube `i` in its own lane ([`lane_y`]), all cubes at one
    /// x drawn from [`LINE_X_OPTIONS`].
    Line,
    /// The reference's out-of-distribution test for data collected in [`InitMode::Line`]: each
    /// cube in its own lane at its own x drawn from [`LINE_X_OPTIONS`]. Every cube's position
    /// has the same distribution as in `Line`; only their combination is new.
    Independent,
    /// Kitchen: the environment's reset state (FrankaKitchen-v1's default kitchen).
    Reset,
    /// Kitchen: the reference's out-of-distribution starts, each non-target goal task's
    /// element at its goal state with probability 0.5.
    Ood,
}

impl InitMode {
    /// Whether this init is the kitchen's (`reset`, `ood`) rather than the cube scene's.
    pub fn is_kitchen(self) -> bool {
        matches!(self, InitMode::Reset | InitMode::Ood)
    }
}

/// Full restorable simulator state (see the module docs for what it determines).
#[derive(Debug, Clone, PartialEq)]
pub struct SimState {
    /// Generalized positions (`nq = 5 + 7N`).
    pub qpos: Vec<f64>,
    /// Generalized velocities (`nv = 5 + 6N`).
    pub qvel: Vec<f64>,
}

/// Goal-conditioned Fetch-like cube environment over a borrowed, shared [`MjModel`].
pub struct FetchEnv<'m> {
    model: &'m MjModel,
    data: MjData<&'m MjModel>,
    task: TaskSpec,
    n_cubes: usize,
    goal: Vec<f64>,
    steps: usize,
}

impl<'m> FetchEnv<'m> {
    /// Environment for `task` on `model`, which must come from [`load_model`]`(task.n_cubes)`.
    pub fn new(model: &'m MjModel, task: TaskSpec) -> Result<Self, SimError> {
        let n = task.n_cubes;
        if !(1..=MAX_CUBES).contains(&n) {
            return Err(SimError::Layout(format!("n_cubes={n} outside 1..={MAX_CUBES}")));
        }
        let (nq, nv) = (model.nq() as usize, model.nv() as usize);
        if nq != CUBE_QPOS + 7 * n || nv != CUBE_QVEL + 6 * n || model.nu() != 5 {
            return Err(SimError::Layout(format!(
                "nq={nq}, nv={nv}, nu={}; expected {}, {} and 5 for {n} cubes",
                model.nu(),
                CUBE_QPOS + 7 * n,
                CUBE_QVEL + 6 * n
            )));
        }
        let id = |ty: MjtObjBase, name: &str| {
            model.name_to_id(ty, name).ok_or_else(|| SimError::Layout(format!("missing {ty:?} '{name}'")))
        };
        let qposadr = model.jnt_qposadr();
        for (k, name) in ["grip_x", "grip_y", "grip_z", "finger_l", "finger_r"].into_iter().enumerate() {
            let j = id(MjtObjBase::mjOBJ_JOINT, name)?;
            if qposadr[j] as usize != k {
                return Err(SimError::Layout(format!("joint {name} at qpos {}", qposadr[j])));
            }
        }
        for i in 0..n {
            let name = cube_body_name(i);
            let j = id(MjtObjBase::mjOBJ_JOINT, &name)?;
            if qposadr[j] as usize != CUBE_QPOS + 7 * i {
                return Err(SimError::Layout(format!("joint {name} at qpos {}", qposadr[j])));
            }
        }
        let mut data = MjData::new(model);
        data.forward();
        Ok(Self { model, data, task, n_cubes: n, goal: vec![0.0; 3 * n], steps: 0 })
    }

    /// The model this environment simulates.
    pub fn model(&self) -> &'m MjModel {
        self.model
    }

    /// Read-only access to the underlying MuJoCo data.
    pub fn data(&self) -> &MjData<&'m MjModel> {
        &self.data
    }

    /// The task specification.
    pub fn task(&self) -> &TaskSpec {
        &self.task
    }

    /// Number of cubes.
    pub fn n_cubes(&self) -> usize {
        self.n_cubes
    }

    /// Observation dimension `10 + 12N`.
    pub fn obs_dim(&self) -> usize {
        obs_dim(self.n_cubes)
    }

    /// Environment steps since the last reset.
    pub fn elapsed_steps(&self) -> usize {
        self.steps
    }

    /// Reset to a new episode drawn from `rng`; returns `(observation, desired_goal)`.
    pub fn reset(&mut self, rng: &mut Rng, init: InitMode) -> (Vec<f32>, Vec<f32>) {
        let cubes = sample_cube_xy(rng, self.n_cubes, init);
        let goal = match self.task.kind {
            TaskKind::Push => sample_push_goals(rng, &cubes),
            TaskKind::PickLift => {
                // One target cube per episode, as the reference draws it; the goal names it.
                let target = rng.below(self.n_cubes as u64) as usize;
                let mut g = Vec::with_capacity(3 * self.n_cubes);
                for (i, c) in cubes.iter().enumerate() {
                    let z = TABLE_Z + CUBE_HALF + if i == target { LIFT_HEIGHT } else { 0.0 };
                    g.extend_from_slice(&[c[0], c[1], z]);
                }
                g
            }
        };
        self.goal = goal;

        self.data.reset();
        {
            let qpos = self.data.qpos_mut();
            qpos[..FINGER_QPOS].copy_from_slice(&GRIP_HOME);
            qpos[FINGER_QPOS] = 0.0;
            qpos[FINGER_QPOS + 1] = 0.0;
            for (i, c) in cubes.iter().enumerate() {
                let a = CUBE_QPOS + 7 * i;
                qpos[a..a + 7].copy_from_slice(&[c[0], c[1], TABLE_Z + CUBE_HALF, 1.0, 0.0, 0.0, 0.0]);
            }
        }
        self.data.qvel_mut().fill(0.0);
        self.data.ctrl_mut().fill(0.0);
        self.data.forward();
        self.steps = 0;
        (self.observation(), self.desired_goal())
    }

    /// Apply `action` (clipped to `[-1, 1]`) for one environment step; returns the observation.
    ///
    /// `action[0..3]` moves the grip target by up to [`ACTION_SCALE`] per axis from the grip's
    /// current position (clamped to the allowed grip box); the grip actuators' setpoint moves
    /// linearly from the current position to the target over the substeps and the grip follows
    /// it physically (it lags a little behind a fast setpoint and is stopped by what it pushes).
    /// `action[3]` is the finger command, a near-binary clamp as the reference's: every command
    /// at or below 0 targets fully closed (a cube between the fingers is squeezed with the
    /// finger actuators' full limited force), [`FINGER_OPEN_CMD`] and above fully open
    /// ([`FINGER_MAX`]), linear between; ignored (closed) for tasks with
    /// [`TaskSpec::fingers_locked_closed`].
    pub fn step(&mut self, action: [f32; 4]) -> Vec<f32> {
        let a = clip_action(action).map(f64::from);
        let qpos = self.data.qpos();
        let start = [qpos[0], qpos[1], qpos[2]];
        let lim = WORKSPACE_HALF + GRIP_XY_MARGIN;
        let target = [
            (start[0] + ACTION_SCALE * a[0]).clamp(-lim, lim),
            (start[1] + ACTION_SCALE * a[1]).clamp(-lim, lim),
            (start[2] + ACTION_SCALE * a[2]).clamp(GRIP_Z_MIN, GRIP_Z_MAX),
        ];
        let finger_cmd = if self.task.fingers_locked_closed() { -1.0 } else { a[3] };
        let finger_target = (finger_cmd / FINGER_OPEN_CMD).clamp(0.0, 1.0) * FINGER_MAX;
        for s in 1..=N_SUBSTEPS {
            let f = s as f64 / N_SUBSTEPS as f64;
            let ctrl = self.data.ctrl_mut();
            for k in 0..3 {
                ctrl[k] = start[k] + f * (target[k] - start[k]);
            }
            ctrl[3] = finger_target;
            ctrl[4] = finger_target;
            self.data.step();
        }
        self.steps += 1;
        self.observation()
    }

    /// Current observation (see module docs for the layout).
    pub fn observation(&self) -> Vec<f32> {
        let mut obs = vec![0.0f32; self.obs_dim()];
        self.observation_into(&mut obs);
        obs
    }

    /// Write the current observation into `out` (length [`FetchEnv::obs_dim`]).
    pub fn observation_into(&self, out: &mut [f32]) {
        assert_eq!(out.len(), self.obs_dim(), "observation buffer length");
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        // Grip position and fingers, then grip velocity and finger velocities.
        let agent = qpos[..CUBE_QPOS].iter().chain(&qvel[..CUBE_QVEL]);
        for (o, &v) in out[..AGENT_OBS_DIM].iter_mut().zip(agent) {
            *o = v as f32;
        }
        for i in 0..self.n_cubes {
            let p = &qpos[CUBE_QPOS + 7 * i..CUBE_QPOS + 7 * i + 7];
            let v = &qvel[CUBE_QVEL + 6 * i..CUBE_QVEL + 6 * i + 6];
            let e = quat_to_euler([p[3], p[4], p[5], p[6]]);
            let o = &mut out[AGENT_OBS_DIM + CUBE_OBS_DIM * i..AGENT_OBS_DIM + CUBE_OBS_DIM * (i + 1)];
            let vals = [p[0], p[1], p[2], e[0], e[1], e[2], v[0], v[1], v[2], v[3], v[4], v[5]];
            for (ok, vk) in o.iter_mut().zip(vals) {
                *ok = vk as f32;
            }
        }
    }

    /// Concatenated cube positions (`3N`).
    pub fn achieved_goal(&self) -> Vec<f32> {
        let qpos = self.data.qpos();
        (0..self.n_cubes)
            .flat_map(|i| qpos[CUBE_QPOS + 7 * i..CUBE_QPOS + 7 * i + 3].iter().map(|&v| v as f32))
            .collect()
    }

    /// Desired goal of the current episode (`3N`).
    pub fn desired_goal(&self) -> Vec<f32> {
        self.goal.iter().map(|&v| v as f32).collect()
    }

    /// Whether every cube is within [`SUCCESS_THRESHOLD`] of its goal.
    pub fn is_success(&self) -> bool {
        let qpos = self.data.qpos();
        (0..self.n_cubes).all(|i| {
            let p = &qpos[CUBE_QPOS + 7 * i..CUBE_QPOS + 7 * i + 3];
            let g = &self.goal[3 * i..3 * i + 3];
            dist3(p, g) < SUCCESS_THRESHOLD
        })
    }

    /// Sparse reward of the current state: `0` on success, `-1` otherwise.
    pub fn reward(&self) -> f32 {
        if self.is_success() { 0.0 } else { -1.0 }
    }

    /// Snapshot of the restorable state.
    pub fn state(&self) -> SimState {
        SimState { qpos: self.data.qpos().to_vec(), qvel: self.data.qvel().to_vec() }
    }

    /// Restore a state captured by [`FetchEnv::state`] (goal and step counter are untouched).
    ///
    /// # Panics
    /// If the state's vector lengths do not match the model.
    pub fn restore(&mut self, state: &SimState) {
        assert_eq!(state.qpos.len(), self.data.qpos().len(), "qpos length");
        assert_eq!(state.qvel.len(), self.data.qvel().len(), "qvel length");
        self.data.qpos_mut().copy_from_slice(&state.qpos);
        self.data.qvel_mut().copy_from_slice(&state.qvel);
        self.data.qacc_warmstart_mut().fill(0.0);
        self.data.forward();
    }

    /// Set the desired goal (`3N` values), e.g. when replaying a recorded episode.
    pub fn set_goal(&mut self, goal: &[f64]) {
        assert_eq!(goal.len(), 3 * self.n_cubes, "goal length");
        self.goal.copy_from_slice(goal);
    }

    /// Desired goal as `f64`.
    pub fn goal(&self) -> &[f64] {
        &self.goal
    }
}

/// The action [`FetchEnv::step`] applies: each component clipped to `[-1, 1]`, NaN as 0.
pub fn clip_action(action: [f32; 4]) -> [f32; 4] {
    action.map(|v| if v.is_nan() { 0.0 } else { v.clamp(-1.0, 1.0) })
}

/// Euclidean distance between two 3-vectors given as slices.
pub fn dist3(a: &[f64], b: &[f64]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Euler angles `[rx, ry, rz]` of a unit quaternion `[w, x, y, z]` (MuJoCo order).
///
/// Same convention and formula as gymnasium-robotics `rotations.quat2euler` (used by the
/// Fetch environments' object rotation observation): with `R` the rotation matrix,
/// `cy = sqrt(R22^2 + R12^2)`, and for `cy > 1e-4`:
/// `rz = -atan2(R01, R00)`, `ry = -atan2(-R02, cy)`, `rx = -atan2(R12, R22)`
/// (near the singularity `rz = -atan2(-R10, R11)`, `rx = 0`). The identity maps to zeros and a
/// rotation by `a` about a single world axis maps to `a` on that axis.
pub fn quat_to_euler(q: [f64; 4]) -> [f64; 3] {
    let [w, x, y, z] = q;
    let n = w * w + x * x + y * y + z * z;
    let s = if n > 0.0 { 2.0 / n } else { 0.0 };
    let (wx, wy, wz) = (s * w * x, s * w * y, s * w * z);
    let (xx, xy, xz) = (s * x * x, s * x * y, s * x * z);
    let (yy, yz, zz) = (s * y * y, s * y * z, s * z * z);
    let r00 = 1.0 - (yy + zz);
    let r01 = xy - wz;
    let r02 = xz + wy;
    let r10 = xy + wz;
    let r11 = 1.0 - (xx + zz);
    let r12 = yz - wx;
    let r22 = 1.0 - (xx + yy);
    let cy = (r22 * r22 + r12 * r12).sqrt();
    if cy > 1e-4 {
        [-r12.atan2(r22), -(-r02).atan2(cy), -r01.atan2(r00)]
    } else {
        [0.0, -(-r02).atan2(cy), -(-r10).atan2(r11)]
    }
}

fn far_enough(p: [f64; 2], others: &[[f64; 2]], min_dist: f64) -> bool {
    others.iter().all(|o| ((p[0] - o[0]).powi(2) + (p[1] - o[1]).powi(2)).sqrt() >= min_dist)
}

/// Rejection-sample `n` points in the workspace at least `min_dist` apart and from `avoid`.
fn sample_separated(rng: &mut Rng, n: usize, min_dist: f64, avoid: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let h = WORKSPACE_HALF;
    'restart: loop {
        let mut pts: Vec<[f64; 2]> = Vec::with_capacity(n);
        for _ in 0..n {
            let mut placed = false;
            for _ in 0..1000 {
                let p = [rng.uniform(-h, h), rng.uniform(-h, h)];
                if far_enough(p, &pts, min_dist) && far_enough(p, avoid, min_dist) {
                    pts.push(p);
                    placed = true;
                    break;
                }
            }
            if !placed {
                continue 'restart;
            }
        }
        return pts;
    }
}

/// Initial cube xy positions for `init`.
pub fn sample_cube_xy(rng: &mut Rng, n: usize, init: InitMode) -> Vec<[f64; 2]> {
    match init {
        InitMode::Uniform => sample_separated(rng, n, MIN_CUBE_SEPARATION, &[]),
        InitMode::Line => {
            let x = LINE_X_OPTIONS[rng.below(LINE_X_OPTIONS.len() as u64) as usize];
            (0..n).map(|i| [x, lane_y(i, n)]).collect()
        }
        InitMode::Independent => {
            (0..n).map(|i| [LINE_X_OPTIONS[rng.below(LINE_X_OPTIONS.len() as u64) as usize], lane_y(i, n)]).collect()
        }
        // The kitchen's inits; the cube stages refuse them before any reset.
        InitMode::Reset | InitMode::Ood => sample_separated(rng, n, MIN_CUBE_SEPARATION, &[]),
    }
}

/// Push goals on the table surface: uniform in the workspace, at least
/// [`MIN_CUBE_SEPARATION`] from each other and from every *other* cube's initial position
/// (so no goal is occupied by another cube at the start), and at least
/// `1.2 * SUCCESS_THRESHOLD` from the cube's own start (so no cube starts solved).
pub fn sample_push_goals(rng: &mut Rng, cubes: &[[f64; 2]]) -> Vec<f64> {
    let h = WORKSPACE_HALF;
    'restart: loop {
        let mut goals: Vec<[f64; 2]> = Vec::with_capacity(cubes.len());
        for (i, c) in cubes.iter().enumerate() {
            let mut placed = false;
            for _ in 0..1000 {
                let g = [rng.uniform(-h, h), rng.uniform(-h, h)];
                let others_ok =
                    cubes.iter().enumerate().all(|(j, o)| j == i || far_enough(g, &[*o], MIN_CUBE_SEPARATION));
                if others_ok
                    && far_enough(g, &goals, MIN_CUBE_SEPARATION)
                    && far_enough(g, &[*c], 1.2 * SUCCESS_THRESHOLD)
                {
                    goals.push(g);
                    placed = true;
                    break;
                }
            }
            if !placed {
                continue 'restart;
            }
        }
        return goals.iter().flat_map(|g| [g[0], g[1], TABLE_Z + CUBE_HALF]).collect();
    }
}
