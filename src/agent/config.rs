//! Hyperparameters: one typed struct per learner, loaded from `config/<task>.toml` (embedded in the binary as
//! the defaults), with single values overridable as `section.key=value`.

use serde::{Deserialize, Serialize};

use crate::envs::TaskId;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("config {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("config key `{key}`: {message}")]
    Invalid { key: String, message: String },
    #[error("--set {setting}: {message}")]
    Override { setting: String, message: String },
    #[error("override {0:?} is not of the form section.key=value")]
    BadOverride(String),
    #[error("--set {key}: {why}")]
    Ignored { key: String, why: String },
}

fn invalid(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { key: key.to_string(), message: message.into() }
}

/// What the cVAE's background data is (algorithm §5 step 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Background {
    /// The orthonormal vector the current critic values least.
    Critic,
    /// All `D - 1` orthonormal vectors.
    Augmentation,
    /// The zero action (the paper's ablation).
    Zero,
}

/// How the total-correlation term enters the cVAE loss (algorithm §5 step 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TcMode {
    /// TC's gradient reaches the encoders through frozen discriminator weights.
    Grad,
    /// TC is computed without gradient (the authors' paper-era code): logged, no effect on learning.
    Detached,
    /// No TC term and no discriminator.
    Off,
}

/// The total-correlation discriminator over `[z, s̄]` pairs (algorithm §5 step 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DiscriminatorKind {
    /// `σ(Linear(4D → 1))`, as the spec and the authors' code have it.
    #[default]
    Linear,
    /// An extension beyond the paper: a ReLU MLP over the pair (`discriminator_hidden` wide), which can tell
    /// joint from swapped pairs where no linear function can.
    Mlp,
}

fn default_discriminator_hidden() -> Vec<usize> {
    vec![64, 64]
}

/// Settings every learner shares: replay, exploration, evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommonConfig {
    pub gamma: f64,
    pub buffer_size: usize,
    pub batch_size: usize,
    /// Standard deviation of the Gaussian exploration noise, in normalised action units.
    pub exploration_noise: f64,
    /// Environment steps of uniformly random actions before the policy acts and training starts.
    pub learning_starts: usize,
    pub eval_every: usize,
    pub eval_episodes: usize,
    /// The matrix products' precision: `auto` (bf16 where the CPU has AMX or bf16 is measured
    /// faster than f32 here), `f32` or `bf16`.
    #[serde(default)]
    pub precision: crate::nn::matmul::PrecisionSetting,
}

/// FQL's own hyperparameters (algorithm §3–§6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FqlConfig {
    pub critic_lr: f64,
    pub actor_lr: f64,
    pub cvae_lr: f64,
    pub discriminator_lr: f64,
    pub beta: f64,
    /// An extension beyond the paper (0: the spec): training steps over which β rises linearly from 0 to
    /// `beta` (KL annealing).
    #[serde(default)]
    pub beta_warmup: usize,
    /// An extension beyond the paper (0: the spec): a floor, in nats per latent dimension, below which a
    /// dimension's batch-mean KL is charged the floor and passes no gradient ("free bits").
    #[serde(default)]
    pub kl_free_bits: f64,
    /// An extension beyond the paper (0: the spec's free actor, `a = μ(s, ã)`): BCQ's perturbation actor,
    /// `a = clip(ã + Φ·μ(s, ã), -1, 1)` with this `Φ`, so that candidates stay as far apart as the cVAE's
    /// samples.
    #[serde(default)]
    pub perturbation: f64,
    pub tau: f64,
    pub policy_delay: usize,
    /// cVAE samples refined and ranked per action (`m`).
    pub candidates: usize,
    /// cVAE samples per next state in the critic target (`c`).
    pub target_candidates: usize,
    pub background: Background,
    pub tc: TcMode,
    /// `linear` (the spec) or `mlp` (an extension).
    #[serde(default)]
    pub discriminator: DiscriminatorKind,
    /// The MLP discriminator's hidden layer widths.
    #[serde(default = "default_discriminator_hidden")]
    pub discriminator_hidden: Vec<usize>,
    pub hidden: usize,
    pub cvae_hidden: usize,
    pub latent_per_action_dim: usize,
}

