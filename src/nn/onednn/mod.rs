//! oneDNN's matrix multiply with bf16 inputs and f32 accumulation, loaded at run time.
//!
//! On a CPU with AMX-BF16 (Intel Sapphire Rapids and later) oneDNN's brgemm kernels multiply bf16 matrices
//! into f32 three to four times faster than the best f32 kernels; on an AMD Zen 5 its AVX512-BF16 kernels
//! run about twice as fast as f32, while on a Xeon capped below AMX the same kernels run slower than f32.
//! Which of them pays is therefore measured, not assumed (`matmul::resolve`); this module says which kernel
//! oneDNN picks ([`OneDnn::amx`]). The library is `dlopen`ed on first use, so a machine without
//! `libdnnl.so.2`, or whose CPU has no bf16 product at all (below AVX-512), runs in f32 and is told why
//! ([`Unavailable`]).
//!
//! Threading: each calling thread runs its products on itself (OpenMP limited to one thread there); the caller
//! splits work over its own rayon pool, so `--threads` is the only thread count and nothing is oversubscribed.
//! Primitives are created once per shape and calling thread, then reused: creating one costs far more than a
//! small product, and a thread's own primitives never share a scratchpad with another thread.

use std::cell::RefCell;
use std::collections::HashMap;
use std::ffi::CStr;
use std::sync::OnceLock;

#[allow(non_camel_case_types, non_snake_case, non_upper_case_globals, dead_code, clippy::all)]
mod ffi {
    include!(concat!(env!("OUT_DIR"), "/dnnl_bindings.rs"));
}

/// The shared library's name on Debian (package `libdnnl2`).
const LIBRARY: &str = "libdnnl.so.2";

/// Why bf16 products cannot run here.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Unavailable {
    #[error("oneDNN library {library} could not be loaded ({reason}); install Debian's libdnnl2 (launch_scripts/setup.sh does)")]
    NoLibrary { library: String, reason: String },
    #[error("oneDNN has no bf16 matrix product on this CPU (its best ISA here is {isa}{hint}; bf16 wants AVX-512)")]
    NoKernel { isa: String, hint: String },
    #[error("oneDNN failed at {what}: status {status}")]
    Failed { what: String, status: i32 },
}

/// A oneDNN call that failed after the library was set up.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("oneDNN {what} failed with status {status} ({m}×{k} · {k}×{n})")]
pub struct MatmulError {
    pub what: &'static str,
    pub status: i32,
    pub m: usize,
    pub n: usize,
    pub k: usize,
}

/// The loaded library and its CPU engine, with the kernel oneDNN picks for a bf16 product.
pub struct OneDnn {
    lib: ffi::DnnlLibrary,
    omp_set_num_threads: Option<unsafe extern "C" fn(i32)>,
    engine: ffi::dnnl_engine_t,
    /// oneDNN's version and the implementation it chose for bf16 products, e.g. `2.6.3 brg:avx512_core_amx`.
    pub description: String,
    /// Whether that implementation runs on AMX's tiles (otherwise on AVX-512 registers, or emulated).
    pub amx: bool,
}

// SAFETY: oneDNN's CPU engine may be used from any thread; everything per-thread (streams, primitives, memory
// objects) lives in the thread-local cache below.
unsafe impl Send for OneDnn {}
unsafe impl Sync for OneDnn {}

static LOADED: OnceLock<Result<OneDnn, Unavailable>> = OnceLock::new();

/// oneDNN with a bf16 product kernel, or why not; the first call loads and checks, later ones return the
/// same answer.
pub fn bf16() -> Result<&'static OneDnn, Unavailable> {
    LOADED.get_or_init(|| OneDnn::load(&std::env::var("FQL_DNNL_LIBRARY").unwrap_or_else(|_| LIBRARY.into()))).as_ref().map_err(Clone::clone)
}

fn check(what: &str, status: ffi::dnnl_status_t) -> Result<(), Unavailable> {
    if status == ffi::dnnl_success {
        Ok(())
    } else {
        Err(Unavailable::Failed { what: what.into(), status: status as i32 })
    }
}

