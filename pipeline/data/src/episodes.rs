//! In-memory episodes and their conversion to transitions-table record batches.
//!
//! Readers of raw formats and the simulator collector produce [`Episode`]s: flat row-major
//! buffers, one row per transition. [`episodes_to_batch`] turns a run of them into one Arrow
//! batch of the canonical transitions schema without per-row work.

use arrow::array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, RecordBatch, UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, SchemaRef};
use caiac_schemas::TransitionsLayout;
use std::sync::Arc;

/// One episode of `len` transitions; vectors are row-major (`len x dim`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Episode {
    pub episode: u64,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub reward: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// Goal columns: empty when the env has no goal.
    pub achieved_goal: Vec<f32>,
    pub next_achieved_goal: Vec<f32>,
    pub desired_goal: Vec<f32>,
    /// Simulator state: empty when not recorded.
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    pub next_qpos: Vec<f64>,
    pub next_qvel: Vec<f64>,
    /// Mocap body positions (3 per body): empty when not recorded.
    pub mocap_pos: Vec<f64>,
    pub next_mocap_pos: Vec<f64>,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.reward.len()
    }
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    /// Checks every buffer's length against the layout. A mismatch is a bug in the producer,
    /// not bad input (readers validate input before building episodes).
    pub fn check_layout(&self, layout: &TransitionsLayout) -> Result<(), String> {
        let n = self.len();
        let g = layout.goal_dim.unwrap_or(0);
        let sim = layout.sim.unwrap_or(caiac_schemas::transitions::SimDims { nq: 0, nv: 0, nmocap: 0 });
        let (nq, nv, nm) = (sim.nq, sim.nv, 3 * sim.nmocap);
        let checks: [(&str, usize, usize); 15] = [
            ("obs", self.obs.len(), n * layout.obs_dim),
            ("action", self.action.len(), n * layout.action_dim),
            ("next_obs", self.next_obs.len(), n * layout.obs_dim),
            ("reward", self.reward.len(), n),
            ("terminated", self.terminated.len(), n),
            ("truncated", self.truncated.len(), n),
            ("achieved_goal", self.achieved_goal.len(), n * g),
            ("next_achieved_goal", self.next_achieved_goal.len(), n * g),
            ("desired_goal", self.desired_goal.len(), n * g),
            ("qpos", self.qpos.len(), n * nq),
            ("qvel", self.qvel.len(), n * nv),
            ("next_qpos", self.next_qpos.len(), n * nq),
            ("next_qvel", self.next_qvel.len(), n * nv),
            ("mocap_pos", self.mocap_pos.len(), n * nm),
            ("next_mocap_pos", self.next_mocap_pos.len(), n * nm),
        ];
        for (name, got, want) in checks {
            if got != want {
                return Err(format!("episode {}: `{name}` has {got} values, expected {want}", self.episode));
            }
        }
        Ok(())
    }
}

fn f32_list(values: Vec<f32>, dim: usize) -> ArrayRef {
    let item = Arc::new(Field::new("item", DataType::Float32, false));
    Arc::new(FixedSizeListArray::new(item, dim as i32, Arc::new(Float32Array::from(values)), None))
}

fn f64_list(values: Vec<f64>, dim: usize) -> ArrayRef {
    let item = Arc::new(Field::new("item", DataType::Float64, false));
    Arc::new(FixedSizeListArray::new(item, dim as i32, Arc::new(Float64Array::from(values)), None))
}

