"""Export the actor for use outside this project: a torch.export program, ONNX, TorchScript and a
JSON description.

Input: the raw actor observation, fields listed in policy.json (`phi_rad`, `phidot_rad_s`, and
`t_s` if the case gives the actor time); output: the normalized command a, with the torque
u = u_max * clip(a, 0, 1) at each of the three V hinges.

Files: `policy.pt2` (torch.export.save; load with torch.export.load(path).module()), `policy.onnx`,
`policy.pt` (TorchScript: torch 2.13 deprecates torch.jit.script and torch.jit.load; written as
long as this torch still scripts the actor) and `policy.json`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys
import warnings
from pathlib import Path

# the exporters' own chatter, not the user's business: the ONNX exporter logs "torchvision is not
# installed. Skipping torchvision::nms" and friends, and warns of its own deprecated internals
_QUIET_LOGGERS = ("torch.onnx", "torch.export", "torch._export", "torch._dynamo", "torch.fx")


@contextlib.contextmanager
def quiet_torch():
    """Hold the exporters' warnings (Deprecation, Future, User) and their INFO/WARNING log lines."""
    saved = [(logging.getLogger(name), logging.getLogger(name).level) for name in _QUIET_LOGGERS]
    for logger, _ in saved:
        logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            for category in (DeprecationWarning, FutureWarning, UserWarning):
                warnings.simplefilter("ignore", category)
            yield
    finally:
        for logger, level in saved:
            logger.setLevel(level)


def export_program(module, example_inputs: tuple, path: str | Path) -> Path:
    """torch.export.export of `module` (batch dimension dynamic) saved with torch.export.save."""
    import torch

    path = Path(path)
    module = module.cpu().eval()
    batch = torch.export.Dim("batch", min=1, max=1 << 24)
    with quiet_torch():
        program = torch.export.export(
            module, tuple(example_inputs), dynamic_shapes=tuple({0: batch} for _ in example_inputs), strict=False
        )
        torch.export.save(program, str(path))
    return path


def export_runner(runner, out_dir: str | Path, example_inputs: tuple) -> list[Path]:
    """policy.pt2, policy.onnx and policy.pt of the runner's actor in `out_dir`, quietly.

    example_inputs: a batch of actor observations (batch >= 2, so that torch.export keeps the
    batch dimension free). TorchScript is skipped, with a note, where this torch cannot script."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [export_program(runner.alg.get_policy().as_jit(), example_inputs, out_dir / "policy.pt2")]
    with quiet_torch():
        runner.export_policy_to_onnx(str(out_dir), "policy.onnx")
    written.append(out_dir / "policy.onnx")
    try:
        with quiet_torch():
            runner.export_policy_to_jit(str(out_dir), "policy.pt")
        written.append(out_dir / "policy.pt")
    except Exception as err:  # noqa: BLE001  (a torch that no longer scripts: the program stays)
        with contextlib.suppress(OSError):
            (out_dir / "policy.pt").unlink()
        print(
            f"note: no TorchScript export with this torch ({type(err).__name__}); policy.pt2 and "
            f"policy.onnx are written",
            file=sys.stderr,
        )
    return written


def section_example_inputs(num_inputs: int) -> tuple:
    """Two section observations [phi_rad, phidot_rad_s(, t_s)] inside the deployment's range."""
    import torch

    x = torch.tensor([[0.17, 0.0, 0.0], [3.0, 0.5, 10.0]])[:, :num_inputs].contiguous()
    return (x,)


def ring_example_inputs(sections: int, actor_time: bool) -> tuple:
    """Two ring observations (every section's [phi_k, phidot_k], t_s last if the actor observes it)."""
    import torch

    rows = []
    for phi, phidot, t in ((0.17, 0.0, 0.0), (3.0, 0.5, 10.0)):
        pairs = torch.stack([torch.linspace(phi, min(phi + 0.1, 3.1), sections), torch.full((sections,), phidot)], -1)
        rows.append(torch.cat([pairs.reshape(-1), torch.tensor([t])]) if actor_time else pairs.reshape(-1))
    return (torch.stack(rows),)


def export_policy(runner, out_dir: Path, case, geometry, extra: dict | None = None) -> Path:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    inputs = ["phi_rad", "phidot_rad_s"] + (["t_s"] if case.observation.get("actor_time") else [])
    export_runner(runner, out_dir, section_example_inputs(len(inputs)))
    description = {
        "inputs": inputs,
        "input_shape": [None, len(inputs)],
        "output": "a",
        "torque": "u_nm = u_max_nm * clip(a, 0, 1) at each of the three V hinges",
        "u_max_nm": geometry.u_max_nm,
        "control_period_s": geometry.control_dt_s,
        "deploy_time_s": geometry.deploy_time_s,
        "phi0_deg": round(geometry.phi0_rad * 180 / 3.141592653589793, 9),
        "t_s": "seconds since the start of the deployment",
        "case": case.number,
        "case_file": str(Path(case.source).resolve()) if case.source else None,  # truss-eval reads its reward
        "paper_form": case.paper_form,
        "cost": case.cost,
        "files": {"program": "policy.pt2", "onnx": "policy.onnx", "torchscript": "policy.pt"},
        **(extra or {}),
    }
    if (
        case.tracking.enabled
    ):  # the deployed controller is the law plus this policy's residual (envs/controllers/tracking.py)
        description["torque"] = (
            "u_nm = u_max_nm * clip(u_law_nm / u_max_nm + residual * (2 clip(a, 0, 1) - 1), 0, 1), "
            "u_law_nm the tracking law of `tracking`"
        )
        description["tracking"] = case.tracking.as_dict()
    (out_dir / "policy.json").write_text(json.dumps(description, indent=1, default=float) + "\n")
    return out_dir
