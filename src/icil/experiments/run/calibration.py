"""Calibration of table 2's spurious features, and the pre-registered choice of the headline variant.

The paper's sentence on how the ICU spurious features are drawn reads several ways (see
``icil.suites.clinical``). ``icil reproduce table2-calibration`` runs BC and the reference rows
(``covariates-only``, ``spurious-only``, the clinicians) on each variant (mechanism x k); this module
reads those tables, applies ``RULE`` and writes, beside them:

- ``calibration.md``: variant x row x hospital, mean ± std of AUC, ACC and APR over runs;
- ``rule.md``: the rule, then each variant's conditions and the choice;
- ``choice.json``: the same as data; ``table2.toml`` reads its variant from it (``variant_from``).

The rule, its earlier version and why it was amended are in ``icil.experiments.spec.variant_rule``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from icil.errors import IcilError
from icil.experiments.results.results_table import read_results
from icil.experiments.spec.variant_rule import (
    AMENDMENT,
    HELD_OUT,
    ROWS,
    RULE,
    RULE_V1,
    TRAIN,
    Choice,
    Variant,
    VariantRule,
    choose_variant,
    fmt_mean,
)
from icil.io import atomic_write, resolve_inside

CALIBRATION = "table2-calibration"
CHOICE_FILE = "choice.json"
RULE_FILE = "rule.md"
REPORT_FILE = "calibration.md"
METRICS = ("auc", "acc", "apr")


# --------------------------------------------------------------------------- the tables


def load_calibration(root: Path) -> tuple[pd.DataFrame, dict[str, Variant]]:
    """Every variant table under ``root`` (``OUT/table2/calibration``: ``<variant>-k<k>/<suite>/``),
    as one frame with ``variant`` and ``role`` columns, and each variant's description (from the
    ``configs.json`` beside its table)."""
    from icil.suites.clinical import get_clinical_suite

    tables = sorted(Path(root).glob("*/*/results.csv"))
    if not tables:
        raise IcilError(
            f"{root}: no calibration tables (<variant>-k<k>/<suite>/results.csv); run 'icil reproduce {CALIBRATION}'"
        )
    frames, variants = [], {}
    for table in tables:
        label = table.parent.parent.name
        variant, n_traj = variant_of(table, label)
        suite = get_clinical_suite(n_patients=n_traj, n_spurious=variant.n_spurious, **variant.suite_options)
        frame = read_results(table)
        role = np.where(frame["env"] == suite.test_env_name, HELD_OUT, TRAIN)
        frames.append(frame.assign(variant=label, role=role))
        variants[label] = variant
    return pd.concat(frames, ignore_index=True), variants


def variant_of(table: Path, label: str) -> tuple[Variant, int]:
    """The variant of one table, from the cells in its ``configs.json`` (all of them must agree)."""
    path = table.with_name("configs.json")
    if not path.is_file():
        raise IcilError(f"{path}: not found; a calibration table needs the configs.json written beside it")
    try:
        configs = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise IcilError(f"{path}: not a readable configs file ({error})") from None
    described = {
        json.dumps(
            [
                c["cell"].get("variant", ""),
                c["cell"]["n_spurious"],
                c["cell"]["n_traj"],
                c["cell"].get("suite_options", []),
            ]
        )
        for c in configs.values()
        if isinstance(c, dict) and "cell" in c
    }
    if len(described) != 1:
        raise IcilError(
            f"{path}: expected the cells of one variant, found {len(described) or 'no'} descriptions"
        )
    name, n_spurious, n_traj, options = json.loads(described.pop())
    return Variant(label, name, int(n_spurious), {k: v for k, v in options}), int(n_traj)


# --------------------------------------------------------------------------- writing


def write_calibration(
    root: Path, rule: VariantRule = RULE, earlier: tuple[VariantRule, ...] = (RULE_V1,)
) -> list[Path]:
    """Read the calibration tables under ``root``, choose under ``rule``, and write
    ``calibration.md``, ``rule.md`` and ``choice.json`` there (each with the outcome under the
    ``earlier`` versions of the rule too); returns the files written."""
    root = Path(root)
    frame, variants = load_calibration(root)
    choice = choose_variant(frame, rule)
    history = [(old, choose_variant(frame, old)) for old in earlier]
    content = choice_json(choice, variants, rule)
    content["earlier_rules"] = [
        {**choice_json(old_choice, variants, old), "amended": AMENDMENT} for old, old_choice in history
    ]
    written = []
    for name, text in (
        (REPORT_FILE, "\n".join(calibration_table(frame, variants)) + "\n"),
        (RULE_FILE, "\n".join(rule_report(choice, rule, history)) + "\n"),
        (CHOICE_FILE, json.dumps(content, indent=2, default=_json_number) + "\n"),
    ):
        atomic_write(root / name, text.encode())
        written.append(root / name)
    return written


def _json_number(value: Any) -> Any:
    if isinstance(value, np.integer | np.floating):
        return value.item()
    raise TypeError(f"not JSON: {value!r}")


def calibration_table(frame: pd.DataFrame, variants: dict[str, Variant]) -> list[str]:
    """Markdown: variant x row x hospital, mean ± std over runs of AUC, ACC and APR."""
    ok = frame[frame["status"] == "ok"]
    lines = [
        "# Table 2 calibration: spurious-feature variants",
        "",
        "Mean ± std over runs. `covariates-only` is BC without the spurious columns, `spurious-only` BC on",
        "them alone, `clinician` the clinicians' own probabilities (held-out hospital only).",
        "",
        "| variant | mechanism | k | row | hospital | runs | AUC | ACC | APR |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    order = {m: i for i, m in enumerate(ROWS)}
    for label in sorted(variants):
        part = ok[ok["variant"] == label]
        variant = variants[label]
        mechanism = variant.suite_options.get("spurious_mechanism", "complement")
        methods = sorted(set(part["method"]), key=lambda m: (order.get(m, len(order)), m))
        envs = sorted(
            set(part["env"]), key=lambda e: (part.loc[part["env"] == e, "role"].iloc[0] != HELD_OUT, e)
        )
        for method in methods:
            for env in envs:
                rows = part[(part["method"] == method) & (part["env"] == env)]
                if rows.empty:
                    continue
                role = " (held out)" if rows["role"].iloc[0] == HELD_OUT else ""
                cells = [f"{rows[m].mean():.3f} ± {np.nan_to_num(rows[m].std()):.3f}" for m in METRICS]
                lines.append(
                    f"| {label} | {mechanism} | {variant.n_spurious} | {method} | {env}{role} | "
                    f"{rows['run'].nunique()} | " + " | ".join(cells) + " |"
                )
    failed = frame[frame["status"] != "ok"]
    if not failed.empty:
        lines += ["", f"Failed cells: {', '.join(sorted(set(failed['variant'] + ' ' + failed['method'])))}"]
    return lines


def rule_report(
    choice: Choice, rule: VariantRule = RULE, earlier: Sequence[tuple[VariantRule, Choice]] = ()
) -> list[str]:
    """``rule.md``: the pre-registered rule, each variant's conditions and the choice, then each
    earlier version of the rule with its outcome and why it was amended."""
    lines = [
        "# Table 2: the pre-registered choice of the headline variant",
        "",
        f"## Rule (version {rule.version})",
        "",
        *rule.text(),
        "",
        "## Outcome",
        "",
        *_outcome(choice),
    ]
    for old, old_choice in earlier:
        lines += [
            f"## Version {old.version} of the rule, and why it was amended",
            "",
            *old.text(),
            "",
            AMENDMENT,
            "",
            f"### Outcome under version {old.version}",
            "",
            *_outcome(old_choice),
        ]
    return lines


def _outcome(choice: Choice) -> list[str]:
    lines = [
        "| variant | clinicians held-out AUC | covariates-only held-out AUC | BC held-out AUC | gap "
        "| spurious-only train AUC | covariates-only train AUC | 1 | 2 | 3 | qualifies |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for check in choice.checks:
        v = check.values
        marks = ["yes" if c.passed else "no" for c in check.conditions]
        lines.append(
            f"| {check.label} | {fmt_mean(v['clinician_heldout_auc'])} | "
            f"{fmt_mean(v['covariates_heldout_auc'])} | {fmt_mean(v['bc_heldout_auc'])} | "
            f"{fmt_mean(v['bc_gap'])} | {fmt_mean(v['spurious_train_auc'])} | "
            f"{fmt_mean(v['covariates_train_auc'])} | "
            + " | ".join(marks)
            + f" | {'yes' if check.qualifies else 'no'} |"
        )
    verdict = f"**Chosen: {choice.chosen}.**" if choice.chosen else "**No variant qualifies.**"
    return [*lines, "", verdict, "", choice.reason, ""]


def choice_json(choice: Choice, variants: dict[str, Variant], rule: Any = RULE) -> dict[str, Any]:
    """``choice.json``: the rule (a dataclass: table 2's ``VariantRule``, a control suite's
    ``ControlRule``), the chosen variant (None when none qualifies) and every check."""

    def finite(values: dict[str, float]) -> dict[str, float | None]:
        return {k: (round(v, 6) if math.isfinite(v) else None) for k, v in values.items()}

    return {
        "rule": asdict(rule),
        "chosen": asdict(variants[choice.chosen]) if choice.chosen else None,
        "reason": choice.reason,
        "variants": [
            {
                **(asdict(variants[c.label]) if c.label in variants else {"label": c.label}),
                "values": finite(c.values),
                "conditions": [asdict(x) for x in c.conditions],
                "qualifies": c.qualifies,
            }
            for c in choice.checks
        ],
    }


def read_choice(path: Path) -> tuple[str, int, dict[str, Any]]:
    """The chosen variant's name, k and suite options from a ``choice.json``; refused in one line
    where the file is missing or no variant qualified."""
    path = Path(path)
    if not path.is_file():
        raise IcilError(
            f"{path}: not found; the grid takes its variant from the calibration's choice: run "
            f"'icil reproduce {CALIBRATION}' (table 2; or 'icil reproduce table2-paper') or 'icil reproduce "
            "calibration --suite S' (a control suite) into the same --out first"
        )
    try:
        content = json.loads(path.read_text(encoding="utf-8"))
        chosen = content["chosen"]
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as error:
        raise IcilError(f"{path}: not a readable choice file ({error!r})") from None
    if chosen is None:
        reason = str(content.get("reason", "")).removeprefix("no variant qualifies: ")
        raise IcilError(
            f"{path}: no calibration variant qualifies under the pre-registered rule ({reason}); there is "
            "no calibrated variant: see rule.md beside it"
        )
    try:
        return str(chosen["name"]), int(chosen["n_spurious"]), dict(chosen["suite_options"])
    except (KeyError, TypeError, ValueError) as error:
        raise IcilError(
            f"{path}: the chosen variant lacks {error} (name, n_spurious, suite_options)"
        ) from None


def choice_reader(results: Path) -> Callable[[str], tuple[str, int, dict[str, Any]]]:
    """What ``load_grid`` reads a grid's ``variant_from`` with: the chosen variant of the choice file
    at that path inside the results root ``results``."""
    return lambda source: read_choice(resolve_inside(results, source))


def read_choice_line(path: Path) -> str:
    """One line for the terminal: the chosen variant and why, or why none qualifies."""
    content = json.loads(Path(path).read_text(encoding="utf-8"))
    chosen = content.get("chosen")
    head = f"table 2 variant: {chosen['label']}" if chosen else "table 2 variant: none"
    return f"{head} ({content.get('reason', '')}); written to {path}"
