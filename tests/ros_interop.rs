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

fn peer_on(ns: &Netns, args: &[&str], domain: Option<&str>) -> serde_json::Value {
    let env = ros_env();
    let python = &env.iter().find(|(k, _)| k == "ROS_PYTHON").unwrap().1;
    let mut cmd = ns.command(python);
    cmd.arg(common::repo().join("tests/reference/ros_peer.py")).args(args);
    for (k, v) in env {
        cmd.env(k, v);
    }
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
    let seen = peer(&ns, &["echo", "4"]);
    assert!(agent.is_running() && sim.is_running());
    agent.interrupt(10);
    sim.interrupt(10);

    // 125 steps/s for 4 s: the peer sees the stream, and the actions answer the observations it saw.
    let n = |k: &str| seen[k].as_u64().unwrap_or_else(|| panic!("{k}: {seen}"));
    assert!(n("observations") > 200 && n("actions") > 200 && n("joint_states") > 200, "{seen}");
    assert_eq!(seen["observation_sizes"], serde_json::json!([11]), "{seen}");
    assert_eq!(seen["action_sizes"], serde_json::json!([3]), "{seen}");
    assert!(seen["action_max_abs"].as_f64().unwrap() <= 1.0, "{seen}");
    assert!(n("actions_answering_a_seen_observation") * 10 >= n("actions") * 9, "{seen}");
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
    let stats: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    // Each of rclpy's 200 answers stepped the simulator exactly once.
    assert_eq!(stats["steps"], 200, "{stats}");
    assert_eq!(stats["refused"], 0, "{stats}");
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
    // The agent is OK or, on this loaded 2-core machine, warns that its p99 passed the 8 ms control period.
    for s in diagnostics["/fql_agent"].as_array().unwrap() {
        let (level, message) = (s["level"].as_u64().unwrap(), s["message"].as_str().unwrap());
        assert!(level == 0 || (level == 1 && (message.contains("latency p99") || message.contains("get_action requests refused"))), "{report}");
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
