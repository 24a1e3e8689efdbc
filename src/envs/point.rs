//! `PointReach`: a 2-D point pushed towards the origin. Microseconds per step, so that tests can check that
//! a learner learns, and node tests can run many episodes, without MuJoCo's cost.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{check_vector, EnvError, Step, Task, TaskSpec, TaskState};

pub const NAME: &str = "PointReach-v0";
const SPEED: f64 = 0.2;
const BOUND: f64 = 2.0;

/// State: the position `p ∈ [-2, 2]²`. Action `a ∈ [-1, 1]²` moves it by `0.2·a`; the reward is `-|p'|`.
/// Episodes start uniformly in `[-1, 1]²` and last `max_episode_steps`; nothing terminates.
pub struct PointReach {
    spec: TaskSpec,
    pos: [f64; 2],
    vel: [f64; 2],
    elapsed: usize,
}

impl PointReach {
    pub fn new(max_episode_steps: usize) -> PointReach {
        PointReach {
            spec: TaskSpec {
                name: NAME.to_string(),
                obs_dim: 2,
                action_dim: 2,
                action_low: vec![-1.0; 2],
                action_high: vec![1.0; 2],
                control_rate_hz: 50.0,
                dt: 0.02,
                max_episode_steps,
                joint_names: vec!["x".into(), "y".into()],
                actuator_names: vec!["push_x".into(), "push_y".into()],
            },
            pos: [0.0; 2],
            vel: [0.0; 2],
            elapsed: 0,
        }
    }
}

impl Task for PointReach {
    fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<Vec<f64>, EnvError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pos = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        self.set_state(&pos, &[0.0, 0.0])
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        check_vector("action", action, 2)?;
        for (i, a) in action.iter().enumerate() {
            let a = a.clamp(-1.0, 1.0);
            self.vel[i] = SPEED * a / self.spec.dt;
            self.pos[i] = (self.pos[i] + SPEED * a).clamp(-BOUND, BOUND);
        }
        self.elapsed += 1;
        let reward = -(self.pos[0].hypot(self.pos[1]));
        Ok(Step { obs: self.pos.to_vec(), reward, terminated: false, truncated: self.elapsed >= self.spec.max_episode_steps })
    }

    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>, EnvError> {
        check_vector("qpos", qpos, 2)?;
        check_vector("qvel", qvel, 2)?;
        self.pos = [qpos[0], qpos[1]];
        self.vel = [qvel[0], qvel[1]];
        self.elapsed = 0;
        Ok(self.pos.to_vec())
    }

    fn save_state(&self) -> TaskState {
        TaskState {
            qpos: self.pos.to_vec(),
            qvel: self.vel.to_vec(),
            act: vec![],
            time: self.elapsed as f64 * self.spec.dt,
            qacc_warmstart: vec![],
            obs: self.pos.to_vec(),
            x_before: [self.pos[0], 0.0],
            elapsed_steps: self.elapsed,
            perturbation: None,
        }
    }

    fn restore_state(&mut self, s: &TaskState) -> Result<(), EnvError> {
        check_vector("qpos", &s.qpos, 2)?;
        check_vector("qvel", &s.qvel, 2)?;
        self.pos = [s.qpos[0], s.qpos[1]];
        self.vel = [s.qvel[0], s.qvel[1]];
        self.elapsed = s.elapsed_steps;
        Ok(())
    }

    fn qpos(&self) -> &[f64] {
        &self.pos
    }

    fn qvel(&self) -> &[f64] {
        &self.vel
    }
}
