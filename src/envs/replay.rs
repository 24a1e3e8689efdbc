//! `fql replay`: re-simulates a given initial state and action sequence, for checks against Gymnasium.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{check_vector, EnvError, GymTask, Task, TaskChoice, TaskOptions};

/// A replay case: `{"qpos": [..], "qvel": [..], "actions": [[..], ..], "terminate_when_unhealthy": bool}`,
/// the last field optional (default true); Ant-v4 also takes an optional `"use_contact_forces": bool`.
#[derive(Debug, Clone, Deserialize)]
pub struct Case {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    pub actions: Vec<Vec<f64>>,
    #[serde(default = "default_true")]
    pub terminate_when_unhealthy: bool,
    #[serde(default)]
    pub use_contact_forces: bool,
}

fn default_true() -> bool {
    true
}

/// One line of replay output: the state and outcome after one environment step.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ReplayStep {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("cannot read case file {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("case file {path} is not a valid case: {source}")]
    Parse { path: String, source: serde_json::Error },
    #[error("{context}: {source}")]
    Invalid { context: String, source: EnvError },
    #[error(transparent)]
    Env(#[from] EnvError),
}

impl Case {
    pub fn load(path: &Path) -> Result<Case, ReplayError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ReplayError::Read { path: shown.clone(), source })?;
        serde_json::from_str(&text).map_err(|source| ReplayError::Parse { path: shown, source })
    }

    /// Checks every vector's size and finiteness against a task before anything is simulated.
    fn validate(&self, task: &GymTask) -> Result<(), ReplayError> {
        let invalid = |context: String| move |source| ReplayError::Invalid { context, source };
        let (nq, nv) = (task.qpos().len(), task.qvel().len());
        check_vector("qpos", &self.qpos, nq).map_err(invalid(format!("{} qpos", task.spec().name)))?;
        check_vector("qvel", &self.qvel, nv).map_err(invalid(format!("{} qvel", task.spec().name)))?;
        for (i, a) in self.actions.iter().enumerate() {
            check_vector("action", a, task.spec().action_dim).map_err(invalid(format!("actions[{i}]")))?;
        }
        Ok(())
    }
}

/// Sets the case's initial state, applies each action as one environment step and hands each step to `emit`,
/// stopping after a termination. Returns the number of steps taken.
pub fn replay<E>(task: &TaskChoice, case: &Case, mut emit: impl FnMut(&ReplayStep) -> Result<(), E>) -> Result<usize, E>
where
    E: From<ReplayError>,
{
    let options = TaskOptions {
        terminate_when_unhealthy: case.terminate_when_unhealthy,
        use_contact_forces: case.use_contact_forces,
        // Replay is physics, not episodes: the time limit does not cut a case short.
        max_episode_steps: Some(usize::MAX),
        perturb: None,
    };
    let mut task = task.open(options).map_err(ReplayError::from)?;
    case.validate(&task)?;
    task.set_state(&case.qpos, &case.qvel).map_err(ReplayError::from)?;
    let mut steps = 0;
    for action in &case.actions {
        let step = task.step(action).map_err(ReplayError::from)?;
        steps += 1;
        emit(&ReplayStep {
            qpos: task.qpos().to_vec(),
            qvel: task.qvel().to_vec(),
            obs: step.obs,
            reward: step.reward,
            terminated: step.terminated,
        })?;
        if step.terminated {
            break;
        }
    }
    Ok(steps)
}
