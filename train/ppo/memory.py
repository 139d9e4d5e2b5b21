"""truss-train's memory check: refuse, before allocating, a run whose envs and rollout cannot fit."""

from __future__ import annotations

from train.cli import UsageError

MEMORY_SHARE = 0.9  # of the memory available now that the envs and a rollout may take


# Bytes per env, estimated from the peak RSS of short CPU runs (docs/training.md, "Memory"): a fixed
# part (state arrays, torch views, the env's buffers) and, per rollout step, the PPO storage and
# update, which grows with the ring's sections (a section env counts as one).
BYTES_PER_ENV = 4096


BYTES_PER_ENV_STEP = 300


BYTES_PER_SECTION_STEP = 70


def available_memory_bytes(device: str) -> int | None:
    """Free memory on the device the envs live on: the GPU's, or MemAvailable of /proc/meminfo."""
    if device.startswith("cuda"):
        import torch  # deferred: only a CUDA run asks, and the CPU check runs without torch

        return int(torch.cuda.mem_get_info(torch.device(device))[0])
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None  # not Linux: no check


# What an evaluation keeps per deployed env (section, or ring of N sections) and control step on the
# host: phi, phidot, the tension arriving, the command, each float64, and the copies of them each
# envs.evaluate.Deployment holds (8 numbers).
BYTES_PER_EVAL_SECTION_STEP = 64


def check_evaluation_memory(envs: int, steps: int, sections: int, what: str) -> None:
    """Refuse, before allocating, an evaluation whose envs (draws, rings) and their recorded
    episodes cannot fit in the host's memory."""
    check_fits(envs * (BYTES_PER_ENV + steps * sections * BYTES_PER_EVAL_SECTION_STEP), "cpu", what)


def check_memory(num_envs: int, steps: int, sections: int, device: str, processes: int = 1) -> None:
    """Refuse, before allocating, a run whose envs and rollout cannot fit in memory."""
    need = num_envs * (BYTES_PER_ENV + steps * (BYTES_PER_ENV_STEP + BYTES_PER_SECTION_STEP * sections))
    if device == "cpu":
        need *= processes  # torchrun's CPU processes share the machine's memory
    what = f"{num_envs} rings of {sections} sections" if sections > 1 else f"{num_envs} envs"
    check_fits(need, device, f"--num-envs {num_envs}: {what} with {steps} steps per iteration")


def check_fits(need_bytes: float, device: str, what: str) -> None:
    """UsageError `what` need about N GB, more than the memory available on `device` (MEMORY_SHARE
    of it); nothing where the free memory is unknown. The one memory check of every command."""
    free = available_memory_bytes(device)
    if free is not None and need_bytes > MEMORY_SHARE * free:
        raise UsageError(
            f"{what} need about {need_bytes / 1e9:.3g} GB, more than the {free / 1e9:.3g} GB available on {device}"
        )
