//! The Arrow materialization ([`super::materialize`]) as cluster tasks (docs/METHOD.md section
//! 11): with `--cluster` and no replay, the executors run the Arrow path's two passes over
//! their share of the files, and only donor slices cross the network.
//!
//! The job is one query over a table of our own, [`MaterializeTasks`], whose plan is
//! `SpliceExec <- RepartitionExec(hash of key) <- GatherExec`. Ballista cuts it into two
//! stages at the repartition:
//! 1. **gather** (one task per contiguous range of donor files): each task reads its donor
//!    files once and hands over the donor slices that every base file's windows need, each row
//!    keyed with the splice task of its base file ([`super::materialize::gather_task`]);
//! 2. **splice** (one task per contiguous range of base files): each task receives the slices
//!    of its base files, splices their windows and writes their segments of the table straight
//!    into the table's staging directory on the shared filesystem
//!    ([`super::materialize::splice_task`]), and answers with one row: the files it wrote and
//!    its counts, as JSON.
//!
//! The client lists those files in the table's manifest ([`TableWriter::add_files`]) and moves
//! the table into place, so the table is exactly what this process would write (the files are
//! cut at the same base-file boundaries and named the same). A task retried after a lost
//! executor writes the same files again under hidden names and renames them into place; a
//! failed job leaves nothing (the client's writer removes its staging directory).
//!
//! The shuffle key of a base file is a value that DataFusion's hash partitioning (which
//! Ballista's shuffle writers use, byte for byte) sends to the splice task that owns the file,
//! found by running the partitioner over candidate keys ([`route_keys`]).

use super::AugmentError;
use super::materialize::{MaterializeJob, MaterializeStats, TaskJob, gather_task, splice_task};
use crate::data::cluster::{PlanExtension, SqlEngine};
use crate::data::partition::partition_range;
use crate::data::table::{ManifestFile, TableWriter};
use arrow::array::{Array, ArrayRef, AsArray, RecordBatch, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use datafusion::catalog::{Session, TableProvider};
use datafusion::common::tree_node::TreeNodeRecursion;
use datafusion::datasource::TableType;
use datafusion::error::{DataFusionError, Result as DfResult};
use datafusion::execution::TaskContext;
use datafusion::logical_expr::Expr;
use datafusion::physical_expr::{EquivalenceProperties, Partitioning, PhysicalExpr};
use datafusion::physical_plan::execution_plan::{
    Boundedness, ChildrenPropertiesMode, EmissionType, ReplaceChildrenOptions,
};
use datafusion::physical_plan::expressions::Column;
use datafusion::physical_plan::repartition::{BatchPartitioner, RepartitionExec};
use datafusion::physical_plan::stream::RecordBatchStreamAdapter;
use datafusion::physical_plan::{
    DisplayAs, DisplayFormatType, Distribution, ExecutionPlan, PlanProperties, SendableRecordBatchStream,
};
use std::ops::Range;
use std::sync::Arc;

/// The name the client registers [`MaterializeTasks`] under.
const TABLE: &str = "caiac_materialize_tasks";
/// The first bytes of our encoded nodes (the rest is JSON).
const TAG: &[u8] = b"caiac.augment.materialize.v1:";
/// The shuffle key column of the gathered slices.
const KEY: &str = "splice_key";

/// What one splice task answers (the `result` column's JSON).
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct SpliceResult {
    /// The splice task's number.
    task: usize,
    files: Vec<ManifestFile>,
    windows: u64,
    rows: u64,
    swapped_entity_windows: u64,
    /// The task's phase times (read, take, splice, write), for the summary.
    seconds: [f64; 4],
}

/// The materialization job as a table: scanning it runs the gather and splice tasks; its rows
/// are the splice tasks' [`SpliceResult`]s.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct MaterializeTasks {
    job: TaskJob,
    /// Contiguous ranges of donor files (gather tasks) and of base files (splice tasks).
    donor_ranges: Vec<Range<usize>>,
    base_ranges: Vec<Range<usize>>,
    /// The schema of the gathered slices (with the key column first).
    slices: Schema,
}

