//! `f32` buffers whose first element sits on a 64-byte (cache-line) boundary.
//!
//! The training step streams rows of the weights, activations and deltas through 32-byte AVX
//! loads. A `Vec<f32>` is only guaranteed 4-byte alignment, and the allocator hands large
//! buffers out at 16 bytes past a page, so half of those loads straddled two cache lines and
//! the structured step's sums ran at about a third of the core's load throughput. This buffer
//! over-allocates by one cache line and starts at the first aligned element: plain safe
//! indexing, no `unsafe`, the same values. Clones re-align (a cloned `Vec` may land anywhere).

use std::ops::{Deref, DerefMut};

/// Floats per cache line.
const LINE: usize = 16;

/// A zero-initialised, cache-line-aligned `f32` buffer of fixed length.
#[derive(Debug, Default)]
pub(crate) struct Aligned {
    data: Vec<f32>,
    start: usize,
    len: usize,
}

impl Aligned {
    /// `len` zeros.
    pub fn zeros(len: usize) -> Self {
        let data = vec![0.0f32; len + LINE];
        // f32 is 4-byte aligned, so the distance to the next line is a whole number of floats.
        let misaligned = (data.as_ptr() as usize % (LINE * 4)) / 4;
        let start = (LINE - misaligned) % LINE;
        Aligned { data, start, len }
    }

    /// A copy of `values`.
    pub fn from_slice(values: &[f32]) -> Self {
        let mut a = Aligned::zeros(values.len());
        a.copy_from_slice(values);
        a
    }
}

impl Clone for Aligned {
    fn clone(&self) -> Self {
        Aligned::from_slice(self)
    }
}

impl PartialEq for Aligned {
    fn eq(&self, other: &Self) -> bool {
        **self == **other
    }
}

impl Deref for Aligned {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.data[self.start..self.start + self.len]
    }
}

impl DerefMut for Aligned {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.data[self.start..self.start + self.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_buffer_and_its_clone_start_on_a_cache_line() {
        for len in [0usize, 1, 15, 16, 17, 1000, 64_000, 300_000] {
            let mut a = Aligned::zeros(len);
            assert_eq!(a.len(), len);
            assert_eq!(a.as_ptr() as usize % 64, 0, "len {len}");
            assert!(a.iter().all(|v| *v == 0.0));
            for (i, v) in a.iter_mut().enumerate() {
                *v = i as f32;
            }
            let b = a.clone();
            assert_eq!(b.as_ptr() as usize % 64, 0);
            assert_eq!(a, b);
        }
    }
}
