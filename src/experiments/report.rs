//! `fql report`: the paper's Step / Seed / Final metrics (algorithm §7) over runs, and learning-curve plots.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::train::run_dir::{read_json_lines, read_json_lines_if_written, ActionHistograms, Evaluation, LossesLine, RunInfo, ACTIONS_FILE, EVALUATIONS_FILE, LOSSES_FILE};
use crate::telemetry::{CriticError, Friction};

/// One run directory as `fql train` left it.
pub struct RunData {
    pub dir: PathBuf,
    pub info: RunInfo,
    pub evaluations: Vec<Evaluation>,
    /// The step of its latest checkpoint: short of `info.steps`, the run is still going (or was stopped).
    pub checkpointed: u64,
}

impl RunData {
    pub fn complete(&self) -> bool {
        self.checkpointed >= self.info.steps
    }
}

pub fn load_run(dir: &Path) -> Result<RunData> {
    let info = RunInfo::load(dir)?;
    let evaluations: Vec<Evaluation> = read_json_lines(&dir.join(EVALUATIONS_FILE))?;
    // A run's logs kept without its checkpoints (benches/results/) reached their last evaluation.
    let checkpointed = match super::grid::checkpointed_step(dir) {
        Some(step) => step,
        None if !dir.join(crate::train::run_dir::CHECKPOINT_DIR).exists() => evaluations.last().map_or(0, |e| e.step),
        None => 0,
    };
    Ok(RunData { dir: dir.to_path_buf(), info, evaluations, checkpointed })
}

/// Mean and sample standard deviation (ddof 1; 0 for a single value).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

impl MeanStd {
    pub fn of(values: &[f64]) -> MeanStd {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let std = if values.len() > 1 { (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() } else { 0.0 };
        MeanStd { mean, std }
    }
}

impl std::fmt::Display for MeanStd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.1} ± {:.1}", self.mean, self.std)
    }
}

/// The metrics of one (task, algorithm) over its seeds.
pub struct Summary {
    pub task: String,
    pub algo: String,
    pub seeds: Vec<u64>,
    /// Evaluation steps every seed reached.
    pub steps: Vec<u64>,
    /// Mean and std over seeds at each of `steps`.
    pub curve: Vec<MeanStd>,
    /// At the step where the mean curve peaks.
    pub step: MeanStd,
    pub step_at: u64,
    /// Of each seed's best evaluation.
    pub seed: MeanStd,
    /// Each seed's last evaluation, in the order of `seeds` (the paper's Final is their mean ± std).
    pub finals: Vec<f64>,
    /// Each seed's mean over the shared evaluation steps (the whole curve), in the order of `seeds`.
    pub run_means: Vec<f64>,
    /// The runs short of their steps (`seed N at step S of T`): a partial grid's numbers, not a result.
    pub partial: Vec<String>,
}

impl Summary {
    /// The paper's Final: mean ± std over seeds of each seed's last evaluation.
    pub fn final_(&self) -> MeanStd {
        MeanStd::of(&self.finals)
    }
}

/// The learner's name with the settings its run changed from the task's shipped config (`fql
/// [fql.kl_free_bits=0.25]`), so that variants of one learner are reported apart. Evaluation and telemetry
/// settings, which change no learning, are left out; so is everything of a run without a readable config.
pub fn learner_label(r: &RunData) -> String {
    let algo = r.info.algo.to_string();
    let flat = |text: &str| -> BTreeMap<String, String> {
        let mut out = BTreeMap::new();
        if let Ok(t) = toml::from_str::<toml::Table>(text) {
            for (section, v) in t {
                if let toml::Value::Table(keys) = v {
                    for (k, v) in keys {
                        out.insert(format!("{section}.{k}"), v.to_string());
                    }
                }
            }
        }
        out
    };
    let (Ok(defaults), Ok(text)) = (crate::agent::config::Config::for_task_named(&r.info.task, &[]), std::fs::read_to_string(r.dir.join(crate::train::run_dir::CONFIG_FILE))) else { return algo };
    let (ours, shipped) = (flat(&text), flat(&defaults.to_toml()));
    let own = [format!("{algo}."), "common.".to_string()];
    let changed: Vec<String> = ours
        .iter()
        .filter(|(k, v)| own.iter().any(|p| k.starts_with(p.as_str())) && !k.starts_with("common.eval_") && shipped.get(*k) != Some(*v))
        .map(|(k, v)| format!("{k}={}", v.trim_matches('"')))
        .collect();
    if changed.is_empty() { algo } else { format!("{algo} [{}]", changed.join(", ")) }
}

/// The tasks of `runs`, each once, in the order they first appear.
fn tasks_in_order(runs: &[RunData]) -> Vec<&str> {
    let mut tasks: Vec<&str> = Vec::new();
    for r in runs {
        if !tasks.contains(&r.info.task.as_str()) {
            tasks.push(&r.info.task);
        }
    }
    tasks
}

/// The runs grouped by task and learner ([`learner_label`]): tasks in the order they first appear among
/// `runs`, and within a task its learners in the order they first appear, so that a table's rows follow the
/// command line (`fql report …-{fql,td3,sac,ddpg}-s*`) and each task's rows stay together.
fn by_learner(runs: &[RunData]) -> Vec<((String, String), Vec<&RunData>)> {
    let mut groups: Vec<((String, String), Vec<&RunData>)> = Vec::new();
    for r in runs {
        let key = (r.info.task.clone(), learner_label(r));
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, group)) => group.push(r),
            None => groups.push((key, vec![r])),
        }
    }
    let tasks = tasks_in_order(runs);
    groups.sort_by_key(|((task, _), _)| tasks.iter().position(|t| t == task));
    groups
}

/// Groups runs by task and learner (with its changed settings, [`learner_label`]) and computes Step / Seed /
/// Final on the evaluation steps all seeds share.
pub fn summarize(runs: &[RunData]) -> Result<Vec<Summary>> {
    let mut out = Vec::new();
    for ((task, algo), group) in by_learner(runs) {
        let partial: Vec<String> = group.iter().filter(|r| !r.complete())
            .map(|r| format!("seed {} at step {} of {}", r.info.seed, r.checkpointed, r.info.steps)).collect();
        // A run that has not evaluated yet has nothing to add; it is listed as partial.
        let mut group: Vec<&RunData> = group.into_iter().filter(|r| !r.evaluations.is_empty() || r.complete()).collect();
        group.sort_by_key(|r| r.info.seed);
        if group.is_empty() {
            continue;
        }
        let mut steps: Vec<u64> = group[0].evaluations.iter().map(|e| e.step).collect();
        for r in &group[1..] {
            steps.retain(|s| r.evaluations.iter().any(|e| e.step == *s));
        }
        if steps.is_empty() {
            let dirs: Vec<String> = group.iter().map(|r| r.dir.display().to_string()).collect();
            bail!("{task} / {algo}: the runs {dirs:?} share no evaluation step");
        }
        let at = |r: &RunData, s: u64| r.evaluations.iter().find(|e| e.step == s).map(|e| e.mean).expect("shared step");
        let curve: Vec<MeanStd> = steps.iter().map(|&s| MeanStd::of(&group.iter().map(|r| at(r, s)).collect::<Vec<_>>())).collect();
        // `max_by` keeps the last of equal elements: a tie (a saturated policy's flat curve) picks the latest step.
        let peak = (0..curve.len()).max_by(|&a, &b| curve[a].mean.total_cmp(&curve[b].mean)).expect("non-empty");
        let best: Vec<f64> = group.iter().map(|r| steps.iter().map(|&s| at(r, s)).fold(f64::NEG_INFINITY, f64::max)).collect();
        let last: Vec<f64> = group.iter().map(|r| at(r, *steps.last().expect("non-empty"))).collect();
        let run_means: Vec<f64> = group.iter().map(|r| steps.iter().map(|&s| at(r, s)).sum::<f64>() / steps.len() as f64).collect();
        out.push(Summary {
            seeds: group.iter().map(|r| r.info.seed).collect(),
            step: curve[peak],
            step_at: steps[peak],
            seed: MeanStd::of(&best),
            finals: last,
            run_means,
            steps,
            curve,
            task,
            algo,
            partial,
        });
    }
    Ok(out)
}

