"""Export the actor for use outside this project: TorchScript, ONNX and a JSON description.

Input: the raw actor observation, fields listed in policy.json (`phi_rad`, `phidot_rad_s`, and
`t_s` if the case gives the actor time); output: the normalized command a, with the torque
u = u_max * clip(a, 0, 1) at each of the three V hinges.
"""

from __future__ import annotations

import json
from pathlib import Path


def export_policy(runner, out_dir: Path, case, geometry, extra: dict | None = None) -> Path:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runner.export_policy_to_jit(str(out_dir), "policy.pt")
    runner.export_policy_to_onnx(str(out_dir), "policy.onnx")
    inputs = ["phi_rad", "phidot_rad_s"] + (["t_s"] if case.observation.get("actor_time") else [])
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
        **(extra or {}),
    }
    (out_dir / "policy.json").write_text(json.dumps(description, indent=1, default=float) + "\n")
    return out_dir