impl MaterializeTasks {
    /// The tasks of `job` with at most `tasks` gather and `tasks` splice tasks over its `files`
    /// transitions files.
    fn new(job: TaskJob, files: usize, tasks: usize) -> Result<MaterializeTasks, AugmentError> {
        let n = tasks.clamp(1, files.max(1));
        let ranges: Vec<Range<usize>> = (0..n).map(|i| partition_range(files, i, n)).collect();
        let slice_schema = job.slice_schema()?;
        let mut fields = vec![Arc::new(Field::new(KEY, DataType::UInt32, false))];
        fields.extend(slice_schema.fields().iter().cloned());
        Ok(MaterializeTasks { job, donor_ranges: ranges.clone(), base_ranges: ranges, slices: Schema::new(fields) })
    }

    fn result_schema() -> SchemaRef {
        Arc::new(Schema::new(vec![Field::new("result", DataType::Utf8, false)]))
    }

    /// The splice task of base file `b`.
    fn splice_task_of(&self, b: usize) -> usize {
        self.base_ranges.iter().position(|r| r.contains(&b)).unwrap_or(0)
    }

    fn plan(&self) -> DfResult<Arc<dyn ExecutionPlan>> {
        let tasks = self.base_ranges.len();
        let keys = route_keys(tasks)?;
        let files = self.base_ranges.last().map_or(0, |r| r.end);
        let routes: Vec<u32> = (0..files).map(|b| keys[self.splice_task_of(b)]).collect();
        // Each gather task reads its donor range from a one-row partition of an in-memory
        // source: Ballista hands a task only its own partitions of a leaf it knows (and calls
        // `execute(0)` on what it hands over), so the range travels as data, not as the
        // partition number.
        let ranges = descriptor_schema();
        let partitions = (0..self.donor_ranges.len())
            .map(|g| {
                let r = &self.donor_ranges[g];
                let columns: Vec<ArrayRef> = vec![
                    Arc::new(UInt32Array::from(vec![g as u32])),
                    Arc::new(UInt32Array::from(vec![r.start as u32])),
                    Arc::new(UInt32Array::from(vec![r.end as u32])),
                ];
                Ok(vec![RecordBatch::try_new(ranges.clone(), columns)?])
            })
            .collect::<DfResult<Vec<_>>>()?;
        let descriptors = datafusion::datasource::memory::MemorySourceConfig::try_new_exec(&partitions, ranges, None)?;
        let gather = Arc::new(GatherExec::new(self.clone(), routes, descriptors));
        let key: Arc<dyn PhysicalExpr> = Arc::new(Column::new(KEY, 0));
        let shuffle = Arc::new(RepartitionExec::try_new(gather, Partitioning::Hash(vec![key], tasks))?);
        Ok(Arc::new(SpliceExec::new(self.clone(), shuffle)))
    }
}

/// The gather tasks' descriptors: task number and donor file range.
fn descriptor_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("gather_task", DataType::UInt32, false),
        Field::new("first_donor_file", DataType::UInt32, false),
        Field::new("end_donor_file", DataType::UInt32, false),
    ]))
}

/// The output row of the sentinel rows: every gather task sends each splice task one (its
/// `entity` the gather task's number), so a splice task learns which task it is from their
/// key and checks that every gather task's slices reached it.
const SENTINEL: u64 = u64::MAX;

/// The sentinel rows of gather task `g` for the splice tasks keyed `keys`.
fn sentinels(schema: &SchemaRef, keys: &[u32], g: usize) -> Result<RecordBatch, arrow::error::ArrowError> {
    let n = keys.len();
    let mut columns: Vec<ArrayRef> = vec![
        Arc::new(UInt32Array::from(keys.to_vec())),
        Arc::new(arrow::array::UInt64Array::from(vec![SENTINEL; n])),
        Arc::new(arrow::array::UInt16Array::from(vec![g as u16; n])),
    ];
    for field in schema.fields().iter().skip(3) {
        let DataType::FixedSizeList(item, width) = field.data_type() else {
            return Err(arrow::error::ArrowError::SchemaError(format!(
                "slice column {} is not a vector",
                field.name()
            )));
        };
        let zeros = arrow::array::UInt8Array::from(vec![0u8; n * *width as usize]);
        let values = arrow::compute::cast(&zeros, item.data_type())?;
        columns.push(Arc::new(arrow::array::FixedSizeListArray::try_new(item.clone(), *width, values, None)?));
    }
    RecordBatch::try_new(schema.clone(), columns)
}

