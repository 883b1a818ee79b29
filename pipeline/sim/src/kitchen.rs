//! The Franka-Kitchen model of Gymnasium-Robotics (`FrankaKitchen-v1`), stepped the way the
//! environment's own Python source steps it (docs/METHOD.md section 10, "Kitchen simulator").
//!
//! The MJCF model and meshes come from PyPI's `gymnasium-robotics==1.4.1` wheel
//! (`gymnasium_robotics/envs/assets/kitchen_franka/`), unpacked by `scripts/setup.sh` into
//! `.native/kitchen_franka/`; nothing of it is committed. Facts read from the wheel's
//! `envs/franka_kitchen/franka_env.py` and `kitchen_env.py`, which [`KitchenEnv::step`] follows:
//! - the model is `kitchen_assets/kitchen_env_model.xml`, frame skip 40, so one env step is
//!   `40 x timestep` (0.08 s at the model's 2 ms);
//! - the action (9 values) is clipped to [-1, 1] and denormalized to joint velocities
//!   `0 + a x 2` rad/s (m/s for the fingers), clipped to each joint's `vel_bound`, and turned
//!   into position targets `last observed robot qpos + velocity x dt`, clipped to each joint's
//!   `pos_bound` (both bounds from `franka_assets/franka_config.xml`, qpos0..qpos8); the targets
//!   go to the model's position actuators for the 40 physics steps;
//! - the observation is `[robot qpos (9), robot qvel (9), object qpos (21), object qvel (20)]`,
//!   the model's `qpos[..9]`, `qvel[..9]`, `qpos[9..]`, `qvel[9..]`; the environment adds
//!   uniform noise (`robot_noise_ratio` 0.01, `object_noise_ratio` 0.0005 by default), which this
//!   simulator does not (it matches the environment made with both ratios 0);
//! - reset: `mj_resetData`, then `qpos` = the environment's `init_qpos` ([`INIT_QPOS`]), `qvel`
//!   = 0, `mj_forward`.
//!
//! Because the step's targets start from the *observed* robot qpos, the next state is a function
//! of the observation and the action (with the noise off), so a state is restored from a
//! 59-dim observation alone ([`KitchenEnv::restore_observation`]). What a restore cannot
//! carry is MuJoCo's warm start of the constraint solver, so a restored step can differ from
//! the uninterrupted one by the solver's tolerance (measured in the tests).

use super::env::SimError;
use mujoco_rs::prelude::*;
use std::path::{Path, PathBuf};

/// Observation width: robot qpos 9, robot qvel 9, object qpos 21, object qvel 20.
pub const KITCHEN_OBS_DIM: usize = 59;
/// Action width: 7 arm joints and 2 fingers.
pub const KITCHEN_ACTION_DIM: usize = 9;
/// MuJoCo steps per env step (`FrankaRobot(frame_skip=40)`).
pub const FRAME_SKIP: usize = 40;
/// `act_rng` of `FrankaRobot`: actions in [-1, 1] become velocities in [-2, 2].
const ACTION_TO_VELOCITY: f64 = 2.0;
const ROBOT_JOINTS: usize = 9;
const NQ: usize = 30;
const NV: usize = 29;

/// `KitchenEnv.robot_env.init_qpos` of gymnasium-robotics 1.4.1, the reset state.
pub const INIT_QPOS: [f64; NQ] = [
    1.48388023e-01,
    -1.76848573e00,
    1.84390296e00,
    -2.47685760e00,
    2.60252026e-01,
    7.12533105e-01,
    1.59515394e00,
    4.79267505e-02,
    3.71350919e-02,
    -2.66279850e-04,
    -5.18043486e-05,
    3.12877220e-05,
    -4.51199853e-05,
    -3.90842156e-06,
    -4.22629655e-05,
    6.28065475e-05,
    4.04984708e-05,
    4.62730939e-04,
    -2.26906415e-04,
    -4.65501369e-04,
    -6.44129196e-03,
    -1.77048263e-03,
    1.08009684e-03,
    -2.69397440e-01,
    3.50383255e-01,
    1.61944683e00,
    1.00618764e00,
    4.06395120e-03,
    -6.62095997e-03,
    -2.68278933e-04,
];

