"""The nearest real point of an obstacle cloud for many query points: the collision cost's inner loop.

On the CPU each cloud row gets a k-d tree (scipy's cKDTree) over its real points, built on first use and
then shared by every query against that observation: both guided steps of a refinement, the prior-quality
check, and the candidates of a batched rung, which repeat the row. Brute force over the (M, P) distance
matrix (torch.cdist, then argmin) measured 3.0 ms for the 256 sphere centres of a hand-geometry plan
against 2,048 points and 112 ms for the 4,096 samples that rank four candidates, against 1.1 ms and 6.0 ms
with the trees (tree build included, one thread, on the loaded 2-core machine). The cost only needs points
closer than a sphere's reach, so its queries pass that bound (`within`) and the trees stop there. On
other devices the brute force stays: there it is one batched kernel.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

_FAR = 1000.0  # m: where the brute force puts padding rows so that they are never the nearest


class NearestPointIndex:
    """Nearest-real-point queries against a (B, P, 3) cloud with a (B, P) mask of its real points."""

    def __init__(self, points: Tensor, mask: Tensor):
        self._points, self._mask = points, mask.bool()
        self._trees: list[tuple[cKDTree, np.ndarray] | None] = [None] * points.shape[0]
        self._rows = np.arange(points.shape[0])  # query row b is answered by cloud row _rows[b]
        self._groups: list[tuple[int, np.ndarray]] | None = None  # (cloud row, the query rows it answers)
        self._device_rows: Tensor | None = None  # _rows on the cloud's device (other devices)

    def repeated(self, k: int) -> NearestPointIndex:
        """The index of the cloud with each row repeated k times (rows b*k .. b*k+k-1), sharing its trees."""
        other = object.__new__(NearestPointIndex)
        other._points, other._mask, other._trees = self._points, self._mask, self._trees
        other._rows = np.repeat(self._rows, k)
        other._groups = other._device_rows = None
        return other

    def _tree(self, row: int) -> tuple[cKDTree, np.ndarray] | None:
        if self._trees[row] is None:
            real = np.flatnonzero(self._mask[row].cpu().numpy())
            if len(real):
                # The tree's "none within the bound" answer, len(real), maps to -1.
                self._trees[row] = (cKDTree(self._points[row].cpu().numpy()[real].astype(np.float64)),
                                    np.append(real, -1))
        return self._trees[row]

    def query(self, centres: Tensor, within: float | None = None) -> Tensor:
        """(B, M, 3) query points -> (B, M) index into each row of the nearest real point (0 in a row with none).

        With `within` (m), a query whose nearest real point is not closer than that gets -1 instead: the
        trees then prune every branch beyond it, which is most of them for a cost that is zero there.
        """
        if len(self._rows) != centres.shape[0]:
            raise ValueError(f"centres: expected {len(self._rows)} rows (one per cloud row), got {centres.shape[0]}")
        if self._points.device.type != "cpu":
            if self._device_rows is None:
                self._device_rows = torch.as_tensor(self._rows, device=self._points.device)
            points = self._points[self._device_rows].to(centres.dtype)
            mask = self._mask[self._device_rows]
            far = torch.where(mask.unsqueeze(-1), points, torch.full_like(points, _FAR))
            # Not the matrix-product form: a space-time cloud's large time coordinates would cancel its digits.
            distance, nearest = torch.cdist(centres.detach(), far,
                                            compute_mode="donot_use_mm_for_euclid_dist").min(dim=-1)
            return nearest if within is None else torch.where(distance < within, nearest, -1)
        queries = centres.detach().to(torch.float64).numpy()
        # A non-finite query (a diverged plan) keeps index 0: its distance, recomputed from the query itself,
        # is NaN whatever point it is paired with, as with the brute force.
        finite = np.isfinite(queries).all(axis=-1)
        nearest = np.zeros(centres.shape[:2], dtype=np.int64)
        bound = np.inf if within is None else within
        if self._groups is None:
            self._groups = [(int(row), np.flatnonzero(self._rows == row)) for row in np.unique(self._rows)]
        for row, rows in self._groups:
            tree = self._tree(row)
            if tree is None:
                continue
            # One search for all the rows a tree answers (a rung's candidates repeat the cloud): each query
            # point is searched on its own, so the answers are those of one row at a time. cKDTree answers
            # "none closer than the bound" with index len(points): kept as -1 here.
            ok = finite[rows]
            found = nearest[rows]
            found[ok] = tree[1][tree[0].query(queries[rows][ok], k=1, distance_upper_bound=bound)[1]]
            nearest[rows] = found
        return torch.from_numpy(nearest)
