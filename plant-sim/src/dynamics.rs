//! The mass on a moving belt (method section 1): `m x'' + k x = F_f(v_r) + u`,
//! `v_r = v0 - x'`.
//!
//! # Integrator
//!
//! Static friction laws (Coulomb, Stribeck) are integrated as a hybrid system with exact
//! event location, not with a smoothed `sgn`:
//!
//! - **slip**: classical RK4 with sub-steps of at most `max_substep_s` (default 0.1 ms, so
//!   `w0 h = 0.0036` at the defaults). The slip direction is fixed within a slip phase, so
//!   the right-hand side is smooth. When a sub-step ends with the relative velocity of the
//!   other sign, the crossing time is located by bisection on the sub-step length (to
//!   1e-13 s) and the state is put there with `x' = v0` exactly.
//! - **stick**: `x' = v0` exactly and `x` grows linearly, so the break-away instant, when
//!   `|k x - u|` reaches the static limit, is solved for in closed form.
//!
//! LuGre has no switch (its bristles model sticking); it is integrated with RK4 on
//! `(x, x', z)` with sub-steps of at most `lugre_substep_s` (default 10 us: the bristle
//! dynamics are stiff).
//!
//! The test `slip_phase_matches_the_analytic_solution` checks the slip phase against the
//! closed-form harmonic solution and the located stick instant against its analytic time.

use crate::friction::{TrueFriction, sgn};

/// Mechanical constants and integrator settings.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantParams {
    /// Block mass, kg.
    pub mass_kg: f64,
    /// Spring stiffness, N/m.
    pub stiffness_n_per_m: f64,
    /// Largest RK4 sub-step in slip, s.
    pub max_substep_s: f64,
    /// Largest RK4 sub-step for LuGre, s.
    pub lugre_substep_s: f64,
}

/// Contact state of the static friction laws.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Contact {
    /// Sliding with relative velocity of this sign (+1: block slower than the belt).
    Slip(f64),
    /// Riding with the belt.
    Stick,
}

/// The plant's state.
#[derive(Debug, Clone, PartialEq)]
pub struct Plant {
    params: PlantParams,
    friction: TrueFriction,
    /// Position, m.
    pub x: f64,
    /// Velocity, m/s.
    pub v: f64,
    /// LuGre bristle deflection, m (0 for the static laws).
    pub z: f64,
    /// Contact state (static laws).
    pub contact: Contact,
    /// Stick/slip transitions located so far.
    pub events: u64,
}

const CROSSING_TOLERANCE_S: f64 = 1e-13;

impl Plant {
    /// A plant at `(x, v)` on a belt moving at `belt`.
    pub fn new(params: PlantParams, friction: TrueFriction, x: f64, v: f64, belt: f64) -> Self {
        let mut plant = Self {
            params,
            friction,
            x,
            v,
            z: 0.0,
            contact: Contact::Stick,
            events: 0,
        };
        if plant.friction.is_dynamic() {
            let vr = belt - v;
            plant.z = plant.friction.lugre_g(vr) * sgn(vr) / plant.sigma0();
        } else {
            plant.contact = plant.contact_at_rest_or_slip(belt, 0.0);
        }
        plant
    }

    /// The friction law.
    pub fn friction(&self) -> &TrueFriction {
        &self.friction
    }

    /// The mechanical constants.
    pub fn params(&self) -> &PlantParams {
        &self.params
    }

    fn sigma0(&self) -> f64 {
        match self.friction {
            TrueFriction::LuGre { sigma0, .. } => sigma0,
            _ => 0.0,
        }
    }

    /// Contact state when the relative velocity is `belt - v`: slip of its sign, or, at
    /// zero relative velocity, stick if friction can hold the block.
    fn contact_at_rest_or_slip(&self, belt: f64, u: f64) -> Contact {
        let vr = belt - self.v;
        if vr != 0.0 {
            return Contact::Slip(sgn(vr));
        }
        let needed = self.params.stiffness_n_per_m * self.x - u;
        if needed.abs() <= self.friction.static_limit() {
            Contact::Stick
        } else {
            Contact::Slip(sgn(needed))
        }
    }

