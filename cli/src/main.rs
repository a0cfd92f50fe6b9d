//! `trackon`: online point tracking from the command line.
#![forbid(unsafe_code)]

use clap::Parser;
use std::process::ExitCode;
use trackon_cli::args::{Cli, Command};
use trackon_cli::run::{Failure, run};
use trackon_kernels::alloc_count::CountingAlloc;

/// Counts heap allocations for `trackon bench` (two relaxed atomic adds per
/// allocation on top of the system allocator).
#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

fn main() -> ExitCode {
    // A bug must not print a raw panic report: say so in one line.
    std::panic::set_hook(Box::new(|info| {
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_default();
        let at = info
            .location()
            .map(|l| format!(" ({}:{})", l.file(), l.line()))
            .unwrap_or_default();
        eprintln!("trackon: internal error{at}: {msg}");
    }));
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let verb = match &cli.command {
        Command::Track(_) => "track",
        Command::Inspect(_) => "inspect",
        Command::Convert(_) => "convert",
        Command::Eval(_) => "eval",
        Command::Bench(_) => "bench",
    };
    match std::panic::catch_unwind(|| run(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(Failure::BrokenPipe)) => ExitCode::SUCCESS,
        Ok(Err(Failure::Usage(m))) => {
            eprintln!("trackon {verb}: {m}");
            ExitCode::from(2)
        }
        Ok(Err(Failure::Input(m))) => {
            eprintln!("trackon {verb}: error: {m}");
            ExitCode::from(1)
        }
        Err(_) => ExitCode::from(1),
    }
}
