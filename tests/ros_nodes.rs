//! The ROS 2 nodes end to end over real DDS, each test inside its own network namespace holding only `lo`:
//! lockstep training learns bit-identically to `fql train` (FQL and a baseline); the simulator refuses, clips and counts bad
//! actions from a foreign peer and keeps going; a served policy drives the real-time simulator, which falls
//! back to the zero action when the agent vanishes.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::{bin, enter_netns, Child, Netns};
use fql::nodes::dds;
use fql::msgs::{Action, Observation, RosType};

use common::stats_json;
use common::SMALL_RUN_SETTINGS as TRAIN_ARGS;

fn same_files(a: &Path, b: &Path, names: &[&str]) {
    for n in names {
        let (x, y) = (std::fs::read(a.join(n)).unwrap(), std::fs::read(b.join(n)).unwrap());
        assert!(x == y, "{n} differs between {} and {}", a.display(), b.display());
    }
}

#[test]
fn lockstep_training_over_dds_equals_the_in_process_trainer() {
    let dir = tempfile::tempdir().unwrap();
    let ns = Netns::new("lock");
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--json", "--env", "Hopper-v4", "--seed", "5"]));
    let agent_dir = dir.path().join("agent");
    let mut agent = Child::spawn(
        ns.command(bin("fql_agent"))
            .args(["--json", "--env", "Hopper-v4", "--seed", "5", "--steps", "300", "--out", agent_dir.to_str().unwrap()])
            .args(TRAIN_ARGS)
            .env("FQL_PROGRESS_EVERY", "0.2"),
    );
    let out = agent.wait(300);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // Off a terminal the main job's progress comes as INFO lines (steps of the total, rate, returns, times),
    // and a clean start and stop log no warning and no error.
    let log = String::from_utf8_lossy(&out.stderr);
    let progress: Vec<&str> = log.lines().filter(|l| l.contains(" INFO ") && l.contains("/300 (") && l.contains(" steps/s, episode return ")).collect();
    assert!(progress.len() >= 2 && progress.iter().any(|l| l.contains(", ETA ")) && log.contains("elapsed 0:0"), "{log}");
    assert!(log.contains("step 300: evaluation mean return"), "{log}");
    assert!(!log.lines().any(|l| l.contains(" WARN ") || l.contains(" ERROR ")), "{log}");
    let text = String::from_utf8_lossy(&out.stdout);
    let agent_stats = stats_json(&out);
    assert!(agent_stats["transitions"] == 300 && agent_stats["dropped"] == 0 && agent_stats["refused"] == 0, "{text}");
    // The simulator waits in lockstep for another agent; SIGINT stops it cleanly with its counts.
    assert!(sim.is_running());
    let sim_out = sim.interrupt(10);
    assert!(sim_out.status.success(), "{}", String::from_utf8_lossy(&sim_out.stderr));
    let sim_log = String::from_utf8_lossy(&sim_out.stderr);
    assert!(!sim_log.lines().any(|l| l.contains(" WARN ") || l.contains(" ERROR ")), "{sim_log}");
    let stats = stats_json(&sim_out);
    assert!(stats["steps"].as_u64().unwrap() >= 300, "{stats}");
    assert_eq!(stats["refused"], 0);

    let inproc = dir.path().join("inproc");
    common::small_run(&inproc, 5);
    // Same transitions, same learning: the episodes, the evaluation and the weights are bit-identical.
    same_files(&inproc, &agent_dir, &["episodes.jsonl", "evaluations.jsonl"]);
    same_files(&inproc.join("checkpoint/step-0000000300"), &agent_dir.join("checkpoint/step-0000000300"), &["model.safetensors"]);
}

/// `--algo` reaches the node: SAC trained over DDS in lockstep learns bit-identically to `fql train --algo sac`.
#[test]
fn a_baseline_learns_over_dds_as_in_process() {
    let dir = tempfile::tempdir().unwrap();
    let ns = Netns::new("algo");
    let settings = ["--algo", "sac", "--seed", "6", "--steps", "300", "--set", "sac.learning_starts=200", "--set", "sac.hidden=[32, 32]",
                    "--set", "common.eval_every=300", "--set", "common.eval_episodes=1"];
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--json", "--env", "Hopper-v4", "--seed", "6"]));
    let agent_dir = dir.path().join("agent");
    let mut agent = Child::spawn(ns.command(bin("fql_agent")).args(["--json", "--env", "Hopper-v4", "--out", agent_dir.to_str().unwrap()]).args(settings));
    let out = agent.wait(300);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    sim.interrupt(10);
    let inproc = dir.path().join("inproc");
    let o = std::process::Command::new(bin("fql")).args(["train", "--env", "Hopper-v4", "--out", inproc.to_str().unwrap()]).args(settings).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(agent_dir.join("run.json")).unwrap()).unwrap();
    assert_eq!(run["algo"], "sac");
    same_files(&inproc, &agent_dir, &["episodes.jsonl", "evaluations.jsonl"]);
    same_files(&inproc.join("checkpoint/step-0000000300"), &agent_dir.join("checkpoint/step-0000000300"), &["model.safetensors"]);
}

/// A message that is not an Action, published as one: it must not decode, and must not stop the simulator.
#[derive(Debug, serde::Serialize)]
struct Garbage {
    bytes: u8,
}

impl RosType for Garbage {
    const PACKAGE: &'static str = Action::PACKAGE;
    const NAME: &'static str = Action::NAME;
    const DEFINITION: &'static str = Action::DEFINITION;
}

fn wait_for<T: serde::de::DeserializeOwned + 'static>(sub: &ros2_client::Subscription<T>, secs: u64, mut pick: impl FnMut(&T) -> bool) -> T {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while Instant::now() < deadline {
        match sub.take() {
            Ok(Some((m, _))) if pick(&m) => return m,
            Ok(_) => std::thread::sleep(Duration::from_millis(5)),
            Err(e) => panic!("take: {e:?}"),
        }
    }
    panic!("no matching message within {secs} s");
}

