//! The online agent both the in-process trainer and the ROS agent node drive: acting in environment units,
//! turning steps into transitions, and training once per environment step after `learning_starts`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::action_scale::ActionScale;
use super::config::CommonConfig;
use super::learner::{Learner, Losses};
use super::params::RngState;
use super::replay_buffer::{ReplayBuffer, Transition};

/// An action chosen by the agent.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// In the environment's units, ready to execute.
    pub env_action: Vec<f64>,
    /// The same action normalised to `[-1, 1]^D`, as the buffer stores it.
    pub action: Vec<f32>,
    /// The critic's value of the action (none for the random warm-up actions).
    pub q: Option<f32>,
}

pub struct OnlineAgent {
    pub learner: Box<dyn Learner>,
    pub buffer: ReplayBuffer,
    pub scale: ActionScale,
    pub common: CommonConfig,
    /// Environment steps observed so far.
    pub env_steps: u64,
    /// Draws the uniform warm-up actions.
    rng: ChaCha8Rng,
    /// What a served model's unsure scores are measured against (none: not calibrated, e.g. while training).
    pub calibration: Option<super::unsure::Calibration>,
}

pub fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

impl OnlineAgent {
    pub fn new(learner: Box<dyn Learner>, common: CommonConfig, obs_dim: usize, low: &[f64], high: &[f64], seed: u64) -> Self {
        OnlineAgent {
            learner,
            buffer: ReplayBuffer::new(obs_dim, low.len(), common.buffer_size),
            scale: ActionScale::new(low, high),
            common,
            env_steps: 0,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xA11CE),
            calibration: None,
        }
    }

    /// Whether the next action is still a uniform warm-up action.
    pub fn warming_up(&self) -> bool {
        self.env_steps < self.common.learning_starts as u64
    }

    /// The action for `obs`: uniform random during warm-up when exploring, else the learner's.
    pub fn act(&mut self, obs: &[f64], explore: bool) -> candle_core::Result<Decision> {
        if explore && self.warming_up() {
            let action: Vec<f32> = (0..self.scale.dim()).map(|_| self.rng.random_range(-1.0f32..=1.0)).collect();
            return Ok(Decision { env_action: self.scale.to_env(&action), action, q: None });
        }
        let out = self.learner.act(&to_f32(obs), explore)?;
        Ok(Decision { env_action: self.scale.to_env(&out.action), action: out.action, q: Some(out.q) })
    }

    /// The policy's action for `obs` without exploration, a function of the model and the observation alone:
    /// the learner's sampling (FQL's latent draws) is seeded from the observation, so that the same observation
    /// gets the same action whoever asks, by whichever path, whatever was asked before. The learner's own
    /// random stream is put back afterwards, so that evaluating a run while it trains changes nothing of its
    /// training, and a checkpoint's evaluation is the one its run logged and the one a served robot gets.
    pub fn policy(&mut self, obs: &[f64]) -> candle_core::Result<Decision> {
        // FNV-1a over the values' bits.
        let seed = obs.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, x| (h ^ x.to_bits()).wrapping_mul(0x0100_0000_01b3));
        let training = self.learner.rng_state();
        self.learner.state().0.rng = ChaCha8Rng::seed_from_u64(seed);
        let decision = self.act(obs, false);
        self.learner.restore_rng(&training);
        decision
    }

    /// The unsure scores of a decision the policy made for `obs` (none without a calibration, or for a
    /// warm-up action).
    pub fn assess(&mut self, obs: &[f64], decision: &Decision) -> candle_core::Result<Option<super::unsure::Assessment>> {
        match (&self.calibration, decision.q) {
            (Some(c), Some(_)) => c.assess(self.learner.as_mut(), obs, &decision.action).map(Some),
            _ => Ok(None),
        }
    }

    /// Stores one transition and, once past warm-up, trains one step on the buffer.
    pub fn observe(&mut self, transition: Transition) -> candle_core::Result<Option<Losses>> {
        self.buffer.push(&transition);
        let step = self.env_steps;
        self.env_steps += 1;
        if step >= self.common.learning_starts as u64 && self.buffer.len() >= 2 {
            return self.learner.train_step(&self.buffer).map(Some);
        }
        Ok(None)
    }

    pub fn rng_state(&self) -> RngState {
        RngState::of(&self.rng)
    }

    pub fn restore_rng(&mut self, state: &RngState) {
        self.rng = state.restore();
    }
}
