//! The agent's protocol without DDS ([`AgentCore`]): which observations make transitions, what each is
//! answered with, the `get_action` service's answers, and the counts of what became of them.
//!
//! A transition is made only from two observations of one simulator session and episode whose step indices
//! follow each other, answered by the action this agent sent; anything else (a restart, a lost or reordered
//! message) drops that transition, is logged once and counted.

use std::collections::HashSet;

use anyhow::Result;

use crate::agent::online_agent::{Decision, OnlineAgent};
use crate::agent::unsure::{Assessment, UnsureGuard, UnsureRule, Verdict, WhenUnsure};
use crate::envs::{check_vector, Step, TaskSpec};
use crate::msgs::{Action, GetActionRequest, GetActionResponse, GetActionUnsureResponse, Header, Observation, Time, TrainingStatus, Unsure};
use crate::nodes::warn_once;
use crate::train::training::Training;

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
    /// Served actions past the unsure threshold, and those replaced by the safe action for it.
    pub unsure_actions: u64,
    pub unsure_fallbacks: u64,
    /// Serving on a robot's state topics: the states and commands.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robot: Option<crate::nodes::robot::RobotStats>,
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
        if self.unsure_actions > 0 {
            write!(f, ", {} unsure actions ({} replaced by the safe action)", self.unsure_actions, self.unsure_fallbacks)?;
        }
        if let Some(r) = &self.robot {
            write!(f, "; robot: {} joint states and {} odometry messages received, {} of them refused; {} commands, {} stale stops, {} safe commands",
                r.joint_states, r.odometry, r.states_refused, r.commands, r.stale_stops, r.safe_commands)?;
        }
        Ok(())
    }
}

