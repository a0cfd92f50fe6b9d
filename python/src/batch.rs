//! `python -m trackon.batch`: the command line (clap, the CLI's track flags
//! plus the batch's own) and one worker that loads the model once and runs
//! the CLI's track loop (`trackon_cli::session::track_stream`) per input.

use crate::errors::{Kind, err, failure, input};
use clap::{Arg, ArgAction, Args, Command, FromArgMatches, value_parser};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;
use trackon_cli::args::TrackArgs;
use trackon_cli::frames::DirSource;
use trackon_cli::output::Format;
use trackon_cli::run::{PreparedTrack, prepare_track};
use trackon_cli::session::{SessionOptions, track_stream};

/// The track flags a batch sets itself per input.
const SET_PER_INPUT: [&str; 6] = ["frames", "stdin", "size", "output", "overlay", "progress"];

/// The batch command line: `trackon track`'s flags (those naming one input
/// or output hidden) and `--ray`, `--address`, `--num-workers`, `--out`,
/// `INPUT...`.
fn command() -> Command {
    let cmd = Command::new("python -m trackon.batch")
        .about(
            "Track the same queries through many frame directories: DIR/<input name>.jsonl each, \
             byte-identical to `trackon track --format jsonl` on that input.",
        )
        .arg(
            Arg::new("ray")
                .long("ray")
                .action(ArgAction::SetTrue)
                .help("Spread the inputs over Ray actors (pip install \"./python[ray]\")"),
        )
        .arg(
            Arg::new("address")
                .long("address")
                .value_name("ADDR")
                .requires("ray")
                .help("Ray cluster to join (`auto`: the running one); none starts a local one"),
        )
        .arg(
            Arg::new("num_workers")
                .long("num-workers")
                .value_name("N")
                .requires("ray")
                .value_parser(value_parser!(usize))
                .help("Ray actors, each loading the model once [default: the cluster's CPUs / --threads]"),
        )
        .arg(
            Arg::new("out")
                .long("out")
                .value_name("DIR")
                .required(true)
                .value_parser(value_parser!(PathBuf))
                .help("Directory of the outputs (created)"),
        )
        .arg(
            Arg::new("inputs")
                .value_name("INPUT")
                .num_args(1..)
                .required(true)
                .value_parser(value_parser!(PathBuf))
                .help("Frame directories (PNG/JPEG/PPM, natural order)"),
        );
    let mut cmd = TrackArgs::augment_args(cmd);
    for id in SET_PER_INPUT {
        cmd = cmd.mut_arg(id, |a| {
            a.required(false)
                .required_unless_present(clap::builder::Resettable::<clap::Id>::Reset)
                .hide(true)
        });
    }
    cmd
}

/// The parsed batch command line.
struct BatchArgs {
    track: TrackArgs,
    ray: bool,
    address: Option<String>,
    num_workers: Option<usize>,
    out: PathBuf,
    inputs: Vec<PathBuf>,
}

/// Parses `argv` (without the program name): `Err((exit code, text))` for
/// `--help` (0) and usage errors (2).
fn parse(argv: &[String]) -> Result<BatchArgs, (i32, String)> {
    let m = command()
        .no_binary_name(true)
        .try_get_matches_from(argv)
        .map_err(|e| (e.exit_code(), e.render().to_string()))?;
    let track = TrackArgs::from_arg_matches(&m).map_err(|e| (2, e.render().to_string()))?;
    let usage = |m: String| (2, format!("error: {m}\n"));
    if let Some(id) = SET_PER_INPUT
        .iter()
        .find(|id| m.value_source(id) == Some(clap::parser::ValueSource::CommandLine))
    {
        return Err(usage(format!(
            "--{} is set per input by the batch and cannot be given",
            id.replace('_', "-")
        )));
    }
    if track.format != Format::Jsonl {
        return Err(usage("the batch writes --format jsonl only".into()));
    }
    if m.get_one::<usize>("num_workers") == Some(&0) {
        return Err(usage("--num-workers needs N ≥ 1".into()));
    }
    Ok(BatchArgs {
        ray: m.get_flag("ray"),
        address: m.get_one::<String>("address").cloned(),
        num_workers: m.get_one::<usize>("num_workers").copied(),
        out: m.get_one::<PathBuf>("out").cloned().expect("required"),
        inputs: m
            .get_many::<PathBuf>("inputs")
            .expect("required")
            .cloned()
            .collect(),
        track,
    })
}

