//! Gait timing in the Walk These Ways convention (facts §3): a clock g ← (g + dt·f) mod 1 and
//! per-leg offsets from the gait vector θ = (phase θ1, offset θ2, bound θ3):
//! FL = g+θ1+θ2+θ3, FR = g+θ2, RL = g+θ3, RR = g+θ1. A foot is in stance while its phase is
//! below the duty value. Legs here are in Unitree order (FR, FL, RR, RL).

use gaitd_schema::NUM_LEGS;
use serde::{Deserialize, Serialize};

/// Largest stepping frequency the scheduler accepts, Hz.
pub const MAX_FREQ_HZ: f64 = 6.0;

/// A gait: the Walk These Ways vector, stepping frequency and duty.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gait {
    /// (phase, offset, bound) in [0, 1).
    pub theta: [f64; 3],
    pub freq_hz: f64,
    /// Fraction of a cycle each foot is in stance.
    pub duty: f64,
}

impl Gait {
    pub const DUTY: f64 = 0.5;
    pub const FREQ_HZ: f64 = 3.0;

    pub const fn new(theta: [f64; 3], freq_hz: f64) -> Gait {
        Gait {
            theta,
            freq_hz,
            duty: Gait::DUTY,
        }
    }
    pub const fn trot() -> Gait {
        Gait::new([0.5, 0.0, 0.0], Gait::FREQ_HZ)
    }
    pub const fn pace() -> Gait {
        Gait::new([0.0, 0.0, 0.5], Gait::FREQ_HZ)
    }
    pub const fn bound() -> Gait {
        Gait::new([0.0, 0.5, 0.0], Gait::FREQ_HZ)
    }
    pub const fn pronk() -> Gait {
        Gait::new([0.0, 0.0, 0.0], Gait::FREQ_HZ)
    }

    /// The four named gaits of the paper's fixed-gait ablation.
    pub fn named() -> [(&'static str, Gait); 4] {
        [
            ("trot", Gait::trot()),
            ("pace", Gait::pace()),
            ("bound", Gait::bound()),
            ("pronk", Gait::pronk()),
        ]
    }

    pub fn by_name(name: &str) -> Option<Gait> {
        Gait::named()
            .into_iter()
            .find(|(n, _)| *n == name)
            .map(|(_, g)| g)
    }

    /// Each leg's phase offset, Unitree order.
    pub fn leg_offsets(&self) -> [f64; NUM_LEGS] {
        leg_offsets(self.theta)
    }

    pub fn validate(&self) -> Result<(), String> {
        if !self.theta.iter().all(|t| t.is_finite()) {
            return Err(format!("gait vector {:?} must be finite", self.theta));
        }
        if !(self.freq_hz.is_finite() && self.freq_hz > 0.0 && self.freq_hz <= MAX_FREQ_HZ) {
            return Err(format!(
                "gait frequency {} must be in (0, {MAX_FREQ_HZ}] Hz",
                self.freq_hz
            ));
        }
        if !(self.duty.is_finite() && (0.2..=0.8).contains(&self.duty)) {
            return Err(format!("duty {} must be in [0.2, 0.8]", self.duty));
        }
        Ok(())
    }
}

/// Leg offsets for a gait vector, Unitree order (FR, FL, RR, RL), each in [0, 1).
pub fn leg_offsets(theta: [f64; 3]) -> [f64; NUM_LEGS] {
    let [t1, t2, t3] = theta;
    [wrap(t2), wrap(t1 + t2 + t3), wrap(t1), wrap(t3)]
}

/// x mod 1 in [0, 1).
pub fn wrap(x: f64) -> f64 {
    let r = x - x.floor();
    if r >= 1.0 {
        0.0
    } else {
        r
    }
}

/// Signed shortest step from `from` to `to` on the unit circle, in [−0.5, 0.5).
pub fn wrapped_delta(from: f64, to: f64) -> f64 {
    wrap(to - from + 0.5) - 0.5
}

/// Walk These Ways' smoothed desired contact: stance probability of a foot at `phase`, from
/// normal CDFs of width σ around the touchdown and lift-off points.
pub fn smoothed_contact(phase: f64, duty: f64, sigma: f64) -> f64 {
    let phi = wrap(phase);
    let cdf = |x: f64| 0.5 * (1.0 + erf(x / (sigma * std::f64::consts::SQRT_2)));
    // Stance on [0, duty) and again on [1, 1 + duty) of the neighbouring cycle.
    cdf(phi) * (1.0 - cdf(phi - duty)) + cdf(phi - 1.0) * (1.0 - cdf(phi - 1.0 - duty))
}

/// Abramowitz–Stegun 7.1.26 (|error| < 1.5e-7): enough for a smoothed contact flag.
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.3275911 * x.abs());
    let y = 1.0
        - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t + 0.254829592)
            * t
            * (-x * x).exp();
    y.copysign(x)
}

