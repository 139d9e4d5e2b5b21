"""The structures the commands run, by name: `get_structure("section")`, `get_structure("ring")`.

A structure (train/structures/base.py) gives truss-train its training hooks, truss-eval its
evaluation, truss-rollout its open-loop rollout from a CSV and truss-bench its kernel timing;
each command takes the structure by name (--structure) and is the same for both.
"""

from __future__ import annotations

from train.cli import UsageError
from train.structures.base import Structure
from train.structures.ring import RING
from train.structures.section import SECTION

STRUCTURES: dict[str, Structure] = {"section": SECTION, "ring": RING}


def get_structure(name, flag: str = "--structure") -> Structure:
    """The structure of that name; UsageError (one line) naming the known ones otherwise."""
    if name not in STRUCTURES:
        raise UsageError(f"{flag} must be {' or '.join(STRUCTURES)}, got {name!r}")
    return STRUCTURES[name]
