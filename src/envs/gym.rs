//! Gymnasium's v4 MuJoCo locomotion tasks, step for step, as one generic task read from a task file
//! (`task_file.rs`): the five are the shipped files `config/tasks/*.toml`.
//!
//! Each shipped file follows `gymnasium/envs/mujoco/<task>_v4.py` (gymnasium 1.4.0) and `mujoco_env.py`: the
//! same model file, frame skip, observation, reward terms in the same order, health checks and reset noise.
//! Only the random numbers of the reset noise differ (ChaCha8 instead of NumPy's PCG64): the distributions
//! are Gymnasium's, the draws are not.

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::observation::{Part, Point};
use super::perturb::{Perturbations, Perturber};
use super::task_file::{HealthRange, Position, RewardTerm, StateVector, StepPoint, TaskDef, TaskFileError, VelocityNoise};
use super::task_source::{model_sha256, TaskRecord};
use super::{check_vector, EnvError, Geom, JointReadings, GeomPose, GeomShape, Step, Task, TaskSpec, TaskState};
use crate::mujoco::{ffi, Data, Model, ObjKind};

/// Gymnasium's `max_episode_steps` for all five tasks.
pub const MAX_EPISODE_STEPS: usize = 1000;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum TaskId {
    Hopper,
    HalfCheetah,
    Walker2d,
    Ant,
    Humanoid,
}

impl TaskId {
    pub const ALL: [TaskId; 5] = [TaskId::Hopper, TaskId::HalfCheetah, TaskId::Walker2d, TaskId::Ant, TaskId::Humanoid];

    pub fn gym_id(self) -> &'static str {
        match self {
            TaskId::Hopper => "Hopper-v4",
            TaskId::HalfCheetah => "HalfCheetah-v4",
            TaskId::Walker2d => "Walker2d-v4",
            TaskId::Ant => "Ant-v4",
            TaskId::Humanoid => "Humanoid-v4",
        }
    }

    /// The shipped task file of this task.
    pub fn def(self) -> TaskDef {
        TaskDef::shipped(self.gym_id()).expect("every TaskId has a shipped task file")
    }

    /// MuJoCo steps per environment step.
    pub fn frame_skip(self) -> usize {
        self.def().model.frame_skip
    }
}

impl FromStr for TaskId {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        TaskId::ALL.into_iter().find(|t| t.gym_id() == s).ok_or_else(|| EnvError::UnknownTask(s.to_string()))
    }
}

impl std::fmt::Display for TaskId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.gym_id())
    }
}

/// Gymnasium's constructor arguments that change the task's semantics.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskOptions {
    pub terminate_when_unhealthy: bool,
    /// Adds the clipped external contact forces to the observation and their cost to the reward (a task
    /// whose file has `[contact_forces]`: Ant-v4).
    pub use_contact_forces: bool,
    /// Instead of the task file's `max_episode_steps`.
    pub max_episode_steps: Option<usize>,
    /// Instead of the task file's `[perturb]` (none: the file's, if it has any).
    pub perturb: Option<Perturbations>,
}

impl Default for TaskOptions {
    fn default() -> Self {
        TaskOptions { terminate_when_unhealthy: true, use_contact_forces: false, max_episode_steps: None, perturb: None }
    }
}

/// How a task measures forward progress, resolved on its model.
#[derive(Debug, Clone, Copy)]
enum Progress {
    RootX,
    BodyXy(usize),
    MassCenter,
}

/// One health range, resolved: entries `from..to` of a state vector, each within its bounds.
#[derive(Debug, Clone, Copy)]
struct Bounds {
    of: StateVector,
    from: usize,
    to: Option<usize>,
    /// For a body's or site's coordinate: the point and the axis.
    point: Option<(Point, usize)>,
    above: Option<f64>,
    below: Option<f64>,
    min: Option<f64>,
    max: Option<f64>,
}

impl Bounds {
    fn resolve(r: &HealthRange, model: &Model) -> Result<Bounds, EnvError> {
        if let Some(kind) = r.of.point_kind() {
            let point = Point::resolve(kind, r.name.as_deref().unwrap_or_default(), model)?;
            let axis = super::task_file::axis_indices(r.axis.as_deref().unwrap_or_default()).map_err(EnvError::Unsupported)?[0];
            return Ok(Bounds { of: r.of, from: 0, to: None, point: Some((point, axis)), above: r.above, below: r.below, min: r.min, max: r.max });
        }
        let (from, to) = match (r.index, &r.joint, r.skip) {
            (Some(i), _, _) => (i, Some(i + 1)),
            (_, Some(j), _) => {
                let (q, v) = model.joint_address_of(j)?;
                let adr = if r.of == StateVector::Qvel { v } else { q };
                (adr, Some(adr + 1))
            }
            (_, _, Some(k)) => (k, None),
            _ => unreachable!("a range names one of index, joint, skip (checked when parsed)"),
        };
        Ok(Bounds { of: r.of, from, to, point: None, above: r.above, below: r.below, min: r.min, max: r.max })
    }

    fn holds(&self, d: &Data) -> bool {
        let (qpos, qvel) = (d.qpos(), d.qvel());
        let ok = |v: f64| {
            self.above.is_none_or(|a| a < v) && self.below.is_none_or(|b| v < b) && self.min.is_none_or(|m| m <= v) && self.max.is_none_or(|m| v <= m)
        };
        match self.of {
            StateVector::Qpos => self.entries_hold(qpos.iter(), ok),
            StateVector::Qvel => self.entries_hold(qvel.iter(), ok),
            StateVector::State => self.entries_hold(qpos.iter().chain(qvel), ok),
            StateVector::Body | StateVector::Site => self.point.is_none_or(|(p, axis)| ok(p.position(d)[axis])),
        }
    }

    /// Whether `ok` holds for the entries `from..to` of `state` (a step's health check allocates nothing).
    fn entries_hold<'a>(&self, state: impl Iterator<Item = &'a f64>, ok: impl Fn(f64) -> bool) -> bool {
        let mut entries = state.skip(self.from);
        match self.to {
            Some(to) => entries.take(to - self.from).all(|&v| ok(v)),
            None => entries.all(|&v| ok(v)),
        }
    }
}

/// A distance cost, resolved: `weight` × |from − to|, measured at `at`.
#[derive(Debug, Clone, Copy)]
struct Distance {
    weight: f64,
    from: Point,
    to: Point,
    at: StepPoint,
}

