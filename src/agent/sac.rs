//! Soft actor-critic with automatic entropy tuning (Haarnoja et al. 2018), step for step as
//! Stable-Baselines3's `SAC.train` does it: a tanh-squashed Gaussian actor, twin critics with soft targets,
//! and a learned temperature `α` driving the policy's entropy towards `-D`.

use candle_core::{Result, Tensor, Var, D};
use rand::Rng;
use rand_distr::StandardNormal;

use super::losses::regress;
use super::config::{CommonConfig, SacConfig};
use crate::nn::nets::{cat, copy_into, rows_with_state, scalar, soft_update, Adam, Mlp, OutputActivation, TwinCritic};
use crate::nn::matmul::with_threads_awake;
use super::params::LearnerParams;
use super::replay_buffer::{Batch, ReplayBuffer};
use super::learner::{ActOutput, Learner, Losses};

/// SB3's bounds on the actor's log standard deviation.
const LOG_STD_MIN: f64 = -20.0;
const LOG_STD_MAX: f64 = 2.0;
/// SB3's guard in the tanh correction `log(1 - tanh(u)² + ε)`.
const SQUASH_EPS: f64 = 1e-6;

/// `π(·|s)`: a ReLU trunk, then one layer giving the mean and log standard deviation of `u`; `a = tanh(u)`.
pub struct GaussianActor {
    pub trunk: Mlp,
    pub head: Mlp,
    act_dim: usize,
}

impl GaussianActor {
    /// Actions `tanh(μ + σ·ε)` for the noise `eps` (`n × D`) and their log-probabilities (`n × 1`).
    fn sample(&self, s: &Tensor, eps: &Tensor) -> Result<(Tensor, Tensor)> {
        let out = self.head.forward(&self.trunk.forward(s)?)?;
        let mu = out.narrow(1, 0, self.act_dim)?;
        let log_std = out.narrow(1, self.act_dim, self.act_dim)?.clamp(LOG_STD_MIN, LOG_STD_MAX)?;
        let u = (&mu + (log_std.exp()? * eps)?)?;
        let a = u.tanh()?;
        let gauss = (((eps.sqr()? * -0.5)? - &log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln())?;
        let squash = (a.sqr()?.neg()? + (1.0 + SQUASH_EPS))?.log()?;
        let log_prob = (gauss.sum_keepdim(D::Minus1)? - squash.sum_keepdim(D::Minus1)?)?;
        Ok((a, log_prob))
    }

    /// Without a graph: the means and log standard deviations of `u` for `rows` states.
    fn infer(&self, s: &[f32], rows: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        let (mut h, mut out) = (Vec::new(), Vec::new());
        self.trunk.infer(s, rows, &mut h)?;
        self.head.infer(&h, rows, &mut out)?;
        let d = self.act_dim;
        let mu = out.chunks_exact(2 * d).flat_map(|r| r[..d].to_vec()).collect();
        let log_std = out.chunks_exact(2 * d).flat_map(|r| r[d..].iter().map(|v| (*v as f64).clamp(LOG_STD_MIN, LOG_STD_MAX) as f32).collect::<Vec<_>>()).collect();
        Ok((mu, log_std))
    }

    fn vars(&self) -> Vec<Var> {
        let mut v = self.trunk.vars();
        v.extend(self.head.vars());
        v
    }
}

pub struct Sac {
    pub cfg: SacConfig,
    pub common: CommonConfig,
    obs_dim: usize,
    act_dim: usize,
    p: LearnerParams,
    pub actor: GaussianActor,
    pub critic: TwinCritic,
    critic_target: TwinCritic,
    pub log_alpha: Var,
    pub target_entropy: f64,
    opt_actor: Adam,
    opt_critic: Adam,
    opt_alpha: Adam,
    batch: Batch,
}

impl Sac {
    pub fn new(common: CommonConfig, cfg: SacConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Sac> {
        let (p, mut init_rng) = LearnerParams::new(seed, common.precision)?;
        let mut init = p.init(&mut init_rng);
        let trunk_sizes: Vec<usize> = std::iter::once(obs_dim).chain(cfg.hidden.iter().copied()).collect();
        let last = *trunk_sizes.last().expect("validated: at least one hidden layer");
        let actor = GaussianActor {
            trunk: Mlp::new(&mut init, "actor.trunk", &trunk_sizes, true, OutputActivation::Relu)?,
            head: Mlp::new(&mut init, "actor.head", &[last, 2 * act_dim], true, OutputActivation::Identity)?,
            act_dim,
        };
        let critic = TwinCritic::new(&mut init, "critic", obs_dim + act_dim, &cfg.hidden)?;
        let critic_target = TwinCritic::new(&mut init, "critic_target", obs_dim + act_dim, &cfg.hidden)?;
        copy_into(&critic_target.vars(), &critic.vars())?;
        let log_alpha = Var::from_tensor(&Tensor::new(&[cfg.initial_alpha.ln() as f32], &p.device)?)?;
        p.map.data().lock().expect("var map lock").insert("log_alpha".into(), log_alpha.clone());
        Ok(Sac {
            opt_actor: Adam::new(actor.vars(), cfg.actor_lr)?,
            opt_critic: Adam::new(critic.vars(), cfg.critic_lr)?,
            opt_alpha: Adam::new(vec![log_alpha.clone()], cfg.alpha_lr)?,
            target_entropy: cfg.target_entropy.unwrap_or(-(act_dim as f64)),
            cfg,
            common,
            obs_dim,
            act_dim,
            p,
            actor,
            critic,
            critic_target,
            log_alpha,
            batch: Batch::default(),
        })
    }

    pub fn alpha(&self) -> Result<f32> {
        Ok(self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0])
    }

