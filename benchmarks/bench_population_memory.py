"""Benchmark: the memory a population run keeps between scenes of different kinds.

Runs population scenes (``pipeline.population.draw_scene``) one after the other in one
process, as ``run_population`` does (each followed by ``config.release_compiled``), and
prints after each the process's resident memory and its peak so far. Without the release
the compiled programs of every wall kind, bounce count and point count stay resident (a
lobed wall's take gigabytes); a 30-scene run once ran out of 24 GiB that way.
Usage: python benchmarks/bench_population_memory.py [SEED:I ...] (default 2026:17 2026:7 2026:18)
"""

import resource
import sys
from pathlib import Path

import caustic_fit
from caustic_fit import pipeline
from caustic_fit.config import release_compiled
from caustic_fit.pipeline.population import camera_of, draw_scene
from caustic_fit.pipeline.roundtrip import trip
from caustic_fit.render import parse_scene

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def resident_gb():
    """The process's resident memory (Linux: /proc/self/status), GB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1e6
    return float("nan")


def main():
    settings = pipeline.load_settings("roundtrip")
    for spec in sys.argv[1:] or ["2026:17", "2026:7", "2026:18"]:
        seed, i = (int(v) for v in spec.split(":"))
        tables, cats = draw_scene(seed, i)
        scene = parse_scene(tables)
        camera = camera_of(scene) if tables["camera"]["kind"] == "pinhole" else None
        trip(scene, spec, settings, camera=camera)
        release_compiled()
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB on Linux
        print(f"{spec:<10} {','.join(cats):<45} resident {resident_gb():.2f} GB, "
              f"peak so far {peak:.2f} GB", flush=True)


if __name__ == "__main__":
    main()
