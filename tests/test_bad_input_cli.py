"""Bad input to the command line: every case gives one line naming what was wrong, exit code 2,
before any work; and no command writes outside the output directory it was given."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from grids import tiny_grid_toml
from icil.experiments.results.results_schema import write_schema
from icil.experiments.results.results_table import ALL_COLUMNS, COLUMNS
from in_process import run_icil

GRID = tiny_grid_toml()
OK_ROW = "figure3,cartpole,bc,1,0,test,45.0,0.05,0.5,,,,3,full,0.1 0.2 0.3,abc123,0.1.0,1.0,0.5,0.5,ok,"
"""A row's ``COLUMNS``; ``table`` adds the rest (a paper-default row, no intervals)."""
PAPER_DEFAULT = ",paper,-1," + "," * (len(ALL_COLUMNS) - len(COLUMNS) - 3)


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    """``icil ARGV`` in this process: its exit code and its standard error."""
    done = run_icil(capsys, *argv)
    return done.returncode, done.stderr


# --------------------------------------------------------------------------- input makers


def grid_file(content: str | bytes) -> Callable[[Path], list[str]]:
    def make(root: Path) -> list[str]:
        path = root / "grid.toml"
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        return ["reproduce", "figure3", "--grid-file", str(path), "--out", str(root / "out")]

    return make


def grid_with(field: str, value: str) -> Callable[[Path], list[str]]:
    """The tiny grid with one field's line replaced (or added)."""
    lines = [line for line in GRID.splitlines() if not line.startswith(f"{field} =")]
    return grid_file("\n".join([*lines, f"{field} = {value}"]) + "\n")


def results(content: bytes | str) -> Callable[[Path], list[str]]:
    def make(root: Path) -> list[str]:
        path = root / "res" / "figure3" / "cartpole" / "results.csv"
        path.parent.mkdir(parents=True)
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        write_schema(path.parent)
        return ["report", str(root / "res")]

    return make


def table(*rows: str) -> str:
    """A results table's text: every column, each row's ``COLUMNS`` and then ``PAPER_DEFAULT``."""
    return ",".join(ALL_COLUMNS) + "\n" + "".join(f"{row}{PAPER_DEFAULT}\n" for row in rows)


def args(*argv: str) -> Callable[[Path], list[str]]:
    """Fixed arguments; ``{tmp}`` is replaced by the test's directory."""
    return lambda root: [a.replace("{tmp}", str(root)) for a in argv]


def out_path(command: list[str], make_out: Callable[[Path], Path]) -> Callable[[Path], list[str]]:
    """``command`` with ``--out`` set to the path that ``make_out`` prepares."""
    return lambda root: [*[a.replace("{tmp}", str(root)) for a in command], "--out", str(make_out(root))]


def a_file(root: Path) -> Path:
    (root / "afile").write_text("x")
    return root / "afile"


def under_a_file(root: Path) -> Path:
    return a_file(root) / "sub"


def dangling_link(root: Path) -> Path:
    (root / "link").symlink_to(root / "missing")
    return root / "link"


def non_empty(root: Path) -> Path:
    (root / "full").mkdir()
    (root / "full" / "thing").write_text("x")
    return root / "full"


def existing_policy(root: Path) -> Path:
    (root / "policy").mkdir()
    (root / "policy" / "policy.json").write_text("{}")
    return root / "policy"


def a_directory(root: Path) -> Path:
    (root / "adir").mkdir()
    return root / "adir"


def too_long(root: Path) -> Path:
    return root / ("x" * 300)


COLLECT = ["collect", "--suite", "cartpole", "--n-traj", "1"]
TRAIN = ["train", "--method", "bc", "--data", "{tmp}/data"]
REPRODUCE = ["reproduce", "figure3", "--out", "{tmp}/out"]

