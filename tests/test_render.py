"""Tests of the renderer (caustic_fit/render/) and of its sidecar (caustic_fit/truth.py).

The references are independent of the renderer: the model's walls (their own exits and
signed distances), OpenCV's projection, closed forms for the flux of a centred lamp and
for the sun's directly lit area, the rim's shadow computed from the rim and the source
alone, and the model's caustic curves (the envelope code, which the renderer never uses).
"""

import ast
import math
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

import caustic_fit
from caustic_fit import cli, render, specs, truth
from tests.synthetic.ridges import ridge_offsets

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "model" / "scenes"


def make_scene(cavity, source, D=70.0, bounces=2, reflectivity=1.0, camera=None, sensor=None,
               extras=None, rays=1 << 20, seed=0):
    """A scene dict -> Scene, with a clean sensor (no noise, gamma 1, 16-bit) by default."""
    data = {
        "cavity": cavity, "source": source,
        "optics": {"reflectivity": reflectivity, "bounces": bounces},
        "scene": {"wall_height": D},
        "camera": camera or {"kind": "orthographic", "width": 360, "height": 360,
                             "px_per_mm": 4.0},
        "sensor": dict({"psf_sigma_px": 0.6, "full_well": 0.0, "read_noise": 0.0, "gamma": 1.0,
                        "bit_depth": 16, "exposure": 0.05}, **(sensor or {})),
        "extras": dict({"vignetting": 0.0, "glint": 0.0, "ambient": 0.0, "table_texture": 0.0},
                       **(extras or {})),
        "render": {"rays": rays, "seed": seed},
    }
    return render.parse_scene(data)


CIRCLE = {"kind": "circle", "radius": 40.0}


def footprint_gap(cavity, p):
    """Closed-form inside test of a circle or an ellipse at the origin (a reference that
    shares nothing with the renderer): > 0 inside; for the circle the signed distance,
    for the ellipse (gauge - 1) times the minor semi-axis, which is at most the distance."""
    p = np.asarray(p, float)
    if cavity["kind"] == "circle":
        return cavity["radius"] - np.hypot(p[..., 0], p[..., 1])
    a, b = cavity["a"], cavity["b"]
    t = math.radians(cavity.get("angle_deg", 0.0))
    x = p[..., 0] * math.cos(t) + p[..., 1] * math.sin(t)
    y = -p[..., 0] * math.sin(t) + p[..., 1] * math.cos(t)
    return (1 - np.hypot(x / a, y / b)) * min(a, b)


# ---------------------------------------------------------------------------------------
# Geometry kernels and cameras against independent code
# ---------------------------------------------------------------------------------------

WALLS = [
    "circle:radius=40,cx=3,cy=-2",
    "ellipse:a=45,b=30,angle_deg=25,cx=2",
    "fourier:r0=40,c2=2,s3=-1.2,c4=0.5,cx=1,cy=2,rotation_deg=30",
]


@pytest.mark.parametrize("spec", WALLS)
def test_kernel_exits_match_the_model_walls(spec):
    """The renderer's float64 exits agree with the model's ``exit`` to 1e-9 mm, and its
    chords end on the wall (signed distance < 1e-9 mm), for starts inside and on the wall."""
    wall = specs.wall_from_spec(spec)
    k = render.WallKernel.from_wall(wall, dtype=jnp.float64)
    rng = np.random.default_rng(0)
    n = 4000
    th = rng.uniform(-np.pi, np.pi, n)
    c = np.asarray(wall.pose.center)
    on = np.asarray(wall.point(jnp.asarray(th)))
    starts = {"inside": c + (on - c) * rng.uniform(0, 0.99, (n, 1)), "wall": on}
    a = rng.uniform(-np.pi, np.pi, n)
    u_any = np.stack([np.cos(a), np.sin(a)], -1)
    b = th + np.pi + rng.uniform(-1.5, 1.5, n)  # inward from the wall
    u_in = np.stack([np.cos(b), np.sin(b)], -1)
    for where, p in starts.items():
        u = u_any if where == "inside" else u_in
        _, s_ref = (np.asarray(v) for v in wall.exit(jnp.asarray(p), jnp.asarray(u)))
        lx, ly = k.to_local(p[:, 0], p[:, 1])
        ux, uy = k.dir_to_local(u[:, 0], u[:, 1])
        s, nx, ny = (np.asarray(v) for v in k.exit(lx, ly, ux, uy))
        assert np.max(np.abs(s - s_ref)) < 1e-9, where
        hit = p + s[:, None] * u
        normal = np.stack([np.asarray(v) for v in k.dir_to_world(nx, ny)], -1)
        theta = np.arctan2(normal[:, 1], normal[:, 0])
        assert np.max(np.abs(np.asarray(wall.point(jnp.asarray(theta))) - hit)) < 1e-9
    # chords of lines from outside: both ends on the wall
    q = c + (on - c) * 1.6
    lx, ly = k.to_local(q[:, 0], q[:, 1])
    ux, uy = k.dir_to_local(u_in[:, 0], u_in[:, 1])
    s_in, s_out, hit, _, _ = (np.asarray(v) for v in k.chord(lx, ly, ux, uy))
    assert 0.2 < hit.mean() < 0.9
    for s in (s_in, s_out):
        ends = q[hit] + s[hit, None] * u_in[hit]
        assert np.max(np.abs(np.asarray(wall.signed_distance(jnp.asarray(ends))))) < 1e-9
    # lines that miss: no point of them is inside (checked on a fine grid of the line)
    miss = np.flatnonzero(~hit)[:50]
    t = np.linspace(-150, 150, 301)
    pts = q[miss, None, :] + t[None, :, None] * u_in[miss, None, :]
    sd = np.asarray(wall.signed_distance(jnp.asarray(pts.reshape(-1, 2))))
    assert sd.max() < 0.5  # the grid step is 1 mm: a chord would show as sd > 0.5


