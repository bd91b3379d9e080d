"""The runs' data on the devices, and the runs dealt over the devices.

``stack_runs`` pads the runs' datasets to a common length and stacks them on a leading run axis;
``sample_batch`` samples one run's mini-batch by index inside its valid range, pooled or balanced
across environments. The runs are cut into groups of ``RUNS_PER_PROGRAM``, one program each, dealt
over the host's CPU devices (``split_runs``); ``on_every_device`` runs a program on every group,
one thread per device, and ``joined_state`` joins the groups' states back.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from icil.data.frames import FrameTransitions
from icil.data.transitions import Transitions
from icil.errors import IcilError
from icil.methods.method import Batch, DataSpec, Metrics, State


class RunData(NamedTuple):
    """The runs' datasets padded to one length and stacked on a leading run axis.

    For frame data ``obs`` and ``next_obs`` hold each row's 4 frame indices ``(R, N, 4)`` into
    ``frames`` ``(R, F, 84, 84)``, and a mini-batch gathers its stacks from them.
    """

    obs: jax.Array  # (R, N, d), or (R, N, 4) frame indices
    actions: jax.Array  # (R, N)
    next_obs: jax.Array  # (R, N, d), or (R, N, 4) frame indices
    terminated: jax.Array  # (R, N)
    env_ids: jax.Array  # (R, N)
    n_valid: jax.Array  # (R,)
    by_env: jax.Array  # (R, N) row indices sorted by environment
    env_start: jax.Array  # (R, E) first position of each environment in by_env
    env_count: jax.Array  # (R, E)
    frames: jax.Array | None = None  # (R, F, 84, 84) uint8, frame data only


def stack_runs(datasets: Sequence[Transitions | FrameTransitions], spec: DataSpec) -> RunData:
    """Pad and stack one dataset per run; padded rows are never sampled."""
    for index, data in enumerate(datasets):
        if DataSpec.of(data) != spec:
            raise IcilError(f"run {index}: data {DataSpec.of(data)} does not match {spec}")
        if len(data) == 0:
            raise IcilError(f"run {index}: dataset {data.source} is empty")
    length = max(len(d) for d in datasets)

    def pad(array: np.ndarray, to: int = length) -> np.ndarray:
        widths = [(0, to - len(array))] + [(0, 0)] * (array.ndim - 1)
        return np.pad(array, widths)

    frame_fields = {"obs": "obs_frames", "next_obs": "next_frames"} if spec.is_frames else {}

    def stacked(name: str) -> jax.Array:
        return jnp.asarray(np.stack([pad(getattr(d, frame_fields.get(name, name))) for d in datasets]))

    frames = None
    if spec.is_frames:
        n_frames = max(len(d.frames) for d in datasets)
        frames = jnp.asarray(np.stack([pad(d.frames, n_frames) for d in datasets]))

    by_env, starts, counts = [], [], []
    for data in datasets:
        order = np.argsort(data.env_ids, kind="stable")
        count = data.env_counts()
        by_env.append(pad(order))
        counts.append(count)
        starts.append(np.concatenate([[0], np.cumsum(count)[:-1]]))
    return RunData(
        obs=stacked("obs"),
        actions=stacked("actions"),
        next_obs=stacked("next_obs"),
        terminated=stacked("terminated"),
        env_ids=stacked("env_ids"),
        n_valid=jnp.asarray([len(d) for d in datasets], dtype=jnp.int32),
        by_env=jnp.asarray(np.stack(by_env), dtype=jnp.int32),
        env_start=jnp.asarray(np.stack(starts), dtype=jnp.int32),
        env_count=jnp.asarray(np.stack(counts), dtype=jnp.int32),
        frames=frames,
    )


def sample_batch(data: RunData, key: jax.Array, batch_size: int, balanced_envs: bool) -> Batch:
    """Sample one run's mini-batch (``data`` without the run axis), with replacement."""
    if balanced_envs:
        n_envs = data.env_start.shape[0]
        per_env = batch_size // n_envs
        u = jax.random.uniform(key, (n_envs, per_env))
        position = data.env_start[:, None] + jnp.floor(u * data.env_count[:, None]).astype(jnp.int32)
        index = data.by_env[position.reshape(-1)]
    else:
        index = jax.random.randint(key, (batch_size,), 0, data.n_valid)
    obs, next_obs = data.obs[index], data.next_obs[index]
    if data.frames is not None:  # frame indices (B, 4) -> stacks (B, 4, 84, 84)
        obs, next_obs = data.frames[obs], data.frames[next_obs]
    return Batch(
        obs=obs,
        actions=data.actions[index],
        next_obs=next_obs,
        terminated=data.terminated[index],
        env_ids=data.env_ids[index],
    )