    /// The friction force acting on the block now, N, under actuator force `u`.
    pub fn friction_force(&self, u: f64, belt: f64) -> f64 {
        let vr = belt - self.v;
        if self.friction.is_dynamic() {
            return self.friction.lugre(vr, self.z).1;
        }
        match self.contact {
            // While sticking, friction supplies exactly what holds the block on the belt.
            Contact::Stick => self.params.stiffness_n_per_m * self.x - u,
            Contact::Slip(sign) => self.friction.slip_force(sign, vr),
        }
    }

    /// Advances by `dt` with actuator force `u` held constant (zero-order hold) on a belt
    /// moving at `belt`.
    pub fn step(&mut self, u: f64, belt: f64, dt: f64) {
        if self.friction.is_dynamic() {
            self.step_lugre(u, belt, dt);
        } else {
            self.step_hybrid(u, belt, dt);
        }
    }

    fn accel(&self, x: f64, v: f64, u: f64, belt: f64, sign: f64) -> f64 {
        let k = self.params.stiffness_n_per_m;
        (-k * x + u + self.friction.slip_force(sign, belt - v)) / self.params.mass_kg
    }

    fn rk4_slip(&self, x: f64, v: f64, u: f64, belt: f64, sign: f64, h: f64) -> (f64, f64) {
        let a = |x, v| self.accel(x, v, u, belt, sign);
        let (k1x, k1v) = (v, a(x, v));
        let (k2x, k2v) = (v + 0.5 * h * k1v, a(x + 0.5 * h * k1x, v + 0.5 * h * k1v));
        let (k3x, k3v) = (v + 0.5 * h * k2v, a(x + 0.5 * h * k2x, v + 0.5 * h * k2v));
        let (k4x, k4v) = (v + h * k3v, a(x + h * k3x, v + h * k3v));
        (
            x + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
            v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
        )
    }

    fn step_hybrid(&mut self, u: f64, belt: f64, dt: f64) {
        let k = self.params.stiffness_n_per_m;
        let limit = self.friction.static_limit();
        // A new command or belt speed can change the contact at the period boundary.
        self.contact = match self.contact {
            Contact::Stick => {
                self.v = belt;
                self.contact_at_rest_or_slip(belt, u)
            }
            Contact::Slip(sign) if (belt - self.v) * sign <= 0.0 => {
                self.contact_at_rest_or_slip(belt, u)
            }
            slip => slip,
        };

        let mut remaining = dt;
        // Bounded: each pass either finishes the period or locates one event.
        for _ in 0..100_000 {
            if remaining <= 0.0 {
                return;
            }
            match self.contact {
                Contact::Stick => {
                    // x(t) = x + belt t; the needed force k x - u leaves [-limit, limit]
                    // at the bound it moves towards.
                    let exit = if belt > 0.0 {
                        ((limit + u) / k - self.x) / belt
                    } else if belt < 0.0 {
                        ((-limit + u) / k - self.x) / belt
                    } else {
                        f64::INFINITY
                    };
                    if exit >= remaining {
                        self.x += belt * remaining;
                        self.v = belt;
                        return;
                    }
                    let exit = exit.max(0.0);
                    self.x += belt * exit;
                    self.v = belt;
                    remaining -= exit;
                    self.contact = Contact::Slip(sgn(belt));
                    self.events += 1;
                }
                Contact::Slip(sign) => {
                    let h = remaining.min(self.params.max_substep_s);
                    let (x1, v1) = self.rk4_slip(self.x, self.v, u, belt, sign, h);
                    if (belt - v1) * sign > 0.0 {
                        self.x = x1;
                        self.v = v1;
                        remaining -= h;
                        continue;
                    }
                    // The relative velocity reached zero inside this sub-step: locate it.
                    let (mut lo, mut hi) = (0.0, h);
                    while hi - lo > CROSSING_TOLERANCE_S {
                        let mid = 0.5 * (lo + hi);
                        let (_, vm) = self.rk4_slip(self.x, self.v, u, belt, sign, mid);
                        if (belt - vm) * sign > 0.0 {
                            lo = mid;
                        } else {
                            hi = mid;
                        }
                    }
                    let (xc, _) = self.rk4_slip(self.x, self.v, u, belt, sign, hi);
                    self.x = xc;
                    self.v = belt;
                    remaining -= hi;
                    self.events += 1;
                    self.contact = match self.contact_at_rest_or_slip(belt, u) {
                        // Numerically the same direction again would re-enter this branch
                        // forever; physically it cannot happen at a crossing.
                        Contact::Slip(s) if s == sign => Contact::Stick,
                        c => c,
                    };
                }
            }
        }
        debug_assert!(false, "event loop did not finish the period");
    }

