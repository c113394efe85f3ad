"""Physics of the thesis's impact sled (ch. 6.1), integrated with an adaptive ODE solver.

A platform on a rail is held by a latch (rest phase), then pulled by a falling impulser mass
through a cable and pulley until it hits a rubber stopper; the two-link arm on it (Table 6.1:
l = 0.25 m, m = 0.5 kg, q0 = [-pi/2, 0]) swings in the horizontal plane after impact. Each joint is
limited to a quarter turn by stiff, damped stops. The truth is the solver's state.

Coordinates: platform position s along world x (m), joint angles q (q_1 to the platform's x axis,
q_i relative to link i-1). With theta = cumsum(q) and the links' centres of mass at c_i, the
Lagrangian of platform + arm gives (absolute angles, symmetric system):
    M_tot s'' - sum_a beta_a (sin th_a al_a + cos th_a w_a^2)      = F_ext
    -beta_a sin th_a s'' + sum_b Mth_ab al_b + G_a                  = tau_theta_a
with beta_a = sum_{i>=a} m_i L_ia (L_ia = l_a for i > a, c_a for i = a), Mth and G as in the
filter's planar_dynamics.hpp (derived there), tau_theta = T^-T tau_joint.

Model choices that are not from the thesis (documented, not tuned to favour any method): links are
uniform aluminium bars plus a 40 g sensor mount at the distal end; viscous joint friction
2e-4 N m s/rad; rubber stopper 1.5e5 N/m at 80% of critical damping; joint stops 3000 N m/rad at
20%; rail Coulomb friction mu = 0.05; the impulser mass is chosen for the requested collision speed
and the achieved speed is reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

G = 9.80665


@dataclass
class LinkSpec:
    length_m: float = 0.25
    bar_mass_kg: float = 0.5
    mount_mass_kg: float = 0.04  # sensor mount at the distal end
    q_min_rad: float = 0.0
    q_max_rad: float = np.pi / 2
    q0_rad: float = 0.0

    @property
    def mass_kg(self) -> float:
        return self.bar_mass_kg + self.mount_mass_kg

    @property
    def com_m(self) -> float:
        return (self.bar_mass_kg * self.length_m / 2 + self.mount_mass_kg * self.length_m) / self.mass_kg

    @property
    def inertia_kg_m2(self) -> float:
        """About the centre of mass."""
        c, l = self.com_m, self.length_m
        return (self.bar_mass_kg * (l * l / 12 + (l / 2 - c) ** 2) + self.mount_mass_kg * (l - c) ** 2)


def thesis_links() -> list[LinkSpec]:
    return [LinkSpec(q_min_rad=-np.pi / 2, q_max_rad=0.0, q0_rad=-np.pi / 2),
            LinkSpec(q_min_rad=0.0, q_max_rad=np.pi / 2, q0_rad=0.0)]


@dataclass
class RigSpec:
    links: list[LinkSpec] = field(default_factory=thesis_links)
    platform_mass_kg: float = 5.0
    pull_distance_m: float = 0.5        # travel from release to the stopper
    rest_s: float = 0.5                 # latched before release
    after_impact_s: float = 2.0         # simulated after the collision
    stopper_k_N_m: float = 1.5e5
    stopper_zeta: float = 0.8
    joint_stop_k_N_m_rad: float = 3000.0
    joint_stop_zeta: float = 0.2
    joint_friction_N_m_s: float = 2e-4
    rail_mu: float = 0.05

    @property
    def arm_mass_kg(self) -> float:
        return sum(l.mass_kg for l in self.links)

    def impulser_mass_for(self, v_collision: float) -> float:
        """Impulser mass that reaches v_collision over the pull distance (rigid arm, rail friction)."""
        m = self.platform_mass_kg + self.arm_mass_kg
        a = v_collision ** 2 / (2 * self.pull_distance_m)
        if a >= G:
            raise ValueError(f"{v_collision} m/s needs more than free fall over {self.pull_distance_m} m")
        return m * (a + self.rail_mu * G) / (G - a)


@dataclass
class RigTruth:
    """Dense truth: t (s), platform s/sd/sdd, joint q/qd/qdd (T, N), events."""

    t: np.ndarray
    s: np.ndarray
    sd: np.ndarray
    sdd: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    t_release: float
    t_impact: float
    v_collision: float
    spec: RigSpec
    sol: object = None  # the solver's dense output pieces, for evaluation at other times

    @property
    def theta(self) -> np.ndarray:
        return np.cumsum(self.q, axis=1)

    @property
    def omega(self) -> np.ndarray:
        return np.cumsum(self.qd, axis=1)

    @property
    def alpha(self) -> np.ndarray:
        return np.cumsum(self.qdd, axis=1)


class _Dynamics:
    def __init__(self, spec: RigSpec, impulser_kg: float) -> None:
        self.spec = spec
        self.n = len(spec.links)
        L = spec.links
        n = self.n
        self.mu = np.zeros((n, n))
        self.beta = np.zeros(n)
        for a in range(n):
            outboard = sum(L[i].mass_kg for i in range(a + 1, n))
            self.mu[a, a] = L[a].inertia_kg_m2 + L[a].mass_kg * L[a].com_m ** 2 + L[a].length_m ** 2 * outboard
            self.beta[a] = L[a].mass_kg * L[a].com_m + L[a].length_m * outboard
            for b in range(a + 1, n):
                out_b = sum(L[i].mass_kg for i in range(b + 1, n))
                self.mu[a, b] = self.mu[b, a] = L[a].length_m * (L[b].mass_kg * L[b].com_m + L[b].length_m * out_b)
        self.impulser = impulser_kg
        self.m_base = spec.platform_mass_kg + spec.arm_mass_kg
        # Joint-stop damping from a damping ratio on the inertia the stop sees (about the joint).
        self.stop_c = np.array([2 * spec.joint_stop_zeta * np.sqrt(spec.joint_stop_k_N_m_rad * self.mu[i, i])
                                for i in range(n)])
        self.stopper_c = 2 * spec.stopper_zeta * np.sqrt(spec.stopper_k_N_m * self.m_base)

    def joint_torques(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """(..., N) joint torques: stops (one-sided spring-damper) and viscous friction."""
        sp = self.spec
        lo = np.array([l.q_min_rad for l in sp.links])
        hi = np.array([l.q_max_rad for l in sp.links])
        below = q < lo
        above = q > hi
        tau = -sp.joint_friction_N_m_s * qd
        # Spring-damper contact that pushes but never pulls (no stickiness on rebound).
        k = sp.joint_stop_k_N_m_rad
        tau = tau + np.where(below, np.maximum(0.0, k * (lo - q) - self.stop_c * qd), 0.0)
        tau = tau + np.where(above, np.minimum(0.0, -k * (q - hi) - self.stop_c * qd), 0.0)
        return tau

    def accelerations(self, s, sd, q, qd, mode: str):
        """Vectorised over leading axes: returns (sdd, qdd)."""
        q = np.atleast_2d(q)
        qd = np.atleast_2d(qd)
        s = np.atleast_1d(s)
        sd = np.atleast_1d(sd)
        n = self.n
        th = np.cumsum(q, axis=1)
        om = np.cumsum(qd, axis=1)
        diff = th[:, :, None] - th[:, None, :]
        mth = self.mu[None] * np.cos(diff)
        gvec = np.einsum("ab,kab,kb->ka", self.mu, np.sin(diff), om ** 2)
        tau_q = self.joint_torques(q, qd)
        tau_th = tau_q - np.concatenate([tau_q[:, 1:], np.zeros((len(q), 1))], axis=1)
        k = len(q)
        A = np.zeros((k, n + 1, n + 1))
        b = np.zeros((k, n + 1))
        A[:, 1:, 1:] = mth
        b[:, 1:] = tau_th - gvec
        if mode == "latched":
            A[:, 0, 0] = 1.0
            b[:, 0] = 0.0
        else:
            m_tot = self.m_base + (self.impulser if mode == "pulling" else 0.0)
            A[:, 0, 0] = m_tot
            coupling = -self.beta[None] * np.sin(th)
            A[:, 0, 1:] = coupling
            A[:, 1:, 0] = coupling
            f = -self.spec.rail_mu * self.m_base * G * np.tanh(sd / 0.01)
            if mode == "pulling":
                f = f + self.impulser * G
            pen = s - self.spec.pull_distance_m
            contact = np.maximum(0.0, self.spec.stopper_k_N_m * pen + self.stopper_c * sd)
            f = f - np.where(pen > 0, contact, 0.0)
            b[:, 0] = f + np.sum(self.beta[None] * np.cos(th) * om ** 2, axis=1)
        x = np.linalg.solve(A, b[..., None])[..., 0]
        sdd = x[:, 0]
        al = x[:, 1:]
        qdd = np.diff(np.concatenate([np.zeros((k, 1)), al], axis=1), axis=1)
        return sdd, qdd

    def rhs(self, mode):
        """Single-state right-hand side for the solver (the same equations as accelerations())."""
        n = self.n
        sp = self.spec
        lo = np.array([l.q_min_rad for l in sp.links])
        hi = np.array([l.q_max_rad for l in sp.links])
        k_stop = sp.joint_stop_k_N_m_rad
        m_tot = self.m_base + (self.impulser if mode == "pulling" else 0.0)
        A = np.zeros((n + 1, n + 1))
        b = np.zeros(n + 1)
        out = np.zeros(2 * n + 2)

        def f(t, y):
            s, q, sd, qd = y[0], y[1:1 + n], y[1 + n], y[2 + n:]
            th = np.cumsum(q)
            om = np.cumsum(qd)
            diff = th[:, None] - th[None, :]
            sdf = np.sin(diff)
            A[1:, 1:] = self.mu * np.cos(diff)
            gvec = (self.mu * sdf) @ (om * om)
            tau = -sp.joint_friction_N_m_s * qd
            tau += np.where(q < lo, np.maximum(0.0, k_stop * (lo - q) - self.stop_c * qd), 0.0)
            tau += np.where(q > hi, np.minimum(0.0, -k_stop * (q - hi) - self.stop_c * qd), 0.0)
            tau_th = tau.copy()
            tau_th[:-1] -= tau[1:]
            b[1:] = tau_th - gvec
            if mode == "latched":
                A[0, 0] = 1.0
                A[0, 1:] = A[1:, 0] = 0.0
                b[0] = 0.0
            else:
                A[0, 0] = m_tot
                A[0, 1:] = A[1:, 0] = -self.beta * np.sin(th)
                fx = -sp.rail_mu * self.m_base * G * np.tanh(sd / 0.01)
                if mode == "pulling":
                    fx += self.impulser * G
                pen = s - sp.pull_distance_m
                if pen > 0:
                    fx -= max(0.0, sp.stopper_k_N_m * pen + self.stopper_c * sd)
                b[0] = fx + np.sum(self.beta * np.cos(th) * om * om)
            x = np.linalg.solve(A, b)
            out[0] = sd
            out[1:1 + n] = qd
            out[1 + n] = x[0]
            out[2 + n:] = np.diff(np.concatenate([[0.0], x[1:]]))
            return out.copy()
        return f


def simulate_rig(spec: RigSpec, v_collision: float, rtol: float = 1e-8, atol: float = 1e-10,
                 max_step: float = 2e-3, out_rate_hz: float = 10_000.0) -> RigTruth:
    """Latched rest, pull, impact, swing. Returns the truth sampled at out_rate_hz."""
    dyn = _Dynamics(spec, spec.impulser_mass_for(v_collision))
    n = dyn.n
    y0 = np.zeros(2 * n + 2)
    y0[1:1 + n] = [l.q0_rad for l in spec.links]
    pieces = []
    # 1. latched rest
    r = solve_ivp(dyn.rhs("latched"), (0.0, spec.rest_s), y0, method="DOP853", rtol=rtol, atol=atol,
                  max_step=max_step, dense_output=True)
    pieces.append((0.0, spec.rest_s, r.sol, "latched"))
    # 2. pull until the platform reaches the stopper (the impulser lets go there)
    def hit(t, y):
        return y[0] - spec.pull_distance_m
    hit.terminal, hit.direction = True, 1
    r2 = solve_ivp(dyn.rhs("pulling"), (spec.rest_s, spec.rest_s + 10.0), r.y[:, -1], method="DOP853", rtol=rtol,
                   atol=atol, max_step=max_step, dense_output=True, events=hit)
    if r2.status != 1:
        raise RuntimeError("the platform never reached the stopper")
    t_impact = float(r2.t_events[0][0])
    v_c = float(r2.y_events[0][0][1 + n])
    pieces.append((spec.rest_s, t_impact, r2.sol, "pulling"))
    # 3. impact and swing
    r3 = solve_ivp(dyn.rhs("free"), (t_impact, t_impact + spec.after_impact_s), r2.y_events[0][0], method="DOP853",
                   rtol=rtol, atol=atol, max_step=max_step, dense_output=True)
    pieces.append((t_impact, t_impact + spec.after_impact_s, r3.sol, "free"))
    t_end = t_impact + spec.after_impact_s
    t = np.arange(0.0, t_end, 1.0 / out_rate_hz)
    truth = evaluate(pieces, dyn, t)
    return RigTruth(t=t, **truth, t_release=spec.rest_s, t_impact=t_impact, v_collision=v_c, spec=spec,
                    sol=(pieces, dyn))


def evaluate(pieces, dyn: _Dynamics, t: np.ndarray) -> dict[str, np.ndarray]:
    """State and accelerations at arbitrary times from the solver's dense output."""
    n = dyn.n
    s = np.zeros(len(t))
    sd = np.zeros(len(t))
    sdd = np.zeros(len(t))
    q = np.zeros((len(t), n))
    qd = np.zeros((len(t), n))
    qdd = np.zeros((len(t), n))
    for i, (t0, t1, sol, mode) in enumerate(pieces):
        sel = (t >= t0) & ((t < t1) if i < len(pieces) - 1 else (t <= t1 + 1e-12))
        if not sel.any():
            continue
        y = sol(t[sel])
        s[sel], q[sel], sd[sel], qd[sel] = y[0], y[1:1 + n].T, y[1 + n], y[2 + n:].T
        a_s, a_q = dyn.accelerations(s[sel], sd[sel], q[sel], qd[sel], mode)
        sdd[sel], qdd[sel] = a_s, a_q
    return dict(s=s, sd=sd, sdd=sdd, q=q, qd=qd, qdd=qdd)


def truth_at(truth: RigTruth, t: np.ndarray) -> dict[str, np.ndarray]:
    pieces, dyn = truth.sol
    return evaluate(pieces, dyn, np.clip(t, 0.0, truth.t[-1]))


def energy_terms(truth: RigTruth) -> dict[str, np.ndarray]:
    """Arm kinetic energy in the platform frame and the platform's kinetic energy (J)."""
    pieces, dyn = truth.sol
    th = truth.theta
    om = truth.omega
    diff = th[:, :, None] - th[:, None, :]
    ke_arm = 0.5 * np.einsum("ab,kab,ka,kb->k", dyn.mu, np.cos(diff), om, om)
    return dict(arm_rel=ke_arm, platform=0.5 * dyn.m_base * truth.sd ** 2)
