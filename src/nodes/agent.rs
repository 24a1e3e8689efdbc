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
use crate::msgs::{Action, DiagnosticArray, Float64MultiArray, GetActionRequest, GetActionResponse, Header, Observation, Time, TrainingStatus};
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

    fn with(learning: Learning<'e>, spec: TaskSpec) -> AgentCore<'e> {
        AgentCore { learning, spec, pending: Default::default(), joined: HashSet::new(), stats: AgentStats::default(), warned: HashSet::new() }
    }

    pub fn training(&self) -> Option<&Training<'e>> {
        match &self.learning {
            Learning::Train(r) => Some(r),
            Learning::Serve(_) => None,
        }
    }

    pub fn training_mut(&mut self) -> Option<&mut Training<'e>> {
        match &mut self.learning {
            Learning::Train(r) => Some(r),
            Learning::Serve(_) => None,
        }
    }

    fn agent(&mut self) -> &mut OnlineAgent {
        match &mut self.learning {
            Learning::Train(r) => &mut r.trainer.agent,
            Learning::Serve(a) => a,
        }
    }

    /// The environment steps the acting model has learned from.
    pub fn model_step(&self) -> u64 {
        match &self.learning {
            Learning::Train(r) => r.trainer.agent.env_steps,
            Learning::Serve(a) => a.env_steps,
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
        if !matches!(self.learning, Learning::Serve(_)) {
            return refuse(&mut self.stats, "the agent is training: get_action serves a trained policy (--mode serve)".into());
        }
        if let Err(e) = check_vector("observation", &request.observation, self.spec.obs_dim) {
            return refuse(&mut self.stats, e.to_string());
        }
        match self.agent().policy(&request.observation) {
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
                warn_once(&mut self.warned, "break", format_args!(
                    "the observation stream broke: answered session {} episode {} step {}, then got session {} episode {} step {}; dropping that transition",
                    p.session, p.episode, p.step, msg.session, msg.episode, msg.step));
                if let Some(run) = self.training_mut() {
                    run.trainer.abandon_episode(stream);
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
        let decision = match self.learning {
            Learning::Train(_) => self.agent().act(&msg.observation, true)?,
            Learning::Serve(_) => self.agent().policy(&msg.observation)?,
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

    /// The training status now (serving: the model's step); clears the list of finished episode returns.
    pub fn status(&mut self) -> TrainingStatus {
        let dropped = self.stats.dropped + self.stats.refused;
        let step = self.model_step();
        match self.training_mut() {
            Some(run) => run.status(dropped),
            None => TrainingStatus { header: Header { stamp: Time::now(), frame_id: String::new() }, step, dropped_transitions: dropped, ..Default::default() },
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
}

/// The agent's diagnostic status: its counters since the last report, the handling latency, the model.
struct Diagnosis {
    name: String,
    dt_ms: f64,
    refused: super::diagnostics::Delta,
    dropped: super::diagnostics::Delta,
    requests_refused: super::diagnostics::Delta,
    latencies: super::diagnostics::Latencies,
    /// Why the newest checkpoint (`--follow`) could not be served, until one can.
    model_error: Option<String>,
}

impl Diagnosis {
    fn report(&mut self, core: &AgentCore<'_>, mode: AgentMode) -> DiagnosticArray {
        use super::diagnostics::Report;
        let s = &core.stats;
        let mut r = Report::new("fql_agent: policy", self.name.clone());
        let (refused, dropped, bad_requests) =
            (self.refused.since_last(s.refused), self.dropped.since_last(s.dropped), self.requests_refused.since_last(s.requests_refused));
        r.warn_if(refused > 0, || format!("{refused} observations refused (wrong size, NaN or inf)"));
        r.warn_if(bad_requests > 0, || format!("{bad_requests} get_action requests refused"));
        r.warn_if(dropped > 0, || format!("{dropped} transitions dropped (the observation stream broke)"));
        let latency = self.latencies.take();
        if let Some((_, p99)) = latency {
            r.warn_if(p99 > self.dt_ms, || format!("latency p99 {p99:.2} ms exceeds the control period {:.2} ms", self.dt_ms));
        }
        if let Some(e) = &self.model_error {
            r.error_if(true, || format!("the newest checkpoint is not served: {e}"));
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
                                ("--move-aside", opts.move_aside)]
            .into_iter().filter(|(_, g)| *g).map(|(n, _)| n).collect();
        anyhow::ensure!(given.is_empty(), "{} configure training: a serving agent acts with its checkpoint as it is", given.join(", "));
    } else {
        anyhow::ensure!(opts.checkpoint.is_none(), "--checkpoint names what a serving agent acts with: to continue a training run, give --resume DIR");
    }
    // A serving agent given --algo serves only that learner's checkpoints.
    let mut rules = ModelRules { spec: spec.clone(), algo: if serving { opts.algo } else { None }, precision: opts.precision };
    let mut follow = None;
    let mut core = match opts.mode {
        AgentMode::Train => {
            let run = match &opts.resume {
                // The simulator's side of the episode is not ours to restore: the agent rejoins the stream.
                Some(dir) => {
                    let changes = Resume { steps: opts.steps, threads: opts.threads, checkpoint_every: opts.checkpoint_every, seed: opts.seed, offline: None };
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
            let model = rules.load(path)?;
            rules.algo = Some(model.algo);
            tracing::info!(algo = %model.algo, steps = model.agent.env_steps, "serving {}", model.generation.display());
            if opts.follow {
                follow = Some(Follow::new(path, &model.generation)?);
            }
            AgentCore::serves(model.agent, spec.clone())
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
    let parameter_services = tokio::spawn(NodeParameters::new("fql_agent", declared).serve(&mut node)?);
    let status_pub = dds::publisher::<TrainingStatus>(&mut node, &topics.status)?;
    let diagnostics_pub = dds::publisher::<DiagnosticArray>(&mut node, super::diagnostics::TOPIC)?;
    let command_pub = opts.command_topic.as_deref().map(|t| dds::publisher::<Float64MultiArray>(&mut node, t)).transpose()?;
    let server = if serving { Some(dds::server::<GetActionRequest, GetActionResponse>(&mut node, &topics.get_action, "fql_msgs", "GetAction")?) } else { None };
    // One observation subscription and one action publisher per simulator.
    let sims: Vec<Topics> = if opts.sims.is_empty() { vec![topics.clone()] } else { opts.sims.iter().map(|ns| Topics::new(ns)).collect::<Result<_, _>>()? };
    let mut obs_subs = Vec::new();
    let mut action_pubs = Vec::new();
    for t in &sims {
        obs_subs.push(dds::subscription::<Observation>(&mut node, &t.observation)?);
        action_pubs.push(dds::publisher::<Action>(&mut node, &t.action)?);
    }
    let spinner = tokio::spawn(node.spinner().context("ROS spinner")?.spin());
    for t in &sims {
        tracing::info!(task = %opts.task, mode = ?opts.mode, "fql_agent up: {} -> {}", t.observation, t.action);
    }
    if let Some(t) = &opts.command_topic {
        tracing::info!("commands as std_msgs/msg/Float64MultiArray on {t}, actuators {:?}", spec.actuator_names);
    }
    if serving {
        tracing::info!("get_action service on {}", topics.get_action);
    }
    ros2_client::rosout!(node, ros2_client::ros2::LogLevel::Info, "fql_agent up: {} ({:?})", opts.task, opts.mode);

    let mut observations = futures::stream::select_all(obs_subs.iter().enumerate().map(|(i, sub)| sub.async_stream().map(move |m| (i, m)).boxed()));
    let mut requests = match &server {
        Some(s) => s.receive_request_stream().boxed(),
        None => futures::stream::pending().boxed(),
    };
    let mut stop = std::pin::pin!(stop);
    let mut decode_errors = 0u64;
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
    };
    let run_dir = run_dir_of(&opts);
    let mut progress = crate::train::progress::Reporter::new(opts.steps);
    if !serving {
        progress = progress.with_file(run_dir.join(crate::train::progress::PROGRESS_FILE));
    }
    let outcome: Result<()> = loop {
        let done = opts.steps.is_some_and(|n| core.training().is_some_and(|r| r.trainer.agent.env_steps >= n));
        if done {
            break Ok(());
        }
        tokio::select! {
            _ = &mut stop => break Ok(()),
            msg = observations.next() => match msg {
                Some((stream, Ok((obs, _)))) => {
                    let received = Instant::now();
                    recorder.write(&sims[stream].observation, &obs, obs.header.stamp);
                    let before = core.training().map(|r| r.trainer.evaluations.len());
                    // Learning runs on this thread: in lockstep the simulator waits for the answer anyway.
                    match tokio::task::block_in_place(|| crate::on_compute_threads(|| core.on_observation_from(stream, &obs))) {
                        Ok(Some(answer)) => {
                            recorder.write(&sims[stream].action, &answer, answer.header.stamp);
                            if let Some(p) = &command_pub {
                                let command = Float64MultiArray::vector("actuators", answer.action.clone());
                                recorder.write(opts.command_topic.as_deref().unwrap_or_default(), &command, answer.header.stamp);
                                if let Err(e) = p.publish(command) {
                                    tracing::warn!("command not sent: {e:?}");
                                }
                            }
                            if let Err(e) = action_pubs[stream].publish(answer) {
                                tracing::warn!("action not sent: {e:?}");
                            }
                            diagnosis.latencies.add(received.elapsed());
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
                    let response = tokio::task::block_in_place(|| crate::on_compute_threads(|| core.get_action(&request)));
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
                Some(Ok(model)) => {
                    tracing::info!(algo = %model.algo, steps = model.agent.env_steps, "now serving {}", model.generation.display());
                    core.switch_model(model.agent)?;
                    diagnosis.model_error = None;
                }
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
            _ = diagnostics_every.tick() => {
                let report = diagnosis.report(&core, opts.mode);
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
    progress.finish();
    recorder.finish();
    let stats = core.stats.clone();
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
