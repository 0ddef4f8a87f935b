"""train and eval end to end with real processes (no mocks): the quick pipeline, resume after an
interruption or damage, bad input, and ``python -m train`` (model, TensorBoard tags, checkpoints,
--resume). The sweep's own tests (the Ray backend with a worker that dies) are in test_sweep.py."""

from __future__ import annotations

import json
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest

from eval.configs import ConfigError, load_experiment, parse_set, run_seeds
from eval.files import is_timing_column
from eval.report import FIGURE_KINDS
from qcp_envs.metrics import PLANNER_KEYS, SHARED_KEYS
from helpers import QUICK_SLICE, RUN_CSV_DAMAGE, ROOT, SUBPROCESS_ENV, damage_run_csv, metrics_table, run_python

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------------------- eval
@pytest.mark.slow
def test_quick_pipeline_end_to_end(quick):
    config = load_experiment(quick=True)
    games, algos, seeds = list(config["games"]), config["algorithms"], len(run_seeds(config))
    runs = sorted((quick / "runs").rglob("*.csv"))
    assert len(runs) == len(games) * len(algos) * seeds
    assert not list(quick.rglob("*.tmp")), "a temp file was left behind"
    frame = pd.read_csv(quick / "metrics.csv")
    assert set(frame["game"]) == set(games) and set(frame["algo"]) == set(algos)
    for key in (*SHARED_KEYS, *PLANNER_KEYS, "dataset_size", "run_seed", "eval_success_rate"):
        assert key in frame, key
    # paired seeds: seed k of a game is one run seed for every algorithm, and differs between seeds
    seeding = frame.groupby(["game", "seed"])["run_seed"].nunique()
    assert (seeding == 1).all(), seeding
    assert frame.groupby("game")["run_seed"].nunique().eq(seeds).all()
    for (game, algo, seed), g in frame.groupby(["game", "algo", "seed"]):
        iterations = list(range(1, config["games"][game]["iterations"] + 1))
        if algo in config["kinds"]:  # a learner's windows: PPO's whole rollouts may overshoot the budget
            assert list(g["iteration"])[:len(iterations)] == iterations
        else:
            assert list(g["iteration"]) == iterations
        assert (np.diff(g["distinct_states"]) == g["new_distinct_states"].iloc[1:]).all()
        if algo not in config["kinds"]:
            assert (np.diff(g["expanded_states"]) == g["new_expanded_states"].iloc[1:]).all()
        else:
            assert g["expanded_states"].isna().all()  # a learner expands nothing
    assert frame["normalized_reward"].between(0, 1).all()

    # figures: valid PNGs that matplotlib reads back, every kind for every game
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    for game in games:
        for kind in FIGURE_KINDS:
            path = quick / "figures" / f"{game}_{kind}.png"
            assert path.read_bytes()[:8] == PNG_SIGNATURE, path
            image = mpimg.imread(path)
            assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100

    # the markdown table parses: one row per game x algorithm, mean [lo, hi] cells
    text = (quick / "results.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| ") and "[" in line and "**" not in line]
    table_rows = [r for r in rows if r.split("|")[2].strip() in algos]
    assert len(table_rows) == len(games) * len(algos)
    for row in table_rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        mean, lo, hi = (float(x.replace(",", "")) for x in
                        cells[3].replace("[", " ").replace("]", " ").replace(",", " ").split())
        assert lo <= mean <= hi
    summary = pd.read_csv(quick / "results.csv")
    # one row per game x algorithm, and each game's reference row last: the exact optimum of the
    # finite games (its searches always succeed), the stated search of the hand-over
    assert len(summary) == len(games) * len(algos) + len(games)
    references = summary[~summary["algo"].isin(algos)].set_index("game")["algo"].to_dict()
    assert references == {"coopnav": "optimal", "door": "optimal", "handover": "reference"}
    optimal = summary[summary["algo"] == "optimal"]
    assert (optimal["plan_success_rate_mean"] == 1.0).all() and optimal["expanded_states_mean"].isna().all()
    assert "/ reference" in text and (quick / "reference.csv").is_file()
    rows_of_algos = summary[summary["algo"].isin(algos)]
    assert (rows_of_algos["final_reward_lo"] <= rows_of_algos["final_reward_hi"]).all()

    # every claim is evaluated, in the file and on stdout
    claims = json.loads((quick / "claims.json").read_text())
    from eval.claims import all_claims, headline

    assert len(headline(claims)) == len(all_claims()) == 12  # and the same claims on the paper's Q-CP (GMR)
    assert len(claims) == 12 + len(all_claims("qcp-paper")) and {c["qcp"] for c in claims} == {"qcp", "qcp-paper"}
    assert {c["verdict"] for c in claims} <= {"HELD", "NOT HELD", "INCONCLUSIVE"}
    for claim in claims:  # every test has its estimate, paired interval and number of seeds
        assert claim["tests"] and claim["seeds"] == seeds
        for t in claim["tests"]:
            lo, hi = t["ci95"]
            assert lo <= hi and t["seeds"] == seeds and t["verdict"] in ("HELD", "NOT HELD", "INCONCLUSIVE")
    stdout = (quick / "_stdout.txt").read_text()
    assert sum(stdout.count(f"{v}]") for v in ("HELD", "INCONCLUSIVE")) == len(claims)  # one line per claim, qcp-paper's too (NOT HELD] ends in HELD])
    # a quick run says what it is in the first line of its reports
    for name in ("results.md", "claims.md"):
        text_lines = [line for line in (quick / name).read_text().splitlines() if line.strip()]
        assert text_lines[1].startswith("**Quick smoke run**"), name  # after the title
    # per-seed results: a row per run, and a dot plot per game
    per_seed = pd.read_csv(quick / "per_seed.csv")
    assert len(per_seed[per_seed["algo"].isin(algos)]) == len(games) * len(algos) * seeds
    assert per_seed.loc[per_seed["algo"] == "vanilla-uct", "states_ratio"].eq(1.0).all()
    assert "runs that never succeed" in text
    for game in games:
        assert (quick / "figures" / f"{game}_per_seed.png").read_bytes()[:8] == PNG_SIGNATURE
    assert "claims" in (quick / "claims.md").read_text()
    assert json.loads((quick / "timing.json").read_text())["total_run_time_s"] > 0
    experiment = json.loads((quick / "experiment.json").read_text())  # what produced the results
    assert experiment["versions"]["gymnasium"] == gym.__version__ and experiment["versions"]["torch"]
    assert "git_commit" in experiment and "python" in experiment
    assert (rows_of_algos["eval_success_rate_lo"].between(0, 1).all()
            and rows_of_algos["eval_success_rate_hi"].between(0, 1).all())


