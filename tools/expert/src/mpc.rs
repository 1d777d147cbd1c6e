//! Convex MPC on the single-rigid-body model (Di Carlo et al. 2018, facts §7), solved with
//! clarabel. State (13): roll, pitch, yaw, position, world angular velocity, linear velocity and a
//! constant gravity term. Linearised about the current yaw; foot positions relative to the
//! centre of mass change along the horizon (footholds are fixed in the world while the body
//! moves along its reference), so each step has its own B. Variables of feet predicted to be in
//! swing are removed before the QP is built.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus};
use gaitd_schema::NUM_LEGS;
use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, Vector3};
use serde::{Deserialize, Serialize};

pub const NX: usize = 13;
/// Force variables per step: three per foot.
pub const NU: usize = 3 * NUM_LEGS;
pub const GRAVITY: f64 = 9.81;

type MatX = SMatrix<f64, NX, NX>;
type MatB = SMatrix<f64, NX, NU>;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpcConfig {
    pub horizon: usize,
    /// Length of one horizon step, s.
    pub dt: f64,
    /// Weights of (roll, pitch, yaw, x, y, z, ωx, ωy, ωz, vx, vy, vz).
    pub weights: [f64; 12],
    /// Weight on the squared forces.
    pub alpha: f64,
    /// Friction pyramid coefficient.
    pub mu: f64,
    /// Vertical force bounds per stance foot, N.
    pub f_min: f64,
    pub f_max: f64,
    /// Mass of the single rigid body, kg.
    pub mass: f64,
    /// Principal inertia of the single rigid body (body frame), kg·m². Larger than the trunk's
    /// own: the legs move with the body.
    pub inertia: [f64; 3],
}

impl Default for MpcConfig {
    fn default() -> Self {
        MpcConfig {
            horizon: 14,
            dt: 0.03,
            weights: [5.0, 5.0, 10.0, 20.0, 20.0, 50.0, 0.5, 0.5, 2.0, 3.0, 3.0, 1.0],
            alpha: 4e-5,
            mu: 0.4,
            f_min: 0.0,
            f_max: 300.0,
            mass: 12.74,
            inertia: [0.3, 0.8, 0.9],
        }
    }
}

impl MpcConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=40).contains(&self.horizon) {
            return Err(format!("mpc.horizon {} must be in 1..=40", self.horizon));
        }
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("mpc.{name} {v} must be finite and > 0"))
            }
        };
        pos("dt", self.dt)?;
        pos("alpha", self.alpha)?;
        pos("mu", self.mu)?;
        pos("f_max", self.f_max)?;
        pos("mass", self.mass)?;
        for i in self.inertia {
            pos("inertia", i)?;
        }
        if !self.weights.iter().all(|w| w.is_finite() && *w >= 0.0) {
            return Err("mpc.weights must be finite and >= 0".into());
        }
        if !(self.f_min.is_finite() && self.f_min >= 0.0 && self.f_min < self.f_max) {
            return Err(format!("mpc.f_min {} must be in [0, f_max)", self.f_min));
        }
        Ok(())
    }
}

/// One MPC problem: the measured state, the reference, the contact plan and foot positions.
#[derive(Debug, Clone, Default)]
pub struct MpcProblem {
    /// (roll, pitch, yaw, p, ω_world, v_world).
    pub x0: [f64; 12],
    /// Reference state at steps 1..=H.
    pub reference: Vec<[f64; 12]>,
    /// Stance flags at steps 0..H.
    pub contact: Vec<[bool; NUM_LEGS]>,
    /// Foot positions relative to the centre of mass (world axes) at steps 0..H, m.
    pub feet: Vec<[[f64; 3]; NUM_LEGS]>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MpcError {
    #[error("the problem's arrays do not match the horizon {0}")]
    Shape(usize),
    #[error("no foot is in stance over the horizon")]
    NoContact,
    #[error("the QP solver failed: {0}")]
    Solver(String),
}

/// The solver with its preallocated dense buffers.
pub struct ConvexMpc {
    cfg: MpcConfig,
    inertia_body: Matrix3<f64>,
    a_pow: Vec<MatX>,
    b: Vec<MatB>,
    /// Stance variables: (step, leg).
    vars: Vec<(usize, usize)>,
    bs: DMatrix<f64>,
    /// Ground reaction forces on the robot (world frame) of the first step, N.
    first: [[f64; 3]; NUM_LEGS],
    settings: DefaultSettings<f64>,
}

impl ConvexMpc {
    pub fn new(cfg: MpcConfig) -> ConvexMpc {
        let [ixx, iyy, izz] = cfg.inertia;
        ConvexMpc {
            inertia_body: Matrix3::from_diagonal(&Vector3::new(ixx, iyy, izz)),
            a_pow: vec![MatX::identity(); cfg.horizon + 1],
            b: vec![MatB::zeros(); cfg.horizon],
            vars: Vec::with_capacity(cfg.horizon * NUM_LEGS),
            bs: DMatrix::zeros(NX * cfg.horizon, NU * cfg.horizon),
            first: [[0.0; 3]; NUM_LEGS],
            settings: DefaultSettings {
                verbose: false,
                max_iter: 60,
                ..DefaultSettings::default()
            },
            cfg,
        }
    }

