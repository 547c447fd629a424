//! Shape, Size, Reshape, Flatten and Transpose.

use super::*;

// ------------------------------------------------------------ Shape, Size

#[test]
fn shape_of_symbolic_tensor_is_a_dims_value() {
    let x = In::Sym(iota(&[2, 64, 7, 7]), vec![N, k(64), k(7), k(7)]);
    let o = exec("Shape", 17, vec![], &[x], 2);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![N, k(64), k(7), k(7)]);
    assert_eq!(o.facts[0].dtype, DType::I64);
    assert_eq!(dims_of(&o.facts[0]), vec![k(4)]);
    assert_eq!(i64s(&o.values[0]), vec![2, 64, 7, 7]);
}

#[test]
fn shape_start_end_from_opset_15() {
    let x = In::Sym(iota(&[3, 4, 5]), vec![N, k(4), k(5)]);
    let o = exec(
        "Shape",
        15,
        vec![a_int("start", 1), a_int("end", -1)],
        std::slice::from_ref(&x),
        3,
    );
    assert_eq!(known_dims(&o.facts[0]), vec![k(4)]);
    // Known values fold into a plain constant.
    assert!(o.facts[0].as_const().is_some());
    let o = exec("Shape", 15, vec![a_int("end", 1)], std::slice::from_ref(&x), 3);
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    let o = exec(
        "Shape",
        15,
        vec![a_int("start", -10), a_int("end", 10)],
        std::slice::from_ref(&x),
        3,
    );
    assert_eq!(known_dims(&o.facts[0]), vec![N, k(4), k(5)]);
    let o = exec(
        "Shape",
        15,
        vec![a_int("start", 2), a_int("end", 1)],
        std::slice::from_ref(&x),
        3,
    );
    assert_eq!(known_dims(&o.facts[0]), vec![]);
    // Before 15 the attributes do not exist.
    let o = exec("Shape", 14, vec![a_int("start", 1)], &[x], 3);
    assert_eq!(known_dims(&o.facts[0]).len(), 3);
}

#[test]
fn shape_with_unknown_dim_runs() {
    let x = In::Sym(iota(&[2, 3]), vec![N, Dim::Unknown]);
    let o = exec("Shape", 17, vec![], &[x], 2);
    assert!(!o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![k(2)]);
    assert_eq!(i64s(&o.values[0]), vec![2, 3]);
}

#[test]
fn size_folds_symbolically() {
    let o = exec("Size", 17, vec![], &[In::Rt(iota(&[2, 3]))], 1);
    assert!(o.folded);
    assert_eq!(i64s(&o.values[0]), vec![6]);
    let o = exec("Size", 17, vec![], &[In::Sym(iota(&[3, 4]), vec![N, k(4)])], 3);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![Dim::Affine { coeff: 4, offset: 0 }]);
    assert_eq!(o.facts[0].rank(), Some(0));
    assert_eq!(i64s(&o.values[0]), vec![12]);
    let o = exec(
        "Size",
        17,
        vec![],
        &[In::Sym(iota(&[3, 4]), vec![N, Dim::Unknown])],
        3,
    );
    assert!(!o.folded);
    assert_eq!(i64s(&o.values[0]), vec![12]);
}

// ------------------------------------------------------------ Reshape

#[test]
fn reshape_copies_zero_and_infers_minus_one() {
    let x = In::Rt(iota(&[2, 3, 4]));
    let o = exec("Reshape", 13, vec![], &[x.clone(), In::Const(ti(&[0, -1]))], 1);
    assert_eq!(o.values[0].dims(), &[2, 12]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(2), k(12)]);
    assert_eq!(f32s(&o.values[0]), f32s(&iota(&[24])));
    let o = exec("Reshape", 13, vec![], &[x.clone(), In::Const(ti(&[-1, 3, 2]))], 1);
    assert_eq!(o.values[0].dims(), &[4, 3, 2]);
    let e = build_err("Reshape", 13, vec![], &[x.clone(), In::Const(ti(&[5, -1]))]);
    assert!(e.contains("do not divide") || e.contains("cannot reshape"), "{e}");
    let e = build_err("Reshape", 13, vec![], &[x.clone(), In::Const(ti(&[-1, -1]))]);
    assert!(e.contains("only one -1"), "{e}");
    let e = build_err("Reshape", 13, vec![], &[x, In::Const(ti(&[5, 5]))]);
    assert!(e.contains("24 elements"), "{e}");
}

