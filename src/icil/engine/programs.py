"""The compiled programs of a fit, cached, and compiled ahead on background threads.

All runs of a group train as one program: ``jit(vmap(lax.scan(update)))`` over a chunk of
updates (``chunk_program``). On frames, where XLA's CPU backend runs convolutions inside a loop and
vmapped (grouped) convolutions far slower, a chunk is instead a Python loop over fully unrolled
blocks of updates, looping over the runs inside the program. Programs are cached per method
config, phase and length (``start_program`` initialises the runs as one program too), and
``CompileAhead`` compiles them on background threads before the fit calls them.
"""

from __future__ import annotations

import math
import queue
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import Future

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import SingleDeviceSharding

from icil.data.transitions import Transitions
from icil.engine.batching import Group, RunData, sample_batch, stack_runs
from icil.methods.method import Method, Phase, State

_PROGRAMS: OrderedDict[tuple, Callable] = OrderedDict()
_MAX_PROGRAMS = 64  # a sweep compiles a few programs per cell; the least recently used are dropped
_PROGRAMS_LOCK = threading.Lock()  # the fit's thread and its compile-ahead thread both look up programs


def _cached_program(cache_key: tuple, build: Callable[[], Callable]) -> Callable:
    """The program cached under ``cache_key``, built (not yet compiled) by ``build`` if missing."""
    with _PROGRAMS_LOCK:
        if cache_key in _PROGRAMS:
            _PROGRAMS.move_to_end(cache_key)
            return _PROGRAMS[cache_key]
        program = _PROGRAMS[cache_key] = build()
        if len(_PROGRAMS) > _MAX_PROGRAMS:
            _PROGRAMS.popitem(last=False)
        return program


def start_program(method: Method) -> Callable:
    """``seeds (R,) uint32 -> (initial states, training keys)`` of every run, as one ``jit`` program
    cached per method config.

    Run op by op instead, the initialisation compiles one small program per operation and shape
    (BC on CartPole: 36 programs, 5.6 s of its 9.4 s of compiling on this project's shared 2-core
    host, for milliseconds of work); compiled as one, it gives the same bits
    (``tests/test_compile_cache.py``).
    """

    def start(seeds: jax.Array) -> tuple[State, jax.Array]:
        keys = jax.vmap(jax.random.PRNGKey)(seeds)
        init_keys, train_keys = jnp.split(jax.vmap(lambda k: jax.random.split(k, 2))(keys), 2, axis=1)
        return jax.vmap(method.init)(init_keys[:, 0]), train_keys[:, 0]

    return _cached_program((type(method), method.config, method.spec, "start"), lambda: jax.jit(start))


def group_shapes(
    method: Method, seeds: np.ndarray, data: RunData, size: int, devices: Sequence[jax.Device]
) -> list[Group]:
    """The shapes, dtypes and devices of the inputs of groups ``0 .. len(devices) - 1`` (one per
    device), as ``jax.ShapeDtypeStruct`` s: enough to compile their programs before the runs exist."""
    states, keys = jax.eval_shape(start_program(method), seeds)

    def on(device: jax.Device) -> Callable:
        return lambda x: jax.ShapeDtypeStruct(
            (size, *x.shape[1:]), x.dtype, sharding=SingleDeviceSharding(device), weak_type=x.weak_type
        )

    return [jax.tree.map(on(device), (states, keys, data)) for device in devices]


