//! `fql bench learn`: a declared grid of training runs (tasks × algorithms × seeds × steps, from a TOML file),
//! one `fql train` process per run and at most `jobs` at once, resumable: a finished run is kept, an
//! interrupted one continues from its checkpoint, a missing one starts.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use crate::agent::config::{override_key, Config};
use crate::agent::Algo;
use crate::envs::TaskChoice;

/// A grid file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    pub tasks: Vec<String>,
    pub algos: Vec<String>,
    pub seeds: Vec<u64>,
    pub steps: u64,
    /// Where the runs go, relative to [`runs_root`] (outside any checkout, so that a grid longer than one
    /// sitting survives a fresh clone) unless absolute; default the file's stem. Grids naming the same
    /// directory share the runs they have in common.
    #[serde(default)]
    pub out: Option<PathBuf>,
    /// `section.key=value` overrides given to every run.
    #[serde(default)]
    pub set: Vec<String>,
    /// A perturbation file (relative to the grid file) every run trains under: domain randomisation
    /// (`fql train --perturb`).
    #[serde(default)]
    pub perturb: Option<PathBuf>,
    /// The grid file's folder, against which a task file named relatively is found.
    #[serde(skip)]
    pub base: PathBuf,
}

/// One run of a grid.
#[derive(Debug, Clone, PartialEq)]
pub struct GridRun {
    /// A shipped task, or a task file (its path made absolute).
    pub task: TaskChoice,
    /// The task's name, which names the run's directory.
    pub task_name: String,
    pub algo: Algo,
    pub seed: u64,
    pub dir: PathBuf,
}

/// Where a run of the grid stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunState {
    Missing,
    /// Checkpointed at this many steps, short of the grid's.
    Partial(u64),
    Done,
}

