"""truss-rollout: an open-loop deployment of one section (or the ring) from a torque table.

    truss-rollout --torque-csv IN.csv --friction-nms C --out OUT.csv [--phi0-deg D] [--device cpu]

IN.csv has the columns t_s,torque_nm: the torque at each V hinge, held from each row's time to
the next row's; the first row is at t = 0 and the last row's time ends the rollout. A control
step takes the torque in force at its start. OUT.csv has t_s,phi_rad,phidot_rad_s,latched, one
row per control step (0.05 s) from t = 0 to the last input time.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
from pathlib import Path

import numpy as np

from kernels.configfile import ConfigError
from train.cli import (
    UsageError,
    atomic_write,
    check_device,
    check_distinct,
    check_writable,
    parse_float,
    read_csv_rows,
    run_main,
)

MAX_ROLLOUT_S = 3600.0  # a deployment takes seconds; longer tables are typos (ms for s)
MAX_SECTIONS = 256  # each ring size compiles its own kernel


def read_schedule(
    path: str | Path, columns: tuple[str, str], max_value: tuple[float, str] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read a two-column CSV (time, value >= 0); raise ConfigError naming the bad row or value.

    max_value: (the largest value allowed, why) where the model stops holding above it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"input CSV not found: {path}")
    rows = [r for r in read_csv_rows(path) if any(cell.strip() for cell in r)]
    if not rows:
        raise ConfigError(f"{path}: empty CSV (expected the header {','.join(columns)})")
    header = [c.strip() for c in rows[0]]
    if header != list(columns):
        raise ConfigError(f"{path}: header must be {','.join(columns)}, got {','.join(header)!r}")
    if len(rows) < 2:
        raise ConfigError(f"{path}: no data rows after the header")
    times, values = [], []
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != 2:
            raise ConfigError(f"{path}: line {line}: expected 2 values, got {len(row)}: {','.join(row)!r}")
        try:
            t, v = parse_float(row[0], "t"), parse_float(row[1], "v")
        except UsageError:
            raise ConfigError(f"{path}: line {line}: not a number in {','.join(row)!r}") from None
        if not math.isfinite(t) or not math.isfinite(v):
            raise ConfigError(f"{path}: line {line}: values must be finite, got {','.join(row)!r}")
        if v < 0.0:
            raise ConfigError(f"{path}: line {line}: {columns[1]} must be >= 0 (a cable can only pull), got {v!r}")
        if max_value is not None and v > max_value[0]:
            raise ConfigError(
                f"{path}: line {line}: {columns[1]} must be <= {max_value[0]:g} ({max_value[1]}), got {v!r}"
            )
        if times and t <= times[-1]:
            raise ConfigError(f"{path}: line {line}: {columns[0]} must increase, got {t!r} after {times[-1]!r}")
        times.append(t)
        values.append(v)
    if times[0] != 0.0:
        raise ConfigError(f"{path}: the first row must be at {columns[0]} = 0, got {times[0]!r}")
    if times[-1] > MAX_ROLLOUT_S:
        raise ConfigError(
            f"{path}: the last row ends the rollout and must be at {columns[0]} <= {MAX_ROLLOUT_S:g}, got {times[-1]!r}"
        )
    return np.asarray(times), np.asarray(values)


def sample_per_step(times: np.ndarray, values: np.ndarray, control_dt_s: float) -> np.ndarray:
    """The value in force at the start of every control step from t = 0 to the last time."""
    n_steps = int(math.floor(times[-1] / control_dt_s + 1e-9))
    starts = np.arange(n_steps) * control_dt_s
    return values[np.searchsorted(times, starts + 1e-12, side="right") - 1]


def rollout_section(*args, **kwargs) -> dict:
    """One section open loop: kernels.section.section_rollout (imported when first run)."""
    from kernels.section import section_rollout

    return section_rollout(*args, **kwargs)


def write_csv(path: Path, columns: dict) -> None:
    names = list(columns)
    data = [np.asarray(columns[k]) for k in names]
    with atomic_write(path) as f:
        f.write(",".join(names) + "\n")
        for row in zip(*data):
            f.write(",".join(f"{int(v)}" if isinstance(v, (bool, np.bool_)) else f"{float(v):.9g}" for v in row) + "\n")


def _parse(argv):
    p = argparse.ArgumentParser(
        prog="truss-rollout", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--structure", choices=("section", "ring"), default="section")
    p.add_argument("--torque-csv", help="section: t_s,torque_nm table (torque at each V hinge)")
    p.add_argument("--tension-csv", help="ring: t_s,tension_n table (motor tension)")
    p.add_argument(
        "--friction-nms", default=None, help="viscous friction at each V hinge [N m s] (section default 0.001)"
    )
    p.add_argument("--phi0-deg", default=None, help="initial fold angle [deg], in (0, 180)")
    p.add_argument("--sections", default=None, help="ring: number of sections (>= 3)")
    p.add_argument("--out", required=True, help="output CSV")
    p.add_argument("--device", default="cpu", help="Warp device: cpu or cuda[:N]")
    p.add_argument("--mcap", default=None, help="also log the rollout to this MCAP file")
    p.add_argument("--mcap-envs", default="0", help="env indices to log (a rollout has env 0 only)")
    return p.parse_args(argv)


def check_args(args) -> None:
    """Every check that needs no simulation, before any output exists; numbers parsed in place."""
    check_device(args.device, need_torch=False)
    check_writable(args.out, "--out")
    if args.mcap:
        from train.mcap_log import parse_env_ids

        check_writable(args.mcap, "--mcap")
        parse_env_ids(args.mcap_envs, 1, what="a rollout has env 0 only")
    table = ("--tension-csv", args.tension_csv) if args.structure == "ring" else ("--torque-csv", args.torque_csv)
    check_distinct({"--out": args.out, "--mcap": args.mcap}, {table[0]: table[1]})
    if args.friction_nms is not None:
        args.friction_nms = parse_float(args.friction_nms, "--friction-nms")
        if not (math.isfinite(args.friction_nms) and args.friction_nms >= 0):
            raise UsageError(f"--friction-nms must be finite and >= 0, got {args.friction_nms!r}")
    if args.phi0_deg is not None:
        args.phi0_deg = parse_float(args.phi0_deg, "--phi0-deg")
        if not (math.isfinite(args.phi0_deg) and 0.0 < args.phi0_deg < 180.0):
            raise UsageError(f"--phi0-deg must lie in (0, 180), got {args.phi0_deg!r}")
    if args.sections is not None:
        text = str(args.sections).strip()
        if not text.lstrip("+-").isdigit() or not text.isascii():
            raise UsageError(f"--sections must be a whole number, got {args.sections!r}")
        args.sections = int(text)
        if not 3 <= args.sections <= MAX_SECTIONS:
            raise UsageError(f"--sections must lie in [3, {MAX_SECTIONS}], got {args.sections}")


@contextlib.contextmanager
def removed_on_error(path):
    """A log that the command fails to finish (bad input found late) is removed; one cut short by
    Ctrl-C stays (it holds the run up to the interruption)."""
    try:
        yield
    except KeyboardInterrupt:
        raise
    except BaseException:
        if path:
            with contextlib.suppress(OSError):
                os.unlink(path)
        raise


def _body(argv):
    args = _parse(argv)
    check_args(args)
    out = Path(args.out)
    mcap_envs = [0]
    if args.structure == "ring":
        from train.rollout_ring import main_ring

        return main_ring(args, out)
    if not args.torque_csv:
        raise UsageError("--torque-csv is required for --structure section")
    from kernels import section
    from kernels.geometry import load_section

    geometry = load_section()
    friction = 0.001 if args.friction_nms is None else args.friction_nms
    section.check_friction(friction, geometry, "--friction-nms")
    times, torque = read_schedule(
        args.torque_csv,
        ("t_s", "torque_nm"),
        (section.max_torque_nm(geometry), f"{section.MAX_TORQUE_U_MAX:g} u_max, where the integrator is accurate"),
    )
    per_step = sample_per_step(times, torque, geometry.control_dt_s)
    phi0 = None if args.phi0_deg is None else math.radians(args.phi0_deg)
    logger = None
    if args.mcap:  # opened before simulating and closed whatever happens: a run cut short keeps its log
        from train.mcap_log import SectionLogger

        logger = SectionLogger(
            args.mcap,
            geometry,
            mcap_envs,
            [friction],
            {
                "command": "truss-rollout",
                "torque_csv": str(args.torque_csv),
                "phi0_rad": geometry.phi0_rad if phi0 is None else phi0,
                "seed": "none (open loop)",
            },
            sim_dtype="float64",
            sim_device=args.device,
        )
    with removed_on_error(args.mcap):
        try:
            result = rollout_section(
                per_step,
                friction,
                phi0,
                device=args.device,
                geometry=geometry,
                on_step=logger.on_step if logger else None,
            )
        finally:
            if logger:
                logger.close()
    write_csv(out, {k: result[k] for k in ("t_s", "phi_rad", "phidot_rad_s", "latched")})
    if result["t_latch_s"] is None:
        print(f"not latched by t = {result['t_s'][-1]:.2f} s (phi = {result['phi_rad'][-1]:.6f} rad); wrote {out}")
    else:
        print(
            f"latch time {result['t_latch_s']:.4f} s, latch velocity "
            f"{result['phidot_latch_rad_s']:.5f} rad/s; wrote {out}"
        )


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
