//! The time a node stamps its messages with, as ROS 2's `use_sim_time` has it: the wall clock, or simulated
//! time from `/clock` (`rosgraph_msgs/msg/Clock`), zero until the first message has come, as in rclcpp.
//! Timeouts (a stale robot state, a missing action) stay on the wall clock in both cases: they guard a
//! robot in real time, and simulated time may stand still.
//!
//! ros2-client's own spinner would subscribe `/clock` as `builtin_interfaces/msg/Time`, a second type on
//! the topic that makes `ros2 topic echo /clock` refuse to choose; the nodes do not run that spinner, and
//! follow `/clock` here with the type simulators publish.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use futures::StreamExt;
use ros2_client::qos::{Durability, History};
use ros2_client::QosProfile;

use super::dds::{self, RosError};
use super::ros_args::NodeNames;
use crate::msgs::{Clock, Time};

/// The global clock topic, as Gazebo and Webots publish it (remappable like any name).
pub const TOPIC: &str = "/clock";

/// rclcpp's `ClockQoS`: best effort, keep last 1. A subscription this loose matches any publisher.
pub fn subscription_qos() -> QosProfile {
    QosProfile::publisher_default().reliability_best_effort().durability(Durability::Volatile).history(History::KeepLast { depth: 1 })
}

/// What a simulator publishes `/clock` with: ROS 2's default (reliable, keep last 10), so that reliable and
/// best-effort subscribers both match.
pub fn publisher_qos() -> QosProfile {
    dds::ros_default_qos()
}

/// Simulated time in nanoseconds, shared between the task that follows `/clock` and the node that stamps.
#[derive(Debug, Clone, Default)]
pub struct SimTime(Arc<AtomicU64>);

impl SimTime {
    pub fn set(&self, t: Time) {
        self.0.store(t.as_nanos(), Ordering::Relaxed);
    }

    pub fn get(&self) -> Time {
        Time::from_nanos(self.0.load(Ordering::Relaxed))
    }
}

/// Where a node's stamps come from.
#[derive(Debug, Clone)]
pub enum NodeClock {
    Wall,
    /// `use_sim_time`: the newest `/clock`.
    Sim(SimTime),
}

impl NodeClock {
    pub fn now(&self) -> Time {
        match self {
            NodeClock::Wall => Time::now(),
            NodeClock::Sim(t) => t.get(),
        }
    }
}

/// The clock of a node started with `use_sim_time` (`Sim`, following `/clock` as `names` remaps it) or
/// without (`Wall`), and the task that keeps a simulated one up to date (run it beside the node).
pub fn node_clock(node: &mut ros2_client::Node, names: &NodeNames, use_sim_time: bool) -> Result<(NodeClock, Option<impl std::future::Future<Output = ()> + Send + 'static>), RosError> {
    if !use_sim_time {
        return Ok((NodeClock::Wall, None));
    }
    let topic = names.resolve(TOPIC)?;
    let sub = dds::subscription_with_qos::<Clock>(node, &topic, subscription_qos())?;
    let time = SimTime::default();
    let shared = time.clone();
    tracing::info!("use_sim_time: stamps follow {topic}");
    let follow = async move {
        let mut stream = std::pin::pin!(sub.async_stream());
        let mut bad = 0u64;
        while let Some(msg) = stream.next().await {
            match msg {
                Ok((c, _)) => shared.set(c.clock),
                Err(e) => {
                    bad += 1;
                    if bad == 1 {
                        tracing::warn!("an undecodable /clock message: {e:?} (further ones are not logged)");
                    }
                }
            }
        }
    };
    Ok((NodeClock::Sim(time), Some(follow)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_simulated_clock_reads_what_was_set_and_starts_at_zero() {
        let t = SimTime::default();
        let c = NodeClock::Sim(t.clone());
        assert_eq!(c.now(), Time::default());
        t.set(Time { sec: 12, nanosec: 8_000_000 });
        assert_eq!(c.now(), Time { sec: 12, nanosec: 8_000_000 });
        assert!(NodeClock::Wall.now().sec > 1_700_000_000);
    }
}
