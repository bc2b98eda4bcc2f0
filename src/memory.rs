//! The allocator settings a reconstruction runs under, for the processes that run one (`focusd
//! reconstruct`, the daemon's streams). A reconstruction allocates and frees buffers of
//! megabytes each, stage after stage (pyramids, luma planes, per-pixel maps). Mapped one by
//! one and unmapped on free, every stage faults in and zeroes fresh pages, 4 KiB at a time: at
//! 17 × 2736×2192 Mono8 that was a third of the time after a capture's last frame. Taken from
//! the heap and kept there when freed, they are reused by the next stage: a one-shot process
//! runs that way ([`reuse_freed_buffers`]). The daemon, which must stay flat over thousands of
//! captures, takes them from the heap too and keeps what a capture frees only while that
//! capture's reconstruction runs; then glibc trims as it frees again, and every arena is
//! trimmed ([`reuse_within_capture`], [`return_freed_memory`]). With no automatic trimming at
//! all its 30-capture soak grew by 15–21 % after warm-up (what other threads free between
//! captures stayed), and with every large buffer a fresh mapping each stage faulted its
//! buffers in anew.

/// Large buffers from the heap, kept there when freed (no automatic trimming), for the next
/// stage to reuse. Process-wide.
pub fn reuse_freed_buffers() {
    // glibc's largest mmap threshold on 64-bit targets (4 MiB × sizeof(long)): frames and maps
    // up to 32 MiB (a 6 Mpx f32 map is 24 MB) come from the heap.
    set(32 << 20, i32::MAX);
}

/// Large buffers from the heap (up to 32 MiB, as [`reuse_freed_buffers`]) and, while a
/// capture's reconstruction holds the returned guard, kept there when freed, so that its stages
/// reuse each other's pages. When the last guard drops, glibc trims the heap's top again as it
/// is freed (its default threshold, 128 KiB) and every arena's free pages go back to the system
/// at once ([`return_freed_memory`]), so what one capture freed is not kept for the next.
/// Before, the top was trimmed during the capture too, and each stage's freed maps at the top
/// went back to the system for the next stage to fault in again. Measured (alternating runs):
/// after the last frame in memory (`examples/stream_finish_cost`, 17 × 1024×768 RGB, medians of
/// 9) 0.18–0.20 → 0.12–0.13 s, as fast as a one-shot process; through the daemon on the sim rig
/// (tabletop, 17 frames, two blocks of 7 captures per build) median 0.52–0.55 → 0.42–0.46 s; the
/// 30- and 60-capture soaks +1.5 and +1.7 % after warm-up. Process-wide.
#[must_use = "the heap keeps freed buffers only while the guard lives"]
pub fn reuse_within_capture() -> CaptureHeap {
    if lock_holds().take() {
        set(32 << 20, i32::MAX);
    }
    CaptureHeap { _private: () }
}

/// While one lives, the heap keeps what is freed ([`reuse_within_capture`]).
pub struct CaptureHeap {
    _private: (),
}

impl Drop for CaptureHeap {
    fn drop(&mut self) {
        if lock_holds().release() {
            set(32 << 20, 128 << 10);
            return_freed_memory();
        }
    }
}

/// How many captures hold the heap (streams overlap when the pool has several slots): the
/// first to take it and the last to let go change the settings.
struct Holds(usize);

impl Holds {
    /// Whether this is the first hold.
    fn take(&mut self) -> bool {
        self.0 += 1;
        self.0 == 1
    }

    /// Whether this was the last hold.
    fn release(&mut self) -> bool {
        self.0 = self.0.saturating_sub(1);
        self.0 == 0
    }
}

fn lock_holds() -> std::sync::MutexGuard<'static, Holds> {
    static HOLDS: std::sync::Mutex<Holds> = std::sync::Mutex::new(Holds(0));
    // The count stays right whatever a panicking holder did: take it back from a poisoned lock.
    HOLDS
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Give the heap's free pages back to the system (every arena).
pub fn return_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free memory the allocator holds; nothing in use moves.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// glibc's mmap and trim thresholds (bytes).
fn set(mmap_threshold: i32, trim_threshold: i32) {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    for (param, value, name) in [
        (libc::M_MMAP_THRESHOLD, mmap_threshold, "M_MMAP_THRESHOLD"),
        (libc::M_TRIM_THRESHOLD, trim_threshold, "M_TRIM_THRESHOLD"),
    ] {
        // SAFETY: mallopt only sets an allocator parameter; no memory is touched.
        if unsafe { libc::mallopt(param, value) } != 1 {
            tracing::debug!("mallopt({name}, {value}) refused");
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let _ = (mmap_threshold, trim_threshold);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_hold_takes_the_heap_and_the_last_lets_it_go() {
        let mut h = Holds(0);
        assert!(h.take(), "the first capture sets the heap");
        assert!(!h.take(), "a second one finds it set");
        assert!(!h.release(), "one capture still holds it");
        assert!(h.release(), "the last one lets it go");
        assert!(h.take(), "and the next capture sets it again");
    }
}
