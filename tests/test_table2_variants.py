"""Table 2's spurious-feature variants, its reference rows and the pre-registered choice (issue 11)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from icil.envs.sepsis_mdp import N_COVARIATES
from icil.errors import IcilError
from icil.experiments.run import calibration
from icil.experiments.run.calibration import choice_reader, read_choice, write_calibration
from icil.experiments.run.holdout import split_holdout
from icil.experiments.run.runner import run_cell, run_grid
from icil.experiments.run.suites import experiment_suite
from icil.experiments.run.sweep_state import table_path
from icil.experiments.spec.grid import load_grid
from icil.experiments.spec.known import check_known
from icil.experiments.spec.variant_rule import RULE, RULE_V1, choose_variant
from icil.suites.clinical import SPURIOUS_MECHANISMS, clinical_suite_from_json, get_clinical_suite

N_PATIENTS = 150
P = {"hospital-1": 0.1, "hospital-2": 0.2, "hospital-3": 0.8}
COVARIATE_DIMS = 4 * N_COVARIATES


def binomial_bound(p: float, n: int) -> float:
    """Five standard deviations of a binomial proportion: a correct draw fails about once in 3.5 million."""
    return 5 * math.sqrt(max(p * (1 - p), 1e-4) / n)


@pytest.fixture(scope="module")
def hospitals():
    """Each mechanism's hospitals (seed 0), as (name, actions, spurious columns, covariate columns)."""
    found = {}
    for mechanism in SPURIOUS_MECHANISMS:
        suite = get_clinical_suite(n_patients=N_PATIENTS, spurious_mechanism=mechanism)
        cohorts = suite.cohorts(seed=0)
        parts = [*(cohorts.train.for_env(e) for e in range(2)), cohorts.test]
        found[mechanism] = [
            (name, part.actions, part.obs[:, suite.feature_columns("spurious")], part.obs[:, :COVARIATE_DIMS])
            for name, part in zip(suite.env_names, parts, strict=True)
        ]
    return found


@pytest.mark.parametrize("mechanism", ["complement", "shared"])
def test_the_features_agree_with_the_action_at_each_hospitals_p(hospitals, mechanism):
    for name, actions, spurious, _ in hospitals[mechanism]:
        agree = spurious == actions[:, None]
        n = agree.size if mechanism == "complement" else len(agree)  # shared: one draw per step
        assert abs(agree.mean() - P[name]) < binomial_bound(P[name], n), name


def test_shared_copies_one_draw_into_every_column(hospitals):
    for _, _, spurious, _ in hospitals["shared"]:
        assert spurious.shape[1] == 20 and (spurious == spurious[:, :1]).all()
    for _, _, spurious, _ in hospitals["complement"]:  # independent draws differ across columns
        assert not (spurious == spurious[:, :1]).all()


def test_random_draws_the_otherwise_value_at_the_hospitals_base_rate(hospitals):
    for name, actions, spurious, _ in hospitals["random"]:
        p, rate = P[name], actions.mean()
        treated, untreated = spurious[actions == 1], spurious[actions == 0]
        # a feature is 1 when it agrees (p) or, disagreeing, when its Bernoulli(rate) draw is 1
        for part, expected in ((treated, p + (1 - p) * rate), (untreated, (1 - p) * rate)):
            assert abs(part.mean() - expected) < binomial_bound(expected, part.size), name
        assert abs(spurious.mean() - rate) < binomial_bound(rate, spurious.size)  # marginal: the base rate


def test_the_mechanism_changes_the_spurious_columns_only(hospitals):
    reference = hospitals["complement"]
    for mechanism in ("random", "shared"):
        for (_, actions, _, covariates), (_, same_actions, _, same_covariates) in zip(
            hospitals[mechanism], reference, strict=True
        ):
            np.testing.assert_array_equal(actions, same_actions)
            np.testing.assert_array_equal(covariates, same_covariates)


