//! Command-line syntax (clap derive), kept apart from the work.

use crate::output::Format;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
use trackon_model::engine::{LoadOptions, Method, MethodChoice};
use trackon_model::zeroshot::BackboneName;

/// Online point tracking with Track-On v1 (or zero-shot with a frozen
/// foundation-model ViT: `--method zeroshot`), on the CPU.
#[derive(Debug, Parser)]
#[command(name = "trackon", version, about, propagate_version = true)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Track query points through frames from a directory or stdin.
    Track(Box<TrackArgs>),
    /// Print a checkpoint's configuration, parameter count, dtypes and modules.
    Inspect(InspectArgs),
    /// Convert a checkpoint (.pt or .safetensors) to safetensors.
    Convert(ConvertArgs),
    /// End-to-end frames/s and per-stage times (seeded random weights in the
    /// official layout unless --checkpoint is given).
    Bench(Box<crate::bench::BenchArgs>),
    /// TAP-Vid metrics of a checkpoint on a benchmark pickle (DAVIS, Kinetics, RGB-Stacking, RoboTAP).
    Eval(Box<crate::eval::EvalArgs>),
}

/// `--method`: which tracking method a checkpoint is run with.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    /// Recognised from the checkpoint: a bare timm ViT (or official DINOv2)
    /// checkpoint, or `--backbone` / `--feature-size` given, runs zeroshot;
    /// anything else Track-On v1.
    #[default]
    Auto,
    /// Track-On v1.
    Trackon,
    /// Zero-shot foundation-model tracking over a timm ViT checkpoint
    /// (cosine argmax of the query's start-frame feature; no visibility:
    /// every point is reported visible).
    Zeroshot,
    /// Track-On2 / Track-On-R (recognised from the checkpoint under auto).
    Trackon2,
}

impl MethodArg {
    /// The loader's choice.
    pub fn choice(self) -> MethodChoice {
        match self {
            MethodArg::Auto => MethodChoice::Auto,
            MethodArg::Trackon => MethodChoice::Force(Method::TrackOn),
            MethodArg::Zeroshot => MethodChoice::Force(Method::ZeroShot),
            MethodArg::Trackon2 => MethodChoice::Force(Method::TrackOn2),
        }
    }
}

/// The method flags shared by `track`, `eval` and `bench`.
#[derive(Clone, Debug, Args)]
pub struct MethodArgs {
    /// Tracking method. `zeroshot` runs a frozen ViT (DINOv2, DINO, MAE,
    /// CLIP, DeiT-III; timm or official DINOv2 checkpoints) and predicts no
    /// visibility: every point is reported visible.
    #[arg(long, value_enum, default_value_t = MethodArg::Auto)]
    pub method: MethodArg,
    /// Zero-shot backbone family: auto (inferred from the checkpoint's keys
    /// and shapes), dinov2_{s,b,l,g}_14, dinov2reg_{s,b,l,g}_14,
    /// dino_{s,b}_{16,8}, mae_b_16, clip_b_16, deit3_b_16. Depth, width and
    /// patch come from the checkpoint; a contradicting name is an error.
    #[arg(long, value_name = "NAME", default_value = "auto", value_parser = parse_backbone)]
    pub backbone: BackboneArg,
    /// Zero-shot token grid WxH (a single N is NxN); the input is patch·W ×
    /// patch·H [default: 32x32, the chapter's setting].
    #[arg(long, value_name = "W[xH]", value_parser = parse_feature_size)]
    pub feature_size: Option<(usize, usize)>,
    /// Track-On2 / Track-On-R: the DINOv3 weights their checkpoints leave
    /// out, the Hugging Face folder facebook/dinov3-vits16plus-pretrain-lvd1689m
    /// (config.json + model.safetensors) or its model.safetensors alone.
    #[arg(long, value_name = "DIR")]
    pub backbone_weights: Option<std::path::PathBuf>,
}

/// A parsed `--backbone`: `None` is `auto`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BackboneArg(pub Option<BackboneName>);

/// Parses `--backbone`: `auto` or a family name.
pub fn parse_backbone(s: &str) -> Result<BackboneArg, String> {
    if s.trim().eq_ignore_ascii_case("auto") {
        return Ok(BackboneArg(None));
    }
    BackboneName::parse(s).map(|n| BackboneArg(Some(n)))
}

/// Parses `W` or `WxH` into `(W, H)`.
pub fn parse_feature_size(s: &str) -> Result<(usize, usize), String> {
    if s.contains(['x', 'X']) {
        return parse_size(s);
    }
    match s.trim().parse::<usize>() {
        Ok(n) if n > 0 => Ok((n, n)),
        _ => Err(format!("`{s}` is not W or WxH with positive sides")),
    }
}

impl MethodArgs {
    /// Errors when zero-shot flags are given to another method, and the
    /// method the checkpoint is loaded as.
    pub fn check(&self) -> Result<MethodChoice, String> {
        let zeroshot_flags = self.backbone.0.is_some() || self.feature_size.is_some();
        if self.method == MethodArg::Trackon && zeroshot_flags {
            return Err("--backbone and --feature-size belong to --method zeroshot".into());
        }
        Ok(if zeroshot_flags && self.method == MethodArg::Auto {
            MethodChoice::Force(Method::ZeroShot)
        } else {
            self.method.choice()
        })
    }

