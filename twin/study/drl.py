"""``python -m twin.study drl SCENARIO``: encoder variants and algorithms over seeds (paper
Sec. IV-B-2, Figs. DRL_comparison, att_train_res, att_eval_res, Table drl_time_cost).

The study is a list of run specs (:func:`study_specs`: DDPG with every encoder variant of
:mod:`twin.controllers.ddpg.encoders`, and PPO, SAC, A2C with one encoder through
:mod:`twin.sb3_policy`, each over the seeds) and one function that runs a spec and returns a
flat dict (:func:`run_one`), so that a sweep engine can take the list as it is. Here they run
serially, in this process: a run whose ``result.json`` exists is skipped, an interrupted DDPG
run resumes from its training state (``state/``, bit for bit); an interrupted SB3 run starts
again (docs/drl_study.md says why). Then :mod:`twin.study.drl_report` writes the curves, the
evaluation plot and the tables. What is measured and how: docs/drl_study.md.
"""

from __future__ import annotations

import argparse
import json
import math

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = ["RunSpec", "StudyOptions", "study_specs", "run_one", "run_study", "add_arguments",
           "run", "EVAL_SEED", "RESULT_FILE", "EVAL_FILE"]

EVAL_SEED = 1000
"""Every run is evaluated on the same episodes: those of :func:`twin.training.eval_seed` (1000)."""
RESULT_FILE = "result.json"
"""A run's flat result; its presence marks the run finished."""
EVAL_FILE = "eval_hourly.csv"
"""A run's evaluation: the reward of each hour, per evaluation episode."""


@dataclass(frozen=True)
class RunSpec:
    """One training run of the study: what a sweep engine would hand a worker."""

    algorithm: str
    """``ddpg``, ``ppo``, ``sac`` or ``a2c``."""
    encoder: str
    """An encoder variant (:data:`twin.controllers.ddpg.encoders.ENCODERS`)."""
    seed: int

    @property
    def name(self) -> str:
        return f"{self.algorithm}-{self.encoder}-s{self.seed}"

    @property
    def group(self) -> str:
        """Runs that differ only in the seed share a group (a row of the tables)."""
        return f"{self.algorithm}-{self.encoder}"


@dataclass(frozen=True)
class StudyOptions:
    """The budget every run of a study shares."""

    episodes: int = 20
    episode_hours: int = 128
    eval_episodes: int = 2
    eval_hours: int = 100
    batch_size: int = 256
    """DDPG's and SAC's batch, and the transitions before their first update (both warm up on
    one batch)."""
    checkpoint_every: int = 5
    threads: int = 1


def study_specs(seeds: int, encoders: tuple[str, ...], algorithms: tuple[str, ...],
                sb3_encoder: str = "sta") -> list[RunSpec]:
    """DDPG with every encoder in ``encoders``, the other algorithms with ``sb3_encoder``,
    each for seeds 0 .. ``seeds`` - 1, in the order they run (seed-major, so that an early
    stop still leaves every group with a seed)."""
    groups = [("ddpg", e) for e in encoders if "ddpg" in algorithms]
    groups += [(a, sb3_encoder) for a in algorithms if a != "ddpg"]
    return [RunSpec(a, e, s) for s in range(seeds) for a, e in groups]


# -- one run -------------------------------------------------------------------------------------
def run_one(spec: RunSpec, scenario, out: Path, opts: StudyOptions, *,
            log: Callable[..., None] = print) -> dict[str, Any]:
    """Train ``spec`` into ``out / spec.name``, evaluate it, and return its flat result (also
    written to ``result.json``); a finished run's result is read back instead."""
    from twin.scenario import Scenario, load_scenario

    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    run_dir = out / "runs" / spec.name
    done = run_dir / RESULT_FILE
    if done.is_file():
        return json.loads(done.read_text())
    import torch

    torch.set_num_threads(max(1, opts.threads))
    t0 = time.perf_counter()
    if spec.algorithm == "ddpg":
        act, rows = _train_ddpg(spec, scenario, run_dir, opts, log)
    else:
        act, rows = _train_sb3(spec, scenario, run_dir, opts)
    train_s = time.perf_counter() - t0
    hourly, summary = _evaluate(act, scenario, opts)
    _write_eval(run_dir / EVAL_FILE, hourly)
    walls = [float(r["wall_s"]) for r in rows]
    result = {"run": spec.name, "group": spec.group, "algorithm": spec.algorithm,
              "encoder": spec.encoder, "seed": spec.seed, "episodes": len(rows),
              "episode_hours": opts.episode_hours, "train_s": round(train_s, 2),
              "s_per_episode": float(np.mean(walls)) if walls else math.nan,
              "last_reward": float(rows[-1]["reward"]) if rows else math.nan,
              **summary}
    _write_json(done, result)
    return result


