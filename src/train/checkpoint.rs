//! Checkpoints: every parameter, target and optimiser moment in safetensors, with a JSON manifest.
//!
//! A checkpoint directory holds generations `step-NNNNNNNNNN/` and a `LATEST` file naming the newest. A
//! generation is written under a temporary name and renamed into place whole, and `LATEST` is replaced
//! atomically after it, so a crash at any moment leaves the previous checkpoint loadable. The manifest records
//! the SHA-256 of the tensor file, so a truncated or altered file is refused on load.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::agent::config::Config;
use crate::nn::matmul::PrecisionSetting;
use crate::agent::replay_buffer::ReplayBuffer;
use crate::agent::{build_learner, Algo, Learner, RngState};
use crate::atomic_file::write_atomically;
use crate::envs::{TaskSpec, TaskState};

use crate::agent::online_agent::OnlineAgent;
use crate::agent::unsure::Calibration;
use super::run_dir::Evaluation;

pub const FORMAT: u32 = 1;
const MANIFEST: &str = "manifest.json";
const TENSORS: &str = "model.safetensors";
pub const LATEST: &str = "LATEST";
/// Generations kept besides the newest.
const KEEP_OLDER: usize = 1;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("no checkpoint at {0} (neither a {MANIFEST} nor a {LATEST} file)")]
    Missing(PathBuf),
    #[error("cannot read checkpoint file {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("cannot write checkpoint {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("checkpoint {path} is corrupt: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("checkpoint {path} does not fit: {reason}")]
    Mismatch { path: PathBuf, reason: String },
}

/// What a checkpoint says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    pub algo: String,
    pub task: String,
    /// The task trained on, to serve it again and to refuse another (absent before task files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task_record: Option<crate::envs::TaskRecord>,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// The full config the learner was built from, as TOML.
    pub config: String,
    pub env_steps: u64,
    /// In name order, so that a manifest is the same bytes for the same state.
    pub counters: BTreeMap<String, u64>,
    pub learner_rng: RngState,
    pub agent_rng: RngState,
    pub tensors_sha256: String,
    /// Further files of the generation (replay buffer, trainer state) and their SHA-256.
    #[serde(default)]
    pub files: std::collections::BTreeMap<String, String>,
    /// The precision the learner's products ran in and their kernels (absent in checkpoints before bf16).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<crate::nn::matmul::Resolved>,
}

impl Manifest {
    pub fn config(&self) -> Result<Config, crate::agent::config::ConfigError> {
        Config::parse(&self.config, "checkpoint manifest", &[])
    }

