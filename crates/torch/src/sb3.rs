//! Stable-Baselines3 model archives (`model.save("dqn")` -> `dqn.zip`):
//! a zip of `data` (JSON: the algorithm's settings, the observation and
//! action spaces, `policy_kwargs`), `policy.pth` (the policy's state dict,
//! itself a `torch.save` file) and entries legible does not need (the
//! optimizer, `pytorch_variables.pth`, versions).
//!
//! What is read from `data`, without unpickling its base64 cloudpickle
//! fields: `policy_class.__module__` (which algorithm), the readable
//! fields of the spaces (`":type:"`, `_shape`, `dtype`, `n`, `low`,
//! `high`) and of `policy_kwargs` (`net_arch`, `activation_fn`,
//! `normalize_images`, `n_quantiles`). DQN and QR-DQN (sb3-contrib) are
//! Q-networks; PPO and A2C (an `ActorCriticPolicy`, told apart by PPO's
//! `clip_range`) are actor-critic policies over `Discrete` actions (`Box`
//! and `MultiDiscrete` action spaces are refused by name); every other
//! algorithm is refused by name.

use std::io::Read;
use std::path::Path;

use serde_json::Value as Json;

use crate::error::{Error, Result};

/// The algorithms whose policies legible serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sb3Algorithm {
    /// `stable_baselines3.DQN`: the online network under `q_net`.
    Dqn,
    /// `sb3_contrib.QRDQN`: the online network under `quantile_net`, its
    /// output `[N, n_quantiles, A]`, Q-values the mean over quantiles.
    QrDqn,
    /// `stable_baselines3.PPO`: an `ActorCriticPolicy` (features extractor,
    /// `mlp_extractor.policy_net` / `.value_net`, `action_net`, `value_net`).
    Ppo,
    /// `stable_baselines3.A2C`: the same `ActorCriticPolicy` as PPO.
    A2c,
}

impl Sb3Algorithm {
    /// The state-dict prefix of the online network (`q_net`,
    /// `quantile_net`); the target network (`*_target`) is not read. None
    /// for an actor-critic policy, whose whole state dict is the policy.
    pub fn online_prefix(self) -> Option<&'static str> {
        match self {
            Sb3Algorithm::Dqn => Some("q_net"),
            Sb3Algorithm::QrDqn => Some("quantile_net"),
            Sb3Algorithm::Ppo | Sb3Algorithm::A2c => None,
        }
    }

    /// The name SB3 users know it by: `DQN`, `QR-DQN`, `PPO`, `A2C`.
    pub fn name(self) -> &'static str {
        match self {
            Sb3Algorithm::Dqn => "DQN",
            Sb3Algorithm::QrDqn => "QR-DQN",
            Sb3Algorithm::Ppo => "PPO",
            Sb3Algorithm::A2c => "A2C",
        }
    }

    /// Whether its policy is an actor-critic one (logits and a value head)
    /// rather than a Q-network.
    pub fn is_actor_critic(self) -> bool {
        matches!(self, Sb3Algorithm::Ppo | Sb3Algorithm::A2c)
    }

    fn from_name(name: &str) -> Option<Sb3Algorithm> {
        [
            Sb3Algorithm::Dqn,
            Sb3Algorithm::QrDqn,
            Sb3Algorithm::Ppo,
            Sb3Algorithm::A2c,
        ]
        .into_iter()
        .find(|a| a.name() == name)
    }
}

/// What an SB3 archive says about the network, beside its weights.
#[derive(Debug, Clone, PartialEq)]
pub struct Sb3Info {
    /// DQN or QR-DQN.
    pub algorithm: Sb3Algorithm,
    /// The observation space's shape as the policy sees it (an image
    /// space channel-first: SB3 transposed it with `VecTransposeImage`).
    pub observation_shape: Vec<usize>,
    /// The observation space's dtype (`float32`, `uint8`).
    pub observation_dtype: String,
    /// Whether SB3 divides the observations by 255 before the network: a
    /// `uint8` image space (3-D, bounds 0 and 255) with `normalize_images`.
    pub scale_images: bool,
    /// `n` of the `Discrete` action space.
    pub actions: usize,
    /// `policy_kwargs.net_arch`, when given as a list (an actor-critic
    /// policy's `dict(pi=[..], vf=[..])` is read from the weights instead).
    pub net_arch: Option<Vec<usize>>,
    /// `policy_kwargs.activation_fn`'s class name (`ReLU`, `Tanh`), when given.
    pub activation: Option<String>,
    /// QR-DQN's quantiles per action (`n_quantiles`, 200 by default).
    pub quantiles: Option<usize>,
    /// An actor-critic policy's `share_features_extractor` (True by
    /// default): one features extractor for the policy and the value head.
    pub shared_features: bool,
}

