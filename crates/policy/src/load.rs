//! Loading a policy set: the file's parts checked against each other and
//! against the networks they name (every error names the policy and the
//! file), then one of the four [`SetForm`]s picked.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};

use super::config::{NetworkConfig, PolicyConfig, PolicySetConfig};
use super::network::{QNetwork, StateSpec};
use super::set::{PolicySet, SetForm, SetSettings};
use super::stacked::StackedMlp;
use super::tabular::Tables;
use super::view::View;
use crate::error::{Error, Result};
use legible_head::{LegibilityHead, PRIOR_TOLERANCE};

impl PolicySet {
    /// Read a policy set file and load every policy onto `device`; a
    /// model file instead of a set file (any kind [`legible_nets::load_network`] reads)
    /// is a set of that one policy ([`Self::load_models`]).
    pub fn load(path: &Path, device: &Device) -> Result<PolicySet> {
        if !is_set_file(path) {
            return Self::load_models(&[path.to_path_buf()], device);
        }
        let cfg = PolicySetConfig::from_file(path)?;
        Self::from_config(cfg, path, device)
    }

    /// A set of model files given directly: one policy per file, named by
    /// its stem, architectures inferred, the observer and legibility
    /// settings at their defaults; or, for one `.toml` path, that set file.
    pub fn load_models(files: &[PathBuf], device: &Device) -> Result<PolicySet> {
        match files {
            [] => Err(Error::argument("--policies", "no files given")),
            [one] if is_set_file(one) => Self::load(one, device),
            _ => {
                if let Some(t) = files.iter().find(|f| is_set_file(f)) {
                    return Err(Error::argument(
                        "--policies",
                        format!("{} is a set file: load it on its own", t.display()),
                    ));
                }
                let (cfg, origin) = super::config::set_of_models(files)?;
                Self::from_config(cfg, &origin, device)
            }
        }
    }

    /// Build from a parsed file; relative paths are relative to `path`'s folder.
    pub fn from_config(cfg: PolicySetConfig, path: &Path, device: &Device) -> Result<PolicySet> {
        let base = path.parent().unwrap_or(Path::new("."));
        let name = cfg.name.clone().unwrap_or_else(|| {
            path.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "policies".to_string())
        });
        let settings = settings(&cfg, path)?;
        let declared = cfg.state.as_ref().map(|s| state_spec(s, path)).transpose()?;
        let (form, state, actions) = match &cfg.network {
            Some(net) => shared_form(&cfg, net, declared, base, path, device)?,
            None => own_form(&cfg, declared, base, path, device)?,
        };
        let outputs = form.outputs(cfg.policies.len());
        check_observer(&cfg, &outputs, path)?;
        Ok(PolicySet {
            outputs,
            name,
            path: path.to_path_buf(),
            policies: cfg.policies.iter().map(|p| p.name.clone()).collect(),
            actions,
            state,
            form,
            device: device.clone(),
            settings,
        })
    }
}

/// An actor-critic member's observer is its own distribution, which a
/// Boltzmann observer over `log pi` gives (`softmax(log pi / tau) =
/// softmax(logits / tau)`); an epsilon-greedy one would throw it away for
/// the argmax of its logits, so such a set is refused.
fn check_observer(cfg: &PolicySetConfig, outputs: &[legible_nets::Outputs], path: &Path) -> Result<()> {
    let Some(c) = outputs.iter().position(|o| *o == legible_nets::Outputs::LogProbs) else {
        return Ok(());
    };
    match cfg.observer.0 {
        legible_head::ObserverModel::Boltzmann { .. } => Ok(()),
        other => Err(Error::config(
            path,
            format!(
                "policy '{}' is an actor-critic policy, whose observer model is its own distribution \
                 softmax(logits / tau): that is the boltzmann observer, not {other:?}; use \
                 [observer] kind = \"boltzmann\" (tau = 1 is the policy itself)",
                cfg.policies[c].name
            ),
        )),
    }
}

