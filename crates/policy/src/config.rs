//! The policy set file (TOML): which policies, where their Q-networks
//! live, how each sees the state, and the observer and legibility settings
//! the legibility head uses. See the README's "Policy sets" section for the
//! format with examples of all four forms.
//!
//! Parsing only checks the file's syntax and types;
//! [`PolicySet::load`](crate::PolicySet::load) checks that the pieces fit
//! together (views against the network's input, action counts, files
//! present) and names the policy and file when not.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::error::{Error, Result};
use legible_head::ObserverModel;
use legible_nets::models::ArchSpec;

/// A whole policy set file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySetConfig {
    /// Shown by the CLI and the server (`/v2/models/{name}`); defaults to
    /// the file's stem.
    pub name: Option<String>,
    /// The state every policy receives, without the batch axis. Needed when
    /// per-policy views change the state's shape or for tabular policies;
    /// otherwise taken from the network's input.
    pub state: Option<StateConfig>,
    /// One network shared by every policy (forms 2 and 3). Without it each
    /// policy names its own `model` or `table` (forms 1 and 4).
    pub network: Option<NetworkConfig>,
    /// The `[[policy]]` entries, in the order of the Q tensor's `C` axis:
    /// at least one, names unique and non-empty ([`Self::parse`] checks).
    #[serde(rename = "policy")]
    pub policies: Vec<PolicyConfig>,
    /// `[observer]`: the observer's action model `g`.
    #[serde(default)]
    pub observer: ObserverConfig,
    /// `[legibility]`: `alpha`, the prior and the forgetting factor.
    #[serde(default)]
    pub legibility: LegibilityConfig,
    /// `[checks]`: `allow_non_finite`, `allow_inexact` (both false by
    /// default: such states are refused).
    #[serde(default)]
    pub checks: crate::StateCheck,
}

/// `[state]`: the state every policy receives, without the batch axis.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateConfig {
    /// Per-row shape, e.g. `[3, 12, 20]` (`[]` for a scalar state index).
    pub shape: Vec<usize>,
    /// "f32" (default) or "i64".
    #[serde(default = "default_dtype")]
    pub dtype: String,
}

fn default_dtype() -> String {
    "f32".to_string()
}

/// A Q-network file: ONNX, or safetensors with an architecture spec.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkConfig {
    /// The network file, `.onnx` or `.safetensors`, relative to the set
    /// file's folder.
    pub model: PathBuf,
    /// Required for safetensors, refused for ONNX (the graph is the spec).
    pub arch: Option<ArchSpec>,
    /// For a multi-head network whose output is flat `[B, H*A]`: the number
    /// of heads `H` (an output `[B, H, A]` needs nothing).
    pub heads: Option<usize>,
}

/// One `[[policy]]` entry: a name and what the form needs (`model`, `view`,
/// `head` or `table`); which combinations are valid is checked at load.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// How callers pick this policy as `pi_R`
    /// ([`PolicySet::policy_index`](crate::PolicySet::policy_index)).
    pub name: String,
    /// Form 1: this policy's own network file (relative to the set file's
    /// folder).
    pub model: Option<PathBuf>,
    /// Architecture of `model` when it is safetensors.
    pub arch: Option<ArchSpec>,
    /// Form 2: how this policy sees the state, for the shared network.
    pub view: Option<ViewConfig>,
    /// Form 3: which head of the shared multi-head network is this policy.
    pub head: Option<usize>,
    /// Form 4: a Q-table `[S, A]` (.npy), indexed by the integer state.
    pub table: Option<PathBuf>,
    /// What `model`'s output is: `"q_values"` or `"logits"` (an ONNX export
    /// of a policy network; its log-softmax is used in place of Q). By
    /// default an ONNX output named `logits` is logits and a checkpoint
    /// says what it is by its architecture.
    pub output: Option<OutputKind>,
    /// SB3's `VecNormalize` statistics of `model` (`vecnormalize.pkl`,
    /// relative to the set file's folder): its observation normalisation is
    /// applied before the network. Without it, a `vecnormalize.pkl` beside
    /// the model file is.
    pub normalize: Option<PathBuf>,
}

/// A `[[policy]]`'s `output`: what its model file's output is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputKind {
    /// Q-values `Q(s, a)`.
    QValues,
    /// A policy's logits: `log_softmax(logits) = log pi(a | s)` is used in
    /// place of Q, and the observer's Boltzmann model gives the policy's
    /// own distribution.
    Logits,
}

impl OutputKind {
    /// The network's [`Outputs`](legible_nets::Outputs) this means.
    pub fn outputs(self) -> legible_nets::Outputs {
        match self {
            OutputKind::QValues => legible_nets::Outputs::QValues,
            OutputKind::Logits => legible_nets::Outputs::LogProbs,
        }
    }
}

/// A per-policy view of the state, applied before the shared network.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewConfig {
    /// Keep these indices of `axis` (counted with the batch axis as 0, so
    /// axis 1 is the channel axis of an `[N, C, H, W]` state), in this
    /// order: `{ axis = 1, select = [4, 0, 1] }`.
    pub axis: Option<usize>,
    /// The indices of `axis` to keep (axis 1 when `axis` is absent).
    pub select: Option<Vec<usize>>,
    /// For integer states: replace each value `from` with `to`, leave the
    /// others: `{ remap = [[3, 1], [4, 0]] }`.
    pub remap: Option<Vec<[i64; 2]>>,
}

