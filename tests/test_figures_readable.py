"""The figures a person reads (issue 43, item 6), drawn from the committed CartPole results.

Learning curves: a block of panels per method with only its own metrics, the accuracies together,
a log scale where a loss spans decades, y-limits that a diverged run does not set, ICIL's energy
phase shaded below 0 on an axis of policy updates. Figure 3: per environment the IQM with its 95%
stratified-bootstrap interval as line and band (the report's numbers), the mean ± s.e. as markers,
reference rows as dashed lines.
"""

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
from matplotlib.collections import PolyCollection
from matplotlib.colors import to_hex

from icil.experiments.report import statistics
from icil.experiments.report.curve_figures import curve_figure, learning_curves
from icil.experiments.report.plotting import Layout, robust_limits
from icil.experiments.report.return_figures import returns_figure
from icil.experiments.results.results_table import read_results

RESULTS = Path(__file__).resolve().parents[1] / "results"
CALIBRATED = RESULTS / "calibrated" / "cartpole"
SELECTED = RESULTS / "figure3-selected" / "cartpole"


def committed_curves(folder: Path, methods: tuple[str, ...], n_traj: int, runs: int) -> pd.DataFrame:
    """The committed curves of ``methods`` at N = ``n_traj``, their first ``runs`` runs."""
    table = read_results(folder / "results.csv")
    rows = table[table["method"].isin(methods) & (table["n_traj"] == n_traj)]
    if "selection" in rows and "train-val" in set(rows["selection"]):
        rows = rows[rows["selection"] == "train-val"]
    curves = learning_curves(rows, folder)
    assert curves is not None, f"{folder}: no curves committed for {methods}"
    return curves[curves["run"] < runs].reset_index(drop=True)


def axes_by_title(figure: plt.Figure) -> dict[str, plt.Axes]:
    """Each panel by its title's first line (``"<METHOD> · <metric>"``)."""
    return {axis.get_title(loc="left").splitlines()[0]: axis for axis in figure.axes}


@pytest.fixture(scope="module")
def calibrated_curves() -> pd.DataFrame:
    return committed_curves(CALIBRATED, ("bc", "bc-irm", "valuedice", "icil"), 20, runs=6)


@pytest.fixture(scope="module")
def calibrated_figure(calibrated_curves):
    figure = curve_figure(calibrated_curves, "cartpole, N=20, k=3")
    yield axes_by_title(figure)
    plt.close(figure)


def test_each_method_has_a_block_of_its_own_metrics(calibrated_figure):
    titles = set(calibrated_figure)
    assert {t for t in titles if t.startswith("BC ·")} == {"BC · accuracy", "BC · loss"}
    assert {t for t in titles if t.startswith("BC-IRM ·")} == {
        f"BC-IRM · {name}" for name in ("accuracy", "loss", "ce", "irm_penalty", "risk", "penalty weight")
    }
    icil = {t.removeprefix("ICIL · ") for t in titles if t.startswith("ICIL ·")}
    assert {"accuracy", "loss_pi", "loss_dyn", "loss_mi", "loss_energy", "loss_inv"} <= icil
    assert not any(name.startswith("ebm_") for name in icil)  # logged once: given as numbers
    assert "VDICE · irm_penalty" not in titles and "BC · loss_pi" not in titles


def test_a_metric_logged_once_is_given_as_numbers(calibrated_figure, calibrated_curves):
    (numbers,) = [axis for title, axis in calibrated_figure.items() if title.startswith("ICIL · logged once")]
    text = "\n".join(t.get_text() for t in numbers.texts)
    assert "energy phase, 1000 updates:" in text
    icil = calibrated_curves[calibrated_curves["method"] == "icil"]
    median = icil["ebm_loss"].dropna().median()
    assert f"ebm_loss {median:.3g}" in text
    assert not numbers.axison


def test_icils_energy_phase_is_shaded_before_the_policy_updates(calibrated_figure, calibrated_curves):
    axis = calibrated_figure["ICIL · loss_pi"]
    x = np.concatenate([line.get_xdata() for line in axis.get_lines()])
    icil = calibrated_curves[
        (calibrated_curves["method"] == "icil") & (calibrated_curves["phase"] == "policy")
    ]
    assert x.min() == icil["step"].min() == 1000  # counted from the policy's start, not shifted by 1000
    spans = [patch for patch in axis.patches if patch.get_x() < 0]
    assert spans and spans[0].get_x() == -1000 and spans[0].get_width() == 1000
    assert "energy model" in [t.get_text() for t in axis.texts]
    assert len(calibrated_figure["BC · loss"].patches) == 0  # one phase: nothing shaded


def test_a_loss_spanning_decades_gets_a_log_scale(calibrated_figure, calibrated_curves):
    vdice = calibrated_curves[calibrated_curves["method"] == "valuedice"]["gradient_penalty"].dropna()
    assert np.log10(vdice.max() / vdice.min()) > 2  # the committed data do span decades
    assert calibrated_figure["VDICE · gradient_penalty"].get_yscale() == "log"
    assert calibrated_figure["VDICE · loss"].get_yscale() == "linear"
    assert calibrated_figure["BC · accuracy"].get_yscale() == "linear"


