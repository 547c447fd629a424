//! Which dict in a checkpoint is the state dict: the top level, a dotted
//! `--key` path, or one found by looking (preferring the usual names).

use super::value::{is_data_module, Key, TensorRef, Value};

/// Keys that hold the model in common checkpoints, best first.
pub(crate) const PREFERRED_KEYS: &[&str] = &[
    "state_dict",
    "model_state_dict",
    "model",
    "q_network",
    "qnetwork",
    "q_net",
    "policy",
    "policy_state_dict",
    "network",
    "net",
    "params",
    "weights",
];

/// How deep the search for a state dict looks.
const MAX_SEARCH_DEPTH: usize = 6;

/// Call `f` on every tensor under `v`, through nested dicts.
pub(crate) fn each_tensor(v: &Value, f: &mut impl FnMut(&TensorRef)) {
    match v {
        Value::Tensor(t) => f(t),
        Value::Dict(d) => d.iter().for_each(|(_, v)| each_tensor(v, f)),
        _ => {}
    }
}

fn is_metadata(k: &Key, v: &Value) -> bool {
    matches!((k, v), (Key::Str(s), Value::Dict(_)) if s == "_metadata")
}

/// A flat dict of tensors: at least one tensor, no nested dicts (other than
/// PyTorch's `_metadata`, which `state_dict()` attaches).
fn is_state_dict(d: &[(Key, Value)]) -> bool {
    d.iter().any(|(_, v)| matches!(v, Value::Tensor(_)))
        && d.iter()
            .all(|(k, v)| !matches!(v, Value::Dict(_)) || is_metadata(k, v))
}

fn find(v: &Value, path: &mut Vec<Key>, depth: usize, out: &mut Vec<Vec<Key>>) {
    let Value::Dict(d) = v else { return };
    if is_state_dict(d) {
        out.push(path.clone());
        return;
    }
    if depth >= MAX_SEARCH_DEPTH {
        return;
    }
    for (k, child) in d {
        if matches!(child, Value::Dict(_)) && !is_metadata(k, child) {
            path.push(k.clone());
            find(child, path, depth + 1, out);
            path.pop();
        }
    }
}

fn dotted(path: &[Key]) -> String {
    path.iter().map(|k| k.to_string()).collect::<Vec<_>>().join(".")
}

/// Optimizer, scheduler and scaler states hold tensors too; they are never
/// the model. Neither is anything under a non-string key.
fn is_training_state(path: &[Key]) -> bool {
    path.iter().any(|k| match k {
        Key::Other(_) => true,
        Key::Str(s) => {
            let s = s.to_ascii_lowercase();
            s.starts_with("optim")
                || s.contains("optimizer")
                || s.contains("scheduler")
                || s.contains("scaler")
        }
    })
}

fn rank(path: &[Key]) -> Vec<usize> {
    path.iter()
        .map(|k| match k {
            Key::Str(s) => PREFERRED_KEYS
                .iter()
                .position(|p| p == s)
                .unwrap_or(PREFERRED_KEYS.len()),
            Key::Other(_) => PREFERRED_KEYS.len(),
        })
        .collect()
}

/// `a (int), b (dict of 2), ...`: what a dict holds, for error messages.
pub(crate) fn list_keys(d: &[(Key, Value)]) -> String {
    const SHOWN: usize = 16;
    // candle's reader does not keep a dict's order (it reverses each
    // SETITEMS batch): list keys sorted.
    let mut all: Vec<&(Key, Value)> = d.iter().filter(|(k, v)| !is_metadata(k, v)).collect();
    all.sort_by_key(|(k, _)| k.to_string());
    let mut s: Vec<String> = all
        .iter()
        .take(SHOWN)
        .map(|(k, v)| format!("{k} ({})", v.describe()))
        .collect();
    if all.len() > SHOWN {
        s.push(format!("... and {} more", all.len() - SHOWN));
    }
    if s.is_empty() {
        "none".into()
    } else {
        s.join(", ")
    }
}

fn where_(walked: &str) -> String {
    if walked.is_empty() {
        "at the top level".into()
    } else {
        format!("under '{walked}'")
    }
}

/// Follow a dotted path; a dict key may itself contain dots (the longest
/// key that matches wins).
fn resolve<'a>(root: &'a Value, key: &str) -> Result<&'a Value, String> {
    let (mut cur, mut rest, mut walked) = (root, key, String::new());
    while !rest.is_empty() {
        let Value::Dict(d) = cur else {
            let what = if walked.is_empty() {
                "the top-level object".into()
            } else {
                format!("'{walked}'")
            };
            return Err(format!(
                "cannot look up '{rest}': {what} is {}, not a dict",
                cur.describe()
            ));
        };
        let found = d
            .iter()
            .map(|(k, v)| (k.to_string(), v))
            .filter(|(k, _)| rest == k || rest.strip_prefix(k.as_str()).is_some_and(|r| r.starts_with('.')))
            .max_by_key(|(k, _)| k.len());
        let Some((k, v)) = found else {
            return Err(format!(
                "no key '{rest}' {}; keys found: {}",
                where_(&walked),
                list_keys(d)
            ));
        };
        rest = rest[k.len()..].strip_prefix('.').unwrap_or("");
        walked = if walked.is_empty() {
            k
        } else {
            format!("{walked}.{k}")
        };
        cur = v;
    }
    Ok(cur)
}

