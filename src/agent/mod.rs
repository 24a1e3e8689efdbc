//! Learning: pure computation, no I/O. The trainer and the ROS agent node both drive a [`Learner`].

pub mod action_scale;
pub mod backprop;
pub mod config;
pub mod cvae;
pub mod fql;
pub mod inference;
pub mod kernels;
pub mod matmul;
pub mod nets;
pub mod orthonormal;
pub mod params;
pub mod profile;
pub mod replay_buffer;
pub mod sac;
pub mod td3;

use std::collections::HashMap;

use candle_core::{Result, Tensor};
use rand_chacha::ChaCha8Rng;

use replay_buffer::ReplayBuffer;

/// Named scalar losses of one training step, in a fixed order.
pub type Losses = Vec<(&'static str, f32)>;

/// An action in normalised units with the critic's value of it.
#[derive(Debug, Clone, PartialEq)]
pub struct ActOutput {
    pub action: Vec<f32>,
    pub q: f32,
}

/// Where a ChaCha8 generator stands, so that a restored learner draws the same numbers.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    pub word_pos: u128,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> RngState {
        RngState { seed: rng.get_seed(), stream: rng.get_stream(), word_pos: rng.get_word_pos() }
    }

    pub fn restore(&self) -> ChaCha8Rng {
        use rand::SeedableRng;
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos);
        rng
    }
}

/// A continuous-control learner in normalised action units.
pub trait Learner: Send {
    /// The action for one observation; `explore` adds the learner's exploration.
    fn act(&mut self, obs: &[f32], explore: bool) -> Result<ActOutput>;
    /// `Q1(s, a)` of one state for each row of `actions`.
    fn q1(&mut self, obs: &[f32], actions: &[f32]) -> Result<Vec<f32>>;
    /// For each row of `obs` and `actions`, the orthonormal counterpart of the action the critic values least
    /// (FQL's background data, the paper's Figure 5); none for learners without background data.
    fn background(&mut self, _obs: &[f32], _actions: &[f32]) -> Result<Option<Vec<f32>>> {
        Ok(None)
    }
    /// One gradient step from a batch of the buffer.
    fn train_step(&mut self, buffer: &ReplayBuffer) -> Result<Losses>;
    /// What the learner checkpoints: its parameters, counters and generator, and its optimisers by name.
    fn state(&mut self) -> (&mut params::LearnerParams, Vec<(&'static str, &mut nets::Adam)>);
    fn params(&self) -> &params::LearnerParams;

    /// Every parameter and optimiser tensor, by name (for checkpoints).
    fn tensors(&mut self) -> Vec<(String, Tensor)> {
        let (p, optimisers) = self.state();
        p.tensors(&optimisers)
    }
    /// Step counters (training steps, optimiser steps), by name.
    fn counters(&mut self) -> Vec<(String, u64)> {
        let (p, optimisers) = self.state();
        p.counters(&optimisers)
    }
    fn rng_state(&self) -> RngState {
        RngState::of(&self.params().rng)
    }
    /// Puts the learner's random generator back where [`Learner::rng_state`] found it.
    fn restore_rng(&mut self, rng: &RngState) {
        self.state().0.rng = rng.restore();
    }
    /// Restores what [`Learner::tensors`], [`Learner::counters`] and [`Learner::rng_state`] gave, checking
    /// every name and shape first.
    fn load(&mut self, tensors: &HashMap<String, Tensor>, counters: &HashMap<String, u64>, rng: &RngState) -> Result<()> {
        let (p, mut optimisers) = self.state();
        p.load(&mut optimisers, tensors, counters, rng)
    }
}

/// The learners fql can train: FQL, and the paper's baselines behind the same interface.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    Fql,
    Td3,
    Sac,
    Ddpg,
}

impl Algo {
    pub const ALL: [Algo; 4] = [Algo::Fql, Algo::Td3, Algo::Sac, Algo::Ddpg];

    pub fn name(self) -> &'static str {
        match self {
            Algo::Fql => "fql",
            Algo::Td3 => "td3",
            Algo::Sac => "sac",
            Algo::Ddpg => "ddpg",
        }
    }
}

impl std::str::FromStr for Algo {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Algo, String> {
        Algo::ALL.into_iter().find(|a| a.name() == s).ok_or_else(|| format!("unknown algorithm {s:?}; known: fql, td3, sac, ddpg"))
    }
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.name())
    }
}

/// Builds a freshly initialised learner for a config and task sizes.
pub fn build_learner(algo: Algo, config: &config::Config, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Box<dyn Learner>> {
    let common = config.common_for(algo);
    Ok(match algo {
        Algo::Fql => Box::new(fql::Fql::new(common, config.fql.clone(), obs_dim, act_dim, seed)?),
        Algo::Td3 => Box::new(td3::Td3::new(common, config.td3.clone(), obs_dim, act_dim, seed)?),
        Algo::Ddpg => Box::new(td3::Td3::new(common, config.ddpg.clone(), obs_dim, act_dim, seed)?),
        Algo::Sac => Box::new(sac::Sac::new(common, config.sac.clone(), obs_dim, act_dim, seed)?),
    })
}
