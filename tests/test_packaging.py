"""The wheel carries model/ and pipelines/, and the installed package finds them."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(out), str(ROOT)],
        capture_output=True, text=True,
    )
    if proc.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {proc.stderr.strip().splitlines()[-1:]}")
    return next(out.glob("caustic_fit-*.whl"))


def test_wheel_ships_model_and_pipelines(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for path in ROOT.glob("model/**/*.toml"):
        assert f"caustic_fit/{path.relative_to(ROOT).as_posix()}" in names
    assert "caustic_fit/pipelines/README.md" in names


@pytest.fixture
def installed(wheel, tmp_path):
    """The wheel installed into a folder of its own, and another empty folder to run in."""
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target",
                    str(target), str(wheel)], check=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    return target, elsewhere


def test_installed_package_finds_its_model_files_from_any_folder(installed):
    target, elsewhere = installed
    code = ("from caustic_fit import specs; w = specs.wall_from_spec('cup-4cm'); "
            "print(specs.data_dir('model'), float(w.radius))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=elsewhere, capture_output=True,
                          text=True, env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    folder, radius = proc.stdout.split()
    assert Path(folder).is_relative_to(target) and float(radius) == 40.0


def test_demo_runs_from_the_installed_wheel_in_any_folder(installed):
    import os

    target, elsewhere = installed
    env = {"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin",
           "CAUSTIC_FIT_CACHE": os.environ["CAUSTIC_FIT_CACHE"]}
    proc = subprocess.run([sys.executable, "-m", "caustic_fit", "demo"], cwd=elsewhere,
                          capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    assert (elsewhere / "demo.png").is_file() and (elsewhere / "demo-overlay.png").is_file()
    row = [ln for ln in proc.stdout.splitlines() if ln.startswith("demo ")][0]
    assert row.split()[-1] == "ok"
