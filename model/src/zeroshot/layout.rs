//! Checkpoint layouts of the zero-shot backbones: timm's keys (the hub's
//! `model.safetensors`) and the official DINOv2 repository's `.pth`
//! (converted as timm's `_convert_dinov2` does), the architecture read
//! from key names and shapes, and every tensor checked before any compute.

use super::family::{BackboneName, Family, Features, size_letter};
use crate::weights::Weights;

/// The architecture of a ViT checkpoint, from its shapes.
#[derive(Clone, Debug, PartialEq)]
pub struct VitSpec {
    /// The family (inferred or named by `--backbone`).
    pub family: Family,
    /// The backbone name reported (`dinov2_s_14`; `?` as the size letter
    /// for a width no public model has).
    pub name: String,
    /// Patch side.
    pub patch: usize,
    /// Width `D`.
    pub width: usize,
    /// Number of blocks.
    pub depth: usize,
    /// Attention heads (`D / 64`).
    pub heads: usize,
    /// MLP hidden width (input width of `fc2`).
    pub hidden: usize,
    /// Layout features.
    pub features: Features,
    /// Whether the patch convolution has a bias.
    pub patch_bias: bool,
    /// Whether there is a class token.
    pub class_token: bool,
    /// Register tokens.
    pub reg_tokens: usize,
    /// Side of the checkpoint's (square) position-embedding grid.
    pub pos_grid: usize,
    /// Whether the final `norm` exists (models pooled through `fc_norm`
    /// have none in `forward_features`).
    pub final_norm: bool,
    /// LayerNorm epsilon (the family's).
    pub eps: f32,
}

impl VitSpec {
    /// Prefix tokens in the sequence: class token and registers.
    pub fn num_prefix(&self) -> usize {
        usize::from(self.class_token) + self.reg_tokens
    }

    /// Prefix tokens stored in `pos_embed` (0 for `no_embed_class`).
    pub fn pos_prefix(&self) -> usize {
        if self.features.no_embed_class {
            0
        } else {
            self.num_prefix()
        }
    }

    /// One line for stderr.
    pub fn describe(&self) -> String {
        format!(
            "{} (patch {}, width {}, depth {}, {} heads{}{})",
            self.name,
            self.patch,
            self.width,
            self.depth,
            self.heads,
            if self.reg_tokens > 0 {
                format!(", {} registers", self.reg_tokens)
            } else {
                String::new()
            },
            if self.features.swiglu { ", SwiGLU" } else { "" },
        )
    }
}

/// Rewrites the official DINOv2 layout (`mask_token`; `register_tokens`;
/// `mlp.w12` / `mlp.w3`) into timm's, as timm's `_convert_dinov2`: drops
/// `mask_token`; with registers, `reg_token = register_tokens`,
/// `cls_token += pos_embed[:, 0]`, `pos_embed = pos_embed[:, 1:]`.
/// Returns whether the file was in that layout. Shapes are not checked
/// here (the validation that follows does).
pub fn convert_official_dinov2(w: &mut Weights) -> Result<bool, String> {
    if !w.contains("mask_token") {
        return Ok(false);
    }
    w.remove("mask_token");
    if let Some(reg) = w.remove("register_tokens") {
        w.insert("reg_token", reg);
        let (Some(mut cls), Some(pos)) = (w.remove("cls_token"), w.remove("pos_embed")) else {
            return Err(
                "official DINOv2 layout with register_tokens needs cls_token and pos_embed".into(),
            );
        };
        let d = cls.data.len();
        if pos.shape.len() != 3 || pos.shape[0] != 1 || pos.shape[1] < 1 || pos.shape[2] != d {
            return Err(format!(
                "pos_embed: expected (1, 1 + P, {d}) next to cls_token {:?}, found {:?}",
                cls.shape, pos.shape
            ));
        }
        for (c, p) in cls.data.iter_mut().zip(&pos.data[..d]) {
            *c += p;
        }
        let rest =
            crate::weights::Tensor::new(vec![1, pos.shape[1] - 1, d], pos.data[d..].to_vec());
        w.insert("cls_token", cls);
        w.insert("pos_embed", rest);
    }
    let renames: Vec<(String, String)> = w
        .iter()
        .filter_map(|(k, _)| {
            let new = if k.contains(".mlp.w12.") {
                k.replace(".mlp.w12.", ".mlp.fc1.")
            } else if k.contains(".mlp.w3.") {
                k.replace(".mlp.w3.", ".mlp.fc2.")
            } else {
                return None;
            };
            Some((k.to_string(), new))
        })
        .collect();
    for (old, new) in renames {
        if let Some(t) = w.remove(&old) {
            w.insert(new, t);
        }
    }
    Ok(true)
}

/// Whether `w` looks like a bare ViT backbone (timm or official DINOv2
/// keys at the top level: `patch_embed.proj.weight`, `pos_embed`,
/// `blocks.0.norm1.weight`), which `--method auto` runs zero-shot.
pub fn looks_like_timm_vit(w: &Weights) -> bool {
    [
        "patch_embed.proj.weight",
        "pos_embed",
        "blocks.0.norm1.weight",
    ]
    .iter()
    .all(|k| w.contains(k))
}

