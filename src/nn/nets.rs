//! Small network building blocks over candle: linear layers with `(in, out)` weights, MLPs, Adam.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarMap;
use rand::Rng;

use super::grads::Grads;
use super::inference::{self, LayerRef, PerState, Pinned};
use super::kernels::{self, Act, AdamUpdate, SoftUpdate};
use super::matmul::{Precision, Rounded};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Creates named, seeded parameters in a [`VarMap`] (candle's own initialisers draw from an unseeded RNG).
pub struct ParamInit<'a, R: Rng> {
    pub map: &'a VarMap,
    pub rng: &'a mut R,
    pub device: &'a Device,
    /// The precision of the products of every layer made here.
    pub precision: Precision,
}

impl<R: Rng> ParamInit<'_, R> {
    /// A parameter drawn from `U(-bound, bound)`, PyTorch's `nn.Linear` default with `bound = 1/sqrt(in)`.
    pub fn uniform(&mut self, name: &str, shape: &[usize], bound: f64) -> Result<Var> {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = (0..n).map(|_| self.rng.random_range(-bound..bound) as f32).collect();
        let var = Var::from_tensor(&Tensor::from_vec(values, shape, self.device)?)?;
        let mut data = self.map.data().lock().expect("var map lock");
        if data.insert(name.to_string(), var.clone()).is_some() {
            candle_core::bail!("parameter {name} defined twice");
        }
        Ok(var)
    }
}

/// Counts writes to parameters (optimiser steps, soft updates, copies, checkpoint loads). A weight's bf16
/// rounding made at one count stays that weight's rounding while the count stays: a serving agent writes
/// nothing, so it rounds each weight once instead of on every request.
static PARAMETER_WRITES: AtomicU64 = AtomicU64::new(0);

/// Called after every write to a parameter's values.
pub(crate) fn parameters_written() {
    PARAMETER_WRITES.fetch_add(1, Ordering::SeqCst);
}

/// A weight's bf16 rounding and the write count it was made at.
type RoundedCache = Arc<Mutex<Option<(u64, Arc<Rounded>)>>>;

/// `y = x·W + b` with `W` stored as `(in, out)`, so neither direction of the product needs a transpose copy.
#[derive(Clone)]
pub struct Linear {
    pub weight: Var,
    pub bias: Option<Var>,
    pub precision: Precision,
    rounded: RoundedCache,
}

impl Linear {
    pub fn new<R: Rng>(init: &mut ParamInit<'_, R>, name: &str, inputs: usize, outputs: usize, bias: bool) -> Result<Linear> {
        let bound = 1.0 / (inputs as f64).sqrt();
        let weight = init.uniform(&format!("{name}.weight"), &[inputs, outputs], bound)?;
        let bias = if bias { Some(init.uniform(&format!("{name}.bias"), &[outputs], bound)?) } else { None };
        Ok(Linear { weight, bias, precision: init.precision, rounded: RoundedCache::default() })
    }

    /// The weights' bf16 rounding when this layer's forward product runs in bf16 (`w` must be its weight
    /// values), made once per parameter write count.
    pub fn rounded_weight(&self, w: &[f32]) -> Option<Arc<Rounded>> {
        if !self.precision.bf16_for(self.outputs(), self.inputs()) {
            return None;
        }
        let count = PARAMETER_WRITES.load(Ordering::SeqCst);
        let mut cache = self.rounded.lock().unwrap_or_else(|e| e.into_inner());
        match &*cache {
            Some((at, r)) if *at == count => Some(r.clone()),
            _ => {
                let r = Arc::new(Rounded::of(w));
                *cache = Some((count, r.clone()));
                Some(r)
            }
        }
    }

    pub fn inputs(&self) -> usize {
        self.weight.dims()[0]
    }

