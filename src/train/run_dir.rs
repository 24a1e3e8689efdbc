//! A run directory: what a run is (`run.json`), its JSON-lines logs and what it ends with. The trainer and
//! its drivers write here; `fql report`, `fql bench learn --status` and the tests read it back.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::agent::Algo;
use crate::provenance::MadeBy;
pub use crate::telemetry::ActionHistograms;
use crate::telemetry::{CriticError, Friction};

pub const RUN_FILE: &str = "run.json";
pub const CONFIG_FILE: &str = "config.toml";
pub const EVALUATIONS_FILE: &str = "evaluations.jsonl";
pub const EPISODES_FILE: &str = "episodes.jsonl";
pub const LOSSES_FILE: &str = "losses.jsonl";
/// FQL's buffer actions against their background vectors (the paper's Figure 5), as histograms per action
/// dimension every `telemetry.action_sample_every` steps.
pub const ACTIONS_FILE: &str = "actions.jsonl";
/// The run's checkpoint generations (see `checkpoint`).
pub const CHECKPOINT_DIR: &str = "checkpoint";

/// What a run is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    pub algo: Algo,
    /// The task's name.
    pub task: String,
    /// The task as the run opens it again: a task file's text and path, the compiled model's hash (absent in
    /// runs made before task files, which name a shipped task).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task_record: Option<crate::envs::TaskRecord>,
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
    pub precision: Option<crate::nn::matmul::Resolved>,
    /// Which build on which machine trained it, from which step: one entry from step 0, and one more for
    /// each resume by another build or on another machine. Empty in runs made before it was recorded.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub made_by: Vec<MadeBy>,
    /// The perturbations its training episodes ran under (`fql train --perturb`; domain randomisation).
    /// Evaluation runs on the task as it is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perturb: Option<crate::envs::perturb::Perturbations>,
}

impl RunInfo {
    /// A run of `steps` steps of `algo` on `task` made by this build, checkpointed at evaluations only.
    pub fn new(algo: Algo, task: &str, seed: u64, steps: u64, threads: usize) -> RunInfo {
        RunInfo {
            algo,
            task: task.to_string(),
            task_record: None,
            seed,
            steps,
            threads,
            fql_version: env!("CARGO_PKG_VERSION").into(),
            checkpoint_every: None,
            offline: None,
            precision: None,
            made_by: vec![MadeBy::here(0)],
            perturb: None,
        }
    }

    /// A run on the task `record` names (its name and the record kept).
    pub fn on_task(algo: Algo, record: &crate::envs::TaskRecord, seed: u64, steps: u64, threads: usize) -> RunInfo {
        RunInfo { task_record: Some(record.clone()), ..RunInfo::new(algo, &record.name, seed, steps, threads) }
    }

    /// The run's task as recorded (a run made before task files: the shipped task it names, opened).
    pub fn task_record(&self) -> Result<crate::envs::TaskRecord> {
        match &self.task_record {
            Some(r) => Ok(r.clone()),
            None => Ok(crate::envs::TaskChoice::Shipped(self.task.parse()?).record()?),
        }
    }

