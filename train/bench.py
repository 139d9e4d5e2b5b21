"""truss-bench: env-steps/s of the batched section kernel beside plain torch, and of the ring.

    truss-bench [--device cuda] [--sizes 4096,65536,1048576,16777216] [--steps 50] [--repeats 5]
    truss-bench --structure ring [--device cuda] [--sizes 4096,65536] [--sections 24]

Both implementations integrate the same equations with the same RK4 substeps; each timing runs
`steps` control steps from a fresh state (one CUDA graph of them on cuda, after a warm-up), is
synchronized before the clock is read, and the median of `repeats` is reported. The torque is
light (5% of u_max) so that no env latches inside the timed window: a latched env does no work
and would inflate the figure. The table is printed last.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import statistics
import time

import numpy as np

from train.cli import UsageError, atomic_write, check_device, check_writable, parse_int_list, run_main

MAX_ENVS = 1 << 26  # 67M envs: 2 GB of state, the most one GPU is asked to hold here
DEFAULT_SIZES = {"cuda": [4096, 65536, 1 << 20, 1 << 24], "cpu": [4096, 65536, 1 << 20]}


def torch_section_step(phi, phidot, latched, torque, friction, g, substeps):
    """The section's equations in eager torch (the baseline): RK4 substeps, latch at phi_d."""
    import torch

    a, h = g.horizontal_half_m, g.height_m
    k_diag = g.diagonal_half_m**2 - h**2 / 4 - a**2
    mh, md, mv = g.horizontal_half_mass_kg, g.diagonal_half_mass_kg, g.vertical_mass_kg

    def accel(x, v):
        s, c = torch.sin(0.5 * x), torch.cos(0.5 * x)
        w, w1, w2 = 2 * a * s, a * c, -0.5 * a * s
        g2 = k_diag + a * a * c * c
        d = torch.sqrt(w * w + h * h)
        m = (
            (2 * mh / 3) * (0.5 * a * a + 1.5 * w1 * w1)
            + mv * w1 * w1
            + (md / 3) * (2 * w1 * w1 + w * w * w1 * w1 / (8 * g2))
        )
        q1 = (2 * w * w1**3 + 2 * w * w * w1 * w2) / g2 + w**3 * w1**3 / (2 * g2 * g2)
        dm = 2 * mh * w1 * w2 + 2 * mv * w1 * w2 + (md / 3) * (4 * w1 * w2 + q1 / 8)
        dpsi = w * w1 / (d * torch.sqrt(g2))
        q = torque * (2 + dpsi) - friction * (2 + dpsi * dpsi) * v
        return (q - 0.5 * dm * v * v) / m

    dt = g.control_dt_s / substeps
    free = latched == 0
    for _ in range(substeps):
        k1v = accel(phi, phidot)
        k2x = phidot + 0.5 * dt * k1v
        k2v = accel(phi + 0.5 * dt * phidot, k2x)
        k3x = phidot + 0.5 * dt * k2v
        k3v = accel(phi + 0.5 * dt * k2x, k3x)
        k4x = phidot + dt * k3v
        k4v = accel(phi + dt * k3x, k4x)
        phi_n = phi + dt / 6 * (phidot + 2 * k2x + 2 * k3x + k4x)
        phidot_n = phidot + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        hit = free & (phi_n >= g.phi_latch_rad)
        phi = torch.where(free, torch.where(hit, torch.full_like(phi, g.phi_latch_rad), phi_n), phi)
        phidot = torch.where(free & ~hit, phidot_n, torch.where(hit, torch.zeros_like(phidot), phidot))
        latched = torch.where(hit, torch.ones_like(latched), latched)
        free = free & ~hit
    return phi, phidot, latched


def _sync(device):
    import torch
    import warp as wp

    wp.synchronize_device(device)
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def bench_warp_section(n, device, steps, repeats, geometry):
    import warp as wp

    from kernels import section

    rng = np.random.default_rng(0)
    model = section.make_model(geometry, n, rng.uniform(0.0005, 0.0015, n), device=device)
    control = section.make_control(model)
    control.torque_nm.fill_(0.05 * geometry.u_max_nm)
    state = section.make_state(model)
    phi0 = wp.clone(state.phi_rad)

    def fresh():
        wp.copy(state.phi_rad, phi0)
        for arr in (state.phidot_rad_s, state.latched, state.step_count):
            arr.zero_()

    def run_steps():
        for _ in range(steps):
            section.step(model, state, control)

    graph = None
    run_steps()  # compile and load
    if device.startswith("cuda"):
        with wp.ScopedCapture(device=device) as capture:
            run_steps()
        graph = capture.graph
    times = []
    for _ in range(repeats + 1):
        fresh()
        _sync(device)
        t0 = time.perf_counter()
        if graph is not None:
            wp.capture_launch(graph)
        else:
            run_steps()
        _sync(device)
        times.append(time.perf_counter() - t0)
    latched = int(state.latched.numpy().sum())
    return n * steps / statistics.median(times[1:]), latched


