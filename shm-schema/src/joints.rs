//! Leg orders and the one mapping between them.
//!
//! The wire uses Unitree's order FR, FL, RR, RL. Walk These Ways (and so the learned policy
//! side) uses FL, FR, RL, RR. Each leg carries hip, thigh, calf in that order in every layout.

use crate::messages::{NUM_JOINTS, NUM_LEGS};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LegOrder {
    /// FR, FL, RR, RL (the wire order).
    Unitree,
    /// FL, FR, RL, RR.
    WalkTheseWays,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Leg {
    FR,
    FL,
    RR,
    RL,
}

impl LegOrder {
    pub const fn legs(self) -> [Leg; NUM_LEGS] {
        match self {
            LegOrder::Unitree => [Leg::FR, Leg::FL, Leg::RR, Leg::RL],
            LegOrder::WalkTheseWays => [Leg::FL, Leg::FR, Leg::RL, Leg::RR],
        }
    }

    /// Position of `leg` in this order.
    pub const fn index_of(self, leg: Leg) -> usize {
        let legs = self.legs();
        let mut i = 0;
        while i < NUM_LEGS {
            if legs[i] as u8 == leg as u8 {
                return i;
            }
            i += 1;
        }
        unreachable!()
    }
}

impl Leg {
    pub const fn name(self) -> &'static str {
        match self {
            Leg::FR => "FR",
            Leg::FL => "FL",
            Leg::RR => "RR",
            Leg::RL => "RL",
        }
    }
    pub const fn is_right(self) -> bool {
        matches!(self, Leg::FR | Leg::RR)
    }
    pub const fn is_front(self) -> bool {
        matches!(self, Leg::FR | Leg::FL)
    }
}

/// Reorders per-leg values from one order to another.
pub fn map_legs<T: Copy>(src: &[T; NUM_LEGS], from: LegOrder, to: LegOrder) -> [T; NUM_LEGS] {
    let mut out = *src;
    for (i, leg) in to.legs().iter().enumerate() {
        out[i] = src[from.index_of(*leg)];
    }
    out
}

/// Reorders per-joint values (legs × hip, thigh, calf) from one order to another.
pub fn map_joints<T: Copy>(src: &[T; NUM_JOINTS], from: LegOrder, to: LegOrder) -> [T; NUM_JOINTS] {
    let mut out = *src;
    for (i, leg) in to.legs().iter().enumerate() {
        let j = from.index_of(*leg);
        out[3 * i..3 * i + 3].copy_from_slice(&src[3 * j..3 * j + 3]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unitree_to_wtw_swaps_left_and_right() {
        // Value = 10·(Unitree leg index) + joint.
        let mut u = [0u32; NUM_JOINTS];
        for (i, v) in u.iter_mut().enumerate() {
            *v = (10 * (i / 3) + i % 3) as u32;
        }
        let w = map_joints(&u, LegOrder::Unitree, LegOrder::WalkTheseWays);
        // WTW: FL(=Unitree 1), FR(0), RL(3), RR(2).
        assert_eq!(w, [10, 11, 12, 0, 1, 2, 30, 31, 32, 20, 21, 22]);
        assert_eq!(map_joints(&w, LegOrder::WalkTheseWays, LegOrder::Unitree), u);
        assert_eq!(map_joints(&u, LegOrder::Unitree, LegOrder::Unitree), u);
    }

    #[test]
    fn legs_map_like_joints() {
        let u = [Leg::FR, Leg::FL, Leg::RR, Leg::RL];
        assert_eq!(
            map_legs(&u, LegOrder::Unitree, LegOrder::WalkTheseWays),
            LegOrder::WalkTheseWays.legs()
        );
        assert_eq!(LegOrder::WalkTheseWays.index_of(Leg::RR), 3);
        assert!(Leg::FR.is_right() && Leg::FR.is_front() && !Leg::RL.is_right());
    }
}