/// One action's `fql_msgs/msg/Unsure`.
fn unsure_message(a: &Assessment, v: &Verdict, threshold: f64, header: Header, model_step: u64) -> Unsure {
    let [s, q] = [a.scores, a.quantiles];
    Unsure {
        header,
        action_surprise: s[0],
        critic_gap: s[1],
        state_distance: s[2],
        action_surprise_quantile: q[0],
        critic_gap_quantile: q[1],
        state_distance_quantile: q[2],
        quantile: v.quantile,
        threshold,
        unsure: v.unsure,
        consecutive: v.consecutive,
        fallback: v.fallback,
        model_step,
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
    pub(super) warned: HashSet<&'static str>,
    /// When a served action is unsure and what is done about it, with each stream's run of unsure actions.
    unsure_rule: UnsureRule,
    guards: std::collections::HashMap<usize, UnsureGuard>,
    /// The last action sent to each stream (what `--when-unsure hold` sends again).
    last_sent: std::collections::HashMap<usize, Vec<f64>>,
    /// The newest action's scores, for the unsure topic (taken when published) and for diagnostics.
    unsure_out: Option<Unsure>,
    pub(super) last_assessment: Option<(Assessment, Verdict)>,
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
        self.guards.clear();
    }

    /// Serving: drops the model (cleanup, shutdown).
    pub fn unload(&mut self) {
        self.learning = Learning::Unloaded;
        self.pending.clear();
        self.guards.clear();
    }

    /// When a served action counts as unsure and what is done about a run of them (default: say so only).
    pub fn set_unsure_rule(&mut self, rule: UnsureRule) {
        self.unsure_rule = rule;
        self.guards.clear();
    }

    pub fn unsure_rule(&self) -> &UnsureRule {
        &self.unsure_rule
    }

    /// The served model's unsure calibration, if it has one.
    pub fn calibration(&self) -> Option<&crate::agent::unsure::Calibration> {
        match &self.learning {
            Learning::Serve(a) => a.calibration.as_ref(),
            Learning::Train(_) | Learning::Unloaded => None,
        }
    }

    /// The unsure scores of the newest action, once (none while training or without a calibration).
    pub fn take_unsure(&mut self) -> Option<Unsure> {
        self.unsure_out.take()
    }

    /// Serving: scores `decision` for `obs` and applies the unsure rule: past the threshold for the rule's
    /// run of actions, the safe action (zero, or the last one sent again) goes out instead, carrying no Q.
    fn judged(&mut self, stream: usize, obs: &[f64], mut decision: Decision, header: &Header) -> Result<Decision> {
        let Learning::Serve(agent) = &mut self.learning else { return Ok(decision) };
        if self.unsure_rule.when == WhenUnsure::Off {
            return Ok(decision);
        }
        let model_step = agent.env_steps;
        let Some(a) = agent.assess(obs, &decision)? else { return Ok(decision) };
        let rule = self.unsure_rule;
        let v = self.guards.entry(stream).or_insert_with(|| UnsureGuard::new(rule)).judge(&a);
        self.stats.unsure_actions += v.unsure as u64;
        if v.changed && v.fallback {
            tracing::warn!("unsure for {} actions in a row (quantile {:.4} >= {}): sending the safe action ({}) instead of the policy's",
                v.consecutive, v.quantile, rule.quantile, format!("{:?}", rule.when).to_lowercase());
        } else if v.changed {
            tracing::info!("sure again (quantile {:.4} < {}): acting on the policy", v.quantile, rule.quantile);
        }
        if v.fallback {
            self.stats.unsure_fallbacks += 1;
            let zero = vec![0.0; decision.env_action.len()];
            decision.env_action = match rule.when {
                WhenUnsure::Hold => self.last_sent.get(&stream).cloned().unwrap_or(zero),
                WhenUnsure::Zero | WhenUnsure::Warn | WhenUnsure::Off => zero,
            };
            decision.q = None;
        }
        self.last_sent.insert(stream, decision.env_action.clone());
        self.unsure_out = Some(unsure_message(&a, &v, rule.quantile, header.clone(), model_step));
        self.last_assessment = Some((a, v));
        Ok(decision)
    }

    pub fn loaded(&self) -> bool {
        !matches!(self.learning, Learning::Unloaded)
    }

    fn with(learning: Learning<'e>, spec: TaskSpec) -> AgentCore<'e> {
        AgentCore {
            learning,
            spec,
            pending: Default::default(),
            joined: HashSet::new(),
            stats: AgentStats::default(),
            warned: HashSet::new(),
            unsure_rule: UnsureRule { when: WhenUnsure::Warn, quantile: UnsureRule::DEFAULT_QUANTILE, after: UnsureRule::DEFAULT_AFTER, score: None },
            guards: Default::default(),
            last_sent: Default::default(),
            unsure_out: None,
            last_assessment: None,
        }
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
                self.guards.clear();
                Ok(())
            }
            Learning::Train(_) => anyhow::bail!("a training agent learns its own model; only a serving one switches"),
            Learning::Unloaded => anyhow::bail!("the agent is not configured: configure loads the checkpoint parameter's model"),
        }
    }

    /// `/fql/get_action`: the serving policy's action for one observation, the same the topic path gives for
    /// it; a malformed request gets `success = false` and the reason.
    pub fn get_action(&mut self, request: &GetActionRequest) -> GetActionResponse {
        self.answer(request, false).0
    }

    /// `/fql/get_action_unsure`: [`AgentCore::get_action`]'s answer with the action's unsure scores, judged
    /// against the rule's threshold but outside any stream's run (the served stream's count is untouched).
    pub fn get_action_unsure(&mut self, request: &GetActionRequest) -> GetActionUnsureResponse {
        let (r, unsure) = self.answer(request, true);
        self.with_unsure(r, unsure)
    }

    /// A `get_action_unsure` request the node does not answer with a policy now, and why.
    pub fn refuse_request_unsure(&mut self, message: String) -> GetActionUnsureResponse {
        let r = self.refuse_request(message);
        self.with_unsure(r, None)
    }

    /// `get_action`'s answer with an action's scores (all NaN when there are none).
    fn with_unsure(&self, r: GetActionResponse, unsure: Option<Unsure>) -> GetActionUnsureResponse {
        let nan = Unsure { action_surprise: f64::NAN, critic_gap: f64::NAN, state_distance: f64::NAN, action_surprise_quantile: f64::NAN,
                           critic_gap_quantile: f64::NAN, state_distance_quantile: f64::NAN, quantile: f64::NAN, threshold: self.unsure_rule.quantile,
                           model_step: r.model_step, ..Default::default() };
        GetActionUnsureResponse { success: r.success, message: r.message, action: r.action, q: r.q, model_step: r.model_step, unsure: unsure.unwrap_or(nan) }
    }

    /// A request's answer and, when `scored` and the model is calibrated, its action's scores.
    fn answer(&mut self, request: &GetActionRequest, scored: bool) -> (GetActionResponse, Option<Unsure>) {
        let model_step = self.model_step();
        let refuse = |stats: &mut AgentStats, message: String| {
            stats.requests_refused += 1;
            (GetActionResponse { success: false, message, action: Vec::new(), q: f64::NAN, model_step }, None)
        };
        let agent = match &mut self.learning {
            Learning::Serve(a) => a,
            Learning::Train(_) => return refuse(&mut self.stats, "the agent is training: get_action serves a trained policy (--mode serve)".into()),
            Learning::Unloaded => return refuse(&mut self.stats, "the agent is not configured: no model is loaded".into()),
        };
        if let Err(e) = check_vector("observation", &request.observation, self.spec.obs_dim) {
            return refuse(&mut self.stats, e.to_string());
        }
        let scored = scored && self.unsure_rule.when != WhenUnsure::Off;
        let answered = agent.policy(&request.observation).and_then(|d| {
            let assessment = if scored { agent.assess(&request.observation, &d)? } else { None };
            Ok((assessment, d))
        });
        match answered {
            Ok((assessment, d)) => {
                self.stats.requests += 1;
                let rule = self.unsure_rule;
                let unsure = assessment.map(|a| {
                    let quantile = a.quantile(rule.score);
                    let v = Verdict { quantile, unsure: quantile >= rule.quantile, consecutive: 0, fallback: false, changed: false };
                    unsure_message(&a, &v, rule.quantile, Header::at(Time::now()), model_step)
                });
                (GetActionResponse { success: true, message: String::new(), action: d.env_action, q: d.q.map_or(f64::NAN, f64::from), model_step }, unsure)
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
            Learning::Serve(a) => {
                let d = a.policy(&msg.observation)?;
                self.judged(stream, &msg.observation, d, &msg.header)?
            }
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
    /// The unsure rule applies as on the observation topic; `stamp` is the state's.
    pub fn act_on_state(&mut self, observation: &[f64], stamp: Time) -> Result<Option<Decision>> {
        let decision = match &mut self.learning {
            Learning::Serve(a) => a.policy(observation)?,
            Learning::Train(_) | Learning::Unloaded => return Ok(None),
        };
        self.judged(0, observation, decision, &Header::at(stamp)).map(Some)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::config::Config;
    use crate::agent::Algo;
    use crate::envs::{GymTask, Task, TaskId, TaskOptions};
    use crate::nodes::sim::SimCore;
    use crate::train::run_dir::RunInfo;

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

    #[test]
    fn a_served_model_scores_each_action_and_falls_back_after_a_run_of_unsure_ones() {
        use crate::agent::unsure::{UnsureRule, WhenUnsure};
        let dir = tempfile::tempdir().unwrap();
        let mut eval_env = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
        let run = Training::create(&info(), &run_config(), &spec(), &mut eval_env, dir.path()).unwrap();
        let mut sim = SimCore::new(GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap(), 3, 1).unwrap();
        let mut seen = Vec::new();
        let mut agent = AgentCore::trains(run, spec());
        let mut obs = vec![sim.current().clone()];
        while agent.training().unwrap().trainer.agent.buffer.len() < 300 {
            let mut answer = None;
            for o in &obs {
                seen.push(o.clone());
                answer = agent.on_observation(o).unwrap().or(answer);
            }
            obs = sim.answer(&answer.unwrap()).unwrap();
        }
        let ckpt = agent.training_mut().unwrap().checkpoint(None).unwrap();
        assert!(ckpt.join(crate::train::checkpoint::UNSURE_FILE).is_file(), "a training checkpoint carries its calibration");
        drop(agent);
        let rules = crate::nodes::model::ModelRules { spec: spec(), task: None, algo: None, precision: None, needs_calibration: true };
        let model = rules.load(&ckpt).unwrap();
        let mut served = AgentCore::serves(model.agent, spec());
        served.set_unsure_rule(UnsureRule { when: WhenUnsure::Hold, quantile: 0.999, after: 2, score: Some(crate::agent::unsure::Score::StateDistance) });
        let live: Vec<Observation> = seen.iter().filter(|o| !o.terminated && !o.truncated).cloned().collect();
        let ask = |core: &mut AgentCore, o: &Observation, step: u32| {
            let mut o = o.clone();
            (o.session, o.episode, o.step) = (77, 0, step);
            let a = core.on_observation(&o).unwrap().unwrap();
            (a, core.take_unsure().unwrap())
        };
        // States the buffer holds: sure, the policy's own actions.
        for (i, o) in live.iter().take(20).enumerate() {
            let (a, u) = ask(&mut served, o, i as u32);
            assert!(!u.fallback && u.state_distance_quantile < 1.0, "{u:?}");
            assert!(a.q.is_finite() && u.header.stamp == o.header.stamp);
        }
        let last_policy = ask(&mut served, &live[20], 20).0.action;
        // Far outside it: unsure at once, the safe action (the last one sent again) after two in a row.
        let mut far = live[21].clone();
        far.observation.iter_mut().for_each(|x| *x = *x * 30.0 + 40.0);
        let (a1, u1) = ask(&mut served, &far, 21);
        assert!(u1.unsure && !u1.fallback && u1.state_distance_quantile == 1.0 && u1.consecutive == 1, "{u1:?}");
        assert!(a1.q.is_finite());
        let (a2, u2) = ask(&mut served, &far, 22);
        assert!(u2.unsure && u2.fallback && u2.consecutive == 2, "{u2:?}");
        assert_eq!(a2.action, a1.action, "hold sends the last action sent again");
        assert!(a2.q.is_nan(), "a safe action carries no Q");
        let (a3, _) = ask(&mut served, &far, 23);
        assert_eq!(a3.action, a1.action);
        // Back inside: the policy acts again at once.
        let (back, u4) = ask(&mut served, &live[20], 24);
        assert!(!u4.unsure && !u4.fallback && u4.consecutive == 0);
        assert_eq!(back.action, last_policy);
        assert_eq!((served.stats.unsure_actions, served.stats.unsure_fallbacks), (3, 2));
        // Zero sends zero on every actuator.
        served.set_unsure_rule(UnsureRule { when: WhenUnsure::Zero, quantile: 0.999, after: 1, score: None });
        let (z, uz) = ask(&mut served, &far, 25);
        assert!(uz.fallback && z.action.iter().all(|&x| x == 0.0), "{z:?}");
    }
}
