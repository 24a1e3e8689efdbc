//! `fql_agent`: subscribes to `/fql/observation`, publishes `/fql/action` and `/fql/status`.
//!
//! `train` builds transitions from the observation stream and trains online through the same [`Run`] as
//! `fql train` (same config, same evaluation and checkpoints), so a lockstep run learns exactly like the
//! in-process trainer with the same seed. `serve` loads a checkpoint and only acts, without noise.
//!
//! A transition is made only from two observations of one simulator session and episode whose step indices
//! follow each other, answered by the action this agent sent; anything else (a restart, a lost or reordered
//! message) drops that transition, is logged once and counted.

use std::collections::HashSet;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use futures::StreamExt;

use super::dds::{self, Topics};
use crate::msgs::{Action, DiagnosticArray, Float64MultiArray, GetActionRequest, GetActionResponse, Header, JointState, Observation, Odometry, Time, TrainingStatus};
use super::lifecycle::{Lifecycle, LifecycleServices, Outcome, Request, State as LifecycleState, Transition};
use super::robot::{Commander, Newest, RobotInput};
use crate::envs::state::StateObserver;
use super::warn_once;
use crate::agent::Algo;
use crate::envs::{check_vector, GymTask, Step, Task, TaskId, TaskOptions, TaskSpec};
use crate::train::online_agent::{Decision, OnlineAgent};
use crate::train::run_dir::{Resume, RunInfo};
use crate::train::training::Training;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AgentMode {
    Train,
    Serve,
}

/// What became of the observations the agent was sent.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct AgentStats {
    pub observations: u64,
    pub transitions: u64,
    /// Observations refused: wrong size, NaN/inf.
    pub refused: u64,
    /// Transitions not made because the stream broke (restart, lost or reordered observations).
    pub dropped: u64,
    /// Observations seen again (a simulator re-publishing while it waits): answered again, learned once.
    pub repeats: u64,
    /// `/fql/get_action` requests answered, and those refused (wrong size, NaN/inf).
    pub requests: u64,
    pub requests_refused: u64,
    /// Models switched to while serving (`ros2 param set ... checkpoint`, `--follow`).
    pub model_switches: u64,
    /// Serving on a robot's state topics: the states and commands.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robot: Option<super::robot::RobotStats>,
}

impl std::fmt::Display for AgentStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} observations ({} refused, {} repeated), {} transitions ({} dropped)",
            self.observations, self.refused, self.repeats, self.transitions, self.dropped)?;
        if self.requests > 0 || self.requests_refused > 0 {
            write!(f, ", {} get_action requests ({} refused)", self.requests + self.requests_refused, self.requests_refused)?;
        }
        if self.model_switches > 0 {
            write!(f, ", {} model switches", self.model_switches)?;
        }
        if let Some(r) = &self.robot {
            write!(f, "; robot: {} joint states and {} odometry messages received, {} of them refused; {} commands, {} stale stops, {} safe commands",
                r.joint_states, r.odometry, r.states_refused, r.commands, r.stale_stops, r.safe_commands)?;
        }
        Ok(())
    }
}

/// The observation the agent last answered, and its answer.
struct Pending {
    session: u64,
    episode: u64,
    step: u32,
    obs: Vec<f64>,
    decision: Decision,
    answer: Action,
}

enum Learning<'e> {
    Train(Box<Training<'e>>),
    Serve(OnlineAgent),
    /// A managed node before configuration or after cleanup: no model, nothing to act with.
    Unloaded,
}

/// The agent's protocol, without DDS.
pub struct AgentCore<'e> {
    learning: Learning<'e>,
    spec: TaskSpec,
    /// The last answered observation of each stream (simulator).
    pending: std::collections::HashMap<usize, Pending>,
    /// Streams seen so far: the first observation of one may join an episode midway.
    joined: HashSet<usize>,
    pub stats: AgentStats,
    warned: HashSet<&'static str>,
}

impl<'e> AgentCore<'e> {
    pub fn trains(training: Training<'e>, spec: TaskSpec) -> AgentCore<'e> {
        Self::with(Learning::Train(Box::new(training)), spec)
    }

    pub fn serves(agent: OnlineAgent, spec: TaskSpec) -> AgentCore<'e> {
        Self::with(Learning::Serve(agent), spec)
    }

