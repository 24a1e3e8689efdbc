//! Interop with an independent ROS 2 stack: rclpy on Fast DDS (from PyPI), with fql_msgs built from `msg/`
//! by the ament/rosidl wheels (`tests/reference/ros_setup.sh`). Inside private network namespaces, rclpy
//! sees what `ros2 topic echo` would on `/fql/observation`, `/fql/action` and `/joint_states`, lists the
//! simulator's parameters through the standard service, and drives `fql_sim` with actions of its own.

mod common;

use std::process::Command;
use std::sync::OnceLock;
use std::time::Duration;

use common::{bin, Child, Netns};

/// The environment that makes the ROS venv and the built fql_msgs importable (built on first use).
fn ros_env() -> &'static Vec<(String, String)> {
    static ENV: OnceLock<Vec<(String, String)>> = OnceLock::new();
    ENV.get_or_init(|| {
        let venv = std::env::var("FQL_ROS_VENV").unwrap_or_else(|_| common::repo().join(".venv-ros").display().to_string());
        let out = common::run_ok(Command::new(common::repo().join("tests/reference/ros_setup.sh")).arg(venv));
        let line = String::from_utf8(out.stdout).unwrap();
        line.trim()
            .trim_start_matches("export ")
            .split("' ")
            .map(|kv| {
                let (k, v) = kv.split_once('=').unwrap();
                (k.to_string(), v.trim_matches('\'').to_string())
            })
            .collect()
    })
}

fn peer(ns: &Netns, args: &[&str]) -> serde_json::Value {
    peer_on(ns, args, None)
}

/// The rclpy peer's command line, in the ROS venv's environment.
fn peer_command(ns: &Netns, args: &[&str]) -> Command {
    let env = ros_env();
    let python = &env.iter().find(|(k, _)| k == "ROS_PYTHON").unwrap().1;
    let mut cmd = ns.command(python);
    cmd.arg(common::repo().join("tests/reference/ros_peer.py")).args(args);
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd
}

fn peer_on(ns: &Netns, args: &[&str], domain: Option<&str>) -> serde_json::Value {
    let mut cmd = peer_command(ns, args);
    if let Some(d) = domain {
        cmd.env("ROS_DOMAIN_ID", d);
    }
    let out = cmd.output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "rclpy peer failed: {}\n{}", text, String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(text.lines().last().unwrap()).unwrap()
}

#[test]
fn rclpy_sees_a_served_policy_act_on_the_realtime_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    ros_env();

    let ns = Netns::new("rclpy");
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--env", "Hopper-v4", "--mode", "realtime"]));
    let mut agent = Child::spawn(ns.command(bin("fql_agent")).args(["--env", "Hopper-v4", "--mode", "serve", "--checkpoint", run.join("checkpoint").to_str().unwrap()]));
    std::thread::sleep(Duration::from_secs(1));
    let seen = peer(&ns, &["echo", "4", "wait"]);
    assert!(agent.is_running() && sim.is_running());
    agent.interrupt(10);
    sim.interrupt(10);

    // 125 steps/s for 4 s once every stream has started: the peer sees them, and the actions answer the
    // observations it saw.
    let n = |k: &str| seen[k].as_u64().unwrap_or_else(|| panic!("{k}: {seen}"));
    assert!(n("observations") > 200 && n("actions") > 200 && n("joint_states") > 200, "{seen}");
    assert_eq!(seen["observation_sizes"], serde_json::json!([11]), "{seen}");
    assert_eq!(seen["action_sizes"], serde_json::json!([3]), "{seen}");
    assert!(seen["action_max_abs"].as_f64().unwrap() <= 1.0, "{seen}");
    // Of the actions answering observations within the span the peer saw (its two subscriptions match their
    // publishers at different moments of discovery), nearly all answer one it saw.
    assert!(n("actions_within_the_seen_span") > 200 && n("actions_answering_a_seen_observation") * 10 >= n("actions_within_the_seen_span") * 9, "{seen}");
    assert_eq!(seen["q_finite"], true);
    assert_eq!(seen["joint_names"], serde_json::json!(["rootx", "rootz", "rooty", "thigh_joint", "leg_joint", "foot_joint"]));
    assert_eq!(seen["joint_sizes"], serde_json::json!([6, 6, 6]));
    let params: Vec<&str> = seen["params"].as_array().unwrap_or_else(|| panic!("no parameters: {seen}")).iter().map(|p| p.as_str().unwrap()).collect();
    for p in ["env", "mode", "seed", "rate_hz", "action_timeout"] {
        assert!(params.contains(&p), "{p} not in {params:?}");
    }
    // `ros2 param describe`: the settings fixed at start-up say so, with what they are (types: 4 string,
    // 2 integer, 3 double).
    let d = &seen["descriptors"];
    for (name, type_id) in [("env", 4), ("seed", 2), ("action_timeout", 3)] {
        assert_eq!(d[name]["read_only"], true, "{name}: {d}");
        assert_eq!(d[name]["type"], type_id, "{name}: {d}");
        assert!(d[name]["description"].as_str().is_some_and(|s| s.len() > 10), "{name}: {d}");
    }
}

