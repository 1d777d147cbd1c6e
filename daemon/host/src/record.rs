//! Recording a run's tick inputs and commands, and reading them back for an offline replay
//! through [`Controller::step`](crate::Controller::step).
//!
//! File: `GAITDREC`, format version, schema version and layout hash (a recording is refused
//! under another schema), then one fixed-size record per tick: flags, counters, times, then the
//! state, operator command, truth and the sealed command as their wire bytes.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use gaitd_schema::{LowCmd, LowState, Message, OperatorCmd, SimTruth, SCHEMA_LAYOUT_HASH, SCHEMA_VERSION};

use crate::Inputs;

const MAGIC: &[u8; 8] = b"GAITDREC";
const FORMAT: u32 = 1;
const HEADER_LEN: usize = 8 + 4 + 4 + 8;
const FIXED_LEN: usize = 8 + 8 + 8 * 4;
const RECORD_LEN: usize = FIXED_LEN
    + size_of::<LowState>()
    + size_of::<OperatorCmd>()
    + size_of::<SimTruth>()
    + size_of::<LowCmd>();

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("recording {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("recording {path}: {why}")]
    Format { path: PathBuf, why: String },
}

/// The wire bytes of a message.
fn bytes<M: Message>(m: &M) -> &[u8] {
    // SAFETY: every message is `#[repr(C)]`, `Copy` and dense (the schema's layout tests prove
    // no implicit padding), so all `size_of::<M>()` bytes are initialised.
    unsafe { std::slice::from_raw_parts((m as *const M).cast::<u8>(), size_of::<M>()) }
}

/// A message from its wire bytes (`b.len() == size_of::<M>()`).
fn from_bytes<M: Message>(b: &[u8]) -> M {
    assert_eq!(b.len(), size_of::<M>());
    // SAFETY: the length is checked; messages hold only integers and floats (arrays of them),
    // for which every bit pattern is a value; read_unaligned needs no alignment.
    unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<M>()) }
}

/// One tick: what the controller saw and the command that went out.
#[derive(Debug, Clone, Copy)]
pub struct Record {
    pub has_state: bool,
    pub fresh: bool,
    pub new_session: bool,
    pub has_operator: bool,
    pub has_truth: bool,
    pub stale_ticks: u32,
    pub state_age_ns: u64,
    pub woke_ns: u64,
    pub deadline_ns: u64,
    pub period_ns: u64,
    pub state: LowState,
    pub operator: OperatorCmd,
    pub truth: SimTruth,
    /// As sent: sealed and stamped.
    pub cmd: LowCmd,
}

impl Record {
    pub fn of(i: &Inputs, cmd: &LowCmd) -> Record {
        Record {
            has_state: i.state.is_some(),
            fresh: i.fresh,
            new_session: i.new_session,
            has_operator: i.operator.is_some(),
            has_truth: i.truth.is_some(),
            stale_ticks: i.stale_ticks,
            state_age_ns: i.state_age_ns,
            woke_ns: i.woke_ns,
            deadline_ns: i.deadline_ns,
            period_ns: i.period_ns,
            state: i.state.copied().unwrap_or(LowState::empty(0)),
            operator: i.operator.copied().unwrap_or(OperatorCmd::empty(0)),
            truth: i.truth.copied().unwrap_or(SimTruth::empty(0)),
            cmd: *cmd,
        }
    }

    /// The inputs as the controller saw them.
    pub fn inputs(&self) -> Inputs<'_> {
        Inputs {
            state: self.has_state.then_some(&self.state),
            fresh: self.fresh,
            new_session: self.new_session,
            stale_ticks: self.stale_ticks,
            state_age_ns: self.state_age_ns,
            operator: self.has_operator.then_some(&self.operator),
            truth: self.has_truth.then_some(&self.truth),
            woke_ns: self.woke_ns,
            deadline_ns: self.deadline_ns,
            period_ns: self.period_ns,
        }
    }

    fn write(&self, out: &mut impl Write) -> std::io::Result<()> {
        let flags = [
            self.has_state as u8,
            self.fresh as u8,
            self.new_session as u8,
            self.has_operator as u8,
            self.has_truth as u8,
            0,
            0,
            0,
        ];
        out.write_all(&flags)?;
        out.write_all(&(self.stale_ticks as u64).to_le_bytes())?;
        for v in [self.state_age_ns, self.woke_ns, self.deadline_ns, self.period_ns] {
            out.write_all(&v.to_le_bytes())?;
        }
        out.write_all(bytes(&self.state))?;
        out.write_all(bytes(&self.operator))?;
        out.write_all(bytes(&self.truth))?;
        out.write_all(bytes(&self.cmd))
    }

    fn parse(b: &[u8]) -> Record {
        let u64_at = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().unwrap_or([0; 8]));
        let mut o = FIXED_LEN;
        let mut take = |n: usize| {
            let s = &b[o..o + n];
            o += n;
            s
        };
        let state = from_bytes(take(size_of::<LowState>()));
        let operator = from_bytes(take(size_of::<OperatorCmd>()));
        let truth = from_bytes(take(size_of::<SimTruth>()));
        let cmd = from_bytes(take(size_of::<LowCmd>()));
        Record {
            has_state: b[0] != 0,
            fresh: b[1] != 0,
            new_session: b[2] != 0,
            has_operator: b[3] != 0,
            has_truth: b[4] != 0,
            stale_ticks: u64_at(8).min(u32::MAX as u64) as u32,
            state_age_ns: u64_at(16),
            woke_ns: u64_at(24),
            deadline_ns: u64_at(32),
            period_ns: u64_at(40),
            state,
            operator,
            truth,
            cmd,
        }
    }
}