    /// A serving agent without a model yet (a managed node, unconfigured).
    pub fn unloaded(spec: TaskSpec) -> AgentCore<'e> {
        Self::with(Learning::Unloaded, spec)
    }

    /// Serving: acts with `agent` from now on (configure).
    pub fn load(&mut self, agent: OnlineAgent) {
        self.learning = Learning::Serve(agent);
        self.pending.clear();
    }

    /// Serving: drops the model (cleanup, shutdown).
    pub fn unload(&mut self) {
        self.learning = Learning::Unloaded;
        self.pending.clear();
    }

    pub fn loaded(&self) -> bool {
        !matches!(self.learning, Learning::Unloaded)
    }

    fn with(learning: Learning<'e>, spec: TaskSpec) -> AgentCore<'e> {
        AgentCore { learning, spec, pending: Default::default(), joined: HashSet::new(), stats: AgentStats::default(), warned: HashSet::new() }
    }

    pub fn training(&self) -> Option<&Training<'e>> {
        match &self.learning {
            Learning::Train(r) => Some(r),
            Learning::Serve(_) | Learning::Unloaded => None,
        }
    }

    pub fn training_mut(&mut self) -> Option<&mut Training<'e>> {
        match &mut self.learning {
            Learning::Train(r) => Some(r),
            Learning::Serve(_) | Learning::Unloaded => None,
        }
    }

    /// The environment steps the acting model has learned from.
    pub fn model_step(&self) -> u64 {
        match &self.learning {
            Learning::Train(r) => r.trainer.agent.env_steps,
            Learning::Serve(a) => a.env_steps,
            Learning::Unloaded => 0,
        }
    }

    /// Serving: acts with `agent` from the next observation on (a pending answer stays as it was sent).
    pub fn switch_model(&mut self, agent: OnlineAgent) -> Result<()> {
        match &mut self.learning {
            Learning::Serve(a) => {
                *a = agent;
                self.stats.model_switches += 1;
                Ok(())
            }
            Learning::Train(_) => anyhow::bail!("a training agent learns its own model; only a serving one switches"),
            Learning::Unloaded => anyhow::bail!("the agent is not configured: configure loads the checkpoint parameter's model"),
        }
    }

    /// `/fql/get_action`: the serving policy's action for one observation, the same the topic path gives for
    /// it; a malformed request gets `success = false` and the reason.
    pub fn get_action(&mut self, request: &GetActionRequest) -> GetActionResponse {
        let model_step = self.model_step();
        let refuse = |stats: &mut AgentStats, message: String| {
            stats.requests_refused += 1;
            GetActionResponse { success: false, message, action: Vec::new(), q: f64::NAN, model_step }
        };
        let agent = match &mut self.learning {
            Learning::Serve(a) => a,
            Learning::Train(_) => return refuse(&mut self.stats, "the agent is training: get_action serves a trained policy (--mode serve)".into()),
            Learning::Unloaded => return refuse(&mut self.stats, "the agent is not configured: no model is loaded".into()),
        };
        if let Err(e) = check_vector("observation", &request.observation, self.spec.obs_dim) {
            return refuse(&mut self.stats, e.to_string());
        }
        match agent.policy(&request.observation) {
            Ok(d) => {
                self.stats.requests += 1;
                GetActionResponse { success: true, message: String::new(), action: d.env_action, q: d.q.map_or(f64::NAN, f64::from), model_step }
            }
            Err(e) => refuse(&mut self.stats, format!("the policy failed: {e}")),
        }
    }

    /// Takes one observation; returns the action to publish (none after an episode's last observation, or for
    /// a refused one).
    pub fn on_observation(&mut self, msg: &Observation) -> Result<Option<Action>> {
        self.on_observation_from(0, msg)
    }

    /// [`AgentCore::on_observation`] for one of several simulators (`stream`), each with its own episodes.
    pub fn on_observation_from(&mut self, stream: usize, msg: &Observation) -> Result<Option<Action>> {
        self.stats.observations += 1;
        let first_of_stream = self.joined.insert(stream);
        if let Err(e) = check_vector("observation", &msg.observation, self.spec.obs_dim) {
            self.stats.refused += 1;
            warn_once(&mut self.warned, "obs", format_args!("refused an observation: {e}"));
            return Ok(None);
        }
        if !msg.reward.is_finite() {
            self.stats.refused += 1;
            warn_once(&mut self.warned, "reward", format_args!("refused an observation with reward {}", msg.reward));
            return Ok(None);
        }
        let pending = self.pending.remove(&stream);
        if let Some(p) = &pending {
            if (p.session, p.episode, p.step) == (msg.session, msg.episode, msg.step) {
                // The simulator is still waiting for this answer (it re-publishes): send the same one again.
                self.stats.repeats += 1;
                let answer = p.answer.clone();
                self.pending.extend(pending.map(|p| (stream, p)));
                return Ok(Some(answer));
            }
        }
        let follows = pending.as_ref().is_some_and(|p| (p.session, p.episode, p.step.checked_add(1)) == (msg.session, msg.episode, Some(msg.step)));
        match (&pending, follows) {
            (Some(p), true) => {
                let step = Step { obs: msg.observation.clone(), reward: msg.reward, terminated: msg.terminated, truncated: msg.truncated };
                self.stats.transitions += 1;
                if let Learning::Train(run) = &mut self.learning {
                    run.step_from(stream, &p.obs, &p.decision, &step)?;
                    if run.checkpoint_due() {
                        run.checkpoint(None)?;
                    }
                }
            }
            (Some(p), false) => {
                self.stats.dropped += 1;
                // Only a learner loses something by a gap; a server just answers the newest observation (a
                // real-time simulator outpacing a loaded machine skips steps by design).
                if let Some(run) = self.training_mut() {
                    run.trainer.abandon_episode(stream);
                    warn_once(&mut self.warned, "break", format_args!(
                        "the observation stream broke: answered session {} episode {} step {}, then got session {} episode {} step {}; dropping that transition",
                        p.session, p.episode, p.step, msg.session, msg.episode, msg.step));
                }
            }
            (None, _) if msg.step != 0 && !first_of_stream => {
                // After an episode's end the next observation must be a reset (step 0).
                self.stats.dropped += 1;
                warn_once(&mut self.warned, "midway", format_args!("joined an episode midway (step {}): no transition until the next one", msg.step));
            }
            (None, _) => {}
        }
        if msg.terminated || msg.truncated {
            return Ok(None);
        }
        let decision = match &mut self.learning {
            Learning::Train(r) => r.trainer.agent.act(&msg.observation, true)?,
            Learning::Serve(a) => a.policy(&msg.observation)?,
            Learning::Unloaded => return Ok(None),
        };
        let answer = Action {
            header: Header { stamp: msg.header.stamp, frame_id: msg.header.frame_id.clone() },
            action: decision.env_action.clone(),
            q: decision.q.map_or(f64::NAN, f64::from),
        };
        let p = Pending { session: msg.session, episode: msg.episode, step: msg.step, obs: msg.observation.clone(), decision, answer: answer.clone() };
        self.pending.insert(stream, p);
        Ok(Some(answer))
    }

    /// The served policy's decision for an observation rebuilt from a robot's state (none without a model).
    pub fn act_on_state(&mut self, observation: &[f64]) -> Result<Option<crate::train::online_agent::Decision>> {
        match &mut self.learning {
            Learning::Serve(a) => Ok(Some(a.policy(observation)?)),
            Learning::Train(_) | Learning::Unloaded => Ok(None),
        }
    }

    /// A `get_action` request the node does not answer with a policy now, and why.
    pub fn refuse_request(&mut self, message: String) -> GetActionResponse {
        self.stats.requests_refused += 1;
        GetActionResponse { success: false, message, action: Vec::new(), q: f64::NAN, model_step: self.model_step() }
    }

    /// The training status now (serving: the model's step); clears the list of finished episode returns.
    pub fn status(&mut self) -> TrainingStatus {
        let dropped = self.stats.dropped + self.stats.refused;
        let step = self.model_step();
        match self.training_mut() {
            Some(run) => run.status(dropped),
            None => TrainingStatus { header: Header::at(Time::now()), step, dropped_transitions: dropped, ..Default::default() },
        }
    }
}

/// `fql_agent`'s settings; each is also a ROS parameter of the node.
#[derive(Debug, Clone)]
pub struct AgentOptions {
    pub task: TaskId,
    pub mode: AgentMode,
    /// Train: the learner (none: FQL); serve: the only learner served (none: the checkpoint's).
    pub algo: Option<Algo>,
    /// Serve: the checkpoint to act with.
    pub checkpoint: Option<PathBuf>,
    /// Train: the run directory (as `fql train --out` writes it); one that holds a run is refused unless
    /// `move_aside`.
    pub out: PathBuf,
    /// Train: rename a run already in `out` to `OUT.old-N` and start anew there.
    pub move_aside: bool,
    /// Train: the run's seed (none: 0, or a resumed run's own).
    pub seed: Option<u64>,
    pub config: Option<PathBuf>,
    pub overrides: Vec<String>,
    /// The matrix products' precision (train: instead of `[common] precision`; serve: instead of the
    /// checkpoint's).
    pub precision: Option<crate::agent::matmul::PrecisionSetting>,
    pub namespace: String,
    /// Train: stop after this many environment steps (none: until stopped).
    pub steps: Option<u64>,
    /// Train: the compute threads recorded in `run.json` (none: 1, or a resumed run's own).
    pub threads: Option<usize>,
    /// Train: continue the run in this directory from its latest checkpoint.
    pub resume: Option<PathBuf>,
    /// Train, with `resume`: from this older generation instead.
    pub from_generation: Option<String>,
    /// Train: checkpoint every this many steps besides every evaluation.
    pub checkpoint_every: Option<u64>,
    /// Namespaces of the simulators to learn from or serve (none: the agent's own namespace).
    pub sims: Vec<String>,
    /// Train: telemetry to Rerun.
    pub rerun: Option<crate::telemetry::viewer::RerunTarget>,
    /// Record the observations received and the actions and statuses published, as MCAP.
    pub record: Option<PathBuf>,
    /// Serve: also publish each action as `std_msgs/msg/Float64MultiArray` here (a ros2_control
    /// `forward_command_controller`'s `commands` topic).
    pub command_topic: Option<String>,
    /// Serve: switch to each new checkpoint generation the training run in `checkpoint` saves.
    pub follow: bool,
    /// Serve: build observations from this `sensor_msgs/msg/JointState` topic (a robot stack's
    /// `/joint_states`) instead of waiting for `fql_msgs/msg/Observation`s.
    pub joint_states: Option<String>,
    /// Serve, with `joint_states`: the floating base's `nav_msgs/msg/Odometry` (Ant-v4).
    pub odometry: Option<String>,
    /// With `joint_states`: commands per second on a timer (none: the task's control rate); 0: one per joint
    /// state received.
    pub control_rate: Option<f64>,
    /// With `joint_states`: seconds after which a state is too old to act on (none: three control periods).
    pub state_timeout: Option<f64>,
    /// Serve: `managed` starts unconfigured and waits for the lifecycle services; `auto` configures and
    /// activates itself.
    pub lifecycle: LifecycleMode,
    /// Serve: what deactivation and a stale state send on the command topic (none: zero).
    pub safe_command: Option<super::robot::SafeCommand>,
}

