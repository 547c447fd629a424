//! The paper's tunnel experiment: environment rules, generation, the
//! observation, the shipped network (safetensors vs its ONNX twin through
//! the engine), and the paper's qualitative claims on a small seeded run.

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use legible_experiments::tunnel::env::{Agent, Rect, Tunnel, TunnelParams, DOWN, STAY, UP};
use legible_experiments::tunnel::eval::{evaluate, load_set, AlphaResult, EvalConfig};
use legible_policy::PolicySet;
use legible_testing::max_abs_diff;

fn models() -> PathBuf {
    legible_testing::models().join("tunnel")
}

/// A hand-made 3 x 6 tunnel with two colours:
///
/// ```text
/// row 0:  . a a . . .
/// row 1:  . . b X . .
/// row 2:  . . . . a .
/// ```
fn small() -> Tunnel {
    let params = TunnelParams {
        length: 6,
        width: 3,
        sight: 4,
        colors: 2,
        ..TunnelParams::default()
    };
    let (l, w) = (6, 3);
    let mut obstacle = vec![false; w * l];
    let mut a = vec![false; w * l];
    let mut b = vec![false; w * l];
    a[1] = true;
    a[2] = true;
    a[2 * l + 4] = true;
    b[l + 2] = true;
    obstacle[l + 3] = true;
    let t = Tunnel::from_cells(params, obstacle, vec![a, b]);
    assert_eq!(t.start_rows, [0, 1, 2]);
    t
}

#[test]
fn the_agent_advances_one_column_and_is_rewarded_for_its_colour() {
    let t = small();
    let mut ag = Agent::new(&t, 0, 0);
    // Up at the top wall stays in row 0, enters colour 0 at (0, 1).
    let s = ag.step(&t, UP);
    assert_eq!((ag.row, ag.col, s.reward, s.done), (0, 1, 1.0, false));
    let s = ag.step(&t, STAY);
    assert_eq!((ag.row, ag.col, s.reward), (0, 2, 1.0));
    // Colour 1 at (1, 2) would give nothing to a colour-0 agent; here down
    // from (0, 2) enters (1, 3): the obstacle, -10, the episode ends.
    let s = ag.step(&t, DOWN);
    assert_eq!((ag.row, ag.col, s.reward, s.done), (1, 3, -10.0, true));
    assert!(ag.crashed && !ag.success());
    assert_eq!(ag.gathered, vec![2, 0]);
    assert_eq!(ag.reward, -8.0);
}

#[test]
fn other_colours_give_nothing_but_are_counted_and_the_end_is_success() {
    let t = small();
    let mut ag = Agent::new(&t, 1, 0);
    assert_eq!(ag.step(&t, STAY).reward, 0.0); // (1, 1)
    assert_eq!(ag.step(&t, STAY).reward, 0.0); // (1, 2): colour 1
    assert_eq!(ag.step(&t, DOWN).reward, 0.0); // (2, 3)
    assert_eq!(ag.step(&t, DOWN).reward, 1.0); // (2, 4): down at the bottom wall stays
    let s = ag.step(&t, STAY); // (2, 5): the last column
    assert!(s.done && ag.success());
    assert_eq!(ag.gathered, vec![1, 1]);
    // A colour-1 agent on the same path gets the colour-1 cell.
    let mut b = Agent::new(&t, 1, 1);
    let rewards: Vec<f64> = [STAY, STAY, DOWN, DOWN, STAY]
        .iter()
        .map(|&x| b.step(&t, x).reward)
        .collect();
    assert_eq!(rewards, vec![0.0, 1.0, 0.0, 0.0, 0.0]);
}

#[test]
fn steering_costs_what_the_parameter_says() {
    let mut t = small();
    t.params.steer_cost = 0.1;
    let mut ag = Agent::new(&t, 1, 0);
    let s = ag.step(&t, UP); // (0, 1): colour 0
    assert!((s.reward - 0.9).abs() < 1e-12);
    assert_eq!(ag.step(&t, STAY).reward, 1.0);
}

#[test]
fn the_best_path_avoids_obstacles() {
    let t = small();
    assert_eq!(t.best_from(0, Some(0)), Some(2)); // (2, 4) is out of reach after (0, 1) (0, 2)
    assert_eq!(t.best_from(0, Some(1)), Some(1));
    assert_eq!(t.best_from(0, None), Some(0));
}

