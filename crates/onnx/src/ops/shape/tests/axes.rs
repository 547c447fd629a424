//! Squeeze, Unsqueeze, Concat and Gather.

use super::*;

// ------------------------------------------------------------ Squeeze / Unsqueeze

#[test]
fn squeeze_both_opsets() {
    let x = In::Rt(iota(&[1, 3, 1, 2]));
    let o = exec(
        "Squeeze",
        11,
        vec![a_ints("axes", &[0, -2])],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dims(), &[3, 2]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(3), k(2)]);
    let o = exec("Squeeze", 13, vec![], &[x.clone(), In::Const(ti(&[2]))], 1);
    assert_eq!(o.values[0].dims(), &[1, 3, 2]);
    // Opset 13 ignores the old attribute and takes the input.
    let o = exec(
        "Squeeze",
        13,
        vec![a_ints("axes", &[0])],
        &[x.clone(), In::Const(ti(&[-2]))],
        1,
    );
    assert_eq!(o.values[0].dims(), &[1, 3, 2]);
    // No axes: every dim known to be 1.
    let o = exec("Squeeze", 13, vec![], std::slice::from_ref(&x), 1);
    assert_eq!(o.values[0].dims(), &[3, 2]);
    let o = exec("Squeeze", 11, vec![], std::slice::from_ref(&x), 1);
    assert_eq!(o.values[0].dims(), &[3, 2]);
    let e = build_err("Squeeze", 13, vec![], &[x, In::Const(ti(&[1]))]);
    assert!(e.contains("size 3"), "{e}");
}

#[test]
fn squeeze_without_axes_keeps_the_batch() {
    let x = In::Sym(iota(&[1, 1, 4]), vec![N, k(1), k(4)]);
    let o = exec("Squeeze", 13, vec![], &[x], 1);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(4)]);
    assert_eq!(o.values[0].dims(), &[1, 4]);
}

#[test]
fn unsqueeze_both_opsets() {
    let x = In::Rt(iota(&[3, 4]));
    let o = exec(
        "Unsqueeze",
        11,
        vec![a_ints("axes", &[0, 3])],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dims(), &[1, 3, 4, 1]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(1), k(3), k(4), k(1)]);
    let o = exec("Unsqueeze", 13, vec![], &[x.clone(), In::Const(ti(&[-1]))], 1);
    assert_eq!(o.values[0].dims(), &[3, 4, 1]);
    let o = exec("Unsqueeze", 13, vec![], &[x.clone(), In::Const(ti(&[1, -1]))], 1);
    assert_eq!(o.values[0].dims(), &[3, 1, 4, 1]);
    assert_eq!(f32s(&o.values[0]), f32s(&iota(&[12])));
    let e = build_err("Unsqueeze", 13, vec![], &[x.clone(), In::Const(ti(&[0, 0]))]);
    assert!(e.contains("repeat"), "{e}");
    let e = build_err("Unsqueeze", 13, vec![], &[x.clone(), In::Const(ti(&[3]))]);
    assert!(e.contains("out of range"), "{e}");
    let e = build_err("Unsqueeze", 13, vec![], &[x]);
    assert!(e.contains("required"), "{e}");
}

#[test]
fn squeeze_unsqueeze_of_dims_values() {
    let o = exec(
        "Unsqueeze",
        13,
        vec![],
        &[In::Dims(vec![N], true), In::Const(ti(&[0]))],
        4,
    );
    assert!(o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![k(1)]);
    assert_eq!(i64s(&o.values[0]), vec![4]);
    let o = exec(
        "Squeeze",
        13,
        vec![],
        &[In::Dims(vec![N], false), In::Const(ti(&[0]))],
        4,
    );
    assert!(o.folded);
    assert_eq!(o.facts[0].rank(), Some(0));
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    let o = exec("Squeeze", 11, vec![], &[In::Dims(vec![N], false)], 4);
    assert!(o.folded);
    assert_eq!(o.facts[0].rank(), Some(0));
}

// ------------------------------------------------------------ Concat

#[test]
fn concat_negative_axis() {
    let a = iota(&[2, 2]);
    let b = (iota(&[2, 3]) + 10.0).unwrap();
    let o = exec(
        "Concat",
        13,
        vec![a_int("axis", -1)],
        &[In::Rt(a.clone()), In::Const(b.clone())],
        1,
    );
    assert_eq!(o.values[0].dims(), &[2, 5]);
    assert_eq!(
        f32s(&o.values[0]),
        vec![0., 1., 10., 11., 12., 2., 3., 13., 14., 15.]
    );
    let o = exec(
        "Concat",
        13,
        vec![a_int("axis", 0)],
        &[In::Rt(a.clone()), In::Rt(a.clone())],
        1,
    );
    assert_eq!(o.values[0].dims(), &[4, 2]);
    let e = build_err(
        "Concat",
        13,
        vec![a_int("axis", 0)],
        &[In::Rt(a.clone()), In::Rt(b)],
    );
    assert!(e.contains("disagree"), "{e}");
    let e = build_err("Concat", 13, vec![], &[In::Rt(a)]);
    assert!(e.contains("axis"), "{e}");
}

