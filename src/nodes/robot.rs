//! A serving agent on a robot stack's own topics: the newest `sensor_msgs/JointState` (and, for a floating
//! base, `nav_msgs/Odometry`) becomes the task's observation, and commands go out on a timer at the
//! controller's rate (or once per joint state), stopping with one safe command when the state goes stale.
//! No DDS here: the node feeds messages and clock readings in and publishes what comes out.

use std::time::{Duration, Instant};

use crate::envs::frames::{BaseState, StateError};
use crate::envs::state::{Joints, StateObserver};
use crate::msgs::{JointState, Odometry, Time};

/// What deactivation and a stale state send.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SafeCommand {
    /// Zero effort on every actuator.
    Zero,
    /// The last command sent again (zero if none was), for actuators that hold position or velocity targets.
    Hold,
}

/// What became of the state messages and the commands.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RobotStats {
    pub joint_states: u64,
    pub odometry: u64,
    /// State messages refused (a missing joint, mismatched lengths, NaN/inf, a non-unit quaternion).
    pub states_refused: u64,
    pub commands: u64,
    /// Times commanding stopped because the state went stale (each sent the safe command once).
    pub stale_stops: u64,
    pub safe_commands: u64,
}

/// The newest state, and the observation it gives.
pub enum Newest {
    /// The observation of the newest state, when it was received, and its stamp.
    Fresh { observation: Vec<f64>, received: Instant, stamp: Time },
    /// The newest state (joints or base) is older than the state timeout, by this much.
    Stale(Duration),
    /// No complete state has arrived yet.
    Waiting,
}

/// The robot's newest state as the task's observation.
pub struct RobotInput {
    observer: StateObserver,
    joints: Option<(Joints, Instant, Time)>,
    base: Option<(BaseState, Instant)>,
    pub stats: RobotStats,
    /// Why the newest refused state message was refused.
    pub last_refusal: Option<String>,
}

impl RobotInput {
    pub fn new(observer: StateObserver) -> RobotInput {
        RobotInput { observer, joints: None, base: None, stats: RobotStats::default(), last_refusal: None }
    }

    pub fn observer(&self) -> &StateObserver {
        &self.observer
    }

    fn refuse(&mut self, e: StateError) -> StateError {
        self.stats.states_refused += 1;
        self.last_refusal = Some(e.to_string());
        e
    }

    /// Takes a joint state as the newest, or refuses it with the reason (the previous one stays).
    pub fn on_joint_state(&mut self, msg: &JointState, now: Instant) -> Result<(), StateError> {
        self.stats.joint_states += 1;
        let joints = self.observer.joints(&msg.name, &msg.position, &msg.velocity).map_err(|e| self.refuse(e))?;
        self.joints = Some((joints, now, msg.header.stamp));
        Ok(())
    }

    /// Takes odometry as the newest base state (REP 105: the pose in `odom`, the twist in the base frame).
    pub fn on_odometry(&mut self, msg: &Odometry, now: Instant) -> Result<(), StateError> {
        self.stats.odometry += 1;
        let (p, q, v, w) = (msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist.linear, msg.twist.twist.angular);
        let base = BaseState { position: [p.x, p.y, p.z], orientation: [q.w, q.x, q.y, q.z], linear_velocity: [v.x, v.y, v.z], angular_velocity: [w.x, w.y, w.z] };
        base.check().map_err(|e| self.refuse(e))?;
        self.base = Some((base, now));
        Ok(())
    }

    /// How long ago the older part of the newest complete state (joints, and the base if floating) arrived;
    /// none until a complete state has.
    pub fn age(&self, now: Instant) -> Option<Duration> {
        let (_, received, _) = self.joints.as_ref()?;
        let oldest = match (&self.base, self.observer.floating_base()) {
            (_, false) => *received,
            (None, true) => return None,
            (Some((_, at)), true) => (*at).min(*received),
        };
        Some(now.saturating_duration_since(oldest))
    }

