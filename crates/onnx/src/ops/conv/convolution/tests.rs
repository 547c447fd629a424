//! Tests of the Conv kernel: every host path and layout against a direct
//! reference, fusion, errors, and (ignored) timings.
//!
//! Why one file of ~740 lines: every case goes through the same builder and
//! reference helpers (the first 300 lines); split them and each half
//! repeats the harness.

use super::super::test_util::*;
use super::*;
use candle_core::Device;
use candle_onnx::onnx::AttributeProto;
use legible_core::engine::conv::is_channels_last;

/// Build a Conv with constant W (and B) and run it on `x`.
fn conv(x: &Tensor, w: &Tensor, b: Option<&Tensor>, attrs: Vec<AttributeProto>) -> (Tensor, Fact) {
    let mut facts = vec![rt(x), cst(w)];
    let mut all = vec![x.clone(), w.clone()];
    if let Some(b) = b {
        facts.push(cst(b));
        all.push(b.clone());
    }
    let built = build_node("Conv", 11, attrs, &facts).unwrap();
    let (mut y, mut f) = run(&built, &all);
    (y.remove(0), f.remove(0))
}

fn ones(dims: &[usize]) -> Tensor {
    Tensor::ones(dims, DType::F32, &Device::Cpu).unwrap()
}

#[test]
fn valid_3x3_with_bias() {
    let b = tensor(&[1.0], &[1]);
    let (y, f) = conv(&iota(&[1, 1, 4, 4]), &ones(&[1, 1, 3, 3]), Some(&b), vec![]);
    assert_values(&y, &[1, 1, 2, 2], &[46., 55., 82., 91.]);
    assert_eq!(f.shape, Some(known(&[1, 1, 2, 2])));
}

#[test]
fn pads_and_stride() {
    let w = ones(&[1, 1, 3, 3]);
    let (y, _) = conv(&iota(&[1, 1, 4, 4]), &w, None, vec![ints("pads", &[1, 1, 1, 1])]);
    #[rustfmt::skip]
    assert_values(&y, &[1, 1, 4, 4], &[
        10., 18., 24., 18.,
        27., 45., 54., 39.,
        51., 81., 90., 63.,
        42., 66., 72., 50.,
    ]);
    let (y, _) = conv(
        &iota(&[1, 1, 4, 4]),
        &w,
        None,
        vec![ints("pads", &[1, 1, 1, 1]), ints("strides", &[2, 2])],
    );
    assert_values(&y, &[1, 1, 2, 2], &[10., 24., 51., 90.]);
    // Asymmetric pads: top 1, left 0, bottom 0, right 1.
    let (y, _) = conv(&iota(&[1, 1, 4, 4]), &w, None, vec![ints("pads", &[1, 0, 0, 1])]);
    assert_values(&y, &[1, 1, 3, 3], &[18., 24., 18., 45., 54., 39., 81., 90., 63.]);
}

#[test]
fn dilation() {
    let (y, _) = conv(
        &iota(&[1, 1, 4, 4]),
        &ones(&[1, 1, 3, 3]),
        None,
        vec![ints("pads", &[1, 1, 1, 1]), ints("dilations", &[2, 2])],
    );
    assert_values(&y, &[1, 1, 2, 2], &[40., 36., 24., 20.]);
}

#[test]
fn groups() {
    // 1x1 kernels (the direct, no-im2col path).
    let x = tensor(&[1., 2., 3., 4., 10., 20., 30., 40.], &[1, 2, 2, 2]);
    let (y, _) = conv(&x, &tensor(&[2., 3.], &[2, 1, 1, 1]), None, vec![int("group", 2)]);
    assert_values(&y, &[1, 2, 2, 2], &[2., 4., 6., 8., 30., 60., 90., 120.]);
    // 2x2 kernels, one per group.
    let w = tensor(&[1., 1., 1., 1., 1., 0., 0., -1.], &[2, 1, 2, 2]);
    let b = tensor(&[0.5, -0.5], &[2]);
    let (y, _) = conv(&x, &w, Some(&b), vec![int("group", 2)]);
    assert_values(&y, &[1, 2, 1, 1], &[10.5, -30.5]);
}

