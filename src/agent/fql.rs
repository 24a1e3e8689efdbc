//! Frictional Q-learning (algorithm §3–§5): BCQ's batch-constrained acting over a contrastive VAE whose background
//! data are the orthonormal counterparts of buffer actions.

use candle_core::Result;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::config::{Background, CommonConfig, DiscriminatorKind, FqlConfig, TcMode};
use super::losses::{actor_ascent, perturb, regress, Perturbation};
use super::cvae::{normal, ContrastiveVae, CvaeBatch, CvaeForward, Discriminator};
use crate::nn::nets::{argmax, argmin, copy_into, rows_with_state, soft_update, Adam, Mlp, OutputActivation, TwinCritic};
use crate::nn::matmul::with_threads_awake;
use super::params::LearnerParams;
use super::profile::{Part, PartTimes};
use super::orthonormal;
use super::replay_buffer::{Batch, ReplayBuffer};
use super::learner::{ActOutput, Learner, Losses};

/// The spread of one state's candidates (`k × d`, row-major): the mean over action dimensions of their
/// standard deviation across the candidates. Near zero when the decoder ignores its latents (all candidates one
/// action), so that choosing the best of them chooses nothing.
pub fn candidate_spread(rows: &[f32], d: usize) -> f32 {
    let k = rows.len() / d;
    if k < 2 {
        return 0.0;
    }
    let per_dim = (0..d).map(|j| {
        let mean = (0..k).map(|i| rows[i * d + j] as f64).sum::<f64>() / k as f64;
        ((0..k).map(|i| (rows[i * d + j] as f64 - mean).powi(2)).sum::<f64>() / k as f64).sqrt()
    });
    (per_dim.sum::<f64>() / d as f64) as f32
}

/// Candidate spreads and argmax choices summed over several states, reported as means.
#[derive(Debug, Default)]
struct SpreadSum {
    spread: f64,
    /// States whose best candidate was not the first.
    moved: u64,
    /// The best candidate's value above the candidates' mean: what choosing gains over taking any one.
    gain: f64,
    states: u64,
}

impl SpreadSum {
    /// One state's candidates (`k × d`) and their values.
    fn add(&mut self, candidates: &[f32], d: usize, q: &[f32], best: usize) {
        self.spread += candidate_spread(candidates, d) as f64;
        self.moved += u64::from(best != 0);
        self.gain += (q[best] - q.iter().sum::<f32>() / q.len() as f32) as f64;
        self.states += 1;
    }

