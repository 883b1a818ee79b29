//! Typed access to a record batch's columns. A table of the wrong kind (a missing column, or
//! one of another type) is the user's error: it names the table, the column and what was
//! expected, instead of panicking on an `unwrap`.

use super::table::TableError;
use arrow::array::{
    Array, ArrowPrimitiveType, AsArray, DictionaryArray, FixedSizeListArray, PrimitiveArray, RecordBatch,
};
use arrow::datatypes::{Float32Type, Int32Type, UInt64Type};
use std::path::Path;

/// Column `name` of `batch` as array type `T`, or an error naming `table`, the column, the
/// expected type and what was found.
pub fn column<'a, T: Array + 'static>(batch: &'a RecordBatch, name: &str, table: &Path) -> Result<&'a T, TableError> {
    let col = batch.column_by_name(name).ok_or_else(|| TableError::Invalid {
        path: table.to_path_buf(),
        message: format!(
            "no column `{name}` (columns: {}); is this the right table for this command?",
            batch.schema().fields().iter().map(|f| f.name().as_str()).collect::<Vec<_>>().join(", ")
        ),
    })?;
    col.as_any().downcast_ref::<T>().ok_or_else(|| TableError::Invalid {
        path: table.to_path_buf(),
        message: format!(
            "column `{name}` is {}, expected {}; is this the right table for this command?",
            col.data_type(),
            short_type_name::<T>()
        ),
    })
}

/// A primitive column (`UInt64`, `Float32`, ...).
pub fn primitive<'a, T: ArrowPrimitiveType>(
    batch: &'a RecordBatch,
    name: &str,
    table: &Path,
) -> Result<&'a PrimitiveArray<T>, TableError> {
    column::<PrimitiveArray<T>>(batch, name, table)
}

/// A fixed-size list column of primitive values (a vector per row, e.g. `obs`): the list
/// array and its flattened values, checked to hold `T`s (and `width` values per row if given).
pub fn fixed_size_list<'a, T: ArrowPrimitiveType>(
    batch: &'a RecordBatch,
    name: &str,
    table: &Path,
    width: Option<usize>,
) -> Result<(&'a FixedSizeListArray, &'a PrimitiveArray<T>), TableError> {
    let list = column::<FixedSizeListArray>(batch, name, table)?;
    let invalid = |message: String| TableError::Invalid { path: table.to_path_buf(), message };
    let values = list.values().as_primitive_opt::<T>().ok_or_else(|| {
        invalid(format!("column `{name}` holds {} values, expected {}", list.value_type(), T::DATA_TYPE))
    })?;
    if let Some(w) = width
        && list.value_length() as usize != w
    {
        return Err(invalid(format!(
            "column `{name}` has {} values per row, expected {w} (the env spec's width)",
            list.value_length()
        )));
    }
    Ok((list, values))
}

/// A fixed-size list column of `f32` vectors whose every value is finite: a NaN or an
/// infinity is refused naming the column, the row and its episode, instead of flowing into a
/// model, a score or a policy that would then be NaN.
pub fn finite_f32_list<'a>(
    batch: &'a RecordBatch,
    name: &str,
    table: &Path,
    width: Option<usize>,
) -> Result<(&'a FixedSizeListArray, &'a PrimitiveArray<Float32Type>), TableError> {
    let (list, values) = fixed_size_list::<Float32Type>(batch, name, table, width)?;
    if let Some(i) = values.values().iter().position(|v| !v.is_finite()) {
        let row = i / (list.value_length().max(1) as usize);
        let episode = batch
            .column_by_name("episode")
            .and_then(|c| c.as_primitive_opt::<UInt64Type>())
            .map(|e| format!(" (episode {})", e.value(row)))
            .unwrap_or_default();
        return Err(TableError::Invalid {
            path: table.to_path_buf(),
            message: format!(
                "column `{name}` holds {} at row {row}{episode}; tables hold finite values only (fix or drop that episode at the source and ingest again)",
                values.value(i)
            ),
        });
    }
    Ok((list, values))
}

/// The names of a dictionary-encoded string column, one per row (e.g. `entity`).
pub fn dictionary_names(batch: &RecordBatch, name: &str, table: &Path) -> Result<Vec<String>, TableError> {
    let d = column::<DictionaryArray<Int32Type>>(batch, name, table)?;
    let names = d.values().as_string_opt::<i32>().ok_or_else(|| TableError::Invalid {
        path: table.to_path_buf(),
        message: format!("column `{name}` is a dictionary of {}, expected strings", d.values().data_type()),
    })?;
    d.keys()
        .iter()
        .map(|k| k.and_then(|k| names.is_valid(k as usize).then(|| names.value(k as usize).to_string())))
        .map(|n| {
            n.ok_or_else(|| TableError::Invalid {
                path: table.to_path_buf(),
                message: format!("column `{name}` has a null entry"),
            })
        })
        .collect()
}

/// `PrimitiveArray<Float32Type>` instead of the full module path of the type.
fn short_type_name<T>() -> String {
    let full = std::any::type_name::<T>();
    let mut out = String::new();
    let mut word = String::new();
    for c in full.chars() {
        if c.is_alphanumeric() || c == '_' || c == ':' {
            word.push(c);
        } else {
            out.push_str(word.rsplit("::").next().unwrap_or(""));
            word.clear();
            out.push(c);
        }
    }
    out.push_str(word.rsplit("::").next().unwrap_or(""));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float32Array, UInt64Array};
    use arrow::datatypes::{DataType, Field, Schema};
    use std::sync::Arc;

    #[test]
    fn wrong_or_missing_columns_are_named() {
        let schema = Arc::new(Schema::new(vec![Field::new("cai", DataType::Float32, false)]));
        let batch = RecordBatch::try_new(schema, vec![Arc::new(Float32Array::from(vec![1.0]))]).unwrap();
        let table = Path::new("influence");
        assert_eq!(column::<Float32Array>(&batch, "cai", table).unwrap().value(0), 1.0);
        let wrong = column::<UInt64Array>(&batch, "cai", table).unwrap_err().to_string();
        assert!(
            wrong.contains("influence")
                && wrong.contains("`cai` is Float32")
                && wrong.contains("PrimitiveArray<UInt64Type>"),
            "{wrong}"
        );
        let missing = column::<Float32Array>(&batch, "episode", table).unwrap_err().to_string();
        assert!(missing.contains("no column `episode` (columns: cai)"), "{missing}");
    }

    #[test]
    fn non_finite_values_are_refused_with_their_episode() {
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let schema = Arc::new(Schema::new(vec![
            Field::new("episode", DataType::UInt64, false),
            Field::new("obs", DataType::FixedSizeList(item.clone(), 2), false),
        ]));
        let batch = |v: Vec<f32>| {
            let obs = FixedSizeListArray::new(item.clone(), 2, Arc::new(Float32Array::from(v)), None);
            RecordBatch::try_new(schema.clone(), vec![Arc::new(UInt64Array::from(vec![3, 7])), Arc::new(obs)]).unwrap()
        };
        let table = Path::new("transitions/part-00000.parquet");
        assert!(finite_f32_list(&batch(vec![0.0, 1.0, 2.0, 3.0]), "obs", table, Some(2)).is_ok());
        let err = finite_f32_list(&batch(vec![0.0, 1.0, f32::NAN, 3.0]), "obs", table, Some(2)).unwrap_err();
        assert!(err.to_string().contains("column `obs` holds NaN at row 1 (episode 7)"), "{err}");
    }
}