#[test]
fn reshape_allowzero() {
    let x = In::Rt(Tensor::zeros((0, 3), DType::F32, &Device::Cpu).unwrap());
    let o = exec(
        "Reshape",
        14,
        vec![a_int("allowzero", 1)],
        &[x, In::Const(ti(&[3, 0]))],
        1,
    );
    assert_eq!(o.values[0].dims(), &[3, 0]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(3), k(0)]);
    // Before opset 14 allowzero does not exist: 0 copies.
    let x = In::Rt(iota(&[2, 3]));
    let o = exec(
        "Reshape",
        13,
        vec![a_int("allowzero", 1)],
        &[x, In::Const(ti(&[0, 3]))],
        1,
    );
    assert_eq!(o.values[0].dims(), &[2, 3]);
}

#[test]
fn reshape_symbolic_template() {
    let x = In::Sym(iota(&[3, 64, 7, 7]), vec![N, k(64), k(7), k(7)]);
    let o = exec("Reshape", 17, vec![], &[x.clone(), In::Const(ti(&[-1, 3136]))], 3);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(3136)]);
    assert_eq!(o.values[0].dims(), &[3, 3136]);
    // A template with N in it, from shape arithmetic.
    let o = exec(
        "Reshape",
        17,
        vec![],
        &[x.clone(), In::Dims(vec![N, k(-1)], false)],
        3,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(3136)]);
    assert_eq!(o.values[0].dims(), &[3, 3136]);
    let o = exec(
        "Reshape",
        17,
        vec![],
        &[x.clone(), In::Dims(vec![N, k(64), k(49)], false)],
        3,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(64), k(49)]);
    assert_eq!(o.values[0].dims(), &[3, 64, 49]);
    let o = exec("Reshape", 17, vec![], &[x, In::Const(ti(&[0, 64, -1]))], 3);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(64), k(49)]);
    // [N, 6] -> [-1, 3] is [2N, 3].
    let y = In::Sym(iota(&[2, 6]), vec![N, k(6)]);
    let o = exec("Reshape", 17, vec![], &[y, In::Const(ti(&[-1, 3]))], 2);
    assert_eq!(
        dims_of(&o.facts[0]),
        vec![Dim::Affine { coeff: 2, offset: 0 }, k(3)]
    );
    assert_eq!(o.values[0].dims(), &[4, 3]);
}

#[test]
fn reshape_runtime_shape_input() {
    let x = In::Rt(iota(&[2, 3, 4]));
    let s = In::Rt(ti(&[4, -1]));
    let o = exec("Reshape", 13, vec![], &[x, s], 1);
    assert!(!o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![Dim::Unknown, Dim::Unknown]);
    assert_eq!(o.values[0].dims(), &[4, 6]);
    assert_eq!(f32s(&o.values[0]), f32s(&iota(&[24])));
}

#[test]
fn reshape_of_dims_value_stays_dims() {
    let o = exec(
        "Reshape",
        13,
        vec![],
        &[In::Dims(vec![N], false), In::Const(ti(&[]))],
        5,
    );
    assert!(o.folded);
    assert_eq!(o.facts[0].rank(), Some(0));
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    let o = exec(
        "Reshape",
        13,
        vec![],
        &[In::Dims(vec![N], true), In::Const(ti(&[-1]))],
        5,
    );
    assert!(o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![k(1)]);
    assert_eq!(i64s(&o.values[0]), vec![5]);
}