impl Distance {
    fn measure(&self, d: &Data) -> f64 {
        let o = self.from.offset_to(self.to, d);
        self.weight * (o[0].powi(2) + o[1].powi(2) + o[2].powi(2)).sqrt()
    }
}

/// The reward's terms, resolved: weights, where progress is measured, the distance costs, the contact cost
/// if on.
#[derive(Debug, Clone)]
struct Reward {
    forward: Option<(f64, Progress)>,
    /// The weight, and whether the unhealthy step that ends an episode is paid too (Gymnasium v4).
    healthy: Option<(f64, bool)>,
    control: Option<f64>,
    distances: Vec<Distance>,
    /// Weighted `qpos` entries: (entry, weight).
    coordinates: Vec<(usize, f64)>,
    positions: Vec<PositionCost>,
    velocities: Vec<VelocityCost>,
    contact: Option<ContactCost>,
}

/// A position cost, resolved: Σᵢ `weights[i]` × (the point's position − `center`)ᵢ².
#[derive(Debug, Clone, Copy)]
struct PositionCost {
    point: Point,
    weights: [f64; 3],
    center: [f64; 3],
}

impl PositionCost {
    fn measure(&self, d: &Data) -> f64 {
        let x = self.point.position(d);
        (0..3).map(|i| self.weights[i] * (x[i] - self.center[i]).powi(2)).sum()
    }
}

/// A velocity cost, resolved: Σ weight × `qvel[entry]`² over its (entry, weight) pairs.
#[derive(Debug, Clone)]
struct VelocityCost(Vec<(usize, f64)>);

impl VelocityCost {
    fn measure(&self, d: &Data) -> f64 {
        let qvel = d.qvel();
        self.0.iter().map(|&(v, w)| w * qvel[v].powi(2)).sum()
    }
}

/// The contact cost, resolved: `weight` × Σ clamp(cfrc_ext, clip)², capped at `max`.
#[derive(Debug, Clone, Copy)]
struct ContactCost {
    weight: f64,
    clip: Option<(f64, f64)>,
    max: Option<f64>,
}

impl ContactCost {
    fn measure(&self, d: &Data) -> f64 {
        let forces = d.cfrc_ext().iter();
        let squares: f64 = match self.clip {
            Some((low, high)) => forces.map(|f| f.clamp(low, high).powi(2)).sum(),
            None => forces.map(|f| f.powi(2)).sum(),
        };
        let cost = self.weight * squares;
        self.max.map_or(cost, |m| cost.min(m))
    }
}

impl Reward {
    fn resolve(def: &TaskDef, mut contact: Option<ContactCost>, model: &Model) -> Result<Reward, EnvError> {
        let mut reward = Reward { forward: None, healthy: None, control: None, distances: Vec::new(), coordinates: Vec::new(), positions: Vec::new(), velocities: Vec::new(), contact: None };
        for term in &def.reward {
            match term {
                RewardTerm::ForwardVelocity { weight, position, body } => {
                    let progress = match position {
                        Position::RootJoint => Progress::RootX,
                        Position::MassCenter => Progress::MassCenter,
                        Position::Body => Progress::BodyXy(model.id(ObjKind::Body, body.as_deref().unwrap_or_default())?),
                    };
                    if reward.forward.replace((*weight, progress)).is_some() {
                        return Err(EnvError::Unsupported(format!("task {}: more than one forward_velocity term", def.name)));
                    }
                }
                // Two terms of a kind add their weights: the same as one term of the summed weight.
                // (`TaskDef::check` refuses healthy terms that disagree on the ending step.)
                RewardTerm::Healthy { weight, ending_step } => reward.healthy = Some((reward.healthy.map_or(0.0, |(w, _)| w) + weight, *ending_step)),
                RewardTerm::ControlCost { weight } => reward.control = Some(reward.control.unwrap_or(0.0) + weight),
                RewardTerm::Distance { weight, from, to, kind, at } => reward.distances.push(Distance {
                    weight: *weight,
                    from: Point::resolve(*kind, from, model)?,
                    to: Point::resolve(*kind, to, model)?,
                    at: *at,
                }),
                RewardTerm::Coordinate { weight, index, joint } => {
                    let entry = match (index, joint) {
                        (Some(i), _) => *i,
                        (_, Some(j)) => model.joint_address_of(j)?.0,
                        _ => unreachable!("a coordinate names an index or a joint (checked when parsed)"),
                    };
                    reward.coordinates.push((entry, *weight));
                }
                RewardTerm::PositionCost { from, kind, weights, center } => {
                    reward.positions.push(PositionCost { point: Point::resolve(*kind, from, model)?, weights: *weights, center: *center })
                }
                RewardTerm::VelocityCost { joints, weights } => reward.velocities.push(VelocityCost(
                    joints.iter().zip(weights).map(|(j, w)| Ok((model.joint_address_of(j)?.1, *w))).collect::<Result<Vec<_>, EnvError>>()?,
                )),
                // One contact cost at most (checked when parsed).
                RewardTerm::ContactCost { weight, clip, max } => contact = Some(ContactCost { weight: *weight, clip: clip.map(|[l, h]| (l, h)), max: *max }),
            }
        }
        reward.contact = contact;
        Ok(reward)
    }
}

/// A target placed anew each episode, resolved: its joints' `qpos` and `qvel` entries, the box it is drawn
/// from and the circle it must fall in.
#[derive(Debug, Clone)]
struct Target {
    entries: Vec<(usize, usize)>,
    low: Vec<f64>,
    high: Vec<f64>,
    radius: Option<f64>,
    outside: Option<f64>,
}

impl Target {
    fn resolve(t: &super::task_file::ResetTarget, model: &Model) -> Result<Target, EnvError> {
        let entries = t
            .joints
            .iter()
            .map(|j| model.joint_address_of(j))
            .collect::<Result<Vec<_>, _>>()?;
        let n = entries.len();
        let bounds = |b: &super::task_file::Bound| b.per_joint(n).ok_or_else(|| EnvError::Unsupported(format!("reset target {:?}: one bound per joint", t.joints)));
        Ok(Target { entries, low: bounds(&t.low)?, high: bounds(&t.high)?, radius: t.radius, outside: t.outside })
    }

