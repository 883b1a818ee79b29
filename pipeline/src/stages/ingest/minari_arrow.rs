//! PLACEHOLDER (work in progress, not to be merged as is).
use super::{InputError, ReadResult};
use caiac_schemas::EnvSpec;
use std::path::Path;

pub(crate) fn read(path: &Path, _spec: &EnvSpec) -> Result<ReadResult, InputError> {
    Err(InputError { file: path.to_path_buf(), key: None, episode: None, message: "not yet written".into() })
}

/// Whether `dir` is a Minari dataset in Arrow or Parquet storage.
pub(crate) fn is_arrow_storage(_dir: &Path) -> bool {
    false
}
