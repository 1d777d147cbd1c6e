//! End-to-end: the gait-conditioned expert (`gaitd-expert run`) as a controller process against
//! the real simulator process, in the daemon's place.

use std::time::Duration;

use gaitd_e2e::{unique_prefix, Csv, Proc, Scratch};

/// The commanded forward speed, m/s, and the tolerance on the measured mean, m/s.
const VX: f64 = 0.5;
const VX_TOL: f64 = 0.15;
/// Trunk origin below this is a fall (the expert walks at 0.28 m), m.
const LOW_Z: f64 = 0.18;

/// A standing start (the expert has no stand-up behaviour), flat ground, no pushes. The
/// simulator runs with `--no-operator`, so the expert follows its own command line.
const STANDING_SCENARIO: &str = "# Standing start for the expert process test.\n\
duration_s = 6.0\n\
seed = 3\n\
initial_pose = \"standing\"\n";

fn column_mean_over_last(csv: &Csv, values: &[f64], last_s: f64) -> (f64, usize) {
    let t = csv.column("sim_time_s");
    let end = *t.last().expect("rows");
    let window: Vec<f64> = values
        .iter()
        .zip(&t)
        .filter(|(_, t)| **t > end - last_s)
        .map(|(v, _)| *v)
        .collect();
    (
        window.iter().sum::<f64>() / window.len().max(1) as f64,
        window.len(),
    )
}

/// Forward speed in the heading frame (world velocity rotated by the trunk's yaw), per row.
fn forward_speed(csv: &Csv) -> Vec<f64> {
    let q = ["w", "x", "y", "z"].map(|c| csv.column(&format!("truth_base_quat_{c}")));
    let vx = csv.column("truth_base_lin_vel_world_x");
    let vy = csv.column("truth_base_lin_vel_world_y");
    (0..csv.rows.len())
        .map(|i| {
            let (w, x, y, z) = (q[0][i], q[1][i], q[2][i], q[3][i]);
            let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
            yaw.cos() * vx[i] + yaw.sin() * vy[i]
        })
        .collect()
}

#[test]
fn the_expert_process_trots_the_simulated_robot_forward_in_lockstep() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("expert-trot");
    let scenario = dir.path("standing.toml");
    std::fs::write(&scenario, STANDING_SCENARIO).unwrap();
    let log = dir.path("episode.csv");
    let prefix = unique_prefix("expert-trot");
    let (scenario_s, log_s, vx) = (
        scenario.display().to_string(),
        log.display().to_string(),
        VX.to_string(),
    );
    let sim = Proc::spawn(
        "gaitd-sim",
        &[
            "--lockstep",
            "--no-operator",
            "--prefix",
            &prefix,
            "--scenario",
            &scenario_s,
            "--duration",
            "6",
            "--log",
            &log_s,
        ],
    );
    let expert = Proc::spawn(
        "gaitd-expert",
        &[
            "run",
            "--lockstep",
            "--prefix",
            &prefix,
            "--gait",
            "trot",
            "--vx",
            &vx,
            "--duration",
            "6",
        ],
    );
    let sim = sim.wait(Duration::from_secs(300));
    // The expert stops by itself once it answered 6 s; a signal is the fallback.
    let e = expert.wait(Duration::from_secs(30));
    sim.assert_success();
    e.assert_success();
    assert!(e.stdout.contains("gaitd-expert run summary"), "{}", e.stdout);
    assert!(e.stdout.contains("damped for good: no"), "{}", e.stdout);
    assert!(sim.stdout.contains("fallen no"), "{}\n{}", sim.stdout, e.stdout);

    let csv = Csv::read(&log);
    let t = csv.column("sim_time_s");
    assert!(
        *t.last().unwrap() > 5.9,
        "the episode ended early at {}",
        t.last().unwrap()
    );
    assert!(
        csv.column("truth_fallen").iter().all(|f| *f == 0.0),
        "the robot fell\n{}",
        e.stdout
    );
    let z = csv.column("truth_base_pos_z");
    let (i, low) = z.iter().enumerate().fold(
        (0, f64::INFINITY),
        |(bi, b), (i, v)| if *v < b { (i, *v) } else { (bi, b) },
    );
    assert!(low > LOW_Z, "trunk down to {low} m at {} s", t[i]);

    let (mean_vx, n) = column_mean_over_last(&csv, &forward_speed(&csv), 2.0);
    assert!(n > 600, "only {n} rows in the last 2 s");
    println!("mean forward speed over the last 2 s: {mean_vx:.4} m/s (commanded {VX})");
    println!("{}", e.stdout);
    assert!(
        (mean_vx - VX).abs() <= VX_TOL,
        "mean forward speed {mean_vx:.3} m/s, commanded {VX} ± {VX_TOL}\n{}",
        e.stdout
    );
    // Walking, not stepping in place: it also covered ground.
    let x = csv.column("truth_base_pos_x");
    assert!(
        x.last().unwrap() - x[0] > 1.5,
        "travelled only {:.2} m",
        x.last().unwrap() - x[0]
    );
}

#[test]
fn a_bad_expert_config_is_a_clear_error_with_exit_code_2() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("expert-badcfg");
    let cfg = dir.path("expert.toml");
    let cfg_s = cfg.display().to_string();
    let prefix = unique_prefix("expert-badcfg");
    for (text, needle) in [
        // A value the expert refuses…
        ("height = -0.28\n", "height"),
        // …and a field it does not have.
        ("hieght = 0.28\n", "hieght"),
    ] {
        std::fs::write(&cfg, text).unwrap();
        let out = Proc::spawn(
            "gaitd-expert",
            &["run", "--lockstep", "--prefix", &prefix, "--config", &cfg_s],
        )
        .wait(Duration::from_secs(30));
        assert_eq!(out.status.and_then(|s| s.code()), Some(2), "{text}: {out:?}");
        assert!(out.stderr.contains(needle), "{text}: {}", out.stderr);
        assert!(out.stderr.contains("expert.toml"), "{text}: {}", out.stderr);
    }
    // A missing file too.
    let missing = dir.path("missing.toml").display().to_string();
    let out = Proc::spawn("gaitd-expert", &["run", "--config", &missing]).wait(Duration::from_secs(30));
    assert_eq!(out.status.and_then(|s| s.code()), Some(2), "{out:?}");
    assert!(out.stderr.contains("missing.toml"), "{}", out.stderr);
}
