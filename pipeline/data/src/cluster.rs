//! The SQL stages on an Apache Ballista cluster (docs/METHOD.md section 11).
//!
//! A [`SqlEngine`] says where a query runs: in this process (DataFusion, as always), or on the
//! Ballista scheduler at `df://HOST:PORT`, which splits the plan into stages and runs them on
//! its executors. The queries are the same text either way; only the session differs. Tables
//! are registered by file path, so every executor must read the same paths (a shared
//! filesystem mounted at the same place everywhere).
//!
//! [`run_scheduler`] and [`run_executor`] start Ballista's scheduler and executor inside our
//! binary, so executors carry the function registry the client plans with: a stock executor's
//! registry lacks the nested array functions (`array_slice`, `array_concat`) that the SQL
//! materialization uses, and the [`PlanExtension`]s of our stages: plan nodes of our own (the
//! Arrow materialization's tasks) that a stock scheduler or executor could not decode.

use datafusion::catalog::TableProvider;
use datafusion::error::DataFusionError;
use datafusion::physical_plan::ExecutionPlan;
use datafusion::prelude::SessionContext;
use std::sync::Arc;

/// Plan nodes of a stage's own that travel to a cluster: its table providers (in the logical
/// plan a client sends the scheduler) and its execution plans (in the tasks the scheduler
/// sends executors). Each method answers `None` for a node that is not its own, which then
/// goes to Ballista's codecs; its own are encoded as bytes it recognizes again. The client,
/// the scheduler and every executor must carry the same extensions (`caiac cluster` does).
pub trait PlanExtension: std::fmt::Debug + Send + Sync {
    fn encode_table(&self, table: &dyn TableProvider) -> Option<Result<Vec<u8>, DataFusionError>>;
    fn decode_table(&self, buf: &[u8]) -> Option<Result<Arc<dyn TableProvider>, DataFusionError>>;
    fn encode_plan(&self, plan: &dyn ExecutionPlan) -> Option<Result<Vec<u8>, DataFusionError>>;
    fn decode_plan(
        &self,
        buf: &[u8],
        inputs: &[Arc<dyn ExecutionPlan>],
    ) -> Option<Result<Arc<dyn ExecutionPlan>, DataFusionError>>;
}

/// The extensions every cluster process carries, in order (the first that knows a node
/// encodes or decodes it).
pub type PlanExtensions = Vec<Arc<dyn PlanExtension>>;

#[cfg(feature = "cluster")]
mod codecs {
    use super::{PlanExtensions, TableProvider};
    use ballista_core::serde::{BallistaLogicalExtensionCodec, BallistaPhysicalExtensionCodec};
    use datafusion::arrow::datatypes::SchemaRef;
    use datafusion::common::TableReference;
    use datafusion::error::Result;
    use datafusion::execution::TaskContext;
    use datafusion::logical_expr::{Extension, LogicalPlan};
    use datafusion::physical_plan::ExecutionPlan;
    use datafusion_proto::logical_plan::LogicalExtensionCodec;
    use datafusion_proto::physical_plan::{PhysicalExtensionCodec, PhysicalProtoConverterExtension};
    use std::sync::Arc;

    /// Ballista's logical codec, with our extensions' table providers.
    #[derive(Debug)]
    pub(super) struct LogicalCodec {
        pub(super) extensions: PlanExtensions,
        pub(super) ballista: BallistaLogicalExtensionCodec,
    }

