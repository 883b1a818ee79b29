//! Table directories: the on-disk form of every table the pipeline writes.
//!
//! A table is a directory of Parquet files plus a manifest, `_manifest.json` ([`MANIFEST`]):
//! - files are named `part-00000.parquet`, `part-00001.parquet`, ... in write order, so the
//!   same input gives the same names; a table written in segments (the counterfactuals, one
//!   segment per base file, which cluster tasks write side by side) names each segment's files
//!   `part-SSSSS-00000.parquet`, ... ([`TableWriter::start_segment`], [`TableWriter::segment`]);
//! - an episode never spans files, and row groups end on episode boundaries (several episodes
//!   per group), so a reader can split work by file or row group without cutting an episode;
//! - compression is zstd; the table's `caiac.*` schema metadata is also written as Parquet
//!   key-value metadata;
//! - the manifest lists each file with its row count, episode range and SHA-256, and the
//!   table's totals.
//!
//! Writes are atomic: everything goes into a hidden sibling `.NAME.tmp` directory, the
//! manifest is written last, and the directory is renamed into place under the output rule of
//! [`crate::output`]. A crash leaves the previous table (or nothing) at the final path;
//! the next writer removes the leftovers. [`Manifest::load`] checks what a manifest says of
//! itself (plain file names inside the table, listed once, totals that add up);
//! [`Manifest::load_verified`] also checks every file's SHA-256 and row count.

use arrow::array::{Array, RecordBatch, UInt64Array};
use arrow::datatypes::{Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_writer::{ArrowColumnChunk, ArrowColumnWriter, ArrowRowGroupWriterFactory, compute_leaves};
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use crate::output::sibling;
pub use crate::output::{OutputKind, OutputLock, check_output, move_into_place};

/// The manifest's file name. Its leading underscore makes pyarrow, polars and Hugging Face
/// `datasets` skip it when they read the table directory as a Parquet dataset.
pub const MANIFEST: &str = "_manifest.json";
/// The manifest's earlier name: still read, never written.
pub const LEGACY_MANIFEST: &str = "manifest.json";

/// Errors while writing or reading a table directory; each names the path.
#[derive(Debug, thiserror::Error)]
pub enum TableError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

/// Every table error is about an input or output path the user can inspect: a missing or
/// damaged table, a table of the wrong kind, or a directory that cannot be written.
impl crate::error::Blamed for TableError {
    fn blame(&self) -> crate::error::Blame {
        crate::error::Blame::User
    }
}

/// Maps an I/O error to a [`TableError`] naming `path`.
pub fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TableError + '_ {
    move |source| TableError::Io { path: path.to_path_buf(), source }
}
/// Maps a Parquet error to a [`TableError`] naming `path`.
pub fn pq_err(path: &Path) -> impl FnOnce(parquet::errors::ParquetError) -> TableError + '_ {
    move |source| TableError::Parquet { path: path.to_path_buf(), source }
}

/// One file of a table, as listed in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestFile {
    pub path: String,
    pub rows: u64,
    pub row_groups: u64,
    /// Number of distinct episodes in the file.
    pub episodes: u64,
    pub first_episode: u64,
    pub last_episode: u64,
    pub sha256: String,
}

/// The manifest ([`MANIFEST`]): what a complete table directory holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Table kind (`transitions`, `influence`, ...).
    pub table: String,
    /// The `caiac.*` metadata of the table's schema (schema version, env spec, source).
    pub metadata: BTreeMap<String, String>,
    pub rows: u64,
    pub episodes: u64,
    pub files: Vec<ManifestFile>,
    /// Free-form facts a stage records about its run (e.g. dropped episodes).
    #[serde(default)]
    pub stats: BTreeMap<String, serde_json::Value>,
    /// SHA-256 of the manifest's kind, metadata, totals and files as written
    /// ([`Manifest::sealed`]): a manifest edited afterwards (a file entry deleted with the
    /// totals made to agree, a relabelled kind) is refused. Absent in manifests of earlier
    /// versions, which are checked without it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checksum: Option<String>,
}

impl Manifest {
    /// The content hash of the `table` this table was computed from, as its metadata records.
    pub fn derived_from(&self, table: &str) -> Option<&str> {
        self.metadata.get(&caiac_schemas::metadata::derived_from(table)).map(String::as_str)
    }

    /// Checks that this table (at `dir`) was computed from the `table` whose content hash is
    /// `hash` (at `source`): joining tables of different datasets would match rows by accident.
    pub fn check_derived_from(&self, dir: &Path, table: &str, hash: &str, source: &Path) -> Result<(), TableError> {
        match self.derived_from(table) {
            Some(h) if h == hash => Ok(()),
            recorded => Err(TableError::Invalid {
                path: dir.to_path_buf(),
                message: format!(
                    "was computed from the {table} table with content hash {}, expected {hash} (that of {}); pass the tables of one dataset, or redo this one",
                    recorded.unwrap_or("(not recorded)"),
                    source.display()
                ),
            }),
        }
    }

    /// Checks that the table is of kind `table` (`transitions`, `counterfactuals`, ...), so a
    /// table of another kind is refused by name instead of failing on a missing column.
    pub fn check_table(&self, table: &str, dir: &Path) -> Result<(), TableError> {
        if self.table != table {
            return Err(TableError::Invalid {
                path: dir.to_path_buf(),
                message: format!("is a `{}` table, expected `{table}`; pass the right table directory", self.table),
            });
        }
        Ok(())
    }

    /// Checks that the table was written for this env spec (its content hash), so a table of
    /// another environment is refused instead of misread.
    pub fn check_spec(&self, spec: &caiac_schemas::EnvSpec, dir: &Path) -> Result<(), TableError> {
        let hash = self.metadata.get(caiac_schemas::metadata::ENV_HASH);
        if hash != Some(&spec.content_hash()) {
            return Err(TableError::Invalid {
                path: dir.to_path_buf(),
                message: format!(
                    "the table was written for env spec `{}` (hash {}), not for `{}` as loaded now; pass the spec it was made with or redo the table",
                    self.metadata.get(caiac_schemas::metadata::ENV_NAME).map(String::as_str).unwrap_or("?"),
                    hash.map(String::as_str).unwrap_or("none"),
                    spec.name
                ),
            });
        }
        Ok(())
    }

