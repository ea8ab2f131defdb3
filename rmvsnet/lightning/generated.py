"""Training samples from synthetic scenes generated on the fly, so that no scene repeats often.

A worker draws a scene seed, renders the scene into a scratch folder, yields ``samples_per_scene``
samples of it (random reference views and crops, the :class:`~rmvsnet.lightning.data.MVSDataset`
sample layout) and deletes it. Scene seeds are drawn from ``[seed_low, seed_high)``: keep that range
apart from the tuning (40000–49999) and held-out benchmark (≥ 50000) seeds. The draw is seeded by
``seed`` and the run's start time, so a resumed run sees new scenes instead of replaying the first ones.

What a scene looks like comes from :func:`rmvsnet.data.synthetic.training_scene_options` when the
generator offers it (families, textures, exposure, rigs), else a random kind among ring/walk/stereo.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from torch.utils.data import IterableDataset, get_worker_info

__all__ = ["GeneratedSceneStream", "scene_options"]

TRAIN_SEED_HIGH = 40000  # seeds 40000-49999 tune, >= 50000 are held out for the quality benchmark


def scene_options(seed: int) -> dict:
    """``generate_scene`` keyword arguments of training scene ``seed`` (without ``seed``, ``size`` and the GT
    cloud sizes, which the stream sets)."""
    from rmvsnet.data import synthetic

    fn = getattr(synthetic, "training_scene_options", None)
    if fn is not None:
        opts = dict(fn(seed))
    else:
        rng = np.random.default_rng([seed, 7])
        kind = ("ring", "walk", "stereo")[int(rng.choice(3, p=[0.45, 0.35, 0.2]))]
        opts = {"kind": kind, "num_views": 4 if kind == "stereo" else 8}
    for key in ("size", "seed", "gt_points", "gt_samples"):  # the stream sets these itself
        opts.pop(key, None)
    return opts


class GeneratedSceneStream(IterableDataset):
    """An endless stream of samples from freshly generated scenes.

    Args:
        num_views: N views per sample (reference + best sources).
        num_depth: D hypotheses (inverse or uniform, ``inverse_depth``).
        size: (W, H) of the generated images.
        crop: optional (H, W) random crop (multiples of 4).
        samples_per_scene: samples drawn from a scene before the next one is generated.
        seed_low, seed_high: scene seeds are drawn from this range.
        seed: seeds the draw (together with the start time and the worker id).
        gt_points: GT cloud size written with each scene (the cloud is not used in training).
        scratch_dir: where scenes are rendered (default: a temporary folder).
        family_weights: optional relative frequency of each scene ``kind`` (e.g. ``{"repeat": 2.0}``);
            kinds not named keep weight 1, weight 0 leaves a kind out. Seeds are drawn uniformly and
            accepted with probability ``weight / max(weight)``, so the scenes of a kind stay the same.
    """

    def __init__(
        self,
        num_views: int = 3,
        num_depth: int = 128,
        size: tuple[int, int] = (320, 256),
        crop: tuple[int, int] | None = None,
        inverse_depth: bool = True,
        samples_per_scene: int = 4,
        seed_low: int = 0,
        seed_high: int = TRAIN_SEED_HIGH,
        seed: int = 0,
        gt_points: int = 2000,
        scratch_dir: str | None = None,
        family_weights: dict[str, float] | None = None,
    ):
        super().__init__()
        if not 0 <= seed_low < seed_high:
            raise ValueError(f"need 0 <= seed_low < seed_high, got {seed_low}, {seed_high}")
        self.num_views, self.num_depth, self.size, self.crop = num_views, num_depth, tuple(size), crop
        self.inverse_depth, self.samples_per_scene = inverse_depth, samples_per_scene
        self.seed_low, self.seed_high, self.seed, self.gt_points = seed_low, seed_high, seed, gt_points
        self.scratch_dir = scratch_dir
        weights = {str(k): w for k, w in dict(family_weights or {}).items()}
        bad = {k: w for k, w in weights.items()
               if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0}
        if bad:
            raise ValueError(f"family_weights must be finite non-negative numbers, got {bad}")
        self.family_weights = weights

    def _accept(self, kind: str, u: float) -> bool:
        """Rejection step of the family weighting: accept a ``kind`` with probability weight / max weight
        (kinds not named weigh 1), for a uniform ``u`` in [0, 1)."""
        if not self.family_weights:
            return True
        top = max(1.0, *self.family_weights.values())
        return u * top < self.family_weights.get(kind, 1.0)

    def __iter__(self) -> Iterator[dict]:
        from rmvsnet.data.synthetic import generate_scene
        from rmvsnet.lightning.data import MVSDataset

        info = get_worker_info()
        wid = 0 if info is None else info.id
        rng = np.random.default_rng([self.seed, wid, time.time_ns() % (2**32)])
        scratch = Path(tempfile.mkdtemp(prefix="rmvsnet-train-", dir=self.scratch_dir))
        try:
            rejected = 0
            while True:
                seed = int(rng.integers(self.seed_low, self.seed_high))
                opts = scene_options(seed)
                if not self._accept(str(opts.get("kind")), float(rng.random())):
                    rejected += 1
                    if rejected > 100_000:
                        raise ValueError(f"family_weights {self.family_weights} leave no scene kind to draw")
                    continue
                rejected = 0
                root = scratch / f"scene_{seed}"
                generate_scene(root, seed=seed, size=self.size, num_depth=self.num_depth,
                               gt_points=self.gt_points, gt_samples=20 * self.gt_points, **opts)
                ds = MVSDataset([str(root)], num_views=self.num_views, num_depth=self.num_depth,
                                inverse_depth=self.inverse_depth, crop=self.crop, random_crop=self.crop is not None,
                                seed=int(rng.integers(2**31)))
                for _ in range(self.samples_per_scene):
                    sample = ds[int(rng.integers(len(ds)))]
                    sample["scene_seed"] = seed
                    yield sample
                shutil.rmtree(root, ignore_errors=True)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
