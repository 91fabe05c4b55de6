"""Bad input on every command: one line on stderr, the right exit code, no traceback, and
no output file left behind (neither the named one nor a stray temporary file).

Every case runs in-process through ``caustic_fit.cli.main`` except those that need an
environment variable read at start-up (a subprocess). ``capfd`` captures file descriptor
2 too, so a C library's own line (libpng's "libpng error: ...") counts as a second line.
None of these cases reaches a fit: each is refused before any work.
"""

import os
import stat
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from caustic_fit.cli import main
from caustic_fit.cli.args import int_at_least, ray_count
from caustic_fit.config import NO_LIMITS
from caustic_fit.files import write_atomic, write_json
from caustic_fit.specs import data_dir

CIRCLE, LAMP = "circle:radius=40", "point:x=10,y=5"
BOARD = "charuco:squares_x=7,squares_y=5,square=30,marker=22"
DEMO = (data_dir("model") / "scenes" / "demo.toml").read_text()

# Input files every case may name as {d}/NAME: text, or bytes.
CAMERA = "[camera]\nwidth = 64\nheight = 48\nfx = 50.0\nfy = 50.0\ncx = 32.0\ncy = 24.0\n"
FS_HEAD = "%YAML:1.0\n---\nimage_width: 64\nimage_height: 48\n"
K3 = ("camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
      "   data: [ 50., 0., 32., 0., 50., 24., 0., 0., 1. ]\n")
K2 = "camera_matrix: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n   data: [ 1., 0., 0., 1. ]\n"
DIST5 = ("distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
         "   data: [ 0., 0., 0., 0., 0. ]\n")
INPUTS = {
    "cam_d2.toml": CAMERA + "dist = [0.1, 0.2]\n",
    "cam_w.toml": CAMERA.replace("width = 64", "width = 800.7") + "dist = [0, 0, 0, 0, 0]\n",
    "cam_fx0.toml": CAMERA.replace("fx = 50.0", "fx = 0.0"),
    "cam_str.toml": CAMERA.replace("fx = 50.0", 'fx = "fifty"'),
    "cam_nofy.toml": CAMERA.replace("fy = 50.0\n", ""),
    "cam_size.toml": CAMERA.replace("width = 64", "width = 640"),
    "cam_nan.toml": CAMERA + "dist = [nan, 0, 0, 0, 0]\n",
    "cam_junk.toml": bytes(range(256)) * 4,
    "cam_junk.yml": bytes(range(256)) * 4,
    "cam_k2.yml": FS_HEAD + K2 + DIST5,
    "cam_nodist.yml": FS_HEAD + K3,
    "cam_wfloat.yml": FS_HEAD.replace("64", "64.5") + K3 + DIST5,
    "text.png": "this is not an image\n",
    "empty.png": b"",
    "cavity.toml": bytes(range(256)),
    "scene_rays.toml": DEMO.replace("rays = 20000000", "rays = 100000000000"),
    "scene_seed.toml": DEMO.replace("seed = 7", "seed = -1"),
    "scene_bounces.toml": DEMO.replace("bounces = 2", "bounces = 51"),
    "scene_key.toml": DEMO + "\n[extras]\nsparkle = 1.0\n",
    "scene_junk.toml": bytes(range(256)),
}
PIPELINES = {
    "p_nan.toml": "[robust]\nscale = nan\n",
    "p_azimuths.toml": "[starts]\nazimuths = 0\n",
    "p_samples.toml": "[model]\nsamples = 0\n",
    "p_samples_big.toml": "[model]\nsamples = 2000000\n",
    "p_bounces.toml": "[model]\nbounces = 1000\n",
    "p_points.toml": "[extraction]\nmax_points = -5\n",
    "p_strings.toml": '[starts]\ninverse_distances = ["near", "far"]\n',
    "p_empty_list.toml": "[starts]\ninverse_distances = []\n",
    "p_rtol.toml": "[solver]\nrtol = 0.0\n",
    "p_atol.toml": "[solver]\natol = -1e-8\n",
    "p_steps.toml": "[solver]\nmax_steps = 0\n",
    "p_keep.toml": "[starts]\nkeep = 0\n",
    "p_fraction.toml": "[extraction]\nmin_inlier_fraction = 1.5\n",
    "p_sigma.toml": "[frame]\nshift_sigma = 0.0\n",
    "p_weight.toml": "[robust]\ncoverage_weight = -1.0\n",
    "p_bool.toml": "[reflectivity]\nenabled = 1\n",
    "p_type.toml": "[solver]\nmax_steps = 'many'\n",
    "p_key.toml": "[solver]\nmaxsteps = 10\n",
    "p_table.toml": "[solvers]\nrtol = 1e-6\n",
    "p_toml.toml": "[solver\nrtol = 1e-6\n",
    "p_utf8.toml": b"[solver]\nrtol = 1e-6 # \xff\xfe\n",
}


