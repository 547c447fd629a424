//! Slice, Expand, Tile, Identity, Dropout, Constant and ConstantOfShape.

use super::*;

// ------------------------------------------------------------ Slice

fn slice10(
    x: In,
    starts: &[i64],
    ends: &[i64],
    axes: Option<&[i64]>,
    steps: Option<&[i64]>,
    batch: usize,
) -> Out {
    let mut ins = vec![x, In::Const(ti(starts)), In::Const(ti(ends))];
    ins.push(axes.map_or(In::Absent, |a| In::Const(ti(a))));
    ins.push(steps.map_or(In::Absent, |s| In::Const(ti(s))));
    exec("Slice", 13, vec![], &ins, batch)
}

#[test]
fn slice_opset9_attributes() {
    let x = In::Rt(iota(&[3, 4]));
    let o = exec(
        "Slice",
        9,
        vec![
            a_ints("starts", &[1, 0]),
            a_ints("ends", &[1000, -1]),
            a_ints("axes", &[0, 1]),
        ],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dims(), &[2, 3]);
    assert_eq!(f32s(&o.values[0]), vec![4., 5., 6., 8., 9., 10.]);
    // Without axes: the first len(starts) axes.
    let o = exec(
        "Slice",
        9,
        vec![a_ints("starts", &[-1]), a_ints("ends", &[3])],
        &[x],
        1,
    );
    assert_eq!(o.values[0].dims(), &[1, 4]);
    assert_eq!(f32s(&o.values[0]), vec![8., 9., 10., 11.]);
}

#[test]
fn slice_inputs_clamping() {
    let x = In::Rt(iota(&[10]));
    let cases: [(i64, i64, Vec<f32>); 5] = [
        (2, 5, vec![2., 3., 4.]),
        (-3, i64::MAX, vec![7., 8., 9.]),
        (-100, 2, vec![0., 1.]),
        (8, 100, vec![8., 9.]),
        (5, 2, vec![]),
    ];
    for (s, e, want) in cases {
        let o = slice10(x.clone(), &[s], &[e], None, None, 1);
        assert_eq!(f32s(&o.values[0]), want, "{s}:{e}");
        assert_eq!(dims_of(&o.facts[0]), vec![k(want.len() as i64)]);
    }
    let o = slice10(x, &[1], &[9], Some(&[0]), Some(&[3]), 1);
    assert_eq!(f32s(&o.values[0]), vec![1., 4., 7.]);
}

#[test]
fn slice_negative_steps() {
    let x = In::Rt(iota(&[10]));
    let cases: [(i64, i64, i64, Vec<f32>); 5] = [
        (-1, i64::MIN, -1, (0..10).rev().map(|v| v as f32).collect()),
        (i64::MAX, i64::MIN, -3, vec![9., 6., 3., 0.]),
        (7, 2, -2, vec![7., 5., 3.]),
        (-2, -5, -1, vec![8., 7., 6.]),
        (2, 7, -1, vec![]),
    ];
    for (s, e, st, want) in cases {
        let o = slice10(x.clone(), &[s], &[e], Some(&[0]), Some(&[st]), 1);
        assert_eq!(f32s(&o.values[0]), want, "{s}:{e}:{st}");
        assert_eq!(dims_of(&o.facts[0]), vec![k(want.len() as i64)]);
    }
    // On a 2-D tensor along axis -1.
    let o = slice10(
        In::Rt(iota(&[2, 3])),
        &[-1],
        &[i64::MIN],
        Some(&[-1]),
        Some(&[-1]),
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![2., 1., 0., 5., 4., 3.]);
    let e = build_err(
        "Slice",
        13,
        vec![],
        &[
            In::Rt(iota(&[3])),
            In::Const(ti(&[0])),
            In::Const(ti(&[3])),
            In::Absent,
            In::Const(ti(&[0])),
        ],
    );
    assert!(e.contains("contain 0"), "{e}");
}