    impl LogicalExtensionCodec for LogicalCodec {
        fn try_decode(&self, buf: &[u8], inputs: &[LogicalPlan], ctx: &TaskContext) -> Result<Extension> {
            self.ballista.try_decode(buf, inputs, ctx)
        }
        fn try_encode(&self, node: &Extension, buf: &mut Vec<u8>) -> Result<()> {
            self.ballista.try_encode(node, buf)
        }
        fn try_decode_table_provider(
            &self,
            buf: &[u8],
            table_ref: &TableReference,
            schema: SchemaRef,
            ctx: &TaskContext,
        ) -> Result<Arc<dyn TableProvider>> {
            match self.extensions.iter().find_map(|e| e.decode_table(buf)) {
                Some(table) => table,
                None => self.ballista.try_decode_table_provider(buf, table_ref, schema, ctx),
            }
        }
        fn try_encode_table_provider(
            &self,
            table_ref: &TableReference,
            node: Arc<dyn TableProvider>,
            buf: &mut Vec<u8>,
        ) -> Result<()> {
            match self.extensions.iter().find_map(|e| e.encode_table(node.as_ref())) {
                Some(bytes) => {
                    buf.extend(bytes?);
                    Ok(())
                }
                None => self.ballista.try_encode_table_provider(table_ref, node, buf),
            }
        }
        fn try_decode_file_format(
            &self,
            buf: &[u8],
            ctx: &TaskContext,
        ) -> Result<Arc<dyn datafusion::datasource::file_format::FileFormatFactory>> {
            self.ballista.try_decode_file_format(buf, ctx)
        }
        fn try_encode_file_format(
            &self,
            buf: &mut Vec<u8>,
            node: Arc<dyn datafusion::datasource::file_format::FileFormatFactory>,
        ) -> Result<()> {
            self.ballista.try_encode_file_format(buf, node)
        }
    }

    /// Ballista's physical codec, with our extensions' execution plans.
    #[derive(Debug)]
    pub(super) struct PhysicalCodec {
        pub(super) extensions: PlanExtensions,
        pub(super) ballista: BallistaPhysicalExtensionCodec,
    }

    impl PhysicalExtensionCodec for PhysicalCodec {
        fn try_decode(
            &self,
            buf: &[u8],
            inputs: &[Arc<dyn ExecutionPlan>],
            ctx: &TaskContext,
            converter: &dyn PhysicalProtoConverterExtension,
        ) -> Result<Arc<dyn ExecutionPlan>> {
            match self.extensions.iter().find_map(|e| e.decode_plan(buf, inputs)) {
                Some(plan) => plan,
                None => self.ballista.try_decode(buf, inputs, ctx, converter),
            }
        }
        fn try_encode(
            &self,
            node: Arc<dyn ExecutionPlan>,
            buf: &mut Vec<u8>,
            converter: &dyn PhysicalProtoConverterExtension,
        ) -> Result<()> {
            match self.extensions.iter().find_map(|e| e.encode_plan(node.as_ref())) {
                Some(bytes) => {
                    buf.extend(bytes?);
                    Ok(())
                }
                None => self.ballista.try_encode(node, buf, converter),
            }
        }
    }

    impl LogicalCodec {
        pub(super) fn new(extensions: &PlanExtensions) -> Arc<Self> {
            Arc::new(LogicalCodec { extensions: extensions.clone(), ballista: Default::default() })
        }
    }

    impl PhysicalCodec {
        pub(super) fn new(extensions: &PlanExtensions) -> Arc<Self> {
            Arc::new(PhysicalCodec { extensions: extensions.clone(), ballista: Default::default() })
        }
    }
}

/// `config` with the codecs that carry `extensions` to the cluster (a client session's
/// options, before [`remote_session`]).
#[cfg(feature = "cluster")]
pub fn with_extensions(
    config: datafusion::prelude::SessionConfig,
    extensions: &PlanExtensions,
) -> datafusion::prelude::SessionConfig {
    use ballista::prelude::SessionConfigExt;
    config
        .with_ballista_logical_extension_codec(codecs::LogicalCodec::new(extensions))
        .with_ballista_physical_extension_codec(codecs::PhysicalCodec::new(extensions))
}

#[cfg(not(feature = "cluster"))]
pub fn with_extensions(
    config: datafusion::prelude::SessionConfig,
    _extensions: &PlanExtensions,
) -> datafusion::prelude::SessionConfig {
    config
}

/// Ballista's default scheduler port.
pub const DEFAULT_SCHEDULER_PORT: u16 = 50050;

/// The default number of partitions per stage on a cluster: the most tasks one stage runs at
/// once, so at least the executors' task slots (`--cluster-partitions`).
pub const DEFAULT_CLUSTER_PARTITIONS: usize = 16;

/// The default for how long a command waits for its queries on a cluster (`--cluster-timeout`).
/// A Ballista job whose executor is lost at the wrong moment can stay `Running` on the
/// scheduler forever (apache/datafusion-ballista#2029, #2226); a batch job must fail instead.
pub const DEFAULT_CLUSTER_TIMEOUT_SECONDS: u64 = 3600;