    /// Draws the target's position into `qpos` (redrawing, as Reacher-v4 does, until it is inside the circle,
    /// and as Pusher does, until it is outside the inner one).
    fn place(&self, qpos: &mut [f64], mut uniform: impl FnMut(f64, f64) -> f64) {
        loop {
            let draw: Vec<f64> = self.low.iter().zip(&self.high).map(|(l, h)| uniform(*l, *h)).collect();
            let norm = draw.iter().map(|x| x * x).sum::<f64>().sqrt();
            if self.radius.is_none_or(|r| norm < r) && self.outside.is_none_or(|o| norm > o) {
                for (&(q, _), x) in self.entries.iter().zip(draw) {
                    qpos[q] = x;
                }
                return;
            }
        }
    }

    /// The target starts at rest.
    fn stop(&self, qvel: &mut [f64]) {
        for &(_, v) in &self.entries {
            qvel[v] = 0.0;
        }
    }
}

/// A task on its own simulation, from a task file (the five Gymnasium v4 tasks from their shipped files).
pub struct GymTask {
    /// The shipped task it is, if it is one.
    id: Option<TaskId>,
    record: TaskRecord,
    def: TaskDef,
    options: TaskOptions,
    spec: TaskSpec,
    data: Data,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    observation: Vec<Part>,
    reward: Reward,
    health: Vec<Bounds>,
    targets: Vec<Target>,
    /// Whether observation or reward read `cfrc_ext`, which only `mj_rnePostConstraint` fills.
    needs_contact_forces: bool,
    x_before: [f64; 2],
    obs: Vec<f64>,
    elapsed_steps: usize,
    /// Pushes, scaled parameters, a late action, a noisy observation (none: the task as it is).
    perturber: Option<Perturber>,
}

/// Each actuator's name, or, for an unnamed one (Gymnasium's models name none), the joint it drives: the
/// names a ros2_control controller lists its joints by.
fn actuator_names(model: &crate::mujoco::Model) -> Vec<String> {
    let joints = model.actuator_joint();
    model.names(ObjKind::Actuator).into_iter().zip(joints).map(|(name, j)| if name.is_empty() { model.name(ObjKind::Joint, j) } else { name }).collect()
}

impl GymTask {
    /// Builds a shipped task on the verified model file from the model folder.
    pub fn new(id: TaskId, options: TaskOptions) -> Result<GymTask, EnvError> {
        let def = id.def();
        let model = Model::load_xml(&def.model_path(None)?)?;
        GymTask::from_def(Some(id), def, options, model, None)
    }

    /// Builds a shipped task on an already loaded model (several tasks may share one).
    pub fn with_model(id: TaskId, options: TaskOptions, model: Arc<Model>) -> Result<GymTask, EnvError> {
        GymTask::from_def(Some(id), id.def(), options, model, None)
    }

    /// Builds the task a task file describes, its model file found relative to it.
    pub fn from_file(path: &Path, options: TaskOptions) -> Result<GymTask, EnvError> {
        let text = std::fs::read_to_string(path).map_err(|source| TaskFileError::Unreadable { path: path.to_path_buf(), source })?;
        GymTask::from_text(&text, path, options)
    }

    /// Builds the task of a task file's `text`, read from `path` (its model file is found relative to it).
    pub fn from_text(text: &str, path: &Path, options: TaskOptions) -> Result<GymTask, EnvError> {
        let shown = path.display().to_string();
        let def = TaskDef::parse(text, &shown)?;
        let path = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
        let model_path = def.model_path(path.parent())?;
        let model = if def.model.is_urdf() { super::urdf::load(&def.model, &model_path) } else { Model::load_xml(&model_path).map_err(EnvError::from) };
        let model = model.map_err(|e| {
            // MuJoCo's own message, on one line (it puts the element and line number on a second).
            let mujoco = e.to_string().lines().map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join(", ");
            EnvError::Unsupported(format!("task file {shown}: model {}: {mujoco}", def.model.file))
        })?;
        GymTask::from_def(None, def, options, model, Some((path, text.to_string()))).map_err(|e| match e {
            EnvError::Unsupported(m) => EnvError::Unsupported(format!("{shown}: {m}")),
            e => e,
        })
    }

    fn from_def(id: Option<TaskId>, mut def: TaskDef, options: TaskOptions, model: Arc<Model>, file: Option<(PathBuf, String)>) -> Result<GymTask, EnvError> {
        def.check(&model).map_err(|e| EnvError::Unsupported(format!("task {}: {e}", def.name)))?;
        if !options.terminate_when_unhealthy {
            def.health.terminate_when_unhealthy = false;
        }
        let contact = match (&mut def.contact_forces, options.use_contact_forces) {
            (Some(c), true) => {
                c.enabled = true;
                Some((c.clip, c.cost_weight))
            }
            (Some(c), false) => c.enabled.then_some((c.clip, c.cost_weight)),
            (None, true) => return Err(EnvError::Unsupported(format!("use_contact_forces is an Ant-v4 option (a task file's [contact_forces]), not one of {}", def.name))),
            (None, false) => None,
        };
        let clip = contact.map(|(clip, _)| clip);
        let mut observation = def.observation.iter().map(|p| Part::resolve(p, &model, clip)).collect::<Result<Vec<_>, _>>()?;
        if contact.is_some() {
            observation.push(Part::CfrcExt { skip: 0, clip: clip.map(|c| (-c, c)) });
        }
        let contact_cost = contact.map(|(clip, weight)| ContactCost { weight, clip: Some((-clip, clip)), max: None });
        let reward = Reward::resolve(&def, contact_cost, &model)?;
        let health = def.health.ranges.iter().map(|r| Bounds::resolve(r, &model)).collect::<Result<Vec<_>, _>>()?;
        let targets = def.reset.targets.iter().map(|t| Target::resolve(t, &model)).collect::<Result<Vec<_>, _>>()?;
        let needs_contact_forces = observation.iter().any(|p| matches!(p, Part::CfrcExt { .. })) || reward.contact.is_some();
        let perturb = options.perturb.clone().or_else(|| def.perturb.clone()).filter(|p| !p.is_none());
        let perturber = perturb.map(|p| Perturber::new(p, &model)).transpose().map_err(|e| EnvError::Unsupported(format!("task {}: {e}", def.name)))?;
        let record = TaskRecord { name: def.name.clone(), file: None, text: None, model_sha256: model_sha256(&model) };
        // Scaled masses, friction or gains change the model: the task simulates on a copy no one else holds.
        let model = match &perturber {
            Some(p) if p.settings().changes_model() => Arc::new(model.private_copy()?),
            _ => model,
        };
        let data = Data::new(&model)?;
        let dt = model.timestep() * def.model.frame_skip as f64;
        let (action_low, action_high) = model.actuator_ctrlrange().into_iter().unzip();
        let joint_names = (0..model.njnt())
            .filter(|&j| model.joint_is_scalar(j))
            .map(|j| model.name(ObjKind::Joint, j))
            .collect();
        let (file, text) = file.unzip();
        let record = TaskRecord { file, text, ..record };
        let (nu, actuators) = (model.nu(), actuator_names(&model));
        drop(model);
        let mut task = GymTask {
            id,
            record,
            spec: TaskSpec {
                name: def.name.clone(),
                obs_dim: 0,
                action_dim: nu,
                action_low,
                action_high,
                control_rate_hz: 1.0 / dt,
                dt,
                max_episode_steps: options.max_episode_steps.unwrap_or(def.max_episode_steps),
                joint_names,
                actuator_names: actuators,
            },
            def,
            options,
            init_qpos: data.qpos().to_vec(),
            init_qvel: data.qvel().to_vec(),
            data,
            observation,
            reward,
            health,
            targets,
            needs_contact_forces,
            x_before: [0.0; 2],
            obs: Vec::new(),
            elapsed_steps: 0,
            perturber,
        };
        let (qpos, qvel) = (task.init_qpos.clone(), task.init_qvel.clone());
        task.set_state(&qpos, &qvel)?;
        task.spec.obs_dim = task.obs.len();
        Ok(task)
    }

