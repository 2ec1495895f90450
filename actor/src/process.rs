//! Process set-up shared by the `actor` and `learner` binaries: logging,
//! the allocator settings and the thread default of Candle's pool. The only
//! `unsafe` outside the tensor crate (`cmappo-nn`): two calls that are sound
//! only while the process has one thread, which is why [`init_process`] must
//! run first in `main`.

/// Process set-up shared by the `actor` and `learner` binaries: logs to
/// stderr (`RUST_LOG`, default `info`; colours only on a terminal), and tensor operations on one thread
/// unless `RAYON_NUM_THREADS` says otherwise: for the small `grid` network one
/// thread per operation is several times faster than a thread pool fighting
/// over two cores, and the actor threads supply the parallelism.
///
/// Call it first thing in `main`, before any thread exists.
#[allow(unsafe_code)]
pub fn init_process() {
    keep_freed_memory();
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: documented to run first in main, while the process has a
        // single thread, so nothing reads the environment concurrently.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colours only on a terminal: container and CI logs stay greppable.
        .with_ansi(
            std::io::IsTerminal::is_terminal(&std::io::stderr())
                && std::env::var_os("NO_COLOR").is_none(),
        )
        .init();
}

/// Tensor ops allocate and free buffers of megabytes at every step. glibc's
/// defaults hand such blocks back to the kernel and map them afresh each
/// time (page faults were an eighth of a `grid` update); these settings keep
/// freed memory in the process for reuse: blocks up to 32 MiB come from the
/// heap, and the heap is trimmed only above 1 GiB of free space.
#[allow(unsafe_code)]
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called once,
    // at start-up, before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}
