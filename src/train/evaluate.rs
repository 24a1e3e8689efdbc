//! The evaluation protocol of algorithm §7: episodes on a separate environment with fixed reset seeds, the policy
//! acting without noise, scored by undiscounted return to termination or the time limit.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::envs::{play_episode, Episode, Task, TaskState};
use crate::telemetry::{CriticError, Friction};

use crate::agent::online_agent::OnlineAgent;

use crate::envs::seeds::EVAL_SEED_BASE;

/// What an evaluation looks at besides its returns.
pub struct Watch<'a> {
    /// Called after each step of the first `draw_episodes` episodes (the viewer draws the robot).
    pub on_frame: &'a mut dyn FnMut(&dyn Task),
    pub draw_episodes: usize,
    /// States to keep, drawn uniformly from all the evaluation's states (for the friction diagnostic).
    pub keep_states: usize,
    /// Seeds the draw of the kept states.
    pub seed: u64,
}

/// `episodes` evaluation episodes of the agent (return and length of each), acting as
/// [`OnlineAgent::policy`] does (as served, and without touching the learner's random stream), also drawing
/// frames and keeping states as `watch` asks. The states are taken before each action, so each is a state the
/// policy acted in.
pub fn evaluate_watched(agent: &mut OnlineAgent, env: &mut dyn Task, episodes: usize, watch: Watch<'_>) -> anyhow::Result<(Vec<Episode>, Vec<TaskState>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(watch.seed);
    let (mut kept, mut seen) = (Vec::new(), 0usize);
    let mut played = Vec::with_capacity(episodes);
    for i in 0..episodes {
        let policy = |task: &dyn Task, obs: &[f64]| -> anyhow::Result<Vec<f64>> {
            if watch.keep_states > 0 {
                // Reservoir sampling: every state is kept with the same probability.
                seen += 1;
                if kept.len() < watch.keep_states {
                    kept.push(task.save_state());
                } else {
                    let j = rng.random_range(0..seen);
                    if j < watch.keep_states {
                        kept[j] = task.save_state();
                    }
                }
            }
            Ok(agent.policy(obs)?.env_action)
        };
        let draw = i < watch.draw_episodes;
        let on_frame = &mut *watch.on_frame;
        played.push(play_episode(env, EVAL_SEED_BASE + i as u64, policy, |task| if draw { on_frame(task) })?);
    }
    Ok((played, kept))
}

/// The diagnostics of algorithm §8 at `states`: for each, `Q1` of the policy's action (and, for FQL, of its
/// critic-chosen background vector) against the true discounted return of executing that action, then
/// following the policy for the rest of `horizon` steps and bootstrapping with `γ^H Q1(s_H, π(s_H))`
/// (no bootstrap past a termination). The critic's error is measured for every learner; the friction
/// angle only for one with background vectors. None without states.
///
/// The policy acts as in evaluation ([`OnlineAgent::policy`]), so the diagnostics do not change training.
pub fn critic_diagnostics(agent: &mut OnlineAgent, env: &mut dyn Task, states: &[TaskState], horizon: usize) -> anyhow::Result<(Option<CriticError>, Option<Friction>)> {
    if states.is_empty() {
        return Ok((None, None));
    }
    let gamma = agent.common.gamma;
    let (mut bias, mut gap_h, mut true_return, mut gap_b, mut has_background) = (0.0, 0.0, 0.0, 0.0, true);
    for st in states {
        let obs = crate::agent::online_agent::to_f32(&st.obs);
        let d = agent.policy(&st.obs)?;
        // A learner without background vectors answers None at once (the trait's default).
        let background = agent.learner.background(&obs, &d.action)?;
        has_background &= background.is_some();
        let q_v = match &background {
            Some(v) => Some((agent.learner.q1(&obs, v)?[0] as f64, agent.scale.to_env(v))),
            None => None,
        };
        let q_a = d.q.unwrap_or(f32::NAN) as f64;
        let g_a = discounted_return(agent, env, st, &d.env_action, horizon, gamma)?;
        bias += q_a - g_a;
        gap_h += (q_a - g_a).abs();
        true_return += g_a;
        if let Some((q_v, v_env)) = q_v {
            gap_b += (q_v - discounted_return(agent, env, st, &v_env, horizon, gamma)?).abs();
        }
    }
    let n = states.len() as f64;
    let critic = CriticError { bias: bias / n, abs: gap_h / n, true_return: true_return / n, states: states.len() };
    let (e_b, e_h) = (gap_b / n, gap_h / n);
    let friction = has_background.then(|| Friction { e_b, e_h, theta: e_b.atan2(e_h), states: states.len() });
    Ok((Some(critic), friction))
}

/// The return of `first` at `state`, then the policy, over `horizon` steps, bootstrapped with `Q1`.
fn discounted_return(agent: &mut OnlineAgent, env: &mut dyn Task, state: &TaskState, first: &[f64], horizon: usize, gamma: f64) -> anyhow::Result<f64> {
    env.restore_state(state)?;
    let (mut ret, mut discount) = (0.0, 1.0);
    let mut action = first.to_vec();
    for _ in 0..horizon {
        let s = env.step(&action)?;
        ret += discount * s.reward;
        discount *= gamma;
        if s.terminated {
            return Ok(ret);
        }
        let d = agent.policy(&s.obs)?;
        if s.truncated {
            // The time limit is not the task's end: the critic values what lies beyond it.
            return Ok(ret + discount * d.q.unwrap_or(0.0) as f64);
        }
        action = d.env_action;
    }
    let d = agent.policy(&env.save_state().obs)?;
    Ok(ret + discount * d.q.unwrap_or(0.0) as f64)
}

/// `episodes` evaluation episodes of any policy (observation -> environment action): the same
/// seeds and scoring for a learner and for the baselines it is compared with.
pub fn evaluate_policy(
    env: &mut dyn Task,
    episodes: usize,
    mut policy: impl FnMut(&[f64]) -> anyhow::Result<Vec<f64>>,
) -> anyhow::Result<Vec<Episode>> {
    (0..episodes as u64).map(|i| play_episode(env, EVAL_SEED_BASE + i, |_, obs| policy(obs), |_| {})).collect()
}