/// The dict to convert: its dotted key (None for the top level), the value,
/// and a note for the user when it was found by looking.
///
/// With `key`, the dict under that dotted path. Without, the top level if
/// it is a flat dict of tensors, else the one such dict found up to 6 levels
/// down (optimizer, scheduler and scaler states never count), or among
/// several the one under the best-ranked key (`state_dict`,
/// `model_state_dict`, `model`, `q_network`, ...). The error says which
/// keys there are when none or several equally good ones are found.
pub fn select<'a>(
    root: &'a Value,
    key: Option<&str>,
) -> Result<(Option<String>, &'a Value, Option<String>), String> {
    if let Some(key) = key {
        let v = resolve(root, key)?;
        return match v {
            Value::Dict(_) => Ok((Some(key.to_string()), v, None)),
            other => Err(format!("'{key}' is {}, not a dict of tensors", other.describe())),
        };
    }
    let Value::Dict(top) = root else {
        let hint = match root {
            Value::Instance(_) => ": a whole pickled module? save model.state_dict() instead",
            Value::Tensor(_) => ": a single tensor has no name to store it under",
            _ => "",
        };
        return Err(format!(
            "the top-level object is {}, not a dict of tensors{hint}",
            root.describe()
        ));
    };
    let mut found = Vec::new();
    find(root, &mut Vec::new(), 0, &mut found);
    found.sort_by_key(|p| dotted(p));
    if found.iter().any(|p| p.is_empty()) {
        return Ok((None, root, None));
    }
    let (model, training): (Vec<_>, Vec<_>) = found.into_iter().partition(|p| !is_training_state(p));
    let named = |ps: &[Vec<Key>]| {
        ps.iter()
            .map(|p| format!("'{}'", dotted(p)))
            .collect::<Vec<_>>()
            .join(", ")
    };
    match model.len() {
        0 if training.is_empty() => Err(format!(
            "no tensors found; top-level keys found: {}",
            list_keys(top)
        )),
        0 => Err(format!(
            "the only tensors are optimizer or scheduler state ({}); top-level keys found: {}",
            named(&training),
            list_keys(top)
        )),
        1 => {
            let key = dotted(&model[0]);
            let v = resolve(root, &key)?;
            Ok((
                Some(key.clone()),
                v,
                Some(format!("using the state dict under '{key}'")),
            ))
        }
        _ => {
            let ranks: Vec<Vec<usize>> = model.iter().map(|p| rank(p)).collect();
            let best = (0..model.len()).min_by(|&a, &b| ranks[a].cmp(&ranks[b])).unwrap();
            let unique = ranks
                .iter()
                .enumerate()
                .all(|(i, r)| i == best || ranks[best] < *r);
            if !unique || ranks[best].iter().all(|&r| r == PREFERRED_KEYS.len()) {
                return Err(format!(
                    "{} state dicts found: {}; choose one with --key",
                    model.len(),
                    named(&model)
                ));
            }
            let key = dotted(&model[best]);
            let others: Vec<Vec<Key>> = model.iter().filter(|p| dotted(p) != key).cloned().collect();
            let note = format!(
                "using the state dict under '{key}' (also found: {}; choose with --key)",
                named(&others)
            );
            Ok((Some(key.clone()), resolve(root, &key)?, Some(note)))
        }
    }
}

/// Every tensor under `v` with its dotted name, nested dicts flattened.
/// Plain data (numbers, strings) is skipped and listed; a tensor legible
/// cannot read, or pickled code, is an error.
pub fn flatten<'a>(
    v: &'a Value,
    prefix: &str,
    tensors: &mut Vec<(String, &'a TensorRef)>,
    skipped: &mut Vec<String>,
) -> Result<(), String> {
    let Value::Dict(d) = v else { return Ok(()) };
    for (k, child) in d {
        if is_metadata(k, child) {
            continue;
        }
        let name = if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        };
        match child {
            Value::Tensor(t) => tensors.push((name, t)),
            Value::Dict(_) => flatten(child, &name, tensors, skipped)?,
            Value::BadTensor(reason) => return Err(format!("tensor '{name}': {reason}")),
            Value::Call(f) | Value::Instance(f) if !is_data_module(f) => {
                return Err(format!(
                    "'{name}' is {}, not a tensor: legible never runs pickled code and refuses a \
                     state dict that carries it",
                    child.describe()
                ))
            }
            other => skipped.push(format!("{name} ({})", other.describe())),
        }
    }
    Ok(())
}
