"""estimate-source end to end on a render with known truth; the pipeline files; bad input.

The reference is the renderer's scene (its source position), never the fit itself.
"""

import dataclasses
import json
import math

import numpy as np
import pytest

from caustic_fit import pipeline, render
from caustic_fit.cli import main
from caustic_fit.errors import InputError
from caustic_fit.specs import data_dir

# The interior-lamp benchmark scene (R = 260 px, 600 x 600 px, three bounces), with
# fewer rays: enough for a ridge scatter of a few tenths of a px.
SCENE = {
    "cavity": {"kind": "circle", "radius": 40.0},
    "source": {"kind": "point", "x": 12.0, "y": 6.0, "height": 35.0},
    "optics": {"reflectivity": 0.85, "bounces": 3}, "scene": {"wall_height": 70.0},
    "camera": {"kind": "orthographic", "width": 600, "height": 600, "px_per_mm": 6.5},
    "render": {"rays": 12_000_000, "seed": 1}}


# The pipeline override with the light's 3D window.
LIGHT_3D = data_dir("pipelines") / "light-3d.toml"


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def photo(tmp_path_factory):
    scene = render.parse_scene(SCENE)
    path = tmp_path_factory.mktemp("photo") / "interior.png"
    render.write_image(path, render.render(scene).image, scene)
    return path


def test_estimate_source_finds_the_rendered_lamp(capsys, photo, tmp_path):
    out = tmp_path / "fit.json"
    overlay = tmp_path / "fit.png"
    code, text, err = run(capsys, "estimate-source", photo, "--cavity", "circle:radius=40",
                          "--bounces", 3, "--gamma", 2.2, "--json", out, "--overlay", overlay)
    assert code == 0, err
    doc = json.loads(out.read_text())  # allow_nan=False on writing: no NaN in it
    s, f = doc["source"], doc["fit"]
    assert s["kind"] == "point" and s["inside"] and f["converged"] and f["bounces"] == 3
    # The acceptance bound for interior lamps (1.5 px, 6.5 px per mm).
    error_px = math.hypot(s["x"] - 12.0, s["y"] - 6.0) * 6.5
    assert error_px <= 1.5, (error_px, s)
    assert s["inverse_distance"] == pytest.approx(40 / math.hypot(12, 6), abs=0.01)
    # The source's pixel: the camera puts the cavity's origin at the image centre.
    assert doc["source_px"] == pytest.approx([299.5 + 12 * 6.5, 299.5 - 6 * 6.5], abs=1.5)
    assert 0 < s["sigma"]["x"] < 0.5 and 0 < s["sigma"]["from_deg"] < 1
    assert f["rms_px"] < 1.0 and f["inliers"] > 0.8 * f["points"]
    assert f["cost"] <= f["start_cost"]
    assert overlay.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "source (" in text


def test_a_fit_that_runs_out_of_steps_is_reported_not_converged(capsys, photo, tmp_path):
    settings = tmp_path / "p.toml"
    settings.write_text("[solver]\nmax_steps = 2\n")
    out = tmp_path / "fit.json"
    code, _, err = run(capsys, "estimate-source", photo, "--cavity", "circle:radius=40",
                       "--bounces", 3, "--gamma", 2.2, "--pipeline", settings, "--json", out)
    assert code == 1
    assert "did not converge" in err and "maximum number of steps" in err
    assert "raise it in the pipeline settings" in err  # what to do
    assert "--outline" in err  # the outline was searched for: it may be the wrong one
    doc = json.loads(out.read_text())
    assert doc["outline"]["by_hand"] is False
    assert doc["fit"]["converged"] is False and "maximum number of steps" in doc["fit"]["message"]


def test_one_bad_photo_does_not_lose_the_batch(capsys, photo, tmp_path):
    bad = tmp_path / "notes.png"
    bad.write_text("not an image")
    out = tmp_path / "fits.json"
    code, _, err = run(capsys, "estimate-source", bad, photo, "--cavity", "circle:radius=40",
                       "--bounces", 3, "--gamma", 2.2, "--json", out)
    assert code == 2
    # a batch's progress goes to stderr as plain lines when it is no terminal
    said = [ln for ln in err.splitlines() if not ln.startswith("estimate-source: ")]
    assert len(said) == 1 and "notes.png" in said[0] and "Traceback" not in err
    docs = json.loads(out.read_text())["photos"]
    assert docs[0]["exit_code"] == 2 and "error" in docs[0]
    assert docs[1]["fit"]["converged"]


def test_a_photo_with_no_caustic_exits_1(capsys, tmp_path):
    scene = render.parse_scene({**SCENE, "optics": {"reflectivity": 0.85, "bounces": 0},
                                "render": {"rays": 2_000_000, "seed": 2}})
    path = tmp_path / "plain.png"
    render.write_image(path, render.render(scene).image, scene)
    code, _, err = run(capsys, "estimate-source", path, "--cavity", "circle:radius=40")
    assert code == 1 and "no caustic ridges found" in err and err.count("\n") == 1
    assert "--outline" in err and "--pipeline light-3d" in err  # what to try


def test_a_cavity_that_does_not_match_the_photo_is_reported(capsys, photo):
    code, _, err = run(capsys, "estimate-source", photo, "--cavity", "ellipse:a=40,b=20")
    assert code == 2 and "does not fit the outline" in err