impl OneDnn {
    fn load(path: &str) -> Result<OneDnn, Unavailable> {
        let no_library = |e: &dyn std::fmt::Display| Unavailable::NoLibrary { library: path.into(), reason: e.to_string() };
        // SAFETY: loading runs the library's initialisers, which only set up oneDNN's and OpenMP's state.
        let library = unsafe { libloading::Library::new(path) }.map_err(|e| no_library(&e))?;
        // libdnnl is linked against libgomp; the symbol is found through its dependencies.
        // SAFETY: `omp_set_num_threads` has this signature in every OpenMP runtime.
        let omp_set_num_threads = unsafe { library.get::<unsafe extern "C" fn(i32)>(b"omp_set_num_threads\0") }.ok().map(|f| *f);
        // SAFETY: the bindings were generated from the header of the library they load; every symbol must be present.
        let lib = unsafe { ffi::DnnlLibrary::from_library(library) }.map_err(|e| no_library(&e))?;
        let mut engine: ffi::dnnl_engine_t = std::ptr::null_mut();
        // SAFETY: plain C calls with valid out-pointers.
        unsafe {
            check("engine creation", lib.dnnl_engine_create(&mut engine, ffi::dnnl_cpu, 0))?;
        }
        let version = unsafe { &*lib.dnnl_version() };
        let isa = unsafe { lib.dnnl_get_effective_cpu_isa() };
        let mut dnnl = OneDnn { lib, omp_set_num_threads, engine, description: String::new(), amx: false };
        // What decides is the kernel oneDNN would run, which honours ONEDNN_MAX_CPU_ISA and the kernel's
        // AMX permission (arch_prctl), not the CPUID flags alone.
        let hint = || match std::env::var("ONEDNN_MAX_CPU_ISA").or_else(|_| std::env::var("DNNL_MAX_CPU_ISA")) {
            Ok(v) => format!(", limited by ONEDNN_MAX_CPU_ISA={v}"),
            Err(_) => String::new(),
        };
        let implementation = match Primitive::new(&dnnl, Key { m: 32, n: 32, k: 32, a_rs: 32, a_cs: 1, b_rs: 32, b_cs: 1, ldd: 32, accumulate: false }) {
            Ok(p) => p.implementation.clone(),
            // Below AVX-512 (an AVX2 CPU, or one capped lower) oneDNN has no bf16 product at all: that is this
            // CPU, not oneDNN failing.
            Err(_) if isa != ffi::dnnl_cpu_isa_avx512_core_amx => {
                return Err(Unavailable::NoKernel { isa: isa_name(isa).into(), hint: hint() });
            }
            Err(e) => return Err(Unavailable::Failed { what: "a test bf16 product".into(), status: e.status }),
        };
        dnnl.description = format!("oneDNN {}.{}.{} {implementation}", version.major, version.minor, version.patch);
        dnnl.amx = isa == ffi::dnnl_cpu_isa_avx512_core_amx && implementation.contains("amx");
        Ok(dnnl)
    }

    /// `dst (m×n, row stride ldd) = [dst +] a · b` for bf16 `a (m×k)` and `b (k×n)` given by row and column
    /// strides (in elements), accumulating in f32.
    ///
    /// # Safety
    /// Every element the strides address must lie inside the allocation behind each pointer, and `dst` must
    /// not overlap `a` or `b`.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn matmul(&self, dst: *mut f32, ldd: usize, accumulate: bool, m: usize, n: usize, k: usize, a: *const u16, a_rs: usize, a_cs: usize, b: *const u16, b_rs: usize, b_cs: usize) -> Result<(), MatmulError> {
        let key = Key { m, n, k, a_rs, a_cs, b_rs, b_cs, ldd, accumulate };
        let fail = |what, status: ffi::dnnl_status_t| MatmulError { what, status: status as i32, m, n, k };
        THREAD.with(|cell| {
            let mut t = cell.borrow_mut();
            if t.stream.is_null() {
                if let Some(set) = self.omp_set_num_threads {
                    set(1);
                }
                let status = self.lib.dnnl_stream_create(&mut t.stream, self.engine, ffi::dnnl_stream_default_flags);
                if status != ffi::dnnl_success {
                    return Err(fail("stream creation", status));
                }
            }
            if !t.primitives.contains_key(&key) {
                if t.primitives.len() >= MAX_PRIMITIVES {
                    t.primitives.clear();
                }
                let p = Primitive::new(self, key).map_err(|e| MatmulError { m, n, k, ..e })?;
                t.primitives.insert(key, p);
            }
            let stream = t.stream;
            let p = &t.primitives[&key];
            let lib = &self.lib;
            for (mem, ptr) in [(p.a, a as *mut std::ffi::c_void), (p.b, b as *mut _), (p.dst, dst as *mut _)] {
                let status = lib.dnnl_memory_set_data_handle(mem, ptr);
                if status != ffi::dnnl_success {
                    return Err(fail("setting a buffer", status));
                }
            }
            let args = [
                ffi::dnnl_exec_arg_t { arg: ffi::DNNL_ARG_SRC as i32, memory: p.a },
                ffi::dnnl_exec_arg_t { arg: ffi::DNNL_ARG_WEIGHTS as i32, memory: p.b },
                ffi::dnnl_exec_arg_t { arg: ffi::DNNL_ARG_DST as i32, memory: p.dst },
            ];
            let status = lib.dnnl_primitive_execute(p.primitive, stream, args.len() as i32, args.as_ptr());
            if status != ffi::dnnl_success {
                return Err(fail("matmul", status));
            }
            let status = lib.dnnl_stream_wait(stream);
            if status != ffi::dnnl_success {
                return Err(fail("stream wait", status));
            }
            Ok(())
        })
    }
}

