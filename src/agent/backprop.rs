//! Gradients without candle's graph: a network's forward keeps what its backward needs ([`LayerTrace`],
//! [`MlpTrace`]), and the backward writes each parameter's gradient once into [`Grads`], which Adam reads.
//!
//! candle's backward adds every gradient into a fresh zero tensor (`zeros_like`, then `add`): two extra
//! passes over each activation's and each weight's gradient, and at these sizes those passes cost more than
//! the products did (a third of the cVAE update's time, measured). The learners' losses are simple enough to
//! differentiate by hand; the tests check every hand-written gradient against candle's autograd.

use std::collections::HashMap;

use candle_core::{Result, TensorId, Var};

use super::kernels::{storage_f32, Act, Kept, LayerShape};
use super::nets::{Linear, Mlp};

/// Each parameter's gradient, by parameter.
#[derive(Default)]
pub struct Grads(HashMap<TensorId, Vec<f32>>);

impl Grads {
    pub fn new() -> Grads {
        Grads::default()
    }

    /// Adds `g` to the parameter's gradient (the first one is taken as it is).
    pub fn add(&mut self, var: &Var, g: Vec<f32>) {
        self.add_by_id(var.as_tensor().id(), g);
    }

    /// Adds every gradient of `other`.
    pub fn merge(&mut self, other: Grads) {
        for (id, g) in other.0 {
            self.add_by_id(id, g);
        }
    }

    fn add_by_id(&mut self, id: TensorId, g: Vec<f32>) {
        match self.0.entry(id) {
            std::collections::hash_map::Entry::Occupied(mut e) => e.get_mut().iter_mut().zip(&g).for_each(|(s, v)| *s += v),
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert(g);
            }
        }
    }

    pub fn get(&self, var: &Var) -> Option<&[f32]> {
        self.0.get(&var.as_tensor().id()).map(Vec::as_slice)
    }
}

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

/// `scale · Σ_c mean((Q_c(x) - y)²)` over the critics, on `rows` rows of `x`: its value, each critic's mean
/// output, and every critic parameter's gradient.
pub fn regress(critics: &[&Mlp], x: &[f32], rows: usize, y: &[f32], scale: f32) -> Result<(f32, Vec<f32>, Grads)> {
    if y.len() != rows {
        candle_core::bail!("critic regression: {} targets for {rows} rows", y.len());
    }
    let per_row = 2.0 * scale / rows.max(1) as f32;
    // Each critic's forward and backward is independent of the others': they run side by side.
    let one = |critic: &&Mlp| -> Result<(f64, f32, Grads)> {
        let mut grads = Grads::new();
        let trace = critic.forward_traced(x.to_vec(), rows)?;
        let q = trace.output();
        let (mut squared, mut sum) = (0.0f64, 0.0f64);
        let d: Vec<f32> = q
            .iter()
            .zip(y)
            .map(|(&q, &y)| {
                squared += ((q - y) * (q - y)) as f64;
                sum += q as f64;
                per_row * (q - y)
            })
            .collect();
        critic.backward_traced(&trace, d, Some(&mut grads), false)?;
        Ok((squared / rows.max(1) as f64, (sum / rows.max(1) as f64) as f32, grads))
    };
    use rayon::prelude::*;
    let each: Vec<(f64, f32, Grads)> = if super::matmul::threads() > 1 {
        critics.par_iter().map(one).collect::<Result<_>>()?
    } else {
        critics.iter().map(one).collect::<Result<_>>()?
    };
    let mut grads = Grads::new();
    let (mut loss, mut means) = (0.0f32, Vec::with_capacity(critics.len()));
    for (squared, mean, g) in each {
        loss += scale * squared as f32;
        means.push(mean);
        grads.merge(g);
    }
    Ok((loss, means, grads))
}

/// BCQ's bounded actor: the sample `tilde` (one per state, `act_dim` wide) it refines and the scale `Φ`, so
/// that the action is `clip(ã + Φ·actor(input), -1, 1)` rather than `actor(input)` itself.
#[derive(Clone, Copy)]
pub struct Perturbation<'a> {
    pub tilde: &'a [f32],
    pub phi: f32,
}

