"""Every compiled kernel a run takes is ready at build: no hour compiles or loads one.

numba readies a function per argument type, read-only and writable arrays apart, so a warm-up
call of the wrong kind leaves the compile in hour 0 (tens of seconds on a fresh machine, timed
as that hour's work). Each case runs in a fresh process: in this one, earlier tests have
readied kernels already and would hide a missing warm-up.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

PROBE = """
import json, sys
from twin.build import build
from twin.kernels import signature_counts
from twin.scenario import load_scenario
scenario, controller, b = sys.argv[1], sys.argv[2], int(sys.argv[3])
sc = load_scenario(scenario)
twin = build(sc.replace(scenarios=b), controller=controller)
twin.setup()
before = signature_counts()
twin.run(3)
after = signature_counts()
print(json.dumps({"before": before, "after": after, "seconds": twin.kernels.seconds}))
"""


@pytest.mark.parametrize("scenario,controller,b", [
    ("short_33", "nominal", 1), ("short_33", "nominal", 64), ("short_33", "ddpg", 1),
    ("short_33", "ddpg", 2), ("short_33", "gwo", 1), ("short_33", "hho", 2),
])
def test_no_hour_readies_a_kernel(scenario, controller, b):
    done = subprocess.run([sys.executable, "-c", PROBE, scenario, controller, str(b)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    before, after = got["before"], got["after"]
    readied = {name: (before.get(name, 0), n) for name, n in after.items()
               if n != before.get(name, 0)}
    assert readied == {}, f"kernels readied in the hours, not at build: {readied}"
    assert sum(before.values()) > 0 and got["seconds"] > 0
