//! `trackon.eval`: the CLI's evaluation (`trackon_cli::eval::evaluate`)
//! driven by the same flags.

use crate::errors::{failure, input};
use clap::{Args, FromArgMatches};
use pyo3::prelude::*;
use trackon_cli::eval::{EvalArgs, evaluate, write_json};

/// Runs `trackon eval` with `argv` (its flags, without the program name):
/// the report goes to stdout when `verbose`; returns the `--json` document
/// as JSON text (metrics as fractions). `--json OUT` also writes it there.
/// The GIL is released while it runs.
#[pyfunction]
#[pyo3(signature = (argv, verbose=false, progress=false))]
pub fn eval_argv(
    py: Python<'_>,
    argv: Vec<String>,
    verbose: bool,
    progress: bool,
) -> PyResult<String> {
    let cmd = EvalArgs::augment_args(clap::Command::new("trackon.eval").no_binary_name(true));
    let matches = cmd
        .try_get_matches_from(&argv)
        .map_err(|e| input(e.render().to_string().trim().to_string()))?;
    let a = EvalArgs::from_arg_matches(&matches).map_err(|e| input(e.to_string()))?;
    let doc = py.allow_threads(|| {
        let mut out: Box<dyn std::io::Write> = if verbose {
            Box::new(std::io::stdout())
        } else {
            Box::new(std::io::sink())
        };
        evaluate(&a, &mut *out, progress)
    });
    let doc = doc.map_err(|f| {
        // The file that cannot be opened is the culprit; else the contents.
        let unreadable = [Some(&a.dataset), Some(&a.checkpoint), a.config.as_ref()]
            .into_iter()
            .flatten()
            .find(|p| {
                if p.is_dir() {
                    std::fs::read_dir(p).is_err()
                } else {
                    std::fs::File::open(p).is_err()
                }
            })
            .cloned();
        failure(f, unreadable.as_deref())
    })?;
    if let Some(path) = &a.json {
        write_json(path, &doc).map_err(|f| failure(f, None))?;
    }
    serde_json::to_string(&doc).map_err(|e| input(format!("json: {e}")))
}
