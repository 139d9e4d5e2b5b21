"""truss-eval: run an exported policy and report the deployment at each friction.

    truss-eval --policy RUNDIR/exported/policy.pt2 --friction-nms 0.0005,0.001,0.0015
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

from kernels.configfile import ConfigError
from train import robustness
from train.cli import (
    UsageError,
    atomic_write,
    check_device,
    check_distinct,
    check_output_dir,
    check_writable,
    parse_env_ids,
    parse_float_list,
    read_json,
    run_main,
)

# what a section policy may observe, in order (policy.json's "inputs")
SECTION_INPUTS = (["phi_rad", "phidot_rad_s"], ["phi_rad", "phidot_rad_s", "t_s"])
# policy files truss-eval reads: a torch.export program, or TorchScript while torch still loads it
PROGRAM_SUFFIX = ".pt2"


def check_section_inputs(meta: dict, flag: str) -> None:
    if meta.get("inputs") not in SECTION_INPUTS:
        raise UsageError(
            f"{flag}: policy.json inputs must be {SECTION_INPUTS[0]} or {SECTION_INPUTS[1]} for a "
            f"section policy, got {meta.get('inputs')!r}"
        )


def read_policy_json(policy_path: str | Path, flag: str = "--policy") -> tuple[Path, dict]:
    """(path, contents) of the policy.json beside a policy file; UsageError naming the file."""
    meta_path = Path(policy_path).with_name("policy.json")
    if not meta_path.is_file():
        raise UsageError(f"{flag}: no policy.json beside {policy_path} (it lists the policy's inputs)")
    meta = read_json(meta_path, "policy.json")
    if not isinstance(meta, dict):
        raise UsageError(
            f"{meta_path}: policy.json must be a JSON object (inputs, case, ...), got a {type(meta).__name__}"
        )
    inputs = meta.get("inputs")
    if not (isinstance(inputs, list) and inputs and all(isinstance(v, str) for v in inputs)):
        raise UsageError(f"{meta_path}: policy.json inputs must be a list of input names, got {inputs!r}")
    case = meta.get("case", 3)
    from envs.cases import CASE_NUMBERS

    if isinstance(case, bool) or case not in CASE_NUMBERS:
        raise UsageError(
            f"{meta_path}: policy.json case must be one of {', '.join(map(str, CASE_NUMBERS))}, got {case!r}"
        )
    if not isinstance(meta.get("paper_form", False), bool):
        raise UsageError(f"{meta_path}: policy.json paper_form must be true or false, got {meta['paper_form']!r}")
    if not isinstance(meta.get("case_file"), (str, type(None))):
        raise UsageError(f"{meta_path}: policy.json case_file must be a path or null, got {meta['case_file']!r}")
    return meta_path, meta


def load_module(path: str | Path, device: str = "cpu", flag: str = "--policy"):
    """The policy module in `path`: a torch.export program (.pt2) or TorchScript (any other name),
    loaded without torch's deprecation warnings; UsageError naming the file if it is neither."""
    import torch

    from train.export import quiet_torch

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{flag} file not found: {path}")
    if path.suffix == PROGRAM_SUFFIX:
        try:
            with quiet_torch():
                module = torch.export.load(str(path)).module()
        except Exception as err:  # noqa: BLE001  (a damaged file fails anywhere in the unpickler)
            raise UsageError(f"{flag}: not a torch.export program: {path} ({_first_line(err)})") from None
        # a program records the devices it was traced on (CPU): off the CPU it runs there, its inputs
        # and outputs moved (a policy of a few hundred weights: the copies cost nothing)
        return module if device == "cpu" else _OnCpu(module)
    try:
        with quiet_torch():
            module = torch.jit.load(str(path), map_location=device)
    except Exception as err:  # noqa: BLE001
        raise UsageError(
            f"{flag}: not a TorchScript file: {path} ({_first_line(err)}; an exported policy is "
            f"RUNDIR/exported/policy.pt2 or policy.pt)"
        ) from None
    module.eval()
    return module


class _OnCpu:
    """Calls a CPU module with inputs from any device; the output goes back to the input's device."""

    def __init__(self, module):
        self.module = module

    def __call__(self, x):
        return self.module(x.cpu()).to(x.device)

    def parameters(self):
        return self.module.parameters()

    def buffers(self):
        return self.module.buffers()


def _first_line(err: BaseException) -> str:
    """The exception's first sentence, short: enough to tell truncated from foreign."""
    text = str(err).strip().splitlines()
    if not text:
        return type(err).__name__
    first = text[0].split(". ")[0].rstrip(".")
    return f"{type(err).__name__}: {first[:120]}"


