//! `fql replay` against Gymnasium itself (gymnasium 1.4.0 on MuJoCo 2.3.2, which simulates these models
//! bit-identically to Debian's 2.2.2): random initial states and 1000 random actions for each of the five tasks.

mod common;

use std::path::Path;

use fql::envs::replay::ReplayStep;

const TOLERANCE: f64 = 1e-9;

fn read_lines(path: &Path) -> Vec<ReplayStep> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= TOLERANCE * b.abs().max(1.0)
}

/// Compares one replay with Gymnasium's trajectory and returns the largest difference seen.
fn compare(name: &str, ours: &[ReplayStep], gym: &[ReplayStep]) -> f64 {
    assert_eq!(ours.len(), gym.len(), "{name}: fql ran {} steps, Gymnasium {}", ours.len(), gym.len());
    let mut worst: f64 = 0.0;
    for (i, (o, g)) in ours.iter().zip(gym).enumerate() {
        for (field, x, y) in [("qpos", &o.qpos, &g.qpos), ("qvel", &o.qvel, &g.qvel), ("obs", &o.obs, &g.obs)] {
            assert_eq!(x.len(), y.len(), "{name} step {i}: {field} sizes");
            for (j, (a, b)) in x.iter().zip(y).enumerate() {
                assert!(close(*a, *b), "{name} step {i}: {field}[{j}] fql {a} vs Gymnasium {b}");
                worst = worst.max((a - b).abs());
            }
        }
        assert!(close(o.reward, g.reward), "{name} step {i}: reward fql {} vs Gymnasium {}", o.reward, g.reward);
        assert_eq!(o.terminated, g.terminated, "{name} step {i}: terminated");
        worst = worst.max((o.reward - g.reward).abs());
    }
    worst
}

#[test]
fn replay_matches_gymnasium_on_all_five_tasks() {
    let dir = tempfile::tempdir().unwrap();
    let script = common::repo().join("tests/reference/gym_reference.py");
    common::run_ok(std::process::Command::new(common::reference_python()).arg(&script).arg(dir.path()).args(["20261212", "1000"]));
    let mut cases: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".case.json"))
        .collect();
    cases.sort();
    assert_eq!(cases.len(), 11, "two cases per task, and Ant with contact forces");
    let mut full_length = std::collections::HashSet::new();
    for case in &cases {
        let name = case.file_name().unwrap().to_string_lossy().trim_end_matches(".case.json").to_string();
        let task = name.rsplit_once('-').unwrap().0.trim_end_matches("-contact");
        let out = dir.path().join(format!("{name}.fql.jsonl"));
        common::run_ok(common::fql().args(["replay", "--env", task, "--case"]).arg(case).arg("--out").arg(&out));
        let gym = read_lines(&dir.path().join(format!("{name}.expected.jsonl")));
        let worst = compare(&name, &read_lines(&out), &gym);
        if gym.len() == 1000 {
            full_length.insert(task.to_string());
        }
        eprintln!("{name}: {} steps, largest difference {worst:e}", gym.len());
    }
    assert_eq!(full_length.len(), 5, "every task compared over 1000 steps: {full_length:?}");
}
