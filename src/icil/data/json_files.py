"""JSON files icil reads back (dataset manifests, policies): a missing, damaged or wrongly typed
file or field is an ``IcilError`` naming the file and the field, never a traceback."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from icil.errors import IcilError, one_line

_INT32 = np.iinfo(np.int32)


def read_json_object(file: Path, hint: str) -> dict[str, Any]:
    """The JSON object in ``file``: a missing, unreadable, non-UTF-8 or non-object file is an IcilError."""
    if not file.is_file():
        raise IcilError(f"{file}: file not found ({hint})")
    try:
        text = file.read_bytes().decode("utf-8")
    except OSError as error:
        raise IcilError(f"{file}: cannot read the file ({one_line(error.strerror)})") from None
    except UnicodeDecodeError as error:
        raise IcilError(f"{file}: not UTF-8 text (byte {error.start}); {hint}") from None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as error:
        raise IcilError(f"{file}: not valid JSON ({one_line(error)})") from None
    except RecursionError:
        raise IcilError(f"{file}: not valid JSON (nested too deeply)") from None
    if not isinstance(value, dict):
        raise IcilError(f"{file}: must hold a JSON object {{...}}, got {type(value).__name__}; {hint}")
    return value


def json_int(value: Any, file: Path, name: str, minimum: int) -> int:
    """An integer field of a JSON file, at least ``minimum`` (2.7, "2", true are refused, not cast)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise IcilError(f"{file}: field '{name}' must be an integer, got {value!r}")
    if not minimum <= value <= _INT32.max:
        raise IcilError(
            f"{file}: field '{name}' must be an integer in [{minimum}, {_INT32.max}], got {value}"
        )
    return value
