"""Every reported figure's uncertainty: `ailrs.interval` (the one 95 % interval), the paired
comparison with the expert and the paper's two claims judged from it, the printed table, the
learning curve's progress line, and `tests/bench.py --seeds-table`."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

import ailrs
import bench


# ---------- the interval


def test_the_interval_is_the_mean_plus_minus_t_standard_errors():
    # By hand: mean 3, s = sqrt(10 / 4), s / sqrt(5) = 0.70711, t(0.975, 4) = 2.776.
    mean, low, high = ailrs.interval([1.0, 2.0, 3.0, 4.0, 5.0])
    assert mean == 3.0
    assert (low, high) == pytest.approx((3.0 - 1.962928, 3.0 + 1.962928), abs=1e-6)
    # and for many values, the same formula from np.std: t(0.975, 249) = 1.970 (1.96 beyond)
    values = np.random.default_rng(0).exponential(2.0, 250)
    half = 1.9696 * np.std(values, ddof=1) / np.sqrt(250)
    assert ailrs.interval(values) == pytest.approx((values.mean(), values.mean() - half,
                                                    values.mean() + half), rel=1e-4)


def exact_t_975(df):
    """Student's t 97.5 % quantile by integrating its density numerically (the reference)."""
    x = np.linspace(0.0, 40.0, 400001)
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    density = np.exp(log_c - (df + 1) / 2 * np.log1p(x * x / df))
    cdf = 0.5 + np.concatenate([[0.0], np.cumsum((density[1:] + density[:-1]) / 2 * np.diff(x))])
    return float(np.interp(0.975, cdf, x))


@pytest.mark.parametrize("df", [1, 2, 5, 9, 30, 35, 50, 80, 249, 10**5])
def test_the_t_quantile_is_within_0_001_of_the_exact_one(df):
    assert abs(ailrs.t_975(df) - exact_t_975(df)) < 1e-3


@pytest.mark.parametrize("n, draw", [(6, lambda rng, size: rng.normal(2.0, 3.0, size)),
                                     (250, lambda rng, size: rng.exponential(2.0, size))])
def test_the_interval_covers_the_true_mean_95_percent_of_the_time(n, draw):
    # 4000 samples: a true coverage of 0.95 lands within 0.012 (3.5 standard errors). With the
    # normal's 1.96 for 6 values it would be about 0.90.
    rng = np.random.default_rng(1)
    covered = [low <= 2.0 <= high for _, low, high in
               (ailrs.interval(draw(rng, n)) for _ in range(4000))]
    assert abs(np.mean(covered) - 0.95) < 0.012


def test_the_interval_of_one_value_or_equal_values():
    assert ailrs.interval([0.5])[0] == 0.5 and np.isnan(ailrs.interval([0.5])[1:]).all()
    assert ailrs.interval([1.0, 1.0, 1.0]) == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="no values"):
        ailrs.interval([])
    with pytest.raises(ValueError, match="paired_interval"):
        ailrs.paired_interval([1.0, 2.0], [1.0])


# ---------- the comparison with the expert


def per_episode(**changed):
    """`evaluate`'s per-episode metrics of 8 hand-made episodes."""
    m = {k: np.zeros(8) for k in ("speed", "lane_change_reward", "overtakes", "collision",
                                  "return", "action_switches")}
    m.update(lane_changes=np.array([0.0, 10, 0, 10, 0, 10, 0, 10]), agreement=np.ones(8))
    return dict(m, **changed)


