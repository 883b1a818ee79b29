//! Scripted policies: push expert, pick-and-lift expert and a uniform random policy.
//!
//! Policies act from the observation and desired goal only (plus their own small phase
//! memory, cleared by [`Policy::reset`]), so they can be run on restored states too. Any
//! randomness comes from the `rng` passed to [`Policy::act`], which the episode runner
//! derives from the episode seed.

use super::env::{ACTION_SCALE, AGENT_OBS_DIM, CUBE_OBS_DIM, GRIP_Z_MIN, lift_target};
use super::scene::{CUBE_HALF, FINGER_HALF, FINGER_MAX, TABLE_Z};
use crate::rng::Rng;

/// A policy mapping (observation, desired goal) to a 4-dimensional action in `[-1, 1]`.
pub trait Policy {
    /// Clear per-episode memory; call after every environment reset.
    fn reset(&mut self);
    /// Action for the current observation.
    fn act(&mut self, obs: &[f32], desired_goal: &[f32], rng: &mut Rng) -> [f32; 4];
}

/// Read-only accessors over an observation vector.
#[derive(Debug, Clone, Copy)]
pub struct ObsView<'a>(pub &'a [f32]);

impl ObsView<'_> {
    /// Grip position.
    pub fn grip(&self) -> [f64; 3] {
        [self.0[0], self.0[1], self.0[2]].map(f64::from)
    }
    /// Finger joint positions.
    pub fn fingers(&self) -> [f64; 2] {
        [self.0[3], self.0[4]].map(f64::from)
    }
    /// Number of cubes encoded in the observation.
    pub fn n_cubes(&self) -> usize {
        (self.0.len() - AGENT_OBS_DIM) / CUBE_OBS_DIM
    }
    /// Position of cube `i`.
    pub fn cube(&self, i: usize) -> [f64; 3] {
        let o = AGENT_OBS_DIM + CUBE_OBS_DIM * i;
        [self.0[o], self.0[o + 1], self.0[o + 2]].map(f64::from)
    }
    /// Yaw (rotation about world z, the third Euler angle) of cube `i`.
    pub fn cube_yaw(&self, i: usize) -> f64 {
        f64::from(self.0[AGENT_OBS_DIM + CUBE_OBS_DIM * i + 5])
    }
}

fn goal_of(goal: &[f32], i: usize) -> [f64; 3] {
    [goal[3 * i], goal[3 * i + 1], goal[3 * i + 2]].map(f64::from)
}

fn xy_dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Action moving the grip from `grip` towards `target`, at most `max_step` metres per axis.
fn move_to(grip: [f64; 3], target: [f64; 3], max_step: f64, finger: f64) -> [f32; 4] {
    let d = |k: usize| ((target[k] - grip[k]).clamp(-max_step, max_step) / ACTION_SCALE) as f32;
    [d(0), d(1), d(2), finger as f32]
}

/// Uniform random actions in `[-1, 1]^4`.
#[derive(Debug, Default, Clone)]
pub struct RandomPolicy;

impl Policy for RandomPolicy {
    fn reset(&mut self) {}
    fn act(&mut self, _obs: &[f32], _goal: &[f32], rng: &mut Rng) -> [f32; 4] {
        std::array::from_fn(|_| rng.uniform(-1.0, 1.0) as f32)
    }
}

/// Grip height at which cubes are pushed (finger pads centred on the cube).
const PUSH_Z: f64 = TABLE_Z + CUBE_HALF;
/// Grip height at which the closed fingers clear every resting cube.
const SAFE_Z: f64 = TABLE_Z + 2.0 * CUBE_HALF + FINGER_HALF[2] + 0.02;
/// Distance from the cube centre to the grip centre when the paddle touches the cube.
const PUSH_OFFSET: f64 = CUBE_HALF + FINGER_HALF[0] + 0.006;
/// Half-extents (x, y) of the closed fingers' footprint: one pad's length, two pads' thickness.
const PADS_HALF: [f64; 2] = [FINGER_HALF[0], 2.0 * FINGER_HALF[1]];
/// Gap left between the pads and the cube when the grip descends behind it.
const DESCEND_GAP: f64 = 0.006;

