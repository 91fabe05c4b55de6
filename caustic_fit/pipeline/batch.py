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
import json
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
from caustic_fit.photo.focal import exif_35mm, focal_prior
from caustic_fit.photo.image import SUFFIXES, read_photo, require_contrast
from caustic_fit.pipeline.estimate import estimate_photo
from caustic_fit.pipeline.settings import Settings
from caustic_fit.records import read_jsonl
from caustic_fit.specs import wall_from_spec

__all__ = ["CSV_COLUMNS", "EstimateJob", "csv_row", "done_keys", "estimate_photos",
           "expand_photos", "job_digest", "overlay_path", "photo_key", "run_photo"]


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
        rim_height: the rim's height above the caustic plane (cavity units), or None.
    """

    cavity: str | dict
    settings: Settings
    bounces: int | None = None
    outline: ImageEllipse | None = None
    gamma: str | float = "srgb"
    camera: Camera | None = None
    overlay: str | None = None
    many: bool = False
    rim_height: float | None = None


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
    seen, unique = set(), []
    for path in out:  # a.png and ./a.png are one photo
        real = os.path.realpath(path)
        if real not in seen:
            seen.add(real)
            unique.append(path)
    return unique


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


def job_digest(job: EstimateJob) -> str:
    """16 hex digits that change with everything of ``job`` that changes a result (the
    cavity, the settings, the bounces, the outline, the transfer curve, the camera), so
    that a resumed batch redoes its photos when any of them changed."""
    camera = None if job.camera is None else (job.camera.K.tolist(), job.camera.dist.tolist(),
                                              list(job.camera.size))
    outline = None if job.outline is None else job.outline.to_dict()
    text = json.dumps([job.cavity, dataclasses.asdict(job.settings), job.bounces, outline,
                       job.gamma, camera, job.rim_height], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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
    require_contrast(lum)
    # An oblique view without a camera file reads its focal length off the photo, with the
    # file's EXIF focal length (or a phone's typical one) as the prior.
    camera = job.camera or focal_prior(lum.shape, exif_35mm(path))
    pf = estimate_photo(lum, wall, job.settings, job.bounces, job.outline, path,
                        camera=camera, rim_height=job.rim_height)
    doc = dict(pf.doc)
    if job.overlay:
        target = overlay_path(job.overlay, path, job.many)
        try:
            draw_fit(target, pf)
            doc["overlay"] = {"path": target, "error": None}
        except Exception as err:  # the fit is kept: only the picture failed
            doc["overlay"] = {"path": target,
                              "error": getattr(err, "strerror", None) or str(err)}
    return doc


def _failure(err):
    """(status, reason) of a photo's failure: "error" for bad input, else "failed"."""
    if isinstance(err, InputError):
        return "error", str(err)
    if isinstance(err, RunError):
        return "failed", str(err)
    if isinstance(err, OSError):
        return "error", err.strerror or str(err)
    return "failed", f"internal error: {type(err).__name__}: {err}"


def run_photo(job: EstimateJob, path: str, photo: str | None = None) -> dict:
    """estimate-source on one photo file, never raising.

    Arguments:
        job: what the batch's photos share. path: the file. photo: its name in the
            document (default ``path``; a worker elsewhere gets an absolute path).

    Returns:
        The photo's JSON document (see the README) with "photo", "key" (``photo_key``),
        "job" (``job_digest``) and "status": "ok", "not converged", "ambiguous", "failed" (the work
        failed) or "error" (bad input); where it failed, "error" (the reason) and
        "error_type" (the exception's class). An overlay that could not be written is
        reported in "overlay" and the fit kept.
    """
    photo = str(path) if photo is None else photo
    head = {"photo": photo, "key": photo_key(path), "job": job_digest(job)}
    try:
        configure()  # in a worker process: float64 and the shared compile cache
        doc = _estimate(job, path)
    except Exception as err:  # one photo never stops a batch, whatever went wrong
        status, reason = _failure(err)
        return {**head, "status": status, "error": reason, "error_type": type(err).__name__}
    status = ("ok" if doc["fit"]["converged"] else
              "ambiguous" if doc["fit"].get("ambiguous") else "not converged")
    return {**doc, **head, "status": status}


def done_keys(jsonl: str | os.PathLike, job: EstimateJob) -> dict[tuple[str, str], dict]:
    """The documents already in a batch's JSON Lines file for ``job``, keyed by (photo,
    key). Left out: a truncated line (a batch killed while writing it), a record of other
    settings (``job_digest``), and a photo that failed by an internal error (out of
    memory, a bug), which a rerun tries again."""
    digest = job_digest(job)
    return {(d.get("photo"), d.get("key")): d for d in read_jsonl(jsonl)
            if isinstance(d, dict) and d.get("key") and d.get("job") == digest
            and not str(d.get("error", "")).startswith("internal error")}


def estimate_photos(paths: Iterable[str], job: EstimateJob, jobs: int = 1,
                    dask: str | None = None) -> Iterator[dict]:
    """Each photo's document (``run_photo``) as it completes, in any order.

    Arguments:
        paths: the photo files. job: what they share.
        jobs: worker processes (1: this process). They share the compilation cache.
        dask: the address of a Dask distributed scheduler to send the photos to
            (``tcp://host:8786``), or None.

    Returns:
        An iterator of documents, one per photo. A worker process that dies (killed for
        memory) gives its photos documents of status "failed" ("internal error").

    Raises:
        InputError: at once, before any photo, where ``dask`` is given but the
            distributed package is not installed or the scheduler cannot be reached.
    """
    paths = list(paths)
    if dask is not None:
        return _on_dask(_connect(dask), paths, job)
    if jobs > 1 and len(paths) > 1:
        return _in_processes(paths, job, min(jobs, len(paths)))
    return (run_photo(job, p) for p in paths)


def _in_processes(paths, job, workers):
    # spawn: a forked JAX runtime deadlocks
    pool = concurrent.futures.ProcessPoolExecutor(workers, multiprocessing.get_context("spawn"))
    try:
        futures = {pool.submit(run_photo, job, p): p for p in paths}
        for future in concurrent.futures.as_completed(futures):
            try:
                yield future.result()
            except concurrent.futures.process.BrokenProcessPool as err:
                yield {"photo": futures[future], "key": photo_key(futures[future]),
                       "job": job_digest(job), "status": "failed",
                       "error": f"internal error: {type(err).__name__}: a worker process "
                       "died (out of memory?)", "error_type": type(err).__name__}
    finally:  # an interrupted batch does not wait for the photos it will never read
        pool.shutdown(wait=True, cancel_futures=True)


def _connect(address):
    try:
        from distributed import Client  # optional: caustic-fit[dask]
    except ImportError:
        raise InputError("a Dask scheduler needs the distributed package: "
                         "pip install 'caustic-fit[dask]'") from None
    try:
        return Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as err:
        raise InputError(f"Dask scheduler {address}: cannot connect ({err})") from None


def _on_dask(client, paths, job):
    from distributed import as_completed

    with client:
        shared = client.scatter(job, broadcast=True)
        # absolute paths: the workers may run in other folders (the names stay as given)
        futures = client.map(run_photo, [shared] * len(paths),
                             [os.path.abspath(p) for p in paths], paths, pure=False)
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