/// Where a leg is in its cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LegPhase {
    /// Progress through stance in [0, 1).
    Stance(f64),
    /// Progress through swing in [0, 1).
    Swing(f64),
}

impl LegPhase {
    pub fn of(phase: f64, duty: f64) -> LegPhase {
        let p = wrap(phase);
        if p < duty {
            LegPhase::Stance(p / duty)
        } else {
            LegPhase::Swing((p - duty) / (1.0 - duty))
        }
    }
    pub fn is_stance(&self) -> bool {
        matches!(self, LegPhase::Stance(_))
    }
}

/// The gait clock. A new gait vector or frequency is approached at a bounded rate, so foot
/// phases move continuously while walking (no foot jumps between swing and stance because the
/// command changed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaitClock {
    g: f64,
    current: Gait,
    target: Gait,
    /// Largest change of any θ component, cycles per second.
    pub theta_rate: f64,
    /// Largest change of the frequency, Hz per second.
    pub freq_rate: f64,
}

impl GaitClock {
    pub fn new(gait: Gait) -> GaitClock {
        GaitClock {
            g: 0.0,
            current: gait,
            target: gait,
            theta_rate: 0.5,
            freq_rate: 2.0,
        }
    }

    /// The gait the clock moves towards.
    pub fn set_target(&mut self, gait: Gait) {
        self.target = gait;
    }

    /// Jumps to `gait` at once (at start-up, before the robot walks).
    pub fn reset_to(&mut self, gait: Gait) {
        self.current = gait;
        self.target = gait;
        self.g = 0.0;
    }

    pub fn advance(&mut self, dt: f64) {
        let max_t = self.theta_rate * dt;
        for i in 0..3 {
            let d = wrapped_delta(self.current.theta[i], self.target.theta[i]).clamp(-max_t, max_t);
            self.current.theta[i] = wrap(self.current.theta[i] + d);
        }
        let max_f = self.freq_rate * dt;
        self.current.freq_hz += (self.target.freq_hz - self.current.freq_hz).clamp(-max_f, max_f);
        let max_d = 0.5 * dt;
        self.current.duty += (self.target.duty - self.current.duty).clamp(-max_d, max_d);
        self.g = wrap(self.g + dt * self.current.freq_hz);
    }

    /// The clock value g in [0, 1).
    pub fn g(&self) -> f64 {
        self.g
    }
    pub fn gait(&self) -> &Gait {
        &self.current
    }

    /// Each leg's phase `t_ahead` seconds from now at the current frequency.
    pub fn phases_ahead(&self, t_ahead: f64) -> [f64; NUM_LEGS] {
        let g = self.g + t_ahead * self.current.freq_hz;
        self.current.leg_offsets().map(|o| wrap(g + o))
    }

    pub fn leg_phases(&self) -> [LegPhase; NUM_LEGS] {
        self.phases_ahead(0.0).map(|p| LegPhase::of(p, self.current.duty))
    }

