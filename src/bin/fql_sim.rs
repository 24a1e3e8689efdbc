//! `fql_sim`: a MuJoCo task as a ROS 2 node (see `fql::nodes::sim`).

use anyhow::Result;
use clap::Parser;

use fql::nodes::command_line;
use fql::nodes::ros_args::NodeNames;

use fql::nodes::sim::{Mode, SimOptions};

#[derive(Parser)]
#[command(name = "fql_sim", version, after_help = command_line::ROS_ARGS_HELP, about = "A MuJoCo task (a shipped Gymnasium v4 one or a task file) as a ROS 2 node")]
struct Cli {
    /// The task: a shipped one (Hopper-v4, ...) or a task file (PATH.toml, docs/tasks.md).
    #[arg(long, default_value = "Hopper-v4")]
    env: String,
    #[arg(long, value_enum, default_value_t = Mode::Lockstep)]
    mode: Mode,
    #[arg(long, allow_negative_numbers = true, default_value_t = 0)]
    seed: u64,
    /// Realtime steps per second (default: the task's control rate).
    #[arg(long, allow_negative_numbers = true)]
    rate: Option<f64>,
    /// Realtime: seconds without an action before the zero action is applied (and said; before the first
    /// action the zero action is applied, quietly until this long after start-up).
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.5)]
    action_timeout: f64,
    /// Lockstep: seconds between re-publications of an unanswered observation.
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.5)]
    republish: f64,
    /// Namespace of the node and its topics, e.g. /sim0 (default: none, so topics are /fql/...; the same as
    /// --ros-args -r __ns:=/sim0, give one).
    #[arg(long, default_value = "")]
    namespace: String,
    /// Stop after this many environment steps.
    #[arg(long, allow_negative_numbers = true)]
    max_steps: Option<u64>,
    /// Record every joint state and observation published and every action received: PATH.mcap (one MCAP
    /// file) or a directory (a rosbag2 bag: metadata.yaml and its MCAP file).
    #[arg(long, value_name = "PATH.mcap|BAG_DIR")]
    record: Option<std::path::PathBuf>,
    /// Take std_msgs/msg/Float64MultiArray commands on TOPIC instead of actions on /fql/action, as a
    /// ros2_control forward command controller does: one value per actuator in the model's order, in actuator units (a wrong length or a
    /// non-finite value is refused, an out-of-range one clipped, each counted). Realtime: held like an
    /// action; lockstep: each answers the current state.
    #[arg(long, value_name = "TOPIC")]
    command_topic: Option<String>,
    /// Publish simulated time on /clock (rosgraph_msgs/msg/Clock): steps × the task's dt. Switch it off
    /// where another simulator in the same graph publishes /clock.
    #[arg(long, action = clap::ArgAction::Set, default_value_t = true, value_name = "BOOL")]
    publish_clock: bool,
    /// Publish every body's pose in its parent's frame on /tf (tf2_msgs/msg/TFMessage), the world as odom.
    #[arg(long, action = clap::ArgAction::Set, default_value_t = true, value_name = "BOOL")]
    publish_tf: bool,
    /// Put PREFIX before every frame name on /tf and /odom (default: the namespace's, robot1/ under /robot1;
    /// none in the root namespace).
    #[arg(long, value_name = "PREFIX")]
    frame_prefix: Option<String>,
    /// Perturb every episode as FILE says (pushes, scaled masses, friction and gains, a noisy or biased
    /// observation, late actions; docs/perturbations.md), drawn from each episode's seed.
    #[arg(long, value_name = "FILE.toml")]
    perturb: Option<std::path::PathBuf>,
    /// At the end, print the counts as one JSON line (for scripts) instead of a sentence.
    #[arg(long)]
    json: bool,
}

fn main() {
    let line = command_line::parse::<Cli>("fql_sim", std::env::args_os(), |c| &c.namespace).unwrap_or_else(|e| e.exit());
    fql::nodes::default_ros_distro();
    fql::init_logging_as(line.log_filter());
    if let Err(e) = run(line.cli, line.names, line.use_sim_time) {
        eprintln!("fql_sim: error: {}", fql::error_line(&e));
        std::process::exit(1);
    }
}

fn run(cli: Cli, names: NodeNames, use_sim_time: bool) -> Result<()> {
    let json = cli.json;
    let opts = SimOptions {
        task: cli.env.parse()?,
        mode: cli.mode,
        seed: cli.seed,
        rate_hz: cli.rate,
        action_timeout: cli.action_timeout,
        republish: cli.republish,
        names,
        max_steps: cli.max_steps,
        record: cli.record,
        command_topic: cli.command_topic,
        use_sim_time,
        publish_clock: cli.publish_clock,
        publish_tf: cli.publish_tf,
        frame_prefix: cli.frame_prefix,
        perturb: cli.perturb,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let stats = runtime.block_on(fql::nodes::sim::run(opts, fql::nodes::shutdown_signal()))?;
    if json {
        println!("{}", serde_json::to_string(&stats)?);
    } else {
        println!("fql_sim: {stats}");
    }
    Ok(())
}