    pub fn outputs(&self) -> usize {
        self.weight.dims()[1]
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, Act::Identity, false)
    }

    /// Forward through constant copies of the weights: gradients reach `x` but no parameter.
    pub fn forward_frozen(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, Act::Identity, true)
    }

    /// `act(x·W + b)` as one fused op; `frozen` uses constant copies of the weights.
    pub fn apply(&self, x: &Tensor, act: Act, frozen: bool) -> Result<Tensor> {
        let w = if frozen { self.weight.as_tensor().detach() } else { self.weight.as_tensor().clone() };
        let b = self.bias.as_ref().map(|b| if frozen { b.as_tensor().detach() } else { b.as_tensor().clone() });
        kernels::linear(x, &w, b.as_ref(), act, self.precision)
    }

    pub fn vars(&self) -> Vec<Var> {
        std::iter::once(self.weight.clone()).chain(self.bias.clone()).collect()
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputActivation {
    Identity,
    Tanh,
    /// A trunk whose output feeds further layers (SAC's Gaussian heads).
    Relu,
}

/// Linear layers with ReLU between them and an optional `tanh` (or ReLU) on the output.
#[derive(Clone)]
pub struct Mlp {
    pub layers: Vec<Linear>,
    pub output: OutputActivation,
}

impl Mlp {
    /// Layers `sizes[0] → sizes[1] → … → sizes[last]`, named `name.l0`, `name.l1`, ….
    pub fn new<R: Rng>(init: &mut ParamInit<'_, R>, name: &str, sizes: &[usize], bias: bool, output: OutputActivation) -> Result<Mlp> {
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, w)| Linear::new(init, &format!("{name}.l{i}"), w[0], w[1], bias))
            .collect::<Result<_>>()?;
        Ok(Mlp { layers, output })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, false)
    }

    pub fn forward_frozen(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, true)
    }

    fn apply(&self, x: &Tensor, frozen: bool) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.apply(&h, self.act_of(i), frozen)?;
        }
        Ok(h)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.layers.iter().flat_map(Linear::vars).collect()
    }

    pub(super) fn act_of(&self, i: usize) -> Act {
        match (i + 1 < self.layers.len(), self.output) {
            (true, _) => Act::Relu,
            (false, OutputActivation::Identity) => Act::Identity,
            (false, OutputActivation::Tanh) => Act::Tanh,
            (false, OutputActivation::Relu) => Act::Relu,
        }
    }

    /// Runs `x (rows × in)` through the network outside candle's graph (no gradient), into `out`.
    pub fn infer(&self, x: &[f32], rows: usize, out: &mut Vec<f32>) -> Result<()> {
        if x.len() != rows * self.layers[0].inputs() {
            candle_core::bail!("infer: {} values for {rows} rows of {}", x.len(), self.layers[0].inputs());
        }
        self.with_layer_refs(|layers| inference::infer(x, rows, layers, out, self.layers[0].precision))
    }

    /// [`Mlp::infer`] over rows that share states, the first layer's state part computed once per state.
    pub fn infer_per_state(&self, input: &PerState, out: &mut Vec<f32>) -> Result<()> {
        self.with_layer_refs(|layers| inference::infer_per_state(input, layers, out, self.layers[0].precision))
    }

    /// `f` on read-only views of the layers' current weights.
    fn with_layer_refs<T>(&self, f: impl FnOnce(&[LayerRef]) -> Result<T>) -> Result<T> {
        let tensors: Vec<Tensor> = self.vars().iter().map(|v| v.as_tensor().clone()).collect();
        let pinned = Pinned::new(&tensors);
        let mut layers = Vec::with_capacity(self.layers.len());
        let mut next = 0;
        for (i, l) in self.layers.iter().enumerate() {
            let w = pinned.slice(next)?;
            next += 1;
            let b = if l.bias.is_some() {
                next += 1;
                Some(pinned.slice(next - 1)?)
            } else {
                None
            };
            layers.push(LayerRef { w, rounded: l.rounded_weight(w), b, inputs: l.inputs(), outputs: l.outputs(), act: self.act_of(i) });
        }
        f(&layers)
    }
}

