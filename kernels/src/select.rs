//! Top-k and argmax.

/// Index of the first maximum of `row` (as `torch.argmax`). NaN is never
/// chosen unless every entry is NaN (then 0).
pub fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    let mut bv = f32::NEG_INFINITY;
    for (i, &v) in row.iter().enumerate() {
        if v > bv {
            bv = v;
            best = i;
        }
    }
    best
}

/// The `k = idx.len()` largest entries of `row`, in descending order of
/// value (ties: lower index first), written as indices to `idx`.
pub fn topk_desc(row: &[f32], idx: &mut [usize]) {
    let k = idx.len();
    let mut n = 0usize;
    for (i, &v) in row.iter().enumerate() {
        if n < k {
            let mut j = n;
            while j > 0 && row[idx[j - 1]] < v {
                idx[j] = idx[j - 1];
                j -= 1;
            }
            idx[j] = i;
            n += 1;
        } else if k > 0 && v > row[idx[k - 1]] {
            let mut j = k - 1;
            while j > 0 && row[idx[j - 1]] < v {
                idx[j] = idx[j - 1];
                j -= 1;
            }
            idx[j] = i;
        }
    }
}
