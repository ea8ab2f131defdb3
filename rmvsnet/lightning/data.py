"""Datasets and the LightningDataModule: N-view samples from scene folders of any supported layout
(plain, DTU training, BlendedMVS) and from generated synthetic scenes; for ``predict``, one item per
reference view of one scene, sharded across processes (:mod:`rmvsnet.lightning.predict`).

A sample is a dict of tensors:
    images (N, 3, H, W) in [0, 1], reference first; K (N, 3, 3) at image resolution; E (N, 4, 4)
    world→camera; depths (D,) ascending hypotheses; depth_gt (H/4, W/4) (0 = no GT) sampled at the
    feature-map pixel centres; depth_min, depth_max (scalars); view (reference id).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytorch_lightning as pl
import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset

from rmvsnet.data.scene import Scene
from rmvsnet.errors import InputError
from rmvsnet.geometry import depth_hypotheses, intrinsics_crop
from rmvsnet.lightning.predict import ViewPredictionDataset, predicting_model_id, view_prediction_dataloader

__all__ = ["MVSDataset", "MVSDataModule", "SceneSpec", "depth_at_feature_resolution", "open_scene"]


def depth_at_feature_resolution(depth: np.ndarray, factor: int = 4) -> np.ndarray:
    """Nearest sample of a full-resolution depth map at the centres of the 1/``factor`` grid.

    Feature pixel i has its centre at full-resolution coordinate ``factor·(i + 0.5) − 0.5``
    (integer pixel centres), i.e. between pixels ``factor·i + factor/2 − 1`` and ``factor·i + factor/2``;
    we take the latter (an offset of half a full-resolution pixel).
    """
    o = factor // 2
    return np.ascontiguousarray(depth[o::factor, o::factor])


@dataclass
class SceneSpec:
    """Where a scene comes from: a folder (plain or BlendedMVS layout, auto-detected), or a DTU
    training tree with ``scan`` (and ``light``; None = a random light per sample in training)."""

    root: str
    scan: int | None = None
    light: int | None = 3


def open_scene(spec: SceneSpec | str, light: int | None = None) -> Scene:
    if isinstance(spec, str):
        spec = SceneSpec(spec)
    if spec.scan is not None:
        scene = Scene.dtu_train(spec.root, spec.scan, light if light is not None else (spec.light or 3))
    else:
        scene = Scene.from_folder(spec.root)
    scene.check_one_size()  # training batches stack a sample's views
    return scene


class MVSDataset(Dataset):
    """One sample per reference view of each scene.

    Args:
        scenes: scene folders or specs.
        num_views: N (reference + N−1 best sources from pair.txt).
        num_depth: D hypotheses over each view's depth range.
        inverse_depth: inverse-depth (True) or uniform (False, the TF training setting) sampling.
        scale: resize factor applied to images (K follows).
        crop: optional (H, W) crop (multiple of 4); random in training, centred otherwise.
        random_crop: random crop offsets (multiples of 4) instead of centred ones.
        random_light: DTU only: pick one of the 7 lightings at random per sample.
    """

    def __init__(
        self,
        scenes: list[SceneSpec | str],
        num_views: int = 3,
        num_depth: int = 48,
        inverse_depth: bool = False,
        scale: float = 1.0,
        crop: tuple[int, int] | None = None,
        random_crop: bool = False,
        random_light: bool = False,
        seed: int = 0,
    ):
        self.specs = [SceneSpec(s) if isinstance(s, str) else s for s in scenes]
        self.scenes = [open_scene(s) for s in self.specs]
        self.num_views, self.num_depth, self.inverse_depth = num_views, num_depth, inverse_depth
        self.scale, self.crop, self.random_crop, self.random_light = scale, crop, random_crop, random_light
        if crop is not None and (crop[0] % 4 or crop[1] % 4):
            raise InputError(f"crop must be a multiple of 4, got {crop}")
        self.items = [(i, v) for i, s in enumerate(self.scenes) for v in s.ids if s.views[v].sources]
        if not self.items:
            raise InputError("no reference view with source views in the given scenes", self.specs[0].root)
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, idx: int) -> dict:
        si, ref = self.items[idx]
        scene = self.scenes[si]
        spec = self.specs[si]
        if spec.scan is not None and self.random_light:
            scene = Scene.dtu_train(spec.root, spec.scan, int(self.rng.integers(0, 7)), validate=False)
        ids = [ref] + scene.source_ids(ref, self.num_views)
        while len(ids) < self.num_views:  # too few sources: repeat the best one (variance stays valid)
            ids.append(ids[1])
        views = [scene.load_view(v, scale=self.scale, with_depth=(k == 0), num_depth=self.num_depth)
                 for k, v in enumerate(ids)]
        imgs = np.stack([v.image for v in views])  # (N, H, W, 3)
        K = torch.from_numpy(np.stack([v.K for v in views]))
        E = torch.from_numpy(np.stack([v.E for v in views]))
        H, W = imgs.shape[1:3]
        gt = views[0].depth if views[0].depth is not None else np.zeros((H, W), np.float32)
        if self.crop is not None:
            ch, cw = self.crop
            if ch > H or cw > W:
                raise InputError(f"crop {ch}x{cw} is larger than the {H}x{W} image", scene.views[ref].image_path)
            if self.random_crop:
                y0 = int(self.rng.integers(0, (H - ch) // 4 + 1)) * 4
                x0 = int(self.rng.integers(0, (W - cw) // 4 + 1)) * 4
            else:
                y0, x0 = (H - ch) // 8 * 4, (W - cw) // 8 * 4
            imgs = imgs[:, y0 : y0 + ch, x0 : x0 + cw]
            gt = gt[y0 : y0 + ch, x0 : x0 + cw]
            K = intrinsics_crop(K, x0, y0)
        v0 = views[0]
        depths = depth_hypotheses(v0.depth_min, v0.depth_max, self.num_depth, inverse=self.inverse_depth)[0]
        return {
            "images": torch.from_numpy(np.ascontiguousarray(imgs)).permute(0, 3, 1, 2).float(),
            "K": K.float(),
            "E": E.float(),
            "depths": depths.float(),
            "depth_gt": torch.from_numpy(depth_at_feature_resolution(np.ascontiguousarray(gt))).float(),
            "depth_min": torch.tensor(v0.depth_min, dtype=torch.float32),
            "depth_max": torch.tensor(v0.depth_max, dtype=torch.float32),
            "view": torch.tensor(ref),
        }


class MVSDataModule(pl.LightningDataModule):
    """Train/val/test datasets from scene folders, DTU/BlendedMVS trees, or generated synthetic scenes.

    Args:
        train_scenes, val_scenes, test_scenes: scene folders (plain/BlendedMVS) or DTU specs.
        synthetic_dir: where generated scenes go (created in ``prepare_data``); with
        synthetic_train / synthetic_val / synthetic_test: lists of ``{"seed", "kind", "views", "size"}``
        dicts describing scenes to generate (seeds of val/test must differ from train); other keys are
        passed to :func:`rmvsnet.data.synthetic.generate_scene` as options (e.g. ``gt_points``).
        synthetic_stream: train on scenes generated on the fly instead of fixed ones: keyword arguments of
            :class:`~rmvsnet.lightning.generated.GeneratedSceneStream` (``size``, ``samples_per_scene``,
            ``seed_low``/``seed_high``, ...); N, D, crop and inverse_depth come from this module's options.
        num_views / test_num_views: N in training (3) and at validation/test (5).
        num_depth, inverse_depth, scale, crop: see :class:`MVSDataset`.
        predict_scene: the scene folder ``rmvsnet predict`` estimates depth for (test_num_views views per
            reference, images resized by ``scale``; see :class:`~rmvsnet.lightning.predict.ViewPredictionDataset`).
        predict_out: its output folder (``rmvsnet depth``'s layout); views already complete there are
            skipped (resume), and :class:`~rmvsnet.lightning.predict.DepthPredictionWriter` writes there
            unless given a folder of its own.
        predict_views: reference view ids (default: every view with a source).
        predict_num_depth: D; None takes DEPTH_NUM from each cam file, else the resolution formula
            (as ``rmvsnet depth``). predict_auto_depth: always the resolution formula.
        predict_inverse_depth: inverse-depth hypotheses (``rmvsnet depth``'s default) or uniform.
    """

    def __init__(
        self,
        train_scenes: list[str] | None = None,
        val_scenes: list[str] | None = None,
        test_scenes: list[str] | None = None,
        dtu_root: str | None = None,
        dtu_train_scans: list[int] | None = None,
        dtu_val_scans: list[int] | None = None,
        synthetic_dir: str = "data/synthetic",
        synthetic_train: list[dict] | None = None,
        synthetic_val: list[dict] | None = None,
        synthetic_test: list[dict] | None = None,
        synthetic_stream: dict | None = None,
        num_views: int = 3,
        test_num_views: int = 5,
        num_depth: int = 48,
        test_num_depth: int | None = None,
        inverse_depth: bool = False,
        scale: float = 1.0,
        crop: tuple[int, int] | None = None,
        random_light: bool = True,
        batch_size: int = 1,
        num_workers: int = 0,
        predict_scene: str | None = None,
        predict_out: str | None = None,
        predict_views: list[int] | None = None,
        predict_num_depth: int | None = None,
        predict_auto_depth: bool = False,
        predict_inverse_depth: bool = True,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.predict_out = predict_out  # read by DepthPredictionWriter
        self.predict_set: ViewPredictionDataset | None = None

    # -------------------------------------------------------------- synthetic generation
    def _synthetic_roots(self, specs: list[dict] | None) -> list[str]:
        roots = []
        for s in specs or []:
            kind, seed = s.get("kind", "ring"), int(s["seed"])
            size = tuple(s.get("size", (160, 128)))
            views = int(s.get("views", 8))
            roots.append(os.path.join(self.hparams.synthetic_dir, f"{kind}_s{seed}_v{views}_{size[0]}x{size[1]}"))
        return roots

    def prepare_data(self) -> None:
        from rmvsnet.data.synthetic import generate_scene

        for group in ("synthetic_train", "synthetic_val", "synthetic_test"):
            specs = getattr(self.hparams, group) or []
            for s, root in zip(specs, self._synthetic_roots(specs), strict=True):
                if not (Path(root) / "pair.txt").exists():
                    extra = {k: v for k, v in s.items() if k not in ("seed", "views", "size", "kind", "num_depth")}
                    generate_scene(root, seed=int(s["seed"]), num_views=int(s.get("views", 8)),
                                   size=tuple(s.get("size", (160, 128))), kind=s.get("kind", "ring"),
                                   num_depth=int(s.get("num_depth", 128)), **extra)

    def _specs(self, stage: str) -> list:
        h = self.hparams
        plain = {"train": h.train_scenes, "val": h.val_scenes, "test": h.test_scenes}[stage] or []
        synth = self._synthetic_roots({"train": h.synthetic_train, "val": h.synthetic_val,
                                       "test": h.synthetic_test}[stage])
        scans = {"train": h.dtu_train_scans, "val": h.dtu_val_scans, "test": h.dtu_val_scans}[stage] or []
        light = None if stage == "train" else 3
        dtu = [SceneSpec(h.dtu_root, scan=s, light=light) for s in scans] if h.dtu_root else []
        return list(plain) + synth + dtu

    def _dataset(self, stage: str) -> Dataset | None:
        h = self.hparams
        train = stage == "train"
        if train and h.synthetic_stream:
            from rmvsnet.lightning.generated import GeneratedSceneStream

            return GeneratedSceneStream(**dict(h.synthetic_stream), num_views=h.num_views, num_depth=h.num_depth,
                                        inverse_depth=h.inverse_depth, crop=tuple(h.crop) if h.crop else None)
        specs = self._specs(stage)
        if not specs:
            return None
        return MVSDataset(
            specs,
            num_views=h.num_views if train else h.test_num_views,
            num_depth=h.num_depth if train else (h.test_num_depth or h.num_depth),
            inverse_depth=h.inverse_depth,
            scale=h.scale,
            crop=tuple(h.crop) if (h.crop and train) else None,
            random_crop=train,
            random_light=train and h.random_light,
        )

    def predict_dataset(self) -> ViewPredictionDataset:
        """The views of ``predict_scene`` still missing in ``predict_out``, every input checked.

        Raises:
            InputError: no scene or output folder configured, a bad scene, or an unwritable output.
        """
        from rmvsnet.data.io import prepare_output_folder

        h = self.hparams
        if not h.predict_scene or not h.predict_out:
            raise InputError("predict needs a scene and an output folder: pass --data.predict_scene SCENE "
                             "--data.predict_out OUT (see configs/predict.yaml)")
        from rmvsnet.pipeline.depth import check_depth_output

        check_depth_output(h.predict_scene, h.predict_out, ("depths", "cams", "logs"))  # never over the scene
        if h.predict_num_depth is not None and h.predict_num_depth < 2:
            raise InputError(f"data.predict_num_depth must be at least 2, got {h.predict_num_depth}")
        ds = ViewPredictionDataset(h.predict_scene, num_views=h.test_num_views, num_depth=h.predict_num_depth,
                                   views=h.predict_views, inverse_depth=h.predict_inverse_depth,
                                   auto_depth=h.predict_auto_depth, scale=h.scale, skip_complete=h.predict_out,
                                   model_id=predicting_model_id(self))
        for sub in ("depths", "cams", "logs"):  # an unwritable output fails now, not after the first view
            prepare_output_folder(Path(h.predict_out) / sub)
        return ds

    def setup(self, stage: str | None = None) -> None:
        if stage == "predict":
            # every rank lists the missing views here, before any rank writes: Lightning's "post_setup"
            # barrier follows, so all ranks shard the same list
            self.predict_set = self.predict_dataset()
            return
        self.train_set = self._dataset("train")
        self.val_set = self._dataset("val")
        self.test_set = self._dataset("test") or self.val_set

    def _loader(self, ds, shuffle: bool) -> DataLoader:
        if ds is None:
            raise InputError("no scenes configured for this stage "
                             "(data.init_args: train_scenes / synthetic_train / ...)")
        batch_size = self.hparams.batch_size if shuffle else 1
        if isinstance(ds, IterableDataset):  # generated on the fly: already random, endless
            shuffle = False
        return DataLoader(ds, batch_size=batch_size, shuffle=shuffle,
                          num_workers=self.hparams.num_workers, persistent_workers=self.hparams.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, False)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.test_set, False)

    def predict_dataloader(self) -> DataLoader:
        """Batch size 1, rank ``r`` of ``W`` taking views ``r, r + W, …`` (run the Trainer with
        ``use_distributed_sampler=False``)."""
        if self.predict_set is None:
            self.setup("predict")
        assert self.predict_set is not None
        return view_prediction_dataloader(self.predict_set, self.hparams.num_workers)