impl Mlp {
    /// `net([s, rest])` for `k` consecutive rows of `rest` (each `rest_dim` wide: an action, or the decoder's
    /// latents) per state of `states` (each `obs_dim` wide), outside the graph (no gradient); when states
    /// repeat, the first layer's state part once per state ([`PerState`]).
    pub fn on_state_rows(&self, states: &[f32], obs_dim: usize, k: usize, rest: &[f32], rest_dim: usize) -> Result<Vec<f32>> {
        let mut out = Vec::new();
        if k > 1 {
            self.infer_per_state(&PerState { states, obs_dim, k, rest, rest_dim }, &mut out)?;
        } else {
            self.infer(&rows_with_state(states, obs_dim, k, &[(rest, rest_dim)]), rest.len() / rest_dim.max(1), &mut out)?;
        }
        Ok(out)
    }
}

/// `θ' ← τθ + (1 - τ)θ'` for matching parameter lists.
pub fn soft_update(target: &[Var], source: &[Var], tau: f64) -> Result<()> {
    for (t, s) in target.iter().zip(source) {
        t.as_tensor().inplace_op2(s.as_tensor(), &SoftUpdate(tau as f32))?;
    }
    parameters_written();
    Ok(())
}

/// Copies parameter values (targets start equal to their networks).
pub fn copy_into(target: &[Var], source: &[Var]) -> Result<()> {
    for (t, s) in target.iter().zip(source) {
        t.set(s.as_tensor())?;
    }
    parameters_written();
    Ok(())
}

/// Adam as PyTorch implements it (`torch.optim.Adam`, no weight decay, no amsgrad), with its state exposed
/// so that it can be checkpointed. Each step is one fused in-place loop per parameter.
pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub steps: u64,
    params: Vec<Var>,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
}

impl Adam {
    pub fn new(params: Vec<Var>, lr: f64) -> Result<Adam> {
        let m = params.iter().map(|p| vec![0.0; p.elem_count()]).collect();
        let v = params.iter().map(|p| vec![0.0; p.elem_count()]).collect();
        Ok(Adam { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, steps: 0, params, m, v })
    }

    pub fn params(&self) -> &[Var] {
        &self.params
    }

    /// One update from the gradients in `grads`; parameters without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        let tensors: Vec<Option<Tensor>> =
            self.params.iter().map(|p| grads.get(p.as_tensor()).map(Tensor::contiguous).transpose()).collect::<Result<_>>()?;
        let views: Vec<_> = tensors.iter().map(|t| t.as_ref().map(Tensor::storage_and_layout)).collect();
        let slices: Vec<Option<&[f32]>> =
            views.iter().map(|v| v.as_ref().map(|(s, l)| kernels::storage_f32(s, l, "grad")).transpose()).collect::<Result<_>>()?;
        self.step_slices(&slices)
    }

    /// One update from gradients computed outside candle's graph ([`Grads`]).
    pub fn step_grads(&mut self, grads: &Grads) -> Result<()> {
        let slices: Vec<Option<&[f32]>> = self.params.iter().map(|p| grads.get(p)).collect();
        self.step_slices(&slices)
    }

    /// One update from each parameter's gradient, in parameter order (`None`: left alone).
    fn step_slices(&mut self, grads: &[Option<&[f32]>]) -> Result<()> {
        self.steps += 1;
        let bias_correction1 = (1.0 - self.beta1.powi(self.steps as i32)) as f32;
        let bias_correction2_sqrt = (1.0 - self.beta2.powi(self.steps as i32)).sqrt() as f32;
        for (((p, m), v), g) in self.params.iter().zip(&mut self.m).zip(&mut self.v).zip(grads) {
            let Some(g) = *g else { continue };
            let update = AdamUpdate {
                g,
                m: std::cell::RefCell::new(m.as_mut_slice()),
                v: std::cell::RefCell::new(v.as_mut_slice()),
                lr: self.lr as f32,
                beta1: self.beta1 as f32,
                beta2: self.beta2 as f32,
                eps: self.eps as f32,
                bias_correction1,
                bias_correction2_sqrt,
            };
            p.as_tensor().inplace_op1(&update)?;
        }
        parameters_written();
        Ok(())
    }

    /// The moment estimates, named `prefix.{i}.m` / `prefix.{i}.v`, for checkpoints.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (i, p) in self.params.iter().enumerate() {
            for (which, values) in [("m", &self.m[i]), ("v", &self.v[i])] {
                let t = Tensor::from_slice(values, p.shape(), p.device()).expect("moments match their parameter");
                out.push((format!("{prefix}.{i}.{which}"), t));
            }
        }
        out
    }

    /// Restores moment estimates saved by [`Adam::state`], checking every shape.
    pub fn load_state(&mut self, prefix: &str, tensors: &std::collections::HashMap<String, Tensor>, steps: u64) -> Result<()> {
        for i in 0..self.params.len() {
            for (which, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{prefix}.{i}.{which}");
                let t = tensors.get(&key).ok_or_else(|| candle_core::Error::Msg(format!("missing optimiser state {key}")))?;
                if t.shape() != self.params[i].shape() {
                    candle_core::bail!("optimiser state {key} has shape {:?}, expected {:?}", t.dims(), self.params[i].dims());
                }
                *slot = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            }
        }
        self.steps = steps;
        Ok(())
    }
}

