//! Which build on which machine made a run: every figure this project reports says so, and a table can only
//! compare settings if one build on one kind of machine made all of its runs.

use serde::{Deserialize, Serialize};

/// The commit this binary was built from (`unknown` outside a git checkout; see build.rs).
pub const BUILD_COMMIT: &str = env!("FQL_BUILD_COMMIT");

/// The CPU as far as a run's numbers depend on it: the model name from `/proc/cpuinfo` (a virtual machine's
/// may say only "AMD EPYC"), its family and model numbers (which tell one EPYC generation from another), the
/// f32 kernels picked at run time (AVX-512 and AVX2 sum in different orders) and whether it has AMX-BF16
/// (which the precision `auto` picks). Two machines with the same string run the same instructions.
pub fn cpu_model() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines().find_map(|l| {
            let (k, v) = l.split_once(':')?;
            (k.trim() == key).then(|| v.trim().to_string())
        })
    };
    let amx = info.lines().any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "amx_bf16"));
    let generation = match (field("cpu family"), field("model")) {
        (Some(f), Some(m)) => format!("family {f} model {m}; "),
        _ => String::new(),
    };
    format!(
        "{} ({generation}{}; {})",
        field("model name").unwrap_or_else(|| "unknown".into()),
        crate::nn::matmul::f32_isa(),
        if amx { "amx_bf16" } else { "no amx_bf16" }
    )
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

#[cfg(test)]
mod tests {
    #[test]
    fn the_cpu_names_its_generation_and_kernels() {
        let cpu = super::cpu_model();
        assert!(cpu.contains(crate::nn::matmul::f32_isa()) && cpu.contains("amx_bf16"), "{cpu}");
        #[cfg(target_arch = "x86_64")]
        assert!(cpu.contains("family "), "{cpu}");
    }
}