/// Where SQL runs: in this process (`url` is `None`), or on the Ballista scheduler at `url`
/// (`df://HOST:PORT`) with `partitions` partitions per stage, giving up after
/// `timeout_seconds` (a cluster only: in this process a query cannot be left waiting).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SqlEngine {
    pub url: Option<String>,
    pub partitions: usize,
    pub timeout_seconds: u64,
}

impl SqlEngine {
    pub fn local() -> Self {
        SqlEngine {
            url: None,
            partitions: DEFAULT_CLUSTER_PARTITIONS,
            timeout_seconds: DEFAULT_CLUSTER_TIMEOUT_SECONDS,
        }
    }
    /// On the scheduler at `url` when given, else in this process.
    pub fn new(url: Option<String>, partitions: usize) -> Self {
        SqlEngine { url, partitions: partitions.max(1), timeout_seconds: DEFAULT_CLUSTER_TIMEOUT_SECONDS }
    }
    /// The same engine, giving up on the cluster after `seconds` (at least 1).
    pub fn with_timeout(self, seconds: u64) -> Self {
        SqlEngine { timeout_seconds: seconds.max(1), ..self }
    }
}

/// Splits `HOST[:PORT]` (the port defaults to 50050), with messages naming what is wrong.
pub fn host_port(s: &str) -> Result<(String, u16), String> {
    let (host, port) = match s.rsplit_once(':') {
        Some((h, p)) => (h, Some(p)),
        None => (s, None),
    };
    if host.starts_with('[') || host.contains(':') {
        return Err(format!(
            "`{s}`: IPv6 address literals are not supported here; use a host name or an IPv4 address (e.g. localhost:50050)"
        ));
    }
    if host.is_empty() || host.contains('/') {
        return Err(format!("`{s}`: expected HOST:PORT with a host name, e.g. localhost:50050"));
    }
    let port = match port {
        Some(p) => p.parse::<u16>().ok().filter(|&p| p > 0),
        None => Some(DEFAULT_SCHEDULER_PORT),
    }
    .ok_or_else(|| format!("`{s}`: the port is not a number from 1 to 65535"))?;
    Ok((host.to_string(), port))
}

/// Whether a TCP connection to `host:port` opens within 10 seconds (the scheduler probe of a
/// starting executor; sessions probe the same way, asynchronously, in `remote_session`).
pub fn reachable(host: &str, port: u16) -> std::io::Result<()> {
    use std::net::ToSocketAddrs;
    let mut last = std::io::Error::new(std::io::ErrorKind::NotFound, "the host name does not resolve");
    for addr in (host, port).to_socket_addrs()? {
        match std::net::TcpStream::connect_timeout(&addr, std::time::Duration::from_secs(10)) {
            Ok(_) => return Ok(()),
            Err(e) => last = e,
        }
    }
    Err(last)
}

/// Checks a `--cluster` value: `df://HOST:PORT` (the port defaults to 50050).
pub fn parse_cluster_url(s: &str) -> Result<String, String> {
    let rest = s.strip_prefix("df://").ok_or_else(|| {
        format!("`{s}` is not a Ballista scheduler address; expected df://HOST:PORT, e.g. df://localhost:50050")
    })?;
    host_port(rest)?;
    Ok(s.to_string())
}

