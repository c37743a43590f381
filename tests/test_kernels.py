"""The squared-exponential kernel (mixedplatoon.core.kernels) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mixedplatoon.core.kernels import ScaledPoints, se_kernel, squared_distances


def test_se_kernel_is_the_outputscale_times_exp_of_minus_half_r2():
    r2 = np.array([0.0, 1.0, 4.0])
    np.testing.assert_array_equal(se_kernel(r2), [1.0, math.exp(-0.5), math.exp(-2.0)])
    np.testing.assert_array_equal(se_kernel(r2, 2.0),
                                  [2.0, 2.0 * math.exp(-0.5), 2.0 * math.exp(-2.0)])


def test_se_kernel_writes_into_out_and_leaves_its_input_else():
    r2 = np.array([[2.0, 8.0]])
    kept = se_kernel(r2, 3.0)
    np.testing.assert_array_equal(r2, [[2.0, 8.0]])
    result = se_kernel(r2, 3.0, out=r2)
    assert result is r2
    np.testing.assert_array_equal(r2, kept)
    np.testing.assert_array_equal(r2, [[3.0 * math.exp(-1.0), 3.0 * math.exp(-4.0)]])


def test_squared_distances_of_all_pairs_never_negative():
    a = np.array([[0.0, 0.0], [3.0, 4.0]])
    b = np.array([[0.0, 0.0], [3.0, 0.0]])
    np.testing.assert_allclose(squared_distances(a, b), [[0.0, 9.0], [25.0, 16.0]], atol=1e-12)
    # The expanded form rounds below zero for a point with itself far from the origin.
    far = np.array([[1e8 + 0.1, 1e8 + 0.3]])
    assert squared_distances(far, far)[0, 0] >= 0.0


def test_scaled_points_give_the_ard_kernel_with_one_length_scale_per_input():
    points = ScaledPoints(np.array([[0.0, 0.0], [2.0, 2.0]]), np.array([1.0, 2.0]))
    # r2 = (1/1 - 0)^2 + (0/2 - 0)^2 = 1 and (1 - 2)^2 + (0 - 1)^2 = 2
    np.testing.assert_array_equal(points.unit_kernel(np.array([[1.0, 0.0]])),
                                  [[math.exp(-0.5), math.exp(-1.0)]])


def test_scaled_points_fold_the_half_into_the_sum_to_the_bit():
    rng = np.random.default_rng(0)
    lengthscales = np.array([1.7, 4.3])
    points = ScaledPoints(rng.uniform(0.0, 25.0, (300, 2)), lengthscales)
    x = rng.uniform(-5.0, 30.0, (40, 2))
    diff = points.differences(x)
    assert np.array_equal(points.unit_kernel(x), se_kernel((diff * diff).sum(-1)))
    assert diff.shape == (40, 300, 2)


@pytest.mark.parametrize("outputscale", [1.0, 0.37])
def test_isotropic_and_ard_forms_agree(outputscale):
    rng = np.random.default_rng(1)
    a, b, ls = rng.uniform(0, 10, (5, 2)), rng.uniform(0, 10, (7, 2)), 2.5
    iso = se_kernel(squared_distances(a, b) / ls**2, outputscale)
    ard = outputscale * ScaledPoints(b, np.array([ls, ls])).unit_kernel(a)
    np.testing.assert_allclose(iso, ard, rtol=1e-12)
