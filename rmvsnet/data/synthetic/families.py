"""Scene families for training and benchmarking, and the random draw of one training scene.

Seed ranges (a convention every user of the generator keeps, so no scene is trained on and scored):

* ``0 .. 39999``: training (:func:`training_scene_options` draws one scene per seed);
* ``40000 .. 49999`` (:data:`TUNING_SEEDS`): tuning and validation (choosing between training recipes);
* ``>= 50000`` (:data:`HELDOUT_SEED_START`): held-out benchmark scenes (``benchmarks/quality.py``),
  never used for training or tuning.

A data loader can generate a fresh scene per seed on the fly::

    opts = training_scene_options(seed)
    generate_scene(folder, **opts)
"""

from __future__ import annotations

import numpy as np

__all__ = ["FAMILIES", "TRAINING_FAMILIES", "HELDOUT_SEED_START", "TUNING_SEEDS", "training_scene_options"]

# The benchmark's families (each a ``kind`` of generate_scene).
FAMILIES = ("objects", "walk", "wide", "lowtex", "repeat")
# Training draws these in turn (the rectified small-baseline rig too, for two-view stereo pairs).
TRAINING_FAMILIES = FAMILIES + ("stereo",)
TUNING_SEEDS = range(40000, 50000)
HELDOUT_SEED_START = 50000
_STREAM = 0x7EA1  # the options' own random stream (scene content draws from the scene's streams)


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def training_scene_options(seed: int) -> dict:
    """Keyword arguments of :func:`rmvsnet.data.synthetic.generate_scene` for one random training scene.

    The family cycles through :data:`TRAINING_FAMILIES` with the seed (every family equally often over
    any run of consecutive seeds); views (5–8), texture scale (0.4–2.5×), camera spacing (0.6–1.6×),
    photometric variation between views (exposure, gamma, white balance, noise, blur; strength
    0.3–1.6) and the depth range's margin (1–15 %) are drawn from ``seed``. Images are 320×256 with one
    ray per pixel and a small GT cloud, to generate fast; a caller may override any key (e.g.
    ``size`` or ``num_depth``). Seeds >= 40000 are reserved (module docstring) but accepted.

    Example:
        >>> o = training_scene_options(7)
        >>> o["kind"] in TRAINING_FAMILIES, o["seed"], 5 <= o["num_views"] <= 8
        (True, 7, True)
        >>> training_scene_options(7) == o
        True
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _STREAM]))
    return {
        "seed": int(seed),
        "kind": TRAINING_FAMILIES[int(seed) % len(TRAINING_FAMILIES)],
        "num_views": int(rng.integers(5, 9)),
        "size": (320, 256),
        "texture_scale": _log_uniform(rng, 0.4, 2.5),
        "baseline_scale": _log_uniform(rng, 0.6, 1.6),
        "photometric_jitter": float(rng.uniform(0.3, 1.6)),
        "depth_margin": float(rng.uniform(0.01, 0.15)),
        "supersample": 1,
        "gt_points": 5000,
        "gt_samples": 100_000,
    }
