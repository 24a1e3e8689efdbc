//! What a run shows and keeps beyond its own files: live telemetry to the Rerun viewer ([`viewer`]) and
//! recordings of the FQL topics as MCAP ([`recording`]).

pub mod recording;
pub mod viewer;

use serde::{Deserialize, Serialize};

/// The friction-angle diagnostic of one evaluation (algorithm §8): mean absolute gaps between `Q1` and the true
/// discounted returns, of the policy's action (`e_h`) and of its critic-chosen background vector (`e_b`),
/// and `theta = atan2(e_b, e_h)` in radians.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Friction {
    pub e_b: f64,
    pub e_h: f64,
    pub theta: f64,
    /// States it was measured at.
    pub states: usize,
}
