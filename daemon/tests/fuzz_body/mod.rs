//! Text in, a verdict out: the shared body of the `daemon_config` fuzz target (tools/fuzz) and
//! of the bounded property tests in `fuzz_config.rs`. Every `assert!` here is an invariant of
//! config loading; `Config::from_toml` itself must answer with a `ConfigError`, never a panic.
#![allow(dead_code)]

use gaitd::config::{Config, ConfigError};

/// What a valid value of a key looks like.
#[derive(Clone, Copy, Debug)]
pub enum Kind {
    /// A float stored as f32, valid in [lo, hi].
    F32(f32, f32),
    F64(f64, f64),
    Int(i64, i64),
    /// One of these names.
    Choice(&'static [&'static str]),
    /// Any string (a path).
    Text,
    Bool,
    /// `n` f32s, each valid in [lo, hi].
    F32s(usize, f32, f32),
    /// A whole section (`[stand]`, `[gait]`, `[planner]`).
    Section,
}

/// A key of the daemon's config; `table` is "" at the top level.
#[derive(Clone, Copy, Debug)]
pub struct Key {
    pub table: &'static str,
    pub name: &'static str,
    pub kind: Kind,
}

const U32_MAX: i64 = u32::MAX as i64;

macro_rules! keys {
    ($($table:literal $name:ident $kind:expr;)*) => {
        &[$(Key { table: $table, name: stringify!($name), kind: $kind }),*]
    };
}

/// Every key `Config` reads, with a range of valid values narrowed so that any mix of them is a
/// valid config when the whole document is written (kp_start ≤ kp, sigma_min ≤ sigma_max,
/// elites ≤ samples + policy_samples, plan_margin_us under the shortest period). No key needs
/// another: a learned mode without `weights` gets the default at start-up.
pub const KEYS: &[Key] = keys! {
    "" clocking Kind::Choice(&["realtime", "lockstep"]);
    "" rate_hz Kind::F64(10.0, 2000.0);
    "" stale_ticks_to_damp Kind::Int(1, U32_MAX);
    "" shutdown_damping_ticks Kind::Int(0, U32_MAX);
    "" damping_kd Kind::F32(0.001, 50.0);
    "" robot_mass_kg Kind::F32(5.0, 30.0);
    "" mode Kind::Choice(&["stand", "policy", "mppi", "shadow"]);
    "" weights Kind::Text;
    "" plan_margin_us Kind::Int(0, 499);
    "" stand Kind::Section;
    "" gait Kind::Section;
    "" planner Kind::Section;
    "stand" height_m Kind::F32(0.15, 0.33);
    "stand" rise_time_s Kind::F32(0.2, 10.0);
    "stand" kp Kind::F32(0.001, 500.0);
    "stand" kd Kind::F32(0.0, 50.0);
    "stand" kp_start Kind::F32(0.0, 0.001);
    "gait" theta Kind::F32s(3, 0.0, 0.999);
    "gait" freq_hz Kind::F32(1.0, 5.0);
    "gait" duty Kind::F32(0.1, 0.9);
    "planner" profile Kind::Choice(&["paper", "realtime"]);
    "planner" horizon Kind::Int(1, 16);
    "planner" iterations Kind::Int(1, 64);
    "planner" samples Kind::Int(1, 8192);
    "planner" policy_samples Kind::Int(1, 1024);
    "planner" elites Kind::Int(1, 2);
    "planner" gamma Kind::F32(0.0, 1.0);
    "planner" momentum_beta Kind::F32(0.0, 1.0);
    "planner" momentum Kind::Choice(&["new_fit", "previous"]);
    "planner" temperature Kind::F32(0.001, 1000.0);
    "planner" sigma_init_action Kind::F32(0.0, 10.0);
    "planner" sigma_init_gait Kind::F32(0.0, 10.0);
    "planner" sigma_min Kind::F32(0.0, 0.05);
    "planner" sigma_max Kind::F32(2.0, 10.0);
    "planner" sigma_policy Kind::F32(0.0, 10.0);
    "planner" alphas Kind::F32s(6, 0.0, 10.0);
    "planner" output Kind::Choice(&["sample", "mean"]);
    "planner" init_mean Kind::Choice(&["shifted", "policy"]);
    "planner" seed Kind::Int(0, i64::MAX);
    "planner" kernel Kind::Choice(&["auto", "scalar", "glam", "avx2", "avx512"]);
    "" realtime Kind::Section;
    "realtime" lock_memory Kind::Bool;
    "realtime" scheduler Kind::Choice(&["other", "fifo", "rr"]);
    "realtime" priority Kind::Int(1, 99);
    "realtime" cpu Kind::Int(0, 1023);
    "realtime" required Kind::Bool;
};

