//! The KServe v2 gRPC service from Rust: ServerLive, ModelMetadata and
//! ModelInfer (typed and raw tensors) against the HTTP answer, and a bad
//! request's INVALID_ARGUMENT, over a hand-driven HTTP/2 client (h2) with
//! the messages the serve crate generates.

use std::collections::HashMap;

use anyhow::{anyhow, Context, Result};
use bytes::Bytes;
use legible_serve::grpc_proto as pb;
use prost::Message;
use serde_json::json;

use crate::harness::{post, TestServer};

/// A gRPC status that is not OK: its code and message.
#[derive(Debug)]
struct Status {
    code: u32,
    message: String,
}

/// One unary call of `inference.GRPCInferenceService/{method}`.
async fn call<Req: Message, Resp: Message + Default>(
    addr: &str,
    method: &str,
    req: &Req,
) -> Result<std::result::Result<Resp, Status>> {
    let tcp = tokio::net::TcpStream::connect(addr).await?;
    let (client, conn) = h2::client::handshake(tcp).await?;
    tokio::spawn(async move {
        let _ = conn.await;
    });
    let mut client = client.ready().await?;
    let request = http::Request::builder()
        .method("POST")
        .uri(format!("http://{addr}/inference.GRPCInferenceService/{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())?;
    let (response, mut send) = client.send_request(request, false)?;
    // gRPC framing: not compressed, the length (big-endian), the message.
    let msg = req.encode_to_vec();
    let mut frame = vec![0u8];
    frame.extend_from_slice(&(msg.len() as u32).to_be_bytes());
    frame.extend_from_slice(&msg);
    send.send_data(Bytes::from(frame), true)?;
    let response = response.await?;
    let head = response.headers().clone();
    let mut body = response.into_body();
    let mut data = Vec::new();
    while let Some(chunk) = body.data().await {
        let chunk = chunk?;
        let _ = body.flow_control().release_capacity(chunk.len());
        data.extend_from_slice(&chunk);
    }
    // A trailers-only answer carries the status in its headers.
    let trailers = body.trailers().await?.unwrap_or(head);
    let text = |k: &str| {
        trailers
            .get(k)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string()
    };
    let code: u32 = text("grpc-status").parse().context("no grpc-status")?;
    if code != 0 {
        return Ok(Err(Status {
            code,
            message: text("grpc-message"),
        }));
    }
    let body = data
        .get(5..)
        .ok_or_else(|| anyhow!("a reply of {} bytes", data.len()))?;
    Ok(Ok(Resp::decode(body)?))
}

fn input(
    name: &str,
    datatype: &str,
    shape: &[i64],
    contents: pb::InferTensorContents,
) -> pb::model_infer_request::InferInputTensor {
    pb::model_infer_request::InferInputTensor {
        name: name.to_string(),
        datatype: datatype.to_string(),
        shape: shape.to_vec(),
        parameters: HashMap::new(),
        contents: Some(contents),
    }
}

const STATES: [f32; 8] = [0.01, -0.02, 0.03, 0.04, 0.1, 0.5, -0.05, -0.4];

#[test]
fn live_metadata_and_infer_over_grpc() -> Result<()> {
    let s = TestServer::start("cartpole", |c| c.grpc_addr = Some("127.0.0.1:0".parse().unwrap()));
    let addr = s.grpc.clone().context("no gRPC address")?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let live: pb::ServerLiveResponse = call(&addr, "ServerLive", &pb::ServerLiveRequest {})
            .await?
            .map_err(|e| anyhow!("{e:?}"))?;
        assert!(live.live);

        let meta: pb::ModelMetadataResponse = call(
            &addr,
            "ModelMetadata",
            &pb::ModelMetadataRequest {
                name: "cartpole".into(),
                version: String::new(),
            },
        )
        .await?
        .map_err(|e| anyhow!("{e:?}"))?;
        assert_eq!(meta.name, "cartpole");
        assert_eq!(meta.versions, vec!["1".to_string()]);
        let inputs: Vec<&str> = meta.inputs.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(inputs, ["state", "policy", "alpha", "episode"]);
        assert_eq!(meta.inputs[0].shape, vec![-1, 4]);

        let unknown: std::result::Result<pb::ModelMetadataResponse, _> = call(
            &addr,
            "ModelMetadata",
            &pb::ModelMetadataRequest {
                name: "nope".into(),
                version: String::new(),
            },
        )
        .await?;
        let e = unknown.expect_err("an unknown model");
        assert_eq!(e.code, 5, "NOT_FOUND: {e:?}");

        // Typed contents in, raw little-endian tensors out; the same answer
        // as HTTP's.
        let states = pb::InferTensorContents {
            fp32_contents: STATES.to_vec(),
            ..Default::default()
        };
        let policy = pb::InferTensorContents {
            bytes_contents: vec![b"trained".to_vec()],
            ..Default::default()
        };
        let req = pb::ModelInferRequest {
            model_name: "cartpole".into(),
            model_version: "1".into(),
            id: "r1".into(),
            inputs: vec![
                input("state", "FP32", &[2, 4], states),
                input("policy", "BYTES", &[1], policy),
            ],
            ..Default::default()
        };
        let r: pb::ModelInferResponse = call(&addr, "ModelInfer", &req)
            .await?
            .map_err(|e| anyhow!("{e:?}"))?;
        assert_eq!(
            (r.model_name.as_str(), r.model_version.as_str(), r.id.as_str()),
            ("cartpole", "1", "r1")
        );
        let at = r
            .outputs
            .iter()
            .position(|o| o.name == "action")
            .context("no action")?;
        assert_eq!(r.outputs[at].datatype, "INT64");
        assert_eq!(r.outputs[at].shape, vec![2]);
        let actions: Vec<i64> = r.raw_output_contents[at]
            .chunks(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let http = post(
            &format!("{}/v2/models/cartpole/infer", s.base),
            &json!({"inputs": [
                {"name": "state", "shape": [2, 4], "datatype": "FP32", "data": STATES},
                {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["trained"]},
            ], "outputs": [{"name": "action"}]})
            .to_string(),
        )
        .expect(200, "")
        .json();
        assert_eq!(json!(actions), http["outputs"][0]["data"]);

        // Raw inputs, with a size that does not match the shape.
        let bad = pb::ModelInferRequest {
            model_name: "cartpole".into(),
            inputs: vec![pb::model_infer_request::InferInputTensor {
                name: "state".into(),
                datatype: "FP32".into(),
                shape: vec![1, 4],
                parameters: HashMap::new(),
                contents: None,
            }],
            raw_input_contents: vec![vec![0u8; 12]],
            ..Default::default()
        };
        let e = call::<_, pb::ModelInferResponse>(&addr, "ModelInfer", &bad)
            .await?
            .expect_err("a short raw input");
        assert_eq!(e.code, 3, "INVALID_ARGUMENT: {e:?}");
        assert!(e.message.contains("state"), "{e:?}");
        Ok(())
    })
}
