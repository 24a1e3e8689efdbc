//! Tasks: what the agent and the ROS nodes drive. The five Gymnasium v4 locomotion tasks live in [`gym`].

pub mod frames;
pub mod gym;
pub mod models;
pub mod observation;
pub mod perturb;
pub mod point;
pub mod replay;
pub mod seeds;
pub mod state;
pub mod task_file;
pub mod task_source;
pub mod urdf;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use gym::{GymTask, TaskId, TaskOptions};
pub use task_source::{TaskChoice, TaskRecord};

use crate::mujoco::MjError;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown task {0:?}; known tasks: Hopper-v4, HalfCheetah-v4, Walker2d-v4, Ant-v4, Humanoid-v4, or a task file (PATH.toml)")]
    UnknownTask(String),
    #[error(transparent)]
    ModelFile(#[from] models::ModelFileError),
    #[error(transparent)]
    Mujoco(#[from] MjError),
    #[error(transparent)]
    TaskFile(#[from] task_file::TaskFileError),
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
    /// Each actuator's name, or the joint it drives where the model names none, in control order.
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
    /// A perturbed task's episode: what it drew and where its pushes and late actions are.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perturbation: Option<perturb::EpisodeDraw>,
}

/// Scalar joint readings in the order of [`TaskSpec::joint_names`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JointReadings {
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

/// A MuJoCo geom to draw: its shape in its own frame, on the body it belongs to.
#[derive(Debug, Clone, PartialEq)]
pub struct Geom {
    pub name: String,
    pub body: String,
    pub shape: GeomShape,
    pub rgba: [f32; 4],
}

/// MuJoCo's geom shapes (meshes and height fields are not drawn), centred on the geom's frame; capsules and
/// cylinders run along its z axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GeomShape {
    Plane { half: [f64; 2] },
    Sphere { radius: f64 },
    Capsule { radius: f64, half_length: f64 },
    Ellipsoid { radii: [f64; 3] },
    Cylinder { radius: f64, half_length: f64 },
    Box { half: [f64; 3] },
}

/// Where a geom is in the world: position and row-major rotation matrix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeomPose {
    pub pos: [f64; 3],
    pub mat: [f64; 9],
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
    /// Scalar joint readings in the order of [`TaskSpec::joint_names`] (empty for tasks without joints).
    fn joint_readings(&self) -> JointReadings {
        JointReadings::default()
    }
    /// The shapes a viewer draws, in the order of [`Task::geom_poses`] (none for tasks without a body).
    fn geoms(&self) -> Vec<Geom> {
        Vec::new()
    }
    /// Where each of [`Task::geoms`] is now.
    fn geom_poses(&self) -> Vec<GeomPose> {
        Vec::new()
    }
}

/// An episode's undiscounted return and length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Episode {
    pub ret: f64,
    pub length: u64,
}

/// Plays one episode from `reset(seed)` to termination or the time limit: `policy` sees the task (before
/// the action) and the observation and returns an action in the environment's units; `after_step` sees
/// the task after each step.
pub fn play_episode<E: From<EnvError>>(
    task: &mut dyn Task,
    seed: u64,
    mut policy: impl FnMut(&dyn Task, &[f64]) -> Result<Vec<f64>, E>,
    mut after_step: impl FnMut(&dyn Task),
) -> Result<Episode, E> {
    let mut obs = task.reset(seed)?;
    let mut episode = Episode { ret: 0.0, length: 0 };
    loop {
        let action = policy(&*task, &obs)?;
        let s = task.step(&action)?;
        after_step(&*task);
        episode.ret += s.reward;
        episode.length += 1;
        obs = s.obs;
        if s.terminated || s.truncated {
            return Ok(episode);
        }
    }
}

/// Uniform random actions within a task's bounds.
pub struct RandomPolicy {
    rng: ChaCha8Rng,
    low: Vec<f64>,
    high: Vec<f64>,
}

impl RandomPolicy {
    pub fn new(task: &dyn Task, seed: u64) -> RandomPolicy {
        let spec = task.spec();
        RandomPolicy { rng: ChaCha8Rng::seed_from_u64(seed), low: spec.action_low.clone(), high: spec.action_high.clone() }
    }

    pub fn act(&mut self) -> Vec<f64> {
        self.low.iter().zip(&self.high).map(|(&l, &h)| self.rng.random_range(l..h)).collect()
    }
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
