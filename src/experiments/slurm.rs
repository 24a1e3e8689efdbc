//! `fql bench learn GRID --slurm`: a grid's unfinished runs as one Slurm job array, one array task per run,
//! each running the same `fql train` (start or `--resume`) a local grid runs, on the shared filesystem's run
//! directories. Preemption and requeueing lose nothing: the batch script asks for SIGTERM before the time
//! limit and `--requeue`; on SIGTERM the task stops its `fql train` at the next step with a checkpoint
//! (`train::interrupt`), requeues itself when Slurm is not already doing so, and the requeued task resumes
//! from that checkpoint, bit-identically.
//!
//! Everything the cluster needs lives in `RUNS/slurm/`: the grid file the tasks read (`grid.toml`), each
//! submission's batch script and its job id (`submissions.jsonl`), and the tasks' logs (`logs/`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use anyhow::{bail, Context, Result};

use super::grid::{self, Grid, GridRun, RunState};

/// What a cluster user passes to `sbatch`, written into the batch script.
#[derive(Debug, Clone, Default)]
pub struct SlurmOptions {
    /// At most this many array tasks run at once (`--array=…%N`).
    pub jobs: Option<usize>,
    /// Compute threads of each run, and the task's `--cpus-per-task`.
    pub threads: usize,
    pub partition: Option<String>,
    /// `--time`, e.g. `12:00:00` or `2-00:00:00`.
    pub time: Option<String>,
    pub account: Option<String>,
    pub qos: Option<String>,
    /// `--mem`, e.g. `8G`.
    pub mem: Option<String>,
    /// Further `sbatch` options, each as one `#SBATCH` line (e.g. `--constraint=amx`).
    pub extra: Vec<String>,
    /// Seconds before the time limit the task is sent SIGTERM (`--signal=B:TERM@S`).
    pub signal_before_s: u64,
}

/// One submission of a grid: its job id and the runs (grid indices) it holds.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct Submission {
    job: String,
    indices: Vec<usize>,
}

pub fn dir(out: &Path) -> PathBuf {
    out.join("slurm")
}

fn log_of(out: &Path, job: &str, index: usize) -> PathBuf {
    dir(out).join("logs").join(format!("{job}_{index}.log"))
}

/// The batch script of an array over `indices` (of the grid's runs), run by `exe` from `RUNS/slurm/grid.toml`.
pub fn batch_script(exe: &Path, out: &Path, name: &str, indices: &[usize], opts: &SlurmOptions) -> String {
    let array = ranges(indices);
    let cap = opts.jobs.map(|n| format!("%{n}")).unwrap_or_default();
    let mut lines = vec![
        "#!/bin/bash".to_string(),
        format!("# fql bench learn --slurm: one array task per run of {name}; each resumes its run directory if it holds a checkpoint."),
        format!("#SBATCH --job-name=fql-{name}"),
        format!("#SBATCH --array={array}{cap}"),
        "#SBATCH --ntasks=1".into(),
        format!("#SBATCH --cpus-per-task={}", opts.threads),
        "#SBATCH --requeue".into(),
        "#SBATCH --open-mode=append".into(),
        format!("#SBATCH --signal=B:TERM@{}", opts.signal_before_s),
        format!("#SBATCH --output={}/logs/%A_%a.log", dir(out).display()),
    ];
    for (flag, value) in [("partition", &opts.partition), ("time", &opts.time), ("account", &opts.account), ("qos", &opts.qos), ("mem", &opts.mem)] {
        if let Some(v) = value {
            lines.push(format!("#SBATCH --{flag}={v}"));
        }
    }
    lines.extend(opts.extra.iter().map(|a| format!("#SBATCH {a}")));
    // exec: the signal Slurm sends the batch shell reaches the task's own process.
    lines.push(format!(
        "exec {} bench learn {} --runs {} --slurm-task \"$SLURM_ARRAY_TASK_ID\" --threads {}",
        shell_quote(&exe.display().to_string()),
        shell_quote(&dir(out).join("grid.toml").display().to_string()),
        shell_quote(&out.display().to_string()),
        opts.threads
    ));
    lines.join("\n") + "\n"
}

