"""Source-view selection by the piecewise-Gaussian triangulation-angle score of MVSNet.

For views i, j and each 3D point p seen by both, θ is the angle (degrees) between the rays
C_i→p and C_j→p; the pair's score is Σ_p G(θ) with
``G(θ) = exp(−(θ − θ0)² / (2σ1²))`` for θ ≤ θ0 and ``exp(−(θ − θ0)² / (2σ2²))`` otherwise
(θ0 = 5°, σ1 = 1, σ2 = 10).
"""

from __future__ import annotations

import torch

from rmvsnet.geometry._checks import check_shape

__all__ = ["view_selection_scores", "select_source_views"]


def view_selection_scores(
    points: torch.Tensor,
    centers: torch.Tensor,
    visible: torch.Tensor,
    theta0: float = 5.0,
    sigma1: float = 1.0,
    sigma2: float = 10.0,
) -> torch.Tensor:
    """Pairwise view scores.

    Args:
        points: (P, 3) world points. centers: (V, 3) camera centres.
        visible: (V, P) bool, point p observed in view v.
        theta0, sigma1, sigma2: the score's parameters in degrees.

    Returns:
        (V, V) symmetric scores, zero on the diagonal.

    Example:
        >>> pts = torch.tensor([[0.0, 0.0, 10.0]], dtype=torch.float64)
        >>> c = torch.tensor([[0.0, 0.0, 0.0], [0.8749, 0.0, 0.0]], dtype=torch.float64)  # ~5 deg apart
        >>> s = view_selection_scores(pts, c, torch.ones(2, 1, dtype=torch.bool))
        >>> round(s[0, 1].item(), 3)
        1.0
    """
    check_shape(points, ["P", 3], "points")
    check_shape(centers, ["V", 3], "centers")
    check_shape(visible, ["V", "P"], "visible")
    rays = points[None] - centers[:, None]  # (V, P, 3)
    rays = rays / rays.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    V = centers.shape[0]
    scores = torch.zeros(V, V, dtype=points.dtype, device=points.device)
    vis = visible.to(points.dtype)
    for i in range(V):
        cos = (rays[i : i + 1] * rays).sum(-1).clamp(-1, 1)  # (V, P)
        theta = torch.rad2deg(torch.arccos(cos))
        sigma = torch.where(theta <= theta0, torch.full_like(theta, sigma1), torch.full_like(theta, sigma2))
        g = torch.exp(-((theta - theta0) ** 2) / (2 * sigma**2))
        scores[i] = (g * vis[i : i + 1] * vis).sum(-1)
    scores.fill_diagonal_(0)
    return scores


def select_source_views(scores: torch.Tensor, num_sources: int = 10) -> list[list[tuple[int, float]]]:
    """Best ``num_sources`` source views per view (score > 0, best first).

    Example:
        >>> select_source_views(torch.tensor([[0.0, 2.0, 1.0], [2.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), 2)
        [[(1, 2.0), (2, 1.0)], [(0, 2.0)], [(0, 1.0)]]
    """
    check_shape(scores, ["V", "V"], "scores")
    out = []
    for i in range(scores.shape[0]):
        order = torch.argsort(scores[i], descending=True, stable=True)
        out.append([(int(j), float(scores[i, j])) for j in order[:num_sources] if j != i and scores[i, j] > 0])
    return out
