//! Minari datasets in Arrow or Parquet storage (minari >= 0.5.3, `data_format = "arrow"` or
//! `"parquet"`).
//!
//! Layout, as minari's `ArrowStorage` writes it with `pyarrow.dataset.write_dataset(...,
//! partitioning=["episode_id"])`: `DIR/data/metadata.json` (`data_format`, `dataset_id`,
//! `total_episodes`, the spaces, ...), and per episode a directory `DIR/data/{id}/` holding one
//! data file, `part-0.arrow` (Arrow IPC file format) or `part-0.parquet`, and a `metadata.json`
//! (`id`, `total_steps`). The episode id is the directory's name (the partition column is not in
//! the file). The file's columns each have T+1 rows: `observations` (a fixed-size list, or for
//! Dict spaces a struct of `observation`, `achieved_goal`, `desired_goal`, whose goals are
//! structs of per-task lists for Franka-Kitchen), and `actions`, `rewards`, `terminations`,
//! `truncations`, padded with one last row that is dropped here; `infos` is not read.
//!
//! Lists of float32, float64 or integers are read as f32 (as the HDF5 reader reads its
//! datasets), flags may be booleans or integers. The arrays go through the HDF5 reader's checks
//! and assembly ([`super::minari::build_episode`]), so both storages of one dataset give the same
//! transitions. An episode whose file rows disagree with its `metadata.json`'s `total_steps` is
//! ragged (this episode's problem, which `--drop-invalid-episodes` drops).

use super::hdf5util::F32Array;
use super::minari::{self, EpisodeAt, EpisodeObs, EpisodeSteps};
use super::{InputError, Locator, ReadResult};
use crate::data::episodes::Episode;
use arrow::array::{Array, AsArray, RecordBatch, StructArray};
use arrow::datatypes::SchemaRef;
use arrow::record_batch::RecordBatchReader as _;
use caiac_schemas::{EnvSpec, TransitionsLayout};
use std::path::{Path, PathBuf};

/// The two storages of this layout: Arrow IPC files or Parquet files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Storage {
    Arrow,
    Parquet,
}

impl Storage {
    fn from_format(format: &str) -> Option<Storage> {
        match format {
            "arrow" => Some(Storage::Arrow),
            "parquet" => Some(Storage::Parquet),
            _ => None,
        }
    }

    /// The data files' extension.
    fn extension(self) -> &'static str {
        match self {
            Storage::Arrow => "arrow",
            Storage::Parquet => "parquet",
        }
    }
}

/// The storage's `data` directory for a dataset directory (or for the `data` directory itself,
/// as `minari.MinariDataset` takes it).
fn data_dir(path: &Path) -> PathBuf {
    if !path.join("data").join("metadata.json").exists() && path.file_name().is_some_and(|n| n == "data") {
        path.to_path_buf()
    } else {
        path.join("data")
    }
}

/// Whether `dir` is a Minari dataset in Arrow or Parquet storage: its `data/metadata.json` says
/// `data_format` `arrow` or `parquet`.
pub(crate) fn is_arrow_storage(dir: &Path) -> bool {
    let meta = data_dir(dir).join("metadata.json");
    minari::read_metadata(&meta)
        .ok()
        .and_then(|m| m.get("data_format").and_then(|f| f.as_str()).and_then(Storage::from_format))
        .is_some()
}

/// The storage, its `data` directory and its parsed `metadata.json`.
fn open(path: &Path) -> Result<(Storage, PathBuf, serde_json::Value), InputError> {
    let data = data_dir(path);
    let meta_path = data.join("metadata.json");
    if !meta_path.exists() {
        return Err(InputError {
            file: meta_path,
            key: None,
            episode: None,
            message: "is missing: a Minari dataset in Arrow storage holds data/metadata.json and data/{episode}/"
                .into(),
        });
    }
    let metadata = minari::read_metadata(&meta_path)?;
    let format = metadata.get("data_format").and_then(|f| f.as_str()).unwrap_or("(none)");
    let Some(storage) = Storage::from_format(format) else {
        return Err(InputError {
            file: meta_path,
            key: Some("data_format".into()),
            episode: None,
            message: format!(
                "is `{format}`, expected `arrow` or `parquet`; for Minari's HDF5 storage pass --format minari"
            ),
        });
    };
    Ok((storage, data, metadata))
}

