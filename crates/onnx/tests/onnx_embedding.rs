//! Embedding lookups feeding a convolution, `Conv(Transpose(Gather(E,
//! cells) [+ P]))`, are folded into one lookup kernel
//! (`onnx::ops::conv::embedding`). Hand-built graphs cover the geometry
//! (strides, dilations, asymmetric and automatic padding), offsets of
//! several broadcast shapes, output widths on and off the 16-lane path, and
//! negative indices, against the same arithmetic in f64. Tolerance: 1e-5
//! absolute (values are O(1)).

use candle_core::{Device, Tensor};
use candle_onnx::onnx::{
    attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, GraphProto, TensorProto,
};
use legible_onnx::model::Graph;
use legible_onnx::plan::Plan;
use legible_testing::{node, opset17, value_info};

#[derive(Clone)]
struct Case {
    vocab: usize,
    dim: usize,
    h: usize,
    w: usize,
    m: usize,
    kernel: [usize; 2],
    strides: [usize; 2],
    dilations: [usize; 2],
    /// `[top, left, bottom, right]`, or `None` for `auto_pad = SAME_UPPER`.
    pads: Option<[usize; 4]>,
    /// The offset's shape (broadcast to `[N, H, W, D]`), if there is one.
    offset: Option<Vec<usize>>,
    relu: bool,
    /// Also return the gather's output, which must keep the chain unfused.
    expose_gather: bool,
}

/// Deterministic values in [-1, 1).
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn tensor(name: &str, dims: &[usize], v: &[f32]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: DataType::Float as i32,
        float_data: v.to_vec(),
        ..Default::default()
    }
}

fn ints(name: &str, v: &[usize]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: v.iter().map(|&x| x as i64).collect(),
        ..Default::default()
    }
}

