//! Exact replay feasibility of every counterfactual window (docs/METHOD.md section 5, "Exact
//! replay"; beyond the paper): each window is restored in the simulator at its first state,
//! its actions are applied, and per entity the largest distance between the simulated and the
//! counterfactual positions over the window becomes the columns `entity_replay_error` (one
//! value per entity of the spec, in spec order) and `replay_error` (their maximum) of the
//! counterfactuals table. With `--max-replay-error M`, windows above M are not written.

use super::AugmentError;
use crate::data::columns::fixed_size_list;
use crate::sim::{self, SimModel, SimState};
use arrow::array::{Array, FixedSizeListArray, Float32Array, RecordBatch};
use arrow::datatypes::{DataType, Field, Float32Type, Float64Type};
use caiac_schemas::EnvSpec;
use caiac_schemas::transitions as tcols;
use rayon::prelude::*;
use std::path::Path;
use std::sync::Arc;

pub const REPLAY_ERROR: &str = "replay_error";
pub const ENTITY_REPLAY_ERROR: &str = "entity_replay_error";

/// The two replay columns' fields.
pub fn fields(n_entities: usize) -> [Field; 2] {
    [
        Field::new(REPLAY_ERROR, DataType::Float32, false),
        Field::new(
            ENTITY_REPLAY_ERROR,
            DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), n_entities as i32),
            false,
        ),
    ]
}

/// The simulator a table's windows are replayed in.
pub struct Replayer {
    model: SimModel,
    dims: Vec<Vec<usize>>,
}

impl Replayer {
    /// The replayer for a spec with a simulator.
    pub fn for_spec(spec: &EnvSpec) -> Result<Self, AugmentError> {
        let model = SimModel::for_spec(spec).map_err(|e| AugmentError::Config(e.to_string()))?;
        Ok(Replayer { model, dims: sim::entity_dims(spec) })
    }

    pub fn entities(&self) -> usize {
        self.dims.len()
    }

    /// Per window of `k` consecutive rows of `batch` (a counterfactuals chunk with simulator
    /// state, spliced from base file `path`), its replay error per entity:
    /// `out[w * entities + e]`.
    pub fn errors(&self, batch: &RecordBatch, k: usize, path: &Path) -> Result<Vec<f32>, AugmentError> {
        let list = |name: &str| fixed_size_list::<Float64Type>(batch, name, path, None);
        let ((q, qpos), (v, qvel)) = (list(tcols::QPOS)?, list(tcols::QVEL)?);
        let (qpos, nq, qvel, nv) = (qpos.values(), q.value_length() as usize, qvel.values(), v.value_length() as usize);
        let (a, action) = fixed_size_list::<Float32Type>(batch, tcols::ACTION, path, None)?;
        let (o, next_obs) = fixed_size_list::<Float32Type>(batch, tcols::NEXT_OBS, path, None)?;
        let (action, ad, next_obs, od) =
            (action.values(), a.value_length() as usize, next_obs.values(), o.value_length() as usize);
        let windows = batch.num_rows() / k;
        let per_window: Vec<Vec<f32>> = (0..windows)
            .into_par_iter()
            .map_init(
                || self.model.env(),
                |env, w| {
                    let r0 = w * k;
                    let start = SimState {
                        qpos: qpos[r0 * nq..(r0 + 1) * nq].to_vec(),
                        qvel: qvel[r0 * nv..(r0 + 1) * nv].to_vec(),
                    };
                    let actions: Vec<&[f32]> = (r0..r0 + k).map(|r| &action[r * ad..(r + 1) * ad]).collect();
                    let next: Vec<&[f32]> = (r0..r0 + k).map(|r| &next_obs[r * od..(r + 1) * od]).collect();
                    sim::replay_error(env.as_mut(), &start, &actions, &next, &self.dims)
                },
            )
            .collect();
        Ok(per_window.concat())
    }
}

/// The replay columns for rows `keep` (window indices into `errors`, each repeated for its `k`
/// rows).
pub fn columns(errors: &[f32], entities: usize, keep: &[usize], k: usize) -> [Arc<dyn Array>; 2] {
    let mut max = Vec::with_capacity(keep.len() * k);
    let mut per = Vec::with_capacity(keep.len() * k * entities);
    for &w in keep {
        let e = &errors[w * entities..(w + 1) * entities];
        let m = e.iter().copied().fold(0f32, f32::max);
        for _ in 0..k {
            max.push(m);
            per.extend_from_slice(e);
        }
    }
    let item = Arc::new(Field::new("item", DataType::Float32, false));
    [
        Arc::new(Float32Array::from(max)),
        Arc::new(FixedSizeListArray::new(item, entities as i32, Arc::new(Float32Array::from(per)), None)),
    ]
}
