//! Perturbations: what a robot meets that its simulator did not show it. Pushes on a body, scaled masses,
//! friction and actuator gains, a biased and noisy observation, actions that arrive late. Each setting is
//! either a fixed value or a range drawn anew each episode from a stream seeded by the episode's seed, so a
//! perturbed run replays exactly. The same settings test a policy (evaluation under growing perturbations)
//! and train one (domain randomisation). Schema and ranges: docs/perturbations.md.

use std::collections::VecDeque;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::mujoco::{Data, Model, ObjKind};

/// A setting's value: fixed, or `[low, high]` drawn uniformly each episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Value<T> {
    Fixed(T),
    Range([T; 2]),
}

/// A real-valued setting (a scale, a force, an offset).
pub type Draw = Value<f64>;
/// A whole number of control steps (both ends of a range included).
pub type Steps = Value<u32>;

impl<T: Copy + PartialOrd + std::fmt::Display> Value<T> {
    fn bounds(self) -> (T, T) {
        match self {
            Value::Fixed(v) => (v, v),
            Value::Range([l, h]) => (l, h),
        }
    }

    /// Within `[min, max]` and ordered; `what` says what the values are.
    fn check_within(self, key: &str, min: T, max: T, what: &str) -> Result<(), String> {
        let (l, h) = self.bounds();
        // Written so that a NaN fails every comparison and is refused.
        if !(min <= l && l <= h && h <= max) {
            return Err(format!("{key} must lie in [{min}, {max}] ({what}, or [low, high] with low ≤ high), not {}", self.shown()));
        }
        Ok(())
    }

    fn shown(self) -> String {
        match self {
            Value::Fixed(v) => format!("{v}"),
            Value::Range([l, h]) => format!("[{l}, {h}]"),
        }
    }
}

impl Draw {
    fn draw(self, rng: &mut ChaCha8Rng) -> f64 {
        let (l, h) = self.bounds();
        if l == h { l } else { l + (h - l) * rng.random::<f64>() }
    }

    fn check(self, key: &str, min: f64, max: f64) -> Result<(), String> {
        self.check_within(key, min, max, "a number")
    }
}

impl Steps {
    fn draw(self, rng: &mut ChaCha8Rng) -> u32 {
        let (l, h) = self.bounds();
        if l == h { l } else { rng.random_range(l..=h) }
    }

    fn check(self, key: &str, min: u32, max: u32) -> Result<(), String> {
        self.check_within(key, min, max, "whole control steps")
    }
}

/// Pushes: a force (and torque) on one body, in the world frame at its centre of mass, for a few control
/// steps, at fixed steps of the episode or at random intervals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Push {
    /// The body pushed; the floating base's or root's body (the model's first body) if not given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub body: Option<String>,
    /// The force (N), drawn per push; along `direction`, which a negative force reverses.
    #[serde(default = "zero")]
    pub force: Draw,
    /// The force's direction in the world frame; a horizontal direction drawn per push if not given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direction: Option<[f64; 3]>,
    /// The torque (N·m), drawn per push, about `axis`.
    #[serde(default = "zero")]
    pub torque: Draw,
    /// The torque's axis in the world frame.
    #[serde(default = "z_axis")]
    pub axis: [f64; 3],
    /// How long each push lasts, in control steps.
    #[serde(default = "one")]
    pub steps: u32,
    /// The control steps of the episode (0 is the first step after the reset) at which pushes start.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub at: Vec<u32>,
    /// Or: control steps from one push's start to the next (the first counted from the reset).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub every: Option<Steps>,
}

fn zero() -> Draw {
    Value::Fixed(0.0)
}
fn one() -> u32 {
    1
}
fn z_axis() -> [f64; 3] {
    [0.0, 0.0, 1.0]
}

/// The settings, all optional (none: the task as it is).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Perturbations {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub push: Option<Push>,
    /// Every body's mass and inertia × this.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mass_scale: Option<Draw>,
    /// Every geom's friction (sliding, torsional, rolling) × this.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub friction_scale: Option<Draw>,
    /// Every actuator's gear (force or torque per unit of control) × this.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain_scale: Option<Draw>,
    /// The observation's every entry + N(0, obs_noise²), drawn at every step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_noise: Option<f64>,
    /// The observation's every entry + a bias drawn per entry and episode in this range (an offset sensor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obs_bias: Option<Draw>,
    /// Each action reaches the actuators this many control steps late (zero controls until the first does).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_delay: Option<Steps>,
}

