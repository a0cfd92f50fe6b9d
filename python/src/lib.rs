//! `trackon._native`: the Rust side of the Python package `trackon`.
//!
//! Nothing here re-implements the engine, the frame loader, the writer or
//! the evaluation: models load through [`trackon_model::engine::AnyModel`],
//! trackers run behind [`trackon_model::engine::PointTracker`], frames come
//! from the CLI's frame sources (`trackon_cli::frames`), batch inputs run the
//! CLI's track loop (`trackon_cli::session`) and `eval` is the CLI's
//! (`trackon_cli::eval::evaluate`). The GIL is released while they compute.

mod arrays;
mod batch;
mod errors;
mod eval;
mod frames;
mod model;

use pyo3::prelude::*;

/// The compiled part of `trackon`; use the `trackon` package instead.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<model::PyModel>()?;
    m.add_class::<model::PyTracker>()?;
    m.add_class::<model::StepResult>()?;
    m.add_class::<batch::BatchWorker>()?;
    m.add_function(wrap_pyfunction!(model::load, m)?)?;
    m.add_function(wrap_pyfunction!(model::track, m)?)?;
    m.add_function(wrap_pyfunction!(frames::read_frames, m)?)?;
    m.add_function(wrap_pyfunction!(frames::read_ppm, m)?)?;
    m.add_function(wrap_pyfunction!(frames::read_raw, m)?)?;
    m.add_function(wrap_pyfunction!(eval::eval_argv, m)?)?;
    m.add_function(wrap_pyfunction!(batch::parse_batch_args, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
