//! `fql`: replay, rollouts and benchmarks from the command line.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use fql::envs::replay::{replay, Case};
use fql::atomic_file::write_atomically;
use fql::bench::RandomPolicy;
use fql::envs::{GymTask, Task, TaskId, TaskOptions};

#[derive(Parser)]
#[command(name = "fql", version, about = "Frictional Q-learning on MuJoCo")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Re-simulate an initial state and action sequence; one JSON line per environment step.
    Replay {
        #[arg(long)]
        env: String,
        #[arg(long)]
        case: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Run episodes of a uniformly random policy and print their returns.
    Rollout {
        #[arg(long, default_value = "Hopper-v4")]
        env: String,
        #[arg(long, default_value_t = 3)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: Bench,
    },
}

#[derive(Subcommand)]
enum Bench {
    /// Environment steps per second per task, beside Gymnasium's in the same run.
    Env {
        /// Tasks to measure (default: all five).
        #[arg(long = "env")]
        envs: Vec<String>,
        #[arg(long, default_value_t = 20_000)]
        steps: usize,
        /// Python interpreter with gymnasium installed (default: $FQL_PYTHON, else .venv/bin/python).
        #[arg(long)]
        python: Option<PathBuf>,
    },
    /// Milliseconds per FQL environment step (act + one training step) and the share of the measured
    /// matrix-multiply peak it reaches.
    TrainStep {
        #[arg(long, default_value = "Hopper-v4")]
        env: String,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        #[arg(long, default_value_t = 30)]
        steps: usize,
    },
}

fn main() {
    fql::tune_allocator();
    // The thread count must be fixed before rayon or candle start their pools.
    if let Some(t) = threads_flag() {
        std::env::set_var("RAYON_NUM_THREADS", &t);
        std::env::set_var("CANDLE_NUM_THREADS", &t);
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("fql: error: {e:#}");
        std::process::exit(1);
    }
}

/// The value of a `--threads N` / `--threads=N` flag, read before clap so it can set the pools' size.
fn threads_flag() -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter().enumerate().find_map(|(i, a)| {
        a.strip_prefix("--threads=").map(str::to_string).or_else(|| (a == "--threads").then(|| args.get(i + 1).cloned()).flatten())
    })
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Replay { env, case, out } => {
            let id: TaskId = env.parse()?;
            let case = Case::load(&case)?;
            // Buffered and renamed into place at the end, so a failed replay never leaves a partial OUT.
            let mut lines = Vec::new();
            let steps = replay(id, &case, |step| -> Result<()> {
                serde_json::to_writer(&mut lines, step)?;
                lines.push(b'\n');
                Ok(())
            })?;
            write_atomically(&out, &lines).with_context(|| format!("cannot write {}", out.display()))?;
            tracing::debug!("replayed {steps} steps of {id}");
            Ok(())
        }
        Command::Rollout { env, episodes, seed } => rollout(env.parse()?, episodes, seed),
        Command::Bench { what: Bench::Env { envs, steps, python } } => bench_env(envs, steps, python),
        Command::Bench { what: Bench::TrainStep { env, threads, steps } } => bench_train_step(env.parse()?, threads, steps),
    }
}

fn rollout(id: TaskId, episodes: usize, seed: u64) -> Result<()> {
    let mut task = GymTask::new(id, TaskOptions::default())?;
    let mut policy = RandomPolicy::new(&task, seed);
    let start = std::time::Instant::now();
    let mut total_steps = 0;
    for episode in 0..episodes {
        task.reset(seed.wrapping_add(episode as u64))?;
        let (mut ret, mut len) = (0.0, 0);
        loop {
            let s = task.step(&policy.act())?;
            ret += s.reward;
            len += 1;
            if s.terminated || s.truncated {
                break;
            }
        }
        total_steps += len;
        println!("episode {episode}: return {ret:.3} length {len}");
    }
    println!("{total_steps} steps at {:.0} steps/s", total_steps as f64 / start.elapsed().as_secs_f64());
    Ok(())
}

fn bench_train_step(id: TaskId, threads: usize, steps: usize) -> Result<()> {
    let b = fql::bench::train_step(id, steps, threads)?;
    println!("FQL act + train step, {id}, {} thread(s), {} steps", b.threads, b.steps);
    println!("{:<26} {:>10} {:>10} {:>12} {:>10}", "part", "ms/step", "GFLOP", "floor ms", "share");
    for (name, ms, gflop) in &b.parts {
        let floor = gflop / b.peak_gflops * 1e3;
        let share = if *ms > 0.0 { floor / ms } else { 0.0 };
        println!("{name:<26} {ms:>10.2} {gflop:>10.3} {floor:>12.2} {:>9.0}%", share * 100.0);
    }
    let floor = b.flops_per_step / 1e9 / b.peak_gflops * 1e3;
    println!("{:<26} {:>10.2} {:>10.3} {:>12.2} {:>9.0}%", "total", b.ms_per_step, b.flops_per_step / 1e9, floor, b.peak_share() * 100.0);
    println!("matmul peak (4096x512 @ 512x512, same kernels): {:.1} GFLOP/s; achieved {:.1} GFLOP/s", b.peak_gflops, b.achieved_gflops());
    println!("ms_per_step={:.2} peak_share={:.3}", b.ms_per_step, b.peak_share());
    Ok(())
}

fn bench_env(envs: Vec<String>, steps: usize, python: Option<PathBuf>) -> Result<()> {
    let tasks: Vec<TaskId> = if envs.is_empty() {
        TaskId::ALL.to_vec()
    } else {
        envs.iter().map(|e| e.parse()).collect::<Result<_, _>>()?
    };
    let python = python.unwrap_or_else(fql::bench::reference_python);
    // The engine columns time mj_step alone on each side: Debian's libmujoco against the PyPI wheel's.
    println!(
        "{:<16} {:>12} {:>12} {:>7}   {:>14} {:>14} {:>7}",
        "task", "fql env/s", "gym env/s", "ratio", "fql mj_step/s", "gym mj_step/s", "ratio"
    );
    for row in fql::bench::env_speed(&tasks, steps, &python)? {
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
