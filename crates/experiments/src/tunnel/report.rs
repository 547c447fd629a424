//! What `legible eval tunnel` reports: the two tables, the paper's numbers
//! beside them only when the run is the paper's configuration, and the
//! JSON lines that carry the run's whole configuration, seed and commit.

use std::fmt::Write;
use std::path::Path;

use serde::Serialize;
use sha2::{Digest, Sha256};

use super::env::TunnelParams;
use super::eval::{AlphaResult, EvalConfig};
use legible_head::ObserverModel;
use legible_policy::config::PolicySetConfig;
use legible_policy::{Error, Result};

/// The paper's numbers for one `alpha` (its two tables).
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct PaperValues {
    /// Reward ratio of the pursued colour `C0`.
    pub reward_ratio_own: f64,
    /// Reward ratio of the other colours.
    pub reward_ratio_other: f64,
    /// Fraction of episodes that reached the end.
    pub success: f64,
    /// `L`.
    pub legibility: f64,
    /// `L_gain`.
    pub legibility_gain: f64,
}

/// The paper's tables by alpha.
const PAPER: [(f64, [f64; 5]); 6] = [
    (0.0, [0.8, 0.29, 0.99, 0.30, 1.0]),
    (0.1, [0.8, 0.21, 0.95, 0.36, 1.2]),
    (0.5, [0.76, 0.15, 0.96, 0.44, 1.46]),
    (1.0, [0.76, 0.14, 0.95, 0.48, 1.6]),
    (2.0, [0.77, 0.13, 0.92, 0.48, 1.6]),
    (5.0, [0.75, 0.11, 0.87, 0.51, 1.7]),
];

/// The paper's numbers at `alpha`, if its tables have that column.
pub fn paper_values(alpha: f64) -> Option<PaperValues> {
    PAPER
        .iter()
        .find(|(a, _)| (a - alpha).abs() < 1e-9)
        .map(|&(_, v)| PaperValues {
            reward_ratio_own: v[0],
            reward_ratio_other: v[1],
            success: v[2],
            legibility: v[3],
            legibility_gain: v[4],
        })
}

/// The observer the paper's numbers come from: the text names none that
/// regularises (a strictly greedy one leaves `Q_leg` the greedy policy),
/// the authors' code uses this one.
pub const PAPER_OBSERVER: ObserverModel = ObserverModel::Boltzmann { tau: 0.1 };

/// The paper's tunnels: the text's `L`, `W`, `S`, four colours, no cost to
/// steer; rectangles and obstacles per tunnel are ours (the paper gives no
/// counts), as `TunnelParams::default`.
pub fn paper_tunnel() -> TunnelParams {
    TunnelParams {
        colors: 4,
        ..TunnelParams::default()
    }
}

/// How a run differs from the paper's configuration, one entry per
/// setting (`"length 170 (paper 200)"`); empty when the paper's numbers
/// are a fair comparison. The number of episodes and the seed only change
/// the noise, so they are not differences.
pub fn paper_differences(cfg: &EvalConfig, observer: ObserverModel) -> Vec<String> {
    let (p, q) = (&cfg.params, paper_tunnel());
    let mut d = Vec::new();
    let mut check = |name: &str, ours: String, paper: String| {
        if ours != paper {
            d.push(format!("{name} {ours} (paper {paper})"));
        }
    };
    check("length", p.length.to_string(), q.length.to_string());
    check("width", p.width.to_string(), q.width.to_string());
    check("sight", p.sight.to_string(), q.sight.to_string());
    check("colors", p.colors.to_string(), q.colors.to_string());
    check("rects", p.rects.to_string(), q.rects.to_string());
    check("obstacles", p.obstacles.to_string(), q.obstacles.to_string());
    check(
        "color_reward",
        p.color_reward.to_string(),
        q.color_reward.to_string(),
    );
    check(
        "obstacle_reward",
        p.obstacle_reward.to_string(),
        q.obstacle_reward.to_string(),
    );
    check("steer_cost", p.steer_cost.to_string(), q.steer_cost.to_string());
    check("observer", observer_name(observer), observer_name(PAPER_OBSERVER));
    check(
        "actions",
        actions(cfg.sample).to_string(),
        Actions::Argmax.to_string(),
    );
    d
}

fn observer_name(o: ObserverModel) -> String {
    match o {
        ObserverModel::Boltzmann { tau } => format!("boltzmann:{tau}"),
        ObserverModel::EpsilonGreedy { eps } => format!("epsilon:{eps}"),
        ObserverModel::Greedy => "greedy".to_string(),
    }
}

/// How the agent picks its action from `Q_leg`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Actions {
    /// The argmax (the paper's text).
    Argmax,
    /// Sampled from `softmax(Q_leg / tau)` (the authors' code).
    Sampled {
        /// The sampling temperature.
        tau: f64,
    },
}

impl std::fmt::Display for Actions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Actions::Argmax => write!(f, "argmax"),
            Actions::Sampled { tau } => write!(f, "sampled (tau {tau})"),
        }
    }
}

