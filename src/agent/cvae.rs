//! The state-conditioned contrastive VAE (Abid & Zou) of algorithm §3, and the total-correlation discriminator.
//!
//! Names follow docs/algorithm.md §3: the *salient* latent `s̄` is encoded from target data `(s, a)` only; the
//! *irrelevant* latent `z` from target and background `(s, v)`. One decoder `f([s, z, s̄])` reconstructs
//! both, background with `s̄ = 0`. No cVAE layer has a bias.

use candle_core::{Result, Tensor, D};
use rand::Rng;
use rand_distr::StandardNormal;

use super::config::TcMode;
use super::kernels::Act;
use super::nets::{Linear, Mlp, OutputActivation, ParamInit};

/// log-std heads are clamped to this range.
pub const LOG_STD_RANGE: (f64, f64) = (-5.0, 2.0);
/// Discriminator outputs are clamped away from 0 and 1 before their logarithms (as the authors' code does).
pub const PROB_EPS: f64 = 1e-6;

/// `[s, a] → 512 → 512` (ReLU after both), then mean and log-std heads.
pub struct Encoder {
    pub l0: Linear,
    pub l1: Linear,
    pub mean: Linear,
    pub log_std: Linear,
}

/// A reparameterised latent sample with the distribution it came from.
pub struct Latent {
    pub sample: Tensor,
    pub mean: Tensor,
    pub log_std: Tensor,
}

impl Latent {
    /// Rows `start .. start + len` of the sample and its distribution.
    pub fn rows(&self, start: usize, len: usize) -> Result<Latent> {
        Ok(Latent { sample: self.sample.narrow(0, start, len)?, mean: self.mean.narrow(0, start, len)?, log_std: self.log_std.narrow(0, start, len)? })
    }
}

impl Encoder {
    fn new<R: Rng>(init: &mut ParamInit<'_, R>, name: &str, inputs: usize, hidden: usize, latent: usize) -> Result<Encoder> {
        Ok(Encoder {
            l0: Linear::new(init, &format!("{name}.l0"), inputs, hidden, false)?,
            l1: Linear::new(init, &format!("{name}.l1"), hidden, hidden, false)?,
            mean: Linear::new(init, &format!("{name}.mean"), hidden, latent, false)?,
            log_std: Linear::new(init, &format!("{name}.log_std"), hidden, latent, false)?,
        })
    }

    /// Encodes `x = [s, a]`; `noise` is standard normal of the latent's shape.
    pub fn encode(&self, x: &Tensor, noise: &Tensor) -> Result<Latent> {
        let h = self.l1.apply(&self.l0.apply(x, Act::Relu, false)?, Act::Relu, false)?;
        let mean = self.mean.forward(&h)?;
        let log_std = self.log_std.forward(&h)?.clamp(LOG_STD_RANGE.0, LOG_STD_RANGE.1)?;
        let sample = (&mean + (log_std.exp()? * noise)?)?;
        Ok(Latent { sample, mean, log_std })
    }

    pub fn vars(&self) -> Vec<candle_core::Var> {
        [&self.l0, &self.l1, &self.mean, &self.log_std].into_iter().flat_map(Linear::vars).collect()
    }
}

/// `KL(N(μ, σ²) ‖ N(0, 1))` summed over latent dimensions, averaged over the batch.
pub fn kl_to_standard_normal(l: &Latent) -> Result<Tensor> {
    let two_log_std = (&l.log_std * 2.0)?;
    let per_dim = ((two_log_std.exp()? + l.mean.sqr()?)? - 1.0)? - two_log_std;
    (per_dim?.sum(D::Minus1)? * 0.5)?.mean_all()
}

pub struct ContrastiveVae {
    pub salient: Encoder,
    pub irrelevant: Encoder,
    pub decoder: Mlp,
    pub latent: usize,
}

impl ContrastiveVae {
    pub fn new<R: Rng>(init: &mut ParamInit<'_, R>, obs: usize, act: usize, hidden: usize, latent: usize) -> Result<Self> {
        Ok(ContrastiveVae {
            salient: Encoder::new(init, "cvae.salient", obs + act, hidden, latent)?,
            irrelevant: Encoder::new(init, "cvae.irrelevant", obs + act, hidden, latent)?,
            decoder: Mlp::new(init, "cvae.decoder", &[obs + 2 * latent, hidden, hidden, act], false, OutputActivation::Tanh)?,
            latent,
        })
    }

    pub fn decode(&self, s: &Tensor, z: &Tensor, salient: &Tensor) -> Result<Tensor> {
        self.decoder.forward(&Tensor::cat(&[s, z, salient], 1)?)
    }

    pub fn vars(&self) -> Vec<candle_core::Var> {
        let mut v = self.salient.vars();
        v.extend(self.irrelevant.vars());
        v.extend(self.decoder.vars());
        v
    }
}

/// Standard normal samples of shape `(rows, cols)`.
pub fn normal(rng: &mut impl Rng, rows: usize, cols: usize, device: &candle_core::Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..rows * cols).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
    Tensor::from_vec(v, (rows, cols), device)
}

/// `σ(Linear(4D → 1))` over `[z, s̄]` pairs: tells a sample's own pair from a pair mixed across samples.
pub struct Discriminator {
    pub linear: Linear,
}

impl Discriminator {
    pub fn new<R: Rng>(init: &mut ParamInit<'_, R>, latent: usize) -> Result<Self> {
        Ok(Discriminator { linear: Linear::new(init, "discriminator", 2 * latent, 1, true)? })
    }

    fn prob(&self, pairs: &Tensor, frozen: bool) -> Result<Tensor> {
        let logit = if frozen { self.linear.forward_frozen(pairs)? } else { self.linear.forward(pairs)? };
        candle_nn::ops::sigmoid(&logit)?.clamp(PROB_EPS, 1.0 - PROB_EPS)
    }

    /// `-mean log D(pos) - mean log(1 - D(neg))`, on constant inputs: trains only the discriminator.
    pub fn loss(&self, pos: &Tensor, neg: &Tensor) -> Result<Tensor> {
        let p = self.prob(&pos.detach(), false)?;
        let n = self.prob(&neg.detach(), false)?;
        p.log()?.mean_all()?.neg()? - (1.0 - n)?.log()?.mean_all()?
    }

    /// `TC = mean log(D(pos) / (1 - D(pos)))` through frozen weights; `Detached` cuts its gradient too.
    pub fn total_correlation(&self, pos: &Tensor, mode: TcMode) -> Result<Tensor> {
        let d = self.prob(pos, true)?;
        let tc = (d.log()? - (1.0 - &d)?.log()?)?.mean_all()?;
        Ok(if mode == TcMode::Detached { tc.detach() } else { tc })
    }

    pub fn vars(&self) -> Vec<candle_core::Var> {
        self.linear.vars()
    }
}

/// Positive pairs `[z, s̄]` of the same sample and negative pairs across the batch's two halves.
pub fn tc_pairs(z: &Tensor, salient: &Tensor) -> Result<(Tensor, Tensor)> {
    let half = z.dims()[0] / 2;
    let (z1, z2) = (z.narrow(0, 0, half)?, z.narrow(0, half, half)?);
    let (s1, s2) = (salient.narrow(0, 0, half)?, salient.narrow(0, half, half)?);
    let pair = |a: &Tensor, b: &Tensor| Tensor::cat(&[a, b], 1);
    let pos = Tensor::cat(&[pair(&z1, &s1)?, pair(&z2, &s2)?], 0)?;
    let neg = Tensor::cat(&[pair(&z1, &s2)?, pair(&z2, &s1)?], 0)?;
    Ok((pos, neg))
}
