//! What the planner knows about a value before it runs: its dtype, its shape
//! with a symbolic batch dimension, and, for constants and shape arithmetic,
//! its value. This is what lets one plan serve every batch size while shape
//! sub-graphs (`Shape -> Gather -> Concat -> Reshape`, as PyTorch exports
//! `x.view(x.size(0), -1)`) fold away at load time.

use candle_core::{DType, Tensor};

/// One dimension: `coeff * N + offset`, where N is the model's batch size.
/// Known dimensions have `coeff == 0`. Products of two symbolic dims, or
/// inexact divisions, are `Unknown`: the planner then keeps the computation
/// at run time instead of folding it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Dim {
    /// `coeff * N + offset`.
    Affine {
        /// How many times the batch size N counts (0 for a fixed size,
        /// 3 for `[3N, ...]` after a reshape folded three rows per sample).
        coeff: i64,
        /// The constant part: the size itself when `coeff` is 0.
        offset: i64,
    },
    /// Not affine in N, or not known at plan time: only the run-time
    /// tensor has the size.
    Unknown,
}

// Named methods rather than `std::ops` impls: the arithmetic is partial
// (anything non-affine becomes `Unknown`), which operators would hide.
#[allow(clippy::should_implement_trait)]
impl Dim {
    /// A fixed size `n`, whatever the batch.
    pub const fn known(n: i64) -> Self {
        Dim::Affine { coeff: 0, offset: n }
    }

    /// The batch size N itself: what an input's symbolic (or anonymous
    /// axis-0) dimension becomes, printed `N`.
    pub const fn batch() -> Self {
        Dim::Affine { coeff: 1, offset: 0 }
    }

    /// `coeff * N + offset` from checked arithmetic: [`Dim::Unknown`] when
    /// either overflowed, so a hostile shape never wraps to a small size.
    fn affine(coeff: Option<i64>, offset: Option<i64>) -> Dim {
        match (coeff, offset) {
            (Some(coeff), Some(offset)) => Dim::Affine { coeff, offset },
            _ => Dim::Unknown,
        }
    }

    /// The size, when it does not depend on N.
    pub fn as_known(self) -> Option<i64> {
        match self {
            Dim::Affine { coeff: 0, offset } => Some(offset),
            _ => None,
        }
    }

    /// Whether the size is not fixed: it depends on N, or is [`Dim::Unknown`].
    pub fn is_symbolic(self) -> bool {
        !matches!(self, Dim::Affine { coeff: 0, .. })
    }

    /// The value at batch size `n`.
    pub fn eval(self, n: usize) -> Option<i64> {
        match self {
            Dim::Affine { coeff, offset } => coeff
                .checked_mul(i64::try_from(n).ok()?)
                .and_then(|c| c.checked_add(offset)),
            Dim::Unknown => None,
        }
    }

    /// `self + o`; [`Dim::Unknown`] if either is.
    pub fn add(self, o: Dim) -> Dim {
        match (self, o) {
            (Dim::Affine { coeff: a, offset: b }, Dim::Affine { coeff: c, offset: d }) => {
                Dim::affine(a.checked_add(c), b.checked_add(d))
            }
            _ => Dim::Unknown,
        }
    }

    /// `-self`.
    pub fn neg(self) -> Dim {
        match self {
            Dim::Affine { coeff, offset } => Dim::affine(coeff.checked_neg(), offset.checked_neg()),
            Dim::Unknown => Dim::Unknown,
        }
    }

    /// `self - o`; [`Dim::Unknown`] if either is.
    pub fn sub(self, o: Dim) -> Dim {
        self.add(o.neg())
    }

    /// `self * o`, affine when at least one side is fixed; N times N is
    /// [`Dim::Unknown`].
    pub fn mul(self, o: Dim) -> Dim {
        match (self.as_known(), o.as_known()) {
            (Some(a), Some(b)) => Dim::affine(Some(0), a.checked_mul(b)),
            (Some(k), None) => o.scale(k),
            (None, Some(k)) => self.scale(k),
            (None, None) => Dim::Unknown,
        }
    }

    fn scale(self, k: i64) -> Dim {
        match self {
            Dim::Affine { coeff, offset } => Dim::affine(coeff.checked_mul(k), offset.checked_mul(k)),
            Dim::Unknown => Dim::Unknown,
        }
    }

    /// Floor division by a known divisor, kept symbolic only when exact.
    pub fn div(self, o: Dim) -> Dim {
        match (self, o.as_known()) {
            (_, Some(0)) | (Dim::Unknown, _) | (_, None) => Dim::Unknown,
            (Dim::Affine { coeff: 0, offset }, Some(k)) => Dim::affine(Some(0), offset.checked_div_euclid(k)),
            (Dim::Affine { coeff, offset }, Some(k))
                if coeff.checked_rem(k) == Some(0) && offset.checked_rem(k) == Some(0) =>
            {
                Dim::affine(coeff.checked_div(k), offset.checked_div(k))
            }
            _ => Dim::Unknown,
        }
    }
}

