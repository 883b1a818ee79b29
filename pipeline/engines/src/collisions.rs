//! Non-penetration of swapped objects (docs/METHOD.md section 4, "collision-free draws").
//!
//! CAIAC swaps each uncontrollable object independently; the combination can put two cubes in
//! the same place, a state no simulator produces. The swap plan therefore draws `1 + redraws`
//! donors per (base window, copy, entity) (SQL, `stages::augment::plan`), and this pass keeps, per
//! entity in spec order, the first draw whose object does not interpenetrate any other object
//! of the counterfactual window as assembled so far (earlier entities with their chosen donors,
//! later ones still the base's), at every step of the window and in its final next state. An
//! entity with no collision-free draw stays unswapped. Every pair that involves a swapped
//! object is thus checked once, against the final assignment of the other.
//!
//! Geometry: objects of the `fetch_cubes` scene are cubes of edge `2 * CUBE_HALF`; two cubes
//! whose centres are closer than the edge interpenetrate whatever their orientation (their
//! inscribed spheres overlap). Positions are the object's goal dims (its position) in `obs`
//! and `next_obs`. A swapped cube must also stay out of the base window's two finger boxes
//! (the gripper is never swapped): a cube interpenetrates a finger when its inscribed sphere
//! (radius `CUBE_HALF`) reaches into the finger's box, the box centred at the grip position
//! shifted along y by `+-(q + FINGER_HALF[1])` for finger coordinate `q` (the scene's layout,
//! read from the agent's observation: grip position, then the two finger coordinates). The
//! table is not checked: swapped positions come from real steps, where no cube is below it.
//! Specs of other scenes have no geometry here: their draws are not checked and only draw 0
//! is used.
//!
//! `train-policy` draws its counterfactual samples fresh per batch through the same
//! [`resolve`], over positions it already holds in memory ([`Positions::from_rows`]).
//!
//! The pass runs in Rust over the plan stream rather than in SQL: the test needs the positions
//! of every object of the assembled window at once, a many-way self-join over the transitions
//! that built-in SQL can express only for a fixed number of objects, and the greedy choice is
//! sequential per window.

