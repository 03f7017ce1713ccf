"""The towing-kite model of paper §V, eq. (11a)–(11h) and (13), defined once in CasADi.

Every numeric use (plant, EKF, NMPC, C code generation) derives from the symbolic functions built here.

States ``x = [theta, phi, psi]`` [rad]: zenith angle, azimuth angle and kite orientation.
Input ``u`` [-]: the steering deflection command ũ (Table I lists it in N; its scale is what matters).
Parameters: glide ratio ``E0`` [-] and wind speed ``v0`` [m/s].
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class KiteParameters:
    """Known constants of the kite (Table I; area and tether length as in docs/design.md).

    Attributes
    ----------
    area : float
        Kite area A [m²].
    tether_length : float
        Tether length L_T [m].
    c_tilde : float
        Steering correction coefficient c̃ of eq. (11f) [-].
    beta : float
        Angle β between boat orientation and wind direction [rad].
    rho : float
        Air density ρ [kg/m³].
    h_min : float
        Minimum admissible kite height [m], eq. (13).
    u_max : float
        Input bound, ``|u| <= u_max``.
    """

    area: float = 300.0
    tether_length: float = 400.0
    c_tilde: float = 0.028
    beta: float = 0.0
    rho: float = 1.0
    h_min: float = 100.0
    u_max: float = 10.0

    def __post_init__(self) -> None:
        for name in ("area", "tether_length", "rho", "u_max"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"KiteParameters.{name} must be positive, got {value!r}")


#: Bounds of the kite states used by the NMPC [rad] (ψ in [-π, π], see docs/design.md).
STATE_LOWER = np.array([0.0, -np.pi / 2, -np.pi])
STATE_UPPER = np.array([np.pi / 2, np.pi / 2, np.pi])
N_X = 3


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap an angle into [-π, π) [rad]."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


class KiteModel:
    """Symbolic kite dynamics, thrust and height as named ``ca.Function`` objects.

    Parameters
    ----------
    params : KiteParameters
        Known constants.

    Notes
    -----
    ``ode(x, u, E0, v0) -> xdot`` [rad/s], ``thrust(x, u, E0, v0) -> T_F`` [N],
    ``height(x) -> h`` [m]. All are SX functions so that they can be embedded and code-generated.
    """

    def __init__(self, params: KiteParameters | None = None) -> None:
        self.params = params or KiteParameters()

    @cached_property
    def _symbols(self) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        return ca.SX.sym("x", N_X), ca.SX.sym("u"), ca.SX.sym("E0"), ca.SX.sym("v0")

    def glide_ratio(self, u: ca.SX, E0: ca.SX) -> ca.SX:
        """E = E0 - c̃ u², eq. (11f)."""
        return E0 - self.params.c_tilde * u**2

    @cached_property
    def ode(self) -> ca.Function:
        """Right-hand side of eq. (11a)–(11c).

        With ``v_a = v0 E cos θ`` the paper writes θ̇ = v_a/L (cos ψ − tan θ / E), φ̇ = −v_a/(L sin θ) sin ψ and
        ψ̇ = v_a/L u + φ̇ cos θ. Here ``v_a/L`` is one product ``w = (v0/L) E cos θ`` and ``v_a tan θ/(L E)`` is its
        exact simplification ``(v0/L) sin θ``: the same equations without tan and with one division (by sin θ)
        where the paper's form has four. Divisions cost several multiplications in the NMPC's derivatives (the
        Hessian of an RK4 step: 154 → 63 of them) and far more in the firmware's soft floats
        (docs/measurements.md#2026-12-22-under-3-ms-a-solve).
        """
        x, u, E0, v0 = self._symbols
        theta, psi = x[0], x[2]  # φ does not enter the right-hand side
        v0_over_L = v0 * (1.0 / self.params.tether_length)
        E = self.glide_ratio(u, E0)
        cos_theta, sin_theta = ca.cos(theta), ca.sin(theta)
        w = v0_over_L * E * cos_theta  # v_a / L [1/s]
        theta_dot = w * ca.cos(psi) - v0_over_L * sin_theta
        phi_dot = -w / sin_theta * ca.sin(psi)
        psi_dot = w * u + phi_dot * cos_theta
        return ca.Function(
            "kite_ode", [x, u, E0, v0], [ca.vertcat(theta_dot, phi_dot, psi_dot)],
            ["x", "u", "E0", "v0"], ["xdot"],
        )

    @cached_property
    def thrust(self) -> ca.Function:
        """Tether thrust T_F of eq. (11g)–(11h) [N]."""
        x, u, E0, v0 = self._symbols
        theta, phi = x[0], x[1]
        p = self.params
        E = self.glide_ratio(u, E0)
        p_d = p.rho * v0**2 / 2.0
        t_f = (
            p_d * p.area * ca.cos(theta) ** 2 * (E + 1.0) * ca.sqrt(E**2 + 1.0)
            * (ca.cos(theta) * ca.cos(p.beta) + ca.sin(theta) * ca.sin(p.beta) * ca.sin(phi))
        )
        return ca.Function("kite_thrust", [x, u, E0, v0], [t_f], ["x", "u", "E0", "v0"], ["T_F"])

    @cached_property
    def height(self) -> ca.Function:
        """Kite height h = L_T sin θ cos φ, eq. (13) [m]."""
        x = self._symbols[0]
        h = self.params.tether_length * ca.sin(x[0]) * ca.cos(x[1])
        return ca.Function("kite_height", [x], [h], ["x"], ["h"])

    def rk4_step(self, dt: float, substeps: int, name: str = "kite_rk4") -> ca.Function:
        """Explicit RK4 over ``dt`` [s] with ``substeps`` equal substeps, input and parameters held.

        Returns ``F(x, u, E0, v0) -> x_next``.
        """
        if dt <= 0 or substeps < 1:
            raise ValueError(f"rk4_step needs dt > 0 and substeps >= 1, got dt={dt!r}, substeps={substeps!r}")
        x, u, E0, v0 = self._symbols
        h = dt / substeps
        xk = x
        for _ in range(substeps):
            k1 = self.ode(xk, u, E0, v0)
            k2 = self.ode(xk + h / 2 * k1, u, E0, v0)
            k3 = self.ode(xk + h / 2 * k2, u, E0, v0)
            k4 = self.ode(xk + h * k3, u, E0, v0)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function(name, [x, u, E0, v0], [xk], ["x", "u", "E0", "v0"], ["x_next"])