/// TD3 (Fujimoto's reference implementation) and DDPG (Stable-Baselines3's: TD3 with one critic, no target
/// noise and no policy delay), one struct for both.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Td3Config {
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub tau: f64,
    /// Critic updates per actor (and target) update.
    pub policy_delay: usize,
    /// Standard deviation of the target policy's smoothing noise, normalised units (0: none).
    pub target_noise: f64,
    /// The smoothing noise is clipped to `±noise_clip`.
    pub noise_clip: f64,
    /// Standard deviation of the Gaussian exploration noise, normalised units.
    pub exploration_noise: f64,
    /// Hidden layer widths of the actor and of each critic.
    pub hidden: Vec<usize>,
    /// 2: twin critics and the minimum of their targets (TD3); 1: one critic (DDPG).
    pub critics: usize,
    /// Environment steps of uniformly random actions before training starts.
    pub learning_starts: usize,
}

impl FqlConfig {
    /// β at training step `step` (0-based): `beta` itself unless a warm-up is set.
    pub fn beta_at(&self, step: u64) -> f64 {
        if self.beta_warmup == 0 {
            self.beta
        } else {
            self.beta * (step as f64 / self.beta_warmup as f64).min(1.0)
        }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        for (key, lr) in [("fql.critic_lr", self.critic_lr), ("fql.actor_lr", self.actor_lr), ("fql.cvae_lr", self.cvae_lr),
                          ("fql.discriminator_lr", self.discriminator_lr)] {
            in_range(key, lr, 0.0, 1.0, false)?;
        }
        in_range("fql.beta", self.beta, 0.0, 1e6, true)?;
        in_range("fql.kl_free_bits", self.kl_free_bits, 0.0, 100.0, true)?;
        in_range("fql.perturbation", self.perturbation, 0.0, 2.0, true)?;
        in_range("fql.tau", self.tau, 0.0, 1.0, false)?;
        at_least("fql.policy_delay", self.policy_delay, 1)?;
        at_least("fql.candidates", self.candidates, 1)?;
        at_least("fql.target_candidates", self.target_candidates, 1)?;
        at_least("fql.hidden", self.hidden, 1)?;
        at_least("fql.cvae_hidden", self.cvae_hidden, 1)?;
        at_least("fql.latent_per_action_dim", self.latent_per_action_dim, 1)?;
        if self.discriminator == DiscriminatorKind::Mlp && (self.discriminator_hidden.is_empty() || self.discriminator_hidden.contains(&0)) {
            return Err(invalid("fql.discriminator_hidden", "the MLP discriminator needs at least one hidden layer, each of positive width"));
        }
        Ok(())
    }
}

impl Td3Config {
    /// Fujimoto's TD3 (`TD3.py` and `main.py` of sfujim/TD3).
    pub fn td3() -> Td3Config {
        Td3Config {
            actor_lr: 3e-4, critic_lr: 3e-4, tau: 0.005, policy_delay: 2, target_noise: 0.2, noise_clip: 0.5,
            exploration_noise: 0.1, hidden: vec![256, 256], critics: 2, learning_starts: 25_000,
        }
    }

    /// Stable-Baselines3's DDPG with the RL Zoo's MuJoCo hyperparameters.
    pub fn ddpg() -> Td3Config {
        Td3Config {
            actor_lr: 1e-3, critic_lr: 1e-3, tau: 0.005, policy_delay: 1, target_noise: 0.0, noise_clip: 0.0,
            exploration_noise: 0.1, hidden: vec![400, 300], critics: 1, learning_starts: 10_000,
        }
    }

    fn validate(&self, section: &str) -> Result<(), ConfigError> {
        let key = |k: &str| format!("{section}.{k}");
        in_range(&key("actor_lr"), self.actor_lr, 0.0, 1.0, false)?;
        in_range(&key("critic_lr"), self.critic_lr, 0.0, 1.0, false)?;
        in_range(&key("tau"), self.tau, 0.0, 1.0, false)?;
        at_least(&key("policy_delay"), self.policy_delay, 1)?;
        in_range(&key("target_noise"), self.target_noise, 0.0, 10.0, true)?;
        in_range(&key("noise_clip"), self.noise_clip, 0.0, 10.0, true)?;
        in_range(&key("exploration_noise"), self.exploration_noise, 0.0, 10.0, true)?;
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(invalid(&key("hidden"), format!("{:?}: at least one layer, none empty", self.hidden)));
        }
        if !(1..=2).contains(&self.critics) {
            return Err(invalid(&key("critics"), format!("{} critics: 1 (DDPG) or 2 (TD3)", self.critics)));
        }
        Ok(())
    }
}

fn default_ddpg() -> Td3Config {
    Td3Config::ddpg()
}

fn default_td3() -> Td3Config {
    Td3Config::td3()
}