    pub fn config(&self) -> &MpcConfig {
        &self.cfg
    }

    /// Continuous-time A for yaw ψ: Θ̇ ≈ R_z(ψ)ᵀ·ω, ṗ = v, v̇ = −g·e_z.
    fn a_continuous(yaw: f64) -> MatX {
        let (s, c) = yaw.sin_cos();
        let mut a = MatX::zeros();
        let rz_t = Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0);
        a.fixed_view_mut::<3, 3>(0, 6).copy_from(&rz_t);
        a.fixed_view_mut::<3, 3>(3, 9).copy_from(&Matrix3::identity());
        a[(11, 12)] = -1.0;
        a
    }

    fn b_continuous(&self, yaw: f64, feet: &[[f64; 3]; NUM_LEGS]) -> MatB {
        let (s, c) = yaw.sin_cos();
        let rz = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
        let i_world = rz * self.inertia_body * rz.transpose();
        let i_inv = i_world.try_inverse().unwrap_or_else(Matrix3::identity);
        let mut b = MatB::zeros();
        for (leg, r) in feet.iter().enumerate() {
            let r = Vector3::new(r[0], r[1], r[2]);
            b.fixed_view_mut::<3, 3>(6, 3 * leg)
                .copy_from(&(i_inv * r.cross_matrix()));
            b.fixed_view_mut::<3, 3>(9, 3 * leg)
                .copy_from(&(Matrix3::identity() / self.cfg.mass));
        }
        b
    }