impl Grid {
    pub fn load(path: &Path) -> Result<(Grid, PathBuf)> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read grid {}", path.display()))?;
        let mut grid: Grid = toml::from_str(&text).with_context(|| format!("grid {}", path.display()))?;
        grid.base = std::path::absolute(path)?.parent().map(Path::to_path_buf).unwrap_or_default();
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "grid".into());
        let out = runs_root().join(grid.out.clone().unwrap_or_else(|| PathBuf::from(stem)));
        grid.runs(&out)?;
        grid.check_overrides().with_context(|| format!("grid {}", path.display()))?;
        grid.perturbations().with_context(|| format!("grid {}", path.display()))?;
        Ok((grid, out))
    }

    /// The perturbation file, found against the grid file's folder, and what it says.
    pub fn perturbations(&self) -> Result<Option<(PathBuf, crate::envs::perturb::Perturbations)>> {
        let Some(file) = &self.perturb else { return Ok(None) };
        let file = self.base.join(file);
        let p = crate::envs::perturb::Perturbations::read(&file).map_err(anyhow::Error::msg)?;
        Ok(Some((file, p)))
    }

    /// The grid's overrides a run of `algo` is given: those it reads (a grid of several learners sets each
    /// one's section for its own runs, and FQL's warm-up in `[common]`).
    pub fn overrides_for(&self, algo: Algo) -> Vec<String> {
        self.set.iter().filter(|o| Config::ignored_by(algo, override_key(o)).is_none()).cloned().collect()
    }

    /// Refuses an override that would be silently dropped: one that no learner of the grid reads, or a shared
    /// one that a learner of the grid reads under its own key (`td3.learning_starts` for
    /// `common.learning_starts`) unless the grid sets that key too.
    pub fn check_overrides(&self) -> Result<()> {
        let algos: Vec<Algo> = self.algos.iter().map(|a| a.parse().map_err(anyhow::Error::msg)).collect::<Result<_>>()?;
        let keys: Vec<&str> = self.set.iter().map(|o| override_key(o)).collect();
        for key in &keys {
            if algos.iter().all(|&a| Config::ignored_by(a, key).is_some()) {
                bail!("set {key:?}: no learner of the grid ({}) reads it", self.algos.join(", "));
            }
            for &a in &algos {
                if let Some(own) = Config::own_key(a, key).filter(|own| !keys.contains(&own.as_str())) {
                    bail!("set {key:?} does not reach the grid's {a} runs, which read {own}: set {own} too");
                }
            }
        }
        Ok(())
    }

    /// Refuses a run directory that holds a run other than the one this grid would make there (another
    /// task, learner, seed or config, such as one of another grid sharing the directory): resuming it would
    /// silently train what the grid did not ask for.
    pub fn check_run(&self, r: &GridRun) -> Result<()> {
        let Ok(info) = crate::train::run_dir::RunInfo::load(&r.dir) else { return Ok(()) };
        let name = r.dir.display();
        if (info.algo, info.task.as_str(), info.seed) != (r.algo, r.task_name.as_str(), r.seed) {
            bail!("{name} holds a {} run of {} with seed {}, not the grid's {} run of {} with seed {}", info.algo, info.task, info.seed, r.algo, r.task_name, r.seed);
        }
        let ours = self.perturbations()?.map(|(_, p)| p);
        if info.perturb != ours {
            let shown = |p: &Option<crate::envs::perturb::Perturbations>| p.as_ref().map_or("none".into(), |p| p.summary());
            bail!("{name} holds a run trained under perturbations {}, not the grid's {}", shown(&info.perturb), shown(&ours));
        }
        let path = r.dir.join(crate::train::run_dir::CONFIG_FILE);
        let Ok(text) = std::fs::read_to_string(&path) else { return Ok(()) };
        let theirs = Config::parse(&text, &path.display().to_string(), &[])?;
        let ours = Config::for_task_named(&r.task_name, &self.overrides_for(r.algo))?;
        if theirs != ours {
            bail!("{name} holds a run made with another config than the grid's (set = {:?}): give the grid its own `out`, or move the run aside", self.set);
        }
        Ok(())
    }

    /// Refuses to add to a grid whose existing runs were made, in whole or in part, by another build (or by one
    /// that did not record itself): a table must compare settings, not builds, so a grid longer than one
    /// sitting goes on with the frozen copy of the binary that started it. `allow` (`--mixed-builds`) goes on
    /// anyway, and `fql report` then names each build.
    pub fn check_one_build(&self, out: &Path, allow: bool) -> Result<()> {
        let here = crate::provenance::BUILD_COMMIT;
        let mut others = Vec::new();
        for r in self.runs(out)? {
            let Ok(info) = crate::train::run_dir::RunInfo::load(&r.dir) else { continue };
            let name = crate::train::run_dir::run_name(&r.dir);
            if info.made_by.is_empty() {
                others.push(format!("{name} (a build that did not record itself)"));
            } else if let Some(m) = info.made_by.iter().find(|m| m.build != here) {
                others.push(format!("{name} (build {})", m.build));
            }
        }
        match (others.is_empty(), allow) {
            (true, _) => Ok(()),
            (false, true) => {
                tracing::warn!("mixing builds, as --mixed-builds asks: this is build {here}; {}", others.join(", "));
                Ok(())
            }
            (false, false) => bail!(
                "this is build {here}, but the grid's runs {} were made by another: a table must compare settings, not builds. \
                 Go on with the binary that made them (a frozen copy), or give --mixed-builds",
                others.join(", ")
            ),
        }
    }

    /// Every run, task by task, then algorithm, then seed; refuses unknown tasks and algorithms by name.
    pub fn runs(&self, out: &Path) -> Result<Vec<GridRun>> {
        if self.tasks.is_empty() || self.algos.is_empty() || self.seeds.is_empty() || self.steps == 0 {
            bail!("a grid needs at least one task, algorithm and seed, and steps > 0");
        }
        let mut runs = Vec::new();
        for t in &self.tasks {
            let (task, task_name) = self.task(t).with_context(|| format!("grid task {t:?}"))?;
            for a in &self.algos {
                let algo: Algo = a.parse().map_err(anyhow::Error::msg)?;
                for &seed in &self.seeds {
                    runs.push(GridRun { task: task.clone(), task_name: task_name.clone(), algo, seed, dir: out.join(format!("{task_name}-{algo}-s{seed}")) });
                }
            }
        }
        Ok(runs)
    }
}

impl Grid {
    /// A task as the grid names it: a shipped name, or a task file relative to the grid file, with its name.
    fn task(&self, t: &str) -> Result<(TaskChoice, String)> {
        Ok(match t.parse::<TaskChoice>()? {
            TaskChoice::Shipped(id) => (TaskChoice::Shipped(id), id.to_string()),
            TaskChoice::File(p) => {
                let p = self.base.join(p);
                let name = crate::envs::task_file::TaskDef::load(&p)?.name;
                (TaskChoice::File(p), name)
            }
        })
    }

