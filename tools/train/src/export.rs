//! The trained networks as a weights directory (`weights/README.md`): the corpus'
//! normalisation, the action space of the data, the reward scales and discount, and a summary
//! of the data and the metrics in `[training]`.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use gaitd_weights::Network;
use gaitd_weights::TrainingSpec;

use crate::pipeline::{Metrics, Preset};
use crate::roles::Corpus;

/// The α the weights suggest for deployment (velocity, energy, angular velocity, continuity),
/// in scaled units: tracking first, energy second.
pub const SUGGESTED_ALPHAS: [f32; 4] = [1.0, 0.3, 0.2, 0.1];

pub fn manifest(p: &Preset, c: &Corpus, m: &Metrics) -> gaitd_weights::Manifest {
    let space = gaitd_expert::action_space::ActionSpace::default();
    let mut man = gaitd_weights::random_manifest(&p.hidden);
    man.normalisation.obs_mean = c.mean.to_vec();
    man.normalisation.obs_std = c.std.to_vec();
    man.control.dt_s = gaitd_sim_dt();
    man.control.kp = space.kp as f32;
    man.control.kd = space.kd as f32;
    man.control.action_scale = space.scale.iter().map(|v| *v as f32).collect();
    man.control.action_clip = space.clip as f32;
    man.control.q_nominal = space.q_nominal.iter().map(|v| *v as f32).collect();
    man.reward.scales = m.reward_scales.to_vec();
    man.reward.gamma = p.gamma;
    man.reward.value_alphas = SUGGESTED_ALPHAS.to_vec();
    let mut metrics = BTreeMap::new();
    let mut put = |k: &str, v: f64| {
        if v.is_finite() {
            metrics.insert(k.to_string(), v);
        }
    };
    let kept = m.policy_of.as_ref().and_then(|k| k.training.as_ref());
    // A kept policy's figures are its own training's.
    for (k, v) in kept.into_iter().flat_map(|t| &t.metrics) {
        if k.starts_with("policy_") {
            put(k, *v);
        }
    }
    if let Some(r) = m.rounds.last() {
        put("policy_relative_action_error", r.policy.relative_action_error);
        if let Some(s) = &r.success {
            put(
                "policy_closed_loop_up",
                s.clone_up as f64 / s.expert_up.max(1) as f64,
            );
        }
    }
    for g in &m.dynamics.groups {
        put(
            &format!("dynamics_{}_multi_step_vs_zero_change", g.group),
            g.multi_step / g.multi_step_zero_change.max(1e-12),
        );
    }
    for (i, t) in gaitd_weights::REWARD_TERMS.iter().enumerate() {
        put(&format!("reward_r2_{t}"), m.reward.r2[i]);
        put(&format!("value_r2_{t}"), m.value.r2[i]);
    }
    for (i, axis) in ["vx", "vy", "vz"].iter().enumerate() {
        if let (Some(r2), Some(e)) = (m.estimator_final_r2.get(i), m.estimator_final_rmse.get(i)) {
            put(&format!("estimator_r2_{axis}"), *r2);
            put(&format!("estimator_rmse_{axis}_m_s"), *e);
        }
    }
    man.training = Some(TrainingSpec {
        tool: Some(format!(
            "gaitd-train {} (preset {})",
            env!("CARGO_PKG_VERSION"),
            p.name
        )),
        created_utc: None,
        seed: Some(p.seed),
        episodes: Some(m.data.iter().map(|d| d.episodes as u64).sum()),
        ticks: Some(m.data.iter().map(|d| d.ticks as u64).sum()),
        // Counted, not the preset's: a refit may have added rounds.
        dagger_rounds: match &m.policy_of {
            Some(_) => kept.and_then(|t| t.dagger_rounds),
            None => Some(m.rounds.iter().filter(|r| r.round > 0 && !r.final_fit).count() as u32),
        },
        notes: Some(format!(
            "expert: gait-conditioned convex MPC; value: Monte-Carlo returns per term, falls terminal{}{}{}",
            m.refit_of
                .as_ref()
                .map(|r| format!("; refit of run {r} (gaitd-train refit)"))
                .unwrap_or_default(),
            m.policy_of
                .as_ref()
                .map(|k| format!(
                    "; policy, estimator and normalisation kept from {} ({}; {} DAgger rounds), the planner's models fitted on the run's data, whose episodes and ticks these are",
                    k.weights,
                    kept.and_then(|t| t.tool.as_deref()).unwrap_or("no training summary"),
                    kept.and_then(|t| t.dagger_rounds).map_or("?".into(), |n| n.to_string()),
                ))
                .unwrap_or_default(),
            m.models_from
                .as_ref()
                .map(|r| format!("; dynamics, reward and value trained on from {r} (a run's checkpoints or a weights directory's nets)"))
                .unwrap_or_default()
        )),
        metrics,
    });
    man
}

fn gaitd_sim_dt() -> f64 {
    1.0 / 330.0
}

pub fn write(dir: &Path, p: &Preset, c: &Corpus, m: &Metrics, nets: [&Network; 5]) -> Result<()> {
    let man = manifest(p, c, m);
    gaitd_weights::write(dir, &man, &nets)?;
    Ok(())
}