/// Per splice task `p` of `tasks`, a key value that DataFusion's hash repartitioning into
/// `tasks` partitions sends to partition `p`.
fn route_keys(tasks: usize) -> DfResult<Vec<u32>> {
    let schema = Arc::new(Schema::new(vec![Field::new(KEY, DataType::UInt32, false)]));
    let key: Arc<dyn PhysicalExpr> = Arc::new(Column::new(KEY, 0));
    let mut keys: Vec<Option<u32>> = vec![None; tasks];
    let mut start = 0u32;
    while keys.iter().any(Option::is_none) {
        let candidates: ArrayRef = Arc::new(UInt32Array::from_iter_values(start..start + 4096));
        let batch = RecordBatch::try_new(schema.clone(), vec![candidates])?;
        let mut partitioner = BatchPartitioner::try_new(
            Partitioning::Hash(vec![key.clone()], tasks),
            datafusion::physical_plan::metrics::Time::new(),
            0,
            1,
        )?;
        partitioner.partition(batch, |p, part| {
            if keys[p].is_none() && part.num_rows() > 0 {
                keys[p] = Some(part.column(0).as_primitive::<arrow::datatypes::UInt32Type>().value(0));
            }
            Ok(())
        })?;
        start = start.checked_add(4096).ok_or_else(|| {
            DataFusionError::Internal(format!("no u32 key reaches every one of {tasks} hash partitions"))
        })?;
    }
    Ok(keys.into_iter().map(|k| k.expect("found")).collect())
}

#[async_trait::async_trait]
impl TableProvider for MaterializeTasks {
    fn schema(&self) -> SchemaRef {
        Self::result_schema()
    }

    fn table_type(&self) -> TableType {
        TableType::Base
    }

    async fn scan(
        &self,
        _state: &dyn Session,
        _projection: Option<&Vec<usize>>,
        _filters: &[Expr],
        _limit: Option<usize>,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        self.plan()
    }
}

fn properties(schema: SchemaRef, partitions: usize) -> Arc<PlanProperties> {
    Arc::new(PlanProperties::new(
        EquivalenceProperties::new(schema),
        Partitioning::UnknownPartitioning(partitions),
        EmissionType::Incremental,
        Boundedness::Bounded,
    ))
}

/// The one child of a node with one input (`replace_children`).
fn only_input(children: &mut Vec<Arc<dyn ExecutionPlan>>, node: &str) -> DfResult<Arc<dyn ExecutionPlan>> {
    match (children.pop(), children.is_empty()) {
        (Some(input), true) => Ok(input),
        _ => Err(DataFusionError::Internal(format!("{node} has one input"))),
    }
}

fn task_error(e: AugmentError) -> DataFusionError {
    DataFusionError::External(Box::new(e))
}

/// The error of a failed job: a task's own [`AugmentError`] where it ran in this process (it
/// names the file and what to do), else the engine's.
fn task_failure(e: DataFusionError) -> AugmentError {
    let e = match e {
        DataFusionError::External(inner) => match inner.downcast::<AugmentError>() {
            Ok(own) => return *own,
            Err(other) => DataFusionError::External(other),
        },
        e => e,
    };
    // Wrapped further by the engine: its message, as the user's to read.
    let own = match e.find_root() {
        DataFusionError::External(inner) => inner.downcast_ref::<AugmentError>().map(|a| a.to_string()),
        _ => None,
    };
    match own {
        Some(message) => AugmentError::Config(message),
        None => AugmentError::MaterializeTasks(e),
    }
}

/// The gather stage: over its input's partitions of one descriptor row each, partition `i`
/// is the gather task of the donor files its descriptor names; its rows are donor slices keyed
/// with `routes[b]` for base file `b`, then one sentinel row per splice task.
#[derive(Debug)]
struct GatherExec {
    tasks: MaterializeTasks,
    routes: Vec<u32>,
    input: Arc<dyn ExecutionPlan>,
    properties: Arc<PlanProperties>,
}

impl GatherExec {
    fn new(tasks: MaterializeTasks, routes: Vec<u32>, input: Arc<dyn ExecutionPlan>) -> Self {
        let partitions = input.properties().output_partitioning().partition_count();
        let properties = properties(Arc::new(tasks.slices.clone()), partitions);
        GatherExec { tasks, routes, input, properties }
    }
}

