//! Fused CPU kernels behind the networks, as candle custom ops.
//!
//! candle builds `act(x·W + b)` from three ops, and its backward turns each into several passes that allocate
//! (ReLU's alone is `zeros_like`, `ge`, `to_dtype`, `mul`). At these sizes those passes cost more than the
//! matrix multiplies. [`linear`] is one op: gemm accumulates into the broadcast bias, the activation is
//! applied in place, and the backward is one fused pass over the gradient and two gemms, skipping the input's
//! gradient when nothing needs it. Adam and the soft target update are single in-place loops.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, InplaceOp2, Layout, Result, Shape, Tensor};
use gemm::Parallelism;

/// The activation fused into a linear layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    Identity,
    Relu,
    Tanh,
}

/// A contiguous f32 view of a CPU storage.
fn f32s<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("{what}: f32 expected") };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: contiguous layout expected"),
    }
}

/// Multiply-adds below which a product stays on one thread: waking a second costs more than it saves.
const PARALLEL_WORK: usize = 48 << 20;

/// `dst (m×n) = [dst +] a (m×k, row stride a_rs, column stride a_cs) · b (k×n, strides b_rs, b_cs)`.
///
/// With several threads the product is split into independent blocks of rows (or of columns, when there are
/// few rows), each a serial gemm: gemm's own threading divides these small products too finely to pay, and
/// blocks keep every element's arithmetic identical to the serial product.
#[allow(clippy::too_many_arguments)]
fn gemm_into(dst: &mut [f32], accumulate: bool, m: usize, n: usize, k: usize, a: &[f32], a_rs: usize, a_cs: usize, b: &[f32], b_rs: usize, b_cs: usize) {
    debug_assert!(dst.len() >= m * n);
    let threads = candle_core::utils::get_num_threads().max(1);
    const MIN_SPLIT: usize = 64;
    if threads == 1 || m * n * k < PARALLEL_WORK || (m < 2 * MIN_SPLIT && n < 2 * MIN_SPLIT) {
        return gemm_into_serial(dst, accumulate, m, n, k, a, a_rs, a_cs, b, b_rs, b_cs);
    }
    /// Raw pointers to the parts of `dst`, `a`, `b` one block reads and writes.
    #[derive(Clone, Copy)]
    struct Block(*mut f32, *const f32, *const f32, usize, usize);
    // SAFETY: blocks write disjoint parts of `dst` and only read `a` and `b`.
    unsafe impl Send for Block {}
    unsafe impl Sync for Block {}
    let by_rows = m >= 2 * MIN_SPLIT;
    let len = if by_rows { m } else { n };
    let chunk = len.div_ceil(threads);
    let blocks: Vec<Block> = (0..len)
        .step_by(chunk)
        .map(|start| {
            let size = chunk.min(len - start);
            // SAFETY: offsets stay inside the slices: `start < m` (rows) or `start < n` (columns).
            unsafe {
                if by_rows {
                    Block(dst.as_mut_ptr().add(start * n), a.as_ptr().add(start * a_rs), b.as_ptr(), size, n)
                } else {
                    Block(dst.as_mut_ptr().add(start), a.as_ptr(), b.as_ptr().add(start * b_cs), m, size)
                }
            }
        })
        .collect();
    use rayon::prelude::*;
    blocks.par_iter().for_each(|&Block(d, pa, pb, bm, bn)| {
        // SAFETY: as in `gemm_into_serial`; the block's extents lie inside the caller's slices.
        unsafe { gemm_raw(d, n, accumulate, bm, bn, k, pa, a_rs, a_cs, pb, b_rs, b_cs) }
    });
}

/// One serial gemm on raw pointers; `dst_rs` is the destination's row stride.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_raw(dst: *mut f32, dst_rs: usize, accumulate: bool, m: usize, n: usize, k: usize, a: *const f32, a_rs: usize, a_cs: usize, b: *const f32, b_rs: usize, b_cs: usize) {
    gemm::gemm(
        m, n, k,
        dst, 1, dst_rs as isize, accumulate,
        a, a_cs as isize, a_rs as isize,
        b, b_cs as isize, b_rs as isize,
        1.0, 1.0, false, false, false, Parallelism::None,
    )
}

/// A buffer gemm will overwrite whole: zeroing it first would be a wasted pass over memory.
fn output_buffer(len: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(len);
    // SAFETY: f32 has no invalid bit patterns, and every caller writes all `len` values (gemm with
    // `accumulate = false`, or a fill) before any is read.
    unsafe { v.set_len(len) };
    v
}

