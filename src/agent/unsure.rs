//! How far a served action is from what its model was trained on: three scores per action, each turned into
//! a quantile of the same score over held-out replay-buffer states, so that a robot stack reads "past 99.9 %
//! of what training saw" instead of a raw number whose scale depends on the task and the run.
//!
//! - `action_surprise`: the cVAE's negative ELBO of the chosen action given the state, `‖f(s, μ_z, μ_s̄) − a‖²
//!   + β·(KL_s̄ + KL_z)` with both encoders at their means (FQL only; the learner's own generative model of the
//!   buffer's actions, the quantity BCQ-style methods constrain to).
//! - `critic_gap`: `|Q1 − Q2|` at the chosen action (twin critics: FQL, TD3, SAC). The two critics were fitted
//!   to the same targets; where the data held them together they agree, away from it nothing does.
//! - `state_distance`: the root-mean-square distance, per whitened state dimension, from the state to the
//!   nearest of a uniform subsample of the buffer's states (every learner). Exact nearest neighbour over a
//!   few thousand states costs well under a millisecond for the shipped tasks and needs no index to build or
//!   trust; whitening by the subsample's own mean and standard deviation keeps a dimension measured in
//!   metres from drowning one in radians.
//!
//! The calibration ([`Calibration::build`]) draws, with a generator seeded from the model's step, a reference
//! subsample and a disjoint held-out set from the buffer, scores each held-out state at the action the
//! served policy chooses for it, and keeps the sorted scores. A served score's quantile is the fraction of
//! held-out scores at or below it, so quantiles are monotone in the score by construction, and 1.0 means
//! "beyond anything held out".

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::learner::Learner;
use super::online_agent::OnlineAgent;

/// Reference states kept for the nearest-neighbour distance (fewer when the buffer is smaller).
pub const REFERENCE_STATES: usize = 4096;
/// Held-out states scored for the calibration: resolves quantiles to 1/2000, so 0.999 leaves two above.
pub const HELD_OUT_STATES: usize = 2000;
/// Fewer buffer transitions than this calibrate nothing: a quantile of a handful of states says nothing.
pub const MIN_TRANSITIONS: usize = 200;
/// A state dimension that never varied in the buffer is whitened with this standard deviation.
const MIN_STD: f32 = 1e-3;
/// The calibration's file format, in the safetensors metadata.
const FORMAT: u32 = 1;
/// The one metadata key (one, so that the same calibration is the same bytes: safetensors writes its
/// metadata map in no fixed order).
const META: &str = "fql.unsure";

#[derive(serde::Serialize, serde::Deserialize)]
struct Meta {
    format: u32,
    model_step: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum UnsureError {
    #[error("the unsure calibration is corrupt: {0}")]
    Corrupt(String),
    #[error("the unsure calibration was made for {made} state dimensions, the model has {model}")]
    Mismatch { made: usize, model: usize },
    #[error(transparent)]
    Model(#[from] candle_core::Error),
}

/// The three scores, in the order every array here keeps them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Score {
    #[value(alias = "action_surprise")]
    ActionSurprise,
    #[value(alias = "critic_gap")]
    CriticGap,
    #[value(alias = "state_distance")]
    StateDistance,
}

impl Score {
    pub const ALL: [Score; 3] = [Score::ActionSurprise, Score::CriticGap, Score::StateDistance];

    pub fn name(self) -> &'static str {
        match self {
            Score::ActionSurprise => "action_surprise",
            Score::CriticGap => "critic_gap",
            Score::StateDistance => "state_distance",
        }
    }

    /// Its place in [`Assessment`]'s arrays.
    pub fn index(self) -> usize {
        self as usize
    }
}

/// One action's scores and their quantiles (NaN for a score the learner has no model for).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Assessment {
    pub scores: [f64; 3],
    pub quantiles: [f64; 3],
}

impl Assessment {
    /// The quantile of `score`, or (none given) the highest of the learner's scores; NaN if it has none.
    pub fn quantile(&self, score: Option<Score>) -> f64 {
        match score {
            Some(s) => self.quantiles[s.index()],
            None => self.quantiles.iter().copied().filter(|q| !q.is_nan()).fold(f64::NAN, f64::max),
        }
    }
}

