//! The allocator settings a reconstruction runs under, for the processes that run one (`focusd
//! reconstruct`, the daemon's streams). A reconstruction allocates and frees buffers of
//! megabytes each, stage after stage (pyramids, luma planes, per-pixel maps). Left to glibc,
//! each is its own mapping (the daemon had pinned the mmap threshold low to keep its memory
//! flat), so every stage faults in and zeroes fresh pages, 4 KiB at a time: at 17 × 2736×2192
//! Mono8 that was a third of the time after the last frame. Here they come from the heap and
//! are reused within the reconstruction; [`return_freed_memory`] hands what is free back to the
//! system once it is over, so a long-running daemon stays flat between captures.

/// Large buffers from the heap, kept there when freed (no automatic trimming), for the next
/// stage to reuse. Process-wide; idempotent.
pub fn reuse_freed_buffers() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // glibc's largest mmap threshold on 64-bit targets (4 MiB × sizeof(long)): frames and
        // maps up to 32 MiB (a 6 Mpx f32 map is 24 MB) come from the heap.
        const MMAP_THRESHOLD_BYTES: libc::c_int = 32 << 20;
        for (param, value, name) in [
            (
                libc::M_MMAP_THRESHOLD,
                MMAP_THRESHOLD_BYTES,
                "M_MMAP_THRESHOLD",
            ),
            (libc::M_TRIM_THRESHOLD, libc::c_int::MAX, "M_TRIM_THRESHOLD"),
        ] {
            // SAFETY: mallopt only sets an allocator parameter; no memory is touched.
            if unsafe { libc::mallopt(param, value) } != 1 {
                tracing::debug!("mallopt({name}) refused; freed buffers go back to the system");
            }
        }
    }
}

/// Give the heap's free pages back to the system (every arena), once a reconstruction is over.
pub fn return_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free memory the allocator holds; nothing in use moves.
    unsafe {
        libc::malloc_trim(0);
    }
}
