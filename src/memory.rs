//! The allocator settings a reconstruction runs under, for the processes that run one (`focusd
//! reconstruct`, the daemon's streams). A reconstruction allocates and frees buffers of
//! megabytes each, stage after stage (pyramids, luma planes, per-pixel maps). Mapped one by
//! one and unmapped on free, every stage faults in and zeroes fresh pages, 4 KiB at a time: at
//! 17 × 2736×2192 Mono8 that was a third of the time after a capture's last frame. Taken from
//! the heap and kept there when freed, they are reused by the next stage: a one-shot process
//! runs that way ([`reuse_freed_buffers`]). The daemon, which must stay flat over thousands of
//! captures, takes them from the heap too but lets glibc trim the heap's top as it frees, and
//! trims every arena after each capture ([`reuse_within_capture`], [`return_freed_memory`]):
//! without the automatic trimming its 30-capture soak grew by 15–21 % after warm-up, and with
//! every large buffer a fresh mapping each stage faulted its buffers in anew.

/// Large buffers from the heap, kept there when freed (no automatic trimming), for the next
/// stage to reuse. Process-wide.
pub fn reuse_freed_buffers() {
    // glibc's largest mmap threshold on 64-bit targets (4 MiB × sizeof(long)): frames and maps
    // up to 32 MiB (a 6 Mpx f32 map is 24 MB) come from the heap.
    set(32 << 20, i32::MAX);
}

/// Large buffers from the heap (up to 32 MiB, as [`reuse_freed_buffers`]), so that the stages
/// of one capture reuse each other's freed pages, and the heap's top trimmed as it is freed at
/// glibc's default threshold (128 KiB); with [`return_freed_memory`] after each capture nothing
/// of it is kept from one capture to the next. Measured against every buffer of 256 KiB or more
/// mapped on its own (the daemon's setting before): after the last frame, in memory
/// (`examples/stream_finish_cost`), 0.12–0.13 s against 0.17–0.24 s at 17 × 1024×768 RGB and
/// 0.77–0.87 s against 0.95–0.99 s at 17 × 2736×2192 Mono8; the 30-capture soak +1.5–2.0 %
/// after warm-up (+1.0 % over 120), at a lower RSS than with no automatic trimming (57 against
/// 75 MB, which grew by 14.8 %). Process-wide.
pub fn reuse_within_capture() {
    set(32 << 20, 128 << 10);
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
