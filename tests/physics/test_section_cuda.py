"""The section kernel on a CUDA device (fast math, float32) against float64 on the CPU.

Skipped where no CUDA device exists (CI); run on a GPU machine with `pytest tests/physics/test_section_cuda.py`.
"""

import math

import numpy as np
import pytest
import warp as wp

from kernels import section
from kernels.geometry import load_section

pytestmark = pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
G = load_section()


def run(device, dtype, friction, phi0, torque):
    model = section.make_model(G, friction.shape[0], friction, dtype=dtype, device=device)
    state, control = section.make_state(model, phi0), section.make_control(model)
    phis = []
    for k in range(torque.shape[0]):
        control.torque_nm.assign(torque[k].astype(wp.dtype_to_numpy(dtype)))
        section.step(model, state, control)
        phis.append(state.phi_rad.numpy().astype(np.float64))
    return np.array(phis), state


def test_cuda_float32_matches_cpu_float64_over_an_episode():
    rng = np.random.default_rng(3)
    n = 512
    friction = rng.uniform(0.0, 0.0015, n)
    phi0 = rng.uniform(math.radians(5), math.radians(40), n)
    torque = rng.uniform(0.0, 0.6 * G.u_max_nm, (300, n))
    phi_gpu, s_gpu = run("cuda", wp.float32, friction, phi0, torque)
    phi_ref, s_ref = run("cpu", wp.float64, friction, phi0, torque)
    assert np.max(np.abs(phi_gpu - phi_ref)) < 1e-4
    both = (s_gpu.latched.numpy() == 1) & (s_ref.latched.numpy() == 1)
    assert both.sum() > n // 4
    np.testing.assert_allclose(s_gpu.t_latch_s.numpy()[both], s_ref.t_latch_s.numpy()[both], atol=2e-4)
    np.testing.assert_allclose(
        s_gpu.phidot_latch_rad_s.numpy()[both], s_ref.phidot_latch_rad_s.numpy()[both], rtol=2e-3, atol=1e-4
    )


def test_training_runs_on_cuda_from_a_fresh_process(tmp_path):
    """The train command on cuda, in a process of its own: Warp's torch interop must find its
    runtime initialized before the env hands Warp torch's stream."""
    import subprocess
    import sys

    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "train.commands.truss_train",
            "--case",
            "3",
            "--num-envs",
            "256",
            "--device",
            "cuda",
            "--iterations",
            "2",
            "--quiet",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (out / "exported" / "policy.pt").is_file()
