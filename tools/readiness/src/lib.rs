//! `gaitd-readiness`: the readiness suite. It starts and owns a simulator and a daemon,
//! acts as their operator, observes every message between them, injects faults, and writes
//! a markdown and a JSON report (see README.md for every check's definition).

pub mod analysis;
pub mod checks;
pub mod cli;
pub mod flood;
pub mod limits;
pub mod observer;
pub mod procs;
pub mod report;
pub mod suite;

use std::process::ExitCode;

use clap::Parser;

/// The binary's whole life: parse, run, report, exit code (0 pass, 1 a check failed, 2
/// usage, set-up failure or interruption).
pub fn main_entry() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let cli = cli::Cli::parse_from(&args);
    if cli.list {
        for c in cli::Check::ALL {
            println!("{:>2} {:<22} {}", c.number(), c.name(), c.summary());
        }
        return ExitCode::SUCCESS;
    }
    if let Err(e) = cli::validate(&cli) {
        eprintln!("gaitd-readiness: {e:#}");
        return ExitCode::from(2);
    }
    let out = cli.out.clone();
    // A panic must still reap the children (their Drop runs while unwinding) and end in
    // exit 2 rather than a report claiming anything.
    let report = match std::panic::catch_unwind(|| suite::run(&cli, args.clone())) {
        Ok(r) => r,
        Err(_) => {
            eprintln!("gaitd-readiness: internal error (panic); no report written");
            return ExitCode::from(2);
        }
    };
    match report.write(&out) {
        Ok(()) => eprintln!(
            "gaitd-readiness: report in {} (readiness.md, readiness.json)",
            out.display()
        ),
        Err(e) => {
            eprintln!(
                "gaitd-readiness: cannot write the report to {}: {e}",
                out.display()
            );
            return ExitCode::from(2);
        }
    }
    print!("{}", report.to_markdown());
    if let Some(a) = &report.aborted {
        eprintln!("gaitd-readiness: {a}");
    }
    ExitCode::from(report.exit_code)
}
