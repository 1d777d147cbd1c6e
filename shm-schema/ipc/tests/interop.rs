//! gaitd's ports use `RtService`; a process that uses plain `ipc::Service` (as a simulator or
//! tool built on iceoryx2 directly would) must talk to them unchanged. The test runs itself a
//! second time as that peer process.

use std::io::Read;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use gaitd_ipc::iceoryx2::prelude::*;
use gaitd_ipc::{Ipc, Wake};
use gaitd_schema::{LowCmd, LowState, Message};

const PEER_ENV: &str = "GAITD_IPC_INTEROP_PEER";
const TEST: &str = "a_plain_ipc_service_process_talks_to_our_ports";
const PING: u64 = 4242;
const DONE: u64 = 4243;

#[test]
fn a_plain_ipc_service_process_talks_to_our_ports() {
    if let Ok(prefix) = std::env::var(PEER_ENV) {
        return peer(&prefix);
    }
    let prefix = format!("gaitd-test-{}-interop", std::process::id());
    let ipc = Ipc::new(&prefix, "ours").unwrap();
    let state_sub = ipc.subscriber::<LowState>().unwrap();
    let mut cmd_pub = ipc.publisher::<LowCmd>(9).unwrap();
    let notifier = ipc.notifier(Wake::Cmd).unwrap();
    let mut peer = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", TEST, "--test-threads=1"])
        .env(PEER_ENV, &prefix)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    // Ping until the peer answers with a LowState, then tell it to finish.
    let mut cmd = LowCmd::empty(0);
    cmd.state_seq = PING;
    let mut answer = None;
    let start = Instant::now();
    let status = loop {
        cmd_pub.publish(&mut cmd).unwrap();
        notifier.notify().unwrap();
        if let Some(s) = state_sub.try_recv().unwrap() {
            answer = Some(s);
            cmd.state_seq = DONE;
        }
        if let Some(status) = peer.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > Duration::from_secs(30) {
            let _ = peer.kill();
            panic!("the peer did not finish");
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    let mut out = String::new();
    peer.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    peer.stderr.take().unwrap().read_to_string(&mut out).unwrap();
    assert!(status.success(), "peer: {status}\n{out}");
    let answer = answer.expect("the peer's LowState");
    assert_eq!(answer.q[0], 1.5);
    assert_eq!(answer.header.seq, 77, "the peer answers with its own header");
}

/// The peer process: only plain iceoryx2, no gaitd-ipc port.
fn peer(prefix: &str) {
    set_log_level(LogLevel::Error);
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let name = |leaf: &str| ServiceName::new(&format!("{prefix}/{leaf}")).unwrap();
    let cmds = node
        .service_builder(&name("low_cmd"))
        .publish_subscribe::<LowCmd>()
        .open()
        .unwrap();
    let cmd_sub = cmds.subscriber_builder().create().unwrap();
    let listener = node
        .service_builder(&name("low_cmd.ready"))
        .event()
        .open()
        .unwrap()
        .listener_builder()
        .create()
        .unwrap();
    let state_pub = node
        .service_builder(&name("low_state"))
        .publish_subscribe::<LowState>()
        .open()
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(20) {
        let _ = listener.timed_wait(|_| {}, Duration::from_millis(50));
        while let Some(sample) = cmd_sub.receive().unwrap() {
            assert_eq!(sample.header.session, 9);
            match sample.state_seq {
                PING => {
                    let mut s = LowState::empty(0);
                    s.header.seq = 77;
                    s.q[0] = 1.5;
                    state_pub.send_copy(s).unwrap();
                }
                DONE => return,
                other => panic!("unexpected state_seq {other}"),
            }
        }
    }
    panic!("no DONE from the gaitd side");
}
