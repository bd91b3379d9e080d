"""Digests that pin the numbers: the same seed gives bit-identical trained parameters and scores.

Every method of the registry (``icil.methods.METHODS``) trains one small cell on real CartPole
demonstrations (two expert trajectories per training environment, the shipped expert's) through
the public path ``icil.train``, with its default config except for a few dozen updates (and a few
energy-model updates, ICIL's ``ebm_steps``). Beside them: the control suites' reference rows
(BC on the causal columns only and on the spurious ones only, the suite option ``columns``), BC and
ICIL on BeamRider-shaped frame stacks from the real emulator (the actions a fixed function of the
frames, as in ``tests/test_frames.py``; ICIL with one run only, its frame programs being the
costliest to compile), and BC on the icu-hospitals cohorts. Each case's record is

- ``params``: sha256 over the trained policy's parameter leaves, each leaf as its dtype, shape and
  bytes. The leaves' own digests are sorted before they are hashed together, so a renamed module
  or a reordered pytree that holds the same numbers keeps the digest; ``leaves`` (path -> a short
  leaf digest) is kept only to say which leaves moved;
- ``logits``: sha256 over the float32 logits of every run on held-out data (another seed's);
- ``evaluation``: the cheap scores themselves, compared exactly: ``icil.evaluate``'s returns of a
  few episodes with fixed seeds (control suites) and its action matching (ACC, AUC, APR) on the
  held-out data.

``tests/data/digests.json`` holds the records. A case whose record differs fails, naming the case
and what moved; a case missing from the file fails too. After a change that is meant to move the
numbers, regenerate the file (and commit it with the change)::

    ICIL_UPDATE_DIGESTS=1 .venv/bin/pytest -n 0 tests/test_digest.py

(with ``-k`` only the selected cases are rewritten; the others are kept). The whole file takes
about 100 s of CPU on a 2-core host (compiling dominates; ``beamrider-frames/icil`` is a quarter
of it); the frame cases need ``ale-py`` and the clinical one ``icu-sepsis``, and skip without them.

The digests are computed under the cheap XLA compile flags that ``tests/conftest.py`` sets for the
whole suite; any code change that moves the numbers moves them under either setting. The bits are
those of one host and one set of libraries, so the file's header records them: a different host
(CPU instruction sets, XLA flags: e.g. ``ICIL_TEST_XLA_FULL=1``) skips the comparison with the
reason, and different versions of the numerical libraries fail it (a version bump may move the
numbers: regenerate on purpose).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import numpy as np
import pytest

import icil
from icil.data.store import Dataset
from icil.methods import METHODS
from icil.suites.control import get_suite

if TYPE_CHECKING:
    from icil.policy.trained import Policy

DIGESTS = Path(__file__).parent / "data" / "digests.json"
UPDATE = os.environ.get("ICIL_UPDATE_DIGESTS", "") not in ("", "0")
REGENERATE = "ICIL_UPDATE_DIGESTS=1 .venv/bin/pytest -n 0 tests/test_digest.py"
SCHEMA = 1

SEEDS = (0, 1)
STEPS = 30  # policy updates of every vector case: one chunk, one compiled program per phase
EBM_STEPS = 10  # ICIL's energy-model updates
EPISODES = 2  # evaluation episodes per run and environment
FRAME_STEPS = 2  # frame cases: each update is its own (unrolled) program run, so a few only
LIBRARIES = ("jax", "jaxlib", "numpy", "flax", "optax", "gymnasium", "ale-py", "icu-sepsis")
CPU_FEATURES = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_bf16", "amx_tile")


# --------------------------------------------------------------------------- digests


def leaf_digest(leaf: Any) -> str:
    """sha256 of one array: its dtype, shape and bytes (C order)."""
    array = np.ascontiguousarray(np.asarray(leaf))
    digest = hashlib.sha256(f"{array.dtype.str}|{array.shape}|".encode())
    digest.update(array.tobytes())
    return digest.hexdigest()


def params_record(params: Any) -> dict[str, Any]:
    """The parameters' digest (over the sorted leaf digests) and each leaf's short digest by path."""
    flat, _ = jax.tree_util.tree_flatten_with_path(params)
    leaves = {jax.tree_util.keystr(path): leaf_digest(leaf) for path, leaf in flat}
    combined = hashlib.sha256("".join(sorted(leaves.values())).encode()).hexdigest()
    return {"params": combined, "leaves": {path: digest[:16] for path, digest in leaves.items()}}


def scores(frame: Any, columns: tuple[str, ...]) -> list[dict[str, Any]]:
    """An evaluation's rows (run, env and ``columns``), as JSON values that compare exactly."""
    keep = ("run", "env", *columns)
    return [{name: _plain(row[name]) for name in keep} for row in frame.to_dict("records")]