impl std::fmt::Display for Dim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Dim::Affine { coeff: 0, offset } => write!(f, "{offset}"),
            Dim::Affine { coeff: 1, offset: 0 } => write!(f, "N"),
            Dim::Affine { coeff, offset: 0 } => write!(f, "{coeff}N"),
            Dim::Affine { coeff, offset } => write!(f, "{coeff}N{offset:+}"),
            Dim::Unknown => write!(f, "?"),
        }
    }
}

/// A shape as messages and `inspect` print it: `[N, 64, 7, 7]`, `[3N, 4]`,
/// `?` for an unknown dimension.
pub fn shape_string(shape: &[Dim]) -> String {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    format!("[{}]", dims.join(", "))
}

/// What is known of a value's contents at plan time.
#[derive(Clone, Debug)]
pub enum Known {
    /// Only dtype and shape.
    Nothing,
    /// A constant tensor (initializers and everything folded from them).
    Const(Tensor),
    /// A 0-D or 1-D i64 tensor whose elements are dimension expressions:
    /// the output of `Shape` and of arithmetic on it.
    Dims(Vec<Dim>),
}

/// A value as the planner sees it.
#[derive(Clone, Debug)]
pub struct Fact {
    /// The value's candle dtype (ONNX's narrower integers are held as I64,
    /// bool as U8).
    pub dtype: DType,
    /// `None` when even the rank is unknown.
    pub shape: Option<Vec<Dim>>,
    /// What is known of its contents.
    pub known: Known,
}

impl Fact {
    /// A value of known rank and (possibly symbolic) shape whose contents
    /// are only known at run time: most kernels' outputs.
    pub fn new(dtype: DType, shape: Vec<Dim>) -> Self {
        Fact {
            dtype,
            shape: Some(shape),
            known: Known::Nothing,
        }
    }

    /// A run-time value of which only the dtype is known, not even the rank.
    pub fn unknown_shape(dtype: DType) -> Self {
        Fact {
            dtype,
            shape: None,
            known: Known::Nothing,
        }
    }

    /// A constant: dtype and (fixed) shape read from `t`, contents
    /// [`Known::Const`].
    pub fn constant(t: Tensor) -> Self {
        let shape = t.dims().iter().map(|&d| Dim::known(d as i64)).collect();
        Fact {
            dtype: t.dtype(),
            shape: Some(shape),
            known: Known::Const(t),
        }
    }

    /// A 1-D i64 value holding dimension expressions (`scalar` makes it 0-D),
    /// the output of `Shape` and of arithmetic on it. When every expression
    /// is fixed it is a plain [`Fact::constant`] instead, so that everything
    /// can fold it.
    pub fn dims(values: Vec<Dim>, scalar: bool) -> Self {
        // Fully known values are plain constants: everything can fold them.
        if values.iter().all(|d| d.as_known().is_some()) {
            let v: Vec<i64> = values
                .iter()
                .map(|d| d.as_known().expect("checked known"))
                .collect();
            let t = if scalar {
                Tensor::new(v[0], &candle_core::Device::Cpu)
            } else {
                Tensor::new(v.as_slice(), &candle_core::Device::Cpu)
            }
            .expect("a host i64 tensor from a vec cannot fail");
            return Fact::constant(t);
        }
        let shape = if scalar {
            vec![]
        } else {
            vec![Dim::known(values.len() as i64)]
        };
        Fact {
            dtype: DType::I64,
            shape: Some(shape),
            known: Known::Dims(values),
        }
    }

    /// The number of axes, when known.
    pub fn rank(&self) -> Option<usize> {
        self.shape.as_ref().map(|s| s.len())
    }

    /// The tensor, when the value is a constant (not for [`Known::Dims`]:
    /// see [`Fact::as_dims`]).
    pub fn as_const(&self) -> Option<&Tensor> {
        match &self.known {
            Known::Const(t) => Some(t),
            _ => None,
        }
    }

    /// The value as dimension expressions, if it is a known 0-D/1-D integer
    /// tensor (constant or symbolic).
    pub fn as_dims(&self) -> Option<Vec<Dim>> {
        match &self.known {
            Known::Dims(d) => Some(d.clone()),
            Known::Const(t) if t.rank() <= 1 && t.dtype() == DType::I64 => {
                let v: Vec<i64> = t.flatten_all().ok()?.to_vec1().ok()?;
                Some(v.into_iter().map(Dim::known).collect())
            }
            _ => None,
        }
    }

    /// Whether the value is 0-D (a scalar), as far as the plan knows.
    pub fn is_scalar_valued(&self) -> bool {
        self.rank() == Some(0)
    }

    /// The shape as concrete sizes, if none is symbolic.
    pub fn known_shape(&self) -> Option<Vec<usize>> {
        self.shape
            .as_ref()?
            .iter()
            .map(|d| d.as_known().and_then(|v| usize::try_from(v).ok()))
            .collect()
    }

    /// The shape as [`shape_string`] prints it, `[?]` when the rank is unknown.
    pub fn shape_string(&self) -> String {
        match &self.shape {
            Some(s) => shape_string(s),
            None => "[?]".to_string(),
        }
    }
}
