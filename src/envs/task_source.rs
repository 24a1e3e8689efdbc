//! Where a task comes from: as a command names it ([`TaskChoice`]: a shipped name or a task file's path),
//! and as a run and a checkpoint keep it ([`TaskRecord`]: the task file's text and its compiled model's
//! hash), so that a run reopens its own task wherever its file went, and a task that is not the one trained
//! on is refused with the difference named.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::task_file::TaskDef;
use super::{EnvError, GymTask, TaskId, TaskOptions};
use crate::mujoco::Model;

/// A task as a command names it: a shipped one by its name (`Hopper-v4`), or a task file by its path
/// (`robot.toml`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TaskChoice {
    Shipped(TaskId),
    File(PathBuf),
}

impl FromStr for TaskChoice {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        match s.parse::<TaskId>() {
            Ok(id) => Ok(TaskChoice::Shipped(id)),
            Err(_) if s.ends_with(".toml") => Ok(TaskChoice::File(PathBuf::from(s))),
            Err(e) => Err(e),
        }
    }
}

impl std::fmt::Display for TaskChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TaskChoice::Shipped(id) => write!(f, "{id}"),
            TaskChoice::File(p) => write!(f, "{}", p.display()),
        }
    }
}

impl TaskChoice {
    pub fn open(&self, options: TaskOptions) -> Result<GymTask, EnvError> {
        match self {
            TaskChoice::Shipped(id) => GymTask::new(*id, options),
            TaskChoice::File(path) => GymTask::from_file(path, options),
        }
    }

    /// The task as a run records it (the task opened once, for its model's hash).
    pub fn record(&self) -> Result<TaskRecord, EnvError> {
        Ok(self.open(TaskOptions::default())?.record().clone())
    }
}

/// A task as `run.json` and a checkpoint's manifest keep it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskRecord {
    /// The task's name (a task file's `name`).
    pub name: String,
    /// A task file: where it was read (an absolute path; its model is found relative to it) and its text as
    /// read. None for a shipped task, whose file is part of the build.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub text: Option<String>,
    /// SHA-256 of the compiled model (MuJoCo's binary MJB), hex.
    pub model_sha256: String,
}

/// A task file's path as read, else the shipped task's name: how a command gives it (`--env`).
impl std::fmt::Display for TaskRecord {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.file {
            Some(p) => write!(f, "{}", p.display()),
            None => f.pad(&self.name),
        }
    }
}

/// The SHA-256 of a compiled model, hex.
pub fn model_sha256(model: &Model) -> String {
    Sha256::digest(model.to_mjb()).iter().map(|b| format!("{b:02x}")).collect()
}

impl TaskRecord {
    /// The task this record names, built again: a shipped one by name, a task file from its recorded text
    /// with its model found where the file was. The model must still compile to the recorded hash.
    pub fn open(&self, options: TaskOptions) -> Result<GymTask, EnvError> {
        let task = match (&self.file, &self.text) {
            (Some(file), Some(text)) => GymTask::from_text(text, file, options)?,
            _ => GymTask::new(self.name.parse()?, options)?,
        };
        let now = &task.record().model_sha256;
        if now != &self.model_sha256 {
            return Err(EnvError::Unsupported(format!("task {}: {}", self.name, model_changed(&self.model_sha256, now, self.file.as_deref()))));
        }
        Ok(task)
    }

    /// The task file's text: the recorded one, or the shipped file of a shipped task.
    fn def_text(&self) -> Option<&str> {
        self.text.as_deref().or_else(|| TaskDef::shipped_text(&self.name))
    }

    /// What differs between the task trained on (`self`) and the one given (`given`), each as a short
    /// phrase (`observation [...] -> [...]`, `model compiles to ...`); empty when they are the same task.
    /// Task files are compared by content (comments and layout aside).
    pub fn differences(&self, given: &TaskRecord) -> Vec<String> {
        let mut out = Vec::new();
        if self.name != given.name {
            out.push(format!("name {} -> {}", self.name, given.name));
        }
        if let (Some(a), Some(b)) = (self.def_text(), given.def_text()) {
            out.extend(key_differences(a, b));
        }
        if self.model_sha256 != given.model_sha256 {
            out.push(model_changed(&self.model_sha256, &given.model_sha256, given.file.as_deref()));
        }
        out
    }

    /// Refuses `given` unless it is the task trained on: another task by name, the same task with each
    /// difference named.
    pub fn check_same(&self, given: &TaskRecord) -> Result<(), String> {
        if self.name != given.name {
            return Err(format!("it was trained on {}, not {}", self.name, given.name));
        }
        let d = self.differences(given);
        if d.is_empty() {
            return Ok(());
        }
        Err(format!("it was trained on task {} as it was then, and {given} differs: {}", self.name, d.join("; ")))
    }
}

fn model_changed(trained: &str, now: &str, file: Option<&Path>) -> String {
    let short = |h: &str| h.chars().take(12).collect::<String>();
    let whose = file.map_or(String::new(), |f| format!(" (the model of {})", f.display()));
    format!("the model compiled to sha256 {}… when trained, it now compiles to {}…{whose}", short(trained), short(now))
}

