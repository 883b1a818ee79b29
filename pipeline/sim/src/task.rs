//! Which simulator task an env spec describes, checked against the scene's layout.

use super::scene::SCENE_VERSION;
use super::{SceneConfig, TaskSpec, obs_dim};
use caiac_schemas::EnvSpec;

/// An env spec that does not describe a task of our MuJoCo scene (the user's to fix).
#[derive(Debug, Clone, thiserror::Error)]
#[error("{0}")]
pub struct SpecError(pub String);

/// The simulator task an env spec describes.
pub fn task_for_spec(spec: &EnvSpec) -> Result<TaskSpec, SpecError> {
    let sim = spec.simulator.as_ref().ok_or_else(|| {
        SpecError(format!("env spec `{}` has no [simulator] table: it cannot be collected in MuJoCo", spec.name))
    })?;
    if sim.scene != "fetch_cubes" {
        return Err(SpecError(format!(
            "env spec `{}`: key `simulator.scene` is `{}`; this command runs in the `fetch_cubes` scene only (`franka_kitchen` has collect, oracle, calibrate and the exact replay)",
            spec.name, sim.scene
        )));
    }
    let version = sim.scene_version.unwrap_or(1);
    if version != SCENE_VERSION {
        return Err(SpecError(format!(
            "env spec `{}`: key `simulator.scene_version` is {version}, this caiac simulates revision {SCENE_VERSION} of the fetch_cubes scene (the fingers became a force-limited clamp on 2026-12-21); set `scene_version = {SCENE_VERSION}` in the spec's [simulator] table and collect the tables again (see schemas/envs/picklift4.toml)",
            spec.name
        )));
    }
    let n_cubes = spec.objects().count();
    let base = match sim.task.as_str() {
        "push" => TaskSpec::push(),
        "picklift" => TaskSpec::picklift(),
        other => {
            return Err(SpecError(format!(
                "env spec `{}`: key `simulator.task` is `{other}`, expected `push` or `picklift`",
                spec.name
            )));
        }
    };
    let mut task = base.with_cubes(n_cubes);
    if let Some(len) = spec.episode_length {
        task.max_steps = len;
    }
    let scene = SceneConfig::new(n_cubes);
    if sim.nq != scene.nq() || sim.nv != scene.nv() || sim.nmocap != 0 || spec.obs_dim != obs_dim(n_cubes) {
        return Err(SpecError(format!(
            "env spec `{}`: simulator.nq/nv/nmocap/obs_dim ({}, {}, {}, {}) do not match the fetch_cubes scene with {n_cubes} cubes ({}, {}, 0, {}); the scene's gripper has been a dynamic body on slide joints (no mocap body) since 2026-12-17, so a spec written for the old mocap gripper needs its `simulator` and agent `qpos`/`qvel` slices updated (see schemas/envs/push2.toml)",
            spec.name,
            sim.nq,
            sim.nv,
            sim.nmocap,
            spec.obs_dim,
            scene.nq(),
            scene.nv(),
            obs_dim(n_cubes)
        )));
    }
    Ok(task)
}
