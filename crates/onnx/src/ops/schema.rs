//! What the ONNX operator schemas allow, checked for every default-domain
//! node before its builder runs: how many inputs and outputs it may list
//! (optional ones included, omitted ones as empty names), and the opset
//! range the importer implements. A builder reads the inputs it needs and
//! would otherwise let extra ones pass unnoticed.

use std::ops::RangeInclusive;

/// The default-domain opsets the importer accepts (what `legible ops`
/// says): PyTorch exports 9 to 20 by default, SB3 / CleanRL exports commonly
/// 11 to 17, and `opset_version` can ask for anything up to the newest the
/// `onnx` package defines (28 in onnx 1.23). An export names the opset its
/// exporter was asked for, not the newest one its ops need, so refusing past
/// what the fixtures use would refuse working files; what an op's builder
/// does not support (an attribute, a dtype) is still refused by name.
pub const OPSETS: RangeInclusive<i64> = 7..=28;

const ANY: usize = usize::MAX;

/// `(inputs, outputs)` an op of the default domain may list, per the ONNX
/// schemas over [`OPSETS`] (the widest range any of those versions allows);
/// `None` for an op this table does not know (the registry reports it).
pub fn arity(op: &str) -> Option<(RangeInclusive<usize>, RangeInclusive<usize>)> {
    let one = 1..=1;
    Some(match op {
        "Neg" | "Abs" | "Exp" | "Log" | "Sqrt" | "Reciprocal" | "Floor" | "Ceil" | "Round" | "Sign"
        | "Erf" | "Softplus" | "Softsign" | "Elu" | "Selu" | "HardSigmoid" | "HardSwish" | "Gelu"
        | "Celu" | "Mish" | "Not" | "Sin" | "Cos" | "Tan" | "Asin" | "Acos" | "Atan" | "Sinh" | "Cosh"
        | "Asinh" | "Acosh" | "Atanh" | "IsNaN" | "IsInf" | "Relu" | "LeakyRelu" | "Sigmoid" | "Tanh"
        | "Softmax" | "LogSoftmax" | "Hardmax" | "ArgMax" | "ArgMin" | "Cast" | "Flatten"
        | "GlobalAveragePool" | "GlobalMaxPool" | "Identity" | "Shape" | "Size" | "Transpose"
        | "AveragePool" | "ConstantOfShape" => (1..=1, one),
        "Add" | "Sub" | "Mul" | "Div" | "Pow" | "Equal" | "Less" | "Greater" | "LessOrEqual"
        | "GreaterOrEqual" | "And" | "Or" | "Xor" | "PRelu" | "Mod" | "CastLike" | "Expand" | "Gather"
        | "MatMul" => (2..=2, one),
        "Sum" | "Mean" | "Max" | "Min" | "Concat" => (1..=ANY, one),
        "Where" | "Range" | "InstanceNormalization" => (3..=3, one),
        "Clip" => (1..=3, one),
        "Trilu" => (1..=2, one),
        "GatherElements" | "CumSum" => (2..=2, one),
        "ReduceSum" | "ReduceMean" | "ReduceMax" | "ReduceMin" | "ReduceProd" | "ReduceL1" | "ReduceL2"
        | "ReduceSumSquare" | "ReduceLogSumExp" | "Squeeze" | "Unsqueeze" => (1..=2, one),
        // Before opset 5 the target shape was an attribute.
        "Reshape" => (1..=2, one),
        // Before opset 6, `tiles` and `axis` inputs.
        "Tile" => (2..=3, one),
        "Constant" => (0..=0, one),
        "Conv" | "Gemm" => (2..=3, one),
        "Dropout" => (1..=3, 1..=2),
        "MaxPool" => (1..=1, 1..=2),
        "BatchNormalization" => (5..=5, 1..=5),
        "LayerNormalization" => (2..=3, 1..=3),
        // Before opset 11 the pads were an attribute; `axes` from opset 18.
        "Pad" => (1..=4, one),
        // Before opset 10, starts and ends were attributes.
        "Slice" => (1..=5, one),
        "Split" => (1..=2, 1..=ANY),
        "GRU" => (3..=6, 0..=2),
        "LSTM" => (3..=8, 0..=3),
        _ => return None,
    })
}

/// `n` as a range end prints: `2`, `1 to 3`, `at least 1`.
pub fn describe(r: &RangeInclusive<usize>) -> String {
    match (*r.start(), *r.end()) {
        (a, b) if a == b => a.to_string(),
        (a, ANY) => format!("at least {a}"),
        (a, b) => format!("{a} to {b}"),
    }
}
