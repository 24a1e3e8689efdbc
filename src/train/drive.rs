//! The drivers of `fql train`: online, in process (the trainer steps the task itself and records what the
//! nodes would publish), and offline (gradient steps on a recording's transitions, BCQ's own setting). The
//! ROS agent node (`nodes::agent`) is the third driver, fed by simulators over DDS.

use std::path::Path;

use anyhow::{Context, Result};

use crate::agent::config::Config;
use crate::envs::seeds::episode_seed;
use crate::envs::Task;
use crate::msgs::Time;
use crate::telemetry::recording::{Recorder, StreamRecorder};
use crate::telemetry::viewer::Viewer;

use super::run_dir::{Resume, RunInfo, RunSummary};
use super::trainer::{Progress, LOSS_WINDOW};
use super::training::Training;

/// Where a run's telemetry goes besides its run directory.
#[derive(Default)]
pub struct Outputs {
    pub viewer: Option<Viewer>,
    /// Records the run's observations, actions, joint states and statuses as the nodes would publish them.
    pub recorder: Option<Recorder>,
}

/// Trains for `info.steps` environment steps, evaluating every `eval_every` steps, writing into `out`:
/// `run.json`, `config.toml`, `evaluations.jsonl`, `episodes.jsonl`, `losses.jsonl` and `checkpoint/`.
pub fn online(
    info: &RunInfo,
    config: &Config,
    env: &mut dyn Task,
    eval_env: &mut dyn Task,
    out: &Path,
    outputs: Outputs,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<RunSummary> {
    let spec = env.spec().clone();
    let mut run = Training::create(info, config, &spec, eval_env, out)?;
    let obs = env.reset(episode_seed(info.seed, 0))?;
    let recorder = wire(&mut run, outputs, env);
    step_task(run, env, obs, recorder, on_progress)
}

/// Continues the run in `out` from its latest checkpoint to its length (or to `resume.steps`), exactly as if
/// it had never stopped.
pub fn resumed(
    out: &Path,
    env: &mut dyn Task,
    eval_env: &mut dyn Task,
    resume: &Resume,
    outputs: Outputs,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<RunSummary> {
    let spec = env.spec().clone();
    let (mut run, task) = Training::resume(out, &spec, eval_env, resume)?;
    let recorder = wire(&mut run, outputs, env);
    if run.trainer.info.offline.is_some() {
        anyhow::ensure!(recorder.is_none(), "an offline run steps no simulator: there is nothing to record");
        return gradient_steps(run, on_progress);
    }
    let task = task.context("the checkpoint holds no training task state (made by fql_agent?): it cannot resume fql train")?;
    env.restore_state(&task)?;
    step_task(run, env, task.obs.clone(), recorder, on_progress)
}

/// Offline (batch) training: fills the replay buffer from the transitions of a recording and trains
/// `info.steps` gradient steps on it without stepping a simulator; evaluation still runs `eval_env` every
/// `eval_every` gradient steps.
pub fn offline(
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
    let mut run = Training::create(info, config, &spec, eval_env, out)?;
    for t in &data.transitions {
        run.trainer.agent.buffer.push(t);
    }
    tracing::info!("offline: {} transitions from {} in the replay buffer ({})", data.transitions.len(), recording.display(), data.summary());
    if let Some(v) = viewer {
        run.attach_viewer(v);
    }
    gradient_steps(run, on_progress)
}

/// Attaches the viewer; the recorder comes back for the loop that steps the task.
fn wire(run: &mut Training<'_>, outputs: Outputs, env: &dyn Task) -> Option<StreamRecorder> {
    if let Some(v) = outputs.viewer {
        run.attach_viewer(v);
    }
    let session = Time::now().as_nanos() ^ run.trainer.info.seed.rotate_left(32);
    outputs.recorder.map(|r| StreamRecorder::new(r, env.spec().joint_names.clone(), session))
}

/// The online loop: act, step the task, feed the step, record, reset at episode ends, checkpoint when due.
fn step_task(mut run: Training<'_>, env: &mut dyn Task, mut obs: Vec<f64>, mut recorder: Option<StreamRecorder>, on_progress: &mut dyn FnMut(&Progress)) -> Result<RunSummary> {
    anyhow::ensure!(env.spec().name == run.trainer.config.task, "the run is of {}, not {}", run.trainer.config.task, env.spec().name);
    let mut t = run.trainer.episode_steps(0) as u32;
    let mut stamp = match &mut recorder {
        Some(r) => r.observation(env, &obs, 0.0, false, false, run.trainer.episode, t)?,
        None => Time::default(),
    };
    while run.trainer.agent.env_steps < run.trainer.info.steps {
        let d = run.trainer.agent.act(&obs, true)?;
        if let Some(r) = &mut recorder {
            r.action(stamp, &d.env_action, d.q)?;
        }
        let s = env.step(&d.env_action)?;
        let episode = run.trainer.episode;
        run.step(&obs, &d, &s)?;
        t += 1;
        if let Some(r) = &mut recorder {
            stamp = r.observation(env, &s.obs, s.reward, s.terminated, s.truncated, episode, t)?;
        }
        obs = if s.terminated || s.truncated {
            let obs = env.reset(episode_seed(run.trainer.info.seed, run.trainer.episode))?;
            t = 0;
            if let Some(r) = &mut recorder {
                stamp = r.observation(env, &obs, 0.0, false, false, run.trainer.episode, 0)?;
            }
            obs
        } else {
            s.obs
        };
        if let Some(r) = &mut recorder {
            if run.trainer.progress.evaluated || run.trainer.agent.env_steps.is_multiple_of(LOSS_WINDOW) {
                r.status(&run.status(0))?;
            }
        }
        if let Some(signal) = super::interrupt::requested() {
            run.checkpoint(Some(env.save_state()))?;
            return Err(super::interrupt::Interrupted { signal, step: run.trainer.agent.env_steps }.into());
        }
        if run.checkpoint_due() {
            run.checkpoint(Some(env.save_state()))?;
        }
        on_progress(&run.trainer.progress);
    }
    if let Some(r) = recorder {
        r.finish()?;
    }
    let state = env.save_state();
    run.finish(Some(state))
}

fn gradient_steps(mut run: Training<'_>, on_progress: &mut dyn FnMut(&Progress)) -> Result<RunSummary> {
    while run.trainer.agent.env_steps < run.trainer.info.steps {
        run.gradient_step()?;
        if let Some(signal) = super::interrupt::requested() {
            run.checkpoint(None)?;
            return Err(super::interrupt::Interrupted { signal, step: run.trainer.agent.env_steps }.into());
        }
        if run.checkpoint_due() {
            run.checkpoint(None)?;
        }
        on_progress(&run.trainer.progress);
    }
    run.finish(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::Algo;
    use crate::train::checkpoint::{self, restore_agent, restore_agent_in};
    use crate::train::run_dir::RunInfo;
    use crate::envs::RandomPolicy;
    use crate::envs::point::PointReach;
    use crate::envs::seeds::EVAL_SEED_BASE;

    const EPISODE: usize = 25;

    fn point_config() -> Config {
        let mut c = crate::test_support::point_config(64);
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
        let info = RunInfo::new(algo, crate::envs::point::NAME, seed, steps, 1);
        let (mut env, mut eval_env) = (PointReach::new(EPISODE), PointReach::new(EPISODE));
        online(&info, config, &mut env, &mut eval_env, out, Outputs::default(), &mut |_| {})
    }

    /// Every learner's critic is measured against true returns (FQL's also gives the friction angle), and
    /// measuring changes nothing of the run.
    #[test]
    fn critic_diagnostics_measure_every_learner_without_changing_its_run() {
        let mut measured = point_config();
        measured.telemetry.friction_min_run_steps = 0;
        measured.telemetry.friction_states = 4;
        measured.telemetry.friction_horizon = 10;
        for algo in [Algo::Fql, Algo::Td3] {
            let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
            let on = run_with(algo, 5, 1000, a.path(), &measured).unwrap();
            let off = run_with(algo, 5, 1000, b.path(), &point_config()).unwrap();
            let (e_on, e_off) = (on.evaluations.last().unwrap(), off.evaluations.last().unwrap());
            assert_eq!(e_on.returns, e_off.returns, "{algo}");
            let read = |d: &Path| std::fs::read(d.join("checkpoint/step-0000001000/model.safetensors")).unwrap();
            assert_eq!(read(a.path()), read(b.path()), "{algo}: the diagnostics changed training");
            assert!(e_off.critic.is_none() && e_off.friction.is_none());
            let c = e_on.critic.expect("every learner's critic is measured");
            assert_eq!(c.states, 4);
            assert!(c.bias.is_finite() && c.abs >= c.bias.abs() && c.true_return.is_finite(), "{c:?}");
            match (algo, e_on.friction) {
                (Algo::Fql, Some(f)) => assert_eq!(f.e_h, c.abs),
                (Algo::Fql, None) => panic!("FQL has background vectors: the friction angle is measured"),
                (_, f) => assert!(f.is_none(), "{algo} has no background vectors: {f:?}"),
            }
            let logged = std::fs::read_to_string(a.path().join("evaluations.jsonl")).unwrap();
            assert!(logged.contains("\"critic\":{\"bias\""), "{logged}");
        }
    }

    /// One state, a one-step horizon: the critic's error is `Q1(s, π(s)) − (r + γ·Q1(s', π(s')))`, computed
    /// here by hand.
    #[test]
    fn the_critic_error_is_q_minus_the_bootstrapped_return() {
        let dir = tempfile::tempdir().unwrap();
        run_algo(Algo::Td3, 2, 800, dir.path());
        let spec = PointReach::new(EPISODE).spec().clone();
        let (mut agent, config, _) = restore_agent(&dir.path().join("checkpoint"), &spec).unwrap();
        let mut env = PointReach::new(EPISODE);
        env.reset(3).unwrap();
        env.step(&[0.2, -0.1]).unwrap();
        let state = env.save_state();
        let d = agent.act(&state.obs, false).unwrap();
        let s = env.step(&d.env_action).unwrap();
        let next = agent.act(&s.obs, false).unwrap();
        let g = s.reward + config.common.gamma * next.q.unwrap() as f64;
        let want = d.q.unwrap() as f64 - g;
        let (c, f) = crate::train::evaluate::critic_diagnostics(&mut agent, &mut env, &[state], 1).unwrap();
        let c = c.unwrap();
        assert!(f.is_none());
        assert!((c.bias - want).abs() < 1e-9, "{} against {want}", c.bias);
        assert!((c.true_return - g).abs() < 1e-9);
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
            total += crate::envs::play_episode(&mut env, EVAL_SEED_BASE + i, |_, _| Ok::<_, crate::envs::EnvError>(policy.act()), |_| {}).unwrap().ret;
        }
        total / 10.0
    }

    /// FQL learns in each precision; run.json says which ran. Where oneDNN has no bf16 product, bf16 is
    /// refused with the reason and `auto` runs f32 (said in the test's output).
    #[test]
    fn fql_learns_to_reach_in_f32_and_bf16() {
        use crate::nn::matmul::{resolve, Precision, PrecisionSetting};
        let random = random_policy_return();
        let bf16 = resolve(PrecisionSetting::Bf16);
        for setting in [PrecisionSetting::F32, PrecisionSetting::Bf16] {
            let dir = tempfile::tempdir().unwrap();
            let mut config = point_config();
            config.common.precision = setting;
            let summary = match (run_with(Algo::Fql, 3, 3000, dir.path(), &config), &bf16) {
                (Err(e), Err(_)) if setting == PrecisionSetting::Bf16 => {
                    println!("no bf16 product here: bf16 refused ({e:#}); auto falls back to f32");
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
        let b = resumed(split.path(), &mut env, &mut eval_env, &Resume { steps: Some(1100), ..Resume::default() }, Outputs::default(), &mut |_| {}).unwrap();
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
        let err = resumed(split.path(), &mut env, &mut eval_env, &Resume { steps: Some(1200), ..Resume::default() }, Outputs::default(), &mut |_| {}).err().unwrap();
        assert!(format!("{err:#}").contains("replay_buffer.bin"), "{err:#}");
    }
}
