"""``TableSummary``: what the table loader read and built, as JSON for the dataset's manifest and as
lines for the console."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class TableSummary:
    """What the loader read and built; nothing is excluded, so ``rows`` adds up to ``n_rows``."""

    source: str
    n_rows: int
    history: int
    covariates: tuple[str, ...]
    current_covariates: tuple[str, ...]
    n_actions: int
    n_actions_inferred: bool
    train_sites: tuple[str, ...]
    test_site: str | None
    stays: dict[str, int]
    rows: dict[str, int]
    action_counts: dict[str, list[int]]
    forward_filled: dict[str, int] = field(default_factory=dict)
    stays_with_hour_gaps: int = 0
    renumbered_stays: bool = False

    @property
    def obs_dim(self) -> int:
        return self.history * len(self.covariates) + len(self.current_covariates)

    def to_json(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "n_rows": self.n_rows,
            "excluded_rows": 0,
            "history": self.history,
            "covariates": list(self.covariates),
            "current_covariates": list(self.current_covariates),
            "obs_dim": self.obs_dim,
            "n_actions": self.n_actions,
            "n_actions_inferred": self.n_actions_inferred,
            "train_sites": list(self.train_sites),
            "test_site": self.test_site,
            "stays": dict(self.stays),
            "rows": dict(self.rows),
            "action_counts": {k: list(v) for k, v in self.action_counts.items()},
            "forward_filled": dict(self.forward_filled),
            "stays_with_hour_gaps": self.stays_with_hour_gaps,
            "renumbered_stays": self.renumbered_stays,
        }

    def lines(self) -> list[str]:
        """A human-readable report, one line each."""
        out = [
            f"{self.source}: {self.n_rows} rows, none excluded; "
            f"{len(self.covariates)} covariates x {self.history} hours + {len(self.current_covariates)} "
            f"current-only = {self.obs_dim} features, {self.n_actions} actions"
            + (" (inferred)" if self.n_actions_inferred else "")
        ]
        for site in (*self.train_sites, *([self.test_site] if self.test_site else [])):
            role = "test" if site == self.test_site else "train"
            out.append(
                f"  {role} site {site}: {self.stays[site]} stays, {self.rows[site]} rows, "
                f"actions {self.action_counts[site]}"
            )
        filled = {k: v for k, v in self.forward_filled.items() if v}
        if filled:
            out.append(
                f"  forward-filled {sum(filled.values())} missing covariate values in {len(filled)} columns"
            )
        if self.stays_with_hour_gaps:
            out.append(f"  {self.stays_with_hour_gaps} stays skip hours (history counts rows)")
        if self.renumbered_stays:
            out.append("  stay ids are not all integers: renumbered per site in order of appearance")
        return out