#[test]
fn auto_pad_same_stride_2() {
    let w = ones(&[1, 1, 3, 3]);
    let (y, f) = conv(
        &iota(&[1, 1, 4, 4]),
        &w,
        None,
        vec![string("auto_pad", "SAME_UPPER"), ints("strides", &[2, 2])],
    );
    assert_values(&y, &[1, 1, 2, 2], &[45., 39., 66., 50.]);
    assert_eq!(f.shape, Some(known(&[1, 1, 2, 2])));
    let (y, _) = conv(
        &iota(&[1, 1, 4, 4]),
        &w,
        None,
        vec![string("auto_pad", "SAME_LOWER"), ints("strides", &[2, 2])],
    );
    assert_values(&y, &[1, 1, 2, 2], &[10., 24., 51., 90.]);
    // 5x5, stride 2: out 3, total pad 2 -> 1 + 1 either way.
    let (y, _) = conv(
        &iota(&[1, 1, 5, 5]),
        &w,
        None,
        vec![string("auto_pad", "SAME_UPPER"), ints("strides", &[2, 2])],
    );
    let (z, _) = conv(
        &iota(&[1, 1, 5, 5]),
        &w,
        None,
        vec![ints("pads", &[1, 1, 1, 1]), ints("strides", &[2, 2])],
    );
    assert_close(&y, &z, 1e-6, "same_upper 5x5");
    let (y, _) = conv(
        &iota(&[1, 1, 5, 5]),
        &w,
        None,
        vec![string("auto_pad", "VALID"), ints("strides", &[2, 2])],
    );
    assert_values(&y, &[1, 1, 2, 2], &[54., 72., 144., 162.]);
}

#[test]
fn conv_1d() {
    let x = tensor(&[1., 2., 3., 4., 5.], &[1, 1, 5]);
    let w = tensor(&[1., 0., -1.], &[1, 1, 3]);
    let (y, f) = conv(&x, &w, None, vec![ints("pads", &[1, 1])]);
    assert_values(&y, &[1, 1, 5], &[-2., -2., -2., -2., 4.]);
    assert_eq!(f.shape, Some(known(&[1, 1, 5])));
    let (y, _) = conv(&x, &w, None, vec![ints("pads", &[1, 1]), ints("strides", &[2])]);
    assert_values(&y, &[1, 1, 3], &[-2., -2., 4.]);
    let (y, _) = conv(
        &x,
        &w,
        None,
        vec![string("auto_pad", "SAME_LOWER"), ints("strides", &[2])],
    );
    // out 3, total pad 2 -> 1 + 1.
    assert_values(&y, &[1, 1, 3], &[-2., -2., 4.]);
}

#[test]
fn symbolic_batch_shape() {
    let w = random(&[32, 4, 8, 8], 1);
    let x = Fact::new(
        DType::F32,
        vec![Dim::batch(), Dim::known(4), Dim::known(84), Dim::known(84)],
    );
    let built = build_node("Conv", 11, vec![ints("strides", &[4, 4])], &[Some(x), cst(&w)]).unwrap();
    let Built::Kernel { outputs, inputs, .. } = &built else {
        panic!()
    };
    assert_eq!(inputs, &vec![0]);
    assert_eq!(
        outputs[0].shape,
        Some(vec![Dim::batch(), Dim::known(32), Dim::known(20), Dim::known(20)])
    );
    // Unknown spatial dims stay unknown.
    let x = Fact::new(
        DType::F32,
        vec![Dim::batch(), Dim::known(4), Dim::Unknown, Dim::known(84)],
    );
    let built = build_node("Conv", 11, vec![ints("strides", &[4, 4])], &[Some(x), cst(&w)]).unwrap();
    let Built::Kernel { outputs, .. } = &built else {
        panic!()
    };
    assert_eq!(
        outputs[0].shape,
        Some(vec![Dim::batch(), Dim::known(32), Dim::Unknown, Dim::known(20)])
    );
}

