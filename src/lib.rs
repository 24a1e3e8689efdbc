//! Frictional Q-learning over MuJoCo and ROS 2.
//!
//! Layers, each using only those before it: [`mujoco`] (FFI) → [`envs`] (Gymnasium v4 tasks) → [`agent`]
//! (learning, no I/O).

pub mod agent;
pub mod atomic_file;
pub mod bench;
pub mod envs;
pub mod mujoco;
