"""Batch throughput of estimate-source: photos/s for one batch of photos run three ways,
side by side in one run: ``--jobs 1`` (this process), ``--jobs 2`` (two worker
processes) and ``--dask`` to a local Dask cluster of two worker processes.

The photos are renders of five round-trip scenes (800 x 800 px), copied to make up the
batch; each run starts the command afresh with a warm compilation cache (a first run
fills it), so the figures include what a user's batch pays: the import, loading the
compiled programs in each process, and the fits.

Usage: python benchmarks/bench_batch.py [--photos 50]
"""

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import caustic_fit
from caustic_fit import render

caustic_fit.configure()  # float64, one CPU device per core, the compile cache

SCENES = ("roundtrip/interior-01", "roundtrip/interior-05", "roundtrip/outside-01",
          "roundtrip/sun-01", "roundtrip/interior-09")


def run(photos, *extra):
    """Seconds and exit code of one estimate-source batch over ``photos``."""
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "caustic_fit", "estimate-source", *photos,
                           "--cavity", "circle:radius=40", "--gamma", "2.2", *extra],
                          capture_output=True, text=True)
    return time.perf_counter() - t, proc.returncode


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=int, default=50)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        seeds = []
        for name in SCENES:
            scene = render.load_scene(render.scene_path(name))
            path = tmp / f"{Path(name).name}.png"
            render.write_image(path, render.render(scene).image, scene)
            seeds.append(path)
        photos = []
        for k in range(args.photos):
            photos.append(tmp / f"photo-{k:03d}.png")
            shutil.copy(seeds[k % len(seeds)], photos[-1])
        photos = [str(p) for p in photos]
        run(photos[:2])  # fills the compilation cache
        rows = [("--jobs 1", run(photos, "--jobs", "1")),
                ("--jobs 2", run(photos, "--jobs", "2"))]
        from distributed import LocalCluster  # the optional extra caustic-fit[dask]

        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster:
            rows.append(("--dask, LocalCluster of 2 workers",
                         run(photos, "--dask", cluster.scheduler_address)))
    one = rows[0][1][0]
    print(f"estimate-source on {args.photos} photos of 800 x 800 px, 2 cores")
    for label, (seconds, code) in rows:
        print(f"{label:<36} {seconds:7.1f} s  {args.photos / seconds:5.2f} photos/s  "
              f"{one / seconds:4.2f}x  (exit {code})")


if __name__ == "__main__":
    main()
