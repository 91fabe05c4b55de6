"""Batches that never lose a result: streamed JSON Lines, resume after SIGKILL, failures
recorded per photo, the CSV table, a failed overlay that keeps its fit.

The photos are copies of one render with known truth (test_pipeline's interior lamp);
the references are the render's scene and the files themselves, never the code's own
earlier output.
"""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from caustic_fit import pipeline, render
from caustic_fit.cli import main
from caustic_fit.cli.batch import exit_code, report_failure
from caustic_fit.pipeline.batch import EstimateJob, expand_photos, run_photo
from caustic_fit.records import read_jsonl

SCENE = {
    "cavity": {"kind": "circle", "radius": 40.0},
    "source": {"kind": "point", "x": 12.0, "y": 6.0, "height": 35.0},
    "optics": {"reflectivity": 0.85, "bounces": 2}, "scene": {"wall_height": 70.0},
    "camera": {"kind": "orthographic", "width": 500, "height": 500, "px_per_mm": 5.5},
    "render": {"rays": 8_000_000, "seed": 2}}
# A cheaper fit than the packaged one: fewer points, no reflectivity (not under test here).
SETTINGS = "[extraction]\nmax_points = 512\n[reflectivity]\nenabled = false\n"
COMMON = ["--cavity", "circle:radius=40", "--bounces", "2", "--gamma", "2.2"]


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """Ten photos: eight copies of the render, a text file and a truncated PNG named
    .png (20% corrupt), and the settings file."""
    folder = tmp_path_factory.mktemp("batch")
    scene = render.parse_scene(SCENE)
    good = folder / "cup-0.png"
    render.write_image(good, render.render(scene).image, scene)
    for k in range(1, 8):
        shutil.copy(good, folder / f"cup-{k}.png")
    (folder / "cup-8.png").write_text("not a photo\n")
    (folder / "cup-9.png").write_bytes(good.read_bytes()[:2000])
    settings = folder / "fast.toml"
    settings.write_text(SETTINGS)
    return folder, sorted(str(p) for p in folder.glob("cup-*.png")), settings


def test_a_batch_with_corrupt_photos_keeps_every_good_result(batch, tmp_path, capsys):
    folder, photos, settings = batch
    out = {k: tmp_path / f"r.{k}" for k in ("jsonl", "csv", "json")}
    code = main(["estimate-source", str(folder), *COMMON, "--pipeline", str(settings),
                 "--jsonl", str(out["jsonl"]), "--csv", str(out["csv"]),
                 "--json", str(out["json"])])
    err = capsys.readouterr().err
    assert code == 2  # the worst photo's: two are not images (bad input)
    records = read_jsonl(out["jsonl"])
    assert sorted(r["photo"] for r in records) == photos
    by = {r["photo"]: r for r in records}
    for p in photos[:8]:
        s = by[p]["source"]
        assert by[p]["status"] == "ok" and s["kind"] == "point"
        assert abs(s["x"] - 12.0) < 0.5 and abs(s["y"] - 6.0) < 0.5  # the render's lamp
    for p, reason in zip(photos[8:], ("not a readable image", "a truncated PNG")):
        assert by[p]["status"] == "error" and by[p]["exit_code"] == 2  # the command's code
        assert reason in by[p]["error"] and f"{p}" in err
    rows = list(csv.DictReader(out["csv"].open()))
    assert [r["photo"] for r in rows] == photos
    assert {r["status"] for r in rows} == {"ok", "error"}
    assert all(float(r["x_mm_err"]) > 0 for r in rows[:8]) and rows[8]["x_mm"] == ""
    summary = json.loads(out["json"].read_text())["summary"]
    assert summary == {"photos": 10, "ok": 8, "failed": 2}