#[test]
fn rclpy_drives_the_lockstep_simulator() {
    ros_env();
    let ns = Netns::new("drive");
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--json", "--env", "Hopper-v4", "--mode", "lockstep", "--seed", "3"]));
    let report = peer(&ns, &["drive", "200"]);
    assert_eq!(report["sent"], 200, "{report}");
    let out = sim.interrupt(10);
    let stats = common::stats_json(&out);
    // Each of rclpy's 200 answers stepped the simulator exactly once.
    assert_eq!(stats["steps"], 200, "{stats}");
    assert_eq!(stats["refused"], 0, "{stats}");
}

/// The rclpy peer, started in the background (for a peer that must listen before the nodes start), its
/// findings going to `out` (a pipe would fill up and stall it before it is read).
fn peer_in_background(ns: &Netns, args: &[&str], out: &std::path::Path) -> std::process::Child {
    peer_command(ns, args).stdout(std::fs::File::create(out).unwrap()).spawn().unwrap()
}

/// What simulators publish for RViz2 and every node with `use_sim_time`: `/clock` in simulated time (steps
/// × dt, with rosgraph_msgs' type alone on the topic), `/tf` with every body in its parent's frame under the
/// namespace's prefix, poses that compose to MuJoCo's own; with `use_sim_time` both nodes stamp from it.
#[test]
fn clock_and_frames_as_rviz_and_sim_time_nodes_take_them() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    let ns = Netns::new("frames");
    let findings = dir.path().join("frames.json");
    let mut seen = peer_in_background(&ns, &["time-and-frames", "20", "/r1"], &findings);
    std::thread::sleep(Duration::from_secs(3));
    let ros = ["--ros-args", "-r", "__ns:=/r1", "-p", "use_sim_time:=true"];
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--json", "--env", "Hopper-v4", "--mode", "lockstep", "--max-steps", "300"]).args(ros));
    // The agent comes once the peer has had time to discover the simulator (which meanwhile sends its first
    // state again and again): on a fast machine the 300 lockstep steps are over in well under a second, and
    // a peer that matched after them saw nothing (an AVX-512 EPYC's CI did).
    std::thread::sleep(Duration::from_secs(3));
    let mut agent = Child::spawn(ns.command(bin("fql_agent")).args(["--env", "Hopper-v4", "--mode", "serve", "--checkpoint", run.join("checkpoint").to_str().unwrap()]).args(ros));
    let stats = common::stats_json(&sim.wait(60));
    assert_eq!(stats["steps"], 300, "{stats}");
    assert!(seen.wait().unwrap().success(), "the rclpy peer failed");
    agent.interrupt(10);
    let text = std::fs::read_to_string(&findings).unwrap();
    let seen: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();

    // `ros2 topic list -t`: one type per topic (ros2-client's own /clock subscription would add a second).
    assert_eq!(seen["types"]["/clock"], serde_json::json!(["rosgraph_msgs/msg/Clock"]), "{}", seen["types"]);
    assert_eq!(seen["types"]["/tf"], serde_json::json!(["tf2_msgs/msg/TFMessage"]), "{}", seen["types"]);
    // Whole steps' times in order, ending at 300 steps of Hopper's dt (4 frames of 2 ms). A subscriber slower
    // than lockstep (Python, here) misses some, as every keep-last topic allows: only the newest time counts.
    let dt = 8_000_000u64;
    let clocks: Vec<u64> = seen["clocks"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).collect();
    let counts = format!("{} clocks, {} observations, {} tf stamps, {} joint states", clocks.len(), seen["observations"].as_array().unwrap().len(),
                         seen["tf"].as_object().unwrap().len(), seen["joints"].as_object().unwrap().len());
    eprintln!("{counts}");
    assert!(clocks.len() > 30, "{counts}");
    assert!(clocks.windows(2).all(|w| w[1] > w[0]) && clocks.iter().all(|c| c % dt == 0), "not rising by whole steps: {:?}", &clocks[..10.min(clocks.len())]);
    assert_eq!(*clocks.last().unwrap(), 300 * dt);
    assert!(seen["best_effort_clocks"].as_u64().unwrap() > 0, "rclcpp's ClockQoS hears nothing");
    // use_sim_time: the states are stamped in simulated time (an episode's first state a nanosecond after
    // the last one before it), the agent's and the simulator's diagnostics too.
    let observations = seen["observations"].as_array().unwrap();
    assert!(observations.len() > 30, "{counts}");
    for o in observations {
        let (stamp, step) = (o[0].as_u64().unwrap(), o[2].as_u64().unwrap());
        assert!(stamp % dt == 0 || (step == 0 && stamp % dt == 1), "observation at step {step} stamped {stamp}");
        assert!(stamp <= 300 * dt + 1);
    }
    for node in ["/r1/fql_sim", "/r1/fql_agent"] {
        let stamps = seen["diagnostics"][node].as_array().unwrap_or_else(|| panic!("no diagnostics from {node}: {}", seen["diagnostics"]));
        assert!(stamps.iter().all(|s| s.as_u64().unwrap() <= 300 * dt + 1), "{node} stamps from the wall clock: {stamps:?}");
    }

    // /tf: Hopper's bodies, each in its parent, prefixed by the namespace; composed from odom they are
    // where MuJoCo's forward kinematics puts the joint state of the same stamp.
    let model = fql::envs::GymTask::new(fql::envs::TaskId::Hopper, Default::default()).unwrap().data().model().clone();
    let names = ["world", "torso", "thigh", "leg", "foot"];
    let tf = seen["tf"].as_object().unwrap();
    let mut compared = 0;
    for (stamp, joints) in seen["joints"].as_object().unwrap() {
        let Some(transforms) = tf.get(stamp) else { continue };
        let edges: Vec<(String, String)> = transforms.as_array().unwrap().iter().map(|t| (t[0].as_str().unwrap().into(), t[1].as_str().unwrap().into())).collect();
        assert_eq!(edges, [("odom", "torso"), ("torso", "thigh"), ("thigh", "leg"), ("leg", "foot")].map(|(a, b)| (format!("r1/{a}"), format!("r1/{b}"))));
        let mut data = fql::mujoco::Data::new(&model).unwrap();
        let qpos: Vec<f64> = joints.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        data.qpos_mut().copy_from_slice(&qpos);
        data.forward().unwrap();
        let mut world = vec![([0.0; 3], [1.0, 0.0, 0.0, 0.0])];
        for t in transforms.as_array().unwrap() {
            let v: Vec<f64> = t[2].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
            let (pp, pq) = world[names.iter().position(|n| format!("r1/{n}") == t[0].as_str().unwrap().replace("r1/odom", "r1/world")).unwrap()];
            let r = fql::envs::frames::rotate(pq, [v[0], v[1], v[2]]);
            world.push(([pp[0] + r[0], pp[1] + r[1], pp[2] + r[2]], fql::envs::frames::multiply(pq, [v[6], v[3], v[4], v[5]])));
        }
        for (b, (x, q)) in world.iter().enumerate().skip(1) {
            let dot: f64 = (0..4).map(|k| q[k] * data.xquat()[4 * b + k]).sum();
            assert!((0..3).all(|k| (x[k] - data.xpos()[3 * b + k]).abs() < 1e-9) && (dot.abs() - 1.0).abs() < 1e-9, "{} at {stamp}", names[b]);
        }
        compared += 1;
    }
    assert!(compared > 30, "{compared} states compared; {counts}");
}

