"""Test helper: checkpoints in the exact layout of the reference implementation (ghanning/GCSA).

Written from the reference implementation's checkpoint layout, not with gcsa_hloc.model: the constructor
arguments as top-level keys, "affinity" (names in order) and "model" (the state dict under the
reference key names), and nothing else; in particular no "affinity_conf", which only our
checkpoints carry. The weights are random, from torch.manual_seed(seed).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch


def linear(prefix: str, n_in: int, n_out: int) -> dict[str, torch.Tensor]:
    """Weights of an nn.Linear(n_in, n_out) under `prefix`, of PyTorch's initial scale."""
    scale = n_in ** -0.5
    return {f"{prefix}.weight": torch.randn(n_out, n_in) * scale,
            f"{prefix}.bias": torch.randn(n_out) * scale}


def layer_norm(prefix: str, dim: int) -> dict[str, torch.Tensor]:
    return {f"{prefix}.weight": 1 + 0.1 * torch.randn(dim),
            f"{prefix}.bias": 0.1 * torch.randn(dim)}


def official_state_dict(input_dim: int, proj_dim: int, output_dim: int, L: int, num_layers: int,
                        aff_dim: int) -> dict[str, torch.Tensor]:
    """The reference network's state dict; stage 1 (no layer) holds input_proj only."""
    state = linear("input_proj", input_dim, proj_dim) if input_dim != proj_dim else {}
    if num_layers == 0:
        return state
    if L + 1 + aff_dim != output_dim:
        state |= linear("affinity_proj", L + 1 + aff_dim, output_dim)
    D = output_dim
    for i in range(num_layers):
        p = f"layers.{i}"
        state |= layer_norm(f"{p}.attn_norm", D)
        state[f"{p}.attn.in_proj_weight"] = torch.randn(3 * D, D) * D ** -0.5
        state[f"{p}.attn.in_proj_bias"] = 0.1 * torch.randn(3 * D)
        state |= linear(f"{p}.attn.out_proj", D, D)
        state |= layer_norm(f"{p}.mlp_norm", D)
        state |= linear(f"{p}.mlp.0", D, 4 * D)
        state |= linear(f"{p}.mlp.2", 4 * D, D)
    return state


def write_official_checkpoint(
    path: Path, stage: int, affinity: Sequence[str] = ("positional-db", "radio"),
    input_dim: int = 16, proj_dim: int = 8, output_dim: int = 16, K: int = 5, L: int = 4,
    num_heads: int = 2, seed: int = 0,
) -> Path:
    """An official stage-1 (no GNN layer, no affinity, W only) or stage-2 (one layer, the
    `affinity` names: "positional-db" adds L features, "radio" L + 1) checkpoint at `path`."""
    if stage not in (1, 2):
        raise ValueError(f"stage must be 1 or 2, not {stage}")
    affinity = list(affinity) if stage == 2 else []
    num_layers = 1 if stage == 2 else 0
    aff_dim = sum(L if name.endswith("-db") else L + 1 for name in affinity)
    torch.manual_seed(seed)
    ckpt = dict(input_dim=input_dim, proj_dim=proj_dim, output_dim=output_dim, K=K, L=L,
                num_layers=num_layers, num_heads=num_heads, aff_dim=aff_dim,
                input_dropout_p=0.2 if stage == 1 else 0.7, attn_dropout_p=0.7,
                affinity=affinity,
                model=official_state_dict(input_dim, proj_dim, output_dim, L, num_layers, aff_dim))
    torch.save(ckpt, path)
    return Path(path)
