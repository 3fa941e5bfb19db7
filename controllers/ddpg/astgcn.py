"""MG-ASTGCN: the multi-grained attention-based spatial-temporal graph encoder (paper Sec. III-A).

``encoder_for(net)`` builds it for a network; ``MGASTGCN(config, cheb)`` from
plain data (:class:`EncoderConfig`, stored in checkpoints) and the Chebyshev
polynomials. ``forward(x_recent, x_daily, x_weekly)`` takes the three segments
of Eqs. recent_segment, daily_segment, weekly_segment, each (B, N, F', T) with
the node features of Eq. node_feature_vec zero-padded to F' (Eq.
graph_feature_vec, :func:`node_feature_size`), and returns y_t (B, out_dim),
the ST features appended to the DDPG state (Eq. state).

Per grain, ``n_blocks`` ST components (:class:`~twin.controllers.ddpg.stblock.STBlock`,
Fig. structure_ST_component): temporal attention (Eqs. temporal_att,
temporal_att_softmax), spatial attention (Eqs. spatial_att,
spatial_att_softmax), the attended Chebyshev graph convolution (Eq.
spatial_graph_conv_rewrite) and a strided temporal convolution (Eq.
temporal_conv). Each grain's last output is folded per bus, the three are
concatenated and a fully-connected layer with ReLU gives y (Eq.
output_ASTGCN). The architecture as ASTGCN (Guo et al. 2019) and the paper
write it, the CPU cost of each choice and how the paper's ambiguities are
resolved: docs/astgcn.md.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping, cast

import numpy as np
import torch
from torch import nn

from twin.controllers.ddpg.stblock import Graph, STBlock, steps_after
from twin.features import node_feature_size as _feature_size

__all__ = ["EncoderConfig", "MGASTGCN", "encoder_for", "grain_layers", "node_feature_size", "config_dict",
           "GRAIN_NAMES", "SCOPES"]

GRAIN_NAMES = ("recent", "daily", "weekly")
"""The three segments of Eqs. recent_segment, daily_segment, weekly_segment, in input order."""

SCOPES = ("ball", "all")
"""Domains of the spatial softmax (:attr:`EncoderConfig.attention_scope`)."""


def node_feature_size(net) -> int:
    """F' of Eq. graph_feature_vec, the environment's (:func:`twin.features.node_feature_size`)."""
    return _feature_size(net)


def config_dict(config) -> dict[str, Any]:
    """A configuration dataclass as plain data: its fields, tuples as lists (JSON-ready)."""
    return {f.name: (list(v) if isinstance(v := getattr(config, f.name), tuple) else v)
            for f in fields(config)}


@dataclass(frozen=True)
class EncoderConfig:
    """Everything that defines the encoder's architecture (plain data, stored in checkpoints).

    The paper fixes the segment lengths (Table tab:parameters) and three ST
    components (Sec. IV-A); the rest it leaves open, and the defaults are
    chosen for training on two CPU cores (docs/astgcn.md gives the cost).
    """

    n_nodes: int
    """N, the buses of the network (``net.n_bus``)."""
    n_features: int
    """F', features per bus and step (:func:`node_feature_size`)."""
    grains: tuple[int, int, int] = (32, 16, 4)
    """Segment lengths T_r, T_d, T_w (Table tab:parameters)."""
    k: int = 3
    """Chebyshev order K: polynomials T_0 .. T_{K-1} (Eq. spatial_graph_conv_rewrite)."""
    n_blocks: int = 1
    """ST components stacked per grain. Sec. IV-A: "the number of ST components inside our
    MG-ASTGCN is 3", read as 3 in all, one per grain (the shipped policies); 3 per grain, as
    ASTGCN stacks them, is the other reading (docs/astgcn.md: its cost)."""
    cheb_filters: int = 4
    """Output channels of every graph convolution (theta_k: F_in -> cheb_filters)."""
    time_filters: int = 8
    """Output channels of every temporal convolution h_theta (Eq. temporal_conv): the block width."""
    time_strides: tuple[int, int, int] = (8, 4, 1)
    """Stride of the temporal convolution in each grain's first ST component (later ones: 1):
    32 hours -> 4 steps of 8 hours, 16 days -> 4 steps of 4 days, 4 weeks stay 4."""
    node_dim: int = 8
    """Per-bus summary of each grain's last block (time folded in) before the fusion."""
    out_dim: int = 64
    """Size of y_t (Eq. output_ASTGCN), appended to the DDPG state (Eq. state)."""
    attention: bool = True
    """False: the paper's Conv-DRL ablation (Sec. IV-D): no ST attention, E = I and S uniform."""
    attention_scope: str = "ball"
    """Domain of the spatial softmax: ``"ball"``, the buses within K-1 hops (the only entries
    T_k * S uses), or ``"all"``, every bus as Eq. spatial_att_softmax (slower: docs/astgcn.md)."""

    def __post_init__(self) -> None:
        problems = []
        for name in ("grains", "time_strides"):
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "attention":
                if not isinstance(value, (bool, np.bool_)):
                    problems.append(f"attention: must be true or false, got {value!r}")
                continue
            if f.name == "attention_scope":
                if value not in SCOPES:
                    problems.append(f"attention_scope: must be one of {SCOPES}, got {value!r}")
                continue
            items = (value,)
            if f.name in ("grains", "time_strides"):
                if not isinstance(value, tuple) or len(value) != len(GRAIN_NAMES):
                    problems.append(f"{f.name}: must be {len(GRAIN_NAMES)} integers "
                                    f"(recent, daily, weekly), got {value!r}")
                    continue
                items = value
            if any(not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)) or v < 1
                   for v in items):
                problems.append(f"{f.name}: must be integer(s) >= 1, got {value!r}")
        if problems:
            raise ValueError("EncoderConfig: " + "; ".join(problems))
        for name in ("grains", "time_strides"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        for name in ("n_nodes", "n_features", "k", "n_blocks", "cheb_filters", "time_filters",
                     "node_dim", "out_dim"):
            object.__setattr__(self, name, int(getattr(self, name)))
        object.__setattr__(self, "attention", bool(self.attention))

    @property
    def steps_out(self) -> tuple[int, ...]:
        """Length of each grain's time axis after its ST components."""
        return tuple(steps_after(t, s) for t, s in zip(self.grains, self.time_strides))

    def to_dict(self) -> dict[str, Any]:
        """Plain data (ints, a bool, a string, lists of ints), e.g. for a checkpoint's JSON."""
        return config_dict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EncoderConfig":
        """Inverse of :meth:`to_dict`; unknown or missing keys raise ``ValueError`` naming them.

        Every field is required: a checkpoint must not take a default that may
        have changed since it was written.
        """
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(d) - set(names))
        missing = sorted(set(names) - set(d))
        if unknown or missing:
            parts = ([f"unknown keys {unknown}"] if unknown else []) + \
                    ([f"missing keys {missing}"] if missing else [])
            raise ValueError(f"EncoderConfig.from_dict: {'; '.join(parts)} (known: {names})")
        return cls(**dict(d))