/// A session on the scheduler at `url`, with our session options (`config`): the queries it
/// plans run on the cluster's executors.
#[cfg(feature = "cluster")]
pub async fn remote_session(
    url: &str,
    config: datafusion::prelude::SessionConfig,
) -> Result<SessionContext, DataFusionError> {
    use ballista::prelude::SessionContextExt;
    use datafusion::execution::SessionStateBuilder;
    // The session connects lazily; a scheduler that is not there is named now, not halfway
    // through a stage. A port where something else listens would only show as a query that
    // never finishes, so the probe also asks for the status of a job that does not exist: a
    // scheduler answers, anything else does not.
    use ballista_core::serde::protobuf::GetJobStatusParams;
    use ballista_core::serde::protobuf::scheduler_grpc_client::SchedulerGrpcClient;
    enum Probe {
        Unreachable(std::io::Error),
        NotAScheduler(String),
    }
    let (host, port) = host_port(url.trim_start_matches("df://")).map_err(DataFusionError::Configuration)?;
    let probe = async {
        tokio::net::TcpStream::connect((host.as_str(), port)).await.map_err(Probe::Unreachable)?;
        let not_a_scheduler = |e: &dyn std::fmt::Display| Probe::NotAScheduler(e.to_string());
        let mut client =
            SchedulerGrpcClient::connect(format!("http://{host}:{port}")).await.map_err(|e| not_a_scheduler(&e))?;
        client
            .get_job_status(GetJobStatusParams { job_id: "caiac-probe".into() })
            .await
            .map_err(|e| not_a_scheduler(&e))
    };
    let failure = match tokio::time::timeout(std::time::Duration::from_secs(10), probe).await {
        Ok(Ok(_)) => None,
        Ok(Err(Probe::Unreachable(e))) => Some(format!(
            "cannot reach the Ballista scheduler at {url}: {e}; start one with `caiac cluster scheduler` and at least one `caiac cluster executor`"
        )),
        Ok(Err(Probe::NotAScheduler(e))) => Some(format!(
            "{url} accepts connections but does not answer as a Ballista scheduler ({e}); is it the port of `caiac cluster scheduler`?"
        )),
        Err(_) => Some(format!(
            "the Ballista scheduler at {url} did not answer within 10 s; check the address and that `caiac cluster scheduler` runs there"
        )),
    };
    if let Some(message) = failure {
        return Err(DataFusionError::Configuration(message));
    }
    let state = SessionStateBuilder::new().with_default_features().with_config(config).build();
    SessionContext::remote_with_state(url, state).await.map_err(|e| {
        DataFusionError::Configuration(format!(
            "cannot reach the Ballista scheduler at {url}: {e}; start one with `caiac cluster scheduler` and at least one `caiac cluster executor`"
        ))
    })
}

#[cfg(not(feature = "cluster"))]
pub async fn remote_session(
    url: &str,
    _config: datafusion::prelude::SessionConfig,
) -> Result<SessionContext, DataFusionError> {
    Err(DataFusionError::Configuration(format!(
        "--cluster {url}: this caiac was built without the `cluster` feature; build it with default features"
    )))
}

/// Where a scheduler listens.
#[derive(Debug, Clone)]
pub struct SchedulerOptions {
    /// Address to bind (0.0.0.0 to accept executors and clients from other machines).
    pub bind_host: String,
    pub port: u16,
    /// The host name executors on other machines reach this scheduler by: they report task
    /// status there (default: `bind_host`, or `localhost` when that is 0.0.0.0).
    pub external_host: Option<String>,
    /// Attempts per task before its job fails (a lost executor's tasks are retried on another).
    pub task_max_failures: usize,
    /// Seconds without a heartbeat after which an executor counts as lost.
    pub executor_timeout_seconds: u64,
    /// Seconds after a job ends before its executors delete its shuffle files (the last
    /// stage's files hold the result the client fetches after the job, so this must exceed
    /// the fetch).
    pub shuffle_cleanup_seconds: u64,
}

/// Runs a Ballista scheduler until the process is stopped.
#[cfg(feature = "cluster")]
pub fn run_scheduler(opts: &SchedulerOptions, extensions: &PlanExtensions) -> Result<(), String> {
    use ballista_scheduler::cluster::BallistaCluster;
    use ballista_scheduler::config::SchedulerConfig;
    let addr: std::net::SocketAddr = format!("{}:{}", opts.bind_host, opts.port)
        .parse()
        .map_err(|e| format!("--bind {} --port {}: {e}", opts.bind_host, opts.port))?;
    let config = SchedulerConfig {
        bind_host: opts.bind_host.clone(),
        bind_port: opts.port,
        external_host: opts
            .external_host
            .clone()
            .unwrap_or_else(|| if opts.bind_host == "0.0.0.0" { "localhost".into() } else { opts.bind_host.clone() }),
        task_max_failures: opts.task_max_failures,
        executor_timeout_seconds: opts.executor_timeout_seconds,
        no_executors_grace_period_seconds: opts.executor_timeout_seconds,
        expire_dead_executor_interval_seconds: opts.executor_timeout_seconds.clamp(1, 15),
        finished_job_data_clean_up_interval_seconds: opts.shuffle_cleanup_seconds,
        override_logical_codec: Some(codecs::LogicalCodec::new(extensions)),
        override_physical_codec: Some(codecs::PhysicalCodec::new(extensions)),
        ..Default::default()
    };
    runtime()?.block_on(async move {
        let cluster = BallistaCluster::new_from_config(&config).await.map_err(|e| e.to_string())?;
        eprintln!("caiac cluster scheduler: listening on {addr} (clients: --cluster df://HOST:{})", opts.port);
        ballista_scheduler::scheduler_process::start_server(cluster, addr, std::sync::Arc::new(config))
            .await
            .map_err(|e| format!("scheduler on {addr}: {e}"))
    })
}

