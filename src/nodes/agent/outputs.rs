//! Where an agent's answers go: the command topic (if any) and the action topic of the simulator answered.

use std::time::Instant;

use super::robot_loop::RobotOut;
use crate::msgs::{Action, Float64MultiArray, Header};
use crate::nodes::clock::NodeClock;
use crate::nodes::diagnostics::Latencies;
use crate::nodes::NodeRecorder;

/// Where an agent's answers go: the command topic (if any) and the action topic of the simulator it answers.
pub(super) struct Outputs<'a> {
    pub(super) command: Option<&'a ros2_client::Publisher<Float64MultiArray>>,
    pub(super) command_topic: &'a str,
    pub(super) action: &'a ros2_client::Publisher<Action>,
    pub(super) action_topic: &'a str,
    pub(super) clock: &'a NodeClock,
}

impl Outputs<'_> {
    /// What the robot loop decided: the command (or the safe one), as a command and as an action.
    pub(super) fn send(&self, out: &RobotOut, recorder: &mut NodeRecorder, latencies: &mut Latencies) {
        // A safe command answers no observation: it is stamped when sent, and carries no Q.
        let (stamp, data, q, received) = match out {
            RobotOut::Command { action, q, stamp, received } => (*stamp, action, *q, Some(*received)),
            RobotOut::Safe(data) => (self.clock.now(), data, f64::NAN, None),
        };
        self.publish(Action { header: Header::at(stamp), action: data.clone(), q }, received, recorder, latencies);
    }

    /// One action out: as a `Float64MultiArray` command where there is a command topic, and on the action
    /// topic, each recorded; `received` (when the observation it answers arrived) is counted in the latencies.
    pub(super) fn publish(&self, action: Action, received: Option<Instant>, recorder: &mut NodeRecorder, latencies: &mut Latencies) {
        let stamp = action.header.stamp;
        if let Some(p) = self.command {
            let command = Float64MultiArray::vector("actuators", action.action.clone());
            recorder.write(self.command_topic, &command, stamp);
            if let Err(e) = p.publish(command) {
                tracing::warn!("command not sent: {e:?}");
            }
        }
        recorder.write(self.action_topic, &action, stamp);
        if let Err(e) = self.action.publish(action) {
            tracing::warn!("action not sent: {e:?}");
        }
        if let Some(received) = received {
            latencies.add(received.elapsed());
        }
    }
}