    /// Reads the manifest of `dir` and checks what it says of itself. A directory without one
    /// is not a complete table.
    pub fn load(dir: &Path) -> Result<Manifest, TableError> {
        let path = if !dir.join(MANIFEST).exists() && dir.join(LEGACY_MANIFEST).exists() {
            dir.join(LEGACY_MANIFEST)
        } else {
            dir.join(MANIFEST)
        };
        let text = std::fs::read_to_string(&path).map_err(|source| TableError::Io {
            path: path.clone(),
            source: std::io::Error::new(
                source.kind(),
                format!("{source}: not a complete table directory (was the stage that writes it run?)"),
            ),
        })?;
        let manifest: Manifest = serde_json::from_str(&text)
            .map_err(|e| TableError::Invalid { path: path.clone(), message: format!("not a valid manifest: {e}") })?;
        manifest.check_listing(&path)?;
        Ok(manifest)
    }

    /// Checks what the manifest says of itself: every file a plain `.parquet` name inside the
    /// table's own directory (a path is never followed out of the table), listed once, and the
    /// totals the sums of the files' counts.
    fn check_listing(&self, path: &Path) -> Result<(), TableError> {
        let invalid = |message: String| Err(TableError::Invalid { path: path.to_path_buf(), message });
        let mut seen = std::collections::BTreeSet::new();
        for f in &self.files {
            if !crate::output::is_plain_name(&f.path) || !f.path.ends_with(".parquet") {
                return invalid(format!(
                    "lists the file `{}`: a table's files are plain `.parquet` names inside its own directory; the manifest was edited or is not ours, redo the stage that wrote it",
                    f.path
                ));
            }
            if !seen.insert(f.path.as_str()) {
                return invalid(format!("lists the file `{}` twice; redo the stage that wrote the table", f.path));
            }
        }
        // Tables keyed by base episode hold increasing episode ranges, file after file: readers
        // find an episode's file by binary search.
        if matches!(self.table.as_str(), "transitions" | "influence") {
            for (prev, f) in self.files.iter().zip(self.files.iter().skip(1)) {
                if f.first_episode > f.last_episode || f.first_episode <= prev.last_episode {
                    return invalid(format!(
                        "lists `{}` (episodes {}..={}) after `{}` (episodes up to {}): a table's files hold increasing episode ranges; the manifest was edited, redo the stage that wrote it",
                        f.path, f.first_episode, f.last_episode, prev.path, prev.last_episode
                    ));
                }
            }
        }
        if let Some(recorded) = &self.checksum
            && *recorded != self.listing_checksum()
        {
            return invalid(
                "was edited after caiac wrote it (its checksum does not match its contents); redo the stage that wrote the table".into(),
            );
        }
        let (rows, episodes) =
            (self.files.iter().map(|f| f.rows).sum::<u64>(), self.files.iter().map(|f| f.episodes).sum::<u64>());
        if (rows, episodes) != (self.rows, self.episodes) {
            return invalid(format!(
                "says {} rows in {} episodes, but its files list {rows} rows in {episodes} episodes; the manifest was edited, redo the stage that wrote the table",
                self.rows, self.episodes
            ));
        }
        Ok(())
    }

    /// Whether `dir` holds a complete table (a manifest).
    pub fn exists(dir: &Path) -> bool {
        dir.join(MANIFEST).is_file() || dir.join(LEGACY_MANIFEST).is_file()
    }

    /// Loads the manifest of `dir` and checks every listed file against it (present, and its
    /// SHA-256 as recorded; files hashed in parallel): a truncated, bit-flipped, deleted or
    /// swapped part is refused, naming the file, instead of being read.
    pub fn load_verified(dir: &Path) -> Result<Manifest, TableError> {
        use rayon::prelude::*;
        let manifest = Manifest::load(dir)?;
        manifest.files.par_iter().try_for_each(|f| {
            let path = dir.join(&f.path);
            if !path.is_file() {
                return Err(TableError::Invalid {
                    path,
                    message: "listed in the manifest but missing; the table is damaged, redo the stage that wrote it".into(),
                });
            }
            let found = verified_sha256(&path)?;
            if found != f.sha256 {
                return Err(TableError::Invalid {
                    path,
                    message: format!(
                        "SHA-256 {found} differs from the manifest's {}: the file was changed or replaced; redo the stage that wrote it",
                        f.sha256
                    ),
                });
            }
            let rows = parquet_rows(&path)?;
            if rows != f.rows {
                return Err(TableError::Invalid {
                    path,
                    message: format!(
                        "holds {rows} rows where the manifest lists {}: the manifest was edited; redo the stage that wrote the table",
                        f.rows
                    ),
                });
            }
            Ok(())
        })?;
        Ok(manifest)
    }

    /// The checksum of what the manifest says the table is: its kind, metadata, totals and
    /// files, in their canonical JSON form. `stats` (free-form facts, floats among them) is left
    /// out: serde_json's float parsing does not promise to read back every float bit for bit.
    fn listing_checksum(&self) -> String {
        let listing = (&self.table, &self.metadata, self.rows, self.episodes, &self.files);
        hex::encode(Sha256::digest(serde_json::to_string(&listing).expect("manifest serializes")))
    }

    /// The manifest with its checksum set: how writers finish a manifest.
    pub fn sealed(mut self) -> Manifest {
        self.checksum = Some(self.listing_checksum());
        self
    }

    /// SHA-256 over the file hashes: identifies the table's content.
    pub fn content_hash(&self) -> String {
        let mut h = Sha256::new();
        for f in &self.files {
            h.update(f.path.as_bytes());
            h.update(f.sha256.as_bytes());
        }
        hex::encode(h.finalize())
    }

    /// Paths of the table's files, in order.
    pub fn file_paths(&self, dir: &Path) -> Vec<PathBuf> {
        self.files.iter().map(|f| dir.join(&f.path)).collect()
    }
}

/// The row count a Parquet file's footer records.
fn parquet_rows(path: &Path) -> Result<u64, TableError> {
    use parquet::file::reader::FileReader;
    let file = File::open(path).map_err(io_err(path))?;
    let reader = parquet::file::reader::SerializedFileReader::new(file).map_err(pq_err(path))?;
    Ok(reader.metadata().file_metadata().num_rows().max(0) as u64)
}

/// Sizing of a table's files and row groups.
#[derive(Debug, Clone, Copy)]
pub struct TableOptions {
    /// Start a new file once the current one holds at least this many rows.
    pub rows_per_file: usize,
    /// End a row group once it holds at least this many rows (on an episode boundary).
    pub rows_per_group: usize,
}

impl Default for TableOptions {
    fn default() -> Self {
        TableOptions { rows_per_file: 1_000_000, rows_per_group: 64 * 1024 }
    }
}

