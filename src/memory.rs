//! The allocator settings a reconstruction runs under, for the processes that run one (`focusd
//! reconstruct`, the daemon's streams). A reconstruction allocates and frees buffers of
//! megabytes each, stage after stage (pyramids, luma planes, per-pixel maps). Mapped one by
//! one and unmapped on free, every stage faults in and zeroes fresh pages, 4 KiB at a time: at
//! 17 × 2736×2192 Mono8 that was a third of the time after a capture's last frame. Taken from
//! the heap and kept there when freed, they are reused by the next stage: a one-shot process
//! runs that way ([`reuse_freed_buffers`]). The daemon, which must stay flat over thousands of
//! captures, maps its large buffers afresh and trims after each capture ([`return_at_once`],
//! [`return_freed_memory`]): run the one-shot way, its 30-capture soak grew by 20.6 % in CI.

/// Large buffers from the heap, kept there when freed (no automatic trimming), for the next
/// stage to reuse. Process-wide.
pub fn reuse_freed_buffers() {
    // glibc's largest mmap threshold on 64-bit targets (4 MiB × sizeof(long)): frames and maps
    // up to 32 MiB (a 6 Mpx f32 map is 24 MB) come from the heap.
    set(32 << 20, i32::MAX);
}

/// Buffers of 256 KiB or more mapped on their own and unmapped when freed, the heap trimmed at
/// glibc's default (128 KiB): what is freed goes back at once. Without it glibc raises its mmap
/// threshold after the first large free and a long-running daemon keeps every capture's
/// high-water mark (a 30-capture soak: +21 % RSS after warm-up). Process-wide.
pub fn return_at_once() {
    set(256 << 10, 128 << 10);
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
