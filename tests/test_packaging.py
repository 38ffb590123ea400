"""`pip install .` (not only editable) ships every data file: prompts, registry, tasks."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA_DIRS = {"prompts": "controlagent/prompts", "models": "controlagent/registry",
             "controleval/data": "controleval/data", "finetune/recipes": "controlagent/finetune/recipes"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(ROOT)],
                   check=True, capture_output=True, timeout=600)
    return next(out.glob("controlagent-*.whl"))


def test_wheel_contains_all_data_files(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = []
    for src, dest in DATA_DIRS.items():
        base = ROOT / src
        if not base.exists():
            continue
        for f in base.rglob("*"):
            if f.is_file() and "__pycache__" not in f.parts and f.suffix != ".pyc":
                expected.append(f"{dest}/{f.relative_to(base).as_posix()}")
    assert expected, "no data files found to check"
    missing = [e for e in expected if e not in names]
    assert not missing, f"not shipped in the wheel: {missing}"
    assert "controlagent/cli/app.py" in names and "controleval/__init__.py" in names


def test_installed_wheel_runs_outside_the_checkout(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    code = ("import controlagent, importlib.resources as r; "
            "assert controlagent.__file__.startswith(%r); "
            "print(sorted(p.name for p in r.files('controlagent.registry').iterdir()))" % str(target))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                         env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"}, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "__init__.py" in out.stdout
