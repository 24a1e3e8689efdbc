//! A training run being written: the trainer wired to the sinks of what it does — the run directory's logs,
//! the Rerun viewer, and the status `/fql/status` carries (and recordings hold). The in-process driver
//! (`fql train`), the offline driver and the ROS agent node feed it steps; none of them handles a sink.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::agent::config::Config;
use crate::envs::{Step, Task, TaskSpec, TaskState};
use crate::msgs::{Header, Time, TrainingStatus};
use crate::telemetry::viewer::Viewer;
use crate::telemetry::ActionHistograms;

use crate::agent::online_agent::Decision;
use super::run_dir::{Evaluation, Resume, RunInfo, RunLogs, RunSummary, CONFIG_FILE};
use super::trainer::{EpisodeEnd, LossMeans, Outcome, Trainer};

pub struct Training<'e> {
    pub trainer: Trainer<'e>,
    logs: RunLogs,
    viewer: Option<ViewerSink>,
    status: StatusSink,
}

impl<'e> Training<'e> {
    /// Creates the run directory `out` (`run.json`, `config.toml`, empty logs) and a fresh trainer for `spec`;
    /// a directory that already holds a run is refused, every byte of it kept.
    pub fn create(info: &RunInfo, config: &Config, spec: &TaskSpec, eval_env: &'e mut dyn Task, out: &Path) -> Result<Training<'e>> {
        super::run_dir::refuse_existing(out)?;
        let trainer = Trainer::new(info, config, spec, eval_env, out)?;
        std::fs::create_dir_all(out).with_context(|| format!("cannot create run directory {}", out.display()))?;
        trainer.info.save(out)?;
        crate::atomic_file::write_atomically(&out.join(CONFIG_FILE), config.to_toml().as_bytes())?;
        Ok(Training { trainer, logs: RunLogs::create(out)?, viewer: None, status: StatusSink::default() })
    }

    /// Reopens the run in `out` at its latest checkpoint, its logs cut back to that step, with what `resume`
    /// may change applied (and saved in `run.json`) or refused. Returns the training task's saved state
    /// beside it.
    pub fn resume(out: &Path, spec: &TaskSpec, eval_env: &'e mut dyn Task, resume: &Resume) -> Result<(Training<'e>, Option<TaskState>)> {
        let info = RunInfo::load(out)?;
        let (mut trainer, task) = Trainer::restore(info, out, spec, eval_env, resume.from_generation.as_deref())?;
        let step = trainer.agent.env_steps;
        let mut changes = trainer.info.apply_resume(resume, step)?;
        if let Some(generation) = &resume.from_generation {
            let aside = crate::train::checkpoint::go_back_to(&out.join(crate::train::run_dir::CHECKPOINT_DIR), generation)?;
            changes.push(format!("from the older generation {generation} (step {step}){}", if aside.is_empty() { String::new() } else { format!(", newer ones set aside as {}", aside.join(", ")) }));
        }
        if !changes.is_empty() {
            trainer.info.save(out)?;
            trainer.progress.total = trainer.info.steps;
            tracing::info!("{}: {}", out.display(), changes.join(", "));
        }
        tracing::info!("resuming {} at step {step} of {}", out.display(), trainer.info.steps);
        let logs = RunLogs::reopen_at(out, step)?;
        Ok((Training { trainer, logs, viewer: None, status: StatusSink::default() }, task))
    }

    /// Sends the run's telemetry to a viewer from now on.
    pub fn attach_viewer(&mut self, viewer: Viewer) {
        self.viewer = Some(ViewerSink::new(viewer, &self.trainer));
    }

    /// One environment step on stream 0; see [`Training::step_from`].
    pub fn step(&mut self, obs: &[f64], decision: &Decision, step: &Step) -> Result<()> {
        self.step_from(0, obs, decision, step)
    }

    /// One environment step on `stream` (one per simulator): `decision` taken at `obs` led to `step`. Trains,
    /// tells the sinks, and evaluates when due; the caller then saves the checkpoint that
    /// [`Training::checkpoint_due`] asks for (only it knows the training task's state).
    pub fn step_from(&mut self, stream: usize, obs: &[f64], decision: &Decision, step: &Step) -> Result<()> {
        let outcome = self.trainer.observe(stream, obs, decision, step)?;
        self.dispatch(outcome)
    }

    /// One gradient step of an offline run.
    pub fn gradient_step(&mut self) -> Result<()> {
        let outcome = self.trainer.gradient_step()?;
        self.dispatch(outcome)
    }

    fn dispatch(&mut self, outcome: Outcome) -> Result<()> {
        if let Some(e) = &outcome.episode {
            self.logs.episode(e.step, e.episode, e.ret, e.length, e.stream)?;
            self.status.episode(e);
            if let Some(v) = &mut self.viewer {
                v.viewer.episode(e.step, e.ret, e.length);
            }
        }
        if let Some(l) = &outcome.losses {
            self.logs.losses(l.step, &l.means, l.steps_per_s)?;
            self.status.losses(l);
            if let Some(v) = &mut self.viewer {
                v.viewer.losses(l.step, &l.means, l.steps_per_s);
            }
        }
        if let Some(snapshot) = action_snapshot(&mut self.trainer)? {
            let bins = self.trainer.config.telemetry.histogram_bins;
            let counts = ActionHistograms::count(snapshot.step, snapshot.dim, &snapshot.buffer, &snapshot.background, bins);
            self.logs.actions(&counts)?;
            if let Some(v) = &mut self.viewer {
                v.viewer.action_distributions(counts, snapshot.dim, snapshot.buffer, snapshot.background);
            }
        }
        if outcome.evaluation_due {
            let e = match &mut self.viewer {
                Some(v) => v.evaluate(&mut self.trainer)?,
                None => self.trainer.evaluate(0, &mut |_| {})?,
            };
            self.logs.evaluation(e)?;
            if let Some(v) = &mut self.viewer {
                v.viewer.evaluation(e.step, &e.returns, e.friction, e.critic);
            }
        }
        Ok(())
    }

    pub fn checkpoint_due(&self) -> bool {
        self.trainer.checkpoint_due()
    }

    pub fn checkpoint(&mut self, task: Option<TaskState>) -> Result<PathBuf> {
        self.trainer.checkpoint(task)
    }

    /// The training status now, with the episode returns finished since the last one.
    pub fn status(&mut self, dropped: u64) -> TrainingStatus {
        self.status.take(&self.trainer, dropped)
    }

    /// The last checkpoint, then the summary; the viewer gets what is still queued.
    pub fn finish(mut self, task: Option<TaskState>) -> Result<RunSummary> {
        let checkpoint = self.trainer.checkpoint(task)?;
        if let Some(v) = self.viewer.take() {
            v.viewer.close();
        }
        Ok(RunSummary { evaluations: self.trainer.evaluations, episodes: self.trainer.episode, checkpoint })
    }
}

/// The Rerun viewer as a sink: episodes, losses and evaluations as they come, the robot drawn during
/// evaluations, and the paper's Figure 5 (buffer actions against their background vectors).
struct ViewerSink {
    viewer: Viewer,
    /// The evaluation task's shapes.
    geoms: Vec<crate::envs::Geom>,
}

impl ViewerSink {
    fn new(mut viewer: Viewer, trainer: &Trainer<'_>) -> ViewerSink {
        let geoms = trainer.eval_geoms();
        viewer.robot(&geoms);
        ViewerSink { viewer, geoms }
    }