    /// The shipped task this is (none for a task file of one's own).
    pub fn id(&self) -> Option<TaskId> {
        self.id
    }

    /// Where the task came from, as a run records it.
    pub fn record(&self) -> &TaskRecord {
        &self.record
    }

    /// The task file the task was built from, with the options applied.
    pub fn def(&self) -> &TaskDef {
        &self.def
    }

    pub fn options(&self) -> &TaskOptions {
        &self.options
    }

    /// The observation's parts, in order (the contact forces last where they are on).
    pub(crate) fn observation_parts(&self) -> &[Part] {
        &self.observation
    }

    /// What this episode's perturbations drew (none: the task is not perturbed).
    pub fn perturbation(&self) -> Option<&super::perturb::EpisodeDraw> {
        self.perturber.as_ref().map(|p| p.episode())
    }

    /// The simulation, read-only (body poses for telemetry, joint states for ROS).
    pub fn data(&self) -> &Data {
        &self.data
    }

    /// Runs MuJoCo alone for `frames` steps with the current controls (for benchmarks).
    pub fn step_physics(&mut self, frames: usize) -> Result<(), EnvError> {
        Ok(self.data.step(frames)?)
    }

    fn position(&self) -> [f64; 2] {
        let d = &self.data;
        match self.reward.forward.map_or(Progress::RootX, |(_, p)| p) {
            Progress::RootX => [d.qpos().first().copied().unwrap_or(0.0), 0.0],
            Progress::BodyXy(b) => [d.xpos()[3 * b], d.xpos()[3 * b + 1]],
            Progress::MassCenter => {
                let mass = d.model().body_mass();
                let mut num = [0.0; 2];
                for (m, x) in mass.iter().zip(d.xipos().chunks_exact(3)) {
                    num[0] += m * x[0];
                    num[1] += m * x[1];
                }
                let denom: f64 = mass.iter().sum();
                [num[0] / denom, num[1] / denom]
            }
        }
    }

    fn is_healthy(&self) -> bool {
        let (qpos, qvel) = (self.data.qpos(), self.data.qvel());
        (!self.def.health.finite || qpos.iter().chain(qvel).all(|v| v.is_finite())) && self.health.iter().all(|b| b.holds(&self.data))
    }

    /// Gymnasium v4 pays the healthy reward when healthy *or* when unhealthy states terminate (so the
    /// terminating step is paid too); v5 (`ending_step = false`) only when healthy.
    fn healthy_reward(&self, weight: f64, ending_step: bool, healthy: bool) -> f64 {
        if healthy || ending_step && self.def.health.terminate_when_unhealthy { weight } else { 0.0 }
    }

    fn terminated(&self, healthy: bool) -> bool {
        self.def.health.terminate_when_unhealthy && !healthy
    }

    fn observe(&mut self) {
        self.obs.clear();
        for part in &self.observation {
            part.observe(&self.data, &mut self.obs);
        }
    }

    /// The observation's parts in order, each with its name (as the task file writes it) and size.
    pub fn observation_layout(&self) -> Vec<(&'static str, usize)> {
        let mut scratch = Vec::new();
        self.observation.iter().map(|part| {
            scratch.clear();
            part.observe(&self.data, &mut scratch);
            (part.name(), scratch.len())
        }).collect()
    }

    /// The floating base's state as odometry reports it (none for planar robots, whose root is joints):
    /// `qvel`'s linear part is in the world frame, odometry's twist in the body frame.
    pub fn base_state(&self) -> Option<super::frames::BaseState> {
        let m = self.data.model();
        if m.njnt() == 0 || m.joint_is_scalar(0) {
            return None;
        }
        let (q, v) = (self.data.qpos(), self.data.qvel());
        let orientation = [q[3], q[4], q[5], q[6]];
        Some(super::frames::BaseState {
            position: [q[0], q[1], q[2]],
            orientation,
            linear_velocity: super::frames::rotate(super::frames::conjugate(orientation), [v[0], v[1], v[2]]),
            angular_velocity: [v[3], v[4], v[5]],
        })
    }

    /// The body the floating base's joint moves (odometry's `child_frame_id`), if there is one.
    pub fn base_body(&self) -> Option<String> {
        self.base_body_index().map(|b| self.data.model().name(ObjKind::Body, b))
    }

    /// The index of that body in the model.
    pub fn base_body_index(&self) -> Option<usize> {
        let m = self.data.model();
        (m.njnt() > 0 && !m.joint_is_scalar(0)).then(|| m.jnt_bodyid()[0] as usize)
    }

