//! Unit tests of the packed dense kernel.

mod tiles {
    use super::super::*;
    use crate::engine::simd;

    fn reference(x: &[f32], k: usize, w: &[f32], m: usize, b: &[f32], rows: usize) -> Vec<f32> {
        let mut out = vec![0f32; rows * m];
        for r in 0..rows {
            for j in 0..m {
                let mut s = b[j] as f64;
                for i in 0..k {
                    s += x[r * k + i] as f64 * w[i * m + j] as f64;
                }
                out[r * m + j] = (s as f32).max(0.0);
            }
        }
        out
    }

    /// A NaN or infinite input gives NaN through the fused ReLU (as
    /// onnxruntime's), at every level, in every tile shape.
    #[test]
    fn relu_epilogue_keeps_nan() {
        for &(k, m, rows) in &[(4, 120, 7), (64, 64, 13), (3, 2, 1), (300, 40, 25)] {
            let w: Vec<f32> = (0..k * m).map(|i| (i % 7) as f32 * 0.1 - 0.3).collect();
            for relu in [Some(Activation::Relu), Some(Activation::Clip(0.0, 6.0)), None] {
                let layer = PackedDense::new(w.clone(), k, m, None, relu).unwrap();
                for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                    let mut x = vec![0.5f32; rows * k];
                    x[(rows - 1) * k] = bad;
                    simd::for_each_level(|level| {
                        let mut out = vec![0f32; rows * m];
                        layer.run(Input::strided(&x, k, rows), Output::to(&mut out, m));
                        for j in 0..m {
                            let (got, wj) = (out[(rows - 1) * m + j], w[j]);
                            let raw = bad * wj + (0.5 * w[m..].iter().skip(j).step_by(m).sum::<f32>());
                            let want_nan = raw.is_nan() || (relu.is_none() && (bad * wj).is_nan());
                            if wj != 0.0 && bad.is_nan() || want_nan {
                                assert!(got.is_nan(), "{level} {relu:?} {bad}: column {j} gave {got}");
                            }
                        }
                        // The other rows stay finite.
                        assert!(out[..(rows - 1) * m].iter().all(|v| v.is_finite()), "{level}");
                    });
                }
            }
        }
    }

    #[test]
    fn matches_reference_over_tile_edges() {
        let mut seed = 1u32;
        let mut next = || {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            (seed >> 8) as f32 / (1 << 24) as f32 - 0.5
        };
        for &(k, m) in &[
            (4, 120),
            (120, 84),
            (84, 2),
            // Tiles cut to the vectors holding columns: exactly one AVX2
            // vector, one and a bit, a panel and one vector, a NEON-width
            // remainder.
            (10, 8),
            (5, 9),
            (12, 24),
            (7, 6),
            (1, 1),
            (17, 65),
            (64, 64),
            (33, 130),
            // Long K: several K blocks, partial sums kept in `out`.
            (300, 40),
            (513, 70),
        ] {
            for rows in [1, 5, 6, 7, 13, 25, 64] {
                let x: Vec<f32> = (0..rows * k).map(|_| next()).collect();
                let w: Vec<f32> = (0..k * m).map(|_| next()).collect();
                let b: Vec<f32> = (0..m).map(|_| next()).collect();
                let layer = PackedDense::new(w.clone(), k, m, Some(&b), Some(Activation::Relu)).unwrap();
                let want = reference(&x, k, &w, m, &b, rows);
                simd::for_each_level(|level| {
                    // Strided output with a sentinel column that must survive.
                    let os = m + 1;
                    let mut out = vec![7f32; rows * os];
                    layer.run(Input::strided(&x, k, rows), Output::to(&mut out, os));
                    for r in 0..rows {
                        for j in 0..m {
                            let (g, e) = (out[r * os + j], want[r * m + j]);
                            assert!(
                                (g - e).abs() <= 1e-5 * (1.0 + e.abs()),
                                "{level} k={k} m={m} rows={rows}: {g} vs {e}"
                            );
                        }
                        assert_eq!(out[r * os + m], 7.0, "{level}: wrote past the row");
                    }
                });
            }
        }
    }
}

mod gathered_tests {
    use super::super::*;
    use crate::engine::simd;

