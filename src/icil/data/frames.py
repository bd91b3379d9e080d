"""Demonstrations on pixels: every 84x84 frame stored once, observations stacked on the fly.

An observation is a stack of the last 4 frames of its episode (zeros before the first). Storing
stacks would hold each frame 8 times (4 in ``obs``, 4 in ``next_obs``); ``FrameTransitions``
holds the frames once, ``frames[0]`` being the blank frame, and each transition names the 4
frames of its observation and of its next observation by index (``obs_frames``, ``next_frames``,
``(n, 4)``). The training engine gathers a mini-batch's stacks from these indices on the device.

A dataset directory is the one of ``icil.data.store`` (``manifest.json`` with ``"observation":
"frames"``, one compressed ``<env>.npz`` per environment, read without unpickling) and is
validated the same way: a wrong field is an ``IcilError`` naming the file and the field.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icil.data.json_files import read_json_object
from icil.data.manifest import MANIFEST, check_provenance
from icil.data.npz import read_npz
from icil.data.store import Dataset, load_dataset, write_dataset_dir
from icil.data.transitions import (
    EnvRows,
    check_env_names,
    check_finite,
    check_row_counts,
    check_row_ranges,
    checked_field,
    checked_n_actions,
    frozen,
    row_limits,
)
from icil.errors import IcilError

OBSERVATION_KIND = "frames"
FRAME_SHAPE = (84, 84)
STACK = 4
_ROW_FIELDS: dict[str, tuple[type, int]] = {
    "obs_frames": (np.int32, 2),
    "next_frames": (np.int32, 2),
    "actions": (np.int32, 1),
    "terminated": (np.bool_, 1),
    "env_ids": (np.int32, 1),
    "episode_ids": (np.int32, 1),
    "timesteps": (np.int32, 1),
}
_OPTIONAL_ROW_FIELDS: dict[str, tuple[type, int]] = {"rewards": (np.float32, 1), "truncated": (np.bool_, 1)}


@dataclass(frozen=True)
class FrameTransitions(EnvRows):
    """Expert transitions on frame stacks, pooled over environments (see the module docstring).

    The same fields and meaning as ``icil.data.transitions.Transitions`` except ``obs`` and ``next_obs``,
    which are ``frames[obs_frames]`` and ``frames[next_frames]`` (``(n, 4, 84, 84)`` uint8).
    Arrays are read-only copies, validated on construction.
    """

    frames: np.ndarray
    obs_frames: np.ndarray
    next_frames: np.ndarray
    actions: np.ndarray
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
        object.__setattr__(self, "env_names", tuple(self.env_names))
        frames = np.asarray(self.frames)
        if frames.dtype != np.uint8 or frames.ndim != 3 or frames.shape[1:] != FRAME_SHAPE or len(frames) < 1:
            raise IcilError(
                f"{self.source}: field 'frames' must be uint8 frames (F, 84, 84) with F >= 1, "
                f"got {frames.dtype} {frames.shape}"
            )
        if frames[0].any():
            raise IcilError(f"{self.source}: field 'frames' must start with the blank (all-zero) frame")
        if frames.flags.writeable or frames.base is not None:  # else: already a frozen copy (select, for_env)
            object.__setattr__(self, "frames", frozen(frames, np.uint8))
        kinds = {
            **_ROW_FIELDS,
            **{k: v for k, v in _OPTIONAL_ROW_FIELDS.items() if getattr(self, k) is not None},
        }
        raw = {
            name: checked_field(self.source, name, getattr(self, name), *kind) for name, kind in kinds.items()
        }
        object.__setattr__(self, "n_actions", checked_n_actions(self.source, self.n_actions))
        check_row_counts(self.source, raw, "actions")
        for name in ("obs_frames", "next_frames"):
            if raw[name].shape[1] != STACK:
                raise IcilError(
                    f"{self.source}: field '{name}' must name {STACK} frames per row, got {raw[name].shape}"
                )
        check_env_names(self.source, self.env_names)
        in_frames = {name: (0, len(frames)) for name in ("obs_frames", "next_frames")}
        check_row_ranges(self.source, raw, {**row_limits(self.n_actions, self.env_names), **in_frames})
        for name, (dtype, _) in kinds.items():
            object.__setattr__(self, name, frozen(raw[name], dtype))
        if self.rewards is not None:
            check_finite(self.source, "rewards", self.rewards)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return (STACK, *FRAME_SHAPE)

    @property
    def obs_dim(self) -> int:
        return STACK * FRAME_SHAPE[0] * FRAME_SHAPE[1]

    @property
    def obs(self) -> np.ndarray:
        """Every observation's stack ``(n, 4, 84, 84)`` (a copy: for small subsets)."""
        return self.frames[self.obs_frames]

    @property
    def next_obs(self) -> np.ndarray:
        return self.frames[self.next_frames]

    @property
    def optional_fields(self) -> tuple[str, ...]:
        return tuple(name for name in _OPTIONAL_ROW_FIELDS if getattr(self, name) is not None)

    def row_arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in (*_ROW_FIELDS, *self.optional_fields)}

    def select(self, mask: np.ndarray) -> FrameTransitions:
        """The transitions where ``mask`` is true; the frames are kept whole (shared, read-only)."""
        return FrameTransitions(
            self.frames,
            **{name: value[mask] for name, value in self.row_arrays().items()},
            env_names=self.env_names,
            n_actions=self.n_actions,
            source=self.source,
        )

    @staticmethod
    def concatenate(parts: Sequence[FrameTransitions]) -> FrameTransitions:
        """Pool parts that share environment names, action count and optional fields."""
        if not parts:
            raise IcilError("cannot concatenate an empty list of FrameTransitions")
        first = parts[0]
        for part in parts[1:]:
            if (part.env_names, part.n_actions, part.optional_fields) != (
                first.env_names,
                first.n_actions,
                first.optional_fields,
            ):
                raise IcilError(
                    f"cannot pool {part.source} with {first.source}: environments, actions or fields differ"
                )
        offsets = np.cumsum([0] + [len(p.frames) - 1 for p in parts[:-1]])
        frames = np.concatenate([first.frames[:1], *(p.frames[1:] for p in parts)])

        def shifted(part: FrameTransitions, offset: int, name: str) -> np.ndarray:
            index = getattr(part, name)
            return np.where(index == 0, 0, index + offset)  # every part's blank is the one blank

        rows = {
            name: np.concatenate([p.row_arrays()[name] for p in parts])
            for name in first.row_arrays()
            if name not in ("obs_frames", "next_frames")
        }
        for name in ("obs_frames", "next_frames"):
            rows[name] = np.concatenate([shifted(p, o, name) for p, o in zip(parts, offsets, strict=True)])
        return FrameTransitions(
            frames, **rows, env_names=first.env_names, n_actions=first.n_actions, source=first.source
        )


