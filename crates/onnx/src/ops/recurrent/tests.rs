use super::*;
use candle_core::Device;

fn direction(cell: Cell, i: usize, hs: usize, reverse: bool, acts: Vec<Act>, peep: bool) -> Direction {
    let dev = Device::Cpu;
    let g = cell.gates() * hs;
    let r = |d: &[usize]| Tensor::randn(0f32, 0.6, d, &dev).unwrap();
    let r_t = r(&[hs, g]);
    let rb = r(&[g]);
    let peepholes = peep.then(|| [r(&[hs]), r(&[hs]), r(&[hs])]);
    let host = HostWeights::new(
        legible_core::engine::host::to_f32_vec(&r_t).unwrap(),
        legible_core::engine::host::to_f32_vec(&rb).unwrap(),
        peepholes
            .as_ref()
            .map(|p| legible_core::engine::host::to_f32_vec(&Tensor::cat(p, 0).unwrap()).unwrap()),
        hs,
    )
    .unwrap();
    Direction {
        w_t: r(&[i, g]),
        r_t,
        wb: r(&[g]),
        rb,
        peepholes,
        reverse,
        acts,
        host,
    }
}

/// The host recurrence equals the candle-ops one (the path other
/// devices take) for every cell option and activation.
#[test]
fn host_recurrence_matches_candle_ops() {
    use Act::*;
    let dev = Device::Cpu;
    let (t, b, i, hs) = (4, 3, 5, 6);
    let all_acts = [
        vec![Sigmoid, Tanh, Tanh],
        vec![HardSigmoid(0.3, 0.4), LeakyRelu(1.5), Softsign],
        vec![Affine(0.5, 0.1), ScaledTanh(1.2, 0.7), Elu(0.8)],
        vec![Sigmoid, Softplus, ThresholdedRelu(0.2)],
        vec![Sigmoid, Relu, Tanh],
    ];
    let cells = [
        Cell::Gru {
            linear_before_reset: true,
        },
        Cell::Gru {
            linear_before_reset: false,
        },
        Cell::Lstm { input_forget: false },
        Cell::Lstm { input_forget: true },
    ];
    for cell in cells {
        for acts in &all_acts {
            for (reverse, clip, peep) in [(false, None, false), (true, Some(0.9), true)] {
                let acts = acts[..cell.activations()].to_vec();
                let peep = peep && matches!(cell, Cell::Lstm { .. });
                let rec = Recurrent {
                    cell,
                    hidden: hs,
                    batch_first: false,
                    clip,
                    dirs: vec![direction(cell, i, hs, reverse, acts.clone(), peep)],
                    has_h0: true,
                    has_c0: true,
                };
                let x = Tensor::randn(0f32, 1.0, (t, b, i), &dev).unwrap();
                let h0 = Tensor::randn(0f32, 1.0, (b, hs), &dev).unwrap();
                let c0 = Tensor::randn(0f32, 1.0, (b, hs), &dev).unwrap();
                let d = &rec.dirs[0];
                let host = rec.run_direction(d, &x, h0.clone(), c0.clone(), true).unwrap();
                let ops = rec.run_direction(d, &x, h0, c0, false).unwrap();
                for (a, b) in [(&host.0, &ops.0), (&host.1, &ops.1), (&host.2, &ops.2)] {
                    // Relative: unbounded gate functions (Affine) let the state grow.
                    let diff = crate::ops::conv::test_util::max_abs_diff(a, b);
                    let scale = crate::ops::conv::test_util::max_abs_diff(b, &b.zeros_like().unwrap());
                    assert!(
                        diff < 1e-5 * scale.max(1.0),
                        "{cell:?} {acts:?} reverse {reverse}: {diff} (scale {scale})"
                    );
                }
            }
        }
    }
}
