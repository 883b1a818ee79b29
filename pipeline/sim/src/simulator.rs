//! What the stages that restore states need from a simulator, for every scene an env spec can
//! name (`[simulator] scene`): `fetch_cubes` (our cube scene) and `franka_kitchen` (the
//! Gymnasium-Robotics kitchen model). Restore a state, apply an action for one env step, read
//! the canonical observation.

use super::kitchen::{KITCHEN_ACTION_DIM, KitchenEnv, KitchenModel, default_assets_dir};
use super::{FetchEnv, SimState, TaskSpec, load_model, task_for_spec};
use caiac_schemas::EnvSpec;
use mujoco_rs::prelude::MjModel;

/// One environment instance of a scene.
pub trait Simulator {
    /// Sets the simulator state (and whatever the scene derives from it).
    fn restore(&mut self, state: &SimState);
    /// Applies `action` (the spec's action width) for one env step; returns the canonical
    /// observation after it.
    fn step(&mut self, action: &[f32]) -> Vec<f32>;
    /// The canonical observation of the current state.
    fn observation(&self) -> Vec<f32>;
    /// The current simulator state.
    fn state(&self) -> SimState;
}

/// A scene's model, shared by the environments of all threads.
pub enum SimModel {
    Fetch {
        model: MjModel,
        task: TaskSpec,
    },
    /// The kitchen model with the spec whose source layout maps its observation.
    Kitchen {
        model: Box<KitchenModel>,
        spec: Box<EnvSpec>,
    },
}

/// A spec's `[simulator]` that names no scene we have, or does not match it.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{0}")]
pub struct SceneError(pub String);

impl SimModel {
    /// The model of the scene `spec` names, checked against the spec's layout.
    pub fn for_spec(spec: &EnvSpec) -> Result<SimModel, SceneError> {
        let scene = spec.simulator.as_ref().map(|s| s.scene.as_str());
        if scene == Some("franka_kitchen") {
            if spec.action_dim != KITCHEN_ACTION_DIM || spec.source_obs_dim() != super::kitchen::KITCHEN_OBS_DIM {
                return Err(SceneError(format!(
                    "env spec `{}`: the franka_kitchen scene takes {KITCHEN_ACTION_DIM} actions and observes 59 dims (source layout), the spec has {} and {}",
                    spec.name,
                    spec.action_dim,
                    spec.source_obs_dim()
                )));
            }
            let model = KitchenModel::load(&default_assets_dir()).map_err(|e| SceneError(e.to_string()))?;
            return Ok(SimModel::Kitchen { model: Box::new(model), spec: Box::new(spec.clone()) });
        }
        let task = task_for_spec(spec).map_err(|e| SceneError(e.to_string()))?;
        if spec.action_dim != 4 {
            return Err(SceneError(format!(
                "env spec `{}` has action_dim {}, the fetch_cubes scene takes 4",
                spec.name, spec.action_dim
            )));
        }
        let model = load_model(task.n_cubes).map_err(|e| SceneError(e.to_string()))?;
        FetchEnv::new(&model, task).map_err(|e| SceneError(e.to_string()))?;
        Ok(SimModel::Fetch { model, task })
    }

    /// A new environment of this scene.
    pub fn env(&self) -> Box<dyn Simulator + '_> {
        match self {
            SimModel::Fetch { model, task } => Box::new(FetchEnv::new(model, *task).expect("checked in for_spec")),
            SimModel::Kitchen { model, spec } => Box::new(KitchenSim { env: KitchenEnv::new(model), spec }),
        }
    }
}

impl Simulator for FetchEnv<'_> {
    fn restore(&mut self, state: &SimState) {
        FetchEnv::restore(self, state);
    }
    fn step(&mut self, action: &[f32]) -> Vec<f32> {
        let a: [f32; 4] = std::array::from_fn(|i| action[i]);
        FetchEnv::step(self, a)
    }
    fn observation(&self) -> Vec<f32> {
        FetchEnv::observation(self)
    }
    fn state(&self) -> SimState {
        FetchEnv::state(self)
    }
}

/// The kitchen environment with the spec's mapping of its 59-dim observation onto the
/// canonical layout.
pub struct KitchenSim<'m> {
    pub env: KitchenEnv<'m>,
    spec: &'m EnvSpec,
}

impl KitchenSim<'_> {
    fn canonical(&self, obs: &[f64]) -> Vec<f32> {
        self.spec.canonical_of(&obs.iter().map(|&v| v as f32).collect::<Vec<_>>())
    }
}

impl Simulator for KitchenSim<'_> {
    fn restore(&mut self, state: &SimState) {
        self.env.restore_state(state);
    }
    fn step(&mut self, action: &[f32]) -> Vec<f32> {
        let obs = self.env.step(action);
        self.canonical(&obs)
    }
    fn observation(&self) -> Vec<f32> {
        self.canonical(&self.env.observation())
    }
    fn state(&self) -> SimState {
        self.env.state()
    }
}
