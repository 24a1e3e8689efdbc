//! A task as data: the model, the observation's parts in order, the reward's weighted terms, when an
//! episode ends and how it starts, read from a TOML task file (schema: docs/tasks.md). The five Gymnasium v4
//! tasks are shipped task files (`config/tasks/`) on this one generic task (`gym.rs`), and a robot's own
//! MJCF with a file of its own is a task like them.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::mujoco::{Model, ObjKind};

/// Why a task file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TaskFileError {
    #[error("cannot read task file {path}: {source}")]
    Unreadable { path: PathBuf, source: std::io::Error },
    #[error("task file {path}: {message}")]
    Invalid { path: String, message: String },
}

/// A task file's content, as written (checked against its model by [`TaskDef::check`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskDef {
    /// The task's name in runs, checkpoints and logs (`Hopper-v4`).
    pub name: String,
    /// Environment steps after which an episode is cut off (truncated, not terminated).
    #[serde(default = "default_max_episode_steps")]
    pub max_episode_steps: usize,
    pub model: ModelDef,
    /// The observation: these parts, concatenated in this order.
    pub observation: Vec<ObsPart>,
    /// The reward: the sum of the reward terms minus the sum of the costs, each group in file order.
    pub reward: Vec<RewardTerm>,
    #[serde(default)]
    pub health: Health,
    pub reset: ResetDef,
    /// External contact forces in the observation and their cost in the reward (Gymnasium's
    /// `use_contact_forces`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contact_forces: Option<ContactForces>,
    /// Pushes, scaled parameters, a late action, a noisy observation (docs/perturbations.md), in every
    /// episode of the task unless a perturbation file is given instead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perturb: Option<super::perturb::Perturbations>,
}

fn default_max_episode_steps() -> usize {
    1000
}

/// The MuJoCo model and how many of its steps make one environment step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelDef {
    /// An MJCF or URDF file relative to the task file, or `gymnasium:NAME` for a pinned Gymnasium model file.
    pub file: String,
    pub frame_skip: usize,
    /// A URDF's simulation time step (s); MuJoCo's default 0.002 s if not given. An MJCF sets its own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timestep: Option<f64>,
    /// A URDF robot that stands on the ground needs a ground: a plane at z = 0.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub floor: bool,
    /// A URDF's actuators (a URDF has none): a motor on each named joint.
    #[serde(default, rename = "actuator", skip_serializing_if = "Vec::is_empty")]
    pub actuators: Vec<ActuatorDef>,
}

impl ModelDef {
    /// Whether the model file is a URDF (by its extension).
    pub fn is_urdf(&self) -> bool {
        Path::new(&self.file).extension().is_some_and(|e| e.eq_ignore_ascii_case("urdf"))
    }
}

/// A motor on a hinge or slide joint: force (N) or torque (N·m) = `gear` × the action, the action limited
/// to `ctrl_range`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActuatorDef {
    pub joint: String,
    pub gear: f64,
    #[serde(default = "unit_range")]
    pub ctrl_range: [f64; 2],
}

fn unit_range() -> [f64; 2] {
    [-1.0, 1.0]
}

/// One part of the observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "part", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObsPart {
    /// `qpos`, without its first `skip` entries (a free or planar root's x (and y): Gymnasium's
    /// `exclude_current_positions_from_observation`).
    /// Or only the positions of the hinge and slide joints named in `joints`, in that order; `function`
    /// takes each one's cosine or sine (an unlimited hinge's angle as a point on the circle).
    Qpos {
        #[serde(default)]
        skip: usize,
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        joints: Vec<String>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        function: Option<Angle>,
    },
    /// `qvel` (or only the velocities of the joints named in `joints`), each entry clipped to ±`clip` if given.
    Qvel {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        clip: Option<f64>,
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        joints: Vec<String>,
    },
    /// The world-frame position of `from` minus that of `to` (m): two bodies' frames, or two sites with
    /// `kind = "site"` (a fingertip relative to its target); only the world axes in `axes` (`"xy"`: Reacher-v5),
    /// all three if not given.
    Offset {
        from: String,
        to: String,
        #[serde(default)]
        kind: PointKind,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        axes: Option<String>,
    },
    /// Each body's com-based inertia (`cinert`, 10 per body), without the first `skip` bodies (the world: 1,
    /// as Gymnasium v5 leaves it out).
    Cinert {
        #[serde(default, skip_serializing_if = "is_zero")]
        skip: usize,
    },
    /// Each body's com-based velocity (`cvel`, 6 per body), without the first `skip` bodies.
    Cvel {
        #[serde(default, skip_serializing_if = "is_zero")]
        skip: usize,
    },
    /// The actuators' force on each degree of freedom (`qfrc_actuator`), without the first `skip` entries (a
    /// free root's 6, as Humanoid-v5 leaves them out).
    QfrcActuator {
        #[serde(default, skip_serializing_if = "is_zero")]
        skip: usize,
    },
    /// Each body's external contact force (`cfrc_ext`, 6 per body), without the first `skip` bodies, each
    /// entry clipped to `clip = [min, max]` if given (Ant-v5's `contact_force_range`).
    CfrcExt {
        #[serde(default, skip_serializing_if = "is_zero")]
        skip: usize,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        clip: Option<[f64; 2]>,
    },
    /// The constraint forces on each degree of freedom (`qfrc_constraint`: contacts, joint limits), each
    /// clipped to ±`clip` if given, only the first `take` entries if given (InvertedDoublePendulum-v5: 1).
    QfrcConstraint {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        clip: Option<f64>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        take: Option<usize>,
    },
}