@pytest.fixture
def d(tmp_path):
    """A folder with a 64 x 48 noise photo, a truncated PNG, a tiny one, every file of
    ``INPUTS`` and ``PIPELINES``."""
    rng = np.random.default_rng(0)
    photo = (rng.random((48, 64)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "photo.png"), photo)
    cv2.imwrite(str(tmp_path / "tiny.png"), photo[:8, :8])
    # big enough for several IDAT chunks: cut in half, libpng itself prints an error line
    ok, big = cv2.imencode(".png", (rng.random((200, 200)) * 255).astype(np.uint8))
    (tmp_path / "truncated.png").write_bytes(big.tobytes()[: big.size // 2])
    for name, content in {**INPUTS, **PIPELINES}.items():
        if isinstance(content, bytes):
            (tmp_path / name).write_bytes(content)
        else:
            (tmp_path / name).write_text(content)
    (tmp_path / "folder.json").mkdir()
    (tmp_path / "r.json").mkdir()  # render's sidecar of r.png: a folder
    (tmp_path / "afile").write_text("")
    (tmp_path / "empty").mkdir()
    (tmp_path / "dangling.json").symlink_to(tmp_path / "nowhere" / "o.json")
    return tmp_path


def _tree(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# (id, argv with {d} for the input folder, exit code, a fragment of the one line)
CASES = [
    # caustic
    ("caustic-samples-limit", ["caustic", "--cavity", CIRCLE, "--source", LAMP, "--samples",
                               "1000000000", "--json", "{d}/o.json"], 2, "at most 1,000,000"),
    ("caustic-bounces-limit", ["caustic", "--cavity", CIRCLE, "--source", LAMP, "--bounces",
                               "1000"], 2, "at most 50"),
    ("caustic-bounces-0", ["caustic", "--cavity", CIRCLE, "--source", LAMP, "--bounces", "0"],
     2, "must be >= 1"),
    ("caustic-samples-few", ["caustic", "--cavity", CIRCLE, "--source", LAMP, "--samples", "4"],
     2, "must be >= 8"),
    ("caustic-samples-word", ["caustic", "--cavity", CIRCLE, "--source", LAMP, "--samples",
                              "many"], 2, "expected an integer"),
    ("caustic-reflectivity", ["caustic", "--cavity", CIRCLE, "--source", LAMP,
                              "--reflectivity", "1.5"], 2, "must be in [0, 1]"),
    ("caustic-reflectivity-nan", ["caustic", "--cavity", CIRCLE, "--source", LAMP,
                                  "--reflectivity", "nan"], 2, "must be finite"),
    ("caustic-duplicate-key", ["caustic", "--cavity", "circle:radius=40,radius=10", "--source",
                               LAMP, "--json", "{d}/o.json"], 2, "radius is given twice"),
    ("caustic-duplicate-source-key", ["caustic", "--cavity", CIRCLE, "--source",
                                      "point:x=1,y=0,x=2"], 2, "x is given twice"),
    ("caustic-json-no-folder", ["caustic", "--cavity", CIRCLE, "--source", LAMP, "--samples",
                                "64", "--json", "{d}/nowhere/o.json"], 2, "does not exist"),
    ("caustic-json-folder", ["caustic", "--cavity", CIRCLE, "--source", LAMP, "--samples", "64",
                             "--json", "{d}/folder.json"], 2, "is a folder"),
    ("caustic-json-dangling-link", ["caustic", "--cavity", CIRCLE, "--source", LAMP,
                                    "--samples", "64", "--json", "{d}/dangling.json"], 2,
     "nowhere does not exist"),
    ("caustic-plot-no-folder", ["caustic", "--cavity", CIRCLE, "--source", LAMP, "--samples",
                                "64", "--json", "{d}/o.json", "--plot", "{d}/nowhere/o.png"],
     2, "does not exist"),
    ("caustic-method", ["caustic", "--cavity", CIRCLE, "--source", LAMP, "--method", "guess"],
     2, "invalid choice"),
    ("caustic-cavity-binary", ["caustic", "--cavity", "{d}/cavity.toml", "--source", LAMP],
     2, "cannot read"),
    ("caustic-cavity-name", ["caustic", "--cavity", "no-such-cup", "--source", LAMP], 2,
     "is not a spec"),
    ("caustic-ellipse-rotation", ["caustic", "--cavity", "ellipse:a=10,b=7,rotation_deg=3",
                                  "--source", LAMP], 2, "takes angle_deg"),
    ("caustic-polar-negative", ["caustic", "--cavity", CIRCLE, "--source",
                                "polar:from_deg=10,inverse_distance=-1"], 2, "must be >= 0"),
    ("caustic-fourier-order-1", ["caustic", "--cavity", "fourier:r0=40,c1=0.1", "--source",
                                 LAMP], 2, "orders start at 2"),
    # figures
    ("figures-samples-limit", ["figures", "--out", "{d}/figs", "--samples", "2000000"], 2,
     "at most 1,000,000"),
    ("figures-samples-few", ["figures", "--out", "{d}/figs", "--samples", "3"], 2,
     "must be >= 8"),
    ("figures-out-file", ["figures", "--out", "{d}/afile"], 2, "is a file, not a folder"),
    # render
    ("render-rays-inf", ["render", "demo", "-o", "{d}/r.png", "--rays", "inf"], 2,
     "whole number >= 1, got 'inf'"),
    ("render-rays-nan", ["render", "demo", "-o", "{d}/r.png", "--rays", "nan"], 2,
     "whole number >= 1, got 'nan'"),
    ("render-rays-limit", ["render", "demo", "-o", "{d}/r.png", "--rays", "1e20"], 2,
     "at most 10,000,000,000"),
    ("render-rays-fraction", ["render", "demo", "-o", "{d}/r.png", "--rays", "1.5"], 2,
     "whole number"),
    ("render-rays-0", ["render", "demo", "-o", "{d}/r.png", "--rays", "0"], 2, "whole number"),
    ("render-rays-word", ["render", "demo", "-o", "{d}/r.png", "--rays", "lots"], 2,
     "expected a number of rays"),
    ("render-seed-negative", ["render", "demo", "-o", "{d}/r.png", "--seed", "-1"], 2,
     "must be >= 0"),
    ("render-seed-huge", ["render", "demo", "-o", "{d}/r.png", "--seed", str(2**64)], 2,
     "must be in 0..9223372036854775807"),
    ("render-suffix", ["render", "demo", "-o", "{d}/r.txt"], 2, "expected a .png"),
    ("render-no-folder", ["render", "demo", "-o", "{d}/nowhere/r.png"], 2, "does not exist"),
    ("render-sidecar-folder", ["render", "demo", "-o", "{d}/r.png"], 2, "is a folder"),
    ("render-scene-name", ["render", "no-such-scene", "-o", "{d}/o.png"], 2, "no such scene"),
    ("render-scene-rays", ["render", "{d}/scene_rays.toml", "-o", "{d}/o.png"], 2,
     "render.rays must be at most 10,000,000,000"),
    ("render-scene-seed", ["render", "{d}/scene_seed.toml", "-o", "{d}/o.png"], 2,
     "render.seed must be in 0.."),
    ("render-scene-bounces", ["render", "{d}/scene_bounces.toml", "-o", "{d}/o.png"], 2,
     "optics.bounces must be in 0..50"),
    ("render-scene-key", ["render", "{d}/scene_key.toml", "-o", "{d}/o.png"], 2,
     "unknown key extras.sparkle"),
    ("render-scene-binary", ["render", "{d}/scene_junk.toml", "-o", "{d}/o.png"], 2,
     "cannot read scene"),
    # calibrate
    ("calibrate-board-inf", ["calibrate", "{d}/photo.png", "--board",
                             "charuco:squares_x=inf,squares_y=5,square=30,marker=22", "-o",
                             "{d}/c.toml"], 2, "every value must be finite"),
    ("calibrate-board-dict-twice", ["calibrate", "{d}/photo.png", "--board",
                                    BOARD + ",dict=DICT_4X4_50,dict=DICT_5X5_100", "-o",
                                    "{d}/c.toml"], 2, "dict is given twice"),
    ("calibrate-board-markers", ["calibrate", "{d}/photo.png", "--board",
                                 "charuco:squares_x=30,squares_y=30,square=30,marker=22", "-o",
                                 "{d}/c.toml"], 2, "450 markers, but DICT_5X5_100 has only 100"),
    ("calibrate-board-duplicate", ["calibrate", "{d}/photo.png", "--board",
                                   BOARD + ",square=31", "-o", "{d}/c.toml"], 2,
     "square is given twice"),
    ("calibrate-max-rms-nan", ["calibrate", "{d}/photo.png", "--board", BOARD, "-o",
                               "{d}/c.toml", "--max-rms", "nan"], 2, "must be finite"),
    ("calibrate-max-rms-0", ["calibrate", "{d}/photo.png", "--board", BOARD, "-o",
                             "{d}/c.toml", "--max-rms", "0"], 2, "must be > 0"),
    ("calibrate-output-no-folder", ["calibrate", "{d}/photo.png", "--board", BOARD, "-o",
                                    "{d}/nowhere/c.yml"], 2, "does not exist"),
    ("calibrate-not-an-image", ["calibrate", "{d}/text.png", "--board", BOARD, "-o",
                                "{d}/c.toml"], 2, "not a readable image"),
    ("calibrate-truncated-png", ["calibrate", "{d}/truncated.png", "--board", BOARD, "-o",
                                 "{d}/c.toml"], 2, "a truncated PNG file"),
    # ridges
    ("ridges-min-length-nan", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--min-length",
                               "nan"], 2, "--min-length: must be finite"),
    ("ridges-min-length-negative", ["ridges", "{d}/photo.png", "--cavity", CIRCLE,
                                    "--min-length", "-1"], 2, "must be >= 0"),
    ("ridges-outline-off-photo", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--outline",
                                  "100,100,20,20,0", "--json", "{d}/o.json"], 2,
     "the outline's centre (100, 100) px lies outside the 64 x 48 px photo"),
    ("ridges-outline-malformed", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--outline",
                                  "30,20,10"], 2, "five numbers"),
    ("ridges-outline-axes", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--outline",
                             "30,20,0,10,0"], 2, "must be > 0"),
    ("ridges-camera-dist-2", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                              "{d}/cam_d2.toml"], 2, "dist must hold 4, 5, 8, 12 or 14"),
    ("ridges-camera-width-fraction", ["ridges", "{d}/photo.png", "--cavity", CIRCLE,
                                      "--camera", "{d}/cam_w.toml"], 2,
     "width must be a whole number of pixels in 1..100000, got 800.7"),
    ("ridges-camera-fx-0", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                            "{d}/cam_fx0.toml"], 2, "focal lengths fx, fy must be > 0"),
    ("ridges-camera-fx-string", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                                 "{d}/cam_str.toml"], 2, "fx must be a number"),
    ("ridges-camera-missing-key", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                                   "{d}/cam_nofy.toml"], 2, "missing fy"),
    ("ridges-camera-nan", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                           "{d}/cam_nan.toml"], 2, "finite coefficients"),
    ("ridges-camera-binary-toml", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                                   "{d}/cam_junk.toml"], 2, "not a text file"),
    ("ridges-camera-binary-yml", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                                  "{d}/cam_junk.yml"], 2, "not an OpenCV FileStorage file"),
    ("ridges-camera-k-2x2", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                             "{d}/cam_k2.yml"], 2, "must be 3 x 3"),
    ("ridges-camera-no-dist", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                               "{d}/cam_nodist.yml"], 2, "missing distortion_coefficients"),
    ("ridges-camera-yml-width", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                                 "{d}/cam_wfloat.yml"], 2, "got 64.5"),
    ("ridges-camera-size", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                            "{d}/cam_size.toml"], 2, "calibrated for 640 x 48 px"),
    ("ridges-camera-absent", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--camera",
                              "{d}/none.toml"], 2, "no such file"),
    ("ridges-gamma", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--gamma", "-1"], 2,
     "gamma must be"),
    ("ridges-photo-absent", ["ridges", "{d}/none.png", "--cavity", CIRCLE], 2, "no such file"),
    ("ridges-photo-empty", ["ridges", "{d}/empty.png", "--cavity", CIRCLE], 2, "the file is empty"),
    ("ridges-photo-tiny", ["ridges", "{d}/tiny.png", "--cavity", CIRCLE], 2,
     "at least 16 x 16 px"),
    ("ridges-truncated-png", ["ridges", "{d}/truncated.png", "--cavity", CIRCLE, "--json",
                              "{d}/o.json"], 2, "a truncated PNG file"),
    ("ridges-json-no-folder", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--json",
                               "{d}/nowhere/o.json"], 2, "does not exist"),
    ("ridges-overlay-folder", ["ridges", "{d}/photo.png", "--cavity", CIRCLE, "--overlay",
                               "{d}/folder.json"], 2, "is a folder"),
    # estimate-source: the pipeline file
    *[(f"estimate-pipeline-{name[2:-5]}",
       ["estimate-source", "{d}/photo.png", "--cavity", CIRCLE, "--pipeline", f"{{d}}/{name}",
        "--json", "{d}/o.json"], 2, fragment)
      for name, fragment in [
          ("p_nan.toml", "robust.scale must be finite, got nan"),
          ("p_azimuths.toml", "starts.azimuths must be >= 1, got 0"),
          ("p_samples.toml", "model.samples must be >= 8, got 0"),
          ("p_samples_big.toml", "model.samples must be at most 1,000,000"),
          ("p_bounces.toml", "model.bounces must be at most 50"),
          ("p_points.toml", "extraction.max_points must be >= 10, got -5"),
          ("p_strings.toml", "starts.inverse_distances must be a list of numbers"),
          ("p_empty_list.toml", "inverse_distances (the number of values) must be >= 1"),
          ("p_rtol.toml", "solver.rtol must be > 0, got 0.0"),
          ("p_atol.toml", "solver.atol must be > 0, got -1e-08"),
          ("p_steps.toml", "solver.max_steps must be >= 1, got 0"),
          ("p_keep.toml", "starts.keep must be >= 1, got 0"),
          ("p_fraction.toml", "min_inlier_fraction must be in [0, 1], got 1.5"),
          ("p_sigma.toml", "frame.shift_sigma must be > 0"),
          ("p_weight.toml", "robust.coverage_weight must be >= 0"),
          ("p_bool.toml", "reflectivity.enabled must be bool"),
          ("p_type.toml", "solver.max_steps must be int"),
          ("p_key.toml", "unknown key solver.maxsteps"),
          ("p_table.toml", "unknown table [solvers]"),
          ("p_toml.toml", "not valid TOML"),
          ("p_utf8.toml", "not UTF-8 text"),
          ("none.toml", "cannot be read (No such file or directory)"),
      ]],
    # estimate-source: the photo and its options
    ("estimate-outline-off-photo", ["estimate-source", "{d}/photo.png", "--cavity", CIRCLE,
                                    "--outline", "100,100,20,20,0"], 2,
     "the outline's centre (100, 100) px lies outside the 64 x 48 px photo"),
    ("estimate-camera-dist-2", ["estimate-source", "{d}/photo.png", "--cavity", CIRCLE,
                                "--camera", "{d}/cam_d2.toml"], 2, "dist must hold"),
    ("estimate-cavity-duplicate", ["estimate-source", "{d}/photo.png", "--cavity",
                                   "circle:radius=40,radius=10"], 2, "radius is given twice"),
    ("estimate-json-no-folder", ["estimate-source", "{d}/photo.png", "--cavity", CIRCLE,
                                 "--json", "{d}/nowhere/o.json"], 2, "does not exist"),
    ("estimate-truncated-png", ["estimate-source", "{d}/truncated.png", "--cavity", CIRCLE],
     2, "a truncated PNG file"),
    # fit-cavity
    ("fit-cavity-order-1", ["fit-cavity", "{d}/photo.png", "--cavity", CIRCLE, "--family",
                            "fourier:order=1"], 2, "order must be an integer in 2..32"),
    ("fit-cavity-family", ["fit-cavity", "{d}/photo.png", "--cavity", CIRCLE, "--family",
                           "square"], 2, "expected 'ellipse' or 'fourier:order=K'"),
    ("fit-cavity-pipeline", ["fit-cavity", "{d}/photo.png", "--cavity", CIRCLE, "--family",
                             "ellipse", "--pipeline", "{d}/p_keep.toml"], 2,
     "starts.keep must be >= 1"),
    ("fit-cavity-camera", ["fit-cavity", "{d}/photo.png", "--cavity", CIRCLE, "--family",
                           "ellipse", "--camera", "{d}/cam_w.toml"], 2, "got 800.7"),
    ("fit-cavity-order-inf", ["fit-cavity", "{d}/photo.png", "--cavity", CIRCLE,
                              "--family", "fourier:order=inf"], 2,
     "order must be an integer in 2..32"),
    ("fit-cavity-order-nan", ["fit-cavity", "{d}/photo.png", "--cavity", CIRCLE,
                              "--family", "fourier:order=nan"], 2,
     "order must be an integer in 2..32"),
    ("estimate-bounces-limit", ["estimate-source", "{d}/photo.png", "--cavity", CIRCLE,
                                "--bounces", "1000"], 2, "must be at most 50"),
    ("estimate-jobs-zero", ["estimate-source", "{d}/photo.png", "--cavity", CIRCLE,
                            "--jobs", "0"], 2, "must be >= 1"),
    ("estimate-resume-alone", ["estimate-source", "{d}/photo.png", "--cavity", CIRCLE,
                               "--resume"], 2, "--resume needs --jsonl"),
    ("estimate-empty-folder", ["estimate-source", "{d}/empty", "--cavity", CIRCLE], 2,
     "no photo to work on"),
    ("roundtrip-json-folder", ["roundtrip", "demo", "--json", "/nonexistent/r.json"], 2,
     "the folder /nonexistent does not exist"),
    # roundtrip
    ("roundtrip-rays-inf", ["roundtrip", "demo", "--rays", "inf"], 2, "got 'inf'"),
    ("roundtrip-rays-limit", ["roundtrip", "demo", "--rays", "1e11"], 2,
     "at most 10,000,000,000"),
    ("roundtrip-repeats-0", ["roundtrip", "demo", "--repeats", "0"], 2, "must be >= 1"),
    ("roundtrip-scene-name", ["roundtrip", "no-such-scene", "--json", "{d}/o.json"], 2,
     "no such scene"),
    ("roundtrip-scene-rays", ["roundtrip", "{d}/scene_rays.toml"], 2, "render.rays must be at most"),
    ("roundtrip-pipeline", ["roundtrip", "demo", "--pipeline", "{d}/p_nan.toml"], 2,
     "robust.scale must be finite"),
    # demo
    ("demo-out-absent", ["demo", "--out", "{d}/nowhere"], 2, "no such folder"),
    ("demo-out-file", ["demo", "--out", "{d}/afile"], 2, "no such folder"),
    # the command line itself
    ("no-command", [], 2, "required"),
    ("unknown-command", ["fit-everything"], 2, "invalid choice"),
    ("missing-cavity", ["ridges", "{d}/photo.png"], 2, "--cavity"),
]


