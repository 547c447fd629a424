//! SB3's `VecNormalize` statistics (`vecnormalize.pkl`, what
//! `env.save(path)` writes beside a model trained inside `VecNormalize`),
//! read without executing the pickle: the observation normalisation the
//! policy was trained with.
//!
//! The file is `pickle.dump(vec_normalize)` at protocol 4 or 5: the
//! `VecNormalize` object's `__dict__` with `obs_rms` (a `RunningMeanStd`:
//! `mean`, `var` as numpy arrays, `count`), `epsilon`, `clip_obs` and
//! `norm_obs`. candle's pickle reader (protocol 2) does not take it, so this
//! module has its own small interpreter of the protocol 2-5 opcodes such a
//! file uses. As there, nothing is ever called or imported: a GLOBAL is a
//! name, REDUCE / NEWOBJ / BUILD record what would be called with what, and
//! numpy arrays are read from the bytes `ndarray.__reduce__` writes
//! (`_reconstruct`, then a state of shape, dtype and raw data). Sizes are
//! bounded (the file's length, a nesting depth, a count of values copied
//! out of the memo), so a hostile file is an error, never a large
//! allocation or a deep recursion. Memo entries are copies taken when
//! memoized (what a `VecNormalize`'s layout needs: names, dtypes).
//!
//! [`ObsNormalization::apply`] is `VecNormalize.normalize_obs`:
//! `clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)`, in f64
//! as numpy computes it, then f32.

use std::collections::HashMap;
use std::path::Path;

use crate::error::{Error, Result};

/// The largest `vecnormalize.pkl` read (a real one is a few KiB; its
/// arrays have one value per observation element).
const MAX_FILE: usize = 64 << 20;
/// Deepest nesting of values.
const MAX_DEPTH: u32 = 64;

/// The observation normalisation of a `VecNormalize`.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsNormalization {
    /// `obs_rms.mean`, one per observation element (row-major).
    pub mean: Vec<f64>,
    /// `obs_rms.var`, one per observation element.
    pub var: Vec<f64>,
    /// The shape of `obs_rms.mean`: the observation's.
    pub shape: Vec<usize>,
    /// Added to the variance before its square root.
    pub epsilon: f64,
    /// Normalised observations are clipped to `[-clip_obs, clip_obs]`.
    pub clip_obs: f64,
    /// Whether observations are normalised at all (`norm_obs`); false: the
    /// statistics are ignored.
    pub norm_obs: bool,
}

impl ObsNormalization {
    /// Normalise `obs` in place: rows of `mean.len()` values each
    /// (`normalize_obs`, computed in f64). Nothing when `!norm_obs`.
    pub fn apply(&self, obs: &mut [f32]) {
        if !self.norm_obs || self.mean.is_empty() {
            return;
        }
        let scale: Vec<f64> = self.var.iter().map(|v| 1.0 / (v + self.epsilon).sqrt()).collect();
        for row in obs.chunks_exact_mut(self.mean.len()) {
            for ((x, m), s) in row.iter_mut().zip(&self.mean).zip(&scale) {
                // numpy: (obs - mean) / sqrt(var + eps), then clip.
                let y = (*x as f64 - m) * s;
                *x = y.clamp(-self.clip_obs, self.clip_obs) as f32;
            }
        }
    }
}

/// A pickled value, as far as this reader needs it.
#[derive(Debug, Clone)]
enum Py {
    Mark,
    None,
    Bool(bool),
    Int(i64),
    /// An integer past 64 bits, its value not kept.
    BigInt,
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Node>),
    List(Vec<Node>),
    Dict(Vec<(Node, Node)>),
    /// `module.name`, never imported.
    Global(String),
    /// A call recorded, never made: `callable(*args)` (REDUCE, NEWOBJ),
    /// with the state BUILD gave it.
    Object {
        callable: Box<Node>,
        args: Vec<Node>,
        state: Option<Box<Node>>,
    },
}

/// A value with its nesting depth and its count of values.
#[derive(Debug, Clone)]
struct Node {
    v: Py,
    depth: u32,
    size: u64,
}