    fn draw_reset_state(&self, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (s, sv) = (self.def.reset.noise, self.def.reset.velocity_scale());
        let normal_vel = self.def.reset.velocity == VelocityNoise::Normal;
        // NumPy's uniform(low, high) is low + (high - low) * U[0, 1).
        let uniform = |rng: &mut ChaCha8Rng, low: f64, high: f64| low + (high - low) * rng.random::<f64>();
        let mut qpos: Vec<f64> = self.init_qpos.iter().map(|q| q + uniform(&mut rng, -s, s)).collect();
        for t in &self.targets {
            t.place(&mut qpos, |low, high| uniform(&mut rng, low, high));
        }
        let mut qvel: Vec<f64> = self
            .init_qvel
            .iter()
            .map(|v| if normal_vel { v + sv * rng.sample::<f64, _>(StandardNormal) } else { v + uniform(&mut rng, -sv, sv) })
            .collect();
        for t in &self.targets {
            t.stop(&mut qvel);
        }
        (qpos, qvel)
    }
}

/// The task's own model where its perturbations change the model's parameters.
fn own_model<'a>(data: &'a mut Data, p: &Perturber) -> Result<Option<&'a mut Model>, EnvError> {
    if !p.settings().changes_model() {
        return Ok(None);
    }
    data.model_mut().map(Some).ok_or_else(|| EnvError::Unsupported("a perturbed task's model is shared; it must be its own copy".into()))
}

impl Task for GymTask {
    fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<Vec<f64>, EnvError> {
        if let Some(p) = &mut self.perturber {
            p.begin_episode(seed, self.spec.obs_dim, own_model(&mut self.data, p)?);
        }
        let (qpos, qvel) = self.draw_reset_state(seed);
        let obs = self.set_state(&qpos, &qvel)?;
        Ok(match &mut self.perturber {
            Some(p) => p.observe(&obs),
            None => obs,
        })
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        check_vector("action", action, self.spec.action_dim)?;
        // Gymnasium does not clip: MuJoCo clamps ctrl to ctrlrange inside mj_step, and the cost is paid on
        // the action as given.
        let at_start: Vec<f64> = self.reward.distances.iter().filter(|c| c.at == StepPoint::Start).map(|c| c.measure(&self.data)).collect();
        // A late action: the actuators get (and the control cost is paid on) the one given earlier.
        let delayed = self.perturber.as_mut().map(|p| p.before_step(action, &mut self.data));
        let action = delayed.as_deref().unwrap_or(action);
        self.data.ctrl_mut().copy_from_slice(action);
        self.data.step(self.def.model.frame_skip)?;
        if self.needs_contact_forces {
            self.data.rne_post_constraint()?;
        }
        let x_after = self.position();
        let velocity = (x_after[0] - self.x_before[0]) / self.spec.dt;
        self.x_before = x_after;

        // Gymnasium's order: (forward + coordinates + healthy) - (distances + position and velocity costs +
        // control + contact), each term weight × its measure.
        let r = &self.reward;
        let is_healthy = self.is_healthy();
        let forward = r.forward.map(|(w, _)| w * velocity);
        let healthy = r.healthy.map(|(w, ending)| self.healthy_reward(w, ending, is_healthy));
        let mut start = at_start.into_iter();
        let distance = r.distances.iter().map(|c| if c.at == StepPoint::Start { start.next().unwrap_or_default() } else { c.measure(&self.data) }).fold(None, |acc, d| sum(acc, Some(d)));
        let positions = r.positions.iter().map(|c| c.measure(&self.data)).chain(r.velocities.iter().map(|c| c.measure(&self.data)));
        let distance = positions.fold(distance, |acc, c| sum(acc, Some(c)));
        let control = r.control.map(|w| w * action.iter().map(|a| a * a).sum::<f64>());
        let contact = r.contact.map(|c| c.measure(&self.data));
        let coordinates = r.coordinates.iter().fold(None, |acc, &(q, w)| sum(acc, Some(w * self.data.qpos()[q])));
        let rewards = sum(sum(forward, coordinates), healthy);
        let costs = sum(sum(distance, control), contact);
        let reward = match costs {
            Some(c) => rewards.unwrap_or(0.0) - c,
            None => rewards.unwrap_or(0.0),
        };
        self.observe();
        self.elapsed_steps += 1;
        Ok(Step {
            obs: match &mut self.perturber {
                Some(p) => p.observe(&self.obs),
                None => self.obs.clone(),
            },
            reward,
            terminated: self.terminated(is_healthy),
            truncated: self.elapsed_steps >= self.spec.max_episode_steps,
        })
    }

    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>, EnvError> {
        check_vector("qpos", qpos, self.init_qpos.len())?;
        check_vector("qvel", qvel, self.init_qvel.len())?;
        // Exactly one mj_forward after mj_resetData: it writes the solver warm-start the next step starts from.
        self.data.reset()?;
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward()?;
        self.x_before = self.position();
        self.elapsed_steps = 0;
        self.observe();
        // A state set directly is observed as it is; reset perturbs the observation afterwards.
        if let Some(p) = &mut self.perturber {
            p.set_seen(&self.obs);
        }
        Ok(self.obs.clone())
    }

    fn save_state(&self) -> TaskState {
        let d = &self.data;
        TaskState {
            qpos: d.qpos().to_vec(),
            qvel: d.qvel().to_vec(),
            act: d.act().to_vec(),
            time: d.time(),
            qacc_warmstart: d.qacc_warmstart().to_vec(),
            obs: self.perturber.as_ref().map_or_else(|| self.obs.clone(), |p| p.seen().to_vec()),
            x_before: self.x_before,
            elapsed_steps: self.elapsed_steps,
            perturbation: self.perturber.as_ref().map(|p| p.saved()),
        }
    }