/// Where `scripts/setup.sh` put the kitchen assets: `CAIAC_KITCHEN_ASSETS` at run time, else
/// the checkout's `.native/kitchen_franka` recorded at build time.
pub fn default_assets_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("CAIAC_KITCHEN_ASSETS") {
        return PathBuf::from(dir);
    }
    PathBuf::from(option_env!("CAIAC_KITCHEN_ASSETS").unwrap_or(".native/kitchen_franka"))
}

/// The loaded kitchen model with the robot's joint bounds from `franka_config.xml`.
pub struct KitchenModel {
    model: MjModel,
    /// `pos_bound` of qpos0..qpos8 (low, high).
    pub pos_bound: [[f64; 2]; ROBOT_JOINTS],
    /// `vel_bound` of qpos0..qpos8 (low, high).
    pub vel_bound: [[f64; 2]; ROBOT_JOINTS],
}

impl KitchenModel {
    /// Loads `DIR/kitchen_assets/kitchen_env_model.xml` and `DIR/franka_assets/franka_config.xml`.
    pub fn load(dir: &Path) -> Result<Self, SimError> {
        let xml = dir.join("kitchen_assets").join("kitchen_env_model.xml");
        if !xml.exists() {
            return Err(SimError::Model(format!(
                "{} is missing: run scripts/setup.sh, which unpacks the Franka-Kitchen model from the gymnasium-robotics wheel (or set CAIAC_KITCHEN_ASSETS)",
                xml.display()
            )));
        }
        let model = MjModel::from_xml(&xml).map_err(|e| SimError::Model(format!("{}: {e:?}", xml.display())))?;
        if model.nq() as usize != NQ || model.nv() as usize != NV || model.nu() as usize != ROBOT_JOINTS {
            return Err(SimError::Layout(format!(
                "{}: nq={}, nv={}, nu={}; expected {NQ}, {NV}, {ROBOT_JOINTS} (FrankaKitchen-v1)",
                xml.display(),
                model.nq(),
                model.nv(),
                model.nu()
            )));
        }
        let config = dir.join("franka_assets").join("franka_config.xml");
        let (pos_bound, vel_bound) = read_bounds(&config)?;
        Ok(KitchenModel { model, pos_bound, vel_bound })
    }

    /// The MuJoCo model.
    pub fn mj(&self) -> &MjModel {
        &self.model
    }

    /// Seconds per env step: `FRAME_SKIP x timestep`.
    pub fn dt(&self) -> f64 {
        FRAME_SKIP as f64 * self.model.opt().timestep
    }
}

/// `pos_bound` and `vel_bound` of the elements `qpos0` .. `qpos8` of `franka_config.xml`.
#[allow(clippy::type_complexity)]
fn read_bounds(path: &Path) -> Result<([[f64; 2]; ROBOT_JOINTS], [[f64; 2]; ROBOT_JOINTS]), SimError> {
    let bad = |m: String| SimError::Model(format!("{}: {m}", path.display()));
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let doc = roxmltree::Document::parse(&text).map_err(|e| bad(e.to_string()))?;
    let mut pos = [[0.0; 2]; ROBOT_JOINTS];
    let mut vel = [[0.0; 2]; ROBOT_JOINTS];
    for i in 0..ROBOT_JOINTS {
        let tag = format!("qpos{i}");
        let node = doc
            .descendants()
            .find(|n| n.has_tag_name(tag.as_str()))
            .ok_or_else(|| bad(format!("has no <{tag}> element")))?;
        for (attr, out) in [("pos_bound", &mut pos[i]), ("vel_bound", &mut vel[i])] {
            let v: Vec<f64> = node
                .attribute(attr)
                .ok_or_else(|| bad(format!("<{tag}> has no {attr}")))?
                .split_whitespace()
                .map(str::parse)
                .collect::<Result<_, _>>()
                .map_err(|e| bad(format!("<{tag} {attr}>: {e}")))?;
            if v.len() != 2 {
                return Err(bad(format!("<{tag} {attr}> has {} values, expected 2", v.len())));
            }
            *out = [v[0], v[1]];
        }
    }
    Ok((pos, vel))
}

