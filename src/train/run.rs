//! `fql train`: acting, stepping, training and evaluating in one process, with everything written to a run
//! directory.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::agent::config::Config;
use crate::agent::replay_buffer::Transition;
use crate::agent::matmul::PrecisionSetting;
use crate::agent::{build_learner, Algo, Losses};
use crate::envs::{Step, Task, TaskState};

use crate::msgs::{Header as MsgHeader, Time, TrainingStatus};
use crate::telemetry::recording::StreamRecorder;
use crate::telemetry::viewer::Viewer;
use crate::telemetry::Friction;

use super::agent::{to_f32, Decision, OnlineAgent};
use super::checkpoint::{self, Header};
use super::evaluate::{evaluate_watched, friction, Watch};
use crate::envs::seeds::episode_seed;

/// What a run is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    pub algo: Algo,
    pub task: String,
    pub seed: u64,
    pub steps: u64,
    pub threads: usize,
    pub fql_version: String,
    /// Checkpoint every this many steps besides every evaluation (none: at evaluations only).
    #[serde(default)]
    pub checkpoint_every: Option<u64>,
    /// The recording an offline run trains from (its steps are then gradient steps, no environment steps).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub offline: Option<PathBuf>,
    /// The precision the learner's products ran in and their kernels, as resolved on the machine that
    /// created the run (filled in by [`Run::create`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<crate::agent::matmul::Resolved>,
}

impl RunInfo {
    /// The `run.json` of the run directory `dir`.
    pub fn load(dir: &Path) -> Result<RunInfo> {
        let path = dir.join("run.json");
        let bytes = std::fs::read(&path).with_context(|| format!("{} is not a run directory", dir.display()))?;
        serde_json::from_slice(&bytes).with_context(|| format!("cannot parse {}", path.display()))
    }
}

/// One evaluation, as `evaluations.jsonl` holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub step: u64,
    pub mean: f64,
    pub returns: Vec<f64>,
    /// The friction-angle diagnostic (algorithm §8), where the run measures it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub friction: Option<Friction>,
}

/// What the progress display is told after each environment step.
#[derive(Debug, Clone, Default)]
pub struct Progress {
    pub step: u64,
    pub total: u64,
    pub steps_per_s: f64,
    pub last_return: Option<f64>,
    pub last_eval: Option<f64>,
    /// True on the step whose evaluation just finished.
    pub evaluated: bool,
}

pub struct RunSummary {
    pub evaluations: Vec<Evaluation>,
    pub episodes: u64,
    pub checkpoint: PathBuf,
}

/// Appends JSON lines to a file, flushing each so a killed run loses at most the line being written.
struct JsonLines(std::io::BufWriter<std::fs::File>);

impl JsonLines {
    fn create(path: &Path) -> Result<JsonLines> {
        let f = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        Ok(JsonLines(std::io::BufWriter::new(f)))
    }

    /// Reopens a log for appending after dropping the lines of steps past `step` (a resumed run writes them
    /// again) and any partial last line a killed run left.
    fn resume(path: &Path, step: u64) -> Result<JsonLines> {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        let kept: String = text
            .lines()
            .filter(|l| serde_json::from_str::<serde_json::Value>(l).ok().and_then(|v| v.get("step")?.as_u64()).is_some_and(|s| s <= step))
            .map(|l| format!("{l}\n"))
            .collect();
        crate::atomic_file::write_atomically(path, kept.as_bytes()).with_context(|| format!("cannot rewrite {}", path.display()))?;
        let f = std::fs::OpenOptions::new().append(true).open(path).with_context(|| format!("cannot open {}", path.display()))?;
        Ok(JsonLines(std::io::BufWriter::new(f)))
    }

    fn write(&mut self, value: &impl Serialize) -> Result<()> {
        serde_json::to_writer(&mut self.0, value)?;
        self.0.write_all(b"\n")?;
        self.0.flush()?;
        Ok(())
    }
}

/// Running means of the named losses between two log lines.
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

    fn take(&mut self) -> serde_json::Map<String, serde_json::Value> {
        let means = self.sums.iter().map(|(n, s, c)| (n.to_string(), serde_json::json!(s / *c as f64))).collect();
        self.sums.clear();
        means
    }
}

const LOSS_LOG_EVERY: u64 = 1000;

/// Checkpoints the agent's learner into `dir` as a new generation, with `extras` files beside it.
pub fn save_checkpoint(dir: &Path, algo: Algo, config: &Config, agent: &mut OnlineAgent, extras: &[(&str, Vec<u8>)]) -> Result<PathBuf> {
    let header = Header {
        algo: algo.name().to_string(),
        task: config.task.clone(),
        obs_dim: agent.buffer.obs_dim(),
        action_dim: agent.scale.dim(),
        config: config.to_toml(),
        env_steps: agent.env_steps,
        agent_rng: agent.rng_state(),
    };
    Ok(checkpoint::save(dir, header, agent.learner.as_mut(), extras)?)
}

