//! What the networks learn, computed from simulator truth: the paper's Table II reward terms
//! per transition, their discounted returns, the observation statistics and the held-out
//! split (by episode).
//!
//! Transition `t` is (o_t, a_t) → o_{t+1}; its terms, with v and ω from tick t + 1:
//! - velocity: −((v_x − c_x)² + (v_y − c_y)² + (ω_z − c_yaw)²), body-frame planar linear
//!   velocity (truth) and gyro yaw rate against the command in force at t;
//! - energy: −Σ|τ·q̇|, the mean over the physics substeps of tick t, W;
//! - angular velocity: −(ω_x² + ω_y²), roll and pitch rates (yaw rate is commanded);
//! - action continuity: −‖a_t − a_{t−1}‖² of the executed actions.

use gaitd_weights::obs::{slot, OBS_DIM};

use crate::dataset::Episode;

pub const TERMS: usize = 4;

/// The four terms of transition `t` (needs `t + 1 < e.len()`), raw units.
pub fn reward(e: &Episode, t: usize) -> [f32; TERMS] {
    let (v, w, c) = (e.vel_body[t + 1], e.gyro[t + 1], e.command[t]);
    let vel = (v[0] - c[0]).powi(2) + (v[1] - c[1]).powi(2) + (w[2] - c[2]).powi(2);
    let prev = &e.frames[t][slot::ACTION];
    let cont: f32 = e.executed[t].iter().zip(prev).map(|(a, b)| (a - b).powi(2)).sum();
    [-vel, -e.power_w[t + 1], -(w[0] * w[0] + w[1] * w[1]), -cont]
}

/// Mean and std of each column of `rows`; a std below `floor` becomes 1 (a constant slot
/// then passes through unscaled instead of blowing up small deviations).
pub fn moments<const N: usize>(rows: impl Iterator<Item = [f32; N]>, floor: f64) -> ([f32; N], [f32; N]) {
    let (mean, std) = column_moments(rows, N, floor);
    (std::array::from_fn(|i| mean[i]), std::array::from_fn(|i| std[i]))
}

/// [`moments`] of rows `width` wide whose width is known only at run time.
pub fn column_moments<R: AsRef<[f32]>>(
    rows: impl Iterator<Item = R>,
    width: usize,
    floor: f64,
) -> (Vec<f32>, Vec<f32>) {
    let (mut s, mut s2, mut n) = (vec![0f64; width], vec![0f64; width], 0f64);
    for r in rows {
        for (i, &v) in r.as_ref().iter().take(width).enumerate() {
            s[i] += v as f64;
            s2[i] += (v as f64).powi(2);
        }
        n += 1.0;
    }
    let n = n.max(1.0);
    let mean = s.iter().map(|&x| (x / n) as f32).collect();
    let std = s
        .iter()
        .zip(&s2)
        .map(|(&x, &x2)| {
            let m = x / n;
            let sd = (x2 / n - m * m).max(0.0).sqrt();
            if sd < floor {
                1.0
            } else {
                sd as f32
            }
        })
        .collect();
    (mean, std)
}

/// Per-episode scaled rewards and their discounted returns, and which ticks the value may
/// learn from.
pub struct Returns {
    /// Per episode, per transition: r_i / scale_i.
    pub rewards: Vec<Vec<[f32; TERMS]>>,
    /// Per episode, per transition: Σ_k γ^k r_{t+k} (scaled), with a fall's tail.
    pub returns: Vec<Vec<[f32; TERMS]>>,
    /// Per episode: transitions `0..usable` have returns that are not cut short by the end
    /// of the recording.
    pub usable: Vec<usize>,
}

/// Monte-Carlo returns under `gamma`. A fall is terminal: the ticks after it are charged
/// `fall_reward` (scaled) forever, `fall_reward / (1 − γ)`, so falling is never cheaper than
/// walking on. An episode that merely ended is cut: its last `horizon_cut` transitions get
/// no value target (γ^cut of the return would be missing).
pub fn returns(
    episodes: &[Episode],
    scale: &[f32; TERMS],
    gamma: f32,
    fall_reward: &[f32; TERMS],
    horizon_cut: usize,
) -> Returns {
    let mut out = Returns {
        rewards: Vec::new(),
        returns: Vec::new(),
        usable: Vec::new(),
    };
    for e in episodes {
        let n = e.len().saturating_sub(1);
        let r: Vec<[f32; TERMS]> = (0..n)
            .map(|t| {
                let raw = reward(e, t);
                std::array::from_fn(|i| raw[i] / scale[i])
            })
            .collect();
        let mut g = if e.fell {
            fall_reward.map(|f| f / (1.0 - gamma))
        } else {
            [0.0; TERMS]
        };
        let mut ret = vec![[0.0; TERMS]; n];
        for t in (0..n).rev() {
            for i in 0..TERMS {
                g[i] = r[t][i] + gamma * g[i];
            }
            ret[t] = g;
        }
        out.usable
            .push(if e.fell { n } else { n.saturating_sub(horizon_cut) });
        out.rewards.push(r);
        out.returns.push(ret);
    }
    out
}

