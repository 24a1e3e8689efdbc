//! The evaluation protocol of spec §7: episodes on a separate environment with fixed reset seeds, the policy
//! acting without noise, scored by undiscounted return to termination or the time limit.

use crate::envs::Task;

use super::agent::OnlineAgent;

/// Reset seeds of the evaluation episodes: fixed, and far from the training episodes' derived seeds.
pub const EVAL_SEED_BASE: u64 = 0xE7A1_0000;

/// Returns of `episodes` evaluation episodes of the agent.
pub fn evaluate(agent: &mut OnlineAgent, env: &mut dyn Task, episodes: usize) -> anyhow::Result<Vec<f64>> {
    evaluate_policy(env, episodes, |obs| Ok(agent.act(obs, false)?.env_action))
}

/// Returns of `episodes` evaluation episodes of any policy (observation -> environment action): the same
/// seeds and scoring for a learner and for the baselines it is compared with.
pub fn evaluate_policy(
    env: &mut dyn Task,
    episodes: usize,
    mut policy: impl FnMut(&[f64]) -> anyhow::Result<Vec<f64>>,
) -> anyhow::Result<Vec<f64>> {
    (0..episodes as u64)
        .map(|i| {
            let mut obs = env.reset(EVAL_SEED_BASE + i)?;
            let mut ret = 0.0;
            loop {
                let s = env.step(&policy(&obs)?)?;
                ret += s.reward;
                obs = s.obs;
                if s.terminated || s.truncated {
                    return Ok(ret);
                }
            }
        })
        .collect()
}

/// The seed of training episode `episode` of a run: derived from both, so no two episodes share one.
pub fn episode_seed(run_seed: u64, episode: u64) -> u64 {
    splitmix64(splitmix64(run_seed) ^ splitmix64(episode.wrapping_add(0x9E37_79B9)))
}

fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_seeds_differ_across_episodes_and_runs_and_miss_the_eval_seeds() {
        let mut seen = std::collections::HashSet::new();
        for run in 0..10 {
            for ep in 0..1000 {
                let s = episode_seed(run, ep);
                assert!(seen.insert(s), "repeated seed");
                assert!(!(EVAL_SEED_BASE..EVAL_SEED_BASE + 1000).contains(&s));
            }
        }
    }
}