/// SAC with automatic entropy tuning, Stable-Baselines3's implementation and its RL Zoo MuJoCo settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SacConfig {
    pub actor_lr: f64,
    pub critic_lr: f64,
    /// Learning rate of `log α`.
    pub alpha_lr: f64,
    pub tau: f64,
    pub initial_alpha: f64,
    /// The entropy `-log π` is driven towards; absent: `-D`, SB3's `"auto"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_entropy: Option<f64>,
    pub hidden: Vec<usize>,
    pub learning_starts: usize,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig { actor_lr: 3e-4, critic_lr: 3e-4, alpha_lr: 3e-4, tau: 0.005, initial_alpha: 1.0, target_entropy: None,
                    hidden: vec![256, 256], learning_starts: 10_000 }
    }
}

impl SacConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        for (k, lr) in [("sac.actor_lr", self.actor_lr), ("sac.critic_lr", self.critic_lr), ("sac.alpha_lr", self.alpha_lr)] {
            in_range(k, lr, 0.0, 1.0, false)?;
        }
        in_range("sac.tau", self.tau, 0.0, 1.0, false)?;
        in_range("sac.initial_alpha", self.initial_alpha, 0.0, 1e6, false)?;
        if let Some(t) = self.target_entropy {
            in_range("sac.target_entropy", t, -1e6, 1e6, true)?;
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(invalid("sac.hidden", format!("{:?}: at least one layer, none empty", self.hidden)));
        }
        Ok(())
    }
}

/// What a run shows beyond its losses and returns: the paper's Figure 5 and the friction-angle diagnostic
/// (algorithm §8), both sent to the viewer, the diagnostic also written with each evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TelemetryConfig {
    /// Environment steps between two snapshots of buffer actions and their background vectors (viewer only).
    pub action_sample_every: usize,
    /// Buffer rows in each snapshot.
    pub action_sample_size: usize,
    /// Histogram bins over `[-1, 1]` per action dimension.
    pub histogram_bins: usize,
    /// States per evaluation at which the diagnostic estimates true returns (`K`; 0 turns it off).
    pub friction_states: usize,
    /// Environment steps of each return estimate before bootstrapping with `γ^H Q1` (`H`).
    pub friction_horizon: usize,
    /// Runs shorter than this skip the diagnostic: it costs `2·K·H` policy steps per evaluation.
    pub friction_min_run_steps: u64,
    /// Evaluation episodes of each evaluation drawn as the moving robot (viewer only).
    pub robot_episodes: usize,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        TelemetryConfig {
            action_sample_every: 5000,
            action_sample_size: 1000,
            histogram_bins: 40,
            friction_states: 10,
            friction_horizon: 100,
            friction_min_run_steps: 100_000,
            robot_episodes: 1,
        }
    }
}

/// A whole config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// The Gymnasium id the file was written for.
    pub task: String,
    pub common: CommonConfig,
    pub fql: FqlConfig,
    #[serde(default = "default_td3")]
    pub td3: Td3Config,
    #[serde(default)]
    pub sac: SacConfig,
    #[serde(default = "default_ddpg")]
    pub ddpg: Td3Config,
    #[serde(default)]
    pub telemetry: TelemetryConfig,
}

/// The shipped `config/<task>.toml` text for a task.
pub fn default_text(task: TaskId) -> &'static str {
    match task {
        TaskId::Hopper => include_str!("../../config/hopper.toml"),
        TaskId::HalfCheetah => include_str!("../../config/half_cheetah.toml"),
        TaskId::Walker2d => include_str!("../../config/walker2d.toml"),
        TaskId::Ant => include_str!("../../config/ant.toml"),
        TaskId::Humanoid => include_str!("../../config/humanoid.toml"),
    }
}

impl Config {
    /// The spec's defaults for a task.
    pub fn for_task(task: TaskId) -> Config {
        Config::for_task_with(task, &[]).expect("shipped config files are valid")
    }

    /// The shipped `config/<task>.toml` with `section.key=value` overrides applied.
    pub fn for_task_with(task: TaskId, overrides: &[String]) -> Result<Config, ConfigError> {
        Config::parse(default_text(task), &format!("shipped for {task}"), overrides)
    }