    /// The options its training task is opened with.
    pub fn training_task_options(&self) -> crate::envs::TaskOptions {
        crate::envs::TaskOptions { perturb: self.perturb.clone(), ..Default::default() }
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

/// What `--resume` was given besides the run: what may change on resume (a longer run, threads, the
/// checkpoint cadence) and what, given again, must be the run's own (its seed and offline source).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Resume {
    pub steps: Option<u64>,
    pub threads: Option<usize>,
    pub checkpoint_every: Option<u64>,
    pub seed: Option<u64>,
    pub offline: Option<PathBuf>,
    /// Resume from this older generation (`step-N`) instead of the newest: the newer ones are set aside,
    /// and what the run logged after step N is dropped.
    pub from_generation: Option<String>,
}

impl RunInfo {
    /// Applies what a resume may change, refusing what it cannot; `checkpoint_step` is where the run's latest
    /// checkpoint stands. Returns each change made, as `what old -> new`.
    pub fn apply_resume(&mut self, r: &Resume, checkpoint_step: u64) -> Result<Vec<String>> {
        if let Some(seed) = r.seed.filter(|&s| s != self.seed) {
            anyhow::bail!("--seed {seed}: the run was made with seed {}, and a resumed run keeps its seed (start a new run for another)", self.seed);
        }
        if let Some(path) = &r.offline {
            let same = |a: &Path, b: &Path| a == b || std::fs::canonicalize(a).ok().is_some_and(|a| std::fs::canonicalize(b).ok() == Some(a));
            match &self.offline {
                Some(own) if same(own, path) => {}
                Some(own) => anyhow::bail!("--offline {}: the run trains from {}, and a resumed run keeps its recording", path.display(), own.display()),
                None => anyhow::bail!("--offline {}: the run trains online, and a resumed run cannot switch to a recording", path.display()),
            }
        }
        if let Some(steps) = r.steps.filter(|&s| s < checkpoint_step) {
            anyhow::bail!("--steps {steps}: the run's latest checkpoint is at step {checkpoint_step}, and a resumed run cannot end before it (give at least {checkpoint_step})");
        }
        if r.threads == Some(0) || r.checkpoint_every == Some(0) {
            anyhow::bail!("--threads and --checkpoint-every take a positive number");
        }
        let mut changes = Vec::new();
        if let Some(steps) = r.steps.filter(|&s| s != self.steps) {
            changes.push(format!("steps {} -> {steps}", self.steps));
            self.steps = steps;
        }
        if let Some(threads) = r.threads.filter(|&t| t != self.threads) {
            changes.push(format!("threads {} -> {threads}", self.threads));
            self.threads = threads;
        }
        if let Some(every) = r.checkpoint_every.filter(|&e| Some(e) != self.checkpoint_every) {
            let old = self.checkpoint_every.map_or("evaluations only".to_string(), |e| e.to_string());
            changes.push(format!("checkpoint_every {old} -> {every}"));
            self.checkpoint_every = Some(every);
        }
        let here = MadeBy::here(checkpoint_step);
        if !self.made_by.last().is_some_and(|m| m.same_maker(&here)) {
            let before = self.made_by.last().map_or("a build not recorded".to_string(), |m| m.to_string());
            changes.push(format!("made by {before} -> {here} from step {checkpoint_step}"));
            self.made_by.push(here);
        }
        Ok(changes)
    }
}

/// What a run directory holds once a run has started in it; any one of them makes it a run (a grid's
/// `train.log` or a progress file alone do not).
const RUN_CONTENTS: [&str; 7] = [RUN_FILE, CONFIG_FILE, EVALUATIONS_FILE, EPISODES_FILE, LOSSES_FILE, ACTIONS_FILE, CHECKPOINT_DIR];

/// The files of a run found in `dir` (none: nothing a new run would overwrite).
pub fn run_contents(dir: &Path) -> Vec<&'static str> {
    RUN_CONTENTS.into_iter().filter(|name| dir.join(name).exists()).collect()
}

/// Refuses to start a new run in `dir` where a run already is: a new run would empty its logs and mix its
/// checkpoints with the old ones.
pub fn refuse_existing(dir: &Path) -> Result<()> {
    let found = run_contents(dir);
    if found.is_empty() {
        return Ok(());
    }
    anyhow::bail!(
        "{} already holds a run ({}): continue it with --resume {}, or give --move-aside to keep it under another name and start anew",
        dir.display(),
        found.join(", "),
        dir.display()
    )
}

/// A run's name: its directory's (`Hopper-v4-fql-s0`), empty for a path without one.
pub fn run_name(dir: &Path) -> String {
    dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Renames a run in `dir` to the first free `DIR.old-N` so that a new run can start there; returns where it
/// went (none: `dir` held no run).
pub fn move_aside(dir: &Path) -> Result<Option<PathBuf>> {
    if run_contents(dir).is_empty() {
        return Ok(None);
    }
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
    let aside = (1..).map(|n| dir.with_file_name(format!("{name}.old-{n}"))).find(|p| !p.exists()).expect("a free name");
    std::fs::rename(dir, &aside).with_context(|| format!("cannot move {} aside to {}", dir.display(), aside.display()))?;
    tracing::info!("moved the run in {} aside to {}", dir.display(), aside.display());
    Ok(Some(aside))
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

/// One training episode, as `episodes.jsonl` holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLine {
    pub episode: u64,
    pub length: u64,
    #[serde(rename = "return")]
    pub ret: f64,
    /// The environment step it ended at.
    pub step: u64,
    /// The simulator it ran on (one per stream; 0 in-process and in logs older than several simulators).
    #[serde(default)]
    pub stream: usize,
}

/// One line of `losses.jsonl`: the loss means of a window of training steps and the window's speed (`null`
/// where a value was not finite).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LossesLine {
    pub step: u64,
    pub steps_per_s: Option<f64>,
    #[serde(flatten)]
    pub means: std::collections::BTreeMap<String, Option<f64>>,
}

