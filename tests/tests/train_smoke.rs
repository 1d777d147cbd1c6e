//! The whole training pipeline in seconds (`gaitd-train run --preset smoke`: a few hundred
//! ticks of expert data, one DAgger round, every network for one epoch), and the daemon
//! walking its export in `policy` mode against the real simulator.

use std::time::Duration;

use gaitd_e2e::{policy_walk, Proc, Scratch};

#[test]
fn a_smoke_training_run_exports_weights_the_daemon_runs() {
    let dir = Scratch::new("trainsmoke");
    let out = dir.path("run");
    let out_s = out.display().to_string();
    let train = Proc::spawn("gaitd-train", &["run", "--preset", "smoke", "--out", &out_s])
        .wait(Duration::from_secs(600));
    train.assert_success();
    for f in [
        "weights/manifest.toml",
        "report/metrics.md",
        "report/metrics.json",
        "report/losses.png",
        "data/expert/dataset.toml",
        "data/dagger-1/dataset.toml",
        // The model data: the final clone drives without the expert's labels.
        "data/model-2/dataset.toml",
        "checkpoints/policy-0.safetensors",
        "checkpoints/estimator.safetensors",
    ] {
        assert!(out.join(f).exists(), "{f} missing:\n{}", train.stderr);
    }
    let report = std::fs::read_to_string(out.join("report/metrics.md")).unwrap();
    assert!(report.contains("| velocity |"), "{report}");
    assert!(
        report.contains("| model-2 | 2 |") && report.contains("| model data |"),
        "{report}"
    );
    // The dynamics' held-out errors also without the model data, to compare with runs before it.
    assert!(report.contains("with the expert's labels only"), "{report}");
    let model_data = std::fs::read_to_string(out.join("data/model-2/dataset.toml")).unwrap();
    assert!(model_data.contains("labelled = false"), "{model_data}");
    // The held-out rollouts are scored as the planner rolls out: the velocity slot from the
    // estimator, and the dynamics' own prediction of it beside.
    assert!(report.contains("base_lin_vel_dynamics"), "{report}");
    assert!(
        report.contains("## Estimator") && report.contains("dagger 1 estimator"),
        "{report}"
    );
    let d = gaitd_weights::load(&out.join("weights")).unwrap();
    assert_eq!(d.value.outputs(), 4);
    assert_eq!(d.estimator.outputs(), 3);
    assert!(d.manifest.training.is_some());
    // A second run into the same directory is refused: nothing is overwritten.
    let again = Proc::spawn("gaitd-train", &["run", "--preset", "smoke", "--out", &out_s])
        .wait(Duration::from_secs(60));
    assert_eq!(again.status.and_then(|s| s.code()), Some(1), "{}", again.stderr);
    assert!(again.stderr.contains("exists"), "{}", again.stderr);

    // The held-out set replayed through the daemon's policy path gives the error the
    // training measured with candle on the same ticks (both score the clipped action the
    // daemon sends; only float rounding differs).
    let eval = Proc::spawn("gaitd-train", &["evaluate", "--run", &out_s]).wait(Duration::from_secs(120));
    eval.assert_success();
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report/held_out_by_source.json")).unwrap())
            .unwrap();
    let rows = rows.as_array().unwrap();
    let names: Vec<&str> = rows.iter().map(|r| r["source"].as_str().unwrap()).collect();
    assert_eq!(names, ["expert", "dagger-1", "all"], "{}", eval.stdout);
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report/metrics.json")).unwrap()).unwrap();
    let trained = metrics["rounds"].as_array().unwrap().last().unwrap()["policy"]["relative_action_error"]
        .as_f64()
        .unwrap();
    let replayed = rows[2]["relative_action_error"].as_f64().unwrap();
    assert!(
        trained.is_finite() && (replayed - trained).abs() <= 1e-3 * trained.max(1e-3),
        "replayed {replayed} against trained {trained}\n{}",
        eval.stdout
    );
    // The exported dynamics scored on the run's held-out episodes, as the planner rolls out,
    // give the errors the training measured with its own net on the same rollouts.
    let scored = dir.path("scored");
    let scored_s = scored.display().to_string();
    let sd = Proc::spawn(
        "gaitd-train",
        &["score-dynamics", "--run", &out_s, "--out", &scored_s],
    )
    .wait(Duration::from_secs(120));
    sd.assert_success();
    let h: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scored.join("dynamics_held_out.json")).unwrap())
            .unwrap();
    let (got, want) = (
        h["all"].as_array().unwrap(),
        metrics["dynamics"]["groups"].as_array().unwrap(),
    );
    assert_eq!(got.len(), want.len(), "{}", sd.stdout);
    for (g, w) in got.iter().zip(want) {
        assert_eq!(g["group"], w["group"]);
        for k in ["one_step", "multi_step", "multi_step_zero_change"] {
            let (a, b) = (g[k].as_f64().unwrap(), w[k].as_f64().unwrap());
            assert!(
                b.is_finite() && (a - b).abs() <= 1e-3 * b.abs().max(1e-3),
                "{} {k}: scored {a}, trained {b}\n{}",
                g["group"],
                sd.stdout
            );
        }
    }
    assert!(h["starts"][1].as_u64().unwrap() > 0, "{}", sd.stdout);
    assert!(sd.stdout.contains("## Model data"), "{}", sd.stdout);
    let bad = Proc::spawn(
        "gaitd-train",
        &[
            "score-dynamics",
            "--run",
            &out_s,
            "--weights",
            &dir.path("nothing").display().to_string(),
            "--out",
            &dir.path("unscored").display().to_string(),
        ],
    )
    .wait(Duration::from_secs(60));
    assert_eq!(bad.status.and_then(|s| s.code()), Some(1), "{}", bad.stderr);
    assert!(bad.stderr.contains("nothing"), "{}", bad.stderr);
    assert!(!dir.path("unscored").exists());
    let missing = Proc::spawn(
        "gaitd-train",
        &["evaluate", "--run", &dir.path("nothing").display().to_string()],
    )
    .wait(Duration::from_secs(60));
    assert_eq!(
        missing.status.and_then(|s| s.code()),
        Some(1),
        "{}",
        missing.stderr
    );
    assert!(
        missing.stderr.contains("not a finished training run"),
        "{}",
        missing.stderr
    );

    // A refit fits the stages after DAgger again on the run's data, into a new directory that
    // is a complete run of its own (evaluate reads it).
    let refit = dir.path("refit");
    let refit_s = refit.display().to_string();
    let r = Proc::spawn(
        "gaitd-train",
        &["refit", "--run", &out_s, "--out", &refit_s, "--preset", "smoke"],
    )
    .wait(Duration::from_secs(300));
    r.assert_success();
    let report = std::fs::read_to_string(refit.join("report/metrics.md")).unwrap();
    assert!(
        report.contains("Refit (`gaitd-train refit`) of run `run`")
            && report.contains("(final fit on all data)"),
        "{report}"
    );
    let refitted: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(refit.join("report/metrics.json")).unwrap()).unwrap();
    // The run's rounds (with its own final fit) and one more final fit.
    assert_eq!(
        refitted["rounds"].as_array().unwrap().len(),
        metrics["rounds"].as_array().unwrap().len() + 1
    );
    assert_eq!(refitted["data"], metrics["data"]);
    let d = gaitd_weights::load(&refit.join("weights")).unwrap();
    let run_weights = gaitd_weights::load(&out.join("weights")).unwrap();
    // Same normalisation and estimator: the refit reads the episodes as the run left them.
    assert_eq!(d.manifest.normalisation, run_weights.manifest.normalisation);
    assert_eq!(d.estimator, run_weights.estimator);
    Proc::spawn("gaitd-train", &["evaluate", "--run", &refit_s])
        .wait(Duration::from_secs(120))
        .assert_success();
    // With more DAgger rounds: numbered on from the run's, its data kept, the estimator
    // trained on (the normalisation stays the run's).
    let more = dir.path("more");
    let more_s = more.display().to_string();
    Proc::spawn(
        "gaitd-train",
        &[
            "refit", "--run", &out_s, "--out", &more_s, "--preset", "smoke", "--rounds", "1",
        ],
    )
    .wait(Duration::from_secs(300))
    .assert_success();
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(more.join("report/metrics.json")).unwrap()).unwrap();
    let (old_data, new_data) = (metrics["data"].as_array().unwrap(), m["data"].as_array().unwrap());
    assert_eq!(new_data.len(), old_data.len() + 1);
    assert_eq!(&new_data[..old_data.len()], &old_data[..]);
    let last_round = |m: &serde_json::Value| {
        m["rounds"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["round"].as_u64().unwrap())
            .max()
            .unwrap()
    };
    // Named after the run's last round (not its data's count, which holds the model data).
    let next = format!("dagger-{}", last_round(&metrics) + 1);
    assert_eq!(new_data[old_data.len()]["source"], next.as_str());
    assert!(more.join("data").join(&next).join("dataset.toml").exists());
    let rounds = m["rounds"].as_array().unwrap();
    assert_eq!(rounds.len(), metrics["rounds"].as_array().unwrap().len() + 2);
    assert!(!rounds[rounds.len() - 2]["final_fit"].as_bool().unwrap());
    assert_eq!(
        rounds[rounds.len() - 2]["round"].as_u64(),
        Some(last_round(&metrics) + 1)
    );
    // A refit of that refit goes on from its rounds, from its last policy checkpoint.
    let chain = dir.path("chain");
    Proc::spawn(
        "gaitd-train",
        &[
            "refit",
            "--run",
            &more_s,
            "--out",
            &chain.display().to_string(),
            "--preset",
            "smoke",
            "--rounds",
            "1",
        ],
    )
    .wait(Duration::from_secs(300))
    .assert_success();
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(chain.join("report/metrics.json")).unwrap()).unwrap();
    let chained = format!("dagger-{}", last_round(&m) + 1);
    let c_data = c["data"].as_array().unwrap();
    assert_eq!(c_data[new_data.len()]["source"], chained.as_str());
    assert_eq!(c["rounds_added"].as_u64(), Some(2));
    let dm = gaitd_weights::load(&more.join("weights")).unwrap();
    assert_eq!(dm.manifest.normalisation, run_weights.manifest.normalisation);
    assert_ne!(dm.estimator, run_weights.estimator);
    // Better planner's models for a policy that is kept: `--policy-of` keeps that policy,
    // estimator and normalisation (here the one-more-round weights'), fits only the models on
    // this run's data, and says so in the report and the manifest.
    let kept = dir.path("kept");
    let kept_s = kept.display().to_string();
    let more_w = more.join("weights").display().to_string();
    // It never trains the kept policy, so it reads none of the run's policy checkpoints.
    let ckpts = out.join("checkpoints");
    let aside = out.join("checkpoints-aside");
    std::fs::create_dir_all(&aside).unwrap();
    let policy_ckpts: Vec<_> = std::fs::read_dir(&ckpts)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().starts_with("policy-"))
        .collect();
    assert!(!policy_ckpts.is_empty());
    for n in &policy_ckpts {
        std::fs::rename(ckpts.join(n), aside.join(n)).unwrap();
    }
    let k = Proc::spawn(
        "gaitd-train",
        &[
            "refit",
            "--run",
            &out_s,
            "--out",
            &kept_s,
            "--preset",
            "smoke",
            "--policy-of",
            &more_w,
        ],
    )
    .wait(Duration::from_secs(300));
    for n in &policy_ckpts {
        std::fs::rename(aside.join(n), ckpts.join(n)).unwrap();
    }
    k.assert_success();
    let dk = gaitd_weights::load(&kept.join("weights")).unwrap();
    assert_eq!(dk.policy, dm.policy);
    assert_eq!(dk.estimator, dm.estimator);
    assert_eq!(dk.manifest.normalisation, dm.manifest.normalisation);
    assert_ne!(dk.dynamics, dm.dynamics);
    let notes = dk
        .manifest
        .training
        .as_ref()
        .and_then(|t| t.notes.clone())
        .unwrap_or_default();
    assert!(notes.contains("kept from"), "{notes}");
    let km: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(kept.join("report/metrics.json")).unwrap()).unwrap();
    assert_eq!(
        km["rounds"].as_array().unwrap().len(),
        0,
        "the run's rounds trained another policy"
    );
    assert_eq!(km["preset"]["final_policy_epochs"], 0);
    // The run's data, and model data the kept policy drove.
    let kd = km["data"].as_array().unwrap();
    assert_eq!(&kd[..old_data.len()], &old_data[..]);
    assert_eq!(kd.len(), old_data.len() + 1);
    assert_eq!(
        kd[old_data.len()]["source"],
        format!("model-{}", old_data.len()).as_str()
    );
    let report = std::fs::read_to_string(kept.join("report/metrics.md")).unwrap();
    // Written again from its metrics.json, the report is the same.
    std::fs::remove_file(kept.join("report/metrics.md")).unwrap();
    Proc::spawn("gaitd-train", &["report", "--run", &kept_s])
        .wait(Duration::from_secs(60))
        .assert_success();
    assert_eq!(
        std::fs::read_to_string(kept.join("report/metrics.md")).unwrap(),
        report
    );
    // The same fit started from the kept refit's model checkpoints trains on from there, and
    // so does one from its weights directory (its exported nets, no run checkpoints, as models
    // kept from a run whose data is gone would be): each first epoch's training loss is below
    // the fresh nets' (the held-out loss of a net that overfits these few episodes may not
    // be), and the start's held-out loss is scored, to be kept if no epoch beats it.
    let warm_refit = |name: &str, from: &str| {
        let warm = dir.path(name);
        Proc::spawn(
            "gaitd-train",
            &[
                "refit",
                "--run",
                &out_s,
                "--out",
                &warm.display().to_string(),
                "--preset",
                "smoke",
                "--policy-of",
                &more_w,
                "--models-from",
                from,
            ],
        )
        .wait(Duration::from_secs(300))
        .assert_success();
        let wm: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(warm.join("report/metrics.json")).unwrap())
                .unwrap();
        assert_eq!(wm["models_from"], from);
        for role in ["dynamics", "reward", "value"] {
            let first = |m: &serde_json::Value| m[role]["curve"]["train"][0].as_f64().unwrap();
            assert!(
                first(&wm) < first(&km),
                "{name} {role}: {} against fresh {}",
                first(&wm),
                first(&km)
            );
            assert!(wm[role]["curve"]["start_val"].as_f64().is_some(), "{name} {role}");
        }
        let md = std::fs::read_to_string(warm.join("report/metrics.md")).unwrap();
        assert!(
            md.contains("(`--models-from`: a run's checkpoints or a weights directory's nets)")
                && md.contains("Held-out loss of the start: dynamics "),
            "{md}"
        );
    };
    warm_refit("warm", &kept_s);
    warm_refit("warm-weights", &kept.join("weights").display().to_string());
    let no_run = dir.path("no-run").display().to_string();
    let bad = Proc::spawn("gaitd-train", &["report", "--run", &no_run]).wait(Duration::from_secs(60));
    assert_eq!(bad.status.and_then(|s| s.code()), Some(1), "{}", bad.stderr);
    assert!(
        bad.stderr.contains("not a finished training run"),
        "{}",
        bad.stderr
    );
    assert!(
        report.contains("`gaitd-train refit --policy-of`) of run `run`"),
        "{report}"
    );
    let absent = dir.path("no-weights").display().to_string();
    for (extra, why) in [
        (
            vec!["--policy-of", &more_w, "--rounds", "1"],
            "--policy-of keeps that policy",
        ),
        (vec!["--policy-of", &absent], "no-weights"),
        (
            vec!["--policy-of", &more_w, "--models-from", &absent],
            "--models-from",
        ),
    ] {
        let out2 = dir.path("kept-bad").display().to_string();
        let mut a = vec!["refit", "--run", &out_s, "--out", &out2, "--preset", "smoke"];
        a.extend(extra.iter().copied());
        let bad = Proc::spawn("gaitd-train", &a).wait(Duration::from_secs(60));
        assert_eq!(bad.status.and_then(|s| s.code()), Some(1), "{}", bad.stderr);
        assert!(bad.stderr.contains(why), "{why}: {}", bad.stderr);
        assert!(!dir.path("kept-bad").exists() && !dir.path("kept-bad.partial").exists());
    }
    let (wrong, nothing, none) = (
        dir.path("wrong").display().to_string(),
        dir.path("nothing").display().to_string(),
        dir.path("none").display().to_string(),
    );
    for (args, why) in [
        (
            ["--run", &out_s, "--out", &refit_s, "--preset", "smoke"],
            "exists",
        ),
        (
            ["--run", &out_s, "--out", &wrong, "--preset", "quick"],
            "a refit keeps the run's split and shapes",
        ),
        (
            ["--run", &nothing, "--out", &none, "--preset", "smoke"],
            "not a finished training run",
        ),
    ] {
        let mut a = vec!["refit"];
        a.extend_from_slice(&args);
        let bad = Proc::spawn("gaitd-train", &a).wait(Duration::from_secs(60));
        assert_eq!(bad.status.and_then(|s| s.code()), Some(1), "{}", bad.stderr);
        assert!(bad.stderr.contains(why), "{why}: {}", bad.stderr);
    }
    assert!(!dir.path("wrong").exists() && !dir.path("wrong.partial").exists());

    // The daemon loads the export and drives the simulator with it.
    let w = out.join("weights").display().to_string();
    let daemon = policy_walk("trainsmoke", Some(&w), 1700);
    daemon.assert_success();
    assert_eq!(daemon.summary_value("ticks"), 1700.0, "{}", daemon.stdout);
}

