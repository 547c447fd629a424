//! The planner's rewrites of the draft steps, after every node is built
//! and before slots are assigned: a kernel absorbs a neighbour where the
//! result is the same and the work is less. See ARCHITECTURE.md, "The op
//! contract".

use super::{Draft, Fact};
use crate::model::ValueId;
use crate::ops::conv::EmbeddingLookup;
use crate::ops::{Absorb, Rewrite};

/// Who reads and writes each value, built once per pass so that a pass is
/// linear in the number of drafts (a 200,000-node chain once took minutes
/// when every draft searched all the others for its readers). Drafts a pass
/// removes are only marked (`gone`) and dropped at its end, so indices stay
/// valid.
struct Uses {
    /// Per value: the drafts reading it, once per read.
    readers: Vec<Vec<usize>>,
    /// Per value: the draft writing it.
    producer: Vec<Option<usize>>,
    /// Per value: a graph output.
    is_output: Vec<bool>,
    gone: Vec<bool>,
}

impl Uses {
    fn new(drafts: &[Draft], graph_outputs: &[ValueId], n_values: usize) -> Uses {
        let mut readers = vec![Vec::new(); n_values];
        let mut producer = vec![None; n_values];
        for (i, d) in drafts.iter().enumerate() {
            for &v in &d.inputs {
                readers[v].push(i);
            }
            for &v in &d.outputs {
                producer[v] = Some(i);
            }
        }
        let mut is_output = vec![false; n_values];
        for &o in graph_outputs {
            is_output[o] = true;
        }
        Uses {
            readers,
            producer,
            is_output,
            gone: vec![false; drafts.len()],
        }
    }

    /// The draft reading `v`, when exactly one live draft does, once, and
    /// `v` is not a graph output.
    fn only_reader(&self, v: ValueId) -> Option<usize> {
        if self.is_output[v] {
            return None;
        }
        let mut live = self.readers[v].iter().filter(|&&r| !self.gone[r]);
        let r = *live.next()?;
        live.next().is_none().then_some(r)
    }

    /// Remove `i` from the readers of `v`; add `j`.
    fn move_read(&mut self, v: ValueId, i: usize, j: usize) {
        if let Some(k) = self.readers[v].iter().position(|&r| r == i) {
            self.readers[v][k] = j;
        }
    }

    /// Drop the drafts marked gone.
    fn sweep(self, drafts: &mut Vec<Draft>) {
        let mut k = 0;
        drafts.retain(|_| {
            k += 1;
            !self.gone[k - 1]
        });
    }
}

fn n_values(drafts: &[Draft], facts: &[Option<Fact>]) -> usize {
    let most = drafts
        .iter()
        .flat_map(|d| d.inputs.iter().chain(&d.outputs))
        .max()
        .map_or(0, |&v| v + 1);
    most.max(facts.len())
}

/// Let a kernel absorb a constant scale of its input (`x / 255` into the
/// first Conv's weights) when it is the scaled value's only reader.
pub(super) fn fuse_input_scales(drafts: &mut Vec<Draft>, graph_outputs: &[ValueId], facts: &[Option<Fact>]) {
    let mut uses = Uses::new(drafts, graph_outputs, n_values(drafts, facts));
    for i in 0..drafts.len() {
        let Some((x, scale)) = drafts[i].input_scale else {
            continue;
        };
        let v = drafts[i].outputs[0];
        let same_shape = facts[v].as_ref().and_then(|f| f.shape.clone()).is_some()
            && facts[v].as_ref().and_then(|f| f.shape.clone())
                == facts[x].as_ref().and_then(|f| f.shape.clone());
        let Some(j) = uses.only_reader(v).filter(|_| same_shape) else {
            continue;
        };
        if drafts[j].inputs.first() == Some(&v) && drafts[j].kernel.absorb(Absorb::InputScale(scale)) {
            drafts[j].inputs[0] = x;
            drafts[j].op = format!("{}*{}", drafts[i].op, drafts[j].op);
            uses.move_read(x, i, j);
            uses.gone[i] = true;
        }
    }
    uses.sweep(drafts);
}

