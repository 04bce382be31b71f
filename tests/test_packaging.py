"""A wheel, installed into a fresh environment, carries the shipped models as the defaults
(package data in asvnav/_models): in a venv's own scheme and with `pip install --prefix`.
The install is real: pip resolves the wheel's declared base dependencies from a wheelhouse of
their wheels (`pip download` of the versions this environment runs, taken from pip's cache or
the package index), offline (--no-index), into an empty venv that sees nothing of this
environment. The wheel carries the LICENSE too, and pyproject's explicit package list names
every subpackage."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import zipfile
from email.parser import Parser
from importlib import metadata
from pathlib import Path

import pytest

from asvnav.policies.learned import OnnxModel

ROOT = Path(__file__).resolve().parents[1]
PIP = [sys.executable, "-m", "pip"]
SITE = f"lib/python{sys.version_info.major}.{sys.version_info.minor}/site-packages"
# the assertions below list what the probe prints
PROBE = (
    "import json, asvnav.policies.learned as L; from asvnav.policies.base import make_policy;"
    "import asvnav.policies.current_model as CM;"
    "print(json.dumps({'module': L.__file__, 'iqn': str(L.DEFAULT_MODELS['iqn']),"
    "'id': make_policy('adaptive-iqn').model_id, 'current': str(CM.DEFAULT_PATH),"
    "'shielded': make_policy('adaptive-iqn+shield').name}))"
)


def _run(cmd: list[str], **kw: object) -> str:
    """Run cmd; on failure the assertion shows its output."""
    res = subprocess.run(cmd, capture_output=True, text=True, **kw)  # type: ignore[call-overload]
    assert res.returncode == 0, f"{cmd} failed:\n{res.stdout}\n{res.stderr}"
    return res.stdout


def base_requirements(wheel: Path) -> list[str]:
    """The wheel's declared base dependencies (Requires-Dist without an extra), as names."""
    with zipfile.ZipFile(wheel) as zf:
        (meta,) = [n for n in zf.namelist() if n.endswith(".dist-info/METADATA")]
        msg = Parser().parsestr(zf.read(meta).decode())
    reqs = [r for r in msg.get_all("Requires-Dist") or [] if "extra ==" not in r]
    return [re.match(r"[A-Za-z0-9._-]+", r).group(0) for r in reqs]  # type: ignore[union-attr]


