//! Score: causal action influence per transition and entity into the influence table.
//!
//! For every transition's state `s` (docs/METHOD.md section 3):
//! - step 1: draw K actions uniformly from the action box, seeded by `(seed, episode, t)`, so a
//!   state's score does not depend on how the work is partitioned;
//! - step 2: run the world model on `(s, a_k)`. The first layer splits into a state part, computed
//!   once per state, and an action part: `W1 [s; a] + b = (W_s s + b) + W_a a`;
//! - steps 3-6: compute `C_j(s)` per entity with the fused estimator in [`crate::engines::cai`]. On the CPU,
//!   batches of states run in parallel, one worker per core, each doing its batch's forward
//!   passes and estimator single-threaded ([`score_many`]);
//! - step 7: smooth each entity's scores over time within each episode (width `w` from the spec);
//! - step 8: `controlled = smoothed > theta`.
//!
//! Partitions: the influence table has one shard per input file (`part-NNNNN.parquet`, same
//! name as the input file; episodes never span files, so smoothing never needs a neighbour
//! file). `--partition i/n` scores the i-th of n contiguous ranges of input files, so several
//! processes can share the work. Shards are staged in the hidden sibling `.NAME.partial`, each
//! written atomically with a sidecar `part-NNNNN.json` fingerprint (input file hash, model
//! card hash, K, seed, precision, theta); a shard whose fingerprint matches is skipped, so
//! reruns resume. Whichever run finds every shard present and matching writes the manifest
//! (with the fingerprints, so the finished table needs no sidecars) and moves the table into
//! place, replacing the previous one whole.
//!
//! `--scorer mask` scores with an entity transformer's attention instead (docs/METHOD.md
//! section 12, the CoDA baselines): the row's `cai` is the mask entry `M[action, j]` of the
//! transition's own action, smoothed and thresholded as above (CoDA-action), and a `component`
//! column holds the entity's weakly connected component of the mask binarized at the CoDA
//! threshold (CoDA's plan reads it). The table records `caiac.influence.scorer = mask`.

use crate::data::columns::{finite_f32_list, primitive};
use crate::data::episode_index::EpisodeIndex;
use crate::data::influence::{Theta, Threshold, influence_batch, influence_schema};
use crate::data::influence::{mask_influence_batch, mask_influence_schema};
use crate::data::partition::{parse_partition, partition_range};
use crate::data::table::{MANIFEST, Manifest, ManifestFile, TableError, io_err, pq_err, sha256_file};
use crate::data::table::{OutputKind, check_output, move_into_place, sibling};
use crate::engines::cai::{self, MAX_ACTIONS};
use crate::engines::scoring::{Precision, ScoringNet, score_many};
use crate::engines::transformer::{self, EntityTransformer, MaskThresholds, TransformerCard};
use crate::engines::world_model::{self as model, ModelCard, ModelError};
use arrow::array::{AsArray, RecordBatch};
use arrow::datatypes::{Schema, UInt32Type, UInt64Type};
use caiac_schemas::EnvSpec;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tch::Device;
/// What to score and how: the flags of `caiac score` and the `[score]` table of a job file,
/// with one set of defaults ([`Default`]) for both.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct ScoreConfig {
    /// Model directory written by train-model.
    #[arg(long = "model")]
    #[serde(skip)]
    pub model_dir: PathBuf,
    /// Transitions table directory.
    #[arg(long)]
    #[serde(skip)]
    pub data: PathBuf,
    /// Influence table directory to write.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    /// Uniform actions per state (K; docs/METHOD.md section 3: 64).
    #[arg(long, default_value_t = ScoreConfig::default().actions)]
    pub actions: usize,
    /// States per forward batch (rows = states x K).
    #[arg(long, default_value_t = ScoreConfig::default().batch_states)]
    pub batch_states: usize,
    #[arg(long, default_value_t = ScoreConfig::default().seed)]
    pub seed: u64,
    /// Score only partition i of n (0-based), e.g. 0/4; other processes can score the rest.
    #[arg(long, value_parser = parse_partition)]
    #[serde(skip)]
    pub partition: Option<(usize, usize)>,
    /// f32, bf16x3 or bf16: the hidden layers' GEMMs (docs/BENCHMARKS.md has speed and AUC).
    /// bf16x3 matches f32's AUC; bf16 is fastest but shifts CAI, so calibrate its threshold
    /// on bf16 scores.
    #[arg(long, default_value_t = ScoreConfig::default().precision)]
    pub precision: Precision,
    /// cpu or cuda.
    #[arg(long, value_parser = model::parse_device, default_value = "cpu")]
    #[serde(skip, default = "model::cpu")]
    pub device: Device,
    #[arg(skip = true)]
    #[serde(skip)]
    pub progress: bool,
    /// CAI threshold theta for `controlled`: `spec` (the env spec's, the paper's value),
    /// `oracle` (calibrated against the simulator oracle; in a job file only, where the
    /// calibrate stage runs first) or a number (e.g. the theta `caiac calibrate` printed).
    #[arg(long, default_value_t = ScoreConfig::default().threshold)]
    pub threshold: Threshold,
    /// The calibrated theta, for `threshold = oracle` (set by the job runner).
    #[arg(skip)]
    #[serde(skip)]
    pub calibrated: Option<f64>,
    /// `cai` (the Gaussian model's causal action influence) or `mask` (a transformer's
    /// attention mask: the CoDA and CoDA-action baselines; `--threshold spec` then takes the
    /// reference's CoDA-action threshold for the task).
    #[arg(long, value_enum, default_value_t = Scorer::Cai)]
    #[serde(skip_serializing_if = "Scorer::is_cai")]
    pub scorer: Scorer,
    /// With `--scorer mask`: CoDA's binarization of the mask for the `component` column
    /// (default: the reference's for the task: pick&lift 0.15, push 0.2, kitchen 0.3).
    #[arg(long)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub component_threshold: Option<f64>,
}