    /// Fills the method fields of `opts`.
    pub fn apply(&self, opts: &mut LoadOptions) -> Result<(), String> {
        opts.method = self.check()?;
        opts.backbone = self.backbone.0;
        opts.backbone_weights = self.backbone_weights.clone();
        if let Some((w, h)) = self.feature_size {
            opts.feature_size = (h, w);
        }
        Ok(())
    }
}

/// `trackon track`.
#[derive(Debug, Args)]
pub struct TrackArgs {
    /// Checkpoint: a `torch.save` file (.pt/.pth) or safetensors (Track-On
    /// v1, or Track-On2 / Track-On-R with --backbone-weights).
    #[arg(long, value_name = "FILE")]
    pub checkpoint: PathBuf,
    /// Method, zero-shot backbone and feature grid.
    #[command(flatten)]
    pub method: MethodArgs,
    /// Configuration JSON (the layout of the golden `config.json`).
    #[arg(long, value_name = "FILE.json")]
    pub config: Option<PathBuf>,
    /// Read frames (PNG/JPEG/PPM, natural order) from this directory.
    #[arg(
        long,
        value_name = "DIR",
        conflicts_with = "stdin",
        required_unless_present = "stdin"
    )]
    pub frames: Option<PathBuf>,
    /// Read frames from stdin: raw rgb24 with --size, else a PPM (P6) stream.
    #[arg(long)]
    pub stdin: bool,
    /// Frame size WxH of raw rgb24 frames on stdin.
    #[arg(long, value_name = "WxH", requires = "stdin", value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
    /// Query file: `t,x,y` lines or a JSON array of [t, x, y] (raw pixels).
    #[arg(long, value_name = "FILE")]
    pub queries: Option<PathBuf>,
    /// One query `t,x,y` (repeatable).
    #[arg(long = "query", value_name = "t,x,y", allow_hyphen_values = true)]
    pub query: Vec<String>,
    /// N×N queries spread over the first frame, starting at frame 0.
    #[arg(long, value_name = "N")]
    pub grid: Option<usize>,
    /// Memory slots at inference, temporal embeddings interpolated
    /// [default: the config file's, else 48; Track-On2: 72].
    #[arg(long, value_name = "K")]
    pub memory_size: Option<usize>,
    /// Visibility threshold on sigmoid(logit) [default: the config file's,
    /// else 0.8]. Ignored by `--method zeroshot`: its points are always
    /// visible.
    #[arg(long, value_name = "T")]
    pub visibility_threshold: Option<f32>,
    /// Side of the support grid of extra queries, 0 = off; changes results
    /// [default: the config file's, else 20].
    #[arg(long, value_name = "N")]
    pub support_grid: Option<usize>,
    /// Clamp query positions outside the frame onto its border instead of
    /// refusing them.
    #[arg(long)]
    pub clamp_queries: bool,
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::Jsonl)]
    pub format: Format,
    /// Write tracks here instead of stdout.
    #[arg(long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// Write one PNG per frame with the tracks drawn into this directory.
    #[arg(long, value_name = "DIR")]
    pub overlay: Option<PathBuf>,
    /// Weight storage: f32 (default, the parity reference) or f16 (half the
    /// model memory, converted per use; changes results slightly).
    #[arg(long, value_name = "f32|f16", value_parser = crate::bench::parse_precision, default_value = "f32")]
    pub precision: trackon_model::layers::linear::Precision,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Show a progress line on stderr even when it is not a terminal.
    #[arg(long, overrides_with = "no_progress")]
    pub progress: bool,
    /// Never show the progress line.
    #[arg(long)]
    pub no_progress: bool,
}

/// `trackon inspect`.
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// Checkpoint file.
    pub file: PathBuf,
    /// Configuration JSON applied on top of the checkpoint's.
    #[arg(long, value_name = "FILE.json")]
    pub config: Option<PathBuf>,
    /// Print one JSON document instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Stored dtype of `convert`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum StoreDtype {
    /// 32-bit floats (exact).
    F32,
    /// 16-bit floats (half the size; rounding documented).
    F16,
}

/// `trackon convert`.
#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// Input checkpoint (.pt or .safetensors).
    pub input: PathBuf,
    /// Output safetensors file.
    pub output: PathBuf,
    /// Stored dtype of floating-point tensors.
    #[arg(long, value_enum, default_value_t = StoreDtype::F32)]
    pub dtype: StoreDtype,
}

/// Parses `WxH`.
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{s}` is not WxH"))?;
    let w: usize = w.trim().parse().map_err(|_| format!("`{s}`: bad width"))?;
    let h: usize = h.trim().parse().map_err(|_| format!("`{s}`: bad height"))?;
    if w == 0 || h == 0 {
        return Err(format!("`{s}`: width and height must be positive"));
    }
    Ok((w, h))
}
