//! The architecture of a state dict, inferred from its tensors' names and
//! shapes (and, for an SB3 archive, what its `data` says about the spaces):
//! what lets a user load a checkpoint without restating its sizes.
//!
//! Recognised, in this order:
//!
//! | what | names | spec |
//! |---|---|---|
//! | SB3 PPO / A2C MlpPolicy, CnnPolicy | `mlp_extractor.policy_net.*`, `.value_net.*`, `action_net`, `value_net` (`features_extractor.cnn.*`) | `actor_critic`, layout `sb3` |
//! | CleanRL `ppo.py` / `ppo_atari.py` Agent | `actor.*`, `critic.*` (`network.0/2/4/7`) | `actor_critic`, layout `cleanrl` |
//! | SB3 DQN / QR-DQN CnnPolicy | `q_net.features_extractor.cnn.0/2/4`, `.linear.0`, `q_net.q_net.*` | `nature_cnn`, layout `sb3` |
//! | SB3 DQN / QR-DQN MlpPolicy | `q_net.q_net.0/2/...` (`quantile_net.quantile_net.*`) | `mlp` |
//! | CleanRL `dqn_atari.py` | `network.0/2/4` (conv), `network.7/9` | `nature_cnn` |
//! | dueling | `trunk.*`, `value*`, `advantage*` | `dueling` |
//! | any `nn.Sequential` of Linear layers | `P.0`, `P.2`, ... (`P.i` in any steps) | `mlp` |
//! | Linear attributes | `fc1`, `fc2`, ... chained by their shapes | `mlp` with `layers` |
//!
//! Where a dict holds an online and a target network (`q_net` and
//! `q_net_target`), the one without "target" in its name is read. What the
//! weights cannot say is taken from the library's convention and noted: the
//! hidden activation (ReLU unless SB3's `activation_fn` says otherwise), a
//! CNN's frame size without an SB3 space (square, the smallest that gives
//! the flattened width: 84 for CleanRL's 3136), the 1/255 scaling of frames
//! (CleanRL's `dqn_atari.py` and SB3's `normalize_images` both divide).

use std::collections::BTreeMap;

use legible_torch::{Sb3Algorithm, Sb3Info};

use crate::models::actor_critic::{ActorCriticConfig, ActorCriticLayout};
use crate::models::dueling::DuelingConfig;
use crate::models::mlp::{MlpActivation, MlpConfig};
use crate::models::nature_cnn::{CnnLayout, NatureCnnConfig};
use crate::models::ArchSpec;

/// An inferred architecture and what was assumed on the way.
#[derive(Debug, Clone, PartialEq)]
pub struct Inferred {
    /// The spec, as a set file would write it.
    pub spec: ArchSpec,
    /// What the tensors looked like ("an SB3 DQN MlpPolicy"), for `inspect`.
    pub recognised: String,
    /// What was assumed rather than read (activation, frame size).
    pub notes: Vec<String>,
}

/// Tensor name -> shape.
type Shapes = BTreeMap<String, Vec<usize>>;

/// The Linear (2-D) or conv (4-D) weights of an `nn.Sequential` at a
/// prefix, by module index.
fn sequential(shapes: &Shapes, prefix: &str) -> Vec<(usize, Vec<usize>)> {
    let p = format!("{prefix}.");
    let mut v: Vec<(usize, Vec<usize>)> = shapes
        .iter()
        .filter_map(|(k, s)| {
            let rest = k.strip_prefix(&p)?.strip_suffix(".weight")?;
            Some((rest.parse::<usize>().ok()?, s.clone()))
        })
        .collect();
    v.sort();
    v
}

/// `sizes` of a chain of Linear weights `[out, in]` that connect, or why not.
fn chain_sizes(weights: &[&Vec<usize>], what: &str) -> Result<Vec<usize>, String> {
    let mut sizes = Vec::with_capacity(weights.len() + 1);
    for (i, w) in weights.iter().enumerate() {
        let [out, inp] = w.as_slice() else {
            return Err(format!(
                "{what}: layer {i}'s weight has shape {w:?}, not [out, in]"
            ));
        };
        match sizes.last() {
            None => sizes.push(*inp),
            Some(&prev) if prev == *inp => {}
            Some(&prev) => {
                return Err(format!(
                    "{what}: layer {i} takes {inp} inputs but the layer before gives {prev}"
                ))
            }
        }
        sizes.push(*out);
    }
    Ok(sizes)
}