const BUFFER_FILE: &str = "replay_buffer.bin";
const TRAINER_FILE: &str = "trainer.json";

/// Where the trainer stands, beside the learner in a checkpoint, so that `--resume` continues exactly.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainerState {
    episode: u64,
    /// Return and length so far of each stream's episode under way.
    in_progress: Vec<(usize, f64, u64)>,
    evaluations: Vec<Evaluation>,
    /// The training task's state where the loop goes on (none for the ROS agent, whose task is remote).
    task: Option<TaskState>,
}

/// A run directory being written: the agent, its evaluation environment and its logs. Both the in-process
/// trainer and the ROS agent node feed it one environment step at a time through [`Run::record`].
pub struct Run<'e> {
    pub info: RunInfo,
    pub config: Config,
    pub agent: OnlineAgent,
    eval_env: &'e mut dyn Task,
    checkpoint_dir: PathBuf,
    evaluations_log: JsonLines,
    episodes_log: JsonLines,
    losses_log: JsonLines,
    window: LossWindow,
    window_start: (Instant, u64),
    start: Instant,
    /// Return and length so far of the episode under way on each stream of transitions (one in-process,
    /// one per simulator for the ROS agent).
    in_progress: std::collections::BTreeMap<usize, (f64, u64)>,
    /// Episodes finished.
    pub episode: u64,
    pub evaluations: Vec<Evaluation>,
    pub progress: Progress,
    /// The loss means of the last `losses.jsonl` line.
    pub last_losses: Vec<(String, f64)>,
    /// Returns of the episodes finished since the last [`Run::take_status`].
    recent_returns: Vec<f64>,
    viewer: Option<Viewer>,
    /// The evaluation task's shapes, for the viewer's robot.
    geoms: Vec<crate::envs::Geom>,
    /// Draws the buffer rows of the viewer's action snapshots (apart from the agent's generators, so that
    /// watching a run does not change it).
    snapshot_rng: rand_chacha::ChaCha8Rng,
}

