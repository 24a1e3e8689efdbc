//! What every learner holds and checkpoints the same way: its parameters by name in one [`VarMap`], its
//! Adam optimisers' moments and step counts, its training-step counter and its random generator.

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::nn::matmul::{self, PrecisionSetting, Resolved};
use crate::nn::nets::{Adam, ParamInit};

/// Where a ChaCha8 generator stands, so that a restored learner draws the same numbers.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    pub word_pos: u128,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> RngState {
        RngState { seed: rng.get_seed(), stream: rng.get_stream(), word_pos: rng.get_word_pos() }
    }

    pub fn restore(&self) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos);
        rng
    }
}

pub struct LearnerParams {
    pub map: VarMap,
    pub device: Device,
    /// Draws everything random a learner does after initialisation (batches, noise, samples).
    pub rng: ChaCha8Rng,
    pub train_steps: u64,
    /// The precision the products run in, and on which kernels.
    pub precision: Resolved,
}

impl LearnerParams {
    /// Empty parameters, and the seeded generator that initialises them (apart from the one that trains);
    /// the precision setting is resolved on this machine (`bf16` is refused where oneDNN has no bf16 product).
    pub fn new(seed: u64, precision: PrecisionSetting) -> Result<(LearnerParams, ChaCha8Rng)> {
        let precision = matmul::resolve(precision).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let p = LearnerParams { map: VarMap::new(), device: Device::Cpu, rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_F0C1), train_steps: 0, precision };
        Ok((p, ChaCha8Rng::seed_from_u64(seed)))
    }

    pub fn init<'a>(&'a self, rng: &'a mut ChaCha8Rng) -> ParamInit<'a, ChaCha8Rng> {
        ParamInit { map: &self.map, rng, device: &self.device, precision: self.precision.precision }
    }

    /// Every parameter, sorted by name.
    pub fn named(&self) -> Vec<(String, Tensor)> {
        let data = self.map.data().lock().expect("var map lock");
        let mut v: Vec<(String, Tensor)> = data.iter().map(|(k, var)| (k.clone(), var.as_tensor().clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Parameters and optimiser moments, for a checkpoint.
    pub fn tensors(&self, optimisers: &[(&'static str, &mut Adam)]) -> Vec<(String, Tensor)> {
        let mut out = self.named();
        for (prefix, opt) in optimisers {
            out.extend(opt.state(prefix));
        }
        out
    }

    /// The training-step counter and each optimiser's step count.
    pub fn counters(&self, optimisers: &[(&'static str, &mut Adam)]) -> Vec<(String, u64)> {
        let mut out = vec![("train_steps".to_string(), self.train_steps)];
        for (prefix, opt) in optimisers {
            out.push((format!("{prefix}.steps"), opt.steps));
        }
        out
    }

    /// Restores what [`LearnerParams::tensors`] and [`LearnerParams::counters`] gave, checking every name and
    /// shape before changing anything.
    pub fn load(&mut self, optimisers: &mut [(&'static str, &mut Adam)], tensors: &HashMap<String, Tensor>, counters: &BTreeMap<String, u64>, rng: &RngState) -> Result<()> {
        for (name, current) in self.named() {
            let t = tensors.get(&name).ok_or_else(|| candle_core::Error::Msg(format!("missing parameter {name}")))?;
            if t.shape() != current.shape() {
                candle_core::bail!("parameter {name} has shape {:?}, expected {:?}", t.dims(), current.dims());
            }
        }
        let count = |k: &str| counters.get(k).copied().ok_or_else(|| candle_core::Error::Msg(format!("missing counter {k}")));
        let train_steps = count("train_steps")?;
        for (prefix, opt) in optimisers.iter_mut() {
            opt.load_state(prefix, tensors, count(&format!("{prefix}.steps"))?)?;
        }
        {
            let data = self.map.data().lock().expect("var map lock");
            for (name, var) in data.iter() {
                var.set(&tensors[name].to_dtype(DType::F32)?)?;
            }
        }
        crate::nn::nets::parameters_written();
        self.train_steps = train_steps;
        self.rng = rng.restore();
        Ok(())
    }
}