    fn restore_state(&mut self, s: &TaskState) -> Result<(), EnvError> {
        check_vector("qpos", &s.qpos, self.init_qpos.len())?;
        check_vector("qvel", &s.qvel, self.init_qvel.len())?;
        check_vector("act", &s.act, self.data.act().len())?;
        check_vector("qacc_warmstart", &s.qacc_warmstart, self.init_qvel.len())?;
        check_vector("obs", &s.obs, self.spec.obs_dim)?;
        self.data.reset()?;
        self.data.qpos_mut().copy_from_slice(&s.qpos);
        self.data.qvel_mut().copy_from_slice(&s.qvel);
        self.data.act_mut().copy_from_slice(&s.act);
        self.data.set_time(s.time);
        self.data.forward()?;
        self.data.qacc_warmstart_mut().copy_from_slice(&s.qacc_warmstart);
        self.obs.clone_from(&s.obs);
        self.x_before = s.x_before;
        self.elapsed_steps = s.elapsed_steps;
        match (&mut self.perturber, &s.perturbation) {
            (Some(p), Some(episode)) => {
                let model = own_model(&mut self.data, p)?;
                p.restore(episode, &s.obs, model);
            }
            (None, None) => {}
            (Some(_), None) => return Err(EnvError::Unsupported("the saved state is of an unperturbed task, this task is perturbed".into())),
            (None, Some(_)) => return Err(EnvError::Unsupported("the saved state is of a perturbed task, this task is not".into())),
        }
        Ok(())
    }

    fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// Position, velocity and actuator force of each joint of `spec().joint_names` (hinge and slide joints;
    /// free joints have no scalar reading), as a `sensor_msgs/JointState` carries them.
    fn joint_readings(&self) -> JointReadings {
        let m = self.data.model();
        let (qpos, qvel, force) = (self.data.qpos(), self.data.qvel(), self.data.qfrc_actuator());
        let mut r = JointReadings::default();
        for j in (0..m.njnt()).filter(|&j| m.joint_is_scalar(j)) {
            let (q, v) = m.joint_address(j);
            r.position.push(qpos[q]);
            r.velocity.push(qvel[v]);
            r.effort.push(force[v]);
        }
        r
    }

    fn geoms(&self) -> Vec<Geom> {
        let m = self.data.model();
        let rgba = m.geom_rgba();
        (0..m.ngeom())
            .filter_map(|g| {
                let shape = geom_shape(m, g)?;
                let body = m.name(ObjKind::Body, m.geom_bodyid()[g] as usize);
                let rgba = [rgba[4 * g], rgba[4 * g + 1], rgba[4 * g + 2], rgba[4 * g + 3]];
                Some(Geom { name: m.name(ObjKind::Geom, g), body, shape, rgba })
            })
            .collect()
    }

    fn geom_poses(&self) -> Vec<GeomPose> {
        let m = self.data.model();
        let (pos, mat) = (self.data.geom_xpos(), self.data.geom_xmat());
        (0..m.ngeom())
            .filter(|&g| geom_shape(m, g).is_some())
            .map(|g| GeomPose { pos: pos[3 * g..3 * g + 3].try_into().unwrap(), mat: mat[9 * g..9 * g + 9].try_into().unwrap() })
            .collect()
    }
}

/// `a + b`, or whichever is there: a missing term adds nothing (not even a 0.0 that would turn −0 into +0).
fn sum(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a + b),
        (a, b) => a.or(b),
    }
}