    fn normal(&mut self, n: usize) -> Result<Tensor> {
        let v: Vec<f32> = (0..n * self.act_dim).map(|_| self.p.rng.sample(StandardNormal)).collect();
        Tensor::from_vec(v, (n, self.act_dim), &self.p.device)
    }

    /// `net([s, a])` for each row of `actions`, the states' rows shared evenly among them. No gradient.
    fn on_state_action(&self, net: &Mlp, states: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        let k = actions.len() / self.act_dim / (states.len() / self.obs_dim).max(1);
        net.on_state_rows(states, self.obs_dim, k, actions, self.act_dim)
    }

    /// `y = r + γ(1 - done)·(min(Q'_1, Q'_2)(s', a') - α·log π(a'|s'))`, `a' = tanh(μ + σ·eps)` from the
    /// current actor at `s'`.
    pub fn critic_target(&self, next_obs: &Tensor, reward: &[f32], done: &[f32], eps: &Tensor, alpha: f32) -> Result<Vec<f32>> {
        let (a2, log_prob) = self.actor.sample(next_obs, eps)?;
        let x = cat(&[next_obs, &a2])?.detach();
        let q1 = self.critic_target.q1.forward_frozen(&x)?.flatten_all()?.to_vec1::<f32>()?;
        let q2 = self.critic_target.q2.forward_frozen(&x)?.flatten_all()?.to_vec1::<f32>()?;
        let log_prob = log_prob.flatten_all()?.to_vec1::<f32>()?;
        let gamma = self.common.gamma as f32;
        Ok((0..reward.len()).map(|i| reward[i] + gamma * (1.0 - done[i]) * (q1[i].min(q2[i]) - alpha * log_prob[i])).collect())
    }
}

impl Sac {
    /// One gradient step (the learner's `train_step`).
    fn gradient_step(&mut self, buffer: &ReplayBuffer) -> Result<Losses> {
        let mut batch = std::mem::take(&mut self.batch);
        buffer.sample_into(self.common.batch_size, &mut self.p.rng, &mut batch);
        let (n, dev) = (batch.n, self.p.device.clone());
        let s = Tensor::from_slice(&batch.obs, (n, self.obs_dim), &dev)?;
        let s2 = Tensor::from_slice(&batch.next_obs, (n, self.obs_dim), &dev)?;
        let mut losses = Losses::new();

        // The policy's actions at s, kept for the actor loss below (SB3 samples them first).
        let eps = self.normal(n)?;
        let (a_pi, log_prob) = self.actor.sample(&s, &eps)?;
        // Temperature: α rises while the entropy -log π is below its target, falls while above.
        let alpha = self.alpha()?;
        let alpha_loss = (self.log_alpha.as_tensor().broadcast_mul(&(log_prob.detach() + self.target_entropy)?)?.mean_all()?.neg())?;
        self.opt_alpha.step(&alpha_loss.backward()?)?;
        losses.push(("alpha_loss", scalar(&alpha_loss)?));
        losses.push(("alpha", alpha));
        losses.push(("entropy", -scalar(&log_prob.mean_all()?)?));

        // Critics towards the soft target, with the temperature of before its update.
        let eps2 = self.normal(n)?;
        let y = self.critic_target(&s2, &batch.reward, &batch.done, &eps2, alpha)?;
        let sa = rows_with_state(&batch.obs, self.obs_dim, 1, &[(&batch.action, self.act_dim)]);
        let (critic_loss, means, grads) = regress(&[&self.critic.q1, &self.critic.q2], &sa, n, &y, 0.5)?;
        self.opt_critic.step_grads(&grads)?;
        losses.push(("critic", critic_loss));
        losses.push(("q1_mean", means[0]));
        losses.push(("q2_mean", means[1]));

        // Actor: mean(α·log π - min Q) through the updated critics' frozen weights.
        let x = cat(&[&s, &a_pi])?;
        let q_pi = self.critic.q1.forward_frozen(&x)?.minimum(&self.critic.q2.forward_frozen(&x)?)?;
        let actor_loss = ((log_prob * alpha as f64)? - q_pi)?.mean_all()?;
        self.opt_actor.step(&actor_loss.backward()?)?;
        losses.push(("actor", scalar(&actor_loss)?));

        soft_update(&self.critic_target.vars(), &self.critic.vars(), self.cfg.tau)?;
        self.p.train_steps += 1;
        self.batch = batch;
        Ok(losses)
    }
}

impl Learner for Sac {
    fn act(&mut self, obs: &[f32], explore: bool) -> Result<ActOutput> {
        let (mu, log_std) = self.actor.infer(obs, 1)?;
        let action: Vec<f32> = if explore {
            mu.iter().zip(&log_std).map(|(m, l)| (m + l.exp() * self.p.rng.sample::<f32, _>(StandardNormal)).tanh()).collect()
        } else {
            mu.iter().map(|m| m.tanh()).collect()
        };
        let q = self.on_state_action(&self.critic.q1, obs, &action)?[0];
        Ok(ActOutput { action, q })
    }

