//! `fql bench ros`: what ROS 2 costs. (a) Serve-mode latency from publishing an observation to receiving its
//! action, over DDS, beside the agent's own acting time measured in-process; (b) lockstep training throughput
//! over DDS as a ratio to `fql train` in-process, same task, seed and config, measured one after the other.
//!
//! Both start DDS, so they run inside a private network namespace holding only `lo`: the command creates
//! one, re-runs itself inside it, and removes it afterwards.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use super::dds;
use crate::msgs::{Action, Header, Observation, Time};
use crate::agent::config::Config;
use crate::agent::Algo;
use crate::envs::{GymTask, Task, TaskId, TaskOptions};
use crate::train::run_dir::RunInfo;
use crate::train::training::Training;

const NETNS_ENV: &str = "FQL_BENCH_NETNS";

pub struct RosBench {
    pub task: TaskId,
    /// Observation → action over DDS, milliseconds, sorted.
    pub round_trips_ms: Vec<f64>,
    /// The agent's acting alone (128 candidates), milliseconds, sorted.
    pub act_ms: Vec<f64>,
    /// Its three unsure scores for each action alone, in-process, milliseconds, sorted.
    pub assess_ms: Vec<f64>,
    /// Observation → action over DDS with no unsure scores (`--when-unsure off`), milliseconds, sorted.
    pub round_trips_off_ms: Vec<f64>,
    /// A robot's joint state (and odometry) published → its command received, over DDS (`--joint-states`,
    /// one command per state), milliseconds, sorted.
    pub state_round_trips_ms: Vec<f64>,
    pub train_steps: u64,
    pub dds_seconds: f64,
    pub in_process_seconds: f64,
}

pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Puts the running benchmark command inside a private network namespace. Outside one, re-runs this very
/// command (same executable and arguments) inside a fresh namespace, removes it afterwards and returns
/// `None`: the child has printed the figures. Inside, returns the executable, beside which `fql_sim` and
/// `fql_agent` live, and the caller measures.
pub fn in_private_netns() -> Result<Option<PathBuf>> {
    let exe = std::env::current_exe().context("cannot find the running executable")?;
    if std::env::var_os(NETNS_ENV).is_some() {
        return Ok(Some(exe));
    }
    let args: Vec<String> = std::env::args().skip(1).collect();
    let name = format!("fql-bench-{}", std::process::id());
    let ip = |a: &[&str]| -> Result<()> {
        let o = Command::new("ip").args(a).output().context("cannot run ip (iproute2) to make a network namespace")?;
        if !o.status.success() {
            bail!("ip {}: {}", a.join(" "), String::from_utf8_lossy(&o.stderr).trim());
        }
        Ok(())
    };
    ip(&["netns", "add", &name])?;
    let result = (|| -> Result<()> {
        ip(&["-n", &name, "link", "set", "lo", "up"])?;
        let status = Command::new("ip").args(["netns", "exec", &name]).arg(&exe).args(&args).env(NETNS_ENV, &name).status()?;
        if !status.success() {
            bail!("the benchmark failed inside network namespace {name}");
        }
        Ok(())
    })();
    let _ = ip(&["netns", "del", &name]);
    result.map(|_| None)
}

fn sibling(exe: &Path, name: &str) -> PathBuf {
    exe.with_file_name(name)
}

/// Stops a node as Ctrl-C would, and reaps it.
fn interrupt(child: &mut std::process::Child) {
    // SAFETY: kill(2) on our own child's pid; the worst outcome is an error return, ignored.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let _ = child.wait();
}