/// Array indices as sbatch writes them: runs of consecutive ones as `a-b` (`0-3,5,7-9`).
fn ranges(indices: &[usize]) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut i = 0;
    while i < indices.len() {
        let mut j = i;
        while j + 1 < indices.len() && indices[j + 1] == indices[j] + 1 {
            j += 1;
        }
        parts.push(if j > i { format!("{}-{}", indices[i], indices[j]) } else { indices[i].to_string() });
        i = j + 1;
    }
    parts.join(",")
}

fn shell_quote(s: &str) -> String {
    if s.chars().all(|c| c.is_ascii_alphanumeric() || "/._-+=:,".contains(c)) {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

fn submissions(out: &Path) -> Vec<Submission> {
    std::fs::read_to_string(dir(out).join("submissions.jsonl"))
        .map(|t| t.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
        .unwrap_or_default()
}

/// What Slurm says of the grid's array tasks still in its queue: grid index → state (`PENDING`, `RUNNING`,
/// `REQUEUED`, ...). Empty if none is.
pub fn queued(out: &Path) -> Result<HashMap<usize, String>> {
    let subs = submissions(out);
    if subs.is_empty() {
        return Ok(HashMap::new());
    }
    let jobs: Vec<&str> = subs.iter().map(|s| s.job.as_str()).collect();
    let o = Command::new("squeue").args(["-h", "-r", "-o", "%F %K %T", "-j", &jobs.join(",")]).output().context(NO_SLURM)?;
    // squeue refuses job ids it no longer knows (all finished): nothing is queued then.
    let text = String::from_utf8_lossy(&o.stdout);
    let mut states = HashMap::new();
    for line in text.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        if let [_, index, state] = f[..] {
            if let Ok(i) = index.parse() {
                states.insert(i, state.to_string());
            }
        }
    }
    Ok(states)
}

const NO_SLURM: &str = "cannot run Slurm's commands (sbatch, squeue, scontrol): --slurm submits to a Slurm cluster, from a machine with its client commands on PATH (Debian: slurm-client)";

/// Submits the grid's runs that are neither done nor queued as one job array; returns its job id (none if
/// there was nothing to submit). `dry_run`: prints the batch script and submits nothing.
pub fn submit(exe: &Path, grid_file: &Path, g: &Grid, out: &Path, opts: &SlurmOptions, dry_run: bool) -> Result<Option<String>> {
    let runs = g.runs(out)?;
    let queued = if dry_run { HashMap::new() } else { queued(out)? };
    let mut indices = Vec::new();
    for (i, r) in runs.iter().enumerate() {
        g.check_run(r)?;
        match (grid::state(r, g.steps), queued.get(&i)) {
            (RunState::Done, _) => {}
            (_, Some(state)) => tracing::info!("{}: already in Slurm's queue ({state})", r.dir.display()),
            _ => indices.push(i),
        }
    }
    let name = grid_file.file_stem().map_or("grid".into(), |s| s.to_string_lossy().into_owned());
    let script = batch_script(exe, out, &name, &indices, opts);
    if dry_run {
        print!("{script}");
        return Ok(None);
    }
    if indices.is_empty() {
        println!("nothing to submit: every run of {} is done or queued", grid_file.display());
        return Ok(None);
    }
    // What a refused submission must leave as it was: the slurm directory (absent before a first one) and the
    // grid copy of the submissions before it.
    let (slurm_dir, grid_copy) = (dir(out), dir(out).join("grid.toml"));
    let (had_dir, old_grid) = (slurm_dir.exists(), std::fs::read(&grid_copy).ok());
    std::fs::create_dir_all(slurm_dir.join("logs")).with_context(|| format!("cannot create {}", slurm_dir.display()))?;
    let n = submissions(out).len();
    let path = slurm_dir.join(format!("submit-{n}.sbatch"));
    let undo = || {
        let _ = std::fs::remove_file(&path);
        match &old_grid {
            Some(bytes) => drop(crate::atomic_file::write_atomically(&grid_copy, bytes)),
            None => drop(std::fs::remove_file(&grid_copy)),
        }
        if !had_dir {
            let _ = std::fs::remove_dir(slurm_dir.join("logs"));
            let _ = std::fs::remove_dir(&slurm_dir);
        }
    };
    let submitted = (|| -> Result<String> {
        // The tasks read the grid as it was submitted, whatever becomes of the file it came from.
        let text = crate::experiments::grid::Grid::text_with_absolute_tasks(grid_file).with_context(|| format!("cannot copy {}", grid_file.display()))?;
        crate::atomic_file::write_atomically(&grid_copy, text.as_bytes())?;
        crate::atomic_file::write_atomically(&path, script.as_bytes())?;
        let o = Command::new("sbatch").arg("--parsable").arg(&path).output().context(NO_SLURM)?;
        if !o.status.success() {
            bail!("sbatch refused the grid's {} runs, nothing was recorded: {}", indices.len(), String::from_utf8_lossy(&o.stderr).trim());
        }
        let job = String::from_utf8_lossy(&o.stdout).trim().split(';').next().unwrap_or_default().to_string();
        anyhow::ensure!(!job.is_empty(), "sbatch gave no job id for {}", path.display());
        Ok(job)
    })();
    let job = submitted.inspect_err(|_| undo())?;
    let line = serde_json::to_string(&Submission { job: job.clone(), indices: indices.clone() })? + "\n";
    use std::io::Write;
    std::fs::OpenOptions::new().create(true).append(true).open(dir(out).join("submissions.jsonl"))?.write_all(line.as_bytes())?;
    for i in &indices {
        tracing::info!("{}: submitted as {job}_{i}", runs[*i].dir.display());
    }
    Ok(Some(job))
}

/// The body of one array task: trains run `index` of the grid (resuming it if checkpointed) and passes a
/// SIGTERM on to it; once it has checkpointed, the task requeues itself unless Slurm already is requeueing or
/// cancelling it.
pub fn run_task(exe: &Path, g: &Grid, out: &Path, index: usize, threads: usize) -> Result<()> {
    crate::train::interrupt::install();
    let runs = g.runs(out)?;
    let r: &GridRun = runs.get(index).with_context(|| format!("the grid has {} runs, not a run {index}", runs.len()))?;
    g.check_run(r)?;
    let restarts = std::env::var("SLURM_RESTART_COUNT").unwrap_or_else(|_| "0".into());
    tracing::info!("array task {index}: {} (restart {restarts})", r.dir.display());
    if grid::state(r, g.steps) == RunState::Done {
        tracing::info!("{}: done already", r.dir.display());
        return Ok(());
    }
    let mut child = grid::start(exe, g, r, Some(threads))?;
    let mut forwarded = false;
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if let (Some(signal), false) = (crate::train::interrupt::requested(), forwarded) {
            tracing::info!("signal {signal}: stopping {} at its next step with a checkpoint", r.dir.display());
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            forwarded = true;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    // Slurm signals every process of the job, so fql train may have been told before this task passed it
    // on: stopped by a signal is stopped with a checkpoint either way.
    if forwarded || crate::train::interrupt::stopped_with_checkpoint(&status) {
        let step = grid::checkpointed_step(&r.dir).unwrap_or(0);
        tracing::info!("{}: checkpointed at step {step} ({status})", r.dir.display());
        requeue_unless_slurm_does();
        return Ok(());
    }
    if !status.success() {
        bail!("{}: fql train failed ({status}): {}", r.dir.display(), last_error(&r.dir.join("train.log")).unwrap_or_default());
    }
    Ok(())
}

/// Preemption (`--signal`) leaves the job running: it must requeue itself. `scontrol requeue` and `scancel`
/// have already moved it on (completing, cancelled): nothing to do.
fn requeue_unless_slurm_does() {
    let Ok(job) = std::env::var("SLURM_JOB_ID") else { return };
    let shown = Command::new("scontrol").args(["show", "job", "-o", &job]).output();
    let running = shown.as_ref().is_ok_and(|o| String::from_utf8_lossy(&o.stdout).contains("JobState=RUNNING"));
    if running {
        match Command::new("scontrol").args(["requeue", &job]).output() {
            Ok(o) if o.status.success() => tracing::info!("job {job} requeued: it resumes from the checkpoint"),
            Ok(o) => tracing::warn!("job {job} not requeued: {}", String::from_utf8_lossy(&o.stderr).trim()),
            Err(e) => tracing::warn!("job {job} not requeued: {e}"),
        }
    }
}

/// The last line of a log that says what went wrong.
fn last_error(log: &Path) -> Option<String> {
    let text = std::fs::read_to_string(log).ok()?;
    text.lines().rev().find(|l| l.contains("error") || l.contains("ERROR") || l.contains("Killed") || l.contains("oom")).map(|l| l.trim().to_string())
}

/// Why a run that is neither done nor queued nor running stopped, from its array tasks' logs and its own
/// `train.log` (none if no task of it ever ran).
pub fn failure(out: &Path, index: usize, run_dir: &Path) -> Option<String> {
    let subs = submissions(out);
    let job = subs.iter().rev().find(|s| s.indices.contains(&index))?;
    let log = log_of(out, &job.job, index);
    let reason = last_error(&log).or_else(|| last_error(&run_dir.join("train.log")));
    let reason = reason.unwrap_or_else(|| "it ended short of the grid's steps".into());
    Some(format!("task {}_{index}: {reason} (log {})", job.job, log.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_batch_script_asks_for_what_a_requeued_run_needs() {
        let opts = SlurmOptions { jobs: Some(3), threads: 2, partition: Some("gpu".into()), time: Some("2-00:00:00".into()), mem: Some("8G".into()),
                                  extra: vec!["--constraint=amx".into()], signal_before_s: 120, ..Default::default() };
        assert_eq!(ranges(&[0, 1, 2, 3, 5, 7, 8, 9]), "0-3,5,7-9");
        let s = batch_script(Path::new("/opt/fql bin/fql"), Path::new("/shared/runs/g"), "paper", &[0, 2, 3, 5], &opts);
        for line in ["#SBATCH --array=0,2-3,5%3", "#SBATCH --cpus-per-task=2", "#SBATCH --requeue", "#SBATCH --open-mode=append",
                     "#SBATCH --signal=B:TERM@120", "#SBATCH --output=/shared/runs/g/slurm/logs/%A_%a.log", "#SBATCH --partition=gpu",
                     "#SBATCH --time=2-00:00:00", "#SBATCH --mem=8G", "#SBATCH --constraint=amx"] {
            assert!(s.lines().any(|l| l == line), "{line} missing:\n{s}");
        }
        assert!(!s.contains("--account") && !s.contains("--qos"));
        assert!(s.trim_end().ends_with("exec '/opt/fql bin/fql' bench learn /shared/runs/g/slurm/grid.toml --runs /shared/runs/g --slurm-task \"$SLURM_ARRAY_TASK_ID\" --threads 2"), "{s}");
    }
}

/// Where one run of a grid stands for its user, from its directory and, once the grid has been submitted,
/// Slurm's queue and the task's log.
#[derive(Debug, Clone, PartialEq)]
pub struct Standing {
    /// `done`, `running`, `queued`, `failed`, or the run directory's own state (`partial`, `missing`).
    pub state: &'static str,
    /// Slurm's state of a queued task (`pending`), or why a task failed.
    pub detail: Option<String>,
}

impl Standing {
    /// Neither running nor waiting in the queue: nothing more will happen to it by itself.
    pub fn settled(&self) -> bool {
        !matches!(self.state, "running" | "queued")
    }
}

/// Each run's [`Standing`], in the grid's order.
pub fn standings(out: &Path, statuses: &[grid::RunStatus]) -> Result<Vec<Standing>> {
    let submitted = dir(out).join("submissions.jsonl").is_file();
    let queue = if submitted { queued(out)? } else { Default::default() };
    let standing = |state: &'static str, detail: Option<String>| Standing { state, detail };
    Ok(statuses
        .iter()
        .enumerate()
        .map(|(i, s)| match (s.state, queue.get(&i)) {
            (RunState::Done, _) => standing("done", None),
            _ if s.running => standing("running", None),
            (_, Some(q)) if q == "RUNNING" => standing("running", None),
            (_, Some(q)) => standing("queued", Some(q.to_lowercase())),
            _ => match submitted.then(|| failure(out, i, &s.dir)).flatten() {
                Some(reason) => standing("failed", Some(reason)),
                None => standing(s.state_name(), None),
            },
        })
        .collect())
}

/// Waits, looking every `poll`, until no run of the grid is running or queued; returns each run's status and
/// standing then.
pub fn wait_until_settled(g: &Grid, out: &Path, poll: Duration) -> Result<Vec<(grid::RunStatus, Standing)>> {
    loop {
        let statuses = grid::status(g, out)?;
        let standings = standings(out, &statuses)?;
        if standings.iter().all(Standing::settled) {
            return Ok(statuses.into_iter().zip(standings).collect());
        }
        std::thread::sleep(poll);
    }
}