/// The episode directories `data/{id}/` as (id, directory), by id: every directory not hidden
/// (`.`, `_`, as pyarrow skips them) is named by an integer, each id appears once, and there
/// is at least one.
fn episode_dirs(data: &Path) -> Result<Vec<(u64, PathBuf)>, InputError> {
    let loc = Locator { file: data.to_path_buf() };
    let entries = std::fs::read_dir(data).map_err(|e| loc.file_err(format!("cannot list: {e}")))?;
    let mut ids: Vec<(u64, String, PathBuf)> = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| loc.file_err(format!("cannot list: {e}")))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if !entry.path().is_dir() || name.starts_with(['.', '_']) {
            continue;
        }
        let id = name.parse::<u64>().map_err(|_| {
            loc.err(
                &name,
                "is a directory not named by an episode id; the Arrow storage holds data/{integer}/ per episode",
            )
        })?;
        ids.push((id, name, entry.path()));
    }
    ids.sort();
    if let Some(w) = ids.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(loc
            .err(&w[1].1, format!("names episode {} as `{}` does; each episode id must appear once", w[0].0, w[0].1)));
    }
    if ids.is_empty() {
        return Err(loc.file_err("has no episode directories data/{id}/; is this a Minari dataset in Arrow storage?"));
    }
    Ok(ids.into_iter().map(|(id, _, p)| (id, p)).collect())
}

/// An episode directory's one data file (`part-0.arrow` / `part-0.parquet`, any name that is
/// not hidden and has the storage's extension).
fn data_file(dir: &Path, storage: Storage, id: u64) -> Result<PathBuf, InputError> {
    let loc = Locator { file: dir.to_path_buf() };
    let entries = std::fs::read_dir(dir).map_err(|e| loc.file_err(format!("cannot list: {e}")))?;
    let mut files: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == storage.extension()))
        .filter(|p| p.file_name().is_some_and(|n| !n.to_string_lossy().starts_with(['.', '_'])))
        .collect();
    files.sort();
    match files.len() {
        1 => Ok(files.remove(0)),
        0 => Err(InputError {
            file: dir.to_path_buf(),
            key: None,
            episode: Some(id),
            message: format!(
                "holds no part-0.{} file; each episode directory holds its data file",
                storage.extension()
            ),
        }),
        n => Err(InputError {
            file: dir.to_path_buf(),
            key: None,
            episode: Some(id),
            message: format!(
                "holds {n} .{} files; minari writes one per episode (part-0.{}): remove the others",
                storage.extension(),
                storage.extension()
            ),
        }),
    }
}

/// Reads a data file whole, as one batch.
fn read_batch(file: &Path, storage: Storage) -> Result<RecordBatch, InputError> {
    let loc = Locator { file: file.to_path_buf() };
    let handle = std::fs::File::open(file).map_err(|e| loc.file_err(format!("cannot open: {e}")))?;
    let what = if storage == Storage::Arrow { "an Arrow IPC file" } else { "a Parquet file" };
    let bad = |e: arrow::error::ArrowError| loc.file_err(format!("cannot read as {what}: {e}"));
    let (schema, batches): (SchemaRef, Vec<RecordBatch>) = match storage {
        Storage::Arrow => {
            let reader = arrow_ipc::reader::FileReader::try_new(std::io::BufReader::new(handle), None).map_err(bad)?;
            let schema = reader.schema();
            (schema, reader.collect::<Result<_, _>>().map_err(bad)?)
        }
        Storage::Parquet => {
            let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(handle)
                .and_then(|b| b.build())
                .map_err(|e| loc.file_err(format!("cannot read as {what}: {e}")))?;
            let schema = reader.schema();
            (schema, reader.collect::<Result<_, _>>().map_err(bad)?)
        }
    };
    arrow::compute::concat_batches(&schema, &batches).map_err(bad)
}