/// The largest scale accepted for mass, friction and gain.
pub const MAX_SCALE: f64 = 100.0;
/// The largest push force (N) and torque (N·m).
pub const MAX_PUSH: f64 = 1.0e5;
/// The longest action delay and push, in control steps.
pub const MAX_STEPS: u32 = 1000;

impl Perturbations {
    /// Reads settings from TOML text (a perturbation file, or a task file's `[perturb]` table).
    pub fn parse(text: &str, path: &str) -> Result<Perturbations, String> {
        let p: Perturbations = toml::from_str(text).map_err(|e| format!("perturbation file {path}: {}", e.message()))?;
        p.check().map_err(|e| format!("perturbation file {path}: {e}"))?;
        Ok(p)
    }

    /// Reads a perturbation file.
    pub fn read(path: &std::path::Path) -> Result<Perturbations, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read perturbation file {}: {e}", path.display()))?;
        Perturbations::parse(&text, &path.display().to_string())
    }

    /// One line saying what is perturbed, for logs and evaluation reports.
    pub fn summary(&self) -> String {
        if self.is_none() {
            return "none".into();
        }
        serde_json::to_string(self).unwrap_or_default()
    }

    pub fn is_none(&self) -> bool {
        *self == Perturbations::default()
    }

    /// Whether the model's own parameters change (the task then simulates on a copy of its own).
    pub fn changes_model(&self) -> bool {
        self.mass_scale.is_some() || self.friction_scale.is_some() || self.gain_scale.is_some()
    }

    /// Every value within its documented range; the model's names are checked by [`Perturber::new`].
    pub fn check(&self) -> Result<(), String> {
        if let Some(s) = self.mass_scale {
            s.check("mass_scale", 0.01, MAX_SCALE)?;
        }
        if let Some(s) = self.friction_scale {
            s.check("friction_scale", 0.0, MAX_SCALE)?;
        }
        if let Some(s) = self.gain_scale {
            s.check("gain_scale", 0.0, MAX_SCALE)?;
        }
        if let Some(n) = self.obs_noise.filter(|n| !(n.is_finite() && *n >= 0.0)) {
            return Err(format!("obs_noise must be a finite standard deviation ≥ 0 (observation units), not {n}"));
        }
        if let Some(b) = self.obs_bias.filter(|b| !matches!(b.bounds(), (l, h) if l.is_finite() && h.is_finite() && l <= h)) {
            return Err(format!("obs_bias must be a finite offset (observation units), or [low, high] with low ≤ high, not {}", b.shown()));
        }
        if let Some(d) = self.action_delay {
            d.check("action_delay", 0, MAX_STEPS)?;
        }
        if let Some(p) = &self.push {
            p.force.check("push.force", -MAX_PUSH, MAX_PUSH)?;
            p.torque.check("push.torque", -MAX_PUSH, MAX_PUSH)?;
            let unit = |key: &str, v: [f64; 3]| {
                let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
                if norm.is_finite() && norm > 0.0 { Ok(()) } else { Err(format!("{key} must be a non-zero direction [x, y, z], not {v:?}")) }
            };
            if let Some(d) = p.direction {
                unit("push.direction", d)?;
            }
            unit("push.axis", p.axis)?;
            if !(1..=MAX_STEPS).contains(&p.steps) {
                return Err(format!("push.steps must be in [1, {MAX_STEPS}] control steps, not {}", p.steps));
            }
            match (p.at.is_empty(), p.every) {
                (true, None) => return Err("push needs `at` (the steps pushes start at) or `every` (steps between pushes)".into()),
                (false, Some(_)) => return Err("push takes `at` or `every`, not both".into()),
                (_, Some(e)) => e.check("push.every", 1, u32::MAX)?,
                (false, None) => {}
            }
        }
        Ok(())
    }
}