    /// The grid file's text with each task file's path made absolute, for a copy read from elsewhere (the
    /// cluster's `RUNS/slurm/grid.toml`).
    pub fn text_with_absolute_tasks(path: &Path) -> Result<String> {
        let (grid, _) = Grid::load(path)?;
        let text = std::fs::read_to_string(path)?;
        let mut table: toml::Table = text.parse()?;
        let tasks: Vec<toml::Value> = grid.tasks.iter().map(|t| -> Result<toml::Value> {
            Ok(toml::Value::String(match grid.task(t)?.0 {
                TaskChoice::Shipped(id) => id.to_string(),
                TaskChoice::File(p) => p.display().to_string(),
            }))
        }).collect::<Result<_>>()?;
        table.insert("tasks".into(), toml::Value::Array(tasks));
        Ok(toml::to_string(&table)?)
    }
}

/// Where grids keep their runs by default: `$FQL_RUNS`, else `$XDG_CACHE_HOME/fql/runs`, else
/// `~/.cache/fql/runs` (beside the model files of `$FQL_MODELS`' default).
pub fn runs_root() -> PathBuf {
    if let Some(dir) = std::env::var_os("FQL_RUNS").filter(|d| !d.is_empty()) {
        return PathBuf::from(dir);
    }
    let cache = std::env::var_os("XDG_CACHE_HOME").map(PathBuf::from).filter(|p| p.is_absolute());
    let cache = cache.unwrap_or_else(|| PathBuf::from(std::env::var_os("HOME").unwrap_or_else(|| "/tmp".into())).join(".cache"));
    cache.join("fql").join("runs")
}

/// The step of a run directory's latest checkpoint, if it has one.
pub fn checkpointed_step(dir: &Path) -> Option<u64> {
    let latest = std::fs::read_to_string(dir.join("checkpoint/LATEST")).ok()?;
    latest.trim().strip_prefix("step-")?.parse().ok()
}

pub fn state(run: &GridRun, steps: u64) -> RunState {
    match checkpointed_step(&run.dir) {
        Some(s) if s >= steps => RunState::Done,
        Some(s) => RunState::Partial(s),
        None => RunState::Missing,
    }
}

/// The files of a run worth keeping in a repository: what it is, its config and its logs (not its checkpoint
/// or progress file). Enough for `fql report`, `fql view` and `fql report --mechanism`.
pub const SMALL_LOGS: [&str; 6] = [
    crate::train::run_dir::RUN_FILE,
    crate::train::run_dir::CONFIG_FILE,
    crate::train::run_dir::EVALUATIONS_FILE,
    crate::train::run_dir::EPISODES_FILE,
    crate::train::run_dir::LOSSES_FILE,
    crate::train::run_dir::ACTIONS_FILE,
];

/// What [`export`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Exported {
    /// The finished runs' copies, `dest/<run>`.
    pub runs: Vec<PathBuf>,
    /// Runs of the grid not finished yet, so not copied.
    pub unfinished: usize,
}

/// Copies the small logs ([`SMALL_LOGS`]) of every finished run of the grid to `dest/<run>/`, so that a
/// replaced machine loses only unfinished runs and `fql report` rebuilds the grid's tables from `dest` alone.
/// Unfinished runs are left out (only complete results are published). A copy already in `dest` that is of
/// another run (task, learner, seed or steps) is refused rather than overwritten.
pub fn export(grid: &Grid, out: &Path, dest: &Path) -> Result<Exported> {
    let mut exported = Exported { runs: Vec::new(), unfinished: 0 };
    for r in grid.runs(out)? {
        if state(&r, grid.steps) != RunState::Done {
            exported.unfinished += 1;
            continue;
        }
        let info = crate::train::run_dir::RunInfo::load(&r.dir)?;
        let to = dest.join(r.dir.file_name().expect("a run directory has a name"));
        if let Ok(there) = crate::train::run_dir::RunInfo::load(&to) {
            if (there.algo, &there.task, there.seed, there.steps) != (info.algo, &info.task, info.seed, info.steps) {
                bail!("{} already holds a {} run of {} with seed {} over {} steps, not {}'s", to.display(), there.algo, there.task, there.seed, there.steps, r.dir.display());
            }
        }
        std::fs::create_dir_all(&to).with_context(|| format!("cannot create {}", to.display()))?;
        for file in SMALL_LOGS {
            let from = r.dir.join(file);
            if from.exists() {
                std::fs::copy(&from, to.join(file)).with_context(|| format!("cannot copy {} to {}", from.display(), to.display()))?;
            }
        }
        exported.runs.push(to);
    }
    Ok(exported)
}

