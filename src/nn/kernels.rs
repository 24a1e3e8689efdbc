//! The training-side kernels, as candle custom ops: the fused layer with its backward, Adam and the soft
//! target update. (Inference outside candle's graph is in `inference.rs`; every matrix product, in either
//! precision, in `matmul.rs`.)
//!
//! candle builds `act(x·W + b)` from three ops, and its backward turns each into several passes that allocate
//! (ReLU's alone is `zeros_like`, `ge`, `to_dtype`, `mul`). At these sizes those passes cost more than the
//! matrix multiplies. [`linear`] is one op: the product accumulates into the broadcast bias, the activation
//! is applied in place, and the backward is one fused pass over the gradient and two products, skipping the
//! input's gradient when nothing needs it. Adam and the soft target update are single in-place loops.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, InplaceOp1, InplaceOp2, Layout, Result, Shape, Tensor};

use std::mem::MaybeUninit;
use std::sync::OnceLock;

use super::matmul::{Operand, Precision, Product, Rounded, PARALLEL_WORK};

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

/// `len` values written by `fill`, which gets them uninitialised and must write every one (products that
/// do not accumulate, or whole passes): zeroing them first cost 5–9 % of an FQL step (docs/benchmarks.md).
fn written(len: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>]) -> Result<()>) -> Result<Vec<f32>> {
    let mut v = Vec::with_capacity(len);
    fill(&mut v.spare_capacity_mut()[..len])?;
    // SAFETY: `fill` wrote all `len` values (its contract, kept by every caller in this file).
    unsafe { v.set_len(len) };
    Ok(v)
}

/// `y = act(x·W + b)` for row-major `x (rows×in)`, `W (in×out)`, `b (out)`; with several threads, blocks of
/// rows go to different threads whole (bias, product and activation), so no step waits on a serial pass.
#[allow(clippy::too_many_arguments)]
fn forward(x: &[f32], w: &[f32], b: Option<&[f32]>, rows: usize, inputs: usize, outputs: usize, act: Act, p: Precision, kept: &Kept) -> Result<Vec<f32>> {
    if outputs == 0 || rows == 0 {
        return Ok(Vec::new());
    }
    let threads = super::matmul::threads().max(1);
    let block_rows = if threads > 1 && rows * inputs * outputs >= PARALLEL_WORK { rows.div_ceil(threads) } else { rows.max(1) };
    let bf16 = p.bf16_for(outputs, inputs);
    let (xo, wo) = (kept.x(x, bf16), kept.w(w, bf16));
    let product = Product { a: &xo, a_rs: inputs, a_cs: 1, b: &wo, b_rs: outputs, b_cs: 1 };
    let run = |(k, yb): (usize, &mut [MaybeUninit<f32>])| -> Result<()> {
        layer_into(yb, &product, k * block_rows, b, outputs, inputs, act)
    };
    written(rows * outputs, |y| {
        if block_rows < rows {
            use rayon::prelude::*;
            y.par_chunks_mut(block_rows * outputs).enumerate().try_for_each(run)
        } else {
            run((0, y))
        }
    })
}

/// One layer on the calling thread: `y = act(a[rows a0..] · W + b)`, the bias and the activation applied in one
/// pass after the product (the training forward and inference both run their layers through here).
#[allow(clippy::too_many_arguments)]
pub(super) fn layer_into(y: &mut [MaybeUninit<f32>], product: &Product, a0: usize, bias: Option<&[f32]>, outputs: usize, inputs: usize, act: Act) -> Result<()> {
    let n = y.len() / outputs;
    let y = product.serial_from_into(a0, y, n, outputs, inputs)?;
    bias_act(y, bias, outputs, act);
    Ok(())
}

