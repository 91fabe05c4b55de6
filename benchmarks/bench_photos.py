"""Benchmark: the third-party photos and renders in ../shared/photos (no ground truth).

For each picture prints the outline found, the number of ridge points, and what
``caustic-fit estimate-source`` makes of it (the light's azimuth and inverse_distance, or
the reason it refuses), with the bounces the picture shows. For the empty mug it also runs
with the floor's outline placed by hand, and prints how much of that outline carries
Canny edges (the angular coverage the RANSAC search scores) against the candidates the
search returns. Compare
with the cross-checks in ../shared/photos/README.md; overlays go to --out (never into the
repository: the photos carry no licence).

Usage: python benchmarks/bench_photos.py [--out DIR]
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import caustic_fit
from caustic_fit.photo import outline
from caustic_fit.photo.ellipse import parse_outline
from caustic_fit.photo.image import read_photo

caustic_fit.configure()  # float64, one CPU device per core, the compile cache

PHOTOS = Path(__file__).resolve().parents[2] / "shared" / "photos"
MUG_FLOOR_BY_HAND = "537.4,347.6,159.4,146.7,28.2"
CASES = [("real-coffee-surface.webp", 1, None), ("real-empty-mug-floor.jpg", 1, None),
         ("real-empty-mug-floor.jpg", 1, MUG_FLOOR_BY_HAND),
         ("render-povray-ring.png", 1, None), ("render-povray-cardioid-wall.png", 1, None),
         ("render-photonmap-ring-multibounce.png", 2, None),
         ("render-photonmap-ring-multibounce.png", 3, None)]


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "caustic_fit", *args],
                          capture_output=True, text=True)


def _strip(text, prefixes):
    """The message without the command's and the photo's names."""
    text = text.strip()
    for p in sorted(prefixes, key=len, reverse=True):
        if text.startswith(p):
            return text[len(p):]
    return text


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "bench_photos")
    args = ap.parse_args()
    if not PHOTOS.is_dir():
        sys.exit(f"bench_photos: {PHOTOS} is not here")
    args.out.mkdir(parents=True, exist_ok=True)
    ridges = {}
    for name, bounces, by_hand in CASES:
        tag = f"{name}-{bounces}" + ("-by-hand" if by_hand else "")
        photo, js = PHOTOS / name, args.out / f"{tag}.json"
        hand = ["--outline", by_hand] if by_hand else []
        prefixes = (f"{photo}: ", f"caustic-fit: failed: {photo}: ", "caustic-fit: ")
        if (name, by_hand) not in ridges:
            r = _cli("ridges", str(photo), "--cavity", "circle:radius=40", *hand, "--json", "-")
            ridges[name, by_hand] = (json.loads(r.stdout) if r.returncode == 0 else None,
                                     r.stderr)
        doc, err = ridges[name, by_hand]
        print(f"{name} (bounces {bounces}" + (f", --outline {by_hand})" if by_hand else ")"))
        if doc:
            o = doc["outline"]
            print(f"  outline centre ({o['center_px'][0]:.1f}, {o['center_px'][1]:.1f}) px, "
                  f"axes ({o['axes_px'][0]:.1f}, {o['axes_px'][1]:.1f}) px, "
                  f"angle {o['angle_deg']:.1f} deg; {len(doc['points_px'])} ridge points")
        else:
            print(f"  ridges: {_strip(err, prefixes)}")
        r = _cli("estimate-source", str(photo), "--cavity", "circle:radius=40", *hand,
                 "--bounces", str(bounces), "--json", str(js),
                 "--overlay", str(args.out / f"{tag}.png"))
        print("  " + _strip(r.stdout if r.returncode == 0 else r.stderr, prefixes), flush=True)
    lum = read_photo(PHOTOS / "real-empty-mug-floor.jpg")
    pts, grad, _ = outline.edge_points(lum)
    hand = parse_outline(MUG_FLOOR_BY_HAND)
    _, cov = outline._support(hand, pts, grad, 1.0)
    cands = outline.ransac_candidates(lum, rounds=30, min_coverage=0.0)
    better = sum(c > cov for _, c in cands)
    print(f"empty mug: the floor by hand ({MUG_FLOOR_BY_HAND}) has edges along "
          f"{100 * cov:.0f}% of its angle; {better} of the {len(cands)} RANSAC candidates "
          f"cover more")


if __name__ == "__main__":
    main()
