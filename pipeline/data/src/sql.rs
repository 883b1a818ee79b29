//! SQL over a job directory's tables with DataFusion (`caiac sql`).
//!
//! Every subdirectory of the job directory that holds a complete table (a `manifest.json`)
//! is registered under its directory name: `transitions`, `oracle`, `influence`, and later
//! `swap_plan` and `counterfactuals`. Exactly the files the manifest lists are read, so
//! temporary files, shard sidecars and stray files are never seen. `caiac sql` is read-only.

use crate::cluster::SqlEngine;
use arrow::array::RecordBatch;
use datafusion::prelude::SessionContext;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum SqlError {
    #[error("{path}: {message}")]
    Dir { path: PathBuf, message: String },
    #[error("{0}")]
    DataFusion(#[from] datafusion::error::DataFusionError),
    #[error("{0}")]
    Table(#[from] crate::table::TableError),
}

impl crate::error::Blamed for SqlError {
    fn blame(&self) -> crate::error::Blame {
        use datafusion::error::DataFusionError as E;
        match self {
            // DataFusion's own bugs are ours; anything else comes from the user's query or tables.
            SqlError::DataFusion(E::Internal(_)) => crate::error::Blame::Internal,
            SqlError::Table(e) => e.blame(),
            _ => crate::error::Blame::User,
        }
    }
}

/// The tables of a job directory: (name, directory), sorted by name.
pub fn job_tables(dir: &Path) -> Result<Vec<(String, PathBuf)>, SqlError> {
    let entries = std::fs::read_dir(dir).map_err(|e| SqlError::Dir {
        path: dir.to_path_buf(),
        message: format!("{e}; pass the job directory that holds the tables"),
    })?;
    let mut tables = Vec::new();
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if path.is_dir() && !name.starts_with('.') && crate::table::Manifest::exists(&path) {
            tables.push((name, path));
        }
    }
    tables.sort();
    if tables.is_empty() {
        return Err(SqlError::Dir {
            path: dir.to_path_buf(),
            message: "holds no complete table (a subdirectory with a manifest); run a stage into it first".into(),
        });
    }
    Ok(tables)
}

/// Registers the table directory `path` as `name`: exactly the Parquet files its manifest
/// lists (a stray file in the directory is never read), in manifest order.
pub async fn register(ctx: &SessionContext, name: &str, path: &Path) -> Result<(), datafusion::error::DataFusionError> {
    let manifest =
        crate::table::Manifest::load(path).map_err(|e| datafusion::error::DataFusionError::External(Box::new(e)))?;
    register_files(ctx, name, &manifest.file_paths(path)).await
}

/// Registers the Parquet files `files` (in this order) as the table `name`.
pub async fn register_files(
    ctx: &SessionContext,
    name: &str,
    files: &[PathBuf],
) -> Result<(), datafusion::error::DataFusionError> {
    use datafusion::datasource::file_format::parquet::ParquetFormat;
    use datafusion::datasource::listing::{ListingOptions, ListingTable, ListingTableConfig, ListingTableUrl};
    let urls = files
        .iter()
        .map(|f| ListingTableUrl::parse(f.canonicalize().unwrap_or(f.clone()).to_string_lossy()))
        .collect::<Result<Vec<_>, _>>()?;
    let options = ListingOptions::new(std::sync::Arc::new(ParquetFormat::default())).with_file_extension(".parquet");
    let config =
        ListingTableConfig::new_with_multi_paths(urls).with_listing_options(options).infer_schema(&ctx.state()).await?;
    ctx.register_table(name, std::sync::Arc::new(ListingTable::try_new(config)?))?;
    Ok(())
}

/// The session options of every query we run, in this process or on a cluster.
pub fn session_config() -> datafusion::prelude::SessionConfig {
    let mut config = datafusion::prelude::SessionConfig::new().with_target_partitions(2);
    // Hash joins build on their left input as the SQL writes it: the swap plan puts the side
    // whose size a block bounds on the left. Statistics-driven swapping had made the donor pool
    // (one row per donor window of the whole dataset) the build side of every block's donor
    // join, so large tables exhausted the memory pool.
    config.options_mut().optimizer.join_reordering = false;
    config
}

/// A session whose sorts, joins and window functions may use at most `memory_limit` bytes
/// before they spill to the OS temporary directory: memory stays bounded whatever the
/// table size.
pub fn bounded_session(memory_limit: usize) -> Result<SessionContext, datafusion::error::DataFusionError> {
    bounded_session_with(memory_limit, session_config())
}

/// [`bounded_session`] with the options `config`.
pub fn bounded_session_with(
    memory_limit: usize,
    config: datafusion::prelude::SessionConfig,
) -> Result<SessionContext, datafusion::error::DataFusionError> {
    use datafusion::execution::runtime_env::RuntimeEnvBuilder;
    let runtime = RuntimeEnvBuilder::new().with_memory_limit(memory_limit, 1.0).build_arc()?;
    Ok(SessionContext::new_with_config_rt(config, runtime))
}

/// A session on `engine`: in this process with `memory_limit` ([`bounded_session`]), or on
/// the Ballista scheduler it names (each executor bounds its own memory).
pub async fn open_session(
    engine: &SqlEngine,
    memory_limit: usize,
) -> Result<SessionContext, datafusion::error::DataFusionError> {
    match &engine.url {
        None => bounded_session(memory_limit),
        Some(url) => {
            crate::cluster::remote_session(url, session_config().with_target_partitions(engine.partitions)).await
        }
    }
}

/// Writes the result of `df` to the Parquet file `path` in this process, batch by batch.
pub async fn write_result_file(
    df: datafusion::dataframe::DataFrame,
    path: &Path,
) -> Result<(), datafusion::error::DataFusionError> {
    use futures::StreamExt;
    let mut stream = df.execute_stream().await?;
    let file = std::fs::File::create(path)?;
    let mut writer = parquet::arrow::ArrowWriter::try_new(file, stream.schema(), None)?;
    while let Some(batch) = stream.next().await {
        writer.write(&batch?)?;
    }
    writer.close()?;
    Ok(())
}

/// `swap_plan` and `counterfactuals` are one augment run's outputs: both record the run's
/// parameters (`caiac.augment.*`) and input hashes (`caiac.derived_from.*`). A pair from different runs (a run killed
/// between moving the two into place) is refused instead of joined.
fn check_augment_pair(tables: &[(String, PathBuf)]) -> Result<(), SqlError> {
    let find = |name: &str| tables.iter().find(|(n, _)| n == name).map(|(_, p)| p);
    let (Some(plan), Some(cf)) = (find("swap_plan"), find("counterfactuals")) else { return Ok(()) };
    let augment_keys = |dir: &Path| -> Result<Vec<(String, String)>, SqlError> {
        let m = crate::table::Manifest::load(dir)
            .map_err(|e| SqlError::Dir { path: dir.to_path_buf(), message: e.to_string() })?;
        let run_keys =
            |k: &str| k.starts_with("caiac.augment.") || k.starts_with(caiac_schemas::metadata::DERIVED_FROM);
        Ok(m.metadata.into_iter().filter(|(k, _)| run_keys(k)).collect())
    };
    if augment_keys(plan)? != augment_keys(cf)? {
        return Err(SqlError::Dir {
            path: cf.clone(),
            message: "comes from another augment run than swap_plan (different parameters or inputs); rerun augment"
                .into(),
        });
    }
    Ok(())
}

/// A DataFusion session with every table of `dir` registered by name.
pub async fn session(dir: &Path) -> Result<SessionContext, SqlError> {
    session_on(&SqlEngine::local(), dir).await
}

/// [`session`] on `engine`.
pub async fn session_on(engine: &SqlEngine, dir: &Path) -> Result<SessionContext, SqlError> {
    // DataFusion's default options for the user's own queries.
    let ctx = match &engine.url {
        None => SessionContext::new(),
        Some(url) => {
            let config = datafusion::prelude::SessionConfig::new().with_target_partitions(engine.partitions);
            crate::cluster::remote_session(url, config).await?
        }
    };
    let tables = job_tables(dir)?;
    check_augment_pair(&tables)?;
    for (name, path) in tables {
        register(&ctx, &name, &path).await?;
    }
    Ok(ctx)
}

/// The runtime the SQL work runs on: 2 worker threads with 64 MiB stacks (planning the swap
/// plan's nested queries recurses deeper than a default 2 MiB thread stack allows in
/// unoptimized builds), with IO and timers (a Ballista client talks gRPC to the scheduler).
fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).thread_stack_size(64 << 20).enable_all().build()
}

