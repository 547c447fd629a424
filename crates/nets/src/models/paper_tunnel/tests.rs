//! `PaperTunnel`'s three paths against each other.

use super::*;
use candle_core::Device;
use candle_nn::VarMap;

/// Frozen (host kernels, first convolution folded through the
/// embedding) and trainable (folded, patch convs) give the Q-values of
/// the embedded reference, and a clone of a frozen network is unfrozen
/// again.
#[test]
fn frozen_network_matches_candle_ops() {
    let dev = Device::Cpu;
    for (stride, kernel, padding) in [(vec![1, 2], 3, 1), (vec![2, 1], 5, 2), (vec![1, 1], 3, 0)] {
        let cfg = PaperTunnelConfig {
            embedding: 8,
            phi: vec![6, 5],
            stride,
            kernel,
            padding,
            psi: vec![7],
            ..PaperTunnelConfig::default()
        };
        let vm = VarMap::new();
        let net = PaperTunnel::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        let states = Tensor::rand(0f32, 1f32, (9, 3, cfg.width, cfg.sight), &dev)
            .unwrap()
            .ge(0.5)
            .unwrap()
            .to_dtype(DType::I64)
            .unwrap();
        let want = net.forward_embedded(&states).unwrap();
        let trainable = net.clone();
        net.freeze().unwrap();
        let got = net.forward(&states).unwrap();
        let diff = |a: &Tensor| legible_testing::max_abs_diff(a, &want);
        assert!(diff(&got) < 1e-4, "frozen: {}", diff(&got));
        assert!(trainable.folded.get().is_none() && net.clone().folded.get().is_none());
        let unfrozen = trainable.forward(&states).unwrap();
        assert!(diff(&unfrozen) < 1e-4, "trainable: {}", diff(&unfrozen));
    }
}

/// The trainable path's gradients are the embedded reference's, for
/// every variable (embeddings, kernels, biases, psi).
#[test]
fn trainable_gradients_match_the_embedded_reference() {
    let dev = Device::Cpu;
    for (stride, padding) in [(vec![2, 2], 1), (vec![1, 2], 0)] {
        let cfg = PaperTunnelConfig {
            embedding: 6,
            phi: vec![5, 4],
            stride,
            padding,
            psi: vec![9],
            ..PaperTunnelConfig::default()
        };
        let vm = VarMap::new();
        let net = PaperTunnel::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        let states = Tensor::rand(0f32, 1f32, (5, 3, cfg.width, cfg.sight), &dev)
            .unwrap()
            .ge(0.7)
            .unwrap()
            .to_dtype(DType::I64)
            .unwrap();
        let mix = Tensor::randn(0f32, 1., (5, cfg.actions), &dev).unwrap();
        let loss = |q: Tensor| (q * &mix).unwrap().sum_all().unwrap();
        let want = loss(net.forward_embedded(&states).unwrap()).backward().unwrap();
        let got = loss(net.forward_trainable(&states).unwrap()).backward().unwrap();
        let data = vm.data().lock().unwrap();
        assert_eq!(data.len(), 3 + 2 * 2 + 2 * 2);
        for (name, var) in data.iter() {
            let (a, b) = (got.get(var).unwrap(), want.get(var).unwrap());
            let scale = legible_testing::max_abs_diff(b, &b.zeros_like().unwrap()).max(1.0);
            let d = legible_testing::max_abs_diff(a, b);
            assert!(
                d < 1e-4 * scale,
                "{name}: gradient differs by {d} (scale {scale})"
            );
        }
    }
}
