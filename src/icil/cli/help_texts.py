"""The registries, spelled out for the help texts: importing them loads JAX (seconds) just to print
--help. tests/test_packaging.py checks that they name exactly what the registries hold."""

from __future__ import annotations

METHOD_NAMES = (
    "bc, bc-irm, rcal, rcal-irm, edm, edm-irm, valuedice, valuedice-irm, bc-vrex, bc-groupdro, bc-coral, icil"
)
"""``icil.methods.METHODS``."""
CONTROL_SUITES = "cartpole, acrobot or lunarlander"
EXPERT_TASKS = "cartpole, acrobot, lunarlander or beamrider"
"""``icil.suites.control.TASKS``; lunarlander needs the box2d extra."""
GRID_SUITES = "cartpole, acrobot, lunarlander, beamrider, icu-hospitals"
"""``icil.suites.suite.SUITE_FAMILIES``: the control suites, the pixel suite and the clinical one."""
