//! `fql bench learn --slurm` against the real thing: Debian's Slurm (slurm-wlm 22.05) with munge, a one-node
//! cluster the test starts from a temporary directory (munged, slurmctld and slurmd, on 127.0.0.1 and ports of
//! its own, no system path touched) and stops by the pids it started. Skipped, saying so, where Slurm is not installed
//! (`launch_scripts/setup.sh --test` installs it).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

struct Cluster {
    dir: tempfile::TempDir,
    daemons: Vec<std::process::Child>,
    /// The user the cluster runs as, whose jobs it cancels when it stops.
    user: String,
}

impl Cluster {
    /// A cluster of this machine alone, or none (with the reason printed) if Slurm is not installed.
    fn start() -> Option<(Cluster, std::sync::MutexGuard<'static, ()>)> {
        // One test cluster at a time: the tests share the machine's cores and its host name.
        static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let guard = ONE.lock().unwrap_or_else(|e| e.into_inner());
        Self::start_alone().map(|c| (c, guard))
    }

    fn start_alone() -> Option<Cluster> {
        let found = ["slurmctld", "slurmd", "sbatch", "munged", "mungekey"].iter().all(|b| Command::new("sh").arg("-c").arg(format!("command -v {b} || test -x /usr/sbin/{b}")).output().is_ok_and(|o| o.status.success()));
        if !found {
            println!("skipped: Slurm or munge is not installed (launch_scripts/setup.sh --test installs slurm-wlm, which brings munge)");
            return None;
        }
        let dir = tempfile::Builder::new().prefix("fql-slurm").tempdir().unwrap();
        // Slurm's daemons and the jobs (run as this user) read these from paths that must be searchable.
        std::fs::set_permissions(dir.path(), std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
        let host = String::from_utf8(Command::new("hostname").arg("-s").output().unwrap().stdout).unwrap().trim().to_string();
        let mem_mb = std::fs::read_to_string("/proc/meminfo").unwrap().lines().find(|l| l.starts_with("MemAvailable")).unwrap()
            .split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() / 1024 * 9 / 10;
        let cpus = std::thread::available_parallelism().unwrap().get();
        // Ports of this cluster alone: another test's may still be closing.
        static STARTED: std::sync::atomic::AtomicU16 = std::sync::atomic::AtomicU16::new(0);
        let n = STARTED.fetch_add(1, std::sync::atomic::Ordering::Relaxed) % 5;
        let port = 20000 + (std::process::id() % 4000) as u16 * 10 + n * 2;
        let d = dir.path().display();
        for sub in ["state", "spool"] {
            std::fs::create_dir(dir.path().join(sub)).unwrap();
        }
        let user = String::from_utf8(Command::new("id").arg("-un").output().unwrap().stdout).unwrap().trim().to_string();
        // munge authenticates the daemons and clients to each other, with a key and socket of this cluster.
        let (key, socket) = (dir.path().join("munge.key"), dir.path().join("munge.sock"));
        let o = Command::new("mungekey").arg("-c").arg("-k").arg(&key).output().expect("mungekey (Debian: munge, a dependency of slurm-wlm)");
        assert!(o.status.success(), "mungekey: {}", String::from_utf8_lossy(&o.stderr));
        let munged = Command::new("munged").arg("-F").arg(format!("--socket={}", socket.display())).arg(format!("--key-file={}", key.display()))
            .arg(format!("--pid-file={d}/munged.pid")).arg(format!("--log-file={d}/munged.log")).arg(format!("--seed-file={d}/munged.seed"))
            .stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().expect("munged");
        let deadline = Instant::now() + Duration::from_secs(10);
        while !socket.exists() {
            assert!(Instant::now() < deadline, "munged did not start: {}", std::fs::read_to_string(dir.path().join("munged.log")).unwrap_or_default());
            std::thread::sleep(Duration::from_millis(50));
        }
        std::fs::write(dir.path().join("slurm.conf"), format!(
            "ClusterName=fqltest\nSlurmctldHost={host}(127.0.0.1)\nSlurmctldPort={port}\nSlurmdPort={}\nAuthType=auth/munge\nCredType=cred/munge\n\
             AuthInfo=socket={}/munge.sock,cred_expire=10\nSlurmUser={user}\nStateSaveLocation={d}/state\nSlurmdSpoolDir={d}/spool\nSlurmctldPidFile={d}/slurmctld.pid\n\
             SlurmdPidFile={d}/slurmd.pid\nSlurmctldLogFile={d}/slurmctld.log\nSlurmdLogFile={d}/slurmd.log\nProctrackType=proctrack/linuxproc\n\
             TaskPlugin=task/none\nSelectType=select/cons_tres\nSelectTypeParameters=CR_Core\nReturnToService=2\nMpiDefault=none\n\
             JobAcctGatherType=jobacct_gather/none\nAccountingStorageType=accounting_storage/none\n\
             NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory={mem_mb} State=UNKNOWN\nPartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP\n",
            port + 1, d)).unwrap();
        let conf = dir.path().join("slurm.conf");
        let spawn = |daemon: &str| Command::new(daemon).arg("-D").arg("-f").arg(&conf).env("SLURM_CONF", &conf)
            .stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
        let daemons = vec![spawn("slurmctld"), spawn("slurmd"), munged];
        let cluster = Cluster { dir, daemons, user };
        let deadline = Instant::now() + Duration::from_secs(30);
        while cluster.slurm("sinfo", &["-h", "-o", "%T"]).trim() != "idle" {
            assert!(Instant::now() < deadline, "the test cluster did not come up: {}", std::fs::read_to_string(cluster.dir.path().join("slurmctld.log")).unwrap_or_default());
            std::thread::sleep(Duration::from_millis(200));
        }
        Some(cluster)
    }

    fn conf(&self) -> PathBuf {
        self.dir.path().join("slurm.conf")
    }

    fn slurm(&self, command: &str, args: &[&str]) -> String {
        let o = Command::new(command).args(args).env("SLURM_CONF", self.conf()).output().unwrap();
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    fn fql(&self) -> Command {
        let mut c = common::fql();
        c.env("SLURM_CONF", self.conf());
        c
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        // Jobs first (killing the daemons alone would leave their processes behind), then the daemons.
        let _ = Command::new("scancel").args(["--full", "-u", &self.user])
            .env("SLURM_CONF", self.conf()).output();
        std::thread::sleep(Duration::from_millis(500));
        for d in &mut self.daemons {
            unsafe { libc::kill(d.id() as i32, libc::SIGTERM) };
        }
        for d in &mut self.daemons {
            let deadline = Instant::now() + Duration::from_secs(10);
            while d.try_wait().unwrap().is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(100));
            }
            let _ = d.kill();
            let _ = d.wait();
        }
    }
}