    /// The task trained on, as recorded (a checkpoint made before task files: the shipped task it names).
    pub fn task_record(&self) -> Result<crate::envs::TaskRecord, crate::envs::EnvError> {
        match &self.task_record {
            Some(r) => Ok(r.clone()),
            None => crate::envs::TaskChoice::Shipped(self.task.parse()?).record(),
        }
    }
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn read(path: &Path) -> Result<Vec<u8>, CheckpointError> {
    std::fs::read(path).map_err(|source| CheckpointError::Read { path: path.to_path_buf(), source })
}

fn write_err(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Write { path: path.to_path_buf(), source }
}

/// Writes the agent's learner into `dir` as a new generation and makes it the latest; returns its path.
/// `extras` are further files of the generation, checksummed in the manifest like the tensors.
pub fn save(dir: &Path, algo: Algo, config: &Config, task: Option<&crate::envs::TaskRecord>, agent: &mut OnlineAgent, extras: &[(&str, Vec<u8>)]) -> Result<PathBuf, CheckpointError> {
    std::fs::create_dir_all(dir).map_err(write_err(dir))?;
    let agent_rng = agent.rng_state();
    let learner = agent.learner.as_mut();
    let tensors = learner.tensors();
    let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), None).map_err(|e| {
        CheckpointError::Write { path: dir.to_path_buf(), source: std::io::Error::other(e.to_string()) }
    })?;
    let manifest = Manifest {
        format: FORMAT,
        algo: algo.name().to_string(),
        task: config.task.clone(),
        task_record: task.cloned(),
        obs_dim: agent.buffer.obs_dim(),
        action_dim: agent.scale.dim(),
        config: config.to_toml(),
        env_steps: agent.env_steps,
        counters: learner.counters().into_iter().collect(),
        learner_rng: learner.rng_state(),
        agent_rng,
        tensors_sha256: sha256_hex(&bytes),
        files: extras.iter().map(|(name, b)| (name.to_string(), sha256_hex(b))).collect(),
        precision: Some(learner.params().precision.clone()),
    };
    let name = format!("step-{:010}", manifest.env_steps);
    let tmp = dir.join(format!(".{name}.partial-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir(&tmp).map_err(write_err(&tmp))?;
    write_atomically(&tmp.join(TENSORS), &bytes).map_err(write_err(&tmp))?;
    for (name, b) in extras {
        write_atomically(&tmp.join(name), b).map_err(write_err(&tmp))?;
    }
    let json = serde_json::to_vec_pretty(&manifest).expect("manifest serialises");
    write_atomically(&tmp.join(MANIFEST), &json).map_err(write_err(&tmp))?;
    let target = dir.join(&name);
    if target.exists() {
        std::fs::remove_dir_all(&target).map_err(write_err(&target))?;
    }
    std::fs::rename(&tmp, &target).map_err(write_err(&target))?;
    write_atomically(&dir.join(LATEST), name.as_bytes()).map_err(write_err(dir))?;
    prune(dir, &name);
    Ok(target)
}

/// Removes all but the newest generations, and what interrupted saves left; failures only cost disk space.
fn prune(dir: &Path, newest: &str) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let names: Vec<String> = entries.filter_map(|e| e.ok()?.file_name().into_string().ok()).collect();
    for leftover in names.iter().filter(|n| n.starts_with(".step-") && n.contains(".partial-")) {
        let _ = std::fs::remove_dir_all(dir.join(leftover));
    }
    let mut gens: Vec<&String> = names.iter().filter(|n| n.starts_with("step-") && n.as_str() != newest).collect();
    gens.sort();
    let drop = gens.len().saturating_sub(KEEP_OLDER);
    for g in &gens[..drop] {
        let _ = std::fs::remove_dir_all(dir.join(g));
    }
}

/// The generation a path names: the path itself if it holds a manifest, else the one its `LATEST` names (or, for
/// a run directory, the one its `checkpoint/LATEST` names).
pub fn resolve(path: &Path) -> Result<PathBuf, CheckpointError> {
    if path.join(MANIFEST).is_file() {
        return Ok(path.to_path_buf());
    }
    let latest = path.join(LATEST);
    if !latest.is_file() {
        // A run directory (as `fql train --out` wrote it, and as `--resume` takes it) stands for its checkpoints.
        let run_checkpoints = path.join("checkpoint");
        if run_checkpoints.join(LATEST).is_file() {
            return resolve(&run_checkpoints);
        }
        return Err(CheckpointError::Missing(path.to_path_buf()));
    }
    let name = String::from_utf8(read(&latest)?).unwrap_or_default();
    let name = name.trim();
    if name.is_empty() || name.contains('/') || name.contains("..") {
        return Err(CheckpointError::Corrupt { path: latest, reason: "LATEST does not name a generation".into() });
    }
    Ok(path.join(name))
}

/// The generations of a checkpoint directory, newest first (names `step-N`, zero-padded, so that their
/// order is their steps').
pub fn generations(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut names: Vec<String> = entries.filter_map(|e| e.ok()?.file_name().into_string().ok()).filter(|n| n.starts_with("step-")).collect();
    names.sort_unstable_by(|a, b| b.cmp(a));
    names.into_iter().map(|n| dir.join(n)).collect()
}

/// Every file of a generation read and checked, as a resume needs it.
fn intact(generation: &Path) -> bool {
    load(generation).and_then(|l| l.verify()).is_ok()
}

