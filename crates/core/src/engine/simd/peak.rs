//! The FMA throughput one thread reaches at a SIMD level, measured: the
//! ceiling a kernel's GFLOP/s is a fraction of (`legible bench
//! --fma-peak`). The clock a VM or a laptop runs at is rarely known, so
//! "cores x FMA units x lanes x 2 x GHz" is a guess; a loop of independent
//! FMAs is not.

use std::time::{Duration, Instant};

use super::{run_at, Simd, SimdLevel, WithSimd};
use crate::error::Error;

/// Independent accumulator chains: enough to cover two FMA units of four
/// cycles' latency (8) with room, and few enough for AVX2's 16 registers.
const CHAINS: usize = 12;

/// FMAs per chain per timed call.
const STEPS: u64 = 1 << 20;

/// One thread's peak FLOP/s at `level` (an FMA is two FLOPs), in GFLOP/s:
/// the best of calls of `CHAINS x STEPS` FMAs over at least `min_time`.
/// A level this CPU lacks is an [`Error::Argument`].
pub fn fma_peak_gflops(level: SimdLevel, min_time: Duration) -> Result<f64, Error> {
    if !level.is_supported() {
        return Err(Error::Argument {
            arg: "SIMD level".into(),
            reason: format!("this CPU does not support '{level}'"),
        });
    }
    let mut best = f64::MAX;
    let start = Instant::now();
    let mut lanes = 0;
    while best == f64::MAX || start.elapsed() < min_time {
        let t = Instant::now();
        let (sum, l) = run_at(level, || super::dispatch(ChainsLoop { steps: STEPS }));
        best = best.min(t.elapsed().as_secs_f64());
        lanes = l;
        std::hint::black_box(sum);
    }
    let flops = 2.0 * (CHAINS as f64) * (STEPS as f64) * lanes as f64;
    Ok(flops / best / 1e9)
}

/// `CHAINS` chains of `steps` dependent FMAs each, at the level's width
/// ([`super::dispatch`] compiles it for the level): returns their sum (so
/// the loop is not optimised away) and the lanes.
struct ChainsLoop {
    steps: u64,
}

impl WithSimd for ChainsLoop {
    type Output = (f32, usize);
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) -> (f32, usize) {
        // x -> 0.999 x + 0.001 stays near 1: no denormals, no overflow.
        // The constants and the steps are opaque, and each chain starts
        // elsewhere, so that the compiler can neither fold the loop nor
        // merge chains.
        let (a, b) = (
            s.splat(std::hint::black_box(0.999)),
            s.splat(std::hint::black_box(0.001)),
        );
        let mut acc = [s.zero(); CHAINS];
        for (i, v) in acc.iter_mut().enumerate() {
            *v = s.splat(std::hint::black_box(1.0 + i as f32 / 64.0));
        }
        for _ in 0..std::hint::black_box(self.steps) {
            for v in acc.iter_mut() {
                *v = s.fma(*v, a, b);
            }
        }
        let mut total = s.zero();
        for v in acc {
            total = s.add(total, v);
        }
        let mut lanes = [0f32; 16];
        // SAFETY: `lanes` holds 16 >= S::LANES floats.
        unsafe { s.store(lanes.as_mut_ptr(), total) };
        (lanes[..S::LANES].iter().sum(), S::LANES)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every level measures a positive, finite figure (how large is a
    /// measurement, not a test); a level this CPU lacks is an error.
    #[test]
    fn measures_every_supported_level() {
        let portable = fma_peak_gflops(SimdLevel::Portable, Duration::ZERO).unwrap();
        assert!(portable.is_finite() && portable > 0.0);
        for level in super::super::supported_levels() {
            let g = fma_peak_gflops(level, Duration::ZERO).unwrap();
            assert!(g.is_finite() && g > 0.0, "{level}: {g}");
        }
        if let Some(l) = super::super::ALL.into_iter().find(|l| !l.is_supported()) {
            assert!(fma_peak_gflops(l, Duration::ZERO).is_err());
        }
    }
}
