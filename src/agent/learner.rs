//! What every learner is to its callers: the [`Learner`] trait (acting, one training step, its state for
//! checkpoints) in normalised action units, its outputs, and which learners there are ([`Algo`]).

use std::collections::{BTreeMap, HashMap};

use candle_core::{Result, Tensor};

use super::params::{LearnerParams, RngState};
use super::replay_buffer::ReplayBuffer;
use crate::nn::nets::Adam;

/// Named scalar losses of one training step, in a fixed order.
pub type Losses = Vec<(&'static str, f32)>;

/// An action in normalised units with the critic's value of it.
#[derive(Debug, Clone, PartialEq)]
pub struct ActOutput {
    pub action: Vec<f32>,
    pub q: f32,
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
    /// `|Q1 − Q2|` of each `(state, action)` row (none for a learner with one critic): how far apart the
    /// twin critics are where the policy acts, one of the unsure scores (`unsure.rs`).
    fn critic_gap(&mut self, _obs: &[f32], _actions: &[f32]) -> Result<Option<Vec<f32>>> {
        Ok(None)
    }
    /// The negative ELBO of each `(state, action)` row under the learner's generative model of the buffer's
    /// actions (none for a learner without one): FQL's cVAE.
    fn action_surprise(&mut self, _obs: &[f32], _actions: &[f32]) -> Result<Option<Vec<f32>>> {
        Ok(None)
    }
    /// One gradient step from a batch of the buffer.
    fn train_step(&mut self, buffer: &ReplayBuffer) -> Result<Losses>;
    /// What the learner checkpoints: its parameters, counters and generator, and its optimisers by name.
    fn state(&mut self) -> (&mut LearnerParams, Vec<(&'static str, &mut Adam)>);
    fn params(&self) -> &LearnerParams;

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
    fn load(&mut self, tensors: &HashMap<String, Tensor>, counters: &BTreeMap<String, u64>, rng: &RngState) -> Result<()> {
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
