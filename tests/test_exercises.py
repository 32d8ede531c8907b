"""The exercises' checks can fail: each passes on the reference, fails on a copy with its
solution cut out and on a typical wrong answer, and passes on a plain correct answer written
without any argument check (and with every other exercise cut out)."""

import subprocess
import sys
from pathlib import Path

import pytest

import exercises

ROOT = Path(__file__).resolve().parent.parent
IMPLEMENT = [e.id for e in exercises.EXERCISES if e.kind == "implement"]

# A plain correct answer for each region of each implement-exercise (region k of that id, in
# file order), written without argument checks and unlike the reference.
CORRECT = {
    "running-stat": [
        """\
n_a, n_b = self.count, count
n = n_a + n_b
mean_new = (n_a * self.mean + n_b * mean) / n
m2_new = self.m2 + m2 + (mean - self.mean) ** 2 * n_a * n_b / n
self.mean, self.m2, self.count = mean_new, m2_new, n
""",
        """\
m = states.shape[0]
mean = states.sum(axis=0) / m
self._combine(m, mean, ((states - mean) ** 2).sum(axis=0))
"""],
    "ars-update": [
        """\
scores = [max(a, b) for a, b in zip(r_plus, r_minus)]
order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
return np.array(order[:top_k], dtype=np.int64)
""",
        """\
keep = top_directions(r_plus, r_minus, top_k)
sigma_r = np.concatenate([r_plus[keep], r_minus[keep]]).std()
if sigma_r == 0:
    return theta.copy()
update = np.zeros_like(theta)
for i in keep:
    update += (r_plus[i] - r_minus[i]) * deltas[i]
return theta + step_size * update / (len(deltas) * sigma_r)
"""],
    "ls-discriminator": [
        """\
d_exp = 1.0 / (1.0 + np.exp(-z_exp))
d_pol = 1.0 / (1.0 + np.exp(-z_pol))
loss = 0.5 * ((d_exp - 1.0) ** 2).mean() + 0.5 * (d_pol ** 2).mean()
g_exp = (d_exp - 1.0) * d_exp * (1.0 - d_exp) / len(z_exp)
g_pol = d_pol * d_pol * (1.0 - d_pol) / len(z_pol)
return loss, g_exp, g_pol
""",
        """\
grad_w = self.l2 * self.weights.copy()
grad_c = np.zeros(p)
for states, actions, g in ((s_exp, a_exp, g_exp), (s_pol, a_pol, g_pol)):
    for j in range(len(actions)):
        grad_w[actions[j]] += g[j] * states[j]
        grad_c[actions[j]] += g[j]
return float(loss), grad_w, grad_c
"""],
    "lidar-scan": [
        """\
readings = []
for end in self.ray_ends(start, heading):
    hit = space.segment_query_first(start, (float(end[0]), float(end[1])), self.radius,
                                    ray_filter)
    readings.append(self.max_range if hit is None else hit.alpha * self.max_range)
return np.array(readings)
"""],
    "dagger": [
        """\
policy = LinearPolicy(*fit_bc(states, actions, n_actions, steps=bc_steps))
for i in range(episodes):
    visited = rollout(env, policy, seed=seed_base + r * episodes + i).observations
    states = np.concatenate([states, visited])
    actions = np.concatenate([actions, oracle(visited)])
"""],
}

# A typical wrong answer: the correct one with one mistake (region k: None keeps the correct).
WRONG = {
    "running-stat": ("the delta^2 term of M2 forgotten", [
        CORRECT["running-stat"][0].replace(
            "m2_new = self.m2 + m2 + (mean - self.mean) ** 2 * n_a * n_b / n",
            "m2_new = self.m2 + m2"), None]),
    "ars-update": ("divided by K instead of N", [None, CORRECT["ars-update"][1].replace(
        "(len(deltas) * sigma_r)", "(top_k * sigma_r)")]),
    "ls-discriminator": ("D(1 - D) dropped from the gradient", [
        CORRECT["ls-discriminator"][0]
        .replace("g_exp = (d_exp - 1.0) * d_exp * (1.0 - d_exp) / len(z_exp)",
                 "g_exp = (d_exp - 1.0) / len(z_exp)")
        .replace("g_pol = d_pol * d_pol * (1.0 - d_pol) / len(z_pol)",
                 "g_pol = d_pol / len(z_pol)"), None]),
    "lidar-scan": ("a hit read as alpha, not alpha * max_range", [
        CORRECT["lidar-scan"][0].replace("else hit.alpha * self.max_range", "else hit.alpha")]),
    "dagger": ("the learner's own actions as the labels", [
        CORRECT["dagger"][0].replace("oracle(visited)",
                                     "policy.act_batch(visited)")]),
}


