"""The decomposition report: how much each control suite's spurious features hurt BC, and so whether
the suite can tell an invariant method from a non-invariant one at all.

For each suite, BC, EDM, ICIL and ICIL ``quirks="official"`` are trained with the paper's configs
and evaluated in training environment 0 and the test environment, in four variants of the suite:
with and without the environment-identifier feature, and with the paper's test factors
``m ~ U(-1, 1)^3`` or the official code's eigenvector mixing matrix (``test_factors="eigenvectors"``;
the identifier stays 2 so that one thing changes at a time).

The *spurious damage* of a variant is BC's train0 return minus its test return (normalized, paired
over runs). A method can only show that it repairs what the spurious features break where there is
damage to repair: where BC loses less than ``DAMAGE_THRESHOLD`` (or less than two standard errors),
the report says the variant cannot tell methods apart.

Each (suite, variant, method) cell is one file under ``OUT/cells/``, written when the cell is done,
so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from icil.errors import IcilError
from icil.io import atomic_write, check_output_directory, output_lock, resolve_inside, write_csv
from icil.suites.control import ControlSuite, get_suite

SUITES = ("cartpole", "acrobot", "lunarlander")
METHODS: dict[str, tuple[str, dict[str, Any]]] = {
    "bc": ("bc", {}),
    "edm": ("edm", {}),
    "icil": ("icil", {}),
    "icil-official": ("icil", {"quirks": "official"}),
}
"""Row name -> (registered method, config overrides)."""
DAMAGE_THRESHOLD = 0.1
"""Least spurious damage (normalized return BC loses from train0 to test) that leaves room to repair."""


@dataclass(frozen=True)
class Variant:
    """One reading of a suite: with or without the identifier, and which test factors."""

    include_id: bool
    test_factors: str

    @property
    def name(self) -> str:
        return f"{'id' if self.include_id else 'no-id'}_{'uniform' if self.test_factors == 'uniform' else 'eigen'}"

    def suite(self, name: str) -> ControlSuite:
        return get_suite(name, include_id=self.include_id, test_factors=self.test_factors)


VARIANTS = tuple(
    Variant(include_id, factors) for include_id in (True, False) for factors in ("uniform", "eigenvectors")
)


@dataclass(frozen=True)
class DiagnosisSettings:
    """The size of the decomposition: N demonstrations per training environment, runs, updates, episodes."""

    n_traj: int = 10
    runs: int = 10
    steps: int = 10_000
    episodes: int = 100

    def __post_init__(self) -> None:
        for name in ("n_traj", "runs", "steps", "episodes"):
            if int(getattr(self, name)) < 1:
                raise IcilError(f"diagnosis: {name} must be at least 1, got {getattr(self, name)}")

    def to_json(self) -> dict[str, int]:
        return {"n_traj": self.n_traj, "runs": self.runs, "steps": self.steps, "episodes": self.episodes}


@dataclass(frozen=True)
class DiagnosisCell:
    suite: str
    variant: Variant
    method: str

    @property
    def file_name(self) -> str:
        return f"{self.suite}_{self.variant.name}_{self.method}.csv"

    def label(self) -> str:
        return f"{self.suite} {self.variant.name} {self.method}"


def diagnosis_cells(suites: Sequence[str], methods: Sequence[str]) -> list[DiagnosisCell]:
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise IcilError(
            f"diagnosis: unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}"
        )
    for suite in suites:
        get_suite(suite)  # names the valid suites when one is not
    cells = [DiagnosisCell(s, v, m) for s in suites for v in VARIANTS for m in methods]
    # the most telling cells first, so that a run stopped early has them for every suite:
    # the paper's test factors before the official ones, BC and ICIL before the others
    first = {"bc": 0, "icil": 0}
    return sorted(cells, key=lambda c: (c.variant.test_factors != "uniform", first.get(c.method, 1)))


def run_cell(cell: DiagnosisCell, settings: DiagnosisSettings) -> pd.DataFrame:
    """Train ``cell``'s method on ``settings.runs`` runs of its variant and roll it out in train0 and test."""
    from icil.engine.training import fit
    from icil.evaluation.control import evaluate_policy
    from icil.experiments.run.suites import demonstrations
    from icil.methods import build_method
    from icil.methods.method import DataSpec
    from icil.policy.trained import from_fit

    started = time.perf_counter()
    suite = cell.variant.suite(cell.suite)
    seeds = list(range(settings.runs))
    datasets = [demonstrations(suite, settings.n_traj, run) for run in seeds]
    method, overrides = METHODS[cell.method]
    learner = build_method(method, DataSpec.of(datasets[0]), {"steps": settings.steps, **overrides})
    result = fit(learner, datasets, seeds)
    train_s = time.perf_counter() - started
    policy = from_fit(learner, result.state, tuple(seeds), {"suite": suite.to_json()})
    rows = evaluate_policy(policy, suite, envs=("train0", "test"), episodes=settings.episodes)
    rows = rows.drop(columns=["factors"])
    rows.insert(0, "method", cell.method)
    rows.insert(0, "test_factors", cell.variant.test_factors)
    rows.insert(0, "include_id", cell.variant.include_id)
    rows.insert(0, "variant", cell.variant.name)
    rows.insert(0, "suite", cell.suite)
    rows["train_s"] = round(train_s, 2)
    rows["wall_s"] = round(time.perf_counter() - started, 2)
    return rows


