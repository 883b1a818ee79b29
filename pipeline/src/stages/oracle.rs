//! Oracle: exact ground truth of causal action influence from the simulator.
//!
//! For sampled transitions of a collected table, restore the simulator state `s_t` (`qpos`,
//! `qvel`), apply
//! `K` different actions drawn uniformly from the action box for one env step each, and for
//! every entity measure the spread of its predicted dims of `s_{t+1}` across the actions:
//! `spread_j = max over d in D_j of (max_k x_kd - min_k x_kd)`. The action influences entity
//! `j` in `s_t` when `spread_j > epsilon`. This is docs/METHOD.md section 6's exact ground truth,
//! stronger than the paper's 7 cm heuristic; CAI scores are measured against it (ROC AUC).
//!
//! The simulator is deterministic given state and action (warm-starting disabled), so an
//! entity the actions cannot reach within one step has spread 0 up to solver round-off;
//! `epsilon` (default 1e-4 in observation units, i.e. 0.1 mm) sits far above that round-off
//! and far below any contact-driven motion.
//!
//! Output: the oracle table (`episode`, `t`, `entity`, `spread`, `influenced`, `distance`), one
//! row per sampled transition and entity, sorted by (episode, t, entity in spec order).
//! `distance` is the distance in `s_t` between the agent's and the entity's positions (the
//! first three observation dims of each entity's slice: grip and cube positions in the Fetch
//! layouts): the paper's own ground truth was "gripper within 7 cm of the object" (docs/METHOD.md
//! section 6), so reports give the AUC against that too, for comparison with the paper.

use crate::data::columns::{check_finite, fixed_size_list, primitive};
use crate::data::episode_index::EpisodeIndex;
use crate::data::table::{Manifest, TableError, TableOptions, TableWriter, io_err, pq_err};
use crate::data::table::{OutputKind, check_output};
use crate::engines::cai::MAX_ACTIONS;
use crate::rng::{Rng, sample_indices};
use crate::sim::{SimModel, SimState, Simulator};
use arrow::array::{ArrayRef, AsArray, BooleanArray, Float32Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Float64Type, Int32Type, Schema, UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use caiac_schemas::transitions::{self as tcols, table_metadata};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::Arc;

/// What the oracle computes: the flags of `caiac oracle` and the `[oracle]` table of a job
/// file, with one set of defaults ([`Default`]) for both.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct OracleConfig {
    /// Collected transitions table directory (with simulator state).
    #[arg(long)]
    #[serde(skip)]
    pub data: PathBuf,
    /// Number of transitions to sample (all rows when larger than the table).
    #[arg(long, default_value_t = OracleConfig::default().sample)]
    pub sample: usize,
    /// Uniform actions applied per sampled state.
    #[arg(long, default_value_t = OracleConfig::default().actions)]
    pub actions: usize,
    /// Spread (observation units) above which an entity counts as influenced.
    #[arg(long, default_value_t = OracleConfig::default().epsilon)]
    pub epsilon: f64,
    #[arg(long, default_value_t = OracleConfig::default().seed)]
    pub seed: u64,
    /// Oracle table directory to write.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
}

