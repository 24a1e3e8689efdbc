//! A training run's progress, as the person who started it wants to see it: on a terminal, a bar with the
//! steps, steps/s, the last episode's return, the last evaluation, the elapsed time and the ETA, with each
//! evaluation printed above it; off a terminal (a log file, a launch script's output), the same as one INFO
//! line every few seconds and one per evaluation.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use super::trainer::Progress;

/// How often a line is logged off a terminal (`FQL_PROGRESS_EVERY` seconds overrides it).
const LINE_EVERY: Duration = Duration::from_secs(5);

pub struct Reporter {
    bar: Option<indicatif::ProgressBar>,
    total: Option<u64>,
    started: Instant,
    /// The step and time of the first update: the rate counts this process's steps only (a resumed run's
    /// earlier steps took no time here).
    first: Option<(u64, Instant)>,
    /// The step and time of the first update that trained: the ETA's rate, since warm-up steps (random
    /// actions, no training) run many times faster than the rest.
    learning: Option<(u64, Instant)>,
    last_line: Option<Instant>,
    every: Duration,
    last: Option<Progress>,
    /// Where the progress is also kept as JSON for other processes to show (`fql bench learn`), and when.
    file: Option<(std::path::PathBuf, Option<Instant>)>,
}

/// What [`Reporter::with_file`] writes: a run's progress as another process shows it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ProgressFile {
    pub step: u64,
    pub total: Option<u64>,
    pub steps_per_s: f64,
    pub last_return: Option<f64>,
    pub last_eval: Option<f64>,
    pub elapsed_s: f64,
    pub eta_s: Option<f64>,
    /// Seconds since the epoch when it was written: a stale file is a run no longer going.
    pub written: f64,
}

/// The name of the progress file in a run directory.
pub const PROGRESS_FILE: &str = "progress.json";

/// How often the progress file is rewritten.
const FILE_EVERY: Duration = Duration::from_secs(2);

impl ProgressFile {
    pub fn load(path: &std::path::Path) -> Option<ProgressFile> {
        serde_json::from_slice(&std::fs::read(path).ok()?).ok()
    }

    /// Seconds since it was written.
    pub fn age_s(&self) -> f64 {
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_secs_f64();
        now - self.written
    }
}

impl Reporter {
    /// A reporter for a run that stops at `total` steps (none: until stopped), on stderr.
    pub fn new(total: Option<u64>) -> Reporter {
        Self::with_terminal(total, std::io::stderr().is_terminal())
    }

    fn with_terminal(total: Option<u64>, terminal: bool) -> Reporter {
        let bar = terminal.then(|| {
            let (bar, template) = match total {
                Some(n) => (indicatif::ProgressBar::new(n), "{bar:30} {pos}/{len} {msg} | {elapsed_precise} elapsed, {prefix}"),
                None => (indicatif::ProgressBar::new_spinner(), "{spinner} {pos} steps {msg} | {elapsed_precise} elapsed"),
            };
            bar.set_style(indicatif::ProgressStyle::with_template(template).expect("progress template"));
            bar
        });
        let every = std::env::var("FQL_PROGRESS_EVERY").ok().and_then(|v| v.parse::<f64>().ok()).filter(|s| *s > 0.0).map_or(LINE_EVERY, Duration::from_secs_f64);
        Reporter { bar, total, started: Instant::now(), first: None, learning: None, last_line: None, every, last: None, file: None }
    }

    /// Also keeps the progress in `path` (rewritten every few seconds and at the end).
    pub fn with_file(mut self, path: std::path::PathBuf) -> Reporter {
        self.file = Some((path, None));
        self
    }

    fn write_file(&mut self, p: &Progress, rate: f64, force: bool) {
        // Called on every step: nothing is computed until a write is due.
        let due = self.file.as_ref().is_some_and(|(_, written)| force || !written.is_some_and(|t| t.elapsed() < FILE_EVERY));
        if !due {
            return;
        }
        let elapsed_s = self.started.elapsed().as_secs_f64();
        let total = self.total;
        let eta_s = self.eta(p, Instant::now()).map(|d| d.as_secs_f64());
        let Some((path, written)) = &mut self.file else { return };
        *written = Some(Instant::now());
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_secs_f64();
        let f = ProgressFile { step: p.step, total, steps_per_s: rate, last_return: p.last_return, last_eval: p.last_eval, elapsed_s, eta_s, written: now };
        let json = serde_json::to_vec(&f).expect("progress serializes");
        // Not fsynced: a file lost in a crash only shows an older step, and the next write replaces it.
        let tmp = path.with_extension("json.partial");
        if std::fs::write(&tmp, json).and_then(|()| std::fs::rename(&tmp, &*path)).is_err() {
            tracing::debug!("cannot write {}", path.display());
        }
    }

