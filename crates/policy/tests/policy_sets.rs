//! Policy sets: every form loads, the batched Q-values equal the policies
//! run one by one, the same networks from ONNX and from safetensors agree,
//! and every configuration mistake is a load-time error naming the policy
//! and file.
//!
//! Tolerance: two runs of the same weights (the stacked, per-model and
//! candle-nn paths sum in different orders) agree within 1e-6 of the
//! larger of 10 and the largest |Q|: 1e-5 absolute for small Q-values,
//! 1e-4 for the CartPole policies' Q-values near 100 (where one f32 ulp is
//! 7.6e-6).

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use legible_onnx::OnnxModel;
use legible_policy::{PolicySet, PolicySetConfig, Query, SetForm};
use legible_testing::{max_abs_diff, npy};

const REL: f32 = 1e-6;

fn root() -> PathBuf {
    legible_testing::workspace_root()
}

fn targets() -> PathBuf {
    root().join("models/cartpole-targets")
}

fn sets() -> PathBuf {
    root().join("tests/fixtures/sets")
}

fn close(a: &Tensor, b: &Tensor) -> bool {
    let scale = b
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let d = max_abs_diff(a, b) as f32;
    let ok = d <= REL * scale.max(10.0);
    if !ok {
        eprintln!("max |diff| {d:e} at max |Q| {scale}");
    }
    ok
}

/// Load a set written inline, as if it were a file in `dir`.
fn load_text(dir: &Path, text: &str) -> legible_policy::Result<PolicySet> {
    let path = dir.join("inline.toml");
    let cfg = PolicySetConfig::parse(text, &path)?;
    PolicySet::from_config(cfg, &path, &Device::Cpu)
}

fn err_text(r: legible_policy::Result<PolicySet>) -> String {
    format!("{:#}", r.expect_err("expected a load error"))
}

#[test]
fn same_architecture_onnx_policies_are_stacked_and_match_each_model() {
    let set = PolicySet::load(&targets().join("set.toml"), &Device::Cpu).unwrap();
    assert!(
        matches!(set.form(), SetForm::Stacked { .. }),
        "{}",
        set.form().describe()
    );
    assert_eq!(set.policies(), ["far-left", "left", "right", "far-right"]);
    assert_eq!(set.n_actions(), 2);
    let states = npy(&targets().join("states.npy"));
    for b in [1usize, 7, 64] {
        let x = states.narrow(0, 0, b.min(states.dims()[0])).unwrap();
        let x = if b > states.dims()[0] {
            x.repeat((2, 1)).unwrap()
        } else {
            x
        };
        let q = set.q_values(&x).unwrap();
        assert_eq!(q.dims(), &[x.dims()[0], 4, 2]);
        for (c, name) in set.policies().iter().enumerate() {
            let model = OnnxModel::load(&targets().join(format!("{name}.onnx")), &Device::Cpu).unwrap();
            let want = model.run(std::slice::from_ref(&x)).unwrap().remove(0);
            let got = q.narrow(1, c, 1).unwrap().squeeze(1).unwrap();
            assert!(close(&got, &want), "policy {name}, batch {b}");
        }
        let seq = set
            .q_values_with(
                &x,
                Query {
                    one_policy_at_a_time: true,
                    ..Query::default()
                },
            )
            .unwrap();
        assert!(close(&q, &seq));
    }
}

#[test]
fn safetensors_and_onnx_give_the_same_q_values() {
    let onnx = PolicySet::load(&targets().join("set.toml"), &Device::Cpu).unwrap();
    let st = PolicySet::load(&targets().join("set-safetensors.toml"), &Device::Cpu).unwrap();
    assert!(matches!(st.form(), SetForm::Stacked { .. }));
    let states = npy(&targets().join("states.npy"));
    let a = onnx.q_values(&states).unwrap();
    let b = st.q_values(&states).unwrap();
    assert!(close(&a, &b));
    // The safetensors networks run one by one (candle-nn modules) agree too.
    let seq = st
        .q_values_with(
            &states,
            Query {
                one_policy_at_a_time: true,
                ..Query::default()
            },
        )
        .unwrap();
    assert!(close(&a, &seq));
}

#[test]
fn mixed_formats_in_one_set() {
    let text = r#"
        [[policy]]
        name = "a"
        model = "far-left.onnx"
        [[policy]]
        name = "b"
        model = "left.safetensors"
        arch = { kind = "mlp", input = 4, hidden = [120, 84], actions = 2 }
    "#;
    let set = load_text(&targets(), text).unwrap();
    assert!(matches!(set.form(), SetForm::Stacked { .. }));
    let x = npy(&targets().join("states.npy"));
    let q = set.q_values(&x).unwrap();
    let full = PolicySet::load(&targets().join("set.toml"), &Device::Cpu)
        .unwrap()
        .q_values(&x)
        .unwrap();
    assert!(close(&q, &full.narrow(1, 0, 2).unwrap()));
}

