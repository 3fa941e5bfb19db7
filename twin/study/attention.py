"""``python -m twin.study attention POLICY``: a trained STA policy's attention, as plots (paper
Figs. satt_mat, tatt_mat).

The encoder (:class:`~twin.controllers.ddpg.astgcn.MGASTGCN`) reads the windows of
``--samples`` episode starts of the policy's scenario (each after its warm-up of the weekly
history, under ``nominal``), and its first ST component of the recent grain gives the maps,
averaged over the samples:

- ``spatial_attention.png``: S (rows: the bus that draws, columns: the buses it draws on, each
  row summing to 1) on the sub-graph of ``--bus`` and the buses within K-1 hops of it (the
  support of T_k, which is where S acts), generator buses marked;
- ``temporal_attention.png``: E of the recent segment (column j: how step j of X~ = X E mixes
  the input steps) beside the bus's |V| over the same 32 hours. E of Eq. temporal_att folds
  the buses (U_N), so it is one matrix for every bus of the hour; the bus's series is what
  it weighs.
- ``attention.json``: the bus, the sub-graph, the generator buses and the maps' numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

__all__ = ["add_arguments", "run", "attention_maps", "PLOTS"]

PLOTS = ("spatial_attention.png", "temporal_attention.png")


def attention_maps(policy, obs) -> tuple[np.ndarray, np.ndarray]:
    """(S (N, N), E (T_r, T_r)) of the recent grain's first ST component, averaged over the
    batch of windows ``obs`` (as :class:`twin.env.TwinVectorEnv` observes them)."""
    import torch

    from twin.controllers.ddpg.astgcn import MGASTGCN
    from twin.controllers.ddpg.networks import as_windows

    enc = policy.encoder
    if not isinstance(enc, MGASTGCN) or not enc.config.attention:
        kind = policy.meta.get("encoder_kind", "conv" if isinstance(enc, MGASTGCN) else "?")
        raise ValueError(f"the policy's encoder ({kind}) has no learned attention: give an "
                         "STA policy (encoder sta)")
    wins = [policy.normaliser.windows(w) for w in as_windows(obs)]
    enc.keep_attention = True
    try:
        with torch.no_grad():
            enc(*wins)
        maps = enc.last_attention
    finally:
        enc.keep_attention = False
    assert maps is not None
    s, e = maps["recent"][0]
    return s.mean(dim=0).numpy(), e.mean(dim=0).numpy()


def _default_bus(net, ball: np.ndarray) -> int:
    """The generator bus whose sub-graph holds the most generator buses (ties: most buses)."""
    gen = np.zeros(net.n_bus, bool)
    gen[np.asarray(net.gens.bus)] = True
    score = [(int((ball[i] & gen).sum()), int(ball[i].sum())) for i in range(net.n_bus)]
    return int(max(np.flatnonzero(gen), key=lambda i: score[i]))


def _plots(out: Path, s: np.ndarray, e: np.ndarray, vm: np.ndarray, net, bus: int,
           sub: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from twin.study.drl_report import _save

    gen = set(int(b) for b in np.asarray(net.gens.bus))
    labels = [f"{int(net.bus_id[i])}{'*' if int(i) in gen else ''}" for i in sub]
    fig, ax = plt.subplots(figsize=(5.2, 4.4))
    im = ax.imshow(s[np.ix_(sub, sub)], cmap="viridis")
    ax.set_xticks(range(sub.size), labels, rotation=90, fontsize=7)
    ax.set_yticks(range(sub.size), labels, fontsize=7)
    for tick in [*ax.get_xticklabels(), *ax.get_yticklabels()]:
        if tick.get_text().endswith("*"):
            tick.set_color("tab:red")
    ax.set_xlabel("bus drawn on (* red: generator bus)")
    ax.set_ylabel("bus")
    ax.set_title(f"{title}: spatial attention around bus {int(net.bus_id[bus])}", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    _save(fig, out / PLOTS[0])

    t = e.shape[0]
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(5.2, 5.6), height_ratios=(1, 3), sharex=True)
    steps = np.arange(t) - (t - 1)
    for i, series in zip(sub, vm[sub]):          # the sub-graph's buses; the bus itself bold
        a0.plot(steps, series, lw=2.0 if i == bus else 0.8, alpha=1.0 if i == bus else 0.6,
                label=f"bus {int(net.bus_id[i])}" if i == bus else None)
    a0.legend(fontsize=7, loc="upper left")
    a0.set_ylabel("|V| (p.u.)")
    a0.set_title(f"{title}: temporal attention, recent segment, bus {int(net.bus_id[bus])}",
                 fontsize=9)
    a0.grid(alpha=0.3)
    im = a1.imshow(e, cmap="viridis", extent=(steps[0] - 0.5, steps[-1] + 0.5,
                                              steps[-1] + 0.5, steps[0] - 0.5))
    a1.set_xlabel("attended step j (hours before t)")
    a1.set_ylabel("input step i (hours before t)")
    fig.colorbar(im, ax=a1, fraction=0.046, orientation="horizontal", pad=0.15)
    fig.tight_layout()
    _save(fig, out / PLOTS[1])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("policy", metavar="POLICY",
                        help="a policy file of the sta encoder, or a shipped one's network name "
                             "(e.g. ieee118)")
    parser.add_argument("--scenario", help="the scenario whose hours it reads (default: the "
                                           "one the policy was trained on)")
    parser.add_argument("--bus", type=int, default=None,
                        help="the bus (its id) whose sub-graph and series are shown (default: "
                             "the generator bus with the most generator buses within K-1 hops)")
    parser.add_argument("--samples", type=int, default=4,
                        help="episode starts averaged over (default 4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episode starts")
    parser.add_argument("--out", help="output folder (default results/<scenario>/study-attention)")


def run(args: argparse.Namespace) -> int:
    from twin.controllers.ddpg.policyfile import CheckpointError, load_checkpoint, resolve_policy
    from twin.env import TwinVectorEnv
    from twin.scenario import ScenarioError, load_scenario
    from twin.training.outputs import _replace_text

    try:
        policy = load_checkpoint(resolve_policy(args.policy))
        scenario = load_scenario(args.scenario or policy.meta.get("scenario", ""))
        if args.samples < 1:
            raise ValueError(f"--samples must be >= 1, got {args.samples}")
        vec = TwinVectorEnv(scenario, args.samples, episode_hours=1,
                            action_mode=policy.meta.get("action_mode", "q"))
        net = vec.net
        if net.name != policy.meta.get("network"):
            raise ValueError(f"scenario {scenario.name!r} runs network {net.name!r}; the policy "
                             f"is for {policy.meta.get('network')!r}")
        graph = getattr(policy.encoder, "graph", None)
        if graph is None:
            raise ValueError("the policy's encoder has no graph: give an STA policy")
        ball = np.asarray(graph.ball)
        ids = [int(b) for b in net.bus_id]
        if args.bus is not None and args.bus not in ids:
            raise ValueError(f"--bus {args.bus} is not a bus of {net.name} (ids {ids[0]}..{ids[-1]})")
        bus = ids.index(args.bus) if args.bus is not None else _default_bus(net, ball)
        obs, _ = vec.reset(seed=args.seed)
        s, e = attention_maps(policy, obs)
    except (CheckpointError, ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sub = np.flatnonzero(ball[bus])
    vm = np.asarray(obs["recent"], dtype=float)[:, :, 0, :].mean(axis=0)     # |V| is feature 0
    out = Path(args.out) if args.out else Path("results") / (scenario.name or net.name) / \
        "study-attention"
    out.mkdir(parents=True, exist_ok=True)
    _plots(out, s, e, vm, net, bus, sub, net.name)
    gens = sorted({int(net.bus_id[b]) for b in np.asarray(net.gens.bus)})
    _replace_text(out / "attention.json", json.dumps({
        "policy": str(resolve_policy(args.policy)), "scenario": scenario.name,
        "bus": ids[bus], "subgraph": [ids[i] for i in sub], "generator_buses": gens,
        "samples": args.samples, "seed": args.seed,
        "spatial": np.round(s[np.ix_(sub, sub)], 5).tolist(),
        "temporal": np.round(e, 5).tolist()}, indent=1) + "\n")
    vec.close()
    print(f"attention of {args.policy} around bus {ids[bus]}: {out / PLOTS[0]}, {out / PLOTS[1]}")
    return 0
