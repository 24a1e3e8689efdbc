//! The reset seeds of every episode: training episodes derive theirs from the run's seed and their index
//! (the in-process trainer and `fql_sim` alike), evaluation episodes use fixed ones (algorithm §7).

/// Reset seeds of the evaluation episodes: fixed, and far from the training episodes' derived seeds.
pub const EVAL_SEED_BASE: u64 = 0xE7A1_0000;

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