/// Whether a zip's entries are an SB3 model archive's.
pub(crate) fn is_sb3(names: &[String]) -> bool {
    names.iter().any(|n| n == "data") && names.iter().any(|n| n == "policy.pth")
}

/// The algorithm named by `policy_class.__module__`
/// (`stable_baselines3.dqn.policies`), or the refusal naming it. SB3's PPO
/// and A2C share `stable_baselines3.common.policies`; PPO's `data` has a
/// `clip_range` (`ppo`).
fn algorithm(module: &str, ppo: bool) -> std::result::Result<Sb3Algorithm, String> {
    match module {
        "stable_baselines3.dqn.policies" => Ok(Sb3Algorithm::Dqn),
        "sb3_contrib.qrdqn.policies" => Ok(Sb3Algorithm::QrDqn),
        "stable_baselines3.common.policies" if ppo => Ok(Sb3Algorithm::Ppo),
        "stable_baselines3.common.policies" => Ok(Sb3Algorithm::A2c),
        other => {
            let algo = other.split('.').nth(1).unwrap_or(other);
            let named = match algo {
                "ppo_recurrent" => "RecurrentPPO".to_string(),
                "ppo_mask" => "MaskablePPO".to_string(),
                a => a.to_ascii_uppercase(),
            };
            Err(format!(
                "an SB3 {named} model (policy module {other}): legible serves the DQN and QR-DQN \
                 Q-networks and the PPO and A2C actor-critic policies"
            ))
        }
    }
}

/// The short name of a gymnasium space's `:type:`
/// (`"<class 'gymnasium.spaces.box.Box'>"` -> `Box`).
fn space_name(t: &str) -> &str {
    t.trim_end_matches("'>").rsplit('.').next().unwrap_or(t)
}

/// A JSON number or a number written as a string (SB3 writes numpy ints
/// as `"2"`).
fn number(v: &Json) -> Option<f64> {
    match v {
        Json::Number(n) => n.as_f64(),
        Json::String(s) => s.trim().parse().ok(),
        _ => None,
    }
}

