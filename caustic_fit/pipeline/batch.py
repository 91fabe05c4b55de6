"""Many photos: each photo's estimate-source document as it completes, in this process,
in worker processes, or on a Dask cluster, with failures recorded instead of raised.

A batch never loses a result: ``run_photo`` turns every failure of one photo (bad input,
a fit that fails, an unreadable file, running out of memory, a bug) into that photo's
document, so the other photos go on; the caller appends each document to a JSON Lines
file as it arrives (``records.append_jsonl``), and a rerun skips the photos whose
document is there already (``done_keys``: keyed by path and content, so a changed file
is redone).
"""

import concurrent.futures
import dataclasses
import hashlib
import math
import multiprocessing
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from caustic_fit.config import configure
from caustic_fit.errors import InputError, RunError
from caustic_fit.overlay import draw_fit
from caustic_fit.photo.calibration import Camera
from caustic_fit.photo.ellipse import ImageEllipse
from caustic_fit.photo.image import SUFFIXES, read_photo
from caustic_fit.pipeline.estimate import estimate_photo
from caustic_fit.pipeline.settings import Settings
from caustic_fit.records import read_jsonl
from caustic_fit.specs import wall_from_spec

__all__ = ["CSV_COLUMNS", "EstimateJob", "csv_row", "done_keys", "estimate_photos",
           "expand_photos", "overlay_path", "photo_key", "run_photo"]


@dataclasses.dataclass(frozen=True)
class EstimateJob:
    """What every photo of a batch shares; picklable, so it travels to worker processes.

    Attributes:
        cavity: the wall spec (a string or a table, as ``specs.wall_from_spec`` takes).
        settings: the estimate-source ``Settings``.
        bounces: bounces in the model, or None for the settings'.
        outline: the plane's outline by hand, or None to find it in each photo.
        gamma: the files' transfer curve ("srgb", "linear" or an exponent).
        camera: a ``Camera`` to undistort with, or None.
        overlay: where to draw each fit (a PNG path; with ``many``, the photo's name is
            put before its suffix), or None.
        many: whether the batch has more than one photo.
    """

    cavity: str | dict
    settings: Settings
    bounces: int | None = None
    outline: ImageEllipse | None = None
    gamma: str | float = "srgb"
    camera: Camera | None = None
    overlay: str | None = None
    many: bool = False


def expand_photos(items: Iterable[str], list_file: str | None = None) -> list[str]:
    """The photos of a batch: each item a photo, or a folder (its image files, sorted);
    then the non-empty lines of ``list_file`` (paths relative to the list's folder), if
    given. Duplicates are dropped, keeping the first.

    Raises:
        InputError: a list file that cannot be read, or no photo at all.
    """
    out = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            out += sorted(str(p) for p in path.iterdir()
                          if p.is_file() and p.suffix.lower() in SUFFIXES)
        else:
            out.append(str(item))
    if list_file is not None:
        try:
            text = Path(list_file).read_text()
        except (OSError, UnicodeDecodeError) as err:
            raise InputError(f"photo list {list_file}: cannot be read "
                             f"({getattr(err, 'strerror', None) or err})") from None
        base = Path(list_file).parent
        for line in text.splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                out.append(str(Path(line) if Path(line).is_absolute() else base / line))
    if not out:
        raise InputError("no photo to work on (a folder without image files?)")
    return list(dict.fromkeys(out))


def photo_key(path: str) -> str:
    """The first 16 hex digits of the file's SHA-256, or "" where it cannot be read."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return ""
    return h.hexdigest()[:16]


def overlay_path(template: str, photo: str, many: bool) -> str:
    """The overlay of ``photo``: ``template`` itself, or with several photos the photo's
    name put before its suffix (o.png -> o-cup1.png)."""
    if not many:
        return template
    t = Path(template)
    return str(t.with_name(f"{t.stem}-{Path(photo).stem}{t.suffix}"))


def _estimate(job, path):
    """The document of one photo that reads; raises the library's errors."""
    wall = wall_from_spec(job.cavity)
    lum = read_photo(path, gamma=job.gamma, camera=job.camera)
    if float(lum.max()) - float(lum.min()) <= 0:
        raise RunError("the photo is uniform: no cup, no caustic")
    pf = estimate_photo(lum, wall, job.settings, job.bounces, job.outline, path,
                        camera=job.camera)
    doc = dict(pf.doc)
    if job.overlay:
        target = overlay_path(job.overlay, path, job.many)
        try:
            draw_fit(target, pf)
            doc["overlay"] = {"path": target, "error": None}
        except (OSError, RunError) as err:  # the fit is kept: only the picture failed
            doc["overlay"] = {"path": target,
                              "error": getattr(err, "strerror", None) or str(err)}
    return doc


