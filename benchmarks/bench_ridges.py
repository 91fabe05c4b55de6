"""Benchmark: a photo from file to ridge points (read, outline, ridges), 12 MP and 800 px;
then the ridge points' accuracy on the renders of tests/test_ridges.py (issue 4).

Renders two top-down scenes once into a temporary folder (PNG, 8-bit): 4000 x 3000 px and
800 x 800 px. Then times ``caustic-fit ridges``' work in-process, twice each: decode +
linear luminance, outline search and refinement, Hessian ridges and profile fits. Prints
each stage and the total; the targets on the 2-core machine are <= 1.5 s for 12 MP and
well under 1 s for 800 x 800 px (the whole estimate-source pipeline must fit in 3 s).

Accuracy: the 400 x 400 px test scene (circle, lamp inside, two bounces, noise about 1%)
at PSF sigma 0.8, 1.2 and 2 px, with and without the bias correction, against the true
caustics of the render's sidecar (tests/synthetic/ridges_roundtrip.py). Targets: median
<= 0.2 px and 90th percentile <= 0.5 px (points > 5 px from cusps and crossings), >= 80%
of all points within 3 px, the first bounce covered along >= 70% of its length.
"""

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests' helpers

import caustic_fit
from caustic_fit import render
from caustic_fit.photo import image as imageio
from caustic_fit.photo import outline, ridges

caustic_fit.configure()  # float64, one CPU device per core, the compile cache

SCENES = {  # name: (width, height, px_per_mm, rays, target)
    "12 MP": (4000, 3000, 30.0, 40_000_000, "<= 1.5 s"),
    "800 px": (800, 800, 9.0, 16_000_000, "well under 1 s"),
}


def scene(width, height, px_per_mm, rays):
    return render.parse_scene({
        "cavity": {"kind": "circle", "radius": 40.0},
        "source": {"kind": "point", "x": 12.0, "y": 6.0, "height": 30.0},
        "optics": {"reflectivity": 0.9, "bounces": 2}, "scene": {"wall_height": 70.0},
        "camera": {"kind": "orthographic", "width": width, "height": height,
                   "px_per_mm": px_per_mm},
        "sensor": {"psf_sigma_px": 1.5, "bit_depth": 8},
        "render": {"rays": rays, "seed": 1}})


def main():
    with tempfile.TemporaryDirectory() as tmp:
        for name, (width, height, px_per_mm, rays, target) in SCENES.items():
            sc = scene(width, height, px_per_mm, rays)
            path = Path(tmp) / f"{width}x{height}.png"
            render.write_image(path, render.render(sc).image, sc)
            for rep in range(2):
                t0 = time.perf_counter()
                lum = imageio.read_photo(path, gamma=2.2)
                t1 = time.perf_counter()
                e = outline.find_outline(lum)
                t2 = time.perf_counter()
                mask = e.mask(lum.shape, ridges.wall_band_px(e))
                r = ridges.extract_ridges(lum, mask)
                t3 = time.perf_counter()
                print(f"{name} run {rep}: read {t1 - t0:.3f} s, outline {t2 - t1:.3f} s, "
                      f"ridges {t3 - t2:.3f} s, total {t3 - t0:.3f} s for {lum.shape[1]} x "
                      f"{lum.shape[0]} px ({lum.size / 1e6:.1f} MP), {len(r)} points "
                      f"(target {target})")



def accuracy():
    from caustic_fit.photo.outline import ImageEllipse
    from tests.synthetic.ridges_roundtrip import evaluate, summary
    from tests.test_ridges import scene_render

    for psf in (0.8, 1.2, 2.0):
        lum, doc = scene_render(psf)
        t = doc["outline"]["plane"]["ellipse"]
        e = ImageEllipse.make(t["center_px"], t["semi_axes_px"], t["angle_deg"])
        band = ridges.wall_band_px(e)
        mask = e.mask(lum.shape, band)
        for cb in (True, False):
            s = summary(evaluate(ridges.extract_ridges(lum, mask, correct_bias=cb).points,
                                 doc, band))
            print(f"PSF {psf} px, bias correction {'on ' if cb else 'off'}: {s['n']} points, "
                  f"median {s['median']:.3f} px, p90 {s['p90']:.3f} px ({s['n_clean']} clean), "
                  f"within 3 px {100 * s['within3']:.1f}%, first-bounce coverage "
                  f"{100 * s['coverage']:.1f}%")


if __name__ == "__main__":
    main()
    accuracy()
