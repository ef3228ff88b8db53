"""SuperGlobal's re-ranking step (Shao et al., ICCV 2023), on the candidates' descriptors.

1. Refine each of the top M candidates by its K nearest neighbours among the top M (itself
   included, weight 1; neighbours weighted beta * similarity): weighted mean descriptor.
2. Score s1 = query . refined; expanded query = element-wise max of the K+1 refined descriptors
   ranked highest by s1; s2 = expanded . refined; final score (s1 + s2) / 2.
Candidates beyond M keep their initial order. Defaults M=400 (capped at N), K=9, beta=0.15.
"""
from __future__ import annotations

import torch
from torch import Tensor

from .base import Reranker, order_by


class SuperGlobal(Reranker):
    """Descriptor refinement + max-pooling query expansion with score averaging."""

    name = "superglobal"
    default_conf = dict(M=400, K=9, beta=0.15)

    def check_conf(self) -> None:
        self.check_number("M", integer=True)
        self.check_number("K", integer=True)
        self.check_number("beta", low_included=True)

    def rerank(self, query: Tensor, candidates: Tensor, side=None, index=None) -> tuple[Tensor, Tensor]:
        q, c = query.float(), candidates.float()
        B, N, D = c.shape
        M = min(int(self.conf["M"]), N)
        K1 = min(int(self.conf["K"]) + 1, M)
        top = c[:, :M]
        sim = top @ top.transpose(1, 2)  # (B, M, M)
        w, nn_idx = torch.topk(sim, K1, dim=-1)
        w = torch.cat([torch.ones_like(w[..., :1]), self.conf["beta"] * w[..., 1:]], -1)
        weights = torch.zeros_like(sim).scatter_(2, nn_idx, w)  # row i: i's K+1 neighbours
        refined = (weights @ top) / w.sum(-1, keepdim=True)
        s1 = torch.einsum("bmd,bd->bm", refined, q)
        best = torch.topk(s1, K1, dim=1).indices
        expanded = torch.gather(refined, 1, best[..., None].expand(B, K1, D)).amax(1)
        s2 = torch.einsum("bmd,bd->bm", refined, expanded)
        final = (s1 + s2) / 2
        head = order_by(final)
        tail = torch.arange(M, N, device=c.device).expand(B, -1)
        order = torch.cat([head, tail], 1)
        rest = torch.einsum("bnd,bd->bn", c[:, M:], q)
        return order, torch.cat([final.gather(1, head), rest], 1)
