//! The engine's thread policy.
//!
//! candle's CPU backend asks rayon for every thread on every op; on the tiny
//! matrices of RL policies the synchronisation costs more than the work (a
//! 4-120-84-2 MLP: 85 us per call at batch 1 with candle's default pool on 2
//! cores, 5.7 us on one thread), and splitting single kernels (gemm's rayon
//! mode, a GEMV column split) made the Nature CNN 1.5-2x slower on the
//! 2-core CI machine. So kernels run on one thread, candle's and rayon's
//! pools are held to one thread ([`init`]), and the engine parallelises at
//! a coarse grain instead: [`map_parts`] runs the independent row blocks of
//! one batch (a set's stacked policies, the cache-sized chunks of a
//! convolutional network, a set's views) on helper threads that spin
//! between calls (`engine::pool`), so a hand-over costs one atomic store
//! rather than a wake-up. Two kernel-level splits are left, for calls too
//! small to split by rows: the GEMV of a very wide layer at batch 1
//! (memory-bound: each core brings bandwidth), and a convolution of two or
//! more images, whose images are shared out (`engine::conv::rows`).
//!
//! Knobs, in order of precedence:
//! - `threads::set_max_threads(n)` (the CLI's `--threads`),
//! - the `LEGIBLE_THREADS` environment variable,
//! - otherwise the number of physical cores this process may use
//!   (`engine::machine::physical_cores`: SMT siblings count once), as
//!   onnxruntime's default.
//!
//! A cap is a ceiling, not a demand: work too small to pay for a hand-over
//! stays on the calling thread (a batch splits from 32 rows per thread, a
//! kernel from 2^18 multiply-adds per thread), so batch-1 latency of an MLP
//! is the same at any cap. On the 2-core CI machine `--threads 2` made the
//! C = 4 CartPole set 1.65x faster at B=64 (52.2 -> 31.7 us) and the tunnel
//! set 2.0x faster at B=64 (6.3 -> 3.1 ms); see the README. A server whose
//! HTTP tasks need a core, or several processes sharing a machine, may
//! want `--threads 1`.
//!
//! `LEGIBLE_MIN_WORK_PER_THREAD` (multiply-adds, default 2^18) sets how much
//! work each extra thread must get; `LEGIBLE_SPIN_US` (default 300) how
//! long a helper spins for the next call before it parks.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;

static MAX_THREADS: AtomicUsize = AtomicUsize::new(0);
static MIN_WORK: AtomicUsize = AtomicUsize::new(0);
static POOL: OnceLock<()> = OnceLock::new();

const DEFAULT_MIN_WORK_PER_THREAD: usize = 1 << 18;

fn env_usize(name: &str) -> Option<usize> {
    std::env::var(name).ok()?.trim().parse().ok().filter(|&n| n > 0)
}

/// Cap the threads one call may use (0 restores the default). Call it at
/// start-up, before other threads exist (see [`init`]).
pub fn set_max_threads(n: usize) {
    MAX_THREADS.store(n, Ordering::Relaxed);
    init();
}

/// The current cap.
pub fn max_threads() -> usize {
    match MAX_THREADS.load(Ordering::Relaxed) {
        0 => {
            let n = env_usize("LEGIBLE_THREADS").unwrap_or_else(super::machine::physical_cores);
            MAX_THREADS.store(n, Ordering::Relaxed);
            n
        }
        n => n,
    }
}

/// Multiply-adds each extra thread must get (`LEGIBLE_MIN_WORK_PER_THREAD`,
/// default 2^18): below it the hand-over costs more than it saves.
pub fn min_work_per_thread() -> usize {
    match MIN_WORK.load(Ordering::Relaxed) {
        0 => {
            let n = env_usize("LEGIBLE_MIN_WORK_PER_THREAD").unwrap_or(DEFAULT_MIN_WORK_PER_THREAD);
            MIN_WORK.store(n, Ordering::Relaxed);
            n
        }
        n => n,
    }
}

/// Keep candle's CPU ops and rayon's global pool on one thread (unless
/// `RAYON_NUM_THREADS` says otherwise): candle splits every op, however
/// small, across rayon's pool, and a parked rayon worker takes longer to
/// wake than such an op takes to run. The engine's own parallelism is
/// [`map_parts`]. Call at start-up, before other threads exist.
pub fn init() {
    POOL.get_or_init(|| {
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            std::env::set_var("RAYON_NUM_THREADS", "1");
        }
        // Fails only if the pool was already built elsewhere; then we keep it.
        let _ = rayon::ThreadPoolBuilder::new().num_threads(1).build_global();
    });
}

thread_local! {
    /// Set while this thread runs one part of [`map_parts`]: kernels inside
    /// it stay on their thread instead of splitting again.
    static IN_PART: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Marks this thread as running a part until dropped (also on a panic).
struct PartGuard;

impl PartGuard {
    fn enter() -> PartGuard {
        IN_PART.with(|p| p.set(true));
        PartGuard
    }
}

impl Drop for PartGuard {
    fn drop(&mut self) {
        IN_PART.with(|p| p.set(false));
    }
}

/// How many threads a kernel doing `work` multiply-adds should use.
pub(crate) fn threads_for(work: usize) -> usize {
    let max = max_threads();
    if max <= 1 || IN_PART.with(|p| p.get()) {
        return 1;
    }
    (work / min_work_per_thread()).clamp(1, max)
}

/// `f(0), ..., f(parts - 1)`, in order, spread over up to `max_threads`
/// threads when the whole job is `work` multiply-adds or more per extra
/// thread: the engine's coarse-grained parallelism (independent row
/// blocks of a batch), which pays one hand-over per call where splitting
/// every kernel pays one per kernel. The calling thread runs the first
/// share; helpers that spin between calls (`engine::pool`) run the rest.
pub fn map_parts<T: Send>(parts: usize, work: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let threads = threads_for(work).min(parts);
    if threads <= 1 {
        return (0..parts).map(f).collect();
    }
    let slots: Vec<std::sync::Mutex<Option<T>>> = (0..parts).map(|_| std::sync::Mutex::new(None)).collect();
    let pool = super::pool::Pool::global(max_threads() - 1);
    // Helpers run their parts at the caller's SIMD level (a test's
    // `simd::with_level` reaches them too).
    let level = super::simd::level();
    pool.run(parts, threads, &|i| {
        let _part = PartGuard::enter();
        let r = super::simd::run_at(level, || f(i));
        *slots[i].lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
    });
    slots
        .into_iter()
        .map(|s| {
            s.into_inner()
                .unwrap_or_else(|e| e.into_inner())
                .expect("every part ran")
        })
        .collect()
}

/// [`map_parts`] for parts that write their results themselves.
pub(crate) fn for_each_part(parts: usize, work: usize, f: impl Fn(usize) + Sync) {
    let threads = threads_for(work).min(parts);
    if threads <= 1 {
        return (0..parts).for_each(f);
    }
    let pool = super::pool::Pool::global(max_threads() - 1);
    let level = super::simd::level();
    pool.run(parts, threads, &|i| {
        let _part = PartGuard::enter();
        super::simd::run_at(level, || f(i));
    });
}
