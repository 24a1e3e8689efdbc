//! Every matrix product of the networks, in the precision the learner was built with.
//!
//! [`Precision::F32`] runs gemm's f32 kernels. [`Precision::Bf16`] rounds both inputs to bf16 and has oneDNN
//! multiply them (on AMX, or on AVX512-BF16), accumulating in f32 into an f32 destination; `auto` chooses it
//! where the CPU has AMX, or where oneDNN's other bf16 kernel is measured faster than f32 on this very
//! machine ([`resolve`]), and products with a short inner dimension stay in f32 even then, because they gain
//! nothing (below). Everything outside the products (weights, gradients' sums, Adam, losses, what is stored)
//! is f32 in both.

use std::mem::MaybeUninit;

use candle_core::Result;
use gemm::Parallelism;
use serde::{Deserialize, Serialize};

use crate::nn::onednn;

/// What `[common] precision` asks for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PrecisionSetting {
    /// bf16 products where the CPU has AMX or bf16 is measured faster here, f32 elsewhere.
    #[default]
    Auto,
    F32,
    Bf16,
}

/// The precision products actually run in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    F32,
    Bf16,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }

    /// Whether a product with `n` outputs and inner dimension `k` runs in bf16 in this precision.
    pub fn bf16_for(self, n: usize, k: usize) -> bool {
        self == Precision::Bf16 && k >= BF16_MIN_INNER && n >= BF16_MIN_OUTPUTS
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.name())
    }
}

/// A precision setting resolved on this machine.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Resolved {
    pub precision: Precision,
    /// The kernels that run the products, e.g. `oneDNN 2.6.3 brg:avx512_core_amx` or `gemm f32 avx512f`.
    pub isa: String,
    /// Why `auto` fell back to f32, when it did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fallback: Option<String>,
}

#[derive(Debug, thiserror::Error)]
#[error("precision bf16 is not available here: {0}")]
pub struct PrecisionError(pub onednn::Unavailable);

/// The f32 kernels gemm picks on this CPU at run time.
pub fn f32_isa() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            return "gemm f32 avx512f";
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return "gemm f32 avx2+fma";
        }
    }
    "gemm f32 generic"
}

/// Whether this thread runs the AVX-512 compilations of the element-wise loops, the narrow product and the
/// bf16 rounding: where the CPU has AVX-512F (with `bf16`, also AVX512-BF16). Their baseline compilations
/// are what a CPU without AVX-512 runs; tests have a thread run those here ([`on_baseline`]) to check them.
#[cfg(target_arch = "x86_64")]
#[inline]
pub(super) fn avx512_here(bf16: bool) -> bool {
    #[cfg(test)]
    if BASELINE_ONLY.with(std::cell::Cell::get) {
        return false;
    }
    is_x86_feature_detected!("avx512f") && (!bf16 || is_x86_feature_detected!("avx512bf16"))
}

#[cfg(test)]
thread_local! {
    static BASELINE_ONLY: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with this thread on the baseline compilations, as on a CPU without AVX-512 (other threads
/// are untouched, so `f` must not hand its kernels to the pool).
#[cfg(test)]
pub(crate) fn on_baseline<R>(f: impl FnOnce() -> R) -> R {
    struct Reset;
    impl Drop for Reset {
        fn drop(&mut self) {
            BASELINE_ONLY.with(|b| b.set(false));
        }
    }
    BASELINE_ONLY.with(|b| b.set(true));
    let _reset = Reset;
    f()
}

/// Resolves a setting. `bf16` runs wherever oneDNN has a bf16 product (refused with the reason elsewhere;
/// warned once where it is measured no faster than f32). `auto` takes bf16 on AMX, and on oneDNN's other bf16
/// kernels only where [`measure_bf16_gain`] finds them at least [`BF16_MIN_GAIN`] times as fast as f32 here;
/// otherwise f32, saying why. The choice is logged once per process.
pub fn resolve(setting: PrecisionSetting) -> std::result::Result<Resolved, PrecisionError> {
    let f32 = |fallback| Resolved { precision: Precision::F32, isa: f32_isa().to_string(), fallback };
    let bf16 = |dnnl: &onednn::OneDnn| Resolved { precision: Precision::Bf16, isa: dnnl.description.clone(), fallback: None };
    static SAID: std::sync::Once = std::sync::Once::new();
    match (setting, onednn::bf16()) {
        (PrecisionSetting::F32, _) => Ok(f32(None)),
        (_, Ok(dnnl)) if dnnl.amx => Ok(bf16(dnnl)),
        (PrecisionSetting::Bf16, Ok(dnnl)) => {
            if let Some(gain) = bf16_gain().filter(|g| g.ratio() < BF16_MIN_GAIN) {
                SAID.call_once(|| tracing::warn!("precision bf16 as asked, although {} ran {gain}", dnnl.description));
            }
            Ok(bf16(dnnl))
        }
        (PrecisionSetting::Auto, Ok(dnnl)) => match bf16_gain() {
            Some(gain) if gain.ratio() >= BF16_MIN_GAIN => {
                SAID.call_once(|| tracing::info!("precision auto: bf16 on {} (no AMX), because it ran {gain}", dnnl.description));
                Ok(bf16(dnnl))
            }
            gain => {
                let why = match gain {
                    Some(gain) => format!("this CPU has no AMX and {} ran {gain}, short of the {BF16_MIN_GAIN}× auto asks", dnnl.description),
                    None => format!("this CPU has no AMX and {}'s bf16 product failed when measured", dnnl.description),
                };
                SAID.call_once(|| tracing::info!("precision auto: f32, because {why}"));
                Ok(f32(Some(why)))
            }
        },
        (PrecisionSetting::Bf16, Err(why)) => Err(PrecisionError(why)),
        (PrecisionSetting::Auto, Err(why)) => {
            SAID.call_once(|| tracing::info!("precision auto: f32, because {why}"));
            Ok(f32(Some(why.to_string())))
        }
    }
}

/// How much faster than f32 a bf16 kernel other than AMX's must run, rounding included, for `auto` to take it.
/// Measured on the learners' shapes: an AMD Zen 5's AVX512-BF16 kernels about 2×, a Xeon's capped below AMX
/// 0.4–0.6×, oneDNN's emulation on plain AVX-512 about 0.6× (docs/precision.md). The margin keeps a noisy
/// measurement from flipping between processes where the two are close, and a gain too small to be worth
/// rounding every product's inputs from being taken at all.
pub const BF16_MIN_GAIN: f64 = 1.25;

/// One side-by-side measurement of a bf16 product against gemm's f32 on this machine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bf16Gain {
    pub f32_gflops: f64,
    pub bf16_gflops: f64,
}

impl Bf16Gain {
    pub fn ratio(&self) -> f64 {
        self.bf16_gflops / self.f32_gflops
    }
}

impl std::fmt::Display for Bf16Gain {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (m, k, n) = GAIN_SHAPE;
        write!(f, "a {m}×{k}×{n} product, rounding included, at {:.2}× gemm's f32 here ({:.0} against {:.0} GFLOP/s, best of {GAIN_ROUNDS})",
               self.ratio(), self.bf16_gflops, self.f32_gflops)
    }
}