def _fresh_env(path: Path, wheel: Path, wheelhouse: Path, prefix: Path | None = None) -> Path:
    """A venv without pip, with `wheel` and its dependencies installed into it (or into
    `prefix`) from `wheelhouse` alone: pip resolves the declared dependencies itself. pip runs
    on the new venv (--python) and ignores what is installed, so that it never uninstalls
    this environment's asvnav: with --prefix it would otherwise do just that."""
    _run([sys.executable, "-m", "venv", "--without-pip", str(path)])
    python = path / "bin" / "python"
    where = ["--prefix", str(prefix)] if prefix is not None else []
    _run([*PIP, "--python", str(python), "install", "--no-index", "--find-links",
          str(wheelhouse), "--ignore-installed", "-q", *where, str(wheel)])
    return python


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import setuptools  # noqa: F401  (--no-build-isolation builds with this environment's)

    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # build from a copy, so that the build leaves nothing in the tree
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc")
    for name in ("asvnav", "models"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    _run([*PIP, "wheel", str(src), "--no-deps", "--no-build-isolation", "-q",
          "-w", str(tmp / "dist")])
    (built,) = (tmp / "dist").glob("asvnav-*.whl")
    return built


@pytest.fixture(scope="module")
def wheelhouse(tmp_path_factory: pytest.TempPathFactory, wheel: Path) -> Path:
    """Wheels of the base dependencies (and theirs), at the versions this environment runs."""
    out = tmp_path_factory.mktemp("wheelhouse")
    pins = [f"{name}=={metadata.version(name)}" for name in base_requirements(wheel)]
    _run([*PIP, "download", "-q", "--only-binary=:all:", "-d", str(out), *pins])
    return out


#: What a vessel host's base install may hold: the declared base dependencies and theirs.
BASE_CLOSURE = {"asvnav", "numpy", "onnxruntime", "eclipse-zenoh", "mcap", "tqdm",
                "flatbuffers", "packaging", "protobuf", "sympy", "mpmath", "coloredlogs",
                "humanfriendly", "lz4", "zstandard"}
DISTS = ("import json, importlib.metadata as m; "
         "print(json.dumps(sorted({d.metadata['Name'].lower() for d in m.distributions()})))")


def _check(python: Path, env: dict[str, str], cwd: Path, site: Path, models: Path) -> None:
    dists = set(json.loads(_run([str(python), "-c", DISTS], env=env, cwd=cwd)))
    assert {"asvnav", "numpy", "onnxruntime", "eclipse-zenoh", "mcap", "tqdm"} <= dists
    assert dists <= BASE_CLOSURE, f"more than the base install: {sorted(dists - BASE_CLOSURE)}"
    got = json.loads(_run([str(python), "-c", PROBE], env=env, cwd=cwd))
    assert Path(got["module"]).is_relative_to(site), got
    assert Path(got["iqn"]) == models / "iqn.onnx"
    assert got["id"] == OnnxModel.load(ROOT / "models" / "iqn.onnx").model_id
    assert (models / "README.md").is_file()
    assert Path(got["current"]) == models / "current-grid.npz"  # the layer's predictor
    assert got["shielded"] == "adaptive-iqn+shield"
    shipped = json.loads(_run([str(python), "-m", "asvnav", "model", "list", "--json"],
                              env=env, cwd=cwd))
    assert Path(shipped["directory"]) == models
    assert sorted((Path(m["path"]).name, m["precision"]) for m in shipped["models"]) == [
        ("dqn.onnx", "fp32"), ("iqn-int8.onnx", "int8"), ("iqn.onnx", "fp32")
    ]


def test_wheel_in_a_venv_finds_the_shipped_models(tmp_path: Path, wheel: Path,
                                                  wheelhouse: Path) -> None:
    python = _fresh_env(tmp_path / "venv", wheel, wheelhouse)
    env = {"PATH": "/usr/bin:/bin"}
    _check(python, env, tmp_path, tmp_path / "venv" / SITE,
           tmp_path / "venv" / SITE / "asvnav" / "_models")


def test_wheel_installed_with_prefix_finds_the_shipped_models(tmp_path: Path, wheel: Path,
                                                              wheelhouse: Path) -> None:
    prefix = tmp_path / "pfx"
    python = _fresh_env(tmp_path / "venv", wheel, wheelhouse, prefix)
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(prefix / SITE)}
    _check(python, env, tmp_path, prefix / SITE, prefix / SITE / "asvnav" / "_models")


def test_wheel_carries_the_license_and_metadata(wheel: Path) -> None:
    import zipfile
    from email.parser import Parser

    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        lic = next(n for n in names if n.endswith(".dist-info/licenses/LICENSE"))
        assert z.read(lic).decode() == (ROOT / "LICENSE").read_text()
        meta_name = next(n for n in names if n.endswith(".dist-info/METADATA"))
        meta = Parser().parsestr(z.read(meta_name).decode())
    # no models travel as deprecated data files any more
    assert not [n for n in names if ".data/data/" in n], names
    assert meta["License-Expression"] == "MIT"
    assert meta["License-File"] == "LICENSE"
    assert meta.get_all("Classifier") and meta["Keywords"] and meta["Author-email"]
    assert meta.get_all("Project-URL")


def test_explicit_package_list_names_every_subpackage() -> None:
    """pyproject.toml lists its packages (because asvnav._models is mapped onto models/): a
    new subpackage left out of the list would be missing from the wheel."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = {".".join(p.relative_to(ROOT).parent.parts)
             for p in (ROOT / "asvnav").rglob("__init__.py")}
    assert found | {"asvnav._models"} == listed


def test_the_tests_left_this_environment_s_asvnav_in_place() -> None:
    """Regression: `pip install --prefix` run by this environment's pip once uninstalled
    its (editable) asvnav as a side effect."""
    from importlib import metadata

    assert metadata.distribution("asvnav").version