#[test]
fn concat_symbolic_shapes() {
    let a = In::Sym(iota(&[3, 2]), vec![N, k(2)]);
    let b = In::Sym(iota(&[3, 5]), vec![N, k(5)]);
    let o = exec("Concat", 13, vec![a_int("axis", 1)], &[a.clone(), b], 3);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(7)]);
    assert_eq!(o.values[0].dims(), &[3, 7]);
    let o = exec("Concat", 13, vec![a_int("axis", 0)], &[a.clone(), a], 3);
    assert_eq!(
        dims_of(&o.facts[0]),
        vec![Dim::Affine { coeff: 2, offset: 0 }, k(2)]
    );
    assert_eq!(o.values[0].dims(), &[6, 2]);
}

#[test]
fn concat_dims_values() {
    let o = exec(
        "Concat",
        13,
        vec![a_int("axis", 0)],
        &[
            In::Dims(vec![N, k(3)], false),
            In::Const(ti(&[-1])),
            In::Dims(vec![N.add(k(1))], false),
        ],
        2,
    );
    assert!(o.folded);
    assert_eq!(
        known_dims(&o.facts[0]),
        vec![N, k(3), k(-1), Dim::Affine { coeff: 1, offset: 1 }]
    );
    assert_eq!(i64s(&o.values[0]), vec![2, 3, -1, 3]);
}

// ------------------------------------------------------------ Gather

#[test]
fn gather_axis0_2d_and_negative_indices() {
    let data = iota(&[4, 3]);
    let idx = ti(&[0, -1, 2, -4]).reshape((2, 2)).unwrap();
    // Run-time indices into a constant table (the host path) ...
    let o = exec(
        "Gather",
        13,
        vec![],
        &[In::Const(data.clone()), In::Rt(idx.clone())],
        1,
    );
    assert!(!o.folded);
    assert_eq!(o.values[0].dims(), &[2, 2, 3]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(2), k(2), k(3)]);
    let want = vec![0., 1., 2., 9., 10., 11., 6., 7., 8., 0., 1., 2.];
    assert_eq!(f32s(&o.values[0]), want);
    // ... into run-time data (index_select) ...
    let o = exec(
        "Gather",
        13,
        vec![],
        &[In::Rt(data.clone()), In::Rt(idx.clone())],
        1,
    );
    assert_eq!(f32s(&o.values[0]), want);
    // ... and constant indices into run-time data.
    let o = exec(
        "Gather",
        13,
        vec![a_int("axis", 0)],
        &[In::Rt(data.clone()), In::Const(idx)],
        1,
    );
    assert_eq!(f32s(&o.values[0]), want);
    let e = build_err("Gather", 13, vec![], &[In::Rt(data.clone()), In::Const(ti(&[4]))]);
    assert!(e.contains("out of range"), "{e}");
    let e = run_err("Gather", 13, vec![], &[In::Const(data), In::Rt(ti(&[-5]))]);
    assert!(e.contains("out of range"), "{e}");
}

#[test]
fn gather_axis1_negative_and_2d_indices() {
    let data = iota(&[2, 4, 2]);
    let idx = ti(&[-1, 1, 0, -3, 3, 2]).reshape((3, 2)).unwrap();
    // out[i, a, b, j] = data[i, norm(idx[a, b]), j], idx = [[3, 1], [0, 1], [3, 2]].
    let rows = [3i64, 1, 0, 1, 3, 2];
    let mut want = Vec::new();
    for i in 0..2 {
        for &r in &rows {
            for j in 0..2 {
                want.push((i * 8 + r * 2 + j) as f32);
            }
        }
    }
    for ins in [
        [In::Rt(data.clone()), In::Rt(idx.clone())],
        [In::Rt(data.clone()), In::Const(idx.clone())],
        [In::Const(data.clone()), In::Rt(idx.clone())],
    ] {
        let o = exec("Gather", 13, vec![a_int("axis", 1)], &ins, 1);
        assert_eq!(o.values[0].dims(), &[2, 3, 2, 2]);
        assert_eq!(f32s(&o.values[0]), want);
    }
    let o = exec(
        "Gather",
        13,
        vec![a_int("axis", -2)],
        &[In::Rt(data.clone()), In::Const(idx)],
        1,
    );
    assert_eq!(f32s(&o.values[0]), want);
}

