"""The randomized scene population (issue 13): N scenes drawn at random from the wide
ranges of ``caustic_fit.pipeline.population.RANGES``, each rendered, estimated with the
packaged settings and judged right, imprecise, refused or wrong; prints the table by
category, the share of wrong answers and of right ones, and the 1- and 2-sigma coverage
of the right answers' errors (``roundtrip --random N --seed S`` prints the same table).

Usage: python benchmarks/bench_population.py [--scenes 200] [--seed 2026] [--json OUT]
       [--pipeline TOML] [--pick I [I ...]]  (--pick: only those scenes of the population)
"""

import argparse
import json
import time

import caustic_fit
from caustic_fit.pipeline import load_settings, population

caustic_fit.configure()  # float64, one CPU device per core, the compile cache


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--json")
    ap.add_argument("--pipeline", help="settings overriding pipelines/roundtrip.toml "
                    "(light-3d: the light's 3D window)")
    ap.add_argument("--pick", type=int, nargs="+", help="only these scenes (indices)")
    args = ap.parse_args()
    t = time.perf_counter()
    done = lambda name: print(f"  {name} ({time.perf_counter() - t:.0f} s)", flush=True)  # noqa: E731
    settings = load_settings("roundtrip", args.pipeline)
    rows = population.run_population(args.pick or args.scenes, args.seed, settings, done)
    summary = population.summarize(rows)
    print(f"{len(rows)} scenes of population {args.seed} in {time.perf_counter() - t:.0f} s")
    print(population.table(summary))
    a = summary["all"]
    print(f"wrong {100 * a['wrong'] / a['scenes']:.1f}% (target <= 1%), worst wrong "
          f"{summary['worst_wrong_sigma']} sigma (target none > 5); right "
          f"{100 * a['right'] / a['scenes']:.1f}% (target >= 90%, >= 80% per category)")
    for r in rows:
        if r["status"] in ("wrong", "imprecise", "refused"):
            print(f"  {r['name']} {r['status']:<9} {','.join(r['categories'])}: "
                  f"{r['error'] or ''} {r['reason'] or ''}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"scenes": rows, "summary": summary}, f, indent=1)


if __name__ == "__main__":
    main()
