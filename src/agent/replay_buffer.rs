//! A preallocated ring buffer of transitions, in normalised action units.

use rand::Rng;

/// One transition as the learner stores it.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    pub obs: Vec<f32>,
    /// The executed action (after noise and clipping), normalised.
    pub action: Vec<f32>,
    pub reward: f32,
    pub next_obs: Vec<f32>,
    /// A true termination: the target does not bootstrap past it.
    pub terminated: bool,
    /// The time limit ended the episode here (kept apart from termination; the target still bootstraps).
    pub truncated: bool,
}

/// A sampled batch, row-major: `obs` is `n × S`, `action` is `n × D`, the rest `n`.
#[derive(Debug, Clone, Default)]
pub struct Batch {
    pub n: usize,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// 1 for a true termination, else 0.
    pub done: Vec<f32>,
}

pub struct ReplayBuffer {
    obs_dim: usize,
    action_dim: usize,
    capacity: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

impl ReplayBuffer {
    /// Reserves the whole buffer up front (zeroed pages cost nothing until they are written).
    pub fn new(obs_dim: usize, action_dim: usize, capacity: usize) -> ReplayBuffer {
        assert!(capacity > 0);
        ReplayBuffer {
            obs_dim,
            action_dim,
            capacity,
            len: 0,
            next: 0,
            obs: vec![0.0; capacity * obs_dim],
            action: vec![0.0; capacity * action_dim],
            reward: vec![0.0; capacity],
            next_obs: vec![0.0; capacity * obs_dim],
            terminated: vec![false; capacity],
            truncated: vec![false; capacity],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Adds a transition, overwriting the oldest once full. Sizes are the caller's contract.
    pub fn push(&mut self, t: &Transition) {
        let (s, d, i) = (self.obs_dim, self.action_dim, self.next);
        assert_eq!((t.obs.len(), t.next_obs.len(), t.action.len()), (s, s, d), "transition sizes");
        self.obs[i * s..(i + 1) * s].copy_from_slice(&t.obs);
        self.next_obs[i * s..(i + 1) * s].copy_from_slice(&t.next_obs);
        self.action[i * d..(i + 1) * d].copy_from_slice(&t.action);
        self.reward[i] = t.reward;
        self.terminated[i] = t.terminated;
        self.truncated[i] = t.truncated;
        self.next = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// The `k`-th oldest transition still held.
    pub fn get(&self, k: usize) -> Transition {
        assert!(k < self.len);
        let i = if self.len < self.capacity { k } else { (self.next + k) % self.capacity };
        let (s, d) = (self.obs_dim, self.action_dim);
        Transition {
            obs: self.obs[i * s..(i + 1) * s].to_vec(),
            action: self.action[i * d..(i + 1) * d].to_vec(),
            reward: self.reward[i],
            next_obs: self.next_obs[i * s..(i + 1) * s].to_vec(),
            terminated: self.terminated[i],
            truncated: self.truncated[i],
        }
    }

    /// Draws `n` transitions uniformly with replacement into `batch` (reusing its allocations).
    pub fn sample_into(&self, n: usize, rng: &mut impl Rng, batch: &mut Batch) {
        assert!(self.len > 0, "sampling an empty buffer");
        let (s, d) = (self.obs_dim, self.action_dim);
        batch.n = n;
        for v in [&mut batch.obs, &mut batch.action, &mut batch.reward, &mut batch.next_obs, &mut batch.done] {
            v.clear();
        }
        for _ in 0..n {
            let i = rng.random_range(0..self.len);
            batch.obs.extend_from_slice(&self.obs[i * s..(i + 1) * s]);
            batch.action.extend_from_slice(&self.action[i * d..(i + 1) * d]);
            batch.reward.push(self.reward[i]);
            batch.next_obs.extend_from_slice(&self.next_obs[i * s..(i + 1) * s]);
            batch.done.push(if self.terminated[i] { 1.0 } else { 0.0 });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn t(k: usize, terminated: bool, truncated: bool) -> Transition {
        Transition {
            obs: vec![k as f32; 2],
            action: vec![k as f32 / 10.0],
            reward: k as f32,
            next_obs: vec![k as f32 + 0.5; 2],
            terminated,
            truncated,
        }
    }

    #[test]
    fn ring_keeps_the_newest() {
        let mut b = ReplayBuffer::new(2, 1, 3);
        for k in 0..5 {
            b.push(&t(k, false, false));
        }
        assert_eq!(b.len(), 3);
        assert_eq!((0..3).map(|k| b.get(k).reward).collect::<Vec<_>>(), [2.0, 3.0, 4.0]);
    }

    #[test]
    fn terminations_and_truncations_stay_apart() {
        let mut b = ReplayBuffer::new(2, 1, 10);
        b.push(&t(0, true, false));
        b.push(&t(1, false, true));
        assert_eq!((b.get(0).terminated, b.get(0).truncated), (true, false));
        assert_eq!((b.get(1).terminated, b.get(1).truncated), (false, true));
        let mut batch = Batch::default();
        b.sample_into(200, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0), &mut batch);
        for i in 0..batch.n {
            let expected = if batch.reward[i] == 0.0 { 1.0 } else { 0.0 };
            assert_eq!(batch.done[i], expected, "done only for the termination, not the truncation");
            assert_eq!(batch.obs[2 * i], batch.reward[i]);
            assert_eq!(batch.next_obs[2 * i], batch.reward[i] + 0.5);
        }
        assert!(batch.done.contains(&1.0) && batch.done.contains(&0.0));
    }
}
