//! `trackon.load`, `Model`, `Tracker`, `StepResult` and `trackon.track`.

use crate::arrays::{frame_bytes, frame_of, query, query_rows, rgb_u8};
use crate::errors::{about_file, failure, input};
use clap::ValueEnum;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;
use std::sync::Mutex;
use trackon_cli::args::{BackboneArg, MethodArg, MethodArgs, parse_backbone, parse_feature_size};
use trackon_kernels::Par;
use trackon_model::engine::{AnyModel, FrameResult, LoadOptions, PointTracker, TrackerOptions};

/// `method=`: `auto` (recognised from the checkpoint) or a method's name,
/// parsed as the CLI's `--method`.
fn method_arg(name: &str) -> PyResult<MethodArg> {
    <MethodArg as ValueEnum>::from_str(name, true).map_err(|_| {
        let known: Vec<String> = MethodArg::value_variants()
            .iter()
            .filter_map(|v| v.to_possible_value().map(|p| p.get_name().to_string()))
            .collect();
        input(format!(
            "unknown method `{name}` (one of: {})",
            known.join(", ")
        ))
    })
}

/// `feature_size=`: an int `N` (N×N), a `(W, H)` pair or a `"WxH"` string.
fn feature_size(v: &Bound<'_, PyAny>) -> PyResult<(usize, usize)> {
    if let Ok(n) = v.extract::<usize>() {
        return parse_feature_size(&n.to_string()).map_err(input);
    }
    if let Ok((w, h)) = v.extract::<(usize, usize)>() {
        return parse_feature_size(&format!("{w}x{h}")).map_err(input);
    }
    let s: String = v
        .extract()
        .map_err(|_| input("feature_size must be N, (W, H) or \"WxH\""))?;
    parse_feature_size(&s).map_err(input)
}

/// The [`LoadOptions`] of `trackon.load`'s arguments. Method-specific
/// options arrive in `options` (keyword arguments); a key this build does
/// not know is refused by name.
fn load_options(
    path: PathBuf,
    config: Option<PathBuf>,
    memory_size: Option<usize>,
    precision: &str,
    method: &str,
    options: Option<&Bound<'_, PyDict>>,
) -> PyResult<LoadOptions> {
    if memory_size == Some(0) {
        return Err(input("memory_size needs K ≥ 1"));
    }
    let mut opts = LoadOptions::new(path);
    opts.config = config;
    opts.memory_size = memory_size;
    opts.precision = trackon_cli::bench::parse_precision(precision).map_err(input)?;
    // The CLI's method flags, checked and applied by the CLI's own code.
    let mut flags = MethodArgs {
        method: method_arg(method)?,
        backbone: BackboneArg(None),
        feature_size: None,
        backbone_weights: None,
    };
    if let Some(extra) = options {
        for (key, value) in extra.iter() {
            let key: String = key.extract()?;
            match key.as_str() {
                "backbone" => {
                    let name: String = value.extract()?;
                    flags.backbone = parse_backbone(&name).map_err(input)?;
                }
                "feature_size" => flags.feature_size = Some(feature_size(&value)?),
                "backbone_weights" => flags.backbone_weights = Some(value.extract()?),
                _ => {
                    return Err(input(format!(
                        "unknown load option `{key}` (backbone, feature_size, backbone_weights)"
                    )));
                }
            }
        }
    }
    flags.apply(&mut opts).map_err(input)?;
    Ok(opts)
}

