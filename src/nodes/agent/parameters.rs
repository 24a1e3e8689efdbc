//! The agent node's ROS parameters: every setting it was started with, read-only, and `checkpoint`, which a
//! serving node takes as a live switch to another model.

use ros2_client::ParameterValue as P;

use super::options::AgentOptions;
use super::protocol::AgentCore;
use super::robot_loop::RobotLoop;
use super::Loaded;
use crate::agent::Algo;
use crate::envs::TaskSpec;
use crate::nodes::model::ModelRules;
use crate::nodes::parameters::{path_value, Declared};
use crate::nodes::robot::SafeCommand;

/// The parameters the node declares (each setting under its flag's name, `_` for `-`); a serving node's `checkpoint` sends each model it accepts on `loaded`.
pub(super) fn declared(opts: &AgentOptions, rules: &ModelRules, core: &AgentCore<'_>, robot: Option<&RobotLoop>, spec: &TaskSpec,
                       loaded: tokio::sync::mpsc::UnboundedSender<Loaded>) -> Vec<Declared> {
    let algo = rules.algo.or(core.training().map(|r| r.trainer.info.algo)).unwrap_or(Algo::Fql);
    let seed = core.training().map_or(opts.seed.unwrap_or(0), |r| r.trainer.info.seed);
    let control_rate = robot.map_or(0.0, |r| if r.event_driven { 0.0 } else { 1.0 / r.period.as_secs_f64() });
    let state_timeout = robot.filter(|r| r.pace.is_none()).map_or(0.0, |r| r.timeout.as_secs_f64());
    let mut declared = vec![
        Declared::fixed("env", P::String(opts.task.to_string()), "the task the policy acts in: a shipped task's name or a task file"),
        Declared::fixed("mode", P::String(format!("{:?}", opts.mode).to_lowercase()), "train: learns online from the simulators; serve: acts with a checkpoint, without noise or learning"),
        Declared::fixed("algo", P::String(algo.to_string()), "the learner: fql, td3, sac or ddpg"),
        Declared::fixed("seed", P::Integer(seed as i64), "train: the run's seed"),
        Declared::fixed("out", P::String(opts.run_dir().display().to_string()), "train: the run directory (logs, checkpoints)"),
        Declared::fixed("sims", P::StringArray(opts.sims.clone()), "the namespaces of the simulators learned from or served (empty: the node's own)"),
        Declared::fixed("actuator_names", P::StringArray(spec.actuator_names.clone()), "the model's actuators, in the order of every action and command"),
        Declared::fixed("command_topic", P::String(opts.command_topic.clone().unwrap_or_default()), "serve: where each action also goes as std_msgs/msg/Float64MultiArray (empty: nowhere)"),
        Declared::fixed("follow", P::Boolean(opts.follow), "serve: switch to each new checkpoint the run under checkpoint saves"),
        Declared::fixed("joint_states", P::String(opts.joint_states.clone().unwrap_or_default()), "serve: the sensor_msgs/msg/JointState topic observations are built from (empty: fql_msgs/msg/Observation on /fql/observation)"),
        Declared::fixed("odometry", P::String(opts.odometry.clone().unwrap_or_default()), "serve: the floating base's nav_msgs/msg/Odometry topic (pose in odom, twist in the base frame)"),
        Declared::fixed("control_rate", P::Double(control_rate), "serve with joint_states: commands per second on a timer (0: one per joint state)"),
        Declared::fixed("state_timeout", P::Double(state_timeout), "serve with joint_states: seconds after which the state is too old to act on (commanding stops with the safe command); 0 with control_rate 0 and none given: three of the intervals the states come at"),
        Declared::fixed("lifecycle", P::String(format!("{:?}", opts.lifecycle).to_lowercase()), "auto: configures and activates itself; managed: starts unconfigured, driven by the lifecycle services"),
        Declared::fixed("safe_command", P::String(format!("{:?}", opts.safe_command.unwrap_or(SafeCommand::Zero)).to_lowercase()), "what deactivation and a stale state send on the command topic: zero (zero effort) or hold (the last command)"),
        Declared::fixed("when_unsure", P::String(format!("{:?}", opts.unsure_rule().when).to_lowercase()), "serve: what a run of unsure actions brings: off (no scores), warn (say so only), hold (the last action again) or zero"),
        Declared::fixed("unsure_quantile", P::Double(opts.unsure_rule().quantile), "serve: an action is unsure at or past this quantile of the checkpoint's held-out scores"),
        Declared::fixed("unsure_after", P::Integer(opts.unsure_rule().after as i64), "serve: unsure actions in a row before when_unsure hold|zero takes over"),
        Declared::fixed("unsure_score", P::String(opts.unsure_score.map_or("", |s| s.name()).to_string()), "serve: the one score watched: action_surprise, critic_gap or state_distance (empty: the highest)"),
        Declared::fixed("namespace", P::String(opts.names.namespace.clone()), "the node's namespace (--namespace, or __ns:= in --ros-args)"),
        Declared::fixed("config", path_value(&opts.config), "train: the config file the run started from (empty: the one shipped for the task)"),
        Declared::fixed("set", P::StringArray(opts.overrides.clone()), "train: config values overridden, SECTION.KEY=VALUE"),
        Declared::fixed("precision", P::String(opts.precision.map(|p| format!("{p:?}").to_lowercase()).unwrap_or_default()), "the matrix products' precision asked for: auto, f32 or bf16 (empty: the config's, or the checkpoint's)"),
        Declared::fixed("steps", P::Integer(opts.steps.unwrap_or(0) as i64), "train: environment steps to stop at (0: the resumed run's own, or until stopped)"),
        Declared::fixed("threads", P::Integer(opts.threads.unwrap_or(0) as i64), "threads for the matrix products (0: 1, or a resumed run's own)"),
        Declared::fixed("resume", path_value(&opts.resume), "train: the run continued from its latest checkpoint (empty: a new run)"),
        Declared::fixed("from_generation", P::String(opts.from_generation.clone().unwrap_or_default()), "train, with resume: the older checkpoint generation continued from (step-N)"),
        Declared::fixed("use_sim_time", P::Boolean(opts.use_sim_time), "stamp statuses, diagnostics, safe commands and lifecycle events from /clock"),
        Declared::fixed("move_aside", P::Boolean(opts.move_aside), "train: a run already in out was renamed out.old-N"),
        Declared::fixed("checkpoint_every", P::Integer(opts.checkpoint_every.unwrap_or(0) as i64), "train: steps between checkpoints besides every evaluation (0: only at evaluations)"),
        Declared::fixed("rerun", P::String(opts.rerun.as_ref().map(|r| r.to_string()).unwrap_or_default()), "train: where telemetry goes, save=PATH.rrd or connect=ADDR (empty: nowhere)"),
        Declared::fixed("record", path_value(&opts.record), "the MCAP file or rosbag2 directory the node records to (empty: none)"),
    ];
    let checkpoint = path_value(&opts.checkpoint);
    if !opts.serving() {
        declared.push(Declared::fixed("checkpoint", checkpoint, "serve: the checkpoint served (empty in training)"));
        return declared;
    }
    // `checkpoint` may be set to another checkpoint, which is loaded and checked before the set is accepted
    // (a refusal says why, and the old model serves on); the main loop swaps it in.
    let rules = rules.clone();
    declared.push(Declared {
        name: "checkpoint",
        value: checkpoint,
        description: "the checkpoint served (a run directory, its checkpoint/, or one step-N/); set it to switch: the new one is loaded and checked first, and a refusal keeps the current model",
        check: Some(Box::new(move |value: &P| {
            let P::String(path) = value else { return Err("checkpoint is a path (a string)".into()) };
            // Loaded and checked here, so that a refusal is the answer to the set; the main loop swaps it in.
            let model = rules.load(std::path::Path::new(path)).map_err(|e| format!("refused, the current model serves on: {e:#}"))?;
            loaded.send(Ok(model)).map_err(|_| "the agent is stopping".to_string())
        })),
    });
    declared
}
