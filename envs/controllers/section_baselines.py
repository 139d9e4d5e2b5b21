"""Classical baselines for the section, as controllers of the robustness evaluation.

A controller maps the measured observation, a batch [n, 3] = (phi_rad, phidot_rad_s, t_s), to
the hinge torque it asks for [N m], shape [n]; one with a `reset(env)` method is given the env
before the episode (envs.evaluate.evaluate_draws). Three baselines and the learned policy:

- `OpenLoop`: a torque schedule on the 0.05 s control grid that ignores the sensors;
  `optimize_open_loop()` finds, for the nominal section, the one that latches at 10 s at a given
  latch velocity with the least sum of squared torques (scipy SLSQP, torques in [0, u_max], the
  latch time and velocity equality constraints). The lowest latch velocity has no minimum (any
  creep speed can be held against the friction with a positive torque):
  `lowest_latch_velocity()` walks the target down to show it.
- `Tracking`: the paper's parabolic profile, tracked by computed torque (envs.controllers.tracking's law:
  feedforward from the model's inverse dynamics, M(phi_r) phiddot_r + 1/2 M'(phi_r) phidot_r^2 +
  friction, over (2 + psi'), plus PD feedback scaled by the same inertia). `friction="true"` is
  told each draw's hinge frictions (tracking-true), a number is the friction it assumes
  (tracking-nominal: the case's 0.001 N m s). Its model's rod masses are the nominal ones.
- `PolicyController`: an exported policy (u = u_max clip(a, 0, 1)).

`python3 -m train.commands.open_loop optimize` writes the optimized schedule (`t_s,torque_nm`,
the format of `truss-rollout --torque-csv`); `truss-eval --baseline open-loop` reads it.

Warp, torch and the kernels are imported where used (truss-eval refuses a bad --baseline before they load).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from kernels.configfile import ASSETS_DIR, ConfigError

OPEN_LOOP_FILE = ASSETS_DIR / "baselines" / "open_loop_nominal.csv"
BASELINES = ("open-loop", "tracking-true", "tracking-nominal")
NOMINAL_FRICTION_NMS = 0.001  # the case-3 friction the nominal tracking controller assumes


class PolicyController:
    """An exported policy (TorchScript) as a controller; `inputs` are policy.json's input names."""

    def __init__(self, module, inputs, u_max_nm: float):
        names = ("phi_rad", "phidot_rad_s", "t_s")
        self.columns = [names.index(k) for k in inputs]
        self.module, self.u_max_nm = module, u_max_nm

    def __call__(self, obs):
        import torch

        a = self.module(obs[:, self.columns]).reshape(-1)
        return self.u_max_nm * torch.clamp(a, 0.0, 1.0)


class OpenLoop:
    """torque_nm[k] during control period k (from t = k dt), zero after the schedule ends."""

    def __init__(self, torque_nm, control_dt_s: float):
        import torch

        self.torque = torch.as_tensor(np.asarray(torque_nm, dtype=np.float64), dtype=torch.float32)
        self.dt = control_dt_s

    def __call__(self, obs):
        import torch

        k = torch.round(obs[:, 2] / self.dt).long().cpu()
        inside = k < self.torque.shape[0]
        u = torch.where(inside, self.torque[k.clamp(max=self.torque.shape[0] - 1)], torch.zeros(()))
        return u.to(obs.device)


SCHEDULE_HEADER = ("t_s", "torque_nm")


def read_schedule(path: str | Path, geometry=None) -> np.ndarray:
    """The torques of a `t_s,torque_nm` CSV, one row per control period of `geometry` (default
    section.toml's) from t = 0, as train.commands.open_loop writes it. ConfigError naming the file
    (and the line) for anything else: another header, a row off the control grid, a value that
    is not a plain finite number, a torque below 0 or above the integrator's bound
    (kernels.bounds.max_torque_nm). A UTF-8 byte-order mark is accepted."""
    import csv
    import math

    from kernels.bounds import MAX_TORQUE_U_MAX, max_torque_nm
    from kernels.geometry import load_section

    path = Path(path)
    geometry = geometry or load_section()
    if not path.is_file():
        raise ConfigError(f"open-loop schedule not found: {path}")
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = [r for r in csv.reader(f) if any(c.strip() for c in r)]
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not a readable CSV (not UTF-8 text: byte {err.start})") from None
    except (csv.Error, OSError) as err:
        raise ConfigError(f"{path}: not a readable CSV ({err})") from None
    if not rows or tuple(c.strip() for c in rows[0]) != SCHEDULE_HEADER:
        got = ",".join(rows[0]) if rows else "an empty file"
        raise ConfigError(f"{path}: header must be {','.join(SCHEDULE_HEADER)}, got {got!r}")
    if len(rows) < 2:
        raise ConfigError(f"{path}: no data rows after the header")
    dt, limit = geometry.control_dt_s, max_torque_nm(geometry)
    torque = []
    for line, row in enumerate(rows[1:], start=2):
        cells = [c.strip() for c in row]
        try:  # float() alone takes "0_002" (digit grouping) as 2.0: a plain decimal only
            if len(cells) != 2 or any("_" in c for c in cells):
                raise ValueError
            t, u = float(cells[0]), float(cells[1])
        except ValueError:
            raise ConfigError(
                f"{path}: line {line}: expected two numbers t_s,torque_nm, got {','.join(row)!r}"
            ) from None
        if not (math.isfinite(t) and math.isfinite(u)):
            raise ConfigError(f"{path}: line {line}: values must be finite, got {','.join(row)!r}")
        k = line - 2
        if abs(t - k * dt) > 1e-6:
            raise ConfigError(
                f"{path}: line {line}: t_s must be {k * dt:.6g} (one row per {dt:g} s control period from 0), got {t!r}"
            )
        if not 0.0 <= u <= limit:
            raise ConfigError(
                f"{path}: line {line}: torque_nm must lie in [0, {limit:g}] N m ({MAX_TORQUE_U_MAX:g} u_max, where "
                f"the integrator is accurate), got {u!r}"
            )
        torque.append(u)
    return np.asarray(torque)


