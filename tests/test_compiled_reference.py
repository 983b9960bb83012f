"""The compiled loop and the same code run as plain Python (NUMBA_DISABLE_JIT=1) agree."""

import json
import os
import subprocess
import sys

import numpy as np

SCRIPT = r"""
import json, sys
import numpy as np
from formflight.scenario import load_scenario, with_overrides
from formflight.worlds.sim import simulate
sc = with_overrides(load_scenario("paper"), {"duration_s": 4.0, "settle_s": 0.5, "mission.takeoff_s": 2.0,
                                             "mission.join_s": 2.0, "rates.log_hz": 50.0})
res = simulate(sc, seed=11)
np.save(sys.argv[1], res.log.data)
print(json.dumps({"steps": res.physics_steps, "events": [list(map(str, e)) for e in res.log.events]}))
"""


def run(path, jit: bool):
    env = dict(os.environ)
    if not jit:
        env["NUMBA_DISABLE_JIT"] = "1"
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(path)], capture_output=True, text=True, env=env, timeout=600
    )
    assert r.returncode == 0, r.stderr
    return np.load(path), json.loads(r.stdout.strip().splitlines()[-1])


def test_compiled_and_pure_python_paths_agree(tmp_path):
    fast, info_fast = run(tmp_path / "fast.npy", jit=True)
    slow, info_slow = run(tmp_path / "slow.npy", jit=False)
    assert info_fast == info_slow  # same steps, same events at the same times
    assert fast.shape == slow.shape
    assert np.allclose(fast, slow, rtol=0, atol=1e-9)
