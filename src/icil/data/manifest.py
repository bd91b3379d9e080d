"""A dataset's ``manifest.json``: its schema version and the fields the loader reads, each checked
for type and range (a wrong one is an ``IcilError`` naming the file and the field)."""

from __future__ import annotations

import re
import reprlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from icil.data.json_files import json_int
from icil.data.transitions import OPTIONAL_FIELDS
from icil.errors import IcilError

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class ManifestFields:
    """The manifest fields the loader uses, each checked for type and range."""

    env_names: tuple[str, ...]
    n_actions: int
    obs_dim: int
    files: dict[str, str]
    counts: dict[str, int] | None
    optional_fields: tuple[str, ...]

    @classmethod
    def parse(cls, manifest: Mapping[str, Any], file: Path) -> ManifestFields:
        for key in ("schema_version", "env_names", "n_actions", "obs_dim", "files"):
            if key not in manifest:
                raise IcilError(f"{file}: field '{key}' is missing")
        if manifest["schema_version"] != SCHEMA_VERSION or isinstance(manifest["schema_version"], bool):
            raise IcilError(
                f"{file}: field 'schema_version' is {manifest['schema_version']!r}; "
                f"this version of icil reads schema {SCHEMA_VERSION}"
            )
        names = manifest["env_names"]
        if (
            not isinstance(names, list)
            or not names
            or not all(isinstance(n, str) and n for n in names)
            or len(set(names)) != len(names)
        ):
            raise IcilError(
                f"{file}: field 'env_names' must be a non-empty list of unique names, got {names!r}"
            )
        check_provenance(manifest, file)
        return cls(
            env_names=tuple(names),
            n_actions=json_int(manifest["n_actions"], file, "n_actions", 1),
            obs_dim=json_int(manifest["obs_dim"], file, "obs_dim", 1),
            files=_manifest_files(manifest["files"], names, file),
            counts=_manifest_counts(manifest.get("counts"), names, file),
            optional_fields=_manifest_optional_fields(manifest.get("optional_fields", []), file),
        )


PROVENANCE_FIELDS = ("suite", "table")
"""Manifest fields that ``icil train`` copies into a policy's ``info``: objects (or null), as the
policy loader requires."""


def check_provenance(manifest: Mapping[str, Any], file: Path) -> None:
    """Refuse a manifest whose suite or table record is not an object (or null): a policy trained
    on it could not be loaded."""
    for key in PROVENANCE_FIELDS:
        value = manifest.get(key)
        if value is not None and not isinstance(value, dict):
            raise IcilError(
                f"{file}: field '{key}' must be an object (as 'icil collect' writes it) or null, "
                f"got {reprlib.repr(value)}"
            )


def _manifest_optional_fields(value: Any, file: Path) -> tuple[str, ...]:
    """The optional fields every archive holds (absent in datasets made before icil kept them)."""
    known = list(OPTIONAL_FIELDS)
    if (
        not isinstance(value, list)
        or not all(isinstance(name, str) and name in known for name in value)
        or len(set(value)) != len(value)
    ):
        raise IcilError(f"{file}: field 'optional_fields' must list some of {known}, got {value!r}")
    return tuple(name for name in known if name in value)


def _manifest_files(files: Any, names: list[str], file: Path) -> dict[str, str]:
    """Each environment's archive: a plain ``.npz`` file name inside the dataset directory."""
    if not isinstance(files, dict):
        raise IcilError(f"{file}: field 'files' must be an object {{env: file name}}, got {files!r}")
    chosen = {}
    for name in names:
        entry = files.get(name, f"{name}.npz")
        if not is_archive_name(entry):
            raise IcilError(
                f"{file}: field 'files' entry for '{name}' must be a .npz file name inside the dataset "
                f"directory, got {entry!r}"
            )
        chosen[name] = entry
    return chosen


def is_archive_name(entry: Any) -> bool:
    """A plain ``.npz`` file name: no directory part, no leading dot, no control characters."""
    return (
        isinstance(entry, str)
        and entry.endswith(".npz")
        and not entry.startswith(".")
        and not re.search(r"[/\\\x00-\x1f\x7f]", entry)
    )


def _manifest_counts(counts: Any, names: list[str], file: Path) -> dict[str, int] | None:
    if counts is None:
        return None
    if not isinstance(counts, dict) or set(counts) != set(names):
        raise IcilError(f"{file}: field 'counts' must give the rows of each of {names}, got {counts!r}")
    return {name: json_int(counts[name], file, f"counts.{name}", 0) for name in names}
