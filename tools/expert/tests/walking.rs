//! The expert on the in-process simulator: it walks, tracks the command, can be driven through
//! the learning action space, and is deterministic.

use gaitd_expert::episode::{run_episode, run_many, Drive, EpisodeSpec, Push};
use gaitd_expert::{ExpertConfig, Gait};

fn short(gait: Gait, speed: f64) -> EpisodeSpec {
    EpisodeSpec::flat(gait, speed, 2.0)
}

#[test]
fn every_named_gait_walks_at_one_metre_per_second() {
    let specs: Vec<EpisodeSpec> = Gait::named().iter().map(|(_, g)| short(*g, 1.0)).collect();
    for ((name, _), r) in Gait::named().iter().zip(run_many(&specs)) {
        let r = r.unwrap();
        assert!(!r.fell, "{name} fell at {:?}", r.fell_at_s);
        assert!((r.mean_vx - 1.0).abs() < 0.05, "{name}: mean vx {}", r.mean_vx);
        assert!(r.vx_err < 0.2, "{name}: vx error {}", r.vx_err);
        assert_eq!(r.mpc_failures, 0, "{name}");
        let cot = r.cot.unwrap();
        assert!(cot > 0.3 && cot < 4.0, "{name}: CoT {cot}");
    }
}

#[test]
fn a_continuous_gait_vector_walks_too() {
    let r = run_episode(&short(Gait::new([0.3, 0.1, 0.2], 2.5), 0.8), None).unwrap();
    assert!(!r.fell, "{r:?}");
    assert!((r.mean_vx - 0.8).abs() < 0.1, "{r:?}");
}

#[test]
fn the_action_space_reproduces_the_expert_torques_and_walks() {
    let mut spec = short(Gait::trot(), 1.0);
    let torque = run_episode(&spec, None).unwrap();
    // Measured on the torque-driven run: the PD torque of the converted action at every substep.
    assert!(
        torque.repro_rms_nm < 0.1 * torque.torque_rms_nm,
        "{} vs {}",
        torque.repro_rms_nm,
        torque.torque_rms_nm
    );
    spec.drive = Drive::ActionSpace;
    let pd = run_episode(&spec, None).unwrap();
    assert!(!pd.fell && (pd.mean_vx - 1.0).abs() < 0.1, "{pd:?}");
}

#[test]
fn the_same_spec_gives_the_same_episode() {
    let mut spec = short(Gait::pace(), 0.6);
    spec.pushes.push(Push {
        at_s: 0.5,
        force: [0.0, 50.0, 0.0],
        duration_s: 0.1,
    });
    let a = run_episode(&spec, None).unwrap();
    let b = run_episode(&spec, None).unwrap();
    assert_eq!(a, b);
}

#[test]
fn a_hard_lateral_push_is_a_fall_and_is_reported_as_one() {
    let mut spec = short(Gait::trot(), 0.5);
    spec.pushes.push(Push {
        at_s: 0.2,
        force: [0.0, 1500.0, 0.0],
        duration_s: 0.2,
    });
    let r = run_episode(&spec, None).unwrap();
    assert!(r.fell && r.fell_at_s.is_some(), "{r:?}");
}

#[test]
fn bad_configurations_are_refused() {
    let mut spec = short(Gait::trot(), 0.5);
    spec.gait.freq_hz = f64::NAN;
    assert!(run_episode(&spec, None).unwrap_err().contains("frequency"));
    let bad: Result<ExpertConfig, _> = toml::from_str("swing_hieght = 0.1");
    assert!(bad.unwrap_err().to_string().contains("swing_hieght"));
    let cfg: ExpertConfig = toml::from_str("height = -1.0").unwrap();
    assert!(cfg.validate().unwrap_err().contains("height"));
    let cfg: ExpertConfig = toml::from_str("[mpc]\nhorizon = 0").unwrap();
    assert!(cfg.validate().unwrap_err().contains("horizon"));
}
