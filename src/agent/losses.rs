//! The losses the learners share, each with its hand-written backward beside it (docs/algorithm.md §5): the
//! twin critics' regression onto a target (FQL, TD3, DDPG and SAC), and the actor's ascent of the critic,
//! plain (TD3, DDPG) or through BCQ's bounded perturbation (FQL). Each backward runs from the loss to the
//! networks' outputs and hands on to the networks' own ([`crate::nn::backprop`]); the tests rebuild each
//! loss with candle's ops and compare every gradient.

use candle_core::Result;

use crate::nn::grads::Grads;
use crate::nn::nets::Mlp;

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
    let each: Vec<(f64, f32, Grads)> = if crate::nn::matmul::threads() > 1 {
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
    let x = crate::nn::nets::rows_with_state(states, obs_dim, 1, &[(actions, act_dim)]);
    let trace = critic.forward_traced(x, rows)?;
    let loss = -(trace.output().iter().map(|&q| q as f64).sum::<f64>() / rows.max(1) as f64) as f32;
    let dx = critic.backward_traced(&trace, vec![-1.0 / rows.max(1) as f32; rows], None, true)?.expect("asked for");
    let width = obs_dim + act_dim;
    Ok((loss, (0..rows).flat_map(|r| dx[r * width + obs_dim..(r + 1) * width].iter().copied()).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::matmul::Precision;
    use crate::nn::nets::{OutputActivation, ParamInit};
    use crate::test_support::assert_matches_reference;
    use candle_core::{Device, Tensor, Var};
    use candle_nn::VarMap;
    use rand::{Rng, SeedableRng};

    fn random(rng: &mut impl Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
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
        let x = crate::nn::nets::rows_with_state(&s, obs, 1, &[(&a, act)]);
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
        let input = crate::nn::nets::rows_with_state(&s, obs, 1, &[(&tilde, act)]);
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