const SETTINGS: [&str; 9] = ["common.learning_starts=150", "common.eval_every=300", "common.eval_episodes=1", "fql.hidden=64", "fql.cvae_hidden=64",
                             "fql.candidates=8", "fql.target_candidates=2", "td3.learning_starts=150", "td3.hidden=[64, 64]"];

fn grid_file(dir: &Path, name: &str, algos: &[&str], seeds: &[u64], steps: u64, out: &Path) -> PathBuf {
    // Each learner's settings only for a grid that has it (a setting no learner of the grid reads is refused).
    let reads = |s: &str| match s.split_once('.').map(|(section, _)| section) {
        Some("common") => !s.starts_with("common.learning_starts") || algos.contains(&"fql"),
        Some(section) => algos.contains(&section),
        None => false,
    };
    let set: Vec<String> = SETTINGS.iter().filter(|s| reads(s)).map(|s| format!("{s:?}")).collect();
    let algos: Vec<String> = algos.iter().map(|a| format!("{a:?}")).collect();
    let seeds: Vec<String> = seeds.iter().map(|s| s.to_string()).collect();
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, format!("tasks = [\"Hopper-v4\"]\nalgos = [{}]\nseeds = [{}]\nsteps = {steps}\nout = {:?}\nset = [{}]\n",
                                  algos.join(", "), seeds.join(", "), out.to_str().unwrap(), set.join(", "))).unwrap();
    path
}

