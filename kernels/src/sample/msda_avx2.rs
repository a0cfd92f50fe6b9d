//! AVX2+FMA MSDA sampling core: per (query, head) the bilinear taps of every
//! level and point are gathered first (row offset and weight), then each
//! 32-channel block of the head is accumulated in four ymm registers.

use super::Level;
use crate::scratch::Buf;
use core::arch::x86_64::*;

/// As [`super::msda_sample`] (same arguments and contract).
///
/// # Safety
/// AVX2 and FMA must be available. Slices are bounds-checked where taps are
/// formed (a tap row beyond `value` panics before any unchecked load).
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn msda_sample(
    value: &[f32],
    levels: &[Level],
    heads: usize,
    dh: usize,
    points: usize,
    nq: usize,
    loc: &[f32],
    attn: &[f32],
    out: &mut [f32],
) {
    let nl = levels.len();
    let ld = heads * dh;
    // Taps of one query, all heads: (offset of the tap's head block in
    // `value`, weight), head `hd` owning `taps[ends[hd-1]..ends[hd]]`. Two
    // buffers: the next query's taps are formed (and their rows prefetched)
    // before the current query is accumulated, hiding the gather latency.
    // Pooled scratch with room for every tap (4 per item), so pushes never
    // reallocate.
    let per_head = nl * points;
    let cap = heads * per_head * 4;
    let mut taps = [Taps::with_capacity(cap), Taps::with_capacity(cap)];
    let mut ends = [Buf::<usize>::zeros(heads), Buf::<usize>::zeros(heads)];
    // Item j of a query (its items are contiguous in `loc` / `attn`, head
    // by head): head j / per_head, level (j % per_head) / points. Groups of
    // 8 run over the query's items across head boundaries, so that heads
    // with fewer than 8 items (the adapter's extractor: 1 level × 4 points)
    // are formed 8 lanes at a time too; each head's taps stay in item order
    // (switch `msda_form_flat`; off, groups stay inside a head).
    let flat = crate::cpu::opt_enabled("msda_form_flat");
    let form = |q: usize, taps: &mut Taps, ends: &mut [usize]| {
        taps.clear();
        if per_head == 0 {
            ends.fill(0);
            return;
        }
        let total = heads * per_head;
        let base = q * total;
        let mut j = 0;
        while j < total {
            // head, level, point of item j
            let (hd0, l0, r0) = (j / per_head, (j % per_head) / points, j % points);
            // the group must not cross a head boundary unless `flat`
            let room = if flat {
                total - j
            } else {
                (hd0 + 1) * per_head - j
            };
            if room >= 8 {
                let (mut hd, mut l, mut r) = (hd0, l0, r0);
                let mut lv = [levels[0]; 8];
                let mut c0 = [0; 8];
                for k in 0..8 {
                    lv[k] = levels[l];
                    c0[k] = hd * dh;
                    r += 1;
                    if r == points {
                        (l, r) = (l + 1, 0);
                        if l == nl {
                            (hd, l) = (hd + 1, 0);
                        }
                    }
                }
                let mut after = [0; 8];
                // SAFETY: items base + j .. base + j + 8 exist in loc / attn
                // (bounds checked on the slices inside).
                unsafe {
                    form8(
                        value,
                        ld,
                        c0,
                        dh,
                        lv,
                        &loc[2 * (base + j)..2 * (base + j + 8)],
                        &attn[base + j..base + j + 8],
                        taps,
                        &mut after,
                    )
                };
                // heads whose last item fell in the group
                let mut h = hd0;
                while (h + 1) * per_head <= j + 8 {
                    ends[h] = after[(h + 1) * per_head - j - 1];
                    h += 1;
                }
                j += 8;
                continue;
            }
            // fewer than 8 items left (in the head, or in the query)
            let stop = j + room;
            for jj in j..stop {
                let lv = levels[(jj % per_head) / points];
                let i = base + jj;
                let c0 = (jj / per_head) * dh;
                form1(
                    value,
                    ld,
                    c0,
                    dh,
                    lv,
                    loc[2 * i],
                    loc[2 * i + 1],
                    attn[i],
                    taps,
                );
                if (jj + 1) % per_head == 0 {
                    ends[jj / per_head] = taps.len();
                }
            }
            j = stop;
        }
    };
    if nq > 0 {
        let (t0, e0) = (&mut taps[0], &mut ends[0]);
        form(0, t0, e0);
    }
    for q in 0..nq {
        let cur = q % 2;
        if q + 1 < nq {
            let (t, e) = (&mut taps[1 - cur], &mut ends[1 - cur]);
            form(q + 1, t, e);
        }
        for hd in 0..heads {
            let lo = if hd == 0 { 0 } else { ends[cur][hd - 1] };
            let hi = ends[cur][hd];
            let (offs, wts) = (&taps[cur].off[lo..hi], &taps[cur].w[lo..hi]);
            let o = &mut out[q * ld + hd * dh..q * ld + (hd + 1) * dh];
            let mut d0 = 0;
            while d0 + 32 <= dh {
                let mut acc = [_mm256_setzero_ps(); 4];
                for (&off, &w) in offs.iter().zip(wts) {
                    let wv = _mm256_set1_ps(w);
                    for (x, a) in acc.iter_mut().enumerate() {
                        // SAFETY: off + dh ≤ value.len() (asserted) and
                        // d0 + 8x + 8 ≤ dh.
                        *a = _mm256_fmadd_ps(
                            wv,
                            unsafe { _mm256_loadu_ps(value.as_ptr().add(off + d0 + 8 * x)) },
                            *a,
                        );
                    }
                }
                for (x, a) in acc.iter().enumerate() {
                    // SAFETY: d0 + 8x + 8 ≤ dh = o.len().
                    unsafe { _mm256_storeu_ps(o.as_mut_ptr().add(d0 + 8 * x), *a) };
                }
                d0 += 32;
            }
            while d0 + 8 <= dh {
                let mut a = _mm256_setzero_ps();
                for (&off, &w) in offs.iter().zip(wts) {
                    // SAFETY: off + dh ≤ value.len(), d0 + 8 ≤ dh.
                    a = _mm256_fmadd_ps(
                        _mm256_set1_ps(w),
                        unsafe { _mm256_loadu_ps(value.as_ptr().add(off + d0)) },
                        a,
                    );
                }
                // SAFETY: d0 + 8 ≤ dh = o.len().
                unsafe { _mm256_storeu_ps(o.as_mut_ptr().add(d0), a) };
                d0 += 8;
            }
            for (d, od) in o.iter_mut().enumerate().skip(d0) {
                let mut t = 0.0;
                for (&off, &w) in offs.iter().zip(wts) {
                    t += w * value[off + d];
                }
                *od = t;
            }
        }
    }
}