fn isa_name(isa: ffi::dnnl_cpu_isa_t) -> &'static str {
    match isa {
        ffi::dnnl_cpu_isa_avx512_core_amx => "avx512_core_amx",
        ffi::dnnl_cpu_isa_avx512_core_bf16 => "avx512_core_bf16",
        ffi::dnnl_cpu_isa_avx512_core_vnni => "avx512_core_vnni",
        ffi::dnnl_cpu_isa_avx512_core => "avx512_core",
        ffi::dnnl_cpu_isa_avx2_vnni => "avx2_vnni",
        ffi::dnnl_cpu_isa_avx2 => "avx2",
        ffi::dnnl_cpu_isa_avx => "avx",
        ffi::dnnl_cpu_isa_sse41 => "sse41",
        _ => "other",
    }
}

/// A product's shape and strides: what a primitive is specialised for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Key {
    m: usize,
    n: usize,
    k: usize,
    a_rs: usize,
    a_cs: usize,
    b_rs: usize,
    b_cs: usize,
    ldd: usize,
    accumulate: bool,
}

/// Primitives a thread keeps before starting over (a learner uses a few dozen shapes).
const MAX_PRIMITIVES: usize = 512;

/// A ready matmul primitive and the memory objects its buffers are swapped into at each call.
struct Primitive {
    lib: &'static ffi::DnnlLibrary,
    primitive: ffi::dnnl_primitive_t,
    a: ffi::dnnl_memory_t,
    b: ffi::dnnl_memory_t,
    dst: ffi::dnnl_memory_t,
    implementation: String,
}