def test_a_killed_batch_resumes_where_it_stopped(batch, tmp_path, capsys):
    """SIGKILL once three results are on disk; the rerun with --resume keeps those lines
    byte for byte (they are not recomputed) and adds each other photo exactly once."""
    folder, photos, settings = batch
    jsonl = tmp_path / "r.jsonl"
    argv = ["estimate-source", str(folder), *COMMON, "--pipeline", str(settings),
            "--jsonl", str(jsonl)]
    proc = subprocess.Popen([sys.executable, "-m", "caustic_fit", *argv],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if jsonl.is_file() and jsonl.read_bytes().count(b"\n") >= 3:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = jsonl.read_bytes()
    done = before.count(b"\n")
    assert 3 <= done < 10, "the batch finished before it could be killed"
    complete = before[: before.rfind(b"\n") + 1]  # a line cut by the kill is redone
    code = main([*argv, "--resume"])
    err = capsys.readouterr().err
    assert code == 2
    assert f"resume: {done} of 10 photos already done" in err
    after = jsonl.read_bytes()
    assert after.startswith(complete)
    records = read_jsonl(jsonl)
    assert sorted(r["photo"] for r in records) == photos  # each exactly once


def test_a_changed_photo_is_redone_on_resume(batch, tmp_path, capsys):
    folder, photos, settings = batch
    sub = tmp_path / "two"
    sub.mkdir()
    for p in photos[8:]:  # the two corrupt ones: no fit needed
        shutil.copy(p, sub)
    jsonl = tmp_path / "r.jsonl"
    argv = ["estimate-source", str(sub), *COMMON, "--jsonl", str(jsonl)]
    assert main(argv) == 2
    (sub / "cup-8.png").write_text("changed, still not a photo\n")
    assert main([*argv, "--resume"]) == 2
    err = capsys.readouterr().err
    assert "resume: 1 of 2 photos already done" in err
    assert len(read_jsonl(jsonl)) == 3  # the changed photo's new record appended


def test_a_failed_overlay_is_reported_and_the_fit_kept(batch, tmp_path):
    _, photos, settings = batch
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    job = EstimateJob("circle:radius=40", pipeline.load_settings("estimate-source", settings),
                      bounces=2, gamma=2.2, overlay=str(blocker / "o.png"))
    doc = run_photo(job, photos[0])
    assert doc["status"] == "ok" and exit_code(doc) == 1
    assert abs(doc["source"]["x"] - 12.0) < 0.5
    assert doc["overlay"]["path"] == str(blocker / "o.png") and doc["overlay"]["error"]


def test_photos_from_folders_and_list_files(batch, tmp_path):
    folder, photos, _ = batch
    listing = tmp_path / "list.txt"
    listing.write_text(f"# two more\n{photos[0]}\n\n{photos[1]}\n")
    assert expand_photos([str(folder)]) == photos
    assert expand_photos([photos[2]], str(listing)) == [photos[2], photos[0], photos[1]]


@pytest.mark.parametrize("argv, message", [
    (["--resume"], "--resume needs --jsonl"),
    (["--jsonl", "/nonexistent/r.jsonl"], "the folder /nonexistent does not exist"),
    (["--csv", "/nonexistent/r.csv"], "the folder /nonexistent does not exist"),
    (["--overlay", "/nonexistent/o.png"], "the folder /nonexistent does not exist"),
])
def test_batch_options_are_checked_before_any_work(batch, argv, message, capsys):
    _, photos, _ = batch
    t = time.perf_counter()
    code = main(["estimate-source", photos[0], *COMMON, *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err
    assert time.perf_counter() - t < 5  # refused before the photo was fitted


def test_photos_go_to_a_dask_cluster_and_come_back(batch, tmp_path, capsys):
    """The two corrupt photos through a local Dask cluster: each comes back as its own
    record, by the same rules as in this process (no fit needed to show the plumbing)."""
    distributed = pytest.importorskip("distributed")
    _, photos, _ = batch
    jsonl = tmp_path / "r.jsonl"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        code = main(["estimate-source", *photos[8:], *COMMON, "--jsonl", str(jsonl),
                     "--dask", cluster.scheduler_address])
    capsys.readouterr()
    assert code == 2
    records = {r["photo"]: r for r in read_jsonl(jsonl)}
    assert sorted(records) == photos[8:]
    assert "not a readable image" in records[photos[8]]["error"]
    assert "a truncated PNG" in records[photos[9]]["error"]


def test_worker_processes_return_every_record(batch, tmp_path, capsys):
    """--jobs 2: the job (an outline by hand among it) pickled to two spawned workers,
    every photo's record back once, in the input's order in the table."""
    _, photos, _ = batch
    out = tmp_path / "r.csv"
    code = main(["estimate-source", *photos[8:], photos[8], *COMMON, "--outline",
                 "250,250,200,200,0", "--jobs", "2", "--csv", str(out)])
    capsys.readouterr()
    assert code == 2
    rows = list(csv.DictReader(out.open()))
    assert [r["photo"] for r in rows] == photos[8:]  # the photo given twice counts once
    assert [r["status"] for r in rows] == ["error", "error"]


@pytest.mark.parametrize("argv, message", [
    (["--json", "-", "--csv", "-"], "only one of them can go to stdout"),
    (["--jsonl", "-"], "the records need a file"),
    (["--jobs", "2", "--dask", "tcp://127.0.0.1:1"], "not allowed with argument"),
    (["--dask", "not-an-address"], "Dask scheduler not-an-address: cannot connect"),
])
def test_conflicting_batch_options_are_refused(batch, argv, message, capsys):
    _, photos, _ = batch
    code = main(["estimate-source", *photos[8:], *COMMON, *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err, err


def test_resume_redoes_the_photos_when_the_settings_change(batch, tmp_path, capsys):
    _, photos, _ = batch
    jsonl = tmp_path / "r.jsonl"
    argv = ["estimate-source", *photos[8:], "--cavity", "circle:radius=40", "--jsonl",
            str(jsonl)]
    assert main(argv) == 2
    assert main([*argv, "--resume"]) == 2
    assert "resume: 2 of 2 photos already done" in capsys.readouterr().err
    assert main([*argv, "--resume", "--gamma", "linear"]) == 2
    assert "resume:" not in capsys.readouterr().err  # another transfer curve: redone
    assert len(read_jsonl(jsonl)) == 4


def test_an_ambiguous_fit_exits_1_and_says_so(capsys):
    """An answer refused as ambiguous (``pipeline.estimate.ambiguity_checked``) is a
    failed photo with its own status and line, not a fit that did not converge."""
    message = ("ambiguous: two lights fit the ridges comparably (from_deg 10.0, "
               "inverse_distance 1.600; from_deg 190.0, inverse_distance 0.000)")
    doc = {"photo": "cup.png", "status": "ambiguous", "exit_code": 1,
           "fit": {"converged": False, "ambiguous": True, "message": message}}
    assert exit_code(doc) == 1
    report_failure(doc)
    err = capsys.readouterr().err
    assert err == f"caustic-fit: failed: cup.png: {message}\n"
