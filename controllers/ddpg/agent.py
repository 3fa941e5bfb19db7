"""The DDPG agent over the twin's environment (paper Sec. III-B, Algorithm algo:ddpg).

:class:`DDPGAgent` acts, records transitions into the replay buffer and
updates its networks (:mod:`twin.controllers.ddpg.networks`) on the state of
Eq. state: the critic minimises Eq. critic_net_update, (Q_phi(s_t, a_t) -
q_t)^2 with q_t = r_t + gamma Q_phi'(s_{t+1}, pi_theta'(s_{t+1})) (no
bootstrap after a power flow that did not converge: the episode terminated
there); the actor ascends Q_phi(s, pi_theta(s)) (Eq. policy_gradient, the
deterministic policy gradient the critic of Eq. critic_net provides); every
target network moves by the soft update of Algorithm algo:ddpg. Exploration:
a_t = clip(pi(s_t) + N(0, sigma), -1, 1). The reward is Eq. reward_func from
the twin, times ``reward_scale``.

What twin adds to the algorithm as written, each a :class:`DDPGConfig` field:
TD3's twin critics, target smoothing and delayed actor; an anchor on the
actor's pre-tanh output; a start at ``nominal``'s mean action or at a given
policy (``start_from``, e.g. a cloned one); the encoder learning through the
critic's loss only; historical embeddings for most rows of a batch
(``encoder_batch``). Why each, and what it costs: docs/ddpg.md. Training runs
in stages (``python -m twin.train``): behaviour cloning of a teacher
(:mod:`twin.clone`), then DDPG from the cloned policy.

``DDPGController`` lives in :mod:`twin.controllers.ddpg.controller`; it is imported here
because ``twin.controllers.ddpg.agent:DDPGController`` is what the ``ddpg`` alias resolves
to (:data:`twin.control.BUILTIN`) and a ``module:Class`` name scenarios may already give.
"""

from __future__ import annotations

import copy
import json
import math
from typing import Any, Mapping, cast

import numpy as np
import torch
from torch import nn

from twin.controllers.ddpg.astgcn import EncoderConfig
from twin.controllers.ddpg.buffer import Batch, ReplayBuffer, feature_mask
from twin.controllers.ddpg.config import DDPGConfig
from twin.controllers.ddpg.encoders import Encoder, build_encoder, encoder_config_for
from twin.controllers.ddpg.controller import DDPGController
from twin.controllers.ddpg.hourstate import HourNormaliser
from twin.controllers.ddpg.networks import (Actor, Critic, Normaliser, Policy, as_windows,
                                       chebyshev_of, soft_update)
from twin.features import node_feature_size

__all__ = ["DDPGAgent", "DDPGController"]