/// The values of a numpy array's `str()` (`"[0 0 255]"`, `"0.0"`), all of
/// them equal to `want` (ignoring line breaks and spaces).
fn all_equal(v: &Json, want: f64) -> bool {
    let Json::String(s) = v else {
        return number(v) == Some(want);
    };
    let vals: Vec<f64> = s
        .split(|c: char| c == '[' || c == ']' || c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .filter_map(|t| t.parse::<f64>().ok())
        .collect();
    !vals.is_empty() && vals.iter().all(|&x| x == want)
}

/// Parse `data` of the archive at `path`.
pub(crate) fn parse_data(path: &Path, text: &[u8]) -> Result<Sb3Info> {
    let data: Json = serde_json::from_slice(text)
        .map_err(|e| Error::convert(path, format!("its `data` entry is not JSON: {e}")))?;
    let field = |v: &Json, k: &str| v.get(k).cloned().unwrap_or(Json::Null);
    let module = field(&field(&data, "policy_class"), "__module__");
    let module = module.as_str().ok_or_else(|| {
        Error::convert(
            path,
            "its `data` has no policy_class.__module__: which algorithm saved it?",
        )
    })?;
    let algorithm =
        algorithm(module, data.get("clip_range").is_some()).map_err(|e| Error::convert(path, e))?;
    let obs = field(&data, "observation_space");
    let obs_type = field(&obs, ":type:");
    let obs_type = obs_type.as_str().unwrap_or("an unknown space");
    if !obs_type.contains("spaces.box.Box") {
        return Err(Error::convert(
            path,
            format!(
                "its observation space is {obs_type}: legible reads Box observations (arrays), \
                 not Discrete, MultiDiscrete or Dict ones"
            ),
        ));
    }
    let observation_shape: Vec<usize> = field(&obs, "_shape")
        .as_array()
        .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect())
        .ok_or_else(|| Error::convert(path, "its observation space has no readable _shape"))?;
    let observation_dtype = field(&obs, "dtype").as_str().unwrap_or("float32").to_string();
    let act = field(&data, "action_space");
    let act_type = field(&act, ":type:");
    let act_type = act_type.as_str().unwrap_or("an unknown space");
    if !act_type.contains("spaces.discrete.Discrete") {
        let named = space_name(act_type);
        let why = match named {
            "Box" => {
                "continuous actions (a Gaussian policy) have no finite set of actions to be legible over"
            }
            "MultiDiscrete" | "MultiBinary" => {
                "a product of discrete choices is not one action among A (flatten it into a Discrete space)"
            }
            _ => "legible chooses among the n actions of a Discrete space",
        };
        return Err(Error::convert(
            path,
            format!(
                "an SB3 {} model with a {named} action space ({act_type}): {why}; legible serves \
                 Discrete action spaces only",
                algorithm.name()
            ),
        ));
    }
    let actions = number(&field(&act, "n"))
        .filter(|_| act_type.contains("spaces.discrete.Discrete"))
        .filter(|&n| n >= 1.0 && n.fract() == 0.0)
        .ok_or_else(|| {
            Error::convert(
                path,
                format!("its action space is {act_type}, not a Discrete space with n actions"),
            )
        })? as usize;
    let kwargs = field(&data, "policy_kwargs");
    let net_arch = match field(&kwargs, "net_arch") {
        Json::Array(a) => Some(
            a.iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect::<Option<Vec<usize>>>()
                .ok_or_else(|| {
                    Error::convert(path, "policy_kwargs.net_arch is not a list of layer widths")
                })?,
        ),
        Json::Null => None,
        // An actor-critic dict(pi=[..], vf=[..]): read from the weights.
        Json::Object(_) if algorithm.is_actor_critic() => None,
        other => {
            return Err(Error::convert(
                path,
                format!("policy_kwargs.net_arch is {other}, not a list of widths"),
            ))
        }
    };
    // "<class 'torch.nn.modules.activation.Tanh'>" -> "Tanh"
    let activation = field(&kwargs, "activation_fn").as_str().map(|s| {
        s.trim_start_matches("<class '")
            .trim_end_matches("'>")
            .rsplit('.')
            .next()
            .unwrap_or(s)
            .to_string()
    });
    let normalize = field(&kwargs, "normalize_images").as_bool().unwrap_or(true);
    // SB3's is_image_space: 3-D uint8 with bounds 0 and 255.
    let image = observation_shape.len() == 3
        && observation_dtype == "uint8"
        && all_equal(&field(&obs, "low"), 0.0)
        && all_equal(&field(&obs, "high"), 255.0);
    let quantiles = match algorithm {
        Sb3Algorithm::QrDqn => number(&field(&kwargs, "n_quantiles"))
            .or_else(|| number(&field(&data, "n_quantiles")))
            .map(|n| n as usize)
            .or(Some(200)),
        Sb3Algorithm::Dqn | Sb3Algorithm::Ppo | Sb3Algorithm::A2c => None,
    };
    Ok(Sb3Info {
        algorithm,
        observation_shape,
        observation_dtype,
        scale_images: image && normalize,
        actions,
        net_arch,
        activation,
        quantiles,
        shared_features: field(&kwargs, "share_features_extractor")
            .as_bool()
            .unwrap_or(true),
    })
}

/// Read an SB3 archive's `data` and the bytes of its `policy.pth`.
pub(crate) fn read<R: Read + std::io::Seek>(
    path: &Path,
    zip: &mut zip::ZipArchive<R>,
    file_len: u64,
) -> Result<(Sb3Info, Vec<u8>)> {
    let mut entry = |name: &str| -> Result<Vec<u8>> {
        let mut e = zip
            .by_name(name)
            .map_err(|e| Error::convert(path, format!("SB3 archive entry {name}: {e}")))?;
        // A compressed entry may be larger than the file, not absurdly so.
        if e.size() > file_len.saturating_mul(1024) {
            return Err(Error::convert(
                path,
                format!("SB3 archive entry {name} claims {} bytes", e.size()),
            ));
        }
        let mut buf = Vec::new();
        e.read_to_end(&mut buf).map_err(|err| {
            Error::convert(
                path,
                format!("SB3 archive entry {name}: {err} (truncated or corrupt?)"),
            )
        })?;
        Ok(buf)
    };
    let data = entry("data")?;
    let info = parse_data(path, &data)?;
    Ok((info, entry("policy.pth")?))
}

