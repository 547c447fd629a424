//! The legibility head (Mirror Agent Model): properties over random inputs,
//! hand-worked cases for each observer model, the sequential observer, the
//! metrics, and every bad-input error.
//!
//! Why one file of ~900 lines: the property tests and the hand-worked cases
//! share the generators and the f64 reference comparisons; it is one
//! integration-test binary (one link) instead of three.

use candle_core::{DType, Device, Tensor};
use legible_core::Error;
use legible_head::reference::{reference, ReferenceOutput};
use legible_head::{
    legibility_gain, Belief, LegibilityAccumulator, LegibilityHead, LegibilityInputs, LegibilityOutput,
    ObserverModel, Prior, SequentialObserver,
};
use proptest::prelude::*;
use rand::SeedableRng;

// ---------------------------------------------------------------- helpers

fn t3(v: &[f32], b: usize, c: usize, a: usize) -> Tensor {
    Tensor::from_vec(v.to_vec(), (b, c, a), &Device::Cpu).unwrap()
}

fn vals(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn head(model: ObserverModel, alpha: f64) -> LegibilityHead {
    LegibilityHead::new(model, alpha).unwrap()
}

const BOLTZ1: ObserverModel = ObserverModel::Boltzmann { tau: 1.0 };

/// `|got - want| <= tol * max(1, |want|)`, with `-inf` only matching `-inf`.
fn close(got: f32, want: f64, tol: f64) -> bool {
    if want == f64::NEG_INFINITY || got == f32::NEG_INFINITY {
        return got == f32::NEG_INFINITY && want == f64::NEG_INFINITY;
    }
    (got as f64 - want).abs() <= tol * want.abs().max(1.0)
}

fn assert_all_close(got: &[f32], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(close(g, w, tol), "{what}[{i}]: got {g}, want {w}");
    }
}

/// Argument errors name their argument.
fn arg_of<T: std::fmt::Debug>(r: legible_core::Result<T>) -> String {
    match r {
        Err(Error::Argument { arg, .. }) => arg,
        other => panic!("expected an argument error, got {other:?}"),
    }
}

// ---------------------------------------------------------- random inputs

#[derive(Debug, Clone)]
enum PriorKind {
    Uniform,
    Probs(Vec<f32>),
    Beliefs(Vec<Belief>),
}

#[derive(Debug, Clone)]
struct Case {
    dims: (usize, usize, usize),
    q_r: Vec<f32>,
    q_h: Option<Vec<f32>>,
    pursued: Vec<usize>,
    prior: PriorKind,
    model: ObserverModel,
    alpha: f64,
}

impl Case {
    fn tensors(&self) -> (Tensor, Option<Tensor>, Option<Tensor>) {
        let (b, c, a) = self.dims;
        let q_r = t3(&self.q_r, b, c, a);
        let q_h = self.q_h.as_ref().map(|q| t3(q, b, c, a));
        let prior = match &self.prior {
            PriorKind::Probs(p) => Some(Tensor::from_vec(p.clone(), (b, c), &Device::Cpu).unwrap()),
            _ => None,
        };
        (q_r, q_h, prior)
    }

    fn run(&self, ops: bool) -> LegibilityOutput {
        let (q_r, q_h, prior_t) = self.tensors();
        let mut inp = LegibilityInputs::new(&q_r, &self.pursued);
        if let Some(q) = &q_h {
            inp = inp.observer_q(q);
        }
        inp = match (&self.prior, &prior_t) {
            (PriorKind::Probs(_), Some(t)) => inp.prior(Prior::Probs(t)),
            (PriorKind::Beliefs(bs), _) => inp.prior(Prior::Beliefs(bs)),
            _ => inp,
        };
        let h = head(self.model, self.alpha);
        if ops { h.compute_ops(&inp) } else { h.compute(&inp) }.unwrap()
    }

    fn reference(&self) -> ReferenceOutput {
        let f = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
        let q_r = f(&self.q_r);
        let q_h = self.q_h.as_deref().map(f).unwrap_or_else(|| q_r.clone());
        let log_prior: Option<Vec<f64>> = match &self.prior {
            PriorKind::Uniform => None,
            PriorKind::Probs(p) => Some(p.iter().map(|&x| (x as f64).ln()).collect()),
            PriorKind::Beliefs(bs) => Some(bs.iter().flat_map(|b| b.log_p.clone()).collect()),
        };
        reference(
            &q_r,
            &q_h,
            self.dims,
            &self.pursued,
            log_prior.as_deref(),
            self.model,
            self.alpha,
        )
    }
}

fn qval() -> BoxedStrategy<f32> {
    // Integers make ties (which the epsilon-greedy family shares out).
    prop_oneof![-10.0f32..10.0, (-2i32..=2).prop_map(|x| x as f32)].boxed()
}

/// Also huge gaps, so that linear-space probabilities underflow and the fused
/// kernel takes its log-space fallback.
fn wide_qval() -> BoxedStrategy<f32> {
    prop_oneof![
        3 => qval(),
        1 => prop::sample::select(vec![-1e4f32, 1e4, 3e3, -2.5e3]),
    ]
    .boxed()
}

fn model() -> impl Strategy<Value = ObserverModel> {
    prop_oneof![
        (0.05f64..5.0).prop_map(|tau| ObserverModel::Boltzmann { tau }),
        (0.0f64..=1.0).prop_map(|eps| ObserverModel::EpsilonGreedy { eps }),
        Just(ObserverModel::EpsilonGreedy { eps: 1.0 }),
        Just(ObserverModel::Greedy),
    ]
}

/// Prior rows from weights, some exactly zero.
fn prior_rows(w: &[f64], c: usize) -> Vec<Vec<f64>> {
    w.chunks(c)
        .map(|r| {
            let s: f64 = r.iter().sum();
            if s == 0.0 {
                vec![1.0 / c as f64; c]
            } else {
                r.iter().map(|x| x / s).collect()
            }
        })
        .collect()
}