struct OpenFile {
    name: String,
    /// Where the file is written until it is closed: `name` itself, or for a segment writer a
    /// hidden name of its own ([`TableWriter::segment`]), renamed to `name` when complete.
    writing: PathBuf,
    writer: SerializedFileWriter<BufWriter<File>>,
    /// Column writers for each new row group, with the file's properties.
    factory: ArrowRowGroupWriterFactory,
    /// The open row group's column writers, grouped by top-level field, and its row count.
    /// Each batch is encoded into them as it arrives, so no batch is kept.
    group: Option<Vec<Vec<ArrowColumnWriter>>>,
    group_rows: usize,
    rows: u64,
    episodes: u64,
    first_episode: u64,
    last_episode: Option<u64>,
}

/// What a writer thread receives ([`TableWriter::write_received`]): a batch, or the start of a
/// segment.
pub enum Piece {
    Batch(RecordBatch),
    Segment(String),
}

impl From<RecordBatch> for Piece {
    fn from(batch: RecordBatch) -> Piece {
        Piece::Batch(batch)
    }
}

/// Writes one table directory atomically. Feed it batches of whole episodes, in episode order.
pub struct TableWriter {
    table: String,
    final_dir: PathBuf,
    tmp_dir: PathBuf,
    schema: SchemaRef,
    props: WriterProperties,
    options: TableOptions,
    open: Option<OpenFile>,
    files: Vec<ManifestFile>,
    stats: BTreeMap<String, serde_json::Value>,
    /// File names are `{prefix}-{n:05}.parquet`, `n` counting from the segment's first file
    /// (`files[segment_start]`); `part` and 0 for a table written in one piece.
    prefix: String,
    segment_start: usize,
    /// A table's writer owns `tmp_dir`; a segment writer ([`TableWriter::segment`]) writes
    /// files into another writer's and, dropped unfinished, removes only its own.
    owns_dir: bool,
    finished: bool,
    /// Held from the output check until the table is in place (or the writer is dropped).
    _lock: Option<OutputLock>,
}