class DDPGAgent:
    """DDPG over the twin's environment (the module docstring; the notes: docs/ddpg.md).

    Parameters
    ----------
    net : twin.grid.Network
        The network (N, n_gen, the feature padding, the graph of the encoder).
    encoder_config : EncoderConfig
        The MG-ASTGCN's architecture; N and F' must be the network's.
    normaliser : Normaliser
        Input scaling (:meth:`Normaliser.from_history` of the first warm-up).
    config : DDPGConfig
    seed : int
        Training seed: initialisation, exploration noise and sampling derive from it.
    grains, n_d : the windows' lengths and hours per day, as the environment's.
    """

    def __init__(self, net, encoder_config: EncoderConfig, normaliser: Normaliser, *,
                 config: DDPGConfig = DDPGConfig(), seed: int = 0,
                 grains: tuple[int, int, int] = (32, 16, 4), n_d: int = 24,
                 hour: HourNormaliser | None = None) -> None:
        f = node_feature_size(net)
        if (encoder_config.n_nodes, encoder_config.n_features) != (net.n_bus, f):
            raise ValueError(f"encoder config is for {encoder_config.n_nodes} buses x "
                             f"{encoder_config.n_features} features; network {net.name} has "
                             f"{net.n_bus} x {f}")
        if tuple(encoder_config.grains) != tuple(grains):
            raise ValueError(f"encoder grains {encoder_config.grains} differ from the "
                             f"environment's {tuple(grains)}")
        # the variant's own configuration: ``conv`` is the MG-ASTGCN without attention
        encoder_config = encoder_config_for(config.encoder, encoder_config)
        self.net, self.config, self.encoder_config = net, config, encoder_config
        self.seed = int(seed)
        # three lengths, as annotated (int() of each: numpy integers from a file come in)
        self.grains = cast("tuple[int, int, int]", tuple(int(g) for g in grains))
        self.n_d = int(n_d)
        self.keep = feature_mask(net)
        self.action_dim = 2 * net.n_gen
        ss = np.random.SeedSequence(self.seed)
        init_ss, noise_ss, buffer_ss = ss.spawn(3)
        self.noise_rng = np.random.default_rng(noise_ss)
        n_x, n_y = int(self.keep.sum()) + (hour.size if hour is not None else 0), encoder_config.out_dim
        with torch.random.fork_rng(devices=[]):
            # the global generator is forked: initialising an agent draws nothing from it
            torch.manual_seed(int(init_ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)))
            encoder = build_encoder(config.encoder, encoder_config,
                                    chebyshev_of(net, encoder_config.k))
            actor = Actor(n_x + n_y, config.hidden, self.action_dim)
            g = self.action_dim // 2
            scale = torch.cat([torch.ones(g), torch.full((g,), float(config.critic_scale_v))])
            self.critic = Critic(n_x + n_y, config.hidden, self.action_dim, scale)
            self.critic2 = (Critic(n_x + n_y, config.hidden, self.action_dim, scale)
                            if config.twin_critic else None)
        self.policy = Policy(encoder, actor, normaliser, self.keep, hour)
        self.encoder_target = copy.deepcopy(encoder)
        self.actor_target = copy.deepcopy(actor)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic2_target = copy.deepcopy(self.critic2)
        for m in (self.encoder_target, self.actor_target, self.critic_target, self.critic2_target):
            if m is not None:
                m.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(actor.parameters(), lr=config.lr_actor)
        critic_params = list(self.critic.parameters())
        if self.critic2 is not None:
            critic_params += list(self.critic2.parameters())
        self.critic_opt = torch.optim.Adam(critic_params, lr=config.lr_critic)
        self.encoder_opt = torch.optim.Adam(encoder.parameters(), lr=config.lr_encoder)
        cache = n_y if config.encoder_batch is not None else 0
        self.buffer = ReplayBuffer(config.buffer_capacity, self.keep, self.action_dim,
                                   grains=self.grains, n_d=self.n_d, embed_dim=cache,
                                   seed=buffer_ss, hour_dim=hour.size if hour is not None else 0)
        self.anchor_actor: Actor | None = None
        """The actor the agent started from (``anchor = "policy"``), frozen."""
        self.n_updates = 0
        self.n_steps = 0

    # -- shortcuts ------------------------------------------------------------------------------
    @property
    def encoder(self) -> Encoder:
        return self.policy.encoder

    @property
    def actor(self) -> Actor:
        return self.policy.actor

    @property
    def normaliser(self) -> Normaliser:
        return self.policy.normaliser

    @property
    def noise_scale(self) -> np.ndarray:
        """Exploration noise std per action entry: p entries, then v entries."""
        g = self.action_dim // 2
        cfg = self.config
        v = cfg.noise_std if cfg.noise_std_v is None else cfg.noise_std_v
        return np.concatenate([np.full(g, cfg.noise_std), np.full(g, v)])

    @property
    def anchor_weight(self) -> torch.Tensor:
        """``actor_l2`` per action entry: p entries, then v entries."""
        g = self.action_dim // 2
        cfg = self.config
        v = cfg.actor_l2 if cfg.actor_l2_v is None else cfg.actor_l2_v
        return torch.cat([torch.full((g,), float(cfg.actor_l2)), torch.full((g,), float(v))])

    @property
    def cached(self) -> bool:
        """Historical embeddings on (``encoder_batch`` set)."""
        return self.config.encoder_batch is not None

    # -- acting ---------------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: Mapping[str, Any], *, explore: bool = False, record: bool = False) -> np.ndarray:
        """The action of an observation (one, or a batch): pi(s_t), plus N(0, sigma) clipped to
        [-1, 1] with ``explore``. ``record``: s_t is the buffer's current hour (training), whose
        y_t goes into the embedding cache."""
        recent, daily, weekly = as_windows(obs)
        x, y = self.policy.state_features(recent, daily, weekly, hour=self._hour_tensor(obs))
        a = self.actor(x, y).numpy().astype(np.float64)
        if record and self.cached:
            self.buffer.store_current(y[0].numpy(), None)
        if explore:
            a = np.clip(a + self.noise_rng.normal(0.0, 1.0, a.shape) * self.noise_scale, -1.0, 1.0)
        a = a.astype(np.float32)
        return a[0] if np.asarray(obs["recent"]).ndim == 3 else a

    def _hour_tensor(self, obs: Mapping[str, Any]) -> torch.Tensor | None:
        if self.policy.hour is None:
            return None
        z = torch.as_tensor(np.asarray(obs["hour"], dtype=np.float32))
        return z.unsqueeze(0) if z.ndim == 2 else z

    def begin_episode(self, history: np.ndarray, max_steps: int,
                      hour: np.ndarray | None = None) -> int:
        """A new episode in the buffer from the environment's stream after ``reset``; ``hour``
        is the first observation's Z_t (a policy that reads the hour)."""
        z = None if self.policy.hour is None or hour is None else self.policy.hour.pack(hour)
        return self.buffer.begin_episode(history, max_steps, z)

    @torch.no_grad()
    def record(self, action: np.ndarray, reward: float, terminated: bool,
               next_obs: Mapping[str, Any]) -> None:
        """Store the transition of the step just taken; X_{t+1} is ``next_obs``'s last recent slice."""
        next_x = np.asarray(next_obs["recent"])[..., -1]
        z = None if self.policy.hour is None else self.policy.hour.pack(next_obs["hour"])
        self.buffer.add(action, reward, terminated, next_x, z)
        self.n_steps += 1
        if self.cached:
            # y'_{t+1} is needed as soon as the transition can be drawn (the next update)
            wins = [self.normaliser.windows(w) for w in as_windows(next_obs)]
            self.buffer.store_current(None, self.encoder_target(*wins)[0].numpy())

    @property
    def ready(self) -> bool:
        """Enough transitions for the updates to start (a warm-up of at least one batch)."""
        return len(self.buffer) >= self.config.warmup_transitions

    # -- learning -------------------------------------------------------------------------------
    def _encode(self, encoder: Encoder, slot: np.ndarray, hours: np.ndarray) -> torch.Tensor:
        """y of the windows ending at ``hours``, assembled from the buffer and normalised."""
        fk = self.policy.flat_keep
        n, f = self.keep.shape
        wins = []
        for w in self.buffer.packed_windows(slot, hours):           # (B, T, K)
            z = self.normaliser.packed(torch.from_numpy(w), fk)
            full = z.new_zeros(z.shape[0], z.shape[1], n * f)
            full[:, :, fk] = z
            wins.append(full.view(z.shape[0], z.shape[1], n, f).permute(0, 2, 3, 1))
        return encoder(*wins)

    def update(self, batch: Batch | None = None) -> dict[str, float]:
        """One critic, actor and target update on a batch (drawn when not given).

        Returns the critic loss (Eq. critic_net_update) and the actor loss -Q(s, pi(s)).
        """
        cfg = self.config
        b = self.buffer.sample(cfg.batch_size) if batch is None else batch
        n = len(b)
        train_enc = self.n_updates % cfg.encoder_every == 0
        fresh = n if cfg.encoder_batch is None else (min(int(cfg.encoder_batch), n) if train_enc else 0)
        fk = self.policy.flat_keep
        x = self.normaliser.packed(torch.from_numpy(self.buffer.node_states(b.slot, b.t)), fk)
        xn = self.normaliser.packed(torch.from_numpy(self.buffer.node_states(b.slot, b.next)), fk)
        if self.policy.hour is not None:                   # the state's current-hour part
            hz = self.policy.hour.packed
            x = torch.cat([x, hz(torch.from_numpy(self.buffer.hour_states(b.slot, b.t)))], -1)
            xn = torch.cat([xn, hz(torch.from_numpy(self.buffer.hour_states(b.slot, b.next)))], -1)
        a = torch.from_numpy(b.action)
        r = torch.from_numpy(b.reward) * cfg.reward_scale
        done = torch.from_numpy(b.done)
        sl, ts, tn = b.slot, b.t, b.next

        # y_t: fresh rows through the encoder (with gradient on encoder steps), the rest cached
        parts, parts_next = [], []
        if fresh:
            with torch.set_grad_enabled(train_enc):
                y_fresh = self._encode(self.encoder, sl[:fresh], ts[:fresh])
            with torch.no_grad():
                yn_fresh = self._encode(self.encoder_target, sl[:fresh], tn[:fresh])
            parts.append(y_fresh)
            parts_next.append(yn_fresh)
        if fresh < n:
            parts.append(torch.from_numpy(self.buffer.embeddings(sl[fresh:], ts[fresh:], target=False)))
            parts_next.append(torch.from_numpy(self.buffer.embeddings(sl[fresh:], tn[fresh:], target=True)))
        y, yn = torch.cat(parts), torch.cat(parts_next)
        if fresh < n and bool(torch.isnan(y[fresh:]).any() or torch.isnan(yn[fresh:]).any()):
            raise RuntimeError("a transition without cached embeddings: fill the buffer through "
                               "act(record=True) and record()")

        with torch.no_grad():                                            # q_t of Eq. critic_net_update
            a_next = self.actor_target(xn, yn)
            if cfg.target_noise > 0 and cfg.target_noise_v is None:
                eps = torch.from_numpy(self.noise_rng.normal(0.0, cfg.target_noise, tuple(a_next.shape))
                                       .astype(np.float32))
                eps = eps.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
                a_next = (a_next + eps).clamp(-1.0, 1.0)
            elif cfg.target_noise > 0 or cfg.target_noise_v:
                # p and v entries each with their own std, each clipped at the same multiple of it
                ratio = cfg.target_noise_clip / cfg.target_noise if cfg.target_noise > 0 else 2.5
                std = torch.from_numpy(np.repeat([cfg.target_noise, cfg.target_noise_v],
                                                 self.action_dim // 2).astype(np.float32))
                z = torch.from_numpy(self.noise_rng.normal(0.0, 1.0, tuple(a_next.shape))
                                     .astype(np.float32))
                eps = torch.maximum(torch.minimum(z * std, ratio * std), -ratio * std)
                a_next = (a_next + eps).clamp(-1.0, 1.0)
            q_next = self.critic_target(xn, yn, a_next)
            if self.critic2_target is not None:
                q_next = torch.minimum(q_next, self.critic2_target(xn, yn, a_next))
            q_t = r + cfg.gamma * torch.where(done, torch.zeros_like(q_next), q_next)
        critic_loss = torch.mean((self.critic(x, y, a) - q_t) ** 2)
        if self.critic2 is not None:
            critic_loss = critic_loss + torch.mean((self.critic2(x, y, a) - q_t) ** 2)
        self.critic_opt.zero_grad(set_to_none=True)
        self.encoder_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        if train_enc and fresh:
            self.encoder_opt.step()

        y_d = y.detach()                                                 # the actor reads y detached
        actor_loss = torch.tensor(math.nan)
        if self.n_updates % cfg.policy_delay == 0:
            u = self.actor.preactivation(x, y_d)
            actor_loss = -self.critic(x, y_d, torch.tanh(u)).mean()
            if cfg.actor_l2 or cfg.actor_l2_v:
                if cfg.anchor == "policy" and self.anchor_actor is not None:
                    with torch.no_grad():
                        centre = self.anchor_actor.preactivation(x, y_d)
                else:
                    centre = self.actor.prior
                actor_loss = actor_loss + torch.mean(self.anchor_weight * (u - centre) ** 2)
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()

            soft_update(self.critic_target, self.critic, cfg.rho)
            if self.critic2 is not None and self.critic2_target is not None:
                soft_update(self.critic2_target, self.critic2, cfg.rho)
            soft_update(self.actor_target, self.actor, cfg.rho)
            soft_update(self.encoder_target, self.encoder, cfg.rho)
        if self.cached and fresh:
            self.buffer.store_embeddings(sl[:fresh], ts[:fresh], y_d[:fresh].numpy(), target=False)
            self.buffer.store_embeddings(sl[:fresh], tn[:fresh], yn[:fresh].numpy(), target=True)
        self.n_updates += 1
        return {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item()}

    # -- state ----------------------------------------------------------------------------------
    def _modules(self) -> dict[str, nn.Module]:
        mods: dict[str, nn.Module] = {"encoder": self.encoder, "actor": self.actor, "critic": self.critic,
                "normaliser": self.normaliser, "encoder_target": self.encoder_target,
                "actor_target": self.actor_target, "critic_target": self.critic_target}
        if self.critic2 is not None and self.critic2_target is not None:
            mods.update(critic2=self.critic2, critic2_target=self.critic2_target)
        if self.policy.hour is not None:
            mods["hour"] = self.policy.hour
        if self.anchor_actor is not None:
            mods["anchor_actor"] = self.anchor_actor
        return mods

    def set_action_prior(self, action: np.ndarray, limit: float = 0.999) -> None:
        """Start the actor at ``action`` (2 n_gen entries in [-1, 1]): its last layer's bias
        becomes atanh(clip(action, -limit, limit)), in the target actor too, and ``actor_l2``
        pulls towards it instead of towards the middle of the bounds."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -limit, limit)
        if a.size != self.action_dim:
            raise ValueError(f"action prior has {a.size} entries; expected {self.action_dim}")
        u0 = torch.as_tensor(np.arctanh(a), dtype=torch.float32)
        with torch.no_grad():
            for actor in (self.actor, self.actor_target):
                cast(nn.Linear, actor.net[-1]).bias.copy_(u0)       # _mlp ends in a Linear
                actor.prior.copy_(u0)

    def start_from(self, policy: "Policy") -> None:
        """Start from a trained policy (e.g. the cloning stage's): its encoder, actor and
        normalisation, in the target networks too; with ``anchor = "policy"`` the actor is
        pulled towards that actor's output. The architectures must match."""
        with torch.no_grad():
            self.policy.load_state_dict(policy.state_dict(), strict=True)
            self.encoder_target.load_state_dict(self.encoder.state_dict())
            self.actor_target.load_state_dict(self.actor.state_dict())
        self.anchor_actor = copy.deepcopy(self.actor).requires_grad_(False)

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "critic": self.critic_opt, "encoder": self.encoder_opt}

    def state_dict(self) -> dict:
        """Everything a resumed run needs, as numpy arrays and plain data (no pickle)."""
        return {
            "config": self.config.to_dict(), "encoder_config": self.encoder_config.to_dict(),
            "network": self.net.name, "seed": self.seed,
            "modules": {k: {n: t.detach().numpy().copy() for n, t in m.state_dict().items()}
                        for k, m in self._modules().items()},
            "optimizers": {k: _optimizer_state(o) for k, o in self._optimizers().items()},
            "noise_rng": self.noise_rng.bit_generator.state,
            "n_updates": self.n_updates, "n_steps": self.n_steps,
            "buffer": self.buffer.state_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Inverse of :meth:`state_dict`; the agent must be built with the same configuration."""
        for key, mine in (("config", self.config.to_dict()),
                          ("encoder_config", self.encoder_config.to_dict()),
                          ("network", self.net.name), ("seed", self.seed)):
            theirs = state[key]
            if key == "config":                 # fields added since ran with their defaults
                theirs = {**DDPGConfig.added_since_v1(), **theirs}
            if _plain(theirs) != _plain(mine):
                raise ValueError(f"the saved training state has {key} {state[key]!r}, this "
                                 f"agent {mine!r}")
        if "anchor_actor" in state["modules"] and self.anchor_actor is None:
            self.anchor_actor = copy.deepcopy(self.actor).requires_grad_(False)
        for k, m in self._modules().items():
            m.load_state_dict({n: torch.from_numpy(np.array(v)) for n, v in state["modules"][k].items()})
        for k, o in self._optimizers().items():
            _load_optimizer_state(o, state["optimizers"][k])
        self.noise_rng.bit_generator.state = state["noise_rng"]
        self.n_updates, self.n_steps = int(state["n_updates"]), int(state["n_steps"])
        self.buffer.load_state_dict(state["buffer"])


def _plain(x):
    """JSON round trip: tuples and lists compare equal."""
    return json.loads(json.dumps(x))


def _optimizer_state(opt: torch.optim.Optimizer) -> dict:
    sd = opt.state_dict()
    return {"state": {str(i): {k: (v.detach().numpy().copy() if torch.is_tensor(v) else v)
                               for k, v in s.items()} for i, s in sd["state"].items()},
            "param_groups": _plain(sd["param_groups"])}


def _load_optimizer_state(opt: torch.optim.Optimizer, saved: Mapping[str, Any]) -> None:
    sd = opt.state_dict()
    groups = saved["param_groups"]
    if [len(g["params"]) for g in groups] != [len(g["params"]) for g in sd["param_groups"]]:
        raise ValueError("the saved optimiser state belongs to other parameters")
    state = {int(i): {k: (torch.from_numpy(np.array(v)) if isinstance(v, np.ndarray) else v)
                      for k, v in s.items()} for i, s in saved["state"].items()}
    for g, mine in zip(groups, sd["param_groups"]):
        for k, v in mine.items():
            if isinstance(v, tuple) and isinstance(g.get(k), list):
                g[k] = tuple(g[k])                         # betas
    opt.load_state_dict({"state": state, "param_groups": groups})
