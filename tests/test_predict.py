"""Policies leaving icil: Policy.predict, predictions of datasets and clinical tables, JAX export."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from icil.cli import app
from icil.data.store import save_dataset
from icil.data.tabular.from_table import transitions_from_table
from icil.engine.training import fit
from icil.errors import IcilError
from icil.methods import build_method
from icil.methods.icil import init_dense_params
from icil.methods.method import DataSpec
from icil.policy.predict import export_policy, load_exported, predict_dataset, predict_table, sidecar_path
from icil.policy.trained import Policy, from_fit
from icil.suites.clinical import get_clinical_suite
from icil.suites.control import get_suite


def softmax(logits: np.ndarray) -> np.ndarray:
    shifted = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return shifted / shifted.sum(axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def policy(cartpole_data) -> Policy:
    """BC, two runs, 200 updates on real CartPole demonstrations."""
    method = build_method("bc", DataSpec.of(cartpole_data), {"steps": 200})
    result = fit(method, [cartpole_data], [0, 1], chunk_steps=200)
    return from_fit(method, result.state, (0, 1), {"suite": get_suite("cartpole").to_json()})


@pytest.fixture(scope="module")
def saved(tmp_path_factory, policy, cartpole_data) -> Path:
    """The policy and its dataset on disk, as 'icil train' and 'icil collect' leave them."""
    root = tmp_path_factory.mktemp("predict")
    policy.save(root / "policy")
    save_dataset(root / "data", cartpole_data, {"suite": get_suite("cartpole").to_json()})
    return root


@pytest.fixture(scope="module")
def icu():
    """A small ICU-Sepsis cohort as a long table and a BC policy trained on its training sites."""
    suite = get_clinical_suite(n_patients=20)
    table = suite.to_table(suite.cohorts(0))
    train, test, summary = transitions_from_table(table, **suite.table_options())
    method = build_method("bc", DataSpec.of(train), {"steps": 50})
    result = fit(method, [train], [0, 1], chunk_steps=50)
    policy = from_fit(method, result.state, (0, 1), {"table": summary.to_json()})
    return table, test, policy


def run_cli(*args: str) -> object:
    return CliRunner().invoke(app, list(args))


# --------------------------------------------------------------------------- Policy.predict


def test_predict_one_observation_and_a_batch(policy, cartpole_data):
    obs = cartpole_data.obs[:50]
    one = policy.predict(obs[0])
    assert one.shape == (2,) and np.isclose(one.sum(), 1)
    for run in (0, 1):
        batch = policy.predict(obs, run=run)
        assert batch.shape == (50, 2)
        np.testing.assert_allclose(batch, softmax(policy.logits(obs)[run].astype(np.float64)), atol=1e-6)
        np.testing.assert_array_equal(batch.argmax(axis=1), policy.act(obs)[run])
    np.testing.assert_allclose(policy.predict(obs)[0], one, atol=1e-7)
    assert not np.allclose(policy.predict(obs, run=1), policy.predict(obs, run=0))  # seeds differ
    assert policy.predict(obs[:0]).shape == (0, 2)


@pytest.mark.parametrize(
    ("obs", "message"),
    [
        (np.zeros(5), "have 5 features; the policy <memory> expects 8"),
        (np.zeros((3, 9)), "have 9 features; the policy <memory> expects 8"),
        (np.zeros((2, 3, 8)), "give one observation (8,) or a batch (n, 8)"),
        (np.array([[0.0] * 8, [np.nan] * 8]), "non-finite values (NaN, inf, or beyond the float32 range) in row(s) 1"),
        (np.full(8, np.inf), "non-finite values"),
        (np.full(8, 1e300), "beyond the float32 range"),
        (np.array(["a"] * 8), "observations must be numbers"),
    ],
)  # fmt: skip
def test_predict_refuses_bad_observations(policy, obs, message):
    with pytest.raises(IcilError, match=r"^observations") as error:
        policy.predict(obs)
    assert message in str(error.value)


@pytest.mark.parametrize("run", [2, -1, True, 0.5])
def test_predict_refuses_a_run_out_of_range(policy, cartpole_data, run):
    with pytest.raises(
        IcilError, match=r"run .* is out of range: the policy <memory> has 2 run\(s\), numbered 0 to 1"
    ):
        policy.predict(cartpole_data.obs[:3], run=run)
    with pytest.raises(IcilError, match="out of range"):
        policy.run(run)


def test_act_on_one_observation_points_to_predict(policy, cartpole_data):
    with pytest.raises(IcilError, match=r"act takes a batch .* use predict\(obs, run=...\)"):
        policy.act(cartpole_data.obs[0])


# --------------------------------------------------------------------------- datasets


def test_predict_dataset_rows(policy, cartpole_data):
    frame = predict_dataset(policy, cartpole_data)
    n = len(cartpole_data)
    assert len(frame) == 2 * n and list(frame["run"]) == [0] * n + [1] * n
    expected = ["run", "seed", "env", "episode", "timestep", "logged_action", "p_action_0", "p_action_1"]
    assert list(frame.columns) == [*expected, "predicted_action"]
    run1 = frame[frame["run"] == 1]
    np.testing.assert_allclose(run1[["p_action_0", "p_action_1"]], policy.predict(cartpole_data.obs, run=1))
    np.testing.assert_array_equal(run1["logged_action"], cartpole_data.actions)
    assert set(run1["env"]) == {"train0", "train1"} and (run1["seed"] == 1).all()
    assert set(predict_dataset(policy, cartpole_data, runs=1)["run"]) == {1}


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_cli_predict_dataset(saved, cartpole_data, tmp_path, suffix):
    out = tmp_path / f"predictions{suffix}"
    done = run_cli("predict", "--policy", str(saved / "policy"), "--data", str(saved / "data"), "--out", str(out), "--run", "1")  # fmt: skip
    assert done.exit_code == 0, done.output
    frame = pd.read_csv(out) if suffix == ".csv" else pd.read_parquet(out)
    assert len(frame) == len(cartpole_data) and set(frame["run"]) == {1}
    policy = Policy.load(saved / "policy")
    np.testing.assert_allclose(
        frame[["p_action_0", "p_action_1"]], policy.predict(cartpole_data.obs, run=1), atol=1e-6
    )
    np.testing.assert_array_equal(frame["timestep"], cartpole_data.timesteps)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--out", "{tmp}/p.txt", "--data", "{root}/data"], "give a file ending in .csv, .parquet, .pq"),
        (["--out", "{tmp}/p.csv"], "give one of --data DATASET_DIR or --table FILE"),
        (["--out", "{tmp}/p.csv", "--data", "{root}/data", "--run", "5"], "run 5 is out of range"),
        (["--out", "{tmp}/p.csv", "--table", "{tmp}/none.csv"], "was trained on suite cartpole, not on a table"),
    ],
)  # fmt: skip
def test_cli_predict_refuses(saved, tmp_path, args, message):
    args = [a.format(tmp=tmp_path, root=saved) for a in args]
    done = run_cli("predict", "--policy", str(saved / "policy"), *args)
    assert isinstance(done.exception, IcilError) and message in str(done.exception)
    assert not any(tmp_path.iterdir())


# --------------------------------------------------------------------------- clinical tables


def test_predict_table_joins_back_onto_the_table(icu):
    table, test, policy = icu
    # stays interleaved (hour by hour) instead of one after another; hours still increase within a stay
    shuffled = table.sort_values(["hour", "stay_id", "site"], kind="stable").reset_index(drop=True)
    frame = predict_table(policy, shuffled)
    assert len(frame) == 2 * len(table)
    run0 = frame[frame["run"] == 0].reset_index(drop=True)
    keys = ["site", "stay_id", "hour"]
    pd.testing.assert_frame_equal(run0[keys], shuffled[keys])  # table order, the table's own values
    np.testing.assert_array_equal(run0["logged_action"], shuffled["action"])
    joined = shuffled.merge(frame, on=keys, validate="one_to_many")
    assert len(joined) == 2 * len(table)
    # the held-out site's rows get the probabilities of the observations 'icil collect' builds
    site = run0[run0["site"] == "hospital-3"].set_index(["stay_id", "hour"])
    built = site.loc[list(zip(test.episode_ids, test.timesteps, strict=True))]
    np.testing.assert_allclose(
        built[["p_action_0", "p_action_1"]], policy.predict(test.obs, run=0), atol=1e-6
    )


def test_predict_table_of_new_stays_without_actions(icu, tmp_path):
    table, _, policy = icu
    one_site = table[table["site"] == "hospital-3"].drop(columns="action")
    path = tmp_path / "new.parquet"
    one_site.to_parquet(path, index=False)
    frame = predict_table(policy, path, runs=1)
    assert "logged_action" not in frame and len(frame) == len(one_site) and set(frame["run"]) == {1}
    with pytest.raises(IcilError, match=r"missing column\(s\) \['HR'\]"):
        predict_table(policy, one_site.drop(columns="HR"))


def test_cli_predict_table(icu, tmp_path):
    table, _, policy = icu
    renamed = table.rename(columns={"site": "hospital", "stay_id": "admission"})
    renamed.to_csv(tmp_path / "stays.csv", index=False)
    policy.save(tmp_path / "policy")
    out = tmp_path / "out.parquet"
    done = run_cli(
        "predict", "--policy", str(tmp_path / "policy"), "--table", str(tmp_path / "stays.csv"),
        "--site-column", "hospital", "--stay-column", "admission", "--out", str(out),
    )  # fmt: skip
    assert done.exit_code == 0, done.output
    frame = pd.read_parquet(out)
    assert list(frame.columns[:5]) == ["run", "seed", "hospital", "admission", "hour"]
    merged = renamed.merge(frame[frame["run"] == 0], on=["hospital", "admission", "hour"])
    assert len(merged) == len(table) and (merged["action"] == merged["logged_action"]).all()


# --------------------------------------------------------------------------- JAX export

LOADER = """
import sys
import jax
import numpy as np

