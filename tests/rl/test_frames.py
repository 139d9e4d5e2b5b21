"""The one step callback: every deployment producer calls on_step(frame) with an envs.frames.StepFrame."""

import dataclasses

import numpy as np
import pytest
import torch

from envs.cases import load_case
from envs.evaluate import evaluate
from envs.frames import StepFrame
from kernels.geometry import load_section
from train.structures.ring import rollout_ring
from train.structures.ring_eval import evaluate_ring
from train.structures.section import rollout_section

GEOMETRY = load_section()
RING_FIELDS = ("motor_tension_n", "hinge_mode", "tension_n", "base_pos_m", "base_vel_m_s", "t_latch_s")


def recorder():
    frames = []
    return frames, frames.append


def check_series(frames, steps: int, shape: tuple, ring: bool, reward: bool):
    assert frames and all(type(f) is StepFrame for f in frames)
    assert [f.k for f in frames] == list(range(steps + 1)), "t = 0, then after every control step"
    np.testing.assert_array_equal([f.t_s for f in frames], np.arange(steps + 1) * GEOMETRY.control_dt_s)
    for f in frames:
        assert np.shape(f.phi_rad) == np.shape(f.phidot_rad_s) == np.shape(f.latched) == shape
        assert np.asarray(f.latched).dtype == bool and f.is_ring == ring
        expect_reward = reward and not (ring and f.k == 0)  # a ring evaluation has no reward at t = 0
        assert (f.reward is not None) == expect_reward
        if ring:
            assert f.torque_nm is None and all(getattr(f, name) is not None for name in RING_FIELDS)
            assert np.shape(f.hinge_mode) == shape and np.shape(f.base_pos_m) == (shape[0], 2)
        else:
            assert np.shape(f.torque_nm) == shape and all(getattr(f, name) is None for name in RING_FIELDS)
    actuation = "motor_tension_n" if ring else "torque_nm"
    assert not np.any(getattr(frames[0], actuation)), "nothing applied before t = 0"


def test_section_evaluate_calls_on_step_with_frames():
    frames, on_step = recorder()
    evaluate(lambda obs, t_s: torch.full((t_s.shape[0], 1), 0.12), load_case(3), [0.0005, 0.001], on_step=on_step)
    check_series(frames, GEOMETRY.episode_steps, (2,), ring=False, reward=True)


def test_section_rollout_calls_on_step_with_frames():
    frames, on_step = recorder()
    result = rollout_section(np.full(5, 0.0005), 0.001, geometry=GEOMETRY, on_step=on_step)
    check_series(frames, 5, (1,), ring=False, reward=False)
    np.testing.assert_array_equal([f.phi_rad[0] for f in frames], result["phi_rad"])
    np.testing.assert_array_equal([f.torque_nm[0] for f in frames[1:]], np.full(5, 0.0005))


def test_ring_evaluate_calls_on_step_with_frames():
    ring = pytest.importorskip("kernels.ring")
    params = dataclasses.replace(ring.load_ring(), sections=6)
    frames, on_step = recorder()
    evaluate_ring(
        lambda obs, t_s: torch.full((t_s.shape[0], params.num_motors), 0.05),
        load_case(3),
        [0.0008, 0.0012],
        GEOMETRY,
        params,
        on_step=on_step,
    )
    check_series(frames, GEOMETRY.episode_steps, (2, 6), ring=True, reward=True)


def test_ring_rollout_calls_on_step_with_frames():
    ring = pytest.importorskip("kernels.ring")
    params = dataclasses.replace(ring.load_ring(), sections=6)
    frames, on_step = recorder()
    result = rollout_ring(GEOMETRY, params, [0.0, 0.25], [0.3, 0.3], on_step=on_step)
    check_series(frames, 5, (1, 6), ring=True, reward=False)
    np.testing.assert_array_equal([f.phi_rad[0] for f in frames], result["phi_rad"])
    np.testing.assert_array_equal([f.motor_tension_n[0, 0] for f in frames[1:]], np.full(5, 0.3))