impl TableWriter {
    /// Starts writing the table `table` at `dir`. Nothing appears at `dir` until
    /// [`TableWriter::finish`]; leftovers of an interrupted earlier write are removed.
    pub fn create(dir: &Path, table: &str, schema: SchemaRef, options: TableOptions) -> Result<Self, TableError> {
        let lock = check_output(dir, OutputKind::Table(table), &[])?;
        if options.rows_per_file == 0 || options.rows_per_group == 0 {
            return Err(TableError::Invalid {
                path: dir.to_path_buf(),
                message: "--rows-per-file and --rows-per-group must be at least 1".into(),
            });
        }
        // Files are cut where a row group ends: a group larger than a file would ignore
        // `rows_per_file`.
        let options = TableOptions { rows_per_group: options.rows_per_group.min(options.rows_per_file), ..options };
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io_err(parent))?;
        }
        let tmp_dir = sibling(dir, "tmp");
        for stale in [&tmp_dir, &sibling(dir, "old")] {
            if stale.exists() {
                std::fs::remove_dir_all(stale).map_err(io_err(stale))?;
            }
        }
        std::fs::create_dir_all(&tmp_dir).map_err(io_err(&tmp_dir))?;
        let props = writer_properties(&schema);
        Ok(TableWriter {
            table: table.to_string(),
            final_dir: dir.to_path_buf(),
            tmp_dir,
            schema,
            props,
            options,
            open: None,
            files: Vec::new(),
            stats: BTreeMap::new(),
            prefix: "part".into(),
            segment_start: 0,
            owns_dir: true,
            finished: false,
            _lock: Some(lock),
        })
    }

    /// A writer of one segment of a table whose writer staged at `staging`
    /// ([`TableWriter::staging_dir`]), for a task that writes its part of the table beside
    /// others (a cluster task, on a shared filesystem): its files are `{prefix}-00000.parquet`,
    /// ..., each written under a hidden name of this writer's and renamed when complete, so a
    /// retried task never leaves half a file under a listed name. [`TableWriter::finish_segment`]
    /// returns their manifest entries for the table's writer ([`TableWriter::add_files`]).
    /// `staging` must exist: a table's writer that gave up has removed it, and a late task
    /// then fails instead of writing into a new directory.
    pub fn segment(staging: &Path, schema: SchemaRef, options: TableOptions, prefix: &str) -> Result<Self, TableError> {
        if !staging.is_dir() {
            return Err(TableError::Invalid {
                path: staging.to_path_buf(),
                message: "the table's staging directory is gone (its writer stopped); nothing was written".into(),
            });
        }
        let props = writer_properties(&schema);
        Ok(TableWriter {
            table: String::new(),
            final_dir: staging.to_path_buf(),
            tmp_dir: staging.to_path_buf(),
            schema,
            props,
            options: TableOptions { rows_per_group: options.rows_per_group.min(options.rows_per_file), ..options },
            open: None,
            files: Vec::new(),
            stats: BTreeMap::new(),
            prefix: prefix.to_string(),
            segment_start: 0,
            owns_dir: false,
            finished: false,
            _lock: None,
        })
    }

    /// Ends the open file; the files that follow are named `{prefix}-00000.parquet`, ...
    pub fn start_segment(&mut self, prefix: &str) -> Result<(), TableError> {
        self.close_file()?;
        self.prefix = prefix.to_string();
        self.segment_start = self.files.len();
        Ok(())
    }

    /// Closes a segment writer's last file and returns the manifest entries of its files.
    pub fn finish_segment(mut self) -> Result<Vec<ManifestFile>, TableError> {
        self.close_file()?;
        self.finished = true;
        Ok(std::mem::take(&mut self.files))
    }

    /// The directory this table is staged in until [`TableWriter::finish`].
    pub fn staging_dir(&self) -> &Path {
        &self.tmp_dir
    }

    /// Lists files that segment writers wrote into this table's staging directory, after the
    /// files written so far; each must be a plain name present there. Anything else in the
    /// staging directory (the hidden files of a task that was lost mid-file) is removed: the
    /// table is exactly what its manifest lists.
    pub fn add_files(&mut self, files: Vec<ManifestFile>) -> Result<(), TableError> {
        self.close_file()?;
        for f in &files {
            let path = self.tmp_dir.join(&f.path);
            if !crate::output::is_plain_name(&f.path) || !path.is_file() {
                return Err(TableError::Invalid {
                    path,
                    message: "a task reported this file as written, but the staging directory does not hold it".into(),
                });
            }
        }
        self.files.extend(files);
        let listed: std::collections::HashSet<&str> = self.files.iter().map(|f| f.path.as_str()).collect();
        let entries = std::fs::read_dir(&self.tmp_dir).map_err(io_err(&self.tmp_dir))?;
        for entry in entries {
            let entry = entry.map_err(io_err(&self.tmp_dir))?;
            let name = entry.file_name();
            if !listed.contains(name.to_string_lossy().as_ref()) {
                std::fs::remove_file(entry.path()).map_err(io_err(&entry.path()))?;
            }
        }
        Ok(())
    }

    pub fn schema(&self) -> &SchemaRef {
        &self.schema
    }

    /// Records a fact about the run in the manifest's `stats`.
    pub fn set_stat(&mut self, key: &str, value: serde_json::Value) {
        self.stats.insert(key.to_string(), value);
    }

    /// Writes a batch sorted by episode, continuing the previous batch's last episode or
    /// starting later ones. The batch's schema must be the table's. An episode never spans two
    /// files: a file is only closed where an episode ends. A batch larger than a row group is
    /// written in slices of about `rows_per_group` rows cut at episode boundaries, so row
    /// groups and files keep their sizes and the writer buffers one row group at most.
    pub fn write_episodes(&mut self, batch: &RecordBatch) -> Result<(), TableError> {
        if batch.num_rows() == 0 {
            return Ok(());
        }
        if batch.schema().fields() != self.schema.fields() {
            return Err(TableError::Invalid {
                path: self.final_dir.clone(),
                message: format!(
                    "internal error: batch schema {:?} differs from the table schema {:?}",
                    batch.schema(),
                    self.schema
                ),
            });
        }
        let episodes = batch
            .column_by_name("episode")
            .and_then(|c| c.as_any().downcast_ref::<UInt64Array>())
            .ok_or_else(|| TableError::Invalid {
                path: self.final_dir.clone(),
                message: "internal error: table batches need a non-null u64 `episode` column".into(),
            })?
            .clone();
        let (n, group) = (batch.num_rows(), self.options.rows_per_group.max(1));
        let mut start = 0;
        while start < n {
            let mut end = (start + group).min(n);
            while end < n && episodes.value(end) == episodes.value(end - 1) {
                end += 1;
            }
            self.write_slice(&batch.slice(start, end - start), &episodes.slice(start, end - start))?;
            start = end;
        }
        Ok(())
    }

    /// Writes whole episodes that fit about one row group (the first may continue the open
    /// file's last episode, which then keeps the file open).
    fn write_slice(&mut self, batch: &RecordBatch, episodes: &UInt64Array) -> Result<(), TableError> {
        if self
            .open
            .as_ref()
            .is_some_and(|f| f.rows >= self.options.rows_per_file as u64 && f.last_episode != Some(episodes.value(0)))
        {
            self.close_file()?;
        }
        if self.open.is_none() {
            let name = format!("{}-{:05}.parquet", self.prefix, self.files.len() - self.segment_start);
            self.open = Some(self.open_file(name, episodes.value(0))?);
        }
        let rows_per_group = self.options.rows_per_group;
        let open = self.open.as_mut().expect("file is open");
        let path = open.writing.clone();
        for e in episodes.values().iter() {
            if open.last_episode != Some(*e) {
                open.episodes += 1;
                open.last_episode = Some(*e);
            }
        }
        encode_into_group(open, &self.schema, batch).map_err(pq_err(&path))?;
        open.rows += batch.num_rows() as u64;
        if open.group_rows >= rows_per_group {
            close_row_group(open).map_err(pq_err(&path))?;
        }
        Ok(())
    }

    /// Creates file `name` in the temporary directory, with the table's schema and properties
    /// (the Arrow schema is embedded in the footer as [`ArrowWriter`] does).
    fn open_file(&self, name: String, first_episode: u64) -> Result<OpenFile, TableError> {
        let path = if self.owns_dir {
            self.tmp_dir.join(&name)
        } else {
            // Unique to this writer: a retry of the same task on another executor may write the
            // same file at the same time.
            static WRITERS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
            let n = WRITERS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
            self.tmp_dir.join(format!(".{name}.{}-{}-{n}.writing", host.trim(), std::process::id()))
        };
        let file = File::create(&path).map_err(io_err(&path))?;
        let (writer, factory) =
            ArrowWriter::try_new(BufWriter::new(file), self.schema.clone(), Some(self.props.clone()))
                .and_then(ArrowWriter::into_serialized_writer)
                .map_err(pq_err(&path))?;
        Ok(OpenFile {
            name,
            writing: path,
            writer,
            factory,
            group: None,
            group_rows: 0,
            rows: 0,
            episodes: 0,
            first_episode,
            last_episode: None,
        })
    }

    fn close_file(&mut self) -> Result<(), TableError> {
        let Some(mut open) = self.open.take() else { return Ok(()) };
        let path = open.writing.clone();
        close_row_group(&mut open).map_err(pq_err(&path))?;
        let meta = open.writer.close().map_err(pq_err(&path))?;
        let sha256 = sha256_file(&path)?;
        let final_path = self.tmp_dir.join(&open.name);
        if path != final_path {
            std::fs::rename(&path, &final_path).map_err(io_err(&final_path))?;
        }
        self.files.push(ManifestFile {
            path: open.name,
            rows: open.rows,
            row_groups: meta.num_row_groups() as u64,
            episodes: open.episodes,
            first_episode: open.first_episode,
            last_episode: open.last_episode.unwrap_or(open.first_episode),
            sha256,
        });
        Ok(())
    }

    /// Closes the last file, writes the manifest and moves the table into place, replacing a
    /// previous table at the same path.
    pub fn finish(mut self) -> Result<Manifest, TableError> {
        if !self.owns_dir {
            return Err(TableError::Invalid {
                path: self.tmp_dir.clone(),
                message: "internal error: a segment writer is finished with finish_segment".into(),
            });
        }
        if self.open.is_none() && self.files.is_empty() {
            // An empty table still gets one file: it carries the schema for readers (SQL).
            self.open = Some(self.open_file("part-00000.parquet".to_string(), 0)?);
        }
        self.close_file()?;
        let manifest = Manifest {
            table: self.table.clone(),
            metadata: self.schema.metadata().iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
            rows: self.files.iter().map(|f| f.rows).sum(),
            episodes: self.files.iter().map(|f| f.episodes).sum(),
            files: std::mem::take(&mut self.files),
            stats: std::mem::take(&mut self.stats),
            checksum: None,
        }
        .sealed();
        let mpath = self.tmp_dir.join(MANIFEST);
        let text = serde_json::to_string_pretty(&manifest).expect("manifest serializes");
        std::fs::write(&mpath, text + "\n").map_err(io_err(&mpath))?;
        move_into_place(&self.tmp_dir, &self.final_dir, OutputKind::Table(&self.table))?;
        Ok(manifest)
    }

    /// Runs `produce` on the calling thread while a writer thread feeds the batches it sends
    /// to [`TableWriter::write_episodes`] (and starts the segments it sends, [`Piece`]), so
    /// encoding one batch overlaps producing the next (at most one batch waits in between). A
    /// send fails once the writer has stopped on an error; `produce` should then return, and
    /// that error is reported before any of `produce`'s own. Returns the writer, still to be
    /// finished, and the seconds spent writing.
    pub fn write_behind<T: Into<Piece> + Send, E: From<TableError>>(
        self,
        produce: impl FnOnce(&std::sync::mpsc::SyncSender<T>) -> Result<(), E>,
    ) -> Result<(TableWriter, f64), E> {
        std::thread::scope(|scope| {
            let (tx, rx) = std::sync::mpsc::sync_channel::<T>(1);
            let writing = scope.spawn(move || self.write_received(rx));
            let produced = produce(&tx);
            drop(tx);
            let written = writing.join().expect("the writer thread does not panic")?;
            produced?;
            Ok(written)
        })
    }

    /// Writes every batch `rx` receives ([`TableWriter::write_episodes`]), and starts every
    /// segment it receives ([`TableWriter::start_segment`]), until all its senders are
    /// dropped, for a writer thread; returns the writer, still to be finished, and the seconds
    /// spent writing. On an error it returns at once: the senders' next send fails.
    pub fn write_received<T: Into<Piece>>(
        mut self,
        rx: std::sync::mpsc::Receiver<T>,
    ) -> Result<(TableWriter, f64), TableError> {
        let mut seconds = 0.0;
        for piece in rx {
            let clock = std::time::Instant::now();
            match piece.into() {
                Piece::Batch(batch) => self.write_episodes(&batch)?,
                Piece::Segment(prefix) => self.start_segment(&prefix)?,
            }
            seconds += clock.elapsed().as_secs_f64();
        }
        Ok((self, seconds))
    }

    /// Drops everything written so far; the final path is left untouched.
    pub fn abort(mut self) {
        if self.owns_dir {
            self.open = None;
            let _ = std::fs::remove_dir_all(&self.tmp_dir);
        }
    }
}

