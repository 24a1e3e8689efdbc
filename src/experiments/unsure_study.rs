//! `fql bench unsure`: how well the unsure scores (docs/unsure.md) predict trouble. A checkpoint plays
//! evaluation episodes under each of several perturbation settings; every step records the scores' quantiles,
//! the observation's norm (the trivial baseline) and whether trouble follows within `horizon` steps: the
//! episode terminates (a fall), or the reward of the next `horizon` steps falls below the 10th percentile of
//! that sum on the unperturbed episodes (a return drop, for tasks that never fall). Each score's ROC AUC for
//! that label is the Mann–Whitney probability that a step with trouble ahead scores above one without.

use std::path::Path;

use anyhow::{Context, Result};

use crate::agent::online_agent::OnlineAgent;
use crate::envs::perturb::Perturbations;
use crate::envs::seeds::EVAL_SEED_BASE;
use crate::envs::{Task, TaskOptions, TaskRecord};

/// One step as the study sees it.
#[derive(Debug, Clone)]
struct StepRecord {
    /// The three quantiles (NaN where the learner lacks the score), then the observation's norm.
    predictors: [f64; 4],
    reward: f64,
}

/// The predictors' names, in [`StepRecord::predictors`]' order (the scores' as `agent::unsure::Score` names
/// them).
pub const PREDICTORS: [&str; 4] = ["action_surprise", "critic_gap", "state_distance", "obs_norm"];

