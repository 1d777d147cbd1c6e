//! Episode log: one CSV row per control tick (see `README.md` for the columns). Headers'
//! wall-clock stamps, sessions and sequence numbers (also the LowCmd's `state_seq`: in lockstep
//! a state may be re-sent to a late controller) are left out so that identical simulations
//! give byte-identical files. Written to `<path>.partial`, renamed to `<path>` on `finish`.

use std::ffi::OsString;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use gaitd_schema::{LowCmd, LowState, SimTruth, NUM_JOINTS, NUM_LEGS};

use crate::model::FOOT_NAMES;

const JOINT_SUFFIXES: [&str; NUM_JOINTS] = [
    "FR_hip", "FR_thigh", "FR_calf", "FL_hip", "FL_thigh", "FL_calf", "RR_hip", "RR_thigh", "RR_calf",
    "RL_hip", "RL_thigh", "RL_calf",
];
const XYZ: [&str; 3] = ["x", "y", "z"];
const WXYZ: [&str; 4] = ["w", "x", "y", "z"];

/// The header row's column names, in order.
pub fn column_names() -> Vec<String> {
    let mut c: Vec<String> = vec!["tick".into(), "sim_time_s".into(), "state_tick_time_s".into()];
    let group = |c: &mut Vec<String>, prefix: &str, suffixes: &[&str]| {
        c.extend(suffixes.iter().map(|s| format!("{prefix}_{s}")));
    };
    for name in ["q", "dq", "ddq", "tau_est", "temperature_c"] {
        group(&mut c, &format!("state_{name}"), &JOINT_SUFFIXES);
    }
    group(&mut c, "state_imu_quat", &WXYZ);
    group(&mut c, "state_imu_gyro", &XYZ);
    group(&mut c, "state_imu_accel", &XYZ);
    group(&mut c, "state_foot_force", &FOOT_NAMES);
    for name in ["mode", "q_des", "dq_des", "kp", "kd", "tau_ff"] {
        group(&mut c, &format!("cmd_{name}"), &JOINT_SUFFIXES);
    }
    group(&mut c, "truth_base_pos", &XYZ);
    group(&mut c, "truth_base_quat", &WXYZ);
    group(&mut c, "truth_base_lin_vel_world", &XYZ);
    group(&mut c, "truth_base_lin_vel_body", &XYZ);
    group(&mut c, "truth_base_ang_vel_body", &XYZ);
    c.push("truth_energy_j".into());
    c.push("truth_power_w".into());
    group(&mut c, "truth_contact", &FOOT_NAMES);
    c.push("truth_fallen".into());
    c
}

pub struct EpisodeLog {
    w: BufWriter<File>,
    partial: PathBuf,
    path: PathBuf,
    rows: u64,
}

fn partial_path(path: &Path) -> PathBuf {
    let mut s = OsString::from(path.as_os_str());
    s.push(".partial");
    PathBuf::from(s)
}

impl EpisodeLog {
    /// Creates `<path>.partial` and writes the header row.
    pub fn create(path: impl AsRef<Path>) -> io::Result<Self> {
        let path = path.as_ref().to_path_buf();
        let partial = partial_path(&path);
        let mut w = BufWriter::with_capacity(1 << 16, File::create(&partial)?);
        writeln!(w, "{}", column_names().join(","))?;
        Ok(EpisodeLog {
            w,
            partial,
            path,
            rows: 0,
        })
    }

