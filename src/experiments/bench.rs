//! Benchmarks that `fql bench` prints: figures are measured side by side in one run, never asserted.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::nn::matmul::{Precision, PrecisionSetting, Resolved};
use crate::envs::{GymTask, RandomPolicy, Task, TaskId, TaskOptions};

const GYM_SPEED_PY: &str = include_str!("../../benches/gym_speed.py");
const PEER_FQL_STEP_PY: &str = include_str!("../../benches/peer_fql_step.py");

pub use crate::provenance::cpu_model;

/// Speeds of one side: environment steps/s, and MuJoCo steps/s with nothing else in the loop.
#[derive(Debug, Clone, Copy)]
pub struct Speed {
    pub steps_per_s: f64,
    pub mj_steps_per_s: f64,
}

/// Steps/s of our task under random actions, resetting at episode ends.
pub fn fql_speed(id: TaskId, steps: usize, seed: u64) -> Result<Speed> {
    let mut task = GymTask::new(id, TaskOptions::default())?;
    let mut policy = RandomPolicy::new(&task, seed);
    let actions: Vec<Vec<f64>> = (0..steps).map(|_| policy.act()).collect();
    let mut episode = 0;
    task.reset(seed)?;
    let start = Instant::now();
    for a in &actions {
        let s = task.step(a)?;
        if s.terminated || s.truncated {
            episode += 1;
            task.reset(seed + episode)?;
        }
    }
    let steps_per_s = steps as f64 / start.elapsed().as_secs_f64();
    task.reset(seed)?;
    let frames = steps * id.frame_skip();
    let start = Instant::now();
    task.step_physics(frames)?;
    Ok(Speed { steps_per_s, mj_steps_per_s: frames as f64 / start.elapsed().as_secs_f64() })
}

/// The Python interpreter with Gymnasium: `$FQL_PYTHON`, else `.venv/bin/python` of the working directory.
pub fn reference_python() -> PathBuf {
    std::env::var_os("FQL_PYTHON").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(".venv/bin/python"))
}

