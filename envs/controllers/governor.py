"""A model-based ring controller: each motor keeps its sections under the coast limit
(kernels.ring.symmetric; docs/model.md section 2.20), timed to latch at t_d.

Per control step, for each motor, over its free sections (their mean phi_m, rate phi'_m and
capstan factor f_m; kernels.ring.section_factors):
- the friction c: told (`friction_nms`, per ring), or estimated from the ring's own motion: the
  symmetric mode's equation over each step for the mean of the ring's free sections, solved by
  least squares over the deployment for c together with a scale s of the cable's drive (the real
  cable's capstan loss differs from the design's: taken for friction, a drive 1 % off moves the
  early estimate by 10 to 20 %), from weak priors c = prior_nms and s = 1; c includes the
  design's hinge dampers (kernels.ring.RingParams.hinge_damper_nms), known and added to both;
  the drive is the tension the motors applied (`applied`: a residual controller's is the
  governor's plus its own);
- the limit u(phi) of the friction c' = c (1 - friction_margin), for the ring's weaker hinges,
  built to latch at v_end; the time left riding it, R(phi_m); beta = R(phi_m) / (t_d - t) in
  [0, 1] (t_d less `lead_s`, for a cable whose latches spread about t_d); the target rate
  beta u(phi_m): on time where the limit allows it, as fast as it allows when late. Riding
  beta u is a pull-only motion: it takes the tension beta (1 - beta) c' c_f u / tau;
- each motor's own tension: that feed-forward plus a correction that would close `gain` of the
  rate error in one control period, I(phi_m) (target - phi'_m) gain / (dt tau f_m); with
  `section_guard` the rate error is at most the least margin of any of the motor's free sections
  under its own limit, min_k (u(phi_k) - phi'_k): a cable shared by sections of different
  hinge friction then holds back for the one running ahead instead of driving their mean;
- the tensions applied: the motors' mean (it drives the ring's common, symmetric mode), plus
  `differential` of each motor's difference from it (the differences move modes far lighter
  than the common one, which the full correction would overshoot: with 24 motors the ring then
  whips at 20-30 rad/s), plus sync_n_per_rad times the motor's lag behind the mean of all free
  sections (the hinges' friction scatter otherwise spreads the sections apart), clipped to
  [0, T_max].

Measured per design in docs/ring-designs.md (the runs: docs/results/ring-2026-12.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from kernels.ring.layout import motor_groups, section_factors
from kernels.ring.symmetric import coast_limit, symmetric_mode, time_to_latch

# the frictions the tables span [N m s]; an estimate is clamped into them
FRICTION_GRID_NMS = np.geomspace(1e-4, 1e-2, 41)


def masked_mean(x: torch.Tensor, mask: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """The mean of x where mask is true, over the last dimension (0 where none is)."""
    total = torch.where(mask, x, torch.zeros_like(x)).sum(dim=-1, keepdim=keepdim)
    return total / torch.clamp(mask.sum(dim=-1, keepdim=keepdim), min=1)


@dataclass(frozen=True)
class GovernorSettings:
    v_end_rad_s: float = 0.05  # the latch rate the limit is built for (margin under 0.1)
    gain: float = 0.5  # share of the rate error closed per control period
    prior_nms: float = 0.0005  # the estimate's start: low, so that the ring starts slow
    prior_weight: float = 0.01  # the start's weight, in (c_f phi')^2 [rad^2/s^2]: a tenth of a step's data
    drive_prior_weight: float = 1e-6  # the weight of s = 1, in (tau T)^2 [N^2 m^2]: a fraction of the first step's
    differential: float = 0.01  # share of each motor's own correction beyond the motors' mean
    friction_margin: float = 0.07  # the limit is built for the friction times 1 - this (the weakest hinges)
    sync_n_per_rad: float = 2.0  # added tension per rad of a motor's lag behind all free sections' mean
    section_guard: bool = False  # no section of a cable above its own limit (for several sections per motor)
    lead_s: float = 0.0  # the deployment aimed this much before t_d [s]

    def __post_init__(self):
        if not (math.isfinite(self.v_end_rad_s) and 0 < self.v_end_rad_s <= 1):
            raise ValueError(f"v_end_rad_s must lie in (0, 1], got {self.v_end_rad_s!r}")
        if not (math.isfinite(self.gain) and 0 < self.gain <= 2):
            raise ValueError(f"gain must lie in (0, 2], got {self.gain!r}")
        if not (math.isfinite(self.friction_margin) and 0 <= self.friction_margin < 1):
            raise ValueError(f"friction_margin must lie in [0, 1), got {self.friction_margin!r}")
        if not (math.isfinite(self.differential) and 0 <= self.differential <= 1):
            raise ValueError(f"differential must lie in [0, 1], got {self.differential!r}")
        if not (math.isfinite(self.prior_nms) and self.prior_nms > 0 and math.isfinite(self.prior_weight)):
            raise ValueError(f"prior_nms must be > 0, got {self.prior_nms!r}")
        if not self.prior_weight > 0:
            raise ValueError(f"prior_weight must be > 0, got {self.prior_weight!r}")
        if not (math.isfinite(self.drive_prior_weight) and self.drive_prior_weight > 0):
            raise ValueError(f"drive_prior_weight must be > 0, got {self.drive_prior_weight!r}")
        if not (math.isfinite(self.sync_n_per_rad) and 0 <= self.sync_n_per_rad <= 1000):
            raise ValueError(f"sync_n_per_rad must lie in [0, 1000], got {self.sync_n_per_rad!r}")
        if not isinstance(self.section_guard, bool):
            raise ValueError(f"section_guard must be true or false, got {self.section_guard!r}")
        if not (math.isfinite(self.lead_s) and 0 <= self.lead_s <= 5):
            raise ValueError(f"lead_s must lie in [0, 5] s, got {self.lead_s!r}")


class RingGovernor:
    """controller(obs, t_s) for envs.evaluate.run_episodes over rings of `params`' design: the
    motor commands T / T_max (rings, motors). t_s: the time since each ring's start (a scalar
    or (R,)); `reset(mask)` starts the masked rings afresh (an env's resets)."""

    def __init__(self, geometry, params, num_rings: int, settings=GovernorSettings(), friction_nms=None, device="cpu"):
        self.g, self.params, self.s = geometry, params, settings
        self.device = torch.device(device)
        t = lambda a: torch.as_tensor(a, dtype=torch.float64, device=self.device)  # noqa: E731
        # what brakes a hinge is its friction and the design's damper (kernels.ring.RingParams):
        # the friction told per ring (R,) plus the damper, or estimated from a prior plus the damper
        damper = params.hinge_damper_nms
        self.told = None if friction_nms is None else t(friction_nms).reshape(num_rings) + damper
        mode = symmetric_mode(geometry, params)
        limit = coast_limit(mode, FRICTION_GRID_NMS, settings.v_end_rad_s)  # (F, P)
        self.phi_grid, self.limit, self.time_left = t(mode.phi_rad), t(limit), t(time_to_latch(mode, limit))
        self.log_c_grid = t(np.log(FRICTION_GRID_NMS))
        self.inertia, self.dinertia = t(mode.inertia_kg_m2), t(mode.dinertia_kg_m2)
        self.friction_factor, self.torque_arm = t(mode.friction_factor), t(mode.torque_arm_m)
        self.groups = torch.as_tensor(motor_groups(params), device=self.device)  # (M, N)
        self.motor_of_section = self.groups.to(torch.int64).argmax(dim=0)  # (N,)
        self.factors = t(section_factors(params))  # (N,)
        self.n = params.sections
        self.dt = geometry.control_dt_s
        self.num_rings = r = num_rings
        # per ring: the least squares' sums for (s, c), X'X (R, 2, 2) and X'y (R, 2), and the free
        # sections' mean at the last step
        self.evidence = torch.empty((r, 2, 2), dtype=torch.float64, device=self.device)
        self.weighted = torch.empty((r, 2), dtype=torch.float64, device=self.device)
        self.last_phi = torch.zeros(r, dtype=torch.float64, device=self.device)
        self.last_rate = torch.zeros_like(self.last_phi)
        self.last_drive = torch.zeros_like(self.last_phi)  # the mean tension at those sections [N]
        self.last_free = torch.zeros((r, self.n), dtype=torch.bool, device=self.device)
        self.has_last = torch.zeros(r, dtype=torch.bool, device=self.device)
        # a drive whose tension is slew-limited (RingParams.tension_slew_n_per_s): the most it changes in
        # a control period [N], and what it applied in the last one and before it (R, M)
        slew = params.tension_slew_n_per_s
        self.slew_step_n = None if slew is None else slew * self.dt
        self.applied_n = torch.zeros((r, params.num_motors), dtype=torch.float64, device=self.device)
        self.applied_before_n = torch.zeros_like(self.applied_n)
        # the priors' sums a reset ring starts from (made once: the env resets every step)
        w_s, w_c = settings.drive_prior_weight, settings.prior_weight
        self.prior_evidence = t([[w_s, 0.0], [0.0, w_c]])
        self.prior_weighted = t([w_s, w_c * (settings.prior_nms + damper)])
        self.reset()

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Start the rings where `mask` (R,) is true afresh (all without one)."""
        m = torch.ones(self.num_rings, dtype=torch.bool, device=self.device) if mask is None else mask.to(self.device)
        # masked writes, not m-indexed ones: the same numbers, without reading m on the host
        self.evidence.copy_(torch.where(m[:, None, None], self.prior_evidence, self.evidence))
        self.weighted.copy_(torch.where(m[:, None], self.prior_weighted, self.weighted))
        self.has_last.masked_fill_(m, False)
        self.applied_n.masked_fill_(m.unsqueeze(-1), 0.0)

    def estimates(self) -> torch.Tensor:
        """(R, 2): each ring's drive scale s and friction c [N m s] from its motion so far."""
        # solve_ex: linalg.solve's result without its singularity check, which reads the GPU on the host
        # (the priors keep X'X positive definite)
        return torch.linalg.solve_ex(self.evidence, self.weighted)[0]

    def friction_estimate(self) -> torch.Tensor:
        if self.told is not None:
            return self.told
        return self.estimates()[:, 1]

    def _on_phi(self, phi: torch.Tensor):
        """Where phi (any shape) lies on the angle grid: the index k above it and the weight w of
        grid point k (what `_lerp` reads; found once for all the tables read at one phi)."""
        x = self.phi_grid
        k = torch.clamp(torch.searchsorted(x, phi.contiguous()), 1, len(x) - 1)
        w = torch.clamp((phi - x[k - 1]) / (x[k] - x[k - 1]), 0.0, 1.0)
        return k, w

    def _on_friction(self, c: torch.Tensor):
        """Where friction c lies on the friction grid, linear in log c: the index i and weight wc."""
        lc = torch.log(torch.clamp(c, FRICTION_GRID_NMS[0], FRICTION_GRID_NMS[-1]))
        grid = self.log_c_grid
        i = torch.clamp(torch.searchsorted(grid, lc.contiguous()), 1, len(grid) - 1)
        wc = (lc - grid[i - 1]) / (grid[i] - grid[i - 1])
        return i, wc

    @staticmethod
    def _lerp(table: torch.Tensor, at_phi) -> torch.Tensor:
        """A (P,) table at the angles `_on_phi` placed."""
        k, w = at_phi
        return table[k - 1] * (1 - w) + table[k] * w

    @staticmethod
    def _lerp2(table: torch.Tensor, at_friction, at_phi) -> torch.Tensor:
        """An (F, P) table at the frictions `_on_friction` and the angles `_on_phi` placed."""
        (i, wc), (k, w) = at_friction, at_phi

        def row(ii):
            return table[ii, k - 1] * (1 - w) + table[ii, k] * w

        return row(i - 1) * (1 - wc) + row(i) * wc

    def _observe(self, phi: torch.Tensor, rate: torch.Tensor, valid: torch.Tensor):
        """Per ring and motor, over the motor's free sections (`valid`, (R, M, N)): their mean
        phi, rate and capstan factor; whether any is free. (The slowest of them instead can be a
        section the closure holds at the fold stop: its motor then pulls with T_max and whips the
        others.)"""

        def mean(x):
            return masked_mean((x.unsqueeze(1) if x.dim() == 2 else x).expand_as(valid), valid)

        return mean(phi), mean(rate), mean(self.factors), valid.any(dim=-1)

    def _least_margin(self, phi, rate, valid, c_limit):
        """Per ring and motor (R, M): the least of its free sections' (`valid`) margins under their
        own limit at their own phi, u(phi_k) - phi'_k, for the ring's friction c_limit (R, 1) (inf
        where none is free)."""
        margin = self._lerp2(self.limit, self._on_friction(c_limit.expand_as(phi)), self._on_phi(phi)) - rate  # (R, N)
        per_motor = margin.unsqueeze(1).expand_as(valid)
        return torch.where(valid, per_motor, torch.full_like(per_motor, math.inf)).min(dim=-1).values

    def _learn(self, phi: torch.Tensor, rate: torch.Tensor, free: torch.Tensor) -> None:
        """Update each ring's estimates (drive scale, friction) from its last step: the symmetric
        mode's equation for the mean of its free sections (a section's own motion is not the
        mode's: the closure couples it to the others)."""
        count = free.sum(dim=-1)
        phi_m, rate_m = masked_mean(phi, free), masked_mean(rate, free)
        if self.told is None:
            mid, v = 0.5 * (self.last_phi + phi_m), 0.5 * (self.last_rate + rate_m)
            # s tau T - c c_f v = I v' + 1/2 I' v^2 over the step, T the mean tension at the free sections
            at_mid = self._on_phi(mid)
            drive = self._lerp(self.torque_arm, at_mid) * self.last_drive
            inertial = self._lerp(self.inertia, at_mid) * (rate_m - self.last_rate) / self.dt
            inertial = inertial + 0.5 * self._lerp(self.dinertia, at_mid) * v * v
            x = torch.stack([drive, -self._lerp(self.friction_factor, at_mid) * v], dim=-1)  # (R, 2)
            ok = self.has_last & (free == self.last_free).all(dim=-1) & (v > 1e-3) & (count >= 3)
            x = torch.where(ok.unsqueeze(-1), x, torch.zeros_like(x))
            self.evidence += x.unsqueeze(-1) * x.unsqueeze(-2)
            self.weighted += x * inertial.unsqueeze(-1)
        # in place: a captured step carries them to the next (as every state kept between steps)
        self.last_phi.copy_(phi_m)
        self.last_rate.copy_(rate_m)
        self.last_free.copy_(free)

    def __call__(self, obs, t_s) -> torch.Tensor:
        """From an env's observation (every section's [phi, phidot] first), as run_episodes calls it."""
        pairs = obs["policy"][:, : 2 * self.n].reshape(-1, self.n, 2)
        return self.command(pairs[..., 0], pairs[..., 1], t_s)

    def command(self, phi_rad: torch.Tensor, phidot_rad_s: torch.Tensor, t_s) -> torch.Tensor:
        """The motor commands T / T_max (R, M) for the rings' state (R, N) at t_s."""
        phi = phi_rad.to(device=self.device, dtype=torch.float64)
        rate = phidot_rad_s.to(device=self.device, dtype=torch.float64)
        t = torch.as_tensor(t_s, dtype=torch.float64, device=self.device).reshape(-1, 1)
        free = phi < self.g.phi_latch_rad - 1e-6
        self._learn(phi, rate, free)
        valid = free.unsqueeze(1) & self.groups.unsqueeze(0)  # (R, M, N): each motor's free sections
        phi_m, rate_m, factor_m, active = self._observe(phi, rate, valid)
        c = torch.clamp(self.friction_estimate(), min=FRICTION_GRID_NMS[0]).unsqueeze(-1).expand_as(phi_m)
        c_limit = c * (1.0 - self.s.friction_margin)
        at_m, at_c = self._on_phi(phi_m), self._on_friction(c_limit)
        u = self._lerp2(self.limit, at_c, at_m)
        left = self._lerp2(self.time_left, at_c, at_m)
        remaining = self.g.deploy_time_s - self.s.lead_s - t
        beta = torch.where(remaining > 0, torch.clamp(left / torch.clamp(remaining, min=1e-9), 0.0, 1.0), 1.0)
        error = beta * u - rate_m
        if self.s.section_guard:
            error = torch.minimum(error, self._least_margin(phi, rate, valid, c_limit[:, :1]))
        tau = self._lerp(self.torque_arm, at_m) * factor_m
        feed = beta * (1 - beta) * c_limit * self._lerp(self.friction_factor, at_m) * u / tau
        correct = self._lerp(self.inertia, at_m) * error * self.s.gain / (self.dt * tau)
        # the motors' mean drives the ring's common (symmetric) mode; the differences between
        # motors move modes far lighter than it, which the full correction would overshoot
        own = feed + correct
        common = masked_mean(own, active, keepdim=True)
        sync = self.s.sync_n_per_rad * (masked_mean(phi, free, keepdim=True) - phi_m)
        tension = torch.clamp(common + self.s.differential * (own - common) + sync, 0.0, self.params.tension_max_n)
        tension = torch.where(active, tension, torch.zeros_like(tension))
        if self.slew_step_n is not None:  # what the drive can apply this period, and commands no more
            self.applied_before_n.copy_(self.applied_n)
            tension = self._slew_limited(tension, self.applied_before_n)
            self.applied_n.copy_(tension)
        self._tension, self._command = tension, (tension / self.params.tension_max_n).to(torch.float32)
        self._drove(tension)
        self.has_last[:] = True
        return self._command

    def applied(self, command: torch.Tensor) -> None:
        """The motor commands T / T_max (R, M) the motors applied after the last `command`, which
        a residual controller moves: the estimate's next update reads the drive from them, else it
        takes the residual's tension for less friction, or more drive, than the ring has. Where a
        command is the governor's own, its tension stays the unrounded one."""
        command = command.to(self.device)
        own = command.to(torch.float32) == self._command
        tension = torch.where(own, self._tension, command.to(torch.float64) * self.params.tension_max_n)
        if self.slew_step_n is not None:  # a residual's command, as the slew-limited drive applies it
            tension = self._slew_limited(tension, self.applied_before_n)
            self.applied_n.copy_(tension)
        self._drove(tension)

    def _slew_limited(self, tension: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
        """The tension a slew-limited drive applies after `before` (kernels.ring's apply_tension)."""
        return torch.clamp(tension, before - self.slew_step_n, before + self.slew_step_n)

    def _drove(self, tension: torch.Tensor) -> None:
        at_sections = tension[:, self.motor_of_section] * self.factors  # (R, N)
        self.last_drive.copy_(masked_mean(at_sections, self.last_free))