/// `y = act(x·W + b)` for row-major `x (rows×in)`, `W (in×out)`, `b (out)`; with several threads, blocks of
/// rows go to different threads whole (bias, product and activation), so no step waits on a serial pass.
fn forward(x: &[f32], w: &[f32], b: Option<&[f32]>, rows: usize, inputs: usize, outputs: usize, act: Act) -> Vec<f32> {
    let mut y = output_buffer(rows * outputs);
    let threads = candle_core::utils::get_num_threads().max(1);
    let block_rows = if threads > 1 && rows * inputs * outputs >= PARALLEL_WORK { rows.div_ceil(threads) } else { rows.max(1) };
    let run = |(k, yb): (usize, &mut [f32])| {
        let start = k * block_rows;
        let n = yb.len() / outputs.max(1);
        if let Some(b) = b {
            for row in yb.chunks_exact_mut(outputs) {
                row.copy_from_slice(b);
            }
        }
        gemm_into_serial(yb, b.is_some(), n, outputs, inputs, &x[start * inputs..(start + n) * inputs], inputs, 1, w, outputs, 1);
        activate(yb, act);
    };
    if outputs == 0 || rows == 0 {
        return y;
    }
    if block_rows < rows {
        use rayon::prelude::*;
        y.par_chunks_mut(block_rows * outputs).enumerate().for_each(run);
    } else {
        run((0, &mut y));
    }
    y
}

fn activate(y: &mut [f32], act: Act) {
    match act {
        Act::Identity => {}
        Act::Relu => y.iter_mut().for_each(|v| *v = v.max(0.0)),
        Act::Tanh => y.iter_mut().for_each(|v| *v = v.tanh()),
    }
}

/// The gradients of one fused layer, from its output `y` and the gradient `g` reaching it.
fn backward(
    x: &Tensor, w: &Tensor, has_bias: bool, y: &Tensor, g: &Tensor, act: Act,
) -> Result<(Option<Tensor>, Tensor, Option<Tensor>)> {
    let (rows, inputs) = x.dims2()?;
    let outputs = w.dims2()?.1;
    let x = x.contiguous()?;
    let (w, y, g) = (w.contiguous()?, y.contiguous()?, g.contiguous()?);
    let (xs, xl) = x.storage_and_layout();
    let (ws, wl) = w.storage_and_layout();
    let (ys, yl) = y.storage_and_layout();
    let (gs, gl) = g.storage_and_layout();
    let (xv, wv) = (storage_f32(&xs, xl, "x")?, storage_f32(&ws, wl, "W")?);
    let (yv, gv) = (storage_f32(&ys, yl, "y")?, storage_f32(&gs, gl, "grad")?);
    // The gradient at the pre-activation, in one pass.
    let gz: Vec<f32> = match act {
        Act::Identity => gv.to_vec(),
        Act::Relu => gv.iter().zip(yv).map(|(&g, &y)| if y > 0.0 { g } else { 0.0 }).collect(),
        Act::Tanh => gv.iter().zip(yv).map(|(&g, &y)| g * (1.0 - y * y)).collect(),
    };
    let dev = x.device();
    let mut gw = output_buffer(inputs * outputs);
    if rows == 0 {
        gw.fill(0.0);
    }
    gemm_into(&mut gw, false, inputs, outputs, rows, xv, 1, inputs, &gz, outputs, 1);
    let gw = Tensor::from_vec(gw, (inputs, outputs), dev)?;
    let gx = if x.track_op() {
        let mut gx = output_buffer(rows * inputs);
        if outputs == 0 {
            gx.fill(0.0);
        }
        gemm_into(&mut gx, false, rows, inputs, outputs, &gz, outputs, 1, wv, 1, outputs);
        Some(Tensor::from_vec(gx, (rows, inputs), dev)?)
    } else {
        None
    };
    let gb = if has_bias {
        let mut gb = vec![0.0f32; outputs];
        for row in gz.chunks_exact(outputs) {
            gb.iter_mut().zip(row).for_each(|(s, v)| *s += v);
        }
        Some(Tensor::from_vec(gb, outputs, dev)?)
    } else {
        None
    };
    Ok((gx, gw, gb))
}

fn storage_f32<'a>(s: &'a candle_core::Storage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match s {
        candle_core::Storage::Cpu(c) => f32s(c, l, what),
        _ => candle_core::bail!("{what}: CPU storage expected"),
    }
}

struct LinearBias(Act);
struct LinearNoBias(Act);

fn dims(l: &Layout, what: &str) -> Result<(usize, usize)> {
    l.shape().dims2().map_err(|e| candle_core::Error::Msg(format!("{what}: {e}")))
}

