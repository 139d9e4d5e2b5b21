"""truss-train checkpoints: reading one (model_best.pt, checkpoint_latest.pt) and checking that an
--init-from checkpoint fits the case's actor, before any simulation."""

from __future__ import annotations

import warnings
import zipfile
from pathlib import Path

from train.cli import UsageError


def first_line(err: BaseException, limit: int = 100) -> str:
    text = str(err).strip().splitlines()
    return (text[0] if text else type(err).__name__)[:limit]


def load_checkpoint(path, flag: str) -> dict:
    """A truss-train checkpoint (model_best.pt, checkpoint_latest.pt), or one line naming the
    file and what was expected: a TorchScript export, an empty, truncated or foreign file."""
    import torch  # deferred: truss-train's flags are checked, and refused, before torch loads

    path = Path(path)
    expected = "a truss-train checkpoint (RUNDIR/model_best.pt or checkpoint_latest.pt)"
    if not path.is_file():
        raise UsageError(f"{flag}: checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise UsageError(f"{flag}: {path} is empty; expected {expected}")
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                if any(n.endswith("constants.pkl") or "/code/" in n for n in z.namelist()):
                    raise UsageError(
                        f"{flag}: {path} is a TorchScript export (exported/policy.pt); expected {expected}"
                    )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            saved = torch.load(path, weights_only=False, map_location="cpu")
    except UsageError:
        raise
    except Exception as err:  # noqa: BLE001  (any unreadable file is bad input)
        raise UsageError(
            f"{flag}: {path} cannot be read as a checkpoint (damaged, truncated or another kind of "
            f"file: {type(err).__name__}); expected {expected}"
        ) from None
    if not isinstance(saved, dict) or not all(
        isinstance(saved.get(k), dict) for k in ("actor_state_dict", "critic_state_dict")
    ):
        raise UsageError(f"{flag}: {path} holds no actor_state_dict and critic_state_dict; expected {expected}")
    for part in ("actor_state_dict", "critic_state_dict"):
        for key, value in saved[part].items():
            if not isinstance(value, torch.Tensor):
                raise UsageError(f"{flag}: {path}: {part} {key!r} is not a tensor; expected {expected}")
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise UsageError(f"{flag}: {path}: {part} {key!r} holds NaN or inf (a damaged checkpoint)")
    return saved


def check_init_from(path, actor_time: bool, structure: str = "ring", residual: bool = False) -> dict:
    """--init-from: a checkpoint whose actor takes the case's inputs (before any simulation).
    Section training takes a section run's, a residual over the tracking law (a case's
    [tracking]) only a residual's; ring training a section run's that commands the torque
    itself, or a ring run's."""
    saved = load_checkpoint(path, "--init-from")
    actor = saved["actor_state_dict"]
    infos = saved.get("infos")
    env_state = infos.get("env_state") if isinstance(infos, dict) else None
    was_residual = isinstance(env_state, dict) and "tracking_start" in env_state  # its env ran the law
    if was_residual and structure == "ring":
        raise UsageError(
            f"--init-from: {path} is a residual over the section's tracking law; ring training starts "
            f"from a section policy that commands the torque itself"
        )
    if structure == "section" and was_residual and not residual:
        raise UsageError(
            f"--init-from: {path} is a residual over the tracking law; train it with a case whose [tracking] is its own"
        )
    if structure == "section" and residual and not was_residual:
        raise UsageError(
            f"--init-from: {path} commands the torque itself; a case with [tracking] trains a residual "
            f"over the law (start it from a residual's checkpoint, or from scratch)"
        )
    if structure == "section" and "context.weight" in actor:
        raise UsageError(
            f"--init-from: {path} is a ring run's checkpoint; section training takes a section "
            f"run's (RUNDIR/model_best.pt)"
        )
    w = actor.get("mlp.shared.0.weight")
    want = 2 + int(actor_time)
    if not hasattr(w, "shape") or len(w.shape) != 2 or w.shape[1] != want:
        got = w.shape[1] if hasattr(w, "shape") and len(w.shape) == 2 else None
        raise UsageError(f"--init-from: expected the paper's actor with {want} inputs (the case's), got {got}: {path}")
    return saved