impl Node {
    fn leaf(v: Py) -> Node {
        Node { v, depth: 1, size: 1 }
    }

    fn of(v: Py, children: &[&Node]) -> std::result::Result<Node, String> {
        let depth = 1 + children.iter().map(|c| c.depth).max().unwrap_or(0);
        if depth > MAX_DEPTH {
            return Err(format!("values nested deeper than {MAX_DEPTH}"));
        }
        let size = 1 + children.iter().map(|c| c.size).sum::<u64>();
        Ok(Node { v, depth, size })
    }

    /// Account for `items` about to be appended to this list or dict: its
    /// depth and count of values, refused past `MAX_DEPTH`.
    fn grow(&mut self, items: &[Node]) -> std::result::Result<(), String> {
        let depth = items
            .iter()
            .map(|i| i.depth + 1)
            .max()
            .unwrap_or(0)
            .max(self.depth);
        if depth > MAX_DEPTH {
            return Err(format!("values nested deeper than {MAX_DEPTH}"));
        }
        self.size += items.iter().map(|i| i.size).sum::<u64>();
        self.depth = depth;
        Ok(())
    }
}

struct Vm<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Node>,
    memo: HashMap<u32, Node>,
    copied: u64,
}

impl<'a> Vm<'a> {
    fn take(&mut self, n: usize) -> std::result::Result<&'a [u8], String> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        let end = end.ok_or_else(|| format!("the pickle is truncated at byte {}", self.pos))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> std::result::Result<u8, String> {
        Ok(self.take(1)?[0])
    }

    fn le(&mut self, n: usize) -> std::result::Result<u64, String> {
        let b = self.take(n)?;
        Ok(b.iter().rev().fold(0u64, |a, &x| (a << 8) | x as u64))
    }

    fn len(&mut self, n: usize) -> std::result::Result<usize, String> {
        let l = self.le(n)?;
        if l > (self.data.len() - self.pos) as u64 {
            return Err(format!(
                "a value at byte {} claims {l} bytes, past the file's end",
                self.pos
            ));
        }
        Ok(l as usize)
    }

    fn pop(&mut self) -> std::result::Result<Node, String> {
        match self.stack.pop() {
            Some(Node { v: Py::Mark, .. }) | None => Err(format!("a stack underflow at byte {}", self.pos)),
            Some(n) => Ok(n),
        }
    }

    /// The items above the topmost MARK, and the MARK popped.
    fn pop_mark(&mut self) -> std::result::Result<Vec<Node>, String> {
        let at = self
            .stack
            .iter()
            .rposition(|n| matches!(n.v, Py::Mark))
            .ok_or_else(|| format!("no MARK for the opcode at byte {}", self.pos))?;
        let items = self.stack.split_off(at + 1);
        self.stack.pop();
        Ok(items)
    }

    fn push(&mut self, v: Py, children: Vec<Node>) -> std::result::Result<(), String> {
        let refs: Vec<&Node> = children.iter().collect();
        let n = Node::of(Py::None, &refs)?;
        let v = match v {
            Py::Tuple(_) => Py::Tuple(children),
            Py::List(_) => Py::List(children),
            other => other,
        };
        self.stack.push(Node { v, ..n });
        Ok(())
    }

    fn text(b: &[u8]) -> std::result::Result<String, String> {
        String::from_utf8(b.to_vec()).map_err(|_| "a string that is not UTF-8".to_string())
    }

    fn top_mut(&mut self) -> std::result::Result<&mut Node, String> {
        self.stack
            .last_mut()
            .ok_or_else(|| "a stack underflow".to_string())
    }

    fn run(mut self) -> std::result::Result<Node, String> {
        loop {
            let at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let p = self.u8()?;
                    if !(2..=5).contains(&p) {
                        return Err(format!("pickle protocol {p}"));
                    }
                }
                0x95 => {
                    self.le(8)?;
                }
                b'.' => return self.pop(),
                b'(' => self.stack.push(Node::leaf(Py::Mark)),
                b'N' => self.stack.push(Node::leaf(Py::None)),
                0x88 => self.stack.push(Node::leaf(Py::Bool(true))),
                0x89 => self.stack.push(Node::leaf(Py::Bool(false))),
                b'K' => {
                    let v = self.le(1)? as i64;
                    self.stack.push(Node::leaf(Py::Int(v)));
                }
                b'M' => {
                    let v = self.le(2)? as i64;
                    self.stack.push(Node::leaf(Py::Int(v)));
                }
                b'J' => {
                    let v = self.le(4)? as u32 as i32 as i64;
                    self.stack.push(Node::leaf(Py::Int(v)));
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    if n > 8 {
                        // A 128-bit random generator state, say: kept unread.
                        self.stack.push(Node::leaf(Py::BigInt));
                        continue;
                    }
                    let mut v: i64 = b.iter().rev().fold(0i64, |a, &x| (a << 8) | x as i64);
                    if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                        v -= 1i64 << (8 * n);
                    }
                    self.stack.push(Node::leaf(Py::Int(v)));
                }
                b'G' => {
                    let b = self.take(8)?;
                    let v = f64::from_be_bytes(b.try_into().expect("8 bytes"));
                    self.stack.push(Node::leaf(Py::Float(v)));
                }
                0x8c | b'X' | 0x8d => {
                    let n = match op {
                        0x8c => self.len(1)?,
                        b'X' => self.len(4)?,
                        _ => self.len(8)?,
                    };
                    let s = Self::text(self.take(n)?)?;
                    self.stack.push(Node::leaf(Py::Str(s)));
                }
                b'C' | b'B' | 0x8e => {
                    let n = match op {
                        b'C' => self.len(1)?,
                        b'B' => self.len(4)?,
                        _ => self.len(8)?,
                    };
                    let b = self.take(n)?.to_vec();
                    self.stack.push(Node::leaf(Py::Bytes(b)));
                }
                b'c' => {
                    let rest = &self.data[self.pos..];
                    let mut lines = rest.splitn(3, |&b| b == b'\n');
                    let (m, n) = (lines.next().unwrap_or(&[]), lines.next().unwrap_or(&[]));
                    let name = format!("{}.{}", Self::text(m)?, Self::text(n)?);
                    self.take(m.len() + n.len() + 2)?;
                    self.stack.push(Node::leaf(Py::Global(name)));
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Py::Str(m), Py::Str(n)) = (module.v, name.v) else {
                        return Err(format!(
                            "a STACK_GLOBAL at byte {at} of values that are not names"
                        ));
                    };
                    self.stack.push(Node::leaf(Py::Global(format!("{m}.{n}"))));
                }
                0x94 => {
                    let top = self.stack.last().cloned().ok_or("MEMOIZE on an empty stack")?;
                    let k = self.memo.len() as u32;
                    self.memo.insert(k, top);
                }
                b'q' | b'r' => {
                    let k = if op == b'q' { self.le(1)? } else { self.le(4)? } as u32;
                    let top = self.stack.last().cloned().ok_or("BINPUT on an empty stack")?;
                    self.memo.insert(k, top);
                }
                b'h' | b'j' => {
                    let k = if op == b'h' { self.le(1)? } else { self.le(4)? } as u32;
                    let v = self
                        .memo
                        .get(&k)
                        .cloned()
                        .ok_or_else(|| format!("memo {k} was never set"))?;
                    self.copied += v.size;
                    if self.copied > 1 << 22 {
                        return Err("the memo is copied out more than 4M times".into());
                    }
                    self.stack.push(v);
                }
                b')' => self.stack.push(Node::leaf(Py::Tuple(Vec::new()))),
                b']' => self.stack.push(Node::leaf(Py::List(Vec::new()))),
                b'}' => self.stack.push(Node::leaf(Py::Dict(Vec::new()))),
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err(format!("a stack underflow at byte {at}"));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    if items.iter().any(|i| matches!(i.v, Py::Mark)) {
                        return Err(format!("a MARK inside TUPLE{n} at byte {at}"));
                    }
                    self.push(Py::Tuple(Vec::new()), items)?;
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Py::Tuple(Vec::new()), items)?;
                }
                b'a' | b'e' => {
                    let items = if op == b'a' {
                        vec![self.pop()?]
                    } else {
                        self.pop_mark()?
                    };
                    let top = self.top_mut()?;
                    top.grow(&items)?;
                    let Py::List(l) = &mut top.v else {
                        return Err(format!(
                            "APPEND(S) at byte {at} onto something that is not a list"
                        ));
                    };
                    l.extend(items);
                }
                b's' | b'u' => {
                    let items = if op == b's' {
                        let v = self.pop()?;
                        let k = self.pop()?;
                        vec![k, v]
                    } else {
                        self.pop_mark()?
                    };
                    if items.len() % 2 != 0 {
                        return Err(format!("SETITEMS at byte {at} with an odd number of values"));
                    }
                    let top = self.top_mut()?;
                    top.grow(&items)?;
                    let Py::Dict(d) = &mut top.v else {
                        return Err(format!(
                            "SETITEM(S) at byte {at} onto something that is not a dict"
                        ));
                    };
                    let mut it = items.into_iter();
                    while let (Some(k), Some(v)) = (it.next(), it.next()) {
                        d.push((k, v));
                    }
                }
                b'R' | 0x81 => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let Py::Tuple(a) = args.v.clone() else {
                        return Err(format!(
                            "REDUCE / NEWOBJ at byte {at} whose arguments are not a tuple"
                        ));
                    };
                    let n = Node::of(Py::None, &[&callable, &args])?;
                    self.stack.push(Node {
                        v: Py::Object {
                            callable: Box::new(callable),
                            args: a,
                            state: None,
                        },
                        ..n
                    });
                }
                b'b' => {
                    let state = self.pop()?;
                    let top = self.top_mut()?;
                    let depth = top.depth.max(state.depth + 1);
                    if depth > MAX_DEPTH {
                        return Err(format!("values nested deeper than {MAX_DEPTH}"));
                    }
                    top.depth = depth;
                    top.size += state.size;
                    let Py::Object { state: s, .. } = &mut top.v else {
                        return Err(format!("BUILD at byte {at} on something that is not an object"));
                    };
                    *s = Some(Box::new(state));
                }
                other => {
                    return Err(format!(
                        "opcode 0x{other:02x} at byte {at}, which a VecNormalize pickle does not use"
                    ))
                }
            }
            if self.stack.len() > 1 << 20 {
                return Err("more than 1M values on the pickle's stack".into());
            }
        }
    }
}