/// `e`, the reason `generation` cannot be used, with what can be done instead: the newest older generation
/// of its checkpoint directory that is intact, and how to resume from it or serve it (none is ever picked
/// silently: a run resumed from an older generation loses the steps after it).
pub fn explain_damage(generation: &Path, e: CheckpointError) -> CheckpointError {
    let (path, reason) = match e {
        CheckpointError::Corrupt { path, reason } => (path, reason),
        CheckpointError::Read { path, source } => (generation.to_path_buf(), format!("cannot read {}: {source}", path.display())),
        CheckpointError::Missing(path) => (generation.to_path_buf(), format!("{} holds no {MANIFEST}", path.display())),
        other => return other,
    };
    let Some(dir) = generation.parent() else { return CheckpointError::Corrupt { path, reason } };
    let name = generation.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let older = generations(dir).into_iter().filter(|g| g.file_name().is_some_and(|n| *n.to_string_lossy() < *name)).find(|g| intact(g));
    let hint = match older {
        Some(g) => {
            let gen = g.file_name().unwrap_or_default().to_string_lossy().into_owned();
            let step = manifest(&g).map_or(String::from("?"), |m| m.env_steps.to_string());
            format!("; the older generation {gen} (step {step}) is intact: resume the run from it with --from-generation {gen} \
                     (what the run logged after step {step} is dropped), or serve it with --checkpoint {}", g.display())
        }
        None => "; no older generation of it is intact".to_string(),
    };
    CheckpointError::Corrupt { path, reason: reason + &hint }
}

/// Makes the older generation `name` of `dir` the latest (`--from-generation`): each newer one is renamed
/// `abandoned-step-N` (kept, not deleted: it may still be worth a look; pruning leaves it alone), so that
/// the next save at those steps has the names free. Returns the new names.
pub fn go_back_to(dir: &Path, name: &str) -> Result<Vec<String>, CheckpointError> {
    let mut aside = Vec::new();
    for g in generations(dir) {
        let Some(n) = g.file_name().map(|n| n.to_string_lossy().into_owned()) else { continue };
        if n.as_str() <= name {
            continue;
        }
        let mut to = format!("abandoned-{n}");
        let mut k = 1;
        while dir.join(&to).exists() {
            k += 1;
            to = format!("abandoned-{n}-{k}");
        }
        std::fs::rename(&g, dir.join(&to)).map_err(write_err(&g))?;
        aside.push(to);
    }
    write_atomically(&dir.join(LATEST), name.as_bytes()).map_err(write_err(dir))?;
    Ok(aside)
}

/// [`load`] and [`Loaded::verify`]: every file of the generation `path` names checked, a damage explained
/// with [`explain_damage`].
pub fn load_verified(path: &Path) -> Result<Loaded, CheckpointError> {
    let generation = resolve(path)?;
    load(&generation).and_then(|l| l.verify().map(|_| l)).map_err(|e| explain_damage(&generation, e))
}

/// The manifest of the generation a path names (see [`resolve`]), without reading its tensors: what a
/// checkpoint is, for a caller that only needs to know its task or algorithm.
pub fn manifest(path: &Path) -> Result<Manifest, CheckpointError> {
    let path = resolve(path)?;
    let manifest_path = path.join(MANIFEST);
    if !manifest_path.is_file() {
        return Err(CheckpointError::Missing(path));
    }
    serde_json::from_slice(&read(&manifest_path)?).map_err(|e| CheckpointError::Corrupt { path, reason: format!("{MANIFEST}: {e}") })
}

/// A loaded checkpoint, checked for integrity, not yet for fit.
pub struct Loaded {
    pub path: PathBuf,
    pub manifest: Manifest,
    pub tensors: HashMap<String, Tensor>,
}

/// Reads and verifies a checkpoint: manifest, format, and the tensor file's SHA-256.
pub fn load(path: &Path) -> Result<Loaded, CheckpointError> {
    let path = resolve(path)?;
    let corrupt = |reason: String| CheckpointError::Corrupt { path: path.clone(), reason };
    let manifest = manifest(&path)?;
    if manifest.format != FORMAT {
        return Err(corrupt(format!("format {} is not the supported {FORMAT}", manifest.format)));
    }
    let bytes = read(&path.join(TENSORS))?;
    let found = sha256_hex(&bytes);
    if found != manifest.tensors_sha256 {
        return Err(corrupt(format!(
            "{TENSORS} has SHA-256 {found}, the manifest says {} (truncated or altered)",
            manifest.tensors_sha256
        )));
    }
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| corrupt(format!("{TENSORS}: {e}")))?;
    Ok(Loaded { path, manifest, tensors })
}

