"""The rule that decides whether candidate weights replace the shipped ones (issue #15).

Compares two ``benchmarks/quality.py --json`` results run with the same settings: the candidate's row
(``candidate``, from ``--weights``) against the shipped model's row (``gru`` by default). The candidate
passes when its mean within-1 % over the synthetic families rises and no real-data figure (Motorcycle
within 1 %, DTU mask coverage and in-hull fraction) falls by more than 0.02; a real figure missing from
either run (e.g. the DTU photos not found) keeps the shipped weights. Prints the comparison; exit code
0 = promote, 1 = keep the shipped weights.

    python benchmarks/quality.py --quick --models candidate --weights training/finetune_gru/last.ckpt --json cand.json
    python scripts/gate_weights.py cand.json shipped.json [--base-model gru]
    python scripts/export_weights.py training/finetune_gru/last.ckpt rmvsnet/weights/rmvsnet_gru.pt   # if it passed
"""

from __future__ import annotations

import argparse
import json
import sys

REAL_TOLERANCE = 0.02
REAL_FIGURES = (("motorcycle", "within_1pct"), ("dtu", "coverage"), ("dtu", "in_hull"))


def compare(cand: dict, base: dict) -> tuple[bool, list[str]]:
    """(passes, report lines) for two model rows of a quality JSON."""
    lines, ok = [], True
    c, b = cand["synthetic_mean_within_1pct"], base["synthetic_mean_within_1pct"]
    rises = c > b
    ok &= rises
    lines.append(f"synthetic mean within 1 %: {b:.3f} -> {c:.3f} ({'rises' if rises else 'does not rise'})")
    for fam in sorted(base.get("families", {})):
        if fam in cand.get("families", {}):
            lines.append(f"  {fam:8s} {base['families'][fam]['within_1pct']:.3f} -> "
                         f"{cand['families'][fam]['within_1pct']:.3f}")
    for where, key in REAL_FIGURES:
        bv = base.get("real", {}).get(where, {}).get(key)
        cv = cand.get("real", {}).get(where, {}).get(key)
        if bv is None or cv is None:  # a real row that was not measured cannot be shown not to fall
            ok = False
            lines.append(f"{where} {key}: not in both runs, so the rule cannot be checked (keep)")
            continue
        falls = cv < bv - REAL_TOLERANCE
        ok &= not falls
        lines.append(f"{where} {key}: {bv:.3f} -> {cv:.3f}{' (falls by more than 0.02)' if falls else ''}")
    return ok, lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("candidate", help="quality JSON with a 'candidate' row")
    p.add_argument("base", help="quality JSON with the shipped model's row")
    p.add_argument("--candidate-model", default="candidate")
    p.add_argument("--base-model", default="gru")
    a = p.parse_args(argv)
    with open(a.candidate) as f:
        cand = json.load(f)
    with open(a.base) as f:
        base = json.load(f)
    for name, run in (("candidate", cand), ("base", base)):
        if run["config"].get("seeds") != cand["config"].get("seeds") or run["config"].get("num_depth") != \
                cand["config"].get("num_depth"):
            print(f"{name} run used other scenes or D; compare runs with the same settings", file=sys.stderr)
            return 2
    ok, lines = compare(cand["models"][a.candidate_model], base["models"][a.base_model])
    print("\n".join(lines))
    print("PROMOTE" if ok else "KEEP the shipped weights")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
