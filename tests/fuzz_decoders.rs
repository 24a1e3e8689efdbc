//! Bounded fuzzing of every decoder of outside data: CDR messages of each topic, config TOML, checkpoints
//! (manifest, LATEST, tensors, replay buffer, trainer state) and `fql replay` cases. Inputs are valid
//! encodings mutated at random (bytes flipped, inserted, deleted, truncated, lengths made huge), from a fixed
//! seed so a failure repeats. Every input must decode or be refused; none may panic or allocate without
//! bound. The MCAP case found that the `mcap` crate's own chunk reader reserves whatever a record inside a
//! chunk claims; recordings are therefore read record by record with each chunk decompressed within bounds
//! (`telemetry::recording::read_bytes`).

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use byteorder::LittleEndian;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use fql::envs::Task;
use fql::msgs::{Action, JointState, Observation, TrainingStatus};

/// Per decoder; `FQL_FUZZ_SECONDS` sets a longer one for a deeper search by hand.
fn budget() -> Duration {
    std::env::var("FQL_FUZZ_SECONDS").ok().and_then(|s| s.parse().ok()).map_or(Duration::from_millis(1500), Duration::from_secs_f64)
}

fn mutate(rng: &mut ChaCha8Rng, seed: &[u8]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for _ in 0..rng.random_range(1..4) {
        let at = if b.is_empty() { 0 } else { rng.random_range(0..b.len()) };
        match rng.random_range(0..6) {
            0 if !b.is_empty() => b[at] ^= 1 << rng.random_range(0..8),
            1 if !b.is_empty() => b[at] = rng.random(),
            2 => b.insert(at, rng.random()),
            3 if !b.is_empty() => {
                b.remove(at);
            }
            4 => b.truncate(at),
            // A 4-byte length field (CDR sequences, strings) made huge.
            _ if b.len() >= at + 4 => b[at..at + 4].copy_from_slice(&(u32::MAX - rng.random_range(0..16)).to_le_bytes()),
            _ => {}
        }
    }
    b
}

/// Inputs each decoder gets however slow the machine is: the time budget only adds more.
const MIN_INPUTS: usize = 200;

/// Feeds `decode` mutations of `seeds` for the time budget, and at least [`MIN_INPUTS`]; returns how many.
fn fuzz(name: &str, seeds: &[Vec<u8>], mut decode: impl FnMut(&[u8])) -> usize {
    let mut rng = ChaCha8Rng::seed_from_u64(0xF022);
    let start = Instant::now();
    let mut n = 0;
    while n < MIN_INPUTS || start.elapsed() < budget() {
        let input = mutate(&mut rng, &seeds[n % seeds.len()]);
        if catch_unwind(AssertUnwindSafe(|| decode(&input))).is_err() {
            panic!("{name}: decoder panicked on input {input:?}");
        }
        n += 1;
    }
    n
}

fn cdr<T: serde::Serialize>(v: &T) -> Vec<u8> {
    cdr_encoding::to_vec::<_, LittleEndian>(v).unwrap()
}

#[test]
fn cdr_messages_of_every_topic() {
    let obs = Observation { observation: vec![0.5; 11], reward: 1.0, episode: 2, step: 3, session: 4, ..Default::default() };
    let act = Action { action: vec![0.1, 0.2, 0.3], q: 1.5, ..Default::default() };
    let status = TrainingStatus { loss_names: vec!["critic".into(), "actor".into()], loss_values: vec![1.0, 2.0], episode_returns: vec![3.0], ..Default::default() };
    let joints = JointState { name: vec!["rootx".into(), "thigh_joint".into()], position: vec![0.0; 2], velocity: vec![0.0; 2], effort: vec![0.0; 2], ..Default::default() };
    fuzz("Observation", &[cdr(&obs)], |b| drop(cdr_encoding::from_bytes::<Observation, LittleEndian>(b)));
    fuzz("Action", &[cdr(&act)], |b| drop(cdr_encoding::from_bytes::<Action, LittleEndian>(b)));
    fuzz("TrainingStatus", &[cdr(&status)], |b| drop(cdr_encoding::from_bytes::<TrainingStatus, LittleEndian>(b)));
    fuzz("JointState", &[cdr(&joints)], |b| drop(cdr_encoding::from_bytes::<JointState, LittleEndian>(b)));
    let unsure = fql::msgs::Unsure { quantile: 0.5, consecutive: 3, fallback: true, model_step: 9, ..Default::default() };
    fuzz("Unsure", &[cdr(&unsure)], |b| drop(cdr_encoding::from_bytes::<fql::msgs::Unsure, LittleEndian>(b)));
}

