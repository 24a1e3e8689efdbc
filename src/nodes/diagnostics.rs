//! `/diagnostics`: each node publishes one `diagnostic_msgs/msg/DiagnosticStatus` a second, as robot monitors
//! (`rqt_robot_monitor`, the diagnostic aggregator) read them. Its level is the worst condition seen since the
//! last report, its message says why, and its values carry the counters a monitor graphs.

use std::fmt::Display;
use std::time::Duration;

use crate::msgs::{DiagnosticArray, DiagnosticStatus, Header, KeyValue, Time};

/// The topic robot monitors listen on (absolute: one per robot, whatever the node's namespace).
pub const TOPIC: &str = "/diagnostics";

/// How often the nodes report.
pub const PERIOD: Duration = Duration::from_secs(1);

/// One node's report, built from what happened since the last one.
#[derive(Debug, Clone)]
pub struct Report {
    name: String,
    hardware_id: String,
    level: u8,
    reasons: Vec<String>,
    values: Vec<KeyValue>,
}

impl Report {
    /// A report for the status `name` (`fql_agent: policy`) of `hardware_id` (the node's full name).
    pub fn new(name: impl Into<String>, hardware_id: impl Into<String>) -> Report {
        Report { name: name.into(), hardware_id: hardware_id.into(), level: DiagnosticStatus::OK, reasons: Vec::new(), values: Vec::new() }
    }

    /// Raises the level to WARN with `reason` when `condition` holds.
    pub fn warn_if(&mut self, condition: bool, reason: impl FnOnce() -> String) {
        self.raise(condition, DiagnosticStatus::WARN, reason);
    }

    /// Raises the level to ERROR with `reason` when `condition` holds.
    pub fn error_if(&mut self, condition: bool, reason: impl FnOnce() -> String) {
        self.raise(condition, DiagnosticStatus::ERROR, reason);
    }

    fn raise(&mut self, condition: bool, level: u8, reason: impl FnOnce() -> String) {
        if condition {
            self.level = self.level.max(level);
            self.reasons.push(reason());
        }
    }

    pub fn value(&mut self, key: &str, value: impl Display) {
        self.values.push(KeyValue { key: key.into(), value: value.to_string() });
    }

    pub fn status(self) -> DiagnosticStatus {
        let message = if self.reasons.is_empty() { "OK".to_string() } else { self.reasons.join("; ") };
        DiagnosticStatus { level: self.level, name: self.name, message, hardware_id: self.hardware_id, values: self.values }
    }

    pub fn array(self) -> DiagnosticArray {
        DiagnosticArray { header: Header::at(Time::now()), status: vec![self.status()] }
    }
}

/// Handling times (observation received to action sent) since the last report, for its p50 and p99.
#[derive(Debug, Default)]
pub struct Latencies(Vec<f64>);

impl Latencies {
    pub fn add(&mut self, took: Duration) {
        self.0.push(took.as_secs_f64() * 1e3);
    }

    /// `(p50, p99)` in milliseconds of the times added since the last call (none if there were none).
    pub fn take(&mut self) -> Option<(f64, f64)> {
        let mut v = std::mem::take(&mut self.0);
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        Some((at(0.5), at(0.99)))
    }
}

/// A counter's growth since the last report.
#[derive(Debug, Default, Clone, Copy)]
pub struct Delta(u64);

impl Delta {
    /// How much `now` grew since the last call.
    pub fn since_last(&mut self, now: u64) -> u64 {
        let d = now.saturating_sub(self.0);
        self.0 = now;
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_level_is_the_worst_condition_and_the_message_says_why() {
        let mut r = Report::new("fql_agent: policy", "/fql_agent");
        r.warn_if(false, || "never".into());
        r.value("model_step", 7);
        let ok = r.clone().status();
        assert_eq!((ok.level, ok.message.as_str()), (DiagnosticStatus::OK, "OK"));
        r.error_if(true, || "no model".into());
        r.warn_if(true, || "2 observations refused".into());
        let s = r.status();
        assert_eq!(s.level, DiagnosticStatus::ERROR);
        assert_eq!(s.message, "no model; 2 observations refused");
        assert_eq!(s.values, [KeyValue { key: "model_step".into(), value: "7".into() }]);
    }

    #[test]
    fn latency_percentiles_cover_one_window_each() {
        let mut l = Latencies::default();
        assert_eq!(l.take(), None);
        for ms in 1..=100 {
            l.add(Duration::from_millis(ms));
        }
        let (p50, p99) = l.take().unwrap();
        assert!((p50 - 51.0).abs() < 1e-9 && (p99 - 99.0).abs() < 1e-9, "{p50} {p99}");
        assert_eq!(l.take(), None);
        let mut d = Delta::default();
        assert_eq!((d.since_last(5), d.since_last(5), d.since_last(9)), (5, 0, 4));
    }
}
