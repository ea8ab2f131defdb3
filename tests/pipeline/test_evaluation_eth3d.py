"""ETH3D's protocol (``rmvsnet evaluate --eth3d PROJECT``) on generated laser scans written as the benchmark
ships them (scan PLYs in their scanner's frame, a MeshLab ``scan_alignment.mlp`` with their poses), against
a brute-force re-implementation (every reconstruction point against every scan point, in the global frame,
voxel averages by dictionary)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from rmvsnet.cli import main
from rmvsnet.data.benchmarks import eth3d_project, read_meshlab_project
from rmvsnet.errors import InputError
from rmvsnet.pipeline.evaluation.eth3d import (
    BEAM_DIVERGENCE_DEG,
    BEAM_START_RADIUS,
    ETH3D_TOLERANCES,
    eth3d_accuracy,
    eth3d_completeness,
    evaluate_eth3d,
)
from rmvsnet.pipeline.evaluation.tanks import transform_points
from rmvsnet.pipeline.pointcloud import read_ply, write_ply


def scanner_pose(centre, seed) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()  # the scan frame's axes are arbitrary
    T[:3, 3] = centre
    return T


def make_scans(rng):
    """Two scanners above the plane z = 0 (global), each sampling it on a grid; points in scanner frames."""
    xy = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 21), np.linspace(-0.5, 0.5, 21)), -1).reshape(-1, 2)
    scans = []
    for k, centre in enumerate(([0.0, 0.0, 2.0], [0.9, -0.3, 1.5])):
        T = scanner_pose(centre, k + 3)
        g = np.column_stack([xy + rng.normal(0, 0.003, xy.shape), np.zeros(len(xy))])
        local = transform_points(g, np.linalg.inv(T))
        scans.append((local, T))
    return scans


def make_reconstruction(scans, rng):
    """Points near the surface along scan rays (accurate), in front of it (free space: inaccurate), behind
    it (unobserved at small tolerances), and far away from every beam (unobserved)."""
    local, T = scans[0]
    g = transform_points(local, T)
    w = g - T[:3, 3]
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    idx = rng.permutation(len(g))
    on = g[idx[:150]] + w[idx[:150]] * rng.uniform(-0.03, 0.03, (150, 1)) + rng.normal(0, 0.0002, (150, 3))
    front = g[idx[150:200]] - 0.3 * w[idx[150:200]]
    behind = g[idx[200:240]] + 0.3 * w[idx[200:240]]
    far = rng.uniform(-0.5, 0.5, (30, 3)) + [4.0, 0, 0]
    return np.concatenate([on, front, behind, far]), {"on": slice(0, 150), "front": slice(150, 200),
                                                      "behind": slice(200, 240), "far": slice(240, 270)}


def voxel_average(points, good, valid, voxel):
    """Mean over the voxels of two grids (shift 0 and 0.5) of good / valid, voxels with a valid point."""
    out = []
    for t in range(good.shape[1]):
        total, cells = 0.0, 0
        for shift in (0.0, 0.5):
            acc: dict[tuple, list[int]] = {}
            for x, gd, vd in zip(points, good[:, t], valid[:, t], strict=True):
                key = tuple(int(math.floor(c / voxel + shift)) for c in x)
                a = acc.setdefault(key, [0, 0])
                a[0] += int(gd)
                a[1] += int(vd)
            for gd, vd in acc.values():
                if vd:
                    total += gd / vd
                    cells += 1
        out.append(total / cells if cells else 0.0)
    return np.array(out)


def brute_accuracy(scans, rec, tol, voxel, beam0, div_deg):
    tol = np.sort(np.asarray(tol))
    n = len(rec)
    accurate = np.zeros((n, len(tol)), dtype=bool)
    in_front = np.zeros(n, dtype=bool)
    for local, T in scans:
        g = transform_points(local, T)
        c = T[:3, 3]
        w = (g - c) / np.linalg.norm(g - c, axis=1, keepdims=True)  # ray directions, global frame
        q = rec - c
        along = q @ w.T  # (N, M)
        rng = np.linalg.norm(q, axis=1, keepdims=True)
        ray2 = rng**2 - along**2
        beam = beam0 + rng * math.tan(math.radians(div_deg))
        in_beam = (along >= 0) & (ray2 <= beam**2)
        dist = torch.cdist(torch.from_numpy(rec), torch.from_numpy(g)).numpy()
        for t, tv in enumerate(tol):
            accurate[:, t] |= (in_beam & (dist <= tv)).any(1)
        in_front |= (in_beam & (along < np.linalg.norm(g - c, axis=1)[None])).any(1)
    inaccurate = ~accurate & in_front[:, None]
    cls = np.where(accurate, 1, np.where(inaccurate, 0, -1))
    return voxel_average(rec, accurate, accurate | inaccurate, voxel), cls


def threshold_margin(scans, rec, tol, beam0, div_deg):
    """Per reconstruction point: how close any of brute_accuracy's comparisons came to its threshold
    (distance vs tolerance, ray offset vs beam, position along the ray vs 0 and the scan point's range).
    Only a point within rounding of one may be classed differently by another computation."""
    m = np.full(len(rec), np.inf)
    for local, T in scans:
        g = transform_points(local, T)
        c = T[:3, 3]
        w = (g - c) / np.linalg.norm(g - c, axis=1, keepdims=True)
        q = rec - c
        along = q @ w.T
        rng = np.linalg.norm(q, axis=1, keepdims=True)
        beam = beam0 + rng * math.tan(math.radians(div_deg))
        dist = torch.cdist(torch.from_numpy(rec), torch.from_numpy(g)).numpy()
        gaps = [np.abs(rng**2 - along**2 - beam**2), np.abs(along), np.abs(along - np.linalg.norm(g - c, axis=1)[None])]
        gaps += [np.abs(dist - tv) for tv in tol]
        m = np.minimum(m, np.min([x.min(1) for x in gaps], axis=0))
    return m


@pytest.mark.parametrize("beam0", [BEAM_START_RADIUS, 0.03])
def test_accuracy_matches_brute_force(beam0):
    rng = np.random.default_rng(0)
    scans = make_scans(rng)
    rec, part = make_reconstruction(scans, rng)
    acc, cls = eth3d_accuracy(scans, rec, ETH3D_TOLERANCES, 0.05, beam0, BEAM_DIVERGENCE_DEG)
    want_acc, want_cls = brute_accuracy(scans, rec, ETH3D_TOLERANCES, 0.05, beam0, BEAM_DIVERGENCE_DEG)
    # classes from two computations: they may differ only where a comparison lies within rounding of its
    # threshold (float64: 1e-9 of these metre-scale quantities)
    differ = (cls != want_cls).any(1)
    margin = threshold_margin(scans, rec, ETH3D_TOLERANCES, beam0, BEAM_DIVERGENCE_DEG)
    print(f"classes differ at {int(differ.sum())} of {len(rec)} points; smallest threshold margin {margin.min():.2e}")
    assert (margin[differ] < 1e-9).all()
    assert np.allclose(acc, want_acc, rtol=1e-12, atol=1e-12) or differ.any()
    t1 = 1  # 2 cm
    assert (cls[part["front"], t1] == 0).all()  # seen through by the laser: inaccurate
    assert (cls[part["behind"], t1] == -1).all() and (cls[part["behind"], -1] == 1).all()  # 30 cm behind, 50 cm tol
    assert (cls[part["far"]] == -1).all()
    assert (cls[part["on"], -1] == 1).all()
    assert 0 < acc[0] < acc[-1] <= 1


def test_completeness_matches_brute_force():
    rng = np.random.default_rng(1)
    scans = make_scans(rng)
    rec, _ = make_reconstruction(scans, rng)
    merged = np.concatenate([transform_points(p, T) for p, T in scans])
    got = eth3d_completeness(merged, rec, ETH3D_TOLERANCES, 0.05)
    d = torch.cdist(torch.from_numpy(merged), torch.from_numpy(rec)).numpy().min(1)
    complete = d[:, None] <= np.array(ETH3D_TOLERANCES)[None]
    want = voxel_average(merged, complete, np.ones_like(complete), 0.05)
    assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
    assert 0 < got[0] < got[-1] <= 1


def write_project(root, scans):
    d = root / "dslr_scan_eval"
    d.mkdir(parents=True)
    meshes = []
    for k, (local, T) in enumerate(scans):
        write_ply(d / f"scan{k + 1}.ply", local)
        mat = "\n".join(" ".join(f"{v:.17g}" for v in row) + " " for row in T)
        meshes.append(f' <MLMesh label="scan{k + 1}.ply" filename="scan{k + 1}.ply">\n  <MLMatrix44>\n{mat}\n'
                      "</MLMatrix44>\n </MLMesh>")
    (d / "scan_alignment.mlp").write_text("<!DOCTYPE MeshLabDocument>\n<MeshLabProject>\n <MeshGroup>\n"
                                          + "\n".join(meshes) + "\n </MeshGroup>\n <RasterGroup/>\n</MeshLabProject>\n")


def test_eth3d_protocol_through_the_cli(tmp_path, capsys):
    rng = np.random.default_rng(2)
    scans = make_scans(rng)
    rec, _ = make_reconstruction(scans, rng)
    write_project(tmp_path / "scene", scans)
    write_ply(tmp_path / "rec.ply", rec)
    assert main(["evaluate", str(tmp_path / "rec.ply"), "--eth3d", str(tmp_path / "scene"), "--json"]) == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert got["protocol"] == "eth3d" and got["tolerances"] == list(ETH3D_TOLERANCES)
    # the same files read back (PLY stores float32) through the brute force
    loaded = [(read_ply(p)[0], T) for p, T in read_meshlab_project(eth3d_project(tmp_path / "scene"))]
    rec32, _ = read_ply(tmp_path / "rec.ply")
    acc, _ = brute_accuracy(loaded, rec32, ETH3D_TOLERANCES, 0.01, BEAM_START_RADIUS, BEAM_DIVERGENCE_DEG)
    merged = np.concatenate([transform_points(p, T) for p, T in loaded])
    d = torch.cdist(torch.from_numpy(merged), torch.from_numpy(rec32)).numpy().min(1)
    complete = d[:, None] <= np.array(ETH3D_TOLERANCES)[None]
    comp = voxel_average(merged, complete, np.ones_like(complete), 0.01)
    assert np.allclose(got["accuracy"], acc, atol=1e-6) and np.allclose(got["completeness"], comp, atol=1e-6)
    f1 = 2 * acc * comp / (acc + comp)
    assert np.allclose(got["f1"], f1, atol=1e-6)
    direct = evaluate_eth3d(rec32, loaded, tolerances=(0.05, 0.01))
    assert direct["tolerances"] == [0.01, 0.05]
    assert direct["accuracy"] == pytest.approx([acc[0], acc[2]], abs=1e-9)
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "rec.ply"), "--eth3d", str(tmp_path / "scene"), "--json",
                 "--tolerances", "0.02,0.1"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["tolerances"] == [0.02, 0.1]


def test_eth3d_errors(tmp_path, capsys):
    rng = np.random.default_rng(3)
    scans = make_scans(rng)
    write_project(tmp_path / "scene", scans)
    write_ply(tmp_path / "rec.ply", rng.random((20, 3)))
    mlp = tmp_path / "scene" / "dslr_scan_eval" / "scan_alignment.mlp"
    (tmp_path / "scene" / "dslr_scan_eval" / "scan2.ply").unlink()
    cases = [
        (["--eth3d", str(tmp_path / "scene")], "scan2.ply"),
        (["--eth3d", str(tmp_path / "nowhere")], "nowhere"),
        (["--eth3d", str(mlp), "--tolerances", "0.1,-2"], "tolerances"),
        (["--eth3d", str(mlp), "--tau", "0.1"], "--tau"),
    ]
    for extra, needle in cases:
        capsys.readouterr()
        assert main(["evaluate", str(tmp_path / "rec.ply"), *extra]) == 2, extra
        err = capsys.readouterr().err
        errors = [line for line in err.splitlines() if "error:" in line]  # argparse prints its usage above
        assert len(errors) == 1 and needle in errors[0] and "Traceback" not in err, (extra, err)
    mlp.write_text("<MeshLabProject><MeshGroup><MLMesh filename='a.ply'><MLMatrix44>1 0 0</MLMatrix44></MLMesh>"
                   "</MeshGroup></MeshLabProject>")
    with pytest.raises(InputError, match="scan_alignment.mlp.*3 numbers"):
        read_meshlab_project(mlp)
    mlp.write_text("<MeshLabProject><MeshGroup>")
    with pytest.raises(InputError, match="scan_alignment.mlp.*XML"):
        read_meshlab_project(mlp)
