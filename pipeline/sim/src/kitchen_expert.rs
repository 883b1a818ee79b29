//! Scripted controllers for the Franka-Kitchen model: they open the microwave, slide the
//! cabinet open, flip the light switch and carry the kettle to the top burner
//! (docs/METHOD.md section 10, "Kitchen experts").
//!
//! The arm is driven in task space: every step the controller picks a target point for the
//! `end_effector` site and turns the site's error into joint velocities with damped least
//! squares on the site's 6-dim Jacobian (position and the reset orientation, held),
//! `qdot = J^T (J J^T + lambda^2 I)^-1 [kp (x* - x); kr e_R]`, plus a null-space pull towards
//! the reset posture, `(I - J^+ J) k_null (q_init - q)`, which keeps the shoulder off its limit
//! when the hand reaches low and far. The environment's action is a joint velocity / 2 rad/s
//! (`kitchen.rs`), so the action is `qdot / 2` clipped to [-1, 1]; the fingers get +1 (open) or
//! -1 (close).
//!
//! Each task is a short phase machine over one site of the model (module constants give the
//! offsets): approach a point in front of the handle, move onto it, close the fingers if the
//! task grasps, operate (move the handle along the direction its joint moves it, the joint's
//! column of the site Jacobian, until the joint is near its goal; for the kettle, lift it by
//! the handle and carry it over the goal), release and back off, then return the arm to the
//! reset posture in joint space before the next task. A grasped handle that slips (the hand
//! drifts more than 7 cm from it) is grasped again from in front, up to three times. Every
//! phase has a step budget, so a failed grasp moves on instead of stalling the episode.
//! Burners and the hinge cabinet have no script.

use super::env::SimError;
use super::kitchen::{INIT_QPOS, KITCHEN_ACTION_DIM, KitchenEnv, task_goal};
use mujoco_rs::prelude::*;

const ARM: usize = 7;
/// Task-space gains: position (1/s), orientation (1/s), the speed cap (m/s), damping, and the
/// null-space gain towards the reset posture.
const KP: f64 = 8.0;
const KR: f64 = 4.0;
const MAX_SPEED: f64 = 0.6;
const DAMPING: f64 = 0.05;
const K_NULL: f64 = 0.3;
/// Joint-space gain (per rad of error) and cap of the action while returning home.
const K_HOME: f64 = 0.8;
const HOME_MAX: f64 = 0.5;
/// How far ahead of the handle the operate phase aims, along the handle's direction of motion.
const LEAD: f64 = 0.06;
/// A grasped handle has slipped when the hand is this far from it while operating (m); the
/// script then backs off in front of the handle and grasps again, at most [`MAX_REGRASPS`]
/// times per task.
const SLIP: f64 = 0.07;
const MAX_REGRASPS: usize = 3;

/// A task the controllers can do, by its FrankaKitchen-v1 name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KitchenTask {
    Microwave,
    SlideCabinet,
    LightSwitch,
    Kettle,
}

/// The offsets, site and joint of one task's script.
struct Script {
    /// The site the hand goes to.
    site: &'static str,
    /// The joint the task moves (none for the kettle, a free body).
    joint: Option<&'static str>,
    /// Approach point, relative to the site (world frame, m).
    approach: [f64; 3],
    /// Contact point, relative to the site.
    contact: [f64; 3],
    /// Close the fingers on the handle before operating.
    grasp: bool,
}

impl KitchenTask {
    /// The four scripted tasks, in FrankaKitchen-v1's order of `complete-v2`.
    pub const ALL: [KitchenTask; 4] =
        [KitchenTask::Microwave, KitchenTask::Kettle, KitchenTask::LightSwitch, KitchenTask::SlideCabinet];

    /// The task of a FrankaKitchen-v1 task name, if it has a script.
    pub fn from_name(name: &str) -> Option<KitchenTask> {
        KitchenTask::ALL.into_iter().find(|t| t.name() == name)
    }