/// Where one run of a grid stands, from its files (whether or not a process is training it now).
#[derive(Debug, Clone, PartialEq)]
pub struct RunStatus {
    pub dir: PathBuf,
    /// The task's name.
    pub task: String,
    pub algo: Algo,
    pub state: RunState,
    /// The last step its losses log reached, and the steps/s it logged there.
    pub step: u64,
    pub steps_per_s: Option<f64>,
    /// The last evaluation: step and mean return.
    pub last_eval: Option<(u64, f64)>,
    /// Seconds to the grid's steps at the last logged rate.
    pub eta_s: Option<f64>,
    /// A process is training it now (its progress file is fresh).
    pub running: bool,
}

impl RunStatus {
    /// The run's name (its directory's).
    pub fn name(&self) -> String {
        crate::train::run_dir::run_name(&self.dir)
    }

    /// `done`, `running`, `partial` (stopped short of the grid's steps) or `missing`.
    pub fn state_name(&self) -> &'static str {
        match self.state {
            RunState::Done => "done",
            _ if self.running => "running",
            RunState::Partial(_) => "partial",
            RunState::Missing => "missing",
        }
    }

    /// One line: steps, steps/s, last evaluation, ETA.
    pub fn line(&self, total: u64) -> String {
        let sps = self.steps_per_s.map_or("-".into(), |v| format!("{v:.1}"));
        let eval = self.last_eval.map_or("-".into(), |(st, m)| format!("{m:.1} at {st}"));
        let eta = self.eta_s.map_or("-".into(), |e| crate::train::progress::clock(Duration::from_secs_f64(e)));
        format!("{:<28} {:>8} {:>8}/{total} {sps:>7} steps/s  eval {eval:<18} ETA {eta}", self.name(), self.state_name(), self.step)
    }
}

/// What is left of a grid: runs done of all, and the core time the rest needs — each unfinished run at its
/// own last rate, a run without one at the mean rate of the same task and algorithm's runs (`None` while some
/// task and algorithm has no rate yet).
pub fn remaining(statuses: &[RunStatus], steps: u64) -> (usize, usize, Option<f64>) {
    let done = statuses.iter().filter(|s| s.state == RunState::Done).count();
    let rate_of = |task: &str, algo: Algo| {
        let rates: Vec<f64> = statuses.iter().filter(|s| s.task == task && s.algo == algo).filter_map(|s| s.steps_per_s).collect();
        (!rates.is_empty()).then(|| rates.iter().sum::<f64>() / rates.len() as f64)
    };
    let left = statuses.iter().filter(|s| s.state != RunState::Done).map(|s| {
        s.eta_s.or_else(|| rate_of(&s.task, s.algo).map(|r| steps.saturating_sub(s.step) as f64 / r))
    });
    let total: Option<f64> = left.sum();
    (done, statuses.len(), total)
}

/// A progress file older than this is a run no process is training.
const STALE_AFTER_S: f64 = 30.0;

fn last_json_line(path: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines().rev().find_map(|l| serde_json::from_str(l).ok())
}

/// Every run's state, step, speed, last evaluation and time to go.
pub fn status(grid: &Grid, out: &Path) -> Result<Vec<RunStatus>> {
    Ok(grid
        .runs(out)?
        .into_iter()
        .map(|r| {
            let state = state(&r, grid.steps);
            let losses = last_json_line(&r.dir.join("losses.jsonl"));
            let step = losses.as_ref().and_then(|v| v.get("step")?.as_u64()).unwrap_or(0).max(checkpointed_step(&r.dir).unwrap_or(0));
            let steps_per_s = losses.as_ref().and_then(|v| v.get("steps_per_s")?.as_f64()).filter(|s| *s > 0.0);
            let last_eval = last_json_line(&r.dir.join("evaluations.jsonl")).and_then(|v| Some((v.get("step")?.as_u64()?, v.get("mean")?.as_f64()?)));
            // A fresh progress file is a run being trained, even just after a checkpoint or a losses line that
            // its last rewrite (every 2 s) has not caught up with.
            let live = crate::train::progress::ProgressFile::load(&r.dir.join(crate::train::progress::PROGRESS_FILE)).filter(|p| p.age_s() < STALE_AFTER_S);
            let running = state != RunState::Done && live.is_some();
            let (step, steps_per_s) = match &live {
                Some(p) => (p.step.max(step), Some(p.steps_per_s).filter(|s| *s > 0.0)),
                None => (step, steps_per_s),
            };
            let eta_s = match (state, &live) {
                (RunState::Done, _) => Some(0.0),
                // A live run's own estimate, from its training steps' rate (none yet during warm-up).
                (_, Some(p)) if running => p.eta_s,
                _ => steps_per_s.map(|s| grid.steps.saturating_sub(step) as f64 / s),
            };
            RunStatus { dir: r.dir, task: r.task_name, algo: r.algo, state, step, steps_per_s, last_eval, eta_s, running }
        })
        .collect())
}

