//! Memory that loading a model used and no longer needs goes back to the operating system, so that a
//! process running a model holds its networks and arenas, not the file they were read from.

/// Returns the heap's free pages to the OS. The allocator keeps freed blocks below its mmap threshold
/// for reuse: after loading, the decoded weight tensors and the build's temporaries (about 10 MiB).
pub fn trim_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only unmaps or advises away pages of free heap blocks; it takes the
    // allocator's own locks, so other threads may allocate meanwhile.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Drops the resident pages that lie wholly inside `bytes`, read-only data of the executable or
/// library file (the bundled model, about 16 MiB once parsed). Reading them again later faults the
/// same bytes back in from the file.
#[cfg_attr(not(target_os = "linux"), allow(unused_variables))]
pub fn release_static(bytes: &'static [u8]) {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: sysconf has no preconditions.
        let page = match unsafe { libc::sysconf(libc::_SC_PAGESIZE) } {
            p if p > 0 => p as usize,
            _ => return,
        };
        let start = (bytes.as_ptr() as usize).next_multiple_of(page);
        let end = (bytes.as_ptr() as usize + bytes.len()) / page * page;
        if end > start {
            // SAFETY: [start, end) is whole pages inside `bytes`, a static that nothing writes, mapped
            // privately from a file: MADV_DONTNEED on such pages only drops them from this process's
            // memory, and their contents stay the file's, so every later read sees the same bytes.
            unsafe {
                libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_DONTNEED);
            }
        }
    }
}