#[test]
fn the_nodes_honour_ros_domain_id() {
    ros_env();
    let ns = Netns::new("domain");
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--env", "Hopper-v4", "--mode", "realtime"]).env("ROS_DOMAIN_ID", "17"));
    let same = peer_on(&ns, &["echo", "2"], Some("17"));
    let other = peer_on(&ns, &["echo", "2"], Some("0"));
    sim.interrupt(10);
    assert!(same["joint_states"].as_u64().unwrap() > 50, "{same}");
    assert_eq!(other["joint_states"], 0, "a peer on domain 0 heard domain 17: {other}");
}

/// Lines of a node's log at WARN or ERROR (the log has no colour codes off a terminal).
fn warnings_and_errors(log: &str) -> Vec<&str> {
    log.lines().filter(|l| l.contains(" WARN ") || l.contains(" ERROR ")).collect()
}

/// A robot stack uses a served policy as it is: rclpy receives the ros2_control commands (one value per
/// actuator, the very actions of `/fql/action`), calls `/fql/get_action` and gets the action the topic path
/// gave for the same observation (a malformed request gets a refusal with the reason), reads both nodes'
/// `/diagnostics`, and sets `checkpoint`: another task's checkpoint and a missing one are refused with the
/// reason while the old model answers on; a newer generation of the served run is taken. Both nodes start and
/// stop without a warning or an error.
#[test]
fn a_robot_stack_uses_the_served_policy_as_it_is() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    let walker = dir.path().join("walker");
    common::run_ok(common::fql().args(["train", "--env", "Walker2d-v4", "--steps", "20", "--out"]).arg(&walker).args(common::SMALL_RUN_SETTINGS));
    ros_env();

    let ns = Netns::new("stack");
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--env", "Hopper-v4", "--mode", "realtime"]));
    let commands = "/forward_effort_controller/commands";
    let mut agent = Child::spawn(ns.command(bin("fql_agent")).args(["--env", "Hopper-v4", "--mode", "serve", "--checkpoint"]).arg(&run).args(["--command-topic", commands]));
    let report = peer(&ns, &["use", "5", commands]);
    let n = report["commands"].as_u64().unwrap();
    assert!(n > 100, "{report}");
    assert_eq!(report["command_sizes"], serde_json::json!([3]), "{report}");
    // Every command is an action of the topic path, value for value: the same units and actuator order.
    assert!(report["commands_that_are_actions"].as_u64().unwrap() + 2 >= n, "{report}");
    assert_eq!(report["parameters"], serde_json::json!([["thigh_joint", "leg_joint", "foot_joint"], commands]), "{report}");
    // The checkpoint served may be set (the one writable parameter of a server); the actuators may not.
    let d = &report["descriptors"];
    assert_eq!((d["checkpoint"]["read_only"].as_bool(), d["actuator_names"]["read_only"].as_bool()), (Some(false), Some(true)), "{d}");
    assert_eq!(report["get_action_same_as_topic"], serde_json::json!([true, true, true, true, true]), "{report}");
    assert_eq!(report["model_step"], 300, "{report}");
    // Each action's unsure scores, as rclpy decodes fql_msgs/msg/Unsure: stamped as the action, quantiles in [0, 1].
    let unsure = report["unsure"].as_u64().unwrap();
    assert!(unsure > 100 && report["unsure_stamped_as_actions"].as_u64().unwrap() + 2 >= unsure, "{report}");
    assert_eq!((&report["unsure_quantiles_in_range"], &report["unsure_model_steps"]), (&serde_json::json!(true), &serde_json::json!([300])), "{report}");
    let short = &report["short_request"];
    assert!(short[0] == false && short[1].as_str().unwrap().contains("2 values"), "{report}");
    assert!(report["nan_request"][0] == false, "{report}");
    let diagnostics = &report["diagnostics"];
    for (node, name) in [("/fql_agent", "fql_agent: policy"), ("/fql_sim", "fql_sim: simulation")] {
        let statuses = diagnostics[node].as_array().unwrap_or_else(|| panic!("no diagnostics from {node}: {report}"));
        // About one a second, over the 5 s watched and the calls after them.
        assert!(statuses.len() >= 4, "{node}: {report}");
        assert!(statuses.iter().all(|s| s["name"] == name), "{report}");
    }
    // The simulator reports an action timeout (ERROR) until the agent answers, if rclpy is there to see it;
    // then all is well.
    let sim_reports = diagnostics["/fql_sim"].as_array().unwrap();
    for r in sim_reports {
        assert!(r["level"] == 0 || (r["level"] == 2 && r["message"].as_str().unwrap().contains("action timeout")), "{report}");
    }
    assert_eq!(sim_reports.last().unwrap()["level"], 0, "{report}");
    // The agent is OK or, on this loaded 2-core machine, warns that its p99 passed the 8 ms control period;
    // a 300-step policy falling about in real time also meets states past what its buffer held (unsure).
    for s in diagnostics["/fql_agent"].as_array().unwrap() {
        let (level, message) = (s["level"].as_u64().unwrap(), s["message"].as_str().unwrap());
        let expected = ["latency p99", "get_action requests refused", "unsure actions"];
        assert!(level == 0 || (level == 1 && expected.iter().any(|e| message.contains(e))), "{report}");
    }
    let agent_status = diagnostics["/fql_agent"].as_array().unwrap().last().unwrap();
    assert_eq!(agent_status["values"]["model_step"], "300", "{report}");
    let p50: f64 = agent_status["values"]["latency_p50_ms"].as_str().unwrap().parse().unwrap();
    assert!(p50 > 0.0 && p50 < 50.0, "{report}");

    // Refused switches: another task, and a path with no checkpoint. The old model answers on.
    let refused = peer(&ns, &["set-checkpoint", walker.to_str().unwrap()]);
    assert!(refused["result"][0] == false && refused["result"][1].as_str().unwrap().contains("Walker2d-v4"), "{refused}");
    let missing = peer(&ns, &["set-checkpoint", dir.path().join("nothing").to_str().unwrap()]);
    assert!(missing["result"][0] == false && missing["result"][1].as_str().unwrap().contains("nothing"), "{missing}");
    // A newer generation of the same run (trained on by 100 steps) is taken.
    common::run_ok(common::fql().args(["train", "--resume"]).arg(&run).args(["--steps", "400"]));
    let newer = peer(&ns, &["set-checkpoint", run.to_str().unwrap()]);
    assert_eq!(newer["result"][0], true, "{newer}");
    let after = peer(&ns, &["use", "2", commands]);
    assert_eq!(after["model_step"], 400, "{after}");
    assert_eq!(after["get_action_same_as_topic"][0], true, "{after}");

    let agent_out = agent.interrupt(10);
    let sim_out = sim.interrupt(10);
    assert!(agent_out.status.success() && sim_out.status.success());
    // The agent's closing counts: each `use` made 6 good requests and 2 malformed ones.
    let counts = String::from_utf8_lossy(&agent_out.stdout);
    assert!(counts.contains(" get_action requests (4 refused)") && counts.contains("1 model switches"), "{counts}");
    let (agent_log, sim_log) = (String::from_utf8_lossy(&agent_out.stderr), String::from_utf8_lossy(&sim_out.stderr));
    // The refusals were answered to the caller, not logged as faults; the realtime simulator's timeout warning
    // is the only one expected (it outlives the agent by a moment), so the agent stops first and the simulator
    // is checked up to its own stop.
    assert!(warnings_and_errors(&agent_log).iter().all(|l| l.contains("get_action")), "{agent_log}");
    let before_stop = sim_log.split("SIGINT").next().unwrap();
    assert!(warnings_and_errors(before_stop).iter().all(|l| l.contains("no action for")), "{sim_log}");
    assert!(agent_log.contains("now serving") && agent_log.contains("step-0000000400"), "{agent_log}");
}