/// `x.view(x.size(0), -1)` as the legacy exporter writes it, on a
/// `[N, 64, 7, 7]` input, in both Unsqueeze styles.
#[test]
fn view_batch_minus_one_folds_to_one_reshape() {
    for opset in [11, 13, 17] {
        let x = In::Sym(iota(&[3, 64, 7, 7]), vec![N, k(64), k(7), k(7)]);
        let shape = exec("Shape", opset, vec![], std::slice::from_ref(&x), 3);
        assert!(shape.folded);
        let dims = In::Dims(known_dims(&shape.facts[0]), false);
        let g = exec(
            "Gather",
            opset,
            vec![a_int("axis", 0)],
            &[dims, In::Const(ti0(0))],
            3,
        );
        assert!(g.folded);
        assert_eq!(g.facts[0].rank(), Some(0));
        let n = In::Dims(known_dims(&g.facts[0]), true);
        let u = if opset >= 13 {
            exec("Unsqueeze", opset, vec![], &[n, In::Const(ti(&[0]))], 3)
        } else {
            exec("Unsqueeze", opset, vec![a_ints("axes", &[0])], &[n], 3)
        };
        assert!(u.folded);
        assert_eq!(known_dims(&u.facts[0]), vec![N]);
        let u = In::Dims(known_dims(&u.facts[0]), false);
        let c = exec(
            "Concat",
            opset,
            vec![a_int("axis", 0)],
            &[u, In::Const(ti(&[-1]))],
            3,
        );
        assert!(c.folded);
        assert_eq!(known_dims(&c.facts[0]), vec![N, k(-1)]);
        let template = In::Dims(known_dims(&c.facts[0]), false);
        let built = build("Reshape", opset, vec![], &[x.clone(), template.clone()], 1).unwrap();
        let Built::Kernel {
            kernel,
            inputs,
            outputs,
        } = built
        else {
            panic!("Reshape must be a kernel")
        };
        // Only the data is read at run time: the template is captured.
        assert_eq!(inputs, vec![0]);
        assert_eq!(dims_of(&outputs[0]), vec![N, k(3136)]);
        for batch in [3usize, 1] {
            let t = iota(&[batch, 64, 7, 7]);
            let out = kernel.run(std::slice::from_ref(&t), &RunCtx { batch }).unwrap();
            assert_eq!(out[0].dims(), &[batch, 3136]);
            assert_eq!(f32s(&out[0]), f32s(&t));
        }
    }
}

/// The dynamo exporter's `Shape(start=0, end=1) -> Concat -> Reshape`.
#[test]
fn dynamo_shape_slice_pattern_folds() {
    let x = In::Sym(iota(&[2, 8, 4]), vec![N, k(8), k(4)]);
    let s = exec(
        "Shape",
        18,
        vec![a_int("start", 0), a_int("end", 1)],
        std::slice::from_ref(&x),
        2,
    );
    assert_eq!(known_dims(&s.facts[0]), vec![N]);
    let c = exec(
        "Concat",
        18,
        vec![a_int("axis", 0)],
        &[In::Dims(known_dims(&s.facts[0]), false), In::Const(ti(&[32]))],
        2,
    );
    assert_eq!(known_dims(&c.facts[0]), vec![N, k(32)]);
    let o = exec(
        "Reshape",
        18,
        vec![a_int("allowzero", 1)],
        &[x, In::Dims(known_dims(&c.facts[0]), false)],
        2,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(32)]);
    assert_eq!(o.values[0].dims(), &[2, 32]);
}

// ------------------------------------------------------------ Flatten

#[test]
fn flatten_axes() {
    let x = In::Rt(iota(&[2, 3, 4, 5]));
    let cases: [(i64, [usize; 2]); 6] = [
        (1, [2, 60]),
        (0, [1, 120]),
        (4, [120, 1]),
        (-1, [24, 5]),
        (-2, [6, 20]),
        (-4, [1, 120]),
    ];
    for (axis, want) in cases {
        let o = exec(
            "Flatten",
            13,
            vec![a_int("axis", axis)],
            std::slice::from_ref(&x),
            1,
        );
        assert_eq!(o.values[0].dims(), &want, "axis {axis}");
        assert_eq!(dims_of(&o.facts[0]), vec![k(want[0] as i64), k(want[1] as i64)]);
        assert_eq!(f32s(&o.values[0]), f32s(&iota(&[120])));
    }
    let o = exec("Flatten", 13, vec![], std::slice::from_ref(&x), 1);
    assert_eq!(o.values[0].dims(), &[2, 60]);
    let e = build_err("Flatten", 13, vec![a_int("axis", 5)], std::slice::from_ref(&x));
    assert!(e.contains("out of range"), "{e}");
    let e = build_err("Flatten", 13, vec![a_int("axis", -5)], &[x]);
    assert!(e.contains("out of range"), "{e}");
}