#[test]
fn different_architectures_run_one_after_another() {
    // The dueling fixture takes 6 inputs: give it a set of its own shape.
    let text = r#"
        [[policy]]
        name = "legacy"
        model = "legacy.onnx"
        [[policy]]
        name = "dynamo"
        model = "dynamo.onnx"
    "#;
    let dir = root().join("tests/fixtures/onnx/dueling");
    let set = load_text(&dir, text).unwrap();
    assert!(
        matches!(set.form(), SetForm::Separate(_)),
        "{}",
        set.form().describe()
    );
    let x = npy(&dir.join("input_b5.npy"));
    let want = npy(&dir.join("expected_b5.npy"));
    let q = set.q_values(&x).unwrap();
    for c in 0..2 {
        let got = q.narrow(1, c, 1).unwrap().squeeze(1).unwrap();
        assert!(max_abs_diff(&got, &want) <= 1e-4);
    }
}

#[test]
fn shared_network_over_views_equals_each_view_run_alone() {
    let set = PolicySet::load(&sets().join("tunnel_views.toml"), &Device::Cpu).unwrap();
    assert!(matches!(set.form(), SetForm::Shared { .. }));
    assert_eq!(set.state().dims, [6, 12, 20]);
    assert_eq!(set.state().dtype, DType::I64);
    let states = npy(&sets().join("tunnel_states.npy"));
    let q = set.q_values(&states).unwrap();
    assert_eq!(q.dims(), &[5, 4, 3]);
    let model = OnnxModel::load(
        &root().join("tests/fixtures/onnx/tunnel_embed/legacy.onnx"),
        &Device::Cpu,
    )
    .unwrap();
    for c in 0..4u32 {
        let idx = Tensor::new(&[2 + c, 0, 1], &Device::Cpu).unwrap();
        let view = states.index_select(&idx, 1).unwrap();
        let want = model.run(&[view]).unwrap().remove(0);
        let got = q.narrow(1, c as usize, 1).unwrap().squeeze(1).unwrap();
        assert!(close(&got, &want), "colour {c}");
    }
    // A batch large enough to be split into cache-sized chunks.
    let big = states.repeat((40, 1, 1, 1)).unwrap();
    let qb = set.q_values(&big).unwrap();
    assert!(close(&qb.narrow(0, 195, 5).unwrap(), &q));
}

#[test]
fn remap_views_rewrite_integer_codes() {
    // One grid of codes (0 empty, 1 obstacle, 2 agent, 3.. colours) seen by
    // two policies that each keep only their own colour: the network is
    // the tabular-free tunnel fixture, which reads 0/1 matrices.
    let text = r#"
        [state]
        shape = [3, 12, 20]
        dtype = "i64"
        [network]
        model = "../onnx/tunnel_embed/legacy.onnx"
        [[policy]]
        name = "keep-3"
        view = { remap = [[3, 1], [4, 0]] }
        [[policy]]
        name = "keep-4"
        view = { remap = [[3, 0], [4, 1]] }
    "#;
    let set = load_text(&sets(), text).unwrap();
    let codes: Vec<i64> = (0..2 * 3 * 12 * 20).map(|i| [0, 1, 3, 4][i % 4]).collect();
    let states = Tensor::from_vec(codes.clone(), (2, 3, 12, 20), &Device::Cpu).unwrap();
    let q = set.q_values(&states).unwrap();
    let model = OnnxModel::load(
        &root().join("tests/fixtures/onnx/tunnel_embed/legacy.onnx"),
        &Device::Cpu,
    )
    .unwrap();
    for (c, own) in [3i64, 4].into_iter().enumerate() {
        let seen: Vec<i64> = codes
            .iter()
            .map(|&v| match v {
                3 | 4 => (v == own) as i64,
                v => v,
            })
            .collect();
        let view = Tensor::from_vec(seen, (2, 3, 12, 20), &Device::Cpu).unwrap();
        let want = model.run(&[view]).unwrap().remove(0);
        let got = q.narrow(1, c, 1).unwrap().squeeze(1).unwrap();
        assert!(close(&got, &want));
    }
}