/// The Linear chain of the `nn.Sequential` at `prefix`: its sizes and
/// whether its Linear layers sit at 0, 2, 4, ... (else their keys).
fn mlp_chain(shapes: &Shapes, prefix: &str) -> Result<(Vec<usize>, Option<Vec<String>>), String> {
    let layers = sequential(shapes, prefix);
    if layers.is_empty() {
        return Err(format!("no Linear layers under '{prefix}'"));
    }
    let sizes = chain_sizes(&layers.iter().map(|(_, s)| s).collect::<Vec<_>>(), prefix)?;
    let even = layers.iter().enumerate().all(|(i, (idx, _))| *idx == 2 * i);
    let keys = (!even).then(|| layers.iter().map(|(i, _)| format!("{prefix}.{i}")).collect());
    Ok((sizes, keys))
}

fn activation_of(sb3: Option<&Sb3Info>) -> Result<MlpActivation, String> {
    match sb3.and_then(|i| i.activation.as_deref()) {
        None | Some("ReLU") => Ok(MlpActivation::Relu),
        Some("Tanh") => Ok(MlpActivation::Tanh),
        Some("Sigmoid") => Ok(MlpActivation::Sigmoid),
        Some(other) => Err(format!(
            "policy_kwargs.activation_fn is {other}: legible's MLPs take ReLU, Tanh or Sigmoid"
        )),
    }
}

/// The smallest square frame side the three Nature CNN convs take to
/// `side` (84 -> 7).
fn frame_side(side: usize) -> usize {
    ((side + 2 - 1) * 2 + 4 - 1) * 4 + 8
}

/// Check the three convs are the Nature CNN's (32 8x8, 64 4x4, 64 3x3);
/// the input channels.
fn nature_convs(convs: &[&Vec<usize>], what: &str) -> Result<usize, String> {
    let want = [(32, 8), (64, 4), (64, 3)];
    let mut c_in = None;
    for (i, (w, &(c, k))) in convs.iter().zip(&want).enumerate() {
        let ok = matches!(w.as_slice(), [o, ci, kh, kw] if *o == c && *kh == k && *kw == k
            && (i == 0 || *ci == want[i - 1].0));
        if !ok {
            return Err(format!(
                "{what}: conv {} has weight {w:?}, not the Nature CNN's [{c}, _, {k}, {k}]",
                i + 1
            ));
        }
        if i == 0 {
            c_in = Some(w[1]);
        }
    }
    c_in.ok_or_else(|| format!("{what}: no convolutions"))
}

/// The frame `[channels, height, width]` and the notes on where it came from.
fn frame(
    channels: usize,
    flat: usize,
    sb3: Option<&Sb3Info>,
    notes: &mut Vec<String>,
) -> Result<(usize, usize), String> {
    if let Some(info) = sb3 {
        return match info.observation_shape.as_slice() {
            [c, h, w] if *c == channels => Ok((*h, *w)),
            other => Err(format!(
                "the observation space is {other:?} but the CNN takes {channels} channels \
                 (legible reads channel-first frames, as SB3's policy sees them)"
            )),
        };
    }
    let cells = flat / 64;
    let side = (cells as f64).sqrt().round() as usize;
    if !flat.is_multiple_of(64) || side * side != cells || side == 0 {
        return Err(format!(
            "the Linear after the convolutions takes {flat} inputs, not 64 x a square: give the \
             frame size with arch = {{ kind = \"nature_cnn\", height = H, width = W, ... }}"
        ));
    }
    let s = frame_side(side);
    notes.push(format!(
        "frames taken as {channels}x{s}x{s} (the smallest square the weights fit; override with height/width)"
    ));
    Ok((s, s))
}

