//! The C allocator's settings for tensor work.
//!
//! Every burn-flex operation returns a fresh allocation, and a world-model update makes
//! thousands of them, many of several megabytes and some (the visual VAE's activations at
//! batch 512) of 30–70 MB. With glibc's defaults the free memory at the top of the heap is given
//! back to the system after such a tensor is dropped, and blocks above the mmap threshold
//! (at most 32 MiB) are mapped and unmapped each time: the next tensor then faults every page in
//! again, zeroed by the kernel. Keeping freed memory in the process removes that. Measured on
//! this project's 2-core machine:
//! - heap top never trimmed, 32 MiB mmap threshold (a world-model update at the cpu shape,
//!   both modules, 3 updates): system time 6.5–7.0 s → 1.7–2.0 s, wall 32.8 s → 27.3 s;
//! - then no mmap at all (`bench world-model target-both-k2 --parts train`, two alternated
//!   pairs): gradient step 3.57–3.88 s → 2.90–2.94 s, system time 3.1 → 1.7–2.0 s, peak
//!   resident size 1.51 → 1.69 GB.
//!
//! The price is that the resident size stays near its peak. Only the main arena is affected:
//! glibc still maps blocks too large for a worker thread's arena, and falls back to mapping
//! wherever the heap cannot grow.

/// Keeps freed memory for reuse (see the module doc). Call once, early; a no-op where the C
/// library is not glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called before the threads that
    // allocate tensors exist.
    unsafe {
        // Every block from the heap, where it is reused once freed.
        libc::mallopt(libc::M_MMAP_MAX, 0);
        // Never give the heap's free top back, and grow it in large steps.
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

/// `len` floats of unspecified value, for an output every float of which its kernel writes:
/// `vec![0.0; len]` zeroes the block first, and with [`keep_freed_memory`] a reused block is
/// zeroed by `memset` on the calling thread, before the kernel's threads start. A world-model
/// update at batch 512 allocates about 1 GB of such outputs (the visual VAE's activations and
/// their gradients), zeroed on one core while the other waited.
///
/// # Safety
/// The caller writes every float before any is read.
#[allow(clippy::uninit_vec)]
pub(crate) unsafe fn uninit_f32(len: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(len);
    // SAFETY: the capacity holds `len` floats; the caller writes them before reading them.
    unsafe { v.set_len(len) };
    v
}