fn ok(o: std::process::Output) -> String {
    assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A grid of two learners × two seeds submitted as one job array, two tasks at a time: `--wait` sees every
/// run done and writes the report; `--status` says so; submitting again submits nothing.
#[test]
fn a_grid_runs_as_a_slurm_job_array() {
    let Some((cluster, _one)) = Cluster::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("runs");
    let grid = grid_file(dir.path(), "pair", &["fql", "td3"], &[0, 1], 600, &out);
    let printed = ok(cluster.fql().args(["bench", "learn"]).arg(&grid).args(["--slurm", "--jobs", "2", "--time", "0:30:00"]).output().unwrap());
    assert!(printed.contains("submitted job "), "{printed}");
    let waited = ok(cluster.fql().args(["bench", "learn"]).arg(&grid).args(["--wait", "--poll", "1"]).output().unwrap());
    assert!(waited.contains("every run of") && ["fql", "td3"].iter().all(|a| waited.lines().any(|l| l.starts_with(&format!("| Hopper-v4 | {a}")) && l.contains(" | 2 | 600 |"))), "{waited}");
    assert!(out.join("report.md").is_file() && out.join("Hopper-v4.png").is_file());
    for run in ["Hopper-v4-fql-s0", "Hopper-v4-fql-s1", "Hopper-v4-td3-s0", "Hopper-v4-td3-s1"] {
        assert_eq!(std::fs::read_to_string(out.join(run).join("checkpoint/LATEST")).unwrap().trim(), "step-0000000600", "{run}");
    }
    let script = std::fs::read_to_string(out.join("slurm/submit-0.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=0-3%2") && script.contains("#SBATCH --time=0:30:00") && script.contains("#SBATCH --requeue"), "{script}");
    let status = ok(cluster.fql().args(["bench", "learn"]).arg(&grid).arg("--status").output().unwrap());
    assert!(status.contains("4 of 4 runs done"), "{status}");
    let again = ok(cluster.fql().args(["bench", "learn"]).arg(&grid).arg("--slurm").output().unwrap());
    assert!(again.contains("nothing to submit"), "{again}");
    assert_eq!(std::fs::read_to_string(out.join("slurm/submissions.jsonl")).unwrap().lines().count(), 1);
}

/// `scontrol requeue` of a task mid-run: the task checkpoints on Slurm's SIGTERM, the requeued task resumes
/// from that checkpoint, and the run ends with the very checkpoint bytes of the same run done locally in one
/// go. A submission Slurm refuses (a partition it does not have) says so, naming the runs, and records none.
#[test]
fn a_requeued_task_resumes_and_ends_bit_identical_to_an_uninterrupted_run() {
    let Some((cluster, _one)) = Cluster::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("runs");
    let steps = 3000u64;
    let grid = grid_file(dir.path(), "one", &["fql"], &[0], steps, &out);

    let refused = cluster.fql().args(["bench", "learn"]).arg(&grid).args(["--slurm", "--partition", "nosuch"]).output().unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("sbatch refused the grid's 1 runs") && err.contains("partition"), "{err}");
    // Nothing recorded: no batch script, no grid copy, no slurm directory (this was the first submission).
    assert!(!out.join("slurm").exists(), "{:?}", std::fs::read_dir(out.join("slurm")).map(|d| d.filter_map(|e| e.ok()).map(|e| e.file_name()).collect::<Vec<_>>()));

    let printed = ok(cluster.fql().args(["bench", "learn"]).arg(&grid).arg("--slurm").output().unwrap());
    let job = printed.split("submitted job ").nth(1).unwrap().split(':').next().unwrap().trim().to_string();
    let run = out.join("Hopper-v4-fql-s0");
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let step = std::fs::read_to_string(run.join("progress.json")).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok()).and_then(|v| v["step"].as_u64());
        if step.is_some_and(|s| s >= 600) {
            break;
        }
        assert!(Instant::now() < deadline, "the task never got going: {:?}", std::fs::read_dir(out.join("slurm/logs")).map(|d| d.count()));
        std::thread::sleep(Duration::from_millis(100));
    }
    let o = Command::new("scontrol").args(["requeue", &format!("{job}_0")]).env("SLURM_CONF", cluster.conf()).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let waited = ok(cluster.fql().args(["bench", "learn"]).arg(&grid).args(["--wait", "--poll", "1"]).output().unwrap());
    assert!(waited.contains("every run of"), "{waited}");
    let log = std::fs::read_to_string(out.join(format!("slurm/logs/{job}_0.log"))).unwrap();
    assert!(log.contains("(restart 0)") && log.contains("(restart 1)") && log.contains("checkpointed at step"), "{log}");
    let train_log = std::fs::read_to_string(run.join("train.log")).unwrap();
    assert!(train_log.contains("stopped by SIGTERM at step"), "{train_log}");

    let local = dir.path().join("local");
    let mut cmd = common::fql();
    cmd.args(["train", "--env", "Hopper-v4", "--algo", "fql", "--seed", "0", "--steps", &steps.to_string(), "--out"]).arg(&local);
    for s in SETTINGS.iter().filter(|s| !s.starts_with("td3.")) {
        cmd.args(["--set", s]);
    }
    ok(cmd.output().unwrap());
    let last = format!("checkpoint/step-{steps:010}");
    for f in ["model.safetensors", "replay_buffer.bin", "trainer.json"] {
        let read = |d: &Path| std::fs::read(d.join(&last).join(f)).unwrap();
        assert!(read(&run) == read(&local), "{f} differs between the requeued run and the local one");
    }
    for f in ["evaluations.jsonl", "episodes.jsonl"] {
        assert_eq!(std::fs::read_to_string(run.join(f)).unwrap(), std::fs::read_to_string(local.join(f)).unwrap(), "{f}");
    }
}

