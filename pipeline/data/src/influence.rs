//! The influence table's format: one row per transition and entity (long format), with the
//! per-step CAI, its smoothed value and the `controlled` flag at the applied theta.

use arrow::array::{
    ArrayRef, BooleanArray, DictionaryArray, Float32Array, Int32Array, RecordBatch, StringArray, UInt32Array,
    UInt64Array,
};
use arrow::datatypes::{DataType, Field, Int32Type, Schema};
use caiac_schemas::EnvSpec;
use std::sync::Arc;

/// The influence table's schema (long format: one row per transition and entity), with the
/// applied theta and the scored transitions table's content hash in its metadata.
pub fn influence_schema(spec: &EnvSpec, source: &str, model_hash: &str, theta: &Theta, data_hash: &str) -> Arc<Schema> {
    let mut meta = caiac_schemas::transitions::table_metadata("influence", spec, source);
    meta.insert("caiac.model.hash".into(), model_hash.into());
    meta.insert(caiac_schemas::metadata::derived_from("transitions"), data_hash.into());
    meta.extend(theta.metadata());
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

/// Metadata key of what an influence table's `cai` column scores: absent for causal action
/// influence, `mask` for a transformer's attention mask (the CoDA baselines).
pub const SCORER: &str = "caiac.influence.scorer";
/// Metadata key of CoDA's binarization threshold of a mask-scored table's `component` column.
pub const COMPONENT_THRESHOLD: &str = "caiac.influence.component_threshold";
/// The column of a mask-scored table holding each entity's component: the bitmask of the
/// input tokens (entities in spec order, then the action) weakly connected to it.
pub const COMPONENT: &str = "component";

/// The influence schema of a mask-scored table: `base` with the [`COMPONENT`] column and the
/// scorer's metadata.
pub fn mask_influence_schema(base: &Schema, component_threshold: f64) -> Arc<Schema> {
    let mut meta = base.metadata().clone();
    meta.insert(SCORER.into(), "mask".into());
    meta.insert(COMPONENT_THRESHOLD.into(), component_threshold.to_string());
    let mut fields: Vec<Field> = base.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.push(Field::new(COMPONENT, DataType::UInt64, false));
    Arc::new(Schema::new(fields).with_metadata(meta))
}

/// The bits of a mask-scored table's tokens, as CoDA's plan and sampler read its [`COMPONENT`]
/// column.
#[derive(Debug, Clone)]
pub struct ComponentBits {
    /// Per object entity (the order of `PlanParams::objects`): its token's bit.
    pub objects: Vec<u64>,
    /// The bits of the tokens a swapped set may not contain: the action and the agent.
    pub excluded: u64,
    /// The action token's bit.
    pub action: u64,
}

impl ComponentBits {
    /// The bits of a spec's mask tokens: entities in spec order, then the action.
    pub fn for_spec(spec: &EnvSpec) -> ComponentBits {
        let bit = |i: usize| 1u64 << i;
        let objects = spec.entities.iter().enumerate().filter(|(_, e)| !e.agent).map(|(i, _)| bit(i)).collect();
        let agent = spec.entities.iter().enumerate().filter(|(_, e)| e.agent).fold(0, |m, (i, _)| m | bit(i));
        let action = bit(spec.entities.len());
        ComponentBits { objects, excluded: agent | action, action }
    }
}

/// [`influence_batch`] with the [`COMPONENT`] column (laid out as `cai`).
pub fn mask_influence_batch(
    schema: &Arc<Schema>,
    entities: &[String],
    keys: &[(u64, u32)],
    cai: Vec<f32>,
    smoothed: Vec<f32>,
    controlled: Vec<bool>,
    component: Vec<u64>,
) -> Result<RecordBatch, arrow::error::ArrowError> {
    let base_fields: Vec<Field> =
        schema.fields().iter().filter(|f| f.name() != COMPONENT).map(|f| f.as_ref().clone()).collect();
    let base = Arc::new(Schema::new(base_fields).with_metadata(schema.metadata().clone()));
    let b = influence_batch(&base, entities, keys, cai, smoothed, controlled)?;
    let mut columns = b.columns().to_vec();
    columns.push(Arc::new(UInt64Array::from(component)));
    RecordBatch::try_new(schema.clone(), columns)
}

/// One influence batch for `keys.len()` states: row `s * entities + j` is state `keys[s]` and
/// entity `j` (spec order); `cai`, `smoothed` and `controlled` are laid out the same way.
pub fn influence_batch(
    schema: &Arc<Schema>,
    entities: &[String],
    keys: &[(u64, u32)],
    cai: Vec<f32>,
    smoothed: Vec<f32>,
    controlled: Vec<bool>,
) -> Result<RecordBatch, arrow::error::ArrowError> {
    let n_ent = entities.len();
    let rows = keys.len() * n_ent;
    let names = Arc::new(StringArray::from(entities.to_vec()));
    let entity: ArrayRef = Arc::new(DictionaryArray::<Int32Type>::try_new(
        Int32Array::from_iter_values((0..rows).map(|r| (r % n_ent) as i32)),
        names,
    )?);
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

/// Metadata key of the theta an influence table's `controlled` column was thresholded at.
pub const THETA: &str = "caiac.influence.theta";
/// Metadata key of where that theta came from (`spec`, `oracle` or `user`).
pub const THETA_SOURCE: &str = "caiac.influence.theta_source";

/// The CAI threshold theta a user asks for (`--threshold`, or `[score] threshold` in a job
/// file): the env spec's value, the value calibrated against the simulator oracle, or a
/// number. Written as `"spec"`, `"oracle"` or the number.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Threshold {
    Spec,
    Oracle,
    Value(f64),
}

impl std::str::FromStr for Threshold {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "spec" => Ok(Threshold::Spec),
            "oracle" => Ok(Threshold::Oracle),
            _ => match s.parse::<f64>() {
                Ok(v) if v.is_finite() && v >= 0.0 => Ok(Threshold::Value(v)),
                _ => Err(format!("threshold `{s}`: expected \"spec\", \"oracle\" or a finite number >= 0")),
            },
        }
    }
}