/// Measures both figures; `exe` is the running `fql`, beside which `fql_sim` and `fql_agent` live.
pub fn run(exe: &Path, task: TaskId, round_trips: usize, warmup: u64, train: u64) -> Result<RosBench> {
    let dir = tempfile_dir()?;
    let (checkpoint, act_ms, assess_ms) = served_checkpoint(task, &dir.join("serve"), round_trips)?;
    let serve = |extra: &[&str]| {
        Command::new(sibling(exe, "fql_agent"))
            .args(["--env", &task.to_string(), "--mode", "serve", "--checkpoint"])
            .arg(&checkpoint)
            .args(extra)
            .stdout(std::process::Stdio::null())
            .spawn()
            .context("cannot start fql_agent")
    };
    // With the unsure scores (the default) and without, one after the other, halves interleaved.
    let (mut round_trips_ms, mut round_trips_off_ms) = (Vec::new(), Vec::new());
    for _ in 0..2 {
        for (extra, into) in [(&[][..], &mut round_trips_ms), (&["--when-unsure", "off"][..], &mut round_trips_off_ms)] {
            let mut agent = serve(extra)?;
            let rtt = round_trip_times(task, round_trips.div_ceil(2));
            interrupt(&mut agent);
            into.extend(rtt?);
        }
    }
    // (a') The same on a robot's own topics: joint states in, Float64MultiArray commands out.
    let mut robot = vec!["--joint-states", "/bench/joint_states", "--control-rate", "0", "--state-timeout", "60", "--command-topic", "/bench/commands"];
    if GymTask::new(task, TaskOptions::default())?.base_body().is_some() {
        robot.extend(["--odometry", "/bench/odom"]);
    }
    let mut agent = serve(&robot)?;
    let state_rtt = state_round_trip_times(task, round_trips);
    interrupt(&mut agent);
    let state_round_trips_ms = sorted(state_rtt?);

    let train_steps = warmup + train;
    let (dds_seconds, in_process_seconds) = lockstep_against_in_process(exe, task, &dir, warmup, train_steps)?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(RosBench {
        task,
        round_trips_ms: sorted(round_trips_ms),
        act_ms,
        assess_ms,
        round_trips_off_ms: sorted(round_trips_off_ms),
        state_round_trips_ms,
        train_steps,
        dds_seconds,
        in_process_seconds,
    })
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(f64::total_cmp);
    v
}

/// (a) A checkpoint to serve, written in `dir` (fresh weights act exactly as fast as trained ones), with a
/// buffer of random steps as large as a trained run's calibration uses; and its acting and scoring times
/// in-process, milliseconds, sorted.
fn served_checkpoint(task: TaskId, dir: &Path, round_trips: usize) -> Result<(PathBuf, Vec<f64>, Vec<f64>)> {
    let spec = GymTask::new(task, TaskOptions::default())?.spec().clone();
    let mut eval_env = GymTask::new(task, TaskOptions::default())?;
    let info = RunInfo::new(Algo::Fql, &task.to_string(), 0, 0, 1);
    let mut run = Training::create(&info, &Config::for_task(task), &spec, &mut eval_env, dir)?;
    let mut env = GymTask::new(task, TaskOptions::default())?;
    fill_with_random_steps(&mut run.trainer.agent, &mut env, 2 * crate::agent::unsure::REFERENCE_STATES)?;
    let obs = env.reset(1)?;
    let agent = &mut run.trainer.agent;
    agent.calibration = crate::agent::unsure::Calibration::build(agent)?;
    let (mut act_ms, mut assess_ms) = (Vec::new(), Vec::new());
    for i in 0..round_trips.min(1000) + 20 {
        let t = Instant::now();
        let d = agent.act(&obs, false)?;
        let acted = t.elapsed();
        agent.assess(&obs, &d)?.context("the bench's model is calibrated")?;
        if i >= 20 {
            act_ms.push(acted.as_secs_f64() * 1e3);
            assess_ms.push((t.elapsed() - acted).as_secs_f64() * 1e3);
        }
    }
    Ok((run.checkpoint(None)?, sorted(act_ms), sorted(assess_ms)))
}

