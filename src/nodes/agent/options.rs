//! `fql_agent`'s settings ([`AgentOptions`]), the checks that refuse settings that do not go together, and
//! what the settings start: a training run (new or resumed) or a served checkpoint.

use std::path::PathBuf;

use anyhow::{Context, Result};

use super::protocol::AgentCore;
use crate::agent::unsure::{Score, UnsureRule, WhenUnsure};
use crate::agent::Algo;
use crate::envs::{GymTask, TaskRecord, TaskSpec};
use crate::nn::matmul::PrecisionSetting;
use crate::nodes::model::{Follow, ModelRules};
use crate::nodes::robot::SafeCommand;
use crate::nodes::ros_args::NodeNames;
use crate::telemetry::viewer::{RerunTarget, Viewer};
use crate::train::config_file::{check_given_again, run_config, GivenAgain};
use crate::train::run_dir::{move_aside, Resume, RunInfo};
use crate::train::training::Training;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AgentMode {
    Train,
    Serve,
}

/// `fql_agent`'s settings; each is also a ROS parameter of the node.
#[derive(Debug, Clone)]
pub struct AgentOptions {
    /// The task: `--env`'s, else the resumed run's or the served checkpoint's own.
    pub task: TaskRecord,
    pub mode: AgentMode,
    /// Train: the learner (none: FQL); serve: the only learner served (none: the checkpoint's).
    pub algo: Option<Algo>,
    /// Serve: the checkpoint to act with.
    pub checkpoint: Option<PathBuf>,
    /// Train: the run directory (as `fql train --out` writes it); one that holds a run is refused unless
    /// `move_aside`.
    pub out: PathBuf,
    /// Train: rename a run already in `out` to `OUT.old-N` and start anew there.
    pub move_aside: bool,
    /// Train: the run's seed (none: 0, or a resumed run's own).
    pub seed: Option<u64>,
    pub config: Option<PathBuf>,
    pub overrides: Vec<String>,
    /// The matrix products' precision (train: instead of `[common] precision`; serve: instead of the
    /// checkpoint's).
    pub precision: Option<PrecisionSetting>,
    /// The node's name, namespace and remap rules (`--ros-args`, or `--namespace`).
    pub names: NodeNames,
    /// Stamp from `/clock` (rcl's `use_sim_time`): statuses, diagnostics, safe commands, lifecycle events
    /// (actions always carry the stamp of the state they answer).
    pub use_sim_time: bool,
    /// Train: stop after this many environment steps (none: until stopped).
    pub steps: Option<u64>,
    /// Train: the compute threads recorded in `run.json` (none: 1, or a resumed run's own).
    pub threads: Option<usize>,
    /// Train: continue the run in this directory from its latest checkpoint.
    pub resume: Option<PathBuf>,
    /// Train, with `resume`: from this older generation instead.
    pub from_generation: Option<String>,
    /// Train: checkpoint every this many steps besides every evaluation.
    pub checkpoint_every: Option<u64>,
    /// Namespaces of the simulators to learn from or serve (none: the agent's own namespace).
    pub sims: Vec<String>,
    /// Train: telemetry to Rerun.
    pub rerun: Option<RerunTarget>,
    /// Record the observations received and the actions and statuses published, as MCAP.
    pub record: Option<PathBuf>,
    /// Serve: also publish each action as `std_msgs/msg/Float64MultiArray` here (a ros2_control
    /// `forward_command_controller`'s `commands` topic).
    pub command_topic: Option<String>,
    /// Serve: switch to each new checkpoint generation the training run in `checkpoint` saves.
    pub follow: bool,
    /// Serve: build observations from this `sensor_msgs/msg/JointState` topic (a robot stack's
    /// `/joint_states`) instead of waiting for `fql_msgs/msg/Observation`s.
    pub joint_states: Option<String>,
    /// Serve, with `joint_states`: the floating base's `nav_msgs/msg/Odometry` (Ant-v4).
    pub odometry: Option<String>,
    /// With `joint_states`: commands per second on a timer (none: the task's control rate); 0: one per joint
    /// state received.
    pub control_rate: Option<f64>,
    /// With `joint_states`: seconds after which a state is too old to act on (none: three control periods).
    pub state_timeout: Option<f64>,
    /// Serve: `managed` starts unconfigured and waits for the lifecycle services; `auto` configures and
    /// activates itself.
    pub lifecycle: LifecycleMode,
    /// Serve: what deactivation and a stale state send on the command topic (none: zero).
    pub safe_command: Option<SafeCommand>,
    /// Serve: what a run of unsure actions brings (none: warn, saying so only).
    pub when_unsure: Option<WhenUnsure>,
    /// Serve: the quantile at or past which an action is unsure (none: 0.999).
    pub unsure_quantile: Option<f64>,
    /// Serve: unsure actions in a row before `when_unsure` falls back (none: 3).
    pub unsure_after: Option<u32>,
    /// Serve: the one score watched (none: the highest quantile of the model's scores).
    pub unsure_score: Option<Score>,
}

/// Whether the node waits to be driven through ROS 2's lifecycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LifecycleMode {
    /// Configures and activates itself at start-up (the lifecycle services still answer).
    Auto,
    /// Starts unconfigured: configure loads the checkpoint, activate starts commanding.
    Managed,
}

impl AgentOptions {
    pub fn serving(&self) -> bool {
        self.mode == AgentMode::Serve
    }

    /// When a served action is unsure and what a run of them brings.
    pub fn unsure_rule(&self) -> UnsureRule {
        UnsureRule {
            when: self.when_unsure.unwrap_or(WhenUnsure::Warn),
            quantile: self.unsure_quantile.unwrap_or(UnsureRule::DEFAULT_QUANTILE),
            after: self.unsure_after.unwrap_or(UnsureRule::DEFAULT_AFTER),
            score: self.unsure_score,
        }
    }

