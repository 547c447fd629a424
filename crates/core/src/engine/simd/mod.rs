//! One SIMD abstraction for every kernel, and the one choice of level per
//! process.
//!
//! The kernels (`engine::dense`'s register tile, `engine::gemv`, the conv
//! paths built on them, the embedding conv, `engine::vmath`) are written
//! once, generic over [`Simd`]: a zero-sized token per instruction set
//! whose methods are the few primitive operations the kernels use (load,
//! store, broadcast, FMA, add, NaN-propagating max) over its lane width.
//! [`dispatch`] runs a [`WithSimd`] body under the token of the process's
//! level, inside a `#[target_feature]` function, so the primitives inline
//! into code compiled for that instruction set. A new instruction set is
//! one impl of [`Simd`] (`x86.rs`, `neon.rs`, `portable.rs`) and one arm of
//! [`dispatch`].
//!
//! The level is detected once ([`SimdLevel::detect`]) and can be lowered
//! with `LEGIBLE_SIMD=avx512|avx2|neon|portable` ([`init`]: an unknown
//! value, or a level this CPU lacks, is an [`Error::Argument`]). Tests run
//! a closure at every level the machine has ([`with_level`],
//! [`supported_levels`]), per call, so one `cargo test` on an AVX-512
//! machine covers the AVX2 and portable code too.

use std::cell::Cell;
use std::sync::OnceLock;

use crate::error::Error;

mod peak;
pub use peak::fma_peak_gflops;
mod portable;
pub use portable::Portable;
#[cfg(target_arch = "x86_64")]
mod x86;
#[cfg(target_arch = "x86_64")]
pub use x86::{Avx2, Avx512};
#[cfg(target_arch = "aarch64")]
mod neon;
#[cfg(target_arch = "aarch64")]
pub use neon::Neon;

/// An instruction-set level the kernels are compiled for, lowest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SimdLevel {
    /// Plain Rust over 4-lane arrays (what the compiler makes of them for
    /// the build's baseline): any CPU, and the same lane width as NEON.
    Portable,
    /// ARM NEON (aarch64), 4 lanes of 128 bits.
    Neon,
    /// x86-64-v3: AVX2 and FMA, 8 lanes (16 ymm registers).
    Avx2,
    /// AVX-512F (with AVX2 and FMA), 16 lanes (32 zmm registers).
    Avx512,
}

/// Every level, in [`SimdLevel`]'s order.
const ALL: [SimdLevel; 4] = [
    SimdLevel::Portable,
    SimdLevel::Neon,
    SimdLevel::Avx2,
    SimdLevel::Avx512,
];

impl SimdLevel {
    /// The name `LEGIBLE_SIMD` takes and the CLI prints (`avx512`, `avx2`,
    /// `neon`, `portable`).
    pub fn name(self) -> &'static str {
        match self {
            SimdLevel::Portable => "portable",
            SimdLevel::Neon => "neon",
            SimdLevel::Avx2 => "avx2",
            SimdLevel::Avx512 => "avx512",
        }
    }

    /// Whether this CPU can run the level.
    pub fn is_supported(self) -> bool {
        match self {
            SimdLevel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            SimdLevel::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            SimdLevel::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "aarch64")]
            SimdLevel::Neon => std::arch::is_aarch64_feature_detected!("neon"),
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }

    /// The highest level this CPU supports.
    pub fn detect() -> SimdLevel {
        ALL.into_iter()
            .rev()
            .find(|l| l.is_supported())
            .unwrap_or(SimdLevel::Portable)
    }

    /// The level named `name` (case-insensitive), if this CPU has it: an
    /// unknown name, or a level above what the CPU supports, is an error
    /// naming `LEGIBLE_SIMD`, the value and what this CPU supports.
    pub fn parse_supported(name: &str) -> Result<SimdLevel, Error> {
        let supported = || {
            supported_levels()
                .iter()
                .rev()
                .map(|l| l.name())
                .collect::<Vec<_>>()
                .join(", ")
        };
        let wanted = name.trim().to_ascii_lowercase();
        let Some(level) = ALL.into_iter().find(|l| l.name() == wanted) else {
            return Err(Error::Argument {
                arg: "LEGIBLE_SIMD".into(),
                reason: format!(
                    "unknown SIMD level '{name}' (one of avx512, avx2, neon, portable; this CPU supports {})",
                    supported()
                ),
            });
        };
        if !level.is_supported() {
            return Err(Error::Argument {
                arg: "LEGIBLE_SIMD".into(),
                reason: format!(
                    "this CPU does not support SIMD level '{}' (it supports {})",
                    level.name(),
                    supported()
                ),
            });
        }
        Ok(level)
    }
}