fn case_with(model: BoxedStrategy<ObserverModel>, q: BoxedStrategy<f32>) -> impl Strategy<Value = Case> {
    (
        (1usize..5, 1usize..6, 1usize..5),
        model,
        0.0f64..5.0,
        any::<bool>(),
        0u8..3,
    )
        .prop_flat_map(move |((b, c, a), model, alpha, separate, prior_kind)| {
            let n = b * c * a;
            let weight = prop_oneof![1 => Just(0.0f64), 3 => 0.01f64..1.0];
            (
                prop::collection::vec(q.clone(), n),
                prop::collection::vec(q.clone(), n),
                prop::collection::vec(0..c, b),
                prop::collection::vec(weight, b * c),
            )
                .prop_map(move |(q_r, q_h, pursued, w)| {
                    let rows = prior_rows(&w, c);
                    let prior = match prior_kind {
                        0 => PriorKind::Uniform,
                        1 => PriorKind::Probs(rows.iter().flatten().map(|&x| x as f32).collect()),
                        _ => {
                            PriorKind::Beliefs(rows.iter().map(|r| Belief::from_probs(r).unwrap()).collect())
                        }
                    };
                    Case {
                        dims: (b, c, a),
                        q_r,
                        q_h: separate.then_some(q_h),
                        pursued,
                        prior,
                        model,
                        alpha,
                    }
                })
        })
}

fn case() -> impl Strategy<Value = Case> {
    case_with(model().boxed(), wide_qval())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn posterior_and_action_probs_are_normalised(case in case()) {
        let (b, c, a) = case.dims;
        for ops in [false, true] {
            let out = case.run(ops);
            let post = vals(&out.posterior);
            let probs = vals(&out.action_probs);
            for row in 0..b {
                for j in 0..a {
                    let s: f64 = (0..c).map(|k| post[(row * c + k) * a + j] as f64).sum();
                    prop_assert!((s - 1.0).abs() < 1e-5, "posterior [{row}, :, {j}] sums to {s}");
                }
                for k in 0..c {
                    let s: f64 = (0..a).map(|j| probs[(row * c + k) * a + j] as f64).sum();
                    prop_assert!((s - 1.0).abs() < 1e-5, "action probs [{row}, {k}, :] sum to {s}");
                }
            }
        }
    }

    #[test]
    fn alpha_zero_gives_the_greedy_argmax(mut case in case()) {
        case.alpha = 0.0;
        let (_, c, a) = case.dims;
        for ops in [false, true] {
            let out = case.run(ops);
            for (row, &r) in case.pursued.iter().enumerate() {
                let q = &case.q_r[(row * c + r) * a..(row * c + r + 1) * a];
                let m = q.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let want = q.iter().position(|&x| x == m).unwrap() as u32;
                prop_assert_eq!(out.greedy_action[row], want);
                prop_assert_eq!(out.legible_action[row], want);
            }
            prop_assert_eq!(vals(&out.q_leg), case.pursued.iter().enumerate()
                .flat_map(|(row, &r)| case.q_r[(row * c + r) * a..(row * c + r + 1) * a].to_vec())
                .collect::<Vec<_>>());
        }
    }

    /// Eq. 1: -log P(a|pi_R,s) + log E_pi[P(a|pi,s)] - log P(pi_R) = -log P(pi_R|s,a)
    /// under a uniform prior, checked on the head's Q_leg (alpha = 1).
    #[test]
    fn cross_entropy_form_matches_the_log_posterior(
        mut case in case_with((0.2f64..5.0).prop_map(|tau| ObserverModel::Boltzmann { tau }).boxed(), qval())
    ) {
        case.prior = PriorKind::Uniform;
        case.alpha = 1.0;
        let (b, c, a) = case.dims;
        let rf = case.reference();
        for ops in [false, true] {
            let out = case.run(ops);
            let q_leg = vals(&out.q_leg);
            for row in 0..b {
                let r = case.pursued[row];
                for j in 0..a {
                    let p = |k: usize| rf.action_probs[(row * c + k) * a + j];
                    let mean: f64 = (0..c).map(p).sum::<f64>() / c as f64;
                    let h = -p(r).ln() + mean.ln() + (c as f64).ln();
                    let q = case.q_r[(row * c + r) * a + j] as f64;
                    let minus_log_post = q - q_leg[row * a + j] as f64;
                    prop_assert!((h - minus_log_post).abs() < 1e-5 * h.abs().max(1.0),
                        "row {row} action {j}: H = {h}, -log P(pi_R|s,a) = {minus_log_post}");
                    // And exactly, in the reference's f64.
                    let lp = (rf.posterior[(row * c + r) * a + j]).ln();
                    prop_assert!((h + lp).abs() < 1e-9 * h.abs().max(1.0));
                }
            }
        }
    }

    #[test]
    fn identical_policies_give_the_prior_as_posterior(case in case()) {
        let (b, c, a) = case.dims;
        let mut same = case.clone();
        let mut q_h = vec![0f32; b * c * a];
        let src = case.q_h.as_ref().unwrap_or(&case.q_r);
        for row in 0..b {
            for k in 0..c {
                let dst = (row * c + k) * a;
                q_h[dst..dst + a].copy_from_slice(&src[row * c * a..row * c * a + a]);
            }
        }
        same.q_h = Some(q_h);
        same.prior = PriorKind::Uniform;
        for ops in [false, true] {
            let out = same.run(ops);
            for &x in &vals(&out.posterior) {
                prop_assert!((x as f64 - 1.0 / c as f64).abs() < 1e-6, "posterior {x} with {c} identical policies");
            }
        }
        // With any prior the posterior is that prior.
        if let PriorKind::Probs(p) = &case.prior {
            same.prior = case.prior.clone();
            let post = vals(&same.run(false).posterior);
            for row in 0..b {
                for k in 0..c {
                    for j in 0..a {
                        prop_assert!((post[(row * c + k) * a + j] - p[row * c + k]).abs() < 1e-6);
                    }
                }
            }
        }
    }

    #[test]
    fn fused_ops_and_reference_agree(case in case()) {
        let (b, _, a) = case.dims;
        let rf = case.reference();
        let fused = case.run(false);
        let ops = case.run(true);
        for (name, out) in [("fused", &fused), ("ops", &ops)] {
            assert_all_close(&vals(&out.action_probs), &rf.action_probs, 1e-5, &format!("{name} action_probs"));
            assert_all_close(&vals(&out.posterior), &rf.posterior, 1e-5, &format!("{name} posterior"));
            assert_all_close(&vals(&out.q_leg), &rf.q_leg, 1e-5, &format!("{name} q_leg"));
            prop_assert_eq!(&out.greedy_action, &rf.greedy.iter().map(|&x| x as u32).collect::<Vec<_>>());
            for row in 0..b {
                let q = &rf.q_leg[row * a..(row + 1) * a];
                let best = q.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let got = out.legible_action[row] as usize;
                if best == f64::NEG_INFINITY {
                    prop_assert_eq!(got, rf.greedy[row]);
                } else {
                    // The pick is a maximum up to rounding, and the reference's when no near-tie.
                    prop_assert!(q[got] >= best - 1e-5 * best.abs().max(1.0));
                    let runner_up = q.iter().enumerate().filter(|&(i, _)| i != rf.legible[row])
                        .map(|(_, &v)| v).fold(f64::NEG_INFINITY, f64::max);
                    if best - runner_up > 1e-4 * best.abs().max(1.0) {
                        prop_assert_eq!(got, rf.legible[row]);
                    }
                }
            }
        }
        // The two production paths agree with each other more tightly still.
        let (qf, qo) = (vals(&fused.q_leg), vals(&ops.q_leg));
        for (x, y) in qf.iter().zip(&qo) {
            prop_assert!(close(*x, *y as f64, 1e-6), "fused {x} vs ops {y}");
        }
    }

    #[test]
    fn sampling_never_picks_ruled_out_actions(case in case(), seed in any::<u64>()) {
        let out = case.run(false);
        let (b, _, a) = case.dims;
        let q = vals(&out.q_leg);
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        for _ in 0..8 {
            let s = out.sample_actions(0.5, &mut rng).unwrap();
            for row in 0..b {
                let j = s[row] as usize;
                prop_assert!(j < a);
                let all_out = q[row * a..(row + 1) * a].iter().all(|&x| x == f32::NEG_INFINITY);
                if all_out {
                    prop_assert_eq!(s[row], out.greedy_action[row]);
                } else {
                    prop_assert!(q[row * a + j] > f32::NEG_INFINITY);
                }
            }
        }
    }
}

