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
            exit_code(&err)
        }
    }
}

/// The one place errors become exit codes: 2 for any of the library's
/// errors (its [`legible::error::ErrorKind`], whichever crate raised it),
/// 1 for anything else.
fn exit_code(err: &anyhow::Error) -> ExitCode {
    match err.chain().find_map(legible::error::kind_of) {
        Some(_) => ExitCode::from(2),
        None => ExitCode::from(1),
    }
}
