//! The arithmetic, below every learner: layers and MLPs built on candle `Var`s ([`nets`]), their forward and
//! backward on slices ([`kernels`]), traced forwards and hand-written backwards with the gradients they write
//! ([`backprop`], [`grads`]), graph-free inference in cache-sized blocks ([`inference`]), and every matrix
//! product, f32 or bf16, through one seam ([`matmul`], with oneDNN's bf16 kernels in [`onednn`]). It knows
//! nothing of the learners or their losses.

pub mod backprop;
pub mod grads;
pub mod inference;
pub mod kernels;
pub mod matmul;
pub mod nets;
pub mod onednn;