// ------------------------------------------------------ hand-worked cases

/// C = 2, A = 2, Boltzmann tau = 1, Q = [[1, 0], [0, 1]], pi_R = 0, alpha = 1.
///   P(a|pi_0) = softmax(1, 0) = [s(1), s(-1)] = [0.7310586, 0.2689414] (s: logistic)
///   P(a|pi_1) = [0.2689414, 0.7310586]
///   P(pi_0|a_0) = 0.7310586 / (0.7310586 + 0.2689414) = 0.7310586, P(pi_0|a_1) = 0.2689414
///   Q_leg = [1 + ln 0.7310586, 0 + ln 0.2689414] = [0.6867383, -1.3132617]
#[test]
fn boltzmann_hand_worked() {
    let q = t3(&[1.0, 0.0, 0.0, 1.0], 1, 2, 2);
    for ops in [false, true] {
        let h = head(BOLTZ1, 1.0);
        let inp = LegibilityInputs::new(&q, &[0]);
        let out = if ops { h.compute_ops(&inp) } else { h.compute(&inp) }.unwrap();
        let (s1, s_1) = (0.731_058_6, 0.268_941_4);
        assert_all_close(&vals(&out.action_probs), &[s1, s_1, s_1, s1], 1e-6, "P(a|pi)");
        assert_all_close(&vals(&out.posterior), &[s1, s_1, s_1, s1], 1e-6, "P(pi|a)");
        assert_all_close(&vals(&out.q_leg), &[0.686_738_3, -1.313_261_7], 1e-6, "Q_leg");
        assert_eq!((out.legible_action[0], out.greedy_action[0]), (0, 0));
    }
}

/// Legibility changes the action. pi_R = 0 with Q(pi_0) = [1, 0.9], Q(pi_1) = [2, 0];
/// Boltzmann tau = 1, alpha = 1.
///   P(a|pi_0) = softmax(1, 0.9) = [0.5249792, 0.4750208]
///   P(a|pi_1) = softmax(2, 0)   = [0.8807971, 0.1192029]
///   P(pi_0|a_0) = 0.5249792 / 1.4057763 = 0.3734443; P(pi_0|a_1) = 0.4750208 / 0.5942237 = 0.7993972
///   Q_leg = [1 + ln 0.3734443, 0.9 + ln 0.7993972] = [0.0150137, 0.6761027] -> legible 1, greedy 0
#[test]
fn boltzmann_legibility_changes_the_action() {
    let q = t3(&[1.0, 0.9, 2.0, 0.0], 1, 2, 2);
    let out = head(BOLTZ1, 1.0)
        .compute(&LegibilityInputs::new(&q, &[0]))
        .unwrap();
    assert_all_close(&vals(&out.q_leg), &[0.015_013_7, 0.676_102_7], 1e-6, "Q_leg");
    assert_eq!(vals(&out.posterior)[..2].len(), 2);
    assert!((vals(&out.posterior)[0] - 0.373_444_3).abs() < 1e-6);
    assert_eq!((out.legible_action[0], out.greedy_action[0]), (1, 0));
    // With alpha = 0.1 the Q gap wins: 1 + 0.1 ln 0.3734 = 0.9015 > 0.9 + 0.1 ln 0.7994 = 0.8776.
    let out = head(BOLTZ1, 0.1)
        .compute(&LegibilityInputs::new(&q, &[0]))
        .unwrap();
    assert_eq!(out.legible_action[0], 0);
}

