//! The state-conditioned contrastive VAE (Abid & Zou) of algorithm §3, and the total-correlation discriminator,
//! with the forward and hand-written backward of step 2's loss (see `backprop.rs` for why not candle's graph).
//!
//! Names follow docs/algorithm.md §3: the *salient* latent `s̄` is encoded from target data `(s, a)` only; the
//! *irrelevant* latent `z` from target and background `(s, v)`. One decoder `f([s, z, s̄])` reconstructs
//! both, background with `s̄ = 0`. No cVAE layer has a bias.

use candle_core::Result;
use rand::Rng;
use rand_distr::StandardNormal;

use crate::nn::backprop::{LayerTrace, MlpTrace};
use crate::nn::grads::Grads;
use crate::nn::kernels::Act;
use crate::nn::nets::{rows_with_state, Linear, Mlp, OutputActivation, ParamInit};

/// log-std heads are clamped to this range.
pub const LOG_STD_RANGE: (f32, f32) = (-5.0, 2.0);
/// Discriminator outputs are clamped away from 0 and 1 before their logarithms (as the authors' code does).
pub const PROB_EPS: f32 = 1e-6;

/// `[s, a] → 512 → 512` (ReLU after both), then mean and log-std heads.
pub struct Encoder {
    pub l0: Linear,
    pub l1: Linear,
    pub mean: Linear,
    pub log_std: Linear,
}

/// One encoder's forward over a batch: the reparameterised sample `μ + exp(log σ)·ε`, with what its backward
/// needs.
pub struct Encoded {
    x: Vec<f32>,
    h0: LayerTrace,
    h1: LayerTrace,
    mean: LayerTrace,
    log_std_raw: LayerTrace,
    /// The log-std head's output clamped to [`LOG_STD_RANGE`].
    pub log_std: Vec<f32>,
    noise: Vec<f32>,
    pub sample: Vec<f32>,
    pub rows: usize,
    pub latent: usize,
}

impl Encoded {
    pub fn mean(&self) -> &[f32] {
        &self.mean.y
    }
}

/// The gradients reaching an encoder's mean and (clamped) log-std, filled by the loss terms.
pub struct LatentGrads {
    pub mean: Vec<f32>,
    pub log_std: Vec<f32>,
}

impl LatentGrads {
    fn zeros(e: &Encoded) -> LatentGrads {
        LatentGrads { mean: vec![0.0; e.sample.len()], log_std: vec![0.0; e.sample.len()] }
    }

    /// Adds the gradient of the sample, through `μ + exp(log σ)·ε`, for rows `start..` of `d_sample`'s length.
    fn add_sample(&mut self, e: &Encoded, start: usize, d_sample: &[f32]) {
        let off = start * e.latent;
        for (i, &g) in d_sample.iter().enumerate() {
            let j = off + i;
            self.mean[j] += g;
            self.log_std[j] += g * e.log_std[j].exp() * e.noise[j];
        }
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

    /// Encodes `rows` rows of `x = [s, a]`; `noise` is standard normal, one value per latent value.
    pub fn encode(&self, x: Vec<f32>, rows: usize, noise: Vec<f32>) -> Result<Encoded> {
        let h0 = self.l0.forward_traced(&x, rows, Act::Relu)?;
        let h1 = self.l1.forward_traced(&h0.y, rows, Act::Relu)?;
        let mean = self.mean.forward_traced(&h1.y, rows, Act::Identity)?;
        let log_std_raw = self.log_std.forward_traced(&h1.y, rows, Act::Identity)?;
        let log_std: Vec<f32> = log_std_raw.y.iter().map(|v| v.clamp(LOG_STD_RANGE.0, LOG_STD_RANGE.1)).collect();
        if noise.len() != log_std.len() {
            candle_core::bail!("encoder: {} noise values for {} latent values", noise.len(), log_std.len());
        }
        let sample = mean.y.iter().zip(&log_std).zip(&noise).map(|((m, ls), e)| m + ls.exp() * e).collect();
        Ok(Encoded { x, h0, h1, mean, log_std_raw, log_std, noise, sample, rows, latent: self.mean.outputs() })
    }

    /// The backward of [`Encoder::encode`] from the gradients of its mean and clamped log-std.
    pub fn backward(&self, e: &Encoded, d: LatentGrads, grads: &mut Grads) -> Result<()> {
        let LatentGrads { mean: d_mean, log_std: mut d_log_std } = d;
        // The clamp passes the gradient only inside its range.
        for (g, raw) in d_log_std.iter_mut().zip(&e.log_std_raw.y) {
            if !(LOG_STD_RANGE.0 < *raw && *raw < LOG_STD_RANGE.1) {
                *g = 0.0;
            }
        }
        let mut dh = self.mean.backward_traced(&e.h1.y, &e.mean, d_mean, Some(grads), true)?.expect("asked for");
        let dh_log_std = self.log_std.backward_traced(&e.h1.y, &e.log_std_raw, d_log_std, Some(grads), true)?.expect("asked for");
        dh.iter_mut().zip(&dh_log_std).for_each(|(a, b)| *a += b);
        let dh0 = self.l1.backward_traced(&e.h0.y, &e.h1, dh, Some(grads), true)?.expect("asked for");
        self.l0.backward_traced(&e.x, &e.h0, dh0, Some(grads), false)?;
        Ok(())
    }

    pub fn vars(&self) -> Vec<candle_core::Var> {
        [&self.l0, &self.l1, &self.mean, &self.log_std].into_iter().flat_map(Linear::vars).collect()
    }
}

/// One KL term of step 2: its value, and what the loss charges for it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kl {
    /// `KL(N(μ, σ²) ‖ N(0, 1))` summed over latent dimensions and averaged over rows.
    pub value: f32,
    /// `Σ_j max(KL_j, λ)` with `KL_j` dimension `j`'s batch mean and `λ` the free-bits floor: the value itself
    /// when `λ = 0` (the spec).
    pub charged: f32,
}