impl<'e> Run<'e> {
    /// Creates `out` with `run.json`, `config.toml` and empty logs, and a fresh agent for `spec`.
    pub fn create(info: &RunInfo, config: &Config, spec: &crate::envs::TaskSpec, eval_env: &'e mut dyn Task, out: &Path) -> Result<Run<'e>> {
        config.validate_for(&spec.name, spec.action_dim)?;
        std::fs::create_dir_all(out).with_context(|| format!("cannot create run directory {}", out.display()))?;
        let learner = build_learner(info.algo, config, spec.obs_dim, spec.action_dim, info.seed)?;
        let info = &RunInfo { precision: Some(learner.params().precision.clone()), ..info.clone() };
        let p = &learner.params().precision;
        tracing::info!("{} on {}: matrix products in {} ({})", info.algo, spec.name, p.precision, p.isa);
        crate::atomic_file::write_atomically(&out.join("run.json"), &serde_json::to_vec_pretty(info)?)?;
        crate::atomic_file::write_atomically(&out.join("config.toml"), config.to_toml().as_bytes())?;
        let agent = OnlineAgent::new(learner, config.common_for(info.algo), spec.obs_dim, &spec.action_low, &spec.action_high, info.seed);
        Ok(Run {
            info: info.clone(),
            config: config.clone(),
            agent,
            eval_env,
            checkpoint_dir: out.join("checkpoint"),
            evaluations_log: JsonLines::create(&out.join("evaluations.jsonl"))?,
            episodes_log: JsonLines::create(&out.join("episodes.jsonl"))?,
            losses_log: JsonLines::create(&out.join("losses.jsonl"))?,
            window: LossWindow::default(),
            window_start: (Instant::now(), 0),
            start: Instant::now(),
            in_progress: Default::default(),
            episode: 0,
            evaluations: Vec::new(),
            progress: Progress { total: info.steps, ..Progress::default() },
            last_losses: Vec::new(),
            recent_returns: Vec::new(),
            viewer: None,
            geoms: Vec::new(),
            snapshot_rng: snapshot_rng(info.seed),
        })
    }

    /// Sends the run's telemetry to a viewer from now on.
    pub fn attach_viewer(&mut self, mut viewer: Viewer) {
        self.geoms = self.eval_env.geoms();
        viewer.robot(&self.geoms);
        self.viewer = Some(viewer);
    }

    /// The training status now (as `/fql/status` carries it), with the episode returns since the last one.
    pub fn take_status(&mut self, dropped: u64) -> TrainingStatus {
        let eval = self.evaluations.last();
        TrainingStatus {
            header: MsgHeader { stamp: Time::now(), frame_id: String::new() },
            step: self.agent.env_steps,
            episode: self.episode,
            episode_returns: std::mem::take(&mut self.recent_returns),
            loss_names: self.last_losses.iter().map(|(n, _)| n.clone()).collect(),
            loss_values: self.last_losses.iter().map(|(_, v)| *v).collect(),
            evaluation_step: eval.map_or(0, |e| e.step),
            evaluation_returns: eval.map_or(Vec::new(), |e| e.returns.clone()),
            steps_per_second: self.progress.steps_per_s,
            dropped_transitions: dropped,
        }
    }

    /// One environment step: `decision` taken at `obs` led to `step`. Stores the transition, trains, logs the
    /// episode if it ended, and evaluates every `eval_every` steps; the caller then saves the checkpoint that
    /// [`Run::checkpoint_due`] asks for (only it knows the training task's state).
    pub fn record(&mut self, obs: &[f64], decision: &Decision, step: &Step) -> Result<()> {
        self.record_from(0, obs, decision, step)
    }

    /// [`Run::record`] for one of several streams of transitions (simulators), each with its own episodes.
    pub fn record_from(&mut self, stream: usize, obs: &[f64], decision: &Decision, step: &Step) -> Result<()> {
        let episode = self.in_progress.entry(stream).or_default();
        episode.0 += step.reward;
        episode.1 += 1;
        let (ep_return, ep_len) = *episode;
        let t = Transition {
            obs: to_f32(obs),
            action: decision.action.clone(),
            reward: step.reward as f32,
            next_obs: to_f32(&step.obs),
            terminated: step.terminated,
            truncated: step.truncated,
        };
        let losses = self.agent.observe(t)?;
        let n = self.agent.env_steps;
        if step.terminated || step.truncated {
            self.episodes_log.write(&serde_json::json!({"step": n, "episode": self.episode, "return": ep_return, "length": ep_len, "stream": stream}))?;
            self.progress.last_return = Some(ep_return);
            self.recent_returns.push(ep_return);
            if let Some(v) = &mut self.viewer {
                v.episode(n, ep_return, ep_len);
            }
            self.episode += 1;
            self.in_progress.remove(&stream);
        }
        self.after_step(losses)
    }

    /// One gradient step of an offline run, on the buffer as it was filled from a recording.
    pub fn train_offline(&mut self) -> Result<()> {
        let losses = self.agent.learner.train_step(&self.agent.buffer)?;
        self.agent.env_steps += 1;
        self.after_step(Some(losses))
    }

    /// What follows every step: losses logged, action snapshots for the viewer, evaluation when due.
    fn after_step(&mut self, losses: Option<Losses>) -> Result<()> {
        if let Some(losses) = losses {
            self.window.add(&losses);
        }
        let n = self.agent.env_steps;
        if n % LOSS_LOG_EVERY == 0 {
            let mut line = self.window.take();
            self.last_losses = line.iter().filter_map(|(k, v)| Some((k.clone(), v.as_f64()?))).collect();
            let sps = (n - self.window_start.1) as f64 / self.window_start.0.elapsed().as_secs_f64();
            self.window_start = (Instant::now(), n);
            if let Some(v) = &mut self.viewer {
                v.losses(n, &self.last_losses, sps);
            }
            line.insert("step".into(), n.into());
            line.insert("steps_per_s".into(), serde_json::json!(sps));
            self.losses_log.write(&line)?;
        }
        if self.viewer.is_some() && n % self.config.telemetry.action_sample_every as u64 == 0 {
            self.snapshot_actions()?;
        }
        self.progress.evaluated = n % self.config.common.eval_every as u64 == 0;
        if self.progress.evaluated {
            let e = self.evaluate()?;
            self.evaluations_log.write(&e)?;
            self.progress.last_eval = Some(e.mean);
            if let Some(v) = &mut self.viewer {
                v.evaluation(n, &e.returns, e.friction);
            }
            self.evaluations.push(e);
        }
        self.progress.step = n;
        self.progress.steps_per_s = n as f64 / self.start.elapsed().as_secs_f64();
        Ok(())
    }

    /// The evaluation of algorithm §7 at the current step, with the friction diagnostic where the config asks
    /// for it, drawing the robot for the viewer.
    fn evaluate(&mut self) -> Result<Evaluation> {
        let n = self.agent.env_steps;
        let t = &self.config.telemetry;
        let keep_states = if self.info.steps >= t.friction_min_run_steps { t.friction_states } else { 0 };
        let (geoms, viewer) = (&self.geoms, &mut self.viewer);
        let draw_episodes = if viewer.is_some() && !geoms.is_empty() { t.robot_episodes } else { 0 };
        let mut on_frame = |task: &dyn Task| {
            if let Some(v) = viewer.as_mut() {
                v.robot_frame(n, geoms, task.geom_poses());
            }
        };
        let watch = Watch { on_frame: &mut on_frame, draw_episodes, keep_states, seed: n };
        let (returns, states) = evaluate_watched(&mut self.agent, self.eval_env, self.config.common.eval_episodes, watch)?;
        let friction = friction(&mut self.agent, self.eval_env, &states, t.friction_horizon)?;
        let mean = returns.iter().sum::<f64>() / returns.len() as f64;
        Ok(Evaluation { step: n, mean, returns, friction })
    }

    /// The paper's Figure 5 for the viewer: a fresh sample of buffer actions and their critic-chosen
    /// background vectors.
    fn snapshot_actions(&mut self) -> Result<()> {
        let buffer = &self.agent.buffer;
        if buffer.is_empty() {
            return Ok(());
        }
        let mut batch = crate::agent::replay_buffer::Batch::default();
        buffer.sample_into(self.config.telemetry.action_sample_size, &mut self.snapshot_rng, &mut batch);
        let Some(background) = self.agent.learner.background(&batch.obs, &batch.action)? else { return Ok(()) };
        let (dim, bins, n) = (buffer.action_dim(), self.config.telemetry.histogram_bins, self.agent.env_steps);
        if let Some(v) = &mut self.viewer {
            v.action_distributions(n, dim, batch.action, background, bins);
        }
        Ok(())
    }

    /// Whether the step just recorded wants a checkpoint: after every evaluation, and every
    /// `checkpoint_every` steps.
    pub fn checkpoint_due(&self) -> bool {
        self.progress.evaluated || self.info.checkpoint_every.is_some_and(|k| k > 0 && self.agent.env_steps % k == 0)
    }

    /// Drops the episode under way (its stream broke): the next step starts a new one.
    pub fn abandon_episode(&mut self, stream: usize) {
        self.in_progress.remove(&stream);
    }

    /// Saves a new checkpoint generation: the learner, the replay buffer and where the trainer stands
    /// (`task`, the training task's state, when the trainer drives it).
    pub fn checkpoint(&mut self, task: Option<TaskState>) -> Result<PathBuf> {
        let in_progress = self.in_progress.iter().map(|(&k, &(r, l))| (k, r, l)).collect();
        let state = TrainerState { episode: self.episode, in_progress, evaluations: self.evaluations.clone(), task };
        let extras = [(BUFFER_FILE, self.agent.buffer.to_bytes()), (TRAINER_FILE, serde_json::to_vec(&state)?)];
        save_checkpoint(&self.checkpoint_dir, self.info.algo, &self.config, &mut self.agent, &extras)
    }

    /// Reopens the run in `out` at its latest checkpoint: learner, buffer, counters, RNGs, logs cut back to
    /// that step. Returns the run and the training task's saved state. `steps` extends the run's length.
    pub fn resume(out: &Path, spec: &crate::envs::TaskSpec, eval_env: &'e mut dyn Task, steps: Option<u64>) -> Result<(Run<'e>, Option<TaskState>)> {
        let mut info = RunInfo::load(out)?;
        if let Some(s) = steps {
            info.steps = s;
            crate::atomic_file::write_atomically(&out.join("run.json"), &serde_json::to_vec_pretty(&info)?)?;
        }
        let checkpoint_dir = out.join("checkpoint");
        let loaded = checkpoint::load(&checkpoint_dir)?;
        let (mut agent, config, _) = restore_loaded(&loaded, spec, None)?;
        let now = &agent.learner.params().precision;
        if let Some(before) = info.precision.as_ref().filter(|b| b.precision != now.precision) {
            tracing::warn!("{} ran its products in {} ({}) and resumes in {} ({}): it will not continue bit-identically",
                           out.display(), before.precision, before.isa, now.precision, now.isa);
        }
        let corrupt = |what: &str, e: String| anyhow::anyhow!("checkpoint {}: {what}: {e}", loaded.path.display());
        let buffer = loaded.extra(BUFFER_FILE)?.ok_or_else(|| corrupt(BUFFER_FILE, "missing: this checkpoint cannot resume training".into()))?;
        agent.buffer = crate::agent::replay_buffer::ReplayBuffer::from_bytes(&buffer, spec.obs_dim, spec.action_dim, config.common.buffer_size)
            .map_err(|e| corrupt(BUFFER_FILE, e))?;
        let state = loaded.extra(TRAINER_FILE)?.ok_or_else(|| corrupt(TRAINER_FILE, "missing".into()))?;
        let state: TrainerState = serde_json::from_slice(&state).map_err(|e| corrupt(TRAINER_FILE, e.to_string()))?;
        let step = agent.env_steps;
        tracing::info!("resuming {} at step {step} of {}", out.display(), info.steps);
        let mut progress = Progress { total: info.steps, step, ..Progress::default() };
        progress.last_eval = state.evaluations.last().map(|e| e.mean);
        let run = Run {
            config,
            agent,
            eval_env,
            checkpoint_dir,
            evaluations_log: JsonLines::resume(&out.join("evaluations.jsonl"), step)?,
            episodes_log: JsonLines::resume(&out.join("episodes.jsonl"), step)?,
            losses_log: JsonLines::resume(&out.join("losses.jsonl"), step)?,
            window: LossWindow::default(),
            window_start: (Instant::now(), step),
            start: Instant::now(),
            in_progress: state.in_progress.iter().map(|&(k, r, l)| (k, (r, l))).collect(),
            episode: state.episode,
            evaluations: state.evaluations,
            progress,
            last_losses: Vec::new(),
            recent_returns: Vec::new(),
            viewer: None,
            geoms: Vec::new(),
            snapshot_rng: snapshot_rng(info.seed ^ step),
            info,
        };
        Ok((run, state.task))
    }

    /// The last checkpoint, then the summary; the viewer gets what is still queued.
    pub fn finish(mut self, task: Option<TaskState>) -> Result<RunSummary> {
        let checkpoint = self.checkpoint(task)?;
        if let Some(v) = self.viewer.take() {
            v.close();
        }
        Ok(RunSummary { evaluations: self.evaluations, episodes: self.episode, checkpoint })
    }
}

fn snapshot_rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand::SeedableRng::seed_from_u64(seed ^ 0xF16_5)
}

