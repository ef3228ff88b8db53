"""Re-rankers by name, all with one batched call signature (see `base.Reranker`).

`RERANKERS[name]` is the class; `get_reranker(name, conf, checkpoint)` builds one. Modules:
none (initial order), query_expansion (aqe, alpha_qe), superglobal, radio_filter, learned
(csa, gcsa from a checkpoint).
"""
from __future__ import annotations

from pathlib import Path

from .. import logger
from ..errors import UnknownNameError
from .base import Reranker, order_by
from .learned import CSAReranker, GCSAReranker
from .none import NoRerank
from .query_expansion import AQE, AlphaQE
from .radio_filter import RadioFilter
from .superglobal import SuperGlobal

RERANKERS: dict[str, type[Reranker]] = {
    cls.name: cls
    for cls in (NoRerank, AQE, AlphaQE, SuperGlobal, CSAReranker, GCSAReranker, RadioFilter)
}
LEARNED = ("csa", "gcsa")


def get_reranker(name: str, conf: dict | None = None, checkpoint: Path | str | None = None) -> Reranker:
    """The re-ranker `name` with conf overrides (learned ones need a `checkpoint`)."""
    if name not in RERANKERS:
        raise UnknownNameError(f"Unknown re-ranker {name!r}; choose from {sorted(RERANKERS)}.")
    if name in LEARNED:
        return RERANKERS[name](conf, checkpoint)
    if checkpoint is not None:
        logger.warning("Re-ranker %s takes no checkpoint: ignoring %s.", name, checkpoint)
    return RERANKERS[name](conf)


__all__ = ["RERANKERS", "LEARNED", "Reranker", "get_reranker", "order_by"]
