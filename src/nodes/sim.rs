//! `fql_sim`: one MuJoCo task on ROS 2. Publishes `/fql/observation`, `/joint_states` and, for a floating
//! base (Ant-v4, Humanoid-v4), `/odom`; takes `/fql/action` or, with `--command-topic`, a ros2_control
//! forward command controller's `std_msgs/Float64MultiArray` commands instead (one value per actuator).
//!
//! Lockstep (training): one environment step per action that answers the current observation (its stamp
//! echoes the observation's), so no transition is lost or duplicated; the current observation is published
//! again every `republish` until an agent answers it, so a late or restarted agent picks up where the sim is.
//! Realtime (serving): steps at the task's control rate, holding the last action, and goes to the zero action
//! when none has arrived for `action_timeout` (before the first action it applies the zero action, and says
//! so only once `action_timeout` has passed since start-up).
//!
//! Time and frames, as simulators publish them: `/clock` carries simulated time (steps × the task's `dt`,
//! from zero at start-up, over all episodes), and `/tf` each body's pose in its parent's frame, the world
//! being `odom`, every frame under the namespace's prefix (`robot1/odom`, `robot1/torso`) so that two
//! robots' trees stay apart on the one global `/tf`.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use anyhow::Result;
use futures::StreamExt;
use serde::Serialize;

use super::clock::NodeClock;
use super::dds::{self, Topics};
use crate::envs::frames::BodyFrames;
use crate::msgs::{Action, Clock, Float64MultiArray, Header, JointState, Observation, Odometry, TFMessage, Time, Transform, TransformStamped};
use super::warn_once;
use crate::envs::{GymTask, Step, Task, TaskChoice, TaskOptions};
use crate::envs::seeds::episode_seed;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
pub enum Mode {
    Lockstep,
    Realtime,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Lockstep => "lockstep",
            Mode::Realtime => "realtime",
        }
    }
}

/// What happened to the actions the simulator was sent.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SimStats {
    pub steps: u64,
    pub episodes: u64,
    /// Actions of the wrong length, or with NaN/inf: refused.
    pub refused: u64,
    /// Actions outside the bounds: clipped, then applied.
    pub clipped: u64,
    /// Lockstep actions that answer no current observation (late, repeated, or from another peer): ignored.
    pub stale: u64,
    /// Realtime steps taken with the zero action because no action arrived in time.
    pub timeout_steps: u64,
}

impl std::fmt::Display for SimStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} steps in {} episodes; actions: {} refused, {} clipped, {} stale; {} steps with the zero action (no action in time)",
            self.steps, self.episodes, self.refused, self.clipped, self.stale, self.timeout_steps)
    }
}

/// The simulator's diagnostic status from its counters since the last report.
struct Diagnosis {
    name: String,
    mode: Mode,
    action_timeout: f64,
    refused: super::diagnostics::Delta,
    clipped: super::diagnostics::Delta,
    timeouts: super::diagnostics::Delta,
}

impl Diagnosis {
    /// `waiting`: how long the current lockstep observation has gone unanswered.
    fn report(&mut self, s: &SimStats, waiting: Duration) -> crate::msgs::DiagnosticArray {
        let mut r = super::diagnostics::Report::new("fql_sim: simulation", self.name.clone());
        let (refused, clipped, timeouts) = (self.refused.since_last(s.refused), self.clipped.since_last(s.clipped), self.timeouts.since_last(s.timeout_steps));
        r.error_if(timeouts > 0, || format!("action timeout: no action for {} s, {timeouts} steps with the zero action", self.action_timeout));
        let waiting = waiting.as_secs_f64();
        r.warn_if(self.mode == Mode::Lockstep && waiting > self.action_timeout, || format!("action timeout: the current observation has waited {waiting:.1} s for an action"));
        r.warn_if(refused > 0, || format!("{refused} actions refused (wrong size, NaN or inf)"));
        r.warn_if(clipped > 0, || format!("{clipped} actions clipped to the action bounds"));
        r.value("mode", self.mode.name());
        for (key, v) in [("steps", s.steps), ("episodes", s.episodes), ("refused", s.refused), ("clipped", s.clipped), ("stale", s.stale), ("timeout_steps", s.timeout_steps)] {
            r.value(key, v);
        }
        r.array()
    }
}

/// Why an action was not applied.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refused {
    #[error("action has {got} values, but {task} takes {expected}")]
    WrongSize { task: String, expected: usize, got: usize },
    #[error("action[{index}] is {value}, not a finite number")]
    NonFinite { index: usize, value: f64 },
    #[error("action answers an observation stamped {got:?}, not the current one")]
    Stale { got: Time },
    /// Not the sender's fault, but the step did not happen either.
    #[error("the simulation failed: {0}")]
    Simulation(String),
}

