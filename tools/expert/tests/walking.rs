//! The expert on the in-process simulator: it walks, tracks the command, can be driven through
//! the learning action space, and is deterministic.

use gaitd_expert::episode::{
    run_episode, run_episode_driven, run_many, Drive, EpisodeSpec, Learner, ModelParams, Push, PushClock,
    Segment, Tick,
};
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
        clock: PushClock::Window,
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
        clock: PushClock::Window,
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

#[test]
fn an_episode_clocked_push_fires_without_a_window_and_ticks_show_it() {
    let mut spec = EpisodeSpec::flat(Gait::trot(), 0.5, 0.0);
    spec.pushes.push(Push {
        at_s: 1.0,
        force: [0.0, 1500.0, 0.0],
        duration_s: 0.2,
        clock: PushClock::Episode,
    });
    let mut pushed_ticks = 0;
    let mut hook = |k: &Tick| pushed_ticks += usize::from(k.push[1] > 0.0);
    let r = run_episode(&spec, Some(&mut hook)).unwrap();
    assert!(r.fell && r.fell_at_s.unwrap() > 1.0, "{r:?}");
    assert!(pushed_ticks > 0);
}

#[test]
fn a_learner_needs_the_action_space_and_noise_is_seeded() {
    let mut spec = short(Gait::trot(), 0.5);
    spec.window_s = 0.5;
    let mut zero = |_: &Tick| [0.0; 12];
    let err = run_episode_driven(&spec, None, Some(&mut zero)).unwrap_err();
    assert!(err.contains("ActionSpace"), "{err}");
    spec.drive = Drive::ActionSpace;
    spec.action_noise_std = 0.3;
    let a = run_episode(&spec, None).unwrap();
    assert_eq!(a, run_episode(&spec, None).unwrap());
    spec.seed = 1;
    assert_ne!(a, run_episode(&spec, None).unwrap());
}

#[test]
fn the_expert_compensates_the_nominal_damping_on_a_randomised_robot() {
    assert_eq!(
        ExpertConfig::default().stance_damping_comp,
        ModelParams::default().joint_damping
    );
    let mut spec = short(Gait::trot(), 1.0);
    spec.drive = Drive::ActionSpace;
    spec.model = ModelParams {
        joint_damping: 2.0,
        joint_frictionloss: 0.3,
        joint_armature: 0.02,
        mass_scale: 1.1,
        motor_strength: 0.9,
    };
    let expert = spec.expert.clone();
    let r = run_episode(&spec, None).unwrap();
    assert_eq!(spec.expert, expert);
    assert!(!r.fell && (r.mean_vx - 1.0).abs() < 0.2, "{r:?}");
}

/// A learner that acts on the clock and gait only, as the clone's frames see them.
struct ClockDriven {
    labels: bool,
    seen: Vec<(f64, [f64; 3], f64, [f64; 3])>,
}

impl Learner for ClockDriven {
    fn act(&mut self, k: &Tick) -> [f64; 12] {
        let g = k.out.gait;
        self.seen
            .push((k.out.clock_g, g.theta, g.freq_hz, k.out.cmd_filtered));
        let s = (std::f64::consts::TAU * k.out.clock_g).sin();
        std::array::from_fn(|j| if j % 3 == 2 { 0.2 * s } else { 0.0 })
    }
    fn reads_labels(&self) -> bool {
        self.labels
    }
}

#[test]
fn a_learner_that_reads_no_labels_sees_the_same_clock_without_the_mpc() {
    let mut spec = short(Gait::trot(), 0.8);
    spec.drive = Drive::ActionSpace;
    spec.window_s = 1.0;
    // A gait change mid-walk: the clock's smoothing toward the new gait is part of what must match.
    spec.segments.push(Segment {
        at_s: spec.expert.stand_s + 0.5,
        speed: 1.2,
        yaw_rate: 0.3,
        gait: Gait::new([0.0, 0.5, 0.0], 2.5),
    });
    let run = |labels| {
        let mut l = ClockDriven {
            labels,
            seen: Vec::new(),
        };
        let r = run_episode_driven(&spec, None, Some(&mut l)).unwrap();
        (r, l.seen)
    };
    let (with, seen_with) = run(true);
    let (without, seen_without) = run(false);
    assert!(
        with.mpc_solves > 0 && without.mpc_solves == 0,
        "{with:?} {without:?}"
    );
    assert!(seen_with.len() > 300, "{}", seen_with.len());
    assert_eq!(seen_with, seen_without);
    let g0 = seen_with.first().unwrap().1;
    assert!(seen_with.iter().any(|s| s.1 != g0), "the gait never changed");
    assert_eq!(
        (
            with.fell,
            with.ticks,
            with.mean_vx,
            with.vx_err,
            with.mean_power_w
        ),
        (
            without.fell,
            without.ticks,
            without.mean_vx,
            without.vx_err,
            without.mean_power_w
        )
    );
}