    /// Rows read in place give what the same rows copied out give, over K
    /// blocks that cross segments (run 5 and 48 against blocks of 128),
    /// tile edges, panel ranges and accumulation; out of bounds is refused.
    #[test]
    fn gathered_rows_match_copied_rows() {
        let mut seed = 7u32;
        let mut next = || {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            (seed >> 8) as f32 / (1 << 24) as f32 - 0.5
        };
        for &(run, n_seg, m, rows) in &[(5, 60, 40, 29), (48, 5, 70, 13), (3, 4, 16, 7), (1, 9, 33, 64)] {
            let k = run * n_seg;
            let x: Vec<f32> = (0..4000).map(|_| next()).collect();
            // Overlapping, out-of-order segments and rows, as a conv's are.
            let segments: Vec<usize> = (0..n_seg).map(|s| (s * 37) % 500).collect();
            let starts: Vec<usize> = (0..rows).map(|r| (r * 53) % 300).collect();
            let w: Vec<f32> = (0..k * m).map(|_| next()).collect();
            let b: Vec<f32> = (0..m).map(|_| next()).collect();
            let layer = PackedDense::new(w, k, m, Some(&b), Some(Activation::Relu)).unwrap();
            let g = Gather {
                x: &x,
                starts: &starts,
                segments: &segments,
                run,
            };
            let copied: Vec<f32> = starts
                .iter()
                .flat_map(|&st| {
                    segments
                        .iter()
                        .flat_map(move |&sg| (0..run).map(move |i| st + sg + i))
                })
                .map(|i| x[i])
                .collect();
            let ps = 1..layer.n_panels();
            let width = m - 16;
            for accumulate in [false, true] {
                let start: Vec<f32> = (0..rows * width).map(|i| (i % 3) as f32).collect();
                let mut want = start.clone();
                simd::with_level(simd::SimdLevel::Portable, || {
                    layer.run(
                        Input::strided(&copied, k, rows),
                        Output::to(&mut want, width)
                            .accumulate(accumulate)
                            .panels(ps.clone()),
                    )
                })
                .unwrap();
                simd::for_each_level(|level| {
                    let mut got = start.clone();
                    if accumulate {
                        layer.run(
                            Input::gathered(g),
                            Output::to(&mut got, width).accumulate(true).panels(ps.clone()),
                        );
                    } else {
                        // What the in-place conv calls, into a buffer whose old
                        // contents must not matter.
                        let mut fresh = vec![std::mem::MaybeUninit::new(f32::NAN); got.len()];
                        layer.run(
                            Input::gathered(g),
                            Output::uninit(&mut fresh, width).panels(ps.clone()),
                        );
                        for (o, f) in got.iter_mut().zip(&fresh) {
                            // SAFETY: initialised with NaN, then written.
                            *o = unsafe { f.assume_init() };
                        }
                    }
                    for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                        assert!(
                            (g - e).abs() <= 1e-5 * (1.0 + e.abs()),
                            "{level} run {run} rows {rows} accumulate {accumulate} at {i}: {g} vs {e}"
                        );
                    }
                });
            }
        }
        let layer = PackedDense::new(vec![1.0; 8], 4, 2, None, None).unwrap();
        let x = [0f32; 10];
        let g = Gather {
            x: &x,
            starts: &[0, 7],
            segments: &[0, 2],
            run: 2,
        };
        let refused = std::panic::catch_unwind(|| {
            layer.run(Input::gathered(g), Output::to(&mut [0.0; 4], 2).panels(0..1))
        });
        assert!(refused.is_err(), "a row reading past x must be refused");
    }
}

mod accumulate_tests {
    use super::super::*;
    use crate::engine::simd;

    /// `run_panels(.., accumulate, ..)` adds to `out` and skips the bias, across
    /// K blocks and tile edges, on both paths.
    #[test]
    fn accumulate_adds_to_out() {
        let (k, m, rows) = (300, 37, 29);
        let x: Vec<f32> = (0..rows * k)
            .map(|i| ((i * 7919) % 13) as f32 * 0.1 - 0.6)
            .collect();
        let w: Vec<f32> = (0..k * m)
            .map(|i| ((i * 104729) % 11) as f32 * 0.1 - 0.5)
            .collect();
        let b: Vec<f32> = (0..m).map(|i| i as f32).collect();
        let layer = PackedDense::new(w.clone(), k, m, Some(&b), None).unwrap();
        let start: Vec<f32> = (0..rows * m).map(|i| (i % 5) as f32).collect();
        simd::for_each_level(|level| {
            let mut out = start.clone();
            layer.run(
                Input::strided(&x, k, rows),
                Output::to(&mut out, m).accumulate(true),
            );
            for r in 0..rows {
                for j in 0..m {
                    let dot: f64 = (0..k).map(|i| x[r * k + i] as f64 * w[i * m + j] as f64).sum();
                    let want = start[r * m + j] as f64 + dot;
                    let got = out[r * m + j] as f64;
                    assert!((got - want).abs() < 1e-3, "{level} ({r}, {j}): {got} vs {want}");
                }
            }
        });
    }
}

mod timing {
    use super::super::*;
    use crate::engine::simd;

    /// GMAC/s of the packed kernel on conv-like shapes:
    /// `cargo test --release --lib engine::dense::timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn timing_shapes() {
        for &(rows, k, m) in &[
            (4800, 256, 32),
            (1296, 512, 64),
            (3136, 576, 64),
            (3840, 144, 16),
            (64, 3136, 512),
        ] {
            let x: Vec<f32> = (0..rows * k).map(|i| (i % 7) as f32 * 0.1).collect();
            let w: Vec<f32> = (0..k * m).map(|i| (i % 5) as f32 * 0.1).collect();
            let layer = PackedDense::new(w.clone(), k, m, None, Some(Activation::Relu)).unwrap();
            simd::for_each_level(|level| {
                let mut out = vec![0f32; rows * m];
                let best = (0..7)
                    .map(|_| {
                        let t = std::time::Instant::now();
                        for _ in 0..5 {
                            layer.run(Input::strided(&x, k, rows), Output::to(&mut out, m));
                        }
                        t.elapsed().as_secs_f64() / 5.0
                    })
                    .fold(f64::MAX, f64::min);
                let macs = (rows * k * m) as f64;
                println!(
                    "{level:8} rows {rows:5} k {k:4} m {m:4}: {:6.1} GMAC/s ({:8.1} us)",
                    macs / best / 1e9,
                    best * 1e6,
                );
            });
        }
    }
}