def test_each_claim_is_judged_by_the_paired_difference():
    expert = per_episode(lane_change_reward=np.array([-1.0, -9, -1, -9, -1, -9, -1, -9]))
    wobble = np.array([0.1, -0.1, 0.2, -0.2, 0.1, -0.1, 0.2, -0.2])
    per_policy = {
        "expert": expert,
        # one lane change more in every episode, a reward 0.5 lower: both claims supported,
        # though unpaired (the traffic spreads lane changes 0-10) neither interval would be
        "ailrs": per_episode(lane_changes=expert["lane_changes"] + 1.0 + wobble,
                             lane_change_reward=expert["lane_change_reward"] - 0.5 + wobble),
        # fewer lane changes, a larger reward: both contradicted
        "bc": per_episode(lane_changes=expert["lane_changes"] - 2.0 + wobble,
                          lane_change_reward=expert["lane_change_reward"] + 0.5 + wobble),
        # a difference spread around 0: undecided
        "other": per_episode(lane_changes=expert["lane_changes"] + 5 * wobble,
                             lane_change_reward=expert["lane_change_reward"] - 5 * wobble)}
    claims = ailrs.judge_claims(per_policy)
    assert [c["metric"] for c in claims] == ["lane_changes", "lane_change_reward"]
    verdicts = [{name: c[name]["verdict"] for name in ("ailrs", "bc", "other")} for c in claims]
    assert verdicts == [{"ailrs": "supported", "bc": "contradicted", "other": "undecided"}] * 2
    d = per_policy["ailrs"]["lane_changes"] - expert["lane_changes"]
    half = 2.365 * np.std(d, ddof=1) / np.sqrt(8)                     # t(0.975, 7)
    assert claims[0]["ailrs"]["mean"] == pytest.approx(1.0)
    assert claims[0]["ailrs"]["ci95"] == pytest.approx([d.mean() - half, d.mean() + half])
    # unpaired, the two means' intervals overlap: the pairing decides claim 1
    assert ailrs.interval(per_policy["ailrs"]["lane_changes"])[1] < \
        ailrs.interval(expert["lane_changes"])[2]


@pytest.mark.parametrize("low, high, sign, expected", [
    (0.1, 0.5, +1, "supported"), (-0.5, -0.1, +1, "contradicted"), (-0.1, 0.5, +1, "undecided"),
    (-0.5, -0.1, -1, "supported"), (0.1, 0.5, -1, "contradicted"), (-0.5, 0.1, -1, "undecided"),
    (0.0, 0.5, +1, "undecided"), (float("nan"), float("nan"), +1, "undecided")])
def test_a_verdict_is_the_side_of_0_the_whole_interval_is_on(low, high, sign, expected):
    assert ailrs.verdict(low, high, sign) == expected


def test_the_normalised_lane_changes_interval_is_the_paired_differences_over_the_experts_mean():
    # expert [4, 6] (mean 5), policy [10, 0]: ratio of means 1; differences [6, -6]: s / sqrt(2)
    # = 6, t(0.975, 1) = 12.706, over the expert's mean 5: 1 ± 15.2472
    figure = ailrs.normalized_lane_changes(np.array([10.0, 0.0]), np.array([4.0, 6.0]))
    assert figure["mean"] == pytest.approx(1.0)
    assert figure["ci95"] == pytest.approx([1.0 - 15.2472, 1.0 + 15.2472])
    assert ailrs.normalized_lane_changes(np.array([4.0, 6.0]), np.array([4.0, 6.0]))["ci95"] == \
        [1.0, 1.0]
    assert ailrs.normalized_lane_changes(np.array([1.0, 0.0]), np.zeros(2)) == \
        {"mean": None, "std": None, "ci95": None}


# ---------- what is printed


CELL = r"-?\d+\.\d+ \[-?\d+\.\d+, -?\d+\.\d+\]"
SIGNED = r"[-+]\d+\.\d+ \[[-+]\d+\.\d+, [-+]\d+\.\d+\]"