def test_float32_kernels_are_accurate_to_a_thousandth_of_a_pixel():
    """The tracer runs in float32: its exits stay within 2e-3 mm (< 0.02 px at 8 px/mm)."""
    wall = specs.wall_from_spec(WALLS[2])
    k32 = render.WallKernel.from_wall(wall)
    k64 = render.WallKernel.from_wall(wall, dtype=jnp.float64)
    rng = np.random.default_rng(1)
    th = rng.uniform(-np.pi, np.pi, 5000)
    p = np.asarray(wall.point(jnp.asarray(th)))
    b = th + np.pi + rng.uniform(-1.5, 1.5, 5000)
    u = np.stack([np.cos(b), np.sin(b)], -1)
    s64 = np.asarray(k64.exit(*k64.to_local(p[:, 0], p[:, 1]), *k64.dir_to_local(u[:, 0], u[:, 1]))[0])
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    s32 = np.asarray(k32.exit(*k32.to_local(f(p[:, 0]), f(p[:, 1])),
                              *k32.dir_to_local(f(u[:, 0]), f(u[:, 1])))[0])
    assert np.max(np.abs(s32 - s64)) < 2e-3


def test_pinhole_camera_matches_opencv_and_inverts():
    """``project`` equals cv2.projectPoints with the sidecar's K, dist, rvec, tvec; the pixel
    rays pass through the points they came from (the undistortion inverts the distortion)."""
    scene = make_scene(CIRCLE, {"kind": "point", "x": -100.0, "y": 60.0, "height": 170.0},
                       D=50.0, camera={"kind": "pinhole", "width": 800, "height": 600,
                                       "focal_px": 700.0, "distance": 260.0, "tilt_deg": 42.0,
                                       "azimuth_deg": -60.0, "roll_deg": 3.0, "k1": -0.12,
                                       "k2": 0.02, "target": [0.0, 0.0, 15.0]})
    cam = scene.camera
    K, dist, R, t = render.camera_matrix(cam)
    rng = np.random.default_rng(2)
    X = np.column_stack([rng.uniform(-45, 45, (500, 2)), rng.uniform(0, 50, 500)])
    uv = np.asarray(cam.project(jnp.asarray(X)))
    ref, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, dist)
    assert np.max(np.abs(uv - ref[:, 0])) < 1e-6
    origin, d = (np.asarray(a) for a in cam.pixel_rays(jnp.asarray(uv)))
    v = X - origin
    miss = np.linalg.norm(v - np.sum(v * d, -1, keepdims=True) * d, axis=-1)
    assert np.max(miss) < 1e-6
    # the camera looks down at the target, tilted by 42 degrees from the vertical
    axis = np.asarray(cam.rotation)[:, 2]
    assert math.degrees(math.acos(-axis[2])) == pytest.approx(42.0)


def test_orthographic_camera_convention():
    """x along +u, y along -v (DESIGN.md), scale and offset as given."""
    scene = make_scene(CIRCLE, {"kind": "point", "x": 1.0, "y": 2.0, "height": 30.0},
                       camera={"kind": "orthographic", "width": 100, "height": 80,
                               "px_per_mm": 2.0, "center_px": [40.0, 30.0]})
    uv = np.asarray(scene.camera.project(jnp.asarray([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 9.0]])))
    np.testing.assert_allclose(uv, [[42, 30], [40, 28], [40, 30]], atol=1e-12)


# ---------------------------------------------------------------------------------------
# Acceptance: the brightest ridge lies on the lit side of the model's caustic, within 1 px
# ---------------------------------------------------------------------------------------

RIDGE_CASES = {
    # name: (cavity, source, D, bounces, rays)
    "circle": (CIRCLE, {"kind": "point", "x": 12.0, "y": 6.0, "height": 30.0}, 70.0, 2, 16e6),
    "ellipse": ({"kind": "ellipse", "a": 44.0, "b": 32.0, "angle_deg": 20.0},
                {"kind": "point", "x": 8.0, "y": -6.0, "height": 30.0}, 70.0, 2, 16e6),
    "fourier": ({"kind": "fourier", "r0": 40.0, "c2": 2.0, "s3": -1.0},
                {"kind": "point", "x": 6.0, "y": 9.0, "height": 30.0}, 70.0, 1, 8e6),
    "sun": (CIRCLE, {"kind": "parallel", "from_deg": 200.0, "elevation_deg": 40.0}, 45.0, 2, 8e6),
}
SLOW_RIDGE_CASES = {
    "fourier-2": ({"kind": "fourier", "r0": 40.0, "c2": 2.0, "s3": -1.0},
                  {"kind": "point", "x": 6.0, "y": 9.0, "height": 30.0}, 70.0, 2, 32e6),
    "outside-lamp": (CIRCLE, {"kind": "point", "x": -110.0, "y": 40.0, "height": 160.0},
                     70.0, 2, 32e6),
}

