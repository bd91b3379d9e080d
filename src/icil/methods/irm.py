"""IRM-v1 (Arjovsky et al. 2019) as one composable piece for the *-IRM baselines (appendix D).

For training environments e with imitation risks R_e, IRM-v1 minimises

    L = [ 1/E sum_e R_e(1)  +  lambda_t * 1/E sum_e P_e ] / max(lambda_t, 1),
    P_e = ( d R_e(w * f) / d w |_{w=1} )^2,

where ``w`` is a fresh dummy scalar multiplying the output head ``f`` of the imitating network
(the logits / Q-values, or the actor logits for ValueDICE) and the gradient is itself
differentiated w.r.t. the parameters (``create_graph=True`` in the official PyTorch code; here the
derivative in ``w`` is a forward-mode ``jax.jvp`` nested inside the parameter gradient).

The schedule is the official colored-MNIST one (``facebookresearch/InvariantRiskMinimization``):
``lambda_t = 1`` while ``step < irm_anneal_steps``, ``irm_penalty_weight`` afterwards, and the whole
loss is divided by ``lambda_t`` when ``lambda_t > 1``; Adam is not reset at the switch.
Defaults (reference section 6.2): weight 1e4, anneal 100 updates.

Risks are means over each environment's rows of the batch (a mean of environment means, not a
pooled mean); environments absent from a batch are skipped rather than given row 0's data.
``irm_penalty`` selects which risk is differentiated in ``w``: ``"ce"`` (the cross-entropy of the
output head against the expert actions, the ICIL appendix's R^e_BC) or ``"risk"`` (the method's
full own risk). The two coincide for BC.

``irm_estimator`` selects the estimate of P_e from a mini-batch: ``"squared"`` (official, the
square of the batch derivative; biased upwards by Var_i(dR_i/dw) / B_e, which matters with the
32 rows per environment of a mini-batch, unlike colored MNIST's full-data batches) or ``"split"``
(unbiased, Arjovsky et al. section 3 / DomainBed: the product of the derivatives on the two halves
of the environment's rows).

``IRM`` is the one place this objective is put together: mixed in before a ``NetworkPolicy``
method (``class BCIRM(IRM, BC)``), it overrides that method's ``imitation_loss`` hook and balances
its batches across environments; each method only says what its risk R_e(w f) is.

The pieces every per-environment objective shares live here too: ``BalancedEnvs`` (the batches
balanced across environments), the per-environment means that skip absent environments, and
``EnvRiskObjective``, the hook for the objectives over R_e(1) alone (V-REx, GroupDRO, CORAL:
``icil.methods.vrex``, ``groupdro``, ``coral``), each of which says only its ``env_objective``.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from icil.errors import IcilError
from icil.methods.method import MethodConfig, Metrics, Phase
from icil.methods.train_state import ImitationLoss, ImitationRisk, NetworkPolicy

PENALTY_KINDS = ("ce", "risk")
ESTIMATORS = ("squared", "split")


@dataclass(frozen=True)
class IRMConfig(MethodConfig):
    """IRM-v1 hyperparameters, shared by every *-IRM method's config."""

    irm_penalty_weight: float = 1e4
    irm_anneal_steps: int = 100
    irm_penalty: str = "ce"
    irm_estimator: str = "squared"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.irm_penalty_weight >= 0:
            raise IcilError(
                f"config field 'irm_penalty_weight' must be non-negative, got {self.irm_penalty_weight}"
            )
        if self.irm_anneal_steps < 0:
            raise IcilError(
                f"config field 'irm_anneal_steps' must be non-negative, got {self.irm_anneal_steps}"
            )
        if self.irm_penalty not in PENALTY_KINDS:
            raise IcilError(
                f"config field 'irm_penalty' must be one of {', '.join(PENALTY_KINDS)}, got {self.irm_penalty!r}"
            )
        if self.irm_estimator not in ESTIMATORS:
            raise IcilError(
                f"config field 'irm_estimator' must be one of {', '.join(ESTIMATORS)}, "
                f"got {self.irm_estimator!r}"
            )


class EnvRisks(NamedTuple):
    """Per-environment values at w = 1 and their derivatives in w (each shaped ``(E,)``)."""

    value: Any
    dw: Any


def penalty_weight_at(step: jax.Array, weight: float, anneal_steps: int) -> jax.Array:
    """lambda_t = 1 for step < anneal_steps, else ``weight`` (1, not 0, during warm-up)."""
    return jnp.where(step < anneal_steps, 1.0, jnp.asarray(weight, jnp.float32))


def irm_objective(risk: jax.Array, penalty: jax.Array, weight: jax.Array) -> jax.Array:
    """(risk + lambda_t * penalty) / max(lambda_t, 1): the official rescaling of the whole loss."""
    return (risk + weight * penalty) / jnp.maximum(weight, 1.0)