/// Loads a checkpoint (`.pt`, `.pth` or `.safetensors`, as the CLI).
///
/// `config`: a configuration JSON (the golden `config.json` layout);
/// `memory_size`: memory slots K (default: the configuration's);
/// `precision`: `"f32"` (the parity reference) or `"f16"` weight storage;
/// `method`: `"auto"` (recognised from the checkpoint) or a method's name.
/// Every tensor is validated before any compute. Raises `FileError` when a
/// file cannot be read, `InputError` when its contents are wrong.
#[pyfunction]
#[pyo3(signature = (path, config=None, memory_size=None, precision="f32", method="auto", **options))]
pub fn load(
    py: Python<'_>,
    path: PathBuf,
    config: Option<PathBuf>,
    memory_size: Option<usize>,
    precision: &str,
    method: &str,
    options: Option<&Bound<'_, PyDict>>,
) -> PyResult<PyModel> {
    let opts = load_options(
        path.clone(),
        config.clone(),
        memory_size,
        precision,
        method,
        options,
    )?;
    let model = py.allow_threads(|| AnyModel::load(&opts)).map_err(|m| {
        let culprit = match &config {
            Some(c) if std::fs::File::open(c).is_err() => c.clone(),
            _ => path.clone(),
        };
        about_file(&culprit, m)
    })?;
    Ok(PyModel {
        model,
        path: path.display().to_string(),
    })
}

/// A loaded model; cheap to share (the weights are shared by its trackers).
#[pyclass(name = "Model", module = "trackon", frozen)]
pub struct PyModel {
    pub(crate) model: AnyModel,
    path: String,
}

/// Tracker options from Python arguments, checked as the CLI checks its
/// flags; sizes the thread pool on first use (`threads`: default every core).
fn tracker_options(
    model: &AnyModel,
    visibility_threshold: Option<f32>,
    support_grid: Option<usize>,
    threads: Option<usize>,
) -> PyResult<TrackerOptions> {
    if let Some(t) = visibility_threshold {
        trackon_cli::run::check_threshold(t)
            .map_err(|_| input(format!("visibility_threshold needs 0 ≤ T ≤ 1 (got {t})")))?;
    }
    if threads == Some(0) {
        return Err(input("threads needs N ≥ 1"));
    }
    let threads = trackon_cli::run::setup_threads(threads).map_err(|f| failure(f, None))?;
    Ok(TrackerOptions {
        visibility_threshold,
        support_grid: support_grid.or(model.defaults().support_grid),
        memory_size: None,
        par: Par::Rayon(threads),
    })
}

#[pymethods]
impl PyModel {
    /// A fresh streaming tracker with no query.
    ///
    /// `visibility_threshold`: τ on sigmoid(logit) (default: the model's);
    /// `support_grid`: side of the extra support-query grid, 0 = off
    /// (default: the model's; changes results); `threads`: worker threads
    /// (default: every core; the pool is sized once per process).
    #[pyo3(signature = (visibility_threshold=None, support_grid=None, threads=None))]
    fn tracker(
        &self,
        visibility_threshold: Option<f32>,
        support_grid: Option<usize>,
        threads: Option<usize>,
    ) -> PyResult<PyTracker> {
        let opts = tracker_options(&self.model, visibility_threshold, support_grid, threads)?;
        Ok(PyTracker {
            inner: Mutex::new(self.model.tracker(opts)),
            size: None,
            copy: Vec::new(),
        })
    }

    /// The method's name: `"trackon"` (Track-On v1), `"zeroshot"` or `"trackon2"`.
    #[getter]
    fn method(&self) -> &'static str {
        self.model.method().name()
    }

    /// The checkpoint this model was loaded from.
    #[getter]
    fn path(&self) -> &str {
        &self.path
    }

    /// Default visibility threshold of the trackers (None where the method has none).
    #[getter]
    fn visibility_threshold(&self) -> Option<f32> {
        self.model.defaults().visibility_threshold
    }

    /// Default support-grid side of the trackers (None where the method has none).
    #[getter]
    fn support_grid(&self) -> Option<usize> {
        self.model.defaults().support_grid
    }

    /// Memory slots K the model runs with (None where the method has none).
    #[getter]
    fn memory_size(&self) -> Option<usize> {
        self.model.defaults().memory_size
    }

    /// Upper-bound estimate of the working memory of one started query, bytes.
    #[getter]
    fn bytes_per_query(&self) -> u64 {
        self.model.bytes_per_query()
    }

    fn __repr__(&self) -> String {
        format!(
            "trackon.Model(method={:?}, path={:?}, memory_size={:?})",
            self.method(),
            self.path,
            self.memory_size()
        )
    }
}