def _train_ddpg(spec: RunSpec, scenario, run_dir: Path, opts: StudyOptions, log):
    import torch

    from twin.controllers.ddpg.networks import as_windows
    from twin.controllers.ddpg.policyfile import load_checkpoint
    from twin.training import LOG_FILE, POLICY_FILE, STATE_DIR, TrainOptions, train

    topts = TrainOptions(episodes=opts.episodes, seed=spec.seed, episode_hours=opts.episode_hours,
                         checkpoint_every=opts.checkpoint_every, eval_every=0,
                         ddpg={"encoder": spec.encoder, "batch_size": opts.batch_size,
                               "warmup": opts.batch_size})
    resume = (run_dir / STATE_DIR).is_dir()
    if resume:
        log(f"{spec.name}: resuming from its training state")
    train(scenario, out=run_dir, options=topts, resume=resume, progress=False,
          command=f"python -m twin.study drl ({spec.name})", log=lambda *a, **k: None)
    policy = load_checkpoint(run_dir / POLICY_FILE)

    @torch.no_grad()
    def act(obs):
        return policy(*as_windows(obs)).numpy()
    return act, _read_log(run_dir / LOG_FILE)


def _train_sb3(spec: RunSpec, scenario, run_dir: Path, opts: StudyOptions):
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes

    from twin.controllers.ddpg.astgcn import EncoderConfig
    from twin.controllers.ddpg.buffer import feature_mask
    from twin.controllers.ddpg.config import DDPGConfig, default_reward_scale
    from twin.controllers.ddpg.encoders import encoder_config_for
    from twin.controllers.ddpg.networks import Normaliser, chebyshev_of
    from twin.env import TwinEnv
    from twin.sb3 import TwinSB3VecEnv
    from twin.sb3_policy import EpisodeLog, sb3_model
    from twin.training import episode_seed
    from twin.training.evaluation import _n_load
    from twin.training.outputs import _write_log

    # the normalisation DDPG fixes from its first episode's warm-up, on the same episode
    env = TwinEnv(scenario, episode_hours=opts.episode_hours, action_mode="q")
    env.reset(seed=episode_seed(spec.seed, 0))
    net = env.net
    norm = Normaliser.from_history(env.history, feature_mask(net))
    enc = encoder_config_for(spec.encoder, EncoderConfig(n_nodes=net.n_bus,
                                                         n_features=env.n_features,
                                                         grains=env.grains))
    extractor = {"kind": spec.encoder, "encoder": enc.to_dict(), "cheb": chebyshev_of(net, enc.k),
                 "mean": norm.mean.numpy(), "scale": norm.scale.numpy(),
                 "keep": feature_mask(net)}
    venv = EpisodeLog(TwinSB3VecEnv(scenario, num_envs=1, episode_hours=opts.episode_hours,
                                    action_mode="q"),
                      default_reward_scale(net, scenario.reward), _n_load(net))
    venv.seed(episode_seed(spec.seed, 0))
    model = sb3_model(spec.algorithm, venv, extractor, seed=spec.seed,
                      hidden=DDPGConfig().hidden, episode_hours=opts.episode_hours,
                      batch_size=opts.batch_size,
                      buffer_size=opts.episodes * opts.episode_hours)
    model.learn(total_timesteps=10 * opts.episodes * opts.episode_hours,
                callback=StopTrainingOnMaxEpisodes(opts.episodes, verbose=0))
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_log(run_dir / "train_log.csv", venv.rows)
    venv.close()

    def act(obs):
        return model.predict(obs, deterministic=True)[0]
    return act, venv.rows


