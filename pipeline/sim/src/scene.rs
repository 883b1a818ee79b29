//! MJCF generation for the `fetch_cubes` scene.
//!
//! The scene is a table whose top surface is at [`TABLE_Z`], `N` free 5 cm cubes and a
//! Fetch-like parallel gripper. The gripper is a dynamic body `grip` on three slide joints
//! (world x, y, z), each driven by a stiff, critically damped position actuator: the
//! "equivalently stiff actuated slide joints" way of driving an end effector the way
//! Gymnasium-Robotics Fetch does with its mocap weld, but with the grip's position and velocity
//! in `qpos`/`qvel`. It carries two finger bodies (`finger_l`, `finger_r`), each on a slide joint
//! along the world y axis and driven by a position actuator. The grip and the fingers are
//! gravity-compensated (`gravcomp="1"`, a passive force of the model, like a real arm's
//! gravity compensation), so a lifted cube's weight is the only load the z actuator carries.
//!
//! # Layout guarantees
//!
//! Bodies are declared in the order `grip` (with its two fingers), `cube0`, `cube1`, ...,
//! so the generalized coordinates are laid out as:
//!
//! | range                      | content                                   |
//! |----------------------------|-------------------------------------------|
//! | `qpos[0..3]`               | grip slide joints: the grip's world position (x, y, z), metres |
//! | `qpos[3..5]`               | finger slide joints (left, right), metres |
//! | `qpos[5+7i .. 5+7i+7]`     | cube `i` free joint: pos (3), quat wxyz (4) |
//! | `qvel[0..3]`               | grip linear velocity (world)              |
//! | `qvel[3..5]`               | finger slide velocities                   |
//! | `qvel[5+6i .. 5+6i+6]`     | cube `i`: linear vel (world), angular vel (body frame) |
//!
//! so `nq = 5 + 7N` and `nv = 5 + 6N` (checked by the environment at construction), and the
//! actuators (`ctrl`) are grip x, y, z, then finger left, right. The grip body sits at the home
//! height with `grip_z`'s `ref` at that height, so every grip joint's `qpos` is the grip's world
//! coordinate. The grip actuators' force is limited to [`GRIP_FORCE_MAX`], as a real arm's is.
//!
//! Finger coordinate `q` is the distance of the finger's inner face from the gripper's
//! centre plane (`y = grip.y`): `q = 0` is fully closed, [`FINGER_MAX`] fully open.
//!
//! The fingers are a near-binary clamp, as the reference's Fetch gripper: stiff position
//! actuators ([`FINGER_KP`]) whose force is limited to [`FINGER_FORCE_MAX`], so any target
//! inside a cube squeezes it with the full limited force, and the environment maps the finger
//! command to the target so that every command at or below 0 closes fully
//! (`FetchEnv::step`).
//!
//! The finger pads have friction (`friction="1 0.005 0.0001"`, `condim="4"`: sliding and
//! torsional): a pinched cube is carried by the contact forces MuJoCo computes between it and the
//! pads, nothing else. No code writes external forces into the simulation.

use std::fmt::Write as _;