/// The hidden widths of a head whose Linear layers are the Sequential at
/// `prefix` (possibly empty) followed by the Linear `out` giving `width`
/// outputs, starting from `features` inputs.
fn ac_head(
    shapes: &Shapes,
    prefix: &str,
    out: &str,
    features: usize,
    width: usize,
) -> Result<Vec<usize>, String> {
    let hidden = sequential(shapes, prefix);
    let mut weights: Vec<&Vec<usize>> = hidden.iter().map(|(_, s)| s).collect();
    let last = shapes
        .get(&format!("{out}.weight"))
        .ok_or_else(|| format!("no `{out}.weight`"))?;
    weights.push(last);
    let sizes = chain_sizes(&weights, prefix)?;
    if sizes[0] != features {
        return Err(format!(
            "{prefix} takes {} inputs but the features are {features} wide",
            sizes[0]
        ));
    }
    if *sizes.last().expect("a chain has sizes") != width {
        return Err(format!(
            "`{out}` gives {} outputs, not {width}",
            sizes.last().unwrap_or(&0)
        ));
    }
    if hidden.iter().enumerate().any(|(i, (idx, _))| *idx != 2 * i) {
        return Err(format!(
            "the {prefix} layers are not an SB3 MlpExtractor Sequential"
        ));
    }
    Ok(sizes[1..sizes.len() - 1].to_vec())
}

/// An SB3 PPO / A2C `ActorCriticPolicy` (MlpPolicy or CnnPolicy).
fn sb3_actor_critic(shapes: &Shapes, info: &Sb3Info) -> Result<Inferred, String> {
    let name = info.algorithm.name();
    let mut notes = Vec::new();
    let activation = match info.activation.as_deref() {
        // ActorCriticPolicy's default activation_fn is Tanh.
        None => MlpActivation::Tanh,
        Some(_) => activation_of(Some(info))?,
    };
    let cnn = sequential(shapes, "features_extractor.cnn");
    let (cnn_features, separate_trunks, features, kind) = if cnn.is_empty() {
        if shapes.keys().any(|k| k.starts_with("features_extractor.")) {
            return Err("its features extractor is neither SB3's FlattenExtractor nor NatureCNN".into());
        }
        if info.scale_images {
            return Err(
                "an MlpPolicy on uint8 images (scaled by 1/255 before its first layer) is not supported: \
                 use a CnnPolicy, or normalize_images=False"
                    .into(),
            );
        }
        let flat: usize = info.observation_shape.iter().product();
        if info.observation_shape.len() != 1 {
            notes.push(format!(
                "observations {:?} are read flattened ({flat} values per row), as SB3's FlattenExtractor reads them",
                info.observation_shape
            ));
        }
        (None, false, flat, "MlpPolicy")
    } else {
        let convs: Vec<&Vec<usize>> = cnn.iter().map(|(_, s)| s).collect();
        let channels = nature_convs(&convs, "features_extractor.cnn")?;
        let linear = sequential(shapes, "features_extractor.linear");
        let [(0, fc)] = linear.as_slice() else {
            return Err("features_extractor.linear is not NatureCNN's one Linear layer".into());
        };
        frame(channels, fc[1], Some(info), &mut notes)?;
        // share_features_extractor=False: the value head's NatureCNN differs.
        let separate = !info.shared_features;
        if separate && !shapes.keys().any(|k| k.starts_with("vf_features_extractor.")) {
            return Err("share_features_extractor is False but there is no vf_features_extractor".into());
        }
        if info.scale_images {
            notes.push("uint8 frames divided by 255, as SB3's normalize_images does".into());
        }
        (Some(fc[0]), separate, fc[0], "CnnPolicy")
    };
    let pi_hidden = ac_head(
        shapes,
        "mlp_extractor.policy_net",
        "action_net",
        features,
        info.actions,
    )?;
    let vf_hidden = ac_head(shapes, "mlp_extractor.value_net", "value_net", features, 1)?;
    Ok(Inferred {
        spec: ArchSpec::ActorCritic(ActorCriticConfig {
            input: info.observation_shape.clone(),
            actions: info.actions,
            pi_hidden,
            vf_hidden,
            activation,
            cnn_features,
            scale: if info.scale_images { 1.0 / 255.0 } else { 1.0 },
            layout: ActorCriticLayout::Sb3,
            separate_trunks,
        }),
        recognised: format!("an SB3 {name} {kind} (actor-critic: log-probabilities and a value head)"),
        notes,
    })
}