/// The actor's step up the critic: `a = actor(input)` for `input`'s rows (one per state of `states`), or with
/// a [`Perturbation`] `a = clip(ã + Φ·actor(input), -1, 1)` (the gradient passing the clip only inside it),
/// then `-mean Q([s, a])` through the critic's frozen weights; its value and the actor's parameter gradients.
pub fn actor_ascent(actor: &Mlp, input: Vec<f32>, perturbation: Option<Perturbation>, critic: &Mlp, states: &[f32], obs_dim: usize, act_dim: usize) -> Result<(f32, Grads)> {
    let rows = states.len() / obs_dim.max(1);
    let trace = actor.forward_traced(input, rows)?;
    let out = trace.output();
    let (loss, d_out) = match perturbation {
        None => ascend(critic, states, obs_dim, out, act_dim)?,
        Some(Perturbation { tilde, phi }) => {
            let (loss, d_action) = ascend(critic, states, obs_dim, &perturb(tilde, out, phi), act_dim)?;
            let d_out = d_action.iter().zip(tilde.iter().zip(out)).map(|(&g, (&t, &o))| {
                let inside = (-1.0..=1.0).contains(&(t + phi * o));
                if inside { g * phi } else { 0.0 }
            }).collect();
            (loss, d_out)
        }
    };
    let mut grads = Grads::new();
    actor.backward_traced(&trace, d_out, Some(&mut grads), false)?;
    Ok((loss, grads))
}

/// BCQ's perturbation: `clip(ã + Φ·out, -1, 1)` for each row of the actor's outputs `out` and the samples
/// `tilde` it refines.
pub fn perturb(tilde: &[f32], out: &[f32], phi: f32) -> Vec<f32> {
    tilde.iter().zip(out).map(|(&t, &o)| (t + phi * o).clamp(-1.0, 1.0)).collect()
}