/// What an influence table's `cai` column scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Scorer {
    /// Causal action influence of the Gaussian world model (docs/METHOD.md section 3).
    #[default]
    Cai,
    /// The attention mask of the entity transformer (docs/METHOD.md section 12).
    Mask,
}

impl Scorer {
    fn is_cai(&self) -> bool {
        *self == Scorer::Cai
    }
}

impl Default for ScoreConfig {
    fn default() -> Self {
        ScoreConfig {
            model_dir: PathBuf::new(),
            data: PathBuf::new(),
            out: PathBuf::new(),
            actions: 64,
            batch_states: 256,
            seed: 0,
            partition: None,
            precision: Precision::F32,
            device: Device::Cpu,
            progress: false,
            threshold: Threshold::Spec,
            calibrated: None,
            scorer: Scorer::Cai,
            component_threshold: None,
        }
    }
}

impl ScoreConfig {
    /// The theta this run applies. For the mask scorer, `spec` means the reference's
    /// CoDA-action threshold (the env spec's theta is a CAI value), and `oracle` is refused:
    /// calibration scores with the Gaussian model.
    pub fn theta(&self, spec: &EnvSpec) -> Result<Theta, ScoreError> {
        match (self.scorer, self.threshold) {
            (Scorer::Mask, Threshold::Spec) => Ok(Theta {
                value: MaskThresholds::reference(spec).coda_action,
                source: crate::data::influence::ThetaSource::Reference,
            }),
            (Scorer::Mask, Threshold::Oracle) => Err(ScoreError::Config(
                "--scorer mask with --threshold oracle: calibration scores with the Gaussian model; pass `spec` (the reference's threshold) or a number".into(),
            )),
            _ => Theta::resolve(self.threshold, spec, self.calibrated).map_err(ScoreError::Config),
        }
    }