    /// Takes the progress after one environment step.
    pub fn update(&mut self, p: &Progress) {
        let now = Instant::now();
        let (first_step, first_at) = *self.first.get_or_insert((p.step, now));
        if p.step >= p.learning_starts && self.learning.is_none() {
            self.learning = Some((p.step, now));
        }
        let rate = (p.step - first_step) as f64 / now.duration_since(first_at).as_secs_f64().max(1e-9);
        let rate = if p.step > first_step { rate } else { p.steps_per_s };
        let evaluated = self.fresh_evaluation(p);
        if evaluated {
            let line = format!("step {}: evaluation mean return {:.2} ({:.1} steps/s)", p.step, p.last_eval.unwrap_or(f64::NAN), rate);
            match &self.bar {
                Some(bar) => bar.suspend(|| eprintln!("{line}")),
                None => tracing::info!("{line}"),
            }
        }
        match &self.bar {
            Some(bar) => {
                if p.step.is_multiple_of(100) || Some(p.step) == self.total || evaluated {
                    bar.set_position(p.step);
                    bar.set_message(format!("{:.0} steps/s | episode return {} | eval {}", rate, fmt(p.last_return), fmt(p.last_eval)));
                    bar.set_prefix(self.eta_text(p, now));
                }
            }
            None => {
                if self.last_line.is_none_or(|t| now.duration_since(t) >= self.every) {
                    tracing::info!("{}", self.line(p, rate));
                    self.last_line = Some(now);
                }
            }
        }
        self.write_file(p, rate, evaluated);
        self.last = Some(Progress { steps_per_s: rate, ..p.clone() });
    }

    /// Whether `p` carries an evaluation not yet reported. A ROS agent reports on every observation, and
    /// while it evaluates, the lockstep simulator repeats its unanswered observation without a step being
    /// taken: the same evaluation must not be logged once per repeat.
    fn fresh_evaluation(&self, p: &Progress) -> bool {
        p.evaluated && !self.last.as_ref().is_some_and(|l| l.evaluated && l.step == p.step)
    }

    /// The time left: the steps left at the rate since training began. During warm-up there is no such
    /// rate yet (none, unless the run never trains, when the warm-up rate is the rate).
    fn eta(&self, p: &Progress, now: Instant) -> Option<Duration> {
        let left = self.total?.saturating_sub(p.step);
        let (step, at) = match self.learning {
            Some(l) => l,
            None if p.learning_starts >= self.total? => self.first?,
            None => return None,
        };
        let rate = (p.step - step) as f64 / now.duration_since(at).as_secs_f64();
        (p.step > step && rate.is_finite()).then(|| Duration::from_secs_f64(left as f64 / rate))
    }

    fn eta_text(&self, p: &Progress, now: Instant) -> String {
        match (self.total, self.eta(p, now)) {
            (None, _) => String::new(),
            (Some(_), Some(eta)) => format!("ETA {}", clock(eta)),
            (Some(_), None) if p.step < p.learning_starts => "ETA after warm-up".to_string(),
            (Some(_), None) => "ETA -".to_string(),
        }
    }

    /// One line of progress: steps (of the total), steps/s, last episode return and evaluation, elapsed, ETA.
    fn line(&self, p: &Progress, rate: f64) -> String {
        let steps = match self.total {
            Some(n) => format!("step {}/{} ({:.0}%)", p.step, n, 100.0 * p.step as f64 / n.max(1) as f64),
            None => format!("step {}", p.step),
        };
        let eta = match self.eta_text(p, Instant::now()) {
            e if e.is_empty() => e,
            e => format!(", {e}"),
        };
        format!("{steps}, {rate:.1} steps/s, episode return {}, eval {}, elapsed {}{eta}",
            fmt(p.last_return), fmt(p.last_eval), clock(self.started.elapsed()))
    }