/// Epsilon-greedy eps = 0.2, C = 2, A = 3; pi_0: Q = [3, 1, 1], pi_1: Q = [0, 2, 2]
/// (two tied maxima); pi_R = 0, alpha = 2. eps/|A| = 0.0666667.
///   P(a|pi_0) = [0.8 + 0.0666667, 0.0666667, 0.0666667] = [0.8666667, 0.0666667, 0.0666667]
///   P(a|pi_1) = [0.0666667, 0.8/2 + 0.0666667, same]    = [0.0666667, 0.4666667, 0.4666667]
///   P(pi_0|a_0) = 0.8666667 / 0.9333333 = 13/14; P(pi_0|a_1) = 0.0666667 / 0.5333333 = 1/8
///   Q_leg = [3 + 2 ln(13/14), 1 + 2 ln(1/8), same] = [2.8517841, -3.1588831, -3.1588831]
#[test]
fn epsilon_greedy_hand_worked() {
    let q = t3(&[3.0, 1.0, 1.0, 0.0, 2.0, 2.0], 1, 2, 3);
    let h = head(ObserverModel::EpsilonGreedy { eps: 0.2 }, 2.0);
    for ops in [false, true] {
        let inp = LegibilityInputs::new(&q, &[0]);
        let out = if ops { h.compute_ops(&inp) } else { h.compute(&inp) }.unwrap();
        let (e, hi0, hi1) = (0.2 / 3.0, 0.8 + 0.2 / 3.0, 0.4 + 0.2 / 3.0);
        assert_all_close(
            &vals(&out.action_probs),
            &[hi0, e, e, e, hi1, hi1],
            1e-6,
            "P(a|pi)",
        );
        let p = vals(&out.posterior);
        assert!((p[0] as f64 - 13.0 / 14.0).abs() < 1e-6 && (p[1] as f64 - 0.125).abs() < 1e-6);
        assert_all_close(
            &vals(&out.q_leg),
            &[2.851_784_1, -3.158_883_1, -3.158_883_1],
            1e-6,
            "Q_leg",
        );
        assert_eq!(out.legible_action[0], 0);
    }
}

/// Greedy observer, C = 2, A = 3: pi_0: Q = [1, 0, 0], pi_1: Q = [0, 1, 1].
///   P(a|pi_0) = [1, 0, 0]; P(a|pi_1) = [0, 1/2, 1/2] (ties share the mass)
///   P(pi_0|a) = [1, 0, 0]
///   pi_R = 1, alpha = 1: Q_leg = [-inf (P(a_0|pi_1) = 0), 1 + ln 1, 1 + ln 1] = [-inf, 1, 1] -> action 1
///   pi_R = 0: Q_leg = [1, -inf, -inf] -> action 0
#[test]
fn greedy_zero_probability_actions_are_minus_inf_and_never_chosen() {
    let q = t3(
        &[1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0],
        2,
        2,
        3,
    );
    let h = head(ObserverModel::Greedy, 1.0);
    for ops in [false, true] {
        let inp = LegibilityInputs::new(&q, &[1, 0]);
        let out = if ops { h.compute_ops(&inp) } else { h.compute(&inp) }.unwrap();
        assert_eq!(vals(&out.action_probs)[..6], [1.0, 0.0, 0.0, 0.0, 0.5, 0.5]);
        assert_eq!(vals(&out.posterior)[..6], [1.0, 0.0, 0.0, 0.0, 1.0, 1.0]);
        let ninf = f32::NEG_INFINITY;
        assert_eq!(vals(&out.q_leg), [ninf, 1.0, 1.0, 1.0, ninf, ninf]);
        assert_eq!(out.legible_action, [1, 0]);
    }

    // The observer rules out the agent's favourite: Q_R(pi_0) = [0, 5, 1] but the observer
    // sees Q_H(pi_0) = [0, 0, 1], Q_H(pi_1) = [1, 0, 0]. P(a|pi_0) = [0, 0, 1]:
    // Q_leg = [-inf, -inf, 1 + 0.5 ln 1] = [-inf, -inf, 1]: legible 2, greedy 1.
    let q_r = t3(&[0.0, 5.0, 1.0, 0.0, 0.0, 0.0], 1, 2, 3);
    let q_h = t3(&[0.0, 0.0, 1.0, 1.0, 0.0, 0.0], 1, 2, 3);
    let h = head(ObserverModel::Greedy, 0.5);
    for ops in [false, true] {
        let inp = LegibilityInputs::new(&q_r, &[0]).observer_q(&q_h);
        let out = if ops { h.compute_ops(&inp) } else { h.compute(&inp) }.unwrap();
        assert_eq!(vals(&out.q_leg), [f32::NEG_INFINITY, f32::NEG_INFINITY, 1.0]);
        assert_eq!((out.legible_action[0], out.greedy_action[0]), (2, 1));
        // a_1 is impossible under both policies: its posterior column is the prior.
        assert_eq!(vals(&out.posterior), [0.0, 0.5, 1.0, 1.0, 0.5, 0.0]);
    }

    // A zero prior on pi_R: every Q_leg is -inf, so the legible action is the greedy one.
    let q = t3(&[1.0, 0.0, 0.0, 2.0], 1, 2, 2);
    let prior = Tensor::new(&[[0.0f32, 1.0]], &Device::Cpu).unwrap();
    for ops in [false, true] {
        let inp = LegibilityInputs::new(&q, &[0]).prior(Prior::Probs(&prior));
        let h = head(BOLTZ1, 1.0);
        let out = if ops { h.compute_ops(&inp) } else { h.compute(&inp) }.unwrap();
        assert!(vals(&out.q_leg).iter().all(|&x| x == f32::NEG_INFINITY));
        assert_eq!(out.legible_action, out.greedy_action);
        assert_eq!(out.greedy_action, [0]);
    }
}