/// CleanRL's `ppo.py` Agent (`actor.*`, `critic.*` Sequentials of Linear
/// layers) or `ppo_atari.py` Agent (a Nature CNN under `network`, then the
/// `actor` and `critic` Linear layers), when the tensors are one.
fn cleanrl_agent(shapes: &Shapes) -> Option<Result<Inferred, String>> {
    let has = |p: &str| shapes.keys().any(|k| k.starts_with(&format!("{p}.")));
    if !(has("actor") && has("critic")) {
        return None;
    }
    Some((|| {
        if shapes.contains_key("actor.weight") {
            let layers = sequential(shapes, "network");
            let idx: Vec<usize> = layers.iter().map(|(i, _)| *i).collect();
            if idx != [0, 2, 4, 7] {
                return Err(
                    "an `actor` Linear without ppo_atari.py's `network` trunk (network.0/2/4/7)".into(),
                );
            }
            let convs: Vec<&Vec<usize>> = layers[..3].iter().map(|(_, s)| s).collect();
            let channels = nature_convs(&convs, "network")?;
            let fc = &layers[3].1;
            let mut notes =
                vec!["frames divided by 255 inside, as CleanRL's ppo_atari.py Agent does".to_string()];
            let (h, w) = frame(channels, fc[1], None, &mut notes)?;
            let actor = &shapes["actor.weight"];
            ac_head(shapes, "actor_hidden", "actor", fc[0], actor[0])?;
            ac_head(shapes, "critic_hidden", "critic", fc[0], 1)?;
            return Ok(Inferred {
                spec: ArchSpec::ActorCritic(ActorCriticConfig {
                    input: vec![channels, h, w],
                    actions: actor[0],
                    pi_hidden: Vec::new(),
                    vf_hidden: Vec::new(),
                    activation: MlpActivation::Relu,
                    cnn_features: Some(fc[0]),
                    scale: 1.0 / 255.0,
                    layout: ActorCriticLayout::Cleanrl,
                    separate_trunks: false,
                }),
                recognised: "a CleanRL ppo_atari.py Agent (Nature CNN, actor and critic)".into(),
                notes,
            });
        }
        let (pi, pi_keys) = mlp_chain(shapes, "actor")?;
        let (vf, vf_keys) = mlp_chain(shapes, "critic")?;
        if pi_keys.is_some() || vf_keys.is_some() {
            return Err("the actor or critic layers are not a Sequential of Linear and activation".into());
        }
        if pi[0] != vf[0] || vf.last() != Some(&1) {
            return Err(format!(
                "an actor {pi:?} and a critic {vf:?} that do not fit: both take the observation, the critic gives one value"
            ));
        }
        Ok(Inferred {
            spec: ArchSpec::ActorCritic(ActorCriticConfig {
                input: vec![pi[0]],
                actions: *pi.last().expect("a chain has sizes"),
                pi_hidden: pi[1..pi.len() - 1].to_vec(),
                vf_hidden: vf[1..vf.len() - 1].to_vec(),
                activation: MlpActivation::Tanh,
                cnn_features: None,
                scale: 1.0,
                layout: ActorCriticLayout::Cleanrl,
                separate_trunks: false,
            }),
            recognised: "a CleanRL ppo.py Agent (actor and critic MLPs)".into(),
            notes: vec!["hidden activation taken as Tanh (CleanRL's ppo.py)".into()],
        })
    })())
}

