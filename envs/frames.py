"""One control step as a step callback sees it: the record every deployment producer passes.

Producers call `on_step(frame)` with a `StepFrame` at t = 0 (k = 0) and after every control step,
as the run goes: envs.evaluate.run_episodes (behind envs.evaluate.evaluate, the section, and
train.structures.ring_eval.evaluate_ring, the ring; each env builds its frame, `env.step_frame`),
train.structures.section.rollout_section and train.structures.ring.rollout_ring (the ring's
frames `ring_frame` reads from a kernels.ring state). The MCAP loggers (train/mcap/logger.py) consume
them. Arrays run over all the envs (rings) of the run; a consumer picks the ones it wants.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StepFrame:
    """The state at the end of control step k (t_s = k dt), and what drove that step.

    Shapes: a section run (E,) per env; a ring run (R, N) per ring and section unless noted.
    What was applied over the step (torque_nm, motor_tension_n) is zero at k = 0.
    """

    k: int
    t_s: float
    phi_rad: np.ndarray
    phidot_rad_s: np.ndarray
    latched: np.ndarray  # bool; the ring: hinge_mode == kernels.ring.MODE_LATCHED
    reward: np.ndarray | None = None  # unscaled, (E,) or (R,); None where there is none (open loop)
    torque_nm: np.ndarray | None = None  # the section: the hinge torque of the step [N m]
    # the ring only (None for a section)
    motor_tension_n: np.ndarray | None = None  # (R, motors): each motor's tension over the step [N]
    hinge_mode: np.ndarray | None = None  # int: 0 free, 1 latched, 2 at the fold stop (kernels.ring)
    tension_n: np.ndarray | None = None  # the cable tension arriving at each section [N]
    base_pos_m: np.ndarray | None = None  # (R, 2): vertical 0's position
    base_vel_m_s: np.ndarray | None = None  # (R, 2): vertical 0's velocity
    # the latch record as kernels.ring's state keeps it (meaningful where latched)
    t_latch_s: np.ndarray | None = None
    phidot_latch_rad_s: np.ndarray | None = None
    latch_group: np.ndarray | None = None

    @property
    def is_ring(self) -> bool:
        return self.hinge_mode is not None


def ring_frame(k: int, t_s: float, state, control, reward=None) -> StepFrame:
    """The frame of a kernels.ring RingState after control step k (its RingControl: the step's
    motor tensions). Arrays are copies: the frame stays as it is while the simulation goes on."""
    from kernels.ring import MODE_LATCHED

    mode = state.hinge_mode.numpy().copy()
    return StepFrame(
        k=int(k),
        t_s=t_s,
        phi_rad=state.phi_rad.numpy().copy(),
        phidot_rad_s=state.phidot_rad_s.numpy().copy(),
        latched=mode == MODE_LATCHED,
        reward=None if reward is None else np.asarray(reward),
        motor_tension_n=state.motor_tension_n.numpy().copy() if k > 0 else np.zeros(control.tension_n.shape),
        hinge_mode=mode,
        tension_n=state.tension_n.numpy().copy(),
        base_pos_m=state.base_pos_m.numpy().copy(),
        base_vel_m_s=state.base_vel_m_s.numpy().copy(),
        t_latch_s=state.t_latch_s.numpy().copy(),
        phidot_latch_rad_s=state.phidot_latch_rad_s.numpy().copy(),
        latch_group=state.latch_group.numpy().copy(),
    )