/// Height (world z, metres) of the table's top surface.
pub const TABLE_Z: f64 = 0.4;
/// Half-height of the rim around the table's edge (0.5 m from the centre, far outside the
/// grip's reach): a cube flung by a fast random push stays on the table instead of falling
/// into the void below it, which made rare transitions with metre-sized jumps.
pub const RIM_HALF: f64 = 0.1;
/// Half the edge length of every cube (metres).
pub const CUBE_HALF: f64 = 0.025;
/// Revision of the scene's physics, written as `simulator.scene_version` in the env specs of
/// this scene: 2 since the fingers became a clamp (stiff, force-limited actuators). Tables
/// collected under another revision carry another spec hash and are refused.
pub const SCENE_VERSION: u32 = 2;
/// Mass of every cube (kg).
pub const CUBE_MASS: f64 = 0.1;
/// Half-extent of the sampling workspace for cubes and goals, around the table centre (0, 0).
pub const WORKSPACE_HALF: f64 = 0.15;
/// Physics timestep (s).
pub const TIMESTEP: f64 = 0.002;
/// Physics steps per environment step.
pub const N_SUBSTEPS: usize = 20;
/// Duration of one environment step (s).
pub const ENV_DT: f64 = TIMESTEP * N_SUBSTEPS as f64;
/// Fully open finger coordinate (metres between a finger's inner face and the centre plane).
pub const FINGER_MAX: f64 = 0.04;
/// Finger pad half-sizes (x, y, z) in metres. The y half-size is the half-thickness.
pub const FINGER_HALF: [f64; 3] = [0.015, 0.005, 0.02];
/// Position-actuator stiffness of each finger (N/m): a closed target pressed into a 5 cm cube
/// asks `FINGER_KP * CUBE_HALF` = 75 N per pad, far above [`FINGER_FORCE_MAX`], so the squeeze is
/// the force limit unless the target lies within 3 mm of the cube's face.
pub const FINGER_KP: f64 = 3000.0;
/// Largest force of each finger actuator (N): 10 N per pad, which pad friction 1 turns into
/// 20 N of grip against the cube's 1 N weight (and the few newtons the grip's accelerations add).
pub const FINGER_FORCE_MAX: f64 = 10.0;
/// Damping of each finger joint (N s/m): about critical for the finger's mass at
/// [`FINGER_KP`]; with the force limit the fingers close at up to 0.5 m/s (fully in 2 env steps).
pub const FINGER_DAMPING: f64 = 20.0;
/// Mass of the grip body without its fingers (kg).
pub const GRIP_MASS: f64 = 0.5;
/// Mass of each finger (kg).
pub const FINGER_MASS: f64 = 0.05;
/// Position-actuator stiffness of each grip axis (N/m): a lifted cube's weight (1 N) moves the
/// grip by 0.05 mm.
pub const GRIP_KP: f64 = 20000.0;
/// Damping of each grip axis's actuator (N s/m): critical damping `2 sqrt(kp m)` for the moving
/// mass (grip and fingers, 0.6 kg), so the grip follows its target without overshoot.
pub const GRIP_KV: f64 = 220.0;
/// Largest force each grip actuator exerts (N), as a real arm's is limited: a grip blocked by
/// a cube presses on it with at most this, instead of the spring's `GRIP_KP` times the setpoint
/// error (1000 N for a full 5 cm step), which launched cubes.
pub const GRIP_FORCE_MAX: f64 = 50.0;

/// Largest supported number of cubes.
pub const MAX_CUBES: usize = 8;

/// Parameters of a generated scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SceneConfig {
    /// Number of cubes in the scene (the tasks use 2 or 4; `1..=MAX_CUBES` are accepted).
    pub n_cubes: usize,
}

impl SceneConfig {
    /// Scene with `n_cubes` cubes.
    pub fn new(n_cubes: usize) -> Self {
        Self { n_cubes }
    }

    /// Number of position coordinates `nq = 5 + 7N`.
    pub fn nq(&self) -> usize {
        5 + 7 * self.n_cubes
    }

    /// Number of velocity coordinates `nv = 5 + 6N`.
    pub fn nv(&self) -> usize {
        5 + 6 * self.n_cubes
    }

    /// The MJCF document for this configuration (see [`scene_xml`]).
    pub fn xml(&self) -> String {
        scene_xml(self.n_cubes)
    }
}

/// Body name of cube `i`.
pub fn cube_body_name(i: usize) -> String {
    format!("cube{i}")
}

