"""Packaging: one import name, `tandem`.

The repository's folders vehicles/, comms/, analysis/ and sitl/ install as
tandem.vehicles, tandem.comms, tandem.analysis and tandem.sitl (setuptools
`package-dir`), and every subpackage must be named in pyproject.toml's
[tool.setuptools] packages: setuptools does not find them by itself.

- fast: the list in pyproject.toml against the folders on disk, both ways;
- slow: a wheel built from a copy of the repository, installed with --no-deps into
  a fresh venv that sees the dependencies of this one through a .pth file, checked
  from an empty folder (where the repository's folders are not importable).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
ROOTS = ("vehicles", "comms", "analysis", "sitl")  # the design's four folders
SKIP_DIRS = {"__pycache__"}


def _setuptools_table(pyproject: Path) -> dict:
    return tomllib.loads(pyproject.read_text())["tool"]["setuptools"]


def packages_on_disk(repo: Path, package_dir: dict[str, str]) -> set[str]:
    """tandem.<dotted path> of every folder holding an __init__.py under the mapped roots."""
    found = set()
    for name, folder in package_dir.items():
        root = repo / folder
        for here, dirs, files in os.walk(root):
            dirs[:] = sorted(d for d in dirs if d not in SKIP_DIRS and not d.startswith("."))
            if "__init__.py" in files:
                rel = Path(here).relative_to(root).parts
                found.add(".".join((name, *rel)))
    return found


def modules_outside_packages(repo: Path, package_dir: dict[str, str]) -> list[str]:
    """Folders under the roots that hold .py modules but no __init__.py: not packaged."""
    out = []
    for folder in package_dir.values():
        for here, dirs, files in os.walk(repo / folder):
            dirs[:] = [d for d in dirs if d not in SKIP_DIRS and not d.startswith(".")]
            if "__init__.py" not in files and any(f.endswith(".py") for f in files):
                out.append(str(Path(here).relative_to(repo)))
    return sorted(out)


def package_list_problems(listed: list[str], on_disk: set[str]) -> list[str]:
    """What differs between pyproject's packages list and the packages on disk."""
    unlisted = sorted(on_disk - set(listed))
    stray = sorted(set(listed) - on_disk)
    problems = [f"{p}: a package on disk, not in [tool.setuptools] packages" for p in unlisted]
    problems += [
        f"{p}: listed in [tool.setuptools] packages, no such package on disk" for p in stray
    ]
    problems += [f"{p}: listed twice" for p in sorted({p for p in listed if listed.count(p) > 1})]
    return problems


def test_package_dir_maps_the_four_folders_under_tandem():
    st = _setuptools_table(REPO / "pyproject.toml")
    assert st["package-dir"] == {f"tandem.{r}": r for r in ROOTS}
    assert not (REPO / "tandem").exists()  # `tandem` is a namespace package, made by the mapping


def test_every_package_on_disk_is_listed_in_pyproject():
    st = _setuptools_table(REPO / "pyproject.toml")
    on_disk = packages_on_disk(REPO, st["package-dir"])
    assert {f"tandem.{r}" for r in ROOTS} <= on_disk
    assert package_list_problems(st["packages"], on_disk) == []
    assert modules_outside_packages(REPO, st["package-dir"]) == []


def test_the_checks_catch_a_missing_a_stray_and_an_unpackaged_folder(tmp_path):
    for folder in ("pkg", "pkg/sub", "pkg/sub/deep", "pkg/loose", "pkg/data", "pkg/__pycache__"):
        (tmp_path / folder).mkdir()
    for init in ("pkg", "pkg/sub", "pkg/sub/deep"):
        (tmp_path / init / "__init__.py").write_text("")
    (tmp_path / "pkg/loose/mod.py").write_text("")  # modules, no __init__.py
    (tmp_path / "pkg/data/x.toml").write_text("")  # data only: fine
    (tmp_path / "pkg/__pycache__/__init__.py").write_text("")  # ignored
    mapping = {"tandem.pkg": "pkg"}
    on_disk = packages_on_disk(tmp_path, mapping)
    assert on_disk == {"tandem.pkg", "tandem.pkg.sub", "tandem.pkg.sub.deep"}
    assert modules_outside_packages(tmp_path, mapping) == ["pkg/loose"]
    listed = ["tandem.pkg", "tandem.pkg.sub", "tandem.pkg.sub", "tandem.pkg.gone"]
    assert package_list_problems(listed, on_disk) == [
        "tandem.pkg.sub.deep: a package on disk, not in [tool.setuptools] packages",
        "tandem.pkg.gone: listed in [tool.setuptools] packages, no such package on disk",
        "tandem.pkg.sub: listed twice",
    ]
    assert package_list_problems(sorted(on_disk), on_disk) == []


# --- the built wheel, installed in a fresh venv ------------------------------------

COPY_IGNORE = shutil.ignore_patterns(
    ".git", ".venv", "venv", "runs", "build", "dist", "*.egg-info", "__pycache__",
    ".pytest_cache", ".ruff_cache", ".hypothesis", "*.mcap",
)  # fmt: skip

