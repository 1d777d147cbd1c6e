//! The bounded, CI-sized version of the `daemon_config` fuzz target (tools/fuzz): any text is
//! accepted as a valid config or refused with an error naming a key it holds, and a valid
//! config reads back exactly as written.

mod fuzz_body;

use fuzz_body::{check_config_bytes, check_config_text, check_entries, render, Entry, Key, Kind, KEYS};
use gaitd::config::{Clocking, Config, Mode, Scheduler};
use gaitd_planner::{InitMean, Momentum, OutputMode};
use proptest::prelude::*;
use proptest::sample::Index;
use toml::Value;

/// Fixed case counts keep the three fuzz_* test files well under 30 s of CI time together.
fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        ..ProptestConfig::default()
    }
}

fn entry(k: &Key, value: Value) -> Entry {
    Entry {
        table: k.table.into(),
        name: k.name.into(),
        value,
    }
}

fn unit_f32(lo: f32, hi: f32) -> impl Strategy<Value = f32> {
    prop_oneof![
        Just(lo),
        Just(hi),
        (0.0f32..=1.0).prop_map(move |u| (lo + u * (hi - lo)).clamp(lo, hi)),
    ]
}

/// A valid value of `kind` (see `KEYS`).
fn valid(kind: Kind) -> BoxedStrategy<Value> {
    match kind {
        Kind::F32(lo, hi) => unit_f32(lo, hi).prop_map(|x| Value::Float(x as f64)).boxed(),
        Kind::F64(lo, hi) => (lo..=hi).prop_map(Value::Float).boxed(),
        Kind::Int(lo, hi) => (lo..=hi).prop_map(Value::Integer).boxed(),
        Kind::Choice(names) => prop::sample::select(names)
            .prop_map(|s| Value::String(s.into()))
            .boxed(),
        Kind::Text => "[a-z0-9/._-]{1,20}".prop_map(Value::String).boxed(),
        Kind::Bool => any::<bool>().prop_map(Value::Boolean).boxed(),
        Kind::F32s(n, lo, hi) => {
            prop::collection::vec(unit_f32(lo, hi).prop_map(|x| Value::Float(x as f64)), n)
                .prop_map(Value::Array)
                .boxed()
        }
        Kind::Section => Just(Value::Table(toml::Table::new())).boxed(),
    }
}

/// The bounds beyond which a key is refused on its own over the defaults (its own range, or the
/// rule that ties it to a default: kp_start ≤ kp = 80, elites ≤ 32 + 8, plan_margin_us under the
/// 3030 µs period, sigma_min ≤ sigma_max = 2).
fn refused_beyond(dotted: &str) -> (Option<f64>, Option<f64>) {
    match dotted {
        "rate_hz" => (Some(10.0), Some(2000.0)),
        "stale_ticks_to_damp" => (Some(1.0), Some(u32::MAX as f64)),
        "shutdown_damping_ticks" => (Some(0.0), Some(u32::MAX as f64)),
        "damping_kd" | "stand.kp" => (Some(0.0), Some(if dotted == "stand.kp" { 500.0 } else { 50.0 })),
        "robot_mass_kg" => (Some(5.0), Some(30.0)),
        "plan_margin_us" => (Some(0.0), Some(3030.0)),
        "stand.height_m" => (Some(0.15), Some(0.33)),
        "stand.rise_time_s" => (Some(0.2), Some(10.0)),
        "stand.kd" => (Some(0.0), Some(50.0)),
        "stand.kp_start" => (Some(0.0), Some(80.0)),
        "gait.theta" | "planner.gamma" | "planner.momentum_beta" => (Some(0.0), Some(1.0)),
        "gait.freq_hz" => (Some(1.0), Some(5.0)),
        "gait.duty" => (Some(0.1), Some(0.9)),
        "planner.horizon" => (Some(1.0), Some(16.0)),
        "planner.iterations" => (Some(1.0), Some(64.0)),
        "planner.samples" => (Some(1.0), Some(8192.0)),
        "planner.policy_samples" => (Some(1.0), Some(1024.0)),
        "planner.elites" => (Some(1.0), Some(40.0)),
        "realtime.priority" => (Some(1.0), Some(99.0)),
        "realtime.cpu" => (Some(0.0), Some(1023.0)),
        "planner.sigma_min" => (Some(0.0), Some(2.0)),
        "planner.sigma_max" => (Some(0.05), None),
        "planner.temperature"
        | "planner.sigma_init_action"
        | "planner.sigma_init_gait"
        | "planner.sigma_policy"
        | "planner.alphas"
        | "planner.seed" => (Some(0.0), None),
        _ => (None, None),
    }
}