class EpisodeFrames:
    """Builds one environment's ``FrameTransitions`` episode by episode, as frames arrive."""

    def __init__(self) -> None:
        self.frames: list[np.ndarray] = [np.zeros(FRAME_SHAPE, dtype=np.uint8)]
        self.rows: dict[str, list] = {name: [] for name in (*_ROW_FIELDS, *_OPTIONAL_ROW_FIELDS)}

    def add_episode(
        self,
        frames: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        env_id: int,
        episode_id: int,
        terminated: bool,
        truncated: bool,
    ) -> None:
        """An episode of ``T`` actions: its ``T + 1`` frames (the last one after the last action)."""
        steps = len(actions)
        if len(frames) != steps + 1 or len(rewards) != steps:
            raise IcilError(f"an episode of {steps} actions needs {steps + 1} frames and {steps} rewards")
        first = len(self.frames)
        self.frames.extend(np.asarray(frames, dtype=np.uint8))
        index = first + np.arange(steps + 1)
        # the stack of step t: frames t-3..t of this episode, the blank before its first frame
        offsets = np.arange(-STACK + 1, 1)
        stacks = np.where(np.arange(steps + 1)[:, None] + offsets < 0, 0, index[:, None] + offsets)
        rows = self.rows
        rows["obs_frames"].append(stacks[:-1])
        rows["next_frames"].append(stacks[1:])
        rows["actions"].append(np.asarray(actions))
        rows["rewards"].append(np.asarray(rewards, dtype=np.float32))
        last = np.arange(steps) == steps - 1
        rows["terminated"].append(last & terminated)
        rows["truncated"].append(last & truncated)
        rows["env_ids"].append(np.full(steps, env_id))
        rows["episode_ids"].append(np.full(steps, episode_id))
        rows["timesteps"].append(np.arange(steps))

    def build(self, env_names: Sequence[str], n_actions: int, source: str = "<memory>") -> FrameTransitions:
        empty = {name: np.zeros((0, STACK) if name.endswith("frames") else 0) for name in self.rows}
        arrays = {
            name: np.concatenate(parts) if parts else empty[name].astype(_dtype(name))
            for name, parts in self.rows.items()
        }
        return FrameTransitions(
            np.stack(self.frames), **arrays, env_names=tuple(env_names), n_actions=n_actions, source=source
        )


