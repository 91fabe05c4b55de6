"""Benchmark: a 12-megapixel photo from file to ridge points (read, outline, ridges).

Renders a top-down 4000 x 3000 px scene once into a temporary folder (PNG, 8-bit), then
times ``caustic-fit ridges``' work in-process: decode + linear luminance, outline search
and refinement, Hessian ridges and profile fits. Prints each stage and the total; the
target is <= 1.5 s on the 2-core machine.
"""

import tempfile
import time
from pathlib import Path

import numpy as np

from caustic_fit import imageio, io, outline, render, ridges


def main():
    data = {
        "cavity": {"kind": "circle", "radius": 40.0},
        "source": {"kind": "point", "x": 12.0, "y": 6.0, "height": 30.0},
        "optics": {"reflectivity": 0.9, "bounces": 2}, "scene": {"wall_height": 70.0},
        "camera": {"kind": "orthographic", "width": 4000, "height": 3000, "px_per_mm": 30.0},
        "sensor": {"psf_sigma_px": 1.5, "bit_depth": 8},
        "render": {"rays": 40_000_000, "seed": 1}}
    scene = render.parse_scene(data)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "big.png"
        render.write_image(path, render.render(scene).image, scene)
        wall = io.wall_from_spec("circle:radius=40")
        for rep in range(2):
            t0 = time.perf_counter()
            lum = imageio.read_photo(path, gamma=2.2)
            t1 = time.perf_counter()
            e = outline.find_outline(lum)
            t2 = time.perf_counter()
            mask = e.mask(lum.shape, ridges.wall_band_px(e))
            r = ridges.extract_ridges(lum, mask)
            t3 = time.perf_counter()
            print(f"run {rep}: read {t1 - t0:.3f} s, outline {t2 - t1:.3f} s, ridges {t3 - t2:.3f} s, "
                  f"total {t3 - t0:.3f} s for {lum.shape[1]} x {lum.shape[0]} px "
                  f"({lum.size / 1e6:.1f} MP), {len(r)} points (target <= 1.5 s)")


if __name__ == "__main__":
    main()