impl Loaded {
    /// Refuses a checkpoint made for another task, algorithm or size.
    pub fn check_fits(&self, algo: &str, task: &str, obs_dim: usize, action_dim: usize) -> Result<(), CheckpointError> {
        let m = &self.manifest;
        let mismatch = |reason: String| CheckpointError::Mismatch { path: self.path.clone(), reason };
        if m.algo != algo {
            return Err(mismatch(format!("it holds a {} learner, not {algo}", m.algo)));
        }
        if m.task != task {
            return Err(mismatch(format!("it was trained on {}, not {task}", m.task)));
        }
        if (m.obs_dim, m.action_dim) != (obs_dim, action_dim) {
            return Err(mismatch(format!(
                "it has observation/action sizes {}/{}, the task has {obs_dim}/{action_dim}",
                m.obs_dim, m.action_dim
            )));
        }
        Ok(())
    }

    /// Refuses a task that is not the one trained on (another task file's content or a model that compiles
    /// differently), naming each difference; a checkpoint made before task files is checked by name only.
    pub fn check_task(&self, given: &crate::envs::TaskRecord) -> Result<(), CheckpointError> {
        let mismatch = |reason: String| CheckpointError::Mismatch { path: self.path.clone(), reason };
        match &self.manifest.task_record {
            Some(trained) => trained.check_same(given).map_err(mismatch),
            None if self.manifest.task != given.name => Err(mismatch(format!("it was trained on {}, not {}", self.manifest.task, given.name))),
            None => Ok(()),
        }
    }

    /// A further file of the generation, verified against the manifest's checksum; `None` if it has none.
    pub fn extra(&self, name: &str) -> Result<Option<Vec<u8>>, CheckpointError> {
        let Some(want) = self.manifest.files.get(name) else { return Ok(None) };
        let bytes = read(&self.path.join(name))?;
        let found = sha256_hex(&bytes);
        if &found != want {
            return Err(CheckpointError::Corrupt { path: self.path.clone(), reason: format!("{name} has SHA-256 {found}, the manifest says {want} (truncated or altered)") });
        }
        Ok(Some(bytes))
    }

    /// Verifies every further file the manifest lists against its checksum, and that the trainer state
    /// parses: a generation with a damaged replay buffer or trainer state is refused even by a reader that
    /// uses only its model, since it can no longer resume.
    pub fn verify(&self) -> Result<(), CheckpointError> {
        for name in self.manifest.files.keys() {
            self.extra(name)?;
        }
        if self.manifest.files.contains_key(TRAINER_FILE) {
            self.trainer_state()?;
        }
        Ok(())
    }

    /// Restores the learner's tensors, counters and RNG.
    pub fn restore(&self, learner: &mut dyn Learner) -> Result<(), CheckpointError> {
        learner
            .load(&self.tensors, &self.manifest.counters, &self.manifest.learner_rng)
            .map_err(|e| CheckpointError::Mismatch { path: self.path.clone(), reason: e.to_string() })
    }
}

/// The agent a checkpoint holds, restored for a task; one made for another task, algorithm or size is refused.
pub fn restore_agent(path: &Path, spec: &TaskSpec) -> anyhow::Result<(OnlineAgent, Config, Algo)> {
    load(path)?.agent(spec, None)
}

/// [`restore_agent`], its products in `precision` instead of the checkpoint's setting (a policy server's
/// choice; the weights are f32 either way).
pub fn restore_agent_in(path: &Path, spec: &TaskSpec, precision: Option<PrecisionSetting>) -> anyhow::Result<(OnlineAgent, Config, Algo)> {
    load(path)?.agent(spec, precision)
}