/// Q gaps of 1e4 at tau = 0.01: log P(a|pi,s) = -1e6 for the non-maximal actions; nothing
/// may be NaN or -inf (every probability is positive, if tiny).
#[test]
fn huge_gaps_stay_finite() {
    let model = ObserverModel::Boltzmann { tau: 0.01 };
    type Gap<'a> = (&'a [f32], usize, usize, usize, Vec<usize>);
    let cases: [Gap; 3] = [
        // Policies disagree: P(pi_0|a_1) = e^-1e6 / (e^-1e6 + 1), log = -1e6.
        (&[1e4, 0.0, 0.0, 1e4], 1, 2, 2, vec![0]),
        // Both prefer a_0: a_1's column is all-underflow in linear space.
        (&[1e4, 0.0, 1e4, 0.0], 1, 2, 2, vec![0]),
        // Mixed: a third policy keeps the total normal while pi_R's joint underflows.
        (
            &[1e4, 0.0, -1e4, 0.0, 1e4, 0.0, 2e4, 0.0, 0.0, 1.0, 3.0, -1e4],
            2,
            2,
            3,
            vec![1, 0],
        ),
    ];
    for (q, b, c, a, pursued) in cases {
        let qt = t3(q, b, c, a);
        for ops in [false, true] {
            let h = head(model, 1.0);
            let inp = LegibilityInputs::new(&qt, &pursued);
            let out = if ops { h.compute_ops(&inp) } else { h.compute(&inp) }.unwrap();
            for t in [&out.action_probs, &out.posterior, &out.q_leg] {
                assert!(vals(t).iter().all(|x| x.is_finite()), "{:?}: {:?}", q, vals(t));
            }
            let qf: Vec<f64> = q.iter().map(|&x| x as f64).collect();
            let rf = reference(&qf, &qf, (b, c, a), &pursued, None, model, 1.0);
            assert_all_close(&vals(&out.q_leg), &rf.q_leg, 1e-6, "q_leg");
            assert_all_close(&vals(&out.posterior), &rf.posterior, 1e-6, "posterior");
        }
    }
    // Gaps beyond f64 range (6e38 / 1e-300): log-probabilities clamp at -f64::MAX and
    // Q_leg at -f32::MAX; still nothing NaN or -inf.
    let q = t3(&[3e38, -3e38, -3e38, 3e38], 1, 2, 2);
    for ops in [false, true] {
        let h = head(ObserverModel::Boltzmann { tau: 1e-300 }, 2.0);
        let inp = LegibilityInputs::new(&q, &[0]);
        let out = if ops { h.compute_ops(&inp) } else { h.compute(&inp) }.unwrap();
        assert_eq!(vals(&out.q_leg), [3e38, -f32::MAX], "ops: {ops}");
        assert!(vals(&out.posterior).iter().all(|x| x.is_finite()));
    }
    // The first case by hand: Q_leg = [1e4 + ln(1 / (1 + e^-1e6)), 0 + ln(e^-1e6 / (1 + e^-1e6))]
    //                                = [1e4, -1e6]; the second: a_1's posterior is [1/2, 1/2].
    let q = t3(&[1e4, 0.0, 0.0, 1e4], 1, 2, 2);
    let out = head(model, 1.0)
        .compute(&LegibilityInputs::new(&q, &[0]))
        .unwrap();
    assert_eq!(vals(&out.q_leg), [1e4, -1e6]);
    let q = t3(&[1e4, 0.0, 1e4, 0.0], 1, 2, 2);
    let out = head(model, 1.0)
        .compute(&LegibilityInputs::new(&q, &[0]))
        .unwrap();
    assert_eq!(vals(&out.posterior), [0.5, 0.5, 0.5, 0.5]);
    assert!((vals(&out.q_leg)[1] - 0.5f32.ln()).abs() < 1e-6);
}

#[test]
fn pursued_tensor_non_contiguous_and_empty_inputs() {
    let q = t3(&[1.0, 0.9, 2.0, 0.0, 0.0, 1.0, 1.0, 0.0], 2, 2, 2);
    let h = head(BOLTZ1, 1.0);
    let base = h.compute(&LegibilityInputs::new(&q, &[0, 1])).unwrap();
    for p in [
        Tensor::new(&[0u32, 1], &Device::Cpu).unwrap(),
        Tensor::new(&[0i64, 1], &Device::Cpu).unwrap(),
    ] {
        let out = h.compute(&LegibilityInputs::new(&q, &p)).unwrap();
        assert_eq!(vals(&out.q_leg), vals(&base.q_leg));
    }
    // A transposed (non-contiguous) Q takes the candle-ops path and agrees.
    let qt = q
        .transpose(1, 2)
        .unwrap()
        .contiguous()
        .unwrap()
        .transpose(1, 2)
        .unwrap();
    assert!(!qt.is_contiguous());
    let out = h.compute(&LegibilityInputs::new(&qt, &[0, 1])).unwrap();
    assert_all_close(
        &vals(&out.q_leg),
        &vals(&base.q_leg).iter().map(|&x| x as f64).collect::<Vec<_>>(),
        1e-6,
        "q_leg",
    );
    // An f64 Q also goes through the ops path.
    let q64 = q.to_dtype(DType::F64).unwrap();
    let out = h.compute(&LegibilityInputs::new(&q64, &[0, 1])).unwrap();
    assert_eq!(out.legible_action, base.legible_action);
    // B = 0.
    let empty = Tensor::zeros((0, 3, 2), DType::F32, &Device::Cpu).unwrap();
    for ops in [false, true] {
        let inp = LegibilityInputs::new(&empty, &[]);
        let out = if ops { h.compute_ops(&inp) } else { h.compute(&inp) }.unwrap();
        assert_eq!(out.q_leg.dims(), [0, 2]);
        assert_eq!(out.posterior.dims(), [0, 3, 2]);
        assert!(out.legible_action.is_empty());
    }
}

#[test]
fn sampling_follows_the_softmax() {
    // Q_leg from the first hand-worked case: [0.6867383, -1.3132617]; at tau = 1,
    // P(a_0) = s(2) = 0.8807971.
    let q = t3(&[1.0, 0.0, 0.0, 1.0], 1, 2, 2);
    let out = head(BOLTZ1, 1.0)
        .compute(&LegibilityInputs::new(&q, &[0]))
        .unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let n = 4000;
    let zeros = (0..n)
        .filter(|_| out.sample_actions(1.0, &mut rng).unwrap()[0] == 0)
        .count();
    let p = zeros as f64 / n as f64;
    // 4 standard deviations: sqrt(0.88 * 0.12 / 4000) = 0.0051.
    assert!((p - 0.880_797).abs() < 0.021, "sampled P(a_0) = {p}");
    // A cold temperature is the argmax.
    assert!((0..50).all(|_| out.sample_actions(1e-6, &mut rng).unwrap()[0] == 0));
}

// ---------------------------------------------------- sequential observer