/// The KL term of `len` rows from `start`, with a per-dimension floor of `free_bits` nats ("free bits",
/// Kingma et al. 2016): a dimension whose batch-mean KL is below the floor is charged the floor and gets no
/// gradient, so the encoder may keep that much information per dimension at no cost. Adds `scale` times the
/// charged term's gradient into `d`.
pub fn kl_to_standard_normal(e: &Encoded, start: usize, len: usize, scale: f32, free_bits: f32, d: &mut LatentGrads) -> Kl {
    let (latent, rows) = (e.latent, len.max(1));
    let range = start * latent..(start + len) * latent;
    let term = |j: usize| {
        let (m, ls) = (e.mean.y[j], e.log_std[j]);
        0.5 * ((2.0 * ls).exp() + m * m - 1.0 - 2.0 * ls)
    };
    let total: f64 = range.clone().map(|j| term(j) as f64).sum::<f64>() / rows as f64;
    let mut charged = total;
    // Which dimensions pass their gradient: all of them without a floor.
    let mut open = vec![true; latent];
    if free_bits > 0.0 {
        let mut per_dim = vec![0.0f64; latent];
        for j in range.clone() {
            per_dim[j % latent] += term(j) as f64 / rows as f64;
        }
        charged = per_dim.iter().map(|&k| k.max(free_bits as f64)).sum();
        for (open, &k) in open.iter_mut().zip(&per_dim) {
            *open = k > free_bits as f64;
        }
    }
    let per_row = scale / rows as f32;
    for j in range {
        if open[j % latent] {
            let (m, ls) = (e.mean.y[j], e.log_std[j]);
            d.mean[j] += per_row * m;
            d.log_std[j] += per_row * ((2.0 * ls).exp() - 1.0);
        }
    }
    Kl { value: total as f32, charged: charged as f32 }
}

pub struct ContrastiveVae {
    pub salient: Encoder,
    pub irrelevant: Encoder,
    pub decoder: Mlp,
    pub latent: usize,
}

/// Step 2's data: target rows `(s, a)`, background rows `(s_b, v)`, and the standard normal noise of the
/// salient latent, then of the irrelevant latent's target and background rows.
pub struct CvaeBatch<'a> {
    pub s: &'a [f32],
    pub a: &'a [f32],
    pub s_b: &'a [f32],
    pub v: &'a [f32],
    pub noise: [Vec<f32>; 3],
}

/// The cVAE's forward over a batch, with the gradients its loss terms have put on the latents so far.
pub struct CvaeForward {
    pub salient: Encoded,
    /// Target rows first, then background rows.
    pub irrelevant: Encoded,
    recon: MlpTrace,
    d_salient: LatentGrads,
    d_irrelevant: LatentGrads,
    d_recon: Vec<f32>,
    /// Target rows `n`, background rows `nb`.
    pub n: usize,
    pub nb: usize,
}