use crate::data::columns::{fixed_size_list, primitive};
use crate::data::episode_index::EpisodeIndex;
use crate::data::table::{Manifest, TableError, read_file};
use arrow::datatypes::{Float32Type, UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use std::path::Path;

/// Donor redraws per swapped entity when a draw collides (augment's `--max-redraws` default,
/// and train-policy's fresh counterfactuals).
pub const DEFAULT_REDRAWS: u32 = 3;

/// What a collision is for one spec: the objects' position dims and the minimum distance.
#[derive(Debug, Clone)]
pub struct Geometry {
    /// Centres closer than this interpenetrate (metres).
    pub min_distance: f32,
    /// Per object entity (spec order), the 3 observation indices of its position.
    pub position: Vec<[usize; 3]>,
    /// The gripper's fingers, if the scene has them.
    pub fingers: Option<Fingers>,
}

/// Where the fingers are in an observation and how large they are.
#[derive(Debug, Clone)]
pub struct Fingers {
    /// Observation indices of the grip position (3) and the two finger coordinates (2).
    pub obs: [usize; 5],
    /// Half sizes of a finger box (metres).
    pub half: [f32; 3],
    /// Radius of the sphere inscribed in an object (metres).
    pub object_radius: f32,
}

impl Fingers {
    /// Whether an object centred at `p` reaches into either finger box; `grip` holds the grip
    /// position and the two finger coordinates.
    fn touch(&self, p: [f32; 3], grip: [f32; 5]) -> bool {
        [(1.0f32, grip[3]), (-1.0, grip[4])].into_iter().any(|(side, q)| {
            let centre = [grip[0], grip[1] + side * (q + self.half[1]), grip[2]];
            let d2: f32 = (0..3).map(|k| ((p[k] - centre[k]).abs() - self.half[k]).max(0.0).powi(2)).sum();
            d2 < self.object_radius * self.object_radius
        })
    }
}

impl Geometry {
    /// The geometry of `spec`'s scene, if known (`fetch_cubes`: cubes of edge 5 cm).
    pub fn for_spec(spec: &EnvSpec) -> Option<Geometry> {
        let scene = spec.simulator.as_ref()?.scene.as_str();
        if scene != "fetch_cubes" {
            return None;
        }
        let position = spec
            .objects()
            .map(|e| {
                let dims: Vec<usize> = spec.goal_dims_of(e).into_iter().map(|(_, o)| o).collect();
                (dims.len() == 3).then(|| [dims[0], dims[1], dims[2]])
            })
            .collect::<Option<Vec<_>>>()?;
        use crate::sim::scene::{CUBE_HALF, FINGER_HALF};
        let agent = spec.agent().obs.range();
        let fingers = (agent.len() >= 5).then(|| Fingers {
            obs: std::array::from_fn(|k| agent.start + k),
            half: FINGER_HALF.map(|h| h as f32),
            object_radius: CUBE_HALF as f32,
        });
        Some(Geometry { min_distance: (2.0 * CUBE_HALF) as f32, position, fingers })
    }
}

/// Every row's object positions in `obs` and `next_obs`, by (episode, t).
pub struct Positions {
    index: EpisodeIndex,
    n_obj: usize,
    obs: Vec<[f32; 3]>,
    next: Vec<[f32; 3]>,
    /// Grip position and finger coordinates per row (`obs`, `next_obs`), if checked.
    grip: Vec<[f32; 5]>,
    grip_next: Vec<[f32; 5]>,
}

impl Positions {
    /// Reads the position dims of every row of the transitions table (checked files). Memory:
    /// `rows x (objects x 24 + 40)` bytes.
    pub fn load(dir: &Path, manifest: &Manifest, geometry: &Geometry, obs_dim: usize) -> Result<Positions, TableError> {
        let mut p = Positions::empty(geometry);
        for path in manifest.file_paths(dir) {
            let b = read_file(&path, Some(&["episode", "t", "obs", "next_obs"]))?;
            let ep = primitive::<UInt64Type>(&b, "episode", &path)?;
            let t = primitive::<UInt32Type>(&b, "t", &path)?;
            let obs = fixed_size_list::<Float32Type>(&b, "obs", &path, Some(obs_dim))?.1.values();
            let next = fixed_size_list::<Float32Type>(&b, "next_obs", &path, Some(obs_dim))?.1.values();
            p.index.extend(ep.values(), t.values(), &path)?;
            p.push_rows(geometry, obs, next, obs_dim);
        }
        Ok(p)
    }

    /// The same from rows already in memory: `index` names the rows of `obs` and `next_obs`
    /// (row-major, `obs_dim` values per row).
    pub fn from_rows(index: EpisodeIndex, obs: &[f32], next: &[f32], geometry: &Geometry, obs_dim: usize) -> Positions {
        let mut p = Positions::empty(geometry);
        p.index = index;
        p.push_rows(geometry, obs, next, obs_dim);
        p
    }

    fn empty(geometry: &Geometry) -> Positions {
        let n_obj = geometry.position.len();
        Positions { index: EpisodeIndex::new(), n_obj, obs: vec![], next: vec![], grip: vec![], grip_next: vec![] }
    }

    fn push_rows(&mut self, geometry: &Geometry, obs: &[f32], next: &[f32], obs_dim: usize) {
        for (o, n) in obs.chunks_exact(obs_dim).zip(next.chunks_exact(obs_dim)) {
            for pos in &geometry.position {
                self.obs.push(pos.map(|d| o[d]));
                self.next.push(pos.map(|d| n[d]));
            }
            if let Some(f) = &geometry.fingers {
                self.grip.push(f.obs.map(|d| o[d]));
                self.grip_next.push(f.obs.map(|d| n[d]));
            }
        }
    }

    /// Where the window starting at (episode, t) lies: the row of step `t` and how many of
    /// the episode's steps from `t` on the rows hold (one index lookup per window; the
    /// positions of its states are then arithmetic).
    fn window(&self, episode: u64, t: u32) -> Option<(usize, usize)> {
        let span = self.index.span(episode)?;
        let t = t as usize;
        (t < span.len()).then(|| (span.start + t, span.len() - t))
    }

    /// Object `obj`'s position in state `j` of a window of length `k` (see [`Positions::window`]):
    /// `obs` of step `t + j` for `j < k`, `next_obs` of step `t + k - 1` for `j = k`.
    fn at(&self, window: Option<(usize, usize)>, k: u32, j: u32, obj: usize) -> Option<[f32; 3]> {
        let (row, held) = window?;
        let (step, states) = if j < k { (j as usize, &self.obs) } else { (k as usize - 1, &self.next) };
        (step < held).then(|| states.get((row + step) * self.n_obj + obj).copied()).flatten()
    }

    /// The grip and fingers in state `j` of the window (as [`Positions::at`]).
    fn grip_at(&self, window: Option<(usize, usize)>, k: u32, j: u32) -> Option<[f32; 5]> {
        let (row, held) = window?;
        let (step, states) = if j < k { (j as usize, &self.grip) } else { (k as usize - 1, &self.grip_next) };
        (step < held).then(|| states.get(row + step).copied()).flatten()
    }
}

/// One draw of one entity of a window: its donor window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Draw {
    pub entity: usize,
    pub donor_episode: u64,
    pub donor_t: u32,
}

