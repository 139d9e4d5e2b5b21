"""Exported policies: policy.json beside a policy file, the policy module (torch.export .pt2 or
TorchScript), and the checks that refuse a file that does not fit before any simulation.

torch (train.ppo.export) is imported when a policy is loaded, after the flags were checked.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from train.cli import UsageError, read_json

SECTION_INPUTS = (["phi_rad", "phidot_rad_s"], ["phi_rad", "phidot_rad_s", "t_s"])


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
    from envs.cases import CASE_NUMBERS  # deferred: envs.cases loads torch and Warp; --help does not

    if isinstance(case, bool) or case not in CASE_NUMBERS:
        raise UsageError(
            f"{meta_path}: policy.json case must be one of {', '.join(map(str, CASE_NUMBERS))}, got {case!r}"
        )
    if not isinstance(meta.get("paper_form", False), bool):
        raise UsageError(f"{meta_path}: policy.json paper_form must be true or false, got {meta['paper_form']!r}")
    if not isinstance(meta.get("case_file"), (str, type(None))):
        raise UsageError(f"{meta_path}: policy.json case_file must be a path or null, got {meta['case_file']!r}")
    return meta_path, meta


def policy_case(meta: dict, meta_path="policy.json", note=None):
    """The case a section policy was trained on: its case file where it is here (else the case
    number's, and `note` is told so), with the observation policy.json lists (a --case-file run
    may have added time to a case that does not) and the tracking law its residual acts over."""
    import dataclasses

    from envs.cases import load_case, load_case_file
    from envs.controllers.tracking import TRACKING_SCHEMA, settings_from_table
    from kernels.configfile import ConfigError, validate

    paper_form = bool(meta.get("paper_form", False))
    case_file = meta.get("case_file")
    if case_file and Path(case_file).is_file():
        case = load_case_file(case_file, paper_form=paper_form)
    else:
        if case_file and note:
            number = meta.get("case", 3)
            note(f"note: the policy's case file {case_file} is not here; episode returns use case {number}'s reward")
        case = load_case(int(meta.get("case", 3)), paper_form=paper_form)
    record = meta.get("tracking")
    if record is not None and not isinstance(record, dict):
        raise UsageError(f"{meta_path}: policy.json tracking must be a table of the law's settings, got {record!r}")
    try:
        checked = validate({"tracking": record or {}}, {"tracking": TRACKING_SCHEMA}, f"{meta_path}: policy.json")
        tracking = settings_from_table(record, checked["tracking"], f"{meta_path}: policy.json")
    except ConfigError as err:
        raise UsageError(str(err)) from None
    observation = {**case.observation, "actor_time": "t_s" in meta["inputs"]}
    return dataclasses.replace(case, observation=observation, tracking=tracking)


def load_module(path: str | Path, device: str = "cpu", flag: str = "--policy"):
    """The policy module in `path`: a torch.export program (.pt2) or TorchScript (any other name),
    loaded without torch's deprecation warnings; UsageError naming the file if it is neither."""
    import torch  # deferred, as in probe_policy: the commands' --help and argument checks stay fast

    from train.ppo.export import quiet_torch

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