/// Parses the batch command line (`argv` without the program name).
///
/// Returns a dict: `ray`, `address`, `num_workers`, `threads`, `out`,
/// `inputs` on success; `exit` and `message` for `--help` (exit 0) or a
/// usage error (exit 2).
#[pyfunction]
pub fn parse_batch_args<'py>(py: Python<'py>, argv: Vec<String>) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    match parse(&argv) {
        Ok(a) => {
            d.set_item("ray", a.ray)?;
            d.set_item("address", a.address)?;
            d.set_item("num_workers", a.num_workers)?;
            d.set_item("threads", a.track.threads)?;
            d.set_item("out", a.out)?;
            d.set_item("inputs", a.inputs)?;
        }
        Err((code, message)) => {
            d.set_item("exit", code)?;
            d.set_item("message", message)?;
        }
    }
    Ok(d)
}

/// One batch worker: the model of the batch's flags, loaded once, and the
/// queries; `run` tracks one frame directory into one output file.
#[pyclass(module = "trackon._native", frozen)]
pub struct BatchWorker {
    prepared: PreparedTrack,
    session: SessionOptions,
}

#[pymethods]
impl BatchWorker {
    /// Loads the model the batch command line `argv` names (as
    /// `trackon track` does: queries checked first, then every tensor).
    #[new]
    fn new(py: Python<'_>, argv: Vec<String>) -> PyResult<Self> {
        let a = parse(&argv).map_err(|(_, m)| input(m.trim().to_string()))?;
        let checkpoint = a.track.checkpoint.clone();
        let prepared = py
            .allow_threads(|| prepare_track(&a.track))
            .map_err(|f| failure(f, Some(&checkpoint)))?;
        let session = SessionOptions::from_args(&a.track, false);
        Ok(Self { prepared, session })
    }

    /// Tracks the frame directory `input` into `output` (JSON lines, as
    /// `trackon track --format jsonl --output OUTPUT` writes); returns
    /// `{"frames", "queries", "seconds"}`. What was written before a failure
    /// is kept. The GIL is released while it runs.
    fn run<'py>(
        &self,
        py: Python<'py>,
        input: PathBuf,
        output: PathBuf,
    ) -> PyResult<Bound<'py, PyDict>> {
        let p = &self.prepared;
        let summary = py
            .allow_threads(|| {
                let mut source =
                    DirSource::new(&input).map_err(trackon_cli::run::Failure::Input)?;
                let mut tracker = p.model.tracker(p.opts);
                track_stream(
                    &mut *tracker,
                    &mut source,
                    p.queries.clone(),
                    &self.session,
                    || {
                        let f = std::fs::File::create(&output).map_err(|e| {
                            trackon_cli::run::Failure::Input(format!(
                                "output {}: {e}",
                                output.display()
                            ))
                        })?;
                        Ok(Box::new(f) as Box<dyn std::io::Write>)
                    },
                )
            })
            .map_err(|f| match f {
                trackon_cli::run::Failure::Input(m) if m.starts_with("output ") => {
                    err(Kind::File, m)
                }
                f => failure(f, Some(&input)),
            })?;
        let d = PyDict::new(py);
        d.set_item("frames", summary.frames)?;
        d.set_item("queries", summary.queries)?;
        d.set_item("seconds", summary.seconds)?;
        Ok(d)
    }
}