#[test]
fn errors() {
    let w = random(&[8, 3, 3, 3], 1);
    let x = Fact::new(DType::F32, known(&[1, 4, 8, 8]));
    let e = build_node("Conv", 11, vec![], &[Some(x), cst(&w)])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("4 channels"), "{e}");
    let x = Fact::new(DType::F32, known(&[1, 3, 2, 2]));
    let e = build_node("Conv", 11, vec![], &[Some(x), cst(&w)])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("smaller than the kernel"), "{e}");
    let w5 = random(&[8, 3, 3, 3, 3], 1);
    let x = Fact::new(DType::F32, known(&[1, 3, 8, 8, 8]));
    let e = build_node("Conv", 11, vec![], &[Some(x), cst(&w5)])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("3-D convolution"), "{e}");
    let x = Fact::new(DType::F32, known(&[1, 3, 8, 8]));
    let e = build_node("Conv", 11, vec![string("auto_pad", "SAME")], &[Some(x), cst(&w)])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("auto_pad"), "{e}");
    // Run time: wrong channel count.
    let x = Fact::new(
        DType::F32,
        vec![Dim::batch(), Dim::Unknown, Dim::known(8), Dim::known(8)],
    );
    let built = build_node("Conv", 11, vec![], &[Some(x), cst(&w)]).unwrap();
    let Built::Kernel { kernel, .. } = &built else {
        panic!()
    };
    let e = kernel
        .run(&[random(&[1, 5, 8, 8], 2)], &RunCtx { batch: 1 })
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("5 channels"), "{e}");
}

/// Direct convolution in f64, the reference for the random tests.
#[allow(clippy::too_many_arguments)]
fn reference(x: &Tensor, w: &Tensor, b: Option<&Tensor>, group: usize, win: &Window) -> Tensor {
    let one_d = x.rank() == 3;
    let x4 = if one_d { x.unsqueeze(2).unwrap() } else { x.clone() };
    let w4 = if one_d { w.unsqueeze(2).unwrap() } else { w.clone() };
    let (n, c, h, wd) = x4.dims4().unwrap();
    let (m, cg, kh, kw) = w4.dims4().unwrap();
    let [ah, aw] = win.axes(h, wd).unwrap();
    let xs = values(&x4);
    let ws = values(&w4);
    let bs = b.map(values);
    let mg = m / group;
    let mut out = vec![0f32; n * m * ah.out * aw.out];
    for bi in 0..n {
        for oc in 0..m {
            let gi = oc / mg;
            for i in 0..ah.out {
                for j in 0..aw.out {
                    let mut acc = bs.as_ref().map_or(0.0, |b| b[oc] as f64);
                    for ci in 0..cg {
                        let ic = gi * cg + ci;
                        for ki in 0..kh {
                            for kj in 0..kw {
                                let r = (i * ah.stride + ki * ah.dilation) as isize - ah.pad_begin as isize;
                                let q = (j * aw.stride + kj * aw.dilation) as isize - aw.pad_begin as isize;
                                if r < 0 || q < 0 || r >= h as isize || q >= wd as isize {
                                    continue;
                                }
                                let xv = xs[((bi * c + ic) * h + r as usize) * wd + q as usize] as f64;
                                let wv = ws[((oc * cg + ci) * kh + ki) * kw + kj] as f64;
                                acc += xv * wv;
                            }
                        }
                    }
                    out[((bi * m + oc) * ah.out + i) * aw.out + j] = acc as f32;
                }
            }
        }
    }
    let dims = if one_d {
        vec![n, m, aw.out]
    } else {
        vec![n, m, ah.out, aw.out]
    };
    tensor(&out, &dims)
}

/// Fast path, candle path and reference agree on random data.
fn check_paths(x_dims: &[usize], w_dims: &[usize], bias: bool, attrs: Vec<AttributeProto>, seed: u64) {
    let x = random(x_dims, seed);
    let w = random(w_dims, seed + 1);
    let b = random(&[w_dims[0]], seed + 2);
    let mut facts = vec![rt(&x), cst(&w)];
    if bias {
        facts.push(cst(&b));
    }
    let (mut k, inputs, outs) = with_ctx("Conv", 11, attrs, &facts, 1, build_kernel).unwrap();
    assert_eq!(inputs, vec![0]);
    let want = reference(&x, &w, bias.then_some(&b), k.group, &k.window);
    assert_eq!(
        outs[0].shape,
        Some(known(want.dims())),
        "fact shape {x_dims:?} {w_dims:?}"
    );
    let what = format!("x {x_dims:?} w {w_dims:?} {}", k.label());
    // The same input as a channels-last view (NHWC memory), which the
    // in-place path reads directly.
    let nhwc = channels_last_view(&x);
    if x.dims()[1] > 1 && x.dims()[2..].iter().product::<usize>() > 1 {
        assert!(is_channels_last(&nhwc), "{what}: the view is not channels-last");
    }
    for out_nhwc in [false, true] {
        set_channels_last(&mut k, out_nhwc);
        for (input, layout) in [(&x, "nchw"), (&nhwc, "nhwc")] {
            let fast = run1(&k, input);
            if channels_last_out(&k) {
                assert!(
                    is_channels_last(&fast) || fast.is_contiguous(),
                    "{what}: output layout"
                );
            }
            assert_close(
                &fast,
                &want,
                1e-4,
                &format!("fast path, {layout} in, nhwc out {out_nhwc}: {what}"),
            );
        }
    }
    set_channels_last(&mut k, false);
    k.force_candle = true;
    let slow = run1(&k, &x);
    assert_close(&slow, &want, 1e-4, &format!("candle path {what}"));
}

