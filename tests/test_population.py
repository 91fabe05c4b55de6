"""The randomized scene population (pipeline/population.py): reproducible draws within the
documented ranges, the verdict rules, and ``roundtrip --random`` end to end on one scene.

The ranges checked here are the issue's (and RANGES's) numbers, typed in again, not read
from the code; the verdicts are checked on rows made by hand.
"""

import json

import numpy as np
import pytest

from caustic_fit.cli import main
from caustic_fit.pipeline.population import CATEGORIES, draw_scene, judge, summarize
from caustic_fit.render import parse_scene

R = 40.0


def test_the_same_n_and_seed_give_the_same_scenes():
    a = [draw_scene(3, i) for i in range(20)]
    assert a == [draw_scene(3, i) for i in range(20)]  # and scene i does not depend on N
    assert a[:5] != [draw_scene(4, i) for i in range(5)]


def test_draws_cover_the_documented_ranges():
    drawn = [draw_scene(11, i) for i in range(300)]
    for tables, cats in drawn:
        parse_scene(tables)  # every scene renders
        assert 0.3 * R <= tables["scene"]["wall_height"] <= 2 * R
        assert 0.4 <= tables["optics"]["reflectivity"] <= 0.95
        assert 1 <= tables["optics"]["bounces"] <= 4
        s, e = tables["sensor"], tables["extras"]
        assert 0.7 <= s["psf_sigma_px"] <= 2.5 and 0.005 <= s["read_noise"] <= 0.05
        assert s["jpeg_quality"] == 0 or 60 <= s["jpeg_quality"] <= 95
        assert 0.05 <= e["floor_albedo"] <= 0.5 and 0 <= e["rim_width_mm"] <= 0.08 * R
        src = tables["source"]
        if src["kind"] == "parallel":
            assert 10 <= src["elevation_deg"] <= 80
        elif "lamp outside" in cats:
            assert 1.2 * R <= np.hypot(src["x"], src["y"]) <= 4.5 * R
            assert src["height"] > tables["scene"]["wall_height"]
        else:
            assert np.hypot(src["x"], src["y"]) < 0.95 * R * 1.2  # inside its own wall
        if tables["camera"]["kind"] == "pinhole":
            assert 10 <= tables["camera"]["tilt_deg"] <= 35
    seen = {c for _, cats in drawn for c in cats}
    assert seen == set(CATEGORIES)


def _row(truth_xy, q_true, source, position_px=None, converged=True):
    row = {"converged": converged, "px_per_mm": 8.0,
           "truth": {"xy": truth_xy, "from_deg": 30.0, "inverse_distance": q_true},
           "source": source}
    if position_px is not None:
        row["position_error_px"] = position_px
    return row


def _lamp(x, y, sx, sy):
    return {"x": x, "y": y, "from_deg": 0.0, "inverse_distance": 2.0,
            "sigma": {"x": sx, "y": sy, "from_deg": 0.1, "inverse_distance": 0.01}}


@pytest.mark.parametrize("source, px, status", [
    (_lamp(10.05, 5.0, 0.02, 0.02), 0.4, "right"),       # 0.05 mm at 8 px/mm
    (_lamp(10.5, 5.0, 0.2, 0.2), 4.0, "imprecise"),      # 4 px off, 2.5 sigma
    (_lamp(10.5, 5.0, 0.05, 0.05), 4.0, "wrong"),        # 4 px off, 10 sigma
])
def test_verdicts_of_a_lamp_inside(source, px, status):
    assert judge(_row([10.0, 5.0], 2.0, source, px), inside=True)[0] == status


@pytest.mark.parametrize("from_deg, q, s_from, s_q, status", [
    (30.3, 0.51, 0.2, 0.01, "right"),
    (31.0, 0.50, 0.4, 0.01, "imprecise"),   # 1 deg off: outside 0.5, within 3 sigma
    (31.0, 0.50, 0.1, 0.01, "wrong"),       # 10 sigma
    (30.0, 0.45, 0.1, 0.01, "wrong"),       # 0.05 off in inverse_distance: 5 sigma
])
def test_verdicts_of_a_lamp_outside_or_the_sun(from_deg, q, s_from, s_q, status):
    src = {"x": None, "y": None, "from_deg": from_deg, "inverse_distance": q,
           "sigma": {"from_deg": s_from, "inverse_distance": s_q, "x": None, "y": None}}
    assert judge(_row([100.0, 0.0], 0.5, src), inside=False)[0] == status


def test_a_fit_that_did_not_converge_is_refused():
    assert judge(_row(None, 0.0, None, converged=False), inside=False)[0] == "refused"


def test_the_summary_counts_by_category():
    rows = [{"categories": ["sun", "low sun"], "status": "right", "error_sigma": {"a": 0.5}},
            {"categories": ["sun"], "status": "wrong", "error_sigma": {"a": 7.0}},
            {"categories": ["lamp inside"], "status": "right", "error_sigma": {"a": 1.5}}]
    s = summarize(rows)
    assert s["all"] == {"right": 2, "imprecise": 0, "refused": 0, "wrong": 1, "scenes": 3}
    assert s["by_category"]["sun"]["wrong"] == 1 and s["by_category"]["low sun"]["right"] == 1
    assert s["within_1_sigma"] == 0.5 and s["within_2_sigma"] == 1.0
    assert s["worst_wrong_sigma"] == 7.0


def test_roundtrip_random_writes_every_scene_with_its_verdict(tmp_path, capsys):
    """Seed 25's scene 0 is a top-down circle with a lamp inside (the cheapest kind)."""
    out = tmp_path / "pop.json"
    code = main(["roundtrip", "--random", "1", "--seed", "25", "--json", str(out)])
    text = capsys.readouterr().out
    doc = json.loads(out.read_text())
    (row,) = doc["scenes"]
    assert set(row) >= {"name", "categories", "status", "error", "error_sigma", "reason"}
    assert row["categories"] == ["lamp inside"]
    assert row["status"] in ("right", "imprecise", "refused", "wrong")
    assert code == (1 if row["status"] == "wrong" else 0)
    assert doc["summary"]["all"]["scenes"] == 1 and "lamp inside" in text
