//! What the kitchen stages share about a kitchen env spec (`kitchen-minari`): its goal tasks
//! in the simulator's observation and in the canonical one, and the skill model's state and
//! goal (docs/METHOD.md section 13, "State and goal").

use crate::sim::kitchen;
use caiac_schemas::EnvSpec;

/// Whether `spec` is a kitchen spec (the `franka_kitchen` scene): its policies are skill models.
pub fn is_kitchen(spec: &EnvSpec) -> bool {
    spec.simulator.as_ref().is_some_and(|s| s.scene == "franka_kitchen")
}

/// The stat of a kitchen transitions table that lists its demonstrations (episode ids):
/// `collect` writes the scripted episodes that completed what they were scripted to do; the
/// skill trainer imitates those only.
pub const DEMONSTRATIONS: &str = "demonstrations";

/// One goal task of a kitchen spec: its FrankaKitchen-v1 name, its element's indices in the
/// simulator's 59-dim observation (for the completion test) and in the canonical observation.
#[derive(Debug, Clone, PartialEq)]
pub struct GoalTask {
    pub name: String,
    pub source: Vec<usize>,
    pub canonical: Vec<usize>,
}

/// The spec's goal tasks (its goal groups, in order); empty without a goal or source layout.
pub fn goal_tasks(spec: &EnvSpec) -> Result<Vec<GoalTask>, String> {
    let (Some(source), Some(goal)) = (&spec.source, &spec.goal) else {
        return Ok(Vec::new());
    };
    // Canonical index -> source index, through the copy parts.
    let mut to_source = Vec::new();
    for part in &source.obs {
        match part {
            caiac_schemas::SourcePart::Copy(s) => to_source.extend(s.range().map(Some)),
            caiac_schemas::SourcePart::Sum { from, .. } => to_source.extend(from.range().map(|_| None)),
        }
    }
    let dims: Vec<usize> = goal.achieved.iter().flat_map(|s| s.range()).collect();
    let mut at = 0;
    let mut tasks = Vec::new();
    for g in &source.goal_groups {
        if kitchen::task_goal(&g.name).is_none() {
            return Err(format!(
                "env spec `{}`: goal group `{}` is not a FrankaKitchen-v1 task (bottom burner, top burner, light switch, slide cabinet, hinge cabinet, microwave, kettle)",
                spec.name, g.name
            ));
        }
        let canonical = dims[at..at + g.dim].to_vec();
        let idx: Option<Vec<usize>> = canonical.iter().map(|&c| to_source.get(c).copied().flatten()).collect();
        let idx = idx.ok_or_else(|| format!("env spec `{}`: goal group `{}` reads summed dims", spec.name, g.name))?;
        tasks.push(GoalTask { name: g.name.clone(), source: idx, canonical });
        at += g.dim;
    }
    Ok(tasks)
}

/// The skill model's state and goal in a kitchen spec's canonical observation: the state is
/// every entity's joint positions (the agent's, then each object's), the goal every object's
/// (the reference's 30-dim state and 21-dim goal). An entity's positions are the first
/// `qpos` dims of its observation slice (its whole slice when the spec has no `qpos`).
#[derive(Debug, Clone, PartialEq)]
pub struct SkillLayout {
    /// Canonical observation indices of the state, and of the goal.
    pub state_dims: Vec<usize>,
    pub goal_dims: Vec<usize>,
    /// The agent's positions in the state vector (its first dims).
    pub agent_state: Vec<usize>,
    /// Per object entity (spec order): its positions in the state vector, and in the goal.
    pub object_state: Vec<Vec<usize>>,
    pub object_goal: Vec<Vec<usize>>,
    pub object_names: Vec<String>,
}

impl SkillLayout {
    pub fn of(spec: &EnvSpec) -> Self {
        let positions = |e: &caiac_schemas::Entity| {
            let width = e.qpos.as_ref().map_or(e.obs.len(), |q| q.len()).min(e.obs.len());
            (e.obs.start..e.obs.start + width).collect::<Vec<usize>>()
        };
        let mut state_dims: Vec<usize> = spec.entities.iter().filter(|e| e.agent).flat_map(positions).collect();
        let agent_state = (0..state_dims.len()).collect();
        let (mut goal_dims, mut object_state, mut object_goal, mut object_names) = (vec![], vec![], vec![], vec![]);
        for e in spec.objects() {
            let p = positions(e);
            object_state.push((state_dims.len()..state_dims.len() + p.len()).collect());
            object_goal.push((goal_dims.len()..goal_dims.len() + p.len()).collect());
            object_names.push(e.name.clone());
            state_dims.extend_from_slice(&p);
            goal_dims.extend_from_slice(&p);
        }
        SkillLayout { state_dims, goal_dims, agent_state, object_state, object_goal, object_names }
    }

    /// The state of a canonical observation.
    pub fn state(&self, obs: &[f32]) -> Vec<f32> {
        self.state_dims.iter().map(|&i| obs[i]).collect()
    }

    /// The goal part of a canonical observation (the objects' positions).
    pub fn goal(&self, obs: &[f32]) -> Vec<f32> {
        self.goal_dims.iter().map(|&i| obs[i]).collect()
    }

    /// The goal of a task from an observation: the objects where they are, the task's element
    /// at its goal state (the reference's evaluation goal).
    pub fn task_goal(&self, obs: &[f32], task: &GoalTask) -> Vec<f32> {
        let mut goal = self.goal(obs);
        let values = kitchen::task_goal(&task.name).unwrap_or(&[]);
        for (&c, &v) in task.canonical.iter().zip(values) {
            if let Some(k) = self.goal_dims.iter().position(|&d| d == c) {
                goal[k] = v as f32;
            }
        }
        goal
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kitchen_minari_state_is_the_30_joint_positions_and_the_goal_the_21_object_ones() {
        let spec = EnvSpec::builtin("kitchen-minari").unwrap();
        let l = SkillLayout::of(&spec);
        assert_eq!((l.state_dims.len(), l.goal_dims.len()), (30, 21));
        assert_eq!(&l.state_dims[..9], &(0..9).collect::<Vec<_>>()[..]);
        let kettle = l.object_names.iter().position(|n| n == "kettle").unwrap();
        assert_eq!(
            l.object_goal[kettle].iter().map(|&k| l.goal_dims[k]).collect::<Vec<_>>(),
            (46..53).collect::<Vec<_>>()
        );
        let tasks = goal_tasks(&spec).unwrap();
        let microwave = tasks.iter().find(|t| t.name == "microwave").unwrap();
        assert_eq!(microwave.canonical, vec![44]);
        let obs = vec![0.0f32; 59];
        let g = l.task_goal(&obs, microwave);
        assert_eq!(g.iter().filter(|&&v| v != 0.0).count(), 1);
        assert_eq!(g[l.goal_dims.iter().position(|&d| d == 44).unwrap()], -0.75);
    }
}