#[test]
fn the_simulator_survives_bad_actions_from_a_foreign_peer() {
    if !enter_netns("the_simulator_survives_bad_actions_from_a_foreign_peer") {
        return;
    }
    let mut sim = Child::spawn(
        std::process::Command::new(bin("fql_sim"))
            .args(["--json", "--env", "Hopper-v4", "--seed", "1", "--republish", "0.2"]),
    );
    let context = dds::context().unwrap();
    let mut node = dds::node(&context, "", "foreign_peer", ros2_client::NodeOptions::new()).unwrap();
    let topics = dds::Topics::new("").unwrap();
    let obs_sub = dds::subscription::<Observation>(&mut node, &topics.observation).unwrap();
    let act_pub = dds::publisher::<Action>(&mut node, &topics.action).unwrap();
    let garbage_pub = dds::publisher::<Garbage>(&mut node, &topics.action).unwrap();

    // The simulator re-publishes its first observation until someone answers.
    let first = wait_for(&obs_sub, 30, |o| o.step == 0);
    assert_eq!(first.observation.len(), 11);
    let answer = |o: &Observation, action: Vec<f64>| Action { header: o.header.clone(), action, q: 0.0 };
    // Wrong length, NaN, infinity, an answer to no observation, undecodable bytes: none steps the simulator.
    act_pub.publish(answer(&first, vec![0.0; 2])).unwrap();
    act_pub.publish(answer(&first, vec![0.0, f64::NAN, 0.0])).unwrap();
    act_pub.publish(answer(&first, vec![f64::INFINITY, 0.0, 0.0])).unwrap();
    let mut stale = first.header.clone();
    stale.stamp.nanosec = stale.stamp.nanosec.wrapping_add(1);
    act_pub.publish(Action { header: stale, action: vec![0.0; 3], q: 0.0 }).unwrap();
    garbage_pub.publish(Garbage { bytes: 7 }).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let still = wait_for(&obs_sub, 10, |_| true);
    assert_eq!((still.episode, still.step), (0, 0), "a bad action stepped the simulator");
    // An out-of-bounds action is clipped and applied.
    act_pub.publish(answer(&first, vec![3.0, -3.0, 0.5])).unwrap();
    let next = wait_for(&obs_sub, 10, |o| o.step == 1);
    assert_eq!(next.session, first.session);
    // A good action after all that steps it again.
    act_pub.publish(answer(&next, vec![0.1, 0.1, 0.1])).unwrap();
    wait_for(&obs_sub, 10, |o| o.step == 2);
    assert!(sim.is_running());
    drop(act_pub);
    drop(garbage_pub);
    drop(obs_sub);
    let out = sim.interrupt(10);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stats = stats_json(&out);
    assert_eq!(stats["steps"], 2, "{stats}");
    assert_eq!(stats["refused"], 3, "{stats}");
    assert_eq!(stats["clipped"], 1, "{stats}");
    assert!(stats["stale"].as_u64().unwrap() >= 1, "{stats}");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("undecodable"), "{log}");
}

#[test]
fn a_served_policy_drives_the_realtime_simulator_and_its_loss_is_survived() {
    let dir = tempfile::tempdir().unwrap();
    // A small trained checkpoint to serve.
    let run = dir.path().join("run");
    common::small_run(&run, 0);

    let ns = Netns::new("serve");
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--json", "--env", "Hopper-v4", "--mode", "realtime", "--action-timeout", "0.3"]));
    let mut agent = Child::spawn(
        ns.command(bin("fql_agent")).args(["--json", "--env", "Hopper-v4", "--mode", "serve", "--checkpoint", run.join("checkpoint").to_str().unwrap()]),
    );
    std::thread::sleep(Duration::from_secs(6));
    assert!(agent.is_running() && sim.is_running());
    let agent_out = agent.interrupt(10);
    assert!(agent_out.status.success(), "{}", String::from_utf8_lossy(&agent_out.stderr));
    let served = String::from_utf8_lossy(&agent_out.stdout).to_string();
    // The agent answered observations and learned nothing.
    let served_stats = stats_json(&agent_out);
    assert!(served_stats["observations"].as_u64().unwrap() > 0 && served_stats["transitions"].as_u64().is_some(), "{served}");
    std::thread::sleep(Duration::from_secs(2));
    let out = sim.interrupt(10);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stats = stats_json(&out);
    let steps = stats["steps"].as_u64().unwrap();
    let timeouts = stats["timeout_steps"].as_u64().unwrap();
    // 125 steps/s for about 8 s: most driven by the policy, the last two seconds by the zero action.
    assert!(steps > 300, "{stats}");
    assert!(timeouts > 100 && timeouts < steps, "{stats}");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("applying the zero action"), "{log}");
}

#[test]
fn the_training_launch_script_stops_both_nodes_on_a_signal_with_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("launched");
    let ns = Netns::new("launch");
    let script = common::repo().join("launch_scripts/train.sh");
    // Warm-up only (uniform actions), so steps come fast; the run would last far longer than the test.
    let mut launched = Child::spawn(
        ns.command(&script).args(["Hopper-v4", "--steps", "10000000", "--out", out.to_str().unwrap(), "--set", "common.learning_starts=10000000"]),
    );
    let deadline = Instant::now() + Duration::from_secs(60);
    while !out.join("episodes.jsonl").metadata().is_ok_and(|m| m.len() > 0) {
        assert!(Instant::now() < deadline, "no episode finished through the launched nodes");
        std::thread::sleep(Duration::from_millis(200));
    }
    // SIGTERM (a terminal's Ctrl-C reaches every process of the group; a script run in the background has
    // SIGINT ignored by the shell that started it, so the test sends what a service manager sends).
    let pid = launched.0.as_ref().unwrap().id() as i32;
    unsafe { libc::kill(pid, libc::SIGTERM) };
    let o = launched.wait(30);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let left = std::process::Command::new("pgrep").arg("-f").arg(out.to_str().unwrap()).output().unwrap();
    assert!(left.stdout.is_empty(), "nodes left running: {}", String::from_utf8_lossy(&left.stdout));
    let latest = std::fs::read_to_string(out.join("checkpoint/LATEST")).unwrap();
    assert!(latest.starts_with("step-") && latest.trim() != "step-0000000000", "{latest}");
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(log.contains("fql_sim stopping") && log.contains("fql_agent stopping"), "{log}");
}

#[test]
fn the_serve_launch_script_serves_a_checkpoint_until_a_signal() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("served");
    common::small_run(&run, 0);
    let ns = Netns::new("serve-sh");
    // The run directory itself, as `fql_agent --checkpoint` takes it; the task is the checkpoint's own. The
    // simulator records what it publishes and takes (docs/served_video.sh renders such a recording).
    let recording = dir.path().join("served.mcap");
    // And perturbs its episodes (a push on the torso every 50 to 100 steps).
    let perturb = dir.path().join("pushes.toml");
    std::fs::write(&perturb, "[push]\nforce = [-20.0, 20.0]\ndirection = [1, 0, 0]\nevery = [50, 100]\n").unwrap();
    let served = serve_for(&ns, &[run.as_os_str(), "--record-sim".as_ref(), recording.as_os_str(), "--perturb".as_ref(), perturb.as_os_str()], 4);
    assert!(served.log.contains("perturbing every episode: {\"push\":{\"force\":[-20.0,20.0]"), "{}", served.log);
    let left = std::process::Command::new("pgrep").arg("-f").arg(run.to_str().unwrap()).output().unwrap();
    assert!(left.stdout.is_empty(), "nodes left running: {}", String::from_utf8_lossy(&left.stdout));
    // The simulator's counts, as the sentence a person reads at the end: most of ~4 s at 125 Hz driven by
    // the served policy.
    let line = served.sim.as_str();
    let (steps, timeouts) = (number_before(line, " steps in "), number_before(line, " steps with the zero action"));
    assert!(steps > 250 && timeouts * 2 < steps, "{line}");
    assert!(served.agent.contains(" observations (0 refused"), "{}", served.agent);
    let recorded = fql::telemetry::recording::read(&recording).unwrap();
    let rows = recorded.streams.values().flatten();
    let (observations, actions) = rows.fold((0u64, 0u64), |(o, a), r| match r {
        fql::telemetry::recording::Recorded1::Observation(_) => (o + 1, a),
        fql::telemetry::recording::Recorded1::Action(_) => (o, a + 1),
    });
    // Every action the agent sent is in the recording, however many reached the simulator in time (on a
    // loaded machine the realtime simulator steps several times on one held action): each observation the
    // agent took was answered but an episode's last, and a few may still have been in flight at the signal.
    let taken = number_before(&served.agent, " observations (");
    let answered = taken.saturating_sub(number_before(line, " episodes"));
    assert!(recorded.cut_short.is_none() && observations + 1 >= steps, "{observations} observations of {line}");
    assert!(actions <= taken && actions + 5 >= answered && actions > 0, "{actions} actions recorded, {}; {line}", served.agent);
    // A normal start and stop warns of nothing: the simulator waits its action timeout before it says that
    // no action came.
    assert!(!served.log.contains(" WARN "), "{}", served.log);
}