def _frame_blocks(method: Method, length: int) -> list[int]:
    """The sizes of the unrolled blocks a chunk of ``length`` updates on frames runs, in order."""
    block = method.frame_block
    return [block] * (length // block) + ([length % block] if length % block else [])


def chunk_program(method: Method, phase: Phase, length: int) -> Callable:
    """``length`` updates of every run: one ``jit(vmap(scan))`` on vectors, unrolled blocks on frames."""
    if not method.spec.is_frames:
        return _scan_program(method, phase, length, unroll=False)
    # XLA's CPU backend runs convolutions inside a loop (lax.scan) about 16x slower than outside one
    # (BC's CNN, 2 runs of 32 frame stacks: 2.4 s per update in a scan, 0.16 s unrolled), so on
    # frames a chunk is a Python loop over fully unrolled blocks of ``method.frame_block`` updates.
    blocks = _frame_blocks(method, length)

    def run(state: State, key: jax.Array, data: RunData, first_step: jax.Array):
        done, total = 0, None
        for size in blocks:
            state, key, metrics = _scan_program(method, phase, size, unroll=True)(
                state, key, data, first_step + done
            )
            weighted = jax.tree.map(lambda m, size=size: m * size, metrics)
            total = weighted if total is None else jax.tree.map(jnp.add, total, weighted)
            done += size
        return state, key, jax.tree.map(lambda m: m / length, total)

    return run


def chunk_programs(method: Method, phase: Phase, length: int) -> list[Callable]:
    """The ``jit`` programs a chunk of ``length`` updates calls, each as
    ``program(state, key, data, first_step)``: one on vectors, one per block size on frames."""
    if not method.spec.is_frames:
        return [_scan_program(method, phase, length, unroll=False)]
    sizes = dict.fromkeys(_frame_blocks(method, length))  # distinct, in order
    return [_scan_program(method, phase, size, unroll=True) for size in sizes]


def chunk_lengths(phase_steps: int, chunk_steps: int, done: int = 0) -> list[int]:
    """The distinct chunk lengths of a phase from ``done`` updates on, in the order they first run:
    full chunks of ``min(chunk_steps, phase_steps)``, then a shorter last one if the rest is not whole."""
    chunk, left = min(chunk_steps, phase_steps), phase_steps - done
    return ([chunk] if left >= chunk else []) + ([left % chunk] if left % chunk else [])


def _scan_program(method: Method, phase: Phase, length: int, unroll: bool) -> Callable:
    """``jit(vmap(scan))`` of ``length`` updates, cached per method config, phase, length and unrolling.

    jit compiles it once per device it is called on (its inputs are committed to that device).
    """

    def run(state: State, key: jax.Array, data: RunData, first_step: jax.Array):
        def one_step(carry, step):
            state, key = carry
            key, batch_key, update_key = jax.random.split(key, 3)
            batch = sample_batch(data, batch_key, phase.batch_size, phase.balanced_envs)
            state, metrics = phase.update(state, batch, update_key, step)
            return (state, key), metrics

        steps = first_step + jnp.arange(length, dtype=jnp.int32)
        if unroll:
            # A Python loop: even fully unrolled, lax.scan leaves a one-trip while loop, inside which
            # XLA's CPU backend runs ICIL's frame update (1 run) in 3.7 s instead of 0.35 s.
            carry, per_step = (state, key), []
            for i in range(length):
                carry, metrics = one_step(carry, steps[i])
                per_step.append(metrics)
            (state, key), metrics = carry, jax.tree.map(lambda *parts: jnp.stack(parts), *per_step)
        else:
            (state, key), metrics = jax.lax.scan(one_step, (state, key), steps)
        return state, key, jax.tree.map(lambda m: m.mean(axis=0), metrics)

    def build() -> Callable:
        return jax.jit(
            _loop_over_runs(run) if method.spec.is_frames else jax.vmap(run, in_axes=(0, 0, 0, None))
        )

    return _cached_program((type(method), method.config, method.spec, phase.name, length, unroll), build)


class CompileAhead:
    """Compiles a fit's chunk programs on background threads (one per device), in the order the fit
    runs them, while the fit initialises its runs and trains the chunks before.

    On one seed of ICIL, the energy phase's program compiles beside the initialisation, and the
    policy phase's beside the energy phase's training: the second core compiles while the first
    works. A program compiled here is the very one ``jit`` compiles at the call (jit keys what it
    compiled on the function, its inputs' shapes, dtypes and devices, and the trace context), and
    the call finds it compiled: the numbers cannot change. One compiled for inputs unlike the
    call's is not used; one whose compilation fails is compiled again by the call, which then
    raises the error.
    """

    def __init__(self, method: Method, examples: list[Group]) -> None:
        self.method = method
        self.examples = examples  # the inputs' shapes of group j, on device j, for j < the device count
        self.pending: dict[tuple[str, int], list[Future]] = {}
        self.jobs: queue.SimpleQueue[tuple[Phase, int, int, Future] | None] = queue.SimpleQueue()

    def start(self, phases: Sequence[Phase], first: tuple[int, int], chunk_steps: int) -> None:
        """Compile every chunk program of ``phases`` from ``first = (phase index, updates done)`` on."""
        first_phase, first_step = first
        for index, phase in enumerate(phases[first_phase:], start=first_phase):
            for length in chunk_lengths(phase.steps, chunk_steps, first_step if index == first_phase else 0):
                futures = self.pending[(phase.name, length)] = [Future() for _ in self.examples]
                for device, future in enumerate(futures):
                    self.jobs.put((phase, length, device, future))
        for _ in self.examples:
            self.jobs.put(None)
            # not daemons: a stopped fit (``stop``) leaves each at most the compilation it is in,
            # which Python waits for as it exits (jax tears its backend down after that)
            threading.Thread(target=self._compile, name="icil-compile").start()

    def _compile(self) -> None:
        while (job := self.jobs.get()) is not None:
            phase, length, device, future = job
            if not future.set_running_or_notify_cancel():
                continue
            try:
                state, keys, data = self.examples[device]
                for program in chunk_programs(self.method, phase, length):
                    program.lower(state, keys, data, jnp.int32(0)).compile()
            except BaseException as error:  # the fit's own call compiles it and raises what is wrong
                future.set_exception(error)
            else:
                future.set_result(None)

    def wait(self, phase: Phase, length: int) -> None:
        """Before a chunk of ``length`` updates of ``phase``: wait for its programs being compiled
        here; take back those not started (the fit's call compiles them)."""
        for future in self.pending.pop((phase.name, length), []):
            if not future.cancel():
                future.exception()  # waits; an error is the call's to raise

    def stop(self) -> None:
        """Compile nothing more (the programs being compiled finish in the background)."""
        for futures in self.pending.values():
            for future in futures:
                future.cancel()
        self.pending.clear()


def _loop_over_runs(run: Callable) -> Callable:
    """``run`` on each run of a group, one after the other inside one program, outputs stacked.

    On frames this replaces ``vmap``: a vmapped CNN (one set of weights per run) becomes a grouped
    convolution, which XLA's CPU backend differentiates far slower than plain ones (ICIL's update on
    one run of 64 stacks: 0.66 s vmapped, 0.39 s plain).
    """

    def looped(state: State, key: jax.Array, data: RunData, first_step: jax.Array):
        outputs = [
            run(*jax.tree.map(lambda x, i=i: x[i], (state, key, data)), first_step)
            for i in range(key.shape[0])
        ]
        return jax.tree.map(lambda *parts: jnp.stack(parts), *outputs)

    return looped


def flops_per_update(method: Method, phase: Phase, example: Transitions) -> float:
    """XLA's count of floating-point operations of one update of ``phase`` for one run."""
    data = stack_runs([example], method.spec)
    state = method.init(jax.random.PRNGKey(0))
    one_run = jax.tree.map(lambda x: x[0], data)
    batch = sample_batch(one_run, jax.random.PRNGKey(1), phase.batch_size, phase.balanced_envs)
    compiled = jax.jit(phase.update).lower(state, batch, jax.random.PRNGKey(2), jnp.int32(0)).compile()
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list):
        analysis = analysis[0]
    flops = float(analysis.get("flops", math.nan)) if analysis else math.nan
    return flops
