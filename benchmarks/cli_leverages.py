"""``levjax leverages`` on a user's file, end to end: cold (empty compilation cache) and warm.

    python benchmarks/cli_leverages.py              # 500 points, 10 demonstrators
    python benchmarks/cli_leverages.py --points 3000

Writes a file as a user would bring it (``x (n, 4)``, ``y (n, 2)``, ``demonstrator (n,)``:
seven demonstrators of one smooth policy, one with ten times the noise, two with the
policy negated), then runs the command in fresh processes — the wall time a user waits,
import and compilation included — first with an empty compilation cache, then with the
cache the first run filled. The baseline in the same run is the command with the
compilation cache off (every program compiled, as JAX does by default). It prints the
leverages' ranking check too: the negated demonstrators must come out below -0.5.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _util import table  # noqa: E402


def write_file(path, points: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    groups = np.arange(points) * 10 // points
    x = rng.uniform(-2, 2, (points, 4))
    f = np.stack([np.sin(x[:, 0]) + 0.5 * x[:, 1], np.cos(x[:, 2]) - 0.3 * x[:, 3]], 1)
    sign = np.where(groups >= 8, -1.0, 1.0)[:, None]
    noise = np.where((groups == 7)[:, None], 1.0, 0.05)
    np.savez(path, x=x, y=f * sign + noise * rng.normal(size=f.shape), demonstrator=groups)


def run(data, out, cache: str) -> tuple[float, dict]:
    env = dict(os.environ, LEVJAX_COMPILE_CACHE=cache)
    cmd = [sys.executable, "-m", "levjax.cli", "leverages", str(data), "--out", str(out)]
    t = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    return time.perf_counter() - t, json.loads(open(out).read())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=500)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        data, out = os.path.join(d, "demos.npz"), os.path.join(d, "lev.json")
        write_file(data, args.points)
        cache = os.path.join(d, "xla")
        rows = []
        for name, where in (("no cache (baseline)", "off"), ("cold", cache), ("warm", cache)):
            wall, res = run(data, out, where)
            lev = np.asarray(res["leverage"])
            rows.append([name, f"{wall:.1f}", f"{res['seconds']:.1f}", f"{lev[8:].max():+.2f}"])
        base = float(rows[0][1])
        for r in rows:
            r.append(f"{base / float(r[1]):.2f}")
    print(f"levjax leverages, {args.points} points x 10 demonstrators, {os.cpu_count()} cores")
    print(
        table(
            ["run", "wall s", "estimate_leverages s", "max γ of the negated", "vs baseline"],
            rows,
        )
    )


if __name__ == "__main__":
    main()
