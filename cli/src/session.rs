//! The `trackon track` loop, shared by the CLI and the Python batch runner:
//! queries from the flags, the frame source, the query checks against the
//! first frame (grid, clamp, outside), the writer, the overlay and the
//! progress line. Model loading stays with the caller
//! ([`crate::run::prepare_track`]).

use crate::args::TrackArgs;
use crate::frames::{DirSource, Frame, FrameSource, PpmSource, RawSource};
use crate::output::{Format, PointOut, TrackWriter};
use crate::overlay::Overlay;
use crate::queries::{QuerySpec, grid_queries, parse_queries, parse_triple};
use crate::run::Failure;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::time::Instant;
use trackon_model::engine::PointTracker;

fn io_fail(e: std::io::Error, what: &str) -> Failure {
    if e.kind() == std::io::ErrorKind::BrokenPipe {
        Failure::BrokenPipe
    } else {
        Failure::Input(format!("{what}: {e}"))
    }
}

/// The queries `--queries FILE` and `--query t,x,y` give, in that order,
/// with the checks of `trackon track` (some query or `--grid N ≥ 1`).
pub fn collect_queries(a: &TrackArgs) -> Result<Vec<QuerySpec>, Failure> {
    let mut queries: Vec<QuerySpec> = Vec::new();
    if let Some(path) = &a.queries {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Failure::Input(format!("query file {}: {e}", path.display())))?;
        queries.extend(
            parse_queries(&text, &path.display().to_string())
                .map_err(|e| Failure::Input(e.to_string()))?,
        );
    }
    for (i, q) in a.query.iter().enumerate() {
        queries.push(
            parse_triple(q, &format!("--query #{}", i + 1))
                .map_err(|e| Failure::Usage(e.to_string()))?,
        );
    }
    if queries.is_empty() && a.grid.is_none() {
        return Err(Failure::Usage(
            "no queries: give --queries FILE, --query t,x,y or --grid N".into(),
        ));
    }
    if a.grid == Some(0) {
        return Err(Failure::Usage("--grid needs N ≥ 1".into()));
    }
    Ok(queries)
}

/// The frame source `--frames DIR` / `--stdin [--size WxH]` name.
pub fn open_source(a: &TrackArgs) -> Result<Box<dyn FrameSource>, Failure> {
    Ok(match (&a.frames, a.stdin, a.size) {
        (Some(dir), _, _) => Box::new(DirSource::new(dir).map_err(Failure::Input)?),
        (None, true, Some((w, h))) => {
            Box::new(RawSource::new(std::io::stdin().lock(), w, h).map_err(Failure::Usage)?)
        }
        (None, true, None) => Box::new(PpmSource::new(std::io::stdin().lock())),
        _ => return Err(Failure::Usage("give --frames DIR or --stdin".into())),
    })
}

/// The per-input settings of one tracking session.
#[derive(Clone, Debug)]
pub struct SessionOptions {
    /// `--grid N`: N×N queries over the first frame, after the given ones.
    pub grid: Option<usize>,
    /// `--clamp-queries`: move queries outside the frame onto its border.
    pub clamp_queries: bool,
    /// `--overlay DIR`: one PNG per frame with the tracks drawn.
    pub overlay: Option<PathBuf>,
    /// Output format.
    pub format: Format,
    /// Show the per-frame progress line on stderr.
    pub progress: bool,
}

impl SessionOptions {
    /// The settings of `trackon track`'s flags (`progress` decided by the caller).
    pub fn from_args(a: &TrackArgs, progress: bool) -> Self {
        Self {
            grid: a.grid,
            clamp_queries: a.clamp_queries,
            overlay: a.overlay.clone(),
            format: a.format,
            progress,
        }
    }
}

/// What a completed session did.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionSummary {
    /// Frames tracked.
    pub frames: usize,
    /// Queries tracked (grid included).
    pub queries: usize,
    /// Wall-clock seconds of the loop.
    pub seconds: f64,
}

/// Refuses a query that starts after the last frame of a source whose length
/// is known (before any output is opened).
pub fn check_starts(queries: &[QuerySpec], source: &dyn FrameSource) -> Result<(), Failure> {
    if let Some((n, q)) = source
        .len_hint()
        .and_then(|n| Some((n, queries.iter().position(|q| q.t >= n)?)))
    {
        return Err(Failure::Input(format!(
            "query {q} starts at frame {}, but the frames directory holds only {n} frames",
            queries[q].t
        )));
    }
    Ok(())
}

