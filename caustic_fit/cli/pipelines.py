"""``estimate-source``, ``fit-cavity``, ``roundtrip`` and ``demo``: photos to numbers."""

import argparse
import math
import sys
from pathlib import Path

from caustic_fit.cli.args import (
    PROG,
    add_photo_options,
    check_output,
    float_at_least,
    int_at_least,
    ray_count,
)
from caustic_fit.cli.batch import BatchProgress, each_photo, exit_code, progress_bar, report_failure
from caustic_fit.cli.photo import outline_arg
from caustic_fit.errors import InputError, RunError
from caustic_fit.files import write_atomic, write_json
from caustic_fit.optics.caustic import MAX_BOUNCES
from caustic_fit.overlay import draw_fit
from caustic_fit.photo.calibration import load_camera
from caustic_fit.photo.image import read_photo, require_contrast
from caustic_fit.pipeline import population, roundtrip
from caustic_fit.pipeline.batch import (
    CSV_COLUMNS,
    EstimateJob,
    csv_row,
    done_keys,
    estimate_photos,
    expand_photos,
    overlay_path,
    photo_key,
)
from caustic_fit.pipeline.cavity import cavity_doc, estimate_cavity_photo, fit_photos
from caustic_fit.pipeline.settings import load_settings
from caustic_fit.records import append_jsonl, write_csv
from caustic_fit.specs import parse_spec, wall_from_spec, wall_to_dict

__all__ = ["add_commands", "family_arg"]


def _photo_args(p, pipeline):
    p.add_argument("photos", nargs="*", metavar="PHOTO", help="photo files or folders")
    add_photo_options(p)
    p.add_argument("--bounces", type=int_at_least(1, MAX_BOUNCES), metavar="N",
                   help="bounces in the model (default: the pipeline's model.bounces)")
    p.add_argument("--pipeline", metavar="TOML",
                   help=f"settings overriding pipelines/{pipeline}.toml")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON ('-': stdout)")


def _batch_args(p):
    p.add_argument("--overlay", metavar="PNG",
                   help="draw the fit on the photo (with several photos: PNG gets the "
                   "photo's name before its suffix)")
    p.add_argument("--photos-from", metavar="LIST",
                   help="also the photos listed in LIST, one path a line (PHOTO may be a folder)")
    p.add_argument("--jsonl", metavar="PATH",
                   help="append each photo's result to PATH as it finishes (JSON Lines)")
    p.add_argument("--resume", action="store_true",
                   help="skip the photos whose result is in --jsonl already (same path and "
                   "content)")
    p.add_argument("--csv", metavar="PATH", help="a table with one row per photo ('-': stdout)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--jobs", type=int_at_least(1, maximum=256), default=1, metavar="N",
                       help="worker processes (default 1); they share the compilation cache")
    where.add_argument("--dask", metavar="ADDRESS",
                       help="send the photos to this Dask scheduler (needs caustic-fit[dask])")


def add_commands(sub):
    """Add estimate-source, fit-cavity, roundtrip and demo."""
    p = sub.add_parser(
        "estimate-source", help="estimate the light source from photos of a cup's caustic",
        description="Extract the caustic ridges of each photo and fit the model's source "
        "(from_deg, inverse_distance) with a sigma, and the reflectivity where two bounce "
        "orders are visible.")
    _photo_args(p, "estimate-source")
    _batch_args(p)
    p.add_argument("--rim-height", type=float_at_least(0, above=True), metavar="H",
                   help="the rim's height above the floor or liquid surface, in the cavity's "
                   "unit: the light's shadow is then reported as the sun's elevation or the "
                   "lamp's height")
    p.set_defaults(func=run_estimate_source)

    p = sub.add_parser(
        "fit-cavity", help="fit the wall's shape jointly over photos lit from different places",
        description="Estimate each photo's source, then fit the wall's shape (ellipse axes "
        "or Fourier coefficients) jointly over the photos.")
    _photo_args(p, "fit-cavity")
    p.add_argument("--family", required=True, type=family_arg, metavar="FAMILY",
                   help="ellipse, or fourier:order=K (K >= 2)")
    p.set_defaults(func=run_fit_cavity)

    p = sub.add_parser(
        "roundtrip", help="render scenes with known parameters, estimate, compare",
        description="Render each scene, run estimate-source on the render and print true "
        "against estimated values, with the errors in units of the reported sigma.")
    p.add_argument("scenes", nargs="*", metavar="SCENE", help="scene TOML files or names")
    p.add_argument("--random", type=int_at_least(1), metavar="N",
                   help="N scenes drawn at random from wide ranges (pipeline/population.py) "
                   "instead of named ones")
    p.add_argument("--seed", type=int_at_least(0), default=0, metavar="S",
                   help="the population's seed (default 0): the same N and S give the same "
                   "scenes anywhere")
    p.add_argument("--repeats", type=int_at_least(1), default=1, metavar="N",
                   help="renders per scene with different noise seeds (default 1)")
    p.add_argument("--rays", type=ray_count, metavar="N",
                   help="rays per render (default: the scene's)")
    p.add_argument("--pipeline", metavar="TOML",
                   help="settings overriding pipelines/roundtrip.toml")
    p.add_argument("--json", metavar="PATH", help="write the table as JSON ('-': stdout)")
    p.set_defaults(func=run_roundtrip)

    p = sub.add_parser(
        "demo", help="render a scene, estimate its source and draw the fit",
        description="Render the default scene (model/scenes/demo.toml), estimate its "
        "source, print true against estimated and write the overlay.")
    p.add_argument("--out", default=".", metavar="DIR",
                   help="folder for demo.png and demo-overlay.png (default: here)")
    p.set_defaults(func=run_demo)


