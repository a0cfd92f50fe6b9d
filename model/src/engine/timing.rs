//! Per-stage wall time and operation counts of [`super::Tracker::step`].
//!
//! Always on: one `Instant::now()` and one relaxed atomic load per stage
//! boundary (the operation count comes from [`crate::layers::flops`], bumped
//! by every GEMM, attention and MSDA call).

use std::time::Instant;

/// The stages of one frame, in the reference's naming.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Stage {
    /// Preprocess + ViT-Adapter + token projection (`f_t`), and `q_init`
    /// sampling of starting queries.
    Backbone = 0,
    /// Query decoder (3 layers) + `projection1`.
    QueryDecoder,
    /// Re-ranking: its pyramid, top-k, patch encoder, fusion.
    Rerank,
    /// Correlation targets, `c1`, `projection2`, `c2`, argmax.
    Correlation,
    /// Spatial-memory read (`q_init_t`), memory gather included.
    SpatialMemoryRead,
    /// Memory write (`q_aug`, f_t pyramid) and the ring pushes.
    MemoryWrite,
    /// Offset head (and the `h_t` pyramid it shares with visibility).
    OffsetHead,
    /// Feature decoder (`h_t`).
    FeatureDecoder,
    /// Visibility head.
    Visibility,
}

/// Number of [`Stage`]s.
pub const NUM_STAGES: usize = 9;

/// Stage names, indexed by `Stage as usize`.
pub const STAGE_NAMES: [&str; NUM_STAGES] = [
    "backbone",
    "query_decoder",
    "rerank",
    "correlation",
    "spatial_memory_read",
    "memory_write",
    "offset_head",
    "feature_decoder",
    "visibility",
];

/// Seconds and operations per stage of one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    /// Wall seconds per stage, indexed by `Stage as usize`.
    pub seconds: [f64; NUM_STAGES],
    /// Floating-point operations counted per stage.
    pub flops: [u64; NUM_STAGES],
}

impl StageTimes {
    /// Seconds of `s`.
    pub fn get(&self, s: Stage) -> f64 {
        self.seconds[s as usize]
    }

    /// Total seconds of the frame.
    pub fn total_seconds(&self) -> f64 {
        self.seconds.iter().sum()
    }

    /// Total operations of the frame.
    pub fn total_flops(&self) -> u64 {
        self.flops.iter().sum()
    }

    /// `(name, seconds, flops)` per stage.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, f64, u64)> + '_ {
        (0..NUM_STAGES).map(|i| (STAGE_NAMES[i], self.seconds[i], self.flops[i]))
    }
}

/// Running stopwatch: [`Stopwatch::lap`] charges the time and operations
/// since the previous lap to a stage.
pub(crate) struct Stopwatch {
    t: Instant,
    f: u64,
    pub(crate) times: StageTimes,
}

impl Stopwatch {
    pub(crate) fn start() -> Self {
        Self {
            t: Instant::now(),
            f: crate::layers::flops::total(),
            times: StageTimes::default(),
        }
    }

    pub(crate) fn lap(&mut self, s: Stage) {
        let now = Instant::now();
        let f = crate::layers::flops::total();
        self.times.seconds[s as usize] += (now - self.t).as_secs_f64();
        self.times.flops[s as usize] += f.saturating_sub(self.f);
        self.t = now;
        self.f = f;
        if rss_profile_on() {
            // Debugging aid: the peak RSS within this stage and the scratch
            // pool's large bytes in use at most (the stage's working set),
            // then a reset of both.
            let hwm = std::fs::read_to_string("/proc/self/status")
                .ok()
                .and_then(|t| {
                    t.lines()
                        .find(|l| l.starts_with("VmHWM:"))
                        .map(str::to_string)
                })
                .unwrap_or_default();
            let pool = trackon_kernels::scratch::take_stage_peak_bytes() as f64 / 1048576.0;
            eprintln!(
                "{:<20} {hwm}; scratch pool working set at most {pool:.1} MiB",
                STAGE_NAMES[s as usize]
            );
            let _ = std::fs::write("/proc/self/clear_refs", "5");
        }
    }
}

/// Whether `TRACKON_PROFILE_RSS` asks for the peak RSS of every stage on
/// stderr.
fn rss_profile_on() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("TRACKON_PROFILE_RSS").is_some())
}
