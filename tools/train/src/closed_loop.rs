//! The clone (or the planner) in closed loop through the real processes: `gaitd --mode policy`
//! (or `--mode mppi` with a planner profile) beside `gaitd-sim --lockstep` over shared memory, one scenario per cell (lying start, stand,
//! WALK with a fixed gait, the speed ramped at 1 m/s², then a measured window), two pairs at
//! a time. Each cell is judged from the simulator's episode log, as the expert's evaluation
//! judges its episodes (same fall rule, heading-frame speed, CoT = mean Σ|τ·q̇| / (m·g·v̄)).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use gaitd_expert::gait::Gait;
use serde::Serialize;

/// Stand-up time before WALK, s (the daemon's stand controller from lying).
pub const WALK_AT_S: f64 = 4.0;
pub const ACCEL: f64 = 1.0;
pub const SETTLE_S: f64 = 1.5;

/// What drives the robot in the cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
pub enum Driver {
    /// `gaitd --mode policy`: the cloned policy.
    Policy,
    /// `gaitd --mode mppi --profile realtime`.
    MppiRealtime,
    /// `gaitd --mode mppi --profile paper` (the paper's budget; slow where the CPU is).
    MppiPaper,
}

impl Driver {
    fn daemon_args(self) -> &'static [&'static str] {
        match self {
            Driver::Policy => &["--mode", "policy"],
            Driver::MppiRealtime => &["--mode", "mppi", "--profile", "realtime"],
            Driver::MppiPaper => &["--mode", "mppi", "--profile", "paper"],
        }
    }

    /// The daemon config a cell runs without `--config` (from the workspace root, as the
    /// expert's results): the planner's as `gaitd-demo` runs it on the trained weights
    /// (`tools/demo/mppi-trained.toml`: with the profile's own sampling the trot falls within
    /// a second of WALK); none for the clone.
    pub fn default_config(self) -> Option<PathBuf> {
        match self {
            Driver::Policy => None,
            Driver::MppiRealtime | Driver::MppiPaper => Some(PathBuf::from("tools/demo/mppi-trained.toml")),
        }
    }

    /// The report's name for it.
    fn label(self) -> &'static str {
        match self {
            Driver::Policy => "clone",
            Driver::MppiRealtime | Driver::MppiPaper => "mppi",
        }
    }
}

/// The daemon every cell runs: what drives, its config (none: the daemon's defaults) and
/// weights.
#[derive(Debug, Clone, Copy)]
pub struct Daemon<'a> {
    pub driver: Driver,
    pub config: Option<&'a Path>,
    pub weights: &'a Path,
}

#[derive(Debug, Clone, Serialize)]
pub struct CellSpec {
    pub name: String,
    pub theta: [f64; 3],
    pub freq_hz: f64,
    pub speed: f64,
    pub window_s: f64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct CellResult {
    pub fell: bool,
    pub fell_at_s: Option<f64>,
    pub mean_vx: f64,
    pub vx_err: f64,
    pub yaw_err: f64,
    pub mean_power_w: f64,
    pub cot: Option<f64>,
    pub window_ticks: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub spec: CellSpec,
    pub result: CellResult,
}

impl CellSpec {
    fn walk_end(&self) -> f64 {
        WALK_AT_S + self.speed / ACCEL + SETTLE_S
    }