    /// CoDA's binarization threshold (mask scorer only).
    pub fn component_threshold(&self, spec: &EnvSpec) -> Option<f64> {
        (self.scorer == Scorer::Mask)
            .then(|| self.component_threshold.unwrap_or_else(|| MaskThresholds::reference(spec).coda))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ScoreError {
    #[error("{0}")]
    Config(String),
    #[error("{0}")]
    Model(#[from] ModelError),
    #[error("{0}")]
    Table(#[from] TableError),
    /// A failure of ours (a bug or a library failure), not of the input.
    #[error("internal error: {0}")]
    Internal(String),
}

crate::blame!(ScoreError { user: [Config], wrapped: [Model, Table] });

/// The fingerprint a shard is written with; equal fingerprints mean equal shards.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardFingerprint {
    pub input_file: String,
    pub input_sha256: String,
    pub model_hash: String,
    pub actions: usize,
    pub seed: u64,
    pub precision: Precision,
    pub threshold: f64,
    pub smoothing_width: usize,
    /// CoDA's binarization threshold, for mask-scored shards.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub component_threshold: Option<f64>,
}

/// A shard's sidecar: its fingerprint and what it holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardSidecar {
    pub fingerprint: ShardFingerprint,
    pub file: ManifestFile,
}

/// Summary of a score run.
#[derive(Debug, Clone, Serialize)]
pub struct ScoreSummary {
    pub shards_scored: usize,
    pub shards_skipped: usize,
    pub transitions: u64,
    pub seconds: f64,
    pub transitions_per_second: f64,
    /// True when the manifest was written (every shard is present).
    pub complete: bool,
}

/// Scores one input file into influence batches (one batch per group of whole episodes).
fn score_file(path: &Path, scorer: &FileScorer) -> Result<Vec<RecordBatch>, ScoreError> {
    let FileScorer { net, spec, cfg, theta, schema } = *scorer;
    let file = std::fs::File::open(path).map_err(io_err(path))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    // The mask is read at the transition's own action; CAI averages over sampled actions.
    let columns: &[&str] = match net {
        Net::Cai(..) => &["episode", "t", "obs"],
        Net::Mask(..) => &["episode", "t", "obs", "action"],
    };
    let roots: Vec<usize> = columns
        .iter()
        .map(|c| {
            builder.schema().index_of(c).map_err(|_| {
                ScoreError::Config(format!("{}: column `{c}` is missing; expected a transitions table", path.display()))
            })
        })
        .collect::<Result<_, _>>()?;
    let mask = parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder.with_projection(mask).build().map_err(pq_err(path))?;
    let (mut keys, mut obs, mut obs_action): (Vec<(u64, u32)>, Vec<f32>, Vec<f32>) =
        (Vec::new(), Vec::new(), Vec::new());
    // Checks the episode layout (unique episodes, t = 0, 1, ...) as the rows are read.
    let mut index = EpisodeIndex::new();
    for batch in reader {
        let batch = batch.map_err(|e| TableError::Invalid { path: path.to_path_buf(), message: e.to_string() })?;
        // Typed access: a column of another Arrow type is refused by name, not a panic.
        let ep = primitive::<UInt64Type>(&batch, "episode", path)?;
        let t = primitive::<UInt32Type>(&batch, "t", path)?;
        let (_, o) = finite_f32_list(&batch, "obs", path, Some(spec.obs_dim))?;
        index.extend(ep.values(), t.values(), path)?;
        for r in 0..batch.num_rows() {
            keys.push((ep.value(r), t.value(r)));
        }
        match net {
            Net::Cai(..) => obs.extend_from_slice(o.values()),
            Net::Mask(..) => {
                let (_, a) = finite_f32_list(&batch, "action", path, Some(spec.action_dim))?;
                let (od, ad) = (spec.obs_dim, spec.action_dim);
                for r in 0..batch.num_rows() {
                    obs_action.extend_from_slice(&o.values()[r * od..(r + 1) * od]);
                    obs_action.extend_from_slice(&a.values()[r * ad..(r + 1) * ad]);
                }
            }
        }
    }
    // Per state and entity: CAI (in batches), or the mask's action entry and components.
    let (names, scores, components) = match net {
        Net::Cai(net, card) => {
            let scores = score_many(net, card, spec, &obs, &keys, cfg.actions, cfg.seed, cfg.batch_states, cfg.device);
            (card.entities.iter().map(|e| e.0.clone()).collect::<Vec<_>>(), scores, None)
        }
        Net::Mask(model, card, coda) => {
            let rows = transformer::mask_rows(model, &obs_action, cfg.batch_states, *coda, cfg.device);
            (card.entity_names(), rows.action_entry, Some(rows.component))
        }
    };
    let n_ent = names.len();
    // Smoothing and threshold per episode and entity.
    let w = spec.influence.smoothing_width;
    let theta = theta.value as f32;
    let mut smoothed = vec![0f32; scores.len()];
    let mut start = 0;
    while start < keys.len() {
        let mut end = start + 1;
        while end < keys.len() && keys[end].0 == keys[start].0 {
            end += 1;
        }
        for j in 0..n_ent {
            let x: Vec<f32> = (start..end).map(|r| scores[r * n_ent + j]).collect();
            for (i, s) in cai::smooth_episode(&x, w).into_iter().enumerate() {
                smoothed[(start + i) * n_ent + j] = s;
            }
        }
        start = end;
    }
    let controlled = smoothed.iter().map(|&s| s > theta).collect();
    let batch = match components {
        None => influence_batch(schema, &names, &keys, scores, smoothed, controlled),
        Some(c) => mask_influence_batch(schema, &names, &keys, scores, smoothed, controlled, c),
    }
    .map_err(|e| ScoreError::Internal(e.to_string()))?;
    Ok(vec![batch])
}

/// Writes one Parquet shard atomically (temporary name, then rename).
fn write_shard(path: &Path, schema: &Arc<Schema>, batches: &[RecordBatch]) -> Result<ManifestFile, TableError> {
    let tmp = path.with_file_name(format!(".{}.tmp", path.file_name().unwrap().to_string_lossy()));
    let props = crate::data::table::writer_properties(schema);
    let file = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
    let mut w =
        ArrowWriter::try_new(std::io::BufWriter::new(file), schema.clone(), Some(props)).map_err(pq_err(&tmp))?;
    let (mut rows, mut episodes, mut first, mut last) = (0u64, 0u64, None, None);
    for b in batches {
        w.write(b).map_err(pq_err(&tmp))?;
        rows += b.num_rows() as u64;
        for &e in b.column(0).as_primitive::<UInt64Type>().values().iter() {
            if last != Some(e) {
                episodes += 1;
                first.get_or_insert(e);
                last = Some(e);
            }
        }
    }
    let meta = w.close().map_err(pq_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))?;
    Ok(ManifestFile {
        path: path.file_name().unwrap().to_string_lossy().into_owned(),
        rows,
        row_groups: meta.num_row_groups() as u64,
        episodes,
        first_episode: first.unwrap_or(0),
        last_episode: last.unwrap_or(0),
        sha256: sha256_file(path)?,
    })
}

/// Manifest stats key of the complete table's shard fingerprints (one per input file).
const SHARDS: &str = "shards";

fn sidecar_path(out: &Path, shard: &str) -> PathBuf {
    out.join(shard.replace(".parquet", ".json"))
}

fn read_sidecar(path: &Path) -> Option<ShardSidecar> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// A shard's fingerprint besides its input file: this run's model, settings and theta.
struct Fingerprints<'a> {
    model_hash: String,
    cfg: &'a ScoreConfig,
    theta: f64,
    smoothing_width: usize,
    component_threshold: Option<f64>,
}

