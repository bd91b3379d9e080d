import numpy as np
import pytest
from sklearn.metrics import average_precision_score, roc_auc_score

from icil.evaluation.metrics import action_matching


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_binary_metrics_match_scikit_learn(seed):
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 2, 400)
    p1 = np.clip(np.round(rng.random(400) * 0.7 + 0.3 * actions, 2), 0, 1)  # rounded: ties
    got = action_matching(actions, np.stack([1 - p1, p1], axis=1))
    assert got["acc"] == pytest.approx(((p1 > 0.5) == actions).mean())
    assert got["auc"] == pytest.approx(roc_auc_score(actions, p1))
    assert got["apr"] == pytest.approx(average_precision_score(actions, p1))


def test_multiclass_one_vs_rest_matches_scikit_learn():
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 4, 500)
    logits = rng.normal(size=(500, 4)) + np.eye(4)[actions]
    probabilities = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    got = action_matching(actions, probabilities)
    assert got["auc"] == pytest.approx(roc_auc_score(actions, probabilities, multi_class="ovr"))
    onehot = np.eye(4)[actions]
    assert got["apr"] == pytest.approx(average_precision_score(onehot, probabilities, average="macro"))
    assert got["acc"] == pytest.approx((probabilities.argmax(1) == actions).mean())
