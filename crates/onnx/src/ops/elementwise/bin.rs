//! The binary elementwise ops by kind: which ONNX op each is, and whether
//! it compares, is logical or is arithmetic. The kernels
//! ([`super::binary`]) and the plan-time folding of shape values
//! ([`super::dims`]) both read it.

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Bin {
    Add,
    Sub,
    Mul,
    Div,
    Pow,
    Max,
    Min,
    Equal,
    Less,
    Greater,
    LessOrEqual,
    GreaterOrEqual,
    And,
    Or,
    Xor,
    PRelu,
    /// `Mod` with `fmod = 0`: the result takes the divisor's sign (Python's
    /// and numpy's `%`).
    Mod,
    /// `Mod` with `fmod = 1`: the result takes the dividend's sign (C's
    /// `fmod`).
    Fmod,
}

impl Bin {
    pub(super) fn of_op(op: &str) -> Option<Bin> {
        Some(match op {
            "Add" => Bin::Add,
            "Sub" => Bin::Sub,
            "Mul" => Bin::Mul,
            "Div" => Bin::Div,
            "Pow" => Bin::Pow,
            "Equal" => Bin::Equal,
            "Less" => Bin::Less,
            "Greater" => Bin::Greater,
            "LessOrEqual" => Bin::LessOrEqual,
            "GreaterOrEqual" => Bin::GreaterOrEqual,
            "And" => Bin::And,
            "Or" => Bin::Or,
            "Xor" => Bin::Xor,
            "PRelu" => Bin::PRelu,
            "Mod" => Bin::Mod,
            _ => return None,
        })
    }

    pub(super) fn is_comparison(self) -> bool {
        matches!(
            self,
            Bin::Equal | Bin::Less | Bin::Greater | Bin::LessOrEqual | Bin::GreaterOrEqual
        )
    }

    pub(super) fn is_logic(self) -> bool {
        matches!(self, Bin::And | Bin::Or | Bin::Xor)
    }

    pub(super) fn is_arith(self) -> bool {
        matches!(
            self,
            Bin::Add | Bin::Sub | Bin::Mul | Bin::Div | Bin::Pow | Bin::Mod | Bin::Fmod
        )
    }
}
