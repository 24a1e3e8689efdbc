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
}

#[test]
fn rclpy_drives_the_lockstep_simulator() {
    ros_env();
    let ns = Netns::new("drive");
    let mut sim = Child::spawn(ns.command(bin("fql_sim")).args(["--env", "Hopper-v4", "--mode", "lockstep", "--seed", "3"]));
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