def env_masks(env_ids: jax.Array, n_envs: int) -> jax.Array:
    """Row masks ``(E, B)`` (float) selecting each environment's rows of a batch."""
    return (env_ids[None, :] == jnp.arange(n_envs)[:, None]).astype(jnp.float32)


class RiskGroups(NamedTuple):
    """Row masks of a batch: ``env`` ``(E, B)``, and ``rows`` ``(G, B)``, the groups risks are
    computed over: the E environments, then (``"split"`` estimator) each environment's two halves."""

    env: Any
    rows: Any
    estimator: str


def risk_groups(env_ids: jax.Array, n_envs: int, estimator: str = "squared") -> RiskGroups:
    """The row groups for per-environment risks and their penalty estimator.

    With ``"split"``, an environment's rows are halved by the parity of their rank within the
    environment, so the halves differ by at most one row whatever the batch layout.
    """
    env = env_masks(env_ids, n_envs)
    if estimator == "squared":
        return RiskGroups(env, env, estimator)
    rank = jnp.cumsum(env, axis=1) - 1.0
    first = env * (rank % 2 == 0)
    return RiskGroups(env, jnp.concatenate([env, first, env - first]), estimator)


def env_part(values: jax.Array, groups: RiskGroups) -> jax.Array:
    """The per-environment entries ``(E,)`` of per-group values ``(G,)``."""
    return values[: groups.env.shape[0]]


def penalties(dw: jax.Array, groups: RiskGroups) -> jax.Array:
    """P_e ``(E,)`` from per-group derivatives dR/dw ``(G,)``: dR_e^2, or dR_e^(1) * dR_e^(2) split."""
    n = groups.env.shape[0]
    if groups.estimator == "squared":
        return dw[:n] ** 2
    return dw[n : 2 * n] * dw[2 * n : 3 * n]


def env_means(values: jax.Array, masks: jax.Array) -> jax.Array:
    """Per-environment means ``(E,)`` of per-row ``values`` ``(B,)``; 0 for an absent environment."""
    return (masks @ values) / jnp.maximum(masks.sum(axis=1), 1.0)


def env_log_mean_exp(values: jax.Array, masks: jax.Array) -> jax.Array:
    """Per-environment log (1/B_e) sum_{i in e} exp(values_i) ``(E,)``; 0 for an absent environment."""
    counts = masks.sum(axis=1)
    present = counts > 0
    keep = jnp.where(present[:, None], masks > 0, True)
    shifted = jnp.where(keep, values[None, :], -jnp.inf)
    top = jax.lax.stop_gradient(shifted.max(axis=1, keepdims=True))
    lse = top[:, 0] + jnp.log(jnp.exp(shifted - top).sum(axis=1))
    return jnp.where(present, lse - jnp.log(jnp.maximum(counts, 1.0)), 0.0)


def mean_over_envs(per_env: jax.Array, masks: jax.Array) -> jax.Array:
    """1/|E_present| sum over the environments present in the batch."""
    present = masks.sum(axis=1) > 0
    return jnp.where(present, per_env, 0.0).sum() / jnp.maximum(present.sum(), 1)


def risks_and_scale_gradients(risk_fn: Callable[[jax.Array], tuple[Any, Any]]) -> tuple[EnvRisks, Any]:
    """R(w) and dR/dw at w = 1 for ``risk_fn(w) -> (R, aux)`` (R any pytree of arrays), in one
    forward pass, and ``aux``.

    The derivative stays differentiable w.r.t. whatever ``risk_fn`` closes over (the parameters),
    which is what makes the penalty train the network.
    """
    one = jnp.ones((), jnp.float32)
    value, dw, aux = jax.jvp(risk_fn, (one,), (one,), has_aux=True)
    return EnvRisks(value, dw), aux


def per_sample_cross_entropy(logits: jax.Array, actions: jax.Array) -> jax.Array:
    """CE_i = -log softmax(logits_i)[a_i], shape ``(B,)``."""
    return optax.softmax_cross_entropy_with_integer_labels(logits, actions)


def env_cross_entropy(logits: jax.Array, actions: jax.Array, masks: jax.Array) -> jax.Array:
    """CE_g(logits, a), the mean cross-entropy of each row group ``(G,)``."""
    return env_means(per_sample_cross_entropy(logits, actions), masks)


def ce_penalty(logits: jax.Array, actions: jax.Array) -> jax.Array:
    """IRM-v1 penalty of one environment's batch: (d/dw CE(w z, a) |_{w=1})^2, by autodiff."""
    grad = jax.grad(lambda w: per_sample_cross_entropy(w * logits, actions).mean())(1.0)
    return grad**2


def ce_penalty_closed_form(logits: jax.Array, actions: jax.Array) -> jax.Array:
    """The closed form of ``ce_penalty``: ( 1/B sum_i [ sum_b p_ib z_ib - z_{i a_i} ] )^2."""
    p = jax.nn.softmax(logits, axis=-1)
    taken = jnp.take_along_axis(logits, actions[:, None], axis=-1)[:, 0]
    return ((p * logits).sum(-1) - taken).mean() ** 2


