"""Ground truth of a rendered photo: the sidecar JSON written beside the image.

It holds every scene and camera parameter, the source's pixel, the outlines of the
caustic plane and of the rim in pixels, and the model's caustic curves of each bounce in
pixels, each point flagged with whether the render really lights it and whether the
camera sees it. The curves come from the envelope model (``caustic_fit.optics.caustic``), for
evaluation only: this module is not part of the renderer, which must stay independent of
the model (``caustic_fit.render`` imports nothing of it).

Which caustic points the render lights (3D geometry; the 2D model draws every point that
a 2D ray touches). Rays of one 2D ray differ by their slope; the one that reaches a
caustic point E after k hits has fallen the whole height of its start over the
horizontal path length l_E = l_1 + L_1 + ... + L_{k-1} + lambda_k. It must meet the wall
below the rim at its first hit (path length l_1) and, from a lamp outside, pass over the
rim where it crosses the footprint curve (l_in). For a lamp at height H:
    l_rim = l_E (1 - D / H) is where that ray is at the rim's height, and
    lit = l_rim < l_1 and (lamp inside or l_in <= l_rim).
For the sun at elevation e (slope g = tan e), with l measured from the rim crossing:
    lit = g l_E >= D and g (l_E - l_1) < D.
"""

import math

import cv2
import jax.numpy as jnp
import numpy as np

from caustic_fit.optics import caustic as model
from caustic_fit.render import Orthographic, Pinhole, WallKernel, camera_matrix

__all__ = ["TRUTH_SAMPLES", "camera_dict", "caustic_truth", "lit_flags", "map_error",
           "outline", "project", "sidecar", "visible_flags"]

TRUTH_SAMPLES = 2048  # first-hit angles of the model's caustics in the sidecar


def caustic_truth(scene, samples=TRUTH_SAMPLES):
    """The model's caustics of bounces 1..N with the lit and visible flags.

    Returns:
        (result, lit, visible): the ``Caustic``; lit (N, M) and visible (N, M) bool.
    """
    result = model.caustics(scene.wall, scene.source, model.theta_grid(samples), scene.bounces,
                           scene.reflectivity)
    return result, lit_flags(scene, result), visible_flags(scene, np.asarray(result.points))


def lit_flags(scene, result):
    """Whether any 3D ray of the render lands on each caustic point (module docstring).

    Arguments:
        scene: the ``Scene``. result: the model's ``Caustic`` for it.

    Returns:
        (N, M) bool; False wherever the model does not draw the point.
    """
    D = scene.wall_height
    hits = np.asarray(result.hits)
    chords = np.asarray(result.chord)
    lam = np.asarray(result.lam)
    drawn = np.asarray(result.drawn)
    N = hits.shape[0]
    kernel = WallKernel.from_wall(scene.wall, dtype=jnp.float64)
    X1 = hits[0]
    if scene.is_parallel:
        frm = float(scene.source.from_angle(scene.wall))
        u = -np.array([math.cos(frm), math.sin(frm)])
        lx, ly = kernel.to_local(X1[:, 0], X1[:, 1])
        ux, uy = kernel.dir_to_local(u[0] + 0 * X1[:, 0], u[1] + 0 * X1[:, 0])
        s_in, _, _, _, _ = kernel.chord(lx, ly, ux, uy)
        ell_1 = -np.asarray(s_in)
    else:
        S = np.asarray(scene.source_xy)
        d = X1 - S
        ell_1 = np.hypot(d[:, 0], d[:, 1])
        gap = float(scene.wall.signed_distance(scene.source.position))
        inside = gap >= -1e-9 * float(scene.wall.mean_radius())
        if not inside:
            lx, ly = kernel.to_local(S[0] + 0 * d[:, 0], S[1] + 0 * d[:, 0])
            safe = np.maximum(ell_1, 1e-300)
            ux, uy = kernel.dir_to_local(d[:, 0] / safe, d[:, 1] / safe)
            s_in, _, hit, _, _ = kernel.chord(lx, ly, ux, uy)
            ell_in = np.where(np.asarray(hit), np.asarray(s_in), np.inf)
    lit = np.zeros_like(drawn)
    before = np.zeros_like(ell_1)  # L_1 + ... + L_{k-1}
    for k in range(N):
        ell_e = ell_1 + before + lam[k]
        if scene.is_parallel:
            g = math.tan(scene.elevation)
            ok = (g * ell_e >= D) & (g * (ell_e - ell_1) < D)
        else:
            ell_rim = ell_e * (1 - D / scene.height)
            ok = ell_rim < ell_1
            if not inside:
                ok &= ell_in <= ell_rim
        lit[k] = drawn[k] & ok
        before = before + chords[k]
    return lit


def visible_flags(scene, points):
    """Whether the camera sees floor points (..., 2): their line of sight clears the rim."""
    cam = scene.camera
    if isinstance(cam, Orthographic):
        return np.ones(points.shape[:-1], bool)
    C = np.asarray(cam.center)
    t = scene.wall_height / C[2]
    P = points + t * (C[:2] - points)  # where the line of sight is at the rim's height
    kernel = WallKernel.from_wall(scene.wall, dtype=jnp.float64)
    return np.asarray(kernel.inside(*kernel.to_local(P[..., 0], P[..., 1])))


def map_error(pmap, scene):
    """Largest px error of a plane map (``photo.plane.PlaneMap``) against the scene's
    camera, over the wall's curve and the curve at half size (the floor)."""
    th = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    xy = np.asarray(scene.wall.point(jnp.asarray(th)), float)
    xy = np.concatenate([xy, 0.5 * xy])
    return float(np.abs(pmap.to_image(xy) - project(scene, xy)).max())


