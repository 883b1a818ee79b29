//! The output rule of every command that writes: what is ours, what may be replaced, and how
//! a finished output moves into place.
//!
//! An existing path belongs to caiac only through a listing caiac wrote:
//! - a table directory: its manifest, which lists its files;
//! - a model or policy directory: its `card.json` beside the weights (a policy's snapshots are
//!   policy directories themselves);
//! - a report directory: its `summary.json`, which lists the report's files;
//! - a Minari export: its `data/metadata.json`, which carries a `caiac` object;
//! - a query result of `caiac sql --out`: a Parquet file whose footer records the query;
//! - the hidden siblings `.NAME.tmp`, `.NAME.old` and `.NAME.partial`: our staging names, and
//!   `.NAME.lock`, the [`OutputLock`] a command holds while it writes `NAME`.
//!
//! A command replaces an existing output only when it is of the kind the command writes and
//! holds nothing but what its listing names. Anything else (a user's directory, a file beside
//! the listed ones, a path inside a table, a file we cannot tell is ours) is refused before any
//! work, naming what was found. Outputs are written under a staging name and renamed into place
//! whole; a [`Staging`] guard removes the staging copy when a command fails.

use crate::table::{LEGACY_MANIFEST, MANIFEST, Manifest, TableError, io_err};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The card of a model or policy directory.
pub const CARD: &str = "card.json";
/// A world model's weights (beside its card).
pub const MODEL_WEIGHTS: &str = "model.safetensors";
/// A policy's weights (beside its card).
pub const POLICY_WEIGHTS: &str = "policy.safetensors";
/// A policy directory's snapshots, each a policy directory of its own.
pub const SNAPSHOTS: &str = "snapshots";
/// A report's machine-readable figures; its `files` key lists the report's files.
pub const REPORT_SUMMARY: &str = "summary.json";
/// The file at a listed export's root naming every file the export wrote (`{"files": [...]}`),
/// so a later export replaces exactly those.
pub const EXPORT_LISTING: &str = "caiac-export.json";
/// The Parquet key-value metadata key that marks a `caiac sql --out` result (its query).
pub const SQL_RESULT_KEY: &str = "caiac.sql_query";

/// What a command's output path may replace. A command replaces only what it wrote itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputKind<'a> {
    /// A table directory whose manifest names this table kind (`transitions`, `oracle`, ...).
    Table(&'a str),
    /// A model directory (`card.json` and `model.safetensors`, written by train-model).
    Model,
    /// A policy directory (`card.json` and `policy.safetensors`, written by train-policy).
    Policy,
    /// A Minari dataset written by `caiac export` (`data/metadata.json` with a `caiac` object).
    MinariExport,
    /// An export that lists every file it wrote in [`EXPORT_LISTING`] at its root (`caiac
    /// export --format lerobot` and `minari-arrow`, whose files are many).
    ListedExport,
    /// A job's report directory (`summary.json`, `index.md` and the plots it lists).
    Report,
}

impl OutputKind<'_> {
    fn describe(&self) -> String {
        match self {
            OutputKind::Table(table) => format!("a `{table}` table"),
            OutputKind::Model => "a model directory".into(),
            OutputKind::Policy => "a policy directory".into(),
            OutputKind::MinariExport | OutputKind::ListedExport => "a caiac export".into(),
            OutputKind::Report => "a caiac report".into(),
        }
    }
}

fn refuse<T>(path: &Path, message: String) -> Result<T, TableError> {
    Err(TableError::Invalid { path: path.to_path_buf(), message })
}

/// Checks that a command may write `out`: it does not exist, is an empty directory, or is an
/// output of the kind the command writes holding only the files its listing names (the command
/// then replaces it whole); and it is neither equal to one of `inputs`, nor inside one, nor
/// contains one, nor lies inside another table. Anything else is refused before the command does
/// any work, naming the path, what was found and what to do.
///
/// Returns the output's [`OutputLock`]: hold it until the output is in place, so that a second
/// command writing the same output waits instead of racing for its staging files.
pub fn check_output(out: &Path, kind: OutputKind, inputs: &[&Path]) -> Result<OutputLock, TableError> {
    // Checked before the lock file is made (a refused output leaves no trace), and again once
    // the lock is held (a command that held it may have changed the output meanwhile).
    check_may_write(out, kind, inputs)?;
    let lock = OutputLock::acquire(out)?;
    check_may_write(out, kind, inputs)?;
    Ok(lock)
}