/// The measured shape: a batch through the cVAE's or the critics' hidden layers.
const GAIN_SHAPE: (usize, usize, usize) = (512, 512, 512);
const GAIN_ROUNDS: usize = 7;

/// This process's measurement, made once (about 20 ms) on the calling thread; `None` when the bf16 product
/// failed.
fn bf16_gain() -> Option<Bf16Gain> {
    static GAIN: std::sync::OnceLock<Option<Bf16Gain>> = std::sync::OnceLock::new();
    *GAIN.get_or_init(|| measure_bf16_gain().ok())
}

/// Times [`GAIN_SHAPE`] in f32 and in bf16 (both inputs rounded in each round, as a product of fresh values
/// pays), interleaved, and keeps each one's best round: the best is what the kernel does when nothing else
/// takes the core, which is what two kernels can be compared by on a shared machine.
pub fn measure_bf16_gain() -> Result<Bf16Gain> {
    let (m, k, n) = GAIN_SHAPE;
    let a: Vec<f32> = (0..m * k).map(|i| ((i * 7919 % 1000) as f32 - 500.0) / 500.0).collect();
    let b: Vec<f32> = (0..k * n).map(|i| ((i * 104_729 % 1000) as f32 - 500.0) / 500.0).collect();
    let mut dst = vec![0.0f32; m * n];
    let (mut f32_best, mut bf16_best) = (f64::INFINITY, f64::INFINITY);
    for round in 0..=GAIN_ROUNDS {
        for bf16 in [false, true] {
            let seconds = time_product(&a, &b, &mut dst, GAIN_SHAPE, false, bf16, false)?;
            // Round 0 only warms up: the primitive's creation and the first touch of the buffers.
            if round > 0 {
                let best = if bf16 { &mut bf16_best } else { &mut f32_best };
                *best = best.min(seconds);
            }
        }
    }
    let flops = 2.0 * (m * k * n) as f64;
    Ok(Bf16Gain { f32_gflops: flops / f32_best / 1e9, bf16_gflops: flops / bf16_best / 1e9 })
}

/// Seconds one `(m×k)·(k×n)` product takes through the learners' path, in bf16 with the rounding of both
/// inputs counted (as a product of fresh values pays it) or in f32; `transposed`: `a` is read as `aᵀ` of a
/// `k×m` matrix, as in a weight gradient; `parallel`: split over the compute threads, else on this one.
pub fn time_product(a: &[f32], b: &[f32], dst: &mut [f32], (m, k, n): (usize, usize, usize), transposed: bool, bf16: bool, parallel: bool) -> Result<f64> {
    let (a_rs, a_cs) = if transposed { (1, m) } else { (k, 1) };
    let start = std::time::Instant::now();
    let (ao, bo) = (Operand::new(a, bf16), Operand::new(b, bf16));
    let product = Product { a: &ao, a_rs, a_cs, b: &bo, b_rs: n, b_cs: 1 };
    if parallel {
        product.parallel(dst, false, m, n, k)?;
    } else {
        product.serial(dst, false, m, n, k)?;
    }
    Ok(start.elapsed().as_secs_f64())
}

/// Inner dimensions below which a bf16 product stays f32. On an AMX Xeon a first layer over a state and an
/// action (k = 14) ran at about 100 GFLOP/s in bf16 against 122 in f32; from k = 64 bf16 gains 2.3× and
/// more (`fql bench matmul`). Between them bf16 gains up to 1.6×, unevenly (docs/precision.md), on
/// products that are a few per cent of a step; lowering the bound would change every run's arithmetic.
pub const BF16_MIN_INNER: usize = 64;

/// Output widths below which a bf16 product stays f32: a critic's single output or an actor's few actions
/// leave AMX's tiles mostly empty while the rounding still reads the whole input (0.3–0.9× f32, measured).
pub const BF16_MIN_OUTPUTS: usize = 16;

/// Multiply-adds below which a product stays on one thread: waking a second costs more than it saves.
pub const PARALLEL_WORK: usize = 48 << 20;

/// The compute thread count (`RAYON_NUM_THREADS`, which `set_compute_threads` fixes at start-up), read once:
/// without that variable candle's own query parses `/proc/cpuinfo` on every call, and the products ask for
/// every split.
pub fn threads() -> usize {
    static THREADS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *THREADS.get_or_init(|| candle_core::utils::get_num_threads().max(1))
}