impl Loaded {
    /// The agent this checkpoint holds for `spec`, its products in `precision` (none: the checkpoint's own
    /// setting, where this CPU can run it).
    pub fn agent(&self, spec: &TaskSpec, precision: Option<PrecisionSetting>) -> anyhow::Result<(OnlineAgent, Config, Algo)> {
        use anyhow::Context;
        let algo: Algo = self.manifest.algo.parse().map_err(anyhow::Error::msg)?;
        self.check_fits(algo.name(), &spec.name, spec.obs_dim, spec.action_dim)?;
        let mut config = self.manifest.config().context("checkpoint config")?;
        match precision {
            Some(p) => config.common.precision = p,
            // A checkpoint made with `precision = "bf16"` still loads where bf16 cannot run: its weights are f32.
            None if config.common.precision == PrecisionSetting::Bf16 => {
                if let Err(e) = crate::nn::matmul::resolve(PrecisionSetting::Bf16) {
                    tracing::warn!("{}: made in bf16, loaded in f32 ({e})", self.path.display());
                    config.common.precision = PrecisionSetting::F32;
                }
            }
            None => {}
        }
        let mut learner = build_learner(algo, &config, spec.obs_dim, spec.action_dim, 0)?;
        self.restore(learner.as_mut())?;
        let mut agent = OnlineAgent::new(learner, config.common_for(algo), spec.obs_dim, &spec.action_low, &spec.action_high, 0);
        agent.env_steps = self.manifest.env_steps;
        agent.restore_rng(&self.manifest.agent_rng);
        Ok((agent, config, algo))
    }

    /// The replay buffer a training checkpoint holds.
    pub fn buffer(&self, obs_dim: usize, action_dim: usize, capacity: usize) -> Result<ReplayBuffer, CheckpointError> {
        let corrupt = |reason: String| CheckpointError::Corrupt { path: self.path.clone(), reason: format!("{BUFFER_FILE}: {reason}") };
        let bytes = self.extra(BUFFER_FILE)?.ok_or_else(|| corrupt("missing: this checkpoint cannot resume training".into()))?;
        ReplayBuffer::from_bytes(&bytes, obs_dim, action_dim, capacity).map_err(corrupt)
    }

    /// The calibration of a served model's unsure scores: the one saved with it, else (a checkpoint made
    /// before unsure scores) one built now from its replay buffer; none without either, or with a buffer too
    /// small to calibrate on.
    pub fn calibration(&self, agent: &mut OnlineAgent) -> Result<Option<Calibration>, CheckpointError> {
        let corrupt = |reason: String| CheckpointError::Corrupt { path: self.path.clone(), reason: format!("{UNSURE_FILE}: {reason}") };
        if let Some(bytes) = self.extra(UNSURE_FILE)? {
            return Calibration::from_bytes(&bytes, self.manifest.obs_dim).map(Some).map_err(|e| corrupt(e.to_string()));
        }
        if !self.manifest.files.contains_key(BUFFER_FILE) {
            return Ok(None);
        }
        let buffer = self.buffer(self.manifest.obs_dim, self.manifest.action_dim, agent.common.buffer_size.max(1))?;
        // A checkpoint saved before the scores existed, or at a stopping signal: the start-up waits for this
        // (seconds for FQL, whose every held-out action is a search over cVAE candidates), so it is said.
        tracing::info!("{} has no {UNSURE_FILE}: calibrating the unsure scores on its replay buffer ({} transitions)", self.path.display(), buffer.len());
        let started = std::time::Instant::now();
        let serving = std::mem::replace(&mut agent.buffer, buffer);
        let built = Calibration::build(agent);
        agent.buffer = serving;
        tracing::info!("calibrated in {:.1} s", started.elapsed().as_secs_f64());
        built.map_err(|e| corrupt(format!("calibrating on the replay buffer: {e}")))
    }

    /// Where the trainer stood when a training checkpoint was saved.
    pub fn trainer_state(&self) -> Result<TrainerState, CheckpointError> {
        let corrupt = |reason: String| CheckpointError::Corrupt { path: self.path.clone(), reason: format!("{TRAINER_FILE}: {reason}") };
        let bytes = self.extra(TRAINER_FILE)?.ok_or_else(|| corrupt("missing".into()))?;
        serde_json::from_slice(&bytes).map_err(|e| corrupt(e.to_string()))
    }
}