/// Where a run's telemetry goes besides its files.
#[derive(Default)]
pub struct Outputs {
    pub viewer: Option<Viewer>,
    /// Records the run's observations, actions, joint states and statuses as the nodes would publish them.
    pub recorder: Option<crate::telemetry::recording::Recorder>,
}

/// Trains for `info.steps` environment steps, evaluating every `eval_every` steps, writing into `out`:
/// `run.json`, `config.toml`, `evaluations.jsonl`, `episodes.jsonl`, `losses.jsonl` and `checkpoint/`.
pub fn train(
    info: &RunInfo,
    config: &Config,
    env: &mut dyn Task,
    eval_env: &mut dyn Task,
    out: &Path,
    outputs: Outputs,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<RunSummary> {
    let spec = env.spec().clone();
    let mut run = Run::create(info, config, &spec, eval_env, out)?;
    let obs = env.reset(episode_seed(info.seed, 0))?;
    let recorder = run.with_outputs(outputs, env);
    drive(run, env, obs, recorder, on_progress)
}

/// Continues the run in `out` from its latest checkpoint to its length (or to `steps`), exactly as if it
/// had never stopped.
pub fn resume(
    out: &Path,
    env: &mut dyn Task,
    eval_env: &mut dyn Task,
    steps: Option<u64>,
    outputs: Outputs,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<RunSummary> {
    let spec = env.spec().clone();
    let (mut run, task) = Run::resume(out, &spec, eval_env, steps)?;
    let recorder = run.with_outputs(outputs, env);
    if run.info.offline.is_some() {
        anyhow::ensure!(recorder.is_none(), "an offline run steps no simulator: there is nothing to record");
        return train_offline_loop(run, on_progress);
    }
    let task = task.context("the checkpoint holds no training task state (made by fql_agent?): it cannot resume fql train")?;
    env.restore_state(&task)?;
    drive(run, env, task.obs.clone(), recorder, on_progress)
}

impl Run<'_> {
    fn with_outputs(&mut self, outputs: Outputs, env: &dyn Task) -> Option<StreamRecorder> {
        if let Some(v) = outputs.viewer {
            self.attach_viewer(v);
        }
        let session = Time::now().as_nanos() ^ self.info.seed.rotate_left(32);
        outputs.recorder.map(|r| StreamRecorder::new(r, env.spec().joint_names.clone(), session))
    }

    /// Environment steps so far of the episode under way on `stream`.
    fn episode_steps(&self, stream: usize) -> u64 {
        self.in_progress.get(&stream).map_or(0, |e| e.1)
    }
}

fn drive(mut run: Run<'_>, env: &mut dyn Task, mut obs: Vec<f64>, mut recorder: Option<StreamRecorder>, on_progress: &mut dyn FnMut(&Progress)) -> Result<RunSummary> {
    anyhow::ensure!(env.spec().name == run.config.task, "the run is of {}, not {}", run.config.task, env.spec().name);
    let mut t = run.episode_steps(0) as u32;
    let mut stamp = match &mut recorder {
        Some(r) => r.observation(env, &obs, 0.0, false, false, run.episode, t)?,
        None => Time::default(),
    };
    while run.agent.env_steps < run.info.steps {
        let d = run.agent.act(&obs, true)?;
        if let Some(r) = &mut recorder {
            r.action(stamp, &d.env_action, d.q)?;
        }
        let s = env.step(&d.env_action)?;
        let episode = run.episode;
        run.record(&obs, &d, &s)?;
        t += 1;
        if let Some(r) = &mut recorder {
            stamp = r.observation(env, &s.obs, s.reward, s.terminated, s.truncated, episode, t)?;
        }
        obs = if s.terminated || s.truncated {
            let obs = env.reset(episode_seed(run.info.seed, run.episode))?;
            t = 0;
            if let Some(r) = &mut recorder {
                stamp = r.observation(env, &obs, 0.0, false, false, run.episode, 0)?;
            }
            obs
        } else {
            s.obs
        };
        if let Some(r) = &mut recorder {
            if run.progress.evaluated || run.agent.env_steps % LOSS_LOG_EVERY == 0 {
                r.status(&run.take_status(0))?;
            }
        }
        if run.checkpoint_due() {
            run.checkpoint(Some(env.save_state()))?;
        }
        on_progress(&run.progress);
    }
    if let Some(r) = recorder {
        r.finish()?;
    }
    let state = env.save_state();
    run.finish(Some(state))
}

/// Offline (batch) training, BCQ's own setting: fills the replay buffer from the transitions of a recording
/// and trains `info.steps` gradient steps on it without stepping a simulator; evaluation still runs
/// `eval_env` every `eval_every` gradient steps.
pub fn train_offline(
    info: &RunInfo,
    config: &Config,
    recording: &Path,
    eval_env: &mut dyn Task,
    out: &Path,
    viewer: Option<Viewer>,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<RunSummary> {
    let spec = eval_env.spec().clone();
    let data = super::offline::load(recording, &spec)?;
    anyhow::ensure!(data.transitions.len() >= config.common.batch_size.min(2), "recording {} holds {} transitions: too few to train on", recording.display(), data.transitions.len());
    let mut run = Run::create(info, config, &spec, eval_env, out)?;
    for t in &data.transitions {
        run.agent.buffer.push(t);
    }
    tracing::info!("offline: {} transitions from {} in the replay buffer ({})", data.transitions.len(), recording.display(), data.summary());
    if let Some(v) = viewer {
        run.attach_viewer(v);
    }
    train_offline_loop(run, on_progress)
}

fn train_offline_loop(mut run: Run<'_>, on_progress: &mut dyn FnMut(&Progress)) -> Result<RunSummary> {
    while run.agent.env_steps < run.info.steps {
        run.train_offline()?;
        if run.checkpoint_due() {
            run.checkpoint(None)?;
        }
        on_progress(&run.progress);
    }
    run.finish(None)
}

/// A learner restored from a checkpoint for a task, refusing one made for another task, algorithm or size.
pub fn restore_agent(path: &Path, spec: &crate::envs::TaskSpec) -> Result<(OnlineAgent, Config, Algo)> {
    restore_loaded(&checkpoint::load(path)?, spec, None)
}

/// [`restore_agent`], its products in `precision` instead of the checkpoint's setting (a policy server's
/// choice; the weights are f32 either way).
pub fn restore_agent_in(path: &Path, spec: &crate::envs::TaskSpec, precision: Option<PrecisionSetting>) -> Result<(OnlineAgent, Config, Algo)> {
    restore_loaded(&checkpoint::load(path)?, spec, precision)
}

fn restore_loaded(loaded: &checkpoint::Loaded, spec: &crate::envs::TaskSpec, precision: Option<PrecisionSetting>) -> Result<(OnlineAgent, Config, Algo)> {
    let algo: Algo = loaded.manifest.algo.parse().map_err(anyhow::Error::msg)?;
    loaded.check_fits(algo.name(), &spec.name, spec.obs_dim, spec.action_dim)?;
    let mut config = loaded.manifest.config().context("checkpoint config")?;
    match precision {
        Some(p) => config.common.precision = p,
        // A checkpoint made with `precision = "bf16"` still loads where bf16 cannot run: its weights are f32.
        None if config.common.precision == PrecisionSetting::Bf16 => {
            if let Err(e) = crate::agent::matmul::resolve(PrecisionSetting::Bf16) {
                tracing::warn!("{}: made in bf16, loaded in f32 ({e})", loaded.path.display());
                config.common.precision = PrecisionSetting::F32;
            }
        }
        None => {}
    }
    let mut learner = build_learner(algo, &config, spec.obs_dim, spec.action_dim, 0)?;
    loaded.restore(learner.as_mut())?;
    let mut agent = OnlineAgent::new(learner, config.common_for(algo), spec.obs_dim, &spec.action_low, &spec.action_high, 0);
    agent.env_steps = loaded.manifest.env_steps;
    agent.restore_rng(&loaded.manifest.agent_rng);
    Ok((agent, config, algo))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::RandomPolicy;
    use crate::envs::point::PointReach;
    use crate::envs::seeds::EVAL_SEED_BASE;

    const EPISODE: usize = 25;

    fn point_config() -> Config {
        let mut c = Config::for_task(crate::envs::TaskId::Hopper);
        c.task = crate::envs::point::NAME.to_string();
        c.fql.hidden = 64;
        c.fql.cvae_hidden = 64;
        c.fql.candidates = 16;
        c.fql.target_candidates = 4;
        c.fql.critic_lr = 1e-3;
        c.fql.tau = 0.005;
        c.fql.beta = 0.5;
        c.common.batch_size = 64;
        c.common.learning_starts = 500;
        c.common.eval_every = 1000;
        c.common.eval_episodes = 10;
        for t in [&mut c.td3, &mut c.ddpg] {
            t.hidden = vec![64, 64];
            t.learning_starts = 500;
        }
        c.ddpg.actor_lr = 3e-4;
        c.sac.hidden = vec![64, 64];
        c.sac.learning_starts = 500;
        c
    }

    fn run(seed: u64, steps: u64, out: &Path) -> RunSummary {
        run_algo(Algo::Fql, seed, steps, out)
    }

    fn run_algo(algo: Algo, seed: u64, steps: u64, out: &Path) -> RunSummary {
        run_with(algo, seed, steps, out, &point_config()).unwrap()
    }

    fn run_with(algo: Algo, seed: u64, steps: u64, out: &Path, config: &Config) -> Result<RunSummary> {
        let info = RunInfo { algo, task: crate::envs::point::NAME.into(), seed, steps, threads: 1, fql_version: "test".into(), checkpoint_every: None, offline: None, precision: None };
        let (mut env, mut eval_env) = (PointReach::new(EPISODE), PointReach::new(EPISODE));
        train(&info, config, &mut env, &mut eval_env, out, Outputs::default(), &mut |_| {})
    }

    /// Each baseline learns the task through the same trainer, and its checkpoint reloads to the same acts.
    #[test]
    fn the_baselines_learn_to_reach_and_reload_exactly() {
        let random = random_policy_return();
        for algo in [Algo::Td3, Algo::Sac, Algo::Ddpg] {
            let dir = tempfile::tempdir().unwrap();
            let summary = run_algo(algo, 3, 3000, dir.path());
            let last = summary.evaluations.last().unwrap().mean;
            assert!(last > -7.0, "{algo} after 3000 steps: {last} (random {random}); evaluations {:?}",
                    summary.evaluations.iter().map(|e| e.mean).collect::<Vec<_>>());
            let spec = PointReach::new(EPISODE).spec().clone();
            let (mut a, _, restored) = restore_agent(&dir.path().join("checkpoint"), &spec).unwrap();
            assert_eq!(restored, algo);
            let (mut b, _, _) = restore_agent(&dir.path().join("checkpoint"), &spec).unwrap();
            for obs in [[0.3, -0.4], [-1.0, 0.5]] {
                assert_eq!(a.act(&obs, false).unwrap(), b.act(&obs, false).unwrap());
            }
            let losses = std::fs::read_to_string(dir.path().join("losses.jsonl")).unwrap();
            assert!(losses.lines().last().unwrap().contains("\"critic\""), "{losses}");
        }
    }

    fn random_policy_return() -> f64 {
        let mut env = PointReach::new(EPISODE);
        let mut policy = RandomPolicy::new(&env, 0);
        let mut total = 0.0;
        for i in 0..10 {
            env.reset(EVAL_SEED_BASE + i).unwrap();
            for _ in 0..EPISODE {
                total += env.step(&policy.act()).unwrap().reward;
            }
        }
        total / 10.0
    }

    /// FQL learns in each precision; run.json says which ran. Where the CPU has no AMX, bf16 is refused
    /// with the reason and `auto` runs f32 (said in the test's output).
    #[test]
    fn fql_learns_to_reach_in_f32_and_bf16() {
        use crate::agent::matmul::{resolve, Precision, PrecisionSetting};
        let random = random_policy_return();
        let bf16 = resolve(PrecisionSetting::Bf16);
        for setting in [PrecisionSetting::F32, PrecisionSetting::Bf16] {
            let dir = tempfile::tempdir().unwrap();
            let mut config = point_config();
            config.common.precision = setting;
            let summary = match (run_with(Algo::Fql, 3, 3000, dir.path(), &config), &bf16) {
                (Err(e), Err(_)) if setting == PrecisionSetting::Bf16 => {
                    println!("no AMX here: bf16 refused ({e:#}); auto falls back to f32");
                    assert!(format!("{e:#}").contains("bf16 is not available"), "{e:#}");
                    assert_eq!(resolve(PrecisionSetting::Auto).unwrap().precision, Precision::F32);
                    continue;
                }
                (r, _) => r.unwrap(),
            };
            let last = summary.evaluations.last().unwrap().mean;
            assert!(last > -7.0, "{setting:?}: FQL after 3000 steps: {last} (random {random}); evaluations {:?}",
                    summary.evaluations.iter().map(|e| e.mean).collect::<Vec<_>>());
            let info = RunInfo::load(dir.path()).unwrap();
            let ran = info.precision.expect("run.json records the precision");
            assert_eq!(ran.precision, if setting == PrecisionSetting::F32 { Precision::F32 } else { Precision::Bf16 });
            let manifest = checkpoint::load(&dir.path().join("checkpoint")).unwrap().manifest;
            assert_eq!(manifest.precision, Some(ran));
            // A policy server may run a checkpoint in the other precision: the weights are f32 either way.
            let spec = PointReach::new(EPISODE).spec().clone();
            let other = if setting == PrecisionSetting::F32 { PrecisionSetting::Auto } else { PrecisionSetting::F32 };
            let (mut served, _, _) = restore_agent_in(&dir.path().join("checkpoint"), &spec, Some(other)).unwrap();
            assert_eq!(served.learner.params().precision, resolve(other).unwrap());
            assert!(served.act(&[0.3, -0.4], false).unwrap().env_action.iter().all(|a| a.is_finite()));
        }
    }

    #[test]
    fn fql_learns_to_reach() {
        let dir = tempfile::tempdir().unwrap();
        let summary = run(3, 3000, dir.path());
        let random = random_policy_return();
        let last = summary.evaluations.last().unwrap().mean;
        // Random pushes wander (≈ -25 per episode); walking straight to the origin scores ≈ -1.5.
        assert!(random < -12.0, "random policy {random}");
        assert!(last > -7.0, "FQL after 3000 steps: {last} (random {random}); evaluations {:?}",
                summary.evaluations.iter().map(|e| e.mean).collect::<Vec<_>>());
        for f in ["run.json", "config.toml", "evaluations.jsonl", "episodes.jsonl", "losses.jsonl"] {
            assert!(dir.path().join(f).is_file(), "{f}");
        }
        let evals = std::fs::read_to_string(dir.path().join("evaluations.jsonl")).unwrap();
        assert_eq!(evals.lines().count(), 3);
        let losses = std::fs::read_to_string(dir.path().join("losses.jsonl")).unwrap();
        assert!(losses.lines().last().unwrap().contains("\"kl_salient\""));
    }

    #[test]
    fn same_seed_same_run() {
        let (a, b, c) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let ra = run(11, 1200, a.path());
        let rb = run(11, 1200, b.path());
        let rc = run(12, 1200, c.path());
        assert_eq!(ra.evaluations, rb.evaluations);
        let read = |d: &Path| std::fs::read(d.join("checkpoint").join(std::fs::read_to_string(d.join("checkpoint/LATEST")).unwrap()).join("model.safetensors")).unwrap();
        assert_eq!(read(a.path()), read(b.path()), "bit-identical networks");
        assert_ne!(ra.evaluations, rc.evaluations);
    }

    #[test]
    fn a_resumed_run_ends_bit_identical_to_an_uninterrupted_one() {
        let (whole, split) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        // 1100 steps: stopped at 700 (mid-episode, between evaluations, losses window half full), resumed.
        let a = run(21, 1100, whole.path());
        run(21, 700, split.path());
        let (mut env, mut eval_env) = (PointReach::new(EPISODE), PointReach::new(EPISODE));
        let b = resume(split.path(), &mut env, &mut eval_env, Some(1100), Outputs::default(), &mut |_| {}).unwrap();
        assert_eq!(a.evaluations, b.evaluations);
        assert_eq!(a.episodes, b.episodes);
        let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
        assert_eq!(read(whole.path(), "checkpoint/step-0000001100/model.safetensors"), read(split.path(), "checkpoint/step-0000001100/model.safetensors"), "bit-identical networks");
        assert_eq!(read(whole.path(), "checkpoint/step-0000001100/replay_buffer.bin"), read(split.path(), "checkpoint/step-0000001100/replay_buffer.bin"));
        for log in ["episodes.jsonl", "evaluations.jsonl"] {
            assert_eq!(read(whole.path(), log), read(split.path(), log), "{log}");
        }
        // A corrupted buffer file is refused by name.
        let gen = split.path().join("checkpoint/step-0000001100/replay_buffer.bin");
        let mut bytes = std::fs::read(&gen).unwrap();
        bytes[100] ^= 1;
        std::fs::write(&gen, bytes).unwrap();
        let (mut env, mut eval_env) = (PointReach::new(EPISODE), PointReach::new(EPISODE));
        let err = resume(split.path(), &mut env, &mut eval_env, Some(1200), Outputs::default(), &mut |_| {}).err().unwrap();
        assert!(format!("{err:#}").contains("replay_buffer.bin"), "{err:#}");
    }
}
