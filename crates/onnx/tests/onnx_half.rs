//! Half-precision models (exported after `model.half()`, or with bf16
//! weights) are computed in f32: initializers, constants, casts and inputs
//! widened at load (`onnx::widen`). The reference is the same arithmetic
//! in f64 on the file's values. Tolerance: 1e-5 absolute.

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::{
    attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, GraphProto, TensorProto,
    ValueInfoProto,
};
use legible_onnx::model::Graph;
use legible_onnx::plan::Plan;
use legible_testing::{node, opset17, value_info};

fn value(name: &str, elem: DataType, dims: &[Option<i64>]) -> ValueInfoProto {
    value_info(name, elem as i32, dims)
}

/// A 16-bit tensor proto from f32 values (rounded to the type).
fn half_tensor(name: &str, elem: DataType, dims: &[i64], v: &[f32]) -> (TensorProto, Vec<f64>) {
    let (raw, exact): (Vec<u8>, Vec<f64>) = match elem {
        DataType::Float16 => {
            let h: Vec<half::f16> = v.iter().map(|&x| half::f16::from_f32(x)).collect();
            (
                h.iter().flat_map(|x| x.to_le_bytes()).collect(),
                h.iter().map(|x| x.to_f64()).collect(),
            )
        }
        _ => {
            let h: Vec<half::bf16> = v.iter().map(|&x| half::bf16::from_f32(x)).collect();
            (
                h.iter().flat_map(|x| x.to_le_bytes()).collect(),
                h.iter().map(|x| x.to_f64()).collect(),
            )
        }
    };
    let t = TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: elem as i32,
        raw_data: raw,
        ..Default::default()
    };
    (t, exact)
}

/// `y = Cast<elem>(x · W + c)`, x `[N, 3]`, W an initializer, c a Constant node.
fn model(elem: DataType) -> (Plan, Vec<f64>, Vec<f64>) {
    let w: Vec<f32> = vec![0.5, -1.25, 2.0, 0.3, -0.7, 1.1];
    let (w_proto, w_exact) = half_tensor("W", elem, &[3, 2], &w);
    let (c_proto, c_exact) = half_tensor("c", elem, &[2], &[0.1, -0.2]);
    let constant = AttributeProto {
        name: "value".into(),
        r#type: AttributeType::Tensor as i32,
        t: Some(c_proto),
        ..Default::default()
    };
    let to = AttributeProto {
        name: "to".into(),
        r#type: AttributeType::Int as i32,
        i: elem as i64,
        ..Default::default()
    };
    let m = opset17(GraphProto {
        node: vec![
            node("MatMul", &["x", "W"], "h", vec![]),
            node("Constant", &[], "c", vec![constant]),
            node("Add", &["h", "c"], "s", vec![]),
            node("Cast", &["s"], "y", vec![to]),
        ],
        input: vec![value("x", elem, &[None, Some(3)])],
        output: vec![value("y", elem, &[None, Some(2)])],
        initializer: vec![w_proto],
        ..Default::default()
    });
    let g = Graph::from_proto(m, "half.onnx".as_ref(), ".".as_ref(), &Device::Cpu).unwrap();
    assert!(g.widened);
    (Plan::build(&g, &Device::Cpu).unwrap(), w_exact, c_exact)
}

fn reference(x: &[f64], w: &[f64], c: &[f64]) -> Vec<f64> {
    x.chunks(3)
        .flat_map(|row| (0..2).map(move |j| (0..3).map(|k| row[k] * w[k * 2 + j]).sum::<f64>() + c[j]))
        .collect()
}

#[test]
fn half_precision_models_run_in_f32() {
    for elem in [DataType::Float16, DataType::Bfloat16] {
        let (plan, w, c) = model(elem);
        assert_eq!(plan.inputs[0].dtype, DType::F32);
        let x32 = Tensor::new(&[[1.5f32, -2.0, 0.25], [0.0, 3.0, -1.0]], &Device::Cpu).unwrap();
        let half_dtype = if elem == DataType::Float16 {
            DType::F16
        } else {
            DType::BF16
        };
        // The file's own dtype is accepted (and widened), and so is f32.
        let x_half = x32.to_dtype(half_dtype).unwrap();
        let x_exact: Vec<f64> = x_half
            .to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let want = reference(&x_exact, &w, &c);
        for x in [&x_half, &x32] {
            let y = plan.run(std::slice::from_ref(x)).unwrap().remove(0);
            assert_eq!((y.dtype(), y.dims()), (DType::F32, &[2usize, 2][..]), "{elem:?}");
            let got: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
            for (g, w) in got.iter().zip(&want) {
                assert!((*g as f64 - w).abs() < 1e-5, "{elem:?}: {got:?} vs {want:?}");
            }
        }
        // Other dtypes are still refused, naming the input.
        let ints = Tensor::new(&[[1i64, 2, 3]], &Device::Cpu).unwrap();
        let err = plan.run(&[ints]).unwrap_err().to_string();
        assert!(err.starts_with("input 'x': expected dtype F32, got I64"), "{err}");
    }
}
