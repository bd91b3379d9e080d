"""Training speed of any registered method on CartPole-shaped data.

    python benchmarks/speed.py --method icil --seeds 10 [--steps 10000] [--set rep_size=32 ...]
    python benchmarks/speed.py --method icil --seeds 3 --steps 30 --chunk 10 --data beamrider --n-traj 2

Trains ``--seeds`` runs as one program with ``icil.methods.fit`` on synthetic CartPole-shaped
demonstrations (8-dim observations: 4 state variables, 3 spurious copies scaled by the environment
factor, 1 environment id; 2 actions; 2 training environments; ~2000 transitions, the size of the
official 10-trajectory buffers), or on real demonstrations with ``--data cartpole`` (needs the
shipped CartPole expert) or ``--data beamrider`` (frame stacks of the shipped BeamRider expert's
games through the two turned cameras, cut at ``--max-steps``). Timing comes from the engine's per-chunk hook: the first chunk of each
phase includes compilation and is left out of the rates, the rest are steady state.

The last line printed is one JSON object:

    method, seeds, updates_per_s   seed-updates per second of the main (last) phase, steady state
    ebm_s                          seconds of the earlier phases (energy pre-training) for all seeds
                                   together, steady state; 0 for methods with one phase
    run_s_per_seed                 (ebm_s + seconds of ``full_steps`` main updates) / seeds
    peak_gflops, fraction_of_peak  XLA's matmul and convolution GFLOP/s on every core at once, measured
                                   after the fit (``benchmarks/machine.py --peaks``), and the main
                                   phase's GFLOP/s as a fraction of the convolution peak (frames) or
                                   the matmul peak (vectors); --no-peaks skips them
    gflops, flops_per_update       achieved GFLOP/s of the main phase from XLA's cost analysis
                                   (which counts a loop body once: a lower bound for updates with
                                   an inner loop, such as EDM's SGLD chain)
    compile_s                      what compiling cost the fit's wall clock: the time its first chunk of
                                   each phase took beyond the steady state (programs compiled ahead,
                                   on another core, cost less than their compile time)
    fit_compile_s                  seconds jax spent tracing, lowering and compiling (or loading from
                                   the persistent cache) during the fit, every thread's added up
    compile                        after the fit, in-memory caches cleared: seconds to trace, lower and
                                   compile each program of a fit, one after another on one thread, for
                                   one device ("start": keys and parameter init; then each phase's
                                   chunk programs, one per chunk length); a program compiles once per
                                   device, and groups on two devices compile two of each;
                                   compile_cpu_s: the CPU seconds of the compile stage (on a shared
                                   host, wall seconds count the time other processes ran too)
    wall_s, ...                    the measured wall time of the whole fit
    cpu_s_per_wall_s               CPU seconds of this process (all threads) per wall second of the fit:
                                   near the core count when every core works
    devices                        the XLA CPU devices the runs were dealt over (ICIL_CORES sets it)
    host                           the CPU model, cores and vector extensions (benchmarks/machine.py):
                                   rates from hosts with another identity are not comparable

With ``--compile-cache`` the fit uses icil's persistent compilation cache (``icil.runtime.compile_cache``;
``ICIL_CACHE_DIR``): run it twice to time a warm cache. Without it, nothing is cached between runs.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from icil.data.transitions import Transitions
from icil.engine.batching import RUNS_PER_PROGRAM, run_devices, stack_runs
from icil.engine.programs import (
    chunk_lengths,
    chunk_programs,
    flops_per_update,
    group_shapes,
    start_program,
)
from icil.engine.training import fit
from icil.methods import DataSpec, Method, build_method
from icil.runtime.backend import use_all_cores
from icil.runtime.compile_cache import enable_compilation_cache
from machine import identity, xla_peaks

use_all_cores()  # one XLA CPU device per core, before JAX starts


def synthetic_cartpole(n: int = 2000, seed: int = 0) -> Transitions:
    """CartPole-shaped demonstrations: x = [s + eta, m_e * s[1:4], e], a = [theta + theta_dot > 0]."""
    rng = np.random.default_rng(seed)
    env_ids = (np.arange(n) % 2).astype(np.int32)
    factor = (1.0 + env_ids)[:, None].astype(np.float32)
    scale = np.array([0.5, 0.5, 0.05, 0.5], dtype=np.float32)

    def observe(state: np.ndarray) -> np.ndarray:
        noisy = state + np.concatenate([np.zeros((n, 1)), 1e-3 * rng.normal(size=(n, 3))], axis=1)
        return np.concatenate([noisy, factor * state[:, 1:], env_ids[:, None]], axis=1).astype(np.float32)

    state = (scale * rng.normal(size=(n, 4))).astype(np.float32)
    actions = (state[:, 2] + state[:, 3] > 0).astype(np.int32)
    push = np.where(actions == 1, 1.0, -1.0)[:, None]
    next_state = state + 0.02 * np.concatenate([state[:, 1:2], push, state[:, 3:4], -push], axis=1)
    return Transitions(
        obs=observe(state),
        actions=actions,
        next_obs=observe(next_state.astype(np.float32)),
        terminated=np.zeros(n, dtype=bool),
        env_ids=env_ids,
        episode_ids=(np.arange(n) // 200).astype(np.int32),
        timesteps=(np.arange(n) % 200).astype(np.int32),
        env_names=("train-1x", "train-2x"),
        n_actions=2,
        source="<synthetic cartpole>",
    )


def real_cartpole(n_traj: int, seed: int) -> Transitions:
    from icil.suites.control import get_suite

    return get_suite("cartpole").demonstrations(n_traj, seed)


def real_beamrider(n_traj: int, seed: int, max_steps: int) -> Any:
    """Frame demonstrations of the shipped BeamRider expert, games cut at ``max_steps``."""
    from icil.suites.pixels import PixelSuite

    return PixelSuite("beamrider", max_steps=max_steps).demonstrations(n_traj, seed)


COMPILE_STAGES = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "compile_s",
}
"""jax's monitoring events of the three stages of making a program, and their names here."""