/// One FrankaKitchen-v1 environment over a shared [`KitchenModel`], without observation noise.
pub struct KitchenEnv<'m> {
    model: &'m KitchenModel,
    data: MjData<&'m MjModel>,
    /// The robot qpos of the last observation, which the next step's targets start from.
    last_robot_qpos: [f64; ROBOT_JOINTS],
}

impl<'m> KitchenEnv<'m> {
    /// An environment in the reset state.
    pub fn new(model: &'m KitchenModel) -> Self {
        let data = MjData::new(&model.model);
        let mut env = KitchenEnv { model, data, last_robot_qpos: [0.0; ROBOT_JOINTS] };
        env.reset();
        env
    }

    /// `reset()`: `mj_resetData`, `qpos = INIT_QPOS`, `qvel = 0`, `mj_forward`.
    pub fn reset(&mut self) -> Vec<f64> {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(&INIT_QPOS);
        self.data.qvel_mut().fill(0.0);
        self.data.forward();
        self.observe()
    }

    /// `step(action)` of FrankaKitchen-v1 (module docs); returns the new observation.
    pub fn step(&mut self, action: &[f32]) -> Vec<f64> {
        assert_eq!(action.len(), KITCHEN_ACTION_DIM, "kitchen action width");
        let dt = self.model.dt();
        let ctrl = self.data.ctrl_mut();
        for i in 0..ROBOT_JOINTS {
            let velocity = (action[i] as f64).clamp(-1.0, 1.0) * ACTION_TO_VELOCITY;
            let [vlo, vhi] = self.model.vel_bound[i];
            let target = self.last_robot_qpos[i] + velocity.clamp(vlo, vhi) * dt;
            let [plo, phi] = self.model.pos_bound[i];
            ctrl[i] = target.clamp(plo, phi);
        }
        for _ in 0..FRAME_SKIP {
            self.data.step();
        }
        self.observe()
    }

    /// The current 59-dim observation (and it becomes the last observed robot qpos).
    fn observe(&mut self) -> Vec<f64> {
        let obs = self.observation();
        self.last_robot_qpos.copy_from_slice(&obs[..ROBOT_JOINTS]);
        obs
    }

    /// `[qpos[..9], qvel[..9], qpos[9..], qvel[9..]]`.
    pub fn observation(&self) -> Vec<f64> {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        let mut obs = Vec::with_capacity(KITCHEN_OBS_DIM);
        obs.extend_from_slice(&qpos[..ROBOT_JOINTS]);
        obs.extend_from_slice(&qvel[..ROBOT_JOINTS]);
        obs.extend_from_slice(&qpos[ROBOT_JOINTS..]);
        obs.extend_from_slice(&qvel[ROBOT_JOINTS..]);
        obs
    }

    /// Restores the state an observation describes (qpos and qvel; the solver's warm start is
    /// reset), so that the next [`KitchenEnv::step`] continues from it.
    pub fn restore_observation(&mut self, obs: &[f64]) {
        assert_eq!(obs.len(), KITCHEN_OBS_DIM, "kitchen observation width");
        let (r, o) = (ROBOT_JOINTS, NQ - ROBOT_JOINTS);
        let qpos = self.data.qpos_mut();
        qpos[..r].copy_from_slice(&obs[..r]);
        qpos[r..].copy_from_slice(&obs[2 * r..2 * r + o]);
        let qvel = self.data.qvel_mut();
        qvel[..r].copy_from_slice(&obs[r..2 * r]);
        qvel[r..].copy_from_slice(&obs[2 * r + o..]);
        self.data.qacc_warmstart_mut().fill(0.0);
        self.data.forward();
        self.last_robot_qpos.copy_from_slice(&obs[..r]);
    }

