"""`none`: keep the initial retrieval order (hloc's pairs_from_retrieval)."""
from __future__ import annotations

import torch
from torch import Tensor

from .base import Reranker


class NoRerank(Reranker):
    """Identity re-ranker; scores are the initial similarities."""

    name = "none"
    keeps_order = True

    def rerank(self, query: Tensor, candidates: Tensor, side=None, index=None) -> tuple[Tensor, Tensor]:
        scores = torch.einsum("bnd,bd->bn", candidates.float(), query.float())
        order = torch.arange(candidates.shape[1], device=candidates.device).expand(len(query), -1)
        return order, scores