/// (b) `total` lockstep steps over DDS, then in-process, same seed and config, in runs under `dir`; each timed
/// from its start to its final checkpoint, seconds.
fn lockstep_against_in_process(exe: &Path, task: TaskId, dir: &Path, warmup: u64, total: u64) -> Result<(f64, f64)> {
    let sets = ["--set".to_string(), format!("common.learning_starts={warmup}"), "--set".into(), format!("common.eval_every={}", total + 1)];
    let t = Instant::now();
    let mut sim = Command::new(sibling(exe, "fql_sim")).args(["--env", &task.to_string(), "--seed", "0"]).stdout(std::process::Stdio::null()).spawn()?;
    let agent = Command::new(sibling(exe, "fql_agent"))
        .args(["--env", &task.to_string(), "--seed", "0", "--steps", &total.to_string(), "--out"])
        .arg(dir.join("dds"))
        .args(&sets)
        .stdout(std::process::Stdio::null())
        .status();
    let dds_seconds = t.elapsed().as_secs_f64();
    interrupt(&mut sim);
    if !agent?.success() {
        bail!("fql_agent failed in the lockstep run");
    }
    let t = Instant::now();
    let inproc = Command::new(exe)
        .args(["train", "--env", &task.to_string(), "--seed", "0", "--steps", &total.to_string(), "--out"])
        .arg(dir.join("inproc"))
        .args(&sets)
        .stdout(std::process::Stdio::null())
        .status()?;
    let in_process_seconds = t.elapsed().as_secs_f64();
    if !inproc.success() {
        bail!("fql train failed");
    }
    Ok((dds_seconds, in_process_seconds))
}

/// Puts `n` transitions of uniformly random actions in `env` into the agent's buffer (no training).
fn fill_with_random_steps(agent: &mut crate::agent::online_agent::OnlineAgent, env: &mut GymTask, n: usize) -> Result<()> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut obs = env.reset(2)?;
    for episode in 3.. {
        if agent.buffer.len() >= n {
            break;
        }
        loop {
            let action: Vec<f32> = (0..agent.scale.dim()).map(|_| rng.random_range(-1.0f32..=1.0)).collect();
            let step = env.step(&agent.scale.to_env(&action))?;
            let to = |v: &[f64]| crate::agent::online_agent::to_f32(v);
            agent.buffer.push(&crate::agent::replay_buffer::Transition {
                obs: to(&obs), action, reward: step.reward as f32, next_obs: to(&step.obs), terminated: step.terminated, truncated: step.truncated,
            });
            obs = step.obs;
            if step.terminated || step.truncated || agent.buffer.len() >= n {
                obs = env.reset(episode)?;
                break;
            }
        }
    }
    Ok(())
}