impl Sb3Info {
    /// The facts as string pairs, for a safetensors file's metadata
    /// (`legible convert` writes them; [`Sb3Info::from_metadata`] reads them).
    pub fn to_metadata(&self) -> Vec<(String, String)> {
        let join = |v: &[usize]| v.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(",");
        let mut m = vec![
            ("sb3_algorithm".to_string(), self.algorithm.name().to_string()),
            ("sb3_observation_shape".into(), join(&self.observation_shape)),
            ("sb3_observation_dtype".into(), self.observation_dtype.clone()),
            ("sb3_scale_images".into(), self.scale_images.to_string()),
            ("sb3_actions".into(), self.actions.to_string()),
        ];
        if let Some(a) = &self.net_arch {
            m.push(("sb3_net_arch".into(), join(a)));
        }
        if let Some(a) = &self.activation {
            m.push(("sb3_activation".into(), a.clone()));
        }
        if let Some(q) = self.quantiles {
            m.push(("sb3_quantiles".into(), q.to_string()));
        }
        if !self.shared_features {
            m.push(("sb3_shared_features".into(), "false".into()));
        }
        m
    }

    /// What [`Sb3Info::to_metadata`] wrote, or None when the metadata has
    /// no `sb3_algorithm` (or a malformed field).
    pub fn from_metadata(get: impl Fn(&str) -> Option<String>) -> Option<Sb3Info> {
        let list = |s: String| -> Option<Vec<usize>> {
            if s.is_empty() {
                return Some(Vec::new());
            }
            s.split(',').map(|d| d.parse().ok()).collect()
        };
        let algorithm = Sb3Algorithm::from_name(&get("sb3_algorithm")?)?;
        Some(Sb3Info {
            algorithm,
            observation_shape: list(get("sb3_observation_shape")?)?,
            observation_dtype: get("sb3_observation_dtype")?,
            scale_images: get("sb3_scale_images")? == "true",
            actions: get("sb3_actions")?.parse().ok()?,
            net_arch: get("sb3_net_arch").and_then(list),
            activation: get("sb3_activation"),
            quantiles: get("sb3_quantiles").and_then(|q| q.parse().ok()),
            shared_features: get("sb3_shared_features").is_none_or(|v| v != "false"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn other_algorithms_are_refused_by_name() {
        assert_eq!(
            algorithm("stable_baselines3.common.policies", true),
            Ok(Sb3Algorithm::Ppo)
        );
        assert_eq!(
            algorithm("stable_baselines3.common.policies", false),
            Ok(Sb3Algorithm::A2c)
        );
        let e = algorithm("stable_baselines3.sac.policies", false).unwrap_err();
        assert!(e.contains("SB3 SAC model"), "{e}");
        let e = algorithm("sb3_contrib.ppo_recurrent.policies", true).unwrap_err();
        assert!(e.contains("SB3 RecurrentPPO model"), "{e}");
        assert_eq!(
            algorithm("sb3_contrib.qrdqn.policies", false),
            Ok(Sb3Algorithm::QrDqn)
        );
        assert_eq!(space_name("<class 'gymnasium.spaces.box.Box'>"), "Box");
    }

    #[test]
    fn numpy_bounds_are_read_from_their_str() {
        assert!(all_equal(
            &Json::String("[[[255 255]\n  [255 255]]]".into()),
            255.0
        ));
        assert!(!all_equal(&Json::String("[0 1]".into()), 0.0));
        assert!(all_equal(&Json::String("0".into()), 0.0));
    }

    #[test]
    fn metadata_round_trips() {
        let info = Sb3Info {
            algorithm: Sb3Algorithm::QrDqn,
            observation_shape: vec![4, 36, 36],
            observation_dtype: "uint8".into(),
            scale_images: true,
            actions: 3,
            net_arch: Some(vec![]),
            activation: Some("Tanh".into()),
            quantiles: Some(5),
            shared_features: false,
        };
        let m = info.to_metadata();
        let back = Sb3Info::from_metadata(|k| m.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone()));
        assert_eq!(back, Some(info));
    }
}