impl Fingerprints<'_> {
    /// The fingerprint of the shard scored from input file `f`.
    fn of(&self, f: &ManifestFile) -> ShardFingerprint {
        ShardFingerprint {
            input_file: f.path.clone(),
            input_sha256: f.sha256.clone(),
            model_hash: self.model_hash.clone(),
            actions: self.cfg.actions,
            seed: self.cfg.seed,
            precision: self.cfg.precision,
            threshold: self.theta,
            smoothing_width: self.smoothing_width,
            component_threshold: self.component_threshold,
        }
    }

    /// The sidecar of `f`'s staged shard in `dir` when it is current: its sidecar holds this
    /// run's fingerprint.
    fn current(&self, dir: &Path, f: &ManifestFile) -> Option<ShardSidecar> {
        read_sidecar(&sidecar_path(dir, &f.path)).filter(|s| s.fingerprint == self.of(f) && dir.join(&f.path).exists())
    }

    /// Whether a complete table is current: its manifest records this run's fingerprints of
    /// `input`'s files (and its files are what the manifest says).
    fn table_is_current(&self, m: &Manifest, input: &Manifest) -> bool {
        let recorded: Vec<ShardFingerprint> =
            m.stats.get(SHARDS).and_then(|v| serde_json::from_value(v.clone()).ok()).unwrap_or_default();
        recorded.len() == input.files.len() && recorded.iter().zip(&input.files).all(|(r, f)| *r == self.of(f))
    }
}

