"""truss-eval: run an exported policy and report the deployment at each friction.

    truss-eval --policy RUNDIR/exported/policy.pt --friction-nms 0.0005,0.001,0.0015
               [--plots DIR] [--json FILE] [--mcap FILE [--mcap-envs 0,1]] [--device cpu]
    truss-eval --structure ring --sections 24 --policy P ...     (the full ring)
    truss-eval --policy P|--baseline B --mismatch AXIS [--draws 1000] [--seed 0] [--json F]
                                                  (random model-to-real mismatches: train/robustness.py)

For each friction: latch time, latch velocity, peak torque and control energy (the work of the
three hinge torques). --plots writes what the paper plots: phi and phidot against time, the
torque against time, and, when the policy sits in a training run directory, the episode return
against training episodes.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

from train.cli import UsageError, atomic_write, check_writable, parse_float_list, run_main


# what a section policy may observe, in order (policy.json's "inputs")
SECTION_INPUTS = (["phi_rad", "phidot_rad_s"], ["phi_rad", "phidot_rad_s", "t_s"])


def check_section_inputs(meta: dict, flag: str) -> None:
    if meta.get("inputs") not in SECTION_INPUTS:
        raise UsageError(f"{flag}: policy.json inputs must be {SECTION_INPUTS[0]} or {SECTION_INPUTS[1]} for a "
                         f"section policy, got {meta.get('inputs')!r}")


def load_policy(path: str | Path, device: str = "cpu"):
    """A TorchScript policy and its policy.json description (from the same folder)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--policy file not found: {path}")
    meta_path = path.with_name("policy.json")
    if not meta_path.is_file():
        raise UsageError(f"--policy: no policy.json beside {path} (it lists the policy's inputs)")
    meta = json.loads(meta_path.read_text())
    try:
        module = torch.jit.load(str(path), map_location=device)
    except (RuntimeError, ValueError) as err:
        raise UsageError(f"--policy: not a TorchScript file: {path} ({str(err).splitlines()[0]})") from None
    module.eval()
    return module, meta


def file_sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _parse(argv):
    p = argparse.ArgumentParser(prog="truss-eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default=None, help="exported TorchScript policy (policy.json beside it)")
    p.add_argument("--structure", choices=("section", "ring"), default="section")
    p.add_argument("--sections", type=int, default=24, help="ring: number of sections")
    p.add_argument("--friction-nms", default="0.0005,0.001,0.0015", help="comma-separated frictions [N m s]")
    p.add_argument("--device", default="cpu")
    p.add_argument("--plots", default=None, help="write PNG plots into this directory")
    p.add_argument("--json", default=None, help="write the results as JSON")
    p.add_argument("--mcap", default=None, help="log the evaluated rollouts to this MCAP file")
    p.add_argument("--mcap-envs", default="0", help="indices of the evaluated envs (frictions) to log")
    p.add_argument("--ring-policy", default=None, help="ring: a ring-trained policy to compare")
    from train import robustness

    robustness.add_arguments(p)
    return p.parse_args(argv)


def _body(argv):
    args = _parse(argv)
    from train import robustness

    if robustness.wanted(args):
        return robustness.main_robustness(args)
    if args.policy is None:
        raise UsageError("--policy is required")
    frictions = parse_float_list(args.friction_nms, "--friction-nms")
    if min(frictions) < 0:
        raise UsageError(f"--friction-nms must be >= 0, got {min(frictions)!r}")
    if args.json:
        check_writable(args.json, "--json")
    if args.mcap:
        check_writable(args.mcap, "--mcap")
    if args.plots:
        Path(args.plots).mkdir(parents=True, exist_ok=True)
    mcap_envs = [0]
    if args.mcap:
        from train.mcap_log import parse_env_ids

        mcap_envs = parse_env_ids(args.mcap_envs, len(frictions), "--mcap-envs",
                                   what=f"{len(frictions)} env(s), one per friction, indices 0..{len(frictions) - 1}")
    if args.structure == "ring":
        from train.evaluate_ring import main_ring

        return main_ring(args, frictions, mcap_envs)
    policy, meta = load_policy(args.policy, args.device)
    from envs.cases import load_case, load_case_file
    from envs.evaluate import evaluate

    check_section_inputs(meta, "--policy")
    paper_form = bool(meta.get("paper_form", False))
    case_file = meta.get("case_file")
    if case_file and Path(case_file).is_file():
        case = load_case_file(case_file, paper_form=paper_form)
    else:
        if case_file:
            print(f"note: the policy's case file {case_file} is not here; episode returns use case "
                  f"{meta.get('case', 3)}'s reward", file=sys.stderr)
        case = load_case(int(meta.get("case", 3)), paper_form=paper_form)
    # the observation is what the policy was trained on, as policy.json lists it (a --case-file run
    # may have added time to a case that does not)
    case = dataclasses.replace(case, observation={**case.observation, "actor_time": "t_s" in meta["inputs"]})
    logger = None
    if args.mcap:  # opened before simulating and closed whatever happens: a run cut short keeps its log
        from envs.section_env import warp_device
        from kernels.geometry import load_section
        from train.mcap_log import SectionLogger

        logger = SectionLogger(args.mcap, load_section(), mcap_envs, frictions,
                               {"command": "truss-eval", "case_number": case.number, "paper_form": case.paper_form,
                                "seed": 0, "case": {k: v for k, v in case.raw.items()},
                                "policy": {"path": str(args.policy), "sha256": file_sha256(args.policy),
                                           "policy.json": json.dumps(meta)}},
                               sim_dtype="float32", sim_device=warp_device(args.device))
    try:
        deployments = evaluate(lambda obs: policy(obs), case, frictions, device=args.device,
                               on_step=logger.on_eval_step if logger else None)
    finally:
        if logger:
            logger.close()
    print(f"policy {args.policy} (case {case.number}{', paper form' if case.paper_form else ''})")
    print(f"{'friction N m s':>15} {'latch s':>8} {'v_latch rad/s':>14} {'peak torque N m':>16} "
          f"{'energy J':>10} {'success':>8}")
    for d in deployments:
        print(f"{d.friction_nms:>15.5f} {d.t_latch_s:>8.3f} {d.latch_velocity_rad_s:>14.4f} "
              f"{d.peak_torque_nm:>16.3e} {d.control_energy_j:>10.3e} {'yes' if d.success else 'no':>8}")
    if args.json:
        with atomic_write(args.json) as f:
            json.dump({"policy": str(args.policy), "policy_sha256": file_sha256(args.policy), "case": case.number,
                       "deployments": [d.summary() for d in deployments]}, f, indent=1, default=float)
    if args.plots:
        from train.plots import plot_section_deployments, plot_training_history

        written = plot_section_deployments(deployments, Path(args.plots), case)
        history = Path(args.policy).resolve().parent.parent / "history.csv"
        if history.is_file():
            written.append(plot_training_history(history, Path(args.plots)))
        print("plots: " + ", ".join(str(p) for p in written))
    if args.mcap:
        print(f"mcap: {args.mcap}")


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