/// One perturbation setting's episodes. (In JSON a NaN is `null`, both ways.)
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Level {
    pub name: String,
    pub returns: Vec<f64>,
    /// Episodes that ended in a termination (a fall).
    pub falls: usize,
    /// The mean quantile of each score over all steps (NaN where the learner lacks it).
    #[serde(deserialize_with = "nan_for_null")]
    pub mean_quantiles: [f64; 3],
    /// Each predictor's ROC AUC over this level's steps (NaN if the level has steps of one label only).
    #[serde(deserialize_with = "nan_for_null")]
    pub auc: [f64; 4],
    pub steps: usize,
    /// Steps with trouble ahead.
    pub positives: usize,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Study {
    pub horizon: usize,
    /// The return-drop threshold: the 10th percentile of `horizon`-step reward sums without perturbation.
    #[serde(deserialize_with = "nan_for_null")]
    pub drop_below: f64,
    pub levels: Vec<Level>,
    /// Each predictor's ROC AUC over every level's steps together.
    #[serde(deserialize_with = "nan_for_null")]
    pub auc: [f64; 4],
    pub steps: usize,
    pub positives: usize,
}

/// serde_json writes a NaN (or an infinity) as `null`: read back, it is NaN again.
fn nan_for_null<'de, D: serde::Deserializer<'de>, T: NanForNull>(d: D) -> std::result::Result<T, D::Error> {
    T::read(d)
}

trait NanForNull: Sized {
    fn read<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error>;
}

impl NanForNull for f64 {
    fn read<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        Ok(<Option<f64> as serde::Deserialize>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

impl<const N: usize> NanForNull for [f64; N] {
    fn read<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let v = <Vec<Option<f64>> as serde::Deserialize>::deserialize(d)?;
        let n = v.len();
        v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect::<Vec<_>>().try_into()
            .map_err(|_| <D::Error as serde::de::Error>::invalid_length(n, &format!("{N} values").as_str()))
    }
}

/// The first line `fql bench unsure` prints, which [`parse_header`] reads back for `fql report --unsure`.
pub fn header(algo: &str, task: &str, checkpoint: &Path, env_steps: u64, episodes: usize, cpu: &str) -> String {
    format!("fql bench unsure: {algo} on {task} ({}, {env_steps} environment steps), {episodes} episodes per setting, on {cpu}", checkpoint.display())
}

/// The learner, the task and the CPU of a [`header`] line.
pub fn parse_header(line: &str) -> Option<(String, String, String)> {
    let (algo, rest) = line.strip_prefix("fql bench unsure: ")?.split_once(" on ")?;
    let (task, _) = rest.split_once(" (")?;
    let (_, cpu) = rest.rsplit_once(" episodes per setting, on ")?;
    Some((algo.to_string(), task.to_string(), cpu.to_string()))
}

/// Plays `episodes` evaluation episodes of `agent` on `task` without perturbation and then under each of
/// `settings` (name, perturbations), scoring every action. The agent must carry a calibration.
pub fn study(agent: &mut OnlineAgent, task: &TaskRecord, settings: &[(String, Perturbations)], episodes: usize, horizon: usize) -> Result<Study> {
    anyhow::ensure!(agent.calibration.is_some(), "the checkpoint has no unsure calibration (no replay buffer to calibrate on)");
    anyhow::ensure!(horizon > 0 && episodes > 0, "--horizon and --episodes are at least 1");
    let mut played: Vec<(String, Vec<(Vec<StepRecord>, bool)>)> = Vec::new();
    let none = std::iter::once(("none".to_string(), None));
    for (name, perturb) in none.chain(settings.iter().map(|(n, p)| (n.clone(), Some(p.clone())))) {
        let mut env = task.open(TaskOptions { perturb, ..TaskOptions::default() })?;
        let mut level = Vec::new();
        for i in 0..episodes {
            let mut obs = env.reset(EVAL_SEED_BASE + i as u64)?;
            let mut steps = Vec::new();
            let terminated = loop {
                let d = agent.policy(&obs)?;
                let a = agent.assess(&obs, &d)?.context("a calibrated model scores every policy action")?;
                let norm = obs.iter().map(|x| x * x).sum::<f64>().sqrt();
                let s = env.step(&d.env_action)?;
                steps.push(StepRecord { predictors: [a.quantiles[0], a.quantiles[1], a.quantiles[2], norm], reward: s.reward });
                obs = s.obs;
                if s.terminated || s.truncated {
                    break s.terminated;
                }
            };
            level.push((steps, terminated));
        }
        played.push((name, level));
    }
    let mut clean_sums: Vec<f64> = played[0].1.iter().flat_map(|(steps, _)| forward_sums(steps, horizon)).collect();
    clean_sums.sort_by(f64::total_cmp);
    let drop_below = clean_sums.get(clean_sums.len() / 10).copied().unwrap_or(f64::NEG_INFINITY);
    let mut all: Vec<([f64; 4], bool)> = Vec::new();
    let mut levels = Vec::new();
    for (name, level) in &played {
        let mut labelled = Vec::new();
        for (steps, terminated) in level {
            let sums = forward_sums(steps, horizon);
            for (t, (s, sum)) in steps.iter().zip(sums).enumerate() {
                let falls = *terminated && steps.len() - t <= horizon;
                labelled.push((s.predictors, falls || sum < drop_below));
            }
        }
        let mut mean_quantiles = [0.0; 3];
        for (k, m) in mean_quantiles.iter_mut().enumerate() {
            *m = labelled.iter().map(|(p, _)| p[k]).sum::<f64>() / labelled.len().max(1) as f64;
        }
        levels.push(Level {
            name: name.clone(),
            returns: level.iter().map(|(steps, _)| steps.iter().map(|s| s.reward).sum()).collect(),
            falls: level.iter().filter(|(_, t)| *t).count(),
            mean_quantiles,
            auc: std::array::from_fn(|k| auc(&labelled, k)),
            steps: labelled.len(),
            positives: labelled.iter().filter(|(_, y)| *y).count(),
        });
        all.extend(labelled);
    }
    Ok(Study { horizon, drop_below, auc: std::array::from_fn(|k| auc(&all, k)), steps: all.len(), positives: all.iter().filter(|(_, y)| *y).count(), levels })
}

/// For each step, the sum of its reward and those of the next `horizon - 1` steps (fewer at the end).
fn forward_sums(steps: &[StepRecord], horizon: usize) -> Vec<f64> {
    (0..steps.len()).map(|t| steps[t..(t + horizon).min(steps.len())].iter().map(|s| s.reward).sum()).collect()
}

/// The ROC AUC of predictor `k` for the labels: the probability that a positive scores above a negative
/// (ties count half), by ranks. NaN with no positive or no negative, or a predictor the learner lacks.
fn auc(labelled: &[([f64; 4], bool)], k: usize) -> f64 {
    let mut v: Vec<(f64, bool)> = labelled.iter().map(|(p, y)| (p[k], *y)).collect();
    if v.iter().any(|(x, _)| x.is_nan()) {
        return f64::NAN;
    }
    let pos = v.iter().filter(|(_, y)| *y).count();
    let neg = v.len() - pos;
    if pos == 0 || neg == 0 {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Mid-ranks of tied values.
    let (mut rank_sum, mut i) = (0.0f64, 0usize);
    while i < v.len() {
        let mut j = i;
        while j + 1 < v.len() && v[j + 1].0 == v[i].0 {
            j += 1;
        }
        let mid = (i + j) as f64 / 2.0 + 1.0;
        rank_sum += v[i..=j].iter().filter(|(_, y)| *y).count() as f64 * mid;
        i = j + 1;
    }
    (rank_sum - (pos * (pos + 1)) as f64 / 2.0) / (pos as f64 * neg as f64)
}

/// The mean and sample std of `xs` (NaN std for one value).
fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let std = if xs.len() > 1 { (xs.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() } else { f64::NAN };
    (mean, std)
}

impl Study {
    /// The figure of `fql bench unsure --plot`: per setting, in the order given, (a) the return, mean ± std
    /// over the episodes, (b) each score's mean quantile, (c) each predictor's ROC AUC for trouble ahead
    /// beside the observation norm's, with chance at 0.5; one panel above the other, `title` over them.
    pub fn plot(&self, title: &str, path: &Path) -> Result<()> {
        use plotters::prelude::*;
        let n = self.levels.len();
        // A segmented axis over `0..last` has a segment for each of 0..=last.
        let last = n.saturating_sub(1).max(1);
        let names: Vec<String> = self.levels.iter().map(|l| l.name.clone()).collect();
        let returns: Vec<(f64, f64)> = self.levels.iter().map(|l| mean_std(&l.returns)).collect();
        // One episode has no spread: its bar is the point alone.
        let spread = |r: &(f64, f64)| if r.1.is_nan() { 0.0 } else { r.1 };
        let lo = returns.iter().map(|r| r.0 - spread(r)).fold(f64::INFINITY, f64::min);
        let hi = returns.iter().map(|r| r.0 + spread(r)).fold(f64::NEG_INFINITY, f64::max);
        let pad = ((hi - lo) * 0.1).max(1.0);
        let series = self.plotted();
        let colours = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(110, 110, 110)];
        let f = |x: f64| if x.is_nan() { "-".to_string() } else { format!("{x:.3}") };
        let overall = series.iter().map(|&k| format!("{} {}", PREDICTORS[k], f(self.auc[k]))).collect::<Vec<_>>().join(", ");
        super::report::draw_png(path, (1200, 1080), |root| {
            let body = root.titled(title, ("sans-serif", 20))?;
            let panels = body.split_evenly((3, 1));
            let label = |x: &SegmentValue<usize>| match x {
                SegmentValue::CenterOf(i) | SegmentValue::Exact(i) => names.get(*i).cloned().unwrap_or_default(),
                SegmentValue::Last => String::new(),
            };
            let mut chart = ChartBuilder::on(&panels[0])
                .caption("(a) return per episode, mean ± std", ("sans-serif", 16))
                .margin(10)
                .x_label_area_size(28)
                .y_label_area_size(64)
                .build_cartesian_2d((0..last).into_segmented(), (lo - pad)..(hi + pad))?;
            chart.configure_mesh().disable_x_mesh().x_labels(n).x_label_formatter(&label).y_label_formatter(&|y| format!("{y:.0}")).draw()?;
            for (i, r) in returns.iter().enumerate() {
                let (x, s) = (|| SegmentValue::CenterOf(i), spread(r));
                chart.draw_series(std::iter::once(PathElement::new(vec![(x(), r.0 - s), (x(), r.0 + s)], BLACK.stroke_width(2))))?;
                chart.draw_series(std::iter::once(Circle::new((x(), r.0), 5, BLACK.filled())))?;
            }
            for (panel, caption, values) in [
                (&panels[1], "(b) mean quantile of each score among the held-out buffer states (1: past all of them)".to_string(), 0usize),
                (&panels[2], format!("(c) ROC AUC for a fall or return drop within {} steps (0.5: chance); all settings: {overall}", self.horizon), 1),
            ] {
                let mut chart = ChartBuilder::on(panel)
                    .caption(caption, ("sans-serif", 16))
                    .margin(10)
                    .x_label_area_size(28)
                    .y_label_area_size(64)
                    .build_cartesian_2d((0..last).into_segmented(), 0.0..1.0)?;
                chart.configure_mesh().disable_x_mesh().x_labels(n).x_label_formatter(&label).y_label_formatter(&|y| format!("{y:.1}")).draw()?;
                if values == 1 {
                    chart.draw_series(std::iter::once(PathElement::new(vec![(SegmentValue::Exact(0), 0.5), (SegmentValue::Last, 0.5)], BLACK.mix(0.4))))?;
                }
                for &k in series.iter().filter(|&&k| values == 1 || k < 3) {
                    let y = |l: &Level| if values == 0 { l.mean_quantiles[k] } else { l.auc[k] };
                    let points: Vec<(SegmentValue<usize>, f64)> = self.levels.iter().enumerate().filter(|(_, l)| !y(l).is_nan()).map(|(i, l)| (SegmentValue::CenterOf(i), y(l))).collect();
                    let colour = colours[k];
                    chart.draw_series(LineSeries::new(points.clone(), colour.stroke_width(2)))?
                        .label(PREDICTORS[k])
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(3)));
                    chart.draw_series(points.into_iter().map(|p| Circle::new(p, 4, colour.filled())))?;
                }
                chart.configure_series_labels().position(SeriesLabelPosition::LowerLeft).background_style(WHITE.mix(0.85)).border_style(BLACK).draw()?;
            }
            Ok(())
        })
    }

    /// The predictors the figure draws: the learner's scores (a TD3 or SAC checkpoint has no action
    /// surprise), then the baseline. A setting whose every step has trouble ahead (or none) has no AUC: its
    /// point is left out, not the series.
    fn plotted(&self) -> Vec<usize> {
        (0..4).filter(|&k| self.levels.iter().any(|l| !l.auc[k].is_nan() || (k < 3 && !l.mean_quantiles[k].is_nan()))).collect()
    }

    /// The table `fql bench unsure` prints.
    pub fn table(&self) -> String {
        let mut out = format!("{:<24} {:>8} {:>18} {:>6}  {:>9} {:>9} {:>9}   AUC {:>9} {:>9} {:>9} {:>9}   steps (trouble ahead)\n",
            "perturbation", "episodes", "return", "falls", "q surpr.", "q gap", "q dist.", "surprise", "gap", "distance", "obs norm");
        let f = |x: f64| if x.is_nan() { "-".to_string() } else { format!("{x:.3}") };
        for l in &self.levels {
            let (mean, std) = mean_std(&l.returns);
            out += &format!("{:<24} {:>8} {:>18} {:>6}  {:>9} {:>9} {:>9}       {:>9} {:>9} {:>9} {:>9}   {} ({})\n",
                l.name, l.returns.len(), format!("{mean:.1} ± {std:.1}"), l.falls, f(l.mean_quantiles[0]), f(l.mean_quantiles[1]), f(l.mean_quantiles[2]),
                f(l.auc[0]), f(l.auc[1]), f(l.auc[2]), f(l.auc[3]), l.steps, l.positives);
        }
        out += &format!("{:<24} {:>8} {:>18} {:>6}  {:>9} {:>9} {:>9}       {:>9} {:>9} {:>9} {:>9}   {} ({})\n",
            "all levels", "", "", "", "", "", "", f(self.auc[0]), f(self.auc[1]), f(self.auc[2]), f(self.auc[3]), self.steps, self.positives);
        out += &format!("trouble ahead: a termination within {} steps, or the next {} steps' reward below {:.3} (the 10th percentile without perturbation); AUC 0.5 is chance\n",
            self.horizon, self.horizon, self.drop_below);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn labelled(xs: &[(f64, bool)]) -> Vec<([f64; 4], bool)> {
        xs.iter().map(|&(x, y)| ([x, x, x, x], y)).collect()
    }

    #[test]
    fn auc_is_the_probability_a_positive_outscores_a_negative() {
        assert_eq!(auc(&labelled(&[(1.0, false), (2.0, false), (3.0, true), (4.0, true)]), 0), 1.0);
        assert_eq!(auc(&labelled(&[(1.0, true), (2.0, true), (3.0, false), (4.0, false)]), 0), 0.0);
        // Ties count half; one positive above one of two negatives and tied with the other: (1 + 0.5) / 2.
        assert_eq!(auc(&labelled(&[(1.0, false), (2.0, false), (2.0, true)]), 0), 0.75);
        assert!(auc(&labelled(&[(1.0, true), (2.0, true)]), 0).is_nan());
        let mut lacking = labelled(&[(1.0, true), (2.0, false)]);
        lacking[0].0[0] = f64::NAN;
        assert!(auc(&lacking, 0).is_nan());
        assert_eq!(auc(&lacking, 1), 0.0);
    }

    /// A study of a learner without the action surprise, one setting of a single episode: the figure is
    /// drawn at its size, and a path that cannot be written is named.
    #[test]
    fn the_study_plots_every_setting_and_names_a_bad_path() {
        let level = |name: &str, returns: Vec<f64>, q: f64| Level {
            name: name.into(),
            returns,
            falls: 1,
            mean_quantiles: [f64::NAN, q, q],
            auc: [f64::NAN, 0.6, 0.7, 0.5],
            steps: 100,
            positives: 10,
        };
        let study = Study {
            horizon: 20,
            drop_below: 1.0,
            levels: vec![level("none", vec![300.0, 320.0], 0.6), level("push-80", vec![250.0], 0.8), level("bias-0.2", vec![100.0, 200.0, 150.0], 0.95)],
            auc: [f64::NAN, 0.6, 0.7, 0.5],
            steps: 300,
            positives: 30,
        };
        assert_eq!(study.plotted(), [1, 2, 3]);
        // A setting with trouble ahead at every step has no AUC; the others' baseline is still drawn.
        let mut all_trouble = study.clone();
        all_trouble.levels[1].auc = [f64::NAN; 4];
        assert_eq!(all_trouble.plotted(), [1, 2, 3]);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("study.png");
        study.plot("td3 on Hopper-v4", &path).unwrap();
        let png = std::fs::read(&path).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let size = |at: usize| u32::from_be_bytes(png[at..at + 4].try_into().unwrap());
        assert_eq!((size(16), size(20)), (1200, 1080));
        let bad = dir.path().join("missing/study.png");
        assert!(study.plot("x", &bad).unwrap_err().to_string().contains("missing/study.png"));
    }

    /// A study written as `--json` writes it reads back the same, its NaNs (nulls) included; the header
    /// line gives back its learner, task and CPU.
    #[test]
    fn a_study_round_trips_through_its_json_line_and_header() {
        let study = Study {
            horizon: 20,
            drop_below: f64::NEG_INFINITY,
            levels: vec![Level { name: "none".into(), returns: vec![1.5, 2.5], falls: 1, mean_quantiles: [f64::NAN, 0.25, 0.5], auc: [f64::NAN, 0.5, 0.75, f64::NAN], steps: 10, positives: 2 }],
            auc: [f64::NAN, 0.5, 0.75, 0.25],
            steps: 10,
            positives: 2,
        };
        let back: Study = serde_json::from_str(&serde_json::to_string(&study).unwrap()).unwrap();
        let bits = |xs: &[f64]| xs.iter().map(|x| if x.is_nan() { u64::MAX } else { x.to_bits() }).collect::<Vec<_>>();
        assert_eq!(bits(&back.auc), bits(&study.auc));
        assert_eq!(bits(&back.levels[0].auc), bits(&study.levels[0].auc));
        assert_eq!(bits(&back.levels[0].mean_quantiles), bits(&study.levels[0].mean_quantiles));
        assert!(back.drop_below.is_nan() && back.levels[0].returns == [1.5, 2.5]);
        let short = r#"{"horizon":1,"drop_below":0,"levels":[],"auc":[0.5,0.5],"steps":0,"positives":0}"#;
        assert!(serde_json::from_str::<Study>(short).unwrap_err().to_string().contains("4 values"));
        let line = header("fql", "Hopper-v4", Path::new("/runs/a (copy)/checkpoint"), 100, 10, "AMD EPYC (x)");
        assert_eq!(parse_header(&line), Some(("fql".to_string(), "Hopper-v4".to_string(), "AMD EPYC (x)".to_string())));
        assert_eq!(parse_header("fql report"), None);
    }

    #[test]
    fn forward_sums_cover_the_horizon_and_shrink_at_the_end() {
        let steps: Vec<StepRecord> = [1.0, 2.0, 3.0, 4.0].iter().map(|&r| StepRecord { predictors: [0.0; 4], reward: r }).collect();
        assert_eq!(forward_sums(&steps, 2), [3.0, 5.0, 7.0, 4.0]);
    }
}
