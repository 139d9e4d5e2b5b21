"""The Foxglove layouts of the logs: assets/foxglove/section.json and ring.json, the files Foxglove's
"Import from file" takes (docs/mcap-foxglove.md says what each panel shows).

Every log names its structure's layout and carries it:

    metadata record "foxglove"   layout: the shipped file, relative to the repository root
                                 (assets/foxglove/ring.json), attachment: ATTACHMENT, sha256: of
                                 the layout's bytes
    attachment ATTACHMENT        the layout file's bytes as shipped (media type application/json,
                                 log time 0), written before the first message: a run killed
                                 outright keeps it

`truss-mcap layout FILE.mcap --out LAYOUT.json` writes the attached layout back out.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from kernels.configfile import ASSETS_DIR

LAYOUT_DIR = ASSETS_DIR / "foxglove"
LAYOUT_FILES = {"section": "section.json", "ring": "ring.json"}
METADATA_NAME = "foxglove"
ATTACHMENT_NAME = "foxglove-layout.json"
MEDIA_TYPE = "application/json"


def layout_path(structure: str) -> Path:
    """The shipped layout of a structure ("section" or "ring")."""
    if structure not in LAYOUT_FILES:
        raise ValueError(f"no Foxglove layout for structure {structure!r}: one of {', '.join(LAYOUT_FILES)}")
    return LAYOUT_DIR / LAYOUT_FILES[structure]


def layout_record(structure: str) -> tuple[dict[str, str], bytes]:
    """(the "foxglove" metadata record, the layout file's bytes) a log of `structure` carries."""
    path = layout_path(structure)
    data = path.read_bytes()
    record = {
        "layout": path.relative_to(ASSETS_DIR.parent).as_posix(),
        "attachment": ATTACHMENT_NAME,
        "sha256": hashlib.sha256(data).hexdigest(),
    }
    return record, data