fn callable_name(n: &Node) -> Option<&str> {
    match &n.v {
        Py::Object { callable, .. } => match &callable.v {
            Py::Global(g) => Some(g),
            _ => None,
        },
        _ => None,
    }
}

fn dict_get<'n>(n: &'n Node, key: &str) -> Option<&'n Node> {
    let Py::Dict(d) = &n.v else { return None };
    d.iter()
        .find(|(k, _)| matches!(&k.v, Py::Str(s) if s == key))
        .map(|(_, v)| v)
}

/// An object's BUILD state.
fn state(n: &Node) -> Option<&Node> {
    match &n.v {
        Py::Object { state, .. } => state.as_deref(),
        _ => None,
    }
}

fn number(n: &Node) -> Option<f64> {
    match n.v {
        Py::Float(x) => Some(x),
        Py::Int(i) => Some(i as f64),
        // A numpy scalar: _reconstruct-free `numpy.core.multiarray.scalar(dtype, bytes)`.
        _ => match (callable_name(n), &n.v) {
            (Some(g), Py::Object { args, .. }) if g.ends_with("multiarray.scalar") => {
                let (dtype, bytes) = (args.first()?, args.get(1)?);
                let Py::Bytes(b) = &bytes.v else { return None };
                floats(dtype, b).ok()?.first().copied()
            }
            _ => None,
        },
    }
}