@pytest.mark.slow
def test_resume_redoes_only_the_missing_run(quick, tmp_path):
    out = tmp_path / "results"
    shutil.copytree(quick, out)
    victim = out / "runs" / "door" / "qcp" / "seed101.csv"
    victim.unlink()
    stale = out / "figures" / ".door_reward.png.0123456789ab.tmp"  # a figure write that was killed
    stale.write_bytes(b"\x89PNG")
    others = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*.csv")}
    proc = run_python(["-m", "eval", "paper", "--quick", "--out", str(out), "--workers", "1", "--no-progress"])
    runs = len(others) + 1
    assert f"{runs - 1} of {runs} runs already complete" in proc.stdout and "ran 1 runs" in proc.stdout
    assert victim.is_file() and not stale.exists()
    assert all(p.stat().st_mtime_ns == m for p, m in others.items()), "a finished run was redone"
    pd.testing.assert_frame_equal(metrics_table(out), metrics_table(quick))  # same numbers as the uninterrupted sweep


@pytest.mark.slow
def test_damaged_runs_are_redone_and_named(quick, tmp_path):
    out = tmp_path / "results"
    shutil.copytree(quick, out)
    runs = [("door", "qcp"), ("coopnav", "vanilla-uct"), ("handover", "qcp"), ("door", "td-search"), ("coopnav", "qcp")]
    victims = {how: out / "runs" / game / algo / "seed100.csv" for how, (game, algo) in zip(RUN_CSV_DAMAGE, runs)}
    for how, path in victims.items():
        damage_run_csv(path, how)
    (out / "reference.csv").write_text("".join((out / "reference.csv").read_text().splitlines(True)[:-1]))
    proc = run_python(["-m", "eval", "paper", "--quick", "--out", str(out), "--workers", "2", "--no-progress"], timeout=900)
    assert f"ran {len(victims)} runs" in proc.stdout, proc.stdout
    for path in victims.values():
        name = "/".join(path.parts[-3:-1]) + "/seed100"
        assert f"redoing {name}:" in proc.stdout, name
    assert "reference rows of" in proc.stdout and "recomputing" in proc.stdout
    pd.testing.assert_frame_equal(metrics_table(out), metrics_table(quick))
    assert pd.read_csv(out / "reference.csv").drop(columns=["reference_hash"]).equals(
        pd.read_csv(quick / "reference.csv").drop(columns=["reference_hash"]))