    fn step_lugre(&mut self, u: f64, belt: f64, dt: f64) {
        let n = (dt / self.params.lugre_substep_s).ceil().max(1.0) as usize;
        let h = dt / n as f64;
        let (k, m) = (self.params.stiffness_n_per_m, self.params.mass_kg);
        let f = |x: f64, v: f64, z: f64| {
            let (z_dot, force) = self.friction.lugre(belt - v, z);
            (v, (-k * x + u + force) / m, z_dot)
        };
        let (mut x, mut v, mut z) = (self.x, self.v, self.z);
        for _ in 0..n {
            let k1 = f(x, v, z);
            let k2 = f(x + 0.5 * h * k1.0, v + 0.5 * h * k1.1, z + 0.5 * h * k1.2);
            let k3 = f(x + 0.5 * h * k2.0, v + 0.5 * h * k2.1, z + 0.5 * h * k2.2);
            let k4 = f(x + h * k3.0, v + h * k3.1, z + h * k3.2);
            x += h / 6.0 * (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0);
            v += h / 6.0 * (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1);
            z += h / 6.0 * (k1.2 + 2.0 * k2.2 + 2.0 * k3.2 + k4.2);
        }
        (self.x, self.v, self.z) = (x, v, z);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const M: f64 = 0.6;
    const K: f64 = 763.0;
    const V0: f64 = 0.3;
    const FC: f64 = 3.75;

    fn params() -> PlantParams {
        PlantParams {
            mass_kg: M,
            stiffness_n_per_m: K,
            max_substep_s: 1e-4,
            lugre_substep_s: 1e-5,
        }
    }

    fn coulomb(x: f64, v: f64) -> Plant {
        Plant::new(params(), TrueFriction::Coulomb { coulomb_n: FC }, x, v, V0)
    }

    #[test]
    fn slip_phase_matches_the_analytic_solution() {
        // In slip with v_r > 0, x'' + w0^2 (x - xc) = 0 with xc = F_c / k.
        let w = (K / M).sqrt();
        let xc = FC / K;
        let (x0, v0) = (-0.02, 0.02);
        let analytic = |t: f64| {
            let (c, s) = ((w * t).cos(), (w * t).sin());
            (xc + (x0 - xc) * c + v0 / w * s, -(x0 - xc) * w * s + v0 * c)
        };
        // First time the block reaches the belt speed: -(x0-xc) w sin + v0 cos = V0.
        let r = ((x0 - xc) * w).hypot(v0);
        let phi = (-(x0 - xc) * w).atan2(v0);
        let t_stick = (phi - (V0 / r).acos()) / w;
        let t_stick = if t_stick > 0.0 {
            t_stick
        } else {
            t_stick + 2.0 * std::f64::consts::PI / w
        };

        let mut plant = coulomb(x0, v0);
        let dt = 1e-3;
        let mut t = 0.0;
        let mut worst: f64 = 0.0;
        while t + dt < t_stick {
            plant.step(0.0, V0, dt);
            t += dt;
            let (xa, va) = analytic(t);
            worst = worst
                .max((plant.x - xa).abs())
                .max((plant.v - va).abs() / w);
        }
        assert!(
            worst < 1e-11,
            "slip phase off the analytic solution by {worst:e} m"
        );
        assert_eq!(plant.contact, Contact::Slip(1.0));

        // Far from the stick zone (|k x| > F_c at the crossing) the block passes through
        // the belt speed and slides faster than the belt, on an arc about -xc. The step
        // containing the crossing must locate it at the analytic instant.
        plant.step(0.0, V0, dt);
        t += dt;
        assert_eq!(plant.contact, Contact::Slip(-1.0));
        let (x_cross, _) = analytic(t_stick);
        assert!((K * x_cross).abs() > FC);
        let tau = t - t_stick;
        let x_expected = -xc + (x_cross + xc) * (w * tau).cos() + V0 / w * (w * tau).sin();
        let v_expected = -(x_cross + xc) * w * (w * tau).sin() + V0 * (w * tau).cos();
        assert!(
            (plant.x - x_expected).abs() < 1e-10,
            "crossing located off by {:e} m",
            plant.x - x_expected
        );
        assert!((plant.v - v_expected).abs() < 1e-8);
        assert_eq!(plant.events, 1);
    }

    #[test]
    fn stick_releases_where_the_spring_exceeds_the_static_limit() {
        let limit = 6.0;
        let f = TrueFriction::Stribeck {
            static_n: limit,
            coulomb_n: FC,
            stribeck_velocity: 0.1,
            exponent: crate::friction::Exponent::One,
            viscous: 0.0,
        };
        let mut plant = Plant::new(params(), f, 0.0, V0, V0);
        assert_eq!(plant.contact, Contact::Stick);
        let t_release = limit / K / V0;
        let mut t = 0.0;
        while t + 1e-3 < t_release {
            plant.step(0.0, V0, 1e-3);
            t += 1e-3;
            assert_eq!(plant.contact, Contact::Stick);
            assert!((plant.x - V0 * t).abs() < 1e-15);
        }
        plant.step(0.0, V0, 1e-3);
        assert_eq!(plant.contact, Contact::Slip(1.0));
        assert!(plant.v < V0);
    }

    #[test]
    fn an_actuator_force_holds_a_sticking_block_longer() {
        // With u pushing along the belt, the spring can stretch further before release.
        let f = TrueFriction::Coulomb { coulomb_n: FC };
        let mut held = Plant::new(params(), f.clone(), 0.0, V0, V0);
        let mut free = Plant::new(params(), f, 0.0, V0, V0);
        for _ in 0..20 {
            held.step(2.0, V0, 1e-3);
            free.step(0.0, V0, 1e-3);
        }
        assert_eq!(held.contact, Contact::Stick);
        assert_ne!(free.contact, Contact::Stick);
    }

    #[test]
    fn lugre_settles_on_its_steady_state_friction() {
        // Damped by a large actuator-free spring, the block ends near x = F(v0)/k.
        let f = TrueFriction::LuGre {
            static_n: 6.0,
            coulomb_n: FC,
            stribeck_velocity: 0.1,
            sigma0: 1e5,
            sigma1: 316.0,
            viscous: 2.0,
        };
        let expected = f.steady_state(V0) / K;
        let mut plant = Plant::new(params(), f, expected * 0.9, 0.0, V0);
        for _ in 0..20_000 {
            // PD-like damping through u so the open-loop instability does not matter here.
            let u = -10.0 * plant.v;
            plant.step(u, V0, 1e-3);
        }
        assert!(
            (plant.x - expected).abs() < 1e-6,
            "x = {}, expected {expected}",
            plant.x
        );
    }
}