struct Built {
    plan: Plan,
    table: Vec<f32>,
    offset: Option<Vec<f32>>,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

fn build(c: &Case) -> Built {
    let table = values(c.vocab * c.dim, 1);
    let weight = values(c.m * c.dim * c.kernel[0] * c.kernel[1], 2);
    let bias = values(c.m, 3);
    let mut init = vec![
        tensor("E", &[c.vocab, c.dim], &table),
        tensor("W", &[c.m, c.dim, c.kernel[0], c.kernel[1]], &weight),
        tensor("B", &[c.m], &bias),
    ];
    let mut nodes = vec![node("Gather", &["E", "cells"], "g", vec![])];
    let mut embedded = "g";
    let offset = c.offset.as_ref().map(|shape| {
        let v = values(shape.iter().product(), 4);
        init.push(tensor("P", shape, &v));
        nodes.push(node("Add", &["g", "P"], "a", vec![]));
        embedded = "a";
        v
    });
    nodes.push(node(
        "Transpose",
        &[embedded],
        "t",
        vec![ints("perm", &[0, 3, 1, 2])],
    ));
    let mut attrs = vec![
        ints("kernel_shape", &c.kernel),
        ints("strides", &c.strides),
        ints("dilations", &c.dilations),
    ];
    match c.pads {
        Some(p) => attrs.push(ints("pads", &[p[0], p[1], p[2], p[3]])),
        None => attrs.push(AttributeProto {
            name: "auto_pad".into(),
            r#type: AttributeType::String as i32,
            s: b"SAME_UPPER".to_vec(),
            ..Default::default()
        }),
    }
    let conv_out = if c.relu { "c" } else { "y" };
    nodes.push(node("Conv", &["t", "W", "B"], conv_out, attrs));
    if c.relu {
        nodes.push(node("Relu", &["c"], "y", vec![]));
    }
    let mut output = vec![value_info("y", DataType::Float as i32, &[None, None, None, None])];
    if c.expose_gather {
        output.push(value_info(
            "g",
            DataType::Float as i32,
            &[None, Some(c.h as i64), Some(c.w as i64), Some(c.dim as i64)],
        ));
    }
    let m = opset17(GraphProto {
        node: nodes,
        input: vec![value_info(
            "cells",
            DataType::Int64 as i32,
            &[None, Some(c.h as i64), Some(c.w as i64)],
        )],
        output,
        initializer: init,
        ..Default::default()
    });
    let g = Graph::from_proto(m, "embedding.onnx".as_ref(), ".".as_ref(), &Device::Cpu).unwrap();
    Built {
        plan: Plan::build(&g, &Device::Cpu).unwrap(),
        table,
        offset,
        weight,
        bias,
    }
}

/// One axis: output size and begin padding.
fn axis(input: usize, k: usize, s: usize, d: usize, pads: Option<(usize, usize)>) -> (usize, usize) {
    let extent = (k - 1) * d + 1;
    match pads {
        Some((b, e)) => ((input + b + e - extent) / s + 1, b),
        None => {
            let out = input.div_ceil(s);
            let total = ((out - 1) * s + extent).saturating_sub(input);
            (out, total / 2)
        }
    }
}

/// The chain in f64, straight from the definitions: `[N, M, OH, OW]`.
fn reference(c: &Case, b: &Built, cells: &[i64], n: usize) -> (Vec<f64>, [usize; 2]) {
    let (oh, ph) = axis(
        c.h,
        c.kernel[0],
        c.strides[0],
        c.dilations[0],
        c.pads.map(|p| (p[0], p[2])),
    );
    let (ow, pw) = axis(
        c.w,
        c.kernel[1],
        c.strides[1],
        c.dilations[1],
        c.pads.map(|p| (p[1], p[3])),
    );
    let d = c.dim;
    let embedded = |img: usize, y: usize, x: usize, e: usize| -> f64 {
        let v = cells[(img * c.h + y) * c.w + x];
        let v = if v < 0 { v + c.vocab as i64 } else { v } as usize;
        let mut val = b.table[v * d + e] as f64;
        if let (Some(p), Some(shape)) = (&b.offset, &c.offset) {
            // Broadcast `shape` (right-aligned, a leading batch axis of 1
            // dropped) against [H, W, D].
            let full = [c.h, c.w, d];
            let idx = [y, x, e];
            let inner = &shape[shape.len().saturating_sub(3)..];
            let mut at = 0;
            for (k, &s) in inner.iter().enumerate() {
                let axis = 3 - inner.len() + k;
                assert!(s == 1 || s == full[axis]);
                at = at * s + if s == 1 { 0 } else { idx[axis] };
            }
            val += p[at] as f64;
        }
        val
    };
    let mut out = vec![0f64; n * c.m * oh * ow];
    for img in 0..n {
        for o in 0..c.m {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut s = b.bias[o] as f64;
                    for i in 0..c.kernel[0] {
                        for j in 0..c.kernel[1] {
                            let y = (oy * c.strides[0] + i * c.dilations[0]) as isize - ph as isize;
                            let x = (ox * c.strides[1] + j * c.dilations[1]) as isize - pw as isize;
                            if y < 0 || x < 0 || y >= c.h as isize || x >= c.w as isize {
                                continue;
                            }
                            for e in 0..d {
                                let w = b.weight[((o * d + e) * c.kernel[0] + i) * c.kernel[1] + j] as f64;
                                s += w * embedded(img, y as usize, x as usize, e);
                            }
                        }
                    }
                    if c.relu {
                        s = s.max(0.0);
                    }
                    out[((img * c.m + o) * oh + oy) * ow + ox] = s;
                }
            }
        }
    }
    (out, [oh, ow])
}

fn cells(c: &Case, n: usize, negative: bool) -> Vec<i64> {
    values(n * c.h * c.w, 5)
        .iter()
        .map(|&u| {
            let v = (((u + 1.0) / 2.0) * c.vocab as f32) as i64 % c.vocab as i64;
            if negative && v % 2 == 1 {
                v - c.vocab as i64
            } else {
                v
            }
        })
        .collect()
}