/// What the simulator stamps its states with.
#[derive(Debug, Clone)]
pub enum Stamps {
    /// Its own simulated time, the time `/clock` carries (`use_sim_time` in the simulator that publishes it).
    Simulated,
    /// The wall clock, or a `/clock` another simulator publishes.
    Clock(NodeClock),
}

/// The simulator's protocol, without DDS: the task, the episode and step counters, checks on actions, and
/// the messages that describe the state.
pub struct SimCore {
    task: GymTask,
    seed: u64,
    session: u64,
    episode: u64,
    current: Observation,
    last_stamp: Option<Time>,
    stamps: Stamps,
    /// Simulated nanoseconds per environment step.
    dt_nanos: u64,
    frames: BodyFrames,
    /// Each body's frame name, the world's `odom`, all under the prefix (the namespace's, `robot1/`).
    frame_names: Vec<String>,
    pub stats: SimStats,
    warned: HashSet<&'static str>,
}

impl SimCore {
    /// Starts episode 0, reset from `episode_seed(seed, 0)`; `session` tells this start from any other.
    /// Stamps from the wall clock, frames without a prefix.
    pub fn new(task: GymTask, seed: u64, session: u64) -> Result<SimCore> {
        SimCore::with_stamps(task, seed, session, Stamps::Clock(NodeClock::Wall), String::new())
    }

    pub fn with_stamps(task: GymTask, seed: u64, session: u64, stamps: Stamps, frame_prefix: String) -> Result<SimCore> {
        let frames = BodyFrames::new(task.data().model())?;
        let frame_names = frames.names().iter().enumerate().map(|(b, n)| format!("{frame_prefix}{}", if b == 0 { WORLD_FRAME } else { n })).collect();
        let dt_nanos = (task.spec().dt * 1e9).round() as u64;
        let mut core = SimCore {
            task, seed, session, episode: 0, current: Observation::default(), last_stamp: None, stamps, dt_nanos, frames, frame_names,
            stats: SimStats::default(), warned: HashSet::new(),
        };
        core.reset()?;
        Ok(core)
    }

    /// The time the simulator stamps with now (its simulated time, the wall clock, or another's `/clock`).
    pub fn now(&self) -> Time {
        match &self.stamps {
            Stamps::Simulated => self.sim_time(),
            Stamps::Clock(c) => c.now(),
        }
    }

    /// Simulated time since start-up: every step of every episode advances it by the task's `dt`.
    pub fn sim_time(&self) -> Time {
        Time::from_nanos(self.stats.steps * self.dt_nanos)
    }

    pub fn task(&self) -> &GymTask {
        &self.task
    }

    /// The observation waiting for an action.
    pub fn current(&self) -> &Observation {
        &self.current
    }

    /// A stamp later than every earlier one, so that each observation is told apart by its stamp alone (in
    /// simulated time, the first state of an episode is a nanosecond after the last state of the one before).
    fn stamp(&mut self) -> Time {
        let now = self.now();
        let stamp = self.last_stamp.map_or(now, |last| now.later_than(last));
        self.last_stamp = Some(stamp);
        stamp
    }

    fn observation(&mut self, obs: Vec<f64>, reward: f64, terminated: bool, truncated: bool, step: u32) -> Observation {
        Observation {
            header: Header::at(self.stamp()),
            observation: obs,
            reward,
            terminated,
            truncated,
            episode: self.episode,
            step,
            session: self.session,
        }
    }

    fn reset(&mut self) -> Result<()> {
        let obs = self.task.reset(episode_seed(self.seed, self.episode))?;
        self.current = self.observation(obs, 0.0, false, false, 0);
        Ok(())
    }

    /// Checks an action's size and values, clipping it into the task's bounds.
    pub fn check(&mut self, action: &[f64]) -> Result<Vec<f64>, Refused> {
        let spec = self.task.spec();
        if action.len() != spec.action_dim {
            let e = Refused::WrongSize { task: spec.name.clone(), expected: spec.action_dim, got: action.len() };
            self.stats.refused += 1;
            warn_once(&mut self.warned, "size", format_args!("refused an action: {e}"));
            return Err(e);
        }
        if let Some(index) = action.iter().position(|v| !v.is_finite()) {
            let e = Refused::NonFinite { index, value: action[index] };
            self.stats.refused += 1;
            warn_once(&mut self.warned, "finite", format_args!("refused an action: {e}"));
            return Err(e);
        }
        let clipped: Vec<f64> = action.iter().zip(spec.action_low.iter().zip(&spec.action_high)).map(|(&a, (&l, &h))| a.clamp(l, h)).collect();
        if clipped != action {
            self.stats.clipped += 1;
            warn_once(&mut self.warned, "bounds", format_args!("clipped an action outside the bounds: {action:?}"));
        }
        Ok(clipped)
    }