RUNS_PER_PROGRAM = 5
"""Runs vmapped together in one program; a cell's runs are cut into groups of this size.

The size is fixed (not the device count, not the cell's run count), so a run's numbers do not
depend on how many devices share the work, nor, from five runs on, on how many runs the cell has:
XLA compiles a batch of 5 runs differently from one of 10, and that changes the last bits.
Measured on 2 cores, 5 runs per program also train more seed-updates per second than 10.
"""


def run_devices(n_groups: int) -> list[jax.Device]:
    """The devices ``n_groups`` groups of runs are dealt over: every CPU device, at most one per group.

    ``import icil`` asks XLA for one CPU device per core (``ICIL_CORES`` sets the count),
    unless jax was initialised before icil was imported.
    """
    devices = jax.devices()
    return devices[: max(1, min(n_groups, len(devices)))]


Group = tuple[State, jax.Array, RunData]
"""Runs trained by one program: their states, PRNG keys and data, on the device that runs them."""


def split_runs(runs: Group, size: int, devices: Sequence[jax.Device]) -> list[Group]:
    """Contiguous groups of ``size`` runs, group ``j`` on device ``j % len(devices)``."""
    n_groups = len(runs[1]) // size
    if n_groups == 1:  # the runs are the group: nothing to cut
        return [jax.device_put(runs, devices[0])]
    return [jax.device_put(group, devices[j % len(devices)]) for j, group in enumerate(_cut(runs, size))]


@functools.partial(jax.jit, static_argnums=1)
def _cut(runs: Group, size: int) -> list[Group]:
    """``runs`` cut into contiguous groups of ``size``, as one program (cut op by op, each array
    shape compiles a program of its own: 11 for BC's state, keys and data)."""
    n_groups = len(runs[1]) // size
    return [jax.tree.map(lambda x, j=j: x[j * size : (j + 1) * size], runs) for j in range(n_groups)]


def joined_state(groups: list[Group], n_runs: int) -> State:
    """The groups' states as one pytree (run axis first, padding dropped) on the first device, so
    that what follows (policies, evaluation) is as on a single device."""
    states = [jax.device_put(state, jax.devices()[0]) for state, _, _ in groups]
    if len(states) == 1 and len(groups[0][1]) == n_runs:  # one group, no padding: nothing to join
        return states[0]
    return _join(states, n_runs)


@functools.partial(jax.jit, static_argnums=1)
def _join(states: list[State], n_runs: int) -> State:
    """The first ``n_runs`` runs of ``states`` joined along the run axis, as one program."""
    return jax.tree.map(lambda *parts: jnp.concatenate(parts)[:n_runs], *states)


def on_every_device(
    program: Callable, groups: list[Group], first_step: int, n_devices: int, pool: ThreadPoolExecutor
) -> list[tuple[State, jax.Array, Metrics]]:
    """``program`` on every group, one thread per device running its groups; outputs in group order."""
    first = jnp.int32(first_step)

    def on_device(device: int) -> list:
        return [
            jax.block_until_ready(program(state, keys, data, first))
            for state, keys, data in groups[device::n_devices]
        ]

    by_device = list(pool.map(on_device, range(n_devices)))
    return [by_device[j % n_devices][j // n_devices] for j in range(len(groups))]
