//! Frictional Q-learning over MuJoCo and ROS 2.
//!
//! Layers, each using only those before it: [`mujoco`] (FFI) → [`envs`] (Gymnasium v4 tasks) → [`agent`]
//! (learning, no I/O) → [`train`] (driving a learner over a task).

pub mod agent;
pub mod atomic_file;
pub mod bench;
pub mod envs;
pub mod train;
pub mod mujoco;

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