def irm_loss(
    risks: jax.Array,
    penalties: jax.Array,
    masks: jax.Array,
    step: jax.Array,
    config: IRMConfig,
    extra: jax.Array | float = 0.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The IRM-v1 objective from per-environment risks and penalties ``(E,)``.

    ``extra`` is added to the environment-mean risk before the 1/lambda_t rescaling (e.g. an
    unpenalised regulariser, which the official code also rescales).
    """
    weight = penalty_weight_at(step, config.irm_penalty_weight, config.irm_anneal_steps)
    risk = mean_over_envs(risks, masks) + extra
    penalty = mean_over_envs(penalties, masks)
    return irm_objective(risk, penalty, weight), {
        "risk": risk,
        "irm_penalty": penalty,
        "irm_weight": weight,
    }


class BalancedEnvs(NetworkPolicy):
    """Mixed in before a ``NetworkPolicy`` method: its batches are sampled ``batch_size // E`` per
    training environment, as every per-environment objective here trains on."""

    def phases(self) -> Sequence[Phase]:
        return [dataclasses.replace(phase, balanced_envs=True) for phase in super().phases()]


class IRM(BalancedEnvs):
    """The IRM-v1 variant of the ``NetworkPolicy`` method it is mixed in before.

    Batches are sampled ``batch_size // E`` per training environment, and ``imitation_loss``
    minimises the IRM-v1 objective over the method's per-environment risks R_e(w f) instead of its
    pooled risk. The penalised derivative is that of CE_e(w f, a) (``irm_penalty="ce"``) or of R_e
    (``"risk"``); the risk's regulariser is added inside the 1 / max(lambda_t, 1) rescaling.
    """

    config: IRMConfig

    def imitation_loss(
        self, risk: ImitationRisk, env_ids: jax.Array, step: jax.Array, carry: Any = None
    ) -> ImitationLoss:
        """L = [ 1/E sum_e R_e(1) + regulariser + lambda_t 1/E sum_e P_e ] / max(lambda_t, 1),
        P_e = (d/dw CE_e or R_e |_{w=1})^2 (or the split product), over the environments present."""
        groups = risk_groups(env_ids, self.spec.n_envs, self.config.irm_estimator)
        scaled, aux = risks_and_scale_gradients(lambda w: risk.per_env(groups.rows, w))
        dw = scaled.dw.ce if self.config.irm_penalty == "ce" else scaled.dw.risk
        risks = env_part(scaled.value.risk, groups)
        extra = 0.0 if risk.regularizer is None else risk.regularizer
        loss, metrics = irm_loss(risks, penalties(dw, groups), groups.env, step, self.config, extra)
        ce = mean_over_envs(env_part(scaled.value.ce, groups), groups.env)
        return ImitationLoss(loss, mean_over_envs(risks, groups.env), {**metrics, "ce": ce}, aux, carry)


# --------------------------------------------------------------------------- objectives over R_e(1)


class EnvRiskObjective(BalancedEnvs):
    """An objective over the per-environment risks at the unscaled head, R_e = R_e(1), without IRM's
    derivative in w (V-REx, GroupDRO, CORAL), mixed in before a ``NetworkPolicy`` method.

    ``imitation_loss`` gives the batch's R_e to ``env_objective``, which each objective overrides,
    and adds the method's regulariser unscaled (none of them rescales its loss); the risk it reports
    (and the ``risk`` and ``ce`` metrics) is 1/|E_present| sum_e R_e (CE_e).
    """

    def imitation_loss(
        self, risk: ImitationRisk, env_ids: jax.Array, step: jax.Array, carry: Any = None
    ) -> ImitationLoss:
        """L = ``env_objective``(R_e) + regulariser, over the environments present in the batch."""
        masks = env_masks(env_ids, self.spec.n_envs)
        value, aux = risk.per_env(masks, jnp.ones((), jnp.float32))
        loss, metrics, carry = self.env_objective(value.risk, masks, risk, step, carry)
        if risk.regularizer is not None:
            loss = loss + risk.regularizer
        mean_risk = mean_over_envs(value.risk, masks)
        ce = mean_over_envs(value.ce, masks)
        return ImitationLoss(loss, mean_risk, {"risk": mean_risk, "ce": ce, **metrics}, aux, carry)

    @abc.abstractmethod
    def env_objective(
        self, risks: jax.Array, masks: jax.Array, risk: ImitationRisk, step: jax.Array, carry: Any
    ) -> tuple[jax.Array, Metrics, Any]:
        """The loss, its metrics and the next carry from R_e ``(E,)`` (0 where absent) and the row
        masks ``(E, B)``; ``risk`` gives what else the method computed (its ``features``)."""
