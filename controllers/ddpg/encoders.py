"""The encoder variants of the DRL study (paper Sec. IV-B-2, Fig. DRL_comparison), by one key.

Every variant maps the three windows of Eqs. recent_segment, daily_segment,
weekly_segment, each (B, N, F', T), to y_t (B, out_dim) of Eq. state, so the
agent, its budget and its training stages stay the same; only the encoder changes:

- ``sta``: the MG-ASTGCN (:class:`~twin.controllers.ddpg.astgcn.MGASTGCN`), spatial and
  temporal attention learned (Eqs. spatial_att, temporal_att);
- ``conv``: the same ST components without attention (E = I, S uniform on each ball): the
  Chebyshev graph convolution and the temporal convolution alone (the paper's Conv-DRL);
- ``cs``: S and E are cosine similarities of the node (step) feature series, parameter-free,
  in place of the learned attention (CS-DRL);
- ``js``: the same with the extended Jaccard (Tanimoto) similarity (JS-DRL);
- ``mlp``: no graph encoder, a two-layer MLP on the flattened windows (MLP-DRL).

:func:`build_encoder` builds one from an :class:`EncoderConfig` and the Chebyshev
polynomials; every variant keeps the polynomials as its ``cheb`` buffer, so a policy
file of any variant carries the topology check of :mod:`policyfile`. Why the similarities
are normalised as they are and what each variant costs: docs/drl_study.md.
"""

from __future__ import annotations

from dataclasses import replace
from typing import cast

import numpy as np
import torch
from torch import nn

from twin.controllers.ddpg.astgcn import GRAIN_NAMES, MGASTGCN, EncoderConfig, grain_layers
from twin.controllers.ddpg.stblock import Graph, STBlock

__all__ = ["ENCODERS", "DEFAULT_ENCODER", "Encoder", "build_encoder", "encoder_config_for",
           "check_kind", "SimilarityEncoder", "MLPEncoder", "similarity"]

ENCODERS = ("sta", "conv", "cs", "js", "mlp")
"""The encoder variants, by the key that selects them (``DDPGConfig.encoder``)."""
DEFAULT_ENCODER = "sta"

MLP_HIDDEN = 128
"""Hidden width of the ``mlp`` variant's one hidden layer."""
_EPS = 1e-6


def encoder_config_for(kind: str, config: EncoderConfig) -> EncoderConfig:
    """The configuration a variant is built with: ``conv`` has no attention, the others as given."""
    check_kind(kind)
    return replace(config, attention=False) if kind == "conv" else config


def check_kind(kind: str) -> str:
    if kind not in ENCODERS:
        raise ValueError(f"encoder {kind!r} is not one of {', '.join(ENCODERS)}")
    return kind


def build_encoder(kind: str, config: EncoderConfig, cheb: np.ndarray | torch.Tensor) -> "Encoder":
    """The encoder ``kind`` (one of :data:`ENCODERS`) for ``config`` and the polynomials ``cheb``.

    ``sta`` is exactly ``MGASTGCN(config, cheb)``: the same modules created in the same
    order, so the same seed gives the same weights as before the variants existed.
    """
    config = encoder_config_for(kind, config)
    if kind in ("sta", "conv"):
        return MGASTGCN(config, cheb)
    if kind in ("cs", "js"):
        return SimilarityEncoder(config, cheb, kind)
    return MLPEncoder(config, cheb)


def similarity(a: torch.Tensor, kind: str) -> torch.Tensor:
    """Pairwise similarity in [0, 1] of the rows of ``a`` (B, M, L): (B, M, M).

    ``cs``: (1 + cos) / 2, the cosine shifted onto [0, 1] so that it can weigh;
    ``js``: the extended Jaccard (Tanimoto) coefficient a.b / (|a|^2 + |b|^2 - a.b) of
    real vectors, negative values (opposed series) clipped to 0. Both are 1 on the
    diagonal; both are matrix products, so they cost what a dot-product attention does.
    """
    gram = torch.bmm(a, a.transpose(1, 2))
    sq = gram.diagonal(dim1=1, dim2=2)
    if kind == "cs":
        norm = sq.clamp_min(_EPS).sqrt()
        return 0.5 * (1.0 + gram / (norm[:, :, None] * norm[:, None, :]))
    if kind == "js":
        den = (sq[:, :, None] + sq[:, None, :] - gram).clamp_min(_EPS)
        return (gram / den).clamp_min(0.0)
    raise ValueError(f"similarity kind {kind!r} is not 'cs' or 'js'")


def _normalised(weights: torch.Tensor, mask: torch.Tensor | None, dim: int) -> torch.Tensor:
    """Weights that sum to 1 along ``dim`` (zero where ``mask`` is False), as a softmax would."""
    if mask is not None:
        weights = weights * mask
    return weights / weights.sum(dim=dim, keepdim=True).clamp_min(_EPS)


