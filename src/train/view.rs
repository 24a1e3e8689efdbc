//! `fql view`: a run's logs sent to the Rerun viewer after the fact, as the live viewer would have shown them
//! on the `step` timeline. Grid and cluster runs train without a viewer; this is how one looks at their learning
//! curves, losses, friction diagnostic and Figure 5 with the same layout (`docs/rerun_blueprint.py`).
//!
//! What the logs do not keep is not invented: no wall-time timeline, no point clouds of the sampled actions
//! (`actions.jsonl` holds their histograms) and no moving robot.

use std::path::Path;

use anyhow::Result;

use super::run_dir::{read_json_lines, ActionHistograms, EpisodeLine, Evaluation, LossesLine, RunInfo};
use super::run_dir::{ACTIONS_FILE, EPISODES_FILE, EVALUATIONS_FILE, LOSSES_FILE};
use crate::telemetry::viewer::Viewer;

/// A run's logs, read and checked.
pub struct RunLogLines {
    pub info: RunInfo,
    pub episodes: Vec<EpisodeLine>,
    pub losses: Vec<LossesLine>,
    pub evaluations: Vec<Evaluation>,
    pub action_snapshots: Vec<ActionHistograms>,
}

impl RunLogLines {
    /// Every line of `dir`'s logs. The run's identity (`run.json`) must be there; a log a run has not written
    /// (a baseline's `actions.jsonl`, a run that has not evaluated yet) is empty; a corrupt line is an error
    /// naming its file and line.
    pub fn load(dir: &Path) -> Result<RunLogLines> {
        let info = RunInfo::load(dir)?;
        fn lines<T: serde::de::DeserializeOwned>(dir: &Path, file: &str) -> Result<Vec<T>> {
            let path = dir.join(file);
            if path.exists() { read_json_lines(&path) } else { Ok(Vec::new()) }
        }
        let logs = RunLogLines {
            info,
            episodes: lines(dir, EPISODES_FILE)?,
            losses: lines(dir, LOSSES_FILE)?,
            evaluations: lines(dir, EVALUATIONS_FILE)?,
            action_snapshots: lines(dir, ACTIONS_FILE)?,
        };
        let whole = |h: &ActionHistograms| h.buffer.len() == h.background.len() && h.buffer.iter().chain(&h.background).all(|c| c.len() == h.bins);
        if let Some(h) = logs.action_snapshots.iter().find(|h| !whole(h)) {
            anyhow::bail!("{} step {}: a snapshot whose two sets do not both hold {} bins per dimension", dir.join(ACTIONS_FILE).display(), h.step, h.bins);
        }
        Ok(logs)
    }

    /// Everything to `viewer`, each item at its own step.
    pub fn send(&self, viewer: &mut Viewer) {
        for e in &self.episodes {
            viewer.episode(e.step, e.ret, e.length);
        }
        for l in &self.losses {
            let means: Vec<(String, f64)> = l.means.iter().filter_map(|(n, v)| Some((n.clone(), (*v)?))).collect();
            viewer.losses(l.step, &means, l.steps_per_s.unwrap_or(f64::NAN));
        }
        for e in &self.evaluations {
            viewer.evaluation(e.step, &e.returns, e.friction, e.critic);
        }
        for h in &self.action_snapshots {
            viewer.action_distributions(h.clone(), h.buffer.len(), Vec::new(), Vec::new());
        }
    }
}