def _evaluate(act, scenario, opts: StudyOptions) -> tuple[np.ndarray, dict[str, float]]:
    """The noise-free policy on the study's fixed evaluation episodes: the hourly rewards
    (T, B) and SCORE, alpha_vol, alpha_RER (Eq. SCORE) and the violated hours in percent."""
    from twin.components.reward import HourlyMetrics
    from twin.env import TwinVectorEnv
    from twin.metrics import evaluation_summary
    from twin.training import eval_seed

    vec = TwinVectorEnv(scenario, opts.eval_episodes, episode_hours=opts.eval_hours,
                        action_mode="q")
    obs, _ = vec.reset(seed=eval_seed(EVAL_SEED))
    keys = ("reward", "j_vol", "j_rer", "n_violated")
    rec: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    live = np.ones(vec.num_envs, dtype=bool)
    for _ in range(opts.eval_hours):
        obs, r, term, trunc, info = vec.step(np.asarray(act(obs), dtype=np.float32))
        for k in keys:
            rec[k].append(np.where(live, r if k == "reward" else info[k], np.nan))
        live &= ~(term | trunc)
        if not live.any():
            break
    arr = {k: np.asarray(v, dtype=float) for k, v in rec.items()}
    m = HourlyMetrics("metrics", vec.net)
    played = np.isfinite(arr["reward"])
    s = evaluation_summary(np.where(played, arr["reward"], 0.0), arr["j_vol"],
                           np.where(played, arr["j_rer"], 0.0), m.n_load, m.n_renewable)
    vec.close()
    return arr["reward"], {
        "score": float(s["score"]), "alpha_vol": float(s["alpha_vol_percent"]),
        "alpha_rer": float(s["alpha_rer_percent"]),
        "violated_hours": float(100.0 * np.mean(np.nan_to_num(arr["n_violated"]) > 0)),
        "eval_hours": int(played.sum())}


# -- files ---------------------------------------------------------------------------------------
def _write_json(path: Path, data: Any) -> None:
    from twin.training.outputs import _replace_text

    _replace_text(path, json.dumps(data, indent=1, sort_keys=True) + "\n")


def _write_eval(path: Path, hourly: np.ndarray) -> None:
    from twin.training.outputs import _replace_text

    lines = ["hour," + ",".join(f"episode{j}" for j in range(hourly.shape[1]))]
    lines += [f"{t + 1}," + ",".join(f"{v:.6g}" for v in row) for t, row in enumerate(hourly)]
    _replace_text(path, "\n".join(lines) + "\n")


def _read_log(path: Path) -> list[dict[str, Any]]:
    import csv

    with open(path, newline="") as fh:
        return [{k: float(v) if v not in ("", "nan") else math.nan for k, v in r.items()}
                for r in csv.DictReader(fh)]


# -- the study -----------------------------------------------------------------------------------
def run_study(scenario, out: Path, specs: list[RunSpec], opts: StudyOptions, *,
              log: Callable[..., None] = print) -> list[dict[str, Any]]:
    """Every spec through :func:`run_one`, serially; a run that fails is recorded, not fatal."""
    out.mkdir(parents=True, exist_ok=True)
    record = out / "study.json"
    runs = {s.name: asdict(s) | {"name": s.name} for s in specs}
    if record.is_file():                 # another invocation's runs (e.g. other algorithms) stay
        runs = {r["name"]: r for r in json.loads(record.read_text()).get("runs", [])} | runs
    _write_json(record, {"options": asdict(opts), "runs": list(runs.values())})
    results = []
    for i, spec in enumerate(specs):
        t0 = time.perf_counter()
        try:
            r = run_one(spec, scenario, out, opts, log=log)
        except (ValueError, RuntimeError, ArithmeticError) as exc:
            log(f"[{i + 1}/{len(specs)}] {spec.name} failed: {type(exc).__name__}: {exc}")
            r = {"run": spec.name, "group": spec.group, "algorithm": spec.algorithm,
                 "encoder": spec.encoder, "seed": spec.seed, "error": f"{type(exc).__name__}: {exc}"}
        else:
            log(f"[{i + 1}/{len(specs)}] {spec.name}: SCORE {r['score']:.1f}, "
                f"{r['s_per_episode']:.1f} s/episode ({time.perf_counter() - t0:.0f} s)")
        results.append(r)
    return results