/// A launch script whose node dies stops the other and exits non-zero: a corrupt checkpoint kills the
/// serving agent at start-up, and the simulator does not run on alone.
#[test]
fn a_launch_script_exits_non_zero_when_a_node_dies() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("corrupt");
    common::small_run(&run, 0);
    let latest = std::fs::read_to_string(run.join("checkpoint/LATEST")).unwrap();
    let weights = run.join("checkpoint").join(latest.trim()).join("model.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xFF;
    std::fs::write(&weights, bytes).unwrap();
    let ns = Netns::new("serve-dies");
    let o = Child::spawn(ns.command(common::repo().join("launch_scripts/serve.sh")).arg(&run)).wait(60);
    assert!(!o.status.success(), "serve.sh exited 0 after its agent died");
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(log.contains("model.safetensors") && log.contains("fql_agent ended"), "{log}");
    // (The script returns only once it has reaped the simulator it stopped.)
    // A task given beside the checkpoint must be the checkpoint's own.
    let o = std::process::Command::new(common::repo().join("launch_scripts/serve.sh")).arg(&run).arg("Walker2d-v4").output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("trained on Hopper-v4"), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn a_restarted_training_agent_resumes_from_its_checkpoint_and_the_waiting_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("agent");
    let ns = Netns::new("resume");
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--json", "--env", "Hopper-v4", "--seed", "2"]));
    let first = Child::spawn(
        ns.command(bin("fql_agent"))
            .args(["--json", "--env", "Hopper-v4", "--seed", "2", "--steps", "250", "--checkpoint-every", "100", "--out", out.to_str().unwrap()])
            .args(TRAIN_ARGS),
    )
    .wait(300);
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    assert_eq!(std::fs::read_to_string(out.join("checkpoint/LATEST")).unwrap().trim(), "step-0000000250");
    // A new agent process picks the run up; the simulator has been waiting in lockstep all along.
    let second = Child::spawn(ns.command(bin("fql_agent")).args(["--json", "--env", "Hopper-v4", "--resume", out.to_str().unwrap(), "--steps", "450"])).wait(300);
    assert!(second.status.success(), "{}", String::from_utf8_lossy(&second.stderr));
    let text = String::from_utf8_lossy(&second.stdout);
    let agent_stats = stats_json(&second);
    assert!(agent_stats["transitions"] == 200 && agent_stats["dropped"] == 0, "{text}");
    assert_eq!(std::fs::read_to_string(out.join("checkpoint/LATEST")).unwrap().trim(), "step-0000000450");
    // Evaluations of the first part are kept once, the resumed part's appended after them.
    let evals = std::fs::read_to_string(out.join("evaluations.jsonl")).unwrap();
    let steps: Vec<u64> = evals.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [300], "{evals}");
    let stats = stats_json(&sim.interrupt(10));
    assert!(stats["steps"].as_u64().unwrap() >= 450, "{stats}");
}

/// A resumed run keeps its own budget and the command that started it resumes it, through `train.sh` over
/// DDS: a TD3 run of 400 steps whose newest checkpoint is damaged is refused naming the older generation that
/// is intact; `train.sh`, its options in another order and the task left to the run, resumes from that one
/// with the run's own `--algo`/`--set` given again and, with no `--steps`, stops by itself exactly at the
/// run's 400; a `--set` that differs from the run's own is refused by name and nothing trains.
#[test]
fn a_resumed_run_keeps_its_budget_and_the_same_command_resumes_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("td3");
    let run = out.to_str().unwrap();
    let ns = Netns::new("budget");
    let settings = ["--algo", "td3", "--set", "td3.learning_starts=200", "--set", "common.eval_every=1000000", "--set", "common.eval_episodes=1"];
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--json", "--env", "Hopper-v4", "--seed", "1"]));
    let first = Child::spawn(ns.command(bin("fql_agent")).args(["--json", "--env", "Hopper-v4", "--seed", "1", "--steps", "400", "--checkpoint-every", "100", "--out", run]).args(settings)).wait(120);
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    drop(sim.interrupt(10));
    let latest = out.join("checkpoint/step-0000000400/model.safetensors");
    let bytes = std::fs::read(&latest).unwrap();
    std::fs::write(&latest, &bytes[..bytes.len() / 2]).unwrap();

    let script = common::repo().join("launch_scripts/train.sh");
    let o = ns.command(&script).args(["--resume", run, "--json"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("the older generation step-0000000300 (step 300) is intact") && err.contains("--from-generation step-0000000300"), "{err}");

    // The task comes from the run, the options in any order, the run's own settings given again.
    let o = Child::spawn(ns.command(&script).args(["--json", "--from-generation", "step-0000000300"]).args(settings).args(["--resume", run])).wait(120);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let agent = String::from_utf8_lossy(&o.stdout).lines().find(|l| l.contains("\"transitions\"")).map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()).unwrap_or_else(|| panic!("{err}"));
    assert_eq!(agent["transitions"], 100, "{agent}");
    assert_eq!(std::fs::read_to_string(out.join("checkpoint/LATEST")).unwrap().trim(), "step-0000000400");
    assert!(out.join("checkpoint/abandoned-step-0000000400").is_dir());
    assert!(err.contains("from the older generation step-0000000300 (step 300)"), "{err}");
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["steps"], 400, "{info}");

    let o = ns.command(&script).args(["Hopper-v4", "--resume", run, "--algo", "td3", "--set", "td3.learning_starts=300"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("td3.learning_starts 200 -> 300") && err.contains("keeps what it was made with"), "{err}");
    assert_eq!(std::fs::read_to_string(out.join("checkpoint/LATEST")).unwrap().trim(), "step-0000000400");
    // A missing task is named as such, not taken for a flag's missing value.
    let o = std::process::Command::new(&script).args(["--steps", "100"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("no task given"), "{err}");
}

#[test]
fn the_launch_scripts_build_what_changed_and_refuse_a_soak_of_no_minutes() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let (with_cargo, without, release) = (dir.path().join("with"), dir.path().join("without"), dir.path().join("target/release"));
    for d in [&with_cargo, &without, &release] {
        std::fs::create_dir_all(d).unwrap();
    }
    let executable = |path: &Path, text: &str| {
        std::fs::write(path, text).unwrap();
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).unwrap();
    };
    // The PATHs hold only the tools the function uses (sed), and a stand-in cargo that notes its calls.
    let sed = ["/usr/bin/sed", "/bin/sed"].into_iter().find(|p| Path::new(p).exists()).unwrap();
    for d in [&with_cargo, &without] {
        std::os::unix::fs::symlink(sed, d.join("sed")).unwrap();
    }
    let calls = dir.path().join("calls");
    let called = || std::fs::read_to_string(&calls).unwrap_or_default().lines().count();
    executable(&with_cargo.join("cargo"), &format!("#!/bin/sh\necho \"$@\" >> {}\n", calls.display()));
    let ensure_built = |path: &Path| {
        std::process::Command::new("/bin/bash").current_dir(common::repo()).env("PATH", path).env("CARGO_TARGET_DIR", dir.path().join("target"))
            .args(["-c", ". launch_scripts/common.sh && ensure_built"]).output().unwrap()
    };
    // Nothing built: cargo builds.
    assert!(ensure_built(&with_cargo).status.success());
    assert_eq!(std::fs::read_to_string(&calls).unwrap(), "build --release --bins\n");
    // Built after every file cargo's dep-info names (one with a space in its path): cargo is not asked.
    let (source, spaced) = (dir.path().join("source.rs"), dir.path().join("a source.rs"));
    std::fs::write(&source, "").unwrap();
    std::fs::write(&spaced, "").unwrap();
    let a_second_ago = std::time::SystemTime::now() - Duration::from_secs(1);
    for f in [&source, &spaced] {
        std::fs::File::options().write(true).open(f).unwrap().set_modified(a_second_ago).unwrap();
    }
    for name in ["fql", "fql_sim", "fql_agent"] {
        let binary = release.join(name);
        executable(&binary, "");
        std::fs::write(release.join(format!("{name}.d")), format!("{}: {} {}\n", binary.display(), source.display(), spaced.display().to_string().replace(' ', "\\ "))).unwrap();
    }
    assert!(ensure_built(&with_cargo).status.success());
    assert_eq!(called(), 1);
    // A source edited since (as a `git pull` does): cargo rebuilds, for either file.
    for f in [&spaced, &source] {
        std::fs::write(f, "// edited").unwrap();
        std::fs::File::options().write(true).open(f).unwrap().set_modified(std::time::SystemTime::now() + Duration::from_secs(1)).unwrap();
        assert!(ensure_built(&with_cargo).status.success());
        std::fs::File::options().write(true).open(f).unwrap().set_modified(a_second_ago).unwrap();
    }
    assert_eq!(called(), 3);
    // Without cargo, stale binaries run with a warning naming the newer file; missing ones are a clear error.
    std::fs::File::options().write(true).open(&source).unwrap().set_modified(std::time::SystemTime::now() + Duration::from_secs(1)).unwrap();
    let o = ensure_built(&without);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && err.contains("source.rs is newer than the binaries") && err.contains("running them as they are"), "{err}");
    std::fs::remove_file(release.join("fql_sim")).unwrap();
    let o = ensure_built(&without);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("cargo is not installed"), "{o:?}");

    for minutes in ["0", "-3", "ten"] {
        let o = std::process::Command::new(common::repo().join("launch_scripts/soak.sh")).arg(minutes).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.code() == Some(2) && err.contains("MINUTES must be a whole number of at least 1"), "{minutes}: {err}");
    }
}

