//! Custom CPU ops for Candle: the blocked im2col convolution and its
//! gradients, the goal network's layer norm and attention, the direct AVX-512 / AVX2 loops for 16- and 32-channel layers,
//! fully connected layers as one op each, the GEMM wrapper, the vector
//! kernels and the op-level thread pool. Every `unsafe` of the tensor code
//! lives in this module tree (`matmul`, `kernels`, `direct`), each block with
//! a SAFETY comment and behind checked bounds.

pub mod attn;
pub mod conv;
pub mod dense;
pub mod direct;
pub mod geom;
pub mod kernels;
pub mod matmul;
pub mod par;
pub mod path;
pub mod relu;
pub mod vi;
