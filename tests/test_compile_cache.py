"""The persistent compilation cache (icil.runtime.compile_cache) and the engine's compile work (fewer,
earlier programs): a second identical ``icil train`` loads its programs instead of compiling them,
with bitwise the same numbers; a changed config compiles new ones; the off switch writes nothing.

conftest.py turns the cache off for the suite; these tests turn it on in temporary directories.
Each clears jax's in-memory caches first (``jax.clear_caches``), as a new process starts without them.
"""

from __future__ import annotations

import collections
import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icil.engine import batching
from icil.engine.programs import CompileAhead, start_program
from icil.engine.training import fit
from icil.errors import IcilError
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.runtime import compile_cache
from icil.runtime.compile_cache import CACHE_DIR_VARIABLE, enable_compilation_cache
from in_process import run_icil


class CompileEvents:
    """jax's monitoring events while it is in use: cache hits and misses (programs written), and
    the programs compiled or loaded (``backend_compile``, by name)."""

    def __init__(self) -> None:
        self.events: collections.Counter[str] = collections.Counter()
        self.compiled: collections.Counter[str] = collections.Counter()
        self.compile_s = 0.0

    def on_event(self, event: str, **_: object) -> None:
        self.events[event.rsplit("/", 1)[-1]] += 1

    def on_duration(self, event: str, seconds: float, fun_name: str = "", **_: object) -> None:
        if event.endswith("backend_compile_duration"):
            self.compiled[fun_name] += 1
            self.compile_s += seconds


@pytest.fixture
def compile_events():
    events = CompileEvents()
    jax.monitoring.register_event_listener(events.on_event)
    jax.monitoring.register_event_duration_secs_listener(events.on_duration)
    yield events
    jax.monitoring.unregister_event_listener(events.on_event)
    jax.monitoring.unregister_event_duration_listener(events.on_duration)


@pytest.fixture
def cache_off_after(monkeypatch):
    """Whatever a test turns on, the tests after it run without a cache again (as conftest set)."""
    monkeypatch.setenv(CACHE_DIR_VARIABLE, "off")
    yield
    compile_cache.disable_compilation_cache()