fn sb3_spec(shapes: &Shapes, info: &Sb3Info) -> Result<Inferred, String> {
    let Some(root) = info.algorithm.online_prefix() else {
        return sb3_actor_critic(shapes, info);
    };
    let head = format!("{root}.{root}");
    let quantiles = info.quantiles.unwrap_or(1);
    let kind = info.algorithm.name();
    let mut notes = Vec::new();
    let (head_sizes, keys) = mlp_chain(shapes, &head)?;
    if keys.is_some() {
        return Err(format!("the {head} layers are not an SB3 create_mlp Sequential"));
    }
    let out = *head_sizes.last().expect("a chain has sizes");
    if out != info.actions * quantiles {
        return Err(format!(
            "the last layer gives {out} outputs, not {} actions x {quantiles} quantiles",
            info.actions
        ));
    }
    let hidden = head_sizes[1..head_sizes.len() - 1].to_vec();
    let fe = format!("{root}.features_extractor");
    let cnn = sequential(shapes, &format!("{fe}.cnn"));
    if !cnn.is_empty() {
        let convs: Vec<&Vec<usize>> = cnn.iter().map(|(_, s)| s).collect();
        let channels = nature_convs(&convs, &format!("{fe}.cnn"))?;
        let linear = sequential(shapes, &format!("{fe}.linear"));
        let [(0, fc)] = linear.as_slice() else {
            return Err(format!("{fe}.linear is not NatureCNN's one Linear layer"));
        };
        let (height, width) = frame(channels, fc[1], Some(info), &mut notes)?;
        let spec = NatureCnnConfig {
            channels,
            height,
            width,
            features: fc[0],
            hidden,
            quantiles,
            actions: info.actions,
            scale: if info.scale_images { 1.0 / 255.0 } else { 1.0 },
            layout: CnnLayout::Sb3,
            prefix: (root != "q_net").then(|| root.to_string()),
        };
        if info.scale_images {
            notes.push("uint8 frames divided by 255, as SB3's normalize_images does".into());
        }
        return Ok(Inferred {
            spec: ArchSpec::NatureCnn(spec),
            recognised: format!("an SB3 {kind} CnnPolicy (NatureCNN)"),
            notes,
        });
    }
    if shapes.keys().any(|k| k.starts_with(&format!("{fe}."))) {
        return Err(format!(
            "its features extractor ({fe}) is neither SB3's FlattenExtractor nor NatureCNN"
        ));
    }
    let flat: usize = info.observation_shape.iter().product();
    if head_sizes[0] != flat {
        return Err(format!(
            "the first layer takes {} inputs but the observation space {:?} has {flat}",
            head_sizes[0], info.observation_shape
        ));
    }
    if info.scale_images {
        return Err(
            "an MlpPolicy on uint8 images (scaled by 1/255 before its first layer) is not supported: \
                    use a CnnPolicy, or normalize_images=False"
                .into(),
        );
    }
    if info.observation_shape.len() != 1 {
        notes.push(format!(
            "observations {:?} are read flattened ({flat} values per row), as SB3's FlattenExtractor reads them",
            info.observation_shape
        ));
    }
    let spec = MlpConfig {
        input: flat,
        hidden,
        actions: info.actions,
        activation: activation_of(Some(info))?,
        prefix: head,
        layers: None,
        quantiles,
    };
    Ok(Inferred {
        spec: ArchSpec::Mlp(spec),
        recognised: format!("an SB3 {kind} MlpPolicy"),
        notes,
    })
}

/// Candidate prefixes of `nn.Sequential`s: every `P` with a `P.<i>.weight`.
fn sequential_prefixes(shapes: &Shapes) -> Vec<String> {
    let mut v: Vec<String> = shapes
        .keys()
        .filter_map(|k| {
            let stem = k.strip_suffix(".weight")?;
            let (p, i) = stem.rsplit_once('.')?;
            i.parse::<usize>().ok().map(|_| p.to_string())
        })
        .collect();
    v.sort();
    v.dedup();
    v
}

fn is_target(prefix: &str) -> bool {
    prefix.to_ascii_lowercase().contains("target")
}

fn cleanrl_cnn(shapes: &Shapes, prefix: &str) -> Option<Result<Inferred, String>> {
    let layers = sequential(shapes, prefix);
    let idx: Vec<usize> = layers.iter().map(|(i, _)| *i).collect();
    if idx != [0, 2, 4, 7, 9] || layers[0].1.len() != 4 {
        return None;
    }
    Some((|| {
        let convs: Vec<&Vec<usize>> = layers[..3].iter().map(|(_, s)| s).collect();
        let channels = nature_convs(&convs, prefix)?;
        let (fc, out) = (&layers[3].1, &layers[4].1);
        chain_sizes(&[fc, out], prefix)?;
        let mut notes =
            vec!["frames divided by 255 inside, as CleanRL's dqn_atari.py QNetwork does".to_string()];
        let (height, width) = frame(channels, fc[1], None, &mut notes)?;
        Ok(Inferred {
            spec: ArchSpec::NatureCnn(NatureCnnConfig {
                channels,
                height,
                width,
                features: fc[0],
                hidden: Vec::new(),
                quantiles: 1,
                actions: out[0],
                scale: 1.0 / 255.0,
                layout: CnnLayout::Cleanrl,
                prefix: (prefix != "network").then(|| prefix.to_string()),
            }),
            recognised: "a CleanRL dqn_atari.py QNetwork (Nature CNN)".into(),
            notes,
        })
    })())
}

