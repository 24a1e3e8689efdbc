//! `fql`: replay, rollouts and benchmarks from the command line.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use fql::envs::replay::{replay, Case};
use fql::atomic_file::write_atomically;
use fql::envs::RandomPolicy;
use fql::nn::matmul::{resolve, Precision, PrecisionSetting};
use fql::envs::{GymTask, Task, TaskChoice, TaskId, TaskOptions};
use fql::train::run_dir::{Resume, RunInfo};

#[derive(Parser)]
#[command(name = "fql", version, about = "Frictional Q-learning on MuJoCo")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// The Rerun application of `fql train`'s telemetry, and of `fql view`'s replay of it, so that one layout
/// (docs/rerun_blueprint.py, saved for this application) opens both.
const RERUN_APPLICATION: &str = "fql train";

#[derive(Subcommand)]
enum Command {
    /// Re-simulate an initial state and action sequence; one JSON line per environment step.
    Replay {
        /// A shipped task (Hopper-v4, ...) or a task file (PATH.toml, docs/tasks.md).
        #[arg(long)]
        env: String,
        #[arg(long)]
        case: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Train a learner in-process: act, step, train and evaluate (algorithm §7), writing everything to --out.
    Train {
        /// The task: a shipped one (Hopper-v4, ...) or a task file (PATH.toml, docs/tasks.md); with --resume:
        /// the run's own (another is refused, naming the difference).
        #[arg(long, required_unless_present = "resume")]
        env: Option<String>,
        /// The run's seed (default 0; with --resume: the run's own, and only it is accepted).
        #[arg(long, allow_negative_numbers = true)]
        seed: Option<u64>,
        /// Environment steps in all, or gradient steps with --offline (default 100000; with --resume: the run's
        /// own length, or a new one not below its latest checkpoint).
        #[arg(long, allow_negative_numbers = true)]
        steps: Option<u64>,
        /// The run directory to create; one that already holds a run is refused (see --move-aside, --resume).
        #[arg(long, value_name = "DIR", required_unless_present = "resume", conflicts_with = "resume")]
        out: Option<PathBuf>,
        /// If --out already holds a run, rename it to DIR.old-N (the first free N) and start anew there.
        #[arg(long, requires = "out")]
        move_aside: bool,
        /// Continue the run in DIR from its latest checkpoint, exactly as if it had never stopped (its task,
        /// algorithm, seed and config are the run's own: --env, --algo, --seed, --config and --set given again
        /// must equal them; --steps, --threads and --checkpoint-every may change).
        #[arg(long, value_name = "DIR")]
        resume: Option<PathBuf>,
        /// With --resume: continue from this older generation of the run's checkpoint (step-N, as the refusal
        /// of a damaged newest one names it) instead of the newest; newer ones are kept aside as
        /// abandoned-step-N, and what the run logged after step N is dropped.
        #[arg(long, value_name = "step-N", requires = "resume")]
        from_generation: Option<String>,
        /// Checkpoint every N steps besides every evaluation (default: at evaluations only; with --resume: the
        /// run's own).
        #[arg(long, allow_negative_numbers = true, value_name = "N")]
        checkpoint_every: Option<u64>,
        /// The learner (default fql).
        #[arg(long, value_enum)]
        algo: Option<fql::agent::Algo>,
        /// A config file (default: the shipped config/<task>.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override one config value, e.g. --set fql.beta=2.0 (repeatable); a key the chosen learner does not
        /// read is refused, naming the one it does.
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        overrides: Vec<String>,
        /// Threads for the matrix multiplies (default 1; with --resume: the run's own). Products split into
        /// blocks of whole rows or columns, so the arithmetic, and the run, is the same for every count.
        #[arg(long, allow_negative_numbers = true)]
        threads: Option<usize>,
        /// Telemetry to Rerun: save=PATH.rrd (a file), or connect[=HOST:PORT] (a running viewer, default
        /// 127.0.0.1:9876). A viewer that is absent or goes away never stops or slows training.
        #[arg(long, value_name = "save=PATH|connect[=ADDR]")]
        rerun: Option<fql::telemetry::viewer::RerunTarget>,
        /// Record the run's observations, actions, joint states and statuses as the ROS nodes publish them:
        /// PATH.mcap (one MCAP file) or a directory (a rosbag2 bag: metadata.yaml and its MCAP file).
        #[arg(long, value_name = "PATH.mcap|BAG_DIR", conflicts_with = "offline")]
        record: Option<PathBuf>,
        /// Offline (batch) training: fill the replay buffer from a recording's transitions and train --steps
        /// gradient steps on it without stepping the simulator (evaluation still uses it).
        #[arg(long, value_name = "PATH.mcap|BAG_DIR")]
        offline: Option<PathBuf>,
        /// Train under perturbations (domain randomisation): every training episode perturbed as FILE says
        /// (docs/perturbations.md), drawn from its seed; evaluation runs on the task as it is. With --resume:
        /// the run's own (another is refused).
        #[arg(long, value_name = "FILE.toml", conflicts_with = "offline")]
        perturb: Option<PathBuf>,
    },
    /// Evaluate a checkpoint: episodes without exploration noise from the fixed evaluation seeds (algorithm §7).
    /// With --random instead, a uniformly random policy on the same seeds: the baseline a run must beat.
    Eval {
        /// A run directory, its checkpoint/, or one step-N/ in it; every file of the generation is verified.
        #[arg(long, required_unless_present = "random", conflicts_with = "random")]
        checkpoint: Option<PathBuf>,
        #[arg(long)]
        random: bool,
        /// The task: a shipped one or a task file (default: the checkpoint's own; another one is refused,
        /// naming the difference). Required with --random.
        #[arg(long, required_if_eq("random", "true"))]
        env: Option<String>,
        #[arg(long, allow_negative_numbers = true, default_value_t = 10)]
        episodes: usize,
        #[arg(long, allow_negative_numbers = true, default_value_t = 1)]
        threads: usize,
        /// Kept for scripts: evaluation always acts as `fql_agent --mode serve` does (the policy's sampling
        /// seeded from each observation), which is also how training evaluates, so the return is both the one
        /// the run logged at this checkpoint and the one a served robot gets.
        #[arg(long, conflicts_with = "random", hide = true)]
        served: bool,
        /// Print the episodes as one JSON line (returns in full precision) after the table.
        #[arg(long)]
        json: bool,
        /// Evaluate under perturbations: every episode perturbed as FILE says (docs/perturbations.md), drawn
        /// from its seed, so the same file gives the same perturbations to every policy.
        #[arg(long, value_name = "FILE.toml")]
        perturb: Option<PathBuf>,
    },
    /// What a run or checkpoint directory holds, one `key value` line each (task, algo, env_steps,
    /// train_steps, env (what --env takes for it), a task file's task_file and model_sha256, generation; for a
    /// run also seed, steps and threads), for scripts such as launch_scripts/serve.sh. Given a task (a shipped
    /// name or a task file): what the task is, its sizes, rate, floating base, joints and actuators.
    Info {
        /// A run directory, its checkpoint/, or one step-N/ in it; or a task.
        path: PathBuf,
    },
    /// The paper's Step / Seed / Final (algorithm §7) per task and algorithm over run directories, as a table,
    /// and one learning-curve PNG per task (mean ± std over seeds).
    Report {
        /// Run directories written by `fql train` (other files, such as earlier plots, are skipped); with
        /// --unsure, outputs of `fql bench unsure --json`.
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// The unsure scores' tables (docs/unsure.md) from outputs of `fql bench unsure --json`, grouped by
        /// name without the seed (`-sN`): each score against the observation norm, each group against the
        /// groups above it on the same task, and every checkpoint's rows.
        #[arg(long, conflicts_with_all = ["evaluations", "mechanism"])]
        unsure: bool,
        /// Where the PNGs go (default: the directory holding the first run).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also every evaluation of every run: one table per task, a row per evaluation step, a column per run.
        #[arg(long)]
        evaluations: bool,
        /// Also a table per FQL run of its mechanism at each evaluation: KL terms, the discriminator's loss and
        /// held-out accuracy, the candidates' spread, how often the argmax moves and what it gains in Q.
        #[arg(long)]
        mechanism: bool,
        /// With --mechanism: every N steps instead (a multiple of 1 000, the loss window).
        #[arg(long, allow_negative_numbers = true, value_name = "N", requires = "mechanism")]
        mechanism_every: Option<u64>,
    },
    /// A run's logs in the Rerun viewer, as its live telemetry would have shown them on the `step` timeline:
    /// learning curves, every loss, the friction diagnostic and Figure 5's histograms. For runs that trained
    /// without a viewer (grids, Slurm) or have finished.
    View {
        /// A run directory written by `fql train` (or its small logs kept without checkpoints).
        run: PathBuf,
        /// `save=PATH.rrd`, or `connect[=HOST:PORT]` to a running viewer (`rerun`; the default).
        #[arg(long, default_value = "connect")]
        rerun: fql::telemetry::viewer::RerunTarget,
    },
    /// Run episodes of a uniformly random policy and print their returns.
    Rollout {
        #[arg(long, default_value = "Hopper-v4")]
        env: String,
        #[arg(long, allow_negative_numbers = true, default_value_t = 3)]
        episodes: usize,
        #[arg(long, allow_negative_numbers = true, default_value_t = 0)]
        seed: u64,
    },
    /// rosbag2 bag directories, as `--record DIR` writes them.
    Bag {
        #[command(subcommand)]
        what: BagCommand,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: Bench,
    },
}

#[derive(Subcommand)]
enum BagCommand {
    /// Repair a bag whose recorder was killed, as `ros2 bag reindex` does: its MCAP file is rewritten complete
    /// and indexed with every message up to its last complete chunk (the original kept beside it as
    /// `<file>.before-reindex`), and metadata.yaml to match, so that every rosbag2 reader opens it.
    Reindex {
        /// The bag directory.
        dir: PathBuf,
    },
}

#[derive(Subcommand)]
enum Bench {
    /// Environment steps per second per task, beside Gymnasium's in the same run.
    Env {
        /// Tasks to measure (default: all five).
        #[arg(long = "env")]
        envs: Vec<String>,
        #[arg(long, allow_negative_numbers = true, default_value_t = 20_000)]
        steps: usize,
        /// Python interpreter with gymnasium installed (default: $FQL_PYTHON, else .venv/bin/python).
        #[arg(long)]
        python: Option<PathBuf>,
    },
    /// What ROS 2 costs: serve-mode observation-to-action latency over DDS (p50/p99), and lockstep training
    /// throughput over DDS as a ratio to in-process training. Runs inside its own network namespace (root).
    Ros {
        #[arg(long, default_value = "Hopper-v4")]
        env: String,
        #[arg(long, allow_negative_numbers = true, default_value_t = 2000)]
        round_trips: usize,
        /// Lockstep run: uniform warm-up steps, then training steps.
        #[arg(long, allow_negative_numbers = true, default_value_t = 1000)]
        warmup: u64,
        #[arg(long, allow_negative_numbers = true, default_value_t = 500)]
        train: u64,
    },
    /// Environment steps/s one agent collects from 1, 2, 4 lockstep simulators over DDS (warm-up actions).
    /// Runs inside its own network namespace (root).
    Sims {
        #[arg(long, default_value = "Hopper-v4")]
        env: String,
        /// Simulator counts to measure, comma-separated [default: 1,2,4].
        #[arg(long, value_delimiter = ',', default_values_t = [1, 2, 4], hide_default_value = true)]
        sims: Vec<usize>,
        #[arg(long, allow_negative_numbers = true, default_value_t = 20_000)]
        steps: u64,
    },
    /// Which total-correlation discriminator can tell a run's own latent pairs apart: each shape (the spec's
    /// linear one, MLPs of one and two hidden layers) at each learning rate, fitted to the `[z, s̄]` pairs of an
    /// FQL training checkpoint's cVAE on its replay buffer and measured on pairs it never saw.
    Discriminator {
        /// An FQL run directory, its checkpoint/, or one step-N/ in it (with its replay buffer).
        checkpoint: PathBuf,
        /// Learning rates to try, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "0.0003,0.001,0.003")]
        lr: Vec<f64>,
        /// Training batches (one Adam step each).
        #[arg(long, allow_negative_numbers = true, default_value_t = 2000)]
        batches: usize,
        /// Held-out batches it is measured on.
        #[arg(long, allow_negative_numbers = true, default_value_t = 50)]
        held_out: usize,
    },
    /// How well the unsure scores (docs/unsure.md) predict trouble: a checkpoint's evaluation episodes without
    /// perturbation and under each --perturb file, every action scored; per setting the return, the falls, the
    /// mean quantiles and each score's ROC AUC (beside the observation's norm) for a fall or a return drop
    /// within --horizon steps.
    Unsure {
        /// A run directory, its checkpoint/, or one step-N/ in it (with its calibration or replay buffer).
        #[arg(long)]
        checkpoint: PathBuf,
        /// A perturbation file (docs/perturbations.md), one setting each; repeatable, in growing order.
        #[arg(long, value_name = "FILE.toml")]
        perturb: Vec<PathBuf>,
        #[arg(long, allow_negative_numbers = true, default_value_t = 10)]
        episodes: usize,
        /// Steps ahead a fall or a return drop counts as trouble for the step being scored.
        #[arg(long, allow_negative_numbers = true, default_value_t = 20)]
        horizon: usize,
        /// Also print the study as one JSON line (the last line of the output).
        #[arg(long)]
        json: bool,
        /// Also draw the study as a PNG: the return, the scores' mean quantiles and their AUCs per setting.
        #[arg(long, value_name = "FILE.png")]
        plot: Option<PathBuf>,
    },
    /// Size, save time and load time of a checkpoint whose replay buffer is full.
    Checkpoint {
        #[arg(long, default_value = "Hopper-v4")]
        env: String,
        #[arg(long, allow_negative_numbers = true, default_value_t = 1_000_000)]
        transitions: usize,
    },
    /// A declared grid of training runs (TOML: tasks, algos, seeds, steps, out, set), one `fql train` per run
    /// and at most --jobs at once, resumable; ends with `fql report` over the grid (report.md and one
    /// learning-curve PNG per task with every algorithm, in the grid's directory).
    Learn {
        grid: PathBuf,
        /// Runs at once (default: the machine's cores).
        #[arg(long, allow_negative_numbers = true)]
        jobs: Option<usize>,
        /// Where the grid's runs live (default: the grid's `out`, else ~/.cache/fql/runs/<grid name>).
        #[arg(long, value_name = "DIR")]
        runs: Option<PathBuf>,
        /// Only show where each run stands (step, steps/s, last evaluation, time to go; with Slurm also queued
        /// and failed with the reason); train nothing.
        #[arg(long)]
        status: bool,
        /// Submit the unfinished runs to Slurm as one job array (one task per run, at most --jobs at once) and
        /// return; each task resumes its run from its checkpoint when requeued or preempted.
        #[arg(long)]
        slurm: bool,
        /// With --slurm: print the batch script, submit nothing.
        #[arg(long, requires = "slurm")]
        dry_run: bool,
        /// Wait until every run of the grid has finished (trained here, by Slurm, or by another process), then
        /// print the report; exit non-zero if a run failed.
        #[arg(long, conflicts_with = "status")]
        wait: bool,
        /// Copy the finished runs' small logs (run.json, config.toml, the JSON-lines logs; not checkpoints) to
        /// DIR/<run>/, e.g. benches/results/<grid>, so `fql report DIR/*` rebuilds the tables from a
        /// repository; train nothing.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["status", "wait", "slurm"])]
        export: Option<PathBuf>,
        /// Train or submit even though another build made some of the grid's runs (refused otherwise: a table
        /// must compare settings, not builds).
        #[arg(long)]
        mixed_builds: bool,
        /// With --slurm: compute threads per run, and each task's --cpus-per-task.
        #[arg(long, allow_negative_numbers = true, default_value_t = 1)]
        threads: usize,
        /// With --slurm: sbatch --partition.
        #[arg(long, requires = "slurm")]
        partition: Option<String>,
        /// With --slurm: sbatch --time, the tasks' time limit (e.g. 12:00:00); they checkpoint and requeue
        /// before it.
        #[arg(long, requires = "slurm")]
        time: Option<String>,
        /// With --slurm: sbatch --account.
        #[arg(long, requires = "slurm")]
        account: Option<String>,
        /// With --slurm: sbatch --qos.
        #[arg(long, requires = "slurm")]
        qos: Option<String>,
        /// With --slurm: sbatch --mem (per task, e.g. 8G).
        #[arg(long, requires = "slurm")]
        mem: Option<String>,
        /// With --slurm: one more sbatch option, written into the batch script (repeatable), e.g.
        /// --sbatch-arg=--constraint=amx.
        #[arg(long = "sbatch-arg", value_name = "OPTION", requires = "slurm", allow_hyphen_values = true)]
        sbatch_args: Vec<String>,
        /// With --slurm: seconds before the time limit a task is told to checkpoint (--signal=B:TERM@S).
        #[arg(long, allow_negative_numbers = true, default_value_t = 120, requires = "slurm")]
        signal_before: u64,
        /// Seconds between looks at the runs while --wait waits.
        #[arg(long, allow_negative_numbers = true, default_value_t = 30.0, hide = true)]
        poll: f64,
        /// The body of one Slurm array task (the batch script calls it): train run INDEX of the grid.
        #[arg(long, allow_negative_numbers = true, value_name = "INDEX", hide = true)]
        slurm_task: Option<usize>,
    },
    /// Seconds to read the transitions of a recording into the replay buffer, for a synthetic recording of
    /// the task's sizes written first (offline training's start-up).
    OfflineRead {
        #[arg(long, default_value = "Hopper-v4")]
        env: String,
        #[arg(long, allow_negative_numbers = true, default_value_t = 1_000_000)]
        transitions: usize,
    },
    /// Milliseconds per environment step of learning (act + one training step). FQL (the default) also shows
    /// each part and the share of the measured matrix-multiply peak it reaches; `--algo all` measures the four
    /// learners side by side.
    TrainStep {
        #[arg(long, default_value = "Hopper-v4")]
        env: String,
        #[arg(long, allow_negative_numbers = true, default_value_t = 1)]
        threads: usize,
        #[arg(long, allow_negative_numbers = true, default_value_t = 30)]
        steps: usize,
        /// fql, td3, sac, ddpg, or all.
        #[arg(long, default_value = "fql")]
        algo: String,
        /// The matrix products' precision (as `[common] precision`).
        #[arg(long, value_enum, default_value = "auto")]
        precision: PrecisionSetting,
    },
    /// FQL's act + train step against the authors' PyTorch FQL at a task's sizes, side by side in one run:
    /// f32 against torch's f32, and bf16 (where this CPU has a bf16 kernel) against their training step under
    /// torch.autocast(bf16). Rounds taken in turn, theirs then ours, each the median of --steps steps.
    Peer {
        /// The authors' `fql/` folder (fql.py, cvae.py, utils.py; github.com/hwya0327/fql at 68c9cf5).
        #[arg(long)]
        peer: PathBuf,
        /// Python interpreter with torch, numpy and scipy.
        #[arg(long, default_value = "python3")]
        python: PathBuf,
        #[arg(long, default_value = "Hopper-v4")]
        env: String,
        #[arg(long, allow_negative_numbers = true, default_value_t = 1)]
        threads: usize,
        #[arg(long, allow_negative_numbers = true, default_value_t = 20)]
        steps: usize,
        #[arg(long, allow_negative_numbers = true, default_value_t = 3)]
        rounds: usize,
    },
    /// GFLOP/s of the learners' matrix products per shape, in f32 and bf16 side by side (bf16 with and
    /// without rounding the inputs), and the inner dimension from which bf16 pays.
    Matmul {
        #[arg(long, allow_negative_numbers = true, default_value_t = 1)]
        threads: usize,
        #[arg(long, allow_negative_numbers = true, default_value_t = 20)]
        reps: usize,
    },
}

fn main() {
    fql::tune_allocator();
    fql::nodes::default_ros_distro();
    // `fql ... | head` ends quietly, as a command-line tool should, instead of panicking on a closed pipe.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    let cli = Cli::parse();
    let threads = match &cli.command {
        // A resumed run keeps its own thread count unless told another.
        Command::Train { resume: Some(dir), threads, .. } => Some(threads.unwrap_or_else(|| RunInfo::load(dir).map_or(1, |i| i.threads))),
        Command::Train { threads, .. } => *threads,
        Command::Eval { threads, .. } => Some(*threads),
        Command::Bench { what: Bench::TrainStep { threads, .. } | Bench::Matmul { threads, .. } | Bench::Peer { threads, .. } } => Some(*threads),
        // Everything else computes on one thread, as `fql_agent` does by default (`fql bench ros` times its
        // acting beside the served agent's).
        _ => None,
    };
    fql::set_compute_threads(threads.unwrap_or(1));
    fql::init_logging();
    if matches!(cli.command, Command::Train { .. }) {
        // A signal stops training at the next step with a checkpoint (cluster preemption, Ctrl-C).
        fql::train::interrupt::install();
    }
    if let Err(e) = fql::nn::matmul::on_compute_threads(|| run(cli)) {
        if let Some(stopped) = e.downcast_ref::<fql::train::interrupt::Interrupted>() {
            eprintln!("fql: {stopped}");
            std::process::exit(stopped.exit_code());
        }
        eprintln!("fql: error: {}", fql::error_line(&e));
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Replay { env, case, out } => replay_case(env.parse()?, &case, &out),
        Command::Train { resume: Some(dir), env, steps, seed, threads, checkpoint_every, rerun, record, offline, algo, config, overrides, from_generation, perturb, .. } => {
            if let Some(file) = &perturb {
                let given = read_perturbations(file)?;
                let own = RunInfo::load(&dir)?.perturb.unwrap_or_default();
                anyhow::ensure!(given == own, "--perturb {}: the run in {} was trained under {}, not {}", file.display(), dir.display(), own.summary(), given.summary());
            }
            let task = env.as_deref().map(|e| e.parse::<TaskChoice>()?.record()).transpose()?;
            let given = fql::train::config_file::GivenAgain { task, algo, file: config.as_deref(), overrides: &overrides, precision: None };
            fql::train::config_file::check_given_again(&dir, &given)?;
            let changes = Resume { steps, threads, checkpoint_every, seed, offline, from_generation };
            resume(&dir, &changes, outputs(rerun.as_ref(), record.as_deref(), None)?)
        }
        Command::Train { env, seed, steps, out, move_aside, algo, config, overrides, threads, checkpoint_every, rerun, record, offline, perturb, .. } => {
            let (env, out) = (env.expect("clap requires --env"), out.expect("clap requires --out"));
            let choice: TaskChoice = env.parse()?;
            anyhow::ensure!(threads != Some(0) && checkpoint_every != Some(0) && steps != Some(0), "--steps, --threads and --checkpoint-every take a positive number");
            // Before the viewer and recorder start, so that a refusal leaves nothing behind.
            if move_aside {
                fql::train::run_dir::move_aside(&out)?;
            } else {
                fql::train::run_dir::refuse_existing(&out)?;
            }
            let perturb = perturb.as_deref().map(read_perturbations).transpose()?;
            let task = choice.open(TaskOptions { perturb: perturb.clone(), ..TaskOptions::default() })?;
            let outputs = outputs(rerun.as_ref(), record.as_deref(), Some(task.spec()))?;
            let algo = algo.unwrap_or(fql::agent::Algo::Fql);
            let info = RunInfo { checkpoint_every, offline, perturb, ..RunInfo::on_task(algo, task.record(), seed.unwrap_or(0), steps.unwrap_or(100_000), threads.unwrap_or(1)) };
            train(&info, task, &out, config, &overrides, outputs)
        }
        Command::Eval { checkpoint: Some(checkpoint), env, episodes, json, perturb, .. } => eval(&checkpoint, env.as_deref(), episodes, json, eval_perturbations(perturb.as_deref())?),
        Command::Eval { checkpoint: None, env, episodes, json, perturb, .. } => eval_random(&env.expect("clap requires --env with --random"), episodes, json, eval_perturbations(perturb.as_deref())?),
        Command::Info { path } => info(&path),
        Command::Bag { what: BagCommand::Reindex { dir } } => reindex(&dir),
        Command::Report { runs, unsure: true, .. } => {
            let outputs: Vec<_> = runs.iter().map(|p| fql::experiments::unsure_report::load(p)).collect::<Result<_>>()?;
            print!("{}", fql::experiments::unsure_report::tables(&outputs)?);
            Ok(())
        }
        Command::Report { runs, out, evaluations, mechanism, mechanism_every, unsure: false } => {
            report(&runs, out, evaluations, mechanism.then_some(mechanism_every.unwrap_or(0))).map(drop)
        }
        Command::View { run, rerun } => view(&run, &rerun),
        Command::Rollout { env, episodes, seed } => rollout(&env.parse()?, episodes, seed),
        Command::Bench { what } => bench(what),
    }
}

fn bench(what: Bench) -> Result<()> {
    match what {
        Bench::Env { envs, steps, python } => bench_env(envs, steps, python),
        Bench::TrainStep { env, threads, steps, algo, precision } if algo == "fql" => bench_train_step(env.parse()?, threads, steps, precision),
        Bench::TrainStep { env, threads, steps, algo, precision } => bench_learners(env.parse()?, threads, steps, &algo, precision),
        Bench::Matmul { threads, reps } => bench_matmul(threads, reps),
        Bench::Peer { peer, python, env, threads, steps, rounds } => bench_peer(&peer, &python, env.parse()?, threads, steps, rounds),
        Bench::Sims { env, sims, steps } => bench_sims(env.parse()?, &sims, steps),
        Bench::Discriminator { checkpoint, lr, batches, held_out } => bench_discriminator(&checkpoint, &lr, batches, held_out),
        Bench::Checkpoint { env, transitions } => bench_checkpoint(&env, transitions),
        Bench::Unsure { checkpoint, perturb, episodes, horizon, json, plot } => bench_unsure(&checkpoint, &perturb, episodes, horizon, json, plot.as_deref()),
        Bench::Ros { env, round_trips, warmup, train } => bench_ros(env.parse()?, round_trips, warmup, train),
        Bench::Learn { grid, jobs, runs, status, slurm, dry_run, wait, export, mixed_builds, threads, partition, time, account, qos, mem, sbatch_args, signal_before, poll, slurm_task } => {
            let slurm = slurm.then_some(fql::experiments::slurm::SlurmOptions { jobs, threads, partition, time, account, qos, mem, extra: sbatch_args, signal_before_s: signal_before });
            bench_learn(&grid, LearnAction { jobs, runs, status, slurm, dry_run, wait, export, mixed_builds, threads, poll, slurm_task })
        }
        Bench::OfflineRead { env, transitions } => bench_offline_read(&env, transitions),
    }
}

fn bench_unsure(checkpoint: &std::path::Path, files: &[PathBuf], episodes: usize, horizon: usize, json: bool, plot: Option<&std::path::Path>) -> Result<()> {
    let loaded = fql::train::checkpoint::load_verified(checkpoint)?;
    let record = loaded.manifest.task_record()?;
    let task = record.open(TaskOptions::default())?;
    let (mut agent, _, algo) = loaded.agent(task.spec(), None)?;
    agent.calibration = loaded.calibration(&mut agent)?;
    let settings: Vec<(String, fql::envs::perturb::Perturbations)> =
        files.iter().map(|f| Ok((f.file_stem().map_or("?".into(), |s| s.to_string_lossy().into_owned()), read_perturbations(f)?))).collect::<Result<_>>()?;
    println!("{}", fql::experiments::unsure_study::header(&algo.to_string(), &task.spec().name, &loaded.path, agent.env_steps, episodes, &fql::provenance::cpu_model()));
    for (file, (name, p)) in files.iter().zip(&settings) {
        println!("setting {name}: {} ({})", p.summary(), file.display());
    }
    let study = fql::experiments::unsure_study::study(&mut agent, &record, &settings, episodes, horizon)?;
    print!("{}", study.table());
    if let Some(path) = plot {
        let title = format!("{algo} on {}, {} environment steps ({}): {episodes} evaluation episodes per setting", task.spec().name, agent.env_steps, checkpoint.display());
        study.plot(&title, path)?;
        println!("plot: {}", path.display());
    }
    // The JSON line last, for scripts.
    if json {
        let made_by = fql::provenance::MadeBy::here(0).to_string();
        println!("{}", serde_json::json!({ "predictors": fql::experiments::unsure_study::PREDICTORS, "made_by": made_by, "study": study }));
    }
    Ok(())
}

fn replay_case(id: fql::envs::TaskChoice, case: &std::path::Path, out: &std::path::Path) -> Result<()> {
    let case = Case::load(case)?;
    // Buffered and renamed into place at the end, so a failed replay never leaves a partial OUT.
    let mut lines = Vec::new();
    let steps = replay(&id, &case, |step| -> Result<()> {
        serde_json::to_writer(&mut lines, step)?;
        lines.push(b'\n');
        Ok(())
    })?;
    write_atomically(out, &lines).with_context(|| format!("cannot write {}", out.display()))?;
    tracing::debug!("replayed {steps} steps of {id}");
    Ok(())
}

fn reindex(dir: &std::path::Path) -> Result<()> {
    let r = fql::telemetry::recording::reindex(dir)?;
    let cut = r.cut_short.map_or(String::new(), |e| format!("; the original ended early ({e}), what followed its last complete chunk is lost"));
    println!("{}: {} messages, complete and indexed (the original is {}){cut}", r.file.display(), r.messages, r.original.display());
    Ok(())
}

fn view(run: &std::path::Path, rerun: &fql::telemetry::viewer::RerunTarget) -> Result<()> {
    // Read and checked first: a corrupt log sends nothing (and leaves no file).
    let logs = fql::train::view::RunLogLines::load(run).with_context(|| format!("cannot view {}", run.display()))?;
    let mut viewer = fql::telemetry::viewer::Viewer::replay(rerun, RERUN_APPLICATION)?;
    logs.send(&mut viewer);
    anyhow::ensure!(viewer.finish(), "{}: not all of it reached Rerun ({rerun})", run.display());
    let i = &logs.info;
    println!("{} ({} {} seed {}): {} episodes, {} loss windows, {} evaluations, {} action snapshots to Rerun ({rerun})",
        run.display(), i.task, i.algo, i.seed, logs.episodes.len(), logs.losses.len(), logs.evaluations.len(), logs.action_snapshots.len());
    Ok(())
}

fn bench_learners(id: TaskId, threads: usize, steps: usize, algo: &str, precision: PrecisionSetting) -> Result<()> {
    let algos: Vec<fql::agent::Algo> = if algo == "all" { fql::agent::Algo::ALL.to_vec() } else { vec![algo.parse().map_err(anyhow::Error::msg)?] };
    let resolved = resolve(precision)?;
    println!("act + one training step, {id}, {threads} thread(s), median of {steps} steps taken in turn, shipped config");
    println!("precision {} ({}), CPU {}", resolved.precision, resolved.isa, fql::experiments::bench::cpu_model());
    let ms = fql::experiments::bench::learner_step_ms(id, &algos, steps, precision)?;
    for (a, m) in algos.iter().zip(&ms) {
        println!("{a:<5} {m:>9.2} ms/step  {:>6.3}x the first", m / ms[0]);
    }
    Ok(())
}

fn bench_peer(peer: &std::path::Path, python: &std::path::Path, id: TaskId, threads: usize, steps: usize, rounds: usize) -> Result<()> {
    anyhow::ensure!(steps > 0 && rounds > 0, "--steps and --rounds must be at least 1");
    anyhow::ensure!(peer.join("fql.py").is_file(), "{} holds no fql.py: --peer is the authors' fql/ folder", peer.display());
    // Their bf16 is their training step under autocast; ours needs a bf16 kernel on this CPU.
    let mut precisions = vec![PrecisionSetting::F32];
    match resolve(PrecisionSetting::Bf16) {
        Ok(_) => precisions.push(PrecisionSetting::Bf16),
        Err(e) => println!("bf16 not compared: {e}"),
    }
    let commit = std::process::Command::new("git").arg("-C").arg(peer).args(["rev-parse", "--short", "HEAD"]).output().ok()
        .filter(|o| o.status.success()).map(|o| format!(" at {}", String::from_utf8_lossy(&o.stdout).trim())).unwrap_or_default();
    let rows = fql::experiments::bench::peer_comparison(python, peer, id, steps, threads, rounds, &precisions)?;
    println!("fql bench peer: FQL act + train step, {id}, {threads} thread(s) each, median of {steps} steps per round, {rounds} round(s) taken in turn (the authors', then ours)");
    println!("CPU {}; the authors' FQL: {}{commit}, torch {}", fql::experiments::bench::cpu_model(), peer.display(), rows[0].torch);
    println!("{:<56} {:>9} {:>10}   {}", "ours against theirs", "ours ms", "theirs ms", "theirs / ours (median of rounds, range)");
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        (v[(n - 1) / 2] + v[n / 2]) / 2.0
    };
    for row in &rows {
        let ratios: Vec<f64> = row.rounds.iter().map(|(o, t)| t / o).collect();
        let (low, high) = ratios.iter().fold((f64::INFINITY, 0.0f64), |(l, h), r| (l.min(*r), h.max(*r)));
        let label = format!("{} ({}) / {}", row.ours.precision, row.ours.isa, if row.peer_bf16 { "autocast bf16" } else { "f32" });
        let (ours, theirs) = (median(row.rounds.iter().map(|r| r.0).collect()), median(row.rounds.iter().map(|r| r.1).collect()));
        println!("{label:<56} {ours:>9.2} {theirs:>10.2}   {:.2}x ({low:.2}-{high:.2})", median(ratios));
    }
    Ok(())
}

