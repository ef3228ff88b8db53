"""`csa` and `gcsa`: the learned re-rankers, from a checkpoint in the reference layout.

Both wrap `gcsa_hloc.model.GCSA`; CSA is the configuration without projection and without
side-information affinities. The checkpoint's "affinity" list says which side affinities to
compute (gcsa_hloc.affinity), with the options it was trained with: its "affinity_conf", or for
an official checkpoint (none) the reference's conventions; the top K candidates are re-ranked,
the rest keep their order. A stage-1 checkpoint (no GNN layer) re-ranks them by the similarity
of its projected descriptors, as the reference does.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from .. import logger
from ..affinity import NEEDS, batch_affinities, check_conf, check_names, official_conf
from ..backends import resolve_device
from ..errors import FormatError, UserError
from ..model import is_official, load_checkpoint
from .base import Reranker, order_by


def report_heldout(path: Path, heldout: dict | None) -> None:
    """Log the held-out mAP@10 gain a checkpoint records (`pipelines.train_from_sfm`), with a
    warning where it is negative or its interval includes zero: then GCSA is not shown to help
    on this map."""
    if not heldout:
        return
    low, high = heldout["gain_ci95"]
    text = (f"Checkpoint {path}: held-out mAP@10 {heldout['map10_none']:.1f} -> "
            f"{heldout['map10_gcsa']:.1f}, gain {heldout['gain']:+.1f} [{low:+.1f}, {high:+.1f}] "
            f"on {heldout['queries']} queries of a place held out from training")
    if heldout["gain"] <= 0 or low <= 0:
        logger.warning(f"{text}: GCSA is not shown to help here; compare with --reranker none.")
    else:
        logger.info(text + ".")


class GCSAReranker(Reranker):
    """GCSA from a checkpoint; conf "affinity" (optional) pins the expected affinity list."""

    name = "gcsa"
    default_conf = dict(affinity=None, affinity_conf=None, device=None)

    def __init__(self, conf: dict | None = None, checkpoint: Path | str | None = None):
        super().__init__(conf)
        if checkpoint is None:
            raise UserError(f"Re-ranker {self.name} needs a checkpoint (--checkpoint).")
        self.checkpoint = Path(checkpoint)
        self.device = resolve_device(self.conf["device"], self.device_flag)
        self.model, ckpt = load_checkpoint(self.checkpoint, map_location=self.device)
        self.affinity = list(ckpt.get("affinity") or [])
        try:
            check_names(self.affinity)
            check_conf(ckpt.get("affinity_conf") or {})
        except UserError as err:
            raise FormatError(f"Checkpoint {self.checkpoint}: {err}") from None
        self.check_affinity(self.affinity)
        expected = self.conf["affinity"]
        if expected is not None and list(expected) != self.affinity:
            raise UserError(
                f"Checkpoint {self.checkpoint} was trained for affinities {self.affinity}, "
                f"expected {list(expected)}: use a checkpoint for this affinity set."
            )
        if not self.model.layers:
            logger.info("Checkpoint %s is a stage-1 checkpoint (W only, no GNN layer): %s "
                        "re-ranks by the similarity of its projected descriptors.",
                        self.checkpoint, self.name)
            self.affinity = []  # the network does not read them
        elif not self.affinity and self.name == "gcsa":
            logger.warning("Checkpoint %s uses no side affinities: gcsa re-ranks from the "
                           "descriptors alone (as csa).", self.checkpoint)
        self.affinity_conf = self.trained_affinity_conf(ckpt, is_official(ckpt))
        report_heldout(self.checkpoint, ckpt.get("heldout"))
        self.needs = tuple(sorted({NEEDS[a][0] for a in self.affinity}))
        self.needs_query_side = any(NEEDS[a][1] == "all" for a in self.affinity)
        self.min_candidates = max(self.model.K, self.model.L)

    def trained_affinity_conf(self, ckpt: dict, official: bool) -> dict:
        """The affinity options as trained (FoV radius, radio beta, the reference's conventions
        for an official checkpoint), with the conf's "affinity_conf" on top."""
        trained = official_conf(self.affinity) if official else ckpt.get("affinity_conf") or {}
        conf = {**trained, **(self.conf["affinity_conf"] or {})}
        if official and self.affinity:
            used = ", ".join(f"{k}={conf[k]}" for k in trained)
            logger.info("Checkpoint %s has no affinity_conf, an official GCSA one: its affinities "
                        "follow the reference's conventions (%s; --reranker_conf "
                        "'{\"affinity_conf\": {...}}' overrides).", self.checkpoint, used)
        return conf

    def check_conf(self) -> None:
        """The options' types (before the checkpoint is read); the affinity options' values."""
        conf = self.conf
        affinity, affinity_conf, device = conf["affinity"], conf["affinity_conf"], conf["device"]
        if affinity is not None:
            if not isinstance(affinity, list) or not all(isinstance(a, str) for a in affinity):
                raise UserError(f"Option 'affinity' of re-ranker {self.name} (--reranker_conf) "
                                f"must be a list of affinity names, not {affinity!r}.")
            check_names(affinity)
        if affinity_conf is not None:
            if not isinstance(affinity_conf, dict):
                raise UserError(f"Option 'affinity_conf' of re-ranker {self.name} "
                                f"(--reranker_conf) must be an object, not {affinity_conf!r}.")
            check_conf(affinity_conf)
        if device is not None:
            resolve_device(device, self.device_flag)

    @property
    def device_flag(self) -> str:
        """How an error about the option 'device' names it."""
        return f"Option 'device' of re-ranker {self.name} (--reranker_conf)"

    def check_affinity(self, affinity: list[str]) -> None:
        """UserError if this re-ranker cannot use a checkpoint with these affinities."""

    def check(self, dim: int, num_candidates: int) -> None:
        if dim != self.model.input_dim:
            raise UserError(
                f"Checkpoint {self.checkpoint} expects {self.model.input_dim}-D global "
                f"descriptors, the descriptor files hold {dim}-D ones."
            )
        if num_candidates < self.min_candidates:
            raise UserError(
                f"Checkpoint {self.checkpoint} re-ranks K={self.model.K} candidates (L="
                f"{self.model.L}): --num_candidates {num_candidates} is too small "
                f"(need >= {self.min_candidates}, and a database at least that large)."
            )

    def rerank(self, query: Tensor, candidates: Tensor, side=None, index=None) -> tuple[Tensor, Tensor]:
        if self.affinity:
            self._require_side(side, index)
        K = self.model.K
        B, N = candidates.shape[:2]
        desc = torch.cat([query[:, None], candidates[:, :K]], 1).to(self.device, torch.float32)

        def affinities() -> list[Tensor]:  # computed while the network projects `desc`
            affs = batch_affinities(self.affinity, side, index[:, : K + 1], 0.0, self.affinity_conf)
            return [a.to(self.device) for a in affs]

        with torch.no_grad():
            sim = self.model.scores(desc, affinities if self.affinity else []).float().to(
                candidates.device)
        head = order_by(sim)
        tail = torch.arange(K, N, device=candidates.device).expand(B, -1)
        rest = torch.einsum("bnd,bd->bn", candidates[:, K:].float(), query.float())
        return torch.cat([head, tail], 1), torch.cat([sim.gather(1, head), rest], 1)


class CSAReranker(GCSAReranker):
    """CSA: a checkpoint without side-information affinities."""

    name = "csa"

    def check_affinity(self, affinity: list[str]) -> None:
        if affinity or self.model.aff_dim:
            raise UserError(
                f"Checkpoint {self.checkpoint} uses side affinities {affinity}: it is a GCSA "
                "checkpoint, use --reranker gcsa (csa takes visual-only checkpoints)."
            )

