"""The ``caustic-fit caustic`` command: JSON schema, bad input, exit codes."""

import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from caustic_fit.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_caustic_json_has_every_bounce_as_runs_of_drawn_points(capsys, tmp_path):
    path = tmp_path / "c.json"
    code, _, err = run(capsys, "caustic", "--cavity", "circle:radius=10", "--source",
                       "point:x=6,y=0", "--bounces", "3", "--reflectivity", "0.7",
                       "--samples", "720", "--json", str(path))
    assert code == 0, err
    doc = json.loads(path.read_text())
    assert doc["cavity"]["kind"] == "circle" and doc["cavity"]["radius"] == 10.0
    assert doc["source"]["inverse_distance"] == pytest.approx(10 / 6)
    assert [b["n"] for b in doc["bounces"]] == [1, 2, 3]
    assert [b["intensity"] for b in doc["bounces"]] == pytest.approx([0.7, 0.49, 0.343])
    grid = -np.pi + 2 * np.pi * np.arange(720) / 720
    for bounce in doc["bounces"]:
        for seg in bounce["segments"]:
            theta, pts = np.array(seg["theta"]), np.array(seg["points"])
            assert pts.shape == (theta.size, 2)
            # theta values are grid points, consecutive modulo the turn.
            j = np.rint((theta + np.pi) / (2 * np.pi / 720)).astype(int)
            np.testing.assert_allclose(grid[j], theta, atol=1e-12)
            assert np.all(np.diff(j) % 720 == 1)
            assert np.all(np.hypot(*pts.T) <= 10 + 1e-9)  # drawn points lie inside the wall


def test_a_source_at_the_centre_of_a_circle_focuses_at_the_centre(capsys):
    code, out, err = run(capsys, "caustic", "--cavity", "circle:radius=10,cx=2,cy=1",
                         "--source", "point:x=2,y=1", "--bounces", "2", "--samples", "64",
                         "--json", "-")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["source"]["inverse_distance"] is None  # R / 0: documented as null
    for bounce in doc["bounces"]:
        pts = np.concatenate([np.array(s["points"]) for s in bounce["segments"]])
        assert len(pts) == 64
        np.testing.assert_allclose(pts, [[2.0, 1.0]] * 64, atol=1e-12)


def test_plot_is_written(capsys, tmp_path):
    png = tmp_path / "c.png"
    code, _, err = run(capsys, "caustic", "--cavity", "ellipse:a=10,b=7,angle_deg=20",
                       "--source", "parallel:from_deg=200", "--bounces", "2",
                       "--samples", "256", "--plot", str(png))
    assert code == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.suffix == ".tmp"]


@pytest.mark.parametrize(
    "cavity, source, extra, match",
    [
        ("fourier:r0=10,c2=3.6", "point:x=0,y=0", [], r"not convex: .*theta = "),
        ("circle:radius=10", "point:x=10,y=0", [], "lies on the wall"),
        ("ellipse:a=10,b=8", "point:x=0,y=8", [], "lies on the wall"),
        ("circle:radius=nan", "point:x=0,y=0", [], "must be finite"),
        ("circle:radius=10", "point:x=inf,y=0", [], "must be finite"),
        ("circle:radius=-3", "point:x=0,y=0", [], "must be positive"),
        ("circle radius=10", "point:x=0,y=0", [], "is not a spec"),
        ("circle:radius=10,", "point:", [], "missing x, y"),
        (":radius=10", "point:x=0,y=0", [], "malformed spec"),
        ("circle:radius", "point:x=0,y=0", [], "not KEY=VALUE"),
        ("circle:radius=ten", "point:x=0,y=0", [], "not a number"),
        ("square:side=3", "point:x=0,y=0", [], "unknown cavity kind"),
        ("circle:radius=10,b=3", "point:x=0,y=0", [], "unknown key b"),
        ("circle:radius=10", "point:x=1", [], "missing y"),
        ("fourier:r0=10,c1=0.2", "point:x=0,y=0", [], "orders start at 2"),
        ("circle:radius=10", "point:x=0,y=0", ["--bounces", "0"], "must be >= 1"),
        ("circle:radius=10", "point:x=0,y=0", ["--reflectivity", "1.5"], r"in \[0, 1\]"),
        ("no-such-cavity.toml", "point:x=0,y=0", [], "no such file"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, cavity, source, extra, match):
    code, out, err = run(capsys, "caustic", "--cavity", cavity, "--source", source, *extra)
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err
    assert re.search(match, err), err


def test_packaged_cavity_names_resolve(capsys):
    code, out, err = run(capsys, "caustic", "--cavity", "cup-4cm", "--source",
                         "point:x=0,y=20", "--samples", "64", "--json", "-")
    assert code == 0, err
    assert json.loads(out)["cavity"]["radius"] == 40.0


@pytest.mark.skipif(shutil.which("caustic-fit") is None and not os.path.exists(
    os.path.join(os.path.dirname(sys.executable), "caustic-fit")), reason="command not installed")
def test_installed_command_reports_bad_input_without_a_traceback(tmp_path):
    exe = shutil.which("caustic-fit") or os.path.join(os.path.dirname(sys.executable), "caustic-fit")
    proc = subprocess.run([exe, "caustic", "--cavity", "fourier:r0=10,c2=3.6", "--source",
                           "point:x=0,y=0"], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


def test_no_outline_is_exit_1_and_the_line_names_the_flag_that_mends_it(capsys, tmp_path):
    """A photo of noise has no cup: the library says no outline was found, and the
    command line adds the flag that gives it by hand (library errors name no flag)."""
    import cv2

    path = tmp_path / "noise.png"
    rng = np.random.default_rng(0)
    cv2.imwrite(str(path), rng.integers(0, 255, (200, 200), dtype=np.uint8))
    code, _, err = run(capsys, "estimate-source", str(path), "--cavity", "circle:radius=40")
    assert code == 1 and err.count("\n") == 1
    assert "no outline of a cup floor" in err and "--outline cx,cy,a,b,angle_deg" in err