/// The Linear chain of a part of a dueling network: a Sequential at
/// `prefix`, or a bare Linear `prefix.weight`.
fn dueling_part(shapes: &Shapes, prefix: &str) -> Result<Vec<usize>, String> {
    match shapes.get(&format!("{prefix}.weight")) {
        Some(w) => chain_sizes(&[w], prefix),
        None => mlp_chain(shapes, prefix).map(|(s, _)| s),
    }
}

fn dueling(shapes: &Shapes) -> Option<Result<Inferred, String>> {
    let has = |p: &str| shapes.keys().any(|k| k.starts_with(&format!("{p}.")));
    if !(has("value") && has("advantage")) {
        return None;
    }
    Some((|| {
        let trunk = if has("trunk") {
            mlp_chain(shapes, "trunk")?.0
        } else {
            Vec::new()
        };
        let value = dueling_part(shapes, "value")?;
        let advantage = dueling_part(shapes, "advantage")?;
        let features = trunk.last().copied().unwrap_or(value[0]);
        if value[0] != features || advantage[0] != features || value.last() != Some(&1) {
            return Err(format!(
                "a dueling network whose parts do not fit: trunk {trunk:?}, value {value:?}, advantage {advantage:?}"
            ));
        }
        Ok(Inferred {
            spec: ArchSpec::Dueling(DuelingConfig {
                input: trunk.first().copied().unwrap_or(features),
                hidden: trunk.get(1..).map(<[usize]>::to_vec).unwrap_or_default(),
                value_hidden: value[1..value.len() - 1].to_vec(),
                advantage_hidden: advantage[1..advantage.len() - 1].to_vec(),
                actions: *advantage.last().expect("a chain has sizes"),
                activation: MlpActivation::Relu,
                trunk_prefix: "trunk".into(),
                value_prefix: "value".into(),
                advantage_prefix: "advantage".into(),
            }),
            recognised: "a dueling network (trunk, value, advantage)".into(),
            notes: vec!["hidden activation taken as ReLU".into()],
        })
    })())
}

fn mlp(sizes: Vec<usize>, prefix: String, layers: Option<Vec<String>>, recognised: String) -> Inferred {
    Inferred {
        spec: ArchSpec::Mlp(MlpConfig {
            input: sizes[0],
            hidden: sizes[1..sizes.len() - 1].to_vec(),
            actions: *sizes.last().expect("a chain has sizes"),
            activation: MlpActivation::Relu,
            prefix,
            layers,
            quantiles: 1,
        }),
        recognised,
        notes: vec!["hidden activation taken as ReLU".into()],
    }
}

/// Top-level Linear attributes (`fc1.weight`, `fc2.weight`, ...), ordered
/// by the number in their names, when they chain.
fn named_linears(shapes: &Shapes) -> Option<Inferred> {
    let mut named: Vec<(String, &Vec<usize>)> = shapes
        .iter()
        .filter_map(|(k, s)| {
            let stem = k.strip_suffix(".weight")?;
            (!stem.contains('.') && s.len() == 2).then(|| (stem.to_string(), s))
        })
        .collect();
    if named.is_empty() {
        return None;
    }
    let number = |s: &str| -> (String, usize) {
        let digits = s.len() - s.trim_end_matches(|c: char| c.is_ascii_digit()).len();
        let (a, b) = s.split_at(s.len() - digits);
        (a.to_string(), b.parse().unwrap_or(0))
    };
    named.sort_by_key(|(n, _)| number(n));
    let sizes = chain_sizes(&named.iter().map(|(_, s)| *s).collect::<Vec<_>>(), "").ok()?;
    let keys: Vec<String> = named.iter().map(|(n, _)| n.clone()).collect();
    let recognised = format!("an MLP of Linear attributes {}", keys.join(", "));
    Some(mlp(sizes, String::new(), Some(keys), recognised))
}

