//! Counterfactual augmentation (docs/METHOD.md section 4): `caiac augment`.
//!
//! Two tables come out, in the output (job) directory:
//! - `swap_plan`: one row per (base window, copy, swapped entity) with its donor window, the
//!   provenance of every counterfactual. Computed in SQL by DataFusion ([`plan`]), which draws
//!   `1 + max_redraws` donors per candidate; [`collisions`] keeps the first draw that does not
//!   make two objects interpenetrate.
//! - `counterfactuals`: the materialized windows, in the transitions schema plus provenance
//!   columns ([`materialize`]).
//!
//! Both are written atomically; a rerun recomputes both from the same inputs and seed and gives
//! identical files.

pub mod coda;
pub mod materialize;
pub mod materialize_sql;
pub mod materialize_tasks;
pub mod plan;
pub mod replay;
#[cfg(test)]
mod tests;

use crate::data::cluster::SqlEngine;
use crate::data::influence::{Theta, ThetaSource};
use crate::data::table::{Manifest, TableError, TableOptions, TableWriter, io_err};
use crate::data::table::{OutputKind, check_output};
use crate::engines::collisions;
use arrow::array::{ArrayRef, AsArray, DictionaryArray, RecordBatch, StringArray};
use arrow::compute::cast;
use arrow::datatypes::{DataType, Field, Int32Type, Schema, SchemaRef, UInt64Type};
use caiac_schemas::EnvSpec;
use datafusion::prelude::SessionContext;
use plan::PlanParams;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What to augment and how: the flags of `caiac augment` and the `[augment]` table of a job
/// file, with one set of defaults ([`Default`]) for both.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentConfig {
    /// Transitions table directory.
    #[arg(long)]
    #[serde(skip)]
    pub data: PathBuf,
    /// Influence table directory scored from it.
    #[arg(long)]
    #[serde(skip)]
    pub influence: PathBuf,
    /// Output directory: `swap_plan/` and `counterfactuals/` are written in it.
    #[arg(long)]
    #[serde(skip)]
    pub out: PathBuf,
    /// `caiac` (per-entity swaps of uncontrollable windows), `coda-action` (the same plan on a
    /// mask-scored influence table) or `coda` (swaps of the mask's action-free components;
    /// docs/METHOD.md section 12). The two baselines need `caiac score --scorer mask`.
    #[arg(long, value_enum, default_value_t = Method::Caiac)]
    #[serde(skip_serializing_if = "Method::is_caiac")]
    pub method: Method,
    /// Window length kappa (docs/METHOD.md section 4: 1 for Fetch tasks, 10 for kitchen skills).
    #[arg(long, default_value_t = AugmentConfig::default().window)]
    pub window: u32,
    /// Base windows start every this many steps (default: the window length).
    #[arg(long)]
    pub stride: Option<u32>,
    /// Counterfactual copies per base window.
    #[arg(long, default_value_t = AugmentConfig::default().copies)]
    pub copies: u32,
    /// Probability of swapping each uncontrollable entity (kitchen reference: 0.8).
    #[arg(long, default_value_t = AugmentConfig::default().swap_prob)]
    pub swap_prob: f64,
    #[arg(long, default_value_t = AugmentConfig::default().seed)]
    pub seed: u64,
    /// Donor redraws per swapped entity when a draw would make two objects interpenetrate
    /// (0: keep the first draw, colliding or not, as the paper does).
    #[arg(long, default_value_t = AugmentConfig::default().max_redraws)]
    pub max_redraws: u32,
    /// Re-threshold `cai_smoothed` at this theta instead of using the influence table's
    /// `controlled` (which is thresholded at the theta its metadata records).
    #[arg(long)]
    pub threshold: Option<f64>,
    /// Replay every counterfactual window in the simulator and record its `replay_error`
    /// (docs/METHOD.md section 5); on by default when the transitions carry simulator state.
    #[arg(long, default_value_t = AugmentConfig::default().replay, action = clap::ArgAction::Set)]
    pub replay: bool,
    /// Drop counterfactual windows whose replay error (metres, largest over entities and
    /// steps) exceeds this.
    #[arg(long)]
    pub max_replay_error: Option<f64>,
    /// Memory the swap plan's SQL may use for sorts and windows before spilling, in MiB.
    #[arg(long, default_value_t = AugmentConfig::default().memory_mib)]
    pub memory_mib: usize,
    /// Start a new Parquet file after this many rows.
    #[arg(long, default_value_t = AugmentConfig::default().rows_per_file)]
    pub rows_per_file: usize,
    /// End a row group after this many rows.
    #[arg(long, default_value_t = AugmentConfig::default().rows_per_group)]
    pub rows_per_group: usize,
    /// Most candidate rows (base windows x copies x objects, an upper bound) one plan query
    /// sorts. Larger plans run one query per block of base files, against a donor pool
    /// written as a table. `None`: [`plan_block_for`] the memory limit.
    #[arg(skip)]
    #[serde(skip)]
    pub plan_block_candidates: Option<u64>,
    /// How counterfactual rows are built: `arrow` (typed buffers, with the exact replay; with
    /// `--cluster` and `--replay false` as gather and splice tasks on the executors, which
    /// write the table's files into its staging directory) or `sql` (one query over
    /// `transitions` and `swap_plan`, which runs on `--cluster` too; no replay, so it needs
    /// `--replay false`).
    #[arg(long, value_enum, default_value_t = AugmentConfig::default().materialize)]
    pub materialize: Materializer,
    /// Run the swap plan's queries and the materialization (without the replay, which stays in
    /// this process) on the Ballista scheduler at df://HOST:PORT; every executor must read the
    /// job's paths and write its output directory (a shared filesystem).
    #[arg(long, value_parser = crate::data::cluster::parse_cluster_url)]
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cluster: Option<String>,
    /// Partitions per stage on `--cluster` (at least the executors' task slots).
    #[arg(long, default_value_t = AugmentConfig::default().cluster_partitions)]
    pub cluster_partitions: usize,
    /// Seconds the stage waits for its queries on `--cluster` before it fails and writes
    /// nothing (a job whose executor was lost can wait on the scheduler forever). Read from
    /// job files but never written: it does not change the outputs, so it stays out of the
    /// stage's fingerprint and the tables' parameters.
    #[arg(long, default_value_t = AugmentConfig::default().cluster_timeout)]
    #[serde(skip_serializing)]
    pub cluster_timeout: u64,
    #[arg(skip = true)]
    #[serde(skip)]
    pub progress: bool,
}

