"""The temperature search of scripts/calibrate_weights.py on volumes made here with a known temperature."""

import importlib.util
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

spec = importlib.util.spec_from_file_location(
    "calibrate_weights", Path(__file__).parents[2] / "scripts" / "calibrate_weights.py")
calib = importlib.util.module_from_spec(spec)
spec.loader.exec_module(calib)


def _views(scores: np.ndarray, good: np.ndarray, n_views: int = 2):
    """Tuning views (as benchmarks/confidence.tuning_views yields them) holding log_softmax(scores): scores
    (D, n) split into ``n_views`` views of (D, 1, n / n_views) pixels, every pixel GT-valid."""
    logp = scores - np.log(np.exp(scores - scores.max(0)).sum(0)) - scores.max(0)
    return [SimpleNamespace(logp=part.astype(np.float16)[:, None], valid=np.ones((1, part.shape[1]), bool),
                            good=g[None]) for part, g in zip(np.array_split(logp, n_views, 1),
                                                             np.array_split(good, n_views), strict=True)]


def test_winner_probability_is_the_softmax_of_the_scaled_scores():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(32, 500)) * 3
    z = s - s.max(0)
    for T in (0.5, 1.0, 2.3):
        e = np.exp(s / T - (s / T).max(0))
        want = (e / e.sum(0)).max(0)  # independent: softmax of s / T, then its largest entry
        assert np.allclose(calib.winner_probability(z.astype(np.float32), T), want, rtol=1e-5, atol=0)


def test_recovers_the_temperature_that_maps_candidate_onto_reference():
    """Reference scores s; the candidate states the same depths with scores s * 0.6 (under-confident), so
    its curve equals the reference's at T = 0.6 exactly (up to float16 storage): the search finds it."""
    rng = np.random.default_rng(1)
    D, n = 48, 40000
    sharp = rng.gamma(2.0, 1.5, size=n)  # per-pixel certainty
    s = rng.normal(size=(D, n))
    s[0] += sharp * 2.5  # plane 0 stands out by a pixel-dependent margin
    good = rng.random(n) < 1 / (1 + np.exp(-(sharp - 2.0)))  # certain pixels are right more often
    ref = calib.PooledViews(_views(s, good))
    cand = calib.PooledViews(_views(0.6 * s, good))
    target = ref.curve(1.0)[1]
    assert np.nanmax(np.abs(cand.curve(1.0)[1] - target)) > 0.02  # the candidate starts visibly off
    T = calib.choose_temperature(cand, target)
    print(f"chosen T {T:.4f} (true 0.6)")
    assert T == pytest.approx(0.6, rel=0.02)
    assert np.nanmax(np.abs(cand.curve(T)[1] - target)) < 0.005
    assert math.isclose(calib.choose_temperature(ref, target), 1.0, rel_tol=0.02)


def test_a_reference_no_temperature_reaches_ends_at_a_bound():
    """A reference far less precise than the candidate at every threshold (its right pixels are a coin toss): no
    T brings the curves together, the search runs to its lower end, and ``at_bound`` flags it (the script then
    writes nothing); the matched case above is not flagged."""
    rng = np.random.default_rng(2)
    D, n = 48, 40000
    sharp = rng.gamma(2.0, 1.5, size=n)
    s = rng.normal(size=(D, n))
    s[0] += sharp * 2.5
    good = rng.random(n) < 1 / (1 + np.exp(-(sharp - 2.0)))
    cand = calib.PooledViews(_views(s, good))
    poor = calib.PooledViews(_views(s, rng.random(n) < 0.3))  # same confidences, 30 % right whatever they say
    T = calib.choose_temperature(cand, poor.curve(1.0)[1])
    print(f"chosen T {T:.4f}, bounds {calib.T_BOUNDS}")
    assert calib.at_bound(T) and T < 0.21
    assert not calib.at_bound(calib.choose_temperature(cand, cand.curve(1.0)[1]))
