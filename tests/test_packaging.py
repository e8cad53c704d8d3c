"""What a non-editable install gets: the sdist and the wheel built from the tracked files.

The test suite otherwise runs on an editable install, which reads everything from the
checkout, so a file missing from the distributions would go unseen.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
import warnings
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def dists(tmp_path_factory: pytest.TempPathFactory) -> tuple[set[str], set[str]]:
    """(sdist member names without the top folder, wheel member names), built from a
    copy of the files git tracks (as a clean clone has them)."""
    setuptools_build = pytest.importorskip("setuptools.build_meta")
    from setuptools.warnings import SetuptoolsDeprecationWarning

    src = tmp_path_factory.mktemp("src")
    out = tmp_path_factory.mktemp("dist")
    tracked = subprocess.run(
        ["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True
    ).stdout.split(b"\0")
    for name in filter(None, (t.decode() for t in tracked)):
        target = src / name
        target.parent.mkdir(parents=True, exist_ok=True)
        if (REPO / name).is_file():  # a tracked file deleted in the working tree: skipped
            shutil.copy2(REPO / name, target)
    cwd = os.getcwd()
    os.chdir(src)
    try:
        with warnings.catch_warnings():
            # the build itself must not rely on a deprecated setting (the old license table
            # stops building in 2027)
            warnings.simplefilter("error", SetuptoolsDeprecationWarning)
            sdist = setuptools_build.build_sdist(str(out))
            wheel = setuptools_build.build_wheel(str(out))
    finally:
        os.chdir(cwd)
    with tarfile.open(out / sdist) as tar:
        sdist_names = {m.name.split("/", 1)[1] for m in tar.getmembers() if "/" in m.name}
    with zipfile.ZipFile(out / wheel) as whl:
        wheel_names = set(whl.namelist())
    return sdist_names, wheel_names


def test_the_wheel_ships_the_package_data_and_the_license_but_no_tests(dists) -> None:
    _, wheel = dists
    for name in (
        "arl_wrappers/ui/templates/rate.html",
        "arl_wrappers/ui/static/app.js",
        "arl_wrappers/ui/static/style.css",
        "arl_envs/fixtures/five_link_omega.json",
        "arl_envs/fixtures/via_point2_omega.json",
        "arl_envs/fixtures/pendulum_omega.json",
        "arl_envs/fixtures/grasping_omega.json",
        "arl_wrappers-0.1.0.dist-info/licenses/LICENSE",
    ):
        assert name in wheel, name
    assert not any(n.startswith(("tests/", "benchmarks/", "results/")) for n in wheel)
    tracked_py = {
        str(p.relative_to(REPO / "envs")) for p in (REPO / "envs" / "arl_envs").rglob("*.py")
    } | {str(p.relative_to(REPO)) for p in (REPO / "arl_wrappers").rglob("*.py")}
    missing = {n for n in tracked_py if "__pycache__" not in n} - wheel
    assert not missing


def test_the_sdist_holds_what_its_tests_and_readme_need(dists) -> None:
    sdist, _ = dists
    for name in (
        "LICENSE",
        "README.md",
        "REPRODUCTION.md",
        "tests/conftest.py",
        "tests/_learners.py",
        "tests/_cli.py",
        "benchmarks/speed/_timing.py",
        "examples/synthetic_2d.py",
        "docs/comparisons.md",
        "scripts/install.sh",
        "results/fig6_sparse/records.csv",  # a test copies this study
    ):
        assert name in sdist, name
    assert not any(n.startswith("results/comparisons/") for n in sdist)
    assert not any("__pycache__" in n for n in sdist)


def test_a_fixture_script_run_elsewhere_refuses_instead_of_rewriting_the_package(
    tmp_path: Path,
) -> None:
    fixture = REPO / "envs" / "arl_envs" / "fixtures" / "five_link_omega.json"
    before = fixture.read_bytes()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "envs")]))
    proc = subprocess.run(
        [sys.executable, "-m", "arl_envs.fixtures.make_five_link_omega", "--iterations", "1"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert "--out: folder 'envs/arl_envs/fixtures' does not exist" in proc.stderr
    assert fixture.read_bytes() == before
    assert list(tmp_path.iterdir()) == []
