"""Behaviour cloning: maximise the likelihood of the expert's actions.

    L_BC(theta) = 1/B sum_i -log pi_theta(a_i | x_i)

Policy: a 2x64 ELU MLP giving action logits (on frames, appendix E's CNN); Adam 1e-3, batch 64,
10k updates (paper appendix E).

BC-IRM (``BCIRM``, appendix D, reference section 6.3) trains the same network on the IRM-v1
objective with R_e(w) = CE_e(w f_theta(x), a) on per-environment batches:

    L = [ 1/E sum_e CE_e + lambda_t 1/E sum_e (d/dw CE_e(w f) |_{w=1})^2 ] / max(lambda_t, 1)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import optax

from icil.methods import irm
from icil.methods.method import Batch, MethodConfig, Metrics, Params
from icil.methods.train_state import ImitationRisk, ScaledRisk, SingleLossPolicy


@dataclass(frozen=True)
class BCConfig(MethodConfig):
    """Behaviour cloning hyperparameters (the shared defaults of appendix E)."""


def cross_entropy_loss(logits: jax.Array, actions: jax.Array) -> jax.Array:
    """L_BC = 1/B sum_i -log softmax(logits_i)[a_i]."""
    return optax.softmax_cross_entropy_with_integer_labels(logits, actions).mean()


def bc_env_risks(logits: jax.Array, actions: jax.Array, masks: jax.Array, w: jax.Array) -> ScaledRisk:
    """R_g(w) = CE_g(w f, a) per row group ``(G,)``: BC's risk is the CE itself."""
    ce = irm.env_cross_entropy(w * logits, actions, masks)
    return ScaledRisk(ce, ce)


class BC(SingleLossPolicy):
    name = "bc"
    Config = BCConfig
    runs_on_frames = True

    def loss(
        self, params: Params, batch: Batch, step: jax.Array, carry: Any = None
    ) -> tuple[jax.Array, tuple[Metrics, Any]]:
        """L_BC, or (BC-IRM, -VREx, -GroupDRO, -CORAL) its invariance objective over ``bc_env_risks``."""
        logits = self.policy_network.apply(params, batch.obs)
        risk = ImitationRisk(
            lambda: (cross_entropy_loss(logits, batch.actions), {}, None),
            lambda masks, w: (bc_env_risks(logits, batch.actions, masks, w), None),
            features=lambda: self.features(params, batch.obs),
        )
        imitation = self.imitation_loss(risk, batch.env_ids, step, carry)
        metrics = {**imitation.metrics, "accuracy": (logits.argmax(-1) == batch.actions).mean()}
        return imitation.loss, (metrics, imitation.carry)


@dataclass(frozen=True)
class BCIRMConfig(BCConfig, irm.IRMConfig):
    """BC-IRM: BC's hyperparameters plus IRM-v1's (penalty 1e4 after 100 updates).

    ``irm_penalty`` "ce" and "risk" are the same penalty for BC (its risk is the CE).
    """


class BCIRM(irm.IRM, BC):
    """Behaviour cloning on the IRM-v1 objective, batches balanced across training environments."""

    name = "bc-irm"
    Config = BCIRMConfig