/// Bilinear taps of one (level, point) item at `loc (x, y)` with attention
/// weight `a`, pushing the in-range ones (the scalar twin of [`form8`]'s
/// lanes).
#[allow(clippy::too_many_arguments)]
#[inline]
#[target_feature(enable = "avx2,fma")]
fn form1(
    value: &[f32],
    ld: usize,
    c0: usize,
    dh: usize,
    lv: Level,
    x: f32,
    y: f32,
    a: f32,
    taps: &mut Taps,
) {
    let gx = 2.0 * x - 1.0;
    let gy = 2.0 * y - 1.0;
    let ix = ((gx + 1.0) * lv.w as f32 - 1.0) / 2.0;
    let iy = ((gy + 1.0) * lv.h as f32 - 1.0) / 2.0;
    for (tx, ty, tw) in super::bilinear_taps(ix, iy, lv.w, lv.h)
        .into_iter()
        .flatten()
    {
        let row = lv.start + ty * lv.w + tx;
        push_tap(value, row * ld + c0, dh, tw * a, taps);
    }
}

/// Taps as two parallel pooled lists: offset of the tap's head block in
/// `value`, and weight.
struct Taps {
    off: Buf<usize>,
    w: Buf<f32>,
}

impl Taps {
    fn with_capacity(n: usize) -> Self {
        Self {
            off: Buf::with_capacity(n),
            w: Buf::with_capacity(n),
        }
    }

    fn clear(&mut self) {
        self.off.clear();
        self.w.clear();
    }

    fn len(&self) -> usize {
        self.off.len()
    }
}

/// Records a tap (offset, weight) and prefetches its row.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn push_tap(value: &[f32], off: usize, dh: usize, w: f32, taps: &mut Taps) {
    assert!(off + dh <= value.len(), "msda_sample: tap outside value");
    // SAFETY: off + dh ≤ value.len(); prefetching never faults.
    unsafe {
        let ptr = value.as_ptr().add(off).cast::<i8>();
        _mm_prefetch::<_MM_HINT_T0>(ptr);
        if dh > 16 {
            _mm_prefetch::<_MM_HINT_T0>(ptr.add(64));
        }
    }
    taps.off.push(off);
    taps.w.push(w);
}