impl Default for OracleConfig {
    fn default() -> Self {
        OracleConfig { data: PathBuf::new(), sample: 2000, actions: 32, epsilon: 1e-4, seed: 0, out: PathBuf::new() }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum OracleError {
    #[error("{0}")]
    Config(String),
    #[error("{0}")]
    Table(#[from] TableError),
    /// A failure of ours (a bug or a library failure), not of the input.
    #[error("internal error: {0}")]
    Internal(String),
}

crate::blame!(OracleError { user: [Config], wrapped: [Table] });

/// One sampled state.
struct Sample {
    episode: u64,
    t: u32,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}

/// The oracle table's schema.
pub fn oracle_schema(spec: &EnvSpec, source: &str, data_hash: &str) -> Arc<Schema> {
    let mut meta = table_metadata("oracle", spec, source);
    meta.insert(caiac_schemas::metadata::derived_from("transitions"), data_hash.to_string());
    Arc::new(
        Schema::new(vec![
            Field::new("episode", DataType::UInt64, false),
            Field::new("t", DataType::UInt32, false),
            Field::new("entity", DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8)), false),
            Field::new("spread", DataType::Float32, false),
            Field::new("influenced", DataType::Boolean, false),
            Field::new("distance", DataType::Float32, false),
        ])
        .with_metadata(meta),
    )
}

fn read_samples(cfg: &OracleConfig, spec: &EnvSpec) -> Result<(Manifest, Vec<Sample>), OracleError> {
    let manifest = Manifest::load_verified(&cfg.data)?;
    manifest.check_table("transitions", &cfg.data)?;
    let total = manifest.rows as usize;
    let mut rng = Rng::seed_from_u64(cfg.seed);
    let wanted = sample_indices(total, cfg.sample, &mut rng);
    let mut samples = Vec::with_capacity(wanted.len());
    let mut next = 0usize; // index into `wanted`
    let mut file_start = 0usize;
    // Every file's episode layout is checked (its `episode` and `t` columns); the state columns
    // are read only from files holding a sampled row.
    let mut index = EpisodeIndex::new();
    for f in &manifest.files {
        let file_end = file_start + f.rows as usize;
        let sampled = next < wanted.len() && wanted[next] < file_end;
        let path = cfg.data.join(&f.path);
        let file = std::fs::File::open(&path).map_err(io_err(&path))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(&path))?;
        let schema = builder.schema().clone();
        let columns: &[&str] =
            if sampled { &[tcols::EPISODE, tcols::T, tcols::QPOS, tcols::QVEL] } else { &[tcols::EPISODE, tcols::T] };
        let mut roots = Vec::new();
        for &name in columns {
            roots.push(schema.index_of(name).map_err(|_| {
                OracleError::Config(format!(
                    "{}: column `{name}` is missing; the oracle needs a table collected in the simulator (caiac collect), with qpos/qvel",
                    path.display()
                ))
            })?);
        }
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        let reader = builder.with_projection(mask).build().map_err(pq_err(&path))?;
        let mut row = file_start;
        for batch in reader {
            let batch = batch.map_err(|e| TableError::Invalid { path: path.clone(), message: e.to_string() })?;
            let ep = primitive::<UInt64Type>(&batch, tcols::EPISODE, &path)?;
            let t = primitive::<UInt32Type>(&batch, tcols::T, &path)?;
            index.extend(ep.values(), t.values(), &path)?;
            let batch_end = row + batch.num_rows();
            if sampled {
                check_finite(&batch, &path)?;
                let (qpos, _) = fixed_size_list::<Float64Type>(&batch, tcols::QPOS, &path, None)?;
                let (qvel, _) = fixed_size_list::<Float64Type>(&batch, tcols::QVEL, &path, None)?;
                while next < wanted.len() && wanted[next] < batch_end {
                    let i = wanted[next] - row;
                    samples.push(Sample {
                        episode: ep.value(i),
                        t: t.value(i),
                        qpos: qpos.value(i).as_primitive::<Float64Type>().values().to_vec(),
                        qvel: qvel.value(i).as_primitive::<Float64Type>().values().to_vec(),
                    });
                    next += 1;
                }
            }
            row = batch_end;
        }
        file_start = file_end;
    }
    if manifest.metadata.get(caiac_schemas::metadata::ENV_HASH) != Some(&spec.content_hash()) {
        return Err(OracleError::Config(format!(
            "{}: the table was written for env spec `{}` with a different content hash than spec `{}` now has; rerun collect",
            cfg.data.display(),
            manifest.metadata.get(caiac_schemas::metadata::ENV_NAME).map(String::as_str).unwrap_or("?"),
            spec.name
        )));
    }
    Ok((manifest, samples))
}

/// Spread of every entity's predicted dims across `k` uniform actions from state `s`.
/// `dims[j]` are entity `j`'s predicted observation indices.
pub fn entity_spreads(
    env: &mut dyn Simulator,
    spec: &EnvSpec,
    dims: &[Vec<usize>],
    state: &SimState,
    k: usize,
    rng: &mut Rng,
) -> Vec<f64> {
    let mut lo: Vec<Vec<f64>> = dims.iter().map(|d| vec![f64::INFINITY; d.len()]).collect();
    let mut hi: Vec<Vec<f64>> = dims.iter().map(|d| vec![f64::NEG_INFINITY; d.len()]).collect();
    for _ in 0..k {
        let action: Vec<f32> =
            (0..spec.action_dim).map(|a| rng.uniform(spec.action_low[a], spec.action_high[a]) as f32).collect();
        env.restore(state);
        let next = env.step(&action);
        for (j, d) in dims.iter().enumerate() {
            for (n, &idx) in d.iter().enumerate() {
                let v = next[idx] as f64;
                lo[j][n] = lo[j][n].min(v);
                hi[j][n] = hi[j][n].max(v);
            }
        }
    }
    (0..dims.len()).map(|j| lo[j].iter().zip(&hi[j]).map(|(l, h)| h - l).fold(0.0, f64::max)).collect()
}

/// Per entity, the distance between the agent's position and the entity's position in `obs`
/// (the first three dims of each entity's observation slice; 0 for the agent itself).
pub fn agent_distances(spec: &EnvSpec, obs: &[f32]) -> Vec<f32> {
    let pos = |e: &caiac_schemas::env::Entity| &obs[e.obs.start..e.obs.start + 3.min(e.obs.len())];
    let agent = pos(spec.agent());
    spec.entities.iter().map(|e| pos(e).iter().zip(agent).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt()).collect()
}