def test_suites_stored_with_the_old_option_otherwise_read_as_the_mechanism():
    stored = {**get_clinical_suite().to_json(), "otherwise": "random"}
    del stored["spurious_mechanism"]
    assert clinical_suite_from_json(stored).spurious_mechanism == "random"
    shared = get_clinical_suite(spurious_mechanism="shared", n_spurious=5)
    assert clinical_suite_from_json(shared.to_json()) == shared
    with pytest.raises(IcilError, match="disagree"):
        get_clinical_suite(otherwise="random", spurious_mechanism="shared")
    with pytest.raises(IcilError, match="spurious_mechanism 'noise'"):
        get_clinical_suite(spurious_mechanism="noise")


# --------------------------------------------------------------------------- reference rows


def cell(method: str, **changes):
    grid = load_grid("table2-paper", methods=[method], n_traj=[40], runs=2, steps=10, **changes)
    return grid.cells()[0]


def test_reference_rows_see_their_column_subset_in_training_and_evaluation():
    full = experiment_suite(cell("bc")).training_data(cell("bc"))
    for method, columns in (
        ("covariates-only", slice(0, COVARIATE_DIMS)),
        ("spurious-only", slice(COVARIATE_DIMS, None)),
    ):
        subset_cell = cell(method)
        suite = experiment_suite(subset_cell)
        data = suite.training_data(subset_cell)
        for run in range(2):
            np.testing.assert_array_equal(data[run].obs, full[run].obs[:, columns])
            np.testing.assert_array_equal(data[run].next_obs, full[run].next_obs[:, columns])
            np.testing.assert_array_equal(data[run].actions, full[run].actions)
        assert all(d.test.obs_dim == data[0].obs_dim for d in suite.cohorts(subset_cell))
    assert experiment_suite(cell("covariates-only")).training_data(cell("covariates-only"))[0].obs_dim == 188
    assert experiment_suite(cell("spurious-only")).training_data(cell("spurious-only"))[0].obs_dim == 20


def test_reference_rows_train_bc_with_bcs_config_and_search_space():
    changes = dict(method_overrides={"bc": {"learning_rate": 0.002}, "icil": {"rep_size": 8}})
    reference, bc = cell("covariates-only", **changes), cell("bc", **changes)
    assert reference.learner == "bc" and dict(reference.overrides) == {"learning_rate": 0.002}
    assert reference.method_config() == bc.method_config() and reference.config_hash() != bc.config_hash()
    selected = load_grid("table2-paper", methods=["bc", "spurious-only"], select="train-val").cells()
    assert selected[0].selection.configs("bc") == selected[1].selection.configs(selected[1].learner)


def test_spurious_only_without_spurious_features_is_refused():
    no_features = cell("spurious-only", n_spurious=[0])
    with pytest.raises(IcilError, match="spurious-only needs spurious columns"):
        experiment_suite(no_features).training_data(no_features)


def test_the_held_out_split_takes_a_fifth_of_each_training_hospitals_stays_and_never_the_test_one():
    data = experiment_suite(cell("bc")).training_data(cell("bc"))[0]
    assert data.env_names == ("hospital-1", "hospital-2")  # the held-out hospital is not training data
    train, heldout = split_holdout(data, 0.2, (0, 0))
    for env in range(2):
        assert len(np.unique(heldout.for_env(env).episode_ids)) == 8  # 20% of 40 stays
        assert not set(heldout.for_env(env).episode_ids) & set(train.for_env(env).episode_ids)