    /// Lockstep: applies `msg` if it answers the current observation, and returns what to publish.
    pub fn answer(&mut self, msg: &Action) -> Result<Vec<Observation>, Refused> {
        if msg.header.stamp != self.current.header.stamp {
            self.stats.stale += 1;
            return Err(Refused::Stale { got: msg.header.stamp });
        }
        let action = self.check(&msg.action)?;
        self.step(&action).map_err(|e| {
            tracing::error!("step failed: {e:#}");
            Refused::Simulation(format!("{e:#}"))
        })
    }

    /// One environment step with a checked action. Returns the observation it led to and, when the episode
    /// ended, the first observation of the next episode after it.
    pub fn step(&mut self, action: &[f64]) -> Result<Vec<Observation>> {
        let Step { obs, reward, terminated, truncated } = self.task.step(action)?;
        self.stats.steps += 1;
        let next_step = self.current.step + 1;
        let reached = self.observation(obs, reward, terminated, truncated, next_step);
        if !(terminated || truncated) {
            self.current = reached.clone();
            return Ok(vec![reached]);
        }
        self.stats.episodes += 1;
        self.episode += 1;
        self.reset()?;
        Ok(vec![reached, self.current.clone()])
    }

    /// The simulator's joints, stamped like the observation of the same state.
    pub fn joint_state(&self, stamp: Time) -> JointState {
        let r = self.task.joint_readings();
        JointState {
            header: Header::at(stamp),
            name: self.task.spec().joint_names.clone(),
            position: r.position,
            velocity: r.velocity,
            effort: r.effort,
        }
    }
}

impl SimCore {
    /// The floating base's odometry (none for planar robots): the pose in `odom`, the twist in the base body's
    /// frame, as REP 105 and `nav_msgs/Odometry` have them; stamped like the observation of the same state.
    pub fn odometry(&self, stamp: Time) -> Option<Odometry> {
        let b = self.task.base_state()?;
        let mut o = Odometry { header: Header { stamp, frame_id: self.frame_names[0].clone() }, child_frame_id: self.frame_names[self.task.base_body_index()?].clone(), ..Default::default() };
        o.pose.pose.position = vector(b.position);
        o.pose.pose.orientation = quaternion(b.orientation);
        o.twist.twist.linear = vector(b.linear_velocity);
        o.twist.twist.angular = vector(b.angular_velocity);
        Some(o)
    }

    /// Every body's pose in its parent's frame (the world is `odom`), stamped like the observation of the
    /// same state, as `/tf` carries it.
    pub fn transforms(&mut self, stamp: Time) -> Result<TFMessage> {
        let poses = self.frames.poses(self.task.qpos())?;
        let transforms = poses
            .iter()
            .map(|p| TransformStamped {
                header: Header { stamp, frame_id: self.frame_names[p.parent].clone() },
                child_frame_id: self.frame_names[p.body].clone(),
                transform: Transform { translation: vector(p.position), rotation: quaternion(p.orientation) },
            })
            .collect();
        Ok(TFMessage { transforms })
    }

    /// A command (actuator units, no stamp) as the action answering the current observation.
    pub fn command_as_action(&self, command: &Float64MultiArray) -> Action {
        Action { header: self.current.header.clone(), action: command.data.clone(), q: f64::NAN }
    }
}

/// The world's frame: REP 105's `odom`, the fixed frame a simulated robot's odometry is exact in.
pub const WORLD_FRAME: &str = "odom";

fn vector(a: [f64; 3]) -> crate::msgs::Vector3 {
    crate::msgs::Vector3 { x: a[0], y: a[1], z: a[2] }
}

/// MuJoCo's (w, x, y, z) as ROS's x, y, z, w.
fn quaternion([w, x, y, z]: [f64; 4]) -> crate::msgs::Quaternion {
    crate::msgs::Quaternion { x, y, z, w }
}

/// The frame prefix a namespace gives: `robot1/` for `/robot1`, `a/b/` for `/a/b`, none in the root.
pub fn namespace_frame_prefix(namespace: &str) -> String {
    let ns = namespace.trim_matches('/');
    if ns.is_empty() { String::new() } else { format!("{ns}/") }
}

/// `fql_sim`'s settings; each is also a ROS parameter of the node.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// A shipped task or a task file.
    pub task: TaskChoice,
    pub mode: Mode,
    pub seed: u64,
    /// Realtime steps per second (default: the task's control rate).
    pub rate_hz: Option<f64>,
    /// Realtime: seconds without an action before the zero action is applied.
    pub action_timeout: f64,
    /// Lockstep: seconds between re-publications of an unanswered observation.
    pub republish: f64,
    /// The node's name, namespace and remap rules (`--ros-args`, or `--namespace`).
    pub names: super::ros_args::NodeNames,
    /// Stop after this many environment steps (none: run until stopped).
    pub max_steps: Option<u64>,
    /// Record the joint states and observations published and the actions received, as MCAP.
    pub record: Option<std::path::PathBuf>,
    /// Take commands here as `std_msgs/msg/Float64MultiArray` (a forward command controller's `commands`)
    /// instead of actions on `/fql/action`: held in realtime; in lockstep each answers the current state.
    pub command_topic: Option<String>,
    /// Stamp from simulated time: its own when it publishes `/clock`, else the `/clock` it hears.
    pub use_sim_time: bool,
    /// Publish `/clock` (off: another simulator in the graph publishes it).
    pub publish_clock: bool,
    /// Publish `/tf`.
    pub publish_tf: bool,
    /// Put before every frame name (none: the namespace's, `robot1/` for `/robot1`).
    pub frame_prefix: Option<String>,
    /// A perturbation file: every episode perturbed as it says.
    pub perturb: Option<std::path::PathBuf>,
}

