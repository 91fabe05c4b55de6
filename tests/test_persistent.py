"""caustic_fit.persistent: a trace kept on disk is reused by a new process, same numbers."""

import json
import os
import subprocess
import sys

import numpy as np

CHILD = r"""
import json, sys
import jax.numpy as jnp, numpy as np, optimistix as optx
import caustic_fit as cf
from caustic_fit.persistent import persistent

cf.configure()

traced = []

@persistent
def solve(y0, wall, steps):
    traced.append(1)  # runs only while the body is traced
    fn = lambda y, args: jnp.stack([y[0] ** 2 - args.mean_radius(), y[1] - 3.0])
    sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12), y0, wall,
                             max_steps=steps, throw=False)
    return {"value": sol.value, "steps": sol.stats["num_steps"]}

out = solve(np.array([1.0, 0.0]), cf.Circle(2.0), 50)
out = solve(np.array([1.5, 0.5]), cf.Circle(2.0), 50)  # same shapes: no new trace
print(json.dumps({"value": np.asarray(out["value"]).tolist(), "traced": len(traced)}))
"""


def run_child(cache):
    env = dict(os.environ, CAUSTIC_FIT_CACHE=str(cache))
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True,
                         text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_a_second_process_reuses_the_trace(tmp_path):
    first = run_child(tmp_path)
    assert first["traced"] == 1  # one trace for both calls of the first process
    assert list((tmp_path / "exports").glob("*.bin"))
    second = run_child(tmp_path)
    assert second["traced"] == 0  # loaded from disk, never traced
    # the root of y0^2 = R = 2 and y1 = 3, to the solver's tolerance
    np.testing.assert_allclose(second["value"], [np.sqrt(2.0), 3.0], rtol=1e-9)
    assert second["value"] == first["value"]