/// Whether the node waits to be driven through ROS 2's lifecycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LifecycleMode {
    /// Configures and activates itself at start-up (the lifecycle services still answer).
    Auto,
    /// Starts unconfigured: configure loads the checkpoint, activate starts commanding.
    Managed,
}

/// The agent's diagnostic status: its counters since the last report, the handling latency, the model.
struct Diagnosis {
    name: String,
    dt_ms: f64,
    refused: super::diagnostics::Delta,
    dropped: super::diagnostics::Delta,
    requests_refused: super::diagnostics::Delta,
    latencies: super::diagnostics::Latencies,
    /// Why the newest checkpoint (`--follow`) could not be served, or configure failed, until one can.
    model_error: Option<String>,
    states_refused: super::diagnostics::Delta,
    stale_stops: super::diagnostics::Delta,
}

impl Diagnosis {
    fn report(&mut self, core: &AgentCore<'_>, mode: AgentMode, robot: Option<&RobotLoop>, lifecycle: Option<LifecycleState>) -> DiagnosticArray {
        use super::diagnostics::Report;
        let s = &core.stats;
        let mut r = Report::new("fql_agent: policy", self.name.clone());
        let (refused, dropped, bad_requests) =
            (self.refused.since_last(s.refused), self.dropped.since_last(s.dropped), self.requests_refused.since_last(s.requests_refused));
        r.warn_if(refused > 0, || format!("{refused} observations refused (wrong size, NaN or inf)"));
        r.warn_if(bad_requests > 0, || format!("{bad_requests} get_action requests refused"));
        r.warn_if(dropped > 0 && mode == AgentMode::Train, || format!("{dropped} transitions dropped (the observation stream broke)"));
        let latency = self.latencies.take();
        if let Some((_, p99)) = latency {
            r.warn_if(p99 > self.dt_ms, || format!("latency p99 {p99:.2} ms exceeds the control period {:.2} ms", self.dt_ms));
        }
        if let Some(e) = &self.model_error {
            r.error_if(true, || format!("the newest checkpoint is not served: {e}"));
        }
        if let Some(robot) = robot {
            let st = &robot.input.stats;
            let (refused, stops) = (self.states_refused.since_last(st.states_refused), self.stale_stops.since_last(st.stale_stops));
            r.warn_if(refused > 0, || format!("{refused} state messages refused: {}", robot.input.last_refusal.as_deref().unwrap_or("")));
            r.warn_if(robot.stale && lifecycle == Some(LifecycleState::Active), || format!("stale state: nothing newer than {:.3} s, commanding stopped (safe command sent)", robot.timeout().as_secs_f64()));
            r.warn_if(stops > 0 && !robot.stale, || format!("the state went stale {stops} times (safe command sent each time)"));
            for (key, v) in [("joint_states", st.joint_states), ("odometry", st.odometry), ("states_refused", st.states_refused), ("commands", st.commands),
                             ("stale_stops", st.stale_stops), ("safe_commands", st.safe_commands)] {
                r.value(key, v);
            }
        }
        if let Some(state) = lifecycle {
            r.value("lifecycle_state", state.label());
        }
        r.value("mode", format!("{mode:?}").to_lowercase());
        r.value("model_step", core.model_step());
        let fmt = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.3}"));
        r.value("latency_p50_ms", fmt(latency.map(|l| l.0)));
        r.value("latency_p99_ms", fmt(latency.map(|l| l.1)));
        for (key, v) in [("observations", s.observations), ("refused", s.refused), ("transitions", s.transitions), ("dropped", s.dropped),
                         ("repeats", s.repeats), ("requests", s.requests), ("requests_refused", s.requests_refused), ("model_switches", s.model_switches)] {
            r.value(key, v);
        }
        r.array()
    }
}

/// The robot-state side of a serving agent: its newest state, its commands, and their pace.
struct RobotLoop {
    input: RobotInput,
    /// The newest state has gone stale and commanding has stopped, until a fresh one comes.
    stale: bool,
    timeout: Duration,
    period: Duration,
    /// `--control-rate 0`: one command per joint state; the timer only watches for a stale state.
    event_driven: bool,
    /// Event-driven without `--state-timeout`: the timeout follows the states' own pace.
    pace: Option<super::robot::Pace>,
    /// When the newest state was answered (event-driven: acting takes time the stack is not to blame for).
    answered_at: Option<Instant>,
}

/// What goes out on the command topic.
enum RobotOut {
    Command { action: Vec<f64>, q: f64, stamp: Time, received: Instant },
    Safe(Vec<f64>),
}

impl RobotLoop {
    /// The state timeout now: `--state-timeout`, three control periods, or the states' own pace.
    fn timeout(&self) -> Duration {
        self.pace.as_ref().map_or(self.timeout, |p| p.timeout())
    }

    /// A joint state was taken (event-driven: it sets the pace).
    fn arrived(&mut self, at: Instant) {
        if let Some(p) = &mut self.pace {
            p.arrived(at);
        }
    }

    /// The command for the newest state, or the safe command once if it is stale (nothing while waiting for
    /// a first state, or without a model).
    fn act(&mut self, core: &mut AgentCore<'_>, commander: &mut Commander, now: Instant) -> Result<Option<RobotOut>> {
        match self.input.newest(now, self.timeout()) {
            Newest::Fresh { observation, received, stamp } => {
                let Some(d) = core.act_on_state(&observation)? else { return Ok(None) };
                if self.stale {
                    tracing::info!("the state is fresh again: commanding");
                    self.stale = false;
                }
                commander.command(&d.env_action);
                self.input.stats.commands += 1;
                self.answered_at = Some(Instant::now());
                Ok(Some(RobotOut::Command { action: d.env_action, q: d.q.map_or(f64::NAN, f64::from), stamp, received }))
            }
            Newest::Stale(age) => Ok(self.stop_stale(commander, age)),
            Newest::Waiting => Ok(None),
        }
    }

    /// Event-driven: the safe command once if no state has come for the timeout since the newest was
    /// answered (its age, less the time its answer took).
    fn check_stale(&mut self, commander: &mut Commander, now: Instant) -> Option<RobotOut> {
        let age = self.input.age(now)?;
        let since_answer = self.answered_at.map_or(age, |at| age.min(now.saturating_duration_since(at)));
        (since_answer > self.timeout()).then(|| self.stop_stale(commander, age)).flatten()
    }