/// The simulator node's DDS endpoints and the names they are on.
struct SimPorts {
    topics: Topics,
    observation: ros2_client::Publisher<Observation>,
    joint_states: ros2_client::Publisher<JointState>,
    /// For a floating base only.
    odometry: Option<ros2_client::Publisher<Odometry>>,
    /// `/clock`, its name, and the last time sent (a re-sent state is not a new time).
    clock: Option<(ros2_client::Publisher<Clock>, String, std::cell::Cell<Option<Time>>)>,
    tf: Option<(ros2_client::Publisher<TFMessage>, String)>,
    diagnostics: ros2_client::Publisher<crate::msgs::DiagnosticArray>,
    action: ros2_client::Subscription<Action>,
    command: Option<ros2_client::Subscription<Float64MultiArray>>,
    command_topic: String,
}

impl SimPorts {
    fn open(node: &mut ros2_client::Node, opts: &SimOptions, topics: Topics, floating_base: bool) -> Result<SimPorts> {
        let command_topic = opts.names.resolve_given(opts.command_topic.as_deref())?;
        let clock = match opts.publish_clock {
            true => {
                let name = opts.names.resolve(super::clock::TOPIC)?;
                Some((dds::publisher_with_qos::<Clock>(node, &name, super::clock::publisher_qos())?, name, Default::default()))
            }
            false => None,
        };
        let tf = match opts.publish_tf {
            true => {
                let name = opts.names.resolve(TF_TOPIC)?;
                Some((dds::publisher_with_qos::<TFMessage>(node, &name, tf_qos())?, name))
            }
            false => None,
        };
        Ok(SimPorts {
            clock,
            tf,
            observation: dds::publisher::<Observation>(node, &topics.observation)?,
            joint_states: dds::publisher::<JointState>(node, &topics.joint_states)?,
            action: dds::subscription::<Action>(node, &topics.action)?,
            odometry: if floating_base { Some(dds::publisher::<Odometry>(node, &topics.odometry)?) } else { None },
            command: command_topic.as_deref().map(|t| dds::subscription::<Float64MultiArray>(node, t)).transpose()?,
            command_topic: command_topic.unwrap_or_default(),
            diagnostics: dds::publisher::<crate::msgs::DiagnosticArray>(node, &opts.names.resolve(super::diagnostics::TOPIC)?)?,
            topics,
        })
    }

    /// One state out: the clock (when it moved), the frames, odometry (a floating base), the joint state, then
    /// the observation, each recorded.
    fn publish(&self, core: &mut SimCore, obs: &Observation, recorder: &mut super::NodeRecorder) {
        if let Some((p, name, last)) = &self.clock {
            let clock = Clock { clock: core.sim_time() };
            if last.get() != Some(clock.clock) {
                last.set(Some(clock.clock));
                recorder.write(name, &clock, obs.header.stamp);
                if let Err(e) = p.publish(clock) {
                    tracing::debug!("clock not sent: {e:?}");
                }
            }
        }
        if let Some((p, name)) = &self.tf {
            match core.transforms(obs.header.stamp) {
                Ok(tf) => {
                    recorder.write(name, &tf, obs.header.stamp);
                    if let Err(e) = p.publish(tf) {
                        tracing::debug!("tf not sent: {e:?}");
                    }
                }
                Err(e) => tracing::warn!("no frames for this state: {e:#}"),
            }
        }
        if let (Some(p), Some(odom)) = (&self.odometry, core.odometry(obs.header.stamp)) {
            recorder.write(&self.topics.odometry, &odom, obs.header.stamp);
            if let Err(e) = p.publish(odom) {
                tracing::debug!("odometry not sent: {e:?}");
            }
        }
        let joints = core.joint_state(obs.header.stamp);
        recorder.write(&self.topics.joint_states, &joints, obs.header.stamp);
        if let Err(e) = self.joint_states.publish(joints) {
            tracing::debug!("joint_states not sent: {e:?}");
        }
        recorder.write(&self.topics.observation, obs, obs.header.stamp);
        if let Err(e) = self.observation.publish(obs.clone()) {
            tracing::warn!("observation not sent: {e:?}");
        }
    }
}

