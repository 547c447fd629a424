//! The paper's experiments, runnable from the CLI (`legible train ...`,
//! `legible eval ...`).

pub mod tunnel;
