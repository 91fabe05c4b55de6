"""Pictures drawn on photos: the ridges found, and the fitted caustics over the photo.

Each writes a PNG atomically (``files.write_png``); the matplotlib figures of the model
alone are in ``caustic_fit.plot``.
"""

import math

import cv2
import jax.numpy as jnp
import numpy as np

from caustic_fit.files import write_png
from caustic_fit.optics.caustic import caustics, theta_grid
from caustic_fit.photo.ridges import wall_band_px
from caustic_fit.pipeline.estimate import data_frame_px, px_per_unit

__all__ = ["BOUNCE_COLORS", "display_image", "draw_fit", "draw_ridges"]

BOUNCE_COLORS = ((0, 165, 255), (255, 0, 255), (255, 255, 0), (0, 255, 255), (255, 128, 0))
# BGR: the wall's foot as an oblique view's plane map draws it (the rectified outline)
RECTIFIED_COLOR = (60, 200, 60)


def display_image(lum):
    """A linear luminance image as 8-bit BGR for overlays: the 99.7th percentile to white,
    display gamma 2.2."""
    top = max(float(np.percentile(lum, 99.7)), 1e-6)
    g = (np.clip(lum / top, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)
    return cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)


def draw_ridges(path, lum, ellipse, r):
    """Write a PNG of the photo (display gamma) with the outline (cyan), the wall band
    (blue) and the ridge polylines (red, green dots at the points)."""
    im = display_image(lum)
    S = 4  # fixed-point shift: subpixel drawing
    box = ((ellipse.center[0], ellipse.center[1]), (2 * ellipse.axes[0], 2 * ellipse.axes[1]),
           ellipse.angle_deg)
    cv2.ellipse(im, box, (255, 255, 0), 1, cv2.LINE_AA)
    band = wall_band_px(ellipse)
    cv2.ellipse(im, (box[0], (box[1][0] - 2 * band, box[1][1] - 2 * band), box[2]),
                (255, 80, 0), 1, cv2.LINE_AA)
    for ln in r.polylines:
        pts = np.round(r.points[ln] * (1 << S)).astype(np.int32)
        cv2.polylines(im, [pts], False, (0, 0, 255), 1, cv2.LINE_AA, S)
    write_png(path, im)


def _runs(px, ok):
    """The runs of consecutive True samples of one curve, as int32 point arrays (x16)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    return [np.round(px[i0:i1] * 16).astype(np.int32) for i0, i1 in zip(edges[::2], edges[1::2])
            if i1 - i0 >= 2]


def draw_fit(path, pf, samples=2000):
    """Write the overlay PNG: the photo, the outline (grey), in an oblique view the wall's
    foot through the plane map (green, ``RECTIFIED_COLOR``), the fitted caustics per bounce
    (orange, magenta, cyan, ...), the ridge points coloured by residual (green at 0, red
    at 3 noise widths and beyond) and the source (a cross, or an arrow toward it from the
    centre when it lies outside the picture or the light is parallel)."""
    im = display_image(pf.lum)
    e = pf.outline
    cv2.ellipse(im, ((e.center[0], e.center[1]), (2 * e.axes[0], 2 * e.axes[1]), e.angle_deg),
                (160, 160, 160), 1, cv2.LINE_AA)
    if pf.plane_map.perspective is not None:
        # seen at a tilt: the wall's foot through the plane map, the frame the caustics
        # are drawn in (where it leaves the floor's edge, the map is off)
        th = jnp.linspace(-jnp.pi, jnp.pi, 720, endpoint=False)
        foot = pf.plane_map.to_image(np.asarray(pf.wall.point(th), float))
        cv2.polylines(im, [np.round(foot * 16).astype(np.int32)], True, RECTIFIED_COLOR, 1,
                      cv2.LINE_AA, 4)
    params, problem = pf.fit.params, pf.fit.problem
    model = caustics(pf.wall, params.source(pf.wall), jnp.asarray(theta_grid(samples)), pf.bounces)
    px = data_frame_px(params, problem, pf.plane_map, np.asarray(model.points))
    drawn = np.asarray(model.drawn)
    for k in range(px.shape[0]):
        color = BOUNCE_COLORS[k % len(BOUNCE_COLORS)]
        cv2.polylines(im, _runs(px[k], drawn[k]), False, color, 1, cv2.LINE_AA, 4)
    noise = max(pf.fit.noise * px_per_unit(pf.plane_map), 1e-6)
    pts = pf.plane_map.to_image(pf.points)
    t = np.clip(np.abs(pf.residual_px) / (3 * noise), 0, 1)
    for (u, v), w in zip(pts, t):
        cv2.circle(im, (int(round(u * 16)), int(round(v * 16))), 16,
                   (0, int(255 * (1 - w)), int(255 * w)),
                   -1, cv2.LINE_AA, 4)
    h, w_ = im.shape[:2]
    centre = np.asarray(e.center)
    src_px = pf.doc["source_px"]
    if src_px is not None and 0 <= src_px[0] < w_ and 0 <= src_px[1] < h:
        u, v = (int(round(c)) for c in src_px)
        cv2.drawMarker(im, (u, v), (0, 0, 255), cv2.MARKER_CROSS, 21, 2)
    else:
        a = math.radians(pf.doc["source"]["from_deg"])
        d = np.array([math.cos(a), -math.sin(a)])  # the cavity's y is up in the picture
        tip = centre + d * 1.15 * e.axes[0]
        tail = centre + d * 0.75 * e.axes[0]
        cv2.arrowedLine(im, tuple(int(round(c)) for c in tip), tuple(int(round(c)) for c in tail),
                        (0, 0, 255), 2, cv2.LINE_AA, tipLength=0.25)
    write_png(path, im)