@pytest.mark.parametrize("text, message", [
    ("[solvr]\nrtol = 1e-3\n", r"unknown table \[solvr\]"),
    ("[solver]\nrtoll = 1e-3\n", r"unknown key solver\.rtoll"),
    ("[solver]\nmax_steps = 'many'\n", r"solver\.max_steps must be int"),
    ("[solver\n", r"not valid TOML"),
    ("[model]\nshadow_range = [1.0]\n", r"model\.shadow_range must be \[\] or \[low, high\]"),
    ("[model]\nshadow_range = [2.0, 1.0]\n", r"0 < low < high, got \[2\.0, 1\.0\]"),
    ("[extraction]\nbias_sigma_px = -1\n", r"extraction\.bias_sigma_px must be in \[0, 10\], got -1\.0"),
])
def test_pipeline_files_are_checked(tmp_path, text, message):
    path = tmp_path / "p.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=message):
        pipeline.load_settings("estimate-source", path)


def test_a_packaged_override_is_named_as_the_refusals_name_it(tmp_path, monkeypatch):
    """``--pipeline light-3d`` (what a converging light's refusal suggests) is the packaged
    pipelines/light-3d.toml, from any folder; a file of that name in the folder wins."""
    monkeypatch.chdir(tmp_path)
    window = pipeline.load_settings("estimate-source", "light-3d")
    assert window.model.shadow_range and window.model.samples == 720
    assert not pipeline.load_settings("estimate-source").model.shadow_range
    (tmp_path / "light-3d").write_text("[model]\nsamples = 400\n")
    assert pipeline.load_settings("estimate-source", "light-3d").model.samples == 400
    with pytest.raises(InputError, match="light-4d"):
        pipeline.load_settings("estimate-source", "light-4d")


@pytest.mark.parametrize("name", pipeline.PIPELINES)
def test_every_pipeline_file_has_every_setting(name):
    settings = pipeline.load_settings(name)
    assert {f.name for f in dataclasses.fields(settings)} >= {
        "extraction", "model", "starts", "solver", "robust", "frame", "reflectivity"}
    assert np.all(np.diff(settings.starts.inverse_distances) > 0)


# about 25-40 s; the roundtrip command end to end is also test_population's, the 3D
# window's round trip test_a_deep_cup_under_a_low_sun_is_right_with_its_elevation's
@pytest.mark.slow
def test_roundtrip_prints_truth_against_estimate(capsys, tmp_path):
    scene = tmp_path / "cup.toml"
    lines = []
    for table, values in SCENE.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"'
                  for k, v in values.items()]
    scene.write_text("\n".join(lines) + "\n")
    out = tmp_path / "rt.json"
    code, text, err = run(capsys, "roundtrip", scene, "--rays", 8_000_000, "--json", out,
                          "--pipeline", LIGHT_3D)
    assert code == 0, err
    row = json.loads(out.read_text())["rows"][0]
    assert row["converged"] and row["position_error_px"] <= 1.5
    assert row["truth"]["xy"] == [12.0, 6.0]
    assert "cup" in text and text.splitlines()[-1].endswith("ok")
    # The lamp is below the rim: nothing clips its light, and the faint end of the third
    # order must not be read as a window's edge (it once gave a height of 80 +- 0.4 mm).
    assert row["light_3d"]["height"] is None and "rim's shadow" in row["light_3d"]["reason"]


# Behind -m slow (46 s): tests/test_fit_shadow.py's deep cup checks the same window at the
# fit, in the suite; this is its end-to-end run through a render and the command.
@pytest.mark.slow
def test_a_deep_cup_under_a_low_sun_is_right_with_its_elevation(capsys, tmp_path):
    """model/scenes/sun-deep.toml (after issue 13's independent render): the rim's shadow
    hides the first two orders and part of the third. The light's 3D window
    (pipelines/light-3d.toml) finds the sun (truth: from 17.2 deg, parallel) and its elevation (17 deg; the
    acceptance bound is 2 deg), from the third order alone."""
    out = tmp_path / "rt.json"
    code, _, err = run(capsys, "roundtrip", "sun-deep", "--json", out, "--pipeline", LIGHT_3D)
    row = json.loads(out.read_text())["rows"][0]
    assert code == 0, err
    s, light = row["source"], row["light_3d"]
    assert abs(s["from_deg"] - 17.2) < 0.5 and s["inverse_distance"] < 0.03
    assert abs(s["from_deg"] - 17.2) < 3 * s["sigma"]["from_deg"]
    assert light["orders_seen"] == [3]
    assert abs(light["elevation_deg"] - 17.0) < 2.0
    assert abs(light["elevation_deg"] - 17.0) < 3 * light["elevation_sigma_deg"]


@pytest.mark.parametrize("family, message", [
    ("hyperbola", "expected 'ellipse' or 'fourier:order=K'"),
    ("fourier:order=1", "order must be an integer in 2..32"),
    ("fourier:order=2.5", "order must be an integer in 2..32"),
])
def test_fit_cavity_refuses_a_bad_family(capsys, photo, family, message):
    code, _, err = run(capsys, "fit-cavity", photo, "--cavity", "circle:radius=40",
                       "--family", family)
    assert code == 2 and message in err and err.count("\n") == 1


def test_no_nan_reaches_a_document():
    doc = {"a": [1.0, float("nan")], "b": {"c": float("inf"), "d": "x", "e": 2}}
    assert pipeline.finite_or_null(doc) == {"a": [1.0, None], "b": {"c": None, "d": "x", "e": 2}}
