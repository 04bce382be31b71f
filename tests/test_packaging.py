"""A wheel, installed into a fresh environment, carries the shipped models as the defaults:
in a venv's own scheme and with `pip install --prefix` (where data files do not go under
sys.prefix)."""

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
PIP = [sys.executable, "-m", "pip"]
SITE = f"lib/python{sys.version_info.major}.{sys.version_info.minor}/site-packages"
# the assertions below list what the probe prints
PROBE = (
    "import json, asvnav.policies.learned as L; from asvnav.policies.base import make_policy;"
    "print(json.dumps({'module': L.__file__, 'iqn': str(L.DEFAULT_MODELS['iqn']),"
    "'id': make_policy('adaptive-iqn').model_id}))"
)


def _run(cmd: list[str], **kw: object) -> str:
    """Run cmd; on failure the assertion shows its output."""
    res = subprocess.run(cmd, capture_output=True, text=True, **kw)  # type: ignore[call-overload]
    assert res.returncode == 0, f"{cmd} failed:\n{res.stdout}\n{res.stderr}"
    return res.stdout


def _fresh_env(path: Path, wheel: Path, prefix: Path | None = None) -> Path:
    """A venv without pip, with `wheel` installed into it (or into `prefix`), that then
    borrows this environment's dependencies (numpy, onnxruntime, ...) through a .pth file:
    searched after its own site-packages, and the borrowed folder's own .pth files (such as
    an editable asvnav's) are not run. pip runs on the new venv (--python) and ignores what
    is installed, so that it never uninstalls this environment's asvnav: with --prefix it
    would otherwise do just that."""
    _run([sys.executable, "-m", "venv", "--without-pip", str(path)])
    python = path / "bin" / "python"
    where = ["--prefix", str(prefix)] if prefix is not None else []
    _run([*PIP, "--python", str(python), "install", "--no-deps", "--no-index",
          "--ignore-installed", "-q", *where, str(wheel)])
    (path / SITE / "borrowed.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return python


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("setuptools")  # --no-build-isolation builds with this environment's
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # build from a copy, so that the build leaves nothing in the tree
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc")
    for name in ("asvnav", "models"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    _run([*PIP, "wheel", str(src), "--no-deps", "--no-build-isolation", "-q",
          "-w", str(tmp / "dist")])
    (built,) = (tmp / "dist").glob("asvnav-*.whl")
    return built


def _check(python: Path, env: dict[str, str], cwd: Path, site: Path, models: Path) -> None:
    got = json.loads(_run([str(python), "-c", PROBE], env=env, cwd=cwd))
    assert Path(got["module"]).is_relative_to(site), got
    assert Path(got["iqn"]) == models / "iqn.onnx"
    assert got["id"] == OnnxModel.load(ROOT / "models" / "iqn.onnx").model_id
    assert (models / "README.md").is_file()
    shipped = json.loads(_run([str(python), "-m", "asvnav", "model", "list", "--json"],
                              env=env, cwd=cwd))
    assert Path(shipped["directory"]) == models
    assert sorted((Path(m["path"]).name, m["precision"]) for m in shipped["models"]) == [
        ("dqn.onnx", "fp32"), ("iqn-int8.onnx", "int8"), ("iqn.onnx", "fp32")
    ]


@pytest.mark.skipif(not (ROOT / "models" / "iqn.onnx").exists(), reason="no shipped models")
def test_wheel_in_a_venv_finds_the_shipped_models(tmp_path: Path, wheel: Path) -> None:
    python = _fresh_env(tmp_path / "venv", wheel)
    env = {"PATH": "/usr/bin:/bin"}
    _check(python, env, tmp_path, tmp_path / "venv" / SITE,
           tmp_path / "venv" / "share" / "asvnav" / "models")


@pytest.mark.skipif(not (ROOT / "models" / "iqn.onnx").exists(), reason="no shipped models")
def test_wheel_installed_with_prefix_finds_the_shipped_models(tmp_path: Path, wheel: Path) -> None:
    prefix = tmp_path / "pfx"
    python = _fresh_env(tmp_path / "venv", wheel, prefix)
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(prefix / SITE)}
    _check(python, env, tmp_path, prefix / SITE, prefix / "share" / "asvnav" / "models")


def test_the_tests_left_this_environment_s_asvnav_in_place() -> None:
    """Regression: `pip install --prefix` run by this environment's pip once uninstalled
    its (editable) asvnav as a side effect."""
    from importlib import metadata

    assert metadata.distribution("asvnav").version