/// An online tracker: add queries, feed frames one at a time.
#[pyclass(name = "Tracker", module = "trackon")]
pub struct PyTracker {
    /// The tracker (a mutex only to make the class `Sync`; `&mut self`
    /// reaches it without locking).
    inner: Mutex<Box<dyn PointTracker>>,
    /// `(height, width)` of the first frame.
    size: Option<(usize, usize)>,
    /// Reused copy of a non-contiguous frame.
    copy: Vec<u8>,
}

impl PyTracker {
    fn inner_mut(&mut self) -> &mut Box<dyn PointTracker> {
        self.inner.get_mut().unwrap_or_else(|e| e.into_inner())
    }
}

/// The points of one frame.
#[pyclass(module = "trackon", frozen, get_all)]
pub struct StepResult {
    /// Index of the frame.
    pub frame: usize,
    /// `(N, 2)` float32 `[x, y]` raw pixels per query; NaN before a query starts.
    pub points: Py<PyArray2<f32>>,
    /// `(N,)` bool: predicted visible (False before a query starts).
    pub visible: Py<PyArray1<bool>>,
}

#[pymethods]
impl StepResult {
    fn __repr__(&self, py: Python<'_>) -> String {
        format!(
            "trackon.StepResult(frame={}, queries={})",
            self.frame,
            self.visible.bind(py).len()
        )
    }
}

/// `(N, 2)` points (NaN before start) and `(N,)` visibility of a result.
fn result_arrays(r: &FrameResult) -> (Array2<f32>, Vec<bool>) {
    let n = r.points.len();
    let mut pts = Array2::from_elem((n, 2), f32::NAN);
    let mut vis = vec![false; n];
    for (i, p) in r.points.iter().enumerate() {
        if let Some(p) = p {
            pts[[i, 0]] = p.x;
            pts[[i, 1]] = p.y;
            vis[i] = p.visible;
        }
    }
    (pts, vis)
}

#[pymethods]
impl PyTracker {
    /// Adds queries from a float32 `(N, 3)` array of `[t, x, y]` rows (raw
    /// pixels, `t` ≥ the next frame); returns their indices. Every row is
    /// checked before any is added.
    fn add_queries(&mut self, queries: &Bound<'_, PyAny>) -> PyResult<Vec<usize>> {
        let rows = query_rows(queries)?;
        let inner = self.inner_mut();
        let next = inner.next_frame();
        if let Some((i, &(t, _, _))) = rows.iter().enumerate().find(|(_, q)| q.0 < next) {
            return Err(input(format!(
                "query {i} starts at frame {t}, but frame {next} is next: queries cannot start in the past"
            )));
        }
        rows.into_iter()
            .map(|(t, x, y)| inner.add_query(t, x, y).map_err(|e| input(e.to_string())))
            .collect()
    }

    /// Adds one query starting at frame `t` at raw pixel `(x, y)`; returns its index.
    fn add_query(&mut self, t: f64, x: f64, y: f64) -> PyResult<usize> {
        let (t, x, y) = query(t, x, y, "query")?;
        self.inner_mut()
            .add_query(t, x, y)
            .map_err(|e| input(e.to_string()))
    }

