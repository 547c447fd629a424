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
//! Q-networks; every other algorithm is refused by name.

use std::io::Read;
use std::path::Path;

use serde_json::Value as Json;

use crate::error::{Error, Result};

/// The Q-learning algorithms whose policies legible serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sb3Algorithm {
    /// `stable_baselines3.DQN`: the online network under `q_net`.
    Dqn,
    /// `sb3_contrib.QRDQN`: the online network under `quantile_net`, its
    /// output `[N, n_quantiles, A]`, Q-values the mean over quantiles.
    QrDqn,
}

impl Sb3Algorithm {
    /// The state-dict prefix of the online network (`q_net`,
    /// `quantile_net`); the target network (`*_target`) is not read.
    pub fn online_prefix(self) -> &'static str {
        match self {
            Sb3Algorithm::Dqn => "q_net",
            Sb3Algorithm::QrDqn => "quantile_net",
        }
    }

    /// The name SB3 users know it by: `DQN`, `QR-DQN`.
    pub fn name(self) -> &'static str {
        match self {
            Sb3Algorithm::Dqn => "DQN",
            Sb3Algorithm::QrDqn => "QR-DQN",
        }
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
    /// `policy_kwargs.net_arch`, when given.
    pub net_arch: Option<Vec<usize>>,
    /// `policy_kwargs.activation_fn`'s class name (`ReLU`, `Tanh`), when given.
    pub activation: Option<String>,
    /// QR-DQN's quantiles per action (`n_quantiles`, 200 by default).
    pub quantiles: Option<usize>,
}

/// Whether a zip's entries are an SB3 model archive's.
pub(crate) fn is_sb3(names: &[String]) -> bool {
    names.iter().any(|n| n == "data") && names.iter().any(|n| n == "policy.pth")
}

/// The algorithm named by `policy_class.__module__`
/// (`stable_baselines3.dqn.policies`), or the refusal naming it.
fn algorithm(module: &str) -> std::result::Result<Sb3Algorithm, String> {
    match module {
        "stable_baselines3.dqn.policies" => Ok(Sb3Algorithm::Dqn),
        "sb3_contrib.qrdqn.policies" => Ok(Sb3Algorithm::QrDqn),
        other => {
            let algo = other.split('.').nth(1).unwrap_or(other);
            let named = match algo {
                "common" => "PPO or A2C (an ActorCriticPolicy)".to_string(),
                a => a.to_ascii_uppercase(),
            };
            Err(format!(
                "an SB3 {named} model (policy module {other}): legible serves Q-networks, \
                 the DQN and QR-DQN policies"
            ))
        }
    }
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
    let algorithm = algorithm(module).map_err(|e| Error::convert(path, e))?;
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
        Sb3Algorithm::Dqn => None,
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
        let algorithm = match get("sb3_algorithm")?.as_str() {
            "DQN" => Sb3Algorithm::Dqn,
            "QR-DQN" => Sb3Algorithm::QrDqn,
            _ => return None,
        };
        Some(Sb3Info {
            algorithm,
            observation_shape: list(get("sb3_observation_shape")?)?,
            observation_dtype: get("sb3_observation_dtype")?,
            scale_images: get("sb3_scale_images")? == "true",
            actions: get("sb3_actions")?.parse().ok()?,
            net_arch: get("sb3_net_arch").and_then(list),
            activation: get("sb3_activation"),
            quantiles: get("sb3_quantiles").and_then(|q| q.parse().ok()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn other_algorithms_are_refused_by_name() {
        let e = algorithm("stable_baselines3.common.policies").unwrap_err();
        assert!(e.contains("PPO or A2C"), "{e}");
        let e = algorithm("stable_baselines3.sac.policies").unwrap_err();
        assert!(e.contains("SB3 SAC model"), "{e}");
        assert_eq!(algorithm("sb3_contrib.qrdqn.policies"), Ok(Sb3Algorithm::QrDqn));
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
        };
        let m = info.to_metadata();
        let back = Sb3Info::from_metadata(|k| m.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone()));
        assert_eq!(back, Some(info));
    }
}