/// Every line of a JSON-lines log. A run killed mid-write leaves at most a partial last line, which is
/// skipped; any other line that does not parse is an error naming the file and line.
pub fn read_json_lines<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let mut out = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        match serde_json::from_str::<T>(line) {
            Ok(v) => out.push(v),
            Err(_) if i + 1 == lines.len() && !text.ends_with('\n') => break,
            Err(e) => anyhow::bail!("{} line {}: {e}", path.display(), i + 1),
        }
    }
    Ok(out)
}

/// [`read_json_lines`] of a log a run may not have written (a baseline's `actions.jsonl`, a run that has not
/// evaluated yet): none is no lines.
pub fn read_json_lines_if_written<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    if path.exists() { read_json_lines(path) } else { Ok(Vec::new()) }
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

/// The run directory's logs, written as the trainer's events happen.
pub struct RunLogs {
    evaluations: JsonLines,
    episodes: JsonLines,
    losses: JsonLines,
    actions: JsonLines,
}

impl RunLogs {
    /// Empty logs in `dir`.
    pub fn create(dir: &Path) -> Result<RunLogs> {
        Ok(RunLogs {
            evaluations: JsonLines::create(&dir.join(EVALUATIONS_FILE))?,
            episodes: JsonLines::create(&dir.join(EPISODES_FILE))?,
            losses: JsonLines::create(&dir.join(LOSSES_FILE))?,
            actions: JsonLines::create(&dir.join(ACTIONS_FILE))?,
        })
    }

    /// The logs of `dir` cut back to what a checkpoint at `step` had seen, reopened for appending.
    pub fn reopen_at(dir: &Path, step: u64) -> Result<RunLogs> {
        Ok(RunLogs {
            evaluations: JsonLines::reopen_at(&dir.join(EVALUATIONS_FILE), step)?,
            episodes: JsonLines::reopen_at(&dir.join(EPISODES_FILE), step)?,
            losses: JsonLines::reopen_at(&dir.join(LOSSES_FILE), step)?,
            actions: JsonLines::reopen_at(&dir.join(ACTIONS_FILE), step)?,
        })
    }

    pub fn episode(&mut self, step: u64, episode: u64, ret: f64, length: u64, stream: usize) -> Result<()> {
        self.episodes.write(&EpisodeLine { episode, length, ret, step, stream })
    }

    /// One line of loss means over the last window, with the window's speed.
    pub fn losses(&mut self, step: u64, means: &[(String, f64)], steps_per_s: f64) -> Result<()> {
        let means = means.iter().map(|(n, v)| (n.clone(), v.is_finite().then_some(*v))).collect();
        self.losses.write(&LossesLine { step, steps_per_s: steps_per_s.is_finite().then_some(steps_per_s), means })
    }

    pub fn evaluation(&mut self, e: &Evaluation) -> Result<()> {
        self.evaluations.write(e)
    }