def _plain(value: Any) -> Any:
    if isinstance(value, str):
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    number = float(value)
    return None if np.isnan(number) else number  # NaN (an AUC of one action) as null


def record(policy: Policy, held_out: np.ndarray, evaluation: list[dict[str, Any]]) -> dict[str, Any]:
    logits = np.asarray(policy.logits(held_out), dtype=np.float32)
    return {
        **params_record(policy.params),
        "logits": leaf_digest(logits),
        "evaluation": evaluation,
    }


# --------------------------------------------------------------------------- data (shared)


@pytest.fixture(scope="session")
def control_data() -> Callable[[str], tuple[Dataset, Dataset]]:
    """CartPole demonstrations seen through ``columns``: training (seed 0) and held-out (seed 1)."""
    cache: dict[str, tuple[Dataset, Dataset]] = {}

    def get(columns: str) -> tuple[Dataset, Dataset]:
        if columns not in cache:
            suite = get_suite("cartpole", columns=columns)
            cache[columns] = (icil.collect(suite, n_traj=2, seed=0), icil.collect(suite, n_traj=1, seed=1))
        return cache[columns]

    return get


def random_act(stacks: np.ndarray) -> np.ndarray:
    """A fixed function of the newest frame, so that collection is reproducible (tests/test_frames.py)."""
    return (stacks[:, -1].astype(np.int64).sum(axis=(1, 2)) % 9).astype(np.int64)


@pytest.fixture(scope="session")
def frame_data():
    """BeamRider games (84x84 grey, 4-frame stacks) through the +-10 degree training cameras."""
    pytest.importorskip("ale_py")
    from icil.envs.rotated import AtariSettings
    from icil.suites.collect_frames import collect_frame_demonstrations

    cameras = {"train0": 10.0, "train1": -10.0}

    def games(seed: int, steps: int):
        return collect_frame_demonstrations(
            random_act, AtariSettings(), cameras, n_traj=1, seed=seed, n_actions=9, max_steps=steps
        )

    return games(0, 12), games(1, 6)


@pytest.fixture(scope="session")
def clinical_data():
    """Small icu-hospitals cohorts: two training hospitals and the held-out one."""
    pytest.importorskip("icu_sepsis")
    from icil.suites.clinical import get_clinical_suite

    return get_clinical_suite(n_patients=30).cohorts(seed=0)


# --------------------------------------------------------------------------- cases


def control_case(method: str, columns: str = "all") -> Callable[[Any], dict[str, Any]]:
    def run(request: pytest.FixtureRequest) -> dict[str, Any]:
        train, held = request.getfixturevalue("control_data")(columns)
        config = {"steps": STEPS, **({"ebm_steps": EBM_STEPS} if method == "icil" else {})}
        policy = icil.train(train, method, seeds=list(SEEDS), config=config)
        returns = icil.evaluate(policy, envs=("train0", "test"), episodes=EPISODES)
        matched = icil.evaluate(policy, data=held)
        evaluation = scores(returns.rows, ("return", "action_match")) + scores(
            matched.rows, ("acc", "auc", "apr")
        )
        return record(policy, held.transitions.obs, evaluation)

    return run


def frame_case(method: str, seeds: tuple[int, ...] = SEEDS) -> Callable[[Any], dict[str, Any]]:
    def run(request: pytest.FixtureRequest) -> dict[str, Any]:
        train, held = request.getfixturevalue("frame_data")
        config = {"steps": FRAME_STEPS, **({"ebm_steps": FRAME_STEPS} if method == "icil" else {})}
        policy = icil.train(train, method, seeds=list(seeds), config=config)
        predicted = policy.act(held.obs)
        matched = [
            {"run": run, "acc": float(np.mean(predicted[run] == held.actions))} for run in range(len(seeds))
        ]
        return record(policy, held.obs, matched)

    return run


