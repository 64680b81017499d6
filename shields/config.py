"""Configuration of the cascaded CBF shield: one frozen dataclass, validated at construction."""

from __future__ import annotations

import math
import numbers
import warnings
from dataclasses import dataclass

import numpy as np

MODES = ("cascaded", "fl_qp2", "decentralized")

# The sampled-data rows (shields/sampled.py, docs/sampled_data.md) keep h >= 0 between samples, and so
# |dp| >= D_s, by construction whenever QP2 solves exactly: the only slack left is the QP backend's
# feasibility tolerance (1e-6 on each row's value, relative to 1 + |c|), which moves h by at most
# T_s times that over one period. These are the bounds a check of "no collision" may allow for it.
BARRIER_TOLERANCE = 1e-6  # [m] the barrier has units of distance
DISTANCE_TOLERANCE = 1e-6  # [m] a pair closer than D_s - this (or an obstacle overlap beyond it) is a violation
BARRIERS = ("headway", "braking")
# The physical domain the shield accepts, so that no float arithmetic of its rows and QPs can
# overflow: |entry| <= MAX_MAGNITUDE for states, commands and obstacles (1e9 m is 2.6 times the
# distance to the Moon, 1e9 m/s three times the speed of light), every positive ShieldConfig number in
# [1 / MAX_MAGNITUDE, MAX_MAGNITUDE], alpha_exponent <= MAX_ALPHA_EXPONENT. Squares and products of a few
# such numbers stay far below float overflow (1.8e308).
MAX_MAGNITUDE = 1e9
MAX_ALPHA_EXPONENT = 9


def real_number(value) -> float | None:
    """``value`` as a float if it is a real number (Python's or numpy's int or float, not a bool), else None.

    An int beyond the float range becomes +-inf, so the caller's finiteness test rejects it.
    """
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        return None
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def real_array(name: str, value):
    """``value`` as a numpy array of real numbers, or a ValueError naming ``name`` (ragged, words, complex, None).

    The one check of "numeric input" that the shield and the envs share.
    """
    try:
        array = np.asarray(value)
    except ValueError as err:  # ragged nested lists
        raise ValueError(f"{name} must be a rectangular numeric array: {err}") from None
    if array.dtype.kind not in "biuf":  # words, complex (its imaginary part would be dropped), objects
        if array.dtype.kind == "O":
            try:
                return np.asarray(array, dtype=float)
            except (TypeError, ValueError):
                pass
        raise ValueError(f"{name} must be an array of real numbers, got dtype {array.dtype}: {value!r:.80}")
    return array


def _caller_level() -> int:
    """``stacklevel`` of the first frame outside this module and ``dataclasses`` (the generated __init__,
    ``replace``): a warning then points at the user's line, however the config was built."""
    import dataclasses
    import sys

    level, frame = 2, sys._getframe(2)  # 1: __post_init__, 2: its caller
    while frame is not None and (
        frame.f_code.co_filename in (__file__, dataclasses.__file__) or frame.f_code.co_filename.startswith("<")
    ):
        frame, level = frame.f_back, level + 1
    return level


QP1_BOUNDS = ("none", "reachable", "scaled")