fn is_origin(c: &[f64; 3]) -> bool {
    *c == [0.0; 3]
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn is_true(b: &bool) -> bool {
    *b
}

/// The entries of a world-frame vector that `axes` (`"xy"`, `"z"`, ...) names, in its order.
pub fn axis_indices(axes: &str) -> Result<Vec<usize>, String> {
    let mut out = Vec::new();
    for c in axes.chars() {
        let i = match c {
            'x' => 0,
            'y' => 1,
            'z' => 2,
            _ => return Err(format!("axes = {axes:?}: each letter must be x, y or z")),
        };
        if out.contains(&i) {
            return Err(format!("axes = {axes:?} names {c} twice"));
        }
        out.push(i);
    }
    if out.is_empty() {
        return Err("axes = \"\" names no axis".into());
    }
    Ok(out)
}

impl ObsPart {
    /// The part's name as a task file writes it (`part = "qpos"`).
    pub fn name(&self) -> &'static str {
        match self {
            ObsPart::Qpos { .. } => "qpos",
            ObsPart::Qvel { .. } => "qvel",
            ObsPart::Offset { .. } => "offset",
            ObsPart::Cinert { .. } => "cinert",
            ObsPart::Cvel { .. } => "cvel",
            ObsPart::QfrcActuator { .. } => "qfrc_actuator",
            ObsPart::CfrcExt { .. } => "cfrc_ext",
            ObsPart::QfrcConstraint { .. } => "qfrc_constraint",
        }
    }
}

/// A function of an angle (rad).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Angle {
    Cos,
    Sin,
}

/// What names a point of the model: a body (its frame's origin) or a site.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointKind {
    #[default]
    Body,
    Site,
}

impl PointKind {
    pub fn obj(self) -> ObjKind {
        match self {
            PointKind::Body => ObjKind::Body,
            PointKind::Site => ObjKind::Site,
        }
    }
}

/// When in a step a term is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepPoint {
    /// On the state the step arrives at.
    #[default]
    End,
    /// On the state the step starts from (Gymnasium v4's Reacher and Pusher pay the distance before moving).
    Start,
}

/// Where a body's forward progress is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Position {
    /// `qpos[0]`, the root's slide joint along x (planar robots).
    RootJoint,
    /// The frame of the body named in `body`.
    Body,
    /// The mass-weighted centre of all bodies.
    MassCenter,
}

/// One weighted term of the reward.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "term", rename_all = "snake_case", deny_unknown_fields)]
pub enum RewardTerm {
    /// `weight` × the velocity along x of `position`, from its change over the step (m/s).
    ForwardVelocity {
        weight: f64,
        position: Position,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        body: Option<String>,
    },
    /// `weight` × one entry of `qpos` (`index`, or the hinge or slide joint `joint`'s) on the state the step
    /// ends in: HumanoidStandup pays its torso's height, `qpos[2]`, divided by the time step.
    Coordinate {
        weight: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        index: Option<usize>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        joint: Option<String>,
    },
    /// `weight` for each step the state is healthy, and, with `ending_step` (the default, as in Gymnasium v4),
    /// also for the unhealthy step that ends the episode; `ending_step = false` pays healthy steps only
    /// (Gymnasium v5).
    Healthy {
        weight: f64,
        #[serde(default = "yes", skip_serializing_if = "is_true")]
        ending_step: bool,
    },
    /// A cost: `weight` × the sum of the squared actions, as given (before MuJoCo clamps them).
    ControlCost { weight: f64 },
    /// A cost: `weight` × the distance (m) from `from` to `to` (bodies, or sites with `kind = "site"`),
    /// measured at the step's `at` (`end`, or `start` as Gymnasium v4's Reacher does).
    Distance {
        weight: f64,
        from: String,
        to: String,
        #[serde(default)]
        kind: PointKind,
        #[serde(default)]
        at: StepPoint,
    },
    /// A cost: Σ over the world axes of `weights[i]` × (the position of `from` − `center`)ᵢ² (m²): a point held
    /// near a place (InvertedDoublePendulum's tip: 0.01 x² + (z − 2)²).
    PositionCost {
        from: String,
        #[serde(default)]
        kind: PointKind,
        weights: [f64; 3],
        #[serde(default, skip_serializing_if = "is_origin")]
        center: [f64; 3],
    },
    /// A cost: Σ `weights[j]` × the velocity of joint `joints[j]` squared ((rad/s)² or (m/s)²).
    VelocityCost { joints: Vec<String>, weights: Vec<f64> },
    /// A cost: `weight` × the sum over bodies of their squared external contact forces (`cfrc_ext`), each
    /// entry clipped to `clip = [min, max]` first if given (Ant-v5), the cost then capped at `max` if given
    /// (Humanoid-v5's `contact_cost_range`).
    ContactCost {
        weight: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        clip: Option<[f64; 2]>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        max: Option<f64>,
    },
}

/// What makes a state healthy: every listed range holds (and, with `finite`, every position and velocity is a
/// number).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Health {
    #[serde(default = "yes")]
    pub terminate_when_unhealthy: bool,
    #[serde(default)]
    pub finite: bool,
    #[serde(default, rename = "range")]
    pub ranges: Vec<HealthRange>,
}

impl Default for Health {
    fn default() -> Self {
        Health { terminate_when_unhealthy: true, finite: false, ranges: Vec::new() }
    }
}

fn yes() -> bool {
    true
}

/// The state vector a health range reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateVector {
    Qpos,
    Qvel,
    /// `qpos` then `qvel` (Gymnasium's `state_vector()`).
    State,
    /// One world coordinate (`axis`) of the body `name`'s frame.
    Body,
    /// One world coordinate (`axis`) of the site `name`.
    Site,
}

impl StateVector {
    /// The kind of point whose coordinate a `body` or `site` range bounds (none for the state vectors).
    pub fn point_kind(self) -> Option<PointKind> {
        match self {
            StateVector::Body => Some(PointKind::Body),
            StateVector::Site => Some(PointKind::Site),
            StateVector::Qpos | StateVector::Qvel | StateVector::State => None,
        }
    }
}