class Tracking:
    """The tracking law (envs.controllers.tracking) as a baseline: told each env's hinge frictions at
    `reset(env)` (friction="true") or assuming one friction for every hinge (a number)."""

    def __init__(
        self, geometry, friction="true", omega_rad_s: float = 12.0, zeta: float = 1.0, v_latch_rad_s: float = 0.02
    ):
        from envs.controllers.tracking import TrackingSettings

        assumed = NOMINAL_FRICTION_NMS if friction == "true" else float(friction)
        self.g, self.friction = geometry, friction
        self.settings = TrackingSettings(
            residual=None, friction_nms=assumed, omega_rad_s=omega_rad_s, zeta=zeta, v_latch_rad_s=v_latch_rad_s
        )
        self.law, self.told = None, None

    @property
    def hinges(self):
        """The (envs, 3) hinge frictions the law assumes (None before the first episode)."""
        return None if self.law is None else self.law.hinge_friction_nms

    def reset(self, env) -> None:
        self.law = None
        self.told = env.hinge_friction_nms().double().cpu() if self.friction == "true" else None

    def __call__(self, obs):
        from envs.controllers.tracking import TrackingLaw

        device, obs = obs.device, obs.double().cpu()
        if self.law is None:  # the first observation: at rest, the fold angle it starts from
            self.law = TrackingLaw(self.g, obs.shape[0], self.settings)
            if self.told is not None:
                self.law.hinge_friction_nms = self.told
            self.law.start(obs[:, 0])
        return self.law.torque_nm(obs[:, 0], obs[:, 1], obs[:, 2]).float().to(device)


# --- the open-loop optimum ----------------------------------------------------------------------
class BatchRollout:
    """Latch time and velocity of many torque schedules at once (the float64 section kernel)."""

    def __init__(self, geometry, friction_nms: float, steps: int):
        import warp as wp

        from kernels import quiet_warp

        quiet_warp()
        from kernels import section

        self.S, self.wp, self.g, self.c, self.steps = section, wp, geometry, friction_nms, steps

    def __call__(self, schedules: np.ndarray):
        S, wp = self.S, self.wp
        u = np.atleast_2d(schedules)
        model = S.make_model(self.g, u.shape[0], self.c, dtype=wp.float64)
        state, control = S.make_state(model), S.make_control(model)
        for k in range(u.shape[1]):
            control.torque_nm.assign(u[:, k])
            S.step(model, state, control)
        tl = state.t_latch_s.numpy()
        # an unlatched schedule: "latches" late and fast in proportion to how far it stopped short
        short = self.g.phi_latch_rad - state.phi_rad.numpy()
        tl = np.where(tl > 0, tl, self.g.episode_s + 10.0 * short)
        return tl, np.where(state.latched.numpy() != 0, state.phidot_latch_rad_s.numpy(), 1.0 + short)