/// A robot stack's own topics, a planar robot simulated by Gymnasium itself behind rclpy: its joints go out on
/// `/joint_states` in the order Gymnasium's model lists them, the served policy answers each on the command
/// topic (event-driven, `--control-rate 0`), and the episode from the first evaluation seed's initial state
/// has exactly the return and length `fql eval --served` predicts for the same checkpoint.
#[test]
fn rclpy_plays_the_robot_and_gets_the_return_fql_eval_served_predicts() {
    use fql::envs::{GymTask, Task, TaskId, TaskOptions};
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    ros_env();
    let predicted = common::run_ok(common::fql().args(["eval", "--served", "--json", "--episodes", "1", "--checkpoint"]).arg(&run));
    let text = String::from_utf8_lossy(&predicted.stdout);
    let line = text.lines().find(|l| l.starts_with('{')).unwrap_or_else(|| panic!("no JSON from fql eval: {text}"));
    let predicted: serde_json::Value = serde_json::from_str(line).unwrap();
    let episode = &predicted["episodes"][0];
    let mut task = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
    task.reset(fql::envs::seeds::EVAL_SEED_BASE).unwrap();
    let init = dir.path().join("init.json");
    std::fs::write(&init, serde_json::json!({"qpos": task.qpos(), "qvel": task.qvel()}).to_string()).unwrap();

    let ns = Netns::new("robot");
    let commands = "/effort_controller/commands";
    let mut agent = Child::spawn(ns.command(bin("fql_agent")).args(["--mode", "serve", "--checkpoint"]).arg(&run)
        .args(["--joint-states", "/joint_states", "--control-rate", "0", "--state-timeout", "60", "--command-topic", commands, "--json"]));
    let gym_python = common::reference_python().to_str().unwrap().to_string();
    let played = peer(&ns, &["robot", "Hopper-v4", init.to_str().unwrap(), &gym_python, commands]);
    let out = agent.interrupt(10);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(played["lost"], 0, "{played}");
    assert_eq!(played["length"], episode["length"], "played {played}, predicted {predicted}");
    assert_eq!(played["return"].as_f64().unwrap().to_bits(), episode["return"].as_f64().unwrap().to_bits(), "played {played}, predicted {predicted}");
    // One command per joint state, three values each; nothing else was sent.
    assert_eq!(played["commands"], played["length"], "{played}");
    assert_eq!(played["command_sizes"], serde_json::json!([3]), "{played}");
    let stats = common::stats_json(&out);
    assert_eq!(stats["robot"]["states_refused"], 0, "{stats}");
    assert_eq!(stats["robot"]["commands"], played["commands"], "{stats}");
}

