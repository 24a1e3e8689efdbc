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

/// Task files this test writes for the six v4 tasks the project does not ship by name, on the Gymnasium
/// wheel's own model files, replayed step for step against Gymnasium: the schema is general, not the five in disguise.
#[test]
fn task_files_of_tasks_not_shipped_match_gymnasium() {
    let dir = tempfile::tempdir().unwrap();
    let python = common::reference_python();
    let where_ = "import gymnasium, os; print(os.path.join(os.path.dirname(gymnasium.__file__), 'envs', 'mujoco', 'assets'))";
    let assets = common::run_ok(std::process::Command::new(python).args(["-c", where_]));
    let assets = String::from_utf8(assets.stdout).unwrap().trim().to_string();
    let pendulum = format!(
        "name = \"InvertedPendulum-v4\"\n[model]\nfile = \"{assets}/inverted_pendulum.xml\"\nframe_skip = 2\n\
         [[observation]]\npart = \"qpos\"\n[[observation]]\npart = \"qvel\"\n\
         [[reward]]\nterm = \"healthy\"\nweight = 1.0\n\
         [health]\nfinite = true\n[[health.range]]\nof = \"qpos\"\nindex = 1\nmin = -0.2\nmax = 0.2\n\
         [reset]\nnoise = 0.01\n"
    );
    let swimmer = format!(
        "name = \"Swimmer-v4\"\n[model]\nfile = \"{assets}/swimmer.xml\"\nframe_skip = 4\n\
         [[observation]]\npart = \"qpos\"\nskip = 2\n[[observation]]\npart = \"qvel\"\n\
         [[reward]]\nterm = \"forward_velocity\"\nweight = 1.0\nposition = \"root_joint\"\n\
         [[reward]]\nterm = \"control_cost\"\nweight = 1e-4\n\
         [reset]\nnoise = 0.1\n"
    );
    // A target drawn per episode, hinge angles as cosines and sines, a fingertip's offset, a distance paid
    // before the step moves.
    let reacher = format!(
        "name = \"Reacher-v4\"\nmax_episode_steps = 50\n[model]\nfile = \"{assets}/reacher.xml\"\nframe_skip = 2\n\
         [[observation]]\npart = \"qpos\"\njoints = [\"joint0\", \"joint1\"]\nfunction = \"cos\"\n\
         [[observation]]\npart = \"qpos\"\njoints = [\"joint0\", \"joint1\"]\nfunction = \"sin\"\n\
         [[observation]]\npart = \"qpos\"\nskip = 2\n\
         [[observation]]\npart = \"qvel\"\njoints = [\"joint0\", \"joint1\"]\n\
         [[observation]]\npart = \"offset\"\nfrom = \"fingertip\"\nto = \"target\"\n\
         [[reward]]\nterm = \"distance\"\nweight = 1.0\nfrom = \"fingertip\"\nto = \"target\"\nat = \"start\"\n\
         [[reward]]\nterm = \"control_cost\"\nweight = 1.0\n\
         [reset]\nnoise = 0.1\nvelocity_noise = 0.005\n\
         [[reset.target]]\njoints = [\"target_x\", \"target_y\"]\nlow = -0.2\nhigh = 0.2\nradius = 0.2\n"
    );
    // Sines and cosines of two hinges, the constraint forces, a point held near a place, weighted joint
    // velocities, and the end of an episode by a site's height.
    let double = format!(
        "name = \"InvertedDoublePendulum-v4\"\n[model]\nfile = \"{assets}/inverted_double_pendulum.xml\"\nframe_skip = 5\n\
         [[observation]]\npart = \"qpos\"\njoints = [\"slider\"]\n\
         [[observation]]\npart = \"qpos\"\njoints = [\"hinge\", \"hinge2\"]\nfunction = \"sin\"\n\
         [[observation]]\npart = \"qpos\"\njoints = [\"hinge\", \"hinge2\"]\nfunction = \"cos\"\n\
         [[observation]]\npart = \"qvel\"\nclip = 10.0\n\
         [[observation]]\npart = \"qfrc_constraint\"\nclip = 10.0\n\
         [[reward]]\nterm = \"healthy\"\nweight = 10.0\n\
         [[reward]]\nterm = \"position_cost\"\nfrom = \"tip\"\nkind = \"site\"\nweights = [0.01, 0.0, 1.0]\ncenter = [0.0, 0.0, 2.0]\n\
         [[reward]]\nterm = \"velocity_cost\"\njoints = [\"hinge\", \"hinge2\"]\nweights = [1e-3, 5e-3]\n\
         [[health.range]]\nof = \"site\"\nname = \"tip\"\naxis = \"z\"\nabove = 1.0\n\
         [reset]\nnoise = 0.1\nvelocity = \"normal\"\n"
    );
    // A position paid as a reward (the torso's height over the time step), an impact cost capped at 10.
    let standup = format!(
        "name = \"HumanoidStandup-v4\"\n[model]\nfile = \"{assets}/humanoidstandup.xml\"\nframe_skip = 5\n\
         [[observation]]\npart = \"qpos\"\nskip = 2\n[[observation]]\npart = \"qvel\"\n[[observation]]\npart = \"cinert\"\n\
         [[observation]]\npart = \"cvel\"\n[[observation]]\npart = \"qfrc_actuator\"\n[[observation]]\npart = \"cfrc_ext\"\n\
         [[reward]]\nterm = \"coordinate\"\nindex = 2\nweight = 333.3333333333333\n\
         [[reward]]\nterm = \"healthy\"\nweight = 1.0\n[[reward]]\nterm = \"control_cost\"\nweight = 0.1\n\
         [[reward]]\nterm = \"contact_cost\"\nweight = 0.5e-6\nmax = 10.0\n\
         [reset]\nnoise = 1e-2\n"
    );
    // Pusher-v4: Pusher-v5's file on v4's model, its distances paid before the step.
    let v5_pusher = std::fs::read_to_string(common::repo().join("config/tasks/v5/pusher-v5.toml")).unwrap();
    let pusher = v5_pusher
        .replace("name = \"Pusher-v5\"", "name = \"Pusher-v4\"")
        .replace("gymnasium:pusher_v5.xml", "gymnasium:pusher.xml")
        .replace("term = \"distance\"", "term = \"distance\"\nat = \"start\"");
    assert_eq!(pusher.matches("at = \"start\"").count(), 2);
    let tasks = ["InvertedPendulum-v4", "Swimmer-v4", "Reacher-v4", "InvertedDoublePendulum-v4", "HumanoidStandup-v4", "Pusher-v4"];
    for (name, text) in tasks.iter().zip([&pendulum, &swimmer, &reacher, &double, &standup, &pusher]) {
        std::fs::write(dir.path().join(format!("{name}.toml")), text).unwrap();
    }
    let script = common::repo().join("tests/reference/gym_reference.py");
    common::run_ok(std::process::Command::new(python).arg(&script).arg(dir.path()).args(["20261223", "1000"]).args(tasks));
    let mut lengths = std::collections::BTreeMap::new();
    for task in tasks {
        for k in 0..2 {
            let name = format!("{task}-{k}");
            let case = dir.path().join(format!("{name}.case.json"));
            let out = dir.path().join(format!("{name}.fql.jsonl"));
            common::run_ok(common::fql().args(["replay", "--env"]).arg(dir.path().join(format!("{task}.toml"))).arg("--case").arg(&case).arg("--out").arg(&out));
            let gym = read_lines(&dir.path().join(format!("{name}.expected.jsonl")));
            let worst = compare(&name, &read_lines(&out), &gym);
            eprintln!("{name}: {} steps, largest difference {worst:e}", gym.len());
            lengths.entry(task).or_insert_with(Vec::new).push(gym.len());
        }
    }
    // The swimmer and the reacher never end; the pendulum falls past 0.2 rad and ends where Gymnasium ends it.
    assert_eq!(lengths["Swimmer-v4"], [1000, 1000]);
    assert_eq!(lengths["Reacher-v4"], [1000, 1000]);
    assert_eq!(lengths["HumanoidStandup-v4"], [1000, 1000]);
    assert_eq!(lengths["Pusher-v4"], [1000, 1000]);
    assert!(lengths["InvertedPendulum-v4"].iter().any(|&n| n < 1000), "{lengths:?}");
    assert!(lengths["InvertedDoublePendulum-v4"].iter().all(|&n| n < 1000), "the random actions topple it: {lengths:?}");
}

