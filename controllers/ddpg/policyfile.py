"""Policy files: a trained :class:`~twin.controllers.ddpg.networks.Policy` as one safetensors file.

A file holds the actor pi_theta of Algorithm algo:ddpg, the MG-ASTGCN encoder
of Eq. output_ASTGCN and the normalisation of the state of Eq. state, with
metadata (the network, the encoder configuration, the action mode of Eq.
action, the hyperparameters, the training record) that :func:`load_checkpoint`
checks against the network it is loaded for: no pickled code, and a file of
another network, encoder or topology is refused naming the mismatch. The
policies that ship are ``twin/data/policies/<network>.safetensors``
(:func:`shipped_policies`, :func:`resolve_policy`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from twin.controllers.ddpg.astgcn import EncoderConfig
from twin.controllers.ddpg.buffer import feature_mask
from twin.controllers.ddpg.encoders import DEFAULT_ENCODER, build_encoder, check_kind
from twin.controllers.ddpg.hourstate import HourNormaliser
from twin.controllers.ddpg.networks import CLIP, Actor, Normaliser, Policy, chebyshev_of
import twin
from twin.errors import TwinError
from twin.results import temp_beside
from twin.features import node_feature_size

if TYPE_CHECKING:
    from twin.controllers.ddpg.agent import DDPGAgent

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "read_checkpoint_meta",
           "encoder_kind",
           "shipped_policies", "resolve_policy", "POLICY_DIR", "FORMAT", "FORMAT_VERSION"]

FORMAT = "twin-ddpg-policy"
FORMAT_VERSION = 1


class CheckpointError(TwinError, ValueError):
    """A policy checkpoint or training state that is missing, unreadable or does not match.

    ``file`` is the path; the message names it and the mismatch.
    """

    def __init__(self, file: str | os.PathLike, message: str) -> None:
        self.file = str(file)
        super().__init__(f"{self.file}: {message}")


def save_checkpoint(path: str | os.PathLike, agent: DDPGAgent, meta: Mapping[str, Any] | None = None) -> Path:
    """Write the policy (actor, encoder, normaliser) as one safetensors file, atomically.

    The header's metadata holds, as JSON under ``"twin"``: the format, the
    network (name, n_bus, n_gen, F'), the encoder configuration
    (:meth:`EncoderConfig.to_dict`) and variant (``encoder_kind``, one of
    :data:`~twin.controllers.ddpg.encoders.ENCODERS`), the actor's layers, the normalisation,
    the DDPG hyperparameters, and ``meta`` (training seed, episodes, command
    line, scenario: whatever the trainer passes).
    """
    from safetensors.torch import save_file

    path = Path(path)
    policy = agent.policy
    tensors = {k: v.detach().contiguous().clone() for k, v in policy.state_dict().items()}
    info = {
        "format": FORMAT, "version": FORMAT_VERSION,
        "network": agent.net.name, "n_bus": int(agent.net.n_bus), "n_gen": int(agent.net.n_gen),
        "n_features": int(agent.keep.shape[1]), "n_state": int(agent.keep.sum()),
        "encoder": agent.encoder_config.to_dict(), "encoder_kind": agent.config.encoder,
        "hidden": list(agent.config.hidden),
        "normalisation": {"kind": "fixed: (|V| - 1) / 0.05; other entries standardised by the "
                                  "first warm-up's mean and std per bus and feature",
                          "clip": policy.normaliser.clip},
        "ddpg": agent.config.to_dict(), "grains": list(agent.grains), "n_d": agent.n_d,
        "action_mode": agent.config.action_mode,
        "hour": None if policy.hour is None else policy.hour.describe(),
        **dict(meta or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = temp_beside(path)           # 666 less the umask, not mkstemp's 600
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata={"twin": json.dumps(info)})
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


POLICY_DIR = Path(twin.__file__).resolve().parent / "data" / "policies"
"""The policies that ship, one ``<network>.safetensors`` per system (its training record beside it)."""


def shipped_policies() -> list[str]:
    """Names of the shipped policies (their networks), e.g. ``["ieee118", "ieee33", "ieee69"]``."""
    return sorted(p.stem for p in POLICY_DIR.glob("*.safetensors"))


def resolve_policy(checkpoint: str | os.PathLike) -> Path:
    """A checkpoint path, or the name of a shipped policy (``ieee33``) as its file."""
    path = Path(checkpoint)
    if path.suffix or path.exists() or os.sep in str(checkpoint) or "/" in str(checkpoint):
        return path
    shipped = POLICY_DIR / f"{checkpoint}.safetensors"
    if not shipped.is_file():
        raise CheckpointError(path, f"neither a file nor a shipped policy (shipped: "
                                    f"{', '.join(shipped_policies()) or 'none'})")
    return shipped


def read_checkpoint_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata of a policy checkpoint; :class:`CheckpointError` if missing or unreadable."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = f.metadata()
    except Exception as exc:                                  # noqa: BLE001 (any unreadable file)
        raise CheckpointError(path, f"not a readable safetensors file, truncated or corrupt "
                                    f"({type(exc).__name__}: {exc})") from None
    try:
        info = json.loads((raw or {})["twin"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(path, "not a twin DDPG policy checkpoint (no 'twin' metadata)") from None
    if info.get("format") != FORMAT or info.get("version") != FORMAT_VERSION:
        raise CheckpointError(path, f"format {info.get('format')!r} version {info.get('version')!r}; "
                                    f"expected {FORMAT!r} version {FORMAT_VERSION}")
    return info


def encoder_kind(info: Mapping[str, Any]) -> str:
    """The encoder variant a policy file's metadata names; files written before the variants
    existed hold the MG-ASTGCN (``"sta"``)."""
    return str(info.get("encoder_kind", info.get("ddpg", {}).get("encoder", DEFAULT_ENCODER)))


def load_checkpoint(path: str | os.PathLike, *, net=None,
                    encoder_config: EncoderConfig | Mapping[str, Any] | None = None) -> Policy:
    """The policy a :func:`save_checkpoint` file holds, checked against ``net`` and ``encoder_config``.

    Raises :class:`CheckpointError` (naming the file and the mismatch) for a
    missing, truncated or corrupt file, one of another network (name, buses,
    units, feature layout or graph) or of another encoder configuration.
    ``net`` defaults to the network the checkpoint names. The returned
    :class:`Policy` is in eval mode; ``policy.meta`` is the metadata.
    """
    from safetensors.torch import load_file

    from twin.grid import load_case

    path = Path(path)
    info = read_checkpoint_meta(path)
    if net is None:
        try:
            net = load_case(info["network"])
        except Exception as exc:                              # noqa: BLE001
            raise CheckpointError(path, f"network {info['network']!r} cannot be loaded: {exc}") from None
    f = node_feature_size(net)
    mine = (net.name, int(net.n_bus), int(net.n_gen), f)
    theirs = (info.get("network"), info.get("n_bus"), info.get("n_gen"), info.get("n_features"))
    if mine != theirs:
        raise CheckpointError(path, f"trained on network {theirs[0]!r} ({theirs[1]} buses, "
                                    f"{theirs[2]} units, F' = {theirs[3]}), not {mine[0]!r} "
                                    f"({mine[1]} buses, {mine[2]} units, F' = {mine[3]})")
    try:
        cfg = EncoderConfig.from_dict(info["encoder"])
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(path, f"bad encoder configuration in the metadata: {exc}") from None
    kind = encoder_kind(info)
    try:
        check_kind(kind)
    except ValueError as exc:
        raise CheckpointError(path, f"bad encoder_kind in the metadata: {exc}") from None
    if encoder_config is not None:
        want = (encoder_config.to_dict() if isinstance(encoder_config, EncoderConfig)
                else EncoderConfig.from_dict(encoder_config).to_dict())
        have = cfg.to_dict()
        diff = [f"{k} {have.get(k)!r} (checkpoint) vs {want.get(k)!r} (requested)"
                for k in sorted(set(have) | set(want)) if have.get(k) != want.get(k)]
        if diff:
            raise CheckpointError(path, "another encoder configuration: " + "; ".join(diff))
    try:
        tensors = load_file(str(path))
    except Exception as exc:                                  # noqa: BLE001
        raise CheckpointError(path, f"cannot read the weights, truncated or corrupt "
                                    f"({type(exc).__name__}: {exc})") from None
    keep = feature_mask(net)
    if int(info.get("n_state", -1)) != int(keep.sum()):
        raise CheckpointError(path, f"state of {info.get('n_state')} node entries, the network "
                                    f"has {int(keep.sum())}")
    cheb = chebyshev_of(net, cfg.k)
    saved_cheb = tensors.get("encoder.cheb")
    if saved_cheb is None or tuple(saved_cheb.shape) != cheb.shape or not np.allclose(
            saved_cheb.numpy(), cheb, rtol=1e-5, atol=1e-6):
        raise CheckpointError(path, f"the encoder's graph (Chebyshev polynomials) is not that "
                                    f"of network {net.name!r}: another topology")
    hidden = [int(h) for h in info.get("hidden", [])]
    n = node_feature_size(net)
    hour_info = info.get("hour")
    try:
        hour = None if not hour_info else HourNormaliser.empty(
            int(hour_info["n_kept"]), n_bus=int(hour_info["n_bus"]),
            n_quantiles=int(hour_info["n_quantiles"]))
        encoder = build_encoder(kind, cfg, cheb)
        actor = Actor(int(keep.sum()) + (hour.size if hour is not None else 0) + cfg.out_dim,
                      hidden, 2 * net.n_gen)
        norm = Normaliser(np.zeros((net.n_bus, n)), np.ones((net.n_bus, n)),
                          float(info.get("normalisation", {}).get("clip", CLIP)))
        policy = Policy(encoder, actor, norm, keep, hour)
        policy.load_state_dict(tensors, strict=True)
    except (RuntimeError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(path, f"weights do not match the configuration in the metadata: "
                                    f"{exc}") from None
    if policy.hour is not None and policy.hour.n_bus != net.n_bus:
        raise CheckpointError(path, f"its current-hour features are for {policy.hour.n_bus} "
                                    f"buses, not {net.n_bus}")
    policy.meta = info
    return policy.eval()