/// Bilinear taps of 8 consecutive (level, point) items, item `k` of head
/// block `c0[k]` (its column offset in `value`), formed with 8-lane
/// arithmetic in exactly [`form1`]'s operation order (no contraction),
/// pushing only the in-range taps, item by item; `after[k]` gets the tap
/// count once item `k`'s are pushed.
///
/// # Safety
/// AVX2+FMA must be available; `loc.len() == 16`, `attn.len() == 8`.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn form8(
    value: &[f32],
    ld: usize,
    c0: [usize; 8],
    dh: usize,
    lv: [Level; 8],
    loc: &[f32],
    attn: &[f32],
    taps: &mut Taps,
    after: &mut [usize; 8],
) {
    assert!(loc.len() == 16 && attn.len() == 8);
    let wf: [f32; 8] = core::array::from_fn(|k| lv[k].w as f32);
    let hf: [f32; 8] = core::array::from_fn(|k| lv[k].h as f32);
    // SAFETY: the arrays and slices hold 8 / 16 floats (asserted).
    let (a, b, vw, vh, va) = unsafe {
        (
            _mm256_loadu_ps(loc.as_ptr()),
            _mm256_loadu_ps(loc.as_ptr().add(8)),
            _mm256_loadu_ps(wf.as_ptr()),
            _mm256_loadu_ps(hf.as_ptr()),
            _mm256_loadu_ps(attn.as_ptr()),
        )
    };
    // de-interleave (x, y) pairs: x0 x1 x4 x5 | x2 x3 x6 x7 → x0..x7
    let fix =
        |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(v)));
    let lx = fix(_mm256_shuffle_ps::<0b10_00_10_00>(a, b));
    let ly = fix(_mm256_shuffle_ps::<0b11_01_11_01>(a, b));
    let one = _mm256_set1_ps(1.0);
    let two = _mm256_set1_ps(2.0);
    let to_pix = |l: __m256, size: __m256| {
        let g = _mm256_sub_ps(_mm256_mul_ps(two, l), one);
        _mm256_div_ps(
            _mm256_sub_ps(_mm256_mul_ps(_mm256_add_ps(g, one), size), one),
            two,
        )
    };
    let ix = to_pix(lx, vw);
    let iy = to_pix(ly, vh);
    let x0 = _mm256_floor_ps(ix);
    let y0 = _mm256_floor_ps(iy);
    let fx = _mm256_sub_ps(ix, x0);
    let fy = _mm256_sub_ps(iy, y0);
    let x1 = _mm256_add_ps(x0, one);
    let y1 = _mm256_add_ps(y0, one);
    let gx = _mm256_sub_ps(one, fx);
    let gy = _mm256_sub_ps(one, fy);
    let zero = _mm256_setzero_ps();
    let inx = |t: __m256| {
        _mm256_and_ps(
            _mm256_cmp_ps::<_CMP_GE_OQ>(t, zero),
            _mm256_cmp_ps::<_CMP_LT_OQ>(t, vw),
        )
    };
    let iny = |t: __m256| {
        _mm256_and_ps(
            _mm256_cmp_ps::<_CMP_GE_OQ>(t, zero),
            _mm256_cmp_ps::<_CMP_LT_OQ>(t, vh),
        )
    };
    let (mx0, mx1, my0, my1) = (inx(x0), inx(x1), iny(y0), iny(y1));
    // tap order as the scalar path: (x0,y0) (x1,y0) (x0,y1) (x1,y1)
    let wts = [
        _mm256_mul_ps(_mm256_mul_ps(gx, gy), va),
        _mm256_mul_ps(_mm256_mul_ps(fx, gy), va),
        _mm256_mul_ps(_mm256_mul_ps(gx, fy), va),
        _mm256_mul_ps(_mm256_mul_ps(fx, fy), va),
    ];
    let masks = [
        _mm256_movemask_ps(_mm256_and_ps(mx0, my0)),
        _mm256_movemask_ps(_mm256_and_ps(mx1, my0)),
        _mm256_movemask_ps(_mm256_and_ps(mx0, my1)),
        _mm256_movemask_ps(_mm256_and_ps(mx1, my1)),
    ];
    if masks.iter().all(|&m| m == 0) {
        *after = [taps.len(); 8];
        return;
    }
    let mut w4 = [[0.0f32; 8]; 4];
    let mut xs = [[0.0f32; 8]; 2];
    let mut ys = [[0.0f32; 8]; 2];
    // SAFETY: every destination holds 8 floats.
    unsafe {
        for (d, v) in w4.iter_mut().zip(&wts) {
            _mm256_storeu_ps(d.as_mut_ptr(), *v);
        }
        _mm256_storeu_ps(xs[0].as_mut_ptr(), x0);
        _mm256_storeu_ps(xs[1].as_mut_ptr(), x1);
        _mm256_storeu_ps(ys[0].as_mut_ptr(), y0);
        _mm256_storeu_ps(ys[1].as_mut_ptr(), y1);
    }
    for k in 0..8 {
        let l = lv[k];
        for (t, &m) in masks.iter().enumerate() {
            if m & (1 << k) != 0 {
                let (tx, ty) = (xs[t & 1][k] as usize, ys[t >> 1][k] as usize);
                push_tap(
                    value,
                    (l.start + ty * l.w + tx) * ld + c0[k],
                    dh,
                    w4[t][k],
                    taps,
                );
            }
        }
        after[k] = taps.len();
    }
}
