//! Frictional Q-learning over MuJoCo and ROS 2.
//!
//! Floors, each using only those below it (docs/house.md): [`mujoco`] (FFI) → [`envs`] (Gymnasium v4 tasks)
//! and [`nn`] (the arithmetic, with oneDNN's FFI) → [`agent`] (the learners and the served policy, no I/O) →
//! [`msgs`] (the ROS 2 message types and their CDR) → [`telemetry`] (Rerun viewer, MCAP recordings) →
//! [`train`] (one run: trainer, checkpoints, run files) → [`experiments`] (grids, Slurm, report, benchmarks)
//! and [`nodes`] (ROS 2 over DDS) → the binaries.

pub mod agent;
pub mod atomic_file;
pub mod envs;
pub mod experiments;
pub mod msgs;
pub mod mujoco;
pub mod nn;
pub mod nodes;
pub mod provenance;
pub mod telemetry;
pub mod train;
#[cfg(test)]
pub(crate) mod test_support;

/// Keeps freed memory in the process instead of returning it to the kernel at once.
///
/// A training step allocates and frees hundreds of megabyte-sized tensors; by default glibc serves each from
/// a fresh `mmap` and unmaps it on free, so every step pays page faults and page zeroing for all of them.
/// Raising the mmap threshold to its maximum and turning trimming off makes the heap recycle them.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 * 1024 * 1024);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 64 * 1024 * 1024);
    }
}

/// Fixes the matrix-multiply thread count before rayon or candle start their pools, so that results are
/// deterministic per thread count.
pub fn set_compute_threads(threads: usize) {
    std::env::set_var("RAYON_NUM_THREADS", threads.max(1).to_string());
    // candle's element-wise pool spins while it waits; its passes are memory-bound, so one thread serves.
    std::env::set_var("CANDLE_NUM_THREADS", "1");
}

/// An error and its causes on one line, each cause once: a cause whose text an outer message already holds
/// (a message that embeds its source, as many `thiserror` messages do) is not repeated.
pub fn error_line(e: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !text.is_empty() && !parts.iter().any(|p| p.contains(&text)) {
            parts.push(text);
        }
    }
    parts.join(": ")
}

/// Log lines to stderr, filtered by `RUST_LOG` (default: `info`, with RustDDS's own chatter at errors only).
///
/// RustDDS 0.15's UDP listener has one error line, and it is spurious: on shutdown it leaves its multicast
/// group on the unspecified interface instead of the ones it joined, which the kernel refuses (`No such
/// device`, or `Address not available`) while closing the socket leaves the group anyway. The default filter
/// silences that target so a clean stop logs no error. ros2-client's service wrappers warn on every request
/// that carries its id in the sample identity rather than the related one (as ros2-client's own clients do)
/// and then use it correctly: one line per request, which the default filter also drops.
pub fn init_logging() {
    init_logging_as(None);
}

/// The log filter when neither `RUST_LOG` nor `--log-level` says otherwise; its first directive is the base
/// level.
pub const LOG_FILTER: &str = "info,rustdds=error,rustdds::network::udp_listener=off,ros2_client=warn,ros2_client::service::wrappers=error";

/// Logging to stderr through `filter` (a node's `--log-level`), else `RUST_LOG`, else [`LOG_FILTER`].
pub fn init_logging_as(filter: Option<String>) {
    let filter = match filter {
        Some(f) => tracing_subscriber::EnvFilter::new(f),
        None => tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| LOG_FILTER.into()),
    };
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour codes only for a terminal, not in log files.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_error_line_states_each_cause_once() {
        #[derive(Debug, thiserror::Error)]
        #[error("cannot read config a.toml: {source}")]
        struct Read {
            source: std::io::Error,
        }
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file or directory (os error 2)");
        let e = anyhow::Error::new(Read { source: io }).context("starting the run");
        assert_eq!(super::error_line(&e), "starting the run: cannot read config a.toml: No such file or directory (os error 2)");
    }
}
