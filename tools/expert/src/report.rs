//! The evaluation report: one CSV of every episode, a markdown summary and PNG figures.
//! Files are written beside their final name and renamed, so a crash leaves no half file.

use std::fmt::Write as _;
use std::path::Path;

use plotters::prelude::*;

use crate::eval::{Row, FRICTIONS, GRID_SPEEDS, PAYLOADS, PUSHES_NS, ROBUST_SPEED};
use crate::gait::Gait;
use crate::write_atomic;

/// Fonts the figures can use, in order of preference (DejaVu ships with most Linux images).
const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

fn opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, |x| format!("{x:.4}"))
}

pub fn csv(rows: &[Row]) -> String {
    let mut s = String::from(
        "suite,gait,theta1,theta2,theta3,freq_hz,speed,friction,payload_kg,push_ns,drive,fell,fell_at_s,\
         mean_vx,vx_err,vy_err,yaw_err,mean_power_w,cot,mpc_solves,mpc_failures,repro_rms_nm,torque_rms_nm,\
         action_clip_frac\n",
    );
    for r in rows {
        let e = &r.result;
        let _ = writeln!(
            s,
            "{},{},{:.4},{:.4},{:.4},{:.3},{:.4},{},{},{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.2},{},{},{},{:.4},{:.4},{:.5}",
            r.suite,
            r.gait,
            r.theta[0],
            r.theta[1],
            r.theta[2],
            r.freq_hz,
            r.speed,
            r.friction,
            r.payload_kg,
            r.push_ns,
            r.drive,
            e.fell,
            opt(e.fell_at_s),
            e.mean_vx,
            e.vx_err,
            e.vy_err,
            e.yaw_err,
            e.mean_power_w,
            opt(e.cot),
            e.mpc_solves,
            e.mpc_failures,
            e.repro_rms_nm,
            e.torque_rms_nm,
            e.action_clip_frac
        );
    }
    s
}

fn suite<'a>(rows: &'a [Row], name: &str) -> Vec<&'a Row> {
    rows.iter().filter(|r| r.suite == name).collect()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

fn grid_table(out: &mut String, rows: &[&Row]) {
    out.push_str(
        "| gait | speed (m/s) | fell | mean vx (m/s) | vx error (m/s) | yaw-rate error (rad/s) | CoT |\n",
    );
    out.push_str("|---|---|---|---|---|---|---|\n");
    for r in rows {
        let e = &r.result;
        let fell = match e.fell_at_s {
            Some(t) => format!("**yes** at {t:.1} s"),
            None => "no".into(),
        };
        if e.window_ticks == 0 {
            let _ = writeln!(out, "| {} | {:.1} | {} | — | — | — | — |", r.gait, r.speed, fell);
            continue;
        }
        let _ = writeln!(
            out,
            "| {} | {:.1} | {} | {:.3} | {:.3} | {:.3} | {} |",
            r.gait,
            r.speed,
            fell,
            e.mean_vx,
            e.vx_err,
            e.yaw_err,
            e.cot.map_or("n/a".into(), |c| format!("{c:.2}"))
        );
    }
}

fn fall_rate(rows: &[&Row], keep: impl Fn(&Row) -> bool) -> String {
    let sel: Vec<_> = rows.iter().filter(|r| keep(r)).collect();
    let fell = sel.iter().filter(|r| r.result.fell).count();
    format!("{fell}/{}", sel.len())
}