exported = jax.export.deserialize(open(sys.argv[1], "rb").read())
obs = np.load(sys.argv[2])
for size in (1, 7, len(obs)):
    np.save(f"{sys.argv[3]}/{size}.npy", np.asarray(exported.call(obs[:size])))
assert not {"icil", "flax"} & set(sys.modules), "the loader imported icil or flax"
"""


def test_exported_function_needs_only_jax(policy, cartpole_data, tmp_path):
    path = export_policy(policy, tmp_path / "bc.jaxexport", run=1)
    obs = cartpole_data.obs[:64]
    np.save(tmp_path / "obs.npy", obs)
    done = subprocess.run(
        [sys.executable, "-c", LOADER, str(path), str(tmp_path / "obs.npy"), str(tmp_path)],
        capture_output=True, text=True, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    expected = policy.predict(obs, run=1)
    for size in (1, 7, 64):
        np.testing.assert_allclose(np.load(tmp_path / f"{size}.npy"), expected[:size], atol=1e-6)
    assert not np.allclose(expected, policy.predict(obs, run=0))  # run 1, not run 0, was exported
    sidecar = json.loads(sidecar_path(path).read_text())
    assert sidecar["obs_dim"] == 8 and sidecar["n_actions"] == 2 and sidecar["run"] == 1
    assert sidecar["method"] == "bc" and sidecar["platforms"] == ["cpu", "cuda"]


def test_export_of_icil_and_load_exported(cartpole_data, tmp_path):
    """ICIL acts through its own encoder (phi, then pi): exported untrained, for the network path."""
    method = build_method("icil", DataSpec.of(cartpole_data), {})
    nets = method.param_templates()["nets"]
    runs = [init_dense_params({"phi": nets["phi"], "pi": nets["pi"]}, jax.random.PRNGKey(s)) for s in (0, 1)]
    policy = Policy(method, jax.tree.map(lambda *run: np.stack(run), *runs), (0, 1))
    call = load_exported(export_policy(policy, tmp_path / "icil.jaxexport", run=0, platforms=["cpu"]))
    for size in (3, 100):
        obs = cartpole_data.obs[:size]
        np.testing.assert_allclose(call(obs), policy.predict(obs, run=0), atol=1e-6)


def test_cli_export_policy(saved, cartpole_data, tmp_path):
    out = tmp_path / "exported" / "bc.jaxexport"
    done = run_cli("export-policy", "--policy", str(saved / "policy"), "--run", "0", "--out", str(out))
    assert done.exit_code == 0, done.output
    policy = Policy.load(saved / "policy")
    obs = cartpole_data.obs[:10]
    np.testing.assert_allclose(load_exported(out)(obs), policy.predict(obs), atol=1e-6)
    assert json.loads(sidecar_path(out).read_text())["policy"] == str(saved / "policy")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--out", "{tmp}/bc.bin"], "give a file ending in .jaxexport"),
        (["--out", "{tmp}/bc.jaxexport", "--run", "2"], "run 2 is out of range"),
        (["--out", "{tmp}/bc.jaxexport", "--platforms", "cpu,gpu"], "give one or more of cpu, cuda, rocm, tpu"),
    ],
)  # fmt: skip
def test_cli_export_policy_refuses(saved, tmp_path, args, message):
    args = [a.format(tmp=tmp_path) for a in args]
    done = run_cli("export-policy", "--policy", str(saved / "policy"), *args)
    assert isinstance(done.exception, IcilError) and message in str(done.exception)
    assert not any(tmp_path.iterdir())


def test_load_exported_refuses_other_files(tmp_path):
    (tmp_path / "x.jaxexport").write_bytes(b"not an export")
    with pytest.raises(IcilError, match=r"not a jax\.export file"):
        load_exported(tmp_path / "x.jaxexport")
    with pytest.raises(IcilError, match="cannot read the file"):
        load_exported(tmp_path / "none.jaxexport")