/// Runs `f` on the compute pool of `crate::set_compute_threads`' size. With several threads the caller's own
/// work runs on one of the pool's threads: a caller outside the pool, waiting at every split while the pool's
/// threads work, would make one runnable thread more than the cores asked for, and between splits the
/// pool's idle threads would spin against it.
pub fn on_compute_threads<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    static POOL: std::sync::OnceLock<Option<rayon::ThreadPool>> = std::sync::OnceLock::new();
    let pool = POOL.get_or_init(|| {
        let threads = threads();
        (threads > 1).then(|| rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(|i| format!("fql-compute-{i}")).build().ok()).flatten()
    });
    match pool {
        Some(pool) => pool.install(f),
        None => f(),
    }
}

/// Runs `f` (a training step) with the compute pool's other threads kept awake: each spins, running the pool's
/// jobs as they come, until `f` returns. A step splits its work a few dozen times; on a virtual machine
/// waking an idle thread for each split costs about as much as the split saves, so without this two threads
/// were slower than one. The values are the same either way (which thread runs a block changes nothing).
pub fn with_threads_awake<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    let threads = threads();
    if threads < 2 || rayon::current_thread_index().is_none() {
        return f();
    }
    let done = std::sync::atomic::AtomicBool::new(false);
    rayon::scope(|scope| {
        for _ in 1..threads {
            scope.spawn(|_| {
                while !done.load(std::sync::atomic::Ordering::Acquire) {
                    if rayon::yield_now() != Some(rayon::Yield::Executed) {
                        std::hint::spin_loop();
                    }
                }
            });
        }
        let out = f();
        done.store(true, std::sync::atomic::Ordering::Release);
        out
    })
}

/// Values per block of a parallel bf16 conversion.
const CONVERT_BLOCK: usize = 1 << 16;

/// 64-byte aligned bf16 values (unaligned AMX tile loads cost about a quarter of the product).
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([u16; 32]);

/// Values rounded to bf16, 64-byte aligned, kept to be read by several products (a layer's input and weights
/// serve its forward pass and both gradients).
#[derive(Clone)]
pub struct Rounded(Vec<Line>);

impl Rounded {
    pub fn of(values: &[f32]) -> Rounded {
        let count = values.len().div_ceil(32);
        // Written once, by the conversion into the spare capacity (zeroing it first would be a wasted pass);
        // only the last line's padding is zeroed.
        let mut lines: Vec<Line> = Vec::with_capacity(count);
        // The first `count` lines of the spare capacity (which may hold more).
        let spare = &mut lines.spare_capacity_mut()[..count];
        if let Some(last) = spare.last_mut() {
            last.write(Line([0; 32]));
        }
        // SAFETY: `Line` is 32 plain u16 values; the view covers the `count` lines reserved.
        let out = unsafe { std::slice::from_raw_parts_mut(spare.as_mut_ptr() as *mut MaybeUninit<u16>, count * 32) };
        let threads = threads();
        if threads > 1 && values.len() >= 4 * CONVERT_BLOCK {
            use rayon::prelude::*;
            out[..values.len()].par_chunks_mut(CONVERT_BLOCK).zip(values.par_chunks(CONVERT_BLOCK)).for_each(|(d, s)| to_bf16_into(s, d));
        } else {
            to_bf16_into(values, &mut out[..values.len()]);
        }
        // SAFETY: every value of every line is written: the conversion's, then the last line's zeros.
        unsafe { lines.set_len(count) };
        Rounded(lines)
    }

    fn as_ptr(&self) -> *const u16 {
        self.0.as_ptr() as *const u16
    }
}

/// A matrix as the product reads it: the caller's f32 values, and their bf16 rounding when the product
/// runs in bf16.
pub struct Operand<'a> {
    f32: &'a [f32],
    bf16: Option<std::borrow::Cow<'a, Rounded>>,
}

impl<'a> Operand<'a> {
    /// The operand, rounded to bf16 when `bf16` (see [`Precision::bf16_for`]); a product runs in bf16 only
    /// when both its operands are.
    pub fn new(values: &'a [f32], bf16: bool) -> Operand<'a> {
        Operand { f32: values, bf16: bf16.then(|| std::borrow::Cow::Owned(Rounded::of(values))) }
    }

    /// The operand with its rounding already made (`rounded` must be [`Rounded::of`] these `values`), or
    /// f32 when `rounded` is `None`.
    pub fn with(values: &'a [f32], rounded: Option<&'a Rounded>) -> Operand<'a> {
        Operand { f32: values, bf16: rounded.map(std::borrow::Cow::Borrowed) }
    }

    fn is_bf16(&self) -> bool {
        self.bf16.is_some()
    }

    fn bf16_ptr(&self) -> *const u16 {
        self.bf16.as_ref().map_or(std::ptr::null(), |r| r.as_ptr())
    }
}

/// One matrix product's operands and strides: `a (m×k)` at `a[a_off + i·a_rs + p·a_cs]`, `b (k×n)` likewise.
#[derive(Clone, Copy)]
pub struct Product<'o, 'a> {
    pub a: &'o Operand<'a>,
    pub a_rs: usize,
    pub a_cs: usize,
    pub b: &'o Operand<'a>,
    pub b_rs: usize,
    pub b_cs: usize,
}