/// `-mean Q([s, a])` through the critic's frozen weights, for each state's one action: its value and its
/// gradient with respect to the actions.
pub fn ascend(critic: &Mlp, states: &[f32], obs_dim: usize, actions: &[f32], act_dim: usize) -> Result<(f32, Vec<f32>)> {
    let rows = actions.len() / act_dim;
    let x = super::nets::rows_with_state(states, obs_dim, 1, &[(actions, act_dim)]);
    let trace = critic.forward_traced(x, rows)?;
    let loss = -(trace.output().iter().map(|&q| q as f64).sum::<f64>() / rows.max(1) as f64) as f32;
    let dx = critic.backward_traced(&trace, vec![-1.0 / rows.max(1) as f32; rows], None, true)?.expect("asked for");
    let width = obs_dim + act_dim;
    Ok((loss, (0..rows).flat_map(|r| dx[r * width + obs_dim..(r + 1) * width].iter().copied()).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::matmul::Precision;
    use crate::agent::nets::{OutputActivation, ParamInit};
    use crate::test_support::assert_matches_reference;
    use candle_core::{Device, Tensor};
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

    /// The critics' regression and the actor's ascent against candle's autograd of the same losses.
    #[test]
    fn regression_and_ascent_match_candle_autograd() {
        let map = VarMap::new();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut init = ParamInit { map: &map, rng: &mut rng, device: &Device::Cpu, precision: Precision::F32 };
        let (obs, act, rows) = (4, 2, 12);
        let q1 = Mlp::new(&mut init, "q1", &[obs + act, 16, 16, 1], true, OutputActivation::Identity).unwrap();
        let q2 = Mlp::new(&mut init, "q2", &[obs + act, 16, 16, 1], true, OutputActivation::Identity).unwrap();
        let (s, a, y) = (random(&mut rng, rows * obs), random(&mut rng, rows * act), random(&mut rng, rows));
        let t = |v: &[f32], w: usize| Tensor::from_slice(v, (rows, w), &Device::Cpu).unwrap();
        let x = crate::agent::nets::rows_with_state(&s, obs, 1, &[(&a, act)]);
        let (loss, means, grads) = regress(&[&q1, &q2], &x, rows, &y, 0.5).unwrap();
        let (p1, p2) = (q1.forward(&t(&x, obs + act)).unwrap(), q2.forward(&t(&x, obs + act)).unwrap());
        let want = ((candle_nn::loss::mse(&p1, &t(&y, 1)).unwrap() + candle_nn::loss::mse(&p2, &t(&y, 1)).unwrap()).unwrap() * 0.5).unwrap();
        assert!((loss - want.to_scalar::<f32>().unwrap()).abs() < 1e-5);
        assert!((means[1] - p2.mean_all().unwrap().to_scalar::<f32>().unwrap()).abs() < 1e-6);
        let reference = want.backward().unwrap();
        for v in q1.vars().iter().chain(&q2.vars()) {
            let (got, want) = (grads.get(v).unwrap(), reference.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap());
            assert!(got.iter().zip(&want).all(|(g, w)| (g - w).abs() <= 1e-5), "{got:?} vs {want:?}");
        }
        let av = Var::from_vec(a.clone(), (rows, act), &Device::Cpu).unwrap();
        let (loss, d_a) = ascend(&q1, &s, obs, &a, act).unwrap();
        let want = q1.forward_frozen(&Tensor::cat(&[&t(&s, obs), av.as_tensor()], 1).unwrap()).unwrap().mean_all().unwrap().neg().unwrap();
        assert!((loss - want.to_scalar::<f32>().unwrap()).abs() < 1e-6);
        let want = want.backward().unwrap().get(av.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(d_a.iter().zip(&want).all(|(g, w)| (g - w).abs() <= 1e-6), "{d_a:?} vs {want:?}");
    }

    /// BCQ's perturbation actor, `clip(ã + Φ·μ(s, ã), -1, 1)`, against candle's autograd, with samples near
    /// the bounds so that some rows are clipped (no gradient) and some are not.
    #[test]
    fn perturbed_actor_ascent_matches_candle_autograd() {
        let map = VarMap::new();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let mut init = ParamInit { map: &map, rng: &mut rng, device: &Device::Cpu, precision: Precision::F32 };
        let (obs, act, rows, phi) = (4, 3, 16, 0.6f32);
        let q1 = Mlp::new(&mut init, "q1", &[obs + act, 16, 16, 1], true, OutputActivation::Identity).unwrap();
        let actor = Mlp::new(&mut init, "actor", &[obs + act, 16, 16, act], true, OutputActivation::Tanh).unwrap();
        let s = random(&mut rng, rows * obs);
        let tilde: Vec<f32> = random(&mut rng, rows * act).into_iter().map(|t| t.signum() * (0.6 + 0.4 * t.abs())).collect();
        let input = crate::agent::nets::rows_with_state(&s, obs, 1, &[(&tilde, act)]);
        let (loss, grads) = actor_ascent(&actor, input.clone(), Some(Perturbation { tilde: &tilde, phi }), &q1, &s, obs, act).unwrap();
        let t = |v: &[f32], w: usize| Tensor::from_slice(v, (rows, w), &Device::Cpu).unwrap();
        let out = actor.forward(&t(&input, obs + act)).unwrap();
        let pre = (t(&tilde, act) + (&out * phi as f64).unwrap()).unwrap();
        let clipped = pre.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().filter(|v| v.abs() > 1.0).count();
        assert!(clipped > 0 && clipped < rows * act, "{clipped} of {} clipped", rows * act);
        let a = pre.clamp(-1.0f32, 1.0f32).unwrap();
        let want = q1.forward_frozen(&Tensor::cat(&[&t(&s, obs), &a], 1).unwrap()).unwrap().mean_all().unwrap().neg().unwrap();
        assert!((loss - want.to_scalar::<f32>().unwrap()).abs() < 1e-6);
        let reference = want.backward().unwrap();
        for v in actor.vars() {
            assert_matches_reference(grads.get(&v).unwrap(), reference.get(v.as_tensor()).unwrap(), 1e-4, 1e-5, "perturbation actor");
        }
        assert!(q1.vars().iter().all(|v| grads.get(v).is_none()), "the critic is frozen");
    }
}
