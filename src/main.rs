//! The `legible` binary: parse, run, print errors with their causes, map
//! them to exit codes: 0 ok, 2 for anything the user can fix (a bad model
//! file, input, or argument; clap's own usage errors are 2 as well), 1 for
//! anything else.

mod commands;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = commands::Cli::parse();
    match commands::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {}", legible::error::chain(err.as_ref()));
            if err.downcast_ref::<legible::Error>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}