def bench_torch_section(n, device, steps, repeats, geometry):
    import torch

    gen = torch.Generator().manual_seed(0)
    friction = (torch.rand(n, generator=gen, dtype=torch.float32) * 0.001 + 0.0005).to(device)
    torque = torch.full((n,), 0.05 * geometry.u_max_nm, device=device)
    times, latched = [], None
    with torch.no_grad():
        for _ in range(repeats + 1):
            phi = torch.full((n,), geometry.phi0_rad, device=device)
            phidot = torch.zeros(n, device=device)
            latched = torch.zeros(n, dtype=torch.int32, device=device)
            _sync(device)
            t0 = time.perf_counter()
            for _ in range(steps):
                phi, phidot, latched = torch_section_step(
                    phi, phidot, latched, torque, friction, geometry, geometry.substeps
                )
            _sync(device)
            times.append(time.perf_counter() - t0)
    return n * steps / statistics.median(times[1:]), int(latched.sum())


class ZeroCostEnv:
    """The cheapest possible VecEnv with the section env's shapes: rsl-rl's own ceiling."""

    num_actions = 1

    def __init__(self, num_envs, device, max_episode_length=300):
        import torch
        from tensordict import TensorDict

        self.num_envs, self.device, self.cfg = num_envs, torch.device(device), {}
        self.max_episode_length = max_episode_length
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long, device=device)
        self._obs = TensorDict(
            {"policy": torch.zeros(num_envs, 2, device=device), "critic": torch.zeros(num_envs, 3, device=device)},
            batch_size=[num_envs],
        )
        self._zeros = torch.zeros(num_envs, device=device)
        self._extras = {"time_outs": torch.zeros(num_envs, dtype=torch.bool, device=device)}

    def get_observations(self):
        return self._obs

    def step(self, actions):
        return self._obs, self._zeros, self._zeros, self._extras


def bench_training(n, device, iterations, env_kind="section"):
    """env-steps/s of rsl-rl's OnPolicyRunner (collection + update) on the section env or a zero-cost one."""
    import torch
    from rsl_rl.runners import OnPolicyRunner

    from envs.cases import load_case, load_train_settings
    from envs.section_env import SectionDeployEnv
    from train.train import rsl_rl_config

    torch.manual_seed(0)
    case = load_case(3)
    env = SectionDeployEnv(case, n, device=device, desync=True) if env_kind == "section" else ZeroCostEnv(n, device)
    cfg = rsl_rl_config(case, load_train_settings(), None)
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(env, cfg, log_dir=None, device=device)
        runner.learn(2)  # warm-up: compile, allocate
        _sync(device)
        t0 = time.perf_counter()
        runner.learn(iterations)
        _sync(device)
    return n * cfg["num_steps_per_env"] * iterations / (time.perf_counter() - t0)


def _device_name(device):
    if device.startswith("cuda"):
        import torch

        return torch.cuda.get_device_name(torch.device(device))
    return f"{platform.processor() or platform.machine()} CPU ({__import__('os').cpu_count()} cores)"


MAX_STEPS = 100_000  # control steps per timing: 1.4 hours of deployment, far past any episode
MAX_REPEATS = 1000
MAX_ITERATIONS = 10_000


def _parse(argv):
    p = argparse.ArgumentParser(
        prog="truss-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--structure",
        choices=("section", "ring", "training"),
        default="section",
        help="section kernel, ring kernel, or end-to-end PPO training throughput",
    )
    p.add_argument("--iterations", default="10", help="training: timed PPO iterations")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--sizes", default=None, help="comma-separated env (or ring) counts")
    p.add_argument("--sections", default="24", help="ring: sections per ring")
    p.add_argument("--steps", default=None, help="control steps per timing (default 50 on cuda, 10 on cpu)")
    p.add_argument("--repeats", default="5")
    p.add_argument("--no-torch", action="store_true", help="skip the torch baseline")
    p.add_argument("--json", default=None, help="also write the results here")
    return p.parse_args(argv)


