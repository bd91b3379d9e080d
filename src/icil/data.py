"""Demonstrations: the frozen, validated ``Transitions`` type and the dataset directory format.

A dataset directory holds ``manifest.json`` (schema version, suite, environment names and their
spurious-feature parameters, expert, seeds, package versions) and one compressed ``<env>.npz`` per
environment. Arrays are read with ``zipfile`` and ``numpy.lib.format`` and never unpickled; every
problem with a dataset (a damaged archive, a wrong field, a manifest that does not match the arrays)
is an ``IcilError`` naming the file and the field. Rewards and truncation flags are optional fields
(datasets collected before icil kept them, and tables, have none); the manifest's ``optional_fields``
lists the ones a dataset holds, and older icil versions read such a dataset without them.
"""

from __future__ import annotations

import json
import math
import re
import reprlib
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn, Self

import numpy as np

from icil.errors import IcilError, one_line
from icil.io import not_empty, staged_output

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
_NPZ_MAGIC = b"PK\x03\x04"  # what numpy.load takes as an .npz (zip) archive
_NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
_INT32 = np.iinfo(np.int32)
MAX_ENV_NAME = 200
"""Bytes of an environment (site) name at most: it names the environment's ``.npz`` file."""

_FIELDS: dict[str, tuple[type, int]] = {
    # name: (dtype, number of dimensions)
    "obs": (np.float32, 2),
    "actions": (np.int32, 1),
    "next_obs": (np.float32, 2),
    "terminated": (np.bool_, 1),
    "env_ids": (np.int32, 1),
    "episode_ids": (np.int32, 1),
    "timesteps": (np.int32, 1),
}
_OPTIONAL_FIELDS: dict[str, tuple[type, int]] = {
    "rewards": (np.float32, 1),
    "truncated": (np.bool_, 1),
}


class EnvRows:
    """What every kind of transitions says about its environments (``env_ids`` into ``env_names``);
    ``for_env`` needs the class's ``select``."""

    @property
    def n_envs(self) -> int:
        return len(self.env_names)

    def env_counts(self) -> np.ndarray:
        """Number of transitions of each environment, in ``env_names`` order."""
        return np.bincount(self.env_ids, minlength=self.n_envs)

    def require_every_env(self) -> None:
        """Refuse transitions where an environment of ``env_names`` has no rows."""
        empty = [name for name, count in zip(self.env_names, self.env_counts(), strict=True) if count == 0]
        if empty:
            raise IcilError(
                f"{self.source}: environment(s) {', '.join(map(repr, empty))} have no rows; "
                "every training environment needs demonstrations"
            )

    def for_env(self, env: int | str) -> Self:
        index = self.env_names.index(env) if isinstance(env, str) else env
        return self.select(self.env_ids == index)


