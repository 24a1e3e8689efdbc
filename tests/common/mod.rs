//! Helpers shared by the end-to-end tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

pub fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

pub fn fql() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fql"))
}

/// Python with the reference packages of `tests/reference/requirements.txt`: `$FQL_PYTHON`, else the
/// repository's `.venv`, which is created here if it is missing (as `launch_scripts/setup.sh --test` does).
pub fn reference_python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON.get_or_init(|| match std::env::var_os("FQL_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => venv_python(".venv", "requirements.txt", "import gymnasium, mujoco"),
    })
}

/// Python with the independent readers of `tests/reference/readers-requirements.txt` (the Rerun SDK, mcap and
/// mcap-ros2-support): the repository's `.venv-readers`, created here if it is missing.
pub fn readers_python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON.get_or_init(|| venv_python(".venv-readers", "readers-requirements.txt", "import rerun, mcap_ros2, rosbags"))
}

/// colcon with its Rust extensions and cargo-ament-build (`tests/reference/colcon-requirements.txt`): the
/// repository's `.venv-colcon`, created here if it is missing.
pub fn colcon_venv() -> &'static Path {
    static VENV: OnceLock<PathBuf> = OnceLock::new();
    VENV.get_or_init(|| {
        let python = venv_python(".venv-colcon", "colcon-requirements.txt", "import colcon_ros_cargo, colcon_package_selection, colcon_bash, yaml");
        python.parent().unwrap().parent().unwrap().to_path_buf()
    })
}

fn venv_python(dir: &str, requirements: &str, probe: &str) -> PathBuf {
    let venv = repo().join(dir);
    let python = venv.join("bin/python");
    let ready = Command::new(&python).args(["-c", probe]).output().is_ok_and(|o| o.status.success());
    if !ready {
        run_ok(Command::new("python3").arg("-m").arg("venv").arg(&venv));
        run_ok(Command::new(venv.join("bin/pip")).args(["install", "--quiet", "--disable-pip-version-check", "-r"]).arg(repo().join("tests/reference").join(requirements)));
    }
    python
}

/// The counts a node prints as its last line with `--json`.
pub fn stats_json(out: &Output) -> serde_json::Value {
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.lines().last().unwrap_or("")).unwrap_or_else(|e| panic!("{e}: stdout {text:?}, stderr {}", String::from_utf8_lossy(&out.stderr)))
}

pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    assert!(out.status.success(), "{cmd:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    out
}

/// A private network namespace holding only `lo` (up, multicast on), removed on drop. Every test that starts
/// DDS runs inside one: discovery multicasts on every interface, and no packet may leave the machine.
/// It holds a [`Share`] of the machine while it lives.
pub struct Netns {
    pub name: String,
    _share: Share,
}

/// A test's hold on this 2-core machine. The tests of one binary run side by side, each with its nodes,
/// training runs and Python peers, and a test that checks a rate (commands per second at a timer's pace)
/// would measure the others' load: [`alone`] waits until no other test holds a share and keeps them out
/// until it is dropped; [`Netns::new`] and [`small_run`] take a shared one. A test thread's later holds
/// nest in its first.
pub struct Share(());

static MACHINE: std::sync::RwLock<()> = std::sync::RwLock::new(());