#[test]
fn gather_scalar_index_drops_the_axis() {
    let x = In::Sym(iota(&[2, 3, 4]), vec![N, k(3), k(4)]);
    let o = exec(
        "Gather",
        13,
        vec![a_int("axis", 1)],
        &[x.clone(), In::Const(ti0(-1))],
        2,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(4)]);
    assert_eq!(f32s(&o.values[0]), vec![8., 9., 10., 11., 20., 21., 22., 23.]);
    // Negative index on the symbolic batch axis: normalised at run time.
    let o = exec("Gather", 13, vec![a_int("axis", 0)], &[x, In::Const(ti0(-1))], 2);
    assert_eq!(dims_of(&o.facts[0]), vec![k(3), k(4)]);
    assert_eq!(f32s(&o.values[0])[0], 12.0);
}

/// The tunnel model's embedding: `obs[:, c]` of an int64 `[B, 3, 12, 20]`
/// observation, then rows of a `[2, 16]` table.
#[test]
fn gather_embedding_lookup() {
    let b = 2usize;
    let obs: Vec<i64> = (0..b * 3 * 12 * 20)
        .map(|i| ((i * 7 + i / 5) % 2) as i64)
        .collect();
    let obs = Tensor::from_vec(obs, (b, 3, 12, 20), &Device::Cpu).unwrap();
    let x = In::Sym(obs.clone(), vec![N, k(3), k(12), k(20)]);
    let sel = exec("Gather", 17, vec![a_int("axis", 1)], &[x, In::Const(ti0(1))], b);
    assert_eq!(dims_of(&sel.facts[0]), vec![N, k(12), k(20)]);
    assert_eq!(sel.facts[0].dtype, DType::I64);
    let table = (iota(&[2, 16]) * 0.5).unwrap();
    let emb = exec(
        "Gather",
        17,
        vec![],
        &[
            In::Const(table.clone()),
            In::Sym(sel.values[0].clone(), vec![N, k(12), k(20)]),
        ],
        b,
    );
    assert_eq!(dims_of(&emb.facts[0]), vec![N, k(12), k(20), k(16)]);
    assert_eq!(emb.values[0].dims(), &[b, 12, 20, 16]);
    let channel: Vec<i64> = i64s(&obs.narrow(1, 1, 1).unwrap());
    let rows = f32s(&table);
    let want: Vec<f32> = channel
        .iter()
        .flat_map(|&c| rows[c as usize * 16..(c as usize + 1) * 16].to_vec())
        .collect();
    assert_eq!(f32s(&emb.values[0]), want);
    // The generic path gives the same.
    let generic = exec(
        "Gather",
        17,
        vec![],
        &[
            In::Rt(table),
            In::Sym(sel.values[0].clone(), vec![N, k(12), k(20)]),
        ],
        b,
    );
    assert_eq!(f32s(&generic.values[0]), want);
}

/// Strided run-time indices (views) are read in place, block by block.
#[test]
fn gather_strided_indices() {
    let table = iota(&[3, 2]);
    let base = ti(&[0, 1, 2, 2, 1, 0, 0, 2, 1, 1, 0, 2])
        .reshape((2, 3, 2))
        .unwrap();
    let views = [
        base.transpose(0, 2).unwrap(),
        base.narrow(1, 1, 2).unwrap(),
        base.narrow(2, 1, 1).unwrap(),
    ];
    for idx in views {
        assert!(!idx.is_contiguous());
        let want: Vec<f32> = i64s(&idx)
            .iter()
            .flat_map(|&r| [2. * r as f32, 2. * r as f32 + 1.])
            .collect();
        for table_in in [In::Const(table.clone()), In::Rt(table.clone())] {
            let o = exec("Gather", 13, vec![], &[table_in, In::Rt(idx.clone())], 1);
            let mut shape = idx.dims().to_vec();
            shape.push(2);
            assert_eq!(o.values[0].dims(), shape.as_slice());
            assert_eq!(f32s(&o.values[0]), want);
        }
    }
}

#[test]
fn gather_on_dims_values() {
    let d = In::Dims(vec![N, k(64), k(7), k(7)], false);
    let o = exec("Gather", 13, vec![], &[d.clone(), In::Const(ti0(0))], 3);
    assert!(o.folded);
    assert_eq!(o.facts[0].rank(), Some(0));
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    let o = exec("Gather", 13, vec![], &[d.clone(), In::Const(ti(&[-1, 0]))], 3);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![k(7), N]);
    let o = exec("Gather", 13, vec![], &[d.clone(), In::Const(ti(&[1, 2]))], 3);
    assert!(o.facts[0].as_const().is_some());
    // Run-time indices into a dims value: materialised and gathered.
    let o = exec("Gather", 13, vec![], &[d, In::Rt(ti(&[0, 1]))], 3);
    assert!(!o.folded);
    assert_eq!(i64s(&o.values[0]), vec![3, 64]);
}
