//! [`PolicySet`]: C policies loaded from a policy set file, answering
//! "Q-values of every policy for these B states" as one `[B, C, A]` tensor.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::config::{NetworkConfig, PolicyConfig, PolicySetConfig};
use super::network::{forward_in_chunks, OnnxNetwork, QNetwork, StateSpec};
use super::stacked::StackedMlp;
use super::tabular::Tables;
use super::view::View;
use legible_core::error::{Error, Result};
use legible_head::{LegibilityHead, LegibilityInputs, LegibilityOutput, Prior, PRIOR_TOLERANCE};
use legible_nets::models::SafetensorsNetwork;

/// How the set computes its Q-values (the four forms of the set file).
#[derive(Debug)]
pub enum SetForm {
    /// One network per policy, same architecture: stacked into one pass.
    /// The networks stay for [`PolicySet::q_values_sequential`].
    Stacked {
        stacked: Box<StackedMlp>,
        networks: Vec<Box<dyn QNetwork>>,
    },
    /// One network per policy, run one after another.
    Separate(Vec<Box<dyn QNetwork>>),
    /// One network over C views of the state, as one pass of B*C rows.
    Shared {
        network: Box<dyn QNetwork>,
        views: Vec<View>,
    },
    /// One network with H heads; `heads[c]` is policy c's.
    MultiHead {
        network: Box<dyn QNetwork>,
        heads: Vec<usize>,
        n_heads: usize,
    },
    /// One Q-table per policy.
    Tabular(Tables),
}

impl SetForm {
    pub fn describe(&self) -> &'static str {
        match self {
            SetForm::Stacked { .. } => "separate networks, stacked into one pass",
            SetForm::Separate(_) => "separate networks, run one after another",
            SetForm::Shared { .. } => "one shared network over per-policy views",
            SetForm::MultiHead { .. } => "one multi-head network",
            SetForm::Tabular(_) => "Q-tables",
        }
    }
}

/// The observer and legibility settings from the set file.
#[derive(Debug, Clone)]
pub struct SetSettings {
    pub head: LegibilityHead,
    /// The observer's prior over the policies; `None` is uniform.
    pub prior: Option<Vec<f64>>,
    pub forgetting: f64,
}

#[derive(Debug)]
pub struct PolicySet {
    name: String,
    path: PathBuf,
    policies: Vec<String>,
    actions: usize,
    state: StateSpec,
    form: SetForm,
    device: Device,
    settings: SetSettings,
}

