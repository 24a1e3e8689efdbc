//! The agent node over DDS: its endpoints ([`Ports`]), its state between messages ([`Agent`]), and one loop
//! that waits for the next message or timer and hands it to the [`Agent`] method named for it.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use futures::StreamExt;
use ros2_client::{Node, ParameterValue};

use super::diagnosis::Diagnosis;
use super::options::{AgentOptions, LifecycleMode};
use super::outputs::Outputs;
use super::protocol::{AgentCore, AgentStats};
use super::robot_loop::{RobotLoop, RobotOut};
use super::{parameters, Loaded};
use crate::envs::{Task, TaskSpec};
use crate::msgs::{Action, DiagnosticArray, Float64MultiArray, GetActionRequest, GetActionResponse, GetActionUnsureResponse, JointState, Observation, Odometry, TrainingStatus, Unsure};
use crate::nodes::clock::NodeClock;
use crate::nodes::dds::{self, Topics};
use crate::nodes::lifecycle::{Lifecycle, LifecycleServices, Outcome, Request, State as LifecycleState, Transition};
use crate::nodes::model::{Follow, ModelRules};
use crate::nodes::parameters::NodeParameters;
use crate::nodes::robot::{Commander, Refusals, SafeCommand};
use crate::nodes::{diagnostics, warn_once, NodeRecorder};
use crate::train::progress::{Reporter, PROGRESS_FILE};

/// A message from DDS, decoded or not.
type Received<T> = Option<ros2_client::ReadResult<(T, ros2_client::MessageInfo)>>;
/// A service request from DDS with the id its answer goes to, decoded or not.
type ServiceRequest<T> = Option<ros2_client::ReadResult<(ros2_client::RmwRequestId, T)>>;

/// The node's DDS endpoints and the names they are on; nothing in here changes while the node runs.
struct Ports {
    topics: Topics,
    /// The simulators answered, each with one observation subscription (none on a robot's state topics)
    /// and one action publisher.
    sims: Vec<Topics>,
    obs_subs: Vec<ros2_client::Subscription<Observation>>,
    action_pubs: Vec<ros2_client::Publisher<Action>>,
    status: ros2_client::Publisher<TrainingStatus>,
    diagnostics: ros2_client::Publisher<DiagnosticArray>,
    command: Option<ros2_client::Publisher<Float64MultiArray>>,
    command_topic: String,
    server: Option<ros2_client::Server<GetActionRequest, GetActionResponse>>,
    /// Serving: each action's unsure scores, and the service answering with them.
    unsure: Option<ros2_client::Publisher<Unsure>>,
    unsure_server: Option<ros2_client::Server<GetActionRequest, GetActionUnsureResponse>>,
    joint_states: Option<ros2_client::Subscription<JointState>>,
    joint_states_topic: String,
    odometry: Option<ros2_client::Subscription<Odometry>>,
    odometry_topic: String,
    lifecycle: Option<LifecycleServices>,
}

