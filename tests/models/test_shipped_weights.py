"""The shipped GRU weights load and reach their measured accuracy (docs/RESULTS.md)."""

import pytest
import torch

from rmvsnet.data.scene import Scene
from rmvsnet.data.synthetic import generate_scene
from rmvsnet.errors import InputError
from rmvsnet.models import build_model
from rmvsnet.pipeline.depth import DepthOptions
from rmvsnet.pipeline.depth_eval import evaluate_scene_depths, mean_metrics
from rmvsnet.weights import load_pretrained, save_weights


def test_load_pretrained_and_reject_other_models_weights(tmp_path):
    model = load_pretrained("gru")
    assert sum(p.numel() for p in model.parameters()) == 60936
    path = tmp_path / "wta.pt"
    save_weights(path, build_model("wta"), "wta")
    with pytest.raises(InputError, match="'wta' regularizer"):
        load_pretrained("gru", path)


def test_shipped_gru_beats_zncc_on_a_held_out_scene(tmp_path):
    root = generate_scene(tmp_path / "s", seed=9100, num_views=6, size=(160, 128), kind="ring", num_depth=48,
                          gt_points=5000)
    scene = Scene.from_folder(root)
    opts = DepthOptions(num_views=5, num_depth=48, refine=False)
    gru = mean_metrics(evaluate_scene_depths(scene, load_pretrained("gru"), opts, views=[0, 2, 4]))
    zncc = mean_metrics(evaluate_scene_depths(scene, load_pretrained("zncc"), opts, views=[0, 2, 4]))
    print("gru", gru, "zncc", zncc)
    # measured: see docs/RESULTS.md (ring seeds 9100-9101: gru 0.754, zncc 0.484 within 2 intervals)
    assert gru["within_2_interval"] > zncc["within_2_interval"] + 0.1
    assert gru["within_2_interval"] > 0.6


@pytest.mark.slow
def test_shipped_gru_on_middlebury_motorcycle(tmp_path):
    pytest.importorskip("skimage")
    from rmvsnet.data.middlebury import motorcycle_scene

    scene = Scene.from_folder(motorcycle_scene(tmp_path / "moto", scale=0.5, num_depth=128))
    m = evaluate_scene_depths(scene, load_pretrained("gru"), DepthOptions(num_views=2, num_depth=128, refine=False),
                              views=[0])[0]
    print(m)
    # measured with benchmarks/middlebury.py: MAE 159.1 mm, 0.533 within 2 intervals
    assert m["mae"] < 190 and m["within_2_interval"] > 0.48


@pytest.mark.parametrize("name", ["spatial", "wta", "cnn3d"])
def test_shipped_ablation_weights_load(name):
    """The ablation regularizers trained with the GRU's budget ship too (docs/RESULTS.md, network ablation)."""
    model = load_pretrained(name)
    assert model.regularizer_name == name and not model.training
    fresh = build_model(name)
    # trained, not the initialisation: some weight differs from a fresh model's
    pairs = zip(model.state_dict().values(), fresh.state_dict().values(), strict=True)
    assert any(not torch.equal(a, b) for a, b in pairs)