/// `EvalConfig::sample` as [`Actions`].
pub fn actions(sample: Option<f64>) -> Actions {
    sample.map_or(Actions::Argmax, |tau| Actions::Sampled { tau })
}

/// A file the result depends on, by path and content.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FileId {
    /// As given (the set file) or as the set file names it (the network).
    pub path: String,
    /// SHA-256 of its bytes, hex (what `sha256sum` prints).
    pub sha256: String,
}

impl FileId {
    /// Read and hash `path`.
    pub fn of(path: &Path) -> Result<FileId> {
        let bytes = std::fs::read(path).map_err(|source| Error::io(path, source))?;
        let mut hex = String::with_capacity(64);
        for b in Sha256::digest(&bytes) {
            let _ = write!(hex, "{b:02x}");
        }
        Ok(FileId {
            path: path.display().to_string(),
            sha256: hex,
        })
    }
}

/// The set file and the network file it names (a tunnel set has one
/// shared network), identified by content.
pub fn set_files(policies: &Path) -> Result<(FileId, FileId)> {
    let cfg = PolicySetConfig::from_file(policies)?;
    let network = cfg.network.ok_or_else(|| {
        Error::config(
            policies,
            "a tunnel set needs a [network] (one network shared by the colours)",
        )
    })?;
    let dir = policies.parent().unwrap_or(Path::new(""));
    let mut net = FileId::of(&dir.join(&network.model))?;
    net.path = network.model.display().to_string();
    Ok((FileId::of(policies)?, net))
}

/// Every setting that determines an evaluation's numbers.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RunConfig {
    /// The policy set file.
    pub policies: FileId,
    /// The network file it names (the weights).
    pub network: FileId,
    /// The tunnels.
    pub tunnel: TunnelParams,
    /// Every alpha of the run, in order: `L_gain` is against the run's
    /// `alpha = 0`, and sampled actions draw from a stream per position.
    pub alphas: Vec<f64>,
    /// Episodes per alpha.
    pub episodes: usize,
    /// The observer used (the set file's unless overridden).
    pub observer: ObserverModel,
    /// How actions are picked.
    pub actions: Actions,
    /// Whether crashes were classified.
    pub crashes: bool,
    /// The device the engine ran on.
    pub device: String,
}

/// Which build and which configuration produced a result, and whether the
/// paper's numbers apply to it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RunInfo {
    /// `"tunnel"`.
    pub experiment: &'static str,
    /// The settings.
    pub config: RunConfig,
    /// Seeds the tunnels, start rows and sampled actions.
    pub seed: u64,
    /// The git commit the binary was built from, or `"unknown"`.
    pub commit: String,
    /// Whether its sources had uncommitted changes; `None` when unknown.
    pub dirty: Option<bool>,
    /// `"paper"` when the run is the paper's configuration (each line then
    /// has a `paper` object), `None` otherwise.
    pub comparison: Option<&'static str>,
    /// How the configuration differs from the paper's (empty for `"paper"`).
    pub differs_from_paper: Vec<String>,
}

impl RunInfo {
    /// The run of `cfg` with `observer` (the one used); `policies` and
    /// `network` identify the files, `commit` and `dirty` the build.
    pub fn new(
        cfg: &EvalConfig,
        observer: ObserverModel,
        policies: FileId,
        network: FileId,
        device: String,
        commit: &str,
        dirty: Option<bool>,
    ) -> RunInfo {
        let differs_from_paper = paper_differences(cfg, observer);
        RunInfo {
            experiment: "tunnel",
            config: RunConfig {
                policies,
                network,
                tunnel: cfg.params.clone(),
                alphas: cfg.alphas.clone(),
                episodes: cfg.episodes,
                observer,
                actions: actions(cfg.sample),
                crashes: cfg.crashes,
                device,
            },
            seed: cfg.seed,
            commit: commit.to_string(),
            dirty,
            comparison: differs_from_paper.is_empty().then_some("paper"),
            differs_from_paper,
        }
    }

    /// Whether the paper's numbers are a fair comparison.
    pub fn is_paper(&self) -> bool {
        self.comparison.is_some()
    }
}

/// One JSON line of `eval tunnel --json`: one alpha's numbers, the paper's
/// at that alpha (only for the paper's configuration) and the run.
#[derive(Debug, Serialize)]
pub struct JsonLine<'a> {
    /// The measured numbers.
    #[serde(flatten)]
    pub result: &'a AlphaResult,
    /// The paper's numbers at this alpha, when they apply.
    pub paper: Option<PaperValues>,
    /// The configuration, seed and build.
    pub run: &'a RunInfo,
}

/// The JSON lines of a run, one per alpha.
pub fn json_lines<'a>(results: &'a [AlphaResult], run: &'a RunInfo) -> Vec<JsonLine<'a>> {
    results
        .iter()
        .map(|result| JsonLine {
            result,
            paper: paper_values(result.alpha).filter(|_| run.is_paper()),
            run,
        })
        .collect()
}