impl Ports {
    fn open(node: &mut Node, opts: &AgentOptions, topics: Topics) -> Result<Ports> {
        let serving = opts.serving();
        let robot_mode = opts.joint_states.is_some();
        let sims: Vec<Topics> = if opts.sims.is_empty() { vec![topics.clone()] } else { opts.sims.iter().map(|ns| Topics::of_sim(&opts.names, ns)).collect::<Result<_, _>>()? };
        let resolve = |t: &Option<String>| opts.names.resolve_given(t.as_deref());
        let (joint_states, odometry, command_topic) = (resolve(&opts.joint_states)?, resolve(&opts.odometry)?, resolve(&opts.command_topic)?);
        let (mut obs_subs, mut action_pubs) = (Vec::new(), Vec::new());
        for t in &sims {
            // On a robot's own state topics, fql_msgs observations are not acted on (two sources would fight).
            if !robot_mode {
                obs_subs.push(dds::subscription::<Observation>(node, &t.observation)?);
            }
            action_pubs.push(dds::publisher::<Action>(node, &t.action)?);
        }
        Ok(Ports {
            // Serving nodes are managed nodes (an `auto` one walks itself to active).
            lifecycle: if serving { Some(LifecycleServices::new(node)?) } else { None },
            joint_states: joint_states.as_deref().map(|t| dds::subscription::<JointState>(node, t)).transpose()?,
            joint_states_topic: joint_states.unwrap_or_default(),
            odometry: odometry.as_deref().map(|t| dds::subscription::<Odometry>(node, t)).transpose()?,
            odometry_topic: odometry.unwrap_or_default(),
            status: dds::publisher::<TrainingStatus>(node, &topics.status)?,
            diagnostics: dds::publisher::<DiagnosticArray>(node, &opts.names.resolve(diagnostics::TOPIC)?)?,
            command: command_topic.as_deref().map(|t| dds::publisher::<Float64MultiArray>(node, t)).transpose()?,
            command_topic: command_topic.unwrap_or_default(),
            server: if serving { Some(dds::server::<GetActionRequest, GetActionResponse>(node, &topics.get_action, "fql_msgs", "GetAction")?) } else { None },
            unsure: if serving { Some(dds::publisher::<Unsure>(node, &topics.unsure)?) } else { None },
            unsure_server: if serving { Some(dds::server::<GetActionRequest, GetActionUnsureResponse>(node, &topics.get_action_unsure, "fql_msgs", "GetActionUnsure")?) } else { None },
            topics,
            sims,
            obs_subs,
            action_pubs,
        })
    }

    /// Where an answer to simulator `stream` goes (and the robot loop's commands, on stream 0).
    fn outputs<'a>(&'a self, stream: usize, clock: &'a NodeClock) -> Outputs<'a> {
        Outputs { command: self.command.as_ref(), command_topic: &self.command_topic, action: &self.action_pubs[stream], action_topic: &self.sims[stream].action, clock }
    }
}

/// What the node keeps between messages.
struct Agent<'e> {
    opts: AgentOptions,
    core: AgentCore<'e>,
    /// Serving on a robot's state topics.
    robot: Option<RobotLoop>,
    /// What goes out on the command topic, on either input path: commands, and the safe command.
    commander: Commander,
    /// What a model must be to be served (a serving agent given --algo serves only that learner's).
    rules: ModelRules,
    follow: Option<Follow>,
    /// Where `--follow` and the configure transition send a model loaded beside the serving one.
    loaded: tokio::sync::mpsc::UnboundedSender<Loaded>,
    parameters: std::sync::Arc<NodeParameters>,
    lifecycle: Lifecycle,
    active: bool,
    recorder: NodeRecorder,
    diagnosis: Diagnosis,
    refusals: Refusals,
    progress: Reporter,
    /// The run's own length: `--steps` for a new run, the resumed run's (or a longer one `--steps` gave),
    /// none for a run without one (it trains until stopped).
    budget: Option<u64>,
    last_status: Instant,
    decode_errors: u64,
    /// What the node stamps with (`use_sim_time`: `/clock`).
    clock: NodeClock,
}

