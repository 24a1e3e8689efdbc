//! The robot-state side of a serving agent (`--joint-states`): its newest state, its commands and their
//! pace, and the safe command when the state goes stale.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use super::options::AgentOptions;
use super::protocol::AgentCore;
use crate::envs::state::StateObserver;
use crate::envs::{GymTask, TaskSpec};
use crate::msgs::Time;
use crate::nodes::robot::{Commander, Newest, Pace, RobotInput};

/// The robot-state side of a serving agent: its newest state, its commands, and their pace.
pub(super) struct RobotLoop {
    pub(super) input: RobotInput,
    /// The newest state has gone stale and commanding has stopped, until a fresh one comes.
    pub(super) stale: bool,
    pub(super) timeout: Duration,
    pub(super) period: Duration,
    /// `--control-rate 0`: one command per joint state; the timer only watches for a stale state.
    pub(super) event_driven: bool,
    /// Event-driven without `--state-timeout`: the timeout follows the states' own pace.
    pub(super) pace: Option<Pace>,
    /// When the newest state was answered (event-driven: acting takes time the stack is not to blame for).
    pub(super) answered_at: Option<Instant>,
}

/// What goes out on the command topic.
pub(super) enum RobotOut {
    Command { action: Vec<f64>, q: f64, stamp: Time, received: Instant },
    Safe(Vec<f64>),
}

impl RobotLoop {
    /// The robot loop `--joint-states` asks for (none without it): the task's observation rebuilt from the
    /// state topics, the command pace (`--control-rate`; 0: one per joint state) and when a state is stale.
    pub(super) fn from_options(opts: &AgentOptions, task: &GymTask, spec: &TaskSpec) -> Result<Option<RobotLoop>> {
        if opts.joint_states.is_none() {
            return Ok(None);
        }
        let observer = StateObserver::new(task).with_context(|| format!("--joint-states cannot serve {}", opts.task))?;
        anyhow::ensure!(!observer.floating_base() || opts.odometry.is_some(), "{} has a floating base: its observation needs --odometry TOPIC (nav_msgs/msg/Odometry) beside --joint-states", opts.task);
        anyhow::ensure!(observer.floating_base() || opts.odometry.is_none(), "{}'s root is joints (in /joint_states): it takes no --odometry", opts.task);
        let rate = opts.control_rate.unwrap_or(spec.control_rate_hz);
        anyhow::ensure!(rate.is_finite() && rate >= 0.0, "--control-rate is commands per second (0: one per joint state), not {rate}");
        let period = Duration::from_secs_f64(1.0 / if rate > 0.0 { rate } else { spec.control_rate_hz });
        let timeout = match opts.state_timeout {
            Some(t) => {
                anyhow::ensure!(t.is_finite() && t > 0.0, "--state-timeout is a positive number of seconds, not {t}");
                Duration::from_secs_f64(t)
            }
            None => 3 * period,
        };
        let pace = (rate == 0.0 && opts.state_timeout.is_none()).then(|| Pace::new(timeout));
        anyhow::ensure!(opts.sims.len() <= 1, "--joint-states serves one robot: --sims names several simulators");
        Ok(Some(RobotLoop { input: RobotInput::new(observer), stale: false, timeout, period, event_driven: rate == 0.0, pace, answered_at: None }))
    }

    /// How it paces and when a state is stale, in words for the start-up log.
    pub(super) fn describe(&self) -> String {
        let pace = if self.event_driven { "one command per joint state".to_string() } else { format!("commands at {:.1} Hz", 1.0 / self.period.as_secs_f64()) };
        let stale = match &self.pace {
            Some(_) => format!("a state is stale after three of the intervals the states come at (at least {:.3} s; {:.3} s until the pace is known)", self.timeout.as_secs_f64(), Pace::FIRST.max(self.timeout).as_secs_f64()),
            None => format!("states older than {:.3} s are not acted on", self.timeout.as_secs_f64()),
        };
        format!("{pace}; {stale}")
    }

    /// The state timeout now: `--state-timeout`, three control periods, or the states' own pace.
    pub(super) fn timeout(&self) -> Duration {
        self.pace.as_ref().map_or(self.timeout, |p| p.timeout())
    }

    /// A joint state was taken (event-driven: it sets the pace).
    pub(super) fn arrived(&mut self, at: Instant) {
        if let Some(p) = &mut self.pace {
            p.arrived(at);
        }
    }

    /// The command for the newest state, or the safe command once if it is stale (nothing while waiting for
    /// a first state, or without a model).
    pub(super) fn act(&mut self, core: &mut AgentCore<'_>, commander: &mut Commander, now: Instant) -> Result<Option<RobotOut>> {
        match self.input.newest(now, self.timeout()) {
            Newest::Fresh { observation, received, stamp } => {
                let Some(d) = core.act_on_state(&observation, stamp)? else { return Ok(None) };
                if self.stale {
                    tracing::info!("the state is fresh again: commanding");
                    self.stale = false;
                }
                commander.command(&d.env_action);
                self.input.stats.commands += 1;
                self.answered_at = Some(Instant::now());
                Ok(Some(RobotOut::Command { action: d.env_action, q: d.q.map_or(f64::NAN, f64::from), stamp, received }))
            }
            Newest::Stale(age) => Ok(self.stop_stale(commander, age)),
            Newest::Waiting => Ok(None),
        }
    }

    /// Event-driven: the safe command once if no state has come for the timeout since the newest was
    /// answered (its age, less the time its answer took).
    pub(super) fn check_stale(&mut self, commander: &mut Commander, now: Instant) -> Option<RobotOut> {
        let age = self.input.age(now)?;
        let since_answer = self.answered_at.map_or(age, |at| age.min(now.saturating_duration_since(at)));
        (since_answer > self.timeout()).then(|| self.stop_stale(commander, age)).flatten()
    }

    fn stop_stale(&mut self, commander: &mut Commander, age: Duration) -> Option<RobotOut> {
        if self.stale {
            return None;
        }
        self.stale = true;
        let safe = commander.stop()?;
        self.input.stats.stale_stops += 1;
        self.input.stats.safe_commands += 1;
        tracing::warn!("stale state: nothing new for {:.3} s (timeout {:.3} s); commanding stopped with the safe command", age.as_secs_f64(), self.timeout().as_secs_f64());
        Some(RobotOut::Safe(safe))
    }
}
