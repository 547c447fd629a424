//! Load time linear in the number of nodes: a 200,000-node Relu chain
//! loads (decode, check, plan) and runs in a few seconds, not the
//! quadratic minutes it once took (issue 21).

use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_onnx::onnx::GraphProto;
use legible_testing::{node, opset17, value_info};
use prost::Message;

/// A graph of `n` chained Relu nodes over `[N, 4]`.
fn relu_chain(n: usize) -> Vec<u8> {
    let nodes = (0..n)
        .map(|i| {
            let input = if i == 0 {
                "x".to_string()
            } else {
                format!("v{}", i - 1)
            };
            let output = if i + 1 == n {
                "y".to_string()
            } else {
                format!("v{i}")
            };
            node("Relu", &[input.as_str()], &output, vec![])
        })
        .collect();
    let graph = GraphProto {
        node: nodes,
        input: vec![value_info("x", 1, &[None, Some(4)])],
        output: vec![value_info("y", 1, &[None, Some(4)])],
        ..Default::default()
    };
    opset17(graph).encode_to_vec()
}

/// CPU time this thread has used, in seconds.
fn thread_cpu_seconds() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec, which `t` is.
    let ok = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) } == 0;
    assert!(ok, "clock_gettime");
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

#[test]
fn a_200000_node_chain_loads_in_linear_time() {
    let n = 200_000;
    let dir = std::env::temp_dir().join(format!("legible-chain-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("chain.onnx");
    std::fs::write(&path, relu_chain(n)).unwrap();
    let start = Instant::now();
    let cpu_start = thread_cpu_seconds();
    let model = legible_onnx::OnnxModel::load(&path, &Device::Cpu).unwrap();
    let loaded = start.elapsed();
    let x = Tensor::new(&[[-1f32, 0.5, 2.0, -3.0]], &Device::Cpu).unwrap();
    let y = model.forward_rows(&x).unwrap();
    let total = start.elapsed();
    let cpu = thread_cpu_seconds() - cpu_start;
    eprintln!(
        "{n}-node Relu chain: loaded in {loaded:.2?}, loaded and run in {total:.2?} ({cpu:.2} s of CPU)"
    );
    assert_eq!(y.to_vec2::<f32>().unwrap(), [[0.0, 0.5, 2.0, 0.0]]);
    // About a second of CPU in a release build here (the quadratic passes
    // took minutes). CPU time, not wall time: loading runs on this thread,
    // and a loaded CI machine must not fail the test. Debug builds are
    // much slower, so only a release build pins the bound.
    if !cfg!(debug_assertions) {
        assert!(cpu < 5.0, "{cpu} s of CPU");
    }
    std::fs::remove_dir_all(&dir).ok();
}