impl CustomOp3 for LinearBias {
    fn name(&self) -> &'static str {
        "fused-linear"
    }

    fn cpu_fwd(&self, x: &CpuStorage, xl: &Layout, w: &CpuStorage, wl: &Layout, b: &CpuStorage, bl: &Layout) -> Result<(CpuStorage, Shape)> {
        let ((rows, inputs), (win, outputs)) = (dims(xl, "x")?, dims(wl, "W")?);
        if win != inputs || bl.shape().elem_count() != outputs {
            candle_core::bail!("fused-linear: x {:?}, W {:?}, b {:?} do not fit", xl.dims(), wl.dims(), bl.dims());
        }
        let y = forward(f32s(x, xl, "x")?, f32s(w, wl, "W")?, Some(f32s(b, bl, "b")?), rows, inputs, outputs, self.0);
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, y: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, gb) = backward(x, w, true, y, g, self.0)?;
        Ok((gx, Some(gw), gb))
    }
}

impl CustomOp2 for LinearNoBias {
    fn name(&self) -> &'static str {
        "fused-linear-nobias"
    }

    fn cpu_fwd(&self, x: &CpuStorage, xl: &Layout, w: &CpuStorage, wl: &Layout) -> Result<(CpuStorage, Shape)> {
        let ((rows, inputs), (win, outputs)) = (dims(xl, "x")?, dims(wl, "W")?);
        if win != inputs {
            candle_core::bail!("fused-linear: x {:?} and W {:?} do not fit", xl.dims(), wl.dims());
        }
        let y = forward(f32s(x, xl, "x")?, f32s(w, wl, "W")?, None, rows, inputs, outputs, self.0);
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, y: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, _) = backward(x, w, false, y, g, self.0)?;
        Ok((gx, Some(gw)))
    }
}

/// `act(x·W + b)` as one op, with `W` stored `(in, out)`.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Act) -> Result<Tensor> {
    let x = x.contiguous()?;
    match b {
        Some(b) => x.apply_op3(w, b, LinearBias(act)),
        None => x.apply_op2(w, LinearNoBias(act)),
    }
}

/// One Adam step on a parameter in place, with its moments held outside candle.
pub struct AdamUpdate<'a> {
    pub m: std::cell::RefCell<&'a mut [f32]>,
    pub v: std::cell::RefCell<&'a mut [f32]>,
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// `1 - beta1^t` and `sqrt(1 - beta2^t)`.
    pub bias_correction1: f32,
    pub bias_correction2_sqrt: f32,
}

fn f32s_mut<'a>(s: &'a mut CpuStorage, l: &Layout, what: &str) -> Result<&'a mut [f32]> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("{what}: f32 expected") };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&mut v[a..b]),
        None => candle_core::bail!("{what}: contiguous layout expected"),
    }
}

impl InplaceOp2 for AdamUpdate<'_> {
    fn name(&self) -> &'static str {
        "adam"
    }

    fn cpu_fwd(&self, p: &mut CpuStorage, pl: &Layout, g: &CpuStorage, gl: &Layout) -> Result<()> {
        let p = f32s_mut(p, pl, "param")?;
        let g = f32s(g, gl, "grad")?;
        let (mut m, mut v) = (self.m.borrow_mut(), self.v.borrow_mut());
        if g.len() != p.len() || m.len() != p.len() || v.len() != p.len() {
            candle_core::bail!("adam: parameter, gradient and moments differ in size");
        }
        let step = self.lr / self.bias_correction1;
        let (b1, b2, c2, eps) = (self.beta1, self.beta2, self.bias_correction2_sqrt, self.eps);
        for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step * *m / (v.sqrt() / c2 + eps);
        }
        Ok(())
    }
}

/// `target ← τ·source + (1 - τ)·target`, in place.
pub struct SoftUpdate(pub f32);

