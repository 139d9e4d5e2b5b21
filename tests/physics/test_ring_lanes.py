"""The block-per-ring step kernel (kernels/ring/lanes.py, for GPUs) against the thread per ring.

Both must give the same deployment: whole episodes from the fold under a wandering command that
also lets sections fall onto the fold stop, with latches, latch groups and stops, for one motor,
a drive per section, a clamped ring and a ring of more sections than a warp has lanes. Here the
lanes run as the CPU's cooperative fibers; the figures on a GPU are in docs/benchmarks.md.
"""

import dataclasses

import numpy as np
import pytest
import warp as wp

from kernels import ring
from kernels.geometry import load_section

GEOMETRY = load_section()
STATE_FIELDS = (
    "phi_rad",
    "phidot_rad_s",
    "hinge_mode",
    "t_latch_s",
    "phidot_latch_rad_s",
    "latch_group",
    "base_pos_m",
    "base_vel_m_s",
    "motor_work_j",
    "hinge_work_j",
    "friction_loss_j",
    "impact_loss_j",
    "step_count",
    "tension_n",
)


def deploy(step_kernel, dtype, sections, motors, support="floating", rings=3, device="cpu"):
    """One episode of `rings` rings from the fold, the command wandering every second (seeded):
    the final state's arrays and the most sections ever at the fold stop at once."""
    params = dataclasses.replace(ring.load_ring(), sections=sections, motors=motors, support=support)
    rng = np.random.default_rng(sections * 10 + motors)
    friction = rng.uniform(0.0005, 0.0015, (rings, sections, 3))
    model = ring.make_ring_model(GEOMETRY, params, rings, friction, dtype=dtype, device=device)
    model.step_kernel = step_kernel
    state = ring.make_ring_state(model)
    control = ring.make_ring_control(model)
    command = rng.uniform(0.05, 0.9, (rings, motors))
    most_stopped = 0
    for step in range(GEOMETRY.episode_steps):
        if step % 20 == 0:
            command = np.clip(command + rng.normal(0.0, 0.3, command.shape), 0.0, 1.0)
            control.tension_n.assign(ring.tension_from_command(command, params.tension_max_n, dtype))
        ring.ring_step(model, state, control)
        most_stopped = max(most_stopped, int((state.hinge_mode.numpy() == ring.MODE_STOPPED).sum()))
    return {name: getattr(state, name).numpy().astype(np.float64) for name in STATE_FIELDS}, most_stopped


@pytest.mark.parametrize("dtype", [wp.float64, wp.float32], ids=["float64", "float32"])
@pytest.mark.parametrize(
    "sections,motors,support",
    [(24, 1, "floating"), (24, 24, "floating"), (6, 2, "clamped"), (33, 3, "floating")],
    ids=["one-motor", "motor-per-section", "clamped", "two-warps"],
)
def test_lanes_deploy_as_the_thread_per_ring(dtype, sections, motors, support):
    serial, stopped = deploy("serial", dtype, sections, motors, support)
    lanes, _ = deploy("lanes", dtype, sections, motors, support)
    # the episode has every kind of event in it
    latched = serial["hinge_mode"] == ring.MODE_LATCHED
    assert latched.any() and stopped > 0
    assert (serial["latch_group"][latched] != np.nonzero(latched)[1]).any()  # a group latched with its first
    tolerance = 1e-12 if dtype == wp.float64 else 1e-6
    for name in STATE_FIELDS:
        np.testing.assert_allclose(lanes[name], serial[name], rtol=0, atol=tolerance, err_msg=name)


@pytest.mark.skipif(not wp.is_cuda_available(), reason="no CUDA device")
@pytest.mark.xfail(
    strict=True,
    reason="on an H200 (2026-12-16) the float64 latch velocities came 3.9e-4 rad/s apart: the lanes "
    "kernel does not reproduce the thread per ring on the GPU (docs/benchmarks.md), cause not found",
)
def test_on_cuda_the_lanes_deploy_as_the_thread_per_ring():
    """What the block per ring should do on a GPU: in float64 agree with the thread per ring to
    1e-12 rad over a whole deployment (the compiler may round each kernel its own way)."""
    serial, stopped = deploy("serial", wp.float64, 24, 1, rings=64, device="cuda:0")
    lanes, _ = deploy("lanes", wp.float64, 24, 1, rings=64, device="cuda:0")
    assert stopped > 0 and (serial["hinge_mode"] == ring.MODE_LATCHED).any()
    for name in ("phi_rad", "phidot_rad_s", "t_latch_s", "phidot_latch_rad_s"):
        np.testing.assert_allclose(lanes[name], serial[name], rtol=0, atol=1e-12, err_msg=name)


def test_an_unknown_step_kernel_is_refused():
    model = ring.make_ring_model(GEOMETRY, ring.load_ring(), 1, 0.001, dtype=wp.float32)
    model.step_kernel = "fast"
    with pytest.raises(ValueError, match="step_kernel must be one of serial, lanes, got 'fast'"):
        ring.ring_step(model, ring.make_ring_state(model), ring.make_ring_control(model))
