//! The simulator process follows one controller at a time: while the controller is live, the
//! commands of a second controller (another session on the prefix) are rejected as
//! `foreign_session`; once the first goes quiet, the second takes over (a restarted daemon is
//! followed), and the first, back again, is then the foreign one.
//!
//! Two controllers in this process drive a real `gaitd-sim`: A commands damping with kd 1, B
//! with kd 3, so the episode log's `cmd_kd_*` columns show whose command the robot ran. Each
//! round A publishes before B, so only A's silence can hand the robot over, and a stall of this
//! test (which silences both) cannot.

mod common;

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::temp_dir;
use gaitd_ipc::{Ipc, Listener, Notifier, Publisher, Subscriber, Wake};
use gaitd_schema::{motor_mode, LowCmd, LowState, Message, NUM_JOINTS};
use gaitd_sim::STANDING_POSE;

const KD_A: f32 = 1.0;
const KD_B: f32 = 3.0;

fn prefix(test: &str) -> String {
    format!("gaitd-sim-test-{}-{test}", std::process::id())
}

fn spawn_sim(prefix: &str, log: &Path, extra: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_gaitd-sim"))
        .args(["--prefix", prefix, "--no-operator", "--log"])
        .arg(log)
        .args(extra)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("gaitd-sim starts")
}

/// A valid damping command with gain `kd` answering state `state_seq`.
fn command(kd: f32, state_seq: u64) -> LowCmd {
    let mut c = LowCmd::empty(0);
    c.state_seq = state_seq;
    c.mode = [motor_mode::DAMPING; NUM_JOINTS];
    c.q_des = std::array::from_fn(|j| STANDING_POSE[j % 3] as f32);
    c.kd = [kd; NUM_JOINTS];
    c
}

/// Two controllers (sessions A and B) on one node, and the state they answer.
struct Controllers {
    states: Subscriber<LowState>,
    state_ready: Listener,
    a: Publisher<LowCmd>,
    b: Publisher<LowCmd>,
    cmd_ready: Notifier,
    _ipc: Ipc,
}

impl Controllers {
    fn new(prefix: &str) -> Self {
        let ipc = Ipc::new(prefix, "controllers").unwrap();
        Controllers {
            states: ipc.subscriber().unwrap(),
            state_ready: ipc.listener(Wake::State).unwrap(),
            a: ipc.publisher(0xa).unwrap(),
            b: ipc.publisher(0xb).unwrap(),
            cmd_ready: ipc.notifier(Wake::Cmd).unwrap(),
            _ipc: ipc,
        }
    }

    /// The newest state's seq, if one arrived within a few milliseconds.
    fn next_state(&self) -> Option<u64> {
        let _ = self.state_ready.wait(Duration::from_millis(5));
        let mut newest = None;
        while let Some(s) = self.states.try_recv().unwrap() {
            newest = Some(s.header.seq);
        }
        newest
    }

    /// A (if `a`) then B answer `state_seq`.
    fn answer(&mut self, state_seq: u64, a: bool) {
        if a {
            self.a.publish(&mut command(KD_A, state_seq)).unwrap();
        }
        self.b.publish(&mut command(KD_B, state_seq)).unwrap();
        self.cmd_ready.notify().unwrap();
    }
}