    /// The FrankaKitchen-v1 task name.
    pub fn name(self) -> &'static str {
        match self {
            KitchenTask::Microwave => "microwave",
            KitchenTask::SlideCabinet => "slide cabinet",
            KitchenTask::LightSwitch => "light switch",
            KitchenTask::Kettle => "kettle",
        }
    }

    fn script(self) -> Script {
        match self {
            // The hand closes on the handle and pulls it round the hinge.
            KitchenTask::Microwave => Script {
                site: "microhandle_site",
                joint: Some("microwave"),
                approach: [0.0, -0.12, 0.0],
                contact: [0.0, 0.0, 0.0],
                grasp: true,
            },
            // The open hand pushes the handle's left side to the right.
            KitchenTask::SlideCabinet => Script {
                site: "slide_site",
                joint: Some("slide_cabinet"),
                approach: [-0.1, -0.1, 0.0],
                contact: [-0.04, 0.0, 0.0],
                grasp: false,
            },
            // The open hand pushes the switch lever from its right, slightly above its site.
            KitchenTask::LightSwitch => Script {
                site: "light_site",
                joint: Some("light_switch"),
                approach: [0.08, -0.1, 0.03],
                contact: [0.03, 0.0, 0.03],
                grasp: false,
            },
            // The hand closes on the top of the handle, lifts and carries the kettle.
            KitchenTask::Kettle => Script {
                site: "kettle_site",
                joint: None,
                approach: [0.0, -0.12, 0.0],
                contact: [0.0, 0.0, -0.03],
                grasp: true,
            },
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Approach,
    Contact,
    Grasp,
    Operate,
    /// A joint task whose grasp slipped: back in front of the handle, then contact again.
    Regrasp,
    /// Kettle only: lower it onto the burner.
    Lower,
    Release,
    Home,
}

/// Step budget of each phase (env steps) before the script moves on.
fn budget(phase: Phase) -> usize {
    match phase {
        Phase::Approach => 40,
        Phase::Contact => 20,
        Phase::Grasp => 5,
        Phase::Operate => 80,
        Phase::Regrasp => 20,
        Phase::Lower => 15,
        Phase::Release => 12,
        Phase::Home => 30,
    }
}

/// Model ids of one task's script.
struct Bound {
    task: KitchenTask,
    script: Script,
    site: usize,
    /// qpos address and dof address of the task's joint.
    joint: Option<(usize, usize)>,
    /// The task's goal joint positions (FrankaKitchen-v1's).
    goal: &'static [f64],
}

/// Runs a sequence of tasks with the controllers above (module docs).
pub struct KitchenExpert {
    tasks: Vec<Bound>,
    end_effector: usize,
    kettle_qpos: usize,
    nv: usize,
    current: usize,
    phase: Phase,
    steps_in_phase: usize,
    regrasps: usize,
    /// The end effector's orientation at reset (row-major 3x3), held throughout.
    orientation: [f64; 9],
}

impl KitchenExpert {
    /// A controller that does `order`'s tasks one after the other in `env`, holding the
    /// hand's current orientation (create it after a reset).
    pub fn new(env: &KitchenEnv<'_>, order: &[KitchenTask]) -> Result<KitchenExpert, SimError> {
        let mj = env.model().mj();
        let id = |ty: MjtObjBase, name: &str| {
            mj.name_to_id(ty, name).ok_or_else(|| SimError::Layout(format!("kitchen model: missing {ty:?} '{name}'")))
        };
        let (qposadr, dofadr) = (mj.jnt_qposadr(), mj.jnt_dofadr());
        let mut tasks = Vec::with_capacity(order.len());
        for &task in order {
            let script = task.script();
            let site = id(MjtObjBase::mjOBJ_SITE, script.site)?;
            let joint = match script.joint {
                Some(name) => {
                    let j = id(MjtObjBase::mjOBJ_JOINT, name)?;
                    Some((qposadr[j] as usize, dofadr[j] as usize))
                }
                None => None,
            };
            let goal = task_goal(task.name()).expect("scripted tasks are FrankaKitchen-v1 tasks");
            tasks.push(Bound { task, script, site, joint, goal });
        }
        let kettle = id(MjtObjBase::mjOBJ_JOINT, "kettle")?;
        let mut orientation = [0.0; 9];
        let end_effector = id(MjtObjBase::mjOBJ_SITE, "end_effector")?;
        orientation.copy_from_slice(&env.data().site_xmat()[end_effector]);
        Ok(KitchenExpert {
            tasks,
            end_effector,
            kettle_qpos: qposadr[kettle] as usize,
            nv: mj.nv() as usize,
            current: 0,
            phase: Phase::Approach,
            steps_in_phase: 0,
            regrasps: 0,
            orientation,
        })
    }

    /// The task being worked on, or `None` once all are done.
    pub fn current_task(&self) -> Option<KitchenTask> {
        self.tasks.get(self.current).map(|b| b.task)
    }

    fn next_phase(&mut self, phase: Phase) {
        self.phase = phase;
        self.steps_in_phase = 0;
    }

    /// The action for the environment's current state (9 values in [-1, 1]).
    pub fn act(&mut self, env: &KitchenEnv<'_>) -> [f32; KITCHEN_ACTION_DIM] {
        let data = env.data();
        let qpos = data.qpos();
        let ee = data.site_xpos()[self.end_effector];
        let Some(bound) = self.tasks.get(self.current) else {
            // Every task is done: hold the hand where it is.
            return self.reach(env, ee, 1.0);
        };
        self.steps_in_phase += 1;
        let out_of_budget = self.steps_in_phase > budget(self.phase);
        let site = data.site_xpos()[bound.site];
        let (approach, contact) = (add(site, bound.script.approach), add(site, bound.script.contact));
        let (grasp, joint, goal) = (bound.script.grasp, bound.joint, bound.goal);
        let open = 1.0;
        let fingers = if grasp { -1.0 } else { open };
        match self.phase {
            Phase::Approach => {
                if dist(approach, ee) < 0.03 || out_of_budget {
                    self.next_phase(Phase::Contact);
                }
                self.reach(env, approach, open)
            }
            Phase::Contact => {
                if dist(contact, ee) < 0.02 || out_of_budget {
                    self.next_phase(if grasp { Phase::Grasp } else { Phase::Operate });
                }
                self.reach(env, contact, open)
            }
            Phase::Grasp => {
                if out_of_budget {
                    self.next_phase(Phase::Operate);
                }
                self.reach(env, contact, -1.0)
            }
            Phase::Operate => {
                let (target, reached) = match joint {
                    // Along the handle's direction of motion, towards the joint's goal.
                    Some((qadr, dof)) => {
                        let q = qpos[qadr];
                        let direction = scale(self.site_direction(env, bound.site, dof), (goal[0] - q).signum());
                        let slipped = grasp && self.steps_in_phase > 3 && dist(contact, ee) > SLIP;
                        if slipped && self.regrasps < MAX_REGRASPS && (goal[0] - q).abs() >= 0.05 {
                            self.regrasps += 1;
                            self.next_phase(Phase::Regrasp);
                            return self.reach(env, add(contact, scale(direction, 0.1)), open);
                        }
                        (add(contact, scale(direction, LEAD)), (goal[0] - q).abs() < 0.05)
                    }
                    // The kettle: lift it 8 cm above its resting height, carry it over the goal.
                    None => {
                        let body = &qpos[self.kettle_qpos..self.kettle_qpos + 3];
                        let to_goal = [goal[0] - body[0], goal[1] - body[1], 0.0];
                        let n = norm(to_goal);
                        let carry = if n > 1e-9 { scale(to_goal, n.min(0.08) / n) } else { [0.0; 3] };
                        let lift = if body[2] < goal[2] + 0.04 { 0.08 } else { 0.0 };
                        (add(add(contact, carry), [0.0, 0.0, lift]), n < 0.02)
                    }
                };
                if reached || out_of_budget {
                    self.next_phase(if reached && joint.is_none() { Phase::Lower } else { Phase::Release });
                }
                self.reach(env, target, fingers)
            }
            Phase::Regrasp => {
                // In front of the handle along its direction of motion, fingers open.
                let (qadr, dof) = joint.expect("only joint tasks regrasp");
                let direction = scale(self.site_direction(env, bound.site, dof), (goal[0] - qpos[qadr]).signum());
                let target = add(contact, scale(direction, 0.1));
                if dist(target, ee) < 0.03 || out_of_budget {
                    self.next_phase(Phase::Contact);
                }
                self.reach(env, target, open)
            }
            Phase::Lower => {
                let goal_z = goal[2];
                if qpos[self.kettle_qpos + 2] < goal_z + 0.01 || out_of_budget {
                    self.next_phase(Phase::Release);
                }
                self.reach(env, add(contact, [0.0, 0.0, -0.1]), -1.0)
            }
            Phase::Release => {
                // Open in place, then back off towards the robot and up.
                let target = if self.steps_in_phase > 3 { add(ee, [0.0, -0.1, 0.05]) } else { ee };
                if out_of_budget {
                    self.next_phase(Phase::Home);
                }
                self.reach(env, target, open)
            }
            Phase::Home => {
                let error = (0..ARM).map(|i| (INIT_QPOS[i] - qpos[i]).abs()).fold(0.0, f64::max);
                if error < 0.05 || out_of_budget {
                    self.current += 1;
                    self.regrasps = 0;
                    self.next_phase(Phase::Approach);
                }
                let mut action = [open as f32; KITCHEN_ACTION_DIM];
                for (i, a) in action.iter_mut().enumerate().take(ARM) {
                    *a = ((INIT_QPOS[i] - qpos[i]) * K_HOME).clamp(-HOME_MAX, HOME_MAX) as f32;
                }
                action
            }
        }
    }

    /// The unit direction in which `site` moves when dof `dof` increases.
    fn site_direction(&self, env: &KitchenEnv<'_>, site: usize, dof: usize) -> [f64; 3] {
        let (jacp, _) = env.data().jac_site(true, false, site);
        let c = [jacp[dof], jacp[self.nv + dof], jacp[2 * self.nv + dof]];
        let n = norm(c);
        if n > 1e-12 { scale(c, 1.0 / n) } else { [0.0; 3] }
    }

    /// Damped-least-squares step of the arm towards `target`, reset orientation held, with the
    /// null-space pull to the reset posture (module docs).
    fn reach(&self, env: &KitchenEnv<'_>, target: [f64; 3], fingers: f64) -> [f32; KITCHEN_ACTION_DIM] {
        let data = env.data();
        let (ee, r) = (data.site_xpos()[self.end_effector], data.site_xmat()[self.end_effector]);
        // Task-space velocity: kp (x* - x), capped; kr e_R with e_R = 1/2 sum_i r_i x r*_i
        // over the columns of the current and goal rotation matrices.
        let mut v = scale(sub(target, ee), KP);
        let speed = norm(v);
        if speed > MAX_SPEED {
            v = scale(v, MAX_SPEED / speed);
        }
        let col = |m: &[f64; 9], i: usize| [m[i], m[3 + i], m[6 + i]];
        let mut e_r = [0.0; 3];
        for i in 0..3 {
            e_r = add(e_r, scale(cross(col(&r, i), col(&self.orientation, i)), 0.5));
        }
        let x: [f64; 6] = [v[0], v[1], v[2], KR * e_r[0], KR * e_r[1], KR * e_r[2]];
        // J (6 x 7): the arm's columns of the site Jacobian.
        let (jacp, jacr) = data.jac_site(true, true, self.end_effector);
        let j: [[f64; ARM]; 6] = std::array::from_fn(|row| {
            let (src, r) = if row < 3 { (&jacp, row) } else { (&jacr, row - 3) };
            std::array::from_fn(|c| src[r * self.nv + c])
        });
        // A = J J^T + lambda^2 I; J^+ = J^T A^-1.
        let a: [[f64; 6]; 6] = std::array::from_fn(|p| {
            std::array::from_fn(|q| {
                (0..ARM).map(|c| j[p][c] * j[q][c]).sum::<f64>() + if p == q { DAMPING * DAMPING } else { 0.0 }
            })
        });
        let a_inv = invert_spd(a);
        let pinv: [[f64; 6]; ARM] =
            std::array::from_fn(|c| std::array::from_fn(|q| (0..6).map(|p| j[p][c] * a_inv[p][q]).sum()));
        let qpos = data.qpos();
        let posture: [f64; ARM] = std::array::from_fn(|c| K_NULL * (INIT_QPOS[c] - qpos[c]));
        // J^+ J posture, for the null-space projection (I - J^+ J) posture.
        let j_posture: [f64; 6] = std::array::from_fn(|p| (0..ARM).map(|c| j[p][c] * posture[c]).sum());
        let mut action = [fingers as f32; KITCHEN_ACTION_DIM];
        for c in 0..ARM {
            let task: f64 = (0..6).map(|p| pinv[c][p] * x[p]).sum();
            let projected: f64 = (0..6).map(|p| pinv[c][p] * j_posture[p]).sum();
            let qdot = task + posture[c] - projected;
            action[c] = (qdot / 2.0).clamp(-1.0, 1.0) as f32;
        }
        action
    }
}

/// The inverse of a symmetric positive-definite 6x6 matrix by Cholesky factorization
/// (`J J^T + lambda^2 I` is positive definite for lambda > 0). Indexed loops: the textbook
/// recurrences read best with their indices.
#[allow(clippy::needless_range_loop)]
fn invert_spd(a: [[f64; 6]; 6]) -> [[f64; 6]; 6] {
    let mut l = [[0.0; 6]; 6];
    for i in 0..6 {
        for k in 0..=i {
            let s: f64 = (0..k).map(|m| l[i][m] * l[k][m]).sum();
            l[i][k] = if i == k { (a[i][i] - s).max(1e-12).sqrt() } else { (a[i][k] - s) / l[k][k] };
        }
    }
    let mut inv = [[0.0; 6]; 6];
    for col in 0..6 {
        // Solve L y = e_col, then L^T x = y.
        let mut y = [0.0; 6];
        for i in 0..6 {
            let s: f64 = (0..i).map(|m| l[i][m] * y[m]).sum();
            y[i] = ((i == col) as u8 as f64 - s) / l[i][i];
        }
        for i in (0..6).rev() {
            let s: f64 = (i + 1..6).map(|m| l[m][i] * inv[m][col]).sum();
            inv[i][col] = (y[i] - s) / l[i][i];
        }
    }
    inv
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn norm(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}
fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm(sub(a, b))
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn spd_inverse_is_an_inverse() {
        let mut a = [[0.0; 6]; 6];
        for (i, row) in a.iter_mut().enumerate() {
            for (k, v) in row.iter_mut().enumerate() {
                *v = if i == k { 4.0 + i as f64 } else { 1.0 / (1.0 + (i + k) as f64) };
            }
        }
        let inv = invert_spd(a);
        for i in 0..6 {
            for k in 0..6 {
                let p: f64 = (0..6).map(|m| a[i][m] * inv[m][k]).sum();
                assert!((p - (i == k) as u8 as f64).abs() < 1e-12, "({i},{k}) = {p}");
            }
        }
    }

    #[test]
    fn task_names_round_trip() {
        for t in KitchenTask::ALL {
            assert_eq!(KitchenTask::from_name(t.name()), Some(t));
            assert!(task_goal(t.name()).is_some());
        }
        assert_eq!(KitchenTask::from_name("hinge cabinet"), None);
    }
}