/// Defines a function whose body is compiled twice, for AVX-512 and for baseline x86-64 (what the crate is
/// built for), and runs the first where the CPU has it: plain loops then vectorise 16 wide. The arithmetic is
/// the same either way: no multiply-add is fused and every operation is IEEE in every width.
macro_rules! wide_fn {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),*) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx512($($arg: $ty),*) $(-> $ret)? {
                    body($($arg),*)
                }
                if super::matmul::avx512_here(false) {
                    // SAFETY: the CPU has the feature the function is compiled for.
                    return unsafe { avx512($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}

wide_fn! {
    /// `y ← act(y + b)` row by row.
    fn bias_act(y: &mut [f32], bias: Option<&[f32]>, outputs: usize, act: Act) {
        // One pass over `y` for bias and activation together: the bias is a base every row shares.
        match (bias, act) {
            (Some(bias), act) => add_base_act(y, bias, outputs, usize::MAX, 0, act),
            (None, Act::Identity) => {}
            (None, Act::Relu) => y.iter_mut().for_each(|v| *v = relu(*v)),
            (None, Act::Tanh) => y.iter_mut().for_each(|v| *v = v.tanh()),
        }
    }
}

/// Inner dimensions up to which [`short_inner_layer`] runs a layer instead of a product and a pass: gemm's
/// kernels are built for long inner loops (8 GFLOP/s at k = 3), while here each block of outputs stays in
/// registers over the whole sum and is written once, activated. From k ≈ 12 gemm's fused multiply-adds win
/// (measured side by side on the critic's and decoder's per-state rests, Intel Xeon with AMX).
pub const SHORT_INNER_MAX: usize = 8;

#[inline(always)]
fn relu(v: f32) -> f32 {
    if v > 0.0 {
        v
    } else {
        0.0
    }
}

/// The row of `base` that row `i` of a block starting at row `row0` adds: `per_base` consecutive rows share
/// one (the rows of one state), counted from the block's first.
#[inline(always)]
fn base_row(i: usize, row0: usize, per_base: usize) -> usize {
    (row0 + i) / per_base - row0 / per_base
}

wide_fn! {
    /// A layer with a short inner dimension in one pass: row `i` of `y` becomes
    /// `act(base[g] + Σ_p x[i][p]·w[p])` (`x` rows of `inner`, `w` rows of `outputs`), with `g` from
    /// [`base_row`], the sum taken in order of `p` from `base`. `base` holds a bias (`per_base` covering every
    /// row) or the part of the layer computed once per state.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn short_inner_layer(y: &mut [f32], x: &[f32], inner: usize, w: &[f32], base: &[f32], per_base: usize, row0: usize, act: Act) {
        // The activation chosen outside the loops, so that each loop is compiled for one.
        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        fn rows(y: &mut [f32], x: &[f32], inner: usize, w: &[f32], base: &[f32], per_base: usize, row0: usize, f: impl Fn(f32) -> f32) {
            const L: usize = 64;
            let outputs = w.len() / inner.max(1);
            for (i, yr) in y.chunks_exact_mut(outputs).enumerate() {
                let g = base_row(i, row0, per_base);
                let br = &base[g * outputs..(g + 1) * outputs];
                let xr = &x[i * inner..(i + 1) * inner];
                for (c, (yc, bc)) in yr.chunks_mut(L).zip(br.chunks(L)).enumerate() {
                    let j0 = c * L;
                    if let (Ok(yc), Ok(bc)) = (<&mut [f32; L]>::try_from(&mut *yc), <&[f32; L]>::try_from(bc)) {
                        // A whole chunk: the accumulators stay in registers across the inner loop.
                        let mut acc = *bc;
                        for (p, &xv) in xr.iter().enumerate() {
                            let wr: &[f32; L] = w[p * outputs + j0..p * outputs + j0 + L].try_into().expect("chunk");
                            for l in 0..L {
                                acc[l] += xv * wr[l];
                            }
                        }
                        for l in 0..L {
                            yc[l] = f(acc[l]);
                        }
                    } else {
                        let len = yc.len();
                        let mut acc = [0f32; L];
                        acc[..len].copy_from_slice(bc);
                        for (p, &xv) in xr.iter().enumerate() {
                            let wr = &w[p * outputs + j0..p * outputs + j0 + len];
                            for l in 0..len {
                                acc[l] += xv * wr[l];
                            }
                        }
                        for l in 0..len {
                            yc[l] = f(acc[l]);
                        }
                    }
                }
            }
        }
        match act {
            Act::Identity => rows(y, x, inner, w, base, per_base, row0, |v| v),
            Act::Relu => rows(y, x, inner, w, base, per_base, row0, relu),
            Act::Tanh => rows(y, x, inner, w, base, per_base, row0, f32::tanh),
        }
    }
}

wide_fn! {
    /// `y[i] ← act(y[i] + base[g])` row by row, `g` from [`base_row`]: a product's rows completed by their
    /// state's part of the layer.
    pub(super) fn add_base_act(y: &mut [f32], base: &[f32], outputs: usize, per_base: usize, row0: usize, act: Act) {
        #[inline(always)]
        fn rows(y: &mut [f32], base: &[f32], outputs: usize, per_base: usize, row0: usize, f: impl Fn(f32) -> f32) {
            for (i, yr) in y.chunks_exact_mut(outputs).enumerate() {
                let g = base_row(i, row0, per_base);
                yr.iter_mut().zip(&base[g * outputs..(g + 1) * outputs]).for_each(|(v, b)| *v = f(*v + b));
            }
        }
        match act {
            Act::Identity => rows(y, base, outputs, per_base, row0, |v| v),
            Act::Relu => rows(y, base, outputs, per_base, row0, relu),
            Act::Tanh => rows(y, base, outputs, per_base, row0, f32::tanh),
        }
    }
}

wide_fn! {
    /// The gradient `g` at a layer's output turned into the gradient at its pre-activation, from the output
    /// `y`, in place; with `sums`, also its column sums (the bias' gradient), in the same pass.
    fn activation_grad(g: &mut [f32], y: &[f32], act: Act, outputs: usize, sums: bool) -> Option<Vec<f32>> {
        #[inline(always)]
        fn pass(g: &mut [f32], y: &[f32], outputs: usize, total: &mut Option<Vec<f32>>, grad: impl Fn(f32, f32) -> f32) {
            for (g, y) in g.chunks_exact_mut(outputs).zip(y.chunks_exact(outputs)) {
                match total {
                    Some(t) => g.iter_mut().zip(y).zip(t.iter_mut()).for_each(|((g, &y), s)| {
                        *g = grad(*g, y);
                        *s += *g;
                    }),
                    None => g.iter_mut().zip(y).for_each(|(g, &y)| *g = grad(*g, y)),
                }
            }
        }
        let mut total = sums.then(|| vec![0.0f32; outputs]);
        match act {
            Act::Identity if !sums => {}
            Act::Identity => pass(g, y, outputs, &mut total, |g, _| g),
            Act::Relu => pass(g, y, outputs, &mut total, |g, y| if y > 0.0 { g } else { 0.0 }),
            Act::Tanh => pass(g, y, outputs, &mut total, |g, y| g * (1.0 - y * y)),
        }
        total
    }
}

/// The gradients of one fused layer, from its output `y` and the gradient `g` reaching it.
#[allow(clippy::too_many_arguments)]
fn backward(
    x: &Tensor, w: &Tensor, has_bias: bool, y: &Tensor, g: &Tensor, act: Act, p: Precision, kept: &Kept,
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
    let shape = LayerShape { rows, inputs, outputs, act, precision: p };
    let grads = shape.backward(xv, wv, yv, gv.to_vec(), kept, true, x.track_op(), has_bias)?;
    let dev = x.device();
    let gx = grads.x.map(|v| Tensor::from_vec(v, (rows, inputs), dev)).transpose()?;
    let gw = Tensor::from_vec(grads.w.expect("asked for"), (inputs, outputs), dev)?;
    let gb = grads.b.map(|v| Tensor::from_vec(v, outputs, dev)).transpose()?;
    Ok((gx, gw, gb))
}

/// One fused layer's sizes, activation and precision, for running it on plain slices.
#[derive(Clone, Copy, Debug)]
pub struct LayerShape {
    pub rows: usize,
    pub inputs: usize,
    pub outputs: usize,
    pub act: Act,
    pub precision: Precision,
}

/// What a layer's backward computed: the gradients of its input, weights and bias, each when asked for.
pub struct LayerGrads {
    pub x: Option<Vec<f32>>,
    pub w: Option<Vec<f32>>,
    pub b: Option<Vec<f32>>,
}

impl LayerShape {
    /// `act(x·W + b)`; `kept` keeps the bf16 roundings of `x` and `W` for [`LayerShape::backward`].
    pub fn forward(&self, x: &[f32], w: &[f32], b: Option<&[f32]>, kept: &Kept) -> Result<Vec<f32>> {
        forward(x, w, b, self.rows, self.inputs, self.outputs, self.act, self.precision, kept)
    }

    /// The gradients from the layer's input `x`, weights `w`, output `y` and the gradient `g` reaching the
    /// output (consumed: it becomes the pre-activation's gradient in place). `dW` needs the rows as inner
    /// dimension, `dx` the outputs; each product is skipped when its gradient is not wanted.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(&self, x: &[f32], w: &[f32], y: &[f32], mut g: Vec<f32>, kept: &Kept, want_w: bool, want_x: bool, want_b: bool) -> Result<LayerGrads> {
        let LayerShape { rows, inputs, outputs, act, precision: p } = *self;
        if x.len() != rows * inputs || w.len() != inputs * outputs || y.len() != rows * outputs || g.len() != y.len() {
            candle_core::bail!("layer backward: sizes do not fit {self:?}");
        }
        // The gradient at the pre-activation, in one pass.
        let gb = activation_grad(&mut g, y, act, outputs.max(1), want_b);
        let gz = g;
        let (bf16_w, bf16_x) = (want_w && p.bf16_for(outputs, rows), want_x && p.bf16_for(inputs, outputs));
        // gz serves both products; rounded once if either runs in bf16.
        let gz_rounded = (bf16_w || bf16_x).then(|| Rounded::of(&gz));
        let gw = if want_w {
            // dW = xᵀ·gz (inner dimension: the rows; none gives zeros).
            let (xo, gzo) = (kept.x(x, bf16_w), Operand::with(&gz, gz_rounded.as_ref().filter(|_| bf16_w)));
            let product = Product { a: &xo, a_rs: 1, a_cs: inputs, b: &gzo, b_rs: outputs, b_cs: 1 };
            Some(written(inputs * outputs, |gw| product.parallel_into(gw, inputs, outputs, rows).map(drop))?)
        } else {
            None
        };
        let gx = if want_x {
            // dx = gz·Wᵀ (inner dimension: the outputs; none gives zeros).
            let (gzo, wo) = (Operand::with(&gz, gz_rounded.as_ref().filter(|_| bf16_x)), kept.w(w, bf16_x));
            let product = Product { a: &gzo, a_rs: outputs, a_cs: 1, b: &wo, b_rs: 1, b_cs: outputs };
            Some(written(rows * inputs, |gx| product.parallel_into(gx, rows, inputs, outputs).map(drop))?)
        } else {
            None
        };
        Ok(LayerGrads { x: gx, w: gw, b: gb })
    }
}

