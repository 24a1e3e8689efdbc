//! The agent's `/diagnostics` status: its counters since the last report, the handling latency, the model
//! and, on a robot's state topics, the states and commands.

use super::options::AgentMode;
use super::protocol::AgentCore;
use super::robot_loop::RobotLoop;
use crate::msgs::DiagnosticArray;
use crate::nodes::diagnostics::{self, Report};
use crate::nodes::lifecycle::State as LifecycleState;

/// The agent's diagnostic status: its counters since the last report, the handling latency, the model.
pub(super) struct Diagnosis {
    pub(super) name: String,
    pub(super) dt_ms: f64,
    pub(super) refused: diagnostics::Delta,
    pub(super) dropped: diagnostics::Delta,
    pub(super) requests_refused: diagnostics::Delta,
    pub(super) latencies: diagnostics::Latencies,
    /// Why the newest checkpoint (`--follow`) could not be served, or configure failed, until one can.
    pub(super) model_error: Option<String>,
    pub(super) states_refused: diagnostics::Delta,
    pub(super) stale_stops: diagnostics::Delta,
    pub(super) unsure: diagnostics::Delta,
    pub(super) fallbacks: diagnostics::Delta,
}

impl Diagnosis {
    /// Nothing counted yet, for the node `name` (its full name) whose control period is `dt_s`.
    pub(super) fn new(name: String, dt_s: f64) -> Diagnosis {
        Diagnosis {
            name,
            dt_ms: dt_s * 1e3,
            refused: Default::default(),
            dropped: Default::default(),
            requests_refused: Default::default(),
            latencies: Default::default(),
            model_error: None,
            states_refused: Default::default(),
            stale_stops: Default::default(),
            unsure: Default::default(),
            fallbacks: Default::default(),
        }
    }

    pub(super) fn report(&mut self, core: &AgentCore<'_>, mode: AgentMode, robot: Option<&RobotLoop>, lifecycle: Option<LifecycleState>) -> DiagnosticArray {
        let s = &core.stats;
        let mut r = Report::new("fql_agent: policy", self.name.clone());
        let (refused, dropped, bad_requests) =
            (self.refused.since_last(s.refused), self.dropped.since_last(s.dropped), self.requests_refused.since_last(s.requests_refused));
        r.warn_if(refused > 0, || format!("{refused} observations refused (wrong size, NaN or inf)"));
        r.warn_if(bad_requests > 0, || format!("{bad_requests} get_action requests refused"));
        r.warn_if(dropped > 0 && mode == AgentMode::Train, || format!("{dropped} transitions dropped (the observation stream broke)"));
        let latency = self.latencies.take();
        if let Some((_, p99)) = latency {
            r.warn_if(p99 > self.dt_ms, || format!("latency p99 {p99:.2} ms exceeds the control period {:.2} ms", self.dt_ms));
        }
        if let Some(e) = &self.model_error {
            r.error_if(true, || format!("the newest checkpoint is not served: {e}"));
        }
        if let Some(robot) = robot {
            let st = &robot.input.stats;
            let (refused, stops) = (self.states_refused.since_last(st.states_refused), self.stale_stops.since_last(st.stale_stops));
            r.warn_if(refused > 0, || format!("{refused} state messages refused: {}", robot.input.last_refusal.as_deref().unwrap_or("")));
            r.warn_if(robot.stale && lifecycle == Some(LifecycleState::Active), || format!("stale state: nothing newer than {:.3} s, commanding stopped (safe command sent)", robot.timeout().as_secs_f64()));
            r.warn_if(stops > 0 && !robot.stale, || format!("the state went stale {stops} times (safe command sent each time)"));
            for (key, v) in [("joint_states", st.joint_states), ("odometry", st.odometry), ("states_refused", st.states_refused), ("commands", st.commands),
                             ("stale_stops", st.stale_stops), ("safe_commands", st.safe_commands)] {
                r.value(key, v);
            }
        }
        self.report_unsure(core, &mut r);
        if let Some(state) = lifecycle {
            r.value("lifecycle_state", state.label());
        }
        r.value("mode", format!("{mode:?}").to_lowercase());
        r.value("model_step", core.model_step());
        let fmt = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.3}"));
        r.value("latency_p50_ms", fmt(latency.map(|l| l.0)));
        r.value("latency_p99_ms", fmt(latency.map(|l| l.1)));
        for (key, v) in [("observations", s.observations), ("refused", s.refused), ("transitions", s.transitions), ("dropped", s.dropped),
                         ("repeats", s.repeats), ("requests", s.requests), ("requests_refused", s.requests_refused), ("model_switches", s.model_switches)] {
            r.value(key, v);
        }
        r.array()
    }

    /// The served actions' unsure scores: WARN while some are past the threshold, the newest quantiles.
    fn report_unsure(&mut self, core: &AgentCore<'_>, r: &mut Report) {
        let Some(c) = core.calibration() else { return };
        let s = &core.stats;
        let (unsure, fallbacks) = (self.unsure.since_last(s.unsure_actions), self.fallbacks.since_last(s.unsure_fallbacks));
        let rule = core.unsure_rule();
        r.warn_if(unsure > 0, || format!("{unsure} unsure actions (quantile >= {} of what training saw)", rule.quantile));
        r.warn_if(fallbacks > 0, || format!("{fallbacks} actions replaced by the safe action ({}) while unsure", format!("{:?}", rule.when).to_lowercase()));
        r.value("unsure_scores", c.scores().iter().map(|s| s.name()).collect::<Vec<_>>().join(","));
        r.value("unsure_actions", s.unsure_actions);
        r.value("unsure_fallbacks", s.unsure_fallbacks);
        if let Some((a, v)) = &core.last_assessment {
            for score in crate::agent::unsure::Score::ALL {
                let q = a.quantiles[score.index()];
                r.value(&format!("{}_quantile", score.name()), if q.is_nan() { "n/a".to_string() } else { format!("{q:.4}") });
            }
            r.value("unsure_consecutive", v.consecutive);
        }
    }
}
