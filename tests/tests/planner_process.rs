//! End-to-end: the daemon with the planner (random weights of the paper's shapes) against the
//! real simulator process, its allocation count over 10 000 ticks, and bad weights.

use std::path::Path;
use std::time::Duration;

use gaitd_e2e::{lockstep_pair, stand_sim, unique_prefix, Output, Proc, Scratch};

fn random_weights(dir: &Path) {
    gaitd_weights::write_random(dir, 1, &gaitd_weights::PAPER_HIDDEN).unwrap();
}

/// Random weights of the paper's shapes in the test's scratch directory; returns their path.
fn weights_in(dir: &Scratch) -> String {
    let w = dir.path("weights");
    random_weights(&w);
    w.display().to_string()
}

/// Runs the simulator (for `sim_s` seconds) and the daemon in lockstep; the daemon stops
/// after `ticks`.
fn lockstep(
    test: &str,
    scenario_file: &str,
    sim_s: &str,
    daemon_args: &[&str],
    ticks: u64,
) -> (Output, Output) {
    lockstep_pair(test, scenario_file, &["--duration", sim_s], daemon_args, ticks)
}

#[test]
fn the_shadow_loop_plans_10000_ticks_against_the_simulator_without_allocating() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("shadow10k");
    let w = weights_in(&dir);
    let (d, _sim) = lockstep(
        "shadow10k",
        "stand.toml",
        "60",
        &["--mode", "shadow", "--weights", &w],
        10_000,
    );
    d.assert_success();
    assert_eq!(d.summary_value("ticks"), 10_000.0, "{}", d.stdout);
    // Every tick planned (the plan histogram counts them) and no tick fell back.
    let plan_line = d
        .stdout
        .lines()
        .find(|l| l.trim_start().starts_with("plan "))
        .unwrap();
    assert!(plan_line.trim_end().ends_with("10000"), "{plan_line}");
    assert_eq!(d.summary_value("plan fallbacks"), 0.0);
    assert_eq!(d.summary_value("allocations in loop"), 0.0, "{}", d.stdout);
    assert_eq!(d.summary_value("frees in loop"), 0.0, "{}", d.stdout);
}

#[test]
fn mppi_mode_drives_the_robot_on_walk_and_stays_allocation_free() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("mppiwalk");
    let w = weights_in(&dir);
    // walk_push: stand until 4 s, then WALK. Random weights do not walk; the point is that
    // the planner drives the loop, every command passes the simulator's validation, and the
    // loop stays allocation-free.
    let (d, sim) = lockstep(
        "mppiwalk",
        "walk_push.toml",
        "30",
        &["--mode", "mppi", "--weights", &w],
        2_300,
    );
    d.assert_success();
    let plan_line = d
        .stdout
        .lines()
        .find(|l| l.trim_start().starts_with("plan "))
        .unwrap();
    let planned: f64 = plan_line.split_whitespace().last().unwrap().parse().unwrap();
    assert!(
        planned > 500.0,
        "the planner ran only {planned} ticks:\n{}",
        d.stdout
    );
    assert_eq!(d.summary_value("allocations in loop"), 0.0, "{}", d.stdout);
    assert!(d.summary_value("counted over") >= 1_900.0, "{}", d.stdout);
    assert!(sim.stdout.contains("rejected: none"), "{}", sim.stdout);
    // Lockstep keeps the realtime profile's fixed budget: the same on every machine.
    assert!(
        d.stdout
            .contains("planner realtime (H 4 N 2 M 32 Mπ 8 elites 8, kernel")
            && d.stdout.contains("fixed budget"),
        "{}",
        d.stdout
    );
}

#[test]
fn calibrate_prints_the_whole_ladder_and_the_chosen_budget() {
    // Alone: its timing, and the real-time tests it would slow down.
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("calibrate");
    let w = weights_in(&dir);
    let o = Proc::spawn("gaitd", &["--calibrate", "--weights", &w]).wait(Duration::from_secs(60));
    o.assert_success();
    assert!(o.stdout.contains("planner calibration: kernel"), "{}", o.stdout);
    // The header, then one line per rung of the ladder.
    let rungs: Vec<&str> = o
        .stdout
        .lines()
        .skip_while(|l| !l.trim_start().starts_with("rung"))
        .skip(1)
        .take_while(|l| !l.starts_with("chosen"))
        .collect();
    assert_eq!(
        rungs.len(),
        gaitd_planner::calibrate::LADDER.len(),
        "{}",
        o.stdout
    );
    assert_eq!(
        rungs.iter().filter(|l| l.ends_with("← chosen")).count(),
        1,
        "{}",
        o.stdout
    );
    assert!(o.stdout.contains("chosen: calibrated H 4 N "), "{}", o.stdout);

    // Without --weights the default is looked up; $GAITD_WEIGHTS, when set, is the only place.
    let missing = dir.path("no-weights").display().to_string();
    let o = Proc::spawn_env("gaitd", &["--calibrate"], &[("GAITD_WEIGHTS", &missing)])
        .wait(Duration::from_secs(30));
    assert_eq!(o.status.and_then(|s| s.code()), Some(2), "{o:?}");
    assert!(
        o.stderr.contains("need a weights directory")
            && o.stderr.contains(&missing)
            && o.stderr.contains("--weights DIR"),
        "{}",
        o.stderr
    );
    // $GAITD_WEIGHTS names the default.
    let o =
        Proc::spawn_env("gaitd", &["--calibrate"], &[("GAITD_WEIGHTS", &w)]).wait(Duration::from_secs(60));
    o.assert_success();
    assert!(
        o.stderr.contains(&format!("weights: {w} (the default")),
        "{}",
        o.stderr
    );
}

