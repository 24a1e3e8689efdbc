//! The trainer's command line end to end: `fql train` on Hopper-v4 writes a run that `fql eval` reloads and
//! `fql report` summarises; bad configs, bad checkpoints and checkpoints of another task are refused with a
//! reason.

mod common;

use std::path::Path;
use std::process::Output;

fn fql(args: &[&str]) -> Output {
    common::fql().args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A short Hopper run: 100 warm-up steps, 100 training steps, an evaluation of one episode every 100 steps.
fn short_run(out: &Path, seed: u64) -> Output {
    fql(&[
        "train", "--env", "Hopper-v4", "--seed", &seed.to_string(), "--steps", "200", "--out", out.to_str().unwrap(),
        "--set", "common.learning_starts=100", "--set", "common.eval_every=100", "--set", "common.eval_episodes=1",
        "--set", "telemetry.action_sample_every=100",
    ])
}

#[test]
fn train_eval_report_round_trip_and_refusals() {
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");
    let (a, b) = (runs.join("s0"), runs.join("s1"));
    for (run, seed) in [(&a, 0), (&b, 1)] {
        let o = short_run(run, seed);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(stdout(&o).contains("step      200: evaluation mean return"), "{}", stdout(&o));
        for f in ["run.json", "config.toml", "evaluations.jsonl", "episodes.jsonl", "losses.jsonl", "checkpoint/LATEST"] {
            assert!(run.join(f).exists(), "{f} missing");
        }
        // Each evaluation episode's length beside its return, within Hopper's 1 000-step limit.
        for line in std::fs::read_to_string(run.join("evaluations.jsonl")).unwrap().lines() {
            let e: serde_json::Value = serde_json::from_str(line).unwrap();
            let (returns, lengths) = (e["returns"].as_array().unwrap(), e["lengths"].as_array().unwrap());
            assert_eq!(returns.len(), lengths.len(), "{line}");
            assert!(lengths.iter().all(|l| (1..=1000).contains(&l.as_u64().unwrap())), "{line}");
        }
    }

    // The checkpoint reloads and acts; evaluation is deterministic (fixed seeds, no noise).
    let ckpt = a.join("checkpoint");
    let eval = |env: &str| fql(&["eval", "--checkpoint", ckpt.to_str().unwrap(), "--env", env, "--episodes", "2"]);
    let (e1, e2) = (eval("Hopper-v4"), eval("Hopper-v4"));
    assert!(e1.status.success(), "{}", stderr(&e1));
    // Environment steps and training steps (the 100 warm-up steps train nothing), each named.
    assert!(stdout(&e1).contains("mean return") && stdout(&e1).contains("after 200 environment steps and 100 training steps"), "{}", stdout(&e1));
    assert_eq!(stdout(&e1), stdout(&e2));
    // Every action component of every step counted for the share at the bounds (Hopper: 3 per step).
    let text = stdout(&e1);
    let steps: usize = text.lines().filter_map(|l| l.split(" length ").nth(1)).map(|n| n.trim().parse::<usize>().unwrap()).sum();
    let bound = text.lines().find(|l| l.starts_with("actions at the bounds")).unwrap_or_else(|| panic!("{text}"));
    let share: f64 = bound.split(": ").nth(1).and_then(|r| r.split(" %").next()).unwrap().parse().unwrap();
    assert!(bound.ends_with(&format!("of {} components", 3 * steps)) && (0.0..=100.0).contains(&share), "{bound}");
    // The run directory itself names its latest checkpoint, as for `--resume`.
    let by_run = fql(&["eval", "--checkpoint", a.to_str().unwrap(), "--env", "Hopper-v4", "--episodes", "2"]);
    assert_eq!(stdout(&by_run), stdout(&e1), "{}", stderr(&by_run));

    // Another task's sizes are refused, naming the mismatch; without --env the checkpoint's own task is taken.
    let other = eval("Walker2d-v4");
    assert!(!other.status.success());
    assert!(stderr(&other).contains("Hopper-v4"), "{}", stderr(&other));
    let own = fql(&["eval", "--checkpoint", ckpt.to_str().unwrap(), "--episodes", "2"]);
    assert_eq!(stdout(&own), stdout(&e1), "{}", stderr(&own));

    // Step / Seed / Final over both seeds; the plot lands beside the runs, earlier plots are skipped.
    let r = fql(&["report", a.to_str().unwrap(), b.to_str().unwrap()]);
    assert!(r.status.success(), "{}", stderr(&r));
    let table = stdout(&r);
    // The learner named with what the runs changed from the shipped config (evaluation settings aside).
    assert!(table.contains("| Hopper-v4 | fql [common.learning_starts=100] | 2 | 200 |"), "{table}");
    let png = runs.join("Hopper-v4.png");
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
    let mut all: Vec<String> = std::fs::read_dir(&runs).unwrap().map(|e| e.unwrap().path().display().to_string()).collect();
    all.sort();
    let again = common::fql().arg("report").args(&all).output().unwrap();
    assert!(again.status.success(), "{}", stderr(&again));
    assert_eq!(stdout(&again).lines().take(3).collect::<Vec<_>>(), table.lines().take(3).collect::<Vec<_>>());

    // Figure 5 from the run's own snapshots: at steps 100 and 200, each dimension's 40 bins holding every sample.
    let snapshots: Vec<serde_json::Value> = std::fs::read_to_string(a.join("actions.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(snapshots.iter().map(|h| h["step"].as_u64().unwrap()).collect::<Vec<_>>(), [100, 200]);
    for h in &snapshots {
        for set in ["buffer", "background"] {
            let dims = h[set].as_array().unwrap();
            assert_eq!(dims.len(), 3, "Hopper's three action dimensions");
            assert!(dims.iter().all(|c| c.as_array().unwrap().len() == 40 && c.as_array().unwrap().iter().map(|n| n.as_u64().unwrap()).sum::<u64>() == 1000), "{h}");
        }
    }
    let figure = runs.join("runs-s0-actions.png");
    assert!(table.contains("Hopper-v4 | fql") && stdout(&r).contains(figure.to_str().unwrap()), "{}", stdout(&r));
    assert_eq!(&std::fs::read(&figure).unwrap()[..4], b"\x89PNG");

    // The mechanism per run, at its evaluations after training started (step 100 trained nothing yet).
    let m = fql(&["report", "--mechanism", a.to_str().unwrap()]);
    let mechanism = stdout(&m);
    assert!(mechanism.contains("runs/s0 (Hopper-v4, 200 steps)") && mechanism.contains("held-out accuracy"), "{mechanism}");
    let rows: Vec<&str> = mechanism.lines().filter(|l| l.starts_with("| 200 |")).collect();
    assert_eq!(rows.len(), 1, "{mechanism}");
    assert!(!rows[0].contains('–'), "every mechanism column logged: {}", rows[0]);

    // Discriminators fitted to the run's own latent pairs: every shape at the one rate, each a finite loss.
    let d = fql(&["bench", "discriminator", a.to_str().unwrap(), "--lr", "0.001", "--batches", "20", "--held-out", "4"]);
    assert!(d.status.success(), "{}", stderr(&d));
    let table = stdout(&d);
    let fits: Vec<&str> = table.lines().filter(|l| l.starts_with("| ") && l.contains("| 0.001 |")).collect();
    assert_eq!(fits.iter().map(|l| l.split('|').nth(1).unwrap().trim()).collect::<Vec<_>>(), ["linear", "32", "64", "128", "32-32", "64-64", "128-128"]);
    assert!(fits.iter().all(|l| l.split('|').nth(3).unwrap().trim().parse::<f32>().is_ok_and(f32::is_finite)), "{table}");

    // Every file of the generation is verified, not only the model's: a truncated replay buffer and a garbled
    // trainer state are refused by name, each restored afterwards.
    let latest = std::fs::read_to_string(ckpt.join("LATEST")).unwrap();
    let gen = ckpt.join(latest.trim());
    for (file, damage) in [("replay_buffer.bin", "truncate"), ("trainer.json", "garble")] {
        let path = gen.join(file);
        let good = std::fs::read(&path).unwrap();
        let bad = if damage == "truncate" { good[..good.len() / 2].to_vec() } else { b"{not json".to_vec() };
        std::fs::write(&path, bad).unwrap();
        let o = eval("Hopper-v4");
        assert!(!o.status.success(), "{file} {damage}d: {}", stdout(&o));
        assert!(stderr(&o).contains(file), "{}", stderr(&o));
        std::fs::write(&path, good).unwrap();
    }
    // A corrupted weights file is refused, and the error says which file.
    let weights = std::fs::read_dir(&gen).unwrap().map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "safetensors")).expect("a safetensors file");
    let mut bytes = std::fs::read(&weights).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xFF;
    std::fs::write(&weights, &bytes).unwrap();
    let corrupt = eval("Hopper-v4");
    assert!(!corrupt.status.success());
    let name = weights.file_name().unwrap().to_str().unwrap();
    assert!(stderr(&corrupt).contains(name), "{}", stderr(&corrupt));

    // A directory that holds no run is an error, not an empty table.
    let none = fql(&["report", dir.path().join("nothing").to_str().unwrap()]);
    assert!(!none.status.success());
}

#[test]
fn bad_configs_are_refused_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let train = |extra: &[&str]| {
        let mut args = vec!["train", "--env", "Hopper-v4", "--steps", "10", "--out", out.to_str().unwrap()];
        args.extend_from_slice(extra);
        fql(&args)
    };
    for (extra, needle) in [
        (&["--set", "fql.beta=-1"][..], "fql.beta"),
        (&["--set", "fql.no_such_key=1"][..], "no_such_key"),
        (&["--set", "common.gamma=nan"][..], "common.gamma"),
        (&["--algo", "bogus"][..], "bogus"),
        // A setting the chosen learner would not read is refused, naming the one it reads.
        (&["--algo", "td3", "--set", "common.learning_starts=10"][..], "td3.learning_starts"),
        (&["--set", "sac.tau=0.1"][..], "sac learner"),
        // A value of the wrong type is the override's fault, not the shipped file's.
        (&["--set", "common.batch_size=-1"][..], "--set common.batch_size=-1: "),
    ] {
        let o = train(extra);
        assert!(!o.status.success(), "accepted {extra:?}");
        assert!(stderr(&o).contains(needle) && !stderr(&o).contains("shipped for"), "{extra:?}: {}", stderr(&o));
    }
    let missing = train(&["--config", dir.path().join("absent.toml").to_str().unwrap()]);
    assert!(!missing.status.success());
    assert!(stderr(&missing).contains("absent.toml"), "{}", stderr(&missing));
    let broken = dir.path().join("broken.toml");
    std::fs::write(&broken, "task = \"Hopper-v4\"\n[common\n").unwrap();
    let o = train(&["--config", broken.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("broken.toml"), "{}", stderr(&o));
    assert!(!out.join("checkpoint").exists(), "nothing trained on a refused config");
}

/// Waits until `path` names a checkpoint generation of at least `step`.
fn wait_for_checkpoint(path: &Path, step: u64, child: &mut std::process::Child) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    loop {
        let latest = std::fs::read_to_string(path).unwrap_or_default();
        if latest.trim().strip_prefix("step-").and_then(|s| s.parse::<u64>().ok()).is_some_and(|s| s >= step) {
            return;
        }
        assert!(child.try_wait().unwrap().is_none(), "the run ended before its checkpoint");
        assert!(std::time::Instant::now() < deadline, "no checkpoint at step {step}");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

#[test]
fn a_run_killed_at_a_random_moment_resumes_to_the_same_networks() {
    use rand::Rng;
    let dir = tempfile::tempdir().unwrap();
    let (whole, killed) = (dir.path().join("whole"), dir.path().join("killed"));
    let args = |out: &Path| -> Vec<String> {
        ["train", "--env", "Hopper-v4", "--seed", "4", "--steps", "500", "--out", out.to_str().unwrap(),
         "--set", "common.learning_starts=150", "--set", "common.eval_every=100", "--set", "common.eval_episodes=1",
         "--set", "fql.hidden=64", "--set", "fql.cvae_hidden=64"]
            .map(String::from).to_vec()
    };
    let o = common::fql().args(args(&whole)).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let mut child = common::fql().args(args(&killed)).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    wait_for_checkpoint(&killed.join("checkpoint/LATEST"), 200, &mut child);
    // kill -9 somewhere in the next stretch: mid-step, mid-evaluation or mid-checkpoint.
    std::thread::sleep(std::time::Duration::from_millis(rand::rng().random_range(0..1500)));
    child.kill().unwrap();
    child.wait().unwrap();
    let at = std::fs::read_to_string(killed.join("checkpoint/LATEST")).unwrap();
    let o = common::fql().args(["train", "--resume", killed.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "resume after a kill at {at}: {}", String::from_utf8_lossy(&o.stderr));
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap_or_else(|e| panic!("{}/{f}: {e}", d.display()));
    assert!(read(&whole, "checkpoint/step-0000000500/model.safetensors") == read(&killed, "checkpoint/step-0000000500/model.safetensors"),
            "networks differ after a kill at {at} and a resume");
    assert_eq!(read(&whole, "evaluations.jsonl"), read(&killed, "evaluations.jsonl"));
    assert_eq!(read(&whole, "episodes.jsonl"), read(&killed, "episodes.jsonl"));
    // No half-written generation is ever left behind.
    for e in std::fs::read_dir(killed.join("checkpoint")).unwrap() {
        let name = e.unwrap().file_name().into_string().unwrap();
        assert!(name == "LATEST" || name.starts_with("step-"), "leftover {name}");
    }
}

/// SIGTERM (a cluster's preemption, `scontrol requeue`) stops a run at the next step with a checkpoint there,
/// exiting 143 as a process killed by it would; the resumed run ends with the networks, buffer and logs of
/// one never stopped. It comes more than once, as on Slurm (to every process of the job, and passed on by the
/// task): a repeat must not cut the checkpoint short.
#[test]
fn a_run_stopped_by_sigterm_checkpoints_where_it_stands_and_resumes_bit_identically() {
    use rand::Rng;
    let dir = tempfile::tempdir().unwrap();
    let (whole, stopped) = (dir.path().join("whole"), dir.path().join("stopped"));
    let args = |out: &Path| -> Vec<String> {
        ["train", "--env", "Hopper-v4", "--seed", "5", "--steps", "500", "--out", out.to_str().unwrap(),
         "--set", "common.learning_starts=150", "--set", "common.eval_every=100", "--set", "common.eval_episodes=1",
         "--set", "fql.hidden=64", "--set", "fql.cvae_hidden=64"]
            .map(String::from).to_vec()
    };
    let o = common::fql().args(args(&whole)).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut child = common::fql().args(args(&stopped)).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped()).spawn().unwrap();
    wait_for_checkpoint(&stopped.join("checkpoint/LATEST"), 200, &mut child);
    std::thread::sleep(std::time::Duration::from_millis(rand::rng().random_range(0..1000)));
    // SIGTERM, and again every 2 ms until it ends (apart enough not to merge into one pending signal), so that a
    // repeat lands in the step and in the checkpoint it asked for.
    while child.try_wait().unwrap().is_none() {
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    let out = child.wait_with_output().unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(143), "{log}");
    let at: u64 = std::fs::read_to_string(stopped.join("checkpoint/LATEST")).unwrap().trim().trim_start_matches("step-").parse().unwrap();
    assert!(log.contains(&format!("stopped by SIGTERM at step {at}, checkpointed")), "{log}");
    assert!((200..500).contains(&at), "stopped at {at}");
    let o = common::fql().args(["train", "--resume", stopped.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "resume after SIGTERM at {at}: {}", String::from_utf8_lossy(&o.stderr));
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap_or_else(|e| panic!("{}/{f}: {e}", d.display()));
    // The manifest too, byte for byte: its counters are written in name order.
    for f in ["checkpoint/step-0000000500/model.safetensors", "checkpoint/step-0000000500/replay_buffer.bin", "checkpoint/step-0000000500/manifest.json", "evaluations.jsonl", "episodes.jsonl"] {
        assert!(read(&whole, f) == read(&stopped, f), "{f} differs after SIGTERM at {at} and a resume");
    }
}

/// A damaged newest checkpoint is never passed over silently: resuming is refused naming the older
/// generation that is intact and how to use it, and `--from-generation` resumes from it to the very networks
/// and logs of the run as it was (the newer one kept aside). The command that made the run, given again,
/// resumes it; a setting that differs is refused by name.
#[test]
fn a_damaged_newest_checkpoint_names_the_intact_older_one_which_resumes_to_the_same_run() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let r = run.to_str().unwrap();
    let settings = ["--set", "common.learning_starts=150", "--set", "common.eval_every=100", "--set", "common.eval_episodes=1", "--set", "fql.hidden=64", "--set", "fql.cvae_hidden=64"];
    let o = common::fql().args(["train", "--env", "Hopper-v4", "--seed", "3", "--steps", "400", "--checkpoint-every", "100", "--out", r]).args(settings).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let newest = run.join("checkpoint/step-0000000400");
    let read = |f: &str| std::fs::read(run.join(f)).unwrap();
    let (weights, buffer, evaluations, episodes) = (read("checkpoint/step-0000000400/model.safetensors"), read("checkpoint/step-0000000400/replay_buffer.bin"), read("evaluations.jsonl"), read("episodes.jsonl"));
    std::fs::write(newest.join("replay_buffer.bin"), &buffer[..buffer.len() / 3]).unwrap();
    for args in [&["train", "--resume", r, "--steps", "500"][..], &["eval", "--checkpoint", r][..]] {
        let o = fql(args);
        let e = stderr(&o);
        assert!(!o.status.success() && e.contains("replay_buffer.bin") && e.contains("the older generation step-0000000300 (step 300) is intact")
            && e.contains("--from-generation step-0000000300") && e.contains("--checkpoint "), "{args:?}: {e}");
    }
    let o = fql(&["train", "--resume", r, "--from-generation", "step-9"]);
    assert!(!o.status.success() && stderr(&o).contains("no such generation (it has step-0000000400, step-0000000300)"), "{}", stderr(&o));
    let o = common::fql().args(["train", "--resume", r, "--env", "Hopper-v4", "--set", "fql.hidden=32"]).output().unwrap();
    assert!(!o.status.success() && stderr(&o).contains("fql.hidden 64 -> 32"), "{}", stderr(&o));
    // The same settings again, and the older generation: the run ends as it was.
    let o = common::fql().args(["train", "--resume", r, "--from-generation", "step-0000000300", "--env", "Hopper-v4", "--algo", "fql", "--seed", "3"]).args(settings).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("from the older generation step-0000000300 (step 300), newer ones set aside as abandoned-step-0000000400"), "{}", stderr(&o));
    assert!(read("checkpoint/step-0000000400/model.safetensors") == weights && read("checkpoint/step-0000000400/replay_buffer.bin") == buffer);
    assert!(read("evaluations.jsonl") == evaluations && read("episodes.jsonl") == episodes);
    assert!(run.join("checkpoint/abandoned-step-0000000400/replay_buffer.bin").is_file());
}

/// `fql bench learn`: a grid of two algorithms × two seeds, one already under way; the grid resumes that one,
/// starts the others, reports Step / Seed / Final per algorithm with one plot, and a second call trains
/// nothing more.
#[test]
fn a_learning_grid_runs_resumes_and_reports() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("grid");
    let settings = ["common.learning_starts=100", "common.eval_every=100", "common.eval_episodes=1", "fql.hidden=16",
                    "fql.cvae_hidden=16", "fql.candidates=8", "fql.target_candidates=2", "td3.learning_starts=100",
                    "td3.hidden=[16, 16]"];
    let grid = dir.path().join("g.toml");
    let set: Vec<String> = settings.iter().map(|s| format!("{s:?}")).collect();
    std::fs::write(&grid, format!("tasks = [\"Hopper-v4\"]\nalgos = [\"fql\", \"td3\"]\nseeds = [0, 1]\nsteps = 200\nout = {:?}\nset = [{}]\n",
                                  out.to_str().unwrap(), set.join(", "))).unwrap();
    // One run stopped at 100 steps beforehand.
    let mut first = vec!["train", "--env", "Hopper-v4", "--algo", "td3", "--seed", "1", "--steps", "100", "--out"];
    let partial = out.join("Hopper-v4-td3-s1");
    first.push(partial.to_str().unwrap());
    // The TD3 run is given what TD3 reads, as the grid gives it (FQL's settings would be refused).
    let sets: Vec<&str> = settings.iter().filter(|s| !s.starts_with("fql.") && !s.starts_with("common.learning_starts"))
        .flat_map(|s| ["--set", s]).collect();
    let o = common::fql().args(&first).args(&sets).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));

    let o = fql(&["bench", "learn", grid.to_str().unwrap(), "--jobs", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("Hopper-v4-td3-s1: resuming at step 100"), "{}", stderr(&o));
    let table = std::fs::read_to_string(out.join("report.md")).unwrap();
    for algo in ["fql", "td3"] {
        assert!(table.lines().any(|l| l.starts_with(&format!("| Hopper-v4 | {algo} [")) && l.contains(" | 2 | 200 |")), "{table}");
    }
    assert!(out.join("Hopper-v4.png").is_file());
    let resumed = std::fs::read_to_string(partial.join("evaluations.jsonl")).unwrap();
    assert_eq!(resumed.lines().count(), 2, "{resumed}");

    // A baseline's checkpoint evaluates by itself: the algorithm comes from the checkpoint.
    let e = fql(&["eval", "--checkpoint", partial.join("checkpoint").to_str().unwrap(), "--env", "Hopper-v4", "--episodes", "1"]);
    assert!(e.status.success() && stdout(&e).contains("td3 on Hopper-v4: mean return"), "{} {}", stdout(&e), stderr(&e));

    let again = fql(&["bench", "learn", grid.to_str().unwrap()]);
    assert!(again.status.success(), "{}", stderr(&again));
    let status = fql(&["bench", "learn", grid.to_str().unwrap(), "--status"]);
    assert!(status.status.success(), "{}", stderr(&status));
    assert_eq!(stdout(&status).lines().filter(|l| l.starts_with("Hopper-v4-") && l.contains(" done ")).count(), 4, "{}", stdout(&status));
    assert_eq!(stderr(&again).matches(": done").count(), 4, "{}", stderr(&again));
    // Without `out`, a grid's runs live under the user's cache (here `FQL_RUNS`), outside any checkout.
    let td3_set: Vec<String> = settings.iter().filter(|s| s.starts_with("td3.") || s.starts_with("common.eval")).map(|s| format!("{s:?}")).collect();
    std::fs::write(&grid, format!("tasks = [\"Hopper-v4\"]\nalgos = [\"td3\"]\nseeds = [0]\nsteps = 100\nset = [{}]\n", td3_set.join(", "))).unwrap();
    let cache = dir.path().join("cache");
    let o = common::fql().env("FQL_RUNS", &cache).args(["bench", "learn", grid.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(cache.join("g/Hopper-v4-td3-s0/checkpoint/LATEST").is_file(), "{}", stderr(&o));
    assert!(cache.join("g/report.md").is_file());
    // A grid naming an unknown learner is refused before anything runs.
    std::fs::write(&grid, "tasks = [\"Hopper-v4\"]\nalgos = [\"ppo\"]\nseeds = [0]\nsteps = 10\n").unwrap();
    let bad = fql(&["bench", "learn", grid.to_str().unwrap()]);
    assert!(!bad.status.success() && stderr(&bad).contains("ppo"), "{}", stderr(&bad));
}

/// A run of a local grid stopped by SIGTERM (a Ctrl-C, an operator) is reported as stopped with its checkpoint,
/// not as failed, and the same command resumes it to the end.
#[test]
fn a_grid_run_stopped_by_a_signal_is_reported_stopped_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("grid");
    let grid = dir.path().join("g.toml");
    std::fs::write(&grid, format!("tasks = [\"Hopper-v4\"]\nalgos = [\"td3\"]\nseeds = [0]\nsteps = 100000\nout = {:?}\nset = {:?}\n", out.to_str().unwrap(),
                                  ["common.eval_every=100", "common.eval_episodes=1", "td3.learning_starts=100", "td3.hidden=[16, 16]"])).unwrap();
    let mut child = common::fql().args(["bench", "learn", grid.to_str().unwrap()]).stderr(std::process::Stdio::piped()).spawn().unwrap();
    let run = out.join("Hopper-v4-td3-s0");
    wait_for_checkpoint(&run.join("checkpoint/LATEST"), 100, &mut child);
    let killed = std::process::Command::new("pkill").args(["-TERM", "-f", &format!("train .*--out {}", run.display())]).status().unwrap();
    assert!(killed.success(), "no fql train of the grid to stop");
    let o = child.wait_with_output().unwrap();
    assert!(!o.status.success());
    let log = stderr(&o);
    assert!(log.contains("stopped by a signal, checkpointed at step") && log.contains("the same command resumes them") && !log.contains("failed"), "{log}");
    let step: u64 = std::fs::read_to_string(run.join("checkpoint/LATEST")).unwrap().trim().trim_start_matches("step-").parse().unwrap();
    // Resumed, to an end brought nearer.
    std::fs::write(&grid, std::fs::read_to_string(&grid).unwrap().replace("steps = 100000", &format!("steps = {}", step + 100))).unwrap();
    let again = fql(&["bench", "learn", grid.to_str().unwrap()]);
    assert!(again.status.success(), "{}", stderr(&again));
    assert!(stderr(&again).contains(&format!("resuming at step {step}")), "{}", stderr(&again));
}

/// The precision a run asks for, on this machine and with oneDNN's bf16 kernels or the library taken away:
/// `bf16` without them is refused with the reason, `auto` falls back to f32 and records why in run.json, and
/// `f32` never needs them. On plain AVX-512 (oneDNN capped there: its bf16 product is emulated, slower than
/// f32) `bf16` runs as asked with a warning and `auto` keeps f32, naming the measurement.
#[test]
fn precision_is_resolved_recorded_and_refused_with_reasons() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, precision: &str, env: &[(&str, &str)]| {
        let out = dir.path().join(name);
        let mut cmd = common::fql();
        cmd.args(["train", "--env", "Hopper-v4", "--steps", "60", "--out", out.to_str().unwrap()])
            .args(["--set", "common.learning_starts=40", "--set", "common.eval_every=60", "--set", "common.eval_episodes=1"])
            .args(["--set", &format!("common.precision={precision}")]);
        for (k, v) in env {
            cmd.env(k, v);
        }
        let o = cmd.output().unwrap();
        let info: Option<serde_json::Value> = std::fs::read(out.join("run.json")).ok().and_then(|b| serde_json::from_slice(&b).ok());
        (o, info)
    };
    let flags = std::fs::read_to_string("/proc/cpuinfo").unwrap();
    let has = |flag: &str| flags.split_whitespace().any(|f| f == flag);
    let (o, info) = run("auto", "auto", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let p = &info.unwrap()["precision"];
    let bf16_here = p["precision"] == "bf16";
    if has("amx_bf16") {
        assert!(bf16_here && p["isa"].as_str().unwrap().contains("amx"), "{p}");
    } else if bf16_here {
        println!("no AMX on this CPU, bf16 measured faster: {p}");
        assert!(stderr(&o).contains("precision auto: bf16") && stderr(&o).contains("× gemm's f32"), "the measurement is logged: {}", stderr(&o));
    } else {
        println!("no AMX on this CPU, and no faster bf16: auto falls back to f32 ({p})");
        assert!(p["fallback"].is_string(), "{p}");
    }
    // Without any bf16 kernel (oneDNN told to stop below AVX-512), and without the library at all.
    for (name, env, reason) in [
        ("no-kernel", [("ONEDNN_MAX_CPU_ISA", "AVX2")], "no bf16 matrix product"),
        ("no-lib", [("FQL_DNNL_LIBRARY", "/nonexistent/libdnnl.so.2")], "could not be loaded"),
    ] {
        let (o, _) = run(&format!("{name}-bf16"), "bf16", &env);
        assert!(!o.status.success(), "bf16 {name} must be refused");
        assert!(stderr(&o).contains("bf16 is not available") && stderr(&o).contains(reason), "{name}: {}", stderr(&o));
        let (o, info) = run(&format!("{name}-auto"), "auto", &env);
        assert!(o.status.success(), "{}", stderr(&o));
        let p = &info.unwrap()["precision"];
        assert_eq!(p["precision"], "f32", "{name}: {p}");
        assert!(p["fallback"].as_str().unwrap().contains(reason), "{name}: {p}");
        assert!(stderr(&o).contains("precision auto: f32"), "the fallback is logged: {}", stderr(&o));
        let (o, info) = run(&format!("{name}-f32"), "f32", &env);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(info.unwrap()["precision"].get("fallback").is_none());
    }
    if has("avx512f") {
        let emulated = [("ONEDNN_MAX_CPU_ISA", "AVX512_CORE")];
        let (o, info) = run("emulated-auto", "auto", &emulated);
        assert!(o.status.success(), "{}", stderr(&o));
        let p = &info.unwrap()["precision"];
        assert_eq!(p["precision"], "f32", "{p}");
        assert!(p["fallback"].as_str().unwrap().contains("short of the"), "{p}");
        let (o, info) = run("emulated-bf16", "bf16", &emulated);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(info.unwrap()["precision"]["precision"], "bf16");
        assert!(stderr(&o).contains("precision bf16 as asked, although"), "{}", stderr(&o));
    }
    // A checkpoint made in bf16 still evaluates where bf16 cannot run (in f32, said in the log).
    if bf16_here {
        let (o, _) = run("made-in-bf16", "bf16", &[]);
        assert!(o.status.success(), "{}", stderr(&o));
        let ckpt = dir.path().join("made-in-bf16/checkpoint");
        let e = common::fql().args(["eval", "--checkpoint", ckpt.to_str().unwrap(), "--env", "Hopper-v4", "--episodes", "1"])
            .env("ONEDNN_MAX_CPU_ISA", "AVX2").output().unwrap();
        assert!(e.status.success() && stdout(&e).contains("mean return"), "{}", stderr(&e));
        assert!(stderr(&e).contains("made in bf16, loaded in f32"), "{}", stderr(&e));
    }
    // A setting that is none of the three is refused naming the key.
    let (o, _) = run("bad", "fp8", &[]);
    assert!(!o.status.success() && stderr(&o).contains("precision"), "{}", stderr(&o));
}

/// FQL learns on a real task with its shipped defaults: Hopper-v4, 1 000 warm-up steps then 2 000 training
/// steps, two seeds side by side. The uniform random policy returns 19.8 on the fixed evaluation seeds; each
/// seed's best evaluation must beat it, and their mean must be three times it. (Measured on this AMX machine
/// in bf16: bests of 96.3 and 151.1; a learner that stopped learning stays near 20–40.)
#[test]
fn fql_learns_to_hop_far_beyond_a_random_policy() {
    const RANDOM: f64 = 19.8;
    let dir = tempfile::tempdir().unwrap();
    let runs: Vec<(u64, std::process::Child)> = [0u64, 2]
        .into_iter()
        .map(|seed| {
            let child = common::fql()
                .args(["train", "--env", "Hopper-v4", "--seed", &seed.to_string(), "--steps", "3000", "--out"])
                .arg(dir.path().join(format!("s{seed}")))
                .args(["--set", "common.learning_starts=1000", "--set", "common.eval_every=1000", "--set", "common.eval_episodes=5"])
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap();
            (seed, child)
        })
        .collect();
    let mut bests = Vec::new();
    for (seed, child) in runs {
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let evals = std::fs::read_to_string(dir.path().join(format!("s{seed}/evaluations.jsonl"))).unwrap();
        let means: Vec<f64> = evals.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["mean"].as_f64().unwrap()).collect();
        assert_eq!(means.len(), 3, "{evals}");
        let best = means.iter().cloned().fold(f64::MIN, f64::max);
        assert!(best > RANDOM, "seed {seed} never beat the random policy: {means:?}");
        bests.push(best);
    }
    let mean = bests.iter().sum::<f64>() / bests.len() as f64;
    assert!(mean > 3.0 * RANDOM, "best evaluations {bests:?}: mean {mean:.1}, not three times the random policy's {RANDOM}");
}

