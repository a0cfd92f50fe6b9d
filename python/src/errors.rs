//! Python exceptions of the package: `trackon.TrackonError` and its
//! subclasses `InputError` (also a `ValueError`) and `FileError` (also an
//! `OSError`), defined in `trackon/_errors.py` and raised from here with the
//! CLI's messages.

use pyo3::prelude::*;
use std::path::Path;
use trackon_cli::run::Failure;

/// Which exception class a failure raises.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Bad input: arguments, arrays, malformed file contents.
    Input,
    /// A file that cannot be opened, read or written.
    File,
    /// Anything else (`TrackonError` itself).
    Other,
}

/// A `trackon` exception of `kind` carrying `msg`.
pub fn err(kind: Kind, msg: impl Into<String>) -> PyErr {
    let msg = msg.into();
    let class = match kind {
        Kind::Input => "InputError",
        Kind::File => "FileError",
        Kind::Other => "TrackonError",
    };
    Python::with_gil(|py| {
        match py
            .import("trackon._errors")
            .and_then(|m| m.getattr(class))
            .and_then(|c| c.call1((msg.clone(),)))
        {
            Ok(e) => PyErr::from_value(e),
            Err(e) => e,
        }
    })
}

/// A bad-input exception (`InputError`, a `ValueError`).
pub fn input(msg: impl Into<String>) -> PyErr {
    err(Kind::Input, msg)
}

/// `FileError` when `path` cannot be opened, else `InputError` (the file
/// opens, so its contents are what is wrong).
pub fn about_file(path: &Path, msg: impl Into<String>) -> PyErr {
    let opens = if path.is_dir() {
        std::fs::read_dir(path).is_ok()
    } else {
        std::fs::File::open(path).is_ok()
    };
    err(if opens { Kind::Input } else { Kind::File }, msg)
}

/// The exception of a CLI failure: usage errors are bad input; other
/// failures are `FileError` when `path` (the file the step reads) cannot be
/// opened, else `InputError`.
pub fn failure(f: Failure, path: Option<&Path>) -> PyErr {
    match f {
        Failure::Usage(m) => input(m),
        Failure::Input(m) => match path {
            Some(p) => about_file(p, m),
            None => input(m),
        },
        Failure::BrokenPipe => err(Kind::File, "writing output: broken pipe"),
    }
}
