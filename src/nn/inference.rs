//! Inference outside candle's graph: a network's layers applied to blocks of rows that stay in cache, for
//! acting, the critic target's candidates and the background choice (no gradient is ever needed there).
//! Those rows come many to a state (128 acting candidates, 16 target ones, D − 1 orthonormal counterparts),
//! so [`infer_per_state`] computes the first layer's state part once per state ([`PerState`]).

use candle_core::{Layout, Result, Tensor};

use super::kernels::{add_base_act, layer_into, short_inner_layer, storage_f32, Act, SHORT_INNER_MAX};
use super::matmul::{as_uninit, Operand, Precision, Product, Rounded};

/// A read-only view of one layer's weights, for inference without candle's graph.
pub struct LayerRef<'a> {
    pub w: &'a [f32],
    /// `w` rounded to bf16, when this layer's products run in bf16.
    pub rounded: Option<std::sync::Arc<Rounded>>,
    pub b: Option<&'a [f32]>,
    pub inputs: usize,
    pub outputs: usize,
    pub act: Act,
}

/// Holds the read locks of a set of parameter tensors for as long as their views are used.
pub struct Pinned<'t> {
    guards: Vec<(candle_core::StorageRef<'t>, &'t Layout)>,
}

impl<'t> Pinned<'t> {
    pub fn new(tensors: &'t [Tensor]) -> Pinned<'t> {
        Pinned { guards: tensors.iter().map(|t| t.storage_and_layout()).collect() }
    }

    pub fn slice(&self, i: usize) -> Result<&[f32]> {
        let (s, l) = &self.guards[i];
        storage_f32(s, l, "parameter")
    }
}

/// Rows per block of [`infer`]: a block's widest intermediate (256 × 512 f32, 512 KiB) stays in cache.
const BLOCK: usize = 256;

/// Rows made of a state and a rest, `k` consecutive rows per state: a critic's or actor's `[s, a]` over
/// several candidate actions, the decoder's `[s, z, s̄]` over several latent draws. The first layer's state
/// part `s·W_s + b` is then computed once per state instead of once per row (`x·W = s·W_s + rest·W_rest`).
pub struct PerState<'a> {
    pub states: &'a [f32],
    pub obs_dim: usize,
    pub k: usize,
    /// `rows × rest_dim`, row-major, rows `i·k..(i + 1)·k` belonging to state `i`.
    pub rest: &'a [f32],
    pub rest_dim: usize,
}

impl PerState<'_> {
    pub fn rows(&self) -> usize {
        self.states.len() / self.obs_dim.max(1) * self.k
    }
}

/// Runs `x (rows×in)` through `layers` block by block, each block through every layer before the next, so
/// that no intermediate leaves the cache; blocks are spread over the thread pool. `out` receives
/// `rows × last.outputs`. Each block's arithmetic is the same whatever the thread count.
pub fn infer(x: &[f32], rows: usize, layers: &[LayerRef], out: &mut Vec<f32>, p: Precision) -> Result<()> {
    let l = &layers[0];
    let w = Operand::with(l.w, l.rounded.as_deref());
    run_blocks(rows, layers, out, p, &|start, dst| {
        let n = dst.len() / l.outputs;
        whole_layer(dst, &x[start * l.inputs..(start + n) * l.inputs], l, &w, p)
    })
}

/// `y = act(x·W + b)` for the rows of `x`, `w` the layer `l`'s weights as an operand.
fn whole_layer(y: &mut [f32], x: &[f32], l: &LayerRef, w: &Operand, p: Precision) -> Result<()> {
    let xo = Operand::new(x, p.bf16_for(l.outputs, l.inputs));
    let product = Product { a: &xo, a_rs: l.inputs, a_cs: 1, b: w, b_rs: l.outputs, b_cs: 1 };
    layer_into(as_uninit(y), &product, 0, l.b, l.outputs, l.inputs, l.act)
}

