//! Transitions out of a recording, for offline training: each observation, the action that answered it
//! (the action's stamp is the observation's), and the next observation of the same simulator session and
//! episode, one step on.

use std::path::Path;

use anyhow::{bail, Result};

use crate::agent::action_scale::ActionScale;
use crate::agent::replay_buffer::Transition;
use crate::envs::TaskSpec;
use crate::msgs::{Action, Observation};
use crate::telemetry::recording::{self, Recorded, Recorded1};

/// What a recording gave.
#[derive(Debug, Default)]
pub struct OfflineData {
    pub transitions: Vec<Transition>,
    /// Actions outside the task's bounds, clipped to them.
    pub clipped: u64,
    /// Observations with no answered predecessor (episode starts, a stream joined midway, lost messages).
    pub unpaired: u64,
    /// Observations or actions with a NaN or infinite value, left out.
    pub non_finite: u64,
    /// Why the file ended early (a recording cut off by a crash), if it did.
    pub cut_short: Option<String>,
}

impl OfflineData {
    pub fn summary(&self) -> String {
        let mut s = format!("{} clipped actions, {} observations without a transition, {} non-finite messages", self.clipped, self.unpaired, self.non_finite);
        if let Some(c) = &self.cut_short {
            s.push_str(&format!("; the file ends early ({c}): read up to its last complete chunk"));
        }
        s
    }
}

/// Reads the transitions of the recording at `path` for `spec`'s task, refusing a recording of another task
/// or of other sizes.
pub fn load(path: &Path, spec: &TaskSpec) -> Result<OfflineData> {
    let recorded = recording::read(path)?;
    transitions(&recorded, spec).map_err(|e| e.context(format!("recording {}", path.display())))
}

pub fn transitions(recorded: &Recorded, spec: &TaskSpec) -> Result<OfflineData> {
    if let Some(info) = &recorded.info {
        if info.task != spec.name || info.obs_dim != spec.obs_dim || info.action_dim != spec.action_dim {
            bail!("is of {} ({} observations, {} actions), not {} ({}, {})", info.task, info.obs_dim, info.action_dim,
                  spec.name, spec.obs_dim, spec.action_dim);
        }
    }
    let scale = ActionScale::new(&spec.action_low, &spec.action_high);
    let mut out = OfflineData { cut_short: recorded.cut_short.clone(), ..OfflineData::default() };
    for (ns, items) in &recorded.streams {
        let mut last: Option<&Observation> = None;
        let mut answer: Option<&Action> = None;
        for item in items {
            match item {
                Recorded1::Observation(o) => {
                    if o.observation.len() != spec.obs_dim {
                        bail!("has observations of {} values on {ns}/fql/observation; {} has {}", o.observation.len(), spec.name, spec.obs_dim);
                    }
                    if o.observation.iter().any(|v| !v.is_finite()) || !o.reward.is_finite() {
                        out.non_finite += 1;
                        (last, answer) = (None, None);
                        continue;
                    }
                    if last.is_some_and(|p| p.header.stamp == o.header.stamp && (p.session, p.episode, p.step) == (o.session, o.episode, o.step)) {
                        // A lockstep simulator re-publishing an unanswered observation.
                        continue;
                    }
                    let follows = |p: &Observation| (p.session, p.episode, p.step.checked_add(1)) == (o.session, o.episode, Some(o.step));
                    match (last, answer) {
                        (Some(p), Some(a)) if follows(p) => out.transitions.push(transition(p, a, o, spec, &scale, &mut out.clipped)),
                        _ => out.unpaired += u64::from(o.step != 0),
                    }
                    (last, answer) = (Some(o), None);
                }
                Recorded1::Action(a) => {
                    if a.action.len() != spec.action_dim {
                        bail!("has actions of {} values on {ns}/fql/action; {} has {}", a.action.len(), spec.name, spec.action_dim);
                    }
                    if a.action.iter().any(|v| !v.is_finite()) {
                        out.non_finite += 1;
                        continue;
                    }
                    // The first answer to the latest observation counts; repeats and stale answers do not.
                    if answer.is_none() && last.is_some_and(|p| p.header.stamp == a.header.stamp) {
                        answer = Some(a);
                    }
                }
            }
        }
    }
    Ok(out)
}

