//! `fql view`: a run's logs sent to the Rerun viewer after the fact, as the live viewer would have shown them
//! on the `step` timeline. Grid and cluster runs train without a viewer; this is how one looks at their learning
//! curves, losses, friction diagnostic and Figure 5 with the same layout (`docs/rerun_blueprint.py`).
//!
//! What the logs do not keep is not invented: no wall-time timeline, no point clouds of the sampled actions
//! (`actions.jsonl` holds their histograms) and no moving robot.

use std::path::Path;

use anyhow::Result;

use super::run_dir::{read_json_lines_if_written, ActionHistograms, EpisodeLine, Evaluation, LossesLine, RunInfo};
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
        let logs = RunLogLines {
            info: RunInfo::load(dir)?,
            episodes: read_json_lines_if_written(&dir.join(EPISODES_FILE))?,
            losses: read_json_lines_if_written(&dir.join(LOSSES_FILE))?,
            evaluations: read_json_lines_if_written(&dir.join(EVALUATIONS_FILE))?,
            action_snapshots: read_json_lines_if_written(&dir.join(ACTIONS_FILE))?,
        };
        for h in &logs.action_snapshots {
            h.check().map_err(|e| anyhow::anyhow!("{}: {e}", dir.join(ACTIONS_FILE).display()))?;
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
