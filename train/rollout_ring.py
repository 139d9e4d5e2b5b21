"""truss-rollout --structure ring: an open-loop deployment of the full ring from a tension table.

    truss-rollout --structure ring --tension-csv IN.csv --out OUT.csv [--sections N]
                  [--friction-nms C] [--phi0-deg D] [--device cpu] [--mcap FILE]

IN.csv has the columns t_s,tension_n: the motor tension [N] (both motors alike with the two-motor
layout), held from each row's time to the next; the first row is at t = 0 and the last row's
time ends the rollout. OUT.csv has t_s, then phi_<k>_rad, phidot_<k>_rad_s and tension_<k>_n for
every section k (the cable tension arriving at the section), one row per control step (0.05 s).
The ring's other parameters come from assets/ring.toml. --mcap streams the rollout (ring 0) to
an MCAP file as it runs (train.mcap.logger.RingLogger: the kernels.ring state after every control
step, rods, latch events); the CSV is the same with or without it.
"""

import dataclasses
import math
from pathlib import Path

import numpy as np

from train.cli import UsageError, atomic_write, parse_env_ids


def ring_csv_columns(num_sections: int) -> list[str]:
    n = range(num_sections)
    return ["t_s"] + [f"phi_{k}_rad" for k in n] + [f"phidot_{k}_rad_s" for k in n] + [f"tension_{k}_n" for k in n]


def write_ring_rollout_csv(path, result: dict) -> None:
    """Write ring_rollout's result: t_s, phi_<k>_rad, phidot_<k>_rad_s, tension_<k>_n."""
    phi = np.asarray(result["phi_rad"])
    table = np.column_stack(
        [np.asarray(result["t_s"]), phi, np.asarray(result["phidot_rad_s"]), np.asarray(result["tension_n"])]
    )
    with atomic_write(Path(path)) as f:
        f.write(",".join(ring_csv_columns(phi.shape[1])) + "\n")
        for row in table:
            f.write(",".join(f"{v:.9g}" for v in row) + "\n")


def rollout_ring(geometry, params, times_s, tension_n, on_step=None, **kwargs) -> dict:
    """kernels.ring.ring_rollout (kwargs: its friction_nms, phi0_rad, device, dtype), with
    `on_step(frame)` (an envs.frames.StepFrame of the ring's state) called at t = 0 and after
    every control step."""
    from envs.frames import ring_frame
    from kernels.ring import ring_rollout

    dt = geometry.control_dt_s
    on_state = None if on_step is None else (lambda k, state, control: on_step(ring_frame(k, k * dt, state, control)))
    return ring_rollout(geometry, params, times_s, tension_n, on_state=on_state, **kwargs)


def main_ring(args, out: Path) -> None:
    """The ring branch of truss-rollout (args as train.rollout parses them)."""
    from kernels import section
    from kernels.geometry import load_section
    from kernels.ring import load_ring
    from train.rollout import read_schedule, removed_on_error

    if not args.tension_csv:
        raise UsageError("--tension-csv is required for --structure ring")
    geometry = load_section()
    params = load_ring()
    if args.sections is not None:
        params = dataclasses.replace(params, sections=args.sections)
    friction = params.friction_nms if args.friction_nms is None else args.friction_nms
    # the ring's hinge friction has the same unsplit RK4 step; its instability shows between 0.007 and
    # 0.01 N m s (a 6-section ring coasting after a push speeds up from 0.38 to 4.2 rad/s at 0.01), so
    # the section's bound (0.0056) keeps the ring inside its stable range too
    section.check_friction(friction, geometry, "--friction-nms", substeps=params.substeps)
    times, tension = read_schedule(
        args.tension_csv, ("t_s", "tension_n"), (params.tension_max_n, "tension_max_n in assets/ring.toml")
    )
    phi0 = None if args.phi0_deg is None else math.radians(args.phi0_deg)
    logger = None
    if args.mcap:  # opened before simulating and closed whatever happens: a run cut short keeps its log
        from kernels.ring import check_phi0, tension_per_step
        from train.mcap.logger import RingLogger

        mcap_envs = parse_env_ids(args.mcap_envs, 1, what="a rollout has env 0 only")
        # what ring_rollout would refuse is refused before the file exists: no partial log
        tension_per_step(times, tension, geometry.control_dt_s, params.tension_max_n, params.num_motors)
        if phi0 is not None:
            check_phi0(params, geometry, phi0)
        logger = RingLogger(
            args.mcap,
            geometry,
            params,
            mcap_envs,
            [friction],
            {
                "command": "truss-rollout --structure ring",
                "tension_csv": str(args.tension_csv),
                "phi0_rad": geometry.phi0_rad if phi0 is None else phi0,
                "seed": "none (open loop)",
            },
            num_envs=1,
            sim_dtype="float64",
            sim_device=args.device,
        )
    with removed_on_error(args.mcap):
        try:
            result = rollout_ring(
                geometry,
                params,
                times,
                tension,
                friction_nms=args.friction_nms,
                phi0_rad=phi0,
                device=args.device,
                on_step=logger.on_step if logger else None,
            )
        finally:
            if logger:
                logger.close()
    write_ring_rollout_csv(out, result)
    latched = np.isfinite(result["t_latch_s"])
    if latched.all():
        print(
            f"all {params.sections} sections latched, the last at t = {np.max(result['t_latch_s']):.4f} s "
            f"(fastest latch {np.max(np.abs(result['phidot_latch_rad_s'])):.4f} rad/s); wrote {out}"
        )
    else:
        print(
            f"{int(latched.sum())} of {params.sections} sections latched by t = {result['t_s'][-1]:.2f} s; wrote {out}"
        )
    if args.mcap:
        print(f"mcap: {args.mcap}")
