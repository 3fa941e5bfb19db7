"""``python -m twin.train SCENARIO``: train the DDPG controller (paper Algorithm algo:ddpg) on a scenario.

Trains on ``TwinEnv(scenario)`` (episodes of ``--episode-hours`` hours, 128 by default, from
random start hours with the weekly history in front; :func:`twin.training.train`) and writes
into ``--out`` (default ``results/<scenario name>/train``) ``policy.safetensors`` (the policy
that ships), ``best_policy.safetensors`` (the policy of the best evaluation so far),
``state/`` (for ``--resume``), ``train_log.csv`` (one row per episode) and
``train_reward.png`` (paper Fig. att_train_res); docs/training.md says what each holds.
``--clone TEACHER`` runs the behaviour-cloning stage first (:mod:`twin.clone`).
``--encoder VARIANT`` picks the encoder (``sta``, the MG-ASTGCN, by default; ``conv``, ``cs``,
``js``, ``mlp``: :mod:`twin.controllers.ddpg.encoders`), the same key as ``--ddpg encoder=...``.

``--vol-shaping W`` and ``--hinge W`` change only the reward the agent learns from
(:mod:`twin.training.rewards`); every logged reward stays Eq. reward_func. ``--resume``
continues from ``state/`` and gives, on the same machine and thread count, the weights an
uninterrupted run would; ``--episodes`` is the total to reach. Exit status: 0 done,
2 invalid scenario, options or checkpoint.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from twin.cli import (command_parser, controllers_help, exit_codes_help, help_epilog,
                      scenarios_help)
from twin.clone import CloneOptions, clone_policy
from twin.components.base import ComponentError
from twin.errors import TwinError
from twin.scenario import ScenarioError, load_scenario
from twin.training import (BEST_FILE, HINGE_LOADING, HINGE_VM_PU, LOG_COLUMNS, LOG_FILE,
                           PLOT_FILE, POLICY_FILE, RUN_DEFAULTS, STATE_DIR, TrainOptions,
                           default_out, episode_seed, eval_seed, evaluate_policy, hinge_reward,
                           learning_reward, moving_average, nominal_reference, reward_plot, train)

__all__ = ["main", "TrainOptions", "train", "evaluate_policy", "nominal_reference",
           "learning_reward", "hinge_reward", "episode_seed", "eval_seed", "default_out",
           "moving_average", "reward_plot", "RUN_DEFAULTS", "HINGE_LOADING", "HINGE_VM_PU",
           "LOG_COLUMNS", "POLICY_FILE", "BEST_FILE", "STATE_DIR", "LOG_FILE", "PLOT_FILE"]
"""The training API stays importable from here (its home is :mod:`twin.training`)."""


def _key_values(text: str) -> dict[str, Any]:
    """``k=v,k=v`` with JSON values (numbers, true/false, [lists]); bare words stay strings."""
    out: dict[str, Any] = {}
    if not text:
        return out
    depth, start, parts = 0, 0, []
    for i, ch in enumerate(text):                      # split on commas outside brackets
        depth += ch in "[("
        depth -= ch in "])"
        if ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    for part in filter(None, (p.strip() for p in parts)):
        key, sep, value = part.partition("=")
        if not sep:
            raise ValueError(f"{part!r} is not KEY=VALUE")
        try:
            out[key.strip()] = json.loads(value.replace("(", "[").replace(")", "]"))
        except json.JSONDecodeError:
            out[key.strip()] = value.strip()
    return out


def _encoder_option(text: str) -> tuple[str | None, dict[str, Any]]:
    """``--encoder``: an optional variant first (``mlp``, ``cs,cheb_filters=8``), then
    EncoderConfig fields as ``k=v``; (the variant or None, the fields)."""
    head, sep, rest = text.partition(",")
    if head.strip() and "=" not in head:
        return head.strip(), _key_values(rest if sep else "")
    return None, _key_values(text)


EXIT_CODES = {0: "done",
              1: "a component failed while training (the checkpoints already written stay)",
              2: "invalid scenario, options, policy file or checkpoint (nothing is trained)",
              130: "interrupted (Ctrl-C); --resume continues from the last checkpoint"}


def build_parser() -> argparse.ArgumentParser:
    epilog = help_epilog(
        scenarios_help(), controllers_help("--clone TEACHER"),
        "The output folder (default results/<scenario name>/train) gets policy.safetensors, "
        "best_policy.safetensors, state/ (for --resume), train_log.csv and train_reward.png. "
        "Training needs the learn extra (torch).",
        exit_codes_help(EXIT_CODES))
    parser = command_parser("twin.train", "twin-train", "Train the DDPG controller (the paper's "
                            "Algorithm 1) on a scenario, optionally after a behaviour-cloning "
                            "stage.", epilog)
    parser.add_argument("scenario", metavar="SCENARIO",
                        help="a shipped scenario's name or a scenario YAML file (e.g. year_33)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="total DDPG episodes (default 1000; 0 with --clone)")
    parser.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    parser.add_argument("--out", help="output folder (default results/<scenario>/train)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/state")
    parser.add_argument("--checkpoint-every", type=int, default=10, metavar="K",
                        help="episodes between checkpoints (default 10)")
    parser.add_argument("--updates-per-step", type=int, default=1, metavar="U",
                        help="DDPG updates per environment step (default 1)")
    parser.add_argument("--episode-hours", type=int, default=128, help="hours per episode (128)")
    parser.add_argument("--eval-every", type=int, default=5, metavar="K",
                        help="evaluate the noise-free policy every K episodes, keep the best "
                             "(default 5; 0: never)")
    parser.add_argument("--eval-episodes", type=int, default=4, metavar="N",
                        help="fixed evaluation episodes (default 4)")
    parser.add_argument("--vol-shaping", type=float, default=0.0, metavar="W",
                        help="learn from the reward less W per percent of the hour's alpha_vol "
                             "(default 0: Eq. reward_func alone; see learning_reward)")
    parser.add_argument("--hinge", type=float, default=0.0, metavar="W",
                        help="learn from dense hinges on branch loading and voltage-band excess "
                             "in place of their -10 steps (default 0: the steps; see hinge_reward)")
    parser.add_argument("--batch-size", type=int, default=None, help="DDPG batch (default 256)")
    parser.add_argument("--encoder-batch", type=int, default=None, metavar="M",
                        help="rows of a batch encoded afresh, the rest from the embedding cache "
                             "(default 16; 0: every row, Algorithm 1 as written)")
    parser.add_argument("--encoder-every", type=int, default=None, metavar="E",
                        help="train the encoder every E critic updates (default 1)")
    parser.add_argument("--encoder", default="", metavar="[VARIANT,]K=V,...",
                        help="the encoder variant (sta, the MG-ASTGCN, the default; conv, cs, "
                             "js, mlp: the ablations of docs/drl_study.md) and/or EncoderConfig "
                             "fields, e.g. mlp or cs,cheb_filters=4 or n_blocks=1")
    parser.add_argument("--ddpg", default="", metavar="K=V,...",
                        help="further DDPGConfig fields, e.g. buffer_capacity=50000")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: on a shared 2-core machine a second "
                             "thread mostly waits for a core)")
    stage = parser.add_argument_group(
        "behaviour cloning (the first stage; twin.clone)",
        "--clone TEACHER fits the actor and encoder to TEACHER's hours on the batched twin and "
        "writes OUT/policy.safetensors, clone_log.csv and clone_loss.png")
    stage.add_argument("--clone", metavar="TEACHER", default=None,
                       help="the controller to clone (e.g. qsens); with --episodes > 0 the "
                            "cloned policy goes to OUT/clone/ and DDPG fine-tunes it")
    stage.add_argument("--init", metavar="POLICY", default=None,
                       help="start DDPG from this policy file (e.g. a cloned one), its actor "
                            "anchored to it (anchor=policy)")
    stage.add_argument("--clone-rows", type=int, default=CloneOptions.rows, metavar="R",
                       help=f"weather years collected side by side (default {CloneOptions.rows})")
    stage.add_argument("--clone-hours", type=int, default=CloneOptions.hours, metavar="H",
                       help=f"decision hours per year (default {CloneOptions.hours})")
    stage.add_argument("--clone-epochs", type=int, default=CloneOptions.epochs, metavar="E",
                       help=f"epochs of the fit (default {CloneOptions.epochs})")
    stage.add_argument("--clone-batch", type=int, default=CloneOptions.batch_size, metavar="B",
                       help=f"minibatch (default {CloneOptions.batch_size})")
    stage.add_argument("--clone-lr", type=float, default=CloneOptions.lr,
                       help=f"Adam's step (default {CloneOptions.lr})")
    stage.add_argument("--clone-val-rows", type=int, default=CloneOptions.val_rows, metavar="V",
                       help=f"years held out of the fit (default {CloneOptions.val_rows})")
    stage.add_argument("--no-hour-features", action="store_true",
                       help="the policy does not read Z_t, the hour it acts for (ablation)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.episodes is None:
        args.episodes = 0 if args.clone else 1000
    if args.clone and args.init:
        print("error: --clone and --init both say where training starts; give one",
              file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(max(1, args.threads))
    try:
        ddpg = _key_values(args.ddpg)
        variant, encoder = _encoder_option(args.encoder)
        if variant is not None:
            ddpg["encoder"] = variant
        for key, value in (("batch_size", args.batch_size), ("encoder_batch", args.encoder_batch),
                           ("encoder_every", args.encoder_every)):
            if value is not None:
                ddpg[key] = None if key == "encoder_batch" and value == 0 else value
        opts = TrainOptions(episodes=args.episodes, seed=args.seed,
                            episode_hours=args.episode_hours,
                            updates_per_step=args.updates_per_step,
                            checkpoint_every=args.checkpoint_every,
                            eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                            vol_shaping=args.vol_shaping, init=args.init or "",
                            hinge=args.hinge,
                            encoder=encoder, ddpg=ddpg)
        scenario = load_scenario(args.scenario)
        command = " ".join(["python -m twin.train", *(argv if argv is not None else sys.argv[1:])])
        if args.clone:
            copts = CloneOptions(teacher=args.clone, rows=args.clone_rows,
                                 hours=args.clone_hours, epochs=args.clone_epochs,
                                 batch_size=args.clone_batch, lr=args.clone_lr,
                                 val_rows=args.clone_val_rows,
                                 hour_features=not args.no_hour_features)
            out = Path(args.out) if args.out else default_out(scenario)
            done = clone_policy(scenario, out / "clone" if args.episodes else out, copts,
                                seed=args.seed, encoder=encoder, ddpg=ddpg,
                                command=command, progress=not args.quiet,
                                log=(lambda *a, **k: None) if args.quiet else print)
            if not args.quiet:
                print(f"cloned {copts.teacher} in {done['collect_s'] + done['fit_s']:.0f} s "
                      f"(collect {done['collect_s']:.0f} s, fit {done['fit_s']:.0f} s): "
                      f"mse {done['train_mse']:.5f} on its hours, {done['val_mse']:.5f} held "
                      f"out; policy in {done['policy']}")
            if not args.episodes:
                return 0
            opts.init = done["policy"]
        summary = train(scenario, out=args.out, options=opts, resume=args.resume,
                        progress=not args.quiet, command=command,
                        log=(lambda *a, **k: None) if args.quiet else print)
    except ComponentError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except (ScenarioError, TwinError, ValueError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted; --resume continues from the last checkpoint (every "
              f"{args.checkpoint_every} episodes)", file=sys.stderr)
        return 130
    if not args.quiet:
        print(f"{summary['episodes']} episodes, {summary['n_updates']} updates in "
              f"{summary['wall_s']:.0f} s, "
              f"mean reward of the last {min(100, summary['episodes'])}: "
              f"{summary['mean_reward_last']:.2f}; policy in {summary['policy']}")
        if summary["best_policy"]:
            print(f"best evaluation: reward {summary['best_eval_reward']:.2f}, alpha_vol "
                  f"{summary['best_eval_alpha_vol']:.4f} % (nominal "
                  f"{summary['nominal_eval_reward']:.2f}, "
                  f"{summary['nominal_eval_alpha_vol']:.4f} %): {summary['best_policy']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
