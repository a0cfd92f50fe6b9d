//! One streaming interface over every tracking method.
//!
//! The CLI (`track`, `eval`, `bench`), the evaluation protocol and the Python
//! package drive trackers only through [`PointTracker`], built from an
//! [`AnyModel`]: a method is added by a variant of [`Method`] and
//! [`AnyModel`] and an implementation of the trait, and every front end
//! serves it with the same code path.

use super::load::LoadedCheckpoint;
use super::model::Model;
use super::timing::StageTimes;
use super::tracker::{EngineError, FrameResult, Tracker, TrackerOptions};
use crate::zeroshot::{BackboneName, ZeroShotModel, ZeroShotTracker};
use std::fmt;
use std::sync::Arc;

/// The tracking methods trackon implements.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Method {
    /// Track-On v1 (Aydemir et al., ICLR 2025).
    TrackOn,
    /// Zero-shot tracking with a frozen foundation-model ViT (cosine
    /// argmax of the query's start-frame feature; no visibility).
    ZeroShot,
    /// Track-On2 / Track-On-R (the same architecture, two released
    /// checkpoints; [`crate::trackon2`]).
    TrackOn2,
}

impl Method {
    /// The method's name on the command line and in outputs.
    pub fn name(self) -> &'static str {
        match self {
            Method::TrackOn => "trackon",
            Method::ZeroShot => "zeroshot",
            Method::TrackOn2 => "trackon2",
        }
    }

    /// Whether the method predicts visibility; where it does not, every
    /// reported point is visible.
    pub fn predicts_visibility(self) -> bool {
        match self {
            Method::TrackOn | Method::TrackOn2 => true,
            Method::ZeroShot => false,
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An online point tracker: queries in raw pixels, one RGB frame at a time,
/// each query's point out from its start frame on. Never looks ahead.
pub trait PointTracker: Send {
    /// The method this tracker runs.
    fn method(&self) -> Method;

    /// Adds a query starting at frame `t` (≥ [`next_frame`](Self::next_frame))
    /// at raw pixel `(x, y)`; returns its index.
    fn add_query(&mut self, t: usize, x: f32, y: f32) -> Result<usize, EngineError>;

    /// Processes one `(height, width, 3)` RGB frame; one entry per query in
    /// the order added, `None` before its start frame.
    fn step(&mut self, rgb: &[u8], width: usize, height: usize)
    -> Result<FrameResult, EngineError>;

    /// Index of the next frame [`step`](Self::step) will process.
    fn next_frame(&self) -> usize;

    /// Number of queries added.
    fn num_queries(&self) -> usize;

    /// Seconds and counted operations per stage of the last step.
    fn stage_times(&self) -> &StageTimes;

    /// Rows computed per frame: the started user queries plus any support
    /// queries the method adds (default: the queries added).
    fn num_active(&self) -> usize {
        self.num_queries()
    }

    /// Benchmark aid: fills every memory slot of every started query with
    /// seeded random, unmasked entries, so that the memory blocks run at
    /// their full size from the next frame on (results are meaningless
    /// afterwards). Returns `false` where the method has no memory.
    fn prefill_memory_for_benchmark(&mut self, _seed: u64) -> bool {
        false
    }
}

impl PointTracker for Tracker<'_> {
    fn method(&self) -> Method {
        Method::TrackOn
    }
    fn add_query(&mut self, t: usize, x: f32, y: f32) -> Result<usize, EngineError> {
        Tracker::add_query(self, t, x, y)
    }
    fn step(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<FrameResult, EngineError> {
        Tracker::step(self, rgb, width, height)
    }
    fn next_frame(&self) -> usize {
        Tracker::next_frame(self)
    }
    fn num_queries(&self) -> usize {
        Tracker::num_queries(self)
    }
    fn stage_times(&self) -> &StageTimes {
        Tracker::stage_times(self)
    }
    fn num_active(&self) -> usize {
        Tracker::num_active(self)
    }
    fn prefill_memory_for_benchmark(&mut self, seed: u64) -> bool {
        Tracker::prefill_memory_for_benchmark(self, seed);
        true
    }
}

/// A loaded model of any method, cheap to clone (the weights are shared).
#[derive(Clone, Debug)]
#[non_exhaustive]
pub enum AnyModel {
    /// Track-On v1.
    TrackOn(Arc<Model>),
    /// The zero-shot ViT tracker.
    ZeroShot(Arc<ZeroShotModel>),
    /// Track-On2 / Track-On-R.
    TrackOn2(Arc<crate::trackon2::TrackOn2Model>),
}

impl AnyModel {
    /// The method of this model.
    pub fn method(&self) -> Method {
        match self {
            AnyModel::TrackOn(_) => Method::TrackOn,
            AnyModel::ZeroShot(_) => Method::ZeroShot,
            AnyModel::TrackOn2(_) => Method::TrackOn2,
        }
    }

    /// Upper-bound estimate of the working memory of one started query, in
    /// bytes (what the CLI checks before it starts a large query set).
    pub fn bytes_per_query(&self) -> u64 {
        match self {
            AnyModel::TrackOn(m) => m.dims.bytes_per_query(),
            AnyModel::ZeroShot(m) => m.bytes_per_query(),
            // q_init, the memory ring, its gathered copy and the decoder's
            // (M_i + 1)-row context with its q/k copy and MHA working set
            AnyModel::TrackOn2(m) => {
                let (d, mi) = (m.cfg.d as u64, m.head.memory as u64);
                4 * d * (1 + 2 * mi + 6 * (mi + 1) + 4 * m.cfg.k as u64)
            }
        }
    }

    /// A fresh tracker with no query. Options a method has no use for are
    /// ignored (zero-shot: all but `par`).
    pub fn tracker(&self, opts: TrackerOptions) -> Box<dyn PointTracker> {
        match self {
            AnyModel::TrackOn(m) => Box::new(Tracker::new_shared(Arc::clone(m), opts)),
            AnyModel::ZeroShot(m) => Box::new(ZeroShotTracker::new(Arc::clone(m), opts.par)),
            AnyModel::TrackOn2(m) => Box::new(crate::trackon2::Tracker2::new(Arc::clone(m), opts)),
        }
    }
}

impl From<Model> for AnyModel {
    fn from(m: Model) -> Self {
        AnyModel::TrackOn(Arc::new(m))
    }
}

/// Which method to load a checkpoint as.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MethodChoice {
    /// Recognised from the checkpoint's keys (said on stderr by the CLI):
    /// a plain timm ViT (or official DINOv2) checkpoint, or any checkpoint
    /// with a zero-shot `backbone` given, is zero-shot; the rest Track-On.
    #[default]
    Auto,
    /// This method, whatever the keys suggest (a mismatch is an error).
    Force(Method),
}

/// Everything needed to load a model of any method: the one loader behind
/// the CLI (`track`, `eval`, `bench`), the Python package and the batch
/// runner.
#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// The checkpoint (`.pt`, `.pth` or `.safetensors`).
    pub checkpoint: std::path::PathBuf,
    /// Optional configuration JSON (Track-On: the golden `config.json` layout).
    pub config: Option<std::path::PathBuf>,
    /// Memory slots (`None`: the configuration's).
    pub memory_size: Option<usize>,
    /// Storage precision of the linear layers' weights.
    pub precision: crate::layers::linear::Precision,
    /// The method.
    pub method: MethodChoice,
    /// Zero-shot: the backbone family (`None`: inferred from the keys).
    pub backbone: Option<BackboneName>,
    /// Zero-shot: the token grid `(Hf, Wf)` (default 32 × 32).
    pub feature_size: (usize, usize),
    /// Track-On2: the DINOv3 weights (a Hugging Face folder with
    /// `config.json` + `model.safetensors`, or a bare safetensors file) the
    /// released checkpoints leave out.
    pub backbone_weights: Option<std::path::PathBuf>,
}

