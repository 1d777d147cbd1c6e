//! `gaitd-train closed-loop` through the real processes (`gaitd` beside `gaitd-sim
//! --lockstep`, one pair per cell) on the committed weights, with the planner driving.

use std::time::Duration;

use gaitd_e2e::{workspace_root, Proc, Scratch};

#[test]
fn the_planner_walks_the_named_gaits_cells_on_the_committed_weights() {
    let _x = gaitd_e2e::exclusive();
    let dir = Scratch::new("closedloop");
    let out = dir.path("mppi");
    let root = workspace_root();
    let (weights, config, csv, out_s) = (
        root.join("weights/trained").display().to_string(),
        root.join("tools/demo/mppi-trained.toml").display().to_string(),
        root.join("tools/expert/results/expert_eval.csv")
            .display()
            .to_string(),
        out.display().to_string(),
    );
    let run = Proc::spawn(
        "gaitd-train",
        &[
            "closed-loop",
            "--driver",
            "mppi-realtime",
            "--weights",
            &weights,
            "--out",
            &out_s,
            "--speeds",
            "0.5",
            "--random",
            "0",
            "--window",
            "1",
            "--parallel",
            "1",
            "--expert-csv",
            &csv,
            // gaitd-demo's planner settings (the default from the workspace root).
            "--config",
            &config,
        ],
    )
    .wait(Duration::from_secs(600));
    run.assert_success();
    let md = std::fs::read_to_string(out.join("closed_loop.md")).unwrap();
    assert!(
        md.contains("# The MPPI planner")
            && md.contains("`gaitd --mode mppi --profile realtime --config ")
            && md.contains("| mppi fell |"),
        "{md}"
    );
    let cells: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("closed_loop.json")).unwrap()).unwrap();
    let cells = cells.as_array().unwrap();
    let names: Vec<&str> = cells
        .iter()
        .map(|c| c["spec"]["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["trot", "pace", "bound", "pronk"], "{md}");
    // The planner on the trained weights keeps a trot at 0.5 m/s up through the window.
    let trot = &cells[0]["result"];
    assert_eq!(trot["fell"], false, "{md}");
    // The 1 s window at 330 Hz (the log's last ticks may end a few short of it).
    let n = trot["window_ticks"].as_u64().unwrap_or(0);
    assert!((300..=331).contains(&n), "{n} window ticks\n{md}");
    assert!(trot["vx_err"].as_f64().is_some_and(|e| e < 0.25), "{md}");

    let bad = Proc::spawn(
        "gaitd-train",
        &[
            "closed-loop",
            "--driver",
            "mpc",
            "--out",
            &dir.path("bad").display().to_string(),
        ],
    )
    .wait(Duration::from_secs(60));
    assert_eq!(bad.status.and_then(|s| s.code()), Some(2), "{}", bad.stderr);
    assert!(bad.stderr.contains("mppi-realtime"), "{}", bad.stderr);
    assert!(!dir.path("bad").exists());
}
