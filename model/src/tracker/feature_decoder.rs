//! The feature decoder (reference `Token_Decoder`, no norms): three residual
//! ReLU linear layers and a final linear map, `f_t → h_t`.
//!
//! Every token goes through the four layers on its own, so the decoder runs
//! in chunks of [`CHUNK_ROWS`] tokens: each thread takes a band of chunks
//! and carries one chunk at a time through all four layers while its
//! activations (2 × 192 KiB) stay in L2, instead of four whole-map GEMMs
//! and three residual passes that stream 12288 × 256 floats through memory
//! each (`TRACKON_NO_OPT=fd_chunks`: the whole-map path). Bit-identical: a
//! row's products do not depend on the other rows, and chunks are whole
//! tiles of every micro-kernel.

use crate::layers::linear::Linear;
use crate::layers::parallel::opt_enabled;
use crate::tracker::query_decoder::DecoderDims;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::activation::relu;
use trackon_kernels::scratch::Buf;

/// Tokens per chunk of the chunked path: a multiple of every GEMM tile's
/// rows (12, 6, 4), so that chunks split the map where the whole-map GEMM's
/// tiles do.
pub const CHUNK_ROWS: usize = 192;

/// `a = relu(L1 f + f)`, `a = relu(L2 a + a)`, `a = relu(L3 a + a)`,
/// `h = L4 a`, every `L` a `D → D` linear layer (`feature_decoder.linear{1..4}`).
#[derive(Clone, Debug)]
pub struct FeatureDecoder {
    /// `linear1..linear3`, each followed by the residual add and ReLU.
    residual: Vec<Linear>,
    /// `linear4`, the output map.
    out: Linear,
    /// Width `D`.
    dim: usize,
}

impl FeatureDecoder {
    /// Loads `feature_decoder.linear{1..4}.{weight (D, D), bias (D)}`.
    pub fn new(w: &Weights, dims: &DecoderDims) -> Result<Self, WeightError> {
        let d = dims.dim;
        let residual = (1..=3)
            .map(|i| Linear::new(w, &format!("feature_decoder.linear{i}"), d, d))
            .collect::<Result<Vec<_>, _>>()?;
        let out = Linear::new(w, "feature_decoder.linear4", d, d)?;
        Ok(Self::from_layers(residual, out, d))
    }

    /// The decoder from its layers (`D → D` each); the f32 weights are
    /// packed once here (`TRACKON_NO_OPT=prepack`: not), since the chunked
    /// path calls every layer once per chunk.
    pub fn from_layers(mut residual: Vec<Linear>, mut out: Linear, dim: usize) -> Self {
        for l in residual.iter_mut().chain([&mut out]) {
            l.prepack();
        }
        Self { residual, out, dim }
    }

    /// `f (p, D)` tokens → `h (p, D)`.
    pub fn forward(&self, f: &[f32], p: usize, par: Par) -> Buf<f32> {
        // A weight that is not packed (f16 storage, or prepack off) would be
        // unpacked once per chunk: the whole-map path then.
        let packed = self.out.is_prepacked() && self.residual.iter().all(Linear::is_prepacked);
        if packed && opt_enabled("fd_chunks") {
            self.forward_chunked(f, p, par)
        } else {
            self.forward_whole(f, p, par)
        }
    }

    /// [`FeatureDecoder::forward`] chunk by chunk (see the module doc).
    pub fn forward_chunked(&self, f: &[f32], p: usize, par: Par) -> Buf<f32> {
        let d = self.dim;
        assert!(
            f.len() >= p * d,
            "feature decoder: input shorter than (p, D)"
        );
        // (p, D) output
        let mut h = Buf::<f32>::for_overwrite(p * d);
        if p == 0 {
            return h;
        }
        let chunks = p.div_ceil(CHUNK_ROWS);
        let t = par.threads().min(chunks).max(1);
        // rows per band: whole chunks, dealt out evenly
        let band_rows = chunks.div_ceil(t) * CHUNK_ROWS;
        let bands = p.div_ceil(band_rows);
        // two (CHUNK_ROWS, D) activations per band, taken here on the
        // calling thread
        let per = 2 * CHUNK_ROWS * d;
        let mut scratch = Buf::<f32>::scratch(bands * per);
        let job = |band: usize, hb: &mut [f32], sc: &mut [f32]| {
            let (a, y) = sc.split_at_mut(CHUNK_ROWS * d);
            for (c, hc) in hb.chunks_mut(CHUNK_ROWS * d).enumerate() {
                let rows = hc.len() / d;
                let r0 = band * band_rows + c * CHUNK_ROWS;
                let x = &f[r0 * d..(r0 + rows) * d];
                self.chunk(x, rows, &mut a[..rows * d], &mut y[..rows * d], hc);
            }
        };
        par.install(|| {
            trackon_kernels::par::run_bands_scratch_mut(
                &mut h,
                band_rows * d,
                &mut scratch,
                per,
                &job,
            )
        });
        h
    }

