//! 1 `schema_handshake`: every service of the prefix carries this build's schema version and
//! layout hash as attributes and has the daemon and the simulator attached (each opened it
//! with a verifier of those attributes); every received header carries them; and a daemon
//! started against a service of another schema is refused with exit 3.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{anyhow, Result};
use gaitd_ipc::iceoryx2::node::NodeView;
use gaitd_ipc::iceoryx2::prelude::*;
use gaitd_ipc::iceoryx2::service::attribute::AttributeSpecifier;
use gaitd_schema::{LowState, SCHEMA_LAYOUT_HASH, SCHEMA_VERSION};

use crate::cli::Check;
use crate::procs::{describe, tail};
use crate::report::CheckResult;
use crate::suite::Suite;

const ATTR_VERSION: &str = "gaitd.schema_version";
const ATTR_LAYOUT: &str = "gaitd.layout_hash";

/// Services of a prefix and the iceoryx2 nodes that must be attached to each (the daemon's
/// telemetry comes from its publisher thread's own node).
const SERVICES: [(&str, &[&str]); 7] = [
    ("low_state", &["gaitd", "gaitd-sim"]),
    ("low_cmd", &["gaitd", "gaitd-sim"]),
    ("operator", &["gaitd"]),
    ("truth", &["gaitd-sim"]),
    ("telemetry", &["gaitd-telemetry"]),
    ("low_state.ready", &["gaitd", "gaitd-sim"]),
    ("low_cmd.ready", &["gaitd", "gaitd-sim"]),
];

struct ServiceFacts {
    version: Option<String>,
    layout: Option<String>,
    nodes: Vec<String>,
}