/// Tracks `queries` through every frame of `source` with `tracker` (fresh,
/// no query added) and writes the tracks onto the sink `open_sink` opens
/// once the queries passed the checks that need no frame. Whatever was
/// produced before a failure is kept (the writer is finished).
pub fn track_stream(
    tracker: &mut dyn PointTracker,
    source: &mut dyn FrameSource,
    mut queries: Vec<QuerySpec>,
    opts: &SessionOptions,
    open_sink: impl FnOnce() -> Result<Box<dyn Write>, Failure>,
) -> Result<SessionSummary, Failure> {
    check_starts(&queries, source)?;
    let sink = open_sink()?;
    let mut writer = TrackWriter::new(opts.format, BufWriter::new(sink))
        .map_err(|e| io_fail(e, "writing output"))?;
    let mut overlay: Option<Overlay> = None;
    let start = Instant::now();
    let mut t = 0usize;
    let result = loop {
        let frame: Frame = match source.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => break Ok(()),
            Err(e) => break Err(Failure::Input(e.to_string())),
        };
        if t == 0 {
            if let Some(g) = opts.grid {
                queries.extend(grid_queries(g, frame.width, frame.height));
            }
            let (fw, fh) = (frame.width as f32, frame.height as f32);
            let mut outside = None;
            for (i, q) in queries.iter_mut().enumerate() {
                if q.x >= 0.0 && q.y >= 0.0 && q.x <= fw && q.y <= fh {
                    continue;
                }
                if opts.clamp_queries {
                    q.x = q.x.clamp(0.0, fw);
                    q.y = q.y.clamp(0.0, fh);
                } else {
                    outside = Some((i, *q));
                    break;
                }
            }
            if let Some((i, q)) = outside {
                break Err(Failure::Input(format!(
                    "query {i} at ({}, {}) lies outside the {}x{} frame (use --clamp-queries to move it onto the border)",
                    q.x, q.y, frame.width, frame.height
                )));
            }
            if let Some(e) = queries
                .iter()
                .find_map(|q| tracker.add_query(q.t, q.x, q.y).err())
            {
                break Err(Failure::Input(e.to_string()));
            }
            if let Some(dir) = &opts.overlay {
                match Overlay::new(dir, queries.len()) {
                    Ok(o) => overlay = Some(o),
                    Err(e) => {
                        break Err(Failure::Input(format!(
                            "overlay directory {}: {e}",
                            dir.display()
                        )));
                    }
                }
            }
        }
        let r = match tracker.step(&frame.rgb, frame.width, frame.height) {
            Ok(r) => r,
            Err(e) => break Err(Failure::Input(e.to_string())),
        };
        let pts: Vec<Option<PointOut>> = r
            .points
            .iter()
            .map(|p| {
                p.map(|p| PointOut {
                    x: p.x,
                    y: p.y,
                    visible: p.visible,
                })
            })
            .collect();
        if let Err(e) = writer.write_frame(t, &pts) {
            break Err(io_fail(e, "writing output"));
        }
        if let Some(Err(e)) = overlay.as_mut().map(|o| o.write(t, &frame, &pts)) {
            break Err(Failure::Input(e));
        }
        t += 1;
        if opts.progress {
            let fps = t as f64 / start.elapsed().as_secs_f64().max(1e-9);
            let total = source
                .len_hint()
                .map(|n| format!("/{n}"))
                .unwrap_or_default();
            eprint!("\rframe {t}{total}  {fps:.2} frames/s ");
        }
    };
    if opts.progress {
        eprintln!();
    }
    // Whatever happened, keep what was produced.
    if !matches!(result, Err(Failure::BrokenPipe)) {
        writer
            .finish(&queries)
            .map_err(|e| io_fail(e, "writing output"))?;
    }
    result?;
    if t == 0 {
        return Err(Failure::Input(
            "no frames: the input stream was empty".into(),
        ));
    }
    if let Some(q) = queries.iter().position(|q| q.t >= t) {
        return Err(Failure::Input(format!(
            "query {q} starts at frame {}, but the stream ended after {t} frames",
            queries[q].t
        )));
    }
    Ok(SessionSummary {
        frames: t,
        queries: queries.len(),
        seconds: start.elapsed().as_secs_f64(),
    })
}
