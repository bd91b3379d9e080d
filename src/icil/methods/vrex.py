"""V-REx (Krueger et al., "Out-of-Distribution Generalization via Risk Extrapolation", ICML 2021)
as DomainBed implements it (``facebookresearch/DomainBed``, ``algorithms.VREx``).

For training environments e with imitation risks R_e, V-REx minimises the mean risk plus the
variance of the risks across environments:

    L = 1/E sum_e R_e  +  beta_t * 1/E sum_e (R_e - 1/E sum_e' R_e')^2

(the population variance, 1/E, as DomainBed's ``((losses - mean) ** 2).mean()``), over the
environments present in the batch. DomainBed's schedule: ``beta_t = 1`` while
``step < vrex_anneal_steps``, ``vrex_penalty_weight`` afterwards. Unlike IRM-v1 here, the loss is
*not* divided by max(beta_t, 1): DomainBed's V-REx does not rescale it. DomainBed also resets Adam
at the switch; this implementation does not (the whole training state is vmapped over runs and
scanned over updates, where a reset would be a discontinuity in it; IRM-v1 here does not reset
either). Defaults are DomainBed's: ``vrex_lambda`` 1e1 and ``vrex_penalty_anneal_iters`` 500.

``VREx`` is mixed in before a ``NetworkPolicy`` method (``class BCVREx(VREx, BC)``): through
``icil.methods.irm.EnvRiskObjective`` it balances the batches across environments and answers the
one ``imitation_loss`` hook with this objective over the method's per-environment risks R_e (CE_e for
BC), adding the method's regulariser, if any, unscaled.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax

from icil.errors import IcilError
from icil.methods import irm
from icil.methods.bc import BC, BCConfig
from icil.methods.method import MethodConfig, Metrics
from icil.methods.train_state import ImitationRisk


@dataclass(frozen=True)
class VRExConfig(MethodConfig):
    """V-REx hyperparameters (DomainBed's defaults: weight 10 from update 500)."""

    vrex_penalty_weight: float = 10.0
    vrex_anneal_steps: int = 500

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 <= self.vrex_penalty_weight < float("inf"):
            raise IcilError(
                f"config field 'vrex_penalty_weight' must be a non-negative finite number, "
                f"got {self.vrex_penalty_weight}"
            )
        if self.vrex_anneal_steps < 0:
            raise IcilError(
                f"config field 'vrex_anneal_steps' must be non-negative, got {self.vrex_anneal_steps}"
            )


def risk_variance(risks: jax.Array, masks: jax.Array) -> jax.Array:
    """Var_e(R_e) = 1/E sum_e (R_e - 1/E sum_e' R_e')^2 over the environments present."""
    mean = irm.mean_over_envs(risks, masks)
    return irm.mean_over_envs((risks - mean) ** 2, masks)


def vrex_loss(risks: jax.Array, masks: jax.Array, weight: jax.Array) -> tuple[jax.Array, Metrics]:
    """L = 1/E sum_e R_e + beta_t Var_e(R_e), not rescaled, from per-environment risks ``(E,)``."""
    variance = risk_variance(risks, masks)
    return irm.mean_over_envs(risks, masks) + weight * variance, {
        "vrex_penalty": variance,
        "vrex_weight": weight,
    }


class VREx(irm.EnvRiskObjective):
    """The V-REx variant of the ``NetworkPolicy`` method it is mixed in before: batches balanced
    across training environments, and the mean risk plus beta_t times the risks' variance."""

    config: VRExConfig

    def env_objective(
        self, risks: jax.Array, masks: jax.Array, risk: ImitationRisk, step: jax.Array, carry: Any
    ) -> tuple[jax.Array, Metrics, Any]:
        """L = 1/E sum_e R_e + beta_t Var_e(R_e), over the environments present."""
        weight = irm.penalty_weight_at(step, self.config.vrex_penalty_weight, self.config.vrex_anneal_steps)
        return (*vrex_loss(risks, masks, weight), carry)


@dataclass(frozen=True)
class BCVRExConfig(BCConfig, VRExConfig):
    """BC-VREx: BC's hyperparameters plus V-REx's (weight 10 after 500 updates)."""


class BCVREx(VREx, BC):
    """Behaviour cloning on the V-REx objective over CE_e, batches balanced across environments."""

    name = "bc-vrex"
    Config = BCVRExConfig