impl Primitive {
    fn new(dnnl: &OneDnn, key: Key) -> Result<Primitive, MatmulError> {
        let Key { m, n, k, .. } = key;
        let fail = |what, status: ffi::dnnl_status_t| MatmulError { what, status: status as i32, m, n, k };
        let lib = &dnnl.lib;
        let md = |rows: usize, cols: usize, rs: usize, cs: usize, dt| -> Result<ffi::dnnl_memory_desc_t, MatmulError> {
            let mut d = ffi::dnnl_memory_desc_t::default();
            let dims: [i64; 12] = dims2(rows, cols);
            let strides: [i64; 12] = dims2(rs, cs);
            // SAFETY: valid out-pointer and arrays of DNNL_MAX_NDIMS entries.
            let status = unsafe { lib.dnnl_memory_desc_init_by_strides(&mut d, 2, dims.as_ptr(), dt, strides.as_ptr()) };
            if status != ffi::dnnl_success {
                return Err(fail("memory descriptor", status));
            }
            Ok(d)
        };
        let a_md = md(m, k, key.a_rs, key.a_cs, ffi::dnnl_bf16)?;
        let b_md = md(k, n, key.b_rs, key.b_cs, ffi::dnnl_bf16)?;
        let d_md = md(m, n, key.ldd, 1, ffi::dnnl_f32)?;
        // SAFETY: each handle is created here, checked, and destroyed on every path (Drop or below).
        unsafe {
            let mut desc = ffi::dnnl_matmul_desc_t::default();
            let status = lib.dnnl_matmul_desc_init(&mut desc, &a_md, &b_md, std::ptr::null(), &d_md);
            if status != ffi::dnnl_success {
                return Err(fail("matmul descriptor", status));
            }
            let mut attr: ffi::dnnl_primitive_attr_t = std::ptr::null_mut();
            let status = lib.dnnl_primitive_attr_create(&mut attr);
            if status != ffi::dnnl_success {
                return Err(fail("attributes", status));
            }
            let mut post_ops: ffi::dnnl_post_ops_t = std::ptr::null_mut();
            if key.accumulate {
                let mut status = lib.dnnl_post_ops_create(&mut post_ops);
                if status == ffi::dnnl_success {
                    status = lib.dnnl_post_ops_append_sum(post_ops, 1.0);
                }
                if status == ffi::dnnl_success {
                    status = lib.dnnl_primitive_attr_set_post_ops(attr, post_ops);
                }
                if status != ffi::dnnl_success {
                    lib.dnnl_post_ops_destroy(post_ops);
                    lib.dnnl_primitive_attr_destroy(attr);
                    return Err(fail("accumulation", status));
                }
            }
            let mut pd: ffi::dnnl_primitive_desc_t = std::ptr::null_mut();
            let status = lib.dnnl_primitive_desc_create(&mut pd, &desc as *const _ as ffi::const_dnnl_op_desc_t, attr, dnnl.engine, std::ptr::null());
            if !post_ops.is_null() {
                lib.dnnl_post_ops_destroy(post_ops);
            }
            lib.dnnl_primitive_attr_destroy(attr);
            if status != ffi::dnnl_success {
                return Err(fail("primitive descriptor", status));
            }
            let mut info: *const std::ffi::c_char = std::ptr::null();
            lib.dnnl_primitive_desc_query(pd, ffi::dnnl_query_impl_info_str, 0, &mut info as *mut _ as *mut std::ffi::c_void);
            let implementation = if info.is_null() { "unknown".to_string() } else { CStr::from_ptr(info).to_string_lossy().into_owned() };
            let mut primitive: ffi::dnnl_primitive_t = std::ptr::null_mut();
            let status = lib.dnnl_primitive_create(&mut primitive, pd);
            lib.dnnl_primitive_desc_destroy(pd);
            if status != ffi::dnnl_success {
                return Err(fail("primitive", status));
            }
            // The library outlives every thread's cache: it is only ever dropped at process exit.
            let lib: &'static ffi::DnnlLibrary = &*(lib as *const ffi::DnnlLibrary);
            let mut p = Primitive { lib, primitive, a: std::ptr::null_mut(), b: std::ptr::null_mut(), dst: std::ptr::null_mut(), implementation };
            for (mem, md) in [(&mut p.a, &a_md), (&mut p.b, &b_md), (&mut p.dst, &d_md)] {
                let status = lib.dnnl_memory_create(mem, md, dnnl.engine, std::ptr::null_mut());
                if status != ffi::dnnl_success {
                    return Err(fail("memory object", status));
                }
            }
            Ok(p)
        }
    }
}

fn dims2(a: usize, b: usize) -> [i64; 12] {
    let mut d = [0i64; 12];
    d[0] = a as i64;
    d[1] = b as i64;
    d
}

impl Drop for Primitive {
    fn drop(&mut self) {
        // SAFETY: handles created by this primitive, destroyed once; null handles are accepted by oneDNN.
        unsafe {
            for mem in [self.a, self.b, self.dst] {
                if !mem.is_null() {
                    self.lib.dnnl_memory_destroy(mem);
                }
            }
            if !self.primitive.is_null() {
                self.lib.dnnl_primitive_destroy(self.primitive);
            }
        }
    }
}

/// One thread's stream and primitives.
struct ThreadState {
    stream: ffi::dnnl_stream_t,
    primitives: HashMap<Key, Primitive>,
}

impl Drop for ThreadState {
    fn drop(&mut self) {
        self.primitives.clear();
        if let (false, Some(Ok(dnnl))) = (self.stream.is_null(), LOADED.get()) {
            // SAFETY: this thread's stream, created by `OneDnn::matmul`, no longer used.
            unsafe { dnnl.lib.dnnl_stream_destroy(self.stream) };
        }
    }
}

thread_local! {
    static THREAD: RefCell<ThreadState> = RefCell::new(ThreadState { stream: std::ptr::null_mut(), primitives: HashMap::new() });
}