    /// Sets object joints to `values`, by their indices `idx` in the 59-dim observation (object
    /// positions only, `[18, 39)`), keeping velocities; the next step continues from there.
    /// The kitchen's chosen initial states (a task's element at its goal) are made so.
    pub fn set_object_joints(&mut self, idx: &[usize], values: &[f64]) {
        let r = ROBOT_JOINTS;
        let qpos = self.data.qpos_mut();
        for (&i, &v) in idx.iter().zip(values) {
            assert!((2 * r..2 * r + NQ - r).contains(&i), "observation index {i} is not an object position");
            qpos[i - r] = v;
        }
        self.data.qacc_warmstart_mut().fill(0.0);
        self.data.forward();
    }

    /// The model this environment steps.
    pub fn model(&self) -> &'m KitchenModel {
        self.model
    }

    /// The MuJoCo data (positions, sites, Jacobians) of the current state.
    pub fn data(&self) -> &MjData<&'m MjModel> {
        &self.data
    }

    /// The simulator state (`qpos` 30, `qvel` 29).
    pub fn state(&self) -> super::SimState {
        super::SimState { qpos: self.data.qpos().to_vec(), qvel: self.data.qvel().to_vec() }
    }

    /// Restores a state captured by [`KitchenEnv::state`] (warm start cleared).
    pub fn restore_state(&mut self, state: &super::SimState) {
        assert_eq!((state.qpos.len(), state.qvel.len()), (NQ, NV), "kitchen state widths");
        self.data.qpos_mut().copy_from_slice(&state.qpos);
        self.data.qvel_mut().copy_from_slice(&state.qvel);
        self.data.qacc_warmstart_mut().fill(0.0);
        self.data.forward();
        self.last_robot_qpos.copy_from_slice(&state.qpos[..ROBOT_JOINTS]);
    }

    /// Restores a D4RL kitchen observation's 30 joint positions (robot 9, objects 21), with
    /// velocities estimated by finite differences against the previous step's positions
    /// (`(q_t - q_{t-1}) / dt`; for the kettle's free joint the linear part so, the angular part
    /// from the quaternion change, in the body frame as MuJoCo's free joints have it), or zero
    /// velocities without a previous step. Approximate: D4RL stores no velocities.
    pub fn restore_positions(&mut self, qpos: &[f64], previous: Option<&[f64]>) {
        assert_eq!(qpos.len(), NQ, "kitchen joint positions");
        let dt = self.model.dt();
        let mut qvel = [0.0; NV];
        if let Some(prev) = previous {
            assert_eq!(prev.len(), NQ, "kitchen joint positions");
            // Every joint but the kettle (the last 7 qpos, 6 qvel) has one dof per qpos.
            for i in 0..NQ - 7 {
                qvel[i] = (qpos[i] - prev[i]) / dt;
            }
            let (p, v) = (NQ - 7, NV - 6);
            for k in 0..3 {
                qvel[v + k] = (qpos[p + k] - prev[p + k]) / dt;
            }
            let (q0, q1) = (&prev[p + 3..p + 7], &qpos[p + 3..p + 7]);
            // conj(q0) * q1 = the rotation over the step in the body frame; omega = 2 vec / dt.
            let (w0, x0, y0, z0) = (q0[0], -q0[1], -q0[2], -q0[3]);
            let (w1, x1, y1, z1) = (q1[0], q1[1], q1[2], q1[3]);
            let dw = w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1;
            let dx = w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1;
            let dy = w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1;
            let dz = w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1;
            let sign = if dw < 0.0 { -1.0 } else { 1.0 };
            for (k, d) in [dx, dy, dz].into_iter().enumerate() {
                qvel[v + 3 + k] = 2.0 * sign * d / dt;
            }
        }
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(&qvel);
        self.data.qacc_warmstart_mut().fill(0.0);
        self.data.forward();
        self.last_robot_qpos.copy_from_slice(&qpos[..ROBOT_JOINTS]);
    }
}

