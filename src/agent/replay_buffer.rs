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

const BUFFER_MAGIC: &[u8; 8] = b"FQLRB001";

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

    /// The held slots as bytes, in slot order with the write position, so that a restored buffer samples
    /// exactly as this one: `FQLRB001`, then `obs_dim, action_dim, capacity, len, next` (u64 LE), then per
    /// slot obs, action, reward, next_obs (f32 LE) and a flags byte (1 terminated, 2 truncated).
    pub fn to_bytes(&self) -> Vec<u8> {
        let (s, d) = (self.obs_dim, self.action_dim);
        let mut out = Vec::with_capacity(48 + self.len * ((2 * s + d + 1) * 4 + 1));
        out.extend_from_slice(BUFFER_MAGIC);
        for v in [s, d, self.capacity, self.len, self.next] {
            out.extend_from_slice(&(v as u64).to_le_bytes());
        }
        for i in 0..self.len {
            let floats = self.obs[i * s..(i + 1) * s].iter().chain(&self.action[i * d..(i + 1) * d]).chain(std::iter::once(&self.reward[i])).chain(&self.next_obs[i * s..(i + 1) * s]);
            for f in floats {
                out.extend_from_slice(&f.to_le_bytes());
            }
            out.push(self.terminated[i] as u8 | (self.truncated[i] as u8) << 1);
        }
        out
    }

    /// A buffer from [`ReplayBuffer::to_bytes`], refusing other sizes and malformed input.
    pub fn from_bytes(bytes: &[u8], obs_dim: usize, action_dim: usize, capacity: usize) -> Result<ReplayBuffer, String> {
        let header = 8 + 5 * 8;
        if bytes.len() < header || &bytes[..8] != BUFFER_MAGIC {
            return Err("not a replay buffer file".into());
        }
        let word = |k: usize| u64::from_le_bytes(bytes[8 + 8 * k..16 + 8 * k].try_into().expect("8 bytes"));
        let (s, d, cap, len, next) = (word(0), word(1), word(2), word(3), word(4));
        if (s, d, cap) != (obs_dim as u64, action_dim as u64, capacity as u64) {
            return Err(format!("it holds {s}/{d}-sized transitions in a buffer of {cap}, not {obs_dim}/{action_dim} in {capacity}"));
        }
        if len > cap || next >= cap.max(1) || (len < cap && next != len) {
            return Err(format!("length {len} and write position {next} do not fit a buffer of {cap}"));
        }
        let row = (2 * obs_dim + action_dim + 1) * 4 + 1;
        if (bytes.len() - header) as u64 != len * row as u64 {
            return Err(format!("{} bytes of transitions, {len} transitions need {}", bytes.len() - header, len * row as u64));
        }
        let mut b = ReplayBuffer::new(obs_dim, action_dim, capacity);
        let (s, d) = (obs_dim, action_dim);
        for (i, chunk) in bytes[header..].chunks_exact(row).enumerate() {
            let f = |k: usize| f32::from_le_bytes(chunk[4 * k..4 * k + 4].try_into().expect("4 bytes"));
            for k in 0..s {
                b.obs[i * s + k] = f(k);
                b.next_obs[i * s + k] = f(s + d + 1 + k);
            }
            for k in 0..d {
                b.action[i * d + k] = f(s + k);
            }
            b.reward[i] = f(s + d);
            let flags = chunk[row - 1];
            if flags > 3 {
                return Err(format!("transition {i} has flags {flags}"));
            }
            (b.terminated[i], b.truncated[i]) = (flags & 1 != 0, flags & 2 != 0);
        }
        (b.len, b.next) = (len as usize, next as usize);
        Ok(b)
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
    fn bytes_round_trip_samples_identically_and_bad_bytes_are_refused() {
        for pushes in [2, 3, 5] {
            let mut b = ReplayBuffer::new(2, 1, 3);
            for k in 0..pushes {
                b.push(&t(k, k % 2 == 0, k % 3 == 0));
            }
            let bytes = b.to_bytes();
            let c = ReplayBuffer::from_bytes(&bytes, 2, 1, 3).unwrap();
            let (mut x, mut y) = (Batch::default(), Batch::default());
            b.sample_into(50, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1), &mut x);
            c.sample_into(50, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1), &mut y);
            assert_eq!((x.obs, x.action, x.reward, x.next_obs, x.done), (y.obs, y.action, y.reward, y.next_obs, y.done));
            assert_eq!((0..c.len()).map(|k| c.get(k)).collect::<Vec<_>>(), (0..b.len()).map(|k| b.get(k)).collect::<Vec<_>>());
            // After the next push both overwrite the same slot.
            let (mut b2, mut c2) = (b, c);
            b2.push(&t(9, false, false));
            c2.push(&t(9, false, false));
            assert_eq!(b2.to_bytes(), c2.to_bytes());
            assert!(ReplayBuffer::from_bytes(&bytes, 2, 1, 4).err().unwrap().contains("not 2/1 in 4"));
            assert!(ReplayBuffer::from_bytes(&bytes[..bytes.len() - 1], 2, 1, 3).is_err());
            assert!(ReplayBuffer::from_bytes(b"garbage!", 2, 1, 3).is_err());
            let mut lying = bytes.clone();
            lying[8 + 24..8 + 32].copy_from_slice(&u64::MAX.to_le_bytes());
            assert!(ReplayBuffer::from_bytes(&lying, 2, 1, 3).is_err());
        }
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