/// The summaries as a Markdown table in the layout of the paper's Table 3. A row with runs still going is
/// marked `(partial)`, and a note under the table says where each of them stands.
pub fn table(summaries: &[Summary]) -> String {
    let mut s = String::from("| task | algorithm | seeds | steps | Step | Seed | Final | final per seed |\n|---|---|---|---|---|---|---|---|\n");
    for m in summaries {
        let mark = if m.partial.is_empty() { "" } else { " (partial)" };
        let per_seed: Vec<String> = m.seeds.iter().zip(&m.finals).map(|(seed, v)| format!("s{seed} {v:.1}")).collect();
        s.push_str(&format!(
            "| {} | {}{mark} | {} | {} | {} (at {}) | {} | {} | {} |\n",
            m.task, m.algo, m.seeds.len(), m.steps.last().copied().unwrap_or(0), m.step, m.step_at, m.seed, m.final_(), per_seed.join(", ")
        ));
    }
    for m in summaries.iter().filter(|m| !m.partial.is_empty()) {
        s.push_str(&format!("\n(partial) {} / {}: still going or stopped short: {}.", m.task, m.algo, m.partial.join(", ")));
    }
    if summaries.iter().any(|m| !m.partial.is_empty()) {
        s.push('\n');
    }
    s
}

/// The one test behind every "better / worse / level" this project publishes: Welch's two-sided t-test on the
/// per-seed values of a measure, at α = 0.05. With 3 seeds a side it tells only large differences apart;
/// "level" means no difference was shown, not that the learners are equal.
pub const ALPHA: f64 = 0.05;

/// Welch's two-sided t-test of two samples: the statistic (positive when `a`'s mean is higher), its degrees of
/// freedom (Welch–Satterthwaite) and the p-value. Both spreads zero: p is 1 for equal means, 0 otherwise.
pub fn welch(a: &[f64], b: &[f64]) -> (f64, f64, f64) {
    let (x, y) = (MeanStd::of(a), MeanStd::of(b));
    let (va, vb) = (x.std * x.std / a.len() as f64, y.std * y.std / b.len() as f64);
    let se = (va + vb).sqrt();
    if se == 0.0 {
        return if x.mean == y.mean { (0.0, f64::NAN, 1.0) } else { ((x.mean - y.mean).signum() * f64::INFINITY, f64::NAN, 0.0) };
    }
    let t = (x.mean - y.mean) / se;
    let df = (va + vb).powi(2) / (va * va / (a.len() as f64 - 1.0) + vb * vb / (b.len() as f64 - 1.0));
    // P(|T| ≥ |t|) for Student's t with df degrees of freedom: I_{df/(df+t²)}(df/2, 1/2).
    let p = regularized_beta(df / (df + t * t), df / 2.0, 0.5);
    (t, df, p)
}

/// The verdict of [`welch`] for `a` against `b`.
pub fn verdict(a: &[f64], b: &[f64]) -> &'static str {
    let (t, _, p) = welch(a, b);
    match (p < ALPHA, t > 0.0) {
        (false, _) => "level",
        (true, true) => "better",
        (true, false) => "worse",
    }
}

/// Two table cells for `a` against `b`: "difference, t = T (df), p = P" (the difference with `decimals`
/// places) and the [`verdict`].
pub fn welch_cells(a: &[f64], b: &[f64], decimals: usize) -> String {
    let (t, df, p) = welch(a, b);
    let diff = MeanStd::of(a).mean - MeanStd::of(b).mean;
    let p = if p < 0.001 { "p < 0.001".to_string() } else { format!("p = {p:.3}") };
    let df = if df.is_finite() { format!(" ({df:.1})") } else { String::new() };
    format!("{diff:+.decimals$}, t = {t:.2}{df}, {p} | {}", verdict(a, b))
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, 9 terms: about 15 significant digits).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [0.999_999_999_999_809_9, 676.520_368_121_885_1, -1_259.139_216_722_402_8, 771.323_428_777_653_1,
                         -176.615_029_162_140_6, 12.507_343_278_686_905, -0.138_571_095_265_720_12, 9.984_369_578_019_572e-6, 1.505_632_735_149_311_6e-7];
    if x < 0.5 {
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let t = x + 7.5;
    let sum = C[1..].iter().enumerate().fold(C[0], |acc, (i, c)| acc + c / (x + i as f64 + 1.0));
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + sum.ln()
}

/// The regularized incomplete beta function I_x(a, b), by its continued fraction (modified Lentz).
fn regularized_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    // The fraction converges fast for x below (a + 1) / (a + b + 2); above it, the symmetry I_x(a, b) = 1 − I_{1−x}(b, a).
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - regularized_beta(1.0 - x, b, a);
    }
    let front = (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp() / a;
    let tiny = 1e-300;
    let (mut c, mut d) = (1.0, 1.0 - (a + b) * x / (a + 1.0));
    d = 1.0 / if d.abs() < tiny { tiny } else { d };
    let mut f = d;
    for m in 1..300 {
        let m = m as f64;
        for numerator in [m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)), -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0))] {
            d = 1.0 + numerator * d;
            d = 1.0 / if d.abs() < tiny { tiny } else { d };
            c = 1.0 + numerator / c;
            c = if c.abs() < tiny { tiny } else { c };
            f *= c * d;
        }
        if (c * d - 1.0).abs() < 1e-15 {
            break;
        }
    }
    front * f
}

/// Every pair of a task's learners (each row against every row above it, in the order the runs were given),
/// by [`welch`] on two measures: Final (each seed's last evaluation) and the run's mean (each seed's mean over
/// all its shared evaluations, the whole curve). The table every comparison in the docs is read from.
pub fn comparison_table(summaries: &[Summary]) -> String {
    let mut s = String::new();
    let mut tasks: Vec<&str> = summaries.iter().map(|m| m.task.as_str()).collect();
    tasks.dedup();
    for task in tasks {
        let group: Vec<&Summary> = summaries.iter().filter(|m| m.task == task).collect();
        if group.len() < 2 || group.iter().any(|m| m.seeds.len() < 2) {
            continue;
        }
        if s.is_empty() {
            s.push_str("| task | algorithm | against | Final: difference, Welch t (df), p | Final | run's mean: difference, Welch t (df), p | run's mean |\n|---|---|---|---|---|---|---|\n");
        }
        let cell = |a: &[f64], b: &[f64]| welch_cells(a, b, 1);
        for (j, m) in group.iter().enumerate().skip(1) {
            for first in &group[..j] {
                s.push_str(&format!("| {task} | {} | {} | {} | {} |\n", m.algo, first.algo, cell(&m.finals, &first.finals), cell(&m.run_means, &first.run_means)));
            }
        }
    }
    if !s.is_empty() {
        s.push_str(&format!("\nBetter / worse / level: Welch's two-sided t-test on the per-seed values, α = {ALPHA} (level: no difference shown); \
                             ± is the sample standard deviation over seeds (n − 1); Step is at the evaluation where the mean curve is highest (of tied ones, the last).\n"));
    }
    s
}

