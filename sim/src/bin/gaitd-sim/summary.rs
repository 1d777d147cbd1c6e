//! What the simulator prints when it stops: timing, command statistics and how the robot did.

use std::fmt::Write as _;

use gaitd_schema::{RejectCounts, SimTruth, NUM_REJECT_REASONS};

/// Window over which the trunk height is summarised, s.
pub const HEIGHT_WINDOW_S: f64 = 5.0;

pub struct Summary {
    lockstep: bool,
    mass_kg: f64,
    pub sim_s: f64,
    pub wall_s: f64,
    pub energy_j: f64,
    pub commands: u64,
    pub rejects: [u64; NUM_REJECT_REASONS],
    pub late_commands: u64,
    pub missing_command_ticks: u64,
    pub damping_timeouts: u64,
    pub overruns: u64,
    /// What the stepping thread's real-time set-up got (real time only).
    pub realtime: String,
    fallen: bool,
    /// Ring of the last HEIGHT_WINDOW_S of trunk heights, preallocated.
    heights: Vec<f64>,
    next: usize,
    filled: usize,
    control_dt: f64,
}

impl Summary {
    pub fn new(lockstep: bool, mass_kg: f64, control_dt: f64) -> Self {
        let n = (HEIGHT_WINDOW_S / control_dt).round().max(1.0) as usize;
        Summary {
            lockstep,
            mass_kg,
            sim_s: 0.0,
            wall_s: 0.0,
            energy_j: 0.0,
            commands: 0,
            rejects: [0; NUM_REJECT_REASONS],
            late_commands: 0,
            missing_command_ticks: 0,
            damping_timeouts: 0,
            overruns: 0,
            realtime: String::new(),
            fallen: false,
            heights: vec![0.0; n],
            next: 0,
            filled: 0,
            control_dt,
        }
    }

    pub fn record_tick(&mut self, t: &SimTruth) {
        self.heights[self.next] = t.base_pos[2];
        self.next = (self.next + 1) % self.heights.len();
        self.filled = (self.filled + 1).min(self.heights.len());
        self.fallen |= t.fallen != 0;
    }

    pub fn render(&self, ticks: u64) -> String {
        let mut s = String::new();
        let mode = if self.lockstep { "lockstep" } else { "real time" };
        let speed = if self.wall_s > 0.0 {
            self.sim_s / self.wall_s
        } else {
            0.0
        };
        let _ = writeln!(s, "gaitd-sim summary ({mode})");
        let _ = writeln!(
            s,
            "  sim time {:.3} s  ticks {ticks}  wall {:.3} s  ({speed:.2}x real time)",
            self.sim_s, self.wall_s
        );
        let _ = writeln!(
            s,
            "  commands {}  rejected: {}",
            self.commands,
            RejectCounts(&self.rejects)
        );
        if !self.lockstep {
            let _ = writeln!(
                s,
                "  late commands {}  ticks without a command {}  damping timeouts {}  physics overruns {}",
                self.late_commands, self.missing_command_ticks, self.damping_timeouts, self.overruns
            );
            let _ = writeln!(s, "  real-time set-up: {}", self.realtime);
        }
        if self.filled > 0 {
            let w = &self.heights[..self.filled];
            let mean = w.iter().sum::<f64>() / w.len() as f64;
            let min = w.iter().cloned().fold(f64::INFINITY, f64::min);
            let max = w.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let _ = writeln!(
                s,
                "  trunk height over the last {:.2} s: mean {mean:.4} m  min {min:.4} m  max {max:.4} m",
                w.len() as f64 * self.control_dt
            );
        }
        let power = if self.sim_s > 0.0 {
            self.energy_j / self.sim_s
        } else {
            0.0
        };
        let _ = writeln!(
            s,
            "  fallen {}  energy {:.1} J  mean power {:.2} W  mass {:.2} kg",
            if self.fallen { "YES" } else { "no" },
            self.energy_j,
            power,
            self.mass_kg
        );
        s
    }
}
