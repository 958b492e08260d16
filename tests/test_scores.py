"""The sampled held-out scores (hil/train/scores.py) on tiny synthetic models whose answer is known."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from hil.train.scores import K_BEST, ScoreSums, mixture_logpdf, score, strategy_modes

STEPS = 10


class Model:
    """A model of trajectories ``(n_steps, 3)`` at a point per strategy: context columns 0-1 are the
    strategy one-hot; strategy 0 sits at ``+centre``, strategy 1 at ``-centre`` (``centre=0``: one
    mode at the origin). Samples scatter about it by ``sigma`` per coordinate."""

    def __init__(self, centre: float, sigma: float) -> None:
        self.centre, self.sigma = centre, sigma

    def generate(self, context: Any) -> Any:
        ctx = np.atleast_2d(context)
        sign = np.where(ctx[:, 0] > 0.5, 1.0, -1.0)
        return np.broadcast_to((sign * self.centre)[:, None, None], (len(ctx), STEPS, 3)).copy()

    def sample(self, context: Any, n: int = 16, seed: int | None = 0, predictive: bool = False) -> Any:
        mean = self.generate(context)
        rng = np.random.default_rng(seed)
        return mean[:, None] + self.sigma * rng.standard_normal((len(mean), n, STEPS, 3))


def _two_ways(n_held: int) -> Any:
    """Modes of two ways, the first (at ``+centre``) trained on twice as often as the second."""
    train = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]] * 2)
    held = np.tile([0.0, 1.0], (n_held, 1))  # its one-hot is never read
    return strategy_modes(held, train, (0, 1))


def test_strategy_modes_weigh_the_training_strategies_and_ignore_the_held_out_label() -> None:
    train = np.array([[5.0, 1.0, 0.0], [6.0, 1.0, 0.0], [7.0, 0.0, 1.0]])
    held = np.array([[9.0, 0.0, 1.0]])
    modes = strategy_modes(held, train, (1, 2))
    assert modes.contexts.shape == (1, 2, 3)
    by_way = {tuple(c[1:]): w for c, w in zip(modes.contexts[0], modes.weights, strict=True)}
    assert by_way == {(1.0, 0.0): pytest.approx(2 / 3), (0.0, 1.0): pytest.approx(1 / 3)}
    assert np.all(modes.contexts[0, :, 0] == 9.0)  # the rest of the context is the held-out one's
    one = strategy_modes(held, train, ())
    assert one.contexts.shape == (1, 1, 3) and one.weights.tolist() == [1.0]


def test_min_ade_finds_the_right_mode_of_a_two_mode_mixture() -> None:
    modes = _two_ways(4)
    truth = np.full((4, STEPS, 3), -1.0)  # the second, less demonstrated way
    sums = score(Model(centre=1.0, sigma=0.01), truth, modes, seed=0)
    m = sums.means()
    assert m["min_ade_m"] < 0.05 and m["min_fde_m"] < 0.06  # one of 6 draws took the right way
    # The most likely way is the first, the wrong one here: its mean is 2 m off on every axis.
    assert m["mode_rmse_m"] == pytest.approx(2.0 * np.sqrt(3), rel=1e-9)
    assert sums.segments == 4 and sums.points == 4 * STEPS and K_BEST == 6


def test_nll_prefers_the_mixture_to_one_wide_mode() -> None:
    modes = _two_ways(8)
    rng = np.random.default_rng(1)
    truth = -1.0 + 0.01 * rng.standard_normal((8, STEPS, 3))
    mixture = score(Model(centre=1.0, sigma=0.01), truth, modes, seed=0).means()["nll"]
    wide = score(Model(centre=0.0, sigma=1.0), truth, modes, seed=0).means()["nll"]
    narrow_wrong = score(Model(centre=0.0, sigma=0.01), truth, modes, seed=0).means()["nll"]
    assert mixture < wide < narrow_wrong


def test_mixture_logpdf_is_the_gaussian_density_for_one_mode() -> None:
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(2)
    samples = rng.standard_normal((1, 1, 50, 2, 3)) * [0.1, 0.2, 0.3]
    truth = np.array([[[0.05, -0.1, 0.2], [0.0, 0.0, 0.0]]])
    got = mixture_logpdf(samples, np.ones(1), truth)
    for t in range(2):
        s = samples[0, 0, :, t]
        want = multivariate_normal(s.mean(0), np.cov(s.T) + 1e-6 * np.eye(3)).logpdf(truth[0, t])
        assert got[0, t] == pytest.approx(want, rel=1e-9)


def test_coverage_is_ninety_percent_when_calibrated_and_low_when_overconfident() -> None:
    """Held-out positions drawn from the model's own distribution: 90 % inside its 90 % interval
    (12,000 coordinates, a standard error of 0.3 points; interval ends at numpy's default ranks
    would cover 87.6 % of them with 64 samples)."""
    modes = strategy_modes(np.zeros((400, 2)), np.zeros((3, 2)), ())
    rng = np.random.default_rng(3)
    truth = 0.05 * rng.standard_normal((400, STEPS, 3)) - 1.0  # the model's own distribution
    calibrated = score(Model(centre=1.0, sigma=0.05), truth, modes, seed=4).means()["coverage90"]
    overconfident = score(Model(centre=1.0, sigma=0.015), truth, modes, seed=4).means()["coverage90"]
    assert calibrated == pytest.approx(0.90, abs=0.01)
    assert overconfident < 0.5


def test_score_sums_pool_exactly() -> None:
    a = score(Model(1.0, 0.01), np.full((1, STEPS, 3), -1.0), _two_ways(1), seed=0)
    b = ScoreSums.of(a.as_tuple())
    assert b == a
    total = ScoreSums()
    total.add(a)
    total.add(b)
    assert total.points == 2 * a.points and total.means()["nll"] == pytest.approx(a.means()["nll"])