@pytest.mark.slow  # two configs trained and scored per chunk: ~10 s of CPU
def test_a_clinical_selection_cell_selects_on_the_training_hospitals_held_out_stays():
    selecting = load_grid(
        "table2-paper",
        methods=["covariates-only"],
        n_traj=[30],
        runs=2,
        steps=10,
        select="train-val",
        n_configs=2,
        oracle=False,  # the default spaces' oracle rolls out in a control suite's test environment
    ).cells()[0]
    output = run_cell(selecting)
    assert all(row["status"] == "ok" for row in output.rows), output.rows[0]["error"]
    assert sorted((r["run"], r["env"]) for r in output.rows) == [
        (run, f"hospital-{h}") for run in (0, 1) for h in (1, 2, 3)
    ]
    assert {r["selection"] for r in output.rows} == {"train-val"} and {
        r["config_id"] for r in output.rows
    } <= {0, 1}
    record = output.search["record"]
    assert len(record["heldout_transitions_per_env"][0]) == 2  # the two training hospitals only
    assert record["configs"][1]["overrides"] == selecting.selection.configs("bc")[1]
    with pytest.raises(IcilError, match="oracle = false"):
        check_known(load_grid("table2-paper", select="train-val", oracle=True))


# --------------------------------------------------------------------------- grids


def test_the_calibration_grid_has_a_table_per_mechanism_and_k():
    grid = load_grid("table2-calibration")
    check_known(grid)
    folders = {c.table_folder for c in grid.cells()}
    assert folders == {(f"{m}-k{k}",) for m in SPURIOUS_MECHANISMS for k in (1, 5, 20)}
    shared = next(c for c in grid.cells() if c.table_folder == ("shared-k5",))
    assert dict(shared.suite_options) == {
        "spurious_mechanism": "shared",
        "train_p": (0.1, 0.2),
        "test_p": 0.8,
        "action": "vasopressor",
    }
    assert experiment_suite(shared).suite.spurious_mechanism == "shared"
    assert (
        table_path(Path("out"), shared)
        == Path("out/table2/calibration/shared-k5/icu-hospitals/results.csv").absolute()
    )


def test_a_cells_record_and_hash_cover_every_field_empty_ones_too():
    plain = cell("bc")
    assert plain.as_json()["variant"] == "" and plain.as_json()["suite_options"] == ()
    assert plain.as_json()["selection"] is None
    hashes = {
        dataclasses.replace(plain, **change).config_hash()
        for change in ({}, {"suite_options": (("test_p", 0.8),)}, {"variant": "shared"})
    }
    assert len(hashes) == 3


def test_suite_options_that_the_grid_sets_itself_are_refused():
    with pytest.raises(IcilError, match="'n_spurious' is set by the grid field 'n_spurious'"):
        load_grid("table2-paper", suite_options={"n_spurious": 3})
    with pytest.raises(IcilError, match="unknown option"):
        check_known(load_grid("table2-paper", suite_options={"hospitals": 3}))


TABLES = {  # every table 2 sits under OUT/table2/
    "table2": "random-k5/icu-hospitals",
    "table2-25": "25-actions/random-k5/icu-hospitals",
    "table2-paper": "paper/icu-hospitals",
}


def write_choice(root, chosen):
    folder = root / "table2" / "calibration"
    folder.mkdir(parents=True, exist_ok=True)
    content = {"chosen": chosen, "reason": "synthetic"}
    (folder / "choice.json").write_text(json.dumps(content))
    return folder / "choice.json"


def test_table2_reads_its_variant_from_the_choice_and_table2_25_adds_the_25_actions(tmp_path):
    with pytest.raises(IcilError, match="run 'icil reproduce table2-calibration'"):
        load_grid("table2", chosen_variant=choice_reader(tmp_path))
    write_choice(tmp_path, None)
    with pytest.raises(IcilError, match="no calibration variant qualifies"):
        load_grid("table2", chosen_variant=choice_reader(tmp_path))
    options = {"spurious_mechanism": "random", "train_p": [0.1, 0.2], "test_p": 0.8, "action": "vasopressor"}
    write_choice(
        tmp_path, {"label": "random-k5", "name": "random", "n_spurious": 5, "suite_options": options}
    )
    headline = load_grid("table2", chosen_variant=choice_reader(tmp_path))
    check_known(headline)
    first = headline.cells()[0]
    assert first.table_folder == ("random-k5",) and first.n_spurious == 5 and first.selection is not None
    assert {c.method for c in headline.cells()} >= {"icil", "clinician", "covariates-only", "spurious-only"}
    actions = load_grid("table2-25", chosen_variant=choice_reader(tmp_path), quick=True).cells()[0]
    paths = {
        name: table_path(tmp_path, load_grid(name, chosen_variant=choice_reader(tmp_path)).cells()[0])
        for name in TABLES
    }
    assert paths == {name: tmp_path / "table2" / path / "results.csv" for name, path in TABLES.items()}
    assert dict(actions.suite_options) == {**options, "train_p": (0.1, 0.2), "action": "full"}
    assert experiment_suite(actions).suite.n_actions == 25