/// The tasks of a dataset whose dict goals are per-task structs (FrankaKitchen-v1's), from its
/// first episode's `observations.desired_goal` fields; `None` when its goals are not such
/// structs.
pub(crate) fn goal_tasks(path: &Path) -> Result<Option<Vec<String>>, InputError> {
    let (storage, data, _) = open(path)?;
    let (id, dir) = episode_dirs(&data)?.remove(0);
    let batch = read_batch(&data_file(&dir, storage, id)?, storage)?;
    let desired = batch
        .column_by_name("observations")
        .and_then(|o| o.as_struct_opt())
        .and_then(|o| o.column_by_name("desired_goal"))
        .and_then(|g| g.as_struct_opt());
    Ok(desired.map(|g| g.fields().iter().map(|f| f.name().clone()).collect()))
}

pub(crate) fn read(path: &Path, spec: &EnvSpec) -> Result<ReadResult, InputError> {
    let (storage, data, metadata) = open(path)?;
    let meta_path = data.join("metadata.json");
    let dirs = episode_dirs(&data)?;
    minari::check_metadata(&metadata, &meta_path, spec, dirs.len(), &format!("{} holds", data.display()))?;
    let layout = TransitionsLayout::for_spec(spec, spec.source_carries_state());
    let mut episodes = Vec::with_capacity(dirs.len());
    for (id, dir) in &dirs {
        episodes.push(read_episode(dir, *id, storage, spec, &layout)?);
    }
    let dataset = data.parent().unwrap_or(data.as_path());
    let dataset_id = minari::dataset_id(Some(&metadata), dataset);
    let tag = if storage == Storage::Arrow { "minari-arrow" } else { "minari-parquet" };
    Ok(ReadResult { source: format!("ingest:{tag}:{dataset_id}"), episodes, terminal_rows_dropped: 0 })
}

/// Reads one episode directory. Structural problems (missing column, wrong type or width) are
/// returned as `Err`; this episode's own problems (values, rows) as `Ok(Err(..))`.
fn read_episode(
    dir: &Path,
    id: u64,
    storage: Storage,
    spec: &EnvSpec,
    layout: &TransitionsLayout,
) -> Result<Result<Episode, InputError>, InputError> {
    let file = data_file(dir, storage, id)?;
    let loc = Locator { file: file.clone() };
    let at = EpisodeAt { loc: &loc, id, prefix: String::new() };
    let batch = read_batch(&file, storage)?;
    let rows = batch.num_rows();
    if rows == 0 {
        return Ok(Err(loc.episode_err(
            "observations",
            id,
            "has no rows; an episode holds T+1 rows (T steps and the padding row)",
        )));
    }
    let episode = EpisodeBatch { batch: &batch, at: &at };
    let obs = episode.observations(spec)?;
    let steps = EpisodeSteps {
        actions: episode.numbers("actions", rows - 1)?,
        rewards: episode.numbers("rewards", rows - 1)?,
        terminated: episode.flags("terminations", rows - 1)?,
        truncated: episode.flags("truncations", rows - 1)?,
    };
    let built = minari::build_episode(&at, spec, layout, obs, steps)?;
    if let Some(problem) = check_total_steps(dir, id, rows - 1)? {
        return Ok(Err(problem));
    }
    Ok(built)
}