def _read(photo, args, camera):
    lum = read_photo(photo, gamma=args.gamma, camera=camera)
    require_contrast(lum)
    return lum


def _common(args):
    wall = wall_from_spec(args.cavity)
    outline = outline_arg(args.outline) if args.outline else None
    camera = load_camera(args.camera) if args.camera else None
    return wall, outline, camera


def _write(args, doc):
    if args.json:
        write_json(doc, args.json)


def _num(value, spec):
    """``value`` formatted, or "-" where the fit has no number (null in the JSON)."""
    return "-" if value is None else format(value, spec)


def _summary_line(doc):
    s, f = doc["source"], doc["fit"]
    sig = s["sigma"]
    where = (f"({_num(s['x'], '.3f')} +- {_num(sig['x'], '.3f')}, {_num(s['y'], '.3f')} +- "
             f"{_num(sig['y'], '.3f')})" if s["kind"] == "point" else "parallel light")
    refl = doc["reflectivity"]
    r = (f"r = {refl['value']:.3f} +- {_num(refl['sigma'], '.3f')}"
         if refl and refl["value"] is not None
         else f"r: {refl['reason']}" if refl else "r: not measured")
    return (f"{doc['photo']}: source {where}, from {_num(s['from_deg'], '.3f')} +- "
            f"{_num(sig['from_deg'], '.3f')} deg, inverse_distance "
            f"{_num(s['inverse_distance'], '.4f')} +- {_num(sig['inverse_distance'], '.4f')}; "
            f"{r}; rms {_num(f['rms_px'], '.3f')} px over {f['inliers']}/{f['points']} points, "
            f"{f['message']}")


def run_estimate_source(args):
    """``caustic-fit estimate-source``; returns the exit code (the worst photo's)."""
    settings = load_settings("estimate-source", args.pipeline)
    wall_from_spec(args.cavity)  # bad input is refused before any photo is read
    photos = expand_photos(args.photos, args.photos_from)
    _check_outputs(args, photos)
    cavity = str(Path(args.cavity).resolve()) if Path(args.cavity).is_file() else args.cavity
    outline = outline_arg(args.outline) if args.outline else None
    camera = load_camera(args.camera) if args.camera else None
    job = EstimateJob(cavity, settings, args.bounces, outline, args.gamma, camera,
                      args.overlay, many=len(photos) > 1, rim_height=args.rim_height)
    kept = _resumed(args, photos, job)
    todo = [p for p in photos if p not in kept]
    results = estimate_photos(todo, job, args.jobs, args.dask)  # refuses a bad --dask now
    new = {}
    with BatchProgress(len(photos), "estimate-source", already=list(kept.values())) as progress:
        for doc in results:
            doc["exit_code"] = exit_code(doc)
            if args.jsonl:
                append_jsonl(args.jsonl, doc)
            new[doc["photo"]] = doc
            report_failure(doc)
            progress.add(doc)
    docs = [kept.get(p) or new[p] for p in photos]
    return _batch_outputs(args, docs)


def _check_outputs(args, photos):
    """Every output path usable, at most one on stdout, no two overlays on one file."""
    for path in (args.json, args.jsonl, args.csv, args.overlay):
        check_output(path)
    if args.jsonl == "-":
        raise InputError("--jsonl -: the records need a file (they are appended and resumed)")
    if args.json == "-" and args.csv == "-":
        raise InputError("--json - and --csv -: only one of them can go to stdout")
    if args.overlay and len(photos) > 1:
        names = [overlay_path(args.overlay, p, True) for p in photos]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise InputError(f"--overlay: photos of the same name would draw on one file "
                             f"({twice[0]}); run them as separate batches")


def _resumed(args, photos, job):
    """The photos' documents already in ``--jsonl`` for this job (with ``--resume``), by
    photo, their failures said again on stderr; without ``--resume`` the file is started
    anew."""
    if not args.jsonl:
        if args.resume:
            raise InputError("--resume needs --jsonl PATH (the records to resume from)")
        return {}
    if not args.resume:
        write_atomic(args.jsonl, lambda f: None)
        return {}
    done = done_keys(args.jsonl, job)
    keys = {p: photo_key(p) for p in photos}
    kept = {p: done[(p, keys[p])] for p in photos if (p, keys[p]) in done}
    if kept:
        print(f"{PROG}: resume: {len(kept)} of {len(photos)} photos already done in "
              f"{args.jsonl}", file=sys.stderr)
    for doc in kept.values():
        report_failure(doc)
    return kept