/// tf2's topic for frames that move.
pub const TF_TOPIC: &str = "/tf";

/// tf2's `/tf` QoS: reliable, volatile, keep last 100.
fn tf_qos() -> ros2_client::QosProfile {
    dds::ros_default_qos().history(ros2_client::qos::History::KeepLast { depth: 100 })
}

/// An action on `/fql/action` (`Ok`) or a command on the command topic (`Err`): one stream, since a command
/// is the action for the current state.
type ActionOrCommand = std::result::Result<Action, Float64MultiArray>;

/// What the simulator node keeps between messages.
struct Sim {
    opts: SimOptions,
    core: SimCore,
    recorder: super::NodeRecorder,
    diagnosis: Diagnosis,
    /// Lockstep: how often an unanswered observation is sent again; realtime: the step period.
    period: Duration,
    /// Realtime: the newest good action and when it came. Before the first one the zero action is applied,
    /// quietly until `action_timeout` has passed since start-up (the agent may still be starting).
    held: Option<(Vec<f64>, Instant)>,
    started: Instant,
    timed_out: bool,
    last_answer: Instant,
    decode_errors: u64,
}

/// The node's parameters: the settings it was started with, read-only.
fn sim_parameters(opts: &SimOptions, rate: f64) -> std::sync::Arc<super::parameters::NodeParameters> {
    use super::parameters::{Declared, NodeParameters};
    use ros2_client::ParameterValue as P;
    NodeParameters::new(&opts.names.fqn(), vec![
        Declared::fixed("env", P::String(opts.task.to_string()), "the task simulated (MuJoCo): a shipped task's name or a task file"),
        Declared::fixed("mode", P::String(opts.mode.name().into()), "lockstep: one step per answering action (training); realtime: steps at rate_hz holding the last action (serving)"),
        Declared::fixed("seed", P::Integer(opts.seed as i64), "seeds the episodes' resets as fql train does"),
        Declared::fixed("rate_hz", P::Double(rate), "realtime: environment steps per second (default: the task's control rate)"),
        Declared::fixed("action_timeout", P::Double(opts.action_timeout), "realtime: seconds without an action before the zero action is applied"),
        Declared::fixed("republish", P::Double(opts.republish), "lockstep: seconds between re-sends of an unanswered observation"),
        Declared::fixed("command_topic", P::String(opts.command_topic.clone().unwrap_or_default()), "where std_msgs/msg/Float64MultiArray commands (one per actuator, actuator units) are taken instead of /fql/action (empty: /fql/action)"),
        Declared::fixed("rate", P::Double(rate), "realtime: environment steps per second (the same as rate_hz; default: the task's control rate)"),
        Declared::fixed("namespace", P::String(opts.names.namespace.clone()), "the node's namespace (--namespace, or __ns:= in --ros-args)"),
        Declared::fixed("max_steps", P::Integer(opts.max_steps.unwrap_or(0) as i64), "environment steps to stop after (0: none, runs until stopped)"),
        Declared::fixed("record", super::parameters::path_value(&opts.record), "the MCAP file or rosbag2 directory the node records to (empty: none)"),
        Declared::fixed("use_sim_time", P::Boolean(opts.use_sim_time), "stamp from simulated time: its own when publishing /clock, else the /clock it hears"),
        Declared::fixed("publish_clock", P::Boolean(opts.publish_clock), "publish simulated time on /clock (false: another simulator in the graph does)"),
        Declared::fixed("publish_tf", P::Boolean(opts.publish_tf), "publish every body's pose in its parent's frame on /tf"),
        Declared::fixed("frame_prefix", P::String(opts.frame_prefix()), "put before every frame name on /tf and /odom (default: the namespace's, robot1/ for /robot1)"),
        Declared::fixed("perturb", super::parameters::path_value(&opts.perturb), "the perturbation file every episode is perturbed by (empty: none)"),
    ])
}

impl SimOptions {
    pub fn frame_prefix(&self) -> String {
        self.frame_prefix.clone().unwrap_or_else(|| namespace_frame_prefix(&self.names.namespace))
    }

    /// The realtime stepping rate (default: the task's control rate), after refusing settings that do not
    /// go together or are out of range.
    fn checked_rate(&self, control_rate: f64) -> Result<f64> {
        anyhow::ensure!(self.mode == Mode::Realtime || self.rate_hz.is_none(), "--rate sets a realtime simulator's stepping rate: a lockstep one steps once per answering action");
        let rate = self.rate_hz.unwrap_or(control_rate);
        anyhow::ensure!(rate.is_finite() && rate > 0.0, "--rate is steps per second, a positive number, not {rate}");
        anyhow::ensure!(self.action_timeout.is_finite() && self.action_timeout > 0.0, "--action-timeout is a positive number of seconds, not {}", self.action_timeout);
        anyhow::ensure!(self.republish.is_finite() && self.republish > 0.0, "--republish is a positive number of seconds, not {}", self.republish);
        Ok(rate)
    }
}