    /// One chunk `x (rows, D)` through every layer on this thread, into
    /// `h (rows, D)`; `a` and `y` are `(rows, D)` working space.
    fn chunk(&self, x: &[f32], rows: usize, a: &mut [f32], y: &mut [f32], h: &mut [f32]) {
        // (rows, D) the running activation and the next one
        let (mut cur, mut next) = (a, y);
        for (layer, l) in self.residual.iter().enumerate() {
            let input: &[f32] = if layer == 0 { x } else { cur };
            l.forward(input, rows, next, Par::Seq);
            add_relu(next, input);
            core::mem::swap(&mut cur, &mut next);
        }
        let last: &[f32] = if self.residual.is_empty() { x } else { cur };
        self.out.forward(last, rows, h, Par::Seq);
    }

    /// [`FeatureDecoder::forward`] as four whole-map GEMMs.
    pub fn forward_whole(&self, f: &[f32], p: usize, par: Par) -> Buf<f32> {
        let d = self.dim;
        assert!(
            f.len() >= p * d,
            "feature decoder: input shorter than (p, D)"
        );
        // The first layer reads `f` itself (`TRACKON_NO_OPT=fd_borrow`: a
        // copy of it, as before)
        let borrow = opt_enabled("fd_borrow");
        // (p, D) running activation
        let mut a = if borrow {
            Buf::<f32>::for_overwrite(p * d)
        } else {
            Buf::from_slice(&f[..p * d])
        };
        let mut y = Buf::<f32>::for_overwrite(p * d);
        let t = par.threads();
        let fused = t > 1 && p > 0 && opt_enabled("fd_residual");
        for (layer, l) in self.residual.iter().enumerate() {
            // (p, D) this layer's input
            let x: &[f32] = if layer == 0 && borrow {
                &f[..p * d]
            } else {
                &a
            };
            l.forward(x, p, &mut y, par);
            if fused {
                // y = relu(y + x) in one pass, rows dealt out to the
                // threads (`TRACKON_NO_OPT=fd_residual`: two passes on the
                // calling thread); the same two operations per element
                let band = p.div_ceil(t) * d;
                let job = |i: usize, ys: &mut [f32]| add_relu(ys, &x[i * band..]);
                trackon_kernels::par::run_bands_mut(&mut y[..p * d], band, &job);
            } else {
                for (yi, xi) in y.iter_mut().zip(x) {
                    *yi += xi;
                }
                relu(&mut y);
            }
            std::mem::swap(&mut a, &mut y);
        }
        if self.residual.is_empty() && borrow {
            return self.out.apply(&f[..p * d], p, par);
        }
        self.out.apply(&a, p, par)
    }
}

/// `y = relu(y + x)` element by element (over `y`'s length): the residual
/// step of the chunked and the threaded whole-map paths, one definition so
/// that both give the same bits.
fn add_relu(y: &mut [f32], x: &[f32]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi = (*yi + xi).max(0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `D → D` layer with deterministic weights of scale ~1/√D.
    fn layer(d: usize, seed: usize) -> Linear {
        let w = (0..d * d)
            .map(|i| (((i * 7919 + seed * 104_729) % 997) as f32 / 997.0 - 0.5) * 0.2)
            .collect();
        let b = (0..d)
            .map(|i| ((i + seed) % 13) as f32 * 0.02 - 0.12)
            .collect();
        Linear::from_parts(w, Some(b), d, d)
    }

    #[test]
    fn the_chunked_decoder_gives_the_whole_map_bits() {
        let d = 32;
        let dec =
            FeatureDecoder::from_layers((1..=3).map(|s| layer(d, s)).collect(), layer(d, 4), d);
        // sizes below, at and across chunk and tile edges; NaN and ±inf rows
        for p in [
            1usize,
            5,
            12,
            191,
            192,
            193,
            2 * CHUNK_ROWS + 7,
            5 * CHUNK_ROWS,
        ] {
            let mut f: Vec<f32> = (0..p * d)
                .map(|i| ((i * 31 + 7) % 101) as f32 / 50.0 - 1.0)
                .collect();
            if p > 3 {
                f[3 * d + 1] = f32::NAN;
                f[2 * d + 5] = f32::INFINITY;
                f[d] = f32::NEG_INFINITY;
            }
            for par in [Par::Seq, Par::Rayon(2), Par::Rayon(3)] {
                let whole = dec.forward_whole(&f, p, par);
                let chunked = dec.forward_chunked(&f, p, par);
                let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&whole), bits(&chunked), "p = {p}, {par:?}");
            }
        }
    }
}