impl PolicySet {
    /// Read a policy set file and load every policy onto `device`.
    pub fn load(path: &Path, device: &Device) -> Result<PolicySet> {
        let cfg = PolicySetConfig::from_file(path)?;
        Self::from_config(cfg, path, device)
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
        Ok(PolicySet {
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

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn policies(&self) -> &[String] {
        &self.policies
    }

    pub fn n_policies(&self) -> usize {
        self.policies.len()
    }

    pub fn n_actions(&self) -> usize {
        self.actions
    }

    /// The state one row of input holds.
    pub fn state(&self) -> &StateSpec {
        &self.state
    }

    pub fn form(&self) -> &SetForm {
        &self.form
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn settings(&self) -> &SetSettings {
        &self.settings
    }

    /// The index of the policy called `name`.
    pub fn policy_index(&self, name: &str) -> Result<usize> {
        self.policies.iter().position(|p| p == name).ok_or_else(|| {
            Error::argument(
                "policy",
                format!(
                    "no policy '{name}' in set '{}' (policies: {})",
                    self.name,
                    self.policies.join(", ")
                ),
            )
        })
    }

    /// Q-values of every policy, `[B, C, A]` f32, on the set's device.
    pub fn q_values(&self, states: &Tensor) -> Result<Tensor> {
        let states = self.check(states)?;
        let b = states.dims()[0];
        let q = match &self.form {
            SetForm::Stacked { stacked, .. } => stacked.forward(&states)?,
            SetForm::Separate(nets) => run_each(nets, &states)?,
            SetForm::Shared { network, views } => {
                // The B*C view rows are built a few network chunks at a
                // time: still in cache when the network reads them (all at
                // once, the ONNX tunnel set was 0.92x of one view at a time
                // at B=64), yet with few enough small view ops per batch
                // (one network chunk at a time made it 0.96x).
                let c = views.len();
                let per_chunk = (network.chunk_rows() / c).max(VIEW_CHUNK_STATES);
                // Views that each select along axis 1 (the tunnel's channel
                // picks) are one index_select of all their indices, whose
                // [n, c*k, ...] output already is the [n*c, k, ...] rows.
                let selects: Option<Vec<&Tensor>> = views.iter().map(|v| v.first_axis_select()).collect();
                let all_idx = selects
                    .map(|idx| Tensor::cat(&idx, 0))
                    .transpose()
                    .map_err(|e| Error::tensor("joining the policies' views", e))?;
                forward_in_chunks(&states, per_chunk, |part| {
                    let n = part.dims()[0];
                    let rows = match &all_idx {
                        Some(idx) => part.index_select(idx, 1).and_then(|t| {
                            let mut dims = t.dims().to_vec();
                            dims[0] = n * c;
                            dims[1] /= c;
                            t.reshape(dims)
                        }),
                        None => {
                            let viewed = views.iter().map(|v| v.apply(&part)).collect::<Result<Vec<_>>>()?;
                            Tensor::stack(&viewed, 1).and_then(|t| t.flatten_to(1))
                        }
                    }
                    .map_err(|e| Error::tensor("stacking the policies' views", e))?;
                    network
                        .forward(&rows)?
                        .reshape((n, c, self.actions))
                        .map_err(|e| Error::tensor(format!("Q-values of {}", network.source().display()), e))
                })?
            }
            SetForm::MultiHead {
                network,
                heads,
                n_heads,
            } => {
                let q = network.forward(&states)?;
                let q = q
                    .reshape((b, *n_heads, self.actions))
                    .map_err(|e| Error::tensor(format!("heads of {}", network.source().display()), e))?;
                if heads.iter().copied().eq(0..*n_heads) {
                    q
                } else {
                    let idx: Vec<u32> = heads.iter().map(|&h| h as u32).collect();
                    Tensor::new(idx.as_slice(), q.device())
                        .and_then(|i| q.index_select(&i, 1))
                        .map_err(|e| Error::tensor("selecting the policies' heads", e))?
                }
            }
            SetForm::Tabular(t) => t.lookup(&states)?,
        };
        q.to_dtype(DType::F32)
            .map_err(|e| Error::tensor("Q-values to f32", e))
    }

    /// The same Q-values computed one policy at a time, as a user of a
    /// per-model engine would: the baseline `bench --policies` compares
    /// the batched pass against.
    pub fn q_values_sequential(&self, states: &Tensor) -> Result<Tensor> {
        let states = self.check(states)?;
        match &self.form {
            SetForm::Stacked { networks, .. } | SetForm::Separate(networks) => run_each(networks, &states),
            SetForm::Shared { network, views } => {
                let per = views
                    .iter()
                    .map(|v| network.forward(&v.apply(&states)?))
                    .collect::<Result<Vec<_>>>()?;
                Tensor::stack(&per, 1).map_err(|e| Error::tensor("stacking Q-values", e))
            }
            SetForm::MultiHead { .. } | SetForm::Tabular(_) => self.q_values(&states),
        }
    }

    /// The set's legibility head, with `alpha` overridden when given.
    pub fn head(&self, alpha: Option<f64>) -> Result<LegibilityHead> {
        match alpha {
            Some(a) => LegibilityHead::new(self.settings.head.observer(), a),
            None => Ok(self.settings.head),
        }
    }

    /// Run `head` on Q-values `q` `[B, C, A]` from this set for the pursued
    /// policies, with the observer's prior from the set file.
    pub fn legibility(
        &self,
        q: &Tensor,
        pursued: &[usize],
        head: &LegibilityHead,
    ) -> Result<LegibilityOutput> {
        let inputs = LegibilityInputs::new(q, pursued);
        match &self.settings.prior {
            None => head.compute(&inputs),
            Some(p) => {
                let b = q.dims().first().copied().unwrap_or(0);
                let prior = Tensor::new(
                    p.iter().map(|&x| x as f32).collect::<Vec<_>>().as_slice(),
                    q.device(),
                )
                .and_then(|t| t.unsqueeze(0)?.repeat((b, 1)))
                .map_err(|e| Error::tensor("the set's prior", e))?;
                head.compute(&inputs.prior(Prior::Probs(&prior)))
            }
        }
    }

    /// Check dtype and shape of a batch of states and move it to the device.
    fn check(&self, states: &Tensor) -> Result<Tensor> {
        let want = &self.state;
        let dims_ok = states.rank() == want.dims.len() + 1 && states.dims()[1..] == want.dims[..];
        let tabular = matches!(self.form, SetForm::Tabular(_));
        if !tabular && (!dims_ok || states.dtype() != want.dtype) {
            return Err(Error::input(
                "states",
                format!(
                    "set '{}' takes states {want}, got {:?} {:?}",
                    self.name,
                    states.dtype(),
                    states.dims()
                ),
            ));
        }
        if states.dims().first().copied().unwrap_or(0) == 0 {
            return Err(Error::input("states", "the batch is empty"));
        }
        states
            .to_device(&self.device)
            .map_err(|e| Error::tensor("moving states to the device", e))
    }
}

/// States whose views a shared-network set builds in one piece.
const VIEW_CHUNK_STATES: usize = 16;

fn run_each(nets: &[Box<dyn QNetwork>], states: &Tensor) -> Result<Tensor> {
    let qs = nets
        .iter()
        .map(|n| n.forward(states))
        .collect::<Result<Vec<_>>>()?;
    Tensor::stack(&qs, 1).map_err(|e| Error::tensor("stacking Q-values", e))
}

fn settings(cfg: &PolicySetConfig, path: &Path) -> Result<SetSettings> {
    let bad = |e: Error| Error::config(path, e.to_string());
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
    Ok(StateSpec {
        dtype,
        dims: s.shape.clone(),
    })
}

/// Load one network file: ONNX, or safetensors with its `arch`.
pub fn load_network(
    policy: &str,
    file: &Path,
    arch: Option<&legible_nets::models::ArchSpec>,
    device: &Device,
) -> Result<Box<dyn QNetwork>> {
    let named = |e: Error| match e {
        e @ Error::Policy { .. } => e,
        e => Error::policy(policy, file, format!("{e:#}")),
    };
    let ext = file
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    match (ext.as_str(), arch) {
        ("onnx", None) => Ok(Box::new(OnnxNetwork::load(file, device).map_err(named)?)),
        ("onnx", Some(_)) => Err(Error::policy(
            policy,
            file,
            "an ONNX model carries its own architecture: remove `arch`",
        )),
        ("safetensors", Some(spec)) => Ok(Box::new(
            SafetensorsNetwork::load(file, spec, device).map_err(named)?,
        )),
        ("safetensors", None) => Err(Error::policy(
            policy,
            file,
            "safetensors holds weights only: add `arch = { kind = \"mlp\", ... }` (see the README)",
        )),
        ("pt" | "pth" | "bin" | "ckpt", _) => Err(Error::policy(
            policy,
            file,
            "a PyTorch checkpoint: convert it first with `legible convert FILE --out FILE.safetensors`",
        )),
        _ => Err(Error::policy(
            policy,
            file,
            "unknown model format: expected .onnx or .safetensors",
        )),
    }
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
        let net = load_network(&p.name, &file, p.arch.as_ref(), device)?;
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
    let network = load_network("(shared network)", &file, net_cfg.arch.as_ref(), device)?;
    let out = network.output_dims();
    if heads == c && views == 0 {
        let (n_heads, actions) = match (out.as_deref(), net_cfg.heads) {
            (Some([h, a]), None) => (*h, *a),
            (Some([h, a]), Some(n)) if n == *h => (*h, *a),
            (Some([flat]), Some(n)) if n > 0 && flat % n == 0 => (n, flat / n),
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
