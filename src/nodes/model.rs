//! The model a serving agent acts with, and how it changes while the node runs: `ros2 param set /fql_agent
//! checkpoint PATH` switches to another checkpoint, and `--follow` picks up each new generation a training run
//! saves. A new model is loaded and checked beside the one serving, and swapped in between two requests; one
//! that does not fit (another task, algorithm or size, or a corrupt file) is refused and the old one serves on.

use std::path::{Path, PathBuf};

use anyhow::Result;

use crate::nn::matmul::PrecisionSetting;
use crate::agent::Algo;
use crate::envs::{TaskRecord, TaskSpec};
use crate::agent::online_agent::OnlineAgent;
use crate::train::checkpoint;

/// A loaded model and the generation it came from.
pub struct Model {
    pub agent: OnlineAgent,
    pub algo: Algo,
    /// The checkpoint generation (`.../checkpoint/step-N`).
    pub generation: PathBuf,
}

/// What a serving node needs to load a model that fits it.
#[derive(Debug, Clone)]
pub struct ModelRules {
    pub spec: TaskSpec,
    /// The task served: a model trained on another task file or model is refused (none: by the spec's name
    /// only, for a task that is not a task file).
    pub task: Option<TaskRecord>,
    /// The algorithm being served (none: whichever the first model holds).
    pub algo: Option<Algo>,
    pub precision: Option<PrecisionSetting>,
    /// `--when-unsure hold|zero`: a model without an unsure calibration is refused (it could not fall back).
    pub needs_calibration: bool,
}

impl ModelRules {
    /// Loads `path` (a generation, a checkpoint directory or a run directory), refusing a model that does not
    /// fit the task, the sizes or the algorithm being served.
    pub fn load(&self, path: &Path) -> Result<Model> {
        let generation = checkpoint::resolve(path)?;
        let loaded = checkpoint::load(&generation).map_err(|e| checkpoint::explain_damage(&generation, e))?;
        if let Some(task) = &self.task {
            loaded.check_task(task)?;
        }
        let (mut agent, _, algo) = loaded.agent(&self.spec, self.precision)?;
        agent.calibration = loaded.calibration(&mut agent)?;
        anyhow::ensure!(agent.calibration.is_some() || !self.needs_calibration,
            "{} has no unsure calibration (no replay buffer of at least {} transitions to calibrate on): --when-unsure hold|zero needs one",
            generation.display(), crate::agent::unsure::MIN_TRANSITIONS);
        if let Some(serving) = self.algo {
            anyhow::ensure!(algo == serving, "{} holds a {algo} model; this node serves {serving}", generation.display());
        }
        Ok(Model { agent, algo, generation })
    }
}

/// `--follow`: the generation that `LATEST` names under a run or checkpoint directory, when it changes.
#[derive(Debug)]
pub struct Follow {
    path: PathBuf,
    current: PathBuf,
}

impl Follow {
    /// Follows `path` from the generation `current` on; refuses a path with no `LATEST` to follow.
    pub fn new(path: &Path, current: &Path) -> Result<Follow> {
        let followable = path.join(checkpoint::LATEST).is_file() || path.join("checkpoint").join(checkpoint::LATEST).is_file();
        anyhow::ensure!(followable, "--follow needs a run directory or a checkpoint directory (one with LATEST), not the single generation {}", path.display());
        Ok(Follow { path: path.to_path_buf(), current: current.to_path_buf() })
    }

    /// The newest generation if it is not the current one. A `LATEST` being replaced reads as the old or the
    /// new name (it is renamed into place), never as half of one.
    pub fn newer(&self) -> Option<PathBuf> {
        checkpoint::resolve(&self.path).ok().filter(|g| *g != self.current)
    }

    /// Marks `generation` as the one now served (or refused: it is not tried again until `LATEST` moves on).
    pub fn settle(&mut self, generation: PathBuf) {
        self.current = generation;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::point::PointReach;
    use crate::envs::Task;

    /// An untrained `algo` agent for PointReach, checkpointed into `dir`.
    fn saved(dir: &Path, algo: Algo) {
        let mut c = crate::test_support::point_config(16);
        for hidden in [&mut c.td3.hidden, &mut c.ddpg.hidden, &mut c.sac.hidden] {
            *hidden = vec![16];
        }
        let spec = PointReach::new(20).spec().clone();
        let learner = crate::agent::build_learner(algo, &c, spec.obs_dim, spec.action_dim, 1).unwrap();
        let mut agent = OnlineAgent::new(learner, c.common_for(algo), spec.obs_dim, &spec.action_low, &spec.action_high, 1);
        checkpoint::save(dir, algo, &c, None, &mut agent, &[]).unwrap();
    }

    #[test]
    fn a_model_of_another_algorithm_task_or_size_is_refused_with_the_reason() {
        let dir = tempfile::tempdir().unwrap();
        let (fql, td3) = (dir.path().join("fql"), dir.path().join("td3"));
        saved(&fql, Algo::Fql);
        saved(&td3, Algo::Td3);
        let spec = PointReach::new(20).spec().clone();
        let serving_fql = ModelRules { spec: spec.clone(), task: None, algo: Some(Algo::Fql), precision: None, needs_calibration: false };
        let model = serving_fql.load(&fql).unwrap();
        assert_eq!(model.algo, Algo::Fql);
        assert!(model.generation.starts_with(&fql));
        let e = format!("{:#}", serving_fql.load(&td3).err().unwrap());
        assert!(e.contains("td3") && e.contains("serves fql"), "{e}");
        // Whichever algorithm the first model holds when none is fixed yet.
        let any = ModelRules { algo: None, ..serving_fql.clone() };
        assert_eq!(any.load(&td3).unwrap().algo, Algo::Td3);
        // A model without a buffer has no unsure calibration: served, unless falling back needs one.
        assert!(any.load(&td3).unwrap().agent.calibration.is_none());
        let e = format!("{:#}", ModelRules { needs_calibration: true, ..any.clone() }.load(&td3).err().unwrap());
        assert!(e.contains("no unsure calibration") && e.contains("--when-unsure"), "{e}");
        let mut other_task = spec.clone();
        other_task.name = "Hopper-v4".into();
        let e = format!("{:#}", ModelRules { spec: other_task, ..serving_fql.clone() }.load(&fql).err().unwrap());
        assert!(e.contains("PointReach-v0") && e.contains("Hopper-v4"), "{e}");
        let mut bigger = spec;
        bigger.obs_dim += 1;
        let e = format!("{:#}", ModelRules { spec: bigger, ..serving_fql.clone() }.load(&fql).err().unwrap());
        assert!(e.contains("sizes"), "{e}");
        let e = format!("{:#}", serving_fql.load(&dir.path().join("nothing")).err().unwrap());
        assert!(e.contains("nothing"), "{e}");
    }
}