def project(scene, xy, z=0.0):
    """Pixels (..., 2) of points (..., 2) of the horizontal plane at height z (mm)."""
    xy = np.asarray(xy, float)
    X = np.concatenate([xy, np.full(xy.shape[:-1] + (1,), float(z))], -1)
    return np.asarray(scene.camera.project(jnp.asarray(X)))


def outline(scene, z, samples=720):
    """The footprint curve at height z in pixels, and the ellipse fitted to it.

    For a circle or an ellipse seen by an undistorted camera the image is an ellipse and
    the fit is exact (``exact``); otherwise it is the least-squares ellipse of OpenCV.
    """
    theta = np.linspace(-np.pi, np.pi, samples, endpoint=False)
    px = project(scene, np.asarray(scene.wall.point(jnp.asarray(theta))), z)
    (cu, cv), (w, h), angle = cv2.fitEllipse(px.astype(np.float32))
    distorted = isinstance(scene.camera, Pinhole) and bool(np.any(np.asarray(scene.camera.k)))
    exact = type(scene.wall).__name__ in ("Circle", "Ellipse") and not distorted
    return {
        "height_mm": float(z),
        "ellipse": {"center_px": [float(cu), float(cv)], "semi_axes_px": [w / 2, h / 2],
                    "angle_deg": float(angle), "exact": exact},
        "points_px": px[::4].round(4).tolist(),
    }


def _homography(scene, z):
    """3 x 3 map from (x, y, 1) of the plane at height z to (u, v, 1), distortion left out."""
    cam = scene.camera
    if isinstance(cam, Orthographic):
        s, (u0, v0), a = float(cam.scale), np.asarray(cam.center), float(cam.rotation)
        c, sn = math.cos(a), math.sin(a)
        return [[s * c, -s * sn, u0], [-s * sn, -s * c, v0], [0.0, 0.0, 1.0]]
    K, _, R, t = camera_matrix(cam)
    Hm = K @ np.column_stack([R[:, 0], R[:, 1], R[:, 2] * z + t])
    return (Hm / Hm[2, 2]).tolist()


def camera_dict(scene):
    """The camera's parameters: the scene's table, OpenCV intrinsics and pose, homographies."""
    cam = scene.camera
    out = dict(scene.tables["camera"])
    out["plane_homography"] = _homography(scene, 0.0)
    out["rim_homography"] = _homography(scene, scene.wall_height)
    if isinstance(cam, Pinhole):
        K, dist, R, t = camera_matrix(cam)
        rvec, _ = cv2.Rodrigues(R)
        out.update(K=K.tolist(), dist=dist.tolist(), rvec=rvec.ravel().tolist(), tvec=t.tolist(),
                   position_mm=np.asarray(cam.center).tolist())
    return out


def sidecar(scene, result, image=None, samples=TRUTH_SAMPLES):
    """The sidecar document of a render (see ``model/scenes/README.md``).

    Arguments:
        scene: the ``Scene`` rendered. result: its ``render.Render``. image: the photo's
        file name, recorded as is.
    """
    cam = scene.camera
    doc = {"image": image, "width": cam.width, "height": cam.height,
           "scene": {k: v for k, v in scene.tables.items() if k != "camera"},
           "camera": camera_dict(scene)}
    source = dict(scene.tables["source"])
    if not scene.is_parallel:
        source["pixel"] = project(scene, scene.source_xy).tolist()
        lamp = np.array([*scene.source_xy, scene.height])
        in_front = isinstance(cam, Orthographic) or float(
            (lamp - np.asarray(cam.center)) @ np.asarray(cam.rotation)[:, 2]) > 0
        source["lamp_pixel"] = (np.asarray(cam.project(jnp.asarray(lamp))).tolist()
                                if in_front else None)
    doc["source"] = source
    doc["outline"] = {"plane": outline(scene, 0.0), "rim": outline(scene, scene.wall_height)}
    bounces = []
    if scene.bounces > 0:
        res, lit, visible = caustic_truth(scene, samples)
        theta1 = np.asarray(res.theta1)
        pts = np.asarray(res.points)
        px = project(scene, pts)
        for k, segments in enumerate(model.drawn_segments(res), start=1):
            segs = []
            for t, _ in segments:
                idx = np.searchsorted(theta1, t)
                segs.append({
                    "theta1": t.tolist(),
                    "points_mm": pts[k - 1, idx].tolist(),
                    "points_px": px[k - 1, idx].tolist(),
                    "lit": lit[k - 1, idx].tolist(),
                    "visible": visible[k - 1, idx].tolist(),
                })
            bounces.append({"n": k, "intensity": scene.reflectivity ** k, "segments": segs})
    doc["caustics"] = bounces
    doc["glints_px"] = (np.asarray(cam.project(jnp.asarray(result.glints))).tolist()
                        if len(result.glints) else [])
    doc["render"] = {
        "rays": result.rays, "seed": result.seed, "seconds": result.seconds,
        "rays_per_s": result.rays / max(result.seconds, 1e-9),
        "flux_per_order": [float(f) for f in result.flux_per_order],
        "flux_unit": "E_ref * mm^2 (E_ref: direct irradiance of the plane at the centre)",
    }
    doc["frames"] = ("cavity frame: mm, x along +u, y along -v, angles CCW from +x; pixels: "
                     "u right, v down, centres at integers")
    return doc