#[test]
fn multi_head_network_selects_heads_in_policy_order() {
    let set = PolicySet::load(&sets().join("multihead.toml"), &Device::Cpu).unwrap();
    assert!(matches!(set.form(), SetForm::MultiHead { .. }));
    let dir = root().join("tests/fixtures/onnx/multihead");
    let x = npy(&dir.join("input_b5.npy"));
    let want = npy(&dir.join("expected_b5.npy")); // [5, 4, 2], heads 0..3
    let q = set.q_values(&x).unwrap();
    for (c, head) in [3usize, 1, 0, 2].into_iter().enumerate() {
        let got = q.narrow(1, c, 1).unwrap();
        assert!(
            max_abs_diff(&got, &want.narrow(1, head, 1).unwrap()) <= 1e-4,
            "policy {c}"
        );
    }
}

#[test]
fn q_tables_are_indexed_by_state() {
    let set = PolicySet::load(&sets().join("tabular.toml"), &Device::Cpu).unwrap();
    assert!(matches!(set.form(), SetForm::Tabular(_)));
    assert_eq!(set.n_actions(), 4);
    let tables: Vec<Tensor> = (0..3)
        .map(|i| npy(&sets().join(format!("table{i}.npy"))))
        .collect();
    let states = Tensor::new(&[0i64, 8, 3, 3], &Device::Cpu).unwrap();
    let q = set.q_values(&states).unwrap();
    assert_eq!(q.dims(), &[4, 3, 4]);
    for (row, s) in [0usize, 8, 3, 3].into_iter().enumerate() {
        for (c, t) in tables.iter().enumerate() {
            let got = q.get(row).unwrap().get(c).unwrap();
            assert_eq!(max_abs_diff(&got, &t.get(s).unwrap()), 0.0);
        }
    }
    let err = format!(
        "{:#}",
        set.q_values(&Tensor::new(&[9i64], &Device::Cpu).unwrap())
            .unwrap_err()
    );
    assert!(err.contains("state 9") && err.contains("9 states"), "{err}");
    let err = format!(
        "{:#}",
        set.q_values(&Tensor::new(&[-1i64], &Device::Cpu).unwrap())
            .unwrap_err()
    );
    assert!(err.contains("not a table index"), "{err}");
}

#[test]
fn the_set_files_settings_reach_the_head() {
    let set = PolicySet::load(&sets().join("tabular.toml"), &Device::Cpu).unwrap();
    let s = set.settings();
    assert_eq!(s.head.alpha(), 0.5);
    assert_eq!(s.prior.as_deref(), Some(&[0.5, 0.25, 0.25][..]));
    let q = set
        .q_values(&Tensor::new(&[1i64, 2], &Device::Cpu).unwrap())
        .unwrap();
    let out = set.legibility(&q, &[0, 2], &s.head).unwrap();
    // With a non-uniform prior the posterior of an uninformative action is
    // the prior, and every column sums to 1.
    let sums = out
        .posterior
        .sum(1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5), "{sums:?}");
    assert!(set.head(Some(-1.0)).is_err());
}

#[test]
fn wrong_states_are_refused_with_the_expected_shape() {
    let set = PolicySet::load(&targets().join("set.toml"), &Device::Cpu).unwrap();
    let bad = Tensor::zeros((3, 5), DType::F32, &Device::Cpu).unwrap();
    let err = format!("{:#}", set.q_values(&bad).unwrap_err());
    assert!(err.contains("[N, 4]") && err.contains("[3, 5]"), "{err}");
    let bad = Tensor::zeros((3, 4), DType::I64, &Device::Cpu).unwrap();
    assert!(format!("{:#}", set.q_values(&bad).unwrap_err()).contains("I64"));
    let err = format!("{:#}", set.policy_index("middle").unwrap_err());
    assert!(err.contains("middle") && err.contains("far-left"), "{err}");
}