    /// The observation of the newest state if every part of it is younger than `timeout`.
    pub fn newest(&self, now: Instant, timeout: Duration) -> Newest {
        let Some(age) = self.age(now) else { return Newest::Waiting };
        if age > timeout {
            return Newest::Stale(age);
        }
        let Some((joints, received, stamp)) = &self.joints else { return Newest::Waiting };
        let base = self.base.as_ref().filter(|_| self.observer.floating_base()).map(|(b, _)| b);
        match self.observer.observe(joints, base) {
            Ok(observation) => Newest::Fresh { observation, received: *received, stamp: *stamp },
            // Both parts were checked when they came: nothing is left to fail.
            Err(_) => Newest::Waiting,
        }
    }
}

/// Commanding once per state (`--control-rate 0`) without a `--state-timeout`: the stack sets the pace, so
/// a state is stale only when no new one has come for three of the intervals the states have been coming at
/// (the longest of the last few), never sooner than `floor`; before a second state has shown the pace, after
/// [`Pace::FIRST`]. (Three of the task's control periods would call every state of a slower stack stale and
/// send the safe command between any two of them.)
pub struct Pace {
    floor: Duration,
    last: Option<Instant>,
    recent: std::collections::VecDeque<Duration>,
}

impl Pace {
    pub const FIRST: Duration = Duration::from_secs(1);
    const KEPT: usize = 8;

    pub fn new(floor: Duration) -> Pace {
        Pace { floor, last: None, recent: Default::default() }
    }

    /// A state was taken at `at`.
    pub fn arrived(&mut self, at: Instant) {
        if let Some(last) = self.last.replace(at) {
            if self.recent.len() == Self::KEPT {
                self.recent.pop_front();
            }
            self.recent.push_back(at.saturating_duration_since(last));
        }
    }

    /// The state timeout the pace gives now.
    pub fn timeout(&self) -> Duration {
        match self.recent.iter().max() {
            None => Self::FIRST.max(self.floor),
            Some(&longest) => (3 * longest).max(self.floor),
        }
    }
}

/// How refused state messages reach the log: each kind of fault (a length mismatch, a missing joint, NaN, …)
/// is logged in full the first time it comes, whatever came before it, and then only counted; every
/// `every`, a line counts what was refused since the last one, by kind.
pub struct Refusals {
    every: Duration,
    logged: std::collections::BTreeSet<&'static str>,
    since: std::collections::BTreeMap<&'static str, u64>,
    last_summary: Option<Instant>,
}

impl Refusals {
    pub fn new(every: Duration) -> Refusals {
        Refusals { every, logged: Default::default(), since: Default::default(), last_summary: None }
    }

    /// A refused message of `topic`: the line to log if its kind is new.
    pub fn note(&mut self, topic: &str, e: &StateError) -> Option<String> {
        *self.since.entry(e.kind()).or_default() += 1;
        self.logged.insert(e.kind()).then(|| format!("refused a message on {topic}: {e} (further ones of this kind are counted, not logged)"))
    }

    /// The count line, when one is due and something was refused since the last.
    pub fn summary(&mut self, now: Instant) -> Option<String> {
        let start = *self.last_summary.get_or_insert(now);
        if self.since.is_empty() || now.duration_since(start) < self.every {
            return None;
        }
        let total: u64 = self.since.values().sum();
        let kinds: Vec<String> = self.since.iter().map(|(k, n)| format!("{n} {k}")).collect();
        self.since.clear();
        self.last_summary = Some(now);
        Some(format!("{total} state messages refused in the last {:.0} s ({})", now.duration_since(start).as_secs_f64(), kinds.join(", ")))
    }
}

/// What goes out on the command topic: commands while the state is fresh, the safe command once when it is
/// not (or on deactivation).
pub struct Commander {
    safe: SafeCommand,
    dim: usize,
    last: Option<Vec<f64>>,
    /// Commanding has stopped (the safe command went out) until the next command.
    stopped: bool,
}