/// [`check_output`] without the lock.
fn check_may_write(out: &Path, kind: OutputKind, inputs: &[&Path]) -> Result<(), TableError> {
    let resolved = resolve(out);
    for input in inputs {
        let input = resolve(input);
        if resolved == input || input.starts_with(&resolved) || resolved.starts_with(&input) {
            return refuse(
                out,
                format!(
                    "the output would replace or sit inside an input ({}); choose an --out outside the inputs",
                    input.display()
                ),
            );
        }
    }
    check_not_inside_output(out, &resolved)?;
    check_replaceable(out, kind)
}

/// Checks that `out`, if it exists, may be replaced as an output of `kind` (see
/// [`check_output`]); the inputs are not looked at.
fn check_replaceable(out: &Path, kind: OutputKind) -> Result<(), TableError> {
    let Ok(meta) = std::fs::symlink_metadata(out) else { return Ok(()) };
    if !meta.is_dir() {
        return refuse(out, "exists and is not a directory; remove it or choose another --out".into());
    }
    let empty = std::fs::read_dir(out).map_err(io_err(out))?.next().is_none();
    if empty {
        return Ok(());
    }
    let Some(listed) = listed_files(out, kind) else {
        return refuse(
            out,
            format!(
                "exists and is not {} (the command replaces only what it wrote); remove it or choose another --out",
                kind.describe()
            ),
        );
    };
    let foreign = foreign_entries(out, &listed)?;
    if !foreign.is_empty() {
        return refuse(
            out,
            format!(
                "is {} but also holds what caiac did not write: {}; the command replaces only what it wrote, so move those out (or choose another --out) and run it again; nothing was changed",
                kind.describe(),
                foreign.join(", ")
            ),
        );
    }
    Ok(())
}

/// Refuses an output path that lies inside a table, model or policy directory (an output of
/// ours whose listing would not name the new files, or a reader would pick them up).
fn check_not_inside_output(out: &Path, resolved: &Path) -> Result<(), TableError> {
    for ancestor in resolved.ancestors().skip(1) {
        let owned = ancestor.join(MANIFEST).is_file()
            || ancestor.join(LEGACY_MANIFEST).is_file()
            || (ancestor.join(CARD).is_file()
                && (ancestor.join(MODEL_WEIGHTS).is_file() || ancestor.join(POLICY_WEIGHTS).is_file()));
        if owned {
            return refuse(
                out,
                format!(
                    "lies inside the caiac output {}, whose files are listed by its manifest or card; choose an --out outside it",
                    ancestor.display()
                ),
            );
        }
    }
    Ok(())
}

