//! GRU and LSTM against PyTorch (recurrent Q-networks exported by
//! `torch.onnx.export`) and onnxruntime (single nodes with the attributes
//! PyTorch never writes): tests/fixtures/onnx/recurrent, made by
//! scripts/make_recurrent_fixtures.py. Tolerance: 1e-5 absolute.

use candle_core::{Device, Tensor};
use legible_onnx::OnnxModel;
use legible_testing::{fixtures, max_abs_diff};

fn dir() -> std::path::PathBuf {
    fixtures().join("onnx/recurrent")
}

fn case(name: &str) -> (OnnxModel, Vec<(String, Tensor)>) {
    let model = OnnxModel::load(&dir().join(format!("{name}.onnx")), &Device::Cpu).unwrap();
    let arrays = Tensor::read_npz(dir().join(format!("{name}.npz"))).unwrap();
    (model, arrays)
}

fn get(arrays: &[(String, Tensor)], n: &str) -> Tensor {
    arrays
        .iter()
        .find(|(k, _)| k == n)
        .map(|(_, t)| t.clone())
        .unwrap_or_else(|| panic!("npz lacks {n}"))
}

#[test]
fn every_recurrent_case_matches_its_reference() {
    let cases: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir().join("cases.json")).unwrap()).unwrap();
    assert_eq!(cases.len(), 7);
    for c in &cases {
        let name = c["name"].as_str().unwrap();
        let (model, arrays) = case(name);
        let inputs: Vec<Tensor> = model.plan.inputs.iter().map(|i| get(&arrays, &i.name)).collect();
        let got = model.run(&inputs).unwrap();
        assert_eq!(got.len(), model.info.outputs.len());
        for (o, g) in model.info.outputs.iter().zip(&got) {
            let want = get(&arrays, &format!("expected_{}", o.name));
            assert_eq!(g.dims(), want.dims(), "{name}: {}", o.name);
            let d = max_abs_diff(g, &want);
            assert!(d < 1e-5, "{name}: output {} differs by {d}", o.name);
        }
    }
}

/// The exported recurrent Q-networks serve any batch size from one plan:
/// rows computed alone equal the rows of the whole batch.
#[test]
fn recurrent_q_networks_take_any_batch() {
    for name in ["drqn_gru", "lstm_2_layers", "lstm_bidirectional"] {
        let (model, arrays) = case(name);
        let obs = get(&arrays, "obs");
        let all = model.forward_rows(&obs).unwrap();
        for r in 0..obs.dims()[0] {
            let one = model.forward_rows(&obs.narrow(0, r, 1).unwrap()).unwrap();
            let d = max_abs_diff(&one, &all.narrow(0, r, 1).unwrap());
            assert!(d < 1e-5, "{name}: row {r} alone differs by {d}");
        }
    }
}

/// `layout = 1` (batch-major, which onnxruntime does not run): the same
/// LSTM with its inputs and outputs transposed gives the layout-0 results.
#[test]
fn batch_major_layout_matches_the_transposed_case() {
    use candle_onnx::onnx::{attribute_proto::AttributeType, AttributeProto, ModelProto};
    use prost::Message;
    let name = "lstm_peepholes_initial_states";
    let (model0, arrays) = case(name);
    let bytes = std::fs::read(dir().join(format!("{name}.onnx"))).unwrap();
    let mut proto = ModelProto::decode(bytes.as_slice()).unwrap();
    let graph = proto.graph.as_mut().unwrap();
    graph.node[0].attribute.push(AttributeProto {
        name: "layout".into(),
        r#type: AttributeType::Int as i32,
        i: 1,
        ..Default::default()
    });
    // Swap the first two axes of every declared input and output shape.
    for vi in graph.input.iter_mut().chain(graph.output.iter_mut()) {
        if let Some(candle_onnx::onnx::type_proto::Value::TensorType(t)) =
            vi.r#type.as_mut().and_then(|t| t.value.as_mut())
        {
            let dims = &mut t.shape.as_mut().unwrap().dim;
            match vi.name.as_str() {
                "Y" => {
                    // [T, D, B, H] -> [B, T, D, H]
                    let b = dims.remove(2);
                    dims.insert(0, b);
                }
                _ => dims.swap(0, 1),
            }
        }
    }
    let tmp = std::env::temp_dir().join(format!("legible-layout1-{}.onnx", std::process::id()));
    std::fs::write(&tmp, proto.encode_to_vec()).unwrap();
    let model1 = OnnxModel::load(&tmp, &Device::Cpu).unwrap();
    let _ = std::fs::remove_file(&tmp);
    let inputs0: Vec<Tensor> = model0.plan.inputs.iter().map(|i| get(&arrays, &i.name)).collect();
    let inputs1: Vec<Tensor> = inputs0
        .iter()
        .map(|t| t.transpose(0, 1).unwrap().contiguous().unwrap())
        .collect();
    let want = model0.run(&inputs0).unwrap();
    let got = model1.run(&inputs1).unwrap();
    // Y: [T, 1, B, H] vs [B, T, 1, H]; Y_h, Y_c: [1, B, H] vs [B, 1, H].
    let y = got[0].permute((1, 2, 0, 3)).unwrap();
    assert!(max_abs_diff(&y, &want[0]) < 1e-6);
    for k in 1..3 {
        assert!(max_abs_diff(&got[k].transpose(0, 1).unwrap(), &want[k]) < 1e-6);
    }
}

/// What is not supported is refused at load, naming the node and why.
#[test]
fn unsupported_recurrent_attributes_are_load_errors() {
    use candle_onnx::onnx::{attribute_proto::AttributeType, AttributeProto, ModelProto};
    use prost::Message;
    let bytes = std::fs::read(dir().join("gru_reverse_clip_reset_after.onnx")).unwrap();
    let load = |edit: &dyn Fn(&mut ModelProto)| {
        let mut proto = ModelProto::decode(bytes.as_slice()).unwrap();
        edit(&mut proto);
        let tmp = std::env::temp_dir().join(format!("legible-rnn-{}.onnx", std::process::id()));
        std::fs::write(&tmp, proto.encode_to_vec()).unwrap();
        let r = OnnxModel::load(&tmp, &Device::Cpu)
            .map(|_| ())
            .unwrap_err()
            .to_string();
        let _ = std::fs::remove_file(&tmp);
        r
    };
    let err = load(&|p| {
        p.graph.as_mut().unwrap().node[0].attribute.push(AttributeProto {
            name: "activations".into(),
            r#type: AttributeType::Strings as i32,
            strings: vec![b"Sigmoid".to_vec(), b"Gelu".to_vec()],
            ..Default::default()
        })
    });
    assert!(err.contains("GRU") && err.contains("activation 'gelu'"), "{err}");
    let err = load(&|p| {
        let node = &mut p.graph.as_mut().unwrap().node[0];
        node.attribute.retain(|a| a.name != "hidden_size");
    });
    assert!(err.contains("hidden_size"), "{err}");
}