impl Drop for TableWriter {
    fn drop(&mut self) {
        if !self.owns_dir {
            // A segment writer dropped unfinished removes its own files only.
            if let Some(open) = self.open.take() {
                let _ = std::fs::remove_file(&open.writing);
            }
            if !self.finished {
                for f in &self.files {
                    let _ = std::fs::remove_file(self.tmp_dir.join(&f.path));
                }
            }
            return;
        }
        // A writer dropped without `finish` (an error unwound past it) leaves no partial table.
        if self.tmp_dir.exists() {
            self.open = None;
            let _ = std::fs::remove_dir_all(&self.tmp_dir);
        }
    }
}

/// Whether to split work over rayon's threads here: not when already on one of them. There
/// the caller's own parallelism (one task per file, say) occupies the pool, and a worker
/// waiting for its nested tasks would run other queued outer tasks meanwhile, holding several
/// of their inputs at once.
fn split_work() -> bool {
    rayon::current_thread_index().is_none()
}

/// `items.map(f)`, in parallel unless [`split_work`] says not to; results in item order.
fn map_columns<T: Send, R: Send>(items: Vec<T>, f: impl Fn(T) -> R + Sync + Send) -> Vec<R> {
    use rayon::prelude::*;
    if split_work() { items.into_par_iter().map(f).collect() } else { items.into_iter().map(f).collect() }
}

/// Encodes `batch` into the open row group of `open` (starting one if none is open), each
/// top-level field's columns on its own rayon task: its values, levels and pages are encoded
/// independently of the other columns'. Encoding is most of the cost of writing a table (the
/// fixed-size-list state columns carry repetition and definition levels for every value).
///
/// The calling thread blocks until the pool has encoded the batch, so a thread that feeds this
/// writer must not hold the only rayon thread (e.g. a producer running inside a one-thread
/// `install` while the writer runs elsewhere).
fn encode_into_group(
    open: &mut OpenFile,
    schema: &SchemaRef,
    batch: &RecordBatch,
) -> Result<(), parquet::errors::ParquetError> {
    if open.group.is_none() {
        let writers = open.factory.create_column_writers(open.writer.flushed_row_groups().len())?;
        // The Parquet leaves of each top-level Arrow field (one for every caiac column; a
        // struct column would have several), in schema order.
        let descr = open.writer.schema_descr();
        let mut per_field: Vec<Vec<ArrowColumnWriter>> = (0..schema.fields().len()).map(|_| Vec::new()).collect();
        for (leaf, writer) in writers.into_iter().enumerate() {
            per_field[descr.get_column_root_idx(leaf)].push(writer);
        }
        open.group = Some(per_field);
    }
    let group = open.group.as_mut().expect("row group is open");
    let encode = |(f, writers): (usize, &mut Vec<ArrowColumnWriter>)| -> Result<(), parquet::errors::ParquetError> {
        for (writer, leaf) in writers.iter_mut().zip(compute_leaves(&schema.fields()[f], batch.column(f))?) {
            writer.write(&leaf)?;
        }
        Ok(())
    };
    map_columns(group.iter_mut().enumerate().collect(), encode).into_iter().collect::<Result<(), _>>()?;
    open.group_rows += batch.num_rows();
    Ok(())
}

/// Ends the open row group (if any): its column chunks are closed (flushing their last pages,
/// in parallel) and appended to the file in schema order. The bytes are the same as
/// [`ArrowWriter`]'s for the same batches and cuts, whatever the number of threads.
fn close_row_group(open: &mut OpenFile) -> Result<(), parquet::errors::ParquetError> {
    let Some(group) = open.group.take() else { return Ok(()) };
    open.group_rows = 0;
    let close = |writers: Vec<ArrowColumnWriter>| {
        writers.into_iter().map(ArrowColumnWriter::close).collect::<Result<Vec<ArrowColumnChunk>, _>>()
    };
    let chunks: Vec<Vec<ArrowColumnChunk>> = map_columns(group, close).into_iter().collect::<Result<_, _>>()?;
    let mut row_group = open.writer.next_row_group()?;
    for chunk in chunks.into_iter().flatten() {
        chunk.append_to_row_group(&mut row_group)?;
    }
    row_group.close()?;
    Ok(())
}