/// Which builds on which machines, in which precision, made the runs: one line when a single build on a single
/// machine made them all (a table that compares settings, not builds), else each maker with its runs, and the
/// runs made before this was recorded. Empty when no run recorded it.
pub fn made_by(runs: &[RunData]) -> String {
    let mut makers: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut unrecorded = 0;
    for r in runs {
        if r.info.made_by.is_empty() {
            unrecorded += 1;
            continue;
        }
        let last = r.info.made_by.len() - 1;
        for (i, m) in r.info.made_by.iter().enumerate() {
            // The kernels are the last maker's (run.json keeps one precision); builds before the CPU string
            // named them (`AMD EPYC (no amx_bf16)` for an AVX2 Zen and an AVX-512 one alike) get them here.
            let precision = match &r.info.precision {
                None => "precision not recorded".to_string(),
                Some(p) if i == last && !p.isa.is_empty() && !m.cpu.contains(&p.isa) => format!("{} ({})", p.precision, p.isa),
                Some(p) => p.precision.to_string(),
            };
            let name = crate::train::run_dir::run_name(&r.dir);
            let steps = if m.from_step == 0 { name } else { format!("{name} from step {}", m.from_step) };
            makers.entry(format!("{m}, {precision}")).or_default().push(steps);
        }
    }
    if makers.is_empty() {
        return String::new();
    }
    let mut s = String::new();
    if makers.len() == 1 && unrecorded == 0 {
        let (maker, made) = makers.iter().next().unwrap();
        s.push_str(&format!("Made by {maker}: all {} runs.\n", made.len()));
        return s;
    }
    s.push_str("Made by more than one build or machine (compare with care):\n");
    for (maker, made) in &makers {
        s.push_str(&format!("- {maker}: {}\n", made.join(", ")));
    }
    if unrecorded > 0 {
        s.push_str(&format!("- not recorded: {unrecorded} runs\n"));
    }
    s
}

/// What the critics say about themselves (algorithm §8), per task and algorithm: each seed's evaluations in the
/// second half of its run that measured the critic, averaged, then mean ± std over seeds. Empty when no run
/// measured it (runs shorter than `telemetry.friction_min_run_steps`).
pub fn critic_table(runs: &[RunData]) -> String {
    // Per seed: mean bias, |error| and true return, and θ where every one of its evaluations has it.
    let mut groups: Vec<((String, String), Vec<([f64; 3], Option<f64>)>)> = Vec::new();
    for (key, group) in by_learner(runs) {
        let mut rows = Vec::new();
        for r in group {
            let late: Vec<(&CriticError, Option<&Friction>)> = r.evaluations.iter()
                .filter(|e| 2 * e.step > r.info.steps)
                .filter_map(|e| Some((e.critic.as_ref()?, e.friction.as_ref())))
                .collect();
            if late.is_empty() {
                continue;
            }
            let mean = |values: Vec<f64>| values.iter().sum::<f64>() / values.len() as f64;
            let errors = [mean(late.iter().map(|(c, _)| c.bias).collect()), mean(late.iter().map(|(c, _)| c.abs).collect()),
                          mean(late.iter().map(|(c, _)| c.true_return).collect())];
            let theta = late.iter().map(|(_, f)| f.map(|f| f.theta)).collect::<Option<Vec<f64>>>().map(mean);
            rows.push((errors, theta));
        }
        if !rows.is_empty() {
            groups.push((key, rows));
        }
    }
    if groups.is_empty() {
        return String::new();
    }
    let mut s = String::from("| task | algorithm | seeds | Q − true return | \\|Q − true return\\| | true return | θ (rad) |\n|---|---|---|---|---|---|---|\n");
    for ((task, algo), rows) in groups {
        let col = |i: usize| MeanStd::of(&rows.iter().map(|r| r.0[i]).collect::<Vec<_>>());
        let theta = match rows.iter().map(|r| r.1).collect::<Option<Vec<f64>>>() {
            Some(thetas) => {
                let t = MeanStd::of(&thetas);
                format!("{:.2} ± {:.2}", t.mean, t.std)
            }
            None => "–".into(),
        };
        s.push_str(&format!("| {task} | {algo} | {} | {} | {} | {} | {theta} |\n", rows.len(), col(0), col(1), col(2)));
    }
    s.push_str("\nThe critic's error at evaluation states, second half of each run (algorithm §8): Q1(s, π(s)) against the true \
                discounted return of that action and the policy after it; positive is over-estimation.\n");
    s
}

/// Every evaluation of every run, one table per task: a row per evaluation step, a column per run (its learner
/// as in the other tables and its seed), in the order the runs were given; `–` where a run has no evaluation
/// at that step (still going, or evaluated on another schedule).
pub fn evaluations_table(runs: &[RunData]) -> String {
    let mut s = String::new();
    for task in tasks_in_order(runs) {
        let columns: Vec<&RunData> = runs.iter().filter(|r| r.info.task == task).collect();
        let steps: std::collections::BTreeSet<u64> = columns.iter().flat_map(|r| r.evaluations.iter().map(|e| e.step)).collect();
        if steps.is_empty() {
            continue;
        }
        s.push_str(&format!("\n{task}, every evaluation (mean return over its episodes):\n\n| step |"));
        for r in &columns {
            s.push_str(&format!(" {} s{} |", learner_label(r), r.info.seed));
        }
        s.push_str(&format!("\n|---|{}\n", "---|".repeat(columns.len())));
        for step in steps {
            s.push_str(&format!("| {step} |"));
            for r in &columns {
                match r.evaluations.iter().find(|e| e.step == step) {
                    Some(e) => s.push_str(&format!(" {:.1} |", e.mean)),
                    None => s.push_str(" – |"),
                }
            }
            s.push('\n');
        }
    }
    s
}

/// The columns of [`mechanism_table`]: `losses.jsonl` keys (each a mean over the 1 000 steps before its line)
/// and their headings.
const MECHANISM: [(&str, &str); 11] = [
    ("kl_salient", "KL s̄"),
    ("kl_irrelevant_target", "KL z (target)"),
    ("kl_irrelevant_background", "KL z (background)"),
    ("discriminator", "discriminator loss"),
    ("discriminator_accuracy", "held-out accuracy"),
    ("target_decoder_spread", "decoder spread"),
    ("target_spread", "target candidates' spread"),
    ("act_spread", "acting candidates' spread"),
    ("act_argmax_moved", "argmax ≠ candidate 0"),
    ("act_q_gain", "Q gain of the argmax"),
    ("target_argmax_moved", "target argmax ≠ 0"),
];

/// A run's `losses.jsonl` lines by step, if it logged FQL's mechanism (none for the baselines).
fn mechanism_lines(r: &RunData) -> Result<Option<BTreeMap<u64, LossesLine>>> {
    let lines: Vec<LossesLine> = read_json_lines_if_written(&r.dir.join(LOSSES_FILE))?;
    let by_step: BTreeMap<u64, LossesLine> = lines.into_iter().map(|l| (l.step, l)).collect();
    Ok(by_step.values().any(|l| l.means.contains_key("kl_salient")).then_some(by_step))
}

/// Whether a mechanism table has a row at `step`: every multiple of `every`, or (none) each evaluation, and
/// only where the line has one of the mechanism's keys.
fn mechanism_row(step: u64, line: &LossesLine, every: Option<u64>, evaluated: impl Fn(u64) -> bool) -> bool {
    let wanted = match every {
        Some(k) => step.is_multiple_of(k.max(1)),
        None => evaluated(step),
    };
    wanted && MECHANISM.iter().any(|(k, _)| line.means.contains_key(*k))
}

