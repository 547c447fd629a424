//! Cutting a forward pass into stages, each run over its own chunk size.
//!
//! A batch runs in cache-sized chunks of rows (`engine::chunks`), sized by
//! the largest per-row intermediate: 16 images for the Nature CNN, whose
//! convolutions then keep their activations in L2. Its 3136 x 512 dense
//! layer, though, streams 6.4 MB of weights from memory once per chunk. So
//! the plan is cut where one batch-major tensor is all that passes from one
//! step to the next, and each stage gets a chunk size of its own: more rows
//! for a stage whose weights are past the cache. A cut costs one copy of the
//! tensor crossing it (the chunks are joined), so stages are merged where
//! streaming the weights again costs less than that copy.

use std::ops::Range;

use super::{batch_row_bytes, Plan, Step};
use crate::fact::{Dim, Fact};

/// A step boundary where the only run-time value crossing is one
/// batch-major tensor.
#[derive(Debug, Clone)]
pub(super) struct Cut {
    /// The first step after the cut.
    step: usize,
    slot: usize,
    row_bytes: usize,
}

/// What a step costs per call, for choosing chunk sizes.
#[derive(Debug, Clone, Copy)]
pub(super) struct StepSize {
    /// The largest of its outputs per batch row, when known.
    row_bytes: Option<usize>,
    weight_bytes: usize,
    /// Its multiply-adds per batch row (`KernelInfo::macs_per_output`
    /// times its first output's values per row), when known.
    macs_per_row: Option<usize>,
}

/// One stage of a forward pass: steps `steps`, from the value in slot
/// `input` to the value in slot `output`, over chunks of `chunk` rows.
/// Only [`Plan::stages`] makes them, so [`Plan::run_stage`] can trust them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stage {
    pub(super) steps: Range<usize>,
    pub(super) input: usize,
    pub(super) output: usize,
    chunk: usize,
}

impl Stage {
    /// The plan steps it runs (indices into `Plan::step_times`).
    pub fn steps(&self) -> Range<usize> {
        self.steps.clone()
    }

    /// Rows per chunk.
    pub fn chunk(&self) -> usize {
        self.chunk
    }

    /// Whether `next` starts from the value this stage ends with.
    pub fn feeds(&self, next: &Stage) -> bool {
        self.steps.end == next.steps.start && self.output == next.input
    }
}

/// Weights from which a stage's weights count as streamed from memory on
/// every chunk (1 MiB: what stays in this machine's caches between calls is
/// less; `engine::dense::SPLIT_K_FLOATS` draws the same line).
const STREAMED_WEIGHT_BYTES: usize = legible_core::engine::dense::SPLIT_K_FLOATS * 4;

/// The cuts of a plan's steps. `inputs` are the plan's input slots,
/// `outputs` its output slots.
pub(super) fn find_cuts(
    steps: &[Step],
    inputs: &[usize],
    outputs: &[usize],
    facts: &[Option<Fact>],
) -> Vec<Cut> {
    let n = steps.len();
    // (produced before step, last read at step) per run-time slot.
    let mut life: Vec<Option<(usize, usize)>> = vec![None; facts.len()];
    for &i in inputs {
        life[i] = Some((0, 0));
    }
    for (k, step) in steps.iter().enumerate() {
        for o in step.outputs.iter().flatten() {
            life[*o] = Some((k + 1, k + 1));
        }
        for &i in &step.inputs {
            if let Some((_, last)) = &mut life[i] {
                *last = k;
            }
        }
    }
    for &o in outputs {
        if let Some((_, last)) = &mut life[o] {
            *last = n;
        }
    }
    // Per cut c, how many slots live across it (`from <= c <= last`) and
    // the sum of their ids (the slot itself when there is one): one sweep
    // over difference arrays, linear in steps and slots.
    let mut count = vec![0i64; n + 2];
    let mut ids = vec![0i128; n + 2];
    for (slot, l) in life.iter().enumerate() {
        let Some((from, last)) = *l else { continue };
        let (lo, hi) = (from.max(1), last.min(n.saturating_sub(1)));
        if lo > hi {
            continue;
        }
        count[lo] += 1;
        count[hi + 1] -= 1;
        ids[lo] += slot as i128;
        ids[hi + 1] -= slot as i128;
    }
    let (mut live, mut id_sum) = (0i64, 0i128);
    let mut single = vec![None; n];
    for (c, one) in single.iter_mut().enumerate().skip(1) {
        live += count[c];
        id_sum += ids[c];
        if live == 1 {
            *one = Some(id_sum as usize);
        }
    }
    (1..n)
        .filter_map(|c| {
            let slot = single[c]?;
            let fact = facts[slot].as_ref()?;
            let batch_major = fact.shape.as_ref()?.first() == Some(&Dim::batch());
            let row_bytes = batch_row_bytes(fact).filter(|&b| b > 0)?;
            batch_major.then_some(Cut {
                step: c,
                slot,
                row_bytes,
            })
        })
        .collect()
}

