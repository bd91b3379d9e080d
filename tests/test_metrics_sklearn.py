"""ACC, AUC and APR against scikit-learn on random and edge cases, their bootstrap intervals, and the
intervals in table 2's rows and report.

``reference`` is icil's rule written with scikit-learn: binary scores of P(action 1), and with more
actions the macro mean over the actions that occur (see ``icil.evaluation.metrics``). The edge-case tests also
pin what scikit-learn itself does where icil's rule departs from a plain call.
"""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sklearn.metrics import accuracy_score, average_precision_score, roc_auc_score

import icil.evaluation.metrics
from icil.engine.training import fit
from icil.errors import IcilError
from icil.evaluation.control import action_match_table
from icil.evaluation.metrics import INTERVAL_NAMES, METRIC_NAMES, action_matching, bootstrap_ci
from icil.experiments.report.figures import report_directory
from icil.experiments.results.results_migration import migrate_results
from icil.experiments.results.results_schema import SCHEMA_FILE
from icil.experiments.results.results_table import ResultsTable
from icil.experiments.run import table2
from icil.experiments.run.suites import clinical_rows
from icil.methods import build_method
from icil.methods.method import DataSpec
from icil.policy.trained import from_fit
from icil.suites.clinical import get_clinical_suite

# derandomize: CI draws the same examples every run
CASES = settings(
    max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)


def sklearn_binary(labels: np.ndarray, scores: np.ndarray) -> tuple[float, float]:
    """scikit-learn's ROC AUC (NaN where it is undefined: older versions raise) and AP."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            auc = roc_auc_score(labels, scores)
        except ValueError:
            auc = np.nan
        return float(auc), float(average_precision_score(labels, scores))


def reference(actions: np.ndarray, probabilities: np.ndarray) -> dict[str, float]:
    acc = accuracy_score(actions, probabilities.argmax(axis=1))
    if probabilities.shape[1] == 2:
        auc, apr = sklearn_binary(actions == 1, probabilities[:, 1])
        return {"acc": acc, "auc": auc, "apr": apr}
    present = np.unique(actions)
    onehot = (actions[:, None] == present).astype(int)
    if len(present) == 1:
        auc, apr = sklearn_binary(onehot[:, 0], probabilities[:, present[0]])
        return {"acc": acc, "auc": auc, "apr": apr}
    auc = roc_auc_score(onehot, probabilities[:, present], average="macro")
    apr = average_precision_score(onehot, probabilities[:, present], average="macro")
    return {"acc": acc, "auc": float(auc), "apr": float(apr)}


def assert_scores(got: dict[str, float], want: dict[str, float]) -> None:
    assert set(got) == set(want)
    for name in want:
        np.testing.assert_allclose(
            got[name], want[name], rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=name
        )


@st.composite
def labelled_probabilities(draw, max_rows: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Actions from a random subset of the actions (so some may be absent) and probabilities with
    many ties (small integers, normalised) or few (floats)."""
    n_actions = draw(st.sampled_from([1, 2, 3, 5]))
    n = draw(st.integers(1, max_rows))
    taken = draw(st.lists(st.integers(0, n_actions - 1), min_size=1, max_size=n_actions, unique=True))
    actions = np.array(draw(st.lists(st.sampled_from(taken), min_size=n, max_size=n)))
    tied = st.integers(1, 3).map(float)
    cells = tied if draw(st.booleans()) else st.floats(0.01, 1.0, allow_nan=False)
    raw = np.array(draw(st.lists(cells, min_size=n * n_actions, max_size=n * n_actions))).reshape(n, -1)
    return actions, raw / raw.sum(axis=1, keepdims=True)


# --------------------------------------------------------------------------- point scores


@CASES
@given(case=labelled_probabilities())
def test_random_cases_match_scikit_learn(case):
    actions, probabilities = case
    assert_scores(action_matching(actions, probabilities), reference(actions, probabilities))


def test_every_action_present_is_scikit_learns_one_vs_rest_call():
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 4, 300)
    probabilities = rng.dirichlet(np.ones(4), 300).round(2)  # rounded: ties
    probabilities /= probabilities.sum(axis=1, keepdims=True)
    got = action_matching(actions, probabilities)
    assert got["auc"] == pytest.approx(roc_auc_score(actions, probabilities, multi_class="ovr"), abs=1e-12)
    onehot = np.eye(4)[actions]
    assert got["apr"] == pytest.approx(average_precision_score(onehot, probabilities), abs=1e-12)