# --------------------------------------------------------------------------- the rule


def synthetic(
    variant: str, k: int, cov_test: float, bc_test: float, spurious_train=0.7, cov_train=0.9, clinician=0.9
):
    """Two runs of one variant's rows with the given mean AUCs (runs at mean ± 0.01)."""
    rows = []
    for method, test, train in (
        ("covariates-only", cov_test, cov_train),
        ("bc", bc_test, 0.99),
        ("spurious-only", 0.2, spurious_train),
        ("clinician", clinician, 0.95),
    ):
        for run, shift in ((0, -0.01), (1, 0.01)):
            rows += [
                {
                    "variant": variant,
                    "n_spurious": k,
                    "method": method,
                    "run": run,
                    "env": env,
                    "role": role,
                    "auc": auc + shift,
                    "status": "ok",
                }
                for env, role, auc in (
                    ("hospital-1", "train", train),
                    ("hospital-2", "train", train),
                    ("hospital-3", "held-out", test),
                )
            ]
    return rows


def test_the_rule_picks_the_qualifying_variant_with_the_largest_bc_gap():
    frame = pd.DataFrame(
        # the largest gap, but spurious-only predicts the training action better
        synthetic("complement-k20", 20, 0.85, 0.02, spurious_train=0.95)
        + synthetic("random-k5", 5, 0.85, 0.80)  # gap 0.05: too small
        + synthetic("shared-k5", 5, 0.85, 0.55)
        + synthetic("shared-k1", 1, 0.85, 0.70)
    )
    choice = choose_variant(frame)
    assert choice.chosen == "shared-k5" and "gap 0.300" in choice.reason
    checks = {c.label: c for c in choice.checks}
    assert [c.passed for c in checks["complement-k20"].conditions] == [True, True, False]
    assert [c.passed for c in checks["random-k5"].conditions] == [True, False, True]
    assert checks["shared-k1"].qualifies


def test_no_qualifying_variant_names_each_failed_condition():
    frame = pd.DataFrame(synthetic("random-k5", 5, 0.75, 0.70) + synthetic("shared-k1", 1, 0.9, 0.85))
    frame = frame[~((frame["variant"] == "shared-k1") & (frame["method"] == "spurious-only"))]
    choice = choose_variant(frame)
    assert choice.chosen is None
    assert (
        "random-k5: condition 1 (covariates-only held-out AUC 0.750 < 90% of the clinicians' 0.900 = 0.810)"
        in choice.reason
    )
    assert (
        "shared-k1: condition 2" in choice.reason
        and "condition 3 (spurious-only training AUC missing" in choice.reason
    )


def test_condition_1_is_relative_to_the_clinicians_in_version_2_and_absolute_in_version_1():
    # covariates-only at 0.78 with the clinicians at 0.83: 94% of the ceiling, below version 1's 0.8
    frame = pd.DataFrame(synthetic("shared-k1", 1, 0.78, 0.45, clinician=0.83))
    assert choose_variant(frame).chosen == "shared-k1"
    old = choose_variant(frame, RULE_V1)
    assert old.chosen is None and "condition 1 (covariates-only held-out AUC 0.780 < 0.8)" in old.reason
    # the same covariates-only under a better ceiling (0.9 x 0.9 = 0.81) fails version 2 too
    assert choose_variant(pd.DataFrame(synthetic("shared-k1", 1, 0.78, 0.45, clinician=0.9))).chosen is None
    # without the clinicians' rows there is no ceiling to compare with: condition 1 does not hold
    no_ceiling = frame[frame["method"] != "clinician"]
    (check,) = choose_variant(no_ceiling).checks
    assert not check.conditions[0].passed and "missing" in check.conditions[0].detail