def _dtype(name: str) -> type:
    return {**_ROW_FIELDS, **_OPTIONAL_ROW_FIELDS}[name][0]


def save_frame_dataset(path: Path, transitions: FrameTransitions, manifest: Mapping[str, Any]) -> Path:
    """Write ``transitions`` under ``path`` (new or empty), one archive per environment, atomically."""

    def env_arrays(index: int) -> dict[str, np.ndarray]:
        part = _own_frames(transitions.for_env(index))
        return {"frames": part.frames, **part.row_arrays()}

    fields = {
        "observation": OBSERVATION_KIND,
        "obs_shape": list(transitions.obs_shape),
        "n_actions": transitions.n_actions,
        "optional_fields": list(transitions.optional_fields),
        "counts": dict(zip(transitions.env_names, map(int, transitions.env_counts()), strict=True)),
    }
    return write_dataset_dir(path, transitions.env_names, env_arrays, {**manifest, **fields})


def _own_frames(part: FrameTransitions) -> FrameTransitions:
    """``part`` with only the frames its rows name (renumbered, the blank first)."""
    used = np.unique(np.concatenate([[0], part.obs_frames.ravel(), part.next_frames.ravel()]))
    renumber = np.zeros(len(part.frames), dtype=np.int64)
    renumber[used] = np.arange(len(used))
    rows = part.row_arrays()
    rows["obs_frames"], rows["next_frames"] = renumber[part.obs_frames], renumber[part.next_frames]
    return FrameTransitions(
        part.frames[used], **rows, env_names=part.env_names, n_actions=part.n_actions, source=part.source
    )


def load_frame_dataset(path: Path) -> Dataset:
    """Load and validate a frame dataset written by ``save_frame_dataset``."""
    path = Path(path)
    manifest_path = path / MANIFEST
    manifest = read_json_object(manifest_path, f"is {path} a dataset made by 'icil collect'?")
    if manifest.get("observation") != OBSERVATION_KIND:
        raise IcilError(
            f"{manifest_path}: not a frame dataset (field 'observation' is {manifest.get('observation')!r})"
        )
    check_provenance(manifest, manifest_path)
    try:
        names = [str(n) for n in manifest["env_names"]]
        n_actions = int(manifest["n_actions"])
        files = {name: manifest["files"][name] for name in names}
        optional = [f for f in manifest.get("optional_fields", []) if f in _OPTIONAL_ROW_FIELDS]
    except (KeyError, TypeError, ValueError) as error:
        raise IcilError(
            f"{manifest_path}: field {error} is missing or malformed; re-create the dataset"
        ) from None
    parts = []
    for index, name in enumerate(names):
        file = path / files[name]
        if Path(files[name]).name != files[name] or not file.is_file():
            raise IcilError(
                f"{manifest_path}: field 'files' names {files[name]!r}, which is not a file of the dataset"
            )
        arrays = read_npz(file, ["frames", *_ROW_FIELDS, *optional])
        part = FrameTransitions(
            arrays.pop("frames"), **arrays, env_names=names, n_actions=n_actions, source=str(file)
        )
        if len(part) == 0 or (part.env_ids != index).any():
            raise IcilError(
                f"{file}: environment '{name}' must hold its own rows (env id {index}), and at least one"
            )
        parts.append(part)
    return Dataset(transitions=FrameTransitions.concatenate(parts), manifest=manifest, path=path)


def load_any_dataset(path: Path) -> Dataset:
    """A dataset directory of either kind: frame stacks (this module) or vectors (``icil.data.store``)."""
    manifest = read_json_object(Path(path) / MANIFEST, f"is {path} a dataset made by 'icil collect'?")
    return load_frame_dataset(path) if manifest.get("observation") == OBSERVATION_KIND else load_dataset(path)