/// Runs the agent node until `stop` resolves (or `steps` are learned); a training run checkpoints on the way
/// out.
pub async fn run(opts: AgentOptions, stop: impl std::future::Future<Output = ()>) -> Result<AgentStats> {
    opts.check()?;
    let topics = Topics::resolved(&opts.names)?;
    // The evaluation task also tells the sizes and bounds; serving never evaluates.
    let mut eval_env = opts.task.open(Default::default())?;
    let spec = eval_env.spec().clone();
    let robot = RobotLoop::from_options(&opts, &eval_env, &spec)?;
    let mut rules = ModelRules {
        spec: spec.clone(),
        task: Some(eval_env.record().clone()),
        algo: if opts.serving() { opts.algo } else { None },
        precision: opts.precision,
        needs_calibration: opts.serving() && matches!(opts.unsure_rule().when, crate::agent::unsure::WhenUnsure::Hold | crate::agent::unsure::WhenUnsure::Zero),
    };
    let (mut core, follow) = if opts.serving() { opts.start_serving(&spec, &mut rules)? } else { (opts.start_training(&spec, &mut eval_env)?, None) };
    core.set_unsure_rule(opts.unsure_rule());
    let recorder = NodeRecorder::open(opts.record.as_deref(), &spec, "fql_agent")?;
    let context = dds::context()?;
    let (loaded_tx, mut loaded_rx) = tokio::sync::mpsc::unbounded_channel::<Loaded>();
    let declared = parameters::declared(&opts, &rules, &core, robot.as_ref(), &spec, loaded_tx.clone());
    let mut node = dds::named_node(&context, &opts.names, ros2_client::NodeOptions::new())?;
    let parameters = NodeParameters::new(&opts.names.fqn(), declared);
    let parameter_services = tokio::spawn(parameters.clone().serve(&mut node)?);
    let ports = Ports::open(&mut node, &opts, topics)?;
    let (clock, follow_clock) = crate::nodes::clock::node_clock(&mut node, &opts.names, opts.use_sim_time)?;
    let follow_clock = follow_clock.map(tokio::spawn);
    let mut agent = Agent::new(opts, core, robot, rules, follow, loaded_tx, parameters, recorder, &spec, clock)?;
    agent.start(&ports, &spec);
    ros2_client::rosout!(node, ros2_client::ros2::LogLevel::Info, "fql_agent up: {} ({:?})", agent.opts.task, agent.opts.mode);

    // Never ends when there are no subscriptions (on a robot's state topics): stopping is `stop`'s to say.
    let mut observations = futures::stream::select_all(ports.obs_subs.iter().enumerate().map(|(i, sub)| sub.async_stream().map(move |m| (i, m)).boxed()))
        .chain(futures::stream::pending());
    let mut requests = ports.server.as_ref().map_or_else(|| futures::stream::pending().boxed(), |s| s.receive_request_stream().boxed());
    let mut unsure_requests = ports.unsure_server.as_ref().map_or_else(|| futures::stream::pending().boxed(), |s| s.receive_request_stream().boxed());
    let mut joint_states = ports.joint_states.as_ref().map_or_else(|| futures::stream::pending().boxed(), |s| s.async_stream().boxed());
    let mut odometry = ports.odometry.as_ref().map_or_else(|| futures::stream::pending().boxed(), |s| s.async_stream().boxed());
    let mut lifecycle_requests = ports.lifecycle.as_ref().map_or_else(|| futures::stream::pending().boxed(), |l| l.requests().boxed());
    let mut control_every = tokio::time::interval(agent.robot.as_ref().map_or(Duration::from_secs(1), |r| r.period));
    control_every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let (mut status_every, mut diagnostics_every, mut follow_every) =
        (tokio::time::interval(Duration::from_secs(1)), tokio::time::interval(diagnostics::PERIOD), tokio::time::interval(Duration::from_secs(1)));
    let mut stop = std::pin::pin!(stop);
    let outcome: Result<()> = loop {
        if agent.budget_reached() {
            break Ok(());
        }
        let handled = tokio::select! {
            _ = &mut stop => break Ok(()),
            msg = observations.next() => match msg {
                Some((stream, msg)) => agent.on_observation(&ports, stream, msg),
                None => break Ok(()),
            },
            request = requests.next() => agent.on_request(&ports, request),
            request = unsure_requests.next() => agent.on_unsure_request(&ports, request),
            loaded = loaded_rx.recv() => agent.on_loaded(loaded),
            _ = follow_every.tick(), if agent.follow.is_some() => agent.on_follow_tick(),
            msg = joint_states.next() => agent.on_joint_state(&ports, msg),
            msg = odometry.next() => agent.on_odometry(&ports, msg),
            _ = control_every.tick(), if agent.robot.is_some() && agent.active => agent.on_control_tick(&ports),
            request = lifecycle_requests.next() => agent.on_lifecycle_request(&ports, request),
            _ = diagnostics_every.tick() => agent.on_diagnostics_tick(&ports),
            _ = status_every.tick() => agent.on_status_tick(&ports),
        };
        if let Err(e) = handled {
            break Err(e);
        }
    };
    drop((observations, requests, unsure_requests, joint_states, odometry, lifecycle_requests));
    // A loop that failed still checkpoints on the way out; its own error is the one reported.
    let finished = agent.finish();
    // The endpoints go before the node they belong to (dropped after it, each would log an error that it
    // could not be removed), the parameter services' readers and writers too.
    drop(ports);
    crate::nodes::stop_task(parameter_services).await;
    if let Some(f) = follow_clock {
        crate::nodes::stop_task(f).await;
    }
    drop(node);
    if let (Err(_), Err(e)) = (&outcome, &finished) {
        tracing::error!("on the way out after that: {}", crate::error_line(e));
    }
    outcome.and(finished)
}

