"""The re-ranker interface: one call signature for every method, batched torch."""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..errors import UnknownNameError, UserError, is_number


def order_by(scores: Tensor) -> Tensor:
    """Indices sorting each row by descending score, ties kept in initial order."""
    return torch.sort(scores, dim=1, descending=True, stable=True).indices


class Reranker:
    """Re-orders the N candidates (initial order) of a batch of B queries.

    `needs`: side information it reads, subset of {"pose", "radio", "heading"};
    `needs_query_side`: whether the queries' side information is read too;
    `min_candidates`: smallest N it works with; `keeps_order`: it returns the candidates in
    their initial order (`none`), so a caller retrieves no more candidates than it keeps and
    keeps the retrieval's scores. Options are checked when it is built: an
    unknown one raises UnknownNameError, a value out of range UserError, both naming it.
    """

    name = "base"
    default_conf: dict[str, Any] = {}
    needs: tuple[str, ...] = ()
    needs_query_side = False
    min_candidates = 1
    keeps_order = False

    def __init__(self, conf: dict | None = None, checkpoint=None):
        if conf is not None and not isinstance(conf, dict):
            raise UserError(f"The options of re-ranker {self.name} (--reranker_conf) must be a "
                            f"JSON object, not {conf!r}.")
        unknown = set(conf or {}) - set(self.default_conf)
        if unknown:
            raise UnknownNameError(
                f"Unknown option(s) {sorted(unknown)} for re-ranker {self.name} "
                f"(--reranker_conf); options: {sorted(self.default_conf)}."
            )
        self.conf = {**self.default_conf, **(conf or {})}
        self.check_conf()

    def check_conf(self) -> None:
        """UserError naming the option of `self.conf` whose value is out of range."""

    def check_number(self, key: str, integer: bool = False, low: float = 0.0,
                     low_included: bool = False, high: float | None = None) -> None:
        """UserError unless option `key` is a finite number (an int if `integer`) above `low`
        (or equal with `low_included`) and at most `high`."""
        value = self.conf[key]
        ok = is_number(value, integer) and (value >= low if low_included else value > low)
        if not ok or (high is not None and value > high):
            bound = f"{'>=' if low_included else '>'} {low:g}" + (
                f" and <= {high:g}" if high is not None else "")
            raise UserError(
                f"Option {key!r} of re-ranker {self.name} (--reranker_conf) must be "
                f"{'an integer' if integer else 'a number'} {bound}, not {value!r}."
            )

    def check(self, dim: int, num_candidates: int) -> None:
        """UserError if descriptors of `dim` or `num_candidates` candidates do not fit."""
        if num_candidates < self.min_candidates:
            raise UserError(
                f"Re-ranker {self.name} needs at least {self.min_candidates} candidates per "
                f"query, got {num_candidates}: raise --num_candidates (and the database size)."
            )

    def rerank(
        self, query: Tensor, candidates: Tensor, side=None, index: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """(order (B, N), scores (B, N) in the new order) of candidates (B, N, D) for query
        (B, D); `index` (B, 1+N) are rows of `side` (column 0 the query)."""
        raise NotImplementedError

    @torch.no_grad()
    def __call__(
        self, query: Tensor, candidates: Tensor, side=None, index: Tensor | None = None
    ) -> Tensor:
        """New order (B, N) of the candidates."""
        return self.rerank(query, candidates, side, index)[0]

    def _require_side(self, side, index: Tensor | None) -> None:
        if self.needs and (side is None or index is None):
            raise UserError(
                f"Re-ranker {self.name} needs side information ({', '.join(self.needs)}): "
                "pass --side_info (a file of gcsa_hloc.side_info)."
            )