/// Twin critics `Q1, Q2` on `[s, a]`.
pub struct TwinCritic {
    pub q1: Mlp,
    pub q2: Mlp,
}

impl TwinCritic {
    pub fn new<R: Rng>(init: &mut ParamInit<'_, R>, name: &str, inputs: usize, hidden: &[usize]) -> Result<TwinCritic> {
        let sizes: Vec<usize> = std::iter::once(inputs).chain(hidden.iter().copied()).chain([1]).collect();
        Ok(TwinCritic {
            q1: Mlp::new(init, &format!("{name}.q1"), &sizes, true, OutputActivation::Identity)?,
            q2: Mlp::new(init, &format!("{name}.q2"), &sizes, true, OutputActivation::Identity)?,
        })
    }

    /// `|Q1 − Q2|` of each row, state `i` of `states` paired with row `i` of `actions`. No gradient.
    pub fn gap(&self, states: &[f32], obs_dim: usize, actions: &[f32], act_dim: usize) -> Result<Vec<f32>> {
        critic_gap([&self.q1, &self.q2], states, obs_dim, actions, act_dim)
    }
}

/// `|q1 − q2|` of two critics at each row, state `i` of `states` paired with row `i` of `actions`. No gradient.
pub fn critic_gap([q1, q2]: [&Mlp; 2], states: &[f32], obs_dim: usize, actions: &[f32], act_dim: usize) -> Result<Vec<f32>> {
    let (a, b) = (q1.on_state_rows(states, obs_dim, 1, actions, act_dim)?, q2.on_state_rows(states, obs_dim, 1, actions, act_dim)?);
    Ok(a.iter().zip(&b).map(|(a, b)| (a - b).abs()).collect())
}

impl TwinCritic {
    pub fn vars(&self) -> Vec<Var> {
        let mut v = self.q1.vars();
        v.extend(self.q2.vars());
        v
    }
}

pub fn cat(parts: &[&Tensor]) -> Result<Tensor> {
    Tensor::cat(parts, 1)
}

/// Rows `[s_i, parts...]` where row `r` pairs state `r / k` with row `r` of each part (`(values, width)`).
pub fn rows_with_state(states: &[f32], obs_dim: usize, k: usize, parts: &[(&[f32], usize)]) -> Vec<f32> {
    let rows = states.len() / obs_dim * k;
    let width = obs_dim + parts.iter().map(|p| p.1).sum::<usize>();
    let mut x = Vec::with_capacity(rows * width);
    for r in 0..rows {
        let i = r / k;
        x.extend_from_slice(&states[i * obs_dim..(i + 1) * obs_dim]);
        for (values, w) in parts {
            x.extend_from_slice(&values[r * w..(r + 1) * w]);
        }
    }
    x
}

pub fn scalar(t: &Tensor) -> Result<f32> {
    t.to_scalar::<f32>()
}

/// Index of the smallest value (the first on ties).
pub fn argmin(v: &[f32]) -> usize {
    v.iter().enumerate().fold(0, |best, (i, &x)| if x < v[best] { i } else { best })
}

