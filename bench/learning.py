"""Learning-controller benchmark: DDPG training time per episode, inference, replay memory, the main job.

What it measures, in one process (``time.perf_counter``, medians), on the
``year_<n>.yaml`` scenarios with the training defaults of ``python -m twin.train``
(one torch thread, one update per step, batch 256, the default encoder):

- **training episode** (33, 69, 118 buses): the wall time of a 128-step
  episode of Algorithm 1 once updates run -- the reset (the 505 warm-up hours
  under ``nominal``) plus 128 x (act with noise, a twin hour, store, one
  update). Two episodes fill the warm-up of the replay buffer first (not
  timed). Beside it the paper's 30 / 74 / 102 s per episode (a TITAN RTX) and
  this project's target of 30 s on 118 buses, and the parts: median update,
  median environment step, reset;
- **inference**: the ``ddpg`` controller's wall time per hour (B = 1,
  ``--hours`` hours after one that is not counted), target 5 ms on 118 buses;
  with a shipped policy if there is one, else an untrained one of the same size;
- **replay memory** at 1e5 transitions on 118 buses (the buffer's own
  accounting, :func:`twin.controllers.ddpg.buffer.estimate_nbytes`, which the test
  suite checks against a filled buffer), target 2 GB, beside the 29 GB that
  storing each transition's windows would take;
- **vector environment**: hours per second of ``TwinVectorEnv`` with 1 and
  ``--num-envs`` sub-environments (random p, voltages near 1.0; the reset is
  not timed), the speed-up of data collection through the twin's batched run;
- **cloning stage** (``--clone TEACHER``, default ``qsens``): the wall time of
  :func:`twin.clone.collect` per decision hour (``--clone-rows`` weather years of
  ``--clone-hours`` hours after the 505-hour history, batched) and of one epoch
  of :func:`twin.clone.fit` per 1000 decision hours (batch 128); a full stage of
  R years x H hours x E epochs costs about collect x R x H + fit x E x R x H / 1000;
- **main job** (``--main-job``, or ``--main-job-only``): ``python -m twin.run
  scenarios/year_118.yaml`` in a subprocess, wall time, target 60 s; as it runs by default
  (the evaluation protocol beside the year) and with ``--serial``.

Run from the repository root::

    python bench/learning.py                      # about 3 minutes on 2 cores
    python bench/learning.py --systems 118 --main-job

This is a benchmark, not a test: it prints numbers and never fails on them.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from powerflow import CpuWatch, machine  # noqa: E402
from yardstick import REFERENCE_MS, yardstick_line, yardstick_ms  # noqa: E402  (the machine's speed)

PAPER_EPISODE_S = {"33": 30.0, "69": 74.0, "118": 102.0}
"""Seconds per 128-step training episode, the paper (TITAN RTX)."""
TARGET_EPISODE_118_S = 30.0
TARGET_INFERENCE_118_S = 0.005
TARGET_REPLAY_118_GB = 2.0
TARGET_MAIN_JOB_S = 60.0


def _agent(system: str):
    import torch

    from twin.controllers.ddpg.agent import DDPGAgent
    from twin.controllers.ddpg.astgcn import EncoderConfig
    from twin.controllers.ddpg.buffer import feature_mask
    from twin.controllers.ddpg.config import DDPGConfig, default_reward_scale
    from twin.controllers.ddpg.networks import Normaliser
    from twin.env import TwinEnv
    from twin.scenario import load_scenario

    torch.set_num_threads(1)
    sc = load_scenario(ROOT / "scenarios" / f"year_{system}.yaml")
    env = TwinEnv(sc)
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=0)
    reset_s = time.perf_counter() - t0
    net = env.net
    enc = EncoderConfig(n_nodes=net.n_bus, n_features=env.n_features, grains=env.grains)
    cfg = DDPGConfig(reward_scale=default_reward_scale(net, sc.reward))
    agent = DDPGAgent(net, enc, Normaliser.from_history(env.history, feature_mask(net)),
                      config=cfg, seed=0, grains=env.grains)
    return env, agent, obs, reset_s


def training_episode(system: str) -> dict:
    """Seconds of a 128-step episode with one update per step, and its parts."""
    env, agent, obs, reset_s = _agent(system)
    steps, updates, resets = [], [], [reset_s]
    for episode in range(3):
        if episode:
            t0 = time.perf_counter()
            obs, _ = env.reset(seed=episode)
            resets.append(time.perf_counter() - t0)
        if episode == 2:
            t_episode = time.perf_counter() - resets[-1]
        agent.begin_episode(env.history, env.episode_hours)
        while True:
            a = agent.act(obs, explore=True, record=True)
            t0 = time.perf_counter()
            obs, r, term, trunc, _ = env.step(a)
            steps.append(time.perf_counter() - t0)
            agent.record(a, r, term, obs)
            if agent.ready:
                t0 = time.perf_counter()
                agent.update()
                updates.append(time.perf_counter() - t0)
            if term or trunc:
                break
    return {"episode_s": time.perf_counter() - t_episode, "update_s": statistics.median(updates),
            "step_s": statistics.median(steps), "reset_s": statistics.median(resets),
            "n_params": sum(p.numel() for p in agent.policy.parameters())}


def inference(system: str, hours: int) -> dict:
    import torch

    from twin.controllers.ddpg.policyfile import save_checkpoint, shipped_policies
    from twin.build import build
    from twin.recorder import Recorder
    from twin.scenario import load_scenario

    torch.set_num_threads(1)
    sc = load_scenario(ROOT / "scenarios" / f"year_{system}.yaml", hours=hours + 1,
                       start_hour=4000)
    net_name = {"33": "ieee33", "69": "ieee69", "118": "ieee118"}[system]
    with tempfile.TemporaryDirectory() as tmp:
        if net_name in shipped_policies():
            ckpt, which = net_name, "shipped"
        else:
            _, agent, _, _ = _agent(system)
            ckpt, which = str(save_checkpoint(Path(tmp) / "p.safetensors", agent)), "untrained"
        tw = build(sc, controller="ddpg", controller_params={"checkpoint": ckpt})
        tw.setup()
        rec = Recorder(tw, ["metrics"], hours + 1)
        tw.run(hours + 1, [rec])
    t = rec.timing_table().controller_s.to_numpy()[1:]
    return {"median_s": statistics.median(t), "max_s": float(np.max(t)), "policy": which}


def replay_bytes() -> dict:
    from twin.controllers.ddpg.buffer import estimate_nbytes, feature_mask
    from twin.features import node_feature_size
    from twin.grid import load_case

    net = load_case("ieee118")
    keep = feature_mask(net)
    n_stored = int(keep.sum())
    ours = estimate_nbytes(100_000, n_stored=n_stored, action_dim=2 * net.n_gen,
                           embed_dim=64)                           # the default embedding cache
    f = node_feature_size(net)
    windows = 100_000 * 2 * net.n_bus * f * (32 + 16 + 4) * 4       # s and s', float32
    return {"gb": ours / 1e9, "windows_gb": windows / 1e9}


def vector_rate(system: str, num_envs: int, hours: int) -> float:
    from twin.env import TwinVectorEnv

    vec = TwinVectorEnv(ROOT / "scenarios" / f"year_{system}.yaml", num_envs,
                        episode_hours=hours + 1)
    vec.reset(seed=0)
    rng = np.random.default_rng(0)
    g = vec.net.n_gen
    t0 = time.perf_counter()
    for _ in range(hours):
        # renewables and thermal units anywhere in their windows, v within 0.001 p.u. of 1.0:
        # uniformly random voltages collapse the 69- and 118-bus feeders, and the restarts
        # (505 warm-up hours each) would be what is timed
        a = np.concatenate([rng.uniform(-1, 1, (vec.num_envs, g)),
                            rng.uniform(-0.02, 0.02, (vec.num_envs, g))], axis=1)
        vec.step(a)
    return num_envs * hours / (time.perf_counter() - t0)


def clone_stage(system: str, teacher: str, rows: int, hours: int) -> dict:
    """Seconds per decision hour of collecting and per 1000 decision hours of one fit epoch."""
    import torch

    from twin.controllers.ddpg.agent import DDPGAgent
    from twin.controllers.ddpg.astgcn import EncoderConfig
    from twin.controllers.ddpg.buffer import feature_mask
    from twin.controllers.ddpg.config import DDPGConfig
    from twin.controllers.ddpg.hourstate import HourNormaliser
    from twin.controllers.ddpg.networks import Normaliser
    from twin.build import build
    from twin.clone import collect, fit
    from twin.scenario import load_scenario

    torch.set_num_threads(1)
    sc = load_scenario(ROOT / "scenarios" / f"year_{system}.yaml")
    t0 = time.perf_counter()
    data = collect(sc, teacher=teacher, rows=rows, hours=hours, seed=0)
    collect_s = time.perf_counter() - t0
    net = build(sc, seeds=[0], controller="nominal").net
    seen = data.history[:, data.lookback:]
    norm = Normaliser.from_history(seen.reshape(-1, *seen.shape[2:]), feature_mask(net))
    hour = HourNormaliser.from_data(data.hour.reshape(-1, *data.hour.shape[2:]))
    enc = EncoderConfig(n_nodes=net.n_bus, n_features=data.history.shape[-1])
    agent = DDPGAgent(net, enc, norm, config=DDPGConfig(), seed=0, hour=hour)
    t0 = time.perf_counter()
    fit(agent.policy, data, epochs=1, batch_size=128, val_rows=0, log=lambda *a: None)
    fit_s = time.perf_counter() - t0
    n = rows * hours
    return {"collect_per_h": collect_s / n, "history_h": data.lookback + 1,
            "fit_per_1000": 1000 * fit_s / n, "teacher_reward": float(data.reward.mean())}


def main_job(*extra: str) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "twin.run", "scenarios/year_118.yaml",
                               "--out", tmp, "--quiet", *extra], cwd=ROOT, capture_output=True,
                              text=True)
        wall = time.perf_counter() - t0
    if proc.returncode:
        raise RuntimeError(f"twin.run failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return wall


def _print_main_job() -> None:
    """The main job as it runs (the protocol beside the year where two CPUs are free) and with
    ``--serial`` (the protocol after the year), each between two yardstick readings."""
    for label, extra in (("", ()), (" --serial", ("--serial",))):
        before = yardstick_ms()
        wall = main_job(*extra)
        after = yardstick_ms()
        text = f"\nmain job, python -m twin.run scenarios/year_118.yaml{label}: {wall:.1f} s"
        if before is not None and after is not None:
            mid = (before + after) / 2
            text += (f", yardstick {before:.1f} / {after:.1f} ms before / after: "
                     f"{wall * REFERENCE_MS / mid:.1f} s at the reference speed")
        print(f"{text} (target {TARGET_MAIN_JOB_S:g} s at the reference speed)", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--systems", default="33,69,118")
    ap.add_argument("--hours", type=int, default=48, help="timed hours of inference")
    ap.add_argument("--num-envs", type=int, default=8, help="sub-environments of the vector env")
    ap.add_argument("--clone", default="qsens", metavar="TEACHER",
                    help="teacher of the cloning stage's timing (default qsens; '' skips it)")
    ap.add_argument("--clone-rows", type=int, default=4)
    ap.add_argument("--clone-hours", type=int, default=200)
    ap.add_argument("--main-job", action="store_true",
                    help="also time python -m twin.run scenarios/year_118.yaml (and with --serial)")
    ap.add_argument("--main-job-only", action="store_true", help="time the main job only")
    args = ap.parse_args(argv)
    systems = [s.strip() for s in args.systems.split(",")]
    print(f"machine: {machine()}")
    print(yardstick_line("before") + "\n")
    watch = CpuWatch()
    if args.main_job_only:
        _print_main_job()
        print(f"\n{watch.text()}")
        print(yardstick_line("after"))
        return 0
    print("training, 128-step episode with one update per step (s)")
    print(f"{'system':>7} {'twin':>8} {'paper':>7} {'paper/twin':>10} {'target':>7} "
          f"{'update':>8} {'env step':>9} {'reset':>7} {'policy params':>13}")
    for s in systems:
        r = training_episode(s)
        target = f"{TARGET_EPISODE_118_S:g}" if s == "118" else "-"
        print(f"{s:>7} {r['episode_s']:>8.1f} {PAPER_EPISODE_S[s]:>7.0f} "
              f"{PAPER_EPISODE_S[s] / r['episode_s']:>9.1f}x {target:>7} "
              f"{r['update_s']:>8.3f} {r['step_s']:>9.4f} {r['reset_s']:>7.2f} "
              f"{r['n_params']:>13,}", flush=True)
    print(f"\ninference, ddpg controller, B = 1, {args.hours} h (s per hour)")
    for s in systems:
        r = inference(s, args.hours)
        target = f"{TARGET_INFERENCE_118_S:g}" if s == "118" else "-"
        print(f"{s:>7} median {r['median_s']:.4f}  max {r['max_s']:.4f}  target {target}  "
              f"({r['policy']} policy)", flush=True)
    r = replay_bytes()
    print(f"\nreplay memory, 1e5 transitions on 118 buses: {r['gb']:.2f} GB "
          f"(target {TARGET_REPLAY_118_GB:g} GB; storing every transition's windows of s and "
          f"s': {r['windows_gb']:.0f} GB)")
    print(f"\nvector environment, random p, v near 1.0, hours per second "
          f"({args.num_envs} envs vs 1)")
    for s in systems:
        one = vector_rate(s, 1, 24)
        many = vector_rate(s, args.num_envs, 24)
        print(f"{s:>7} 1 env {one:>7.1f} h/s   {args.num_envs} envs {many:>7.1f} h/s   "
              f"{many / one:.1f}x", flush=True)
    if args.clone:
        print(f"\ncloning stage, teacher {args.clone}, {args.clone_rows} years x "
              f"{args.clone_hours} h (+ the 505 h of history each)")
        print(f"{'system':>7} {'collect, s per decision hour':>29} {'fit epoch, s per 1000 h':>24}")
        for s in systems:
            r = clone_stage(s, args.clone, args.clone_rows, args.clone_hours)
            print(f"{s:>7} {r['collect_per_h']:>29.4f} {r['fit_per_1000']:>24.1f}", flush=True)
    if args.main_job:
        _print_main_job()
    print(f"\n{watch.text()}")
    print(yardstick_line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