/// A small Hopper-v4 run in `dir` served (in this namespace) on `/robot/joint_states`, one command per state.
fn serving_on_robot_topics(dir: &Path, extra: &[&str]) -> Child {
    let run = dir.join("run");
    common::small_run(&run, 0);
    Child::spawn(std::process::Command::new(bin("fql_agent")).args(["--json", "--mode", "serve", "--checkpoint"]).arg(&run)
        .args(["--joint-states", "/robot/joint_states", "--control-rate", "0"]).args(extra))
}

/// Hopper-v4's joints, as a robot stack names them in its `JointState`s.
fn hopper_joint_names() -> Vec<String> {
    ["rootx", "rootz", "rooty", "thigh_joint", "leg_joint", "foot_joint"].map(String::from).to_vec()
}

/// On a stack's topics with one command per state (`--control-rate 0`) and no `--state-timeout`, a stack
/// slower than the task's control rate (10 Hz here, Hopper-v4's is 125 Hz) gets exactly one command per
/// state, none before its first, and the safe command only once, after its states stop (it used to get the
/// zero command 24 ms after every state: "go to zero" on a position controller).
#[test]
fn a_policy_server_commands_only_what_it_was_asked() {
    use fql::msgs::{DiagnosticArray, Float64MultiArray, JointState};
    if !enter_netns("a_policy_server_commands_only_what_it_was_asked") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut agent = serving_on_robot_topics(dir.path(), &["--command-topic", "/robot/commands"]);
    let context = dds::context().unwrap();
    let mut node = dds::node(&context, "", "robot_stack", ros2_client::NodeOptions::new()).unwrap();
    let joints_pub = dds::publisher::<JointState>(&mut node, "/robot/joint_states").unwrap();
    let commands = dds::subscription::<Float64MultiArray>(&mut node, "/robot/commands").unwrap();
    let actions = dds::subscription::<Action>(&mut node, "/fql/action").unwrap();
    let diagnostics = dds::subscription::<DiagnosticArray>(&mut node, "/diagnostics").unwrap();
    wait_for(&diagnostics, 30, |d| d.status.iter().any(|s| s.hardware_id == "/fql_agent"));
    // Everything from before the first state is recorded: nothing may come.
    std::thread::sleep(Duration::from_millis(1500));
    let drain = |sub: &ros2_client::Subscription<Float64MultiArray>| -> Vec<Vec<f64>> {
        std::iter::from_fn(|| sub.take().unwrap().map(|(m, _)| m.data)).collect()
    };
    assert!(drain(&commands).is_empty(), "a command before any state");

    let names = hopper_joint_names();
    let mut got = Vec::new();
    let mut answers = Vec::new();
    for i in 0..10 {
        let q = 0.02 * i as f64;
        joints_pub.publish(JointState { name: names.clone(), position: vec![0.0, 1.25, q, -q, q, -q], velocity: vec![0.1; 6], ..Default::default() }).unwrap();
        std::thread::sleep(Duration::from_millis(100));
        got.extend(drain(&commands));
        answers.extend(std::iter::from_fn(|| actions.take().unwrap().map(|(m, _)| m.action)));
    }
    std::thread::sleep(Duration::from_millis(1500));
    got.extend(drain(&commands));
    answers.extend(std::iter::from_fn(|| actions.take().unwrap().map(|(m, _)| m.action)));
    let zero = vec![0.0; 3];
    // One answer per state, each the policy's (what /fql/action carried), then the safe command once.
    assert_eq!(got.len(), 11, "{got:?}");
    assert_eq!(&got[10], &zero, "{got:?}");
    assert!(got[..10].iter().all(|c| *c != zero), "{got:?}");
    assert_eq!(&got[..10], &answers[..10], "the commands are the answers");
    drop((joints_pub, commands, actions, diagnostics));
    let out = agent.interrupt(10);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stats = stats_json(&out);
    assert_eq!((stats["robot"]["commands"].as_u64(), stats["robot"]["stale_stops"].as_u64(), stats["robot"]["safe_commands"].as_u64()), (Some(10), Some(1), Some(1)), "{stats}");
}

