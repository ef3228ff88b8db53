"""The GCSA re-ranking network (Hanning et al.), in plain PyTorch.

One re-ranking problem is a query descriptor and its top-N database descriptors sorted by initial
similarity: `desc` (B, 1+N, D), row 0 the query. The network
1. applies input dropout, a learned projection W: D -> D0 (identity when D == D0) and L2 norm;
   with zero GNN layers it returns these projected descriptors for rows 0..K (training stage 1);
2. builds affinity features: the visual affinity X[:, :K+1] @ X[:, :L+1]^T, (B, 1+K, 1+L), with
   the non-visual affinities appended along the last axis. A database-only affinity, (B, N, N),
   contributes its first L columns for the K candidates and a zero row for the query, (B, 1+K, L);
   a with-query affinity, (B, 1+N, 1+N), is cut to (B, 1+K, 1+L);
3. projects them with Wbar: (L+1+aff_dim) -> Dbar (identity when equal), refines them with
   pre-norm self-attention layers over the fully connected graph of the query and the K
   candidates, and L2-normalises;
4. re-ranks candidates 1..K by cosine similarity with the refined query; candidates beyond K keep
   their initial order after them.

CSA (Ouyang et al. 2021) is the same class with no projection (`proj_dim == input_dim`, so W is
the identity and the affinities are cosine similarities of the raw descriptors) and no side
information (`aff_dim == 0`): see `GCSA.csa`.

The checkpoint layout is the one of the reference implementation (ghanning/GCSA), so its
checkpoints (stage 1 and 2) load here: a dict with the constructor arguments, "affinity" (names
in order) and "model" (the state dict), plus any extra entries. Ours always add "affinity_conf"
(the affinity options trained with, possibly {}); a checkpoint without it is an official one,
whose affinities follow the reference's conventions (`is_official`, `affinity.official_conf`).
"""
from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path
from typing import Any, Callable, Sequence, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .errors import FormatError, UserError, existing_file
from .io import atomic_path
from .threads import beside

# Side affinities of a batch, or a function that computes them (`GCSA.member_outputs`).
Affinities = Union[Sequence[Tensor], Callable[[], Sequence[Tensor]]]

CONSTRUCTOR_ARGS = (
    "input_dim", "proj_dim", "output_dim", "K", "L", "num_layers", "num_heads", "aff_dim",
    "input_dropout_p", "attn_dropout_p",
)