/// What scores one input file: the network (with its card), the spec, the settings, the theta
/// and the influence table's schema.
struct FileScorer<'a> {
    net: &'a Net<'a>,
    spec: &'a EnvSpec,
    cfg: &'a ScoreConfig,
    theta: Theta,
    schema: &'a Arc<Schema>,
}

/// How many of a partition's shards were scored and skipped (current already), and the
/// transitions scored.
struct ShardCounts {
    scored: usize,
    skipped: usize,
    transitions: u64,
}

/// Runs scoring (all partitions, or one with `cfg.partition`).
pub fn run(spec: &EnvSpec, cfg: &ScoreConfig) -> Result<(Option<Manifest>, ScoreSummary), ScoreError> {
    let _lock = check_output(&cfg.out, OutputKind::Table("influence"), &[&cfg.model_dir, &cfg.data])?;
    check_flags(cfg)?;
    let theta = cfg.theta(spec)?;
    let started = std::time::Instant::now();
    let loaded = Loaded::load(cfg)?;
    let input = load_input(spec, cfg, loaded.env_hash(), loaded.env())?;
    let fingerprints = Fingerprints {
        model_hash: loaded.hash(),
        cfg,
        theta: theta.value,
        smoothing_width: spec.influence.smoothing_width,
        component_threshold: cfg.component_threshold(spec),
    };
    let (part_i, part_n) = cfg.partition.unwrap_or((0, 1));
    crate::ensure!(
        part_n != 0 && part_i < part_n,
        ScoreError::Config,
        "--partition {part_i}/{part_n}: expected i/n with 0 <= i < n"
    );
    let schema = table_schema(spec, cfg, &input, &fingerprints, &theta);
    let net = match &loaded {
        Loaded::Cai(model, card) => Net::Cai(ScoringNet::new(model, cfg.precision), card),
        Loaded::Mask(model, card) => {
            Net::Mask(model, card, fingerprints.component_threshold.expect("mask scorer has a component threshold"))
        }
    };
    let range = partition_range(input.files.len(), part_i, part_n);
    if let Ok(existing) = Manifest::load_verified(&cfg.out)
        && fingerprints.table_is_current(&existing, &input)
    {
        let seconds = started.elapsed().as_secs_f64();
        let summary = ScoreSummary {
            shards_scored: 0,
            shards_skipped: range.len(),
            transitions: 0,
            seconds,
            transitions_per_second: 0.0,
            complete: true,
        };
        return Ok((Some(existing), summary));
    }
    // Shards go into a staging sibling, never beside the files of a table already at
    // `cfg.out`: that table stays exactly as it is until the new one is complete and replaces
    // it whole. Reruns and other partitions resume from the staged shards.
    let staging = sibling(&cfg.out, "partial");
    std::fs::create_dir_all(&staging).map_err(io_err(&staging))?;
    let scorer = FileScorer { net: &net, spec, cfg, theta, schema: &schema };
    let counts = score_shards(&scorer, &fingerprints, &input.files[range], &staging)?;
    // Write the manifest when every shard of the table is present and current.
    let files = staged_files(&fingerprints, &staging, &input.files);
    let complete = files.len() == input.files.len();
    let manifest =
        if complete { Some(write_manifest(cfg, &fingerprints, &input, &staging, &schema, files)?) } else { None };
    let seconds = started.elapsed().as_secs_f64();
    Ok((
        manifest,
        ScoreSummary {
            shards_scored: counts.scored,
            shards_skipped: counts.skipped,
            transitions: counts.transitions,
            seconds,
            transitions_per_second: counts.transitions as f64 / seconds.max(1e-9),
            complete,
        },
    ))
}

