//! Newest-value-wins handoff between the edge agent's cycle thread and its async gRPC side,
//! without locks: a sequence lock over atomics (safe Rust, no `unsafe`).
//!
//! The writer (one thread) never waits: it bumps the sequence to odd, stores the words, bumps it
//! to even. A reader copies the words and retries if the sequence moved meanwhile, so it always
//! gets one whole value and never a mix of two; it only ever retries while a write is in flight
//! (a few hundred nanoseconds, once per cycle). Values are fixed arrays of `u64` words; the typed
//! wrappers ([`crate::edge`]) encode their fields into them (f64 by bit pattern).
//!
//! ```
//! use torqued::edge::handoff::Latest;
//! let slot: Latest<2> = Latest::new();
//! assert_eq!(slot.read(), None);
//! slot.publish(&[7, 1.5f64.to_bits()]);
//! let (version, words) = slot.read().unwrap();
//! assert_eq!((version, words[0], f64::from_bits(words[1])), (1, 7, 1.5));
//! ```

use std::sync::atomic::{fence, AtomicU64, Ordering};

/// One slot holding the newest of a stream of `N`-word values.
#[derive(Debug)]
pub struct Latest<const N: usize> {
    /// Twice the number of published values, plus one while a write is in flight.
    seq: AtomicU64,
    words: [AtomicU64; N],
}

impl<const N: usize> Default for Latest<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> Latest<N> {
    pub fn new() -> Self {
        Self {
            seq: AtomicU64::new(0),
            words: std::array::from_fn(|_| AtomicU64::new(0)),
        }
    }

    /// Replaces the value. Only one thread may publish to a slot.
    pub fn publish(&self, value: &[u64; N]) {
        let s = self.seq.load(Ordering::Relaxed);
        self.seq.store(s.wrapping_add(1), Ordering::Relaxed);
        // The odd sequence must be visible before any new word is.
        fence(Ordering::Release);
        for (w, v) in self.words.iter().zip(value) {
            w.store(*v, Ordering::Relaxed);
        }
        self.seq.store(s.wrapping_add(2), Ordering::Release);
    }

    /// The newest value and its version (1 for the first published value, then 2, 3, …), or
    /// `None` before the first.
    pub fn read(&self) -> Option<(u64, [u64; N])> {
        loop {
            let before = self.seq.load(Ordering::Acquire);
            if before == 0 {
                return None;
            }
            if before % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let words = std::array::from_fn(|i| self.words[i].load(Ordering::Relaxed));
            // The words must be read before the sequence is checked again.
            fence(Ordering::Acquire);
            if self.seq.load(Ordering::Relaxed) == before {
                return Some((before / 2, words));
            }
        }
    }

    /// The version of the newest value (0 before the first); cheap, for "anything new?".
    pub fn version(&self) -> u64 {
        self.seq.load(Ordering::Acquire) / 2
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn a_reader_never_sees_a_torn_value() {
        // Every published value has all words equal; a torn read would mix two of them.
        let slot: Arc<Latest<16>> = Arc::new(Latest::new());
        let writer = {
            let slot = slot.clone();
            std::thread::spawn(move || {
                for k in 1..=200_000u64 {
                    slot.publish(&[k; 16]);
                }
            })
        };
        let mut last = 0;
        let mut reads = 0u64;
        while !writer.is_finished() || reads == 0 {
            if let Some((version, w)) = slot.read() {
                assert!(w.iter().all(|x| *x == w[0]), "torn: {w:?}");
                assert_eq!(version, w[0], "the version counts the values");
                assert!(w[0] >= last, "went back from {last} to {}", w[0]);
                last = w[0];
                reads += 1;
            }
        }
        writer.join().unwrap();
        assert_eq!(slot.read().unwrap().1[0], 200_000);
        assert_eq!(slot.version(), 200_000);
    }
}