/// The joint names and a state of Hopper-v4, as a JSON file for the peer to publish.
fn hopper_joints(dir: &std::path::Path) -> std::path::PathBuf {
    use fql::envs::{GymTask, Task, TaskId, TaskOptions};
    let task = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
    let r = task.joint_readings();
    let path = dir.join("joints.json");
    std::fs::write(&path, serde_json::json!({"name": task.spec().joint_names, "position": r.position, "velocity": r.velocity}).to_string()).unwrap();
    path
}

/// On a timer at the task's control rate (125 Hz for Hopper-v4), the commands arrive at that rate, not at the
/// states' 250 Hz: never above it by more than 10 %, and at least half of it (a loaded 2-core machine skips
/// late ticks: 72 Hz beside the binary's other tests, 100 Hz beside a build, so the test has the machine to
/// itself, and `fql bench ros` measures the rate); when the states stop, commanding goes on from the newest
/// state until it is `--state-timeout` old, then stops with one safe (zero) command.
#[test]
fn commands_come_at_the_control_rate_and_stop_with_one_safe_command() {
    let _alone = common::alone();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    ros_env();
    let joints = hopper_joints(dir.path());
    let ns = Netns::new("rate");
    let commands = "/effort_controller/commands";
    let mut agent = Child::spawn(ns.command(bin("fql_agent")).args(["--mode", "serve", "--checkpoint"]).arg(&run)
        .args(["--joint-states", "/joint_states", "--state-timeout", "0.1", "--command-topic", commands, "--json"]));
    let seen = peer(&ns, &["rate", "4", joints.to_str().unwrap(), commands]);
    let out = agent.interrupt(10);
    assert!(out.status.success());
    let rate = seen["rate_hz"].as_f64().unwrap();
    assert!((0.5 * 125.0..=1.1 * 125.0).contains(&rate), "measured {rate} Hz: {seen}");
    // The newest state is acted on until it is 0.1 s old (about 12 more commands), then one zero command. The
    // bound allows 0.2 s: the peer stamps a command when its callback runs, so on a loaded 2-core machine
    // commands sent before the stop are counted after it (a CI measured 16 then the zero); a node that never
    // stopped would send 125 in the peer's one second, one with a 0.5 s timeout 62.
    let after: Vec<&serde_json::Value> = seen["after_stop"].as_array().unwrap().iter().collect();
    let zero = serde_json::json!([0.0, 0.0, 0.0]);
    assert_eq!(after.last(), Some(&&zero), "{seen}");
    assert_eq!(after.iter().filter(|c| ***c == zero).count(), 1, "{seen}");
    assert!(after.len() <= 26, "{seen}");
    let stats = common::stats_json(&out);
    assert_eq!(stats["robot"]["stale_stops"], 1, "{stats}");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(log.contains("stale state"), "{log}");
}

