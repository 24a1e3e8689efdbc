//! `fql_agent`: subscribes to `/fql/observation`, publishes `/fql/action` and `/fql/status`.
//!
//! `train` builds transitions from the observation stream and trains online through the same `Training` as
//! `fql train` (same config, same evaluation and checkpoints), so a lockstep run learns exactly like the
//! in-process trainer with the same seed. `serve` loads a checkpoint and only acts, without noise.
//!
//! The rooms: [`protocol`] (which observation makes a transition and what answers it, without DDS),
//! [`options`] (the settings, their checks, and the run or model they start), `parameters` (the node's ROS
//! parameters), `robot_loop` (acting on a robot's own state topics), `outputs` and `diagnosis` (what goes
//! out), and `node` (the DDS endpoints and the loop that hands each message to its handler).

mod diagnosis;
mod node;
pub mod options;
mod outputs;
mod parameters;
pub mod protocol;
mod robot_loop;

pub use node::run;
pub use options::{AgentMode, AgentOptions, LifecycleMode};
pub use protocol::{AgentCore, AgentStats};

/// A model loaded beside the serving one (`ros2 param set`, `--follow`), or why it could not be.
type Loaded = std::result::Result<crate::nodes::model::Model, (std::path::PathBuf, String)>;
