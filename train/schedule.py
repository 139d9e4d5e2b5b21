"""Time tables of the open-loop commands (truss-rollout's --torque-csv and --tension-csv) and the
rollout CSV writer."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from kernels.configfile import ConfigError
from train.cli import UsageError, atomic_write, parse_float, read_csv_rows

MAX_ROLLOUT_S = 3600.0  # a deployment takes seconds; longer tables are typos (ms for s)


MAX_SECTIONS = 256  # each ring size compiles its own kernel


def tension_columns(profiles: int) -> tuple[str, ...]:
    """A ring's tension table header: t_s,tension_n for one tension (every motor alike), else a
    column per motor, t_s,tension_0_n,.. (truss-search writes it, truss-rollout reads it)."""
    return ("t_s", "tension_n") if profiles == 1 else ("t_s", *(f"tension_{m}_n" for m in range(profiles)))


def tension_headers(num_motors: int) -> list[tuple[str, ...]]:
    """The headers a tension table for a ring of `num_motors` motors may have."""
    return [tension_columns(1)] + ([tension_columns(num_motors)] if num_motors > 1 else [])


def read_schedule(
    path: str | Path, columns, max_value: tuple[float, str] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read a CSV of a time column and value columns (values >= 0); raise ConfigError naming the
    bad row or value.

    columns: the header (time, value, ...), or a list of headers the file may have (the ring's
    one tension for every motor, or a column per motor). Returns the times (rows,) and the values,
    (rows,) for one value column, else (rows, values). max_value: (the largest value allowed, why)
    where the model stops holding above it."""
    path = Path(path)
    headers = [tuple(columns)] if isinstance(columns[0], str) else [tuple(c) for c in columns]
    if not path.is_file():
        raise ConfigError(f"input CSV not found: {path}")
    rows = [r for r in read_csv_rows(path) if any(cell.strip() for cell in r)]
    wanted = " or ".join(",".join(h) for h in headers)
    if not rows:
        raise ConfigError(f"{path}: empty CSV (expected the header {wanted})")
    header = tuple(c.strip() for c in rows[0])
    if header not in headers:
        raise ConfigError(f"{path}: header must be {wanted}, got {','.join(header)!r}")
    if len(rows) < 2:
        raise ConfigError(f"{path}: no data rows after the header")
    times, values = [], []
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise ConfigError(f"{path}: line {line}: expected {len(header)} values, got {len(row)}: {','.join(row)!r}")
        try:
            t, *vs = (parse_float(cell, "v") for cell in row)
        except UsageError:
            raise ConfigError(f"{path}: line {line}: not a number in {','.join(row)!r}") from None
        if not all(math.isfinite(x) for x in (t, *vs)):
            raise ConfigError(f"{path}: line {line}: values must be finite, got {','.join(row)!r}")
        for name, v in zip(header[1:], vs):
            if v < 0.0:
                raise ConfigError(f"{path}: line {line}: {name} must be >= 0 (a cable can only pull), got {v!r}")
            if max_value is not None and v > max_value[0]:
                raise ConfigError(
                    f"{path}: line {line}: {name} must be <= {max_value[0]:g} ({max_value[1]}), got {v!r}"
                )
        if times and t <= times[-1]:
            raise ConfigError(f"{path}: line {line}: {header[0]} must increase, got {t!r} after {times[-1]!r}")
        times.append(t)
        values.append(vs)
    if times[0] != 0.0:
        raise ConfigError(f"{path}: the first row must be at {header[0]} = 0, got {times[0]!r}")
    if times[-1] > MAX_ROLLOUT_S:
        raise ConfigError(
            f"{path}: the last row ends the rollout and must be at {header[0]} <= {MAX_ROLLOUT_S:g}, got {times[-1]!r}"
        )
    values = np.asarray(values, dtype=np.float64)
    return np.asarray(times), values[:, 0] if values.shape[1] == 1 else values


def write_csv(path: Path, columns: dict) -> None:
    names = list(columns)
    data = [np.asarray(columns[k]) for k in names]
    with atomic_write(path) as f:
        f.write(",".join(names) + "\n")
        for row in zip(*data):
            f.write(",".join(f"{int(v)}" if isinstance(v, (bool, np.bool_)) else f"{float(v):.9g}" for v in row) + "\n")