/// The files (paths relative to `dir`) that the listing of an output of `kind` at `dir`
/// names, the listing itself included; `None` when `dir` is not such an output.
fn listed_files(dir: &Path, kind: OutputKind) -> Option<BTreeSet<PathBuf>> {
    match kind {
        OutputKind::Table(table) => {
            let manifest = Manifest::load(dir).ok().filter(|m| m.table == table)?;
            let mut files: BTreeSet<PathBuf> = manifest.files.iter().map(|f| PathBuf::from(&f.path)).collect();
            files.extend([MANIFEST, LEGACY_MANIFEST].iter().map(PathBuf::from).filter(|p| dir.join(p).is_file()));
            Some(files)
        }
        OutputKind::Model => {
            let ours = dir.join(CARD).is_file() && !dir.join(POLICY_WEIGHTS).exists();
            ours.then(|| [CARD, MODEL_WEIGHTS].iter().map(PathBuf::from).collect())
        }
        OutputKind::Policy => {
            let is_policy = |d: &Path| d.join(CARD).is_file() && d.join(POLICY_WEIGHTS).is_file();
            if !is_policy(dir) {
                return None;
            }
            let mut files: BTreeSet<PathBuf> = [CARD, POLICY_WEIGHTS].iter().map(PathBuf::from).collect();
            for entry in std::fs::read_dir(dir.join(SNAPSHOTS)).into_iter().flatten().flatten() {
                let name = entry.file_name();
                if is_policy(&entry.path()) && name.to_string_lossy().starts_with("step-") {
                    let snapshot = Path::new(SNAPSHOTS).join(&name);
                    files.extend([CARD, POLICY_WEIGHTS].iter().map(|f| snapshot.join(f)));
                }
            }
            Some(files)
        }
        OutputKind::MinariExport => {
            let text = std::fs::read_to_string(dir.join("data").join("metadata.json")).ok()?;
            let metadata: serde_json::Value = serde_json::from_str(&text).ok()?;
            metadata.get("caiac")?;
            Some(["data/metadata.json", "data/main_data.hdf5"].iter().map(PathBuf::from).collect())
        }
        OutputKind::ListedExport => {
            let text = std::fs::read_to_string(dir.join(EXPORT_LISTING)).ok()?;
            let listing: serde_json::Value = serde_json::from_str(&text).ok()?;
            let mut files = BTreeSet::from([PathBuf::from(EXPORT_LISTING)]);
            for name in listing.get("files")?.as_array()? {
                // A listed path stays inside the export: relative, no `..`, no hidden parts.
                let path = PathBuf::from(name.as_str()?);
                let inside = path.components().all(|c| match c {
                    std::path::Component::Normal(part) => is_plain_name(&part.to_string_lossy()),
                    _ => false,
                });
                inside.then_some(())?;
                files.insert(path);
            }
            Some(files)
        }
        OutputKind::Report => {
            let text = std::fs::read_to_string(dir.join(REPORT_SUMMARY)).ok()?;
            let summary: serde_json::Value = serde_json::from_str(&text).ok()?;
            summary.get("job")?;
            let mut files: BTreeSet<PathBuf> = BTreeSet::from([PathBuf::from(REPORT_SUMMARY)]);
            files.extend(report_files(dir, &summary).into_iter().map(PathBuf::from));
            Some(files)
        }
    }
}

/// The files a report's summary lists (`files`), each a plain name inside the report. A
/// report written before summaries listed their files holds `index.md` and SVG plots only.
fn report_files(dir: &Path, summary: &serde_json::Value) -> Vec<String> {
    match summary.get("files").and_then(|f| f.as_array()) {
        Some(names) => names.iter().filter_map(|n| n.as_str()).filter(|n| is_plain_name(n)).map(String::from).collect(),
        None => std::fs::read_dir(dir)
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n == "index.md" || (n.ends_with(".svg") && is_plain_name(n)))
            .collect(),
    }
}

/// The entries under `dir` that `listed` does not name, as paths relative to `dir` (a
/// directory holding nothing listed is named once, with a trailing `/`), in sorted order.
fn foreign_entries(dir: &Path, listed: &BTreeSet<PathBuf>) -> Result<Vec<String>, TableError> {
    fn walk(root: &Path, rel: &Path, listed: &BTreeSet<PathBuf>, found: &mut Vec<String>) -> Result<(), TableError> {
        let here = root.join(rel);
        let mut entries: Vec<_> = std::fs::read_dir(&here).map_err(io_err(&here))?.flatten().collect();
        entries.sort_by_key(|e| e.file_name());
        for entry in entries {
            let path = rel.join(entry.file_name());
            let is_dir = entry.file_type().is_ok_and(|t| t.is_dir());
            if is_dir && listed.iter().any(|l| l.starts_with(&path)) {
                walk(root, &path, listed, found)?;
            } else if is_dir {
                found.push(format!("{}/", path.display()));
            } else if !listed.contains(&path) || !entry.file_type().is_ok_and(|t| t.is_file()) {
                found.push(path.display().to_string());
            }
        }
        Ok(())
    }
    let mut found = Vec::new();
    walk(dir, Path::new(""), listed, &mut found)?;
    Ok(found)
}

/// Whether `name` is a plain file name: one path component, not hidden, not `.` or `..`, no
/// separators. Manifests and reports may list only such names.
pub fn is_plain_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('.')
        && !name.contains(['/', '\\', '\0'])
        && Path::new(name).components().count() == 1
}