#[test]
fn slice_symbolic_batch() {
    let x = In::Sym(iota(&[5, 4]), vec![N, k(4)]);
    let o = slice10(x.clone(), &[1], &[i64::MAX], Some(&[0]), None, 5);
    assert_eq!(dims_of(&o.facts[0]), vec![N.sub(k(1)), k(4)]);
    assert_eq!(o.values[0].dims(), &[4, 4]);
    let o = slice10(x.clone(), &[0], &[-2], Some(&[0]), None, 5);
    assert_eq!(dims_of(&o.facts[0]), vec![N.sub(k(2)), k(4)]);
    assert_eq!(o.values[0].dims(), &[3, 4]);
    let o = slice10(x.clone(), &[0, 1], &[2, 3], Some(&[0, 1]), None, 5);
    assert_eq!(dims_of(&o.facts[0]), vec![Dim::Unknown, k(2)]);
    assert_eq!(o.values[0].dims(), &[2, 2]);
    // `x[:, :x.size(0)]`-style symbolic ends, resolved at run time.
    let o = exec(
        "Slice",
        13,
        vec![],
        &[
            x,
            In::Const(ti(&[0])),
            In::Dims(vec![N], false),
            In::Const(ti(&[0])),
        ],
        5,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(4)]);
    assert_eq!(o.values[0].dims(), &[5, 4]);
}

#[test]
fn slice_of_dims_value() {
    let d = In::Dims(vec![N, k(64), k(7), k(7)], false);
    let o = slice10(d.clone(), &[0], &[1], Some(&[0]), None, 2);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    let o = slice10(d.clone(), &[-2], &[i64::MAX], None, None, 2);
    assert!(o.facts[0].as_const().is_some());
    assert_eq!(known_dims(&o.facts[0]), vec![k(7), k(7)]);
    let o = slice10(d, &[-1], &[i64::MIN], None, Some(&[-2]), 2);
    assert_eq!(known_dims(&o.facts[0]), vec![k(7), k(64)]);
}

// ------------------------------------------------------------ Expand, Tile

#[test]
fn expand_broadcasts() {
    let x = In::Rt(tf(&[1., 2., 3.]).reshape((3, 1)).unwrap());
    let o = exec("Expand", 13, vec![], &[x.clone(), In::Const(ti(&[2, 1, 4]))], 1);
    assert_eq!(o.values[0].dims(), &[2, 3, 4]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(2), k(3), k(4)]);
    assert_eq!(f32s(&o.values[0])[..8], [1., 1., 1., 1., 2., 2., 2., 2.]);
    // A shape with 1 where the input is larger keeps the input's size.
    let o = exec("Expand", 13, vec![], &[x.clone(), In::Const(ti(&[1]))], 1);
    assert_eq!(o.values[0].dims(), &[3, 1]);
    let o = exec(
        "Expand",
        13,
        vec![],
        &[x.clone(), In::Dims(vec![N, k(3), k(2)], false)],
        2,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(3), k(2)]);
    assert_eq!(o.values[0].dims(), &[2, 3, 2]);
    let o = exec("Expand", 13, vec![], &[x.clone(), In::Rt(ti(&[3, 5]))], 1);
    assert_eq!(o.values[0].dims(), &[3, 5]);
    let e = build_err("Expand", 13, vec![], &[x, In::Const(ti(&[2, 4]))]);
    assert!(e.contains("broadcast"), "{e}");
}

#[test]
fn tile_repeats() {
    let x = In::Rt(iota(&[2, 2]));
    let o = exec("Tile", 13, vec![], &[x, In::Const(ti(&[1, 2]))], 1);
    assert_eq!(o.values[0].dims(), &[2, 4]);
    assert_eq!(f32s(&o.values[0]), vec![0., 1., 0., 1., 2., 3., 2., 3.]);
    let x = In::Sym(iota(&[3, 2]), vec![N, k(2)]);
    let o = exec("Tile", 13, vec![], &[x.clone(), In::Const(ti(&[2, 1]))], 3);
    assert_eq!(
        dims_of(&o.facts[0]),
        vec![Dim::Affine { coeff: 2, offset: 0 }, k(2)]
    );
    assert_eq!(o.values[0].dims(), &[6, 2]);
    let e = build_err("Tile", 13, vec![], &[x, In::Const(ti(&[2]))]);
    assert!(e.contains("rank 2"), "{e}");
}

// ------------------------------------------------------------ Identity, Dropout

#[test]
fn identity_passes_through() {
    let o = exec("Identity", 16, vec![], &[In::Rt(iota(&[2]))], 1);
    assert_eq!(f32s(&o.values[0]), vec![0., 1.]);
    let o = exec("Identity", 16, vec![], &[In::Dims(vec![N, k(2)], false)], 7);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![N, k(2)]);
}