    /// The trainer's evaluation, the robot drawn in its first `robot_episodes` episodes.
    fn evaluate<'t>(&mut self, trainer: &'t mut Trainer<'_>) -> Result<&'t Evaluation> {
        let (n, draw) = (trainer.agent.env_steps, if self.geoms.is_empty() { 0 } else { trainer.config.telemetry.robot_episodes });
        let (viewer, geoms) = (&mut self.viewer, &self.geoms);
        trainer.evaluate(draw, &mut |task: &dyn Task| viewer.robot_frame(n, geoms, task.geom_poses()))
    }
}

/// Buffer actions and the background vectors step 1 would choose for them, drawn at one step.
struct ActionSnapshot {
    step: u64,
    dim: usize,
    buffer: Vec<f32>,
    background: Vec<f32>,
}

/// Every `telemetry.action_sample_every` steps, for a learner with background vectors (FQL), a snapshot of
/// `action_sample_size` buffer actions and their backgrounds. The rows are drawn by a generator seeded from
/// the run's seed and the step alone, apart from the agent's, so that neither logging nor watching changes
/// the run, and a resumed run logs the same snapshots.
fn action_snapshot(trainer: &mut Trainer<'_>) -> Result<Option<ActionSnapshot>> {
    let t = &trainer.config.telemetry;
    let (every, size) = (t.action_sample_every as u64, t.action_sample_size);
    let agent = &mut trainer.agent;
    let step = agent.env_steps;
    if !step.is_multiple_of(every) || agent.buffer.is_empty() {
        return Ok(None);
    }
    let mut rng: rand_chacha::ChaCha8Rng = rand::SeedableRng::seed_from_u64(trainer.info.seed ^ step.rotate_left(32) ^ 0xF165);
    let mut batch = crate::agent::replay_buffer::Batch::default();
    agent.buffer.sample_into(size, &mut rng, &mut batch);
    let Some(background) = agent.learner.background(&batch.obs, &batch.action)? else { return Ok(None) };
    Ok(Some(ActionSnapshot { step, dim: agent.buffer.action_dim(), buffer: batch.action, background }))
}

/// What `/fql/status` says: the last window's loss means and the episodes finished since the last status.
#[derive(Default)]
struct StatusSink {
    last_losses: Vec<(String, f64)>,
    recent_returns: Vec<f64>,
}

impl StatusSink {
    fn episode(&mut self, e: &EpisodeEnd) {
        self.recent_returns.push(e.ret);
    }

    fn losses(&mut self, l: &LossMeans) {
        self.last_losses = l.means.clone();
    }

    fn take(&mut self, trainer: &Trainer<'_>, dropped: u64) -> TrainingStatus {
        let eval = trainer.evaluations.last();
        TrainingStatus {
            header: Header::at(Time::now()),
            step: trainer.agent.env_steps,
            episode: trainer.episode,
            episode_returns: std::mem::take(&mut self.recent_returns),
            loss_names: self.last_losses.iter().map(|(n, _)| n.clone()).collect(),
            loss_values: self.last_losses.iter().map(|(_, v)| *v).collect(),
            evaluation_step: eval.map_or(0, |e| e.step),
            evaluation_returns: eval.map_or(Vec::new(), |e| e.returns.clone()),
            steps_per_second: trainer.progress.steps_per_s,
            dropped_transitions: dropped,
        }
    }
}