    fn stop_stale(&mut self, commander: &mut Commander, age: Duration) -> Option<RobotOut> {
        if self.stale {
            return None;
        }
        self.stale = true;
        let safe = commander.stop()?;
        self.input.stats.stale_stops += 1;
        self.input.stats.safe_commands += 1;
        tracing::warn!("stale state: nothing new for {:.3} s (timeout {:.3} s); commanding stopped with the safe command", age.as_secs_f64(), self.timeout().as_secs_f64());
        Some(RobotOut::Safe(safe))
    }
}

/// Where an agent's answers go: the command topic (if any) and the action topic of the simulator it answers.
struct Outputs<'a> {
    command: Option<&'a ros2_client::Publisher<Float64MultiArray>>,
    command_topic: &'a str,
    action: &'a ros2_client::Publisher<Action>,
    action_topic: &'a str,
}

impl Outputs<'_> {
    /// What the robot loop decided: the command (or the safe one), as a command and as an action.
    fn send(&self, out: &RobotOut, recorder: &mut super::NodeRecorder, latencies: &mut super::diagnostics::Latencies) {
        // A safe command answers no observation: it is stamped when sent, and carries no Q.
        let (stamp, data, q, received) = match out {
            RobotOut::Command { action, q, stamp, received } => (*stamp, action, *q, Some(*received)),
            RobotOut::Safe(data) => (Time::now(), data, f64::NAN, None),
        };
        self.publish(Action { header: Header::at(stamp), action: data.clone(), q }, received, recorder, latencies);
    }

    /// One action out: as a `Float64MultiArray` command where there is a command topic, and on the action
    /// topic, each recorded; `received` (when the observation it answers arrived) is counted in the latencies.
    fn publish(&self, action: Action, received: Option<Instant>, recorder: &mut super::NodeRecorder, latencies: &mut super::diagnostics::Latencies) {
        let stamp = action.header.stamp;
        if let Some(p) = self.command {
            let command = Float64MultiArray::vector("actuators", action.action.clone());
            recorder.write(self.command_topic, &command, stamp);
            if let Err(e) = p.publish(command) {
                tracing::warn!("command not sent: {e:?}");
            }
        }
        recorder.write(self.action_topic, &action, stamp);
        if let Err(e) = self.action.publish(action) {
            tracing::warn!("action not sent: {e:?}");
        }
        if let Some(received) = received {
            latencies.add(received.elapsed());
        }
    }
}

/// A model loaded beside the serving one (`ros2 param set`, `--follow`), or why it could not be.
type Loaded = std::result::Result<super::model::Model, (PathBuf, String)>;

/// The run directory a training agent writes: the one it resumes, else `out`.
fn run_dir_of(opts: &AgentOptions) -> PathBuf {
    opts.resume.clone().unwrap_or_else(|| opts.out.clone())
}