/// The values of step 2's loss terms.
#[derive(Debug, Clone, Copy)]
pub struct CvaeLosses {
    pub total: f32,
    pub recon_target: f32,
    pub recon_background: f32,
    pub kl_salient: f32,
    pub kl_irrelevant_target: f32,
    pub kl_irrelevant_background: f32,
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

    /// The state's and the action's sizes.
    fn dims(&self) -> (usize, usize) {
        let act = self.decoder.layers.last().expect("layers").outputs();
        (self.salient.l0.inputs() - act, act)
    }

    /// Encodes the target rows with both encoders and the background rows with the irrelevant one (one pass
    /// over target and background rows together), then decodes every row, background ones with `s̄ = 0`.
    pub fn forward(&self, b: CvaeBatch) -> Result<CvaeForward> {
        let (obs, act) = self.dims();
        let (n, nb) = (b.a.len() / act, b.v.len() / act);
        let [noise_s, noise_t, noise_b] = b.noise;
        let target = rows_with_state(b.s, obs, 1, &[(b.a, act)]);
        let mut both = target.clone();
        both.extend(rows_with_state(b.s_b, obs, 1, &[(b.v, act)]));
        let (salient, irrelevant) = side_by_side(
            || self.salient.encode(target, n, noise_s),
            || self.irrelevant.encode(both, n + nb, [noise_t, noise_b].concat()),
        );
        let (salient, irrelevant) = (salient?, irrelevant?);
        let mut s_all = b.s.to_vec();
        s_all.extend_from_slice(b.s_b);
        let mut salient_all = salient.sample.clone();
        salient_all.resize((n + nb) * self.latent, 0.0);
        let x = rows_with_state(&s_all, obs, 1, &[(&irrelevant.sample, self.latent), (&salient_all, self.latent)]);
        let recon = self.decoder.forward_traced(x, n + nb)?;
        Ok(CvaeForward {
            d_salient: LatentGrads::zeros(&salient),
            d_irrelevant: LatentGrads::zeros(&irrelevant),
            d_recon: Vec::new(),
            salient,
            irrelevant,
            recon,
            n,
            nb,
        })
    }

    /// For each `(s, a)` row, `‖f(s, μ_z, μ_s̄) − a‖² + β·(KL_s̄ + KL_z)`: step 2's target terms at the
    /// encoders' means, a deterministic negative ELBO of the action given the state. No gradient.
    pub fn neg_elbo(&self, s: &[f32], a: &[f32], beta: f32) -> Result<Vec<f32>> {
        let (obs, act) = self.dims();
        let (n, l) = (a.len() / act, self.latent);
        let x = rows_with_state(s, obs, 1, &[(a, act)]);
        let (salient, irrelevant) = (self.salient.encode(x.clone(), n, vec![0.0; n * l])?, self.irrelevant.encode(x, n, vec![0.0; n * l])?);
        let rest: Vec<f32> = (0..n).flat_map(|r| irrelevant.mean()[r * l..(r + 1) * l].iter().chain(&salient.mean()[r * l..(r + 1) * l]).copied().collect::<Vec<_>>()).collect();
        let recon = self.decoder.on_state_rows(s, obs, 1, &rest, 2 * l)?;
        let kl = |e: &Encoded, r: usize| -> f32 {
            (r * l..(r + 1) * l).map(|j| 0.5 * (e.mean()[j].powi(2) + (2.0 * e.log_std[j]).exp() - 1.0) - e.log_std[j]).sum()
        };
        Ok((0..n)
            .map(|r| {
                let squared: f32 = (0..act).map(|j| (recon[r * act + j] - a[r * act + j]).powi(2)).sum();
                squared + beta * (kl(&salient, r) + kl(&irrelevant, r))
            })
            .collect())
    }

    /// The backward of the loss terms added to `f`, into every cVAE parameter's gradient.
    pub fn backward(&self, f: CvaeForward) -> Result<Grads> {
        let mut grads = Grads::new();
        let (l, obs) = (self.latent, self.dims().0);
        let CvaeForward { salient, irrelevant, recon, mut d_salient, mut d_irrelevant, d_recon, n, nb } = f;
        let dx = self.decoder.backward_traced(&recon, d_recon, Some(&mut grads), true)?.expect("asked for");
        let width = obs + 2 * l;
        let column = |rows: usize, from: usize| -> Vec<f32> { (0..rows).flat_map(|r| dx[r * width + from..r * width + from + l].iter().copied()).collect() };
        d_irrelevant.add_sample(&irrelevant, 0, &column(n + nb, obs));
        d_salient.add_sample(&salient, 0, &column(n, obs + l));
        let (a, b) = side_by_side(
            || {
                let mut g = Grads::new();
                self.salient.backward(&salient, d_salient, &mut g).map(|_| g)
            },
            || {
                let mut g = Grads::new();
                self.irrelevant.backward(&irrelevant, d_irrelevant, &mut g).map(|_| g)
            },
        );
        grads.merge(a?);
        grads.merge(b?);
        Ok(grads)
    }