def probe_policy(module, num_inputs: int, num_outputs: int, path, flag: str = "--policy") -> None:
    """Run the module on a batch of two zero observations of policy.json's width: a module that
    takes other inputs or gives other outputs is refused now, naming the file, not mid-evaluation."""
    import torch

    x = torch.zeros(2, num_inputs)
    device = next((b.device for b in list(module.parameters()) + list(module.buffers())), torch.device("cpu"))
    try:
        with torch.no_grad():
            y = module(x.to(device))
    except Exception as err:  # noqa: BLE001
        raise UsageError(
            f"{flag}: {path} does not take the {num_inputs} inputs policy.json lists ({_first_line(err)})"
        ) from None
    if not isinstance(y, torch.Tensor) or tuple(y.shape) != (2, num_outputs):
        shape = tuple(y.shape) if isinstance(y, torch.Tensor) else type(y).__name__
        raise UsageError(f"{flag}: {path} gives output {shape} for 2 observations, expected (2, {num_outputs})")


def load_policy(path: str | Path, device: str = "cpu"):
    """A policy module (torch.export .pt2 or TorchScript) and its policy.json (same folder)."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--policy file not found: {path}")
    _, meta = read_policy_json(path)
    return load_module(path, device), meta


def file_sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _parse(argv):
    p = argparse.ArgumentParser(
        prog="truss-eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--policy",
        default=None,
        help="exported policy: policy.pt2 (torch.export) or policy.pt (TorchScript), policy.json beside it",
    )
    p.add_argument("--structure", choices=("section", "ring"), default="section")
    p.add_argument("--sections", default="24", help="ring: number of sections")
    p.add_argument("--friction-nms", default="0.0005,0.001,0.0015", help="comma-separated frictions [N m s]")
    p.add_argument("--device", default="cpu")
    p.add_argument("--plots", default=None, help="write PNG plots into this directory")
    p.add_argument("--json", default=None, help="write the results as JSON")
    p.add_argument("--mcap", default=None, help="log the evaluated rollouts to this MCAP file")
    p.add_argument("--mcap-envs", default="0", help="indices of the evaluated envs (frictions) to log")
    p.add_argument("--ring-policy", default=None, help="ring: a ring-trained policy to compare")
    p.add_argument(
        "--rings-per-friction",
        type=int,
        default=1,
        help="ring: rings per friction in an ensemble of randomized rings (default 1)",
    )
    p.add_argument(
        "--hinge-scatter",
        type=float,
        default=0.0,
        help="ring: each hinge's friction times a factor uniform in 1 +- S (default 0)",
    )
    p.add_argument(
        "--capstan-mu-scale",
        default="1,1",
        metavar="LOW,HIGH",
        help="ring: each ring's real mu_p, uniform in [LOW, HIGH] times the design's (default 1,1)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the random rings (ring ensemble) or of the mismatch draws (default 0)",
    )
    robustness.add_arguments(p)
    return p.parse_args(argv)


def check_outputs(args) -> None:
    """--json, --mcap and --plots, checked before any work (nothing is created)."""
    if args.json:
        check_writable(args.json, "--json")
    if args.mcap:
        check_writable(args.mcap, "--mcap")
    if args.plots:
        check_output_dir(args.plots, "--plots")
    inputs = {"--policy": args.policy, "--ring-policy": args.ring_policy}
    for flag, p in list(inputs.items()):
        if p:
            inputs[f"{flag}'s policy.json"] = Path(p).with_name("policy.json")
    check_distinct({"--json": args.json, "--mcap": args.mcap, "--plots": args.plots}, inputs)


def _body(argv):
    args = _parse(argv)
    if robustness.wanted(args):
        return robustness.main_robustness(args)
    if args.policy is None:
        raise UsageError("--policy is required")
    check_device(args.device)
    if not str(args.sections).strip().isdigit() or not str(args.sections).isascii():
        raise UsageError(f"--sections must be a whole number, got {args.sections!r}")
    args.sections = int(args.sections)
    frictions = parse_float_list(args.friction_nms, "--friction-nms")
    if min(frictions) < 0:
        raise UsageError(f"--friction-nms must be >= 0, got {min(frictions)!r}")
    check_outputs(args)
    mcap_envs = [0]
    if args.mcap:
        mcap_envs = parse_env_ids(
            args.mcap_envs,
            len(frictions),
            "--mcap-envs",
            what=f"{len(frictions)} env(s), one per friction, indices 0..{len(frictions) - 1}",
        )
    if args.structure == "ring":
        from train.evaluate_ring import main_ring

        if not 1 <= args.rings_per_friction <= 4096:
            raise UsageError(f"--rings-per-friction must lie in [1, 4096], got {args.rings_per_friction}")
        scale = parse_float_list(args.capstan_mu_scale, "--capstan-mu-scale")
        if len(scale) != 2:
            raise UsageError(f"--capstan-mu-scale must be LOW,HIGH, got {args.capstan_mu_scale!r}")
        args.capstan_mu_scale = scale
        if not 0 <= args.seed < 2**63:
            raise UsageError(f"--seed must lie in [0, 2^63), got {args.seed}")
        return main_ring(args, frictions, mcap_envs)
    from kernels import section
    from kernels.geometry import load_section

    section.check_friction(frictions, load_section(), "--friction-nms")
    policy, meta = load_policy(args.policy, args.device)
    from envs.cases import load_case, load_case_file
    from envs.evaluate import evaluate

    check_section_inputs(meta, str(Path(args.policy).with_name("policy.json")))
    probe_policy(policy, len(meta["inputs"]), 1, args.policy)
    paper_form = bool(meta.get("paper_form", False))
    case_file = meta.get("case_file")
    if case_file and Path(case_file).is_file():
        case = load_case_file(case_file, paper_form=paper_form)
    else:
        if case_file:
            print(
                f"note: the policy's case file {case_file} is not here; episode returns use case "
                f"{meta.get('case', 3)}'s reward",
                file=sys.stderr,
            )
        case = load_case(int(meta.get("case", 3)), paper_form=paper_form)
    # the observation is what the policy was trained on, as policy.json lists it (a --case-file run
    # may have added time to a case that does not)
    case = dataclasses.replace(case, observation={**case.observation, "actor_time": "t_s" in meta["inputs"]})
    logger = None
    if args.mcap:  # opened before simulating and closed whatever happens: a run cut short keeps its log
        from envs.section_env import warp_device
        from train.mcap.logger import SectionLogger

        logger = SectionLogger(
            args.mcap,
            load_section(),
            mcap_envs,
            frictions,
            {
                "command": "truss-eval",
                "case_number": case.number,
                "paper_form": case.paper_form,
                "seed": 0,
                "case": {k: v for k, v in case.raw.items()},
                "policy": {
                    "path": str(args.policy),
                    "sha256": file_sha256(args.policy),
                    "policy.json": json.dumps(meta),
                },
            },
            sim_dtype="float32",
            sim_device=warp_device(args.device),
        )
    from train.rollout import removed_on_error

    with removed_on_error(args.mcap):
        try:
            deployments = evaluate(
                lambda obs: policy(obs),
                case,
                frictions,
                device=args.device,
                on_step=logger.on_step if logger else None,
            )
        finally:
            if logger:
                logger.close()
    print(f"policy {args.policy} (case {case.number}{', paper form' if case.paper_form else ''})")
    print(
        f"{'friction N m s':>15} {'latch s':>8} {'v_latch rad/s':>14} {'peak torque N m':>16} "
        f"{'energy J':>10} {'success':>8}"
    )
    for d in deployments:
        print(
            f"{d.friction_nms:>15.5f} {d.t_latch_s:>8.3f} {d.latch_velocity_rad_s:>14.4f} "
            f"{d.peak_torque_nm:>16.3e} {d.control_energy_j:>10.3e} {'yes' if d.success else 'no':>8}"
        )
    if args.json:
        with atomic_write(args.json) as f:
            json.dump(
                {
                    "policy": str(args.policy),
                    "policy_sha256": file_sha256(args.policy),
                    "case": case.number,
                    "deployments": [d.summary() for d in deployments],
                },
                f,
                indent=1,
                default=float,
            )
    if args.plots:
        from train.plots import plot_section_deployments, plot_training_history

        written = plot_section_deployments(deployments, Path(args.plots), case)
        history = Path(args.policy).resolve().parent.parent / "history.csv"
        if history.is_file():
            try:
                written.append(plot_training_history(history, Path(args.plots)))
            except ConfigError as err:  # the evaluation stands; the run's log is what is damaged
                print(f"note: no reward plot: {err}", file=sys.stderr)
        print("plots: " + ", ".join(str(p) for p in written))
    if args.mcap:
        print(f"mcap: {args.mcap}")


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
