//! The session's memory: one block of f32 planned when the session is created and carved into the
//! network's buffers on every frame, without allocating.
//!
//! Buffers fall in two groups. Persistent ones live for the whole frame (features, pyramid, GRU state,
//! coordinates). Scratch ones live for one phase only — encoders, strip correlation, refinement — and
//! the three phases share one region sized for the largest.

use std::mem;

/// Every buffer starts on a 64-byte boundary relative to the arena start.
const ALIGN: usize = 16;

/// Hands out consecutive, disjoint pieces of a slice.
pub struct Carver<'a> {
    rest: &'a mut [f32],
}

impl<'a> Carver<'a> {
    pub fn new(memory: &'a mut [f32]) -> Carver<'a> {
        Carver { rest: memory }
    }

    pub fn take(&mut self, len: usize) -> &'a mut [f32] {
        let (piece, rest) = mem::take(&mut self.rest).split_at_mut(len.next_multiple_of(ALIGN));
        self.rest = rest;
        &mut piece[..len]
    }

    pub fn take_array<const N: usize>(&mut self, lens: [usize; N]) -> [&'a mut [f32]; N] {
        lens.map(|len| self.take(len))
    }

    pub fn rest(self) -> &'a mut [f32] {
        self.rest
    }
}

/// Elements `Carver::take` consumes for these lengths.
pub fn footprint(lens: &[usize]) -> usize {
    lens.iter().map(|len| len.next_multiple_of(ALIGN)).sum()
}
