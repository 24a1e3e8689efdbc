//! Where an FQL environment step's time goes, for `fql bench train-step`: the wall time of each part of
//! acting and training ([`PartTimes`], kept by [`super::fql::Fql`] only when asked), and the matrix-product
//! FLOPs each part does ([`step_flops`]), so that each part can be set beside its floor at the measured peak.

use std::time::Duration;

use super::config::{Background, FqlConfig};

/// The parts of one FQL environment step: acting, and the numbered steps of algorithm §5.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    Act,
    Background,
    Cvae,
    Target,
    Critic,
    Actor,
}

impl Part {
    pub const ALL: [Part; 6] = [Part::Act, Part::Background, Part::Cvae, Part::Target, Part::Critic, Part::Actor];

    pub fn label(self) -> &'static str {
        match self {
            Part::Act => "act (128 candidates)",
            Part::Background => "1 background",
            Part::Cvae => "2 cVAE + discriminator",
            Part::Target => "3a critic target",
            Part::Critic => "3b critic update",
            Part::Actor => "4 actor + soft updates",
        }
    }
}

/// Wall time spent in each [`Part`], summed over steps.
#[derive(Debug, Clone, Default)]
pub struct PartTimes([Duration; 6]);

impl PartTimes {
    pub fn add(&mut self, part: Part, took: Duration) {
        self.0[part as usize] += took;
    }

    /// Each part's label and time, in step order.
    pub fn parts(&self) -> [(&'static str, Duration); 6] {
        Part::ALL.map(|p| (p.label(), self.0[p as usize]))
    }
}

/// How a network's matrix multiplies are counted.
#[derive(Clone, Copy)]
enum Pass {
    /// Forward only.
    Forward,
    /// Forward and backward to the weights (and to every layer's input but the first).
    Train,
    /// Forward and backward to the inputs only (frozen weights, as the critic in the actor loss).
    InputGrad,
}

/// Multiply-add FLOPs (2 per MAC) of an MLP over `rows` inputs.
fn mlp_flops(rows: usize, sizes: &[usize], pass: Pass) -> f64 {
    sizes
        .windows(2)
        .enumerate()
        .map(|(i, w)| {
            let fwd = 2.0 * rows as f64 * w[0] as f64 * w[1] as f64;
            fwd * match pass {
                Pass::Forward => 1.0,
                Pass::Train if i == 0 => 2.0,
                Pass::Train => 3.0,
                Pass::InputGrad => 2.0,
            }
        })
        .sum()
}

/// [`mlp_flops`] forward over `states × k` rows that share their states: the first layer's state columns
/// (`obs` of `sizes[0]`) once per state (see `inference::PerState`), the rest per row.
fn per_state_flops(states: usize, k: usize, obs: usize, sizes: &[usize]) -> f64 {
    if k <= 1 {
        return mlp_flops(states * k, sizes, Pass::Forward);
    }
    let mut rest = sizes.to_vec();
    rest[0] -= obs;
    2.0 * states as f64 * obs as f64 * sizes[1] as f64 + mlp_flops(states * k, &rest, Pass::Forward)
}

/// Matrix-multiply FLOPs of one environment step (one act and one training step), per part of
/// [`Part::ALL`]; elementwise work is not counted.
pub fn step_flops(obs: usize, act: usize, batch: usize, cfg: &FqlConfig) -> [f64; 6] {
    let (s, d, n, h, hc) = (obs, act, batch, cfg.hidden, cfg.cvae_hidden);
    let l = cfg.latent_per_action_dim * d;
    let decoder = [s + 2 * l, hc, hc, d];
    let actor = [s + d, h, h, d];
    let critic = [s + d, h, h, 1];
    let encoder = [s + d, hc, hc];
    let (m, c) = (cfg.candidates, cfg.target_candidates);
    let k = d.saturating_sub(1);
    let nb = match cfg.background {
        Background::Augmentation => n * k,
        _ => n,
    };
    let act_part = per_state_flops(1, m, s, &decoder) + per_state_flops(1, m, s, &actor) + per_state_flops(1, m, s, &critic);
    let background = if cfg.background == Background::Critic { per_state_flops(n, k, s, &critic) } else { 0.0 };
    let heads = |rows: usize| 2.0 * 2.0 * 3.0 * rows as f64 * hc as f64 * l as f64;
    let cvae = mlp_flops(n, &encoder, Pass::Train) + heads(n)
        + mlp_flops(n + nb, &encoder, Pass::Train) + heads(n + nb)
        + mlp_flops(n + nb, &decoder, Pass::Train);
    let target = per_state_flops(n, c, s, &decoder) + per_state_flops(n, c, s, &actor) + 2.0 * per_state_flops(n, c, s, &critic);
    let critic_update = 2.0 * mlp_flops(n, &critic, Pass::Train);
    let actor_update = (mlp_flops(n, &decoder, Pass::Forward) + mlp_flops(n, &actor, Pass::Train)
        + mlp_flops(n, &critic, Pass::InputGrad)) / cfg.policy_delay as f64;
    [act_part, background, cvae, target, critic_update, actor_update]
}