/// What a model's scores are measured against: the whitened reference states and, per score, the sorted
/// held-out scores (none for a score the learner lacks).
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub obs_dim: usize,
    mean: Vec<f32>,
    std: Vec<f32>,
    /// `m × obs_dim`, whitened.
    reference: Vec<f32>,
    held_out: [Option<Vec<f32>>; 3],
    /// The model's environment steps when it was calibrated.
    pub model_step: u64,
}

/// `action_surprise` and `critic_gap` of each `(state, action)` row, as the learner has them.
fn learner_scores(learner: &mut dyn Learner, obs: &[f32], actions: &[f32]) -> candle_core::Result<[Option<Vec<f32>>; 2]> {
    Ok([learner.action_surprise(obs, actions)?, learner.critic_gap(obs, actions)?])
}

impl Calibration {
    /// Calibrates the agent's model on its replay buffer (none if it holds fewer than [`MIN_TRANSITIONS`]).
    /// Changes nothing of the agent: the policy's sampling is seeded per state and put back.
    pub fn build(agent: &mut OnlineAgent) -> candle_core::Result<Option<Calibration>> {
        Calibration::build_unless(agent, &|| false)
    }

    /// As [`Calibration::build`], abandoned (none) as soon as `stop()` says so, checked before each held-out
    /// state's action: a process asked to stop does not wait for the rest.
    pub fn build_unless(agent: &mut OnlineAgent, stop: &dyn Fn() -> bool) -> candle_core::Result<Option<Calibration>> {
        let n = agent.buffer.len();
        if n < MIN_TRANSITIONS {
            return Ok(None);
        }
        let obs_dim = agent.buffer.obs_dim();
        let mut order: Vec<usize> = (0..n).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(agent.env_steps ^ 0x554e_5355_5245));
        let m = REFERENCE_STATES.min(n / 2);
        let h = HELD_OUT_STATES.min(n - m);
        let state = |k: usize| agent.buffer.get(k).obs;
        let reference: Vec<f32> = order[..m].iter().flat_map(|&k| state(k)).collect();
        let held: Vec<f32> = order[m..m + h].iter().flat_map(|&k| state(k)).collect();
        let (mean, std) = moments(&reference, obs_dim);
        let mut cal = Calibration { obs_dim, mean, std, reference: Vec::new(), held_out: [None, None, None], model_step: agent.env_steps };
        cal.reference = cal.whiten_rows(&reference);
        let mut actions = Vec::with_capacity(h * agent.scale.dim());
        for s in held.chunks_exact(obs_dim) {
            if stop() {
                return Ok(None);
            }
            let obs: Vec<f64> = s.iter().map(|&x| x as f64).collect();
            actions.extend(agent.policy(&obs)?.action);
        }
        let [surprise, gap] = learner_scores(agent.learner.as_mut(), &held, &actions)?;
        let distance: Vec<f32> = held.chunks_exact(obs_dim).map(|s| cal.distance(s)).collect();
        for (slot, scores) in cal.held_out.iter_mut().zip([surprise, gap, Some(distance)]) {
            *slot = scores.map(|mut v| {
                v.sort_by(f32::total_cmp);
                v
            });
        }
        Ok(Some(cal))
    }

    /// The scores of `action` (normalised, as the learner chose it) in state `obs`, and their quantiles.
    pub fn assess(&self, learner: &mut dyn Learner, obs: &[f64], action: &[f32]) -> candle_core::Result<Assessment> {
        let s: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
        let [surprise, gap] = learner_scores(learner, &s, action)?;
        let first = |v: Option<Vec<f32>>| v.and_then(|v| v.first().copied());
        let scores = [first(surprise), first(gap), Some(self.distance(&s))];
        let mut out = Assessment { scores: [f64::NAN; 3], quantiles: [f64::NAN; 3] };
        for (i, score) in scores.into_iter().enumerate() {
            if let (Some(x), Some(held)) = (score, &self.held_out[i]) {
                out.scores[i] = x as f64;
                out.quantiles[i] = quantile(held, x);
            }
        }
        Ok(out)
    }

    /// Which scores this calibration holds (the learner's).
    pub fn scores(&self) -> Vec<Score> {
        Score::ALL.into_iter().filter(|s| self.held_out[s.index()].is_some()).collect()
    }

    /// The held-out states scored, and the reference states kept.
    pub fn sizes(&self) -> (usize, usize) {
        let held = self.held_out.iter().flatten().next().map_or(0, Vec::len);
        (held, self.reference.len() / self.obs_dim.max(1))
    }

    /// The held-out value of `score` at quantile `q` (for the start-up log and the docs' thresholds).
    pub fn value_at(&self, score: Score, q: f64) -> Option<f64> {
        let held = self.held_out[score.index()].as_ref()?;
        let i = ((q.clamp(0.0, 1.0) * held.len() as f64).ceil() as usize).clamp(1, held.len()) - 1;
        Some(held[i] as f64)
    }

    fn whiten_rows(&self, rows: &[f32]) -> Vec<f32> {
        rows.chunks_exact(self.obs_dim).flat_map(|r| r.iter().zip(&self.mean).zip(&self.std).map(|((x, m), s)| (x - m) / s)).collect()
    }

    /// The RMS whitened distance from `state` to the nearest reference state.
    fn distance(&self, state: &[f32]) -> f32 {
        let d = self.obs_dim;
        let w = self.whiten_rows(state);
        let best = self
            .reference
            .chunks_exact(d)
            .map(|r| r.iter().zip(&w).map(|(a, b)| (a - b) * (a - b)).sum::<f32>())
            .fold(f32::INFINITY, f32::min);
        (best / d as f32).sqrt()
    }

    /// The calibration as a safetensors file.
    pub fn to_bytes(&self) -> Vec<u8> {
        let d = self.obs_dim;
        let vec = |v: &[f32], shape: &[usize]| Tensor::from_slice(v, shape, &Device::Cpu).expect("shape fits");
        let mut tensors = vec![
            ("whiten.mean".to_string(), vec(&self.mean, &[d])),
            ("whiten.std".to_string(), vec(&self.std, &[d])),
            ("reference".to_string(), vec(&self.reference, &[self.reference.len() / d, d])),
        ];
        for s in Score::ALL {
            if let Some(held) = &self.held_out[s.index()] {
                tensors.push((format!("held_out.{}", s.name()), vec(held, &[held.len()])));
            }
        }
        let meta = serde_json::to_string(&Meta { format: FORMAT, model_step: self.model_step }).expect("serialises");
        let metadata: HashMap<String, String> = [(META.to_string(), meta)].into();
        safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(metadata)).expect("in-memory tensors serialise")
    }

    /// Reads [`Calibration::to_bytes`]'s file, checking every shape and value, for a model of `obs_dim`.
    pub fn from_bytes(bytes: &[u8], obs_dim: usize) -> Result<Calibration, UnsureError> {
        let corrupt = |r: String| UnsureError::Corrupt(r);
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
        let meta = meta.metadata().as_ref().and_then(|m| m.get(META)).ok_or_else(|| corrupt(format!("no {META} metadata")))?;
        let meta: Meta = serde_json::from_str(meta).map_err(|e| corrupt(format!("{META} metadata: {e}")))?;
        if meta.format != FORMAT {
            return Err(corrupt(format!("format {}, not {FORMAT}", meta.format)));
        }
        let model_step = meta.model_step;
        let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu).map_err(|e| corrupt(e.to_string()))?;
        let read = |name: &str| -> Result<Option<Vec<f32>>, UnsureError> {
            let Some(t) = tensors.get(name) else { return Ok(None) };
            let v = t.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(|e| corrupt(format!("{name}: {e}")))?;
            if v.iter().any(|x| !x.is_finite()) {
                return Err(corrupt(format!("{name} holds NaN or inf")));
            }
            Ok(Some(v))
        };
        let need = |name: &str| read(name)?.ok_or_else(|| corrupt(format!("no {name}")));
        let (mean, std, reference) = (need("whiten.mean")?, need("whiten.std")?, need("reference")?);
        if mean.len() != obs_dim || std.len() != obs_dim {
            return Err(UnsureError::Mismatch { made: mean.len(), model: obs_dim });
        }
        if reference.is_empty() || reference.len() % obs_dim != 0 || std.iter().any(|&s| s <= 0.0) {
            return Err(corrupt("reference states or whitening out of shape".into()));
        }
        let mut held_out = [None, None, None];
        for s in Score::ALL {
            held_out[s.index()] = read(&format!("held_out.{}", s.name()))?;
        }
        for held in held_out.iter().flatten() {
            if held.is_empty() || held.windows(2).any(|w| w[0] > w[1]) {
                return Err(corrupt("held-out scores are empty or not sorted".into()));
            }
        }
        if held_out[Score::StateDistance.index()].is_none() {
            return Err(corrupt("no held-out state distances".into()));
        }
        Ok(Calibration { obs_dim, mean, std, reference, held_out, model_step })
    }
}