enum Hold {
    Shared(#[allow(dead_code)] std::sync::RwLockReadGuard<'static, ()>),
    Alone(#[allow(dead_code)] std::sync::RwLockWriteGuard<'static, ()>),
}

thread_local! {
    /// This thread's hold and how many shares it has alive: taking the lock again on the same thread
    /// could deadlock behind a waiting writer.
    static HOLD: std::cell::RefCell<(Option<Hold>, usize)> = const { std::cell::RefCell::new((None, 0)) };
}

/// The machine to this test alone, from now until the share is dropped (take it first in the test).
pub fn alone() -> Share {
    take(true)
}

/// A share of the machine beside the binary's other tests.
pub fn shared() -> Share {
    take(false)
}

fn take(alone: bool) -> Share {
    HOLD.with(|h| {
        let mut h = h.borrow_mut();
        if h.1 == 0 {
            h.0 = Some(if alone {
                Hold::Alone(MACHINE.write().unwrap_or_else(|e| e.into_inner()))
            } else {
                Hold::Shared(MACHINE.read().unwrap_or_else(|e| e.into_inner()))
            });
        } else {
            assert!(!alone || matches!(h.0, Some(Hold::Alone(_))), "common::alone() must be a test's first hold");
        }
        h.1 += 1;
    });
    Share(())
}

impl Drop for Share {
    fn drop(&mut self) {
        HOLD.with(|h| {
            let mut h = h.borrow_mut();
            h.1 -= 1;
            if h.1 == 0 {
                h.0 = None;
            }
        });
    }
}

impl Netns {
    pub fn new(tag: &str) -> Netns {
        let share = shared();
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let name = format!("fql-{tag}-{}-{}", std::process::id(), N.fetch_add(1, std::sync::atomic::Ordering::Relaxed));
        run_ok(Command::new("ip").args(["netns", "add", &name]));
        let ns = Netns { name, _share: share };
        run_ok(Command::new("ip").args(["-n", &ns.name, "link", "set", "lo", "up"]));
        run_ok(Command::new("ip").args(["-n", &ns.name, "link", "set", "lo", "multicast", "on"]));
        ns
    }

    /// `program` run inside the namespace.
    pub fn command(&self, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.name]).arg(program);
        c
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = Command::new("ip").args(["netns", "del", &self.name]).output();
    }
}

pub const NETNS_ENV: &str = "FQL_TEST_NETNS";

/// Runs the calling test's body inside a fresh network namespace: outside one, re-runs this very test
/// (`name`, the test's path in its binary) inside a new namespace and returns `false` once it has passed there;
/// inside, returns `true`, and the caller runs its body (which may then start DDS in-process).
pub fn enter_netns(name: &str) -> bool {
    if std::env::var_os(NETNS_ENV).is_some() {
        return true;
    }
    let ns = Netns::new("t");
    let exe = std::env::current_exe().unwrap();
    let out = ns
        .command(&exe)
        .args([name, "--exact", "--nocapture", "--test-threads", "1"])
        .env(NETNS_ENV, &ns.name)
        .output()
        .unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{name} failed inside {}:\n{text}", ns.name);
    assert!(text.contains("1 passed"), "{name} did not run inside the namespace:\n{text}");
    false
}

/// A child process stopped with SIGINT (then killed) when dropped, so a failing test leaves nothing behind.
pub struct Child(pub Option<std::process::Child>);