#[test]
fn flatten_symbolic_batch() {
    let x = In::Sym(iota(&[3, 4, 5]), vec![N, k(4), k(5)]);
    let o = exec("Flatten", 13, vec![], std::slice::from_ref(&x), 3);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(20)]);
    let o = exec("Flatten", 13, vec![a_int("axis", -1)], &[x], 3);
    assert_eq!(
        dims_of(&o.facts[0]),
        vec![Dim::Affine { coeff: 4, offset: 0 }, k(5)]
    );
    assert_eq!(o.values[0].dims(), &[12, 5]);
}

// ------------------------------------------------------------ Transpose

#[test]
fn transpose_with_perm() {
    let x = iota(&[2, 3, 4]);
    let o = exec(
        "Transpose",
        13,
        vec![a_ints("perm", &[1, 0, 2])],
        &[In::Rt(x.clone())],
        1,
    );
    assert_eq!(o.values[0].dims(), &[3, 2, 4]);
    assert_eq!(f32s(&o.values[0]), f32s(&x.permute((1, 0, 2)).unwrap()));
    // [N, H, W, C] -> [N, C, H, W], symbolic batch.
    let x = iota(&[2, 3, 4, 5]);
    let o = exec(
        "Transpose",
        13,
        vec![a_ints("perm", &[0, 3, 1, 2])],
        &[In::Sym(x.clone(), vec![N, k(3), k(4), k(5)])],
        2,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(5), k(3), k(4)]);
    assert!(o.values[0].is_contiguous());
    // out[n, c, h, w] = x[n, h, w, c]: out[1, 2, 0, 3] = x[1, 0, 3, 2] = 60 + 15 + 2.
    let v = o.values[0].to_dtype(DType::F32).unwrap();
    let got: f32 = v
        .get(1)
        .unwrap()
        .get(2)
        .unwrap()
        .get(0)
        .unwrap()
        .get(3)
        .unwrap()
        .to_scalar()
        .unwrap();
    assert_eq!(got, 77.0);
    let e = build_err(
        "Transpose",
        13,
        vec![a_ints("perm", &[0, 0, 1])],
        &[In::Rt(iota(&[2, 3, 4]))],
    );
    assert!(e.contains("repeats"), "{e}");
    let e = build_err(
        "Transpose",
        13,
        vec![a_ints("perm", &[1, 0])],
        &[In::Rt(iota(&[2, 3, 4]))],
    );
    assert!(e.contains("rank 3"), "{e}");
}

#[test]
fn transpose_without_perm_reverses_rank_4() {
    let x = iota(&[2, 3, 4, 5]);
    let o = exec(
        "Transpose",
        13,
        vec![],
        &[In::Sym(x.clone(), vec![N, k(3), k(4), k(5)])],
        2,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![k(5), k(4), k(3), N]);
    assert_eq!(o.values[0].dims(), &[5, 4, 3, 2]);
    // out[d, c, b, a] = x[a, b, c, d]: out[4, 3, 2, 1] = x[1, 2, 3, 4] = 60 + 40 + 15 + 4.
    let got: f32 = o.values[0]
        .get(4)
        .unwrap()
        .get(3)
        .unwrap()
        .get(2)
        .unwrap()
        .get(1)
        .unwrap()
        .to_scalar()
        .unwrap();
    assert_eq!(got, 119.0);
    assert_eq!(f32s(&o.values[0]), f32s(&x.permute((3, 2, 1, 0)).unwrap()));
}