@pytest.fixture(scope="module")
def cartpole_dir(tmp_path_factory) -> Path:
    """Two trajectories per CartPole training environment, recorded by ``icil collect``."""
    out = tmp_path_factory.mktemp("data") / "cartpole"
    code = subprocess.run(
        [
            sys.executable,
            "-m",
            "icil.cli",
            "collect",
            "--suite",
            "cartpole",
            "--n-traj",
            "2",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        env={**os.environ, CACHE_DIR_VARIABLE: "off"},
    )
    assert code.returncode == 0, code.stderr
    return out


def entries(directory: Path) -> set[str]:
    return {path.name for path in directory.rglob("*-cache")}


def train(capsys, data: Path, out: Path, *options: str, icil_options: tuple[str, ...] = ()) -> None:
    """``icil [ICIL_OPTIONS] train --method bc ... OPTIONS``, with nothing compiled in memory (as in
    a new process)."""
    jax.clear_caches()
    command = ("train", "--method", "bc", "--data", str(data), "--out", str(out), *options)
    result = run_icil(capsys, *icil_options, *command)
    assert result.returncode == 0, result.stderr


def test_a_second_identical_train_loads_every_program_and_a_changed_config_compiles_new_ones(
    capsys, tmp_path, monkeypatch, cartpole_dir, compile_events, cache_off_after
):
    monkeypatch.setenv(CACHE_DIR_VARIABLE, str(tmp_path / "cache"))
    steps = ("--steps", "30")
    train(capsys, cartpole_dir, tmp_path / "cold", *steps)
    written = entries(tmp_path / "cache")
    cold = dict(compile_events.events)
    assert written and cold["cache_misses"] == len(written) and "cache_hits" not in cold
    assert compile_events.compiled["jit(run)"] == 1 and compile_events.compiled["jit(start)"] == 1

    compile_events.events.clear()
    train(capsys, cartpole_dir, tmp_path / "warm", *steps)
    assert entries(tmp_path / "cache") == written  # nothing new
    assert compile_events.events["cache_hits"] == len(written) and "cache_misses" not in compile_events.events
    for name in ("params.msgpack", "history.csv"):  # the loaded programs give the cold run's numbers
        assert (tmp_path / "warm" / name).read_bytes() == (tmp_path / "cold" / name).read_bytes()

    compile_events.events.clear()
    train(capsys, cartpole_dir, tmp_path / "changed", *steps, "--set", "learning_rate=0.002")
    new = entries(tmp_path / "cache") - written
    # the learning rate is a constant of the update: its chunk program is new, the rest are loaded
    assert any(name.startswith("jit_run-") for name in new)
    assert compile_events.events["cache_misses"] == len(new) and compile_events.events["cache_hits"] > 0


def test_the_off_switches_write_nothing(
    capsys, tmp_path, monkeypatch, cartpole_dir, compile_events, cache_off_after
):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv(CACHE_DIR_VARIABLE)
    train(capsys, cartpole_dir, tmp_path / "flag", "--steps", "20", icil_options=("--no-compile-cache",))
    monkeypatch.setenv(CACHE_DIR_VARIABLE, "off")
    train(capsys, cartpole_dir, tmp_path / "variable", "--steps", "20")
    assert compile_events.compiled["jit(run)"] == 2  # both compiled, and neither kept anything
    assert not (tmp_path / "xdg").exists() and not (tmp_path / "home").exists()
    assert "cache_misses" not in compile_events.events
    assert os.environ[CACHE_DIR_VARIABLE] == "off"  # what the workers of such a run read


def test_the_cache_lives_in_the_users_cache_folder_per_host_kind(tmp_path, monkeypatch):
    monkeypatch.delenv(CACHE_DIR_VARIABLE, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.cache_root() == tmp_path / "xdg" / "icil" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert compile_cache.cache_root() == tmp_path / "home" / ".cache" / "icil" / "jax"
    monkeypatch.setenv(CACHE_DIR_VARIABLE, "OFF")
    assert compile_cache.cache_root() is None
    tag = compile_cache.host_tag()
    assert (
        tag.startswith(f"jaxlib-{importlib.metadata.version('jaxlib')}-") and tag == compile_cache.host_tag()
    )


def test_a_cache_directory_that_cannot_be_made_is_a_clear_error(
    capsys, tmp_path, monkeypatch, cache_off_after
):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    monkeypatch.setenv(CACHE_DIR_VARIABLE, str(blocker))
    with pytest.raises(IcilError, match=f"{CACHE_DIR_VARIABLE}={blocker}: cannot make"):
        enable_compilation_cache()
    result = run_icil(capsys, "train", "--help")
    assert result.returncode == 2 and CACHE_DIR_VARIABLE in result.stderr


def test_xla_flags_are_part_of_jaxs_key(tmp_path, cache_off_after):
    """The cache directory does not name XLA_FLAGS because jax's key hashes them: a program
    compiled under other flags is another entry. (If a jax release stops hashing them, this fails.)"""
    enable_compilation_cache(tmp_path)

    def double_plus_one(x):
        return 2 * x + 1

    jax.clear_caches()
    jax.jit(double_plus_one)(jnp.ones(3)).block_until_ready()
    first = entries(tmp_path)
    saved = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{saved} --xla_cpu_enable_fast_min_max=true"  # the default: same code
    try:
        jax.clear_caches()
        jax.jit(double_plus_one)(jnp.ones(3)).block_until_ready()
    finally:
        os.environ["XLA_FLAGS"] = saved
    assert len([name for name in entries(tmp_path) - first if "double_plus_one" in name]) == 1


def test_workers_follow_the_parents_choice_and_jax_reads_it_as_it_loads(tmp_path, cache_off_after):
    """A worker process calls ``enable_compilation_cache`` before it loads jax: it finds the
    parent's choice in the environment, and jax, loading after, the directory."""
    directory = enable_compilation_cache(tmp_path / "cache")
    child = (
        "from icil.runtime.compile_cache import enable_compilation_cache, active_cache_directory\n"
        "print(enable_compilation_cache())\n"
        "import jax\n"
        "print(active_cache_directory())\n"
        "jax.jit(lambda x: x + 1)(1.0)\n"
    )
    shown = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, check=True)
    assert shown.stdout.split() == [str(directory)] * 2
    assert entries(directory)  # the child wrote its program there
    compile_cache.disable_compilation_cache()
    shown = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, check=True)
    assert shown.stdout.split() == ["None", "None"]