def test_the_table_prints_each_mean_with_its_interval_then_the_claims():
    per_policy = {"expert": per_episode(), "ailrs": per_episode(lane_changes=np.arange(8.0)),
                  "bc": per_episode(lane_changes=np.zeros(8))}
    results = {"eval_episodes": 8, "policies": ailrs.summarize_results(per_policy),
               "claims": ailrs.judge_claims(per_policy)}
    lines = ailrs.format_results(results).splitlines()
    assert lines[0].split()[:2] == ["speed", "km/h"] and "agreement" in lines[0]
    for line, name in zip(lines[1:4], ("expert", "ailrs", "bc")):
        assert line.split()[0] == name
        assert len(re.findall(CELL, line)) == len(ailrs.RESULT_METRICS), line
    assert "same 8 episodes" in lines[5]
    assert re.fullmatch(r"claim 1, more lane changes than the expert: ailrs undecided "
                        rf"\({SIGNED}\), bc contradicted \(-5\.00 \[-\S+, -\S+\]\)", lines[6])
    assert lines[7].startswith("claim 2, a smaller (more negative) lane-change reward")
    assert lines[9].startswith("Normalized number of lane changes")
    assert re.fullmatch(rf"  ailrs +#+ +{CELL}", lines[11])         # Fig. 2's bar, with interval


def test_a_figure_without_an_interval_prints_n_a():
    assert ailrs.format_interval({"mean": 0.5, "ci95": None}) == "0.50 [n/a]"
    assert ailrs.format_interval({"mean": None, "ci95": None}) == "n/a"
    assert ailrs.format_interval({"mean": 0.5, "ci95": [0.25, 0.75]}, signed=True) == \
        "+0.50 [+0.25, +0.75]"


def curve_record(**changed):
    return dict({"iteration": 199, "d_expert": 0.5, "d_policy": 0.4, "reward_mean": 50.0,
                 "info_mean": {}, "eval_agreement": 0.77, "eval_agreement_low": 0.73,
                 "eval_agreement_high": 0.81, "eval_speed": 97.0, "eval_lane_changes": 4.7,
                 "eval_collisions": 0.0, "curve_episodes": 50}, **changed)


def test_the_progress_line_names_the_episodes_of_its_agreement():
    line = ailrs._progress_line(curve_record(), 200, 60.0, 0)
    assert "θ_t on 50 episodes: agreement 0.77 [0.73, 0.81]  speed 97.0" in line
    line = ailrs._progress_line(curve_record(eval_agreement_low=None, eval_agreement_high=None,
                                             curve_episodes=1), 200, 60.0, 0)
    assert "θ_t on 1 episodes: agreement 0.77 [n/a]" in line


def test_a_learning_curve_point_has_its_interval_in_progress_csv(tmp_path):
    from expert import Expert
    config = ailrs.Config(n_rays=8, vehicles=4, episode_seconds=2.0, curve_episodes=3)
    env = ailrs.make_highway(config)
    expert = Expert.for_env(env)
    point = ailrs.learning_curve_point(env, expert, expert, config)
    assert (point["eval_agreement"], point["eval_agreement_low"], point["eval_agreement_high"],
            point["curve_episodes"]) == (1.0, 1.0, 1.0, 3)
    one = ailrs.learning_curve_point(env, expert, expert,
                                     ailrs.dataclasses.replace(config, curve_episodes=1))
    assert one["eval_agreement_low"] is None and one["eval_agreement_high"] is None
    header, row = ailrs._progress_text([curve_record(**one)]).splitlines()
    cells = dict(zip(header.split(","), row.split(",")))
    assert (cells["eval_agreement"], cells["eval_agreement_low"], cells["curve_episodes"]) == \
        ("1", "", "1")
    assert json.dumps(one, allow_nan=False)       # the checkpoint's history takes it


# ---------- the six-seed table


def write_run(folder, seed, agreement, difference, bc_difference=-3.0):
    """A run folder with a results.json of hand-made figures."""
    figure = {"mean": 1.0, "std": 0.1, "ci95": [0.9, 1.1]}
    ailrs_figures = {k: dict(figure) for k in ailrs.RESULT_METRICS}
    ailrs_figures["agreement"] = {"mean": agreement, "std": 0.1,
                                  "ci95": [agreement - 0.02, agreement + 0.02]}
    claims = [{"claim": text, "metric": metric,
               "ailrs": {"mean": difference, "verdict": "undecided",
                         "ci95": [difference - 0.4, difference + 0.4]},
               "bc": {"mean": bc_difference, "verdict": "contradicted",
                      "ci95": [bc_difference - 0.4, bc_difference + 0.4]}}
              for text, metric, _ in ailrs.CLAIMS]
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps(
        {"seed": seed, "eval_episodes": 250, "claims": claims,
         "policies": {"ailrs": ailrs_figures}}))
    return str(folder)


