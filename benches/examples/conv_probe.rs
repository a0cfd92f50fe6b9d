//! Best-of-N timing of the dense 3x3 convolutions of the ViT-Adapter's
//! spatial prior module at the official input (384×512) and of Track-On2's
//! FPN, 1 and 2 threads:
//! `cargo run --release -p trackon-benches --example conv_probe [reps]`
//! (compare `TRACKON_NO_OPT=conv_bands` and `TRACKON_NO_OPT=conv_taps`
//! runs, alternately, for the banded and tap-shifted paths' effects).
#![forbid(unsafe_code)]

use trackon_benches::{rand_vec, time};
use trackon_kernels::Par;
use trackon_kernels::conv::{Conv2d, conv2d};

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(7);
    println!("conv (cin→cout, stride, input) | threads | ms | GFLOP/s  (best of {reps})");
    // the SPM's convolutions: stem 3x3/2, 3x3, 3x3, conv2..conv4 3x3/2
    for (cin, cout, stride, h, w) in [
        (3, 64, 2, 384, 512),
        (64, 64, 1, 192, 256),
        (64, 128, 2, 96, 128),
        (128, 256, 2, 48, 64),
        (256, 256, 2, 24, 32),
        // Track-On2's FPN output convolutions at stride 4 (D = 256)
        (256, 256, 1, 96, 128),
    ] {
        let cv = Conv2d {
            cin,
            cout,
            kh: 3,
            kw: 3,
            stride,
            pad: 1,
            groups: 1,
        };
        let (ho, wo) = cv.out_size(h, w);
        let x = rand_vec(cin * h * w, 1);
        let wt = rand_vec(cout * cin * 9, 2);
        let b = rand_vec(cout, 3);
        let mut out = vec![0.0f32; cout * ho * wo];
        let fl = 2.0 * (cout * ho * wo * cin * 9) as f64 / 1e9;
        for (t, par) in [(1, Par::Seq), (2, Par::Rayon(2))] {
            let best = (0..=reps)
                .map(|_| time(|| conv2d(&x, h, w, &cv, &wt, Some(&b), &mut out, par)))
                .fold(f64::INFINITY, f64::min);
            println!(
                "{cin}→{cout}/{stride} {h}x{w} | {t} | {:.2} | {:.1}",
                best * 1e3,
                fl / best
            );
        }
    }
}