IMPORT_CHECK = r"""
import importlib, json, sys
import tandem
mods = {name: importlib.import_module(name).__file__ for name in sys.argv[1:]}
print(json.dumps({"tandem": list(tandem.__path__), "modules": mods}))
"""


def _run(cmd: list, cwd: Path, env: dict | None = None, timeout: float = 120):
    return subprocess.run(
        [str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True,
        timeout=timeout, check=False, stdin=subprocess.DEVNULL,
    )  # fmt: skip


def _ok(r: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    out = f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    assert r.returncode == 0, f"{r.args} exited {r.returncode}:\n{out}"
    return r


def build_and_check_wheel(src: Path, tmp: Path) -> None:
    """Build a wheel of the source tree `src`, install it into a fresh venv under `tmp`
    and check the installed layout from an empty folder; AssertionError if wrong."""
    st = _setuptools_table(src / "pyproject.toml")
    scenarios = sorted(p.name for p in (src / "sitl" / "scenarios").glob("*.toml"))
    assert scenarios, "no built-in scenarios in sitl/scenarios/"

    wheels = tmp / "wheels"
    pip_wheel = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", wheels, src]
    _ok(_run(pip_wheel, tmp, timeout=240))
    (wheel,) = wheels.glob("tandem-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/", 1)[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"tandem"}, tops  # one import name
    assert "tandem/__init__.py" not in names  # a namespace package
    # every module on disk is in the wheel (whatever the list says)
    for name, folder in st["package-dir"].items():
        for module in sorted((src / folder).rglob("*.py")):
            if SKIP_DIRS.isdisjoint(module.parts):
                rel = module.relative_to(src / folder).as_posix()
                in_wheel = f"{name.replace('.', '/')}/{rel}"
                assert in_wheel in names, f"{folder}/{rel} not in the wheel"
    shipped = [n for n in names if n.startswith("tandem/sitl/scenarios/") and n.endswith(".toml")]
    assert sorted(n.rsplit("/", 1)[1] for n in shipped) == scenarios
    # the data files read at run time (scenarios, the dialect, Foxglove's JSON schemas)
    for name, folder in st["package-dir"].items():
        for data in sorted((src / folder).rglob("*")):
            if data.suffix in {".json", ".xml", ".toml"} and SKIP_DIRS.isdisjoint(data.parts):
                rel = data.relative_to(src / folder).as_posix()
                assert f"{name.replace('.', '/')}/{rel}" in names, f"{folder}/{rel} not shipped"

    venv = tmp / "venv"
    _ok(_run([sys.executable, "-m", "venv", venv], tmp))
    py = venv / "bin" / "python"
    where = "import sysconfig; print(sysconfig.get_paths()['purelib'])"
    purelib = Path(_ok(_run([py, "-c", where], tmp)).stdout.strip())
    # the dependencies: this interpreter's site-packages, appended to the new venv's
    # sys.path (a .pth line adds a folder; .pth files inside it, such as this venv's
    # editable install of tandem, are not run)
    ours = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    (purelib / "tandem-test-deps.pth").write_text("".join(f"{p}\n" for p in ours))
    _ok(_run([py, "-m", "pip", "install", "--no-deps", "--no-index", wheel], tmp))

    work = tmp / "empty"  # cwd of the checks: nothing importable in it
    work.mkdir()
    drop = ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(PYTHONNOUSERSITE="1", PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}")
    env["MPLCONFIGDIR"] = str(tmp / "mpl")

    for name in ROOTS:  # generic names must not land in a user's environment
        r = _run([py, "-c", f"import {name}"], work, env)
        assert r.returncode != 0, f"`import {name}` works in the installed venv"
        assert f"ModuleNotFoundError: No module named '{name}'" in r.stderr, r.stderr

    on_disk = sorted(packages_on_disk(src, st["package-dir"]))
    mods = ["tandem.analysis", "tandem.sitl.cli.main", *on_disk]
    got = json.loads(_ok(_run([py, "-c", IMPORT_CHECK, *mods], work, env)).stdout)
    assert got["tandem"] == [str(purelib / "tandem")]  # only the wheel's files
    for name, file in got["modules"].items():
        assert Path(file).is_relative_to(purelib / "tandem"), f"{name} from {file}"

    tandem = venv / "bin" / "tandem"
    r = _ok(_run([tandem, "--help"], work, env))
    assert "usage: tandem" in r.stdout
    r = _ok(_run([tandem, "scenarios", "--json"], work, env))
    assert sorted(f"{s['name']}.toml" for s in json.loads(r.stdout)) == scenarios
    # a run from the wheel alone (its log carries the Foxglove schemas read from the package)
    run = [tandem, "run", "seed-delay-1s", "--inprocess", "--duration", "1", "--quiet",
           "--out", tmp / "wheel-run"]  # fmt: skip
    _ok(_run(run, work, env, timeout=120))
    assert (tmp / "wheel-run" / "run.mcap").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_wheel_installs_one_import_name(tmp_path):
    src = tmp_path / "src"  # a copy: the build writes build/ and *.egg-info beside the source
    shutil.copytree(REPO, src, ignore=COPY_IGNORE)
    build_and_check_wheel(src, tmp_path)