class MGASTGCN(nn.Module):
    """The MG-ASTGCN encoder: ``forward(x_recent, x_daily, x_weekly) -> y`` (B, out_dim).

    Each input is (B, N, F', T_grain) float32 (Eqs. recent/daily/weekly_segment,
    buses in the network's order, features as in Eq. node_feature_vec). Every
    grain runs through ``n_blocks`` ST components (:class:`STBlock`); each
    grain's last output is folded per bus to ``node_dim`` values, the three are
    concatenated (Eq. output_ASTGCN's concat) and a fully-connected layer with
    ReLU gives y.

    ``cheb`` (K, N, N) are the Chebyshev polynomials of the scaled Laplacian
    (:func:`twin.grid.graph.chebyshev_polynomials`): a buffer, computed once,
    never inside ``forward``. With ``keep_attention = True`` a forward leaves
    ``last_attention = {grain: [(S, E), ...]}``, detached, one pair per block:
    S (B, N, N) rows sum to 1, E (B, T, T) columns sum to 1 (X~ = X E).
    """

    cheb: torch.Tensor              # a buffer (register_buffer), named for a type checker

    def __init__(self, config: EncoderConfig, cheb: np.ndarray | torch.Tensor) -> None:
        super().__init__()
        if not isinstance(config, EncoderConfig):
            raise TypeError(f"config must be an EncoderConfig, got {type(config).__name__}")
        cheb_t = cheb.detach() if isinstance(cheb, torch.Tensor) else torch.as_tensor(np.asarray(cheb))
        _check_cheb(cheb_t, config)
        self.config = config
        self.register_buffer("cheb", cheb_t.to(torch.float32).clone())
        self.graph = Graph(self.cheb)
        self.register_load_state_dict_post_hook(_after_load)
        self.blocks, self.fold, self.fc = grain_layers(config, self.graph.d,
                                                       attention=config.attention,
                                                       scope=config.attention_scope)
        self.keep_attention = False
        self.last_attention: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] | None = None

    def forward(self, x_recent: torch.Tensor, x_daily: torch.Tensor,
                x_weekly: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        inputs = (x_recent, x_daily, x_weekly)
        batch = x_recent.shape[0] if x_recent.ndim == 4 else -1
        for name, x, t in zip(GRAIN_NAMES, inputs, cfg.grains):
            want = (batch, cfg.n_nodes, cfg.n_features, t)
            if tuple(x.shape) != want:
                raise ValueError(f"x_{name} has shape {tuple(x.shape)}, expected "
                                 f"(batch, n_nodes, n_features, T_{name[0]}) = {want}")
        # channels-last inside: features and channels are mixed by flat matrix products
        return self.channels_last(*(x.to(self.cheb.dtype).transpose(2, 3).contiguous()
                                    for x in inputs))

    def channels_last(self, h_recent: torch.Tensor, h_daily: torch.Tensor,
                      h_weekly: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` of the segments laid out channels-last, (B, N, T, F') each, contiguous
        and in the encoder's dtype: the layout every ST component works in. The ``ddpg``
        controller builds its windows this way, so no transposed copy is made each hour; the
        result is :meth:`forward`'s, bit for bit. Shapes are not checked here."""
        cfg = self.config
        batch = h_recent.shape[0]
        keep = self.keep_attention and cfg.attention
        attention: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {}
        parts = []
        for name, h in zip(GRAIN_NAMES, (h_recent, h_daily, h_weekly)):
            attention[name] = []
            for block in cast(nn.ModuleList, self.blocks[name]):
                h, s, e = block(h, self.graph, attention=keep)
                if keep:
                    attention[name].append((s.detach(), e.detach()))
            parts.append(self.fold[name](h.reshape(batch, cfg.n_nodes, -1)))
        self.last_attention = attention if keep else None
        fused = torch.cat(parts, dim=-1).reshape(batch, -1)             # concat of Eq. output_ASTGCN
        return torch.relu(self.fc(fused))


def grain_layers(config: EncoderConfig, ball_width: int, **block_options: Any
                 ) -> tuple[nn.ModuleDict, nn.ModuleDict, nn.Linear]:
    """The layers of Eq. output_ASTGCN: per grain its ``n_blocks`` ST components
    (:class:`STBlock` with ``block_options``), its fold layer, and the output layer ``fc``,
    as ``(blocks, fold, fc)``. Made in this order, so the same seed gives the same weights to
    every encoder built on them (:class:`MGASTGCN`, the similarity variants)."""
    blocks, fold = nn.ModuleDict(), nn.ModuleDict()
    for name, t, stride in zip(GRAIN_NAMES, config.grains, config.time_strides):
        grain, f = [], config.n_features
        for i in range(config.n_blocks):
            block = STBlock(config.n_nodes, f, t, k=config.k, cheb_filters=config.cheb_filters,
                            time_filters=config.time_filters, stride=stride if i == 0 else 1,
                            ball_width=ball_width, **block_options)
            grain.append(block)
            f, t = config.time_filters, block.steps_out
        blocks[name] = nn.ModuleList(grain)
        fold[name] = nn.Linear(t * config.time_filters, config.node_dim)
    fc = nn.Linear(config.n_nodes * len(GRAIN_NAMES) * config.node_dim, config.out_dim)
    return blocks, fold, fc


def _after_load(module: MGASTGCN, _keys) -> None:
    # the index structure follows the (possibly different) loaded polynomials
    _check_cheb(module.cheb, module.config)
    module.graph = Graph(module.cheb).to(device=module.cheb.device, dtype=module.cheb.dtype)


def _check_cheb(cheb: torch.Tensor, config: EncoderConfig) -> None:
    want = (config.k, config.n_nodes, config.n_nodes)
    if tuple(cheb.shape) != want:
        raise ValueError(f"cheb has shape {tuple(cheb.shape)} but config (k={config.k}, "
                         f"n_nodes={config.n_nodes}) needs (k, n_nodes, n_nodes) = {want}")
    if not torch.isfinite(cheb).all():
        raise ValueError("cheb holds non-finite values")


def encoder_for(net, **overrides: Any) -> MGASTGCN:
    """An encoder for ``net``: N and F' from the network, the Chebyshev polynomials of its graph.

    ``overrides`` are :class:`EncoderConfig` fields (``k``, ``cheb_filters``, ...).
    """
    from twin.grid.graph import chebyshev_polynomials, scaled_laplacian

    config = EncoderConfig(n_nodes=int(net.n_bus), n_features=node_feature_size(net), **overrides)
    cheb = chebyshev_polynomials(scaled_laplacian(net), config.k)
    return MGASTGCN(config, cheb)