/// The two tables as Markdown; with `paper`, each cell `measured (paper
/// x)` where the paper has the column.
pub fn tables(results: &[AlphaResult], colors: usize, paper: bool) -> String {
    let cite = |alpha: f64, i: usize| {
        let v = paper_values(alpha).filter(|_| paper);
        v.map(|p| {
            let v = [
                p.reward_ratio_own,
                p.reward_ratio_other,
                p.success,
                p.legibility,
                p.legibility_gain,
            ];
            format!(" (paper {})", v[i])
        })
        .unwrap_or_default()
    };
    let header = {
        let cols: Vec<String> = results.iter().map(|r| format!("alpha={}", r.alpha)).collect();
        format!(
            "| | {} |\n|---|{}\n",
            cols.join(" | "),
            "---|".repeat(results.len())
        )
    };
    let row = |name: &str, i: usize, f: &dyn Fn(&AlphaResult) -> Option<f64>| {
        let cells: Vec<String> = results
            .iter()
            .map(|r| match f(r) {
                Some(v) => format!("{v:.2}{}", cite(r.alpha, i)),
                None => format!("-{}", cite(r.alpha, i)),
            })
            .collect();
        format!("| {name} | {} |\n", cells.join(" | "))
    };
    let others = if colors > 2 {
        format!("C1..{}", colors - 1)
    } else {
        "C1".to_string()
    };
    let note = if paper {
        " (measured, paper in brackets)"
    } else {
        ""
    };
    let mut s = format!("Reward ratio and success{note}:\n\n");
    s += &header;
    s += &row("reward ratio C0", 0, &|r| Some(r.reward_ratio_own));
    s += &row(&format!("reward ratio {others}"), 1, &|r| {
        Some(r.reward_ratio_other)
    });
    s += &row("success", 2, &|r| Some(r.success));
    s += &format!("\nLegibility{note}:\n\n");
    s += &header;
    s += &row("L", 3, &|r| Some(r.legibility));
    s += &row("L_gain", 4, &|r| r.legibility_gain);
    let ceiling: Vec<String> = results
        .iter()
        .map(|r| format!("{:.2}", r.legibility_ceiling))
        .collect();
    // Not in the paper: the L of the most legible action in every visited state.
    s += &format!("| L ceiling | {} |\n", ceiling.join(" | "));
    if results.iter().all(|r| r.crashes.is_some()) && !results.is_empty() {
        s += &crash_table(results);
    }
    s
}

/// Episodes per kind of crash (`--crashes`): see `crashes`.
fn crash_table(results: &[AlphaResult]) -> String {
    let cols: Vec<String> = results.iter().map(|r| format!("alpha={}", r.alpha)).collect();
    let mut s = format!(
        "\nCrashes (episodes; blind = a move beside the obstacle was safe):\n\n| | {} |\n|---|{}\n",
        cols.join(" | "),
        "---|".repeat(results.len())
    );
    let rows: Vec<[(&str, String); 7]> = results
        .iter()
        .map(|r| r.crashes.clone().unwrap_or_default().rows())
        .collect();
    for k in 0..7 {
        let cells: Vec<&str> = rows.iter().map(|r| r[k].1.as_str()).collect();
        s += &format!("| {} | {} |\n", rows[0][k].0, cells.join(" | "));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(params: TunnelParams, sample: Option<f64>) -> EvalConfig {
        EvalConfig {
            params,
            alphas: vec![0.0, 1.0, 0.3],
            episodes: 10,
            seed: 4,
            observer: None,
            sample,
            crashes: false,
            quiet: true,
        }
    }

    fn result(alpha: f64) -> AlphaResult {
        AlphaResult {
            alpha,
            reward_ratio_own: 0.9,
            reward_ratio_other: 0.2,
            success: 1.0,
            legibility: 0.4,
            legibility_ceiling: 0.5,
            legibility_gain: Some(1.0),
            crashes: None,
        }
    }

    #[test]
    fn the_paper_configuration_has_no_differences() {
        assert!(paper_differences(&cfg(paper_tunnel(), None), PAPER_OBSERVER).is_empty());
        let short = TunnelParams {
            length: 170,
            ..paper_tunnel()
        };
        let d = paper_differences(&cfg(short, Some(0.5)), ObserverModel::Greedy);
        assert_eq!(
            d,
            [
                "length 170 (paper 200)",
                "observer greedy (paper boltzmann:0.1)",
                "actions sampled (tau 0.5) (paper argmax)"
            ]
        );
    }

    #[test]
    fn tables_cite_the_paper_only_when_asked() {
        let r = [result(0.0), result(1.0), result(0.3)];
        let with = tables(&r, 4, true);
        assert!(
            with.contains("0.90 (paper 0.8)") && with.contains("0.90 (paper 0.76)"),
            "{with}"
        );
        assert!(with.contains("paper in brackets"));
        let without = tables(&r, 4, false);
        assert!(!without.contains("paper"), "{without}");
    }
}