/// The observer's action model `g`; Boltzmann with `tau = 1` by default.
/// A parameter the model does not take (a greedy observer with a `tau`)
/// is refused: serde lets extra keys of a tag-only variant through.
#[derive(Debug, Clone)]
pub struct ObserverConfig(
    /// The model, as the head takes it.
    pub ObserverModel,
);

impl<'de> Deserialize<'de> for ObserverConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        use serde::de::Error as _;
        let table = toml::Table::deserialize(d)?;
        if table.get("kind").and_then(|k| k.as_str()) == Some("greedy") {
            if let Some(extra) = table.keys().find(|k| *k != "kind") {
                return Err(D::Error::custom(format!(
                    "the greedy observer takes no parameters: remove `{extra}`"
                )));
            }
        }
        ObserverModel::deserialize(toml::Value::Table(table))
            .map(ObserverConfig)
            .map_err(D::Error::custom)
    }
}

impl Default for ObserverConfig {
    fn default() -> Self {
        ObserverConfig(ObserverModel::Boltzmann { tau: 1.0 })
    }
}

/// `[legibility]`: the head's `alpha` and the observer's prior and memory.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LegibilityConfig {
    /// Weight of the legibility term; 1 by default, as in the paper.
    #[serde(default = "default_alpha")]
    pub alpha: f64,
    /// The observer's prior over the policies (uniform when absent).
    pub prior: Option<Vec<f64>>,
    /// Forgetting factor of the sequential observer, in (0, 1]; 1 keeps
    /// every past observation at full weight.
    #[serde(default = "default_forgetting")]
    pub forgetting: f64,
}

impl Default for LegibilityConfig {
    fn default() -> Self {
        LegibilityConfig {
            alpha: default_alpha(),
            prior: None,
            forgetting: default_forgetting(),
        }
    }
}

fn default_alpha() -> f64 {
    1.0
}

fn default_forgetting() -> f64 {
    1.0
}

impl PolicySetConfig {
    /// Reads and parses the file at `path` ([`Self::parse`]); an unreadable
    /// file is [`legible_core::Error::Io`], one that is not a regular file (a FIFO, a
    /// device) [`legible_core::Error::NotRegularFile`].
    pub fn from_file(path: &Path) -> Result<PolicySetConfig> {
        let bytes = legible_core::files::read_regular(path)?;
        let text = String::from_utf8(bytes).map_err(|e| {
            Error::config(
                path,
                format!(
                    "not UTF-8 text (byte {} is invalid)",
                    e.utf8_error().valid_up_to()
                ),
            )
        })?;
        Self::parse(&text, path)
    }

    /// Parse `text`; `path` is only used in error messages. Errors
    /// ([`Error::Config`]) on bad TOML, unknown keys, no `[[policy]]`, or an
    /// empty or repeated policy name.
    pub fn parse(text: &str, path: &Path) -> Result<PolicySetConfig> {
        let cfg: PolicySetConfig =
            toml::from_str(text).map_err(|e| Error::config(path, e.to_string().trim_end().to_string()))?;
        if cfg.policies.is_empty() {
            return Err(Error::config(path, "no [[policy]] entries"));
        }
        let mut seen = std::collections::HashSet::new();
        for p in &cfg.policies {
            if p.name.is_empty() {
                return Err(Error::config(path, "a policy has an empty name"));
            }
            if !seen.insert(p.name.as_str()) {
                return Err(Error::config(
                    path,
                    format!("policy '{}' is listed twice", p.name),
                ));
            }
        }
        Ok(cfg)
    }
}

/// A set file written for model files given directly: one policy per file,
/// named by its stem, the observer and legibility settings at their defaults.
pub(crate) fn set_of_models(files: &[PathBuf]) -> Result<(PolicySetConfig, PathBuf)> {
    let mut toml = String::new();
    let mut names: Vec<String> = Vec::new();
    for f in files {
        if !f.exists() {
            return Err(Error::io(f, std::io::Error::from(std::io::ErrorKind::NotFound)));
        }
        let abs = std::fs::canonicalize(f).map_err(|source| Error::io(f, source))?;
        let stem = f
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut name = if stem.is_empty() {
            "policy".to_string()
        } else {
            stem
        };
        let mut k = 2;
        while names.contains(&name) {
            name = format!("{}-{k}", names.last().cloned().unwrap_or_default());
            k += 1;
        }
        names.push(name.clone());
        toml += &format!(
            "[[policy]]\nname = {}\nmodel = {}\n",
            toml_str(&name),
            toml_str(&abs.to_string_lossy())
        );
    }
    let origin = files[0].with_extension("set.toml");
    let cfg = PolicySetConfig::parse(&toml, &origin)?;
    Ok((cfg, origin))
}

fn toml_str(s: &str) -> String {
    let escaped: String = s
        .chars()
        .flat_map(|c| match c {
            '"' => vec!['\\', '"'],
            '\\' => vec!['\\', '\\'],
            c => vec![c],
        })
        .collect();
    format!("\"{escaped}\"")
}