/// Let producers absorb a following `Add(constant)` and activation when
/// they are its only reader.
pub(super) fn fuse(drafts: &mut Vec<Draft>, graph_outputs: &[ValueId], facts: &[Option<Fact>]) {
    let mut uses = Uses::new(drafts, graph_outputs, n_values(drafts, facts));
    let mut i = 0;
    while i < drafts.len() {
        if uses.gone[i] || drafts[i].outputs.len() != 1 {
            i += 1;
            continue;
        }
        let v = drafts[i].outputs[0];
        let Some(j) = uses.only_reader(v) else {
            i += 1;
            continue;
        };
        // Only absorb what keeps the output's shape: `[N, M] + [1, 1, M]`
        // broadcasts to rank 3 and must stay a separate Add.
        let shape = |id: ValueId| facts[id].as_ref().and_then(|f| f.shape.clone());
        if drafts[j].outputs.len() != 1 || shape(v).is_none() || shape(v) != shape(drafts[j].outputs[0]) {
            i += 1;
            continue;
        }
        let fused = if let Some((_, bias)) = drafts[j].bias_add.clone().filter(|(x, _)| *x == v) {
            drafts[i].kernel.absorb(Absorb::Bias(&bias))
        } else if let Some(act) = drafts[j].activation.filter(|_| drafts[j].inputs.len() == 1) {
            drafts[i].kernel.absorb(Absorb::Activation(act))
        } else {
            false
        };
        if fused {
            uses.gone[j] = true;
            let outputs = std::mem::take(&mut drafts[j].outputs);
            for &o in &outputs {
                uses.producer[o] = Some(i);
            }
            drafts[i].outputs = outputs;
            drafts[i].op = format!("{}+{}", drafts[i].op, drafts[j].op);
            // Try to absorb the next one too (Gemm + Add + Relu).
            continue;
        }
        i += 1;
    }
    uses.sweep(drafts);
}

/// `Log(ReduceSum(Exp(x)))`, each the only reader of the one before, is
/// one `ReduceLogSumExp(x)` (`Absorb::LogOfExpSum`): op by op, the sum
/// `1 + 3e-8` of a LogSoftmax's function expansion rounds to 1 in f32 and
/// its log to 0, a wrong log-probability; the fused form keeps it.
pub(super) fn fuse_log_sum_exp(drafts: &mut Vec<Draft>, graph_outputs: &[ValueId], facts: &[Option<Fact>]) {
    let mut uses = Uses::new(drafts, graph_outputs, n_values(drafts, facts));
    let one_to_one = |d: &Draft, op: &str| d.op == op && d.inputs.len() == 1 && d.outputs.len() == 1;
    for j in 0..drafts.len() {
        if !one_to_one(&drafts[j], "ReduceSum") {
            continue;
        }
        let e = drafts[j].inputs[0];
        let Some(i) = uses.producer[e].filter(|&i| one_to_one(&drafts[i], "Exp") && !uses.gone[i]) else {
            continue;
        };
        if uses.only_reader(e) != Some(j) {
            continue;
        }
        let Some(k) = uses
            .only_reader(drafts[j].outputs[0])
            .filter(|&k| one_to_one(&drafts[k], "Log"))
        else {
            continue;
        };
        if !drafts[j].kernel.absorb(Absorb::LogOfExpSum) {
            continue;
        }
        let x = drafts[i].inputs[0];
        drafts[j].inputs[0] = x;
        uses.move_read(x, i, j);
        let outputs = std::mem::take(&mut drafts[k].outputs);
        for &o in &outputs {
            uses.producer[o] = Some(j);
        }
        drafts[j].outputs = outputs;
        drafts[j].op = "Exp+ReduceSum+Log".to_string();
        uses.gone[i] = true;
        uses.gone[k] = true;
    }
    uses.sweep(drafts);
}