# Why these thresholds: the Monte Carlo splat is a tent of 1 px and the PSF a Gaussian of
# 0.6 px, so a fold caustic (intensity ~ 1/sqrt(distance) on its lit side) peaks on the lit
# side at 0.56 sigma_eff = 0.41 px (sigma_eff^2 = 0.6^2 + 1/6), and the peak must be found
# in [0, 1] px. Points are left out where the 1D fold picture does not hold: within 4 px of
# the wall outline (the floor ends there), within 4 px of another caustic or of another
# branch of the same one (crossings, cusps), and where the curve is nearly straight (radius
# of curvature > 3000 px: no lit side to speak of).
EXCLUDE_PX = 4.0


def ridge_pass_fraction(scene, image, samples=4096):
    """Per bounce: (pass fraction by length, eligible fraction of the lit drawn length)."""
    res, lit, visible = truth.caustic_truth(scene, samples)
    pts = truth.project(scene, np.asarray(res.points))
    drawn = np.asarray(res.drawn)
    keep = drawn & lit & visible
    wall_px = truth.project(scene, np.asarray(scene.wall.point(jnp.linspace(-np.pi, np.pi, 4000))))
    wall_tree = cKDTree(wall_px)
    every = np.concatenate([pts[j, keep[j]] for j in range(scene.bounces)])
    tree = cKDTree(every)
    out = []
    segments = caustic_fit.drawn_segments(res)
    for k in range(scene.bounces):
        total = eligible = good = 0.0
        for theta, _ in segments[k]:
            idx = np.searchsorted(np.asarray(res.theta1), theta)
            p = pts[k, idx]
            off, edge, arc, radius = ridge_offsets(image, p)
            along = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
            for i in range(1, len(p) - 1):
                if not keep[k, idx[i]]:
                    continue
                total += arc[i]
                if wall_tree.query(p[i])[0] < EXCLUDE_PX or radius[i] > 3000:
                    continue
                near = every[tree.query_ball_point(p[i], EXCLUDE_PX)]
                own = p[np.abs(along - along[i]) < 1.5 * EXCLUDE_PX]
                if len(near) and cKDTree(own).query(near)[0].max() > 1e-6:
                    continue
                eligible += arc[i]
                good += arc[i] * (not edge[i] and 0.0 <= off[i] <= 1.0)
        out.append((good / max(eligible, 1e-9), eligible / max(total, 1e-9)))
    return out


def _check_ridges(name, cases):
    cavity, source, D, bounces, rays = cases[name]
    scene = make_scene(cavity, source, D=D, bounces=bounces, rays=int(rays), seed=3)
    result = render.render(scene)
    assert (result.image == 65535).mean() < 1e-3  # no saturation to flatten the ridges
    for k, (good, eligible) in enumerate(ridge_pass_fraction(scene, result.image.astype(float)), 1):
        print(f"{name} bounce {k}: ridge within [0, 1] px on the lit side along {good:.1%} "
              f"of {eligible:.0%} of the lit drawn length")
        assert eligible > 0.4
        assert good >= 0.9


@pytest.mark.parametrize("name", list(RIDGE_CASES))
def test_brightest_ridge_lies_on_the_lit_side_within_one_pixel(name):
    _check_ridges(name, RIDGE_CASES)


def skip_unless_slow_selected(request):
    """Slow tests run only under ``-m slow`` (nothing else deselects them by default)."""
    if "slow" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("slow: run with -m slow")


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SLOW_RIDGE_CASES))
def test_brightest_ridge_slow_cases(name, request):
    skip_unless_slow_selected(request)
    _check_ridges(name, SLOW_RIDGE_CASES)


# ---------------------------------------------------------------------------------------
# Acceptance: flux per bounce order
# ---------------------------------------------------------------------------------------


def _flux_per_order(photons, bounces):
    return np.array([photons["weight"][photons["order"] == k].sum() for k in range(bounces + 1)])


def test_flux_per_order_scales_as_r_to_the_k():
    """Same seed, r = 1 and r = 0.6: flux after exactly k hits agrees with r^k within 1%."""
    src = {"kind": "point", "x": 12.0, "y": 6.0, "height": 30.0}
    one = make_scene(CIRCLE, src, bounces=4, reflectivity=1.0)
    low = one.replace(reflectivity=0.6)
    f1 = _flux_per_order(render.trace_photons(one, rays=1 << 20, seed=5), 4)
    f6 = _flux_per_order(render.trace_photons(low, rays=1 << 20, seed=5), 4)
    ratio = f6 / f1 / 0.6 ** np.arange(5)
    print("flux ratio / r^k per order:", ratio)
    assert np.all(f1 > 0)
    np.testing.assert_allclose(ratio, 1.0, rtol=0.01)
    # and the render's own per-order totals (splatted path) agree with the photons
    _, per_order, _ = render.trace_floor(low.replace(rays=1 << 20, seed=5))
    np.testing.assert_allclose(per_order, f6, rtol=1e-4)