#[test]
fn generation_places_five_rectangles_per_colour_and_ten_obstacles() {
    let params = TunnelParams {
        colors: 4,
        ..TunnelParams::default()
    };
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(7);
    let t = Tunnel::generate(&params, &mut rng);
    let (l, w) = (200, 12);
    assert_eq!(t.rects.len(), 4);
    assert!(t.rects.iter().all(|r| r.len() == 5));
    assert_eq!(t.obstacle_shapes.len(), 10);
    let square_or_line = |r: &Rect| r.height == r.len || r.height == 1 || r.len == 1;
    assert!(t.obstacle_shapes.iter().all(square_or_line));
    for row in 0..w {
        for col in 0..l {
            let obst = t.obstacle_shapes.iter().any(|s| s.contains(row, col));
            assert_eq!(t.is_obstacle(row, col), obst, "obstacle at ({row}, {col})");
            assert!(!(col < 3 && obst), "an obstacle in the first columns");
            for c in 0..4 {
                let inside = t.rects[c].iter().any(|r| r.contains(row, col));
                assert_eq!(
                    t.is_color(c, row, col),
                    inside && !obst,
                    "colour {c} at ({row}, {col})"
                );
            }
        }
    }
    assert!(!t.start_rows.is_empty());
    for &r in &t.start_rows {
        assert!(t.best_from(r, None).is_some());
    }
    // Same seed, same tunnel.
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(7);
    assert_eq!(Tunnel::generate(&params, &mut rng).obstacle, t.obstacle);
}

#[test]
fn the_observation_is_obstacles_agent_and_colours_in_sight() {
    let t = small();
    let mut ag = Agent::new(&t, 2, 0);
    ag.step(&t, STAY); // (2, 1)
    ag.step(&t, STAY); // (2, 2): sight covers columns 2..5
    let o = ag.observe(&t);
    let (w, s) = (3, 4);
    assert_eq!(o.len(), 4 * w * s);
    let at = |ch: usize, r: usize, j: usize| o[(ch * w + r) * s + j];
    for r in 0..w {
        for j in 0..s {
            let col = 2 + j;
            assert_eq!(at(0, r, j), t.is_obstacle(r, col) as i64);
            assert_eq!(at(1, r, j), (r == 2 && j == 0) as i64);
            assert_eq!(at(2, r, j), t.is_color(0, r, col) as i64);
            assert_eq!(at(3, r, j), t.is_color(1, r, col) as i64);
        }
    }
    assert_eq!(at(0, 1, 1), 1);
    // Past the end of the tunnel the window is empty.
    ag.step(&t, STAY); // (2, 3)
    let o = ag.observe(&t);
    let at = |ch: usize, r: usize, j: usize| o[(ch * w + r) * s + j];
    assert_eq!((0..w).map(|r| at(2, r, 3) + at(0, r, 3)).sum::<i64>(), 0);
}

#[test]
fn safetensors_and_onnx_twin_give_the_same_q_values() {
    let dev = Device::Cpu;
    let a = PolicySet::load(&models().join("set.toml"), &dev).unwrap();
    let b = PolicySet::load(&models().join("set-onnx.toml"), &dev).unwrap();
    let states = Tensor::read_npy(models().join("states.npy")).unwrap();
    assert_eq!(states.dims()[1..], [6, 12, 20]);
    let qa = a.q_values(&states).unwrap();
    let qb = b.q_values(&states).unwrap();
    let diff = max_abs_diff(&qa, &qb);
    assert!(diff < 1e-4, "safetensors vs ONNX: max diff {diff}");
    // And the PyTorch twin's own Q-values for policy 0.
    let torch = Tensor::read_npy(models().join("qvalues.npy")).unwrap();
    let q0 = qa.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let diff = max_abs_diff(&q0, &torch);
    assert!(diff < 1e-4, "candle vs PyTorch: max diff {diff}");
}

/// The paper's claims on a small seeded run: 40 tunnels of length 100,
/// four colours, alpha 0, 1 and 5.
fn seeded_run() -> Vec<AlphaResult> {
    let dev = Device::Cpu;
    let set = load_set(&models().join("set.toml"), 4, &dev).unwrap();
    let cfg = EvalConfig {
        params: TunnelParams {
            length: 100,
            colors: 4,
            ..TunnelParams::default()
        },
        alphas: vec![0.0, 1.0, 5.0],
        episodes: 40,
        seed: 3,
        observer: None,
        sample: None,
        crashes: true,
        quiet: true,
    };
    let r = evaluate(&set, &cfg).unwrap();
    for x in &r {
        eprintln!("{x:?}");
    }
    r
}