    pub fn vars(&self) -> Vec<candle_core::Var> {
        let mut v = self.salient.vars();
        v.extend(self.irrelevant.vars());
        v.extend(self.decoder.vars());
        v
    }
}

impl CvaeForward {
    /// `rec_t + rec_b + β·(KL_s + KL_z,t + KL_z,b)`, each reconstruction the squared error summed over action
    /// dimensions and averaged over rows (`mse · D`), each KL term as charged with a per-dimension floor of
    /// `free_bits` nats (0: the spec); keeps their gradients for the backward.
    pub fn loss(&mut self, a: &[f32], v: &[f32], beta: f32, free_bits: f32) -> CvaeLosses {
        let (n, nb) = (self.n, self.nb);
        let recon = self.recon.output();
        let d = recon.len() / (n + nb).max(1);
        let mut d_recon = vec![0.0f32; recon.len()];
        let mut squared = |start: usize, rows: usize, want: &[f32]| -> f32 {
            let mut total = 0.0f64;
            let scale = 2.0 / rows.max(1) as f32;
            for (j, &w) in want.iter().enumerate() {
                let diff = recon[start * d + j] - w;
                total += (diff * diff) as f64;
                d_recon[start * d + j] = scale * diff;
            }
            (total / rows.max(1) as f64) as f32
        };
        let recon_target = squared(0, n, a);
        let recon_background = squared(n, nb, v);
        self.d_recon = d_recon;
        let kl_salient = kl_to_standard_normal(&self.salient, 0, n, beta, free_bits, &mut self.d_salient);
        let kl_irrelevant_target = kl_to_standard_normal(&self.irrelevant, 0, n, beta, free_bits, &mut self.d_irrelevant);
        let kl_irrelevant_background = kl_to_standard_normal(&self.irrelevant, n, nb, beta, free_bits, &mut self.d_irrelevant);
        let total = recon_target + recon_background + beta * (kl_salient.charged + kl_irrelevant_target.charged + kl_irrelevant_background.charged);
        CvaeLosses {
            total,
            recon_target,
            recon_background,
            kl_salient: kl_salient.value,
            kl_irrelevant_target: kl_irrelevant_target.value,
            kl_irrelevant_background: kl_irrelevant_background.value,
        }
    }

    /// Positive pairs `[z, s̄]` of the same target row and negative pairs across the batch's two halves
    /// (`2·⌊n/2⌋` rows each).
    pub fn tc_pairs(&self) -> (Vec<f32>, Vec<f32>) {
        let (l, half) = (self.salient.latent, self.n / 2);
        let (z, s) = (&self.irrelevant.sample, &self.salient.sample);
        let pair = |zi: usize, si: usize, out: &mut Vec<f32>| {
            out.extend_from_slice(&z[zi * l..(zi + 1) * l]);
            out.extend_from_slice(&s[si * l..(si + 1) * l]);
        };
        let (mut pos, mut neg) = (Vec::with_capacity(2 * half * 2 * l), Vec::with_capacity(2 * half * 2 * l));
        for i in 0..2 * half {
            pair(i, i, &mut pos);
            pair(i, if i < half { i + half } else { i - half }, &mut neg);
        }
        (pos, neg)
    }

    /// Adds the gradient of a term with respect to the positive pairs ([`CvaeForward::tc_pairs`]) to the
    /// target rows' latents.
    pub fn add_pair_grad(&mut self, d_pos: &[f32]) {
        let l = self.salient.latent;
        let rows = d_pos.len() / (2 * l);
        let (dz, ds): (Vec<f32>, Vec<f32>) = (
            (0..rows).flat_map(|r| d_pos[2 * r * l..(2 * r + 1) * l].iter().copied()).collect(),
            (0..rows).flat_map(|r| d_pos[(2 * r + 1) * l..(2 * r + 2) * l].iter().copied()).collect(),
        );
        self.d_irrelevant.add_sample(&self.irrelevant, 0, &dz);
        self.d_salient.add_sample(&self.salient, 0, &ds);
    }
}

