//! What a run shows and keeps, read back by independent readers: the `.rrd` of `--rerun save=` opened with
//! the Rerun SDK (every curve, loss, Figure-5 histogram and point cloud, the friction diagnostic and the moving
//! robot); the `.mcap` of `--record` decoded with Python `mcap` + `mcap-ros2-support` (from `fql train`, and
//! from both nodes over real DDS, where what the simulator received equals what the agent published); a
//! recording cut off by `kill -9` read up to its last complete chunk; offline training from a recording; an
//! absent viewer that never holds training up, and a real one that vanishes mid-run.

mod common;

use std::path::Path;
use std::process::Output;
use std::time::{Duration, Instant};

use common::{bin, Child, Netns};

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A Hopper run small enough for CI that still exercises every telemetry stream: 200 warm-up steps, an
/// evaluation of two episodes every 600 steps with the friction diagnostic on, action snapshots every 500.
const TELEMETRY_SETTINGS: &[&str] = &[
    "--set", "common.learning_starts=200", "--set", "common.eval_every=600", "--set", "common.eval_episodes=2",
    "--set", "fql.hidden=64", "--set", "fql.cvae_hidden=64", "--set", "fql.candidates=16", "--set", "fql.target_candidates=4",
    "--set", "common.batch_size=64",
    "--set", "telemetry.action_sample_every=500", "--set", "telemetry.action_sample_size=300", "--set", "telemetry.histogram_bins=20",
    "--set", "telemetry.friction_states=3", "--set", "telemetry.friction_horizon=10", "--set", "telemetry.friction_min_run_steps=0",
];

fn train(out: &Path, steps: u64, extra: &[&str]) -> Output {
    common::fql()
        .args(["train", "--env", "Hopper-v4", "--seed", "1", "--steps", &steps.to_string(), "--out"])
        .arg(out)
        .args(TELEMETRY_SETTINGS)
        .args(extra)
        .output()
        .unwrap()
}

fn reader(args: &[&str]) -> serde_json::Value {
    let script = common::repo().join("tests/reference/readers.py");
    let o = common::run_ok(std::process::Command::new(common::readers_python()).arg(script).args(args));
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&o.stdout)))
}

/// [`reader`], or none if the file cannot be read (yet).
fn try_reader(args: &[&str]) -> Option<serde_json::Value> {
    let script = common::repo().join("tests/reference/readers.py");
    let o = std::process::Command::new(common::readers_python()).arg(script).args(args).output().ok()?;
    if !o.status.success() {
        return None;
    }
    serde_json::from_slice(&o.stdout).ok()
}

fn rows(table: &serde_json::Value, column: &str) -> u64 {
    table[column]["rows"].as_u64().unwrap_or_else(|| panic!("no column {column}; columns: {:?}", table.as_object().unwrap().keys().collect::<Vec<_>>()))
}

fn last_len(table: &serde_json::Value, column: &str) -> usize {
    rows(table, column);
    table[column]["last"].as_array().map_or(0, |a| a.len())
}