/// Per-dimension mean and standard deviation (at least [`MIN_STD`]) of `rows`.
fn moments(rows: &[f32], d: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (rows.len() / d).max(1) as f64;
    let mut mean = vec![0.0f64; d];
    for r in rows.chunks_exact(d) {
        r.iter().zip(&mut mean).for_each(|(x, m)| *m += *x as f64 / n);
    }
    let mut var = vec![0.0f64; d];
    for r in rows.chunks_exact(d) {
        r.iter().zip(&mean).zip(&mut var).for_each(|((x, m), v)| *v += (*x as f64 - m).powi(2) / n);
    }
    (mean.iter().map(|&m| m as f32).collect(), var.iter().map(|&v| (v.sqrt() as f32).max(MIN_STD)).collect())
}

/// The fraction of `sorted` at or below `x`.
fn quantile(sorted: &[f32], x: f32) -> f64 {
    sorted.partition_point(|&v| v <= x) as f64 / sorted.len() as f64
}

/// What a serving agent does when its actions stay unsure: `--when-unsure`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum WhenUnsure {
    /// Computes no scores and publishes none (the unsure topic stays silent): for a stack that wants every
    /// microsecond, or a checkpoint without a calibration that should not be warned about.
    Off,
    /// Only says so (the unsure topic, /diagnostics, the log); acting goes on.
    Warn,
    /// Sends the last action again instead.
    Hold,
    /// Sends zero on every actuator instead.
    Zero,
}