fn tempfile_dir() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("fql-bench-ros-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// Plays the simulator: publishes an observation, waits for the action that answers it, `n` times.
fn round_trip_times(task: TaskId, n: usize) -> Result<Vec<f64>> {
    let context = dds::context()?;
    let mut node = dds::node(&context, "", "fql_bench", ros2_client::NodeOptions::new())?;
    let topics = dds::Topics::new("")?;
    let obs_pub = dds::publisher::<Observation>(&mut node, &topics.observation)?;
    let act_sub = dds::subscription::<Action>(&mut node, &topics.action)?;
    let mut env = GymTask::new(task, TaskOptions::default())?;
    let mut obs = env.reset(0)?;
    let mut times = Vec::with_capacity(n);
    let session = rand::random::<u64>();
    let (mut episode, mut step) = (0u64, 0u32);
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut i = 0;
    // The first answers include discovery; they are discarded.
    let discard = 20;
    while times.len() < n {
        if Instant::now() > deadline {
            bail!("no answer from fql_agent within 60 s ({} round trips done)", times.len());
        }
        let stamp = Time { sec: 1, nanosec: i };
        i += 1;
        let msg = Observation { header: Header::at(stamp), observation: obs.clone(), episode, step, session, ..Default::default() };
        let sent = Instant::now();
        obs_pub.publish(msg).map_err(|e| anyhow::anyhow!("publish: {e:?}"))?;
        let answer = loop {
            match act_sub.take() {
                Ok(Some((a, _))) if a.header.stamp == stamp => break Some(a),
                Ok(Some(_)) => continue,
                Ok(None) if sent.elapsed() > Duration::from_millis(500) => break None,
                Ok(None) => std::thread::sleep(Duration::from_micros(20)),
                Err(e) => bail!("take: {e:?}"),
            }
        };
        let Some(a) = answer else { continue };
        if i as usize > discard {
            times.push(sent.elapsed().as_secs_f64() * 1e3);
        }
        let s = env.step(&a.action)?;
        step += 1;
        obs = s.obs;
        if s.terminated || s.truncated {
            // The episode's last observation, as fql_sim sends it (the agent answers none): without it the
            // next episode's reset would read as a broken stream.
            let last = Observation {
                header: Header::at(Time { sec: 2, nanosec: i }),
                observation: obs.clone(), reward: s.reward, terminated: s.terminated, truncated: s.truncated, episode, step, session,
            };
            obs_pub.publish(last).map_err(|e| anyhow::anyhow!("publish: {e:?}"))?;
            episode += 1;
            step = 0;
            obs = env.reset(episode)?;
        }
    }
    Ok(times)
}

/// Plays a robot: publishes its joint state (and odometry), waits for the command it brings, `n` times.
fn state_round_trip_times(task: TaskId, n: usize) -> Result<Vec<f64>> {
    use crate::msgs::{Float64MultiArray, JointState, Odometry};
    let context = dds::context()?;
    let mut node = dds::node(&context, "", "fql_bench_robot", ros2_client::NodeOptions::new())?;
    let joints_pub = dds::publisher::<JointState>(&mut node, "/bench/joint_states")?;
    let odom_pub = dds::publisher::<Odometry>(&mut node, "/bench/odom")?;
    let command_sub = dds::subscription::<Float64MultiArray>(&mut node, "/bench/commands")?;
    let mut sim = super::sim::SimCore::new(GymTask::new(task, TaskOptions::default())?, 0, rand::random())?;
    let mut times = Vec::with_capacity(n);
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut sent_states = 0usize;
    while times.len() < n {
        if Instant::now() > deadline {
            bail!("no command from fql_agent within 60 s ({} round trips done)", times.len());
        }
        // Commands answering earlier states (a late one after a resend) are not this state's.
        while let Ok(Some(_)) = command_sub.take() {}
        let stamp = sim.current().header.stamp;
        if let Some(odom) = sim.odometry(stamp) {
            odom_pub.publish(odom).map_err(|e| anyhow::anyhow!("publish: {e:?}"))?;
        }
        let sent = Instant::now();
        joints_pub.publish(sim.joint_state(stamp)).map_err(|e| anyhow::anyhow!("publish: {e:?}"))?;
        sent_states += 1;
        let command = loop {
            match command_sub.take() {
                Ok(Some((c, _))) => break Some(c),
                Ok(None) if sent.elapsed() > Duration::from_millis(500) => break None,
                Ok(None) => std::thread::sleep(Duration::from_micros(20)),
                Err(e) => bail!("take: {e:?}"),
            }
        };
        let Some(c) = command else { continue };
        // The first answers include discovery; they are discarded.
        if sent_states > 20 {
            times.push(sent.elapsed().as_secs_f64() * 1e3);
        }
        let action = sim.check(&c.data).map_err(|e| anyhow::anyhow!("the agent's command: {e}"))?;
        sim.step(&action)?;
    }
    Ok(times)
}

/// Environment steps per second that one agent collects from `n` lockstep simulators over DDS (uniform
/// warm-up actions, so the figure is the transport's and the simulators', not the learner's), for each `n`.
pub fn sims(exe: &Path, task: TaskId, counts: &[usize], steps: u64) -> Result<Vec<(usize, f64)>> {
    let dir = tempfile_dir()?;
    let mut out = Vec::new();
    for &n in counts {
        let names: Vec<String> = (0..n).map(|i| format!("/sim{i}")).collect();
        let mut children = Vec::new();
        for (i, ns) in names.iter().enumerate() {
            children.push(
                Command::new(sibling(exe, "fql_sim"))
                    .args(["--env", &task.to_string(), "--seed", &i.to_string(), "--namespace", ns])
                    .stdout(std::process::Stdio::null())
                    .spawn()?,
            );
        }
        let run_dir = dir.join(format!("sims-{n}"));
        let sets = ["--set".to_string(), format!("common.learning_starts={}", steps + 1), "--set".into(), format!("common.eval_every={}", steps + 1)];
        let t = Instant::now();
        let status = Command::new(sibling(exe, "fql_agent"))
            .args(["--env", &task.to_string(), "--sims", &names.join(","), "--steps", &steps.to_string(), "--out"])
            .arg(&run_dir)
            .args(&sets)
            .stdout(std::process::Stdio::null())
            .status();
        let seconds = t.elapsed().as_secs_f64();
        for c in &mut children {
            interrupt(c);
        }
        if !status?.success() {
            bail!("fql_agent failed with {n} simulators");
        }
        out.push((n, steps as f64 / seconds));
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(out)
}