/// A number strictly past `bound` (down when `up` is false), from just past it to far out;
/// integers stay integers.
fn past(kind: Kind, bound: f64, up: bool, far: f64) -> Value {
    let dir = if up { 1.0 } else { -1.0 };
    match kind {
        Kind::Int(..) => Value::Integer(bound as i64 + dir as i64 * (1 + far as i64)),
        _ => {
            let step = (bound.abs() * 1e-3).max(1e-3);
            let v = bound + dir * step * (1.0 + far);
            // Stored as f32: make sure the f32 is past the bound too.
            let v32 = v as f32 as f64;
            Value::Float(if (v32 - bound) * dir > 0.0 { v32 } else { v })
        }
    }
}

/// A value that must be refused for `k` on its own.
fn refused_value(k: &'static Key) -> BoxedStrategy<Value> {
    let (lo, hi) = refused_beyond(&k.dotted());
    let far = prop_oneof![Just(0.0f64), 0.0..10.0, 10.0..1e6];
    let kind = k.kind;
    let mut options: Vec<BoxedStrategy<Value>> = Vec::new();
    let mut number = |bound: Option<f64>, up: bool| {
        if let Some(b) = bound {
            let s = far.clone().prop_map(move |f| past(kind, b, up, f));
            options.push(match kind {
                // One element of the array out of range, the others valid.
                Kind::F32s(n, ..) => (s, 0..n)
                    .prop_map(move |(v, i)| {
                        let mut a = vec![Value::Float(0.5); n];
                        a[i] = v;
                        Value::Array(a)
                    })
                    .boxed(),
                _ => s.boxed(),
            });
        }
    };
    number(lo, false);
    number(hi, true);
    // A wrong type: a table where a value goes, a string where a number goes, and so on.
    options.push(match kind {
        Kind::Bool => prop_oneof![Just(Value::Integer(1)), Just(Value::String("yes".into()))].boxed(),
        Kind::Choice(_) | Kind::Text | Kind::Section => {
            prop_oneof![Just(Value::Integer(1)), Just(Value::Boolean(true))].boxed()
        }
        _ => prop_oneof![
            Just(Value::String("x".into())),
            Just(Value::Boolean(false)),
            Just(Value::Table(toml::Table::new()))
        ]
        .boxed(),
    });
    if let Kind::Choice(names) = kind {
        options.push(
            "[a-z_]{1,8}"
                .prop_filter("not a valid name", move |s| !names.contains(&s.as_str()))
                .prop_map(Value::String)
                .boxed(),
        );
    }
    if matches!(kind, Kind::F32(..) | Kind::F64(..)) {
        options.push(
            prop::sample::select(vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY])
                .prop_map(Value::Float)
                .boxed(),
        );
    }
    proptest::strategy::Union::new(options).boxed()
}

/// Any value for `k`: valid, refused, or of a random type.
fn any_value(k: &'static Key) -> BoxedStrategy<Value> {
    prop_oneof![
        2 => valid(k.kind),
        2 => refused_value(k),
        1 => prop_oneof![
            any::<i64>().prop_map(Value::Integer),
            any::<f64>().prop_map(Value::Float),
            any::<bool>().prop_map(Value::Boolean),
            "[ -~]{0,10}".prop_map(Value::String),
        ],
    ]
    .boxed()
}

fn any_entry() -> impl Strategy<Value = Entry> {
    (any::<Index>(), 0u8..20).prop_flat_map(|(i, unknown)| {
        let k: &'static Key = i.get(KEYS);
        if unknown == 0 {
            // An unknown key, in the table of a real one.
            ("[a-z]{1,6}", any_value(k))
                .prop_map(move |(n, v)| Entry {
                    table: k.table.into(),
                    name: format!("x_{n}"),
                    value: v,
                })
                .boxed()
        } else {
            any_value(k).prop_map(move |v| entry(k, v)).boxed()
        }
    })
}

