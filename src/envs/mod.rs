//! Tasks: what the agent and the ROS nodes drive. The five Gymnasium v4 locomotion tasks live in [`gym`].

pub mod gym;
pub mod models;
pub mod point;
pub mod replay;

use serde::{Deserialize, Serialize};

pub use gym::{GymTask, TaskId, TaskOptions};

use crate::mujoco::MjError;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown task {0:?}; known tasks: Hopper-v4, HalfCheetah-v4, Walker2d-v4, Ant-v4, Humanoid-v4")]
    UnknownTask(String),
    #[error(transparent)]
    ModelFile(#[from] models::ModelFileError),
    #[error(transparent)]
    Mujoco(#[from] MjError),
    #[error("{what} has {got} values, but this task needs {expected}")]
    WrongSize { what: &'static str, expected: usize, got: usize },
    #[error("{what}[{index}] is {value}, not a finite number")]
    NonFinite { what: &'static str, index: usize, value: f64 },
    #[error("{0}")]
    Unsupported(String),
}

/// Sizes, bounds and names a task exposes to learners and to ROS.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskSpec {
    /// Gymnasium id, e.g. `Hopper-v4`.
    pub name: String,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub action_low: Vec<f64>,
    pub action_high: Vec<f64>,
    /// Environment steps per second of simulated time (1 / dt).
    pub control_rate_hz: f64,
    /// Seconds of simulated time per environment step.
    pub dt: f64,
    pub max_episode_steps: usize,
    /// Names of the model's hinge and slide joints, in qpos order.
    pub joint_names: Vec<String>,
    pub actuator_names: Vec<String>,
}

/// What one environment step returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    /// A true termination (the state is absorbing): learners must not bootstrap past it.
    pub terminated: bool,
    /// The time limit ran out: the episode ends, but the state is not terminal.
    pub truncated: bool,
}

/// Everything needed to put a task back into a state and re-simulate from it exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskState {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    pub act: Vec<f64>,
    pub time: f64,
    /// MuJoCo's solver warm-start, which `mj_forward` overwrites and the next step depends on.
    pub qacc_warmstart: Vec<f64>,
    /// The observation at this state (some terms, such as contact forces, are only known from the step that
    /// led here).
    pub obs: Vec<f64>,
    /// The position the next step's forward velocity is measured from (for Ant and Humanoid it lags qpos by a
    /// step, as in Gymnasium, which reads it from the last `mj_step`).
    pub x_before: [f64; 2],
    pub elapsed_steps: usize,
}

/// A control task with Gymnasium's step/reset contract.
pub trait Task: Send {
    fn spec(&self) -> &TaskSpec;
    /// Starts an episode from the task's noisy initial state, drawn from `seed`.
    fn reset(&mut self, seed: u64) -> Result<Vec<f64>, EnvError>;
    /// Applies one action (in the environment's units) for one environment step.
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError>;
    /// Sets the physical state as Gymnasium's `mj_resetData` + `set_state` does; returns the observation.
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>, EnvError>;
    fn save_state(&self) -> TaskState;
    fn restore_state(&mut self, state: &TaskState) -> Result<(), EnvError>;
    fn qpos(&self) -> &[f64];
    fn qvel(&self) -> &[f64];
}

/// Builds a task by its Gymnasium id with default options.
pub fn make(name: &str) -> Result<GymTask, EnvError> {
    GymTask::new(name.parse()?, TaskOptions::default())
}

/// Fails with [`EnvError`] unless `values` has `expected` finite entries.
pub fn check_vector(what: &'static str, values: &[f64], expected: usize) -> Result<(), EnvError> {
    if values.len() != expected {
        return Err(EnvError::WrongSize { what, expected, got: values.len() });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EnvError::NonFinite { what, index, value: values[index] }),
        None => Ok(()),
    }
}