/// Runs blocking `work` (a send to a full channel, a thread join) from a task on the SQL
/// runtime without holding up the runtime's other tasks: the worker hands them on first
/// (tokio's `block_in_place`; the runtime is multi-threaded).
pub fn blocking<T>(work: impl FnOnce() -> T) -> T {
    tokio::task::block_in_place(work)
}

/// Runs `future` to completion on the SQL runtime.
pub fn block_on<F>(future: F) -> std::io::Result<F::Output>
where
    F: std::future::Future + Send + 'static,
    F::Output: Send + 'static,
{
    let runtime = runtime()?;
    let handle = runtime.spawn(future);
    runtime.block_on(handle).map_err(std::io::Error::other)
}

/// [`block_on`] for work on `engine`: on a cluster, the work fails with an error of kind
/// `TimedOut` once it has run `engine.timeout_seconds`, instead of waiting on a job the
/// scheduler may never finish (a lost executor). The abandoned work is aborted and its runtime
/// shut down without waiting for it (a runtime's drop waits for every task, blocking ones
/// included, which kept a timed-out run going for minutes); dropping the work drops what it
/// was writing, and the job keeps its slots on the cluster until the scheduler ends it.
pub fn block_on_engine<F, T, E>(engine: &SqlEngine, future: F) -> std::io::Result<Result<T, E>>
where
    F: std::future::Future<Output = Result<T, E>> + Send + 'static,
    T: Send + 'static,
    E: Send + 'static,
{
    let Some(url) = engine.url.clone() else { return block_on(future) };
    let seconds = engine.timeout_seconds;
    let runtime = runtime()?;
    let work = runtime.spawn(future);
    let abort = work.abort_handle();
    // (The timer is made inside the runtime: a tokio timer needs one.)
    let outcome =
        runtime.block_on(async move { tokio::time::timeout(std::time::Duration::from_secs(seconds), work).await });
    if outcome.is_err() {
        abort.abort();
    }
    runtime.shutdown_background();
    match outcome {
        Ok(joined) => joined.map_err(std::io::Error::other),
        Err(_) => Err(std::io::Error::new(
            std::io::ErrorKind::TimedOut,
            format!(
                "the queries on the cluster at {url} did not finish within {seconds} s (--cluster-timeout); \
                 nothing was written. An executor may have been lost: check that `caiac cluster executor` \
                 processes run and reach the scheduler, or raise --cluster-timeout for a larger job"
            ),
        )),
    }
}

