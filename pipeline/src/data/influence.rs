//! The influence table's format: one row per transition and entity (long format), with the
//! per-step CAI, its smoothed value and the `controlled` flag at the applied theta.

use arrow::array::{ArrayRef, BooleanArray, DictionaryArray, Float32Array, Int32Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Int32Type, Schema};
use caiac_schemas::EnvSpec;
use std::sync::Arc;

/// The influence table's schema (long format: one row per transition and entity).
pub fn influence_schema(spec: &EnvSpec, source: &str, model_hash: &str) -> Arc<Schema> {
    let mut meta = caiac_schemas::transitions::table_metadata("influence", spec, source);
    meta.insert("caiac.model.hash".into(), model_hash.into());
    Arc::new(
        Schema::new(vec![
            Field::new("episode", DataType::UInt64, false),
            Field::new("t", DataType::UInt32, false),
            Field::new("entity", DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8)), false),
            Field::new("cai", DataType::Float32, false),
            Field::new("cai_smoothed", DataType::Float32, false),
            Field::new("controlled", DataType::Boolean, false),
        ])
        .with_metadata(meta),
    )
}

/// One influence batch for `keys.len()` states: row `s * entities + j` is state `keys[s]` and
/// entity `j` (spec order); `cai`, `smoothed` and `controlled` are laid out the same way.
pub fn influence_batch(schema: &Arc<Schema>, entities: &[String], keys: &[(u64, u32)], cai: Vec<f32>, smoothed: Vec<f32>, controlled: Vec<bool>) -> Result<RecordBatch, arrow::error::ArrowError> {
    let n_ent = entities.len();
    let rows = keys.len() * n_ent;
    let names = Arc::new(StringArray::from(entities.to_vec()));
    let entity: ArrayRef = Arc::new(DictionaryArray::<Int32Type>::try_new(Int32Array::from_iter_values((0..rows).map(|r| (r % n_ent) as i32)), names)?);
    RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(UInt64Array::from_iter_values(keys.iter().flat_map(|k| std::iter::repeat_n(k.0, n_ent)))),
            Arc::new(UInt32Array::from_iter_values(keys.iter().flat_map(|k| std::iter::repeat_n(k.1, n_ent)))),
            entity,
            Arc::new(Float32Array::from(cai)),
            Arc::new(Float32Array::from(smoothed)),
            Arc::new(BooleanArray::from(controlled)),
        ],
    )
}
