//! The example scenarios parse, validate and round-trip.

use gaitd_schema::operator_mode;
use gaitd_sim::*;

fn example(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(name)
}

#[test]
fn stand_example() {
    let s = Scenario::from_file(example("stand.toml")).unwrap();
    assert_eq!(s.duration_s, 10.0);
    assert_eq!(s.initial_pose, InitialPose::Lying);
    assert_eq!(s.command_at(5.0).mode, operator_mode::STAND);
    assert_eq!(s.ticks(), 3300);
    assert_eq!(Scenario::from_str(&s.to_toml_string()).unwrap(), s);
}

#[test]
fn walk_push_example() {
    let s = Scenario::from_file(example("walk_push.toml")).unwrap();
    assert_eq!(Scenario::from_str(&s.to_toml_string()).unwrap(), s);
    let c = s.command_at(5.0);
    assert_eq!(
        (c.mode, c.vx, c.fixed_gait, c.gait, c.gait_freq_hz),
        (operator_mode::WALK, 0.5, 1, [0.5, 0.0, 0.0], 3.0)
    );
    let c = s.command_at(9.0);
    assert_eq!((c.vx, c.yaw_rate, c.fixed_gait), (1.0, 0.5, 0));
    assert_eq!(s.command_at(18.0).mode, operator_mode::STAND);
    let pushes: Vec<_> = s.pushes_starting(9.99, 10.01).collect();
    assert_eq!(pushes.len(), 1);
    assert_eq!(pushes[0].force, [0.0, 60.0, 0.0]);
    assert_eq!(s.env_config().latency_s, 0.01);
    assert_eq!(s.physics_params().ground_friction, 0.8);
    // The settings build a model and an env.
    let m = std::sync::Arc::new(Go1Model::builtin(&s.physics_params()).unwrap());
    let env = Go1Env::new(m, s.env_config());
    assert_eq!(
        env.motors().delay_substeps(),
        (0.01 / env.physics_dt()).round() as u64
    );
}

#[test]
fn missing_file_is_an_io_error() {
    assert!(matches!(
        Scenario::from_file(example("absent.toml")),
        Err(ScenarioError::Io { .. })
    ));
}