/// Which counterfactuals a plan makes: CAIAC's, or one of the paper's attention-mask
/// baselines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    #[default]
    Caiac,
    Coda,
    CodaAction,
}

impl Method {
    fn is_caiac(&self) -> bool {
        *self == Method::Caiac
    }

    /// The name tables and reports use.
    pub fn name(&self) -> &'static str {
        match self {
            Method::Caiac => "caiac",
            Method::Coda => "coda",
            Method::CodaAction => "coda-action",
        }
    }

    /// The influence scorer the method's plan reads (`None`: CAI, no scorer recorded).
    fn scorer(&self) -> Option<&'static str> {
        match self {
            Method::Caiac => None,
            Method::Coda | Method::CodaAction => Some("mask"),
        }
    }
}

/// The two materialization paths (docs/METHOD.md section 11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Materializer {
    /// Arrow kernels on the typed buffers, two passes over the files ([`materialize`]).
    Arrow,
    /// One SQL query ([`materialize_sql`]).
    Sql,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        let table = TableOptions::default();
        AugmentConfig {
            data: PathBuf::new(),
            influence: PathBuf::new(),
            out: PathBuf::new(),
            method: Method::Caiac,
            window: 1,
            stride: None,
            copies: 1,
            swap_prob: 1.0,
            seed: 0,
            max_redraws: collisions::DEFAULT_REDRAWS,
            threshold: None,
            replay: true,
            max_replay_error: None,
            memory_mib: 1024,
            rows_per_file: table.rows_per_file,
            rows_per_group: table.rows_per_group,
            plan_block_candidates: None,
            materialize: Materializer::Arrow,
            cluster: None,
            cluster_partitions: crate::data::cluster::DEFAULT_CLUSTER_PARTITIONS,
            cluster_timeout: crate::data::cluster::DEFAULT_CLUSTER_TIMEOUT_SECONDS,
            progress: false,
        }
    }
}

impl AugmentConfig {
    /// Checks the parameters, with messages naming the flag.
    pub fn validate(&self) -> Result<(), AugmentError> {
        let bad = |m: &str| Err(AugmentError::Config(m.to_string()));
        if self.window == 0 {
            return bad("--window must be at least 1");
        }
        if self.stride == Some(0) {
            return bad("--stride must be at least 1");
        }
        if self.copies == 0 || self.copies > 1000 {
            return bad("--copies must be between 1 and 1000");
        }
        if !(0.0..=1.0).contains(&self.swap_prob) {
            return bad("--swap-prob must be between 0 and 1");
        }
        if self.threshold.is_some_and(|t| !(t.is_finite() && t >= 0.0)) {
            return bad("--threshold must be a finite number >= 0");
        }
        if self.max_replay_error.is_some_and(|m| !(m.is_finite() && m >= 0.0)) {
            return bad("--max-replay-error must be a finite number of metres >= 0");
        }
        if self.max_replay_error.is_some() && !self.replay {
            return bad("--max-replay-error needs the replay: drop --replay false");
        }
        if let Some(url) = &self.cluster {
            crate::data::cluster::parse_cluster_url(url).map_err(|m| AugmentError::Config(format!("--cluster {m}")))?;
        }
        if self.cluster_partitions == 0 {
            return bad("--cluster-partitions must be at least 1");
        }
        if self.max_redraws > 100 {
            return bad("--max-redraws must be at most 100 (each redraw is a full donor draw per candidate)");
        }
        if self.memory_mib < 16 {
            return bad(
                "--memory-mib must be at least 16 (MiB of memory for the plan's sorts and joins; default 1024)",
            );
        }
        if self.cluster_timeout == 0 {
            return bad("--cluster-timeout must be at least 1 second");
        }
        Ok(())
    }

    /// Where the SQL runs: `--cluster` with `--cluster-partitions`, else in this process.
    pub fn engine(&self) -> SqlEngine {
        SqlEngine::new(self.cluster.clone(), self.cluster_partitions).with_timeout(self.cluster_timeout)
    }

    /// Memory DataFusion may use for the plan's sorts and windows, in bytes (at least 16 MiB).
    pub fn memory_limit(&self) -> usize {
        self.memory_mib.max(16) << 20
    }

    /// File and row-group sizes of the output tables.
    pub fn table(&self) -> TableOptions {
        TableOptions { rows_per_file: self.rows_per_file, rows_per_group: self.rows_per_group }
    }

    fn params(&self, spec: &EnvSpec) -> PlanParams {
        PlanParams {
            window: self.window,
            stride: self.stride.unwrap_or(self.window),
            copies: self.copies,
            swap_prob: self.swap_prob,
            seed: self.seed,
            threshold: self.threshold,
            objects: spec.objects().map(|e| e.name.clone()).collect(),
            // CoDA's reference has no collision test: its draws are never redrawn.
            redraws: if collisions::Geometry::for_spec(spec).is_some() && self.method != Method::Coda {
                self.max_redraws
            } else {
                0
            },
            components: (self.method == Method::Coda).then(|| coda::ComponentBits::for_spec(spec)),
        }
    }
}