/// `OBS_ELEMENT_GOALS` of gymnasium-robotics 1.4.1's `kitchen_env.py`: each task's goal joint
/// positions.
pub fn task_goal(task: &str) -> Option<&'static [f64]> {
    Some(match task {
        "bottom burner" => &[-0.88, -0.01],
        "top burner" => &[-0.92, -0.01],
        "light switch" => &[-0.69, -0.05],
        "slide cabinet" => &[0.37],
        "hinge cabinet" => &[0.0, 1.45],
        "microwave" => &[-0.75],
        "kettle" => &[-0.23, 0.75, 1.62, 0.99, 0.0, 0.0, -0.06],
        _ => return None,
    })
}

/// `BONUS_THRESH`: a task is complete when its joints are this close (Euclidean) to the goal.
pub const TASK_THRESHOLD: f64 = 0.3;

/// One step of a kitchen episode, as the collector records it.
pub struct KitchenStep {
    pub obs: Vec<f64>,
    pub state: super::SimState,
    pub action: Vec<f32>,
    pub next_obs: Vec<f64>,
    pub next_state: super::SimState,
    /// Tasks completed at this step (FrankaKitchen-v1's reward).
    pub reward: f32,
    /// Every task has been completed (FrankaKitchen-v1 terminates then).
    pub terminated: bool,
}

/// Runs one episode of uniform random actions from the reset state (see [`run_episode`]),
/// with the episode's own seeded randomness.
pub fn random_episode(
    env: &mut KitchenEnv<'_>,
    tasks: &[(String, Vec<usize>)],
    steps: usize,
    rng: &mut crate::rng::Rng,
) -> Vec<KitchenStep> {
    run_episode(env, tasks, steps, |_| std::array::from_fn(|_| rng.uniform(-1.0, 1.0) as f32))
}

/// Runs one episode from the reset state, `steps` long or until every task in `tasks` (name,
/// its source-observation indices) is complete, taking each action from `policy` (which sees
/// the environment before the step). The reward follows FrankaKitchen-v1 with its defaults:
/// the number of tasks first completed at this step (a completed task is removed from the
/// remaining ones).
pub fn run_episode(
    env: &mut KitchenEnv<'_>,
    tasks: &[(String, Vec<usize>)],
    steps: usize,
    policy: impl FnMut(&KitchenEnv<'_>) -> [f32; KITCHEN_ACTION_DIM],
) -> Vec<KitchenStep> {
    run_episode_from(env, &[], tasks, steps, policy)
}

/// [`run_episode`] from the reset state with the tasks of `start` (name, observation indices)
/// at their goal states ([`KitchenEnv::set_object_joints`]).
pub fn run_episode_from(
    env: &mut KitchenEnv<'_>,
    start: &[(String, Vec<usize>)],
    tasks: &[(String, Vec<usize>)],
    steps: usize,
    mut policy: impl FnMut(&KitchenEnv<'_>) -> [f32; KITCHEN_ACTION_DIM],
) -> Vec<KitchenStep> {
    env.reset();
    for (name, idx) in start {
        env.set_object_joints(idx, task_goal(name).unwrap_or(&[]));
    }
    let mut obs = env.observation();
    let mut remaining: Vec<&(String, Vec<usize>)> = tasks.iter().collect();
    let mut out = Vec::with_capacity(steps);
    for _ in 0..steps {
        let state = env.state();
        let action = policy(env).to_vec();
        let next_obs = env.step(&action);
        let before = remaining.len();
        remaining.retain(|(name, idx)| !task_complete(name, idx, &next_obs));
        let terminated = !tasks.is_empty() && remaining.is_empty();
        out.push(KitchenStep {
            obs,
            state,
            action,
            next_obs: next_obs.clone(),
            next_state: env.state(),
            reward: (before - remaining.len()) as f32,
            terminated,
        });
        obs = next_obs;
        if terminated {
            break;
        }
    }
    out
}

/// FrankaKitchen-v1's completion test: the task's joints (`idx` in the 59-dim observation)
/// are within [`TASK_THRESHOLD`] of its goal.
pub fn task_complete(name: &str, idx: &[usize], obs: &[f64]) -> bool {
    let goal = task_goal(name).unwrap_or(&[]);
    let d2: f64 = idx.iter().zip(goal).map(|(&i, g)| (obs[i] - g).powi(2)).sum();
    d2.sqrt() < TASK_THRESHOLD
}