/// Bounds on one entry of a state vector (`index`, or the position of the joint named `joint`), on every
/// entry from `skip` on, or on one world coordinate (`axis`) of a body or site (`name`). `above`/`below` are
/// strict, `min`/`max` inclusive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HealthRange {
    pub of: StateVector,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub index: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joint: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skip: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub above: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub below: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max: Option<f64>,
}

/// How an episode starts: the model's initial state plus noise of scale `noise`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetDef {
    pub noise: f64,
    /// The velocities' noise: `uniform` in ±noise (as the positions'), or `normal`, noise × N(0, 1).
    #[serde(default = "uniform")]
    pub velocity: VelocityNoise,
    /// The velocities' scale, if not `noise` (Reacher-v4: positions ±0.1, velocities ±0.005).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_noise: Option<f64>,
    /// Targets placed anew each episode, after the noise is drawn.
    #[serde(default, rename = "target", skip_serializing_if = "Vec::is_empty")]
    pub targets: Vec<ResetTarget>,
}

impl ResetDef {
    /// The velocities' noise scale.
    pub fn velocity_scale(&self) -> f64 {
        self.velocity_noise.unwrap_or(self.noise)
    }
}

/// A target that moves on slide (or hinge) joints of its own: each episode its joints' positions are drawn
/// from U(`low`, `high`) (one bound for every joint, or one per joint; `low = high` places it there), redrawn
/// while the point is `radius` or farther from the joints' zero (Reacher), or `outside` or nearer (Pusher's
/// object), and their velocities set to zero.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetTarget {
    pub joints: Vec<String>,
    pub low: Bound,
    pub high: Bound,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outside: Option<f64>,
}

/// A bound for every joint of a target, or one per joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Bound {
    All(f64),
    PerJoint(Vec<f64>),
}

impl Bound {
    /// The bound of each of `n` joints (`None`: a list of another length).
    pub fn per_joint(&self, n: usize) -> Option<Vec<f64>> {
        match self {
            Bound::All(b) => Some(vec![*b; n]),
            Bound::PerJoint(v) => (v.len() == n).then(|| v.clone()),
        }
    }
}

fn uniform() -> VelocityNoise {
    VelocityNoise::Uniform
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VelocityNoise {
    Uniform,
    Normal,
}

/// External contact forces, clipped to ±`clip`, appended to the observation, and `cost_weight` × their
/// squared sum as a cost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContactForces {
    #[serde(default)]
    pub enabled: bool,
    pub clip: f64,
    pub cost_weight: f64,
}

fn clip_range(what: &str, [low, high]: [f64; 2]) -> Result<(), String> {
    if low < high { Ok(()) } else { Err(format!("{what} must be [min, max] with min < max, not [{low}, {high}]")) }
}

fn positive(what: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && v > 0.0 { Ok(()) } else { Err(format!("{what} must be a positive number, not {v}")) }
}

fn finite(what: &str, v: f64) -> Result<(), String> {
    if v.is_finite() { Ok(()) } else { Err(format!("{what} must be a finite number, not {v}")) }
}

/// A TOML error as one line: where it is, then what (toml's own rendering quotes the file over several lines).
fn one_line(text: &str, e: &toml::de::Error) -> String {
    let message = e.message().trim().replace('\n', " ");
    match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            format!("line {line}, column {column}: {message}")
        }
        None => message,
    }
}

/// The shipped task files, by name.
pub const SHIPPED: [(&str, &str); 5] = [
    ("Hopper-v4", include_str!("../../config/tasks/hopper-v4.toml")),
    ("HalfCheetah-v4", include_str!("../../config/tasks/half_cheetah-v4.toml")),
    ("Walker2d-v4", include_str!("../../config/tasks/walker2d-v4.toml")),
    ("Ant-v4", include_str!("../../config/tasks/ant-v4.toml")),
    ("Humanoid-v4", include_str!("../../config/tasks/humanoid-v4.toml")),
];

