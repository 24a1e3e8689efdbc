//! `fql_agent`: online training or policy serving as a ROS 2 node (see `fql::nodes::agent`).

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;

use fql::envs::TaskChoice;
use fql::nodes::command_line;
use fql::nodes::ros_args::NodeNames;

use fql::nodes::agent::{AgentMode, AgentOptions, LifecycleMode};
use fql::nodes::robot::SafeCommand;

#[derive(Parser)]
#[command(name = "fql_agent", version, after_help = command_line::ROS_ARGS_HELP, about = "FQL as a ROS 2 node: learns online from fql_sim, or serves a checkpoint")]
struct Cli {
    /// The task: a shipped one (Hopper-v4, ...) or a task file (PATH.toml, docs/tasks.md) (default: Hopper-v4
    /// for a new training run; a resumed run's or a served checkpoint's own, and another one is refused,
    /// naming the difference).
    #[arg(long)]
    env: Option<String>,
    #[arg(long, value_enum, default_value_t = AgentMode::Train)]
    mode: AgentMode,
    /// train: the learner (default fql); serve: the learner served, refusing a checkpoint of another (default:
    /// the checkpoint's own).
    #[arg(long, value_enum)]
    algo: Option<fql::agent::Algo>,
    /// serve: a run directory, its checkpoint/, or one step-N/ in it.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// train: the run directory to create (as `fql train --out`; default runs/agent); one that already holds
    /// a run is refused (see --move-aside, --resume).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// train: if --out already holds a run, rename it to DIR.old-N (the first free N) and start anew there.
    #[arg(long, conflicts_with = "resume")]
    move_aside: bool,
    /// train: the run's seed (default 0; with --resume: the run's own, and only it is accepted).
    #[arg(long, allow_negative_numbers = true)]
    seed: Option<u64>,
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one config value, e.g. --set fql.beta=2.0 (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,
    /// The matrix products' precision: auto (bf16 where the CPU has AMX or bf16 is measured faster), f32 or bf16 (train: as
    /// `--set common.precision`; serve: instead of the checkpoint's setting).
    #[arg(long, value_enum)]
    precision: Option<fql::nn::matmul::PrecisionSetting>,
    /// Namespace of the node and its topics, e.g. /sim0 (the same as --ros-args -r __ns:=/sim0; give one).
    #[arg(long, default_value = "")]
    namespace: String,
    /// train: stop (with a checkpoint) after this many environment steps.
    #[arg(long, allow_negative_numbers = true)]
    steps: Option<u64>,
    /// Threads for the matrix multiplies (default 1; with --resume: the run's own).
    #[arg(long, allow_negative_numbers = true)]
    threads: Option<usize>,
    /// train: continue the run in DIR (as --out wrote it) from its latest checkpoint (its task, algorithm,
    /// seed and config are the run's own: --env, --algo, --seed, --config, --set and --precision given again
    /// must equal them, so the command that started a run resumes it; --steps, --threads and
    /// --checkpoint-every may change).
    #[arg(long, value_name = "DIR", conflicts_with = "out")]
    resume: Option<PathBuf>,
    /// train, with --resume: continue from this older generation of the run's checkpoint (step-N, as the
    /// refusal of a damaged newest one names it); newer ones are kept aside as abandoned-step-N, and what the
    /// run logged after step N is dropped.
    #[arg(long, value_name = "step-N", requires = "resume")]
    from_generation: Option<String>,
    /// Namespaces of the simulators to learn from or serve, e.g. --sims /sim0,/sim1 (default: --namespace).
    #[arg(long, value_delimiter = ',')]
    sims: Vec<String>,
    /// train: checkpoint every N steps besides every evaluation (and on SIGINT/SIGTERM).
    #[arg(long, allow_negative_numbers = true, value_name = "N")]
    checkpoint_every: Option<u64>,
    /// train: telemetry to Rerun, save=PATH.rrd or connect[=HOST:PORT] (default 127.0.0.1:9876). An absent
    /// or vanished viewer never stops or slows training.
    #[arg(long, value_name = "save=PATH|connect[=ADDR]")]
    rerun: Option<fql::telemetry::viewer::RerunTarget>,
    /// Record every observation received and every action and status published: PATH.mcap (one MCAP file)
    /// or a directory (a rosbag2 bag: metadata.yaml and its MCAP file).
    #[arg(long, value_name = "PATH.mcap|BAG_DIR")]
    record: Option<PathBuf>,
    /// serve: also publish each action as std_msgs/msg/Float64MultiArray on TOPIC, one value per actuator in
    /// the model's order (the actuator_names parameter), in actuator units: what a ros2_control
    /// forward_command_controller takes on its commands topic.
    #[arg(long, value_name = "TOPIC")]
    command_topic: Option<String>,
    /// serve: switch to each new checkpoint a training run saves under --checkpoint (a run or checkpoint
    /// directory), between two requests.
    #[arg(long)]
    follow: bool,
    /// serve: build each observation from this sensor_msgs/msg/JointState topic (e.g. ros2_control's
    /// /joint_states; joints matched by name, in any order) instead of fql_msgs/msg/Observation, and command
    /// at --control-rate. Humanoid-v4 is refused (its observation needs more than joint states and odometry).
    #[arg(long, value_name = "TOPIC")]
    joint_states: Option<String>,
    /// serve, with --joint-states: the floating base's nav_msgs/msg/Odometry topic (Ant-v4; pose in odom,
    /// twist in the base frame, as REP 105).
    #[arg(long, value_name = "TOPIC")]
    odometry: Option<String>,
    /// With --joint-states: commands per second on a timer, from the newest state (default: the task's
    /// control rate, Hopper-v4 125); 0: one command per joint state received (a lockstep simulator, a test).
    #[arg(long, allow_negative_numbers = true, value_name = "HZ")]
    control_rate: Option<f64>,
    /// With --joint-states: seconds after which the newest state is too old to act on; commanding then stops
    /// with the safe command (once) until a fresh state comes (default: three control periods; with
    /// --control-rate 0, three of the intervals the states have been coming at, at least three control
    /// periods, and 1 s until a second state has come).
    #[arg(long, allow_negative_numbers = true, value_name = "SECONDS")]
    state_timeout: Option<f64>,
    /// serve: managed starts unconfigured and waits for the lifecycle services (ros2 lifecycle set
    /// /fql_agent configure, then activate); auto configures and activates itself at start.
    #[arg(long, value_enum, default_value_t = LifecycleMode::Auto)]
    lifecycle: LifecycleMode,
    /// serve: what deactivation and a stale state send on the command topic: zero (zero effort on every
    /// actuator; the default) or hold (the last command again).
    #[arg(long, value_enum)]
    safe_command: Option<SafeCommand>,
    /// serve: what a run of unsure actions brings (each action's scores go out on /fql/unsure unless off,
    /// docs/unsure.md): warn (say so on /fql/unsure, /diagnostics and the log; the default), hold (send the
    /// last action again instead) or zero (send zero on every actuator instead), after --unsure-after unsure
    /// actions in a row, until one is sure again; off computes no scores. hold and zero refuse a checkpoint
    /// without a calibration.
    #[arg(long, value_enum)]
    when_unsure: Option<fql::agent::unsure::WhenUnsure>,
    /// serve: an action is unsure when the watched score is at or past this quantile of what the checkpoint's
    /// held-out buffer states scored (default 0.999).
    #[arg(long, value_name = "Q", allow_negative_numbers = true)]
    unsure_quantile: Option<f64>,
    /// serve: unsure actions in a row before --when-unsure hold|zero takes over (default 3).
    #[arg(long, value_name = "N", allow_negative_numbers = true)]
    unsure_after: Option<u32>,
    /// serve: the one score watched: action-surprise (FQL's cVAE), critic-gap (twin critics) or
    /// state-distance (default: the highest quantile of the scores the model has).
    #[arg(long, value_enum)]
    unsure_score: Option<fql::agent::unsure::Score>,
    /// At the end, print the counts as one JSON line (for scripts) instead of a sentence.
    #[arg(long)]
    json: bool,
}

fn main() {
    fql::tune_allocator();
    let line = command_line::parse::<Cli>("fql_agent", std::env::args_os(), |c| &c.namespace).unwrap_or_else(|e| e.exit());
    fql::nodes::default_ros_distro();
    // A resumed run keeps its own thread count unless told another.
    let run_threads = line.cli.resume.as_deref().and_then(|dir| fql::train::run_dir::RunInfo::load(dir).ok()).map(|i| i.threads);
    fql::set_compute_threads(line.cli.threads.or(run_threads).unwrap_or(1));
    fql::init_logging_as(line.log_filter());
    if let Err(e) = run(line.cli, line.names, line.use_sim_time) {
        eprintln!("fql_agent: error: {}", fql::error_line(&e));
        std::process::exit(1);
    }
}

fn run(cli: Cli, names: NodeNames, use_sim_time: bool) -> Result<()> {
    let json = cli.json;
    let task = match (&cli.env, &cli.resume, cli.mode, &cli.checkpoint) {
        (Some(env), ..) => env.parse::<TaskChoice>()?.record()?,
        (None, Some(dir), ..) => fql::train::run_dir::RunInfo::load(dir)?.task_record()?,
        (None, None, AgentMode::Serve, Some(path)) => fql::train::checkpoint::manifest(path)?.task_record()?,
        _ => TaskChoice::Shipped(fql::envs::TaskId::Hopper).record()?,
    };
    anyhow::ensure!(cli.threads != Some(0), "--threads takes a positive number");
    anyhow::ensure!(cli.mode == AgentMode::Train || cli.out.is_none(), "--out names a training run's directory: a serving agent writes none");
    let opts = AgentOptions {
        task,
        mode: cli.mode,
        algo: cli.algo,
        checkpoint: cli.checkpoint,
        out: cli.out.unwrap_or_else(|| PathBuf::from("runs/agent")),
        move_aside: cli.move_aside,
        seed: cli.seed,
        config: cli.config,
        overrides: cli.overrides,
        precision: cli.precision,
        names,
        use_sim_time,
        steps: cli.steps,
        threads: cli.threads,
        resume: cli.resume,
        from_generation: cli.from_generation,
        checkpoint_every: cli.checkpoint_every,
        sims: cli.sims,
        rerun: cli.rerun,
        record: cli.record,
        command_topic: cli.command_topic,
        follow: cli.follow,
        joint_states: cli.joint_states,
        odometry: cli.odometry,
        control_rate: cli.control_rate,
        state_timeout: cli.state_timeout,
        lifecycle: cli.lifecycle,
        safe_command: cli.safe_command,
        when_unsure: cli.when_unsure,
        unsure_quantile: cli.unsure_quantile,
        unsure_after: cli.unsure_after,
        unsure_score: cli.unsure_score,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let stats = runtime.block_on(fql::nodes::agent::run(opts, fql::nodes::shutdown_signal()))?;
    if json {
        println!("{}", serde_json::to_string(&stats)?);
    } else {
        println!("fql_agent: {stats}");
    }
    Ok(())
}