pub(super) fn storage_f32<'a>(s: &'a candle_core::Storage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match s {
        candle_core::Storage::Cpu(c) => f32s(c, l, what),
        _ => candle_core::bail!("{what}: CPU storage expected"),
    }
}

/// A layer's input and weights rounded to bf16 by its forward pass, kept for its backward pass (the same
/// values: the backward runs before any optimiser step).
#[derive(Default)]
pub struct Kept {
    x: OnceLock<Rounded>,
    w: OnceLock<std::sync::Arc<Rounded>>,
}

impl Kept {
    fn x<'a>(&'a self, values: &'a [f32], bf16: bool) -> Operand<'a> {
        Operand::with(values, bf16.then(|| self.x.get_or_init(|| Rounded::of(values))))
    }

    fn w<'a>(&'a self, values: &'a [f32], bf16: bool) -> Operand<'a> {
        Operand::with(values, bf16.then(|| &**self.w.get_or_init(|| std::sync::Arc::new(Rounded::of(values)))))
    }

    /// Kept with the weights' rounding already made (a layer's cached one).
    pub fn with_weights(w: Option<std::sync::Arc<Rounded>>) -> Kept {
        let kept = Kept::default();
        if let Some(w) = w {
            let _ = kept.w.set(w);
        }
        kept
    }
}

