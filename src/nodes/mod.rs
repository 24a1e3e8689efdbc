//! The two ROS 2 nodes over RustDDS: `fql_sim` ([`sim`]) wraps a task, `fql_agent` ([`agent`]) learns from
//! it or serves a trained policy. Each node is a core that converts messages and knows the protocol (tested
//! without DDS), and a thin async loop that moves messages between DDS and the core.

pub mod agent;
pub mod bench;
pub mod clock;
pub mod command_line;
pub mod dds;
pub mod diagnostics;
pub mod lifecycle;
pub mod model;
pub mod parameters;
pub mod robot;
pub mod ros_args;
pub mod sim;

/// Sets `ROS_DISTRO` to [`crate::msgs::ROS_DISTRO`] when the environment leaves it unset, as it is outside a sourced ROS
/// workspace (ros2-client warns at every start otherwise). Call before any thread starts.
pub fn default_ros_distro() {
    if std::env::var_os("ROS_DISTRO").is_none_or(|v| v.is_empty()) {
        std::env::set_var("ROS_DISTRO", crate::msgs::ROS_DISTRO);
    }
}

/// Logs `message` the first time `key` is seen by `seen`, so that a flood of bad input costs one log line.
pub(crate) fn warn_once(seen: &mut std::collections::HashSet<&'static str>, key: &'static str, message: std::fmt::Arguments<'_>) {
    if seen.insert(key) {
        tracing::warn!("{message} (further cases are counted, not logged)");
    }
}

/// A node's MCAP recording of what it publishes and receives. A write that fails (a full disk) stops the
/// recording with one warning; the node goes on.
pub struct NodeRecorder(Option<crate::telemetry::recording::Recorder>);

impl NodeRecorder {
    pub fn open(path: Option<&std::path::Path>, spec: &crate::envs::TaskSpec, writer: &str) -> anyhow::Result<NodeRecorder> {
        use crate::telemetry::recording::{Recorder, RecordingInfo};
        let info = RecordingInfo::of(spec, writer);
        Ok(NodeRecorder(path.map(|p| Recorder::create(p, info)).transpose()?))
    }

    pub fn write<T: crate::msgs::RosType + serde::Serialize>(&mut self, topic: &str, msg: &T, stamp: crate::msgs::Time) {
        if let Some(r) = &mut self.0 {
            if let Err(e) = r.write(topic, msg, stamp.as_nanos()) {
                tracing::warn!("recording stopped: {e}");
                self.0 = None;
            }
        }
    }

    pub fn finish(self) {
        if let Some(r) = self.0 {
            if let Err(e) = r.finish() {
                tracing::warn!("{e}");
            }
        }
    }
}

/// Stops a node's background task and waits until it has, so that its endpoints are gone before the node.
pub(crate) async fn stop_task(task: tokio::task::JoinHandle<()>) {
    task.abort();
    let _ = task.await;
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM, so that a node stops cleanly and says goodbye on DDS. The signals
/// are watched by a task of their own, which runs while the node's loop is busy (a training checkpoint's
/// unsure calibration takes FQL seconds), and recorded at once (`train::interrupt::note`), so that such work
/// ends early.
pub async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    // Installed here, so that a handler that cannot be installed fails the node, not the watcher alone.
    let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
    let watcher = tokio::spawn(async move {
        let (signal, name) = tokio::select! {
            _ = tokio::signal::ctrl_c() => (libc::SIGINT, "SIGINT"),
            _ = term.recv() => (libc::SIGTERM, "SIGTERM"),
        };
        crate::train::interrupt::note(signal);
        tracing::info!("{name}: stopping");
    });
    let _ = watcher.await;
}