def _batch_outputs(args, docs):
    """The summary document, the CSV and the summary lines; returns the exit code."""
    many = len(docs) > 1
    if args.json:
        summary = {"photos": len(docs), "ok": sum(d["exit_code"] == 0 for d in docs),
                   "failed": sum(d["exit_code"] > 0 for d in docs)}
        write_json({"photos": docs, "summary": summary} if many else docs[0], args.json)
    if args.csv:
        write_csv(args.csv, CSV_COLUMNS, [csv_row(d) for d in docs])
    if args.json != "-" and args.csv != "-":
        for doc in docs:
            if "error" not in doc:  # a failed photo has had its line on stderr
                print(_summary_line(doc))
    return max(d["exit_code"] for d in docs)


def family_arg(text):
    """An argparse type: ("ellipse", None) or ("fourier", K) from a --family spec."""
    spec = parse_spec(text) if ":" in text else {"kind": text.strip().lower()}
    kind = spec.pop("kind")
    if kind == "ellipse" and not spec:
        return "ellipse", None
    if kind == "fourier" and set(spec) == {"order"}:
        order = spec["order"]
        if not (math.isfinite(order) and order == int(order) and 2 <= order <= 32):
            raise argparse.ArgumentTypeError(f"order must be an integer in 2..32, got {order:g}")
        return "fourier", int(order)
    raise argparse.ArgumentTypeError(f"expected 'ellipse' or 'fourier:order=K', got {text!r}")


def run_fit_cavity(args):
    """``caustic-fit fit-cavity``; returns the exit code."""
    settings = load_settings("fit-cavity", args.pipeline)
    wall, outline, camera = _common(args)
    args.photos = expand_photos(args.photos)
    check_output(args.json)
    family, order = args.family
    fits = {}

    def work(photo):
        pf = estimate_cavity_photo(_read(photo, args, camera), wall, settings, family,
                                       order, args.bounces, outline, photo)
        fits[photo] = pf
        return pf.doc

    docs, code = each_photo(args.photos, work, "fit-cavity")
    good = [fits[p] for p in args.photos if p in fits and fits[p].doc["fit"]["converged"]]
    if not good:
        if code == 2:  # every photo was bad input, each already reported on its own line
            return code
        raise RunError("no photo gave a converged source fit: nothing to fit the wall to")
    res = fit_photos(good, settings)
    doc = cavity_doc(res, good, docs)
    _write(args, doc)
    if args.json != "-":
        print(f"wall: {wall_to_dict(res.wall)}; {doc['fit']['message']} "
              f"({len(good)} photos)")
    if not res.converged:
        print(f"caustic-fit: failed: the wall fit did not converge: {res.message}",
              file=sys.stderr)
        code = max(code, 1)
    return code


def run_roundtrip(args):
    """``caustic-fit roundtrip``; returns the exit code."""
    check_output(args.json)
    settings = load_settings("roundtrip", args.pipeline)
    if args.random:
        return _run_population(args, settings)
    if not args.scenes:
        raise InputError("roundtrip needs SCENE names or files, or --random N")
    total = len(args.scenes) * args.repeats
    with progress_bar(total, "roundtrip") as bar:
        task = bar.add_task("", total=total)
        rows = roundtrip.run(args.scenes, settings, repeats=args.repeats, rays=args.rays,
                             done=lambda label: bar.update(task, advance=1, description=label))
    _write(args, {"rows": rows})
    if args.json != "-":
        print(roundtrip.table(rows))
    return 0 if all(r.get("converged") for r in rows) else 1


def _run_population(args, settings):
    """``roundtrip --random N``: exit 1 where any scene is wrong."""
    if args.scenes:
        raise InputError("roundtrip: give SCENE names or --random N, not both")
    with progress_bar(args.random, "roundtrip") as bar:
        task = bar.add_task("", total=args.random)
        rows = population.run_population(
            args.random, args.seed, settings,
            done=lambda label: bar.update(task, advance=1, description=label))
    summary = population.summarize(rows)
    _write(args, {"scenes": rows, "summary": summary})
    if args.json != "-":
        print(population.table(summary))
    return 1 if summary["all"]["wrong"] else 0


def run_demo(args):
    """``caustic-fit demo``; returns the exit code."""
    out = Path(args.out)
    if not out.is_dir():
        raise InputError(f"--out {out}: no such folder")
    settings = load_settings("roundtrip")
    row, pf = roundtrip.one(roundtrip.scene_file("demo"), settings, photo=out / "demo.png",
                            keep=True)
    draw_fit(out / "demo-overlay.png", pf)
    print(roundtrip.table([row]))
    print(f"wrote {out / 'demo.png'} and {out / 'demo-overlay.png'}")
    return 0 if row.get("converged") else 1
