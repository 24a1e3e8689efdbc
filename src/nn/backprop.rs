//! Gradients without candle's graph: a network's forward keeps what its backward needs ([`LayerTrace`],
//! [`MlpTrace`]), and the backward writes each parameter's gradient once into [`Grads`], which Adam reads.
//! The losses' own backwards, from the loss to the network's output, live beside each loss (the critics'
//! regression and the actor's ascent in `agent/losses.rs`, the cVAE's in `agent/cvae.rs`).
//!
//! candle's backward adds every gradient into a fresh zero tensor (`zeros_like`, then `add`): two extra
//! passes over each activation's and each weight's gradient, and at these sizes those passes cost more than
//! the products did (a third of the cVAE update's time, measured). The learners' losses are simple enough to
//! differentiate by hand; the tests check every hand-written gradient against candle's autograd.

use candle_core::Result;

use super::grads::Grads;
use super::kernels::{storage_f32, Act, Kept, LayerShape};
use super::nets::{Linear, Mlp};

/// What one layer's forward kept: its output and the bf16 roundings of its input and weights.
pub struct LayerTrace {
    pub y: Vec<f32>,
    kept: Kept,
    rows: usize,
    act: Act,
}

impl Linear {
    fn shape(&self, rows: usize, act: Act) -> LayerShape {
        LayerShape { rows, inputs: self.inputs(), outputs: self.outputs(), act, precision: self.precision }
    }

    /// `act(x·W + b)` for `rows` rows of `x`, kept for [`Linear::backward_traced`].
    pub fn forward_traced(&self, x: &[f32], rows: usize, act: Act) -> Result<LayerTrace> {
        let (ws, wl) = self.weight.as_tensor().storage_and_layout();
        let w = storage_f32(&ws, wl, "W")?;
        let bias = self.bias.as_ref().map(|b| b.as_tensor().storage_and_layout());
        let b = bias.as_ref().map(|(s, l)| storage_f32(s, l, "b")).transpose()?;
        if x.len() != rows * self.inputs() {
            candle_core::bail!("layer forward: {} values for {rows} rows of {}", x.len(), self.inputs());
        }
        let kept = Kept::with_weights(self.rounded_weight(w));
        let y = self.shape(rows, act).forward(x, w, b, &kept)?;
        Ok(LayerTrace { y, kept, rows, act })
    }

    /// The backward of the forward that gave `trace` on input `x`, from the gradient `g` of its output: the
    /// weights' (and bias') gradients go into `grads` (`None`: frozen weights, not computed), and the input's
    /// gradient is returned when `want_x`.
    pub fn backward_traced(&self, x: &[f32], trace: &LayerTrace, g: Vec<f32>, grads: Option<&mut Grads>, want_x: bool) -> Result<Option<Vec<f32>>> {
        let (ws, wl) = self.weight.as_tensor().storage_and_layout();
        let w = storage_f32(&ws, wl, "W")?;
        let train = grads.is_some();
        let out = self.shape(trace.rows, trace.act).backward(x, w, &trace.y, g, &trace.kept, train, want_x, train && self.bias.is_some())?;
        if let Some(grads) = grads {
            grads.add(&self.weight, out.w.expect("asked for"));
            if let (Some(b), Some(gb)) = (&self.bias, out.b) {
                grads.add(b, gb);
            }
        }
        Ok(out.x)
    }
}

/// What an MLP's forward kept: its input and each layer's trace.
pub struct MlpTrace {
    input: Vec<f32>,
    layers: Vec<LayerTrace>,
}

impl MlpTrace {
    pub fn output(&self) -> &[f32] {
        &self.layers.last().expect("at least one layer").y
    }
}

impl Mlp {
    /// The forward of `rows` rows of `x`, kept for [`Mlp::backward_traced`].
    pub fn forward_traced(&self, x: Vec<f32>, rows: usize) -> Result<MlpTrace> {
        let mut layers: Vec<LayerTrace> = Vec::with_capacity(self.layers.len());
        for (i, l) in self.layers.iter().enumerate() {
            let input = layers.last().map_or(x.as_slice(), |t| t.y.as_slice());
            let t = l.forward_traced(input, rows, self.act_of(i))?;
            layers.push(t);
        }
        Ok(MlpTrace { input: x, layers })
    }

    /// The backward from the gradient `g` of the output: every layer's parameter gradients into `grads`
    /// (`None`: frozen), and the input's gradient when `want_x`.
    pub fn backward_traced(&self, trace: &MlpTrace, mut g: Vec<f32>, mut grads: Option<&mut Grads>, want_x: bool) -> Result<Option<Vec<f32>>> {
        for (i, l) in self.layers.iter().enumerate().rev() {
            let input = if i == 0 { &trace.input } else { &trace.layers[i - 1].y };
            let gx = l.backward_traced(input, &trace.layers[i], g, grads.as_deref_mut(), i > 0 || want_x)?;
            match gx {
                Some(gx) if i > 0 => g = gx,
                gx => return Ok(gx),
            }
        }
        unreachable!("an MLP has at least one layer")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::nets::{OutputActivation, ParamInit};
    use crate::test_support::assert_matches_reference;
    use candle_core::{Device, Tensor, Var};
    use candle_nn::VarMap;
    use rand::{Rng, SeedableRng};

    fn random(rng: &mut impl Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// An MLP's traced backward against candle's autograd of the same forward: parameter gradients, the
    /// input's, and a frozen backward that computes no parameter gradient.
    #[test]
    fn traced_backward_matches_candle_autograd() {
        let precisions = crate::test_support::precisions_here();
        for p in precisions {
            for output in [OutputActivation::Identity, OutputActivation::Tanh, OutputActivation::Relu] {
                let map = VarMap::new();
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
                let mut init = ParamInit { map: &map, rng: &mut rng, device: &Device::Cpu, precision: p };
                let mlp = Mlp::new(&mut init, "m", &[70, 96, 80, 20], true, output).unwrap();
                let rows = 72;
                let x = random(&mut rng, rows * 70);
                let mix = random(&mut rng, rows * 20);
                let xt = Var::from_vec(x.clone(), (rows, 70), &Device::Cpu).unwrap();
                let mixt = Tensor::from_vec(mix.clone(), (rows, 20), &Device::Cpu).unwrap();
                let reference = (mlp.forward(xt.as_tensor()).unwrap() * &mixt).unwrap().sum_all().unwrap().backward().unwrap();
                let trace = mlp.forward_traced(x, rows).unwrap();
                let mut grads = Grads::new();
                let gx = mlp.backward_traced(&trace, mix.clone(), Some(&mut grads), true).unwrap().unwrap();
                // The same products on the same roundings: only summation order may differ.
                let close = |got: &[f32], want: &Tensor, what: &str| assert_matches_reference(got, want, 1e-4, 1e-3, &format!("{p} {output:?} {what}"));
                for (i, v) in mlp.vars().iter().enumerate() {
                    close(grads.get(v).unwrap(), reference.get(v.as_tensor()).unwrap(), &format!("parameter {i}"));
                }
                close(&gx, reference.get(xt.as_tensor()).unwrap(), "input");
                let frozen = mlp.backward_traced(&trace, mix, None, true).unwrap().unwrap();
                assert_eq!(frozen, gx, "a frozen backward gives the same input gradient");
            }
        }
    }
}