/// Index of the largest value (the first on ties).
pub fn argmax(v: &[f32]) -> usize {
    v.iter().enumerate().fold(0, |best, (i, &x)| if x > v[best] { i } else { best })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn adam_matches_pytorch_first_steps() {
        // torch: p = tensor([1.0, -2.0]); Adam(lr=0.1); loss = (p**2).sum(); two steps ->
        // step 1: p - 0.1 * sign(g) = [0.9, -1.9]; step 2 computed by hand below.
        let p = Var::new(&[1.0f32, -2.0], &Device::Cpu).unwrap();
        let mut adam = Adam::new(vec![p.clone()], 0.1).unwrap();
        let mut expected = [1.0f64, -2.0];
        let (mut m, mut v) = ([0.0f64; 2], [0.0f64; 2]);
        for t in 1..=3 {
            let loss = p.as_tensor().sqr().unwrap().sum_all().unwrap();
            adam.step(&loss.backward().unwrap()).unwrap();
            for i in 0..2 {
                let g = 2.0 * expected[i];
                m[i] = 0.9 * m[i] + 0.1 * g;
                v[i] = 0.999 * v[i] + 0.001 * g * g;
                let (bc1, bc2) = (1.0 - 0.9f64.powi(t), 1.0 - 0.999f64.powi(t));
                expected[i] -= 0.1 / bc1 * m[i] / ((v[i].sqrt() / bc2.sqrt()) + 1e-8);
            }
            let got = p.as_tensor().to_vec1::<f32>().unwrap();
            for i in 0..2 {
                assert!((got[i] as f64 - expected[i]).abs() < 1e-5, "step {t}: {got:?} vs {expected:?}");
            }
        }
    }

    #[test]
    fn adam_state_keeps_no_graph() {
        // Moments built from gradients must not hold on to the graphs those came from (a leak that grew by
        // every step's whole graph).
        let p = Var::new(&[[1.0f32, -2.0]], &Device::Cpu).unwrap();
        let mut adam = Adam::new(vec![p.clone()], 0.1).unwrap();
        for _ in 0..2 {
            let loss = p.as_tensor().sqr().unwrap().sum_all().unwrap();
            adam.step(&loss.backward().unwrap()).unwrap();
        }
        assert!(adam.state("a").iter().all(|(_, t)| !t.track_op()));
        assert!(!p.as_tensor().detach().track_op());
    }

    #[test]
    fn inference_path_matches_the_graph_path() {
        let map = VarMap::new();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut init = ParamInit { map: &map, rng: &mut rng, device: &Device::Cpu, precision: Precision::F32 };
        for (bias, out) in [(true, OutputActivation::Tanh), (false, OutputActivation::Identity)] {
            let mlp = Mlp::new(&mut init, if bias { "a" } else { "b" }, &[7, 33, 20, 3], bias, out).unwrap();
            // 600 rows: more than two of infer's blocks, the last one short.
            let x: Vec<f32> = (0..600 * 7).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
            let graph = mlp.forward(&Tensor::from_slice(&x, (600, 7), &Device::Cpu).unwrap()).unwrap();
            let mut fast = Vec::new();
            mlp.infer(&x, 600, &mut fast).unwrap();
            let graph = graph.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(fast.len(), graph.len());
            assert!(fast.iter().zip(&graph).all(|(a, b)| (a - b).abs() < 1e-5));
        }
    }

    #[test]
    fn frozen_forward_gives_no_parameter_gradient() {
        let map = VarMap::new();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut init = ParamInit { map: &map, rng: &mut rng, device: &Device::Cpu, precision: Precision::F32 };
        let mlp = Mlp::new(&mut init, "m", &[3, 4, 1], true, OutputActivation::Identity).unwrap();
        let x = Var::new(&[[0.1f32, 0.2, 0.3]], &Device::Cpu).unwrap();
        let grads = mlp.forward_frozen(x.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(x.as_tensor()).is_some());
        assert!(mlp.vars().iter().all(|v| grads.get(v.as_tensor()).is_none()));
        let grads = mlp.forward(x.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(mlp.vars().iter().all(|v| grads.get(v.as_tensor()).is_some()));
        assert_eq!(mlp.layers[0].weight.dims(), [3, 4], "weights stored (in, out)");
    }
}
