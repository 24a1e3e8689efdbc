//! `fql report --unsure`: the tables of docs/unsure.md, rebuilt from what `fql bench unsure --json` printed
//! (kept in `benches/results/unsure-study/`). Files are grouped by name without the seed (`HalfCheetah-v4-td3`
//! from `HalfCheetah-v4-td3-s0.txt`), a group's checkpoints being its samples: (1) per group, each score's AUC
//! over all settings against the observation norm's; (2) every group against each group above it on the same
//! task, setting by setting (return) and score by score (AUC); (3) every checkpoint's own rows. Every verdict
//! is the project's one test ([`super::report::welch`]) on the per-checkpoint values.

use std::path::Path;

use anyhow::{ensure, Context, Result};

use super::report::{welch_cells, MeanStd, ALPHA};
use super::unsure_study::{parse_header, Study, PREDICTORS};

/// The observation norm's index in [`PREDICTORS`]: the baseline every score is held against.
const BASELINE: usize = 3;

/// One checkpoint's study as `fql bench unsure --json` printed it.
#[derive(Debug)]
pub struct StudyOutput {
    /// The file's name without its extension: `HalfCheetah-v4-td3-s0`.
    pub name: String,
    /// The name without its seed (`-sN`): the group it is a sample of.
    pub group: String,
    pub algo: String,
    pub task: String,
    /// The build and machine that measured it (the build is recorded by outputs since this report).
    pub made_by: String,
    pub study: Study,
}

/// Reads one output of `fql bench unsure --json`: the header line first, the JSON line last.
pub fn load(path: &Path) -> Result<StudyOutput> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let first = text.lines().next().unwrap_or_default();
    let (algo, task, cpu) = parse_header(first)
        .with_context(|| format!("{}: not what `fql bench unsure` prints (its first line is {first:?})", path.display()))?;
    let json = text.lines().rev().find(|l| l.starts_with('{'))
        .with_context(|| format!("{}: no JSON line (`fql bench unsure` prints one with --json)", path.display()))?;
    #[derive(serde::Deserialize)]
    struct Line {
        predictors: Vec<String>,
        made_by: Option<String>,
        study: Study,
    }
    let line: Line = serde_json::from_str(json).with_context(|| format!("{}: its JSON line", path.display()))?;
    ensure!(line.predictors == PREDICTORS, "{}: predictors {:?}, expected {PREDICTORS:?}", path.display(), line.predictors);
    ensure!(!line.study.levels.is_empty(), "{}: a study without settings", path.display());
    let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let made_by = line.made_by.unwrap_or_else(|| format!("build not recorded, on {cpu}"));
    Ok(StudyOutput { group: group_of(&name).to_string(), name, algo, task, made_by, study: line.study })
}

/// `name` without a trailing `-sN`.
fn group_of(name: &str) -> &str {
    match name.rsplit_once("-s") {
        Some((group, seed)) if !seed.is_empty() && seed.bytes().all(|b| b.is_ascii_digit()) => group,
        _ => name,
    }
}

fn row(cells: &[String]) -> String {
    format!("| {} |\n", cells.join(" | "))
}

fn three(x: f64) -> String {
    if x.is_nan() { "–".to_string() } else { format!("{x:.3}") }
}

fn mean_std3(xs: &[f64]) -> String {
    let m = MeanStd::of(xs);
    format!("{:.3} ± {:.3}", m.mean, m.std)
}

/// The groups in the order their first file was given, each with its checkpoints in the order given.
fn groups(outputs: &[StudyOutput]) -> Vec<(&str, Vec<&StudyOutput>)> {
    let mut groups: Vec<(&str, Vec<&StudyOutput>)> = Vec::new();
    for o in outputs {
        match groups.iter_mut().find(|(g, _)| *g == o.group) {
            Some((_, members)) => members.push(o),
            None => groups.push((&o.group, vec![o])),
        }
    }
    groups
}

/// The predictors every checkpoint of `members` has an AUC over all settings for.
fn predictors_of(members: &[&StudyOutput]) -> Vec<usize> {
    (0..PREDICTORS.len()).filter(|&k| members.iter().all(|o| !o.study.auc[k].is_nan())).collect()
}