def clinical_case(method: str) -> Callable[[Any], dict[str, Any]]:
    def run(request: pytest.FixtureRequest) -> dict[str, Any]:
        cohorts = request.getfixturevalue("clinical_data")
        policy = icil.train(cohorts.train, method, seeds=list(SEEDS), config={"steps": STEPS})
        matched = icil.evaluate(policy, data=Dataset(cohorts.test, {}, Path("<memory>")))
        return record(policy, cohorts.test.obs, scores(matched.rows, ("acc", "auc", "apr")))

    return run


@dataclass(frozen=True)
class Case:
    name: str
    run: Callable[[pytest.FixtureRequest], dict[str, Any]]
    marks: tuple = ()


CASES = [
    *(Case(f"cartpole/{method}", control_case(method)) for method in METHODS),
    Case("cartpole-causal-only/bc", control_case("bc", "causal")),
    Case("cartpole-spurious-only/bc", control_case("bc", "spurious")),
    Case("beamrider-frames/bc", frame_case("bc")),
    # one run: ICIL's frame programs compile for ~20 s, a second vmapped run costs ~12 s more (the
    # runs' axis is pinned by every other case)
    Case("beamrider-frames/icil", frame_case("icil", seeds=(0,))),
    Case("icu-hospitals/bc", clinical_case("bc")),
]


# --------------------------------------------------------------------------- the file


def host() -> dict[str, Any]:
    """What the bits depend on beyond the code and the libraries: skips the comparison where it differs."""
    flags = set()
    with_cpuinfo = Path("/proc/cpuinfo")
    if with_cpuinfo.exists():
        for line in with_cpuinfo.read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    return {
        "machine": platform.machine(),
        "backend": jax.default_backend(),
        "cpu_features": [name for name in CPU_FEATURES if name in flags],
        "xla_flags": xla_flags(),
    }


def xla_flags() -> str:
    """``XLA_FLAGS`` as a sorted set of flags, less the host's device count (icil sets it from the
    cores; it does not move a run's numbers). pytest-xdist's workers inherit the flags conftest set
    and add them again: the same set."""
    flags = set(os.environ.get("XLA_FLAGS", "").split())
    return " ".join(sorted(f for f in flags if not f.startswith("--xla_force_host_platform_device_count")))


def libraries() -> dict[str, str | None]:
    """The versions of the numerical libraries: the comparison fails where they differ."""
    versions: dict[str, str | None] = {}
    for name in LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def header() -> dict[str, Any]:
    return {
        "schema": SCHEMA,
        "produced_by": REGENERATE,
        "about": (
            "Digests of small training cells of every method (tests/test_digest.py): sha256 of the "
            "trained policy parameters (sorted leaf digests of dtype, shape and bytes), of the logits "
            "on held-out data, and the evaluation scores. Computed under tests/conftest.py's cheap "
            "XLA flags, on the host and libraries below."
        ),
        "config": {
            "seeds": list(SEEDS),
            "steps": STEPS,
            "ebm_steps": EBM_STEPS,
            "episodes": EPISODES,
            "frame_steps": FRAME_STEPS,
            "frame_icil_seeds": [0],
        },
        "host": host(),
        "libraries": libraries(),
    }


@pytest.fixture(scope="session")
def stored() -> dict[str, Any]:
    return json.loads(DIGESTS.read_text()) if DIGESTS.exists() else {}


@pytest.fixture(scope="session")
def updated(stored):
    """The records computed in this session; written to the file at its end with ICIL_UPDATE_DIGESTS=1."""
    records: dict[str, dict[str, Any]] = {}
    yield records
    if UPDATE and records:
        known = [case.name for case in CASES]
        kept = {name: value for name, value in stored.get("cases", {}).items() if name in known}
        merged = {**kept, **records}
        content = {"header": header(), "cases": {name: merged[name] for name in known if name in merged}}
        DIGESTS.parent.mkdir(parents=True, exist_ok=True)
        DIGESTS.write_text(dump(content))


