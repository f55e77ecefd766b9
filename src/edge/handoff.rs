//! Newest-value-wins handoff between the edge agent's cycle thread and its async gRPC side,
//! without locks: a sequence lock over atomics (safe Rust, no `unsafe`).
//!
//! The writer (one thread) never waits: it marks the value it is writing, stores the words into
//! the buffer readers are not using, then publishes. A reader copies the newest buffer and checks
//! the mark, so it always gets one whole value and never a mix of two, and it never waits for a
//! writer: every wait on the cycle thread is bounded ([`MAX_READ_TRIES`]). Values are fixed
//! arrays of `u64` words; the typed wrappers ([`crate::edge`]) encode their fields into them (f64
//! by bit pattern).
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

/// How often a read retries when the writer overtook it twice, before it gives up (and the
/// caller keeps what it had: a counted miss, never a wait).
pub const MAX_READ_TRIES: u32 = 8;

/// One slot holding the newest of a stream of `N`-word values.
///
/// Two buffers: value v lives in `buffers[v % 2]`, so the writer fills the buffer readers are not
/// using. A reader is never held up by a write in flight — not even one whose thread was
/// preempted halfway through by the real-time cycle thread on its own CPU, which with one buffer
/// would spin for ever — and retries only when the writer finished one value and began the next
/// during its read; after [`MAX_READ_TRIES`] such overtakes it returns `None` and counts it.
#[derive(Debug)]
pub struct Latest<const N: usize> {
    /// Values published so far (the newest is `buffers[published % 2]`).
    published: AtomicU64,
    /// The value being written (or last written): at most `published + 1`.
    writing: AtomicU64,
    buffers: [[AtomicU64; N]; 2],
    /// Reads that gave up after [`MAX_READ_TRIES`].
    overtaken: AtomicU64,
}

impl<const N: usize> Default for Latest<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> Latest<N> {
    pub fn new() -> Self {
        Self {
            published: AtomicU64::new(0),
            writing: AtomicU64::new(0),
            buffers: std::array::from_fn(|_| std::array::from_fn(|_| AtomicU64::new(0))),
            overtaken: AtomicU64::new(0),
        }
    }

    /// Replaces the value. Only one thread may publish to a slot.
    pub fn publish(&self, value: &[u64; N]) {
        self.publish_with(value, || {});
    }

    /// `publish`, calling `midway` after half the words are stored (tests hold a writer there).
    fn publish_with(&self, value: &[u64; N], midway: impl FnOnce()) {
        let v = self.published.load(Ordering::Relaxed).wrapping_add(1);
        self.writing.store(v, Ordering::Relaxed);
        // The mark must be visible before any new word is.
        fence(Ordering::Release);
        let buffer = &self.buffers[(v % 2) as usize];
        let mut midway = Some(midway);
        for (i, (w, x)) in buffer.iter().zip(value).enumerate() {
            if i == N / 2 {
                if let Some(f) = midway.take() {
                    f();
                }
            }
            w.store(*x, Ordering::Relaxed);
        }
        self.published.store(v, Ordering::Release);
    }

    /// The newest value and its version (1 for the first published value, then 2, 3, …), or
    /// `None` before the first — and `None` when the writer overtook this read
    /// [`MAX_READ_TRIES`] times (counted in [`Latest::overtaken`]): the caller keeps what it had.
    pub fn read(&self) -> Option<(u64, [u64; N])> {
        for _ in 0..MAX_READ_TRIES {
            let v = self.published.load(Ordering::Acquire);
            if v == 0 {
                return None;
            }
            let buffer = &self.buffers[(v % 2) as usize];
            let words = std::array::from_fn(|i| buffer[i].load(Ordering::Relaxed));
            // The words must be read before the mark is checked.
            fence(Ordering::Acquire);
            // Writes of v + 1 go to the other buffer; only a write of v + 2 or later touches ours.
            if self.writing.load(Ordering::Relaxed) <= v.wrapping_add(1) {
                return Some((v, words));
            }
            std::hint::spin_loop();
        }
        self.overtaken.fetch_add(1, Ordering::Relaxed);
        None
    }

    /// The version of the newest value (0 before the first); cheap, for "anything new?".
    pub fn version(&self) -> u64 {
        self.published.load(Ordering::Acquire)
    }

    /// Reads that gave up because the writer kept overtaking them.
    pub fn overtaken(&self) -> u64 {
        self.overtaken.load(Ordering::Relaxed)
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

    /// The writer is held halfway through a publish (as a real-time reader on its CPU would hold
    /// it): reads return the previous value at once, never a mix, never a wait.
    #[test]
    fn a_writer_held_mid_publish_never_blocks_a_reader() {
        let slot: Arc<Latest<16>> = Arc::new(Latest::new());
        slot.publish(&[1; 16]);
        let (at_midway, midway) = std::sync::mpsc::channel();
        let (release, released) = std::sync::mpsc::channel::<()>();
        let writer = {
            let slot = slot.clone();
            std::thread::spawn(move || {
                slot.publish_with(&[2; 16], || {
                    at_midway.send(()).unwrap();
                    released.recv().unwrap();
                });
            })
        };
        midway.recv().unwrap();
        // On another thread with a deadline, so a reader that waits fails the test, not hangs it.
        let (done, reads) = std::sync::mpsc::channel();
        let reader = slot.clone();
        std::thread::spawn(move || {
            let seen: Vec<_> = (0..1000).map(|_| reader.read()).collect();
            let _ = done.send(seen);
        });
        let seen = reads
            .recv_timeout(std::time::Duration::from_secs(60))
            .expect("a reader waited for the held writer");
        assert!(seen.iter().all(|r| *r == Some((1, [1; 16]))));
        assert_eq!(slot.overtaken(), 0);
        release.send(()).unwrap();
        writer.join().unwrap();
        assert_eq!(slot.read(), Some((2, [2; 16])));
    }
}