def test_a_diverged_run_does_not_set_the_scale(calibrated_curves):
    bc = calibrated_curves[calibrated_curves["method"] == "bc"]
    diverged = bc[bc["run"] == 0].assign(run=99)
    late = diverged["step"] > 5000
    diverged.loc[late, "loss"] = diverged.loc[late, "loss"] * 10.0 ** np.arange(1, late.sum() + 1)
    figure = curve_figure(pd.concat([bc, diverged], ignore_index=True), "cartpole, N=20, k=3")
    axis = axes_by_title(figure)["BC · loss"]
    low, high = axis.get_ylim()
    assert axis.get_yscale() == "linear"
    assert bc["loss"].min() >= low and bc["loss"].max() <= high < 2 * bc["loss"].max()
    title = axis.get_title(loc="left")
    assert "1 of 7 runs off the scale" in title
    edge = [line for line in axis.get_lines() if line.get_marker() == "^"]
    assert edge and all(np.allclose(line.get_ydata(), high) for line in edge if len(line.get_ydata()))
    plt.close(figure)


def test_robust_limits_keep_every_run_without_outliers():
    rng = np.random.default_rng(0)
    runs = rng.normal(1.0, 0.1, size=(10, 8))
    assert robust_limits(runs) == (runs.min(), runs.max())
    runs[7, 3] = 1e6
    low, high = robust_limits(runs)
    assert low == runs.min() and high < 2.0


@pytest.fixture(scope="module")
def selected_figure():
    curves = committed_curves(SELECTED, ("bc", "icil"), 20, runs=5)
    figure = curve_figure(curves, "cartpole, N=20, k=3")
    yield axes_by_title(figure)
    plt.close(figure)


def test_training_and_heldout_accuracy_share_a_panel(selected_figure):
    axis = selected_figure["BC · accuracy"]
    labels = [text.get_text() for text in axis.get_legend().get_texts()]
    assert labels == ["training batch", "training split", "held-out split"]
    assert "BC · held-out log π(a|x)" in selected_figure
    assert "BC · heldout_accuracy" not in selected_figure and "BC · train_accuracy" not in selected_figure


# --------------------------------------------------------------------------- figure 3


def ok_rows(folder: Path, methods: tuple[str, ...], n_traj: tuple[int, ...], selection: str) -> pd.DataFrame:
    table = read_results(folder / "results.csv")
    keep = table["method"].isin(methods) & table["n_traj"].isin(n_traj) & (table["selection"] == selection)
    return table[keep & (table["status"] == "ok")]


def test_figure3_draws_the_iqm_interval_as_a_band_per_environment():
    rows = ok_rows(SELECTED, ("bc", "edm", "icil"), (1, 5, 10), "train-val")
    figure = returns_figure(rows, Layout(), ["bc", "edm", "icil"], "cartpole")
    panels = {axis.get_title(loc="left"): axis for axis in figure.axes if axis.axison}
    assert set(panels) == {
        f"{env}: {name} vs ICIL"
        for env in ("test environment", "training environment 0")
        for name in ("BC", "EDM")
    }
    axis = panels["test environment: EDM vs ICIL"]
    edm = rows[(rows["method"] == "edm") & (rows["env"] == "test") & (rows["n_traj"] == 5)].sort_values("run")
    interval = statistics.interval_estimate([edm["normalized_return"].to_numpy()])
    bands = [c for c in axis.collections if isinstance(c, PolyCollection)]
    (band,) = [c for c in bands if to_hex(c.get_facecolor()[0]) != "#000000"]  # ICIL's is black
    vertices = band.get_paths()[0].vertices
    at_five = vertices[np.isclose(vertices[:, 0], 5.0)][:, 1]
    assert np.isclose(at_five.min(), interval.low) and np.isclose(at_five.max(), interval.high)
    (iqm_line,) = [line for line in axis.get_lines() if line.get_label() == "EDM"]
    assert np.isclose(iqm_line.get_ydata()[1], interval.point)
    markers = [
        line
        for line in axis.get_lines()
        if line.get_marker() == "o" and line.get_markerfacecolor() == "white"
    ]
    assert any(np.isclose(line.get_ydata(), edm["normalized_return"].mean()).any() for line in markers)
    plt.close(figure)


def test_figure3_at_one_n_gives_intervals_and_dashed_reference_lines():
    methods = ("bc", "icil", "causal-only", "spurious-only")
    rows = ok_rows(CALIBRATED, methods, (20,), "paper")
    rows = rows[rows["env"].isin(["test", "test-flip"])]
    figure = returns_figure(rows, Layout(), list(methods), "cartpole")
    panels = {axis.get_title(loc="left"): axis for axis in figure.axes if axis.axison}
    assert set(panels) == {"test environment, N = 20", "test-flip, N = 20"}
    axis = panels["test environment, N = 20"]
    assert [t.get_text() for t in axis.get_xticklabels()] == ["BC", "ICIL"]  # references are lines
    spurious = rows[(rows["method"] == "spurious-only") & (rows["env"] == "test")].sort_values("run")
    point = statistics.interval_estimate([spurious["normalized_return"].to_numpy()]).point
    dashed = [line for line in axis.get_lines() if line.get_linestyle() == "--"]
    assert any(np.allclose(line.get_ydata(), point) for line in dashed)
    icil = rows[(rows["method"] == "icil") & (rows["env"] == "test")].sort_values("run")
    interval = statistics.interval_estimate([icil["normalized_return"].to_numpy()])
    bars = [c for c in axis.collections if len(c.get_segments()) == 1]
    spans = [tuple(np.round(sorted(c.get_segments()[0][:, 1]), 9)) for c in bars]
    assert (round(interval.low, 9), round(interval.high, 9)) in spans
    plt.close(figure)
