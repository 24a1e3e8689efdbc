//! The two ROS 2 nodes over RustDDS: `fql_sim` ([`sim`]) wraps a task, `fql_agent` ([`agent`]) learns from
//! it or serves a trained policy. Each node is a core that converts messages and knows the protocol (tested
//! without DDS), and a thin async loop that moves messages between DDS and the core.

pub mod agent;
pub mod bench;
pub mod dds;
pub mod msgs;
pub mod sim;

/// Logs `message` the first time `key` is seen by `seen`, so that a flood of bad input costs one log line.
pub(crate) fn warn_once(seen: &mut std::collections::HashSet<&'static str>, key: &'static str, message: std::fmt::Arguments<'_>) {
    if seen.insert(key) {
        tracing::warn!("{message} (further cases are counted, not logged)");
    }
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM, so that a node stops cleanly and says goodbye on DDS.
pub async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT: stopping"),
        _ = term.recv() => tracing::info!("SIGTERM: stopping"),
    }
}