    fn q1(&mut self, obs: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        self.on_state_action(&self.critic.q1, obs, actions)
    }

    fn critic_gap(&mut self, obs: &[f32], actions: &[f32]) -> Result<Option<Vec<f32>>> {
        self.critic.gap(obs, self.obs_dim, actions, self.act_dim).map(Some)
    }

    fn train_step(&mut self, buffer: &ReplayBuffer) -> Result<Losses> {
        with_threads_awake(|| self.gradient_step(buffer))
    }

    fn params(&self) -> &LearnerParams {
        &self.p
    }

    fn state(&mut self) -> (&mut LearnerParams, Vec<(&'static str, &mut Adam)>) {
        (&mut self.p, vec![("adam.actor", &mut self.opt_actor), ("adam.critic", &mut self.opt_critic), ("adam.alpha", &mut self.opt_alpha)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{filled_buffer, manual_mlp};

    fn tiny(target_entropy: Option<f64>) -> Sac {
        let mut common = crate::agent::config::Config::for_task(crate::envs::TaskId::Hopper).common;
        common.batch_size = 16;
        let cfg = SacConfig { hidden: vec![8, 8], target_entropy, ..SacConfig::default() };
        Sac::new(common, cfg, 3, 2, 2).unwrap()
    }

    /// The soft target by hand: the squashed Gaussian's action and log-probability, the smaller target
    /// critic, the entropy bonus, no bootstrap past a termination.
    #[test]
    fn the_soft_target_equals_a_hand_computed_value() {
        let sac = tiny(None);
        let next_obs = [0.3f32, -0.2, 0.9, -1.0, 0.5, 0.1];
        let eps = [0.5f32, -1.5, 0.2, 2.0];
        let (reward, done, alpha) = ([0.5f32, -1.0], [0.0f32, 1.0], 0.3f32);
        let dev = candle_core::Device::Cpu;
        let y = sac.critic_target(&Tensor::from_slice(&next_obs, (2, 3), &dev).unwrap(), &reward, &done, &Tensor::from_slice(&eps, (2, 2), &dev).unwrap(), alpha).unwrap();
        for i in 0..2 {
            let s: Vec<f64> = next_obs[3 * i..3 * i + 3].iter().map(|&v| v as f64).collect();
            let out = manual_mlp(&manual_mlp(&s, &sac.actor.trunk), &sac.actor.head);
            let (mut a, mut log_prob) = (Vec::new(), 0.0);
            for d in 0..2 {
                let (mu, log_std) = (out[d], out[2 + d].clamp(LOG_STD_MIN, LOG_STD_MAX));
                let e = eps[2 * i + d] as f64;
                let ad = (mu + log_std.exp() * e).tanh();
                log_prob += -0.5 * e * e - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - ad * ad + SQUASH_EPS).ln();
                a.push(ad);
            }
            let sa = [s.clone(), a].concat();
            let q = manual_mlp(&sa, &sac.critic_target.q1)[0].min(manual_mlp(&sa, &sac.critic_target.q2)[0]);
            let want = reward[i] as f64 + 0.99 * (1.0 - done[i] as f64) * (q - alpha as f64 * log_prob);
            assert!((y[i] as f64 - want).abs() < 1e-4, "row {i}: {} vs {want}", y[i]);
        }
        assert_eq!(y[1], -1.0);
    }

    /// α rises while the policy's entropy is below the target and falls while above, and the automatic
    /// target is -D.
    #[test]
    fn the_temperature_moves_towards_the_target_entropy() {
        assert_eq!(tiny(None).target_entropy, -2.0);
        let buffer = filled_buffer(3, 2, 64);
        for (target, rises) in [(50.0, true), (-50.0, false)] {
            let mut sac = tiny(Some(target));
            let before = sac.alpha().unwrap();
            assert_eq!(before, 1.0, "initial α");
            for _ in 0..3 {
                sac.train_step(&buffer).unwrap();
            }
            let after = sac.alpha().unwrap();
            assert_eq!(after > before, rises, "target entropy {target}: α {before} -> {after}");
        }
    }

    #[test]
    fn acting_is_squashed_and_deterministic_without_exploration() {
        let mut sac = tiny(None);
        let obs = [0.1f32, 0.2, 0.3];
        let a = sac.act(&obs, false).unwrap();
        assert_eq!(a, sac.act(&obs, false).unwrap());
        assert!(a.action.iter().all(|v| v.abs() < 1.0));
        let explored: Vec<_> = (0..20).map(|_| sac.act(&obs, true).unwrap().action).collect();
        assert!(explored.iter().any(|e| *e != a.action) && explored.iter().flatten().all(|v| v.abs() <= 1.0));
    }
}