impl std::fmt::Display for SimdLevel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The levels this CPU supports, lowest first.
pub fn supported_levels() -> Vec<SimdLevel> {
    ALL.into_iter().filter(|l| l.is_supported()).collect()
}

/// The process's choice: `LEGIBLE_SIMD` if set (checked), else detected.
static PROCESS: OnceLock<Result<SimdLevel, String>> = OnceLock::new();

thread_local! {
    /// A per-thread override ([`with_level`]): how one test process runs a
    /// kernel at every level.
    static OVERRIDE: Cell<Option<SimdLevel>> = const { Cell::new(None) };
}

fn process_choice() -> &'static Result<SimdLevel, String> {
    PROCESS.get_or_init(|| match std::env::var("LEGIBLE_SIMD") {
        Ok(v) if !v.trim().is_empty() => SimdLevel::parse_supported(&v).map_err(|e| match e {
            Error::Argument { reason, .. } => reason,
            other => other.to_string(),
        }),
        _ => Ok(SimdLevel::detect()),
    })
}

/// Settle the process's level now: `LEGIBLE_SIMD` (checked) or the
/// detected one. The binary calls it at start-up so that a bad value is a
/// user error (exit 2) before anything loads; library users may too. If
/// nobody calls it, the first kernel settles it, and a bad `LEGIBLE_SIMD`
/// then falls back to the detected level (a kernel cannot fail).
pub fn init() -> Result<SimdLevel, Error> {
    process_choice().clone().map_err(|reason| Error::Argument {
        arg: "LEGIBLE_SIMD".into(),
        reason,
    })
}

/// The level kernels run at on this thread: [`with_level`]'s override, else
/// the process's choice ([`init`]).
pub fn level() -> SimdLevel {
    if let Some(l) = OVERRIDE.with(|o| o.get()) {
        return l;
    }
    match process_choice() {
        Ok(l) => *l,
        Err(_) => SimdLevel::detect(),
    }
}

/// `f()` with this thread's kernels at `level` (the engine's helper threads
/// take the caller's level for their parts). A level this CPU lacks is an
/// error and `f` does not run. For tests and measurements.
pub fn with_level<T>(level: SimdLevel, f: impl FnOnce() -> T) -> Result<T, Error> {
    if !level.is_supported() {
        return Err(Error::Argument {
            arg: "SIMD level".into(),
            reason: format!("this CPU does not support '{level}'"),
        });
    }
    Ok(run_at(level, f))
}

/// `f(level)` once at every level this CPU supports, each under
/// [`with_level`]: how a parity test covers every kernel build (on an
/// AVX-512 machine: avx512, avx2 and portable) in one process.
pub fn for_each_level(mut f: impl FnMut(SimdLevel)) {
    for level in supported_levels() {
        run_at(level, || f(level));
    }
}

/// `f()` at a level known to be supported (restored after, also on a
/// panic).
pub(crate) fn run_at<T>(level: SimdLevel, f: impl FnOnce() -> T) -> T {
    struct Restore(Option<SimdLevel>);
    impl Drop for Restore {
        fn drop(&mut self) {
            OVERRIDE.with(|o| o.set(self.0));
        }
    }
    let _restore = Restore(OVERRIDE.with(|o| o.replace(Some(level))));
    f()
}

/// The primitive vector operations the kernels are written in. A token
/// (`Avx512`, `Avx2`, `Neon`, `Portable`) exists only where its CPU
/// features do ([`dispatch`] makes them), so the arithmetic methods are
/// safe; the memory ones take raw pointers and are `unsafe`.
pub trait Simd: Copy + Send + Sync {
    /// The level this token is.
    const LEVEL: SimdLevel;
    /// f32 lanes per vector (a divisor of 16: the dense panels' width).
    const LANES: usize;
    /// Accumulator vectors a register tile may keep (the rest of the
    /// register file holds weights and a broadcast value).
    const TILE_ACCUMULATORS: usize;
    /// Whether `f32::mul_add` / `f64::mul_add` are one instruction at this
    /// level (without hardware FMA they are libm calls, so scalar code
    /// such as the legibility head's `exp` / `ln` multiplies and adds).
    const HAS_FMA: bool;
    /// The side of the square block [`Simd::transpose_block`] moves.
    const TRANSPOSE_BLOCK: usize = 4;
    /// One vector of `LANES` f32.
    type V: Copy;
    /// All lanes 0.
    fn zero(self) -> Self::V;
    /// All lanes `x`.
    fn splat(self, x: f32) -> Self::V;
    /// `a * b + c`, fused where the level has FMA.
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// `a + b`.
    fn add(self, a: Self::V, b: Self::V) -> Self::V;
    /// `max(v, 0)` lane by lane, NaN kept (IEEE `maximum` on NaN input,
    /// as onnxruntime's ReLU): a NaN state must not become a finite Q-value.
    fn relu(self, v: Self::V) -> Self::V;

