//! Typed reads from HDF5 datasets with errors in ingest's terms.
//!
//! `hdf5-reader` never converts between numeric types, and h5py stores numpy booleans as an
//! enum over int8, so every read dispatches on the stored datatype.

use super::{InputError, Locator};
use hdf5_reader::group::Group;
use hdf5_reader::{Dataset, Datatype, Hdf5File};

/// A numeric array read as f32, with its shape.
pub struct F32Array {
    pub values: Vec<f32>,
    pub shape: Vec<usize>,
}

impl F32Array {
    /// Rows and per-row width of a 1-D (width 1) or 2-D array.
    pub fn rows_cols(&self, loc: &Locator, key: &str, episode: Option<u64>) -> Result<(usize, usize), InputError> {
        match self.shape.as_slice() {
            [n] => Ok((*n, 1)),
            [n, d] => Ok((*n, *d)),
            other => {
                let msg = format!("has shape {other:?}, expected a 1-D or 2-D array");
                Err(match episode {
                    Some(e) => loc.episode_err(key, e, msg),
                    None => loc.err(key, msg),
                })
            }
        }
    }
}

fn int_info(dt: &Datatype) -> Option<(usize, bool)> {
    match dt {
        Datatype::FixedPoint { size, signed, .. } => Some((*size as usize, *signed)),
        Datatype::Enum { base, .. } => int_info(base),
        _ => None,
    }
}

/// Reads any float, integer or boolean dataset as f32.
pub fn read_f32(ds: &Dataset, loc: &Locator, key: &str) -> Result<F32Array, InputError> {
    let shape: Vec<usize> = ds.shape().iter().map(|&d| d as usize).collect();
    let read_err = |e: hdf5_reader::error::Error| loc.err(key, format!("cannot read: {e}"));
    let values: Vec<f32> = match ds.dtype() {
        Datatype::FloatingPoint { size: 4, .. } => ds.read_array::<f32>().map_err(read_err)?.iter().copied().collect(),
        Datatype::FloatingPoint { size: 8, .. } => {
            ds.read_array::<f64>().map_err(read_err)?.iter().map(|&x| x as f32).collect()
        }
        dt @ (Datatype::FixedPoint { .. } | Datatype::Enum { .. }) => {
            let (size, signed) = int_info(dt).ok_or_else(|| loc.err(key, format!("unsupported datatype {dt:?}")))?;
            let bytes = ds.read_native_bytes().map_err(read_err)?;
            bytes
                .chunks_exact(size)
                .map(|c| match (size, signed) {
                    (1, true) => c[0] as i8 as f32,
                    (1, false) => c[0] as f32,
                    (2, true) => i16::from_ne_bytes([c[0], c[1]]) as f32,
                    (2, false) => u16::from_ne_bytes([c[0], c[1]]) as f32,
                    (4, true) => i32::from_ne_bytes([c[0], c[1], c[2], c[3]]) as f32,
                    (4, false) => u32::from_ne_bytes([c[0], c[1], c[2], c[3]]) as f32,
                    (8, true) => i64::from_ne_bytes(c.try_into().expect("8 bytes")) as f32,
                    _ => u64::from_ne_bytes(c.try_into().expect("8 bytes")) as f32,
                })
                .collect()
        }
        other => return Err(loc.err(key, format!("has datatype {other:?}, expected numbers or booleans"))),
    };
    Ok(F32Array { values, shape })
}

/// Reads a boolean (h5py enum), integer or float dataset as booleans (non-zero = true).
pub fn read_bool(ds: &Dataset, loc: &Locator, key: &str) -> Result<(Vec<bool>, Vec<usize>), InputError> {
    let a = read_f32(ds, loc, key)?;
    Ok((a.values.iter().map(|&v| v != 0.0).collect(), a.shape))
}

/// Opens an HDF5 file, saying clearly when it is not one.
pub fn open(loc: &Locator) -> Result<Hdf5File, InputError> {
    Hdf5File::open(&loc.file).map_err(|e| loc.file_err(format!("cannot open as HDF5: {e}")))
}

/// Member names of a group: (groups, datasets).
pub fn members(group: &Group, loc: &Locator, key: &str) -> Result<(Vec<String>, Vec<String>), InputError> {
    group.member_names().map_err(|e| loc.err(key, format!("cannot list members: {e}")))
}
