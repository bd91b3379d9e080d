"""GroupDRO (Sagawa et al., "Distributionally Robust Neural Networks for Group Shifts", ICLR 2020)
as DomainBed implements it (``facebookresearch/DomainBed``, ``algorithms.GroupDRO``): the training
environments are the groups.

Each run keeps one weight q_e per environment (uniform, 1/E, at the start; DomainBed starts from
ones, which is the same after its first normalisation). Each update first moves the weights
towards the environments with the larger risk on this batch by exponentiated-gradient ascent,

    q_e  <-  q_e exp(eta R_e) / sum_e' q_e' exp(eta R_e'),      R_e detached,

then minimises the weighted risk with the new weights:

    L = sum_e q_e R_e.

An environment absent from the batch keeps its weight, and the present ones share their mass; the
loss is then sum_{e present} q_e R_e / sum_{e present} q_e (with every environment present, as in
the balanced batches GroupDRO trains on, both are DomainBed's). The exponent is shifted by the
largest present eta R_e, which cancels in the normalisation and keeps exp finite. Default: DomainBed's
``groupdro_eta`` 1e-2.

The weights are training state, vmapped over runs with the rest: ``GroupDRO.initial_carry`` puts
them in ``TrainState.carry``, the hook reads them as ``carry`` and gives the new ones back in
``ImitationLoss.carry``. ``GroupDRO`` is mixed in before a ``SingleLossPolicy`` method
(``class BCGroupDRO(GroupDRO, BC)``), whose update threads the carry; through
``icil.methods.irm.EnvRiskObjective`` it balances the batches and answers ``imitation_loss``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from icil.errors import IcilError
from icil.methods import irm
from icil.methods.bc import BC, BCConfig
from icil.methods.method import MethodConfig, Metrics
from icil.methods.train_state import ImitationRisk


@dataclass(frozen=True)
class GroupDROConfig(MethodConfig):
    """GroupDRO hyperparameters (DomainBed's default step size 1e-2)."""

    groupdro_eta: float = 1e-2

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0 <= self.groupdro_eta < math.inf:
            raise IcilError(
                f"config field 'groupdro_eta' must be a non-negative finite number, got {self.groupdro_eta}"
            )


def uniform_weights(n_envs: int) -> jax.Array:
    """q_e = 1/E, the weights before the first update."""
    return jnp.full((n_envs,), 1.0 / n_envs, jnp.float32)


def groupdro_weights(weights: jax.Array, risks: jax.Array, masks: jax.Array, eta: float) -> jax.Array:
    """q_e <- q_e exp(eta R_e) / sum_e' q_e' exp(eta R_e') over the environments present, which share
    the mass 1 - sum of the absent ones' q; an absent one keeps its q_e. R_e is detached."""
    present = masks.sum(axis=1) > 0
    ascent = eta * jax.lax.stop_gradient(risks)
    shift = jnp.where(present, ascent, -jnp.inf).max()
    moved = jnp.where(present, weights * jnp.exp(ascent - shift), 0.0)
    mass = 1.0 - jnp.where(present, 0.0, weights).sum()  # exactly 1 when every environment is present
    return jnp.where(present, moved / jnp.maximum(moved.sum(), 1e-30) * mass, weights)


def groupdro_loss(weights: jax.Array, risks: jax.Array, masks: jax.Array) -> jax.Array:
    """L = sum_e q_e R_e / sum_e q_e over the environments present (sum_e q_e R_e when all are)."""
    present = masks.sum(axis=1) > 0
    kept = jnp.where(present, weights, 0.0)
    return (kept * risks).sum() / jnp.maximum(kept.sum(), 1e-30)


class GroupDRO(irm.EnvRiskObjective):
    """The GroupDRO variant of the ``SingleLossPolicy`` method it is mixed in before: batches
    balanced across training environments, and the risk weighted by the worst-case-seeking q."""

    config: GroupDROConfig

    def initial_carry(self) -> jax.Array:
        return uniform_weights(self.spec.n_envs)

    def env_objective(
        self, risks: jax.Array, masks: jax.Array, risk: ImitationRisk, step: jax.Array, carry: Any
    ) -> tuple[jax.Array, Metrics, Any]:
        """L = sum_e q'_e R_e with q' = ``groupdro_weights(q, R)``, the carry q' for the next update."""
        if carry is None:
            raise IcilError(
                f"{self.name}: GroupDRO needs its environment weights, which this update does not carry"
            )
        weights = groupdro_weights(carry, risks, masks, self.config.groupdro_eta)
        metrics = {f"groupdro_weight_{e}": weights[e] for e in range(self.spec.n_envs)}
        return groupdro_loss(weights, risks, masks), metrics, weights


@dataclass(frozen=True)
class BCGroupDROConfig(BCConfig, GroupDROConfig):
    """BC-GroupDRO: BC's hyperparameters plus GroupDRO's step size (1e-2)."""


class BCGroupDRO(GroupDRO, BC):
    """Behaviour cloning on the GroupDRO objective over CE_e, batches balanced across environments."""

    name = "bc-groupdro"
    Config = BCGroupDROConfig
