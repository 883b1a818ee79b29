//! Typed access to a record batch's columns. A table of the wrong kind (a missing column, or
//! one of another type) is the user's error: it names the table, the column and what was
//! expected, instead of panicking on an `unwrap`.

use super::table::TableError;
use arrow::array::{Array, RecordBatch};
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
        message: format!("column `{name}` is {}, expected {}; is this the right table for this command?", col.data_type(), short_type_name::<T>()),
    })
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
        assert!(wrong.contains("influence") && wrong.contains("`cai` is Float32") && wrong.contains("PrimitiveArray<UInt64Type>"), "{wrong}");
        let missing = column::<Float32Array>(&batch, "episode", table).unwrap_err().to_string();
        assert!(missing.contains("no column `episode` (columns: cai)"), "{missing}");
    }
}
