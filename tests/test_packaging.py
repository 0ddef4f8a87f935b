"""The distributions a user installs: built with ``python -m build`` (sdist, then the wheel from the
sdist), listed, and the wheel installed into a folder of its own."""

from __future__ import annotations

import email
import os
import subprocess
import sys
import tarfile
import zipfile

import pytest

from helpers import ROOT

PACKAGES = {"qcp_envs", "qcp_agents", "baselines", "train", "eval"}


@pytest.fixture(scope="module")
def dists(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(ROOT)],
                   check=True, capture_output=True, text=True, timeout=600)
    (wheel,) = out.glob("*.whl")
    (sdist,) = out.glob("*.tar.gz")
    return wheel, sdist


def test_wheel_installs_only_the_agreed_packages(dists):
    wheel, _ = dists
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == PACKAGES, "benchmarks/, tests/ or another top-level name would land in site-packages"
    for package in PACKAGES:
        assert f"{package}/py.typed" in names
    assert "eval/experiments/paper.yaml" in names and "qcp_envs/assets/youbot.urdf" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)


def test_metadata_license_urls_and_bounded_dependencies(dists):
    wheel, _ = dists
    with zipfile.ZipFile(wheel) as z:
        meta = email.message_from_bytes(z.read(next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))))
    assert meta["License-Expression"] == "MIT"
    assert any(u.startswith("Paper, https://doi.org/10.1109/ICRA.2018.8460797") for u in meta.get_all("Project-URL"))
    requirements = meta.get_all("Requires-Dist")
    assert len(requirements) >= 14
    for req in requirements:
        assert "<" in req and ">=" in req, f"{req}: every dependency has a tested range"


def test_sdist_carries_license_citation_changelog_docs_and_tests(dists):
    _, sdist = dists
    names = {n.split("/", 1)[1] for n in tarfile.open(sdist).getnames() if "/" in n}
    for needed in ("LICENSE", "CITATION.cff", "CHANGELOG.md", "README.md", "docs/planning_model.md",
                   "tests/test_docs.py", "benchmarks/__main__.py"):
        assert needed in names, needed


def test_citation_file_names_the_paper_and_the_software():
    import yaml

    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software" and cff["license"] == "MIT"
    paper = cff["preferred-citation"]
    assert paper["doi"] == "10.1109/ICRA.2018.8460797" and paper["year"] == 2018
    assert [a["family-names"] for a in paper["authors"]] == ["Riccio", "Capobianco", "Nardi"]
    assert "Q-CP: Learning Action Values for Cooperative Planning" == paper["title"]


def test_installed_wheel_imports_without_the_checkout(dists, tmp_path):
    """The wheel in a folder of its own, inside an unrelated git repository: the packages import,
    benchmarks is not there, and experiment.json's commit is null (not the surrounding repo's)."""
    wheel, _ = dists
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--target", str(site),
                    str(wheel)], check=True, capture_output=True, timeout=300)
    code = ("import importlib.util, json, eval.experiment as e, qcp_envs\n"
            "assert qcp_envs.__file__.startswith(%r)\n"
            "assert importlib.util.find_spec('benchmarks') is None\n"
            "print(json.dumps(e.provenance()))" % str(site))
    env = dict(os.environ, PYTHONPATH=str(site))
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert '"git_commit": null' in done.stdout and "not run from a git checkout" in done.stdout  # and says why


def test_benchmarks_run_from_a_checkout():
    done = subprocess.run([sys.executable, "-m", "benchmarks", "--help"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and "benchmark suite" in done.stdout
