"""Two-stage GCSA training with the quantized AP loss (and the CSA baseline's training).

Stage 1 trains the projection W alone: a zero-layer GCSA whose projected, L2-normalised
descriptors of the query and its top K1 candidates go straight into the AP loss. Stage 2 loads
the best stage-1 W, freezes it and trains the affinity projection and the GNN with input,
attention and radio dropout. `--method csa` trains the CSA baseline instead (one stage, raw
descriptors, no side information, CSA's contrastive + reconstruction loss).

Both stages: Adam, lr x lr_decay after every epoch, a checkpoint per epoch in the reference
layout (`model.save_checkpoint`) with the descriptor conf it was trained for, the best epoch by
validation mAP@10 kept as `best.pt`. Output folder:
    <output>/stage1/epoch_001.pt ... best.pt last.pt   (W only: a zero-layer GCSA)
    <output>/stage2/epoch_001.pt ... best.pt last.pt
    <output>/gcsa.pt                                    (= stage2/best.pt; csa.pt for CSA)
`last.pt` also holds the optimizer and scheduler states and the history. A training is a step
of `gcsa_hloc.steps`: the pipeline's, or one in `<output>` keyed by the conf and the content of
the labels, descriptors, side info and stage-1 checkpoint (`configuration.json`). Every
checkpoint records that step's key: a finished step is not trained again, a rerun of the same
key resumes after the last finished epoch, one of another key trains anew (`--resume` makes
that an error). Every epoch reseeds torch from (seed, stage, epoch, rank) and the sampler
shuffles from (seed, epoch), so a resumed run ends in the same state as an uninterrupted one
without storing RNG states.

The conf is a flat dict (`train_conf.CONFS`, one flag per entry, stored as such in every
checkpoint); `main` merges it over `train_conf.default_conf` and validates it once.
Every conf entry, path and file is checked before the first model is built (a user error
names the flag, file or image; `train_inputs`). An affinity whose side information no labelled image has (the
radio of a scene without WiFi/BT) is dropped with one warning: the model trains on the rest.

Training data: the ground-truth .npz of `gcsa_hloc.ground_truth` for the map (every map image a
query against the map minus its own subsession) and for the validation queries, the global
descriptors and, for side-information affinities, the side-info file of `gcsa_hloc.side_info`.
Multi-GPU: run the same command under `torchrun --nproc_per_node G`; `batch_size` stays global.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from . import logger
from .affinity import WITH_QUERY, batch_affinities, check_names
from .distributed import Dist, init_distributed
from .errors import UnknownNameError, UserError, about, command, existing_file
from .evaluate import retrieval_metrics
from .io import atomic_path
from .labels import Split, Table, load_table
from .loss import CSALoss, ap_loss
from .model import GCSA, read_checkpoint, save_checkpoint
from .train_conf import CONFS, add_conf_arguments, check_conf, conf_from_args
from .steps import Step, Steps
from .train_inputs import (absent_side_information, check_descriptor_conf,
                           check_h5_images, check_output, labelled_images, read_labels)

METHODS = ("gcsa", "csa")


@dataclass(frozen=True)
class Stage:
    """One training stage as `run_stage` trains it: its side affinities (and their dropout),
    weight decay and number of epochs."""

    name: str
    affinities: tuple[str, ...]
    weight_decay: float
    epochs: int
    radio_dropout: float = 0.0
    query_radio_dropout: float = 0.0


def fit_to_labels(conf: dict, labels: Path, flag: str | None = None) -> dict:
    """The flat training conf with K, K1 and L lowered to what the labelled candidates allow."""
    available = read_labels(labels, flag)["topk"].shape[1]
    fitted = {**conf, "K1": min(conf["K1"], available), "K": min(conf["K"], available)}
    fitted["L"] = min(conf["L"], fitted["K"])
    if fitted != conf:
        logger.warning("Only %d labelled candidates per training query: training with K1=%d, K=%d, L=%d.",
                       available, fitted["K1"], fitted["K"], fitted["L"])
    return fitted


def affinity_dim(affinities: Sequence[str], L: int) -> int:
    """Side features per node: L per database-only affinity, L+1 per with-query one."""
    check_names(affinities)
    return sum(L + 1 if a in WITH_QUERY else L for a in affinities)


def batch_inputs(
    table: Table, split: Split, rows: Tensor, n: int, affinities: Sequence[str],
    radio_dropout: float = 0.0, affinity_conf: dict | None = None, query_radio_dropout: float = 0.0,
    buffer: Tensor | None = None,
) -> tuple[Tensor, list[Tensor], Tensor]:
    """Descriptors (B, 1+n, D), affinities and labels (B, n) of queries `rows` of `split`.
    The descriptors are written into the front of `buffer` (rows, D) where given: a training
    reuses one buffer, since a fresh (B, 1+n, D) tensor per step costs as much in page
    faults as the gather itself."""
    rows = rows.to(split.query.device)
    index = torch.cat([split.query[rows, None], split.candidates[rows, :n]], 1)
    affs = []
    if affinities:
        affs = batch_affinities(list(affinities), table.side, index, radio_dropout, affinity_conf,
                                query_radio_dropout=query_radio_dropout)
    if buffer is None:
        desc = table.desc[index]
    else:
        desc = torch.index_select(table.desc, 0, index.reshape(-1), out=buffer[:index.numel()])
    return desc.view(*index.shape, -1), affs, split.labels[rows, :n]


class Objective(nn.Module):
    """The training loss of one stage as a module, so DDP wraps model and loss together. Its
    forward may overwrite `desc` (dropout and normalisation in place, `GCSA.project`): pass a
    batch of `batch_inputs`, which the training gathers anew for every step."""

    def __init__(self, model: GCSA, num_bins: int, self_positive: bool, csa: CSALoss | None = None):
        super().__init__()
        self.model, self.csa = model, csa
        self.num_bins, self.self_positive = num_bins, self_positive

    def forward(self, desc: Tensor, affinities: list[Tensor], labels: Tensor) -> Tensor:
        if self.csa is not None:
            out = self.model(desc, affinities)
            with torch.no_grad():
                target = self.model.affinity_features(self.model.project(desc), affinities)
            return self.csa(out, target, labels)
        losses = [ap_loss(scores, labels, self.num_bins, self.self_positive)
                  for scores in self.model.member_scores(desc, affinities, owned=True)]
        return losses[0] if len(losses) == 1 else torch.stack(losses).mean()


def make_loader(rows: Tensor, batch_size: int, d: Dist, seed: int) -> DataLoader:
    """Shuffled batches of training query indices; rank r of W gets every W-th of each batch."""
    if batch_size % d.world:
        raise UserError(f"--batch_size {batch_size} is not divisible by {d.world} processes.")
    sampler = DistributedSampler(rows, num_replicas=d.world, rank=d.rank, shuffle=True, seed=seed)
    return DataLoader(rows, batch_size=batch_size // d.world, sampler=sampler)


def wrap(objective: Objective, d: Dist) -> nn.Module:
    """DistributedDataParallel around the objective when several processes train."""
    objective = objective.to(d.device)
    if d.world == 1:
        return objective
    return DistributedDataParallel(
        objective, device_ids=[d.device.index] if d.device.type == "cuda" else None
    )


@torch.no_grad()
def validate(
    model: GCSA, table: Table, split: Split, affinities: Sequence[str], batch_size: int,
    affinity_conf: dict | None = None,
) -> dict:
    """Retrieval metrics of `model` re-ranking the top K of every query of `split`."""
    model.eval()
    n_cand = split.candidates.shape[1]
    orders = []
    for rows in torch.arange(len(split.query)).split(batch_size):
        desc, affs, _ = batch_inputs(table, split, rows, model.K, affinities, 0.0, affinity_conf)
        orders.append(model.rerank(desc, affs))
    order = torch.cat(orders)
    tail = torch.arange(model.K, n_cand, device=order.device).expand(len(order), -1)
    labels = split.labels.gather(1, torch.cat([order, tail], 1))
    return retrieval_metrics(labels.cpu(), split.num_pos.cpu())


def _difference(found: dict, expected: dict) -> str:
    """The keys whose values differ between two signatures, for messages."""
    keys = sorted(k for k in set(found) | set(expected) if found.get(k) != expected.get(k))
    return "differs in " + ", ".join(keys) if keys else "no difference"


def _copy(src: Path, dst: Path) -> None:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def training_rows(train: Split, K: int) -> Tensor:
    """The training queries with a relevant image among their top K candidates."""
    has_pos = train.labels[:, :K].any(1)
    if not has_pos.any():
        raise UserError(
            f"Empty training set: no query of {train.path} has a relevant image among its top "
            f"{K} candidates (every label is False)."
        )
    return torch.nonzero(has_pos)[:, 0].cpu()


def _path_within(path: Path | None, root: Path) -> str | None:
    """`path` relative to `root` if it lies inside (a checkpoint names its own stage 1 so
    that a moved or re-made outputs folder stores the same bytes), else as given."""
    if path is None:
        return None
    path = Path(path)
    return str(path.relative_to(root)) if path.is_relative_to(root) else str(path)


@dataclass
class Training:
    """What every stage of one training shares: the checked conf, the data, the processes,
    the entries every checkpoint records (`train_conf` among them) and how existing
    checkpoints are treated."""

    conf: dict
    table: Table
    train: Split
    val: Split
    d: Dist
    extra: dict
    overwrite: bool = False
    resume: bool = False


def run_stage(run: Training, stage: Stage, objective: Objective, out_dir: Path, **extra) -> Path:
    """Train one stage, resuming from out_dir/last.pt if that comes from the same conf and
    data (else training anew; an error with `resume`); returns out_dir/best.pt. `extra`:
    entries of this stage's checkpoints besides those of `run.extra`."""
    conf, d, name, affinities = run.conf, run.d, stage.name, stage.affinities
    model: GCSA = objective.model
    rows = training_rows(run.train, model.K)
    loader = make_loader(rows, conf["batch_size"], d, conf["seed"])
    net = wrap(objective, d)
    params = [p for p in objective.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=conf["lr"], weight_decay=stage.weight_decay)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, conf["lr_decay"])
    extra = {**run.extra, **extra}
    signature = {"conf": extra["train_conf"], "stage": name, **extra}
    last, best_path = out_dir / "last.pt", out_dir / "best.pt"
    start, best, best_epoch, history = 0, -math.inf, 0, []
    ckpt = read_checkpoint(last, d.device) if last.exists() and not run.overwrite else None
    if ckpt is not None and ckpt.get("signature") != signature:
        if run.resume:
            raise UserError(
                f"Cannot resume {name} from {last}: it was trained with another conf or on other "
                f"data ({_difference(ckpt.get('signature') or {}, signature)}); drop --resume "
                "to train anew, or pass another --output."
            )
        logger.warning(f"{last} was trained with another conf or on other data "
                       f"({_difference(ckpt.get('signature') or {}, signature)}): training anew.")
        ckpt = None
    if ckpt is not None:
        objective.load_state_dict(ckpt["objective"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        start, best, best_epoch = ckpt["epoch"], ckpt["best_val_map10"], ckpt["best_epoch"]
        history = ckpt["history"]
        if start < stage.epochs and d.rank == 0:
            logger.info(f"Resuming {name} after epoch {start} from {last}.")
    amp = conf["amp"] and d.device.type == "cuda"
    buffer = run.table.desc.new_empty(
        ((conf["batch_size"] // d.world) * (model.K + 1), run.table.desc.shape[1]))
    for epoch in range(start, stage.epochs):
        torch.manual_seed(conf["seed"] + zlib.crc32(f"{name}/{epoch}/{d.rank}".encode()))
        loader.sampler.set_epoch(epoch)
        net.train()
        total, steps = torch.zeros((), device=d.device), 0
        for batch in tqdm(loader, desc=f"{name} epoch {epoch + 1}", disable=d.rank != 0):
            desc, affs, labels = batch_inputs(
                run.table, run.train, batch, model.K, affinities, stage.radio_dropout,
                conf["affinity_conf"], stage.query_radio_dropout, buffer,
            )
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
                loss = net(desc, affs, labels)
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"{name}: the loss became {loss.item()} at epoch {epoch + 1}, step {steps + 1}"
                    " (diverged or NaN inputs): lower --lr or check the descriptors."
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += loss.detach()
            steps += 1
        scheduler.step()
        # with average_epochs only the averaged epochs are validated: no epoch is selected
        validated = not conf["average_epochs"] or epoch >= stage.epochs - conf["average_epochs"]
        if d.rank == 0:
            metrics = validate(model, run.table, run.val, affinities, conf["val_batch_size"],
                               conf["affinity_conf"]) if validated else {}
            entry = {"epoch": epoch + 1, "loss": float(total) / max(steps, 1), **metrics}
            history.append(entry)
            logger.info(f"{name} epoch {epoch + 1}/{stage.epochs}: loss {entry['loss']:.4f}"
                        + (f", val mAP@10 {100 * metrics['mAP@10']:.2f}" if metrics else ""))
            info = dict(extra, epoch=epoch + 1, val_map10=metrics.get("mAP@10"),
                        val_metrics=metrics)
            epoch_path = out_dir / f"epoch_{epoch + 1:03d}.pt"
            save_checkpoint(epoch_path, model, affinities, **info)
            if metrics and metrics["mAP@10"] > best:
                best, best_epoch = metrics["mAP@10"], epoch + 1
                _copy(epoch_path, best_path)
            save_checkpoint(
                last, model, affinities, **info, signature=signature, history=history,
                best_val_map10=best, best_epoch=best_epoch, objective=objective.state_dict(),
                optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict(),
            )
    if d.rank == 0 and conf["average_epochs"]:
        best_path = average_epochs(run, stage, model, out_dir, extra)
    elif d.rank == 0:
        logger.info(f"{name}: best val mAP@10 {100 * best:.2f} (epoch {best_epoch}), {best_path}")
    if d.world > 1:
        dist.barrier()
    return best_path


def average_epochs(run: Training, stage: Stage, model: GCSA, out_dir: Path, extra: dict) -> Path:
    """out_dir/averaged.pt: the mean of the weights of the stage's last `average_epochs` epoch
    checkpoints, validated; retraining then lands on a model of the same quality where the
    best single epoch of a noisy validation curve varies from seed to seed."""
    k = min(run.conf["average_epochs"], stage.epochs)
    epochs = range(stage.epochs - k + 1, stage.epochs + 1)
    states = [read_checkpoint(out_dir / f"epoch_{e:03d}.pt")["model"] for e in epochs]
    model.load_state_dict({key: (sum(s[key].double() for s in states) / k).to(value.dtype)
                           for key, value in states[0].items()})
    metrics = validate(model, run.table, run.val, stage.affinities,
                       run.conf["val_batch_size"], run.conf["affinity_conf"])
    path = save_checkpoint(out_dir / "averaged.pt", model, stage.affinities, **extra,
                           epoch=stage.epochs, averaged_epochs=list(epochs),
                           val_map10=metrics["mAP@10"], val_metrics=metrics)
    logger.info(f"{stage.name}: mean of epochs {epochs[0]}-{epochs[-1]}, val mAP@10 "
                f"{100 * metrics['mAP@10']:.2f}, {path}")
    return path


def train_csa(run: Training, input_dim: int, output: Path) -> Path:
    """The CSA baseline: one stage on the raw descriptors, no side information, CSA's loss."""
    conf = run.conf
    torch.manual_seed(conf["seed"])  # model initialisation
    model = GCSA.csa(input_dim, conf["output_dim"], K=conf["K"], L=conf["L"],
                     num_layers=conf["num_layers"], num_heads=conf["num_heads"],
                     attn_dropout_p=conf["attn_dropout"])
    loss = CSALoss(conf["output_dim"], conf["L"] + 1, conf["csa_temperature"], conf["csa_alpha"])
    stage = Stage("csa", affinities=(), weight_decay=conf["weight_decay"], epochs=conf["epochs"])
    return run_stage(run, stage, Objective(model, conf["num_bins"], conf["self_positive"], loss),
                     output / "csa")


def train_gcsa(run: Training, input_dim: int, output: Path, stage1_checkpoint: Path | None,
               w_ckpt: dict | None) -> Path:
    """GCSA: W (stage 1, unless `stage1_checkpoint` gives it or it is the identity), then the
    affinity projection and the GNN with W frozen (stage 2)."""
    conf = run.conf
    torch.manual_seed(conf["seed"])  # model initialisation
    w_state, proj_dim = {}, input_dim if conf["proj_dim"] is None else conf["proj_dim"]
    if stage1_checkpoint is None and proj_dim == input_dim:
        logger.info(f"proj_dim = descriptor dim {input_dim}: W is the identity, no stage 1.")
    elif stage1_checkpoint is None:
        # zero layers and K1+1 = output_dim: only W has parameters
        K1 = conf["K1"]
        w = GCSA(input_dim, proj_dim, output_dim=K1 + 1, K=K1, L=K1, num_layers=0, num_heads=1,
                 aff_dim=0, input_dropout_p=conf["input_dropout1"])
        stage1 = Stage("stage1", affinities=(), weight_decay=conf["weight_decay1"],
                       epochs=conf["epochs1"])
        stage1_checkpoint = run_stage(
            run, stage1, Objective(w, conf["num_bins"], conf["self_positive"]), output / "stage1")
    if stage1_checkpoint is not None:  # given (read by main) or trained just now
        w_ckpt = w_ckpt or read_checkpoint(stage1_checkpoint)
        proj_dim = w_ckpt["proj_dim"]
        w_state = {k: v for k, v in w_ckpt["model"].items() if k.startswith("input_proj.")}
    torch.manual_seed(conf["seed"])
    affinities = tuple(conf["affinities"])
    model = GCSA(input_dim, proj_dim, conf["output_dim"], K=conf["K"], L=conf["L"],
                 num_layers=conf["num_layers"], num_heads=conf["num_heads"],
                 aff_dim=affinity_dim(affinities, conf["L"]),
                 input_dropout_p=conf["input_dropout"], attn_dropout_p=conf["attn_dropout"],
                 num_members=conf["ensemble"])
    model.load_state_dict(w_state, strict=False)
    model.input_proj.requires_grad_(False)
    stage2 = Stage("stage2", affinities, conf["weight_decay"], conf["epochs"],
                   conf["radio_dropout"], conf["query_radio_dropout"])
    return run_stage(run, stage2, Objective(model, conf["num_bins"], conf["self_positive"]),
                     output / "stage2", stage1=_path_within(stage1_checkpoint, output))


def main(
    conf: dict,
    train: Path,
    val: Sequence[Path],
    global_descriptors: Sequence[Path],
    output: Path,
    side_info: Path | None = None,
    method: str = "gcsa",
    descriptor_conf: dict | None = None,
    stage1_checkpoint: Path | None = None,
    device: str | None = None,
    overwrite: bool = False,
    resume: bool = False,
    step: Step | None = None,
) -> Path:
    """Train GCSA (stage 1 then 2) or CSA into `output`; returns the final checkpoint path.

    `conf` is a flat training conf (`train_conf.CONFS`), merged over the defaults and validated
    here once (`train_conf.check_conf`). `step`: the pipeline step this training is, which its
    caller runs and finishes; without it the training is a step at `output`, keyed by the conf
    and the content of its inputs, returned as it is when it finished before. Either way the
    checkpoints record the step's key: an interrupted training of the same key is resumed, and
    anything else trains anew (with `resume`: an error instead)."""
    if method not in METHODS:
        raise UnknownNameError(f"--method: unknown method {method!r}; choose gcsa or csa.")
    conf = check_conf(conf)
    output, val, global_descriptors = Path(output), list(val), list(global_descriptors)
    affinities = [] if method == "csa" else list(conf["affinities"])
    if affinities and side_info is None:
        raise UserError(f"Affinities {affinities} need --side_info (or pass --affinities without "
                        "names: visual only).")
    side_info = side_info if affinities else None
    check_output(output, method, {"--train": [train], "--val": val,
                                  "--global_descriptors": global_descriptors,
                                  "--side_info": [side_info],
                                  "--stage1_checkpoint": [stage1_checkpoint]})
    names = labelled_images([read_labels(train, "--train"),
                             *(read_labels(v, "--val") for v in val)])
    check_h5_images("--global_descriptors", global_descriptors, names, "global_descriptor")
    if side_info is not None:
        check_h5_images("--side_info", [side_info], names)
    existing_file("--stage1_checkpoint", stage1_checkpoint)
    with about("--stage1_checkpoint"):
        w_ckpt = None if stage1_checkpoint is None else read_checkpoint(stage1_checkpoint)
    final = output / f"{method}.pt"
    d = init_distributed(device)  # refuses an unknown or absent --device
    table, splits = load_table([train, *val], global_descriptors, side_info, d.device)
    if affinities:
        dropped = absent_side_information(affinities, table.side, side_info)
        affinities = [a for a in affinities if a not in dropped]
        conf = {**conf, "affinities": affinities}
        side_info = side_info if affinities else None
    train_split, val_split = splits[0], Split.concat(splits[1:])
    descriptor_conf = {**(descriptor_conf or {}), "dim": int(table.desc.shape[1])}
    if w_ckpt is not None:
        check_descriptor_conf(w_ckpt, Path(stage1_checkpoint), descriptor_conf)
    need = max(conf["K"], conf["K1"] if method == "gcsa" else 0)
    if not (val_split.num_pos > 0).any():
        raise UserError(f"No query of {val_split.path} has a relevant image: nothing to validate.")
    for s in (train_split, val_split):
        if s.candidates.shape[1] < need:
            raise UserError(
                f"{s.path} has {s.candidates.shape[1]} candidates per query, the conf needs "
                f"K = {need}: lower --K/--K1 or label more candidates."
            )
    stage1_runs = method == "gcsa" and stage1_checkpoint is None and conf["proj_dim"] not in (
        None, descriptor_conf["dim"])
    for K in {conf["K"], *([conf["K1"]] if stage1_runs else [])}:
        training_rows(train_split, K)
    if conf["batch_size"] % d.world:
        raise UserError(f"--batch_size {conf['batch_size']} is not divisible by {d.world} "
                        "processes.")
    own = step is None
    if own:
        steps = Steps(output)
        step = steps.at(output, "train", {"conf": conf, "method": method,
                                          "descriptor_conf": descriptor_conf},
                        train=steps.file(train), val=[steps.file(v) for v in val],
                        global_descriptors=[steps.file(g) for g in global_descriptors],
                        side_info=steps.file(side_info),
                        stage1_checkpoint=steps.file(stage1_checkpoint))
        if step.done and not overwrite:  # its outputs (final among them) intact
            logger.info(f"{final} exists with the same conf and data; nothing to do.")
            return final
    if resume and final.exists() and read_checkpoint(final).get("step_key") != step.key:
        raise UserError(f"Cannot resume into {output}: {final} was trained with another "
                        "conf or on other data; drop --resume to train anew.")
    extra = dict(descriptor_conf=descriptor_conf, reranker=method,
                 affinity_conf=conf["affinity_conf"] if affinities else {},
                 step_key=step.key, train_conf=conf)
    if d.rank == 0:
        base = retrieval_metrics(val_split.labels.cpu(), val_split.num_pos.cpu())
        logger.info(f"{val_split.path}: val mAP@10 without re-ranking {100 * base['mAP@10']:.2f}")
    run = Training(conf, table, train_split, val_split, d, extra, overwrite, resume)
    if method == "csa":
        best = train_csa(run, descriptor_conf["dim"], output)
    else:
        best = train_gcsa(run, descriptor_conf["dim"], output, stage1_checkpoint, w_ckpt)
    if d.rank == 0:
        _copy(best, final)
        logger.info(f"Wrote {final}.")
        if own:
            step.finish()
    if d.world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return final


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The CLI: data and output paths, --conf, and one flag per conf entry to override it."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train", type=Path, required=True, help="ground-truth .npz of the map")
    parser.add_argument("--val", type=Path, nargs="+", required=True, help="query_val .npz files")
    parser.add_argument("--global_descriptors", type=Path, nargs="+", required=True)
    parser.add_argument("--side_info", type=Path, help="side-info .h5 (needed for affinities)")
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--conf", choices=sorted(CONFS), default="cpu")
    parser.add_argument("--method", choices=list(METHODS), default="gcsa")
    parser.add_argument("--descriptor_conf", default=None,
                        help="JSON dict or name of the global descriptor conf (stored, checked)")
    parser.add_argument("--stage1_checkpoint", type=Path,
                        help="reuse this W (stage-1 checkpoint) instead of training stage 1")
    parser.add_argument("--device", default=None, help="default: cuda if available, else cpu")
    parser.add_argument("--overwrite", action="store_true", help="ignore existing checkpoints")
    parser.add_argument("--resume", action="store_true",
                        help="only resume: fail if the output holds a training of other conf/data")
    add_conf_arguments(parser)
    return parser.parse_args(argv)


def descriptor_conf_arg(text: str | None) -> dict | None:
    """--descriptor_conf: a JSON dict, or the name of a global descriptor conf."""
    if text is None or not text.lstrip().startswith("{"):
        return None if text is None else {"name": text}
    try:
        conf = json.loads(text)
    except ValueError as err:
        raise UserError(f"--descriptor_conf: {text!r} is not valid JSON ({err}).") from None
    if not isinstance(conf, dict):
        raise UserError(f"--descriptor_conf: {text!r} is not a JSON dict.")
    return conf


@command
def cli(argv: Sequence[str] | None = None) -> Path:
    """Entry point of `python -m gcsa_hloc.train`."""
    args = parse_args(argv)
    if args.method == "csa" and args.affinities:
        raise UserError(f"--affinities {' '.join(args.affinities)}: CSA uses no side "
                        "information; train --method gcsa for affinities.")
    return main(conf_from_args(args), args.train, args.val, args.global_descriptors,
                args.output, args.side_info, args.method, descriptor_conf_arg(args.descriptor_conf),
                args.stage1_checkpoint, args.device, args.overwrite, args.resume)


if __name__ == "__main__":
    cli()
