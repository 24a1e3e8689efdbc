//! The trainer: an online agent (learner + replay buffer) and its schedule. Fed one environment step at a time
//! (or one gradient step offline), it says what the step brought — an episode ended, a window of loss means
//! closed, an evaluation is due — and runs evaluations and checkpoints. Of the run directory it writes only
//! the checkpoints; the logs, the viewer, the recorder and the ROS status are sinks of what it returns (see
//! `training`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Result;

use crate::agent::config::Config;
use crate::agent::replay_buffer::Transition;
use crate::agent::{build_learner, Losses};
use crate::envs::{Step, Task, TaskSpec, TaskState};

use crate::agent::online_agent::{to_f32, Decision, OnlineAgent};
use super::checkpoint::{self, TrainerState};
use super::evaluate::{critic_diagnostics, evaluate_watched, Watch};
use super::run_dir::{Evaluation, RunInfo, CHECKPOINT_DIR};

/// Loss means are logged over windows of this many steps.
pub const LOSS_WINDOW: u64 = 1000;

/// What the progress display is told after each step.
#[derive(Debug, Clone, Default)]
pub struct Progress {
    pub step: u64,
    pub total: u64,
    pub steps_per_s: f64,
    pub last_return: Option<f64>,
    pub last_eval: Option<f64>,
    /// True on the step whose evaluation just finished.
    pub evaluated: bool,
    /// The step from which every step also trains (before it, random actions: many times faster).
    pub learning_starts: u64,
}

/// An episode that ended with the step just fed.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeEnd {
    /// Which stream of transitions (simulator) it ran on.
    pub stream: usize,
    /// Its index among the run's finished episodes.
    pub episode: u64,
    /// The trainer's step at its end.
    pub step: u64,
    pub ret: f64,
    pub length: u64,
}

/// The loss means of a window that closed with the step just fed.
#[derive(Debug, Clone, PartialEq)]
pub struct LossMeans {
    pub step: u64,
    /// By name, in name order.
    pub means: Vec<(String, f64)>,
    /// The window's speed.
    pub steps_per_s: f64,
}

/// What one step brought.
#[derive(Debug, Default)]
pub struct Outcome {
    pub episode: Option<EpisodeEnd>,
    pub losses: Option<LossMeans>,
    /// The step is one of algorithm §7's evaluation points: [`Trainer::evaluate`] is to run now.
    pub evaluation_due: bool,
}

/// Running means of the named losses over a window.
#[derive(Default)]
struct LossWindow {
    sums: Vec<(&'static str, f64, u32)>,
}

impl LossWindow {
    fn add(&mut self, losses: &Losses) {
        for &(name, v) in losses {
            match self.sums.iter_mut().find(|(n, _, _)| *n == name) {
                Some(e) => {
                    e.1 += v as f64;
                    e.2 += 1;
                }
                None => self.sums.push((name, v as f64, 1)),
            }
        }
    }

    fn take(&mut self) -> Vec<(String, f64)> {
        let mut means: Vec<(String, f64)> = self.sums.drain(..).map(|(n, s, c)| (n.to_string(), s / c as f64)).collect();
        means.sort_by(|a, b| a.0.cmp(&b.0));
        means
    }
}

pub struct Trainer<'e> {
    pub info: RunInfo,
    pub config: Config,
    pub agent: OnlineAgent,
    eval_env: &'e mut dyn Task,
    checkpoint_dir: PathBuf,
    /// Return and length so far of the episode under way on each stream of transitions (one in-process,
    /// one per simulator for the ROS agent).
    in_progress: BTreeMap<usize, (f64, u64)>,
    /// Episodes finished.
    pub episode: u64,
    pub evaluations: Vec<Evaluation>,
    pub progress: Progress,
    window: LossWindow,
    window_start: (Instant, u64),
    start: Instant,
}