/// Waits for the simulator's exit (it ends on its own after the scenario's duration).
fn finish(mut sim: Child, deadline: Instant) -> Output {
    loop {
        if sim.try_wait().unwrap().is_some() {
            return sim.wait_with_output().unwrap();
        }
        if Instant::now() > deadline {
            let _ = sim.kill();
            let out = sim.wait_with_output().unwrap();
            panic!(
                "gaitd-sim did not finish in time:\n{}\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Answers every state the simulator sends until it exits (at most 60 s): `a_answers(seq)`
/// says whether A answers too (None: nobody answers). Returns the simulator's stdout and
/// stderr once it has exited successfully.
fn drive(
    c: &mut Controllers,
    sim: Child,
    mut a_answers: impl FnMut(u64) -> Option<bool>,
) -> (String, String) {
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut sim = Some(sim);
    while let Some(child) = sim.as_mut() {
        if child.try_wait().unwrap().is_some() || Instant::now() > deadline {
            break;
        }
        if let Some(seq) = c.next_state() {
            if let Some(a) = a_answers(seq) {
                c.answer(seq, a);
            }
        }
    }
    let out = finish(sim.take().unwrap(), deadline);
    let summary = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{summary}\n{stderr}");
    (summary, stderr)
}

/// The kd of every log row's command (0 before any command arrived).
fn commanded_kd(log: &Path) -> Vec<f32> {
    let text = std::fs::read_to_string(log).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header.iter().position(|c| *c == "cmd_kd_FR_hip").unwrap();
    lines
        .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
        .collect()
}

/// The rows run A's command, then B's, never A's again; both appear. Returns (A rows, B rows).
fn a_then_b(kd: &[f32]) -> (usize, usize) {
    let first_b = kd.iter().position(|&k| k == KD_B).expect("B never took over");
    assert!(
        kd[first_b..].iter().all(|&k| k == KD_B),
        "A's command ran again after B took over: {kd:?}"
    );
    assert!(
        kd[..first_b].iter().all(|&k| k == KD_A || k == 0.0),
        "B's command ran while A was live: {kd:?}"
    );
    let a = kd[..first_b].iter().filter(|&&k| k == KD_A).count();
    (a, kd.len() - first_b)
}

/// The count after "foreign_session " in the summary's rejected list.
fn foreign_rejects(summary: &str) -> u64 {
    let line = summary
        .lines()
        .find(|l| l.contains("rejected:"))
        .unwrap_or_else(|| panic!("no rejected line in\n{summary}"));
    line.split("foreign_session ")
        .nth(1)
        .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0)
}

#[test]
fn lockstep_follows_one_controller_and_a_restart() {
    let dir = temp_dir("one-controller-lockstep");
    let log = dir.join("log.csv");
    let p = prefix("lockstep");
    let mut c = Controllers::new(&p);
    // 0.3 s at 330 Hz: 99 ticks.
    let sim = spawn_sim(
        &p,
        &log,
        &["--lockstep", "--duration", "0.3", "--lockstep-timeout-s", "20"],
    );
    let (mut rounds, mut last) = (0u64, None);
    let (summary, stderr) = drive(&mut c, sim, |seq| {
        if last == Some(seq) {
            return None;
        }
        last = Some(seq);
        rounds += 1;
        // Rounds 1–30 both answer (A first). Then A is gone: B's answer to state 31 is refused
        // while A counts as live, and accepted for the same state re-sent 200 ms later (round
        // 32), when B takes over. From round 56 A is back, and refused.
        Some(rounds <= 30 || rounds >= 56)
    });
    let kd = commanded_kd(&log);
    assert!(kd.len() >= 90, "{} rows\n{summary}", kd.len());
    let (a_rows, b_rows) = a_then_b(&kd);
    // A stall of this test past the 200 ms re-send would add a round: leave some slack.
    assert!(a_rows >= 25, "A ran {a_rows} ticks: {kd:?}");
    assert!(b_rows >= 40, "B ran {b_rows} ticks: {kd:?}");
    // B's 30 answers while A was live and its answer to state 31, then A's 40-odd after.
    let foreign = foreign_rejects(&summary);
    assert!(foreign >= 50, "foreign_session {foreign}:\n{summary}");
    assert!(stderr.contains("took over"), "{stderr}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn real_time_follows_one_controller_and_a_restart() {
    let dir = temp_dir("one-controller-realtime");
    let log = dir.join("log.csv");
    let p = prefix("realtime");
    let mut c = Controllers::new(&p);
    let sim = spawn_sim(&p, &log, &["--duration", "3"]);
    let mut start = None;
    let (summary, stderr) = drive(&mut c, sim, |_| {
        let t = start.get_or_insert_with(Instant::now).elapsed().as_secs_f64();
        // 0–1 s both (A first); 1–2 s A is silent, far beyond the 100 ms command timeout, so
        // B takes over; from 2 s A is back and is the foreign one.
        Some(!(1.0..2.0).contains(&t))
    });
    let kd = commanded_kd(&log);
    let (a_rows, b_rows) = a_then_b(&kd);
    assert!(a_rows > 0 && b_rows > 0, "{kd:?}");
    assert!(foreign_rejects(&summary) > 0, "{summary}");
    assert!(stderr.contains("took over"), "{stderr}");
    std::fs::remove_dir_all(dir).ok();
}