/// [`infer`] over rows that share states ([`PerState`]): the same values as `infer` on the rows
/// `[s, rest]` up to the order of the first layer's sums.
pub fn infer_per_state(input: &PerState, layers: &[LayerRef], out: &mut Vec<f32>, p: Precision) -> Result<()> {
    let PerState { states, obs_dim, k, rest, rest_dim } = *input;
    let l = &layers[0];
    let rows = input.rows();
    if l.inputs != obs_dim + rest_dim || rest.len() != rows * rest_dim || states.len() % obs_dim.max(1) != 0 {
        candle_core::bail!("infer: {} state values of {obs_dim} and {} of {rest_dim} do not make rows of {}", states.len(), rest.len(), l.inputs);
    }
    let no_bias = if l.b.is_none() { vec![0.0f32; l.outputs] } else { Vec::new() };
    let bias = l.b.unwrap_or(&no_bias);
    run_blocks(rows, layers, out, p, &|start, dst| {
        let n = dst.len() / l.outputs;
        let (first, last) = (start / k, (start + n - 1) / k);
        // The state part once per state of the block, then each row's rest on top.
        let mut base = vec![0.0; (last - first + 1) * l.outputs];
        let block_states = &states[first * obs_dim..(last + 1) * obs_dim];
        partial_layer(&mut base, block_states, obs_dim, l, 0, bias, usize::MAX, 0, Act::Identity, p)?;
        partial_layer(dst, &rest[start * rest_dim..(start + n) * rest_dim], rest_dim, l, obs_dim, &base, k, start, l.act, p)
    })
}

/// `y = act(x·W[rows w0..w0 + inner] + base[g])` (`W` the layer `l`'s weights) for a block of rows starting at row `row0`, `g` the row of
/// `base` that `per_base` consecutive rows share.
#[allow(clippy::too_many_arguments)]
fn partial_layer(y: &mut [f32], x: &[f32], inner: usize, l: &LayerRef, w0: usize, base: &[f32], per_base: usize, row0: usize, act: Act, p: Precision) -> Result<()> {
    let (rows, outputs) = (y.len() / l.outputs, l.outputs);
    let bf16 = p.bf16_for(outputs, inner);
    if inner <= SHORT_INNER_MAX && !bf16 {
        short_inner_layer(y, x, inner, &l.w[w0 * outputs..(w0 + inner) * outputs], base, per_base, row0, act);
        return Ok(());
    }
    let (xo, w) = (Operand::new(x, bf16), Operand::with(l.w, l.rounded.as_deref()));
    Product { a: &xo, a_rs: inner, a_cs: 1, b: &w, b_rs: outputs, b_cs: 1 }.serial_with_rows_of_b(w0, y, false, rows, outputs, inner)?;
    add_base_act(y, base, outputs, per_base, row0, act);
    Ok(())
}

/// A block's first layer: `(start, dst)` fills `dst` with the first layer's outputs for the block's rows
/// from `start`.
type FirstLayer<'f> = dyn Fn(usize, &mut [f32]) -> Result<()> + Sync + 'f;

/// The blocks of [`infer`]: `first` fills the first layer's outputs, the other layers follow in cache.
fn run_blocks(rows: usize, layers: &[LayerRef], out: &mut Vec<f32>, p: Precision, first: &FirstLayer) -> Result<()> {
    use rayon::prelude::*;
    let outputs = layers.last().expect("at least one layer").outputs;
    out.clear();
    out.resize(rows * outputs, 0.0);
    let weights: Vec<Operand> = layers.iter().map(|l| Operand::with(l.w, l.rounded.as_deref())).collect();
    let run_block = |(k, dst): (usize, &mut [f32])| {
        let n = dst.len() / outputs;
        infer_block(k * BLOCK, n, layers, &weights, dst, p, first)
    };
    if super::matmul::threads() > 1 && rows > BLOCK {
        out.par_chunks_mut(BLOCK * outputs).enumerate().try_for_each(run_block)
    } else {
        out.chunks_mut(BLOCK * outputs).enumerate().try_for_each(run_block)
    }
}