def test_binary_ties_form_one_threshold():
    actions = np.array([0, 1, 1, 0, 1, 0, 0, 1])
    p1 = np.array([0.5, 0.5, 0.5, 0.5, 0.9, 0.1, 0.9, 0.1])
    got = action_matching(actions, np.stack([1 - p1, p1], axis=1))
    assert_scores(got, reference(actions, np.stack([1 - p1, p1], axis=1)))
    constant = action_matching(actions, np.full((8, 2), 0.5))
    assert constant["auc"] == 0.5 and constant["apr"] == pytest.approx(actions.mean())
    assert constant["acc"] == pytest.approx((actions == 0).mean())  # a tie goes to action 0, as argmax


@pytest.mark.parametrize(("logged", "apr"), [(0, 0.0), (1, 1.0)])
def test_binary_with_one_action_logged_has_no_auc_and_scikit_learns_apr(logged, apr):
    actions = np.full(6, logged)
    p1 = np.linspace(0.1, 0.9, 6)
    got = action_matching(actions, np.stack([1 - p1, p1], axis=1))
    assert np.isnan(got["auc"]) and got["apr"] == apr
    assert_scores(got, reference(actions, np.stack([1 - p1, p1], axis=1)))


def test_an_action_nobody_took_is_left_out_where_scikit_learn_gives_nan_or_zero():
    rng = np.random.default_rng(1)
    actions = rng.choice([0, 1, 3], 200)  # action 2 of 4 never taken
    probabilities = rng.dirichlet(np.ones(4), 200)
    got = action_matching(actions, probabilities)
    assert_scores(got, reference(actions, probabilities))
    present = [0, 1, 3]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        onehot = np.eye(4)[actions]
        # scikit-learn's AP over all four columns counts action 2 as 0.0: 3/4 of icil's
        assert average_precision_score(onehot, probabilities) == pytest.approx(got["apr"] * 3 / 4)
        assert got["apr"] == pytest.approx(
            average_precision_score(onehot[:, present], probabilities[:, present])
        )
        try:  # and its one-vs-rest AUC over all labels is undefined (NaN, or an error before 1.6)
            full_auc = roc_auc_score(actions, probabilities, multi_class="ovr", labels=[0, 1, 2, 3])
        except ValueError:
            full_auc = np.nan
    assert np.isnan(full_auc) and np.isfinite(got["auc"])


def test_one_action_only_among_several_has_no_auc_and_apr_one():
    probabilities = np.random.default_rng(2).dirichlet(np.ones(3), 10)
    got = action_matching(np.full(10, 2), probabilities)
    assert np.isnan(got["auc"]) and got["apr"] == 1.0
    single = action_matching(np.zeros(4, dtype=int), np.ones((4, 1)))  # one action in all
    assert single["acc"] == 1.0 and np.isnan(single["auc"]) and single["apr"] == 1.0


@pytest.mark.parametrize("n_actions", [2, 3, 25])
def test_all_correct_scores_one(n_actions):
    actions = np.arange(60) % n_actions
    probabilities = np.full((60, n_actions), 0.1 / n_actions)
    probabilities[np.arange(60), actions] = 0.9
    assert action_matching(actions, probabilities) == {"acc": 1.0, "auc": 1.0, "apr": 1.0}


def test_all_wrong_binary_scores_zero_acc_and_auc():
    actions = np.array([0, 1, 0, 1])
    p1 = np.array([0.9, 0.1, 0.8, 0.2])
    got = action_matching(actions, np.stack([1 - p1, p1], axis=1))
    assert got["acc"] == 0.0 and got["auc"] == 0.0
    assert_scores(got, reference(actions, np.stack([1 - p1, p1], axis=1)))


def test_real_clinical_cohorts_match_scikit_learn():
    """The clinicians' probabilities in a held-out hospital: two actions, and the 25 full ones
    (where a small hospital leaves some actions untaken)."""
    for action in ("vasopressor", "full"):
        cohorts = get_clinical_suite(n_patients=40, action=action).cohorts(seed=0)
        actions, probabilities = cohorts.test.actions, cohorts.test_probabilities
        assert_scores(action_matching(actions, probabilities), reference(actions, probabilities))
    assert len(np.unique(actions)) < 25  # the absent-action rule is exercised on real data