def test_the_committed_calibration_files_are_what_the_rule_writes(tmp_path):
    committed = Path(__file__).parents[1] / "results" / "table2" / "calibration"
    for table in committed.glob("*/*/results.csv"):
        target = tmp_path / table.relative_to(committed)
        target.parent.mkdir(parents=True)
        for name in ("results.csv", "configs.json", "schema.json"):
            (target.parent / name).write_bytes(table.with_name(name).read_bytes())
    write_calibration(tmp_path)
    for name in ("calibration.md", "rule.md", "choice.json"):
        assert (tmp_path / name).read_text() == (committed / name).read_text(), name
    choice = json.loads((committed / "choice.json").read_text())
    assert choice["chosen"]["label"] == "complement-k1" and choice["rule"]["version"] == RULE.version
    (earlier,) = choice["earlier_rules"]
    assert earlier["rule"]["version"] == 1 and earlier["chosen"] is None


def test_a_tie_at_three_decimals_goes_to_fewer_features_then_to_the_name():
    frame = pd.DataFrame(
        synthetic("complement-k5", 5, 0.9, 0.6)
        + synthetic("shared-k20", 20, 0.9, 0.6 - 1e-5)
        + synthetic("random-k5", 5, 0.9, 0.6)
    )
    choice = choose_variant(frame)
    assert choice.chosen == "complement-k5" and "tied with random-k5, shared-k20" in choice.reason
    failed = frame.assign(status=np.where(frame["variant"] == "complement-k5", "failed", "ok"))
    assert choose_variant(failed).chosen == "random-k5"  # a failed cell's rows do not count


# --------------------------------------------------------------------------- end to end


@pytest.mark.slow  # trains and evaluates every variant on the clinical suite: about 30 s
def test_a_tiny_calibration_writes_its_tables_rule_and_choice(tmp_path):
    grid = load_grid(
        "table2-calibration",
        variants=[{"name": "shared", "spurious_mechanism": "shared"}],
        n_spurious=[2],
        n_traj=[60],
        runs=2,
        steps=20,
    )
    (table,) = run_grid(grid, tmp_path)
    assert table == tmp_path / "table2" / "calibration" / "shared-k2" / "icu-hospitals" / "results.csv"
    rows = pd.read_csv(table)
    assert (rows["status"] == "ok").all() and set(rows["method"]) == {
        "bc",
        "covariates-only",
        "spurious-only",
        "clinician",
    }
    root = tmp_path / "table2" / "calibration"
    written = write_calibration(root)
    assert {p.name for p in written} == {"calibration.md", "rule.md", "choice.json"}
    assert (
        "| shared-k2 | shared | 2 | covariates-only | hospital-3 (held out) | 2 |"
        in (root / "calibration.md").read_text()
    )
    assert RULE.text()[2] in (root / "rule.md").read_text()
    assert RULE_V1.text()[2] in (root / "rule.md").read_text()
    choice = json.loads((root / "choice.json").read_text())
    (check,) = choice["variants"]
    assert check["label"] == "shared-k2" and check["suite_options"]["spurious_mechanism"] == "shared"
    assert check["qualifies"] == (choice["chosen"] is not None)
    if choice["chosen"] is None:
        with pytest.raises(IcilError, match="no calibration variant qualifies"):
            read_choice(root / "choice.json")
    else:
        assert read_choice(root / "choice.json")[:2] == ("shared", 2)
    assert calibration.load_calibration(root)[1]["shared-k2"].n_spurious == 2
