//! A frame built by the training tool from a recorded tick equals the frame the daemon builds
//! from the same LowState through its own path (`gaitd::learned::Learned::observe`), the
//! estimator's slot included: the episode is replayed tick by tick through the daemon.

use gaitd::config::{Config, Mode};
use gaitd::learned::Learned;
use gaitd_expert::collect::CollectSize;
use gaitd_expert::ExpertConfig;
use gaitd_schema::{LowCmd, LowState, Message, OperatorCmd};
use gaitd_weights::obs::{slot, OBS_DIM};

#[test]
fn a_recorded_tick_gives_the_daemons_frame() {
    let dir = std::env::temp_dir().join(format!("gaitd-train-frames-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let size = CollectSize {
        episodes: 1,
        episode_s: 1.5,
        episodes_per_shard: 1,
        segment_s: 0.5,
    };
    let noise = 0.3;
    gaitd_expert::collect::collect_with(&dir, &size, 5, &ExpertConfig::default(), &|_| None, noise).unwrap();
    let eps = gaitd_train::dataset::load_raw(&dir).unwrap();
    // Frames are built in the dataset's own action space, which must be the one the weights
    // are exported with: another is refused, naming it.
    let mut m = gaitd_expert::collect::read_manifest(&dir).unwrap();
    m.action_space.clip *= 2.0;
    std::fs::write(dir.join("dataset.toml"), toml::to_string(&m).unwrap()).unwrap();
    let e = format!("{:#}", gaitd_train::dataset::load(&dir, 0).unwrap_err());
    assert!(e.contains("the dataset's action space"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
    let e = &eps[0];
    assert!(e.len() > 300, "{} ticks", e.len());
    // The truth beside the frames: every tick's contacts, trunk height and push; standing, the
    // feet touch the ground and the trunk is above it.
    assert_eq!(
        (e.contact.len(), e.height.len(), e.push_n.len()),
        (e.len(), e.len(), e.len())
    );
    assert!(e.push_n.iter().all(|&f| f.is_finite() && f >= 0.0));
    assert!(e.contact.iter().flatten().all(|&c| c == 0.0 || c == 1.0));
    let last = e.len() - 1;
    assert!(
        e.contact[last].iter().sum::<f32>() >= 2.0,
        "{:?}",
        e.contact[last]
    );
    assert!(
        e.height[last] > 0.15 && e.height[last] < 0.5,
        "{} m",
        e.height[last]
    );

    let dreamer = gaitd_weights::random(1, &[16]).unwrap();
    // The training tool completes recorded frames with the estimator as the daemon does live.
    let est = gaitd_planner::Estimator::new(
        &dreamer.estimator,
        &dreamer.manifest.normalisation,
        gaitd_mlp::Kernel::best(),
    )
    .unwrap();
    let mut recorded = e.frames.clone();
    gaitd_train::frames::fill_estimates(&est, &mut recorded);
    let mut cfg = Config {
        mode: Mode::Policy,
        ..Config::default()
    };
    cfg.gait.duty = e.raw[0].gait[4];
    let mut l = Learned::new(&cfg, &dreamer).unwrap();
    let dt = 1.0 / cfg.rate_hz as f32;
    let mut cmd = LowCmd::empty(1);
    let mut estimates = 0;
    for (t, (raw, want)) in e.raw.iter().zip(&recorded).enumerate() {
        l.set_clock(raw.clock - raw.gait[3] * dt);
        let mut state = LowState::empty(1);
        state.q = raw.q;
        state.dq = raw.dq;
        state.imu_quat = raw.imu_quat;
        state.imu_gyro = raw.gyro;
        let mut op = OperatorCmd::empty(1);
        op.vx = raw.command[0];
        op.vy = raw.command[1];
        op.yaw_rate = raw.command[2];
        op.fixed_gait = 1;
        op.gait = [raw.gait[0], raw.gait[1], raw.gait[2]];
        op.gait_freq_hz = raw.gait[3];
        l.observe(&state, &op);
        let daemon = l.frame();
        for j in 0..OBS_DIM {
            // The action slots go through q_des and back in the daemon (it records what it
            // sent): equal up to that round trip; the clock through one f·dt step; the
            // estimate through the history of both.
            let tol = if slot::ACTION.contains(&j) || slot::LAST_ACTION.contains(&j) {
                1e-5
            } else if slot::CLOCK_SIN.contains(&j)
                || slot::CLOCK_COS.contains(&j)
                || slot::BASE_LIN_VEL.contains(&j)
            {
                1e-4
            } else {
                0.0
            };
            assert!(
                (daemon[j] - want[j]).abs() <= tol,
                "tick {t} slot {j}: daemon {} recorded {}",
                daemon[j],
                want[j]
            );
        }
        if daemon[slot::BASE_LIN_VEL].iter().any(|&v| v != 0.0) {
            estimates += 1;
        }
        // The daemon's memory of what it sent: the recorded executed action.
        l.command(&e.executed[t], &mut cmd);
        l.sent(&cmd);
    }
    assert_eq!(estimates, e.len(), "every frame carries an estimate");
    // The recorded actions are what was executed, not only the expert's labels (noise on).
    assert!(e.executed.iter().zip(&e.label).any(|(a, b)| a != b));
}
