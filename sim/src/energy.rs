//! Mechanical energy and forward distance, integrated every substep, and the cost of transport
//! over a restartable window.

use gaitd_schema::NUM_JOINTS;

/// Below this mean forward speed (m/s) the cost of transport is undefined.
pub const MIN_COT_SPEED: f64 = 1e-3;

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EnergyMeter {
    energy_j: f64,
    distance_m: f64,
    time_s: f64,
    window_start: (f64, f64, f64),
}

impl EnergyMeter {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// Adds one substep of length `dt`: power Σ_j |τ_j·dq_j|, and `forward_speed`·dt of
    /// distance (signed, along the trunk's heading).
    #[inline]
    pub fn add(&mut self, tau: &[f64; NUM_JOINTS], dq: &[f64; NUM_JOINTS], forward_speed: f64, dt: f64) {
        let mut power = 0.0;
        for j in 0..NUM_JOINTS {
            power += (tau[j] * dq[j]).abs();
        }
        self.energy_j += power * dt;
        self.distance_m += forward_speed * dt;
        self.time_s += dt;
    }

    /// Mechanical energy since reset, J.
    pub fn energy_j(&self) -> f64 {
        self.energy_j
    }
    /// Forward distance since reset, m (negative when walking backwards).
    pub fn distance_m(&self) -> f64 {
        self.distance_m
    }
    /// Integrated time since reset, s.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// Starts a new cost-of-transport window now.
    pub fn start_window(&mut self) {
        self.window_start = (self.energy_j, self.distance_m, self.time_s);
    }

    /// (energy J, forward distance m, duration s) since the window started.
    pub fn window(&self) -> (f64, f64, f64) {
        let (e, x, t) = self.window_start;
        (self.energy_j - e, self.distance_m - x, self.time_s - t)
    }

    /// Mean power over the window, W (None for an empty window).
    pub fn mean_power(&self) -> Option<f64> {
        let (e, _, t) = self.window();
        (t > 0.0).then(|| e / t)
    }

    /// Mean power / (m·g·|mean forward speed|) over the window; None when the window is empty
    /// or the mean forward speed is below [`MIN_COT_SPEED`].
    pub fn cost_of_transport(&self, mass_kg: f64, g: f64) -> Option<f64> {
        let (e, x, t) = self.window();
        if t <= 0.0 {
            return None;
        }
        let speed = (x / t).abs();
        if speed < MIN_COT_SPEED {
            return None;
        }
        Some((e / t) / (mass_kg * g * speed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_energy_and_cot() {
        let mut m = EnergyMeter::new();
        let mut tau = [0.0; NUM_JOINTS];
        let mut dq = [0.0; NUM_JOINTS];
        // |2·3| + |−4·1.5| + |5·(−2)| = 6 + 6 + 10 = 22 W; negative work counts as spent.
        tau[0] = 2.0;
        dq[0] = 3.0;
        tau[4] = -4.0;
        dq[4] = 1.5;
        tau[11] = 5.0;
        dq[11] = -2.0;
        for _ in 0..100 {
            m.add(&tau, &dq, 0.5, 0.01);
        }
        // 1 s at 22 W and 0.5 m/s.
        assert!((m.energy_j() - 22.0).abs() < 1e-9);
        assert!((m.distance_m() - 0.5).abs() < 1e-9);
        assert!((m.time_s() - 1.0).abs() < 1e-9);
        // CoT = 22 / (10 kg · 9.81 · 0.5) = 0.448522...
        let cot = m.cost_of_transport(10.0, 9.81).unwrap();
        assert!((cot - 22.0 / (10.0 * 9.81 * 0.5)).abs() < 1e-9, "{cot}");

        // A new window sees only what follows: 12 W at 0.25 m/s (backwards) for 2 s.
        m.start_window();
        assert_eq!(m.cost_of_transport(10.0, 9.81), None);
        tau[11] = 0.0;
        for _ in 0..200 {
            m.add(&tau, &dq, -0.25, 0.01);
        }
        let (e, x, t) = m.window();
        assert!((e - 24.0).abs() < 1e-9 && (x + 0.5).abs() < 1e-9 && (t - 2.0).abs() < 1e-9);
        assert!((m.mean_power().unwrap() - 12.0).abs() < 1e-9);
        let cot = m.cost_of_transport(10.0, 9.81).unwrap();
        assert!((cot - 12.0 / (10.0 * 9.81 * 0.25)).abs() < 1e-9, "{cot}");
        assert!((m.energy_j() - 46.0).abs() < 1e-9);
    }

    #[test]
    fn standing_still_has_no_cost_of_transport() {
        let mut m = EnergyMeter::new();
        m.add(&[1.0; NUM_JOINTS], &[1.0; NUM_JOINTS], 0.0, 0.1);
        assert_eq!(m.cost_of_transport(12.0, 9.81), None);
        assert!((m.energy_j() - 1.2).abs() < 1e-12);
    }
}
