"""The one interface of a benchmark suite, and the registry that builds any suite by name.

A suite is a frozen description (a control task with spurious copies, BeamRider through turned
cameras, the ICU hospitals) that knows its environments, makes its expert's demonstrations,
normalizes returns and describes itself for manifests and policies. ``make_suite`` builds one from
a name and options (a grid's ``suite_options``, a CLI's flags), ``suite_from_json`` from a stored
description; both refuse an unknown name or option in one line.
"""

from __future__ import annotations

import inspect
import json
from collections.abc import Mapping
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from icil.data.frames import FrameTransitions
from icil.data.transitions import Transitions
from icil.errors import IcilError
from icil.suites.clinical import SUITE_NAME as CLINICAL_SUITE
from icil.suites.clinical import clinical_suite_from_json, get_clinical_suite
from icil.suites.control import TASKS, get_suite
from icil.suites.control import suite_from_json as control_suite_from_json
from icil.suites.pixels import CAMERAS, PIXEL_TASKS, PixelSuite


@runtime_checkable
class Suite(Protocol):
    """What every suite offers (``ControlSuite``, ``PixelSuite``, ``ClinicalSuite``)."""

    name: str
    family: ClassVar[str]
    """``control``, ``pixels`` or ``clinical``."""

    @property
    def n_actions(self) -> int: ...

    @property
    def env_names(self) -> tuple[str, ...]:
        """Every environment a policy can be scored in: the training ones, then the test ones."""
        ...

    @property
    def train_env_names(self) -> tuple[str, ...]:
        """The environments the demonstrations come from (env ids 0, 1, ...)."""
        ...

    @property
    def test_env_names(self) -> tuple[str, ...]:
        """The held-out environments, never seen in training nor used to select."""
        ...

    def demonstrations(self, n_traj: int, seed: int) -> Transitions | FrameTransitions:
        """``n_traj`` expert trajectories (games, stays) per training environment; the same seed
        gives the same data."""
        ...

    def normalize(self, returns: np.ndarray | float) -> np.ndarray | float:
        """``(R - R_random) / (R_expert - R_random)``; refused by a suite scored without returns."""
        ...

    def to_json(self) -> dict[str, Any]:
        """The description stored in manifests and policies (read back by ``suite_from_json``)."""
        ...


SUITE_FAMILIES: dict[str, str] = {
    **dict.fromkeys(TASKS, "control"),
    **dict.fromkeys(PIXEL_TASKS, "pixels"),
    CLINICAL_SUITE: "clinical",
}
"""Every suite name and its family."""

CONTROL_OPTIONS = (
    "include_id, stride, protocol, test_factors, noise_std, copied, train_factors, test_laws and columns"
)


def suite_family(name: str) -> str:
    """The family of the suite called ``name``, or an error listing the suites."""
    if name not in SUITE_FAMILIES:
        raise IcilError(f"unknown suite '{name}'; choose one of: {', '.join(SUITE_FAMILIES)}")
    return SUITE_FAMILIES[name]


def make_suite(name: str, **options: Any) -> Suite:
    """The suite called ``name`` with ``options``: a control suite's ``n_spurious`` and spurious-
    feature options (``icil.suites.control.get_suite``), the pixel suite's ``max_steps``, the
    clinical suite's cohort options (``icil.suites.clinical.get_clinical_suite``)."""
    family = suite_family(name)
    if family == "control":
        return _control_suite(name, options)
    if family == "pixels":
        unknown = sorted(set(options) - {"max_steps"})
        if unknown:
            raise IcilError(f"suite {name}: unknown suite option(s) {unknown}; a pixel suite takes max_steps")
        return PixelSuite(name, **options)
    return get_clinical_suite(**options)


def _control_suite(name: str, options: Mapping[str, Any]) -> Suite:
    parameters = inspect.signature(get_suite).parameters
    unknown = sorted(set(options) - (set(parameters) - {"name"}))
    if unknown:
        raise IcilError(
            f"suite {name}: unknown suite option(s) {unknown}; a control suite takes n_spurious, {CONTROL_OPTIONS}"
        )
    for key, value in options.items():  # a list where one value belongs fails in the suite's comparisons
        takes_list = "Sequence" in str(parameters[key].annotation)
        if isinstance(value, list | tuple | dict) and not takes_list:
            raise IcilError(f"suite {name}: suite option '{key}' takes one value, got {json.dumps(value)}")
    return get_suite(name, **options)


def suite_from_json(values: Mapping[str, Any]) -> Suite:
    """The suite a stored description (``Suite.to_json``) describes."""
    name = values.get("name")
    family = suite_family(str(name))
    if family == "control":
        return control_suite_from_json(dict(values))
    if family == "clinical":
        return clinical_suite_from_json(dict(values))
    cameras = values.get("cameras", CAMERAS)
    if dict(cameras) != CAMERAS:
        raise IcilError(f"suite description {dict(values)} has cameras {cameras}; suite {name} has {CAMERAS}")
    return make_suite(str(name), **{k: v for k, v in values.items() if k not in ("name", "cameras")})