impl LoadOptions {
    /// Options for `checkpoint` with every other setting at its default.
    pub fn new(checkpoint: impl Into<std::path::PathBuf>) -> Self {
        Self {
            checkpoint: checkpoint.into(),
            config: None,
            memory_size: None,
            precision: crate::layers::linear::Precision::F32,
            method: MethodChoice::Auto,
            backbone: None,
            feature_size: crate::zeroshot::DEFAULT_FEATURE_SIZE,
            backbone_weights: None,
        }
    }
}

impl AnyModel {
    /// Opens, configures, validates (every tensor, before any compute) and
    /// builds the model `opts` names. Errors name the file and the problem.
    pub fn load(opts: &LoadOptions) -> Result<AnyModel, String> {
        if opts.memory_size == Some(0) {
            return Err("--memory-size needs K ≥ 1".into());
        }
        let path = &opts.checkpoint;
        let loaded = super::load_checkpoint(path).map_err(|e| format!("checkpoint {e}"))?;
        let zeroshot = match opts.method {
            MethodChoice::Force(Method::ZeroShot) => true,
            MethodChoice::Force(_) => false,
            MethodChoice::Auto => {
                opts.backbone.is_some()
                    || crate::zeroshot::layout::looks_like_timm_vit(&loaded.weights)
            }
        };
        if zeroshot {
            return Self::load_zeroshot(loaded, opts);
        }
        let found = if crate::trackon2::is_trackon2(&loaded.weights) {
            Method::TrackOn2
        } else {
            Method::TrackOn
        };
        if let MethodChoice::Force(m) = opts.method
            && m != found
        {
            return Err(format!(
                "checkpoint {}: --method {m}, but its tensors are a {found} checkpoint",
                path.display()
            ));
        }
        if found == Method::TrackOn2 {
            return load_trackon2(loaded, opts);
        }
        if opts.backbone_weights.is_some() {
            return Err(format!(
                "checkpoint {}: --backbone-weights is for Track-On2 checkpoints; this is a Track-On v1 checkpoint (its backbone is inside)",
                path.display()
            ));
        }
        let resolved = super::load::resolve_loaded(loaded, path, opts.config.as_deref())?;
        let mut dims =
            super::ModelDims::from_config(&resolved.config).map_err(|e| e.to_string())?;
        if let Some(k) = opts.memory_size {
            dims = dims.with_memory_size(k);
        }
        let model = crate::layers::linear::with_weight_precision(opts.precision, || {
            Model::new(&resolved.checkpoint.weights, dims)
        })
        .map_err(|e| format!("checkpoint {}: {e}", path.display()))?;
        Ok(model.into())
    }