    /// The scenario: stand, WALK with the gait, the ramp in 0.05 s steps, then hold.
    pub fn scenario(&self) -> String {
        let mut s = String::new();
        let duration = self.walk_end() + self.window_s;
        let _ = writeln!(s, "duration_s = {duration}\nseed = 1\ninitial_pose = \"lying\"\n");
        let _ = writeln!(s, "[[commands]]\nt = 0.0\nmode = \"stand\"\n");
        let g = self.theta;
        let steps = (self.speed / ACCEL / 0.05).ceil() as usize;
        for k in 0..=steps {
            let t = WALK_AT_S + k as f64 * 0.05;
            let v = (ACCEL * k as f64 * 0.05).min(self.speed);
            let _ = writeln!(
                s,
                "[[commands]]\nt = {t}\nmode = \"walk\"\nvx = {v}\ngait = [{}, {}, {}]\ngait_freq_hz = {}\n",
                g[0], g[1], g[2], self.freq_hz
            );
        }
        s
    }
}

/// Columns of the episode log this judge reads.
struct Log {
    time: usize,
    pos_z: usize,
    quat: usize,
    vel_world: usize,
    ang_body: usize,
    power: usize,
    fallen: usize,
}

fn judge(csv: &str, spec: &CellSpec, mass: f64) -> Result<CellResult> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().context("empty episode log")?.split(',').collect();
    let col = |n: &str| {
        header
            .iter()
            .position(|h| *h == n)
            .with_context(|| format!("episode log lacks {n}"))
    };
    let c = Log {
        time: col("sim_time_s")?,
        pos_z: col("truth_base_pos_z")?,
        quat: col("truth_base_quat_w")?,
        vel_world: col("truth_base_lin_vel_world_x")?,
        ang_body: col("truth_base_ang_vel_body_x")?,
        power: col("truth_power_w")?,
        fallen: col("truth_fallen")?,
    };
    let start = spec.walk_end();
    let mut r = CellResult::default();
    let (mut n, mut vx_sum, mut err, mut yaw, mut pow) = (0usize, 0.0, 0.0, 0.0, 0.0);
    let mut stood = false;
    for line in lines {
        let v: Vec<f64> = line
            .split(',')
            .map(|x| x.parse::<f64>().unwrap_or(f64::NAN))
            .collect();
        let t = v[c.time];
        let [w, x, y, z] = [v[c.quat], v[c.quat + 1], v[c.quat + 2], v[c.quat + 3]];
        stood |= v[c.pos_z] > 0.2;
        let tilt = 1.0 - 2.0 * (x * x + y * y) < gaitd_expert::episode::FALL_TILT_RAD.cos();
        let low = stood && v[c.pos_z] < gaitd_expert::episode::FALL_HEIGHT_M;
        if v[c.fallen] != 0.0 || (t >= WALK_AT_S && (tilt || low)) || !w.is_finite() {
            r.fell = true;
            r.fell_at_s = Some(t);
            break;
        }
        if t >= start {
            let yaw_angle = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
            let (s, co) = yaw_angle.sin_cos();
            let vx = co * v[c.vel_world] + s * v[c.vel_world + 1];
            n += 1;
            vx_sum += vx;
            err += (vx - spec.speed).abs();
            yaw += v[c.ang_body + 2].abs();
            pow += v[c.power];
        }
    }
    if n > 0 {
        let nf = n as f64;
        r.mean_vx = vx_sum / nf;
        r.vx_err = err / nf;
        r.yaw_err = yaw / nf;
        r.mean_power_w = pow / nf;
        r.cot = (r.mean_vx > 0.05).then(|| r.mean_power_w / (mass * 9.81 * r.mean_vx));
    }
    r.window_ticks = n;
    Ok(r)
}