impl TaskDef {
    /// Parses a task file's text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<TaskDef, TaskFileError> {
        let def: TaskDef = toml::from_str(text).map_err(|e| TaskFileError::Invalid { path: origin.to_string(), message: one_line(text, &e) })?;
        def.check_values().map_err(|message| TaskFileError::Invalid { path: origin.to_string(), message })?;
        Ok(def)
    }

    /// Reads and parses a task file.
    pub fn load(path: &Path) -> Result<TaskDef, TaskFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| TaskFileError::Unreadable { path: path.to_path_buf(), source })?;
        TaskDef::parse(&text, &path.display().to_string())
    }

    /// A shipped task by its name.
    pub fn shipped(name: &str) -> Option<TaskDef> {
        let text = TaskDef::shipped_text(name)?;
        Some(TaskDef::parse(text, &format!("config/tasks (shipped {name})")).expect("the shipped task files parse"))
    }

    /// A shipped task file's text, by the task's name.
    pub fn shipped_text(name: &str) -> Option<&'static str> {
        SHIPPED.iter().find(|(n, _)| *n == name).map(|(_, text)| *text)
    }

    /// What can be checked without the model, section by section in the file's order (the first fault found
    /// is the one reported).
    fn check_values(&self) -> Result<(), String> {
        self.check_model()?;
        self.check_observation()?;
        self.check_reward()?;
        self.check_health()?;
        self.check_reset()?;
        self.check_contact_forces()
    }

    /// Without the model: the model: its name, frame skip and a URDF's own settings.
    fn check_model(&self) -> Result<(), String> {
        if self.name.trim().is_empty() {
            return Err("name must not be empty".into());
        }
        if self.model.frame_skip == 0 {
            return Err("model.frame_skip must be at least 1".into());
        }
        let m = &self.model;
        if !m.is_urdf() && (m.timestep.is_some() || m.floor || !m.actuators.is_empty()) {
            return Err(format!("model.timestep, model.floor and [[model.actuator]] are for URDF models, which cannot say them; {} is not one: set them in the MJCF itself", m.file));
        }
        if let Some(t) = m.timestep {
            positive("model.timestep", t)?;
        }
        for (i, a) in m.actuators.iter().enumerate() {
            if !(a.gear.is_finite() && a.gear != 0.0) {
                return Err(format!("model.actuator[{i}].gear must be a finite number other than 0, not {}", a.gear));
            }
            let [low, high] = a.ctrl_range;
            if !(low.is_finite() && high.is_finite() && low < high) {
                return Err(format!("model.actuator[{i}].ctrl_range must be finite with low < high, not [{low}, {high}]"));
            }
            if m.actuators[..i].iter().any(|b| b.joint == a.joint) {
                return Err(format!("model.actuator[{i}]: joint {:?} has an actuator already", a.joint));
            }
        }
        Ok(())
    }

    /// Without the model: the episode's length and the observation's parts.
    fn check_observation(&self) -> Result<(), String> {
        if self.max_episode_steps == 0 {
            return Err("max_episode_steps must be at least 1".into());
        }
        if self.observation.is_empty() {
            return Err("observation lists no parts".into());
        }
        for p in &self.observation {
            match p {
                ObsPart::Qvel { clip: Some(c), .. } => positive("observation qvel clip", *c)?,
                ObsPart::Qpos { skip, joints, .. } if *skip > 0 && !joints.is_empty() => {
                    return Err("observation qpos: give skip or joints, not both".into());
                }
                ObsPart::Qpos { joints, function: Some(_), .. } if joints.is_empty() => {
                    return Err("observation qpos: function needs joints = [...] (hinge angles to take it of)".into());
                }
                ObsPart::Offset { axes: Some(a), .. } => axis_indices(a).map(drop).map_err(|e| format!("observation offset: {e}"))?,
                ObsPart::CfrcExt { clip: Some(c), .. } => clip_range("observation cfrc_ext clip", *c)?,
                ObsPart::QfrcConstraint { clip, take } => {
                    if let Some(c) = clip {
                        positive("observation qfrc_constraint clip", *c)?;
                    }
                    if *take == Some(0) {
                        return Err("observation qfrc_constraint take = 0 takes nothing".into());
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// Without the model: the reward's terms, and the one contact cost.
    fn check_reward(&self) -> Result<(), String> {
        for t in &self.reward {
            match t {
                RewardTerm::ForwardVelocity { weight, position, body } => {
                    finite("reward forward_velocity weight", *weight)?;
                    match (position, body) {
                        (Position::Body, None) => return Err("reward forward_velocity with position = \"body\" needs body = \"NAME\"".into()),
                        (Position::RootJoint | Position::MassCenter, Some(b)) => return Err(format!("reward forward_velocity: body = {b:?} is only for position = \"body\"")),
                        _ => {}
                    }
                }
                RewardTerm::Healthy { weight, .. } => finite("reward healthy weight", *weight)?,
                RewardTerm::ControlCost { weight } => finite("reward control_cost weight", *weight)?,
                RewardTerm::Distance { weight, .. } => finite("reward distance weight", *weight)?,
                RewardTerm::Coordinate { weight, index, joint } => {
                    finite("reward coordinate weight", *weight)?;
                    if index.is_some() == joint.is_some() {
                        return Err("reward coordinate needs exactly one of index and joint".into());
                    }
                }
                RewardTerm::PositionCost { weights, center, .. } => {
                    if !weights.iter().chain(center).all(|v| v.is_finite()) {
                        return Err(format!("reward position_cost: weights and center must be finite, not {weights:?} and {center:?}"));
                    }
                }
                RewardTerm::VelocityCost { joints, weights } => {
                    if joints.is_empty() || joints.len() != weights.len() {
                        return Err(format!("reward velocity_cost needs one weight per joint: {} joints, {} weights", joints.len(), weights.len()));
                    }
                    if !weights.iter().all(|w| w.is_finite()) {
                        return Err(format!("reward velocity_cost weights must be finite, not {weights:?}"));
                    }
                }
                RewardTerm::ContactCost { weight, clip, max } => {
                    finite("reward contact_cost weight", *weight)?;
                    if let Some(c) = clip {
                        clip_range("reward contact_cost clip", *c)?;
                    }
                    if let Some(m) = max.filter(|m| m.is_nan() || *m < 0.0) {
                        return Err(format!("reward contact_cost max must be a number ≥ 0, not {m}"));
                    }
                }
            }
        }
        let paid: Vec<bool> = self.reward.iter().filter_map(|t| if let RewardTerm::Healthy { ending_step, .. } = t { Some(*ending_step) } else { None }).collect();
        if paid.windows(2).any(|w| w[0] != w[1]) {
            return Err("reward healthy: the terms disagree on ending_step (one rule pays or skips the ending step)".into());
        }
        let contact_costs = self.reward.iter().filter(|t| matches!(t, RewardTerm::ContactCost { .. })).count();
        if contact_costs > 1 || contact_costs == 1 && self.contact_forces.is_some() {
            return Err("one contact cost per task: a reward contact_cost term or [contact_forces], not both or two".into());
        }
        Ok(())
    }

    /// Without the model: the health ranges.
    fn check_health(&self) -> Result<(), String> {
        for (i, r) in self.health.ranges.iter().enumerate() {
            let which = [r.index.is_some(), r.joint.is_some(), r.skip.is_some()].iter().filter(|b| **b).count();
            if r.of.point_kind().is_some() {
                let (Some(_), Some(axis)) = (&r.name, &r.axis) else {
                    return Err(format!("health.range[{i}] of a body or site needs name = \"NAME\" and axis = \"x\", \"y\" or \"z\""));
                };
                if which != 0 {
                    return Err(format!("health.range[{i}] of a body or site takes name and axis, not index, joint or skip"));
                }
                if !matches!(axis.as_str(), "x" | "y" | "z") {
                    return Err(format!("health.range[{i}].axis must be \"x\", \"y\" or \"z\", not {axis:?}"));
                }
            } else if r.name.is_some() || r.axis.is_some() {
                return Err(format!("health.range[{i}]: name and axis are for of = \"body\" or \"site\""));
            } else if which != 1 {
                return Err(format!("health.range[{i}] needs exactly one of index, joint and skip"));
            }
            if r.above.is_some() && r.min.is_some() || r.below.is_some() && r.max.is_some() {
                return Err(format!("health.range[{i}]: give above or min (strict or inclusive), and below or max, not both"));
            }
            if [r.above, r.below, r.min, r.max].iter().all(Option::is_none) {
                return Err(format!("health.range[{i}] bounds nothing: give above/min and/or below/max"));
            }
            for (k, v) in [("above", r.above), ("below", r.below), ("min", r.min), ("max", r.max)] {
                if v.is_some_and(f64::is_nan) {
                    return Err(format!("health.range[{i}].{k} is NaN"));
                }
            }
        }
        Ok(())
    }

    /// Without the model: the reset's noise and targets.
    fn check_reset(&self) -> Result<(), String> {
        if !(self.reset.noise.is_finite() && self.reset.noise >= 0.0) {
            return Err(format!("reset.noise must be a number ≥ 0, not {}", self.reset.noise));
        }
        if let Some(v) = self.reset.velocity_noise.filter(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(format!("reset.velocity_noise must be a number ≥ 0, not {v}"));
        }
        for (i, t) in self.reset.targets.iter().enumerate() {
            if t.joints.is_empty() {
                return Err(format!("reset.target[{i}] names no joints"));
            }
            let n = t.joints.len();
            let (Some(low), Some(high)) = (t.low.per_joint(n), t.high.per_joint(n)) else {
                return Err(format!("reset.target[{i}]: low and high are one number or one per joint ({n} here)"));
            };
            let shown = |b: &[f64]| if b.windows(2).all(|w| w[0] == w[1]) { format!("{}", b[0]) } else { format!("{b:?}") };
            let (low_s, high_s) = (shown(&low), shown(&high));
            if !low.iter().zip(&high).all(|(l, h)| l.is_finite() && h.is_finite() && l <= h) {
                return Err(format!("reset.target[{i}]: low and high must be finite with low ≤ high, not {low_s} and {high_s}"));
            }
            // The box's nearest point to the joints' zero must lie inside the circle (its farthest outside the
            // `outside` circle), or no draw is ever kept.
            let nearest = low.iter().zip(&high).map(|(l, h)| if *l <= 0.0 && 0.0 <= *h { 0.0 } else { l.abs().min(h.abs()) }.powi(2)).sum::<f64>().sqrt();
            let farthest = low.iter().zip(&high).map(|(l, h)| l.abs().max(h.abs()).powi(2)).sum::<f64>().sqrt();
            if let Some(r) = t.radius {
                positive(&format!("reset.target[{i}].radius"), r)?;
                if nearest >= r {
                    return Err(format!("reset.target[{i}]: no point of [{low_s}, {high_s}] per joint lies within radius {r}"));
                }
            }
            if let Some(r) = t.outside {
                positive(&format!("reset.target[{i}].outside"), r)?;
                if farthest <= r {
                    return Err(format!("reset.target[{i}]: no point of [{low_s}, {high_s}] per joint lies outside {r}"));
                }
            }
            if let (Some(r), Some(o)) = (t.radius, t.outside) {
                if o >= r {
                    return Err(format!("reset.target[{i}]: outside {o} leaves nothing within radius {r}"));
                }
            }
        }
        Ok(())
    }

    /// Without the model: `[contact_forces]`.
    fn check_contact_forces(&self) -> Result<(), String> {
        if let Some(c) = &self.contact_forces {
            positive("contact_forces.clip", c.clip)?;
            finite("contact_forces.cost_weight", c.cost_weight)?;
        }
        Ok(())
    }

    /// The model file's path: `gymnasium:NAME` from the verified model folder, anything else relative to
    /// `base` (the task file's folder).
    pub fn model_path(&self, base: Option<&Path>) -> Result<PathBuf, super::EnvError> {
        match self.model.file.strip_prefix("gymnasium:") {
            Some(name) => Ok(super::models::verified_path(name)?),
            None => {
                let p = Path::new(&self.model.file);
                Ok(match base {
                    Some(b) if p.is_relative() => b.join(p),
                    _ => p.to_path_buf(),
                })
            }
        }
    }

    /// What needs the model: the names the file gives exist, the sizes fit.
    pub fn check(&self, model: &Model) -> Result<(), String> {
        if model.nu() == 0 {
            let hint = if self.model.is_urdf() { " (a URDF has none: list the actuated joints as [[model.actuator]] in the task file)" } else { "" };
            return Err(format!("model {} has no actuators: there is nothing to control{hint}", self.model.file));
        }
        for t in &self.reward {
            if let RewardTerm::ForwardVelocity { body: Some(b), .. } = t {
                model.id(ObjKind::Body, b).map_err(|_| format!("reward forward_velocity: the model has no body {b:?} (its bodies: {})", model.names(ObjKind::Body).join(", ")))?;
            }
            if let RewardTerm::ForwardVelocity { position: Position::RootJoint, .. } = t {
                if model.njnt() == 0 || !model.joint_is_scalar(0) {
                    return Err("reward forward_velocity: position = \"root_joint\" reads qpos[0], the root's slide joint, but the model's first joint is not one (use body or mass_center)".into());
                }
            }
        }
        let scalar_joint = |what: &str, j: &str| -> Result<usize, String> {
            let id = model.id(ObjKind::Joint, j).map_err(|_| format!("{what}: the model has no joint {j:?} (its joints: {})", model.names(ObjKind::Joint).join(", ")))?;
            if model.joint_is_scalar(id) { Ok(id) } else { Err(format!("{what}: joint {j:?} is not a hinge or slide joint")) }
        };
        let point = |what: &str, kind: PointKind, name: &str| -> Result<(), String> {
            let obj = kind.obj();
            model.id(obj, name).map(drop).map_err(|_| {
                let label = if kind == PointKind::Site { "site" } else { "body" };
                let have = model.names(obj);
                let have = if have.iter().all(String::is_empty) { "none".to_string() } else { have.join(", ") };
                format!("{what}: the model has no {label} {name:?} (its {label}s: {have})")
            })
        };
        for p in &self.observation {
            match p {
                ObsPart::Qpos { skip, .. } if *skip > model.nq() => {
                    return Err(format!("observation qpos skip = {skip}, but the model has {} positions", model.nq()));
                }
                ObsPart::Qpos { joints, .. } | ObsPart::Qvel { joints, .. } => {
                    for j in joints {
                        scalar_joint(&format!("observation {}", p.name()), j)?;
                    }
                }
                ObsPart::Cinert { skip } | ObsPart::Cvel { skip } | ObsPart::CfrcExt { skip, .. } if *skip > model.nbody() => {
                    return Err(format!("observation {} skip = {skip}, but the model has {} bodies", p.name(), model.nbody()));
                }
                ObsPart::QfrcConstraint { take: Some(t), .. } if *t > model.nv() => {
                    return Err(format!("observation qfrc_constraint take = {t}, but the model has {} degrees of freedom", model.nv()));
                }
                ObsPart::QfrcActuator { skip } if *skip > model.nv() => {
                    return Err(format!("observation qfrc_actuator skip = {skip}, but the model has {} degrees of freedom", model.nv()));
                }
                ObsPart::Offset { from, to, kind, .. } => {
                    point("observation offset from", *kind, from)?;
                    point("observation offset to", *kind, to)?;
                }
                _ => {}
            }
        }
        for t in &self.reward {
            match t {
                RewardTerm::Distance { from, to, kind, .. } => {
                    point("reward distance from", *kind, from)?;
                    point("reward distance to", *kind, to)?;
                }
                RewardTerm::PositionCost { from, kind, .. } => point("reward position_cost from", *kind, from)?,
                RewardTerm::Coordinate { index: Some(i), .. } if *i >= model.nq() => {
                    return Err(format!("reward coordinate: index {i} is past the model's {} positions", model.nq()));
                }
                RewardTerm::Coordinate { joint: Some(j), .. } => drop(scalar_joint("reward coordinate", j)?),
                RewardTerm::VelocityCost { joints, .. } => {
                    for j in joints {
                        scalar_joint("reward velocity_cost", j)?;
                    }
                }
                _ => {}
            }
        }
        for (i, t) in self.reset.targets.iter().enumerate() {
            for j in &t.joints {
                scalar_joint(&format!("reset.target[{i}]"), j)?;
            }
        }
        for (i, r) in self.health.ranges.iter().enumerate() {
            if let Some(kind) = r.of.point_kind() {
                point(&format!("health.range[{i}]"), kind, r.name.as_deref().unwrap_or_default())?;
                continue;
            }
            let len = match r.of {
                StateVector::Qpos => model.nq(),
                StateVector::Qvel => model.nv(),
                StateVector::State => model.nq() + model.nv(),
                StateVector::Body | StateVector::Site => unreachable!("a point's range is checked above"),
            };
            if let Some(j) = &r.joint {
                let id = model.id(ObjKind::Joint, j).map_err(|_| format!("health.range[{i}]: the model has no joint {j:?} (its joints: {})", model.names(ObjKind::Joint).join(", ")))?;
                if !model.joint_is_scalar(id) {
                    return Err(format!("health.range[{i}]: joint {j:?} is not a hinge or slide joint (use index)"));
                }
            }
            if let Some(k) = r.index.or(r.skip) {
                if k >= len {
                    return Err(format!("health.range[{i}]: index {k} is past the {len} entries of {:?}", r.of));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn hopper_text() -> &'static str {
        SHIPPED[0].1
    }

    fn refused(text: &str) -> String {
        TaskDef::parse(text, "robot.toml").unwrap_err().to_string()
    }

    #[test]
    fn the_shipped_files_parse_and_name_themselves() {
        for (name, _) in SHIPPED {
            let def = TaskDef::shipped(name).unwrap();
            assert_eq!(def.name, name);
            assert!(def.model.file.starts_with("gymnasium:"), "{name}");
        }
        let ant = TaskDef::shipped("Ant-v4").unwrap();
        assert_eq!(ant.contact_forces, Some(ContactForces { enabled: false, clip: 1.0, cost_weight: 5e-4 }));
        assert_eq!(TaskDef::shipped("Hopper-v4").unwrap().health.ranges[1].below, Some(f64::INFINITY));
        assert!(TaskDef::shipped("Swimmer-v4").is_none());
    }

    #[test]
    fn unknown_keys_and_bad_values_are_refused_by_name_and_file() {
        let e = refused(&hopper_text().replace("frame_skip = 4", "frame_skip = 4\nframeskip = 4"));
        assert!(e.contains("robot.toml") && e.contains("frameskip"), "{e}");
        let e = refused(&hopper_text().replace("part = \"qvel\"", "part = \"qacc\""));
        assert!(e.contains("qacc"), "{e}");
        let e = refused(&hopper_text().replace("clip = 10.0", "clip = -1.0"));
        assert!(e.contains("clip must be a positive number"), "{e}");
        let e = refused(&hopper_text().replace("frame_skip = 4", "frame_skip = 0"));
        assert!(e.contains("model.frame_skip"), "{e}");
        let e = refused(&hopper_text().replace("position = \"root_joint\"", "position = \"body\""));
        assert!(e.contains("needs body"), "{e}");
        let e = refused(&hopper_text().replace("index = 2\nabove = -0.2", "index = 2\nskip = 3\nabove = -0.2"));
        assert!(e.contains("health.range[2] needs exactly one of index, joint and skip"), "{e}");
        let e = refused(&hopper_text().replace("above = 0.7", "above = 0.7\nmin = 0.7"));
        assert!(e.contains("health.range[1]") && e.contains("not both"), "{e}");
        let e = refused(&hopper_text().replace("noise = 5e-3", "noise = nan"));
        assert!(e.contains("reset.noise"), "{e}");
        let e = refused(&hopper_text().replace("term = \"healthy\"", "term = \"alive\""));
        assert!(e.contains("alive"), "{e}");
        let e = refused(&hopper_text().replace("part = \"qpos\"\nskip = 1", "part = \"qpos\"\nskip = 1\njoints = [\"thigh_joint\"]"));
        assert!(e.contains("skip or joints, not both"), "{e}");
        let e = refused(&hopper_text().replace("part = \"qpos\"\nskip = 1", "part = \"qpos\"\nskip = 1\nfunction = \"cos\""));
        assert!(e.contains("function needs joints"), "{e}");
        let target = |t: &str| refused(&format!("{}\n[[reset.target]]\n{t}\n", hopper_text()));
        assert!(target("joints = []\nlow = 0.0\nhigh = 1.0").contains("reset.target[0] names no joints"));
        assert!(target("joints = [\"x\"]\nlow = 1.0\nhigh = 0.5").contains("low ≤ high"));
        assert!(target("joints = [\"x\", \"y\"]\nlow = [0.0]\nhigh = 1.0").contains("one per joint (2 here)"));
        let e = target("joints = [\"x\", \"y\"]\nlow = [-0.3, -0.2]\nhigh = [0.0, 0.2]\noutside = 0.4");
        assert!(e.contains("no point of [[-0.3, -0.2], [0.0, 0.2]] per joint lies outside 0.4"), "{e}");
        assert!(target("joints = [\"x\"]\nlow = -1.0\nhigh = 1.0\nradius = 0.5\noutside = 0.5").contains("leaves nothing"));
        let e = target("joints = [\"x\", \"y\"]\nlow = 0.5\nhigh = 1.0\nradius = 0.6");
        assert!(e.contains("no point of [0.5, 1] per joint lies within radius 0.6"), "{e}");
        let e = refused(&hopper_text().replace("noise = 5e-3", "noise = 5e-3\nvelocity_noise = -1.0"));
        assert!(e.contains("reset.velocity_noise"), "{e}");
        let more = |extra: &str| refused(&format!("{}\n{extra}\n", hopper_text()));
        let offset = |axes: &str| more(&format!("[[observation]]\npart = \"offset\"\nfrom = \"torso\"\nto = \"world\"\naxes = \"{axes}\""));
        assert!(offset("xw").contains("each letter must be x, y or z"), "{}", offset("xw"));
        assert!(offset("xyx").contains("names x twice"));
        assert!(offset("").contains("names no axis"));
        let e = more("[[observation]]\npart = \"cfrc_ext\"\nclip = [1.0, -1.0]");
        assert!(e.contains("observation cfrc_ext clip must be [min, max] with min < max"), "{e}");
        let contact = "[[reward]]\nterm = \"contact_cost\"\nweight = 5e-4\n";
        assert!(more(&format!("{contact}{contact}")).contains("one contact cost per task"));
        let ant = TaskDef::shipped_text("Ant-v4").unwrap();
        let e = refused(&ant.replace("[contact_forces]", &format!("{contact}[contact_forces]")));
        assert!(e.contains("one contact cost per task"), "{e}");
        assert!(more(&format!("{contact}max = -1.0")).contains("contact_cost max must be a number ≥ 0"));
        assert!(more(&format!("{contact}clip = [0.0, 0.0]")).contains("contact_cost clip must be [min, max]"));
        let e = more("[[reward]]\nterm = \"velocity_cost\"\njoints = [\"a\", \"b\"]\nweights = [1.0]");
        assert!(e.contains("one weight per joint: 2 joints, 1 weights"), "{e}");
        let e = more("[[health.range]]\nof = \"site\"\nname = \"tip\"\nabove = 1.0");
        assert!(e.contains("health.range[3] of a body or site needs name"), "{e}");
        let e = more("[[health.range]]\nof = \"site\"\nname = \"tip\"\naxis = \"w\"\nabove = 1.0");
        assert!(e.contains("axis must be"), "{e}");
        let e = more("[[health.range]]\nof = \"body\"\nname = \"torso\"\naxis = \"z\"\nindex = 1\nabove = 1.0");
        assert!(e.contains("takes name and axis, not index"), "{e}");
        let e = more("[[health.range]]\nof = \"qpos\"\nindex = 1\naxis = \"z\"\nabove = 1.0");
        assert!(e.contains("name and axis are for of = \"body\" or \"site\""), "{e}");
        assert!(more("[[observation]]\npart = \"qfrc_constraint\"\ntake = 0").contains("take = 0 takes nothing"));
        assert!(more("[[reward]]\nterm = \"coordinate\"\nweight = 1.0").contains("coordinate needs exactly one of index and joint"));
        assert!(more("[[reward]]\nterm = \"coordinate\"\nweight = 1.0\nindex = 2\njoint = \"rootz\"").contains("exactly one of index and joint"));
        let e = more("[[reward]]\nterm = \"healthy\"\nweight = 1.0\nending_step = false");
        assert!(e.contains("disagree on ending_step"), "{e}");
        // v5's keys parse, and a file without them reads as it always did.
        let v5 = TaskDef::parse(&format!("{}\n{contact}clip = [-1.0, 1.0]\nmax = 10.0\n", hopper_text().replace("weight = 1.0\n\n[[reward]]\nterm = \"control_cost\"", "weight = 1.0\nending_step = false\n\n[[reward]]\nterm = \"control_cost\"")), "v5.toml").unwrap();
        assert!(v5.reward.iter().any(|t| matches!(t, RewardTerm::Healthy { ending_step: false, .. })), "{:?}", v5.reward);
        assert!(v5.reward.contains(&RewardTerm::ContactCost { weight: 5e-4, clip: Some([-1.0, 1.0]), max: Some(10.0) }));
        let v4 = TaskDef::shipped("Hopper-v4").unwrap();
        assert!(!toml::to_string(&v4).unwrap().contains("ending_step"), "defaults are not written out");
    }

    fn model(text: &str) -> (tempfile::NamedTempFile, std::sync::Arc<Model>) {
        let mut f = tempfile::Builder::new().suffix(".xml").tempfile().unwrap();
        f.write_all(text.as_bytes()).unwrap();
        let m = Model::load_xml(f.path()).unwrap();
        (f, m)
    }

    const ARM: &str = r#"<mujoco><worldbody><body name="upper"><joint name="shoulder" type="hinge" axis="0 0 1"/>
        <geom type="capsule" size="0.05" fromto="0 0 0 0.5 0 0"/></body></worldbody>
        <actuator><motor joint="shoulder" ctrlrange="-1 1" ctrllimited="true"/></actuator></mujoco>"#;

    const ARM_TASK: &str = "name = \"arm\"\n[model]\nfile = \"arm.xml\"\nframe_skip = 2\n[[observation]]\npart = \"qpos\"\n\
        [[observation]]\npart = \"qvel\"\n[[reward]]\nterm = \"control_cost\"\nweight = 0.1\n[reset]\nnoise = 0.01\n";

    #[test]
    fn names_the_model_does_not_have_are_refused_with_the_ones_it_has() {
        let (_f, arm) = model(ARM);
        let check = |extra: &str| TaskDef::parse(&format!("{ARM_TASK}{extra}"), "arm.toml").unwrap().check(&arm);
        assert_eq!(check(""), Ok(()));
        let e = check("[[reward]]\nterm = \"forward_velocity\"\nweight = 1.0\nposition = \"body\"\nbody = \"torso\"\n").unwrap_err();
        assert!(e.contains("no body \"torso\"") && e.contains("upper"), "{e}");
        let e = check("[[health.range]]\nof = \"qpos\"\njoint = \"elbow\"\nabove = 0.0\n").unwrap_err();
        assert!(e.contains("no joint \"elbow\"") && e.contains("shoulder"), "{e}");
        let e = check("[[health.range]]\nof = \"qpos\"\nindex = 1\nabove = 0.0\n").unwrap_err();
        assert!(e.contains("index 1 is past the 1 entries"), "{e}");
        let e = TaskDef::parse(&ARM_TASK.replace("part = \"qpos\"", "part = \"qpos\"\nskip = 2"), "arm.toml").unwrap().check(&arm).unwrap_err();
        assert!(e.contains("skip = 2"), "{e}");
        let e = check("[[observation]]\npart = \"offset\"\nfrom = \"tip\"\nto = \"upper\"\n").unwrap_err();
        assert!(e.contains("observation offset from: the model has no body \"tip\"") && e.contains("upper"), "{e}");
        let e = check("[[reward]]\nterm = \"distance\"\nweight = 1.0\nkind = \"site\"\nfrom = \"tip\"\nto = \"goal\"\n").unwrap_err();
        assert!(e.contains("no site \"tip\" (its sites: none)"), "{e}");
        let e = check("[[observation]]\npart = \"qvel\"\njoints = [\"wrist\"]\n").unwrap_err();
        assert!(e.contains("observation qvel: the model has no joint \"wrist\""), "{e}");
        let e = TaskDef::parse(&format!("{ARM_TASK}[[reset.target]]\njoints = [\"goal_x\"]\nlow = -1.0\nhigh = 1.0\n"), "arm.toml").unwrap().check(&arm).unwrap_err();
        assert!(e.contains("reset.target[0]: the model has no joint \"goal_x\""), "{e}");
        let e = check("[[observation]]\npart = \"cvel\"\nskip = 3\n").unwrap_err();
        assert!(e.contains("observation cvel skip = 3, but the model has 2 bodies"), "{e}");
        let e = check("[[observation]]\npart = \"qfrc_actuator\"\nskip = 2\n").unwrap_err();
        assert!(e.contains("qfrc_actuator skip = 2, but the model has 1 degrees of freedom"), "{e}");
        assert_eq!(check("[[observation]]\npart = \"offset\"\nfrom = \"upper\"\nto = \"world\"\naxes = \"xy\"\n"), Ok(()));
        let e = check("[[health.range]]\nof = \"site\"\nname = \"tip\"\naxis = \"z\"\nabove = 1.0\n").unwrap_err();
        assert!(e.contains("health.range[0]: the model has no site \"tip\""), "{e}");
        let e = check("[[reward]]\nterm = \"velocity_cost\"\njoints = [\"elbow\"]\nweights = [1.0]\n").unwrap_err();
        assert!(e.contains("reward velocity_cost: the model has no joint \"elbow\""), "{e}");
        let e = check("[[reward]]\nterm = \"position_cost\"\nfrom = \"hand\"\nweights = [1.0, 1.0, 1.0]\n").unwrap_err();
        assert!(e.contains("reward position_cost from: the model has no body \"hand\""), "{e}");
        let e = check("[[reward]]\nterm = \"coordinate\"\nweight = 1.0\nindex = 1\n").unwrap_err();
        assert!(e.contains("reward coordinate: index 1 is past the model's 1 positions"), "{e}");
        assert_eq!(check("[[reward]]\nterm = \"coordinate\"\nweight = 1.0\njoint = \"shoulder\"\n"), Ok(()));
        let e = check("[[observation]]\npart = \"qfrc_constraint\"\ntake = 2\n").unwrap_err();
        assert!(e.contains("take = 2, but the model has 1 degrees of freedom"), "{e}");
        let (_g, inert) = model(r#"<mujoco><worldbody><body><joint type="hinge"/><geom size="0.1"/></body></worldbody></mujoco>"#);
        let e = TaskDef::parse(ARM_TASK, "inert.toml").unwrap().check(&inert).unwrap_err();
        assert!(e.contains("no actuators"), "{e}");
    }
}
