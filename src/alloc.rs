//! The C allocator's settings for tensor work.
//!
//! Every burn-flex operation returns a fresh allocation, and a world-model update makes
//! thousands of them, many of several megabytes. With glibc's defaults the free memory at the
//! top of the heap is given back to the system after such a tensor is dropped, and allocations
//! above the (dynamic) mmap threshold are mapped and unmapped each time: the next tensor then
//! faults every page in again, zeroed by the kernel. Keeping freed memory in the process
//! removes most of that. Measured on this project's 2-core machine (a world-model update at the
//! cpu shape, both modules, 3 updates): system time 6.5–7.0 s → 1.7–2.0 s, wall 32.8 s → 27.3 s.
//! The price is that the resident size stays near its peak.

/// Keeps freed memory for reuse (see the module doc). Call once, early; a no-op where the C
/// library is not glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called before the threads that
    // allocate tensors exist.
    unsafe {
        // The largest threshold glibc accepts (half its 64 MiB heap size): blocks below it
        // come from the heap and are reused, and the threshold stops moving.
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        // Never give the heap's free top back, and grow it in large steps.
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}
