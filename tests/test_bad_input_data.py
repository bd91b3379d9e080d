"""Bad datasets, policies and clinical tables: each gives one IcilError line naming the file and field.

``CASES`` is the table: an id, a function that writes one bad input into a directory holding a valid
dataset (``ds/``), a valid policy (``policy/``) and a valid clinical table (``stays.csv``) and returns
the load to run, and the substrings the one-line message must contain. Every case also checks that
loading changed no file on disk. Property-based tests (hypothesis) corrupt valid files at random.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
from flax import serialization
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from icil.data.store import load_dataset, save_dataset
from icil.data.tabular.from_table import transitions_from_table
from icil.data.transitions import Transitions
from icil.engine.training import fit
from icil.errors import IcilError
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.policy.trained import Policy, from_fit
from icil.suites.control import get_suite
from in_process import run_icil, run_icil_process

TABLE_OPTIONS = {"covariates": ["x1", "x2"], "current_covariates": ["s"], "history": 2, "test_site": "C"}


def stays_table() -> pd.DataFrame:
    """Three sites, two stays each (3 and 2 hours); x1, x2 per hour and one current-only column s."""
    rows = [
        {"site": site, "stay_id": stay, "hour": hour, "action": (stay + hour) % 2}
        | {"x1": float(hour), "x2": stay + 0.5, "s": float(hour % 2)}
        for site in ("A", "B", "C")
        for stay, length in ((10, 3), (11, 2))
        for hour in range(length)
    ]
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def trained_policy(tmp_path_factory, cartpole_data) -> Path:
    """A BC policy of two runs trained briefly on real CartPole demonstrations, saved once."""
    method = build_method("bc", DataSpec.of(cartpole_data), {"steps": 20})
    result = fit(method, [cartpole_data], [0, 1], chunk_steps=20)
    info = {"suite": get_suite("cartpole").to_json()}
    return from_fit(method, result.state, (0, 1), info).save(tmp_path_factory.mktemp("p") / "policy")


@pytest.fixture
def inputs(tmp_path, cartpole_data, trained_policy) -> Path:
    save_dataset(tmp_path / "ds", cartpole_data, {"suite": get_suite("cartpole").to_json()})
    shutil.copytree(trained_policy, tmp_path / "policy")
    stays_table().to_csv(tmp_path / "stays.csv", index=False)
    return tmp_path


# --------------------------------------------------------------------------- writers


def load_ds(root: Path) -> Callable[[], object]:
    return lambda: load_dataset(root / "ds")


def manifest(root: Path, **changes) -> Callable[[], object]:
    values = json.loads((root / "ds/manifest.json").read_text())
    values.update(changes)
    (root / "ds/manifest.json").write_text(json.dumps(values))
    return load_ds(root)


def manifest_text(root: Path, content: bytes) -> Callable[[], object]:
    (root / "ds/manifest.json").write_bytes(content)
    return load_ds(root)


def npz_bytes(root: Path, content: bytes | Callable[[bytes], bytes]) -> Callable[[], object]:
    file = root / "ds/train0.npz"
    file.write_bytes(content(file.read_bytes()) if callable(content) else content)
    return load_ds(root)


def npz_arrays(root: Path, env: str = "train0", **changes) -> Callable[[], object]:
    file = root / f"ds/{env}.npz"
    with np.load(file) as archive:
        arrays = {k: archive[k] for k in archive.files}
    for name, change in changes.items():
        if change is None:
            del arrays[name]
        else:
            arrays[name] = change(arrays[name]) if callable(change) else change
    np.savez_compressed(file, **arrays)
    return load_ds(root)


def set_row(value, row: int = 1):
    def change(array: np.ndarray) -> np.ndarray:
        array = array.astype(np.asarray(value).dtype if np.asarray(value).dtype.kind in "iu" else array.dtype)
        array[row] = value
        return array

    return change


def load_policy(root: Path) -> Callable[[], object]:
    return lambda: Policy.load(root / "policy")


def policy_json(root: Path, edit: Callable[[dict], None]) -> Callable[[], object]:
    values = json.loads((root / "policy/policy.json").read_text())
    edit(values)
    (root / "policy/policy.json").write_text(json.dumps(values))
    return load_policy(root)


def policy_file(root: Path, name: str, content: bytes | Callable[[bytes], bytes]) -> Callable[[], object]:
    file = root / "policy" / name
    file.write_bytes(content(file.read_bytes()) if callable(content) else content)
    return load_policy(root)


def policy_params(root: Path, edit: Callable[[dict], None]) -> Callable[[], object]:
    file = root / "policy/params.msgpack"
    state = serialization.msgpack_restore(file.read_bytes())
    edit(state)
    file.write_bytes(serialization.msgpack_serialize(state))
    return load_policy(root)


def first_kernel(state: dict) -> dict:
    """The innermost dict holding a 'kernel' in a parameter state dict."""
    while "kernel" not in state:
        state = next(v for v in state.values() if isinstance(v, dict))
    return state


def set_kernel(value) -> Callable[[dict], None]:
    def edit(state: dict) -> None:
        layer = first_kernel(state)
        layer["kernel"] = value(layer["kernel"]) if callable(value) else value

    return edit


def nan_at(array: np.ndarray) -> np.ndarray:
    array = array.copy()
    array[1].flat[0] = np.nan
    return array


def table(root: Path, edit: Callable[[pd.DataFrame], pd.DataFrame | None] | None = None, **options):
    frame = stays_table()
    if edit is not None:
        frame = edit(frame) if edit(frame) is not None else frame
    frame.to_csv(root / "stays.csv", index=False)
    return lambda: transitions_from_table(root / "stays.csv", **{**TABLE_OPTIONS, **options})


def table_bytes(root: Path, content: bytes, name: str = "stays.csv") -> Callable[[], object]:
    (root / name).write_bytes(content)
    return lambda: transitions_from_table(root / name, **TABLE_OPTIONS)


def cell(row: int, column: str, value) -> Callable[[pd.DataFrame], pd.DataFrame]:
    def edit(frame: pd.DataFrame) -> pd.DataFrame:
        frame = frame.astype({column: object})
        frame.loc[row, column] = value
        return frame

    return edit


def drop(*columns: str) -> Callable[[pd.DataFrame], pd.DataFrame]:
    return lambda frame: frame.drop(columns=list(columns))


CASES: list[tuple[str, Callable[[Path], Callable[[], object]], tuple[str, ...]]] = [
    # datasets: archives
    ("npz-empty", lambda r: npz_bytes(r, b""), ("train0.npz", "empty, 0 bytes")),
    ("npz-truncated", lambda r: npz_bytes(r, lambda b: b[: len(b) // 2]), ("train0.npz", "not a readable")),
    ("npz-text", lambda r: npz_bytes(r, b"obs,actions\n1,2\n"), ("train0.npz", "not a zip archive")),
    ("npz-npy", lambda r: npz_bytes(r, b"\x93NUMPY\x01\x00v\x00"), ("train0.npz", "single .npy")),
    (
        "npz-flipped-byte",
        lambda r: npz_bytes(r, lambda b: b[:200] + bytes([b[200] ^ 0xFF]) + b[201:]),
        ("train0.npz", "not a readable"),
    ),
    (
        "npz-pickled",
        lambda r: npz_arrays(r, obs=np.array([{"x": 1}], dtype=object)),
        ("train0.npz", "field 'obs'", "Python objects"),
    ),
    (
        "npz-missing-field",
        lambda r: npz_arrays(r, actions=None),
        ("train0.npz", "field 'actions' is missing"),
    ),
    # datasets: arrays
    (
        "actions-2**32",
        lambda r: npz_arrays(r, actions=set_row(2**32)),
        ("train0.npz", "field 'actions' outside"),
    ),
    (
        "actions-negative",
        lambda r: npz_arrays(r, actions=set_row(-1)),
        ("train0.npz", "field 'actions' outside"),
    ),
    ("actions-too-big", lambda r: npz_arrays(r, actions=set_row(2)), ("train0.npz", "[0, 2) in rows 1")),
    (
        "actions-float",
        lambda r: npz_arrays(r, actions=lambda a: a + 0.5),
        ("train0.npz", "'actions' must hold int"),
    ),
    (
        "obs-nan",
        lambda r: npz_arrays(r, obs=set_row(np.nan)),
        ("train0.npz", "'obs' has non-finite", "rows 1"),
    ),
    (
        "next-obs-inf",
        lambda r: npz_arrays(r, next_obs=set_row(np.inf)),
        ("train0.npz", "'next_obs' has non-fin"),
    ),
    (
        "obs-1e39",
        lambda r: npz_arrays(r, obs=lambda o: o.astype(np.float64) * 1e39),
        ("train0.npz", "float32"),
    ),
    (
        "obs-strings",
        lambda r: npz_arrays(r, obs=lambda o: o.astype(str)),
        ("train0.npz", "'obs' must hold floats"),
    ),
    ("obs-3d", lambda r: npz_arrays(r, obs=lambda o: o[:, :, None]), ("train0.npz", "field 'obs' has shape")),
    ("lengths", lambda r: npz_arrays(r, actions=lambda a: a[:-1]), ("train0.npz", "field 'actions' has")),
    (
        "terminated-int",
        lambda r: npz_arrays(r, terminated=lambda t: t.astype(int)),
        ("'terminated' must be bool",),
    ),
    ("env-ids-range", lambda r: npz_arrays(r, env_ids=set_row(5)), ("train0.npz", "field 'env_ids' outside")),
    ("env-ids-other", lambda r: npz_arrays(r, env_ids=set_row(1)), ("train0.npz", "'env_ids' must all be 0")),
    (
        "timesteps-2**40",
        lambda r: npz_arrays(r, timesteps=set_row(2**40)),
        ("train0.npz", "'timesteps' outside"),
    ),
    (
        "empty-env",
        lambda r: npz_arrays(
            r,
            "train1",
            **{k: (lambda a: a[:0]) for k in ("obs", "next_obs", "actions")}
            | {k: (lambda a: a[:0]) for k in ("terminated", "env_ids", "episode_ids", "timesteps")}
            | {k: (lambda a: a[:0]) for k in ("rewards", "truncated")},
        ),
        ("train1.npz", "environment 'train1' has no rows"),
    ),
    # datasets: manifest
    ("manifest-number", lambda r: manifest_text(r, b"42"), ("manifest.json", "JSON object", "int")),
    ("manifest-list", lambda r: manifest_text(r, b"[1, 2]"), ("manifest.json", "JSON object", "list")),
    (
        "manifest-latin1",
        lambda r: manifest_text(r, '{"n": "é"}'.encode("latin-1")),
        ("manifest.json", "UTF-8"),
    ),
    (
        "manifest-not-json",
        lambda r: manifest_text(r, b"{schema_version: 1"),
        ("manifest.json", "not valid JSON"),
    ),
    ("manifest-deep", lambda r: manifest_text(r, b"[" * 100_000), ("manifest.json", "not valid JSON")),
    (
        "n-actions-2.7",
        lambda r: manifest(r, n_actions=2.7),
        ("manifest.json", "'n_actions' must be an integer"),
    ),
    ("n-actions-string", lambda r: manifest(r, n_actions="2"), ("manifest.json", "field 'n_actions'")),
    ("n-actions-true", lambda r: manifest(r, n_actions=True), ("manifest.json", "field 'n_actions'")),
    ("n-actions-zero", lambda r: manifest(r, n_actions=0), ("manifest.json", "field 'n_actions'")),
    ("obs-dim-null", lambda r: manifest(r, obs_dim=None), ("manifest.json", "field 'obs_dim'")),
    ("obs-dim-wrong", lambda r: manifest(r, obs_dim=3), ("train0.npz", "manifest says obs_dim 3")),
    ("env-names-string", lambda r: manifest(r, env_names="train0"), ("manifest.json", "field 'env_names'")),
    (
        "env-names-repeat",
        lambda r: manifest(r, env_names=["train0", "train0"]),
        ("manifest.json", "'env_names'"),
    ),
    ("files-escape", lambda r: manifest(r, files={"train0": "../x.npz"}), ("manifest.json", "field 'files'")),
    ("files-list", lambda r: manifest(r, files=["train0.npz"]), ("manifest.json", "field 'files'")),
    ("counts-wrong", lambda r: manifest(r, counts={"train0": 1, "train1": 1}), ("manifest.json", "'counts'")),
    ("schema-true", lambda r: manifest(r, schema_version=True), ("manifest.json", "'schema_version'")),
    ("schema-2", lambda r: manifest(r, schema_version=2), ("manifest.json", "'schema_version' is 2")),
    # policies
    ("policy-missing-seeds", lambda r: policy_json(r, lambda c: c.pop("seeds")), ("policy.json", "'seeds'")),
    (
        "policy-seed-text",
        lambda r: policy_json(r, lambda c: c.update(seeds=["a"])),
        ("policy.json", "seeds[0]"),
    ),
    (
        "policy-seeds-empty",
        lambda r: policy_json(r, lambda c: c.update(seeds=[])),
        ("policy.json", "'seeds'"),
    ),
    (
        "policy-obs-dim-text",
        lambda r: policy_json(r, lambda c: c["spec"].update(obs_dim="eight")),
        ("policy.json", "'spec.obs_dim'"),
    ),
    (
        "policy-n-actions-float",
        lambda r: policy_json(r, lambda c: c["spec"].update(n_actions=2.5)),
        ("policy.json", "'spec.n_actions'"),
    ),
    (
        "policy-obs-dim-other",
        lambda r: policy_json(r, lambda c: c["spec"].update(obs_dim=9)),
        ("params.msgpack", "config implies"),
    ),
    (
        "policy-spec-list",
        lambda r: policy_json(r, lambda c: c.update(spec=[8, 2])),
        ("policy.json", "'spec'"),
    ),
    (
        "policy-schema",
        lambda r: policy_json(r, lambda c: c.update(schema_version=0)),
        ("policy.json", "schema"),
    ),
    ("policy-method", lambda r: policy_json(r, lambda c: c.update(method="gail")), ("policy.json", "'gail'")),
    (
        "policy-method-int",
        lambda r: policy_json(r, lambda c: c.update(method=3)),
        ("policy.json", "'method'"),
    ),
    (
        "policy-config-field",
        lambda r: policy_json(r, lambda c: c["config"].update(steps="many")),
        ("policy.json", "config field 'steps'"),
    ),
    (
        "policy-hidden-sizes",
        lambda r: policy_json(r, lambda c: c["config"].update(hidden_sizes=[16])),
        ("params.msgpack", "parameter names differ"),
    ),
    ("policy-info", lambda r: policy_json(r, lambda c: c.update(info=[1])), ("policy.json", "'info'")),
    ("policy-info-suite", lambda r: policy_json(r, lambda c: c["info"].update(suite=7)), ("'info.suite'",)),
    ("policy-json-number", lambda r: policy_file(r, "policy.json", b"7"), ("policy.json", "JSON object")),
    ("policy-json-binary", lambda r: policy_file(r, "policy.json", b"\xff\xfe{"), ("policy.json", "UTF-8")),
    ("params-empty", lambda r: policy_file(r, "params.msgpack", b""), ("params.msgpack", "do not match")),
    ("params-truncated", lambda r: policy_file(r, "params.msgpack", lambda b: b[:-7]), ("params.msgpack",)),
    ("params-garbage", lambda r: policy_file(r, "params.msgpack", os.urandom(64)), ("params.msgpack",)),
    (
        "params-nan",
        lambda r: policy_params(r, set_kernel(nan_at)),
        ("params.msgpack", "kernel", "non-finite"),
    ),
    (
        "params-shape",
        lambda r: policy_params(r, set_kernel(lambda k: k[:, :-1])),
        ("params.msgpack", "kernel", "config implies"),
    ),
    (
        "params-dtype",
        lambda r: policy_params(r, set_kernel(lambda k: k.astype(np.float64))),
        ("params.msgpack", "float64", "float32"),
    ),
    ("params-scalar", lambda r: policy_params(r, set_kernel(3)), ("params.msgpack", "kernel", "int")),
    (
        "params-renamed",
        lambda r: policy_params(r, lambda s: s.update(extra={"w": np.zeros(2)})),
        ("msgpack",),
    ),
    # clinical tables
    ("table-empty-file", lambda r: table_bytes(r, b""), ("stays.csv", "empty")),
    ("table-binary", lambda r: table_bytes(r, bytes(range(256)) * 4), ("stays.csv", "binary")),
    ("table-header-only", lambda r: table_bytes(r, b"site,stay_id,hour,action,x1,x2,s\n"), ("no data rows",)),
    (
        "table-parquet-garbage",
        lambda r: table_bytes(r, b"PAR1 nope", "t.parquet"),
        ("t.parquet", "cannot read"),
    ),
    ("table-missing-column", lambda r: table(r, drop("x2")), ("stays.csv", "missing column(s) ['x2']")),
    ("table-non-numeric", lambda r: table(r, cell(4, "x2", "high")), ("column 'x2'", "'high'", "rows 5")),
    (
        "table-duplicate-hour",
        lambda r: table(r, cell(2, "hour", 1)),
        ("column 'hour'", "duplicate", "rows 2, 3"),
    ),
    ("table-covariate-1e39", lambda r: table(r, cell(1, "x1", 1e39)), ("column 'x1'", "float32", "rows 2")),
    ("table-inf-hour", lambda r: table(r, cell(2, "hour", "inf")), ("column 'hour'", "infinite", "rows 3")),
    (
        "table-action-float",
        lambda r: table(r, cell(2, "action", 0.5)),
        ("column 'action'", "integers", "rows 3"),
    ),
    (
        "table-action-text",
        lambda r: table(r, cell(8, "action", "vaso")),
        ("column 'action'", "'vaso'", "rows 9"),
    ),
    (
        "table-action-huge",
        lambda r: table(r, cell(0, "action", 2**40)),
        ("column 'action'", "outside", "rows 1"),
    ),
    ("table-n-actions-2.7", lambda r: table(r, n_actions=2.7), ("n_actions must be a positive integer",)),
    ("table-history-float", lambda r: table(r, history=2.0), ("history must be a positive integer",)),
    ("table-history-long", lambda r: table(r, history=20), ("history 20", "longest stay", "3 rows")),
    ("table-site-dot", lambda r: table(r, cell(0, "site", "..")), ("column 'site'", "rows 1")),
    ("table-site-newline", lambda r: table(r, cell(0, "site", "A\nB")), ("column 'site'",)),
    ("table-site-no-rows", lambda r: table(r, test_site="Z"), ("column 'site'", "test site 'Z' is not in")),
    (
        "table-one-train-site",
        lambda r: table(r, lambda f: f[f.site != "B"]),
        ("at least two training sites",),
    ),
    ("table-missing-stay", lambda r: table(r, cell(3, "stay_id", None)), ("column 'stay_id'", "rows 4")),
]


def snapshot(root: Path) -> dict[str, tuple[bytes, int]]:
    return {str(p): (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(root.rglob("*")) if p.is_file()}


def test_enough_cases() -> None:
    assert len(CASES) >= 40 and len({case[0] for case in CASES}) == len(CASES)


@pytest.mark.parametrize("write, expected", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_gives_one_line(inputs: Path, write, expected) -> None:
    load = write(inputs)
    before = snapshot(inputs)
    with pytest.raises(IcilError) as caught:
        load()
    message = str(caught.value)
    assert "\n" not in message and "Traceback" not in message, message
    for part in expected:
        assert part in message, message
    assert snapshot(inputs) == before, "loading changed a file on disk"


def test_valid_inputs_load(inputs: Path, cartpole_data) -> None:
    """The writers start from valid inputs: untouched, each one loads."""
    assert len(load_dataset(inputs / "ds").transitions) == len(cartpole_data)
    assert Policy.load(inputs / "policy").n_runs == 2
    train, test, _ = transitions_from_table(inputs / "stays.csv", **TABLE_OPTIONS)
    assert len(train) == 10 and len(test) == 5


# --------------------------------------------------------------------------- save, compatibility, engine


def test_non_finite_parameters_are_not_saved(tmp_path, trained_policy) -> None:
    policy = Policy.load(trained_policy)
    params = jax.tree.map(lambda x: np.asarray(x).copy(), policy.params)
    first_kernel(params)["kernel"][1, 0, 0] = np.inf
    with pytest.raises(
        IcilError, match=r"new: nothing saved: parameter '.*kernel' has non-finite .* 1 \(seed 1\)"
    ):
        Policy(policy.method, params, policy.seeds, policy.info).save(tmp_path / "new")
    assert not (tmp_path / "new").exists()


def test_policy_refuses_other_data_and_suites(tmp_path, trained_policy, cartpole_data) -> None:
    policy = Policy.load(trained_policy)
    policy.check_suite(get_suite("cartpole"))  # its own suite
    four_actions = {**cartpole_data.arrays(), "actions": np.arange(len(cartpole_data)) % 4}
    data = Transitions(**four_actions, env_names=cartpole_data.env_names, n_actions=4)
    dataset = load_dataset(save_dataset(tmp_path / "d4", data, {}))
    with pytest.raises(IcilError, match=r"d4 has 4 actions; the policy .*policy was trained on 2"):
        policy.check_dataset(dataset)
    other = get_suite("cartpole", stride=5)  # same observation size, another suite
    assert other.obs_dim == policy.method.spec.obs_dim
    with pytest.raises(IcilError, match=r"suite cartpole is suite cartpole \(stride=5\); .* \(stride=1\)"):
        policy.check_suite(other)
    table_data = load_dataset(save_dataset(tmp_path / "t", cartpole_data, {"table": {"history": 1}}))
    with pytest.raises(IcilError, match=r"is a table of your own; .* trained on suite cartpole"):
        policy.check_dataset(table_data)


def test_missing_environment_is_refused_by_loader_and_engine(tmp_path, cartpole_data) -> None:
    only_first = cartpole_data.for_env(0)  # env_names still lists train1
    path = save_dataset(tmp_path / "ds", only_first, {})
    with pytest.raises(IcilError, match=r"train1.npz: environment 'train1' has no rows"):
        load_dataset(path)
    loaded = load_dataset(path, allow_empty_envs=True).transitions
    with pytest.raises(IcilError, match="have no rows"):
        loaded.require_every_env()
    method = build_method("bc-irm", DataSpec.of(loaded), {"steps": 2})
    with pytest.raises(IcilError, match=r"environment\(s\) train1 have no transitions"):
        fit(method, [loaded], [0])


def test_history_longer_than_a_stay_is_zero_padded() -> None:
    train, _, _ = transitions_from_table(stays_table(), **{**TABLE_OPTIONS, "history": 3})
    stay = train.for_env(0).select(train.for_env(0).episode_ids == 11)  # a 2-hour stay, 3 hours of history
    np.testing.assert_array_equal(stay.obs[:, :2], np.zeros((2, 2)))


# --------------------------------------------------------------------------- through the command line


# one case in its own process (the exit code a shell sees), the others in this one
@pytest.mark.parametrize(
    "write, args, expected, own_process",
    [
        (
            lambda r: npz_bytes(r, b""),
            ("train", "--method", "bc", "--data", "{ds}", "--out", "{out}"),
            "empty",
            True,
        ),
        (
            lambda r: manifest(r, n_actions=2.7),
            ("train", "--method", "bc", "--data", "{ds}", "--out", "{out}"),
            "n_actions",
            False,
        ),
        (
            lambda r: policy_json(r, lambda c: c["spec"].update(obs_dim="x")),
            ("evaluate", "--policy", "{policy}", "--data", "{ds}"),
            "spec.obs_dim",
            False,
        ),
        (
            lambda r: table_bytes(r, bytes(range(256))),
            ("collect", "--from-table", "{table}", "--out", "{out}"),
            "binary",
            False,
        ),
    ],
    ids=["empty-npz", "n-actions-2.7", "policy-obs-dim", "binary-table"],
)
def test_cli_exit_code_and_one_line(inputs: Path, write, args, expected, own_process, capsys) -> None:
    write(inputs)
    before = snapshot(inputs)
    paths = {
        "ds": inputs / "ds",
        "out": inputs / "out",
        "policy": inputs / "policy",
        "table": inputs / "stays.csv",
    }
    argv = [arg.format(**paths) for arg in args]
    done = run_icil_process(*argv) if own_process else run_icil(capsys, *argv)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and expected in lines[0], done.stderr
    assert snapshot(inputs) == before and not (inputs / "out").exists()


# --------------------------------------------------------------------------- property-based


# derandomize: CI draws the same examples every run (a seed found by chance is added with @example)
FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


@FUZZ
@given(data=st.data())
def test_corrupted_npz_gives_icil_error_or_the_same_arrays(inputs: Path, data) -> None:
    original = (inputs / "ds/train0.npz").read_bytes()
    expected = load_dataset(inputs / "ds").transitions
    edits = data.draw(st.lists(st.tuples(st.integers(0, len(original) - 1), st.integers(1, 255)), max_size=4))
    cut = data.draw(st.integers(0, len(original)))
    corrupted = bytearray(original[:cut] if data.draw(st.booleans()) else original)
    for position, mask in edits:
        if position < len(corrupted):
            corrupted[position] ^= mask
    with tempfile.TemporaryDirectory() as scratch:
        shutil.copytree(inputs / "ds", Path(scratch) / "ds")
        (Path(scratch) / "ds/train0.npz").write_bytes(bytes(corrupted))
        try:
            loaded = load_dataset(Path(scratch) / "ds").transitions
        except IcilError as error:
            assert "\n" not in str(error)
            return
    for name, value in expected.arrays().items():  # an edit the archive does not check changed nothing
        np.testing.assert_array_equal(getattr(loaded, name), value)


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=6,
)


@FUZZ
@given(
    key=st.sampled_from(["n_actions", "obs_dim", "env_names", "files", "counts", "schema_version"]),
    value=JSON,
)
def test_any_manifest_value_gives_icil_error_or_loads(inputs: Path, key: str, value) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        shutil.copytree(inputs / "ds", Path(scratch) / "ds")
        try:
            manifest(Path(scratch), **{key: value})()
        except IcilError as error:
            assert "\n" not in str(error)


@FUZZ
@given(
    key=st.sampled_from(["seeds", "spec", "config", "method", "info", "schema_version"]),
    value=JSON,
    params=st.one_of(st.none(), st.binary(max_size=64)),
)
def test_any_policy_value_gives_icil_error_or_loads(inputs: Path, key: str, value, params) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        shutil.copytree(inputs / "policy", Path(scratch) / "policy")
        if params is not None:
            (Path(scratch) / "policy/params.msgpack").write_bytes(params)
        try:
            policy_json(Path(scratch), lambda c: c.update({key: value}))()
        except IcilError as error:
            assert "\n" not in str(error)


@FUZZ
@given(
    row=st.integers(0, 14),
    column=st.sampled_from(["site", "stay_id", "hour", "action", "x1", "s"]),
    value=st.none() | st.integers() | st.floats() | st.text(max_size=4),
)
@example(row=0, column="stay_id", value=2**63)  # found by hypothesis: a stay id past int64
def test_any_table_cell_gives_icil_error_or_loads(inputs: Path, row: int, column: str, value) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        try:
            table(Path(scratch), cell(row, column, value))()
        except IcilError as error:
            assert "\n" not in str(error)
