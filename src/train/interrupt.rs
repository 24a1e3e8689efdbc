//! Stopping a training run on SIGTERM or SIGINT at the next step boundary, with a checkpoint, so that it
//! resumes exactly where it stopped: what a cluster's preemption (Slurm's `--signal`, `scontrol requeue`) and
//! a Ctrl-C need. A second Ctrl-C (SIGINT) while the checkpoint is written ends the process at once. A repeated
//! SIGTERM does not: Slurm signals every process of a job and its task passes the signal on too, so one stop
//! arrives as two SIGTERMs, and ending at the second would lose the checkpoint the first asked for.

use std::sync::atomic::{AtomicI32, Ordering};

/// The first signal received (0: none).
static RECEIVED: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(signal: libc::c_int) {
    if !note(signal) && signal == libc::SIGINT {
        // Only async-signal-safe calls here.
        unsafe { libc::_exit(128 + signal) };
    }
}

/// From now on SIGTERM and SIGINT ask the running loop to checkpoint and stop (see [`requested`]).
pub fn install() {
    unsafe {
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
    }
}

/// Records `signal` as the one that asked to stop, in a process whose signals tokio receives (the nodes,
/// [`crate::nodes::shutdown_signal`]): work under way that its loop cannot interrupt, a checkpoint's unsure
/// calibration, sees it in [`requested`] and ends early. True if it is the first; async-signal-safe (one
/// atomic), so [`install`]'s handler records through it too.
pub fn note(signal: i32) -> bool {
    RECEIVED.compare_exchange(0, signal, Ordering::SeqCst, Ordering::SeqCst).is_ok()
}

/// The signal that asked the run to stop, if one did.
pub fn requested() -> Option<i32> {
    match RECEIVED.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// A run stopped by a signal after checkpointing: `--resume` continues it bit-identically.
#[derive(Debug, thiserror::Error)]
#[error("stopped by {} at step {step}, checkpointed: --resume continues it", signal_name(*.signal))]
pub struct Interrupted {
    pub signal: i32,
    pub step: u64,
}

impl Interrupted {
    /// The exit status a process killed by the signal would have had (128 + signal), as shells and Slurm
    /// read it.
    pub fn exit_code(&self) -> i32 {
        128 + self.signal
    }
}

/// Whether a child `fql train` ended as [`Interrupted`] does (exit 128 + SIGTERM or SIGINT): it stopped with a
/// checkpoint, so its run is unfinished, not failed.
pub fn stopped_with_checkpoint(status: &std::process::ExitStatus) -> bool {
    matches!(status.code(), Some(c) if c == 128 + libc::SIGTERM || c == 128 + libc::SIGINT)
}

fn signal_name(signal: i32) -> &'static str {
    match signal {
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        _ => "a signal",
    }
}
