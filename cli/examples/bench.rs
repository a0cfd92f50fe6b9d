//! Stand-alone `trackon bench` until the subcommand is wired into the
//! binary: `cargo run --release -p trackon --example bench -- --json`.

use clap::Parser;

#[derive(Parser, Debug)]
struct Cli {
    #[command(flatten)]
    args: trackon_cli::bench::BenchArgs,
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = trackon_cli::bench::bench(cli.args) {
        eprintln!("trackon bench: {e:?}");
        std::process::exit(1);
    }
}
