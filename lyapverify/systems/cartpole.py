"""DeepMind Control's cartpole swing-up as a batched torch system (paper §5, "Cartpole Swingup").

A reimplementation of ``dm_control.suite.cartpole`` (``swingup``), written from the suite's
MJCF model and MuJoCo's documented equations; it does not import MuJoCo. Model data
(``cartpole.xml`` and what MuJoCo compiles from it):

* cart: slide joint, mass 1, damping 5e-4, limited to [−1.8, 1.8] (soft limit,
  ``solreflimit = (0.08, 1)``, default ``solimp = (0.9, 0.95, 0.001, 0.5, 2)``);
* pole: hinge about +y, a capsule from (0,0,0) to (0,0,1) of radius 0.045 and mass 0.1:
  centre of mass at 0.5, inertia about it 0.00942459 (MuJoCo's capsule formula), damping 2e-6;
* motor on the slider, gear 10, control clipped to [−1, 1] (force ±10 N); gravity 9.81;
* ``timestep = 0.01`` with MuJoCo's RK4 integrator; the suite's control step is one
  physics step. ``action_repeat`` (default 8, the convention of PlaNet / TD-MPC for this
  task) holds each action for that many physics steps; set it to 1 for the raw suite.

Equations of motion, q = (x, θ), θ = 0 upright, pole centre of mass at (x + l sin θ, l cos θ)::

    [mc + mp      mp l cos θ ] [ẍ]   [10 u + mp l sin θ θ̇² − bx ẋ ]
    [mp l cos θ   I + mp l²  ] [θ̈] = [mp g l sin θ − bθ θ̇          ] + Jᵀ f_limit

``f_limit`` is MuJoCo's soft joint-limit force for one active constraint (exact for a single
constraint): ``f = max(0, (a_ref − J q̈₀) / (A + R))`` with ``A = J M⁻¹ Jᵀ``,
``R = (1 − d) / d · invweight0``, ``a_ref = −b J q̇ − k d · dist``, ``b = 2 / (d_max τ)``,
``k = 1 / (d_max² τ² ζ²)``. It only acts past the rails' ends.

The state is ``x = (x, θ, ẋ, θ̇)`` (θ not wrapped); the observation of §5 is
``(x, cos θ, sin θ, ẋ, θ̇)`` (:meth:`CartpoleSwingup.observe`), which is also dm_control's
``position`` + ``velocity`` observation. ``tests/test_rl_systems.py`` checks this module
against dm_control when it is installed.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import torch

from lyapverify.systems.base import System


def capsule_inertia(mass: float, radius: float, length: float) -> float:
    """Moment of inertia of a solid capsule about a transverse axis through its centre
    (MuJoCo's formula: a cylinder plus two hemispheres of the same density)."""
    sphere_mass = mass * 4 * radius / (4 * radius + 3 * length)
    cyl_mass = mass - sphere_mass
    inertia = cyl_mass * (3 * radius**2 + length**2) / 12
    inertia += (
        2 * sphere_mass * radius**2 / 5 + sphere_mass * length * (3 * radius + 2 * length) / 8
    )
    return inertia


def _power_sigmoid(x, mid: float, power: float, where):
    """MuJoCo's solimp interpolation on x ∈ [0, 1]; ``where`` is torch.where or np.where."""
    lo = x**power / mid ** (power - 1)
    hi = 1 - (1 - x) ** power / (1 - mid) ** (power - 1)
    return where(x <= mid, lo, hi)


class CartpoleSwingup(System):
    """``x: [B, 4] = (x, θ, ẋ, θ̇)``, ``u: [B, 1]`` in [−1, 1] (motor control)."""

    name: ClassVar[str] = "cartpole"
    state_names: ClassVar[tuple[str, ...]] = ("x", "theta", "x_dot", "theta_dot")
    control_names: ClassVar[tuple[str, ...]] = ("u",)
    obs_names: ClassVar[tuple[str, ...]] = ("x", "cos_theta", "sin_theta", "x_dot", "theta_dot")
    periodic: ClassVar[tuple[int, ...]] = (1,)
    defaults: ClassVar[dict] = {
        "cart_mass": 1.0,
        "pole_mass": 0.1,
        "pole_length": 1.0,  # the capsule's segment; centre of mass at half of it
        "pole_radius": 0.045,
        "gravity": 9.81,
        "cart_damping": 5e-4,
        "pole_damping": 2e-6,
        "gear": 10.0,
        "timestep": 0.01,
        "action_repeat": 8,
        "rail_limit": 1.8,
        "limit_timeconst": 0.08,
        "limit_dampratio": 1.0,
        "solimp": [0.9, 0.95, 0.001, 0.5, 2.0],
        # domain X for sampling test states (not a physical limit)
        "domain_x": 1.0,
        "domain_x_dot": 1.0,
        "domain_theta_dot": 3.0,
    }

    def __init__(self, params=None, *, where: str = "system.params"):
        super().__init__(params, where=where)
        p = self.params
        self.l_com = 0.5 * p["pole_length"]
        self.inertia = capsule_inertia(p["pole_mass"], p["pole_radius"], p["pole_length"])
        # invweight0 of the slider: (M⁻¹)₀₀ at q = 0 (MuJoCo's diagApprox for the limit)
        mc, mp, l = p["cart_mass"], p["pole_mass"], self.l_com
        m11, m12, m22 = mc + mp, mp * l, self.inertia + mp * l * l
        self.invweight0 = m22 / (m11 * m22 - m12 * m12)
        self.set_limits(
            x_eq=[0.0, 0.0, 0.0, 0.0],
            u_eq=[0.0],
            u_lower=[-1.0],
            u_upper=[1.0],
            domain_lower=[-p["domain_x"], -math.pi, -p["domain_x_dot"], -p["domain_theta_dot"]],
            domain_upper=[p["domain_x"], math.pi, p["domain_x_dot"], p["domain_theta_dot"]],
        )

    @property
    def obs_dim(self) -> int:
        return 5

    @property
    def dt(self) -> float:
        """Seconds per :meth:`step` (one control step)."""
        return self.params["timestep"] * int(self.params["action_repeat"])

    # -- dynamics ------------------------------------------------------------------------
    def _limit_force(self, pos, vel, acc0, minv00, xp):
        """Soft limit force along the slider for one side; all ``[B, 1]``.

        ``pos``: signed distance into the allowed range (negative = violated), ``vel``,
        ``acc0``: J q̇ and J q̈₀ of that constraint; ``minv00``: (M⁻¹)₀₀ = A.
        """
        p = self.params
        d0, dmax, width, mid, power = p["solimp"]
        tau = max(p["limit_timeconst"], 2 * p["timestep"])  # MuJoCo's refsafe clamp
        k = 1.0 / (dmax * dmax * tau * tau * p["limit_dampratio"] ** 2)
        b = 2.0 / (dmax * tau)
        r = xp.abs(pos) / width
        r = r * (r < 1) + 1.0 * (r >= 1)  # clip to [0, 1] the same way in numpy and torch
        where = np.where if xp is np else torch.where
        imp = d0 + _power_sigmoid(r, mid, power, where) * (dmax - d0)
        aref = -b * vel - k * imp * pos
        R = (1 - imp) / imp * self.invweight0
        f = (aref - acc0) / (minv00 + R)
        f = f * (f > 0) * (pos < 0)
        return f

    def accel(self, q, v, force, xp=torch):
        """Accelerations ``(ẍ, θ̈)`` at ``q = (x, θ)``, ``v = (ẋ, θ̇)``, motor ``force`` (N).

        Works on torch tensors (``xp=torch``) and numpy arrays (``xp=np``) of equal shapes.
        """
        p = self.params
        x, th = q
        xd, thd = v
        mc, mp, l, g = p["cart_mass"], p["pole_mass"], self.l_com, p["gravity"]
        s, c = xp.sin(th), xp.cos(th)
        m11 = mc + mp
        m12 = mp * l * c
        m22 = self.inertia + mp * l * l
        det = m11 * m22 - m12 * m12
        tau1 = force + mp * l * s * thd * thd - p["cart_damping"] * xd
        tau2 = mp * g * l * s - p["pole_damping"] * thd
        xdd = (m22 * tau1 - m12 * tau2) / det
        thdd = (m11 * tau2 - m12 * tau1) / det
        minv00, minv10 = m22 / det, -m12 / det
        lim = p["rail_limit"]
        # lower limit: dist = x + lim, J = +1; upper limit: dist = lim − x, J = −1
        f_lo = self._limit_force(x + lim, xd, xdd, minv00, xp)
        f_hi = self._limit_force(lim - x, -xd, -xdd, minv00, xp)
        fj = f_lo - f_hi  # generalized force on the slider
        return xdd + minv00 * fj, thdd + minv10 * fj

    def physics_step(self, x, force, xp=torch):
        """One RK4 step of ``timestep`` (MuJoCo's RK4). ``x``: tuple (x, θ, ẋ, θ̇)."""
        h = self.params["timestep"]
        q0, v0 = (x[0], x[1]), (x[2], x[3])

        def deriv(q, v):
            a = self.accel(q, v, force, xp)
            return v, a

        k1q, k1v = deriv(q0, v0)
        q = tuple(qi + 0.5 * h * di for qi, di in zip(q0, k1q, strict=True))
        v = tuple(vi + 0.5 * h * di for vi, di in zip(v0, k1v, strict=True))
        k2q, k2v = deriv(q, v)
        q = tuple(qi + 0.5 * h * di for qi, di in zip(q0, k2q, strict=True))
        v = tuple(vi + 0.5 * h * di for vi, di in zip(v0, k2v, strict=True))
        k3q, k3v = deriv(q, v)
        q = tuple(qi + h * di for qi, di in zip(q0, k3q, strict=True))
        v = tuple(vi + h * di for vi, di in zip(v0, k3v, strict=True))
        k4q, k4v = deriv(q, v)
        out = []
        for s0, a, b_, c, d in zip(
            (*q0, *v0),
            (*k1q, *k1v),
            (*k2q, *k2v),
            (*k3q, *k3v),
            (*k4q, *k4v),
            strict=True,
        ):
            out.append(s0 + h / 6.0 * (a + 2 * b_ + 2 * c + d))
        return tuple(out)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``x: [B, 4]``, ``u: [B, 1]`` -> ``x_next: [B, 4]`` after ``action_repeat`` physics steps."""
        force = self.params["gear"] * torch.clamp(u, -1.0, 1.0)
        s = tuple(x[:, i : i + 1] for i in range(4))
        for _ in range(int(self.params["action_repeat"])):
            s = self.physics_step(s, force)
        return torch.cat(s, dim=1)

    def step_numpy(self, x: np.ndarray, u: float, repeat: int | None = None) -> np.ndarray:
        """One control step of a single state ``x: [4]`` in numpy float64 (for the Gymnasium env)."""
        force = self.params["gear"] * float(np.clip(u, -1.0, 1.0))
        s = tuple(np.float64(v) for v in x)
        n = int(self.params["action_repeat"]) if repeat is None else repeat
        for _ in range(n):
            s = self.physics_step(s, force, xp=np)
        return np.asarray(s, dtype=np.float64)

    def observe(self, x: torch.Tensor) -> torch.Tensor:
        """``x: [B, 4]`` -> ``obs: [B, 5] = (x, cos θ, sin θ, ẋ, θ̇)`` (§5's representation)."""
        th = x[:, 1:2]
        return torch.cat([x[:, 0:1], torch.cos(th), torch.sin(th), x[:, 2:4]], dim=1)

    def wrap(self, x: torch.Tensor) -> torch.Tensor:
        """The same state with θ wrapped into [−π, π)."""
        th = torch.remainder(x[:, 1:2] + math.pi, 2 * math.pi) - math.pi
        return torch.cat([x[:, 0:1], th, x[:, 2:4]], dim=1)


# -- dm_control's reward (suite/utils/rewards.py semantics, reimplemented) ---------------
def _tolerance_zero(x: float, margin: float, sigmoid: str, value_at_margin: float) -> float:
    """``rewards.tolerance(x, bounds=(0, 0), margin, sigmoid, value_at_margin)``."""
    if x == 0.0:
        return 1.0
    d = abs(x) / margin
    if sigmoid == "gaussian":
        scale = math.sqrt(-2 * math.log(value_at_margin))
        return math.exp(-0.5 * (d * scale) ** 2)
    if sigmoid == "quadratic":
        scale = math.sqrt(1 - value_at_margin)
        y = d * scale
        return 1 - y * y if abs(y) < 1 else 0.0
    raise ValueError(sigmoid)


def swingup_reward(state: np.ndarray, u: float) -> float:
    """dm_control's smooth swing-up reward for one physics step ending in ``state``."""
    x, th, _, thd = (float(v) for v in state)
    upright = (math.cos(th) + 1) / 2
    centered = (1 + _tolerance_zero(x, 2.0, "gaussian", 0.1)) / 2
    small_control = (4 + _tolerance_zero(float(u), 1.0, "quadratic", 0.0)) / 5
    small_velocity = (1 + _tolerance_zero(thd, 5.0, "gaussian", 0.1)) / 2
    return upright * small_control * small_velocity * centered