/// The Gymnasium v5 task files in `config/tasks/v5/` (all eleven of its MuJoCo tasks), and two of them with other arguments than the
/// defaults, written from the files by changing only the keys the arguments name, replayed step for step
/// against `gymnasium.make(id, **arguments)`: v5's arguments are task-file keys.
#[test]
fn gymnasium_v5_task_files_match_gymnasium_with_their_arguments() {
    let dir = tempfile::tempdir().unwrap();
    let v5 = common::repo().join("config/tasks/v5");
    let files = ["hopper", "walker2d", "half_cheetah", "ant", "humanoid", "swimmer", "inverted_pendulum", "inverted_double_pendulum", "reacher", "pusher", "humanoid_standup"];
    let mut tasks: Vec<(String, String, std::path::PathBuf)> = Vec::new();
    for f in files {
        let path = v5.join(format!("{f}-v5.toml"));
        let name = fql::envs::task_file::TaskDef::load(&path).unwrap().name;
        tasks.push((name.clone(), name, path));
    }
    // Other arguments: the same file with the keys they name changed.
    let variants = [
        (
            "hopper",
            r#"Hopper-v5-args=Hopper-v5:{"forward_reward_weight": 2.0, "ctrl_cost_weight": 0.01, "healthy_reward": 0.5, "healthy_angle_range": [-0.3, 0.3]}"#,
            vec![
                ("weight = 1.0                    # forward_reward_weight", "weight = 2.0"),
                ("weight = 1e-3                   # ctrl_cost_weight", "weight = 0.01"),
                ("weight = 1.0                    # healthy_reward", "weight = 0.5"),
                ("above = -0.2\nbelow = 0.2", "above = -0.3\nbelow = 0.3"),
            ],
        ),
        (
            "ant",
            r#"Ant-v5-args=Ant-v5:{"contact_cost_weight": 0.001, "contact_force_range": [-0.5, 2.0], "ctrl_cost_weight": 0.2}"#,
            vec![
                ("weight = 5e-4                   # contact_cost_weight", "weight = 0.001"),
                ("clip = [-1.0, 1.0]", "clip = [-0.5, 2.0]"),
                ("weight = 0.5\n", "weight = 0.2\n"),
            ],
        ),
    ];
    for (file, arg, edits) in &variants {
        let mut text = std::fs::read_to_string(v5.join(format!("{file}-v5.toml"))).unwrap();
        for (from, to) in edits {
            assert!(text.contains(from), "{file}: {from:?}");
            text = text.replace(from, to);
        }
        let label = arg.split_once('=').unwrap().0.to_string();
        let path = dir.path().join(format!("{label}.toml"));
        std::fs::write(&path, text).unwrap();
        tasks.push((label, arg.to_string(), path));
    }
    let python = common::reference_python();
    let script = common::repo().join("tests/reference/gym_reference.py");
    common::run_ok(std::process::Command::new(python).arg(&script).arg(dir.path()).args(["20261224", "1000"]).args(tasks.iter().map(|t| &t.1)));
    let mut compared = std::collections::BTreeMap::new();
    let mut pushed_back = false;
    for (label, _, path) in &tasks {
        for k in 0..2 {
            let name = format!("{label}-{k}");
            let case = dir.path().join(format!("{name}.case.json"));
            let out = dir.path().join(format!("{name}.fql.jsonl"));
            common::run_ok(common::fql().args(["replay", "--env"]).arg(path).arg("--case").arg(&case).arg("--out").arg(&out));
            let gym = read_lines(&dir.path().join(format!("{name}.expected.jsonl")));
            let worst = compare(&name, &read_lines(&out), &gym);
            eprintln!("{name}: {} steps, largest difference {worst:e}", gym.len());
            compared.entry(label.clone()).or_insert_with(Vec::new).push(gym.len());
            if label == "InvertedDoublePendulum-v5" {
                // The cart starts at its rail's end: the rail's constraint force (the last entry) is compared too.
                pushed_back |= gym.iter().any(|s| s.obs.last().is_some_and(|f| *f != 0.0));
            }
        }
    }
    assert_eq!(compared.len(), files.len() + variants.len());
    assert!(pushed_back, "a constraint force other than zero was observed");
    // The tasks that never end ran all 1000 steps; the others ended where Gymnasium ended them.
    for never_ends in ["HalfCheetah-v5", "Swimmer-v5", "Reacher-v5", "Pusher-v5", "HumanoidStandup-v5"] {
        assert_eq!(compared[never_ends], [1000, 1000], "{never_ends}");
    }
}