    /// Appends one control tick. Sim time comes from `truth.sim_time_s`.
    pub fn record(&mut self, tick: u64, state: &LowState, cmd: &LowCmd, truth: &SimTruth) -> io::Result<()> {
        let w = &mut self.w;
        write!(w, "{tick},{},{}", truth.sim_time_s, state.tick_time_s)?;
        for a in [
            &state.q,
            &state.dq,
            &state.ddq,
            &state.tau_est,
            &state.temperature_c,
        ] {
            f32s(w, a)?;
        }
        f32s(w, &state.imu_quat)?;
        f32s(w, &state.imu_gyro)?;
        f32s(w, &state.imu_accel)?;
        f32s(w, &state.foot_force)?;
        for m in &cmd.mode {
            write!(w, ",{m}")?;
        }
        for a in [&cmd.q_des, &cmd.dq_des, &cmd.kp, &cmd.kd, &cmd.tau_ff] {
            f32s(w, a)?;
        }
        f64s(w, &truth.base_pos)?;
        f64s(w, &truth.base_quat)?;
        f64s(w, &truth.base_lin_vel_world)?;
        f64s(w, &truth.base_lin_vel_body)?;
        f64s(w, &truth.base_ang_vel_body)?;
        write!(w, ",{},{}", truth.energy_j, truth.power_w)?;
        for c in &truth.contact[..NUM_LEGS] {
            write!(w, ",{c}")?;
        }
        writeln!(w, ",{}", truth.fallen)?;
        self.rows += 1;
        Ok(())
    }

    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Where the file lives until `finish`.
    pub fn partial_path(&self) -> &Path {
        &self.partial
    }

    /// Flushes, syncs and renames `<path>.partial` to `<path>`; returns the final path.
    pub fn finish(self) -> io::Result<PathBuf> {
        let file = self.w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&self.partial, &self.path)?;
        Ok(self.path)
    }
}

// Rust's `Display` for floats is the shortest text that parses back to the same value.
fn f32s(w: &mut impl Write, a: &[f32]) -> io::Result<()> {
    for x in a {
        write!(w, ",{x}")?;
    }
    Ok(())
}

fn f64s(w: &mut impl Write, a: &[f64]) -> io::Result<()> {
    for x in a {
        write!(w, ",{x}")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaitd_schema::Message;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("gaitd-sim-log-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("episode.csv")
    }

    #[test]
    fn rows_match_the_header_and_round_trip() {
        let path = tmp("rows");
        let mut log = EpisodeLog::create(&path).unwrap();
        let mut s = LowState::empty(99);
        s.header.stamp_ns = 123_456_789;
        s.q[3] = 0.1;
        s.imu_accel[2] = 9.81;
        let mut c = LowCmd::empty(5);
        c.kp[0] = 20.0;
        let mut t = SimTruth::empty(7);
        t.sim_time_s = 0.1 + 0.2;
        t.energy_j = 1.0 / 3.0;
        t.contact = [1, 0, 1, 0];
        log.record(0, &s, &c, &t).unwrap();
        log.record(1, &s, &c, &t).unwrap();
        assert!(!path.exists() && log.partial_path().exists());
        let final_path = log.finish().unwrap();
        assert_eq!(final_path, path);
        assert!(!partial_path(&path).exists());

        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        let header: Vec<&str> = lines[0].split(',').collect();
        assert_eq!(header, column_names());
        let row: Vec<&str> = lines[1].split(',').collect();
        assert_eq!(row.len(), header.len());
        let col = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
        assert_eq!(col("sim_time_s").parse::<f64>().unwrap(), 0.1 + 0.2);
        assert_eq!(col("truth_energy_j").parse::<f64>().unwrap(), 1.0 / 3.0);
        assert_eq!(col("state_q_FL_hip").parse::<f32>().unwrap(), 0.1f32);
        assert_eq!(col("state_imu_accel_z"), "9.81");
        assert_eq!(col("cmd_kp_FR_hip"), "20");
        assert_eq!(col("truth_contact_RR"), "1");
        // No header values (stamps, sessions) anywhere.
        assert!(!text.contains("123456789") && !header.iter().any(|h| h.contains("stamp")));
        std::fs::remove_dir_all(path.parent().unwrap()).ok();
    }

    #[test]
    fn an_unfinished_log_never_appears_under_the_final_name() {
        let path = tmp("crash");
        let mut log = EpisodeLog::create(&path).unwrap();
        log.record(0, &LowState::empty(0), &LowCmd::empty(0), &SimTruth::empty(0))
            .unwrap();
        drop(log);
        assert!(!path.exists());
        assert!(partial_path(&path).exists());
        std::fs::remove_dir_all(path.parent().unwrap()).ok();
    }
}