fn bench_sims(id: TaskId, sims: &[usize], steps: u64) -> Result<()> {
    let Some(exe) = fql::nodes::bench::in_private_netns()? else { return Ok(()) };
    println!("fql bench sims, {id}: one fql_agent collecting {steps} lockstep steps (uniform warm-up actions) over DDS");
    let rows = fql::nodes::bench::sims(&exe, id, sims, steps)?;
    let one = rows.first().map(|r| r.1).unwrap_or(f64::NAN);
    for (n, sps) in &rows {
        println!("{n} simulator(s): {sps:.0} env steps/s ({:.2}x one)", sps / one);
    }
    Ok(())
}

fn bench_discriminator(checkpoint: &std::path::Path, lr: &[f64], batches: usize, held_out: usize) -> Result<()> {
    anyhow::ensure!(batches > 0 && held_out > 0 && !lr.is_empty(), "--batches, --held-out and --lr need at least one each");
    let fits = fql::experiments::bench::discriminator_sweep(checkpoint, lr, batches, held_out)
        .with_context(|| format!("measuring discriminators on {}", checkpoint.display()))?;
    println!("discriminators fitted to {}'s latent pairs ({batches} batches, one Adam step each), measured on {held_out} held-out batches; CPU {}", checkpoint.display(), fql::experiments::bench::cpu_model());
    println!("| shape | lr | held-out loss (chance 1.386) | held-out accuracy |\n|---|---|---|---|");
    for f in fits {
        println!("| {} | {} | {:.3} | {:.1} % |", f.shape, f.lr, f.loss, 100.0 * f.accuracy);
    }
    Ok(())
}