impl Product<'_, '_> {
    /// `dst (m×n, row stride ldd) = [dst +] a · b` on the calling thread, `a` and `b` starting `a_off` and
    /// `b_off` elements into their operands.
    ///
    /// # Safety
    /// The elements addressed must lie inside the operands, and `dst` must hold `m` rows of `ldd`.
    #[allow(clippy::too_many_arguments)]
    unsafe fn run(&self, dst: *mut f32, ldd: usize, accumulate: bool, m: usize, n: usize, k: usize, a_off: usize, b_off: usize) -> Result<()> {
        if self.a.is_bf16() && self.b.is_bf16() {
            let dnnl = onednn::bf16().map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            return dnnl
                .matmul(dst, ldd, accumulate, m, n, k, self.a.bf16_ptr().add(a_off), self.a_rs, self.a_cs, self.b.bf16_ptr().add(b_off), self.b_rs, self.b_cs)
                .map_err(|e| candle_core::Error::Msg(e.to_string()));
        }
        if n <= NARROW_MAX && (self.a_cs == 1 || self.a_rs == 1) {
            narrow(dst, ldd, accumulate, m, n, k, self.a.f32.as_ptr().add(a_off), self.a_rs, self.a_cs, self.b.f32.as_ptr().add(b_off), self.b_rs, self.b_cs);
            return Ok(());
        }
        gemm::gemm(
            m, n, k,
            dst, 1, ldd as isize, accumulate,
            self.a.f32.as_ptr().add(a_off), self.a_cs as isize, self.a_rs as isize,
            self.b.f32.as_ptr().add(b_off), self.b_cs as isize, self.b_rs as isize,
            1.0, 1.0, false, false, false, Parallelism::None,
        );
        Ok(())
    }

    /// Checks that every element the product addresses, from `a_off` and `b_off`, lies inside its operand.
    fn check(&self, dst: Dst, m: usize, n: usize, k: usize, a_off: usize, b_off: usize) -> Result<()> {
        let span = |rows: usize, cols: usize, rs: usize, cs: usize| if rows == 0 || cols == 0 { 0 } else { (rows - 1) * rs + (cols - 1) * cs + 1 };
        if a_off + span(m, k, self.a_rs, self.a_cs) > self.a.f32.len() || b_off + span(k, n, self.b_rs, self.b_cs) > self.b.f32.len() || dst.len < m * n {
            candle_core::bail!("matrix product {m}×{k} · {k}×{n}: an operand is smaller than its shape");
        }
        Ok(())
    }

    /// `dst (m×n) = [dst +] a · b` on the calling thread.
    pub fn serial(&self, dst: &mut [f32], accumulate: bool, m: usize, n: usize, k: usize) -> Result<()> {
        self.serial_from(0, dst, accumulate, m, n, k)
    }

    /// `dst (m×n) = [dst +] a[rows a0..a0+m] · b` on the calling thread.
    pub fn serial_from(&self, a0: usize, dst: &mut [f32], accumulate: bool, m: usize, n: usize, k: usize) -> Result<()> {
        self.serial_at(a0 * self.a_rs, 0, Dst::of(dst), accumulate, m, n, k)
    }

    /// `dst = a[rows a0..a0+m] · b` on the calling thread, into memory not yet initialised (`m × n` values,
    /// all of which it writes, so no zeroing pass comes first); returns them initialised.
    pub fn serial_from_into<'d>(&self, a0: usize, dst: &'d mut [MaybeUninit<f32>], m: usize, n: usize, k: usize) -> Result<&'d mut [f32]> {
        written_whole(dst, m, n, k, |d| self.serial_at(a0 * self.a_rs, 0, d, false, m, n, k))
    }

    /// `dst (m×n) = [dst +] a · b[rows b0..b0+k]` on the calling thread: the product with a block of rows of
    /// `b`, as a layer's weights split by the parts of its input.
    pub fn serial_with_rows_of_b(&self, b0: usize, dst: &mut [f32], accumulate: bool, m: usize, n: usize, k: usize) -> Result<()> {
        self.serial_at(0, b0 * self.b_rs, Dst::of(dst), accumulate, m, n, k)
    }

    /// Writes (or with `accumulate` adds to) `m × n` values at `dst`, which need not be initialised unless
    /// `accumulate`.
    #[allow(clippy::too_many_arguments)]
    fn serial_at(&self, a_off: usize, b_off: usize, dst: Dst, accumulate: bool, m: usize, n: usize, k: usize) -> Result<()> {
        if m == 0 || n == 0 {
            return Ok(());
        }
        self.check(dst, m, n, k, a_off, b_off)?;
        if k == 0 {
            if !accumulate {
                // SAFETY: checked above; zero bits are 0.0.
                unsafe { std::ptr::write_bytes(dst.ptr, 0, m * n) };
            }
            return Ok(());
        }
        // SAFETY: checked above.
        unsafe { self.run(dst.ptr, n, accumulate, m, n, k, a_off, b_off) }
    }

    /// `dst (m×n) = [dst +] a · b`, split over the thread pool into independent blocks of rows (or of columns,
    /// when there are few rows), each a serial product: gemm's own threading divides these small products too
    /// finely to pay, and blocks keep every element's arithmetic identical to the serial product's.
    pub fn parallel(&self, dst: &mut [f32], accumulate: bool, m: usize, n: usize, k: usize) -> Result<()> {
        self.parallel_at(Dst::of(dst), accumulate, m, n, k)
    }

    /// [`Product::parallel`] into memory not yet initialised (`m × n` values, all of which it writes);
    /// returns them initialised.
    pub fn parallel_into<'d>(&self, dst: &'d mut [MaybeUninit<f32>], m: usize, n: usize, k: usize) -> Result<&'d mut [f32]> {
        written_whole(dst, m, n, k, |d| self.parallel_at(d, false, m, n, k))
    }

    /// Whether blocks of this product (of rows, or else of columns) sum each element as the whole product
    /// does. gemm's f32 and oneDNN's AMX kernels do; oneDNN's AVX512-BF16 kernels block the inner dimension
    /// by the block's shape where `a` is read transposed or the output is cut into columns, so those blocks
    /// sum in another order (measured, halves against the whole: 256 × 4096 × 256 by columns 31 % of the
    /// values differ, Aᵀ·B by rows 36 %; 4096 × 512 × 256 Aᵀ·B 0.07 %), while blocks of rows of a row-major
    /// `a` stay exact. Those products run on one thread, keeping a run's values independent of its thread
    /// count.
    fn splits_exactly(&self, by_rows: bool) -> bool {
        !(self.a.is_bf16() && self.b.is_bf16()) || onednn::bf16().is_ok_and(|d| d.amx) || (by_rows && self.a_cs == 1)
    }

    fn parallel_at(&self, dst: Dst, accumulate: bool, m: usize, n: usize, k: usize) -> Result<()> {
        self.parallel_with(threads(), dst, accumulate, m, n, k)
    }

    /// [`Product::parallel_at`] in `threads` blocks (on the pool it is called from).
    fn parallel_with(&self, threads: usize, dst: Dst, accumulate: bool, m: usize, n: usize, k: usize) -> Result<()> {
        let threads = threads.max(1);
        const MIN_SPLIT: usize = 64;
        if threads == 1 || m * n * k < PARALLEL_WORK || (m < 2 * MIN_SPLIT && n < 2 * MIN_SPLIT) || k == 0 {
            return self.serial_at(0, 0, dst, accumulate, m, n, k);
        }
        let by_rows = m >= 2 * MIN_SPLIT;
        if !self.splits_exactly(by_rows) {
            return self.serial_at(0, 0, dst, accumulate, m, n, k);
        }
        self.check(dst, m, n, k, 0, 0)?;
        let len = if by_rows { m } else { n };
        let chunk = len.div_ceil(threads);
        use rayon::prelude::*;
        (0..len).step_by(chunk).collect::<Vec<_>>().into_par_iter().try_for_each(|start| {
            let size = chunk.min(len - start);
            let d = dst;
            // SAFETY: the block lies inside the checked extents; blocks do not overlap.
            unsafe {
                if by_rows {
                    self.run(d.ptr.add(start * n), n, accumulate, size, n, k, start * self.a_rs, 0)
                } else {
                    self.run(d.ptr.add(start), n, accumulate, m, size, k, 0, start * self.b_cs)
                }
            }
        })
    }
}

