//! A serving agent on a robot stack's own topics: the newest `sensor_msgs/JointState` (and, for a floating
//! base, `nav_msgs/Odometry`) becomes the task's observation, and commands go out on a timer at the
//! controller's rate (or once per joint state), stopping with one safe command when the state goes stale.
//! No DDS here: the node feeds messages and clock readings in and publishes what comes out.

use std::time::{Duration, Instant};

use crate::envs::state::{BaseState, Joints, StateError, StateObserver};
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

    /// The observation of the newest state if every part of it is younger than `timeout`.
    pub fn newest(&self, now: Instant, timeout: Duration) -> Newest {
        let Some((joints, received, stamp)) = &self.joints else { return Newest::Waiting };
        let base = match (&self.base, self.observer.floating_base()) {
            (_, false) => None,
            (None, true) => return Newest::Waiting,
            (Some((b, at)), true) => Some((b, *at)),
        };
        let oldest = base.map_or(*received, |(_, at)| at.min(*received));
        let age = now.saturating_duration_since(oldest);
        if age > timeout {
            return Newest::Stale(age);
        }
        match self.observer.observe(joints, base.map(|(b, _)| b)) {
            Ok(observation) => Newest::Fresh { observation, received: *received, stamp: *stamp },
            // Both parts were checked when they came: nothing is left to fail.
            Err(_) => Newest::Waiting,
        }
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
