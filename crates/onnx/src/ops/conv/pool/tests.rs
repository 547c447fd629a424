use super::super::test_util::*;
use super::*;
use candle_onnx::onnx::AttributeProto;

fn pool(op: &str, x: &Tensor, attrs: Vec<AttributeProto>) -> (Tensor, Fact) {
    let built = build_node(op, 19, attrs, &[rt(x)]).unwrap();
    let (mut y, mut f) = run(&built, std::slice::from_ref(x));
    (y.remove(0), f.remove(0))
}

/// Run through the host path and the candle path; check they agree.
fn both(op: &str, x: &Tensor, attrs: Vec<AttributeProto>) -> Tensor {
    let (mut k, outs) = with_ctx(op, 19, attrs, &[rt(x)], 1, build_kernel).unwrap();
    let host = run1(&k, x);
    k.force_candle = true;
    let slow = run1(&k, x);
    assert_close(&slow, &host, 1e-5, &format!("{} candle vs host", k.label()));
    assert_eq!(outs[0].shape, Some(known(host.dims())), "{}", k.label());
    host
}

#[test]
fn max_pool_basic() {
    let (y, f) = pool(
        "MaxPool",
        &iota(&[1, 1, 4, 4]),
        vec![ints("kernel_shape", &[2, 2]), ints("strides", &[2, 2])],
    );
    assert_values(&y, &[1, 1, 2, 2], &[5., 7., 13., 15.]);
    assert_eq!(f.shape, Some(known(&[1, 1, 2, 2])));
    // Padding never wins a max, even over negative values.
    let x = (iota(&[1, 1, 3, 3]) - 100.0).unwrap();
    let y = both(
        "MaxPool",
        &x,
        vec![ints("kernel_shape", &[2, 2]), ints("pads", &[1, 1, 1, 1])],
    );
    assert_values(
        &y,
        &[1, 1, 4, 4],
        &[
            -100., -99., -98., -98., -97., -96., -95., -95., -94., -93., -92., -92., -94., -93., -92., -92.,
        ],
    );
}

#[test]
fn max_pool_ceil_mode() {
    let x = iota(&[1, 1, 4, 4]);
    let attrs = |ceil| {
        vec![
            ints("kernel_shape", &[3, 3]),
            ints("strides", &[2, 2]),
            int("ceil_mode", ceil),
        ]
    };
    assert_values(&both("MaxPool", &x, attrs(0)), &[1, 1, 1, 1], &[10.]);
    assert_values(
        &both("MaxPool", &x, attrs(1)),
        &[1, 1, 2, 2],
        &[10., 11., 14., 15.],
    );
    // The last window would start in the end padding: dropped.
    let x = tensor(&[1., 2., 3., 4.], &[1, 1, 4]);
    let y = both(
        "MaxPool",
        &x,
        vec![
            ints("kernel_shape", &[2]),
            ints("strides", &[2]),
            ints("pads", &[0, 1]),
            int("ceil_mode", 1),
        ],
    );
    assert_values(&y, &[1, 1, 2], &[2., 4.]);
}

#[test]
fn max_pool_same_and_dilation() {
    // onnx backend test maxpool_2d_precomputed_same_upper.
    let x = (iota(&[1, 1, 5, 5]) + 1.0).unwrap();
    let y = both(
        "MaxPool",
        &x,
        vec![
            ints("kernel_shape", &[3, 3]),
            ints("strides", &[2, 2]),
            string("auto_pad", "SAME_UPPER"),
        ],
    );
    assert_values(&y, &[1, 1, 3, 3], &[7., 9., 10., 17., 19., 20., 22., 24., 25.]);
    // maxpool_2d_dilations: 4x4, kernel 2, dilation 2 -> 2x2.
    let x = (iota(&[1, 1, 4, 4]) + 1.0).unwrap();
    let y = both(
        "MaxPool",
        &x,
        vec![ints("kernel_shape", &[2, 2]), ints("dilations", &[2, 2])],
    );
    assert_values(&y, &[1, 1, 2, 2], &[11., 12., 15., 16.]);
}

#[test]
fn average_pool_count_include_pad() {
    let x = (iota(&[1, 1, 3, 3]) + 1.0).unwrap();
    let attrs = |inc| {
        vec![
            ints("kernel_shape", &[3, 3]),
            ints("pads", &[1, 1, 1, 1]),
            int("count_include_pad", inc),
        ]
    };
    let y = both("AveragePool", &x, attrs(0));
    assert_values(&y, &[1, 1, 3, 3], &[3., 3.5, 4., 4.5, 5., 5.5, 6., 6.5, 7.]);
    let y = both("AveragePool", &x, attrs(1));
    let want: Vec<f32> = [12., 21., 16., 27., 45., 33., 24., 39., 28.]
        .iter()
        .map(|v| v / 9.0)
        .collect();
    assert_values(&y, &[1, 1, 3, 3], &want);
}

#[test]
fn average_pool_ceil_mode() {
    // onnx backend test averagepool_2d_ceil.
    let x = (iota(&[1, 1, 4, 4]) + 1.0).unwrap();
    let attrs = |inc| {
        vec![
            ints("kernel_shape", &[3, 3]),
            ints("strides", &[2, 2]),
            int("ceil_mode", 1),
            int("count_include_pad", inc),
        ]
    };
    assert_values(
        &both("AveragePool", &x, attrs(0)),
        &[1, 1, 2, 2],
        &[6., 7.5, 12., 13.5],
    );
    // Taps beyond the (zero) end padding never count, even with
    // count_include_pad: same result.
    assert_values(
        &both("AveragePool", &x, attrs(1)),
        &[1, 1, 2, 2],
        &[6., 7.5, 12., 13.5],
    );
    // With pads 1, count_include_pad counts the padding only.
    let y = both(
        "AveragePool",
        &x,
        vec![
            ints("kernel_shape", &[2, 2]),
            ints("strides", &[2, 2]),
            ints("pads", &[1, 1, 1, 1]),
            int("count_include_pad", 1),
        ],
    );
    assert_values(
        &y,
        &[1, 1, 3, 3],
        &[0.25, 1.25, 1.0, 3.5, 8.5, 5.0, 3.25, 7.25, 4.0],
    );
}