/// A product's destination as an address and a length: an initialised slice, or memory the product
/// initialises (never read before it is written); blocks on several threads write disjoint parts of it.
#[derive(Clone, Copy)]
struct Dst {
    ptr: *mut f32,
    len: usize,
}

// SAFETY: the blocks that share a destination write disjoint rows or columns of it.
unsafe impl Send for Dst {}
unsafe impl Sync for Dst {}

impl Dst {
    fn of(dst: &mut [f32]) -> Dst {
        Dst { ptr: dst.as_mut_ptr(), len: dst.len() }
    }

    fn uninit(dst: &mut [MaybeUninit<f32>]) -> Dst {
        Dst { ptr: dst.as_mut_ptr() as *mut f32, len: dst.len() }
    }
}

/// `dst`, exactly the `m × n` values of a product, written whole by `product` (one that does not accumulate)
/// and returned initialised.
fn written_whole(dst: &mut [MaybeUninit<f32>], m: usize, n: usize, k: usize, product: impl FnOnce(Dst) -> Result<()>) -> Result<&mut [f32]> {
    if dst.len() != m * n {
        candle_core::bail!("matrix product {m}×{k} · {k}×{n}: a destination of {} values", dst.len());
    }
    product(Dst::uninit(dst))?;
    // SAFETY: the product wrote all m × n values.
    Ok(unsafe { std::slice::from_raw_parts_mut(dst.as_mut_ptr() as *mut f32, dst.len()) })
}

/// Initialised values viewed as memory to be written: sound, since only valid values are written through it.
pub(super) fn as_uninit<T: Copy>(v: &mut [T]) -> &mut [MaybeUninit<T>] {
    // SAFETY: `MaybeUninit<T>` has `T`'s layout; every write through the view is an initialised `T`.
    unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut MaybeUninit<T>, v.len()) }
}

/// Outputs up to which [`narrow`] runs a product instead of gemm, whose kernels leave most of their registers
/// idle on a critic's single output, an actor's or decoder's few actions, or a latent head's mean and scale
/// (14–19 GFLOP/s at n = 1–6 against 160 at n = 256, measured with `fql bench matmul`).
pub const NARROW_MAX: usize = 8;

