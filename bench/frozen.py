"""The ``ddpg`` frozen engine's compile on a machine's first run and its warm forward.

Three figures for :class:`~twin.controllers.ddpg.frozen.FrozenPolicy` on the shipped ieee118
policy (year_118), beside the earlier ones (issue 17):

- ``compile``: in a subprocess whose ``NUMBA_CACHE_DIR`` is a fresh temporary folder, the
  engine built and called once on zeros as ``DDPGController.prepare_kernels`` does (and
  ``fill_window`` on its work arrays), each kernel's exclusive compile seconds (the compiling
  thread's CPU time in ``Dispatcher.compile`` less the functions it compiled inside; wall
  beside). A small kernel compiles first, outside the figures, so numba's own start-up is
  not charged to the engine's first kernel; numba's own functions the kernels need (``np.empty``, ``max``) are listed apart.
- ``run``: the same seconds inside 24 hours of ``twin.run year_118`` (no evaluation, no
  plots), fresh cache: the power flow's kernels come first and share numba's functions with
  the engine's, as in the main job (how the earlier figures were taken).
- ``warm``: the median time of one ``engine(x, recent, daily, weekly)`` over the windows the
  controller built in ``--hours`` hours of year_118 (the twin run under ``ddpg``), each
  window set called ``--repeats`` times in turn (``time.perf_counter``).

``--save PATH`` also writes those windows and the engine's actions to an ``.npz``, and
``--check PATH`` compares this checkout's actions on the saved windows with the saved ones
(``np.array_equal`` per hour): a change to the engine that keeps its arithmetic keeps them.
This is a benchmark, not a test: it prints numbers (and the yardstick, bench/yardstick.py,
before and after) and fails only where ``--check`` finds a difference.

Run from the repository root::

    python bench/frozen.py                      # all three figures
    python bench/frozen.py --only run
    python bench/frozen.py --only warm --hours 200 --save /tmp/windows.npz
    python bench/frozen.py --only warm --check /tmp/windows.npz
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from yardstick import yardstick_line  # noqa: E402  (the machine's speed)

EARLIER_COMPILE_S = {"_temporal": 1.59, "_head": 1.32, "_graph": 0.99, "_fold": 0.46,
                     "_sigmoid": 0.38, "_finish": 0.28, "_mm": 0.19, "fill_window": 0.18,
                     "_vm": 0.16, "_dot": 0.10}
"""Exclusive compile seconds of the engine's kernels before this benchmark's rewrite, cold
cache, inside the main job (issue 17, 5.6 s in all)."""
EARLIER_WARM_MS = 0.87
"""The warm forward before the rewrite, in a tight loop (ms, issue 17)."""

HOOK = """
import json, sys, time
import numba
from numba.core.dispatcher import Dispatcher

spent, stack = {}, []
plain = Dispatcher.compile

def timed(self, sig):
    stack.append([0.0, 0.0])
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        return plain(self, sig)
    finally:
        took = [time.perf_counter() - t0, time.thread_time() - c0]
        inner = stack.pop()
        if stack:
            stack[-1] = [a + b for a, b in zip(stack[-1], took)]
        name = self.py_func.__module__ + ":" + self.py_func.__qualname__
        was = spent.get(name, [0.0, 0.0])
        spent[name] = [w + t - i for w, t, i in zip(was, took, inner)]

Dispatcher.compile = timed
import numpy as np
"""
"""A hook on numba's compile: exclusive seconds per function, into ``spent``."""

ENGINE = HOOK + """
@numba.njit
def _start(a):
    total = 0.0
    for v in a:
        total += v
    return total

_start(np.zeros(3))
from twin.grid import load_case
from twin.controllers.ddpg.controller import DDPGController
from twin.controllers.ddpg import frozen as fz
import torch
ctrl = DDPGController(load_case("ieee118"))
engine = fz.FrozenPolicy(ctrl.policy)
spent.clear()
torch.set_num_threads(1)
n, f = ctrl.policy.keep.shape
k = ctrl.flat_keep.size
k_h = 0 if ctrl.policy.hour is None else ctrl.policy.hour.size
hist = np.zeros((ctrl.span + 1, k), dtype=np.float32)
windows = [torch.zeros((1, t, n, f)) for t in ctrl._grain_sizes]
t0 = time.perf_counter()
for t, w in zip(ctrl._grain_sizes, windows):
    fz.fill_window(hist, np.zeros(t, dtype=np.int64), ctrl._runs, w.numpy().reshape(t, -1))
engine(torch.zeros((1, k + k_h)), *windows)
print(json.dumps({"spent": spent, "wall": time.perf_counter() - t0}))
"""
"""The engine alone: built, then called once on zeros (a small kernel first, outside)."""

RUN = HOOK + """
import tempfile
from twin.run import main
with tempfile.TemporaryDirectory(prefix="twin-frozen-run-") as out:
    t0 = time.perf_counter()
    main(["year_118", "--hours", "24", "--no-eval", "--no-plots", "--quiet",
          "--out", out + "/year_118"])
print(json.dumps({"spent": spent, "wall": time.perf_counter() - t0}))
"""
"""The whole path: 24 hours of year_118 under ddpg (twin.run, no evaluation, no plots)."""