impl DisplayAs for GatherExec {
    fn fmt_as(&self, _: DisplayFormatType, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "GatherExec: donor files {:?}", self.tasks.donor_ranges)
    }
}

impl ExecutionPlan for GatherExec {
    fn name(&self) -> &str {
        "GatherExec"
    }
    fn properties(&self) -> &Arc<PlanProperties> {
        &self.properties
    }
    fn children(&self) -> Vec<&Arc<dyn ExecutionPlan>> {
        vec![&self.input]
    }
    fn benefits_from_input_partitioning(&self) -> Vec<bool> {
        vec![false]
    }
    fn apply_expressions(
        &self,
        _: &mut dyn FnMut(&Arc<dyn PhysicalExpr>) -> DfResult<TreeNodeRecursion>,
    ) -> DfResult<TreeNodeRecursion> {
        Ok(TreeNodeRecursion::Continue)
    }
    fn replace_children(
        self: Arc<Self>,
        mut children: Vec<Arc<dyn ExecutionPlan>>,
        _: ReplaceChildrenOptions,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        let input = only_input(&mut children, "GatherExec")?;
        Ok(Arc::new(GatherExec::new(self.tasks.clone(), self.routes.clone(), input)))
    }
    fn with_new_children(self: Arc<Self>, children: Vec<Arc<dyn ExecutionPlan>>) -> DfResult<Arc<dyn ExecutionPlan>> {
        self.replace_children(children, ReplaceChildrenOptions::new(ChildrenPropertiesMode::Recompute))
    }

    fn execute(&self, partition: usize, context: Arc<TaskContext>) -> DfResult<SendableRecordBatchStream> {
        let descriptors = self.input.execute(partition, context)?;
        let (job, routes, schema) = (self.tasks.job.clone(), self.routes.clone(), self.schema());
        let keys = route_keys(self.tasks.base_ranges.len())?;
        let mut builder = datafusion::physical_plan::stream::RecordBatchReceiverStreamBuilder::new(schema.clone(), 2);
        let tx = builder.tx();
        builder.spawn(async move {
            use futures::TryStreamExt;
            let descriptors: Vec<RecordBatch> = descriptors.try_collect().await?;
            for d in &descriptors {
                for row in 0..d.num_rows() {
                    let value =
                        |c: usize| d.column(c).as_primitive::<arrow::datatypes::UInt32Type>().value(row) as usize;
                    let (g, donors) = (value(0), value(1)..value(2));
                    let (job, routes, task_schema, task_tx) = (job.clone(), routes.clone(), schema.clone(), tx.clone());
                    datafusion::common::runtime::SpawnedTask::spawn_blocking(move || {
                        let (schema, tx) = (task_schema, task_tx);
                        let scratch =
                            std::env::temp_dir().join(format!("caiac-gather-{}-{g}-{}", std::process::id(), unique()));
                        let mut sink = |b: usize, section: RecordBatch| -> Result<(), AugmentError> {
                            let key: ArrayRef = Arc::new(UInt32Array::from(vec![routes[b]; section.num_rows()]));
                            let mut columns = vec![key];
                            columns.extend(section.columns().iter().cloned());
                            let keyed = RecordBatch::try_new(schema.clone(), columns)
                                .map_err(|e| AugmentError::Internal(format!("gathered slices: {e}")))?;
                            // A closed receiver: the query was cancelled; stop quietly.
                            let _ = tx.blocking_send(Ok(keyed));
                            Ok(())
                        };
                        gather_task(&job, donors, &scratch, &mut sink).map(|_| ()).map_err(task_error)
                    })
                    .join()
                    .await
                    .map_err(|e| DataFusionError::External(Box::new(e)))??;
                    let _ = tx.send(Ok(sentinels(&schema, &keys, g)?)).await;
                }
            }
            Ok(())
        });
        Ok(builder.build())
    }
}

/// The splice stage: each partition of its input holds the slices keyed for one splice task
/// `p` (which it learns from their key: Ballista hands a task its own input partition as
/// partition 0), the task of base files `base_ranges[p]`; it answers with one
/// [`SpliceResult`] row.
#[derive(Debug)]
struct SpliceExec {
    tasks: MaterializeTasks,
    input: Arc<dyn ExecutionPlan>,
    properties: Arc<PlanProperties>,
}