/// Steps/s of Gymnasium's own `gym.make(task)` under random actions, in a child Python process.
pub fn gymnasium_speed(python: &Path, id: TaskId, steps: usize, seed: u64) -> Result<Speed> {
    let out = Command::new(python)
        .args(["-c", GYM_SPEED_PY, id.gym_id(), &steps.to_string(), &seed.to_string()])
        .output()
        .with_context(|| format!("cannot run {} (create it with `launch_scripts/setup.sh --test`)", python.display()))?;
    if !out.status.success() {
        bail!("Gymnasium benchmark failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("Gymnasium benchmark printed no JSON")?;
    let field = |k: &str| v[k].as_f64().with_context(|| format!("Gymnasium benchmark printed no {k}"));
    Ok(Speed { steps_per_s: field("steps_per_s")?, mj_steps_per_s: field("mj_steps_per_s")? })
}

/// One row of `fql bench env`.
pub struct EnvSpeed {
    pub task: TaskId,
    pub fql: Speed,
    pub gymnasium: Result<Speed>,
}

/// Measures each task with fql, then with Gymnasium, alternating so both see the same machine load.
pub fn env_speed(tasks: &[TaskId], steps: usize, python: &Path) -> Result<Vec<EnvSpeed>> {
    tasks
        .iter()
        .map(|&task| {
            let fql = fql_speed(task, steps, 0)?;
            Ok(EnvSpeed { task, fql, gymnasium: gymnasium_speed(python, task, steps, 0) })
        })
        .collect()
}

/// What `fql bench train-step` measured.
pub struct TrainStepBench {
    pub steps: usize,
    pub threads: usize,
    pub ms_per_step: f64,
    pub peak_gflops: f64,
    pub flops_per_step: f64,
    /// (part, mean ms per step, GFLOP per step)
    pub parts: Vec<(&'static str, f64, f64)>,
    pub precision: Resolved,
}

impl TrainStepBench {
    pub fn achieved_gflops(&self) -> f64 {
        self.flops_per_step / (self.ms_per_step * 1e6)
    }

    pub fn peak_share(&self) -> f64 {
        self.achieved_gflops() / self.peak_gflops
    }
}

/// The machine's f32 matrix-multiply rate through candle (the same gemm kernels the learner uses), on the
/// step's dominant shape: 4096 × 512 by 512 × 512.
pub fn matmul_peak_gflops(reps: usize, precision: Precision) -> Result<f64> {
    Ok(matmul_gflops(4096, 512, 512, false, reps, precision.bf16_for(512, 512))?.0)
}

/// GFLOP/s of `(m×k)·(k×n)` (`transposed`: `aᵀ` of a `k×m` matrix, as in a weight gradient) through the
/// learners' own product path, in bf16 (whatever the learners' thresholds say of the shape) or f32, best of
/// `reps`: the product alone (inputs already rounded), and with the rounding of both inputs counted.
pub fn matmul_gflops(m: usize, k: usize, n: usize, transposed: bool, reps: usize, bf16: bool) -> Result<(f64, f64)> {
    use crate::nn::matmul::{Operand, Product};
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let a: Vec<f32> = (0..m * k).map(|_| rng.random::<f32>()).collect();
    let b: Vec<f32> = (0..k * n).map(|_| rng.random::<f32>()).collect();
    let mut c = vec![0f32; m * n];
    let (a_rs, a_cs) = if transposed { (1, m) } else { (k, 1) };
    let (ao, bo) = (Operand::new(&a, bf16), Operand::new(&b, bf16));
    let product = Product { a: &ao, a_rs, a_cs, b: &bo, b_rs: n, b_cs: 1 };
    product.parallel(&mut c, false, m, n, k)?;
    let (mut best, mut best_with) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..reps {
        let t = Instant::now();
        product.parallel(&mut c, false, m, n, k)?;
        best = best.min(t.elapsed().as_secs_f64());
        best_with = best_with.min(crate::nn::matmul::time_product(&a, &b, &mut c, (m, k, n), transposed, bf16, true)?);
    }
    let flop = 2.0 * (m * k * n) as f64;
    Ok((flop / best / 1e9, flop / best_with / 1e9))
}

/// `n` random transitions of the given sizes (standard normal observations, uniform actions).
pub fn random_buffer(obs_dim: usize, act_dim: usize, n: usize, capacity: usize, rng: &mut ChaCha8Rng) -> crate::agent::replay_buffer::ReplayBuffer {
    use crate::agent::replay_buffer::{ReplayBuffer, Transition};
    use rand_distr::StandardNormal;
    let mut buffer = ReplayBuffer::new(obs_dim, act_dim, capacity);
    for _ in 0..n {
        let obs: Vec<f32> = (0..obs_dim).map(|_| rng.sample(StandardNormal)).collect();
        buffer.push(&Transition {
            next_obs: obs.iter().map(|o| o + 0.01).collect(),
            obs,
            action: (0..act_dim).map(|_| rng.random_range(-1.0..1.0)).collect(),
            reward: rng.random(),
            terminated: rng.random::<f32>() < 0.01,
            truncated: false,
        });
    }
    buffer
}

/// Median milliseconds of one environment step's learning work (act with exploration + one training step)
/// of each of `algos` at a task's sizes and shipped config, on one buffer of random transitions. The learners
/// take their steps in turn, so that a busy moment of this shared machine falls on all of them alike.
pub fn learner_step_ms(id: TaskId, algos: &[crate::agent::Algo], steps: usize, precision: PrecisionSetting) -> Result<Vec<f64>> {
    let StepBench { cfg, s, d, buffer, obs } = StepBench::new(id, precision)?;
    let mut learners = algos.iter().map(|&a| crate::agent::build_learner(a, &cfg, s, d, 0)).collect::<candle_core::Result<Vec<_>>>()?;
    let mut times = vec![Vec::with_capacity(steps); algos.len()];
    for i in 0..steps + 3 {
        for (learner, t) in learners.iter_mut().zip(&mut times) {
            let start = Instant::now();
            learner.act(&obs, true)?;
            learner.train_step(&buffer)?;
            if i >= 3 {
                t.push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    Ok(times
        .into_iter()
        .map(|mut t| {
            t.sort_by(f64::total_cmp);
            t[t.len() / 2]
        })
        .collect())
}

/// Median milliseconds of one environment step's learning work (select_action with exploration noise +
/// policy.train) of the authors' PyTorch FQL at `id`'s sizes, in a child Python process
/// (`benches/peer_fql_step.py`); `peer` is their `fql/` folder. Returns the median and torch's version.
pub fn peer_step_ms(python: &Path, peer: &Path, id: TaskId, steps: usize, threads: usize, bf16: bool) -> Result<(f64, String)> {
    let task = GymTask::new(id, TaskOptions::default())?;
    let sizes = [task.spec().obs_dim, task.spec().action_dim, steps, threads].map(|v| v.to_string());
    let out = Command::new(python)
        .args(["-c", PEER_FQL_STEP_PY])
        .arg(peer)
        .args(sizes)
        .arg(if bf16 { "bf16" } else { "f32" })
        .output()
        .with_context(|| format!("cannot run {} (a Python with torch and scipy: --python)", python.display()))?;
    if !out.status.success() {
        bail!("the authors' FQL failed: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("the authors' FQL printed no JSON")?;
    let mut ms: Vec<f64> = v["ms"].as_array().context("the authors' FQL printed no times")?.iter().filter_map(|t| t.as_f64()).collect();
    if ms.is_empty() {
        bail!("the authors' FQL printed no times");
    }
    ms.sort_by(f64::total_cmp);
    Ok((ms[ms.len() / 2], v["torch"].as_str().unwrap_or("?").to_string()))
}

/// One precision of `fql bench peer`: per round, our median step and the authors', milliseconds.
pub struct PeerComparison {
    pub ours: Resolved,
    pub peer_bf16: bool,
    pub rounds: Vec<(f64, f64)>,
    pub torch: String,
}

/// Our FQL step against the authors' in each of `precisions` (theirs, then ours, `rounds` times over), so that
/// a busy moment of this shared machine falls on both alike. Our threads are the compute pool's; theirs
/// `threads` through torch.set_num_threads.
pub fn peer_comparison(python: &Path, peer: &Path, id: TaskId, steps: usize, threads: usize, rounds: usize, precisions: &[PrecisionSetting]) -> Result<Vec<PeerComparison>> {
    let mut rows: Vec<PeerComparison> = precisions
        .iter()
        .map(|&p| {
            let ours = crate::nn::matmul::resolve(p)?;
            let peer_bf16 = ours.precision == Precision::Bf16;
            Ok(PeerComparison { ours, peer_bf16, rounds: Vec::new(), torch: String::new() })
        })
        .collect::<Result<_>>()?;
    for _ in 0..rounds {
        for (row, &p) in rows.iter_mut().zip(precisions) {
            // Theirs first: a peer that cannot run is told before ours has taken its time.
            let (theirs, torch) = peer_step_ms(python, peer, id, steps, threads, row.peer_bf16)?;
            let ours = learner_step_ms(id, &[crate::agent::Algo::Fql], steps, p)?[0];
            row.rounds.push((ours, theirs));
            row.torch = torch;
        }
    }
    Ok(rows)
}

/// What the learner-step benchmarks share: the task's shipped config in `precision`, its sizes, a buffer of
/// random transitions and one observation to act on, all from a fixed seed.
struct StepBench {
    cfg: crate::agent::config::Config,
    s: usize,
    d: usize,
    buffer: crate::agent::replay_buffer::ReplayBuffer,
    obs: Vec<f32>,
}

impl StepBench {
    fn new(id: TaskId, precision: PrecisionSetting) -> Result<StepBench> {
        use rand_distr::StandardNormal;
        let mut cfg = crate::agent::config::Config::for_task(id);
        cfg.common.precision = precision;
        let task = GymTask::new(id, TaskOptions::default())?;
        let (s, d) = (task.spec().obs_dim, task.spec().action_dim);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let buffer = random_buffer(s, d, 20_000, 20_000, &mut rng);
        let obs: Vec<f32> = (0..s).map(|_| rng.sample(StandardNormal)).collect();
        Ok(StepBench { cfg, s, d, buffer, obs })
    }
}

/// Times FQL's act + train step at a task's sizes, on a buffer of random transitions, part by part.
pub fn train_step(id: TaskId, steps: usize, threads: usize, precision: PrecisionSetting) -> Result<TrainStepBench> {
    use crate::agent::fql::Fql;
    use crate::agent::profile::{step_flops, PartTimes};
    use crate::agent::Learner;

    let StepBench { cfg, s, d, buffer, obs } = StepBench::new(id, precision)?;
    let mut fql = Fql::new(cfg.common.clone(), cfg.fql.clone(), s, d, 0)?;
    let resolved = fql.params().precision.clone();
    for _ in 0..3 {
        fql.act(&obs, true)?;
        fql.train_step(&buffer)?;
    }
    // This machine is shared: the peak is the best of several measurements spread over the run, and the step
    // time is the median step, so that a neighbour's burst moves neither much.
    let mut peak_gflops = matmul_peak_gflops(5, resolved.precision)?;
    fql.profile = Some(PartTimes::default());
    let mut times = Vec::with_capacity(steps);
    for i in 0..steps {
        let start = Instant::now();
        fql.act(&obs, true)?;
        fql.train_step(&buffer)?;
        times.push(start.elapsed().as_secs_f64());
        if i == steps / 2 {
            peak_gflops = peak_gflops.max(matmul_peak_gflops(5, resolved.precision)?);
        }
    }
    peak_gflops = peak_gflops.max(matmul_peak_gflops(5, resolved.precision)?);
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let profile = fql.profile.take().unwrap_or_default();
    let flops = step_flops(s, d, cfg.common.batch_size, &cfg.fql);
    let parts = profile
        .parts()
        .iter()
        .zip(flops)
        .map(|((name, t), f)| (*name, t.as_secs_f64() * 1e3 / steps as f64, f / 1e9))
        .collect();
    Ok(TrainStepBench {
        steps,
        threads,
        ms_per_step: median * 1e3,
        peak_gflops,
        flops_per_step: flops.iter().sum(),
        parts,
        precision: resolved,
    })
}

/// Size and time of a checkpoint holding a full replay buffer.
pub struct CheckpointBench {
    pub transitions: usize,
    pub bytes: u64,
    pub save_s: f64,
    pub load_s: f64,
}

/// Checkpoints an agent of `id` whose buffer holds `transitions` random transitions into `dir`, then loads
/// it back with every check a resume makes (checksums, sizes).
pub fn checkpoint(id: TaskId, transitions: usize, dir: &Path) -> Result<CheckpointBench> {
    use crate::agent::config::Config;
    let mut config = Config::for_task(id);
    config.common.buffer_size = config.common.buffer_size.max(transitions);
    let task = GymTask::new(id, TaskOptions::default())?;
    let spec = task.spec().clone();
    let learner = crate::agent::build_learner(crate::agent::Algo::Fql, &config, spec.obs_dim, spec.action_dim, 0)?;
    let mut agent = crate::agent::online_agent::OnlineAgent::new(learner, config.common.clone(), spec.obs_dim, &spec.action_low, &spec.action_high, 0);
    agent.buffer = random_buffer(spec.obs_dim, spec.action_dim, transitions, config.common.buffer_size, &mut ChaCha8Rng::seed_from_u64(3));
    let start = Instant::now();
    let extras = [(crate::train::checkpoint::BUFFER_FILE, agent.buffer.to_bytes())];
    let path = crate::train::checkpoint::save(dir, crate::agent::Algo::Fql, &config, None, &mut agent, &extras)?;
    let save_s = start.elapsed().as_secs_f64();
    let bytes = std::fs::read_dir(&path)?.filter_map(|e| e.ok()?.metadata().ok()).map(|m| m.len()).sum();
    let start = Instant::now();
    let loaded = crate::train::checkpoint::load(dir)?;
    let restored = loaded.buffer(spec.obs_dim, spec.action_dim, config.common.buffer_size)?;
    let load_s = start.elapsed().as_secs_f64();
    anyhow::ensure!(restored.len() == transitions, "restored {} transitions", restored.len());
    Ok(CheckpointBench { transitions, bytes, save_s, load_s })
}

pub struct OfflineReadBench {
    pub transitions: usize,
    pub bytes: u64,
    pub write_s: f64,
    pub read_s: f64,
}

/// Writes a recording of `transitions` random transitions of `id`'s sizes (observations, answering actions
/// and joint states, in 1000-step episodes, as `fql_sim` records them) to `path`, then times reading it back
/// into transitions as `fql train --offline` does.
pub fn offline_read(id: TaskId, transitions: usize, path: &Path) -> Result<OfflineReadBench> {
    use crate::msgs::{Action, Header, JointState, Observation, Time};
    use crate::telemetry::recording::{RecordedTopics, Recorder, RecordingInfo};
    use rand_distr::StandardNormal;
    let task = GymTask::new(id, TaskOptions::default())?;
    let spec = task.spec().clone();
    let info = RecordingInfo::of(&spec, "fql bench");
    let topics = RecordedTopics::in_namespace("");
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let start = Instant::now();
    let mut rec = Recorder::create(path, info)?;
    let mut stamp = Time::default();
    let (mut episode, mut step) = (0u64, 0u32);
    let joints = spec.joint_names.len();
    for _ in 0..=transitions {
        stamp = Time::now_after(stamp);
        let header = Header::at(stamp);
        let end = step == 1000;
        let o = Observation {
            header: header.clone(),
            observation: (0..spec.obs_dim).map(|_| rng.sample(StandardNormal)).collect(),
            reward: rng.random(),
            truncated: end,
            episode,
            step,
            session: 1,
            ..Default::default()
        };
        rec.write(&topics.observation, &o, stamp.as_nanos())?;
        let random = |rng: &mut ChaCha8Rng| (0..joints).map(|_| rng.sample(StandardNormal)).collect::<Vec<f64>>();
        let j = JointState { header: header.clone(), name: spec.joint_names.clone(), position: random(&mut rng), velocity: random(&mut rng), effort: random(&mut rng) };
        rec.write(&topics.joint_states, &j, stamp.as_nanos())?;
        if end {
            (episode, step) = (episode + 1, 0);
            continue;
        }
        let a = Action { header, action: (0..spec.action_dim).map(|_| rng.random_range(-1.0..1.0)).collect(), q: 0.0 };
        rec.write(&topics.action, &a, stamp.as_nanos())?;
        step += 1;
    }
    rec.finish()?;
    let write_s = start.elapsed().as_secs_f64();
    let bytes = std::fs::metadata(path)?.len();
    let start = Instant::now();
    let data = crate::train::offline::load(path, &spec)?;
    let read_s = start.elapsed().as_secs_f64();
    anyhow::ensure!(data.transitions.len() + (transitions / 1000) >= transitions, "read {} transitions", data.transitions.len());
    Ok(OfflineReadBench { transitions: data.transitions.len(), bytes, write_s, read_s })
}

/// One discriminator fitted to a run's latent pairs, measured on pairs it never trained on.
pub struct DiscriminatorFit {
    /// `linear` or the MLP's hidden widths (`64-64`).
    pub shape: String,
    pub lr: f64,
    /// Loss on the held-out pairs (chance: 2 ln 2) and the share of them it classifies right.
    pub loss: f32,
    pub accuracy: f32,
}

/// The shapes `fql bench discriminator` tries: the spec's linear one, then MLPs of one and two hidden layers.
pub const DISCRIMINATOR_SHAPES: [&[usize]; 7] = [&[], &[32], &[64], &[128], &[32, 32], &[64, 64], &[128, 128]];

/// Fits each discriminator shape at each learning rate to the `[z, s̄]` pairs of an FQL checkpoint's own cVAE
/// on its own replay buffer (`train_batches` batches, one Adam step each, as in training), then measures it on
/// `held_out` other batches. The pairs are drawn once and shared, so every shape sees the same data. A
/// checkpoint without a replay buffer (a model-only export) is refused.
pub fn discriminator_sweep(checkpoint: &Path, lrs: &[f64], train_batches: usize, held_out: usize) -> Result<Vec<DiscriminatorFit>> {
    use crate::agent::cvae::Discriminator;
    use crate::agent::fql::Fql;
    use crate::nn::nets::{Adam, ParamInit};

    let loaded = crate::train::checkpoint::load(checkpoint)?;
    anyhow::ensure!(loaded.manifest.algo == "fql", "{}: a {} checkpoint; the discriminator is FQL's", loaded.path.display(), loaded.manifest.algo);
    let config = loaded.manifest.config()?;
    let (s, d) = (loaded.manifest.obs_dim, loaded.manifest.action_dim);
    let mut fql = Fql::new(config.common.clone(), config.fql.clone(), s, d, 0)?;
    loaded.restore(&mut fql)?;
    let buffer = loaded.buffer(s, d, config.common.buffer_size)?;
    anyhow::ensure!(!buffer.is_empty(), "{}: its replay buffer is empty (a checkpoint made before any step)", loaded.path.display());
    let pairs = (0..train_batches + held_out).map(|_| fql.latent_pairs(&buffer)).collect::<candle_core::Result<Vec<_>>>()?;
    let (train, test) = pairs.split_at(train_batches);
    let latent = fql.cvae.latent;
    let mut fits = Vec::new();
    for shape in DISCRIMINATOR_SHAPES {
        for &lr in lrs {
            let map = candle_nn::VarMap::new();
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let mut init = ParamInit { map: &map, rng: &mut rng, device: &candle_core::Device::Cpu, precision: Precision::F32 };
            let disc = if shape.is_empty() { Discriminator::new(&mut init, latent)? } else { Discriminator::mlp(&mut init, latent, shape)? };
            let mut opt = Adam::new(disc.vars(), lr)?;
            for (pos, neg) in train {
                opt.step_grads(&disc.loss(pos, neg)?.grads)?;
            }
            let (mut loss, mut accuracy) = (0.0, 0.0);
            for (pos, neg) in test {
                let m = disc.loss(pos, neg)?;
                loss += m.loss / test.len() as f32;
                accuracy += m.accuracy / test.len() as f32;
            }
            let shape = if shape.is_empty() { "linear".to_string() } else { shape.iter().map(|w| w.to_string()).collect::<Vec<_>>().join("-") };
            fits.push(DiscriminatorFit { shape, lr, loss, accuracy });
        }
    }
    Ok(fits)
}