CASES = [
    # command-line arguments
    (
        "episodes-0",
        args("evaluate", "--policy", "{tmp}/p", "--episodes", "0"),
        "--episodes must be at least 1",
    ),
    ("envs-empty", args("evaluate", "--policy", "{tmp}/p", "--envs", ","), "--envs names no environment"),
    ("seed-negative", args(*COLLECT, "--seed", "-1", "--out", "{tmp}/d"), "--seed must be a whole number"),
    ("seed-huge", args(*COLLECT, "--seed", str(2**40), "--out", "{tmp}/d"), "--seed must be a whole number"),
    ("seeds-negative", args(*TRAIN, "--seeds", "1,-2", "--out", "{tmp}/p"), "--seeds must be a whole number"),
    ("seeds-zero", args(*TRAIN, "--seeds", "0", "--out", "{tmp}/p"), "--seeds must be at least 1"),
    ("seeds-twice", args(*TRAIN, "--seeds", "1,1", "--out", "{tmp}/p"), "--seeds lists a seed twice"),
    ("seeds-words", args(*TRAIN, "--seeds", "three", "--out", "{tmp}/p"), "--seeds must be a count"),
    ("set-inf", args(*TRAIN, "--set", "learning_rate=inf", "--out", "{tmp}/p"), "must be a finite number"),
    ("set-nan", args(*TRAIN, "--set", "learning_rate=nan", "--out", "{tmp}/p"), "must be a finite number"),
    ("set-huge", args(*TRAIN, "--set", "learning_rate=1e999", "--out", "{tmp}/p"), "must be a finite number"),
    ("set-no-value", args(*TRAIN, "--set", "steps", "--out", "{tmp}/p"), "--set expects key=value"),
    ("set-float-steps", args(*TRAIN, "--set", "steps=1.5", "--out", "{tmp}/p"), "'steps' must be an integer"),
    ("set-unknown", args(*TRAIN, "--set", "nosuch=1", "--out", "{tmp}/p"), "unknown config field(s) nosuch"),
    (
        "train-method",
        args("train", "--method", "foo", "--data", "d", "--out", "{tmp}/p"),
        "unknown method 'foo'",
    ),
    (
        "collect-n-traj-0",
        args("collect", "--suite", "cartpole", "--n-traj", "0", "--out", "{tmp}/d"),
        "--n-traj",
    ),
    (
        "collect-suite",
        args("collect", "--suite", "pong", "--n-traj", "1", "--out", "{tmp}/d"),
        "unknown suite",
    ),
    ("methods-foo", args(*REPRODUCE, "--methods", "foo"), "unknown method 'foo' for suite cartpole"),
    ("n-traj-0", args(*REPRODUCE, "--n-traj", "0"), "--n-traj must be at least 1, got 0"),
    ("n-traj-words", args(*REPRODUCE, "--n-traj", "1,x"), "--n-traj must be comma-separated integers"),
    ("n-traj-empty", args(*REPRODUCE, "--n-traj", ","), "--n-traj must not be empty"),
    ("eval-envs-foo", args(*REPRODUCE, "--eval-envs", "foo"), "suite cartpole has no environment foo"),
    ("suite-escape", args(*REPRODUCE, "--suite", "../../../x"), "--suite '../../../x' is not a safe name"),
    ("suite-absolute", args(*REPRODUCE, "--suite", "/tmp/x"), "is not a safe name"),
    ("suite-unknown", args(*REPRODUCE, "--suite", "pong"), "unknown suite 'pong'"),
    ("reproduce-episodes-0", args(*REPRODUCE, "--episodes", "0"), "--episodes must be at least 1"),
    ("reproduce-runs-0", args(*REPRODUCE, "--runs", "0"), "--runs must be at least 1"),
    ("reproduce-steps-0", args(*REPRODUCE, "--steps", "0"), "--steps must be at least 1"),
    ("backend", args(*REPRODUCE, "--backend", "spark"), "unknown --backend 'spark'"),
    ("ablation-bc", args(*REPRODUCE, "--ablations", "no-inv"), "use them with --methods icil only"),
    ("ablation-foo", args(*REPRODUCE, "--methods", "icil", "--ablations", "foo"), "unknown ablation"),
    ("experiment", args("reproduce", "figure9", "--out", "{tmp}/out"), "unknown experiment 'figure9'"),
    (
        "table2-method",
        args("reproduce", "table2-paper", "--methods", "foo", "--out", "{tmp}/o"),
        "unknown method",
    ),
    (
        "table2-env",
        args("reproduce", "table2-paper", "--eval-envs", "x", "--out", "{tmp}/o"),
        "has no environment x",
    ),
    ("diagnose-method", args("diagnose", "--methods", "gail", "--out", "{tmp}/d"), "unknown method(s) gail"),
    ("diagnose-suite", args("diagnose", "--suite", "pong", "--out", "{tmp}/d"), "unknown suite 'pong'"),
    ("diagnose-runs", args("diagnose", "--runs", "0", "--out", "{tmp}/d"), "--runs must be at least 1"),
    ("experts-episodes", args("experts", "evaluate", "cartpole", "--episodes", "0"), "--episodes must be"),
    ("experts-seed", args("experts", "evaluate", "cartpole", "--seed", "-1"), "--seed must be"),
    (
        "demo-episodes",
        args("demo", "--episodes", "0", "--out", "{tmp}/demo"),
        "--episodes must be at least 1",
    ),
    ("demo-seeds", args("demo", "--seeds", "0", "--out", "{tmp}/demo"), "--seeds must be at least 1"),
    ("demo-n-traj", args("demo", "--n-traj", "0", "--out", "{tmp}/demo"), "--n-traj must be at least 1"),
    ("demo-steps", args("demo", "--steps", "0", "--out", "{tmp}/demo"), "--steps must be at least 1"),
    # output paths
    ("collect-out-file", out_path(COLLECT, a_file), "a file is there, not a directory"),
    ("collect-out-under-file", out_path(COLLECT, under_a_file), "afile is a file, not a directory"),
    ("collect-out-long", out_path(COLLECT, too_long), "longer than 255 bytes"),
    ("collect-out-dangling", out_path(COLLECT, dangling_link), "symbolic link to a missing target"),
    ("collect-out-not-empty", out_path(COLLECT, non_empty), "directory is not empty"),
    ("table-out-dangling", out_path(["collect", "--from-table", "t.csv"], dangling_link), "missing target"),
    ("train-out-file", out_path(TRAIN, a_file), "a file is there, not a directory"),
    ("train-out-dangling", out_path(TRAIN, dangling_link), "symbolic link to a missing target"),
    ("train-out-policy", out_path(TRAIN, existing_policy), "a policy is already saved there"),
    ("evaluate-out-dir", out_path(["evaluate", "--policy", "{tmp}/p"], a_directory), "a directory is there"),
    ("evaluate-out-under-file", out_path(["evaluate", "--policy", "{tmp}/p"], under_a_file), "is a file"),
    ("reproduce-out-file", out_path(["reproduce", "figure3"], a_file), "a file is there, not a directory"),
    ("reproduce-out-long", out_path(["reproduce", "figure3"], too_long), "longer than 255 bytes"),
    ("demo-out-file", out_path(["demo"], a_file), "a file is there, not a directory"),
    ("demo-out-dangling", out_path(["demo"], dangling_link), "symbolic link to a missing target"),
    # grid files
    ("grid-steps-float", grid_with("steps", "1.5"), "grid field 'steps' must be a whole number, got 1.5"),
    ("grid-runs-bool", grid_with("runs", "true"), "grid field 'runs' must be a whole number"),
    ("grid-n-traj-scalar", grid_with("n_traj", "1"), "grid field 'n_traj' must be a list, e.g. n_traj = [1]"),
    ("grid-suites-scalar", grid_with("suites", '"cartpole"'), "grid field 'suites' must be a list"),
    ("grid-n-traj-empty", grid_with("n_traj", "[]"), "grid field 'n_traj' must not be empty"),
    ("grid-n-traj-twice", grid_with("n_traj", "[1, 1]"), "lists a value twice"),
    ("grid-n-traj-float", grid_with("n_traj", "[1.5]"), "must be a whole number, got 1.5"),
    (
        "grid-experiment-abs",
        grid_with("experiment", '"/abs"'),
        "grid field 'experiment' '/abs' is not a safe",
    ),
    ("grid-experiment-up", grid_with("experiment", '"../up"'), "is not a safe name"),
    ("grid-suite-escape", grid_with("suites", '["../x"]'), "grid field 'suites' '../x' is not a safe name"),
    ("grid-method-foo", grid_with("methods", '["foo"]'), "unknown method 'foo'"),
    ("grid-env-foo", grid_with("eval_envs", '["foo"]'), "has no environment foo"),
    ("grid-unknown-field", grid_with("colour", '"red"'), "unknown grid field(s) colour"),
    ("grid-inf", grid_with("overrides", "{ learning_rate = inf }"), "learning_rate = inf is not a finite"),
    ("grid-bad-config", grid_with("overrides", "{ batch_size = 0 }"), "'batch_size' must be at least 1"),
    ("grid-overrides-scalar", grid_with("overrides", "3"), "must be a table of config fields"),
    ("grid-method-table-escape", grid_with("method_overrides", '{ "../x" = { steps = 3 } }'), "not a safe"),
    ("grid-not-toml", grid_file("steps = = 3\n"), "not valid TOML"),
    ("grid-binary", grid_file(b"steps = \xff\xfe\n"), "not a text file"),
    ("grid-incomplete", grid_file('experiment = "figure3"\n'), "incomplete grid"),
    ("grid-missing", args("reproduce", "figure3", "--grid-file", "{tmp}/no.toml"), "grid file not found"),
    # results tables given to 'icil report'
    ("results-empty", results(b""), "the file is empty"),
    ("results-binary", results(b"\x89PNG\r\n\x1a\n\x00\xff\xfe"), "not UTF-8 text"),
    ("results-nul", results(b"a,b\n\x00\x00\n"), "binary content"),
    ("results-header-only", results(table()), "the table holds no rows"),
    ("results-foreign", results("a,b\n1,2\n"), "column(s) experiment"),
    ("results-suite-escape", results(table(OK_ROW.replace("cartpole", "../../../../x"))), "not a safe name"),
    ("results-experiment-abs", results(table(OK_ROW.replace("figure3", "/tmp/x", 1))), "not a safe name"),
    ("results-middle-status", results(table(OK_ROW.replace(",ok,", ",maybe,"), OK_ROW)), "line 2: status"),
    (
        "results-middle-fields",
        results(table(OK_ROW + ",extra", OK_ROW)),
        f"line 2: {len(ALL_COLUMNS) + 1} fields",
    ),
    ("results-middle-n-traj", results(table(OK_ROW.replace(",bc,1,", ",bc,one,"), OK_ROW)), "n_traj 'one'"),
    ("report-not-dir", args("report", "{tmp}/nothing"), "not a directory"),
    ("report-no-tables", args("report", "{tmp}"), "no results.csv found"),
]