/// The shape of geom `g` (none for meshes and height fields, which are not drawn).
fn geom_shape(m: &Model, g: usize) -> Option<GeomShape> {
    let s = &m.geom_size()[3 * g..3 * g + 3];
    Some(match m.geom_type()[g] as u32 {
        ffi::mjGEOM_PLANE => GeomShape::Plane { half: [s[0], s[1]] },
        ffi::mjGEOM_SPHERE => GeomShape::Sphere { radius: s[0] },
        ffi::mjGEOM_CAPSULE => GeomShape::Capsule { radius: s[0], half_length: s[1] },
        ffi::mjGEOM_ELLIPSOID => GeomShape::Ellipsoid { radii: [s[0], s[1], s[2]] },
        ffi::mjGEOM_CYLINDER => GeomShape::Cylinder { radius: s[0], half_length: s[1] },
        ffi::mjGEOM_BOX => GeomShape::Box { half: [s[0], s[1], s[2]] },
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn task(id: TaskId) -> GymTask {
        GymTask::new(id, TaskOptions::default()).expect("model files installed by launch_scripts/setup.sh")
    }

    #[test]
    fn joint_readings_follow_the_joint_names() {
        let mut t = task(TaskId::Hopper);
        t.reset(3).unwrap();
        t.step(&[0.5, -0.5, 1.0]).unwrap();
        let r = t.joint_readings();
        assert_eq!(r.position.len(), t.spec().joint_names.len());
        // Hopper's joints are all scalar, so positions and velocities are qpos and qvel themselves.
        assert_eq!(r.position, t.qpos());
        assert_eq!(r.velocity, t.qvel());
        // Only the three actuated joints carry actuator force.
        assert!(r.effort[..3].iter().all(|&e| e == 0.0) && r.effort[3..].iter().all(|&e| e != 0.0), "{:?}", r.effort);
        // Ant's free root joint has no scalar reading: 8 hinge joints remain.
        let ant = task(TaskId::Ant);
        assert_eq!(ant.joint_readings().position.len(), 8);
        assert_eq!(ant.spec().joint_names.len(), 8);
    }

    #[test]
    fn sizes_match_gymnasium_v4() {
        let expected = [(TaskId::Hopper, 11, 3), (TaskId::HalfCheetah, 17, 6), (TaskId::Walker2d, 17, 6),
                        (TaskId::Ant, 27, 8), (TaskId::Humanoid, 376, 17)];
        for (id, obs, act) in expected {
            let t = task(id);
            assert_eq!((t.spec().obs_dim, t.spec().action_dim), (obs, act), "{id}");
            let bound = if id == TaskId::Humanoid { 0.4 } else { 1.0 };
            assert!(t.spec().action_low.iter().all(|&l| l == -bound), "{id}");
            assert!(t.spec().action_high.iter().all(|&h| h == bound), "{id}");
            assert_eq!(t.spec().max_episode_steps, 1000);
        }
        let ant = GymTask::new(TaskId::Ant, TaskOptions { use_contact_forces: true, ..TaskOptions::default() }).unwrap();
        assert_eq!(ant.spec().obs_dim, 27 + 84);
        assert!(GymTask::new(TaskId::Hopper, TaskOptions { use_contact_forces: true, ..TaskOptions::default() }).is_err());
        assert_eq!(task(TaskId::Hopper).spec().joint_names, ["rootx", "rootz", "rooty", "thigh_joint", "leg_joint", "foot_joint"]);
        assert_eq!(task(TaskId::Hopper).spec().actuator_names, ["thigh_joint", "leg_joint", "foot_joint"]);
        assert_eq!(task(TaskId::Humanoid).spec().actuator_names.len(), 17);
        assert!((task(TaskId::Hopper).spec().control_rate_hz - 125.0).abs() < 1e-9);
    }

    #[test]
    fn same_seed_same_state_other_seed_other_state() {
        for id in TaskId::ALL {
            let mut t = task(id);
            let a = t.reset(42).unwrap();
            let qa = (t.qpos().to_vec(), t.qvel().to_vec());
            let b = t.reset(42).unwrap();
            assert_eq!(a, b, "{id}");
            assert_eq!(qa, (t.qpos().to_vec(), t.qvel().to_vec()), "{id}");
            let c = t.reset(43).unwrap();
            assert_ne!(a, c, "{id}");
        }
    }

    /// Mean and variance of the reset offsets from the model's default state, over many seeds.
    fn reset_offsets(t: &mut GymTask, seeds: u64) -> (Vec<f64>, Vec<f64>) {
        let (q0, v0) = (t.init_qpos.clone(), t.init_qvel.clone());
        // mj_forward normalises a free joint's quaternion (qpos[3..7]) in place, in Gymnasium as here.
        let quaternion = if t.base_body().is_some() { 3..7 } else { 0..0 };
        let (mut dq, mut dv) = (Vec::new(), Vec::new());
        for seed in 0..seeds {
            t.reset(seed).unwrap();
            let free = t.qpos().iter().zip(&q0).enumerate().filter(|(i, _)| !quaternion.contains(i));
            dq.extend(free.map(|(_, (q, q0))| q - q0));
            dv.extend(t.qvel().iter().zip(&v0).map(|(v, v0)| v - v0));
        }
        (dq, dv)
    }

    fn moments(x: &[f64]) -> (f64, f64) {
        let mean = x.iter().sum::<f64>() / x.len() as f64;
        (mean, x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / x.len() as f64)
    }

    #[test]
    fn reset_noise_has_gymnasium_distribution() {
        for id in TaskId::ALL {
            let mut t = task(id);
            let (dq, dv) = reset_offsets(&mut t, 400);
            let (uniform_scale, normal_vel) = (t.def().reset.noise, t.def().reset.velocity == VelocityNoise::Normal);
            let check_uniform = |x: &[f64], what: &str| {
                let worst = x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                assert!(worst <= uniform_scale + 1e-12, "{id} {what} outside ±{uniform_scale}: {worst}");
                let (m, var) = moments(x);
                let expected = uniform_scale * uniform_scale / 3.0;
                assert!(m.abs() < 0.05 * uniform_scale, "{id} {what} mean {m}");
                assert!((var / expected - 1.0).abs() < 0.05, "{id} {what} var {var} vs {expected}");
            };
            check_uniform(&dq, "qpos");
            if normal_vel {
                let (m, var) = moments(&dv);
                assert!(m.abs() < 0.01, "{id} qvel mean {m}");
                assert!((var / (uniform_scale * uniform_scale) - 1.0).abs() < 0.05, "{id} qvel var {var}");
                assert!(dv.iter().any(|v| v.abs() > uniform_scale), "{id}: normal noise has tails");
            } else {
                check_uniform(&dv, "qvel");
            }
        }
    }

    #[test]
    fn restored_state_resimulates_exactly() {
        for id in TaskId::ALL {
            let mut t = GymTask::new(id, TaskOptions { terminate_when_unhealthy: false, ..TaskOptions::default() }).unwrap();
            t.reset(7).unwrap();
            let mut policy = crate::envs::RandomPolicy::new(&t, 1);
            for _ in 0..40 {
                t.step(&policy.act()).unwrap();
            }
            let saved = t.save_state();
            let actions: Vec<Vec<f64>> = (0..60).map(|_| policy.act()).collect();
            let first: Vec<Step> = actions.iter().map(|a| t.step(a).unwrap()).collect();
            let end = t.save_state();
            // Disturb the simulation completely before restoring.
            t.reset(99).unwrap();
            t.step(&policy.act()).unwrap();
            t.restore_state(&saved).unwrap();
            assert_eq!(t.save_state(), saved, "{id}");
            let second: Vec<Step> = actions.iter().map(|a| t.step(a).unwrap()).collect();
            assert_eq!(first, second, "{id}: bit-identical steps after restore");
            assert_eq!(t.save_state(), end, "{id}");
        }
    }

    #[test]
    fn bad_actions_are_refused_without_stepping() {
        let mut t = task(TaskId::Hopper);
        t.reset(0).unwrap();
        let before = t.save_state();
        let err = t.step(&[0.0, 0.0]).unwrap_err();
        assert!(matches!(err, EnvError::WrongSize { expected: 3, got: 2, .. }), "{err}");
        let err = t.step(&[0.0, f64::NAN, 0.0]).unwrap_err();
        assert!(matches!(err, EnvError::NonFinite { index: 1, .. }), "{err}");
        assert!(t.step(&[f64::INFINITY, 0.0, 0.0]).is_err());
        assert_eq!(t.save_state(), before);
    }

    #[test]
    fn time_limit_truncates_without_terminating() {
        let mut t = GymTask::new(TaskId::HalfCheetah, TaskOptions { max_episode_steps: Some(5), ..TaskOptions::default() }).unwrap();
        t.reset(0).unwrap();
        let steps: Vec<Step> = (0..5).map(|_| t.step(&[0.0; 6]).unwrap()).collect();
        assert!(steps[..4].iter().all(|s| !s.truncated && !s.terminated));
        assert!(steps[4].truncated && !steps[4].terminated);
    }

    #[test]
    fn unhealthy_hopper_terminates_and_is_still_paid() {
        let mut t = task(TaskId::Hopper);
        let mut qpos = t.init_qpos.clone();
        qpos[1] = 0.5; // rootz below the healthy 0.7
        t.set_state(&qpos, &t.init_qvel.clone()).unwrap();
        let s = t.step(&[0.0; 3]).unwrap();
        assert!(s.terminated);
        // Gymnasium v4: the healthy reward is paid whenever terminate_when_unhealthy is on.
        let velocity_part = s.reward - 1.0;
        assert!(velocity_part.abs() < 5.0, "{}", s.reward);
        let mut lenient = GymTask::new(TaskId::Hopper, TaskOptions { terminate_when_unhealthy: false, ..TaskOptions::default() }).unwrap();
        lenient.set_state(&qpos, &lenient.init_qvel.clone()).unwrap();
        let l = lenient.step(&[0.0; 3]).unwrap();
        assert!(!l.terminated);
        assert!((s.reward - l.reward - 1.0).abs() < 1e-12, "unhealthy and lenient: no healthy reward");
    }

    fn reach3() -> GymTask {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/robots/reach3/reach3.toml");
        GymTask::from_file(&path, TaskOptions::default()).unwrap()
    }

    #[test]
    fn targets_are_drawn_inside_their_ball_at_rest_and_reproducibly() {
        let mut t = reach3();
        let m = t.data().model().clone();
        let joints: Vec<usize> = ["target_x", "target_y", "target_z"].iter().map(|j| m.id(ObjKind::Joint, j).unwrap()).collect();
        let (q, v): (Vec<usize>, Vec<usize>) = joints.iter().map(|&j| m.joint_address(j)).unzip();
        let mut seen = Vec::new();
        for seed in 0..200 {
            t.reset(seed).unwrap();
            let target: Vec<f64> = q.iter().map(|&i| t.qpos()[i]).collect();
            assert!(target.iter().map(|x| x * x).sum::<f64>().sqrt() < 0.3, "seed {seed}: {target:?}");
            assert!(v.iter().all(|&i| t.qvel()[i] == 0.0), "the target starts at rest");
            // The arm's own velocities carry their (smaller) noise.
            assert!(t.qvel()[..3].iter().all(|x| x.abs() <= 0.01) && t.qvel()[..3].iter().any(|&x| x != 0.0));
            seen.push(target);
        }
        // Spread over the ball, not stuck at the centre or a face: every axis takes both signs beyond 0.15.
        for axis in 0..3 {
            assert!(seen.iter().any(|p| p[axis] > 0.15) && seen.iter().any(|p| p[axis] < -0.15), "axis {axis}");
        }
        t.reset(7).unwrap();
        let again = t.qpos().to_vec();
        t.reset(8).unwrap();
        t.reset(7).unwrap();
        assert_eq!(t.qpos(), again.as_slice());
    }

    #[test]
    fn pushers_object_is_drawn_per_axis_outside_the_goal_circle_and_the_goal_stays_put() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/tasks/v5/pusher-v5.toml");
        let mut t = GymTask::from_file(&path, TaskOptions::default()).unwrap();
        let m = t.data().model().clone();
        let address = |j: &str| m.joint_address(m.id(ObjKind::Joint, j).unwrap());
        let [(oy, ovy), (ox, ovx), (gy, gvy), (gx, gvx)] = ["obj_slidey", "obj_slidex", "goal_slidey", "goal_slidex"].map(address);
        let arm0 = t.init_qpos[..7].to_vec();
        let (mut low_y, mut high_y) = (f64::INFINITY, f64::NEG_INFINITY);
        for seed in 0..300 {
            t.reset(seed).unwrap();
            let (y, x) = (t.qpos()[oy], t.qpos()[ox]);
            assert!((-0.3..0.0).contains(&y) && (-0.2..0.2).contains(&x), "seed {seed}: ({y}, {x})");
            assert!((y * y + x * x).sqrt() > 0.17, "seed {seed}: the object within 0.17 of the goal");
            (low_y, high_y) = (low_y.min(y), high_y.max(y));
            assert_eq!((t.qpos()[gy], t.qpos()[gx]), (0.0, 0.0), "the goal is placed at its zero");
            assert!([ovy, ovx, gvy, gvx].iter().all(|&i| t.qvel()[i] == 0.0), "object and goal start at rest");
            assert_eq!(t.qpos()[..7], arm0[..], "no position noise: the arm starts at its initial pose");
            assert!(t.qvel()[..7].iter().all(|v| v.abs() <= 0.005) && t.qvel()[..7].iter().any(|&v| v != 0.0));
        }
        assert!(low_y < -0.28 && high_y > -0.02, "the first axis spans [-0.3, 0]: {low_y}..{high_y}");
    }

    #[test]
    fn gymnasium_v5_pays_the_healthy_reward_on_healthy_steps_only() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/tasks");
        let fall = |file: &str| {
            let mut t = GymTask::from_file(&dir.join(file), TaskOptions::default()).unwrap();
            let mut qpos = t.init_qpos.clone();
            qpos[1] = 0.5; // below the healthy height: the first step ends the episode
            t.set_state(&qpos, &vec![0.0; t.init_qvel.len()]).unwrap();
            let s = t.step(&[0.0, 0.0, 0.0]).unwrap();
            assert!(s.terminated, "{file}");
            s.reward
        };
        let (v4, v5) = (fall("hopper-v4.toml"), fall("v5/hopper-v5.toml"));
        assert!((v4 - v5 - 1.0).abs() < 1e-12, "v4 pays the ending step's 1.0, v5 does not: {v4} vs {v5}");
    }

    #[test]
    fn the_distance_cost_and_offset_read_the_named_sites() {
        let mut t = reach3();
        let obs = t.reset(3).unwrap();
        let site = |t: &GymTask, name: &str| {
            let i = t.data().model().id(ObjKind::Site, name).unwrap();
            t.data().site_xpos()[3 * i..3 * i + 3].to_vec()
        };
        let offset = |t: &GymTask| -> Vec<f64> { site(t, "fingertip").iter().zip(site(t, "target")).map(|(a, b)| a - b).collect() };
        // Observation: cos and sin of the yaw, shoulder and elbow, three velocities, the offset last.
        assert_eq!(obs.len(), 10);
        assert_eq!(obs[0], t.qpos()[0].cos());
        assert_eq!(obs[1], t.qpos()[0].sin());
        assert_eq!(obs[7..], offset(&t)[..]);
        let action = [0.5, -0.3, 0.2];
        let s = t.step(&action).unwrap();
        let d = offset(&t).iter().map(|x| x * x).sum::<f64>().sqrt();
        let control = 0.05 * action.iter().map(|a| a * a).sum::<f64>();
        assert!((s.reward - -(d + control)).abs() < 1e-12, "{} vs {}", s.reward, -(d + control));
        assert!(!s.terminated);
    }
}