    /// Processes one `(H, W, 3)` uint8 RGB frame (any strides) and returns
    /// every query's point. The GIL is released while it computes.
    fn step(&mut self, py: Python<'_>, frame: &Bound<'_, PyAny>) -> PyResult<StepResult> {
        let arr = rgb_u8(frame, 3, "frame", "(H, W, 3)")?;
        let shape = arr.shape();
        let (h, w) = (shape[0], shape[1]);
        let t = self.inner_mut().next_frame();
        if let Some((h0, w0)) = self.size
            && (h0, w0) != (h, w)
        {
            return Err(input(format!(
                "frame {t} is {w}x{h}, but the first frame is {w0}x{h0}"
            )));
        }
        let view = arr.as_array();
        let bytes = frame_bytes(&view, &mut self.copy);
        let inner = self.inner.get_mut().unwrap_or_else(|e| e.into_inner());
        let r = py
            .allow_threads(|| inner.step(bytes, w, h))
            .map_err(|e| input(e.to_string()))?;
        self.size = Some((h, w));
        let (pts, vis) = result_arrays(&r);
        Ok(StepResult {
            frame: r.frame,
            points: pts.into_pyarray(py).unbind(),
            visible: PyArray1::from_vec(py, vis).unbind(),
        })
    }

    /// Index of the next frame `step` will process.
    #[getter]
    fn next_frame(&mut self) -> usize {
        self.inner_mut().next_frame()
    }

    /// Number of queries added.
    #[getter]
    fn num_queries(&mut self) -> usize {
        self.inner_mut().num_queries()
    }

    fn __repr__(&mut self) -> String {
        let inner = self.inner_mut();
        format!(
            "trackon.Tracker(method={:?}, queries={}, next_frame={})",
            inner.method().name(),
            inner.num_queries(),
            inner.next_frame()
        )
    }
}

/// Tracks `queries` (float32 `(N, 3)` `[t, x, y]`, raw pixels) through a
/// `(T, H, W, 3)` uint8 video (any strides) with a fresh tracker of `model`;
/// returns `points` `(T, N, 2)` float32 (NaN before a query starts) and
/// `visible` `(T, N)` bool. The GIL is released for the whole video.
#[pyfunction]
#[pyo3(signature = (model, video, queries, visibility_threshold=None, support_grid=None, threads=None))]
#[allow(clippy::type_complexity)]
pub fn track<'py>(
    py: Python<'py>,
    model: &PyModel,
    video: &Bound<'py, PyAny>,
    queries: &Bound<'py, PyAny>,
    visibility_threshold: Option<f32>,
    support_grid: Option<usize>,
    threads: Option<usize>,
) -> PyResult<(Bound<'py, numpy::PyArray3<f32>>, Bound<'py, PyArray2<bool>>)> {
    let arr = rgb_u8(video, 4, "video", "(T, H, W, 3)")?;
    let rows = query_rows(queries)?;
    let shape = arr.shape().to_vec();
    let (t_len, h, w) = (shape[0], shape[1], shape[2]);
    if let Some((i, q)) = rows.iter().enumerate().find(|(_, q)| q.0 >= t_len) {
        return Err(input(format!(
            "query {i} starts at frame {}, but the video holds only {t_len} frames",
            q.0
        )));
    }
    let opts = tracker_options(&model.model, visibility_threshold, support_grid, threads)?;
    let mut tracker = model.model.tracker(opts);
    for &(t, x, y) in &rows {
        tracker
            .add_query(t, x, y)
            .map_err(|e| input(e.to_string()))?;
    }
    let n = rows.len();
    let view = arr.as_array();
    let (pts, vis) = py.allow_threads(|| -> PyResult<(Array3<f32>, Array2<bool>)> {
        let mut pts = Array3::from_elem((t_len, n, 2), f32::NAN);
        let mut vis = Array2::from_elem((t_len, n), false);
        let mut copy = Vec::new();
        for t in 0..t_len {
            let fv = frame_of(&view, t);
            let bytes = frame_bytes(&fv, &mut copy);
            let r = tracker
                .step(bytes, w, h)
                .map_err(|e| input(e.to_string()))?;
            let (p, v) = result_arrays(&r);
            pts.index_axis_mut(numpy::ndarray::Axis(0), t).assign(&p);
            for (dst, src) in vis.row_mut(t).iter_mut().zip(v) {
                *dst = src;
            }
        }
        Ok((pts, vis))
    })?;
    Ok((pts.into_pyarray(py), vis.into_pyarray(py)))
}