/// The values of raw bytes of a numpy dtype object (`f8` or `f4`, little-endian).
fn floats(dtype: &Node, raw: &[u8]) -> std::result::Result<Vec<f64>, String> {
    let Py::Object { args, state, .. } = &dtype.v else {
        return Err("an array whose dtype is not a numpy dtype".into());
    };
    let name = match args.first().map(|a| &a.v) {
        Some(Py::Str(s)) => s.as_str(),
        _ => return Err("a numpy dtype without its name".into()),
    };
    let order = state.as_ref().and_then(|s| match &s.v {
        Py::Tuple(t) => t.get(1).and_then(|o| match &o.v {
            Py::Str(s) => Some(s.clone()),
            _ => None,
        }),
        _ => None,
    });
    if order.as_deref() == Some(">") {
        return Err(format!("a big-endian {name} array"));
    }
    match name {
        "f8" => Ok(raw
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect()),
        "f4" => Ok(raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")) as f64)
            .collect()),
        other => Err(format!("an array of dtype {other}, not float64 or float32")),
    }
}

/// A numpy array written by `ndarray.__reduce__`: its shape and values.
fn array(n: &Node, what: &str) -> std::result::Result<(Vec<usize>, Vec<f64>), String> {
    let bad = |why: &str| format!("{what}: {why}");
    if !callable_name(n).is_some_and(|g| g.ends_with("multiarray._reconstruct")) {
        return Err(bad("not a numpy array"));
    }
    let Some(Node { v: Py::Tuple(st), .. }) = state(n) else {
        return Err(bad("a numpy array without its state"));
    };
    let [_, shape, dtype, fortran, data] = st.as_slice() else {
        return Err(bad(
            "a numpy array state that is not (version, shape, dtype, fortran, data)",
        ));
    };
    let Py::Tuple(dims) = &shape.v else {
        return Err(bad("a shape that is not a tuple"));
    };
    let shape: Vec<usize> = dims
        .iter()
        .map(|d| match d.v {
            Py::Int(i) if i >= 0 => Ok(i as usize),
            _ => Err(bad("a shape that is not non-negative integers")),
        })
        .collect::<std::result::Result<_, _>>()?;
    if matches!(fortran.v, Py::Bool(true)) && shape.len() > 1 {
        return Err(bad("a Fortran-ordered array"));
    }
    let Py::Bytes(raw) = &data.v else {
        return Err(bad("an array whose data is not bytes (a pickled object array?)"));
    };
    let values = floats(dtype, raw).map_err(|e| bad(&e))?;
    let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if count != Some(values.len()) || raw.len() % values.len().max(1) != 0 {
        return Err(bad(&format!(
            "shape {shape:?} does not fit its {} bytes",
            raw.len()
        )));
    }
    Ok((shape, values))
}