/// What one episode drew, and where in it the perturbations are: part of the task's state, so that a run
/// resumed from a checkpoint mid-episode goes on exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeDraw {
    pub mass_scale: f64,
    pub friction_scale: f64,
    pub gain_scale: f64,
    pub obs_bias: Vec<f64>,
    pub action_delay: u32,
    /// Actions given but not yet applied, oldest first.
    pub pending: VecDeque<Vec<f64>>,
    /// The control step about to be taken.
    pub step: u32,
    /// The step the next push starts at.
    pub next_push: Option<u32>,
    /// The push under way: its wrench (force, torque) and the steps it has left.
    pub wrench: [f64; 6],
    pub push_left: u32,
    pub pushes: u32,
    /// The episode stream's seed and position (ChaCha8's word position, taken when the state is saved).
    pub stream_seed: u64,
    pub stream_pos: u64,
}

impl Default for EpisodeDraw {
    /// Before the first reset: the task as it is.
    fn default() -> Self {
        EpisodeDraw {
            mass_scale: 1.0,
            friction_scale: 1.0,
            gain_scale: 1.0,
            obs_bias: Vec::new(),
            action_delay: 0,
            pending: VecDeque::new(),
            step: 0,
            next_push: None,
            wrench: [0.0; 6],
            push_left: 0,
            pushes: 0,
            stream_seed: 0,
            stream_pos: 0,
        }
    }
}

/// The settings resolved on a model, with the nominal parameters they scale.
#[derive(Debug, Clone)]
pub struct Perturber {
    settings: Perturbations,
    push_body: Option<usize>,
    nominal: Nominal,
    episode: EpisodeDraw,
    rng: ChaCha8Rng,
    /// The observation last handed out, as the policy saw it.
    seen: Vec<f64>,
}

#[derive(Debug, Clone)]
struct Nominal {
    body_mass: Vec<f64>,
    body_subtreemass: Vec<f64>,
    body_inertia: Vec<f64>,
    geom_friction: Vec<f64>,
    actuator_gear: Vec<f64>,
}

/// Keeps the perturbation stream apart from the reset noise's, which is seeded by the same episode seed.
const STREAM: u64 = 0x5045_5254_5552_4221;

impl Perturber {
    pub fn new(settings: Perturbations, model: &Model) -> Result<Perturber, String> {
        settings.check()?;
        let push_body = match &settings.push {
            None => None,
            Some(p) => Some(match &p.body {
                Some(name) => model.id(ObjKind::Body, name).map_err(|_| format!("push.body: the model has no body {name:?}"))?,
                None if model.nbody() > 1 => 1,
                None => return Err("push: the model has no body to push".into()),
            }),
        };
        let nominal = Nominal {
            body_mass: model.body_mass().to_vec(),
            body_subtreemass: model.body_subtreemass().to_vec(),
            body_inertia: model.body_inertia().to_vec(),
            geom_friction: model.geom_friction().to_vec(),
            actuator_gear: model.actuator_gear().to_vec(),
        };
        Ok(Perturber { settings, push_body, nominal, episode: EpisodeDraw::default(), rng: ChaCha8Rng::seed_from_u64(0), seen: Vec::new() })
    }

    pub fn settings(&self) -> &Perturbations {
        &self.settings
    }

    /// This episode's draws.
    pub fn episode(&self) -> &EpisodeDraw {
        &self.episode
    }