def dump(value: Any, depth: int = 0) -> str:
    """``value`` as indented JSON with each short innermost list or object (an evaluation row) on one line."""
    compact = json.dumps(value)
    if not isinstance(value, dict | list) or not value:
        return compact + ("\n" if depth == 0 else "")
    items = value.values() if isinstance(value, dict) else value
    if len(compact) <= 100 and not any(isinstance(item, dict | list) for item in items):
        return compact
    pad = " " * (depth + 1)
    if isinstance(value, dict):
        lines = [f"{pad}{json.dumps(key)}: {dump(item, depth + 1)}" for key, item in value.items()]
        opened, closed = "{", "}"
    else:
        lines = [f"{pad}{dump(item, depth + 1)}" for item in value]
        opened, closed = "[", "]"
    text = opened + "\n" + ",\n".join(lines) + "\n" + " " * depth + closed
    return text + ("\n" if depth == 0 else "")


def check_environment(stored: dict[str, Any]) -> None:
    if not stored:
        pytest.fail(f"{DIGESTS} is missing; make it with: {REGENERATE}", pytrace=False)
    recorded = stored.get("header", {})
    hosts = recorded.get("host", {}), host()
    if hosts[0] != hosts[1]:
        differ = {
            k: (hosts[0].get(k), hosts[1].get(k)) for k in hosts[1] if hosts[0].get(k) != hosts[1].get(k)
        }
        pytest.skip(f"digests were made on another host ({differ}, recorded vs here): bits are per host")
    versions = recorded.get("libraries", {}), libraries()
    if versions[0] != versions[1]:
        differ = {
            k: (versions[0].get(k), versions[1].get(k))
            for k in versions[1]
            if versions[0].get(k) != versions[1].get(k)
        }
        pytest.fail(
            f"digests were made with other library versions ({differ}, recorded vs here), which may "
            f"move the numbers; check that, then regenerate: {REGENERATE}",
            pytrace=False,
        )


def differences(expected: dict[str, Any], actual: dict[str, Any]) -> list[str]:
    """What moved, in words."""
    moved = []
    if expected.get("params") != actual["params"]:
        old = set(expected.get("leaves", {}).values())
        changed = [path for path, digest in actual["leaves"].items() if digest not in old]
        shown = ", ".join(changed[:4]) + (f" and {len(changed) - 4} more" if len(changed) > 4 else "")
        moved.append(f"trained parameters (leaves {shown or 'reordered'})")
    if expected.get("logits") != actual["logits"]:
        moved.append("logits on the held-out data")
    if expected.get("evaluation") != actual["evaluation"]:
        pairs = zip(expected.get("evaluation", []), actual["evaluation"], strict=False)
        rows = [f"{old} -> {new}" for old, new in pairs if old != new][:3]
        moved.append(f"evaluation ({'; '.join(rows) or 'rows added or removed'})")
    return moved


@pytest.mark.parametrize("case", [pytest.param(c, id=c.name, marks=c.marks) for c in CASES])
def test_the_numbers_do_not_move(case, request, stored, updated):
    if not UPDATE:
        check_environment(stored)
        if case.name not in stored.get("cases", {}):
            pytest.fail(
                f"case {case.name} has no digest in {DIGESTS}; add it with: {REGENERATE}", pytrace=False
            )
    actual = case.run(request)
    if UPDATE:
        updated[case.name] = actual
        return
    moved = differences(stored["cases"][case.name], actual)
    if moved:
        pytest.fail(
            f"case {case.name}: the numbers moved for the same seeds: {'; '.join(moved)}. If the change "
            f"is meant to move them, regenerate tests/data/digests.json: {REGENERATE}",
            pytrace=False,
        )


def test_the_file_holds_only_known_cases(stored):
    if not stored or UPDATE:
        pytest.skip("no digests file yet" if not stored else "being regenerated")
    stale = sorted(set(stored["cases"]) - {case.name for case in CASES})
    assert not stale, (
        f"{DIGESTS} holds digests of cases that no longer exist: {stale}; regenerate: {REGENERATE}"
    )