/// What the parsed config holds for `k`, as the value written.
fn read_back(c: &Config, k: &Key) -> Value {
    let f = |x: f32| Value::Float(x as f64);
    let i = |x: u64| Value::Integer(x as i64);
    let s = |x: &str| Value::String(x.into());
    let fs = |v: &[f32]| Value::Array(v.iter().map(|&x| f(x)).collect());
    let p = &c.planner;
    let opt_f = |x: Option<f32>| f(x.expect("written"));
    let opt_i = |x: Option<usize>| i(x.expect("written") as u64);
    match k.dotted().as_str() {
        "clocking" => s(match c.clocking {
            Clocking::Realtime => "realtime",
            Clocking::Lockstep => "lockstep",
        }),
        "rate_hz" => Value::Float(c.rate_hz),
        "stale_ticks_to_damp" => i(c.stale_ticks_to_damp.into()),
        "shutdown_damping_ticks" => i(c.shutdown_damping_ticks.into()),
        "damping_kd" => f(c.damping_kd),
        "robot_mass_kg" => f(c.robot_mass_kg),
        "mode" => s(match c.mode {
            Mode::Stand => "stand",
            Mode::Policy => "policy",
            Mode::Mppi => "mppi",
            Mode::Shadow => "shadow",
        }),
        "weights" => s(c.weights.as_ref().expect("written").to_str().unwrap()),
        "plan_margin_us" => i(c.plan_margin_us.into()),
        "stand.height_m" => f(c.stand.height_m),
        "stand.rise_time_s" => f(c.stand.rise_time_s),
        "stand.kp" => f(c.stand.kp),
        "stand.kd" => f(c.stand.kd),
        "stand.kp_start" => f(c.stand.kp_start),
        "gait.theta" => fs(&c.gait.theta),
        "gait.freq_hz" => f(c.gait.freq_hz),
        "gait.duty" => f(c.gait.duty),
        "planner.profile" => s(p.profile.as_deref().expect("written")),
        "planner.horizon" => opt_i(p.horizon),
        "planner.iterations" => opt_i(p.iterations),
        "planner.samples" => opt_i(p.samples),
        "planner.policy_samples" => opt_i(p.policy_samples),
        "planner.elites" => opt_i(p.elites),
        "planner.gamma" => opt_f(p.gamma),
        "planner.momentum_beta" => opt_f(p.momentum_beta),
        "planner.momentum" => s(match p.momentum.expect("written") {
            Momentum::NewFit => "new_fit",
            Momentum::Previous => "previous",
        }),
        "planner.temperature" => opt_f(p.temperature),
        "planner.sigma_init_action" => opt_f(p.sigma_init_action),
        "planner.sigma_init_gait" => opt_f(p.sigma_init_gait),
        "planner.sigma_min" => opt_f(p.sigma_min),
        "planner.sigma_max" => opt_f(p.sigma_max),
        "planner.sigma_policy" => opt_f(p.sigma_policy),
        "planner.alphas" => fs(&p.alphas.expect("written")),
        "planner.output" => s(match p.output.expect("written") {
            OutputMode::Sample => "sample",
            OutputMode::Mean => "mean",
        }),
        "planner.init_mean" => s(match p.init_mean.expect("written") {
            InitMean::Shifted => "shifted",
            InitMean::Policy => "policy",
        }),
        "planner.seed" => i(p.seed.expect("written")),
        "planner.kernel" => s(p.kernel.as_deref().expect("written")),
        "realtime.lock_memory" => Value::Boolean(c.realtime.lock_memory),
        "realtime.scheduler" => s(match c.realtime.scheduler {
            Scheduler::Other => "other",
            Scheduler::Fifo => "fifo",
            Scheduler::Rr => "rr",
        }),
        "realtime.priority" => i(c.realtime.priority as u64),
        "realtime.cpu" => i(c.realtime.cpu.expect("written") as u64),
        "realtime.required" => Value::Boolean(c.realtime.required),
        other => panic!("read_back does not know {other}"),
    }
}

/// Every key but the sections, each with a valid value.
fn valid_document() -> impl Strategy<Value = Vec<Entry>> {
    KEYS.iter()
        .filter(|k| !matches!(k.kind, Kind::Section))
        .map(|k| valid(k.kind).prop_map(move |v| entry(k, v)).boxed())
        .collect::<Vec<_>>()
}

#[test]
fn the_example_file_and_an_empty_file_are_valid() {
    let example = include_str!("../gaitd.example.toml");
    check_config_text(example).unwrap();
    check_config_text("").unwrap();
}

proptest! {
    #![proptest_config(config(1024))]

    #[test]
    fn random_bytes_never_panic(data in prop::collection::vec(any::<u8>(), 0..1500)) {
        check_config_bytes(&data);
    }

    #[test]
    fn toml_like_text_never_panics(text in "[a-z_=\\[\\]\\.\"'0-9 \n{},+-]{0,300}") {
        let _ = check_config_text(&text);
    }

    /// A valid document of every key parses, and each key reads back exactly as written.
    #[test]
    fn valid_configs_round_trip(entries in valid_document()) {
        let (text, written) = render(&entries).expect("renders");
        let c = check_config_text(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
        for (e, k) in written.iter().zip(KEYS.iter().filter(|k| !matches!(k.kind, Kind::Section))) {
            prop_assert_eq!(&read_back(&c, k), &e.value, "{}", k.dotted());
        }
    }

    /// One refused value over the defaults is refused, naming its key.
    #[test]
    fn a_refused_value_is_named(
        (k, v) in any::<Index>().prop_flat_map(|i| {
            let k: &'static Key = i.get(KEYS);
            (Just(k), refused_value(k))
        }),
    ) {
        let r = check_entries(&[entry(k, v.clone())]).expect("renders");
        prop_assert!(r.is_err(), "{} = {} accepted", k.dotted(), v);
    }

    /// Documents of real keys with values of random type and range: valid, or refused naming a
    /// key they hold (check_entries asserts it).
    #[test]
    fn random_documents_are_valid_or_name_a_key(entries in prop::collection::vec(any_entry(), 0..12)) {
        prop_assert!(check_entries(&entries).is_some());
    }
}
