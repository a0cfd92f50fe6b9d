//! Seeded random weights in timm's layout for the zero-shot backbones at
//! their real sizes (for `trackon bench --method zeroshot`; never for
//! results).

use super::family::{BackboneName, Family};
use crate::weights::{Tensor, Weights};

/// Width, depth and MLP hidden width of the public model of `name`'s size
/// (S 384×12, B 768×12, L 1024×24, G 1536×40 with SwiGLU 4096).
pub fn public_sizes(name: &BackboneName) -> (usize, usize, usize) {
    match name.size {
        's' => (384, 12, 1536),
        'l' => (1024, 24, 4096),
        'g' => (1536, 40, 4096),
        _ => (768, 12, 3072),
    }
}

struct Lcg(u64);

impl Lcg {
    /// Uniform in `[-scale, scale)`.
    fn next(&mut self, scale: f32) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
    }
}

/// Random weights of `name` at its public size, with a `native_grid`²
/// position embedding (37 for patch 14, 14 for 16, 28 for 8).
pub fn random_vit_weights(name: &BackboneName, seed: u64) -> Weights {
    let (d, depth, hidden) = public_sizes(name);
    let f = name.features();
    let p = name.patch;
    let grid = match p {
        14 => 37,
        8 => 28,
        _ => 14,
    };
    let mut rng = Lcg(seed ^ 0x5EED_2E50);
    let mut w = Weights::new();
    let put = |w: &mut Weights, rng: &mut Lcg, name: String, shape: Vec<usize>, scale: f32| {
        let n: usize = shape.iter().product();
        let data = (0..n).map(|_| rng.next(scale)).collect();
        w.insert(name, Tensor::new(shape, data));
    };
    let ln = |w: &mut Weights, rng: &mut Lcg, name: &str| {
        let data = (0..d).map(|_| 1.0 + rng.next(0.1)).collect();
        w.insert(format!("{name}.weight"), Tensor::new(vec![d], data));
        let data = (0..d).map(|_| rng.next(0.1)).collect();
        w.insert(format!("{name}.bias"), Tensor::new(vec![d], data));
    };
    let s_in = |k: usize| 1.0 / (k as f32).sqrt();
    put(
        &mut w,
        &mut rng,
        "patch_embed.proj.weight".into(),
        vec![d, 3, p, p],
        s_in(3 * p * p),
    );
    if name.family != Family::Clip {
        put(
            &mut w,
            &mut rng,
            "patch_embed.proj.bias".into(),
            vec![d],
            0.02,
        );
    }
    put(&mut w, &mut rng, "cls_token".into(), vec![1, 1, d], 0.02);
    let mut prefix = 1;
    if f.registers {
        put(&mut w, &mut rng, "reg_token".into(), vec![1, 4, d], 0.02);
        prefix = 5;
    }
    let pos_prefix = if f.no_embed_class { 0 } else { prefix };
    put(
        &mut w,
        &mut rng,
        "pos_embed".into(),
        vec![1, pos_prefix + grid * grid, d],
        0.02,
    );
    if f.norm_pre {
        ln(&mut w, &mut rng, "norm_pre");
    }
    let fc1 = if f.swiglu { 2 * hidden } else { hidden };
    for i in 0..depth {
        let b = format!("blocks.{i}");
        ln(&mut w, &mut rng, &format!("{b}.norm1"));
        put(
            &mut w,
            &mut rng,
            format!("{b}.attn.qkv.weight"),
            vec![3 * d, d],
            s_in(d),
        );
        put(
            &mut w,
            &mut rng,
            format!("{b}.attn.qkv.bias"),
            vec![3 * d],
            0.02,
        );
        put(
            &mut w,
            &mut rng,
            format!("{b}.attn.proj.weight"),
            vec![d, d],
            s_in(d),
        );
        put(
            &mut w,
            &mut rng,
            format!("{b}.attn.proj.bias"),
            vec![d],
            0.02,
        );
        ln(&mut w, &mut rng, &format!("{b}.norm2"));
        put(
            &mut w,
            &mut rng,
            format!("{b}.mlp.fc1.weight"),
            vec![fc1, d],
            s_in(d),
        );
        put(
            &mut w,
            &mut rng,
            format!("{b}.mlp.fc1.bias"),
            vec![fc1],
            0.02,
        );
        put(
            &mut w,
            &mut rng,
            format!("{b}.mlp.fc2.weight"),
            vec![d, hidden],
            s_in(hidden),
        );
        put(&mut w, &mut rng, format!("{b}.mlp.fc2.bias"), vec![d], 0.02);
        if f.layer_scale {
            put(&mut w, &mut rng, format!("{b}.ls1.gamma"), vec![d], 0.5);
            put(&mut w, &mut rng, format!("{b}.ls2.gamma"), vec![d], 0.5);
        }
    }
    ln(&mut w, &mut rng, "norm");
    w
}