fn plain_spec(shapes: &Shapes) -> Result<Inferred, String> {
    if shapes.keys().any(|k| k == "atoms" || k.ends_with(".atoms")) {
        return Err(
            "a C51 distributional network (an `atoms` buffer): legible serves Q-networks whose outputs are Q-values"
                .into(),
        );
    }
    if let Some(r) = cleanrl_agent(shapes) {
        return r;
    }
    let prefixes = sequential_prefixes(shapes);
    let online: Vec<&String> = prefixes.iter().filter(|p| !is_target(p)).collect();
    let candidates = if online.is_empty() {
        prefixes.iter().collect()
    } else {
        online
    };
    for p in &candidates {
        if let Some(r) = cleanrl_cnn(shapes, p) {
            return r;
        }
        // SB3's policy.pth given on its own, without the archive's data.
        if let Some(root) = p.strip_suffix(".features_extractor.cnn") {
            let algorithm = if root == "quantile_net" {
                Sb3Algorithm::QrDqn
            } else {
                Sb3Algorithm::Dqn
            };
            return sb3_without_data(shapes, root, algorithm);
        }
    }
    if let Some(r) = dueling(shapes) {
        return r;
    }
    let chains: Vec<(String, Vec<usize>, Option<Vec<String>>)> = candidates
        .iter()
        .filter(|p| sequential(shapes, p).iter().all(|(_, s)| s.len() == 2))
        .filter_map(|p| mlp_chain(shapes, p).ok().map(|(s, k)| ((*p).clone(), s, k)))
        .collect();
    match chains.as_slice() {
        [(p, sizes, keys)] => {
            let recognised = if p == "network" {
                "a CleanRL dqn.py QNetwork (an MLP under `network`)".to_string()
            } else if p.ends_with("q_net.q_net") {
                "an SB3 DQN MlpPolicy's q_net".to_string()
            } else {
                format!("an MLP (an nn.Sequential under `{p}`)")
            };
            Ok(mlp(sizes.clone(), p.clone(), keys.clone(), recognised))
        }
        [] => named_linears(shapes).ok_or_else(|| "no chain of Linear layers".to_string()),
        many => Err(format!(
            "several networks: {}; keep one (legible convert --prefix) or give the spec with `prefix`",
            many.iter()
                .map(|(p, _, _)| p.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )),
    }
}

/// An SB3 CnnPolicy state dict without its archive: the frame size solved
/// from the weights, frames taken as uint8 (scaled by 1/255, SB3's default).
fn sb3_without_data(shapes: &Shapes, root: &str, algorithm: Sb3Algorithm) -> Result<Inferred, String> {
    let head = mlp_chain(shapes, &format!("{root}.{root}"))?.0;
    let convs = sequential(shapes, &format!("{root}.features_extractor.cnn"));
    let channels = nature_convs(&convs.iter().map(|(_, s)| s).collect::<Vec<_>>(), root)?;
    let fc = sequential(shapes, &format!("{root}.features_extractor.linear"));
    let [(0, fc)] = fc.as_slice() else {
        return Err(format!(
            "{root}.features_extractor.linear is not NatureCNN's one Linear layer"
        ));
    };
    let mut notes = Vec::new();
    let (h, w) = frame(channels, fc[1], None, &mut notes)?;
    if algorithm == Sb3Algorithm::QrDqn {
        return Err(
            "a QR-DQN state dict without its archive: the quantile count is unknown; load the .zip".into(),
        );
    }
    let info = Sb3Info {
        algorithm,
        observation_shape: vec![channels, h, w],
        observation_dtype: "uint8".into(),
        scale_images: true,
        actions: *head.last().expect("a chain has sizes"),
        net_arch: None,
        activation: None,
        quantiles: None,
        shared_features: true,
    };
    let mut inferred = sb3_spec(shapes, &info)?;
    inferred.notes.splice(0..0, notes);
    Ok(inferred)
}

/// The architecture of the tensors `shapes` (name and shape), given what an
/// SB3 archive says, or an error that says why and lists the tensors.
pub fn infer(shapes: &[(String, Vec<usize>)], sb3: Option<&Sb3Info>) -> Result<Inferred, String> {
    let map: Shapes = shapes.iter().cloned().collect();
    let found = match sb3 {
        Some(info) => sb3_spec(&map, info),
        None => plain_spec(&map),
    };
    found.map_err(|why| {
        const SHOWN: usize = 12;
        let mut list: Vec<String> = shapes
            .iter()
            .take(SHOWN)
            .map(|(n, s)| format!("{n} {s:?}"))
            .collect();
        if shapes.len() > SHOWN {
            list.push(format!("... and {} more", shapes.len() - SHOWN));
        }
        format!(
            "its architecture is not one legible infers (MLP, Nature CNN, dueling): {why}; \
             give it with arch = {{ kind = ..., ... }} (README, \"Safetensors architectures\"); \
             the tensors: {}",
            list.join(", ")
        )
    })
}

/// `spec` as a TOML inline table, `kind` first: what a set file's `arch =`
/// takes.
pub fn inline_toml(spec: &ArchSpec) -> String {
    let Ok(toml::Value::Table(t)) = toml::Value::try_from(spec) else {
        return format!("{spec:?}");
    };
    let mut parts: Vec<String> = Vec::with_capacity(t.len());
    if let Some(k) = t.get("kind") {
        parts.push(format!("kind = {k}"));
    }
    parts.extend(
        t.iter()
            .filter(|(k, _)| *k != "kind")
            .map(|(k, v)| format!("{k} = {v}")),
    );
    format!("{{ {} }}", parts.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shapes(v: &[(&str, &[usize])]) -> Vec<(String, Vec<usize>)> {
        v.iter().map(|(n, s)| (n.to_string(), s.to_vec())).collect()
    }

    #[test]
    fn a_cleanrl_mlp_of_any_depth() {
        let s = shapes(&[
            ("network.0.weight", &[120, 4]),
            ("network.0.bias", &[120]),
            ("network.2.weight", &[84, 120]),
            ("network.2.bias", &[84]),
            ("network.4.weight", &[32, 84]),
            ("network.4.bias", &[32]),
            ("network.6.weight", &[2, 32]),
            ("network.6.bias", &[2]),
        ]);
        let ArchSpec::Mlp(m) = infer(&s, None).unwrap().spec else {
            panic!()
        };
        assert_eq!((m.input, m.hidden, m.actions), (4, vec![120, 84, 32], 2));
    }

    #[test]
    fn the_online_network_over_its_target_and_fc_attributes() {
        let s = shapes(&[
            ("q_net.q_net.0.weight", &[8, 3]),
            ("q_net.q_net.0.bias", &[8]),
            ("q_net.q_net.2.weight", &[5, 8]),
            ("q_net.q_net.2.bias", &[5]),
            ("q_net_target.q_net.0.weight", &[8, 3]),
            ("q_net_target.q_net.0.bias", &[8]),
            ("q_net_target.q_net.2.weight", &[5, 8]),
            ("q_net_target.q_net.2.bias", &[5]),
        ]);
        let ArchSpec::Mlp(m) = infer(&s, None).unwrap().spec else {
            panic!()
        };
        assert_eq!(m.prefix, "q_net.q_net");
        let s = shapes(&[
            ("fc10.weight", &[2, 16]),
            ("fc2.weight", &[16, 16]),
            ("fc1.weight", &[16, 4]),
        ]);
        let ArchSpec::Mlp(m) = infer(&s, None).unwrap().spec else {
            panic!()
        };
        assert_eq!(m.layers.unwrap(), ["fc1", "fc2", "fc10"]);
    }

    #[test]
    fn a_cleanrl_atari_network_is_84_square_and_unknown_tensors_are_listed() {
        let s = shapes(&[
            ("network.0.weight", &[32, 4, 8, 8]),
            ("network.2.weight", &[64, 32, 4, 4]),
            ("network.4.weight", &[64, 64, 3, 3]),
            ("network.7.weight", &[512, 3136]),
            ("network.9.weight", &[6, 512]),
        ]);
        let ArchSpec::NatureCnn(c) = infer(&s, None).unwrap().spec else {
            panic!()
        };
        assert_eq!((c.channels, c.height, c.width, c.actions), (4, 84, 84, 6));
        let e = infer(&shapes(&[("encoder.weight", &[3, 3, 3])]), None).unwrap_err();
        assert!(e.contains("encoder.weight [3, 3, 3]"), "{e}");
        let spec = infer(&shapes(&[("network.0.weight", &[2, 4])]), None)
            .unwrap()
            .spec;
        assert_eq!(
            inline_toml(&spec),
            "{ kind = \"mlp\", actions = 2, activation = \"relu\", hidden = [], input = 4, prefix = \"network\" }"
        );
    }
}