/// The absolute, symlink-free form of `path`, also for a path that does not exist yet (its
/// nearest existing ancestor resolved, the rest appended).
pub fn resolve(path: &Path) -> PathBuf {
    let absolute = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    let mut existing = absolute.as_path();
    let mut rest = Vec::new();
    loop {
        if let Ok(real) = existing.canonicalize() {
            return rest.iter().rev().fold(real, |p: PathBuf, c| p.join(c));
        }
        match (existing.parent(), existing.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                existing = parent;
            }
            _ => return absolute,
        }
    }
}

/// The hidden sibling `.NAME.SUFFIX` of `path`, for its temporaries.
pub fn sibling(path: &Path, suffix: &str) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "table".into());
    path.with_file_name(format!(".{name}.{suffix}"))
}

/// Moves the complete directory `tmp` to `final_dir`, replacing what was there whole (the old
/// directory is renamed aside first and removed last). The old directory is checked again just
/// before (it must still be an output of `kind` holding only what its listing names), so a file
/// a user put there while the command ran is refused, not deleted.
pub fn move_into_place(tmp: &Path, final_dir: &Path, kind: OutputKind) -> Result<(), TableError> {
    if let Some(parent) = final_dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    if std::fs::symlink_metadata(final_dir).is_err() {
        return std::fs::rename(tmp, final_dir).map_err(io_err(final_dir));
    }
    check_replaceable(final_dir, kind)?;
    let old = sibling(final_dir, "old");
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    std::fs::rename(final_dir, &old).map_err(io_err(final_dir))?;
    std::fs::rename(tmp, final_dir).map_err(io_err(final_dir))?;
    std::fs::remove_dir_all(&old).map_err(io_err(&old))
}

/// A staging path (`.NAME.tmp` beside an output) that is removed when the guard is dropped
/// before [`Staging::keep`]: a command that fails leaves no temporary behind.
#[derive(Debug)]
pub struct Staging {
    path: PathBuf,
    armed: bool,
}

impl Staging {
    /// A fresh staging directory for `out` (a leftover of an interrupted run is removed first).
    pub fn dir(out: &Path) -> Result<Staging, TableError> {
        let staging = Staging::path(out)?;
        std::fs::create_dir_all(&staging.path).map_err(io_err(&staging.path))?;
        Ok(staging)
    }

    /// A staging path for the file `out`, not created (a leftover is removed first).
    pub fn path(out: &Path) -> Result<Staging, TableError> {
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io_err(parent))?;
        }
        let path = sibling(out, "tmp");
        match std::fs::symlink_metadata(&path) {
            Ok(m) if m.is_dir() => std::fs::remove_dir_all(&path).map_err(io_err(&path))?,
            Ok(_) => std::fs::remove_file(&path).map_err(io_err(&path))?,
            Err(_) => {}
        }
        Ok(Staging { path, armed: true })
    }

    pub fn as_path(&self) -> &Path {
        &self.path
    }

    /// Disarms the guard: the staging path has been moved into place.
    pub fn keep(mut self) {
        self.armed = false;
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if self.armed {
            if self.path.is_dir() {
                let _ = std::fs::remove_dir_all(&self.path);
            } else {
                let _ = std::fs::remove_file(&self.path);
            }
        }
    }
}

/// One writer per output: an advisory lock (`std::fs::File::lock`, flock on Linux) on the
/// hidden sibling `.NAME.lock`, taken before an output is checked and held until it is in place.
/// A second process writing the same output waits (saying so on stderr) and then finds what the
/// first left. Within one process the lock is shared: a stage that checks its output twice does
/// not wait for itself. The lock file is removed when the last holder releases it.
#[derive(Debug, Clone)]
#[must_use = "the output is locked only while the guard is held"]
pub struct OutputLock {
    _held: std::sync::Arc<LockFile>,
}

#[derive(Debug)]
struct LockFile {
    path: PathBuf,
    _file: std::fs::File,
}