def test_flux_per_order_of_a_centred_lamp_matches_the_closed_form():
    """A lamp at the centre of a circle: a ray at angle alpha from the vertical lands at
    horizontal distance H tan(alpha), after k hits if that is in [(2k-1) R, (2k+1) R); the
    flux of order k is I0 * 2 pi (cos alpha_a - cos alpha_b) r^k with I0 = H^2 (E_ref = 1).
    Tolerance: 5 binomial standard deviations of the Monte Carlo estimate."""
    R, H, r, N, rays = 40.0, 30.0, 0.8, 3, 1 << 21
    scene = make_scene(CIRCLE, {"kind": "point", "x": 0.0, "y": 0.0, "height": H}, bounces=N,
                       reflectivity=r)
    flux = _flux_per_order(render.trace_photons(scene, rays=rays, seed=1), N)
    edges = [0.0] + [(2 * k + 1) * R for k in range(N + 1)]
    cos = H / np.hypot(H, edges)
    for k in range(N + 1):
        p = (cos[k] - cos[k + 1])  # fraction of the lower hemisphere
        expected = H**2 * 2 * np.pi * p * r**k
        sigma = expected * math.sqrt((1 - p) / (p * rays))
        print(f"order {k}: {flux[k]:.2f} vs {expected:.2f} (sigma {sigma:.3f})")
        assert abs(flux[k] - expected) < 5 * sigma


def test_sun_flux_matches_the_opening_and_the_directly_lit_lens():
    """Parallel light: the flux through the opening is E * pi R^2 (all of it lands when no
    ray needs more than N hits), and the direct part is the area of the floor seen through
    the rim, the lens of two circles of radius R at distance D cot(e) (closed form)."""
    R, D, e = 40.0, 30.0, 55.0
    scene = make_scene(CIRCLE, {"kind": "parallel", "from_deg": 30.0, "elevation_deg": e}, D=D,
                       bounces=6)
    rays = 1 << 21
    flux = _flux_per_order(render.trace_photons(scene, rays=rays, seed=2), 6)
    p_in = math.pi / 4  # the opening's share of its bounding square
    sigma = math.pi * R**2 * math.sqrt((1 - p_in) / (p_in * rays))
    assert abs(flux.sum() - math.pi * R**2) < 5 * sigma
    delta = D / math.tan(math.radians(e))
    lens = 2 * R**2 * math.acos(delta / (2 * R)) - delta / 2 * math.sqrt(4 * R**2 - delta**2)
    p0 = lens / (4 * R**2)
    sigma0 = lens * math.sqrt((1 - p0) / (p0 * rays))
    print(f"direct {flux[0]:.1f} vs lens {lens:.1f}; total {flux.sum():.1f} vs {math.pi * R**2:.1f}")
    assert abs(flux[0] - lens) < 5 * sigma0


# ---------------------------------------------------------------------------------------
# Acceptance: a lamp outside the wall; nothing lands in the rim's shadow
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("cavity", [CIRCLE, {"kind": "ellipse", "a": 45.0, "b": 32.0,
                                              "angle_deg": 30.0}])
def test_no_direct_light_in_the_rims_shadow(cavity):
    """A floor point q is in the rim's shadow iff its segment to the lamp S (height H) is
    outside the footprint where it reaches the rim's height D: q + (D/H)(S - q) outside
    (a closed-form inside test, not the renderer's code). No direct photon lands in
    the shadow; every cell well inside the lit part receives some."""
    S, H, D = np.array([-110.0, 40.0]), 160.0, 70.0
    scene = make_scene(cavity, {"kind": "point", "x": S[0], "y": S[1], "height": H}, D=D,
                       bounces=2)
    ph = render.trace_photons(scene, rays=1 << 21, seed=4)
    direct = ph["order"] == 0
    q = np.column_stack([ph["x"][direct], ph["y"][direct]])
    sd = footprint_gap(cavity, q + (D / H) * (S - q))
    assert direct.sum() > 10000
    assert sd.min() > -2e-3  # float32 geometry: 2 micrometres
    # the lit region is filled: a grid of floor points lit with a margin of 0.5 mm
    g = np.linspace(-50, 50, 201)
    grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    inside = footprint_gap(cavity, grid) > 0.5
    lit = footprint_gap(cavity, grid + (D / H) * (S - grid)) > 0.5
    cells = {tuple(c) for c in np.floor(q / 0.5).astype(int)}
    want = np.floor(grid[inside & lit] / 0.5).astype(int)
    filled = np.mean([tuple(c) in cells for c in want])
    assert inside.sum() > (~lit & inside).sum() > 100  # there is a shadow, and a lit part
    assert filled == 1.0
    # reflected light does land in the shadow (the caustic lies there): a real 3D effect
    refl = ph["order"] >= 1
    qr = np.column_stack([ph["x"][refl], ph["y"][refl]])
    sdr = footprint_gap(cavity, qr + (D / H) * (S - qr))
    assert np.mean(sdr < -1) > 0.01


def test_shadow_in_the_image_is_dark_for_a_black_wall():
    """With r = 0 and no ambient light, every floor pixel 3.5 px inside the rim's shadow is
    exactly 0 in the noise-free image (tent splat 1 px, PSF 0.6 px: its kernel reaches
    2.4 px)."""
    S, H, D = np.array([-110.0, 40.0]), 160.0, 70.0
    scene = make_scene(CIRCLE, {"kind": "point", "x": S[0], "y": S[1], "height": H}, D=D,
                       bounces=1, reflectivity=0.0, rays=1 << 21)
    result = render.render(scene)
    cam = scene.camera
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    s = float(cam.scale)
    xy = np.column_stack([(u.ravel() - cam.center[0]) / s, -(v.ravel() - cam.center[1]) / s])
    inside = footprint_gap(CIRCLE, xy) > 3.5 / s
    shadow = footprint_gap(CIRCLE, xy + (D / H) * (S - xy)) < -3.5 / s
    img = result.image.ravel()
    assert (inside & shadow).sum() > 1000
    assert img[inside & shadow].max() == 0
    assert np.median(img[inside & ~shadow]) > 100