    /// Draws the episode's settings from `seed` and sets the model's parameters (before the reset's
    /// `mj_forward`, which reads the masses). `model` is the task's own copy where parameters change.
    pub fn begin_episode(&mut self, seed: u64, obs_dim: usize, model: Option<&mut Model>) {
        let stream_seed = seed ^ STREAM;
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed);
        let s = &self.settings;
        let scale = |d: Option<Draw>, rng: &mut ChaCha8Rng| d.map_or(1.0, |d| d.draw(rng));
        let mass_scale = scale(s.mass_scale, &mut rng);
        let friction_scale = scale(s.friction_scale, &mut rng);
        let gain_scale = scale(s.gain_scale, &mut rng);
        let obs_bias = match s.obs_bias {
            Some(b) => (0..obs_dim).map(|_| b.draw(&mut rng)).collect(),
            None => Vec::new(),
        };
        let action_delay = s.action_delay.map_or(0, |d| d.draw(&mut rng));
        let next_push = s.push.as_ref().and_then(|p| match p.every {
            Some(e) => Some(e.draw(&mut rng)),
            None => p.at.iter().copied().min(),
        });
        self.episode = EpisodeDraw { mass_scale, friction_scale, gain_scale, obs_bias, action_delay, next_push, stream_seed, ..Default::default() };
        self.rng = rng;
        if let Some(m) = model {
            self.apply_to(m);
        }
    }

    /// The episode's scales on the model's parameters.
    fn apply_to(&self, model: &mut Model) {
        let (e, n) = (&self.episode, &self.nominal);
        let p = model.physical_params_mut();
        for (v, &v0) in p.body_mass.iter_mut().zip(&n.body_mass) {
            *v = v0 * e.mass_scale;
        }
        // Every mass scales alike, so each subtree's does too (mj_comPos divides by it).
        for (v, &v0) in p.body_subtreemass.iter_mut().zip(&n.body_subtreemass) {
            *v = v0 * e.mass_scale;
        }
        for (v, &v0) in p.body_inertia.iter_mut().zip(&n.body_inertia) {
            *v = v0 * e.mass_scale;
        }
        for (v, &v0) in p.geom_friction.iter_mut().zip(&n.geom_friction) {
            *v = v0 * e.friction_scale;
        }
        for (v, &v0) in p.actuator_gear.iter_mut().zip(&n.actuator_gear) {
            *v = v0 * e.gain_scale;
        }
    }

    /// Before a step: the action that reaches the actuators now (the one given `action_delay` steps ago),
    /// and the push's wrench on the data for this step.
    pub fn before_step(&mut self, action: &[f64], data: &mut Data) -> Vec<f64> {
        let e = &mut self.episode;
        let applied = if e.action_delay == 0 {
            action.to_vec()
        } else {
            e.pending.push_back(action.to_vec());
            if e.pending.len() > e.action_delay as usize { e.pending.pop_front().unwrap() } else { vec![0.0; action.len()] }
        };
        if let (Some(p), Some(body)) = (&self.settings.push, self.push_body) {
            if e.next_push == Some(e.step) {
                let force = p.force.draw(&mut self.rng);
                let dir = match p.direction {
                    Some(d) => d,
                    None => {
                        let a = std::f64::consts::TAU * self.rng.random::<f64>();
                        [a.cos(), a.sin(), 0.0]
                    }
                };
                let torque = p.torque.draw(&mut self.rng);
                let (f, t) = (unit(dir), unit(p.axis));
                e.wrench = [force * f[0], force * f[1], force * f[2], torque * t[0], torque * t[1], torque * t[2]];
                e.push_left = p.steps;
                e.pushes += 1;
                e.next_push = match p.every {
                    Some(every) => Some(e.step.saturating_add(every.draw(&mut self.rng))),
                    None => p.at.iter().copied().filter(|&s| s > e.step).min(),
                };
            }
            let xfrc = &mut data.xfrc_applied_mut()[6 * body..6 * body + 6];
            if e.push_left > 0 {
                xfrc.copy_from_slice(&e.wrench);
                e.push_left -= 1;
            } else {
                xfrc.fill(0.0);
            }
        }
        e.step += 1;
        applied
    }

    /// The observation as the policy sees it: biased and noisy.
    pub fn observe(&mut self, obs: &[f64]) -> Vec<f64> {
        let mut seen = obs.to_vec();
        for (o, b) in seen.iter_mut().zip(&self.episode.obs_bias) {
            *o += b;
        }
        if let Some(sd) = self.settings.obs_noise.filter(|&s| s > 0.0) {
            for o in seen.iter_mut() {
                *o += sd * self.rng.sample::<f64, _>(StandardNormal);
            }
        }
        self.seen.clone_from(&seen);
        seen
    }

    /// The observation handed out where no perturbation was drawn (a state set directly).
    pub fn set_seen(&mut self, obs: &[f64]) {
        self.seen.clear();
        self.seen.extend_from_slice(obs);
    }

    /// The episode as a saved state keeps it: its draws and where the stream stands now.
    pub fn saved(&self) -> EpisodeDraw {
        EpisodeDraw { stream_pos: self.rng.get_word_pos() as u64, ..self.episode.clone() }
    }

    /// The observation last handed out (what a saved state records as its observation, so that a resumed
    /// run acts on what the policy saw).
    pub fn seen(&self) -> &[f64] {
        &self.seen
    }

    /// Puts a saved episode back (a resumed run), with the model's parameters it had.
    pub fn restore(&mut self, episode: &EpisodeDraw, seen: &[f64], model: Option<&mut Model>) {
        self.episode = episode.clone();
        self.seen = seen.to_vec();
        self.rng = ChaCha8Rng::seed_from_u64(episode.stream_seed);
        self.rng.set_word_pos(episode.stream_pos as u128);
        if let Some(m) = model {
            self.apply_to(m);
        }
    }

}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::{GymTask, Task, TaskId, TaskOptions};

    fn perturbed(id: TaskId, toml: &str) -> GymTask {
        let p = Perturbations::parse(toml, "test.toml").unwrap();
        GymTask::new(id, TaskOptions { perturb: Some(p), ..TaskOptions::default() }).unwrap()
    }

    #[test]
    fn scales_are_drawn_per_episode_and_set_on_the_tasks_own_model() {
        let nominal = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
        let mut t = perturbed(TaskId::Hopper, "mass_scale = [0.5, 1.5]\nfriction_scale = 0.25\ngain_scale = [2.0, 3.0]");
        let m0 = nominal.data().model();
        let mut drawn = Vec::new();
        for seed in 0..3 {
            t.reset(seed).unwrap();
            let e = t.perturbation().unwrap().clone();
            assert!((0.5..1.5).contains(&e.mass_scale) && (2.0..3.0).contains(&e.gain_scale) && e.friction_scale == 0.25, "{e:?}");
            let m = t.data().model();
            for (a, b) in m.body_mass().iter().zip(m0.body_mass()) {
                assert_eq!(*a, b * e.mass_scale);
            }
            for (a, b) in m.body_inertia().iter().zip(m0.body_inertia()).chain(m.body_subtreemass().iter().zip(m0.body_subtreemass())) {
                assert_eq!(*a, b * e.mass_scale);
            }
            for (a, b) in m.geom_friction().iter().zip(m0.geom_friction()) {
                assert_eq!(*a, b * 0.25);
            }
            for (a, b) in m.actuator_gear().iter().zip(m0.actuator_gear()) {
                assert_eq!(*a, b * e.gain_scale);
            }
            drawn.push(e.mass_scale);
        }
        assert!(drawn[0] != drawn[1] && drawn[1] != drawn[2], "{drawn:?}");
        // The same seed draws the same episode; the shipped model others share is untouched.
        t.reset(1).unwrap();
        assert_eq!(t.perturbation().unwrap().mass_scale, drawn[1]);
        assert_eq!(GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap().data().model().body_mass(), m0.body_mass());
    }

    #[test]
    fn a_push_is_the_given_force_on_the_body_for_its_steps_only() {
        let mut t = perturbed(TaskId::Hopper, "[push]\nbody = \"thigh\"\nforce = 40.0\ndirection = [1, 0, 0]\ntorque = -3.0\naxis = [0, 1, 0]\nsteps = 2\nat = [3, 7]");
        let body = t.data().model().id(ObjKind::Body, "thigh").unwrap();
        t.reset(0).unwrap();
        let mut applied = Vec::new();
        for _ in 0..10 {
            t.step(&[0.0; 3]).unwrap();
            let x = &t.data().xfrc_applied()[6 * body..6 * body + 6];
            applied.push(x.to_vec());
            // No other body is pushed.
            assert_eq!(t.data().xfrc_applied().iter().map(|f| f.abs()).sum::<f64>(), x.iter().map(|f| f.abs()).sum::<f64>());
        }
        let on = vec![40.0, 0.0, 0.0, 0.0, -3.0, 0.0];
        for (step, x) in applied.iter().enumerate() {
            let pushed = matches!(step, 3 | 4 | 7 | 8);
            assert_eq!(*x, if pushed { on.clone() } else { vec![0.0; 6] }, "step {step}");
        }
        assert_eq!(t.perturbation().unwrap().pushes, 2);
        // A push moves the robot: the same episode without it ends elsewhere.
        let mut calm = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
        calm.reset(0).unwrap();
        for _ in 0..10 {
            calm.step(&[0.0; 3]).unwrap();
        }
        assert!(calm.qpos()[0] != t.qpos()[0]);
    }

    #[test]
    fn pushes_at_random_intervals_reproduce_from_the_seed() {
        let toml = "[push]\nforce = [10.0, 50.0]\nevery = [5, 9]\nsteps = 1";
        let starts = |seed: u64| {
            let mut t = perturbed(TaskId::Ant, toml);
            t.reset(seed).unwrap();
            let mut out = Vec::new();
            for step in 0..60 {
                t.step(&[0.0; 8]).unwrap();
                let x = &t.data().xfrc_applied()[6..12];
                if x.iter().any(|f| *f != 0.0) {
                    let f = (x[0] * x[0] + x[1] * x[1]).sqrt();
                    assert!((10.0..=50.0).contains(&f) && x[2] == 0.0, "{x:?}");
                    out.push((step, x[0]));
                }
            }
            out
        };
        let a = starts(4);
        assert_eq!(a, starts(4));
        assert_ne!(a, starts(5));
        assert!(a.len() >= 60 / 9 && a.len() <= 60 / 5 + 1, "{a:?}");
        for w in a.windows(2) {
            assert!((5..=9).contains(&(w[1].0 - w[0].0)), "{a:?}");
        }
    }

    #[test]
    fn a_late_action_reaches_the_actuators_its_delay_later() {
        let mut t = perturbed(TaskId::Hopper, "action_delay = 2");
        t.reset(0).unwrap();
        let actions: Vec<Vec<f64>> = (0..6).map(|i| vec![0.1 * i as f64, -0.05 * i as f64, 0.2]).collect();
        for (i, a) in actions.iter().enumerate() {
            t.step(a).unwrap();
            let expected = if i < 2 { vec![0.0; 3] } else { actions[i - 2].clone() };
            assert_eq!(t.data().ctrl(), expected.as_slice(), "step {i}");
        }
    }

    #[test]
    fn the_observation_is_biased_per_episode_and_noisy_per_step() {
        let mut clean = GymTask::new(TaskId::Hopper, TaskOptions::default()).unwrap();
        let mut t = perturbed(TaskId::Hopper, "obs_bias = [-0.5, 0.5]\nobs_noise = 0.01");
        let (o0, o) = (clean.reset(3).unwrap(), t.reset(3).unwrap());
        let bias = t.perturbation().unwrap().obs_bias.clone();
        assert_eq!(bias.len(), o.len());
        let mut errs = Vec::new();
        let (mut a, mut b) = (o0, o);
        for _ in 0..200 {
            for ((x, y), c) in a.iter().zip(&b).zip(&bias) {
                errs.push(y - x - c);
            }
            a = clean.step(&[0.0; 3]).unwrap().obs;
            b = t.step(&[0.0; 3]).unwrap().obs;
        }
        let n = errs.len() as f64;
        let mean = errs.iter().sum::<f64>() / n;
        let sd = (errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        assert!(mean.abs() < 0.002 && (sd - 0.01).abs() < 0.001, "mean {mean} sd {sd}");
        // The physics is not touched: the true state is the clean task's.
        assert_eq!(t.qpos(), clean.qpos());
    }

    #[test]
    fn a_saved_perturbed_episode_goes_on_exactly_after_a_restore() {
        let toml = "mass_scale = [0.8, 1.2]\nobs_noise = 0.02\naction_delay = [1, 3]\n[push]\nforce = [-30.0, 30.0]\ndirection = [1, 0, 0]\nevery = [4, 8]\nsteps = 3";
        let mut t = perturbed(TaskId::Walker2d, toml);
        t.reset(11).unwrap();
        let act = |i: usize| vec![((i as f64) * 0.37).sin(); 6];
        for i in 0..15 {
            t.step(&act(i)).unwrap();
        }
        let saved = t.save_state();
        let ahead: Vec<_> = (15..40).map(|i| t.step(&act(i)).unwrap()).collect();
        // Another task, mid-way through another episode, put back into the saved state.
        let mut other = perturbed(TaskId::Walker2d, toml);
        other.reset(99).unwrap();
        other.step(&act(0)).unwrap();
        other.restore_state(&saved).unwrap();
        assert_eq!(other.save_state(), saved);
        let again: Vec<_> = (15..40).map(|i| other.step(&act(i)).unwrap()).collect();
        assert_eq!(ahead, again);
        // A state set directly is saved with the observation it was handed out with, not the last noisy one.
        let set = other.set_state(&saved.qpos, &saved.qvel).unwrap();
        assert_eq!(other.save_state().obs, set);
        // A saved state of the task as it is does not fit a perturbed one, nor the other way round.
        let calm = GymTask::new(TaskId::Walker2d, TaskOptions::default()).unwrap();
        assert!(other.restore_state(&calm.save_state()).is_err());
    }

    #[test]
    fn out_of_range_or_unknown_settings_are_refused_by_name() {
        let refused = |toml: &str, says: &str| {
            let e = Perturbations::parse(toml, "p.toml").err().unwrap_or_else(|| panic!("{toml} accepted"));
            assert!(e.contains(says) && e.contains("p.toml"), "{toml}: {e}");
        };
        refused("mass_scale = 0.0", "mass_scale must lie in [0.01, 100]");
        refused("mass_scale = [1.5, 0.5]", "low ≤ high");
        refused("friction_scale = -1", "friction_scale");
        refused("gain_scale = 1000", "gain_scale");
        refused("obs_noise = -0.1", "obs_noise");
        refused("action_delay = 5000", "action_delay");
        refused("mass = 2", "unknown field `mass`");
        refused("[push]\nforce = 10", "`at`");
        refused("[push]\nforce = 10\nat = [1]\nevery = 3", "not both");
        refused("[push]\nforce = 10\nat = [1]\nsteps = 0", "push.steps");
        refused("[push]\nforce = 10\nat = [1]\ndirection = [0, 0, 0]", "push.direction");
        refused("[push]\nforce = 1e9\nat = [1]", "push.force");
        let p = Perturbations::parse("[push]\nbody = \"wing\"\nat = [1]", "p.toml").unwrap();
        let e = GymTask::new(TaskId::Hopper, TaskOptions { perturb: Some(p), ..TaskOptions::default() }).err().unwrap().to_string();
        assert!(e.contains("no body \"wing\""), "{e}");
    }
}