impl<'e> Agent<'e> {
    #[allow(clippy::too_many_arguments)]
    fn new(opts: AgentOptions, core: AgentCore<'e>, robot: Option<RobotLoop>, rules: ModelRules, follow: Option<Follow>,
           loaded: tokio::sync::mpsc::UnboundedSender<Loaded>, parameters: std::sync::Arc<NodeParameters>, recorder: NodeRecorder, spec: &TaskSpec,
           clock: NodeClock) -> Result<Agent<'e>> {
        let budget = core.training().map(|r| r.trainer.info.steps).filter(|&n| n > 0);
        let mut progress = Reporter::new(budget);
        if !opts.serving() {
            progress = progress.with_file(opts.run_dir().join(PROGRESS_FILE));
        }
        Ok(Agent {
            diagnosis: Diagnosis::new(opts.names.fqn(), spec.dt),
            commander: Commander::new(opts.safe_command.unwrap_or(SafeCommand::Zero), spec.action_dim),
            active: !opts.serving(),
            opts,
            core,
            robot,
            rules,
            follow,
            loaded,
            parameters,
            lifecycle: Lifecycle::new(),
            clock,
            recorder,
            refusals: Refusals::new(Duration::from_secs(10)),
            progress,
            budget,
            last_status: Instant::now(),
            decode_errors: 0,
        })
    }

    /// An `auto` serving node walks itself to active; the start-up lines say what the node listens to.
    fn start(&mut self, ports: &Ports, spec: &TaskSpec) {
        if let (Some(services), LifecycleMode::Auto) = (&ports.lifecycle, self.opts.lifecycle) {
            for t in [Transition::Configure, Transition::Activate] {
                services.publish(self.lifecycle.begin(t), self.clock.now());
                services.publish(self.lifecycle.finish(t, &Outcome::Success), self.clock.now());
            }
        }
        self.active = !self.opts.serving() || self.lifecycle.state() == LifecycleState::Active;
        let opts = &self.opts;
        for t in &ports.sims {
            let from = opts.joint_states.as_deref().unwrap_or(&t.observation);
            tracing::info!(task = %opts.task, mode = ?opts.mode, "fql_agent up: {from} -> {}", t.action);
        }
        if let Some(t) = &opts.command_topic {
            tracing::info!("commands as std_msgs/msg/Float64MultiArray on {t}, actuators {:?}", spec.actuator_names);
        }
        if opts.serving() {
            tracing::info!("get_action service on {}, with the unsure scores on {}", ports.topics.get_action, ports.topics.get_action_unsure);
            self.describe_unsure(&ports.topics.unsure);
        }
        if let (Some(t), Some(r)) = (&opts.joint_states, &self.robot) {
            tracing::info!("observations from {t}{}; {}", opts.odometry.as_ref().map(|o| format!(" and {o}")).unwrap_or_default(), r.describe());
        }
        if opts.lifecycle == LifecycleMode::Managed {
            tracing::info!("unconfigured: configure loads {}, activate starts commanding", opts.checkpoint.as_ref().map_or(String::new(), |p| p.display().to_string()));
        }
    }

    /// What the unsure topic carries for the model served, in words for the start-up log.
    fn describe_unsure(&self, topic: &str) {
        let rule = self.core.unsure_rule();
        let watched = rule.score.map_or("the highest of its scores".to_string(), |s| s.name().to_string());
        let acting = match rule.when {
            crate::agent::unsure::WhenUnsure::Off => {
                tracing::info!("no unsure scores (--when-unsure off)");
                return;
            }
            crate::agent::unsure::WhenUnsure::Warn => "says so only (--when-unsure warn)".to_string(),
            w => format!("after {} in a row sends the safe action ({}) instead", rule.after, format!("{w:?}").to_lowercase()),
        };
        match self.core.calibration() {
            Some(c) => {
                let (held, reference) = c.sizes();
                let names: Vec<&str> = c.scores().iter().map(|s| s.name()).collect();
                tracing::info!("unsure scores on {topic}: {} against {held} held-out buffer states ({reference} kept for the state distance); an action is unsure at quantile >= {} of {watched}, and the node {acting}",
                    names.join(", "), rule.quantile);
            }
            None if self.core.loaded() => tracing::info!("no unsure scores on {topic}: the checkpoint holds no replay buffer of at least {} transitions to calibrate on", crate::agent::unsure::MIN_TRANSITIONS),
            None => {}
        }
    }

    fn budget_reached(&self) -> bool {
        self.budget.is_some_and(|n| self.core.training().is_some_and(|r| r.trainer.agent.env_steps >= n))
    }

    /// An observation from simulator `stream`: answered (learning on this thread: in lockstep the simulator
    /// waits for the answer anyway), and a finished evaluation's status sent at once.
    fn on_observation(&mut self, ports: &Ports, stream: usize, msg: ros2_client::ReadResult<(Observation, ros2_client::MessageInfo)>) -> Result<()> {
        let obs = match msg {
            Ok((obs, _)) => obs,
            Err(e) => {
                self.decode_errors += 1;
                if self.decode_errors == 1 {
                    tracing::warn!("an undecodable message on {}: {e:?} (further ones are counted)", ports.sims[stream].observation);
                }
                return Ok(());
            }
        };
        let received = Instant::now();
        self.recorder.write(&ports.sims[stream].observation, &obs, obs.header.stamp);
        if !self.active {
            return Ok(());
        }
        let before = self.core.training().map(|r| r.trainer.evaluations.len());
        let core = &mut self.core;
        if let Some(answer) = tokio::task::block_in_place(|| crate::nn::matmul::on_compute_threads(|| core.on_observation_from(stream, &obs)))? {
            self.commander.command(&answer.action);
            ports.outputs(stream, &self.clock).publish(answer, Some(received), &mut self.recorder, &mut self.diagnosis.latencies);
        }
        self.send_unsure(ports);
        if let Some(run) = self.core.training() {
            self.progress.update(&run.trainer.progress);
        }
        // A finished evaluation (the progress display has logged it) goes out at once.
        if self.core.training().map(|r| r.trainer.evaluations.len()) != before {
            self.send_status(ports);
        }
        Ok(())
    }

    /// A `get_action` request: answered by the served policy while active, refused otherwise.
    fn on_request(&mut self, ports: &Ports, request: ServiceRequest<GetActionRequest>) -> Result<()> {
        self.answer_request(ports.server.as_ref(), "get_action", request, |c, r| c.get_action(r), |c, why| c.refuse_request(why));
        Ok(())
    }

    /// A `get_action_unsure` request: as `get_action`, with the action's unsure scores.
    fn on_unsure_request(&mut self, ports: &Ports, request: ServiceRequest<GetActionRequest>) -> Result<()> {
        self.answer_request(ports.unsure_server.as_ref(), "get_action_unsure", request, |c, r| c.get_action_unsure(r), |c, why| c.refuse_request_unsure(why));
        Ok(())
    }

    /// Answers a request of the service `name` with `answer` while active, with `refuse` otherwise.
    fn answer_request<Resp: ros2_client::Message + Send + 'static>(&mut self, server: Option<&ros2_client::Server<GetActionRequest, Resp>>, name: &str,
                                                         request: ServiceRequest<GetActionRequest>,
                                                         answer: impl FnOnce(&mut AgentCore<'e>, &GetActionRequest) -> Resp + Send,
                                                         refuse: impl FnOnce(&mut AgentCore<'e>, String) -> Resp) {
        match (request, server) {
            (Some(Ok((id, request))), Some(server)) => {
                let core = &mut self.core;
                let response = if self.active {
                    tokio::task::block_in_place(|| crate::nn::matmul::on_compute_threads(|| answer(core, &request)))
                } else {
                    refuse(core, format!("the node is {}: it acts only when active", self.lifecycle.state().label()))
                };
                if let Err(e) = server.send_response(id, response) {
                    tracing::warn!("{name} response not sent: {e:?}");
                }
            }
            (Some(Err(e)), _) => {
                // An undecodable request has no id to answer to; it is counted and logged once.
                self.core.stats.requests_refused += 1;
                warn_once(&mut self.core.warned, "request", format_args!("an undecodable {name} request: {e:?}"));
            }
            _ => {}
        }
    }

    /// A model loaded beside the serving one (a `checkpoint` set, `--follow`): swapped in, or why not.
    fn on_loaded(&mut self, loaded: Option<Loaded>) -> Result<()> {
        match loaded {
            Some(Ok(model)) if self.core.loaded() => {
                tracing::info!(algo = %model.algo, steps = model.agent.env_steps, "now serving {}", model.generation.display());
                self.core.switch_model(model.agent)?;
                self.diagnosis.model_error = None;
            }
            Some(Ok(model)) => tracing::info!("{} checked; configure will load it", model.generation.display()),
            Some(Err((generation, e))) => {
                tracing::error!("cannot serve {}: {e}; the current model serves on", generation.display());
                self.diagnosis.model_error = Some(format!("{}: {e}", generation.display()));
            }
            None => {}
        }
        Ok(())
    }

    /// `--follow`: a newer generation of the followed run is loaded beside the serving model (requests are
    /// answered by the old one meanwhile).
    fn on_follow_tick(&mut self) -> Result<()> {
        let f = self.follow.as_mut().expect("guarded");
        if let Some(generation) = f.newer() {
            f.settle(generation.clone());
            let (rules, tx) = (self.rules.clone(), self.loaded.clone());
            tokio::task::spawn_blocking(move || {
                let _ = tx.send(rules.load(&generation).map_err(|e| (generation, format!("{e:#}"))));
            });
        }
        Ok(())
    }

    /// A robot's joint state: taken as the newest state (or refused, said once per kind), and acted on at
    /// once when event-driven.
    fn on_joint_state(&mut self, ports: &Ports, msg: Received<JointState>) -> Result<()> {
        let r = match (msg, self.robot.as_mut()) {
            (Some(Ok((js, _))), Some(r)) => {
                let now = Instant::now();
                self.recorder.write(&ports.joint_states_topic, &js, js.header.stamp);
                match r.input.on_joint_state(&js, now) {
                    Err(e) => {
                        if let Some(line) = self.refusals.note(&ports.joint_states_topic, &e) {
                            tracing::warn!("{line}");
                        }
                        return Ok(());
                    }
                    Ok(()) => r.arrived(now),
                }
                (r, now)
            }
            (Some(Err(e)), _) => {
                self.decode_errors += 1;
                warn_once(&mut self.core.warned, "joint_state_decode", format_args!("an undecodable joint state: {e:?}"));
                return Ok(());
            }
            _ => return Ok(()),
        };
        let (r, now) = r;
        if r.event_driven && self.active {
            let (core, commander) = (&mut self.core, &mut self.commander);
            if let Some(o) = tokio::task::block_in_place(|| crate::nn::matmul::on_compute_threads(|| r.act(core, commander, now)))? {
                ports.outputs(0, &self.clock).send(&o, &mut self.recorder, &mut self.diagnosis.latencies);
            }
            self.send_unsure(ports);
        }
        Ok(())
    }

    /// The newest action's unsure scores, after the action itself.
    fn send_unsure(&mut self, ports: &Ports) {
        if let (Some(u), Some(p)) = (self.core.take_unsure(), &ports.unsure) {
            self.recorder.write(&ports.topics.unsure, &u, u.header.stamp);
            if let Err(e) = p.publish(u) {
                tracing::warn!("unsure scores not sent: {e:?}");
            }
        }
    }

    /// A floating base's odometry: taken as the newest base state, or refused (said once per kind).
    fn on_odometry(&mut self, ports: &Ports, msg: Received<Odometry>) -> Result<()> {
        match (msg, self.robot.as_mut()) {
            (Some(Ok((odom, _))), Some(r)) => {
                self.recorder.write(&ports.odometry_topic, &odom, odom.header.stamp);
                if let Err(e) = r.input.on_odometry(&odom, Instant::now()) {
                    if let Some(line) = self.refusals.note(&ports.odometry_topic, &e) {
                        tracing::warn!("{line}");
                    }
                }
            }
            (Some(Err(e)), _) => {
                self.decode_errors += 1;
                warn_once(&mut self.core.warned, "odometry_decode", format_args!("an undecodable odometry message: {e:?}"));
            }
            _ => {}
        }
        Ok(())
    }

    /// The control timer: a command for the newest state (event-driven: only the stale-state watch).
    fn on_control_tick(&mut self, ports: &Ports) -> Result<()> {
        let r = self.robot.as_mut().expect("guarded");
        let now = Instant::now();
        let (core, commander) = (&mut self.core, &mut self.commander);
        let o = if r.event_driven { r.check_stale(commander, now) } else { tokio::task::block_in_place(|| crate::nn::matmul::on_compute_threads(|| r.act(core, commander, now)))? };
        if let Some(o) = o {
            ports.outputs(0, &self.clock).send(&o, &mut self.recorder, &mut self.diagnosis.latencies);
        }
        self.send_unsure(ports);
        Ok(())
    }

    /// A lifecycle service request: a state change is carried out and answered, the rest answered at once.
    fn on_lifecycle_request(&mut self, ports: &Ports, request: Option<Request>) -> Result<()> {
        let (Some(request), Some(services)) = (request, &ports.lifecycle) else { return Ok(()) };
        let (id, asked) = match request {
            Request::ChangeState(id, asked) => (id, asked),
            other => {
                services.answer(&other, &self.lifecycle);
                return Ok(());
            }
        };
        let transition = match self.lifecycle.resolve(&asked) {
            Ok(t) => t,
            Err(why) => {
                tracing::warn!("lifecycle: refused: {why}");
                services.answer_change(id, false);
                return Ok(());
            }
        };
        services.publish(self.lifecycle.begin(transition), self.clock.now());
        let outcome = match transition {
            Transition::Configure => self.configure()?,
            Transition::Activate => {
                self.active = true;
                Outcome::Success
            }
            Transition::Deactivate | Transition::ActiveShutdown => {
                self.active = false;
                ports.outputs(0, &self.clock).send(&RobotOut::Safe(self.commander.safe_now()), &mut self.recorder, &mut self.diagnosis.latencies);
                if let Some(r) = self.robot.as_mut() {
                    r.input.stats.safe_commands += 1;
                }
                if transition == Transition::ActiveShutdown {
                    self.unload();
                }
                Outcome::Success
            }
            Transition::Cleanup | Transition::InactiveShutdown | Transition::UnconfiguredShutdown => {
                self.unload();
                Outcome::Success
            }
        };
        let event = self.lifecycle.finish(transition, &outcome);
        tracing::info!("lifecycle: {} -> {}", event.start_state.label, event.goal_state.label);
        services.publish(event, self.clock.now());
        services.answer_change(id, outcome == Outcome::Success);
        Ok(())
    }

    /// Configure: loads the `checkpoint` parameter's model; a failure leaves the node unconfigured, saying why.
    fn configure(&mut self) -> Result<Outcome> {
        let path = match self.parameters.get("checkpoint") {
            Some(ParameterValue::String(p)) if !p.is_empty() => Ok(PathBuf::from(p)),
            _ => Err(anyhow::anyhow!("no checkpoint to load: give --checkpoint or set the checkpoint parameter")),
        };
        // A configure after cleanup is a fresh start: only --algo restricts the learner.
        let fresh = ModelRules { algo: self.opts.algo, ..self.rules.clone() };
        Ok(match path.and_then(|p| tokio::task::block_in_place(|| fresh.load(&p)).map(|m| (p, m))) {
            Ok((path, model)) => {
                tracing::info!(algo = %model.algo, steps = model.agent.env_steps, "configured: {} loaded", model.generation.display());
                self.follow = if self.opts.follow { Some(Follow::new(&path, &model.generation)?) } else { None };
                self.rules.algo = Some(model.algo);
                self.core.load(model.agent);
                self.diagnosis.model_error = None;
                Outcome::Success
            }
            Err(e) => {
                let why = format!("{e:#}");
                tracing::error!("configure failed, the node stays unconfigured: {why}");
                self.diagnosis.model_error = Some(format!("configure failed: {why}"));
                Outcome::Failure(why)
            }
        })
    }

    fn unload(&mut self) {
        self.core.unload();
        self.follow = None;
    }

    /// The diagnostics timer: the refusals' count line, and the diagnostic report.
    fn on_diagnostics_tick(&mut self, ports: &Ports) -> Result<()> {
        if let Some(line) = self.refusals.summary(Instant::now()) {
            tracing::warn!("{line}");
        }
        let lifecycle = self.opts.serving().then(|| self.lifecycle.state());
        let mut report = self.diagnosis.report(&self.core, self.opts.mode, self.robot.as_ref(), lifecycle);
        report.header.stamp = self.clock.now();
        self.recorder.write(diagnostics::TOPIC, &report, report.header.stamp);
        let _ = ports.diagnostics.publish(report);
        Ok(())
    }

    /// The status timer: a status each second unless one went out meanwhile.
    fn on_status_tick(&mut self, ports: &Ports) -> Result<()> {
        if self.last_status.elapsed() >= Duration::from_secs(1) {
            self.send_status(ports);
        }
        Ok(())
    }

    fn send_status(&mut self, ports: &Ports) {
        let mut status = self.core.status();
        status.header.stamp = self.clock.now();
        self.recorder.write(&ports.topics.status, &status, status.header.stamp);
        let _ = ports.status.publish(status);
        self.last_status = Instant::now();
    }

    /// The end: what became of the messages, said once; a training run checkpoints.
    fn finish(mut self) -> Result<AgentStats> {
        self.progress.finish();
        self.recorder.finish();
        let mut stats = self.core.stats.clone();
        stats.robot = self.robot.as_ref().map(|r| r.input.stats.clone());
        tracing::info!(decode_errors = self.decode_errors, "fql_agent stopping: {stats}");
        if let Some(run) = self.core.training_mut() {
            let path = tokio::task::block_in_place(|| run.checkpoint(None))?;
            tracing::info!("checkpoint {}", path.display());
        }
        Ok(stats)
    }
}
