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
    PYTHON.get_or_init(|| {
        if let Some(p) = std::env::var_os("FQL_PYTHON") {
            return PathBuf::from(p);
        }
        let venv = repo().join(".venv");
        let python = venv.join("bin/python");
        let ready = Command::new(&python).args(["-c", "import gymnasium, mujoco"]).output().is_ok_and(|o| o.status.success());
        if !ready {
            run_ok(Command::new("python3").arg("-m").arg("venv").arg(&venv));
            run_ok(Command::new(venv.join("bin/pip")).args(["install", "--quiet", "--disable-pip-version-check", "-r"]).arg(repo().join("tests/reference/requirements.txt")));
        }
        python
    })
}

pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    assert!(out.status.success(), "{cmd:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    out
}
