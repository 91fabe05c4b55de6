"""``caustic-fit render``: a synthetic photo and its ground-truth sidecar."""

import sys
from pathlib import Path

from caustic_fit import truth
from caustic_fit.cli.args import check_output, int_at_least, ray_count
from caustic_fit.errors import InputError
from caustic_fit.files import write_json
from caustic_fit.render import CHUNK, load_scene, render, scene_path, write_image
from caustic_fit.render.scene import MAX_SEED

__all__ = ["add_commands"]


def add_commands(sub):
    """Add ``render SCENE.toml -o PHOTO.png [--rays N] [--seed S]``."""
    p = sub.add_parser(
        "render",
        help="render a synthetic caustic photo with ground truth",
        description="Monte Carlo render of a scene TOML (model/scenes/README.md); writes the "
        "photo and, beside it, a JSON sidecar with every parameter and the true caustics.",
    )
    p.add_argument("scene", metavar="SCENE.toml", help="scene file, or a name in model/scenes/")
    p.add_argument("-o", "--output", required=True, metavar="PHOTO.png",
                   help="the photo (.png, .jpg); the sidecar goes to PHOTO.json")
    p.add_argument("--rays", type=ray_count, metavar="N",
                   help="rays to trace (default: the scene's)")
    p.add_argument("--seed", type=int_at_least(0, maximum=MAX_SEED), metavar="S",
                   help="random seed (default: the scene's)")
    p.add_argument("--no-progress", action="store_true", help="never draw a progress bar")
    p.set_defaults(func=run_render)


def run_render(args):
    """``caustic-fit render``; returns the exit code."""
    scene = load_scene(scene_path(args.scene))
    out = Path(args.output)
    if out.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise InputError(f"output {out}: expected a .png, .jpg or .jpeg file name")
    if not out.parent.is_dir():
        raise InputError(f"output folder {out.parent} does not exist")
    for path in (out, out.with_suffix(".json")):
        check_output(path)
    rays = scene.rays if args.rays is None else args.rays
    show = not args.no_progress and sys.stderr.isatty() and rays >= 20 * CHUNK
    result = render(scene, rays=args.rays, seed=args.seed, progress=show)
    write_image(out, result.image, scene)
    # The sidecar holds the model's caustics, for evaluation only: it lives in truth.py,
    # which may use the envelope code; the renderer does not.
    sidecar = truth.sidecar(scene.replace(rays=result.rays, seed=result.seed), result,
                            image=out.name)
    write_json(sidecar, out.with_suffix(".json"))
    h, w = result.image.shape
    print(f"{out}: {w} x {h} px, {result.rays:.3g} rays in {result.seconds:.2f} s "
          f"({result.rays / max(result.seconds, 1e-9) / 1e6:.2f} Mrays/s); "
          f"truth in {out.with_suffix('.json')}")
    return 0