def test_the_seeds_table_has_a_row_a_seed_and_the_mean_over_seeds(tmp_path):
    agreements, differences = [0.77, 0.74, 0.78, 0.83, 0.80, 0.77], [0.4, 0.3, 0.5, 0.2, 0.6, 0.3]
    folders = [write_run(tmp_path / f"s{seed}", seed, a, d)
               for seed, a, d in zip((0, 1, 2, 3, 10, 11), agreements, differences)]
    lines = bench.seeds_table(folders).splitlines()
    rows = [line.split(" | ") for line in lines if line.startswith("| ")]
    assert [r[0] for r in rows[2:9]] == ["| 0", "| 1", "| 2", "| 3", "| 10", "| 11",
                                         "| mean of 6 seeds"]
    assert rows[2][-1] == "0.77 [0.75, 0.79] |"
    # over the six means, by hand: mean 0.78167, s 0.03061, t(0.975, 5) = 2.571: ± 0.03213
    assert rows[8][-1] == "0.78 [0.75, 0.81] |"
    claims = rows[9:]
    assert claims[0] == ["| seed", "claim 1, ailrs", "claim 1, bc", "claim 2, ailrs",
                         "claim 2, bc |"]
    assert claims[2][1] == "undecided +0.40 [+0.00, +0.80]"
    # the seeds' mean differences: 0.3833, s 0.1472, t(0.975, 5) = 2.571: ± 0.1545, above 0
    assert claims[-1][1] == "supported +0.38 [+0.23, +0.54]"
    assert claims[-1][2] == "the same at every seed"
    assert claims[-1][3] == "contradicted +0.38 [+0.23, +0.54]"    # claim 2 wants it below 0


def test_the_seeds_table_refuses_a_folder_without_intervals_in_one_line(tmp_path, capsys):
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "results.json").write_text(json.dumps(
        {"policies": {"ailrs": {"agreement": {"mean": 0.77, "std": 0.13}}}}))
    for folder, message in ((tmp_path / "old", "has no intervals (written before they were); "
                                                "evaluate the run again: python ailrs.py --eval"),
                            (tmp_path / "absent", "not a readable results.json")):
        with pytest.raises(SystemExit) as stop:
            bench.main(["--seeds-table", str(folder)])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err and err.count("\n") == 1, err


def test_the_curve_table_is_the_seeds_mean_at_each_point_beside_the_final_table(tmp_path):
    folders = []
    for seed, points, final in ((0, (0.6, 0.7), 0.77), (1, (0.5, 0.8), 0.74), (2, (0.7, 0.9), 0.8)):
        folder = write_run(tmp_path / f"s{seed}", seed, final, 0.3)
        rows = ["iteration,eval_agreement,curve_episodes"] + [
            f"{i},{points[i // 20] if i % 20 == 19 else ''},{50 if i % 20 == 19 else ''}"
            for i in range(40)]
        Path(folder, "progress.csv").write_text("\n".join(rows) + "\n")
        folders.append(folder)
    lines = bench.curve_table(folders).splitlines()
    assert lines[0] == "| iteration | 20 | 40 | final table |"
    # by hand: 0.6, 0.5, 0.7: mean 0.6, s 0.1, t(0.975, 2) = 4.303: ± 0.2484; the finals 0.77,
    # 0.74, 0.80: s 0.03, ± 0.0745
    assert lines[2].split(" | ")[1:] == ["0.60 [0.35, 0.85]", "0.80 [0.55, 1.05]",
                                         "0.77 [0.70, 0.84] |"]
    assert lines[3] == "| lowest – highest | 0.50–0.70 | 0.70–0.90 | 0.74–0.80 |"
    assert "on 50 held-out episodes a point" in lines[-1]