fn transition(prev: &Observation, a: &Action, next: &Observation, spec: &TaskSpec, scale: &ActionScale, clipped: &mut u64) -> Transition {
    if a.action.iter().zip(spec.action_low.iter().zip(&spec.action_high)).any(|(v, (lo, hi))| v < lo || v > hi) {
        *clipped += 1;
    }
    Transition {
        obs: prev.observation.iter().map(|&x| x as f32).collect(),
        // Clipped to the bounds, as the simulator executes it.
        action: scale.to_normalised(&a.action),
        reward: next.reward as f32,
        next_obs: next.observation.iter().map(|&x| x as f32).collect(),
        terminated: next.terminated,
        truncated: next.truncated,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;
    use crate::msgs::{Header, Time};
    use crate::telemetry::recording::RecordingInfo;

    fn spec() -> TaskSpec {
        TaskSpec {
            name: "T".into(), obs_dim: 2, action_dim: 1, action_low: vec![-2.0], action_high: vec![2.0], control_rate_hz: 1.0,
            dt: 1.0, max_episode_steps: 10, joint_names: vec![], actuator_names: vec![],
        }
    }

    fn obs(session: u64, episode: u64, step: u32, ns: u32) -> Observation {
        Observation {
            header: Header::at(Time { sec: step as i32, nanosec: ns }),
            observation: vec![step as f64, 1.0], reward: step as f64, terminated: step == 3, session, episode, step, ..Default::default()
        }
    }

    fn act(o: &Observation, a: f64) -> Action {
        Action { header: o.header.clone(), action: vec![a], q: 0.0 }
    }

    fn recorded(items: Vec<Recorded1>) -> Recorded {
        Recorded { streams: BTreeMap::from([(String::new(), items)]), ..Recorded::default() }
    }

    #[test]
    fn observations_pair_with_their_answers_and_successors() {
        use Recorded1::{Action as A, Observation as O};
        let (o0, o1, o2, o3) = (obs(1, 0, 0, 0), obs(1, 0, 1, 0), obs(1, 0, 2, 0), obs(1, 0, 3, 0));
        let restarted = obs(2, 0, 1, 5);
        let items = vec![
            O(o0.clone()), A(act(&o0, 1.0)), A(act(&o0, 0.5)), // a repeated answer: the first counts
            O(o1.clone()), A(act(&o1, 4.0)),                  // out of bounds: clipped
            O(o1.clone()),                                    // re-published after its answer: ignored
            O(o2.clone()), A(act(&o1, 0.0)),                  // a stale answer: o2 stays unanswered
            O(o3.clone()),
            O(restarted.clone()), A(act(&restarted, 0.0)), O(obs(2, 0, 2, 5)),
        ];
        let d = transitions(&recorded(items), &spec()).unwrap();
        assert_eq!(d.transitions.len(), 3, "{d:?}");
        let t = &d.transitions[0];
        assert_eq!((t.obs.clone(), t.action.clone(), t.reward, t.next_obs.clone()), (vec![0.0, 1.0], vec![0.5], 1.0, vec![1.0, 1.0]));
        assert_eq!(d.transitions[1].action, vec![1.0]);
        assert_eq!(d.clipped, 1);
        assert_eq!(d.unpaired, 2, "o3 (o2 unanswered) and the restarted session's first observation");
        assert_eq!(d.transitions[2].obs[0], 1.0);
    }

    #[test]
    fn other_tasks_sizes_and_non_finite_values_are_refused_or_left_out() {
        use Recorded1::{Action as A, Observation as O};
        let o0 = obs(1, 0, 0, 0);
        let mut wrong = o0.clone();
        wrong.observation.push(0.0);
        let err = transitions(&recorded(vec![O(wrong)]), &spec()).unwrap_err();
        assert!(err.to_string().contains("observations of 3 values"), "{err}");
        let err = transitions(&recorded(vec![O(o0.clone()), A(Action { action: vec![0.0, 0.0], ..act(&o0, 0.0) })]), &spec()).unwrap_err();
        assert!(err.to_string().contains("actions of 2 values"), "{err}");
        let mut other = recorded(vec![]);
        other.info = Some(RecordingInfo { task: "Ant-v4".into(), obs_dim: 27, action_dim: 8, writer: String::new() });
        assert!(transitions(&other, &spec()).unwrap_err().to_string().contains("is of Ant-v4"));
        let mut nan = obs(1, 0, 1, 0);
        nan.observation[0] = f64::NAN;
        let d = transitions(&recorded(vec![O(o0.clone()), A(act(&o0, 0.0)), O(nan), A(Action { action: vec![f64::INFINITY], ..act(&o0, 0.0) })]), &spec()).unwrap();
        assert_eq!((d.transitions.len(), d.non_finite), (0, 2));
    }
}
