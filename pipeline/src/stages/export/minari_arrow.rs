//! Minari's Arrow storage (minari 0.5.3's `ArrowStorage`, `data_format = "arrow"`), file for
//! file as minari writes it:
//! - `OUT/data/{i}/part-0.arrow` per episode, `i` = 0, 1, ... (real episodes first, in table
//!   order, then one episode per counterfactual window): an Arrow IPC file with one record batch
//!   of T+1 rows, the columns `observations` (`fixed_size_list<float64>[obs]`, or for goal specs
//!   a struct of `observation`, `achieved_goal` and `desired_goal`, the goals structs of
//!   per-task lists when the spec declares `source.goal_groups`), `actions`
//!   (`fixed_size_list<float32>[action_dim]`), `rewards` (float64), `terminations` and
//!   `truncations` (bool); the last row of every column but `observations` is padding (zeros,
//!   `false`), as minari pads them. There is no `episode_id` column: minari's
//!   `write_dataset(partitioning=["episode_id"])` stores it as the directory name.
//! - `OUT/data/{i}/metadata.json`: `id`, `total_steps`, and the episode's provenance under
//!   `caiac` (`kind` real or counterfactual, `episode` the table's episode id or a
//!   counterfactual's base episode, and for counterfactuals `window`, `t`, `copy`,
//!   `swapped_entities`, `donor_episode`, `donor_t`), which minari's
//!   `storage.get_episode_metadata` returns.
//! - `OUT/data/metadata.json`: as the HDF5 export's, with `data_format` `arrow`.
//!
//! Files are written one episode at a time into the staging directory and moved into place
//! whole ([`ListedOutput`]).

use super::{EpisodeArrays, Export, ExportError, ListedOutput, Written};
use arrow::array::{ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, RecordBatch, StructArray};
use arrow::datatypes::{DataType, Field, Schema};
use std::sync::Arc;

/// Writes the export as a Minari dataset in Arrow storage.
pub(crate) fn write(export: &Export) -> Result<Written, ExportError> {
    let mut out = ListedOutput::create(export.config)?;
    let mut written = Written::default();
    for i in 0..export.episodes.len() {
        let arrays = export.arrays(i)?;
        let batch = episode_batch(export, &arrays).map_err(|e| write_err(export, i, &e))?;
        out.write(&format!("data/{i}/part-0.arrow"), &ipc_file(&batch).map_err(|e| write_err(export, i, &e))?)?;
        let metadata = serde_json::json!({
            "id": i,
            "total_steps": arrays.steps,
            "caiac": provenance(&arrays),
        });
        out.write_json(&format!("data/{i}/metadata.json"), &metadata)?;
        written.count(arrays.kind, arrays.steps);
    }
    written.bytes = out.bytes();
    let metadata = super::minari::dataset_metadata(export, &written, "arrow");
    out.write_json("data/metadata.json", &metadata)?;
    out.finish(export.config)?;
    Ok(written)
}

fn write_err(export: &Export, episode: usize, e: &arrow::error::ArrowError) -> ExportError {
    ExportError::Write {
        path: export.config.out.join("data").join(episode.to_string()).join("part-0.arrow"),
        message: e.to_string(),
    }
}

/// The episode's provenance, as its `metadata.json` records it under `caiac`.
fn provenance(ep: &EpisodeArrays) -> serde_json::Value {
    let mut p = serde_json::json!({ "kind": ep.kind, "episode": ep.provenance.episode });
    if let Some(w) = &ep.provenance.window {
        p["window"] = w.window.into();
        p["t"] = w.t.into();
        p["copy"] = w.copy.into();
        p["swapped_entities"] = w.swapped_entities.clone().into();
        p["donor_episode"] = w.donor_episode.clone().into();
        p["donor_t"] = w.donor_t.clone().into();
    }
    p
}

/// An Arrow IPC file holding `batch`.
fn ipc_file(batch: &RecordBatch) -> Result<Vec<u8>, arrow::error::ArrowError> {
    let mut writer = arrow_ipc::writer::FileWriter::try_new(Vec::new(), &batch.schema())?;
    writer.write(batch)?;
    writer.finish()?;
    writer.into_inner()
}