/// Each top-level key (and `section.key`) whose value differs between two task files' texts.
fn key_differences(a: &str, b: &str) -> Vec<String> {
    fn leaves(prefix: &str, v: &toml::Value, out: &mut BTreeMap<String, String>) {
        match v {
            toml::Value::Table(t) => t.iter().for_each(|(k, v)| leaves(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out)),
            // Element by element (`reward[2].weight`), so that a change names the one value that changed.
            toml::Value::Array(a) if a.iter().all(toml::Value::is_table) => a.iter().enumerate().for_each(|(i, v)| leaves(&format!("{prefix}[{i}]"), v, out)),
            other => {
                out.insert(prefix.to_string(), other.to_string());
            }
        }
    }
    let flat = |text: &str| {
        let mut m = BTreeMap::new();
        if let Ok(t) = text.parse::<toml::Table>() {
            leaves("", &toml::Value::Table(t), &mut m);
        }
        m
    };
    let (x, y) = (flat(a), flat(b));
    let none = "(none)".to_string();
    let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).filter(|k| k.as_str() != "name").collect();
    let shown = |v: &String| if v.chars().count() > 120 { format!("{}…", v.chars().take(120).collect::<String>()) } else { v.clone() };
    keys.into_iter()
        .filter(|k| x.get(*k) != y.get(*k))
        .map(|k| format!("{k} {} -> {}", shown(x.get(k).unwrap_or(&none)), shown(y.get(k).unwrap_or(&none))))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_task(dir: &Path, name: &str, obs: &str, body_size: &str) -> PathBuf {
        std::fs::write(dir.join("arm.xml"), format!(r#"<mujoco><worldbody><body name="link"><joint name="j" type="hinge" axis="0 0 1"/>
            <geom type="capsule" size="{body_size}" fromto="0 0 0 0.5 0 0"/></body></worldbody>
            <actuator><motor joint="j" ctrlrange="-1 1" ctrllimited="true"/></actuator></mujoco>"#)).unwrap();
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(&path, format!("name = \"{name}\"\n[model]\nfile = \"arm.xml\"\nframe_skip = 2\n{obs}\n[[reward]]\nterm = \"control_cost\"\nweight = 0.1\n[reset]\nnoise = 0.01\n")).unwrap();
        path
    }

    const QPOS_QVEL: &str = "[[observation]]\npart = \"qpos\"\n[[observation]]\npart = \"qvel\"\n";

    #[test]
    fn a_task_file_reopens_from_its_record_after_the_file_is_gone() {
        let dir = tempfile::tempdir().unwrap();
        let path = write_task(dir.path(), "Arm", QPOS_QVEL, "0.05");
        let record = TaskChoice::File(path.clone()).record().unwrap();
        assert_eq!(record.name, "Arm");
        assert!(record.file.as_ref().unwrap().is_absolute());
        std::fs::remove_file(&path).unwrap();
        let task = record.open(TaskOptions::default()).unwrap();
        assert_eq!(task.record(), &record);
        // The same model loaded twice hashes the same; a shipped task records no text.
        let hopper = TaskChoice::Shipped(TaskId::Hopper).record().unwrap();
        assert_eq!(hopper, TaskChoice::Shipped(TaskId::Hopper).record().unwrap());
        assert!(hopper.text.is_none() && hopper.file.is_none());
        assert!(hopper.differences(&hopper).is_empty());
    }

    #[test]
    fn another_observation_or_a_changed_model_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let trained = TaskChoice::File(write_task(dir.path(), "Arm", QPOS_QVEL, "0.05")).record().unwrap();
        let other = tempfile::tempdir().unwrap();
        let fewer = TaskChoice::File(write_task(other.path(), "Arm", "[[observation]]\npart = \"qpos\"\n", "0.05")).record().unwrap();
        let d = trained.check_same(&fewer).unwrap_err();
        assert!(d.contains("observation[1].part \"qvel\" -> (none)") && !d.contains("model compiled"), "{d}");
        // The task file unchanged, its model file edited: the model's hash names it, and reopening refuses.
        let path = write_task(dir.path(), "Arm", QPOS_QVEL, "0.08");
        let changed = TaskChoice::File(path).record().unwrap();
        let d = trained.check_same(&changed).unwrap_err();
        assert!(d.contains("the model compiled to sha256") && !d.contains("observation"), "{d}");
        let e = trained.open(TaskOptions::default()).err().unwrap().to_string();
        assert!(e.contains("now compiles to"), "{e}");
        // A copy of a shipped task under its own name and path is the shipped task.
        let copy = dir.path().join("hopper.toml");
        std::fs::write(&copy, format!("# my copy\n{}", TaskDef::shipped_text("Hopper-v4").unwrap())).unwrap();
        let copied = TaskChoice::File(copy).record().unwrap();
        let hopper = TaskChoice::Shipped(TaskId::Hopper).record().unwrap();
        assert_eq!(hopper.check_same(&copied), Ok(()));
        let d = hopper.check_same(&trained).unwrap_err();
        assert_eq!(d, "it was trained on Hopper-v4, not Arm");
    }
}