/// Writes records as the host ticks (lockstep only: a write may wait on the disk).
pub struct Recorder {
    path: PathBuf,
    out: BufWriter<File>,
}

impl Recorder {
    pub fn create(path: &Path) -> Result<Recorder, RecordError> {
        let io = |source| RecordError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut out = BufWriter::with_capacity(1 << 20, File::create(path).map_err(io)?);
        let mut head = Vec::with_capacity(HEADER_LEN);
        head.extend_from_slice(MAGIC);
        head.extend_from_slice(&FORMAT.to_le_bytes());
        head.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
        head.extend_from_slice(&SCHEMA_LAYOUT_HASH.to_le_bytes());
        out.write_all(&head).map_err(io)?;
        Ok(Recorder {
            path: path.to_path_buf(),
            out,
        })
    }

    pub fn push(&mut self, r: &Record) -> Result<(), RecordError> {
        r.write(&mut self.out).map_err(|source| RecordError::Io {
            path: self.path.clone(),
            source,
        })
    }

    pub fn finish(mut self) -> Result<(), RecordError> {
        let io = |source| RecordError::Io {
            path: self.path.clone(),
            source,
        };
        self.out.flush().map_err(io)?;
        self.out.get_ref().sync_all().map_err(io)
    }
}

/// Every record of a recording, refusing another format or schema and a cut-off file.
pub fn read(path: &Path) -> Result<Vec<Record>, RecordError> {
    let bad = |why: String| RecordError::Format {
        path: path.to_path_buf(),
        why,
    };
    let b = std::fs::read(path).map_err(|source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if b.len() < HEADER_LEN || &b[..8] != MAGIC {
        return Err(bad("not a gaitd recording (no GAITDREC header)".into()));
    }
    let u32_at = |o: usize| u32::from_le_bytes(b[o..o + 4].try_into().unwrap_or([0; 4]));
    let (format, version) = (u32_at(8), u32_at(12));
    let hash = u64::from_le_bytes(b[16..24].try_into().unwrap_or([0; 8]));
    if format != FORMAT {
        return Err(bad(format!("format {format}, this build reads {FORMAT}")));
    }
    if version != SCHEMA_VERSION || hash != SCHEMA_LAYOUT_HASH {
        return Err(bad(format!(
            "schema {version} / layout {hash:#018x}, this build has {SCHEMA_VERSION} / {SCHEMA_LAYOUT_HASH:#018x}"
        )));
    }
    let body = &b[HEADER_LEN..];
    if body.len() % RECORD_LEN != 0 {
        return Err(bad(format!(
            "{} bytes of records is not a whole number of {RECORD_LEN}-byte ticks (cut off?)",
            body.len()
        )));
    }
    Ok(body.chunks_exact(RECORD_LEN).map(Record::parse).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(k: u64) -> Record {
        let mut state = LowState::empty(5);
        state.header.seq = k;
        state.q[3] = k as f32 * 0.5;
        let mut cmd = LowCmd::empty(9);
        cmd.q_des[2] = -(k as f32);
        cmd.state_seq = k;
        let operator = OperatorCmd::empty(3);
        let inputs = Inputs {
            state: Some(&state),
            fresh: k.is_multiple_of(2),
            new_session: k == 0,
            stale_ticks: k as u32,
            state_age_ns: 7,
            operator: (k > 1).then_some(&operator),
            truth: None,
            woke_ns: 100 + k,
            deadline_ns: 0,
            period_ns: 0,
        };
        Record::of(&inputs, &cmd)
    }

    /// What a replayed tick's inputs must keep, besides the messages.
    fn flags(i: &Inputs) -> (bool, bool, u32, bool, bool, u64) {
        (
            i.fresh,
            i.new_session,
            i.stale_ticks,
            i.operator.is_some(),
            i.truth.is_some(),
            i.woke_ns,
        )
    }

    #[test]
    fn records_read_back_as_written_and_bad_files_are_refused() {
        let dir = std::env::temp_dir().join(format!("gaitd-record-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.rec");
        let mut w = Recorder::create(&path).unwrap();
        for k in 0..5 {
            w.push(&record(k)).unwrap();
        }
        w.finish().unwrap();
        let back = read(&path).unwrap();
        assert_eq!(back.len(), 5);
        for (k, r) in back.iter().enumerate() {
            let want = record(k as u64);
            assert_eq!(bytes(&r.cmd), bytes(&want.cmd));
            assert_eq!(bytes(&r.state), bytes(&want.state));
            assert_eq!(flags(&r.inputs()), flags(&want.inputs()));
        }
        // Cut off in the middle of a tick.
        let full = std::fs::read(&path).unwrap();
        std::fs::write(&path, &full[..full.len() - 10]).unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(e.contains("cut off"), "{e}");
        // Another schema.
        let mut other = full.clone();
        other[16] ^= 1;
        std::fs::write(&path, &other).unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(e.contains("layout"), "{e}");
        std::fs::write(&path, b"hello").unwrap();
        assert!(read(&path).unwrap_err().to_string().contains("GAITDREC"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
