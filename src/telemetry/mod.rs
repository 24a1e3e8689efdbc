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

/// How far the critic is from the truth at the states of one evaluation (algorithm §8), for every learner:
/// `Q1(s, π(s))` against the true discounted return of `(s, π(s))`. `bias > 0` is over-estimation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CriticError {
    /// Mean of `Q1 − return`.
    pub bias: f64,
    /// Mean of `|Q1 − return|` (FQL's `e_h`).
    pub abs: f64,
    /// Mean true return of the policy's action at those states, for scale.
    pub true_return: f64,
    pub states: usize,
}

/// The paper's Figure 5 at one step: `samples` buffer actions and the background vector step 1 chose for each,
/// counted per action dimension in `bins` equal bins over `[-1, 1]`. One line of a run's `actions.jsonl`, and
/// what the viewer's bar charts show.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionHistograms {
    pub step: u64,
    pub samples: usize,
    pub bins: usize,
    /// `buffer[d][b]`: buffer actions whose dimension `d` falls in bin `b`.
    pub buffer: Vec<Vec<u32>>,
    pub background: Vec<Vec<u32>>,
}

impl ActionHistograms {
    /// Counts `buffer` and `background`, rows of `dim` values each.
    pub fn count(step: u64, dim: usize, buffer: &[f32], background: &[f32], bins: usize) -> ActionHistograms {
        let per_dim = |values: &[f32]| -> Vec<Vec<u32>> {
            (0..dim).map(|d| histogram(values.iter().skip(d).step_by(dim).copied(), bins).into_iter().map(|c| c as u32).collect()).collect()
        };
        ActionHistograms { step, samples: buffer.len() / dim.max(1), bins, buffer: per_dim(buffer), background: per_dim(background) }
    }

    /// A snapshot read back holds what it says: at least one dimension and bin, and `bins` counts per
    /// dimension in both sets.
    pub fn check(&self) -> Result<(), String> {
        let dims = self.buffer.len();
        if dims == 0 || self.bins == 0 || self.background.len() != dims || self.buffer.iter().chain(&self.background).any(|c| c.len() != self.bins) {
            return Err(format!("a snapshot at step {} with {dims} dimensions does not hold {} bins per dimension for both sets", self.step, self.bins));
        }
        Ok(())
    }
}

/// Counts of `values` in `bins` equal bins over `[-1, 1]` (values outside fall in the end bins).
pub fn histogram(values: impl Iterator<Item = f32>, bins: usize) -> Vec<f64> {
    let mut counts = vec![0.0; bins];
    for v in values.filter(|v| v.is_finite()) {
        let b = (((v + 1.0) / 2.0 * bins as f32).floor() as isize).clamp(0, bins as isize - 1);
        counts[b as usize] += 1.0;
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_count_every_finite_value_once() {
        let h = histogram([-1.0, -0.99, 0.0, 0.49, 0.5, 1.0, 7.0, f32::NAN].into_iter(), 4);
        assert_eq!(h, vec![2.0, 0.0, 2.0, 3.0]);
    }
}