/// Read `vecnormalize.pkl` at `path`. An [`Error::Convert`] says why for a
/// file that is not a `VecNormalize` pickle, or whose `obs_rms` is not
/// arrays of floats (a `Dict` observation space's per-key statistics
/// included); [`legible_core::Error::Io`] when it cannot be read.
pub fn read_vecnormalize(path: &Path) -> Result<ObsNormalization> {
    let data = legible_core::files::read_regular(path)?;
    let bad = |why: String| Error::convert(path, format!("not a VecNormalize statistics file: {why}"));
    if data.len() > MAX_FILE {
        return Err(bad(format!(
            "{} bytes, more than any VecNormalize writes",
            data.len()
        )));
    }
    let root = Vm {
        data: &data,
        pos: 0,
        stack: Vec::new(),
        memo: HashMap::new(),
        copied: 0,
    }
    .run()
    .map_err(bad)?;
    let class = match &root.v {
        Py::Object { callable, .. } => match &callable.v {
            Py::Global(g) => g.clone(),
            _ => String::new(),
        },
        _ => String::new(),
    };
    if !class.ends_with(".VecNormalize") {
        return Err(bad(format!(
            "the pickled object is {}",
            if class.is_empty() {
                "not an object".into()
            } else {
                class
            }
        )));
    }
    let st = state(&root).ok_or_else(|| bad("the VecNormalize has no state".into()))?;
    let field = |k: &str| dict_get(st, k).ok_or_else(|| bad(format!("its state has no `{k}`")));
    let rms = field("obs_rms")?;
    let rms_state = state(rms)
        .filter(|_| callable_name(rms).is_some_and(|g| g.ends_with("RunningMeanStd")))
        .ok_or_else(|| {
            bad("obs_rms is not one RunningMeanStd (a Dict observation space's per-key statistics are not supported)".into())
        })?;
    let get = |k: &str| dict_get(rms_state, k).ok_or_else(|| bad(format!("obs_rms has no `{k}`")));
    let (shape, mean) = array(get("mean")?, "obs_rms.mean").map_err(bad)?;
    let (vshape, var) = array(get("var")?, "obs_rms.var").map_err(bad)?;
    if vshape != shape {
        return Err(bad(format!(
            "obs_rms.mean is {shape:?} but obs_rms.var is {vshape:?}"
        )));
    }
    if var.iter().any(|v| !(v.is_finite() && *v >= 0.0)) || mean.iter().any(|m| !m.is_finite()) {
        return Err(bad(
            "obs_rms has a negative or non-finite variance, or a non-finite mean".into(),
        ));
    }
    let num = |k: &str| field(k).and_then(|n| number(n).ok_or_else(|| bad(format!("`{k}` is not a number"))));
    let epsilon = num("epsilon")?;
    let clip_obs = num("clip_obs")?;
    if !(epsilon.is_finite() && epsilon >= 0.0) || clip_obs.is_nan() || clip_obs < 0.0 {
        return Err(bad(format!(
            "epsilon {epsilon} or clip_obs {clip_obs} out of range"
        )));
    }
    if var.iter().any(|v| v + epsilon <= 0.0) {
        return Err(bad(
            "a variance plus epsilon of zero: the normalisation divides by it".into(),
        ));
    }
    let norm_obs = match dict_get(st, "norm_obs").map(|n| &n.v) {
        Some(Py::Bool(b)) => *b,
        None => true,
        Some(_) => return Err(bad("`norm_obs` is not a bool".into())),
    };
    Ok(ObsNormalization {
        mean,
        var,
        shape,
        epsilon,
        clip_obs,
        norm_obs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(bytes: &[u8]) -> std::result::Result<Node, String> {
        Vm {
            data: bytes,
            pos: 0,
            stack: Vec::new(),
            memo: HashMap::new(),
            copied: 0,
        }
        .run()
    }

    #[test]
    fn hostile_streams_are_errors() {
        // 100 nested empty tuples: too deep.
        let mut deep = vec![0x80, 4, b')'];
        deep.extend(std::iter::repeat_n(0x85, 100));
        deep.push(b'.');
        assert!(run(&deep).unwrap_err().contains("nested deeper"));
        // A BINBYTES that claims more than the file.
        assert!(run(&[0x80, 4, b'B', 0xff, 0xff, 0xff, 0x7f, b'.'])
            .unwrap_err()
            .contains("past the file's end"));
        // Truncated, an underflow, an unknown opcode.
        assert!(run(&[0x80, 4, b'K']).unwrap_err().contains("truncated"));
        assert!(run(&[0x80, 4, b'R', b'.']).unwrap_err().contains("underflow"));
        assert!(run(&[0x80, 4, b'i', b'.']).unwrap_err().contains("opcode 0x69"));
        // A memo bomb: one list copied out over and over.
        let mut bomb = vec![0x80, 4, b']', 0x94];
        for i in 0..40u8 {
            bomb.extend([b'h', i, b'h', i, 0x86, 0x94]);
        }
        bomb.push(b'.');
        assert!(run(&bomb).unwrap_err().contains("copied out"));
    }

    #[test]
    fn apply_is_normalize_obs() {
        let n = ObsNormalization {
            mean: vec![1.0, -2.0],
            var: vec![4.0, 0.25],
            shape: vec![2],
            epsilon: 0.0,
            clip_obs: 1.5,
            norm_obs: true,
        };
        let mut x = [3.0f32, -2.0, -1.0, 0.0];
        n.apply(&mut x);
        assert_eq!(x, [1.0, 0.0, -1.0, 1.5]);
    }
}
