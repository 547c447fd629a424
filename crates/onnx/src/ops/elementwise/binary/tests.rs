use super::super::test_util::*;
use super::*;
use crate::fact::Dim;
use candle_core::Device;

fn rt(v: &[f32], d: &[usize]) -> In {
    In::Rt(tn(v, d))
}

#[test]
fn add_sub_mul_div_broadcast() {
    let a = || rt(&[1., 2., 3., 4., 5., 6.], &[2, 3]);
    let b = || rt(&[10., 20., 30.], &[3]);
    assert_eq!(
        f32s(&eval("Add", 13, vec![], &[a(), b()])),
        [11., 22., 33., 14., 25., 36.]
    );
    assert_eq!(
        f32s(&eval("Sub", 13, vec![], &[a(), b()])),
        [-9., -18., -27., -6., -15., -24.]
    );
    assert_eq!(
        f32s(&eval("Mul", 13, vec![], &[a(), b()])),
        [10., 40., 90., 40., 100., 180.]
    );
    let col = rt(&[2., 4.], &[2, 1]);
    assert_eq!(
        f32s(&eval("Div", 13, vec![], &[a(), col])),
        [0.5, 1., 1.5, 1., 1.25, 1.5]
    );
    // Scalar with a rank-2 tensor; the fact is the broadcast shape.
    let (out, facts, _) = eval_full(
        "Add",
        7,
        vec![],
        &[In::Const(Tensor::new(1f32, &Device::Cpu).unwrap()), a()],
        1,
        1,
    )
    .unwrap();
    assert_eq!(f32s(&out[0]), [2., 3., 4., 5., 6., 7.]);
    assert_eq!(
        facts[0].shape.as_deref(),
        Some(&[Dim::known(2), Dim::known(3)][..])
    );
}

#[test]
fn symbolic_batch_shape_in_fact() {
    let x = In::RtShape(tn(&[1.; 12], &[3, 4]), vec![Dim::batch(), Dim::known(4)]);
    let b = In::Const(t1(&[1., 2., 3., 4.]));
    let (out, facts, _) = eval_full("Add", 14, vec![], &[x, b], 1, 3).unwrap();
    assert_eq!(
        facts[0].shape.as_deref(),
        Some(&[Dim::batch(), Dim::known(4)][..])
    );
    assert_eq!(out[0].dims(), &[3, 4]);
}

#[test]
fn integer_div_truncates_toward_zero() {
    let a = In::Rt(ti(&[7, -7, 7, -7, 6], &[5]));
    let b = In::Rt(ti(&[2, 2, -2, -2, 3], &[5]));
    let out = eval("Div", 14, vec![], &[a, b]);
    assert_eq!(out.dtype(), DType::I64);
    assert_eq!(i64s(&out), [3, -3, -3, 3, 2]);
    // Division by zero is an error, not a panic.
    let a = In::Rt(ti(&[1, 2], &[2]));
    let b = In::Rt(ti(&[1, 0], &[2]));
    assert!(eval_full("Div", 14, vec![], &[a, b], 1, 1).is_err());
}

#[test]
fn uint8_arithmetic_wraps() {
    let a = In::Rt(Tensor::new(&[250u8, 3], &Device::Cpu).unwrap());
    let b = In::Rt(Tensor::new(&[10u8, 5], &Device::Cpu).unwrap());
    // Bool/uint8 Add is allowed on uint8 data; it wraps modulo 256.
    let out = eval("Add", 14, vec![], &[a, b]);
    assert_eq!(out.to_vec1::<u8>().unwrap(), [4, 8]);
}

#[test]
fn mixed_dtypes_are_a_model_error() {
    let a = rt(&[1.], &[1]);
    let b = In::Rt(ti(&[1], &[1]));
    let e = build("Add", 14, vec![], &[a, b], 1)
        .err()
        .expect("must fail")
        .to_string();
    assert!(e.contains("different dtypes"), "{e}");
}