/// `a` and `b` on two threads when the pool has them, else one after the other (each computes the same
/// either way).
fn side_by_side<A: Send, B: Send>(a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B + Send) -> (A, B) {
    if crate::nn::matmul::threads() > 1 {
        rayon::join(a, b)
    } else {
        (a(), b())
    }
}

/// Standard normal samples, row-major.
pub fn normal(rng: &mut impl Rng, len: usize) -> Vec<f32> {
    (0..len).map(|_| rng.sample::<f32, _>(StandardNormal)).collect()
}

/// The discriminator's loss on a batch of pairs, its accuracy there, and its gradients.
pub struct DiscriminatorLoss {
    pub loss: f32,
    pub accuracy: f32,
    pub grads: Grads,
}

/// `σ(net([z, s̄]))` over `[z, s̄]` pairs: tells a sample's own pair from a pair mixed across samples. `net`
/// is the spec's `Linear(4D → 1)` or, as an extension, a small ReLU MLP: no linear function of a pair can
/// tell joint pairs from swapped ones (they have the same marginals, hence the same mean), a non-linear one
/// can (FactorVAE's total-correlation discriminator is an MLP).
pub struct Discriminator {
    pub net: Mlp,
}

impl Discriminator {
    /// The spec's linear discriminator (parameters `discriminator.weight`, `discriminator.bias`).
    pub fn new<R: Rng>(init: &mut ParamInit<'_, R>, latent: usize) -> Result<Self> {
        let linear = Linear::new(init, "discriminator", 2 * latent, 1, true)?;
        Ok(Discriminator { net: Mlp { layers: vec![linear], output: OutputActivation::Identity } })
    }

    /// An MLP discriminator `4D → hidden… → 1` with ReLU between layers (`discriminator.l0`, …).
    pub fn mlp<R: Rng>(init: &mut ParamInit<'_, R>, latent: usize, hidden: &[usize]) -> Result<Self> {
        let sizes: Vec<usize> = std::iter::once(2 * latent).chain(hidden.iter().copied()).chain([1]).collect();
        Ok(Discriminator { net: Mlp::new(init, "discriminator", &sizes, true, OutputActivation::Identity)? })
    }

    /// The forward of `pairs`, kept for the backward, and per row `σ`, `σ` clamped to `[PROB_EPS, 1 - PROB_EPS]`
    /// and whether it was inside (the clamp passes no gradient).
    fn forward(&self, pairs: &[f32]) -> Result<(MlpTrace, Vec<(f32, f32, bool)>)> {
        let rows = pairs.len() / self.net.layers[0].inputs();
        let trace = self.net.forward_traced(pairs.to_vec(), rows)?;
        let probs = trace
            .output()
            .iter()
            .map(|l| {
                let s = 1.0 / (1.0 + (-l).exp());
                (s, s.clamp(PROB_EPS, 1.0 - PROB_EPS), PROB_EPS < s && s < 1.0 - PROB_EPS)
            })
            .collect();
        Ok((trace, probs))
    }

    /// `-mean log D(pos) - mean log(1 - D(neg))` on constant pairs, its gradients (the discriminator's only),
    /// and the share of pairs it classifies right. Computed before the update these pairs train it on, they
    /// measure it on pairs it has not seen.
    pub fn loss(&self, pos: &[f32], neg: &[f32]) -> Result<DiscriminatorLoss> {
        let mut grads = Grads::new();
        let (mut total, mut right, mut pairs_seen) = (0.0f32, 0usize, 0usize);
        for (pairs, positive) in [(pos, true), (neg, false)] {
            let (trace, probs) = self.forward(pairs)?;
            let rows = probs.len().max(1) as f32;
            let sum: f64 = probs.iter().map(|&(_, p, _)| if positive { p.ln() } else { (1.0 - p).ln() } as f64).sum();
            right += probs.iter().filter(|&&(s, _, _)| (s > 0.5) == positive).count();
            pairs_seen += probs.len();
            // d(-log σ)/dl = -(1 - σ), d(-log(1 - σ))/dl = σ.
            let d = probs.iter().map(|&(s, _, inside)| if !inside { 0.0 } else if positive { -(1.0 - s) / rows } else { s / rows }).collect();
            total -= (sum / rows as f64) as f32;
            self.net.backward_traced(&trace, d, Some(&mut grads), false)?;
        }
        Ok(DiscriminatorLoss { loss: total, accuracy: right as f32 / pairs_seen.max(1) as f32, grads })
    }