#[test]
fn a_simulator_killed_mid_episode_and_restarted_costs_one_transition() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("agent");
    let ns = Netns::new("simkill");
    let sim_cmd = |seed: &str| {
        let mut c = ns.command(bin("fql_sim"));
        c.args(["--json", "--env", "Hopper-v4", "--seed", seed]);
        c
    };
    let mut sim = Child::spawn(&mut sim_cmd("1"));
    let mut agent = Child::spawn(
        ns.command(bin("fql_agent"))
            .args(["--json", "--env", "Hopper-v4", "--seed", "1", "--steps", "3000", "--out", out.to_str().unwrap()])
            .args(["--set", "common.learning_starts=100000", "--set", "common.eval_every=100000"]),
    );
    // Let some episodes go by, then kill the simulator hard, mid-episode, and start another.
    let episodes = out.join("episodes.jsonl");
    let deadline = Instant::now() + Duration::from_secs(60);
    while std::fs::read_to_string(&episodes).unwrap_or_default().lines().count() < 3 {
        assert!(Instant::now() < deadline, "no episodes");
        std::thread::sleep(Duration::from_millis(20));
    }
    sim.0.as_mut().unwrap().kill().unwrap();
    let _ = sim.0.take().unwrap().wait();
    let mut sim = Child::spawn(&mut sim_cmd("2"));
    let o = agent.wait(120);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    // 3000 transitions learned; the one spanning the restart (old session's step, new session's reset) is
    // not among them.
    assert_eq!(stats_json(&o)["transitions"], 3000, "{text}");
    let dropped = stats_json(&o)["dropped"].as_u64().unwrap();
    assert!(dropped <= 1, "{text}");
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(dropped == 0 || log.contains("the observation stream broke"), "{log}");
    sim.interrupt(10);
}

#[test]
fn one_agent_learns_from_two_simulators_in_their_namespaces() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("agent");
    let ns = Netns::new("twosims");
    let mut sims: Vec<Child> = ["/sim0", "/sim1"]
        .iter()
        .enumerate()
        .map(|(i, n)| Child::spawn(ns.command(bin("fql_sim")).args(["--json", "--env", "Hopper-v4", "--seed", &i.to_string(), "--namespace", n])))
        .collect();
    let o = Child::spawn(
        ns.command(bin("fql_agent"))
            .args(["--json", "--env", "Hopper-v4", "--sims", "/sim0,/sim1", "--steps", "1000", "--out", out.to_str().unwrap()])
            .args(["--set", "common.learning_starts=100000", "--set", "common.eval_every=100000"]),
    )
    .wait(120);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    let agent_stats = stats_json(&o);
    assert!(agent_stats["transitions"] == 1000 && agent_stats["dropped"] == 0, "{text}");
    let steps: Vec<u64> = sims.iter_mut().map(|s| stats_json(&s.interrupt(10))["steps"].as_u64().unwrap()).collect();
    // Both simulators contributed, each in its own episodes (not equally: one may be discovered later).
    assert!(steps.iter().all(|&s| s >= 100) && steps.iter().sum::<u64>() >= 1000, "{steps:?}");
    let episodes = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    for stream in [0, 1] {
        assert!(episodes.contains(&format!("\"stream\":{stream}")), "{episodes}");
    }
}

/// Three hosts, each a network namespace: the agent's, joined to each simulator's by its own veth link
/// (10.77.N.1 on the agent's side, 10.77.N.2 on the simulator's). Only these namespaces' addresses exist on
/// the links; nothing reaches the machine's own network.
struct Hosts {
    agent: Netns,
    sims: Vec<Netns>,
}

impl Hosts {
    fn new(n: usize) -> Hosts {
        let agent = Netns::new("hA");
        let sims: Vec<Netns> = (0..n).map(|_| Netns::new("hS")).collect();
        for (i, sim) in sims.iter().enumerate() {
            let (a, b) = (format!("fqa{i}-{}", std::process::id() % 10000), format!("fqs{i}-{}", std::process::id() % 10000));
            let ip = |args: &[&str]| common::run_ok(std::process::Command::new("ip").args(args));
            ip(&["link", "add", &a, "netns", &agent.name, "type", "veth", "peer", "name", &b, "netns", &sim.name]);
            ip(&["-n", &agent.name, "addr", "add", &format!("10.77.{i}.1/24"), "dev", &a]);
            ip(&["-n", &sim.name, "addr", "add", &format!("10.77.{i}.2/24"), "dev", &b]);
            ip(&["-n", &agent.name, "link", "set", &a, "up", "multicast", "on"]);
            ip(&["-n", &sim.name, "link", "set", &b, "up", "multicast", "on"]);
            // Multicast discovery leaves each simulator host by its only link.
            ip(&["-n", &sim.name, "route", "add", "224.0.0.0/4", "dev", &b]);
        }
        Hosts { agent, sims }
    }

    fn link(&self, i: usize, up: bool) {
        let a = format!("fqa{i}-{}", std::process::id() % 10000);
        common::run_ok(std::process::Command::new("ip").args(["-n", &self.agent.name, "link", "set", &a, if up { "up" } else { "down" }]));
    }
}

fn episodes_of(path: &Path, stream: u64) -> usize {
    std::fs::read_to_string(path).unwrap_or_default().lines().filter(|l| l.contains(&format!("\"stream\":{stream}"))).count()
}

fn wait_until(secs: u64, what: &str, mut ok: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while !ok() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn the_agent_keeps_learning_when_a_simulator_host_is_cut_off_and_takes_it_back() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("agent");
    let hosts = Hosts::new(2);
    let mut sims: Vec<Child> = hosts
        .sims
        .iter()
        .enumerate()
        .map(|(i, h)| Child::spawn(h.command(bin("fql_sim")).args(["--json", "--env", "Hopper-v4", "--seed", &i.to_string(), "--namespace", &format!("/sim{i}")])))
        .collect();
    let mut agent = Child::spawn(
        hosts.agent.command(bin("fql_agent"))
            .args(["--json", "--env", "Hopper-v4", "--sims", "/sim0,/sim1", "--steps", "100000000", "--out", out.to_str().unwrap()])
            .args(["--set", "common.learning_starts=100000000", "--set", "common.eval_every=100000000"]),
    );
    let log = out.join("episodes.jsonl");
    wait_until(60, "episodes from both hosts", || episodes_of(&log, 0) >= 3 && episodes_of(&log, 1) >= 3);
    // Host 0's link goes down: host 1 alone feeds the learner.
    hosts.link(0, false);
    std::thread::sleep(Duration::from_millis(500));
    let (cut0, cut1) = (episodes_of(&log, 0), episodes_of(&log, 1));
    std::thread::sleep(Duration::from_secs(3));
    assert!(episodes_of(&log, 1) >= cut1 + 5, "learning stopped with host 0 cut off");
    assert!(episodes_of(&log, 0) <= cut0 + 1, "host 0 went on while cut off");
    // The link comes back: the waiting simulator re-publishes, the agent answers, host 0 is back.
    hosts.link(0, true);
    wait_until(60, "host 0 back", || episodes_of(&log, 0) >= cut0 + 3);
    assert!(agent.is_running() && sims.iter_mut().all(|s| s.is_running()));
    let stopped = agent.interrupt(20);
    let text = String::from_utf8_lossy(&stopped.stdout).to_string();
    // At most the transition in flight at each change of the link is lost.
    let dropped = stats_json(&stopped)["dropped"].as_u64().unwrap();
    assert!(dropped <= 2, "{text}");
    for s in &mut sims {
        s.interrupt(10);
    }
}

