"""The dataset directory: ``Dataset``, and saving and loading ``Transitions`` as one.

A dataset directory holds ``manifest.json`` (schema version, suite, environment names and their
spurious-feature parameters, expert, seeds, package versions; ``icil.data.manifest``) and one
compressed ``<env>.npz`` per environment. Arrays are read with ``zipfile`` and
``numpy.lib.format`` and never unpickled (``icil.data.npz``); every problem with a dataset (a damaged
archive, a wrong field, a manifest that does not match the arrays) is an ``IcilError`` naming the
file and the field. Rewards and truncation flags are optional fields (datasets collected before icil
kept them, and tables, have none); the manifest's ``optional_fields`` lists the ones a dataset
holds, and older icil versions read such a dataset without them.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icil.data.json_files import read_json_object
from icil.data.manifest import MANIFEST, SCHEMA_VERSION, ManifestFields, is_archive_name
from icil.data.npz import read_npz
from icil.data.transitions import FIELDS, Transitions
from icil.errors import IcilError
from icil.io import not_empty, staged_output

MAX_ENV_NAME = 200
"""Bytes of an environment (site) name at most: it names the environment's ``.npz`` file."""


@dataclass(frozen=True)
class Dataset:
    """A loaded dataset directory: the pooled transitions and the manifest they came with."""

    transitions: Transitions
    manifest: Mapping[str, Any]
    path: Path


def save_dataset(path: Path, transitions: Transitions, manifest: Mapping[str, Any]) -> Path:
    """Write ``transitions`` under ``path`` (a new or empty directory) with ``manifest``.

    Refuses to overwrite an existing dataset. Files are written to a temporary directory first
    and moved into place, so an interrupted save leaves nothing half-written.
    """
    fields = {
        "n_actions": int(transitions.n_actions),
        "obs_dim": int(transitions.obs_dim),
        "optional_fields": list(transitions.optional_fields),
        "counts": {
            name: int(c) for name, c in zip(transitions.env_names, transitions.env_counts(), strict=True)
        },
    }
    return write_dataset_dir(
        path, transitions.env_names, lambda index: transitions.for_env(index).arrays(), {**manifest, **fields}
    )


def write_dataset_dir(
    path: Path,
    env_names: Sequence[str],
    env_arrays: Callable[[int], Mapping[str, np.ndarray]],
    manifest: Mapping[str, Any],
) -> Path:
    """A dataset directory at ``path`` (new or empty): ``<env>.npz`` of ``env_arrays(index)`` per
    environment and ``manifest`` with the schema version, environment names and files, written to
    a staging directory and moved into place at once."""
    path = Path(path)
    unsafe = [name for name in env_names if not is_archive_name(f"{name}.npz")]
    if unsafe:
        raise IcilError(
            f"{path}: environment names {unsafe!r} cannot name files (no '/', '\\' or leading '.')"
        )
    long = [name for name in env_names if len(name.encode()) > MAX_ENV_NAME]
    if long:
        raise IcilError(
            f"{path}: environment name {long[0][:40]!r}... is {len(long[0].encode())} bytes long; it names a "
            f"file, so at most {MAX_ENV_NAME} bytes"
        )
    if path.is_dir() and any(path.iterdir()):
        raise not_empty(path)
    with staged_output(path) as staging:  # a link to an empty directory: written where it points
        files = {}
        for index, name in enumerate(env_names):
            files[name] = f"{name}.npz"
            np.savez_compressed(staging / files[name], **env_arrays(index))
        full_manifest = {
            **manifest,
            "schema_version": SCHEMA_VERSION,
            "env_names": list(env_names),
            "files": files,
        }
        (staging / MANIFEST).write_text(json.dumps(full_manifest, indent=2, sort_keys=True) + "\n")
    return path


def load_dataset(path: Path, *, allow_empty_envs: bool = False) -> Dataset:
    """Load and validate a dataset directory written by ``save_dataset``.

    Every environment of the manifest needs rows unless ``allow_empty_envs``; the row counts the
    manifest records must match the arrays. Nothing on disk is changed.
    """
    path = Path(path)
    manifest_path = path / MANIFEST
    manifest = read_json_object(manifest_path, f"is {path} a dataset made by 'icil collect'?")
    if manifest.get("observation") == "frames":
        raise IcilError(
            f"{path}: a dataset of frame stacks (pixels); this takes vector observations "
            "(icil.data.frames.load_frame_dataset reads it)"
        )
    fields = ManifestFields.parse(manifest, manifest_path)
    parts = []
    for index, name in enumerate(fields.env_names):
        file = path / fields.files[name]
        part = _load_env_file(file, index, fields)
        if not allow_empty_envs and len(part) == 0:
            raise IcilError(
                f"{file}: environment '{name}' has no rows; every training environment needs demonstrations"
            )
        if fields.counts is not None and fields.counts[name] != len(part):
            raise IcilError(
                f"{manifest_path}: field 'counts' says environment '{name}' has {fields.counts[name]} rows, "
                f"{file.name} holds {len(part)}; the dataset is incomplete: re-create it"
            )
        parts.append(part)
    return Dataset(transitions=Transitions.concatenate(parts), manifest=manifest, path=path)


def _load_env_file(file: Path, index: int, manifest: ManifestFields) -> Transitions:
    if not file.is_file():
        raise IcilError(f"{file}: file not found (listed in {MANIFEST})")
    arrays = read_npz(file, (*FIELDS, *manifest.optional_fields))
    obs = arrays["obs"]
    if obs.ndim != 2 or obs.shape[1] != manifest.obs_dim:
        raise IcilError(
            f"{file}: field 'obs' has shape {obs.shape}, manifest says obs_dim {manifest.obs_dim}"
        )
    transitions = Transitions(
        **arrays, env_names=manifest.env_names, n_actions=manifest.n_actions, source=str(file)
    )
    if (transitions.env_ids != index).any():
        raise IcilError(f"{file}: field 'env_ids' must all be {index} ({manifest.env_names[index]})")
    return transitions