/// The outcome for one window: the chosen draw per swapped entity (index into the window's
/// draws), and per entity whether a redraw was needed or it was left unswapped.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Resolved {
    pub chosen: Vec<usize>,
    pub redrawn: Vec<usize>,
    pub left: Vec<usize>,
}

/// Chooses draws for the window at (episode, t) of length `k`. `draws` are the window's plan
/// rows in (entity, draw) order.
pub fn resolve(geometry: &Geometry, positions: &Positions, episode: u64, t: u32, k: u32, draws: &[Draw]) -> Resolved {
    let n_obj = geometry.position.len();
    let min2 = geometry.min_distance * geometry.min_distance;
    // Current source of each object: None = the base window, Some(i) = draws[i].
    let mut source: Vec<Option<usize>> = vec![None; n_obj];
    let base = positions.window(episode, t);
    let donors: Vec<Option<(usize, usize)>> =
        draws.iter().map(|d| positions.window(d.donor_episode, d.donor_t)).collect();
    let pos = |source: Option<usize>, obj: usize, j: u32| -> Option<[f32; 3]> {
        positions.at(source.map_or(base, |i| donors[i]), k, j, obj)
    };
    let mut out = Resolved::default();
    let mut i = 0;
    while i < draws.len() {
        let entity = draws[i].entity;
        let end = i + draws[i..].iter().take_while(|d| d.entity == entity).count();
        let free = |cand: usize, source: &[Option<usize>]| {
            (0..=k).all(|j| {
                let Some(p) = pos(Some(cand), entity, j) else { return false };
                let clear_of_fingers = match (&geometry.fingers, positions.grip_at(base, k, j)) {
                    (Some(f), Some(grip)) => !f.touch(p, grip),
                    _ => true,
                };
                clear_of_fingers
                    && (0..n_obj).filter(|&o| o != entity).all(|o| match pos(source[o], o, j) {
                        Some(q) => (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2) >= min2,
                        None => true,
                    })
            })
        };
        match (i..end).find(|&c| free(c, &source)) {
            Some(c) => {
                source[entity] = Some(c);
                out.chosen.push(c);
                if c > i {
                    out.redrawn.push(entity);
                }
            }
            None => out.left.push(entity),
        }
        i = end;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two objects, one episode per case: positions given per row (obs and next_obs equal).
    fn positions(rows: &[(u64, [[f32; 3]; 2])]) -> Positions {
        let episodes: Vec<u64> = rows.iter().map(|r| r.0).collect();
        let ts: Vec<u32> =
            episodes.iter().enumerate().map(|(r, e)| episodes[..r].iter().filter(|x| *x == e).count() as u32).collect();
        let mut p = Positions {
            index: EpisodeIndex::from_rows(&episodes, &ts, Path::new("test")).unwrap(),
            n_obj: 2,
            obs: vec![],
            next: vec![],
            grip: vec![],
            grip_next: vec![],
        };
        for (_, pos) in rows {
            p.obs.extend_from_slice(pos);
            p.next.extend_from_slice(pos);
            // The grip far away (x = 5), fingers open 2 cm.
            p.grip.push([5.0, 0.0, 0.0, 0.02, 0.02]);
            p.grip_next.push([5.0, 0.0, 0.0, 0.02, 0.02]);
        }
        p
    }

    fn geometry() -> Geometry {
        let fingers = Fingers { obs: [0, 1, 2, 3, 4], half: [0.015, 0.005, 0.02], object_radius: 0.025 };
        Geometry { min_distance: 0.05, position: vec![[0, 1, 2], [3, 4, 5]], fingers: Some(fingers) }
    }

    #[test]
    fn a_draw_inside_a_finger_of_the_base_gripper_is_redrawn() {
        // Base episode 0: the grip at the origin, fingers open 3 cm: the left finger's box is
        // centred at y = 0.035 (faces at y = 0.03 and 0.04). Donor episode 1 puts cube1 at
        // y = 0.09 (its inscribed sphere reaches down to y = 0.065: clear); donor episode 2 at
        // y = 0.06 (reaches 0.035: inside the finger); a cube centred between the fingers
        // (y = 0, reaching 0.025) is clear of both boxes.
        let mut p = positions(&[
            (0, [[0.5, 0.5, 0.0], [0.5, -0.5, 0.0]]),
            (1, [[0.9, 0.9, 0.0], [0.0, 0.09, 0.0]]),
            (2, [[0.9, 0.9, 0.0], [0.0, 0.06, 0.0]]),
            (3, [[0.9, 0.9, 0.0], [0.0, 0.0, 0.0]]),
        ]);
        p.grip[0] = [0.0, 0.0, 0.0, 0.03, 0.03];
        p.grip_next[0] = p.grip[0];
        let g = geometry();
        let d = |e: usize, ep: u64| Draw { entity: e, donor_episode: ep, donor_t: 0 };
        let r = resolve(&g, &p, 0, 0, 1, &[d(1, 2), d(1, 1)]);
        assert_eq!((r.chosen, r.redrawn, r.left), (vec![1], vec![1], vec![]));
        let r = resolve(&g, &p, 0, 0, 1, &[d(1, 3)]);
        assert_eq!((r.chosen, r.redrawn, r.left), (vec![0], vec![], vec![]));
        let r = resolve(&g, &p, 0, 0, 1, &[d(1, 2), d(1, 2)]);
        assert_eq!((r.chosen, r.redrawn, r.left), (vec![], vec![], vec![1]));
    }

    #[test]
    fn a_colliding_draw_is_redrawn_and_one_without_a_free_donor_stays_unswapped() {
        // Base episode 0: cube0 at x=0, cube1 at x=0.3. Donor episode 1 puts cube1 at x=0.01
        // (inside cube0); donor episode 2 puts cube1 at x=0.2 (free).
        let p = positions(&[
            (0, [[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]]),
            (1, [[0.5, 0.5, 0.0], [0.01, 0.0, 0.0]]),
            (2, [[0.5, 0.5, 0.0], [0.2, 0.0, 0.0]]),
        ]);
        let g = geometry();
        let d = |e: usize, ep: u64| Draw { entity: e, donor_episode: ep, donor_t: 0 };
        let r = resolve(&g, &p, 0, 0, 1, &[d(1, 1), d(1, 2)]);
        assert_eq!((r.chosen, r.redrawn, r.left), (vec![1], vec![1], vec![]));
        // Only colliding draws: cube1 stays unswapped and is counted.
        let r = resolve(&g, &p, 0, 0, 1, &[d(1, 1), d(1, 1)]);
        assert_eq!((r.chosen, r.redrawn, r.left), (vec![], vec![], vec![1]));
        // Both swapped: cube0's donor (ep 1: x=0.5,0.5) is free of base cube1; cube1's first
        // draw (x=0.01) is now free of cube0's new position too, so no redraw is needed.
        let r = resolve(&g, &p, 0, 0, 1, &[d(0, 1), d(1, 1), d(1, 2)]);
        assert_eq!((r.chosen, r.redrawn, r.left), (vec![0, 1], vec![], vec![]));
    }
}