@pytest.mark.parametrize(
    ("actions", "probabilities", "message"),
    [
        (np.array([0, 2]), np.full((2, 2), 0.5), "action 2 in row 1 is outside 0..1"),
        (np.array([0.0, 1.0]), np.full((2, 2), 0.5), "actions must be integers"),
        (np.array([0, 1]), np.array([[0.5, 0.5], [np.nan, 0.5]]), "not finite (NaN or inf) in row 1"),
        (np.array([0, 1, 1]), np.full((2, 2), 0.5), "do not match 3 actions"),
        (np.array([], dtype=int), np.zeros((0, 2)), "no rows to score"),
    ],
)
def test_bad_input_is_one_icil_error(actions, probabilities, message):
    with pytest.raises(IcilError, match=message.replace("(", r"\(").replace(")", r"\)")):
        action_matching(actions, probabilities)


# --------------------------------------------------------------------------- bootstrap intervals


def reference_intervals(actions, probabilities, n_boot, seed, level, groups=None) -> dict[str, float]:
    """The documented resampling, each replicate scored by scikit-learn."""
    labels = np.arange(len(actions)) if groups is None else groups
    units = np.unique(labels)
    members = [np.flatnonzero(labels == unit) for unit in units]
    scores = []
    for b in range(n_boot):
        drawn = np.random.default_rng([seed, b]).integers(0, len(units), len(units))
        rows = np.concatenate([members[u] for u in drawn])
        scores.append(reference(actions[rows], probabilities[rows]))
    bounds = {}
    for name in METRIC_NAMES:
        values = np.array([s[name] for s in scores])
        values = values[~np.isnan(values)]
        low, high = np.quantile(values, [(1 - level) / 2, (1 + level) / 2]) if len(values) else (np.nan,) * 2
        bounds |= {f"{name}_lo": low, f"{name}_hi": high}
    return bounds


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    case=labelled_probabilities(max_rows=25),
    grouped=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
    level=st.sampled_from([0.5, 0.9, 0.95]),
    data=st.data(),
)
def test_bootstrap_replicates_are_scikit_learns_scores_of_the_documented_draws(
    case, grouped, seed, level, data
):
    actions, probabilities = case
    groups = None
    if grouped:
        groups = np.array(
            data.draw(st.lists(st.integers(0, 6), min_size=len(actions), max_size=len(actions)))
        )
    got = bootstrap_ci(actions, probabilities, n_boot=12, seed=seed, level=level, groups=groups)
    assert_scores(got, reference_intervals(actions, probabilities, 12, seed, level, groups))


def test_bootstrap_is_reproducible_and_the_same_in_any_chunking(monkeypatch):
    rng = np.random.default_rng(3)
    actions = rng.integers(0, 3, 200)
    probabilities = rng.dirichlet(np.ones(3), 200)
    first = bootstrap_ci(actions, probabilities, n_boot=50, seed=7)
    assert bootstrap_ci(actions, probabilities, n_boot=50, seed=7) == first
    assert bootstrap_ci(actions, probabilities, n_boot=50, seed=8) != first
    monkeypatch.setattr(icil.evaluation.metrics, "BOOTSTRAP_CELLS", 450)  # 2 replicates per chunk, not all 50
    assert_scores(bootstrap_ci(actions, probabilities, n_boot=50, seed=7), first)
    point = action_matching(actions, probabilities)
    assert all(first[f"{m}_lo"] <= point[m] <= first[f"{m}_hi"] for m in METRIC_NAMES)


def test_accuracy_interval_has_the_binomial_width():
    rng = np.random.default_rng(4)
    actions = rng.integers(0, 2, 4000)
    correct = rng.random(4000) < 0.7
    probabilities = np.eye(2)[np.where(correct, actions, 1 - actions)] * 0.8 + 0.1
    bounds = bootstrap_ci(actions, probabilities, n_boot=500)
    width = 2 * 1.959964 * np.sqrt(0.7 * 0.3 / 4000)
    assert bounds["acc_hi"] - bounds["acc_lo"] == pytest.approx(width, rel=0.15)


def test_grouped_resampling_widens_intervals_of_clustered_rows():
    """Stays whose hours are all right or all wrong: drawing hours alone understates the spread."""
    rng = np.random.default_rng(5)
    stays = np.repeat(np.arange(100), 20)
    actions = rng.integers(0, 2, len(stays))
    right = (rng.random(100) < 0.6)[stays]
    probabilities = np.eye(2)[np.where(right, actions, 1 - actions)] * 0.8 + 0.1
    rows = bootstrap_ci(actions, probabilities, n_boot=300)
    by_stay = bootstrap_ci(actions, probabilities, n_boot=300, groups=stays)
    assert by_stay["acc_hi"] - by_stay["acc_lo"] > 3 * (rows["acc_hi"] - rows["acc_lo"])


