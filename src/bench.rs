//! Latency measurement shared by `legible bench` and the peer comparison:
//! warm up, then time each call on its own and report order statistics.

use std::time::{Duration, Instant};

/// Order statistics of the timed calls, in microseconds per call; every
/// statistic is NaN when no call was timed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stats {
    /// Calls timed (warm-up calls not counted).
    pub iters: usize,
    /// The median (the mean of the middle two for an even count).
    pub median_us: f64,
    /// The 99th percentile: the sorted sample at index `round(0.99 * (n - 1))`.
    pub p99_us: f64,
    /// The arithmetic mean: the one an outlier moves.
    pub mean_us: f64,
    /// The fastest call.
    pub min_us: f64,
}

/// How long [`measure`] and [`measure_pair`] warm up and time; the default
/// is 200 ms of warm-up, then at least 50 calls and 1 s, at most 200 000
/// calls.
#[derive(Debug, Clone, Copy)]
pub struct BenchConfig {
    /// Calls made before timing starts, for this long (at least one call).
    pub warmup: Duration,
    /// Timing goes on until both limits are reached (or `max_iters`).
    pub min_iters: usize,
    /// The time limit of [`measure`]; [`measure_pair`] times for twice
    /// this, so that each function gets about as long.
    pub min_time: Duration,
    /// Timed calls never exceed this, whatever the other limits say.
    pub max_iters: usize,
}

impl Default for BenchConfig {
    fn default() -> Self {
        BenchConfig {
            warmup: Duration::from_millis(200),
            min_iters: 50,
            min_time: Duration::from_secs(1),
            max_iters: 200_000,
        }
    }
}

/// Time `f` per call, after the warm-up. Stops at the first error and
/// returns it.
pub fn measure<E>(cfg: &BenchConfig, mut f: impl FnMut() -> Result<(), E>) -> Result<Stats, E> {
    let start = Instant::now();
    f()?;
    while start.elapsed() < cfg.warmup {
        f()?;
    }
    let mut samples: Vec<f64> = Vec::with_capacity(cfg.min_iters.max(1024));
    let timing = Instant::now();
    while samples.len() < cfg.max_iters && (samples.len() < cfg.min_iters || timing.elapsed() < cfg.min_time)
    {
        let t = Instant::now();
        f()?;
        samples.push(t.elapsed().as_secs_f64() * 1e6);
    }
    Ok(stats(&mut samples))
}

/// Time `f` and `g` in alternation, call for call, so that both see the
/// same machine load (what a comparison on a shared box needs).
pub fn measure_pair<E>(
    cfg: &BenchConfig,
    mut f: impl FnMut() -> Result<(), E>,
    mut g: impl FnMut() -> Result<(), E>,
) -> Result<(Stats, Stats), E> {
    let start = Instant::now();
    f()?;
    g()?;
    while start.elapsed() < cfg.warmup {
        f()?;
        g()?;
    }
    let mut a: Vec<f64> = Vec::with_capacity(cfg.min_iters.max(1024));
    let mut b: Vec<f64> = Vec::with_capacity(cfg.min_iters.max(1024));
    let timing = Instant::now();
    while a.len() < cfg.max_iters && (a.len() < cfg.min_iters || timing.elapsed() < 2 * cfg.min_time) {
        let t = Instant::now();
        f()?;
        a.push(t.elapsed().as_secs_f64() * 1e6);
        let t = Instant::now();
        g()?;
        b.push(t.elapsed().as_secs_f64() * 1e6);
    }
    Ok((stats(&mut a), stats(&mut b)))
}

/// Order statistics of samples in microseconds (sorts them).
pub(crate) fn stats(samples: &mut [f64]) -> Stats {
    samples.sort_by(|a, b| a.total_cmp(b));
    let n = samples.len();
    if n == 0 {
        return Stats {
            iters: 0,
            median_us: f64::NAN,
            p99_us: f64::NAN,
            mean_us: f64::NAN,
            min_us: f64::NAN,
        };
    }
    let q = |p: f64| samples[((p * (n - 1) as f64).round() as usize).min(n - 1)];
    Stats {
        iters: n,
        median_us: if n % 2 == 1 {
            samples[n / 2]
        } else {
            0.5 * (samples[n / 2 - 1] + samples[n / 2])
        },
        p99_us: q(0.99),
        mean_us: samples.iter().sum::<f64>() / n as f64,
        min_us: samples[0],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn order_statistics() {
        let mut v: Vec<f64> = (1..=100).rev().map(|x| x as f64).collect();
        let s = stats(&mut v);
        assert_eq!(s.iters, 100);
        assert_eq!(s.median_us, 50.5);
        assert_eq!(s.p99_us, 99.0);
        assert_eq!(s.min_us, 1.0);
    }
}