/// The three tables and the line that says how to read them.
pub fn tables(outputs: &[StudyOutput]) -> Result<String> {
    ensure!(!outputs.is_empty(), "no study outputs");
    let groups = groups(outputs);
    for (g, members) in &groups {
        let o = members[0];
        ensure!(members.iter().all(|m| (&m.algo, &m.task) == (&o.algo, &o.task)), "{g}: its files hold more than one learner or task");
    }
    let mut s = String::new();

    // (1) Each score against the observation norm, over all settings, per group.
    s += "| checkpoints | predictor | AUC over all settings | − obs_norm: difference, Welch t (df), p | |\n|---|---|---|---|---|\n";
    for (g, members) in &groups {
        let label = format!("{g} ({})", members.len());
        let auc = |k: usize| members.iter().map(|o| o.study.auc[k]).collect::<Vec<f64>>();
        for k in predictors_of(members) {
            let test = if k == BASELINE || members.len() < 2 { " | ".to_string() } else { welch_cells(&auc(k), &auc(BASELINE), 3) };
            s += &row(&[label.clone(), PREDICTORS[k].to_string(), mean_std3(&auc(k)), test]);
        }
    }

    // (2) Each group against every group above it on the same task.
    let mut compared = String::new();
    for (j, (g, members)) in groups.iter().enumerate() {
        for (first, first_members) in groups[..j].iter().filter(|(_, f)| f[0].task == members[0].task) {
            for level in &first_members[0].study.levels {
                let mean_returns = |ms: &[&StudyOutput]| -> Option<Vec<f64>> {
                    ms.iter().map(|o| o.study.levels.iter().find(|l| l.name == level.name).map(|l| MeanStd::of(&l.returns).mean)).collect()
                };
                let (Some(a), Some(b)) = (mean_returns(members), mean_returns(first_members)) else { continue };
                let test = if a.len() < 2 || b.len() < 2 { " | ".to_string() } else { welch_cells(&a, &b, 1) };
                compared += &row(&[g.to_string(), first.to_string(), format!("return, {}", level.name), MeanStd::of(&a).to_string(), MeanStd::of(&b).to_string(), test]);
            }
            let theirs = predictors_of(first_members);
            for k in predictors_of(members).into_iter().filter(|k| theirs.contains(k)) {
                let auc = |ms: &[&StudyOutput]| ms.iter().map(|o| o.study.auc[k]).collect::<Vec<f64>>();
                let (a, b) = (auc(members), auc(first_members));
                let test = if a.len() < 2 || b.len() < 2 { " | ".to_string() } else { welch_cells(&a, &b, 3) };
                compared += &row(&[g.to_string(), first.to_string(), format!("AUC {}, all settings", PREDICTORS[k]), mean_std3(&a), mean_std3(&b), test]);
            }
        }
    }
    if !compared.is_empty() {
        s += "\n| checkpoints | against | measure | value | against | difference, Welch t (df), p | |\n|---|---|---|---|---|---|---|\n";
        s += &compared;
    }

    // (3) Every checkpoint, every setting.
    s += "\n| checkpoint | setting | return | falls | q action_surprise | q critic_gap | q state_distance | AUC action_surprise | AUC critic_gap | AUC state_distance | AUC obs_norm | steps (trouble ahead) |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    for o in outputs {
        for l in &o.study.levels {
            let mut cells = vec![o.name.clone(), l.name.clone(), MeanStd::of(&l.returns).to_string(), format!("{}/{}", l.falls, l.returns.len())];
            cells.extend(l.mean_quantiles.iter().map(|&q| three(q)));
            cells.extend(l.auc.iter().map(|&a| three(a)));
            cells.push(format!("{} ({})", l.steps, l.positives));
            s += &row(&cells);
        }
        let mut cells = vec![o.name.clone(), format!("all {}", o.study.levels.len()), String::new(), String::new(), String::new(), String::new(), String::new()];
        cells.extend(o.study.auc.iter().map(|&a| three(a)));
        cells.push(format!("{} ({})", o.study.steps, o.study.positives));
        s += &row(&cells);
    }

    let mut horizons: Vec<String> = outputs.iter().map(|o| o.study.horizon.to_string()).collect();
    horizons.sort();
    horizons.dedup();
    let horizons = horizons.join(" or ");
    s += &format!(
        "\nTrouble ahead: a fall within {horizons} steps or the next steps' reward below the 10th percentile of the unperturbed episodes'; AUC 0.5 is chance. \
         Better / worse / level: Welch's two-sided t-test on the per-checkpoint values, α = {ALPHA} (level: no difference shown); \
         ± is the sample standard deviation (n − 1) over a group's checkpoints, and over a checkpoint's episodes in its own rows.\n"
    );
    let mut makers: Vec<String> = outputs.iter().map(|o| o.made_by.clone()).collect();
    makers.sort();
    makers.dedup();
    s += &format!("Measured by: {}.\n", makers.join("; "));
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiments::unsure_study::{header, Level};

    fn output(dir: &Path, name: &str, algo: &str, auc: [f64; 4], none_return: f64) -> std::path::PathBuf {
        let level = |name: &str, r: f64| Level { name: name.into(), returns: vec![r - 1.0, r + 1.0], falls: 0, mean_quantiles: [f64::NAN, 0.5, 0.5], auc, steps: 100, positives: 10 };
        let study = Study { horizon: 20, drop_below: 1.0, levels: vec![level("none", none_return), level("push-40", none_return - 10.0)], auc, steps: 200, positives: 20 };
        let path = dir.join(format!("{name}.txt"));
        let text = format!(
            "{}\nsetting push-40: {{}}\nperturbation ...\n{}\n",
            header(algo, "Hopper-v4", Path::new("/runs/x/checkpoint"), 1000, 2, "AMD EPYC"),
            serde_json::json!({ "predictors": PREDICTORS, "study": study })
        );
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn groups_are_named_without_the_seed() {
        assert_eq!(group_of("HalfCheetah-v4-td3-s12"), "HalfCheetah-v4-td3");
        assert_eq!(group_of("randomised-Hopper-v4-fql-s0"), "randomised-Hopper-v4-fql");
        assert_eq!(group_of("Hopper-v4-td3-sx"), "Hopper-v4-td3-sx");
        assert_eq!(group_of("plain"), "plain");
    }

    /// Two groups of two seeds: each score is held against the norm with Welch's test, the second group
    /// against the first setting by setting, and every checkpoint has its rows; a score a learner lacks is
    /// left out of the first two tables and shown as "–" in its own rows.
    #[test]
    fn the_tables_hold_each_group_against_the_norm_and_each_other() {
        let dir = tempfile::tempdir().unwrap();
        let files = [
            output(dir.path(), "Hopper-v4-td3-s0", "td3", [f64::NAN, 0.60, 0.80, 0.40], 300.0),
            output(dir.path(), "Hopper-v4-td3-s1", "td3", [f64::NAN, 0.62, 0.82, 0.42], 310.0),
            output(dir.path(), "r-Hopper-v4-td3-s0", "td3", [f64::NAN, 0.50, 0.60, 0.50], 100.0),
            output(dir.path(), "r-Hopper-v4-td3-s1", "td3", [f64::NAN, 0.52, 0.66, 0.52], 110.0),
        ];
        let outputs: Vec<StudyOutput> = files.iter().map(|f| load(f).unwrap()).collect();
        let t = tables(&outputs).unwrap();
        let (_, _, p) = super::super::report::welch(&[0.80, 0.82], &[0.40, 0.42]);
        assert!(p < ALPHA);
        assert!(t.contains(&format!("| Hopper-v4-td3 (2) | state_distance | 0.810 ± 0.014 | {} |\n", welch_cells(&[0.80, 0.82], &[0.40, 0.42], 3))), "{t}");
        assert!(t.contains("| Hopper-v4-td3 (2) | obs_norm | 0.410 ± 0.014 |  |  |\n"), "{t}");
        assert!(!t.contains("| action_surprise |"), "{t}");
        assert!(t.contains(&format!("| r-Hopper-v4-td3 | Hopper-v4-td3 | return, none | 105.0 ± 7.1 | 305.0 ± 7.1 | {} |\n", welch_cells(&[100.0, 110.0], &[300.0, 310.0], 1))), "{t}");
        assert!(t.contains("| r-Hopper-v4-td3 | Hopper-v4-td3 | return, push-40 |"), "{t}");
        assert!(t.contains("| r-Hopper-v4-td3 | Hopper-v4-td3 | AUC state_distance, all settings | 0.630 ± 0.042 | 0.810 ± 0.014 |"), "{t}");
        assert!(t.contains("worse"), "{t}");
        assert!(t.contains("| Hopper-v4-td3-s1 | push-40 | 300.0 ± 1.4 | 0/2 | – | 0.500 | 0.500 | – | 0.620 | 0.820 | 0.420 | 100 (10) |\n"), "{t}");
        assert!(t.contains("| Hopper-v4-td3-s1 | all 2 |  |  |  |  |  | – | 0.620 | 0.820 | 0.420 | 200 (20) |\n"), "{t}");
        assert!(t.contains("Measured by: build not recorded, on AMD EPYC."), "{t}");
        assert!(t.contains("a fall within 20 steps"), "{t}");
        // The first line is the first table's, as published_tables reads it.
        assert!(t.starts_with("| checkpoints | predictor |"));
    }

    #[test]
    fn a_file_that_is_not_a_study_is_named_and_refused() {
        let dir = tempfile::tempdir().unwrap();
        let not = dir.path().join("notes.txt");
        std::fs::write(&not, "hello\n").unwrap();
        let e = load(&not).unwrap_err().to_string();
        assert!(e.contains("notes.txt") && e.contains("not what `fql bench unsure` prints"), "{e}");
        let good = output(dir.path(), "Hopper-v4-td3-s0", "td3", [0.5; 4], 1.0);
        let text = std::fs::read_to_string(&good).unwrap();
        let no_json = dir.path().join("no-json.txt");
        std::fs::write(&no_json, text.lines().next().unwrap()).unwrap();
        assert!(format!("{:#}", load(&no_json).unwrap_err()).contains("no JSON line"));
        let cut = dir.path().join("cut.txt");
        std::fs::write(&cut, &text[..text.len() - 40]).unwrap();
        assert!(format!("{:#}", load(&cut).unwrap_err()).contains("cut.txt: its JSON line"));
        assert!(format!("{:#}", load(&dir.path().join("missing.txt")).unwrap_err()).contains("missing.txt"));
        // Two learners under one group name are refused.
        let other = output(dir.path(), "Hopper-v4-td3-s1", "fql", [0.5; 4], 1.0);
        let both = [load(&good).unwrap(), load(&other).unwrap()];
        assert!(tables(&both).unwrap_err().to_string().contains("more than one learner"));
    }
}
