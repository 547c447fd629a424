//! Split, Range, Pad and Cast.

use super::*;

// ------------------------------------------------------------ Split

#[test]
fn split_opset11_attribute_and_13_input() {
    let x = In::Rt(iota(&[2, 5]));
    let o = exec_n(
        "Split",
        11,
        vec![a_int("axis", -1), a_ints("split", &[2, 3])],
        std::slice::from_ref(&x),
        2,
        1,
    );
    assert_eq!(o.values[0].dims(), &[2, 2]);
    assert_eq!(f32s(&o.values[1]), vec![2., 3., 4., 7., 8., 9.]);
    assert_eq!(dims_of(&o.facts[1]), vec![k(2), k(3)]);
    let o = exec_n(
        "Split",
        13,
        vec![a_int("axis", 1)],
        &[x.clone(), In::Const(ti(&[4, 1]))],
        2,
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![0., 1., 2., 3., 5., 6., 7., 8.]);
    assert_eq!(f32s(&o.values[1]), vec![4., 9.]);
    // Even split into the node's outputs.
    let o = exec_n("Split", 13, vec![], &[In::Rt(iota(&[4, 2]))], 2, 1);
    assert_eq!(f32s(&o.values[1]), vec![4., 5., 6., 7.]);
    let e = match build(
        "Split",
        13,
        vec![a_int("axis", 1)],
        &[x, In::Const(ti(&[1, 1]))],
        2,
    ) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("sizes 1+1 != 5 must fail"),
    };
    assert!(e.contains("adds up to 2"), "{e}");
}

#[test]
fn split_opset18_num_outputs_uneven() {
    let x = In::Rt(iota(&[7]));
    let o = exec_n("Split", 18, vec![a_int("num_outputs", 3)], &[x], 3, 1);
    let sizes: Vec<usize> = o.values.iter().map(|t| t.dims()[0]).collect();
    assert_eq!(sizes, vec![3, 3, 1]);
    assert_eq!(f32s(&o.values[2]), vec![6.]);
    assert_eq!(dims_of(&o.facts[2]), vec![k(1)]);
    // On the symbolic batch: sizes resolved at run time.
    let x = In::Sym(iota(&[4, 2]), vec![N, k(2)]);
    let o = exec_n("Split", 18, vec![a_int("num_outputs", 2)], &[x], 2, 4);
    assert_eq!(o.values[1].dims(), &[2, 2]);
    assert_eq!(dims_of(&o.facts[0])[1], k(2));
}

#[test]
fn split_of_dims_value() {
    let d = In::Dims(vec![N, k(3), k(4)], false);
    let o = exec_n("Split", 13, vec![], &[d, In::Const(ti(&[1, 2]))], 2, 1);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    assert_eq!(known_dims(&o.facts[1]), vec![k(3), k(4)]);
}

// ------------------------------------------------------------ Range

#[test]
fn range_on_constants() {
    let o = exec(
        "Range",
        11,
        vec![],
        &[In::Const(ti0(1)), In::Const(ti0(10)), In::Const(ti0(3))],
        1,
    );
    assert!(o.folded);
    assert_eq!(i64s(&o.values[0]), vec![1, 4, 7]);
    let o = exec(
        "Range",
        11,
        vec![],
        &[In::Const(ti0(10)), In::Const(ti0(4)), In::Const(ti0(-2))],
        1,
    );
    assert_eq!(i64s(&o.values[0]), vec![10, 8, 6]);
    let f = |v: f32| In::Const(Tensor::new(v, &Device::Cpu).unwrap());
    let o = exec("Range", 11, vec![], &[f(0.0), f(1.0), f(0.25)], 1);
    assert_eq!(f32s(&o.values[0]), vec![0., 0.25, 0.5, 0.75]);
    let o = exec(
        "Range",
        11,
        vec![],
        &[In::Const(ti0(5)), In::Const(ti0(1)), In::Const(ti0(1))],
        1,
    );
    assert_eq!(o.values[0].dims(), &[0]);
    let e = build_err(
        "Range",
        11,
        vec![],
        &[In::Const(ti0(0)), In::Const(ti0(4)), In::Const(ti0(0))],
    );
    assert!(e.contains("delta is 0"), "{e}");
}

#[test]
fn range_symbolic_limit() {
    let o = exec(
        "Range",
        11,
        vec![],
        &[In::Const(ti0(0)), In::Dims(vec![N], true), In::Const(ti0(1))],
        4,
    );
    assert!(!o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![N]);
    assert_eq!(i64s(&o.values[0]), vec![0, 1, 2, 3]);
    // A batch-dependent value with a known length must not look constant.
    let ins = [
        In::Dims(vec![N], true),
        In::Dims(vec![N.add(k(2))], true),
        In::Const(ti0(1)),
    ];
    match build("Range", 11, vec![], &ins, 1).unwrap() {
        Built::Kernel { inputs, outputs, .. } => {
            assert_eq!(dims_of(&outputs[0]), vec![k(2)]);
            assert!(!inputs.is_empty());
        }
        Built::Folded(_) => panic!("must not fold"),
    }
    let o = exec("Range", 11, vec![], &ins, 5);
    assert_eq!(i64s(&o.values[0]), vec![5, 6]);
}

// ------------------------------------------------------------ Pad