#[test]
fn a_realtime_daemon_calibrates_its_budget_and_reports_it_in_telemetry() {
    use gaitd_schema::{Telemetry, Validate};
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("calibrated");
    let w = weights_in(&dir);
    let prefix = unique_prefix("calibrated");
    let ipc = gaitd_ipc::Ipc::new(&prefix, "e2e-observer").unwrap();
    let sub = ipc.subscriber::<Telemetry>().unwrap();
    let daemon = Proc::spawn(
        "gaitd",
        &[
            "--prefix",
            &prefix,
            "--mode",
            "shadow",
            "--weights",
            &w,
            "--duration",
            "5",
        ],
    );
    let sim = stand_sim(&prefix, "12", None);
    let mut last = None;
    let end = std::time::Instant::now() + Duration::from_secs(30);
    while std::time::Instant::now() < end {
        match sub.try_recv().unwrap() {
            Some(t) if t.validate().is_ok() && t.plan_iterations > 0 => last = Some(t),
            Some(_) => {}
            None if last.is_some_and(|t: Telemetry| t.tick > 600) => break,
            None => std::thread::sleep(Duration::from_millis(2)),
        }
    }
    let d = daemon.wait(Duration::from_secs(30));
    drop(sim);
    d.assert_success();
    let t = last.unwrap_or_else(|| panic!("no planned tick in telemetry:\n{}", d.stderr));
    // The summary names the calibrated budget; telemetry carries the same numbers.
    let line = d
        .stdout
        .lines()
        .find(|l| l.trim_start().starts_with("planner realtime (H 4 N "))
        .unwrap_or_else(|| panic!("no planner line:\n{}", d.stdout));
    assert!(line.contains("calibrated"), "{line}");
    // `cargo test -- --show-output` shows the budget this machine got.
    println!("{}", line.trim());
    let [h, n, m, p, e] = t.plan_budget;
    let want = format!("(H {h} N {n} M {m} Mπ {p} elites {e},");
    assert!(line.contains(&want), "{line} vs telemetry {:?}", t.plan_budget);
    assert_eq!(h, 4);
    assert!(
        d.stderr.contains("planner budget: calibrated H 4"),
        "{}",
        d.stderr
    );
}

#[test]
fn the_paper_profile_plans_in_lockstep() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("paperlock");
    let w = weights_in(&dir);
    let (d, _sim) = lockstep(
        "paperlock",
        "stand.toml",
        "30",
        &["--mode", "shadow", "--weights", &w, "--profile", "paper"],
        60,
    );
    d.assert_success();
    assert!(d.stderr.contains("paper (H 6 N 6 M 500 Mπ 30"), "{}", d.stderr);
    // Lockstep has no deadline: every tick runs all six iterations.
    let plan_line = d
        .stdout
        .lines()
        .find(|l| l.trim_start().starts_with("plan "))
        .unwrap();
    assert!(plan_line.trim_end().ends_with(" 60"), "{plan_line}");
    assert_eq!(d.summary_value("plan fallbacks"), 0.0, "{}", d.stdout);
}

#[test]
fn the_paper_profile_plans_on_two_threads_in_lockstep_without_allocating() {
    let _serial = gaitd_e2e::exclusive();
    let dir = Scratch::new("paper2t");
    let w = weights_in(&dir);
    let (d, _sim) = lockstep(
        "paper2t",
        "stand.toml",
        "30",
        &[
            "--mode",
            "shadow",
            "--weights",
            &w,
            "--profile",
            "paper",
            "--planner-threads",
            "2",
        ],
        40,
    );
    d.assert_success();
    assert!(d.stderr.contains("2 planner threads"), "{}", d.stderr);
    let plan_line = d
        .stdout
        .lines()
        .find(|l| l.trim_start().starts_with("plan "))
        .unwrap();
    assert!(plan_line.trim_end().ends_with(" 40"), "{plan_line}");
    assert_eq!(d.summary_value("plan fallbacks"), 0.0, "{}", d.stdout);
    // The worker's heap operations count with the loop's.
    assert_eq!(d.summary_value("allocations in loop"), 0.0, "{}", d.stdout);
    assert_eq!(d.summary_value("frees in loop"), 0.0, "{}", d.stdout);
}