fn mechanism_heading(first: &str) -> String {
    let mut s = format!("| {first} |");
    s.push_str(&MECHANISM.iter().map(|(_, h)| format!(" {h} |")).collect::<String>());
    s.push_str(&format!("\n|---|---|{}\n", "---|".repeat(MECHANISM.len())));
    s
}

const MECHANISM_NOTE: &str = "\nFQL's mechanism (losses.jsonl: means over the 1 000 steps before each line). KL in nats; the \
    discriminator's chance level is 2 ln 2 = 1.386 and 50 %, its accuracy measured on each batch's pairs before \
    it trains on them; spreads are the mean per-dimension standard deviation over one state's candidates, in \
    normalised action units (uniform actions: 0.577).\n";

/// What FQL's mechanism did in each run: the `losses.jsonl` lines (means over the preceding 1 000 steps) at
/// each evaluation (`every` none) or at every multiple of `every` steps, with every KL term, the discriminator
/// (chance is 2 ln 2 = 1.386 and 50 %), and the spread and choice among candidates, beside the evaluation's
/// mean return where there is one. First, for each learner with more than one seed, the range over its seeds
/// at the steps they all logged; then one table per run, named by its directory, since variants of one
/// learner share task and algorithm. Runs with no such keys (the baselines) are skipped; a key a run did not
/// log is `–`.
pub fn mechanism_table(runs: &[RunData], every: Option<u64>) -> Result<String> {
    let mut logged = Vec::new();
    for r in runs {
        if let Some(lines) = mechanism_lines(r)? {
            logged.push((r, lines));
        }
    }
    let mut s = String::new();
    for ((task, algo), group) in by_learner(runs) {
        let seeds: Vec<&(&RunData, BTreeMap<u64, LossesLine>)> =
            logged.iter().filter(|(r, _)| group.iter().any(|g| std::ptr::eq(*g, *r))).collect();
        if seeds.len() < 2 {
            continue;
        }
        let names: Vec<String> = seeds.iter().map(|(r, _)| format!("s{}", r.info.seed)).collect();
        s.push_str(&format!("\n{task} / {algo}, over seeds {} (lowest–highest)\n\n", names.join(", ")));
        s.push_str(&mechanism_heading("step | returns"));
        let lines = &seeds[0].1;
        for (step, line) in lines {
            let evaluated = |step: u64| seeds.iter().all(|(r, _)| r.evaluations.iter().any(|e| e.step == step));
            if !mechanism_row(*step, line, every, evaluated) || !seeds.iter().all(|(_, l)| l.contains_key(step)) {
                continue;
            }
            let returns: Option<Vec<f64>> = seeds.iter().map(|(r, _)| r.evaluations.iter().find(|e| e.step == *step).map(|e| e.mean)).collect();
            s.push_str(&format!("| {step} | {} |", returns.map_or(String::new(), |v| range(&v, |x| format!("{x:.1}")))));
            for (key, _) in MECHANISM {
                let values: Option<Vec<f64>> = seeds.iter().map(|(_, l)| l[step].means.get(key).copied().flatten()).collect();
                match values {
                    Some(v) => s.push_str(&format!(" {} |", range(&v, significant))),
                    None => s.push_str(" – |"),
                }
            }
            s.push('\n');
        }
    }
    for (r, by_step) in &logged {
        s.push_str(&format!("\n{} ({}, {} steps)\n\n", grid_and_run(&r.dir), r.info.task, r.checkpointed));
        s.push_str(&mechanism_heading("step | return"));
        let returns: BTreeMap<u64, f64> = r.evaluations.iter().map(|e| (e.step, e.mean)).collect();
        for (step, line) in by_step {
            if !mechanism_row(*step, line, every, |step| returns.contains_key(&step)) {
                continue;
            }
            let ret = returns.get(step).map_or(String::new(), |m| format!("{m:.1}"));
            s.push_str(&format!("| {step} | {ret} |"));
            for (key, _) in MECHANISM {
                match line.means.get(key).copied().flatten() {
                    Some(v) => s.push_str(&format!(" {} |", significant(v))),
                    None => s.push_str(" – |"),
                }
            }
            s.push('\n');
        }
    }
    if !s.is_empty() {
        s.push_str(MECHANISM_NOTE);
    }
    Ok(s)
}

/// A run named with the directory holding it (`free-bits/Hopper-v4-fql-s0`), since variants of one learner
/// share the run's own name.
fn grid_and_run(dir: &Path) -> String {
    let mut last_two: Vec<String> = dir.iter().rev().take(2).map(|c| c.to_string_lossy().into_owned()).collect();
    last_two.reverse();
    last_two.join("/")
}

/// `low–high` of `values` as `format` writes them, or one value where both read the same.
fn range(values: &[f64], format: impl Fn(f64) -> String) -> String {
    let low = values.iter().copied().fold(f64::INFINITY, f64::min);
    let high = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (a, b) = (format(low), format(high));
    if a == b { a } else { format!("{a}–{b}") }
}

/// Three significant digits; below 10⁻³ (a collapsed KL term) two, with an exponent.
fn significant(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    if v.abs() < 1e-3 {
        return format!("{v:.1e}");
    }
    let digits = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    format!("{v:.digits$}")
}

/// A learner's colour, the same in every figure: FQL blue, TD3 red, SAC green, DDPG orange. A variant of a
/// learner (settings in brackets) has its learner's colour where the figure does not show that learner itself,
/// else the next free colour of the rest, in the order the rows come.
fn colours_of(labels: &[&str]) -> Vec<plotters::style::RGBColor> {
    let own = |label: &str| match label.split_whitespace().next().unwrap_or_default() {
        "fql" => Some(0),
        "td3" => Some(1),
        "sac" => Some(2),
        "ddpg" => Some(3),
        _ => None,
    };
    let plain = |label: &str| !label.contains('[');
    let mut used: Vec<usize> = labels.iter().filter(|l| plain(l)).filter_map(|l| own(l)).collect();
    labels
        .iter()
        .map(|l| {
            let i = match own(l) {
                Some(i) if plain(l) => i,
                Some(i) if !used.contains(&i) => {
                    used.push(i);
                    i
                }
                _ => {
                    let free = (4..COLOURS.len()).chain(0..4).find(|i| !used.contains(i)).unwrap_or(used.len() % COLOURS.len());
                    used.push(free);
                    free
                }
            };
            COLOURS[i]
        })
        .collect()
}

const COLOURS: [plotters::style::RGBColor; 8] = [
    plotters::style::RGBColor(31, 119, 180),
    plotters::style::RGBColor(214, 39, 40),
    plotters::style::RGBColor(44, 160, 44),
    plotters::style::RGBColor(255, 127, 14),
    plotters::style::RGBColor(148, 103, 189),
    plotters::style::RGBColor(140, 86, 75),
    plotters::style::RGBColor(227, 119, 194),
    plotters::style::RGBColor(23, 190, 207),
];