/// `rows` x `width` values as a `fixed_size_list<float64>[width]` column (fields nullable and
/// the item named `item`, as pyarrow makes them).
fn f64_list(values: &[f32], width: usize) -> Result<ArrayRef, arrow::error::ArrowError> {
    let wide = Float64Array::from(values.iter().map(|&x| f64::from(x)).collect::<Vec<f64>>());
    let item = Arc::new(Field::new("item", DataType::Float64, true));
    Ok(Arc::new(FixedSizeListArray::try_new(item, width as i32, Arc::new(wide), None)?))
}

/// A struct column of the named columns.
fn struct_of(parts: Vec<(&str, ArrayRef)>) -> Result<ArrayRef, arrow::error::ArrowError> {
    let fields: Vec<Field> = parts.iter().map(|(n, a)| Field::new(*n, a.data_type().clone(), true)).collect();
    let arrays = parts.into_iter().map(|(_, a)| a).collect();
    Ok(Arc::new(StructArray::try_new(fields.into(), arrays, None)?))
}

/// The episode's record batch: T+1 rows, the per-step columns padded by one row.
fn episode_batch(export: &Export, ep: &EpisodeArrays) -> Result<RecordBatch, arrow::error::ArrowError> {
    let spec = export.spec;
    let ad = spec.action_dim;
    let mut actions = ep.actions.clone();
    actions.resize((ep.steps + 1) * ad, 0.0);
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    let actions = FixedSizeListArray::try_new(item, ad as i32, Arc::new(Float32Array::from(actions)), None)?;
    let rewards = Float64Array::from(ep.rewards.iter().map(|&r| f64::from(r)).chain([0.0]).collect::<Vec<f64>>());
    let flags = |f: &[bool]| BooleanArray::from(f.iter().copied().chain([false]).collect::<Vec<bool>>());
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("observations", observations(export, ep)?),
        ("actions", Arc::new(actions)),
        ("rewards", Arc::new(rewards)),
        ("terminations", Arc::new(flags(&ep.terminated))),
        ("truncations", Arc::new(flags(&ep.truncated))),
    ];
    let fields: Vec<Field> = columns.iter().map(|(n, a)| Field::new(*n, a.data_type().clone(), true)).collect();
    RecordBatch::try_new(Arc::new(Schema::new(fields)), columns.into_iter().map(|(_, a)| a).collect())
}

/// The `observations` column: the observation vectors, or for goal specs the dict of the
/// observation vector (under the spec's `source.observation_key`) and the goals, each goal a
/// struct of per-task lists when the spec declares goal groups (as the HDF5 export's groups).
fn observations(export: &Export, ep: &EpisodeArrays) -> Result<ArrayRef, arrow::error::ArrowError> {
    let spec = export.spec;
    let observation = f64_list(&ep.observation, export.obs_width())?;
    if spec.goal.is_none() {
        return Ok(observation);
    }
    let g = spec.goal_dim();
    let key = export.source.map_or("observation", |s| s.observation_key.as_str());
    let goal_groups = spec.source.as_ref().map(|s| s.goal_groups.as_slice()).unwrap_or_default();
    let goal = |values: &[f32]| -> Result<ArrayRef, arrow::error::ArrowError> {
        if goal_groups.is_empty() {
            return f64_list(values, g);
        }
        let mut tasks = Vec::with_capacity(goal_groups.len());
        let mut at = 0;
        for task in goal_groups {
            let part: Vec<f32> =
                values.chunks_exact(g).flat_map(|row| row[at..at + task.dim].iter().copied()).collect();
            tasks.push((task.name.as_str(), f64_list(&part, task.dim)?));
            at += task.dim;
        }
        struct_of(tasks)
    };
    struct_of(vec![
        (key, observation),
        ("achieved_goal", goal(&ep.achieved_goal)?),
        ("desired_goal", goal(&ep.desired_goal)?),
    ])
}
