"""The distributions a user installs: built with ``python -m build`` (sdist, then the wheel from the
sdist), listed, and the wheel installed into a folder of its own (the ``dists`` and ``installed``
fixtures of conftest.py, built once a session: test_docs.py runs the docs' commands from it too)."""

from __future__ import annotations

import email
import os
import subprocess
import sys
import tarfile
import zipfile

import pytest

from helpers import ROOT, outside as _outside

PACKAGES = {"qcp_envs", "qcp_agents", "baselines", "train", "eval"}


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
    code = ("import importlib.util, json, eval.provenance as p, qcp_envs\n"
            "assert qcp_envs.__file__.startswith(%r)\n"
            "assert importlib.util.find_spec('benchmarks') is None\n"
            "print(json.dumps(p.provenance()))" % str(site))
    env = dict(os.environ, PYTHONPATH=str(site))
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert '"git_commit": null' in done.stdout and "not run from a git checkout" in done.stdout  # and says why


def test_benchmarks_run_from_a_checkout():
    done = subprocess.run([sys.executable, "-m", "benchmarks", "--help"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and "benchmark suite" in done.stdout


@pytest.mark.slow
def test_check_game_from_the_installed_wheel_on_a_third_party_game(installed, tmp_path):
    """docs/planning_model.md's game, in a folder of its own, checked by the installed package's
    ``baselines.testing.check_game`` (no file of the checkout, no test of ours on the path)."""
    from helpers import write_module_blocks

    game = tmp_path / "game"
    game.mkdir()
    assert "rendezvous_v0" in write_module_blocks(ROOT / "docs" / "planning_model.md", game)
    code = ("import rendezvous_v0, qcp_envs\n"
            "from baselines.testing import check_game\n"
            "assert qcp_envs.__file__.startswith(%r), qcp_envs.__file__\n"
            "print(len(check_game('my/Rendezvous-v0')), 'checks passed')" % str(installed))
    done = subprocess.run([sys.executable, "-c", code], env=_outside(installed, game), cwd=tmp_path,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().endswith("13 checks passed")


@pytest.mark.parametrize("script", ["qcp-train", "qcp-eval"])
def test_console_scripts_of_the_wheel_explain_themselves_without_loading_the_games(installed, tmp_path, script):
    """``qcp-train --help`` / ``qcp-eval --help`` from the installed wheel, in a folder holding a
    user's own ``train.py`` and ``eval.py`` (which ``python -m train`` would run): the package's
    parser answers, and no game, numba, torch or SB3 is imported before the arguments are parsed."""
    for name in ("train.py", "eval.py"):
        (tmp_path / name).write_text("raise SystemExit('the user file ran')\n")
    # run as the shell runs it (the script's folder first on sys.path, not the working directory);
    # -X importtime lists every module imported
    done = subprocess.run([sys.executable, "-X", "importtime", str(installed / "bin" / script), "--help"],
                          env=_outside(installed), cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "usage:" in done.stdout and "the user file ran" not in done.stdout + done.stderr
    imported = {line.rsplit("|", 1)[1].strip() for line in done.stderr.splitlines() if line.startswith("import time:")}
    heavy = sorted(m for m in imported if m.split(".")[0] in ("torch", "numba", "stable_baselines3", "pybullet",
                                                                 "sklearn", "ray") or m.startswith("qcp_envs.scenarios"))
    assert heavy == [], f"{script} --help imports {heavy[:8]}"


@pytest.mark.slow
def test_installed_qcp_train_imports_a_game_module_from_the_current_folder(installed, tmp_path):
    """docs/planning_model.md's ``qcp-train --env rendezvous_v0:my/Rendezvous-v0`` as the installed
    command runs it, from the folder holding the user's game module: no PYTHONPATH to that folder,
    no checkout (PYTHONSAFEPATH=1, the wheel only), and the module is imported from the cwd."""
    from helpers import write_module_blocks

    game = tmp_path / "game"
    game.mkdir()
    assert "rendezvous_v0" in write_module_blocks(ROOT / "docs" / "planning_model.md", game)
    done = subprocess.run([sys.executable, str(installed / "bin" / "qcp-train"), "--algo", "vanilla-uct",
                           "--env", "rendezvous_v0:my/Rendezvous-v0", "--timesteps", "4", "--set", "policy_steps=2",
                           "--set", "n_simulations=4", "--no-progress"],
                          env=_outside(installed), cwd=game, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    run_dir = game / "runs" / "vanilla-uct_Rendezvous-v0_s0"
    assert (run_dir / "model.zip").is_file(), sorted(p.name for p in (game / "runs").rglob("*"))
