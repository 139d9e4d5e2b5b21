"""The section's model-based tracking law in torch, and the learned residual over it.

Computed torque along the paper's parabolic profile, aimed a little past phi_d so that it crosses
phi_d at t_d at a set speed (the printed profile arrives at rest, which a controller cannot latch
at a set time), from the phi0 measured at the episode's first step (docs/model.md section 3.10):

    u = [M(phi_r) (phiddot_r + Kp e + Kd e') + 1/2 M'(phi_r) phidot_r^2 + c_f(phi_r) phidot_r] / (2 + psi'(phi_r))

Kp = omega^2, Kd = 2 zeta omega, the reference terms at the middle of the coming control period
(the torque holds over all of it), the errors at its start, the rod masses nominal and the
friction the one the law assumes; clipped to [0, u_max].

It serves twice: as the classical baseline (envs.controllers.section_baselines.Tracking, told the friction or not)
and as the base of a learned controller (a case's `[tracking]` table): the actor's command
a in [0, 1] moves the normalized torque by `residual` (2a - 1) around the law's,

    u = u_max clip(u_law / u_max + residual (2 clip(a, 0, 1) - 1), 0, 1),

so an actor whose mean sits at 0.5 applies the law, and PPO learns only the correction.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from kernels.configfile import ConfigError, Field
from kernels.section import inertia_coefficients

TRACKING_SCHEMA = {
    # the residual's half-range in units of u_max; absent: the actor commands the torque itself
    "residual": Field(float, low=0.0, high=1.0, low_open=True, required=False, default=None),
    "friction_nms": Field(float, low=0.0, high=0.1, required=False, default=0.001),
    "omega_rad_s": Field(float, low=0.0, high=100.0, low_open=True, required=False, default=12.0),
    "zeta": Field(float, low=0.0, high=10.0, low_open=True, required=False, default=1.0),
    "v_latch_rad_s": Field(float, low=0.0, high=1.0, low_open=True, required=False, default=0.02),
}


@dataclass(frozen=True)
class TrackingSettings:
    """A `[tracking]` table: the law's gains and assumed friction, and the residual's range."""

    residual: float | None = None
    friction_nms: float = 0.001
    omega_rad_s: float = 12.0
    zeta: float = 1.0
    v_latch_rad_s: float = 0.02

    @property
    def enabled(self) -> bool:
        return self.residual is not None

    def as_dict(self) -> dict:
        return asdict(self)


def settings_from_table(table: dict | None, checked: dict, source: str) -> TrackingSettings:
    """The settings of a case's `[tracking]` table as written (`table`, None if absent) and as
    kernels.configfile.validate checked it (`checked`, defaults filled in)."""
    if table is None:
        return TrackingSettings()
    if checked["residual"] is None:
        raise ConfigError(f"{source}: [tracking] needs tracking.residual (the residual's half-range, in u_max)")
    return TrackingSettings(**checked)


def crossing_profile(phi0_rad: torch.Tensor, phi_d_rad: float, t_d_s: float, v_latch_rad_s: float):
    """(S, T) of phi_r(t) = phi0 + S (3 s^2 - 2 s^3), s = min(t/T, 1), crossing phi_d at t_d at
    `v_latch_rad_s`. With x = 1 - t_d/T the two conditions are S (1 - x)^2 (1 + 2x) = phi_d - phi0
    and 6 S (1 - x)^2 x / t_d = v, so x / (1 + 2x) = k = v t_d / (6 (phi_d - phi0)): x = k / (1 - 2k)."""
    span = phi_d_rad - phi0_rad.double()
    k = v_latch_rad_s * t_d_s / (6.0 * span)
    x = k / (1.0 - 2.0 * k)
    return span / ((1.0 - x) ** 2 * (1.0 + 2.0 * x)), t_d_s / (1.0 - x)


class TrackingLaw:
    """The law for a batch of envs (float64 throughout): `start` at an episode's first
    observation, `torque_nm` at every control step; `hinge_friction_nms` (envs, 3), top,
    diagonal, bottom, is the friction it assumes (set it to tell it the truth)."""

    def __init__(self, geometry, num_envs: int, settings: TrackingSettings, device="cpu"):
        g = geometry
        self.g, self.device = g, torch.device(device)
        self.kp, self.kd = settings.omega_rad_s**2, 2.0 * settings.zeta * settings.omega_rad_s
        self.v_latch = settings.v_latch_rad_s
        self.a, self.h = g.horizontal_half_m, g.height_m
        self.k_diag = g.diagonal_half_m**2 - g.height_m**2 / 4.0 - g.horizontal_half_m**2
        self.m_0, self.m_1, self.m_2 = inertia_coefficients(g)  # nominal rod masses
        f64 = dict(dtype=torch.float64, device=self.device)
        self.hinge_friction_nms = torch.full((num_envs, 3), settings.friction_nms, **f64)
        self.phi0 = torch.full((num_envs,), g.phi0_rad, **f64)
        self.amp, self.t_end = crossing_profile(self.phi0, g.phi_latch_rad, g.deploy_time_s, self.v_latch)

    def start(self, phi_rad: torch.Tensor, where: torch.Tensor | None = None) -> None:
        """Aim the profile from the measured phi (at rest), for every env or those in `where`."""
        phi0 = phi_rad.double()
        amp, t_end = crossing_profile(phi0, self.g.phi_latch_rad, self.g.deploy_time_s, self.v_latch)
        if where is None:
            self.phi0, self.amp, self.t_end = phi0, amp, t_end
        else:
            self.phi0 = torch.where(where, phi0, self.phi0)
            self.amp, self.t_end = torch.where(where, amp, self.amp), torch.where(where, t_end, self.t_end)

    def inertia_terms(self, phi: torch.Tensor):
        """M(phi), dM/dphi and dpsi/dphi: kernels/section.py's inertia_terms, term by term."""
        w = 2.0 * self.a * torch.sin(0.5 * phi)
        w1 = self.a * torch.cos(0.5 * phi)
        ww, w1w1 = w * w, w1 * w1
        g2 = self.k_diag + w1w1
        inv_g2 = 1.0 / g2
        r = ww * w1w1 * inv_g2
        m = self.m_0 + self.m_1 * w1w1 + self.m_2 * r
        dm = w * w1 * (self.m_2 * ((2.0 * w1w1 - 0.5 * ww) * inv_g2 + 0.5 * r * inv_g2) - 0.5 * self.m_1)
        dpsi = w * w1 / torch.sqrt((ww + self.h * self.h) * g2)
        return m, dm, dpsi

    def reference(self, t_s: torch.Tensor):
        """(phi_r, phidot_r, phiddot_r) at time t_s, float64."""
        s = torch.clamp(t_s / self.t_end, max=1.0)
        phi_r = self.phi0 + self.amp * (3.0 * s**2 - 2.0 * s**3)
        v_r = 6.0 * self.amp * s * (1.0 - s) / self.t_end
        a_r = torch.where(t_s < self.t_end, 6.0 * self.amp * (1.0 - 2.0 * s) / self.t_end**2, torch.zeros_like(s))
        return phi_r, v_r, a_r

    def torque_nm(self, phi_rad: torch.Tensor, phidot_rad_s: torch.Tensor, t_s: torch.Tensor) -> torch.Tensor:
        """The law's torque [N m] in [0, u_max], float64, for measured phi, phidot at time t_s."""
        t = t_s.double()
        phi_r, v_r, a_r = self.reference(t + 0.5 * self.g.control_dt_s)
        phi_now, v_now, _ = self.reference(t)
        m, dm, dpsi = self.inertia_terms(torch.clamp(phi_r, max=self.g.phi_latch_rad))
        c = self.hinge_friction_nms
        c_rate = c[:, 0] + c[:, 2] + c[:, 1] * dpsi * dpsi
        e, e_dot = phi_now - phi_rad.double(), v_now - phidot_rad_s.double()
        q = m * (a_r + self.kp * e + self.kd * e_dot) + 0.5 * dm * v_r * v_r + c_rate * v_r
        return torch.clamp(q / (2.0 + dpsi), 0.0, self.g.u_max_nm)


def residual_command(law_n: torch.Tensor, a: torch.Tensor, residual: float) -> torch.Tensor:
    """The normalized command applied: the law's u / u_max moved by residual (2 clip(a, 0, 1) - 1)."""
    return torch.clamp(law_n + residual * (2.0 * torch.clamp(a, 0.0, 1.0) - 1.0), 0.0, 1.0)