/// C = 2, A = 2, Boltzmann tau = 1, Q_H = [[1, 0], [0, 1]] in every state; the observer
/// sees a_0 twice. Each a_0 multiplies the odds pi_0 : pi_1 by s(1)/s(-1) = e, i.e. adds 1
/// to the log-odds.
///   lambda = 1:   log-odds 0 -> 1 -> 2:              P_2(pi_0) = s(2)   = 0.8807971
///   lambda = 0.5: log-odds 0 -> 1 -> 0.5 * 1 + 1:    P_2(pi_0) = s(1.5) = 0.8175745
///   lambda = 0:   log-odds 0 -> 1 -> 0 + 1:          P_2(pi_0) = s(1)   = 0.7310586
/// Then, against P_2 (lambda = 1) as prior, a_1 has log-odds 2 + ln(s(-1)/s(1)) = 2 - 1 = 1:
///   P(pi_0 | a_1) = s(1) = 0.7310586; P(pi_0 | a_0) = s(3) = 0.9525741.
#[test]
fn sequential_belief_update_hand_worked() {
    let q = [1.0f32, 0.0, 0.0, 1.0];
    let h = head(BOLTZ1, 1.0);
    for (lambda, want) in [(1.0, 0.880_797_1), (0.5, 0.817_574_5), (0.0, 0.731_058_6)] {
        let obs = SequentialObserver::new(h, lambda).unwrap();
        let mut b = Belief::uniform(2);
        obs.observe(&mut b, &q, 2, 0).unwrap();
        assert!((b.probs()[0] - 0.731_058_6).abs() < 1e-6);
        obs.observe(&mut b, &q, 2, 0).unwrap();
        let p = b.probs();
        assert!((p[0] - want).abs() < 1e-6, "lambda {lambda}: {p:?}");
        assert!((p[0] + p[1] - 1.0).abs() < 1e-12);
    }
    let obs = SequentialObserver::new(h, 1.0).unwrap();
    let mut beliefs = vec![Belief::uniform(2)];
    let qt = t3(&q, 1, 2, 2);
    obs.observe_batch(&mut beliefs, &qt, &[0]).unwrap();
    obs.observe_batch(&mut beliefs, &qt, &[0]).unwrap();
    for ops in [false, true] {
        let inp = LegibilityInputs::new(&qt, &[0]).prior(Prior::Beliefs(&beliefs));
        let out = if ops { h.compute_ops(&inp) } else { h.compute(&inp) }.unwrap();
        let post = vals(&out.posterior);
        assert!(
            (post[0] - 0.952_574_1).abs() < 1e-6 && (post[1] - 0.731_058_6).abs() < 1e-6,
            "{post:?}"
        );
    }
    let out = obs.legibility(&qt, None, &[0], &beliefs).unwrap();
    assert!((vals(&out.posterior)[1] - 0.731_058_6).abs() < 1e-6);
}

// Extreme logits: the argmax's log-probability is -ln_1p(sum of
// exp(-gap / tau)), below f64's epsilon for gaps over 37 tau, and must keep
// its digits (it rounded to 0 when the sum 1 + s was taken first).
proptest! {
    #[test]
    fn tiny_log_probabilities_keep_their_digits(
        gaps in prop::collection::vec(40.0f32..800.0, 1..6),
        tau in 0.5f64..1.0,
        top in 0.0f32..100.0,
    ) {
        let q: Vec<f32> = std::iter::once(top).chain(gaps.iter().map(|g| top - g)).collect();
        let model = ObserverModel::Boltzmann { tau };
        let mut out = vec![0.0; q.len()];
        model.log_probs_into(&q, &mut out);
        let s: f64 = q[1..].iter().map(|&x| ((x as f64 - top as f64) / tau).exp()).sum();
        let l = s.ln_1p();
        for (k, &x) in q.iter().enumerate() {
            let want = (x as f64 - top as f64) / tau - l;
            prop_assert!(
                (out[k] - want).abs() <= 1e-12 * want.abs(),
                "log P(a_{k}) = {}, want {want} (q {q:?}, tau {tau})", out[k]
            );
        }
        prop_assert!(s == 0.0 || out[0] < 0.0, "the argmax's log-probability rounded to 0: {out:?}");
    }
}

/// A belief within 1e-22 of certainty keeps its log: pi_0 takes a_0 with
/// probability 1 / (1 + e^-50), pi_1 with e^-50 / (1 + e^-50); seeing a_0
/// leaves log P(pi_0) = -ln_1p(e^-50) = -1.9e-22 (it was 0).
#[test]
fn sequential_belief_keeps_a_tiny_log_doubt() {
    let obs = SequentialObserver::new(head(BOLTZ1, 1.0), 1.0).unwrap();
    let mut b = Belief::uniform(2);
    obs.observe(&mut b, &[50.0, 0.0, 0.0, 50.0], 2, 0).unwrap();
    let want = -(-50f64).exp().ln_1p();
    assert!((b.log_p[0] - want).abs() <= 1e-12 * want.abs(), "{:?}", b.log_p);
    assert!((b.log_p[1] - (-50.0 + want)).abs() < 1e-12, "{:?}", b.log_p);
}