/// The held-out episodes: every `k`-th by a seeded shuffle (never individual ticks).
/// The seed of the hold-out split of data source `source` (0: the expert's, r: DAgger round r),
/// so the training and `gaitd-train evaluate` hold out the same episodes.
pub fn split_seed(seed: u64, source: usize) -> u64 {
    seed + source as u64
}

pub fn split(n: usize, holdout: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    use rand_core::{RngCore, SeedableRng};
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut idx: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        idx.swap(i, j);
    }
    let k = ((n as f64 * holdout).round() as usize).clamp(usize::from(n > 1), n.saturating_sub(1));
    let (val, train) = idx.split_at(k);
    let (mut t, mut v) = (train.to_vec(), val.to_vec());
    t.sort_unstable();
    v.sort_unstable();
    (t, v)
}

/// Observation mean/std over every frame of `episodes`.
pub fn obs_moments(episodes: &[&Episode]) -> ([f32; OBS_DIM], [f32; OBS_DIM]) {
    moments(episodes.iter().flat_map(|e| e.frames.iter().copied()), 1e-3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_of_rows_known_at_run_time_match_the_fixed_width_ones() {
        let rows = [[1.0f32, 5.0, 2.0], [3.0, 5.0, 4.0], [5.0, 5.0, 9.0]];
        let (m, s) = moments(rows.iter().copied(), 1e-6);
        let (mv, sv) = column_moments(rows.iter().map(|r| r.to_vec()), 3, 1e-6);
        assert_eq!((m.to_vec(), s.to_vec()), (mv, sv));
        assert_eq!(m, [3.0, 5.0, 5.0]);
        // The constant column's std is below the floor: 1, not 0.
        assert!((s[0] - (8.0f32 / 3.0).sqrt()).abs() < 1e-6 && s[1] == 1.0);
    }

    fn episode(n: usize, fell: bool) -> Episode {
        let mut e = Episode {
            fell,
            ..Episode::default()
        };
        for t in 0..n {
            e.frames.push([0.0; OBS_DIM]);
            e.executed.push([t as f32; 12]);
            e.label.push([0.0; 12]);
            e.vel_body.push([1.0, 0.0, 0.0]);
            e.gyro.push([0.1, 0.2, 0.3]);
            e.command.push([0.5, 0.0, 0.0]);
            e.power_w.push(100.0);
        }
        e
    }

    #[test]
    fn terms_follow_table_ii() {
        let e = episode(3, false);
        let r = reward(&e, 1);
        assert!((r[0] + (0.25 + 0.09)).abs() < 1e-6, "{r:?}");
        assert_eq!(r[1], -100.0);
        assert!((r[2] + 0.05).abs() < 1e-6);
        // a_1 = 1 everywhere against the frame's a_0 slot (0 in this synthetic frame).
        assert!((r[3] + 12.0).abs() < 1e-5);
    }

    #[test]
    fn a_fall_costs_more_than_walking_on() {
        let eps = [episode(50, false), episode(50, true)];
        let scale = [1.0; TERMS];
        let fall = [-10.0; TERMS];
        let r = returns(&eps, &scale, 0.9, &fall, 20);
        assert_eq!(r.usable, vec![29, 49]);
        assert!(r.returns[1][40][0] < r.returns[0][40][0]);
        // The first return is the discounted sum of the rewards.
        let mut g = 0.0;
        for t in (0..49).rev() {
            g = r.rewards[0][t][1] + 0.9 * g;
        }
        assert!((r.returns[0][0][1] - g).abs() < 1e-3);
    }

    #[test]
    fn split_is_by_episode_and_seeded() {
        let (t, v) = split(20, 0.1, 3);
        assert_eq!(v.len(), 2);
        assert_eq!(t.len(), 18);
        assert!(v.iter().all(|i| !t.contains(i)));
        assert_eq!(split(20, 0.1, 3), (t, v));
        assert_ne!(split(20, 0.1, 4).1, split(20, 0.1, 3).1);
    }
}
