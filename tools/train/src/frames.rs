//! The one place a network frame is made from raw signals: a recorded tick and a live tick
//! (DAgger) both fill a [`RawTick`] and go through `gaitd_weights::obs::build`, the daemon's
//! own builder, so training and deployment cannot disagree.

use gaitd_weights::obs::{self, ObsInputs, ACTION_DIM, HISTORY, NUM_JOINTS, OBS_DIM};

/// The raw signals of one control tick, as the daemon has them.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RawTick {
    pub q: [f32; NUM_JOINTS],
    pub dq: [f32; NUM_JOINTS],
    /// Body→world (w, x, y, z).
    pub imu_quat: [f32; 4],
    pub gyro: [f32; 3],
    /// The operator's requested (vx, vy, yaw rate).
    pub command: [f32; 3],
    /// The gait in force: θ1, θ2, θ3, frequency (Hz), duty.
    pub gait: [f32; 5],
    /// The gait clock in [0, 1).
    pub clock: f32,
    /// a_{t−1} and a_{t−2}: the actions executed on the two previous ticks.
    pub action: [f32; ACTION_DIM],
    pub last_action: [f32; ACTION_DIM],
}

/// One observation frame of `t`, in raw units.
pub fn build(t: &RawTick, q_nominal: &[f32; NUM_JOINTS]) -> [f32; OBS_DIM] {
    let mut out = [0.0; OBS_DIM];
    obs::build(
        &mut out,
        &ObsInputs {
            q: &t.q,
            dq: &t.dq,
            imu_quat: t.imu_quat,
            gyro: t.gyro,
            command: t.command,
            gait: [t.gait[0], t.gait[1], t.gait[2]],
            gait_freq_hz: t.gait[3],
            gait_duty: t.gait[4],
            clock_phase: t.clock,
            q_nominal,
            action: &t.action,
            last_action: &t.last_action,
        },
    );
    out
}

/// Every frame's `base_lin_vel` slot of one episode from the estimator, through the planner
/// crate's implementation from a fresh history: what the daemon computes live.
pub fn fill_estimates(est: &gaitd_planner::Estimator, frames: &mut [[f32; OBS_DIM]]) {
    let mut st = est.state();
    for f in frames.iter_mut() {
        est.push(&mut st, f);
    }
}

/// [`fill_estimates`] for every episode, the episodes on every core.
pub fn fill_episode_estimates(est: &gaitd_planner::Estimator, episodes: &mut [crate::dataset::Episode]) {
    use rayon::prelude::*;
    episodes
        .par_iter_mut()
        .for_each(|e| fill_estimates(est, &mut e.frames));
}

/// The policy's input for tick `t` of an episode: frames `t − 29 ..= t`, oldest first, the
/// first frame repeated before the episode's start (as the planner fills a fresh history).
/// `frames` are already normalised; `out` is `HISTORY · OBS_DIM` long.
pub fn history_into(frames: &[[f32; OBS_DIM]], t: usize, out: &mut [f32]) {
    for k in 0..HISTORY {
        let src = (t + k + 1).saturating_sub(HISTORY);
        out[k * OBS_DIM..(k + 1) * OBS_DIM].copy_from_slice(&frames[src]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn history_pads_with_the_first_frame() {
        let frames: Vec<[f32; OBS_DIM]> = (0..40).map(|i| [i as f32; OBS_DIM]).collect();
        let mut out = vec![0.0; HISTORY * OBS_DIM];
        history_into(&frames, 2, &mut out);
        assert_eq!(out[0], 0.0);
        assert_eq!(out[(HISTORY - 3) * OBS_DIM], 0.0);
        assert_eq!(out[(HISTORY - 2) * OBS_DIM], 1.0);
        assert_eq!(out[(HISTORY - 1) * OBS_DIM], 2.0);
        history_into(&frames, 35, &mut out);
        assert_eq!(out[0], 6.0);
        assert_eq!(out[(HISTORY - 1) * OBS_DIM], 35.0);
    }

    #[test]
    fn a_frame_holds_the_raw_signals_in_the_layout() {
        let mut t = RawTick {
            imu_quat: [1.0, 0.0, 0.0, 0.0],
            command: [0.7, 0.0, 0.1],
            gait: [0.5, 0.0, 0.0, 3.0, 0.5],
            clock: 0.25,
            ..RawTick::default()
        };
        t.action[3] = 1.5;
        t.last_action[4] = -2.0;
        let qn = [0.1; NUM_JOINTS];
        let f = build(&t, &qn);
        assert_eq!(&f[obs::slot::COMMAND], &[0.7, 0.0, 0.1]);
        assert_eq!(f[obs::slot::GAIT_FREQ.start], 3.0);
        assert_eq!(f[obs::slot::ACTION.start + 3], 1.5);
        assert_eq!(f[obs::slot::LAST_ACTION.start + 4], -2.0);
        assert!((f[obs::slot::JOINT_POS.start] + 0.1).abs() < 1e-7);
        assert_eq!(&f[obs::slot::PROJECTED_GRAVITY], &[0.0, 0.0, -1.0]);
    }
}