/// Greedy observer: pi_0 prefers a_0, pi_1 prefers a_1. Seeing a_1 rules pi_0 out
/// (belief [0, 1]) for good when lambda > 0; seeing a_0 next is impossible under the only
/// remaining policy, so the belief stays the (tempered) prior. A belief with a zero
/// survives a JSON round trip.
#[test]
fn sequential_greedy_zeros_and_serde() {
    let q = [1.0f32, 0.0, 0.0, 1.0];
    let obs = SequentialObserver::new(head(ObserverModel::Greedy, 1.0), 0.9).unwrap();
    let mut b = Belief::uniform(2);
    obs.observe(&mut b, &q, 2, 1).unwrap();
    assert_eq!(b.probs(), [0.0, 1.0]);
    obs.observe(&mut b, &q, 2, 0).unwrap();
    assert_eq!(b.probs(), [0.0, 1.0]);
    let json = serde_json::to_string(&b).unwrap();
    assert_eq!(json, r#"{"log_p":[null,0.0]}"#);
    let back: Belief = serde_json::from_str(&json).unwrap();
    assert_eq!(back, b);
    // As a prior, pi_0 has zero mass: pursuing it gives -inf everywhere, so greedy.
    let qt = t3(&q, 1, 2, 2);
    let out = obs.legibility(&qt, None, &[0], std::slice::from_ref(&b)).unwrap();
    assert!(vals(&out.q_leg).iter().all(|&x| x == f32::NEG_INFINITY));
    assert_eq!(out.legible_action, [0]);
    // lambda = 0 forgets even the zero.
    let obs0 = SequentialObserver::new(head(ObserverModel::Greedy, 1.0), 0.0).unwrap();
    obs0.observe(&mut b, &q, 2, 0).unwrap();
    assert_eq!(b.probs(), [1.0, 0.0]);
}

// ----------------------------------------------------------------- metrics

#[test]
fn legibility_metrics() {
    let mut l0 = LegibilityAccumulator::new();
    l0.record_all(&[0.2, 0.4]).unwrap(); // L = 0.3
    assert!((l0.end_episode().unwrap() - 0.3).abs() < 1e-12);
    l0.record(0.3).unwrap(); // L = 0.3
    l0.end_episode();
    assert_eq!(l0.end_episode(), None); // empty episodes are dropped
    let mut la = LegibilityAccumulator::new();
    la.record_all(&[0.5, 0.4, 0.6]).unwrap(); // L = 0.5
    la.end_episode();
    assert!((l0.legibility().unwrap() - 0.3).abs() < 1e-12);
    assert_eq!(l0.episodes(), 2);
    assert!((la.gain_over(&l0).unwrap() - 0.5 / 0.3).abs() < 1e-12);
    assert!((legibility_gain(0.48, 0.30).unwrap() - 1.6).abs() < 1e-12);

    // From a head's output: P(pi_R | s, a) of the taken actions.
    let q = t3(&[1.0, 0.0, 0.0, 1.0], 1, 2, 2);
    let out = head(BOLTZ1, 1.0)
        .compute(&LegibilityInputs::new(&q, &[0]))
        .unwrap();
    let p = out.pursued_posterior(&[1]).unwrap();
    assert!((p[0] - 0.268_941_4).abs() < 1e-6);
    // The most legible action is action 0: 0.731 = 1 - 0.269.
    let best = out.most_legible_posterior().unwrap();
    assert!((best[0] - 0.731_058_6).abs() < 1e-6, "{best:?}");

    assert_eq!(arg_of(la.record(1.5)), "p");
    assert_eq!(arg_of(la.record(f64::NAN)), "p");
    assert_eq!(arg_of(la.record_all(&[0.5, -1.0])), "p");
    assert_eq!(la.steps(), 0);
    assert_eq!(arg_of(legibility_gain(0.5, 0.0)), "l_0");
    assert_eq!(arg_of(LegibilityAccumulator::new().gain_over(&l0)), "l_alpha");
    assert_eq!(arg_of(out.pursued_posterior(&[2])), "actions");
    assert_eq!(arg_of(out.pursued_posterior(&[0, 0])), "actions");
}

// ------------------------------------------------------------------ config

#[test]
fn observer_model_config() {
    let m: ObserverModel = serde_json::from_str(r#"{"kind": "boltzmann", "tau": 0.1}"#).unwrap();
    assert_eq!(m, ObserverModel::Boltzmann { tau: 0.1 });
    let m: ObserverModel = serde_json::from_str(r#"{"kind": "epsilon_greedy", "eps": 0.05}"#).unwrap();
    assert_eq!(m, ObserverModel::EpsilonGreedy { eps: 0.05 });
    let m: ObserverModel = serde_json::from_str(r#"{"kind": "greedy"}"#).unwrap();
    assert_eq!(m, ObserverModel::Greedy);
    assert!(serde_json::from_str::<ObserverModel>(r#"{"kind": "boltzmann", "temp": 0.1}"#).is_err());
    assert!(serde_json::from_str::<ObserverModel>(r#"{"kind": "softmax"}"#).is_err());
    let h: LegibilityHead =
        serde_json::from_str(r#"{"observer": {"kind": "greedy"}, "alpha": 2.0}"#).unwrap();
    assert_eq!((h.observer(), h.alpha()), (ObserverModel::Greedy, 2.0));
    let bad = serde_json::from_str::<LegibilityHead>(
        r#"{"observer": {"kind": "boltzmann", "tau": 0}, "alpha": 1}"#,
    );
    assert!(bad.unwrap_err().to_string().contains("tau"));
}

// ------------------------------------------------------------------ errors

#[test]
fn bad_inputs_are_typed_errors() {
    use ObserverModel::*;
    assert_eq!(arg_of(LegibilityHead::new(BOLTZ1, -0.1)), "alpha");
    assert_eq!(arg_of(LegibilityHead::new(BOLTZ1, f64::NAN)), "alpha");
    assert_eq!(arg_of(LegibilityHead::new(BOLTZ1, f64::INFINITY)), "alpha");
    assert_eq!(arg_of(LegibilityHead::new(Boltzmann { tau: 0.0 }, 1.0)), "tau");
    assert_eq!(arg_of(LegibilityHead::new(Boltzmann { tau: -1.0 }, 1.0)), "tau");
    assert_eq!(
        arg_of(LegibilityHead::new(Boltzmann { tau: f64::NAN }, 1.0)),
        "tau"
    );
    // Subnormal: 1 / tau would be inf.
    assert_eq!(arg_of(LegibilityHead::new(Boltzmann { tau: 1e-310 }, 1.0)), "tau");
    assert_eq!(
        arg_of(LegibilityHead::new(EpsilonGreedy { eps: -0.01 }, 1.0)),
        "eps"
    );
    assert_eq!(
        arg_of(LegibilityHead::new(EpsilonGreedy { eps: 1.01 }, 1.0)),
        "eps"
    );
    assert_eq!(
        arg_of(LegibilityHead::new(EpsilonGreedy { eps: f64::NAN }, 1.0)),
        "eps"
    );
    assert_eq!(arg_of(SequentialObserver::new(head(BOLTZ1, 1.0), 1.5)), "lambda");
    assert_eq!(
        arg_of(SequentialObserver::new(head(BOLTZ1, 1.0), f64::NAN)),
        "lambda"
    );

    let h = head(BOLTZ1, 1.0);
    let good = t3(&[1.0, 0.0, 0.0, 1.0], 1, 2, 2);
    let nan = t3(&[1.0, f32::NAN, 0.0, 1.0], 1, 2, 2);
    let inf = t3(&[1.0, 0.0, f32::INFINITY, 1.0], 1, 2, 2);
    let ninf = t3(&[1.0, 0.0, f32::NEG_INFINITY, 1.0], 1, 2, 2);
    let wide = t3(&[0.0; 6], 1, 2, 3);
    let flat = Tensor::new(&[1.0f32, 0.0], &Device::Cpu).unwrap();
    let ints = Tensor::new(&[[[1u32, 0], [0, 1]]], &Device::Cpu).unwrap();
    let prior = |v: &[f32], r: usize, c: usize| Tensor::from_vec(v.to_vec(), (r, c), &Device::Cpu).unwrap();
    let (neg, off, shape, nanp) = (
        prior(&[1.5, -0.5], 1, 2),
        prior(&[0.5, 0.4], 1, 2),
        prior(&[0.5, 0.5], 2, 1),
        prior(&[f32::NAN, 1.0], 1, 2),
    );
    let big_pi = Tensor::new(&[2u32], &Device::Cpu).unwrap();
    let neg_pi = Tensor::new(&[-1i64], &Device::Cpu).unwrap();
    let float_pi = Tensor::new(&[0.0f32], &Device::Cpu).unwrap();
    let bad_belief = [Belief {
        log_p: vec![0.0, 0.0],
    }];
    let short_belief = [Belief::uniform(3)];
    let two_beliefs = [Belief::uniform(2), Belief::uniform(2)];
    let cases: Vec<(LegibilityInputs, &str)> = vec![
        (LegibilityInputs::new(&nan, &[0]), "q_r"),
        (LegibilityInputs::new(&inf, &[0]), "q_r"),
        (LegibilityInputs::new(&ninf, &[0]), "q_r"),
        (LegibilityInputs::new(&good, &[0]).observer_q(&nan), "q_h"),
        (LegibilityInputs::new(&good, &[0]).observer_q(&inf), "q_h"),
        (LegibilityInputs::new(&good, &[0]).observer_q(&wide), "q_h"),
        (LegibilityInputs::new(&flat, &[0]), "q_r"),
        (LegibilityInputs::new(&ints, &[0]), "q_r"),
        (LegibilityInputs::new(&good, &[2]), "pi_r"),
        (LegibilityInputs::new(&good, &[0, 1]), "pi_r"),
        (LegibilityInputs::new(&good, &big_pi), "pi_r"),
        (LegibilityInputs::new(&good, &neg_pi), "pi_r"),
        (LegibilityInputs::new(&good, &float_pi), "pi_r"),
        (
            LegibilityInputs::new(&good, &[0]).prior(Prior::Probs(&neg)),
            "prior",
        ),
        (
            LegibilityInputs::new(&good, &[0]).prior(Prior::Probs(&off)),
            "prior",
        ),
        (
            LegibilityInputs::new(&good, &[0]).prior(Prior::Probs(&shape)),
            "prior",
        ),
        (
            LegibilityInputs::new(&good, &[0]).prior(Prior::Probs(&nanp)),
            "prior",
        ),
        (
            LegibilityInputs::new(&good, &[0]).prior(Prior::Beliefs(&bad_belief)),
            "belief",
        ),
        (
            LegibilityInputs::new(&good, &[0]).prior(Prior::Beliefs(&short_belief)),
            "belief",
        ),
        (
            LegibilityInputs::new(&good, &[0]).prior(Prior::Beliefs(&two_beliefs)),
            "belief",
        ),
    ];
    for (inp, want) in &cases {
        assert_eq!(arg_of(h.compute(inp)), *want, "compute: {inp:?}");
        assert_eq!(arg_of(h.compute_ops(inp)), *want, "compute_ops: {inp:?}");
    }
    // A prior off by less than the tolerance is accepted.
    let near = prior(&[0.5, 0.49995], 1, 2);
    assert!(h
        .compute(&LegibilityInputs::new(&good, &[0]).prior(Prior::Probs(&near)))
        .is_ok());

    // Sampling temperature.
    let out = h.compute(&LegibilityInputs::new(&good, &[0])).unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    assert_eq!(arg_of(out.sample_actions(0.0, &mut rng)), "tau");
    assert_eq!(arg_of(out.sample_actions(f64::NAN, &mut rng)), "tau");

    // Sequential updates.
    let obs = SequentialObserver::new(h, 1.0).unwrap();
    let mut b = Belief::uniform(2);
    assert_eq!(arg_of(obs.observe(&mut b, &[1.0, 0.0, 0.0], 2, 0)), "q_h");
    assert_eq!(
        arg_of(obs.observe(&mut b, &[1.0, f32::NAN, 0.0, 0.0], 2, 0)),
        "q_h"
    );
    assert_eq!(arg_of(obs.observe(&mut b, &[1.0, 0.0, 0.0, 1.0], 2, 2)), "action");
    let mut bad = Belief {
        log_p: vec![0.0, 0.0],
    };
    assert_eq!(
        arg_of(obs.observe(&mut bad, &[1.0, 0.0, 0.0, 1.0], 2, 0)),
        "belief"
    );
    let mut bs = vec![Belief::uniform(2)];
    assert_eq!(arg_of(obs.observe_batch(&mut bs, &good, &[5])), "actions");
    assert_eq!(arg_of(obs.observe_batch(&mut bs, &good, &[0, 0])), "actions");
    let mut two = vec![Belief::uniform(2); 2];
    assert_eq!(arg_of(obs.observe_batch(&mut two, &good, &[0])), "belief");
    assert_eq!(arg_of(obs.observe_batch(&mut bs, &nan, &[0])), "q_h");
    assert_eq!(bs[0], Belief::uniform(2));
    assert_eq!(b, Belief::uniform(2));
    assert_eq!(arg_of(Belief::from_probs(&[0.7, 0.7])), "belief");
    assert_eq!(arg_of(Belief::from_probs(&[-0.1, 1.1])), "belief");
}