/// Ask `k`'s host path for channels-last output (grouped convs keep NCHW),
/// or for NCHW output.
fn set_channels_last(k: &mut ConvKernel, on: bool) {
    k.host
        .as_mut()
        .expect("host weights")
        .set_channels_last_output(on);
}

/// Whether `k`'s host path returns channels-last output.
fn channels_last_out(k: &ConvKernel) -> bool {
    k.host.as_ref().is_some_and(|h| h.channels_last_output())
}

/// `x` `[N, C, ...]` as a view of the same values in `[N, ..., C]` memory.
fn channels_last_view(x: &Tensor) -> Tensor {
    let r = x.rank();
    let mut to_last: Vec<usize> = vec![0];
    to_last.extend(2..r);
    to_last.push(1);
    let mut back: Vec<usize> = vec![0, r - 1];
    back.extend(1..r - 1);
    x.permute(to_last)
        .unwrap()
        .contiguous()
        .unwrap()
        .permute(back)
        .unwrap()
}

#[test]
fn fast_and_candle_paths_agree() {
    // The Nature CNN layers, batch 1 and 3.
    for n in [1, 3] {
        check_paths(
            &[n, 4, 84, 84],
            &[32, 4, 8, 8],
            true,
            vec![ints("strides", &[4, 4])],
            10,
        );
        check_paths(
            &[n, 32, 20, 20],
            &[64, 32, 4, 4],
            true,
            vec![ints("strides", &[2, 2])],
            11,
        );
        check_paths(&[n, 64, 9, 9], &[64, 64, 3, 3], true, vec![], 12);
    }
    // The tunnel-like fixture's convs (padding on every border).
    check_paths(
        &[3, 16, 12, 20],
        &[16, 16, 3, 3],
        true,
        vec![ints("pads", &[1, 1, 1, 1])],
        30,
    );
    check_paths(
        &[3, 16, 12, 20],
        &[8, 16, 3, 3],
        true,
        vec![ints("strides", &[2, 2]), ints("pads", &[1, 1, 1, 1])],
        31,
    );
    // NCHW input with strides and asymmetric padding (a padded copy).
    check_paths(
        &[2, 3, 11, 13],
        &[5, 3, 4, 4],
        true,
        vec![ints("strides", &[2, 2]), ints("pads", &[1, 2, 3, 1])],
        35,
    );
    check_paths(
        &[1, 2, 14, 10],
        &[7, 2, 6, 3],
        false,
        vec![ints("strides", &[3, 3]), ints("pads", &[2, 1, 0, 2])],
        36,
    );
    // Vertical dilation (runs of kw * C from channels-last input).
    check_paths(
        &[2, 3, 11, 10],
        &[5, 3, 3, 3],
        true,
        vec![ints("dilations", &[2, 1]), ints("pads", &[2, 1, 2, 1])],
        34,
    );
    // 1-D, channels-last too.
    check_paths(
        &[2, 6, 30],
        &[4, 6, 5],
        true,
        vec![ints("pads", &[2, 1]), ints("strides", &[2])],
        33,
    );
    // One input channel (the folded tunnel embedding).
    check_paths(
        &[2, 1, 12, 20],
        &[16, 1, 3, 3],
        true,
        vec![ints("pads", &[1, 1, 1, 1])],
        32,
    );
    // Several gemm chunks of images (3 + 2 here), with uneven splits.
    check_paths(&[5, 64, 9, 9], &[64, 64, 3, 3], true, vec![], 26);
    check_paths(
        &[5, 32, 20, 20],
        &[64, 32, 4, 4],
        false,
        vec![ints("strides", &[2, 2])],
        27,
    );
    check_paths(
        &[2, 3, 7, 9],
        &[4, 3, 3, 3],
        false,
        vec![ints("pads", &[1, 2, 0, 1])],
        13,
    );
    check_paths(
        &[1, 3, 9, 8],
        &[5, 3, 3, 2],
        true,
        vec![ints("strides", &[2, 1]), ints("pads", &[1, 1, 1, 1])],
        14,
    );
    check_paths(
        &[1, 2, 9, 9],
        &[3, 2, 2, 3],
        true,
        vec![ints("dilations", &[1, 2]), ints("strides", &[2, 2])],
        15,
    );
    check_paths(
        &[1, 2, 9, 9],
        &[3, 2, 3, 3],
        true,
        vec![ints("dilations", &[2, 2]), ints("pads", &[2, 2, 2, 2])],
        16,
    );
    check_paths(
        &[2, 4, 6, 6],
        &[6, 2, 3, 3],
        true,
        vec![int("group", 2), ints("pads", &[1, 1, 1, 1])],
        17,
    );
    check_paths(
        &[1, 4, 6, 6],
        &[4, 1, 3, 3],
        true,
        vec![int("group", 4), ints("strides", &[2, 2])],
        18,
    );
    check_paths(&[1, 6, 5, 5], &[4, 6, 1, 1], true, vec![], 19);
    check_paths(
        &[1, 6, 5, 5],
        &[4, 6, 1, 1],
        true,
        vec![ints("strides", &[2, 2])],
        20,
    );
    check_paths(
        &[1, 3, 10, 7],
        &[2, 3, 3, 3],
        true,
        vec![string("auto_pad", "SAME_UPPER"), ints("strides", &[3, 2])],
        21,
    );
    check_paths(
        &[1, 3, 10, 7],
        &[2, 3, 4, 4],
        true,
        vec![string("auto_pad", "SAME_LOWER"), ints("strides", &[2, 2])],
        22,
    );
    check_paths(
        &[1, 3, 10, 7],
        &[2, 3, 4, 4],
        true,
        vec![string("auto_pad", "VALID"), ints("strides", &[2, 3])],
        23,
    );
    check_paths(
        &[2, 3, 17],
        &[4, 3, 5],
        true,
        vec![ints("pads", &[2, 1]), ints("strides", &[2])],
        24,
    );
    check_paths(
        &[1, 4, 17],
        &[4, 2, 3],
        false,
        vec![int("group", 2), ints("dilations", &[3])],
        25,
    );
}

