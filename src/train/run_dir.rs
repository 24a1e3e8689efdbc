//! A run directory: what a run is (`run.json`), its JSON-lines logs and what it ends with. The trainer and
//! its drivers write here; `fql report`, `fql bench learn --status` and the tests read it back.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::agent::Algo;
use crate::telemetry::{CriticError, Friction};

pub const RUN_FILE: &str = "run.json";
pub const CONFIG_FILE: &str = "config.toml";
pub const EVALUATIONS_FILE: &str = "evaluations.jsonl";
pub const EPISODES_FILE: &str = "episodes.jsonl";
pub const LOSSES_FILE: &str = "losses.jsonl";
/// The run's checkpoint generations (see `checkpoint`).
pub const CHECKPOINT_DIR: &str = "checkpoint";

/// What a run is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    pub algo: Algo,
    pub task: String,
    pub seed: u64,
    pub steps: u64,
    pub threads: usize,
    pub fql_version: String,
    /// Checkpoint every this many steps besides every evaluation (none: at evaluations only).
    #[serde(default)]
    pub checkpoint_every: Option<u64>,
    /// The recording an offline run trains from (its steps are then gradient steps, no environment steps).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub offline: Option<PathBuf>,
    /// The precision the learner's products ran in and their kernels, as resolved on the machine that
    /// created the run (filled in when the trainer is created).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<crate::agent::matmul::Resolved>,
}

impl RunInfo {
    /// A run of `steps` steps of `algo` on `task` made by this build, checkpointed at evaluations only.
    pub fn new(algo: Algo, task: &str, seed: u64, steps: u64, threads: usize) -> RunInfo {
        RunInfo {
            algo,
            task: task.to_string(),
            seed,
            steps,
            threads,
            fql_version: env!("CARGO_PKG_VERSION").into(),
            checkpoint_every: None,
            offline: None,
            precision: None,
        }
    }

    /// The `run.json` of the run directory `dir`.
    pub fn load(dir: &Path) -> Result<RunInfo> {
        let path = dir.join(RUN_FILE);
        let bytes = std::fs::read(&path).with_context(|| format!("{} is not a run directory", dir.display()))?;
        serde_json::from_slice(&bytes).with_context(|| format!("cannot parse {}", path.display()))
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        crate::atomic_file::write_atomically(&dir.join(RUN_FILE), &serde_json::to_vec_pretty(self)?)
            .with_context(|| format!("cannot write {}", dir.join(RUN_FILE).display()))
    }
}

/// One evaluation, as `evaluations.jsonl` holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub step: u64,
    pub mean: f64,
    pub returns: Vec<f64>,
    /// Each episode's length in steps, in the order of `returns` (runs made before it was logged have none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lengths: Vec<u64>,
    /// The friction-angle diagnostic (algorithm §8), where the run measures it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub friction: Option<Friction>,
    /// The critic's error against true returns (algorithm §8), every learner, where the run measures it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic: Option<CriticError>,
}

/// What a finished run leaves.
pub struct RunSummary {
    pub evaluations: Vec<Evaluation>,
    pub episodes: u64,
    pub checkpoint: PathBuf,
}

/// Appends JSON lines to a file, flushing each so a killed run loses at most the line being written.
struct JsonLines(std::io::BufWriter<std::fs::File>);

impl JsonLines {
    fn create(path: &Path) -> Result<JsonLines> {
        let f = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        Ok(JsonLines(std::io::BufWriter::new(f)))
    }

    /// Reopens a log for appending after dropping the lines of steps past `step` (a resumed run writes them
    /// again) and any partial last line a killed run left.
    fn reopen_at(path: &Path, step: u64) -> Result<JsonLines> {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        let kept: String = text
            .lines()
            .filter(|l| serde_json::from_str::<serde_json::Value>(l).ok().and_then(|v| v.get("step")?.as_u64()).is_some_and(|s| s <= step))
            .map(|l| format!("{l}\n"))
            .collect();
        crate::atomic_file::write_atomically(path, kept.as_bytes()).with_context(|| format!("cannot rewrite {}", path.display()))?;
        let f = std::fs::OpenOptions::new().append(true).open(path).with_context(|| format!("cannot open {}", path.display()))?;
        Ok(JsonLines(std::io::BufWriter::new(f)))
    }

    fn write(&mut self, value: &impl Serialize) -> Result<()> {
        serde_json::to_writer(&mut self.0, value)?;
        self.0.write_all(b"\n")?;
        self.0.flush()?;
        Ok(())
    }
}

/// The run directory's three logs, written as the trainer's events happen.
pub struct RunLogs {
    evaluations: JsonLines,
    episodes: JsonLines,
    losses: JsonLines,
}

impl RunLogs {
    /// Empty logs in `dir`.
    pub fn create(dir: &Path) -> Result<RunLogs> {
        Ok(RunLogs {
            evaluations: JsonLines::create(&dir.join(EVALUATIONS_FILE))?,
            episodes: JsonLines::create(&dir.join(EPISODES_FILE))?,
            losses: JsonLines::create(&dir.join(LOSSES_FILE))?,
        })
    }

    /// The logs of `dir` cut back to what a checkpoint at `step` had seen, reopened for appending.
    pub fn reopen_at(dir: &Path, step: u64) -> Result<RunLogs> {
        Ok(RunLogs {
            evaluations: JsonLines::reopen_at(&dir.join(EVALUATIONS_FILE), step)?,
            episodes: JsonLines::reopen_at(&dir.join(EPISODES_FILE), step)?,
            losses: JsonLines::reopen_at(&dir.join(LOSSES_FILE), step)?,
        })
    }

    pub fn episode(&mut self, step: u64, episode: u64, ret: f64, length: u64, stream: usize) -> Result<()> {
        self.episodes.write(&serde_json::json!({"step": step, "episode": episode, "return": ret, "length": length, "stream": stream}))
    }

    /// One line of loss means over the last window, with the window's speed.
    pub fn losses(&mut self, step: u64, means: &[(String, f64)], steps_per_s: f64) -> Result<()> {
        let mut line: serde_json::Map<String, serde_json::Value> = means.iter().map(|(n, v)| (n.clone(), serde_json::json!(v))).collect();
        line.insert("step".into(), step.into());
        line.insert("steps_per_s".into(), serde_json::json!(steps_per_s));
        self.losses.write(&line)
    }

    pub fn evaluation(&mut self, e: &Evaluation) -> Result<()> {
        self.evaluations.write(e)
    }
}