impl std::fmt::Display for Threshold {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Threshold::Spec => f.write_str("spec"),
            Threshold::Oracle => f.write_str("oracle"),
            Threshold::Value(v) => write!(f, "{v}"),
        }
    }
}

impl serde::Serialize for Threshold {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Threshold::Value(v) => s.serialize_f64(*v),
            other => s.serialize_str(&other.to_string()),
        }
    }
}

impl<'de> serde::Deserialize<'de> for Threshold {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(serde::Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(f64),
            Integer(i64),
            Name(String),
        }
        match Raw::deserialize(d)? {
            Raw::Number(v) => v.to_string().parse(),
            Raw::Integer(v) => v.to_string().parse(),
            Raw::Name(s) => s.parse(),
        }
        .map_err(serde::de::Error::custom)
    }
}

/// Where an applied theta came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ThetaSource {
    Spec,
    Oracle,
    User,
    /// The reference code's fixed value for an attention-mask baseline (CoDA-action).
    Reference,
}

/// The theta an influence table was thresholded at, and where it came from. Recorded in the
/// table's metadata ([`THETA`], [`THETA_SOURCE`]), from which augment and report read it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Theta {
    pub value: f64,
    pub source: ThetaSource,
}

impl Theta {
    /// The theta to apply for a request: the spec's value, the calibrated one (`calibrated`,
    /// from `caiac calibrate`; required for [`Threshold::Oracle`]) or the given number.
    pub fn resolve(request: Threshold, spec: &EnvSpec, calibrated: Option<f64>) -> Result<Theta, String> {
        match request {
            Threshold::Spec => Ok(Theta { value: spec.influence.threshold, source: ThetaSource::Spec }),
            Threshold::Value(value) => Ok(Theta { value, source: ThetaSource::User }),
            Threshold::Oracle => match calibrated {
                Some(value) => Ok(Theta { value, source: ThetaSource::Oracle }),
                None => Err("threshold `oracle` needs the calibrated value: run `caiac calibrate` and pass the theta it prints as --threshold".into()),
            },
        }
    }

    /// The table metadata entries that record it.
    pub fn metadata(&self) -> [(String, String); 2] {
        let source =
            serde_json::to_value(self.source).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default();
        [(THETA.to_string(), self.value.to_string()), (THETA_SOURCE.to_string(), source)]
    }

    /// Reads the theta recorded in an influence table's metadata.
    pub fn from_metadata(
        metadata: &std::collections::BTreeMap<String, String>,
        table: &std::path::Path,
    ) -> Result<Theta, crate::table::TableError> {
        let invalid = |message: String| crate::table::TableError::Invalid { path: table.to_path_buf(), message };
        let value = metadata
            .get(THETA)
            .ok_or_else(|| {
                invalid(format!(
                    "no `{THETA}` metadata; expected an influence table written by `caiac score` (rescore older tables)"
                ))
            })?
            .parse::<f64>()
            .map_err(|e| invalid(format!("`{THETA}` metadata: {e}")))?;
        let source = metadata
            .get(THETA_SOURCE)
            .map(|s| serde_json::from_value(serde_json::Value::String(s.clone())))
            .transpose()
            .map_err(|e| invalid(format!("`{THETA_SOURCE}` metadata: {e}")))?;
        Ok(Theta { value, source: source.unwrap_or(ThetaSource::User) })
    }
}
