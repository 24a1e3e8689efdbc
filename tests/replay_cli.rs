//! `fql replay` refuses bad input with a non-zero exit and a one-line reason, and leaves no output behind.

mod common;

use std::path::Path;

fn replay(env: &str, case: &Path, out: &Path) -> (bool, String) {
    let o = common::fql().args(["replay", "--env", env, "--case"]).arg(case).arg("--out").arg(out).output().unwrap();
    (o.status.success(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn hopper_case(qpos_len: usize, actions: &str) -> String {
    let qpos = vec!["0.0"; qpos_len].join(", ");
    format!(r#"{{"qpos": [{qpos}], "qvel": [0, 0, 0, 0, 0, 0], "actions": {actions}}}"#)
}

/// Runs a bad case and checks the failure: non-zero exit, exactly one line that mentions `needle`, no output.
fn refused(env: &str, case_text: &str, needle: &str) {
    let dir = tempfile::tempdir().unwrap();
    let case = dir.path().join("case.json");
    std::fs::write(&case, case_text).unwrap();
    let out = dir.path().join("out.jsonl");
    let (ok, stderr) = replay(env, &case, &out);
    assert!(!ok, "accepted: {case_text}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one-line reason, got: {stderr}");
    assert!(lines[0].contains(needle), "reason {:?} should mention {needle:?}", lines[0]);
    assert!(!out.exists(), "no output after a refusal");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary left behind");
}

#[test]
fn good_case_writes_one_line_per_step() {
    let dir = tempfile::tempdir().unwrap();
    let case = dir.path().join("case.json");
    let init = "[0, 1.25, 0, 0, 0, 0]";
    std::fs::write(&case, format!(r#"{{"qpos": {init}, "qvel": [0,0,0,0,0,0], "actions": [[0,0,0],[0.5,-0.5,1],[1,1,1]], "terminate_when_unhealthy": false}}"#)).unwrap();
    let out = dir.path().join("out.jsonl");
    let (ok, stderr) = replay("Hopper-v4", &case, &out);
    assert!(ok, "{stderr}");
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 3);
    for l in &lines {
        assert_eq!(l["qpos"].as_array().unwrap().len(), 6);
        assert_eq!(l["qvel"].as_array().unwrap().len(), 6);
        assert_eq!(l["obs"].as_array().unwrap().len(), 11);
        assert!(l["reward"].is_f64());
        assert_eq!(l["terminated"], false);
    }
}

#[test]
fn stops_after_termination() {
    let dir = tempfile::tempdir().unwrap();
    let case = dir.path().join("case.json");
    // rootz 0.5 is below Hopper's healthy range: the first step terminates.
    std::fs::write(&case, r#"{"qpos": [0, 0.5, 0, 0, 0, 0], "qvel": [0,0,0,0,0,0], "actions": [[0,0,0],[0,0,0]]}"#).unwrap();
    let out = dir.path().join("out.jsonl");
    assert!(replay("Hopper-v4", &case, &out).0);
    let text = std::fs::read_to_string(&out).unwrap();
    assert_eq!(text.lines().count(), 1);
    assert!(text.contains(r#""terminated":true"#));
}

#[test]
fn wrong_sizes_are_refused() {
    refused("Hopper-v4", &hopper_case(5, "[[0,0,0]]"), "qpos has 5 values, but this task needs 6");
    refused("Hopper-v4", &hopper_case(6, "[[0,0,0],[0,0]]"), "actions[1]");
    refused("Hopper-v4", r#"{"qpos": [0,1.25,0,0,0,0], "qvel": [0], "actions": []}"#, "qvel has 1 values");
}

#[test]
fn non_finite_numbers_are_refused() {
    // JSON has no NaN or infinity: Python's json.dump writes them as NaN / Infinity, and 1e999 overflows.
    refused("Hopper-v4", &hopper_case(6, "[[0,NaN,0]]"), "not a valid case");
    refused("Hopper-v4", &hopper_case(6, "[[0,Infinity,0]]"), "not a valid case");
    refused("Hopper-v4", &hopper_case(6, "[[0,1e999,0]]"), "not a valid case");
}

#[test]
fn malformed_and_missing_input_is_refused() {
    refused("Hopper-v4", "{\"qpos\": [0,", "not a valid case");
    refused("Hopper-v4", r#"{"qvel": [], "actions": []}"#, "missing field `qpos`");
    refused("Hopper-v4", r#"{"qpos": "abc", "qvel": [], "actions": []}"#, "not a valid case");
    refused("Pendulum-v1", &hopper_case(6, "[]"), "unknown task \"Pendulum-v1\"");
    refused("Hopper-v4", &hopper_case(6, "[]").replace("}", r#", "use_contact_forces": true}"#), "Ant-v4 option");
    let dir = tempfile::tempdir().unwrap();
    let (ok, stderr) = replay("Hopper-v4", &dir.path().join("absent.json"), &dir.path().join("o.jsonl"));
    assert!(!ok);
    assert!(stderr.contains("cannot read case file") && stderr.contains("absent.json"), "{stderr}");
}

#[test]
fn missing_model_files_say_how_to_install_them() {
    let dir = tempfile::tempdir().unwrap();
    let case = dir.path().join("case.json");
    std::fs::write(&case, hopper_case(6, "[]")).unwrap();
    let o = common::fql()
        .env("FQL_MODELS", dir.path())
        .args(["replay", "--env", "Hopper-v4", "--case"])
        .arg(&case)
        .arg("--out")
        .arg(dir.path().join("o.jsonl"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("hopper.xml not found") && stderr.contains("setup.sh"), "{stderr}");
}

/// A task file that cannot be used is refused before anything is simulated, naming the file and the key (or
/// what MuJoCo said of its model).
#[test]
fn bad_task_files_are_refused_by_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let shipped = std::fs::read_to_string(common::repo().join("config/tasks/hopper-v4.toml")).unwrap();
    let case = hopper_case(6, "[[0, 0, 0]]");
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p.display().to_string()
    };
    let typo = write("typo.toml", &shipped.replace("frame_skip = 4", "frame_skip = 4\nframe_skips = 4"));
    refused(&typo, &case, "unknown field `frame_skips`");
    refused(&typo, &case, "typo.toml");
    let body = write("body.toml", &shipped.replace("position = \"root_joint\"", "position = \"body\"\nbody = \"pelvis\""));
    refused(&body, &case, "no body \"pelvis\"");
    std::fs::write(dir.path().join("broken.xml"), "<mujoco><worldbody><geom type=\"nonsense\"/></worldbody></mujoco>").unwrap();
    let broken = write("broken.toml", &shipped.replace("gymnasium:hopper.xml", "broken.xml"));
    refused(&broken, &case, "broken.xml");
    refused(&dir.path().join("absent.toml").display().to_string(), &case, "cannot read task file");
    // The shipped file itself, named by its path, is Hopper-v4.
    let out = dir.path().join("out.jsonl");
    let (ok, stderr) = replay(&common::repo().join("config/tasks/hopper-v4.toml").display().to_string(), &dir.path().join("none.json"), &out);
    assert!(!ok && stderr.contains("cannot read case file"), "{stderr}");
}