impl Child {
    pub fn spawn(cmd: &mut Command) -> Child {
        Child(Some(cmd.stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped()).spawn().unwrap()))
    }

    /// Sends SIGINT and waits up to `secs` for a clean exit; returns its output.
    pub fn interrupt(&mut self, secs: u64) -> Output {
        let pid = self.0.as_ref().expect("running").id() as i32;
        unsafe { libc::kill(pid, libc::SIGINT) };
        self.finish(secs, "stop within {secs} s of SIGINT")
    }

    /// Sends SIGTERM and waits up to `secs` for a clean exit; returns its output.
    pub fn terminate(&mut self, secs: u64) -> Output {
        let pid = self.0.as_ref().expect("running").id() as i32;
        unsafe { libc::kill(pid, libc::SIGTERM) };
        self.finish(secs, "stop within {secs} s of SIGTERM")
    }

    /// Waits up to `secs` for the process to end by itself; returns its output.
    pub fn wait(&mut self, secs: u64) -> Output {
        self.finish(secs, "finish within {secs} s")
    }

    fn finish(&mut self, secs: u64, what: &str) -> Output {
        let mut child = self.0.take().expect("running");
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(secs);
        while std::time::Instant::now() < deadline {
            if child.try_wait().unwrap().is_some() {
                return child.wait_with_output().unwrap();
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = child.kill();
        let out = child.wait_with_output().unwrap();
        panic!("did not {}:\n{}", what.replace("{secs}", &secs.to_string()), String::from_utf8_lossy(&out.stderr));
    }

    pub fn is_running(&mut self) -> bool {
        self.0.as_mut().is_some_and(|c| c.try_wait().unwrap().is_none())
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

pub fn bin(name: &str) -> PathBuf {
    match name {
        "fql_sim" => PathBuf::from(env!("CARGO_BIN_EXE_fql_sim")),
        "fql_agent" => PathBuf::from(env!("CARGO_BIN_EXE_fql_agent")),
        _ => PathBuf::from(env!("CARGO_BIN_EXE_fql")),
    }
}

/// A short Hopper-v4 run of `fql train` into `out` (200 warm-up steps, an evaluation of one episode at 300).
pub fn small_run(out: &Path, seed: u64) {
    let _share = shared();
    let o = fql()
        .args(["train", "--env", "Hopper-v4", "--seed", &seed.to_string(), "--steps", "300", "--out"])
        .arg(out)
        .args(SMALL_RUN_SETTINGS)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The settings of [`small_run`], for other commands that must match it.
pub const SMALL_RUN_SETTINGS: [&str; 6] = ["--set", "common.learning_starts=200", "--set", "common.eval_every=300", "--set", "common.eval_episodes=1"];

/// A robot of the test's own: a cart on a rail (slide joint `slider`, motor `push`) carrying a pole on a
/// hinge (`hinge`, motor `twist`), rewarded for running along x while the pole stays up. Writes
/// `DIR/cart.xml` and `DIR/NAME.toml` (whose `[[observation]]` parts are `observation`) and returns the
/// task file.
pub fn cart_task(dir: &Path, name: &str, observation: &[&str]) -> PathBuf {
    std::fs::write(dir.join("cart.xml"), CART_XML).unwrap();
    // `tip_offset`: the pole's tip as seen from the track's origin, a part of the model's kinematics.
    let part = |p: &str| match p {
        "tip_offset" => "part = \"offset\"\nkind = \"site\"\nfrom = \"tip\"\nto = \"origin\"".to_string(),
        _ => format!("part = \"{p}\""),
    };
    let parts: String = observation.iter().map(|p| format!("[[observation]]\n{}\n", part(p))).collect();
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, format!("name = \"CartRunner-v0\"\nmax_episode_steps = 200\n\n[model]\nfile = \"cart.xml\"\nframe_skip = 2\n\n{parts}\n{CART_REWARD}")).unwrap();
    path
}

pub const CART_XML: &str = r#"<mujoco model="cart_runner">
  <option timestep="0.01"/>
  <worldbody>
    <geom name="floor" type="plane" size="20 1 0.1"/>
    <site name="origin" pos="0 0 0"/>
    <body name="cart" pos="0 0 0.1">
      <joint name="slider" type="slide" axis="1 0 0" damping="0.1"/>
      <geom name="cart" type="box" size="0.1 0.05 0.05" mass="1"/>
      <body name="pole">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="0.01"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 0.5" size="0.02" mass="0.1"/>
        <site name="tip" pos="0 0 0.5"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="push" joint="slider" gear="10" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="twist" joint="hinge" gear="1" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"#;

const CART_REWARD: &str = r#"[[reward]]
term = "forward_velocity"
weight = 1.0
position = "root_joint"

[[reward]]
term = "healthy"
weight = 1.0

[[reward]]
term = "control_cost"
weight = 0.01

[health]
terminate_when_unhealthy = true

[[health.range]]
of = "qpos"
joint = "hinge"
above = -0.5
below = 0.5

[reset]
noise = 0.01
"#;