# --------------------------------------------------------------------------- the engine's programs


@pytest.mark.parametrize("method", ["bc", "edm", "icil"])
def test_runs_start_as_they_did_op_by_op(cartpole_data, method):
    """The start program (keys and parameter init compiled as one) gives the bits that running it
    op by op gave, weak types included."""
    learner = build_method(method, DataSpec.of(cartpole_data))
    seeds = [0, 5, 2**32 - 1]
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, dtype=jnp.uint32))
    init_keys, train_keys = jnp.split(jax.vmap(lambda k: jax.random.split(k, 2))(keys), 2, axis=1)
    op_by_op = (jax.vmap(learner.init)(init_keys[:, 0]), train_keys[:, 0])
    compiled = start_program(learner)(np.asarray(seeds, dtype=np.uint32))
    assert jax.tree.structure(compiled) == jax.tree.structure(op_by_op)
    for mine, theirs in zip(jax.tree.leaves(compiled), jax.tree.leaves(op_by_op), strict=True):
        assert jax.typeof(mine) == jax.typeof(theirs)
        assert np.asarray(mine).tobytes() == np.asarray(theirs).tobytes()


@pytest.mark.parametrize(
    ("method", "n_seeds", "config", "programs"),
    [
        # the energy phase's program, then the policy phase's (compiled as the energy model trains)
        ("icil", 1, {"steps": 10, "ebm_steps": 10}, 2),
        # chunks of 10 and 5 updates, for two groups of 5 runs (on two devices where there are two)
        ("bc", 6, {"steps": 25}, 2),
    ],
)
def test_programs_compiled_ahead_are_the_ones_run_once_each(
    cartpole_data, compile_events, monkeypatch, method, n_seeds, config, programs
):
    """Every chunk program compiles once per device, ahead of its chunk, and the numbers are those
    of a fit that compiles each program as it first calls it."""
    learner = build_method(method, DataSpec.of(cartpole_data), config)
    seeds = list(range(n_seeds))
    devices = len(batching.run_devices(-(-n_seeds // batching.RUNS_PER_PROGRAM)))

    jax.clear_caches()
    ahead = fit(learner, [cartpole_data], seeds, chunk_steps=10)
    assert compile_events.compiled["jit(run)"] == programs * devices

    jax.clear_caches()
    monkeypatch.setattr(CompileAhead, "start", lambda *args: None)
    at_the_call = fit(learner, [cartpole_data], seeds, chunk_steps=10)
    assert compile_events.compiled["jit(run)"] == 2 * programs * devices
    assert ahead.history == at_the_call.history
    for mine, theirs in zip(jax.tree.leaves(ahead.state), jax.tree.leaves(at_the_call.state), strict=True):
        assert np.asarray(mine).tobytes() == np.asarray(theirs).tobytes()


def test_cut_and_join_are_the_op_by_op_slices_and_concatenation():
    runs = {
        "w": jnp.arange(40.0).reshape(10, 4),
        "n": jnp.arange(10, dtype=jnp.int32),
        "weak": jnp.broadcast_to(jnp.asarray(1.0), (10,)),  # a weakly typed float, as a Python constant makes
    }
    groups = batching._cut((runs, runs["n"], runs), 5)
    assert len(groups) == 2
    for j, (group, _, _) in enumerate(groups):
        for name, value in group.items():
            assert jax.typeof(value) == jax.typeof(runs[name][j * 5 : (j + 1) * 5])
            np.testing.assert_array_equal(value, runs[name][j * 5 : (j + 1) * 5])
    joined = batching._join([g for g, _, _ in groups], 7)
    for name, value in joined.items():
        expected = jnp.concatenate([g[name] for g, _, _ in groups])[:7]
        assert jax.typeof(value) == jax.typeof(expected)
        np.testing.assert_array_equal(value, expected)