/// The markdown summary. `command` is the command line that produced it.
pub fn markdown(rows: &[Row], command: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Expert evaluation\n\nRegenerate with `{command}`.\n");
    s.push_str(
        "All runs: the project's Go1 MJCF in MuJoCo, 330 Hz control, 4 physics substeps, standing start, \
         0.5 s stand, then the command ramped at 1 m/s² and 1.5 s to settle before the window. Errors are \
         means of |measured − commanded| over the window (forward and lateral speed in the heading frame, \
         yaw rate from the gyro); CoT = mean Σ|τ·q̇| / (m·g·mean forward speed). A fall is the trunk below \
         0.12 m, tilted beyond 1 rad, or a non-foot part touching the ground.\n\n",
    );

    s.push_str("## Fixed gaits (frequency 3 Hz, duty 0.5), flat ground, torque drive\n\n");
    let grid = suite(rows, "grid");
    grid_table(&mut s, &grid);
    s.push_str("\n![fixed gaits](fixed_gaits.png)\n\n");

    let asp = suite(rows, "grid_action_space");
    if !asp.is_empty() {
        s.push_str("## The same grid driven through the learning action space\n\n");
        s.push_str(
            "Each tick the expert's torque is converted to a joint target under fixed Kp 20, Kd 0.5 \
             (Walk These Ways' gains and action scaling) and sent as such.\n\n",
        );
        grid_table(&mut s, &asp);
        let (mut rep, mut tau) = (0.0, 0.0);
        for r in &grid {
            rep += r.result.repro_rms_nm.powi(2);
            tau += r.result.torque_rms_nm.powi(2);
        }
        let n = grid.len().max(1) as f64;
        let clip = grid.iter().map(|r| r.result.action_clip_frac).fold(0.0, f64::max);
        let _ = writeln!(
            s,
            "\nTorque reproduction (grid, torque drive, every physics substep): RMS of (action-space PD torque − \
             expert torque) = {:.3} N·m against an expert torque RMS of {:.3} N·m ({:.1}%); largest fraction of \
             clipped action values in a cell: {:.4}.\n",
            (rep / n).sqrt(),
            (tau / n).sqrt(),
            100.0 * (rep / tau.max(1e-12)).sqrt(),
            clip
        );
    }

    let rnd = suite(rows, "random");
    if !rnd.is_empty() {
        let up = rnd.iter().filter(|r| !r.result.fell).count();
        let mut errs: Vec<f64> = rnd
            .iter()
            .filter(|r| !r.result.fell)
            .map(|r| r.result.vx_err)
            .collect();
        errs.sort_by(f64::total_cmp);
        let _ = writeln!(
            s,
            "## Continuous gaits: {} random gait vectors, f in [2, 4] Hz, speed in [0, 2] m/s\n\n\
             Stayed up: **{up}/{} ({:.1}%)**. Forward-speed error of those that stayed up: p50 {:.3}, p90 {:.3}, \
             max {:.3} m/s.\n",
            rnd.len(),
            rnd.len(),
            100.0 * up as f64 / rnd.len() as f64,
            percentile(&errs, 0.5),
            percentile(&errs, 0.9),
            errs.last().copied().unwrap_or(f64::NAN)
        );
        s.push_str("| speed band (m/s) | fell | vx error p50 (m/s) |\n|---|---|---|\n");
        for band in 0..4 {
            let (lo, hi) = (0.5 * band as f64, 0.5 * (band + 1) as f64);
            let inband: Vec<&&Row> = rnd.iter().filter(|r| r.speed >= lo && r.speed < hi).collect();
            let mut e: Vec<f64> = inband
                .iter()
                .filter(|r| !r.result.fell)
                .map(|r| r.result.vx_err)
                .collect();
            e.sort_by(f64::total_cmp);
            let fell = inband.iter().filter(|r| r.result.fell).count();
            let _ = writeln!(
                s,
                "| {lo:.1}–{hi:.1} | {fell}/{} | {:.3} |",
                inband.len(),
                percentile(&e, 0.5)
            );
        }
        s.push_str("\n![random gaits](random_gaits.png)\n\n");
    }

    let terr = suite(rows, "robust_terrain");
    let push = suite(rows, "robust_push");
    if !terr.is_empty() {
        let _ = writeln!(s, "## Robustness at {ROBUST_SPEED} m/s (falls / runs)\n");
        s.push_str("| gait |");
        for f in FRICTIONS {
            let _ = write!(s, " friction {f} |");
        }
        for p in PAYLOADS {
            let _ = write!(s, " payload {p} kg |");
        }
        for p in PUSHES_NS {
            let _ = write!(s, " push {p} N·s |");
        }
        s.push_str("\n|---|");
        for _ in 0..FRICTIONS.len() + PAYLOADS.len() + PUSHES_NS.len() {
            s.push_str("---|");
        }
        s.push('\n');
        for (name, _) in Gait::named() {
            let _ = write!(s, "| {name} |");
            for f in FRICTIONS {
                let _ = write!(
                    s,
                    " {} |",
                    fall_rate(&terr, |r| r.gait == name && r.friction == f)
                );
            }
            for p in PAYLOADS {
                let _ = write!(
                    s,
                    " {} |",
                    fall_rate(&terr, |r| r.gait == name && r.payload_kg == p)
                );
            }
            for p in PUSHES_NS {
                let _ = write!(s, " {} |", fall_rate(&push, |r| r.gait == name && r.push_ns == p));
            }
            s.push('\n');
        }
        s.push_str(
            "\nFriction and payload columns: each cell covers the other factor's three or four values \
             (friction × payload is a full grid); pushes are lateral, 0.1 s long, at a random time, on \
             friction 0.8 without payload.\n",
        );
    }
    s
}

pub fn register_font() -> Result<(), String> {
    let path = FONT_PATHS
        .iter()
        .find(|p| Path::new(p).exists())
        .ok_or_else(|| format!("no TrueType font for the figures; looked for {FONT_PATHS:?}"))?;
    let bytes = std::fs::read(path).map_err(|e| format!("{path}: {e}"))?;
    // plotters keeps fonts for the life of the process.
    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
    plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
        .map_err(|_| format!("{path} is not a usable font"))
}

const COLORS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
];

type PlotResult = Result<(), Box<dyn std::error::Error>>;