#[test]
fn pow_real_semantics() {
    let x = || rt(&[-2., 2., -8., 4., 0., -3.], &[6]);
    let y = || rt(&[3., 0.5, 2., -1., 0., 0.5], &[6]);
    let want = [-8., std::f32::consts::SQRT_2, 64., 0.25, 1., f32::NAN];
    let host = f32s(&eval("Pow", 15, vec![], &[x(), y()]));
    assert_close(&host, &want, 1e-6);
    // The candle-op path (other devices) agrees.
    let c = pow_candle(
        &tn(&[-2., 2., -8., 4., 0., -3.], &[6]),
        &tn(&[3., 0.5, 2., -1., 0., 0.5], &[6]),
    )
    .unwrap();
    assert_close(&f32s(&c), &want, 1e-5);
    // Constant scalar exponents, integer exponent type.
    for (e, want) in [
        (2i64, [4., 4., 64., 16., 0., 9.]),
        (3, [-8., 8., -512., 64., 0., -27.]),
    ] {
        let ex = In::Const(Tensor::new(e, &Device::Cpu).unwrap());
        match build("Pow", 15, vec![], &[x(), ex], 1).unwrap() {
            Built::Kernel { inputs, .. } => assert_eq!(inputs, vec![0]),
            Built::Folded(_) => panic!("runtime base must not fold"),
        }
        let ex = In::Const(Tensor::new(e, &Device::Cpu).unwrap());
        assert_close(&f32s(&eval("Pow", 15, vec![], &[x(), ex])), &want, 1e-6);
    }
    let ex = In::Const(Tensor::new(0.5f32, &Device::Cpu).unwrap());
    assert_close(
        &f32s(&eval("Pow", 15, vec![], &[rt(&[4., 9.], &[2]), ex])),
        &[2., 3.],
        1e-6,
    );
    // Integer base.
    let out = eval(
        "Pow",
        15,
        vec![],
        &[In::Rt(ti(&[2, -3, 5], &[3])), In::Rt(ti(&[10, 3, 0], &[3]))],
    );
    assert_eq!(i64s(&out), [1024, -27, 1]);
}

#[test]
fn variadic_max_min_sum_mean() {
    let a = || rt(&[1., 5., 3.], &[3]);
    let b = || rt(&[4., 2., 6.], &[3]);
    let c = || rt(&[0.], &[1]);
    assert_eq!(f32s(&eval("Max", 13, vec![], &[a(), b(), c()])), [4., 5., 6.]);
    assert_eq!(f32s(&eval("Min", 13, vec![], &[a(), b(), c()])), [0., 0., 0.]);
    assert_eq!(f32s(&eval("Sum", 13, vec![], &[a(), b(), c()])), [5., 7., 9.]);
    assert_eq!(f32s(&eval("Mean", 13, vec![], &[a(), b()])), [2.5, 3.5, 4.5]);
    assert_eq!(f32s(&eval("Max", 13, vec![], &[a()])), [1., 5., 3.]);
    // Broadcasting across inputs.
    let col = rt(&[10., 0.], &[2, 1]);
    assert_eq!(
        f32s(&eval("Max", 13, vec![], &[a(), col])),
        [10., 10., 10., 1., 5., 3.]
    );
    assert!(build("Mean", 13, vec![], &[In::Rt(ti(&[1], &[1]))], 1).is_err());
}

#[test]
fn comparisons_output_bool() {
    let a = || rt(&[1., 2., 3.], &[3]);
    let b = || rt(&[2.], &[1]);
    for (op, want) in [
        ("Equal", [0u8, 1, 0]),
        ("Less", [1, 0, 0]),
        ("Greater", [0, 0, 1]),
        ("LessOrEqual", [1, 1, 0]),
        ("GreaterOrEqual", [0, 1, 1]),
    ] {
        let out = eval(op, 16, vec![], &[a(), b()]);
        assert_eq!(out.dtype(), DType::U8, "{op}");
        assert_eq!(out.to_vec1::<u8>().unwrap(), want, "{op}");
    }
    let out = eval(
        "Equal",
        11,
        vec![],
        &[In::Rt(ti(&[3, -1], &[2])), In::Rt(ti(&[-1], &[1]))],
    );
    assert_eq!(out.to_vec1::<u8>().unwrap(), [0, 1]);
}

