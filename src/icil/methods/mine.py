"""Mutual Information Neural Estimation (MINE, Belghazi et al. 2018), as ICIL uses it (paper eq. 4).

A statistics network T_theta_m(u, v) (a 2x64 ELU MLP on the concatenation [u, v], scalar output)
gives the Donsker-Varadhan lower bound on the mutual information

    I(U, V; theta_m) = E_{P_UV}[T(u, v)] - log E_{P_U x P_V}[exp T(u, v)]

estimated on a batch from the joint pairs (u_i, v_i) and the shuffled pairs (u_i, v_kappa(i)) for a
uniform permutation kappa (Algorithm 2). T ascends the bound; ICIL's encoders descend it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

from icil.methods.nets import MLP


def statistics_network(hidden_sizes: Sequence[int] = (64, 64)) -> MLP:
    """T_theta_m: an ELU MLP from [u, v] to a scalar (paper appendix E)."""
    return MLP(tuple(hidden_sizes), 1, activation="elu")


def donsker_varadhan(t_joint: jax.Array, t_marginal: jax.Array) -> jax.Array:
    """I(U, V; theta_m) = 1/N sum_i T(u_i, v_i) - log 1/N sum_i exp T(u_i, v_kappa(i)).

    ``t_joint`` are T's values on joint pairs, ``t_marginal`` on shuffled (product-of-marginals)
    pairs. Means, not Algorithm 2's bare sums: the sums only rescale the first term by N and shift
    the second by log N, and the means are the estimator of paper equation 4.
    """
    log_mean_exp = jax.nn.logsumexp(t_marginal) - math.log(t_marginal.shape[0])
    return jnp.mean(t_joint) - log_mean_exp


def mine_estimate(network: MLP, params: Any, u: jax.Array, v: jax.Array, permutation: jax.Array) -> jax.Array:
    """The DV estimate of I(u; v) on a batch: joint pairs (u_i, v_i), marginal pairs (u_i, v_perm(i)).

    T is evaluated once on the 2N stacked pairs.
    """
    n = u.shape[0]
    pairs = jnp.concatenate(
        [jnp.concatenate([u, v], axis=-1), jnp.concatenate([u, v[permutation]], axis=-1)], axis=0
    )
    t = network.apply(params, pairs)[..., 0]
    return donsker_varadhan(t[:n], t[n:])


@jax.custom_vjp
def reverse_gradient(tree: Any) -> Any:
    """Identity forward, negated gradient backward: parameters behind it *ascend* the loss."""
    return tree


def _reverse_fwd(tree: Any) -> tuple[Any, None]:
    return tree, None


def _reverse_bwd(_: None, cotangent: Any) -> tuple[Any]:
    return (jax.tree.map(jnp.negative, cotangent),)


reverse_gradient.defvjp(_reverse_fwd, _reverse_bwd)
