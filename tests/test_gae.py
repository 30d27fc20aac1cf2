"""Discounted returns and GAE against hand-computed numbers."""

from __future__ import annotations

import numpy as np
import pytest

from herd_core.rl.gae import batch_targets, discounted_returns, gae_advantages

# A 3-step path: r = (1, 0, 2), V(s_0..s_2) = (0.5, 1.0, 1.5), gamma = 0.9, lambda = 0.8.
R = np.array([1.0, 0.0, 2.0])
V = np.array([0.5, 1.0, 1.5])
GAMMA, LAM = 0.9, 0.8


def test_discounted_returns_by_hand() -> None:
    # R_2 = 2;  R_1 = 0 + 0.9 * 2 = 1.8;  R_0 = 1 + 0.9 * 1.8 = 2.62
    np.testing.assert_allclose(discounted_returns(R, GAMMA), [2.62, 1.8, 2.0], rtol=1e-14)
    # Bootstrapped with V(s_3) = 3:  R_2 = 2 + 2.7 = 4.7;  R_1 = 4.23;  R_0 = 1 + 3.807 = 4.807
    np.testing.assert_allclose(discounted_returns(R, GAMMA, last_value=3.0), [4.807, 4.23, 4.7],
                               rtol=1e-14)


def test_gae_terminated_by_hand() -> None:
    # d_0 = 1 + 0.9*1.0 - 0.5 = 1.4;  d_1 = 0 + 0.9*1.5 - 1.0 = 0.35;  d_2 = 2 + 0 - 1.5 = 0.5
    # gamma*lambda = 0.72:  A_2 = 0.5;  A_1 = 0.35 + 0.72*0.5 = 0.71;  A_0 = 1.4 + 0.72*0.71 = 1.9112
    adv = gae_advantages(R, V, GAMMA, LAM, terminated=True)
    np.testing.assert_allclose(adv, [1.9112, 0.71, 0.5], rtol=1e-14)
    # last_value is ignored for a terminated path
    np.testing.assert_array_equal(gae_advantages(R, V, GAMMA, LAM, True, last_value=99.0), adv)


def test_gae_truncated_by_hand() -> None:
    # V(s_3) = 3 replaces the terminal 0:  d_2 = 2 + 0.9*3 - 1.5 = 3.2
    # A_2 = 3.2;  A_1 = 0.35 + 0.72*3.2 = 2.654;  A_0 = 1.4 + 0.72*2.654 = 3.31088
    adv = gae_advantages(R, V, GAMMA, LAM, terminated=False, last_value=3.0)
    np.testing.assert_allclose(adv, [3.31088, 2.654, 3.2], rtol=1e-14)
    with pytest.raises(ValueError, match="last_value"):
        gae_advantages(R, V, GAMMA, LAM, terminated=False)


def test_gae_limits() -> None:
    # lambda = 1: A = discounted return - V;  lambda = 0: one-step TD errors.
    np.testing.assert_allclose(gae_advantages(R, V, GAMMA, 1.0, True),
                               discounted_returns(R, GAMMA) - V, rtol=1e-14)
    np.testing.assert_allclose(gae_advantages(R, V, GAMMA, 0.0, True), [1.4, 0.35, 0.5],
                               rtol=1e-14)


def test_batch_targets_concatenates_paths() -> None:
    paths = [dict(rewards=R, values=V, terminated=True),
             dict(rewards=R, values=V, terminated=False, last_value=3.0)]
    adv, ret = batch_targets(paths, GAMMA, LAM)
    np.testing.assert_allclose(adv, [1.9112, 0.71, 0.5, 3.31088, 2.654, 3.2], rtol=1e-14)
    np.testing.assert_allclose(ret, [2.62, 1.8, 2.0, 4.807, 4.23, 4.7], rtol=1e-14)
    with pytest.raises(ValueError, match="path 0"):
        batch_targets([dict(rewards=R, values=V, terminated=False)], GAMMA, LAM)
    empty_adv, empty_ret = batch_targets([], GAMMA, LAM)
    assert empty_adv.shape == empty_ret.shape == (0,)


def test_input_validation() -> None:
    with pytest.raises(ValueError, match="same length"):
        gae_advantages(R, V[:2], GAMMA, LAM, True)
    with pytest.raises(ValueError, match="NaN"):
        discounted_returns(np.array([1.0, np.nan]), GAMMA)
    with pytest.raises(ValueError, match="gamma"):
        discounted_returns(R, 1.5)
