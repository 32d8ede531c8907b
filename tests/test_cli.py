"""`python ailrs.py` end to end on a tiny budget: run folder, resume, workers, bad input (Ctrl-C
and SIGTERM during training: test_faults.py). The run every test reads and the 2 workers' run
start `python ailrs.py`; the others run its entry point in this process (run_here)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ailrs
from expert import Expert, record, save
from highway import Highway
from in_process import run_here

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--n-directions", "2", "--top-k", "1", "--demo-episodes", "2", "--eval-episodes", "2",
        "--episode-seconds", "4", "--vehicles", "6", "--n-rays", "8", "--bc-steps", "50"]


def run(*args, timeout=120):
    return subprocess.run([sys.executable, "ailrs.py", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def here(*args, timeout=120):
    return run_here("ailrs.py", *args, timeout=timeout)


def theta_of(folder):
    with np.load(Path(folder) / "policy.npz", allow_pickle=False) as f:
        return f["theta"].copy()


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("runs") / "tiny"
    r = run("--iters", "3", "--workers", "1", "--out", str(folder), *TINY)
    assert r.returncode == 0, r.stderr
    return folder, r.stdout


def test_run_folder_and_results(tiny_run):
    folder, stdout = tiny_run
    for name in ("config.json", "progress.csv", "policy.npz", "results.json", "demos.npz",
                 "state.npz"):
        assert (folder / name).is_file(), name
    assert stdout.count("iter ") == 3 and "ETA" in stdout and "D(expert)" in stdout
    assert "Normalized number of lane changes" in stdout and "Rewards of lane changes" in stdout
    results = json.loads((folder / "results.json").read_text())
    assert (results["iteration"], results["iters"], results["finished"]) == (3, 3, True)
    policies = results["policies"]
    assert set(policies) == {"expert", "ailrs", "bc"}
    expert_changed_lanes = policies["expert"]["lane_changes"]["mean"] > 0
    for name in policies:
        assert set(policies[name]) == set(ailrs.RESULT_METRICS)
        for key, metric in policies[name].items():
            assert list(metric) == ["mean", "std", "ci95"]     # the interval next to the mean
            if key == "lane_changes_normalized" and not expert_changed_lanes:
                assert metric == {"mean": None, "std": None, "ci95": None}   # no denominator
            else:
                low, high = metric["ci95"]
                assert np.isfinite(metric["mean"]) and low <= metric["mean"] <= high
    assert policies["expert"]["agreement"] == {"mean": 1.0, "std": 0.0, "ci95": [1.0, 1.0]}
    assert results["eval_episodes"] == 2 and results["seed"] == 0
    assert [c["metric"] for c in results["claims"]] == ["lane_changes", "lane_change_reward"]
    for claim in results["claims"]:
        for name in ("ailrs", "bc"):
            assert claim[name]["verdict"] in ("supported", "contradicted", "undecided")
            assert claim[name]["ci95"][0] <= claim[name]["mean"] <= claim[name]["ci95"][1]
    assert "2 held-out episodes per policy, the same for each" in stdout
    assert "mean [95 % interval]" in stdout and "claim 1, more lane changes" in stdout
    lines = (folder / "progress.csv").read_text().splitlines()
    assert lines[0].startswith("iteration,") and len(lines) == 4
    # theta_3's learning-curve point: its interval and its episodes, in the file and the line
    last = dict(zip(lines[0].split(","), lines[-1].split(",")))
    assert float(last["eval_agreement_low"]) <= float(last["eval_agreement"]) <= \
        float(last["eval_agreement_high"]) and last["curve_episodes"] == "50"
    assert "θ_t on 50 episodes: agreement" in stdout
    config = json.loads((folder / "config.json").read_text())
    assert config["iters"] == 3 and config["n_directions"] == 2


def test_lane_changes_are_normalised_by_the_experts():
    per_policy = {"expert": {"lane_changes": np.array([4.0, 6.0]), "speed": np.zeros(2),
                             "lane_change_reward": np.zeros(2), "overtakes": np.zeros(2),
                             "collision": np.array([0.0, 1.0]), "return": np.zeros(2),
                             "agreement": np.ones(2), "action_switches": np.array([3.0, 5.0])}}
    per_policy["ailrs"] = dict(per_policy["expert"], lane_changes=np.array([10.0, 0.0]))
    results = ailrs.summarize_results(per_policy)
    assert results["ailrs"]["lane_changes_normalized"]["mean"] == pytest.approx(1.0)
    assert results["ailrs"]["lane_changes_normalized"]["std"] == pytest.approx(5.0 / 5.0)
    assert results["expert"]["collisions_per_100"]["mean"] == 50.0
    # [3, 5]: s = sqrt(2), s / sqrt(2) = 1, t(0.975, 1) = 12.706
    assert results["expert"]["action_switches"] == \
        {"mean": 4.0, "std": 1.0, "ci95": [4.0 - 12.706, 4.0 + 12.706]}


def test_every_policy_is_evaluated_on_the_same_env_seeds(tiny_run, tmp_path, monkeypatch):
    # The claims' differences are paired by episode: episode i of each policy has one env seed.
    import expert
    seeds, original = [], expert.run_episodes

    def recording(env, policy, episode_seeds):
        seeds.append(list(episode_seeds))
        return original(env, policy, episode_seeds)

    monkeypatch.setattr(expert, "run_episodes", recording)
    ailrs.run_evaluation(str(tmp_path), ailrs.load_run(tiny_run[0]))
    assert len(seeds) == 3 and seeds[0] == seeds[1] == seeds[2] == \
        [ailrs.EVAL_SEED_BASE, ailrs.EVAL_SEED_BASE + 1]


def test_resume_equals_uninterrupted(tiny_run, tmp_path):
    folder, _ = tiny_run
    part = tmp_path / "part"
    r = here("--iters", "1", "--workers", "1", "--out", str(part), *TINY)
    assert r.returncode == 0, r.stderr
    r = here("--resume", str(part), "--iters", "3")
    assert r.returncode == 0, r.stderr
    assert "resuming at iteration 1 of 3" in r.stdout
    np.testing.assert_array_equal(theta_of(part), theta_of(folder))
    assert json.loads((part / "results.json").read_text()) == \
        json.loads((folder / "results.json").read_text())


def test_workers_2_equals_workers_1(tiny_run, tmp_path):
    folder, _ = tiny_run
    other = tmp_path / "two"
    r = run("--iters", "3", "--workers", "2", "--out", str(other), *TINY)
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(theta_of(other), theta_of(folder))


def test_eval_and_watch_a_saved_run(tiny_run):
    folder, _ = tiny_run
    r = here("--eval", str(folder))
    assert r.returncode == 0, r.stderr
    assert "agreement" in r.stdout and "ailrs" in r.stdout
    r = here("--watch", str(folder), "--fps", "0")
    assert r.returncode == 0, r.stderr
    assert "ailrs:" in r.stdout


def test_reuse_demonstrations(tiny_run, tmp_path):
    folder, _ = tiny_run
    r = here("--iters", "1", "--workers", "1", "--out", str(tmp_path / "reuse"),
            "--demos", str(folder / "demos.npz"), *TINY)
    assert r.returncode == 0, r.stderr
    assert "demonstrations: 2 episodes" in r.stdout


def test_mismatched_demonstrations(tmp_path):
    env = Highway(n_rays=16, vehicles=4, episode_seconds=2.0)
    path = tmp_path / "demos16.npz"
    save(path, record(env, Expert.for_env(env), 1, 0))
    r = here("--iters", "1", "--out", str(tmp_path / "x"), "--demos", str(path), *TINY)
    assert r.returncode == 2 and "env in use" in r.stderr


def test_a_damaged_checkpoint_is_one_line_and_changes_nothing(tiny_run, tmp_path):
    folder, _ = tiny_run
    raw = (folder / "state.npz").read_bytes()
    with np.load(folder / "state.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    cases = {"truncated": None, "no theta": dict(arrays), "nan theta": dict(arrays),
             "other highway": dict(arrays)}
    del cases["no theta"]["theta"]
    cases["nan theta"]["theta"] = np.full_like(arrays["theta"], np.nan)
    settings = json.loads(arrays["settings"].tobytes())
    cases["other highway"]["settings"] = np.frombuffer(
        json.dumps(dict(settings, n_rays=9)).encode(), dtype=np.uint8)
    for case, content in cases.items():
        broken = tmp_path / case.replace(" ", "-")
        broken.mkdir()
        if content is None:
            (broken / "state.npz").write_bytes(raw[:len(raw) // 2])
        else:
            np.savez(broken / "state.npz", **content)
        before = (broken / "state.npz").read_bytes()
        for mode in ("--eval", "--resume", "--watch"):
            r = here(mode, str(broken))
            assert r.returncode == 2 and r.stderr.count("\n") == 1, (case, mode, r.stderr)
            assert "state.npz" in r.stderr and ("not a valid AILRS checkpoint" in r.stderr
                                                or "not a readable .npz" in r.stderr), r.stderr
        assert sorted(p.name for p in broken.iterdir()) == ["state.npz"]
        assert (broken / "state.npz").read_bytes() == before


def test_a_used_run_folder_is_not_overwritten(tiny_run):
    folder, _ = tiny_run
    r = here("--iters", "1", "--out", str(folder), *TINY)
    assert r.returncode == 2 and "--resume" in r.stderr


def test_help_names_every_paper_symbol():
    r = here("--help")
    assert r.returncode == 0
    for text in ("N: random directions", "K: number of best", "α: the ARS", "ν: scale", "Max Iteration"):
        assert text in r.stdout


def test_figures_with_matplotlib(tiny_run, tmp_path):
    pytest.importorskip("matplotlib")
    folder, _ = tiny_run
    results = json.loads((folder / "results.json").read_text())["policies"]
    history = ailrs.load_state(folder / "state.npz").history
    written = ailrs.plot_results(results, history, str(tmp_path), ailrs.read_curve(history))
    assert written == ["lane_changes.png", "lane_change_reward.png", "learning_curve.png"]
    for name in written:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_every_file_is_written_whole_checkpoint_first(tmp_path, monkeypatch):
    # Every file of a run folder goes through expert.write_atomic, the checkpoint of
    # iteration 0 first; then one checkpoint and progress.csv an iteration; the people's files.
    import expert
    written, original = [], expert.write_atomic

    def recording(path, write, **kwargs):
        written.append(Path(path).name)
        return original(path, write, **kwargs)

    monkeypatch.setattr(expert, "write_atomic", recording)
    folder = tmp_path / "order"
    r = here("--iters", "2", "--workers", "1", "--eval-every", "0", "--out", str(folder), *TINY)
    assert r.returncode == 0, r.stderr
    assert written[:4] == ["state.npz", "demos.npz", "config.json", "progress.csv"]
    assert written[4:8] == ["state.npz", "progress.csv"] * 2
    assert written[8:10] == ["policy.npz", "results.json"]
    assert sorted(set(written)) == sorted(p.name for p in folder.iterdir())