#[test]
fn config_toml_and_replay_cases() {
    let config = fql::agent::config::default_text(fql::envs::TaskId::Hopper).as_bytes().to_vec();
    fuzz("config", &[config], |b| {
        if let Ok(text) = std::str::from_utf8(b) {
            drop(fql::agent::config::Config::parse(text, "fuzz", &[]));
        }
    });
    let dir = tempfile::tempdir().unwrap();
    let case = br#"{"qpos": [0, 1.25, 0, 0, 0, 0], "qvel": [0, 0, 0, 0, 0, 0], "actions": [[0, 0, 0], [1, 1, 1]], "terminate_when_unhealthy": false}"#.to_vec();
    let path = dir.path().join("case.json");
    fuzz("replay case", &[case], |b| {
        std::fs::write(&path, b).unwrap();
        if let Ok(c) = fql::envs::replay::Case::load(&path) {
            drop(fql::envs::replay::replay(&fql::envs::TaskChoice::Shipped(fql::envs::TaskId::Hopper), &c, |_| Ok::<(), anyhow::Error>(())));
        }
    });
}

/// Every file of a checkpoint generation, one at a time, mutated; loading and resuming refuse or succeed.
#[test]
fn checkpoint_files() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_fql"))
        .args(["train", "--env", "Hopper-v4", "--steps", "250", "--out", run.to_str().unwrap()])
        .args(["--set", "common.learning_starts=100", "--set", "common.eval_every=1000", "--set", "fql.hidden=16", "--set", "fql.cvae_hidden=16"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let gen = run.join("checkpoint/step-0000000250");
    let spec = fql::envs::GymTask::new(fql::envs::TaskId::Hopper, Default::default()).unwrap().spec().clone();
    for file in ["manifest.json", "model.safetensors", "replay_buffer.bin", "trainer.json", "unsure.safetensors", "../LATEST"] {
        let path = gen.join(file);
        let original = std::fs::read(&path).unwrap();
        fuzz(file, std::slice::from_ref(&original), |b| {
            std::fs::write(&path, b).unwrap();
            drop(fql::train::checkpoint::restore_agent(&run.join("checkpoint"), &spec));
            if let Ok(loaded) = fql::train::checkpoint::load(&run.join("checkpoint")) {
                if let Ok(Some(buffer)) = loaded.extra("replay_buffer.bin") {
                    drop(fql::agent::replay_buffer::ReplayBuffer::from_bytes(&buffer, spec.obs_dim, spec.action_dim, 1_000_000));
                }
            }
            // The calibration's decoder on its own, past the checksum that guards it in a checkpoint.
            if file == "unsure.safetensors" {
                drop(fql::agent::unsure::Calibration::from_bytes(b, spec.obs_dim));
            }
        });
        std::fs::write(&path, &original).unwrap();
    }
    // Untouched again, it loads.
    fql::train::checkpoint::restore_agent(&run.join("checkpoint"), &spec).unwrap();
}

/// Recordings for offline training: a small MCAP of every FQL topic, mutated; reading it and pairing its
/// transitions refuse or succeed.
#[test]
fn mcap_recordings() {
    use fql::msgs::{Header, Time};
    use fql::telemetry::recording::{read_bytes, RecordedTopics, Recorder, RecordingInfo};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seed.mcap");
    let spec = fql::envs::GymTask::new(fql::envs::TaskId::Hopper, Default::default()).unwrap().spec().clone();
    let info = RecordingInfo { task: spec.name.clone(), obs_dim: spec.obs_dim, action_dim: spec.action_dim, writer: "fuzz".into() };
    let mut rec = Recorder::create(&path, info).unwrap();
    let t = RecordedTopics::in_namespace("");
    for step in 0..40u32 {
        let header = Header { stamp: Time { sec: 1, nanosec: step }, frame_id: String::new() };
        let obs = Observation { header: header.clone(), observation: vec![0.5; 11], step, session: 3, ..Default::default() };
        rec.write(&t.observation, &obs, u64::from(step)).unwrap();
        rec.write(&t.action, &Action { header, action: vec![0.1, -0.2, 0.3], q: 1.0 }, u64::from(step)).unwrap();
    }
    rec.write(&t.status, &TrainingStatus::default(), 99).unwrap();
    rec.finish().unwrap();
    let seed = std::fs::read(&path).unwrap();
    let whole = read_bytes(&seed, &path).unwrap();
    assert_eq!(fql::train::offline::transitions(&whole, &spec).unwrap().transitions.len(), 39);
    fuzz("mcap", &[seed], |b| {
        if let Ok(r) = read_bytes(b, &path) {
            drop(fql::train::offline::transitions(&r, &spec));
        }
    });
}