impl SpliceExec {
    fn new(tasks: MaterializeTasks, input: Arc<dyn ExecutionPlan>) -> Self {
        // One output partition per input partition (all of the shuffle's, or on an executor
        // the task's own).
        let partitions = input.properties().output_partitioning().partition_count();
        let properties = properties(MaterializeTasks::result_schema(), partitions);
        SpliceExec { tasks, input, properties }
    }
}

impl DisplayAs for SpliceExec {
    fn fmt_as(&self, _: DisplayFormatType, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "SpliceExec: base files {:?}", self.tasks.base_ranges)
    }
}

impl ExecutionPlan for SpliceExec {
    fn name(&self) -> &str {
        "SpliceExec"
    }
    fn properties(&self) -> &Arc<PlanProperties> {
        &self.properties
    }
    fn children(&self) -> Vec<&Arc<dyn ExecutionPlan>> {
        vec![&self.input]
    }
    fn required_input_distribution(&self) -> Vec<Distribution> {
        let key: Arc<dyn PhysicalExpr> = Arc::new(Column::new(KEY, 0));
        vec![Distribution::KeyPartitioned(vec![key])]
    }
    fn apply_expressions(
        &self,
        _: &mut dyn FnMut(&Arc<dyn PhysicalExpr>) -> DfResult<TreeNodeRecursion>,
    ) -> DfResult<TreeNodeRecursion> {
        Ok(TreeNodeRecursion::Continue)
    }
    fn replace_children(
        self: Arc<Self>,
        mut children: Vec<Arc<dyn ExecutionPlan>>,
        _: ReplaceChildrenOptions,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        let input = only_input(&mut children, "SpliceExec")?;
        Ok(Arc::new(SpliceExec::new(self.tasks.clone(), input)))
    }
    fn with_new_children(self: Arc<Self>, children: Vec<Arc<dyn ExecutionPlan>>) -> DfResult<Arc<dyn ExecutionPlan>> {
        self.replace_children(children, ReplaceChildrenOptions::new(ChildrenPropertiesMode::Recompute))
    }

    fn execute(&self, partition: usize, context: Arc<TaskContext>) -> DfResult<SendableRecordBatchStream> {
        let input = self.input.execute(partition, context)?;
        let (tasks, schema) = (self.tasks.clone(), self.schema());
        let result = async move {
            use futures::TryStreamExt;
            let keyed: Vec<RecordBatch> = input.try_collect().await?;
            let (p, slices) = tasks.received(&keyed)?;
            let Some(p) = p else {
                // No gather task sent this partition anything: no splice task's.
                return Ok(RecordBatch::new_empty(schema));
            };
            let (job, bases) = (tasks.job.clone(), tasks.base_ranges[p].clone());
            let (files, stats) =
                datafusion::common::runtime::SpawnedTask::spawn_blocking(move || splice_task(&job, bases, &slices))
                    .join()
                    .await
                    .map_err(|e| DataFusionError::External(Box::new(e)))?
                    .map_err(task_error)?;
            let result = SpliceResult {
                task: p,
                files,
                windows: stats.windows,
                rows: stats.rows,
                swapped_entity_windows: stats.swapped_entity_windows,
                seconds: [stats.read_seconds, stats.take_seconds, stats.splice_seconds, stats.write_seconds],
            };
            let json = serde_json::to_string(&result).map_err(|e| DataFusionError::Internal(e.to_string()))?;
            Ok(RecordBatch::try_new(schema, vec![Arc::new(StringArray::from(vec![json]))])?)
        };
        Ok(Box::pin(RecordBatchStreamAdapter::new(self.schema(), futures::stream::once(result))))
    }
}