/// One PNG per task in `dir`, `<task>.png`: every algorithm's mean curve with a ± std band.
pub fn plot(summaries: &[Summary], dir: &Path) -> Result<Vec<PathBuf>> {
    use plotters::prelude::*;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut tasks: Vec<&str> = summaries.iter().map(|s| s.task.as_str()).collect();
    tasks.dedup();
    let mut written = Vec::new();
    for task in tasks {
        let path = dir.join(format!("{task}.png"));
        let group: Vec<&Summary> = summaries.iter().filter(|s| s.task == task).collect();
        let x_max = group.iter().flat_map(|s| s.steps.last()).copied().max().unwrap_or(1) as f64;
        let (mut y_min, mut y_max) = (f64::INFINITY, f64::NEG_INFINITY);
        for s in &group {
            for c in &s.curve {
                y_min = y_min.min(c.mean - c.std);
                y_max = y_max.max(c.mean + c.std);
            }
        }
        let pad = ((y_max - y_min) * 0.05).max(1.0);
        let colours = colours_of(&group.iter().map(|s| s.algo.as_str()).collect::<Vec<_>>());
        // The legend goes in a strip under the chart, one learner per line, so that it never covers a curve.
        let legend_height = 28 * group.len() as u32 + 12;
        draw_png(&path, (960, 600 + legend_height), |root| {
            let (plot_area, legend_area) = root.split_vertically(600);
            let mut chart = ChartBuilder::on(&plot_area)
                .caption(format!("{task}: evaluation return (mean ± std over seeds)"), ("sans-serif", 24))
                .margin(16)
                .margin_right(40)
                .x_label_area_size(44)
                .y_label_area_size(64)
                .build_cartesian_2d(0.0..x_max, (y_min - pad)..(y_max + pad))?;
            chart.configure_mesh().x_desc("environment steps").y_desc("return")
                .x_label_formatter(&|x| format!("{x:.0}")).y_label_formatter(&|y| format!("{y:.0}")).draw()?;
            // Every band first, then every curve over them, so that no band hides another learner's line.
            for (i, s) in group.iter().enumerate() {
                let xs: Vec<f64> = s.steps.iter().map(|&x| x as f64).collect();
                let band: Vec<(f64, f64)> = xs.iter().zip(&s.curve).map(|(&x, c)| (x, c.mean + c.std))
                    .chain(xs.iter().zip(&s.curve).rev().map(|(&x, c)| (x, c.mean - c.std)))
                    .collect();
                chart.draw_series(std::iter::once(Polygon::new(band, colours[i].mix(0.15))))?;
            }
            for (i, s) in group.iter().enumerate() {
                let colour = colours[i];
                let xs: Vec<f64> = s.steps.iter().map(|&x| x as f64).collect();
                // A marker at every evaluation: a learner evaluated once is a point, which a line alone never draws.
                chart.draw_series(xs.iter().zip(&s.curve).map(|(&x, c)| Circle::new((x, c.mean), 3, colour.filled())))?;
                chart.draw_series(LineSeries::new(xs.iter().zip(&s.curve).map(|(&x, c)| (x, c.mean)), colour.stroke_width(2)))?;
                let y = 6 + 28 * i as i32 + 14;
                legend_area.draw(&PathElement::new(vec![(80, y), (120, y)], colour.stroke_width(3)))?;
                legend_area.draw(&Text::new(format!("{} ({} seeds)", s.algo, s.seeds.len()), (130, y - 9), ("sans-serif", 18)))?;
            }
            Ok(())
        })?;
        written.push(path);
    }
    Ok(written)
}

pub(crate) type Area<'a> = plotters::drawing::DrawingArea<plotters::prelude::BitMapBackend<'a>, plotters::coord::Shift>;

