//! Minari's HDF5 storage, key for key (Minari 0.5.3):
//! - `OUT/data/main_data.hdf5`: one group `episode_{i}` per episode, `i` = 0, 1, ... (real
//!   episodes first, in table order, then one episode per counterfactual window, in table order),
//!   with attributes `id` and `total_steps`, datasets `actions` (T x action_dim, float32),
//!   `rewards` (T, float64), `terminations` and `truncations` (T, bool), an empty `infos` group,
//!   and `observations`: a dataset (T+1 x obs) for specs without goals, else a group with
//!   `observation`, `achieved_goal` and `desired_goal` (float64), where the goals are themselves
//!   groups of per-task datasets when the spec declares `source.goal_groups`.
//! - `OUT/data/metadata.json`: `dataset_id`, `total_episodes`, `total_steps`, `data_format`,
//!   `observation_space` and `action_space` (Gymnasium spaces serialized as Minari does),
//!   `minari_version`, and a `caiac` object naming the job's tables and the spec.
//!
//! Each episode's provenance is in its group's attributes: `caiac_kind` (`real` /
//! `counterfactual`) and `caiac_episode` (the table's episode id; for a counterfactual, its base
//! episode), and for counterfactuals `caiac_t` (the base window's first step), `caiac_window`,
//! `caiac_copy`, `caiac_swapped_entities` (comma-separated) and `caiac_donor_episode` /
//! `caiac_donor_t` (per swapped entity, at the window's first step). The whole file is built in
//! memory (8 bytes per value plus about 12 kB of HDF5 metadata per episode; `--max-windows`
//! bounds the counterfactual episodes) and moved into place whole.

use super::{EpisodeArrays, Export, ExportError, Written};
use crate::data::table::{OutputKind, io_err, move_into_place};
use caiac_schemas::EnvSpec;
use hdf5_pure::{AttrValue, EnumTypeBuilder, FileBuilder, GroupBuilder, make_i8_type};

/// Minari version whose storage layout the exports write (and the tests read back with).
pub const MINARI_VERSION: &str = "0.5.3";

/// Writes the export as a Minari HDF5 dataset.
pub(crate) fn write(export: &Export) -> Result<Written, ExportError> {
    let config = export.config;
    let mut file = FileBuilder::new();
    let bools = EnumTypeBuilder::with_base(make_i8_type())
        .value("FALSE", 0)
        .value("TRUE", 1)
        .build()
        .map_err(|e| super::write_error(config, e))?;
    let mut written = Written::default();
    for i in 0..export.episodes.len() {
        let arrays = export.arrays(i)?;
        let group = episode_group(&mut file, export, i as u64, &arrays, &bools);
        file.add_group(group.finish());
        written.count(arrays.kind, arrays.steps);
    }
    let bytes = file.finish().map_err(|e| super::write_error(config, e))?;
    written.bytes = bytes.len() as u64;
    let metadata = dataset_metadata(export, &written, "hdf5");
    let staging = crate::data::output::Staging::dir(&config.out)?;
    let data = staging.as_path().join("data");
    std::fs::create_dir_all(&data).map_err(io_err(&data))?;
    let h5 = data.join("main_data.hdf5");
    std::fs::write(&h5, &bytes).map_err(io_err(&h5))?;
    let meta = data.join("metadata.json");
    std::fs::write(&meta, serde_json::to_string_pretty(&metadata).expect("metadata serializes"))
        .map_err(io_err(&meta))?;
    move_into_place(staging.as_path(), &config.out, OutputKind::MinariExport)?;
    staging.keep();
    Ok(written)
}

/// One `episode_{id}` group.
fn episode_group(
    file: &mut FileBuilder,
    export: &Export,
    id: u64,
    ep: &EpisodeArrays,
    bools: &hdf5_pure::Datatype,
) -> GroupBuilder {
    let spec = export.spec;
    let (t, width) = (ep.steps, export.obs_width());
    let mut group = file.create_group(&format!("episode_{id}"));
    group.set_attr("id", AttrValue::I64(id as i64));
    group.set_attr("total_steps", AttrValue::I64(t as i64));
    group.set_attr("caiac_kind", AttrValue::VarLenString(ep.kind.to_string()));
    group.set_attr("caiac_episode", AttrValue::I64(ep.provenance.episode as i64));
    if let Some(w) = &ep.provenance.window {
        group.set_attr("caiac_t", AttrValue::I64(i64::from(w.t)));
        group.set_attr("caiac_window", AttrValue::I64(w.window as i64));
        group.set_attr("caiac_copy", AttrValue::I64(i64::from(w.copy)));
        group.set_attr("caiac_swapped_entities", AttrValue::VarLenString(w.swapped_entities.join(",")));
        if !w.donor_episode.is_empty() {
            group.set_attr(
                "caiac_donor_episode",
                AttrValue::I64Array(w.donor_episode.iter().map(|&v| v as i64).collect()),
            );
            group.set_attr("caiac_donor_t", AttrValue::I64Array(w.donor_t.iter().map(|&v| i64::from(v)).collect()));
        }
    }
    group.create_dataset("actions").with_f32_data(&ep.actions).with_shape(&[t as u64, spec.action_dim as u64]);
    let wide = |v: &[f32]| -> Vec<f64> { v.iter().map(|&x| f64::from(x)).collect() };
    group.create_dataset("rewards").with_f64_data(&wide(&ep.rewards));
    let flags = |a: &[bool]| -> Vec<u8> { a.iter().map(|&f| u8::from(f)).collect() };
    group.create_dataset("terminations").with_enum_u8_data(bools.clone(), &flags(&ep.terminated));
    group.create_dataset("truncations").with_enum_u8_data(bools.clone(), &flags(&ep.truncated));
    let infos = group.create_group("infos");
    group.add_group(infos.finish());

    let shape = |n: usize| [(t + 1) as u64, n as u64];
    let observation = wide(&ep.observation);
    if spec.goal.is_none() {
        group.create_dataset("observations").with_f64_data(&observation).with_shape(&shape(width));
        return group;
    }
    let g = spec.goal_dim();
    let key = export.source.map_or("observation", |s| s.observation_key.as_str());
    let mut o = group.create_group("observations");
    o.create_dataset(key).with_f64_data(&observation).with_shape(&shape(width));
    let goal_groups = spec.source.as_ref().map(|s| s.goal_groups.as_slice()).unwrap_or_default();
    for (name, values) in [("achieved_goal", wide(&ep.achieved_goal)), ("desired_goal", wide(&ep.desired_goal))] {
        if goal_groups.is_empty() {
            o.create_dataset(name).with_f64_data(&values).with_shape(&shape(g));
            continue;
        }
        let mut sub = o.create_group(name);
        let mut at = 0;
        for task in goal_groups {
            let part: Vec<f64> =
                values.chunks_exact(g).flat_map(|row| row[at..at + task.dim].iter().copied()).collect();
            sub.create_dataset(&task.name).with_f64_data(&part).with_shape(&shape(task.dim));
            at += task.dim;
        }
        o.add_group(sub.finish());
    }
    group.add_group(o.finish());
    group
}

