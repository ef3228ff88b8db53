"""Query expansion: AQE (Chum et al. 2007) and alpha-QE (Radenovic et al. 2018).

The query is replaced by the L2-normalised sum of itself and its top-k candidates, weighted
equally (AQE) or by similarity^alpha (alpha-QE, negative similarities weigh 0), and the
candidates are re-scored against it. Defaults: AQE k=5; alpha-QE k=5, alpha=3 (the GCSA paper
tunes them on validation: set them with --reranker_conf).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .base import Reranker, order_by


class AQE(Reranker):
    """Average query expansion over the top k candidates."""

    name = "aqe"
    default_conf = dict(k=5)

    def check_conf(self) -> None:
        self.check_number("k", integer=True)

    def weights(self, sim: Tensor) -> Tensor:
        """Weights (B, k) of the top-k candidates in the expanded query."""
        return torch.ones_like(sim)

    def rerank(self, query: Tensor, candidates: Tensor, side=None, index=None) -> tuple[Tensor, Tensor]:
        q, c = query.float(), candidates.float()
        k = min(int(self.conf["k"]), c.shape[1])
        sim = torch.einsum("bnd,bd->bn", c[:, :k], q)
        expanded = F.normalize(q + torch.einsum("bn,bnd->bd", self.weights(sim), c[:, :k]), dim=-1)
        scores = torch.einsum("bnd,bd->bn", c, expanded)
        order = order_by(scores)
        return order, scores.gather(1, order)


class AlphaQE(AQE):
    """alpha-weighted query expansion: weights max(sim, 0)^alpha."""

    name = "alpha_qe"
    default_conf = dict(k=5, alpha=3.0)

    def check_conf(self) -> None:
        super().check_conf()
        self.check_number("alpha", low_included=True)

    def weights(self, sim: Tensor) -> Tensor:
        return sim.clamp(min=0) ** float(self.conf["alpha"])