/// A white PNG of `size` at `path`, drawn by `draw`; its errors name the file.
pub(crate) fn draw_png(path: &Path, size: (u32, u32), draw: impl FnOnce(&Area<'_>) -> Result<(), Box<dyn std::error::Error>>) -> Result<()> {
    use plotters::prelude::*;
    let root = BitMapBackend::new(path, size).into_drawing_area();
    let drawn = root.fill(&WHITE).map_err(|e| e.into()).and_then(|()| draw(&root)).and_then(|()| root.present().map_err(|e| e.into()));
    drawn.map_err(|e: Box<dyn std::error::Error>| anyhow::anyhow!("cannot draw {}: {e}", path.display()))
}

/// The last snapshot of a run's buffer actions against their background vectors, if it logged any.
pub fn last_action_histograms(dir: &Path) -> Result<Option<ActionHistograms>> {
    Ok(read_json_lines_if_written::<ActionHistograms>(&dir.join(ACTIONS_FILE))?.pop())
}

/// The paper's Figure 5 for each run that logged action snapshots (FQL): one panel per action dimension, the
/// density over `[-1, 1]` of its buffer actions and of their critic-chosen orthonormal background vectors, at
/// the run's last snapshot. Written to `dir/<parent>-<run>-actions.png`.
pub fn action_plots(runs: &[RunData], dir: &Path) -> Result<Vec<PathBuf>> {
    use plotters::prelude::*;
    let mut written = Vec::new();
    for r in runs {
        let Some(h) = last_action_histograms(&r.dir)? else { continue };
        let dims = h.buffer.len();
        if let Err(e) = h.check() {
            bail!("{}: {e}", r.dir.join(ACTIONS_FILE).display());
        }
        let label = grid_and_run(&r.dir);
        let path = dir.join(format!("{}-actions.png", label.replace('/', "-")));
        // Density: the share of samples per bin over the bin's width, so that both sets integrate to 1.
        let width = 2.0 / h.bins as f64;
        let density = |counts: &[u32]| -> Vec<(f64, f64)> {
            let total = counts.iter().sum::<u32>().max(1) as f64;
            counts.iter().enumerate().map(|(b, &c)| (-1.0 + (b as f64 + 0.5) * width, c as f64 / total / width)).collect()
        };
        let cols = dims.min(4);
        let rows = dims.div_ceil(cols);
        draw_png(&path, (300 * cols as u32, 60 + 240 * rows as u32), |root| {
            let body = root.titled(&format!("{label}, step {}: {} buffer actions (blue) and their orthonormal backgrounds (orange), density per action dimension", h.step, h.samples), ("sans-serif", 16))?;
            for (d, panel) in body.split_evenly((rows, cols)).into_iter().enumerate().take(dims) {
                let (buffer, background) = (density(&h.buffer[d]), density(&h.background[d]));
                let top = buffer.iter().chain(&background).map(|p| p.1).fold(0.0, f64::max).max(1e-9) * 1.1;
                let mut chart = ChartBuilder::on(&panel)
                    .caption(format!("dimension {d}"), ("sans-serif", 14))
                    .margin(8)
                    .x_label_area_size(24)
                    .y_label_area_size(36)
                    .build_cartesian_2d(-1.0..1.0, 0.0..top)?;
                chart.configure_mesh().x_labels(5).y_labels(4).draw()?;
                for (points, colour) in [(&buffer, RGBColor(66, 133, 244)), (&background, RGBColor(244, 140, 40))] {
                    chart.draw_series(points.iter().map(|&(x, y)| Rectangle::new([(x - width / 2.0, 0.0), (x + width / 2.0, y)], colour.mix(0.35).filled())))?;
                    chart.draw_series(LineSeries::new(points.iter().copied(), colour.stroke_width(2)))?;
                }
            }
            Ok(())
        })?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::Algo;

    fn run(dir: &Path, seed: u64, means: &[(u64, f64)]) {
        std::fs::create_dir_all(dir).unwrap();
        let info = RunInfo::new(Algo::Fql, "Hopper-v4", seed, 30_000, 1);
        std::fs::write(dir.join("run.json"), serde_json::to_vec(&info).unwrap()).unwrap();
        let lines: String = means
            .iter()
            .map(|&(step, mean)| serde_json::to_string(&Evaluation { step, mean, returns: vec![mean], lengths: vec![], friction: None, critic: None }).unwrap() + "\n")
            .collect();
        std::fs::write(dir.join("evaluations.jsonl"), lines).unwrap();
        // Checkpointed at its last evaluation, as `fql train` leaves it.
        let last = means.last().map_or(0, |m| m.0);
        std::fs::create_dir_all(dir.join("checkpoint")).unwrap();
        std::fs::write(dir.join("checkpoint/LATEST"), format!("step-{last:010}")).unwrap();
    }

    #[test]
    fn each_learner_keeps_its_colour_across_figures() {
        let c = colours_of(&["fql", "td3", "sac", "ddpg"]);
        assert_eq!(c, COLOURS[..4].to_vec());
        // A figure without plain TD3: its variant is red; FQL's variant beside FQL takes a colour of its own.
        let c = colours_of(&["fql", "fql [fql.kl_free_bits=0.25]", "td3 [td3.learning_starts=5000]"]);
        assert_eq!((c[0], c[2]), (COLOURS[0], COLOURS[1]));
        assert!(!COLOURS[..4].contains(&c[1]));
        assert_eq!(colours_of(&["ddpg", "sac"]), vec![COLOURS[3], COLOURS[2]]);
    }

    #[test]
    fn welchs_test_matches_students_t_tables() {
        // Known quantiles of Student's t: two-sided p at t_{0.975, df} is 0.05, at t_{0.995, df} 0.01.
        for (t, df, p) in [(2.776_445, 4.0, 0.05), (2.228_139, 10.0, 0.05), (4.604_095, 4.0, 0.01), (12.706_205, 1.0, 0.05), (1.959_964, 1e6, 0.05)] {
            let got = regularized_beta(df / (df + t * t), df / 2.0, 0.5);
            assert!((got - p).abs() < 1e-5, "t {t} df {df}: p {got}, not {p}");
        }
        // Equal variances and sizes: Welch's df is 2n − 2 and t the pooled one.
        let (a, b) = ([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]);
        let (t, df, p) = welch(&a, &b);
        assert!((t + 3.674_235).abs() < 1e-5 && (df - 4.0).abs() < 1e-12 && (p - 0.021_312).abs() < 1e-5, "{t} {df} {p}");
        assert_eq!((verdict(&a, &b), verdict(&b, &a)), ("worse", "better"));
        // Unequal spreads: t −1.560846, df 2.139580 (Welch–Satterthwaite by hand), p 0.250973 (the t density
        // integrated numerically).
        let (t, df, p) = welch(&[1.0, 2.0, 3.0, 4.0], &[2.0, 8.0, 14.0]);
        assert!((t + 1.560_846).abs() < 1e-5 && (df - 2.139_580).abs() < 1e-5 && (p - 0.250_973).abs() < 1e-5, "{t} {df} {p}");
        assert_eq!(verdict(&[1.0, 2.0, 3.0, 4.0], &[2.0, 8.0, 14.0]), "level");
        assert_eq!(welch(&[5.0, 5.0], &[5.0, 5.0]).2, 1.0);
        assert_eq!(verdict(&[6.0, 6.0], &[5.0, 5.0]), "better");
    }

    #[test]
    fn the_mechanism_table_reads_each_evaluation_s_losses_line() {
        let d = tempfile::tempdir().unwrap();
        let (fql, td3) = (d.path().join("free-bits/Hopper-v4-fql-s0"), d.path().join("Hopper-v4-td3-s0"));
        run(&fql, 0, &[(10_000, 100.0), (20_000, 300.0)]);
        run(&td3, 0, &[(10_000, 50.0)]);
        let line = |step: u64, kl: f64, acc: Option<f64>| {
            let mut m = serde_json::json!({"step": step, "kl_salient": kl, "act_spread": 0.0123456});
            if let Some(a) = acc {
                m["discriminator_accuracy"] = a.into();
            }
            m.to_string() + "\n"
        };
        let losses = [line(9_000, 9.0, None), line(10_000, 0.25, None), line(20_000, 0.5, Some(0.75))].concat() + "{\"step\": 21";
        std::fs::write(fql.join("losses.jsonl"), losses).unwrap();
        std::fs::write(td3.join("losses.jsonl"), "{\"step\": 10000, \"critic\": 1.0}\n").unwrap();
        let runs = [load_run(&fql).unwrap(), load_run(&td3).unwrap()];
        let every = mechanism_table(&runs, Some(1000)).unwrap();
        assert!(every.lines().any(|l| l.starts_with("| 9000 |  | 9.00 |")), "a line between evaluations, without a return: {every}");
        let t = mechanism_table(&runs, None).unwrap();
        assert!(!t.contains("| 9000 |"), "{t}");
        assert!(t.contains("free-bits/Hopper-v4-fql-s0 (Hopper-v4, 20000 steps)"), "{t}");
        assert!(!t.contains("td3"), "baselines have no mechanism: {t}");
        let rows: Vec<&str> = t.lines().filter(|l| l.starts_with("| 10000") || l.starts_with("| 20000")).collect();
        assert_eq!(rows.len(), 2, "{t}");
        assert!(rows[0].starts_with("| 10000 | 100.0 | 0.250 | – |"), "{}", rows[0]);
        assert!(rows[0].contains("| 0.0123 |") && rows[1].contains("| 0.750 |"), "{t}");
    }

    /// A learner's seeds are summed up as ranges at the steps they all logged, before each run's own table.
    #[test]
    fn the_mechanism_over_seeds_is_the_range_at_shared_steps() {
        let d = tempfile::tempdir().unwrap();
        let dirs = [d.path().join("Hopper-v4-fql-s0"), d.path().join("Hopper-v4-fql-s1")];
        run(&dirs[0], 0, &[(10_000, 100.0), (20_000, 300.0)]);
        run(&dirs[1], 1, &[(10_000, 50.0), (20_000, 300.0), (30_000, 10.0)]);
        let line = |step: u64, kl: f64| serde_json::json!({"step": step, "kl_salient": kl, "act_spread": 0.5}).to_string() + "\n";
        std::fs::write(dirs[0].join("losses.jsonl"), [line(10_000, 0.25), line(20_000, 2.0)].concat()).unwrap();
        std::fs::write(dirs[1].join("losses.jsonl"), [line(10_000, 0.5), line(20_000, 2.0), line(30_000, 1.0)].concat()).unwrap();
        let runs: Vec<RunData> = dirs.iter().map(|p| load_run(p).unwrap()).collect();
        let t = mechanism_table(&runs, None).unwrap();
        let (over, own) = t.split_at(t.find("Hopper-v4-fql-s0 (Hopper-v4").expect("each run's own table too"));
        assert!(over.contains("Hopper-v4 / fql, over seeds s0, s1 (lowest–highest)"), "{t}");
        assert!(over.contains("| 10000 | 50.0–100.0 | 0.250–0.500 | – |"), "{t}");
        assert!(over.contains("| 20000 | 300.0 | 2.00 | – |"), "one value where the seeds agree: {t}");
        assert!(!over.contains("| 30000 |"), "a step one seed has not logged: {t}");
        assert!(own.contains("| 30000 | 10.0 | 1.00 |"), "{t}");
        assert!(!mechanism_table(&runs[..1], None).unwrap().contains("over seeds"), "one seed has no range");
    }

    #[test]
    fn variants_of_a_learner_are_named_by_the_settings_they_changed() {
        let d = tempfile::tempdir().unwrap();
        let config = |dir: &Path, set: &[&str]| {
            let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
            let c = crate::agent::config::Config::for_task_with(crate::envs::TaskId::Hopper, &set).unwrap();
            std::fs::write(dir.join("config.toml"), c.to_toml()).unwrap();
        };
        let (a, b, c) = (d.path().join("a"), d.path().join("b"), d.path().join("c"));
        for (dir, seed) in [(&a, 0), (&b, 1), (&c, 0)] {
            run(dir, seed, &[(10_000, 100.0)]);
        }
        config(&a, &["common.eval_every=5000", "telemetry.histogram_bins=20"]);
        config(&b, &["common.eval_every=5000"]);
        config(&c, &["fql.kl_free_bits=0.25", "fql.discriminator=mlp", "common.eval_every=5000"]);
        let runs: Vec<RunData> = [&a, &b, &c].iter().map(|p| load_run(p).unwrap()).collect();
        assert_eq!(learner_label(&runs[0]), "fql", "evaluation and telemetry settings change no learning");
        assert_eq!(learner_label(&runs[2]), "fql [fql.discriminator=mlp, fql.kl_free_bits=0.25]");
        let s = summarize(&runs).unwrap();
        assert_eq!(s.iter().map(|m| (m.algo.as_str(), m.seeds.len())).collect::<Vec<_>>(), [("fql", 2), ("fql [fql.discriminator=mlp, fql.kl_free_bits=0.25]", 1)]);
    }

    #[test]
    fn a_run_s_logs_kept_without_checkpoints_are_complete_to_their_last_evaluation() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("r");
        run(&dir, 0, &[(10_000, 100.0), (30_000, 200.0)]);
        std::fs::remove_dir_all(dir.join("checkpoint")).unwrap();
        assert!(load_run(&dir).unwrap().complete());
        run(&dir, 0, &[(10_000, 100.0)]);
        std::fs::remove_dir_all(dir.join("checkpoint")).unwrap();
        assert!(!load_run(&dir).unwrap().complete(), "short of its 30 000 steps");
    }

    #[test]
    fn figure_5_is_drawn_from_the_last_whole_snapshot_and_a_malformed_one_is_named() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("grid/Hopper-v4-fql-s0");
        run(&dir, 0, &[(10_000, 100.0)]);
        let h = |step: u64| ActionHistograms { step, samples: 4, bins: 2, buffer: vec![vec![1, 3], vec![4, 0], vec![2, 2]], background: vec![vec![2, 2], vec![0, 4], vec![3, 1]] };
        let lines = format!("{}\n{}\n{{\"step\": 3", serde_json::to_string(&h(1000)).unwrap(), serde_json::to_string(&h(2000)).unwrap());
        std::fs::write(dir.join(ACTIONS_FILE), lines).unwrap();
        assert_eq!(last_action_histograms(&dir).unwrap(), Some(h(2000)));
        let out = d.path().join("out");
        std::fs::create_dir(&out).unwrap();
        let pngs = action_plots(&[load_run(&dir).unwrap()], &out).unwrap();
        assert_eq!(pngs, [out.join("grid-Hopper-v4-fql-s0-actions.png")]);
        assert_eq!(&std::fs::read(&pngs[0]).unwrap()[..4], b"\x89PNG");
        // A snapshot whose dimensions disagree is refused by file and step, not drawn wrong.
        let bad = ActionHistograms { background: vec![vec![1, 1]], ..h(3000) };
        std::fs::write(dir.join(ACTIONS_FILE), serde_json::to_string(&bad).unwrap() + "\n").unwrap();
        let e = action_plots(&[load_run(&dir).unwrap()], &out).unwrap_err().to_string();
        assert!(e.contains("actions.jsonl") && e.contains("step 3000"), "{e}");
    }

    #[test]
    fn a_partial_grid_is_reported_with_its_runs_still_going_marked() {
        let d = tempfile::tempdir().unwrap();
        run(&d.path().join("a"), 0, &[(10_000, 100.0), (20_000, 300.0), (30_000, 200.0)]);
        run(&d.path().join("b"), 1, &[(10_000, 200.0), (20_000, 100.0)]);
        run(&d.path().join("c"), 2, &[]);
        let runs: Vec<RunData> = ["a", "b", "c"].iter().map(|n| load_run(&d.path().join(n)).unwrap()).collect();
        assert!(runs[0].complete() && !runs[1].complete());
        let s = summarize(&runs).unwrap();
        // The shared steps of the two that have evaluated; the third is listed, not averaged.
        assert_eq!((s[0].seeds.len(), *s[0].steps.last().unwrap()), (2, 20_000));
        let t = table(&s);
        assert!(t.contains("| Hopper-v4 | fql (partial) | 2 | 20000 |"), "{t}");
        assert!(t.contains("seed 1 at step 20000 of 30000, seed 2 at step 0 of 30000"), "{t}");
    }

    /// Every evaluation of every run, with a gap marked where a run has not reached a step or another task's
    /// runs are in the same report.
    #[test]
    fn every_evaluation_is_tabled_per_task_in_the_order_given() {
        let d = tempfile::tempdir().unwrap();
        run(&d.path().join("b"), 1, &[(10_000, 200.0), (20_000, 100.0)]);
        run(&d.path().join("a"), 0, &[(10_000, 100.25), (20_000, 300.0), (30_000, 200.0)]);
        run(&d.path().join("c"), 2, &[]);
        let runs: Vec<RunData> = ["b", "a", "c"].iter().map(|n| load_run(&d.path().join(n)).unwrap()).collect();
        let t = evaluations_table(&runs);
        assert!(t.contains("Hopper-v4, every evaluation"), "{t}");
        assert!(t.contains("| step | fql s1 | fql s0 | fql s2 |\n|---|---|---|---|\n"), "{t}");
        assert!(t.contains("| 10000 | 200.0 | 100.2 | – |\n| 20000 | 100.0 | 300.0 | – |\n| 30000 | – | 200.0 | – |\n"), "{t}");
        assert_eq!(evaluations_table(&runs[2..]), "", "no evaluation, no table");
        // The summary's per-seed finals go by seed, whatever the order given.
        let s = summarize(&runs[..2]).unwrap();
        assert!(table(&s).contains("| s0 300.0, s1 100.0 |"), "{}", table(&s));
    }

    /// Runs given with their tasks interleaved still make one block of rows and one plot per task, learners in
    /// the order given.
    #[test]
    fn each_task_s_rows_stay_together_in_the_order_given() {
        let d = tempfile::tempdir().unwrap();
        let made = [("hopper-td3", "Hopper-v4", Algo::Td3), ("walker-fql", "Walker2d-v4", Algo::Fql), ("hopper-fql", "Hopper-v4", Algo::Fql)];
        for (name, task, algo) in made {
            let dir = d.path().join(name);
            run(&dir, 0, &[(10_000, 1.0)]);
            RunInfo::new(algo, task, 0, 30_000, 1).save(&dir).unwrap();
        }
        let runs: Vec<RunData> = made.iter().map(|(n, _, _)| load_run(&d.path().join(n)).unwrap()).collect();
        let rows: Vec<(String, String)> = summarize(&runs).unwrap().into_iter().map(|s| (s.task, s.algo)).collect();
        let want = [("Hopper-v4", "td3"), ("Hopper-v4", "fql"), ("Walker2d-v4", "fql")];
        assert_eq!(rows, want.map(|(t, a)| (t.to_string(), a.to_string())));
        let pngs = plot(&summarize(&runs).unwrap(), d.path()).unwrap();
        assert_eq!(pngs, [d.path().join("Hopper-v4.png"), d.path().join("Walker2d-v4.png")], "one plot per task");
    }

    /// The critic table averages each seed's second-half evaluations, then over seeds; runs that did not
    /// measure are left out, and FQL's friction angle shows where every evaluation has it.
    #[test]
    fn the_critic_table_averages_the_second_half_then_the_seeds() {
        use crate::telemetry::{CriticError, Friction};
        let d = tempfile::tempdir().unwrap();
        let write = |name: &str, algo: Algo, seed: u64, biases: &[(u64, f64)]| {
            let dir = d.path().join(name);
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(dir.join("run.json"), serde_json::to_vec(&RunInfo::new(algo, "Walker2d-v4", seed, 30_000, 1)).unwrap()).unwrap();
            let lines: String = biases.iter().map(|&(step, bias)| {
                let critic = Some(CriticError { bias, abs: bias.abs(), true_return: 100.0, states: 10 });
                let friction = (algo == Algo::Fql).then_some(Friction { e_b: 1.0, e_h: bias.abs(), theta: 0.5, states: 10 });
                serde_json::to_string(&Evaluation { step, mean: 0.0, returns: vec![0.0], lengths: vec![], friction, critic }).unwrap() + "\n"
            }).collect();
            std::fs::write(dir.join("evaluations.jsonl"), lines).unwrap();
            dir
        };
        let dirs = [
            write("f0", Algo::Fql, 0, &[(10_000, 99.0), (20_000, 10.0), (30_000, 20.0)]),
            write("f1", Algo::Fql, 1, &[(10_000, 99.0), (20_000, 30.0), (30_000, 40.0)]),
            write("t0", Algo::Td3, 0, &[(20_000, -5.0), (30_000, -15.0)]),
        ];
        let plain = d.path().join("plain");
        run(&plain, 0, &[(10_000, 1.0)]);
        let runs: Vec<RunData> = dirs.iter().chain([&plain]).map(|p| load_run(p).unwrap()).collect();
        let t = critic_table(&runs);
        // FQL: seeds average 15 and 35 (step 10 000 is the first half), so 25 ± 14.1 over seeds.
        assert!(t.contains("| Walker2d-v4 | fql | 2 | 25.0 ± 14.1 | 25.0 ± 14.1 | 100.0 ± 0.0 | 0.50 ± 0.00 |"), "{t}");
        assert!(t.contains("| Walker2d-v4 | td3 | 1 | -10.0 ± 0.0 | 10.0 ± 0.0 | 100.0 ± 0.0 | – |"), "{t}");
        assert!(!t.contains("Hopper-v4"), "{t}");
        assert_eq!(critic_table(&runs[3..]), "");
    }

    #[test]
    fn the_makers_of_a_table_s_runs_are_named_and_a_mixed_table_says_so() {
        use crate::provenance::MadeBy;
        let d = tempfile::tempdir().unwrap();
        let (a, b) = (d.path().join("Hopper-v4-fql-s0"), d.path().join("Hopper-v4-fql-s1"));
        run(&a, 0, &[(10_000, 100.0)]);
        run(&b, 1, &[(10_000, 200.0)]);
        let maker = |build: &str, from_step: u64| MadeBy { from_step, build: build.into(), cpu: "Some CPU (amx_bf16)".into() };
        let set = |dir: &Path, made_by: Vec<MadeBy>| {
            let info = RunInfo { made_by, ..RunInfo::load(dir).unwrap() };
            info.save(dir).unwrap();
        };
        let load = || [load_run(&a).unwrap(), load_run(&b).unwrap()];
        set(&a, vec![]);
        set(&b, vec![]);
        assert_eq!(made_by(&load()), "", "nothing recorded (runs made before it was)");
        set(&a, vec![maker("abc", 0)]);
        set(&b, vec![maker("abc", 0)]);
        assert_eq!(made_by(&load()), "Made by build abc on Some CPU (amx_bf16), precision not recorded: all 2 runs.\n");
        set(&b, vec![maker("abc", 0), maker("def", 5000)]);
        let mixed = made_by(&load());
        assert!(mixed.starts_with("Made by more than one build"), "{mixed}");
        assert!(mixed.contains("build def on Some CPU (amx_bf16), precision not recorded: Hopper-v4-fql-s1 from step 5000"), "{mixed}");
        set(&b, vec![]);
        assert!(made_by(&load()).contains("not recorded: 1 runs"));
        // A CPU string that does not name the kernels gets them from the run's precision, so that two
        // machines of one name that ran different kernels are told apart.
        let with_isa = |dir: &Path, isa: &str| {
            let precision = crate::nn::matmul::Resolved { precision: crate::nn::matmul::Precision::F32, isa: isa.into(), fallback: None };
            let info = RunInfo { made_by: vec![maker("abc", 0)], precision: Some(precision), ..RunInfo::load(dir).unwrap() };
            info.save(dir).unwrap();
        };
        with_isa(&a, "gemm f32 avx2+fma");
        with_isa(&b, "gemm f32 avx512f");
        let two = made_by(&load());
        assert!(two.contains("build abc on Some CPU (amx_bf16), f32 (gemm f32 avx2+fma): Hopper-v4-fql-s0\n"), "{two}");
        assert!(two.contains("build abc on Some CPU (amx_bf16), f32 (gemm f32 avx512f): Hopper-v4-fql-s1\n"), "{two}");
        with_isa(&a, "gemm f32 avx512f");
        let named = MadeBy { cpu: "Some CPU (gemm f32 avx512f; amx_bf16)".into(), ..maker("abc", 0) };
        set(&a, vec![named.clone()]);
        set(&b, vec![named]);
        assert!(made_by(&load()).ends_with(", f32: all 2 runs.\n"), "the kernels are said once: {}", made_by(&load()));
    }

    #[test]
    fn step_seed_final_follow_the_paper() {
        let d = tempfile::tempdir().unwrap();
        run(&d.path().join("a"), 0, &[(10_000, 100.0), (20_000, 300.0), (30_000, 200.0)]);
        run(&d.path().join("b"), 1, &[(10_000, 200.0), (20_000, 100.0), (30_000, 400.0)]);
        let runs: Vec<RunData> = ["a", "b"].iter().map(|n| load_run(&d.path().join(n)).unwrap()).collect();
        let s = &summarize(&runs).unwrap()[0];
        // The mean curve is 150, 200, 300: it peaks at the last step.
        assert_eq!(s.step_at, 30_000);
        assert_eq!(s.step.mean, 300.0);
        assert!((s.step.std - 141.421_356_237_309_5).abs() < 1e-9, "ddof 1");
        // Each seed's best is 300 and 400.
        assert_eq!(s.seed.mean, 350.0);
        assert_eq!(s.final_().mean, 300.0);
        let t = table(&[summarize(&runs).unwrap().remove(0)]);
        assert!(t.contains("| Hopper-v4 | fql | 2 | 30000 | 300.0 ± 141.4 (at 30000) | 350.0 ± 70.7 | 300.0 ± 141.4 | s0 200.0, s1 400.0 |"), "{t}");
        let pngs = plot(&summarize(&runs).unwrap(), d.path()).unwrap();
        let bytes = std::fs::read(&pngs[0]).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    }

    #[test]
    fn runs_must_share_steps_and_be_runs() {
        let d = tempfile::tempdir().unwrap();
        run(&d.path().join("a"), 0, &[(10_000, 1.0)]);
        run(&d.path().join("b"), 1, &[(20_000, 1.0)]);
        let runs: Vec<RunData> = ["a", "b"].iter().map(|n| load_run(&d.path().join(n)).unwrap()).collect();
        assert!(summarize(&runs).err().unwrap().to_string().contains("share no evaluation step"));
        assert!(load_run(&d.path().join("missing")).err().unwrap().to_string().contains("not a run directory"));
    }
}
