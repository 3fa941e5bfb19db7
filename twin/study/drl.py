"""``python -m twin.study drl SCENARIO``: encoder variants and algorithms over seeds (paper
Sec. IV-B-2, Figs. DRL_comparison, att_train_res, att_eval_res, Table drl_time_cost).

The study is a list of run specs (:func:`study_specs`: DDPG with every encoder variant of
:mod:`twin.controllers.ddpg.encoders`, and PPO, SAC, A2C with one encoder through
:mod:`twin.sb3_policy`, each over the seeds, from scratch and from the cloned policy of a
teacher) and one function that runs a spec and returns a flat dict (:func:`run_one`). The
sweep engine (:mod:`twin.study.sweep`) runs each spec as one task (on a local Ray or a
cluster; ``--serial`` in this process) and records it in ``runs.jsonl``. Inside a task, a run
whose ``result.json`` exists is read back, an interrupted DDPG run resumes from its training
state (``state/``, bit for bit); an interrupted SB3 run starts again (docs/drl_study.md says
why). Then :mod:`twin.study.drl_report` writes the curves, the evaluation plot and the tables
from the engine's records. What is measured and how: docs/drl_study.md.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from twin.study import common
from twin.study.sweep import Run, SweepOptions, records, sweep

__all__ = ["RunSpec", "StudyOptions", "study_specs", "run_one", "drl_run", "run_study",
           "teacher_error", "add_arguments", "run", "STARTS", "EVAL_SEED", "RESULT_FILE",
           "EVAL_FILE"]

STARTS = ("scratch", "clone")
"""Where a run's policy starts: as the algorithm initialises it, or fitted to a teacher's hours
(the cloning stage of ``python -m twin.train --clone``)."""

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
    start: str = "scratch"
    """One of :data:`STARTS`."""

    @property
    def group(self) -> str:
        """Runs that differ only in the seed share a group (a row of the tables):
        ``ddpg-sta``, ``ddpg-sta-clone``."""
        return f"{self.algorithm}-{self.encoder}" + ("" if self.start == "scratch"
                                                     else f"-{self.start}")

    @property
    def name(self) -> str:
        return f"{self.group}-s{self.seed}"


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
    clone_teacher: str = "qsens"
    """The cloned starts' teacher (``python -m twin.train --clone``'s default)."""
    clone_rows: int = 16
    """Weather years of the teacher's hours (:class:`twin.clone.CloneOptions`' defaults)."""
    clone_hours: int = 1000
    clone_epochs: int = 10

    def budget(self) -> dict[str, Any]:
        """What a run's result depends on (not checkpoints or threads)."""
        return {k: v for k, v in asdict(self).items() if k not in ("checkpoint_every", "threads")}

    def clone_options(self):
        """The cloning stage's options; 2 of the years held out where there are 8 or more."""
        from twin.clone import CloneOptions

        return CloneOptions(teacher=self.clone_teacher, rows=self.clone_rows,
                            hours=self.clone_hours, epochs=self.clone_epochs,
                            val_rows=min(CloneOptions.val_rows, self.clone_rows // 4))


def study_specs(seeds: int, encoders: tuple[str, ...], algorithms: tuple[str, ...],
                sb3_encoder: str = "sta", starts: tuple[str, ...] = ("scratch",)
                ) -> list[RunSpec]:
    """DDPG with every encoder in ``encoders``, the other algorithms with ``sb3_encoder``,
    each from every start and for seeds 0 .. ``seeds`` - 1, in the order they are submitted
    (seed-major, so that an early stop still leaves every group with a seed)."""
    groups = [("ddpg", e) for e in encoders if "ddpg" in algorithms]
    groups += [(a, sb3_encoder) for a in algorithms if a != "ddpg"]
    return [RunSpec(a, e, s, st) for s in range(seeds) for st in starts for a, e in groups]


# -- one run -------------------------------------------------------------------------------------
def run_one(spec: RunSpec, scenario, out: Path, opts: StudyOptions, *,
            log: Callable[..., None] = print) -> dict[str, Any]:
    """Train ``spec`` into ``out / spec.name``, evaluate it, and return its flat result (also
    written to ``result.json``); a finished run's result is read back instead, if it ran on
    the same scenario and budget (a run folder of another budget is an error, not reused).

    ``s_per_episode`` is the mean wall time of the training episodes, ``cpu_s_per_episode``
    the CPU time of this process (:func:`time.process_time`, every thread of it) spent in
    training divided by the episodes trained; neither counts the cloning stage
    (``clone_cpu_s``, ``clone_s``) or the evaluation.
    """
    from twin.scenario import Scenario, load_scenario

    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    run_dir = out / "runs" / spec.name
    budget = _budget(spec, scenario, opts)
    done = run_dir / RESULT_FILE
    if done.is_file():
        old = json.loads(done.read_text())
        _check_budget(done, old, budget)
        return old
    import torch

    torch.set_num_threads(max(1, opts.threads))
    t0 = time.perf_counter()
    if spec.algorithm == "ddpg":
        act, rows, extra = _train_ddpg(spec, scenario, run_dir, opts, log)
    else:
        act, rows, extra = _train_sb3(spec, scenario, run_dir, opts)
    train_s = time.perf_counter() - t0
    hourly, summary = _evaluate(act, scenario, opts)
    _write_eval(run_dir / EVAL_FILE, hourly)
    walls = [float(r["wall_s"]) for r in rows]
    result = {"run": spec.name, "group": spec.group, "algorithm": spec.algorithm,
              "encoder": spec.encoder, "start": spec.start, "seed": spec.seed,
              "episodes": len(rows), "episode_hours": opts.episode_hours,
              "train_s": round(train_s, 2),
              "s_per_episode": float(np.mean(walls)) if walls else math.nan,
              "last_reward": float(rows[-1]["reward"]) if rows else math.nan,
              **extra, **summary, "budget": budget}
    _write_json(done, result)
    return result


def _budget(spec: RunSpec, scenario, opts: StudyOptions) -> dict[str, Any]:
    budget = {**opts.budget(), "start": spec.start, "scenario": _digest(scenario)}
    if spec.start != "clone":
        budget = {k: v for k, v in budget.items() if not k.startswith("clone_")}
    return budget


def _digest(scenario) -> str:
    """The scenario a run trained on, as a short digest (its file's path left out)."""
    text = json.dumps(scenario.replace(source="").to_dict(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def _check_budget(path: Path, old: dict[str, Any], budget: dict[str, Any]) -> None:
    """A finished run's result is reused only for the budget it was trained with (results
    written before the budget was recorded: their episodes and episode hours)."""
    theirs = old.get("budget") or {k: old.get(k) for k in ("episodes", "episode_hours")}
    diff = [f"{k} ({theirs[k]!r} there, {budget[k]!r} now)" for k in theirs
            if k in budget and theirs[k] != budget[k]]
    if diff:
        raise ValueError(f"{path} was trained differently: {', '.join(diff)}; give the study "
                         "another --out, or remove that run's folder to train it again")


def _cpu_per_episode(cpu_s: float, episodes: int) -> float:
    return cpu_s / episodes if episodes > 0 else math.nan


def _clone_ddpg(spec: RunSpec, scenario, run_dir: Path, opts: StudyOptions) -> Path:
    """The cloning stage of ``python -m twin.train --clone TEACHER --seed S --encoder E`` into
    ``run_dir / "clone"`` (once: an interrupted run finds it there); its policy's path."""
    from twin.clone import clone_policy
    from twin.training import POLICY_FILE

    stage = run_dir / "clone"
    policy = stage / POLICY_FILE
    if not (stage / CLONE_STAGE_FILE).is_file():
        cpu0 = time.process_time()
        done = clone_policy(scenario, stage, opts.clone_options(), seed=spec.seed,
                            ddpg={"encoder": spec.encoder},
                            command=f"python -m twin.study drl ({spec.name}, cloning stage)",
                            progress=False, log=lambda *a, **k: None)
        _write_json(stage / CLONE_STAGE_FILE, {
            "clone_cpu_s": time.process_time() - cpu0,
            "clone_s": done["collect_s"] + done["fit_s"], "clone_fit_mse": done["train_mse"],
            "clone_val_mse": done["val_mse"],
            "teacher_reward_per_h": done["teacher_reward_per_h"]})
    return policy


CLONE_STAGE_FILE = "stage.json"
"""In a DDPG run's ``clone/``: the cloning stage's costs and errors; marks the stage done."""


def _train_ddpg(spec: RunSpec, scenario, run_dir: Path, opts: StudyOptions, log):
    import torch

    from twin.controllers.ddpg.networks import as_windows
    from twin.controllers.ddpg.policyfile import load_checkpoint
    from twin.training import LOG_FILE, POLICY_FILE, STATE_DIR, TrainOptions, train

    init, extra = "", {}
    if spec.start == "clone":
        init = str(_clone_ddpg(spec, scenario, run_dir, opts))
        extra = json.loads((run_dir / "clone" / CLONE_STAGE_FILE).read_text())
    topts = TrainOptions(episodes=opts.episodes, seed=spec.seed, episode_hours=opts.episode_hours,
                         checkpoint_every=opts.checkpoint_every, eval_every=0, init=init,
                         ddpg={"encoder": spec.encoder, "batch_size": opts.batch_size,
                               "warmup": opts.batch_size})
    resume = (run_dir / STATE_DIR).is_dir()
    before = _episodes_saved(run_dir / STATE_DIR) if resume else 0
    if resume:
        log(f"{spec.name}: resuming from its training state")
    cpu0 = time.process_time()
    train(scenario, out=run_dir, options=topts, resume=resume, progress=False,
          command=f"python -m twin.study drl ({spec.name})", log=lambda *a, **k: None)
    cpu = time.process_time() - cpu0
    policy = load_checkpoint(run_dir / POLICY_FILE)
    rows = _read_log(run_dir / LOG_FILE)
    extra["cpu_s_per_episode"] = _cpu_per_episode(cpu, len(rows) - before)

    @torch.no_grad()
    def act(obs):
        hour = None if policy.hour is None else torch.as_tensor(
            np.asarray(obs["hour"], dtype=np.float32))
        return policy(*as_windows(obs), hour=hour).numpy()
    return act, rows, extra


def _episodes_saved(state_dir: Path) -> int:
    """The episodes a training state holds (its JSON half; 0 where it cannot be read)."""
    try:
        return int(json.loads((state_dir / "state.json").read_text())["episodes_done"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def teacher_error(policy, data) -> float:
    """Mean squared error of ``policy``'s noise-free action (a DDPG policy, or
    :func:`twin.sb3_policy.sb3_actor`) against the teacher's normalised actions over every
    hour of ``data`` (:class:`twin.clone.CloneData`), the entries without a choice left out:
    what :func:`twin.clone.fit` minimises."""
    import torch

    n_rows, n_hours = data.shape
    pairs = np.stack(np.meshgrid(np.arange(n_rows), np.arange(n_hours), indexing="ij"),
                     -1).reshape(-1, 2)
    reads_hour = getattr(policy, "hour", None) is not None
    sq, n = 0.0, 0
    with torch.no_grad():
        for i in range(0, len(pairs), 512):
            rows, t = pairs[i:i + 512, 0], pairs[i:i + 512, 1]
            wins = [torch.from_numpy(w) for w in data.windows(rows, t)]
            z = torch.from_numpy(data.hour[rows, t]) if reads_hour else None
            a = policy(*wins, hour=z).numpy()
            y = data.target[rows, t]
            ok = np.isfinite(y)
            sq += float(((a - np.nan_to_num(y)) ** 2)[ok].sum())
            n += int(ok.sum())
    return sq / max(n, 1)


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

    cpu0 = time.process_time()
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
    extra: dict[str, Any] = {}
    if spec.start == "clone":
        extra = _clone_sb3(spec, scenario, model, opts)
        cpu0 += extra["clone_cpu_s"]                  # the stage is not a training episode's
    model.learn(total_timesteps=10 * opts.episodes * opts.episode_hours,
                callback=StopTrainingOnMaxEpisodes(opts.episodes, verbose=0))
    extra["cpu_s_per_episode"] = _cpu_per_episode(time.process_time() - cpu0, len(venv.rows))
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_log(run_dir / "train_log.csv", venv.rows)
    venv.close()

    def act(obs):
        return model.predict(obs, deterministic=True)[0]
    return act, venv.rows, extra


def _clone_sb3(spec: RunSpec, scenario, model, opts: StudyOptions) -> dict[str, Any]:
    """The SB3 model's actor behaviour-cloned in place on the teacher's hours the DDPG clone
    of the same seed is fitted on (:func:`twin.clone.collect` with the same seed), by the
    same fit (:func:`twin.clone.fit`, its options); the value function is left as it is."""
    from twin.clone import collect, fit
    from twin.sb3_policy import sb3_actor

    copts = opts.clone_options()
    cpu0, t0 = time.process_time(), time.perf_counter()
    data = collect(scenario, teacher=copts.teacher, rows=copts.rows, hours=copts.hours,
                   seed=spec.seed, action_mode="q")
    actor = sb3_actor(model)
    start_mse = teacher_error(actor, data)
    rows = fit(actor, data, epochs=copts.epochs, batch_size=copts.batch_size, lr=copts.lr,
               val_rows=copts.val_rows, seed=spec.seed, log=lambda *a, **k: None)
    model.policy.set_training_mode(False)
    end_mse = teacher_error(actor, data)
    return {"clone_cpu_s": time.process_time() - cpu0, "clone_s": time.perf_counter() - t0,
            "clone_start_mse": start_mse, "clone_mse": end_mse,
            "clone_fit_mse": rows[-1]["train_mse"],
            "clone_val_mse": rows[-1]["val_mse"],
            "teacher_reward_per_h": float(data.reward.mean())}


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
def drl_run(run: Run) -> dict[str, Any]:
    """One spec of the study as the sweep engine's run function: :func:`run_one` of
    ``run.params`` (``spec``, ``scenario``, ``options``, ``out``), its result as a flat row."""
    p = run.params
    result = run_one(RunSpec(**p["spec"]), p["scenario"], Path(p["out"]),
                     StudyOptions(**p["options"]), log=common.log)
    return {k: v for k, v in result.items() if k != "budget"}


def sweep_runs(scenario, out: Path, specs: list[RunSpec], opts: StudyOptions) -> list[Run]:
    """The specs as the sweep engine's runs, keyed by their names."""
    return [Run(s.name, {"spec": asdict(s), "scenario": scenario, "options": asdict(opts),
                         "out": str(out)}) for s in specs]


def run_study(scenario, out: Path, specs: list[RunSpec], opts: StudyOptions,
              options: SweepOptions = SweepOptions(serial=True, progress=False), *,
              log: Callable[..., None] = common.log) -> list[dict[str, Any]]:
    """Every spec through :func:`drl_run` on the sweep engine (one task each; a run that
    fails is recorded with its error, not fatal); the results as :func:`recorded` reads
    them."""
    out.mkdir(parents=True, exist_ok=True)
    table = sweep(sweep_runs(scenario, out, specs, opts), drl_run, out, options, log=log)
    common.write_table(table, out, "runs", "The DRL study's runs, as the sweep recorded them")
    return recorded(out, specs)


def recorded(out: Path, specs: list[RunSpec]) -> list[dict[str, Any]]:
    """The results of ``specs`` as the sweep engine recorded them in ``out`` (whatever the
    parameters they ran with; the tables name each group's episodes), in the order of the
    specs; a run that failed as its error."""
    recs = records(out)
    results = []
    for s in specs:
        rec = recs.get(s.name)
        if rec is None:
            continue
        if rec.get("status") == "ok":
            results.extend(rec["rows"])
            continue
        lines = str(rec.get("error") or "").strip().splitlines()
        results.append({"run": s.name, "group": s.group, "algorithm": s.algorithm,
                        "encoder": s.encoder, "start": s.start, "seed": s.seed,
                        "error": lines[-1] if lines else "failed"})
    return results


def _names(text: str, known: tuple[str, ...], what: str, problems: list[str]
           ) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in known]
    if bad or not names:
        problems.append(f"--{what}: {', '.join(bad) or 'none given'} not among "
                        f"{', '.join(known)}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from twin.controllers.ddpg.encoders import ENCODERS

    common.add_common_arguments(parser)
    g = parser.add_argument_group("drl")
    g.add_argument("--seeds", type=int, default=3, help="seeds per run (default 3)")
    g.add_argument("--episodes", type=int, default=StudyOptions.episodes,
                   help=f"training episodes per run (default {StudyOptions.episodes})")
    g.add_argument("--episode-hours", type=int, default=StudyOptions.episode_hours,
                   help=f"hours per training episode (default {StudyOptions.episode_hours})")
    g.add_argument("--encoders", default=",".join(ENCODERS),
                   help="DDPG's encoder variants (default all: " + ",".join(ENCODERS) + ")")
    g.add_argument("--algorithms", default="ddpg,ppo,sac,a2c",
                   help="algorithms (default ddpg,ppo,sac,a2c)")
    g.add_argument("--sb3-encoder", default="sta",
                   help="the encoder PPO, SAC and A2C read (default sta)")
    g.add_argument("--starts", default="scratch",
                   help="where each run's policy starts: scratch, clone (the cloning stage of "
                        "python -m twin.train --clone, per run), or both: scratch,clone "
                        "(default scratch)")
    g.add_argument("--clone-teacher", default=StudyOptions.clone_teacher, metavar="NAME",
                   help=f"the cloned starts' teacher (default {StudyOptions.clone_teacher})")
    g.add_argument("--clone-rows", type=int, default=StudyOptions.clone_rows, metavar="R",
                   help=f"weather years of the teacher's hours (default {StudyOptions.clone_rows})")
    g.add_argument("--clone-hours", type=int, default=StudyOptions.clone_hours, metavar="H",
                   help=f"decision hours per year (default {StudyOptions.clone_hours})")
    g.add_argument("--clone-epochs", type=int, default=StudyOptions.clone_epochs, metavar="E",
                   help=f"epochs of the fit (default {StudyOptions.clone_epochs})")
    g.add_argument("--eval-episodes", type=int, default=StudyOptions.eval_episodes,
                   help=f"evaluation episodes (default {StudyOptions.eval_episodes})")
    g.add_argument("--eval-hours", type=int, default=StudyOptions.eval_hours,
                   help=f"hours of each evaluation episode (default {StudyOptions.eval_hours})")
    g.add_argument("--batch-size", type=int, default=StudyOptions.batch_size,
                   help=f"DDPG's and SAC's batch (default {StudyOptions.batch_size})")
    g.add_argument("--checkpoint-every", type=int, default=StudyOptions.checkpoint_every,
                   help="episodes between DDPG's training checkpoints "
                        f"(default {StudyOptions.checkpoint_every})")
    g.add_argument("--threads", type=int, default=1, help="torch threads per run (default 1)")
    g.add_argument("--only-seeds", default="", metavar="LIST",
                   help="run only these of the seeds (e.g. 2 or 0,1); the report covers every "
                        "seed recorded")
    g.add_argument("--report-only", action="store_true",
                   help="train nothing: tables and plots of the runs the sweep recorded")


def run(args: argparse.Namespace) -> int:
    return common.run_study(args, "drl", lambda sc, p: _plan(args, sc, p), _execute)


def _plan(args, scenario, problems: list[str]) -> dict[str, Any]:
    from twin.control import resolve_controller
    from twin.controllers.ddpg.encoders import ENCODERS

    encoders = _names(args.encoders, ENCODERS, "encoders", problems)
    algorithms = _names(args.algorithms, ("ddpg", "ppo", "sac", "a2c"), "algorithms", problems)
    _names(args.sb3_encoder, ENCODERS, "sb3-encoder", problems)
    starts = _names(args.starts, STARTS, "starts", problems)
    opts = StudyOptions(episodes=args.episodes, episode_hours=args.episode_hours,
                        eval_episodes=args.eval_episodes, eval_hours=args.eval_hours,
                        batch_size=args.batch_size, checkpoint_every=args.checkpoint_every,
                        threads=args.threads, clone_teacher=args.clone_teacher,
                        clone_rows=args.clone_rows, clone_hours=args.clone_hours,
                        clone_epochs=args.clone_epochs)
    for name, value in asdict(opts).items():
        if isinstance(value, int) and value < 1:
            problems.append(f"--{name.replace('_', '-')}: must be >= 1, got {value}")
    if args.seeds < 1:
        problems.append(f"--seeds: must be >= 1, got {args.seeds}")
    if "clone" in starts:
        try:
            resolve_controller(opts.clone_teacher)
        except ValueError as exc:
            problems.append(f"--clone-teacher: {exc}")
    try:
        only = {int(x) for x in args.only_seeds.split(",") if x.strip()}
    except ValueError:
        problems.append(f"--only-seeds: {args.only_seeds!r}: seeds are integers")
        only = set()
    specs = study_specs(args.seeds, encoders, algorithms, args.sb3_encoder, starts)
    return {"scenario": scenario, "opts": opts, "specs": specs,
            "mine": [s for s in specs if not only or s.seed in only],
            "report_only": args.report_only}


def _check_folder(scenario, out: Path, specs: list[RunSpec], opts: StudyOptions) -> None:
    """Before anything runs (or is recorded): every finished run in ``out`` was trained on
    this budget, or one error lists those that were not."""
    from twin.results import ResultsError

    problems = []
    for s in specs:
        path = out / "runs" / s.name / RESULT_FILE
        if path.is_file():
            try:
                _check_budget(path, json.loads(path.read_text()), _budget(s, scenario, opts))
            except ValueError as exc:
                problems.append(str(exc))
    if problems:
        raise ResultsError("\n  ".join(["the study folder holds runs of another budget:",
                                         *problems]))


def _execute(plan: dict[str, Any], out: Path, options: SweepOptions) -> bool:
    from twin.study.drl_report import write_report

    started = time.time()
    scenario, opts, specs = plan["scenario"], plan["opts"], plan["specs"]
    if not plan["report_only"]:
        _check_folder(scenario, out, plan["mine"], opts)
        run_study(scenario, out, plan["mine"], opts, options)
        common.write_record(out, "drl", scenario, options, {
            "options": asdict(opts),
            "runs": [asdict(s) | {"name": s.name} for s in plan["mine"]]}, started)
    results = recorded(out, specs)
    for r in results:
        if "error" in r:
            common.log(f"{r['run']} failed: {r['error']}")
    write_report(out, results, title=scenario.name or Path(scenario.source).stem,
                 eval_hours=opts.eval_hours)
    return not any("error" in r for r in results)
