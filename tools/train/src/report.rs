//! The training report: `metrics.json` (everything), `metrics.md` (the acceptance numbers)
//! and `losses.png` (train and held-out loss per epoch of every network).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use plotters::prelude::*;

use crate::mlp::Curve;
use crate::pipeline::Metrics;

pub fn cpu() -> String {
    gaitd_stallprobe::cpu_description()
}

pub fn write(dir: &Path, m: &Metrics) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
    let json = serde_json::to_string_pretty(m)?;
    atomic(&dir.join("metrics.json"), json.as_bytes())?;
    atomic(&dir.join("metrics.md"), markdown(m).as_bytes())?;
    let png = dir.join("losses.png");
    losses(&png, m).map_err(|e| anyhow::anyhow!("{}: {e}", png.display()))?;
    Ok(())
}

fn atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    gaitd_expert::write_atomic(path, bytes).map_err(anyhow::Error::msg)
}

pub fn markdown(m: &Metrics) -> String {
    let mut s = String::new();
    let p = &m.preset;
    let _ = writeln!(s, "# Dreamer training report (preset {})\n", p.name);
    let _ = writeln!(
        s,
        "Machine: {}. Seed {}. Hidden sizes {:?}, ELU. Total {:.1} min.\n",
        m.cpu,
        p.seed,
        p.hidden,
        m.total_s / 60.0
    );
    if let (Some(run), Some(k)) = (&m.refit_of, &m.policy_of) {
        let _ = writeln!(
            s,
            "Refit (`gaitd-train refit --policy-of`) of run `{run}` with the policy, estimator and normalisation of `{}` kept: only the dynamics, reward and value were fitted, on the run's data as that estimator frames it and on model data that policy drove (the `model-` sources after the run's). The run's rounds trained another policy and are left out; the estimator row below is the kept one on this run's held-out episodes. The stages below are the run's, then the refit's.\n",
            k.weights
        );
    } else if let Some(run) = &m.refit_of {
        let _ = writeln!(
            s,
            "Refit (`gaitd-train refit`) of run `{run}`: its data, DAgger rounds and estimator{added}; the final policy fit and the dynamics, reward and value are this preset's. The stages below are the run's, then the refit's.\n",
            added = if m.rounds_added > 0 {
                // The chain's added rounds are its last DAgger rounds, by their numbers.
                let dagger: Vec<usize> = m.rounds.iter().filter(|r| !r.final_fit).map(|r| r.round).collect();
                let added = &dagger[dagger.len().saturating_sub(m.rounds_added)..];
                let (first, last) = (added.first().copied().unwrap_or(0), added.last().copied().unwrap_or(0));
                format!(
                    ", then {} DAgger rounds more ({first}–{last}, `--rounds`, training on from them)",
                    m.rounds_added
                )
            } else {
                String::new()
            }
        );
    }
    if let Some(from) = &m.models_from {
        let _ = writeln!(
            s,
            "The dynamics, reward and value trained on from `{from}` (`--models-from`: a run's checkpoints or a weights directory's nets), not from fresh nets: their curves below start where those left them.\n"
        );
        // Where the start was scored (`keep_start`), whether any epoch beat it.
        let kept: Vec<String> = [
            ("dynamics", &m.dynamics.curve),
            ("reward", &m.reward.curve),
            ("value", &m.value.curve),
        ]
        .iter()
        .filter_map(|(n, c)| {
            c.start_val.map(|v| {
                if c.best_epoch == 0 {
                    format!("{n} {v:.4}, no epoch better: the start kept")
                } else {
                    format!("{n} {v:.4}, best {:.4} at epoch {}", c.best_val, c.best_epoch)
                }
            })
        })
        .collect();
        if !kept.is_empty() {
            let _ = writeln!(s, "Held-out loss of the start: {}.\n", kept.join("; "));
        }
    }
    if let Some(d) = &m.deadline {
        let _ = writeln!(
            s,
            "Deadline (`--deadline {}`, unix s): {} of the preset's {} DAgger rounds ran; {}.{}\n",
            d.at,
            d.rounds_run,
            d.rounds_planned,
            if d.rounds_run < d.rounds_planned {
                "one more and the stages after the rounds would not have ended before it"
            } else {
                "every round fitted"
            },
            if d.fits_cut.is_empty() {
                String::new()
            } else {
                format!(" It ended the fits of {} early.", d.fits_cut.join(", "))
            }
        );
    }
    s.push_str("## Data\n\n| source | episodes | ticks | falls |\n|---|---|---|---|\n");
    for d in &m.data {
        let _ = writeln!(s, "| {} | {} | {} | {} |", d.source, d.episodes, d.ticks, d.falls);
    }
    let _ = writeln!(
        s,
        "\nHeld out: {:.0} % of the episodes of each source (by episode). Reward scales (velocity, energy, angular velocity, continuity): {:?}; a fall is charged {:?} per tick (scaled) forever after.\n",
        p.holdout * 100.0,
        m.reward_scales,
        m.fall_reward
    );
    s.push_str("## Policy and DAgger\n\n| round | held-out action error / variance | clone up / expert up | clone vx error (m/s) | expert vx error (m/s) | epochs | s per epoch |\n|---|---|---|---|---|---|---|\n");
    for r in &m.rounds {
        let (up, ve, ee) = match &r.success {
            // No cell where both stayed up: no speed error to compare.
            Some(x) if x.clone_up == 0 => (format!("0/{}", x.expert_up), "—".into(), "—".into()),
            Some(x) => (
                format!("{}/{}", x.clone_up, x.expert_up),
                format!("{:.3}", x.clone_vx_err),
                format!("{:.3}", x.expert_vx_err),
            ),
            None => ("—".into(), "—".into(), "—".into()),
        };
        let c = &r.policy.curve;
        let _ = writeln!(
            s,
            "| {}{} | {:.4} | {up} | {ve} | {ee} | {} (best {}) | {:.1} |",
            r.round,
            if r.final_fit {
                " (final fit on all data)"
            } else {
                ""
            },
            r.policy.relative_action_error,
            c.train.len(),
            c.best_epoch,
            mean(&c.epoch_s)
        );
    }
    let d = &m.dynamics;
    s.push_str("\n## Dynamics (held out; RMS error in units of each slot's std)\n\n");
    if !p.dynamics_group_weights.is_empty() {
        let w: Vec<String> = p
            .dynamics_group_weights
            .iter()
            .map(|(g, w)| format!("{g} {w}"))
            .collect();
        let _ = writeln!(s, "Loss weights per slot group (others 1): {}.\n", w.join(", "));
    }
    dynamics_table(&mut s, d.horizon, &d.groups);
    if !d.groups_labelled.is_empty() {
        s.push_str(
            "\nThe held-out episodes with the expert's labels only (the expert's and the DAgger rounds', without the model data):\n\n",
        );
        dynamics_table(&mut s, d.horizon, &d.groups_labelled);
    }
    if d.groups
        .iter()
        .any(|g| g.group == crate::roles::DYNAMICS_OWN_VELOCITY)
    {
        s.push_str(
            "\nThe rollouts fill the velocity slot as the planner does (`rollout_velocity = \"estimator\"`): \
             `base_lin_vel` is the estimator on the rolled-out frames, `base_lin_vel_dynamics` the \
             dynamics' own prediction of the slot along the same rollouts (one step from the \
             estimated slot it was given).\n",
        );
    }
    s.push_str(
        "\n## Reward and value (held-out R² per term)\n\n| term | reward R² | value R² |\n|---|---|---|\n",
    );
    for (i, t) in gaitd_weights::REWARD_TERMS.iter().enumerate() {
        let _ = writeln!(s, "| {t} | {:.3} | {:.3} |", m.reward.r2[i], m.value.r2[i]);
    }
    s.push_str(
        "\n## Estimator (history → body linear velocity, held out)\n\n| data | R² vx | R² vy | R² vz | RMS vx (m/s) | RMS vy | RMS vz |\n|---|---|---|---|---|---|---|\n",
    );
    let e = &m.estimator;
    for (name, r2, rmse) in [
        ("expert episodes (its training data)", &e.r2, &e.rmse),
        (
            "all held-out episodes (DAgger's included)",
            &m.estimator_final_r2,
            &m.estimator_final_rmse,
        ),
    ] {
        if r2.len() == 3 && rmse.len() == 3 {
            let _ = writeln!(
                s,
                "| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                r2[0], r2[1], r2[2], rmse[0], rmse[1], rmse[2]
            );
        }
    }
    s.push_str("\n## Stages\n\n| stage | s |\n|---|---|\n");
    for st in &m.stages {
        let _ = writeln!(s, "| {} | {:.1} |", st.name, st.seconds);
    }
    s.push_str("\n![losses](losses.png)\n");
    s
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

fn losses(path: &Path, m: &Metrics) -> Result<(), Box<dyn std::error::Error>> {
    gaitd_expert::report::register_font()?;
    let mut policy = Curve::default();
    for r in &m.rounds {
        policy.train.extend(&r.policy.curve.train);
        policy.val.extend(&r.policy.curve.val);
    }
    let panels: [(&str, &Curve); 5] = [
        ("estimator", &m.estimator.curve),
        ("policy (all rounds)", &policy),
        ("dynamics", &m.dynamics.curve),
        ("reward", &m.reward.curve),
        ("value", &m.value.curve),
    ];
    let root = BitMapBackend::new(path, (2000, 420)).into_drawing_area();
    root.fill(&WHITE)?;
    for (area, (name, c)) in root.split_evenly((1, 5)).iter().zip(panels) {
        let all: Vec<f64> = c
            .train
            .iter()
            .chain(&c.val)
            .copied()
            .filter(|v| v.is_finite() && *v > 0.0)
            .collect();
        let (lo, hi) = all
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
        let (lo, hi) = if all.is_empty() {
            (1e-3, 1.0)
        } else {
            (lo * 0.8, hi * 1.25)
        };
        let n = c.train.len().max(2);
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{name}: loss per epoch"), ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(1f64..n as f64, (lo..hi).log_scale())?;
        chart.configure_mesh().x_desc("epoch").draw()?;
        for (series, color, label) in [(&c.train, BLUE, "train"), (&c.val, RED, "held out")] {
            chart
                .draw_series(LineSeries::new(
                    series.iter().enumerate().map(|(i, v)| (i as f64 + 1.0, *v)),
                    color.stroke_width(2),
                ))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

/// Held-out dynamics errors per slot group against the zero-change predictor.
fn dynamics_table(s: &mut String, horizon: usize, groups: &[crate::roles::GroupError]) {
    let _ = writeln!(
        s,
        "| slots | 1 step | zero change | {horizon} steps open loop | zero change | ratio |\n|---|---|---|---|---|---|"
    );
    for g in groups {
        let _ = writeln!(
            s,
            "| {} | {:.4} | {:.4} | {:.4} | {:.4} | {:.3} |",
            g.group,
            g.one_step,
            g.one_step_zero_change,
            g.multi_step,
            g.multi_step_zero_change,
            g.ratios().0
        );
    }
}

/// One markdown cell per physical slot group, in [`crate::roles::PHYSICAL`]'s order: the
/// open-loop error over zero change, the one-step one in brackets ("—" for a group not in
/// `groups`).
pub fn ratio_cells(groups: &[crate::roles::GroupError]) -> String {
    let cells: Vec<String> = crate::roles::PHYSICAL
        .iter()
        .map(|(name, _)| {
            groups.iter().find(|g| g.group == *name).map_or("—".into(), |g| {
                let (multi, one) = g.ratios();
                format!("{multi:.3} ({one:.3})")
            })
        })
        .collect();
    cells.join(" | ")
}

/// `gaitd-train score-dynamics`' report: one weights directory's dynamics on one run's
/// held-out episodes, all of them and by kind.
pub fn held_out_dynamics_markdown(h: &crate::roles::HeldOutDynamics, run: &Path, weights: &Path) -> String {
    let mut s = format!(
        "# Dynamics on held-out episodes\n\nDynamics of `{}` on the held-out episodes of run `{}` (its split), {} steps open loop from every held-out tick with the recorded actions and the grounded slots from the data, the velocity slot filled by the weights' estimator as the planner fills it. RMS error in units of each slot's std.\n",
        weights.display(),
        run.display(),
        h.horizon
    );
    for (title, starts, groups) in [
        ("All held-out episodes", h.starts[0] + h.starts[1], &h.all),
        (
            "With the expert's labels (the expert's and the DAgger rounds')",
            h.starts[0],
            &h.labelled,
        ),
        (
            "Model data (the clone driving, without labels)",
            h.starts[1],
            &h.model_data,
        ),
    ] {
        if starts == 0 {
            continue;
        }
        let _ = writeln!(s, "\n## {title}: {starts} rollout starts\n");
        dynamics_table(&mut s, h.horizon, groups);
    }
    s
}

#[cfg(test)]
mod tests {
    use crate::roles::GroupError;

    #[test]
    fn ratio_cells_follow_the_physical_groups_and_mark_the_missing() {
        let g = |group: &str, one: f64, multi: f64| GroupError {
            group: group.into(),
            one_step: one,
            one_step_zero_change: 2.0,
            multi_step: multi,
            multi_step_zero_change: 4.0,
        };
        // Out of order, one group absent, one not physical.
        let groups = [
            g("joint_vel", 1.0, 1.0),
            g("projected_gravity", 0.5, 2.0),
            g("base_lin_vel_dynamics", 9.0, 9.0),
            g("base_ang_vel", 1.5, 3.0),
            g("joint_pos", 0.2, 0.4),
        ];
        assert_eq!(
            super::ratio_cells(&groups),
            "0.500 (0.250) | 0.750 (0.750) | — | 0.100 (0.100) | 0.250 (0.500)"
        );
    }
}
