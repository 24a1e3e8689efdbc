//! The config a run starts from: a TOML file the user names, else the task's shipped `config/<task>.toml`,
//! then `section.key=value` overrides. (The learners' `Config` only parses and checks text; reading files is
//! this layer's job.)

use std::path::Path;

use crate::agent::config::{Config, ConfigError};
use crate::agent::Algo;
use crate::envs::TaskRecord;

/// The config a run of `algo` on `task` uses: `file` if given, else the shipped one, then the overrides; an
/// override the learner would not read is refused.
pub fn run_config(task: &str, algo: Algo, file: Option<&Path>, overrides: &[String]) -> Result<Config, ConfigError> {
    Config::check_overrides_for(algo, overrides)?;
    match file {
        Some(path) => load(path, overrides),
        None => Config::for_task_named(task, overrides),
    }
}

/// The config file at `path` with the overrides applied.
pub fn load(path: &Path, overrides: &[String]) -> Result<Config, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.display().to_string(), source })?;
    Config::parse(&text, &path.display().to_string(), overrides)
}

/// What a resume was given that a new run takes, each compared with the run's own: the task, the learner,
/// the config file and overrides, the precision. Giving them again is how "the same command resumes"
/// (`launch_scripts/train.sh TASK --algo td3 --set ...` a second time) works; each that differs is refused by
/// name, since a resumed run keeps what it was made with.
#[derive(Debug, Clone, Default)]
pub struct GivenAgain<'a> {
    /// The task given again, opened (its record compared with the run's).
    pub task: Option<TaskRecord>,
    pub algo: Option<Algo>,
    pub file: Option<&'a Path>,
    pub overrides: &'a [String],
    pub precision: Option<crate::nn::matmul::PrecisionSetting>,
}

/// Accepts `given` for the run in `dir` where it equals the run's own settings, else refuses naming each
/// difference (`fql.beta 5.0 -> 2.0`).
pub fn check_given_again(dir: &Path, given: &GivenAgain<'_>) -> anyhow::Result<()> {
    let info = super::run_dir::RunInfo::load(dir)?;
    let refuse = |what: String| anyhow::anyhow!("{what}: {} keeps what it was made with (start a new run for another: --move-aside, or another --out)", dir.display());
    if let Some(t) = &given.task {
        if let Err(d) = info.task_record()?.check_same(t) {
            return Err(refuse(format!("--env {t}: {d}")));
        }
    }
    let task = info.task.as_str();
    if let Some(a) = given.algo.filter(|&a| a != info.algo) {
        return Err(refuse(format!("--algo {a}: the run is a {} run", info.algo)));
    }
    if given.file.is_none() && given.overrides.is_empty() && given.precision.is_none() {
        return Ok(());
    }
    let path = dir.join(super::run_dir::CONFIG_FILE);
    let own = load(&path, &[])?;
    // Without a file or overrides given again, what the run was made with stands but for the precision.
    let mut asked = if given.file.is_none() && given.overrides.is_empty() { own.clone() } else { run_config(task, info.algo, given.file, given.overrides)? };
    match given.precision {
        Some(p) => asked.common.precision = p,
        // `--precision` not given again: the run's own stands, whatever the file says.
        None => asked.common.precision = own.common.precision,
    }
    let changed = differences(&own, &asked);
    if changed.is_empty() {
        return Ok(());
    }
    Err(refuse(format!("--config/--set/--precision would change {}", changed.join(", "))))
}