/// A task the node kills outright (as the OOM killer or a failing node would, SIGKILL: no checkpoint, no
/// requeue) leaves its run failed: `--status` says so with the task named, `--wait` ends non-zero naming the
/// run, and the run directory is whole (resubmitting continues it from its last checkpoint).
#[test]
fn a_task_killed_by_the_node_is_reported_failed_and_resubmitted() {
    let Some((cluster, _one)) = Cluster::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("runs");
    let grid = grid_file(dir.path(), "killed", &["td3"], &[0], 4000, &out);
    let printed = ok(cluster.fql().args(["bench", "learn"]).arg(&grid).arg("--slurm").output().unwrap());
    let job = printed.split("submitted job ").nth(1).unwrap().split(':').next().unwrap().trim().to_string();
    let run = out.join("Hopper-v4-td3-s0");
    let deadline = Instant::now() + Duration::from_secs(300);
    while !run.join("checkpoint/LATEST").is_file() {
        assert!(Instant::now() < deadline, "no checkpoint");
        std::thread::sleep(Duration::from_millis(100));
    }
    let o = Command::new("scancel").args(["--signal=KILL", "--full", &format!("{job}_0")]).env("SLURM_CONF", cluster.conf()).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let waited = cluster.fql().args(["bench", "learn"]).arg(&grid).args(["--wait", "--poll", "1"]).output().unwrap();
    let err = String::from_utf8_lossy(&waited.stderr);
    assert!(!waited.status.success() && err.contains("1 run(s) did not finish: Hopper-v4-td3-s0 failed"), "{err}");
    let status = ok(cluster.fql().args(["bench", "learn"]).arg(&grid).arg("--status").output().unwrap());
    assert!(status.contains("failed") && status.contains(&format!("{job}_0")), "{status}");
    // Resubmitted, it resumes from its checkpoint and finishes.
    ok(cluster.fql().args(["bench", "learn"]).arg(&grid).arg("--slurm").output().unwrap());
    ok(cluster.fql().args(["bench", "learn"]).arg(&grid).args(["--wait", "--poll", "1"]).output().unwrap());
    let train_log = std::fs::read_to_string(run.join("train.log")).unwrap();
    assert!(train_log.contains("resum"), "{train_log}");
    assert_eq!(std::fs::read_to_string(run.join("checkpoint/LATEST")).unwrap().trim(), "step-0000004000");
}
