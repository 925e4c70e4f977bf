//! The session's memory: one block planned when the session is created and carved into the network's
//! typed buffers on every frame, without allocating.
//!
//! Buffers fall in two groups. Persistent ones live for the whole frame (the features of both frames).
//! The others live for one phase or from one phase on — the encoders' scratch, then the pyramid's
//! pooled levels, the refinement's state (strips, coordinates, GRU state and input) and scratch — and
//! share one region sized for the larger phase.

use std::mem;

/// Every buffer starts on a 64-byte boundary relative to the arena start (in 4-byte words).
const ALIGN_WORDS: usize = 16;

pub use crate::kernels::Pod;

/// Words (`f32` slots of the arena) that `len` elements of `E` occupy, rounded up to the alignment.
pub const fn words<E: Pod>(len: usize) -> usize {
    (len * mem::size_of::<E>())
        .div_ceil(4)
        .next_multiple_of(ALIGN_WORDS)
}

/// Hands out consecutive, disjoint, typed pieces of a slice of words.
pub struct Carver<'a> {
    rest: &'a mut [f32],
}

impl<'a> Carver<'a> {
    pub fn new(memory: &'a mut [f32]) -> Carver<'a> {
        Carver { rest: memory }
    }

    pub fn take<E: Pod>(&mut self, len: usize) -> &'a mut [E] {
        const { assert!(mem::align_of::<E>() <= 4) };
        let (piece, rest) = mem::take(&mut self.rest).split_at_mut(words::<E>(len));
        self.rest = rest;
        // SAFETY: `piece` is exclusively borrowed for 'a, large enough for `len` elements, aligned for
        // `E` (alignment ≤ 4), and any bit pattern is a valid `E` (`Pod`).
        unsafe { std::slice::from_raw_parts_mut(piece.as_mut_ptr().cast::<E>(), len) }
    }

    pub fn take_array<E: Pod, const N: usize>(&mut self, lens: [usize; N]) -> [&'a mut [E]; N] {
        lens.map(|len| self.take(len))
    }

    pub fn rest(self) -> &'a mut [f32] {
        self.rest
    }
}

/// Words `Carver::take::<E>` consumes for these lengths.
pub fn footprint<E: Pod>(lens: &[usize]) -> usize {
    lens.iter().map(|&len| words::<E>(len)).sum()
}