@dataclass(frozen=True)
class Transitions(EnvRows):
    """Expert transitions ``(x_t, a_t, x_{t+stride})`` pooled over environments.

    ``env_ids[i]`` indexes ``env_names``; ``episode_ids`` are unique within an environment;
    ``terminated[i]`` says that ``next_obs[i]`` is a terminal observation. The optional
    ``rewards[i]`` is the reward collected from ``obs[i]`` to ``next_obs[i]`` and ``truncated[i]``
    says that the episode was cut (a time limit) at ``next_obs[i]``; both are None where the source
    had none (keyword-only). Arrays are read-only copies, validated on construction: a bad array
    raises ``IcilError`` naming the field. Integer
    fields are range-checked before they are cast to int32, so no value wraps around. An
    environment may have no rows (``for_env`` and ``select`` make such subsets); callers that need
    every environment call ``require_every_env``.
    """

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    env_ids: np.ndarray
    episode_ids: np.ndarray
    timesteps: np.ndarray
    env_names: tuple[str, ...]
    n_actions: int
    source: str = field(default="<memory>", compare=False)
    rewards: np.ndarray | None = field(default=None, kw_only=True)
    truncated: np.ndarray | None = field(default=None, kw_only=True)

    def __post_init__(self) -> None:
        kinds = {**_FIELDS, **{k: v for k, v in _OPTIONAL_FIELDS.items() if getattr(self, k) is not None}}
        raw = {name: self._field(name, dtype, ndim) for name, (dtype, ndim) in kinds.items()}
        object.__setattr__(self, "env_names", tuple(self.env_names))
        object.__setattr__(self, "n_actions", self._n_actions())
        self._check_sizes(raw)
        self._check_ranges(raw)
        for name, (dtype, _) in kinds.items():
            with np.errstate(over="ignore"):  # floats beyond float32 become inf, refused just below
                value = raw[name].astype(dtype, copy=True)
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        for name in ("obs", "next_obs", "rewards"):
            value = getattr(self, name)
            if value is None:
                continue
            finite = np.isfinite(value)
            bad = ~(finite.all(axis=1) if finite.ndim == 2 else finite)
            if bad.any():
                raise IcilError(
                    f"{self.source}: field '{name}' has non-finite values in rows {_rows(bad)} "
                    "(NaN, inf or beyond the float32 range)"
                )

    def _field(self, name: str, dtype: type, ndim: int) -> np.ndarray:
        """The field as given, with its dimensions and kind of dtype checked (not yet cast)."""
        value = np.asarray(getattr(self, name))
        if value.ndim != ndim:
            raise IcilError(
                f"{self.source}: field '{name}' must have {ndim} dimension(s), got shape {value.shape}"
            )
        if dtype is np.bool_:
            if value.dtype != np.bool_:
                raise IcilError(f"{self.source}: field '{name}' must be boolean, got {value.dtype}")
        elif np.issubdtype(dtype, np.integer):
            if not np.issubdtype(value.dtype, np.integer):
                raise IcilError(f"{self.source}: field '{name}' must hold integers, got {value.dtype}")
        elif not np.issubdtype(value.dtype, np.floating):
            raise IcilError(f"{self.source}: field '{name}' must hold floats, got {value.dtype}")
        return value

    def _n_actions(self) -> int:
        value = self.n_actions
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise IcilError(f"{self.source}: field 'n_actions' must be an integer, got {value!r}")
        if not 1 <= value <= _INT32.max:
            raise IcilError(f"{self.source}: field 'n_actions' must be positive, got {value}")
        return int(value)

    def _check_sizes(self, raw: dict[str, np.ndarray]) -> None:
        n = len(raw["obs"])
        for name, value in raw.items():
            if len(value) != n:
                raise IcilError(f"{self.source}: field '{name}' has {len(value)} rows, 'obs' has {n}")
        if raw["next_obs"].shape != raw["obs"].shape:
            raise IcilError(
                f"{self.source}: field 'next_obs' has shape {raw['next_obs'].shape}, "
                f"'obs' has {raw['obs'].shape}"
            )
        names = self.env_names
        if not names or len(set(names)) != len(names) or not all(isinstance(n, str) and n for n in names):
            raise IcilError(
                f"{self.source}: field 'env_names' must be non-empty, unique strings, got {names!r}"
            )

    def _check_ranges(self, raw: dict[str, np.ndarray]) -> None:
        """Range checks on the values as given: a cast first would wrap 2**32 to 0."""
        limits = {
            "actions": (0, self.n_actions),
            "env_ids": (0, len(self.env_names)),
            "episode_ids": (_INT32.min, _INT32.max + 1),
            "timesteps": (0, _INT32.max + 1),
        }
        for name, (low, high) in limits.items():
            bad = (raw[name] < low) | (raw[name] >= high)
            if bad.any():
                raise IcilError(f"{self.source}: field '{name}' outside [{low}, {high}) in rows {_rows(bad)}")

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def obs_dim(self) -> int:
        return self.obs.shape[1]

    @property
    def optional_fields(self) -> tuple[str, ...]:
        """The optional fields (``rewards``, ``truncated``) these transitions hold."""
        return tuple(name for name in _OPTIONAL_FIELDS if getattr(self, name) is not None)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array field, the optional ones included where present."""
        return {name: getattr(self, name) for name in (*_FIELDS, *self.optional_fields)}

    def select(self, mask: np.ndarray) -> Transitions:
        """The transitions where ``mask`` is true (same environment names and fields)."""
        return Transitions(
            **{name: value[mask] for name, value in self.arrays().items()},
            env_names=self.env_names,
            n_actions=self.n_actions,
            source=self.source,
        )

    @staticmethod
    def concatenate(parts: Sequence[Transitions]) -> Transitions:
        """Pool transitions that share environment names and action count."""
        if not parts:
            raise IcilError("cannot concatenate an empty list of Transitions")
        first = parts[0]
        for part in parts[1:]:
            if part.env_names != first.env_names or part.n_actions != first.n_actions:
                raise IcilError(
                    f"cannot pool {part.source} (envs {part.env_names}, {part.n_actions} actions) with "
                    f"{first.source} (envs {first.env_names}, {first.n_actions} actions)"
                )
            if part.optional_fields != first.optional_fields:
                raise IcilError(
                    f"cannot pool {part.source} (optional fields {list(part.optional_fields)}) with "
                    f"{first.source} (optional fields {list(first.optional_fields)})"
                )
        return Transitions(
            **{name: np.concatenate([p.arrays()[name] for p in parts]) for name in first.arrays()},
            env_names=first.env_names,
            n_actions=first.n_actions,
            source=first.source,
        )


def _rows(mask: np.ndarray, limit: int = 10) -> str:
    rows = np.flatnonzero(mask)
    shown = ", ".join(str(r) for r in rows[:limit])
    return shown + (f" ... ({len(rows)} rows)" if len(rows) > limit else "")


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
    unsafe = [name for name in env_names if not _is_archive_name(f"{name}.npz")]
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
            "(icil.frame_data.load_frame_dataset reads it)"
        )
    fields = _ManifestFields.parse(manifest, manifest_path)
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


@dataclass(frozen=True)
class _ManifestFields:
    """The manifest fields the loader uses, each checked for type and range."""

    env_names: tuple[str, ...]
    n_actions: int
    obs_dim: int
    files: dict[str, str]
    counts: dict[str, int] | None
    optional_fields: tuple[str, ...]

    @classmethod
    def parse(cls, manifest: Mapping[str, Any], file: Path) -> _ManifestFields:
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
    known = list(_OPTIONAL_FIELDS)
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
        if not _is_archive_name(entry):
            raise IcilError(
                f"{file}: field 'files' entry for '{name}' must be a .npz file name inside the dataset "
                f"directory, got {entry!r}"
            )
        chosen[name] = entry
    return chosen


def _is_archive_name(entry: Any) -> bool:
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


def _load_env_file(file: Path, index: int, manifest: _ManifestFields) -> Transitions:
    if not file.is_file():
        raise IcilError(f"{file}: file not found (listed in {MANIFEST})")
    arrays = read_npz(file, (*_FIELDS, *manifest.optional_fields))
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


def read_npz(file: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    """The arrays ``names`` of an ``.npz`` archive, read without numpy.load (which would try to
    unpickle a file that is not a zip): an empty, text, pickled, truncated or corrupted file is an
    IcilError naming the file and the field."""
    try:
        with file.open("rb") as stream:
            head = stream.read(len(_NPZ_MAGIC))
    except OSError as error:
        raise IcilError(f"{file}: cannot read the file ({one_line(error.strerror)})") from None
    if not head:
        _damaged(file, "the file is empty, 0 bytes")
    if head != _NPZ_MAGIC:
        kind = "a single .npy array" if head == b"\x93NUM" else "not a zip archive"
        _damaged(file, f"{kind}: it starts with {head!r}")
    try:
        with zipfile.ZipFile(file) as archive:
            members = {info.filename: info for info in archive.infolist()}
            arrays = {}
            for name in names:
                if f"{name}.npy" not in members:
                    raise IcilError(f"{file}: field '{name}' is missing")
                arrays[name] = _read_member(archive, members[f"{name}.npy"], file, name)
            return arrays
    except IcilError:
        raise
    except Exception as error:  # zipfile, zlib and numpy.lib.format raise many types for damaged bytes
        _damaged(file, f"{type(error).__name__}: {one_line(error)}")


def _read_member(archive: zipfile.ZipFile, info: zipfile.ZipInfo, file: Path, name: str) -> np.ndarray:
    with archive.open(info) as member:
        version = np.lib.format.read_magic(member)
        if version not in _NPY_HEADERS:
            _damaged(file, f"field '{name}' is a .npy of unsupported version {version}")
        shape, fortran_order, dtype = _NPY_HEADERS[version](member)
        if dtype.hasobject:
            _damaged(file, f"field '{name}' holds Python objects (pickled data, which icil never loads)")
        expected = math.prod(shape) * dtype.itemsize
        available = info.file_size - member.tell()
        if expected != available:
            _damaged(file, f"field '{name}' declares shape {shape} of {dtype} but holds {available} bytes")
        data = member.read(available)  # reading to the end checks the archive's CRC
    return np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran_order else "C")


def _damaged(file: Path, reason: str) -> NoReturn:
    raise IcilError(f"{file}: not a readable .npz archive ({reason}); re-create it with 'icil collect'")