@pytest.mark.slow
def test_report_smooths_the_reward_curves_on_request(quick, tmp_path):
    out = tmp_path / "results"
    shutil.copytree(quick, out)
    run_python(["-m", "eval", "report", "--quick", "--out", str(out), "--smooth", "2"])
    for game in load_experiment(quick=True)["games"]:
        assert (out / "figures" / f"{game}_reward.png").read_bytes() != (quick / "figures" / f"{game}_reward.png").read_bytes()
        assert (out / "figures" / f"{game}_states.png").read_bytes() == (quick / "figures" / f"{game}_states.png").read_bytes()
    bad = subprocess.run([sys.executable, "-m", "eval", "report", "--quick", "--out", str(out), "--smooth", "0"],
                         cwd=ROOT, env=SUBPROCESS_ENV, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--smooth: must be a whole number of iterations >= 1, got '0'" in bad.stderr


@pytest.mark.slow
def test_killed_sweep_resumes_without_corruption(quick, tmp_path):
    out = tmp_path / "results"
    args = ["-m", "eval", "paper", "--quick", "--out", str(out), "--workers", "1", "--no-progress", *QUICK_SLICE]
    proc = subprocess.Popen([sys.executable, *args], cwd=ROOT, env=SUBPROCESS_ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "runs").rglob("*.csv")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # mid-way: at least one run done, others not
    proc.wait()
    finished = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("*.csv")}
    assert 1 <= len(finished) < 4
    assert not list(out.rglob("*.tmp")) or all(p.name.startswith(".") for p in out.rglob("*.tmp"))
    for path in finished:  # what was written is whole
        frame = pd.read_csv(path)
        assert len(frame) == int(frame["n_iterations"].iloc[0])
    rerun = run_python(args)
    assert f"{len(finished)} of 4 runs already complete" in rerun.stdout
    assert all(p.stat().st_mtime_ns == m for p, m in finished.items())
    sliced = metrics_table(quick, lambda f: (f["game"] == "handover") & f["algo"].isin(["random-uct", "td-search"]))
    pd.testing.assert_frame_equal(metrics_table(out), sliced)
    claims = json.loads((out / "claims.json").read_text())
    assert {c["verdict"] for c in claims} <= {"HELD", "NOT HELD", "INCONCLUSIVE", "NOT EVALUATED"}


def _unwritable_dir(tmp_path: pathlib.Path) -> pathlib.Path:
    """A folder this process cannot write in: a read-only one, or for root (whom permissions do
    not stop) a pseudo file system's."""
    def writable(folder):
        try:
            (folder / ".probe").touch()
        except OSError:
            return False
        (folder / ".probe").unlink()
        return True

    read_only = tmp_path / "read-only"
    read_only.mkdir()
    read_only.chmod(0o555)
    for folder in (read_only, pathlib.Path("/sys"), pathlib.Path("/proc")):
        if folder.is_dir() and not writable(folder):
            return folder
    pytest.skip("no folder that this user cannot write in")