/// The episode's `metadata.json`, when present, must say `total_steps` = T, the file's rows
/// less the padding row; otherwise the episode is ragged (its problem, returned as `Some`).
fn check_total_steps(dir: &Path, id: u64, t: usize) -> Result<Option<InputError>, InputError> {
    let path = dir.join("metadata.json");
    if !path.exists() {
        return Ok(None);
    }
    let meta = minari::read_metadata(&path)?;
    let Some(total) = meta.get("total_steps").and_then(|v| v.as_u64()) else { return Ok(None) };
    Ok((total != t as u64).then(|| InputError {
        file: path,
        key: Some("total_steps".into()),
        episode: Some(id),
        message: format!(
            "says {total}, but the episode's data file has {} rows, T = {t} steps and the padding row; the episode is ragged",
            t + 1
        ),
    }))
}

/// One episode's batch as it is read, and the file and id its errors name.
struct EpisodeBatch<'a> {
    batch: &'a RecordBatch,
    at: &'a EpisodeAt<'a>,
}

impl EpisodeBatch<'_> {
    /// Column `name`; its absence is an error listing the columns there are.
    fn column(&self, name: &str) -> Result<&dyn Array, InputError> {
        self.batch.column_by_name(name).map(|c| c.as_ref()).ok_or_else(|| {
            let found: Vec<String> = self.batch.schema().fields().iter().map(|f| f.name().clone()).collect();
            self.at.err(
                name,
                format!(
                    "is missing; an episode file has the columns observations, actions, rewards, terminations, truncations (found: {})",
                    found.join(", ")
                ),
            )
        })
    }

    /// The first `rows` rows of column `name` as f32.
    fn numbers(&self, name: &str, rows: usize) -> Result<F32Array, InputError> {
        to_f32(self.column(name)?, rows, self.at, name)
    }

    /// The first `rows` rows of flag column `name` (booleans, or numbers: non-zero is true).
    fn flags(&self, name: &str, rows: usize) -> Result<Vec<bool>, InputError> {
        let array = self.column(name)?;
        if let Some(b) = array.as_boolean_opt() {
            check_no_nulls(array, rows, self.at, name)?;
            return Ok((0..rows).map(|i| b.value(i)).collect());
        }
        Ok(to_f32(array, rows, self.at, name)?.values.iter().map(|&v| v != 0.0).collect())
    }

    /// The observations (every row): a list column, or a struct of the observation vector and
    /// the goals.
    fn observations(&self, spec: &EnvSpec) -> Result<EpisodeObs, InputError> {
        let (column, rows) = (self.column("observations")?, self.batch.num_rows());
        let Some(dict) = column.as_struct_opt() else {
            let obs = to_f32(column, rows, self.at, "observations")?;
            return Ok(EpisodeObs { obs, path: "observations".into(), achieved: None, desired: None });
        };
        check_no_nulls(column, rows, self.at, "observations")?;
        let obs_key = minari::observation_key(spec);
        let path = format!("observations/{obs_key}");
        let Some(obs) = dict.column_by_name(obs_key) else {
            return Err(self.at.err(
                &path,
                format!("is missing from the dict observations (found: {})", field_names(dict).join(", ")),
            ));
        };
        let obs = to_f32(obs.as_ref(), rows, self.at, &path)?;
        let achieved = self.goal(dict, "achieved_goal", spec, rows)?;
        let desired = self.goal(dict, "desired_goal", spec, rows)?;
        Ok(EpisodeObs { obs, path, achieved, desired })
    }

    /// A dict observation's goal `name`: a list, or a struct of per-task lists joined in the
    /// spec's declared order; `None` when absent.
    fn goal(
        &self,
        dict: &StructArray,
        name: &str,
        spec: &EnvSpec,
        rows: usize,
    ) -> Result<Option<F32Array>, InputError> {
        let key = format!("observations/{name}");
        let Some(goal) = dict.column_by_name(name) else { return Ok(None) };
        let groups = spec.source.as_ref().map(|s| s.goal_groups.as_slice()).unwrap_or_default();
        let Some(tasks) = goal.as_struct_opt() else {
            if !groups.is_empty() {
                return Err(self.at.err(
                    &key,
                    format!(
                        "has type {}, but env spec `{}` declares per-task goals (source.goal_groups): expected a struct of one list per task",
                        goal.data_type(),
                        spec.name
                    ),
                ));
            }
            return Ok(Some(to_f32(goal.as_ref(), rows, self.at, &key)?));
        };
        if groups.is_empty() {
            return Err(self.at.err(
                &key,
                format!(
                    "is a struct of per-task goals ({}), but env spec `{}` declares no source.goal_groups",
                    field_names(tasks).join(", "),
                    spec.name
                ),
            ));
        }
        let names = field_names(tasks);
        let joined = minari::join_goal_tasks(&names, groups, &key, self.at.id, self.at.loc, |task, k| {
            let column = tasks.column_by_name(task).ok_or_else(|| self.at.err(k, "is missing"))?;
            to_f32(column.as_ref(), rows, self.at, k)
        })?;
        Ok(Some(joined))
    }
}