/// A policy set file: `.toml`.
pub(crate) fn is_set_file(p: &Path) -> bool {
    p.extension().is_some_and(|e| e.eq_ignore_ascii_case("toml"))
}

fn settings(cfg: &PolicySetConfig, path: &Path) -> Result<SetSettings> {
    let bad = |e: legible_core::Error| Error::config(path, e.to_string());
    let head = LegibilityHead::new(cfg.observer.0, cfg.legibility.alpha).map_err(bad)?;
    let c = cfg.policies.len();
    if let Some(p) = &cfg.legibility.prior {
        if p.len() != c {
            return Err(Error::config(
                path,
                format!("the prior has {} entries for {c} policies", p.len()),
            ));
        }
        if p.iter().any(|&x| !(x.is_finite() && x >= 0.0)) {
            return Err(Error::config(
                path,
                format!("the prior {p:?} has a negative or non-finite entry"),
            ));
        }
        let sum: f64 = p.iter().sum();
        if (sum - 1.0).abs() > PRIOR_TOLERANCE {
            return Err(Error::config(path, format!("the prior sums to {sum}, not 1")));
        }
    }
    let forgetting = cfg.legibility.forgetting;
    if !(forgetting > 0.0 && forgetting <= 1.0) {
        return Err(Error::config(
            path,
            format!("forgetting must be in (0, 1], got {forgetting}"),
        ));
    }
    Ok(SetSettings {
        head,
        prior: cfg.legibility.prior.clone(),
        forgetting,
        checks: cfg.checks,
    })
}

fn state_spec(s: &super::config::StateConfig, path: &Path) -> Result<StateSpec> {
    let dtype = match s.dtype.as_str() {
        "f32" | "float32" => DType::F32,
        "i64" | "int64" => DType::I64,
        other => {
            return Err(Error::config(
                path,
                format!("state dtype '{other}': expected f32 or i64"),
            ))
        }
    };
    // One state row must fit the memory limit (a shape of 2^40 would be
    // allocated by the first batch, or by `bench`'s random states).
    legible_core::limits::check_elements("[state] shape", &s.shape, dtype.size_in_bytes())
        .map_err(|e| Error::config(path, e.to_string()))?;
    Ok(StateSpec {
        dtype,
        dims: s.shape.clone(),
    })
}

/// Load one network file (ONNX, safetensors, a `torch.save` state dict, an
/// SB3 `.zip`: [`legible_nets::load_network`]) with its `arch`, or with the
/// architecture inferred from its weights; errors name the policy.
pub(crate) fn load_network(
    policy: &str,
    file: &Path,
    arch: Option<&legible_nets::models::ArchSpec>,
    output: Option<legible_nets::Outputs>,
    normalize: Option<&Path>,
    device: &Device,
) -> Result<Box<dyn QNetwork>> {
    legible_nets::load_network_as(file, arch, output, normalize, device)
        .map_err(|e| Error::policy(policy, file, format!("{e:#}")))
}

type Loaded = (SetForm, StateSpec, usize);