#[test]
fn load_errors_name_the_policy_and_the_file() {
    let t = targets();
    let cases: Vec<(&str, &str, Vec<&str>)> = vec![
        (
            "[[policy]]\nname = \"a\"\nmodel = \"missing.onnx\"\n",
            "missing file",
            vec!["'a'", "missing.onnx"],
        ),
        (
            "[[policy]]\nname = \"a\"\nmodel = \"set.toml\"\n",
            "not a model file",
            vec!["'a'", "set.toml", "not a model legible reads"],
        ),
        (
            "[[policy]]\nname = \"a\"\nmodel = \"left.safetensors\"\narch = { kind = \"mlp\", input = 4, hidden = [120, 84], actions = 2, prefix = \"q_net\" }\n",
            "key missing",
            vec!["'a'", "q_net.0.weight"],
        ),
        (
            "[[policy]]\nname = \"a\"\nmodel = \"left.safetensors\"\narch = { kind = \"mlp\", input = 4, hidden = [64, 84], actions = 2 }\n",
            "shape does not match the spec",
            vec!["'a'", "network.0.weight", "64"],
        ),
        (
            "[[policy]]\nname = \"a\"\nmodel = \"left.pt\"\narch = { kind = \"mlp\", input = 4, hidden = [64], actions = 2 }\n",
            "a PyTorch checkpoint read directly, with a spec that does not fit",
            vec!["'a'", "left.pt", "network.0.weight"],
        ),
        (
            "[[policy]]\nname = \"a\"\nmodel = \"left.onnx\"\n[[policy]]\nname = \"b\"\nmodel = \"../../tests/fixtures/onnx/sb3_dqn/legacy.onnx\"\n",
            "states differ",
            vec!["'b'", "sb3_dqn", "same state"],
        ),
        (
            "[[policy]]\nname = \"a\"\nmodel = \"left.onnx\"\n[[policy]]\nname = \"a\"\nmodel = \"right.onnx\"\n",
            "duplicate name",
            vec!["'a'", "twice"],
        ),
        (
            "[[policy]]\nname = \"a\"\nmodel = \"left.onnx\"\ntable = \"t.npy\"\n",
            "model and table",
            vec!["'a'", "exactly one"],
        ),
        (
            "[[policy]]\nname = \"a\"\nmodel = \"left.onnx\"\n[legibility]\nprior = [0.5, 0.6]\n",
            "prior length",
            vec!["prior", "2 entries for 1"],
        ),
        (
            "[[policy]]\nname = \"a\"\nmodel = \"left.onnx\"\n[observer]\nkind = \"boltzmann\"\ntau = 0.0\n",
            "bad tau",
            vec!["tau"],
        ),
        ("[[policy]]\nname = \"a\"\nmodle = \"left.onnx\"\n", "unknown key", vec!["modle"]),
    ];
    for (text, what, needles) in cases {
        let err = err_text(load_text(&t, text));
        for n in needles {
            assert!(err.contains(n), "{what}: '{n}' not in: {err}");
        }
    }
}

#[test]
fn action_counts_must_agree() {
    let text = r#"
        [[policy]]
        name = "two"
        model = "legacy.onnx"
        [[policy]]
        name = "also-two"
        model = "dynamo.onnx"
    "#;
    // Same state, different action counts: the multi-head fixture has
    // [N, 4, 2] outputs, which is not a single-head policy.
    let err = err_text(load_text(&root().join("tests/fixtures/onnx/multihead"), text));
    assert!(err.contains("'two'") && err.contains("[N, A]"), "{err}");
}

#[test]
fn view_errors_name_the_policy() {
    let base = r#"
        [state]
        shape = [6, 12, 20]
        dtype = "i64"
        [network]
        model = "../onnx/tunnel_embed/legacy.onnx"
    "#;
    let cases = [
        ("view = { axis = 1, select = [2, 0, 9] }", "out of range"),
        ("view = { axis = 1, select = [2, 0] }", "takes I64 [N, 3, 12, 20]"),
        ("view = { axis = 5, select = [0] }", "not a state axis"),
        ("head = 0", "every policy has a `view`"),
    ];
    for (view, needle) in cases {
        let text = format!("{base}\n[[policy]]\nname = \"red\"\n{view}\n[[policy]]\nname = \"blue\"\nview = {{ axis = 1, select = [3, 0, 1] }}\n");
        let err = err_text(load_text(&sets(), &text));
        assert!(err.contains(needle), "{view}: {err}");
        if needle != "every policy has a `view`" {
            assert!(err.contains("'red'"), "{err}");
        }
    }
}

#[test]
fn torch_and_safetensors_files_load_without_an_arch() {
    // The weights say what they are (nets::infer); the same Q-values as the ONNX export.
    let t = targets();
    let onnx = load_text(&t, "[[policy]]\nname = \"a\"\nmodel = \"left.onnx\"\n").unwrap();
    let states = Tensor::randn(0f32, 1.0, (5, 4), &Device::Cpu).unwrap();
    let want = onnx.q_values(&states).unwrap();
    for file in ["left.pt", "left.safetensors"] {
        let set = load_text(&t, &format!("[[policy]]\nname = \"a\"\nmodel = \"{file}\"\n")).unwrap();
        let q = set.q_values(&states).unwrap();
        let d = (q - &want)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-4, "{file}: {d} off");
    }
}