/// Let a producer hand its output on as a channels-last view when every
/// reader is a kernel that reads such a view without a copy (a conv
/// feeding convs, a Transpose from NHWC feeding a conv): the layout change
/// and its copy then disappear between them. Graph outputs stay as they are.
pub(super) fn prefer_channels_last(drafts: &mut [Draft], graph_outputs: &[ValueId], facts: &[Option<Fact>]) {
    let uses = Uses::new(drafts, graph_outputs, n_values(drafts, facts));
    for i in 0..drafts.len() {
        let [v] = drafts[i].outputs[..] else { continue };
        if uses.is_output[v] || uses.readers[v].is_empty() {
            continue;
        }
        let all_prefer = uses.readers[v].iter().all(|&r| {
            let d = &drafts[r];
            d.inputs.first() == Some(&v) && !d.inputs[1..].contains(&v) && d.kernel.info().reads_channels_last
        });
        if all_prefer && drafts[i].kernel.absorb(Absorb::ChannelsLastOutput) {
            drafts[i].op += "[nhwc]";
        }
    }
}

/// `Conv(Transpose[0, 3, 1, 2](Gather(table, cells) [+ offset]))` as one
/// lookup kernel over the integer cells (`ops::conv::embedding`), when the
/// gather, add and transpose have no other reader and the cells' grid size
/// is known. The embedded grid is then never built.
pub(super) fn fuse_embedding_convs(
    drafts: &mut Vec<Draft>,
    graph_outputs: &[ValueId],
    facts: &[Option<Fact>],
) {
    let mut uses = Uses::new(drafts, graph_outputs, n_values(drafts, facts));
    for c in 0..drafts.len() {
        if uses.gone[c] {
            continue;
        }
        if let Some((chain, fused)) = embedding_chain(drafts, &uses, facts, c) {
            let cells = drafts[chain[0]].inputs[0];
            let conv = &mut drafts[c];
            conv.kernel = fused;
            conv.inputs[0] = cells;
            conv.op = format!("Embedding*{}", conv.op);
            // The gather, add and transpose go; the conv reads the cells.
            uses.move_read(cells, chain[0], c);
            for g in chain {
                uses.gone[g] = true;
            }
        }
    }
    uses.sweep(drafts);
}

/// For draft `c`, the drafts `[gather, (add), transpose]` of an embedding
/// chain feeding its input 0, and the fused kernel.
fn embedding_chain(
    drafts: &[Draft],
    uses: &Uses,
    facts: &[Option<Fact>],
    c: usize,
) -> Option<(Vec<usize>, Box<dyn crate::ops::Kernel>)> {
    let read_once = |v: ValueId| uses.only_reader(v).is_some();
    let producer = |v: ValueId| uses.producer[v].filter(|&p| !uses.gone[p]);
    let x = *drafts[c].inputs.first()?;
    if drafts[c].inputs[1..].contains(&x) || !read_once(x) {
        return None;
    }
    let t = producer(x)?;
    if drafts[t].outputs.len() != 1 || drafts[t].kernel.info().permutation? != [0, 3, 1, 2] {
        return None;
    }
    let y = *drafts[t].inputs.first()?;
    if !read_once(y) {
        return None;
    }
    let mut chain = vec![t];
    let shape = |v: ValueId| facts[v].as_ref().and_then(|f| f.shape.clone());
    let (g, offset) = match producer(y)? {
        a if drafts[a].op == "Add" => {
            let (e, offset) = drafts[a].bias_add.clone()?;
            if drafts[a].outputs.len() != 1 || !read_once(e) || shape(e) != shape(y) || shape(e).is_none() {
                return None;
            }
            chain.push(a);
            (producer(e)?, Some(offset))
        }
        g => (g, None),
    };
    let table = drafts[g].kernel.info().embedding_table?;
    if drafts[g].outputs.len() != 1 || drafts[g].inputs.len() != 1 {
        return None;
    }
    let cells = drafts[g].inputs[0];
    let f = facts[cells].as_ref()?;
    let [_, h, w] = f.shape.as_deref()? else {
        return None;
    };
    let (h, w) = (h.as_known()? as usize, w.as_known()? as usize);
    if !f.dtype.is_int() {
        return None;
    }
    let lookup = EmbeddingLookup {
        table: &table,
        offset: offset.as_ref(),
        h,
        w,
    };
    let fused = drafts[c].kernel.rewrite(Rewrite::FromEmbedding(&lookup))?;
    chain.insert(0, g);
    Some((chain, fused))
}
