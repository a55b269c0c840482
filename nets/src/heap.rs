//! How a training process's heap keeps the memory an update frees.
//!
//! One update allocates and frees hundreds of tensors, up to a few MB each. With glibc's
//! defaults the heap gives freed memory at its top back to the kernel (`M_TRIM_THRESHOLD`,
//! 128 KiB, and per-thread arenas likewise), so the next update faults the same pages in
//! again, zeroed, page by page: about 5 % of an update's samples were in the kernel's fault
//! path, and the update of the MuJoCo preset's networks (batch 256) took 29 ms instead of 24
//! on 2 cores (`apex bench update --bn --dense`, interleaved with `GLIBC_TUNABLES` set to the
//! values below). Keeping it costs nothing a run would not hold again at its next update: the
//! heap stays at the size of one update's peak.

/// Free memory kept at the top of a heap before any is returned: 1 GiB.
const TRIM_THRESHOLD: i32 = 1 << 30;
/// Extra memory taken each time a heap grows: 64 MiB.
const TOP_PAD: i32 = 64 << 20;
/// Blocks from this size up are mapped on their own (and unmapped when freed): 32 MiB, glibc's
/// largest, so that tensors stay in the heap; setting it also stops glibc from moving it.
const MMAP_THRESHOLD: i32 = 32 << 20;

/// Sets the process's heap to keep freed memory for the next update (once; later calls only
/// report). `false` where glibc refused a setting or the process does not use glibc's malloc.
pub fn keep_freed_memory() -> bool {
    static SET: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *SET.get_or_init(set)
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn set() -> bool {
    let settings = [
        (libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD),
        (libc::M_TOP_PAD, TOP_PAD),
        (libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD),
    ];
    // SAFETY: mallopt only changes malloc's tuning parameters; it is thread-safe.
    settings
        .iter()
        .all(|&(param, value)| unsafe { libc::mallopt(param, value) } == 1)
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn set() -> bool {
    false
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_every_setting() {
        assert!(super::keep_freed_memory());
        assert!(super::keep_freed_memory());
    }
}
