"""Section-steps per second of the batched ring kernel (for truss-bench --structure ring).

One timing runs `steps` control steps of `num_rings` rings from a fresh state (one CUDA graph
of them on cuda, after a warm-up that compiles, loads and captures), synchronized before the
clock is read; the median of `repeats` timings is reported as num_rings * sections * steps / s.
The rings start at phi0 with random per-hinge friction and a light, ring-dependent command
(no hinge latches inside the window: a latched hinge skips work and would inflate the figure).
"""

import dataclasses
import statistics
import time

import numpy as np
import warp as wp


def bench_ring(
    num_rings: int,
    sections: int,
    device: str = "cpu",
    steps: int = 10,
    dtype=wp.float32,
    repeats: int = 5,
    substeps: int | None = None,
) -> float:
    from kernels import ring
    from kernels.geometry import load_section

    geometry = load_section()
    params = dataclasses.replace(ring.load_ring(), sections=sections)
    if substeps is not None:
        params = dataclasses.replace(params, substeps=substeps)
    rng = np.random.default_rng(0)
    friction = rng.uniform(0.0005, 0.0015, (num_rings, sections, 3))
    model = ring.make_ring_model(geometry, params, num_rings, friction, dtype=dtype, device=device)
    state = ring.make_ring_state(model)
    control = ring.make_ring_control(model)
    command = rng.uniform(0.02, 0.08, (num_rings, params.num_motors))
    control.tension_n.assign(ring.tension_from_command(command, params.tension_max_n, dtype))
    mask = wp.ones(num_rings, dtype=wp.int32, device=device)
    phi0 = wp.full((num_rings, 1), geometry.phi0_rad, dtype=dtype, device=device)

    def run_steps():
        for _ in range(steps):
            ring.ring_step(model, state, control)

    run_steps()  # compile and load
    graph = None
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device=device) as capture:
            run_steps()
        graph = capture.graph
    times = []
    for _ in range(repeats + 1):
        ring.ring_reset(model, state, mask, phi0)
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        if graph is not None:
            wp.capture_launch(graph)
        else:
            run_steps()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return num_rings * sections * steps / statistics.median(times[1:])
