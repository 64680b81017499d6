"""Configuration of the cascaded CBF shield: one frozen dataclass, validated at construction."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

MODES = ("cascaded", "fl_qp2", "decentralized")

# Discrete-time slack of the continuous-time CBF under zero-order hold at T_s = 0.02 s.
# Over one held sample h moves by T_s h_dot(t_k+) plus at most sup|h_ddot| T_s^2 / 2, so the
# sampled loop keeps h >= -sup|h_ddot| T_s / (2 alpha) instead of h >= 0 (about -0.19 m with the
# h_ddot measured on the campaigns: true but loose). The tolerances below rest on the measured worst
# cases of the 1,000-episode stress campaign (docs/safety_campaign.md, adversarial commands of
# 2-5 a_max): h >= -0.0147 and |dp| >= D_s - 0.0068 m, i.e. margins of about 1.4x and 1.5x.
BARRIER_TOLERANCE = 0.02  # [m] the barrier has units of distance
DISTANCE_TOLERANCE = 0.01  # [m] a pair closer than D_s - this (or an obstacle overlap beyond it) is a violation
BARRIERS = ("headway", "braking")
QP1_BOUNDS = ("none", "reachable", "scaled")


@dataclass(frozen=True)
class ShieldConfig:
    """Physical limits, barrier parameters and solver choice of the shield.

    Defaults are the paper's Fig. 4 values (tau = 0.8 s, D_s = 0.3 m, v_max = 1 m/s,
    a_max = 1 m/s^2, omega_max = 2 pi rad/s, T_s = 0.02 s).
    """

    safe_distance: float = 0.3
    """D_s, minimum centre-to-centre distance between two robots [m]."""
    headway: float = 0.8
    """tau, look-ahead (headway) time of the ZCBF (14) [s]."""
    v_max: float = 1.0
    """Speed limit |v| <= v_max [m/s]; reversing (v < 0) is allowed."""
    a_max: float = 1.0
    """Longitudinal acceleration limit |a| <= a_max [m/s^2]."""
    omega_max: float = 2 * math.pi
    """Turn-rate limit |omega| <= omega_max [rad/s]."""
    dt: float = 0.02
    """Sample period T_s of the zero-order-hold control loop [s]."""
    mode: str = "cascaded"
    """"cascaded" (QP1 -> FL -> QP2, the paper's controller), "fl_qp2" (FL of the nominal, then QP2), or
    "decentralized" (the cascade with one QP1 and QP2 per robot, each taking half of every pair row)."""
    communication_radius: float = 5.0
    """Decentralized mode: a robot sees the robots within this distance [m] (and every obstacle)."""
    barrier: str = "headway"
    """"headway" = h^II (14), the paper's ZCBF; "braking" = h^I (12), for comparison."""
    alpha: float = 1.0
    """Gain c of the extended class-K function alpha(h) = c h^p [1/s for p = 1]."""
    alpha_exponent: int = 1
    """Exponent p of alpha(h) = c h^p; a positive odd integer (Remark 1)."""
    H: tuple[float, float] = (1.0, 1.0)
    """Diagonal weight of QP2's cost on the [a, omega] deviation (17) [-]."""
    solver: str = "auto"
    """"auto" (daqp for small QPs, piqp (else clarabel) with sparse matrices for large ones, by measurement; see
    README "Speed") or any installed qpsolvers backend by name."""
    singular_speed: float = 0.05
    """Below this |v| [m/s] feedback linearization (10) is singular and (18)-(19) take over."""
    align_gain: float = 5.0
    """k_p of the heading alignment law (19) [1/s]."""
    align_tolerance: float = 0.1
    """Heading error [rad] under which the robot counts as aligned and may accelerate."""
    relax_penalty: float = 1e6
    """Weight of the squared slack in the relaxed QP, the first fallback rung [-]."""
    dense_below: int = 64
    """Swarms smaller than this use every pair; larger ones search neighbours with a k-d tree."""
    warm_start: bool = True
    """Start each call's QPs from the active sets of the shield's previous call (consecutive control steps of
    one swarm pose nearly the same QPs): the same optima in fewer daqp iterations. ``False``: every call is
    independent of the ones before. ``CascadedCBFShield.reset()`` forgets the sets (the envs call it on reset)."""
    qp1_bounds: str = "none"
    """What QP1 (16) may ask of a robot (mode "cascaded"). "none": the paper's QP1, the raw nominal and no bound;
    "reachable": QP1 keeps its answer in the robot's reachable Cartesian acceleration set of (11), p_ddot = a e +
    v omega e_perp with |a| <= a_max, |omega| <= omega_max (a rectangle a_max x max(omega_max |v|, a_max) in the
    heading frame), so its cost no longer grows with the command's size; "scaled": the nominal is scaled into that
    rectangle (direction kept), QP1 unbounded. "none" stays the default: with "reachable" the stress campaign's
    worst episode left the sampled-data tolerances (README "Limits"). See ``shields.mass_point`` and README "Speed"."""

    def __post_init__(self) -> None:
        positive = {
            "safe_distance": self.safe_distance,
            "headway": self.headway,
            "v_max": self.v_max,
            "a_max": self.a_max,
            "omega_max": self.omega_max,
            "dt": self.dt,
            "alpha": self.alpha,
            "singular_speed": self.singular_speed,
            "align_gain": self.align_gain,
            "align_tolerance": self.align_tolerance,
            "relax_penalty": self.relax_penalty,
            "communication_radius": self.communication_radius,
        }
        for name, value in positive.items():
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ValueError(f"ShieldConfig.{name} must be a number, got {value!r}")
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"ShieldConfig.{name} must be finite and > 0, got {value!r}")
        if self.mode not in MODES:
            raise ValueError(f"ShieldConfig.mode must be one of {MODES}, got {self.mode!r}")
        if self.barrier not in BARRIERS:
            raise ValueError(f"ShieldConfig.barrier must be one of {BARRIERS}, got {self.barrier!r}")
        p = self.alpha_exponent
        if not isinstance(p, int) or isinstance(p, bool) or p < 1 or p % 2 == 0:
            raise ValueError(f"ShieldConfig.alpha_exponent must be a positive odd integer, got {p!r}")
        if len(self.H) != 2 or not all(math.isfinite(w) and w > 0 for w in self.H):
            raise ValueError(f"ShieldConfig.H must be two finite positive weights, got {self.H!r}")
        if self.qp1_bounds not in QP1_BOUNDS:
            raise ValueError(f"ShieldConfig.qp1_bounds must be one of {QP1_BOUNDS}, got {self.qp1_bounds!r}")
        if not isinstance(self.warm_start, bool):
            raise ValueError(f"ShieldConfig.warm_start must be True or False, got {self.warm_start!r}")
        if not isinstance(self.dense_below, int) or self.dense_below < 2:
            raise ValueError(f"ShieldConfig.dense_below must be an integer >= 2, got {self.dense_below!r}")
        if self.align_tolerance >= math.pi / 2:
            raise ValueError("ShieldConfig.align_tolerance must be below pi/2 so an aligned robot moves forward")
        if self.singular_speed >= self.v_max:
            raise ValueError("ShieldConfig.singular_speed must be below v_max")
        if not isinstance(self.solver, str):
            raise ValueError(f"ShieldConfig.solver must be a qpsolvers backend name, got {self.solver!r}")
        import qpsolvers  # local: keeps config importable cheaply

        if self.solver != "auto" and self.solver not in qpsolvers.available_solvers:
            raise ValueError(
                f"ShieldConfig.solver {self.solver!r} is not an installed qpsolvers backend; "
                f"installed: {sorted(qpsolvers.available_solvers)}"
            )
        if self.headway < self.min_headway:
            warnings.warn(
                f"headway {self.headway} s < v_max / (2 a_max) = {self.min_headway} s: condition (13) fails, "
                "so h^II >= 0 no longer implies room to brake (Proposition 1)",
                stacklevel=3,
            )

    @property
    def min_headway(self) -> float:
        """v_max / (2 a_max), the smallest headway that satisfies condition (13) [s]."""
        return self.v_max / (2 * self.a_max)

    def alpha_fn(self, h):
        """alpha(h) = c h^p, an extended class-K function for odd p (Remark 1)."""
        return self.alpha * h**self.alpha_exponent if self.alpha_exponent != 1 else self.alpha * h
