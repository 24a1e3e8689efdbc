//! The config a run starts from: a TOML file the user names, else the task's shipped `config/<task>.toml`,
//! then `section.key=value` overrides. (The learners' `Config` only parses and checks text; reading files is
//! this layer's job.)

use std::path::Path;

use crate::agent::config::{Config, ConfigError};
use crate::agent::Algo;
use crate::envs::TaskId;

/// The config a run of `algo` on `task` uses: `file` if given, else the shipped one, then the overrides; an
/// override the learner would not read is refused.
pub fn run_config(task: TaskId, algo: Algo, file: Option<&Path>, overrides: &[String]) -> Result<Config, ConfigError> {
    Config::check_overrides_for(algo, overrides)?;
    match file {
        Some(path) => load(path, overrides),
        None => Config::for_task_with(task, overrides),
    }
}

/// The config file at `path` with the overrides applied.
pub fn load(path: &Path, overrides: &[String]) -> Result<Config, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.display().to_string(), source })?;
    Config::parse(&text, &path.display().to_string(), overrides)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_named_file_replaces_the_shipped_config_and_a_missing_one_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mine.toml");
        let shipped = Config::for_task(TaskId::Hopper);
        let mut mine = shipped.clone();
        mine.fql.beta = 0.5;
        std::fs::write(&path, mine.to_toml()).unwrap();
        let read = run_config(TaskId::Hopper, Algo::Fql, Some(&path), &[]).unwrap();
        assert_eq!(read, mine);
        let overridden = run_config(TaskId::Hopper, Algo::Fql, None, &["fql.beta=0.5".into()]).unwrap();
        assert_eq!(overridden, mine);
        assert_eq!(run_config(TaskId::Hopper, Algo::Fql, None, &[]).unwrap(), shipped);
        let e = run_config(TaskId::Hopper, Algo::Fql, Some(Path::new("/nonexistent.toml")), &[]).unwrap_err().to_string();
        assert!(e.contains("cannot read config /nonexistent.toml"), "{e}");
        std::fs::write(&path, "[common\n").unwrap();
        assert!(load(&path, &[]).unwrap_err().to_string().contains("mine.toml"));
    }

    #[test]
    fn an_override_the_learner_does_not_read_is_refused_naming_the_one_it_does() {
        let refused = |algo: Algo, o: &str| run_config(TaskId::Hopper, algo, None, &[o.to_string()]).unwrap_err().to_string();
        let e = refused(Algo::Td3, "common.learning_starts=1000");
        assert!(e.contains("td3.learning_starts"), "{e}");
        assert!(refused(Algo::Ddpg, "common.exploration_noise=0.2").contains("ddpg.exploration_noise"));
        assert!(refused(Algo::Sac, "common.exploration_noise=0.2").contains("stochastic policy"));
        assert!(refused(Algo::Fql, "td3.tau=0.01").contains("td3 learner"));
        assert!(refused(Algo::Sac, "fql.beta=2").contains("fql learner"));
        assert!(refused(Algo::Td3, "telemetry.histogram_bins=10").contains("only FQL"));
        // What each learner reads is taken, and takes effect.
        let td3 = run_config(TaskId::Hopper, Algo::Td3, None, &["td3.learning_starts=1000".into(), "common.gamma=0.98".into()]).unwrap();
        assert_eq!((td3.common_for(Algo::Td3).learning_starts, td3.common.gamma), (1000, 0.98));
        let fql = run_config(TaskId::Hopper, Algo::Fql, None, &["common.learning_starts=1000".into(), "fql.beta=2".into()]).unwrap();
        assert_eq!((fql.common_for(Algo::Fql).learning_starts, fql.fql.beta), (1000, 2.0));
    }
}