/// A training checkpoint's replay buffer, beside the learner.
pub const BUFFER_FILE: &str = "replay_buffer.bin";
/// The unsure scores' calibration (`agent/unsure.rs`), beside the learner.
pub const UNSURE_FILE: &str = "unsure.safetensors";
const TRAINER_FILE: &str = "trainer.json";

/// Where the trainer stands, beside the learner in a checkpoint, so that `--resume` continues exactly.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainerState {
    pub episode: u64,
    /// Return and length so far of each stream's episode under way.
    pub in_progress: Vec<(usize, f64, u64)>,
    pub evaluations: Vec<Evaluation>,
    /// The training task's state where the loop goes on (none for the ROS agent, whose task is remote).
    pub task: Option<TaskState>,
}

/// A training checkpoint: the learner, its replay buffer, where the trainer stands, and the calibration of
/// its unsure scores on that buffer (none while the buffer is too small). Once a stopping signal has come
/// (before or during the calibration, which costs FQL seconds: every held-out state's candidates through the
/// cVAE, actor and critic, more than `ros2 launch` waits between SIGINT and SIGTERM) the checkpoint is
/// written without it; whoever serves such a checkpoint calibrates on its buffer when loading it
/// ([`Loaded::calibration`]).
pub fn save_training(dir: &Path, algo: Algo, config: &Config, task: Option<&crate::envs::TaskRecord>, agent: &mut OnlineAgent, state: &TrainerState) -> anyhow::Result<PathBuf> {
    let mut extras = vec![(BUFFER_FILE, agent.buffer.to_bytes()), (TRAINER_FILE, serde_json::to_vec(state)?)];
    if let Some(c) = Calibration::build_unless(agent, &|| super::interrupt::requested().is_some())? {
        extras.push((UNSURE_FILE, c.to_bytes()));
    }
    Ok(save(dir, algo, config, task, agent, &extras)?)
}