    pub fn actions(&mut self, h: &ActionHistograms) -> Result<()> {
        self.actions.write(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resume_by_another_build_or_machine_is_recorded_from_its_step() {
        let mut info = RunInfo::new(Algo::Fql, "Hopper-v4", 0, 1000, 1);
        assert_eq!(info.made_by, [MadeBy::here(0)]);
        assert!(info.apply_resume(&Resume::default(), 600).unwrap().is_empty(), "the same build here: nothing to add");
        info.made_by[0].build = "0123456789ab".into();
        let changes = info.apply_resume(&Resume::default(), 600).unwrap();
        assert_eq!(changes, [format!("made by build 0123456789ab on {} -> {} from step 600", crate::provenance::cpu_model(), MadeBy::here(600))]);
        assert_eq!(info.made_by[1], MadeBy::here(600));
        let old = RunInfo { made_by: vec![], ..info };
        let round: RunInfo = serde_json::from_slice(&serde_json::to_vec(&old).unwrap()).unwrap();
        assert!(round.made_by.is_empty() && !serde_json::to_string(&old).unwrap().contains("made_by"), "older runs read and write as before");
    }

    #[test]
    fn log_lines_read_back_as_written_and_only_a_cut_off_last_line_is_forgiven() {
        let dir = tempfile::tempdir().unwrap();
        let mut logs = RunLogs::create(dir.path()).unwrap();
        logs.episode(1000, 0, -3.5, 1000, 0).unwrap();
        logs.losses(1000, &[("critic".into(), 2.0), ("actor".into(), f64::NAN)], f64::INFINITY).unwrap();
        drop(logs);
        let episodes: Vec<EpisodeLine> = read_json_lines(&dir.path().join(EPISODES_FILE)).unwrap();
        assert_eq!(episodes, [EpisodeLine { episode: 0, length: 1000, ret: -3.5, step: 1000, stream: 0 }]);
        let path = dir.path().join(LOSSES_FILE);
        let losses: Vec<LossesLine> = read_json_lines(&path).unwrap();
        assert_eq!((losses[0].step, losses[0].steps_per_s), (1000, None), "not finite: null");
        assert_eq!(losses[0].means, [("actor".to_string(), None), ("critic".to_string(), Some(2.0))].into_iter().collect());

        let whole = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, format!("{whole}{{\"step\": 20")).unwrap();
        assert_eq!(read_json_lines::<LossesLine>(&path).unwrap().len(), 1, "a run killed mid-write");
        // A bad line that was written whole is no crash's doing, last or not.
        for text in [format!("{whole}{{\"step\": \"x\"}}\n"), format!("{{}}\n{whole}")] {
            std::fs::write(&path, text).unwrap();
            let e = read_json_lines::<LossesLine>(&path).unwrap_err().to_string();
            assert!(e.contains("losses.jsonl line"), "{e}");
        }
        assert!(read_json_lines::<LossesLine>(&dir.path().join("none.jsonl")).unwrap_err().to_string().contains("cannot read"));
    }

    #[test]
    fn a_run_is_refused_or_moved_aside_whole_and_an_empty_directory_is_not_a_run() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("r");
        refuse_existing(&run).unwrap();
        std::fs::create_dir(&run).unwrap();
        // What a grid writes before the run starts is not a run.
        std::fs::write(run.join("train.log"), "x").unwrap();
        refuse_existing(&run).unwrap();
        std::fs::write(run.join(EVALUATIONS_FILE), "{}\n").unwrap();
        let e = refuse_existing(&run).unwrap_err().to_string();
        assert!(e.contains(EVALUATIONS_FILE) && e.contains("--resume") && e.contains("--move-aside"), "{e}");
        assert_eq!(move_aside(&run).unwrap(), Some(dir.path().join("r.old-1")));
        assert!(!run.exists());
        assert_eq!(std::fs::read_to_string(dir.path().join("r.old-1").join(EVALUATIONS_FILE)).unwrap(), "{}\n");
        std::fs::create_dir(&run).unwrap();
        std::fs::write(run.join(RUN_FILE), "{}").unwrap();
        assert_eq!(move_aside(&run).unwrap(), Some(dir.path().join("r.old-2")), "the first free name");
        assert_eq!(move_aside(&run).unwrap(), None);
    }

    #[test]
    fn a_resume_changes_what_may_change_and_refuses_the_rest() {
        let mut info = RunInfo::new(Algo::Fql, "Hopper-v4", 3, 1000, 1);
        let refused = |info: &mut RunInfo, r: Resume| info.apply_resume(&r, 600).unwrap_err().to_string();
        assert!(refused(&mut info, Resume { steps: Some(500), ..Resume::default() }).contains("give at least 600"));
        assert!(refused(&mut info, Resume { seed: Some(4), ..Resume::default() }).contains("seed 3"));
        assert!(refused(&mut info, Resume { offline: Some("a.mcap".into()), ..Resume::default() }).contains("trains online"));
        assert!(refused(&mut info, Resume { threads: Some(0), ..Resume::default() }).contains("positive"));
        assert_eq!(info, RunInfo::new(Algo::Fql, "Hopper-v4", 3, 1000, 1), "a refusal changes nothing");
        assert!(info.apply_resume(&Resume { seed: Some(3), steps: Some(1000), threads: Some(1), ..Resume::default() }, 600).unwrap().is_empty());
        let changes = info.apply_resume(&Resume { steps: Some(600), threads: Some(2), checkpoint_every: Some(50), ..Resume::default() }, 600).unwrap();
        assert_eq!(changes, ["steps 1000 -> 600", "threads 1 -> 2", "checkpoint_every evaluations only -> 50"]);
        assert_eq!((info.steps, info.threads, info.checkpoint_every), (600, 2, Some(50)));
    }
}