    /// The defaults for the task named `name`: a shipped task's own file, and for any other (a task file of
    /// one's own) FQL's defaults as `config/hopper.toml` has them (docs/algorithm.md §6), for that task.
    pub fn for_task_named(name: &str, overrides: &[String]) -> Result<Config, ConfigError> {
        if let Ok(id) = name.parse::<TaskId>() {
            return Config::for_task_with(id, overrides);
        }
        let mut table: toml::Table = default_text(TaskId::Hopper).parse().expect("the shipped config parses");
        table.insert("task".into(), toml::Value::String(name.to_string()));
        let text = toml::to_string(&table).expect("a TOML table serialises");
        Config::parse(&text, &format!("FQL's defaults (config/hopper.toml) for {name}"), overrides)
    }

    /// Parses TOML text, applies `section.key=value` overrides, and checks every value. A value of the wrong
    /// type is blamed on where it came from: the file, or the override that set it.
    pub fn parse(text: &str, origin: &str, overrides: &[String]) -> Result<Config, ConfigError> {
        let parse_err = |e: toml::de::Error| ConfigError::Parse { origin: origin.to_string(), message: e.to_string().trim().to_string() };
        let mut table: toml::Table = text.parse().map_err(parse_err)?;
        let typed = |t: &toml::Table| toml::Value::Table(t.clone()).try_into::<Config>();
        typed(&table).map_err(parse_err)?;
        for o in overrides {
            apply_override(&mut table, o)?;
            typed(&table).map_err(|e| ConfigError::Override { setting: o.trim().to_string(), message: e.to_string().trim().to_string() })?;
        }
        let config: Config = typed(&table).map_err(parse_err)?;
        config.validate()?;
        Ok(config)
    }

    /// Range checks that do not depend on the task.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = &self.common;
        if self.task.trim().is_empty() {
            return Err(invalid("task", "empty"));
        }
        in_range("common.gamma", c.gamma, 0.0, 1.0, false)?;
        at_least("common.batch_size", c.batch_size, 2)?;
        at_least("common.buffer_size", c.buffer_size, c.batch_size)?;
        in_range("common.exploration_noise", c.exploration_noise, 0.0, 10.0, true)?;
        at_least("common.eval_every", c.eval_every, 1)?;
        at_least("common.eval_episodes", c.eval_episodes, 1)?;
        self.fql.validate()?;
        self.td3.validate("td3")?;
        self.ddpg.validate("ddpg")?;
        self.sac.validate()?;
        let t = &self.telemetry;
        at_least("telemetry.action_sample_every", t.action_sample_every, 1)?;
        at_least("telemetry.action_sample_size", t.action_sample_size, 1)?;
        at_least("telemetry.histogram_bins", t.histogram_bins, 1)?;
        at_least("telemetry.friction_horizon", t.friction_horizon, 1)?;
        Ok(())
    }

    /// Checks that fit a task's sizes: FQL's orthonormal background needs at least two action dimensions.
    pub fn validate_for(&self, task: &str, action_dim: usize) -> Result<(), ConfigError> {
        if self.task != task {
            return Err(invalid("task", format!("this config is for {}, not {task}", self.task)));
        }
        if action_dim < 2 && self.fql.background != Background::Zero {
            return Err(invalid(
                "fql.background",
                format!("{:?} needs orthonormal actions, which a 1-D action space does not have; use \"zero\"",
                        self.fql.background).to_lowercase(),
            ));
        }
        Ok(())
    }

    /// The shared settings as `algo` uses them: each learner starts training after its own reference's
    /// number of random steps (FQL: `common.learning_starts`, algorithm §6's per-task value).
    pub fn common_for(&self, algo: super::learner::Algo) -> CommonConfig {
        let learning_starts = match algo {
            super::learner::Algo::Fql => self.common.learning_starts,
            super::learner::Algo::Td3 => self.td3.learning_starts,
            super::learner::Algo::Ddpg => self.ddpg.learning_starts,
            super::learner::Algo::Sac => self.sac.learning_starts,
        };
        CommonConfig { learning_starts, ..self.common.clone() }
    }

    /// Why an override of `key` (`section.key`) would not reach a run of `algo`, naming what does; none where
    /// it does. Each learner reads `[common]` (but its own warm-up, and its own or no exploration noise), its
    /// own section and `[telemetry]` (whose buffer-against-background snapshots only FQL has).
    pub fn ignored_by(algo: super::learner::Algo, key: &str) -> Option<String> {
        use super::learner::Algo;
        let (section, name) = key.trim().split_once('.').unwrap_or(("", key.trim()));
        let own = algo.name();
        if let Some(theirs) = Config::own_key(algo, key) {
            let what = if name == "learning_starts" { "warms up for" } else { "explores with" };
            return Some(format!("a {own} run {what} {theirs} (its reference's), not {}: set {theirs}", key.trim()));
        }
        match (section, name) {
            ("fql" | "td3" | "ddpg" | "sac", _) if section != own => Some(format!("{key} sets the {section} learner, which a {own} run does not use")),
            ("common", "exploration_noise") if algo == Algo::Sac => Some("SAC explores by sampling its stochastic policy: it has no exploration noise to set".into()),
            ("telemetry", "action_sample_every" | "action_sample_size" | "histogram_bins") if algo != Algo::Fql => {
                Some(format!("{key} shapes the viewer's buffer-against-background action snapshots, which only FQL has"))
            }
            _ => None,
        }
    }

    /// The key a run of `algo` reads in place of the shared `key` it ignores (`td3.learning_starts` for
    /// `common.learning_starts`); none where it reads `key` itself or has no such setting.
    pub fn own_key(algo: super::learner::Algo, key: &str) -> Option<String> {
        use super::learner::Algo;
        match (key.trim(), algo) {
            ("common.learning_starts", Algo::Td3 | Algo::Ddpg | Algo::Sac) | ("common.exploration_noise", Algo::Td3 | Algo::Ddpg) => {
                Some(format!("{}.{}", algo.name(), key.trim().trim_start_matches("common.")))
            }
            _ => None,
        }
    }

    /// Refuses the first override that a run of `algo` would not read, with [`Config::ignored_by`]'s reason.
    pub fn check_overrides_for(algo: super::learner::Algo, overrides: &[String]) -> Result<(), ConfigError> {
        for o in overrides {
            let key = override_key(o);
            if let Some(why) = Config::ignored_by(algo, key) {
                return Err(ConfigError::Ignored { key: key.to_string(), why });
            }
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a config always serialises")
    }
}