/// Directories created only to hold a lock file: removed again when a lock in them goes and
/// they are empty (a refused command leaves no empty `--out` directory behind).
static CREATED_FOR_LOCKS: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

impl Drop for LockFile {
    fn drop(&mut self) {
        // Removed while still locked; a waiter that then holds the removed file sees that the
        // path no longer names it and locks the path afresh.
        let _ = std::fs::remove_file(&self.path);
        let mut created = CREATED_FOR_LOCKS.lock().unwrap_or_else(|e| e.into_inner());
        // Deepest first; `remove_dir` removes only empty directories.
        created.sort_by_key(|d| std::cmp::Reverse(d.components().count()));
        created.retain(|dir| !(self.path.starts_with(dir) && std::fs::remove_dir(dir).is_ok()));
    }
}

impl OutputLock {
    /// Locks the output `out` (its parent directory is created when missing).
    pub fn acquire(out: &Path) -> Result<OutputLock, TableError> {
        use std::collections::BTreeMap;
        use std::os::unix::fs::MetadataExt;
        use std::sync::{Arc, Mutex, Weak};
        static HELD: Mutex<BTreeMap<PathBuf, Weak<LockFile>>> = Mutex::new(BTreeMap::new());
        let path = sibling(&resolve(out), "lock");
        let registry = || HELD.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(lock) = registry().get(&path).and_then(Weak::upgrade) {
            return Ok(OutputLock { _held: lock });
        }
        if let Some(parent) = path.parent() {
            let missing: Vec<PathBuf> = parent.ancestors().take_while(|d| !d.exists()).map(Path::to_path_buf).collect();
            std::fs::create_dir_all(parent).map_err(io_err(parent))?;
            CREATED_FOR_LOCKS.lock().unwrap_or_else(|e| e.into_inner()).extend(missing);
        }
        let (what, mut said) = (out.display().to_string(), false);
        let file = loop {
            let file = lock_file(&path, &what, &mut said)?;
            let ours = file.metadata().map_err(io_err(&path))?.ino();
            if std::fs::metadata(&path).is_ok_and(|m| m.ino() == ours) {
                break file;
            }
        };
        let lock = Arc::new(LockFile { path: path.clone(), _file: file });
        let mut held = registry();
        held.retain(|_, l| l.strong_count() > 0);
        held.insert(path, Arc::downgrade(&lock));
        Ok(OutputLock { _held: lock })
    }
}

/// An advisory lock on a file (`std::fs::File::lock`, flock on Linux), held until dropped: one
/// writer at a time per job directory. The lock file is ours (named by the caller) and stays.
#[derive(Debug)]
pub struct WriterLock {
    _file: std::fs::File,
}

impl WriterLock {
    /// Takes the lock at `path`, waiting for a holder to finish (saying so on stderr once, with
    /// `what`: the job or output the lock guards).
    pub fn acquire(path: &Path, what: &str) -> Result<WriterLock, TableError> {
        Ok(WriterLock { _file: lock_file(path, what, &mut false)? })
    }
}

/// Opens (creating) the lock file at `path` and locks it, waiting for a holder to finish; the
/// wait is said on stderr once per `said`, naming `what` the lock guards.
fn lock_file(path: &Path, what: &str, said: &mut bool) -> Result<std::fs::File, TableError> {
    let file = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(path).map_err(io_err(path))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            if !*said {
                eprintln!(
                    "another caiac command is writing {what} (it holds {}); waiting for it to finish, then going on with what it left",
                    path.display()
                );
                *said = true;
            }
            file.lock().map_err(io_err(path))?;
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(io_err(path)(e)),
    }
    Ok(file)
}

/// Checks that `caiac sql --out` may write the file `out`: a `.csv` or `.parquet` path, not
/// inside a table or another caiac output, and
/// either new or an earlier `caiac sql` Parquet result (its footer carries [`SQL_RESULT_KEY`]).
/// A CSV file cannot carry such a mark, so an existing one is never replaced.
///
/// Returns the file's [`OutputLock`], to hold until the result is written.
pub fn check_query_output(out: &Path) -> Result<OutputLock, TableError> {
    check_query_file(out)?;
    let lock = OutputLock::acquire(out)?;
    check_query_file(out)?;
    Ok(lock)
}