impl MaterializeTasks {
    /// What a splice task received: its number (from the rows' key; `None` when nothing came)
    /// and the slices without the key column and the sentinels, after checking that every row
    /// has its key and that every gather task's sentinel came.
    fn received(&self, keyed: &[RecordBatch]) -> DfResult<(Option<usize>, Vec<RecordBatch>)> {
        let keys = route_keys(self.base_ranges.len())?;
        let mut task: Option<usize> = None;
        let mut gathered = vec![false; self.donor_ranges.len()];
        let mut slices = Vec::with_capacity(keyed.len());
        for batch in keyed.iter().filter(|b| b.num_rows() > 0) {
            let key = batch.column(0).as_primitive::<arrow::datatypes::UInt32Type>();
            for k in key.values().iter() {
                let p = keys.iter().position(|x| x == k);
                if p.is_none() || task.is_some_and(|t| Some(t) != p) {
                    return Err(DataFusionError::Internal(format!(
                        "a splice task received rows keyed {k}, which are not its own (keys {keys:?})"
                    )));
                }
                task = p;
            }
            let out_rows = batch.column(1).as_primitive::<arrow::datatypes::UInt64Type>();
            let entities = batch.column(2).as_primitive::<arrow::datatypes::UInt16Type>();
            let mut real = Vec::with_capacity(batch.num_rows());
            for r in 0..batch.num_rows() {
                if out_rows.value(r) == SENTINEL {
                    gathered[entities.value(r) as usize] = true;
                } else {
                    real.push(r as u32);
                }
            }
            let batch = arrow::compute::take_record_batch(batch, &UInt32Array::from(real))?;
            slices.push(batch.project(&(1..batch.num_columns()).collect::<Vec<_>>())?);
        }
        if task.is_some() && gathered.iter().any(|g| !g) {
            return Err(DataFusionError::Internal(format!(
                "a splice task did not receive every gather task's slices (from gather tasks {:?} only)",
                gathered.iter().enumerate().filter(|(_, g)| **g).map(|(i, _)| i).collect::<Vec<_>>()
            )));
        }
        Ok((task, slices))
    }
}