/// When an action counts as unsure, and what is done about a run of them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnsureRule {
    pub when: WhenUnsure,
    /// An action is unsure when the watched quantile is at or past this.
    pub quantile: f64,
    /// Unsure actions in a row before the safe action replaces the policy's.
    pub after: u32,
    /// The score watched (none: the highest quantile of the learner's scores).
    pub score: Option<Score>,
}

impl UnsureRule {
    pub const DEFAULT_QUANTILE: f64 = 0.999;
    pub const DEFAULT_AFTER: u32 = 3;

    /// Refuses a rule that cannot be met or met always.
    pub fn check(&self) -> Result<(), String> {
        if !(self.quantile > 0.0 && self.quantile <= 1.0) {
            return Err(format!("--unsure-quantile is a quantile in (0, 1], not {}", self.quantile));
        }
        if self.after == 0 {
            return Err("--unsure-after counts unsure actions in a row: at least 1".into());
        }
        Ok(())
    }
}

/// What became of one assessed action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// The watched quantile.
    pub quantile: f64,
    pub unsure: bool,
    /// Unsure actions in a row, this one included.
    pub consecutive: u32,
    /// The safe action replaces the policy's.
    pub fallback: bool,
    /// This action started or ended a fallback (for the log).
    pub changed: bool,
}

/// Counts unsure actions in a row and says when the safe action takes over, and when the policy is back.
#[derive(Debug, Clone)]
pub struct UnsureGuard {
    pub rule: UnsureRule,
    consecutive: u32,
    falling_back: bool,
}

impl UnsureGuard {
    pub fn new(rule: UnsureRule) -> UnsureGuard {
        UnsureGuard { rule, consecutive: 0, falling_back: false }
    }

    pub fn judge(&mut self, a: &Assessment) -> Verdict {
        let quantile = a.quantile(self.rule.score);
        let unsure = quantile >= self.rule.quantile;
        self.consecutive = if unsure { self.consecutive.saturating_add(1) } else { 0 };
        let was = self.falling_back;
        self.falling_back = matches!(self.rule.when, WhenUnsure::Hold | WhenUnsure::Zero) && self.consecutive >= self.rule.after;
        Verdict { quantile, unsure, consecutive: self.consecutive, fallback: self.falling_back, changed: was != self.falling_back }
    }