/// Runs one cell's pair of processes in `dir`; returns the verdict.
fn run_cell(
    bin: &Path,
    setup: &Daemon,
    spec: &CellSpec,
    dir: &Path,
    tag: usize,
    mass: f64,
) -> Result<CellResult> {
    std::fs::create_dir_all(dir)?;
    let scen = dir.join(format!("cell-{tag}.toml"));
    std::fs::write(&scen, spec.scenario())?;
    let log = dir.join(format!("cell-{tag}.csv"));
    let prefix = format!("gaitd-cl-{}-{tag}", std::process::id());
    let ticks = ((spec.walk_end() + spec.window_s) * 330.0).round() as u64;
    let mut sim = Command::new(bin.join("gaitd-sim"))
        .args(["--lockstep", "--prefix", &prefix, "--scenario"])
        .arg(&scen)
        .arg("--log")
        .arg(&log)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .context("starting gaitd-sim (make build)")?;
    let daemon_log = dir.join(format!("cell-{tag}.gaitd.log"));
    let mut daemon = Command::new(bin.join("gaitd"))
        .args([
            "--lockstep",
            "--prefix",
            &prefix,
            "--max-ticks",
            &ticks.to_string(),
        ])
        .args(setup.driver.daemon_args())
        .args(
            setup
                .config
                .map(|c| ["--config".as_ref(), c.as_os_str()])
                .into_iter()
                .flatten(),
        )
        .arg("--weights")
        .arg(setup.weights)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&daemon_log)?)
        .spawn()
        .context("starting gaitd")?;
    // Either may end first: the daemon after its ticks, the simulator when its scenario ends
    // or the robot falls (then the lockstep daemon waits for a state that never comes).
    let (mut d_status, mut s_status) = (None, None);
    let mut grace: Option<std::time::Instant> = None;
    while d_status.is_none() || s_status.is_none() {
        if d_status.is_none() {
            d_status = daemon.try_wait()?;
        }
        if s_status.is_none() {
            s_status = sim.try_wait()?;
        }
        if grace.is_none() && (d_status.is_some() || s_status.is_some()) {
            grace = Some(std::time::Instant::now() + Duration::from_secs(2));
        }
        if grace.is_some_and(|g| std::time::Instant::now() > g) {
            if s_status.is_none() {
                let _ = sim.kill();
                s_status = Some(sim.wait()?);
            }
            if d_status.is_none() {
                let _ = daemon.kill();
                d_status = Some(daemon.wait()?);
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let (d_status, status) = (
        d_status.context("gaitd status")?,
        s_status.context("gaitd-sim status")?,
    );
    let d_err = std::fs::read_to_string(&daemon_log).unwrap_or_default();
    // A daemon stopped because the simulator had ended is fine; one that failed on its own is not.
    if !d_status.success() && d_status.code().is_some() {
        bail!("gaitd exited {d_status}: {}", d_err.lines().last().unwrap_or(""));
    }
    let _ = std::fs::remove_file(&daemon_log);
    let text = std::fs::read_to_string(&log)
        .with_context(|| format!("episode log of cell {tag} (simulator exited {status})"))?;
    let r = judge(&text, spec, mass)?;
    let _ = std::fs::remove_file(&log);
    let _ = std::fs::remove_file(&scen);
    Ok(r)
}

/// The named gaits at `speeds` and `random` gait vectors of the expert's distribution
/// (θ uniform, f in [2, 4] Hz, speed in [0, 2] m/s), seeded.
pub fn cells(speeds: &[f64], random: usize, window_s: f64, seed: u64) -> Vec<CellSpec> {
    let mut out = Vec::new();
    for (name, g) in Gait::named() {
        for &v in speeds {
            out.push(CellSpec {
                name: name.into(),
                theta: g.theta,
                freq_hz: g.freq_hz,
                speed: v,
                window_s,
            });
        }
    }
    let mut rng = <rand_xoshiro::Xoshiro256PlusPlus as rand_core::SeedableRng>::seed_from_u64(seed);
    for _ in 0..random {
        let mut u = |lo, hi| gaitd_expert::uniform(&mut rng, lo, hi);
        let theta = [u(0.0, 1.0), u(0.0, 1.0), u(0.0, 1.0)];
        let freq_hz = u(2.0, 4.0);
        let speed = u(0.0, 2.0);
        out.push(CellSpec {
            name: "random".into(),
            theta,
            freq_hz,
            speed,
            window_s,
        });
    }
    out
}

/// Runs every cell, `parallel` pairs at a time.
pub fn run(
    bin: &Path,
    daemon: &Daemon,
    specs: &[CellSpec],
    work: &Path,
    parallel: usize,
) -> Result<Vec<Cell>> {
    let mass = gaitd_sim::model::Go1Model::builtin(&gaitd_sim::model::PhysicsParams::default())?.total_mass();
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<CellResult>>>> =
        Mutex::new((0..specs.len()).map(|_| None).collect());
    let bar = indicatif::ProgressBar::new(specs.len() as u64);
    std::thread::scope(|s| {
        for _ in 0..parallel.max(1) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= specs.len() {
                    break;
                }
                let r = run_cell(bin, daemon, &specs[i], work, i, mass);
                bar.inc(1);
                if let Ok(mut v) = results.lock() {
                    v[i] = Some(r);
                }
            });
        }
    });
    bar.finish_and_clear();
    let results = results
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a worker panicked"))?;
    specs
        .iter()
        .zip(results)
        .map(|(s, r)| {
            Ok(Cell {
                spec: s.clone(),
                result: r
                    .context("cell not run")?
                    .with_context(|| format!("cell {} {:?} at {} m/s", s.name, s.theta, s.speed))?,
            })
        })
        .collect()
}

