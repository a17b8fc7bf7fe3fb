"""k-means with k-means++ initialisation in torch: seeded, deterministic, GPU when present.

Pure functions over tensors; no I/O.
"""

from __future__ import annotations

import dataclasses
import math

import torch


@dataclasses.dataclass(frozen=True)
class KMeansResult:
    centers: torch.Tensor  # (K, D)
    labels: torch.Tensor  # (N,)
    inertia: float  # sum of squared distances of the points to their centres
    iterations: int


def kmeans_plus_plus(x: torch.Tensor, k: int, generator: torch.Generator) -> torch.Tensor:
    """Greedy k-means++ seeding: indices (K,) of the initial centres.

    The first centre is uniform; for each next one, ``2 + int(ln k)`` candidates are drawn with
    probability proportional to the squared distance to the nearest chosen centre (Arthur &
    Vassilvitskii 2007) and the one that lowers the total squared distance most is kept (the
    greedy variant that scikit-learn also uses).
    """
    n = x.shape[0]
    trials = 2 + int(math.log(k))
    first = int(torch.randint(n, (1,), generator=generator).item())
    chosen = [first]
    d2 = ((x - x[first]) ** 2).sum(dim=1)
    for _ in range(1, k):
        total = float(d2.sum())
        if total <= 0:  # every point coincides with a centre: take the next unused index
            chosen.append(next(i for i in range(n) if i not in chosen))
            continue
        u = torch.rand(trials, generator=generator, dtype=torch.float64) * total
        cand = torch.searchsorted(torch.cumsum(d2, 0), u.to(d2.device, d2.dtype)).clamp(max=n - 1)
        cand_d2 = torch.minimum(d2[None, :], ((x[None, :, :] - x[cand][:, None, :]) ** 2).sum(dim=2))
        best = int(torch.argmin(cand_d2.sum(dim=1)))
        chosen.append(int(cand[best]))
        d2 = cand_d2[best]
    return torch.tensor(chosen, dtype=torch.long)


def kmeans(x: torch.Tensor, k: int, *, seed: int, n_init: int = 4, max_iter: int = 300,
           tol: float = 1e-6) -> KMeansResult:
    """k-means of ``x`` (N, D) into ``k`` clusters (requires N >= k): the best (lowest inertia) of
    ``n_init`` runs of Lloyd's algorithm from greedy k-means++ seeds drawn from one generator
    seeded with ``seed``.

    Each run stops when no label changes, when the inertia improves by less than ``tol``
    relative, or after ``max_iter`` iterations. An empty cluster is re-seeded at the point
    farthest from its centre. Same seed and inputs give the same result on the same device.
    """
    if x.shape[0] < k:
        raise ValueError(f"k-means needs at least k={k} points, got {x.shape[0]}")
    if n_init < 1:
        raise ValueError(f"n_init must be >= 1, got {n_init}")
    gen = torch.Generator(device="cpu").manual_seed(seed)
    runs = (_lloyd(x, x[kmeans_plus_plus(x, k, gen).to(x.device)].clone(), max_iter, tol) for _ in range(n_init))
    return min(runs, key=lambda res: res.inertia)  # the first of equal ones


def _sq_distances(x: torch.Tensor, x_norm2: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """Squared distances (N, K) by ``|x|^2 + |c|^2 - 2 x.c`` (one matrix product; clamped at 0)."""
    c_norm2 = (centers * centers).sum(dim=1)
    return torch.addmm(x_norm2 + c_norm2, x, centers.T, alpha=-2.0).clamp_(min=0.0)


def _lloyd(x: torch.Tensor, centers: torch.Tensor, max_iter: int, tol: float) -> KMeansResult:
    k = centers.shape[0]
    x_norm2 = (x * x).sum(dim=1, keepdim=True)
    labels = torch.full((x.shape[0],), -1, dtype=torch.long, device=x.device)
    inertia = float("inf")
    iterations = 0
    while iterations < max_iter:
        iterations += 1
        new_d2, new_labels = _sq_distances(x, x_norm2, centers).min(dim=1)
        new_inertia = float(new_d2.sum())
        changed = bool((new_labels != labels).any())
        labels = new_labels
        counts = torch.bincount(labels, minlength=k)
        sums = torch.zeros_like(centers).index_add_(0, labels, x)
        for empty in torch.nonzero(counts == 0).flatten().tolist():
            far = int(torch.argmax(new_d2))
            sums[empty], counts[empty] = x[far], 1
            new_d2[far] = 0
        centers = sums / counts.unsqueeze(1).to(x.dtype)
        converged = not changed or (inertia - new_inertia) <= tol * max(new_inertia, 1e-12)
        inertia = new_inertia
        if converged:
            break
    labels = _sq_distances(x, x_norm2, centers).argmin(dim=1)
    exact = float(((x - centers[labels]) ** 2).sum())  # the inertia without the expansion's rounding
    return KMeansResult(centers=centers, labels=labels, inertia=exact, iterations=iterations)