# ---------------------------------------------------------------------------------------
# Acceptance: the renderer imports nothing from the envelope code
# ---------------------------------------------------------------------------------------


def _imports(path):
    names = set()
    for node in ast.walk(ast.parse(Path(path).read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            names |= {mod} | {f"{mod}.{a.name}" for a in node.names}
    return names


def _module_file(package, name):
    """The source file of module ``name`` (``caustic_fit.a.b``), or None."""
    path = package.joinpath(*name.split(".")[1:])
    if path.with_suffix(".py").is_file():
        return path.with_suffix(".py")
    return path / "__init__.py" if (path / "__init__.py").is_file() else None


def test_renderer_imports_nothing_from_the_envelope_code():
    """Every module of caustic_fit.render, and every caustic_fit module they import
    (transitively), never imports caustic_fit.optics.caustic nor caustic_fit.truth (the
    sidecar, which the command adds)."""
    package = ROOT / "caustic_fit"
    seen = set()
    todo = [f"caustic_fit.render.{p.stem}" for p in (package / "render").glob("*.py")]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        path = _module_file(package, mod)
        for name in _imports(path):
            if name.split(".")[0] != "caustic_fit" or name == "caustic_fit":
                continue
            assert not name.startswith("caustic_fit.optics.caustic"), (
                f"{mod} imports the envelope code ({name})")
            assert not name.startswith("caustic_fit.truth"), f"{mod} imports the truth ({name})"
            if _module_file(package, name) is not None:
                todo.append(name)
        text = path.read_text()
        assert "import_module" not in text and "__import__" not in text
    assert "caustic_fit.optics.wall" in seen


def test_forward_model_runs_with_the_envelope_code_disabled(monkeypatch):
    """Every function of caustic_fit.caustic raises; the render still works."""
    import caustic_fit.optics.caustic as model

    def boom(*a, **k):
        raise AssertionError("the renderer called the envelope code")

    for name in dir(model):
        if callable(getattr(model, name)) and not name.startswith("__"):
            monkeypatch.setattr(model, name, boom)
    scene = make_scene(CIRCLE, {"kind": "point", "x": 5.0, "y": 0.0, "height": 20.0},
                       camera={"kind": "orthographic", "width": 64, "height": 64, "px_per_mm": 0.7})
    result = render.render(scene, rays=1 << 16)
    assert result.image.max() > 0


# ---------------------------------------------------------------------------------------
# Acceptance: bad input is one line and exit code 2
# ---------------------------------------------------------------------------------------

GOOD = """
[cavity]
kind = "circle"
radius = 40.0
[source]
kind = "point"
x = 10.0
y = 0.0
height = 30.0
[optics]
reflectivity = 0.9
bounces = 2
[scene]
wall_height = 60.0
[camera]
kind = "orthographic"
width = 64
height = 64
px_per_mm = 0.7
[render]
rays = 65536
"""

BAD = {
    "unknown key": (GOOD.replace("bounces = 2", "bounces = 2\nbounce = 3"), "optics.bounce"),
    "unknown table": (GOOD + "\n[lamp]\nx = 1\n", "[lamp]"),
    "missing key": (GOOD.replace("reflectivity = 0.9\n", ""), "optics.reflectivity"),
    "missing height": (GOOD.replace("height = 30.0\n", ""), "source.height"),
    "missing table": (GOOD.replace("[scene]\nwall_height = 60.0\n", ""), "[scene]"),
    "non-convex wall": (GOOD.replace('kind = "circle"\nradius = 40.0',
                                     'kind = "fourier"\nr0 = 40.0\nc3 = 6.0'), "not convex"),
    "negative height": (GOOD.replace("height = 30.0", "height = -5.0"), "source.height"),
    "negative wall height": (GOOD.replace("wall_height = 60.0", "wall_height = -1.0"),
                             "wall_height"),
    "elevation too high": (GOOD.replace('kind = "point"\nx = 10.0\ny = 0.0\nheight = 30.0',
                                        'kind = "parallel"\nfrom_deg = 10.0\nelevation_deg = 95.0'),
                           "elevation_deg"),
    "elevation zero": (GOOD.replace('kind = "point"\nx = 10.0\ny = 0.0\nheight = 30.0',
                                    'kind = "parallel"\nfrom_deg = 10.0\nelevation_deg = 0.0'),
                       "elevation_deg"),
    "lamp outside below the rim": (GOOD.replace("x = 10.0", "x = 90.0"), "above the rim"),
    "tilt beyond 45": (GOOD.replace('kind = "orthographic"\nwidth = 64\nheight = 64\npx_per_mm = 0.7',
                                    'kind = "pinhole"\nwidth = 64\nheight = 64\nfocal_px = 60.0\n'
                                    'distance = 300.0\ntilt_deg = 50.0'), "tilt_deg"),
    "a string for a number": (GOOD.replace("radius = 40.0", 'radius = "big"'), "radius"),
    "reflectivity above 1": (GOOD.replace("reflectivity = 0.9", "reflectivity = 1.5"),
                             "reflectivity"),
    "not TOML": ("[cavity\nkind=", "not valid TOML"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_scene_is_one_line_and_exit_code_2(case, tmp_path, capsys):
    text, needle = BAD[case]
    path = tmp_path / "scene.toml"
    path.write_text(text)
    code = cli.main(["render", str(path), "-o", str(tmp_path / "photo.png")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("caustic-fit: error:"), err
    assert needle in err, err
    assert not (tmp_path / "photo.png").exists()


@pytest.mark.parametrize("args", [["--rays", "0"], ["--rays", "many"], ["--seed", "-1"]])
def test_bad_options_exit_code_2(args, tmp_path, capsys):
    path = tmp_path / "scene.toml"
    path.write_text(GOOD)
    try:
        code = cli.main(["render", str(path), "-o", str(tmp_path / "p.png"), *args])
    except SystemExit as exc:  # older cli.main let argparse exit
        code = exc.code
    assert code == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_bad_output_name_exit_code_2(tmp_path, capsys):
    path = tmp_path / "scene.toml"
    path.write_text(GOOD)
    assert cli.main(["render", str(path), "-o", str(tmp_path / "photo.tiff")]) == 2
    assert "expected a .png" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------
# The command, the sidecar, determinism, the benchmark scenes
# ---------------------------------------------------------------------------------------


def test_command_writes_photo_and_sidecar(tmp_path, capsys):
    path = tmp_path / "scene.toml"
    path.write_text(GOOD)
    out = tmp_path / "photo.png"
    assert cli.main(["render", str(path), "-o", str(out), "--rays", "100000", "--seed", "3"]) == 0
    image = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert image.shape == (64, 64) and image.dtype == np.uint8 and image.max() > 50
    doc = __import__("json").loads(out.with_suffix(".json").read_text())
    assert doc["render"]["rays"] == 100000 and doc["render"]["seed"] == 3
    # the source's pixel and the floor outline follow from the camera (x +u, y -v)
    s, c = 0.7, 31.5
    assert doc["source"]["pixel"] == pytest.approx([c + 10 * s, c])
    e = doc["outline"]["plane"]["ellipse"]
    assert e["center_px"] == pytest.approx([c, c], abs=1e-3)
    assert e["semi_axes_px"] == pytest.approx([40 * s, 40 * s], rel=1e-4) and e["exact"]
    assert [b["n"] for b in doc["caustics"]] == [1, 2]
    seg = doc["caustics"][0]["segments"][0]
    assert len(seg["points_px"]) == len(seg["lit"]) == len(seg["visible"]) == len(seg["theta1"])
    assert doc["scene"]["source"]["height"] == 30.0 and doc["camera"]["px_per_mm"] == 0.7


def test_render_is_a_function_of_scene_rays_and_seed():
    scene = make_scene(CIRCLE, {"kind": "point", "x": 5.0, "y": 3.0, "height": 20.0},
                       camera={"kind": "orthographic", "width": 80, "height": 80, "px_per_mm": 0.9},
                       sensor={"full_well": 1000.0, "read_noise": 0.01})
    a = render.render(scene, rays=300_000, seed=1).image
    b = render.render(scene, rays=300_000, seed=1).image
    c = render.render(scene, rays=300_000, seed=2).image
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_lit_flags_agree_with_the_photons():
    """Low sun: the sidecar's lit flags (3D geometry on the model's rays) against the
    renderer: the flux of order k landing within 0.25 mm of the caustic points flagged lit
    is far larger per point than near drawn points flagged unlit, which get almost none
    (only rays of other parts of the family that happen to pass)."""
    scene = make_scene(CIRCLE, {"kind": "parallel", "from_deg": 150.0, "elevation_deg": 22.0},
                       D=30.0, bounces=1)
    res, lit, _ = truth.caustic_truth(scene, 2048)
    drawn = np.asarray(res.drawn)[0]
    assert 0.1 < lit[0].sum() / drawn.sum() < 0.9  # some drawn points are not lit
    ph = render.trace_photons(scene, rays=1 << 22, seed=6)
    sel = ph["order"] == 1
    tree = cKDTree(np.column_stack([ph["x"][sel], ph["y"][sel]]))
    pts = np.asarray(res.points)[0]
    counts = np.array([len(x) for x in tree.query_ball_point(pts, 0.25)])
    on, off = counts[lit[0]], counts[drawn & ~lit[0]]
    print("photons near lit points (median):", np.median(on), "near unlit:", np.median(off))
    assert np.median(on) > 10 * max(np.median(off), 1)


def test_pinhole_truth_visibility_matches_the_image_surfaces():
    """Oblique camera: a floor point the sidecar calls visible is seen as floor in the
    render's surface map; one it calls hidden is behind the near wall, whose outer face
    (or rim) the camera sees there."""
    scene = make_scene(CIRCLE, {"kind": "point", "x": -70.0, "y": -120.0, "height": 170.0},
                       D=40.0, camera={"kind": "pinhole", "width": 320, "height": 240,
                                       "focal_px": 360.0, "distance": 300.0, "tilt_deg": 32.0,
                                       "target": [0.0, 0.0, 20.0]})
    result = render.render(scene, rays=1 << 18)
    rng = np.random.default_rng(3)
    xy = rng.uniform(-39, 39, (3000, 2))
    xy = xy[np.asarray(scene.wall.signed_distance(jnp.asarray(xy))) > 1.0]
    vis = truth.visible_flags(scene, xy)
    uv = np.rint(truth.project(scene, xy)).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 240)
    surf = result.surface[uv[ok, 1], uv[ok, 0]]
    vis = vis[ok]
    assert vis.mean() > 0.2 and (~vis).mean() > 0.1
    # pixel rounding: allow the points within a pixel of the occluding rim to disagree
    assert np.mean(surf[vis] == render.FLOOR) > 0.97
    assert np.mean(np.isin(surf[~vis], [render.OUTER, render.RIM])) > 0.97


def test_benchmark_scenes_load():
    """Every benchmark scene validates; the set covers the issue's list."""
    names = {p.stem for p in SCENES.glob("*.toml")}
    assert len(names) >= 12
    kinds = set()
    for p in SCENES.glob("*.toml"):
        scene = render.load_scene(p)
        kinds.add(type(scene.wall).__name__)
        kinds.add("sun" if scene.is_parallel else "lamp")
        kinds.add(type(scene.camera).__name__)
        if scene.sensor["jpeg_quality"]:
            kinds.add("jpeg")
    assert {"Circle", "Ellipse", "Fourier", "sun", "lamp", "Pinhole", "Orthographic",
            "jpeg"} <= kinds
    assert {f"fig2-{c}" for c in "abcde"} <= names


# ---------------------------------------------------------------------------------------
# The floor's edge is antialiased like the splat
# ---------------------------------------------------------------------------------------


def _tent_cdf(x):
    x = np.clip(x, -1, 1)
    return np.where(x < 0, 0.5 * (1 + x) ** 2, 1 - 0.5 * (1 - x) ** 2)


def _tent_share_of_intervals(H, W, interval, n=1000):
    """Reference: the integral of the splat's tent T(u - i) T(v - j) over a region given
    by ``interval(u) -> (lo, hi)``, its v-interval at each u (empty: lo >= hi): midpoint
    quadrature over u (n nodes on each side of the tent's kink), exact over v."""
    out = np.zeros((H, W))
    t = (np.arange(n) + 0.5) / n
    j = np.arange(H)[:, None]
    for i in range(W):
        u = np.concatenate([i - 1 + t, i + t])
        w = np.concatenate([t, 1 - t]) / n
        lo, hi = interval(u)
        cover = np.where(hi > lo, _tent_cdf(hi[None] - j) - _tent_cdf(lo[None] - j), 0.0)
        out[:, i] = cover @ w
    return out


def _disc_interval(cu, cv, R):
    def interval(u):
        h = np.sqrt(np.maximum(R * R - (u - cu) ** 2, 0))
        return cv - h, cv + h
    return interval


def _flat_lit_scene(**camera):
    """Sun at the zenith, no reflections: the floor and the rim both get E_ref, the floor
    (albedo 0.85) brighter than the rim (0.9 * 0.2 + 0.1 = 0.28), no ambient light; a rim
    band 10 mm wide keeps the table away from the floor's edge."""
    return make_scene({"kind": "circle", "radius": 20.0},
                      {"kind": "parallel", "from_deg": 0.0, "elevation_deg": 90.0},
                      D=10.0, bounces=0, reflectivity=0.0,
                      camera=dict({"kind": "orthographic", "width": 96, "height": 90,
                                   "px_per_mm": 1.9, "center_px": [47.3, 44.6]}, **camera),
                      extras={"wall_albedo": 0.2, "rim_width_mm": 10.0})


FLOOR_RAD, RIM_RAD = 0.85, 0.28


def test_floor_edge_shading_matches_the_exact_share_of_a_disc():
    """Fed the splat's expected flux of a uniformly lit floor (the tent's exact share of
    the disc per pixel, by quadrature), ``shade`` gives every pixel within 3 px of the
    floor's edge share * floor + (1 - share) * rim: within 1e-3 (measured 9e-5: the
    half-plane share with its first-order curvature term on a 38 px disc, float32). The
    unantialiased shading (rim pixels shaded at their centre, floor light kept on floor
    pixels only) is off by up to ~0.4 there: the test can fail."""
    scene = _flat_lit_scene()
    cam = scene.camera
    R, (cu, cv) = 20.0 * 1.9, (47.3, 44.6)
    share = _tent_share_of_intervals(90, 96, _disc_interval(cu, cv, R))
    flux = share / float(cam.scale) ** 2  # E_ref * mm^2 per pixel
    v, u = np.mgrid[0:90, 0:96]
    near = np.abs(np.hypot(u - cu, v - cv) - R) < 3
    want = FLOOR_RAD * share + RIM_RAD * (1 - share)
    rad, surface = render.shade(scene, flux)
    assert set(np.unique(surface[near])) == {render.FLOOR, render.RIM}
    err = np.abs(rad - want)[near]
    print("antialiased: max error", err.max())
    assert err.max() < 1e-3
    old, _ = render.shade(scene, flux, antialias=False)
    assert np.abs(old - want)[near].max() > 0.1


def test_floor_edge_of_a_render_is_where_the_floor_ends():
    """A whole render (4M photons of the zenith sun): the light missing (or in excess)
    across the edge band, against share * floor + (1 - share) * rim, divided by the
    contrast and the circumference, is the edge's displacement: 0 within 0.02 px (Monte
    Carlo noise of the band sum: ~0.005 px; measured 0.001 px). The unantialiased shading
    moves it by F / (6 (F - rim)) = 0.25 px toward the dark side (measured 0.243 px)."""
    scene = _flat_lit_scene()
    R, (cu, cv) = 20.0 * 1.9, (47.3, 44.6)
    share = _tent_share_of_intervals(90, 96, _disc_interval(cu, cv, R))
    v, u = np.mgrid[0:90, 0:96]
    band = np.abs(np.hypot(u - cu, v - cv) - R) < 3
    want = FLOOR_RAD * share + RIM_RAD * (1 - share)
    flux, _, _ = render.trace_floor(scene.replace(rays=1 << 22, seed=2))
    scale = (FLOOR_RAD - RIM_RAD) * 2 * np.pi * R
    shift = {}
    for aa in (True, False):
        rad, _ = render.shade(scene, flux, antialias=aa)
        shift[aa] = (rad - want)[band].sum() / scale
    print("edge displacement (px, + outward): antialiased", shift[True], "not", shift[False])
    assert abs(shift[True]) < 0.02
    assert shift[False] < -0.2


OBLIQUE = {"kind": "pinhole", "width": 160, "height": 120, "focal_px": 170.0,
           "distance": 260.0, "tilt_deg": 35.0, "azimuth_deg": -70.0}


def _conic_interval(K, R_wc, t, z, radius):
    """The v-interval at each u of the image of the disc |(x, y)| < radius at height z, by
    the circle's conic through the plane's homography (pinhole, no distortion)."""
    Hz = K @ np.column_stack([R_wc[:, 0], R_wc[:, 1], R_wc[:, 2] * z + t])
    Hi = np.linalg.inv(Hz)
    Q = Hi.T @ np.diag([1.0, 1.0, -radius**2]) @ Hi
    centre = Hz @ [0.0, 0.0, 1.0]
    inside_sign = np.sign(centre @ Q @ centre)

    def interval(u):
        # (u, v, 1) Q (u, v, 1) = a v^2 + b v + c
        a = Q[1, 1] + 0 * u
        b = 2 * (Q[0, 1] * u + Q[1, 2])
        c = Q[0, 0] * u * u + 2 * Q[0, 2] * u + Q[2, 2]
        disc = b * b - 4 * a * c
        r = np.sqrt(np.maximum(disc, 0))
        v1, v2 = (-b - r) / (2 * a), (-b + r) / (2 * a)
        lo, hi = np.minimum(v1, v2), np.maximum(v1, v2)
        mid = 0.5 * (lo + hi)
        ok = (disc > 0) & (inside_sign * (a * mid * mid + b * mid + c) > 0)
        return np.where(ok, lo, 0.0), np.where(ok, hi, 0.0)

    return interval


def test_floor_share_of_an_oblique_view_matches_the_two_conics():
    """Tilted pinhole camera: the floor seen is the image of the footprint at z = 0 (the far
    wall's foot) within the image of the opening at z = D (the near rim hides the rest).
    Reference: the tent's share of the intersection of the two conics (the circle through
    each plane's homography), by quadrature. Agreement within 2e-3 at every pixel (measured
    1.4e-3; the product of both shares alone was off by 0.09 at the two crossings); the
    pixel-centre classification is off by up to 0.5 on the same pixels."""
    scene = make_scene(CIRCLE, {"kind": "point", "x": -70.0, "y": -120.0, "height": 170.0},
                       D=30.0, camera=OBLIQUE)
    K, _, R_wc, t = render.camera_matrix(scene.camera)
    near, far = _conic_interval(K, R_wc, t, 30.0, 40.0), _conic_interval(K, R_wc, t, 0.0, 40.0)

    def seen(u):
        (a, b), (c, d) = near(u), far(u)
        return np.maximum(a, c), np.minimum(b, d)

    ref = _tent_share_of_intervals(120, 160, seen)
    surface = render.render(scene, rays=1 << 16).surface
    share = render.floor_share(scene, surface)
    edge = (ref > 0) & (ref < 1)
    print("max error", np.abs(share - ref).max(), "on", edge.sum(), "edge pixels")
    assert edge.sum() > 300
    # both edges are there: the far wall's foot (INNER beyond) and the near rim (RIM, OUTER)
    assert np.isin(surface[edge], [render.INNER]).sum() > 50
    assert np.isin(surface[edge], [render.RIM, render.OUTER]).sum() > 50
    assert np.abs(share - ref).max() < 2e-3
    assert np.abs((surface == render.FLOOR) - ref)[edge].max() > 0.4


def test_hidden_floor_gives_no_light_to_the_near_wall():
    """Tilted camera, black walls, no ambient light: photons land on the floor behind the
    near wall (they project onto the outer face's pixels), yet those pixels stay black
    beyond 2 px from the floor seen: the splat takes only the landings the camera sees."""
    scene = make_scene(CIRCLE, {"kind": "point", "x": -70.0, "y": -120.0, "height": 170.0},
                       D=30.0, camera=OBLIQUE, extras={"wall_albedo": 0.0})
    res = render.render(scene, rays=1 << 20)
    from scipy import ndimage

    far = ndimage.distance_transform_edt(res.surface != render.FLOOR) > 2
    outer = far & (res.surface == render.OUTER)
    ph = render.trace_photons(scene, rays=1 << 18)
    landed = ph["order"] >= 0
    X = np.column_stack([ph["x"][landed], ph["y"][landed], np.zeros(landed.sum())])
    uv = np.rint(truth.project(scene, X[:, :2])).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < 160) & (uv[:, 1] >= 0) & (uv[:, 1] < 120)
    hits = outer[uv[ok, 1], uv[ok, 0]]
    assert outer.sum() > 300 and hits.mean() > 0.05  # the hidden floor behind the wall
    assert res.radiance[outer].max() == 0
