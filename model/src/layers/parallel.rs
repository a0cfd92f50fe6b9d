//! Parallelism across independent queries, where the kernels themselves
//! would only split one small GEMM at a time.

use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;

/// Whether the optimisation `name` is on ([`trackon_kernels::cpu::opt_enabled`]:
/// off when `TRACKON_NO_OPT` lists it). The model's names: `chunks`
/// (query-chunked parallel memory attention, deformable blocks, MSDA and
/// correlation), `last_layer` (only the current token through the last
/// memory block of the query decoder), `pyr_proj` (value projection of
/// pyramid level 0 only, pooled for the others), `silu_par` (DINOv3's
/// SwiGLU gate vectorised on all threads), `fpn_add` (Track-On2's FPN
/// top-down sums without the upsampled maps), `prepack` (the weights of
/// every `MHA_Block` and deformable block packed once at load for the GEMM
/// instead of on every call), `live_rows` (the memory attention's masked
/// slots skipped: no live row reads them), `final_c2` (the extractors of
/// Track-On's last adapter block update only the c2 tokens `f1` reads).
pub use trackon_kernels::cpu::opt_enabled;

/// Calls `f(start, end, inner)` for consecutive ranges of at most `chunk`
/// of `0..n` and returns the results in range order; the ranges run on up
/// to `par.threads()` threads of the current rayon pool, and `inner` is the
/// parallelism each call may use itself (`Par::Seq` then).
pub fn map_chunks<T: Send>(
    par: Par,
    n: usize,
    chunk: usize,
    f: impl Fn(usize, usize, Par) -> T + Sync + Send,
) -> Vec<T> {
    if !opt_enabled("chunks") {
        return vec![f(0, n, par)];
    }
    let chunk = chunk.max(1);
    let nch = n.div_ceil(chunk);
    let range = |c: usize| (c * chunk, ((c + 1) * chunk).min(n));
    #[cfg(feature = "rayon")]
    if par.threads() > 1 && nch > 1 {
        use rayon::prelude::*;
        return (0..nch)
            .into_par_iter()
            .with_max_len(1)
            .map(|c| {
                let (a, b) = range(c);
                f(a, b, Par::Seq)
            })
            .collect();
    }
    let _ = par;
    (0..nch)
        .map(|c| {
            let (a, b) = range(c);
            f(a, b, par)
        })
        .collect()
}

/// Runs `f(q, refs, c, inner)` over chunks of the `nq` queries `q (nq, d)`
/// with their reference points `refs (nq, rl)`, returning the `(nq, d)`
/// rows it gives, chunk after chunk. With `nq` within one chunk (of
/// `chunk_size(par, nq, min, max)`), or chunking switched off, `f` runs
/// once on everything with `par`; otherwise chunks run in parallel, each
/// with `Par::Seq`, or one after the other on one thread: a chunk's
/// working set (a deformable block's `(c, hidden)` FFN layer, its MSDA
/// offsets and samples) stays that of `max` queries, where the re-ranker's
/// 6480 rows at once peaked 24 MiB higher than two threads' chunks
/// (`TRACKON_NO_OPT=seq_chunks`: one call on one thread). Every row takes
/// the same operations either way. `name` prefixes the shape panics.
#[allow(clippy::too_many_arguments)]
pub fn map_query_chunks(
    par: Par,
    q: &[f32],
    nq: usize,
    d: usize,
    refs: &[f32],
    rl: usize,
    (min, max): (usize, usize),
    name: &str,
    f: impl Fn(&[f32], &[f32], usize, Par) -> Buf<f32> + Sync + Send,
) -> Buf<f32> {
    let chunk = chunk_size(par, nq, min, max);
    let one_call = par.threads() == 1 && !opt_enabled("seq_chunks");
    if one_call || nq <= chunk || !opt_enabled("chunks") {
        return f(q, refs, nq, par);
    }
    assert_eq!(q.len(), nq * d, "{name}: query shape");
    assert_eq!(refs.len(), nq * rl, "{name}: reference shape");
    let mut out = Buf::<f32>::zeros(nq * d);
    for_each_rows_mut(par, &mut out, d, chunk, |r0, piece, inner| {
        let c = piece.len() / d;
        let y = f(
            &q[r0 * d..(r0 + c) * d],
            &refs[r0 * rl..(r0 + c) * rl],
            c,
            inner,
        );
        piece.copy_from_slice(&y);
    });
    out
}

/// The chunk size that splits `n` items into about `4·threads` pieces of at
/// least `min` (at most `max`) items.
pub fn chunk_size(par: Par, n: usize, min: usize, max: usize) -> usize {
    n.div_ceil(4 * par.threads())
        .clamp(min.max(1), max.max(min.max(1)))
}

/// Splits `out` into pieces of `rows_per_chunk · row_len` values and calls
/// `f(first_row, piece, inner)` on each, in parallel on up to
/// `par.threads()` threads (`inner` as for [`map_chunks`]).
pub fn for_each_rows_mut<T: Send>(
    par: Par,
    out: &mut [T],
    row_len: usize,
    rows_per_chunk: usize,
    f: impl Fn(usize, &mut [T], Par) + Sync + Send,
) {
    if !opt_enabled("chunks") {
        f(0, out, par);
        return;
    }
    let step = (rows_per_chunk.max(1) * row_len).max(1);
    #[cfg(feature = "rayon")]
    if par.threads() > 1 && out.len() > step {
        use rayon::prelude::*;
        out.par_chunks_mut(step)
            .with_max_len(1)
            .enumerate()
            .for_each(|(c, piece)| f(c * rows_per_chunk.max(1), piece, Par::Seq));
        return;
    }
    let _ = par;
    for (c, piece) in out.chunks_mut(step).enumerate() {
        f(c * rows_per_chunk.max(1), piece, par);
    }
}

/// [`for_each_rows_mut`] over two outputs split alike: chunk `c` gets rows
/// `[c·rows_per_chunk, …)` of `a` (rows of `a_row`) and of `b` (rows of
/// `b_row`), which must hold the same number of rows.
#[allow(clippy::too_many_arguments)]
pub fn for_each_rows_mut2<T: Send, U: Send>(
    par: Par,
    a: &mut [T],
    a_row: usize,
    b: &mut [U],
    b_row: usize,
    rows_per_chunk: usize,
    f: impl Fn(usize, &mut [T], &mut [U], Par) + Sync + Send,
) {
    assert_eq!(
        a.len() * b_row.max(1),
        b.len() * a_row.max(1),
        "for_each_rows_mut2: row counts differ"
    );
    if !opt_enabled("chunks") {
        f(0, a, b, par);
        return;
    }
    let rows = rows_per_chunk.max(1);
    let (sa, sb) = ((rows * a_row).max(1), (rows * b_row).max(1));
    #[cfg(feature = "rayon")]
    if par.threads() > 1 && a.len() > sa {
        use rayon::prelude::*;
        a.par_chunks_mut(sa)
            .zip(b.par_chunks_mut(sb))
            .with_max_len(1)
            .enumerate()
            .for_each(|(c, (pa, pb))| f(c * rows, pa, pb, Par::Seq));
        return;
    }
    let _ = par;
    for (c, (pa, pb)) in a.chunks_mut(sa).zip(b.chunks_mut(sb)).enumerate() {
        f(c * rows, pa, pb, par);
    }
}