fn field_names(s: &StructArray) -> Vec<String> {
    s.fields().iter().map(|f| f.name().clone()).collect()
}

/// Refuses a null in the first `rows` rows of `array`.
fn check_no_nulls(array: &dyn Array, rows: usize, at: &EpisodeAt, key: &str) -> Result<(), InputError> {
    match array.logical_nulls().and_then(|n| (0..rows.min(n.len())).find(|&i| n.is_null(i))) {
        Some(row) => Err(at.err(key, format!("row {row} is null; expected a value in every row"))),
        None => Ok(()),
    }
}

/// The first `rows` rows of a numeric column as f32: a fixed-size list (`[rows, n]`) or a
/// plain column (`[rows]`), of float32, float64 or integers.
fn to_f32(array: &dyn Array, rows: usize, at: &EpisodeAt, key: &str) -> Result<F32Array, InputError> {
    if array.len() < rows {
        return Err(at.err(key, format!("has {} rows, expected at least {rows}", array.len())));
    }
    check_no_nulls(array, rows, at, key)?;
    let wrong_type = || {
        at.err(
            key,
            format!(
                "has type {}, expected a fixed-size list of numbers (fixed_size_list<float64>[n]) or numbers",
                array.data_type()
            ),
        )
    };
    if let Some(list) = array.as_fixed_size_list_opt() {
        let n = list.value_length() as usize;
        let values = list.values().slice(0, rows * n);
        check_no_nulls(values.as_ref(), rows * n, at, key)?;
        let values = numbers(values.as_ref()).ok_or_else(wrong_type)?;
        return Ok(F32Array { values, shape: vec![rows, n] });
    }
    let values = numbers(array.slice(0, rows).as_ref()).ok_or_else(wrong_type)?;
    Ok(F32Array { values, shape: vec![rows] })
}

/// A primitive numeric array's values as f32 (`as` conversion, as the HDF5 reader converts);
/// `None` for other types.
fn numbers(array: &dyn Array) -> Option<Vec<f32>> {
    use arrow::datatypes::*;
    fn cast<T: ArrowPrimitiveType>(a: &dyn Array, f: impl Fn(T::Native) -> f32) -> Vec<f32> {
        a.as_primitive::<T>().values().iter().map(|&v| f(v)).collect()
    }
    Some(match array.data_type() {
        DataType::Float32 => array.as_primitive::<Float32Type>().values().to_vec(),
        DataType::Float64 => cast::<Float64Type>(array, |v| v as f32),
        DataType::Int8 => cast::<Int8Type>(array, f32::from),
        DataType::Int16 => cast::<Int16Type>(array, f32::from),
        DataType::Int32 => cast::<Int32Type>(array, |v| v as f32),
        DataType::Int64 => cast::<Int64Type>(array, |v| v as f32),
        DataType::UInt8 => cast::<UInt8Type>(array, f32::from),
        DataType::UInt16 => cast::<UInt16Type>(array, f32::from),
        DataType::UInt32 => cast::<UInt32Type>(array, |v| v as f32),
        DataType::UInt64 => cast::<UInt64Type>(array, |v| v as f32),
        _ => return None,
    })
}
