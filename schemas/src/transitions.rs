//! The canonical transitions table (schema version [`crate::metadata::SCHEMA_VERSION`]).
//!
//! One row per transition `(s_t, a_t, s_{t+1})` of an episode. Columns, in order:
//!
//! | column | type | meaning |
//! |---|---|---|
//! | `episode` | u64 | episode id, unique within the table; an episode never spans files |
//! | `t` | u32 | step index within the episode, 0-based and contiguous |
//! | `obs` | FixedSizeList<f32>[obs_dim] | state `s_t` in the env spec's layout |
//! | `action` | FixedSizeList<f32>[action_dim] | action `a_t` |
//! | `next_obs` | FixedSizeList<f32>[obs_dim] | state `s_{t+1}` |
//! | `reward` | f32 | reward of the transition |
//! | `terminated` | bool | the episode ended in a terminal state after this step |
//! | `truncated` | bool | the episode was cut (time limit, end of data) after this step |
//! | `achieved_goal` | FixedSizeList<f32>[goal_dim] | goal achieved in `s_t` (goal envs only) |
//! | `next_achieved_goal` | FixedSizeList<f32>[goal_dim] | goal achieved in `s_{t+1}` (goal envs only) |
//! | `desired_goal` | FixedSizeList<f32>[goal_dim] | goal of the episode at `t` (goal envs only) |
//! | `qpos`, `next_qpos` | FixedSizeList<f64>[nq] | simulator positions before / after (optional) |
//! | `qvel`, `next_qvel` | FixedSizeList<f64>[nv] | simulator velocities before / after (optional) |
//! | `mocap_pos`, `next_mocap_pos` | FixedSizeList<f64>[3 nmocap] | mocap body positions before / after (with the simulator columns, when the scene has mocap bodies) |
//!
//! Goal columns are present exactly when the env spec has a `[goal]` table. Simulator columns
//! are present when the data was collected in our simulator (or an ingest source carries them).

use crate::env::EnvSpec;
use arrow_schema::{DataType, Field, Schema};
use std::collections::HashMap;
use std::sync::Arc;

pub const EPISODE: &str = "episode";
pub const T: &str = "t";
pub const OBS: &str = "obs";
pub const ACTION: &str = "action";
pub const NEXT_OBS: &str = "next_obs";
pub const REWARD: &str = "reward";
pub const TERMINATED: &str = "terminated";
pub const TRUNCATED: &str = "truncated";
pub const ACHIEVED_GOAL: &str = "achieved_goal";
pub const NEXT_ACHIEVED_GOAL: &str = "next_achieved_goal";
pub const DESIRED_GOAL: &str = "desired_goal";
pub const QPOS: &str = "qpos";
pub const QVEL: &str = "qvel";
pub const NEXT_QPOS: &str = "next_qpos";
pub const NEXT_QVEL: &str = "next_qvel";
pub const MOCAP_POS: &str = "mocap_pos";
pub const NEXT_MOCAP_POS: &str = "next_mocap_pos";

/// Simulator-state dimensions of a transitions table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimDims {
    pub nq: usize,
    pub nv: usize,
    pub nmocap: usize,
}

/// The dimensions that fix a transitions schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TransitionsLayout {
    pub obs_dim: usize,
    pub action_dim: usize,
    /// `Some(dim)` when the table has goal columns.
    pub goal_dim: Option<usize>,
    /// `Some(..)` when the table has simulator-state columns.
    pub sim: Option<SimDims>,
}

impl TransitionsLayout {
    /// The layout of a spec's transitions, with or without simulator state.
    pub fn for_spec(spec: &EnvSpec, with_sim_state: bool) -> Self {
        TransitionsLayout {
            obs_dim: spec.obs_dim,
            action_dim: spec.action_dim,
            goal_dim: spec.goal.as_ref().map(|_| spec.goal_dim()),
            sim: if with_sim_state {
                spec.simulator.as_ref().map(|s| SimDims { nq: s.nq, nv: s.nv, nmocap: s.nmocap })
            } else {
                None
            },
        }
    }

    /// The Arrow schema, without table metadata (see [`Self::schema_with_metadata`]).
    pub fn schema(&self) -> Schema {
        let mut fields = vec![
            Field::new(EPISODE, DataType::UInt64, false),
            Field::new(T, DataType::UInt32, false),
            vector_field(OBS, DataType::Float32, self.obs_dim),
            vector_field(ACTION, DataType::Float32, self.action_dim),
            vector_field(NEXT_OBS, DataType::Float32, self.obs_dim),
            Field::new(REWARD, DataType::Float32, false),
            Field::new(TERMINATED, DataType::Boolean, false),
            Field::new(TRUNCATED, DataType::Boolean, false),
        ];
        if let Some(g) = self.goal_dim {
            for name in [ACHIEVED_GOAL, NEXT_ACHIEVED_GOAL, DESIRED_GOAL] {
                fields.push(vector_field(name, DataType::Float32, g));
            }
        }
        if let Some(SimDims { nq, nv, nmocap }) = self.sim {
            fields.push(vector_field(QPOS, DataType::Float64, nq));
            fields.push(vector_field(QVEL, DataType::Float64, nv));
            fields.push(vector_field(NEXT_QPOS, DataType::Float64, nq));
            fields.push(vector_field(NEXT_QVEL, DataType::Float64, nv));
            if nmocap > 0 {
                fields.push(vector_field(MOCAP_POS, DataType::Float64, 3 * nmocap));
                fields.push(vector_field(NEXT_MOCAP_POS, DataType::Float64, 3 * nmocap));
            }
        }
        Schema::new(fields)
    }

