"""The shared optimiser step (``icil.methods.train_state``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from icil.methods.train_state import (
    Successive,
    TrainState,
    clip_grad_norm,
    optimizer_step,
    optimizer_steps,
)


def assert_trees_equal(got, expected) -> None:
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
        np.testing.assert_array_equal(a, b)


def test_optimizer_step_is_one_optax_update_on_the_loss_gradient() -> None:
    params = {"w": jnp.array([1.0, -2.0, 0.5]), "b": jnp.array(0.3)}
    x = jnp.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 2.0]])
    optimizer = optax.adam(0.1)

    def loss_fn(p, inputs):
        prediction = inputs @ p["w"] + p["b"]
        return (prediction**2).mean(), {"mean": prediction.mean()}

    state = TrainState.create(optimizer, params)
    new, loss, aux, grads = optimizer_step(optimizer, state, loss_fn, x)
    want_grads = jax.grad(lambda p: loss_fn(p, x)[0])(params)
    updates, opt_state = optimizer.update(want_grads, optimizer.init(params))
    assert_trees_equal(grads, want_grads)
    assert_trees_equal(new.params, optax.apply_updates(params, updates))
    assert_trees_equal(new.opt_state, opt_state)
    assert float(loss) == float(loss_fn(params, x)[0])
    assert float(aux["mean"]) == float((x @ params["w"] + params["b"]).mean())
    assert not np.array_equal(new.params["w"], params["w"])


def test_optimizer_steps_step_each_state_on_its_own_loss_at_the_old_parameters() -> None:
    """A min-max game from one forward pass: x descends f(x, y), y descends -f(x, y) + |y|^2."""
    sgd, adam = optax.sgd(0.5), optax.adam(0.1)
    x, y = TrainState.create(sgd, jnp.array([1.0, 2.0])), TrainState.create(adam, jnp.array([-0.5, 3.0]))

    def f(a, b):
        return jnp.sum(a * b) + jnp.sum(a**2 * b)

    def losses(params, scale):
        a, b = params
        return (scale * f(a, b), -scale * f(a, b) + jnp.sum(b**2)), {"f": f(a, b)}

    (new_x, new_y), (loss_x, loss_y), aux, (grad_x, grad_y) = optimizer_steps(
        [(sgd, x), (adam, y)], losses, 2.0
    )
    want_x = jax.grad(lambda a: 2.0 * f(a, y.params))(x.params)
    want_y = jax.grad(lambda b: -2.0 * f(x.params, b) + jnp.sum(b**2))(y.params)
    np.testing.assert_allclose(grad_x, want_x, rtol=1e-6)
    np.testing.assert_allclose(grad_y, want_y, rtol=1e-6)
    assert_trees_equal(new_x, x.apply_gradients(sgd, grad_x))
    assert_trees_equal(new_y, y.apply_gradients(adam, grad_y))
    assert float(loss_x) == float(2.0 * f(x.params, y.params))
    assert float(aux["f"]) == float(f(x.params, y.params))
    assert float(loss_y) == pytest.approx(-float(loss_x) + float(jnp.sum(y.params**2)))


def test_successive_optimizers_step_the_parameters_in_turn_each_with_its_own_state() -> None:
    params = {"a": jnp.array([1.0, -1.0]), "b": jnp.array([0.5, 2.0])}
    grads = {"a": jnp.array([0.3, 0.7]), "b": jnp.array([-1.0, 0.2])}
    frozen_b = optax.multi_transform(
        {"step": optax.adam(0.01), "frozen": optax.set_to_zero()}, {"a": "step", "b": "frozen"}
    )
    optimizer = Successive((optax.adam(0.1), frozen_b))
    state = TrainState.create(optimizer, params)
    assert len(state.opt_state) == 2
    new = state.apply_gradients(optimizer, grads)
    first = TrainState.create(optax.adam(0.1), params).apply_gradients(optax.adam(0.1), grads)
    second, _ = optax.adam(0.01).update(grads["a"], optax.adam(0.01).init(params["a"]))
    np.testing.assert_array_equal(new.params["a"], first.params["a"] + second)  # added in turn
    np.testing.assert_array_equal(new.params["b"], first.params["b"])  # frozen in the second
    assert_trees_equal(new.opt_state[0], first.opt_state)


def test_clip_grad_norm_scales_by_the_max_norm_over_the_norm_plus_1e_6() -> None:
    grads = {"w": jnp.array([3.0, 0.0]), "b": jnp.array([4.0])}  # global norm 5
    clip = clip_grad_norm(0.1)
    clipped, _ = clip.update(grads, clip.init(grads))
    scale = jnp.minimum(1.0, 0.1 / (jnp.sqrt(25.0) + 1e-6))
    assert_trees_equal(clipped, jax.tree.map(lambda g: g * scale, grads))
    assert float(optax.tree.norm(clipped)) == pytest.approx(0.1, rel=1e-5)
    unclipped, _ = clip_grad_norm(10.0).update(grads, clip.init(grads))
    assert_trees_equal(unclipped, grads)