/// Every file under `dir`, relative path to bytes.
fn snapshot(dir: &Path) -> std::collections::BTreeMap<std::path::PathBuf, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.strip_prefix(dir).unwrap().to_path_buf(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

/// `fql train --out` on a run is refused and keeps every byte of it; `--move-aside` keeps it whole under
/// another name and starts anew.
#[test]
fn a_run_directory_is_never_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    assert!(short_run(&run, 0).status.success());
    let before = snapshot(&run);
    let again = short_run(&run, 1);
    assert!(!again.status.success());
    let e = stderr(&again);
    assert!(e.contains("already holds a run") && e.contains("--resume") && e.contains("--move-aside"), "{e}");
    assert_eq!(snapshot(&run), before, "a refused start changed the run");
    // Not even a recording is started next to it.
    let rec = dir.path().join("rec.mcap");
    let o = fql(&["train", "--env", "Hopper-v4", "--steps", "10", "--out", run.to_str().unwrap(), "--record", rec.to_str().unwrap()]);
    assert!(!o.status.success() && !rec.exists(), "{}", stderr(&o));

    // The training node refuses it the same way (before any DDS starts), and a serving node refuses what only
    // training reads.
    let agent = |args: &[&str]| std::process::Command::new(common::bin("fql_agent")).args(args).output().unwrap();
    let o = agent(&["--mode", "train", "--out", run.to_str().unwrap()]);
    assert!(!o.status.success() && stderr(&o).contains("already holds a run"), "{}", stderr(&o));
    let o = agent(&["--mode", "serve", "--checkpoint", run.to_str().unwrap(), "--steps", "10", "--seed", "2"]);
    assert!(!o.status.success() && stderr(&o).contains("--steps, --seed configure training"), "{}", stderr(&o));
    let o = agent(&["--mode", "serve", "--checkpoint", run.to_str().unwrap(), "--algo", "td3", "--out", "x"]);
    assert!(!o.status.success() && stderr(&o).contains("--out names a training run"), "{}", stderr(&o));
    assert_eq!(snapshot(&run), before, "a refused node changed the run");
    let o = std::process::Command::new(common::bin("fql_sim")).args(["--mode", "lockstep", "--rate", "50"]).output().unwrap();
    assert!(!o.status.success() && stderr(&o).contains("--rate sets a realtime simulator's"), "{}", stderr(&o));

    let o = fql(&["train", "--env", "Hopper-v4", "--seed", "1", "--steps", "200", "--out", run.to_str().unwrap(), "--move-aside",
                  "--set", "common.learning_starts=100", "--set", "common.eval_every=100", "--set", "common.eval_episodes=1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let aside = dir.path().join("run.old-1");
    assert_eq!(snapshot(&aside), before, "the run moved aside is the old run, whole");
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["seed"], 1);
}

/// `--resume` applies what may change (a longer run, threads, checkpoint cadence) and refuses what cannot,
/// each with the reason; a run resumed on two threads ends bit-identical to one run on one thread throughout
/// (products split into whole rows or columns, so every element's arithmetic is the serial one's).
#[test]
fn a_resume_applies_what_may_change_and_refuses_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, split) = (dir.path().join("whole"), dir.path().join("split"));
    let train = |out: &Path, steps: &str| fql(&["train", "--env", "Hopper-v4", "--seed", "3", "--steps", steps, "--out", out.to_str().unwrap(),
                                                 "--set", "common.learning_starts=100", "--set", "common.eval_every=100", "--set", "common.eval_episodes=1"]);
    let o = train(&whole, "300");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(train(&split, "200").status.success());
    let run_json = || std::fs::read(split.join("run.json")).unwrap();
    let before = snapshot(&split);
    for (extra, needle) in [
        (&["--steps", "150"][..], "cannot end before it (give at least 200)"),
        (&["--seed", "4"][..], "seed 3"),
        (&["--offline", "x.mcap"][..], "trains online"),
        (&["--set", "fql.beta=1"][..], "--set"),
    ] {
        let o = fql(&[&["train", "--resume", split.to_str().unwrap()][..], extra].concat());
        assert!(!o.status.success(), "accepted {extra:?}");
        assert!(stderr(&o).contains(needle), "{extra:?}: {}", stderr(&o));
    }
    assert_eq!(snapshot(&split), before, "a refused resume changed the run");
    // The run's own seed is accepted again.
    let o = fql(&["train", "--resume", split.to_str().unwrap(), "--seed", "3", "--steps", "300", "--threads", "2", "--checkpoint-every", "50"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("threads 1 -> 2") && stderr(&o).contains("steps 200 -> 300"), "{}", stderr(&o));
    let info: serde_json::Value = serde_json::from_slice(&run_json()).unwrap();
    assert_eq!((info["threads"].as_u64(), info["steps"].as_u64(), info["checkpoint_every"].as_u64()), (Some(2), Some(300), Some(50)));
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert!(read(&whole, "checkpoint/step-0000000300/model.safetensors") == read(&split, "checkpoint/step-0000000300/model.safetensors"),
            "two threads after step 200 changed the networks");
    assert_eq!(read(&whole, "evaluations.jsonl"), read(&split, "evaluations.jsonl"));
    // The cadence took effect: a generation at step 250 was written on the way (only the newest two are kept).
    assert!(stderr(&o).contains("checkpoint_every evaluations only -> 50"), "{}", stderr(&o));
}