/// An episode of `len` transitions whose every value is uniform in [-1, 1] (rewards -1, truncated
/// at the end), with simulator columns when `layout` has them: inputs for benchmarks and
/// property tests, where only the layout matters.
pub fn random_episode(layout: &TransitionsLayout, episode: u64, len: usize, rng: &mut crate::rng::Rng) -> Episode {
    let mut f32s = |n: usize| (0..n).map(|_| rng.uniform(-1.0, 1.0) as f32).collect::<Vec<_>>();
    let g = layout.goal_dim.unwrap_or(0);
    let mut ep = Episode {
        episode,
        obs: f32s(len * layout.obs_dim),
        action: f32s(len * layout.action_dim),
        next_obs: f32s(len * layout.obs_dim),
        reward: vec![-1.0; len],
        terminated: vec![false; len],
        truncated: (0..len).map(|t| t + 1 == len).collect(),
        achieved_goal: f32s(len * g),
        next_achieved_goal: f32s(len * g),
        desired_goal: f32s(len * g),
        ..Default::default()
    };
    if let Some(sim) = layout.sim {
        let mut f64s = |n: usize| (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect::<Vec<_>>();
        ep.qpos = f64s(len * sim.nq);
        ep.qvel = f64s(len * sim.nv);
        ep.next_qpos = f64s(len * sim.nq);
        ep.next_qvel = f64s(len * sim.nv);
        ep.mocap_pos = f64s(len * 3 * sim.nmocap);
        ep.next_mocap_pos = f64s(len * 3 * sim.nmocap);
    }
    ep
}

/// Concatenates episodes into one batch of `schema` (which must be `layout`'s schema).
pub fn episodes_to_batch(
    layout: &TransitionsLayout,
    schema: &SchemaRef,
    episodes: &[Episode],
) -> Result<RecordBatch, String> {
    for e in episodes {
        e.check_layout(layout)?;
    }
    let rows: usize = episodes.iter().map(Episode::len).sum();
    let cat_f32 = |f: fn(&Episode) -> &Vec<f32>| -> Vec<f32> {
        let mut v = Vec::with_capacity(rows);
        for e in episodes {
            v.extend_from_slice(f(e));
        }
        v
    };
    let cat_f64 = |f: fn(&Episode) -> &Vec<f64>| -> Vec<f64> {
        let mut v = Vec::new();
        for e in episodes {
            v.extend_from_slice(f(e));
        }
        v
    };
    let cat_bool = |f: fn(&Episode) -> &Vec<bool>| -> BooleanArray {
        BooleanArray::from(episodes.iter().flat_map(|e| f(e).iter().copied()).collect::<Vec<bool>>())
    };
    let mut columns: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(episodes.iter().flat_map(|e| std::iter::repeat_n(e.episode, e.len())))),
        Arc::new(UInt32Array::from_iter_values(episodes.iter().flat_map(|e| 0..e.len() as u32))),
        f32_list(cat_f32(|e| &e.obs), layout.obs_dim),
        f32_list(cat_f32(|e| &e.action), layout.action_dim),
        f32_list(cat_f32(|e| &e.next_obs), layout.obs_dim),
        Arc::new(Float32Array::from(cat_f32(|e| &e.reward))),
        Arc::new(cat_bool(|e| &e.terminated)),
        Arc::new(cat_bool(|e| &e.truncated)),
    ];
    if let Some(g) = layout.goal_dim {
        columns.push(f32_list(cat_f32(|e| &e.achieved_goal), g));
        columns.push(f32_list(cat_f32(|e| &e.next_achieved_goal), g));
        columns.push(f32_list(cat_f32(|e| &e.desired_goal), g));
    }
    if let Some(sim) = layout.sim {
        columns.push(f64_list(cat_f64(|e| &e.qpos), sim.nq));
        columns.push(f64_list(cat_f64(|e| &e.qvel), sim.nv));
        columns.push(f64_list(cat_f64(|e| &e.next_qpos), sim.nq));
        columns.push(f64_list(cat_f64(|e| &e.next_qvel), sim.nv));
        if sim.nmocap > 0 {
            columns.push(f64_list(cat_f64(|e| &e.mocap_pos), 3 * sim.nmocap));
            columns.push(f64_list(cat_f64(|e| &e.next_mocap_pos), 3 * sim.nmocap));
        }
    }
    RecordBatch::try_new(schema.clone(), columns)
        .map_err(|e| format!("internal error building a transitions batch: {e}"))
}