/// Seeded random geometries (kernels 1-4, strides 1-3, dilations 1-2,
/// asymmetric pads 0-2, 1-5 input channels, 1-20 outputs across the
/// 16-channel panels, 1-D and 2-D): every host path agrees with the
/// reference, as real exports bring shapes no fixture has.
#[test]
fn random_geometries_agree_with_the_reference() {
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = |lo: usize, hi: usize| {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        lo + ((state >> 33) as usize) % (hi - lo + 1)
    };
    for case in 0..60 {
        let one_d = next(0, 4) == 0;
        let axes = if one_d { 1 } else { 2 };
        let (n, c, m) = (next(1, 3), next(1, 5), next(1, 20));
        let mut kernel = Vec::new();
        let mut input = Vec::new();
        let (mut strides, mut dilations, mut pads) = (Vec::new(), Vec::new(), vec![0i64; 2 * axes]);
        for a in 0..axes {
            let (k, s, d) = (next(1, 4), next(1, 3), next(1, 2));
            let (pb, pe) = (next(0, 2), next(0, 2));
            let extent = (k - 1) * d + 1;
            // At least one output position.
            let size = next(extent.saturating_sub(pb + pe).max(1), extent + 6);
            kernel.push(k);
            input.push(size);
            strides.push(s as i64);
            dilations.push(d as i64);
            pads[a] = pb as i64;
            pads[axes + a] = pe as i64;
        }
        let mut x_dims = vec![n, c];
        x_dims.extend(&input);
        let mut w_dims = vec![m, c];
        w_dims.extend(&kernel);
        let attrs = vec![
            ints("strides", &strides),
            ints("dilations", &dilations),
            ints("pads", &pads),
        ];
        check_paths(&x_dims, &w_dims, case % 3 != 0, attrs, 100 + case as u64);
    }
}