/// Checks every file of each table the plan scans (subqueries included) against its
/// manifest's size and SHA-256 before any row is read: a query over a damaged or replaced
/// part is refused, while tables the query does not touch cost nothing.
fn verify_scanned_tables(
    plan: &datafusion::logical_expr::LogicalPlan,
    tables: &[(String, PathBuf)],
) -> Result<(), SqlError> {
    use datafusion::common::tree_node::TreeNodeRecursion;
    use datafusion::logical_expr::LogicalPlan;
    let mut scanned = std::collections::BTreeSet::new();
    plan.apply_with_subqueries(|node| {
        if let LogicalPlan::TableScan(scan) = node {
            scanned.insert(scan.table_name.table().to_string());
        }
        Ok(TreeNodeRecursion::Continue)
    })?;
    for (_, path) in tables.iter().filter(|(n, _)| scanned.contains(n)) {
        crate::table::Manifest::load_verified(path)?;
    }
    Ok(())
}

/// Runs one SQL query against a job directory and collects the result.
pub fn query(dir: &Path, sql: &str) -> Result<Vec<RecordBatch>, SqlError> {
    query_on(&SqlEngine::local(), dir, sql)
}

/// [`query`] on `engine` (in this process, or on a Ballista cluster).
pub fn query_on(engine: &SqlEngine, dir: &Path, sql: &str) -> Result<Vec<RecordBatch>, SqlError> {
    Ok(query_with_schema(engine, dir, sql)?.1)
}

/// [`query_on`], with the result's schema (which an empty result has no batch to carry).
pub fn query_with_schema(
    engine: &SqlEngine,
    dir: &Path,
    sql: &str,
) -> Result<(arrow::datatypes::SchemaRef, Vec<RecordBatch>), SqlError> {
    let (owned_dir, sql, engine) = (dir.to_path_buf(), sql.to_string(), engine.clone());
    block_on_engine(&engine.clone(), async move {
        let ctx = session_on(&engine, &owned_dir).await?;
        let tables = job_tables(&owned_dir)?;
        // Read-only: no INSERT, COPY ... TO, CREATE or SET; results leave only through --out.
        let options = datafusion::execution::context::SQLOptions::new()
            .with_allow_ddl(false)
            .with_allow_dml(false)
            .with_allow_statements(false);
        let df = ctx.sql_with_options(&sql, options).await?;
        verify_scanned_tables(df.logical_plan(), &tables)?;
        let schema = df.schema().inner().clone();
        Ok((schema, df.collect().await?))
    })
    .map_err(|e| SqlError::Dir { path: dir.to_path_buf(), message: format!("query runtime: {e}") })?
}