impl InplaceOp2 for SoftUpdate {
    fn name(&self) -> &'static str {
        "soft-update"
    }

    fn cpu_fwd(&self, t: &mut CpuStorage, tl: &Layout, s: &CpuStorage, sl: &Layout) -> Result<()> {
        let t = f32s_mut(t, tl, "target")?;
        let s = f32s(s, sl, "source")?;
        if t.len() != s.len() {
            candle_core::bail!("soft-update: sizes differ");
        }
        let tau = self.0;
        t.iter_mut().zip(s).for_each(|(t, s)| *t = tau * s + (1.0 - tau) * *t);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    fn rand_var(rng: &mut impl Rng, shape: (usize, usize)) -> Var {
        let v: Vec<f32> = (0..shape.0 * shape.1).map(|_| rng.random_range(-1.0..1.0)).collect();
        Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
    }

    /// The fused layer against candle's own ops, values and gradients, for every activation, with and
    /// without bias, with and without an input that needs a gradient.
    #[test]
    fn fused_linear_matches_candle_ops() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        for act in [Act::Identity, Act::Relu, Act::Tanh] {
            for with_bias in [false, true] {
                for x_var in [false, true] {
                    let x = rand_var(&mut rng, (37, 13));
                    let w = rand_var(&mut rng, (13, 21));
                    let b = rand_var(&mut rng, (1, 21));
                    let bt = b.as_tensor().flatten_all().unwrap();
                    let bv = Var::from_tensor(&bt).unwrap();
                    let xin = if x_var { x.as_tensor().clone() } else { x.as_tensor().detach() };
                    let weight = rand_var(&mut rng, (37, 21)).as_tensor().detach();
                    let ours = linear(&xin, w.as_tensor(), with_bias.then(|| bv.as_tensor()), act).unwrap();
                    let mut reference = xin.matmul(w.as_tensor()).unwrap();
                    if with_bias {
                        reference = reference.broadcast_add(bv.as_tensor()).unwrap();
                    }
                    reference = match act {
                        Act::Identity => reference,
                        Act::Relu => reference.relu().unwrap(),
                        Act::Tanh => reference.tanh().unwrap(),
                    };
                    assert!(max_diff(&ours, &reference) < 1e-5, "{act:?} forward");
                    let g1 = (ours * &weight).unwrap().sum_all().unwrap().backward().unwrap();
                    let g2 = (reference * &weight).unwrap().sum_all().unwrap().backward().unwrap();
                    assert!(max_diff(g1.get(w.as_tensor()).unwrap(), g2.get(w.as_tensor()).unwrap()) < 1e-4, "{act:?} dW");
                    if with_bias {
                        assert!(max_diff(g1.get(bv.as_tensor()).unwrap(), g2.get(bv.as_tensor()).unwrap()) < 1e-4, "{act:?} db");
                    }
                    if x_var {
                        assert!(max_diff(g1.get(x.as_tensor()).unwrap(), g2.get(x.as_tensor()).unwrap()) < 1e-4, "{act:?} dx");
                    } else {
                        assert!(g1.get(x.as_tensor()).is_none());
                    }
                }
            }
        }
    }
}

/// A read-only view of one layer's weights, for inference without candle's graph.
pub struct LayerRef<'a> {
    pub w: &'a [f32],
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
pub fn infer(x: &[f32], rows: usize, layers: &[LayerRef], out: &mut Vec<f32>) {
    use rayon::prelude::*;
    let last = layers.last().expect("at least one layer");
    let (inputs, outputs) = (layers[0].inputs, last.outputs);
    out.clear();
    out.resize(rows * outputs, 0.0);
    let run_block = |(k, dst): (usize, &mut [f32])| {
        let start = k * BLOCK;
        let n = dst.len() / outputs;
        infer_block(&x[start * inputs..(start + n) * inputs], n, layers, dst);
    };
    if candle_core::utils::get_num_threads() > 1 && rows > BLOCK {
        out.par_chunks_mut(BLOCK * outputs).enumerate().for_each(run_block);
    } else {
        out.chunks_mut(BLOCK * outputs).enumerate().for_each(run_block);
    }
}

fn infer_block(x: &[f32], n: usize, layers: &[LayerRef], out: &mut [f32]) {
    let widest = layers.iter().map(|l| l.outputs).max().unwrap_or(0);
    let mut bufs = [output_buffer(n * widest), output_buffer(n * widest)];
    for (i, l) in layers.iter().enumerate() {
        let (left, right) = bufs.split_at_mut(1);
        let (read, write) = if i % 2 == 0 { (&right[0], &mut left[0]) } else { (&left[0], &mut right[0]) };
        let src: &[f32] = if i == 0 { x } else { &read[..n * l.inputs] };
        let y = &mut write[..n * l.outputs];
        if let Some(bias) = l.b {
            for row in y.chunks_exact_mut(l.outputs) {
                row.copy_from_slice(bias);
            }
        }
        gemm_into_serial(y, l.b.is_some(), n, l.outputs, l.inputs, src, l.inputs, 1, l.w, l.outputs, 1);
        activate(y, l.act);
    }
    let last = layers.len() - 1;
    out.copy_from_slice(&bufs[last % 2][..out.len()]);
}

/// [`gemm_into`] on the calling thread.
#[allow(clippy::too_many_arguments)]
fn gemm_into_serial(dst: &mut [f32], accumulate: bool, m: usize, n: usize, k: usize, a: &[f32], a_rs: usize, a_cs: usize, b: &[f32], b_rs: usize, b_cs: usize) {
    debug_assert!(dst.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    // SAFETY: every pointer is valid for the extents given by its slice, which the callers size exactly.
    unsafe { gemm_raw(dst.as_mut_ptr(), n, accumulate, m, n, k, a.as_ptr(), a_rs, a_cs, b.as_ptr(), b_rs, b_cs) }
}