#[test]
fn fused_bias_and_relu() {
    let x = random(&[2, 3, 6, 6], 30);
    let w = random(&[4, 3, 3, 3], 31);
    let b = random(&[4], 32);
    let extra = random(&[1, 4, 1, 1], 33);
    let facts = vec![rt(&x), cst(&w), cst(&b)];
    let (mut k, _, _) = with_ctx("Conv", 11, vec![], &facts, 1, build_kernel).unwrap();
    let plain = run1(&k, &x);
    let want = plain.broadcast_add(&extra).unwrap().relu().unwrap();
    assert!(
        !k.fuse_bias(&random(&[4], 1)),
        "a [4] bias broadcasts along W, not channels"
    );
    assert!(k.fuse_bias(&extra));
    assert!(k.fuse_bias(&tensor(&[0.0], &[1])));
    assert!(k.fuse_activation(Activation::Relu));
    assert!(!k.fuse_bias(&extra), "no bias after the activation");
    assert!(!k.fuse_activation(Activation::Relu));
    assert_eq!(k.label(), "Conv(4x3 3x3)+Relu");
    assert_close(&run1(&k, &x), &want, 1e-5, "fast fused");
    k.force_candle = true;
    assert_close(&run1(&k, &x), &want, 1e-5, "candle fused");
    // Without a bias of its own, [C,1,1] also fuses.
    let (mut k, _, _) = with_ctx("Conv", 11, vec![], &facts[..2], 1, build_kernel).unwrap();
    assert!(k.fuse_bias(&extra.squeeze(0).unwrap()));
    let want = plain
        .broadcast_sub(&b.reshape((1, 4, 1, 1)).unwrap())
        .unwrap()
        .broadcast_add(&extra)
        .unwrap();
    assert_close(&run_kernel(&k, &[x]), &want, 1e-5, "bias only");
}

#[test]
fn runtime_weights_and_f64() {
    let x = random(&[1, 3, 6, 6], 40);
    let w = random(&[4, 3, 3, 3], 41);
    let b = random(&[4], 42);
    let attrs = || vec![ints("pads", &[1, 0, 1, 0])];
    let built = build_node("Conv", 11, attrs(), &[rt(&x), rt(&w), rt(&b)]).unwrap();
    let Built::Kernel { inputs, .. } = &built else {
        panic!()
    };
    assert_eq!(inputs, &vec![0, 1, 2]);
    let (y, _) = run(&built, &[x.clone(), w.clone(), b.clone()]);
    let (want, _) = conv(&x, &w, Some(&b), attrs());
    assert_close(&y[0], &want, 1e-5, "run-time W and B");
    let (x64, w64, b64) = (
        x.to_dtype(DType::F64).unwrap(),
        w.to_dtype(DType::F64).unwrap(),
        b.to_dtype(DType::F64).unwrap(),
    );
    let built = build_node("Conv", 11, attrs(), &[rt(&x64), cst(&w64), cst(&b64)]).unwrap();
    let (y, f) = run(&built, &[x64, w64, b64]);
    assert_eq!(y[0].dtype(), DType::F64);
    assert_eq!(f[0].dtype, DType::F64);
    assert_close(&y[0], &want, 1e-5, "f64");
}