def check(exercise_id, folder):
    return subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "check",
                           exercise_id, "--repo", str(folder)], capture_output=True, text=True)


def copy_with(tmp_path, name, blanked=(), answers=None):
    """A student's copy with `blanked` cut out and `answers` ({id: [region texts]}) written in."""
    answers = answers or {}

    def replacement(exercise_id, k):
        if exercise_id in answers and answers[exercise_id][k] is not None:
            return answers[exercise_id][k]
        if exercise_id in answers:
            return CORRECT[exercise_id][k]
        return f'raise NotImplementedError("exercise {exercise_id}: see EXERCISES.md")\n'

    return exercises.write_student_copy(tmp_path / name, set(blanked) | set(answers),
                                        replacement)


def test_at_least_ten_exercises_and_the_required_ones():
    ids = [e.id for e in exercises.EXERCISES]
    assert len(ids) >= 10 and len(set(ids)) == len(ids)
    assert {"ars-update", "ls-discriminator", "running-stat", "lidar-scan", "dagger"} <= set(IMPLEMENT)
    assert len(ids) - len(IMPLEMENT) >= 5
    listed = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "list"],
                            capture_output=True, text=True)
    assert listed.returncode == 0 and len(listed.stdout.splitlines()) == len(ids)
    handout = (ROOT / "EXERCISES.md").read_text(encoding="utf-8")
    for exercise in exercises.EXERCISES:
        assert f"`{exercise.id}`" in handout, exercise.id
        assert f"python tests/exercises.py check {exercise.id}" in handout, exercise.id


def test_every_implement_exercise_has_its_regions_and_nothing_else_does():
    found = {}
    for path in ROOT.glob("*.py"):
        for exercise_id, _, _ in exercises.regions(path.read_text(encoding="utf-8")):
            found[exercise_id] = found.get(exercise_id, 0) + 1
    assert set(found) == set(IMPLEMENT)
    assert {i: len(CORRECT[i]) for i in IMPLEMENT} == {i: found[i] for i in IMPLEMENT}


@pytest.mark.parametrize("text, message", [
    ("### BEGIN SOLUTION a\nx\n", "never closed"),
    ("### END SOLUTION a\n", "without its BEGIN"),
    ("### BEGIN SOLUTION a\n### BEGIN SOLUTION b\n", "inside"),
    ("### BEGIN SOLUTION a\n### END SOLUTION b\n", "without its BEGIN"),
])
def test_malformed_regions_are_refused(text, message):
    with pytest.raises(ValueError, match=message):
        exercises.regions(text)


def test_student_copy_keeps_signatures_and_docstrings_and_imports(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "student",
                        str(tmp_path / "all")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "all" / "ailrs.py").read_text()
    assert 'raise NotImplementedError("exercise ars-update: see EXERCISES.md")' in text
    assert "def ars_update(theta, deltas, r_plus, r_minus, *, step_size, top_k):" in text
    assert "sigma_R is the standard deviation (np.std) of the 2K kept returns" in text
    assert "### BEGIN SOLUTION" not in text and "np.tensordot" not in text
    imported = subprocess.run([sys.executable, "-c", "import ailrs, highway, expert, lidar"],
                              cwd=tmp_path / "all", capture_output=True, text=True)
    assert imported.returncode == 0, imported.stderr
    again = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "student",
                            str(tmp_path / "all")], capture_output=True, text=True)
    assert again.returncode == 2 and "not empty" in again.stderr
    unknown = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "check",
                              "nope"], capture_output=True, text=True)
    assert unknown.returncode == 2 and "no exercise 'nope'" in unknown.stderr


@pytest.mark.parametrize("exercise_id", IMPLEMENT)
def test_each_check_passes_on_the_reference_and_fails_when_blanked(exercise_id, tmp_path):
    assert check(exercise_id, ROOT).returncode == 0
    r = check(exercise_id, copy_with(tmp_path, "blanked", blanked=[exercise_id]))
    assert r.returncode == 1 and f"exercise {exercise_id}: the checks fail" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("exercise_id", IMPLEMENT)
def test_a_typical_wrong_answer_fails(exercise_id, tmp_path):
    _, answer = WRONG[exercise_id]
    r = check(exercise_id, copy_with(tmp_path, "wrong", answers={exercise_id: answer}))
    assert r.returncode == 1, r.stdout


@pytest.mark.parametrize("exercise_id", IMPLEMENT)
def test_a_plain_correct_answer_passes_with_every_other_exercise_cut_out(exercise_id, tmp_path):
    others = [i for i in IMPLEMENT if i != exercise_id]
    folder = copy_with(tmp_path, "correct", blanked=others,
                       answers={exercise_id: CORRECT[exercise_id]})
    r = check(exercise_id, folder)
    assert r.returncode == 0, r.stdout + r.stderr