/// Runs the simulator node until `stop` resolves (or `max_steps`), then returns what happened.
pub async fn run(opts: SimOptions, stop: impl std::future::Future<Output = ()>) -> Result<SimStats> {
    let topics = Topics::resolved(&opts.names)?;
    let perturb = opts.perturb.as_deref().map(crate::envs::perturb::Perturbations::read).transpose().map_err(anyhow::Error::msg)?;
    if let Some(p) = &perturb {
        tracing::info!("perturbing every episode: {}", p.summary());
    }
    let task = opts.task.open(TaskOptions { perturb, ..TaskOptions::default() })?;
    let rate = opts.checked_rate(task.spec().control_rate_hz)?;
    let session = rand::random::<u64>();
    let recorder = super::NodeRecorder::open(opts.record.as_deref(), task.spec(), "fql_sim")?;
    let context = dds::context()?;
    let mut node = dds::named_node(&context, &opts.names, ros2_client::NodeOptions::new())?;
    let (stamps, follow_clock) = match (opts.use_sim_time, opts.publish_clock) {
        (true, true) => (Stamps::Simulated, None),
        (use_sim_time, _) => {
            let (clock, follow) = super::clock::node_clock(&mut node, &opts.names, use_sim_time)?;
            (Stamps::Clock(clock), follow.map(tokio::spawn))
        }
    };
    let core = SimCore::with_stamps(task, opts.seed, session, stamps, opts.frame_prefix())?;
    let parameter_services = tokio::spawn(sim_parameters(&opts, rate).serve(&mut node)?);
    let ports = SimPorts::open(&mut node, &opts, topics, core.task().base_body().is_some())?;
    tracing::info!(task = %opts.task, mode = opts.mode.name(), seed = opts.seed, session, rate, "fql_sim up: {} <- {}", ports.topics.observation, ports.topics.action);
    ros2_client::rosout!(node, ros2_client::ros2::LogLevel::Info, "fql_sim up: {} in {} mode", opts.task, opts.mode.name());
    if let Some(t) = &opts.command_topic {
        tracing::info!("commands as std_msgs/msg/Float64MultiArray on {t}, actuators {:?}", core.task().spec().actuator_names);
    }
    let mut sim = Sim::new(opts, core, recorder, rate)?;
    let first = sim.core.current().clone();
    ports.publish(&mut sim.core, &first, &mut sim.recorder);

    let mut ticker = tokio::time::interval(sim.period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut stop = std::pin::pin!(stop);
    let commands = match &ports.command {
        Some(sub) => sub.async_stream().map(|m| m.map(|(c, _)| Err(c))).boxed(),
        None => futures::stream::pending().boxed(),
    };
    // With a command topic, it alone drives the simulator (an agent also echoing its commands as actions on
    // /fql/action would apply each twice).
    let own_actions = match &ports.command {
        Some(_) => futures::stream::pending().boxed(),
        None => ports.action.async_stream().map(|m| m.map(|(a, _)| Ok(a))).boxed(),
    };
    let mut actions = futures::stream::select(own_actions, commands);
    let mut diagnostics_every = tokio::time::interval(super::diagnostics::PERIOD);
    let outcome: Result<()> = loop {
        if sim.opts.max_steps.is_some_and(|m| sim.core.stats.steps >= m) {
            break Ok(());
        }
        let handled = tokio::select! {
            _ = &mut stop => break Ok(()),
            msg = actions.next() => match msg {
                Some(msg) => {
                    sim.on_action(&ports, msg);
                    Ok(())
                }
                None => break Ok(()),
            },
            _ = diagnostics_every.tick() => {
                sim.on_diagnostics_tick(&ports);
                Ok(())
            },
            _ = ticker.tick() => sim.on_tick(&ports, &node),
        };
        if let Err(e) = handled {
            break Err(e);
        }
    };
    tracing::info!(decode_errors = sim.decode_errors, "fql_sim stopping: {}", sim.core.stats);
    sim.recorder.finish();
    drop(actions);
    // The endpoints and the services' readers and writers go before the node they belong to (dropped after
    // it, each would log an error that it could not be removed).
    drop(ports);
    super::stop_task(parameter_services).await;
    if let Some(f) = follow_clock {
        super::stop_task(f).await;
    }
    drop(node);
    outcome.map(|_| sim.core.stats)
}

impl Sim {
    fn new(opts: SimOptions, core: SimCore, recorder: super::NodeRecorder, rate: f64) -> Result<Sim> {
        let period = match opts.mode {
            Mode::Lockstep => Duration::from_secs_f64(opts.republish),
            Mode::Realtime => Duration::from_secs_f64(1.0 / rate),
        };
        let diagnosis = Diagnosis {
            name: opts.names.fqn(),
            mode: opts.mode,
            action_timeout: opts.action_timeout,
            refused: Default::default(),
            clipped: Default::default(),
            timeouts: Default::default(),
        };
        Ok(Sim { opts, core, recorder, diagnosis, period, held: None, started: Instant::now(), timed_out: false, last_answer: Instant::now(), decode_errors: 0 })
    }

    /// An action or command: in lockstep the step it answers (and the states it brings out), in realtime the
    /// action held from now on; a bad one is refused by the core and counted.
    fn on_action(&mut self, ports: &SimPorts, msg: ros2_client::ReadResult<ActionOrCommand>) {
        let action = match msg {
            Ok(Ok(action)) => {
                self.recorder.write(&ports.topics.action, &action, action.header.stamp);
                action
            }
            Ok(Err(command)) => {
                self.recorder.write(&ports.command_topic, &command, Time::now());
                self.core.command_as_action(&command)
            }
            Err(e) => {
                self.decode_errors += 1;
                if self.decode_errors == 1 {
                    tracing::warn!("an undecodable action or command: {e:?} (further ones are counted)");
                }
                return;
            }
        };
        match self.opts.mode {
            Mode::Lockstep => if let Ok(out) = self.core.answer(&action) {
                self.last_answer = Instant::now();
                for o in &out {
                    ports.publish(&mut self.core, o, &mut self.recorder);
                }
            },
            Mode::Realtime => if let Ok(a) = self.core.check(&action.action) {
                self.held = Some((a, Instant::now()));
            },
        }
    }

    fn on_diagnostics_tick(&mut self, ports: &SimPorts) {
        let mut report = self.diagnosis.report(&self.core.stats, self.last_answer.elapsed());
        report.header.stamp = self.core.now();
        self.recorder.write(super::diagnostics::TOPIC, &report, report.header.stamp);
        let _ = ports.diagnostics.publish(report);
    }

    /// The timer: lockstep re-sends an unanswered observation; realtime steps with the held action (the
    /// zero action once none has come for `action_timeout`, said once).
    fn on_tick(&mut self, ports: &SimPorts, node: &ros2_client::Node) -> Result<()> {
        if self.opts.mode == Mode::Lockstep {
            if self.last_answer.elapsed() >= self.period {
                let current = self.core.current().clone();
                ports.publish(&mut self.core, &current, &mut self.recorder);
            }
            return Ok(());
        }
        let dim = self.core.task().spec().action_dim;
        let since = self.held.as_ref().map_or(self.started, |(_, at)| *at).elapsed();
        let action = if since < Duration::from_secs_f64(self.opts.action_timeout) {
            if self.timed_out {
                tracing::info!("actions are arriving again");
                self.timed_out = false;
            }
            self.held.as_ref().map_or_else(|| vec![0.0; dim], |(a, _)| a.clone())
        } else {
            if !self.timed_out {
                tracing::warn!("no action for {:.3} s: applying the zero action", self.opts.action_timeout);
                ros2_client::rosout!(*node, ros2_client::ros2::LogLevel::Warn, "no action for {} s: zero action", self.opts.action_timeout);
                self.timed_out = true;
            }
            self.core.stats.timeout_steps += 1;
            vec![0.0; dim]
        };
        for o in &self.core.step(&action)? {
            ports.publish(&mut self.core, o, &mut self.recorder);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::TaskId;

    fn core() -> SimCore {
        SimCore::new(GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap(), 7, 42).unwrap()
    }

    fn answer_to(core: &SimCore, action: Vec<f64>) -> Action {
        Action { header: core.current().header.clone(), action, q: 0.0 }
    }

    #[test]
    fn lockstep_steps_once_per_answer_and_ignores_the_rest() {
        let mut c = core();
        let first = c.current().clone();
        assert_eq!((first.episode, first.step, first.session), (0, 0, 42));
        let out = c.answer(&answer_to(&c, vec![0.1, 0.2, 0.3])).unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].step, 1);
        assert!(out[0].header.stamp != first.header.stamp);
        // The same answer again, or an answer to an old observation, steps nothing.
        let again = Action { header: first.header.clone(), action: vec![0.0; 3], q: 0.0 };
        assert!(matches!(c.answer(&again), Err(Refused::Stale { .. })));
        assert_eq!((c.stats.steps, c.stats.stale), (1, 1));
    }

    #[test]
    fn bad_actions_are_refused_or_clipped_and_counted() {
        let mut c = core();
        assert!(matches!(c.answer(&answer_to(&c, vec![0.0; 2])), Err(Refused::WrongSize { expected: 3, got: 2, .. })));
        assert!(matches!(c.answer(&answer_to(&c, vec![0.0, f64::NAN, 0.0])), Err(Refused::NonFinite { index: 1, .. })));
        assert!(matches!(c.answer(&answer_to(&c, vec![0.0, 0.0, f64::INFINITY])), Err(Refused::NonFinite { index: 2, .. })));
        assert_eq!((c.stats.refused, c.stats.steps), (3, 0));
        // The observation still waits for a good answer.
        assert_eq!(c.current().step, 0);
        let mut twin = core();
        let out = c.answer(&answer_to(&c, vec![5.0, -5.0, 0.5])).unwrap();
        let clipped = twin.answer(&answer_to(&twin, vec![1.0, -1.0, 0.5])).unwrap();
        assert_eq!(out[0].observation, clipped[0].observation);
        assert_eq!(c.stats.clipped, 1);
    }

    #[test]
    fn simulated_time_is_steps_times_dt_and_stamps_stay_distinct() {
        let task = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
        let mut c = SimCore::with_stamps(task, 7, 42, Stamps::Simulated, "r1/".into()).unwrap();
        assert_eq!((c.current().header.stamp, c.sim_time()), (Time::default(), Time::default()));
        let dt = 8_000_000;
        loop {
            let out = c.answer(&answer_to(&c, vec![1.0, -1.0, 1.0])).unwrap();
            assert_eq!(c.sim_time(), Time::from_nanos(c.stats.steps * dt));
            assert_eq!(out[0].header.stamp, c.sim_time());
            if out.len() == 2 {
                // No time passes at a reset, but the next episode's first state has a stamp of its own.
                assert_eq!(out[1].header.stamp.as_nanos(), c.stats.steps * dt + 1);
                break;
            }
        }
        let tf = c.transforms(c.current().header.stamp).unwrap();
        let edges: Vec<(&str, &str)> = tf.transforms.iter().map(|t| (t.header.frame_id.as_str(), t.child_frame_id.as_str())).collect();
        assert_eq!(edges, [("r1/odom", "r1/torso"), ("r1/torso", "r1/thigh"), ("r1/thigh", "r1/leg"), ("r1/leg", "r1/foot")]);
        assert!(tf.transforms.iter().all(|t| t.header.stamp == c.current().header.stamp));
        // Hopper's torso slides and turns in the x-z plane: the pose in odom is its root joints'.
        let q = c.task().qpos().to_vec();
        let torso = tf.transforms[0].transform;
        assert!((torso.translation.x - q[0]).abs() < 1e-12 && (torso.translation.y).abs() < 1e-12);
        assert!((torso.rotation.w - (q[2] / 2.0).cos()).abs() < 1e-9 && (torso.rotation.y - (q[2] / 2.0).sin()).abs() < 1e-9);
    }

    #[test]
    fn a_floating_base_has_its_odometry_in_the_prefixed_frames() {
        let task = GymTask::new(TaskId::Ant, TaskOptions::default()).unwrap();
        let mut c = SimCore::with_stamps(task, 1, 2, Stamps::Clock(NodeClock::Wall), "robot1/".into()).unwrap();
        let stamp = c.current().header.stamp;
        let odom = c.odometry(stamp).unwrap();
        assert_eq!((odom.header.frame_id.as_str(), odom.child_frame_id.as_str()), ("robot1/odom", "robot1/torso"));
        let tf = c.transforms(stamp).unwrap();
        assert_eq!(tf.transforms.len(), 13);
        let base = &tf.transforms[0];
        assert_eq!((base.header.frame_id.as_str(), base.child_frame_id.as_str()), ("robot1/odom", "robot1/torso"));
        assert_eq!(base.transform.translation.z, odom.pose.pose.position.z);
        assert_eq!(base.transform.rotation, odom.pose.pose.orientation);
        assert_eq!(tf.transforms[3].child_frame_id, "robot1/body4", "an unnamed foot");
        assert_eq!(namespace_frame_prefix("/"), "");
        assert_eq!(namespace_frame_prefix("/a/b"), "a/b/");
        assert_eq!(SimCore::new(GymTask::new(TaskId::Ant, TaskOptions::default()).unwrap(), 1, 2).unwrap().odometry(stamp).unwrap().header.frame_id, "odom");
    }

    #[test]
    fn an_episode_end_is_followed_by_the_next_reset() {
        let mut c = core();
        let mut ended = None;
        for _ in 0..1000 {
            // Hopper falls within a few dozen steps of full torque on one joint.
            let out = c.answer(&answer_to(&c, vec![1.0, -1.0, 1.0])).unwrap();
            if out.len() == 2 {
                ended = Some(out);
                break;
            }
        }
        let out = ended.expect("an episode ended");
        assert!(out[0].terminated || out[0].truncated);
        assert_eq!((out[1].episode, out[1].step, out[1].reward), (1, 0, 0.0));
        assert!(!out[1].terminated && !out[1].truncated);
        // The next episode's reset is the one the in-process trainer makes for episode 1 of seed 7.
        let mut t = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
        assert_eq!(out[1].observation, t.reset(episode_seed(7, 1)).unwrap());
        assert_eq!(c.joint_state(out[1].header.stamp).position, t.qpos());
    }
}