/// `what` to do when a query ran out of its memory pool, else nothing.
fn memory_hint(e: &datafusion::error::DataFusionError, what: &'static str) -> &'static str {
    match e.find_root() {
        datafusion::error::DataFusionError::ResourcesExhausted(_) => what,
        _ => "",
    }
}

const PLAN_MEMORY_HINT: &str = "\nThe swap plan's SQL ran out of its memory limit: raise it (`[augment] memory_mib` in the job file, `--memory-mib` for `caiac augment`).";

/// Its hash joins hold their build sides and cannot spill.
const MATERIALIZE_MEMORY_HINT: &str = "\nThe SQL materialization ran out of its memory limit (its hash joins cannot spill): raise it (`[augment] memory_mib`, `--memory-mib`), run it on a cluster (`--cluster`), or use the Arrow path (`--materialize arrow`), which needs far less.";

#[derive(Debug, thiserror::Error)]
pub enum AugmentError {
    #[error("{0}")]
    Config(String),
    #[error("{0}")]
    Table(#[from] TableError),
    #[error("swap plan query: {0}{hint}", hint = memory_hint(.0, PLAN_MEMORY_HINT))]
    Sql(#[from] datafusion::error::DataFusionError),
    #[error("swap plan result: {0}")]
    Arrow(#[from] arrow::error::ArrowError),
    /// A query of the SQL materialization failed (the plan's are [`AugmentError::Sql`]).
    #[error("SQL materialization query: {0}{hint}", hint = memory_hint(.0, MATERIALIZE_MEMORY_HINT))]
    MaterializeSql(datafusion::error::DataFusionError),
    /// The Arrow materialization's cluster tasks failed ([`materialize_tasks`]); a task's own
    /// error comes back as itself where it ran in this process.
    #[error("materialization tasks: {0}")]
    MaterializeTasks(datafusion::error::DataFusionError),
    /// The cluster did not finish the stage's queries in time (`--cluster-timeout`).
    #[error("{0}")]
    ClusterTimeout(String),
    /// A failure of ours (a bug or a library failure), not of the input.
    #[error("internal error: {0}")]
    Internal(String),
}

impl AugmentError {
    /// The query runtime's error: a cluster's timeout (the user's to act on), else ours.
    fn runtime(e: std::io::Error) -> Self {
        match e.kind() {
            std::io::ErrorKind::TimedOut => AugmentError::ClusterTimeout(e.to_string()),
            _ => AugmentError::Internal(format!("the query runtime failed: {e}")),
        }
    }
}

impl crate::error::Blamed for AugmentError {
    fn blame(&self) -> crate::error::Blame {
        use crate::error::Blame;
        match self {
            // The message names the executors to check and the flag to raise.
            AugmentError::Config(_) | AugmentError::ClusterTimeout(_) => Blame::User,
            AugmentError::Table(e) => e.blame(),
            // The memory limit is the user's to raise (the message says how).
            AugmentError::Sql(e) | AugmentError::MaterializeSql(e)
                if matches!(e.find_root(), datafusion::error::DataFusionError::ResourcesExhausted(_)) =>
            {
                Blame::User
            }
            // An unreachable --cluster scheduler (the message says what to start).
            AugmentError::Sql(datafusion::error::DataFusionError::Configuration(_))
            | AugmentError::MaterializeSql(datafusion::error::DataFusionError::Configuration(_))
            | AugmentError::MaterializeTasks(datafusion::error::DataFusionError::Configuration(_)) => Blame::User,
            AugmentError::Sql(_)
            | AugmentError::MaterializeSql(_)
            | AugmentError::MaterializeTasks(_)
            | AugmentError::Arrow(_)
            | AugmentError::Internal(_) => Blame::Internal,
        }
    }
}

/// Per-entity counts of the plan.
#[derive(Debug, Clone, Default, Serialize)]
pub struct EntityCounts {
    pub entity: String,
    /// Windows where the entity is uncontrollable (its donor pool).
    pub pool_size: u64,
    /// (base window, copy) pairs where it was uncontrollable and kept for swapping.
    pub candidates: u64,
    /// Candidates left unswapped because no other qualifying window exists.
    pub without_donor: u64,
    /// Candidates whose first donor draw collided and a later one was used.
    pub collisions_redrawn: u64,
    /// Candidates left unswapped because every draw collided.
    pub collisions_left: u64,
}

/// What a run produced.
#[derive(Debug, Clone, Serialize)]
pub struct AugmentSummary {
    /// The theta the swaps' uncontrollable windows were decided at.
    pub theta: Theta,
    pub base_windows: u64,
    pub entities: Vec<EntityCounts>,
    pub swaps: u64,
    pub counterfactual_windows: u64,
    pub counterfactual_rows: u64,
    pub plan_seconds: f64,
    /// Of `plan_seconds`: counting base windows, plus the full counts query when an entity
    /// has no candidate (see [`plan::counts_sql`]).
    pub counts_seconds: f64,
    pub materialize_seconds: f64,
    /// Where the materialization's time went.
    pub materialize: materialize::MaterializeStats,
}

pub const SWAP_PLAN: &str = "swap_plan";
/// Metadata key of the method of a baseline's swap plan and counterfactuals (absent: CAIAC).
pub const METHOD: &str = "caiac.augment.method";

/// Candidates one plan query may sort per GiB of `memory_limit`. Each of the query's partitions
/// holds a hash table of its share of the block's draws and merges its share of the final sort
/// under the one limit; blocks of twice this many candidates per GiB failed that merge at
/// times, and blocks of this size were no slower (`caiac bench augment`; docs/BENCHMARKS.md,
/// "Beyond one machine").
pub const PLAN_BLOCK_PER_GIB: u64 = 500_000;

/// The block size for a memory limit: [`PLAN_BLOCK_PER_GIB`] per GiB, at least 100k.
pub fn plan_block_for(memory_limit: usize) -> u64 {
    ((memory_limit as f64 / (1u64 << 30) as f64) * PLAN_BLOCK_PER_GIB as f64).max(100_000.0) as u64
}
pub const COUNTERFACTUALS: &str = "counterfactuals";

/// The swap-plan table's schema.
pub fn swap_plan_schema(metadata: std::collections::HashMap<String, String>) -> SchemaRef {
    Arc::new(
        Schema::new(vec![
            Field::new("episode", DataType::UInt64, false),
            Field::new("t", DataType::UInt32, false),
            Field::new("copy", DataType::UInt32, false),
            Field::new("entity", DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8)), false),
            Field::new("donor_episode", DataType::UInt64, false),
            Field::new("donor_t", DataType::UInt32, false),
        ])
        .with_metadata(metadata),
    )
}

/// Runs the swap-plan query and materializes the counterfactuals.
pub fn run(spec: &EnvSpec, cfg: &AugmentConfig) -> Result<AugmentSummary, AugmentError> {
    let _locks = [SWAP_PLAN, COUNTERFACTUALS]
        .map(|table| check_output(&cfg.out.join(table), OutputKind::Table(table), &[&cfg.data, &cfg.influence]));
    let _locks = _locks.into_iter().collect::<Result<Vec<_>, _>>()?;
    cfg.validate()?;
    crate::ensure!(
        spec.objects().next().is_some(),
        AugmentError::Config,
        "env spec `{}` has no object entity (every entity but the agent is one): augment swaps objects between windows, so there is nothing to augment",
        spec.name
    );
    let Inputs { data, influence } = Inputs::load(spec, cfg)?;
    let params = cfg.params(spec);
    // The theta the plan's `controlled` means: the one score recorded in the influence table,
    // or the re-threshold asked for with --threshold.
    let theta = match cfg.threshold {
        Some(value) => Theta { value, source: ThetaSource::User },
        None => Theta::from_metadata(&influence.metadata, &cfg.influence)?,
    };
    let mut meta = plan_metadata(spec, &params, &theta, cfg.method);
    let input_schema = check_layout(spec, cfg, &data)?;
    let replay = replay_options(spec, cfg, &input_schema)?;
    crate::ensure!(
        !(replay.is_some() && cfg.materialize == Materializer::Sql),
        AugmentError::Config,
        "--materialize sql does not replay windows in the simulator; pass --replay false with it, or use --materialize arrow"
    );
    // The replay's setting is part of both tables' parameters (they are checked to match).
    if let Some(r) = &replay {
        meta.insert("caiac.augment.max_replay_error".into(), r.max_error.map_or("none".into(), |m| m.to_string()));
    }
    meta.insert(caiac_schemas::metadata::derived_from("transitions"), data.content_hash());
    meta.insert(caiac_schemas::metadata::derived_from("influence"), influence.content_hash());
    // Both tables are written into a staging directory and moved into place only once both
    // are complete, so a failed or killed run never leaves a new plan beside old
    // counterfactuals; the staging directory (with the plan's pool and the donor spill) of a
    // failed run is removed, by this run's guard or by the next run.
    let staging = Staging::create(&cfg.out)?;
    let plan_dir = staging.dir.join(SWAP_PLAN);
    let started = std::time::Instant::now();
    let resolver = collision_resolver(spec, cfg, &data)?;
    let plan = query_plan(cfg, &params, &data, &plan_dir, &staging.dir.join("pool"), meta.clone(), resolver)?;
    let plan_seconds = started.elapsed().as_secs_f64();
    crate::ensure!(
        plan.base_windows != 0,
        AugmentError::Config,
        "{}: no base window of length --window {} fits in an episode; pass a shorter window",
        cfg.data.display(),
        params.window
    );

    let started = std::time::Instant::now();
    meta.insert(caiac_schemas::metadata::TABLE.into(), COUNTERFACTUALS.into());
    let job = materialize::MaterializeJob {
        spec,
        data: &cfg.data,
        plan_dir: &plan_dir,
        window: params.window,
        out: &staging.dir.join(COUNTERFACTUALS),
        schema: materialize::counterfactual_schema(&input_schema, meta, replay.as_ref().map(|r| r.replayer.entities())),
        options: cfg.table(),
    };
    let stats =
        materialize_counterfactuals(cfg, &job, &data, &input_schema, &staging.dir.join("spill"), replay.as_ref())?;
    staging.commit(&[SWAP_PLAN, COUNTERFACTUALS])?;
    Ok(AugmentSummary {
        theta,
        base_windows: plan.base_windows,
        entities: plan.entities,
        swaps: plan.swaps,
        counterfactual_windows: stats.windows,
        counterfactual_rows: stats.rows,
        plan_seconds,
        counts_seconds: plan.counts_seconds,
        materialize_seconds: started.elapsed().as_secs_f64(),
        materialize: stats,
    })
}

/// The two input tables' manifests, verified against their files.
struct Inputs {
    data: Manifest,
    influence: Manifest,
}

impl Inputs {
    /// Loads and checks the transitions and influence tables: each of its kind and of `spec`,
    /// the transitions not empty, the influence scored from them, one row per transition and
    /// entity.
    fn load(spec: &EnvSpec, cfg: &AugmentConfig) -> Result<Inputs, AugmentError> {
        let data = Manifest::load_verified(&cfg.data)?;
        let influence = Manifest::load_verified(&cfg.influence)?;
        for (m, dir, table) in [(&data, &cfg.data, "transitions"), (&influence, &cfg.influence, "influence")] {
            m.check_table(table, dir)?;
            m.check_spec(spec, dir)?;
        }
        crate::ensure!(
            data.rows != 0,
            AugmentError::Config,
            "{}: the transitions table holds no rows",
            cfg.data.display()
        );
        influence.check_derived_from(&cfg.influence, "transitions", &data.content_hash(), &cfg.data)?;
        let scorer = influence.metadata.get(crate::data::influence::SCORER).map(String::as_str);
        crate::ensure!(
            scorer == cfg.method.scorer(),
            AugmentError::Config,
            "{}: scored by {}, but --method {} reads {}; score with {} or pick the method that fits (caiac on CAI, coda or coda-action on a mask)",
            cfg.influence.display(),
            scorer.map_or("CAI".to_string(), |s| format!("the {s} scorer")),
            cfg.method.name(),
            cfg.method.scorer().map_or("CAI".to_string(), |s| format!("a {s}-scored table")),
            cfg.method.scorer().map_or("`caiac score`".to_string(), |s| format!("`caiac score --scorer {s}`"))
        );
        crate::ensure!(
            influence.rows == data.rows * spec.entities.len() as u64,
            AugmentError::Config,
            "{}: {} rows, expected {} ({} transitions x {} entities of {}); score this transitions table again",
            cfg.influence.display(),
            influence.rows,
            data.rows * spec.entities.len() as u64,
            data.rows,
            spec.entities.len(),
            cfg.data.display()
        );
        Ok(Inputs { data, influence })
    }
}

/// Metadata shared by both tables: the plan's parameters and the theta (the inputs' content
/// hashes are added by [`run`]; no paths, so identical jobs in different directories write
/// identical tables).
fn plan_metadata(
    spec: &EnvSpec,
    params: &PlanParams,
    theta: &Theta,
    method: Method,
) -> std::collections::HashMap<String, String> {
    let mut meta = caiac_schemas::transitions::table_metadata(SWAP_PLAN, spec, "augment");
    // CAIAC's tables carry no method key (as before the baselines existed).
    if method != Method::Caiac {
        meta.insert(METHOD.into(), method.name().into());
    }
    meta.insert("caiac.augment.window".into(), params.window.to_string());
    meta.insert("caiac.augment.stride".into(), params.stride.to_string());
    meta.insert("caiac.augment.copies".into(), params.copies.to_string());
    meta.insert("caiac.augment.swap_prob".into(), params.swap_prob.to_string());
    meta.insert("caiac.augment.seed".into(), params.seed.to_string());
    meta.insert("caiac.augment.max_redraws".into(), params.redraws.to_string());
    meta.insert("caiac.augment.threshold".into(), params.threshold.map_or("controlled".into(), |t| t.to_string()));
    meta.extend(theta.metadata());
    meta
}

/// Checks that every file of the transitions table has the spec's transitions columns (the
/// counterfactuals are built from them); returns the first file's schema.
fn check_layout(spec: &EnvSpec, cfg: &AugmentConfig, data: &Manifest) -> Result<SchemaRef, AugmentError> {
    let input_schema = crate::data::table::file_schema(&cfg.data.join(&data.files[0].path))?;
    let layout =
        caiac_schemas::TransitionsLayout::for_spec(spec, input_schema.field_with_name("qpos").is_ok()).schema();
    let what = format!("the transitions layout of env spec `{}`", spec.name);
    for path in data.file_paths(&cfg.data) {
        crate::data::columns::check_fields(crate::data::table::file_schema(&path)?.as_ref(), &layout, &what, &path)?;
    }
    Ok(input_schema)
}

/// The objects' geometry and positions, for the collision test of every draw: `None` when the
/// spec has no geometry or `--max-redraws` is 0.
fn collision_resolver(
    spec: &EnvSpec,
    cfg: &AugmentConfig,
    data: &Manifest,
) -> Result<Option<(collisions::Geometry, collisions::Positions)>, AugmentError> {
    Ok(match collisions::Geometry::for_spec(spec) {
        Some(g) if cfg.max_redraws > 0 => {
            let positions = collisions::Positions::load(&cfg.data, data, &g, spec.obs_dim)?;
            Some((g, positions))
        }
        _ => None,
    })
}

/// Materializes the counterfactuals of `job` on the path `--materialize` picks (`data`: the
/// transitions table's manifest, `input`: its schema; `spill`: the Arrow path's scratch
/// directory).
fn materialize_counterfactuals(
    cfg: &AugmentConfig,
    job: &materialize::MaterializeJob,
    data: &Manifest,
    input: &Schema,
    spill: &Path,
    replay: Option<&materialize::ReplayOptions>,
) -> Result<materialize::MaterializeStats, AugmentError> {
    let engine = cfg.engine();
    match cfg.materialize {
        // On a cluster the Arrow path runs as gather and splice tasks on the executors; the
        // exact replay runs in this process only (the simulator is here).
        Materializer::Arrow if engine.url.is_some() && replay.is_none() => {
            materialize_tasks::materialize_tasks(job, &engine, data.files.len(), cfg.memory_limit())
        }
        Materializer::Arrow => materialize::materialize(job, data, spill, replay, cfg.progress),
        Materializer::Sql => {
            let s = materialize_sql::materialize_sql(job, &cfg.engine(), input, cfg.memory_limit())?;
            Ok(materialize::MaterializeStats {
                windows: s.windows,
                rows: s.rows,
                swapped_entity_windows: s.swapped_entity_windows,
                write_seconds: s.write_seconds,
                ..Default::default()
            })
        }
    }
}

/// The replay to run: with `--replay` (the default) when the transitions carry simulator state
/// and the spec has a simulator; `--max-replay-error` without either is refused.
fn replay_options(
    spec: &EnvSpec,
    cfg: &AugmentConfig,
    input: &Schema,
) -> Result<Option<materialize::ReplayOptions>, AugmentError> {
    let has_state = [caiac_schemas::transitions::QPOS, caiac_schemas::transitions::QVEL]
        .iter()
        .all(|c| input.field_with_name(c).is_ok());
    if !cfg.replay || !has_state || spec.simulator.is_none() {
        if let Some(m) = cfg.max_replay_error {
            return Err(AugmentError::Config(format!(
                "--max-replay-error {m}: {} has no simulator state (qpos, qvel) or env spec `{}` no simulator, so its counterfactuals cannot be replayed",
                cfg.data.display(),
                spec.name
            )));
        }
        return Ok(None);
    }
    Ok(Some(materialize::ReplayOptions {
        replayer: replay::Replayer::for_spec(spec)?,
        max_error: cfg.max_replay_error.map(|m| m as f32),
    }))
}

/// One draw of the plan query, as the collision pass reads it.
#[derive(Debug, Clone, Copy)]
struct PlanRow {
    episode: u64,
    t: u32,
    copy: u32,
    entity: i32,
    draw: u32,
    donor_episode: u64,
    donor_t: u32,
}

impl PlanRow {
    fn window(&self) -> (u64, u32, u32) {
        (self.episode, self.t, self.copy)
    }
}

/// The rows of complete windows that go into the swap plan: per window and entity the first
/// collision-free draw ([`collisions::resolve`]), or draw 0 without a geometry.
fn choose(
    rows: &[PlanRow],
    window: u32,
    resolver: Option<&(collisions::Geometry, collisions::Positions)>,
    counts: &mut [EntityCounts],
) -> Vec<PlanRow> {
    let Some((geometry, positions)) = resolver else {
        return rows.iter().filter(|r| r.draw == 0).copied().collect();
    };
    let mut out = Vec::new();
    let mut start = 0;
    while start < rows.len() {
        let key = rows[start].window();
        let end = start + rows[start..].iter().take_while(|r| r.window() == key).count();
        let win = &rows[start..end];
        let draws: Vec<collisions::Draw> = win
            .iter()
            .map(|r| collisions::Draw { entity: r.entity as usize, donor_episode: r.donor_episode, donor_t: r.donor_t })
            .collect();
        let resolved = collisions::resolve(geometry, positions, key.0, key.1, window, &draws);
        out.extend(resolved.chosen.iter().map(|&i| win[i]));
        for e in resolved.redrawn {
            counts[e].collisions_redrawn += 1;
        }
        for e in resolved.left {
            counts[e].collisions_left += 1;
        }
        start = end;
    }
    out
}

/// Swap plan rows as a batch of the swap-plan schema.
fn plan_batch(
    schema: &SchemaRef,
    names: &Arc<StringArray>,
    rows: &[PlanRow],
) -> Result<RecordBatch, arrow::error::ArrowError> {
    use arrow::array::{Int32Array, UInt32Array, UInt64Array};
    let cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.episode))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.t))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.copy))),
        Arc::new(DictionaryArray::<Int32Type>::try_new(
            Int32Array::from_iter_values(rows.iter().map(|r| r.entity)),
            names.clone(),
        )?),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.donor_episode))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.donor_t))),
    ];
    RecordBatch::try_new(schema.clone(), cols)
}

