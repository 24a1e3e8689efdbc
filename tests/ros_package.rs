//! fql as a ROS 2 package, as a robot engineer's workspace builds and starts it: colcon (pip-installed
//! colcon-core, colcon-ros, colcon-cargo and colcon-ros-cargo, with cargo-ament-build, and no ROS) builds the
//! checkout in a workspace's `src/`, reusing this build's target directory, into the install layout `ros2 run`
//! and `ros2 launch` look for; the launch files, read as launch_ros reads them (`tests/reference/launch_stub.py`:
//! launch itself is not on the registries CI reaches), start the installed nodes with the command lines
//! launch_ros would give them, in private network namespaces.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{Child, Netns};

/// The target directory this test binary was built in (`target/`, holding `release/`).
fn target_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_fql")).parent().unwrap().parent().unwrap().to_path_buf()
}

/// A workspace with the checkout in `src/fql`, built by colcon; returns the workspace and its install/fql.
fn built_workspace() -> (tempfile::TempDir, PathBuf) {
    let venv = common::colcon_venv();
    let ws = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(ws.path().join("src")).unwrap();
    std::os::unix::fs::symlink(common::repo(), ws.path().join("src/fql")).unwrap();
    // colcon builds into build/fql: this build's own target directory, so nothing is compiled twice.
    std::fs::create_dir_all(ws.path().join("build")).unwrap();
    std::os::unix::fs::symlink(target_dir(), ws.path().join("build/fql")).unwrap();
    let path = format!("{}:{}", venv.join("bin").display(), std::env::var("PATH").unwrap_or_default());
    // `--tests` besides the documented `--release`: cargo then resolves the features `cargo test` built with
    // (dev-dependencies unify a few), so nothing is rebuilt, and the binaries the other tests are running
    // are not replaced under them.
    let mut colcon = Command::new(venv.join("bin/colcon"));
    colcon.current_dir(ws.path()).env("PATH", path).args(["build", "--packages-select", "fql", "--cargo-args", "--release", "--tests"]);
    // What cargo set for this test process (CARGO_MANIFEST_DIR, CARGO_PKG_*, OUT_DIR, its LD_LIBRARY_PATH) is
    // not the workspace's: build scripts that watch those variables would make colcon's cargo rebuild.
    for (k, _) in std::env::vars_os() {
        let k = k.to_string_lossy().into_owned();
        if (k.starts_with("CARGO_") && k != "CARGO_HOME") || k == "CARGO" || k == "OUT_DIR" {
            colcon.env_remove(&k);
        }
    }
    let target = target_dir();
    let library_path: Vec<String> = std::env::var("LD_LIBRARY_PATH").unwrap_or_default().split(':').filter(|p| !p.is_empty() && !Path::new(p).starts_with(&target) && !p.contains("/.rustup/")).map(str::to_string).collect();
    if library_path.is_empty() { colcon.env_remove("LD_LIBRARY_PATH") } else { colcon.env("LD_LIBRARY_PATH", library_path.join(":")) };
    let out = colcon.output().unwrap();
    let log = format!("{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "colcon build failed:\n{log}");
    let install = ws.path().join("install/fql");
    (ws, install)
}

#[test]
fn colcon_builds_the_checkout_into_the_layout_ros2_run_finds() {
    let (ws, install) = built_workspace();
    // colcon reports success even when it fell back to a plain cargo build (bin/, no index): the layout tells.
    assert!(!install.join("bin").exists(), "colcon built a plain cargo package: package.xml was not taken");
    for exe in ["fql", "fql_sim", "fql_agent"] {
        let p = install.join("lib/fql").join(exe);
        let mode = std::os::unix::fs::PermissionsExt::mode(&std::fs::metadata(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).permissions());
        assert!(mode & 0o111 != 0, "{} is not executable", p.display());
    }
    for file in [
        "share/ament_index/resource_index/packages/fql",
        "share/fql/package.xml",
        "share/fql/launch/train.launch.py",
        "share/fql/launch/serve.launch.py",
        "share/fql/launch/two_robots.launch.py",
        "share/fql/config/ros/serve.yaml",
        "share/fql/config/ros/sim.yaml",
        "share/fql/config/ros/train.yaml",
        "share/fql/config/hopper.toml",
    ] {
        assert!(install.join(file).is_file(), "{file} is not in the install space");
    }
    assert_eq!(std::fs::read(install.join("share/fql/package.xml")).unwrap(), std::fs::read(common::repo().join("package.xml")).unwrap());

    // `source install/setup.bash`, then find the executable as `ros2 run fql fql_sim` does: the first prefix
    // on AMENT_PREFIX_PATH whose ament index lists fql, then its lib/fql/.
    let setup = ws.path().join("install/setup.bash");
    let env = Command::new("bash").arg("-c").arg(format!("source {} && echo \"$AMENT_PREFIX_PATH\"", setup.display())).output().unwrap();
    assert!(env.status.success(), "{}", String::from_utf8_lossy(&env.stderr));
    let prefixes = String::from_utf8(env.stdout).unwrap();
    let prefix = prefixes.trim().split(':').map(PathBuf::from).find(|p| p.join("share/ament_index/resource_index/packages/fql").is_file())
        .unwrap_or_else(|| panic!("no prefix on AMENT_PREFIX_PATH={prefixes} holds fql"));
    assert_eq!(prefix.canonicalize().unwrap(), install.canonicalize().unwrap());

    // The installed simulator, started as `ros2 run fql fql_sim --ros-args ...` starts it.
    let ns = Netns::new("colcon");
    let out = ns.command(prefix.join("lib/fql/fql_sim"))
        .args(["--env", "Hopper-v4", "--mode", "realtime", "--json", "--ros-args", "-r", "__ns:=/r1", "-r", "__node:=hopper", "-p", "max_steps:=25"])
        .output()
        .unwrap();
    let stats = stats(&out);
    assert_eq!(stats["steps"], 25, "{stats}");
}

/// One launch file read as launch_ros reads it, with `args` as `ros2 launch fql FILE args` gives them.
fn launched(install: &Path, file: &str, dir: &Path, args: &[String]) -> serde_json::Value {
    let python = common::colcon_venv().join("bin/python");
    // Each launch file's generated parameter files in a folder of their own.
    let out = dir.join(file);
    std::fs::create_dir_all(&out).unwrap();
    let o = Command::new(python)
        .arg(common::repo().join("tests/reference/launch_stub.py"))
        .arg(install.join("share/fql/launch").join(file))
        .arg(install.join("share/fql"))
        .arg(install.join("lib/fql"))
        .arg(&out)
        .args(args)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{file}: {text}\n{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(text.lines().last().unwrap()).unwrap()
}

fn spawn(ns: &Netns, node: &serde_json::Value) -> Child {
    let cmd: Vec<String> = node["cmd"].as_array().unwrap().iter().map(|a| a.as_str().unwrap().to_string()).collect();
    Child::spawn(ns.command(&cmd[0]).args(&cmd[1..]).arg("--").arg("--json"))
}

/// A node's `--json` counts, after a clean exit.
fn stats(out: &std::process::Output) -> serde_json::Value {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    common::stats_json(out)
}

/// train.launch.py starts a lockstep simulator and a training agent in one namespace that learn together
/// to the run's budget; two_robots.launch.py brings up two simulated robots and their policy servers in
/// /robot1 and /robot2, each server acting on its own robot's states only (no cross-talk: each gets the
/// states its own simulator published, and each simulator is commanded).
#[test]
fn the_launch_files_start_the_installed_nodes_as_launch_ros_would() {
    let (ws, install) = built_workspace();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);

    let train = launched(&install, "train.launch.py", dir.path(), &["namespace:=/t1".into(), "steps:=100000".into(), format!("out:={}", dir.path().join("ros-run").display())]);
    assert_eq!(train["nodes"].as_array().unwrap().len(), 2, "{train}");
    let serve = launched(&install, "serve.launch.py", dir.path(), &[format!("checkpoint:={}", run.display()), "namespace:=/robot9".into()]);
    assert_eq!(serve["nodes"][0]["namespace"], "/robot9", "{serve}");
    let two = launched(&install, "two_robots.launch.py", dir.path(), &[format!("checkpoint1:={}", run.display()), format!("checkpoint2:={}", run.display())]);
    assert_eq!(two["nodes"].as_array().unwrap().len(), 4, "{two}");

    // Shut down as ros2 launch does, mid-run: SIGINT to every node (SIGTERM to whichever is still up 5 s
    // later); the training agent checkpoints where it stands.
    let ns = Netns::new("launch");
    let nodes = train["nodes"].as_array().unwrap();
    let mut sim = spawn(&ns, &nodes[0]);
    let mut agent = spawn(&ns, &nodes[1]);
    let progress = dir.path().join("ros-run/progress.json");
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while !std::fs::read_to_string(&progress).is_ok_and(|p| p.contains("\"step\"")) && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
    }
    std::thread::sleep(Duration::from_secs(2));
    let agent_stats = stats(&agent.interrupt(5));
    let sim_stats = stats(&sim.terminate(5));
    let transitions = agent_stats["transitions"].as_u64().unwrap();
    assert!(transitions > 0 && transitions < 100_000, "{agent_stats}");
    assert!(sim_stats["steps"].as_u64().unwrap() >= transitions, "{sim_stats}");
    let latest = std::fs::read_to_string(dir.path().join("ros-run/checkpoint/LATEST")).unwrap();
    assert!(latest.trim().starts_with("step-"), "{latest}");

    let ns = Netns::new("robots");
    let mut children: Vec<Child> = two["nodes"].as_array().unwrap().iter().map(|n| spawn(&ns, n)).collect();
    std::thread::sleep(Duration::from_secs(4));
    // Servers first, so that each sees no state after its simulator stops.
    let agents: Vec<serde_json::Value> = [1, 3].iter().map(|&i| stats(&children[i].interrupt(10))).collect();
    let sims: Vec<serde_json::Value> = [0, 2].iter().map(|&i| stats(&children[i].interrupt(10))).collect();
    for (a, s) in agents.iter().zip(&sims) {
        let (states, steps) = (a["robot"]["joint_states"].as_u64().unwrap(), s["steps"].as_u64().unwrap());
        assert!(states > 100 && states <= steps + s["episodes"].as_u64().unwrap() + 2, "a server got states its robot did not publish: {a} {s}");
        assert!(a["robot"]["commands"].as_u64().unwrap() > 100, "{a}");
        assert!(s["timeout_steps"].as_u64().unwrap() * 2 < steps, "a robot was not commanded: {s}");
    }
    drop(ws);
}