#[test]
fn a_saved_rerun_recording_opens_in_the_rerun_sdk_with_every_entity() {
    let dir = tempfile::tempdir().unwrap();
    let (out, rrd) = (dir.path().join("run"), dir.path().join("run.rrd"));
    let o = train(&out, 1200, &["--rerun", &format!("save={}", rrd.display())]);
    assert!(o.status.success(), "{}", stderr(&o));

    let by_step = reader(&["rrd", rrd.to_str().unwrap(), "step"]);
    assert!(rows(&by_step, "/train/episode_return:Scalars:scalars") >= 1);
    assert!(rows(&by_step, "/train/episode_length:Scalars:scalars") >= 1);
    assert_eq!(rows(&by_step, "/eval/return_mean:Scalars:scalars"), 2, "evaluations at 600 and 1200");
    assert_eq!(last_len(&by_step, "/eval/returns:Scalars:scalars"), 2, "each episode's return");
    for c in ["/friction/e_b", "/friction/e_h", "/friction/theta"] {
        assert_eq!(rows(&by_step, &format!("{c}:Scalars:scalars")), 2, "{c}");
    }
    let theta = by_step["/friction/theta:Scalars:scalars"]["last"][0].as_f64().unwrap();
    assert!((0.0..=std::f64::consts::FRAC_PI_2).contains(&theta), "θ = {theta}");
    assert!(rows(&by_step, "/train/steps_per_s:Scalars:scalars") >= 1);
    // Every loss of losses.jsonl is a curve (Q means under q/).
    let losses = std::fs::read_to_string(out.join("losses.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(losses.lines().last().unwrap()).unwrap();
    let names: Vec<&String> = last.as_object().unwrap().keys().filter(|k| *k != "step" && *k != "steps_per_s").collect();
    assert!(names.len() >= 10, "{names:?}");
    for n in names {
        let section = if n.starts_with("q1") || n.starts_with("q2") { "q" } else { "loss" };
        assert!(rows(&by_step, &format!("/{section}/{n}:Scalars:scalars")) >= 1, "{n}");
    }
    // Figure 5: per dimension a histogram of 20 bins of buffer actions and of their background vectors, and
    // both as 300-point clouds.
    for set in ["buffer", "background"] {
        for d in 0..3 {
            let c = format!("/actions/{set}/dim_{d}:BarChart:values");
            assert!(rows(&by_step, &c) >= 2, "{c}");
            let counts: Vec<f64> = by_step[&c]["last"][0]["buffer"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert_eq!(counts.len(), 20, "{c}");
            assert_eq!(counts.iter().sum::<f64>(), 300.0, "{c}: every sampled action counted once");
        }
        assert_eq!(last_len(&by_step, &format!("/actions/cloud/{set}:Points3D:positions")), 300);
    }

    // The robot: Hopper's shapes (static; the floor is the view's grid), moving on the eval_frame timeline during the drawn episodes.
    let by_frame = reader(&["rrd", rrd.to_str().unwrap(), "eval_frame"]);
    let robot: Vec<&String> = by_frame.as_object().unwrap().keys().filter(|k| k.starts_with("/robot/")).collect();
    assert!(robot.iter().any(|k| k.contains(":Capsules3D:")), "{robot:?}");
    let moving: Vec<&&String> = robot.iter().filter(|k| k.ends_with(":Transform3D:translation")).collect();
    assert!(moving.len() >= 5, "{moving:?}");
    let torso = moving.iter().find(|k| k.contains("torso")).expect("the torso moves");
    assert!(rows(&by_frame, torso) >= 20, "frames of two drawn evaluation episodes");

    // `fql view`: the run's logs alone give the viewer what it showed live, on the step timeline (less what
    // the logs do not keep: the point clouds and the robot).
    let viewed = dir.path().join("view.rrd");
    let o = common::run_ok(common::fql().arg("view").arg(&out).arg("--rerun").arg(format!("save={}", viewed.display())));
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(said.contains("2 evaluations") && said.contains("2 action snapshots"), "{said}");
    let replayed = reader(&["rrd", viewed.to_str().unwrap(), "step"]);
    let kept = |k: &String| !k.starts_with("/robot") && !k.starts_with("/actions/cloud") && !k.starts_with("/__") && k.contains(':');
    let live: Vec<&String> = by_step.as_object().unwrap().keys().filter(|k| kept(k)).collect();
    assert!(live.len() > 40, "{live:?}");
    for k in live {
        assert_eq!(replayed[k]["rows"], by_step[k]["rows"], "{k}");
        assert_eq!(replayed[k]["last"], by_step[k]["last"], "{k}");
    }
    for k in replayed.as_object().unwrap().keys().filter(|k| kept(k)) {
        assert!(by_step.get(k).is_some(), "{k} was not in the live recording");
    }
    assert!(replayed.as_object().unwrap().keys().all(|k| !k.starts_with("/actions/cloud")), "no clouds without the actions");
}

/// `fql view` on bad input: a corrupt log line is named by file and line and nothing is sent (no file is
/// left); a partial last line (a run killed mid-write) and a log not yet written are fine; a directory that
/// is no run, and a viewer that is not there, are errors.
#[test]
fn viewing_a_run_refuses_corrupt_logs_and_says_when_nothing_arrived() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let o = train(&run, 2400, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let view = |target: &str| common::fql().arg("view").arg(&run).args(["--rerun", target]).output().unwrap();

    let losses = std::fs::read_to_string(run.join("losses.jsonl")).unwrap();
    let mut lines: Vec<&str> = losses.lines().collect();
    assert!(lines.len() >= 3, "{losses}");
    lines.insert(1, "{\"step\": 1500, \"steps_per_s\": \"fast\"}");
    std::fs::write(run.join("losses.jsonl"), lines.join("\n") + "\n").unwrap();
    let bad = dir.path().join("bad.rrd");
    let o = view(&format!("save={}", bad.display()));
    assert!(!o.status.success());
    assert!(stderr(&o).contains("losses.jsonl line 2"), "{}", stderr(&o));
    assert!(!bad.exists(), "nothing sent");

    // Killed mid-write: the partial last line is dropped, the rest is sent. No actions.jsonl (a baseline's run).
    std::fs::write(run.join("losses.jsonl"), losses.clone() + "{\"step\": 20").unwrap();
    std::fs::remove_file(run.join("actions.jsonl")).unwrap();
    let good = dir.path().join("good.rrd");
    let o = view(&format!("save={}", good.display()));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains(&format!("{} loss windows", losses.lines().count())));
    let t = reader(&["rrd", good.to_str().unwrap(), "step"]);
    assert_eq!(rows(&t, "/eval/return_mean:Scalars:scalars"), 4);

    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let o = view(&format!("connect=127.0.0.1:{port}"));
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not all of it reached Rerun"), "{}", stderr(&o));

    let o = common::fql().arg("view").arg(dir.path()).output().unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not a run directory"), "{}", stderr(&o));
}

#[test]
fn an_absent_viewer_never_holds_training_up() {
    let dir = tempfile::tempdir().unwrap();
    // A loopback port that nothing listens on.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let start = Instant::now();
    let o = train(&dir.path().join("run"), 700, &["--rerun", &format!("connect=127.0.0.1:{port}")]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(start.elapsed() < Duration::from_secs(240), "{:?}", start.elapsed());
    assert!(dir.path().join("run/checkpoint/LATEST").is_file());
    // A bad target is refused before anything starts.
    let bad = train(&dir.path().join("bad"), 10, &["--rerun", "show"]);
    assert!(!bad.status.success());
    assert!(stderr(&bad).contains("save=PATH.rrd"), "{}", stderr(&bad));
}

/// A real Rerun receiver (`rerun --save`, the viewer's own gRPC server writing what it receives) gets the
/// stream of `--rerun connect`; killed in the middle of the next run, it costs that run nothing.
#[test]
fn a_real_viewer_receives_the_stream_and_vanishing_costs_nothing() {
    let dir = tempfile::tempdir().unwrap();
    // The viewer binary itself: the venv's `rerun` is a Python launcher whose child would outlive a kill.
    let rerun = rerun_binary();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port().to_string();
    let receive = |file: &Path| {
        let child = Child::spawn(std::process::Command::new(&rerun).args(["--bind", "127.0.0.1", "--port", &port, "--save"]).arg(file));
        // Listening once it answers on the port.
        let start = Instant::now();
        while std::net::TcpStream::connect(format!("127.0.0.1:{port}")).is_err() {
            assert!(start.elapsed() < Duration::from_secs(60), "rerun does not listen");
            std::thread::sleep(Duration::from_millis(100));
        }
        child
    };
    let connect = format!("connect=127.0.0.1:{port}");

    let got = dir.path().join("got.rrd");
    let mut viewer = receive(&got);
    let o = train(&dir.path().join("a"), 700, &["--rerun", &connect]);
    assert!(o.status.success(), "{}", stderr(&o));
    // What the receiver got, read while it still runs (how fast it stops on a signal is its own business).
    let start = Instant::now();
    let by_step = loop {
        let t = try_reader(&["rrd", got.to_str().unwrap(), "step"]);
        if let Some(t) = t.filter(|t| t["/eval/return_mean:Scalars:scalars"]["rows"] == 1) {
            break t;
        }
        assert!(start.elapsed() < Duration::from_secs(60), "the receiver's file never held the evaluation");
        std::thread::sleep(Duration::from_millis(500));
    };
    assert!(rows(&by_step, "/train/episode_return:Scalars:scalars") >= 1);
    let pid = viewer.0.as_ref().unwrap().id() as i32;
    unsafe { libc::kill(pid, libc::SIGKILL) };
    viewer.wait(10);

    let viewer = receive(&dir.path().join("cut.rrd"));
    let mut run = Child::spawn(common::fql()
        .args(["train", "--env", "Hopper-v4", "--seed", "1", "--steps", "2400", "--rerun", &connect, "--out"])
        .arg(dir.path().join("b"))
        .args(TELEMETRY_SETTINGS));
    let start = Instant::now();
    while !dir.path().join("b/evaluations.jsonl").is_file() || std::fs::read_to_string(dir.path().join("b/evaluations.jsonl")).unwrap().is_empty() {
        assert!(start.elapsed() < Duration::from_secs(300) && run.is_running(), "no first evaluation");
        std::thread::sleep(Duration::from_millis(100));
    }
    let pid = viewer.0.as_ref().unwrap().id() as i32;
    unsafe { libc::kill(pid, libc::SIGKILL) };
    let o = run.wait(600);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(dir.path().join("b/evaluations.jsonl")).unwrap().lines().count(), 4);
}

/// `rerun` of the readers' venv: `lib/python3.*/site-packages/rerun_sdk/rerun_cli/rerun`.
fn rerun_binary() -> std::path::PathBuf {
    let lib = common::readers_python().parent().unwrap().parent().unwrap().join("lib");
    std::fs::read_dir(&lib)
        .unwrap()
        .filter_map(|e| Some(e.ok()?.path().join("site-packages/rerun_sdk/rerun_cli/rerun")))
        .find(|p| p.is_file())
        .unwrap_or_else(|| panic!("no rerun binary under {}", lib.display()))
}

fn actions_of(decoded: &serde_json::Value, topic: &str) -> Vec<(u64, Vec<f64>)> {
    decoded["messages"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| m["topic"] == topic)
        .map(|m| {
            let s = &m["message"]["header"]["stamp"];
            let stamp = s["sec"].as_u64().unwrap() * 1_000_000_000 + s["nanosec"].as_u64().unwrap();
            (stamp, m["message"]["action"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect())
        })
        .collect()
}

#[test]
fn a_recording_of_fql_train_decodes_with_mcap_ros2_and_trains_offline() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("run.mcap");
    let o = train(&dir.path().join("online"), 1000, &["--record", rec.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));

    let d = reader(&["mcap", rec.to_str().unwrap()]);
    assert!(d["error"].is_null(), "{}", d["error"]);
    let ch = &d["channels"];
    for (topic, schema) in [("/fql/observation", "fql_msgs/msg/Observation"), ("/fql/action", "fql_msgs/msg/Action"),
                            ("/joint_states", "sensor_msgs/msg/JointState"), ("/fql/status", "fql_msgs/msg/TrainingStatus")] {
        assert_eq!(ch[topic]["schema"], schema, "{topic}: {}", ch);
        assert_eq!(ch[topic]["schema_encoding"], "ros2msg");
        assert_eq!(ch[topic]["message_encoding"], "cdr");
    }
    assert_eq!(ch["/fql/observation"]["metadata"]["fql.task"], "Hopper-v4");
    let actions = actions_of(&d, "/fql/action");
    assert_eq!(actions.len(), 1000, "one action per environment step");
    assert!(actions.iter().all(|(_, a)| a.len() == 3 && a.iter().all(|v| (-1.0..=1.0).contains(v))));
    let messages = d["messages"].as_array().unwrap();
    let joints = messages.iter().find(|m| m["topic"] == "/joint_states").unwrap();
    assert_eq!(joints["message"]["name"].as_array().unwrap().len(), 6, "{joints}");
    // Each action answers an observation: its stamp is one of theirs.
    let obs_stamps: std::collections::HashSet<u64> = messages.iter().filter(|m| m["topic"] == "/fql/observation")
        .map(|m| m["publish_time"].as_u64().unwrap()).collect();
    assert!(actions.iter().all(|(s, _)| obs_stamps.contains(s)));

    // Offline: the recording's 1000 transitions fill the buffer; 300 gradient steps train on them.
    let off = dir.path().join("offline");
    let o = common::fql()
        .args(["train", "--env", "Hopper-v4", "--steps", "600", "--offline", rec.to_str().unwrap(), "--out", off.to_str().unwrap()])
        .args(TELEMETRY_SETTINGS)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("offline: 1000 transitions"), "{}", stderr(&o));
    let evals = std::fs::read_to_string(off.join("evaluations.jsonl")).unwrap();
    assert_eq!(evals.lines().count(), 1, "{evals}");
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(off.join("run.json")).unwrap()).unwrap();
    assert_eq!(run["offline"], rec.to_str().unwrap());

    // A recording of another task is refused, naming both.
    let o = common::fql()
        .args(["train", "--env", "Walker2d-v4", "--steps", "10", "--offline", rec.to_str().unwrap(), "--out"])
        .arg(dir.path().join("walker"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("is of Hopper-v4") && stderr(&o).contains("Walker2d-v4"), "{}", stderr(&o));
    // Not a recording at all.
    std::fs::write(dir.path().join("junk.mcap"), b"junk").unwrap();
    let o = common::fql()
        .args(["train", "--env", "Hopper-v4", "--steps", "10", "--offline"])
        .arg(dir.path().join("junk.mcap"))
        .arg("--out")
        .arg(dir.path().join("junk"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not an MCAP file"), "{}", stderr(&o));
}

/// `fql train --record RECORDING` of random warm-up actions (thousands of steps per second, chunks closed
/// every second), killed with SIGKILL a few seconds after `file` (the MCAP file it writes) has data: several
/// chunks are complete and one is open.
fn record_then_kill(recording: &Path, file: &Path, run_dir: &Path) {
    let mut run = Child::spawn(
        common::fql()
            .args(["train", "--env", "Hopper-v4", "--steps", "10000000", "--record", recording.to_str().unwrap(), "--out"])
            .arg(run_dir)
            .args(["--set", "common.learning_starts=100000000", "--set", "common.eval_every=100000000"]),
    );
    let start = Instant::now();
    while std::fs::metadata(file).map_or(0, |m| m.len()) == 0 {
        assert!(start.elapsed() < Duration::from_secs(120), "no recording");
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(3500));
    let pid = run.0.as_ref().unwrap().id() as i32;
    unsafe { libc::kill(pid, libc::SIGKILL) };
    run.wait(10);
}

#[test]
fn a_recording_killed_with_sigkill_reads_up_to_its_last_complete_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("killed.mcap");
    record_then_kill(&rec, &rec, &dir.path().join("run"));

    let d = reader(&["mcap", rec.to_str().unwrap(), "/fql/action"]);
    let actions = actions_of(&d, "/fql/action");
    assert!(actions.len() > 1000, "{} actions; {}", actions.len(), d["error"]);
    assert!(actions.iter().all(|(_, a)| a.len() == 3));
    // Our own reader keeps the same transitions and trains on them.
    let o = common::fql()
        .args(["train", "--env", "Hopper-v4", "--steps", "200", "--offline", rec.to_str().unwrap(), "--out"])
        .arg(dir.path().join("offline"))
        .args(TELEMETRY_SETTINGS)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("ends early"), "{}", stderr(&o));
}

#[test]
fn both_nodes_record_over_dds_and_the_simulator_received_what_the_agent_published() {
    let dir = tempfile::tempdir().unwrap();
    let (sim_rec, agent_rec, agent_rrd) = (dir.path().join("sim.mcap"), dir.path().join("agent.mcap"), dir.path().join("agent.rrd"));
    let ns = Netns::new("rec");
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--env", "Hopper-v4", "--seed", "2", "--record", sim_rec.to_str().unwrap()]));
    let mut agent = Child::spawn(
        ns.command(bin("fql_agent"))
            .args(["--env", "Hopper-v4", "--seed", "2", "--steps", "400", "--record", agent_rec.to_str().unwrap()])
            .args(["--rerun", &format!("save={}", agent_rrd.display()), "--out"])
            .arg(dir.path().join("agent"))
            .args(TELEMETRY_SETTINGS),
    );
    let out = agent.wait(300);
    assert!(out.status.success(), "{}", stderr(&out));
    let out = sim.interrupt(10);
    assert!(out.status.success(), "{}", stderr(&out));

    let (s, a) = (reader(&["mcap", sim_rec.to_str().unwrap()]), reader(&["mcap", agent_rec.to_str().unwrap()]));
    assert!(s["error"].is_null() && a["error"].is_null(), "{} {}", s["error"], a["error"]);
    let published = actions_of(&a, "/fql/action");
    let received = actions_of(&s, "/fql/action");
    assert!(published.len() >= 400, "{}", published.len());
    let sent: std::collections::HashMap<u64, Vec<f64>> = published.iter().cloned().collect();
    for (stamp, action) in &received {
        assert_eq!(sent.get(stamp), Some(action), "the simulator received an action the agent did not publish");
    }
    assert!(received.len() >= 400, "{}", received.len());
    assert!(s["channels"]["/joint_states"]["schema"] == "sensor_msgs/msg/JointState");
    assert!(a["channels"]["/fql/observation"]["schema"] == "fql_msgs/msg/Observation");
    // The training node streams its telemetry like fql train.
    let by_step = reader(&["rrd", agent_rrd.to_str().unwrap(), "step"]);
    assert!(rows(&by_step, "/train/episode_return:Scalars:scalars") >= 1);
    assert!(by_step.as_object().unwrap().keys().any(|k| k.starts_with("/robot/")), "the robot's shapes");
    drop(ns);
}

/// `--record DIR` (no `.mcap`) writes a rosbag2 bag directory, as `ros2 bag record -s mcap` would: `rosbags`
/// opens both nodes' bags and decodes every message of every topic (fql_msgs from the definitions the bag
/// carries, the standard types from its Jazzy store), with the counts `metadata.yaml` gives; fql reads the
/// bag back too.
#[test]
fn both_nodes_record_rosbag2_bags_that_an_independent_reader_decodes() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    let (sim_bag, agent_bag) = (dir.path().join("sim_bag"), dir.path().join("agent_bag"));
    let ns = Netns::new("bag");
    let mut agent = Child::spawn(
        ns.command(bin("fql_agent"))
            .args(["--env", "Hopper-v4", "--mode", "serve", "--command-topic", "/effort_controller/commands", "--checkpoint"])
            .arg(&run)
            .args(["--record", agent_bag.to_str().unwrap()]),
    );
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--env", "Hopper-v4", "--mode", "realtime", "--record", sim_bag.to_str().unwrap()]));
    std::thread::sleep(Duration::from_secs(4));
    let (s, a) = (sim.interrupt(10), agent.interrupt(10));
    assert!(s.status.success() && a.status.success(), "{}{}", stderr(&s), stderr(&a));
    for (bag, topics) in [
        (&sim_bag, &[("/fql/observation", "fql_msgs/msg/Observation"), ("/joint_states", "sensor_msgs/msg/JointState"), ("/fql/action", "fql_msgs/msg/Action"),
                     ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"), ("/clock", "rosgraph_msgs/msg/Clock"), ("/tf", "tf2_msgs/msg/TFMessage")][..]),
        (&agent_bag, &[("/fql/observation", "fql_msgs/msg/Observation"), ("/fql/action", "fql_msgs/msg/Action"), ("/fql/status", "fql_msgs/msg/TrainingStatus"),
                       ("/effort_controller/commands", "std_msgs/msg/Float64MultiArray"), ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"),
                       ("/fql/unsure", "fql_msgs/msg/Unsure")][..]),
    ] {
        assert!(bag.join("metadata.yaml").is_file());
        let r = reader(&["bag", bag.to_str().unwrap()]);
        assert!(r["error"].is_null(), "{r}");
        let mut total = 0;
        for (topic, type_name) in topics {
            let t = &r["topics"][topic];
            assert_eq!(t["type"], *type_name, "{topic}: {r}");
            let n = t["decoded"].as_u64().unwrap();
            assert!(n >= 2 && t["metadata_count"] == n, "{topic}: {r}");
            total += n;
        }
        assert_eq!(r["message_count"], total, "{r}");
        assert!(r["duration_ns"].as_u64().unwrap() > 2_000_000_000, "{r}");
    }
    // fql's own reader takes the bag directory as it takes an MCAP file.
    let recorded = fql::telemetry::recording::read(&agent_bag).unwrap();
    assert!(recorded.messages > 100 && recorded.cut_short.is_none());
}

/// A bag whose recorder was killed with SIGKILL lacks the MCAP summary and footer that rosbag2 readers need;
/// `fql bag reindex` rewrites it whole, and `rosbags` then decodes every message `metadata.yaml` counts.
#[test]
fn a_bag_left_by_a_killed_recorder_opens_after_fql_bag_reindex() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("killed_bag");
    let file = bag.join("killed_bag_0.mcap");
    record_then_kill(&bag, &file, &dir.path().join("run"));
    let before = reader(&["bag", bag.to_str().unwrap()]);
    println!("rosbags on the killed bag: {}", before["error"]);

    let o = common::fql().args(["bag", "reindex"]).arg(&bag).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(said.contains("complete and indexed"), "{said}");
    assert!(bag.join("killed_bag_0.mcap.before-reindex").is_file(), "the original is kept");
    let r = reader(&["bag", bag.to_str().unwrap()]);
    assert!(r["error"].is_null(), "{r}");
    let mut total = 0;
    for topic in ["/fql/observation", "/fql/action", "/joint_states"] {
        let t = &r["topics"][topic];
        let n = t["decoded"].as_u64().unwrap_or(0);
        assert!(n > 1000 && t["metadata_count"] == n, "{topic}: {r}");
        total += n;
    }
    assert!(r["message_count"].as_u64().unwrap() >= total, "{r}");
    // The standard MCAP reader reads the rewritten file through its index, and fql's own reader to its end.
    let m = reader(&["mcap", file.to_str().unwrap(), "/fql/action"]);
    assert!(m["error"].is_null() && m["linear"] == false, "{}", m["error"]);
    let recorded = fql::telemetry::recording::read(&bag).unwrap();
    assert!(recorded.cut_short.is_none() && recorded.messages == r["message_count"].as_u64().unwrap());
    // A directory that is not a bag is refused by name.
    let o = common::fql().args(["bag", "reindex"]).arg(dir.path().join("run")).output().unwrap();
    assert!(!o.status.success() && stderr(&o).contains("without an MCAP file"), "{}", stderr(&o));
}
