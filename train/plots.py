"""PNG plots of what the paper plots: state and torque against time, reward against episode."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kernels.configfile import ConfigError  # noqa: E402
from train.cli import read_csv_rows  # noqa: E402


def plot_section_deployments(deployments, out_dir: Path, case) -> list[Path]:
    """deployments: envs.evaluate.Deployment of the section (one section each, command the torque)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, (ax_phi, ax_v, ax_u) = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for d in deployments:
        label = f"c = {d.friction_nms:g} N m s" + (
            f", latch {d.t_latch_s[0]:.2f} s @ {d.latch_velocity_rad_s[0]:.3f} rad/s" if d.latched[0] else ", no latch"
        )
        ax_phi.plot(d.t_s, np.degrees(d.phi_rad[:, 0]), label=label)
        ax_v.plot(d.t_s, d.phidot_rad_s[:, 0])
        ax_u.step(d.t_s[:-1], d.command[:, 0] * 1e3, where="post")
    ax_phi.axvline(10.0, color="k", lw=0.8, ls="--")
    ax_phi.set_ylabel("phi [deg]")
    ax_phi.legend(fontsize=8)
    ax_phi.set_title(f"case {case.number}{' (paper form)' if case.paper_form else ''}: state and torque")
    ax_v.set_ylabel("phidot [rad/s]")
    ax_u.set_ylabel("torque u [mN m]")
    ax_u.set_xlabel("t [s]")
    for ax in (ax_phi, ax_v, ax_u):
        ax.grid(alpha=0.3)
    path = out_dir / f"case{case.number}_state_torque.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def plot_training_history(history_csv: Path, out_dir: Path) -> Path:
    rows = read_csv_rows(history_csv)
    header = [c.strip() for c in rows[0]] if rows else []
    if "episodes" not in header or "mean_return" not in header:
        raise ConfigError(f"{history_csv}: no episodes and mean_return columns (header {','.join(header)!r})")
    e, r = header.index("episodes"), header.index("mean_return")
    try:
        data = np.array([[float(row[e]), float(row[r])] for row in rows[1:] if any(c.strip() for c in row)])
    except (IndexError, ValueError):
        raise ConfigError(f"{history_csv}: a row is short or not numbers") from None
    episodes, ret = (data[:, 0], data[:, 1]) if data.size else (np.empty(0), np.empty(0))
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(episodes, ret)
    ax.set_xlabel("training episodes")
    ax.set_ylabel("mean episode return")
    ax.set_title("reward against episode")
    ax.grid(alpha=0.3)
    path = out_dir / "reward_vs_episode.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