#[cfg(test)]
mod task_file_tests {
    use crate::envs::{GymTask, TaskOptions};

    /// A task file's `[perturb]` perturbs every episode of the task; a perturbation file given instead
    /// replaces it (an empty one: the task as it is).
    #[test]
    fn a_task_files_perturb_table_applies_unless_replaced() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/tasks/hopper-v4.toml");
        let text = std::fs::read_to_string(&path).unwrap() + "\n[perturb]\nmass_scale = 2.0\n";
        let t = GymTask::from_text(&text, &path, TaskOptions::default()).unwrap();
        assert_eq!(t.def().perturb.as_ref().and_then(|p| p.mass_scale), Some(super::Value::Fixed(2.0)));
        let mut t = t;
        crate::envs::Task::reset(&mut t, 0).unwrap();
        assert_eq!(t.perturbation().unwrap().mass_scale, 2.0);
        let none = TaskOptions { perturb: Some(super::Perturbations::default()), ..TaskOptions::default() };
        assert!(GymTask::from_text(&text, &path, none).unwrap().perturbation().is_none());
        let bad = std::fs::read_to_string(&path).unwrap() + "\n[perturb]\nmass_scale = 0\n";
        let e = GymTask::from_text(&bad, &path, TaskOptions::default()).err().unwrap().to_string();
        assert!(e.contains("hopper-v4.toml") && e.contains("mass_scale must lie in"), "{e}");
    }
}

#[cfg(test)]
mod shipped_files {
    /// Every perturbation file shipped in config/perturb/ and its folders reads, and perturbs Hopper-v4
    /// and HalfCheetah-v4.
    #[test]
    fn the_shipped_perturbation_files_read_and_resolve() {
        let mut dirs = vec![std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/perturb")];
        let mut n = 0;
        while let Some(dir) = dirs.pop() {
            for e in std::fs::read_dir(&dir).unwrap() {
                let path = e.unwrap().path();
                if path.is_dir() {
                    dirs.push(path);
                    continue;
                }
                let p = super::Perturbations::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                assert!(!p.is_none(), "{}", path.display());
                for task in [crate::envs::TaskId::Hopper, crate::envs::TaskId::HalfCheetah] {
                    let opts = crate::envs::TaskOptions { perturb: Some(p.clone()), ..Default::default() };
                    crate::envs::GymTask::new(task, opts).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                }
                n += 1;
            }
        }
        assert!(n >= 12, "{n}");
    }
}
