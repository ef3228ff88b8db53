"""`radio_filter`: LaMAR's radio filter applied to the retrieved candidates.

LaMAR keeps the ceil(frac x N_map) images closest to the query by radio signature; here the
filter acts on the N visual candidates: the ceil(fraction x N) candidates closest by radio
descriptor (L2 distance of the delta vectors, ties by initial order) come first, in their
initial (visual) order, then the others, also in initial order. A query without radio keeps
the initial order; candidates without radio are never preferred. Default fraction 0.25.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .base import Reranker


class RadioFilter(Reranker):
    """Radio-closest candidates first, visual order within each group."""

    name = "radio_filter"
    default_conf = dict(fraction=0.25)
    needs = ("radio",)
    needs_query_side = True

    def check_conf(self) -> None:
        self.check_number("fraction", high=1.0)

    def rerank(self, query: Tensor, candidates: Tensor, side=None, index=None) -> tuple[Tensor, Tensor]:
        self._require_side(side, index)
        B, N = candidates.shape[:2]
        index = index.to(side.radio.device)
        radio, has = side.radio[index].double(), side.has_radio[index]
        dist = torch.linalg.norm(radio[:, 1:] - radio[:, :1], dim=-1)  # (B, N)
        dist = torch.where(has[:, 1:], dist, torch.inf)
        keep_n = min(N, math.ceil(float(self.conf["fraction"]) * N))
        rank = torch.sort(dist, dim=1, stable=True).indices[:, :keep_n]
        keep = torch.zeros(B, N, dtype=torch.bool, device=dist.device)
        keep.scatter_(1, rank, True)
        keep &= torch.isfinite(dist) & has[:, :1]
        position = torch.arange(N, device=dist.device).expand(B, -1)
        order = torch.sort(torch.where(keep, position, position + N), dim=1).indices
        scores = torch.einsum("bnd,bd->bn", candidates.float(), query.float())
        return order.to(candidates.device), scores.gather(1, order.to(candidates.device))
