"""The section's geometry and defaults (docs/model.md sections 1.1-1.2), read from assets/section.toml."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kernels.bounds import MAX_SUBSTEPS
from kernels.configfile import ASSETS_DIR, ConfigError, Field, read_toml, validate

SECTION_FILE = ASSETS_DIR / "section.toml"

_POSITIVE = Field(float, low=0.0, low_open=True)
SECTION_SCHEMA = {
    "geometry": {"height_m": _POSITIVE, "horizontal_half_m": _POSITIVE, "diagonal_half_m": _POSITIVE},
    "rods": {
        k: _POSITIVE
        for k in (
            "density_kg_m3",
            "horizontal_outer_m",
            "horizontal_inner_m",
            "diagonal_outer_m",
            "diagonal_inner_m",
            "vertical_outer_m",
            "vertical_inner_m",
        )
    },
    "motion": {
        "phi0_deg": Field(float, low=0.0, high=180.0, low_open=True),
        "phi_latch_deg": Field(float, low=90.0, high=180.0),
        "deploy_time_s": _POSITIVE,
        "episode_s": _POSITIVE,
        "control_dt_s": _POSITIVE,
        "substeps": Field(int, low=1, high=MAX_SUBSTEPS),  # kernels/bounds.py says why
        "u_max_nm": _POSITIVE,
    },
}


def _tube_mass(density, length, outer, inner):
    return density * length * math.pi / 4.0 * (outer**2 - inner**2)


@dataclass(frozen=True)
class SectionGeometry:
    height_m: float
    horizontal_half_m: float
    diagonal_half_m: float
    horizontal_half_mass_kg: float
    diagonal_half_mass_kg: float
    vertical_mass_kg: float
    phi0_rad: float
    phi_latch_rad: float
    deploy_time_s: float
    episode_s: float
    control_dt_s: float
    substeps: int
    u_max_nm: float

    @property
    def episode_steps(self) -> int:
        return int(round(self.episode_s / self.control_dt_s))

    def width_m(self, phi_rad):
        """w = 2a sin(phi/2), the distance between the two verticals."""
        import numpy as np

        return 2.0 * self.horizontal_half_m * np.sin(0.5 * np.asarray(phi_rad))


def load_section(path: str | Path = SECTION_FILE) -> SectionGeometry:
    v = validate(read_toml(path), SECTION_SCHEMA, str(path))
    g, r, m = v["geometry"], v["rods"], v["motion"]
    a, b, h = g["horizontal_half_m"], g["diagonal_half_m"], g["height_m"]
    for part in ("horizontal", "diagonal", "vertical"):
        if r[f"{part}_inner_m"] >= r[f"{part}_outer_m"]:
            raise ConfigError(
                f"{path}: rods.{part}_inner_m must be < rods.{part}_outer_m, got {r[f'{part}_inner_m']!r}"
            )
    # The diagonal V must be able to span the deployed bay's diagonal (2b > sqrt(4a^2 + h^2)).
    if (2 * b) ** 2 <= 4 * a * a + h * h:
        raise ConfigError(
            f"{path}: geometry.diagonal_half_m = {b!r} is too short for the deployed "
            f"diagonal {math.sqrt(4 * a * a + h * h) / 2:.6f} m"
        )
    rho = r["density_kg_m3"]
    return SectionGeometry(
        height_m=h,
        horizontal_half_m=a,
        diagonal_half_m=b,
        horizontal_half_mass_kg=_tube_mass(rho, a, r["horizontal_outer_m"], r["horizontal_inner_m"]),
        diagonal_half_mass_kg=_tube_mass(rho, b, r["diagonal_outer_m"], r["diagonal_inner_m"]),
        vertical_mass_kg=_tube_mass(rho, h, r["vertical_outer_m"], r["vertical_inner_m"]),
        phi0_rad=math.radians(m["phi0_deg"]),
        phi_latch_rad=math.radians(m["phi_latch_deg"]),
        deploy_time_s=m["deploy_time_s"],
        episode_s=m["episode_s"],
        control_dt_s=m["control_dt_s"],
        substeps=m["substeps"],
        u_max_nm=m["u_max_nm"],
    )


# a table of (time, value) rows held from each row's time to the next, on the control grid
def sample_per_step(times: np.ndarray, values: np.ndarray, control_dt_s: float) -> np.ndarray:
    """The value in force at the start of every control step from t = 0 to the last time."""
    n_steps = int(math.floor(times[-1] / control_dt_s + 1e-9))
    starts = np.arange(n_steps) * control_dt_s
    return values[np.searchsorted(times, starts + 1e-12, side="right") - 1]