#: bad input to `python -m eval paper`: each must end with exit code 2, before any run, and one
#: error line holding these words
EVAL_BAD_INPUT = [
    (["--algos", "nope"], ["nope", "qcp"]),
    (["--games", "mars"], ["mars", "coopnav"]),
    (["--set", "seeds"], ["KEY=VALUE"]),
    (["--config", "missing.yaml"], ["missing.yaml"]),
    (["--set", "games.coopnav.planner.n_simulatons=3"], ["'n_simulatons'", "Did you mean 'n_simulations'?"]),
    (["--set", "games.coopnav.planner.n_simulations=-3"],
     ["coopnav / qcp", "n_simulations must be an integer >= 1", "-3"]),
    (["--set", "games.door.qcp.policy_kwargs.warm_step=6"], ["'warm_step'", "'warm_steps'"]),
    (["--set", "games.coopnav.iterations=-1"], ["games.coopnav.iterations must be an integer >= 1", "-1"]),
    (["--set", "defaults.planner.horizon=0"], ["horizon must be an integer >= 1", "got 0"]),
    (["--set", "seeds=abc"], ["seeds must be a count, a range 'FIRST-LAST' or a list", "'abc'"]),
    (["--set", "seeds.evaluation=0-3"], ["seeds.tuning and seeds.evaluation must be disjoint", "both name [0, 1"]),
    (["--set", "seeds.validation=0-3"], ["unknown seed set 'validation'", "evaluation, tuning"]),
    (["--set", "seedz=3"], ["unknown key 'seedz'", "Did you mean 'seeds'"]),
    (["--set", "games.nope.x=1"], ["unknown game 'nope'", "coopnav, door, handover"]),
    (["--set", "games.coopnav.plannr.policy_steps=2"], ["'plannr'", "Did you mean 'planner'?"]),
    (["--set", "games.coopnav.policy_steps=2"], ["'policy_steps' in games.coopnav", "games.coopnav.planner.KEY"]),
    (["--set", "games.door.env=qcp/Door-v0"], ["qcp/Door-v0", "qcp/DoorPassing-v1"]),
    (["--all", "--set", "defaults.learner.log_every=0"], ["log_every", "must be an integer >= 1", "got 0"]),
    (["--seeds", "0"], ["--seeds must be >= 1"]),
    (["--workers", "0"], ["--workers must be >= 1"]),
    (["--set", "games.door.reference=best"], ["games.door.reference", "'optimal', 'none'"]),
    (["--set", "games.handover.reference.algo=mcts"], ["'mcts' is not a registered algorithm", "vanilla-uct"]),
]