class InputDropout(nn.Module):
    """Dropout of the input descriptors. On the CPU its mask takes 8 random bits per entry,
    eight entries per 64-bit draw (p rounded to 1/256): several times cheaper than torch's
    serial Bernoulli draw on the large (batch, 1+N, D) input. On CUDA it is `F.dropout`.
    `rescale=False` leaves the kept entries of the CPU mask unscaled, for an input that is
    L2-normalised next (W the identity), where the 1/(1-p) factor cancels (`F.dropout` on CUDA
    always scales, which the normalisation cancels alike)."""

    def __init__(self, p: float = 0.0, rescale: bool = True):
        super().__init__()
        self.p, self.rescale = p, rescale

    def forward(self, x: Tensor, inplace: bool = False) -> Tensor:
        """`x` with entries dropped; `inplace` overwrites `x` (the same values, one copy of a
        large input fewer)."""
        if not self.training or self.p == 0:
            return x
        if x.device.type != "cpu" or x.shape[-1] % 8:
            return F.dropout(x, self.p, True, inplace)
        bits = torch.empty((*x.shape[:-1], x.shape[-1] // 8), dtype=torch.int64,
                           device=x.device).random_(-2**63, None)  # the full 64-bit range
        dropped = min(round(self.p * 256), 255)  # p < 1 keeps some entries
        out = (x if inplace else x.clone()).masked_fill_(
            bits.view(torch.uint8).view(x.shape) < dropped, 0.0)
        return out.mul_(256 / (256 - dropped)) if self.rescale else out


class AttentionalLayer(nn.Module):
    """x = x + MHA(LN(x)); x = x + MLP(LN(x)), with MLP = Linear(D, 4D), GELU, Linear(4D, D)."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        self.attn_norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, dropout=dropout, batch_first=True)
        self.mlp_norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, x: Tensor) -> Tensor:
        h = self.attn_norm(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.mlp_norm(x))


class Refiner(nn.Module):
    """Wbar and the attentional layers: what turns affinity features into refined, L2-normalised
    descriptors. GCSA is one; the extra members of an ensemble are more."""

    def __init__(self, aff_in: int, output_dim: int, num_layers: int, num_heads: int,
                 attn_dropout_p: float):
        super().__init__()
        self.build_refiner(aff_in, output_dim, num_layers, num_heads, attn_dropout_p)

    def build_refiner(self, aff_in: int, output_dim: int, num_layers: int, num_heads: int,
                      attn_dropout_p: float) -> None:
        """Wbar and the layers (GCSA builds them after W, in the reference's order)."""
        # Wbar is unused without layers (stage 1): not built, as in the reference checkpoints
        self.affinity_proj = (
            nn.Identity() if aff_in == output_dim or num_layers == 0
            else nn.Linear(aff_in, output_dim)
        )
        self.layers = nn.ModuleList(
            [AttentionalLayer(output_dim, num_heads, attn_dropout_p) for _ in range(num_layers)]
        )

    def refine(self, a: Tensor) -> Tensor:
        """Refined descriptors (B, 1+K, out) of affinity features `a` (B, 1+K, L+1+aff_dim)."""
        x = self.affinity_proj(a)
        for layer in self.layers:
            x = layer(x)
        return F.normalize(x, dim=-1)


class GCSA(Refiner):
    """Re-ranks the top K of N candidates from visual and non-visual affinity features.

    With `num_members` > 1 it is an ensemble: the members share the input (dropout, W and the
    affinity features) and each refines it with its own Wbar and layers; the re-ranking scores
    are their mean. Member 0 keeps the reference layout's names, the others are `members.*`."""

    def __init__(
        self,
        input_dim: int,
        proj_dim: int,
        output_dim: int,
        K: int,
        L: int,
        num_layers: int,
        num_heads: int,
        aff_dim: int,
        input_dropout_p: float = 0.0,
        attn_dropout_p: float = 0.0,
        num_members: int = 1,
    ):
        nn.Module.__init__(self)
        if L > K or K < 1 or L < 0:
            raise UserError(f"GCSA needs 0 <= L <= K and K >= 1, got K={K}, L={L}.")
        if num_members < 1 or (num_members > 1 and num_layers == 0):
            raise UserError(f"GCSA needs num_members >= 1, and one member without layers (W "
                            f"only), got {num_members} with {num_layers} layers.")
        self.conf = dict(
            input_dim=input_dim, proj_dim=proj_dim, output_dim=output_dim, K=K, L=L,
            num_layers=num_layers, num_heads=num_heads, aff_dim=aff_dim,
            input_dropout_p=input_dropout_p, attn_dropout_p=attn_dropout_p,
            **({"num_members": num_members} if num_members > 1 else {}),
        )
        self.K, self.L, self.input_dim, self.aff_dim = K, L, input_dim, aff_dim
        self.input_dropout = InputDropout(input_dropout_p, rescale=input_dim != proj_dim)
        self.input_proj = (
            nn.Identity() if input_dim == proj_dim else nn.Linear(input_dim, proj_dim)
        )
        aff_in = L + 1 + aff_dim
        self.build_refiner(aff_in, output_dim, num_layers, num_heads, attn_dropout_p)
        self.members = nn.ModuleList(
            [Refiner(aff_in, output_dim, num_layers, num_heads, attn_dropout_p)
             for _ in range(num_members - 1)])

    @classmethod
    def csa(
        cls, input_dim: int, output_dim: int, K: int, L: int, num_layers: int, num_heads: int,
        attn_dropout_p: float = 0.0,
    ) -> "GCSA":
        """The CSA baseline: raw-descriptor (identity W) visual affinities, no side information."""
        return cls(input_dim, input_dim, output_dim, K, L, num_layers, num_heads, 0,
                   0.0, attn_dropout_p)

    def project(self, desc: Tensor, owned: bool = False) -> Tensor:
        """Input dropout, W and L2 normalisation of descriptors (..., D) -> (..., D0).

        `owned`: `desc` is the caller's own copy (a training batch) and may be overwritten.
        Then, and wherever dropout or W made a new tensor that needs no gradient, dropout and
        normalisation work in place: the same values as `F.normalize`, without two more copies
        of the large (B, 1+N, D) input (the training's most memory-bound steps)."""
        if desc.shape[-1] != self.input_dim:
            raise UserError(
                f"The model was built for {self.input_dim}-D descriptors, got {desc.shape[-1]}-D: "
                "use a checkpoint trained on the same global descriptor conf."
            )
        x = self.input_proj(self.input_dropout(desc, inplace=owned and not desc.requires_grad))
        if x.requires_grad or (x is desc and not owned):
            return F.normalize(x, dim=-1)
        return x.div_(x.norm(2, -1, keepdim=True).clamp_min(1e-12))  # F.normalize's eps

    def affinity_features(self, x: Tensor, affinities: Sequence[Tensor] = ()) -> Tensor:
        """Visual affinity of projected `x` (B, 1+N, D0) with the cut side affinities appended."""
        K, L = self.K, self.L
        n = x.shape[1] - 1
        parts = [x[:, : K + 1] @ x[:, : L + 1].transpose(1, 2)]
        for i, aff in enumerate(affinities):
            if aff.dim() != 3 or aff.shape[0] != x.shape[0] or aff.shape[1] != aff.shape[2]:
                raise ValueError(
                    f"Affinity {i} must be (B, N, N) or (B, 1+N, 1+N) with B={x.shape[0]}, "
                    f"N={n}; got {tuple(aff.shape)}."
                )
            aff = aff.to(parts[0].dtype)
            if aff.shape[-1] == n + 1:  # with query: rows 0..K, columns 0..L
                parts.append(aff[:, : K + 1, : L + 1])
            elif aff.shape[-1] == n:  # database only: zero query row, columns 1..L
                parts.append(F.pad(aff[:, :K, :L], (0, 0, 1, 0)))
            else:
                raise ValueError(
                    f"Affinity {i} has size {aff.shape[-1]}, expected N={n} (database only) "
                    f"or 1+N={n + 1} (with query)."
                )
        a = torch.cat(parts, dim=-1)
        if a.shape[-1] != L + 1 + self.aff_dim:
            raise UserError(
                f"The affinities give {a.shape[-1] - L - 1} side features per node, the model "
                f"expects aff_dim={self.aff_dim}: pass the affinities it was trained with."
            )
        return a

    def forward(self, desc: Tensor, affinities: Sequence[Tensor] = ()) -> Tensor:
        """Refined, L2-normalised descriptors (B, 1+K, out) of the query and top K candidates.

        `desc` (B, 1+N, D), candidates in initial order, N >= K. With zero layers: the
        projected descriptors (B, 1+K, D0). An ensemble: its member 0's.
        """
        return self.member_outputs(desc, affinities)[0]

    def member_outputs(self, desc: Tensor, affinities: Affinities = (), owned: bool = False
                       ) -> list[Tensor]:
        """`forward` of every member (one for a single model), the input computed once.
        `affinities` may be a function that computes them: it runs on a thread of its own while
        the descriptors are projected (`threads.beside`). `owned` as for `project`."""
        if desc.dim() != 3 or desc.shape[1] - 1 < self.K:
            raise ValueError(
                f"Descriptors must be (B, 1+N, D) with N >= K={self.K}, got {tuple(desc.shape)}."
            )
        pending = beside(affinities) if callable(affinities) else None
        x = self.project(desc, owned)
        if pending is not None:
            affinities = pending.result()
        if len(self.layers) == 0:
            return [x[:, : self.K + 1]]
        a = self.affinity_features(x, affinities)
        return [self.refine(a), *(member.refine(a) for member in self.members)]

    def member_scores(self, desc: Tensor, affinities: Affinities = (), owned: bool = False
                      ) -> list[Tensor]:
        """Per member, the cosine similarity (B, K) of each top-K candidate with the refined
        query (what the AP loss of each member reads). `owned` as for `project`."""
        return [(out[:, 1:] @ out[:, :1].transpose(1, 2)).squeeze(-1)
                for out in self.member_outputs(desc, affinities, owned)]

    def scores(self, desc: Tensor, affinities: Affinities = ()) -> Tensor:
        """Cosine similarity (B, K) of each of the top K candidates with the refined query,
        averaged over the members of an ensemble."""
        scores = self.member_scores(desc, affinities)
        return scores[0] if len(scores) == 1 else torch.stack(scores).mean(0)

    @torch.no_grad()
    def rerank(self, desc: Tensor, affinities: Sequence[Tensor] = ()) -> Tensor:
        """New order (B, N) of the candidates: top K re-ranked, the rest in initial order."""
        sim = self.scores(desc, affinities)
        order = torch.sort(sim.float(), dim=1, descending=True, stable=True).indices
        n = desc.shape[1] - 1
        tail = torch.arange(self.K, n, device=order.device).expand(order.shape[0], -1)
        return torch.cat([order, tail], dim=1)


def save_checkpoint(
    path: Path | str, model: GCSA, affinity: Sequence[str], affinity_conf: dict | None = None,
    **extra: Any,
) -> Path:
    """Save `model` in the reference layout (constructor args, "affinity", "model") + `extra`,
    and its `affinity_conf` ({} if None): the entry that tells ours from official checkpoints."""
    model = getattr(model, "module", model)  # unwrap DistributedDataParallel
    ckpt = dict(model.conf)
    ckpt["affinity"] = list(affinity)
    ckpt["affinity_conf"] = dict(affinity_conf or {})
    ckpt["model"] = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    clash = set(extra) & set(ckpt)
    if clash:
        raise ValueError(f"Extra checkpoint entries {sorted(clash)} clash with the layout.")
    ckpt.update(extra)
    return _write(path, ckpt)


def _write(path: Path | str, ckpt: dict[str, Any]) -> Path:
    """torch.save `ckpt` atomically (torch cannot report a failed write cleanly: the bytes
    are written here)."""
    buffer = io.BytesIO()
    torch.save(ckpt, buffer)
    with atomic_path(Path(path)) as tmp:
        tmp.write_bytes(buffer.getbuffer())
    return Path(path)


def update_checkpoint(path: Path | str, **entries: Any) -> Path:
    """Add or replace entries of a checkpoint file (atomically), e.g. an evaluation of it."""
    ckpt = read_checkpoint(path)
    clash = set(entries) & {*CONSTRUCTOR_ARGS, "model", "affinity", "affinity_conf"}
    if clash:
        raise ValueError(f"Entries {sorted(clash)} would change the model of {path}.")
    return _write(path, {**ckpt, **entries})


def is_official(ckpt: dict[str, Any]) -> bool:
    """Whether a checkpoint dict comes from the reference implementation: ours always hold
    "affinity_conf" (`save_checkpoint`), the reference's never do."""
    return "affinity_conf" not in ckpt


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


PICKLE_PROTOCOL_MARK = 0x80  # first byte of a pickle of protocol >= 2 (torch's legacy format)


def read_checkpoint(
    path: Path | str, map_location: Any = "cpu", trusted: bool = False
) -> dict[str, Any]:
    """The raw checkpoint dict, loaded with `weights_only=True` unless `trusted`.

    MissingInputError / UserError for a missing path or a folder, FormatError for a file that
    is not a torch checkpoint (empty, truncated, another format) or not in the GCSA layout.
    """
    path = Path(path)
    existing_file("checkpoint", path)
    with open(path, "rb") as fd:
        first = fd.read(1)
    if not zipfile.is_zipfile(path) and first != bytes([PICKLE_PROTOCOL_MARK]):
        raise FormatError(
            f"Checkpoint {path} is not a torch checkpoint (empty, truncated or another format)."
        )
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=not trusted)
    except pickle.UnpicklingError as err:
        if not zipfile.is_zipfile(path):  # a legacy pickle that torch cannot read either
            raise FormatError(f"Checkpoint {path} is not a torch checkpoint (truncated or "
                              f"another format): {_first_line(err)}") from err
        raise FormatError(
            f"Checkpoint {path} holds objects beyond tensors and plain types; if you trust the "
            f"file, load it with trusted=True. ({_first_line(err)})"
        ) from err
    except (RuntimeError, EOFError, OSError, ValueError, IndexError) as err:
        # torch's reader fails in many ways on a damaged archive or pickle
        raise FormatError(f"Checkpoint {path} is not a readable torch checkpoint (truncated or "
                          f"damaged): {_first_line(err)}") from err
    if not isinstance(ckpt, dict):
        raise FormatError(f"Checkpoint {path} is not a dict but {type(ckpt).__name__}.")
    missing = [k for k in (*CONSTRUCTOR_ARGS, "model") if k not in ckpt]
    if missing:
        raise FormatError(f"Checkpoint {path} lacks the entries {missing} of the GCSA layout.")
    return ckpt


def _state_dict_mismatch(model: nn.Module, state: Any) -> str:
    """The missing, unexpected and misshapen keys of `state` for `model` ('' if none)."""
    if not isinstance(state, dict):
        return f"its state dict is a {type(state).__name__}, not a dict"
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [f"{k} {tuple(getattr(state[k], 'shape', ()))} instead of {tuple(v.shape)}"
              for k, v in expected.items()
              if k in state and getattr(state[k], "shape", None) != v.shape]
    found = (("missing keys", missing), ("unexpected keys", unexpected), ("wrong shapes", shapes))
    return "; ".join(f"{what} {keys}" for what, keys in found if keys)


def load_checkpoint(
    path: Path | str, map_location: Any = "cpu", trusted: bool = False
) -> tuple[GCSA, dict[str, Any]]:
    """Build the GCSA of a checkpoint and load its weights; returns (model in eval mode, dict)."""
    ckpt = read_checkpoint(path, map_location, trusted)
    try:
        model = GCSA(**{k: ckpt[k] for k in CONSTRUCTOR_ARGS},
                     num_members=ckpt.get("num_members", 1))
        mismatch = _state_dict_mismatch(model, ckpt["model"])
        if mismatch:
            raise ValueError(mismatch)
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, ValueError, TypeError) as err:
        raise FormatError(
            f"Checkpoint {path} does not fit its own constructor args: {_first_line(err)}"
        ) from err
    broken = [k for k, v in ckpt["model"].items()
              if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all()]
    if broken:  # NaN scores would order the pairs arbitrarily
        raise FormatError(f"Checkpoint {path} has NaN or inf weights in {len(broken)} "
                          f"tensor(s), e.g. '{broken[0]}'.")
    ckpt.setdefault("affinity", [])
    if isinstance(map_location, (str, torch.device)):
        model = model.to(map_location)
    return model.eval(), ckpt
