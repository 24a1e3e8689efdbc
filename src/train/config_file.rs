//! The config a run starts from: a TOML file the user names, else the task's shipped `config/<task>.toml`,
//! then `section.key=value` overrides. (The learners' `Config` only parses and checks text; reading files is
//! this layer's job.)

use std::path::Path;

use crate::agent::config::{Config, ConfigError};
use crate::envs::TaskId;

/// The config a run of `task` uses: `file` if given, else the shipped one, then the overrides.
pub fn run_config(task: TaskId, file: Option<&Path>, overrides: &[String]) -> Result<Config, ConfigError> {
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
        let read = run_config(TaskId::Hopper, Some(&path), &[]).unwrap();
        assert_eq!(read, mine);
        let overridden = run_config(TaskId::Hopper, None, &["fql.beta=0.5".into()]).unwrap();
        assert_eq!(overridden, mine);
        assert_eq!(run_config(TaskId::Hopper, None, &[]).unwrap(), shipped);
        let e = run_config(TaskId::Hopper, Some(Path::new("/nonexistent.toml")), &[]).unwrap_err().to_string();
        assert!(e.contains("cannot read config /nonexistent.toml"), "{e}");
        std::fs::write(&path, "[common\n").unwrap();
        assert!(load(&path, &[]).unwrap_err().to_string().contains("mine.toml"));
    }
}