/// `--follow`: a server under a steady stream of `/fql/get_action` requests switches to the generation a
/// training run saves while it serves, between two requests: every request is answered, the model's step
/// only grows, and it reaches the new checkpoint's.
#[test]
fn a_following_server_switches_to_a_new_checkpoint_without_losing_a_request() {
    if !enter_netns("a_following_server_switches_to_a_new_checkpoint_without_losing_a_request") {
        return;
    }
    use fql::msgs::{GetActionRequest, GetActionResponse};
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    let mut agent = Child::spawn(
        std::process::Command::new(bin("fql_agent")).args(["--json", "--env", "Hopper-v4", "--mode", "serve", "--follow", "--checkpoint"]).arg(&run),
    );
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let context = dds::context().unwrap();
    let mut node = dds::node(&context, "", "follow_client", ros2_client::NodeOptions::new()).unwrap();
    let client = dds::client::<GetActionRequest, GetActionResponse>(&mut node, "/fql/get_action", "fql_msgs", "GetAction").unwrap();
    let _spinner = runtime.spawn(node.spinner().unwrap().spin());
    let observation = vec![0.1; 11];
    let call = |request: GetActionRequest| {
        runtime.block_on(async { tokio::time::timeout(Duration::from_secs(5), client.async_call_service(request)).await })
    };
    // The first answer once the service is discovered.
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut steps = Vec::new();
    while steps.is_empty() {
        assert!(Instant::now() < deadline, "get_action never answered");
        if let Ok(Ok(r)) = call(GetActionRequest { observation: observation.clone() }) {
            steps.push(r.model_step);
        }
    }
    let first_action = runtime.block_on(client.async_call_service(GetActionRequest { observation: observation.clone() })).unwrap().action;
    // Train the run on by 200 steps while the server answers.
    let mut trainer = Child::spawn(common::fql().args(["train", "--resume"]).arg(&run).args(["--steps", "500"]));
    // 200 FQL updates: under a minute alone on a 2017 core, several on a loaded one (the loop ends at the switch).
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut last_action = first_action.clone();
    while *steps.last().unwrap() < 500 {
        assert!(Instant::now() < deadline, "never switched: steps {:?}", steps.last());
        let Ok(r) = call(GetActionRequest { observation: observation.clone() }) else {
            let out = agent.interrupt(10);
            panic!("a request went unanswered after {} answers; the server's log:\n{}", steps.len(), String::from_utf8_lossy(&out.stderr));
        };
        let r = r.unwrap();
        assert!(r.success, "{}", r.message);
        steps.push(r.model_step);
        last_action = r.action;
    }
    assert!(trainer.wait(60).status.success());
    assert!(steps.windows(2).all(|w| w[0] <= w[1]), "{steps:?}");
    assert_eq!((steps[0], *steps.last().unwrap()), (300, 500));
    // The new model acts differently on the same observation (it trained 200 steps more).
    assert_ne!(first_action, last_action);
    let out = agent.interrupt(10);
    assert!(out.status.success());
    assert_eq!(stats_json(&out)["model_switches"], 1);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("now serving") && !log.contains(" ERROR "), "{log}");
}

/// A robot stack's bad input over DDS: joint states with mismatched lengths, a missing joint, NaN, no
/// velocities, odometry that is not a rotation; commands of the wrong length or with NaN. Each is refused with
/// the reason and counted (the agent's in `/diagnostics`), none moves the robot: the agent commands once,
/// for the one good state, and the simulator steps once, for the one good (clipped) command.
#[test]
fn bad_joint_states_and_commands_are_refused_and_counted() {
    use fql::msgs::{DiagnosticArray, Float64MultiArray, JointState, Odometry};
    if !enter_netns("bad_joint_states_and_commands_are_refused_and_counted") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut agent = serving_on_robot_topics(dir.path(), &["--state-timeout", "30", "--command-topic", "/agent_commands"]);
    let mut sim = Child::spawn(std::process::Command::new(bin("fql_sim")).args(["--json", "--env", "Hopper-v4", "--command-topic", "/sim_commands"]));
    let context = dds::context().unwrap();
    let mut node = dds::node(&context, "", "robot_stack", ros2_client::NodeOptions::new()).unwrap();
    // Not the simulator's own /joint_states, which it publishes too.
    let joints_pub = dds::publisher::<JointState>(&mut node, "/robot/joint_states").unwrap();
    let odom_pub = dds::publisher::<Odometry>(&mut node, "/odom").unwrap();
    let commands_pub = dds::publisher::<Float64MultiArray>(&mut node, "/sim_commands").unwrap();
    let agent_commands = dds::subscription::<Float64MultiArray>(&mut node, "/agent_commands").unwrap();
    let diagnostics = dds::subscription::<DiagnosticArray>(&mut node, "/diagnostics").unwrap();
    let observations = dds::subscription::<Observation>(&mut node, "/fql/observation").unwrap();
    // Both nodes are up once each has said how it is (the simulator re-publishes its first state meanwhile).
    wait_for(&diagnostics, 30, |d| d.status.iter().any(|s| s.hardware_id == "/fql_agent"));
    let first = wait_for(&observations, 30, |o| o.step == 0);

    let names = hopper_joint_names();
    let good = JointState { name: names.clone(), position: vec![0.0, 1.25, 0.0, 0.0, 0.0, 0.0], velocity: vec![0.0; 6], ..Default::default() };
    let mut bad = Vec::new();
    bad.push(JointState { position: vec![0.0; 5], ..good.clone() });
    bad.push(JointState { name: names[1..].to_vec(), position: vec![0.0; 5], velocity: vec![0.0; 5], ..good.clone() });
    let mut nan = good.clone();
    nan.velocity[4] = f64::NAN;
    bad.push(nan);
    bad.push(JointState { velocity: Vec::new(), ..good.clone() });
    for m in bad {
        joints_pub.publish(m).unwrap();
    }
    let mut odom = Odometry::default();
    odom.pose.pose.orientation.w = 0.5;
    odom_pub.publish(odom).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert!(agent_commands.take().unwrap().is_none(), "a bad state was acted on");
    joints_pub.publish(good).unwrap();
    let command = wait_for(&agent_commands, 10, |_| true);
    assert_eq!(command.data.len(), 3);
    let warned = wait_for(&diagnostics, 10, |d| d.status.iter().any(|s| s.hardware_id == "/fql_agent" && s.level == fql::msgs::DiagnosticStatus::WARN));
    let status = warned.status.iter().find(|s| s.hardware_id == "/fql_agent").unwrap();
    assert!(status.message.contains("4 state messages refused"), "{status:?}");

    for data in [vec![0.0; 2], vec![0.0, f64::NAN, 0.0], vec![f64::INFINITY; 3]] {
        commands_pub.publish(Float64MultiArray::vector("actuators", data)).unwrap();
    }
    std::thread::sleep(Duration::from_millis(300));
    commands_pub.publish(Float64MultiArray::vector("actuators", vec![2.0, -2.0, 0.5])).unwrap();
    let next = wait_for(&observations, 10, |o| o.step == 1);
    assert_eq!(next.session, first.session);

    drop((joints_pub, odom_pub, commands_pub, agent_commands, diagnostics, observations));
    let out = agent.interrupt(10);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stats = stats_json(&out);
    // Hopper's root is joints: odometry is not subscribed to, so the bad one is not even seen.
    assert_eq!((stats["robot"]["states_refused"].as_u64(), stats["robot"]["commands"].as_u64(), stats["robot"]["joint_states"].as_u64()), (Some(4), Some(1), Some(5)), "{stats}");
    let log = String::from_utf8_lossy(&out.stderr);
    // Each kind of fault is logged once, a later one of another kind too (not only the first of all).
    for fault in ["the joint state has 6 names but 5 positions", "lacks joint \"rootx\"", "has velocity NaN", "carries no velocities"] {
        assert_eq!(log.matches(fault).count(), 1, "{fault}: {log}");
    }
    assert!(log.contains("refused a message on /robot/joint_states: "), "{log}");
    let out = sim.interrupt(10);
    let stats = stats_json(&out);
    assert_eq!((stats["steps"].as_u64(), stats["refused"].as_u64(), stats["clipped"].as_u64()), (Some(1), Some(3), Some(1)), "{stats}");
}

