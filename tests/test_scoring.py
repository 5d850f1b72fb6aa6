import numpy as np
import pytest
import torch as th

from sb3_vsmbrl import scoring
from sb3_vsmbrl.scoring import SCORERS, get_scorer, reads_rewards, reward_sum, reward_value, value_sum


def chain(H: int, gamma: float, seed: int = 0):
    """Rewards r_0..r_H, a value Q_{H+1} after the horizon and the exact Q_t = r_t + gamma Q_{t+1} of the chain."""
    rng = np.random.default_rng(seed)
    r = rng.normal(size=H + 1)
    q_next = rng.normal()
    q = np.zeros(H + 1)
    for t in reversed(range(H + 1)):
        q[t] = r[t] + gamma * (q[t + 1] if t < H else q_next)
    return r, q, q_next


@pytest.mark.parametrize("H", [0, 1, 4, 9])
@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.99])
def test_value_sum_matches_paper_eq8(H, gamma):
    # Paper eq. 8: with exact Q on a chain, value_sum = sum_t (t+1) gamma^t r_t + (H+1) gamma^(H+1) Q_{H+1}.
    r, q, q_next = chain(H, gamma)
    expected = sum((t + 1) * gamma**t * r[t] for t in range(H + 1)) + (H + 1) * gamma ** (H + 1) * q_next
    got = value_sum(th.tensor(r), th.tensor(q), th.ones(H + 1, dtype=th.float64), gamma)
    assert got.item() == pytest.approx(expected, rel=1e-10, abs=1e-10)


def test_baselines_closed_form():
    H, gamma = 4, 0.9
    r, q, _ = chain(H, gamma, seed=1)
    alive = th.ones(H + 1, dtype=th.float64)
    assert reward_sum(th.tensor(r), th.tensor(q), alive, gamma).item() == pytest.approx(
        sum(gamma**t * r[t] for t in range(H + 1))
    )
    assert reward_value(th.tensor(r), th.tensor(q), alive, gamma).item() == pytest.approx(
        sum(gamma**t * r[t] for t in range(H)) + gamma**H * q[H]
    )


def test_termination_masks_later_terms():
    # Terminated after step 1: only t = 0, 1 count, for every scorer.
    r = th.tensor([1.0, 2.0, 100.0, 100.0])
    q = th.tensor([10.0, 20.0, 1000.0, 1000.0])
    alive = th.tensor([1.0, 1.0, 0.0, 0.0])
    gamma = 0.5
    assert value_sum(r, q, alive, gamma).item() == pytest.approx(10.0 + 0.5 * 20.0)
    assert reward_sum(r, q, alive, gamma).item() == pytest.approx(1.0 + 0.5 * 2.0)
    # reward_value's terminal Q sits at t = H, after the termination: it is masked out too.
    assert reward_value(r, q, alive, gamma).item() == pytest.approx(1.0 + 0.5 * 2.0)


def test_scorers_batch_over_leading_dims():
    x = th.randn(2, 3, 5)
    for fn in SCORERS.values():
        assert fn(x, x, th.ones_like(x), 0.9).shape == (2, 3)


def test_get_scorer_errors():
    assert get_scorer("value_sum") is value_sum
    with pytest.raises(ValueError, match="scoring"):
        get_scorer("value_summ")
    with pytest.raises(ValueError, match="signature"):
        get_scorer(lambda rewards, q_values: rewards.sum(-1))
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        get_scorer(lambda rewards, q_values, alive, gamma: rewards.sum())
    with pytest.raises(ValueError, match="scoring"):
        get_scorer(3)

    def user(rewards, q_values, alive, gamma):
        return (alive * q_values).amax(-1)

    assert get_scorer(user) is user


def test_only_value_sum_leaves_the_rewards_unread():
    assert not reads_rewards(value_sum)
    assert reads_rewards(reward_sum) and reads_rewards(reward_value)
    assert reads_rewards(lambda rewards, q_values, alive, gamma: q_values.sum(-1))  # a user callable: assume it does


def test_discounts_made_in_inference_mode_serve_autograd_later():
    """The scorers' gamma^t are made once and reused: made first inside inference mode (a plan), they must still
    take part in a backward pass outside it, and give the closed form in every dtype."""
    for dtype in (th.float32, th.float64):
        with th.inference_mode():
            value_sum(th.zeros(2, 7, dtype=dtype), th.zeros(2, 7, dtype=dtype), th.ones(2, 7, dtype=dtype), 0.37)
        q = th.ones(2, 7, dtype=dtype, requires_grad=True)
        value_sum(th.zeros(2, 7, dtype=dtype), q, th.ones(2, 7, dtype=dtype), 0.37).sum().backward()
        assert q.grad is not None and q.grad.dtype == dtype
        assert th.allclose(q.grad[0], 0.37 ** th.arange(7, dtype=dtype))
        # not an inference tensor, which autograd could not save for a backward pass that multiplies by it directly
        assert not scoring._discounts(q, 0.37).is_inference()