@pytest.mark.parametrize(("make", "expected"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_with_exit_code_2(make, expected, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = make(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    code, stderr = run_cli(argv, capsys)
    assert code == 2, stderr
    assert expected in stderr
    assert stderr.strip().count("\n") == 0 and "Traceback" not in stderr
    assert sorted(tmp_path.rglob("*")) == before  # refused before any work: nothing written


def test_the_table_has_every_category():
    assert len(CASES) >= 40
    assert len({c[0] for c in CASES}) == len(CASES)


# --------------------------------------------------------------------------- writes outside --out


def listing(root: Path, out: Path) -> list[Path]:
    """Everything under ``root`` but the output directory."""
    return sorted(p for p in root.rglob("*") if not p.is_relative_to(out))


@pytest.fixture
def sandbox(tmp_path, monkeypatch):
    """A working directory deep inside tmp_path, and an output directory beside it."""
    work = tmp_path / "a" / "b" / "work"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    return tmp_path, work / "out"


def test_collect_train_evaluate_write_only_inside_out(sandbox, capsys):
    root, out = sandbox
    before = listing(root.parent, out)
    data, policy = out / "data", out / "policy"
    assert run_cli([*COLLECT, "--out", str(data)], capsys)[0] == 0
    train = ["train", "--method", "bc", "--data", str(data), "--steps", "50", "--out", str(policy)]
    assert run_cli(train, capsys)[0] == 0
    evaluation = out / "eval" / "evaluation.csv"
    done = run_cli(["evaluate", "--policy", str(policy), "--episodes", "2", "--out", str(evaluation)], capsys)
    assert done[0] == 0, done[1]
    assert evaluation.is_file() and (policy / "policy.json").is_file()
    assert listing(root.parent, out) == before
    assert not [p for p in out.rglob(".*") if p.is_dir()]  # no staging directory left behind


@pytest.mark.parametrize(
    "argv",
    [
        ["reproduce", "figure3", "--suite", "../../escaped", "--steps", "30", "--episodes", "2"],
        ["reproduce", "figure3", "--suite", "/tmp/icil-escaped", "--steps", "30", "--episodes", "2"],
        [*COLLECT, "--out", "{dangling}"],
        ["train", "--method", "bc", "--data", "{data}", "--steps", "50", "--out", "{dangling}"],
        ["demo", "--n-traj", "1", "--seeds", "1", "--episodes", "2", "--steps", "50", "--out", "{dangling}"],
    ],
    ids=["reproduce-suite-up", "reproduce-suite-absolute", "collect", "train", "demo"],
)
def test_a_command_refused_writes_nothing_anywhere(argv, sandbox, capsys):
    root, out = sandbox
    out.mkdir()
    dangling = out.parent / "dangling"
    dangling.symlink_to(root / "missing-target")
    argv = [a.replace("{dangling}", str(dangling)).replace("{data}", str(out / "nodata")) for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(out)]
    before = sorted(root.parent.rglob("*"))
    code, stderr = run_cli(argv, capsys)
    assert code == 2 and stderr.count("\n") == 1
    assert sorted(root.parent.rglob("*")) == before
    assert not Path("/tmp/icil-escaped").exists()


def test_a_grid_file_experiment_path_is_refused(sandbox, capsys):
    root, out = sandbox
    target = root / "escaped"
    grid = root / "grid.toml"
    grid.write_text(GRID.replace('experiment = "figure3"', f'experiment = "{target}"'))
    code, stderr = run_cli(["reproduce", "figure3", "--grid-file", str(grid), "--out", str(out)], capsys)
    assert code == 2 and "is not a safe name" in stderr
    assert not target.exists() and not out.exists()


def test_report_never_writes_outside_its_directory(sandbox, capsys):
    root, out = sandbox
    outside = root / "outside"
    outside.mkdir()
    # a crafted table: its suite names a file above DIR
    crafted = out / "figure3" / "cartpole" / "results.csv"
    crafted.parent.mkdir(parents=True)
    write_schema(crafted.parent)
    crafted.write_text(table(OK_ROW.replace(",cartpole,", ",../../../../outside/x,")))
    before = listing(root.parent, out)
    code, stderr = run_cli(["report", str(out)], capsys)
    assert code == 2 and "suite '../../../../outside/x' is not a safe name" in stderr
    assert listing(root.parent, out) == before
    # a figure file that is a link to a file outside DIR is neither followed nor replaced
    crafted.write_text(table(OK_ROW))
    victim = outside / "victim.png"
    victim.write_text("precious")
    (crafted.parent / "figure3_cartpole.png").symlink_to(victim)
    before = listing(root.parent, out)
    code, stderr = run_cli(["report", str(out)], capsys)
    assert code == 2 and "would be written outside" in stderr
    assert victim.read_text() == "precious" and listing(root.parent, out) == before


def test_report_escapes_pipes_in_errors(tmp_path, capsys):
    failed = OK_ROW.replace(",ok,", ',failed,"ValueError: a | b\\n"')
    path = tmp_path / "figure3" / "cartpole" / "results.csv"
    path.parent.mkdir(parents=True)
    write_schema(path.parent)
    path.write_text(table(OK_ROW, failed.replace(",0,test,", ",-1,,")))
    assert run_cli(["report", str(tmp_path)], capsys)[0] == 0
    report = (path.parent / "report.md").read_text()
    (line,) = [line for line in report.splitlines() if "ValueError" in line]
    assert "a \\| b" in line and line.count(" | ") == 5  # six cells, the error's pipe escaped