/// A lifecycle manager drives a `--lifecycle managed` server with the `lifecycle_msgs` services as `ros2
/// lifecycle` calls them: it starts unconfigured and commands nothing; an invalid transition is refused; a
/// configure with a corrupt checkpoint fails and the node stays unconfigured; with a good checkpoint set, it
/// configures (by id), activates (by label) and commands; deactivation sends one zero command and then
/// nothing; cleanup and shutdown end in finalized; every step is announced on `transition_event`.
#[test]
fn rclpy_drives_a_managed_server_through_its_lifecycle() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    ros_env();
    let joints = hopper_joints(dir.path());
    // A copy of the run whose networks are garbled.
    let corrupt = dir.path().join("corrupt");
    common::run_ok(std::process::Command::new("cp").arg("-r").arg(&run).arg(&corrupt));
    let generation = fql::train::checkpoint::resolve(&corrupt).unwrap();
    let weights = std::fs::read_dir(&generation).unwrap().map(|e| e.unwrap().path()).find(|p| p.extension().is_some_and(|e| e == "safetensors")).unwrap();
    std::fs::write(&weights, b"not safetensors").unwrap();

    let ns = Netns::new("lifecycle");
    let commands = "/effort_controller/commands";
    let mut agent = Child::spawn(ns.command(bin("fql_agent")).args(["--env", "Hopper-v4", "--mode", "serve", "--lifecycle", "managed", "--checkpoint"]).arg(&corrupt)
        .args(["--joint-states", "/joint_states", "--state-timeout", "0.5", "--command-topic", commands]));
    let seen = peer(&ns, &["lifecycle", run.to_str().unwrap(), joints.to_str().unwrap(), commands]);
    assert!(agent.is_running(), "the node lives on in finalized until stopped");
    let out = agent.interrupt(10);
    assert!(out.status.success());
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(seen["lifecycle_nodes"], serde_json::json!(["/fql_agent"]), "as `ros2 lifecycle nodes` finds it: {seen}");
    assert_eq!(seen["initial"], "unconfigured", "{seen}");
    assert_eq!(seen["states"].as_array().unwrap().len(), 10, "{seen}");
    assert_eq!(seen["transitions_unconfigured"], serde_json::json!([[1, "configure", "configuring"], [5, "shutdown", "shuttingdown"]]), "{seen}");
    assert_eq!(seen["activate_from_unconfigured"], serde_json::json!(["unknown transition", false, false]), "{seen}");
    assert_eq!((&seen["configure_corrupt"], &seen["after_corrupt"]), (&serde_json::json!(false), &serde_json::json!("unconfigured")), "{seen}");
    assert!(log.contains("configure failed, the node stays unconfigured"), "{log}");
    assert_eq!(seen["set_checkpoint"], true, "{seen}");
    assert_eq!((&seen["configure_by_id"], &seen["after_configure"]), (&serde_json::json!(true), &serde_json::json!("inactive")), "{seen}");
    assert_eq!(seen["commands_before_activate"], 0, "nothing is commanded before activation: {seen}");
    assert_eq!((&seen["activate"], &seen["after_activate"]), (&serde_json::json!(true), &serde_json::json!("active")), "{seen}");
    assert!(seen["commands_while_active"].as_u64().unwrap() > 50, "{seen}");
    assert_eq!(seen["deactivate"], true, "{seen}");
    assert_eq!(seen["last_command_after_deactivate"], serde_json::json!([0.0, 0.0, 0.0]), "the safe command: {seen}");
    assert_eq!((&seen["commands_after_deactivate_settled"], &seen["late_commands"]), (&serde_json::json!(0), &serde_json::json!(0)), "{seen}");
    assert_eq!(seen["after_deactivate"], "inactive", "{seen}");
    assert_eq!((&seen["cleanup"], &seen["after_cleanup"]), (&serde_json::json!(true), &serde_json::json!("unconfigured")), "{seen}");
    assert_eq!((&seen["shutdown"], &seen["final"]), (&serde_json::json!(true), &serde_json::json!("finalized")), "{seen}");
    let events: Vec<(u64, String, String)> = seen["events"].as_array().unwrap().iter()
        .map(|e| (e[0].as_u64().unwrap(), e[2].as_str().unwrap().to_string(), e[3].as_str().unwrap().to_string())).collect();
    let want: Vec<(u64, &str, &str)> = vec![
        (1, "unconfigured", "configuring"), (11, "configuring", "unconfigured"),
        (1, "unconfigured", "configuring"), (10, "configuring", "inactive"),
        (3, "inactive", "activating"), (30, "activating", "active"),
        (4, "active", "deactivating"), (40, "deactivating", "inactive"),
        (2, "inactive", "cleaningup"), (20, "cleaningup", "unconfigured"),
        (5, "unconfigured", "shuttingdown"), (50, "shuttingdown", "finalized"),
    ];
    let want: Vec<(u64, String, String)> = want.into_iter().map(|(i, a, b)| (i, a.to_string(), b.to_string())).collect();
    assert_eq!(events, want, "{seen}");
}