/// Runs the agent node until `stop` resolves (or `steps` are learned); a training run checkpoints on the way
/// out.
pub async fn run(opts: AgentOptions, stop: impl std::future::Future<Output = ()>) -> Result<AgentStats> {
    use super::model::{Follow, ModelRules};
    let topics = Topics::new(&opts.namespace)?;
    // The evaluation task also tells the sizes and bounds; serving never evaluates.
    let mut eval_env = GymTask::new(opts.task, TaskOptions::default())?;
    let spec = eval_env.spec().clone();
    let serving = opts.mode == AgentMode::Serve;
    anyhow::ensure!(serving || opts.command_topic.is_none(), "--command-topic commands a robot with a trained policy: use it with --mode serve");
    anyhow::ensure!(serving || !opts.follow, "--follow switches a serving agent to new checkpoints: use it with --mode serve");
    if serving {
        // What only training reads is refused, not dropped.
        let given: Vec<&str> = [("--steps", opts.steps.is_some()), ("--resume", opts.resume.is_some()), ("--seed", opts.seed.is_some()),
                                ("--config", opts.config.is_some()), ("--set", !opts.overrides.is_empty()), ("--checkpoint-every", opts.checkpoint_every.is_some()),
                                ("--move-aside", opts.move_aside), ("--from-generation", opts.from_generation.is_some())]
            .into_iter().filter(|(_, g)| *g).map(|(n, _)| n).collect();
        anyhow::ensure!(given.is_empty(), "{} configure training: a serving agent acts with its checkpoint as it is", given.join(", "));
    } else {
        anyhow::ensure!(opts.checkpoint.is_none(), "--checkpoint names what a serving agent acts with: to continue a training run, give --resume DIR");
    }
    let robot_mode = opts.joint_states.is_some();
    anyhow::ensure!(serving || !robot_mode, "--joint-states feeds a serving agent a robot's state: use it with --mode serve");
    anyhow::ensure!(serving || opts.lifecycle == LifecycleMode::Auto, "--lifecycle managed is for a serving agent (--mode serve); a training one runs as started");
    anyhow::ensure!(serving || opts.safe_command.is_none(), "--safe-command is what a serving agent sends when it stops commanding: use it with --mode serve");
    anyhow::ensure!(robot_mode || (opts.odometry.is_none() && opts.control_rate.is_none() && opts.state_timeout.is_none()),
        "--odometry, --control-rate and --state-timeout go with --joint-states (acting on a robot's own state topics)");
    let robot = if robot_mode {
        let observer = StateObserver::new(&eval_env).with_context(|| format!("--joint-states cannot serve {}", opts.task))?;
        anyhow::ensure!(!observer.floating_base() || opts.odometry.is_some(), "{} has a floating base: its observation needs --odometry TOPIC (nav_msgs/msg/Odometry) beside --joint-states", opts.task);
        anyhow::ensure!(observer.floating_base() || opts.odometry.is_none(), "{}'s root is joints (in /joint_states): it takes no --odometry", opts.task);
        let rate = opts.control_rate.unwrap_or(spec.control_rate_hz);
        anyhow::ensure!(rate.is_finite() && rate >= 0.0, "--control-rate is commands per second (0: one per joint state), not {rate}");
        let period = Duration::from_secs_f64(1.0 / if rate > 0.0 { rate } else { spec.control_rate_hz });
        let timeout = match opts.state_timeout {
            Some(t) => {
                anyhow::ensure!(t.is_finite() && t > 0.0, "--state-timeout is a positive number of seconds, not {t}");
                Duration::from_secs_f64(t)
            }
            None => 3 * period,
        };
        let pace = (rate == 0.0 && opts.state_timeout.is_none()).then(|| super::robot::Pace::new(timeout));
        Some(RobotLoop { input: RobotInput::new(observer), stale: false, timeout, period, event_driven: rate == 0.0, pace, answered_at: None })
    } else {
        None
    };
    let mut robot = robot;
    anyhow::ensure!(robot.is_none() || opts.sims.len() <= 1, "--joint-states serves one robot: --sims names several simulators");
    // What goes out on the command topic, on either input path: commands, and the safe command.
    let mut commander = Commander::new(opts.safe_command.unwrap_or(super::robot::SafeCommand::Zero), spec.action_dim);
    // A serving agent given --algo serves only that learner's checkpoints.
    let mut rules = ModelRules { spec: spec.clone(), algo: if serving { opts.algo } else { None }, precision: opts.precision };
    let mut follow = None;
    let mut core = match opts.mode {
        AgentMode::Train => {
            let run = match &opts.resume {
                // The simulator's side of the episode is not ours to restore: the agent rejoins the stream.
                Some(dir) => {
                    // The same command that started the run resumes it: what it gives again must be the run's own.
                    let given = crate::train::config_file::GivenAgain {
                        task: Some(opts.task), algo: opts.algo, file: opts.config.as_deref(), overrides: &opts.overrides, precision: opts.precision,
                    };
                    crate::train::config_file::check_given_again(dir, &given)?;
                    let changes = Resume { steps: opts.steps, threads: opts.threads, checkpoint_every: opts.checkpoint_every, seed: opts.seed, offline: None, from_generation: opts.from_generation.clone() };
                    Training::resume(dir, &spec, &mut eval_env, &changes)?.0
                }
                None => {
                    if opts.move_aside {
                        crate::train::run_dir::move_aside(&opts.out)?;
                    }
                    let mut config = crate::train::config_file::run_config(opts.task, opts.algo.unwrap_or(Algo::Fql), opts.config.as_deref(), &opts.overrides)?;
                    if let Some(p) = opts.precision {
                        config.common.precision = p;
                    }
                    let info = RunInfo {
                        checkpoint_every: opts.checkpoint_every,
                        ..RunInfo::new(opts.algo.unwrap_or(Algo::Fql), &opts.task.to_string(), opts.seed.unwrap_or(0), opts.steps.unwrap_or(0), opts.threads.unwrap_or(1))
                    };
                    Training::create(&info, &config, &spec, &mut eval_env, &opts.out)?
                }
            };
            let mut run = run;
            if let Some(target) = &opts.rerun {
                run.attach_viewer(crate::telemetry::viewer::Viewer::start(target, "fql_agent")?);
            }
            AgentCore::trains(run, spec.clone())
        }
        AgentMode::Serve => {
            anyhow::ensure!(opts.rerun.is_none(), "--rerun shows training: a serving agent has nothing to show");
            let path = opts.checkpoint.as_ref().context("serve mode needs --checkpoint DIR")?;
            match opts.lifecycle {
                LifecycleMode::Auto => {
                    let model = rules.load(path)?;
                    rules.algo = Some(model.algo);
                    tracing::info!(algo = %model.algo, steps = model.agent.env_steps, "serving {}", model.generation.display());
                    if opts.follow {
                        follow = Some(Follow::new(path, &model.generation)?);
                    }
                    AgentCore::serves(model.agent, spec.clone())
                }
                LifecycleMode::Managed => AgentCore::unloaded(spec.clone()),
            }
        }
    };

    let mut recorder = super::NodeRecorder::open(opts.record.as_deref(), &spec, "fql_agent")?;
    let context = dds::context()?;
    use ros2_client::ParameterValue as P;
    use super::parameters::{Declared, NodeParameters};
    let mut declared = vec![
        Declared::fixed("env", P::String(opts.task.to_string()), "the Gymnasium v4 task the policy acts in"),
        Declared::fixed("mode", P::String(format!("{:?}", opts.mode).to_lowercase()), "train: learns online from the simulators; serve: acts with a checkpoint, without noise or learning"),
        Declared::fixed("algo", P::String(rules.algo.or(core.training().map(|r| r.trainer.info.algo)).unwrap_or(Algo::Fql).to_string()), "the learner: fql, td3, sac or ddpg"),
        Declared::fixed("seed", P::Integer(core.training().map_or(opts.seed.unwrap_or(0), |r| r.trainer.info.seed) as i64), "train: the run's seed"),
        Declared::fixed("out", P::String(run_dir_of(&opts).display().to_string()), "train: the run directory (logs, checkpoints)"),
        Declared::fixed("sims", P::StringArray(opts.sims.clone()), "the namespaces of the simulators learned from or served (empty: the node's own)"),
        Declared::fixed("actuator_names", P::StringArray(spec.actuator_names.clone()), "the model's actuators, in the order of every action and command"),
        Declared::fixed("command_topic", P::String(opts.command_topic.clone().unwrap_or_default()), "serve: where each action also goes as std_msgs/msg/Float64MultiArray (empty: nowhere)"),
        Declared::fixed("follow", P::Boolean(opts.follow), "serve: switch to each new checkpoint the run under checkpoint saves"),
        Declared::fixed("joint_states", P::String(opts.joint_states.clone().unwrap_or_default()), "serve: the sensor_msgs/msg/JointState topic observations are built from (empty: fql_msgs/msg/Observation on /fql/observation)"),
        Declared::fixed("odometry", P::String(opts.odometry.clone().unwrap_or_default()), "serve: the floating base's nav_msgs/msg/Odometry topic (pose in odom, twist in the base frame)"),
        Declared::fixed("control_rate", P::Double(robot.as_ref().map_or(0.0, |r| if r.event_driven { 0.0 } else { 1.0 / r.period.as_secs_f64() })), "serve with joint_states: commands per second on a timer (0: one per joint state)"),
        Declared::fixed("state_timeout", P::Double(robot.as_ref().filter(|r| r.pace.is_none()).map_or(0.0, |r| r.timeout.as_secs_f64())), "serve with joint_states: seconds after which the state is too old to act on (commanding stops with the safe command); 0 with control_rate 0 and none given: three of the intervals the states come at"),
        Declared::fixed("lifecycle", P::String(format!("{:?}", opts.lifecycle).to_lowercase()), "auto: configures and activates itself; managed: starts unconfigured, driven by the lifecycle services"),
        Declared::fixed("safe_command", P::String(format!("{:?}", opts.safe_command.unwrap_or(super::robot::SafeCommand::Zero)).to_lowercase()), "what deactivation and a stale state send on the command topic: zero (zero effort) or hold (the last command)"),
    ];
    let checkpoint_param = P::String(opts.checkpoint.as_ref().map(|p| p.display().to_string()).unwrap_or_default());
    // Serving: `checkpoint` may be set to another checkpoint, which is loaded and checked before the set is
    // accepted (a refusal says why, and the old model serves on); the main loop swaps it in.
    let (loaded_tx, mut loaded_rx) = tokio::sync::mpsc::unbounded_channel::<Loaded>();
    if serving {
        let (rules, tx) = (rules.clone(), loaded_tx.clone());
        declared.push(Declared {
            name: "checkpoint",
            value: checkpoint_param,
            description: "the checkpoint served (a run directory, its checkpoint/, or one step-N/); set it to switch: the new one is loaded and checked first, and a refusal keeps the current model",
            check: Some(Box::new(move |value: &P| {
                let P::String(path) = value else { return Err("checkpoint is a path (a string)".into()) };
                // Loaded and checked here, so that a refusal is the answer to the set; the main loop swaps it in.
                let model = rules.load(std::path::Path::new(path)).map_err(|e| format!("refused, the current model serves on: {e:#}"))?;
                tx.send(Ok(model)).map_err(|_| "the agent is stopping".to_string())
            })),
        });
    } else {
        declared.push(Declared::fixed("checkpoint", checkpoint_param, "serve: the checkpoint served (empty in training)"));
    }
    let mut node = dds::node(&context, &opts.namespace, "fql_agent", ros2_client::NodeOptions::new())?;
    let parameters = NodeParameters::new("fql_agent", declared);
    let parameter_services = tokio::spawn(parameters.clone().serve(&mut node)?);
    // Serving nodes are managed nodes; an `auto` one walks itself to active.
    let lifecycle_services = if serving { Some(LifecycleServices::new(&mut node)?) } else { None };
    let mut lifecycle = Lifecycle::new();
    if let (Some(services), LifecycleMode::Auto) = (&lifecycle_services, opts.lifecycle) {
        for t in [Transition::Configure, Transition::Activate] {
            services.publish(lifecycle.begin(t));
            services.publish(lifecycle.finish(t, &Outcome::Success));
        }
    }
    let mut active = !serving || lifecycle.state() == LifecycleState::Active;
    let joint_sub = opts.joint_states.as_deref().map(|t| dds::subscription::<JointState>(&mut node, t)).transpose()?;
    let odom_sub = opts.odometry.as_deref().map(|t| dds::subscription::<Odometry>(&mut node, t)).transpose()?;
    let status_pub = dds::publisher::<TrainingStatus>(&mut node, &topics.status)?;
    let diagnostics_pub = dds::publisher::<DiagnosticArray>(&mut node, super::diagnostics::TOPIC)?;
    let command_pub = opts.command_topic.as_deref().map(|t| dds::publisher::<Float64MultiArray>(&mut node, t)).transpose()?;
    let server = if serving { Some(dds::server::<GetActionRequest, GetActionResponse>(&mut node, &topics.get_action, "fql_msgs", "GetAction")?) } else { None };
    // One observation subscription and one action publisher per simulator.
    let sims: Vec<Topics> = if opts.sims.is_empty() { vec![topics.clone()] } else { opts.sims.iter().map(|ns| Topics::new(ns)).collect::<Result<_, _>>()? };
    let mut obs_subs = Vec::new();
    let mut action_pubs = Vec::new();
    for t in &sims {
        // On a robot's own state topics, fql_msgs observations are not acted on (two sources would fight).
        if !robot_mode {
            obs_subs.push(dds::subscription::<Observation>(&mut node, &t.observation)?);
        }
        action_pubs.push(dds::publisher::<Action>(&mut node, &t.action)?);
    }
    let spinner = tokio::spawn(node.spinner().context("ROS spinner")?.spin());
    for t in &sims {
        let from = opts.joint_states.as_deref().unwrap_or(&t.observation);
        tracing::info!(task = %opts.task, mode = ?opts.mode, "fql_agent up: {from} -> {}", t.action);
    }
    if let Some(t) = &opts.command_topic {
        tracing::info!("commands as std_msgs/msg/Float64MultiArray on {t}, actuators {:?}", spec.actuator_names);
    }
    if serving {
        tracing::info!("get_action service on {}", topics.get_action);
    }
    if let (Some(t), Some(r)) = (&opts.joint_states, &robot) {
        let pace = if r.event_driven { "one command per joint state".to_string() } else { format!("commands at {:.1} Hz", 1.0 / r.period.as_secs_f64()) };
        let stale = match &r.pace {
            Some(_) => format!("a state is stale after three of the intervals the states come at (at least {:.3} s; {:.3} s until the pace is known)", r.timeout.as_secs_f64(), super::robot::Pace::FIRST.max(r.timeout).as_secs_f64()),
            None => format!("states older than {:.3} s are not acted on", r.timeout.as_secs_f64()),
        };
        tracing::info!("observations from {t}{}; {pace}; {stale}", opts.odometry.as_ref().map(|o| format!(" and {o}")).unwrap_or_default());
    }
    if opts.lifecycle == LifecycleMode::Managed {
        tracing::info!("unconfigured: configure loads {}, activate starts commanding", opts.checkpoint.as_ref().map_or(String::new(), |p| p.display().to_string()));
    }
    ros2_client::rosout!(node, ros2_client::ros2::LogLevel::Info, "fql_agent up: {} ({:?})", opts.task, opts.mode);

    // Never ends when there are no subscriptions (on a robot's state topics): stopping is `stop`'s to say.
    let mut observations = futures::stream::select_all(obs_subs.iter().enumerate().map(|(i, sub)| sub.async_stream().map(move |m| (i, m)).boxed()))
        .chain(futures::stream::pending());
    let mut requests = match &server {
        Some(s) => s.receive_request_stream().boxed(),
        None => futures::stream::pending().boxed(),
    };
    let mut joint_states = match &joint_sub {
        Some(s) => s.async_stream().boxed(),
        None => futures::stream::pending().boxed(),
    };
    let mut odometry = match &odom_sub {
        Some(s) => s.async_stream().boxed(),
        None => futures::stream::pending().boxed(),
    };
    let mut lifecycle_requests = match &lifecycle_services {
        Some(l) => l.requests().boxed(),
        None => futures::stream::pending().boxed(),
    };
    let mut control_every = tokio::time::interval(robot.as_ref().map_or(Duration::from_secs(1), |r| r.period));
    control_every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let command_topic = opts.command_topic.clone().unwrap_or_default();
    let out = Outputs { command: command_pub.as_ref(), command_topic: &command_topic, action: &action_pubs[0], action_topic: &sims[0].action };
    let mut stop = std::pin::pin!(stop);
    let mut decode_errors = 0u64;
    let mut refusals = super::robot::Refusals::new(Duration::from_secs(10));
    let mut last_status = Instant::now();
    let mut status_every = tokio::time::interval(Duration::from_secs(1));
    let mut diagnostics_every = tokio::time::interval(super::diagnostics::PERIOD);
    let mut follow_every = tokio::time::interval(Duration::from_secs(1));
    let mut diagnosis = Diagnosis {
        name: format!("{}/fql_agent", dds::normalise_namespace(&opts.namespace)?),
        dt_ms: spec.dt * 1e3,
        refused: Default::default(),
        dropped: Default::default(),
        requests_refused: Default::default(),
        latencies: Default::default(),
        model_error: None,
        states_refused: Default::default(),
        stale_stops: Default::default(),
    };
    let run_dir = run_dir_of(&opts);
    // The run's own length: `--steps` for a new run, the resumed run's (or a longer one `--steps` gave), none
    // for a run without one (it trains until stopped).
    let budget = core.training().map(|r| r.trainer.info.steps).filter(|&n| n > 0);
    let mut progress = crate::train::progress::Reporter::new(budget);
    if !serving {
        progress = progress.with_file(run_dir.join(crate::train::progress::PROGRESS_FILE));
    }
    let outcome: Result<()> = loop {
        let done = budget.is_some_and(|n| core.training().is_some_and(|r| r.trainer.agent.env_steps >= n));
        if done {
            break Ok(());
        }
        tokio::select! {
            _ = &mut stop => break Ok(()),
            msg = observations.next() => match msg {
                Some((stream, Ok((obs, _)))) => {
                    let received = Instant::now();
                    recorder.write(&sims[stream].observation, &obs, obs.header.stamp);
                    if !active {
                        continue;
                    }
                    let before = core.training().map(|r| r.trainer.evaluations.len());
                    // Learning runs on this thread: in lockstep the simulator waits for the answer anyway.
                    match tokio::task::block_in_place(|| crate::on_compute_threads(|| core.on_observation_from(stream, &obs))) {
                        Ok(Some(answer)) => {
                            commander.command(&answer.action);
                            let to_stream = Outputs { action: &action_pubs[stream], action_topic: &sims[stream].action, ..out };
                            to_stream.publish(answer, Some(received), &mut recorder, &mut diagnosis.latencies);
                        }
                        Ok(None) => {}
                        Err(e) => break Err(e),
                    }
                    if let Some(run) = core.training() {
                        progress.update(&run.trainer.progress);
                    }
                    // A finished evaluation (the progress display has logged it) goes out at once.
                    if core.training().map(|r| r.trainer.evaluations.len()) != before {
                        let status = core.status();
                        recorder.write(&topics.status, &status, status.header.stamp);
                        let _ = status_pub.publish(status);
                        last_status = Instant::now();
                    }
                }
                Some((stream, Err(e))) => {
                    decode_errors += 1;
                    if decode_errors == 1 {
                        tracing::warn!("an undecodable message on {}: {e:?} (further ones are counted)", sims[stream].observation);
                    }
                }
                None => break Ok(()),
            },
            request = requests.next() => match (request, &server) {
                (Some(Ok((id, request))), Some(server)) => {
                    let response = if active {
                        tokio::task::block_in_place(|| crate::on_compute_threads(|| core.get_action(&request)))
                    } else {
                        core.refuse_request(format!("the node is {}: it acts only when active", lifecycle.state().label()))
                    };
                    if let Err(e) = server.send_response(id, response) {
                        tracing::warn!("get_action response not sent: {e:?}");
                    }
                }
                (Some(Err(e)), _) => {
                    // An undecodable request has no id to answer to; it is counted and logged once.
                    core.stats.requests_refused += 1;
                    warn_once(&mut core.warned, "request", format_args!("an undecodable get_action request: {e:?}"));
                }
                _ => {}
            },
            loaded = loaded_rx.recv() => match loaded {
                Some(Ok(model)) if core.loaded() => {
                    tracing::info!(algo = %model.algo, steps = model.agent.env_steps, "now serving {}", model.generation.display());
                    core.switch_model(model.agent)?;
                    diagnosis.model_error = None;
                }
                Some(Ok(model)) => tracing::info!("{} checked; configure will load it", model.generation.display()),
                Some(Err((generation, e))) => {
                    tracing::error!("cannot serve {}: {e}; the current model serves on", generation.display());
                    diagnosis.model_error = Some(format!("{}: {e}", generation.display()));
                }
                None => {}
            },
            _ = follow_every.tick(), if follow.is_some() => {
                let f = follow.as_mut().expect("guarded");
                if let Some(generation) = f.newer() {
                    // Loaded beside the serving model; requests are answered by the old one meanwhile.
                    f.settle(generation.clone());
                    let (rules, tx) = (rules.clone(), loaded_tx.clone());
                    tokio::task::spawn_blocking(move || {
                        let _ = tx.send(rules.load(&generation).map_err(|e| (generation, format!("{e:#}"))));
                    });
                }
            },
            msg = joint_states.next() => match (msg, robot.as_mut()) {
                (Some(Ok((js, _))), Some(r)) => {
                    let now = Instant::now();
                    recorder.write(opts.joint_states.as_deref().unwrap_or_default(), &js, js.header.stamp);
                    let taken = r.input.on_joint_state(&js, now);
                    if taken.is_ok() {
                        r.arrived(now);
                    }
                    match taken {
                        Err(e) => if let Some(line) = refusals.note(opts.joint_states.as_deref().unwrap_or_default(), &e) {
                            tracing::warn!("{line}");
                        },
                        Ok(()) if r.event_driven && active => {
                            if let Some(o) = tokio::task::block_in_place(|| crate::on_compute_threads(|| r.act(&mut core, &mut commander, now)))? {
                                out.send(&o, &mut recorder, &mut diagnosis.latencies);
                            }
                        }
                        Ok(()) => {}
                    }
                }
                (Some(Err(e)), _) => {
                    decode_errors += 1;
                    warn_once(&mut core.warned, "joint_state_decode", format_args!("an undecodable joint state: {e:?}"));
                }
                _ => {}
            },
            msg = odometry.next() => match (msg, robot.as_mut()) {
                (Some(Ok((odom, _))), Some(r)) => {
                    recorder.write(opts.odometry.as_deref().unwrap_or_default(), &odom, odom.header.stamp);
                    if let Err(e) = r.input.on_odometry(&odom, Instant::now()) {
                        if let Some(line) = refusals.note(opts.odometry.as_deref().unwrap_or_default(), &e) {
                            tracing::warn!("{line}");
                        }
                    }
                }
                (Some(Err(e)), _) => {
                    decode_errors += 1;
                    warn_once(&mut core.warned, "odometry_decode", format_args!("an undecodable odometry message: {e:?}"));
                }
                _ => {}
            },
            _ = control_every.tick(), if robot.is_some() && active => {
                let r = robot.as_mut().expect("guarded");
                let now = Instant::now();
                let o = if r.event_driven { r.check_stale(&mut commander, now) } else { tokio::task::block_in_place(|| crate::on_compute_threads(|| r.act(&mut core, &mut commander, now)))? };
                if let Some(o) = o {
                    out.send(&o, &mut recorder, &mut diagnosis.latencies);
                }
            },
            request = lifecycle_requests.next() => if let (Some(request), Some(services)) = (request, &lifecycle_services) {
                let (id, asked) = match request {
                    Request::ChangeState(id, asked) => (id, asked),
                    other => {
                        services.answer(&other, &lifecycle);
                        continue;
                    }
                };
                let transition = match lifecycle.resolve(&asked) {
                    Ok(t) => t,
                    Err(why) => {
                        tracing::warn!("lifecycle: refused: {why}");
                        services.answer_change(id, false);
                        continue;
                    }
                };
                services.publish(lifecycle.begin(transition));
                let outcome = match transition {
                    Transition::Configure => {
                        let path = match parameters.get("checkpoint") {
                            Some(ros2_client::ParameterValue::String(p)) if !p.is_empty() => Ok(PathBuf::from(p)),
                            _ => Err(anyhow::anyhow!("no checkpoint to load: give --checkpoint or set the checkpoint parameter")),
                        };
                        // A configure after cleanup is a fresh start: only --algo restricts the learner.
                        let fresh = ModelRules { algo: opts.algo, ..rules.clone() };
                        match path.and_then(|p| tokio::task::block_in_place(|| fresh.load(&p)).map(|m| (p, m))) {
                            Ok((path, model)) => {
                                tracing::info!(algo = %model.algo, steps = model.agent.env_steps, "configured: {} loaded", model.generation.display());
                                follow = if opts.follow { Some(Follow::new(&path, &model.generation)?) } else { None };
                                rules.algo = Some(model.algo);
                                core.load(model.agent);
                                diagnosis.model_error = None;
                                Outcome::Success
                            }
                            Err(e) => {
                                let why = format!("{e:#}");
                                tracing::error!("configure failed, the node stays unconfigured: {why}");
                                diagnosis.model_error = Some(format!("configure failed: {why}"));
                                Outcome::Failure(why)
                            }
                        }
                    }
                    Transition::Activate => {
                        active = true;
                        Outcome::Success
                    }
                    Transition::Deactivate | Transition::ActiveShutdown => {
                        active = false;
                        out.send(&RobotOut::Safe(commander.safe_now()), &mut recorder, &mut diagnosis.latencies);
                        if let Some(r) = robot.as_mut() {
                            r.input.stats.safe_commands += 1;
                        }
                        if transition == Transition::ActiveShutdown {
                            core.unload();
                            follow = None;
                        }
                        Outcome::Success
                    }
                    Transition::Cleanup | Transition::InactiveShutdown | Transition::UnconfiguredShutdown => {
                        core.unload();
                        follow = None;
                        Outcome::Success
                    }
                };
                let event = lifecycle.finish(transition, &outcome);
                tracing::info!("lifecycle: {} -> {}", event.start_state.label, event.goal_state.label);
                services.publish(event);
                services.answer_change(id, outcome == Outcome::Success);
            },
            _ = diagnostics_every.tick() => {
                if let Some(line) = refusals.summary(Instant::now()) {
                    tracing::warn!("{line}");
                }
                let report = diagnosis.report(&core, opts.mode, robot.as_ref(), serving.then(|| lifecycle.state()));
                recorder.write(super::diagnostics::TOPIC, &report, report.header.stamp);
                let _ = diagnostics_pub.publish(report);
            },
            _ = status_every.tick() => if last_status.elapsed() >= Duration::from_secs(1) {
                let status = core.status();
                recorder.write(&topics.status, &status, status.header.stamp);
                let _ = status_pub.publish(status);
                last_status = Instant::now();
            },
        }
    };
    drop(observations);
    drop(requests);
    drop(joint_states);
    drop(odometry);
    drop(lifecycle_requests);
    progress.finish();
    recorder.finish();
    let mut stats = core.stats.clone();
    stats.robot = robot.as_ref().map(|r| r.input.stats.clone());
    tracing::info!(decode_errors, "fql_agent stopping: {stats}");
    if let Some(run) = core.training_mut() {
        let path = tokio::task::block_in_place(|| run.checkpoint(None))?;
        tracing::info!("checkpoint {}", path.display());
    }
    drop(obs_subs);
    drop(action_pubs);
    drop(status_pub);
    drop(diagnostics_pub);
    drop(command_pub);
    drop(server);
    drop(joint_sub);
    drop(odom_sub);
    drop(lifecycle_services);
    // The services' readers and writers go before the node they belong to (dropped after it, each would log
    // an error that it could not be removed).
    parameter_services.abort();
    let _ = parameter_services.await;
    // Dropping the node stops its spinner.
    drop(node);
    let _ = tokio::time::timeout(Duration::from_secs(2), spinner).await;
    outcome.map(|_| stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::config::Config;
    use crate::nodes::sim::SimCore;

    fn spec() -> TaskSpec {
        GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap().spec().clone()
    }

    fn run_config() -> Config {
        let mut c = crate::test_support::tiny_config(32);
        c.common.learning_starts = 50;
        c.common.eval_every = 1_000_000;
        c.common.buffer_size = 1000;
        c
    }

    fn info() -> RunInfo {
        RunInfo::new(Algo::Fql, "Hopper-v4", 3, 0, 1)
    }

    #[test]
    fn a_clean_stream_makes_one_transition_per_step_and_repeats_answer_the_same() {
        let dir = tempfile::tempdir().unwrap();
        let mut eval_env = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
        let run = Training::create(&info(), &run_config(), &spec(), &mut eval_env, dir.path()).unwrap();
        let mut agent = AgentCore::trains(run, spec());
        let mut sim = SimCore::new(GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap(), 3, 1).unwrap();
        let mut obs = vec![sim.current().clone()];
        for _ in 0..120 {
            let mut answer = None;
            for o in &obs {
                answer = agent.on_observation(o).unwrap().or(answer);
            }
            // A re-published observation gets the same answer and no transition.
            let last = obs.last().unwrap().clone();
            let again = agent.on_observation(&last).unwrap().unwrap();
            let first = answer.as_ref().unwrap();
            assert_eq!((&again.header, &again.action), (&first.header, &first.action));
            obs = sim.answer(&answer.unwrap()).unwrap();
        }
        for o in &obs {
            agent.on_observation(o).unwrap();
        }
        assert_eq!(agent.stats.transitions, 120);
        assert_eq!(agent.stats.repeats, 120);
        assert_eq!((agent.stats.dropped, agent.stats.refused), (0, 0));
        assert_eq!(agent.training().unwrap().trainer.agent.env_steps, 120);
        assert_eq!(agent.training().unwrap().trainer.agent.buffer.len(), 120);
        // The status counts what happened; finished episodes are reported once.
        let status = agent.status();
        assert_eq!((status.step, status.dropped_transitions), (120, 0));
        assert_eq!(status.episode as usize, status.episode_returns.len());
        assert!(!status.episode_returns.is_empty());
        assert!(agent.status().episode_returns.is_empty());
    }

    #[test]
    fn breaks_and_bad_observations_make_no_transition() {
        let dir = tempfile::tempdir().unwrap();
        let mut eval_env = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
        let run = Training::create(&info(), &run_config(), &spec(), &mut eval_env, dir.path()).unwrap();
        let mut agent = AgentCore::trains(run, spec());
        let mut sim = SimCore::new(GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap(), 3, 1).unwrap();
        let a0 = agent.on_observation(&sim.current().clone()).unwrap().unwrap();
        let o1 = sim.answer(&a0).unwrap().remove(0);
        // Wrong size and NaN: refused, no answer.
        let mut short = o1.clone();
        short.observation.pop();
        assert_eq!(agent.on_observation(&short).unwrap(), None);
        let mut nan = o1.clone();
        nan.observation[3] = f64::NAN;
        assert_eq!(agent.on_observation(&nan).unwrap(), None);
        let mut bad_reward = o1.clone();
        bad_reward.reward = f64::INFINITY;
        assert_eq!(agent.on_observation(&bad_reward).unwrap(), None);
        assert_eq!(agent.stats.refused, 3);
        // The good one still makes its transition.
        let a1 = agent.on_observation(&o1).unwrap().unwrap();
        assert_eq!(agent.stats.transitions, 1);
        // A skipped step (a lost message) and a restarted simulator (new session) drop a transition each.
        let o2 = sim.answer(&a1).unwrap().remove(0);
        let a2 = agent.on_observation(&o2).unwrap().unwrap();
        let o3 = sim.answer(&a2).unwrap().remove(0);
        let mut o4 = o3.clone();
        o4.step += 1;
        assert!(agent.on_observation(&o4).unwrap().is_some());
        assert_eq!(agent.stats.dropped, 1);
        let restarted = SimCore::new(GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap(), 3, 2).unwrap();
        let mut o5 = restarted.current().clone();
        o5.step = o4.step + 1;
        o5.episode = o4.episode;
        assert!(agent.on_observation(&o5).unwrap().is_some());
        assert_eq!(agent.stats.dropped, 2);
        assert_eq!(agent.stats.transitions, 2);
        assert_eq!(agent.training().unwrap().trainer.agent.buffer.len(), 2);
    }

    #[test]
    fn serving_acts_without_noise_and_learns_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let mut eval_env = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
        let mut run = Training::create(&info(), &run_config(), &spec(), &mut eval_env, dir.path()).unwrap();
        let ckpt = run.checkpoint(None).unwrap();
        drop(run);
        let (a, _, _) = crate::train::checkpoint::restore_agent(&ckpt, &spec()).unwrap();
        let (b, _, _) = crate::train::checkpoint::restore_agent(&ckpt, &spec()).unwrap();
        let (mut a, mut b) = (AgentCore::serves(a, spec()), AgentCore::serves(b, spec()));
        let sim = SimCore::new(GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap(), 3, 1).unwrap();
        let o = sim.current().clone();
        let x = a.on_observation(&o).unwrap().unwrap();
        // Same checkpoint, same observation: the same action (no exploration noise, no warm-up randomness).
        let mut o2 = o.clone();
        o2.session = 99;
        assert_eq!(x.action, b.on_observation(&o2).unwrap().unwrap().action);
        assert!(x.q.is_finite());
        assert!(a.training().is_none());
    }
}