/// The hidden `.augment.partial` directory in the output directory, where a run writes its
/// tables before [`Staging::commit`] moves them into place. Dropped without a commit (an
/// error), it is removed.
struct Staging {
    dir: PathBuf,
    out: PathBuf,
    committed: bool,
}

impl Staging {
    fn create(out: &Path) -> Result<Staging, AugmentError> {
        let dir = out.join(".augment.partial");
        if dir.exists() {
            // A failed or killed earlier run's leftovers: written by this stage, never read.
            std::fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
        }
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        Ok(Staging { dir, out: out.to_path_buf(), committed: false })
    }

    /// Moves the complete `tables` into the output directory, replacing the previous ones,
    /// and removes the staging directory.
    fn commit(mut self, tables: &[&str]) -> Result<(), AugmentError> {
        // Both tables are checked before either moves, so they change together or not at all.
        let _locks = tables
            .iter()
            .map(|t| check_output(&self.out.join(t), OutputKind::Table(t), &[]))
            .collect::<Result<Vec<_>, _>>()?;
        for t in tables {
            crate::data::table::move_into_place(&self.dir.join(t), &self.out.join(t), OutputKind::Table(t))?;
        }
        std::fs::remove_dir_all(&self.dir).map_err(io_err(&self.dir))?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// What the plan queries found.
struct PlanOutcome {
    /// Swap plan rows written.
    swaps: u64,
    entities: Vec<EntityCounts>,
    base_windows: u64,
    /// Seconds of the counting queries after the plan (see [`AugmentSummary::counts_seconds`]).
    counts_seconds: f64,
}

/// Runs the plan queries in DataFusion and streams the plan rows into the swap plan table at
/// `dir` (with the per-entity counts in its manifest stats). A blocked plan writes its donor
/// pool under `pool_dir` and removes it afterwards.
fn query_plan(
    cfg: &AugmentConfig,
    params: &PlanParams,
    manifest: &Manifest,
    dir: &Path,
    pool_dir: &Path,
    meta: std::collections::HashMap<String, String>,
    resolver: Option<(collisions::Geometry, collisions::Positions)>,
) -> Result<PlanOutcome, AugmentError> {
    let (data, influence, memory_limit, params, dir, options) =
        (cfg.data.clone(), cfg.influence.clone(), cfg.memory_limit(), params.clone(), dir.to_path_buf(), cfg.table());
    let engine = cfg.engine();
    let blocks = plan_blocks(cfg, &params, manifest);
    let pool_dir = pool_dir.to_path_buf();
    crate::data::sql::block_on_engine(&engine.clone(), async move {
        let params = &params;
        let ctx = crate::data::sql::open_session(&engine, memory_limit).await?;
        crate::data::sql::register(&ctx, "transitions", &data).await?;
        crate::data::sql::register(&ctx, "influence", &influence).await?;
        // Streamed: each result batch goes to the table writer and is dropped, so DataFusion's
        // result batches are never all held at once (the writer keeps an episode that continues
        // across batches in one file).
        let schema = swap_plan_schema(meta);
        let mut out = PlanWriter {
            writer: TableWriter::create(&dir, SWAP_PLAN, schema.clone(), options)?,
            schema,
            names: Arc::new(StringArray::from(params.objects.clone())),
        };
        let queries = plan_queries(&ctx, params, &blocks, &pool_dir).await?;
        let mut counts: Vec<EntityCounts> =
            params.objects.iter().map(|n| EntityCounts { entity: n.clone(), ..Default::default() }).collect();
        let swaps = stream_plan(&ctx, params, &queries.blocks, resolver.as_ref(), &mut out, &mut counts).await?;
        if queries.pool_sizes.is_some() {
            std::fs::remove_dir_all(&pool_dir).map_err(io_err(&pool_dir))?;
        }
        let counting = std::time::Instant::now();
        let base_windows = count_base_windows(&ctx, params).await?;
        fill_pool_sizes(&ctx, params, queries.pool_sizes.as_deref(), &mut counts).await?;
        out.writer.set_stat("entities", serde_json::to_value(&counts).expect("serializes"));
        out.writer.finish()?;
        Ok(PlanOutcome { swaps, entities: counts, base_windows, counts_seconds: counting.elapsed().as_secs_f64() })
    })
    .map_err(AugmentError::runtime)?
}

/// Consecutive base episodes planned by one query: their range and an upper bound of their
/// candidate draws.
struct EpisodeBlock {
    first_episode: u64,
    last_episode: u64,
    candidates: u64,
}

/// The base episodes in blocks whose candidates stay under the block size
/// (`plan_block_candidates`, else [`plan_block_for`] the memory limit). Each candidate has
/// `1 + redraws` draws in the query. Consecutive small files share a block; a file with more
/// candidates than a block is split into ranges of its episodes, its candidates counted as
/// spread evenly over them (a block's hash tables and sorts grow with its draws, and a
/// 1M-row file was one block too large for the 1 GiB default: docs/BENCHMARKS.md).
fn plan_blocks(cfg: &AugmentConfig, params: &PlanParams, manifest: &Manifest) -> Vec<EpisodeBlock> {
    let per_row = (params.copies as u64 * params.objects.len() as u64 * (1 + params.redraws as u64))
        .div_ceil(params.stride as u64)
        .max(1);
    // CoDA's component plan runs as one query (its pool is per set, not per entity, and is
    // not written in parts).
    let block_size = match params.components {
        Some(_) => u64::MAX,
        None => cfg.plan_block_candidates.unwrap_or_else(|| plan_block_for(cfg.memory_limit())).max(1),
    };
    let mut blocks: Vec<EpisodeBlock> = Vec::new();
    for f in &manifest.files {
        for part in split_file(f.first_episode, f.last_episode, f.rows.saturating_mul(per_row), block_size) {
            match blocks.last_mut() {
                Some(b) if b.candidates.saturating_add(part.candidates) <= block_size => {
                    (b.last_episode, b.candidates) = (part.last_episode, b.candidates + part.candidates)
                }
                _ => blocks.push(part),
            }
        }
    }
    blocks
}

/// The episodes `first..=last` of one file with `candidates` candidates, in as few ranges of
/// consecutive episodes as keep each under `block_size` when the file's candidates are spread
/// evenly over its episodes (one episode per range at most).
fn split_file(first: u64, last: u64, candidates: u64, block_size: u64) -> Vec<EpisodeBlock> {
    let episodes = last.saturating_sub(first) + 1;
    let parts = candidates.div_ceil(block_size.max(1)).clamp(1, episodes);
    (0..parts)
        .map(|i| {
            let (lo, hi) = (episodes * i / parts, episodes * (i + 1) / parts);
            EpisodeBlock {
                first_episode: first + lo,
                last_episode: first + hi - 1,
                candidates: (candidates as u128 * (hi - lo) as u128 / episodes as u128) as u64,
            }
        })
        .collect()
}

/// The plan's queries, one per block.
struct PlanQueries {
    blocks: Vec<plan::Block>,
    /// Blocked: the entities with a non-empty donor pool and their pool sizes, known from the
    /// pool's parts. `None` for one query over the whole plan.
    pool_sizes: Option<Vec<(usize, u64)>>,
}

/// One block: the whole plan in one query. Several: the donor pool is written once under
/// `pool_dir`, in parts, one per block, numbered on from the previous parts, then each block's
/// query reads it; blocks ascend by episode, so the plan stays sorted.
async fn plan_queries(
    ctx: &SessionContext,
    params: &PlanParams,
    blocks: &[EpisodeBlock],
    pool_dir: &Path,
) -> Result<PlanQueries, AugmentError> {
    if blocks.len() <= 1 {
        return Ok(PlanQueries { blocks: vec![plan::Block::default()], pool_sizes: None });
    }
    if pool_dir.exists() {
        std::fs::remove_dir_all(pool_dir).map_err(io_err(pool_dir))?;
    }
    std::fs::create_dir_all(pool_dir).map_err(io_err(pool_dir))?;
    let mut offsets = vec![0u64; params.objects.len()];
    let mut pool_files = Vec::with_capacity(blocks.len());
    for (i, block) in blocks.iter().enumerate() {
        let file = pool_dir.join(format!("part-{i:05}.parquet"));
        pool_files.push(file.clone());
        let sql = plan::pool_part_sql(params, (block.first_episode, block.last_episode), &offsets);
        // Written here from the result stream (not by the engine): on a cluster the
        // executors would write it where they run.
        crate::data::sql::write_result_file(ctx.sql(&sql).await?, &file).await?;
        let ids = crate::data::table::read_file(&file, Some(&["entity_id"]))?;
        let ids = cast(ids.column(0), &DataType::UInt64)?;
        for &id in ids.as_primitive::<UInt64Type>().values() {
            offsets[id as usize] += 1;
        }
    }
    crate::data::sql::register_files(ctx, "donor_pool", &pool_files).await?;
    let sizes: Vec<(usize, u64)> = offsets.iter().copied().enumerate().filter(|&(_, n)| n > 0).collect();
    let queries = blocks
        .iter()
        .map(|block| plan::Block {
            pool_table: Some("donor_pool".into()),
            pool_sizes: sizes.clone(),
            episodes: Some((block.first_episode, block.last_episode)),
        })
        .collect();
    Ok(PlanQueries { blocks: queries, pool_sizes: Some(sizes) })
}

/// The swap plan table being written, with its schema and the object names its `entity`
/// dictionary holds.
struct PlanWriter {
    writer: TableWriter,
    schema: SchemaRef,
    names: Arc<StringArray>,
}

/// Runs each block's query and streams its draws: every complete window's draws are resolved
/// ([`choose`]) and the chosen rows written. Returns the number of swaps written.
async fn stream_plan(
    ctx: &SessionContext,
    params: &PlanParams,
    queries: &[plan::Block],
    resolver: Option<&(collisions::Geometry, collisions::Positions)>,
    out: &mut PlanWriter,
    counts: &mut [EntityCounts],
) -> Result<u64, AugmentError> {
    use futures::StreamExt;
    let mut swaps = 0u64;
    // Plan rows held until their window is complete (a window's draws can span batches).
    let mut pending: Vec<PlanRow> = Vec::new();
    for block in queries {
        let mut stream = ctx.sql(&plan::swap_plan_sql(params, block)).await?.execute_stream().await?;
        loop {
            let next = stream.next().await;
            let last = next.is_none();
            if let Some(b) = next {
                read_draws(&b?, counts, &mut pending)?;
            }
            // Resolve every complete window (all but the last one, unless the block ended).
            let complete = if last { pending.len() } else { complete_windows(&pending) };
            if complete > 0 {
                let chosen = choose(&pending[..complete], params.window, resolver, counts);
                pending.drain(..complete);
                if !chosen.is_empty() {
                    swaps += chosen.len() as u64;
                    out.writer.write_episodes(&plan_batch(&out.schema, &out.names, &chosen)?)?;
                }
            }
            if last {
                break;
            }
        }
    }
    Ok(swaps)
}

/// The number of leading rows of `pending` whose window is complete: all but the last window's.
fn complete_windows(pending: &[PlanRow]) -> usize {
    match pending.last() {
        Some(l) => pending.iter().rposition(|p| p.window() != l.window()).map_or(0, |i| i + 1),
        None => 0,
    }
}

/// One result batch of the plan query: counts every candidate once (its first draw), then
/// queues the draws with a donor in `pending`.
fn read_draws(b: &RecordBatch, counts: &mut [EntityCounts], pending: &mut Vec<PlanRow>) -> Result<(), AugmentError> {
    let keys = cast(b.column(6), &DataType::Int32)?;
    let pool = cast(b.column(7), &DataType::UInt64)?;
    let draw = cast(b.column(8), &DataType::UInt64)?;
    let (ids, pool, draw) =
        (keys.as_primitive::<Int32Type>(), pool.as_primitive::<UInt64Type>(), draw.as_primitive::<UInt64Type>());
    let has_donor = arrow::compute::is_not_null(b.column(4))?;
    let types =
        [DataType::UInt64, DataType::UInt64, DataType::UInt64, DataType::Utf8, DataType::UInt64, DataType::UInt64];
    let cols: Vec<ArrayRef> = (0..6).map(|i| cast(b.column(i), &types[i])).collect::<Result<_, _>>()?;
    let (ep, t, copy) = (
        cols[0].as_primitive::<UInt64Type>(),
        cols[1].as_primitive::<UInt64Type>(),
        cols[2].as_primitive::<UInt64Type>(),
    );
    let (dep, dt) = (cols[4].as_primitive::<UInt64Type>(), cols[5].as_primitive::<UInt64Type>());
    for r in 0..b.num_rows() {
        if draw.value(r) == 0 {
            let c = &mut counts[ids.value(r) as usize];
            c.candidates += 1;
            c.without_donor += u64::from(!has_donor.value(r));
            c.pool_size = c.pool_size.max(pool.value(r));
        }
        if has_donor.value(r) {
            pending.push(PlanRow {
                episode: ep.value(r),
                t: t.value(r) as u32,
                copy: copy.value(r) as u32,
                entity: ids.value(r),
                draw: draw.value(r) as u32,
                donor_episode: dep.value(r),
                donor_t: dt.value(r) as u32,
            });
        }
    }
    Ok(())
}

/// The number of base windows of the plan ([`plan::base_count_sql`]).
async fn count_base_windows(ctx: &SessionContext, params: &PlanParams) -> Result<u64, AugmentError> {
    let mut base_windows = 0;
    for b in ctx.sql(&plan::base_count_sql(params)).await?.collect().await? {
        let n = cast(b.column(0), &DataType::UInt64)?;
        base_windows += n.as_primitive::<UInt64Type>().values().iter().sum::<u64>();
    }
    Ok(base_windows)
}

/// An entity without candidates never reaches the plan stream: its pool size (possibly
/// non-zero with a stride above 1) comes from the pool's parts when blocked (`pool_sizes`),
/// else from the full counts query ([`plan::counts_sql`]), run only when such an entity exists.
async fn fill_pool_sizes(
    ctx: &SessionContext,
    params: &PlanParams,
    pool_sizes: Option<&[(usize, u64)]>,
    counts: &mut [EntityCounts],
) -> Result<(), AugmentError> {
    if let Some(sizes) = pool_sizes {
        for &(id, n) in sizes {
            counts[id].pool_size = n;
        }
    } else if params.components.is_none() && counts.iter().any(|c| c.candidates == 0) {
        for b in ctx.sql(&plan::counts_sql(params)).await?.collect().await? {
            let names = cast(b.column(0), &DataType::Utf8)?;
            let pool = cast(b.column(1), &DataType::UInt64)?;
            for r in 0..b.num_rows() {
                let c = counts
                    .iter_mut()
                    .find(|c| c.entity == names.as_string::<i32>().value(r))
                    .expect("entity from the plan");
                c.pool_size = pool.as_primitive::<UInt64Type>().value(r);
            }
        }
    }
    Ok(())
}