@pytest.mark.parametrize("argv, words", EVAL_BAD_INPUT, ids=[" ".join(a) for a, _ in EVAL_BAD_INPUT])
def test_eval_bad_input_is_one_line_and_exit_2_before_any_run(capsys, tmp_path, argv, words):
    from eval.__main__ import main

    out = tmp_path / "results"
    with pytest.raises(SystemExit) as exc:
        main(["paper", "--quick", "--out", str(out), *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1 and "Traceback" not in err, err
    assert all(w in errors[0] for w in words), (argv, err)
    assert not out.exists(), "a run started before the input was checked"


def test_eval_and_train_refuse_an_output_folder_they_cannot_create(capsys, tmp_path):
    from eval.__main__ import main as eval_main
    from train.__main__ import main as train_main

    (tmp_path / "afile").write_text("")
    read_only = _unwritable_dir(tmp_path)
    cases = [(tmp_path / "afile" / "sub", "is a file"), (tmp_path / "afile", "is a file"),
             (read_only / "sub", "cannot be created"), (read_only, "not writable")]
    for folder, words in cases:
        for main, argv in ((eval_main, ["paper", "--quick", "--out", str(folder)]),
                           (train_main, ["--algo", "qcp", "--env", "qcp/DoorPassing-v1", "--timesteps", "3",
                                         "--logdir", str(folder)])):
            with pytest.raises(SystemExit) as exc:
                main(argv)
            assert exc.value.code == 2
            err = capsys.readouterr().err
            errors = [line for line in err.splitlines() if "error:" in line]
            assert len(errors) == 1 and str(folder) in errors[0] and words in errors[0], err


def test_set_values_are_literals():
    assert parse_set("n_simulations=32") == ("n_simulations", 32)
    assert parse_set("policy_kwargs.max_components=6") == ("policy_kwargs.max_components", 6)
    assert parse_set("x=[1, 2]") == ("x", [1, 2])
    assert parse_set("x=true") == ("x", True) and parse_set("x=None") == ("x", None)
    assert parse_set("x={'a': 0.5}") == ("x", {"a": 0.5}) and parse_set("x=MlpPolicy") == ("x", "MlpPolicy")
    for bad in ("novalue", "=3", "a..b=1", "x=", "x=[1, 2"):
        with pytest.raises(ConfigError):
            parse_set(bad)


# ---------------------------------------------------------------------------------------- train
TRAIN_SMALL = ["--set", "policy_steps=3", "--set", "n_simulations=3", "--set", "rollout.length=3",
               "--set", "policy_kwargs.warm_steps=20"]


def _train_args(logdir, *extra):
    return ["-m", "train", "--algo", "qcp", "--env", "qcp/DoorPassing-v1", "--seed", "3", "--logdir", str(logdir),
            "--checkpoint-freq", "3", *TRAIN_SMALL, *extra]


def _straight(timesteps):
    """The uninterrupted run the resumed ones must equal."""
    import gymnasium as gym

    import baselines

    agent = baselines.make_agent("qcp", gym.make("qcp/DoorPassing-v1"), seed=3, policy_steps=3, n_simulations=3,
                                 rollout={"length": 3}, policy_kwargs={"warm_steps": 20})
    return agent.learn(timesteps)


def _reproducible(history):
    return [{k: v for k, v in h.items() if not is_timing_column(k)} for h in history]


def _scalars(run_dir: pathlib.Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the run's TensorBoard folder as written (no purging of out-of-order steps)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folders = {p.parent for p in run_dir.rglob("events.out.tfevents.*")}
    assert len(folders) == 1, f"one TensorBoard run expected, got {sorted(folders)}"
    acc = EventAccumulator(str(folders.pop()), purge_orphaned_data=False)
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _load(path):
    import gymnasium as gym

    import baselines
    import qcp_envs  # noqa: F401

    return baselines.load_agent("qcp", path, gym.make("qcp/DoorPassing-v1"))


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[pathlib.Path, str]:
    """A 9-step run (3 iterations) with a checkpoint every 3 steps."""
    logdir = tmp_path_factory.mktemp("train")
    proc = run_python(_train_args(logdir, "--timesteps", "9"))
    return logdir / "qcp_DoorPassing-v1_s3", proc.stdout


@pytest.mark.slow
def test_train_end_to_end_checkpoints_and_resume(trained, tmp_path):
    from qcp_envs.metrics import REWARD_CURVES, TAGS, curve_step

    source, stdout = trained
    run_dir = tmp_path / source.name
    shutil.copytree(source, run_dir)
    model = run_dir / "model.zip"
    assert f"model saved to {source / 'model.zip'}" in stdout
    agent = _load(model)
    assert agent.num_timesteps == 9 and len(agent.history) == 3
    ckpts = sorted((run_dir / "checkpoints").glob("qcp_*_steps.zip"))
    assert [p.name for p in ckpts] == ["qcp_3_steps.zip", "qcp_6_steps.zip", "qcp_9_steps.zip"]
    for path in ckpts:  # a checkpoint holds what its name says: N timesteps, all of them committed
        n = int(path.name.split("_")[1])
        saved = _load(path)
        assert (saved.num_timesteps, saved._completed_timesteps, len(saved.history)) == (n, n, n // 3), path.name
    assert set(TAGS.values()) <= set(_scalars(run_dir))

    # killed after the 6-step checkpoint, once iteration 3 was logged: --resume continues from it to 15 steps
    model.unlink()
    ckpts[-1].unlink()
    proc = run_python([*_train_args(tmp_path, "--timesteps", "15", "--resume")])
    assert "resuming" in proc.stdout and "qcp_6_steps.zip" in proc.stdout
    resumed = _load(model)
    assert resumed.num_timesteps == 15 and len(resumed.history) == 5
    straight = _straight(15)  # ... exactly as an uninterrupted run of 15 steps
    assert _reproducible(resumed.history) == _reproducible(straight.history)
    # one TensorBoard curve per tag, every iteration logged once, as the uninterrupted run would
    scalars = _scalars(run_dir)
    assert [s for s, _ in scalars[TAGS["normalized_reward"]]] == [3, 6, 9, 12, 15]
    np.testing.assert_allclose([v for _, v in scalars[TAGS["normalized_reward"]]],
                               [h["normalized_reward"] for h in straight.history], rtol=1e-6)
    curve = REWARD_CURVES["expanded_states"]
    assert [s for s, _ in scalars[curve]] == [curve_step("expanded_states", h["expanded_states"]) for h in straight.history]


@pytest.mark.slow
def test_train_resume_falls_back_to_the_newest_checkpoint_that_loads(trained, tmp_path):
    source, _ = trained
    run_dir = tmp_path / source.name
    shutil.copytree(source, run_dir)
    (run_dir / "model.zip").unlink()
    ckpts = run_dir / "checkpoints"
    (ckpts / "qcp_9_steps.zip").write_bytes(b"")  # what a kill during an in-place write leaves
    (ckpts / ".qcp_12_steps.zip.0123abcd.tmp").write_bytes(b"PK\x03\x04")  # ... and during an atomic one
    proc = run_python([*_train_args(tmp_path, "--timesteps", "12", "--resume")])
    assert "cannot load" in proc.stderr and "qcp_9_steps.zip" in proc.stderr
    assert "resuming" in proc.stdout and "qcp_6_steps.zip" in proc.stdout
    assert not list(run_dir.rglob("*.tmp"))
    resumed = _load(run_dir / "model.zip")
    assert _reproducible(resumed.history) == _reproducible(_straight(12).history)
    assert [s for s, _ in _scalars(run_dir)["bench/normalized_reward"]] == [3, 6, 9, 12]


def test_train_bad_arguments_are_named(capsys, tmp_path):
    from train.__main__ import main

    common = ["--timesteps", "3", "--logdir", str(tmp_path)]
    bad_experiment = tmp_path / "exp.yaml"
    bad_experiment.write_text((ROOT / "eval" / "experiments" / "paper.yaml").read_text() + "seedz: 3\n")
    cases = (
        (["--algo", "nope", "--env", "qcp/DoorPassing-v1"], ["unknown algorithm 'nope'", "qcp", "vanilla-uct"]),
        (["--algo", "qcp", "--env", "qcp/Mars-v0"], ["unknown env 'qcp/Mars-v0'", "qcp/DoorPassing-v1"]),
        (["--algo", "qcp", "--env", "qcp/DoorPassing-v1", "--set", "n_simulations"], ["malformed --set", "KEY=VALUE"]),
        (["--algo", "qcp", "--env", "qcp/DoorPassing-v1", "--set", "bogus=1"], ["bogus"]),
        (["--algo", "qcp", "--env", "qcp/DoorPassing-v1", "--set", "n_simulatons=3"],
         ["Did you mean 'n_simulations'?"]),
        (["--algo", "qcp", "--env", "qcp/DoorPassing-v1", "--set", "n_simulations=-3"], ["n_simulations", ">= 1"]),
        (["--algo", "qcp", "--env", "qcp/DoorPassing-v1", "--set", "policy_kwargs.warm_step=6"],
         ["Did you mean 'warm_steps'"]),
        (["--algo", "qcp", "--env", "qcp/DoorPassing-v1", "--config", str(bad_experiment)],
         ["unknown key 'seedz'", "Did you mean 'seeds'"]),
        (["--algo", "qcp", "--env", "qcp/DoorPassing-v1", "--config", str(tmp_path / "none.yaml")], ["none.yaml"]),
    )
    for argv, words in cases:
        with pytest.raises(SystemExit) as exc:
            main(argv + common)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert all(w in err for w in words), (argv, err)


def test_train_takes_the_experiment_config(tmp_path):
    from train.__main__ import main

    config = tmp_path / "exp.yaml"
    config.write_text((ROOT / "eval" / "experiments" / "paper.yaml").read_text())
    assert main(["--algo", "qcp-paper", "--env", "qcp/YoubotHandover-v0", "--config", str(config),
                 "--set", "policy_steps=2", "--set", "n_simulations=2", "--timesteps", "4", "--logdir", str(tmp_path),
                 "--no-progress"]) == 0
    import yaml

    saved = yaml.safe_load((tmp_path / "qcp-paper_YoubotHandover-v0_s0" / "config.yaml").read_text())
    assert saved["hyperparameters"]["policy_steps"] == 2 and saved["hyperparameters"]["policy_kwargs"] == {
        "max_components": 5}  # the game's qcp-paper layer


def test_packaged_configs_are_taken_by_name_from_any_folder(tmp_path, monkeypatch, capsys):
    import yaml

    from eval.__main__ import main as eval_main
    from eval.configs import load_config
    from train.__main__ import main as train_main

    monkeypatch.chdir(tmp_path)  # no eval/experiments/ here, as with a wheel installed elsewhere
    assert load_experiment("paper") == load_experiment("paper.yaml") and "door" in load_experiment("paper")["games"]
    with pytest.raises(ConfigError, match="the packaged configs are paper, scaling, train_qcp_door"):
        load_config("eval/experiments/paper.yaml")
    assert train_main(["--algo", "qcp", "--env", "qcp/DoorPassing-v1", "--config", "train_qcp_door",
                       "--set", "policy_steps=2", "--set", "n_simulations=2", "--timesteps", "2", "--logdir", "runs",
                       "--no-progress"]) == 0
    saved = yaml.safe_load((tmp_path / "runs" / "qcp_DoorPassing-v1_s0" / "config.yaml").read_text())
    assert saved["hyperparameters"]["lambda_0"] == 0.5 and saved["hyperparameters"]["n_simulations"] == 2
    with pytest.raises(SystemExit):  # eval reads the packaged experiment by name (and checks it)
        eval_main(["paper", "--config", "paper", "--set", "seedz=3"])
    assert "unknown key 'seedz'" in capsys.readouterr().err


@pytest.mark.slow
def test_a_missing_extra_is_named_with_its_pip_install(tmp_path):
    """ppo-shared without SuperSuit: eval --all and train --algo ppo-shared say what to install."""
    script = (
        "import sys; sys.modules['supersuit'] = None  # as if SuperSuit were not installed\n"
        "from eval.__main__ import main as eval_main\n"
        "from train.__main__ import main as train_main\n"
        "for main, argv in ((eval_main, ['paper', '--quick', '--all', '--out', sys.argv[1]]),\n"
        "                   (train_main, ['--algo', 'ppo-shared', '--env', 'qcp/CoopNav-3-v0', '--timesteps', '2',\n"
        "                                 '--logdir', sys.argv[2]])):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit as exc:\n"
        "        print('exit', exc.code)\n"
    )
    out = tmp_path / "results"
    proc = subprocess.run([sys.executable, "-c", script, str(out), str(tmp_path / "runs")], cwd=ROOT, env=SUBPROCESS_ENV,
                          capture_output=True, text=True, timeout=240)
    assert proc.stdout.split() == ["exit", "2", "exit", "2"], proc.stdout + proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    assert len(errors) == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert all("ppo-shared needs SuperSuit: pip install 'qcp-bench[ppo-shared]'" in e for e in errors), errors
    assert not out.exists(), "eval started the sweep"


@pytest.mark.slow
def test_train_prints_progress_lines_as_it_goes_when_not_on_a_terminal(tmp_path):
    proc = subprocess.Popen([sys.executable, *_train_args(tmp_path, "--timesteps", "15")], cwd=ROOT, env=SUBPROCESS_ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    said = proc.stdout.readline()  # which search runs, then (a pipe, not a terminal: no bar) a line per 5%
    first = proc.stdout.readline()
    running = proc.poll() is None
    assert said.startswith("qcp_DoorPassing-v1_s3: search: compiled"), said
    rest = proc.stdout.read()
    assert proc.wait(timeout=240) == 0
    assert first.startswith("qcp_DoorPassing-v1_s3: 3/15 timesteps (20%), 1 iterations, normalized reward"), first
    assert running, "the first progress line came only when train ended"
    lines = [first, *rest.splitlines()]
    assert [line.split()[1] for line in lines[:5]] == ["3/15", "6/15", "9/15", "12/15", "15/15"]


def test_train_imports_a_game_module_given_as_module_colon_id(tmp_path, monkeypatch, capsys):
    import gymnasium as gym
    import yaml

    from train.__main__ import main

    (tmp_path / "tinygames.py").write_text(
        "import gymnasium as gym\n"
        "from qcp_envs import coop_nav_3_v0\n"
        "gym.register('tiny/Nav-v0', entry_point=lambda **kw: coop_nav_3_v0.team_env(n_agents=2, grid_size=3, **kw))\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    argv = ["--algo", "random-uct", "--timesteps", "4", "--set", "policy_steps=2", "--set", "n_simulations=2",
            "--logdir", str(tmp_path / "runs"), "--no-progress"]
    try:
        with pytest.raises(SystemExit):  # not imported: the error says how to import it
            main(["--env", "tiny/Nav-v0", *argv])
        assert "--env MODULE:ID imports the module" in capsys.readouterr().err
        with pytest.raises(SystemExit):
            main(["--env", "tinygamez:tiny/Nav-v0", *argv])
        assert "cannot import 'tinygamez'" in capsys.readouterr().err
        assert main(["--env", "tinygames:tiny/Nav-v0", *argv]) == 0
    finally:
        gym.registry.pop("tiny/Nav-v0", None)
    run_dir = tmp_path / "runs" / "random-uct_Nav-v0_s0"
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["env"] == "tinygames:tiny/Nav-v0"
    assert (run_dir / "model.zip").is_file()