    /// The mean spread, the share of states whose best was not candidate 0, and the mean gain of the
    /// choice, under `<prefix>_spread`, `_argmax_moved` and `_q_gain`.
    fn report(&self, [spread, moved, gain]: [&'static str; 3], losses: &mut Losses) {
        if self.states == 0 {
            return;
        }
        let n = self.states as f64;
        losses.push((spread, (self.spread / n) as f32));
        losses.push((moved, (self.moved as f64 / n) as f32));
        losses.push((gain, (self.gain / n) as f32));
    }
}

pub struct Fql {
    pub cfg: FqlConfig,
    pub common: CommonConfig,
    obs_dim: usize,
    act_dim: usize,
    p: LearnerParams,
    pub critic: TwinCritic,
    critic_target: TwinCritic,
    pub actor: Mlp,
    actor_target: Mlp,
    pub cvae: ContrastiveVae,
    pub discriminator: Discriminator,
    opt_critic: Adam,
    opt_actor: Adam,
    opt_cvae: Adam,
    opt_discriminator: Adam,
    batch: Batch,
    /// The exploring acts' candidate spread since the last training step (reported with its losses).
    acting: SpreadSum,
    /// When set, each part of acting and training adds its wall time here.
    pub profile: Option<PartTimes>,
}

impl Fql {
    pub fn new(common: CommonConfig, cfg: FqlConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Fql> {
        if act_dim < 2 && cfg.background != Background::Zero {
            candle_core::bail!("FQL's orthonormal background needs at least two action dimensions");
        }
        let (p, mut init_rng) = LearnerParams::new(seed, common.precision)?;
        let latent = cfg.latent_per_action_dim * act_dim;
        let mut init = p.init(&mut init_rng);
        let sa = obs_dim + act_dim;
        let critic = TwinCritic::new(&mut init, "critic", sa, &[cfg.hidden, cfg.hidden])?;
        let critic_target = TwinCritic::new(&mut init, "critic_target", sa, &[cfg.hidden, cfg.hidden])?;
        let actor_sizes = [sa, cfg.hidden, cfg.hidden, act_dim];
        let actor = Mlp::new(&mut init, "actor", &actor_sizes, true, OutputActivation::Tanh)?;
        let actor_target = Mlp::new(&mut init, "actor_target", &actor_sizes, true, OutputActivation::Tanh)?;
        let cvae = ContrastiveVae::new(&mut init, obs_dim, act_dim, cfg.cvae_hidden, latent)?;
        let discriminator = match cfg.discriminator {
            DiscriminatorKind::Linear => Discriminator::new(&mut init, latent)?,
            DiscriminatorKind::Mlp => Discriminator::mlp(&mut init, latent, &cfg.discriminator_hidden)?,
        };
        copy_into(&critic_target.vars(), &critic.vars())?;
        copy_into(&actor_target.vars(), &actor.vars())?;
        Ok(Fql {
            opt_critic: Adam::new(critic.vars(), cfg.critic_lr)?,
            opt_actor: Adam::new(actor.vars(), cfg.actor_lr)?,
            opt_cvae: Adam::new(cvae.vars(), cfg.cvae_lr)?,
            opt_discriminator: Adam::new(discriminator.vars(), cfg.discriminator_lr)?,
            cfg,
            common,
            obs_dim,
            act_dim,
            p,
            critic,
            critic_target,
            actor,
            actor_target,
            cvae,
            discriminator,
            batch: Batch::default(),
            acting: SpreadSum::default(),
            profile: None,
        })
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn train_steps(&self) -> u64 {
        self.p.train_steps
    }

    /// Decoder samples `ã` for `k` rows per state (`states` is `n × S`): `z, s̄ ~ N(0, I)` clipped to
    /// `[-1, 1]`, all `z` drawn before all `s̄`. No gradient.
    fn decode_samples(&mut self, states: &[f32], k: usize) -> Result<Vec<f32>> {
        let rows = states.len() / self.obs_dim * k;
        let latent = self.cvae.latent;
        let draw = |rng: &mut ChaCha8Rng| -> Vec<f32> {
            (0..rows * latent).map(|_| rng.sample::<f32, _>(StandardNormal).clamp(-1.0, 1.0)).collect()
        };
        let z = draw(&mut self.p.rng);
        let salient = draw(&mut self.p.rng);
        // Each row's rest is `[z, s̄]`.
        let rest: Vec<f32> = z.chunks_exact(latent).zip(salient.chunks_exact(latent)).flat_map(|(z, s)| z.iter().chain(s).copied()).collect();
        let tilde = self.cvae.decoder.on_state_rows(states, self.obs_dim, k, &rest, 2 * latent)?;
        Ok(tilde)
    }

    /// `net([s, a])` for `k` consecutive rows of `actions` per state. No gradient.
    fn on_state_action(&self, net: &Mlp, states: &[f32], k: usize, actions: &[f32]) -> Result<Vec<f32>> {
        net.on_state_rows(states, self.obs_dim, k, actions, self.act_dim)
    }

    /// The decoder samples `ã` (`k` per state) and their refinements `μ(s, ã)` by `actor` (the actor or its
    /// target). No gradient.
    fn refined_samples(&mut self, states: &[f32], k: usize, target: bool) -> Result<(Vec<f32>, Vec<f32>)> {
        let tilde = self.decode_samples(states, k)?;
        let actor = if target { &self.actor_target } else { &self.actor };
        let out = self.on_state_action(actor, states, k, &tilde)?;
        let refined = match self.cfg.perturbation {
            0.0 => out,
            phi => perturb(&tilde, &out, phi as f32),
        };
        Ok((tilde, refined))
    }

    /// The `m` refined candidates for one state (`m × D`, row-major) with their `Q1` values (algorithm §4).
    pub fn candidates(&mut self, obs: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let (_, a) = self.refined_samples(obs, self.cfg.candidates, false)?;
        let q = self.on_state_action(&self.critic.q1, obs, self.cfg.candidates, &a)?;
        Ok((a, q))
    }

    /// Algorithm §4 after warm-up: the best of the refined candidates, with exploration noise when training.
    fn choose(&mut self, obs: &[f32], explore: bool) -> Result<ActOutput> {
        let (candidates, q) = self.candidates(obs)?;
        let best = argmax(&q);
        let d = self.act_dim;
        // Only training's own acting is reported: evaluations, serving and the unsure calibration act too, and
        // a checkpoint's calibration must not change what the next training step logs.
        if explore {
            self.acting.add(&candidates, d, &q, best);
        }
        let mut action = candidates[best * d..(best + 1) * d].to_vec();
        if explore {
            let sigma = self.common.exploration_noise as f32;
            for a in &mut action {
                *a = (*a + sigma * self.p.rng.sample::<f32, _>(StandardNormal)).clamp(-1.0, 1.0);
            }
        }
        Ok(ActOutput { action, q: q[best] })
    }

    /// Runs `f` as one part of the step, adding its wall time to the profile when one is kept.
    fn timed<T>(&mut self, part: Part, f: impl FnOnce(&mut Self) -> T) -> T {
        let start = self.profile.is_some().then(std::time::Instant::now);
        let out = f(self);
        if let (Some(profile), Some(t)) = (&mut self.profile, start) {
            profile.add(part, t.elapsed());
        }
        out
    }

    /// Step 1: background actions (and the states they pair with) for a batch.
    fn background_step(&self, batch: &Batch) -> Result<(Vec<f32>, Vec<f32>)> {
        let (n, sd, d) = (batch.n, self.obs_dim, self.act_dim);
        match self.cfg.background {
            Background::Zero => Ok((batch.obs.clone(), vec![0.0; n * d])),
            Background::Augmentation => {
                let basis = orthonormal::complements(&batch.action, d);
                Ok((rows_with_state(&batch.obs, sd, d - 1, &[]), basis))
            }
            Background::Critic => Ok((batch.obs.clone(), self.critic_chosen_background(&batch.obs, &batch.action)?)),
        }
    }

    /// For each `(obs, action)` row, the orthonormal counterpart of the action that `Q1` values least
    /// (`argmin_j Q1(s, v_j)`, current critic, no gradient): step 1's background in mode `critic`, and the
    /// paper's Figure 5 whatever the training mode.
    pub fn critic_chosen_background(&self, obs: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        let d = self.act_dim;
        let (n, k) = (actions.len() / d, d.saturating_sub(1));
        if k == 0 {
            return Ok(vec![0.0; n * d]);
        }
        let basis = orthonormal::complements(actions, d);
        let q = self.on_state_action(&self.critic.q1, obs, k, &basis)?;
        let mut chosen = Vec::with_capacity(n * d);
        for i in 0..n {
            let j = argmin(&q[i * k..(i + 1) * k]);
            chosen.extend_from_slice(&basis[(i * k + j) * d..(i * k + j + 1) * d]);
        }
        Ok(chosen)
    }

    /// The `[z, s̄]` pairs step 2 would show the discriminator for one batch from `buffer` (positive, then
    /// negative), with fresh noise; nothing is updated. For measuring discriminators on a run's own latents.
    pub fn latent_pairs(&mut self, buffer: &ReplayBuffer) -> Result<(Vec<f32>, Vec<f32>)> {
        let mut batch = std::mem::take(&mut self.batch);
        buffer.sample_into(self.common.batch_size, &mut self.p.rng, &mut batch);
        let (s_b, v) = self.background_step(&batch)?;
        let f = self.cvae_forward(&batch, &s_b, &v);
        self.batch = batch;
        Ok(f?.tc_pairs())
    }

    /// The cVAE's forward over a batch and its backgrounds, with fresh noise: of the salient latent, then of
    /// the irrelevant latent's target and background rows.
    fn cvae_forward(&mut self, batch: &Batch, s_b: &[f32], v: &[f32]) -> Result<CvaeForward> {
        let (n, nb, latent) = (batch.n, v.len() / self.act_dim, self.cvae.latent);
        let noise = [n, n, nb].map(|rows| normal(&mut self.p.rng, rows * latent));
        self.cvae.forward(CvaeBatch { s: &batch.obs, a: &batch.action, s_b, v, noise })
    }

    /// Step 2: one cVAE update (and one discriminator update); returns the named loss terms.
    fn update_cvae(&mut self, batch: &Batch, s_b: &[f32], v: &[f32], losses: &mut Losses) -> Result<()> {
        let mut f = self.cvae_forward(batch, s_b, v)?;
        let beta = self.cfg.beta_at(self.p.train_steps);
        let mut terms = f.loss(&batch.action, v, beta as f32, self.cfg.kl_free_bits as f32);
        if self.cfg.beta_warmup > 0 {
            losses.push(("beta", beta as f32));
        }
        if self.cfg.tc != TcMode::Off {
            let (pos, neg) = f.tc_pairs();
            let disc = self.discriminator.loss(&pos, &neg)?;
            self.opt_discriminator.step_grads(&disc.grads)?;
            let (tc, d_pos) = self.discriminator.total_correlation(&pos)?;
            if self.cfg.tc == TcMode::Grad {
                f.add_pair_grad(&d_pos);
            }
            losses.push(("discriminator", disc.loss));
            losses.push(("discriminator_accuracy", disc.accuracy));
            losses.push(("tc", tc));
            terms.total += tc;
        }
        let grads = self.cvae.backward(f)?;
        self.opt_cvae.step_grads(&grads)?;
        for (name, value) in [("cvae", terms.total), ("recon_target", terms.recon_target), ("recon_background", terms.recon_background),
                              ("kl_salient", terms.kl_salient), ("kl_irrelevant_target", terms.kl_irrelevant_target),
                              ("kl_irrelevant_background", terms.kl_irrelevant_background)] {
            losses.push((name, value));
        }
        Ok(())
    }

    /// The critic target of step 3: `r + γ(1 - done)·max_c min(Q1', Q2')(s', μ'(s', decode(s')))`, and how
    /// far apart its candidates were (spread of the decoder samples and of the refined ones, and how often the
    /// maximum is not the first candidate).
    pub fn critic_target(&mut self, next_obs: &[f32], reward: &[f32], done: &[f32], losses: &mut Losses) -> Result<Vec<f32>> {
        let (c, d) = (self.cfg.target_candidates, self.act_dim);
        let (tilde, a2) = self.refined_samples(next_obs, c, true)?;
        let q1 = self.on_state_action(&self.critic_target.q1, next_obs, c, &a2)?;
        let q2 = self.on_state_action(&self.critic_target.q2, next_obs, c, &a2)?;
        let gamma = self.common.gamma as f32;
        let mut spread = SpreadSum::default();
        let y = reward
            .iter()
            .zip(done)
            .enumerate()
            .map(|(i, (r, done))| {
                let q: Vec<f32> = (i * c..(i + 1) * c).map(|j| q1[j].min(q2[j])).collect();
                let best = argmax(&q);
                spread.add(&a2[i * c * d..(i + 1) * c * d], d, &q, best);
                r + gamma * (1.0 - done) * q[best]
            })
            .collect();
        let decoder: f32 = tilde.chunks_exact(c * d).map(|g| candidate_spread(g, d)).sum::<f32>() / reward.len().max(1) as f32;
        losses.push(("target_decoder_spread", decoder));
        spread.report(["target_spread", "target_argmax_moved", "target_q_gain"], losses);
        Ok(y)
    }

    fn update_critic(&mut self, batch: &Batch, y: &[f32], losses: &mut Losses) -> Result<()> {
        let x = rows_with_state(&batch.obs, self.obs_dim, 1, &[(&batch.action, self.act_dim)]);
        let (loss, means, grads) = regress(&[&self.critic.q1, &self.critic.q2], &x, batch.n, y, 1.0)?;
        self.opt_critic.step_grads(&grads)?;
        losses.push(("critic", loss));
        losses.push(("q1_mean", means[0]));
        losses.push(("q2_mean", means[1]));
        Ok(())
    }

    /// Step 4: `-mean Q1(s, μ(s, ã))`; only the actor's weights get gradients.
    fn update_actor(&mut self, batch: &Batch, losses: &mut Losses) -> Result<()> {
        let (sd, ad) = (self.obs_dim, self.act_dim);
        let tilde = self.decode_samples(&batch.obs, 1)?;
        let input = rows_with_state(&batch.obs, sd, 1, &[(&tilde, ad)]);
        let perturbation = (self.cfg.perturbation != 0.0).then(|| Perturbation { tilde: &tilde, phi: self.cfg.perturbation as f32 });
        let (loss, grads) = actor_ascent(&self.actor, input, perturbation, &self.critic.q1, &batch.obs, sd, ad)?;
        self.opt_actor.step_grads(&grads)?;
        losses.push(("actor", loss));
        soft_update(&self.critic_target.vars(), &self.critic.vars(), self.cfg.tau)?;
        soft_update(&self.actor_target.vars(), &self.actor.vars(), self.cfg.tau)?;
        Ok(())
    }
}

impl Fql {
    /// One gradient step (the learner's `train_step`).
    fn gradient_step(&mut self, buffer: &ReplayBuffer) -> Result<Losses> {
        let mut batch = std::mem::take(&mut self.batch);
        buffer.sample_into(self.common.batch_size, &mut self.p.rng, &mut batch);
        let mut losses = Losses::new();

        // 1. Background actions.
        let (s_b, v) = self.timed(Part::Background, |f| f.background_step(&batch))?;
        // 2. cVAE (and discriminator) update.
        self.timed(Part::Cvae, |f| f.update_cvae(&batch, &s_b, &v, &mut losses))?;
        // 3. Critic update towards the batch-constrained target.
        let y = self.timed(Part::Target, |f| f.critic_target(&batch.next_obs, &batch.reward, &batch.done, &mut losses))?;
        self.timed(Part::Critic, |f| f.update_critic(&batch, &y, &mut losses))?;
        // 4. Delayed actor update and soft target updates.
        if self.p.train_steps.is_multiple_of(self.cfg.policy_delay as u64) {
            self.timed(Part::Actor, |f| f.update_actor(&batch, &mut losses))?;
        }
        std::mem::take(&mut self.acting).report(["act_spread", "act_argmax_moved", "act_q_gain"], &mut losses);
        self.p.train_steps += 1;
        self.batch = batch;
        Ok(losses)
    }
}

impl Learner for Fql {
    fn act(&mut self, obs: &[f32], explore: bool) -> Result<ActOutput> {
        self.timed(Part::Act, |f| f.choose(obs, explore))
    }

    fn q1(&mut self, obs: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        self.on_state_action(&self.critic.q1, obs, actions.len() / self.act_dim, actions)
    }

    fn background(&mut self, obs: &[f32], actions: &[f32]) -> Result<Option<Vec<f32>>> {
        self.critic_chosen_background(obs, actions).map(Some)
    }

    fn critic_gap(&mut self, obs: &[f32], actions: &[f32]) -> Result<Option<Vec<f32>>> {
        self.critic.gap(obs, self.obs_dim, actions, self.act_dim).map(Some)
    }

    fn action_surprise(&mut self, obs: &[f32], actions: &[f32]) -> Result<Option<Vec<f32>>> {
        let beta = self.cfg.beta_at(self.p.train_steps) as f32;
        self.cvae.neg_elbo(obs, actions, beta).map(Some)
    }

    fn train_step(&mut self, buffer: &ReplayBuffer) -> Result<Losses> {
        with_threads_awake(|| self.gradient_step(buffer))
    }

    fn params(&self) -> &LearnerParams {
        &self.p
    }

    fn state(&mut self) -> (&mut LearnerParams, Vec<(&'static str, &mut Adam)>) {
        (&mut self.p, vec![("adam.critic", &mut self.opt_critic), ("adam.actor", &mut self.opt_actor), ("adam.cvae", &mut self.opt_cvae),
                           ("adam.discriminator", &mut self.opt_discriminator)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{filled_buffer, manual_mlp, tiny_config};
    use candle_core::Var;
    use rand::SeedableRng;
    use crate::agent::config::Config;
    use crate::envs::TaskId;
    use crate::agent::params::RngState;

    #[test]
    fn networks_have_the_spec_shapes_and_the_cvae_no_bias() {
        let c = Config::for_task(TaskId::Hopper);
        let (s, d) = (11, 3);
        let f = Fql::new(c.common, c.fql, s, d, 0).unwrap();
        let shapes = |m: &Mlp| m.layers.iter().map(|l| (l.inputs(), l.outputs(), l.bias.is_some())).collect::<Vec<_>>();
        assert_eq!(shapes(&f.critic.q1), [(14, 256, true), (256, 256, true), (256, 1, true)]);
        assert_eq!(shapes(&f.critic.q2), shapes(&f.critic.q1));
        assert_eq!(shapes(&f.actor), [(14, 256, true), (256, 256, true), (256, 3, true)]);
        assert_eq!(f.actor.output, OutputActivation::Tanh);
        assert_eq!(shapes(&f.cvae.decoder), [(11 + 12, 512, false), (512, 512, false), (512, 3, false)]);
        assert_eq!(f.cvae.decoder.output, OutputActivation::Tanh);
        for e in [&f.cvae.salient, &f.cvae.irrelevant] {
            for l in [&e.l0, &e.l1, &e.mean, &e.log_std] {
                assert!(l.bias.is_none(), "no cVAE bias");
            }
            assert_eq!((e.l0.inputs(), e.l0.outputs(), e.l1.outputs(), e.mean.outputs(), e.log_std.outputs()), (14, 512, 512, 6, 6));
        }
        assert!(f.cvae.vars().len() == 11, "8 encoder + 3 decoder weight matrices, no bias vector");
        let names: Vec<String> = f.p.named().into_iter().map(|(n, _)| n).collect();
        assert!(names.iter().filter(|n| n.starts_with("cvae.")).all(|n| n.ends_with(".weight")), "{names:?}");
        assert_eq!(shapes(&f.discriminator.net), [(4 * d, 1, true)], "Linear(4D -> 1)");
    }

    #[test]
    fn critic_target_equals_a_hand_computed_value() {
        let c = tiny_config(3);
        let mut f = Fql::new(c.common.clone(), c.fql, 2, 2, 7).unwrap();
        let next_obs = [0.3f32, -0.2, -0.5, 0.9];
        let (reward, done) = ([1.5f32, -0.25], [0.0f32, 1.0]);
        let mut rng = RngState::of(&f.p.rng).restore();
        let y = f.critic_target(&next_obs, &reward, &done, &mut Losses::new()).unwrap();

        // By hand: the same latent draws (all z first, then all s̄), then each network in f64.
        let (c_, latent) = (3, 4);
        let draw = |rng: &mut ChaCha8Rng| rng.sample::<f32, _>(StandardNormal).clamp(-1.0, 1.0) as f64;
        let z: Vec<f64> = (0..2 * c_ * latent).map(|_| draw(&mut rng)).collect();
        let sal: Vec<f64> = (0..2 * c_ * latent).map(|_| draw(&mut rng)).collect();
        for i in 0..2 {
            let s: Vec<f64> = next_obs[2 * i..2 * i + 2].iter().map(|&v| v as f64).collect();
            let mut best = f64::NEG_INFINITY;
            for j in 0..c_ {
                let row = i * c_ + j;
                let x: Vec<f64> = s.iter().copied().chain(z[row * latent..(row + 1) * latent].iter().copied())
                    .chain(sal[row * latent..(row + 1) * latent].iter().copied()).collect();
                let tilde = manual_mlp(&x, &f.cvae.decoder);
                let a = manual_mlp(&[s.clone(), tilde].concat(), &f.actor_target);
                let sa = [s.clone(), a].concat();
                let q = manual_mlp(&sa, &f.critic_target.q1)[0].min(manual_mlp(&sa, &f.critic_target.q2)[0]);
                best = best.max(q);
            }
            let expected = reward[i] as f64 + 0.99 * (1.0 - done[i] as f64) * best;
            assert!((y[i] as f64 - expected).abs() < 1e-5, "row {i}: {} vs {expected}", y[i]);
        }
        assert_eq!(y[1], -0.25, "no bootstrap past a termination");
    }

    #[test]
    fn background_picks_the_argmin_of_q1_over_orthonormal_vectors() {
        let c = tiny_config(8);
        let f = Fql::new(c.common, c.fql, 3, 4, 1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let obs: Vec<f32> = (0..5 * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let actions: Vec<f32> = (0..5 * 4).map(|_| rng.random_range(-1.0..1.0)).collect();
        let chosen = f.critic_chosen_background(&obs, &actions).unwrap();
        for i in 0..5 {
            let mut basis = vec![0.0f32; 3 * 4];
            orthonormal::complement(&actions[4 * i..4 * i + 4], &mut basis);
            let s: Vec<f64> = obs[3 * i..3 * i + 3].iter().map(|&v| v as f64).collect();
            let q: Vec<f64> = basis.chunks(4)
                .map(|v| manual_mlp(&[s.clone(), v.iter().map(|&x| x as f64).collect()].concat(), &f.critic.q1)[0])
                .collect();
            let j = q.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
            assert_eq!(&chosen[4 * i..4 * i + 4], &basis[4 * j..4 * j + 4], "row {i}: q = {q:?}");
        }
    }

    /// TC through the frozen discriminator moves the encoders and nothing else: one step with `tc = grad`
    /// and one with `detached`, from the same state, leave the decoder (and the discriminator, trained on
    /// constant pairs either way) equal and the encoders different.
    #[test]
    fn tc_grad_reaches_the_encoders_and_detached_does_not() {
        let step = |tc: TcMode| {
            let mut c = tiny_config(8);
            c.fql.tc = tc;
            let mut f = Fql::new(c.common, c.fql, 3, 2, 2).unwrap();
            let b = filled_buffer(3, 2, 64);
            f.train_step(&b).unwrap();
            let values = |vars: Vec<Var>| -> Vec<Vec<f32>> { vars.iter().map(|v| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()).collect() };
            let mut encoders = f.cvae.salient.vars();
            encoders.extend(f.cvae.irrelevant.vars());
            (values(encoders), values(f.cvae.decoder.vars()), values(f.discriminator.vars()))
        };
        let (grad, detached) = (step(TcMode::Grad), step(TcMode::Detached));
        assert_eq!(grad.1, detached.1, "the decoder's gradient has no TC term");
        assert_eq!(grad.2, detached.2, "the discriminator trains on constant pairs");
        assert_ne!(grad.0, detached.0, "TC's gradient reaches the encoders");
    }

    #[test]
    fn every_background_and_tc_mode_trains() {
        for background in [Background::Critic, Background::Augmentation, Background::Zero] {
            for tc in [TcMode::Grad, TcMode::Detached, TcMode::Off] {
                let mut c = tiny_config(8);
                c.fql.background = background;
                c.fql.tc = tc;
                let mut f = Fql::new(c.common, c.fql, 3, 3, 0).unwrap();
                let b = filled_buffer(3, 3, 64);
                let first = f.train_step(&b).unwrap();
                let second = f.train_step(&b).unwrap();
                let names = |l: &Losses| l.iter().map(|(n, _)| *n).collect::<Vec<_>>();
                assert!(names(&first).contains(&"actor") && !names(&second).contains(&"actor"), "policy delay 2");
                assert_eq!(names(&first).contains(&"tc"), tc != TcMode::Off);
                assert!(first.iter().all(|(_, v)| v.is_finite()), "{background:?} {tc:?}: {first:?}");
            }
        }
    }

    /// Each extension trains alongside the others; the perturbation actor keeps every candidate within Φ of
    /// its cVAE sample, and the warm-up logs its β.
    #[test]
    fn the_extensions_train_and_the_perturbation_actor_stays_within_phi() {
        let mut c = tiny_config(8);
        (c.fql.discriminator, c.fql.kl_free_bits, c.fql.beta_warmup, c.fql.perturbation) = (DiscriminatorKind::Mlp, 0.25, 10, 0.05);
        let mut f = Fql::new(c.common, c.fql, 3, 3, 0).unwrap();
        let b = filled_buffer(3, 3, 64);
        for _ in 0..4 {
            let losses = f.train_step(&b).unwrap();
            assert!(losses.iter().all(|(_, v)| v.is_finite()), "{losses:?}");
            assert!(losses.iter().any(|(n, _)| *n == "beta") && losses.iter().any(|(n, _)| *n == "discriminator_accuracy"), "{losses:?}");
        }
        let (tilde, refined) = f.refined_samples(&[0.1, -0.3, 0.7], 32, false).unwrap();
        assert!(tilde.iter().zip(&refined).all(|(t, a)| (t - a).abs() <= 0.05 + 1e-6 && a.abs() <= 1.0));
        assert!(tilde.iter().zip(&refined).any(|(t, a)| t != a), "the actor moves them");
    }

    #[test]
    fn zero_background_allows_one_dimensional_actions() {
        let mut c = tiny_config(8);
        assert!(Fql::new(c.common.clone(), c.fql.clone(), 3, 1, 0).is_err());
        c.fql.background = Background::Zero;
        let mut f = Fql::new(c.common, c.fql, 3, 1, 0).unwrap();
        f.train_step(&filled_buffer(3, 1, 32)).unwrap();
        assert_eq!(f.act(&[0.0, 0.1, 0.2], false).unwrap().action.len(), 1);
    }

    #[test]
    fn acting_picks_the_best_candidate_and_explores_within_bounds() {
        let c = tiny_config(8);
        let mut f = Fql::new(c.common, c.fql, 3, 2, 0).unwrap();
        let obs = [0.1f32, -0.4, 0.7];
        let state = RngState::of(&f.p.rng);
        let (cands, q) = f.candidates(&obs).unwrap();
        f.p.rng = state.restore();
        let out = f.act(&obs, false).unwrap();
        let best = argmax(&q);
        assert_eq!(out.q, q[best]);
        assert_eq!(out.action, &cands[2 * best..2 * best + 2]);
        assert!(q.iter().all(|&v| v <= out.q));
        for _ in 0..50 {
            assert!(f.act(&obs, true).unwrap().action.iter().all(|a| (-1.0..=1.0).contains(a)));
        }
    }
}