/// Started as launch_ros starts a node (`--ros-args -r __node:= -r __ns:= --params-file … -p … -r from:=to`),
/// each node takes its name and namespace, its settings from two parameters files and `-p` (the later file
/// winning for the same node key), and its topics and services relative to the namespace and remapped, as
/// rclpy's graph API and `GetParameters` see them; the served policy then acts on the remapped joint states at
/// the rate the file sets.
#[test]
fn the_nodes_take_the_rcl_command_line_as_a_launch_file_gives_it() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    ros_env();
    let first = dir.path().join("robot.yaml");
    std::fs::write(&first, format!(
        "/**:\n  ros__parameters:\n    use_sim_time: false\n/r1/pilot:\n  ros__parameters:\n    checkpoint: {}\n    joint_states: joints\n    control_rate: 40.0\n    state_timeout: 0.5\n",
        run.display())).unwrap();
    let second = dir.path().join("override.yaml");
    std::fs::write(&second, "r1:\n  pilot:\n    ros__parameters:\n      control_rate: 25\n").unwrap();

    let ns = Netns::new("rclargs");
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--env", "Hopper-v4", "--mode", "realtime", "--ros-args", "-r", "__node:=hopper", "-r", "__ns:=/r1",
        "-p", "command_topic:=cmd", "-r", "joint_states:=/hw/joint_states"]));
    let mut agent = Child::spawn(ns.command(bin("fql_agent")).args(["--env", "Hopper-v4", "--mode", "serve", "--ros-args", "-r", "__node:=pilot", "-r", "__ns:=/r1", "--params-file"])
        .arg(&first).args(["-p", "command_topic:=cmd", "--params-file"]).arg(&second).args(["-r", "joints:=/hw/joint_states", "-r", "fql/get_action:=policy/get_action", "--"]));
    let seen = peer(&ns, &["graph", "3", "/r1/pilot", "/r1/cmd", "control_rate", "joint_states", "command_topic", "state_timeout", "mode", "namespace"]);
    assert!(agent.is_running() && sim.is_running(), "{seen}");
    agent.interrupt(10);
    sim.interrupt(10);

    let nodes = seen["nodes"].as_array().unwrap();
    assert!(nodes.contains(&"/r1/pilot".into()) && nodes.contains(&"/r1/hopper".into()), "{seen}");
    assert!(!nodes.contains(&"/fql_agent".into()) && !nodes.contains(&"/fql_sim".into()), "{seen}");
    let has = |k: &str, t: &str| seen[k].as_array().unwrap().contains(&t.into());
    assert!(has("subscribes", "/hw/joint_states"), "{seen}");
    assert!(has("publishes", "/r1/cmd") && has("publishes", "/r1/fql/status") && has("publishes", "/diagnostics"), "{seen}");
    assert!(has("services", "/r1/policy/get_action") && has("services", "/r1/pilot/get_parameters"), "{seen}");
    let p = &seen["parameters"];
    assert_eq!(p["control_rate"], 25.0, "{seen}");
    assert_eq!(p["state_timeout"], 0.5, "{seen}");
    assert_eq!((&p["joint_states"], &p["command_topic"], &p["mode"], &p["namespace"]), (&"joints".into(), &"cmd".into(), &"serve".into(), &"/r1".into()), "{seen}");
    // 25 commands a second from the file, not the task's 125 (within 20 %: a function check on a shared
    // machine, not a benchmark).
    let rate = seen["commands_per_second"].as_f64().unwrap();
    assert!((rate - 25.0).abs() <= 5.0, "{rate} commands/s: {seen}");
}

