"""A wheel, installed into a fresh environment, carries the shipped models as the defaults."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from asvnav.policies.learned import OnnxModel

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(not (ROOT / "models" / "iqn.onnx").exists(), reason="no shipped models")
def test_installed_wheel_finds_the_shipped_models(tmp_path: Path) -> None:
    # build from a copy, so that the build leaves nothing in the source tree
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc")
    for name in ("asvnav", "models"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    dist = tmp_path / "dist"
    pip = [sys.executable, "-m", "pip"]
    subprocess.run([*pip, "wheel", str(src), "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(dist)], check=True, capture_output=True)
    (wheel,) = dist.glob("asvnav-*.whl")
    env_dir = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True)
    python = env_dir / "bin" / "python"
    subprocess.run([*pip, "--python", str(python), "install", "--no-deps", "--no-index", "-q",
                    str(wheel)], check=True, capture_output=True)
    # the new environment borrows this one's dependencies (numpy, onnxruntime, ...) but not
    # its editable asvnav: PYTHONPATH entries do not run .pth files
    probe = (
        "import json, asvnav.policies.learned as L; from asvnav.policies.base import make_policy;"
        "print(json.dumps({'module': L.__file__, 'iqn': str(L.DEFAULT_MODELS['iqn']),"
        "'id': make_policy('adaptive-iqn').model_id}))"
    )
    env = {"PYTHONPATH": sysconfig.get_paths()["purelib"], "PATH": "/usr/bin:/bin"}
    out = subprocess.run(
        [str(python), "-c", probe], check=True, capture_output=True, text=True, cwd=tmp_path,
        env=env,
    )
    got = json.loads(out.stdout)
    assert Path(got["module"]).is_relative_to(env_dir), got
    assert Path(got["iqn"]) == env_dir / "share" / "asvnav" / "models" / "iqn.onnx"
    assert got["id"] == OnnxModel.load(ROOT / "models" / "iqn.onnx").model_id
    assert (env_dir / "share" / "asvnav" / "models" / "README.md").is_file()
    listed = subprocess.run(
        [str(python), "-m", "asvnav", "model", "list", "--json"], check=True,
        capture_output=True, text=True, cwd=tmp_path, env=env,
    )
    shipped = json.loads(listed.stdout)
    assert shipped["directory"] == str(env_dir / "share" / "asvnav" / "models")
    assert sorted((Path(m["path"]).name, m["precision"]) for m in shipped["models"]) == [
        ("dqn.onnx", "fp32"), ("iqn-int8.onnx", "int8"), ("iqn.onnx", "fp32")
    ]