    /// Predicted stance flags `t_ahead` seconds from now.
    pub fn stance_ahead(&self, t_ahead: f64) -> [bool; NUM_LEGS] {
        self.phases_ahead(t_ahead).map(|p| wrap(p) < self.current.duty)
    }

    pub fn stance_duration(&self) -> f64 {
        self.current.duty / self.current.freq_hz
    }
    pub fn swing_duration(&self) -> f64 {
        (1.0 - self.current.duty) / self.current.freq_hz
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn named_gaits_pair_the_right_legs() {
        // Unitree order FR, FL, RR, RL.
        assert_eq!(Gait::trot().leg_offsets(), [0.0, 0.5, 0.5, 0.0]);
        assert_eq!(Gait::pace().leg_offsets(), [0.0, 0.5, 0.0, 0.5]);
        assert_eq!(Gait::bound().leg_offsets(), [0.5, 0.5, 0.0, 0.0]);
        assert_eq!(Gait::pronk().leg_offsets(), [0.0; 4]);
    }

    #[test]
    fn offsets_follow_the_walk_these_ways_equations() {
        let th = [0.1, 0.25, 0.4];
        let o = leg_offsets(th);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(o[1], wrap(0.1 + 0.25 + 0.4)), "FL");
        assert!(close(o[0], 0.25), "FR");
        assert!(close(o[3], 0.4), "RL");
        assert!(close(o[2], 0.1), "RR");
    }

    #[test]
    fn wrap_and_delta() {
        assert_eq!(wrap(1.25), 0.25);
        assert_eq!(wrap(-0.25), 0.75);
        assert!(wrap(-1e-20) < 1.0);
        assert!((wrapped_delta(0.9, 0.1) - 0.2).abs() < 1e-12);
        assert!((wrapped_delta(0.1, 0.9) + 0.2).abs() < 1e-12);
    }

    #[test]
    fn half_the_cycle_in_stance_at_duty_one_half() {
        let mut c = GaitClock::new(Gait::trot());
        let dt = 1.0 / 330.0;
        let (mut stance, mut n) = (0usize, 0usize);
        for _ in 0..3300 {
            c.advance(dt);
            stance += c.leg_phases().iter().filter(|p| p.is_stance()).count();
            n += 4;
        }
        let frac = stance as f64 / n as f64;
        assert!((frac - 0.5).abs() < 0.01, "{frac}");
    }

    #[test]
    fn a_new_gait_vector_is_approached_continuously() {
        let mut c = GaitClock::new(Gait::trot());
        c.set_target(Gait::bound());
        let dt = 1.0 / 330.0;
        let mut last = c.gait().leg_offsets();
        for _ in 0..1000 {
            c.advance(dt);
            let now = c.gait().leg_offsets();
            for l in 0..4 {
                let step = wrapped_delta(last[l], now[l]).abs();
                assert!(step <= 3.0 * c.theta_rate * dt + 1e-12, "leg {l} jumped {step}");
            }
            last = now;
        }
        let th = c.gait().theta;
        for (a, b) in th.iter().zip(Gait::bound().theta) {
            assert!(wrapped_delta(*a, b).abs() < 1e-9, "{th:?}");
        }
    }

    #[test]
    fn smoothed_contact_is_one_in_mid_stance_and_zero_in_mid_swing() {
        assert!(smoothed_contact(0.25, 0.5, 0.07) > 0.99);
        assert!(smoothed_contact(0.75, 0.5, 0.07) < 0.01);
        let edge = smoothed_contact(0.5, 0.5, 0.07);
        assert!((edge - 0.5).abs() < 0.01, "{edge}");
        assert!((erf(0.5) - 0.520_499_877_8).abs() < 2e-7);
    }

    #[test]
    fn bad_gaits_are_refused() {
        assert!(Gait::trot().validate().is_ok());
        assert!(Gait::new([f64::NAN, 0.0, 0.0], 3.0).validate().is_err());
        assert!(Gait::new([0.0; 3], 0.0).validate().is_err());
        assert!(Gait::new([0.0; 3], 10.0).validate().is_err());
    }
}