#[test]
fn dropout_inference() {
    let x = In::Sym(iota(&[2, 3]), vec![N, k(3)]);
    let o = exec("Dropout", 13, vec![], std::slice::from_ref(&x), 2);
    assert_eq!(f32s(&o.values[0]), f32s(&iota(&[6])));
    let o = exec_n("Dropout", 13, vec![], &[x.clone(), In::Const(tf(&[0.5]))], 2, 2);
    assert_eq!(o.facts[1].dtype, DType::U8);
    assert_eq!(dims_of(&o.facts[1]), vec![N, k(3)]);
    assert_eq!(i64s(&o.values[1]), vec![1; 6]);
    // Before opset 10 the mask has the input's type.
    let o = exec_n(
        "Dropout",
        7,
        vec![a_float("ratio", 0.3)],
        std::slice::from_ref(&x),
        2,
        2,
    );
    assert_eq!(o.values[1].dtype(), DType::F32);
    let training = Tensor::new(&[1u8], &Device::Cpu).unwrap().reshape(()).unwrap();
    let e = build_err(
        "Dropout",
        13,
        vec![],
        &[x.clone(), In::Absent, In::Const(training)],
    );
    assert!(e.contains("training_mode"), "{e}");
    let off = Tensor::new(&[0u8], &Device::Cpu).unwrap().reshape(()).unwrap();
    let o = exec("Dropout", 13, vec![], &[x, In::Absent, In::Const(off)], 2);
    assert_eq!(o.values[0].dims(), &[2, 3]);
}

// ------------------------------------------------------------ Constant, ConstantOfShape

#[test]
fn constant_attributes() {
    let proto = TensorProto {
        dims: vec![2, 2],
        data_type: DataType::Float as i32,
        float_data: vec![1., 2., 3., 4.],
        ..Default::default()
    };
    let o = exec("Constant", 13, vec![a_tensor("value", proto)], &[], 1);
    assert!(o.folded);
    assert_eq!(o.values[0].dims(), &[2, 2]);
    assert_eq!(f32s(&o.values[0]), vec![1., 2., 3., 4.]);
    let o = exec("Constant", 13, vec![a_float("value_float", 2.5)], &[], 1);
    assert_eq!(o.values[0].rank(), 0);
    assert_eq!(f32s(&o.values[0]), vec![2.5]);
    let o = exec("Constant", 13, vec![a_floats("value_floats", &[1., -1.])], &[], 1);
    assert_eq!(f32s(&o.values[0]), vec![1., -1.]);
    let o = exec("Constant", 13, vec![a_int("value_int", 7)], &[], 1);
    assert_eq!(o.values[0].dtype(), DType::I64);
    assert_eq!(o.values[0].rank(), 0);
    let o = exec("Constant", 13, vec![a_ints("value_ints", &[-1, 3136])], &[], 1);
    assert_eq!(known_dims(&o.facts[0]), vec![k(-1), k(3136)]);
    let e = build_err("Constant", 13, vec![a_str("value_string", "hi")], &[]);
    assert!(e.contains("not supported"), "{e}");
    let e = build_err("Constant", 13, vec![], &[]);
    assert!(e.contains("none of the attributes"), "{e}");
}

#[test]
fn constant_of_shape() {
    let o = exec("ConstantOfShape", 13, vec![], &[In::Const(ti(&[2, 3]))], 1);
    assert!(o.folded);
    assert_eq!(o.values[0].dims(), &[2, 3]);
    assert_eq!(o.values[0].dtype(), DType::F32);
    assert_eq!(f32s(&o.values[0]), vec![0.; 6]);
    let value = TensorProto {
        dims: vec![1],
        data_type: DataType::Int64 as i32,
        int64_data: vec![5],
        ..Default::default()
    };
    let o = exec(
        "ConstantOfShape",
        13,
        vec![a_tensor("value", value.clone())],
        &[In::Dims(vec![N, k(2)], false)],
        3,
    );
    assert!(!o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(2)]);
    assert_eq!(o.facts[0].dtype, DType::I64);
    assert_eq!(i64s(&o.values[0]), vec![5; 6]);
    let o = exec(
        "ConstantOfShape",
        13,
        vec![a_tensor("value", value)],
        &[In::Rt(ti(&[2]))],
        3,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![Dim::Unknown]);
    assert_eq!(i64s(&o.values[0]), vec![5; 2]);
    // An empty shape is a scalar.
    let o = exec("ConstantOfShape", 13, vec![], &[In::Const(ti(&[]))], 1);
    assert_eq!(o.values[0].rank(), 0);
}