struct LinearBias(Act, Precision, Kept);
struct LinearNoBias(Act, Precision, Kept);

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
        let y = forward(f32s(x, xl, "x")?, f32s(w, wl, "W")?, Some(f32s(b, bl, "b")?), rows, inputs, outputs, self.0, self.1, &self.2)?;
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, y: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, gb) = backward(x, w, true, y, g, self.0, self.1, &self.2)?;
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
        let y = forward(f32s(x, xl, "x")?, f32s(w, wl, "W")?, None, rows, inputs, outputs, self.0, self.1, &self.2)?;
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, y: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (gx, gw, _) = backward(x, w, false, y, g, self.0, self.1, &self.2)?;
        Ok((gx, Some(gw)))
    }
}

/// `act(x·W + b)` as one op, with `W` stored `(in, out)`, its products in precision `p`.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Act, p: Precision) -> Result<Tensor> {
    let x = x.contiguous()?;
    match b {
        Some(b) => x.apply_op3(w, b, LinearBias(act, p, Kept::default())),
        None => x.apply_op2(w, LinearNoBias(act, p, Kept::default())),
    }
}

/// One Adam step on a parameter in place, with its moments held outside candle.
pub struct AdamUpdate<'a> {
    pub g: &'a [f32],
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

impl InplaceOp1 for AdamUpdate<'_> {
    fn name(&self) -> &'static str {
        "adam"
    }

    fn cpu_fwd(&self, p: &mut CpuStorage, pl: &Layout) -> Result<()> {
        let p = f32s_mut(p, pl, "param")?;
        let g = self.g;
        let (mut m, mut v) = (self.m.borrow_mut(), self.v.borrow_mut());
        if g.len() != p.len() || m.len() != p.len() || v.len() != p.len() {
            candle_core::bail!("adam: parameter, gradient and moments differ in size");
        }
        let step = self.lr / self.bias_correction1;
        let k = [self.beta1, self.beta2, self.bias_correction2_sqrt, self.eps, step];
        let (m, v): (&mut [f32], &mut [f32]) = (&mut m, &mut v);
        let run = |((p, g), (m, v)): ((&mut [f32], &[f32]), (&mut [f32], &mut [f32]))| adam(p, g, m, v, k);
        // Element by element, so blocks on several threads give the same values as one pass.
        if super::matmul::threads() > 1 && p.len() >= 2 * ELEMENTWISE_BLOCK {
            use rayon::prelude::*;
            let b = ELEMENTWISE_BLOCK;
            p.par_chunks_mut(b).zip(g.par_chunks(b)).zip(m.par_chunks_mut(b).zip(v.par_chunks_mut(b))).for_each(run);
        } else {
            run(((p, g), (m, v)));
        }
        Ok(())
    }
}

