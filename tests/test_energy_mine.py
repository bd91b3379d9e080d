"""The energy model and its Langevin sampler, straight-through Gumbel-softmax, and MINE."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from icil.methods import energy as ebm
from icil.methods import mine
from icil.methods.gumbel import straight_through_gumbel_softmax
from icil.methods.train_state import clip_grad_norm


def quadratic(x: jax.Array) -> jax.Array:
    return 0.5 * jnp.sum(x**2, axis=-1)


# --------------------------------------------------------------------------- Langevin


@pytest.mark.parametrize("ascent", [False, True])
def test_langevin_on_quadratic_contracts_and_ascent_expands(ascent: bool) -> None:
    x0 = jax.random.uniform(jax.random.PRNGKey(0), (256, 8), minval=-1.0, maxval=1.0)
    x = ebm.langevin_chain(quadratic, x0, jax.random.PRNGKey(1), 100, 0.01, 0.01, ascent=ascent)
    ratio = float(jnp.linalg.norm(x) / jnp.linalg.norm(x0))
    # Noise-free, the norm would scale by (1 - 0.01)^100 = 0.37 (descent) or (1 + 0.01)^100 = 2.70.
    if ascent:
        assert 2.5 < ratio < 2.9
    else:
        assert 0.33 < ratio < 0.42


def test_langevin_per_step_noise_path_for_large_chains(monkeypatch) -> None:
    """Chains too large to draw all their noise at once draw it step by step, same dynamics."""
    monkeypatch.setattr(ebm, "_PREDRAWN_NOISE_LIMIT", 0)
    x0 = jax.random.uniform(jax.random.PRNGKey(0), (256, 8), minval=-1.0, maxval=1.0)
    x = ebm.langevin_chain(quadratic, x0, jax.random.PRNGKey(1), 100, 0.01, 0.01)
    assert 0.33 < float(jnp.linalg.norm(x) / jnp.linalg.norm(x0)) < 0.42


def test_langevin_chain_passes_no_gradient_to_its_start() -> None:
    x0 = jnp.ones((4, 3))
    grad = jax.grad(lambda x: ebm.langevin_chain(quadratic, x, jax.random.PRNGKey(0), 5, 0.1, 0.0).sum())(x0)
    assert not np.any(np.asarray(grad))


# --------------------------------------------------------------------------- Gumbel


def test_straight_through_gumbel_is_one_hot_with_gradient_and_finite() -> None:
    n, k = 1_000_000, 3
    base = jax.random.normal(jax.random.PRNGKey(0), (n, k)) * 5.0
    logits = base.at[:1000].set(jnp.array([60.0, -60.0, 0.0]))  # extreme logits too
    weights = jax.random.normal(jax.random.PRNGKey(1), (n, k))

    @jax.jit
    def sample_and_grad(logits):
        def f(lg):
            y = straight_through_gumbel_softmax(jax.random.PRNGKey(2), lg)
            return jnp.sum(y * weights), y

        return jax.grad(f, has_aux=True)(logits)

    grad, y = sample_and_grad(logits)
    y, grad = np.asarray(y), np.asarray(grad)
    np.testing.assert_allclose(y.sum(axis=-1), 1.0, atol=1e-6)
    assert set(np.unique(np.round(y, 5))) <= {0.0, 1.0}
    assert np.isfinite(y).all() and np.isfinite(grad).all()
    assert np.abs(grad).sum() > 0
    # The hard samples are draws from softmax(logits).
    one_row = jnp.broadcast_to(jnp.array([2.0, 0.0, -1.0]), (50_000, 3))
    frequencies = np.asarray(straight_through_gumbel_softmax(jax.random.PRNGKey(3), one_row)).mean(axis=0)
    np.testing.assert_allclose(frequencies, np.asarray(jax.nn.softmax(one_row[0])), atol=0.01)


# --------------------------------------------------------------------------- contrastive divergence


def test_cd_and_regularization_losses_follow_algorithm_1() -> None:
    e_pos, e_neg = jnp.array([1.0, -2.0]), jnp.array([0.5, 3.0])
    assert float(ebm.contrastive_divergence_loss(e_pos, e_neg)) == pytest.approx(((1 - 0.5) + (-2 - 3)) / 2)
    assert float(ebm.energy_regularization_loss(e_pos, e_neg)) == pytest.approx((1 + 0.25 + 4 + 9) / 2)


def test_energy_network_is_a_relu_mlp_with_scalar_output() -> None:
    network = ebm.energy_network((64, 64))
    params = network.init(jax.random.PRNGKey(0), jnp.zeros((1, 8)))
    assert network.activation == "relu"
    assert ebm.energy_values(network, params, jnp.zeros((5, 8))).shape == (5,)
    shapes = [leaf.shape for leaf in jax.tree.leaves(params)]
    assert sorted(shapes) == sorted([(64,), (8, 64), (64,), (64, 64), (1,), (64, 1)])


def test_pcd_lowers_energy_of_data_relative_to_elsewhere_and_updates_buffer() -> None:
    network = ebm.energy_network((32, 32))
    optimizer = optax.adam(1e-3)
    settings = ebm.PCDSettings(chain_steps=20)
    state = ebm.init_energy_state(network, optimizer, jax.random.PRNGKey(0), 2, 512)
    assert state.buffer.shape == (512, 2) and float(jnp.abs(state.buffer).max()) <= 1.0
    data = 0.5 + 0.05 * jax.random.normal(jax.random.PRNGKey(1), (1024, 2))

    @jax.jit
    def train(state, key):
        def step(state, k):
            batch_key, update_key = jax.random.split(k)
            positives = data[jax.random.randint(batch_key, (64,), 0, data.shape[0])]
            return ebm.pcd_update(network, optimizer, settings, state, positives, update_key)

        return jax.lax.scan(step, state, jax.random.split(key, 300))

    first_buffer = state.buffer
    state, metrics = train(state, jax.random.PRNGKey(2))
    assert np.isfinite(np.asarray(metrics["ebm_loss"])).all()
    assert not np.array_equal(np.asarray(first_buffer), np.asarray(state.buffer))
    on_data = float(ebm.energy_values(network, state.model.params, data).mean())
    far = float(
        ebm.energy_values(
            network, state.model.params, jnp.array([[-0.8, -0.8], [0.8, -0.8], [-0.8, 0.8]])
        ).mean()
    )
    assert on_data < far


def test_pcd_clips_the_parameter_gradient_when_its_optimizer_does() -> None:
    network = ebm.energy_network((16,))
    sgd = optax.sgd(1.0)  # the update is the (clipped) gradient itself
    positives = 3.0 * jnp.ones((8, 3))
    settings = ebm.PCDSettings(chain_steps=2)
    moved, norms = {}, {}
    for clip in (None, 0.1):
        optimizer = sgd if clip is None else optax.chain(clip_grad_norm(clip), sgd)
        state = ebm.init_energy_state(network, optimizer, jax.random.PRNGKey(0), 3, 64)
        update = jax.jit(lambda s, x, k, o=optimizer: ebm.pcd_update(network, o, settings, s, x, k))
        new, metrics = update(state, positives, jax.random.PRNGKey(1))
        delta = jax.tree.map(lambda a, b: a - b, new.model.params, state.model.params)
        moved[clip], norms[clip] = float(optax.tree.norm(delta)), float(metrics["ebm_grad_norm"])
    assert moved[None] == pytest.approx(norms[None], rel=1e-4)
    assert moved[0.1] == pytest.approx(0.1, rel=1e-3)
    assert moved[None] > 0.1
    assert norms[0.1] == norms[None]  # the metric is the gradient's norm before the clip


# --------------------------------------------------------------------------- MINE


def test_donsker_varadhan_matches_its_formula() -> None:
    t_joint = jnp.array([1.0, 2.0, 3.0])
    t_marginal = jnp.array([0.0, 1.0, -1.0])
    expected = 2.0 - np.log(np.mean(np.exp([0.0, 1.0, -1.0])))
    assert float(mine.donsker_varadhan(t_joint, t_marginal)) == pytest.approx(expected, rel=1e-6)
    # A constant statistics network gives a zero bound.
    assert float(mine.donsker_varadhan(jnp.full(5, 0.7), jnp.full(5, 0.7))) == pytest.approx(0.0, abs=1e-6)


def test_reverse_gradient_negates_gradients_only() -> None:
    tree = {"w": jnp.array([1.0, 2.0])}
    f = lambda t: jnp.sum(mine.reverse_gradient(t)["w"] ** 2)  # noqa: E731
    assert float(f(tree)) == pytest.approx(5.0)
    np.testing.assert_allclose(jax.grad(f)(tree)["w"], [-2.0, -4.0])


@pytest.mark.slow  # trains MINE to convergence: about 15 s (tests/test_icil.py checks its ascent in CI)
def test_mine_separates_dependent_from_independent_pairs() -> None:
    network = mine.statistics_network((32, 32))
    key = jax.random.PRNGKey(0)
    u = jax.random.normal(key, (2048, 2))
    dependent = u + 0.1 * jax.random.normal(jax.random.PRNGKey(1), u.shape)
    independent = jax.random.normal(jax.random.PRNGKey(2), u.shape)
    optimizer = optax.adam(1e-3)

    def trained_estimate(v):
        params = network.init(jax.random.PRNGKey(3), jnp.zeros((1, 4)))

        def step(carry, k):
            params, opt_state = carry
            index_key, perm_key = jax.random.split(k)
            index = jax.random.randint(index_key, (128,), 0, u.shape[0])
            perm = jax.random.permutation(perm_key, 128)
            grad = jax.grad(lambda p: -mine.mine_estimate(network, p, u[index], v[index], perm))(params)
            updates, opt_state = optimizer.update(grad, opt_state)
            return (optax.apply_updates(params, updates), opt_state), None

        (params, _), _ = jax.lax.scan(step, (params, optimizer.init(params)), jax.random.split(key, 400))
        return float(mine.mine_estimate(network, params, u, v, jax.random.permutation(key, u.shape[0])))

    dep, ind = trained_estimate(dependent), trained_estimate(independent)
    assert dep > 0.5
    assert abs(ind) < 0.2 < dep