#[allow(clippy::too_many_arguments)]
fn infer_block(start: usize, n: usize, layers: &[LayerRef], weights: &[Operand], out: &mut [f32], p: Precision, first: &FirstLayer) -> Result<()> {
    let widest = layers.iter().map(|l| l.outputs).max().unwrap_or(0);
    // The thread's two scratch buffers, kept between calls: allocating (and zeroing) them per block cost
    // about a tenth of the critic target's time. A nested call (none today) would get fresh ones.
    thread_local! {
        static SCRATCH: std::cell::RefCell<[Vec<f32>; 2]> = const { std::cell::RefCell::new([Vec::new(), Vec::new()]) };
    }
    SCRATCH.with(|scratch| match scratch.try_borrow_mut() {
        Ok(mut bufs) => infer_block_in(&mut bufs, start, n, widest, layers, weights, out, p, first),
        Err(_) => infer_block_in(&mut [Vec::new(), Vec::new()], start, n, widest, layers, weights, out, p, first),
    })
}

#[allow(clippy::too_many_arguments)]
fn infer_block_in(bufs: &mut [Vec<f32>; 2], start: usize, n: usize, widest: usize, layers: &[LayerRef], weights: &[Operand], out: &mut [f32], p: Precision, first: &FirstLayer) -> Result<()> {
    for b in bufs.iter_mut() {
        if b.len() < n * widest {
            b.resize(n * widest, 0.0);
        }
    }
    first(start, &mut bufs[0][..n * layers[0].outputs])?;
    for (i, l) in layers.iter().enumerate().skip(1) {
        let (left, right) = bufs.split_at_mut(1);
        let (read, write) = if i % 2 == 0 { (&right[0], &mut left[0]) } else { (&left[0], &mut right[0]) };
        whole_layer(&mut write[..n * l.outputs], &read[..n * l.inputs], l, &weights[i], p)?;
    }
    let last = layers.len() - 1;
    out.copy_from_slice(&bufs[last % 2][..out.len()]);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::nets::{rows_with_state, Mlp, OutputActivation, ParamInit};
    use candle_core::Device;
    use candle_nn::VarMap;
    use rand::{Rng, SeedableRng};

    /// Rows sharing states give what the same rows written out in full give: short rests (one pass) and
    /// long ones (a product), a state part short or long, with and without bias, `k` that splits a state
    /// across two blocks, in f32 and (where oneDNN has a bf16 product) bf16.
    #[test]
    fn rows_sharing_states_give_the_full_rows_values() {
        let precisions = crate::test_support::precisions_here();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for p in precisions {
            for (obs, rest_dim, bias, k, states) in [(5, 3, true, 3, 100), (11, 12, false, 16, 20), (70, 68, true, 7, 40), (40, 2, false, 128, 1)] {
                let map = VarMap::new();
                let mut init = ParamInit { map: &map, rng: &mut rng, device: &Device::Cpu, precision: p };
                let mlp = Mlp::new(&mut init, "m", &[obs + rest_dim, 96, 80, 3], bias, OutputActivation::Tanh).unwrap();
                let s: Vec<f32> = (0..states * obs).map(|_| rng.random_range(-1.0..1.0)).collect();
                let rest: Vec<f32> = (0..states * k * rest_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
                let mut full = Vec::new();
                mlp.infer(&rows_with_state(&s, obs, k, &[(&rest, rest_dim)]), states * k, &mut full).unwrap();
                let mut shared = Vec::new();
                mlp.infer_per_state(&PerState { states: &s, obs_dim: obs, k, rest: &rest, rest_dim }, &mut shared).unwrap();
                // Only the first layer's sums run in another order; in bf16 that may move a later rounding.
                let tolerance = if p == Precision::F32 { 1e-5 } else { 2e-2 };
                assert_eq!(full.len(), shared.len());
                let worst = full.iter().zip(&shared).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                assert!(worst <= tolerance, "{p}: obs {obs}, rest {rest_dim}, k {k}: largest difference {worst}");
            }
        }
    }

    #[test]
    fn rows_that_do_not_fit_the_first_layer_are_refused() {
        let map = VarMap::new();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut init = ParamInit { map: &map, rng: &mut rng, device: &Device::Cpu, precision: Precision::F32 };
        let mlp = Mlp::new(&mut init, "m", &[5, 8, 1], true, OutputActivation::Identity).unwrap();
        let mut out = Vec::new();
        let e = mlp.infer_per_state(&PerState { states: &[0.0; 6], obs_dim: 3, k: 2, rest: &[0.0; 7], rest_dim: 2 }, &mut out).unwrap_err();
        assert!(e.to_string().contains("do not make rows"), "{e}");
    }
}
