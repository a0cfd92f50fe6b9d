//! `nn.Linear` (and 1x1 convolutions viewed as one), with f32 or f16
//! weight storage.
//!
//! Storage precision is chosen when the layer is loaded: inside
//! [`with_weight_precision`]`(Precision::F16, ..)` every `Linear` (and every
//! attention in-projection, which is one) keeps its weight matrix as IEEE
//! half and converts it to f32 per use, into a per-thread scratch buffer
//! that is reused (its size is that of the largest matrix). Compute stays
//! f32; biases stay f32.

use crate::layers::flops;
use crate::weights::{WeightError, Weights};
use half::f16;
use half::slice::HalfFloatSliceExt;
use std::cell::{Cell, RefCell};
use trackon_kernels::Par;
use trackon_kernels::gemm::{Act, PackedWeight, linear, linear_prepacked};
use trackon_kernels::scratch::Buf;

/// Storage precision of the weight matrices of linear layers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// Keep f32 (the parity reference).
    #[default]
    F32,
    /// Keep IEEE half, converted to f32 per use (half the model memory).
    F16,
}

thread_local! {
    static LOAD_PRECISION: Cell<Precision> = const { Cell::new(Precision::F32) };
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` (typically `Model::new`) with linear layers loaded in
/// precision `p`; the previous setting is restored afterwards.
pub fn with_weight_precision<R>(p: Precision, f: impl FnOnce() -> R) -> R {
    let old = LOAD_PRECISION.with(|c| c.replace(p));
    struct Restore(Precision);
    impl Drop for Restore {
        fn drop(&mut self) {
            LOAD_PRECISION.with(|c| c.set(self.0));
        }
    }
    let _r = Restore(old);
    f()
}

/// The precision layers loaded now get.
pub fn load_precision() -> Precision {
    LOAD_PRECISION.with(|c| c.get())
}

/// A weight matrix in its storage precision.
#[derive(Clone, Debug)]
pub enum WeightStore {
    /// f32, used in place.
    F32(Vec<f32>),
    /// f16, converted per use.
    F16(Vec<f16>),
    /// f32 packed once for the GEMM's micro-kernel ([`Linear::prepack`]),
    /// in place of the f32 matrix (which is unpacked per use, exactly, for
    /// the rare caller that needs the matrix itself).
    Packed(PackedWeight),
}

impl WeightStore {
    /// Stores `w` in the current load precision.
    pub fn new(w: Vec<f32>) -> Self {
        match load_precision() {
            Precision::F32 => WeightStore::F32(w),
            Precision::F16 => WeightStore::F16(w.iter().map(|&x| f16::from_f32(x)).collect()),
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            WeightStore::F32(v) => v.len(),
            WeightStore::F16(v) => v.len(),
            WeightStore::Packed(p) => p.rows() * p.cols(),
        }
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        match self {
            WeightStore::F32(v) => 4 * v.len(),
            WeightStore::F16(v) => 2 * v.len(),
            WeightStore::Packed(p) => p.bytes(),
        }
    }

    /// Calls `f` with elements `[a, b)` as f32 (converted into a reused
    /// per-thread scratch when stored as f16 or packed; a packed matrix
    /// takes whole rows only).
    pub fn with_f32<R>(&self, a: usize, b: usize, f: impl FnOnce(&[f32]) -> R) -> R {
        let convert = |buf: &mut [f32]| match self {
            WeightStore::F16(v) => v[a..b].convert_to_f32_slice(buf),
            WeightStore::Packed(p) => {
                let k = p.cols();
                assert!(
                    a.is_multiple_of(k) && b.is_multiple_of(k),
                    "packed weight: whole rows only"
                );
                p.unpack_rows(a / k, b / k, buf);
            }
            WeightStore::F32(_) => unreachable!("used in place"),
        };
        if let WeightStore::F32(v) = self {
            return f(&v[a..b]);
        }
        // Take the buffer out so that a nested use (rayon work stealing on
        // this thread) gets its own instead of panicking.
        let mut buf = SCRATCH.with(|s| std::mem::take(&mut *s.borrow_mut()));
        if buf.len() < b - a {
            buf.resize(b - a, 0.0);
        }
        convert(&mut buf[..b - a]);
        let r = f(&buf[..b - a]);
        SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            if s.capacity() < buf.capacity() {
                *s = buf;
            }
        });
        r
    }
}

/// A linear layer `y = x·Wᵀ + b` with `W (out, in)` as PyTorch stores it.
#[derive(Clone, Debug)]
pub struct Linear {
    /// `(out, in)` row-major, f32 or f16.
    pub weight: WeightStore,
    /// `(out)`, if the layer has a bias.
    pub bias: Option<Vec<f32>>,
    /// Input width.
    pub d_in: usize,
    /// Output width.
    pub d_out: usize,
}

impl Linear {
    /// A layer from an f32 `(d_out, d_in)` matrix, stored in the current
    /// load precision.
    pub fn from_parts(weight: Vec<f32>, bias: Option<Vec<f32>>, d_in: usize, d_out: usize) -> Self {
        assert_eq!(weight.len(), d_in * d_out, "linear: weight shape");
        Self {
            weight: WeightStore::new(weight),
            bias,
            d_in,
            d_out,
        }
    }

    /// A bias-free layer `d_in → d_out` on an already packed `(d_out,
    /// d_in)` matrix (a per-frame operand such as a correlation target,
    /// [`PackedWeight::pooled`]).
    pub fn from_packed(weight: PackedWeight) -> Self {
        Self {
            d_in: weight.cols(),
            d_out: weight.rows(),
            weight: WeightStore::Packed(weight),
            bias: None,
        }
    }

    /// Loads `{prefix}.weight (d_out, d_in)` and `{prefix}.bias (d_out)`.
    pub fn new(w: &Weights, prefix: &str, d_in: usize, d_out: usize) -> Result<Self, WeightError> {
        Ok(Self::from_parts(
            w.get(&format!("{prefix}.weight"), &[d_out, d_in])?.to_vec(),
            Some(w.get(&format!("{prefix}.bias"), &[d_out])?.to_vec()),
            d_in,
            d_out,
        ))
    }

    /// Loads `{prefix}.weight` only (no bias).
    pub fn new_no_bias(
        w: &Weights,
        prefix: &str,
        d_in: usize,
        d_out: usize,
    ) -> Result<Self, WeightError> {
        Ok(Self::from_parts(
            w.get(&format!("{prefix}.weight"), &[d_out, d_in])?.to_vec(),
            None,
            d_in,
            d_out,
        ))
    }

    /// Loads a 1x1 convolution `{prefix}.weight (d_out, d_in, 1, 1)` + bias
    /// as a linear layer over channel-last tokens.
    pub fn new_conv1x1(
        w: &Weights,
        prefix: &str,
        d_in: usize,
        d_out: usize,
    ) -> Result<Self, WeightError> {
        Ok(Self::from_parts(
            w.get(&format!("{prefix}.weight"), &[d_out, d_in, 1, 1])?
                .to_vec(),
            Some(w.get(&format!("{prefix}.bias"), &[d_out])?.to_vec()),
            d_in,
            d_out,
        ))
    }

    /// Packs an f32 weight once for the GEMM's micro-kernel, in place of the
    /// matrix (the same bytes, rounded up to whole panels), so that
    /// [`Linear::forward_rows`] skips packing it on every call: for the
    /// layers that run once per chunk of queries. Bit-identical results.
    /// Does nothing for f16 storage, or under `TRACKON_NO_OPT=prepack`.
    pub fn prepack(&mut self) {
        if !crate::layers::parallel::opt_enabled("prepack") {
            return;
        }
        if let WeightStore::F32(w) = &self.weight {
            self.weight = WeightStore::Packed(PackedWeight::new(w, self.d_out, self.d_in));
        }
    }

    /// Whether the weight is held packed ([`Linear::prepack`]), so that a
    /// call on a few rows packs nothing but those rows.
    pub fn is_prepacked(&self) -> bool {
        matches!(self.weight, WeightStore::Packed(_))
    }

    /// Calls `f` with the whole `(d_out, d_in)` weight as f32.
    pub fn with_weight<R>(&self, f: impl FnOnce(&[f32]) -> R) -> R {
        self.weight.with_f32(0, self.d_in * self.d_out, f)
    }

    /// `y (m, r1 − r0) = act(x (m, d_in)·W[r0..r1]ᵀ + b[r0..r1])`: output
    /// features `[r0, r1)` only.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_rows(
        &self,
        x: &[f32],
        m: usize,
        r0: usize,
        r1: usize,
        act: Act,
        y: &mut [f32],
        par: Par,
    ) {
        let k = self.d_in;
        let n = r1 - r0;
        flops::gemm(m, n, k);
        let bias = self.bias.as_deref().map(|b| &b[r0..r1]);
        if let WeightStore::Packed(p) = &self.weight
            && p.covers(r0, r1)
        {
            return linear_prepacked(x, m, p, r0, r1, bias, act, y, par);
        }
        self.weight
            .with_f32(r0 * k, r1 * k, |w| linear(x, m, k, w, n, bias, act, y, par));
    }

    /// `y (m, d_out) = act(x (m, d_in)·Wᵀ + b)`.
    pub fn forward_act(&self, x: &[f32], m: usize, act: Act, y: &mut [f32], par: Par) {
        self.forward_rows(x, m, 0, self.d_out, act, y, par);
    }

    /// `y (m, d_out) = x (m, d_in)·Wᵀ + b`.
    pub fn forward(&self, x: &[f32], m: usize, y: &mut [f32], par: Par) {
        self.forward_act(x, m, Act::None, y, par);
    }

    /// Allocating form of [`Linear::forward`].
    pub fn apply(&self, x: &[f32], m: usize, par: Par) -> Buf<f32> {
        let mut y = Buf::<f32>::for_overwrite(m * self.d_out);
        self.forward(x, m, &mut y, par);
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layer(d_in: usize, d_out: usize) -> Linear {
        let w = (0..d_in * d_out)
            .map(|i| ((i * 7919) % 997) as f32 / 997.0 - 0.5)
            .collect();
        let b = (0..d_out).map(|i| i as f32 * 0.01 - 0.3).collect();
        Linear::from_parts(w, Some(b), d_in, d_out)
    }

    #[test]
    fn a_prepacked_layer_gives_the_same_bits_and_keeps_its_matrix() {
        let (d_in, d_out, m) = (64, 192, 37);
        let plain = layer(d_in, d_out);
        let mut packed = plain.clone();
        packed.prepack();
        if !crate::layers::parallel::opt_enabled("prepack") {
            return;
        }
        assert!(matches!(packed.weight, WeightStore::Packed(_)));
        plain.with_weight(|w0| packed.with_weight(|w1| assert_eq!(w0, w1)));
        let x: Vec<f32> = (0..m * d_in).map(|i| (i % 13) as f32 * 0.1 - 0.6).collect();
        // whole, an in-projection-style slice, and one the packing does not
        // cover (not on a panel boundary: the unpacked fallback)
        for (r0, r1) in [(0, d_out), (64, 192), (5, 70)] {
            let n = r1 - r0;
            let (mut a, mut b) = (vec![0.0; m * n], vec![f32::NAN; m * n]);
            plain.forward_rows(&x, m, r0, r1, Act::Relu, &mut a, Par::Seq);
            packed.forward_rows(&x, m, r0, r1, Act::Relu, &mut b, Par::Rayon(2));
            assert_eq!(
                a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                b.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "rows {r0}..{r1}"
            );
        }
    }
}