    /// Ends the bar (or logs the last line).
    pub fn finish(&mut self) {
        if let Some(p) = self.last.clone() {
            self.write_file(&p, p.steps_per_s, true);
        }
        match &self.bar {
            Some(bar) => bar.finish(),
            None => {
                if let Some(p) = self.last.take() {
                    tracing::info!("{}", self.line(&p, p.steps_per_s));
                }
            }
        }
    }
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |v| format!("{v:.1}"))
}

/// `H:MM:SS`.
pub fn clock(d: Duration) -> String {
    let s = d.as_secs();
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_has_steps_rate_returns_elapsed_and_eta() {
        let mut r = Reporter::with_terminal(Some(10_000), false);
        let p = |step| Progress { step, total: 10_000, steps_per_s: 50.0, last_return: Some(12.25), last_eval: None, evaluated: false, learning_starts: 1_000 };
        let start = Instant::now() - Duration::from_secs(100);
        // Learning began at step 500 of this process, 100 s ago; 2 000 steps since: 20 steps/s.
        r.learning = Some((500, start));
        let line = r.line(&p(2_500), 50.0);
        assert!(line.starts_with("step 2500/10000 (25%), 50.0 steps/s, episode return 12.2, eval -, elapsed 0:00:0"), "{line}");
        assert!(line.ends_with(", ETA 0:06:15"), "{line}");
        let open = Reporter::with_terminal(None, false);
        assert!(!open.line(&p(2_500), 50.0).contains("ETA"));
        assert_eq!(clock(Duration::from_secs(3 * 3600 + 61)), "3:01:01");
    }

    #[test]
    fn an_evaluation_is_reported_once_however_often_its_step_is() {
        let mut r = Reporter::with_terminal(Some(10_000), false);
        let p = |step, evaluated| Progress { step, total: 10_000, steps_per_s: 0.0, last_return: None, last_eval: Some(1.5), evaluated, learning_starts: 1_000 };
        assert!(r.fresh_evaluation(&p(5_000, true)));
        r.update(&p(5_000, true));
        assert!(!r.fresh_evaluation(&p(5_000, true)), "a repeated observation at the evaluated step");
        r.update(&p(5_000, true));
        r.update(&p(5_001, false));
        assert!(!r.fresh_evaluation(&p(5_001, false)));
        assert!(r.fresh_evaluation(&p(10_000, true)), "the next evaluation");
    }

    /// Warm-up steps (random actions) run many times faster than training ones: their rate gives no ETA.
    #[test]
    fn the_eta_waits_for_training_steps_to_have_a_rate() {
        let mut r = Reporter::with_terminal(Some(10_000), false);
        let p = |step| Progress { step, total: 10_000, steps_per_s: 0.0, last_return: None, last_eval: None, evaluated: false, learning_starts: 1_000 };
        r.update(&p(0));
        r.update(&p(900));
        assert!(r.line(&p(900), 900.0).ends_with(", ETA after warm-up"), "{}", r.line(&p(900), 900.0));
        assert_eq!(r.eta(&p(900), Instant::now()), None);
        r.update(&p(1_000));
        assert!(r.learning.is_some_and(|(step, _)| step == 1_000), "training starts being timed at learning_starts");
        let later = r.learning.unwrap().1 + Duration::from_secs(10);
        let eta = r.eta(&p(1_100), later).expect("a rate after 100 training steps");
        // 100 steps in 10 s: 8 900 steps left take 890 s.
        assert!((eta.as_secs_f64() - 890.0).abs() < 1e-6, "{eta:?}");
        // A run that never trains times its random steps.
        let mut never = Reporter::with_terminal(Some(500), false);
        let q = |step| Progress { step, total: 500, steps_per_s: 0.0, last_return: None, last_eval: None, evaluated: false, learning_starts: 1_000 };
        never.update(&q(0));
        let at = never.first.unwrap().1 + Duration::from_secs(1);
        assert!(never.eta(&q(100), at).is_some_and(|d| (d.as_secs_f64() - 4.0).abs() < 1e-6));
    }
}