/// Rewrites one tensor of a weights directory through `edit`, keeping the manifest's size.
fn edit_tensor(dir: &Path, name: &str, edit: impl Fn(&mut Vec<f32>, &mut Vec<usize>)) {
    use safetensors::tensor::{Dtype, TensorView};
    let file = dir.join("dreamer.safetensors");
    let bytes = std::fs::read(&file).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (n, t) in st.tensors() {
        let mut shape = t.shape().to_vec();
        let mut data = t.data().to_vec();
        if n == name {
            let mut v: Vec<f32> = data
                .chunks(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect();
            edit(&mut v, &mut shape);
            data = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        }
        owned.push((n, shape, data));
    }
    let views: Vec<(String, TensorView)> = owned
        .iter()
        .map(|(n, s, d)| (n.clone(), TensorView::new(Dtype::F32, s.clone(), d).unwrap()))
        .collect();
    let out = safetensors::serialize(views, None).unwrap();
    let manifest = dir.join("manifest.toml");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let text = text
        .lines()
        .map(|l| {
            if l.starts_with("tensors_bytes") {
                format!("tensors_bytes = {}", out.len())
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::write(&manifest, text).unwrap();
    std::fs::write(&file, out).unwrap();
}

#[test]
fn bad_weights_are_refused_at_start_up_each_with_its_own_error() {
    let dir = Scratch::new("badweights");
    type Break = Box<dyn Fn(&Path)>;
    let cases: Vec<(&str, Break, &str)> = vec![
        (
            "shape",
            Box::new(|d: &Path| {
                edit_tensor(d, "dynamics.1.weight", |v, s| {
                    v.truncate(v.len() - 256);
                    s[0] -= 1;
                })
            }),
            "dynamics.1.weight",
        ),
        (
            "layout",
            Box::new(|d: &Path| {
                let m = d.join("manifest.toml");
                let t = std::fs::read_to_string(&m).unwrap();
                let h = format!("{:#018x}", gaitd_weights::obs::OBS_LAYOUT_HASH);
                assert!(t.contains(&h), "manifest lacks {h}");
                std::fs::write(&m, t.replace(&h, "0x0123456789abcdef")).unwrap();
            }),
            "observation layout",
        ),
        (
            "nan",
            Box::new(|d: &Path| edit_tensor(d, "reward.0.weight", |v, _| v[77] = f32::NAN)),
            "reward.0.weight",
        ),
        (
            "truncated",
            Box::new(|d: &Path| {
                let f = d.join("dreamer.safetensors");
                let b = std::fs::read(&f).unwrap();
                std::fs::write(&f, &b[..b.len() / 2]).unwrap();
            }),
            "truncated",
        ),
        (
            "gamma",
            Box::new(|d: &Path| {
                let m = d.join("manifest.toml");
                let t = std::fs::read_to_string(&m).unwrap();
                assert!(t.contains("\ngamma = 0.99\n"), "manifest lacks gamma 0.99");
                std::fs::write(&m, t.replace("\ngamma = 0.99\n", "\ngamma = 0.9\n")).unwrap();
            }),
            "planner.gamma is 0.99",
        ),
    ];
    let mut messages = Vec::new();
    for (name, break_it, expect) in &cases {
        let w = dir.path(name);
        random_weights(&w);
        break_it(&w);
        let ws = w.display().to_string();
        let prefix = unique_prefix(name);
        let d = Proc::spawn(
            "gaitd",
            &[
                "--lockstep",
                "--prefix",
                &prefix,
                "--mode",
                "shadow",
                "--weights",
                &ws,
            ],
        )
        .wait(Duration::from_secs(30));
        assert_eq!(d.status.and_then(|s| s.code()), Some(2), "{name}: {d:?}");
        assert!(
            d.stderr.contains(expect),
            "{name}: expected '{expect}' in\n{}",
            d.stderr
        );
        messages.push(d.stderr.lines().last().unwrap_or_default().to_string());
    }
    // Five different problems, five different messages.
    for i in 0..messages.len() {
        for j in i + 1..messages.len() {
            assert_ne!(messages[i], messages[j]);
        }
    }
    // And a mode that needs weights, without them and without a default, says where it looked.
    let missing = dir.path("no-weights").display().to_string();
    let d = Proc::spawn_env(
        "gaitd",
        &[
            "--lockstep",
            "--prefix",
            &unique_prefix("noweights"),
            "--mode",
            "mppi",
        ],
        &[("GAITD_WEIGHTS", &missing)],
    )
    .wait(Duration::from_secs(30));
    assert_eq!(d.status.and_then(|s| s.code()), Some(2), "{d:?}");
    assert!(
        d.stderr.contains("weights") && d.stderr.contains(&missing),
        "{}",
        d.stderr
    );
}