impl Key {
    /// "stand.kp", "rate_hz": how `ConfigError::Invalid` names it.
    pub fn dotted(&self) -> String {
        if self.table.is_empty() {
            self.name.to_string()
        } else {
            format!("{}.{}", self.table, self.name)
        }
    }
}

/// One `key = value` of a generated document; `table` "" is the top level.
#[derive(Clone, Debug, PartialEq)]
pub struct Entry {
    pub table: String,
    pub name: String,
    pub value: toml::Value,
}

impl Entry {
    pub fn dotted(&self) -> String {
        if self.table.is_empty() {
            self.name.clone()
        } else {
            format!("{}.{}", self.table, self.name)
        }
    }
}

/// Renders entries as a TOML document (a later entry for the same key wins; a section given a
/// new value drops its keys). Returns the text and the entries it holds.
pub fn render(entries: &[Entry]) -> Option<(String, Vec<Entry>)> {
    let mut doc = toml::Table::new();
    let mut written: Vec<Entry> = Vec::new();
    for e in entries {
        let table = if e.table.is_empty() {
            &mut doc
        } else {
            let t = doc
                .entry(e.table.clone())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            match t {
                toml::Value::Table(t) => t,
                _ => continue,
            }
        };
        if e.table.is_empty() && table.get(&e.name).is_some_and(|v| v.is_table()) {
            // A section replaced: its keys go.
            written.retain(|w| w.table != e.name);
        }
        table.insert(e.name.clone(), e.value.clone());
        written.retain(|w| !(w.table == e.table && w.name == e.name));
        written.push(e.clone());
    }
    toml::to_string(&doc).ok().map(|text| (text, written))
}

/// Which keys can make `field` the culprit without being `field` themselves (cross-field rules).
fn causes(field: &str) -> &'static [&'static str] {
    match field {
        "stand.kp_start" => &["stand.kp"],
        "plan_margin_us" => &["rate_hz"],
        "planner.elites" => &["planner.samples", "planner.policy_samples", "planner.profile"],
        "planner.sigma_min" => &["planner.sigma_max"],
        _ => &[],
    }
}

/// Whether `e` names a key of the document `written`, or a key a rule ties to one of them.
pub fn names_a_written_key(e: &ConfigError, written: &[Entry]) -> bool {
    // A section written whole (serde also reads a struct from an array) holds its keys.
    let has = |dotted: &str| {
        written.iter().any(|w| {
            w.dotted() == dotted
                || (w.table.is_empty()
                    && dotted
                        .strip_prefix(w.name.as_str())
                        .is_some_and(|r| r.starts_with('.')))
        })
    };
    let blames = |field: &str| has(field) || causes(field).iter().any(|c| has(c));
    match e {
        ConfigError::Invalid { field, .. } => blames(field),
        ConfigError::Planner(msg) => {
            let field = msg.split([' ', '=']).next().unwrap_or("");
            field.starts_with("planner.") && blames(field)
        }
        // The parser quotes the offending line (`key = value`, a `[key]` header) or names the
        // key in backticks.
        ConfigError::Parse { message, .. } => written.iter().any(|w| {
            [
                format!("{} =", w.name),
                format!("`{}`", w.name),
                format!("[{}]", w.dotted()),
            ]
            .iter()
            .any(|p| message.contains(p.as_str()))
        }),
        // Start-up errors: from_toml never gives them.
        ConfigError::Read { .. } | ConfigError::NoWeights { .. } => false,
    }
}