/// Where an executor listens and which scheduler it joins.
#[derive(Debug, Clone)]
pub struct ExecutorOptions {
    pub scheduler_host: String,
    pub scheduler_port: u16,
    pub bind_host: String,
    /// The host name other machines reach this executor by (default: `bind_host`).
    pub external_host: Option<String>,
    /// Arrow Flight port (shuffle data) and gRPC port (tasks).
    pub port: u16,
    pub grpc_port: u16,
    /// Tasks run at once (0: every core).
    pub vcores: usize,
    /// Shuffle files (default: a temporary directory).
    pub work_dir: Option<String>,
    /// Seconds between heartbeats to the scheduler (below its executor timeout).
    pub heartbeat_seconds: u64,
}

/// Runs a Ballista executor until the process is stopped, with the function registry of our
/// client sessions (DataFusion's default functions, nested array functions included).
#[cfg(feature = "cluster")]
pub fn run_executor(opts: &ExecutorOptions, extensions: &PlanExtensions) -> Result<(), String> {
    use ballista_core::registry::BallistaFunctionRegistry;
    use ballista_executor::executor_process::{ExecutorProcessConfig, start_executor_process};
    use datafusion::execution::SessionStateBuilder;
    let registry = BallistaFunctionRegistry::from(&SessionStateBuilder::new().with_default_features().build());
    let config = ExecutorProcessConfig {
        bind_host: opts.bind_host.clone(),
        external_host: opts.external_host.clone(),
        port: opts.port,
        grpc_port: opts.grpc_port,
        scheduler_host: opts.scheduler_host.clone(),
        scheduler_port: opts.scheduler_port,
        vcores: opts.vcores,
        work_dir: opts.work_dir.clone(),
        executor_heartbeat_interval_seconds: opts.heartbeat_seconds,
        override_function_registry: Some(std::sync::Arc::new(registry)),
        override_logical_codec: Some(codecs::LogicalCodec::new(extensions)),
        override_physical_codec: Some(codecs::PhysicalCodec::new(extensions)),
        ..Default::default()
    };
    eprintln!(
        "caiac cluster executor: flight port {}, grpc port {}, joining the scheduler at {}:{}",
        opts.port, opts.grpc_port, opts.scheduler_host, opts.scheduler_port
    );
    runtime()?.block_on(async move {
        start_executor_process(std::sync::Arc::new(config)).await.map_err(|e| format!("executor: {e}"))
    })
}

#[cfg(not(feature = "cluster"))]
pub fn run_scheduler(_: &SchedulerOptions, _: &PlanExtensions) -> Result<(), String> {
    Err("this caiac was built without the `cluster` feature; build it with default features".into())
}

#[cfg(not(feature = "cluster"))]
pub fn run_executor(_: &ExecutorOptions, _: &PlanExtensions) -> Result<(), String> {
    Err("this caiac was built without the `cluster` feature; build it with default features".into())
}

#[cfg(feature = "cluster")]
fn runtime() -> Result<tokio::runtime::Runtime, String> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_stack_size(64 << 20)
        .build()
        .map_err(|e| format!("cannot start the async runtime: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cluster_urls_are_checked() {
        assert_eq!(parse_cluster_url("df://localhost:50050").unwrap(), "df://localhost:50050");
        assert!(parse_cluster_url("df://sched").is_ok());
        assert!(parse_cluster_url("localhost:50050").unwrap_err().contains("expected df://HOST:PORT"));
        assert!(parse_cluster_url("df://:50050").is_err());
        assert!(parse_cluster_url("df://h:http").unwrap_err().contains("port is not a number"));
        assert!(parse_cluster_url("df://127.0.0.1:0").unwrap_err().contains("port is not a number from 1"));
        assert!(parse_cluster_url("df://[::1]:50050").unwrap_err().contains("IPv6"));
        assert_eq!(host_port("sched").unwrap(), ("sched".to_string(), DEFAULT_SCHEDULER_PORT));
    }
}