/// Parquet writer settings of every table file: zstd level 1 (level 3 was about half again as
/// slow to write in `caiac bench augment`), the schema's `caiac.*` metadata as
/// key-value metadata (sorted, so files are byte-identical for identical input), and row
/// groups ended by the writer on episode boundaries (the row-count limit is only a backstop).
///
/// Floating-point columns (states, actions, goals, scores) are written without a dictionary
/// and with the BYTE_STREAM_SPLIT encoding: their values are nearly all distinct, so a
/// dictionary is built, hashed and then abandoned for every column chunk, while splitting the
/// bytes of each value into streams lets zstd find the shared exponent bytes (measured with
/// `caiac bench augment`; docs/BENCHMARKS.md).
pub fn writer_properties(schema: &SchemaRef) -> WriterProperties {
    let mut kv: Vec<_> = schema.metadata().iter().collect();
    kv.sort();
    let mut builder = WriterProperties::builder();
    if let Ok(parquet_schema) = parquet::arrow::ArrowSchemaConverter::new().convert(schema) {
        for column in parquet_schema.columns() {
            if matches!(column.physical_type(), parquet::basic::Type::FLOAT | parquet::basic::Type::DOUBLE) {
                builder = builder
                    .set_column_dictionary_enabled(column.path().clone(), false)
                    .set_column_encoding(column.path().clone(), parquet::basic::Encoding::BYTE_STREAM_SPLIT);
            }
        }
    }
    builder
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(1).expect("valid zstd level")))
        .set_max_row_group_row_count(Some(usize::MAX / 2))
        .set_key_value_metadata(Some(kv.into_iter().map(|(k, v)| KeyValue::new(k.clone(), v.clone())).collect()))
        .set_created_by(format!("caiac {}", env!("CARGO_PKG_VERSION")))
        .build()
}

/// SHA-256 of a file's bytes, hex-encoded.
pub fn sha256_file(path: &Path) -> Result<String, TableError> {
    let mut f = File::open(path).map_err(io_err(path))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(io_err(path))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

/// SHA-256 of `path` for [`Manifest::load_verified`], hashed once per process while the file
/// keeps its inode, size and modification time (as make and cargo decide staleness): a job run
/// verifies its transitions table before every stage that reads it, and each of those stages
/// verifies it again.
fn verified_sha256(path: &Path) -> Result<String, TableError> {
    use std::os::unix::fs::MetadataExt;
    type Key = (PathBuf, u64, u64, i64, i64);
    static HASHED: std::sync::Mutex<Option<std::collections::HashMap<Key, String>>> = std::sync::Mutex::new(None);
    let meta = std::fs::metadata(path).map_err(io_err(path))?;
    let key = (path.to_path_buf(), meta.ino(), meta.len(), meta.mtime(), meta.mtime_nsec());
    if let Some(hash) = HASHED.lock().ok().and_then(|m| m.as_ref().and_then(|m| m.get(&key).cloned())) {
        return Ok(hash);
    }
    let hash = sha256_file(path)?;
    if let Ok(mut m) = HASHED.lock() {
        m.get_or_insert_with(Default::default).insert(key, hash.clone());
    }
    Ok(hash)
}

/// Reads a whole table into memory, checking the manifest's files against their hashes and
/// row counts. For small tables and whole-table stages (train-model, the metrics).
pub fn read_table(dir: &Path) -> Result<(Manifest, Vec<RecordBatch>), TableError> {
    let manifest = Manifest::load_verified(dir)?;
    let mut batches = Vec::with_capacity(manifest.files.len());
    for f in &manifest.files {
        let path = dir.join(&f.path);
        let batch = read_file(&path, None)?;
        if batch.num_rows() as u64 != f.rows {
            return Err(TableError::Invalid {
                path,
                message: format!("holds {} rows, the manifest says {}", batch.num_rows(), f.rows),
            });
        }
        batches.push(batch);
    }
    Ok((manifest, batches))
}

/// The Arrow schema of one table file, from its Parquet footer (no data is read).
pub fn file_schema(path: &Path) -> Result<SchemaRef, TableError> {
    let file = File::open(path).map_err(io_err(path))?;
    let builder = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))?;
    Ok(builder.schema().clone())
}

/// Reads one table file into a single batch, only the named columns (all when `None`), in the
/// file's column order. A missing column is an error naming the file and the column.
///
/// The columns are decoded in parallel (rayon; one after another when called on a rayon
/// thread, see [`split_work`]), one reader per column sharing the parsed footer, each reading
/// its whole column as one array (no copy into a concatenated batch).
/// Decoding the fixed-size-list state columns is most of the cost of reading a table.
pub fn read_file(path: &Path, columns: Option<&[&str]>) -> Result<RecordBatch, TableError> {
    use parquet::arrow::ProjectionMask;
    use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder};
    let file = File::open(path).map_err(io_err(path))?;
    let metadata = ArrowReaderMetadata::load(&file, ArrowReaderOptions::new()).map_err(pq_err(path))?;
    drop(file);
    let schema = metadata.schema().clone();
    let mut roots: Vec<usize> = match columns {
        None => (0..schema.fields().len()).collect(),
        Some(cols) => cols
            .iter()
            .map(|c| {
                schema.index_of(c).map_err(|_| TableError::Invalid {
                    path: path.to_path_buf(),
                    message: format!("column `{c}` is missing"),
                })
            })
            .collect::<Result<_, _>>()?,
    };
    roots.sort_unstable();
    roots.dedup();
    let rows = metadata.metadata().file_metadata().num_rows() as usize;
    // Arrow's own words ("number of columns must match", "non-nullable but contains null") say
    // what broke, not what to do: ours say which file and that it is not a table file we wrote.
    let invalid = |e: arrow::error::ArrowError| TableError::Invalid {
        path: path.to_path_buf(),
        message: format!(
            "cannot be read as a caiac table file ({e}); it was changed or written by another program, so redo the stage that wrote the table"
        ),
    };
    let read = |root: usize| -> Result<arrow::array::ArrayRef, TableError> {
        // Its own file handle: a cloned handle would share the read offset between threads.
        let file = File::open(path).map_err(io_err(path))?;
        let mask = ProjectionMask::roots(metadata.parquet_schema(), [root]);
        let reader = ParquetRecordBatchReaderBuilder::new_with_metadata(file, metadata.clone())
            .with_projection(mask)
            .with_batch_size(rows.max(1))
            .build()
            .map_err(pq_err(path))?;
        let parts: Vec<arrow::array::ArrayRef> =
            reader.map(|b| b.map(|b| b.column(0).clone())).collect::<Result<_, _>>().map_err(invalid)?;
        match parts.len() {
            0 => Ok(arrow::array::new_empty_array(schema.field(root).data_type())),
            1 => Ok(parts.into_iter().next().expect("one part")),
            _ => arrow::compute::concat(&parts.iter().map(|a| a.as_ref()).collect::<Vec<_>>()).map_err(invalid),
        }
    };
    let arrays: Vec<arrow::array::ArrayRef> = map_columns(roots.clone(), read).into_iter().collect::<Result<_, _>>()?;
    // The fields only, as Parquet's record batch reader returns them (no schema metadata).
    let projected = Arc::new(Schema::new(schema.project(&roots).map_err(invalid)?.fields().clone()));
    RecordBatch::try_new_with_options(
        projected,
        arrays,
        &arrow::array::RecordBatchOptions::new().with_row_count(Some(rows)),
    )
    .map_err(invalid)
}