/// Rough timings of the Nature CNN conv layers at batch 1:
/// `cargo test --release --lib onnx::ops::conv -- --ignored --nocapture`
#[test]
#[ignore]
fn timing_nature_cnn() {
    let layers: [(&[usize], &[usize], i64); 3] = [
        (&[1, 4, 84, 84], &[32, 4, 8, 8], 4),
        (&[1, 32, 20, 20], &[64, 32, 4, 4], 2),
        (&[1, 64, 9, 9], &[64, 64, 3, 3], 1),
    ];
    // Best of 7 rounds of 200 calls: the machine may be shared.
    let time = |k: &ConvKernel, x: &Tensor| {
        for _ in 0..20 {
            run1(k, x);
        }
        (0..7)
            .map(|_| {
                let t = std::time::Instant::now();
                for _ in 0..200 {
                    std::hint::black_box(run1(k, x));
                }
                t.elapsed().as_secs_f64() * 1e6 / 200.0
            })
            .fold(f64::MAX, f64::min)
    };
    let paths = ["fast", "candle conv2d"];
    let mut totals = [0f64; 2];
    for (i, (xd, wd, s)) in layers.iter().enumerate() {
        let x = random(xd, i as u64);
        let w = random(wd, 100 + i as u64);
        let b = random(&[wd[0]], 200 + i as u64);
        let facts = vec![rt(&x), cst(&w), cst(&b)];
        let (mut k, _, _) = with_ctx(
            "Conv",
            11,
            vec![ints("strides", &[*s, *s])],
            &facts,
            1,
            build_kernel,
        )
        .unwrap();
        k.fuse_activation(Activation::Relu);
        for (p, path) in paths.iter().enumerate() {
            k.force_candle = p == 1;
            let us = time(&k, &x);
            totals[p] += us;
            println!("{:<28} {path:<20} {us:8.1} us", k.label());
        }
    }
    for (path, t) in paths.iter().zip(totals) {
        println!("total {path:<20} {t:8.1} us");
    }
}

mod timing_batch {
    use super::super::super::test_util::*;
    use super::super::*;

    /// Single-thread timings of the Nature CNN and tunnel-like convs at
    /// batch 1 and 64, per input and output layout:
    /// `cargo test --release --lib timing_batch -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn timing_nature_cnn_batches() {
        // (input [C, H, W], weight, stride, pad): the Nature CNN, then the
        // tunnel-like fixture's two convs.
        let layers: [(&[usize], &[usize], i64, i64); 5] = [
            (&[4, 84, 84], &[32, 4, 8, 8], 4, 0),
            (&[32, 20, 20], &[64, 32, 4, 4], 2, 0),
            (&[64, 9, 9], &[64, 64, 3, 3], 1, 0),
            (&[16, 12, 20], &[16, 16, 3, 3], 1, 1),
            (&[16, 12, 20], &[8, 16, 3, 3], 2, 1),
        ];
        for n in [1usize, 64] {
            for (i, (xd, wd, s, pad)) in layers.iter().enumerate() {
                let mut dims = vec![n];
                dims.extend_from_slice(xd);
                let x = random(&dims, i as u64);
                // The same values as a channels-last view.
                let nhwc = x
                    .permute((0, 2, 3, 1))
                    .unwrap()
                    .contiguous()
                    .unwrap()
                    .permute((0, 3, 1, 2))
                    .unwrap();
                let w = random(wd, 100 + i as u64);
                let b = random(&[wd[0]], 200 + i as u64);
                let facts = vec![rt(&x), cst(&w), cst(&b)];
                let attrs = vec![ints("strides", &[*s, *s]), ints("pads", &[*pad; 4])];
                let (mut k, _, _) = with_ctx("Conv", 11, attrs, &facts, 1, build_kernel).unwrap();
                k.fuse_activation(Activation::Relu);
                let reps = (400 / n).max(4);
                let time = |k: &ConvKernel, x: &Tensor| {
                    for _ in 0..3 {
                        run1(k, x);
                    }
                    (0..7)
                        .map(|_| {
                            let t = std::time::Instant::now();
                            for _ in 0..reps {
                                std::hint::black_box(run1(k, x));
                            }
                            t.elapsed().as_secs_f64() * 1e6 / reps as f64 / n as f64
                        })
                        .fold(f64::MAX, f64::min)
                };
                // NCHW in and out.
                let gemm = time(&k, &x);
                // Channels-last in.
                let rows_nhwc = time(&k, &nhwc);
                super::set_channels_last(&mut k, true);
                let chained = time(&k, &nhwc);
                let gemm_nhwc_out = time(&k, &x);
                println!(
                    "n={n:<3} {:<28} us/img: nchw in/out {gemm:7.1}  nchw in, nhwc out {gemm_nhwc_out:7.1}  nhwc in {rows_nhwc:7.1}  nhwc in/out {chained:7.1}",
                    k.label()
                );
            }
        }
    }
}