fn in_range(key: &str, v: f64, lo: f64, hi: f64, lo_inclusive: bool) -> Result<(), ConfigError> {
    let ok = v.is_finite() && (if lo_inclusive { v >= lo } else { v > lo }) && v <= hi;
    if ok {
        Ok(())
    } else {
        let open = if lo_inclusive { '[' } else { '(' };
        Err(invalid(key, format!("{v} is outside {open}{lo}, {hi}]")))
    }
}

fn at_least(key: &str, v: usize, min: usize) -> Result<(), ConfigError> {
    if v >= min { Ok(()) } else { Err(invalid(key, format!("{v} is below the minimum {min}"))) }
}

/// The `section.key` of a `section.key=value` override.
pub fn override_key(o: &str) -> &str {
    o.split_once('=').map_or(o, |(k, _)| k).trim()
}

/// Sets `section.key` (or a top-level `key`) to `value`, read as a TOML value (a bare word is a string).
fn apply_override(table: &mut toml::Table, o: &str) -> Result<(), ConfigError> {
    let (path, raw) = o.split_once('=').ok_or_else(|| ConfigError::BadOverride(o.to_string()))?;
    let path = path.trim();
    let value = format!("v = {}", raw.trim())
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.trim().to_string()));
    let mut parts: Vec<&str> = path.split('.').collect();
    let last = parts.pop().filter(|k| !k.is_empty()).ok_or_else(|| ConfigError::BadOverride(o.to_string()))?;
    let mut t = table;
    for p in parts {
        t = t
            .get_mut(p)
            .and_then(toml::Value::as_table_mut)
            .ok_or_else(|| invalid(path, format!("there is no section `{p}`")))?;
    }
    if !t.contains_key(last) {
        return Err(invalid(path, "unknown key"));
    }
    t.insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_configs_carry_the_spec_defaults() {
        let table = [
            (TaskId::Hopper, 3e-4, 5.0, 0.003, 5_000),
            (TaskId::HalfCheetah, 1e-3, 2.0, 0.005, 25_000),
            (TaskId::Walker2d, 1e-3, 2.0, 0.005, 10_000),
            (TaskId::Ant, 1e-3, 0.0, 0.005, 25_000),
            (TaskId::Humanoid, 3e-4, 0.0, 0.003, 25_000),
        ];
        for (task, lr, beta, tau, starts) in table {
            let c = Config::for_task(task);
            assert_eq!(c.task, task.gym_id());
            assert_eq!((c.fql.critic_lr, c.fql.beta, c.fql.tau, c.common.learning_starts), (lr, beta, tau, starts));
            assert_eq!((c.common.gamma, c.common.buffer_size, c.common.batch_size), (0.99, 1_000_000, 256));
            assert_eq!((c.common.exploration_noise, c.fql.policy_delay, c.fql.latent_per_action_dim), (0.1, 2, 2));
            assert_eq!((c.fql.candidates, c.fql.target_candidates), (128, 16));
            assert_eq!((c.fql.actor_lr, c.fql.cvae_lr), (3e-4, 1e-3));
            assert_eq!((c.fql.background, c.fql.tc), (Background::Critic, TcMode::Grad));
            assert_eq!((c.fql.discriminator, c.fql.beta_warmup, c.fql.kl_free_bits, c.fql.perturbation), (DiscriminatorKind::Linear, 0, 0.0, 0.0), "the extensions are off");
        }
    }

    #[test]
    fn a_beta_warmup_rises_linearly_then_holds() {
        let mut c = Config::for_task(TaskId::Hopper).fql;
        assert_eq!((c.beta_at(0), c.beta_at(1_000_000)), (5.0, 5.0));
        c.beta_warmup = 1000;
        assert_eq!([0, 250, 1000, 5000].map(|t| c.beta_at(t)), [0.0, 1.25, 5.0, 5.0]);
        assert!(error_of(default_text(TaskId::Hopper), &["fql.kl_free_bits=-0.1"]).contains("fql.kl_free_bits"));
    }

    #[test]
    fn overrides_replace_single_values() {
        let o = ["fql.beta=0.5".to_string(), "fql.background=zero".into(), "common.batch_size = 64".into()];
        let c = Config::parse(default_text(TaskId::Hopper), "t", &o).unwrap();
        assert_eq!((c.fql.beta, c.fql.background, c.common.batch_size), (0.5, Background::Zero, 64));
    }

    fn error_of(text: &str, overrides: &[&str]) -> String {
        let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        Config::parse(text, "t", &o).unwrap_err().to_string()
    }

    #[test]
    fn bad_values_name_their_key() {
        let hopper = default_text(TaskId::Hopper);
        assert!(error_of(hopper, &["fql.betta=1"]).contains("fql.betta"));
        assert!(error_of(hopper, &["fql.tau=0"]).contains("fql.tau"));
        assert!(error_of(hopper, &["fql.tau=1.5"]).contains("fql.tau"));
        assert!(error_of(hopper, &["common.gamma=-1"]).contains("common.gamma"));
        assert!(error_of(hopper, &["fql.critic_lr=nan"]).contains("fql.critic_lr"));
        assert!(error_of(hopper, &["common.batch_size=1"]).contains("common.batch_size"));
        assert!(error_of(hopper, &["fql.background=sideways"]).contains("sideways"));
        assert!(error_of(hopper, &["nosection.x=1"]).contains("nosection"));
        assert!(error_of(hopper, &["beta"]).contains("section.key=value"));
        let unknown = hopper.replace("[fql]", "[fql]\nwarp = 9");
        assert!(error_of(&unknown, &[]).contains("warp"), "{}", error_of(&unknown, &[]));
        let missing = hopper.replace("beta = 5.0", "");
        assert!(error_of(&missing, &[]).contains("beta"));
        assert!(error_of("task = [", &[]).contains("config t"));
        assert!(error_of(&hopper.replace("\"Hopper-v4\"", "\"\""), &[]).contains("task"));
        // A value of the wrong type is the override's fault, not the shipped file's.
        let e = Config::for_task_with(TaskId::Hopper, &["fql.beta=2".into(), "common.batch_size=-1".into()]).unwrap_err().to_string();
        assert!(e.starts_with("--set common.batch_size=-1: ") && !e.contains("shipped"), "{e}");
        let e = Config::for_task_with(TaskId::Hopper, &["fql.candidates=\"many\"".into()]).unwrap_err().to_string();
        assert!(e.starts_with("--set fql.candidates=\"many\": "), "{e}");
    }

    #[test]
    fn one_dimensional_actions_need_zero_background() {
        let c = Config::for_task(TaskId::Hopper);
        let e = c.validate_for("Hopper-v4", 1).unwrap_err().to_string();
        assert!(e.contains("fql.background"), "{e}");
        let mut z = c.clone();
        z.fql.background = Background::Zero;
        z.validate_for("Hopper-v4", 1).unwrap();
        assert!(c.validate_for("Walker2d-v4", 6).unwrap_err().to_string().contains("Walker2d-v4"));
    }

    #[test]
    fn round_trips_through_toml() {
        let c = Config::for_task(TaskId::Ant);
        assert_eq!(Config::parse(&c.to_toml(), "t", &[]).unwrap(), c);
    }
}
