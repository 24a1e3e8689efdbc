//! Inference outside candle's graph: a network's layers applied to blocks of rows that stay in cache, for
//! acting, the critic target's candidates and the background choice (no gradient is ever needed there).

use candle_core::{Layout, Result, Tensor};

use super::kernels::{layer_into, output_buffer, storage_f32, Act};
use super::matmul::{Operand, Precision, Product, Rounded};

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

/// Runs `x (rows×in)` through `layers` block by block, each block through every layer before the next, so
/// that no intermediate leaves the cache; blocks are spread over the thread pool. `out` receives
/// `rows × last.outputs`. Each block's arithmetic is the same whatever the thread count.
pub fn infer(x: &[f32], rows: usize, layers: &[LayerRef], out: &mut Vec<f32>, p: Precision) -> Result<()> {
    use rayon::prelude::*;
    let last = layers.last().expect("at least one layer");
    let (inputs, outputs) = (layers[0].inputs, last.outputs);
    out.clear();
    out.resize(rows * outputs, 0.0);
    let weights: Vec<Operand> = layers.iter().map(|l| Operand::with(l.w, l.rounded.as_deref())).collect();
    let run_block = |(k, dst): (usize, &mut [f32])| {
        let start = k * BLOCK;
        let n = dst.len() / outputs;
        infer_block(&x[start * inputs..(start + n) * inputs], n, layers, &weights, dst, p)
    };
    if super::matmul::threads() > 1 && rows > BLOCK {
        out.par_chunks_mut(BLOCK * outputs).enumerate().try_for_each(run_block)
    } else {
        out.chunks_mut(BLOCK * outputs).enumerate().try_for_each(run_block)
    }
}

fn infer_block(x: &[f32], n: usize, layers: &[LayerRef], weights: &[Operand], out: &mut [f32], p: Precision) -> Result<()> {
    let widest = layers.iter().map(|l| l.outputs).max().unwrap_or(0);
    let mut bufs = [output_buffer(n * widest), output_buffer(n * widest)];
    for (i, l) in layers.iter().enumerate() {
        let (left, right) = bufs.split_at_mut(1);
        let (read, write) = if i % 2 == 0 { (&right[0], &mut left[0]) } else { (&left[0], &mut right[0]) };
        let src: &[f32] = if i == 0 { x } else { &read[..n * l.inputs] };
        let xo = Operand::new(src, p.bf16_for(l.outputs, l.inputs));
        let product = Product { a: &xo, a_rs: l.inputs, a_cs: 1, b: &weights[i], b_rs: l.outputs, b_cs: 1 };
        layer_into(&mut write[..n * l.outputs], &product, 0, l.b, l.outputs, l.inputs, l.act)?;
    }
    let last = layers.len() - 1;
    out.copy_from_slice(&bufs[last % 2][..out.len()]);
    Ok(())
}