def _whole(text, name: str, low: int, high: int) -> int:
    """One whole number in [low, high]: '1.5', '1e3', '0_5' and '3,4' are refused, not rounded."""
    values = parse_int_list(text, name, low, high)
    if len(values) != 1:
        raise UsageError(f"{name} must be one whole number, got {text!r}")
    return values[0]


def _body(argv):
    args = _parse(argv)
    device = check_device(args.device)
    kind = "cuda" if device.startswith("cuda") else "cpu"
    steps = 50 if kind == "cuda" else 10
    if args.steps is not None:
        steps = _whole(args.steps, "--steps", 1, MAX_STEPS)
    args.repeats = _whole(args.repeats, "--repeats", 1, MAX_REPEATS)
    args.iterations = _whole(args.iterations, "--iterations", 1, MAX_ITERATIONS)
    args.sections = _whole(args.sections, "--sections", 3, 256)
    sizes = parse_int_list(args.sizes, "--sizes", 1, MAX_ENVS) if args.sizes else None
    if sizes and args.structure == "ring" and max(sizes) * args.sections > MAX_ENVS:
        raise UsageError(
            f"--sizes {max(sizes)} rings of {args.sections} sections exceed {MAX_ENVS} sections "
            f"(the state one GPU is asked to hold here)"
        )
    if args.json:
        check_writable(args.json, "--json")
    from kernels.geometry import load_section

    geometry = load_section()
    rows = []
    header = (
        f"truss-bench {args.structure} on {_device_name(device)}, {datetime.date.today()}, {steps} steps, "
        f"median of {args.repeats}"
    )
    if args.structure == "training":
        for n in sizes or [4096, 65536]:
            real = bench_training(n, device, args.iterations, "section")
            zero = bench_training(n, device, args.iterations, "zero")
            rows.append(
                {"envs": n, "section_env_steps_per_s": real, "zero_cost_env_steps_per_s": zero, "fraction": real / zero}
            )
            print(f"  {n} envs done", flush=True)
        print(header.replace(f"{steps} steps", f"{args.iterations} PPO iterations"))
        print(f"{'envs':>10} {'section env steps/s':>20} {'zero-cost env steps/s':>22} {'fraction':>9}")
        for r in rows:
            print(
                f"{r['envs']:>10} {r['section_env_steps_per_s']:>20.3e} {r['zero_cost_env_steps_per_s']:>22.3e} "
                f"{r['fraction']:>9.2f}"
            )
    elif args.structure == "ring":
        from train.bench_ring import bench_ring

        for n in sizes or [4096, 65536]:
            rate = bench_ring(n, args.sections, device, steps, repeats=args.repeats)
            rows.append({"rings": n, "sections": args.sections, "section_steps_per_s": rate})
            print(f"  {n} rings done", flush=True)
        print(header)
        print(f"{'rings':>10} {'sections':>9} {'section-steps/s':>16}")
        for r in rows:
            print(f"{r['rings']:>10} {r['sections']:>9} {r['section_steps_per_s']:>16.3e}")
    else:
        for n in sizes or DEFAULT_SIZES[kind]:
            warp_rate, warp_latched = bench_warp_section(n, device, steps, args.repeats, geometry)
            row = {"envs": n, "warp_env_steps_per_s": warp_rate, "latched": warp_latched}
            if not args.no_torch:
                torch_rate, _ = bench_torch_section(n, device, steps, args.repeats, geometry)
                row["torch_env_steps_per_s"] = torch_rate
                row["ratio"] = warp_rate / torch_rate
            rows.append(row)
            print(f"  {n} envs done", flush=True)
        print(header)
        print(f"{'envs':>10} {'warp env-steps/s':>17} {'torch env-steps/s':>18} {'ratio':>7} {'latched':>8}")
        for r in rows:
            t = r.get("torch_env_steps_per_s", math.nan)
            print(
                f"{r['envs']:>10} {r['warp_env_steps_per_s']:>17.3e} {t:>18.3e} "
                f"{r.get('ratio', math.nan):>7.1f} {r['latched']:>8}"
            )
    if args.json:
        with atomic_write(args.json) as f:
            json.dump({"header": header, "rows": rows}, f, indent=1)


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