/// Values per block when an element-wise pass (Adam, the soft update) is spread over threads.
const ELEMENTWISE_BLOCK: usize = 1 << 15;

wide_fn! {
    /// One Adam step over matching slices; `k` is `[beta1, beta2, sqrt(1 - beta2^t), eps, lr / (1 - beta1^t)]`.
    /// IEEE square roots and divisions are exact in every width, so every width gives the scalar loop's values.
    fn adam(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: [f32; 5]) {
        let [b1, b2, c2, eps, step] = k;
        for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step * *m / (v.sqrt() / c2 + eps);
        }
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
        let run = |(t, s): (&mut [f32], &[f32])| t.iter_mut().zip(s).for_each(|(t, s)| *t = tau * s + (1.0 - tau) * *t);
        if super::matmul::threads() > 1 && t.len() >= 2 * ELEMENTWISE_BLOCK {
            use rayon::prelude::*;
            t.par_chunks_mut(ELEMENTWISE_BLOCK).zip(s.par_chunks(ELEMENTWISE_BLOCK)).for_each(run);
        } else {
            run((t, s));
        }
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

    /// A two-layer net's gradients (weights, biases, input) against central finite differences of the same
    /// net computed in f64, in each precision this machine has. Every product's inner dimension is at least
    /// the bf16 threshold, so bf16 runs everywhere it can (forward, both gradients); bf16 gradients are allowed
    /// the error that rounding to bf16 implies (below), f32's a few hundred times less.
    #[test]
    fn gradients_match_finite_differences_in_both_precisions() {
        use crate::nn::matmul::{resolve, PrecisionSetting, BF16_MIN_INNER, BF16_MIN_OUTPUTS};
        let (rows, inputs, hidden, outputs) = (80, 64, 96, 16);
        assert!(rows.min(inputs).min(hidden) >= BF16_MIN_INNER && outputs >= BF16_MIN_OUTPUTS);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let x = rand_var(&mut rng, (rows, inputs));
        let w1 = rand_var(&mut rng, (inputs, hidden));
        let b1 = Var::from_tensor(&rand_var(&mut rng, (1, hidden)).as_tensor().flatten_all().unwrap()).unwrap();
        let w2 = rand_var(&mut rng, (hidden, outputs));
        let mix = rand_var(&mut rng, (rows, outputs)).as_tensor().detach();
        let v = |t: &Var| -> Vec<f64> { t.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(f64::from).collect() };
        let (xv, w1v, b1v, w2v, mixv) = (v(&x), v(&w1), v(&b1), v(&w2), v(&Var::from_tensor(&mix).unwrap()));
        // loss = Σ mix ⊙ (relu(x·W1 + b1)·W2), in f64.
        let loss = |x: &[f64], w1: &[f64], b1: &[f64], w2: &[f64]| -> f64 {
            let mut total = 0.0;
            for r in 0..rows {
                let h: Vec<f64> = (0..hidden).map(|j| (b1[j] + (0..inputs).map(|i| x[r * inputs + i] * w1[i * hidden + j]).sum::<f64>()).max(0.0)).collect();
                for o in 0..outputs {
                    total += mixv[r * outputs + o] * (0..hidden).map(|j| h[j] * w2[j * outputs + o]).sum::<f64>();
                }
            }
            total
        };
        // Small enough that a perturbation almost never moves a ReLU's input across zero; in f64 the
        // difference quotient still has ten correct digits.
        let h = 1e-6;
        let fd = |which: usize, idx: usize| -> f64 {
            let mut args = [xv.clone(), w1v.clone(), b1v.clone(), w2v.clone()];
            args[which][idx] += h;
            let up = loss(&args[0], &args[1], &args[2], &args[3]);
            args[which][idx] -= 2.0 * h;
            let down = loss(&args[0], &args[1], &args[2], &args[3]);
            (up - down) / (2.0 * h)
        };
        let mut precisions = vec![(Precision::F32, 1e-4)];
        match resolve(PrecisionSetting::Bf16) {
            // Beyond the products' own rounding (a few 2⁻⁸), bf16's forward moves the ReLU pre-activations
            // that lie within that rounding of zero across it: those units' gradients switch on or off. About
            // one unit in 300 here, which costs a few percent of the input gradient's norm.
            Ok(r) => precisions.push((r.precision, 6e-2)),
            Err(e) => println!("bf16 gradients not tested on this machine: {e}"),
        }
        for (p, tolerance) in precisions {
            let y = linear(&linear(x.as_tensor(), w1.as_tensor(), Some(b1.as_tensor()), Act::Relu, p).unwrap(), w2.as_tensor(), None, Act::Identity, p).unwrap();
            let grads = (y * &mix).unwrap().sum_all().unwrap().backward().unwrap();
            for (which, var, count) in [(0, &x, 300), (1, &w1, 300), (2, &b1, hidden), (3, &w2, hidden * outputs)] {
                let got = v(&Var::from_tensor(grads.get(var.as_tensor()).unwrap()).unwrap());
                let picks: Vec<usize> = (0..count).map(|_| rng.random_range(0..got.len())).collect();
                let (mut diff, mut norm) = (0.0, 0.0);
                for &i in &picks {
                    let want = fd(which, i);
                    diff += (got[i] - want).powi(2);
                    norm += want * want;
                }
                let rel = (diff / norm).sqrt();
                assert!(rel < tolerance, "{p}: gradient {which} off by {rel:e} (relative, tolerance {tolerance:e})");
            }
        }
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
                    let ours = linear(&xin, w.as_tensor(), with_bias.then(|| bv.as_tensor()), act, Precision::F32).unwrap();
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

    /// What a CPU without AVX-512 runs is what this one runs, bit for bit: every element-wise kernel and a
    /// whole layer's forward and backward (whose products are gemm's either way), on the baseline
    /// compilation against the dispatched one, at sizes that leave partial vectors and chunks.
    #[test]
    fn the_baseline_compilation_gives_the_avx512_values() {
        use crate::nn::matmul::on_baseline;
        #[cfg(target_arch = "x86_64")]
        if !crate::nn::matmul::avx512_here(false) {
            println!("no AVX-512 here: both sides run the baseline compilation");
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut random = |n: usize| (0..n).map(|_| rng.random_range(-3.0f32..3.0)).collect::<Vec<f32>>();
        let (rows, inner, outputs, per_base, row0) = (13, 5, 100, 4, 3);
        let (x, w, y0, g0) = (random(rows * inner), random(inner * outputs), random(rows * outputs), random(rows * outputs));
        let (bias, base) = (random(outputs), random(rows.div_ceil(per_base) * outputs + outputs));
        let (p0, m0, v0) = (random(1000), random(1000), random(1000).iter().map(|v| v * v).collect::<Vec<_>>());
        let k = [0.9, 0.999, (1.0f32 - 0.999f32.powi(7)).sqrt(), 1e-8, 3e-4 / (1.0 - 0.9f32.powi(7))];
        for act in [Act::Identity, Act::Relu, Act::Tanh] {
            let run = || {
                let mut out = Vec::new();
                let mut y = y0.clone();
                bias_act(&mut y, Some(&bias), outputs, act);
                out.push(bits(&y));
                let mut y = y0.clone();
                bias_act(&mut y, None, outputs, act);
                out.push(bits(&y));
                let mut y = vec![0.0; rows * outputs];
                short_inner_layer(&mut y, &x, inner, &w, &base, per_base, row0, act);
                out.push(bits(&y));
                let mut y = y0.clone();
                add_base_act(&mut y, &base, outputs, per_base, row0, act);
                out.push(bits(&y));
                for sums in [false, true] {
                    let mut g = g0.clone();
                    let total = activation_grad(&mut g, &y, act, outputs, sums);
                    out.push(bits(&g));
                    out.push(bits(&total.unwrap_or_default()));
                }
                let (mut p, mut m, mut v) = (p0.clone(), m0.clone(), v0.clone());
                adam(&mut p, &g0[..1000], &mut m, &mut v, k);
                out.extend([bits(&p), bits(&m), bits(&v)]);
                let xt = Tensor::from_vec(random_layer_input(rows), (rows, 64), &Device::Cpu).unwrap();
                let wt = Tensor::from_vec(w.iter().cycle().take(64 * 21).copied().collect::<Vec<_>>(), (64, 21), &Device::Cpu).unwrap();
                let wv = Var::from_tensor(&wt).unwrap();
                let bv = Var::from_tensor(&Tensor::from_vec(bias[..21].to_vec(), 21, &Device::Cpu).unwrap()).unwrap();
                let yt = linear(&xt, wv.as_tensor(), Some(bv.as_tensor()), act, Precision::F32).unwrap();
                let grads = yt.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                for t in [&yt, grads.get(wv.as_tensor()).unwrap(), grads.get(bv.as_tensor()).unwrap()] {
                    out.push(bits(&t.flatten_all().unwrap().to_vec1::<f32>().unwrap()));
                }
                out
            };
            let (dispatched, baseline) = (run(), on_baseline(run));
            for (i, (d, b)) in dispatched.iter().zip(&baseline).enumerate() {
                assert_eq!(d, b, "{act:?}: output {i} differs between the AVX-512 and baseline compilations");
            }
        }
    }

    fn random_layer_input(rows: usize) -> Vec<f32> {
        (0..rows * 64).map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0).collect()
    }
}
