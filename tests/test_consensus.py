"""The motion most matches agree on (`tracking.consensus`): RANSAC homography, deterministic."""

import numpy as np

from s3tracker.tracking.consensus import consensus_homography, project

TRUTH = np.array([[1.02, 0.03, 14.0], [-0.02, 0.98, -9.0], [1e-5, -2e-5, 1.0]])


def _matches(n=60, outliers=0.4, seed=0):
    rng = np.random.default_rng(seed)
    src = rng.uniform(0, 640, (n, 2)).astype(np.float32)
    dst = project(TRUTH, src)
    bad = rng.random(n) < outliers
    dst[bad] += rng.uniform(-120, 120, (bad.sum(), 2)).astype(np.float32)    # look-alikes
    return src, dst, bad


def test_the_homography_most_matches_follow_is_found_and_the_look_alikes_are_not_in_it():
    src, dst, bad = _matches()
    model, follow = consensus_homography(src, dst, tol=4.0)
    np.testing.assert_array_equal(follow, np.linalg.norm(project(TRUTH, src) - dst, axis=1) <= 4.0)
    assert follow.sum() >= (~bad).sum()
    probe = np.array([[10, 10], [320, 256], [630, 500]], np.float32)
    np.testing.assert_allclose(project(model, probe), project(TRUTH, probe), atol=1e-2)


def test_the_same_matches_always_give_the_same_answer():
    src, dst, _ = _matches(seed=1)
    a, fa = consensus_homography(src, dst, tol=4.0, seed=7)
    b, fb = consensus_homography(src, dst, tol=4.0, seed=7)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fa, fb)


def test_too_few_points_give_no_model():
    src, dst, _ = _matches(n=3, outliers=0.0)
    model, follow = consensus_homography(src, dst, tol=4.0)
    assert model is None and not follow.any()


def test_project_maps_points_at_infinity_to_nan():
    flat = np.array([[1.0, 0, 0], [0, 1, 0], [1.0, 0, 0]])       # w = x: x = 0 goes to infinity
    out = project(flat, np.array([[0, 5], [2, 4]], np.float32))
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()
