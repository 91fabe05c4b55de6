"""``caustic-fit calibrate`` and ``caustic-fit ridges``: a camera, and a photo's ridges."""

import cv2
import numpy as np

from caustic_fit.cli.args import add_photo_options, check_output, float_at_least
from caustic_fit.errors import InputError, RunError
from caustic_fit.files import write_json
from caustic_fit.overlay import draw_ridges
from caustic_fit.photo.calibration import (
    MAX_RMS_PX,
    board_from_spec,
    calibrate,
    load_camera,
    save_camera,
)
from caustic_fit.photo.ellipse import check_inside, parse_outline
from caustic_fit.photo.image import decode, read_photo, require_contrast
from caustic_fit.photo.ridges import MIN_LENGTH, RidgeOptions
from caustic_fit.pipeline.measure import photo_ridges
from caustic_fit.specs import wall_from_spec

__all__ = ["add_commands", "outline_arg", "ridges_json"]


def add_commands(sub):
    """Add ``calibrate`` and ``ridges``."""
    p = sub.add_parser(
        "calibrate", help="calibrate a camera from ChArUco board photos",
        description="Intrinsics and distortion from photos of a ChArUco board (OpenCV 5); "
        "refuses (exit 1) when the RMS reprojection error is above --max-rms.")
    p.add_argument("photos", nargs="+", metavar="BOARD_PHOTO")
    p.add_argument("--board", required=True, metavar="SPEC",
                   help="charuco:squares_x=7,squares_y=5,square=30,marker=22[,dict=DICT_5X5_100]")
    p.add_argument("-o", "--output", required=True, metavar="camera.toml",
                   help="camera file (.toml, or .yml/.yaml/.xml for OpenCV FileStorage)")
    p.add_argument("--max-rms", type=float_at_least(0, above=True), default=MAX_RMS_PX,
                   metavar="PX")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON ('-': stdout)")
    p.set_defaults(func=run_calibrate)

    p = sub.add_parser(
        "ridges", help="extract subpixel caustic ridges from a photo",
        description="Find the outline of the caustic plane and the caustic ridges inside it, "
        "to subpixel accuracy, in pixels and in the cavity frame (bias-corrected).")
    p.add_argument("photo", metavar="PHOTO")
    add_photo_options(p)
    p.add_argument("--no-bias-correction", action="store_true",
                   help="report the profile maxima instead of the fitted caustic positions")
    p.add_argument("--min-length", type=float_at_least(0), default=MIN_LENGTH, metavar="PX",
                   help=f"shortest ridge polyline kept, px (default {MIN_LENGTH:g})")
    p.add_argument("--no-relative-floor", action="store_true",
                   help="thresholds from the measured noise alone: no relative floors and no "
                   "noise adaptation (for clean, uncompressed images)")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON ('-': stdout)")
    p.add_argument("--overlay", metavar="PNG", help="draw the outline and the ridges")
    p.set_defaults(func=run_ridges)


def run_calibrate(args):
    """``caustic-fit calibrate``; returns the exit code."""
    board = board_from_spec(args.board)
    for path in (args.output, args.json):
        check_output(path)
    images = []
    for path in args.photos:
        code = decode(path)
        if code.ndim == 3:
            code = cv2.cvtColor(code, cv2.COLOR_BGR2GRAY)
        if code.dtype != np.uint8:
            code = cv2.normalize(code, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        images.append(code)
    cam = calibrate(images, board, args.max_rms, names=args.photos)
    save_camera(cam, args.output)
    doc = {"rms_px": cam.rms_px, "K": cam.K.tolist(), "dist": cam.dist.tolist(),
           "width": cam.size[0], "height": cam.size[1], "camera": str(args.output)}
    if args.json:
        write_json(doc, args.json)
    print(f"{args.output}: RMS reprojection error {cam.rms_px:.3f} px, fx {cam.K[0, 0]:.2f}, "
          f"fy {cam.K[1, 1]:.2f} px")
    return 0


def outline_arg(text):
    """``--outline``'s ellipse, the flag named in its error."""
    try:
        return parse_outline(text)
    except InputError as err:
        raise InputError(f"--{err}") from None


def run_ridges(args):
    """``caustic-fit ridges``; returns the exit code."""
    wall = wall_from_spec(args.cavity)
    ellipse = outline_arg(args.outline) if args.outline else None
    camera = load_camera(args.camera) if args.camera else None
    for path in (args.json, args.overlay):
        check_output(path)
    lum = read_photo(args.photo, gamma=args.gamma, camera=camera)
    if ellipse is not None:  # the same line as estimate-source's (photo_ridges checks too)
        check_inside(ellipse, lum.shape, args.photo)
    try:
        require_contrast(lum)
    except RunError as err:
        raise RunError(f"{args.photo}: {err}") from None
    if args.no_relative_floor:  # thresholds from the measured noise alone
        options = RidgeOptions(min_length=args.min_length, rel_low=0.0, rel_high=0.0,
                               adapt_noise=False)
    else:
        options = RidgeOptions(min_length=args.min_length)
    ellipse, pmap, r = photo_ridges(lum, wall, ellipse, not args.no_bias_correction, camera,
                                    options)
    if args.overlay:
        draw_ridges(args.overlay, lum, ellipse, r)
    if len(r) == 0:
        raise RunError(f"{args.photo}: no caustic ridge found inside the outline")
    doc = ridges_json(ellipse, pmap, r)
    doc["bias_corrected"] = not args.no_bias_correction
    if args.json:
        write_json(doc, args.json)
    else:
        print(f"{args.photo}: outline centre ({ellipse.center[0]:.2f}, {ellipse.center[1]:.2f}) "
              f"px, axes {ellipse.axes[0]:.2f} x {ellipse.axes[1]:.2f} px; {len(r)} ridge points "
              f"in {len(r.polylines)} polylines, median sigma {np.median(r.sigma):.2f} px")
    return 0


def ridges_json(ellipse, pmap, r):
    """The JSON document of ``caustic-fit ridges`` (see the README)."""
    return {
        "outline": ellipse.to_dict(),
        "map": {"kind": pmap.kind, "plane_to_image": pmap.H.tolist()},
        "points_px": r.points.round(4).tolist(),
        "points": pmap.to_plane(r.points).round(5).tolist() if len(r) else [],
        "normal_px": r.normal.round(5).tolist(),
        "strength": r.strength.round(3).tolist(),
        "sigma_px": r.sigma.round(4).tolist(),
        "scale_px": r.scale.tolist(),
        "polylines": [ln.tolist() for ln in r.polylines],
        "noise": r.noise,
        "bias_corrected": True,
    }
