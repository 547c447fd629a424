//! The planner's rewrites of the draft steps, after every node is built
//! and before slots are assigned: a kernel absorbs a neighbour where the
//! result is the same and the work is less. See ARCHITECTURE.md, "The op
//! contract".

use super::{Draft, Fact};
use crate::model::ValueId;
use crate::ops::conv::EmbeddingLookup;
use crate::ops::{Absorb, Rewrite};

/// Let a kernel absorb a constant scale of its input (`x / 255` into the
/// first Conv's weights) when it is the scaled value's only reader.
pub(super) fn fuse_input_scales(drafts: &mut Vec<Draft>, graph_outputs: &[ValueId], facts: &[Option<Fact>]) {
    let mut i = 0;
    while i < drafts.len() {
        let Some((x, scale)) = drafts[i].input_scale else {
            i += 1;
            continue;
        };
        let v = drafts[i].outputs[0];
        let same_shape = facts[v].as_ref().and_then(|f| f.shape.clone()).is_some()
            && facts[v].as_ref().and_then(|f| f.shape.clone())
                == facts[x].as_ref().and_then(|f| f.shape.clone());
        let readers: Vec<usize> = (0..drafts.len())
            .filter(|&j| drafts[j].inputs.contains(&v))
            .collect();
        let fusable = same_shape
            && !graph_outputs.contains(&v)
            && readers.len() == 1
            && drafts[readers[0]].inputs.first() == Some(&v)
            && drafts[readers[0]].inputs.iter().filter(|&&u| u == v).count() == 1;
        if fusable && drafts[readers[0]].kernel.absorb(Absorb::InputScale(scale)) {
            let j = readers[0];
            drafts[j].inputs[0] = x;
            drafts[j].op = format!("{}*{}", drafts[i].op, drafts[j].op);
            drafts.remove(i);
            continue;
        }
        i += 1;
    }
}

/// Let producers absorb a following `Add(constant)` and activation when
/// they are its only reader.
pub(super) fn fuse(drafts: &mut Vec<Draft>, graph_outputs: &[ValueId], facts: &[Option<Fact>]) {
    let readers = |drafts: &[Draft], v: ValueId| -> Vec<usize> {
        drafts
            .iter()
            .enumerate()
            .filter(|(_, d)| d.inputs.contains(&v))
            .map(|(i, _)| i)
            .collect()
    };
    let mut i = 0;
    while i < drafts.len() {
        if drafts[i].outputs.len() != 1 {
            i += 1;
            continue;
        }
        let v = drafts[i].outputs[0];
        if graph_outputs.contains(&v) {
            i += 1;
            continue;
        }
        let r = readers(drafts, v);
        if r.len() != 1 || drafts[r[0]].inputs.iter().filter(|&&x| x == v).count() != 1 {
            i += 1;
            continue;
        }
        let j = r[0];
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
            let absorbed = drafts.remove(j);
            drafts[i].outputs = absorbed.outputs;
            drafts[i].op = format!("{}+{}", drafts[i].op, absorbed.op);
            // Try to absorb the next one too (Gemm + Add + Relu).
            continue;
        }
        i += 1;
    }
}

/// Let a producer hand its output on as a channels-last view when every
/// reader is a kernel that reads such a view without a copy (a conv
/// feeding convs, a Transpose from NHWC feeding a conv): the layout change
/// and its copy then disappear between them. Graph outputs stay as they are.
pub(super) fn prefer_channels_last(drafts: &mut [Draft], graph_outputs: &[ValueId]) {
    for i in 0..drafts.len() {
        let [v] = drafts[i].outputs[..] else { continue };
        if graph_outputs.contains(&v) {
            continue;
        }
        let mut readers = drafts.iter().filter(|d| d.inputs.contains(&v)).peekable();
        if readers.peek().is_none() {
            continue;
        }
        let all_prefer = readers.all(|d| {
            d.inputs.first() == Some(&v) && !d.inputs[1..].contains(&v) && d.kernel.info().reads_channels_last
        });
        if all_prefer && drafts[i].kernel.absorb(Absorb::ChannelsLastOutput) {
            drafts[i].op += "[nhwc]";
        }
    }
}

/// The step that writes `v`, if a draft does.
fn producer(drafts: &[Draft], v: ValueId) -> Option<usize> {
    drafts.iter().position(|d| d.outputs.contains(&v))
}

/// Whether `v` is read by exactly one draft, once, and is not a graph output.
fn read_once(drafts: &[Draft], graph_outputs: &[ValueId], v: ValueId) -> bool {
    !graph_outputs.contains(&v)
        && drafts
            .iter()
            .map(|d| d.inputs.iter().filter(|&&u| u == v).count())
            .sum::<usize>()
            == 1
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
    let mut c = 0;
    while c < drafts.len() {
        match embedding_chain(drafts, graph_outputs, facts, c) {
            Some((chain, fused)) => {
                let cells = drafts[chain[0]].inputs[0];
                let conv = &mut drafts[c];
                conv.kernel = fused;
                conv.inputs[0] = cells;
                conv.op = format!("Embedding*{}", conv.op);
                // Remove the gather, add and transpose (highest index first).
                let mut gone = chain;
                gone.sort_unstable_by(|a, b| b.cmp(a));
                let shift = gone.iter().filter(|&&g| g < c).count();
                for g in gone {
                    drafts.remove(g);
                }
                c = c - shift + 1;
            }
            None => c += 1,
        }
    }
}

/// For draft `c`, the drafts `[gather, (add), transpose]` of an embedding
/// chain feeding its input 0, and the fused kernel.
fn embedding_chain(
    drafts: &[Draft],
    graph_outputs: &[ValueId],
    facts: &[Option<Fact>],
    c: usize,
) -> Option<(Vec<usize>, Box<dyn crate::ops::Kernel>)> {
    let x = *drafts[c].inputs.first()?;
    if drafts[c].inputs[1..].contains(&x) || !read_once(drafts, graph_outputs, x) {
        return None;
    }
    let t = producer(drafts, x)?;
    if drafts[t].outputs.len() != 1 || drafts[t].kernel.info().permutation? != [0, 3, 1, 2] {
        return None;
    }
    let y = *drafts[t].inputs.first()?;
    if !read_once(drafts, graph_outputs, y) {
        return None;
    }
    let mut chain = vec![t];
    let shape = |v: ValueId| facts[v].as_ref().and_then(|f| f.shape.clone());
    let (g, offset) = match producer(drafts, y)? {
        a if drafts[a].op == "Add" => {
            let (e, offset) = drafts[a].bias_add.clone()?;
            if drafts[a].outputs.len() != 1
                || !read_once(drafts, graph_outputs, e)
                || shape(e) != shape(y)
                || shape(e).is_none()
            {
                return None;
            }
            chain.push(a);
            (producer(drafts, e)?, Some(offset))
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