/// The parameter files the launch files name, given straight to the nodes as `--params-file`, are taken
/// whole: every key is a parameter of the node it is for.
#[test]
fn the_shipped_parameter_files_are_every_nodes_own() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    let config = common::repo().join("config/ros");
    let ns = Netns::new("params");
    let mut sim = Child::spawn(ns.command(common::bin("fql_sim")).args(["--json", "--ros-args", "--params-file"]).arg(config.join("sim.yaml")).args(["-p", "max_steps:=300"]));
    let mut agent = Child::spawn(ns.command(common::bin("fql_agent")).args(["--json", "--ros-args", "--params-file"]).arg(config.join("serve.yaml"))
        .arg("-p").arg(format!("checkpoint:={}", run.display())));
    let s = stats(&sim.wait(60));
    let a = stats(&agent.interrupt(10));
    assert_eq!(s["steps"], 300, "{s}");
    assert!(a["robot"]["commands"].as_u64().unwrap() > 100, "{a}");
    let mut train = Child::spawn(ns.command(common::bin("fql_sim")).args(["--json", "--ros-args", "--params-file"]).arg(config.join("train.yaml")));
    let mut train_agent = Child::spawn(ns.command(common::bin("fql_agent")).args(["--json", "--steps", "200", "--out"]).arg(dir.path().join("t"))
        .args(["--ros-args", "--params-file"]).arg(config.join("train.yaml")));
    let t = stats(&train_agent.wait(60));
    train.interrupt(10);
    assert_eq!(t["transitions"], 200, "{t}");
}