def run_diagnosis(
    out: Path,
    suites: Sequence[str] = SUITES,
    methods: Sequence[str] = tuple(METHODS),
    settings: DiagnosisSettings | None = None,
    on_cell: Callable[[DiagnosisCell, list[dict[str, Any]], int, int], None] | None = None,
    wait: bool = False,
) -> pd.DataFrame:
    """Run every missing cell into ``out/cells/``, then write ``results.csv``, the table and figure."""
    settings = settings or DiagnosisSettings()
    cells = diagnosis_cells(suites, methods)
    out = check_output_directory(Path(out))
    out.mkdir(parents=True, exist_ok=True)
    with output_lock(out, wait=wait):
        _check_settings(out, settings)
        cell_dir = resolve_inside(out, "cells")
        cell_dir.mkdir(exist_ok=True)
        for done, cell in enumerate(cells):
            target = resolve_inside(cell_dir, cell.file_name)
            rows: list[dict[str, Any]] = []  # none for a cell finished by an earlier run
            if not target.exists():
                frame = run_cell(cell, settings)
                write_csv(frame, target)
                rows = [{**r, "status": "ok"} for r in frame.to_dict("records")]
            if on_cell is not None:
                on_cell(cell, rows, done + 1, len(cells))
        results = read_cells(cell_dir)
        write_csv(results, resolve_inside(out, "results.csv"))
        write_report(out, results, settings)
    return results


def _check_settings(out: Path, settings: DiagnosisSettings) -> None:
    """Cells of one folder share their settings: resuming with others would mix two experiments."""
    file = resolve_inside(out, "settings.json")
    if file.exists():
        stored = json.loads(file.read_text())
        if stored != settings.to_json():
            raise IcilError(
                f"{file} records settings {stored}, not {settings.to_json()}: "
                "resume with the same settings or choose another --out"
            )
        return
    atomic_write(file, (json.dumps(settings.to_json(), indent=2) + "\n").encode())


def read_cells(cell_dir: Path) -> pd.DataFrame:
    frames = []
    for file in sorted(cell_dir.glob("*.csv")):
        try:
            frames.append(pd.read_csv(file))
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as error:
            raise IcilError(
                f"{file} is not a readable cell table ({error}); delete it to run the cell again"
            ) from None
    if not frames:
        raise IcilError(f"{cell_dir} holds no finished cells")
    results = pd.concat(frames, ignore_index=True)
    order = {
        "suite": {name: i for i, name in enumerate(SUITES)},
        "variant": {v.name: i for i, v in enumerate(VARIANTS)},
        "method": {name: i for i, name in enumerate(METHODS)},
    }
    rank = results[list(order)].apply(
        lambda column: column.map(order[column.name]).fillna(len(order[column.name]))
    )
    return results.iloc[np.lexsort([results["run"], *reversed([rank[c] for c in order])])].reset_index(
        drop=True
    )


def decomposition(results: pd.DataFrame) -> pd.DataFrame:
    """Mean normalized return per (suite, variant, method, env), with the standard error over runs."""
    grouped = results.groupby(["suite", "variant", "method", "env"], sort=False)["normalized_return"]
    table = grouped.agg(["mean", "std", "count"]).reset_index()
    table["sem"] = table["std"] / np.sqrt(table["count"])
    return table


def spurious_damage(results: pd.DataFrame) -> pd.DataFrame:
    """Per (suite, variant): BC's paired train0 - test gap, whether it leaves room to repair, and each
    method's test return and paired gap to BC."""
    rows = []
    for (suite, variant), part in results.groupby(["suite", "variant"], sort=False):
        wide = part.pivot_table(index=["method", "run"], columns="env", values="normalized_return")
        if "bc" not in wide.index.get_level_values("method"):
            continue
        bc = wide.loc["bc"]
        gap = bc["train0"] - bc["test"]
        sem = float(gap.std(ddof=1) / np.sqrt(len(gap))) if len(gap) > 1 else float("nan")
        damage = float(gap.mean())
        row: dict[str, Any] = {
            "suite": suite,
            "variant": variant,
            "bc_train0": float(bc["train0"].mean()),
            "bc_test": float(bc["test"].mean()),
            "damage": damage,
            "damage_sem": sem,
            "can_tell_apart": bool(damage >= DAMAGE_THRESHOLD and damage > 2 * sem),
        }
        for method in wide.index.get_level_values("method").unique():
            if method == "bc":
                continue
            paired = (wide.loc[method]["test"] - bc["test"]).dropna()
            row[f"{method}_test"] = float(wide.loc[method]["test"].mean())
            row[f"{method}_minus_bc"] = float(paired.mean())
            row[f"{method}_minus_bc_sem"] = (
                float(paired.std(ddof=1) / np.sqrt(len(paired))) if len(paired) > 1 else float("nan")
            )
        rows.append(row)
    return pd.DataFrame(rows)


