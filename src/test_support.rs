//! Fixtures the unit tests of several modules share: tiny configs, a hand-written MLP forward pass, a
//! buffer of random transitions.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::agent::config::Config;
use crate::nn::nets::{Linear, Mlp, OutputActivation};
use crate::agent::replay_buffer::{ReplayBuffer, Transition};
use crate::envs::TaskId;

/// Hopper's config shrunk to tiny networks.
pub fn tiny_config(hidden: usize) -> Config {
    let mut c = Config::for_task(TaskId::Hopper);
    c.fql.hidden = hidden;
    c.fql.cvae_hidden = hidden;
    c.fql.candidates = 8;
    c.fql.target_candidates = 3;
    c.common.batch_size = 16;
    c
}

/// The shipped config retargeted to the PointReach task, FQL's networks `hidden` wide.
pub fn point_config(hidden: usize) -> Config {
    let mut c = Config::for_task(TaskId::Hopper);
    c.task = crate::envs::point::NAME.to_string();
    c.fql.hidden = hidden;
    c.fql.cvae_hidden = hidden;
    c
}

fn weights(l: &Linear) -> (Vec<Vec<f32>>, Option<Vec<f32>>) {
    (l.weight.as_tensor().to_vec2().unwrap(), l.bias.as_ref().map(|b| b.as_tensor().to_vec1().unwrap()))
}

/// A hand-written forward pass of an MLP in f64.
pub fn manual_mlp(x: &[f64], mlp: &Mlp) -> Vec<f64> {
    let mut h = x.to_vec();
    for (i, l) in mlp.layers.iter().enumerate() {
        let (w, b) = weights(l);
        let mut y = vec![0.0; l.outputs()];
        for (o, yo) in y.iter_mut().enumerate() {
            *yo = b.as_ref().map_or(0.0, |b| b[o] as f64) + h.iter().enumerate().map(|(k, hk)| hk * w[k][o] as f64).sum::<f64>();
        }
        if i + 1 < mlp.layers.len() || mlp.output == OutputActivation::Relu {
            y.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        h = y;
    }
    if mlp.output == OutputActivation::Tanh {
        h.iter_mut().for_each(|v| *v = v.tanh());
    }
    h
}

pub fn filled_buffer(obs: usize, act: usize, n: usize) -> ReplayBuffer {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut b = ReplayBuffer::new(obs, act, n);
    for _ in 0..n {
        b.push(&Transition {
            obs: (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect(),
            action: (0..act).map(|_| rng.random_range(-1.0..1.0)).collect(),
            reward: rng.random(),
            next_obs: (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect(),
            terminated: rng.random::<f32>() < 0.1,
            truncated: false,
        });
    }
    b
}

/// Asserts that `got` matches the gradient `want` (candle's autograd, the reference) to within `tolerance`
/// times the reference's largest magnitude (at least `floor`): the same products, summed in another order.
pub fn assert_matches_reference(got: &[f32], want: &candle_core::Tensor, tolerance: f32, floor: f32, what: &str) {
    let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(got.len(), want.len(), "{what}");
    let scale = want.iter().map(|v| v.abs()).fold(0.0f32, f32::max).max(floor);
    let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= tolerance * scale, "{what}: off by {worst} (scale {scale})");
}

/// The precisions products can run in here: f32, and bf16 where oneDNN has a bf16 product (told when it is not tested).
pub fn precisions_here() -> Vec<crate::nn::matmul::Precision> {
    use crate::nn::matmul::{resolve, Precision, PrecisionSetting};
    let mut precisions = vec![Precision::F32];
    match resolve(PrecisionSetting::Bf16) {
        Ok(r) => precisions.push(r.precision),
        Err(e) => println!("bf16 not tested on this machine: {e}"),
    }
    precisions
}