#[cfg(test)]
mod tests {
    use super::*;

    use arrow::array::{Float32Array, UInt64Array};
    use arrow::datatypes::{DataType, Field, Schema};
    use std::sync::Arc;

    fn schema() -> SchemaRef {
        Arc::new(
            Schema::new(vec![
                Field::new("episode", DataType::UInt64, false),
                Field::new("x", DataType::Float32, false),
            ])
            .with_metadata([("caiac.table".to_string(), "test".to_string())].into()),
        )
    }

    fn episode_batch(schema: &SchemaRef, episode: u64, len: usize) -> RecordBatch {
        RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(UInt64Array::from(vec![episode; len])),
                Arc::new(Float32Array::from_iter_values((0..len).map(|i| i as f32))),
            ],
        )
        .unwrap()
    }

    #[test]
    fn files_split_on_episode_boundaries_and_manifest_counts() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("t");
        let s = schema();
        let mut w =
            TableWriter::create(&out, "test", s.clone(), TableOptions { rows_per_file: 25, rows_per_group: 10 })
                .unwrap();
        for e in 0..7 {
            w.write_episodes(&episode_batch(&s, e, 10)).unwrap();
        }
        let m = w.finish().unwrap();
        assert_eq!(m.rows, 70);
        assert_eq!(m.episodes, 7);
        let names: Vec<&str> = m.files.iter().map(|f| f.path.as_str()).collect();
        assert_eq!(names, ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]);
        assert_eq!((m.files[0].first_episode, m.files[0].last_episode, m.files[0].rows), (0, 2, 30));
        assert_eq!(m.files[0].row_groups, 3);
        assert_eq!(m.metadata["caiac.table"], "test");
        let (m2, batches) = read_table(&out).unwrap();
        assert_eq!(m2, m);
        assert_eq!(batches.iter().map(|b| b.num_rows()).sum::<usize>(), 70);
        assert!(!sibling(&out, "tmp").exists());
    }

    #[test]
    fn an_episode_continued_across_batches_stays_in_one_file() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("t");
        let s = schema();
        let mut w =
            TableWriter::create(&out, "test", s.clone(), TableOptions { rows_per_file: 10, rows_per_group: 10 })
                .unwrap();
        // Episode 0 arrives in three batches, past the file size; episode 1 starts a new file.
        for len in [10, 10, 5] {
            w.write_episodes(&episode_batch(&s, 0, len)).unwrap();
        }
        w.write_episodes(&episode_batch(&s, 1, 10)).unwrap();
        let m = w.finish().unwrap();
        assert_eq!(m.episodes, 2);
        let files: Vec<(u64, u64, u64)> = m.files.iter().map(|f| (f.first_episode, f.last_episode, f.rows)).collect();
        assert_eq!(files, [(0, 0, 25), (1, 1, 10)]);
    }

    #[test]
    fn dropped_writer_leaves_previous_table_intact() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("t");
        let s = schema();
        let mut w = TableWriter::create(&out, "test", s.clone(), TableOptions::default()).unwrap();
        w.write_episodes(&episode_batch(&s, 0, 5)).unwrap();
        let first = w.finish().unwrap();
        let mut w = TableWriter::create(&out, "test", s.clone(), TableOptions::default()).unwrap();
        w.write_episodes(&episode_batch(&s, 0, 9)).unwrap();
        drop(w); // as if an error unwound
        assert_eq!(Manifest::load(&out).unwrap(), first);
        assert!(!sibling(&out, "tmp").exists());
        // A rerun replaces the table completely.
        let mut w = TableWriter::create(&out, "test", s.clone(), TableOptions::default()).unwrap();
        w.write_episodes(&episode_batch(&s, 3, 9)).unwrap();
        let m = w.finish().unwrap();
        assert_eq!(m.rows, 9);
        assert_eq!(read_table(&out).unwrap().0.files[0].first_episode, 3);
    }

    #[test]
    fn same_input_gives_identical_files() {
        let dir = tempfile::tempdir().unwrap();
        let s = schema();
        let mut hashes = Vec::new();
        for name in ["a", "b"] {
            let mut w =
                TableWriter::create(&dir.path().join(name), "test", s.clone(), TableOptions::default()).unwrap();
            w.write_episodes(&episode_batch(&s, 1, 100)).unwrap();
            hashes.push(w.finish().unwrap().content_hash());
        }
        assert_eq!(hashes[0], hashes[1]);
    }

    /// The column-parallel encoder writes the bytes [`ArrowWriter`] writes for the same batches
    /// and row-group cuts, for every column kind the tables use (vectors of f32 and f64, lists
    /// of strings and numbers, dictionaries, booleans).
    #[test]
    fn parallel_column_encoding_matches_arrow_writer_bytes() {
        use arrow::array::{
            ArrayRef, BooleanArray, DictionaryArray, FixedSizeListArray, Float64Array, ListBuilder, StringArray,
            StringBuilder, UInt32Array,
        };
        use arrow::datatypes::Int32Type;
        let vector = |name: &str, inner: DataType, dim: i32| {
            Field::new(name, DataType::FixedSizeList(Arc::new(Field::new("item", inner, false)), dim), false)
        };
        let s: SchemaRef = Arc::new(
            Schema::new(vec![
                Field::new("episode", DataType::UInt64, false),
                Field::new("t", DataType::UInt32, false),
                vector("obs", DataType::Float32, 5),
                vector("qpos", DataType::Float64, 3),
                Field::new("done", DataType::Boolean, false),
                Field::new("entity", DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8)), false),
                Field::new("names", DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))), false),
            ])
            .with_metadata([("caiac.table".to_string(), "test".to_string())].into()),
        );
        let batch = |episode: u64, len: usize| -> RecordBatch {
            let mut names = ListBuilder::new(StringBuilder::new());
            for i in 0..len {
                for j in 0..i % 3 {
                    names.values().append_value(format!("cube{j}"));
                }
                names.append(true);
            }
            let cols: Vec<ArrayRef> = vec![
                Arc::new(UInt64Array::from(vec![episode; len])),
                Arc::new(UInt32Array::from_iter_values(0..len as u32)),
                Arc::new(FixedSizeListArray::new(
                    Arc::new(Field::new("item", DataType::Float32, false)),
                    5,
                    Arc::new(Float32Array::from_iter_values((0..len * 5).map(|i| (i as f32 * 0.37).sin()))),
                    None,
                )),
                Arc::new(FixedSizeListArray::new(
                    Arc::new(Field::new("item", DataType::Float64, false)),
                    3,
                    Arc::new(Float64Array::from_iter_values((0..len * 3).map(|i| episode as f64 + i as f64 * 1e-3))),
                    None,
                )),
                Arc::new(BooleanArray::from_iter((0..len).map(|i| Some(i + 1 == len)))),
                Arc::new(
                    DictionaryArray::<Int32Type>::try_new(
                        (0..len as i32).map(|i| i % 2).collect(),
                        Arc::new(StringArray::from(vec!["cube0", "cube1"])),
                    )
                    .unwrap(),
                ),
                Arc::new(names.finish()),
            ];
            RecordBatch::try_new(s.clone(), cols).unwrap()
        };
        let dir = tempfile::tempdir().unwrap();
        let options = TableOptions { rows_per_file: 1000, rows_per_group: 100 };
        let mut w = TableWriter::create(&dir.path().join("t"), "test", s.clone(), options).unwrap();
        let batches: Vec<RecordBatch> = (0..9).map(|e| batch(e, 30 + 7 * e as usize)).collect();
        for b in &batches {
            w.write_episodes(b).unwrap();
        }
        let m = w.finish().unwrap();
        assert_eq!(m.files.len(), 1);
        assert!(m.files[0].row_groups > 2, "several row groups: {}", m.files[0].row_groups);
        // The same batches through ArrowWriter, flushed where the table writer ends its groups.
        let mut expected = Vec::new();
        let mut aw = ArrowWriter::try_new(&mut expected, s.clone(), Some(writer_properties(&s))).unwrap();
        for b in &batches {
            aw.write(b).unwrap();
            if aw.in_progress_rows() >= options.rows_per_group {
                aw.flush().unwrap();
            }
        }
        aw.close().unwrap();
        let written = std::fs::read(dir.path().join("t").join(&m.files[0].path)).unwrap();
        assert!(
            written == expected,
            "the parallel encoder's file differs from ArrowWriter's ({} vs {} bytes)",
            written.len(),
            expected.len()
        );
        // On a rayon thread the columns are encoded one after another: the same bytes.
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let serial = pool.install(|| {
            let mut w = TableWriter::create(&dir.path().join("serial"), "test", s.clone(), options).unwrap();
            for b in &batches {
                w.write_episodes(b).unwrap();
            }
            let m = w.finish().unwrap();
            let back = read_file(&dir.path().join("serial").join(&m.files[0].path), None).unwrap();
            (std::fs::read(dir.path().join("serial").join(&m.files[0].path)).unwrap(), back)
        });
        assert!(serial.0 == expected, "the serial encoder's file differs from ArrowWriter's");
        assert_eq!(serial.1.columns(), arrow::compute::concat_batches(&s, &batches).unwrap().columns());
        // Read back, with a projection out of order: columns come in file order.
        let back = read_file(&dir.path().join("t").join(&m.files[0].path), Some(&["qpos", "episode"])).unwrap();
        assert_eq!(back.schema().fields().iter().map(|f| f.name().as_str()).collect::<Vec<_>>(), ["episode", "qpos"]);
        let all = arrow::compute::concat_batches(&s, &batches).unwrap();
        assert_eq!(back.column(0).as_ref(), all.column(0).as_ref());
        assert_eq!(back.column(1).as_ref(), all.column(3).as_ref());
        assert_eq!(read_file(&dir.path().join("t").join(&m.files[0].path), None).unwrap().columns(), all.columns());
    }

    /// A manifest that lists a path out of its table, a file twice, totals that do not add
    /// up, files out of episode order, or anything changed after it was sealed is refused.
    #[test]
    fn edited_manifests_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("transitions");
        let s = schema();
        let mut w =
            TableWriter::create(&out, "transitions", s.clone(), TableOptions { rows_per_file: 10, rows_per_group: 10 })
                .unwrap();
        for e in 0..3 {
            w.write_episodes(&episode_batch(&s, e, 10)).unwrap();
        }
        let written = w.finish().unwrap();
        assert!(written.checksum.is_some());
        assert_eq!(Manifest::load_verified(&out).unwrap(), written);
        let refused = |edit: &dyn Fn(&mut Manifest)| {
            let mut m = written.clone();
            edit(&mut m);
            std::fs::write(out.join(MANIFEST), serde_json::to_string_pretty(&m).unwrap()).unwrap();
            Manifest::load(&out).unwrap_err().to_string()
        };
        let unsealed = |m: &mut Manifest| m.checksum = None;
        assert!(
            refused(&|m| {
                unsealed(m);
                m.files[0].path = "../outside.parquet".into();
            })
            .contains("plain `.parquet` names")
        );
        assert!(
            refused(&|m| {
                unsealed(m);
                m.files[1].path = "/abs/part.parquet".into();
            })
            .contains("plain `.parquet` names")
        );
        assert!(
            refused(&|m| {
                unsealed(m);
                let f = m.files[0].clone();
                m.files.push(f);
            })
            .contains("twice")
        );
        assert!(
            refused(&|m| {
                unsealed(m);
                m.rows = 5;
            })
            .contains("says 5 rows")
        );
        assert!(
            refused(&|m| {
                unsealed(m);
                m.files.reverse();
            })
            .contains("increasing episode ranges")
        );
        // Consistent edits of a sealed manifest: only the checksum tells.
        assert!(
            refused(&|m| {
                let gone = m.files.remove(0);
                m.rows -= gone.rows;
                m.episodes -= gone.episodes;
            })
            .contains("was edited after caiac wrote it")
        );
        assert!(refused(&|m| m.table = "oracle".into()).contains("was edited after caiac wrote it"));
        // A manifest of an earlier version (no checksum) that is otherwise consistent is read.
        let legacy = Manifest { checksum: None, ..written.clone() };
        std::fs::write(out.join(MANIFEST), serde_json::to_string_pretty(&legacy).unwrap()).unwrap();
        assert!(Manifest::load(&out).is_ok());
        // A file whose rows differ from its entry is refused by the verified load.
        let mut m = written.clone();
        m.files[0].rows = 9;
        m.rows -= 1;
        std::fs::write(out.join(MANIFEST), serde_json::to_string_pretty(&m.sealed()).unwrap()).unwrap();
        let err = Manifest::load_verified(&out).unwrap_err().to_string();
        assert!(err.contains("holds 10 rows where the manifest lists 9"), "{err}");
    }

    #[test]
    fn missing_manifest_says_what_to_do() {
        let dir = tempfile::tempdir().unwrap();
        let msg = Manifest::load(dir.path()).unwrap_err().to_string();
        assert!(msg.contains("manifest.json"), "{msg}");
        assert!(msg.contains("not a complete table directory"), "{msg}");
    }
}