class SimilarityEncoder(nn.Module):
    """MG-ASTGCN with similarity in place of attention (``cs`` or ``js``).

    The same ST components as :class:`MGASTGCN` (graph convolution, temporal convolution,
    residual, layer norm: :class:`STBlock` built without attention, whose parts are called
    here), but E and S come from the input: E's column j is step j's similarity to every
    step (over the (N * F) vectors of the steps), normalised over the source steps; S's row
    i is bus i's similarity to the buses of its ball (over the buses' (T * F) series),
    normalised over the ball. No parameters in either; the rest learns as in ``sta``.
    """

    cheb: torch.Tensor              # a buffer (register_buffer), named for a type checker

    def __init__(self, config: EncoderConfig, cheb: np.ndarray | torch.Tensor, kind: str) -> None:
        super().__init__()
        if kind not in ("cs", "js"):
            raise ValueError(f"SimilarityEncoder kind must be 'cs' or 'js', got {kind!r}")
        self.kind, self.config = kind, config
        cheb_t = cheb.detach() if isinstance(cheb, torch.Tensor) else torch.as_tensor(np.asarray(cheb))
        self.register_buffer("cheb", cheb_t.to(torch.float32).clone())
        self.graph = Graph(self.cheb)
        self.register_load_state_dict_post_hook(_rebuild_graph)
        self.blocks, self.fold, self.fc = grain_layers(config, self.graph.d, attention=False)

    def maps(self, x: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        """(E (B, T, T) or None for one step, X~ = X E, S dense (B, N, N)) of a block's input
        x (B, N, T, F): E from x, S from X~, as the attention of an STA block."""
        b, n, t, f = x.shape
        e, x_att = None, x
        if t > 1:
            steps = x.transpose(1, 2).reshape(b, t, n * f)
            e = _normalised(similarity(steps, self.kind), None, dim=-2)
            x_att = torch.einsum("bij,bnif->bnjf", e, x).contiguous()
        s = _normalised(similarity(x_att.reshape(b, n, t * f), self.kind), self.graph.ball, dim=-1)
        return e, x_att, s

    def _block(self, block: STBlock, x: torch.Tensor) -> torch.Tensor:
        _, x_att, s_dense = self.maps(x)
        s_ball = self.graph.to_ball(s_dense)
        dense = self.graph.prefers_dense(x.shape[0])
        g = block.graph_conv(x_att, s_dense if dense else s_ball, self.graph,
                             self.graph.ball_size, dense=dense, scope="ball")
        return block.norm(torch.relu(block.time_conv(g) + block.residual(x)))

    def forward(self, x_recent: torch.Tensor, x_daily: torch.Tensor,
                x_weekly: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        batch = x_recent.shape[0]
        parts = []
        for name, x in zip(GRAIN_NAMES, (x_recent, x_daily, x_weekly)):
            h = x.to(self.cheb.dtype).transpose(2, 3).contiguous()          # (B, N, T, F)
            for block in cast(nn.ModuleList, self.blocks[name]):
                h = self._block(cast(STBlock, block), h)
            parts.append(self.fold[name](h.reshape(batch, cfg.n_nodes, -1)))
        return torch.relu(self.fc(torch.cat(parts, dim=-1).reshape(batch, -1)))


def _rebuild_graph(module: SimilarityEncoder, _keys) -> None:
    module.graph = Graph(module.cheb).to(device=module.cheb.device, dtype=module.cheb.dtype)


class MLPEncoder(nn.Module):
    """No graph encoder: y = ReLU(W_2 ReLU(W_1 [recent, daily, weekly] + b_1) + b_2).

    The windows flattened (N * F' * (T_r + T_d + T_w) inputs) through one hidden layer of
    :data:`MLP_HIDDEN`; the graph is not used (``cheb`` is kept only so that a policy file
    is checked against its network's topology like any other).
    """

    cheb: torch.Tensor              # a buffer (register_buffer), named for a type checker

    def __init__(self, config: EncoderConfig, cheb: np.ndarray | torch.Tensor) -> None:
        super().__init__()
        self.config = config
        cheb_t = cheb.detach() if isinstance(cheb, torch.Tensor) else torch.as_tensor(np.asarray(cheb))
        self.register_buffer("cheb", cheb_t.to(torch.float32).clone())
        n_in = config.n_nodes * config.n_features * sum(config.grains)
        self.net = nn.Sequential(nn.Linear(n_in, MLP_HIDDEN), nn.ReLU(),
                                 nn.Linear(MLP_HIDDEN, config.out_dim), nn.ReLU())

    def forward(self, x_recent: torch.Tensor, x_daily: torch.Tensor,
                x_weekly: torch.Tensor) -> torch.Tensor:
        b = x_recent.shape[0]
        flat = torch.cat([w.reshape(b, -1) for w in (x_recent, x_daily, x_weekly)], dim=-1)
        return self.net(flat.to(self.cheb.dtype))


Encoder = MGASTGCN | SimilarityEncoder | MLPEncoder
"""Any variant: each has ``config`` (:class:`EncoderConfig`), ``cheb`` and
``forward(recent, daily, weekly) -> y``."""
