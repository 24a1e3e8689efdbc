//! TD3 (Fujimoto et al. 2018, after the authors' `TD3.py`) and DDPG as Stable-Baselines3 has it, which is TD3
//! with one critic, no target-policy smoothing and no policy delay: a deterministic actor, one or two critics,
//! and target copies of all of them.

use candle_core::Result;
use rand::Rng;
use rand_distr::StandardNormal;

use super::losses::{actor_ascent, regress};
use super::config::{CommonConfig, Td3Config};
use crate::nn::nets::{copy_into, rows_with_state, soft_update, Adam, Mlp, OutputActivation};
use crate::nn::matmul::with_threads_awake;
use super::params::LearnerParams;
use super::replay_buffer::{Batch, ReplayBuffer};
use super::learner::{ActOutput, Learner, Losses};

pub struct Td3 {
    pub cfg: Td3Config,
    pub common: CommonConfig,
    obs_dim: usize,
    act_dim: usize,
    p: LearnerParams,
    pub actor: Mlp,
    actor_target: Mlp,
    pub critics: Vec<Mlp>,
    critic_targets: Vec<Mlp>,
    opt_actor: Adam,
    opt_critic: Adam,
    batch: Batch,
}

impl Td3 {
    pub fn new(common: CommonConfig, cfg: Td3Config, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Td3> {
        let (p, mut init_rng) = LearnerParams::new(seed, common.precision)?;
        let mut init = p.init(&mut init_rng);
        let sizes = |inputs: usize, outputs: usize| -> Vec<usize> {
            std::iter::once(inputs).chain(cfg.hidden.iter().copied()).chain([outputs]).collect()
        };
        let actor = Mlp::new(&mut init, "actor", &sizes(obs_dim, act_dim), true, OutputActivation::Tanh)?;
        let actor_target = Mlp::new(&mut init, "actor_target", &sizes(obs_dim, act_dim), true, OutputActivation::Tanh)?;
        let mut critics = Vec::new();
        let mut critic_targets = Vec::new();
        for i in 0..cfg.critics {
            critics.push(Mlp::new(&mut init, &format!("critic.q{}", i + 1), &sizes(obs_dim + act_dim, 1), true, OutputActivation::Identity)?);
            critic_targets.push(Mlp::new(&mut init, &format!("critic_target.q{}", i + 1), &sizes(obs_dim + act_dim, 1), true, OutputActivation::Identity)?);
        }
        copy_into(&actor_target.vars(), &actor.vars())?;
        for (t, c) in critic_targets.iter().zip(&critics) {
            copy_into(&t.vars(), &c.vars())?;
        }
        let critic_vars: Vec<_> = critics.iter().flat_map(Mlp::vars).collect();
        Ok(Td3 {
            opt_actor: Adam::new(actor.vars(), cfg.actor_lr)?,
            opt_critic: Adam::new(critic_vars, cfg.critic_lr)?,
            cfg,
            common,
            obs_dim,
            act_dim,
            p,
            actor,
            actor_target,
            critics,
            critic_targets,
            batch: Batch::default(),
        })
    }

    pub fn train_steps(&self) -> u64 {
        self.p.train_steps
    }

    /// `net([s, a])` for each row of `actions`, the states' rows shared evenly among them. No gradient.
    fn on_state_action(&self, net: &Mlp, states: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        let k = actions.len() / self.act_dim / (states.len() / self.obs_dim).max(1);
        net.on_state_rows(states, self.obs_dim, k, actions, self.act_dim)
    }

    /// The target-policy smoothing noise of a batch: `σ·N(0, 1)` clipped to `±noise_clip` (zero for DDPG).
    fn smoothing_noise(&mut self, n: usize) -> Vec<f32> {
        let (sigma, clip) = (self.cfg.target_noise as f32, self.cfg.noise_clip as f32);
        if sigma == 0.0 {
            return vec![0.0; n * self.act_dim];
        }
        (0..n * self.act_dim).map(|_| (sigma * self.p.rng.sample::<f32, _>(StandardNormal)).clamp(-clip, clip)).collect()
    }

    /// `y = r + γ(1 - done)·min_i Q'_i(s', clip(μ'(s') + noise, -1, 1))`, the noise already drawn and clipped.
    pub fn critic_target(&self, next_obs: &[f32], reward: &[f32], done: &[f32], noise: &[f32]) -> Result<Vec<f32>> {
        let n = reward.len();
        let mut a2 = Vec::new();
        self.actor_target.infer(next_obs, n, &mut a2)?;
        for (a, e) in a2.iter_mut().zip(noise) {
            *a = (*a + e).clamp(-1.0, 1.0);
        }
        let qs = self.critic_targets.iter().map(|q| self.on_state_action(q, next_obs, &a2)).collect::<Result<Vec<_>>>()?;
        let gamma = self.common.gamma as f32;
        Ok((0..n).map(|i| reward[i] + gamma * (1.0 - done[i]) * qs.iter().map(|q| q[i]).fold(f32::INFINITY, f32::min)).collect())
    }
}

impl Td3 {
    /// One gradient step (the learner's `train_step`).
    fn gradient_step(&mut self, buffer: &ReplayBuffer) -> Result<Losses> {
        let mut batch = std::mem::take(&mut self.batch);
        buffer.sample_into(self.common.batch_size, &mut self.p.rng, &mut batch);
        let (n, sd, ad) = (batch.n, self.obs_dim, self.act_dim);
        let mut losses = Losses::new();
        self.p.train_steps += 1;

        // Critics towards the (smoothed) target, the minimum over the target critics.
        let noise = self.smoothing_noise(n);
        let y = self.critic_target(&batch.next_obs, &batch.reward, &batch.done, &noise)?;
        let x = rows_with_state(&batch.obs, sd, 1, &[(&batch.action, ad)]);
        let critics: Vec<&Mlp> = self.critics.iter().collect();
        let (loss, means, grads) = regress(&critics, &x, n, &y, 1.0)?;
        self.opt_critic.step_grads(&grads)?;
        losses.push(("critic", loss));
        for (name, q) in ["q1_mean", "q2_mean"].into_iter().zip(means) {
            losses.push((name, q));
        }

        // Delayed: the actor up the first critic, then every target towards its network.
        if self.p.train_steps.is_multiple_of(self.cfg.policy_delay as u64) {
            let (loss, grads) = actor_ascent(&self.actor, batch.obs.clone(), None, &self.critics[0], &batch.obs, sd, ad)?;
            self.opt_actor.step_grads(&grads)?;
            losses.push(("actor", loss));
            for (t, c) in self.critic_targets.iter().zip(&self.critics) {
                soft_update(&t.vars(), &c.vars(), self.cfg.tau)?;
            }
            soft_update(&self.actor_target.vars(), &self.actor.vars(), self.cfg.tau)?;
        }
        self.batch = batch;
        Ok(losses)
    }
}

impl Learner for Td3 {
    fn act(&mut self, obs: &[f32], explore: bool) -> Result<ActOutput> {
        let mut action = Vec::new();
        self.actor.infer(obs, 1, &mut action)?;
        let q = self.on_state_action(&self.critics[0], obs, &action)?[0];
        if explore {
            let sigma = self.cfg.exploration_noise as f32;
            for a in &mut action {
                *a = (*a + sigma * self.p.rng.sample::<f32, _>(StandardNormal)).clamp(-1.0, 1.0);
            }
        }
        Ok(ActOutput { action, q })
    }

