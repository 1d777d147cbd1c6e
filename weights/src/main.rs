//! `gaitd-weights random` writes random dreamer weights; `gaitd-weights check` validates a
//! weights directory (exit 2 if it is not valid).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use gaitd_weights::{obs, Role, PAPER_HIDDEN};

#[derive(Parser)]
#[command(name = "gaitd-weights", version, about = "Write or check dreamer weights")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Write random weights of the right shapes to a new directory.
    Random {
        /// Directory to create (must not already hold weights).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Hidden layer sizes, comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = PAPER_HIDDEN)]
        hidden: Vec<usize>,
    },
    /// Load and validate a weights directory.
    Check { dir: PathBuf },
}

fn main() -> ExitCode {
    match Cli::parse().cmd {
        Cmd::Random { out, seed, hidden } => match gaitd_weights::write_random(&out, seed, &hidden) {
            Ok(s) => {
                println!("wrote {}: {s}, seed {seed}", out.display());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("gaitd-weights: {e}");
                ExitCode::from(1)
            }
        },
        Cmd::Check { dir } => match gaitd_weights::load(&dir) {
            Ok(d) => {
                let m = &d.manifest;
                println!("{}: valid {} v{}", dir.display(), m.format, m.format_version);
                println!(
                    "  observation: {} floats × {} frames, layout hash {:#018x}",
                    obs::OBS_DIM,
                    m.observation.history,
                    obs::OBS_LAYOUT_HASH
                );
                println!("  tensors: {}, {} bytes", m.tensors, m.tensors_bytes);
                println!(
                    "  control: dt {} s, kp {}, kd {}, action clip {}",
                    m.control.dt_s, m.control.kp, m.control.kd, m.control.action_clip
                );
                let r = &m.reward;
                println!(
                    "  reward: {} scaled by {:?}, value γ {}",
                    r.terms.join(", "),
                    r.scales,
                    r.gamma
                );
                if let Some(t) = &m.training {
                    let mut parts = Vec::new();
                    if let Some(tool) = &t.tool {
                        parts.push(tool.clone());
                    }
                    if let Some(c) = &t.created_utc {
                        parts.push(c.clone());
                    }
                    for (what, v) in [("episodes", t.episodes), ("ticks", t.ticks), ("seed", t.seed)] {
                        if let Some(v) = v {
                            parts.push(format!("{what} {v}"));
                        }
                    }
                    if let Some(d) = t.dagger_rounds {
                        parts.push(format!("DAgger rounds {d}"));
                    }
                    parts.extend(t.metrics.iter().map(|(k, v)| format!("{k} {v}")));
                    println!("  training: {}", parts.join(", "));
                }
                for role in Role::ALL {
                    let net = d.network(role);
                    let spec = net.spec();
                    let sizes: Vec<String> = spec.sizes.iter().map(|s| s.to_string()).collect();
                    let acts: Vec<&str> = spec.activations.iter().map(|a| a.name()).collect();
                    println!(
                        "  {:<8} {:<22} {:<24} {} parameters",
                        role.name(),
                        sizes.join(" → "),
                        acts.join(","),
                        net.parameters()
                    );
                }
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("gaitd-weights: {}: invalid: {e}", dir.display());
                ExitCode::from(2)
            }
        },
    }
}