/// Refusals state each cause once: no part of an error line repeats another.
#[test]
fn no_error_message_repeats_its_cause() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("absent");
    let m = missing.to_str().unwrap();
    let case = dir.path().join("case.json");
    std::fs::write(&case, r#"{"qpos": [0, 0, 0, 0, 0], "qvel": [0, 0, 0, 0, 0, 0], "actions": []}"#).unwrap();
    let not_a_bag = dir.path().join("empty");
    std::fs::create_dir(&not_a_bag).unwrap();
    for args in [
        vec!["train", "--env", "Hopper-v4", "--steps", "10", "--out", m, "--config", "/nonexistent/fql.toml"],
        vec!["train", "--resume", m],
        vec!["eval", "--checkpoint", m],
        vec!["report", m],
        vec!["info", m],
        vec!["bag", "reindex", not_a_bag.to_str().unwrap()],
        vec!["replay", "--env", "Hopper-v4", "--case", case.to_str().unwrap(), "--out", dir.path().join("o.jsonl").to_str().unwrap()],
        vec!["train", "--env", "Hopper-v4", "--steps", "10", "--out", m, "--offline", "/nonexistent/rec.mcap"],
        vec!["bench", "learn", "/nonexistent/grid.toml"],
    ] {
        let o = fql(&args);
        assert!(!o.status.success(), "{args:?} succeeded");
        let e = stderr(&o);
        let line = e.lines().find(|l| l.starts_with("fql: error: ")).unwrap_or_else(|| panic!("{args:?}: {e}"));
        let parts: Vec<&str> = line.trim_start_matches("fql: error: ").split(": ").map(str::trim).filter(|p| p.len() > 3).collect();
        for (i, p) in parts.iter().enumerate() {
            assert!(!parts[..i].iter().any(|q| q.contains(p)), "{args:?}: {p:?} twice in {line}");
        }
    }
}