    /// Solves the problem; returns the forces of the first step (world frame, on the robot),
    /// zero for feet in swing.
    pub fn solve(&mut self, p: &MpcProblem) -> Result<[[f64; 3]; NUM_LEGS], MpcError> {
        let h = self.cfg.horizon;
        if p.reference.len() != h || p.contact.len() != h || p.feet.len() != h {
            return Err(MpcError::Shape(h));
        }
        let dt = self.cfg.dt;
        let yaw = p.x0[2];
        let ac = Self::a_continuous(yaw);
        // A_c is nilpotent of order 3 with the gravity state (and the augmented [A B; 0 0] of
        // order 3 too), so the truncated series is the exact zero-order hold.
        let ad = MatX::identity() + ac * dt + ac * ac * (dt * dt / 2.0);
        for k in 0..h {
            let bc = self.b_continuous(yaw, &p.feet[k]);
            self.b[k] = bc * dt + ac * bc * (dt * dt / 2.0);
        }
        for k in 1..=h {
            self.a_pow[k] = ad * self.a_pow[k - 1];
        }

        self.vars.clear();
        for k in 0..h {
            for leg in 0..NUM_LEGS {
                if p.contact[k][leg] {
                    self.vars.push((k, leg));
                }
            }
        }
        if self.vars.is_empty() {
            return Err(MpcError::NoContact);
        }
        let n = 3 * self.vars.len();

        // Bs: rows are x_1..x_H, columns the stance force variables.
        let rows = NX * h;
        self.bs.fill(0.0);
        for (vi, &(j, leg)) in self.vars.iter().enumerate() {
            for k in j..h {
                let blk = self.a_pow[k - j] * self.b[j].fixed_view::<NX, 3>(0, 3 * leg);
                self.bs.view_mut((NX * k, 3 * vi), (NX, 3)).copy_from(&blk);
            }
        }
        let bs = self.bs.view((0, 0), (rows, n));

        // Weighted residual of the free response: L·(A^k·x0 − x_ref).
        let mut x0 = SMatrix::<f64, NX, 1>::zeros();
        for i in 0..12 {
            x0[i] = p.x0[i];
        }
        x0[12] = GRAVITY;
        let mut w = DVector::zeros(rows);
        let mut resid = DVector::zeros(rows);
        for k in 0..h {
            let free = self.a_pow[k + 1] * x0;
            for i in 0..12 {
                w[NX * k + i] = self.cfg.weights[i];
                resid[NX * k + i] = self.cfg.weights[i] * (free[i] - p.reference[k][i]);
            }
        }
        let mut wbs = bs.clone_owned();
        for r in 0..rows {
            let wr = w[r];
            for c in 0..n {
                wbs[(r, c)] *= wr;
            }
        }
        let mut hess = bs.transpose() * &wbs * 2.0;
        for i in 0..n {
            hess[(i, i)] += 2.0 * self.cfg.alpha;
        }
        let grad = bs.transpose() * &resid * 2.0;

        let (pm, am, bvec) = self.qp_matrices(&hess, n);
        let cones = [NonnegativeConeT(bvec.len())];
        let settings = self.settings.clone();
        let mut solver = DefaultSolver::new(&pm, grad.as_slice(), &am, &bvec, &cones, settings)
            .map_err(|e| MpcError::Solver(format!("{e:?}")))?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {}
            s => return Err(MpcError::Solver(format!("{s:?}"))),
        }
        let x = &solver.solution.x;
        if x.iter().any(|v| !v.is_finite()) {
            return Err(MpcError::Solver("non-finite solution".into()));
        }
        self.first = [[0.0; 3]; NUM_LEGS];
        for (vi, &(k, leg)) in self.vars.iter().enumerate() {
            if k == 0 {
                self.first[leg] = [x[3 * vi], x[3 * vi + 1], x[3 * vi + 2]];
            }
        }
        Ok(self.first)
    }

    /// Upper triangle of the Hessian, and A·u ≤ b for the friction pyramid and force bounds.
    fn qp_matrices(&self, hess: &DMatrix<f64>, n: usize) -> (CscMatrix<f64>, CscMatrix<f64>, Vec<f64>) {
        let mut colptr = Vec::with_capacity(n + 1);
        let mut rowval = Vec::with_capacity(n * (n + 1) / 2);
        let mut nzval = Vec::with_capacity(n * (n + 1) / 2);
        colptr.push(0);
        for c in 0..n {
            for r in 0..=c {
                rowval.push(r);
                nzval.push(hess[(r, c)]);
            }
            colptr.push(rowval.len());
        }
        let pm = CscMatrix::new(n, n, colptr, rowval, nzval);

        // Six rows per foot: fx − μfz ≤ 0, −fx − μfz ≤ 0, the same in y, fz ≤ max, −fz ≤ −min.
        let feet = n / 3;
        let mu = self.cfg.mu;
        let mut colptr = Vec::with_capacity(n + 1);
        let mut rowval = Vec::new();
        let mut nzval = Vec::new();
        colptr.push(0);
        for f in 0..feet {
            let r = 6 * f;
            rowval.extend([r, r + 1]);
            nzval.extend([1.0, -1.0]);
            colptr.push(rowval.len());
            rowval.extend([r + 2, r + 3]);
            nzval.extend([1.0, -1.0]);
            colptr.push(rowval.len());
            rowval.extend([r, r + 1, r + 2, r + 3, r + 4, r + 5]);
            nzval.extend([-mu, -mu, -mu, -mu, 1.0, -1.0]);
            colptr.push(rowval.len());
        }
        let am = CscMatrix::new(6 * feet, n, colptr, rowval, nzval);
        let mut b = Vec::with_capacity(6 * feet);
        for _ in 0..feet {
            b.extend([0.0, 0.0, 0.0, 0.0, self.cfg.f_max, -self.cfg.f_min]);
        }
        (pm, am, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn standing_problem(cfg: &MpcConfig, z_ref: f64) -> MpcProblem {
        let h = cfg.horizon;
        let feet = [
            [0.19, -0.13, -0.28],
            [0.19, 0.13, -0.28],
            [-0.19, -0.13, -0.28],
            [-0.19, 0.13, -0.28],
        ];
        let mut x0 = [0.0; 12];
        x0[5] = 0.28;
        let mut r = x0;
        r[5] = z_ref;
        MpcProblem {
            x0,
            reference: vec![r; h],
            contact: vec![[true; 4]; h],
            feet: vec![feet; h],
        }
    }

    #[test]
    fn standing_still_spreads_the_weight_over_four_feet() {
        let cfg = MpcConfig::default();
        let mut mpc = ConvexMpc::new(cfg.clone());
        let f = mpc.solve(&standing_problem(&cfg, 0.28)).unwrap();
        let total: f64 = f.iter().map(|f| f[2]).sum();
        let weight = cfg.mass * GRAVITY;
        assert!((total - weight).abs() < 0.05 * weight, "{total} vs {weight}");
        for leg in f {
            assert!((leg[2] - weight / 4.0).abs() < 0.1 * weight, "{f:?}");
            assert!(leg[0].abs() < 1.0 && leg[1].abs() < 1.0, "{f:?}");
        }
    }

    #[test]
    fn a_higher_reference_pushes_harder_and_forces_stay_in_the_pyramid() {
        let cfg = MpcConfig::default();
        let mut mpc = ConvexMpc::new(cfg.clone());
        let f = mpc.solve(&standing_problem(&cfg, 0.33)).unwrap();
        let total: f64 = f.iter().map(|f| f[2]).sum();
        assert!(total > cfg.mass * GRAVITY * 1.05, "{total}");
        // Ask for forward speed: horizontal forces appear but respect μ.
        let mut p = standing_problem(&cfg, 0.28);
        for r in &mut p.reference {
            r[9] = 1.0;
        }
        let f = mpc.solve(&p).unwrap();
        assert!(f.iter().map(|f| f[0]).sum::<f64>() > 1.0, "{f:?}");
        for leg in f {
            assert!(
                leg[0].abs() <= cfg.mu * leg[2] + 1e-3 && leg[2] <= cfg.f_max + 1e-3,
                "{f:?}"
            );
        }
    }

    #[test]
    fn swing_feet_get_no_force_and_an_empty_plan_is_an_error() {
        let cfg = MpcConfig::default();
        let mut mpc = ConvexMpc::new(cfg.clone());
        let mut p = standing_problem(&cfg, 0.28);
        for c in &mut p.contact {
            *c = [true, false, false, true];
        }
        let f = mpc.solve(&p).unwrap();
        assert_eq!(f[1], [0.0; 3]);
        assert_eq!(f[2], [0.0; 3]);
        assert!(f[0][2] > 20.0 && f[3][2] > 20.0, "{f:?}");
        for c in &mut p.contact {
            *c = [false; 4];
        }
        assert_eq!(mpc.solve(&p), Err(MpcError::NoContact));
        p.contact.pop();
        assert_eq!(mpc.solve(&p), Err(MpcError::Shape(cfg.horizon)));
    }

    #[test]
    fn the_discretisation_is_the_exact_zero_order_hold() {
        // Compare with a fine explicit integration of the continuous system.
        let cfg = MpcConfig::default();
        let mpc = ConvexMpc::new(cfg.clone());
        let feet = [
            [0.2, -0.1, -0.3],
            [0.2, 0.1, -0.3],
            [-0.2, -0.1, -0.3],
            [-0.2, 0.1, -0.3],
        ];
        let yaw = 0.7;
        let ac = ConvexMpc::a_continuous(yaw);
        let bc = mpc.b_continuous(yaw, &feet);
        let dt = cfg.dt;
        let mut x = SMatrix::<f64, NX, 1>::zeros();
        x[6] = 0.3;
        x[9] = 1.0;
        x[12] = GRAVITY;
        let u = SMatrix::<f64, NU, 1>::from_fn(|i, _| 10.0 + i as f64);
        let exact = (MatX::identity() + ac * dt + ac * ac * (dt * dt / 2.0)) * x
            + (bc * dt + ac * bc * (dt * dt / 2.0)) * u;
        let steps = 100_000;
        let h = dt / steps as f64;
        let mut y = x;
        for _ in 0..steps {
            // Midpoint rule: exact for this linear system up to O(h²).
            let k1 = ac * y + bc * u;
            let k2 = ac * (y + k1 * (h / 2.0)) + bc * u;
            y += k2 * h;
        }
        assert!((exact - y).norm() < 1e-9, "{}", (exact - y).norm());
    }
}