    /// `TC = mean log(D(pos) / (1 - D(pos)))` through the frozen weights, and its gradient with respect to the
    /// pairs.
    pub fn total_correlation(&self, pos: &[f32]) -> Result<(f32, Vec<f32>)> {
        let (trace, probs) = self.forward(pos)?;
        let rows = probs.len().max(1) as f32;
        let sum: f64 = probs.iter().map(|&(_, p, _)| (p.ln() - (1.0 - p).ln()) as f64).sum();
        // log σ - log(1 - σ) is the logit itself: its gradient is 1.
        let d = probs.iter().map(|&(_, _, inside)| if inside { 1.0 / rows } else { 0.0 }).collect();
        let d_pos = self.net.backward_traced(&trace, d, None, true)?.expect("asked for");
        Ok(((sum / rows as f64) as f32, d_pos))
    }

    pub fn vars(&self) -> Vec<candle_core::Var> {
        self.net.vars()
    }

    /// The probability it gives each pair (`pairs.len() / 4D` rows) that it is a sample's own.
    pub fn probabilities(&self, pairs: &[f32]) -> Result<Vec<f32>> {
        Ok(self.forward(pairs)?.1.into_iter().map(|(s, _, _)| s).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::matmul::Precision;
    use candle_core::{Device, Tensor};
    use candle_nn::VarMap;
    use rand::SeedableRng;

    /// Step 2's loss written with candle's ops and differentiated by its autograd: the reference the
    /// hand-written backward must match.
    fn reference(cvae: &ContrastiveVae, disc: &Discriminator, b: &CvaeBatch, beta: f64, free_bits: f64, tc: bool) -> (f32, candle_core::backprop::GradStore) {
        let dev = Device::Cpu;
        let act = cvae.decoder.layers.last().unwrap().outputs();
        let (n, nb, l) = (b.a.len() / act, b.v.len() / act, cvae.latent);
        let t = |v: &[f32], rows: usize| Tensor::from_slice(v, (rows, v.len() / rows.max(1)), &dev).unwrap();
        let (s, a, s_b, v) = (t(b.s, n), t(b.a, n), t(b.s_b, nb), t(b.v, nb));
        let encode = |e: &Encoder, x: &Tensor, noise: &Tensor| {
            let h = e.l1.apply(&e.l0.apply(x, Act::Relu, false).unwrap(), Act::Relu, false).unwrap();
            let mean = e.mean.forward(&h).unwrap();
            let log_std = e.log_std.forward(&h).unwrap().clamp(LOG_STD_RANGE.0, LOG_STD_RANGE.1).unwrap();
            let sample = (&mean + (log_std.exp().unwrap() * noise).unwrap()).unwrap();
            (sample, mean, log_std)
        };
        // Per dimension: the batch mean of its KL, floored at the free bits.
        let kl = |mean: &Tensor, log_std: &Tensor| {
            let two = (log_std * 2.0).unwrap();
            let per_dim = (((((two.exp().unwrap() + mean.sqr().unwrap()).unwrap() - 1.0).unwrap() - two).unwrap() * 0.5).unwrap().mean(0)).unwrap();
            per_dim.maximum(free_bits).unwrap().sum_all().unwrap()
        };
        let target = Tensor::cat(&[&s, &a], 1).unwrap();
        let (sal, sal_m, sal_ls) = encode(&cvae.salient, &target, &t(&b.noise[0], n));
        let both = Tensor::cat(&[&target, &Tensor::cat(&[&s_b, &v], 1).unwrap()], 0).unwrap();
        let (z, z_m, z_ls) = encode(&cvae.irrelevant, &both, &t(&[b.noise[1].clone(), b.noise[2].clone()].concat(), n + nb));
        let s_all = Tensor::cat(&[&s, &s_b], 0).unwrap();
        let sal_all = Tensor::cat(&[&sal, &Tensor::zeros((nb, l), candle_core::DType::F32, &dev).unwrap()], 0).unwrap();
        let recon = cvae.decoder.forward(&Tensor::cat(&[&s_all, &z, &sal_all], 1).unwrap()).unwrap();
        let d = act as f64;
        let rec_t = (candle_nn::loss::mse(&recon.narrow(0, 0, n).unwrap(), &a).unwrap() * d).unwrap();
        let rec_b = (candle_nn::loss::mse(&recon.narrow(0, n, nb).unwrap(), &v).unwrap() * d).unwrap();
        let kls = (kl(&sal_m, &sal_ls) + kl(&z_m.narrow(0, 0, n).unwrap(), &z_ls.narrow(0, 0, n).unwrap())).unwrap();
        let kls = (kls + kl(&z_m.narrow(0, n, nb).unwrap(), &z_ls.narrow(0, n, nb).unwrap())).unwrap();
        let mut total = ((rec_t + rec_b).unwrap() + (kls * beta).unwrap()).unwrap();
        if tc {
            let half = n / 2;
            let zt = z.narrow(0, 0, n).unwrap();
            let pos = Tensor::cat(&[&zt.narrow(0, 0, 2 * half).unwrap(), &sal.narrow(0, 0, 2 * half).unwrap()], 1).unwrap();
            let logit = disc.net.forward_frozen(&pos).unwrap();
            let p = candle_nn::ops::sigmoid(&logit).unwrap().clamp(PROB_EPS, 1.0 - PROB_EPS).unwrap();
            let tc = (p.log().unwrap() - (1.0 - &p).unwrap().log().unwrap()).unwrap().mean_all().unwrap();
            total = (total + tc).unwrap();
        }
        let value = total.to_scalar::<f32>().unwrap();
        (value, total.backward().unwrap())
    }

    fn close(got: &[f32], want: &Tensor, what: &str) {
        crate::test_support::assert_matches_reference(got, want, 2e-4, 1e-4, what);
    }

    /// The hand-written backward of step 2 (reconstructions, KL terms, TC through the frozen discriminator)
    /// against candle's autograd of the same loss, for every cVAE parameter, in f32; and the discriminator's
    /// own loss and gradients against candle's.
    #[test]
    fn the_cvae_backward_matches_candle_autograd() {
        let (obs, act, hidden, latent, n, nb) = (5, 3, 24, 6, 10, 20);
        let map = VarMap::new();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut init = ParamInit { map: &map, rng: &mut rng, device: &Device::Cpu, precision: Precision::F32 };
        let cvae = ContrastiveVae::new(&mut init, obs, act, hidden, latent).unwrap();
        let linear = Discriminator::new(&mut init, latent).unwrap();
        let mlp = Discriminator::mlp(&mut init, latent, &[16, 12]).unwrap();
        for disc in [&linear, &mlp] {
            check_cvae_and_discriminator(&cvae, disc, &mut rng, obs, act, latent, n, nb);
        }
    }

    fn check_cvae_and_discriminator(cvae: &ContrastiveVae, disc: &Discriminator, rng: &mut rand_chacha::ChaCha8Rng, obs: usize, act: usize, latent: usize, n: usize, nb: usize) {
        let layers = disc.net.layers.len();
        let uniform = |rng: &mut rand_chacha::ChaCha8Rng, len: usize| -> Vec<f32> { (0..len).map(|_| rng.random_range(-1.0..1.0)).collect() };
        let (s, a, s_b, v) = (uniform(rng, n * obs), uniform(rng, n * act), uniform(rng, nb * obs), uniform(rng, nb * act));
        // The third case floors the KL terms at the salient latent's median dimension, so that some dimensions
        // pass their gradient and some do not.
        for (beta, floored, tc) in [(5.0f32, false, true), (0.5, false, false), (2.0, true, true)] {
            let noise = [normal(rng, n * latent), normal(rng, n * latent), normal(rng, nb * latent)];
            let batch = || CvaeBatch { s: &s, a: &a, s_b: &s_b, v: &v, noise: noise.clone() };
            let mut f = cvae.forward(batch()).unwrap();
            let free_bits = if floored {
                let e = &f.salient;
                let mut per_dim: Vec<f32> = (0..latent)
                    .map(|j| (0..n).map(|i| { let (m, ls) = (e.mean()[i * latent + j], e.log_std[i * latent + j]); 0.5 * ((2.0 * ls).exp() + m * m - 1.0 - 2.0 * ls) }).sum::<f32>() / n as f32)
                    .collect();
                per_dim.sort_by(f32::total_cmp);
                let floor = 0.5 * (per_dim[latent / 2 - 1] + per_dim[latent / 2]);
                assert!(per_dim[0] < floor && floor < per_dim[latent - 1], "{per_dim:?}");
                floor
            } else {
                0.0
            };
            let (want, reference) = reference(cvae, disc, &batch(), beta as f64, free_bits as f64, tc);
            let mut total = f.loss(&a, &v, beta, free_bits).total;
            if tc {
                let (pos, _) = f.tc_pairs();
                let (value, d_pos) = disc.total_correlation(&pos).unwrap();
                f.add_pair_grad(&d_pos);
                total += value;
            }
            assert!((total - want).abs() <= 1e-4 * want.abs().max(1.0), "loss {total} vs {want}");
            let grads = cvae.backward(f).unwrap();
            for (i, var) in cvae.vars().iter().enumerate() {
                close(grads.get(var).unwrap(), reference.get(var.as_tensor()).unwrap(), &format!("{layers}-layer discriminator, β {beta}, free bits {free_bits}, tc {tc}: cVAE parameter {i}"));
            }
            assert!(disc.vars().iter().all(|v| grads.get(v).is_none() && reference.get(v.as_tensor()).is_none()), "frozen discriminator");
        }

        let (pos, neg) = (uniform(rng, 8 * 2 * latent), uniform(rng, 8 * 2 * latent));
        let DiscriminatorLoss { loss: value, accuracy, grads } = disc.loss(&pos, &neg).unwrap();
        let right = disc.probabilities(&pos).unwrap().iter().filter(|&&p| p > 0.5).count() + disc.probabilities(&neg).unwrap().iter().filter(|&&p| p < 0.5).count();
        assert_eq!(accuracy, right as f32 / 16.0);
        let t = |v: &[f32]| Tensor::from_slice(v, (8, 2 * latent), &Device::Cpu).unwrap();
        let prob = |x: &Tensor| candle_nn::ops::sigmoid(&disc.net.forward(x).unwrap()).unwrap().clamp(PROB_EPS, 1.0 - PROB_EPS).unwrap();
        let want = (prob(&t(&pos)).log().unwrap().mean_all().unwrap().neg().unwrap() - (1.0 - prob(&t(&neg))).unwrap().log().unwrap().mean_all().unwrap()).unwrap();
        assert!((value - want.to_scalar::<f32>().unwrap()).abs() < 1e-5);
        let reference = want.backward().unwrap();
        for var in disc.vars() {
            close(grads.get(&var).unwrap(), reference.get(var.as_tensor()).unwrap(), &format!("{layers}-layer discriminator"));
        }
    }

    /// Pairs whose halves are equal (`s̄ = z`) against the same halves mixed across samples: the same marginals,
    /// so the same mean. After the same training, the linear discriminator stays at chance (loss 2 ln 2) on
    /// held-out pairs; the MLP tells them apart.
    #[test]
    fn an_mlp_discriminator_separates_dependent_pairs_that_a_linear_one_cannot() {
        let latent = 2;
        let map = VarMap::new();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut init = ParamInit { map: &map, rng: &mut rng, device: &Device::Cpu, precision: Precision::F32 };
        let linear = Discriminator::new(&mut init, latent).unwrap();
        let mlp = Discriminator::mlp(&mut init, latent, &[32, 32]).unwrap();
        let pairs = |rng: &mut rand_chacha::ChaCha8Rng, n: usize| -> (Vec<f32>, Vec<f32>) {
            let z = normal(rng, n * latent);
            let other = normal(rng, n * latent);
            let pos: Vec<f32> = (0..n).flat_map(|i| [&z[i * latent..(i + 1) * latent], &z[i * latent..(i + 1) * latent]].concat()).collect();
            let neg: Vec<f32> = (0..n).flat_map(|i| [&z[i * latent..(i + 1) * latent], &other[i * latent..(i + 1) * latent]].concat()).collect();
            (pos, neg)
        };
        let mut results = Vec::new();
        for disc in [&linear, &mlp] {
            let mut opt = crate::nn::nets::Adam::new(disc.vars(), 1e-3).unwrap();
            for _ in 0..1500 {
                let (pos, neg) = pairs(&mut rng, 128);
                opt.step_grads(&disc.loss(&pos, &neg).unwrap().grads).unwrap();
            }
            let (pos, neg) = pairs(&mut rng, 2000);
            let held_out = disc.loss(&pos, &neg).unwrap();
            results.push((held_out.loss, held_out.accuracy));
        }
        let chance = 2.0 * std::f32::consts::LN_2;
        let ((linear_loss, linear_acc), (mlp_loss, mlp_acc)) = (results[0], results[1]);
        assert!((linear_loss - chance).abs() < 0.05 && (linear_acc - 0.5).abs() < 0.05, "linear: loss {linear_loss}, accuracy {linear_acc}");
        assert!(mlp_loss < 0.6 * chance && mlp_acc > 0.85, "mlp: loss {mlp_loss}, accuracy {mlp_acc}");
    }
}