/// Evaluating a run while it trains changes nothing of its training: FQL's evaluation draws its candidates
/// from a stream seeded by each observation, not from the learner's, so runs evaluated at different steps
/// (friction diagnostic included) end with the same weights; and `fql eval` of a checkpoint gives the mean
/// return the run logged at that step, to the last digit.
#[test]
fn evaluation_leaves_training_alone_and_fql_eval_reproduces_the_logged_one() {
    let dir = tempfile::tempdir().unwrap();
    let train = |name: &str, eval_every: &str, friction: &str| {
        let out = dir.path().join(name);
        let o = fql(&[
            "train", "--env", "Hopper-v4", "--seed", "3", "--steps", "240", "--out", out.to_str().unwrap(),
            "--set", "common.learning_starts=100", "--set", &format!("common.eval_every={eval_every}"),
            "--set", "common.eval_episodes=2", "--set", &format!("telemetry.friction_min_run_steps={friction}"),
            "--set", "telemetry.friction_states=3", "--set", "telemetry.friction_horizon=20",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        out
    };
    // Evaluated (with the critic diagnostics) at 120, 180 and 240, against only at the end.
    let (often, once) = (train("often", "60", "0"), train("once", "240", "1000000"));
    let saved = |run: &Path, file: &str| std::fs::read(run.join("checkpoint/step-0000000240").join(file)).unwrap();
    for file in ["model.safetensors", "replay_buffer.bin"] {
        assert!(saved(&often, file) == saved(&once, file), "the evaluations changed training ({file})");
    }
    let logged: serde_json::Value = serde_json::from_str(std::fs::read_to_string(often.join("evaluations.jsonl")).unwrap().lines().last().unwrap()).unwrap();
    assert_eq!(logged["step"], 240);
    let e = fql(&["eval", "--checkpoint", often.to_str().unwrap(), "--episodes", "2", "--json"]);
    assert!(e.status.success(), "{}", stderr(&e));
    let mean = stdout(&e).lines().find_map(|l| l.split("mean return ").nth(1)).map(|r| r.split(' ').next().unwrap().to_string()).unwrap();
    assert_eq!(mean, format!("{:.3}", logged["mean"].as_f64().unwrap()), "{}", stdout(&e));
}

/// A robot of one's own from a task file (a model the test writes): `fql info` says what the task is, `fql
/// train` trains it and keeps the task in the run and its checkpoint, `fql eval` serves it again from the
/// checkpoint alone once the task file is gone, and a task file with another observation, an edited model or
/// a changed reward is refused by eval and by resume, naming the difference.
#[test]
fn a_task_file_of_ones_own_trains_evaluates_and_is_refused_when_it_changes() {
    let dir = tempfile::tempdir().unwrap();
    let robot = dir.path().join("robot");
    std::fs::create_dir(&robot).unwrap();
    let task = common::cart_task(&robot, "cart", &["qpos", "qvel"]);
    let task_s = task.to_str().unwrap();
    let o = fql(&["info", task_s]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info = stdout(&o);
    for line in ["task CartRunner-v0", "obs_dim 4", "action_dim 2", "control_rate_hz 50", "max_episode_steps 200", "observation qpos:2 qvel:2",
                 "joints slider hinge", "actuators push twist", "action_bounds [-1, 1] [-1, 1]"] {
        assert!(info.lines().any(|l| l == line), "{line:?} in {info}");
    }
    let run = dir.path().join("run");
    let o = fql(&["train", "--env", task_s, "--steps", "300", "--out", run.to_str().unwrap(), "--set", "common.learning_starts=200",
                  "--set", "common.eval_every=300", "--set", "common.eval_episodes=2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let run_json: serde_json::Value = serde_json::from_slice(&std::fs::read(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(run_json["task"], "CartRunner-v0");
    assert_eq!(run_json["task_record"]["text"].as_str(), Some(std::fs::read_to_string(&task).unwrap().as_str()));
    let o = fql(&["info", run.to_str().unwrap()]);
    let info = stdout(&o);
    assert!(o.status.success() && info.contains("task CartRunner-v0\n") && info.contains(&format!("task_file {task_s}\n")) && info.contains("model_sha256 "), "{info}");
    let logged: serde_json::Value = serde_json::from_str(std::fs::read_to_string(run.join("evaluations.jsonl")).unwrap().lines().last().unwrap()).unwrap();

    // The task file moved away: the checkpoint still knows its task (the model stays where it was).
    let moved = dir.path().join("cart-moved.toml");
    std::fs::rename(&task, &moved).unwrap();
    let o = fql(&["eval", "--checkpoint", run.to_str().unwrap(), "--episodes", "2", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("fql on CartRunner-v0: mean return"), "{}", stdout(&o));
    let mean: f64 = stdout(&o).lines().find(|l| l.contains("mean return")).unwrap().split("mean return ").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
    assert!((mean - logged["mean"].as_f64().unwrap()).abs() < 1e-3, "eval {mean}, logged {logged}");
    std::fs::rename(&moved, &task).unwrap();

    let refused = |args: &[&str], needles: &[&str]| {
        let o = fql(args);
        let e = stderr(&o);
        assert!(!o.status.success() && needles.iter().all(|n| e.contains(n)), "{args:?}: {e}");
        assert_eq!(e.lines().count(), 1, "{e}");
    };
    // Another observation layout, in a file of its own beside the same model.
    let fewer = common::cart_task(&robot, "fewer", &["qpos"]);
    refused(&["eval", "--checkpoint", run.to_str().unwrap(), "--env", fewer.to_str().unwrap()],
            &["does not fit", "observation[1].part \"qvel\" -> (none)", "fewer.toml"]);
    // Resuming with a changed reward weight in the run's own task file.
    let text = std::fs::read_to_string(&task).unwrap();
    std::fs::write(&task, text.replace("weight = 0.01", "weight = 0.02")).unwrap();
    refused(&["train", "--resume", run.to_str().unwrap(), "--env", task_s, "--steps", "400"], &["--env", "reward[2].weight 0.01 -> 0.02", "keeps what it was made with"]);
    std::fs::write(&task, &text).unwrap();
    // The model file edited under the unchanged task file: the compiled model's hash says so.
    std::fs::write(robot.join("cart.xml"), common::CART_XML.replace("mass=\"0.1\"", "mass=\"0.2\"")).unwrap();
    refused(&["eval", "--checkpoint", run.to_str().unwrap()], &["CartRunner-v0", "now compiles to", "cart.toml"]);
    refused(&["train", "--resume", run.to_str().unwrap(), "--steps", "400"], &["now compiles to"]);
    std::fs::write(robot.join("cart.xml"), common::CART_XML).unwrap();
    // Put back as it was, the run resumes.
    let o = fql(&["train", "--resume", run.to_str().unwrap(), "--env", task_s, "--steps", "400"]);
    assert!(o.status.success(), "{}", stderr(&o));

    // A grid names the task file relative to itself; its runs take the task's name.
    let grid = robot.join("g.toml");
    std::fs::write(&grid, format!("tasks = [\"cart.toml\"]\nalgos = [\"td3\"]\nseeds = [0]\nsteps = 300\nout = {:?}\nset = [\"td3.learning_starts=200\", \"common.eval_every=300\", \"common.eval_episodes=1\"]\n",
                                  dir.path().join("grid").to_str().unwrap())).unwrap();
    let o = common::fql().current_dir(dir.path()).args(["bench", "learn", grid.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let grid_run = dir.path().join("grid/CartRunner-v0-td3-s0");
    assert!(grid_run.join("checkpoint/LATEST").is_file(), "{}", stderr(&o));
    let table = std::fs::read_to_string(dir.path().join("grid/report.md")).unwrap();
    assert!(table.lines().any(|l| l.starts_with("| CartRunner-v0 | td3")), "{table}");
}

#[test]
fn a_urdf_robot_becomes_a_task_with_the_motors_its_task_file_gives() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(common::repo().join("tests/models/two_link.urdf"), dir.path().join("arm.urdf")).unwrap();
    let task = dir.path().join("arm.toml");
    let motors = "[[model.actuator]]\njoint = \"shoulder\"\ngear = 10.0\n[[model.actuator]]\njoint = \"elbow\"\ngear = 4.0\nctrl_range = [-0.5, 0.5]\n";
    let text = |model: &str| {
        format!(
            "name = \"TwoLink-v0\"\nmax_episode_steps = 100\n[model]\nfile = \"arm.urdf\"\nframe_skip = 5\ntimestep = 0.004\n{model}\
             [[observation]]\npart = \"qpos\"\njoints = [\"elbow\"]\nfunction = \"cos\"\n[[observation]]\npart = \"qpos\"\njoints = [\"elbow\"]\nfunction = \"sin\"\n\
             [[observation]]\npart = \"qpos\"\njoints = [\"shoulder\"]\n[[observation]]\npart = \"qvel\"\n\
             [[reward]]\nterm = \"distance\"\nweight = 1.0\nfrom = \"lower\"\nto = \"world\"\n[[reward]]\nterm = \"control_cost\"\nweight = 0.1\n\
             [reset]\nnoise = 0.1\n"
        )
    };
    std::fs::write(&task, text(motors)).unwrap();
    let task_s = task.to_str().unwrap();
    let o = fql(&["info", task_s]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info = stdout(&o);
    for line in ["task TwoLink-v0", "obs_dim 5", "action_dim 2", "control_rate_hz 50", "floating_base false", "observation qpos:1 qpos:1 qpos:1 qvel:2",
                 "joints shoulder elbow", "actuators shoulder elbow", "action_bounds [-1, 1] [-0.5, 0.5]"] {
        assert!(info.lines().any(|l| l == line), "{line:?} in {info}");
    }
    let run = dir.path().join("run");
    let o = fql(&["train", "--env", task_s, "--algo", "td3", "--steps", "300", "--out", run.to_str().unwrap(), "--set", "td3.learning_starts=200",
                  "--set", "common.eval_every=300", "--set", "common.eval_episodes=2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = fql(&["eval", "--checkpoint", run.to_str().unwrap(), "--episodes", "1"]);
    assert!(o.status.success() && stdout(&o).contains("td3 on TwoLink-v0: mean return"), "{}{}", stdout(&o), stderr(&o));

    let refused = |body: &str, needles: &[&str]| {
        std::fs::write(&task, body).unwrap();
        let o = fql(&["info", task_s]);
        let e = stderr(&o);
        assert!(!o.status.success() && needles.iter().all(|n| e.contains(n)), "{body}: {e}");
    };
    refused(&text(""), &["arm.toml", "no actuators", "[[model.actuator]]"]);
    refused(&text(&motors.replace("\"elbow\"\ngear", "\"wrist\"\ngear")), &["arm.toml", "no joint \"wrist\"", "shoulder, elbow"]);
    refused(&text(&motors.replace("gear = 4.0", "gear = 0.0")), &["model.actuator[1].gear"]);
    refused(&text(motors).replace("arm.urdf", "arm.xml"), &["for URDF models", "arm.xml"]);
    std::fs::write(dir.path().join("arm.urdf"), "<robot name=\"broken\"><link name=\"a\"/><joint name=\"j\" type=\"revolute\"><parent link=\"a\"/><child link=\"b\"/></joint></robot>").unwrap();
    refused(&text(motors), &["arm.toml", "model arm.urdf"]);
}

/// Training under perturbations (domain randomisation): the run records them, a run stopped mid-episode
/// resumes to the networks and episodes of one never stopped (the pushes, late actions and noisy
/// observations go on where they were), another perturbation file on resume is refused, and `fql eval
/// --perturb` says what it ran under.
#[test]
fn a_run_trained_under_perturbations_records_them_and_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let perturb = dir.path().join("shaken.toml");
    std::fs::write(&perturb, "mass_scale = [0.8, 1.2]\nobs_noise = 0.01\naction_delay = [0, 1]\n[push]\nforce = [-40.0, 40.0]\ndirection = [1, 0, 0]\nevery = [10, 20]\nsteps = 2\n").unwrap();
    let (whole, split) = (dir.path().join("whole"), dir.path().join("split"));
    let train = |out: &Path, steps: &str| {
        fql(&["train", "--env", "Hopper-v4", "--seed", "2", "--steps", steps, "--out", out.to_str().unwrap(), "--perturb", perturb.to_str().unwrap(),
              "--set", "common.learning_starts=100", "--set", "common.eval_every=100", "--set", "common.eval_episodes=1",
              "--set", "fql.hidden=32", "--set", "fql.cvae_hidden=32"])
    };
    let o = train(&whole, "300");
    assert!(o.status.success(), "{}", stderr(&o));
    let o = train(&split, "170");
    assert!(o.status.success(), "{}", stderr(&o));
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(split.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["perturb"]["push"]["every"], serde_json::json!([10, 20]), "{info}");
    // Another perturbation file on resume is refused by name; the run's own is accepted.
    let other = dir.path().join("calm.toml");
    std::fs::write(&other, "obs_noise = 0.5\n").unwrap();
    let o = fql(&["train", "--resume", split.to_str().unwrap(), "--perturb", other.to_str().unwrap()]);
    assert!(!o.status.success() && stderr(&o).contains("was trained under") && stderr(&o).contains("\"obs_noise\":0.5"), "{}", stderr(&o));
    let o = fql(&["train", "--resume", split.to_str().unwrap(), "--steps", "300", "--perturb", perturb.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap_or_else(|e| panic!("{}/{f}: {e}", d.display()));
    assert!(read(&whole, "checkpoint/step-0000000300/model.safetensors") == read(&split, "checkpoint/step-0000000300/model.safetensors"),
            "a perturbed run resumed at 170 ended with other networks");
    assert_eq!(read(&whole, "episodes.jsonl"), read(&split, "episodes.jsonl"));
    // Evaluation runs on the task as it is (the logged return is fql eval's), and under --perturb says so.
    let plain = fql(&["eval", "--checkpoint", whole.to_str().unwrap(), "--episodes", "2"]);
    let shaken = fql(&["eval", "--checkpoint", whole.to_str().unwrap(), "--episodes", "2", "--perturb", other.to_str().unwrap()]);
    assert!(plain.status.success() && shaken.status.success(), "{}{}", stderr(&plain), stderr(&shaken));
    assert!(!stdout(&plain).contains("perturbed") && stdout(&shaken).starts_with(&format!("perturbed as {}: {{\"obs_noise\":0.5}}", other.display())), "{}", stdout(&shaken));
    let mean = |o: &Output| stdout(o).lines().find(|l| l.contains("mean return")).unwrap().to_string();
    assert_ne!(mean(&plain), mean(&shaken));
    // A bad perturbation file stops the command before anything runs.
    std::fs::write(&other, "mass_scale = -1\n").unwrap();
    let o = fql(&["eval", "--checkpoint", whole.to_str().unwrap(), "--perturb", other.to_str().unwrap()]);
    assert!(!o.status.success() && stderr(&o).contains("mass_scale must lie in"), "{}", stderr(&o));
}

/// `fql bench unsure` plays a checkpoint's evaluation episodes without perturbation and under each given
/// file, scoring every action, and prints per setting the returns, falls, mean quantiles and each score's
/// ROC AUC beside the observation's norm; a checkpoint without a calibration is refused.
#[test]
fn the_unsure_study_scores_a_checkpoint_under_growing_perturbations() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    common::small_run(&run, 0);
    let strong = dir.path().join("strong_pushes.toml");
    std::fs::write(&strong, "[push]\nforce = 300.0\ndirection = [1, 0, 0]\nevery = 5\nsteps = 3\n").unwrap();
    let pushes = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/perturb/pushes.toml");
    let o = fql(&["bench", "unsure", "--checkpoint", run.to_str().unwrap(), "--perturb", pushes.to_str().unwrap(), "--perturb", strong.to_str().unwrap(),
                  "--episodes", "3", "--horizon", "5", "--json", "--plot", dir.path().join("study.png").to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("plot: ") && std::fs::read(dir.path().join("study.png")).unwrap().starts_with(b"\x89PNG"), "{out}");
    for row in ["setting pushes: ", "setting strong_pushes: ", "\nnone ", "\npushes ", "\nstrong_pushes ", "\nall levels "] {
        assert!(out.contains(row), "{row:?} in {out}");
    }
    let json: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    let study = &json["study"];
    assert_eq!(study["levels"].as_array().unwrap().len(), 3);
    assert_eq!(study["horizon"], 5);
    for level in study["levels"].as_array().unwrap() {
        assert_eq!(level["returns"].as_array().unwrap().len(), 3, "{level}");
        for q in level["mean_quantiles"].as_array().unwrap() {
            let q = q.as_f64().unwrap();
            assert!((0.0..=1.0).contains(&q), "{level}");
        }
    }
    // Every AUC is a probability, or null where one label is missing.
    for a in study["auc"].as_array().unwrap() {
        assert!(a.is_null() || (0.0..=1.0).contains(&a.as_f64().unwrap()), "{study}");
    }
    assert!(study["steps"].as_u64().unwrap() >= 9);
    // Without a calibration (a checkpoint whose buffer is gone) the study is refused, saying why.
    let generation = std::fs::read_to_string(run.join("checkpoint/LATEST")).unwrap();
    let g = run.join("checkpoint").join(generation.trim());
    let manifest_path = g.join("manifest.json");
    let mut manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(&manifest_path).unwrap()).unwrap();
    let files = manifest["files"].as_object_mut().unwrap();
    files.remove("unsure.safetensors");
    files.remove("replay_buffer.bin");
    std::fs::write(&manifest_path, serde_json::to_vec(&manifest).unwrap()).unwrap();
    let o = fql(&["bench", "unsure", "--checkpoint", g.to_str().unwrap(), "--episodes", "1"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no unsure calibration"), "{}", stderr(&o));
}

/// `fql bench peer` runs the authors' PyTorch FQL beside ours; CI has no torch, so this checks what a user
/// meets when the peer cannot run: a folder that is not theirs, and a Python that cannot run it, each named.
#[test]
fn the_peer_benchmark_says_why_the_authors_code_cannot_run() {
    let dir = tempfile::tempdir().unwrap();
    let o = fql(&["bench", "peer", "--peer", dir.path().to_str().unwrap()]);
    assert!(!o.status.success() && stderr(&o).contains("holds no fql.py: --peer is the authors' fql/ folder"), "{}", stderr(&o));
    // A stand-in that fails on import, reached only if this Python has torch.
    std::fs::write(dir.path().join("fql.py"), "raise SystemExit('stand-in fql.py')\n").unwrap();
    let python = common::reference_python();
    let o = fql(&["bench", "peer", "--peer", dir.path().to_str().unwrap(), "--python", python.to_str().unwrap(), "--rounds", "1", "--steps", "1"]);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("the authors' FQL failed: ") && (e.contains("No module named 'torch'") || e.contains("stand-in fql.py")), "{e}");
    let o = fql(&["bench", "peer", "--peer", dir.path().to_str().unwrap(), "--python", "/nonexistent/python"]);
    assert!(!o.status.success() && stderr(&o).contains("cannot run /nonexistent/python"), "{}", stderr(&o));
}