/// The whole loop on standard messages only, a floating base: `serve.sh --standard-topics` on an Ant-v4
/// checkpoint: the simulator publishes `/joint_states` and `/odom`, the agent rebuilds Ant's observation from
/// them and commands on the forward command controller's topic, which alone drives the simulator.
#[test]
fn the_serve_script_runs_a_floating_base_on_standard_topics() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("ant");
    common::run_ok(common::fql().args(["train", "--env", "Ant-v4", "--steps", "300", "--out"]).arg(&run).args(TRAIN_ARGS));
    let ns = Netns::new("serve-std");
    // The script's options in either order: --record-sim before --standard-topics.
    let recording = dir.path().join("ant.mcap");
    let served = serve_for(&ns, &[run.as_os_str(), "--record-sim".as_ref(), recording.as_os_str(), "--standard-topics".as_ref()], 5);
    let (agent, sim) = (served.agent.as_str(), served.sim.as_str());
    // Ant runs at 20 Hz: about 5 s of states and commands, none refused.
    let (states, odometry, commands) = (number_before(agent, " joint states"), number_before(agent, " odometry"), number_before(agent, " commands"));
    assert!(states > 60 && odometry > 60 && commands > 60, "{agent}");
    assert!(agent.contains("odometry messages received, 0 of them refused"), "{agent}");
    let (steps, timeouts) = (number_before(sim, " steps in "), number_before(sim, " steps with the zero action"));
    assert!(steps > 60 && timeouts * 3 < steps, "{sim}");
    assert!(recording.metadata().is_ok_and(|m| m.len() > 0), "the simulator recorded nothing");
    assert!(sim.contains("0 refused"), "{sim}");
}

/// The closing lines of a served run's two nodes, and the launch's log.
struct Served {
    agent: String,
    sim: String,
    log: String,
}

/// `serve.sh ARGS` for `seconds`, then a SIGTERM: it must stop cleanly, with no error logged.
fn serve_for(ns: &Netns, args: &[&std::ffi::OsStr], seconds: u64) -> Served {
    let mut launched = Child::spawn(ns.command(common::repo().join("launch_scripts/serve.sh")).args(args));
    std::thread::sleep(Duration::from_secs(seconds));
    if !launched.is_running() {
        let o = launched.wait(5);
        panic!("serve.sh ended by itself ({}):\n{}\n{}", o.status, String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    }
    let pid = launched.0.as_ref().unwrap().id() as i32;
    unsafe { libc::kill(pid, libc::SIGTERM) };
    let o = launched.wait(30);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(!log.contains(" ERROR "), "{log}");
    let out = String::from_utf8_lossy(&o.stdout);
    let line = |node: &str| out.lines().find(|l| l.starts_with(node)).unwrap_or_else(|| panic!("{out}")).to_string();
    Served { agent: line("fql_agent: "), sim: line("fql_sim: "), log: log.into_owned() }
}

/// The number just before `what` in a closing line.
fn number_before(line: &str, what: &str) -> u64 {
    line.split(what).next().unwrap().split_whitespace().last().unwrap().parse().unwrap()
}

/// What cannot work on a robot's state topics is refused at start-up with the reason, before DDS starts.
#[test]
fn robot_topic_options_that_cannot_work_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    let ns = Netns::new("robot-opts");
    let refused = |args: &[&str], reason: &str| {
        let o = ns.command(bin("fql_agent")).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(reason), "{args:?}: {err}");
    };
    let ck = run.to_str().unwrap();
    refused(&["--mode", "train", "--joint-states", "/joint_states"], "use it with --mode serve");
    refused(&["--mode", "train", "--lifecycle", "managed"], "--lifecycle managed is for a serving agent");
    refused(&["--mode", "train", "--safe-command", "hold"], "--safe-command");
    refused(&["--mode", "serve", "--checkpoint", ck, "--control-rate", "50"], "go with --joint-states");
    refused(&["--mode", "serve", "--checkpoint", ck, "--joint-states", "/js", "--control-rate=-1"], "--control-rate");
    // A negative number is a value to refuse by range, not an unknown flag.
    refused(&["--mode", "serve", "--checkpoint", ck, "--joint-states", "/js", "--control-rate", "-5"], "--control-rate is commands per second (0: one per joint state), not -5");
    refused(&["--mode", "serve", "--checkpoint", ck, "--joint-states", "/js", "--state-timeout", "-1"], "--state-timeout is a positive number of seconds, not -1");
    refused(&["--mode", "serve", "--checkpoint", ck, "--joint-states", "/js", "--state-timeout", "0"], "--state-timeout");
    refused(&["--mode", "serve", "--checkpoint", ck, "--joint-states", "/js", "--odometry", "/odom"], "takes no --odometry");
    refused(&["--mode", "serve", "--env", "Ant-v4", "--checkpoint", ck, "--joint-states", "/js"], "needs --odometry");
    refused(&["--mode", "serve", "--env", "Humanoid-v4", "--checkpoint", ck, "--joint-states", "/js"], "no standard state topic carries");
    // The simulator's perturbation file, as a flag or a parameter, is checked before DDS starts.
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[push]\nbody = \"wing\"\nat = [3]\n").unwrap();
    let flag = ["--perturb".to_string(), bad.display().to_string()];
    let param = ["--ros-args".to_string(), "-p".to_string(), format!("perturb:={}", bad.display())];
    for args in [&flag[..], &param[..]] {
        let o = ns.command(bin("fql_sim")).args(["--env", "Hopper-v4"]).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("push.body: the model has no body \"wing\""), "{args:?}: {err}");
    }
}

/// A robot of one's own end to end on standard messages: a task file (a model the test writes) trained by
/// `fql train`, then `serve.sh RUN TASK.toml --standard-topics`: the simulator publishes the model's own
/// joints on `/joint_states`, the agent rebuilds the task file's observation from them and commands the
/// simulator on the forward command controller's topic. A served checkpoint given another task file is
/// refused before anything is published, naming the difference.
#[test]
fn a_task_file_robot_is_trained_and_served_on_its_own_joint_states() {
    let dir = tempfile::tempdir().unwrap();
    // With a part of the model's kinematics, which the agent computes from the joint states.
    let task = common::cart_task(dir.path(), "cart", &["qpos", "qvel", "tip_offset"]);
    let run = dir.path().join("cart-run");
    common::run_ok(common::fql().args(["train", "--env"]).arg(&task).args(["--steps", "300", "--out"]).arg(&run).args(TRAIN_ARGS));
    let ns = Netns::new("own-robot");
    let fewer = common::cart_task(dir.path(), "fewer", &["qvel"]);
    let o = ns.command(bin("fql_agent")).args(["--mode", "serve", "--checkpoint"]).arg(&run).arg("--env").arg(&fewer).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("observation[0].part \"qpos\" -> \"qvel\"") && e.contains("fewer.toml"), "{e}");

    let served = serve_for(&ns, &[run.as_os_str(), task.as_os_str(), "--standard-topics".as_ref()], 5);
    let (agent, sim) = (served.agent.as_str(), served.sim.as_str());
    // The cart runs at 50 Hz: a few seconds of states and commands, none refused, no odometry (its root is a joint).
    let (states, commands) = (number_before(agent, " joint states"), number_before(agent, " commands"));
    assert!(states > 60 && commands > 60, "{agent}");
    assert!(agent.contains("joint states and 0 odometry messages received, 0 of them refused"), "{agent}");
    let (steps, timeouts) = (number_before(sim, " steps in "), number_before(sim, " steps with the zero action"));
    assert!(steps > 60 && timeouts * 3 < steps, "{sim}");
}