/// What the rcl command line gives that the node cannot take is refused before DDS starts, with exit code 2
/// (a usage error), naming the parameter and where it came from; rcl's options the nodes do not implement
/// are refused by name, never ignored.
#[test]
fn a_ros_command_line_the_nodes_cannot_take_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let bad_type = dir.path().join("bad_type.yaml");
    std::fs::write(&bad_type, "fql_agent:\n  ros__parameters:\n    control_rate: fast\n").unwrap();
    let mixed = dir.path().join("mixed.yaml");
    std::fs::write(&mixed, "/**:\n  ros__parameters:\n    sims: [/a, 2]\n").unwrap();
    let missing = dir.path().join("missing.yaml");
    let ns = Netns::new("rclrefuse");
    let path = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let cases: Vec<(&str, Vec<String>, Vec<String>)> = vec![
        ("fql_agent", vec!["--ros-args".into(), "-p".into(), "speed:=1".into()], vec!["fql_agent has no parameter speed".into(), "control_rate".into()]),
        ("fql_agent", vec!["--ros-args".into(), "--params-file".into(), path(&bad_type)], vec!["parameter control_rate".into(), path(&bad_type), "a double, not string".into()]),
        ("fql_agent", vec!["--ros-args".into(), "--params-file".into(), path(&mixed)], vec![path(&mixed), "one type".into()]),
        ("fql_agent", vec!["--ros-args".into(), "--params-file".into(), path(&missing)], vec!["cannot read the parameters file".into(), path(&missing)]),
        ("fql_agent", vec!["--mode".into(), "serve".into(), "--control-rate".into(), "5".into(), "--ros-args".into(), "-p".into(), "control_rate:=6.0".into()], vec!["--control-rate on the command line and the parameter control_rate".into()]),
        ("fql_agent", vec!["--ros-args".into(), "-e".into(), "/enclave".into()], vec!["-e is not supported".into()]),
        ("fql_sim", vec!["--ros-args".into(), "--disable-rosout-logs".into()], vec!["--disable-rosout-logs is not supported".into()]),
        ("fql_sim", vec!["--ros-args".into(), "--unknown".into()], vec!["unknown ROS argument".into()]),
        ("fql_sim", vec!["--ros-args".into(), "-p".into(), "seed:=1.5".into()], vec!["parameter seed".into(), "an integer, not double 1.5".into()]),
        ("fql_sim", vec!["--ros-args".into(), "-r".into(), "__ns:=relative".into()], vec!["__ns takes an absolute namespace".into()]),
        ("fql_sim", vec!["--namespace".into(), "/a".into(), "--ros-args".into(), "-r".into(), "__ns:=/b".into()], vec!["give one".into()]),
        ("fql_sim", vec!["__ns:=/a".into()], vec!["--ros-args -r __ns:=/a".into()]),
    ];
    for (node, args, wanted) in cases {
        let out = ns.command(bin(node)).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{node} {args:?}: {err}");
        for w in &wanted {
            assert!(err.contains(w.as_str()), "{node} {args:?}: {w:?} not in {err}");
        }
        assert!(!err.contains("DDS participant up"), "{node} {args:?} started DDS: {err}");
    }
}