/// Every `section.key` whose value differs between two configs, as `key old -> new`.
pub fn differences(a: &Config, b: &Config) -> Vec<String> {
    fn leaves(prefix: &str, v: &toml::Value, out: &mut std::collections::BTreeMap<String, String>) {
        match v {
            toml::Value::Table(t) => {
                for (k, v) in t {
                    leaves(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out);
                }
            }
            other => {
                out.insert(prefix.to_string(), other.to_string());
            }
        }
    }
    let flat = |c: &Config| {
        let mut m = std::collections::BTreeMap::new();
        leaves("", &toml::Value::try_from(c).expect("a config always serialises"), &mut m);
        m
    };
    let (x, y) = (flat(a), flat(b));
    let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
    let none = "(none)".to_string();
    keys.into_iter()
        .filter(|k| x.get(*k) != y.get(*k))
        .map(|k| format!("{k} {} -> {}", x.get(k).unwrap_or(&none), y.get(k).unwrap_or(&none)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::{TaskChoice, TaskId};

    #[test]
    fn a_named_file_replaces_the_shipped_config_and_a_missing_one_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mine.toml");
        let shipped = Config::for_task(TaskId::Hopper);
        let mut mine = shipped.clone();
        mine.fql.beta = 0.5;
        std::fs::write(&path, mine.to_toml()).unwrap();
        let read = run_config("Hopper-v4", Algo::Fql, Some(&path), &[]).unwrap();
        assert_eq!(read, mine);
        let overridden = run_config("Hopper-v4", Algo::Fql, None, &["fql.beta=0.5".into()]).unwrap();
        assert_eq!(overridden, mine);
        assert_eq!(run_config("Hopper-v4", Algo::Fql, None, &[]).unwrap(), shipped);
        let e = run_config("Hopper-v4", Algo::Fql, Some(Path::new("/nonexistent.toml")), &[]).unwrap_err().to_string();
        assert!(e.contains("cannot read config /nonexistent.toml"), "{e}");
        std::fs::write(&path, "[common\n").unwrap();
        assert!(load(&path, &[]).unwrap_err().to_string().contains("mine.toml"));
    }

    #[test]
    fn an_override_the_learner_does_not_read_is_refused_naming_the_one_it_does() {
        let refused = |algo: Algo, o: &str| run_config("Hopper-v4", algo, None, &[o.to_string()]).unwrap_err().to_string();
        let e = refused(Algo::Td3, "common.learning_starts=1000");
        assert!(e.contains("td3.learning_starts"), "{e}");
        assert!(refused(Algo::Ddpg, "common.exploration_noise=0.2").contains("ddpg.exploration_noise"));
        assert!(refused(Algo::Sac, "common.exploration_noise=0.2").contains("stochastic policy"));
        assert!(refused(Algo::Fql, "td3.tau=0.01").contains("td3 learner"));
        assert!(refused(Algo::Sac, "fql.beta=2").contains("fql learner"));
        assert!(refused(Algo::Td3, "telemetry.histogram_bins=10").contains("only FQL"));
        // What each learner reads is taken, and takes effect.
        let td3 = run_config("Hopper-v4", Algo::Td3, None, &["td3.learning_starts=1000".into(), "common.gamma=0.98".into()]).unwrap();
        assert_eq!((td3.common_for(Algo::Td3).learning_starts, td3.common.gamma), (1000, 0.98));
        let fql = run_config("Hopper-v4", Algo::Fql, None, &["common.learning_starts=1000".into(), "fql.beta=2".into()]).unwrap();
        assert_eq!((fql.common_for(Algo::Fql).learning_starts, fql.fql.beta), (1000, 2.0));
    }

    #[test]
    fn settings_given_again_on_resume_are_taken_when_they_are_the_runs_own_and_refused_by_name_otherwise() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path();
        let overrides = vec!["td3.learning_starts=1000".to_string()];
        let own = run_config("Hopper-v4", Algo::Td3, None, &overrides).unwrap();
        std::fs::write(run.join(super::super::run_dir::CONFIG_FILE), own.to_toml()).unwrap();
        super::super::run_dir::RunInfo::new(Algo::Td3, "Hopper-v4", 0, 3000, 1).save(run).unwrap();
        let again = |g: GivenAgain<'_>| check_given_again(run, &g);
        let hopper = TaskChoice::Shipped(TaskId::Hopper).record().unwrap();
        // Nothing, or exactly what the run was made with: accepted.
        again(GivenAgain::default()).unwrap();
        again(GivenAgain { task: Some(hopper.clone()), algo: Some(Algo::Td3), overrides: &overrides, ..Default::default() }).unwrap();
        let file = run.join("same.toml");
        std::fs::write(&file, own.to_toml()).unwrap();
        again(GivenAgain { file: Some(&file), ..Default::default() }).unwrap();
        // Anything else: refused, naming what would change.
        let e = again(GivenAgain { overrides: &["td3.learning_starts=2000".to_string()], ..Default::default() }).unwrap_err().to_string();
        assert!(e.contains("td3.learning_starts 1000 -> 2000") && e.contains("keeps what it was made with"), "{e}");
        let e = again(GivenAgain { algo: Some(Algo::Sac), ..Default::default() }).unwrap_err().to_string();
        assert!(e.contains("--algo sac: the run is a td3 run"), "{e}");
        let e = again(GivenAgain { task: Some(TaskChoice::Shipped(TaskId::Walker2d).record().unwrap()), ..Default::default() }).unwrap_err().to_string();
        assert!(e.contains("--env Walker2d-v4: it was trained on Hopper-v4, not Walker2d-v4"), "{e}");
        let e = again(GivenAgain { precision: Some(crate::nn::matmul::PrecisionSetting::F32), ..Default::default() }).unwrap_err().to_string();
        assert!(e.contains("common.precision \"auto\" -> \"f32\"") && !e.contains("learning_starts"), "{e}");
        // The shipped config without the run's override is another config.
        let e = again(GivenAgain { overrides: &["common.gamma=0.99".to_string()], ..Default::default() }).unwrap_err().to_string();
        assert!(e.contains("td3.learning_starts 1000 -> 25000") && !e.contains("gamma"), "{e}");
    }
}