/// What a timm ViT checkpoint must have, for the "unknown layout" error.
const EXPECTED_KEYS: &str = "patch_embed.proj.weight (D, 3, p, p), pos_embed (1, N, D), \
     blocks.0.norm1.weight … blocks.{depth-1}.mlp.fc2.bias (timm), or the official DINOv2 \
     layout (the same plus mask_token, register_tokens, mlp.w12 / mlp.w3)";

fn shape<'a>(w: &'a Weights, name: &str) -> Option<&'a [usize]> {
    w.tensor(name).ok().map(|t| t.shape.as_slice())
}

fn isqrt(n: usize) -> Option<usize> {
    let r = (n as f64).sqrt().round() as usize;
    (r * r == n).then_some(r)
}

/// Reads the architecture from `w` (timm layout), checks it against
/// `choice` (`None`: auto) and validates every tensor the model reads.
/// Errors list what was expected and what was found.
pub fn infer_spec(w: &Weights, choice: Option<BackboneName>) -> Result<VitSpec, String> {
    let anchors = [
        "patch_embed.proj.weight",
        "pos_embed",
        "blocks.0.norm1.weight",
    ];
    let missing: Vec<&str> = anchors.iter().copied().filter(|k| !w.contains(k)).collect();
    if !missing.is_empty() {
        let mut found: Vec<&str> = w.iter().map(|(k, _)| k).collect();
        found.sort_unstable();
        let shown = found.len().min(8);
        return Err(format!(
            "unknown checkpoint layout for the zero-shot method: expected {EXPECTED_KEYS}; \
             missing {}; found {} tensors ({}{})",
            missing.join(", "),
            found.len(),
            found[..shown].join(", "),
            if found.len() > shown { ", …" } else { "" }
        ));
    }
    let pe = shape(w, "patch_embed.proj.weight").unwrap_or(&[]);
    let (d, patch) = match *pe {
        [d, 3, p, q] if p == q && p > 0 && d > 0 => (d, p),
        _ => {
            return Err(format!(
                "patch_embed.proj.weight: expected (D, 3, p, p), found {pe:?}"
            ));
        }
    };
    if d % 64 != 0 {
        return Err(format!(
            "width {d} (patch_embed.proj.weight {pe:?}) is not a multiple of 64: \
             expected heads of 64 channels"
        ));
    }
    let mut depth = 0;
    while w.contains(&format!("blocks.{depth}.norm1.weight")) {
        depth += 1;
    }
    let fc1 = shape(w, "blocks.0.mlp.fc1.weight").unwrap_or(&[]).to_vec();
    let fc2 = shape(w, "blocks.0.mlp.fc2.weight").unwrap_or(&[]).to_vec();
    let (hidden, swiglu) = match (fc1.as_slice(), fc2.as_slice()) {
        (&[f, d1], &[d2, h]) if d1 == d && d2 == d && f == h => (h, false),
        (&[f, d1], &[d2, h]) if d1 == d && d2 == d && f == 2 * h => (h, true),
        _ => {
            return Err(format!(
                "blocks.0.mlp: expected fc1.weight (H, {d}) and fc2.weight ({d}, H), or \
                 (2H, {d}) and ({d}, H) for SwiGLU; found fc1.weight {fc1:?}, fc2.weight {fc2:?}"
            ));
        }
    };
    let layer_scale = w.contains("blocks.0.ls1.gamma");
    let norm_pre = w.contains("norm_pre.weight");
    let class_token = w.contains("cls_token");
    let reg_tokens = match shape(w, "reg_token") {
        None => 0,
        Some(&[1, r, dd]) if dd == d => r,
        Some(s) => return Err(format!("reg_token: expected (1, R, {d}), found {s:?}")),
    };
    let n_pos = match shape(w, "pos_embed") {
        Some(&[1, n, dd]) if dd == d && n > 0 => n,
        s => return Err(format!("pos_embed: expected (1, N, {d}), found {s:?}")),
    };
    let n_prefix = usize::from(class_token) + reg_tokens;
    let (pos_grid, no_embed_class) = if let Some(g) = isqrt(n_pos) {
        (g, n_prefix > 0)
    } else if let Some(g) = n_pos.checked_sub(n_prefix).and_then(isqrt) {
        (g, false)
    } else {
        return Err(format!(
            "pos_embed (1, {n_pos}, {d}): expected G² patch positions (no_embed_class) or \
             {n_prefix} + G² (class token{} embedded), found neither",
            if reg_tokens > 0 { " and registers" } else { "" }
        ));
    };
    let features = Features {
        layer_scale,
        norm_pre,
        registers: reg_tokens > 0,
        no_embed_class,
        swiglu,
    };
    let found_family = Family::from_features(&features);
    let found_size = if swiglu { 'g' } else { size_letter(d) };
    let describe_found = || match found_family {
        Some(f) => format!("a {f} layout with patch {patch}"),
        None => format!("patch {patch}, {features:?}"),
    };
    let (family, size) = match choice {
        Some(name) => {
            let mut diffs = name.features().differences(&features);
            if name.patch != patch {
                diffs.push(format!(
                    "patch size: expected {}, found {patch}",
                    name.patch
                ));
            }
            if !diffs.is_empty() {
                return Err(format!(
                    "--backbone {name} contradicts the checkpoint ({}): {}",
                    describe_found(),
                    diffs.join("; ")
                ));
            }
            (name.family, name.size)
        }
        None => match found_family {
            Some(f) => (f, found_size),
            None => {
                return Err(format!(
                    "the checkpoint's layout matches no known backbone family \
                     (found {features:?}); name one with --backbone"
                ));
            }
        },
    };
    let final_norm = w.contains("norm.weight") || !w.contains("fc_norm.weight");
    let spec = VitSpec {
        family,
        name: format!("{family}_{size}_{patch}"),
        patch,
        width: d,
        depth,
        heads: d / 64,
        hidden,
        features,
        patch_bias: w.contains("patch_embed.proj.bias"),
        class_token,
        reg_tokens,
        pos_grid,
        final_norm,
        eps: family.norm_eps(),
    };
    validate(w, &spec)?;
    Ok(spec)
}