/// A number unique in this process (scratch directory names).
fn unique() -> u64 {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

/// The encoded forms of our nodes: the tag, then JSON of the table (and the gather's routes).
#[derive(serde::Serialize, serde::Deserialize)]
enum Node {
    Table(MaterializeTasks),
    Gather(MaterializeTasks, Vec<u32>),
    Splice(MaterializeTasks),
}

fn encode(node: &Node) -> DfResult<Vec<u8>> {
    let mut out = TAG.to_vec();
    serde_json::to_writer(&mut out, node).map_err(|e| DataFusionError::Internal(e.to_string()))?;
    Ok(out)
}

fn decode(buf: &[u8]) -> Option<DfResult<Node>> {
    let json = buf.strip_prefix(TAG)?;
    Some(serde_json::from_slice(json).map_err(|e| {
        DataFusionError::Internal(format!(
            "cannot decode a caiac materialization task ({e}); are the client, scheduler and executors the same caiac build?"
        ))
    }))
}

/// How [`MaterializeTasks`] and its execution plans travel to the cluster
/// ([`crate::stages::cluster_extensions`]).
#[derive(Debug)]
pub struct Extension;

impl PlanExtension for Extension {
    fn encode_table(&self, table: &dyn TableProvider) -> Option<DfResult<Vec<u8>>> {
        let t = (table as &dyn std::any::Any).downcast_ref::<MaterializeTasks>()?;
        Some(encode(&Node::Table(t.clone())))
    }
    fn decode_table(&self, buf: &[u8]) -> Option<DfResult<Arc<dyn TableProvider>>> {
        Some(match decode(buf)? {
            Ok(Node::Table(t)) => Ok(Arc::new(t)),
            Ok(_) => Err(DataFusionError::Internal("a caiac plan node where a table was expected".into())),
            Err(e) => Err(e),
        })
    }
    fn encode_plan(&self, plan: &dyn ExecutionPlan) -> Option<DfResult<Vec<u8>>> {
        if let Some(g) = plan.downcast_ref::<GatherExec>() {
            return Some(encode(&Node::Gather(g.tasks.clone(), g.routes.clone())));
        }
        let s = plan.downcast_ref::<SpliceExec>()?;
        Some(encode(&Node::Splice(s.tasks.clone())))
    }
    fn decode_plan(&self, buf: &[u8], inputs: &[Arc<dyn ExecutionPlan>]) -> Option<DfResult<Arc<dyn ExecutionPlan>>> {
        Some(match decode(buf)? {
            Ok(Node::Gather(t, routes)) => match inputs.first() {
                Some(input) => Ok(Arc::new(GatherExec::new(t, routes, input.clone()))),
                None => Err(DataFusionError::Internal("a caiac gather task without its input".into())),
            },
            Ok(Node::Splice(t)) => match inputs.first() {
                Some(input) => Ok(Arc::new(SpliceExec::new(t, input.clone()))),
                None => Err(DataFusionError::Internal("a caiac splice task without its input".into())),
            },
            Ok(Node::Table(_)) => Err(DataFusionError::Internal("a caiac table where a plan was expected".into())),
            Err(e) => Err(e),
        })
    }
}

/// Materializes `job` ([`MaterializeJob`]: its plan and table staged where every executor
/// reads and writes) as gather and splice tasks on `engine` (a cluster; in this process too,
/// which the tests use), with `files` transitions files.
pub fn materialize_tasks(
    job: &MaterializeJob,
    engine: &SqlEngine,
    files: usize,
    memory_limit: usize,
) -> Result<MaterializeStats, AugmentError> {
    let mut writer = TableWriter::create(job.out, super::COUNTERFACTUALS, job.schema.clone(), job.options)?;
    let task_job = TaskJob {
        spec: job.spec.clone(),
        data: std::path::absolute(job.data).map_err(crate::data::table::io_err(job.data))?,
        plan_dir: std::path::absolute(job.plan_dir).map_err(crate::data::table::io_err(job.plan_dir))?,
        window: job.window,
        schema: job.schema.as_ref().clone(),
        staging: std::path::absolute(writer.staging_dir()).map_err(crate::data::table::io_err(job.out))?,
        rows_per_file: job.options.rows_per_file,
        rows_per_group: job.options.rows_per_group,
    };
    let table = MaterializeTasks::new(task_job, files, engine.partitions)?;
    let splice_tasks = table.base_ranges.len();
    // One partition per splice task in every stage: DataFusion's optimizer would otherwise
    // repartition the shuffle to the session's count (the splice task checks it did not).
    let config = crate::data::sql::session_config().with_target_partitions(splice_tasks);
    let url = engine.url.clone();
    let results: Vec<RecordBatch> = crate::data::sql::block_on_engine(engine, async move {
        let ctx = match &url {
            None => crate::data::sql::bounded_session_with(memory_limit, config)?,
            Some(url) => {
                let config = crate::data::cluster::with_extensions(config, &crate::stages::cluster_extensions());
                crate::data::cluster::remote_session(url, config).await?
            }
        };
        ctx.register_table(TABLE, Arc::new(table))?;
        ctx.sql(&format!("SELECT result FROM {TABLE}")).await?.collect().await
    })
    .map_err(AugmentError::runtime)?
    .map_err(task_failure)?;
    let mut parts: Vec<SpliceResult> = Vec::new();
    for batch in &results {
        let column = batch.column(0).as_string::<i32>();
        for i in 0..column.len() {
            parts.push(serde_json::from_str(column.value(i)).map_err(|e| {
                AugmentError::Config(format!("internal error: a splice task's answer does not parse: {e}"))
            })?);
        }
    }
    // Every splice task answered once (each receives every gather task's sentinel, so none
    // can be silent).
    let mut answered: Vec<usize> = parts.iter().map(|p| p.task).collect();
    answered.sort_unstable();
    if answered != (0..splice_tasks).collect::<Vec<_>>() {
        return Err(AugmentError::Internal(format!(
            "the materialization's splice tasks answered as {answered:?}, expected each of 0..{splice_tasks} once; rerun augment"
        )));
    }
    let mut stats = MaterializeStats::default();
    let mut files: Vec<ManifestFile> = Vec::new();
    for p in parts {
        stats.windows += p.windows;
        stats.rows += p.rows;
        stats.swapped_entity_windows += p.swapped_entity_windows;
        stats.read_seconds += p.seconds[0];
        stats.take_seconds += p.seconds[1];
        stats.splice_seconds += p.seconds[2];
        stats.write_seconds += p.seconds[3];
        files.extend(p.files);
    }
    // Segment names sort in base-file order, and within a segment in write order.
    files.sort_by(|a, b| a.path.cmp(&b.path));
    writer.add_files(files)?;
    writer.set_stat("windows", stats.windows.into());
    writer.set_stat("swapped_entity_windows", stats.swapped_entity_windows.into());
    let clock = std::time::Instant::now();
    writer.finish()?;
    stats.write_seconds += clock.elapsed().as_secs_f64();
    Ok(stats)
}