    /// `LANES` floats from `p`.
    ///
    /// # Safety
    /// `p..p + LANES` is readable.
    unsafe fn load(self, p: *const f32) -> Self::V;
    /// `LANES` floats to `p`.
    ///
    /// # Safety
    /// `p..p + LANES` is writable.
    unsafe fn store(self, p: *mut f32, v: Self::V);

    /// `k` in a function of its own compiled for this level (not inlined
    /// into the caller): how a kernel keeps each register-tile shape a
    /// separate, small function, whose loops the compiler unrolls and
    /// whose accumulators it keeps in registers (inlined into one large
    /// function they spilled to the stack every step of K).
    fn compiled<K: WithSimd>(self, k: K) -> K::Output;

    /// `d[c * ds + r] = s[r * ss + c]` for `r, c < TRANSPOSE_BLOCK`: one
    /// square block of a transpose (`engine::transpose`). The default moves
    /// scalars; levels with shuffles override it.
    ///
    /// # Safety
    /// Rows `r < TRANSPOSE_BLOCK` of `TRANSPOSE_BLOCK` floats at
    /// `s + r * ss` are readable and at `d + r * ds` writable.
    #[inline(always)]
    unsafe fn transpose_block(self, s: *const f32, ss: usize, d: *mut f32, ds: usize) {
        let n = Self::TRANSPOSE_BLOCK;
        for r in 0..n {
            for c in 0..n {
                // SAFETY: `r, c < TRANSPOSE_BLOCK`, inside the caller's rows.
                unsafe { *d.add(c * ds + r) = *s.add(r * ss + c) };
            }
        }
    }

    /// The first `n < LANES` floats from `p`, the other lanes 0.
    ///
    /// # Safety
    /// `p..p + n` is readable.
    #[inline(always)]
    unsafe fn load_partial(self, p: *const f32, n: usize) -> Self::V {
        let mut buf = [0f32; 16];
        // SAFETY: the caller guarantees `n` readable floats at `p`; `buf`
        // holds 16 >= LANES > n.
        unsafe {
            std::ptr::copy_nonoverlapping(p, buf.as_mut_ptr(), n);
            self.load(buf.as_ptr())
        }
    }

    /// The first `n < LANES` lanes of `v` to `p`.
    ///
    /// # Safety
    /// `p..p + n` is writable.
    #[inline(always)]
    unsafe fn store_partial(self, p: *mut f32, v: Self::V, n: usize) {
        let mut buf = [0f32; 16];
        // SAFETY: `buf` holds 16 >= LANES floats; the caller guarantees `n`
        // writable floats at `p`.
        unsafe {
            self.store(buf.as_mut_ptr(), v);
            std::ptr::copy_nonoverlapping(buf.as_ptr(), p, n);
        }
    }
}

/// A kernel body generic over the level: [`dispatch`] calls
/// `with_simd` with the process's token, inside a function compiled for
/// its instruction set. Implementations mark `with_simd` `#[inline(always)]`
/// so that it (and the generic code it calls, also `#[inline(always)]`)
/// is compiled there.
pub trait WithSimd {
    /// What the kernel returns.
    type Output;
    /// Run the kernel with `s`'s primitives.
    fn with_simd<S: Simd>(self, s: S) -> Self::Output;
}

/// Run `k` at this thread's [`level`].
#[inline]
pub fn dispatch<K: WithSimd>(k: K) -> K::Output {
    dispatch_at(level(), k)
}

/// Run `k` at `level`, which the CPU supports (every caller takes it from
/// [`level`], whose value is always supported).
#[inline]
fn dispatch_at<K: WithSimd>(level: SimdLevel, k: K) -> K::Output {
    match level {
        #[cfg(target_arch = "x86_64")]
        SimdLevel::Avx512 => {
            // SAFETY: `level()` only returns supported levels, so the CPU
            // has AVX-512F, AVX2 and FMA.
            unsafe { x86::on_avx512(k) }
        }
        #[cfg(target_arch = "x86_64")]
        SimdLevel::Avx2 => {
            // SAFETY: as above: the CPU has AVX2 and FMA.
            unsafe { x86::on_avx2(k) }
        }
        #[cfg(target_arch = "aarch64")]
        SimdLevel::Neon => {
            // SAFETY: as above: the CPU has NEON.
            unsafe { neon::on_neon(k) }
        }
        _ => k.with_simd(Portable::new()),
    }
}

#[cfg(test)]
mod tests;
