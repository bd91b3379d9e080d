"""The training loop shared by every method: ``fit``.

``fit`` trains all runs of a grid cell at once: their datasets stacked on a run axis
(``icil.engine.batching``), the runs cut into groups that each train as one compiled program
per chunk of updates (``icil.engine.programs``), the groups dealt over the host's CPU devices,
with hooks after each chunk and checkpoints that a stopped fit resumes from.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import numpy as np

from icil.data.transitions import Transitions
from icil.engine.batching import (
    RUNS_PER_PROGRAM,
    Group,
    joined_state,
    on_every_device,
    run_devices,
    split_runs,
    stack_runs,
)
from icil.engine.checkpoint import TrainingCheckpoint, fingerprint
from icil.engine.programs import CompileAhead, chunk_program, group_shapes, start_program
from icil.errors import IcilError
from icil.methods.method import DataSpec, Method, Phase, State


@dataclass(frozen=True)
class FitResult:
    """The trained states (run axis first), per-chunk mean metrics, and timings."""

    state: State
    history: list[dict[str, Any]]
    seconds: dict[str, float]


ProgressHook = Callable[[str, int, int, dict[str, float]], None]
"""Called after each chunk (after ``on_state`` and the checkpoint's save) with (phase name, steps
done, phase steps, mean metrics of run 0)."""

StateHook = Callable[[str, int, State], Mapping[str, list[float]] | None]
"""Called after each chunk with (phase name, steps done, the states of every run, run axis first);
the scores it returns (a list of floats over the runs per name, say held-out accuracy) join the chunk's
``FitResult.history`` entry, so a resumed fit (``checkpoint``) keeps them too."""

HistoryHook = Callable[[dict[str, Any]], None]
"""Called after each chunk (after ``on_state`` and ``on_chunk``) with its ``FitResult.history``
entry: ``phase``, ``step`` and every metric as a list over the runs."""


def fit(
    method: Method,
    datasets: Sequence[Transitions],
    seeds: Sequence[int],
    chunk_steps: int = 1000,
    on_chunk: ProgressHook | None = None,
    on_state: StateHook | None = None,
    on_history: HistoryHook | None = None,
    checkpoint: TrainingCheckpoint | None = None,
) -> FitResult:
    """Train ``len(seeds)`` runs, run ``i`` on ``datasets[i]`` (or all on one dataset).

    ``on_state`` sees the trained states after every chunk (to score a held-out split, say);
    ``on_history`` sees every run's metrics of each chunk as it ends (to log them live, say).
    With ``checkpoint``, the training is saved every ``checkpoint.every_s`` seconds (at the end of
    a chunk) and at the end of each phase, and a fit of the same training stopped before resumes
    from its last save with the same numbers. The chunks before it are not seen again by
    ``on_chunk`` and ``on_state``; their history (with ``on_state``'s scores) is restored.

    The runs are cut into groups of ``min(RUNS_PER_PROGRAM, len(seeds))`` (the last one padded with
    copies of the last run, dropped at the end); each group trains as one ``jit(vmap(scan))``
    program, and the groups are dealt over the host's CPU devices, which all work at once. The
    programs compile on background threads while the runs are initialised and the chunks before
    them train (``icil.engine.programs.CompileAhead``). Run ``i``'s numbers depend on its seed,
    its data, the group size and its place ``i % size`` in its group; never on the device count.
    """
    if not seeds:
        raise IcilError("at least one seed is needed")
    if len(datasets) == 1:
        datasets = list(datasets) * len(seeds)
    if len(datasets) != len(seeds):
        raise IcilError(f"got {len(datasets)} datasets for {len(seeds)} seeds; give one each, or one for all")
    phases = method.phases()
    for phase in phases:
        _check_phase(phase, datasets, method.spec)
    if method.needs_every_env:
        _check_every_env(method, datasets)
    size = min(RUNS_PER_PROGRAM, len(seeds))
    padding = -len(seeds) % size
    padded_seeds = list(seeds) + [seeds[-1]] * padding
    data = stack_runs(list(datasets) + [datasets[-1]] * padding, method.spec)
    seed_array = np.asarray(padded_seeds, dtype=np.uint32)
    devices = run_devices(len(padded_seeds) // size)
    ahead = CompileAhead(method, group_shapes(method, seed_array, data, size, devices))
    pool = ThreadPoolExecutor(max_workers=len(devices), thread_name_prefix="icil-device")
    try:
        if checkpoint is None:  # the chunk programs compile while the runs are initialised
            ahead.start(phases, (0, 0), chunk_steps)
        states, train_keys = start_program(method)(seed_array)
        groups = split_runs((states, train_keys, data), size, devices)
        history: list[dict[str, Any]] = []
        seconds: dict[str, float] = {}
        first_phase, first_step = 0, 0
        if checkpoint is not None:
            checkpoint.start(fingerprint(method, padded_seeds, chunk_steps, data))
            resumed = checkpoint.load([(state, keys) for state, keys, _ in groups])
            if resumed is not None:
                groups = [
                    (*jax.device_put(saved, devices[j % len(devices)]), group_data)
                    for j, (saved, (_, _, group_data)) in enumerate(zip(resumed.groups, groups, strict=True))
                ]
                history, seconds = resumed.history, resumed.seconds
                first_phase, first_step = resumed.phase_index, resumed.steps_done
            ahead.start(phases, (first_phase, first_step), chunk_steps)
        for index, phase in enumerate(phases[first_phase:], start=first_phase):
            started = time.perf_counter() - seconds.get(phase.name, 0.0)

            def save(done: int, groups: list[Group], index: int = index, started: float = started) -> None:
                spent = {**seconds, phases[index].name: time.perf_counter() - started}
                checkpoint.save(index, done, [(s, k) for s, k, _ in groups], history, spent)

            groups = _run_phase(
                method,
                phase,
                groups,
                len(devices),
                (first_step if index == first_phase else 0, chunk_steps),
                (pool, ahead),
                history,
                (on_chunk, on_state, on_history),
                len(seeds),
                None if checkpoint is None else _Saver(checkpoint, save),
            )
            seconds[phase.name] = time.perf_counter() - started
    finally:  # a stopped fit does not wait for the chunk in flight: its last finished one is saved
        ahead.stop()
        pool.shutdown(wait=False, cancel_futures=True)
    state = joined_state(groups, len(seeds))
    return FitResult(state=state, history=[_without_padding(e, len(seeds)) for e in history], seconds=seconds)


def _without_padding(entry: dict[str, Any], n_runs: int) -> dict[str, Any]:
    """A history entry with the metrics of the padding runs (copies of the last run) dropped."""
    return {name: values[:n_runs] if isinstance(values, list) else values for name, values in entry.items()}


def _check_phase(phase: Phase, datasets: Sequence[Transitions], spec: DataSpec) -> None:
    if not phase.balanced_envs:
        return
    if phase.batch_size < spec.n_envs:
        raise IcilError(
            f"phase '{phase.name}': batch {phase.batch_size} is smaller than {spec.n_envs} environments"
        )
    _require_every_env(datasets, spec, "per-environment training needs data from every training environment")


def _check_every_env(method: Method, datasets: Sequence[Transitions]) -> None:
    if method.spec.n_envs < 2:
        raise IcilError(
            f"{method.name} learns what is invariant across training environments and needs at least two; "
            f"the data has {method.spec.n_envs} ({', '.join(method.spec.env_names)})"
        )
    _require_every_env(
        datasets, method.spec, f"{method.name} has per-environment modules and needs data from every one"
    )


def _require_every_env(datasets: Sequence[Transitions], spec: DataSpec, why: str) -> None:
    for index, data in enumerate(datasets):
        missing = [name for name, c in zip(spec.env_names, data.env_counts(), strict=True) if c == 0]
        if missing:
            raise IcilError(
                f"run {index}: environment(s) {', '.join(missing)} have no transitions in {data.source}; {why}"
            )


def _run_phase(
    method: Method,
    phase: Phase,
    groups: list[Group],
    n_devices: int,
    steps: tuple[int, int],
    workers: tuple[ThreadPoolExecutor, CompileAhead],
    history: list[dict[str, Any]],
    hooks: tuple[ProgressHook | None, StateHook | None, HistoryHook | None],
    n_runs: int,
    saver: _Saver | None,
) -> list[Group]:
    """The phase's chunks from ``steps = (done, chunk_steps)`` on. Each chunk runs on every device at
    once: one thread per device runs that device's groups (``workers``: those threads, and the
    programs compiled ahead).

    (XLA's CPU client runs the parts of one multi-device program one after another; threads that
    each wait on their own device's program run side by side, the GIL released while they wait.)
    """
    on_chunk, on_state, on_history = hooks
    pool, ahead = workers
    first, chunk_steps = steps
    chunk = min(chunk_steps, phase.steps)
    # the last chunk whose state and history entry are both complete: (updates, groups, entries)
    finished = (first, groups, len(history))
    saved = first
    try:
        while finished[0] < phase.steps:
            done, groups, _ = finished
            length = min(chunk, phase.steps - done)
            ahead.wait(phase, length)
            outputs = on_every_device(chunk_program(method, phase, length), groups, done, n_devices, pool)
            groups = [(s, k, data) for (s, k, _), (_, _, data) in zip(outputs, groups, strict=True)]
            done += length
            means = {
                name: np.concatenate([np.asarray(out[2][name]) for out in outputs]) for name in outputs[0][2]
            }
            entry = {"phase": phase.name, "step": done, **{k: v.tolist() for k, v in means.items()}}
            if on_state is not None:
                scores = on_state(phase.name, done, joined_state(groups, n_runs))
                entry.update({name: list(values) for name, values in (scores or {}).items()})
            history.append(entry)
            finished = (done, groups, len(history))
            if saver is not None and (done == phase.steps or saver.checkpoint.due()):
                saver.save(done, groups)  # before the hooks that show progress, which a Ctrl-C may stop
                saved = done
            if on_chunk is not None:
                on_chunk(phase.name, done, phase.steps, {k: float(v[0]) for k, v in means.items()})
            if on_history is not None:
                on_history(_without_padding(entry, n_runs))
    except (KeyboardInterrupt, SystemExit):  # Ctrl-C, or SIGTERM (the CLI and workers raise SystemExit)
        done, groups, entries = finished
        if saver is not None and done > saved:  # the training since the last save is kept
            del history[entries:]  # an entry appended for a chunk the stop came before marking finished
            saver.save(done, groups)
        raise
    return finished[1]


class _Saver(NamedTuple):
    """A fit's checkpoint and how to save a phase's groups into it after ``done`` updates."""

    checkpoint: TrainingCheckpoint
    save: Callable[[int, list[Group]], None]