def _case_id(case):
    return case.values[0] if hasattr(case, "values") else case[0]


@pytest.mark.parametrize("name, argv, code, fragment", CASES, ids=list(map(_case_id, CASES)))
def test_bad_input_is_one_line_and_no_output(capfd, d, name, argv, code, fragment):
    before = _tree(d)
    got = main([a.replace("{d}", str(d)) for a in argv])
    out, err = capfd.readouterr()
    lines = err.strip().splitlines()
    assert got == code, err
    assert len(lines) == 1, err
    assert "Traceback" not in err and "internal error" not in err
    assert fragment in lines[0], lines[0]
    assert _tree(d) == before  # no output, and no stray temporary file


def test_the_outline_off_the_photo_is_the_same_line_in_ridges_and_estimate_source(capfd, d):
    lines = []
    for command in ("ridges", "estimate-source"):
        assert main([command, str(d / "photo.png"), "--cavity", CIRCLE, "--outline",
                     "100,100,20,20,0"]) == 2
        lines.append(capfd.readouterr().err.strip())
    assert lines[0] == lines[1]
    assert "--outline" in lines[0] and str(d / "photo.png") in lines[0]


def test_the_size_limits_lift_with_the_environment_variable(monkeypatch):
    with pytest.raises(Exception, match="at most 10,000,000,000"):
        ray_count("2e10")
    with pytest.raises(Exception, match="at most 1,000,000"):
        int_at_least(8, 1_000_000)("1000001")
    monkeypatch.setenv(NO_LIMITS, "1")
    assert ray_count("2e10") == 20_000_000_000
    assert int_at_least(8, 1_000_000)("1000001") == 1_000_001
    monkeypatch.setenv(NO_LIMITS, "0")  # 0 keeps them
    with pytest.raises(Exception, match="at most"):
        ray_count("2e10")


