use super::*;
use crate::ops::elementwise::test_util::*;
use candle_core::Device;

/// [[1, 2, 3], [4, 5, 6]]
fn x23() -> In {
    In::Rt(tn(&[1., 2., 3., 4., 5., 6.], &[2, 3]))
}

fn axes(v: &[i64]) -> In {
    In::Const(ti(v, &[v.len()]))
}

fn red(
    op: &str,
    opset: i64,
    attrs: Vec<candle_onnx::onnx::AttributeProto>,
    inputs: &[In],
) -> (Vec<f32>, Vec<usize>) {
    let t = eval(op, opset, attrs, inputs);
    (f32s(&t), t.dims().to_vec())
}

#[test]
fn reduce_mean_axes_attribute_before_18() {
    let (v, d) = red("ReduceMean", 13, vec![attr_is("axes", &[1])], &[x23()]);
    assert_eq!((v, d), (vec![2., 5.], vec![2, 1]));
    let (v, d) = red(
        "ReduceMean",
        13,
        vec![attr_is("axes", &[0]), attr_i("keepdims", 0)],
        &[x23()],
    );
    assert_eq!((v, d), (vec![2.5, 3.5, 4.5], vec![3]));
    // No axes: all of them.
    let (v, d) = red("ReduceMean", 11, vec![], &[x23()]);
    assert_eq!((v, d), (vec![3.5], vec![1, 1]));
}

#[test]
fn reduce_mean_axes_input_from_18() {
    // The dueling head: mean(A, dim=1) must not reduce over everything.
    let (v, d) = red("ReduceMean", 18, vec![], &[x23(), axes(&[1])]);
    assert_eq!((v, d), (vec![2., 5.], vec![2, 1]));
    let (v, d) = red(
        "ReduceMean",
        18,
        vec![attr_i("keepdims", 0)],
        &[x23(), axes(&[-1])],
    );
    assert_eq!((v, d), (vec![2., 5.], vec![2]));
    let (v, d) = red("ReduceMean", 18, vec![attr_i("keepdims", 0)], &[x23()]);
    assert_eq!((v, d), (vec![3.5], vec![]));
    // noop_with_empty_axes: identity, for an absent or empty axes input.
    let noop = || vec![attr_i("noop_with_empty_axes", 1)];
    let (v, d) = red("ReduceMean", 18, noop(), &[x23()]);
    assert_eq!((v, d), (vec![1., 2., 3., 4., 5., 6.], vec![2, 3]));
    let (v, _) = red("ReduceMean", 18, noop(), &[x23(), In::Const(ti(&[], &[0]))]);
    assert_eq!(v, [1., 2., 3., 4., 5., 6.]);
    // Run-time axes are refused with a clear error.
    let e = build("ReduceMean", 18, vec![], &[x23(), In::Rt(ti(&[1], &[1]))], 1)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("axes"), "{e}");
}

#[test]
fn dueling_head_shapes_are_symbolic() {
    let a = In::RtShape(
        tn(&[1., 2., 3., 4., 5., 9.], &[2, 3]),
        vec![Dim::batch(), Dim::known(3)],
    );
    let (out, facts, _) = eval_full("ReduceMean", 18, vec![], &[a, axes(&[1])], 1, 2).unwrap();
    assert_eq!(
        facts[0].shape.as_deref(),
        Some(&[Dim::batch(), Dim::known(1)][..])
    );
    assert_eq!(f32s(&out[0]), [2., 6.]);
}

#[test]
fn reduce_sum_axes_input_from_13() {
    let (v, d) = red("ReduceSum", 13, vec![], &[x23(), axes(&[0])]);
    assert_eq!((v, d), (vec![5., 7., 9.], vec![1, 3]));
    let (v, d) = red(
        "ReduceSum",
        11,
        vec![attr_is("axes", &[1]), attr_i("keepdims", 0)],
        &[x23()],
    );
    assert_eq!((v, d), (vec![6., 15.], vec![2]));
    let (v, _) = red("ReduceSum", 13, vec![attr_i("noop_with_empty_axes", 1)], &[x23()]);
    assert_eq!(v.len(), 6);
    // Integer sums.
    let out = eval(
        "ReduceSum",
        13,
        vec![attr_i("keepdims", 0)],
        &[In::Rt(ti(&[1, 2, 3], &[3]))],
    );
    assert_eq!(i64s(&out), [6]);
}

#[test]
fn other_reductions() {
    let x = || In::Rt(tn(&[1., -2., 3., -4.], &[2, 2]));
    let a1 = || vec![attr_is("axes", &[1]), attr_i("keepdims", 0)];
    assert_eq!(red("ReduceMax", 13, a1(), &[x()]).0, [1., 3.]);
    assert_eq!(red("ReduceMin", 13, a1(), &[x()]).0, [-2., -4.]);
    assert_eq!(red("ReduceProd", 13, a1(), &[x()]).0, [-2., -12.]);
    assert_eq!(red("ReduceL1", 13, a1(), &[x()]).0, [3., 7.]);
    assert_close(&red("ReduceL2", 13, a1(), &[x()]).0, &[5f32.sqrt(), 5.], 1e-6);
    assert_eq!(red("ReduceSumSquare", 13, a1(), &[x()]).0, [5., 25.]);
    let lse = |a: f32, b: f32| (a.exp() + b.exp()).ln();
    assert_close(
        &red("ReduceLogSumExp", 13, a1(), &[x()]).0,
        &[lse(1., -2.), lse(3., -4.)],
        1e-6,
    );
    // Opset 18: axes input for all of them.
    assert_eq!(
        red("ReduceMax", 18, vec![attr_i("keepdims", 0)], &[x(), axes(&[0])]).0,
        [3., -2.]
    );
    assert_eq!(
        red("ReduceProd", 18, vec![], &[x(), axes(&[0, 1])]),
        (vec![24.], vec![1, 1])
    );
    // Multiple axes with a rank-3 input.
    let x3 = In::Rt(tn(&(0..8).map(|v| v as f32).collect::<Vec<_>>(), &[2, 2, 2]));
    let (v, d) = red("ReduceMax", 18, vec![], &[x3, axes(&[0, 2])]);
    assert_eq!((v, d), (vec![5., 7.], vec![1, 2, 1]));
}