/// Forms 1 and 4: every policy names its own model or table.
fn own_form(
    cfg: &PolicySetConfig,
    declared: Option<StateSpec>,
    base: &Path,
    path: &Path,
    device: &Device,
) -> Result<Loaded> {
    for p in &cfg.policies {
        if p.view.is_some() || p.head.is_some() {
            return Err(Error::config(
                path,
                format!(
                    "policy '{}' has a view or head but the set has no [network]",
                    p.name
                ),
            ));
        }
        if (p.output.is_some() || p.normalize.is_some()) && p.model.is_none() {
            return Err(Error::config(
                path,
                format!(
                    "policy '{}' has an `output` or `normalize` but no `model`",
                    p.name
                ),
            ));
        }
        if p.model.is_some() == p.table.is_some() {
            return Err(Error::config(
                path,
                format!("policy '{}' needs exactly one of `model` and `table`", p.name),
            ));
        }
    }
    let tables = cfg.policies.iter().filter(|p| p.table.is_some()).count();
    if tables > 0 && tables < cfg.policies.len() {
        return Err(Error::config(
            path,
            "a set is either all Q-tables or all networks",
        ));
    }
    if tables > 0 {
        let files: Vec<(String, PathBuf)> = cfg
            .policies
            .iter()
            .map(|p| {
                (
                    p.name.clone(),
                    base.join(p.table.as_ref().expect("checked above")),
                )
            })
            .collect();
        if let Some(d) = declared
            .as_ref()
            .filter(|d| d.dtype != DType::I64 || d.dims.len() > 1 || d.dims.iter().any(|&n| n != 1))
        {
            return Err(Error::config(
                path,
                format!("[state] declares {d} but Q-tables take one integer state index (i64 [] or [1])"),
            ));
        }
        let t = Tables::load(&files, device)?;
        let state = declared.unwrap_or(StateSpec {
            dtype: DType::I64,
            dims: vec![],
        });
        let actions = t.n_actions();
        return Ok((SetForm::Tabular(t), state, actions));
    }
    let mut networks: Vec<Box<dyn QNetwork>> = Vec::with_capacity(cfg.policies.len());
    let mut actions = None;
    for p in &cfg.policies {
        let file = base.join(p.model.as_ref().expect("checked above"));
        let normalize = p.normalize.as_ref().map(|n| base.join(n));
        let net = load_network(
            &p.name,
            &file,
            p.arch.as_ref(),
            p.output.map(|o| o.outputs()),
            normalize.as_deref(),
            device,
        )?;
        if let Some(first) = networks.first() {
            if first.input() != net.input() {
                return Err(Error::policy(
                    &p.name,
                    &file,
                    format!(
                        "takes states {} but policy '{}' takes {}: every policy reads the same state",
                        net.input(),
                        cfg.policies[0].name,
                        first.input()
                    ),
                ));
            }
        }
        let a = single_head_actions(p, &file, net.as_ref())?;
        if let Some((a0, first)) = &actions {
            if *a0 != a {
                return Err(Error::policy(
                    &p.name,
                    &file,
                    format!("has {a} actions but policy '{first}' has {a0}"),
                ));
            }
        } else {
            actions = Some((a, p.name.clone()));
        }
        networks.push(net);
    }
    let state = networks[0].input().clone();
    if let Some(d) = declared {
        if d != state {
            return Err(Error::config(
                path,
                format!("[state] declares {d} but the networks take {state}"),
            ));
        }
    }
    let actions = actions.expect("at least one policy").0;
    let chains: Option<Vec<_>> = networks.iter().map(|n| n.dense_layers()).collect();
    let stacked = match chains {
        Some(chains) if networks.len() > 1 => StackedMlp::new(&chains, device)?,
        _ => None,
    };
    let form = match stacked {
        Some(stacked) => SetForm::Stacked {
            stacked: Box::new(stacked),
            networks,
        },
        None => SetForm::Separate(networks),
    };
    Ok((form, state, actions))
}

/// The action count of a single-head network: output `[B, A]`.
fn single_head_actions(p: &PolicyConfig, file: &Path, net: &dyn QNetwork) -> Result<usize> {
    match net.output_dims().as_deref() {
        Some([a]) if *a > 0 => Ok(*a),
        Some(dims) => Err(Error::policy(
            &p.name,
            file,
            format!("a policy's network gives Q-values [N, A], this one gives [N, {dims:?}]"),
        )),
        None => Err(Error::policy(
            &p.name,
            file,
            "the network's output shape is not known at load time",
        )),
    }
}