/// `dst (m×n) = [dst +] a·b` for `n <= NARROW_MAX`, where `a` has either contiguous rows (`a_cs == 1`: each
/// output is a dot product of a row with a column of `b`) or contiguous columns (`a_rs == 1`, `aᵀ` of a
/// weight gradient: each row of the stored matrix adds a multiple of itself to each output column). Sums run
/// in a fixed order in 16 lanes, without fused multiply-adds, so the result is the same on every CPU.
///
/// # Safety
/// As [`Product::run`]: every addressed element lies inside its allocation.
#[allow(clippy::too_many_arguments)]
unsafe fn narrow(dst: *mut f32, ldd: usize, accumulate: bool, m: usize, n: usize, k: usize, a: *const f32, a_rs: usize, a_cs: usize, b: *const f32, b_rs: usize, b_cs: usize) {
    // `b` packed as n contiguous columns of k.
    let mut bt = vec![0f32; n * k];
    for j in 0..n {
        for p in 0..k {
            bt[j * k + p] = *b.add(p * b_rs + j * b_cs);
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        if avx512_here(false) {
            return narrow_avx512(dst, ldd, accumulate, m, n, k, a, a_rs, a_cs, &bt);
        }
    }
    narrow_body(dst, ldd, accumulate, m, n, k, a, a_rs, a_cs, &bt)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn narrow_avx512(dst: *mut f32, ldd: usize, accumulate: bool, m: usize, n: usize, k: usize, a: *const f32, a_rs: usize, a_cs: usize, bt: &[f32]) {
    narrow_body(dst, ldd, accumulate, m, n, k, a, a_rs, a_cs, bt)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn narrow_body(dst: *mut f32, ldd: usize, accumulate: bool, m: usize, n: usize, k: usize, a: *const f32, a_rs: usize, a_cs: usize, bt: &[f32]) {
    const L: usize = 16;
    let store = |i: usize, j: usize, v: f32| {
        let d = dst.add(i * ldd + j);
        *d = if accumulate { *d + v } else { v };
    };
    if a_cs == 1 {
        for i in 0..m {
            let row = std::slice::from_raw_parts(a.add(i * a_rs), k);
            for j in 0..n {
                let col = &bt[j * k..(j + 1) * k];
                // Four independent sums of 16 lanes keep the adds' latency hidden.
                let mut acc = [[0f32; L]; 4];
                let (rc, cc) = (row.chunks_exact(4 * L), col.chunks_exact(4 * L));
                let tail: f32 = rc.remainder().iter().zip(cc.remainder()).map(|(x, y)| x * y).fold(0.0, |s, v| s + v);
                for (x, y) in rc.zip(cc) {
                    for u in 0..4 {
                        for l in 0..L {
                            acc[u][l] += x[u * L + l] * y[u * L + l];
                        }
                    }
                }
                // A tree over the lanes: a serial sum of 64 values would cost more than the products.
                let mut v = [0f32; L];
                for l in 0..L {
                    v[l] = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]);
                }
                let mut width = L;
                while width > 1 {
                    width /= 2;
                    for l in 0..width {
                        v[l] += v[l + width];
                    }
                }
                store(i, j, v[0] + tail);
            }
        }
    } else {
        // Column i of aᵀ is row p of the stored matrix: out[j][i] += stored[p][i] · b[p][j].
        let mut out = vec![0f32; n * m];
        for p in 0..k {
            let stored = std::slice::from_raw_parts(a.add(p * a_cs), m);
            for j in 0..n {
                let s = bt[j * k + p];
                for (o, x) in out[j * m..(j + 1) * m].iter_mut().zip(stored) {
                    *o += x * s;
                }
            }
        }
        for i in 0..m {
            for j in 0..n {
                store(i, j, out[j * m + i]);
            }
        }
    }
}

/// Rounds f32 values to bf16 (to nearest, ties to even; NaN stays NaN), with AVX512-BF16 where the CPU has it.
pub fn to_bf16(src: &[f32], dst: &mut [u16]) {
    to_bf16_into(src, as_uninit(dst))
}

/// [`to_bf16`] into memory not yet initialised, which it initialises whole.
fn to_bf16_into(src: &[f32], dst: &mut [MaybeUninit<u16>]) {
    assert_eq!(src.len(), dst.len(), "to_bf16: lengths differ");
    #[cfg(target_arch = "x86_64")]
    {
        if avx512_here(true) {
            // SAFETY: the CPU has the features the function is compiled for.
            return unsafe { to_bf16_avx512(src, dst) };
        }
    }
    to_bf16_scalar(src, dst)
}

fn to_bf16_scalar(src: &[f32], dst: &mut [MaybeUninit<u16>]) {
    for (d, &x) in dst.iter_mut().zip(src) {
        d.write(bf16_round(x));
    }
}

/// One value rounded to bf16, to nearest with ties to even, as AVX512-BF16 does it: NaN made quiet,
/// subnormals flushed to a zero of their sign.
pub fn bf16_round(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    if b & 0x7f80_0000 == 0 {
        return ((b >> 16) & 0x8000) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// The f32 a bf16 value stands for.
pub fn bf16_value(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512bf16,avx512f")]
unsafe fn to_bf16_avx512(src: &[f32], dst: &mut [MaybeUninit<u16>]) {
    use std::arch::x86_64::*;
    let n = src.len() / 32 * 32;
    for i in (0..n).step_by(32) {
        let lo = _mm512_loadu_ps(src.as_ptr().add(i));
        let hi = _mm512_loadu_ps(src.as_ptr().add(i + 16));
        let r: __m512bh = _mm512_cvtne2ps_pbh(hi, lo);
        _mm512_storeu_si512(dst.as_mut_ptr().add(i) as *mut __m512i, std::mem::transmute::<__m512bh, __m512i>(r));
    }
    to_bf16_scalar(&src[n..], &mut dst[n..]);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pool's other threads spin only while the step runs: the step's own parallel work is done (by
    /// either thread), its result comes back, and the spinners stop (a hang here would be a spinner left
    /// running).
    #[test]
    fn threads_kept_awake_run_the_work_and_stop_with_it() {
        use rayon::prelude::*;
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        for _ in 0..20 {
            let sum: u64 = pool.install(|| with_threads_awake(|| (0..100_000u64).into_par_iter().map(|v| v * 2).sum()));
            assert_eq!(sum, 100_000 * 99_999);
        }
        assert_eq!(with_threads_awake(|| 7), 7, "outside a pool it just runs");
    }
    use rand::{Rng, SeedableRng};

    fn random(rng: &mut impl Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-2.0f32..2.0)).collect()
    }

    /// bf16 products here, or `None` (said in the output) where oneDNN has no bf16 product.
    fn bf16_here() -> Option<Resolved> {
        match resolve(PrecisionSetting::Bf16) {
            Ok(r) => Some(r),
            Err(e) => {
                println!("bf16 products not tested on this machine ({e}); testing the refusal instead");
                assert!(e.to_string().contains("bf16"), "{e}");
                None
            }
        }
    }

    /// Every layout the kernels use (plain, Aᵀ for weight gradients, Bᵀ for input gradients), with and
    /// without accumulation, serial and split over threads, against an f64 product. In bf16 each term's
    /// error is bounded by the rounding of both inputs (relative 2⁻⁸ each) plus f32 accumulation.
    #[test]
    fn products_match_an_f64_reference_within_their_rounding() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut precisions = vec![Precision::F32];
        precisions.extend(bf16_here().map(|r| r.precision));
        for &p in &precisions {
            for &(m, k, n) in &[(37, 64, 21), (130, 96, 70), (256, 300, 130), (5, 14, 9), (70, 128, 3), (300, 40, 1), (9, 33, 8)] {
                for (ta, tb) in [(false, false), (true, false), (false, true)] {
                    for accumulate in [false, true] {
                        let (a, b) = (random(&mut rng, m * k), random(&mut rng, k * n));
                        let (a_rs, a_cs) = if ta { (1, m) } else { (k, 1) };
                        let (b_rs, b_cs) = if tb { (1, k) } else { (n, 1) };
                        let init = random(&mut rng, m * n);
                        let (ao, bo) = (Operand::new(&a, p.bf16_for(n, k)), Operand::new(&b, p.bf16_for(n, k)));
                        let product = Product { a: &ao, a_rs, a_cs, b: &bo, b_rs, b_cs };
                        let mut serial = init.clone();
                        product.serial(&mut serial, accumulate, m, n, k).unwrap();
                        let mut parallel = init.clone();
                        product.parallel(&mut parallel, accumulate, m, n, k).unwrap();
                        let rounded = p.bf16_for(n, k);
                        let u = if rounded { 2f64.powi(-8) } else { 2f64.powi(-24) };
                        for i in 0..m {
                            for j in 0..n {
                                let (mut exact, mut size) = (if accumulate { init[i * n + j] as f64 } else { 0.0 }, 0.0);
                                for q in 0..k {
                                    let t = a[i * a_rs + q * a_cs] as f64 * b[q * b_rs + j * b_cs] as f64;
                                    exact += t;
                                    size += t.abs();
                                }
                                let bound = size * (2.0 * u + u * u) + (size + exact.abs()) * (k as f64 + 2.0) * 2f64.powi(-24);
                                for (what, got) in [("serial", serial[i * n + j]), ("parallel", parallel[i * n + j])] {
                                    let err = (got as f64 - exact).abs();
                                    assert!(err <= bound, "{p} {what} {m}x{k}x{n} ta={ta} tb={tb} acc={accumulate} [{i},{j}]: {got} vs {exact} (err {err:e}, bound {bound:e})");
                                }
                            }
                        }
                        if rounded {
                            // Rounding really happened: the bf16 product is not the f32 one.
                            let (af, bf) = (Operand::new(&a, false), Operand::new(&b, false));
                            let mut f = init.clone();
                            Product { a: &af, a_rs, a_cs, b: &bf, b_rs, b_cs }.serial(&mut f, accumulate, m, n, k).unwrap();
                            assert_ne!(f, serial, "{m}x{k}x{n}: bf16 gave exactly the f32 product");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn an_operand_smaller_than_its_shape_is_refused() {
        let (a, b) = (vec![1.0f32; 10], vec![1.0f32; 12]);
        let (ao, bo) = (Operand::new(&a, false), Operand::new(&b, false));
        let mut dst = vec![0.0f32; 9];
        let err = Product { a: &ao, a_rs: 4, a_cs: 1, b: &bo, b_rs: 3, b_cs: 1 }.serial(&mut dst, false, 3, 3, 4).unwrap_err();
        assert!(err.to_string().contains("smaller than its shape"), "{err}");
        // A destination to be written whole must be exactly the product's size, and is then written whole.
        let (a, b) = (vec![1.0f32; 12], vec![1.0f32; 12]);
        let (ao, bo) = (Operand::new(&a, false), Operand::new(&b, false));
        let product = Product { a: &ao, a_rs: 4, a_cs: 1, b: &bo, b_rs: 3, b_cs: 1 };
        let mut spare = vec![std::mem::MaybeUninit::<f32>::uninit(); 10];
        let err = product.serial_from_into(0, &mut spare, 3, 3, 4).unwrap_err();
        assert!(err.to_string().contains("a destination of 10 values"), "{err}");
        assert!(product.parallel_into(&mut spare[..8], 3, 3, 4).is_err());
        assert_eq!(product.serial_from_into(0, &mut spare[..9], 3, 3, 4).unwrap(), &[4.0; 9]);
        assert_eq!(product.parallel_into(&mut spare[1..], 3, 3, 4).unwrap(), &[4.0; 9]);
        assert_eq!(product.parallel_into(&mut spare[..9], 3, 3, 0).unwrap(), &[0.0; 9], "no inner dimension: zeros");
    }

    /// The vector conversion and the scalar one agree bit for bit, including ties, NaN, infinities, the
    /// largest finite values (which round to infinity) and subnormals.
    #[test]
    fn bf16_rounding_is_to_nearest_even_on_every_path() {
        let mut values: Vec<f32> = vec![0.0, -0.0, 1.0, -1.0, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, f32::MAX, f32::MIN_POSITIVE,
                                        f32::from_bits(0x3f80_8000), f32::from_bits(0x3f81_8000), f32::from_bits(0x3f80_8001), 1e-40, -3e-39];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        values.extend((0..1000).map(|_| f32::from_bits(rng.random())));
        let mut fast = vec![0u16; values.len()];
        to_bf16(&values, &mut fast);
        for (&x, &h) in values.iter().zip(&fast) {
            if x.is_nan() {
                assert!(bf16_value(h).is_nan(), "{x} -> {h:#x}");
                continue;
            }
            assert_eq!(h, bf16_round(x), "{x:e} ({:#x})", x.to_bits());
        }
        assert_eq!(bf16_round(f32::from_bits(0x3f80_8000)), 0x3f80, "a tie rounds to even (down)");
        assert_eq!(bf16_round(f32::from_bits(0x3f81_8000)), 0x3f82, "a tie rounds to even (up)");
        assert_eq!(bf16_round(f32::MAX), 0x7f80, "beyond bf16's largest finite value: infinity");
    }

    #[test]
    fn f32_is_always_available_and_auto_takes_bf16_only_on_amx_or_where_it_is_measured_faster() {
        let f = resolve(PrecisionSetting::F32).unwrap();
        assert_eq!((f.precision, f.fallback), (Precision::F32, None));
        let auto = resolve(PrecisionSetting::Auto).unwrap();
        match bf16_here() {
            Some(b) if b.isa.contains("amx") => assert_eq!(auto, b),
            Some(b) => {
                let gain = bf16_gain().expect("bf16 ran, so it was measured");
                println!("bf16 on {} without AMX: {gain}", b.isa);
                if gain.ratio() >= BF16_MIN_GAIN {
                    assert_eq!(auto, b);
                } else {
                    assert_eq!(auto.precision, Precision::F32);
                    assert!(auto.fallback.as_deref().unwrap().contains("short of the"), "{auto:?}");
                }
            }
            None => {
                assert_eq!(auto.precision, Precision::F32);
                assert!(auto.fallback.is_some());
            }
        }
    }

    /// The measurement times both precisions and reports finite, positive rates; where there is no bf16
    /// product it fails rather than inventing a figure.
    #[test]
    fn the_bf16_gain_is_measured_side_by_side() {
        match measure_bf16_gain() {
            Ok(g) => {
                assert!(g.f32_gflops.is_finite() && g.f32_gflops > 0.0 && g.bf16_gflops.is_finite() && g.bf16_gflops > 0.0, "{g:?}");
                assert!(g.to_string().contains("× gemm's f32"), "{g}");
            }
            Err(e) => {
                assert!(bf16_here().is_none(), "bf16 runs here, yet its measurement failed: {e}");
            }
        }
    }

    /// A product split over threads, by rows or (with few rows) by columns, gives the serial product's values
    /// bit for bit in every precision here: a run's values do not depend on its thread count.
    #[test]
    fn a_product_split_over_threads_gives_the_serial_values() {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        for p in [Precision::F32].into_iter().chain(bf16_here().map(|r| r.precision)) {
            // Few rows (split by columns) and many (split by rows), each over the work a split needs, in the
            // three layouts of a layer's forward, weight gradient (Aᵀ·B) and input gradient (A·Bᵀ).
            for &(m, k, n, ta, tb) in &[(64, 4096, 256, false, false), (100, 2048, 512, false, false), (512, 512, 256, false, false),
                                        (256, 4096, 256, true, false), (4096, 512, 256, true, false), (256, 4096, 256, false, true)] {
                assert!(m * n * k >= PARALLEL_WORK);
                let (a, b) = (random(&mut rng, m * k), random(&mut rng, k * n));
                let (ao, bo) = (Operand::new(&a, p.bf16_for(n, k)), Operand::new(&b, p.bf16_for(n, k)));
                let (a_rs, a_cs) = if ta { (1, m) } else { (k, 1) };
                let (b_rs, b_cs) = if tb { (1, k) } else { (n, 1) };
                let product = Product { a: &ao, a_rs, a_cs, b: &bo, b_rs, b_cs };
                let mut serial = vec![0.0; m * n];
                product.serial(&mut serial, false, m, n, k).unwrap();
                let mut split = vec![0.0; m * n];
                // Two blocks on a pool of two, whatever the process's compute thread count.
                pool.install(|| product.parallel_with(2, Dst::of(&mut split), false, m, n, k)).unwrap();
                let differ = serial.iter().zip(&split).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
                assert_eq!(differ, 0, "{p} {m}x{k}x{n} ta={ta} tb={tb}: {differ} of {} values differ", m * n);
            }
        }
    }

    /// The narrow product and the bf16 rounding on the baseline compilation (a CPU without AVX-512) give
    /// the dispatched compilation's values bit for bit, for both layouts the narrow product takes.
    #[test]
    fn the_baseline_compilation_gives_the_avx512_values() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        for &(m, k, n) in &[(37, 300, 1), (5, 14, 8), (70, 129, 3)] {
            for ta in [false, true] {
                let (a, b, init) = (random(&mut rng, m * k), random(&mut rng, k * n), random(&mut rng, m * n));
                let (a_rs, a_cs) = if ta { (1, m) } else { (k, 1) };
                let (ao, bo) = (Operand::new(&a, false), Operand::new(&b, false));
                let product = Product { a: &ao, a_rs, a_cs, b: &bo, b_rs: n, b_cs: 1 };
                let run = || {
                    let mut dst = init.clone();
                    product.serial(&mut dst, true, m, n, k).unwrap();
                    dst.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                };
                assert_eq!(run(), on_baseline(run), "{m}x{k}x{n} ta={ta}");
            }
        }
        // NaN payloads may differ between the paths (the test above checks NaN stays NaN).
        let values: Vec<f32> = (0..1000).map(|_| f32::from_bits(rng.random())).filter(|v| !v.is_nan()).collect();
        let round = || {
            let mut h = vec![0u16; values.len()];
            to_bf16(&values, &mut h);
            h
        };
        assert_eq!(round(), on_baseline(round));
    }
}