/// Checks the flags' domains before the model or the data are read.
fn check_flags(cfg: &ScoreConfig) -> Result<(), ScoreError> {
    crate::ensure!(
        (2..=MAX_ACTIONS).contains(&cfg.actions) && cfg.batch_states != 0 && cfg.batch_states <= 1 << 20,
        ScoreError::Config,
        "--actions must be 2 to {MAX_ACTIONS} (now {}) and the batch size 1 to 1048576 states (now {})",
        cfg.actions,
        cfg.batch_states
    );
    crate::ensure!(
        !(cfg.precision == Precision::Bf16x3 && cfg.device != Device::Cpu),
        ScoreError::Config,
        "--precision bf16x3 runs on the CPU's bf16 GEMMs; on CUDA use f32 or bf16"
    );
    Ok(())
}

/// Checks that the model was trained for this env spec, and loads the transitions table's
/// manifest, checked to be a transitions table of this spec.
fn load_input(spec: &EnvSpec, cfg: &ScoreConfig, env_hash: &str, env: &str) -> Result<Manifest, ScoreError> {
    crate::ensure!(
        env_hash == spec.content_hash(),
        ScoreError::Config,
        "{}: the model was trained for env spec `{}` with a different content hash than `{}` has now; retrain it",
        cfg.model_dir.display(),
        env,
        spec.name
    );
    let input = Manifest::load_verified(&cfg.data)?;
    input.check_table("transitions", &cfg.data)?;
    input.check_spec(spec, &cfg.data)?;
    Ok(input)
}

/// The influence table's schema, with its `source` metadata. Hashes, not paths: identical jobs
/// in different directories write identical tables.
fn table_schema(spec: &EnvSpec, cfg: &ScoreConfig, input: &Manifest, fp: &Fingerprints, theta: &Theta) -> Arc<Schema> {
    let data_hash = input.content_hash();
    let model_hash = &fp.model_hash;
    match fp.component_threshold {
        None => {
            let source = format!(
                "score:data={}:model={}:actions={}:seed={}:precision={:?}:threshold={}",
                &data_hash[..16],
                &model_hash[..16],
                cfg.actions,
                cfg.seed,
                cfg.precision,
                theta.value
            );
            influence_schema(spec, &source, model_hash, theta, &data_hash)
        }
        Some(components) => {
            let source = format!(
                "score:scorer=mask:data={}:model={}:threshold={}:component_threshold={components}",
                &data_hash[..16],
                &model_hash[..16],
                theta.value
            );
            mask_influence_schema(&influence_schema(spec, &source, model_hash, theta, &data_hash), components)
        }
    }
}

/// The model a run scores with, as loaded from its directory.
enum Loaded {
    Cai(model::WorldModel, ModelCard),
    Mask(EntityTransformer, TransformerCard),
}

impl Loaded {
    fn load(cfg: &ScoreConfig) -> Result<Loaded, ScoreError> {
        Ok(match cfg.scorer {
            Scorer::Cai => {
                let (m, c) = model::load(&cfg.model_dir, cfg.device)?;
                Loaded::Cai(m, c)
            }
            Scorer::Mask => {
                let (m, c) = transformer::load(&cfg.model_dir, cfg.device)?;
                Loaded::Mask(m, c)
            }
        })
    }

    fn hash(&self) -> String {
        match self {
            Loaded::Cai(_, c) => c.hash(),
            Loaded::Mask(_, c) => c.hash(),
        }
    }

    fn env_hash(&self) -> &str {
        match self {
            Loaded::Cai(_, c) => &c.env_hash,
            Loaded::Mask(_, c) => &c.env_hash,
        }
    }

    fn env(&self) -> &str {
        match self {
            Loaded::Cai(_, c) => &c.env,
            Loaded::Mask(_, c) => &c.env,
        }
    }
}

/// The network a file is scored with: the Gaussian model's scoring net and card, or the
/// transformer, its card and CoDA's binarization threshold.
enum Net<'a> {
    Cai(ScoringNet, &'a ModelCard),
    Mask(&'a EntityTransformer, &'a TransformerCard, f64),
}