/// Distance behind the centre of a cube with yaw `yaw`, along the push direction `d`, at which
/// the closed fingers' footprint clears the cube by [`DESCEND_GAP`]: where the ray from the cube
/// centre along `-d` leaves the sum of the two footprints (the cube's as its world-aligned
/// bounding box). For a push along an axis this is [`PUSH_OFFSET`]; for a diagonal one it is
/// longer, and a grip descending any closer lands on the cube's corner, which stops it (it is a
/// physical body) instead of letting it push.
fn descend_offset(d: [f64; 2], yaw: f64) -> f64 {
    let cube = CUBE_HALF * (yaw.cos().abs() + yaw.sin().abs());
    let exit = |k: usize| if d[k].abs() > 1e-9 { (cube + PADS_HALF[k]) / d[k].abs() } else { f64::INFINITY };
    exit(0).min(exit(1)) + DESCEND_GAP
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PushPhase {
    /// Go to the pre-push point behind the cube (up, over, down).
    Approach,
    /// Push the cube along the cube→goal direction.
    Push,
}

/// Scripted push expert (fingers closed).
///
/// Cubes are handled in index order; a cube is done when it is within `done_tol` of its goal.
/// For the current cube it rises to a safe height, flies to a point behind the cube on the
/// goal→cube ray where the fingers clear the cube (`descend_offset`), descends to cube height
/// and pushes,
/// re-aiming every step with the
/// current cube position and slowing down near the goal. If the cube slides off the push
/// line it goes back to the approach phase.
#[derive(Debug, Clone)]
pub struct PushExpert {
    /// Distance to goal at which a cube counts as done (stricter than the success threshold).
    pub done_tol: f64,
    /// Standard deviation of Gaussian action noise (0 = deterministic).
    pub noise_std: f64,
    phase: PushPhase,
    current: Option<usize>,
}

impl Default for PushExpert {
    fn default() -> Self {
        Self { done_tol: 0.015, noise_std: 0.0, phase: PushPhase::Approach, current: None }
    }
}

impl PushExpert {
    /// Push expert with Gaussian action noise of standard deviation `noise_std`.
    pub fn with_noise(noise_std: f64) -> Self {
        Self { noise_std, ..Self::default() }
    }

    fn core(&mut self, obs: &[f32], goal: &[f32]) -> [f32; 4] {
        let o = ObsView(obs);
        let grip = o.grip();
        let n = o.n_cubes();
        // Keep working on the current cube until it is done, then take the next unfinished.
        let unfinished = |i: usize| xy_dist(o.cube(i), goal_of(goal, i)) > self.done_tol;
        let cur = match self.current {
            Some(i) if unfinished(i) => Some(i),
            _ => (0..n).filter(|&i| unfinished(i)).min_by_key(|&i| (push_conflicts(&o, goal, i, self.done_tol), i)),
        };
        if cur != self.current {
            self.phase = PushPhase::Approach;
            self.current = cur;
        }
        let Some(i) = cur else {
            // All done: back off upwards so nothing gets bumped.
            return move_to(grip, [grip[0], grip[1], SAFE_Z], ACTION_SCALE, -1.0);
        };
        let cube = o.cube(i);
        let g = goal_of(goal, i);
        let dist = xy_dist(cube, g);
        let d = [(g[0] - cube[0]) / dist, (g[1] - cube[1]) / dist];
        let back = descend_offset(d, o.cube_yaw(i));
        let behind = [cube[0] - d[0] * back, cube[1] - d[1] * back, PUSH_Z];

        // Geometry of the grip relative to the cube and push direction.
        let rel = [cube[0] - grip[0], cube[1] - grip[1]];
        let along = rel[0] * d[0] + rel[1] * d[1];
        let lateral = (rel[0] * d[1] - rel[1] * d[0]).abs();

        if self.phase == PushPhase::Push && (lateral > 0.012 || !(0.5 * PUSH_OFFSET..=back + 0.01).contains(&along)) {
            self.phase = PushPhase::Approach;
        }
        if self.phase == PushPhase::Approach {
            let xy_err = xy_dist(grip, behind);
            let low = grip[2] < PUSH_Z + 0.01;
            if xy_err < 0.006 && low {
                self.phase = PushPhase::Push;
            } else if xy_err < 0.006 {
                return move_to(grip, behind, ACTION_SCALE, -1.0);
            } else if grip[2] < SAFE_Z - 0.005 && xy_err > 0.02 {
                // Rise vertically first (only small xy motion) to avoid knocking cubes.
                let target = [grip[0], grip[1], SAFE_Z];
                return move_to(grip, target, ACTION_SCALE, -1.0);
            } else {
                let target = [behind[0], behind[1], SAFE_Z.max(GRIP_Z_MIN)];
                let target = if xy_err < 0.02 { behind } else { target };
                return move_to(grip, target, ACTION_SCALE, -1.0);
            }
        }
        // Push phase: keep the grip on the line behind the cube and advance along it.
        // Advance from the current grip position (the contact distance depends on the push
        // direction) and steer sideways back onto the cube's goal line.
        let advance = (0.5 * dist).clamp(0.006, 0.03);
        let to_line = [behind[0] - grip[0], behind[1] - grip[1]];
        let perp = to_line[0] * d[1] - to_line[1] * d[0];
        let target = [grip[0] + d[0] * advance + perp * d[1], grip[1] + d[1] * advance - perp * d[0], PUSH_Z];
        move_to(grip, target, ACTION_SCALE, -1.0)
    }
}

/// Distance from point `p` to the segment `a`–`b` in the xy plane.
fn seg_dist(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 > 0.0 { (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
    ((p[0] - a[0] - t * ab[0]).powi(2) + (p[1] - a[1] - t * ab[1]).powi(2)).sqrt()
}

/// How many other cubes pushing cube `i` next is likely to disturb, or be disturbed by:
/// cubes lying on `i`'s path (from the pre-push point to the goal) plus unfinished cubes whose
/// own future path passes over `i`'s goal. Used to order the pushes.
fn push_conflicts(o: &ObsView<'_>, goal: &[f32], i: usize, done_tol: f64) -> usize {
    const CLEARANCE: f64 = 2.0 * CUBE_HALF + 0.012;
    let (c, g) = (o.cube(i), goal_of(goal, i));
    let dist = xy_dist(c, g).max(1e-9);
    let d = [(g[0] - c[0]) / dist, (g[1] - c[1]) / dist];
    let start = [c[0] - d[0] * PUSH_OFFSET, c[1] - d[1] * PUSH_OFFSET, c[2]];
    (0..o.n_cubes())
        .filter(|&j| j != i)
        .map(|j| {
            let (cj, gj) = (o.cube(j), goal_of(goal, j));
            let on_path = seg_dist(cj, start, g) < CLEARANCE;
            let blocks_later = xy_dist(cj, gj) > done_tol && seg_dist(g, cj, gj) < CLEARANCE;
            usize::from(on_path) + usize::from(blocks_later)
        })
        .sum()
}

impl Policy for PushExpert {
    fn reset(&mut self) {
        self.phase = PushPhase::Approach;
        self.current = None;
    }

    fn act(&mut self, obs: &[f32], goal: &[f32], rng: &mut Rng) -> [f32; 4] {
        let a = self.core(obs, goal);
        add_noise(a, self.noise_std, rng)
    }
}

fn add_noise(a: [f32; 4], std: f64, rng: &mut Rng) -> [f32; 4] {
    if std <= 0.0 {
        return a;
    }
    a.map(|v| (f64::from(v) + std * rng.normal()).clamp(-1.0, 1.0) as f32)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PickPhase {
    Above,
    Descend,
    Close(u8),
    Lift,
}

/// Finger opening taken for open before descending (the command opens them fully, to
/// [`FINGER_MAX`]: 15 mm clear of each face of the cube, and the outer faces 25 mm clear of
/// the neighbouring lanes' cubes).
const PICK_OPEN_Q: f64 = FINGER_MAX - 0.004;
/// Hover height above the target cube centre before descending.
const PICK_HOVER: f64 = 0.06;

/// Scripted pick-and-lift expert for the target cube (the one the goal lifts, [`lift_target`]).
///
/// Phases: hover above the target cube with the fingers partly open, descend to cube height, close
/// for a few steps, then carry the cube to its goal and hold it there. If the cube is lost
/// (far from the grip) while lifting, it starts over.
#[derive(Debug, Clone)]
pub struct PickLiftExpert {
    /// Standard deviation of Gaussian action noise (0 = deterministic).
    pub noise_std: f64,
    /// Number of steps spent closing the fingers.
    pub close_steps: u8,
    phase: PickPhase,
}

impl Default for PickLiftExpert {
    fn default() -> Self {
        Self { noise_std: 0.0, close_steps: 3, phase: PickPhase::Above }
    }
}

impl PickLiftExpert {
    /// Pick-and-lift expert with Gaussian action noise of standard deviation `noise_std`.
    pub fn with_noise(noise_std: f64) -> Self {
        Self { noise_std, ..Self::default() }
    }

    fn core(&mut self, obs: &[f32], goal: &[f32]) -> [f32; 4] {
        let o = ObsView(obs);
        let grip = o.grip();
        let target = lift_target(goal);
        let cube = o.cube(target);
        let g = goal_of(goal, target);
        let open = 1.0;
        let hover = [cube[0], cube[1], cube[2] + PICK_HOVER];
        let grasp_z = cube[2].max(GRIP_Z_MIN);
        loop {
            match self.phase {
                PickPhase::Above => {
                    let fingers_open = o.fingers().iter().all(|&q| q > PICK_OPEN_Q);
                    if xy_dist(grip, hover) < 0.004 && (grip[2] - hover[2]).abs() < 0.01 && fingers_open {
                        self.phase = PickPhase::Descend;
                        continue;
                    }
                    // Stay high while travelling so the fingers clear the other cubes.
                    let target = if xy_dist(grip, hover) > 0.01 && grip[2] < hover[2] - 0.01 {
                        [grip[0], grip[1], hover[2]]
                    } else {
                        hover
                    };
                    return move_to(grip, target, ACTION_SCALE, open);
                }
                PickPhase::Descend => {
                    if xy_dist(grip, cube) > 0.01 {
                        self.phase = PickPhase::Above;
                        continue;
                    }
                    if (grip[2] - grasp_z).abs() < 0.003 {
                        self.phase = PickPhase::Close(0);
                        continue;
                    }
                    return move_to(grip, [cube[0], cube[1], grasp_z], ACTION_SCALE, open);
                }
                PickPhase::Close(k) => {
                    if k >= self.close_steps {
                        self.phase = PickPhase::Lift;
                        continue;
                    }
                    self.phase = PickPhase::Close(k + 1);
                    return [0.0, 0.0, 0.0, -1.0];
                }
                PickPhase::Lift => {
                    let rel = [cube[0] - grip[0], cube[1] - grip[1], cube[2] - grip[2]];
                    let off = (rel[0].powi(2) + rel[1].powi(2) + rel[2].powi(2)).sqrt();
                    if off > 0.03 {
                        self.phase = PickPhase::Above;
                        continue;
                    }
                    // Move so that the cube (not the grip) reaches the goal.
                    let target = [g[0] - rel[0], g[1] - rel[1], g[2] - rel[2]];
                    return move_to(grip, target, ACTION_SCALE, -1.0);
                }
            }
        }
    }
}

impl Policy for PickLiftExpert {
    fn reset(&mut self) {
        self.phase = PickPhase::Above;
    }

    fn act(&mut self, obs: &[f32], goal: &[f32], rng: &mut Rng) -> [f32; 4] {
        let a = self.core(obs, goal);
        add_noise(a, self.noise_std, rng)
    }
}