def _names(text: str, known: tuple[str, ...], what: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise ValueError(f"--{what}: {', '.join(bad) or 'none given'} not among "
                         f"{', '.join(known)}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from twin.controllers.ddpg.encoders import ENCODERS

    parser.add_argument("scenario", metavar="SCENARIO", help="a shipped scenario or a YAML file")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per run (default 3)")
    parser.add_argument("--episodes", type=int, default=StudyOptions.episodes,
                        help=f"training episodes per run (default {StudyOptions.episodes})")
    parser.add_argument("--episode-hours", type=int, default=StudyOptions.episode_hours,
                        help=f"hours per training episode (default {StudyOptions.episode_hours})")
    parser.add_argument("--encoders", default=",".join(ENCODERS),
                        help="DDPG's encoder variants (default all: " + ",".join(ENCODERS) + ")")
    parser.add_argument("--algorithms", default="ddpg,ppo,sac,a2c",
                        help="algorithms (default ddpg,ppo,sac,a2c)")
    parser.add_argument("--sb3-encoder", default="sta",
                        help="the encoder PPO, SAC and A2C read (default sta)")
    parser.add_argument("--eval-episodes", type=int, default=StudyOptions.eval_episodes,
                        help=f"evaluation episodes (default {StudyOptions.eval_episodes})")
    parser.add_argument("--eval-hours", type=int, default=StudyOptions.eval_hours,
                        help=f"hours of each evaluation episode (default {StudyOptions.eval_hours})")
    parser.add_argument("--batch-size", type=int, default=StudyOptions.batch_size,
                        help=f"DDPG's and SAC's batch (default {StudyOptions.batch_size})")
    parser.add_argument("--checkpoint-every", type=int, default=StudyOptions.checkpoint_every,
                        help="episodes between DDPG's training checkpoints "
                             f"(default {StudyOptions.checkpoint_every})")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--only-seeds", default="", metavar="LIST",
                        help="run only these of the seeds (e.g. 2 or 0,1), so that several "
                             "processes can share a study's runs; the report covers them all")
    parser.add_argument("--report-only", action="store_true",
                        help="train nothing: tables and plots of the runs already finished")
    parser.add_argument("--out", help="output folder (default results/<scenario>/study-drl)")


def run(args: argparse.Namespace) -> int:
    from twin.controllers.ddpg.encoders import ENCODERS
    from twin.scenario import ScenarioError, load_scenario
    from twin.study.drl_report import write_report

    try:
        scenario = load_scenario(args.scenario)
        encoders = _names(args.encoders, ENCODERS, "encoders")
        algorithms = _names(args.algorithms, ("ddpg", "ppo", "sac", "a2c"), "algorithms")
        _names(args.sb3_encoder, ENCODERS, "sb3-encoder")
        opts = StudyOptions(episodes=args.episodes, episode_hours=args.episode_hours,
                            eval_episodes=args.eval_episodes, eval_hours=args.eval_hours,
                            batch_size=args.batch_size, checkpoint_every=args.checkpoint_every,
                            threads=args.threads)
        for name, value in asdict(opts).items():
            if value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
        if args.seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
    except (ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    name = scenario.name or Path(scenario.source).stem
    out = Path(args.out) if args.out else Path("results") / name / "study-drl"
    specs = study_specs(args.seeds, encoders, algorithms, args.sb3_encoder)
    try:
        only = {int(x) for x in args.only_seeds.split(",") if x.strip()}
    except ValueError:
        print(f"error: --only-seeds {args.only_seeds!r}: seeds are integers", file=sys.stderr)
        return 2
    mine = [s for s in specs if not only or s.seed in only]
    if args.report_only:
        results = [json.loads(p.read_text()) for s in specs
                   if (p := out / "runs" / s.name / RESULT_FILE).is_file()]
    else:
        results = run_study(scenario, out, mine, opts)
        results += [json.loads(p.read_text()) for s in specs if s not in mine
                    and (p := out / "runs" / s.name / RESULT_FILE).is_file()]
    write_report(out, results, title=name, eval_hours=opts.eval_hours)
    return 1 if any("error" in r for r in results) else 0


if __name__ == "__main__":                      # pragma: no cover
    print("run it as python -m twin.study drl", file=sys.stderr)
    sys.exit(2)