/// Scores the partition's input files into staged shards, each with its sidecar; a file whose
/// staged shard is current is skipped.
fn score_shards(
    scorer: &FileScorer,
    fingerprints: &Fingerprints,
    files: &[ManifestFile],
    staging: &Path,
) -> Result<ShardCounts, ScoreError> {
    let bar = if scorer.cfg.progress {
        indicatif::ProgressBar::new(files.iter().map(|f| f.rows).sum())
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("score {bar:30} {pos}/{len} transitions  {per_sec}  eta {eta}")
            .expect("template"),
    );
    let mut counts = ShardCounts { scored: 0, skipped: 0, transitions: 0 };
    for f in files {
        let shard = staging.join(&f.path);
        let side = sidecar_path(staging, &f.path);
        let fp = fingerprints.of(f);
        if let Some(existing) = read_sidecar(&side)
            && existing.fingerprint == fp
            && shard.exists()
        {
            counts.skipped += 1;
            bar.inc(f.rows);
            continue;
        }
        let batches = score_file(&scorer.cfg.data.join(&f.path), scorer)?;
        let file = write_shard(&shard, scorer.schema, &batches)?;
        let sidecar = ShardSidecar { fingerprint: fp, file };
        let tmp = side.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&sidecar).expect("serializes")).map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, &side).map_err(io_err(&side))?;
        counts.scored += 1;
        counts.transitions += f.rows;
        bar.inc(f.rows);
    }
    bar.finish_and_clear();
    Ok(counts)
}

/// The staged shards of the table's files, in order, up to the first that is missing or not
/// current.
fn staged_files(fingerprints: &Fingerprints, staging: &Path, files: &[ManifestFile]) -> Vec<ManifestFile> {
    let mut staged = Vec::new();
    for f in files {
        match fingerprints.current(staging, f) {
            Some(s) => staged.push(s.file),
            None => break,
        }
    }
    staged
}

