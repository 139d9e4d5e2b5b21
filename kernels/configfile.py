"""Reading the project's TOML data files, with every key checked against a schema.

A schema maps each section name to {key: Field}. Unknown sections or keys, missing keys, wrong
types and out-of-range values raise `ConfigError` with a one-line message naming the file, the
key and the value, before any simulation starts.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
RING_FILE = ASSETS_DIR / "ring.toml"  # kernels.ring.load_ring's default: named here, where no Warp loads


class ConfigError(ValueError):
    """A data file or a command-line value that the project refuses, with the reason."""


@dataclass(frozen=True)
class Field:
    kind: type  # float, int, str, bool or list
    low: float | None = None  # inclusive bounds for numbers
    high: float | None = None
    low_open: bool = False  # True: the lower bound itself is refused
    choices: tuple | None = None
    required: bool = True
    default: object = None


def check_value(where: str, value, field: Field):
    """Return `value` converted to the field's type, or raise ConfigError naming `where`."""
    kind = field.kind
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
    elif kind is list:
        if not isinstance(value, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value
        ):
            raise ConfigError(f"{where} must be a list of finite numbers, got {value!r}")
        return [float(v) for v in value]
    elif not isinstance(value, kind):
        raise ConfigError(f"{where} must be of type {kind.__name__}, got {value!r}")
    if field.choices is not None and value not in field.choices:
        raise ConfigError(f"{where} must be one of {', '.join(map(str, field.choices))}, got {value!r}")
    if field.low is not None and (value < field.low or (field.low_open and value == field.low)):
        op = ">" if field.low_open else ">="
        raise ConfigError(f"{where} must be {op} {field.low:g}, got {value!r}")
    if field.high is not None and value > field.high:
        raise ConfigError(f"{where} must be <= {field.high:g}, got {value!r}")
    return value


def read_toml(path: str | Path) -> dict:
    """A TOML file's tables; ConfigError naming the file where it is missing, unreadable, not
    UTF-8 text (binary, UTF-16) or not TOML. A UTF-8 byte-order mark (what some editors write)
    is accepted. Every config file of the project (section.toml, ring.toml, train.toml, cases,
    ring-control files, [mismatch] ranges) is read here."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {err.start}: {err.reason})") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot be read ({err.strerror or type(err).__name__})") from None
    if "\x00" in text:
        raise ConfigError(f"{path}: not a text file (it holds NUL bytes)")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid TOML (nested too deeply)") from None


def read_toml_with_base(path: Path, seen: tuple = ()) -> dict:
    """read_toml's tables over those of the file its top-level `base` names (a path relative to
    the file's folder, itself read so), key by key: a ring-control design varied from another
    keeps one copy of everything it shares (envs/ring_control.py)."""
    data = read_toml(path)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str) or not base.strip():
        raise ConfigError(f"{path}: base must be the path of a file of the same kind, got {base!r}")
    base_path = (path.parent / base).resolve()
    if base_path in seen or base_path == path.resolve():
        raise ConfigError(f"{path}: base = {base!r} leads back to {path.name} (a cycle of bases)")
    if not base_path.is_file():
        raise ConfigError(f"{path}: base = {base!r}: file not found ({base_path})")
    merged = read_toml_with_base(base_path, (*seen, path.resolve()))
    for name, table in data.items():
        if isinstance(table, dict) and isinstance(merged.get(name), dict):
            merged[name] = {**merged[name], **table}
        else:
            merged[name] = table
    return merged


def validate(data: dict, schema: dict, source: str) -> dict:
    """Check a parsed TOML table against `schema`; return {section: {key: value}} with defaults."""
    out = {}
    for section in data:
        if section not in schema:
            raise ConfigError(f"{source}: unknown section [{section}] (known: {', '.join(schema)})")
    for section, fields in schema.items():
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: [{section}] must be a table, got {table!r}")
        for key in table:
            if key not in fields:
                raise ConfigError(f"{source}: unknown key {section}.{key} (known: {', '.join(fields)})")
        values = {}
        for key, field in fields.items():
            if key not in table:
                if field.required:
                    raise ConfigError(f"{source}: missing key {section}.{key}")
                values[key] = field.default
                continue
            values[key] = check_value(f"{source}: {section}.{key}", table[key], field)
        out[section] = values
    return out