/// `data/metadata.json` of a Minari export in `data_format` storage: the dataset as Minari
/// describes it, and a `caiac` object naming the job's tables and the spec.
pub(crate) fn dataset_metadata(export: &Export, written: &Written, data_format: &str) -> serde_json::Value {
    serde_json::json!({
        "dataset_id": export.dataset_id,
        "total_episodes": export.episodes.len(),
        "total_steps": written.total_steps,
        "data_format": data_format,
        "observation_space": observation_space(export.spec, export.obs_width()),
        "action_space": action_space(export.spec),
        "minari_version": MINARI_VERSION,
        "dataset_size": (written.bytes as f64 / 1e6 * 100.0).round() / 100.0,
        "algorithm_name": "caiac",
        "description": export.description(written),
        "caiac": export.caiac_metadata(written),
    })
}

/// The action space: a float32 `Box` with the spec's bounds.
pub(crate) fn action_space(spec: &EnvSpec) -> String {
    box_space("float32", spec.action_dim, Some((&spec.action_low, &spec.action_high)))
}

/// A Gymnasium `Box` space serialized as Minari writes it (`minari.serialization`): JSON with
/// `-Infinity` / `Infinity` bounds, which Python's `json` reads.
pub(crate) fn box_space(dtype: &str, dim: usize, bounds: Option<(&[f64], &[f64])>) -> String {
    let list = |v: &mut dyn Iterator<Item = String>| v.collect::<Vec<_>>().join(", ");
    let (low, high) = match bounds {
        Some((lo, hi)) => {
            (list(&mut lo.iter().map(|x| format!("{x:?}"))), list(&mut hi.iter().map(|x| format!("{x:?}"))))
        }
        None => {
            (list(&mut (0..dim).map(|_| "-Infinity".to_string())), list(&mut (0..dim).map(|_| "Infinity".to_string())))
        }
    };
    format!("{{\"type\": \"Box\", \"dtype\": \"{dtype}\", \"shape\": [{dim}], \"low\": [{low}], \"high\": [{high}]}}")
}

/// The observation space: a `Box`, or for goal specs a `Dict` of `observation`, `achieved_goal`
/// and `desired_goal` (each goal a `Dict` of per-task boxes when the spec has goal groups).
pub(crate) fn observation_space(spec: &EnvSpec, obs_width: usize) -> String {
    let obs = box_space("float64", obs_width, None);
    if spec.goal.is_none() {
        return obs;
    }
    let groups = spec.source.as_ref().map(|s| s.goal_groups.as_slice()).unwrap_or_default();
    let goal = if groups.is_empty() {
        box_space("float64", spec.goal_dim(), None)
    } else {
        let mut tasks: Vec<&caiac_schemas::GoalGroup> = groups.iter().collect();
        tasks.sort_by(|a, b| a.name.cmp(&b.name));
        let subspaces: Vec<String> = tasks
            .iter()
            .map(|t| format!("{}: {}", serde_json::Value::String(t.name.clone()), box_space("float64", t.dim, None)))
            .collect();
        format!("{{\"type\": \"Dict\", \"subspaces\": {{{}}}}}", subspaces.join(", "))
    };
    let key = spec.source.as_ref().map_or("observation", |s| s.observation_key.as_str());
    let mut parts = [("achieved_goal", goal.clone()), ("desired_goal", goal), (key, obs)];
    parts.sort_by(|a, b| a.0.cmp(b.0));
    let subspaces: Vec<String> =
        parts.iter().map(|(k, v)| format!("{}: {v}", serde_json::Value::String(k.to_string()))).collect();
    format!("{{\"type\": \"Dict\", \"subspaces\": {{{}}}}}", subspaces.join(", "))
}