/// Generate the MJCF XML of the `fetch_cubes` scene with `n_cubes` cubes.
///
/// Cubes are created at placeholder positions; the environment sets their poses on reset.
///
/// # Panics
/// If `n_cubes` is 0 or larger than [`MAX_CUBES`].
pub fn scene_xml(n_cubes: usize) -> String {
    assert!((1..=MAX_CUBES).contains(&n_cubes), "n_cubes must be in 1..={MAX_CUBES}, got {n_cubes}");
    let [fx, fy, fz] = FINGER_HALF;
    let table_half_z = TABLE_Z / 2.0;
    let rim_z = TABLE_Z + RIM_HALF;
    let mut xml = String::with_capacity(4096);
    // `write!` into a String cannot fail; results are ignored deliberately via `let _`.
    let _ = write!(
        xml,
        r#"<mujoco model="fetch_cubes_{n_cubes}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="pyramidal" iterations="50" ls_iterations="20">
    <flag warmstart="disable"/>
  </option>
  <size memory="4M"/>
  <default>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.8 0.8 0.8 1" contype="0" conaffinity="0"/>
    <geom name="table" type="box" pos="0 0 {table_half_z}" size="0.5 0.5 {table_half_z}" friction="1 0.005 0.0001" rgba="0.6 0.45 0.3 1"/>
    <geom name="rim_px" type="box" pos="0.52 0 {rim_z}" size="0.02 0.54 {RIM_HALF}" rgba="0.6 0.45 0.3 0.2"/>
    <geom name="rim_nx" type="box" pos="-0.52 0 {rim_z}" size="0.02 0.54 {RIM_HALF}" rgba="0.6 0.45 0.3 0.2"/>
    <geom name="rim_py" type="box" pos="0 0.52 {rim_z}" size="0.5 0.02 {RIM_HALF}" rgba="0.6 0.45 0.3 0.2"/>
    <geom name="rim_ny" type="box" pos="0 -0.52 {rim_z}" size="0.5 0.02 {RIM_HALF}" rgba="0.6 0.45 0.3 0.2"/>
    <body name="grip" pos="0 0 {grip_z}" gravcomp="1">
      <joint name="grip_x" type="slide" axis="1 0 0"/>
      <joint name="grip_y" type="slide" axis="0 1 0"/>
      <joint name="grip_z" type="slide" axis="0 0 1" ref="{grip_z}"/>
      <inertial pos="0 0 0" mass="{GRIP_MASS}" diaginertia="0.001 0.001 0.001"/>
      <geom name="palm" type="box" size="0.02 0.06 0.005" pos="0 0 {palm_z}" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 0.5"/>
      <body name="finger_l" gravcomp="1">
        <joint name="finger_l" type="slide" axis="0 1 0" range="0 {FINGER_MAX}" damping="{FINGER_DAMPING}" armature="0.001"/>
        <geom name="finger_l" type="box" size="{fx} {fy} {fz}" pos="0 {fy} 0" mass="{FINGER_MASS}" condim="4" friction="1 0.005 0.0001" rgba="0.2 0.2 0.8 1"/>
      </body>
      <body name="finger_r" gravcomp="1">
        <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {FINGER_MAX}" damping="{FINGER_DAMPING}" armature="0.001"/>
        <geom name="finger_r" type="box" size="{fx} {fy} {fz}" pos="0 -{fy} 0" mass="{FINGER_MASS}" condim="4" friction="1 0.005 0.0001" rgba="0.2 0.2 0.8 1"/>
      </body>
    </body>
"#,
        grip_z = TABLE_Z + 0.1,
        palm_z = fz + 0.01,
    );
    for i in 0..n_cubes {
        let x = -0.3 + 0.08 * i as f64;
        let _ = write!(
            xml,
            r#"    <body name="{name}" pos="{x} 0.3 {z}">
      <freejoint name="{name}"/>
      <geom name="{name}" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="{CUBE_MASS}" friction="1 0.005 0.0001" rgba="{rgba}"/>
    </body>
"#,
            name = cube_body_name(i),
            z = TABLE_Z + CUBE_HALF,
            rgba = if i == 0 { "0.9 0.1 0.1 1" } else { "0.1 0.7 0.2 1" },
        );
    }
    let _ = write!(
        xml,
        r#"  </worldbody>
  <contact>
    <exclude body1="finger_l" body2="finger_r"/>
  </contact>
  <actuator>
    <position name="grip_x" joint="grip_x" kp="{GRIP_KP}" kv="{GRIP_KV}" forcerange="-{GRIP_FORCE_MAX} {GRIP_FORCE_MAX}"/>
    <position name="grip_y" joint="grip_y" kp="{GRIP_KP}" kv="{GRIP_KV}" forcerange="-{GRIP_FORCE_MAX} {GRIP_FORCE_MAX}"/>
    <position name="grip_z" joint="grip_z" kp="{GRIP_KP}" kv="{GRIP_KV}" forcerange="-{GRIP_FORCE_MAX} {GRIP_FORCE_MAX}"/>
    <position name="finger_l" joint="finger_l" kp="{FINGER_KP}" ctrlrange="0 {FINGER_MAX}" forcerange="-{FINGER_FORCE_MAX} {FINGER_FORCE_MAX}"/>
    <position name="finger_r" joint="finger_r" kp="{FINGER_KP}" ctrlrange="0 {FINGER_MAX}" forcerange="-{FINGER_FORCE_MAX} {FINGER_FORCE_MAX}"/>
  </actuator>
</mujoco>
"#
    );
    xml
}