def optimize_open_loop(
    geometry,
    v_latch_rad_s: float = 0.02,
    friction_nms: float = NOMINAL_FRICTION_NMS,
    start_nm=None,
    horizon_s: float = 10.5,
    maxiter: int = 100,
    fd_step_nm: float = 1e-8,
) -> dict:
    """Piecewise-constant torques u_k in [0, u_max] on the control grid up to `horizon_s` that latch
    the nominal section at t_d at `v_latch_rad_s`, with the least sum of u_k^2 (SLSQP; the latch
    time and velocity are equality constraints with forward-difference gradients from one batched
    float64 kernel launch per control step). `start_nm`: the first guess (default: the nominal
    tracking controller's torques).

    "The lowest latch velocity at t_d" alone has no minimum: a positive torque can hold any creep
    speed against the friction, u = c v (2 + psi'^2) / (2 + psi'), so the last milliradians can
    be crossed arbitrarily slowly; `lowest_latch_velocity` walks the target down to show it."""
    from scipy.optimize import minimize

    g = geometry
    steps = int(round(horizon_s / g.control_dt_s))
    roll = BatchRollout(g, friction_nms, steps)
    if start_nm is None:
        start_nm = tracking_schedule(g, friction_nms, steps)
    x0 = np.zeros(steps)  # scaled to [0, 1]
    first = np.asarray(start_nm, dtype=np.float64)[:steps]
    x0[: first.size] = np.clip(first, 0.0, g.u_max_nm) / g.u_max_nm
    h = fd_step_nm / g.u_max_nm
    cache = {}

    def latch(x):
        key = x.tobytes()
        if key not in cache:
            tl, vl = roll(np.vstack([x, x + h * np.eye(x.size)]) * g.u_max_nm)
            cache.clear()
            cache[key] = (
                np.array([tl[0] - g.deploy_time_s, vl[0] / v_latch_rad_s - 1.0]),
                np.vstack([(tl[1:] - tl[0]) / h, (vl[1:] - vl[0]) / h / v_latch_rad_s]),
            )
        return cache[key]

    t0 = time.time()
    res = minimize(
        lambda x: float(x @ x) / steps,
        x0,
        jac=lambda x: 2.0 * x / steps,
        method="SLSQP",
        bounds=[(0.0, 1.0)] * steps,
        constraints=[{"type": "eq", "fun": lambda x: latch(x)[0], "jac": lambda x: latch(x)[1]}],
        options={"maxiter": maxiter, "ftol": 1e-12},
    )
    tl, vl = roll(res.x[None, :] * g.u_max_nm)
    return {
        "torque_nm": res.x * g.u_max_nm,
        "t_latch_s": float(tl[0]),
        "latch_velocity_rad_s": float(vl[0]),
        "target_latch_velocity_rad_s": v_latch_rad_s,
        "friction_nms": friction_nms,
        "iterations": int(res.nit),
        "success": bool(res.success),
        "message": str(res.message),
        "seconds": time.time() - t0,
    }


def lowest_latch_velocity(
    geometry, targets=(0.02, 0.01, 0.005, 0.002, 0.001, 5e-4, 2e-4, 1e-4), time_tol_s: float = 1e-4, log=print, **kwargs
) -> list[dict]:
    """`optimize_open_loop` for ever lower target velocities, each from the last one's torques;
    the results that latch within `time_tol_s` of t_d at their target (to 1 %)."""
    out, start = [], kwargs.pop("start_nm", None)
    for v in targets:
        r = optimize_open_loop(geometry, v, start_nm=start, **kwargs)
        r["met"] = (
            abs(r["t_latch_s"] - geometry.deploy_time_s) <= time_tol_s
            and abs(r["latch_velocity_rad_s"] / v - 1.0) <= 0.01
        )
        if log:
            log(
                f"target {v:g} rad/s: latch {r['t_latch_s']:.5f} s at {r['latch_velocity_rad_s']:.6f} rad/s, "
                f"rms torque {np.sqrt(np.mean(r['torque_nm'] ** 2)):.3e} N m ({r['iterations']} SLSQP iterations, "
                f"{r['seconds']:.0f} s{'' if r['met'] else '; not met'})"
            )
        out.append(r)
        if r["met"]:
            start = r["torque_nm"]
    return out


def tracking_schedule(geometry, friction_nms: float, steps: int) -> np.ndarray:
    """The torques the tracking controller applies on the nominal section (an open-loop first guess)."""
    from envs.cases import load_case
    from envs.evaluate import evaluate_draws
    from envs.mismatch import Mismatch

    torques = []
    ctrl = Tracking(geometry, friction=friction_nms)

    def record(obs):
        u = ctrl(obs)
        torques.append(float(u[0]))
        return u

    record.reset = ctrl.reset
    evaluate_draws(record, load_case(3), Mismatch(), draws=1, seed=0, geometry=geometry)
    out = np.zeros(steps)
    out[: min(steps, len(torques))] = torques[:steps]
    return out


def make_controller(name: str, geometry, open_loop_csv=None, tracking_gains=None):
    """A baseline by name; `tracking_gains` (omega [rad/s], zeta) for the tracking ones (None: 12, 1)."""
    if name == "open-loop":
        return OpenLoop(read_schedule(open_loop_csv or OPEN_LOOP_FILE), geometry.control_dt_s)
    gains = {} if tracking_gains is None else {"omega_rad_s": tracking_gains[0], "zeta": tracking_gains[1]}
    if name == "tracking-true":
        return Tracking(geometry, friction="true", **gains)
    if name == "tracking-nominal":
        return Tracking(geometry, friction=NOMINAL_FRICTION_NMS, **gains)
    raise ConfigError(f"unknown baseline {name!r} (known: {', '.join(BASELINES)})")