/// Runs what is not done, `jobs` at a time, with `exe` (the `fql` binary); each run's output goes to
/// `train.log` in its directory. Fails, after the others finish, if any run failed.
pub fn run(exe: &Path, grid: &Grid, out: &Path, jobs: usize) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut queue: Vec<GridRun> = Vec::new();
    for r in grid.runs(out)? {
        grid.check_run(&r)?;
        match state(&r, grid.steps) {
            RunState::Done => tracing::info!("{}: done", r.dir.display()),
            _ => queue.push(r),
        }
    }
    tracing::info!("{} run(s) to train, {} at a time", queue.len(), jobs.max(1));
    queue.reverse();
    let mut running: Vec<(GridRun, Child)> = Vec::new();
    let (mut failed, mut stopped) = (Vec::new(), Vec::new());
    let mut lines = ProgressLines::new();
    while !queue.is_empty() || !running.is_empty() {
        lines.show(grid, out, running.iter().map(|(r, _)| r));
        while running.len() < jobs.max(1) {
            let Some(r) = queue.pop() else { break };
            let child = start(exe, grid, &r, None)?;
            running.push((r, child));
        }
        std::thread::sleep(Duration::from_millis(200));
        let mut i = 0;
        while i < running.len() {
            match running[i].1.try_wait()? {
                Some(status) => {
                    let (r, _) = running.remove(i);
                    if status.success() {
                        tracing::info!("{}: finished", r.dir.display());
                    } else if crate::train::interrupt::stopped_with_checkpoint(&status) {
                        let step = checkpointed_step(&r.dir).unwrap_or(0);
                        tracing::warn!("{}: stopped by a signal, checkpointed at step {step} ({status})", r.dir.display());
                        stopped.push(r.dir);
                    } else {
                        tracing::warn!("{}: failed ({status}); see {}", r.dir.display(), r.dir.join("train.log").display());
                        failed.push(r.dir);
                    }
                }
                None => i += 1,
            }
        }
    }
    lines.clear();
    if !failed.is_empty() {
        bail!("{} run(s) failed: {failed:?}", failed.len());
    }
    if !stopped.is_empty() {
        bail!("{} run(s) stopped by a signal before their end, each with a checkpoint: {stopped:?}; the same command resumes them", stopped.len());
    }
    Ok(())
}

/// One progress line per running run: redrawn in place on a terminal, logged every minute otherwise.
struct ProgressLines {
    bars: Option<(indicatif::MultiProgress, Vec<indicatif::ProgressBar>)>,
    last: Option<std::time::Instant>,
}

impl ProgressLines {
    fn new() -> ProgressLines {
        let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
        ProgressLines { bars: terminal.then(|| (indicatif::MultiProgress::new(), Vec::new())), last: None }
    }

    fn show<'a>(&mut self, grid: &Grid, out: &Path, running: impl Iterator<Item = &'a GridRun>) {
        let every = if self.bars.is_some() { Duration::from_secs(1) } else { Duration::from_secs(60) };
        if self.last.is_some_and(|t| t.elapsed() < every) {
            return;
        }
        self.last = Some(std::time::Instant::now());
        let dirs: Vec<&Path> = running.map(|r| r.dir.as_path()).collect();
        let Ok(all) = status(grid, out) else { return };
        let lines: Vec<String> = all.iter().filter(|s| dirs.contains(&s.dir.as_path())).map(|s| s.line(grid.steps)).collect();
        match &mut self.bars {
            Some((multi, bars)) => {
                while bars.len() < lines.len() {
                    let bar = multi.add(indicatif::ProgressBar::new_spinner());
                    bar.set_style(indicatif::ProgressStyle::with_template("{msg}").expect("template"));
                    bars.push(bar);
                }
                for (i, bar) in bars.iter().enumerate() {
                    bar.set_message(lines.get(i).cloned().unwrap_or_default());
                }
            }
            None => lines.iter().for_each(|l| tracing::info!("{l}")),
        }
    }

    fn clear(&mut self) {
        if let Some((multi, bars)) = &self.bars {
            bars.iter().for_each(|b| b.finish_and_clear());
            let _ = multi.clear();
        }
    }
}

