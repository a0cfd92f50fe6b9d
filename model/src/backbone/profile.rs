//! Sub-stage timings of the frame encoders on stderr, asked for with
//! `TRACKON_PROFILE_BACKBONE` (a debugging aid; off, it costs one branch per
//! mark and allocates nothing).

use std::time::Instant;

/// Whether `TRACKON_PROFILE_BACKBONE` asks for sub-stage timings of the
/// backbone on stderr.
pub(crate) fn profile_on() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("TRACKON_PROFILE_BACKBONE").is_some())
}

/// Times consecutive stages of one call; [`StageTimer::finish`] prints
/// `label: a 0.123 s, b 0.456 s, …` when profiling is on.
pub(crate) struct StageTimer {
    /// Printed before the stage list.
    label: &'static str,
    /// End of the previous stage, `None` when profiling is off.
    last: Option<Instant>,
    /// Finished stages and their seconds (empty, unallocated, when off).
    stages: Vec<(&'static str, f64)>,
}

impl StageTimer {
    /// Starts timing the first stage.
    pub(crate) fn start(label: &'static str) -> Self {
        Self {
            label,
            last: profile_on().then(Instant::now),
            stages: Vec::new(),
        }
    }

    /// Ends the current stage under `name` and starts the next.
    pub(crate) fn mark(&mut self, name: &'static str) {
        if let Some(last) = self.last {
            let now = Instant::now();
            self.stages.push((name, (now - last).as_secs_f64()));
            self.last = Some(now);
        }
    }

    /// Ends the last stage under `name` and prints every stage.
    pub(crate) fn finish(mut self, name: &'static str) {
        self.mark(name);
        if self.last.is_some() {
            let parts: Vec<String> = self
                .stages
                .iter()
                .map(|(n, s)| format!("{n} {s:.3} s"))
                .collect();
            eprintln!("{}: {}", self.label, parts.join(", "));
        }
    }
}