/// Per step, its largest output row and its weights.
pub(super) fn step_sizes(steps: &[Step], facts: &[Option<Fact>]) -> Vec<StepSize> {
    steps
        .iter()
        .map(|s| {
            let info = s.kernel.info();
            let first_row_values = || {
                let fact = s
                    .outputs
                    .first()
                    .copied()
                    .flatten()
                    .and_then(|o| facts[o].as_ref())?;
                Some(batch_row_bytes(fact)? / fact.dtype.size_in_bytes().max(1))
            };
            StepSize {
                row_bytes: s
                    .outputs
                    .iter()
                    .flatten()
                    .filter_map(|&o| facts[o].as_ref().and_then(batch_row_bytes))
                    .max(),
                weight_bytes: info.weight_bytes,
                macs_per_row: match info.macs_per_output {
                    Some(0) => Some(0),
                    Some(per_value) => first_row_values().and_then(|v| v.checked_mul(per_value)),
                    None => None,
                },
            }
        })
        .collect()
}

impl Plan {
    /// The multiply-adds per batch row of plan steps `steps` (all of them:
    /// `0..Plan::step_count()`), where every step's are known: what
    /// `engine::chunks` weighs against a thread hand-over.
    pub fn macs_per_row(&self, steps: Range<usize>) -> Option<usize> {
        self.step_sizes
            .get(steps)?
            .iter()
            .try_fold(0usize, |sum, s| sum.checked_add(s.macs_per_row?))
    }

    /// The stages of a forward pass over `rows` rows of a one-input,
    /// one-output plan, each with its chunk size (at most `rows`):
    /// `chunk_of(row bytes)` rows (a cache-sized chunk, `engine::chunks`),
    /// or, for a stage whose weights are past 1 MiB, enough rows to be as
    /// many bytes as its weights. `None` for other plans.
    pub fn stages(&self, rows: usize, chunk_of: impl Fn(Option<usize>) -> usize) -> Option<Vec<Stage>> {
        let ([input], [output]) = (self.inputs.as_slice(), self.outputs.as_slice()) else {
            return None;
        };
        let super::Source::Slot(output) = output.source else {
            return None;
        };
        let rows = rows.max(1);
        // One stage per run between cuts: (steps, input slot, output slot,
        // input row bytes).
        let mut bounds = vec![(0, input.slot, None)];
        bounds.extend(self.cuts.iter().map(|c| (c.step, c.slot, Some(c.row_bytes))));
        let stages: Vec<Costed> = bounds
            .iter()
            .enumerate()
            .map(|(i, &(start, slot, in_bytes))| {
                let end = bounds.get(i + 1).map_or(self.steps.len(), |b| b.0);
                let sizes = &self.step_sizes[start..end];
                let row_bytes = sizes.iter().filter_map(|s| s.row_bytes).chain(in_bytes).max();
                let weights: usize = sizes.iter().map(|s| s.weight_bytes).sum();
                let streamed = if weights > STREAMED_WEIGHT_BYTES {
                    weights
                } else {
                    0
                };
                let mut chunk = chunk_of(row_bytes);
                if let Some(b) = row_bytes.filter(|&b| b > 0 && streamed > 0) {
                    chunk = chunk.max(streamed / b);
                }
                Costed {
                    stage: Stage {
                        steps: start..end,
                        input: slot,
                        output: bounds.get(i + 1).map_or(output, |b| b.1),
                        chunk: chunk.min(rows),
                    },
                    streamed,
                    row_bytes: row_bytes.unwrap_or(0),
                    in_bytes: in_bytes.unwrap_or(0),
                }
            })
            .collect();
        // Merge neighbours while one chunk size for both costs less memory
        // traffic than copying the tensor between them: the smaller chunk
        // streams the weights again, the larger one spills the other
        // stage's rows from the cache.
        let chunks = |chunk: usize| rows.div_ceil(chunk.max(1));
        let again = |s: &Costed, chunk: usize| s.streamed * (chunks(chunk) - chunks(s.stage.chunk));
        let spill = |s: &Costed, chunk: usize| {
            if chunk > s.stage.chunk {
                rows * s.row_bytes
            } else {
                0
            }
        };
        let merge = |a: &Costed, b: &Costed| {
            let (small, large) = (a.stage.chunk.min(b.stage.chunk), a.stage.chunk.max(b.stage.chunk));
            let cut = rows * b.in_bytes;
            let at_small = again(a, small) + again(b, small);
            let at_large = spill(a, large) + spill(b, large);
            match (at_small <= cut, at_large <= cut) {
                (false, false) => None,
                _ if at_small <= at_large => Some(small),
                _ => Some(large),
            }
        };
        // Merge the first mergeable pair, again and again: a stack does it
        // in one pass, since the pairs left of the top were not mergeable
        // and only the merged stage changed (a plan with 200,000 cuts).
        let mut merged: Vec<Costed> = Vec::with_capacity(stages.len());
        for next in stages {
            merged.push(next);
            while merged.len() >= 2 {
                let k = merged.len();
                let Some(chunk) = merge(&merged[k - 2], &merged[k - 1]) else {
                    break;
                };
                let b = merged.pop().expect("two stages");
                let a = merged.last_mut().expect("two stages");
                a.stage.steps.end = b.stage.steps.end;
                a.stage.output = b.stage.output;
                a.stage.chunk = chunk;
                a.streamed += b.streamed;
                a.row_bytes = a.row_bytes.max(b.row_bytes);
            }
        }
        Some(merged.into_iter().map(|s| s.stage).collect())
    }
}

/// A stage with what its chunk size costs.
struct Costed {
    stage: Stage,
    /// Its weights when past the cache (streamed once per chunk), else 0.
    streamed: usize,
    /// Its largest row, the input's included.
    row_bytes: usize,
    /// Its input's row.
    in_bytes: usize,
}
