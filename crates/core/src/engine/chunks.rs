//! Splitting a batch into cache-sized chunks of rows, run one after
//! another or, with more than one thread allowed, in parallel
//! (`engine::threads::map_parts`). Rows of a Q-network are independent, so
//! chunks give the same Q-values; each layer's output is then still in L2
//! when the next layer reads it (the tunnel net's per-row cost rose 1.7x
//! from 16 rows to 256 unchunked).

use candle_core::{Device, Tensor};

use crate::engine::threads;
use crate::error::{Error, Result};

/// Bytes of the largest per-batch intermediate that a chunk of rows may
/// take (an eighth of a 2 MiB L2: the layer's own buffers, im2col for a
/// convolution, need the rest), but never fewer than `MIN_CHUNK_ROWS`
/// rows, below which per-call costs dominate. `LEGIBLE_CHUNK_BYTES`
/// overrides it (0: never split a batch).
const CHUNK_BYTES: usize = 256 << 10;
const MIN_CHUNK_ROWS: usize = 16;
/// Rows per thread from which a batch is split across threads (and only
/// when each thread's rows are also `threads::min_work_per_thread`
/// multiply-adds, where the network's work per row is known): a
/// CartPole-size MLP takes ~7 us for 32 rows, well above the hand-over,
/// but the 4-64-8 multi-head net ~1 us, and split at batch 64 it took 9.6
/// against 2.4 us.
const MIN_SPLIT_ROWS: usize = 32;

/// Rows per chunk for a network whose largest per-row intermediate takes
/// `row_bytes` bytes: the budget (256 KiB, or `LEGIBLE_CHUNK_BYTES`) over
/// `row_bytes`, at least 16 rows. `usize::MAX` (never split) for `None`
/// or 0 bytes, a zero budget, or a device other than the CPU. What
/// [`forward_in_chunks`] takes as `chunk`.
pub fn chunk_rows(row_bytes: Option<usize>, device: &Device) -> usize {
    static BUDGET: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let budget = *BUDGET.get_or_init(|| {
        std::env::var("LEGIBLE_CHUNK_BYTES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(CHUNK_BYTES)
    });
    match row_bytes {
        Some(b) if b > 0 && budget > 0 && device.is_cpu() => (budget / b).max(MIN_CHUNK_ROWS),
        _ => usize::MAX,
    }
}

/// Run `run` over `states` in chunks of at most `chunk` rows (one call
/// when they fit). Rows of a Q-network are independent, so cache-sized
/// chunks give the same Q-values while each layer's output is still in L2
/// when the next layer reads it.
///
/// With more than one thread allowed (`engine::threads`), the chunks run
/// on several threads at once: they share nothing but the weights. A batch
/// that fits one chunk is split across threads too when each thread gets
/// at least `MIN_SPLIT_ROWS` rows and, if `macs_per_row` (the network's
/// multiply-adds per row) is known, enough work to pay for the hand-over.
pub fn forward_in_chunks<E: From<Error> + Send>(
    states: &Tensor,
    chunk: usize,
    macs_per_row: Option<usize>,
    run: impl Fn(Tensor) -> Result<Tensor, E> + Sync,
) -> Result<Tensor, E> {
    let rows = states.dims().first().copied().unwrap_or(0);
    let chunk = split_chunk(
        rows,
        chunk,
        macs_per_row,
        threads::max_threads(),
        threads::min_work_per_thread(),
    );
    if rows <= chunk {
        return run(states.clone());
    }
    let n_chunks = rows.div_ceil(chunk);
    let size = rows.div_ceil(n_chunks);
    let n_chunks = rows.div_ceil(size);
    // A chunk is at least MIN_CHUNK_ROWS rows of a network big enough to
    // need chunking: always worth a thread.
    let parts = threads::map_parts(n_chunks, usize::MAX, |i| {
        let start = i * size;
        let part = states
            .narrow(0, start, size.min(rows - start))
            .map_err(|e| Error::tensor("splitting the batch", e))?;
        run(part)
    })
    .into_iter()
    .collect::<Result<Vec<_>, E>>()?;
    Ok(Tensor::cat(&parts, 0).map_err(|e| Error::tensor("joining the batch", e))?)
}

/// The chunk [`forward_in_chunks`] runs `rows` rows in: `chunk`, or a
/// thread's share of the batch when `threads` may split it and each gets
/// `MIN_SPLIT_ROWS` rows and, where the work per row is known, `min_work`
/// multiply-adds.
fn split_chunk(
    rows: usize,
    chunk: usize,
    macs_per_row: Option<usize>,
    threads: usize,
    min_work: usize,
) -> usize {
    let per_thread = rows.div_ceil(threads.max(1));
    let worth =
        per_thread >= MIN_SPLIT_ROWS && macs_per_row.is_none_or(|w| w.saturating_mul(per_thread) >= min_work);
    match threads > 1 && worth {
        true => chunk.min(per_thread),
        false => chunk,
    }
}

/// Rows per chunk for a network whose intermediates are not known (the
/// safetensors convolutional architectures): `MIN_CHUNK_ROWS`, the size
/// from which their per-row cost stops falling. 0 in `LEGIBLE_CHUNK_BYTES`
/// turns this off as well.
pub fn conv_chunk_rows(device: &Device) -> usize {
    match chunk_rows(Some(usize::MAX), device) {
        usize::MAX => usize::MAX,
        _ => MIN_CHUNK_ROWS,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_splits_only_when_each_thread_gets_the_rows_and_the_work() {
        let min = 1 << 18;
        // CartPole's 10,728 multiply-adds per row: batch 64 splits on two
        // threads (32 rows, 343 k each), batch 32 does not (16 rows).
        assert_eq!(split_chunk(64, usize::MAX, Some(10_728), 2, min), 32);
        assert_eq!(split_chunk(32, usize::MAX, Some(10_728), 2, min), usize::MAX);
        // The 4-64-8 multi-head net (768 per row): not at batch 64, nor 256.
        assert_eq!(split_chunk(64, usize::MAX, Some(768), 2, min), usize::MAX);
        assert_eq!(split_chunk(256, usize::MAX, Some(768), 2, min), usize::MAX);
        // Work not known: the row rule alone.
        assert_eq!(split_chunk(64, usize::MAX, None, 2, min), 32);
        // One thread, or a cache-sized chunk already smaller.
        assert_eq!(split_chunk(4096, usize::MAX, Some(10_728), 1, min), usize::MAX);
        assert_eq!(split_chunk(4096, 100, Some(10_728), 2, min), 100);
    }
}