/// Parses config text; an accepted config is valid, a refused one says why.
pub fn check_config_text(text: &str) -> Result<Config, ConfigError> {
    let r = Config::from_toml(text);
    match &r {
        Ok(c) => {
            c.validate().expect("from_toml validates");
            assert!(c.period_ns() > 0);
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with("config"), "{msg}");
            assert!(msg.len() > "config: ".len(), "{msg}");
        }
    }
    r
}

/// Renders `entries`, parses the result and, when refused, checks that the error names one of
/// the keys written (or one a rule ties to them). `None` if the entries cannot be written.
pub fn check_entries(entries: &[Entry]) -> Option<Result<Config, ConfigError>> {
    let (text, written) = render(entries)?;
    let r = check_config_text(&text);
    if let Err(e) = &r {
        assert!(
            names_a_written_key(e, &written),
            "{e}\nnames none of the keys in:\n{text}"
        );
    }
    Some(r)
}

/// A value for `kind` from `b` (the fuzz target's structured mode): the class byte picks a valid
/// value, a raw number, a string, a bool, an array, a table or a non-finite float.
pub fn value_from_bytes(kind: Kind, class: u8, b: [u8; 8]) -> toml::Value {
    use toml::Value;
    let u = u64::from_le_bytes(b);
    let unit = gaitd_rt::sample::unit_f64(u);
    match class % 8 {
        0 => match kind {
            Kind::F32(lo, hi) => Value::Float((lo + unit as f32 * (hi - lo)).clamp(lo, hi) as f64),
            Kind::F64(lo, hi) => Value::Float((lo + unit * (hi - lo)).clamp(lo, hi)),
            Kind::Int(lo, hi) => Value::Integer(lo + (u % ((hi - lo) as u64 + 1)) as i64),
            Kind::Choice(names) => Value::String(names[u as usize % names.len()].into()),
            Kind::Text => Value::String(format!("w{}", u % 100)),
            Kind::Bool => Value::Boolean(u & 1 != 0),
            Kind::F32s(n, lo, hi) => Value::Array(vec![Value::Float(((lo + hi) / 2.0) as f64); n]),
            Kind::Section => Value::Table(toml::Table::new()),
        },
        1 => Value::Float(f64::from_le_bytes(b)),
        2 => Value::Integer(u as i64),
        3 => Value::String(String::from_utf8_lossy(&b[..(b[7] % 8) as usize]).into_owned()),
        4 => Value::Boolean(u & 1 != 0),
        5 => Value::Array(vec![
            Value::Float(
                f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64
            );
            b[4] as usize % 8
        ]),
        6 => Value::Table(toml::Table::new()),
        _ => Value::Float([f64::NAN, f64::INFINITY, f64::NEG_INFINITY][u as usize % 3]),
    }
}

/// Entries from bytes, 10 per entry: key (past the known keys: an unknown key in some table),
/// value class, 8 value bytes.
pub fn entries_from_bytes(data: &[u8]) -> Vec<Entry> {
    data.chunks(10)
        .take(16)
        .map(|c| {
            let mut b = [0u8; 10];
            b[..c.len()].copy_from_slice(c);
            let payload = [b[2], b[3], b[4], b[5], b[6], b[7], b[8], b[9]];
            match KEYS.get(b[0] as usize) {
                Some(k) => Entry {
                    table: k.table.into(),
                    name: k.name.into(),
                    value: value_from_bytes(k.kind, b[1], payload),
                },
                None => Entry {
                    table: ["", "stand", "gait", "planner", "realtime"][b[0] as usize % 5].into(),
                    name: format!("x_{}", b[1] % 4),
                    value: value_from_bytes(Kind::Text, b[1] >> 4, payload),
                },
            }
        })
        .collect()
}

/// The `daemon_config` fuzz target: an even first byte makes the rest config text, an odd one
/// builds a document of real keys from it.
pub fn check_config_bytes(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    if mode & 1 == 0 {
        let _ = check_config_text(&String::from_utf8_lossy(rest));
    } else {
        let _ = check_entries(&entries_from_bytes(rest));
    }
}