def _cli(env, *argv):
    env = dict(os.environ, **env)
    return subprocess.run([sys.executable, "-m", "caustic_fit", *argv], capture_output=True,
                          text=True, env=env, timeout=120)


@pytest.mark.parametrize("value, fragment", [
    ("{d}/afile", "is a file, not a folder"),
    ("{d}/afile/cache", "cannot be made (Not a directory)"),
])
def test_a_bad_cache_folder_is_one_line_and_exit_2(d, value, fragment):
    done = _cli({"CAUSTIC_FIT_CACHE": value.replace("{d}", str(d))}, "caustic", "--cavity",
                CIRCLE, "--source", LAMP, "--samples", "64")
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and "CAUSTIC_FIT_CACHE" in lines[0] and fragment in lines[0]


# The output files themselves (files.write_atomic).

@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_a_new_file_gets_the_umask_s_mode(tmp_path, mask, mode):
    old = os.umask(mask)
    try:
        write_json({"a": 1}, tmp_path / "o.json")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "o.json").stat().st_mode) == mode


def test_a_replaced_file_keeps_its_mode(tmp_path):
    path = tmp_path / "o.json"
    path.write_text("old")
    path.chmod(0o640)
    write_json({"a": 1}, path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640 and path.read_text() == '{\n "a": 1\n}\n'


def test_a_link_is_followed_and_kept(tmp_path):
    (tmp_path / "real").mkdir()
    link = tmp_path / "o.json"
    link.symlink_to(tmp_path / "real" / "o.json")
    write_json({"a": 1}, link)
    assert link.is_symlink() and (tmp_path / "real" / "o.json").read_text().startswith("{")
    write_json({"a": 2}, link)  # an existing target too
    assert link.is_symlink() and '"a": 2' in link.read_text()
    assert _tree(tmp_path) == ["o.json", "real", "real/o.json"]


def test_a_fifo_is_written_into_not_replaced(tmp_path):
    fifo = tmp_path / "o.json"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()))
    reader.start()
    write_json({"a": 1}, fifo)
    reader.join(10)
    assert got == ['{\n "a": 1\n}\n'] and stat.S_ISFIFO(fifo.stat().st_mode)
    assert _tree(tmp_path) == ["o.json"]


def test_a_failed_write_names_the_users_path_and_leaves_nothing(tmp_path):
    with pytest.raises(OSError) as err:
        write_json({"a": 1}, tmp_path / "nowhere" / "o.json")
    assert err.value.filename == str(tmp_path / "nowhere" / "o.json")

    def fail(f):
        f.write(b"half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError) as err:
        write_atomic(tmp_path / "o.json", fail)
    assert err.value.filename == str(tmp_path / "o.json")
    with pytest.raises(IsADirectoryError):
        write_atomic(tmp_path, lambda f: None)
    assert _tree(tmp_path) == []


def test_the_json_goes_to_dev_stdout(capfd, tmp_path):
    if not Path("/dev/stdout").exists():
        pytest.skip("no /dev/stdout")
    assert main(["caustic", "--cavity", CIRCLE, "--source", LAMP, "--samples", "16",
                 "--json", "/dev/stdout"]) == 0
    out, err = capfd.readouterr()
    assert out.startswith("{") and not err