def _failure(path, err):
    """(exit code, status, reason) of a photo's failure."""
    if isinstance(err, InputError):
        return 2, "error", str(err)
    if isinstance(err, RunError):
        return 1, "failed", str(err)
    if isinstance(err, OSError):
        return 2, "error", err.strerror or str(err)
    return 1, "failed", f"internal error: {type(err).__name__}: {err}"


def run_photo(job: EstimateJob, path: str) -> dict:
    """estimate-source on one photo file, never raising.

    Returns:
        The photo's JSON document (see the README) with "photo" (the path as given),
        "key" (``photo_key``), "status" ("ok", "not converged", "failed" for work that
        failed, "error" for bad input), "exit_code" (0, 1 or 2) and, where it failed,
        "error" (the reason) and "error_type" (the exception's type). An overlay that
        could not be written is reported in "overlay" and makes the exit code 1; the fit
        is kept.
    """
    key = photo_key(path)
    try:
        configure()  # in a worker process: float64 and the shared compile cache
        doc = _estimate(job, path)
    except Exception as err:  # one photo never stops a batch, whatever went wrong
        code, status, reason = _failure(path, err)
        return {"photo": str(path), "key": key, "status": status, "exit_code": code,
                "error": reason, "error_type": type(err).__name__}
    converged = bool(doc["fit"]["converged"])
    overlay_failed = bool(doc.get("overlay") and doc["overlay"]["error"])
    doc.update(key=key, status="ok" if converged else "not converged",
               exit_code=0 if converged and not overlay_failed else 1)
    return doc


def done_keys(jsonl: str | os.PathLike) -> dict[tuple[str, str], dict]:
    """The documents already in a batch's JSON Lines file, keyed by (photo, key). Left
    out: a truncated last line (a batch killed while writing it), and a photo that failed
    by an internal error (out of memory, a bug), which a rerun tries again."""
    return {(d.get("photo"), d.get("key")): d for d in read_jsonl(jsonl)
            if isinstance(d, dict) and d.get("key")
            and not str(d.get("error", "")).startswith("internal error")}


def _start_worker():
    configure()


def estimate_photos(paths: Iterable[str], job: EstimateJob, jobs: int = 1,
                    dask: str | None = None) -> Iterator[dict]:
    """Each photo's document (``run_photo``) as it completes, in any order.

    Arguments:
        paths: the photo files. job: what they share.
        jobs: worker processes (1: this process). They share the compilation cache.
        dask: the address of a Dask distributed scheduler to send the photos to
            (``tcp://host:8786``), or None.

    Raises:
        InputError: ``dask`` given but the distributed package is not installed, or the
            scheduler cannot be reached.
    """
    paths = list(paths)
    if dask is not None:
        yield from _on_dask(paths, job, dask)
    elif jobs > 1 and len(paths) > 1:
        context = multiprocessing.get_context("spawn")  # a forked JAX runtime deadlocks
        with concurrent.futures.ProcessPoolExecutor(min(jobs, len(paths)), context,
                                                    initializer=_start_worker) as pool:
            futures = [pool.submit(run_photo, job, p) for p in paths]
            for future in concurrent.futures.as_completed(futures):
                yield future.result()
    else:
        for p in paths:
            yield run_photo(job, p)


def _on_dask(paths, job, address):
    try:
        from distributed import Client, as_completed  # optional: caustic-fit[dask]
    except ImportError:
        raise InputError("a Dask scheduler needs the distributed package: "
                         "pip install 'caustic-fit[dask]'") from None
    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError) as err:
        raise InputError(f"Dask scheduler {address}: cannot connect ({err})") from None
    with client:
        futures = client.map(run_photo, [job] * len(paths), paths, pure=False)
        for future in as_completed(futures):
            yield future.result()


CSV_COLUMNS = ("photo", "status", "reason", "from_deg", "from_deg_err", "inverse_distance",
               "inverse_distance_err", "x_mm", "x_mm_err", "y_mm", "y_mm_err",
               "light_height_mm", "light_elevation_deg", "reflectivity", "reflectivity_err",
               "rms_px", "inliers")


def csv_row(doc: dict) -> list:
    """One photo's row of ``CSV_COLUMNS`` (empty cells where there is no number)."""
    s, f = doc.get("source") or {}, doc.get("fit") or {}
    sig = s.get("sigma") or {}
    refl = doc.get("reflectivity") or {}
    light = doc.get("light") or {}
    reason = doc.get("error") or ("" if doc.get("status") == "ok" else f.get("message", ""))
    values = [doc.get("photo"), doc.get("status"), reason, s.get("from_deg"),
              sig.get("from_deg"), s.get("inverse_distance"), sig.get("inverse_distance"),
              s.get("x"), sig.get("x"), s.get("y"), sig.get("y"), light.get("height"),
              light.get("elevation_deg"), refl.get("value"), refl.get("sigma"),
              f.get("rms_px"), f.get("inliers")]
    return ["" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v
            for v in values]
