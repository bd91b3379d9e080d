"""The docs hold to the code: a short README whose links resolve, and an "Adding a method" page whose
method is real code that registers and trains (on the shipped expert's CartPole demonstrations).

The site itself is built by ``mkdocs build --strict`` in ``make test``; these tests cover what the
build cannot see.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from icil.data.transitions import Transitions
from icil.engine.training import fit
from icil.methods import METHODS, build_method
from icil.methods.method import DataSpec
from icil.policy.trained import from_fit

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
ADDING_A_METHOD = ROOT / "docs" / "adding-a-method.md"
README_MAX_LINES = 200

_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_REFERENCE = re.compile(r"^\s*\[[^\]]+\]:\s*(\S+)", re.M)
_HTML_SOURCE = re.compile(r"""<(?:img|a)\s[^>]*(?:src|href)=["']([^"']+)["']""")
_FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.M | re.S)


def relative_links(markdown: str) -> list[str]:
    """The link and image targets of a Markdown text that point into the repository (no URL, no anchor)."""
    prose = _FENCE.sub("", markdown)  # code blocks hold shell and Python, not links
    targets = [*_LINK.findall(prose), *_REFERENCE.findall(prose), *_HTML_SOURCE.findall(prose)]
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:", t) and not t.startswith("#")]


def code_block(markdown: str, first_line: str) -> str:
    """The one fenced code block of ``markdown`` whose first line is ``first_line``, without that line."""
    blocks = [block for block in _FENCE.findall(markdown) if block.splitlines()[:1] == [first_line]]
    assert len(blocks) == 1, f"expected one code block starting with {first_line!r}, found {len(blocks)}"
    return blocks[0].split("\n", 1)[1]


def test_readme_has_at_most_200_lines():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines; move the rest into docs/"


def test_every_relative_link_in_the_readme_points_at_a_file():
    links = relative_links(README.read_text(encoding="utf-8"))
    assert links, "README.md links no docs page or figure"
    missing = [link for link in links if not (ROOT / link.split("#")[0]).exists()]
    assert not missing, f"README.md links to files that do not exist: {missing}"


def test_relative_links_sees_links_images_and_references_but_not_code():
    text = (
        "See [the docs](docs/index.md#top) and ![a figure](results/a.png).\n"
        "[ref]: docs/cli.md\n"
        '<img src="results/b.png">\n'
        "[web](https://example.org) [here](#anchor)\n"
        "```bash\necho [not](a/link.md)\n```\n"
    )
    assert relative_links(text) == ["docs/index.md#top", "results/a.png", "docs/cli.md", "results/b.png"]


def _walkthrough_method(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> tuple[str, str]:
    """The page's file, imported as the module its registry line names, and registered by that line.

    Returns the method's name and the file's source.
    """
    page = ADDING_A_METHOD.read_text(encoding="utf-8")
    source = code_block(page, "# src/icil/methods/bc_l2.py")
    registry = code_block(page, "# src/icil/methods/__init__.py, in METHODS")
    match = re.fullmatch(r'\s*"([a-z0-9-]+)": "([\w.]+):(\w+)",\s*', registry)
    assert match, f"the registry block is not one METHODS entry: {registry!r}"
    name, module_name, class_name = match.groups()
    assert module_name == "icil.methods.bc_l2", "the registry line names another module than the file"
    path = tmp_path / "bc_l2.py"
    path.write_text(source, encoding="utf-8")
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, module_name, module)
    spec.loader.exec_module(module)
    monkeypatch.setitem(METHODS, name, f"{module_name}:{class_name}")
    return name, source


def test_adding_a_method_walkthrough_trains(monkeypatch, tmp_path, cartpole_data: Transitions):
    name, _ = _walkthrough_method(monkeypatch, tmp_path)
    method = build_method(name, DataSpec.of(cartpole_data), {"steps": 600})
    assert method.name == name and method.config.l2_weight == 1e-4
    result = fit(method, [cartpole_data], [0], chunk_steps=200)
    ce = [entry["ce"][0] for entry in result.history]
    assert ce[-1] < ce[0], f"the cross-entropy did not fall over training: {ce}"
    policy = from_fit(method, result.state, (0,), {})
    accuracy = float((policy.act(cartpole_data.obs)[0] == cartpole_data.actions).mean())
    chance = float(np.bincount(cartpole_data.actions).max() / len(cartpole_data.actions))
    # measured: 0.906 after 600 updates on these 2000 transitions (chance, the majority action, about 0.5)
    assert accuracy > max(0.8, chance + 0.2), f"accuracy {accuracy:.3f} on its own training data"

    # the penalty does what the page says: a larger weight ends with smaller parameters
    heavy = build_method(name, DataSpec.of(cartpole_data), {"steps": 600, "l2_weight": 1e-2})
    heavy_l2 = fit(heavy, [cartpole_data], [0], chunk_steps=200).history[-1]["l2"][0]
    assert heavy_l2 < 0.5 * result.history[-1]["l2"][0]


def test_the_walkthrough_file_passes_the_projects_lint(monkeypatch, tmp_path):
    _, source = _walkthrough_method(monkeypatch, tmp_path)
    # as if it were src/icil/methods/bc_l2.py, so ruff reads the project's settings
    as_if = str(ROOT / "src" / "icil" / "methods" / "bc_l2.py")
    for command in (["check"], ["format", "--check"]):
        done = subprocess.run(
            [sys.executable, "-m", "ruff", *command, "--stdin-filename", as_if, "-"],
            input=source,
            capture_output=True,
            text=True,
            check=False,
        )
        assert done.returncode == 0, f"ruff {' '.join(command)}: {done.stdout}{done.stderr}"