impl Commander {
    pub fn new(safe: SafeCommand, dim: usize) -> Commander {
        Commander { safe, dim, last: None, stopped: false }
    }

    /// Records a command about to be sent.
    pub fn command(&mut self, command: &[f64]) {
        self.last = Some(command.to_vec());
        self.stopped = false;
    }

    /// The safe command if commanding was going on (none if it already stopped or never started).
    pub fn stop(&mut self) -> Option<Vec<f64>> {
        if self.stopped || self.last.is_none() {
            return None;
        }
        self.stopped = true;
        Some(match self.safe {
            SafeCommand::Zero => vec![0.0; self.dim],
            SafeCommand::Hold => self.last.clone().unwrap_or_else(|| vec![0.0; self.dim]),
        })
    }

    /// The safe command now, whatever came before (deactivation).
    pub fn safe_now(&mut self) -> Vec<f64> {
        self.stopped = true;
        match (&self.safe, &self.last) {
            (SafeCommand::Hold, Some(last)) => last.clone(),
            _ => vec![0.0; self.dim],
        }
    }

    pub fn stopped(&self) -> bool {
        self.stopped
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::{GymTask, Task, TaskId, TaskOptions};
    use crate::nodes::sim::SimCore;

    fn input(id: TaskId) -> (RobotInput, SimCore) {
        let sim = SimCore::new(GymTask::new(id, TaskOptions::default()).unwrap(), 0, 1).unwrap();
        (RobotInput::new(StateObserver::new(sim.task()).unwrap()), sim)
    }

    /// What fql_sim publishes (its JointState and Odometry messages) gives back its observation, over whole
    /// episodes (Ant: as the f32 the policy reads).
    #[test]
    fn the_simulators_own_messages_give_its_observation() {
        for id in [TaskId::Hopper, TaskId::Walker2d, TaskId::HalfCheetah, TaskId::Ant] {
            let (mut robot, mut sim) = input(id);
            let mut policy = crate::envs::RandomPolicy::new(sim.task(), 3);
            let dim = sim.task().spec().action_dim;
            for _ in 0..1200 {
                let obs = sim.current().clone();
                let now = Instant::now();
                if let Some(odom) = sim.odometry(obs.header.stamp) {
                    robot.on_odometry(&odom, now).unwrap();
                }
                robot.on_joint_state(&sim.joint_state(obs.header.stamp), now).unwrap();
                let Newest::Fresh { observation, stamp, .. } = robot.newest(now, Duration::from_secs(1)) else { panic!("{id}: not fresh") };
                assert_eq!(stamp, obs.header.stamp);
                if id == TaskId::Ant {
                    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
                    assert_eq!(f32s(&observation), f32s(&obs.observation));
                } else {
                    assert_eq!(observation, obs.observation, "{id}");
                }
                let a = policy.act();
                assert_eq!(a.len(), dim);
                sim.step(&a).unwrap();
            }
            assert_eq!(robot.stats.states_refused, 0);
        }
    }

    #[test]
    fn bad_states_are_refused_and_old_ones_go_stale() {
        let (mut robot, sim) = input(TaskId::Ant);
        let t0 = Instant::now();
        let stamp = sim.current().header.stamp;
        let mut js = sim.joint_state(stamp);
        robot.on_joint_state(&js, t0).unwrap();
        // No odometry yet: Ant's observation waits for it.
        assert!(matches!(robot.newest(t0, Duration::from_secs(1)), Newest::Waiting));
        let mut odom = sim.odometry(stamp).unwrap();
        odom.pose.pose.orientation.w = 2.0;
        assert!(robot.on_odometry(&odom, t0).unwrap_err().to_string().contains("not a unit quaternion"));
        odom = sim.odometry(stamp).unwrap();
        robot.on_odometry(&odom, t0).unwrap();
        assert!(matches!(robot.newest(t0, Duration::from_secs(1)), Newest::Fresh { .. }));
        js.velocity[2] = f64::NAN;
        assert!(robot.on_joint_state(&js, t0).is_err());
        js.velocity.pop();
        assert!(matches!(robot.on_joint_state(&js, t0), Err(StateError::Lengths { .. })));
        assert_eq!(robot.stats.states_refused, 3);
        assert!(robot.last_refusal.as_deref().unwrap().contains("velocities"));
        // The good state from before is still the newest, until it is too old.
        let later = t0 + Duration::from_millis(100);
        assert!(matches!(robot.newest(later, Duration::from_millis(50)), Newest::Stale(age) if age >= Duration::from_millis(100)));
    }

    #[test]
    fn a_stacks_own_pace_sets_when_its_state_is_stale() {
        let floor = Duration::from_millis(24);
        let mut p = Pace::new(floor);
        let t0 = Instant::now();
        assert_eq!(p.timeout(), Pace::FIRST, "before the pace is known");
        p.arrived(t0);
        assert_eq!(p.timeout(), Pace::FIRST);
        // A 10 Hz stack: three of its intervals, not three of Hopper's 8 ms control periods.
        p.arrived(t0 + Duration::from_millis(100));
        assert_eq!(p.timeout(), Duration::from_millis(300));
        // A fast stack is held to the floor.
        let mut q = Pace::new(floor);
        for i in 0..20 {
            q.arrived(t0 + Duration::from_millis(i));
        }
        assert_eq!(q.timeout(), floor);
        // The longest of the recent intervals counts, and old ones are forgotten.
        q.arrived(t0 + Duration::from_millis(119));
        assert_eq!(q.timeout(), Duration::from_millis(300));
        for i in 1..=8 {
            q.arrived(t0 + Duration::from_millis(119 + 2 * i));
        }
        assert_eq!(q.timeout(), floor);
    }

    #[test]
    fn each_kind_of_refusal_is_logged_once_and_all_are_counted() {
        let mut r = Refusals::new(Duration::from_secs(10));
        let t0 = Instant::now();
        let nan = StateError::NonFinite { joint: "thigh_joint".into(), what: "velocity", value: f64::NAN };
        assert!(r.note("/joint_states", &nan).unwrap().contains("thigh_joint"));
        assert_eq!(r.note("/joint_states", &nan), None, "the same kind again is counted only");
        assert_eq!(r.summary(t0), None, "the first summary is due a period on");
        // A later fault of another kind is logged although one was logged before.
        let missing = StateError::MissingJoint("foot_joint".into());
        assert!(r.note("/joint_states", &missing).unwrap().contains("lacks joint \"foot_joint\""));
        assert_eq!(r.summary(t0 + Duration::from_secs(5)), None);
        let line = r.summary(t0 + Duration::from_secs(10)).unwrap();
        assert!(line.starts_with("3 state messages refused in the last 10 s") && line.contains("1 missing joint") && line.contains("2 not finite"), "{line}");
        assert_eq!(r.summary(t0 + Duration::from_secs(30)), None, "nothing refused since");
    }

    #[test]
    fn the_safe_command_goes_out_once_per_stop() {
        let mut c = Commander::new(SafeCommand::Zero, 2);
        assert_eq!(c.stop(), None, "nothing to stop before the first command");
        c.command(&[0.5, -0.5]);
        assert_eq!(c.stop(), Some(vec![0.0, 0.0]));
        assert_eq!(c.stop(), None);
        let mut h = Commander::new(SafeCommand::Hold, 2);
        h.command(&[0.5, -0.5]);
        assert_eq!(h.stop(), Some(vec![0.5, -0.5]));
        h.command(&[0.1, 0.2]);
        assert!(!h.stopped());
        assert_eq!(h.stop(), Some(vec![0.1, 0.2]));
    }
}