class CompileClock:
    """The seconds jax spends tracing, lowering and compiling (or loading a compiled program), from
    its monitoring events, every thread's added up, while in a ``with`` block."""

    def __init__(self) -> None:
        self.seconds: collections.Counter[str] = collections.Counter()
        self.programs: collections.Counter[str] = collections.Counter()

    def _on_duration(self, event: str, seconds: float, fun_name: str = "", **_: Any) -> None:
        if event in COMPILE_STAGES:
            self.seconds[COMPILE_STAGES[event]] += seconds
        if event.endswith("backend_compile_duration"):
            self.programs[fun_name] += 1

    def __enter__(self) -> CompileClock:
        jax.monitoring.register_event_duration_secs_listener(self._on_duration)
        return self

    def __exit__(self, *_: Any) -> None:
        jax.monitoring.unregister_event_duration_listener(self._on_duration)

    @property
    def total_s(self) -> float:
        return sum(self.seconds.values())


def compile_profile(method: Method, data: Any, n_seeds: int, chunk: int) -> dict[str, dict[str, float]]:
    """Seconds to trace, lower and compile each program a fit of ``n_seeds`` runs compiles, for one
    device, with jax's in-memory caches cleared first: "start", then each phase's chunk programs."""
    jax.clear_caches()
    size = min(RUNS_PER_PROGRAM, n_seeds)
    seeds = np.zeros(-(-n_seeds // size) * size, dtype=np.uint32)
    device = run_devices(1)
    group = group_shapes(method, seeds, stack_runs([data] * size, method.spec), size, device)[0]
    jax.clear_caches()  # group_shapes traced the start program
    programs = [("start", start_program(method), (seeds,))]
    for phase in method.phases():
        for length in chunk_lengths(phase.steps, chunk):
            for program in chunk_programs(method, phase, length):
                programs.append((f"{phase.name} {length}", program, (*group, jnp.int32(0))))
    profile: dict[str, dict[str, float]] = {}
    for name, program, arguments in programs:
        times = profile.setdefault(name, collections.Counter())
        started = time.perf_counter()
        traced = program.trace(*arguments)
        times["trace_s"] += time.perf_counter() - started
        started = time.perf_counter()
        lowered = traced.lower()
        times["lower_s"] += time.perf_counter() - started
        started, started_cpu = time.perf_counter(), time.process_time()
        lowered.compile()
        times["compile_s"] += time.perf_counter() - started
        times["compile_cpu_s"] += time.process_time() - started_cpu  # XLA compiles on threads of its own
    return {name: {k: round(v, 2) for k, v in times.items()} for name, times in profile.items()}


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    overrides = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        overrides[key] = value
    return overrides


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--method", required=True)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--steps", type=int, default=None, help="main-phase updates (default: the config's)")
    parser.add_argument("--full-steps", type=int, default=10_000, help="main updates of one full run")
    parser.add_argument("--chunk", type=int, default=250, help="updates per engine chunk")
    parser.add_argument("--data", choices=["synthetic", "cartpole", "beamrider"], default="synthetic")
    parser.add_argument("--n-traj", type=int, default=10, help="trajectories per env with --data cartpole")
    parser.add_argument(
        "--max-steps", type=int, default=300, help="agent steps per game with --data beamrider"
    )
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    parser.add_argument(
        "--compile-cache",
        action="store_true",
        help="use icil's persistent compilation cache (ICIL_CACHE_DIR)",
    )
    parser.add_argument(
        "--no-compile-profile", action="store_true", help="skip the per-program compile times after the fit"
    )
    parser.add_argument(
        "--no-peaks",
        action="store_true",
        help="skip measuring XLA's matmul and convolution peaks after the fit",
    )
    args = parser.parse_args()
    if args.compile_cache:
        enable_compilation_cache()

    if args.data == "beamrider":
        data = real_beamrider(args.n_traj, 0, args.max_steps)
    else:
        data = synthetic_cartpole() if args.data == "synthetic" else real_cartpole(args.n_traj, 0)
    overrides = parse_overrides(args.set)
    if args.steps is not None:
        overrides["steps"] = args.steps
    method = build_method(args.method, DataSpec.of(data), overrides)
    phases = list(method.phases())
    seeds = list(range(args.seeds))

    marks: dict[str, list[tuple[int, float, float]]] = {p.name: [] for p in phases}
    last = [time.perf_counter(), time.process_time()]

    def on_chunk(phase: str, done: int, total: int, metrics: dict[str, float]) -> None:
        now, cpu = time.perf_counter(), time.process_time()
        marks[phase].append((done, now - last[0], cpu - last[1]))
        last[:] = [now, cpu]

    started, started_cpu = time.perf_counter(), time.process_time()
    with CompileClock() as clock:
        fit(method, [data], seeds, chunk_steps=args.chunk, on_chunk=on_chunk)
    wall = time.perf_counter() - started
    cpu_per_wall = (time.process_time() - started_cpu) / wall

    per_phase = {}
    compile_s = 0.0
    for phase in phases:
        chunks = marks[phase.name]
        steps = [d - (chunks[i - 1][0] if i else 0) for i, (d, _, _) in enumerate(chunks)]
        times = [t for _, t, _ in chunks]
        cpu = [c for _, _, c in chunks]
        first = 1 if len(chunks) > 1 else 0  # with one chunk, compilation is included
        rate = sum(steps[first:]) / sum(times[first:])  # updates per second, all seeds together
        cpu_rate = sum(steps[first:]) / max(sum(cpu[first:]), 1e-9)
        if first:
            compile_s += max(times[0] - steps[0] / rate, 0.0)
        per_phase[phase.name] = {
            "steps": phase.steps,
            "updates_per_s": rate,
            "seconds": phase.steps / rate,
            "cpu_core_s": phase.steps / cpu_rate,
        }

    main_phase = phases[-1]
    main_rate = per_phase[main_phase.name]["updates_per_s"]
    ebm_s = sum(per_phase[p.name]["seconds"] for p in phases[:-1])
    flops = flops_per_update(method, main_phase, data)
    updates_per_s = main_rate * args.seeds
    result = {
        "method": args.method,
        "seeds": args.seeds,
        "updates_per_s": round(updates_per_s, 1),
        "ebm_s": round(ebm_s, 2),
        "run_s_per_seed": round((ebm_s + args.full_steps / main_rate) / args.seeds, 2),
        "gflops": round(flops * updates_per_s / 1e9, 3),
        "flops_per_update": flops,
        "main_steps": main_phase.steps,
        "full_steps": args.full_steps,
        "compile_s": round(compile_s, 2),
        "fit_compile_s": round(clock.total_s, 2),
        "fit_compile": {k: round(v, 2) for k, v in clock.seconds.items()},
        "programs_compiled": dict(clock.programs),
        "cpu_core_s_per_seed": round(
            (
                sum(per_phase[p.name]["cpu_core_s"] for p in phases[:-1])
                + per_phase[main_phase.name]["cpu_core_s"] * args.full_steps / main_phase.steps
            )
            / args.seeds,
            2,
        ),
        "cpu_s_per_wall_s": round(cpu_per_wall, 2),
        "devices": len(run_devices(-(-args.seeds // RUNS_PER_PROGRAM))),
        "load_avg": round(os.getloadavg()[0], 2),
        "wall_s": round(wall, 2),
        "phases": {k: {kk: round(vv, 2) for kk, vv in v.items()} for k, v in per_phase.items()},
        "data": args.data,
        "transitions": len(data),
        "config": method.config.to_dict(),
        "cpus": os.cpu_count(),
        "host": identity(),
    }
    if not args.no_compile_profile:
        result["compile"] = compile_profile(method, data, args.seeds, args.chunk)
        for name, times in result["compile"].items():
            print(f"{'compile':>10}: {name:>14} " + " ".join(f"{k} {v:.2f}" for k, v in times.items()))
    if not args.no_peaks:
        result["peak_gflops"] = xla_peaks()
        against = "conv" if method.spec.is_frames else "matmul"
        result["fraction_of_peak"] = round(result["gflops"] / result["peak_gflops"][against], 3)
        print(
            f"{'peak':>10}: main phase {result['gflops']:.1f} GFLOP/s = {result['fraction_of_peak']:.0%} of XLA's "
            f"{against} peak on {jax.device_count()} device(s) measured now ({result['peak_gflops'][against]} GFLOP/s)"
        )
    for name, info in per_phase.items():
        print(
            f"{name:>10}: {info['steps']} updates x {args.seeds} seeds, {info['updates_per_s'] * args.seeds:,.0f} seed-updates/s"
        )
    print(
        f"{'total':>10}: {result['run_s_per_seed']} s per run per seed, "
        f"{cpu_per_wall:.2f} CPU s per wall s on {result['devices']} device(s), {os.cpu_count()} cores"
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
