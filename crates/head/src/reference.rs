//! A plain f64 implementation of the head, written for clarity rather than
//! speed: log space everywhere, libm `exp`/`ln`, no shortcuts. The tests
//! check both production paths against it.

use super::observer::ObserverModel;

/// The head's outputs in f64, flat row-major (`[B, C, A]` and `[B, A]`).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceOutput {
    /// `P^H(a | pi, s)`, `[B, C, A]`.
    pub action_probs: Vec<f64>,
    /// `P^H(pi | s, a)`, `[B, C, A]`; the prior where every policy rules
    /// `a` out.
    pub posterior: Vec<f64>,
    /// `Q_leg(s, a)`, `[B, A]`; `-inf` where `pi_R` rules `a` out.
    pub q_leg: Vec<f64>,
    /// `argmax_a Q_leg` per row, `[B]` (the greedy action if all `-inf`).
    pub legible: Vec<usize>,
    /// `argmax_a Q_R(pi_R, s, a)` per row, `[B]`.
    pub greedy: Vec<usize>,
}

/// `log g(q)`: the observer's log action probabilities for one policy.
pub(crate) fn log_action_probs(model: ObserverModel, q: &[f64]) -> Vec<f64> {
    let max = q.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    match model {
        ObserverModel::Boltzmann { tau } => {
            let z: Vec<f64> = q.iter().map(|&x| ((x - max) / tau).max(f64::MIN)).collect();
            // ln_1p of all but the (first) argmax's share: its own
            // log-probability keeps its digits.
            let top = z.iter().position(|&v| v == 0.0);
            let rest: f64 = z
                .iter()
                .enumerate()
                .filter(|&(k, _)| Some(k) != top)
                .map(|(_, v)| v.exp())
                .sum();
            let lse = rest.ln_1p();
            z.iter().map(|v| v - lse).collect()
        }
        ObserverModel::EpsilonGreedy { .. } | ObserverModel::Greedy => {
            let eps = match model {
                ObserverModel::EpsilonGreedy { eps } => eps,
                _ => 0.0,
            };
            let n = q.len() as f64;
            let k = q.iter().filter(|&&x| x == max).count() as f64;
            q.iter()
                .map(|&x| {
                    let p = if x == max {
                        (1.0 - eps) / k + eps / n
                    } else {
                        eps / n
                    };
                    p.ln()
                })
                .collect()
        }
    }
}

fn logsumexp(x: &[f64]) -> f64 {
    let m = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + x.iter().map(|v| (v - m).exp()).sum::<f64>().ln()
}

/// Lowest index of the maximum, skipping `-inf`.
fn argmax(x: &[f64]) -> Option<usize> {
    let mut best: Option<usize> = None;
    for (i, &v) in x.iter().enumerate() {
        if v > f64::NEG_INFINITY && best.is_none_or(|b| v > x[b]) {
            best = Some(i);
        }
    }
    best
}

/// The whole head. `q_r`, `q_h`: `[B, C, A]`; `pursued`: `[B]`;
/// `log_prior`: `[B, C]` natural-log prior (`None`: uniform). Inputs are
/// assumed valid.
pub fn reference(
    q_r: &[f64],
    q_h: &[f64],
    (b, c, a): (usize, usize, usize),
    pursued: &[usize],
    log_prior: Option<&[f64]>,
    model: ObserverModel,
    alpha: f64,
) -> ReferenceOutput {
    let mut out = ReferenceOutput {
        action_probs: vec![0.0; b * c * a],
        posterior: vec![0.0; b * c * a],
        q_leg: vec![0.0; b * a],
        legible: vec![0; b],
        greedy: vec![0; b],
    };
    for row in 0..b {
        let lp: Vec<Vec<f64>> = (0..c)
            .map(|k| log_action_probs(model, &q_h[(row * c + k) * a..(row * c + k + 1) * a]))
            .collect();
        let lw_raw: Vec<f64> = (0..c)
            .map(|k| log_prior.map_or(-(c as f64).ln(), |l| l[row * c + k]))
            .collect();
        let lse_w = logsumexp(&lw_raw);
        let lw: Vec<f64> = lw_raw.iter().map(|l| l - lse_w).collect();
        let r = pursued[row];
        for (k, lpk) in lp.iter().enumerate() {
            for (j, l) in lpk.iter().enumerate() {
                out.action_probs[(row * c + k) * a + j] = l.exp();
            }
        }
        for j in 0..a {
            let lj: Vec<f64> = (0..c).map(|k| lp[k][j] + lw[k]).collect();
            let lse = logsumexp(&lj);
            for k in 0..c {
                out.posterior[(row * c + k) * a + j] = if lse == f64::NEG_INFINITY {
                    lw[k].exp()
                } else {
                    (lj[k] - lse).exp()
                };
            }
            let q = q_r[(row * c + r) * a + j];
            out.q_leg[row * a + j] = if alpha == 0.0 {
                q
            } else if lj[r] == f64::NEG_INFINITY {
                f64::NEG_INFINITY
            } else {
                q + alpha * (lj[r] - lse)
            };
        }
        let qr = &q_r[(row * c + r) * a..(row * c + r + 1) * a];
        let greedy = argmax(qr).unwrap_or(0);
        out.greedy[row] = greedy;
        out.legible[row] = argmax(&out.q_leg[row * a..(row + 1) * a]).unwrap_or(greedy);
    }
    out
}