def test_an_undefined_metric_has_nan_bounds_and_bad_arguments_are_refused():
    probabilities = np.full((5, 2), 0.5)
    bounds = bootstrap_ci(np.ones(5, dtype=int), probabilities, n_boot=10)
    assert np.isnan(bounds["auc_lo"]) and np.isnan(bounds["auc_hi"]) and bounds["apr_lo"] == 1.0
    assert set(bounds) == set(INTERVAL_NAMES)
    actions = np.array([0, 1, 0, 1, 1])
    for options, message in [
        ({"n_boot": 0}, "n_boot must be at least 1"),
        ({"level": 1.0}, "level must lie strictly between 0 and 1"),
        ({"groups": np.zeros(4)}, r"groups of shape \(4,\) do not match 5 rows"),
    ]:
        with pytest.raises(IcilError, match=message):
            bootstrap_ci(actions, probabilities, **options)


# --------------------------------------------------------------------------- table 2


@pytest.fixture(scope="module")
def clinical():
    suite = get_clinical_suite(n_patients=30)
    return suite, [suite.cohorts(seed) for seed in (0, 1)]


def test_ceiling_rows_carry_each_hospitals_stay_intervals(clinical):
    suite, data = clinical
    rows = table2.ceiling_rows(suite, data)
    for row, cohorts in zip(rows, data, strict=True):
        test = cohorts.test
        assert {k: row[k] for k in METRIC_NAMES} == action_matching(test.actions, cohorts.test_probabilities)
        expected = bootstrap_ci(
            test.actions,
            cohorts.test_probabilities,
            n_boot=table2.BOOTSTRAP_REPLICATES,
            groups=test.episode_ids,
        )
        assert {k: row[k] for k in INTERVAL_NAMES} == expected
        assert all(row[f"{m}_lo"] <= row[m] <= row[f"{m}_hi"] for m in METRIC_NAMES)
    assert set(clinical_rows(rows)[0]) >= set(INTERVAL_NAMES)


@pytest.mark.slow  # trains BC for 10 steps: mostly JIT compilation
def test_policy_rows_score_as_action_match_table_did_with_intervals(clinical):
    suite, data = clinical
    learner = build_method("bc", DataSpec.of(data[0].train), {"steps": 10})
    policy = from_fit(learner, fit(learner, [d.train for d in data], [0, 1]).state, (0, 1), {})
    rows = table2.policy_rows(policy, data, ("hospital-1", suite.test_env_name))
    assert [(r["run"], r["env"]) for r in rows] == [
        (0, "hospital-1"),
        (0, "hospital-3"),
        (1, "hospital-1"),
        (1, "hospital-3"),
    ]
    for row in rows:
        cohorts = data[row["run"]]
        part = cohorts.test if row["env"] == suite.test_env_name else cohorts.train
        table = action_match_table(policy, part, runs=[row["run"]])
        (want,) = [r for r in table.to_dict("records") if r["env"] == row["env"]]
        assert {k: row[k] for k in want} == want
        assert all(row[f"{m}_lo"] <= row[m] <= row[f"{m}_hi"] for m in METRIC_NAMES)


def results_row(method: str, row: dict, **extra) -> dict:
    cell = {
        "experiment": "table2",
        "suite": "icu-hospitals",
        "method": method,
        "n_traj": 30,
        "n_spurious": 20,
    }
    timing = {"wall_s": 1.0, "train_s": 0.5, "eval_s": 0.5, "status": "ok", "error": ""}
    return {
        **cell,
        "ablation": "full",
        "config_hash": method,
        "code_version": "test",
        **timing,
        **row,
        **extra,
    }


def test_the_report_shows_the_mean_interval_and_an_older_table_migrates_without_one(tmp_path, clinical):
    suite, data = clinical
    rows = clinical_rows(table2.ceiling_rows(suite, data))
    folder = tmp_path / "table2" / "icu-hospitals"
    folder.mkdir(parents=True)
    ResultsTable(folder / "results.csv").append([results_row("clinician", row) for row in rows])
    report_directory(tmp_path)
    text = (folder / "report.md").read_text()
    low, high = (np.mean([row[f"acc_{end}"] for row in rows]) for end in ("lo", "hi"))
    assert "95% bootstrap interval over the hospital's stays" in text
    assert f"[{low:.3f}, {high:.3f}]" in text

    older = pd.read_csv(folder / "results.csv").drop(columns=list(INTERVAL_NAMES))
    older.to_csv(folder / "results.csv", index=False)  # as a table from before the intervals
    (folder / SCHEMA_FILE).unlink()
    migrate_results(tmp_path)
    report_directory(tmp_path)
    text = (folder / "report.md").read_text()
    assert "bootstrap" not in text and "[" not in text.split("### ")[1]
