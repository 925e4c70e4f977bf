//! Numeric kernels. They take slices and `Layout`s, never model objects, and each compute-bound kernel
//! has a scalar reference beside its AVX2 and AVX-512 versions, selected by an `IsaToken` (which only a
//! CPU check makes). `element`, `isa` and `shape` are the bottom layer and import nothing else of the
//! crate; see ARCHITECTURE.md for the order of the rest.

pub mod conv;
pub mod dot;
pub mod dotconv;
pub mod element;
pub mod fastmath;
pub mod isa;
pub mod layout;
pub mod microkernel;
pub mod ops;
pub mod qdot;
pub mod qpack;
pub mod qtile;
pub mod qwinograd;
pub mod requant;
pub mod sample;
pub mod shape;
pub mod simd;
pub mod winograd;

pub use conv::{conv2d_rows, PackedConv};
pub use element::{Element, Pod, Quant};
pub use isa::{Isa, IsaToken};
pub use layout::Layout;
pub use shape::ConvShape;

/// A deterministic pseudo-random sequence in [-1, 1) for unit tests (xorshift).
#[cfg(test)]
pub(crate) fn noise(seed: u64, len: usize) -> Vec<f32> {
    let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}
