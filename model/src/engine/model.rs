//! The network assembled from loaded weights.

use super::dims::ModelDims;
use crate::backbone::Backbone;
use crate::layers::linear::Linear;
use crate::tracker::correlation::Correlation;
use crate::tracker::feature_decoder::FeatureDecoder;
use crate::tracker::memory_write::MemoryWriter;
use crate::tracker::offset_head::OffsetHead;
use crate::tracker::query_decoder::QueryDecoder;
use crate::tracker::query_init::QueryInit;
use crate::tracker::rerank::Rerank;
use crate::tracker::spatial_read::SpatialRead;
use crate::tracker::visibility_head::VisibilityHead;
use crate::weights::{WeightError, Weights};

/// Track-On v1 with its weights, ready to run (shared by any number of
/// [`super::Tracker`]s).
#[derive(Debug)]
pub struct Model {
    /// Sizes everything was built with.
    pub dims: ModelDims,
    pub(crate) backbone: Backbone,
    pub(crate) feature_decoder: FeatureDecoder,
    pub(crate) query_init: QueryInit,
    pub(crate) spatial_read: SpatialRead,
    pub(crate) query_decoder: QueryDecoder,
    pub(crate) correlation: Correlation,
    pub(crate) rerank: Rerank,
    pub(crate) projection2: Linear,
    pub(crate) offset_head: OffsetHead,
    pub(crate) visibility_head: VisibilityHead,
    pub(crate) memory_writer: MemoryWriter,
}

impl Model {
    /// Builds every layer from `w` with the sizes `dims` (each tensor is
    /// shape-checked as it is taken).
    pub fn new(w: &Weights, dims: ModelDims) -> Result<Self, WeightError> {
        let d = dims.dim();
        Ok(Self {
            backbone: Backbone::new(w, &dims.backbone)?,
            feature_decoder: FeatureDecoder::new(w, &dims.decoder)?,
            query_init: QueryInit::new(&dims.decoder),
            spatial_read: SpatialRead::new(w, &dims.decoder)?,
            query_decoder: QueryDecoder::new(w, &dims.decoder)?,
            correlation: Correlation::new(w, "corr_layer", dims.heads.levels)?,
            rerank: Rerank::new(w, "rerank_module", &dims.heads)?,
            projection2: Linear::new(w, "projection2", d, d)?,
            offset_head: OffsetHead::new(w, "offset_head", &dims.heads)?,
            visibility_head: VisibilityHead::new(w, "visibility_head", &dims.heads)?,
            memory_writer: MemoryWriter::new(w, "sm_query_updater", &dims.heads)?,
            dims,
        })
    }

    /// Context memory slots `Kc` and spatial slots `Ks` this model runs with.
    pub fn memory_sizes(&self) -> (usize, usize) {
        (
            self.dims.decoder.context_memory,
            self.dims.decoder.spatial_memory,
        )
    }
}