fn check(c: &Case, negative: bool) {
    let b = build(c);
    let fused = b
        .plan
        .step_labels()
        .iter()
        .any(|l| l.starts_with("Embedding*Conv"));
    assert_eq!(
        fused,
        !c.expose_gather && legible_core::engine::host::is_host(&Device::Cpu),
        "{:?}",
        b.plan.step_labels()
    );
    legible_core::engine::simd::for_each_level(|level| {
        for n in [1, 3] {
            let ids = cells(c, n, negative);
            let x = Tensor::from_vec(ids.clone(), (n, c.h, c.w), &Device::Cpu).unwrap();
            let y = b.plan.run(&[x]).unwrap().remove(0);
            let (want, [oh, ow]) = reference(c, &b, &ids, n);
            assert_eq!(y.dims(), &[n, c.m, oh, ow]);
            let got: Vec<f32> = y.contiguous().unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let d = got
                .iter()
                .zip(&want)
                .map(|(g, w)| (*g as f64 - w).abs())
                .fold(0.0, f64::max);
            assert!(
                d < 1e-5,
                "batch {n} at {level}: max |diff| {d:e} ({:?})",
                b.plan.step_labels()
            );
        }
    });
}

fn base() -> Case {
    Case {
        vocab: 5,
        dim: 3,
        h: 6,
        w: 7,
        m: 20,
        kernel: [3, 3],
        strides: [2, 1],
        dilations: [1, 2],
        pads: Some([1, 0, 2, 1]),
        offset: Some(vec![6, 7, 3]),
        relu: true,
        expose_gather: false,
    }
}

#[test]
fn strided_dilated_padded_conv_with_a_positional_offset() {
    check(&base(), false);
}

#[test]
fn sixteen_lane_widths_without_offset_or_activation() {
    let c = Case {
        vocab: 4,
        dim: 8,
        h: 5,
        w: 5,
        m: 32,
        kernel: [2, 2],
        strides: [1, 1],
        dilations: [1, 1],
        pads: Some([0, 0, 0, 0]),
        offset: None,
        relu: false,
        expose_gather: false,
    };
    check(&c, false);
}

#[test]
fn same_padding_broadcast_offsets_and_negative_indices() {
    for offset in [vec![1, 1, 4], vec![1, 4, 9, 4], vec![9, 1], vec![1]] {
        let c = Case {
            vocab: 3,
            dim: 4,
            h: 4,
            w: 9,
            m: 16,
            kernel: [3, 3],
            strides: [2, 2],
            dilations: [1, 1],
            pads: None,
            offset: Some(offset),
            relu: true,
            expose_gather: false,
        };
        check(&c, true);
    }
}

#[test]
fn a_gather_read_elsewhere_stays_unfused_and_agrees() {
    let c = Case {
        expose_gather: true,
        ..base()
    };
    check(&c, false);
}

#[test]
fn an_index_outside_the_table_is_an_error_naming_it() {
    let c = base();
    let b = build(&c);
    let mut ids = cells(&c, 2, false);
    ids[17] = c.vocab as i64;
    let x = Tensor::from_vec(ids, (2, c.h, c.w), &Device::Cpu).unwrap();
    let err = b.plan.run(&[x]).unwrap_err().to_string();
    assert!(
        err.contains("index 5 is out of range for an axis of size 5"),
        "{err}"
    );
    let mut ids = cells(&c, 1, false);
    ids[3] = -6;
    let x = Tensor::from_vec(ids, (1, c.h, c.w), &Device::Cpu).unwrap();
    let err = b.plan.run(&[x]).unwrap_err().to_string();
    assert!(err.contains("index -6 is out of range"), "{err}");
}

/// Taps that fall in the padding for every output (a dilated kernel wider
/// than a one-column grid) contribute nothing and read nothing.
#[test]
fn taps_that_never_reach_the_input() {
    let c = Case {
        vocab: 3,
        dim: 2,
        h: 3,
        w: 1,
        m: 16,
        kernel: [1, 3],
        strides: [1, 1],
        dilations: [1, 2],
        pads: Some([0, 2, 0, 2]),
        offset: Some(vec![2]),
        relu: false,
        expose_gather: false,
    };
    check(&c, true);
    check(&Case { m: 5, ..c }, false);
}