/// Runs the oracle and writes its table at `cfg.out`.
pub fn run(spec: &EnvSpec, cfg: &OracleConfig) -> Result<Manifest, OracleError> {
    let _lock = check_output(&cfg.out, OutputKind::Table("oracle"), &[&cfg.data])?;
    if !(2..=MAX_ACTIONS).contains(&cfg.actions) {
        return Err(OracleError::Config(format!(
            "--actions {}: expected 2 to {MAX_ACTIONS} actions per state to measure a spread",
            cfg.actions
        )));
    }
    if cfg.sample == 0 {
        return Err(OracleError::Config("--sample must be at least 1".into()));
    }
    if !(cfg.epsilon.is_finite() && cfg.epsilon > 0.0) {
        return Err(OracleError::Config(format!("--epsilon is {}, expected a positive number", cfg.epsilon)));
    }
    let model = SimModel::for_spec(spec).map_err(|e| OracleError::Config(e.to_string()))?;
    let (data, samples) = read_samples(cfg, spec)?;
    let data_hash = data.content_hash();
    let dims: Vec<Vec<usize>> = spec.entities.iter().map(|e| e.predicted_indices()).collect();
    let (spreads, distances): (Vec<Vec<f64>>, Vec<Vec<f32>>) = samples
        .par_iter()
        .map_init(
            || model.env(),
            |env, s| {
                let state = SimState { qpos: s.qpos.clone(), qvel: s.qvel.clone() };
                let mut rng = Rng::for_episode(cfg.seed ^ 0x6f72_6163_6c65, (s.episode << 24) | s.t as u64);
                env.restore(&state);
                let distances = agent_distances(spec, &env.observation());
                (entity_spreads(env.as_mut(), spec, &dims, &state, cfg.actions, &mut rng), distances)
            },
        )
        .unzip();

    let n_ent = spec.entities.len();
    let rows = samples.len() * n_ent;
    let names = StringArray::from(spec.entities.iter().map(|e| e.name.clone()).collect::<Vec<_>>());
    let keys = arrow::array::PrimitiveArray::<Int32Type>::from_iter_values((0..rows).map(|r| (r % n_ent) as i32));
    let entity: ArrayRef =
        Arc::new(arrow::array::DictionaryArray::<Int32Type>::try_new(keys, Arc::new(names)).expect("valid keys"));
    let spread: Vec<f32> = spreads.iter().flatten().map(|&s| s as f32).collect();
    let influenced = BooleanArray::from(spreads.iter().flatten().map(|&s| s > cfg.epsilon).collect::<Vec<_>>());
    let source = format!(
        "oracle:data={}:sample={}:actions={}:epsilon={}:seed={}",
        &data_hash[..16],
        cfg.sample,
        cfg.actions,
        cfg.epsilon,
        cfg.seed
    );
    let schema = oracle_schema(spec, &source, &data_hash);
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(UInt64Array::from_iter_values(samples.iter().flat_map(|s| std::iter::repeat_n(s.episode, n_ent)))),
            Arc::new(UInt32Array::from_iter_values(samples.iter().flat_map(|s| std::iter::repeat_n(s.t, n_ent)))),
            entity,
            Arc::new(Float32Array::from(spread)),
            Arc::new(influenced),
            Arc::new(Float32Array::from_iter_values(distances.into_iter().flatten())),
        ],
    )
    .map_err(|e| OracleError::Internal(e.to_string()))?;
    let mut writer = TableWriter::create(&cfg.out, "oracle", schema, TableOptions::default())?;
    writer.write_episodes(&batch)?;
    for (j, e) in spec.entities.iter().enumerate() {
        let n = spreads.iter().filter(|s| s[j] > cfg.epsilon).count();
        writer.set_stat(
            &format!("influenced_fraction.{}", e.name),
            serde_json::json!(n as f64 / samples.len().max(1) as f64),
        );
    }
    writer.set_stat("sampled_transitions", serde_json::json!(samples.len()));
    Ok(writer.finish()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_indices_are_distinct_sorted_and_seeded() {
        let a = sample_indices(1000, 50, &mut Rng::seed_from_u64(1));
        assert_eq!(a.len(), 50);
        assert!(a.windows(2).all(|w| w[0] < w[1]));
        assert!(a.iter().all(|&i| i < 1000));
        assert_eq!(a, sample_indices(1000, 50, &mut Rng::seed_from_u64(1)));
        assert_ne!(a, sample_indices(1000, 50, &mut Rng::seed_from_u64(2)));
        assert_eq!(sample_indices(5, 10, &mut Rng::seed_from_u64(1)), vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn agent_distances_use_the_first_three_dims_of_each_slice() {
        let spec = EnvSpec::builtin("push2").unwrap();
        let mut obs = vec![0.0f32; spec.obs_dim];
        obs[..3].copy_from_slice(&[1.0, 2.0, 3.0]); // grip position
        let cube0 = spec.entities[1].obs.start;
        obs[cube0..cube0 + 3].copy_from_slice(&[1.0, 2.0, 3.5]);
        obs[cube0 + 3] = 9.0; // euler angles do not count
        let cube1 = spec.entities[2].obs.start;
        obs[cube1..cube1 + 3].copy_from_slice(&[4.0, 6.0, 3.0]);
        let d = agent_distances(&spec, &obs);
        assert_eq!(d, vec![0.0, 0.5, 5.0]);
    }
}