ENGINE_MODULE = "twin.controllers.ddpg.frozen:"


def compile_figures(probe: str, what: str) -> None:
    with tempfile.TemporaryDirectory(prefix="twin-frozen-cache-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                              env=env, cwd=ROOT, timeout=900)
    if done.returncode != 0:
        raise SystemExit(f"bench/frozen.py: the compile probe failed:\n{done.stderr[-3000:]}")
    got = json.loads(done.stdout.strip().splitlines()[-1])
    cpu = {name.split(":", 1)[1]: s[1] for name, s in got["spent"].items()
           if name.startswith(ENGINE_MODULE)}
    wall = sum(s[0] for name, s in got["spent"].items() if name.startswith(ENGINE_MODULE))
    other = {name: s[1] for name, s in got["spent"].items() if not name.startswith(ENGINE_MODULE)}
    print(f"compile, cold cache, {what}: the engine's kernels, exclusive CPU seconds of the "
          "compiling thread (a busy machine stretches wall time, not these); earlier: wall "
          "seconds in the main job, issue 17")
    for name in sorted(set(cpu) | set(EARLIER_COMPILE_S), key=lambda k: -cpu.get(k, 0.0)):
        earlier = EARLIER_COMPILE_S.get(name)
        print(f"  {name:<14} {cpu.get(name, 0.0):6.2f} s  "
              f"{'' if earlier is None else f'(earlier {earlier:.2f} s)'}")
    print(f"  {'engine total':<14} {sum(cpu.values()):6.2f} s  "
          f"(earlier {sum(EARLIER_COMPILE_S.values()):.2f} s), wall {wall:.2f} s; every other "
          f"function compiled {sum(other.values()):.2f} s CPU; whole probe {got['wall']:.2f} s wall")
    top = sorted(other.items(), key=lambda kv: -kv[1])[:3]
    print("  the other functions' largest: "
          + ", ".join(f"{name} {s:.2f} s" for name, s in top))


def capture(hours: int):
    """The windows the controller hands its engine in ``hours`` hours of year_118, and the
    engine's actions on them."""
    import numpy as np

    from twin.build import build
    from twin.scenario import load_scenario

    tw = build(load_scenario(ROOT / "scenarios" / "year_118.yaml", hours=hours),
               controller="ddpg")
    tw.setup()
    ctrl = tw.controller
    engine = ctrl._frozen
    assert engine is not None, "the frozen engine is off"
    seen: list[tuple] = []

    def keep(*args):
        got = engine(*args)
        seen.append(tuple(a.clone() for a in args) + (np.array(got),))
        return got

    ctrl._frozen = keep
    tw.run(hours)
    ctrl._frozen = engine
    return engine, seen


def warm_figures(hours: int, repeats: int, save: str | None, check: str | None) -> int:
    import numpy as np
    import torch

    torch.set_num_threads(1)
    if check:                                     # the saved windows, this checkout's engine
        from twin.controllers.ddpg.controller import DDPGController
        from twin.grid import load_case

        engine = DDPGController(load_case("ieee118"))._frozen
        ref = np.load(check)
        seen = [(*(torch.from_numpy(ref[f"{name}{h}"]) for name in ("x", "r", "d", "w")),
                 ref[f"a{h}"]) for h in range(int(ref["hours"]))]
    else:
        engine, seen = capture(hours)
    assert engine is not None
    engine(*seen[0][:4])                          # compiled or loaded before the timing
    times = []
    for _ in range(repeats):
        for *args, _a in seen:
            t0 = time.perf_counter()
            engine(*args)
            times.append(time.perf_counter() - t0)
    print(f"warm forward: median {1e3 * statistics.median(times):.3f} ms over {len(seen)} "
          f"hours' windows x {repeats} (earlier {EARLIER_WARM_MS} ms in a tight loop)")
    if save:
        arrays = {"hours": np.array(len(seen))}
        for h, (*args, a) in enumerate(seen):
            for name, t in zip(("x", "r", "d", "w"), args):
                arrays[f"{name}{h}"] = t.numpy()
            arrays[f"a{h}"] = a
        np.savez(save, **arrays)
        print(f"saved {len(seen)} hours' windows and actions to {save}")
    if check:
        differ = [h for h, (*args, a) in enumerate(seen) if not np.array_equal(engine(*args), a)]
        print(f"check against {check}: {len(seen)} hours, {len(differ)} actions differ"
              f"{'' if not differ else f' (first hours {differ[:5]})'}")
        return 1 if differ else 0
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("compile", "run", "warm"),
                        help="compile: the engine alone; run: the compile inside 24 h of "
                             "twin.run (slower); warm: the warm forward (default: all three)")
    parser.add_argument("--hours", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--save")
    parser.add_argument("--check")
    args = parser.parse_args()
    print(yardstick_line("before"))
    if args.only in (None, "compile"):
        compile_figures(ENGINE, "the engine alone")
    if args.only in (None, "run"):
        compile_figures(RUN, "24 h of twin.run year_118")
    rc = 0
    if args.only in (None, "warm"):
        rc = warm_figures(args.hours, args.repeats, args.save, args.check)
    print(yardstick_line("after"))
    return rc


if __name__ == "__main__":
    sys.exit(main())
