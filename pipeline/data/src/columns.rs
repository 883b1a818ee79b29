//! Typed access to a record batch's columns. A table of the wrong kind (a missing column, or
//! one of another type) is the user's error: it names the table, the column and what was
//! expected, instead of panicking on an `unwrap`.

use super::table::TableError;
use arrow::array::{
    Array, ArrowPrimitiveType, AsArray, DictionaryArray, FixedSizeListArray, PrimitiveArray, RecordBatch,
};
use arrow::datatypes::{DataType, Float32Type, Float64Type, Int32Type, Schema, UInt64Type};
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
        return Err(not_finite(batch, name, row, values.value(i) as f64, table));
    }
    Ok((list, values))
}

/// Every float column of `batch` (plain or a fixed-size list of floats) holds finite values
/// only; the first NaN or infinity is refused like [`finite_f32_list`] refuses it.
pub fn check_finite(batch: &RecordBatch, table: &Path) -> Result<(), TableError> {
    fn first_bad<T: ArrowPrimitiveType>(values: &PrimitiveArray<T>) -> Option<(usize, f64)>
    where
        T::Native: Into<f64>,
    {
        values.values().iter().map(|&v| v.into()).enumerate().find(|(_, v): &(usize, f64)| !v.is_finite())
    }
    for (field, col) in batch.schema().fields().iter().zip(batch.columns()) {
        let (values, width) = match col.as_fixed_size_list_opt() {
            Some(list) => (list.values().as_ref(), list.value_length().max(1) as usize),
            None => (col.as_ref(), 1),
        };
        let bad = if let Some(v) = values.as_primitive_opt::<Float32Type>() {
            first_bad(v)
        } else if let Some(v) = values.as_primitive_opt::<Float64Type>() {
            first_bad(v)
        } else {
            None
        };
        if let Some((i, value)) = bad {
            return Err(not_finite(batch, field.name(), i / width, value, table));
        }
    }
    Ok(())
}

/// Checks that a table file's columns are exactly `expected`'s (names, types, nullability),
/// naming the first difference in our words: a file rewritten by another tool with an extra
/// column, a nullable column or a list whose item field has another name is refused here, not
/// deep inside a stage with Arrow's message.
pub fn check_fields(actual: &Schema, expected: &Schema, what: &str, table: &Path) -> Result<(), TableError> {
    let invalid = |message: String| Err(TableError::Invalid { path: table.to_path_buf(), message });
    for want in expected.fields() {
        let Ok(have) = actual.field_with_name(want.name()) else {
            return invalid(format!(
                "has no column `{}` ({} expected by {what})",
                want.name(),
                describe(want.data_type())
            ));
        };
        if have.data_type() != want.data_type() {
            return invalid(format!(
                "column `{}` is {}, but {what} has {}; was the file rewritten by another tool? Redo the table with caiac",
                want.name(),
                describe(have.data_type()),
                describe(want.data_type())
            ));
        }
        if have.is_nullable() && !want.is_nullable() {
            return invalid(format!(
                "column `{}` is declared nullable, but {what} declares it non-null; redo the table with caiac",
                want.name()
            ));
        }
    }
    if let Some(extra) = actual.fields().iter().find(|f| expected.field_with_name(f.name()).is_err()) {
        return invalid(format!(
            "has a column `{}` that {what} does not have (columns expected: {})",
            extra.name(),
            expected.fields().iter().map(|f| f.name().as_str()).collect::<Vec<_>>().join(", ")
        ));
    }
    Ok(())
}

/// A column type in words, with a list's item field (its name is part of the type).
fn describe(t: &DataType) -> String {
    match t {
        DataType::FixedSizeList(item, n) => {
            format!("a list of {n} {} (item field `{}`)", item.data_type(), item.name())
        }
        DataType::List(item) => format!("a list of {} (item field `{}`)", item.data_type(), item.name()),
        other => other.to_string(),
    }
}

/// The error for a value that is not finite at `row` of column `name`, with the row's episode.
fn not_finite(batch: &RecordBatch, name: &str, row: usize, value: f64, table: &Path) -> TableError {
    let episode = batch
        .column_by_name("episode")
        .and_then(|c| c.as_primitive_opt::<UInt64Type>())
        .map(|e| format!(" (episode {})", e.value(row)))
        .unwrap_or_default();
    TableError::Invalid {
        path: table.to_path_buf(),
        message: format!(
            "column `{name}` holds {value} at row {row}{episode}; tables hold finite values only (fix or drop that episode at the source and ingest again)"
        ),
    }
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
    use arrow::array::{Float32Array, Float64Array, UInt64Array};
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
        // check_finite looks at every float column, lists and plain ones alike.
        assert!(check_finite(&batch(vec![0.0, 1.0, 2.0, 3.0]), table).is_ok());
        let err = check_finite(&batch(vec![0.0, 1.0, 2.0, f32::INFINITY]), table).unwrap_err();
        assert!(err.to_string().contains("column `obs` holds inf at row 1 (episode 7)"), "{err}");
        let plain = Arc::new(Schema::new(vec![Field::new("reward", DataType::Float64, false)]));
        let rewards = RecordBatch::try_new(plain, vec![Arc::new(Float64Array::from(vec![0.0, f64::NAN]))]).unwrap();
        let err = check_finite(&rewards, table).unwrap_err();
        assert!(err.to_string().contains("column `reward` holds NaN at row 1"), "{err}");
    }

    #[test]
    fn a_file_of_another_layout_is_named_in_our_words() {
        let table = Path::new("transitions/part-00000.parquet");
        let list = |item: &str| DataType::FixedSizeList(Arc::new(Field::new(item, DataType::Float32, false)), 2);
        let expected =
            Schema::new(vec![Field::new("episode", DataType::UInt64, false), Field::new("obs", list("item"), false)]);
        let check = |fields: Vec<Field>| check_fields(&Schema::new(fields), &expected, "the layout", table);
        assert!(check(expected.fields().iter().map(|f| f.as_ref().clone()).collect()).is_ok());
        let err =
            check(vec![Field::new("episode", DataType::UInt64, false), Field::new("obs", list("element"), false)]);
        assert!(err.unwrap_err().to_string().contains("column `obs` is a list of 2 Float32 (item field `element`)"));
        let err = check(vec![Field::new("episode", DataType::UInt64, true), Field::new("obs", list("item"), false)]);
        assert!(err.unwrap_err().to_string().contains("column `episode` is declared nullable"));
        let err = check(vec![Field::new("episode", DataType::UInt64, false)]);
        assert!(err.unwrap_err().to_string().contains("has no column `obs`"));
        let mut extra: Vec<Field> = expected.fields().iter().map(|f| f.as_ref().clone()).collect();
        extra.push(Field::new("note", DataType::Utf8, true));
        assert!(check(extra).unwrap_err().to_string().contains("has a column `note`"));
    }
}