    fn q1(&mut self, obs: &[f32], actions: &[f32]) -> Result<Vec<f32>> {
        self.on_state_action(&self.critics[0], obs, actions)
    }

    fn critic_gap(&mut self, obs: &[f32], actions: &[f32]) -> Result<Option<Vec<f32>>> {
        let [q1, q2] = &self.critics[..] else { return Ok(None) };
        crate::nn::nets::critic_gap([q1, q2], obs, self.obs_dim, actions, self.act_dim).map(Some)
    }

    fn train_step(&mut self, buffer: &ReplayBuffer) -> Result<Losses> {
        with_threads_awake(|| self.gradient_step(buffer))
    }

    fn params(&self) -> &LearnerParams {
        &self.p
    }

    fn state(&mut self) -> (&mut LearnerParams, Vec<(&'static str, &mut Adam)>) {
        (&mut self.p, vec![("adam.actor", &mut self.opt_actor), ("adam.critic", &mut self.opt_critic)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{filled_buffer, manual_mlp};

    fn tiny(cfg: Td3Config) -> Td3 {
        let mut common = crate::agent::config::Config::for_task(crate::envs::TaskId::Hopper).common;
        common.batch_size = 8;
        Td3::new(common, Td3Config { hidden: vec![8, 8], ..cfg }, 3, 2, 1).unwrap()
    }

    #[test]
    fn the_target_smooths_clips_and_takes_the_smaller_critic() {
        let t = tiny(Td3Config::td3());
        let next_obs = [0.3f32, -0.2, 0.9, -1.0, 0.5, 0.1];
        let (reward, done) = ([0.5f32, -1.0], [0.0f32, 1.0]);
        // Noise that pushes one action past the bound: the target acts at the bound.
        let noise = [0.4f32, -0.5, 3.0, 0.1];
        let y = t.critic_target(&next_obs, &reward, &done, &noise).unwrap();
        for i in 0..2 {
            let s: Vec<f64> = next_obs[3 * i..3 * i + 3].iter().map(|&v| v as f64).collect();
            let mu = manual_mlp(&s, &t.actor_target);
            let a: Vec<f64> = mu.iter().zip(&noise[2 * i..2 * i + 2]).map(|(m, e)| (m + *e as f64).clamp(-1.0, 1.0)).collect();
            let sa = [s.clone(), a].concat();
            let q = manual_mlp(&sa, &t.critic_targets[0])[0].min(manual_mlp(&sa, &t.critic_targets[1])[0]);
            let want = reward[i] as f64 + 0.99 * (1.0 - done[i] as f64) * q;
            assert!((y[i] as f64 - want).abs() < 1e-5, "row {i}: {} vs {want}", y[i]);
        }
        assert_eq!(y[1], -1.0, "no bootstrap past a termination");
        // The drawn noise stays within ±noise_clip; DDPG draws none.
        let mut t = t;
        assert!(t.smoothing_noise(1000).iter().all(|e| e.abs() <= 0.5));
        assert!(t.smoothing_noise(1000).iter().any(|e| e.abs() == 0.5), "σ = 0.2 reaches the clip in 1000 draws");
        let mut d = tiny(Td3Config::ddpg());
        assert!(d.smoothing_noise(10).iter().all(|&e| e == 0.0));
        assert_eq!(d.critics.len(), 1);
    }

    #[test]
    fn the_actor_and_targets_move_only_every_policy_delay_steps() {
        let mut t = tiny(Td3Config::td3());
        let buffer = filled_buffer(3, 2, 64);
        let snapshot = |t: &Td3| (t.actor.vars()[0].as_tensor().to_vec2::<f32>().unwrap(), t.critic_targets[0].vars()[0].as_tensor().to_vec2::<f32>().unwrap(),
                                   t.critics[0].vars()[0].as_tensor().to_vec2::<f32>().unwrap());
        let mut before = snapshot(&t);
        for step in 1..=4 {
            let losses = t.train_step(&buffer).unwrap();
            let after = snapshot(&t);
            assert_ne!(after.2, before.2, "step {step}: the critics learn every step");
            let delayed = step % 2 == 0;
            assert_eq!(after.0 != before.0, delayed, "step {step}: actor");
            assert_eq!(after.1 != before.1, delayed, "step {step}: target critic");
            assert_eq!(losses.iter().any(|(n, _)| *n == "actor"), delayed);
            before = after;
        }
        // DDPG updates its actor on every step.
        let mut d = tiny(Td3Config::ddpg());
        let a0 = d.actor.vars()[0].as_tensor().to_vec2::<f32>().unwrap();
        d.train_step(&buffer).unwrap();
        assert_ne!(d.actor.vars()[0].as_tensor().to_vec2::<f32>().unwrap(), a0);
    }
}
