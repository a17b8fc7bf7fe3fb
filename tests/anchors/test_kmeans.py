"""k-means: planted clusters, parity with scikit-learn's inertia, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.cluster import KMeans

from fsbench.anchors.kmeans import kmeans, kmeans_plus_plus


def blobs(seed: int, centers: np.ndarray, n_per: int, sigma: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([c + sigma * rng.standard_normal((n_per, centers.shape[1])) for c in centers])


def test_recovers_planted_clusters() -> None:
    centers = np.array([[0.0, 0.0, 0.0, 0.0], [10.0, 0.0, 5.0, 0.0], [0.0, 10.0, 0.0, -5.0]])
    x = torch.from_numpy(blobs(1, centers, 200, 0.3))
    res = kmeans(x, 3, seed=0)
    found = res.centers.numpy()
    for c in centers:
        assert np.min(np.linalg.norm(found - c, axis=1)) < 0.1
    assert sorted(torch.bincount(res.labels).tolist()) == [200, 200, 200]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_inertia_within_one_percent_of_scikit_learn(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = np.concatenate([rng.normal(0, 1, (300, 24)), rng.normal(3, 2, (300, 24)), rng.normal(-4, 0.5, (100, 24))])
    ours = kmeans(torch.from_numpy(x), 6, seed=seed)
    ref = KMeans(n_clusters=6, n_init=10, random_state=seed).fit(x)
    assert ours.inertia <= ref.inertia_ * 1.01
    # and it is a real k-means solution: every point sits at its nearest centre
    d = torch.cdist(torch.from_numpy(x), ours.centers)
    assert torch.equal(d.argmin(dim=1), ours.labels)


def test_same_seed_same_result_other_seed_other_start() -> None:
    x = torch.from_numpy(np.random.default_rng(5).normal(0, 1, (500, 8)))
    a, b = kmeans(x, 6, seed=3), kmeans(x, 6, seed=3)
    assert torch.equal(a.centers, b.centers) and torch.equal(a.labels, b.labels)
    gen1, gen2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(4)
    assert not torch.equal(kmeans_plus_plus(x, 6, gen1), kmeans_plus_plus(x, 6, gen2))


def test_duplicate_points_and_too_few_points() -> None:
    x = torch.zeros((5, 2), dtype=torch.float64)
    res = kmeans(x, 3, seed=0)
    assert res.inertia == 0.0
    with pytest.raises(ValueError, match="at least k=3 points, got 2"):
        kmeans(x[:2], 3, seed=0)