fn grid_figure(path: &Path, grid: &[&Row]) -> PlotResult {
    let root = BitMapBackend::new(path, (1500, 450)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 3));
    type Metric = fn(&Row) -> Option<f64>;
    let metrics: [(&str, Metric); 3] = [
        ("forward-speed error (m/s)", |r| {
            (r.result.window_ticks > 0).then_some(r.result.vx_err)
        }),
        ("yaw-rate error (rad/s)", |r| {
            (r.result.window_ticks > 0).then_some(r.result.yaw_err)
        }),
        ("cost of transport", |r| r.result.cot),
    ];
    for (panel, (label, metric)) in panels.iter().zip(metrics) {
        let ymax = grid
            .iter()
            .filter_map(|r| metric(r))
            .fold(0.0f64, f64::max)
            .max(1e-3)
            * 1.15;
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("{label}; open circle: fell"), ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(0.3f64..2.2f64, 0f64..ymax)?;
        chart
            .configure_mesh()
            .x_desc("commanded speed (m/s)")
            .y_desc(label)
            .draw()?;
        for (i, (name, _)) in Gait::named().iter().enumerate() {
            let c = COLORS[i];
            let pts: Vec<(f64, f64, bool)> = GRID_SPEEDS
                .iter()
                .filter_map(|&v| {
                    let r = grid.iter().find(|r| r.gait == *name && r.speed == v)?;
                    if r.result.window_ticks == 0 {
                        return None;
                    }
                    Some((v, metric(r)?, r.result.fell))
                })
                .collect();
            chart
                .draw_series(LineSeries::new(pts.iter().map(|p| (p.0, p.1)), c.stroke_width(2)))?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            chart.draw_series(pts.iter().map(|p| {
                let style = if p.2 { c.stroke_width(2) } else { c.filled() };
                Circle::new((p.0, p.1), if p.2 { 7 } else { 4 }, style)
            }))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperLeft)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

fn random_figure(path: &Path, rnd: &[&Row]) -> PlotResult {
    let root = BitMapBackend::new(path, (1100, 450)).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(550);
    let up: Vec<f64> = rnd
        .iter()
        .filter(|r| !r.result.fell)
        .map(|r| r.result.vx_err)
        .collect();
    let bins = 20usize;
    let top = up.iter().copied().fold(0.05f64, f64::max) * 1.05;
    let width = top / bins as f64;
    let mut counts = vec![0u32; bins];
    for e in &up {
        counts[((e / width) as usize).min(bins - 1)] += 1;
    }
    let cmax = counts.iter().copied().max().unwrap_or(1).max(1);
    let mut chart = ChartBuilder::on(&left)
        .caption("forward-speed error, runs that stayed up", ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..top, 0u32..cmax + 1)?;
    chart
        .configure_mesh()
        .x_desc("mean |vx − command| (m/s)")
        .y_desc("runs")
        .draw()?;
    chart.draw_series(counts.iter().enumerate().map(|(i, &c)| {
        let x0 = i as f64 * width;
        Rectangle::new([(x0, 0), (x0 + width * 0.95, c)], COLORS[0].filled())
    }))?;

    let emax = rnd.iter().map(|r| r.result.vx_err).fold(0.05f64, f64::max) * 1.1;
    let mut chart = ChartBuilder::on(&right)
        .caption("error against commanded speed (x: fell)", ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..2.05f64, 0f64..emax)?;
    chart
        .configure_mesh()
        .x_desc("commanded speed (m/s)")
        .y_desc("vx error (m/s)")
        .draw()?;
    chart.draw_series(
        rnd.iter()
            .filter(|r| !r.result.fell)
            .map(|r| Circle::new((r.speed, r.result.vx_err), 3, COLORS[0].filled())),
    )?;
    chart.draw_series(rnd.iter().filter(|r| r.result.fell).map(|r| {
        Cross::new(
            (r.speed, r.result.vx_err.min(emax * 0.98)),
            5,
            COLORS[3].stroke_width(2),
        )
    }))?;
    root.present()?;
    Ok(())
}

/// Writes `expert_eval.csv`, `expert_eval.md`, `fixed_gaits.png` and `random_gaits.png` into
/// `dir` (created if missing). Figures are drawn to a temporary name and renamed.
pub fn write(dir: &Path, rows: &[Row], command: &str) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    write_atomic(&dir.join("expert_eval.csv"), csv(rows).as_bytes())?;
    register_font()?;
    let figures: [(&str, &str); 2] = [("fixed_gaits.png", "grid"), ("random_gaits.png", "random")];
    for (name, which) in figures {
        let sel = suite(rows, which);
        if sel.is_empty() {
            continue;
        }
        gaitd_service::files::write_atomic_via(&dir.join(name), |tmp| {
            let drawn = if which == "grid" {
                grid_figure(tmp, &sel)
            } else {
                random_figure(tmp, &sel)
            };
            drawn.map_err(|e| std::io::Error::other(e.to_string()))
        })
        .map_err(|e| e.to_string())?;
    }
    write_atomic(&dir.join("expert_eval.md"), markdown(rows, command).as_bytes())?;
    Ok(())
}