/// [`check_query_output`] without the lock.
fn check_query_file(out: &Path) -> Result<(), TableError> {
    let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("");
    if !matches!(ext, "csv" | "parquet") {
        return refuse(out, format!("--out has the extension `{ext}`, expected .csv or .parquet"));
    }
    let resolved = resolve(out);
    check_not_inside_output(out, &resolved)?;
    let Ok(meta) = std::fs::symlink_metadata(out) else { return Ok(()) };
    let ours = meta.is_file() && ext == "parquet" && is_query_result(out);
    if !ours {
        return refuse(
            out,
            "exists and is not an earlier `caiac sql --out` Parquet result (the command writes only new files or its own results); remove it or choose another --out".into(),
        );
    }
    Ok(())
}

/// Whether the Parquet file at `path` is a `caiac sql --out` result.
fn is_query_result(path: &Path) -> bool {
    let Ok(file) = std::fs::File::open(path) else { return false };
    let Ok(reader) = parquet::file::reader::SerializedFileReader::new(file) else { return false };
    use parquet::file::reader::FileReader;
    let kv = reader.metadata().file_metadata().key_value_metadata().cloned().unwrap_or_default();
    kv.iter().any(|k| k.key == SQL_RESULT_KEY)
}

/// Writes a query result to `out` (`.csv` with a header, or `.parquet` carrying the query in
/// [`SQL_RESULT_KEY`]) under a staging name first; an empty result is a file with the header or
/// schema only. Call [`check_query_output`] first.
pub fn write_query_result(
    out: &Path,
    query: &str,
    schema: arrow::datatypes::SchemaRef,
    batches: &[arrow::array::RecordBatch],
) -> Result<(), TableError> {
    let staging = Staging::path(out)?;
    let tmp = staging.as_path();
    let file = std::fs::File::create(tmp).map_err(io_err(tmp))?;
    let invalid = |e: String| TableError::Invalid { path: out.to_path_buf(), message: e };
    if out.extension().is_some_and(|e| e == "csv") {
        let mut w = arrow::csv::Writer::new(file);
        // The first batch writes the header; an empty result still gets one.
        w.write(&arrow::array::RecordBatch::new_empty(schema.clone())).map_err(|e| invalid(e.to_string()))?;
        for b in batches {
            w.write(b).map_err(|e| invalid(e.to_string()))?;
        }
        w.into_inner().sync_all().map_err(io_err(tmp))?;
    } else {
        let props = parquet::file::properties::WriterProperties::builder()
            .set_key_value_metadata(Some(vec![parquet::file::metadata::KeyValue::new(
                SQL_RESULT_KEY.to_string(),
                query.to_string(),
            )]))
            .build();
        let mut w =
            parquet::arrow::ArrowWriter::try_new(file, schema, Some(props)).map_err(crate::table::pq_err(tmp))?;
        for b in batches {
            w.write(b).map_err(crate::table::pq_err(tmp))?;
        }
        w.close().map_err(crate::table::pq_err(tmp))?;
    }
    std::fs::rename(tmp, out).map_err(io_err(out))?;
    staging.keep();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::table::{TableOptions, TableWriter};
    use arrow::datatypes::{DataType, Field, Schema};
    use std::sync::Arc;

    #[test]
    fn a_second_writer_of_an_output_waits_and_the_lock_file_goes() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("transitions");
        let lock_path = sibling(&resolve(&out), "lock");
        // Another process's lock: a separate open file description of the lock file.
        let other = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(&lock_path).unwrap();
        other.lock().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let waiter = {
            let out = out.clone();
            std::thread::spawn(move || {
                let lock = check_output(&out, OutputKind::Table("transitions"), &[]).unwrap();
                tx.send(()).unwrap();
                // Within the process the lock is shared: checking again does not wait.
                let again = check_output(&out, OutputKind::Table("transitions"), &[]).unwrap();
                drop((lock, again));
            })
        };
        assert!(rx.recv_timeout(std::time::Duration::from_millis(300)).is_err(), "waits for the holder");
        other.unlock().unwrap();
        rx.recv_timeout(std::time::Duration::from_secs(10)).expect("goes on once the holder is done");
        waiter.join().unwrap();
        assert!(!lock_path.exists(), "the lock file is removed with the last guard");
        // A lock under a missing directory creates it, and removes it again while it is empty.
        let nested = dir.path().join("new/deeper/table");
        drop(OutputLock::acquire(&nested).unwrap());
        assert!(!dir.path().join("new").exists(), "the directories made for the lock are gone");
        // A refused output leaves no lock file.
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join("notes.txt"), "mine").unwrap();
        assert!(check_output(&out, OutputKind::Table("transitions"), &[]).is_err());
        assert!(!lock_path.exists());
    }

    fn schema() -> arrow::datatypes::SchemaRef {
        Arc::new(Schema::new(vec![Field::new("episode", DataType::UInt64, false)]))
    }

    #[test]
    fn outputs_replace_only_what_the_stage_writes() {
        let dir = tempfile::tempdir().unwrap();
        let user = dir.path().join("user");
        std::fs::create_dir_all(&user).unwrap();
        std::fs::write(user.join("notes.txt"), "mine").unwrap();
        let file = dir.path().join("file.txt");
        std::fs::write(&file, "mine").unwrap();
        let input = dir.path().join("input.hdf5");
        std::fs::write(&input, "data").unwrap();
        let kind = OutputKind::Table("transitions");
        assert!(check_output(&dir.path().join("new"), kind, &[&input]).is_ok());
        let refused = |out: &Path, inputs: &[&Path]| check_output(out, kind, inputs).unwrap_err().to_string();
        assert!(refused(&user, &[]).contains("is not a `transitions` table"));
        assert!(refused(&file, &[]).contains("not a directory"));
        // The directory holding the input, and a path inside an input.
        assert!(refused(dir.path(), &[&input]).contains("inside an input"));
        assert!(refused(&input.join("out"), &[&input]).contains("inside an input"));
        assert!(refused(&input, &[&input]).contains("inside an input"));
        // An existing table of the kind is replaced; of another kind it is refused.
        let table = dir.path().join("t");
        TableWriter::create(&table, "transitions", schema(), TableOptions::default()).unwrap().finish().unwrap();
        assert!(check_output(&table, kind, &[]).is_ok());
        assert!(
            check_output(&table, OutputKind::Table("oracle"), &[])
                .unwrap_err()
                .to_string()
                .contains("not a `oracle` table")
        );
        assert!(TableWriter::create(&user, "transitions", schema(), TableOptions::default()).is_err());
        assert_eq!(std::fs::read_to_string(user.join("notes.txt")).unwrap(), "mine");
        // A path inside a table is refused whatever its kind.
        assert!(refused(&table.join("sub"), &[]).contains("lies inside the caiac output"));
    }

    /// Hidden entries and files named like our parts are not a marker: only a listing is.
    #[test]
    fn a_directory_without_our_listing_is_never_taken_for_ours() {
        let dir = tempfile::tempdir().unwrap();
        let kind = OutputKind::Table("transitions");
        for (name, entries) in [
            ("hidden", vec![".git/", ".env"]),
            ("parts", vec!["part-notes.json"]),
            ("partial", vec!["part-00000.parquet", ".notes"]),
        ] {
            let out = dir.path().join(name);
            for e in entries {
                if let Some(d) = e.strip_suffix('/') {
                    std::fs::create_dir_all(out.join(d)).unwrap();
                    std::fs::write(out.join(d).join("HEAD"), "x").unwrap();
                } else {
                    std::fs::create_dir_all(&out).unwrap();
                    std::fs::write(out.join(e), "x").unwrap();
                }
            }
            let err = check_output(&out, kind, &[]).unwrap_err().to_string();
            assert!(err.contains("is not a `transitions` table"), "{name}: {err}");
            assert!(TableWriter::create(&out, "transitions", schema(), TableOptions::default()).is_err());
            assert!(out.read_dir().unwrap().count() > 0, "{name}: nothing removed");
        }
    }

    /// A user's file inside a table, model, policy or report is named and kept; the output is
    /// not replaced, not even by a writer that started before the file appeared.
    #[test]
    fn a_users_file_inside_an_output_is_refused_and_kept() {
        let dir = tempfile::tempdir().unwrap();
        let table = dir.path().join("t");
        TableWriter::create(&table, "transitions", schema(), TableOptions::default()).unwrap().finish().unwrap();
        let writer = TableWriter::create(&table, "transitions", schema(), TableOptions::default()).unwrap();
        std::fs::write(table.join("NOTES.md"), "mine").unwrap();
        let err = writer.finish().unwrap_err().to_string();
        assert!(err.contains("NOTES.md") && err.contains("did not write"), "{err}");
        assert_eq!(std::fs::read_to_string(table.join("NOTES.md")).unwrap(), "mine");
        assert!(Manifest::load_verified(&table).is_ok());
        assert!(!sibling(&table, "tmp").exists());

        let policy = dir.path().join("p");
        std::fs::create_dir_all(policy.join(SNAPSHOTS).join("step-0000010")).unwrap();
        for d in [policy.clone(), policy.join(SNAPSHOTS).join("step-0000010")] {
            std::fs::write(d.join(CARD), "{}").unwrap();
            std::fs::write(d.join(POLICY_WEIGHTS), "w").unwrap();
        }
        assert!(check_output(&policy, OutputKind::Policy, &[]).is_ok());
        std::fs::create_dir_all(policy.join("my_videos")).unwrap();
        std::fs::write(policy.join("my_videos").join("a.mp4"), "v").unwrap();
        let err = check_output(&policy, OutputKind::Policy, &[]).unwrap_err().to_string();
        assert!(err.contains("my_videos/"), "{err}");

        let report = dir.path().join("report");
        std::fs::create_dir_all(&report).unwrap();
        std::fs::write(report.join(REPORT_SUMMARY), r#"{"job": "j", "files": ["index.md", "roc.svg"]}"#).unwrap();
        std::fs::write(report.join("index.md"), "#").unwrap();
        std::fs::write(report.join("roc.svg"), "<svg/>").unwrap();
        assert!(check_output(&report, OutputKind::Report, &[]).is_ok());
        std::fs::write(report.join("chapter.tex"), "mine").unwrap();
        let err = check_output(&report, OutputKind::Report, &[]).unwrap_err().to_string();
        assert!(err.contains("chapter.tex"), "{err}");
    }

    #[test]
    fn staging_is_removed_unless_kept() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let staged = Staging::dir(&out).unwrap();
        let path = staged.as_path().to_path_buf();
        std::fs::write(path.join("x"), "x").unwrap();
        drop(staged);
        assert!(!path.exists());
    }

    #[test]
    fn query_results_go_only_where_nothing_of_the_users_is() {
        let dir = tempfile::tempdir().unwrap();
        let table = dir.path().join("transitions");
        TableWriter::create(&table, "transitions", schema(), TableOptions::default()).unwrap().finish().unwrap();
        let refused = |p: &Path| check_query_output(p).unwrap_err().to_string();
        assert!(refused(&table.join("part-00000.parquet")).contains("inside the caiac output"));
        assert!(refused(&table.join("extra.parquet")).contains("inside the caiac output"));
        assert!(refused(&dir.path().join("r.txt")).contains("expected .csv or .parquet"));
        let user = dir.path().join("existing.csv");
        std::fs::write(&user, "mine").unwrap();
        assert!(refused(&user).contains("exists"));
        // Our own Parquet result is replaced; an empty result keeps its schema or header.
        for name in ["r.parquet", "r.csv"] {
            let out = dir.path().join(name);
            let _lock = check_query_output(&out).unwrap();
            write_query_result(&out, "SELECT 1", schema(), &[]).unwrap();
            assert!(std::fs::metadata(&out).unwrap().len() > 0, "{name}");
            assert!(!sibling(&out, "tmp").exists());
        }
        assert_eq!(std::fs::read_to_string(dir.path().join("r.csv")).unwrap(), "episode\n");
        assert!(check_query_output(&dir.path().join("r.parquet")).is_ok());
        assert!(refused(&dir.path().join("r.csv")).contains("exists"));
    }
}