/// Every tensor the model reads, with its shape.
fn expected_tensors(s: &VitSpec) -> Vec<(String, Vec<usize>)> {
    let (d, p) = (s.width, s.patch);
    let mut e: Vec<(String, Vec<usize>)> = Vec::new();
    let ln = |e: &mut Vec<(String, Vec<usize>)>, name: &str| {
        e.push((format!("{name}.weight"), vec![d]));
        e.push((format!("{name}.bias"), vec![d]));
    };
    e.push(("patch_embed.proj.weight".into(), vec![d, 3, p, p]));
    if s.patch_bias {
        e.push(("patch_embed.proj.bias".into(), vec![d]));
    }
    if s.class_token {
        e.push(("cls_token".into(), vec![1, 1, d]));
    }
    if s.reg_tokens > 0 {
        e.push(("reg_token".into(), vec![1, s.reg_tokens, d]));
    }
    e.push((
        "pos_embed".into(),
        vec![1, s.pos_prefix() + s.pos_grid * s.pos_grid, d],
    ));
    if s.features.norm_pre {
        ln(&mut e, "norm_pre");
    }
    let fc1 = if s.features.swiglu {
        2 * s.hidden
    } else {
        s.hidden
    };
    for i in 0..s.depth {
        let b = format!("blocks.{i}");
        ln(&mut e, &format!("{b}.norm1"));
        e.push((format!("{b}.attn.qkv.weight"), vec![3 * d, d]));
        e.push((format!("{b}.attn.qkv.bias"), vec![3 * d]));
        e.push((format!("{b}.attn.proj.weight"), vec![d, d]));
        e.push((format!("{b}.attn.proj.bias"), vec![d]));
        ln(&mut e, &format!("{b}.norm2"));
        e.push((format!("{b}.mlp.fc1.weight"), vec![fc1, d]));
        e.push((format!("{b}.mlp.fc1.bias"), vec![fc1]));
        e.push((format!("{b}.mlp.fc2.weight"), vec![d, s.hidden]));
        e.push((format!("{b}.mlp.fc2.bias"), vec![d]));
        if s.features.layer_scale {
            e.push((format!("{b}.ls1.gamma"), vec![d]));
            e.push((format!("{b}.ls2.gamma"), vec![d]));
        }
    }
    if s.final_norm {
        ln(&mut e, "norm");
    }
    e
}

/// Checks every tensor of `spec` (present, shape) and that no block tensor
/// is left unread (a gap in the block numbering, a LayerScale on some
/// blocks only, ...); the error lists every problem, expected vs found.
pub fn validate(w: &Weights, spec: &VitSpec) -> Result<(), String> {
    let expected = expected_tensors(spec);
    let mut problems = Vec::new();
    for (name, shape) in &expected {
        match w.tensor(name) {
            Err(_) => problems.push(format!("missing {name} {shape:?}")),
            Ok(t) if &t.shape != shape => {
                problems.push(format!("{name}: expected {shape:?}, found {:?}", t.shape))
            }
            Ok(_) => {}
        }
    }
    let mut unexpected: Vec<&str> = w
        .iter()
        .map(|(k, _)| k)
        .filter(|k| k.starts_with("blocks.") && !expected.iter().any(|(e, _)| e == k))
        .collect();
    unexpected.sort_unstable();
    for k in unexpected {
        problems.push(format!(
            "unexpected {k} (not read by a {}-block model)",
            spec.depth
        ));
    }
    if problems.is_empty() {
        Ok(())
    } else {
        let shown = problems.len().min(12);
        Err(format!(
            "checkpoint does not fit {}: {}{}",
            spec.describe(),
            problems[..shown].join("; "),
            if problems.len() > shown {
                format!("; … {} more", problems.len() - shown)
            } else {
                String::new()
            }
        ))
    }
}