/// A served policy out of its depth, over DDS: each action's unsure scores go out on `/fql/unsure` stamped
/// as the observation it answers; states far outside the checkpoint's buffer are past the threshold at
/// once, and with `--when-unsure hold --unsure-after 2` the second of them in a row and every one after is
/// answered with the last action sent, without Q, until a state inside comes and the policy acts again;
/// `/diagnostics` warns meanwhile.
#[test]
fn a_served_policy_says_when_it_is_unsure_and_holds_after_a_run_of_unsure_states() {
    use fql::envs::{GymTask, Task, TaskId, TaskOptions};
    use fql::msgs::{DiagnosticArray, DiagnosticStatus, Header, Time, Unsure};
    if !enter_netns("a_served_policy_says_when_it_is_unsure_and_holds_after_a_run_of_unsure_states") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    let mut agent = Child::spawn(std::process::Command::new(bin("fql_agent")).args(["--json", "--env", "Hopper-v4", "--mode", "serve", "--checkpoint"]).arg(&run)
        .args(["--when-unsure", "hold", "--unsure-after", "2", "--unsure-score", "state_distance"]));
    let context = dds::context().unwrap();
    let mut node = dds::node(&context, "", "robot_stack", ros2_client::NodeOptions::new()).unwrap();
    let obs_pub = dds::publisher::<Observation>(&mut node, "/fql/observation").unwrap();
    let actions = dds::subscription::<Action>(&mut node, "/fql/action").unwrap();
    let unsure = dds::subscription::<Unsure>(&mut node, "/fql/unsure").unwrap();
    let diagnostics = dds::subscription::<DiagnosticArray>(&mut node, "/diagnostics").unwrap();
    // States the run visited (its episodes start from these resets) and states no run of Hopper ever sees.
    let inside = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap().reset(0).unwrap();
    let far: Vec<f64> = inside.iter().map(|x| x * 30.0 + 40.0).collect();
    let mut step = 0u32;
    // One observation answered: its action and its scores, each stamped as the observation.
    let mut ask = |observation: &[f64], secs: u64| -> Option<(Action, Unsure)> {
        step += 1;
        let stamp = Time { sec: 1000 + step as i32, nanosec: 0 };
        let o = Observation { header: Header::at(stamp), observation: observation.to_vec(), session: 5, step, ..Default::default() };
        obs_pub.publish(o).unwrap();
        let deadline = Instant::now() + Duration::from_secs(secs);
        let (mut a, mut u) = (None, None);
        while Instant::now() < deadline && (a.is_none() || u.is_none()) {
            if let Ok(Some((m, _))) = actions.take() {
                a = a.or((m.header.stamp == stamp).then_some(m));
            }
            if let Ok(Some((m, _))) = unsure.take() {
                u = u.or((m.header.stamp == stamp).then_some(m));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        a.zip(u)
    };
    // Until the endpoints have met, observations may go unanswered.
    let deadline = Instant::now() + Duration::from_secs(60);
    let (policy, sure) = loop {
        assert!(Instant::now() < deadline, "no answer with its scores on /fql/unsure");
        if let Some(answer) = ask(&inside, 1) {
            break answer;
        }
    };
    assert!(!sure.unsure && !sure.fallback && sure.state_distance_quantile < 0.999, "{sure:?}");
    assert!(sure.action_surprise.is_finite() && sure.critic_gap.is_finite() && sure.model_step == 300, "FQL has all three: {sure:?}");
    assert!(policy.q.is_finite());
    let (a1, u1) = ask(&far, 10).unwrap();
    assert!(u1.unsure && !u1.fallback && u1.consecutive == 1 && u1.state_distance_quantile == 1.0, "{u1:?}");
    assert!(a1.q.is_finite() && a1.action != policy.action);
    for n in 2..=3 {
        let (a, u) = ask(&far, 10).unwrap();
        assert!(u.unsure && u.fallback && u.consecutive == n, "{u:?}");
        assert_eq!(a.action, a1.action, "hold: the last action sent, again");
        assert!(a.q.is_nan());
    }
    let warned = wait_for(&diagnostics, 10, |d| d.status.iter().any(|s| s.hardware_id == "/fql_agent" && s.level == DiagnosticStatus::WARN));
    let status = warned.status.iter().find(|s| s.hardware_id == "/fql_agent").unwrap();
    assert!(status.message.contains("unsure actions") && status.message.contains("replaced by the safe action (hold)"), "{status:?}");
    let (back, u) = ask(&inside, 10).unwrap();
    assert!(!u.unsure && !u.fallback && u.consecutive == 0, "{u:?}");
    assert_eq!(back.action, policy.action, "the policy acts again");
    // Asked synchronously, with the scores: the policy's own action, judged, outside the served stream's run.
    use fql::msgs::{GetActionRequest, GetActionUnsureResponse};
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let client = dds::client::<GetActionRequest, GetActionUnsureResponse>(&mut node, "/fql/get_action_unsure", "fql_msgs", "GetActionUnsure").unwrap();
    let _spinner = runtime.spawn(node.spinner().unwrap().spin());
    let call = |observation: &[f64]| {
        let request = GetActionRequest { observation: observation.to_vec() };
        runtime.block_on(async { tokio::time::timeout(Duration::from_secs(5), client.async_call_service(request)).await })
    };
    let deadline = Instant::now() + Duration::from_secs(30);
    let far_answer = loop {
        assert!(Instant::now() < deadline, "get_action_unsure never answered");
        if let Ok(Ok(r)) = call(&far) {
            break r;
        }
    };
    assert!(far_answer.success && far_answer.unsure.unsure && !far_answer.unsure.fallback && far_answer.unsure.consecutive == 0, "{far_answer:?}");
    assert_eq!((far_answer.action.clone(), far_answer.unsure.state_distance_quantile, far_answer.model_step), (a1.action.clone(), 1.0, 300));
    let near_answer = call(&inside).unwrap().unwrap();
    assert!(near_answer.success && !near_answer.unsure.unsure && near_answer.action == policy.action, "{near_answer:?}");
    let short = call(&[1.0]).unwrap().unwrap();
    assert!(!short.success && short.message.contains("1 value"), "{short:?}");
    drop((obs_pub, actions, unsure, diagnostics));
    let out = agent.interrupt(10);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stats = stats_json(&out);
    assert_eq!((stats["unsure_actions"].as_u64(), stats["unsure_fallbacks"].as_u64()), (Some(3), Some(2)), "{stats}");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("unsure scores on /fql/unsure: action_surprise, critic_gap, state_distance"), "{log}");
    assert!(log.contains("sending the safe action (hold)") && log.contains("sure again"), "{log}");
}