@dataclass(frozen=True)
class ShieldConfig:
    """Physical limits, barrier parameters and solver choice of the shield.

    Defaults are the paper's Fig. 4 values (tau = 0.8 s, D_s = 0.3 m, v_max = 1 m/s,
    a_max = 1 m/s^2, omega_max = 2 pi rad/s, T_s = 0.02 s). Fields and units (each field's own
    docstring, in the source, says more):

    ====================  =========  ==================================================================
    field                 unit       meaning
    ====================  =========  ==================================================================
    safe_distance         m          D_s, minimum centre-to-centre distance of two robots
    headway               s          tau of the headway ZCBF (14)
    v_max                 m/s        speed limit |v| (reversing allowed)
    a_max                 m/s^2      longitudinal acceleration limit |a|
    omega_max             rad/s      turn-rate limit |omega|
    dt                    s          sample period T_s of the zero-order-hold loop
    mode                  -          "cascaded", "fl_qp2" or "decentralized"
    communication_radius  m          decentralized: what a robot sees (>= ``min_communication_radius``)
    barrier               -          "headway" (14) or "braking" (12)
    alpha                 1/s (p=1)  gain c of alpha(h) = c h^p
    alpha_exponent        -          p, a positive odd integer
    H                     -          QP2's weights on the [a, omega] deviation (17)
    solver                -          "auto" or a qpsolvers backend
    singular_speed        m/s        below it, (18)-(19) replace the singular FL (10)
    align_gain            1/s        k_p of the alignment law (19)
    align_tolerance       rad        heading error counted as aligned
    relax_penalty         -          weight of the squared slack of the relaxed rung
    dense_below           robots     smaller swarms use every pair; larger ones a k-d tree
    warm_start            -          start each call's QPs from the previous call's active sets
    sampled_data          -          rows that hold between samples (``shields.sampled``)
    disturbance_bound     m/s, m/s^2, rad/s   |w| on [x_dot, y_dot, v_dot, phi_dot] the rows cover
    qp1_bounds            -          "reachable" (default), "none" (paper) or "scaled" (``shields.mass_point``)
    ====================  =========  ==================================================================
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
    sampled_data: bool = True
    """Rows that hold between samples (``shields.sampled``, docs/sampled_data.md): each row, kept at t_k, keeps
    h >= 0 until t_k + dt under zero-order hold for every input in the box. ``False``: the paper's continuous-time
    rows h_dot + alpha(h) >= 0 at the samples only (h can dip below 0 between them)."""
    disturbance_bound: float | tuple[float, float, float, float] = 0.0
    """Declared bound of an additive disturbance w on x_dot (Remark 5), |w| <= [w_x, w_y (m/s), w_v (m/s^2),
    w_phi (rad/s)] componentwise; one number applies to all four. The sampled-data rows then also cover it."""
    qp1_bounds: str = "reachable"
    """What QP1 (16) may ask of a robot (mode "cascaded"). "none": the paper's QP1, the raw nominal and no bound;
    "reachable": QP1 keeps its answer in the robot's reachable Cartesian acceleration set of (11), p_ddot = a e +
    v omega e_perp with |a| <= a_max, |omega| <= omega_max (a rectangle a_max x max(omega_max |v|, a_max) in the
    heading frame), so its cost no longer grows with the command's size; "scaled": the nominal is scaled into that
    rectangle (direction kept), QP1 unbounded. "reachable" is the default: it bounds the shield's cost by the
    crowd instead of the command, and on the sampled-data rows its 1,000-episode stress campaign is as clean as
    the paper's QP1's (README "Safety evidence"). See ``shields.mass_point`` and README "Speed"."""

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
            number = real_number(value)
            if number is None:
                raise ValueError(f"ShieldConfig.{name} must be a number, got {value!r:.80}")
            if not math.isfinite(number) or number <= 0:
                raise ValueError(f"ShieldConfig.{name} must be finite and > 0, got {value!r:.80}")
            if not 1 / MAX_MAGNITUDE <= number <= MAX_MAGNITUDE:
                raise ValueError(
                    f"ShieldConfig.{name} must be within [{1 / MAX_MAGNITUDE:g}, {MAX_MAGNITUDE:g}] (the shield's "
                    f"domain, see README 'Bad input'), got {value!r}"
                )
        for name, choices in (("mode", MODES), ("barrier", BARRIERS)):
            value = getattr(self, name)
            if not isinstance(value, str) or value not in choices:
                raise ValueError(f"ShieldConfig.{name} must be one of {choices}, got {value!r}")
        p = self.alpha_exponent
        if not isinstance(p, int) or isinstance(p, bool) or p < 1 or p % 2 == 0 or p > MAX_ALPHA_EXPONENT:
            raise ValueError(
                f"ShieldConfig.alpha_exponent must be a positive odd integer <= {MAX_ALPHA_EXPONENT}, got {p!r:.80}"
            )
        H = tuple(self.H) if isinstance(self.H, (tuple, list)) or hasattr(self.H, "__array__") else None
        if (
            H is None
            or len(H) != 2
            or not all((w := real_number(v)) is not None and 1 / MAX_MAGNITUDE <= w <= MAX_MAGNITUDE for v in H)
        ):
            raise ValueError(
                f"ShieldConfig.H must be two finite positive weights within "
                f"[{1 / MAX_MAGNITUDE:g}, {MAX_MAGNITUDE:g}], got {self.H!r:.80}"
            )
        object.__setattr__(self, "H", tuple(float(w) for w in H))  # a copy: the caller's list stays theirs
        if not isinstance(self.qp1_bounds, str) or self.qp1_bounds not in QP1_BOUNDS:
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
        if not isinstance(self.sampled_data, bool):
            raise ValueError(f"ShieldConfig.sampled_data must be True or False, got {self.sampled_data!r}")
        bound = self.disturbance_bound
        bound = (bound,) * 4 if real_number(bound) is not None else bound
        values = [real_number(w) for w in bound] if isinstance(bound, (tuple, list)) else None
        if values is None or len(values) != 4 or not all(w is not None and 0 <= w <= MAX_MAGNITUDE for w in values):
            raise ValueError(
                f"ShieldConfig.disturbance_bound must be one or four numbers in [0, {MAX_MAGNITUDE:g}] "
                f"[w_x, w_y, w_v, w_phi], got {self.disturbance_bound!r:.80}"
            )
        bound = values
        object.__setattr__(self, "disturbance_bound", tuple(float(w) for w in bound))
        if self.mode == "decentralized" and self.communication_radius < self.min_communication_radius:
            raise ValueError(
                f"ShieldConfig.communication_radius {self.communication_radius!r} m cannot keep pairs safe: a pair "
                f"first seen at that distance can already have h < 0; the minimum for these limits is "
                f"{self.min_communication_radius:.4g} m (docs/sampled_data.md)"
            )
        if self.headway < self.min_headway:
            warnings.warn(
                f"headway {self.headway} s < v_max / (2 a_max) = {self.min_headway} s: condition (13) fails, "
                "so h^II >= 0 no longer implies room to brake (Proposition 1)",
                stacklevel=_caller_level(),
            )

    @property
    def disturbance(self) -> tuple[float, float, float, float]:
        """``disturbance_bound`` as four numbers [w_x, w_y, w_v, w_phi]."""
        return self.disturbance_bound  # normalised to a 4-tuple in __post_init__

    @property
    def min_communication_radius(self) -> float:
        """Smallest ``communication_radius`` [m] at which a pair first seen has h >= tau |w_p| (docs/sampled_data.md).

        Between the last sample a pair was out of sight (|dp| > R) and the first it is seen, the gap
        shrinks by at most 2 (V + |w_p|) dt, and h >= |dp| - D_s - 2 tau V, with V = v_max + w_v dt the
        largest speed the box and the disturbance allow.
        """
        wx, wy, wv, _ = self.disturbance
        w_pos = math.hypot(wx, wy)
        speed = self.v_max + wv * self.dt
        return self.safe_distance + 2 * self.headway * speed + 2 * (speed + w_pos) * self.dt + 2 * self.headway * w_pos

    @property
    def min_headway(self) -> float:
        """v_max / (2 a_max), the smallest headway that satisfies condition (13) [s]."""
        return self.v_max / (2 * self.a_max)

    def alpha_fn(self, h):
        """alpha(h) = c h^p, an extended class-K function for odd p (Remark 1)."""
        return self.alpha * h**self.alpha_exponent if self.alpha_exponent != 1 else self.alpha * h