impl<'e> Trainer<'e> {
    /// A fresh agent for `spec`, checkpointing into the run directory `out`; records the precision it resolved
    /// in `info`.
    pub fn new(info: &RunInfo, config: &Config, spec: &TaskSpec, eval_env: &'e mut dyn Task, out: &Path) -> Result<Trainer<'e>> {
        config.validate_for(&spec.name, spec.action_dim)?;
        let learner = build_learner(info.algo, config, spec.obs_dim, spec.action_dim, info.seed)?;
        let info = RunInfo { precision: Some(learner.params().precision.clone()), ..info.clone() };
        let p = &learner.params().precision;
        tracing::info!("{} on {}: matrix products in {} ({})", info.algo, spec.name, p.precision, p.isa);
        let agent = OnlineAgent::new(learner, config.common_for(info.algo), spec.obs_dim, &spec.action_low, &spec.action_high, info.seed);
        let progress = Progress { total: info.steps, ..Progress::default() };
        Ok(Trainer::assemble(info, config.clone(), agent, eval_env, out, progress))
    }

    /// The trainer of the run directory `out` at its latest checkpoint: learner, buffer, counters, RNGs and
    /// schedule. Returns the training task's saved state beside it.
    pub fn restore(info: RunInfo, out: &Path, spec: &TaskSpec, eval_env: &'e mut dyn Task, generation: Option<&str>) -> Result<(Trainer<'e>, Option<TaskState>)> {
        let (agent, config, state) = checkpoint::restore_training(&out.join(CHECKPOINT_DIR), spec, generation)?;
        let now = &agent.learner.params().precision;
        if let Some(before) = info.precision.as_ref().filter(|b| b.precision != now.precision) {
            tracing::warn!("{} ran its products in {} ({}) and resumes in {} ({}): it will not continue bit-identically",
                           out.display(), before.precision, before.isa, now.precision, now.isa);
        }
        let mut progress = Progress { total: info.steps, step: agent.env_steps, ..Progress::default() };
        progress.last_eval = state.evaluations.last().map(|e| e.mean);
        let mut trainer = Trainer::assemble(info, config, agent, eval_env, out, progress);
        trainer.in_progress = state.in_progress.iter().map(|&(k, r, l)| (k, (r, l))).collect();
        trainer.episode = state.episode;
        trainer.evaluations = state.evaluations;
        Ok((trainer, state.task))
    }

    fn assemble(info: RunInfo, config: Config, agent: OnlineAgent, eval_env: &'e mut dyn Task, out: &Path, progress: Progress) -> Trainer<'e> {
        let step = agent.env_steps;
        let progress = Progress { learning_starts: agent.common.learning_starts as u64, ..progress };
        Trainer {
            info,
            config,
            agent,
            eval_env,
            checkpoint_dir: out.join(CHECKPOINT_DIR),
            in_progress: BTreeMap::new(),
            episode: 0,
            evaluations: Vec::new(),
            progress,
            window: LossWindow::default(),
            window_start: (Instant::now(), step),
            start: Instant::now(),
        }
    }

    /// One environment step on `stream`: `decision` taken at `obs` led to `step`. Stores the transition and
    /// trains (algorithm §6 after warm-up).
    pub fn observe(&mut self, stream: usize, obs: &[f64], decision: &Decision, step: &Step) -> Result<Outcome> {
        let episode = self.in_progress.entry(stream).or_default();
        episode.0 += step.reward;
        episode.1 += 1;
        let (ret, length) = *episode;
        let t = Transition {
            obs: to_f32(obs),
            action: decision.action.clone(),
            reward: step.reward as f32,
            next_obs: to_f32(&step.obs),
            terminated: step.terminated,
            truncated: step.truncated,
        };
        let losses = self.agent.observe(t)?;
        let mut ended = None;
        if step.terminated || step.truncated {
            ended = Some(EpisodeEnd { stream, episode: self.episode, step: self.agent.env_steps, ret, length });
            self.progress.last_return = Some(ret);
            self.episode += 1;
            self.in_progress.remove(&stream);
        }
        Ok(Outcome { episode: ended, ..self.after_step(losses) })
    }

    /// One gradient step of an offline run, on the buffer as it was filled from a recording.
    pub fn gradient_step(&mut self) -> Result<Outcome> {
        let losses = self.agent.learner.train_step(&self.agent.buffer)?;
        self.agent.env_steps += 1;
        Ok(self.after_step(Some(losses)))
    }

    fn after_step(&mut self, losses: Option<Losses>) -> Outcome {
        if let Some(losses) = losses {
            self.window.add(&losses);
        }
        let n = self.agent.env_steps;
        let mut outcome = Outcome::default();
        // The last window of a run whose length is not a multiple of it is logged too, shorter.
        if n.is_multiple_of(LOSS_WINDOW) || n == self.progress.total {
            let steps_per_s = (n - self.window_start.1) as f64 / self.window_start.0.elapsed().as_secs_f64();
            self.window_start = (Instant::now(), n);
            outcome.losses = Some(LossMeans { step: n, means: self.window.take(), steps_per_s });
        }
        outcome.evaluation_due = n.is_multiple_of(self.config.common.eval_every as u64);
        self.progress.evaluated = false;
        self.progress.step = n;
        self.progress.steps_per_s = n as f64 / self.start.elapsed().as_secs_f64();
        outcome
    }

    /// The evaluation of algorithm §7 at the current step, with the friction diagnostic where the config asks
    /// for it; `on_frame` sees each step of the first `draw_episodes` episodes.
    pub fn evaluate(&mut self, draw_episodes: usize, on_frame: &mut dyn FnMut(&dyn Task)) -> Result<&Evaluation> {
        let n = self.agent.env_steps;
        let t = &self.config.telemetry;
        let keep_states = if self.info.steps >= t.friction_min_run_steps { t.friction_states } else { 0 };
        let watch = Watch { on_frame, draw_episodes, keep_states, seed: n };
        let (episodes, states) = evaluate_watched(&mut self.agent, self.eval_env, self.config.common.eval_episodes, watch)?;
        let returns: Vec<f64> = episodes.iter().map(|e| e.ret).collect();
        let lengths = episodes.iter().map(|e| e.length).collect();
        let (critic, friction) = critic_diagnostics(&mut self.agent, self.eval_env, &states, t.friction_horizon)?;
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        self.progress.last_eval = Some(mean);
        self.progress.evaluated = true;
        self.evaluations.push(Evaluation { step: n, mean, returns, lengths, friction, critic });
        Ok(self.evaluations.last().expect("just pushed"))
    }

    /// The evaluation task's shapes (for the viewer's robot).
    pub fn eval_geoms(&self) -> Vec<crate::envs::Geom> {
        self.eval_env.geoms()
    }

    /// Whether the step just fed wants a checkpoint: after every evaluation, and every `checkpoint_every` steps.
    pub fn checkpoint_due(&self) -> bool {
        self.progress.evaluated || self.info.checkpoint_every.is_some_and(|k| k > 0 && self.agent.env_steps.is_multiple_of(k))
    }

    /// Drops the episode under way (its stream broke): the next step starts a new one.
    pub fn abandon_episode(&mut self, stream: usize) {
        self.in_progress.remove(&stream);
    }

    /// Environment steps so far of the episode under way on `stream`.
    pub fn episode_steps(&self, stream: usize) -> u64 {
        self.in_progress.get(&stream).map_or(0, |e| e.1)
    }

    /// Saves a new checkpoint generation: the learner, the replay buffer and where the trainer stands
    /// (`task`, the training task's state, when the trainer's driver steps it).
    pub fn checkpoint(&mut self, task: Option<TaskState>) -> Result<PathBuf> {
        let in_progress = self.in_progress.iter().map(|(&k, &(r, l))| (k, r, l)).collect();
        let state = TrainerState { episode: self.episode, in_progress, evaluations: self.evaluations.clone(), task };
        checkpoint::save_training(&self.checkpoint_dir, self.info.algo, &self.config, self.info.task_record.as_ref(), &mut self.agent, &state)
    }
}
