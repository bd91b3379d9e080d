"""ICIL's divergence under its own search (issue 41, docs/icil-divergence.md): the representations'
scale is free and grows, and the dynamics networks' regression is unstable under Adam at the
searched learning rates; ``rep_norm="layer"`` pins the scale, ``dyn_learning_rate`` gives g_s, g_eta
and psi a rate of their own. Both are in ICIL's search space; the defaults are the paper's ICIL."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from icil.engine.batching import sample_batch, stack_runs
from icil.errors import IcilError
from icil.experiments.run.calibration import choice_reader
from icil.experiments.spec.grid import load_grid
from icil.methods import build_method
from icil.methods.icil import (
    DYNAMICS_NETS,
    ICILConfig,
    apply_per_env,
    network_optimizer,
    normalize_representation,
)
from icil.methods.method import DataSpec

# Config 2 of the committed figure3-selected CartPole search (results/figure3-selected/cartpole/
# configs.json), one of the two configs selected most often, whose L_dyn ended at 0.46 to 2890.
DIVERGING = {
    "dyn_weight": 0.0289247,
    "energy_weight": 0.106058,
    "inv_weight": 0.337351,
    "learning_rate": 0.00510169,
    "mi_weight": 1.707,
    "rep_size": 32,
}
FIX = {"rep_norm": "layer", "dyn_learning_rate": 1e-3}


def test_a_layer_normalized_representation_has_a_fixed_scale_whatever_the_encoder_gives():
    z = jax.random.normal(jax.random.PRNGKey(0), (5, 32)) * jnp.array([[0.1], [1.0], [30.0], [600.0], [1e4]])
    normalized = normalize_representation(z, "layer")
    np.testing.assert_allclose(normalized.mean(axis=-1), 0.0, atol=1e-5)
    np.testing.assert_allclose(jnp.linalg.norm(normalized, axis=-1), math.sqrt(32), rtol=1e-4)
    # the encoder cannot change what the networks downstream see by scaling its output
    np.testing.assert_allclose(normalize_representation(1e3 * z, "layer"), normalized, rtol=1e-4, atol=1e-5)
    assert normalize_representation(z, "none") is z  # the paper's ICIL: the same graph as before


def test_the_paper_config_keeps_one_adam_and_the_option_gives_the_dynamics_networks_their_own_rate(
    cartpole_data,
):
    nets = {name: {"kernel": jnp.ones((2, 3))} for name in ("phi", "mu", "pi", *DYNAMICS_NETS)}
    paper = ICILConfig()
    assert jax.tree.structure(network_optimizer(paper).init(nets)) == jax.tree.structure(
        optax.adam(paper.learning_rate).init(nets)
    )
    optimizer = build_method("icil", DataSpec.of(cartpole_data), {**DIVERGING, **FIX}).optimizer
    updates, _ = optimizer.update(jax.tree.map(jnp.ones_like, nets), optimizer.init(nets), nets)
    for name, update in updates.items():
        rate = FIX["dyn_learning_rate"] if name in DYNAMICS_NETS else DIVERGING["learning_rate"]
        # Adam's first step is the learning rate against the gradient's sign
        np.testing.assert_allclose(update["kernel"], -rate, rtol=1e-5, err_msg=name)


def representation_norms(method, params, data) -> tuple[float, float]:
    """Mean |phi(x)| and |mu^e(x)| on ``data`` before any rep_norm: the scale the losses can grow."""
    s = method.phi.apply(params["phi"], data.obs)
    eta = apply_per_env(method.mu, params["mu"], data.obs, data.env_ids)
    return float(jnp.linalg.norm(s, axis=-1).mean()), float(jnp.linalg.norm(eta, axis=-1).mean())


def policy_updates(method, data, steps: int) -> tuple[dict, np.ndarray]:
    """``steps`` of ICIL's policy updates on ``data`` (sampled as ``fit`` samples them), the energy
    model left at its initialisation: L_energy trains pi only and plays no part in the divergence.
    Returns the trained networks and L_dyn per update."""

    def step(carry, index):
        state, key = carry
        key, batch_key, update_key = jax.random.split(key, 3)
        batch = sample_batch(run_data, batch_key, method.config.batch_size, balanced_envs=True)
        state, metrics = method.update(state, batch, update_key, index)
        return (state, key), metrics["loss_dyn"]

    run_data = jax.tree.map(lambda x: x[0], stack_runs([data], method.spec))
    start = (method.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    (state, _), loss_dyn = jax.jit(lambda c: jax.lax.scan(step, c, jnp.arange(steps)))(start)
    return state.nets.params, np.asarray(loss_dyn)


@pytest.mark.parametrize("variant", ["raw", "fixed"])
def test_on_cartpole_the_raw_representation_grows_and_the_fixed_config_keeps_L_dyn_bounded(
    cartpole_data, variant
):
    overrides = {**DIVERGING, **(FIX if variant == "fixed" else {})}
    method = build_method("icil", DataSpec.of(cartpole_data), overrides)
    initial = representation_norms(method, method.init(jax.random.PRNGKey(0)).nets.params, cartpole_data)
    params, loss_dyn = policy_updates(method, cartpole_data, steps=300)
    assert all(bool(jnp.isfinite(leaf).all()) for leaf in jax.tree.leaves(params))
    s_norm, eta_norm = representation_norms(method, params, cartpole_data)
    if variant == "raw":
        # the mechanism: nothing fixes the representations' scale, and L_mi and L_inv grow it
        assert eta_norm > 20 * initial[1], (initial, eta_norm)
        assert s_norm > 5 * initial[0], (initial, s_norm)
    else:
        # the dynamics networks see rows of norm sqrt(rep_size) whatever phi and mu give, and the
        # decoder fits the next observation (a constant prediction scores 0.46 on CartPole); measured:
        # 0.010 over the last 100 updates and at most 0.07 after the first 100 (raw: 0.089 and 2.6)
        assert loss_dyn[-100:].mean() < 0.05, loss_dyn[-100:].mean()
        assert loss_dyn[100:].max() < 0.5, loss_dyn[100:].max()


def test_the_search_space_holds_the_choice_and_config_0_stays_the_papers():
    for grid in (
        load_grid("figure3-selected"),
        # reads figure3-selected's spaces, and the committed calibration's choice
        load_grid(
            "calibrated",
            suites=["cartpole"],
            select="train-val",
            chosen_variant=choice_reader(Path(__file__).parents[1] / "results"),
        ),
    ):
        space = grid.selection.space("icil")
        assert space["rep_norm"].kind == "choice" and set(space["rep_norm"].values) == {"none", "layer"}
        assert space["dyn_learning_rate"].kind == "log_uniform"
        assert space["dyn_learning_rate"].values[1] <= ICILConfig().learning_rate  # never above the paper's
        configs = grid.selection.configs("icil")
        assert configs[0] == {}
        icil_cell = next(c for c in grid.cells() if c.method == "icil")
        assert icil_cell.method_config() == ICILConfig(steps=grid.steps).to_dict()
        for overrides in configs[1:]:
            config = ICILConfig.from_dict(overrides)  # every sampled config is a valid one
            assert config.dyn_learning_rate > 0 and config.rep_norm in ("none", "layer")
        assert {c["rep_norm"] for c in configs[1:]} == {"none", "layer"}


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("rep_norm", "batch", "config field 'rep_norm' must be one of none, layer, got 'batch'"),
        ("dyn_learning_rate", -1e-3, "config field 'dyn_learning_rate' must be 0"),
        ("dyn_learning_rate", math.inf, "config field 'dyn_learning_rate' must be 0"),
        ("dyn_learning_rate", "fast", "config field 'dyn_learning_rate' must be a number, got 'fast'"),
    ],
)
def test_bad_values_are_refused_with_the_field_named(field, value, message):
    with pytest.raises(IcilError, match=message):
        ICILConfig.from_dict({field: value})