fn bench_checkpoint(env: &str, transitions: usize) -> Result<()> {
    let dir = tempfile_dir("fql-bench-checkpoint")?;
    let b = fql::experiments::bench::checkpoint(env.parse()?, transitions, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    let b = b?;
    println!("checkpoint of {env} with {} transitions in the buffer: {:.1} MB, saved in {:.2} s, loaded and verified in {:.2} s",
             b.transitions, b.bytes as f64 / 1e6, b.save_s, b.load_s);
    Ok(())
}

fn bench_offline_read(env: &str, transitions: usize) -> Result<()> {
    let dir = tempfile_dir("fql-bench-offline")?;
    let b = fql::experiments::bench::offline_read(env.parse()?, transitions, &dir.join("bench.mcap"));
    let _ = std::fs::remove_dir_all(&dir);
    let b = b?;
    println!("recording of {env} with {} transitions: {:.1} MB, written in {:.2} s; read into transitions in {:.2} s ({:.2} M transitions/s)",
             b.transitions, b.bytes as f64 / 1e6, b.write_s, b.read_s, b.transitions as f64 / b.read_s / 1e6);
    Ok(())
}

/// What `fql bench learn` was asked to do with its grid.
struct LearnAction {
    jobs: Option<usize>,
    runs: Option<std::path::PathBuf>,
    status: bool,
    slurm: Option<fql::experiments::slurm::SlurmOptions>,
    dry_run: bool,
    wait: bool,
    export: Option<std::path::PathBuf>,
    mixed_builds: bool,
    threads: usize,
    poll: f64,
    slurm_task: Option<usize>,
}

fn bench_learn(grid: &std::path::Path, a: LearnAction) -> Result<()> {
    use fql::experiments::{grid, slurm as cluster};
    let grid_file = grid;
    let (g, out) = grid::Grid::load(grid_file)?;
    let out = a.runs.unwrap_or(out);
    anyhow::ensure!(a.threads > 0, "--threads takes a positive number");
    let exe = std::env::current_exe().context("the fql executable")?;
    if let Some(index) = a.slurm_task {
        return cluster::run_task(&exe, &g, &out, index, a.threads);
    }
    if let Some(dest) = a.export {
        let e = grid::export(&g, &out, &dest)?;
        for r in &e.runs {
            println!("{}", r.display());
        }
        println!("{} finished runs' small logs in {}; {} runs not finished, not copied", e.runs.len(), dest.display(), e.unfinished);
        return Ok(());
    }
    if let Some(opts) = &a.slurm {
        g.check_one_build(&out, a.mixed_builds)?;
        if let Some(job) = cluster::submit(&exe, grid_file, &g, &out, opts, a.dry_run)? {
            println!("submitted job {job}: fql bench learn {} --runs {} --status (or --wait)", grid_file.display(), out.display());
        }
        if !a.wait || a.dry_run {
            return Ok(());
        }
    }
    if a.wait {
        return wait_for_grid(&g, &out, std::time::Duration::from_secs_f64(a.poll.max(0.1)));
    }
    if a.status {
        return print_grid_status(&g, &out);
    }
    let jobs = a.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    g.check_one_build(&out, a.mixed_builds)?;
    grid::run(&exe, &g, &out, jobs)?;
    grid_report(&g, &out)
}

/// `fql bench learn --status`: each run's state (the scheduler's word where it has one) and what is left.
fn print_grid_status(g: &fql::experiments::grid::Grid, out: &std::path::Path) -> Result<()> {
    use fql::experiments::{grid, slurm as cluster};
    println!("{} ({} steps per run)", out.display(), g.steps);
    let statuses = grid::status(g, out)?;
    for (s, standing) in statuses.iter().zip(cluster::standings(out, &statuses)?) {
        let line = s.line(g.steps).replacen(s.state_name(), &format!("{:>8}", standing.state), 1);
        match standing.detail {
            Some(r) => println!("{line}  {r}"),
            None => println!("{line}"),
        }
    }
    let (done, all, left) = grid::remaining(&statuses, g.steps);
    let left = left.map_or("unknown until every task and algorithm has a rate".into(), |s| {
        format!("{} of one core at the runs' rates", fql::train::progress::clock(std::time::Duration::from_secs_f64(s)))
    });
    println!("{done} of {all} runs done; left: {left}");
    Ok(())
}

/// The viewer and recorder a training run asked for, started before the run so that a bad target fails
/// at once.
fn outputs(rerun: Option<&fql::telemetry::viewer::RerunTarget>, record: Option<&std::path::Path>, task: Option<&fql::envs::TaskSpec>) -> Result<fql::train::drive::Outputs> {
    use fql::telemetry::recording::{Recorder, RecordingInfo};
    let viewer = rerun.map(|t| fql::telemetry::viewer::Viewer::start(t, RERUN_APPLICATION)).transpose()?;
    let recorder = match (record, task) {
        (Some(path), Some(spec)) => Some(Recorder::create(path, RecordingInfo::of(spec, "fql train"))?),
        (Some(_), None) => anyhow::bail!("--record with --resume: give --record to the run's first start"),
        (None, _) => None,
    };
    Ok(fql::train::drive::Outputs { viewer, recorder })
}

fn train(info: &RunInfo, mut task: GymTask, out: &std::path::Path, config: Option<PathBuf>, overrides: &[String], outputs: fql::train::drive::Outputs) -> Result<()> {
    let config = fql::train::config_file::run_config(&info.task, info.algo, config.as_deref(), overrides)?;
    let mut eval_task = info.task_record()?.open(TaskOptions::default())?;
    let mut progress = fql::train::progress::Reporter::new(Some(info.steps)).with_file(out.join(fql::train::progress::PROGRESS_FILE));
    let summary = match &info.offline {
        Some(recording) => fql::train::drive::offline(info, &config, recording, &mut eval_task, out, outputs.viewer, &mut |p| progress.update(p))?,
        None => {
            fql::train::drive::online(info, &config, &mut task, &mut eval_task, out, outputs, &mut |p| progress.update(p))?
        }
    };
    print_summary(progress, &summary);
    Ok(())
}

fn resume(dir: &std::path::Path, changes: &Resume, outputs: fql::train::drive::Outputs) -> Result<()> {
    let info = RunInfo::load(dir)?;
    let record = info.task_record()?;
    let mut task = record.open(info.training_task_options())?;
    let mut eval_task = record.open(TaskOptions::default())?;
    let mut progress = fql::train::progress::Reporter::new(Some(changes.steps.unwrap_or(info.steps))).with_file(dir.join(fql::train::progress::PROGRESS_FILE));
    let summary = fql::train::drive::resumed(dir, &mut task, &mut eval_task, changes, outputs, &mut |p| progress.update(p))?;
    print_summary(progress, &summary);
    Ok(())
}

/// A fresh scratch directory under the system's temporary directory.
fn tempfile_dir(prefix: &str) -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("{prefix}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir)
}

/// The end of a training run: every evaluation, and where its checkpoint is.
fn print_summary(mut progress: fql::train::progress::Reporter, summary: &fql::train::run_dir::RunSummary) {
    progress.finish();
    for e in &summary.evaluations {
        println!("step {:>8}: evaluation mean return {:.2}", e.step, e.mean);
    }
    println!("{} episodes; checkpoint {}", summary.episodes, summary.checkpoint.display());
}

/// A normalised action component this close to ±1 is at the bound.
const AT_BOUND: f32 = 0.999;

/// A perturbation file read, with what a user needs to find a mistake in it.
fn read_perturbations(file: &std::path::Path) -> Result<fql::envs::perturb::Perturbations> {
    fql::envs::perturb::Perturbations::read(file).map_err(anyhow::Error::msg)
}

/// The task options of an evaluation under `--perturb FILE`, said first, so that a table is never read
/// without the settings it ran under.
fn eval_perturbations(file: Option<&std::path::Path>) -> Result<TaskOptions> {
    let perturb = file.map(read_perturbations).transpose()?;
    if let (Some(p), Some(file)) = (&perturb, file) {
        println!("perturbed as {}: {}", file.display(), p.summary());
    }
    Ok(TaskOptions { perturb, ..TaskOptions::default() })
}

fn eval(checkpoint: &std::path::Path, env: Option<&str>, episodes: usize, json: bool, options: TaskOptions) -> Result<()> {
    let loaded = fql::train::checkpoint::load_verified(checkpoint)?;
    let mut task = match env {
        Some(env) => env.parse::<TaskChoice>()?.open(options)?,
        None => loaded.manifest.task_record()?.open(options)?,
    };
    loaded.check_task(task.record())?;
    let id = task.spec().name.clone();
    let (mut agent, _, algo) = loaded.agent(task.spec(), None)?;
    let train_steps = agent.learner.params().train_steps;
    // How many action components sit at the box's bounds: a policy pinned there (a saturated tanh, which
    // passes no gradient) acts the same in every state.
    let (mut components, mut at_bound) = (0usize, 0usize);
    let played = fql::train::evaluate::evaluate_policy(&mut task, episodes, |obs| {
        let decision = agent.policy(obs)?;
        components += decision.action.len();
        at_bound += decision.action.iter().filter(|a| a.abs() >= AT_BOUND).count();
        Ok(decision.env_action)
    })?;
    let mean = print_episodes(&played, json);
    println!("{algo} on {id}: mean return {mean:.3} over {episodes} episodes ({} after {} environment steps and {train_steps} training steps)",
             loaded.path.display(), agent.env_steps);
    println!("actions at the bounds (|a| ≥ {AT_BOUND} in normalised units): {:.1} % of {components} components",
             100.0 * at_bound as f64 / components.max(1) as f64);
    Ok(())
}

fn info(path: &std::path::Path) -> Result<()> {
    let named = path.to_str().filter(|p| p.parse::<TaskId>().is_ok() || (p.ends_with(".toml") && path.is_file()));
    if let Some(task) = named {
        return task_info(&task.parse()?);
    }
    let generation = fql::train::checkpoint::resolve(path)?;
    let m = fql::train::checkpoint::manifest(&generation)?;
    println!("task {}\nalgo {}\nenv_steps {}\ntrain_steps {}", m.task, m.algo, m.env_steps, m.counters.get("train_steps").copied().unwrap_or(0));
    // `env`: what `--env` takes for this task (a task file's path, or the shipped task's name).
    match &m.task_record {
        Some(r) => {
            println!("env {r}");
            if let Some(file) = &r.file {
                println!("task_file {}", file.display());
            }
            println!("model_sha256 {}", r.model_sha256);
        }
        None => println!("env {}", m.task),
    }
    println!("generation {}", generation.display());
    // A run directory, or a checkpoint directory inside one, says what the run is.
    let run = [path, generation.as_path()].into_iter().flat_map(|p| p.ancestors().take(3)).find(|d| d.join(fql::train::run_dir::RUN_FILE).is_file());
    if let Some(dir) = run {
        let r = RunInfo::load(dir)?;
        println!("run {}\nseed {}\nsteps {}\nthreads {}", dir.display(), r.seed, r.steps, r.threads);
    }
    Ok(())
}

/// What a task is, as the learners and a robot stack see it: one `key value` line each.
fn task_info(choice: &TaskChoice) -> Result<()> {
    let task = choice.open(TaskOptions::default())?;
    let (spec, record) = (task.spec(), task.record());
    println!("task {}", spec.name);
    if let Some(file) = &record.file {
        println!("task_file {}", file.display());
    }
    println!("model_sha256 {}", record.model_sha256);
    println!("floating_base {}", task.base_body().is_some());
    println!("obs_dim {}\naction_dim {}\ncontrol_rate_hz {}\ndt {}\nmax_episode_steps {}", spec.obs_dim, spec.action_dim, spec.control_rate_hz, spec.dt, spec.max_episode_steps);
    let parts: Vec<String> = task.observation_layout().iter().map(|(part, n)| format!("{part}:{n}")).collect();
    println!("observation {}", parts.join(" "));
    println!("joints {}\nactuators {}", spec.joint_names.join(" "), spec.actuator_names.join(" "));
    let bounds: Vec<String> = spec.action_low.iter().zip(&spec.action_high).map(|(l, h)| format!("[{l}, {h}]")).collect();
    println!("action_bounds {}", bounds.join(" "));
    Ok(())
}

/// Prints each evaluation episode's return and length (and, with `json`, all of them as one JSON line);
/// returns the mean return.
fn print_episodes(played: &[fql::envs::Episode], json: bool) -> f64 {
    for (i, e) in played.iter().enumerate() {
        println!("episode {i}: return {:.3} length {}", e.ret, e.length);
    }
    if json {
        let episodes: Vec<serde_json::Value> = played.iter().map(|e| serde_json::json!({"return": e.ret, "length": e.length})).collect();
        println!("{}", serde_json::json!({ "episodes": episodes }));
    }
    played.iter().map(|e| e.ret).sum::<f64>() / played.len() as f64
}

fn eval_random(env: &str, episodes: usize, json: bool, options: TaskOptions) -> Result<()> {
    let mut task = env.parse::<TaskChoice>()?.open(options)?;
    let id = task.spec().name.clone();
    let mut policy = RandomPolicy::new(&task, 0);
    let played = fql::train::evaluate::evaluate_policy(&mut task, episodes, |_| Ok(policy.act()))?;
    let mean = print_episodes(&played, json);
    println!("uniform random policy on {id}: mean return {mean:.3} over {episodes} episodes");
    Ok(())
}

/// Prints the table (and returns it) and writes the PNGs.
/// `mechanism`: none, no mechanism table; 0, at each evaluation; N, every N steps.
/// `evaluations`: also every evaluation of every run.
fn report(paths: &[PathBuf], out: Option<PathBuf>, evaluations: bool, mechanism: Option<u64>) -> Result<String> {
    use fql::experiments::report;
    let runs: Vec<report::RunData> = paths
        .iter()
        .filter(|p| {
            let dir = p.is_dir();
            if !dir {
                tracing::info!("skipping {}: not a directory", p.display());
            }
            dir
        })
        .map(|p| report::load_run(p))
        .collect::<Result<_>>()?;
    anyhow::ensure!(!runs.is_empty(), "no run directories among {paths:?}");
    let summaries = report::summarize(&runs)?;
    let mut table = report::table(&summaries);
    let comparisons = report::comparison_table(&summaries);
    if !comparisons.is_empty() {
        table = format!("{table}\n{comparisons}");
    }
    let critics = report::critic_table(&runs);
    if !critics.is_empty() {
        table = format!("{table}\n{critics}");
    }
    let makers = report::made_by(&runs);
    if !makers.is_empty() {
        table = format!("{table}\n{makers}");
    }
    if evaluations {
        table.push_str(&report::evaluations_table(&runs));
    }
    if let Some(every) = mechanism {
        table.push_str(&report::mechanism_table(&runs, (every > 0).then_some(every))?);
    }
    print!("{table}");
    let out = out.unwrap_or_else(|| runs[0].dir.parent().map(|p| p.to_path_buf()).unwrap_or_default());
    let out = if out.as_os_str().is_empty() { PathBuf::from(".") } else { out };
    for png in report::plot(&summaries, &out)? {
        println!("learning curves: {}", png.display());
    }
    for png in report::action_plots(&runs, &out)? {
        println!("buffer against orthonormal actions (Figure 5): {}", png.display());
    }
    Ok(table)
}

fn rollout(choice: &TaskChoice, episodes: usize, seed: u64) -> Result<()> {
    let mut task = choice.open(TaskOptions::default())?;
    let mut policy = RandomPolicy::new(&task, seed);
    let start = std::time::Instant::now();
    let mut total_steps = 0;
    for episode in 0..episodes {
        let e = fql::envs::play_episode(&mut task, seed.wrapping_add(episode as u64), |_, _| Ok::<_, fql::envs::EnvError>(policy.act()), |_| {})?;
        let (ret, len) = (e.ret, e.length);
        total_steps += len;
        println!("episode {episode}: return {ret:.3} length {len}");
    }
    println!("{total_steps} steps at {:.0} steps/s", total_steps as f64 / start.elapsed().as_secs_f64());
    Ok(())
}

fn bench_train_step(id: TaskId, threads: usize, steps: usize, precision: PrecisionSetting) -> Result<()> {
    let b = fql::experiments::bench::train_step(id, steps, threads, precision)?;
    println!("FQL act + train step, {id}, {} thread(s), {} steps", b.threads, b.steps);
    println!("precision {} ({}), CPU {}", b.precision.precision, b.precision.isa, fql::experiments::bench::cpu_model());
    println!("{:<26} {:>10} {:>10} {:>12} {:>10}", "part", "ms/step", "GFLOP", "floor ms", "share");
    for (name, ms, gflop) in &b.parts {
        let floor = gflop / b.peak_gflops * 1e3;
        let share = if *ms > 0.0 { floor / ms } else { 0.0 };
        println!("{name:<26} {ms:>10.2} {gflop:>10.3} {floor:>12.2} {:>9.0}%", share * 100.0);
    }
    let floor = b.flops_per_step / 1e9 / b.peak_gflops * 1e3;
    println!("{:<26} {:>10.2} {:>10.3} {:>12.2} {:>9.0}%", "total (median step)", b.ms_per_step, b.flops_per_step / 1e9, floor, b.peak_share() * 100.0);
    println!("matmul peak (4096x512 @ 512x512, same kernels and precision, inputs already rounded, best of 3 spread over the run): {:.1} GFLOP/s; achieved {:.1} GFLOP/s", b.peak_gflops, b.achieved_gflops());
    println!("ms_per_step={:.2} peak_share={:.3} precision={}", b.ms_per_step, b.peak_share(), b.precision.precision);
    Ok(())
}

fn bench_matmul(threads: usize, reps: usize) -> Result<()> {
    let bf16 = resolve(PrecisionSetting::Bf16);
    println!("matrix products through the learners' kernels, {threads} thread(s), best of {reps}, CPU {}", fql::experiments::bench::cpu_model());
    match &bf16 {
        Ok(r) => println!("f32: {}; bf16: {}", fql::nn::matmul::f32_isa(), r.isa),
        Err(e) => println!("f32: {}; bf16 not measured: {e}", fql::nn::matmul::f32_isa()),
    }
    println!("{:>24} {:>10} {:>12} {:>16} {:>8}", "m x k x n", "f32 GF/s", "bf16 GF/s", "bf16+round GF/s", "ratio");
    // The learners' shapes: batch rows (256), target and background candidates (4096), first layers over a
    // state and action (k = 14 at Hopper, 23 at Walker2d and HalfCheetah, 35 at Ant) and their gradients'
    // neighbours, latent heads, hidden 256 and 750, and weight gradients (Aᵀ·B).
    let shapes: [(usize, usize, usize, bool); 21] = [
        (4096, 512, 512, false), (256, 512, 512, false), (4096, 256, 256, false), (256, 256, 256, false),
        (4096, 750, 750, false), (512, 750, 750, false), (750, 512, 750, true), (256, 4096, 256, true),
        (256, 512, 3, false), (256, 256, 1, false), (512, 512, 6, false), (512, 512, 6, true), (128, 750, 750, false),
        (4096, 14, 256, false), (4096, 23, 256, false), (4096, 23, 750, false), (4096, 32, 750, false),
        (4096, 35, 750, false), (4096, 48, 750, false), (4096, 64, 750, false), (512, 128, 750, false),
    ];
    for (m, k, n, t) in shapes {
        let (f, _) = fql::experiments::bench::matmul_gflops(m, k, n, t, reps, false)?;
        let label = format!("{m}x{k}x{n}{}", if t { " (AT B)" } else { "" });
        match &bf16 {
            Ok(_) => {
                let (b, bw) = fql::experiments::bench::matmul_gflops(m, k, n, t, reps, true)?;
                let note = if !Precision::Bf16.bf16_for(n, k) { "  (below the bf16 thresholds: the learners run it in f32)" } else { "" };
                println!("{label:>24} {f:>10.1} {b:>12.1} {bw:>16.1} {:>7.2}x{note}", bw / f);
            }
            Err(_) => println!("{label:>24} {f:>10.1} {:>12} {:>16} {:>8}", "-", "-", "-"),
        }
    }
    Ok(())
}

/// The grid's report (report.md and the plots in its directory).
fn grid_report(g: &fql::experiments::grid::Grid, out: &std::path::Path) -> Result<()> {
    let dirs: Vec<PathBuf> = g.runs(out)?.into_iter().map(|r| r.dir).collect();
    let table = report(&dirs, Some(out.to_path_buf()), true, Some(0))?;
    write_atomically(&out.join("report.md"), table.as_bytes())?;
    println!("table: {}", out.join("report.md").display());
    Ok(())
}

/// `--wait`: until no run of the grid is running or queued; then the report, and an error if some run did
/// not finish.
fn wait_for_grid(g: &fql::experiments::grid::Grid, out: &std::path::Path, poll: std::time::Duration) -> Result<()> {
    let runs = fql::experiments::slurm::wait_until_settled(g, out, poll)?;
    let unfinished: Vec<String> = runs.iter().filter(|(_, s)| s.state != "done")
        .map(|(st, s)| format!("{} {}{}", st.name(), s.state, s.detail.as_ref().map(|r| format!(": {r}")).unwrap_or_default())).collect();
    if unfinished.is_empty() {
        println!("every run of {} is done", out.display());
    }
    grid_report(g, out)?;
    anyhow::ensure!(unfinished.is_empty(), "{} run(s) did not finish: {}", unfinished.len(), unfinished.join("; "));
    Ok(())
}

fn bench_ros(id: TaskId, round_trips: usize, warmup: u64, train: u64) -> Result<()> {
    use fql::nodes::bench::{percentile, run, in_private_netns};
    let Some(exe) = in_private_netns()? else { return Ok(()) };
    let b = run(&exe, id, round_trips, warmup, train)?;
    let (rtt, act) = (&b.round_trips_ms, &b.act_ms);
    println!("fql bench ros, {id}, inside a private network namespace (lo only), on {} ({} CPUs)", fql::provenance::cpu_model(), std::thread::available_parallelism().map_or(0, |n| n.get()));
    println!("serve: observation -> action over DDS, {} round trips: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
             rtt.len(), percentile(rtt, 0.5), percentile(rtt, 0.99), rtt.last().copied().unwrap_or(f64::NAN));
    println!("       of which acting (128 candidates, in-process): p50 {:.3} ms, p99 {:.3} ms", percentile(act, 0.5), percentile(act, 0.99));
    let (off, assess) = (&b.round_trips_off_ms, &b.assess_ms);
    println!("       of which the unsure scores (in-process): p50 {:.3} ms, p99 {:.3} ms; the same round trips with --when-unsure off: p50 {:.3} ms, p99 {:.3} ms (with/without p50 {:.3})",
             percentile(assess, 0.5), percentile(assess, 0.99), percentile(off, 0.5), percentile(off, 0.99), percentile(rtt, 0.5) / percentile(off, 0.5));
    let st = &b.state_round_trips_ms;
    println!("robot: joint state -> Float64MultiArray command over DDS (--joint-states, one command per state), {} round trips: p50 {:.3} ms, p99 {:.3} ms",
             st.len(), percentile(st, 0.5), percentile(st, 0.99));
    let (dds, local) = (b.train_steps as f64 / b.dds_seconds, b.train_steps as f64 / b.in_process_seconds);
    println!("lockstep training, {} steps ({warmup} warm-up + {train} training), wall time from start to final checkpoint:", b.train_steps);
    println!("       over DDS (fql_sim + fql_agent) {:.1} s = {dds:.1} steps/s; in-process (fql train) {:.1} s = {local:.1} steps/s", b.dds_seconds, b.in_process_seconds);
    println!("serve_p50_ms={:.3} serve_p99_ms={:.3} serve_unsure_off_p50_ms={:.3} unsure_p50_ms={:.3} state_p50_ms={:.3} state_p99_ms={:.3} lockstep_ratio={:.3}",
             percentile(rtt, 0.5), percentile(rtt, 0.99), percentile(off, 0.5), percentile(assess, 0.5), percentile(st, 0.5), percentile(st, 0.99), dds / local);
    Ok(())
}

fn bench_env(envs: Vec<String>, steps: usize, python: Option<PathBuf>) -> Result<()> {
    let tasks: Vec<TaskId> = if envs.is_empty() {
        TaskId::ALL.to_vec()
    } else {
        envs.iter().map(|e| e.parse()).collect::<Result<_, _>>()?
    };
    let python = python.unwrap_or_else(fql::experiments::bench::reference_python);
    // The engine columns time mj_step alone on each side: Debian's libmujoco against the PyPI wheel's.
    println!(
        "{:<16} {:>12} {:>12} {:>7}   {:>14} {:>14} {:>7}",
        "task", "fql env/s", "gym env/s", "ratio", "fql mj_step/s", "gym mj_step/s", "ratio"
    );
    for row in fql::experiments::bench::env_speed(&tasks, steps, &python)? {
        let f = row.fql;
        match row.gymnasium {
            Ok(g) => println!(
                "{:<16} {:>12.0} {:>12.0} {:>6.2}x   {:>14.0} {:>14.0} {:>6.2}x",
                row.task,
                f.steps_per_s,
                g.steps_per_s,
                f.steps_per_s / g.steps_per_s,
                f.mj_steps_per_s,
                g.mj_steps_per_s,
                f.mj_steps_per_s / g.mj_steps_per_s
            ),
            Err(e) => println!(
                "{:<16} {:>12.0} {:>12} {:>7}   {:>14.0} {:>14} {:>7}   (Gymnasium not measured: {e:#})",
                row.task, f.steps_per_s, "n/a", "n/a", f.mj_steps_per_s, "n/a", "n/a"
            ),
        }
    }
    Ok(())
}