#[test]
fn logic_ops() {
    let b = |v: &[u8]| In::Rt(Tensor::new(v, &Device::Cpu).unwrap());
    let (x, y) = (|| b(&[0, 0, 1, 1]), || b(&[0, 1, 0, 1]));
    assert_eq!(
        eval("And", 7, vec![], &[x(), y()]).to_vec1::<u8>().unwrap(),
        [0, 0, 0, 1]
    );
    assert_eq!(
        eval("Or", 7, vec![], &[x(), y()]).to_vec1::<u8>().unwrap(),
        [0, 1, 1, 1]
    );
    assert_eq!(
        eval("Xor", 7, vec![], &[x(), y()]).to_vec1::<u8>().unwrap(),
        [0, 1, 1, 0]
    );
    assert!(build("And", 7, vec![], &[rt(&[1.], &[1]), rt(&[1.], &[1])], 1).is_err());
}

#[test]
fn where_broadcasts_all_three() {
    let c = In::Rt(Tensor::from_vec(vec![1u8, 0], (2, 1), &Device::Cpu).unwrap());
    let x = rt(&[1., 2., 3.], &[1, 3]);
    let y = In::Const(Tensor::new(-1f32, &Device::Cpu).unwrap());
    let (out, facts, _) = eval_full("Where", 16, vec![], &[c, x, y], 1, 1).unwrap();
    assert_eq!(out[0].dims(), &[2, 3]);
    assert_eq!(f32s(&out[0]), [1., 2., 3., -1., -1., -1.]);
    assert_eq!(
        facts[0].shape.as_deref(),
        Some(&[Dim::known(2), Dim::known(3)][..])
    );
    // Integer branches.
    let c = In::Rt(Tensor::new(&[0u8, 1], &Device::Cpu).unwrap());
    let out = eval(
        "Where",
        9,
        vec![],
        &[c, In::Rt(ti(&[5, 6], &[2])), In::Rt(ti(&[7], &[1]))],
    );
    assert_eq!(i64s(&out), [7, 6]);
    // The condition must be bool.
    assert!(build(
        "Where",
        9,
        vec![],
        &[rt(&[1.], &[1]), rt(&[1.], &[1]), rt(&[1.], &[1])],
        1
    )
    .is_err());
}

#[test]
fn prelu_slope_broadcast() {
    let x = rt(&[-1., 2., -3., 4., -5., 6.], &[1, 3, 2]);
    let slope = In::Const(tn(&[0.1, 0.2, 0.3], &[3, 1]));
    assert_close(
        &f32s(&eval("PRelu", 16, vec![], &[x, slope])),
        &[-0.1, 2., -0.6, 4., -1.5, 6.],
        1e-6,
    );
    let bad = build(
        "PRelu",
        16,
        vec![],
        &[rt(&[1.], &[1]), In::Const(tn(&[1., 1.], &[2, 1]))],
        1,
    );
    assert!(bad.is_err());
}

#[test]
fn mod_takes_the_divisor_or_the_dividend_sign() {
    let x = || In::Rt(ti(&[-4, 7, -7, -5], &[4]));
    let y = || In::Rt(ti(&[3, -3, 3, 2], &[4]));
    assert_eq!(i64s(&eval("Mod", 13, vec![], &[x(), y()])), [2, -2, 2, 1]);
    assert_eq!(
        i64s(&eval("Mod", 13, vec![attr_i("fmod", 1)], &[x(), y()])),
        [-1, 1, -1, -1]
    );
    let xf = || rt(&[-4.5, 7.0, -5.0, 1.0], &[4]);
    let yf = || rt(&[3.0, -3.0, f32::INFINITY, 0.0], &[4]);
    let fmod0 = f32s(&eval("Mod", 13, vec![], &[xf(), yf()]));
    assert_eq!(&fmod0[..3], [1.5, -2.0, f32::INFINITY]);
    assert!(fmod0[3].is_nan());
    let fmod1 = f32s(&eval("Mod", 13, vec![attr_i("fmod", 1)], &[xf(), yf()]));
    assert_eq!(&fmod1[..3], [-1.5, 1.0, -5.0]);
    let bad = crate::ops::elementwise::test_util::build("Mod", 13, vec![attr_i("fmod", 2)], &[xf(), yf()], 1);
    assert!(bad.is_err());
}