fn list_services(prefix: &str) -> Result<BTreeMap<String, ServiceFacts>> {
    let mut out = BTreeMap::new();
    let want = format!("{prefix}/");
    ipc::Service::list(Config::global_config(), |d| {
        let name = d.static_details.name().as_str().to_string();
        if let Some(leaf) = name.strip_prefix(&want) {
            let attrs = d.static_details.attributes();
            let get = |k: &str| attrs.iter().find(|a| a.key() == k).map(|a| a.value().to_string());
            let nodes = d
                .dynamic_details
                .map(|dd| {
                    dd.nodes
                        .iter()
                        .filter_map(|n| match n {
                            NodeState::Alive(v) => {
                                v.details().as_ref().map(|x| x.name().as_str().to_string())
                            }
                            _ => None,
                        })
                        .collect()
                })
                .unwrap_or_default();
            out.insert(
                leaf.to_string(),
                ServiceFacts {
                    version: get(ATTR_VERSION),
                    layout: get(ATTR_LAYOUT),
                    nodes,
                },
            );
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("listing the iceoryx2 services: {e:?}"))?;
    Ok(out)
}

fn dbg_err<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> anyhow::Error {
    move |e| anyhow!("{what}: {e:?}")
}

/// A low_state service on `prefix` as a build of schema 0 would have made it.
fn foreign_service(
    node: &Node<ipc::Service>,
    prefix: &str,
) -> Result<
    gaitd_ipc::iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, LowState, ()>,
> {
    let name = ServiceName::new(&format!("{prefix}/low_state")).map_err(dbg_err("service name"))?;
    let key_v = ATTR_VERSION.try_into().map_err(dbg_err("attribute key"))?;
    let key_l = ATTR_LAYOUT.try_into().map_err(dbg_err("attribute key"))?;
    let val_v = "0".try_into().map_err(dbg_err("attribute value"))?;
    let val_l = "00000000deadbeef"
        .try_into()
        .map_err(dbg_err("attribute value"))?;
    let spec = AttributeSpecifier::new()
        .define(&key_v, &val_v)
        .and_then(|s| s.define(&key_l, &val_l))
        .map_err(dbg_err("attributes"))?;
    node.service_builder(&name)
        .publish_subscribe::<LowState>()
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .enable_safe_overflow(true)
        .create_with_attributes(&spec)
        .map_err(dbg_err("creating the foreign-schema service"))
}

/// The headers received so far, and how many failed validation.
struct Headers {
    tele: usize,
    tele_bad: u64,
    cmds: usize,
    cmds_bad: usize,
    states: u64,
    states_bad: u64,
}

impl Headers {
    fn bad(&self) -> u64 {
        self.tele_bad + self.cmds_bad as u64 + self.states_bad
    }
}

pub fn run(s: &mut Suite) -> Result<CheckResult> {
    let mut r = CheckResult::new(Check::SchemaHandshake);
    if let Err(e) = s.ensure_ready() {
        return super::not_ready(Check::SchemaHandshake, e);
    }
    let mut fails = Vec::new();
    let version = SCHEMA_VERSION.to_string();
    let layout = format!("{SCHEMA_LAYOUT_HASH:016x}");

    let matching = check_services(s, &version, &layout, &mut r, &mut fails)?;
    let h = check_headers(s, &mut fails);
    let status = foreign_schema_daemon(s, &mut r, &mut fails)?;
    let code = status.and_then(|s| s.code());

    r.measure("services matching and attached", matching as f64, "of 7");
    r.measure("telemetry headers checked", h.tele as f64, "");
    r.measure("command headers checked", h.cmds as f64, "");
    r.measure("state headers checked", h.states as f64, "");
    r.measure("headers failing validation", h.bad() as f64, "");
    r.measure(
        "foreign-schema daemon exit code",
        code.map_or(-1.0, |c| c as f64),
        "",
    );
    r.measured = format!(
        "{matching}/7 services v{version} {layout}; {} bad headers of {}; foreign schema → {}",
        h.bad(),
        h.tele + h.cmds + h.states as usize,
        describe(status)
    );
    r.threshold = "7/7 services; 0 bad headers; foreign schema → exit 3".into();
    r.decide(
        &fails,
        "services carry this build's schema and both peers attached; a foreign schema is refused at start-up",
    );
    Ok(r)
}

/// Services, attributes, attached processes. Returns how many services match and have their
/// peers attached.
fn check_services(
    s: &Suite,
    version: &str,
    layout: &str,
    r: &mut CheckResult,
    fails: &mut Vec<String>,
) -> Result<usize> {
    let services = list_services(&s.cfg.prefix)?;
    let mut matching = 0;
    for (leaf, needs) in SERVICES {
        match services.get(leaf) {
            None => fails.push(format!("service {leaf} does not exist")),
            Some(f) => {
                if f.version.as_deref() != Some(version) || f.layout.as_deref() != Some(layout) {
                    fails.push(format!(
                        "service {leaf} has schema version {:?}, layout {:?}",
                        f.version, f.layout
                    ));
                    continue;
                }
                let missing: Vec<&&str> = needs
                    .iter()
                    .filter(|n| !f.nodes.iter().any(|x| x == *n))
                    .collect();
                if missing.is_empty() {
                    matching += 1;
                } else {
                    fails.push(format!(
                        "service {leaf}: {missing:?} not attached (nodes {:?})",
                        f.nodes
                    ));
                }
            }
        }
    }
    r.note(format!(
        "services of the prefix: {}",
        services
            .iter()
            .map(|(k, f)| format!("{k} [{}]", f.nodes.join(", ")))
            .collect::<Vec<_>>()
            .join("; ")
    ));
    Ok(matching)
}

/// Headers received so far (nothing hostile has been sent yet): enough of them, none bad.
fn check_headers(s: &Suite, fails: &mut Vec<String>) -> Headers {
    let h = s.obs.with(|sh| Headers {
        tele: sh.telemetry.len(),
        tele_bad: sh.telemetry_invalid,
        cmds: sh.cmds.len(),
        cmds_bad: sh.cmds.iter().filter(|c| !c.valid).count(),
        states: sh.states.sessions.iter().map(|x| x.count).sum::<u64>(),
        states_bad: sh.states.invalid,
    });
    if h.tele == 0 || h.cmds == 0 || h.states == 0 {
        fails.push(format!(
            "too little traffic to judge headers ({} telemetry, {} commands, {} states)",
            h.tele, h.cmds, h.states
        ));
    }
    if h.bad() > 0 {
        fails.push(format!(
            "messages failing validation: {} telemetry, {} commands, {} states",
            h.tele_bad, h.cmds_bad, h.states_bad
        ));
    }
    h
}

/// A daemon against a service of another schema: it must exit 3 saying so. Returns its exit
/// status.
fn foreign_schema_daemon(
    s: &Suite,
    r: &mut CheckResult,
    fails: &mut Vec<String>,
) -> Result<Option<std::process::ExitStatus>> {
    let foreign_prefix = format!("{}-foreign-schema", s.cfg.prefix);
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow!("creating a node: {e:?}"))?;
    let service = foreign_service(&node, &foreign_prefix)?;
    let mut d = s.spawn_extra_daemon("gaitd-foreign-schema", &foreign_prefix)?;
    let status = d.wait_timeout(Duration::from_secs(30)).or_else(|| d.kill());
    let took = d.spawned.elapsed().as_secs_f64();
    drop(service);
    let code = status.and_then(|s| s.code());
    let stderr = d.stderr_text();
    if code != Some(3) {
        fails.push(format!(
            "a daemon on a service of schema 0 ended with {}, expected exit 3",
            describe(status)
        ));
    }
    if !stderr.contains("another schema") {
        fails.push(format!(
            "its error does not say 'another schema': {}",
            tail(&stderr, 2)
        ));
    }
    r.note(format!(
        "foreign-schema daemon: {} after {took:.2} s: {}",
        describe(status),
        tail(&stderr, 1)
    ));
    Ok(status)
}
