//! The process allocator's policy for large buffers.
//!
//! A forward pass allocates its intermediates afresh (a batch of 64
//! tunnel states makes a 2.9 MB conv output). glibc serves blocks over
//! 128 KiB with `mmap` and gives them back with `munmap` on free, and trims
//! the heap top past 128 KiB, so every call faulted its pages in again:
//! page faults were 4-5% of a profile and the tunnel-like fixture at batch
//! 64 took 4.1-4.3 ms against 3.4-3.6 ms with freed memory kept.
//! [`keep_freed_memory`] raises both thresholds, as a long-running server
//! wants; resident memory then stays at the peak of what was in use.

/// Blocks up to this size come from the heap and are reused.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD: i32 = 64 << 20;
/// Free memory at the heap top kept up to this size.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_THRESHOLD: i32 = 256 << 20;

/// Keep freed buffers for reuse instead of returning them to the OS
/// (glibc only; elsewhere nothing). Leaves glibc alone when the user set
/// its own tunables (`MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_`,
/// or `GLIBC_TUNABLES`). The `legible` binary calls it at start-up.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let user_set = [
            "MALLOC_MMAP_THRESHOLD_",
            "MALLOC_TRIM_THRESHOLD_",
            "GLIBC_TUNABLES",
        ]
        .iter()
        .any(|v| std::env::var_os(v).is_some());
        if !user_set {
            // SAFETY: mallopt only sets allocator parameters; it is called
            // with valid options and values.
            unsafe {
                libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
                libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
            }
        }
    }
}