    /// The schema with the `caiac.*` key-value metadata of a transitions table.
    pub fn schema_with_metadata(&self, spec: &EnvSpec, source: &str) -> Arc<Schema> {
        let meta = table_metadata("transitions", spec, source);
        Arc::new(self.schema().with_metadata(meta))
    }

    /// Reads the layout back from a schema, checking every column's name and type.
    pub fn from_schema(schema: &Schema) -> Result<Self, String> {
        let dim = |name: &str, inner: DataType| -> Result<Option<usize>, String> {
            match schema.field_with_name(name) {
                Err(_) => Ok(None),
                Ok(f) => match f.data_type() {
                    DataType::FixedSizeList(item, n) if *item.data_type() == inner => Ok(Some(*n as usize)),
                    other => Err(format!("column `{name}` has type {other}, expected FixedSizeList<{inner}>")),
                },
            }
        };
        let need = |name: &str, d: Option<usize>| d.ok_or_else(|| format!("column `{name}` is missing"));
        let layout = TransitionsLayout {
            obs_dim: need(OBS, dim(OBS, DataType::Float32)?)?,
            action_dim: need(ACTION, dim(ACTION, DataType::Float32)?)?,
            goal_dim: dim(ACHIEVED_GOAL, DataType::Float32)?,
            sim: match (dim(QPOS, DataType::Float64)?, dim(QVEL, DataType::Float64)?) {
                (Some(nq), Some(nv)) => {
                    Some(SimDims { nq, nv, nmocap: dim(MOCAP_POS, DataType::Float64)?.unwrap_or(0) / 3 })
                }
                _ => None,
            },
        };
        let expected = layout.schema();
        for f in expected.fields() {
            let got = schema.field_with_name(f.name()).map_err(|_| format!("column `{}` is missing", f.name()))?;
            if got.data_type() != f.data_type() {
                return Err(format!("column `{}` has type {}, expected {}", f.name(), got.data_type(), f.data_type()));
            }
        }
        Ok(layout)
    }
}

/// `caiac.*` metadata for a table of the given kind.
pub fn table_metadata(table: &str, spec: &EnvSpec, source: &str) -> HashMap<String, String> {
    use crate::metadata::*;
    HashMap::from([
        (TABLE.to_string(), table.to_string()),
        (SCHEMA_VERSION_KEY.to_string(), SCHEMA_VERSION.to_string()),
        (ENV_NAME.to_string(), spec.name.clone()),
        (ENV_HASH.to_string(), spec.content_hash()),
        (SOURCE.to_string(), source.to_string()),
    ])
}

/// A non-null fixed-size vector column of `dim` values of `inner`.
pub fn vector_field(name: &str, inner: DataType, dim: usize) -> Field {
    Field::new(name, DataType::FixedSizeList(Arc::new(Field::new("item", inner, false)), dim as i32), false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn push2_schema_has_goal_and_sim_columns() {
        let spec = EnvSpec::builtin("push2").unwrap();
        let layout = TransitionsLayout::for_spec(&spec, true);
        let schema = layout.schema();
        let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
        assert_eq!(
            names,
            [
                "episode",
                "t",
                "obs",
                "action",
                "next_obs",
                "reward",
                "terminated",
                "truncated",
                "achieved_goal",
                "next_achieved_goal",
                "desired_goal",
                "qpos",
                "qvel",
                "next_qpos",
                "next_qvel"
            ]
        );
        assert_eq!(TransitionsLayout::from_schema(&schema).unwrap(), layout);
        assert_eq!(layout.sim, Some(SimDims { nq: 19, nv: 17, nmocap: 0 }));
        assert_eq!(layout.goal_dim, Some(6));
    }

    #[test]
    fn kitchen_schema_has_no_goal_or_sim_columns() {
        let spec = EnvSpec::builtin("kitchen").unwrap();
        let layout = TransitionsLayout::for_spec(&spec, true);
        assert_eq!(layout.goal_dim, None);
        assert_eq!(layout.sim, None);
        assert_eq!(layout.schema().fields().len(), 8);
    }

    #[test]
    fn from_schema_rejects_wrong_types() {
        let mut fields: Vec<Field> = TransitionsLayout::for_spec(&EnvSpec::builtin("kitchen").unwrap(), false)
            .schema()
            .fields()
            .iter()
            .map(|f| f.as_ref().clone())
            .collect();
        fields[5] = Field::new(REWARD, DataType::Float64, false);
        let err = TransitionsLayout::from_schema(&Schema::new(fields)).unwrap_err();
        assert_eq!(err, "column `reward` has type Float64, expected Float32");
    }

    #[test]
    fn metadata_names_spec_and_version() {
        let spec = EnvSpec::builtin("push2").unwrap();
        let schema = TransitionsLayout::for_spec(&spec, false).schema_with_metadata(&spec, "test");
        let m = schema.metadata();
        assert_eq!(m["caiac.table"], "transitions");
        assert_eq!(m["caiac.schema_version"], "1");
        assert_eq!(m["caiac.env.name"], "push2");
        assert_eq!(m["caiac.env.hash"], spec.content_hash());
    }
}
