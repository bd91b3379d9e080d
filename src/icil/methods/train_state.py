"""The training plumbing the methods share: one optimiser step, and the one-network policy.

``TrainState`` is a network's parameters with their optimiser state, as in Flax's ``TrainState``
and PureJaxRL, minus the optimiser itself, which stays on the method (the state is vmapped over
runs and must hold arrays only). Every parameter update of every method, and of ICIL's energy
model, is one ``optimizer_step``: gradients of a loss, the optimiser's update, the new parameters;
``optimizer_steps`` is the same step for several states that each minimise their own loss of one
forward pass (ValueDICE's nu and actor). What differs between the methods' updates is in their
optimisers, built where the method builds them: a clip is a transformation chained before Adam
(``optax.chain(clip_grad_norm(0.1), optax.adam(...))``, the official ICIL code's energy model), a
second Adam on part of the parameters a ``Successive`` optimiser (the official ICIL code's phi and
pi).

``NetworkPolicy`` is the base of the methods that act by the logits of one network on the raw
observations (BC, RCAL, EDM, ValueDICE's actor). Each computes its imitation risk through one hook,
``imitation_loss(risk, env_ids, step, carry)``: given the pooled risk, the per-environment risks as
functions of a dummy scale w on the network's output head and (lazily) the network's penultimate
features, the base method minimises the pooled risk, and each invariance variant overrides this one
method to minimise its objective: IRM-v1 (``icil.methods.irm.IRM``), and V-REx, GroupDRO and
CORAL (``icil.methods.vrex``, ``groupdro``, ``coral``) through ``irm.EnvRiskObjective``, which
hands them the per-environment risks at w = 1. An objective with state of its own from one update
to the next (GroupDRO's environment weights) says what it starts from in ``initial_carry``; it rides
in ``TrainState.carry`` (as Flax's examples add ``batch_stats`` to theirs), goes into the hook as
``carry`` and comes out in ``ImitationLoss.carry``. Stateless objectives carry None, which adds no
array to the state and leaves their programs as they were.

``SingleLossPolicy`` adds the update of BC and RCAL: one ``optimizer_step`` on one loss, which
threads the carry; EDM and ValueDICE call the hook without one (a carried objective refuses them).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from icil.methods.method import Batch, DataSpec, Method, MethodConfig, Metrics, Params, Phase


@dataclass(frozen=True)
class Successive:
    """Optimisers that step the parameters one after the other on the same gradients, each with its
    own state (``TrainState.opt_state`` is the tuple of them): each update is added to the
    parameters the one before left. The official ICIL code steps phi and pi so, by a second Adam
    (``icil.methods.icil.network_optimizer``); one optax transformation cannot, since adding the
    sum of two updates rounds differently from adding them in turn. A part of the parameters that
    an optimiser leaves alone is labelled for ``optax.set_to_zero`` in an ``optax.multi_transform``.
    """

    optimizers: tuple[optax.GradientTransformation, ...]

    def init(self, params: Params) -> tuple[optax.OptState, ...]:
        return tuple(optimizer.init(params) for optimizer in self.optimizers)


Optimizer = optax.GradientTransformation | Successive
"""What a ``TrainState`` is stepped by: one optax transformation, or ``Successive`` ones."""


def clip_grad_norm(max_norm: float) -> optax.GradientTransformation:
    """g <- g * min(1, max_norm / (||g|| + 1e-6)), ||g|| the updates' global norm: the rule of
    PyTorch's ``clip_grad_norm_`` and of the official ICIL code's energy model. Optax's
    ``clip_by_global_norm`` divides by the norm itself, which rounds differently."""

    def update(updates: optax.Updates, state: optax.EmptyState, params: Params | None = None) -> Any:
        del params
        scale = jnp.minimum(1.0, max_norm / (optax.tree.norm(updates) + 1e-6))
        return jax.tree.map(lambda g: g * scale, updates), state

    return optax.GradientTransformation(optax.init_empty_state, update)


class TrainState(NamedTuple):
    """Parameters and their optimiser state (one network's, or one group of networks').

    ``carry`` is what the loss carries from one update to the next besides the parameters
    (``NetworkPolicy.initial_carry``: GroupDRO's environment weights); None, no array, for most.
    """

    params: Params
    opt_state: optax.OptState
    carry: Any = None

    @classmethod
    def create(cls, optimizer: Optimizer, params: Params, carry: Any = None) -> TrainState:
        return cls(params, optimizer.init(params), carry)

    def apply_gradients(self, optimizer: Optimizer, grads: Params) -> TrainState:
        """One optimiser update of the parameters along ``grads`` (the carry is kept)."""
        if isinstance(optimizer, Successive):
            params, opt_states = self.params, []
            for inner, opt_state in zip(optimizer.optimizers, self.opt_state, strict=True):
                updates, opt_state = inner.update(grads, opt_state, params)
                params = optax.apply_updates(params, updates)
                opt_states.append(opt_state)
            return TrainState(params, tuple(opt_states), self.carry)
        updates, opt_state = optimizer.update(grads, self.opt_state, self.params)
        return TrainState(optax.apply_updates(self.params, updates), opt_state, self.carry)


def optimizer_steps(
    steps: Sequence[tuple[Optimizer, TrainState]],
    loss_fn: Callable[..., tuple[Sequence[jax.Array], Any]],
    *args: Any,
) -> tuple[tuple[TrainState, ...], tuple[jax.Array, ...], Any, tuple[Params, ...]]:
    """One step of each ``(optimizer, state)`` of ``steps`` on its own loss, from one forward pass.

    ``loss_fn(params, *args) -> (losses, aux)`` takes the states' parameters as a tuple, in the
    order of ``steps``, and gives one scalar loss per state. Each state steps along the gradient of
    its loss with respect to its own parameters only, all at the parameters before the step (a
    min-max game: ValueDICE's nu minimises J + 10 GP while its actor minimises -J). Each gradient is
    one pullback of the forward pass, by the unit cotangent of that loss. Returns the new states,
    the losses, aux and the gradients the states stepped along.
    """
    params = tuple(state.params for _, state in steps)
    losses, pullback, aux = jax.vjp(lambda p: loss_fn(p, *args), params, has_aux=True)
    grads = []
    for index in range(len(steps)):
        unit = tuple(
            jnp.ones_like(loss) if i == index else jnp.zeros_like(loss) for i, loss in enumerate(losses)
        )
        (every,) = pullback(unit)
        grads.append(every[index])
    states = tuple(
        state.apply_gradients(optimizer, grad) for (optimizer, state), grad in zip(steps, grads, strict=True)
    )
    return states, tuple(losses), aux, tuple(grads)


def optimizer_step(
    optimizer: Optimizer,
    state: TrainState,
    loss_fn: Callable[..., tuple[jax.Array, Any]],
    *args: Any,
) -> tuple[TrainState, jax.Array, Any, Params]:
    """Minimise ``loss_fn(params, *args) -> (loss, aux)`` by one step: the new state, the loss, aux
    and the gradient (``optimizer_steps`` of one state; the same program as ``jax.value_and_grad``)."""

    def losses(params: tuple[Params], *rest: Any) -> tuple[tuple[jax.Array], Any]:
        loss, aux = loss_fn(params[0], *rest)
        return (loss,), aux

    (state,), (loss,), aux, (grads,) = optimizer_steps([(optimizer, state)], losses, *args)
    return state, loss, aux, grads


class ScaledRisk(NamedTuple):
    """A method's risks per row group ``(G,)`` with its output head f scaled by the dummy w.

    ``risk`` is the method's own risk R_g(w f); ``ce`` is CE_g(w f, a), the cross-entropy of the
    head against the expert actions (the ICIL appendix's R^e_BC). For BC the two are the same.
    """

    risk: jax.Array
    ce: jax.Array


PooledRiskFn = Callable[[], tuple[jax.Array, Metrics, Any]]
"""``() -> (risk, metrics, aux)``: the method's risk on the pooled batch (its own metrics)."""

EnvRiskFn = Callable[[jax.Array, jax.Array], tuple[ScaledRisk, Any]]
"""``(masks (G, B), w) -> (ScaledRisk, aux)``: the risks on each group of rows at scale w."""

FeatureFn = Callable[[], jax.Array]
"""``() -> (B, H)``: the policy network's penultimate features on the batch's rows (CORAL's)."""


class ImitationRisk(NamedTuple):
    """A method's imitation risk in its two forms, pooled and per environment, for ``imitation_loss``.

    ``regularizer`` is added to the risk (inside IRM-v1's rescaling, as the official code does).
    ``features`` gives the representation the risk is computed from (None where the method has no
    single one); it is called only by the objectives that read it, so the others compile as before.
    """

    pooled: PooledRiskFn
    per_env: EnvRiskFn
    regularizer: jax.Array | None = None
    features: FeatureFn | None = None


class ImitationLoss(NamedTuple):
    """What ``imitation_loss`` gives: the loss to minimise and the risk it was made from."""

    loss: jax.Array  # risk (+ regulariser), or the invariance objective
    risk: jax.Array  # the risk alone: pooled, or the mean over the batch's environments
    metrics: Metrics
    aux: Any
    carry: Any = None  # the objective's state for the next update (``TrainState.carry``)


class NetworkPolicy(Method):
    """A method whose policy is the logits of ``policy_network`` on raw observations.

    By default the network is the 2x64 ELU MLP of appendix E trained by Adam(``learning_rate``),
    the state is that network's ``TrainState``, and one phase runs ``update``.
    """

    def __init__(self, config: MethodConfig, spec: DataSpec) -> None:
        super().__init__(config, spec)
        self.policy_network = self.build_policy_network()
        self.optimizer = self.build_optimizer()

    def build_policy_network(self) -> nn.Module:
        return self.spec.observations.encoder(self.config.hidden_sizes, self.spec.n_actions)

    def build_optimizer(self) -> Optimizer:
        return optax.adam(self.config.learning_rate)

    def init_policy(self, key: jax.Array) -> TrainState:
        """Fresh policy parameters, their optimiser state and the objective's ``initial_carry``."""
        params = self.policy_network.init(key, self.spec.example_input())
        return TrainState.create(self.optimizer, params, self.initial_carry())

    def initial_carry(self) -> Any:
        """The imitation objective's own state before the first update (``TrainState.carry``): None,
        for an objective without one (GroupDRO overrides it with its environment weights)."""
        return None

    def init(self, key: jax.Array) -> Any:
        return self.init_policy(key)

    def phases(self) -> Sequence[Phase]:
        return [Phase("policy", self.config.steps, self.update, self.config.batch_size)]

    @abc.abstractmethod
    def update(self, state: Any, batch: Batch, key: jax.Array, step: jax.Array) -> tuple[Any, Metrics]:
        """One update of the policy phase."""

    def imitation_loss(
        self, risk: ImitationRisk, env_ids: jax.Array, step: jax.Array, carry: Any = None
    ) -> ImitationLoss:
        """The loss the method minimises for imitation: here the pooled risk (+ regulariser).

        The invariance variants override this one method and use ``risk.per_env`` instead;
        ``carry`` is the objective's state (``TrainState.carry``), given back unchanged here.
        """
        pooled, metrics, aux = risk.pooled()
        loss = pooled if risk.regularizer is None else pooled + risk.regularizer
        return ImitationLoss(loss, pooled, metrics, aux, carry)

    def policy_params(self, state: Any) -> Params:
        return state.params

    def logits(self, params: Params, obs: jax.Array) -> jax.Array:
        return self.policy_network.apply(params, obs)

    def features(self, params: Params, obs: jax.Array) -> jax.Array:
        """The policy network's penultimate features ``(n, H)``: the activations its output layer reads."""
        return self.policy_network.apply(params, obs, method="features")


class SingleLossPolicy(NetworkPolicy):
    """A ``NetworkPolicy`` whose update is one optimiser step on ``loss(params, batch, step, carry)``."""

    @abc.abstractmethod
    def loss(
        self, params: Params, batch: Batch, step: jax.Array, carry: Any = None
    ) -> tuple[jax.Array, tuple[Metrics, Any]]:
        """The loss of one batch, with its metrics and the objective's next carry
        (``imitation_loss``'s ``carry`` in, ``ImitationLoss.carry`` out)."""

    def update(
        self, state: TrainState, batch: Batch, key: jax.Array, step: jax.Array
    ) -> tuple[TrainState, Metrics]:
        state, loss, (metrics, carry), _ = optimizer_step(
            self.optimizer, state, self.loss, batch, step, state.carry
        )
        return state._replace(carry=carry), {"loss": loss, **metrics}