/// Forms 2 and 3: one `[network]` with per-policy views or heads.
fn shared_form(
    cfg: &PolicySetConfig,
    net_cfg: &NetworkConfig,
    declared: Option<StateSpec>,
    base: &Path,
    path: &Path,
    device: &Device,
) -> Result<Loaded> {
    let file = base.join(&net_cfg.model);
    for p in &cfg.policies {
        if p.model.is_some() || p.table.is_some() || p.arch.is_some() {
            return Err(Error::config(
                path,
                format!(
                    "policy '{}' names its own model but the set has a shared [network]",
                    p.name
                ),
            ));
        }
    }
    let views = cfg.policies.iter().filter(|p| p.view.is_some()).count();
    let heads = cfg.policies.iter().filter(|p| p.head.is_some()).count();
    let c = cfg.policies.len();
    if net_cfg.heads.is_some() && heads != c {
        return Err(Error::config(
            path,
            "[network] `heads` is for a multi-head network, whose every policy names its `head`",
        ));
    }
    for (i, p) in cfg.policies.iter().enumerate() {
        let same = cfg.policies[..i]
            .iter()
            .find(|q| q.view.is_some() && q.view == p.view || q.head.is_some() && q.head == p.head);
        if let Some(q) = same {
            return Err(Error::config(
                path,
                format!(
                    "policies '{}' and '{}' have the same view or head: they would be one policy",
                    q.name, p.name
                ),
            ));
        }
    }
    let network = load_network(
        "(shared network)",
        &file,
        net_cfg.arch.as_ref(),
        None,
        None,
        device,
    )?;
    let out = network.output_dims();
    if heads == c && views == 0 {
        let (n_heads, actions) = match (out.as_deref(), net_cfg.heads) {
            (Some([h, a]), None) => (*h, *a),
            (Some([h, a]), Some(n)) if n == *h => (*h, *a),
            (Some([flat]), Some(n)) if n > 0 && flat % n == 0 && flat / n >= 2 => (n, flat / n),
            (Some([flat]), None) => {
                return Err(Error::config(
                    path,
                    format!(
                        "the network gives [N, {flat}]: say how many heads with `heads = H` in [network]"
                    ),
                ))
            }
            (dims, n) => {
                return Err(Error::policy(
                    "(shared network)",
                    &file,
                    format!(
                        "output {dims:?} does not split into heads {n:?}: expected [N, H, A] or [N, H*A]"
                    ),
                ))
            }
        };
        let mut idx = Vec::with_capacity(c);
        for p in &cfg.policies {
            let h = p.head.expect("counted above");
            if h >= n_heads {
                return Err(Error::policy(
                    &p.name,
                    &file,
                    format!("head {h} is out of range: the network has {n_heads} heads"),
                ));
            }
            idx.push(h);
        }
        let state = network.input().clone();
        if let Some(d) = declared.filter(|d| *d != state) {
            return Err(Error::config(
                path,
                format!("[state] declares {d} but the network takes {state}"),
            ));
        }
        let form = SetForm::MultiHead {
            network,
            heads: idx,
            n_heads,
        };
        return Ok((form, state, actions));
    }
    if views != c || heads != 0 {
        return Err(Error::config(
            path,
            "with a shared [network], every policy has a `view` (one network over per-policy views) \
             or every policy has a `head` (a multi-head network)",
        ));
    }
    let actions = match out.as_deref() {
        Some([a]) if *a > 0 => *a,
        other => {
            return Err(Error::policy(
                "(shared network)",
                &file,
                format!("a shared network gives Q-values [N, A], this one gives {other:?}"),
            ))
        }
    };
    let state = declared.unwrap_or_else(|| network.input().clone());
    let mut built = Vec::with_capacity(c);
    for p in &cfg.policies {
        let (view, dims) = View::new(p.view.as_ref().expect("counted above"), &state, device)
            .map_err(|reason| Error::policy(&p.name, path, format!("view: {reason}")))?;
        let gives = StateSpec {
            dtype: state.dtype,
            dims,
        };
        if &gives != network.input() {
            return Err(Error::policy(
                &p.name,
                path,
                format!(
                    "its view gives {gives} but the network {} takes {}",
                    file.display(),
                    network.input()
                ),
            ));
        }
        built.push(view);
    }
    Ok((
        SetForm::Shared {
            network,
            views: built,
        },
        state,
        actions,
    ))
}