/// One cell of the expert's evaluation grid (`tools/expert/results/expert_eval.csv`).
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertCell {
    pub gait: String,
    pub speed: f64,
    pub fell: bool,
    pub vx_err: f64,
    pub cot: Option<f64>,
}

/// The expert's two named-gait grids: driving torques (its own controller, the reference
/// the acceptance compares with) and through the clone's action space (its joint targets
/// under the weights' Kp/Kd, what a perfect clone could at best reproduce).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExpertGrid {
    pub torque: Vec<ExpertCell>,
    pub action_space: Vec<ExpertCell>,
}

impl ExpertGrid {
    fn find<'a>(cells: &'a [ExpertCell], gait: &str, speed: f64) -> Option<&'a ExpertCell> {
        cells
            .iter()
            .find(|e| e.gait == gait && (e.speed - speed).abs() < 1e-6)
    }
}

/// The `grid` and `grid_action_space` rows of the expert's results; a row with fewer fields
/// than the header is refused with its line number.
pub fn expert_grid(csv: &Path) -> Result<ExpertGrid> {
    let text = std::fs::read_to_string(csv).with_context(|| format!("{}", csv.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().context("empty csv")?.split(',').collect();
    let col = |n: &str| {
        header
            .iter()
            .position(|h| *h == n)
            .with_context(|| format!("{} lacks {n}", csv.display()))
    };
    let (suite, gait, speed, fell, vx_err, cot) = (
        col("suite")?,
        col("gait")?,
        col("speed")?,
        col("fell")?,
        col("vx_err")?,
        col("cot")?,
    );
    let mut out = ExpertGrid::default();
    for (i, l) in lines.enumerate() {
        let v: Vec<&str> = l.split(',').collect();
        if v.len() < header.len() {
            anyhow::bail!(
                "{} line {}: {} fields, the header has {}",
                csv.display(),
                i + 2,
                v.len(),
                header.len()
            );
        }
        let into = match v[suite] {
            "grid" => &mut out.torque,
            "grid_action_space" => &mut out.action_space,
            _ => continue,
        };
        into.push(ExpertCell {
            gait: v[gait].to_string(),
            speed: v[speed].parse().unwrap_or(f64::NAN),
            fell: v[fell] == "true",
            vx_err: v[vx_err].parse().unwrap_or(f64::NAN),
            cot: v[cot].parse().ok(),
        });
    }
    Ok(out)
}

/// The report: the grid beside the expert's, and the random gaits' survival.
pub fn markdown(cells: &[Cell], expert: &ExpertGrid, daemon: &Daemon, cpu: &str) -> String {
    let Daemon {
        driver,
        config,
        weights,
    } = *daemon;
    let mut s = String::new();
    let (title, gait) = match driver {
        Driver::Policy => ("The cloned policy", "a fixed gait"),
        Driver::MppiRealtime | Driver::MppiPaper => (
            "The MPPI planner",
            "the gait commanded (each plan's starting gait; the planner chooses the gait it sends)",
        ),
    };
    let _ = writeln!(s, "# {title} in closed loop through the real processes\n");
    let _ = writeln!(
        s,
        "`gaitd {}{} --lockstep` beside `gaitd-sim --lockstep`, weights `{}`, machine {cpu}. Lying start, stand, WALK at {WALK_AT_S} s with {gait}, speed ramped at {ACCEL} m/s², {SETTLE_S} s to settle, then the window. Expert: `tools/expert/results/expert_eval.csv`, driving torques (ratio: the acceptance's) and through the clone's action space (its joint targets under Kp/Kd: the best a perfect clone could reproduce).\n",
        driver.daemon_args().join(" "),
        config.map_or(String::new(), |c| format!(" --config {}", c.display())),
        weights.display()
    );
    let l = driver.label();
    let _ = writeln!(s, "| gait | speed | {l} fell | {l} vx err | expert fell | expert vx err | ratio | expert (action space) vx err | ratio to it | {l} CoT | expert CoT |\n|---|---|---|---|---|---|---|---|---|---|---|");
    for c in cells.iter().filter(|c| c.spec.name != "random") {
        let e = ExpertGrid::find(&expert.torque, &c.spec.name, c.spec.speed);
        let a = ExpertGrid::find(&expert.action_space, &c.spec.name, c.spec.speed);
        let f = |o: Option<f64>| o.map_or("—".into(), |v| format!("{v:.2}"));
        let r = &c.result;
        let (ef, ee, ec) = e.map_or(("?".into(), "?".into(), "?".into()), |e| {
            (e.fell.to_string(), format!("{:.3}", e.vx_err), f(e.cot))
        });
        let ratio = |e: Option<&ExpertCell>| {
            e.filter(|e| !e.fell && !r.fell)
                .map_or("—".into(), |e| format!("{:.2}", r.vx_err / e.vx_err))
        };
        let ae = a.map_or("?".into(), |a| {
            if a.fell {
                "fell".into()
            } else {
                format!("{:.3}", a.vx_err)
            }
        });
        let _ = writeln!(
            s,
            "| {} | {:.1} | {} | {} | {ef} | {ee} | {} | {ae} | {} | {} | {ec} |",
            c.spec.name,
            c.spec.speed,
            if r.fell {
                format!("**yes** at {:.1} s", r.fell_at_s.unwrap_or(0.0))
            } else {
                "no".into()
            },
            if r.fell {
                "—".into()
            } else {
                format!("{:.3}", r.vx_err)
            },
            ratio(e),
            ratio(a),
            if r.fell { "—".into() } else { f(r.cot) }
        );
    }
    let random: Vec<&Cell> = cells.iter().filter(|c| c.spec.name == "random").collect();
    if !random.is_empty() {
        let up = random.iter().filter(|c| !c.result.fell).count();
        let mut errs: Vec<f64> = random
            .iter()
            .filter(|c| !c.result.fell)
            .map(|c| c.result.vx_err)
            .collect();
        errs.sort_by(|a, b| a.total_cmp(b));
        let p50 = match errs.get(errs.len() / 2) {
            Some(e) => format!("; forward-speed error of those that stayed up p50 {e:.3} m/s"),
            None => String::new(),
        };
        let _ = writeln!(
            s,
            "\nRandom gait vectors (θ uniform in [0,1)³, f in [2, 4] Hz, speed in [0, 2] m/s): **{up}/{} stayed up ({:.0} %)**{p50}.",
            random.len(),
            100.0 * up as f64 / random.len() as f64
        );
    }
    s
}

pub fn bin_dir() -> Result<PathBuf> {
    Ok(std::env::current_exe()?
        .parent()
        .context("binary directory")?
        .to_path_buf())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn csv_path() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../expert/results/expert_eval.csv")
    }

    #[test]
    fn the_report_puts_each_cell_beside_both_expert_grids() {
        let grid = expert_grid(&csv_path()).unwrap();
        assert_eq!((grid.torque.len(), grid.action_space.len()), (16, 16));
        let t = ExpertGrid::find(&grid.torque, "bound", 1.5).unwrap().clone();
        let a = ExpertGrid::find(&grid.action_space, "bound", 1.5)
            .unwrap()
            .clone();
        assert!(!t.fell && !a.fell && t.vx_err != a.vx_err, "{t:?} {a:?}");
        let cell = Cell {
            spec: CellSpec {
                name: "bound".into(),
                theta: [0.0, 0.5, 0.0],
                freq_hz: 3.0,
                speed: 1.5,
                window_s: 20.0,
            },
            result: CellResult {
                vx_err: 2.0 * t.vx_err,
                cot: Some(2.0),
                ..Default::default()
            },
        };
        let daemon = Daemon {
            driver: Driver::Policy,
            config: None,
            weights: Path::new("w"),
        };
        let md = markdown(&[cell], &grid, &daemon, "cpu");
        let row = md.lines().find(|l| l.starts_with("| bound |")).unwrap();
        let want = format!(
            "| {:.3} | 2.00 | {:.3} | {:.2} |",
            t.vx_err,
            a.vx_err,
            2.0 * t.vx_err / a.vx_err
        );
        assert!(row.contains(&want), "{row}\nwanted {want}");
    }

    #[test]
    fn a_short_expert_row_is_refused_with_its_line() {
        let dir = std::env::temp_dir().join(format!("gaitd-train-expert-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("e.csv");
        std::fs::write(
            &p,
            "suite,gait,speed,fell,vx_err,cot\ngrid,trot,0.5,false,0.02,1.5\ngrid,trot\n",
        )
        .unwrap();
        let e = expert_grid(&p).unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("2 fields"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