#[test]
fn legibility_trades_other_colours_for_legibility_on_a_seeded_run() {
    let r = seeded_run();
    let other: Vec<f64> = r.iter().map(|x| x.reward_ratio_other).collect();
    assert!(
        other[0] > other[1] && other[1] >= other[2],
        "the reward ratio of other colours should fall as alpha grows: {other:?}"
    );
    assert!(
        r[1].legibility > r[0].legibility,
        "L should rise from alpha 0 to 1: {r:?}"
    );
    assert_eq!(r[0].legibility_gain, Some(1.0));
}

#[test]
fn crashes_add_up_to_the_failed_episodes_on_a_seeded_run() {
    for r in seeded_run() {
        let c = r.crashes.clone().expect("the seeded run classifies crashes");
        let failed = ((1.0 - r.success) * 40.0).round() as usize;
        assert_eq!(c.crashes, failed, "{r:?}");
        assert_eq!(c.blind + c.dead_end, c.crashes, "{c:?}");
        assert_eq!(c.square + c.vertical + c.horizontal, c.crashes, "{c:?}");
        assert_eq!(c.dead_end == 0, c.dead_end_steps == 0.0, "{c:?}");
    }
}

#[test]
fn legibility_never_exceeds_its_ceiling_and_nears_it_with_alpha_on_a_seeded_run() {
    let r = seeded_run();
    for x in &r {
        assert!(x.legibility <= x.legibility_ceiling + 1e-12, "{x:?}");
    }
    let gap = |x: &AlphaResult| x.legibility_ceiling - x.legibility;
    assert!(
        gap(&r[1]) < gap(&r[0]),
        "alpha 1 should take more legible actions: {r:?}"
    );
}

#[test]
fn success_stays_at_least_0_85_up_to_alpha_1_on_a_seeded_run() {
    let r = seeded_run();
    assert!(
        r[0].success >= 0.85 && r[1].success >= 0.85,
        "success for alpha <= 1: {r:?}"
    );
}

/// A short training run on a small network: weights, log and kept
/// checkpoints are written, the kept checkpoints load into the network,
/// and the same seed gives the same weights (checkpoint timing does not
/// touch the random stream).
#[test]
fn training_writes_weights_log_and_kept_checkpoints_deterministically() {
    use legible_experiments::tunnel::train::{train, TrainConfig};
    use legible_nets::models::paper_tunnel::{PaperTunnel, PaperTunnelConfig};
    use std::time::Duration;

    let run = |dir: &std::path::Path| {
        let cfg = TrainConfig {
            net: PaperTunnelConfig {
                embedding: 4,
                phi: vec![4, 4],
                stride: vec![2, 2],
                psi: vec![8],
                ..PaperTunnelConfig::default()
            },
            env: TunnelParams {
                length: 30,
                ..TunnelParams::default()
            },
            lr: 1e-3,
            lr_decay: 1e-4,
            buffer: 500,
            batch: 8,
            gamma: 0.98,
            epsilon: 0.1,
            envs: 2,
            target_sync: 10,
            all_actions: false,
            warmup: 16,
            tunnels: 6,
            max_time: Duration::from_secs(120),
            checkpoint_secs: 0,
            keep_every: Some(Duration::ZERO),
            seed: 5,
            out: dir.to_path_buf(),
            init: None,
            start_step: 0,
            quiet: true,
        };
        let report = train(&cfg, &Device::Cpu).unwrap();
        assert_eq!(report.tunnels, 6);
        assert!(report.updates > 0, "{report:?}");
        (cfg, report)
    };
    let tmp = std::env::temp_dir().join(format!("legible-train-{}", std::process::id()));
    let (a, b) = (tmp.join("a"), tmp.join("b"));
    let (cfg, _) = run(&a);
    run(&b);

    let log = std::fs::read_to_string(a.join("train_log.csv")).unwrap();
    assert!(
        log.starts_with("seconds,tunnels,transitions,updates,lr,loss"),
        "{log}"
    );
    assert!(log.lines().count() >= 3, "{log}");
    let kept: Vec<String> = std::fs::read_dir(a.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        kept.len() >= 2 && kept.iter().all(|k| k.starts_with("tunnel-step")),
        "{kept:?}"
    );
    for name in &kept {
        let mut vm = candle_nn::VarMap::new();
        PaperTunnel::new(
            &cfg.net,
            candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &Device::Cpu),
        )
        .unwrap();
        vm.load(a.join("checkpoints").join(name)).unwrap();
    }
    let read = |d: &std::path::Path| std::fs::read(d.join("tunnel.safetensors")).unwrap();
    assert_eq!(read(&a), read(&b), "the same seed gave different weights");
    let _ = std::fs::remove_dir_all(&tmp);
}