#[test]
fn pools_agree_on_random_data() {
    let x = random(&[2, 3, 11, 9], 5);
    for op in ["MaxPool", "AveragePool"] {
        for ceil in [0, 1] {
            for inc in [0, 1] {
                for (k, s, p) in [
                    ([3, 3], [2, 2], [1, 1, 1, 1]),
                    ([2, 3], [1, 2], [0, 1, 1, 2]),
                    ([3, 2], [3, 3], [0, 0, 2, 1]),
                ] {
                    both(
                        op,
                        &x,
                        vec![
                            ints("kernel_shape", &k),
                            ints("strides", &s),
                            ints("pads", &p),
                            int("ceil_mode", ceil),
                            int("count_include_pad", inc),
                        ],
                    );
                }
            }
        }
        for pad in ["SAME_UPPER", "SAME_LOWER", "VALID"] {
            both(
                op,
                &x,
                vec![
                    ints("kernel_shape", &[3, 3]),
                    ints("strides", &[2, 2]),
                    string("auto_pad", pad),
                ],
            );
        }
        both(
            op,
            &random(&[2, 3, 10], 6),
            vec![
                ints("kernel_shape", &[3]),
                ints("strides", &[2]),
                ints("pads", &[1, 1]),
            ],
        );
    }
}

#[test]
fn global_pools() {
    let x = tensor(&[1., 2., 3., 4., -1., -2., -3., -6.], &[1, 2, 2, 2]);
    let (y, f) = pool("GlobalAveragePool", &x, vec![]);
    assert_values(&y, &[1, 2, 1, 1], &[2.5, -3.]);
    assert_eq!(f.shape, Some(known(&[1, 2, 1, 1])));
    let (y, _) = pool("GlobalMaxPool", &x, vec![]);
    assert_values(&y, &[1, 2, 1, 1], &[4., -1.]);
    let (y, _) = pool(
        "GlobalAveragePool",
        &tensor(&[1., 2., 3., 4.], &[2, 1, 2]),
        vec![],
    );
    assert_values(&y, &[2, 1, 1], &[1.5, 3.5]);
    let f = Fact::new(
        DType::F32,
        vec![Dim::batch(), Dim::known(8), Dim::known(7), Dim::known(7)],
    );
    let Built::Kernel { outputs, .. } = build_node("GlobalMaxPool", 1, vec![], &[Some(f)]).unwrap() else {
        panic!()
    };
    assert_eq!(
        outputs[0].shape,
        Some(vec![Dim::batch(), Dim::known(8), Dim::known(1), Dim::known(1)])
    );
}

#[test]
fn symbolic_batch_and_errors() {
    let f = Fact::new(
        DType::F32,
        vec![Dim::batch(), Dim::known(3), Dim::known(9), Dim::Unknown],
    );
    let built = build_node(
        "MaxPool",
        12,
        vec![ints("kernel_shape", &[3, 3]), ints("strides", &[2, 2])],
        &[Some(f.clone())],
    )
    .unwrap();
    let Built::Kernel { outputs, .. } = &built else {
        panic!()
    };
    assert_eq!(
        outputs[0].shape,
        Some(vec![Dim::batch(), Dim::known(3), Dim::known(4), Dim::Unknown])
    );
    let (y, _) = run(&built, &[random(&[2, 3, 9, 6], 1)]);
    assert_eq!(y[0].dims(), &[2, 3, 4, 2]);

    let e = with_ctx(
        "MaxPool",
        12,
        vec![ints("kernel_shape", &[2, 2])],
        &[Some(f.clone())],
        2,
        |ctx| build_kernel(ctx).err(),
    )
    .unwrap()
    .to_string();
    assert!(e.contains("Indices"), "{e}");
    let e = build_node("AveragePool", 11, vec![], &[Some(f.clone())])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("kernel_shape"), "{e}");
    let e = build_node(
        "MaxPool",
        11,
        vec![ints("kernel_shape", &[2, 2]), ints("pads", &[2, 0, 0, 0])],
        &[Some(f)],
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("smaller than the kernel"), "{e}");
}

#[test]
fn integer_max_pool_and_f64_average() {
    let x = Tensor::new(&[[[1i64, 5, 2, 7, 3]]], &Device::Cpu).unwrap();
    let (y, _) = pool(
        "MaxPool",
        &x,
        vec![
            ints("kernel_shape", &[2]),
            ints("strides", &[2]),
            int("ceil_mode", 1),
        ],
    );
    assert_eq!(y.to_vec3::<i64>().unwrap(), vec![vec![vec![5, 7, 3]]]);
    let x = random(&[1, 2, 5, 5], 9);
    let attrs = || vec![ints("kernel_shape", &[3, 3]), ints("pads", &[1, 1, 1, 1])];
    let (y64, _) = pool("AveragePool", &x.to_dtype(DType::F64).unwrap(), attrs());
    let (y32, _) = pool("AveragePool", &x, attrs());
    assert_eq!(y64.dtype(), DType::F64);
    assert_close(&y64, &y32, 1e-6, "f64 vs f32");
}