    /// The run directory a training agent writes: the one it resumes, else `out`.
    pub fn run_dir(&self) -> PathBuf {
        self.resume.clone().unwrap_or_else(|| self.out.clone())
    }

    /// Refuses settings that do not go together: what only training reads given to a serving agent, what
    /// only serving reads given to a training one, and the robot-state settings without `--joint-states`.
    pub fn check(&self) -> Result<()> {
        let serving = self.serving();
        anyhow::ensure!(serving || self.command_topic.is_none(), "--command-topic commands a robot with a trained policy: use it with --mode serve");
        anyhow::ensure!(serving || !self.follow, "--follow switches a serving agent to new checkpoints: use it with --mode serve");
        if serving {
            // What only training reads is refused, not dropped.
            let given: Vec<&str> = [("--steps", self.steps.is_some()), ("--resume", self.resume.is_some()), ("--seed", self.seed.is_some()),
                                    ("--config", self.config.is_some()), ("--set", !self.overrides.is_empty()), ("--checkpoint-every", self.checkpoint_every.is_some()),
                                    ("--move-aside", self.move_aside), ("--from-generation", self.from_generation.is_some())]
                .into_iter().filter(|(_, g)| *g).map(|(n, _)| n).collect();
            anyhow::ensure!(given.is_empty(), "{} configure training: a serving agent acts with its checkpoint as it is", given.join(", "));
        } else {
            anyhow::ensure!(self.checkpoint.is_none(), "--checkpoint names what a serving agent acts with: to continue a training run, give --resume DIR");
        }
        let robot_mode = self.joint_states.is_some();
        anyhow::ensure!(serving || !robot_mode, "--joint-states feeds a serving agent a robot's state: use it with --mode serve");
        anyhow::ensure!(serving || self.lifecycle == LifecycleMode::Auto, "--lifecycle managed is for a serving agent (--mode serve); a training one runs as started");
        anyhow::ensure!(serving || self.safe_command.is_none(), "--safe-command is what a serving agent sends when it stops commanding: use it with --mode serve");
        let unsure_given = self.when_unsure.is_some() || self.unsure_quantile.is_some() || self.unsure_after.is_some() || self.unsure_score.is_some();
        anyhow::ensure!(serving || !unsure_given, "--when-unsure, --unsure-quantile, --unsure-after and --unsure-score judge a served policy: use them with --mode serve");
        self.unsure_rule().check().map_err(anyhow::Error::msg)?;
        anyhow::ensure!(robot_mode || (self.odometry.is_none() && self.control_rate.is_none() && self.state_timeout.is_none()),
            "--odometry, --control-rate and --state-timeout go with --joint-states (acting on a robot's own state topics)");
        Ok(())
    }

    /// A training agent's run: resumed from `--resume` (what the command gives again must be the run's own),
    /// or created in `--out`.
    pub fn start_training<'e>(&self, spec: &TaskSpec, eval_env: &'e mut GymTask) -> Result<AgentCore<'e>> {
        let mut run = match &self.resume {
            // The simulator's side of the episode is not ours to restore: the agent rejoins the stream.
            Some(dir) => {
                let given = GivenAgain { task: Some(self.task.clone()), algo: self.algo, file: self.config.as_deref(), overrides: &self.overrides, precision: self.precision };
                check_given_again(dir, &given)?;
                let changes = Resume { steps: self.steps, threads: self.threads, checkpoint_every: self.checkpoint_every, seed: self.seed, offline: None, from_generation: self.from_generation.clone() };
                Training::resume(dir, spec, eval_env, &changes)?.0
            }
            None => {
                if self.move_aside {
                    move_aside(&self.out)?;
                }
                let algo = self.algo.unwrap_or(Algo::Fql);
                let mut config = run_config(&self.task.name, algo, self.config.as_deref(), &self.overrides)?;
                if let Some(p) = self.precision {
                    config.common.precision = p;
                }
                let info = RunInfo {
                    checkpoint_every: self.checkpoint_every,
                    ..RunInfo::on_task(algo, &self.task, self.seed.unwrap_or(0), self.steps.unwrap_or(0), self.threads.unwrap_or(1))
                };
                Training::create(&info, &config, spec, eval_env, &self.out)?
            }
        };
        if let Some(target) = &self.rerun {
            run.attach_viewer(Viewer::start(target, "fql_agent")?);
        }
        Ok(AgentCore::trains(run, spec.clone()))
    }

    /// A serving agent: the checkpoint loaded under `rules` (which then serve only its learner) and followed
    /// with `--follow`; a managed node starts without a model, which configure loads.
    pub fn start_serving<'e>(&self, spec: &TaskSpec, rules: &mut ModelRules) -> Result<(AgentCore<'e>, Option<Follow>)> {
        anyhow::ensure!(self.rerun.is_none(), "--rerun shows training: a serving agent has nothing to show");
        let path = self.checkpoint.as_ref().context("serve mode needs --checkpoint DIR")?;
        match self.lifecycle {
            LifecycleMode::Auto => {
                let model = rules.load(path)?;
                rules.algo = Some(model.algo);
                tracing::info!(algo = %model.algo, steps = model.agent.env_steps, "serving {}", model.generation.display());
                let follow = if self.follow { Some(Follow::new(path, &model.generation)?) } else { None };
                Ok((AgentCore::serves(model.agent, spec.clone()), follow))
            }
            LifecycleMode::Managed => Ok((AgentCore::unloaded(spec.clone()), None)),
        }
    }
}