#[test]
fn host_path_matches_candle_path() {
    let v: Vec<f32> = (0..24).map(|i| ((i * 7) % 11) as f32 - 5.).collect();
    let x = tn(&v, &[2, 3, 4]);
    let kinds = [
        Red::Sum,
        Red::Mean,
        Red::Max,
        Red::Min,
        Red::Prod,
        Red::L1,
        Red::L2,
        Red::SumSquare,
        Red::LogSumExp,
    ];
    for kind in kinds {
        for axes in [
            vec![0],
            vec![1],
            vec![2],
            vec![0, 1],
            vec![1, 2],
            vec![0, 1, 2],
            vec![0, 2],
        ] {
            for keepdims in [true, false] {
                let k = Reduce {
                    kind,
                    axes: axes.clone(),
                    keepdims,
                };
                let got = k
                    .run(std::slice::from_ref(&x), &RunCtx { batch: 1 })
                    .unwrap()
                    .remove(0);
                let want = k.reduce(&x).unwrap();
                assert_close(&f32s(&got), &f32s(&want), 1e-5);
                assert_eq!(got.dims(), reduced_dims(x.dims(), &axes, keepdims).as_slice());
            }
        }
    }
}

#[test]
fn log_sum_exp_is_stable() {
    let x = In::Rt(t1(&[1e4, 1e4, f32::NEG_INFINITY]));
    assert_close(
        &red("ReduceLogSumExp", 13, vec![], &[x]).0,
        &[1e4 + std::f32::consts::LN_2],
        1e-6,
    );
    // The candle-op path too.
    let k = Reduce {
        kind: Red::LogSumExp,
        axes: vec![0],
        keepdims: false,
    };
    let got = f32s(&k.reduce(&t1(&[1e4, 1e4, f32::NEG_INFINITY])).unwrap());
    assert_close(&got, &[1e4 + std::f32::consts::LN_2], 1e-6);
    let got = f32s(&k.reduce(&t1(&[f32::NEG_INFINITY, f32::NEG_INFINITY])).unwrap());
    assert_eq!(got, [f32::NEG_INFINITY]);
    let x = In::Rt(t1(&[f32::NEG_INFINITY, f32::NEG_INFINITY]));
    assert_eq!(red("ReduceLogSumExp", 13, vec![], &[x]).0, [f32::NEG_INFINITY]);
}

#[test]
fn prod_of_a_shape_folds() {
    // numel of [N, 64, 7, 7] beyond the batch: ReduceProd of a slice.
    let d = In::Dims(vec![Dim::batch(), Dim::known(64), Dim::known(7)], false);
    match build("ReduceProd", 13, vec![attr_i("keepdims", 0)], &[d], 1).unwrap() {
        Built::Folded(f) => {
            assert_eq!(
                f[0].as_dims().unwrap(),
                [Dim::Affine {
                    coeff: 448,
                    offset: 0
                }]
            );
            assert_eq!(f[0].rank(), Some(0));
        }
        Built::Kernel { .. } => panic!("should fold"),
    }
}

#[test]
fn argmax_argmin() {
    let x = || In::Rt(tn(&[1., 3., 3., 0., 5., 5.], &[2, 3]));
    let out = eval("ArgMax", 13, vec![attr_i("axis", 1)], &[x()]);
    assert_eq!((out.dtype(), out.dims().to_vec()), (DType::I64, vec![2, 1]));
    assert_eq!(i64s(&out), [1, 1]);
    let last = vec![
        attr_i("axis", 1),
        attr_i("select_last_index", 1),
        attr_i("keepdims", 0),
    ];
    let out = eval("ArgMax", 13, last, &[x()]);
    assert_eq!((i64s(&out), out.dims().to_vec()), (vec![2, 2], vec![2]));
    let out = eval("ArgMin", 13, vec![attr_i("keepdims", 0)], &[x()]);
    assert_eq!(i64s(&out), [1, 0, 0]);
    let out = eval(
        "ArgMin",
        13,
        vec![attr_i("axis", -1), attr_i("select_last_index", 1)],
        &[In::Rt(t1(&[0., 2., 0.]))],
    );
    assert_eq!(i64s(&out), [2]);
    let ints = In::Rt(Tensor::new(&[4i64, 9, 2], &Device::Cpu).unwrap());
    assert_eq!(i64s(&eval("ArgMax", 11, vec![], &[ints])), [1]);
}

/// A NaN in a line makes its max and min NaN, as in onnxruntime (issue 21:
/// a NaN state must not come out finite).
#[test]
fn max_and_min_keep_nan() {
    let x = || In::Rt(tn(&[f32::NAN, 1., 2., 3.], &[2, 2]));
    let a1 = || vec![attr_is("axes", &[1]), attr_i("keepdims", 0)];
    for op in ["ReduceMax", "ReduceMin"] {
        let v = red(op, 13, a1(), &[x()]).0;
        assert!(v[0].is_nan() && v[1].is_finite(), "{op}: {v:?}");
    }
}