/// Starts `fql train` for one run: resuming it from its checkpoint, else starting it (on `threads` compute
/// threads, default one), its output appended to `train.log` in its directory.
pub(crate) fn start(exe: &Path, grid: &Grid, r: &GridRun, threads: Option<usize>) -> Result<Child> {
    std::fs::create_dir_all(&r.dir)?;
    let log = std::fs::OpenOptions::new().create(true).append(true).open(r.dir.join("train.log"))?;
    let mut cmd = Command::new(exe);
    if let Some(k) = checkpointed_step(&r.dir) {
        tracing::info!("{}: resuming at step {k}", r.dir.display());
        cmd.args(["train", "--resume"]).arg(&r.dir).args(["--steps", &grid.steps.to_string()]);
    } else {
        tracing::info!("{}: starting", r.dir.display());
        cmd.args(["train", "--env", &r.task.to_string(), "--algo", r.algo.name(), "--seed", &r.seed.to_string()])
            .args(["--steps", &grid.steps.to_string(), "--out"])
            .arg(&r.dir);
        if let Some(t) = threads {
            cmd.args(["--threads", &t.to_string()]);
        }
        // A start that never reached a checkpoint has nothing to resume; it is kept beside the new one.
        if !crate::train::run_dir::run_contents(&r.dir).is_empty() {
            cmd.arg("--move-aside");
        }
        for s in grid.overrides_for(r.algo) {
            cmd.args(["--set", &s]);
        }
        if let Some((file, _)) = grid.perturbations()? {
            cmd.arg("--perturb").arg(file);
        }
    }
    cmd.stdout(log.try_clone()?).stderr(log).stdin(Stdio::null());
    cmd.spawn().with_context(|| format!("cannot start {}", exe.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::TaskId;

    #[test]
    fn a_grid_lists_its_runs_and_refuses_unknown_names() {
        let g: Grid = toml::from_str(r#"tasks = ["Hopper-v4"]
algos = ["fql", "td3"]
seeds = [0, 1]
steps = 1000"#).unwrap();
        let runs = g.runs(Path::new("o")).unwrap();
        assert_eq!(runs.len(), 4);
        assert_eq!(runs[1].dir, Path::new("o/Hopper-v4-fql-s1"));
        assert_eq!(state(&runs[0], 1000), RunState::Missing);
        let bad = Grid { algos: vec!["ppo".into()], ..g.clone() };
        assert!(bad.runs(Path::new("o")).unwrap_err().to_string().contains("ppo"));
        let bad = Grid { tasks: vec!["Pong".into()], ..g };
        assert!(format!("{:#}", bad.runs(Path::new("o")).unwrap_err()).contains("Pong"));
        assert!(toml::from_str::<Grid>("tasks = []\nalgos = []\nseeds = []\nsteps = 1\nextra = 1").is_err());
    }

    #[test]
    fn each_run_gets_the_overrides_its_learner_reads_and_nothing_is_dropped_silently() {
        let grid = |algos: &[&str], set: &[&str]| Grid {
            tasks: vec!["Hopper-v4".into()], algos: algos.iter().map(|a| a.to_string()).collect(), seeds: vec![0], steps: 10, out: None,
            set: set.iter().map(|s| s.to_string()).collect(), perturb: None, base: PathBuf::new(),
        };
        let g = grid(&["fql", "td3"], &["common.eval_every=5000", "common.learning_starts=5000", "td3.learning_starts=5000", "fql.beta=1"]);
        g.check_overrides().unwrap();
        assert_eq!(g.overrides_for(Algo::Fql), ["common.eval_every=5000", "common.learning_starts=5000", "fql.beta=1"]);
        assert_eq!(g.overrides_for(Algo::Td3), ["common.eval_every=5000", "td3.learning_starts=5000"]);
        // FQL's warm-up without TD3's would leave TD3 at its reference's 25 000 steps unsaid.
        let e = grid(&["fql", "td3"], &["common.learning_starts=5000"]).check_overrides().unwrap_err().to_string();
        assert!(e.contains("set td3.learning_starts too"), "{e}");
        let e = grid(&["td3"], &["fql.beta=1"]).check_overrides().unwrap_err().to_string();
        assert!(e.contains("no learner of the grid"), "{e}");
    }

    #[test]
    fn a_run_directory_holding_another_run_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let g = Grid { tasks: vec!["Hopper-v4".into()], algos: vec!["fql".into()], seeds: vec![0], steps: 10, out: None, set: vec!["fql.beta=1".into()], perturb: None, base: PathBuf::new() };
        let r = &g.runs(dir.path()).unwrap()[0];
        g.check_run(r).unwrap();
        std::fs::create_dir_all(&r.dir).unwrap();
        let info = crate::train::run_dir::RunInfo::new(Algo::Fql, "Hopper-v4", 0, 10, 1);
        info.save(&r.dir).unwrap();
        let ours = Config::for_task_with(TaskId::Hopper, &g.set).unwrap();
        std::fs::write(r.dir.join("config.toml"), ours.to_toml()).unwrap();
        g.check_run(r).unwrap();
        std::fs::write(r.dir.join("config.toml"), Config::for_task(TaskId::Hopper).to_toml()).unwrap();
        assert!(g.check_run(r).unwrap_err().to_string().contains("another config"));
        crate::train::run_dir::RunInfo { seed: 3, ..info }.save(&r.dir).unwrap();
        assert!(g.check_run(r).unwrap_err().to_string().contains("with seed 3"));
    }

    #[test]
    fn what_is_left_counts_missing_runs_at_their_siblings_rate() {
        let at = |algo: Algo, seed: u64, state: RunState, step: u64, rate: Option<f64>| RunStatus {
            dir: PathBuf::from(format!("Hopper-v4-{algo}-s{seed}")), task: "Hopper-v4".into(), algo, state, step,
            steps_per_s: rate, last_eval: None, eta_s: rate.map(|r| (1000 - step) as f64 / r).filter(|_| state != RunState::Done), running: false,
        };
        let mut runs = vec![
            at(Algo::Fql, 0, RunState::Done, 1000, Some(10.0)),
            at(Algo::Fql, 1, RunState::Partial(500), 500, Some(20.0)),
            at(Algo::Fql, 2, RunState::Missing, 0, None),
        ];
        // 500 steps at 20/s, then 1000 at the mean of 10 and 20.
        assert_eq!(remaining(&runs, 1000), (1, 3, Some(25.0 + 1000.0 / 15.0)));
        runs.push(at(Algo::Td3, 0, RunState::Missing, 0, None));
        assert_eq!(remaining(&runs, 1000), (1, 4, None), "no TD3 rate yet");
    }

    /// A run checkpointed at an evaluation a moment before its progress file was last rewritten is still
    /// running, not partial; a progress file gone stale is a run no process trains.
    #[test]
    fn a_run_whose_checkpoint_is_ahead_of_its_fresh_progress_file_is_running() {
        let dir = tempfile::tempdir().unwrap();
        let g: Grid = toml::from_str("tasks = [\"Hopper-v4\"]\nalgos = [\"fql\"]\nseeds = [0]\nsteps = 1000").unwrap();
        let run = &g.runs(dir.path()).unwrap()[0];
        std::fs::create_dir_all(run.dir.join("checkpoint")).unwrap();
        std::fs::write(run.dir.join("checkpoint/LATEST"), "step-0000000600").unwrap();
        let progress = |age_s: f64| {
            let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64();
            let p = crate::train::progress::ProgressFile { step: 590, total: Some(1000), steps_per_s: 20.0, last_return: None, last_eval: None, elapsed_s: 30.0, eta_s: Some(20.5), written: now - age_s };
            std::fs::write(run.dir.join(crate::train::progress::PROGRESS_FILE), serde_json::to_vec(&p).unwrap()).unwrap();
        };
        progress(1.0);
        let s = &status(&g, dir.path()).unwrap()[0];
        assert_eq!((s.state_name(), s.step, s.eta_s), ("running", 600, Some(20.5)));
        progress(STALE_AFTER_S + 5.0);
        let s = &status(&g, dir.path()).unwrap()[0];
        assert_eq!((s.state_name(), s.step), ("partial", 600));
    }

    #[test]
    fn a_grid_goes_on_only_with_the_build_that_made_its_runs() {
        use crate::provenance::MadeBy;
        let dir = tempfile::tempdir().unwrap();
        let g: Grid = toml::from_str("tasks = [\"Hopper-v4\"]\nalgos = [\"fql\"]\nseeds = [0, 1]\nsteps = 1000").unwrap();
        let runs = g.runs(dir.path()).unwrap();
        g.check_one_build(dir.path(), false).unwrap();
        let save = |r: &GridRun, made_by: Vec<MadeBy>| {
            std::fs::create_dir_all(&r.dir).unwrap();
            crate::train::run_dir::RunInfo { made_by, ..crate::train::run_dir::RunInfo::new(Algo::Fql, "Hopper-v4", r.seed, 1000, 1) }.save(&r.dir).unwrap();
        };
        save(&runs[0], vec![MadeBy::here(0)]);
        g.check_one_build(dir.path(), false).unwrap();
        save(&runs[1], vec![MadeBy::here(0), MadeBy { build: "0123456789ab".into(), ..MadeBy::here(500) }]);
        let e = g.check_one_build(dir.path(), false).unwrap_err().to_string();
        assert!(e.contains("Hopper-v4-fql-s1 (build 0123456789ab)") && e.contains("--mixed-builds"), "{e}");
        g.check_one_build(dir.path(), true).unwrap();
        save(&runs[1], vec![]);
        let e = g.check_one_build(dir.path(), false).unwrap_err().to_string();
        assert!(e.contains("Hopper-v4-fql-s1 (a build that did not record itself)"), "{e}");
    }

    /// Only finished runs are exported, with their small logs and nothing else; what `fql report` reads of the
    /// copy is what it reads of the run; a copy of another run in the way is refused.
    #[test]
    fn exporting_copies_the_finished_runs_small_logs_only() {
        let dir = tempfile::tempdir().unwrap();
        let (out, dest) = (dir.path().join("runs"), dir.path().join("results"));
        let g: Grid = toml::from_str("tasks = [\"Hopper-v4\"]\nalgos = [\"fql\"]\nseeds = [0, 1]\nsteps = 1000").unwrap();
        let runs = g.runs(&out).unwrap();
        for (r, at) in runs.iter().zip([1000, 600]) {
            std::fs::create_dir_all(r.dir.join("checkpoint/step-0000001000")).unwrap();
            std::fs::write(r.dir.join("checkpoint/LATEST"), format!("step-{at:010}")).unwrap();
            crate::train::run_dir::RunInfo::new(Algo::Fql, "Hopper-v4", r.seed, 1000, 1).save(&r.dir).unwrap();
            std::fs::write(r.dir.join("config.toml"), Config::for_task(TaskId::Hopper).to_toml()).unwrap();
            std::fs::write(r.dir.join("evaluations.jsonl"), "{\"step\":1000,\"mean\":12.5,\"returns\":[12.5]}\n").unwrap();
            std::fs::write(r.dir.join("losses.jsonl"), "").unwrap();
            std::fs::write(r.dir.join(crate::train::progress::PROGRESS_FILE), "{}").unwrap();
        }
        let e = export(&g, &out, &dest).unwrap();
        assert_eq!(e, Exported { runs: vec![dest.join("Hopper-v4-fql-s0")], unfinished: 1 });
        let mut copied: Vec<String> = std::fs::read_dir(&e.runs[0]).unwrap().map(|f| f.unwrap().file_name().to_string_lossy().into_owned()).collect();
        copied.sort();
        assert_eq!(copied, ["config.toml", "evaluations.jsonl", "losses.jsonl", "run.json"]);
        let (original, copy) = (super::super::report::load_run(&runs[0].dir).unwrap(), super::super::report::load_run(&e.runs[0]).unwrap());
        assert!(copy.complete());
        assert_eq!((copy.evaluations, copy.info), (original.evaluations, original.info));
        // Again: the same copy, refreshed.
        assert_eq!(export(&g, &out, &dest).unwrap().runs.len(), 1);
        crate::train::run_dir::RunInfo::new(Algo::Fql, "Hopper-v4", 7, 1000, 1).save(&dest.join("Hopper-v4-fql-s0")).unwrap();
        assert!(export(&g, &out, &dest).unwrap_err().to_string().contains("with seed 7"));
    }
}