#[test]
fn pad_constant_both_opsets() {
    let x = In::Rt(iota(&[2, 2]));
    // pads: [begin_0, begin_1, end_0, end_1].
    let o = exec(
        "Pad",
        11,
        vec![],
        &[
            x.clone(),
            In::Const(ti(&[0, 1, 1, 0])),
            In::Const(Tensor::new(9f32, &Device::Cpu).unwrap()),
        ],
        1,
    );
    assert_eq!(o.values[0].dims(), &[3, 3]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(3), k(3)]);
    assert_eq!(f32s(&o.values[0]), vec![9., 0., 1., 9., 2., 3., 9., 9., 9.]);
    let o = exec(
        "Pad",
        2,
        vec![a_ints("pads", &[1, 0, 0, 0]), a_float("value", -1.0)],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![-1., -1., 0., 1., 2., 3.]);
    // Default constant 0, no constant_value input.
    let o = exec("Pad", 13, vec![], &[x.clone(), In::Const(ti(&[0, 0, 0, 2]))], 1);
    assert_eq!(f32s(&o.values[0]), vec![0., 1., 0., 0., 2., 3., 0., 0.]);
    // Opset 18 axes input.
    let o = exec(
        "Pad",
        18,
        vec![],
        &[x, In::Const(ti(&[1, 1])), In::Absent, In::Const(ti(&[-1]))],
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![0., 0., 1., 0., 0., 2., 3., 0.]);
}

#[test]
fn pad_reflect_edge_and_crop() {
    let x = In::Rt(tf(&[1., 2., 3., 4.]));
    let o = exec(
        "Pad",
        13,
        vec![a_str("mode", "reflect")],
        &[x.clone(), In::Const(ti(&[2, 3]))],
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![3., 2., 1., 2., 3., 4., 3., 2., 1.]);
    let o = exec(
        "Pad",
        13,
        vec![a_str("mode", "edge")],
        &[x.clone(), In::Const(ti(&[2, 1]))],
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![1., 1., 1., 2., 3., 4., 4.]);
    let o = exec(
        "Pad",
        19,
        vec![a_str("mode", "wrap")],
        &[x.clone(), In::Const(ti(&[1, 2]))],
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![4., 1., 2., 3., 4., 1., 2.]);
    // Negative pads crop.
    let o = exec("Pad", 13, vec![], &[x.clone(), In::Const(ti(&[-1, 2]))], 1);
    assert_eq!(f32s(&o.values[0]), vec![2., 3., 4., 0., 0.]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(5)]);
    let e = build_err(
        "Pad",
        13,
        vec![a_str("mode", "wrap")],
        &[x.clone(), In::Const(ti(&[1, 1]))],
    );
    assert!(e.contains("not supported"), "{e}");
    let e = build_err("Pad", 13, vec![], &[x, In::Const(ti(&[1]))]);
    assert!(e.contains("2 values"), "{e}");
}

#[test]
fn pad_2d_reflect_symbolic_batch() {
    let x = In::Sym(iota(&[1, 2, 3]), vec![N, k(2), k(3)]);
    let o = exec(
        "Pad",
        13,
        vec![a_str("mode", "reflect")],
        &[x, In::Const(ti(&[0, 1, 1, 0, 1, 1]))],
        1,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(4), k(5)]);
    // Rows reflect [r1, r0, r1, r0], columns [c1, c0, c1, c2, c1].
    let want = vec![
        4., 3., 4., 5., 4., //
        1., 0., 1., 2., 1., //
        4., 3., 4., 5., 4., //
        1., 0., 1., 2., 1.,
    ];
    assert_eq!(f32s(&o.values[0]), want);
}

// ------------------------------------------------------------ Cast

#[test]
fn cast_dtypes() {
    let x = In::Rt(tf(&[-1.7, 0.0, 0.4, 2.9]));
    let o = exec(
        "Cast",
        13,
        vec![a_int("to", DataType::Int64 as i64)],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dtype(), DType::I64);
    assert_eq!(i64s(&o.values[0]), vec![-1, 0, 0, 2]);
    let o = exec(
        "Cast",
        13,
        vec![a_int("to", DataType::Bool as i64)],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dtype(), DType::U8);
    assert_eq!(i64s(&o.values[0]), vec![1, 0, 1, 1]);
    let o = exec(
        "Cast",
        13,
        vec![a_int("to", DataType::Double as i64)],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.facts[0].dtype, DType::F64);
    let o = exec(
        "Cast",
        13,
        vec![a_int("to", DataType::Float as i64)],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dtype(), DType::F32);
    let o = exec("CastLike", 15, vec![], &[x.clone(), In::Rt(ti(&[0]))], 1);
    assert_eq!(o.values[0].dtype(), DType::I64);
    let e = build_err("Cast", 13, vec![a_int("to", DataType::String as i64)], &[x]);
    assert!(e.contains("not supported"), "{e}");
}

#[test]
fn cast_of_dims_values() {
    let d = In::Dims(vec![N, k(4)], false);
    let o = exec(
        "Cast",
        13,
        vec![a_int("to", DataType::Int32 as i64)],
        std::slice::from_ref(&d),
        3,
    );
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![N, k(4)]);
    // To float: computed at run time from the materialised value.
    let o = exec("Cast", 13, vec![a_int("to", DataType::Float as i64)], &[d], 3);
    assert!(!o.folded);
    assert_eq!(f32s(&o.values[0]), vec![3., 4.]);
}
