//! GroupNorm and nearest resize (Track-On2's SimpleFPN) against values
//! computed by hand from their PyTorch definitions.

mod common;

use common::{rand_vec, same_bits};
use trackon_kernels::Par;
use trackon_kernels::norm::group_norm_chw;
use trackon_kernels::resize::resize_nearest;

#[test]
fn group_norm_matches_its_definition() {
    // 4 channels, 2 groups, 3 positions
    let x: Vec<f32> = (0..12)
        .map(|i| (i as f32 * 0.7).sin() * 3.0 + i as f32)
        .collect();
    let gamma = [1.0, 2.0, 0.5, -1.0];
    let beta = [0.0, 0.1, -0.2, 0.3];
    let eps = 1e-5f32;
    let mut y = x.clone();
    group_norm_chw(&mut y, 4, 2, &gamma, &beta, eps, Par::Seq);
    for g in 0..2 {
        let v: Vec<f64> = x[g * 6..(g + 1) * 6].iter().map(|&a| a as f64).collect();
        let mean = v.iter().sum::<f64>() / 6.0;
        let var = v.iter().map(|a| (a - mean) * (a - mean)).sum::<f64>() / 6.0;
        for k in 0..6 {
            let ch = g * 2 + k / 3;
            let want = ((v[k] - mean) / (var + eps as f64).sqrt()) as f32 * gamma[ch] + beta[ch];
            let got = y[g * 6 + k];
            assert!(
                (got - want).abs() <= 1e-5,
                "group {g} elem {k}: {got} vs {want}"
            );
        }
    }
    // one group per channel is InstanceNorm: every channel has mean beta
    let mut z = x.clone();
    group_norm_chw(&mut z, 4, 4, &[1.0; 4], &[0.0; 4], eps, Par::Seq);
    for ch in z.chunks_exact(3) {
        let m: f32 = ch.iter().sum::<f32>() / 3.0;
        assert!(m.abs() < 1e-5 && ch.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn group_norm_on_threads_is_bit_identical() {
    // 32 groups of 8 channels, as in the FPN, over 5x7 positions
    let (c, hw) = (256, 35);
    let x = rand_vec(c * hw, 5);
    let gamma: Vec<f32> = (0..c).map(|i| 0.5 + i as f32 / 300.0).collect();
    let beta: Vec<f32> = (0..c).map(|i| i as f32 / 100.0 - 1.0).collect();
    let mut want = x.clone();
    group_norm_chw(&mut want, c, 32, &gamma, &beta, 1e-5, Par::Seq);
    for par in [Par::Rayon(2), Par::Rayon(3)] {
        let mut got = x.clone();
        group_norm_chw(&mut got, c, 32, &gamma, &beta, 1e-5, par);
        assert!(same_bits(&got, &want), "{par:?}");
    }
}

#[test]
fn nearest_resize_repeats_and_floors() {
    // (1, 2, 3) → (1, 4, 6): every pixel doubled
    let x = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let mut out = [0.0f32; 24];
    resize_nearest(&x, 1, 2, 3, 4, 6, &mut out);
    let want = [
        1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0, 5.0, 5.0, 6.0, 6.0,
        4.0, 4.0, 5.0, 5.0, 6.0, 6.0,
    ];
    assert_eq!(out, want);
    // 3 → 5 columns: src = floor(d · 3/5) = 0, 0, 1, 1, 2 (PyTorch "nearest")
    let mut o = [0.0f32; 5];
    resize_nearest(&[10.0, 20.0, 30.0], 1, 1, 3, 1, 5, &mut o);
    assert_eq!(o, [10.0, 10.0, 20.0, 20.0, 30.0]);
}
