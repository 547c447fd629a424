//! The engine's thread policy.
//!
//! candle's CPU backend asks rayon for every thread on every op; on the tiny
//! matrices of RL policies the synchronisation costs more than the work (a
//! 4-120-84-2 MLP: 85 us per call at batch 1 with candle's default pool on 2
//! cores, 5.7 us on one thread). So legible decides per kernel, from the
//! amount of work, whether to split it across threads at all, and never uses
//! more than `max_threads`.
//!
//! Knobs, in order of precedence:
//! - `threads::set_max_threads(n)` (the CLI's `--threads`),
//! - the `LEGIBLE_THREADS` environment variable,
//! - otherwise 1.
//!
//! The default is one thread because that is what measured fastest here:
//! on the 2-core CI machine, splitting kernels across both cores (gemm's
//! rayon mode, or the GEMV column split) made the Nature CNN 1.5-2x slower
//! (B=1: 676 us against 455; B=256: 105 ms against 54) and the CartPole MLP
//! at B=256 1.6x slower, while onnxruntime gains from its second thread.
//! Until kernels parallelise at a coarser grain (images, batch rows) and on
//! a pool that does not pay a wake-up per call, more threads are opt-in.
//!
//! `LEGIBLE_MIN_WORK_PER_THREAD` (multiply-adds, default 2^18) sets how much
//! work each extra thread must get. A server that runs many requests at once
//! should set max threads to 1 so parallelism comes from batching across
//! requests rather than from splitting tiny ops.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;

static MAX_THREADS: AtomicUsize = AtomicUsize::new(0);
static MIN_WORK: AtomicUsize = AtomicUsize::new(0);
static POOL: OnceLock<()> = OnceLock::new();

const DEFAULT_MIN_WORK_PER_THREAD: usize = 1 << 18;

fn env_usize(name: &str) -> Option<usize> {
    std::env::var(name).ok()?.trim().parse().ok().filter(|&n| n > 0)
}

/// Cap the threads any one kernel may use (0 restores the default). Call
/// it at start-up, before other threads exist: it also sets
/// `RAYON_NUM_THREADS` (if unset) so that candle's own pools follow the cap.
pub fn set_max_threads(n: usize) {
    MAX_THREADS.store(n, Ordering::Relaxed);
    init();
}

/// The current cap.
pub fn max_threads() -> usize {
    match MAX_THREADS.load(Ordering::Relaxed) {
        0 => {
            let n = env_usize("LEGIBLE_THREADS").unwrap_or(1);
            MAX_THREADS.store(n, Ordering::Relaxed);
            n
        }
        n => n,
    }
}

fn min_work_per_thread() -> usize {
    match MIN_WORK.load(Ordering::Relaxed) {
        0 => {
            let n = env_usize("LEGIBLE_MIN_WORK_PER_THREAD").unwrap_or(DEFAULT_MIN_WORK_PER_THREAD);
            MIN_WORK.store(n, Ordering::Relaxed);
            n
        }
        n => n,
    }
}

/// Size rayon's global pool (used by gemm and by candle's CPU ops) to the
/// cap, once. Later calls only change the per-kernel cap.
pub fn init() {
    POOL.get_or_init(|| {
        let n = max_threads();
        // candle sizes its own CPU pools from RAYON_NUM_THREADS; keep them
        // within the cap too. Set once, before the pools start.
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        }
        // Fails only if the pool was already built elsewhere; then we keep it.
        let _ = rayon::ThreadPoolBuilder::new().num_threads(n).build_global();
    });
}

/// How many threads a kernel doing `work` multiply-adds should use.
pub fn threads_for(work: usize) -> usize {
    let max = max_threads();
    if max <= 1 {
        return 1;
    }
    (work / min_work_per_thread()).clamp(1, max)
}

/// The same decision in the `gemm` crate's terms.
pub fn gemm_parallelism(work: usize) -> gemm::Parallelism {
    match threads_for(work) {
        1 => gemm::Parallelism::None,
        n => {
            init();
            gemm::Parallelism::Rayon(n)
        }
    }
}