/// What [`save_training`] wrote, for a task: the agent with its buffer, its config and the trainer's state;
/// from the generation `LATEST` names, or the named one (`--from-generation`). A damaged generation is
/// refused naming an older one that is intact.
pub fn restore_training(dir: &Path, spec: &TaskSpec, generation: Option<&str>) -> anyhow::Result<(OnlineAgent, Config, TrainerState)> {
    let path = match generation {
        Some(name) => {
            let g = dir.join(name);
            if !name.starts_with("step-") || name.contains('/') || !g.is_dir() {
                let there: Vec<String> = generations(dir).iter().filter_map(|g| Some(g.file_name()?.to_string_lossy().into_owned())).collect();
                anyhow::bail!("--from-generation {name}: {} has no such generation (it has {})", dir.display(), if there.is_empty() { "none".into() } else { there.join(", ") });
            }
            g
        }
        None => resolve(dir)?,
    };
    let damaged = |e: CheckpointError| explain_damage(&path, e);
    let loaded = load(&path).map_err(damaged)?;
    let (mut agent, config, _) = loaded.agent(spec, None)?;
    agent.buffer = loaded.buffer(spec.obs_dim, spec.action_dim, config.common.buffer_size).map_err(damaged)?;
    let state = loaded.trainer_state().map_err(damaged)?;
    Ok((agent, config, state))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::config::Config;
    use crate::agent::fql::Fql;
    use crate::envs::point::PointReach;
    use crate::envs::Task;
    use crate::agent::online_agent::OnlineAgent;

    fn config() -> Config {
        let mut c = crate::test_support::point_config(16);
        c.common.batch_size = 8;
        c.common.buffer_size = 100;
        c.common.learning_starts = 10;
        c
    }

    /// An agent that has trained a few steps, checkpointed into `dir`.
    fn trained(dir: &Path) -> OnlineAgent {
        let c = config();
        let mut env = PointReach::new(20);
        let learner = Box::new(Fql::new(c.common.clone(), c.fql.clone(), 2, 2, 4).unwrap());
        let spec = env.spec().clone();
        let mut agent = OnlineAgent::new(learner, c.common.clone(), 2, &spec.action_low, &spec.action_high, 4);
        let mut obs = env.reset(0).unwrap();
        for _ in 0..30 {
            let d = agent.act(&obs, true).unwrap();
            let s = env.step(&d.env_action).unwrap();
            agent.observe(crate::agent::replay_buffer::Transition {
                obs: obs.iter().map(|&v| v as f32).collect(), action: d.action, reward: s.reward as f32,
                next_obs: s.obs.iter().map(|&v| v as f32).collect(), terminated: false, truncated: s.truncated,
            }).unwrap();
            obs = s.obs;
        }
        save(dir, crate::agent::Algo::Fql, &c, None, &mut agent, &[]).unwrap();
        agent
    }

    fn spec() -> crate::envs::TaskSpec {
        PointReach::new(20).spec().clone()
    }

    #[test]
    fn save_then_load_gives_identical_actions() {
        let dir = tempfile::tempdir().unwrap();
        let mut original = trained(dir.path());
        let (mut restored, config, algo) = restore_agent(dir.path(), &spec()).unwrap();
        assert_eq!((config, algo), (self::config(), crate::agent::Algo::Fql));
        assert_eq!(restored.env_steps, 30);
        for k in 0..5 {
            let obs = [0.3 * k as f64 - 0.6, 0.1];
            assert_eq!(original.act(&obs, false).unwrap(), restored.act(&obs, false).unwrap());
            assert_eq!(original.act(&obs, true).unwrap(), restored.act(&obs, true).unwrap());
        }
    }

    fn generation(dir: &Path) -> PathBuf {
        resolve(dir).unwrap()
    }

    #[test]
    fn truncated_or_altered_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        trained(dir.path());
        let model = generation(dir.path()).join(TENSORS);
        let bytes = std::fs::read(&model).unwrap();
        std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
        let e = load(dir.path()).err().unwrap().to_string();
        assert!(e.contains("corrupt") && e.contains("truncated or altered"), "{e}");
        let mut flipped = bytes.clone();
        flipped[bytes.len() - 3] ^= 0x40;
        std::fs::write(&model, &flipped).unwrap();
        assert!(matches!(load(dir.path()), Err(CheckpointError::Corrupt { .. })));
        std::fs::write(&model, &bytes).unwrap();
        load(dir.path()).unwrap();
        let manifest = generation(dir.path()).join(MANIFEST);
        std::fs::write(&manifest, "{ not json").unwrap();
        let e = load(dir.path()).err().unwrap().to_string();
        assert!(e.contains("manifest.json"), "{e}");
        let empty = tempfile::tempdir().unwrap();
        assert!(matches!(load(empty.path()), Err(CheckpointError::Missing(_))));
    }

    #[test]
    fn other_tasks_and_sizes_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        trained(dir.path());
        let mut other = spec();
        other.name = "Hopper-v4".into();
        let e = restore_agent(dir.path(), &other).err().unwrap().to_string();
        assert!(e.contains("trained on PointReach-v0, not Hopper-v4"), "{e}");
        let mut bigger = spec();
        bigger.obs_dim = 3;
        let e = restore_agent(dir.path(), &bigger).err().unwrap().to_string();
        assert!(e.contains("sizes 2/2"), "{e}");
        // A manifest edited to claim other sizes is caught by the tensors' shapes.
        let m = generation(dir.path()).join(MANIFEST);
        let text = std::fs::read_to_string(&m).unwrap().replace("\"obs_dim\": 2", "\"obs_dim\": 3");
        std::fs::write(&m, text).unwrap();
        let e = restore_agent(dir.path(), &bigger).err().unwrap().to_string();
        assert!(e.contains("shape"), "{e}");
    }

    #[test]
    fn an_interrupted_save_leaves_the_previous_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        trained(dir.path());
        let before = load(dir.path()).unwrap().manifest;
        // What a crash mid-write leaves: a partial generation that LATEST does not name.
        let partial = dir.path().join(".step-0000000099.partial-1");
        std::fs::create_dir(&partial).unwrap();
        std::fs::write(partial.join(TENSORS), b"half").unwrap();
        assert_eq!(load(dir.path()).unwrap().manifest, before);
        // The next save cleans it up.
        trained(dir.path());
        assert!(!partial.exists());
        load(dir.path()).unwrap();
    }
}
