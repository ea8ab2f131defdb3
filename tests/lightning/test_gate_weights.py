"""The weight-promotion rule of scripts/gate_weights.py on hand-made benchmark rows."""

import importlib.util
from pathlib import Path

spec = importlib.util.spec_from_file_location("gate_weights", Path(__file__).parents[2] / "scripts" / "gate_weights.py")
gate = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gate)


def _row(mean, moto, cov, hull):
    return {"synthetic_mean_within_1pct": mean, "families": {"objects": {"within_1pct": mean}},
            "real": {"motorcycle": {"within_1pct": moto}, "dtu": {"coverage": cov, "in_hull": hull}}}


def test_promotes_only_when_synthetic_rises_and_no_real_row_falls_by_more_than_002():
    base = _row(0.50, 0.60, 0.45, 0.55)
    assert gate.compare(_row(0.52, 0.59, 0.44, 0.54), base)[0]  # small real dips are allowed
    assert not gate.compare(_row(0.50, 0.60, 0.45, 0.55), base)[0]  # equal is not a rise
    assert not gate.compare(_row(0.60, 0.57, 0.45, 0.55), base)[0]  # Motorcycle falls by 0.03
    assert not gate.compare(_row(0.60, 0.60, 0.45, 0.52), base)[0]  # in-hull falls by 0.03
    ok, lines = gate.compare(_row(0.55, 0.60, 0.45, 0.55), {**base, "real": {}})
    assert not ok and any("cannot be checked" in line for line in lines)  # a real row missing from one run keeps