    pub fn falling_back(&self) -> bool {
        self.falling_back
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::replay_buffer::Transition;
    use crate::agent::{build_learner, Algo};

    /// An untrained agent whose buffer holds states only in `[-1, 1]^obs_dim` near the origin.
    fn agent(algo: Algo, transitions: usize) -> OnlineAgent {
        let (obs_dim, act_dim) = (4, 2);
        let mut c = crate::test_support::point_config(16);
        for hidden in [&mut c.td3.hidden, &mut c.ddpg.hidden, &mut c.sac.hidden] {
            *hidden = vec![16];
        }
        c.common.buffer_size = 10_000;
        let learner = build_learner(algo, &c, obs_dim, act_dim, 7).unwrap();
        let mut a = OnlineAgent::new(learner, c.common_for(algo), obs_dim, &[-1.0; 2], &[1.0; 2], 7);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        use rand::Rng;
        for _ in 0..transitions {
            let obs: Vec<f32> = (0..obs_dim).map(|_| rng.random_range(-0.5f32..0.5)).collect();
            let action: Vec<f32> = (0..act_dim).map(|_| rng.random_range(-1f32..1.0)).collect();
            a.buffer.push(&Transition { next_obs: obs.clone(), obs, action, reward: 0.0, terminated: false, truncated: false });
        }
        a.env_steps = transitions as u64;
        a
    }

    fn assess(cal: &Calibration, agent: &mut OnlineAgent, obs: &[f64]) -> Assessment {
        let action = agent.policy(obs).unwrap().action;
        cal.assess(agent.learner.as_mut(), obs, &action).unwrap()
    }

    #[test]
    fn a_state_inside_the_buffer_scores_low_and_one_far_outside_past_the_threshold() {
        for algo in [Algo::Fql, Algo::Td3, Algo::Ddpg] {
            let mut a = agent(algo, 1500);
            let cal = Calibration::build(&mut a).unwrap().unwrap();
            let inside = assess(&cal, &mut a, &[0.1, -0.2, 0.0, 0.3]);
            let outside = assess(&cal, &mut a, &[40.0, -30.0, 25.0, 60.0]);
            let d = Score::StateDistance.index();
            assert!(inside.quantiles.iter().all(|q| q.is_nan() || *q < UnsureRule::DEFAULT_QUANTILE), "{algo}: inside at {:?}", inside);
            assert_eq!(outside.quantiles[d], 1.0, "{algo}: outside at {:?}", outside);
            assert!(outside.scores[d] > 10.0 * inside.scores[d].max(0.01));
            assert!(outside.quantile(None) >= UnsureRule::DEFAULT_QUANTILE);
            // Which scores each learner has: the cVAE's for FQL only, the critics' gap for twin critics.
            let has = |s: Score| !inside.scores[s.index()].is_nan();
            assert_eq!((has(Score::ActionSurprise), has(Score::CriticGap)), (algo == Algo::Fql, algo != Algo::Ddpg), "{algo}");
            assert_eq!(cal.scores().len(), 1 + has(Score::ActionSurprise) as usize + has(Score::CriticGap) as usize);
        }
    }

    #[test]
    fn quantiles_are_monotone_and_calibration_changes_nothing_of_the_agent() {
        let mut a = agent(Algo::Fql, 600);
        let before = (a.learner.rng_state(), a.rng_state(), a.policy(&[0.1, 0.1, 0.1, 0.1]).unwrap());
        let cal = Calibration::build(&mut a).unwrap().unwrap();
        assert_eq!((a.learner.rng_state(), a.rng_state(), a.policy(&[0.1, 0.1, 0.1, 0.1]).unwrap()), before);
        assert_eq!(cal.sizes(), (300, 300));
        let mut last = [0.0f64; 3];
        for k in 0..60 {
            let r = k as f64 * 0.1;
            let q = assess(&cal, &mut a, &[r, r, -r, r]).quantiles;
            // Along a ray out of the buffer the distance only grows, and so does its quantile.
            let d = Score::StateDistance.index();
            assert!(q[d] >= last[d] - 1e-12 || k < 6, "step {k}: {q:?} after {last:?}");
            last = q;
        }
        for s in cal.scores() {
            let held = cal.held_out[s.index()].as_ref().unwrap();
            let qs: Vec<f64> = held.iter().map(|&x| quantile(held, x)).collect();
            assert!(qs.windows(2).all(|w| w[0] <= w[1]), "{s:?}");
            assert_eq!(quantile(held, f32::INFINITY), 1.0);
            assert_eq!(quantile(held, held[0] - 1.0), 0.0);
            assert!(cal.value_at(s, 0.5).unwrap() <= cal.value_at(s, 0.999).unwrap());
        }
        // The same model and buffer calibrate to the same bytes.
        assert_eq!(Calibration::build(&mut a).unwrap().unwrap().to_bytes(), cal.to_bytes());
    }

    #[test]
    fn a_small_buffer_calibrates_nothing_and_files_round_trip_or_are_refused() {
        assert!(Calibration::build(&mut agent(Algo::Td3, MIN_TRANSITIONS - 1)).unwrap().is_none());
        let mut a = agent(Algo::Td3, 400);
        let cal = Calibration::build(&mut a).unwrap().unwrap();
        let bytes = cal.to_bytes();
        assert_eq!(Calibration::from_bytes(&bytes, 4).unwrap(), cal);
        assert!(matches!(Calibration::from_bytes(&bytes, 5), Err(UnsureError::Mismatch { made: 4, model: 5 })));
        let err = Calibration::from_bytes(&bytes[..bytes.len() / 2], 4).unwrap_err().to_string();
        assert!(err.contains("corrupt"), "{err}");
        assert!(Calibration::from_bytes(b"not a calibration", 4).is_err());
    }

    #[test]
    fn a_calibration_told_to_stop_midway_gives_up_and_the_next_one_is_whole() {
        let mut a = agent(Algo::Td3, 400);
        let whole = Calibration::build(&mut a).unwrap().unwrap();
        let asked = std::cell::Cell::new(0);
        let stop_at_the_tenth = || {
            asked.set(asked.get() + 1);
            asked.get() > 10
        };
        assert!(Calibration::build_unless(&mut a, &stop_at_the_tenth).unwrap().is_none());
        assert_eq!(asked.get(), 11, "asked before each held-out state, and no more once told");
        // Giving up changed nothing of the agent: the next calibration is the same bytes.
        assert_eq!(Calibration::build(&mut a).unwrap().unwrap().to_bytes(), whole.to_bytes());
    }

    #[test]
    fn the_guard_falls_back_after_n_unsure_actions_and_resumes_when_they_pass() {
        let rule = UnsureRule { when: WhenUnsure::Hold, quantile: 0.99, after: 3, score: None };
        let mut g = UnsureGuard::new(rule);
        let at = |q: f64| Assessment { scores: [f64::NAN, 1.0, 1.0], quantiles: [f64::NAN, 0.1, q] };
        let seen: Vec<(bool, u32, bool)> = [0.5, 0.995, 1.0, 0.999, 1.0, 0.2, 0.995].iter().map(|&q| {
            let v = g.judge(&at(q));
            (v.unsure, v.consecutive, v.fallback)
        }).collect();
        assert_eq!(seen, [(false, 0, false), (true, 1, false), (true, 2, false), (true, 3, true), (true, 4, true), (false, 0, false), (true, 1, false)]);
        // One score watched: the others do not count; warn never falls back.
        let mut only_gap = UnsureGuard::new(UnsureRule { score: Some(Score::CriticGap), ..rule });
        assert!(!(0..5).any(|_| only_gap.judge(&at(1.0)).unsure));
        let mut warn = UnsureGuard::new(UnsureRule { when: WhenUnsure::Warn, after: 1, ..rule });
        assert!((0..5).all(|_| { let v = warn.judge(&at(1.0)); v.unsure && !v.fallback }));
        assert!(UnsureRule { quantile: 0.0, ..rule }.check().is_err());
        assert!(UnsureRule { quantile: 1.5, ..rule }.check().is_err());
        assert!(UnsureRule { after: 0, ..rule }.check().is_err());
        assert!(rule.check().is_ok());
    }
}
