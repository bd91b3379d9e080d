"""Packaging and the CLI's front door: the licence, the dependency extras, ``icil --version``, help
texts that list the real choices, and the error when the box2d extra is missing."""

from __future__ import annotations

import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from icil import cli
from icil.cli import help_texts
from icil.envs.box2d import BOX2D_INSTALL, needs_box2d, require_box2d
from icil.envs.pool import EnvBank
from icil.envs.rollout import record_episodes
from icil.errors import IcilError
from icil.experiments.spec.grid import EXPERIMENTS
from icil.methods import METHODS
from icil.suites.control import TASKS
from icil.suites.suite import SUITE_FAMILIES

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def help_text(*args: str) -> str:
    """``icil ARGS --help`` as one line of words (no box drawing, no wrapping)."""
    result = CliRunner().invoke(cli.app, [*args, "--help"])
    assert result.exit_code == 0, result.output
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", result.output).split())


def names_in(text: str) -> set[str]:
    """Words of names like ``table2-25`` or ``bc-irm`` (a hyphen joins, a comma separates)."""
    return set(re.findall(r"[\w][\w-]*", text))


def listed(choices: str) -> list[str]:
    """``"a, b or c"`` as ``["a", "b", "c"]``."""
    return [name.strip() for name in re.split(r",| or ", choices) if name.strip()]


def test_version_prints_the_installed_version():
    result = CliRunner().invoke(cli.app, ["--version"])
    assert result.exit_code == 0
    assert result.output == f"icil {importlib.metadata.version('icil')}\n"


def test_the_help_texts_spell_out_the_registries():
    assert listed(help_texts.METHOD_NAMES) == list(METHODS)
    assert listed(help_texts.CONTROL_SUITES) == list(TASKS)
    assert listed(help_texts.GRID_SUITES) == list(SUITE_FAMILIES)


def test_train_and_reproduce_help_list_every_method_experiment_and_suite():
    assert set(METHODS) <= names_in(help_text("train"))
    reproduce = help_text("reproduce")
    assert set(EXPERIMENTS) <= names_in(reproduce)  # table2 itself, not only table2-paper
    assert set(METHODS) | set(SUITE_FAMILIES) <= names_in(reproduce)
    for command in ("collect", "evaluate"):
        assert set(TASKS) <= names_in(help_text(command)), command
    assert set(TASKS) <= names_in(help_text("experts", "train"))


def test_a_missing_box2d_is_one_error_naming_the_extra(monkeypatch):
    assert needs_box2d("LunarLander-v3") and not needs_box2d("CartPole-v1")
    require_box2d("LunarLander-v3")  # installed here (the dev extra includes box2d)
    monkeypatch.setitem(sys.modules, "Box2D", None)  # what an import without Box2D meets
    expected = re.escape(
        f"LunarLander-v3 needs Box2D, which is not installed: install icil's box2d extra ({BOX2D_INSTALL})"
    )
    for make in (
        lambda: require_box2d("LunarLander-v3"),
        lambda: EnvBank("LunarLander-v3", 2),  # evaluation rollouts
        lambda: record_episodes("LunarLander-v3", lambda s: [0] * len(s), 2, seed=0),  # collect
    ):
        with pytest.raises(IcilError, match=expected):
            make()
    require_box2d("CartPole-v1")  # other tasks do not need it
    assert BOX2D_INSTALL == "pip install 'icil[box2d]'"


def test_box2d_is_an_extra_that_dev_includes():
    extras = PYPROJECT["optional-dependencies"]
    assert not any("box2d" in dependency for dependency in PYPROJECT["dependencies"])
    assert "gymnasium>=1.0" in PYPROJECT["dependencies"]
    assert extras["box2d"] == ["gymnasium[box2d]>=1.0"]
    assert set(extras["box2d"]) <= set(extras["dev"])  # `make demo` and `make test` install .[dev]


def test_core_dependencies_and_python_have_no_upper_caps():
    assert not any("<" in dependency for dependency in PYPROJECT["dependencies"])
    assert "<" not in PYPROJECT["requires-python"]


def test_the_licence_file_is_the_mit_licence_pyproject_names():
    text = (ROOT / "LICENSE").read_text()
    assert PYPROJECT["license"] == {"text": "MIT"}
    assert text.startswith("MIT License\n")
    assert "Copyright (c) 2026 the icil developers" in text
    assert 'THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND' in text
