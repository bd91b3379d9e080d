"""icil's rliable statistics (IQM, probability of improvement, performance profiles, the seeded
stratified bootstrap) and the report sections drawn with them."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from rliable import metrics

from icil.experiments.report import statistics
from icil.experiments.report.figures import report_directory
from icil.experiments.report.statistics import (
    as_tasks,
    improvement_interval,
    interval_estimate,
    iqm,
    performance_profile,
    probability_of_improvement,
    stratified_resamples,
)
from icil.experiments.results.results_schema import write_schema

RESULTS = Path(__file__).parents[1] / "results"


def hand_iqm(values: np.ndarray) -> float:
    """The mean of what is left when a quarter of the scores (rounded down) is cut from each end."""
    ordered = np.sort(np.ravel(values))
    cut = len(ordered) // 4
    return float(ordered[cut : len(ordered) - cut].mean())


@pytest.mark.parametrize("shape", [(10, 5), (7, 3), (4, 1), (13, 2)])
def test_iqm_is_the_mean_of_the_middle_half_as_rliable_defines_it(shape):
    scores = np.random.default_rng(1).normal(size=shape)
    assert iqm(scores) == pytest.approx(hand_iqm(scores))
    assert iqm(scores) == pytest.approx(scipy.stats.trim_mean(scores.ravel(), 0.25))
    assert iqm(scores) == pytest.approx(metrics.aggregate_iqm(scores))
    assert iqm(list(scores.T)) == pytest.approx(iqm(scores))  # tasks as columns or as a list


def test_iqm_by_hand_on_a_small_sample():
    # 8 scores: cut 2 from each end, the mean of 3, 4, 5, 6
    assert iqm([np.array([9.0, 1.0, 3.0, 100.0]), np.array([4.0, 5.0, 6.0, -50.0])]) == pytest.approx(4.5)


def test_the_batched_statistics_agree_with_rliable_on_every_resample():
    rng = np.random.default_rng(2)
    tasks = [rng.normal(size=10) for _ in range(3)]
    others = [rng.normal(size=8) for _ in range(3)]
    samples = stratified_resamples(tasks, 20, np.random.default_rng(0))
    other_samples = stratified_resamples(others, 20, np.random.default_rng(1))
    for name, (point, batched) in statistics.AGGREGATES.items():
        expected = [point([sample[rep] for sample in samples]) for rep in range(20)]
        np.testing.assert_allclose(batched(samples), expected, err_msg=name)
    improvement = statistics._batched_improvement(samples, other_samples)
    for rep in range(20):
        x = np.stack([sample[rep] for sample in samples], axis=1)
        y = np.stack([sample[rep] for sample in other_samples], axis=1)
        assert improvement[rep] == pytest.approx(metrics.probability_of_improvement(x, y))


def test_a_stratified_resample_draws_each_task_from_its_own_runs():
    tasks = [np.arange(5.0), 100 + np.arange(3.0)]
    first, second = stratified_resamples(tasks, 50, np.random.default_rng(0))
    assert first.shape == (50, 5) and second.shape == (50, 3)
    assert set(first.ravel()) <= set(tasks[0]) and set(second.ravel()) <= set(tasks[1])


@pytest.mark.parametrize("aggregate", ["iqm", "mean"])
def test_the_interval_holds_the_point_estimate_and_is_reproducible(aggregate):
    scores = np.random.default_rng(3).normal(size=(10, 5))
    interval = interval_estimate(scores, aggregate)
    assert interval.low <= interval.point <= interval.high
    assert interval.low < interval.high
    assert interval_estimate(scores, aggregate) == interval
    assert interval_estimate(scores, aggregate, seed=1) != interval


def test_the_interval_narrows_with_more_runs():
    rng = np.random.default_rng(4)
    few, many = rng.normal(size=(10, 3)), rng.normal(size=(200, 3))
    width = {n: (i.high - i.low) for n, i in ((10, interval_estimate(few)), (200, interval_estimate(many)))}
    assert width[200] < width[10] / 2


def test_one_run_gives_a_point_interval():
    interval = interval_estimate([np.array([0.3])])
    assert (interval.point, interval.low, interval.high) == (0.3, 0.3, 0.3)


def test_the_probability_of_improvement_of_a_method_over_itself_is_a_half():
    scores = np.random.default_rng(5).normal(size=(10, 4))
    assert probability_of_improvement(scores, scores) == 0.5
    interval = improvement_interval(scores, scores)
    assert interval.point == 0.5 and interval.low <= 0.5 <= interval.high
    assert interval.side_of(0.5) == 0


def test_a_dominating_method_improves_with_probability_one():
    low = np.random.default_rng(6).uniform(0, 1, size=(10, 4))
    high = low + 2.0
    assert probability_of_improvement(high, low) == 1.0
    assert probability_of_improvement(low, high) == 0.0
    interval = improvement_interval(high, low)
    assert (interval.point, interval.low, interval.high) == (1.0, 1.0, 1.0)
    assert interval.side_of(0.5) == 1 and improvement_interval(low, high).side_of(0.5) == -1


def test_the_probability_of_improvement_is_rliables_and_takes_runs_of_other_counts():
    rng = np.random.default_rng(7)
    x, y = rng.normal(size=(10, 3)), rng.normal(0.3, size=(10, 3))
    assert probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
    ties = [np.array([1.0, 2.0, 2.0]), np.array([0.0])]
    assert probability_of_improvement(ties, [np.array([2.0]), np.array([0.0, 1.0])]) == pytest.approx(
        np.mean([0.5 * 2 / 3, 0.25])
    )


def test_tasks_must_pair_up_and_scores_must_exist():
    with pytest.raises(ValueError):
        probability_of_improvement(np.ones((3, 2)), np.ones((3, 3)))
    with pytest.raises(ValueError):
        as_tasks([np.array([])])


def test_the_performance_profile_falls_from_one_to_zero_inside_its_bands():
    scores = np.random.default_rng(8).uniform(size=(10, 5))
    taus = statistics.profile_taus([scores])
    profile = performance_profile(scores, taus)
    assert profile.fraction[0] == 1.0 and profile.fraction[-1] == 0.0
    assert np.all(np.diff(profile.fraction) <= 0)
    assert np.all(profile.low <= profile.fraction + 1e-12) and np.all(
        profile.fraction <= profile.high + 1e-12
    )
    assert profile.fraction[50] == pytest.approx(np.mean(scores > taus[50]))
    assert performance_profile(scores, taus).high.tolist() == profile.high.tolist()


# --------------------------------------------------------------------------- the report


def small_table(source: Path, methods: tuple[str, ...], n_traj: tuple[int, ...], runs: int) -> pd.DataFrame:
    rows = pd.read_csv(source)
    keep = rows["method"].isin(methods) & rows["n_traj"].isin(n_traj) & (rows["run"] < runs)
    return rows[keep]


def write_table(root: Path, experiment: str, rows: pd.DataFrame) -> Path:
    path = root / experiment / "cartpole" / "results.csv"
    path.parent.mkdir(parents=True)
    rows.to_csv(path, index=False)
    write_schema(path.parent)
    return path


@pytest.fixture(scope="module")
def figure3_report(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    rows = small_table(RESULTS / "figure3" / "cartpole" / "results.csv", ("bc", "edm", "icil"), (1, 5), 6)
    reference = rows[rows["method"] == "bc"].assign(method="causal-only", normalized_return=5.0)
    law = rows[rows["env"] == "test"].assign(env="test-inside")
    table = write_table(root, "figure3", pd.concat([rows, reference, law], ignore_index=True))
    written = report_directory(root)
    return table.parent, written, (table.parent / "report.md").read_text()


def test_the_report_gives_iqm_and_the_probability_of_improvement(figure3_report):
    folder, _, report = figure3_report
    assert "## Figure 3: cartpole, IQM and probability of improvement" in report
    assert "### test\n" in report and "### test-inside\n" in report
    assert "| method | 1 | 5 | all N |" in report
    rows = pd.read_csv(folder / "results.csv")
    icil = rows[(rows["method"] == "icil") & (rows["env"] == "test") & (rows["n_traj"] == 5)]
    interval = interval_estimate([icil.sort_values("run")["normalized_return"].to_numpy()])
    assert f"{interval.point:.3f} [{interval.low:.3f}, {interval.high:.3f}]" in report
    assert "- ICIL vs EDM: P(ICIL > EDM) = " in report and "- ICIL vs BC: P(ICIL > BC) = " in report
    assert any(word in report for word in ("ICIL better", "ICIL worse", "not distinguishable"))


def test_a_reference_row_is_tabled_but_never_the_baseline_to_beat(figure3_report):
    _, _, report = figure3_report
    assert "| Causal only (reference) | 5.000 [5.000, 5.000] |" in report
    assert "vs Causal only" not in report
    assert (
        "Best baseline by IQM over all N: EDM." in report or "Best baseline by IQM over all N: BC." in report
    )
    best = [line for line in report.splitlines() if line.startswith(("| 1 |", "| 5 |"))]
    assert best and not any("reference" in line for line in best)  # nor in the mean ± s.e. comparison


def test_the_report_writes_the_profile_and_iqm_figures(figure3_report):
    folder, written, _ = figure3_report
    for name in ("profile_cartpole_test.png", "iqm_cartpole_test.png", "profile_cartpole_test-inside.png"):
        assert folder / name in written and (folder / name).stat().st_size > 10_000


def test_the_report_is_the_same_byte_for_byte_when_drawn_again(figure3_report):
    folder, _, report = figure3_report
    report_directory(folder.parent.parent)
    assert (folder / "report.md").read_text() == report


def test_a_selected_table_gets_a_section_per_selection_and_environment(tmp_path):
    source = RESULTS / "figure3-selected" / "cartpole" / "results.csv"
    write_table(tmp_path, "figure3-selected", small_table(source, ("bc", "icil"), (1, 5), 4))
    folder = tmp_path / "figure3-selected" / "cartpole"
    written = {path.name for path in report_directory(tmp_path)}
    report = (folder / "report.md").read_text()
    for title in ("(selected by train-domain validation)", "(test-env oracle, upper bound)"):
        assert f"## Figure 3: cartpole {title}, IQM and probability of improvement" in report
    assert report.count("### train0\n") == 2 and report.count("### test\n") == 2
    assert {"profile_cartpole_test_train-val.png", "profile_cartpole_test_oracle.png"} <= written