/// Writes the complete table's manifest, with the shards' fingerprints (so the sidecars are
/// removed), and moves the table into place.
fn write_manifest(
    cfg: &ScoreConfig,
    fingerprints: &Fingerprints,
    input: &Manifest,
    staging: &Path,
    schema: &Arc<Schema>,
    files: Vec<ManifestFile>,
) -> Result<Manifest, ScoreError> {
    let mut stats = BTreeMap::new();
    stats.insert("model".to_string(), serde_json::json!(cfg.model_dir.display().to_string()));
    stats.insert("model_hash".to_string(), serde_json::json!(fingerprints.model_hash));
    stats.insert("actions".to_string(), serde_json::json!(cfg.actions));
    stats.insert("precision".to_string(), serde_json::json!(cfg.precision));
    if cfg.scorer == Scorer::Mask {
        stats.insert("scorer".to_string(), serde_json::json!(cfg.scorer));
    }
    let shards: Vec<ShardFingerprint> = input.files.iter().map(|f| fingerprints.of(f)).collect();
    stats.insert(SHARDS.to_string(), serde_json::to_value(&shards).map_err(|e| ScoreError::Internal(e.to_string()))?);
    // The fingerprints now live in the manifest: the sidecars stay behind in staging.
    for f in &input.files {
        let side = sidecar_path(staging, &f.path);
        std::fs::remove_file(&side).map_err(io_err(&side))?;
    }
    let m = Manifest {
        table: "influence".into(),
        metadata: schema.metadata().iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
        rows: files.iter().map(|f| f.rows).sum(),
        episodes: files.iter().map(|f| f.episodes).sum(),
        files,
        stats,
        checksum: None,
    }
    .sealed();
    let path = staging.join(MANIFEST);
    let text = serde_json::to_string_pretty(&m).map_err(|e| ScoreError::Internal(e.to_string()))? + "\n";
    std::fs::write(&path, text).map_err(io_err(&path))?;
    move_into_place(staging, &cfg.out, OutputKind::Table("influence"))?;
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engines::scoring::{score_many_timed, score_states, state_actions};
    use crate::engines::world_model::WorldModel;
    use crate::rng::Rng;
    use tch::Tensor;

    /// A two-entity toy env: entity `agent` (obs 0) and `object` (obs 1), one action.
    fn toy_spec() -> EnvSpec {
        EnvSpec::from_toml(
            r#"
name = "toy"
obs_dim = 2
action_dim = 1
action_low = [-1.0]
action_high = [1.0]
[[entities]]
name = "agent"
agent = true
obs = [0, 1]
predicted = [[0, 1]]
[[entities]]
name = "object"
obs = [1, 2]
predicted = [[0, 1]]
[influence]
threshold = 0.1
smoothing_width = 1
[model]
hidden = [4]
lr = 1e-3
batch_size = 10
"#,
            "toy",
        )
        .unwrap()
    }

    /// A hand-set network: mean of `agent` = w * a (via relu(a) - relu(-a)), mean of
    /// `object` = its own state, independent of the action; all variances 1.
    fn synthetic_model(w: f32) -> (WorldModel, ModelCard) {
        let m = WorldModel::new(2, 1, &[0, 1], false, &[4], &[0.0; 3], &[1.0; 3], Device::Cpu);
        tch::no_grad(|| {
            let w1 = Tensor::from_slice(&[0.0f32, 0.0, 1.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]).view([4, 3]);
            m.hidden[0].ws.shallow_clone().copy_(&w1);
            let wm = Tensor::from_slice(&[w, -w, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).view([2, 4]);
            m.mean_head.ws.shallow_clone().copy_(&wm);
            let _ = m.var_head.ws.shallow_clone().zero_();
        });
        let card = ModelCard::untrained(&toy_spec());
        (m, card)
    }

    #[test]
    fn synthetic_model_cai_tracks_the_action_weight() {
        let spec = toy_spec();
        let obs = [0.3f32, -0.2, 0.5, 0.7];
        let keys = [(0u64, 0u32), (0, 1)];
        let mut last = -1.0f32;
        for (i, w) in [0.0f32, 0.5, 1.0, 2.0, 4.0].into_iter().enumerate() {
            let (m, card) = synthetic_model(w);
            for precision in [Precision::F32, Precision::Bf16] {
                let net = ScoringNet::new(&m, precision);
                let c = score_states(&net, &card, &spec, &obs, &keys, 64, 3, Device::Cpu);
                // The object's prediction ignores the action: no influence, in any precision.
                assert!(c[1].abs() < 1e-5 && c[3].abs() < 1e-5, "w={w}: object CAI {c:?}");
                if precision == Precision::F32 {
                    if i == 0 {
                        assert!(c[0].abs() < 1e-5, "zero weight gives zero CAI: {c:?}");
                    } else {
                        assert!(c[0] > last, "w={w}: CAI {} not above {last}", c[0]);
                    }
                    last = c[0];
                }
            }
        }
        assert!(last > 1.0, "a strong action effect gives a large CAI: {last}");
    }

    #[test]
    fn parallel_workers_give_the_single_batch_scores() {
        let spec = toy_spec();
        let (m, card) = synthetic_model(1.5);
        let net = ScoringNet::new(&m, Precision::F32);
        let mut rng = Rng::seed_from_u64(11);
        let n = 37;
        let obs: Vec<f32> = (0..n * 2).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
        let keys: Vec<(u64, u32)> = (0..n as u32).map(|t| (u64::from(t / 10), t % 10)).collect();
        let one_batch = score_states(&net, &card, &spec, &obs, &keys, 16, 5, Device::Cpu);
        let threads = tch::get_num_threads();
        for batch in [1, 4, 36, 37, 100] {
            // Several workers (batches in parallel) or one, in every batch size: the same scores.
            let (many, times) = score_many_timed(&net, &card, &spec, &obs, &keys, 16, 5, batch, Device::Cpu);
            assert_eq!(many.len(), one_batch.len());
            for (a, b) in many.iter().zip(&one_batch) {
                assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "batch {batch}: {a} vs {b}");
            }
            assert!(times.model_seconds > 0.0 && times.cai_seconds > 0.0);
            // The caller's thread count is restored after the workers ran.
            assert_eq!(tch::get_num_threads(), threads);
        }
    }

    #[test]
    fn actions_are_seeded_per_state_and_inside_the_box() {
        let spec = EnvSpec::builtin("push2").unwrap();
        let a = state_actions(&spec, 1, 3, 7, 64);
        assert_eq!(a.len(), 64 * 4);
        assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)));
        assert_eq!(a, state_actions(&spec, 1, 3, 7, 64));
        assert_ne!(a, state_actions(&spec, 1, 3, 8, 64));
    }
}
