"""The public API (``import icil``): collect, train, evaluate, predict and reproduce on real
CartPole demonstrations, each against the command that calls it: the same files, the same numbers."""

from __future__ import annotations

import contextlib
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

import icil
from grids import tiny_grid_toml
from icil import api
from icil.cli import main
from icil.data.store import load_dataset
from icil.errors import IcilError
from icil.policy.trained import Policy
from icil.suites.control import get_suite

README = Path(__file__).parent.parent / "README.md"
TIMING = ["wall_s", "train_s", "eval_s", "code_version"]


def icil_command(*args: object) -> tuple[int, str, str]:
    """``icil ARGS`` in this process: exit code, stdout, stderr (usable in module fixtures)."""
    out, err = io.StringIO(), io.StringIO()
    saved, sys.argv = sys.argv, ["icil", *map(str, args)]
    code = 0
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main()
    except SystemExit as exit_info:
        code = 0 if exit_info.code is None else exit_info.code
    finally:
        sys.argv = saved
    return code, out.getvalue(), err.getvalue()


def files_of(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def assert_same_params(one: Policy, other: Policy) -> None:
    leaves, others = jax.tree.leaves(one.params), jax.tree.leaves(other.params)
    assert len(leaves) == len(others)
    for a, b in zip(leaves, others, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # to the bit


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> dict[str, Path]:
    """One dataset and a BC policy (2 runs, 200 updates, half the trajectories held out) made by
    the commands."""
    root = tmp_path_factory.mktemp("cli")
    data, policy = root / "data", root / "policy"
    assert (
        icil_command("collect", "--suite", "cartpole", "--n-traj", "2", "--seed", "3", "--out", data)[0] == 0
    )
    code, _, err = icil_command(
        "train",
        "--method",
        "bc",
        "--data",
        data,
        "--seeds",
        "2",
        "--steps",
        "200",
        "--holdout",
        "0.5",
        "--out",
        policy,
    )
    assert code == 0, err
    return {"data": data, "policy": policy}


# --------------------------------------------------------------------------- import icil


def test_import_icil_loads_no_jax_until_a_function_is_used():
    code = (
        "import sys, icil\n"
        "assert callable(icil.train) and 'icil.api' in sys.modules and 'jax' not in sys.modules\n"
        "print(sorted(n for n in ('collect', 'train', 'evaluate', 'predict', 'reproduce') if n in dir(icil)))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "['collect', 'evaluate', 'predict', 'reproduce', 'train']"
    with pytest.raises(AttributeError, match="no attribute 'fit'"):
        icil.fit  # noqa: B018


# --------------------------------------------------------------------------- collect


def test_collect_gives_the_dataset_icil_collect_saves(saved, tmp_path):
    in_memory = icil.collect("cartpole", n_traj=2, seed=3)
    written = icil.collect(get_suite("cartpole"), 2, seed=3, out=tmp_path / "data")
    assert files_of(tmp_path / "data") == files_of(saved["data"])  # byte for byte, manifest included
    loaded = load_dataset(saved["data"])
    for dataset in (in_memory, written):
        for name, array in loaded.transitions.arrays().items():
            np.testing.assert_array_equal(getattr(dataset.transitions, name), array)
    assert written.manifest == loaded.manifest and written.path == tmp_path / "data"
    assert in_memory.manifest["suite"] == loaded.manifest["suite"] and str(in_memory.path) == "<memory>"


def test_collect_passes_suite_options_and_refuses_bad_input(tmp_path):
    six = icil.collect("cartpole", n_traj=1, seed=0, n_spurious=6, include_id=False)
    assert six.transitions.obs_dim == 4 + 6 and six.manifest["suite"]["n_spurious"] == 6
    with pytest.raises(IcilError, match="go with a suite name, not a suite object"):
        icil.collect(get_suite("cartpole"), 1, n_spurious=6)
    with pytest.raises(IcilError, match="unknown suite 'pong'"):
        icil.collect("pong", 1)
    with pytest.raises(IcilError, match="--n-traj must be at least 1, got 0"):
        icil.collect("cartpole", 0)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(IcilError, match="directory is not empty"):
        icil.collect("cartpole", 1, out=tmp_path / "full")


# --------------------------------------------------------------------------- train


def test_train_gives_the_command_s_policy_to_the_bit(saved, tmp_path):
    """From the dataset's path (with ``out``) and from the collected dataset in memory, the API
    trains the parameters ``icil train`` saved, and with ``out`` writes the same files."""
    cli = Policy.load(saved["policy"])
    options = dict(method="bc", seeds=[0, 1], config={"steps": 200}, holdout=0.5)
    from_path = icil.train(saved["data"], **options, out=tmp_path / "policy")
    in_memory = icil.train(icil.collect("cartpole", n_traj=2, seed=3), **options)
    for policy in (from_path, in_memory, Policy.load(tmp_path / "policy")):
        assert_same_params(policy, cli)
    ours, theirs = files_of(tmp_path / "policy"), files_of(saved["policy"])
    assert set(ours) == set(theirs) == {"policy.json", "params.msgpack", "history.csv"}
    assert ours["params.msgpack"] == theirs["params.msgpack"] and ours["history.csv"] == theirs["history.csv"]
    config, expected = json.loads(ours["policy.json"]), json.loads(theirs["policy.json"])
    config["info"].pop("seconds"), expected["info"].pop("seconds")  # the training's wall times
    assert config == expected  # provenance too: data, suite, holdout
    assert in_memory.info["data"] == "<memory>" and in_memory.info["holdout"] == expected["info"]["holdout"]


def test_train_takes_one_seed_and_refuses_bad_input(saved, tmp_path):
    one = icil.train(saved["data"], "bc", seeds=4, config={"steps": 20})
    assert one.seeds == (4,) and one.n_runs == 1
    with pytest.raises(IcilError, match="a policy is already saved there"):
        icil.train(saved["data"], "bc", out=saved["policy"])
    with pytest.raises(IcilError, match="seeds lists a seed twice"):
        icil.train(saved["data"], "bc", seeds=[1, 1])
    with pytest.raises(IcilError, match="seeds must be a whole number from 0"):
        icil.train(saved["data"], "bc", seeds=[-1])
    with pytest.raises(IcilError, match="unknown method 'nosuch'"):
        icil.train(saved["data"], "nosuch")
    with pytest.raises(IcilError, match="unknown config field"):
        icil.train(saved["data"], "bc", config={"stepz": 10})
    with pytest.raises(IcilError, match=r"manifest\.json: file not found"):
        icil.train(tmp_path / "missing", "bc")


# --------------------------------------------------------------------------- evaluate


def test_evaluate_writes_what_icil_evaluate_writes(saved, tmp_path):
    code, stdout, err = icil_command(
        "evaluate", "--policy", saved["policy"], "--episodes", "2", "--out", tmp_path / "cli.csv"
    )
    assert code == 0, err
    scores = icil.evaluate(
        saved["policy"], "cartpole", envs=["train0", "test"], episodes=2, out=tmp_path / "api.csv"
    )
    assert (tmp_path / "api.csv").read_bytes() == (tmp_path / "cli.csv").read_bytes()
    assert (scores.method, scores.on, scores.kind) == ("bc", "cartpole", "returns")
    assert len(scores.rows) == 4 and set(scores.rows["env"]) == {"train0", "test"}
    assert "bc on cartpole" in stdout
    in_memory = icil.evaluate(Policy.load(saved["policy"]), envs=("train0", "test"), episodes=2)
    pd.testing.assert_frame_equal(in_memory.rows, scores.rows)  # the suite recorded in the policy
    summary = scores.summary().set_index("env")
    assert summary.loc["test", "count"] == 2
    assert summary.loc["test", "mean"] == pytest.approx(
        scores.rows.query("env == 'test'")["normalized_return"].mean()
    )


def test_evaluate_action_matching_and_refusals(saved):
    matching = icil.evaluate(saved["policy"], data=saved["data"])
    assert matching.kind == "action_matching" and (matching.rows["acc"] > 0.7).all()
    assert set(matching.rows["env"]) == {"train0", "train1"}
    with pytest.raises(IcilError, match="was trained on suite cartpole, not acrobot"):
        icil.evaluate(saved["policy"], "acrobot", episodes=1)
    with pytest.raises(IcilError, match="has no environment 'foo'"):
        icil.evaluate(saved["policy"], envs=["foo"], episodes=1)
    with pytest.raises(IcilError, match="--episodes must be at least 1"):
        icil.evaluate(saved["policy"], episodes=0)
    with pytest.raises(IcilError, match=r"noise_std=0\.01\); the policy .* was trained on suite cartpole"):
        icil.evaluate(saved["policy"], get_suite("cartpole", noise_std=0.01), episodes=1)


# --------------------------------------------------------------------------- predict


def test_predict_gives_the_greedy_actions_of_every_run(saved):
    policy = Policy.load(saved["policy"])
    data = load_dataset(saved["data"]).transitions
    actions = icil.predict(saved["policy"], data.obs)
    assert actions.shape == (2, len(data)) and actions.dtype.kind == "i"
    np.testing.assert_array_equal(actions, policy.logits(data.obs).argmax(axis=-1))
    np.testing.assert_array_equal(icil.predict(policy, data.obs, run=1), actions[1])
    assert ((actions == data.actions).mean(axis=1) > 0.7).all()  # the expert's action, mostly
    with pytest.raises(IcilError, match=r"give a batch \(n, 8\)"):
        icil.predict(policy, data.obs[0])
    with pytest.raises(IcilError, match=r"non-finite values .* row\(s\) 1 "):
        icil.predict(policy, np.where(np.arange(3)[:, None] == 1, np.nan, data.obs[:3]))
    with pytest.raises(IcilError, match="run 2 is out of range"):
        icil.predict(policy, data.obs, run=2)


# --------------------------------------------------------------------------- reproduce


def sweep_numbers(root: Path) -> dict[str, object]:
    """Every file of a sweep, the tables without their timing columns (the report, which states
    the timings, by its first line)."""
    numbers: dict[str, object] = {}
    for name, content in files_of(root).items():
        if name.endswith("results.csv"):
            numbers[name] = pd.read_csv(io.BytesIO(content)).drop(columns=TIMING).to_csv(index=False)
        elif name.endswith((".md", ".png")) and not name.endswith(("choice.md", "rule.md", "calibration.md")):
            numbers[name] = "present"
        elif not name.endswith(".lock"):
            numbers[name] = content
    return numbers


def test_reproduce_writes_what_icil_reproduce_writes(tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text(
        tiny_grid_toml("figure3", [1], runs=2, episodes=2, steps=30, eval_envs=["train0", "test"])
    )
    outputs = icil.reproduce("figure3", out=tmp_path / "api", grid_file=grid, jobs=1)
    code, _, err = icil_command(
        "reproduce", "figure3", "--grid-file", grid, "--out", tmp_path / "cli", "--jobs", "1"
    )
    assert code == 0, err
    assert sweep_numbers(tmp_path / "api") == sweep_numbers(tmp_path / "cli")
    assert outputs.tables == (tmp_path / "api" / "figure3" / "cartpole" / "results.csv",)
    assert {p.name for p in outputs.written} >= {"report.md", "figure3_cartpole.png"} and not outputs.choices
    assert all(p.is_file() for p in outputs.written)
    assert (
        icil.reproduce("figure3", out=tmp_path / "api", grid_file=grid, jobs=1).tables == outputs.tables
    )  # resumed


def test_reproduce_writes_a_calibration_s_choice(tmp_path):
    """The control calibration's choice.json, rule.md and calibration.md from the API are the
    command's, and its choice line is the one the command prints."""
    text = tiny_grid_toml(
        "calibration-cartpole", [1], runs=2, episodes=2, steps=30, eval_envs=["train0", "test"]
    )
    text = text.replace('methods = ["bc"]', 'methods = ["bc", "causal-only", "spurious-only"]')
    grid = tmp_path / "calibration.toml"
    grid.write_text(text + '\n[[variants]]\nname = "paper"\nnoise_std = 0.001\n')
    outputs = icil.reproduce("calibration", out=tmp_path / "out", grid_file=grid, jobs=1)
    root = tmp_path / "out" / "calibration" / "cartpole"
    chosen = {name: (root / name).read_bytes() for name in ("choice.json", "rule.md", "calibration.md")}
    assert {root / name for name in chosen} <= set(outputs.written)
    assert len(outputs.choices) == 1 and outputs.choices[0].startswith("cartpole variant: ")
    for name in chosen:
        (root / name).unlink()
    code, stdout, err = icil_command(
        "reproduce", "calibration", "--grid-file", grid, "--out", tmp_path / "out"
    )
    assert code == 0, err
    assert "0 to run" in stdout  # the cells are the API's; the command only writes the choice again
    assert {name: (root / name).read_bytes() for name in chosen} == chosen
    assert "".join(outputs.choices[0].split()) in "".join(stdout.split())  # however rich wraps it


def test_prepare_sweep_refuses_bad_options_before_reading_the_grid(tmp_path):
    with pytest.raises(IcilError, match="--jobs must be at least 1"):
        api.prepare_sweep("no-such-experiment", out=tmp_path, jobs=0)
    with pytest.raises(IcilError, match="unknown --backend 'slurm'"):
        api.prepare_sweep("figure3", out=tmp_path, backend="slurm")
    with pytest.raises(IcilError, match="unknown experiment 'figure9'"):
        api.prepare_sweep("figure9", out=tmp_path)
    sweep = api.prepare_sweep("figure3", "cartpole", quick=True, out=tmp_path, methods=["bc"], n_traj=[1])
    assert [cell.label() for cell, _ in sweep.pending()] == ["cartpole bc N=1"]


# --------------------------------------------------------------------------- the README


def readme_example() -> str:
    """The first python block after the README's heading "## Python API"."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("\n## Python API\n") :]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match is not None, "README: no python block after '## Python API'"
    return match.group(1)


def test_readme_example(tmp_path, monkeypatch, capsys):
    """The README's example as written, scaled down where it would take minutes here: ICIL's
    updates, the evaluation episodes and the sweep's grid (the calls and their arguments
    otherwise as the README has them)."""
    real = {name: getattr(api, name) for name in ("train", "evaluate", "reproduce")}
    calls: list[str] = []

    def train(data, method, seeds=0, config=None, **options):
        calls.append("train")
        small = {**(config or {}), "steps": 200} | (
            {"ebm_steps": 20, "ebm_chain_steps": 5} if method == "icil" else {}
        )
        return real["train"](data, method, seeds, small, **options)

    def evaluate(policy, suite=None, envs=("train0", "test"), episodes=300, **options):
        calls.append("evaluate")
        return real["evaluate"](policy, suite, envs, min(episodes, 3), **options)

    def reproduce(experiment, suite=None, quick=False, out="results", **options):
        calls.append("reproduce")
        small = dict(methods=["bc"], n_traj=[1], runs=1, steps=30, episodes=2, jobs=1)
        return real["reproduce"](experiment, suite, quick, tmp_path / out, **options, **small)

    for name, function in (("train", train), ("evaluate", evaluate), ("reproduce", reproduce)):
        monkeypatch.setattr(api, name, function)
    monkeypatch.chdir(tmp_path)
    exec(compile(readme_example(), str(README), "exec"), {})
    assert calls == ["train", "evaluate", "reproduce"]
    assert (tmp_path / "results-quick" / "figure3" / "cartpole" / "results.csv").is_file()