/// A run whose deadline has passed (`run --deadline`, how `make train` keeps to its hour) runs
/// its first DAgger round only, finishes the stages after the rounds and says so; a deadline
/// no clock can hold is refused.
#[test]
fn a_run_past_its_deadline_stops_after_the_first_dagger_round() {
    let dir = Scratch::new("traindeadline");
    let preset = Proc::spawn("gaitd-train", &["preset", "smoke"]).wait(Duration::from_secs(60));
    preset.assert_success();
    assert!(preset.stdout.contains("dagger_rounds = 1"), "{}", preset.stdout);
    let file = dir.path("two-rounds.toml");
    std::fs::write(
        &file,
        preset.stdout.replace("dagger_rounds = 1", "dagger_rounds = 2"),
    )
    .unwrap();
    let out = dir.path("run");
    let (file_s, out_s) = (file.display().to_string(), out.display().to_string());
    let run = Proc::spawn(
        "gaitd-train",
        &["run", "--preset", &file_s, "--out", &out_s, "--deadline", "1"],
    )
    .wait(Duration::from_secs(600));
    run.assert_success();
    assert!(run.stderr.contains("the deadline has passed"), "{}", run.stderr);
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report/metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics["deadline"]["rounds_run"], 1, "{metrics}");
    assert_eq!(metrics["deadline"]["rounds_planned"], 2, "{metrics}");
    // Round 0 (cloning) and round 1 (then the preset's final fit); no second round's data.
    let rounds = metrics["rounds"].as_array().unwrap();
    let dagger: Vec<_> = rounds.iter().filter(|r| r["final_fit"] == false).collect();
    assert_eq!(dagger.len(), 2, "{metrics}");
    assert_eq!(dagger[1]["round"], 1);
    assert!(out.join("data/dagger-1/dataset.toml").exists());
    assert!(!out.join("data/dagger-2").exists());
    // Past the deadline the model data gets no time: none is collected.
    assert!(
        run.stderr.contains("deadline: 0 of 2 model-data episodes"),
        "{}",
        run.stderr
    );
    assert!(!out.join("data/model-2").exists());
    let report = std::fs::read_to_string(out.join("report/metrics.md")).unwrap();
    assert!(
        report.contains("1 of the preset's 2 DAgger rounds ran"),
        "{report}"
    );
    gaitd_weights::load(&out.join("weights")).unwrap();

    let bad_out = dir.path("bad").display().to_string();
    for (deadline, why) in [("18446744073709551615", "not a time"), ("soon", "invalid value")] {
        let bad = Proc::spawn(
            "gaitd-train",
            &[
                "run",
                "--preset",
                "smoke",
                "--out",
                &bad_out,
                "--deadline",
                deadline,
            ],
        )
        .wait(Duration::from_secs(60));
        assert_eq!(bad.status.and_then(|s| s.code()), Some(2), "{}", bad.stderr);
        assert!(bad.stderr.contains(why), "{why}: {}", bad.stderr);
    }
    assert!(!dir.path("bad").exists());
}