def write_report(out: Path, results: pd.DataFrame, settings: DiagnosisSettings) -> None:
    damage = spurious_damage(results)
    write_csv(damage, resolve_inside(out, "damage.csv"))
    write_csv(decomposition(results), resolve_inside(out, "decomposition.csv"))
    atomic_write(resolve_inside(out, "report.md"), report_text(results, damage, settings).encode())
    draw_figure(results, resolve_inside(out, "decomposition.png"))


def report_text(results: pd.DataFrame, damage: pd.DataFrame, settings: DiagnosisSettings) -> str:
    table = decomposition(results)
    methods = [m for m in METHODS if m in set(table["method"])]
    lines = [
        "# Decomposition of figure 3: spurious damage per suite",
        "",
        f"N = {settings.n_traj} trajectories per training environment, {settings.runs} runs, "
        f"{settings.steps} updates, {settings.episodes} episodes per environment; paper configs. "
        "Normalized return, mean ± s.e. over runs, train0 / test.",
        "",
        "| suite | variant | " + " | ".join(methods) + " |",
        "|---|---|" + "---|" * len(methods),
    ]
    for (suite, variant), part in table.groupby(["suite", "variant"], sort=False):
        cells = []
        for method in methods:
            scores = part[part["method"] == method].set_index("env")
            cells.append(
                " / ".join(
                    f"{scores.loc[e, 'mean']:.2f}±{scores.loc[e, 'sem']:.2f}" if e in scores.index else "-"
                    for e in ("train0", "test")
                )
            )
        lines.append(f"| {suite} | {variant} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Spurious damage = BC train0 - BC test (paired over runs). A variant can tell methods apart when "
        f"the damage is at least {DAMAGE_THRESHOLD} and more than two standard errors.",
        "",
        "| suite | variant | BC train0 | BC test | damage | can tell apart | ICIL - BC (test) |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in damage.to_dict("records"):
        icil_gap = (
            f"{row['icil_minus_bc']:+.2f}±{row['icil_minus_bc_sem']:.2f}" if "icil_minus_bc" in row else "-"
        )
        lines.append(
            f"| {row['suite']} | {row['variant']} | {row['bc_train0']:.2f} | {row['bc_test']:.2f} | "
            f"{row['damage']:+.2f}±{row['damage_sem']:.2f} | {'yes' if row['can_tell_apart'] else 'no'} | {icil_gap} |"
        )
    lines += ["", *verdicts(damage)]
    return "\n".join(lines) + "\n"


def verdicts(damage: pd.DataFrame) -> list[str]:
    """One sentence per suite: in which variants its spurious features leave BC something to repair."""
    lines = []
    for suite, part in damage.groupby("suite", sort=False):
        telling = part.loc[part["can_tell_apart"], "variant"].tolist()
        if telling:
            lines.append(
                f"- **{suite}** can tell methods apart in {len(telling)} of {len(part)} variants "
                f"({', '.join(telling)}): BC loses up to {part['damage'].max():.2f} from train0 to test."
            )
        else:
            lines.append(
                f"- **{suite}** cannot tell methods apart in any variant: BC loses at most "
                f"{part['damage'].max():.2f} from train0 to test, so no method has anything to repair."
            )
    return lines


def draw_figure(results: pd.DataFrame, path: Path) -> None:
    """One panel per suite: test return of each method per variant, BC's train0 return as a marker."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = decomposition(results)
    suites = list(dict.fromkeys(table["suite"]))
    methods = [m for m in METHODS if m in set(table["method"])]
    variants = [v.name for v in VARIANTS if v.name in set(table["variant"])]
    figure, axes = plt.subplots(1, len(suites), figsize=(4.5 * len(suites), 3.6), squeeze=False)
    width = 0.8 / max(len(methods), 1)
    for axis, suite in zip(axes[0], suites, strict=True):
        part = table[(table["suite"] == suite) & (table["env"] == "test")]
        for index, method in enumerate(methods):
            scores = part[part["method"] == method].set_index("variant").reindex(variants)
            x = np.arange(len(variants)) + (index - (len(methods) - 1) / 2) * width
            axis.bar(x, scores["mean"], width, yerr=scores["sem"], label=method, capsize=2)
        train = table[(table["suite"] == suite) & (table["env"] == "train0") & (table["method"] == "bc")]
        train = train.set_index("variant").reindex(variants)
        axis.scatter(
            np.arange(len(variants)),
            train["mean"],
            marker="_",
            s=600,
            color="black",
            label="BC train0",
            zorder=3,
        )
        axis.set_xticks(np.arange(len(variants)), variants, rotation=20)
        axis.set_title(suite)
        axis.set_ylabel("normalized test return")
        axis.axhline(0, color="grey", linewidth=0.5)
    axes[0][-1].legend(fontsize=7, loc="lower right")
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120)
    plt.close(figure)
    atomic_write(path, buffer.getvalue())