    /// The zero-shot model of `opts` (timm or official DINOv2 layout).
    fn load_zeroshot(mut ck: LoadedCheckpoint, opts: &LoadOptions) -> Result<AnyModel, String> {
        let path = &opts.checkpoint;
        let model = crate::layers::linear::with_weight_precision(opts.precision, || {
            ZeroShotModel::new(&mut ck.weights, opts.backbone, opts.feature_size)
        })
        .map_err(|e| format!("checkpoint {}: {e}", path.display()))?;
        Ok(AnyModel::ZeroShot(Arc::new(model)))
    }

    /// The Track-On v1 model, when this is one.
    pub fn as_trackon(&self) -> Option<&Model> {
        match self {
            AnyModel::TrackOn(m) => Some(m),
            _ => None,
        }
    }

    /// The zero-shot model, when this is one.
    pub fn as_zeroshot(&self) -> Option<&ZeroShotModel> {
        match self {
            AnyModel::ZeroShot(m) => Some(m),
            _ => None,
        }
    }

    /// The Track-On2 model, when this is one.
    pub fn as_trackon2(&self) -> Option<&crate::trackon2::TrackOn2Model> {
        match self {
            AnyModel::TrackOn2(m) => Some(m),
            _ => None,
        }
    }

    /// Default visibility threshold, support-grid side and memory slots of
    /// this model, for reports (`None` where the method has no such setting).
    pub fn defaults(&self) -> ModelDefaults {
        match self {
            AnyModel::TrackOn(m) => ModelDefaults {
                visibility_threshold: Some(m.dims.visibility_threshold),
                support_grid: Some(m.dims.support_grid),
                memory_size: Some(m.memory_sizes().0),
            },
            AnyModel::ZeroShot(_) => ModelDefaults {
                visibility_threshold: None,
                support_grid: None,
                memory_size: None,
            },
            AnyModel::TrackOn2(m) => ModelDefaults {
                visibility_threshold: Some(m.cfg.delta_v),
                support_grid: Some(m.cfg.support_grid),
                memory_size: Some(m.head.memory),
            },
        }
    }
}

/// Track-On2 half of [`AnyModel::load`]: merges the DINOv3 weights,
/// configures and builds (every tensor checked before any compute).
fn load_trackon2(
    mut loaded: super::LoadedCheckpoint,
    opts: &LoadOptions,
) -> Result<AnyModel, String> {
    let path = &opts.checkpoint;
    let ctx = |e: String| format!("checkpoint {}: {e}", path.display());
    let dinov3_json = match &opts.backbone_weights {
        Some(b) => crate::trackon2::merge_backbone_weights(&mut loaded.weights, b).map_err(ctx)?,
        None => None,
    };
    let override_json = opts
        .config
        .as_deref()
        .map(super::load::read_config_json)
        .transpose()?;
    let model = crate::layers::linear::with_weight_precision(opts.precision, || {
        crate::trackon2::TrackOn2Model::from_weights(
            &loaded.weights,
            dinov3_json.as_ref(),
            override_json.as_ref(),
            opts.memory_size,
        )
    })
    .map_err(ctx)?;
    Ok(AnyModel::TrackOn2(Arc::new(model)))
}

/// The settings a loaded model runs with unless a tracker overrides them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModelDefaults {
    /// Visibility threshold τ.
    pub visibility_threshold: Option<f32>,
    /// Support-grid side.
    pub support_grid: Option<usize>,
    /// Memory slots.
    pub memory_size: Option<usize>,
}
