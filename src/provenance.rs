//! Which build on which machine made a run: every figure this project reports says so, and a table can only
//! compare settings if one build on one machine made all of its runs.

use serde::{Deserialize, Serialize};

/// The commit this binary was built from (`unknown` outside a git checkout; see build.rs).
pub const BUILD_COMMIT: &str = env!("FQL_BUILD_COMMIT");

/// The CPU's model name from `/proc/cpuinfo`, with `amx_bf16` when it lists AMX-BF16 (the precision `auto`
/// picks and the speed both follow from it).
pub fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let name = info.lines().find_map(|l| l.strip_prefix("model name")?.split_once(':').map(|(_, v)| v.trim().to_string()));
    let amx = info.lines().any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "amx_bf16"));
    format!("{}{}", name.unwrap_or_else(|| "unknown".into()), if amx { " (amx_bf16)" } else { " (no amx_bf16)" })
}

/// One stretch of a run's training: from `from_step` on, by build `build` on a `cpu`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MadeBy {
    pub from_step: u64,
    pub build: String,
    pub cpu: String,
}

impl MadeBy {
    /// This binary on this machine, from `from_step`.
    pub fn here(from_step: u64) -> MadeBy {
        MadeBy { from_step, build: BUILD_COMMIT.into(), cpu: cpu_model() }
    }

    pub fn same_maker(&self, other: &MadeBy) -> bool {
        (&self.build, &self.cpu) == (&other.build, &other.cpu)
    }
}

impl std::fmt::Display for MadeBy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "build {} on {}", self.build, self.cpu)
    }
}
