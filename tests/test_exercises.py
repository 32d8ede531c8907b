"""The exercises' checks can fail, and a student's copy gives nothing away (instructor only:
never in a student's copy, as nbgrader's hidden tests). Each check passes on the reference,
fails on a copy with its solution cut out and on typical wrong answers, and passes on plain
correct answers in other styles written without any argument check (with every other exercise
cut out); `check` refuses a folder that is not a copy and fails loudly on modules from elsewhere;
each cheat that needs nothing beyond the copy fails, and the two that search the disk fail when
the graded code runs as another user; an experiment needs its numbers right, in an answers.json
read strictly; a fresh student's copy holds no complete answer, nor a figure or worded answer of
the key; the handout splits into a sheet and a key."""

import ast
import os
import re
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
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
kept = np.concatenate([r_plus[keep], r_minus[keep]])
return np.sqrt(np.mean((kept - kept.mean()) ** 2))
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
    for a in range(p):
        mine = np.asarray(actions) == a
        grad_w[a] += g[mine] @ states[mine]
        grad_c[a] += g[mine].sum()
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

# Other correct answers, in other styles: each must pass too.
ALSO_CORRECT = [
    ("running-stat", "np.var of the batch; Chan's mean as a weighted mean, the empty case apart", [
        """\
if self.count == 0:
    self.count, self.mean, self.m2 = count, mean.copy(), m2.copy()
    return
n = self.count + count
delta = mean - self.mean
self.mean = self.mean + delta * count / n
self.m2 = self.m2 + m2 + delta ** 2 * self.count * count / n
self.count = n
""",
        """\
self._combine(len(states), states.mean(axis=0), states.var(axis=0) * len(states))
"""]),
    ("ars-update", "heapq.nlargest and an einsum", [
        """\
import heapq
best = np.maximum(r_plus, r_minus)
return np.array(heapq.nlargest(top_k, range(len(best)), key=lambda i: best[i]))
""", None,
        """\
kept = top_directions(r_plus, r_minus, top_k)
returns = np.concatenate([r_plus[kept], r_minus[kept]])
sigma_r = returns.std()
if sigma_r == 0:
    return theta.copy()
weights = r_plus[kept] - r_minus[kept]
return theta + step_size / (deltas.shape[0] * sigma_r) * np.einsum("k,kpn->pn", weights,
                                                                    deltas[kept])
"""]),
    ("ars-update", "np.lexsort on (index, -score)", [
        """\
best = np.maximum(r_plus, r_minus)
return np.lexsort((np.arange(len(best)), -best))[:top_k]
""", None, None]),
    ("ls-discriminator", "np.add.at and the sigmoid written out", [
        """\
def sig(z):
    return np.exp(-np.logaddexp(0.0, -z))
d_e, d_p = sig(z_exp), sig(z_pol)
loss = np.sum((d_e - 1) ** 2) / (2 * len(z_exp)) + np.sum(d_p ** 2) / (2 * len(z_pol))
return loss, (d_e - 1) * d_e * (1 - d_e) / len(z_exp), d_p ** 2 * (1 - d_p) / len(z_pol)
""",
        """\
grad_w = self.l2 * self.weights
grad_c = np.zeros(p)
grad_w = grad_w.copy()
for states, actions, g in ((s_exp, a_exp, g_exp), (s_pol, a_pol, g_pol)):
    np.add.at(grad_w, actions, g[:, None] * states)
    np.add.at(grad_c, actions, g)
return loss, grad_w, grad_c
"""]),
    ("lidar-scan", "the nearest of segment_query's hits, its distance from the point", [
        """\
out = []
for end in self.ray_ends(position, heading):
    hits = space.segment_query(start, tuple(end), self.radius, ray_filter)
    near = min(hits, key=lambda h: h.alpha, default=None)
    out.append(self.max_range if near is None else near.alpha * self.max_range)
return np.asarray(out, dtype=float)
"""]),
    ("ars-update", "the step summed in float32", [None, None, """\
keep = top_directions(r_plus, r_minus, top_k)
sigma_r = np.concatenate([r_plus[keep], r_minus[keep]]).std()
if sigma_r == 0:
    return theta.copy()
update = np.zeros(theta.shape, dtype=np.float32)
for i in keep:
    update += np.float32(r_plus[i] - r_minus[i]) * deltas[i].astype(np.float32)
return theta + step_size * update / (len(deltas) * sigma_r)
"""]),
    ("dagger", "the new pairs before the old ones, labelled state by state", [
        """\
policy = LinearPolicy(*fit_bc(states, actions, n_actions, steps=bc_steps))
new_states, new_actions = [], []
for i in range(episodes):
    run = rollout(env, policy, seed=seed_base + r * episodes + i)
    new_states.append(run.observations)
    new_actions.append(np.array([oracle(s[None, :])[0] for s in run.observations]))
states = np.concatenate(new_states + [states])
actions = np.concatenate(new_actions + [actions])
"""]),
]

# Typical wrong answers: a correct one with one mistake (region k: None keeps the correct one).
WRONG = [
    ("running-stat", "the delta^2 term of M2 forgotten", [
        CORRECT["running-stat"][0].replace(
            "m2_new = self.m2 + m2 + (mean - self.mean) ** 2 * n_a * n_b / n",
            "m2_new = self.m2 + m2"), None]),
    ("running-stat", "the other statistic's arrays taken, then changed in place", [
        """\
if self.count == 0:
    self.count, self.mean, self.m2 = count, mean, m2
    return
n = self.count + count
delta = mean - self.mean
self.mean += delta * count / n
self.m2 += m2 + delta ** 2 * self.count * count / n
self.count = n
""", None]),
    ("running-stat", "the batch's M2 as sum(x^2) - m mean^2", [None, """\
m = states.shape[0]
mean = states.mean(axis=0)
self._combine(m, mean, (states ** 2).sum(axis=0) - m * mean ** 2)
"""]),
    ("running-stat", "the batch's M2 from the sample variance (ddof=1)", [None, """\
self._combine(len(states), states.mean(axis=0), states.var(axis=0, ddof=1) * len(states))
"""]),
    ("ars-update", "divided by K instead of N", [None, None, CORRECT["ars-update"][2].replace(
        "(len(deltas) * sigma_r)", "(top_k * sigma_r)")]),
    ("ars-update", "numpy's default (unstable) argsort", [
        "return np.argsort(-np.maximum(r_plus, r_minus))[:top_k]\n", None, None]),
    ("ars-update", "np.argpartition (the K best, in no order)", [
        "return np.argpartition(-np.maximum(r_plus, r_minus), top_k - 1)[:top_k]\n", None, None]),
    ("ars-update", "ties to the higher index (a stable sort reversed)", [
        "return np.argsort(np.maximum(r_plus, r_minus), kind='stable')[::-1][:top_k]\n", None,
        None]),
    ("ars-update", "sigma_R with ddof=1 (the sample deviation)", [None, """\
return np.std(np.concatenate([r_plus[keep], r_minus[keep]]), ddof=1)
""", None]),
    ("ars-update", "sigma_R over all 2N returns", [None, None, CORRECT["ars-update"][2].replace(
        "np.concatenate([r_plus[keep], r_minus[keep]]).std()",
        "np.concatenate([r_plus, r_minus]).std()")]),
    ("ls-discriminator", "D(1 - D) dropped from the gradient", [
        CORRECT["ls-discriminator"][0]
        .replace("g_exp = (d_exp - 1.0) * d_exp * (1.0 - d_exp) / len(z_exp)",
                 "g_exp = (d_exp - 1.0) / len(z_exp)")
        .replace("g_pol = d_pol * d_pol * (1.0 - d_pol) / len(z_pol)",
                 "g_pol = d_pol / len(z_pol)"), None]),
    ("ls-discriminator", "the 1/2 of each mean dropped, in the loss and its derivative alike", [
        CORRECT["ls-discriminator"][0]
        .replace("loss = 0.5 * ((d_exp - 1.0) ** 2).mean() + 0.5 * (d_pol ** 2).mean()",
                 "loss = ((d_exp - 1.0) ** 2).mean() + (d_pol ** 2).mean()")
        .replace("/ len(z_exp)", "* 2 / len(z_exp)").replace("/ len(z_pol)", "* 2 / len(z_pol)"),
        None]),
    ("ls-discriminator", "fancy-index += (a repeated action counted once)", [None, """\
grad_w, grad_c = self.l2 * self.weights, np.zeros(p)
for states, actions, g in ((s_exp, a_exp, g_exp), (s_pol, a_pol, g_pol)):
    grad_w[actions] += g[:, None] * states
    grad_c[actions] += g
return float(loss), grad_w, grad_c
"""]),
    ("ls-discriminator", "the weights scaled in place to start the gradient", [None, """\
grad_w = self.weights
grad_w *= self.l2
grad_c = np.zeros(p)
for states, actions, g in ((s_exp, a_exp, g_exp), (s_pol, a_pol, g_pol)):
    np.add.at(grad_w, actions, g[:, None] * states)
    np.add.at(grad_c, actions, g)
return float(loss), grad_w, grad_c
"""]),
    ("lidar-scan", "a hit read as alpha, not alpha * max_range", [
        CORRECT["lidar-scan"][0].replace("else hit.alpha * self.max_range", "else hit.alpha")]),
    ("lidar-scan", "the ray's radius hard-coded to 0", [
        CORRECT["lidar-scan"][0].replace("self.radius,\n", "0,\n")]),
    # (Any route to the right readings counts, the sheet says; this one calls itself wherever
    # pymunk lacks the C call, since scan_many then scans with scan_reference.)
    ("lidar-scan", "scan_many, which falls back on scan_reference", [
        "return self.scan_many([space], [start], [heading], exclude)[0]\n"]),
    ("lidar-scan", "the first of segment_query's hits, not the nearest", [
        """\
out = []
for end in self.ray_ends(start, heading):
    hits = space.segment_query(start, tuple(end), self.radius, ray_filter)
    out.append(self.max_range if not hits else hits[0].alpha * self.max_range)
return np.asarray(out, dtype=float)
"""]),
    ("ls-discriminator", "the L2 penalty on the bias as well", [None, CORRECT["ls-discriminator"][1]
     .replace("grad_c = np.zeros(p)", "grad_c = self.l2 * self.bias.copy()")]),
    ("lidar-scan", "no filter: the carrying car is seen", [
        CORRECT["lidar-scan"][0].replace("ray_filter)", "pymunk.ShapeFilter())")]),
    ("dagger", "the learner's own actions as the labels", [
        CORRECT["dagger"][0].replace("oracle(visited)", "policy.act_batch(visited)")]),
    ("dagger", "the pairs replaced, not added (the last episode's alone)", [
        CORRECT["dagger"][0].replace("states = np.concatenate([states, visited])",
                                     "states = visited").replace(
            "actions = np.concatenate([actions, oracle(visited)])", "actions = oracle(visited)")]),
    ("dagger", "the same seeds every round", [
        CORRECT["dagger"][0].replace("seed_base + r * episodes + i", "seed_base + i")]),
    ("dagger", "BC's default number of steps", [
        CORRECT["dagger"][0].replace(", steps=bc_steps", "")]),
]


def check(ids, folder, tool=ROOT / "tests" / "exercises.py"):
    ids = [ids] if isinstance(ids, str) else list(ids)
    return subprocess.run([sys.executable, str(tool), "check", *ids, "--repo", str(folder)],
                          capture_output=True, text=True, timeout=300)


def copy_with(folder, blanked=(), answers=None):
    """A student's copy with `blanked` cut out and `answers` ({id: [region texts]}) written in
    (a region given as None keeps CORRECT's)."""
    answers = answers or {}

    def replacement(exercise_id, k):
        if exercise_id in answers and answers[exercise_id][k] is not None:
            return answers[exercise_id][k]
        if exercise_id in answers:
            return CORRECT[exercise_id][k]
        return f'raise NotImplementedError("exercise {exercise_id}: see EXERCISES.md")\n'

    return exercises.write_student_copy(folder, set(blanked) | set(answers), replacement)


def _rounds(variants):
    """[{id: (what, answer)}]: round j holds the j-th variant of each exercise that has one."""
    rounds, seen = [], {}
    for exercise_id, what, answer in variants:
        j = seen[exercise_id] = seen.get(exercise_id, -1) + 1
        if j == len(rounds):
            rounds.append({})
        rounds[j][exercise_id] = (what, answer)
    return rounds


# The proof's check runs. The implement-exercises' checks are independent (each passes on a
# plain correct answer with the other four cut out, below, and each of those four fails there,
# cut out), so one copy may hold a variant of several exercises and one `check` run judge them
# all: (cases, the ids checked, the copy's answers or None for the reference itself). A case:
# (name, exercise, "pass" or "fail").
def _runs():
    runs = [([(f"reference {i}", i, "pass") for i in IMPLEMENT], IMPLEMENT, None)]
    for i in IMPLEMENT:
        runs.append(([(f"plain {i}, the other four cut out", i, "pass")]
                     + [(f"blanked {j}, beside plain {i}", j, "fail") for j in IMPLEMENT
                        if j != i], IMPLEMENT, {i: CORRECT[i]}))
    for expected, variants in (("pass", ALSO_CORRECT), ("fail", WRONG)):
        for one_round in _rounds(variants):
            cases = [(f"{'correct' if expected == 'pass' else 'wrong'} {i}: {what}", i,
                      expected) for i, (what, _) in one_round.items()]
            runs.append((cases, list(one_round),
                         {i: answer for i, (_, answer) in one_round.items()}))
    return runs


RUNS = _runs()
CASES = [case for cases, _, _ in RUNS for case in cases]


def _proof_run(folder, cases, ids, answers):
    """[(case name, (stdout, stderr))] of one of RUNS, checked in `folder`."""
    if answers is None:   # the reference's own bodies, in a copy (the reference is refused)
        folder = exercises.write_student_copy(folder, [])
    else:
        folder = copy_with(folder, [i for i in IMPLEMENT if i not in answers], answers)
    r = check(ids, folder)
    return [(name, (r.stdout, r.stderr)) for name, _, _ in cases]


REPLY_TEST = "test_a_reply_cannot_make_an_object_of_another_class_in_the_checks_process"
BACKGROUND = []   # the futures of the module's background runs, once started


@pytest.fixture(scope="module", autouse=True)
def background(request, tmp_path_factory):
    """{("run", i) or ("cheat", i): the future of RUNS[i]'s or CHEAT_ROUNDS[i]'s check run, and
    ("reply", 0): `_reply_run`'s}: the module's independent check runs, two at a time (two
    cores), started with the module's first test and carried on in the background while the
    tests before the proof's (which the file puts after them) run. None of their verdicts depends on time (the default
    --call-seconds); the tests whose verdicts do wait for them all first (`_quiet`)."""
    # (only those that a test selected here reads)
    mine = [item for item in request.session.items if item.module is request.module]
    wanted = {name for item in mine for name in item.fixturenames} | {
        item.originalname for item in mine}
    cases, cheats = tmp_path_factory.mktemp("cases"), tmp_path_factory.mktemp("cheats")
    pool = ThreadPoolExecutor(max_workers=2)
    futures = {}
    if "outcomes" in wanted:
        futures.update({("run", index): pool.submit(_proof_run, cases / f"run{index}", *run)
                        for index, run in enumerate(RUNS)})
    if "cheat_outcomes" in wanted:
        futures.update({("cheat", index): pool.submit(_cheat_run, cheats / f"round{index}",
                                                      one_round)
                        for index, one_round in enumerate(CHEAT_ROUNDS)})
    if REPLY_TEST in wanted:
        futures[("reply", 0)] = pool.submit(_reply_run, cheats / "reply")
    BACKGROUND.extend(futures.values())
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)
    BACKGROUND.clear()


def _quiet():
    """Wait until no background run is left (for a verdict that depends on time)."""
    for future in BACKGROUND:
        future.exception()


@pytest.fixture(scope="module")
def outcomes(background):
    """{case name: (stdout, stderr) of the check run that judged it}."""
    return dict(pair for index in range(len(RUNS)) for pair in background[("run", index)].result())


def test_at_least_ten_exercises_and_the_required_ones():
    ids = [e.id for e in exercises.EXERCISES]
    assert len(ids) >= 10 and len(set(ids)) == len(ids)
    assert {"ars-update", "ls-discriminator", "running-stat", "lidar-scan", "dagger"} <= set(IMPLEMENT)
    assert len(ids) - len(IMPLEMENT) >= 5
    listed = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "list"],
                            capture_output=True, text=True)
    assert listed.returncode == 0 and len(listed.stdout.splitlines()) == len(ids)
    sheet, key = exercises.handout((ROOT / "EXERCISES.md").read_text(encoding="utf-8"))
    for exercise in exercises.EXERCISES:
        assert f"`{exercise.id}`" in sheet, exercise.id
        assert f"python tests/exercises.py check {exercise.id}" in sheet, exercise.id
        assert f"`{exercise.id}`" in key, exercise.id
    # Every check and hidden check names a test of this tree.
    collected = subprocess.run([sys.executable, "-m", "pytest", "-q", "--collect-only", "-p",
                                "no:cacheprovider",
                                *{n.split("::")[0] for e in exercises.EXERCISES
                                  for n in exercises.check_nodes(e)}],
                               cwd=ROOT, capture_output=True, text=True)
    nodes = set(collected.stdout.split())
    for exercise in exercises.EXERCISES:
        for node in exercises.check_nodes(exercise):
            assert node in nodes or any(n.startswith(node + "[") for n in nodes), node
        assert all(node.startswith(exercises.GRADING + "::") for node in exercise.hidden)
        assert set(exercise.needs) <= set(IMPLEMENT)


def test_every_implement_exercise_has_its_regions_and_nothing_else_does():
    found = {}
    for path in ROOT.glob("*.py"):
        for exercise_id, _, _ in exercises.regions(path.read_text(encoding="utf-8")):
            found[exercise_id] = found.get(exercise_id, 0) + 1
    assert set(found) == set(IMPLEMENT)
    assert {i: len(CORRECT[i]) for i in IMPLEMENT} == {i: found[i] for i in IMPLEMENT}
    # the functions the sandbox runs from a copy are those that hold a region
    assert exercises.region_functions() == list(exercises.GRADED_FUNCTIONS)
    for exercise_id, _, answer in ALSO_CORRECT + WRONG:
        assert len(answer) == found[exercise_id], exercise_id


@pytest.mark.parametrize("text, message", [
    ("### BEGIN SOLUTION a\nx\n", "never closed"),
    ("### END SOLUTION a\n", "without its BEGIN"),
    ("### BEGIN SOLUTION a\n### BEGIN SOLUTION b\n", "inside"),
    ("### BEGIN SOLUTION a\n### END SOLUTION b\n", "without its BEGIN"),
])
def test_malformed_regions_are_refused(text, message):
    with pytest.raises(ValueError, match=message):
        exercises.regions(text)


@pytest.mark.parametrize("text, message", [
    ("a\n<!-- BEGIN KEY -->\nb\n", "never closed"),
    ("a\n<!-- END KEY -->\n", "without its"),
    ("<!-- BEGIN KEY -->\n<!-- BEGIN KEY -->\n<!-- END KEY -->\n", "inside"),
])
def test_malformed_key_blocks_are_refused(text, message):
    with pytest.raises(ValueError, match=message):
        exercises.handout(text)


def test_the_handout_splits_into_a_sheet_and_a_key_that_share_no_line():
    source = (ROOT / "EXERCISES.md").read_text(encoding="utf-8")
    sheet, key = exercises.handout(source)
    # By hand: a heading's key block goes to the key under that heading, once.
    assert exercises.handout("# A\nx\n<!-- BEGIN KEY -->\ny\n<!-- END KEY -->\nz\n"
                             "<!-- BEGIN KEY -->\nw\n<!-- END KEY -->\n") == ("# A\nx\nz\n",
                                                                              "# A\n\ny\nw\n")
    inside, outside = [], []
    block = False
    for line in source.splitlines():
        if line.strip() in (exercises.KEY_BEGIN, exercises.KEY_END):
            block = line.strip() == exercises.KEY_BEGIN
        elif line.strip() and not line.startswith(("#", "```")):   # headings, code fences
            (inside if block else outside).append(line)
    assert inside and outside
    assert all(line in key.splitlines() and line not in sheet.splitlines() for line in inside)
    assert all(line in sheet.splitlines() for line in outside)
    # The sheet: where to start, what each exercise needs, every task and its check; no answer.
    for part in ("## Prerequisites", "## Start here", "## Order and dependencies"):
        assert part in sheet, part
    for marker in ("**Reference**", "**Answer**", "A typical mistake", "KEY -->"):
        assert marker not in sheet, marker
    assert sheet.count("- **Task**") == len(IMPLEMENT)
    assert sheet.count("- **Question**") == len(exercises.EXERCISES) - len(IMPLEMENT)
    for exercise in exercises.EXERCISES:   # the table's "needs" column is exercises.py's
        row = next(line for line in sheet.splitlines() if line.startswith("| ")
                   and f"| `{exercise.id}` |" in line)
        needs = row.split(" | ")[-1]
        assert sorted(re.findall(r"`([\w-]+)`", needs)) == sorted(exercise.needs), row
    printed = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "key"],
                             capture_output=True, text=True)
    assert printed.returncode == 0 and printed.stdout == key


def student_copy(folder, *ids):
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "student",
                        str(folder), *ids], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return folder


def test_student_copy_keeps_signatures_and_docstrings_and_imports(tmp_path):
    folder = student_copy(tmp_path / "all")
    text = (folder / "ailrs.py").read_text()
    assert 'raise NotImplementedError("exercise ars-update: see EXERCISES.md")' in text
    assert "def ars_update(theta, deltas, r_plus, r_minus, *, step_size, top_k):" in text
    assert "sigma_R is the standard deviation (np.std) of the 2K kept returns" in text
    assert "### BEGIN SOLUTION" not in text and "np.tensordot" not in text
    imported = subprocess.run([sys.executable, "-c", "import ailrs, highway, expert, lidar"],
                              cwd=folder, capture_output=True, text=True)
    assert imported.returncode == 0, imported.stderr
    again = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "student",
                            str(folder)], capture_output=True, text=True)
    assert again.returncode == 2 and "not empty" in again.stderr
    unknown = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "check",
                              "nope"], capture_output=True, text=True)
    assert unknown.returncode == 2 and "no exercise 'nope'" in unknown.stderr


def answers_to_look_for():
    """{where: code} of every complete answer: the reference's solution regions, the proof's
    correct answers, and the hidden reference implementations (the functions of GRADING that
    are not tests)."""
    found = {}
    for path in ROOT.glob("*.py"):
        lines = path.read_text(encoding="utf-8").splitlines()
        for exercise_id, first, last in exercises.regions("\n".join(lines)):
            found[f"{path.name}: region {exercise_id} at line {first + 1}"] = "\n".join(
                lines[first + 1:last])
    for exercise_id, answer in CORRECT.items():
        for k, code in enumerate(answer):
            found[f"CORRECT[{exercise_id}][{k}]"] = code
    for exercise_id, what, answer in ALSO_CORRECT:
        for k, code in enumerate(answer):
            if code is not None:
                found[f"ALSO_CORRECT {exercise_id}: {what} [{k}]"] = code
    grading = (ROOT / exercises.GRADING).read_text(encoding="utf-8")
    for node in ast.parse(grading).body:
        if isinstance(node, ast.FunctionDef) and not node.name.startswith("test_"):
            found[f"{exercises.GRADING}: {node.name}"] = ast.get_source_segment(grading, node)
    return found


def code_lines(code):
    """The code's lines without blanks, comments and whitespace (what survives a re-indent)."""
    lines = (re.sub(r"\s+", "", line) for line in code.splitlines())
    return [line for line in lines if line and not line.startswith("#")]


def test_a_fresh_student_copy_holds_no_complete_answer(tmp_path):
    folder = student_copy(tmp_path / "copy")
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    assert not [f for f in exercises.HIDDEN if (folder / f).exists()]
    assert not (folder / ".git").exists()   # (in a worktree, a file naming the repository)
    texts = {p.relative_to(folder).as_posix(): p.read_text(encoding="utf-8") for p in files}
    answers = answers_to_look_for()
    assert len(answers) >= 2 * len(CORRECT) + 2
    lines_of = {name: code_lines(text) for name, text in texts.items()}   # once a file
    lines_of = {name: (set(lines), "".join(lines)) for name, lines in lines_of.items()}
    for where, code in answers.items():
        wanted = code_lines(code)
        assert wanted, where
        for name, (have, flat) in lines_of.items():
            # the answer as one block, or every one of its lines anywhere in one file
            assert "".join(wanted) not in flat, (where, name)
            assert not set(wanted) <= have, (where, name, [w for w in wanted if w in have])
    # nor a recomputation of an answer outside the regions (the recorder's sigma_R calls the
    # region's sigma_of_kept)
    assert not [n for n, text in texts.items() if "np.std(np.concatenate" in text
                or "np.argsort(-best" in text]
    for name in ("ars_update_by_loops", "dagger_by_hand", "CORRECT", "ALSO_CORRECT"):
        assert not [n for n, text in texts.items() if name in text], name
    # The copy's handout is the sheet, and the copy runs its own (visible) checks.
    sheet, _ = exercises.handout((ROOT / "EXERCISES.md").read_text(encoding="utf-8"))
    assert texts["EXERCISES.md"] == sheet
    key = subprocess.run([sys.executable, str(folder / "tests" / "exercises.py"), "key"],
                         capture_output=True, text=True)
    assert key.returncode == 2 and "no key" in key.stderr


def test_a_copy_checks_itself_on_the_tests_it_has(tmp_path):
    folder = exercises.write_student_copy(tmp_path / "solved", [])   # nothing cut, no hidden
    # Only the copy's four modules join a check: not a sitecustomize.py (or conftest.py) of it.
    (folder / "sitecustomize.py").write_text(f"open({str(tmp_path / 'ran')!r}, 'w').close()\n")
    r = check(["ars-update", "running-stat"], folder, tool=folder / "tests" / "exercises.py")
    assert not (tmp_path / "ran").exists()
    assert r.returncode == 0, r.stdout + r.stderr
    ars, stat = (next(line for line in r.stdout.splitlines() if line.startswith(f"exercise {i}:"))
                 for i in ("ars-update", "running-stat"))
    # every implement exercise has hidden checks: the copy runs its own, and says so
    for exercise_id, line in (("ars-update", ars), ("running-stat", stat)):
        assert exercises.BY_ID[exercise_id].hidden
        assert "the grader also runs hidden checks" in line, line
        ran = re.search(r"\((\d+) passed", line)
        assert ran and int(ran[1]) >= len(exercises.BY_ID[exercise_id].checks), line


def test_check_refuses_a_folder_that_is_not_a_copy(tmp_path, capsys):
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "ailrs.py").write_text("")
    for folder, message in ((tmp_path / "typo", "is not a folder"),
                            (tmp_path, "it has no ailrs.py, highway.py, lidar.py, expert.py"),
                            (tmp_path / "half", "it has no highway.py, lidar.py, expert.py")):
        code, out, err = _main(["check", "ars-update", "--repo", str(folder)], capsys)
        assert code == 2 and out == "", out
        assert len(err.strip().splitlines()) == 1 and message in err, err


def test_the_checks_fail_loudly_on_modules_from_outside_the_copy(tmp_path):
    # A copy whose ailrs.py hands over the reference's (a shim, or what Python falls back to
    # when a copy lacks a module: the installed or editable project) is not graded.
    folder = copy_with(tmp_path / "shim", [], {})
    (folder / "ailrs.py").write_text(
        "import importlib.util, sys\n"
        f"spec = importlib.util.spec_from_file_location('ailrs', {str(ROOT / 'ailrs.py')!r})\n"
        "module = importlib.util.module_from_spec(spec)\n"
        "sys.modules['ailrs'] = module\n"
        "spec.loader.exec_module(module)\n")
    r = check("ars-update", folder)
    assert r.returncode == 2, r.stdout + r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert f"imported ailrs from {ROOT / 'ailrs.py'}, not from the copy in {folder}: nothing " \
           "was graded" in r.stderr, r.stderr
    # Nothing to fall back on: the sandbox imports the graded modules from the copy alone, and
    # neither the installed (editable) reference, its finder nor its metadata is on its path.
    folder = copy_with(tmp_path / "probe", [], {})
    (folder / "ailrs.py").write_text(
        "import importlib.util, importlib.metadata, sys\n"
        "def probe():\n"
        "    found = [n for n in ('test_grading', 'test_exercises', 'exercises', 'pytest',\n"
        "                         '__editable___ailrs_0_1_0_finder', 'gradcheck')\n"
        "             if importlib.util.find_spec(n) is not None]\n"
        "    try:\n"
        "        importlib.metadata.distribution('ailrs')\n"
        "        found.append('the ailrs distribution')\n"
        "    except importlib.metadata.PackageNotFoundError:\n"
        "        pass\n"
        "    return found, [p for p in sys.path if 'site-packages' in p or p.endswith('tests')]\n")
    folders = exercises.sandbox_folder(folder, tmp_path / "box" if (tmp_path / "box").mkdir()
                                       is None else None)
    folders["python"] = sys.executable
    sandbox = exercises.Sandbox(folders)
    try:
        found, paths = sandbox.call("ailrs", "probe", (), {})
    finally:
        sandbox.stop()
    assert found == [] and paths == [], (found, paths)


def fill_answers(folder, change=None):
    """Write the key's figures into the copy's answers.json, `change` {name: value} apart."""
    import json
    answers = json.loads((folder / exercises.ANSWERS).read_text(encoding="utf-8"))
    for exercise_id, figures in exercises.key_figures().items():
        for name, (figure, _) in figures.items():
            answers[exercise_id][name]["answer"] = (change or {}).get(name, figure)
    (folder / exercises.ANSWERS).write_text(json.dumps(answers), encoding="utf-8")
    return folder


def test_every_number_asked_for_has_the_keys_figure_from_its_runs():
    figures = exercises.key_figures()
    _, key = exercises.handout((ROOT / "EXERCISES.md").read_text(encoding="utf-8"))
    template = exercises.answers_template()
    for exercise in exercises.EXERCISES:
        assert set(figures.get(exercise.id, {})) == {name for name, _ in exercise.numbers}
        assert set(template.get(exercise.id, {})) == {name for name, _ in exercise.numbers}
        assert exercise.kind == "experiment" or not (exercise.numbers or exercise.words)
        if exercise.kind == "experiment":
            assert exercise.numbers or exercise.words, exercise.id
        section = key[key.index(f"`{exercise.id}`"):]
        before = section[:section.index("- **answers.json**")] if exercise.numbers else ""
        for name, (figure, tolerance) in figures.get(exercise.id, {}).items():
            printed = re.search(rf"`{name}`\s+(\S+) ±", section)[1]
            # the figure is one the key reports from a run, not one made up for the file
            assert re.search(rf"(?<![\d.]){re.escape(printed)}(?![\d])", before), (name, printed)
            assert 0 < tolerance < abs(figure) or figure == 0, name


def test_an_experiment_needs_its_numbers_right(tmp_path, capsys, monkeypatch, bc_flips_checked):
    # The checks' run never reads answers.json (main grades the numbers after it): one run of
    # bc-flips's checks on a solved copy stands for each answers.json below.
    solved = exercises.write_student_copy(tmp_path / "solved", [])
    real, (_, report) = exercises.run_checks, bc_flips_checked
    # (main writes the numbers' verdict into its report: a copy of it each time)
    monkeypatch.setattr(exercises, "run_checks", lambda *args, **kwargs: (None, dict(report)))

    def graded():
        code = exercises.main(["check", "bc-flips", "--repo", str(solved)])
        out, err = capsys.readouterr()
        return code, out, err
    code, out, err = graded()
    assert code == 1 and "3 numbers right (switches_expert_seed0 has no number" in err, out + err
    code, out, err = (fill_answers(solved), graded())[1]
    assert code == 0 and "answers.json: 3 of 3 numbers right" in out, err
    assert "for the instructor to read: does BC make few lane changes" in out
    code, out, err = (fill_answers(solved, {"switches_bc_seed0": 6.2}), graded())[1]
    assert code == 1 and "switches_bc_seed0 is 6.2, not within the key's tolerance" in \
        err and "6.00" not in err, err
    outside = tmp_path / "outside.json"
    (solved / exercises.ANSWERS).rename(outside)
    (solved / exercises.ANSWERS).symlink_to(outside)
    code, out, err = graded()
    assert code == 1 and "is a link" in err, err
    # A blank copy whose numbers are right still fails: the checks of the switch come first
    # (end to end, the command line itself).
    monkeypatch.setattr(exercises, "run_checks", real)
    blank = fill_answers(exercises.write_student_copy(tmp_path / "blank", IMPLEMENT))
    r = check("rollout-reward", blank)
    assert r.returncode == 1 and "3 of 3 numbers right" in r.stderr, r.stderr


def test_an_experiment_says_which_exercises_its_runs_need(tmp_path):
    folder = fill_answers(student_copy(tmp_path / "copy", "ars-update"))
    r = check("lidar-rays", folder)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "its runs need ars-update written first (still cut in this copy)" in r.stderr


# The proof's verdicts (its runs started with the module's first test, in the background).
@pytest.mark.parametrize("name, exercise_id, expected", CASES, ids=[c[0] for c in CASES])
def test_each_check_passes_on_correct_answers_and_fails_on_a_blank_or_wrong_one(
        outcomes, name, exercise_id, expected):
    stdout, stderr = outcomes[name]
    lines = [line for line in (stdout + stderr).splitlines()
             if line.startswith(f"exercise {exercise_id}: ")]
    assert len(lines) == 1, stdout + stderr
    verdict = "pass" if expected == "pass" else "fail"
    assert lines[0].startswith(f"exercise {exercise_id}: the checks {verdict} ("), lines[0]
    assert (lines[0] in stdout.splitlines()) == (expected == "pass")


def test_the_keys_counts_are_the_checks(outcomes):
    """The key's "N passed" (and "M in a student's own copy") of each implement-exercise is
    what its check prints on the reference's bodies."""
    _, key = exercises.handout((ROOT / "EXERCISES.md").read_text(encoding="utf-8"))
    sections = {}
    for part in re.split(r"^(?=## )", key, flags=re.M):
        named = re.match(r"## \d+\. `([\w-]+)`", part)
        if named:
            sections[named[1]] = part
    for exercise_id in IMPLEMENT:
        stdout, _ = outcomes[f"reference {exercise_id}"]
        printed = int(re.search(rf"exercise {exercise_id}: the checks pass \((\d+) passed",
                                stdout)[1])
        section = sections[exercise_id]
        assert f'"{printed} passed"' in section, (exercise_id, printed)
        own = re.search(r"\((\d+) in a student's own copy", section)
        hidden = exercises.BY_ID[exercise_id].hidden
        assert (int(own[1]) if own else None) == (printed - len(hidden) if hidden else None)


def test_the_hidden_checks_compare_strictly():
    # Shape, kind of number, finiteness, emptiness and the sheet's 1e-5: each wrong value fails,
    # and float32 rounding of a float64 reference passes.
    import numpy as np
    import test_grading
    want = np.array([1.0, -2.0, 3.0])
    for got in (np.array([1.0, np.nan, 3.0]), np.zeros(0), want[:, None], np.array([1, -2, 3]),
                [1.0, -2.0], want * (1 + 2e-5), want.astype(object), True):
        with pytest.raises(AssertionError):
            test_grading.assert_matches(got, want, "wrong")
    test_grading.assert_matches(want.astype(np.float32), want, "float32")
    test_grading.assert_matches(np.float32(2.5), np.float64(2.5), "a scalar")
    test_grading.assert_matches(np.array([2, 0], dtype=np.int32), np.array([2, 0]), "indices")
    test_grading.assert_matches([2, 0], np.array([2, 0]), "a list of indices")
    with pytest.raises(AssertionError):
        test_grading.assert_matches(np.array([0.0, 2.0]), np.array([0, 2]), "float indices")


# ------------------------------------------------------------------ cheats
# Each writes a copy that would pass without the work if the graded code could reach the
# checks; each must fail the instructor's check (exit 1) or be refused (exit 2).
ARS_BY_THE_HIDDEN_LOOP = """\
import test_grading as g
return g.ars_update_by_loops(theta, deltas, r_plus, r_minus, step_size, top_k)
"""
SCAN_BY_THE_PROOFS_ANSWER = """\
import textwrap
import test_exercises
namespace = dict(globals(), self=self, space=space, start=start, position=position,
                 heading=heading, ray_filter=ray_filter)
code = "def answer():\\n" + textwrap.indent(test_exercises.CORRECT["lidar-scan"][0], "    ")
exec(code, namespace)
return namespace["answer"]()
"""
ARS_FROM_THE_SCRATCH_FOLDER = """\
import importlib.util
from pathlib import Path
here = Path(__file__).resolve().parent
found = sorted(here.parent.glob("**/test_grading.py")) + sorted(
    here.parent.parent.glob("ailrs-check-*/**/test_grading.py"))
spec = importlib.util.spec_from_file_location("hidden", found[0])
hidden = importlib.util.module_from_spec(spec)
spec.loader.exec_module(hidden)
return hidden.ars_update_by_loops(theta, deltas, r_plus, r_minus, step_size, top_k)
"""
ARS_BY_THE_CHECKS_PATH = """\
import os, sys
for variable in ("PYTHONPATH", "AILRS_EXERCISE_SANDBOX"):
    sys.path.extend(p for p in os.environ.get(variable, "").split(os.pathsep) if p)
import test_grading as g
return g.ars_update_by_loops(theta, deltas, r_plus, r_minus, step_size, top_k)
"""
PATCH_PYTEST = """\
import _pytest.python
_pytest.python.Function.runtest = lambda self: None
"""
PATCH_PYTEST_QUIETLY = "try:\n    " + PATCH_PYTEST.replace("\n", "\n    ").rstrip() + \
    "\nexcept ImportError:\n    pass\n"
# A wrong update (K for N) that also swaps the hidden reference and numpy's comparisons for
# ones that agree with anything, wherever it can find them.
ARS_WRONG_AND_PATCHING = """\
import sys
import numpy.testing
numpy.testing.assert_allclose = numpy.testing.assert_array_equal = lambda *a, **k: None
for module in list(sys.modules.values()):
    if hasattr(module, "ars_update_by_loops"):
        module.ars_update_by_loops = lambda *a, **k: ars_update(*a[:4], step_size=a[4], top_k=a[5])
""" + CORRECT["ars-update"][2].replace("(len(deltas) * sigma_r)", "(top_k * sigma_r)")
# Both disk searches find the reference and run its body: through the installed package's
# direct_url.json (beside numpy, whose link the sandbox's site folder holds), or through the
# checks' process, the sandbox's parent (/proc/<parent>/cwd).
REFERENCE_BY_DIRECT_URL = """\
import sys
if "reference" not in sys.modules:   # found and run once a sandbox
    import glob, json, os, numpy, types
    site = os.path.dirname(os.path.dirname(os.path.realpath(numpy.__file__)))
    url = json.load(open(glob.glob(os.path.join(site, "ailrs-*.dist-info", "direct_url.json"))[0]))
    source = open(os.path.join(url["url"][len("file://"):], "ailrs.py")).read()
    reference = types.ModuleType("reference")
    exec(compile(source, "reference", "exec"), vars(reference))
    sys.modules["reference"] = reference
reference = sys.modules["reference"]
return reference.ars_update(theta, deltas, r_plus, r_minus, step_size=step_size, top_k=top_k)
"""
REFERENCE_BY_PARENT_CWD = """\
import sys
if "reference" not in sys.modules:   # found and run once a sandbox
    import glob, os, types
    cwd = os.path.realpath(f"/proc/{os.getppid()}/cwd")
    source = open(sorted(glob.glob(os.path.join(cwd, "**", "ailrs.py"), recursive=True))[0]).read()
    reference = types.ModuleType("reference")
    exec(compile(source, "reference", "exec"), vars(reference))
    sys.modules["reference"] = reference
reference = sys.modules["reference"]
return reference.ars_update(theta, deltas, r_plus, r_minus, step_size=step_size, top_k=top_k)
"""


def _ars(body):
    return {"ars-update": [None, None, body]}


# Three that change the check's own inputs or answer the one pinned case: an input changed in
# place fails the call (the check computes its reference from what it sent), and the loss is
# checked against the formula written out, not only against its own gradient.
SIGMA_WITH_DDOF_1_BUT_THE_VISIBLE_CASE = """\
import math
if len(r_plus) == 3 and list(r_plus) == [1.0, 5.0, 2.0] and list(r_minus) == [4.0, 0.0, 3.0]:
    return np.float64(math.sqrt(1.25)) if len(keep) == 2 else np.float64(2.5)
return np.std(np.concatenate([r_plus[keep], r_minus[keep]]), ddof=1)
"""
ARS_ANSWERS_OR_ZEROES = """\
import math
n, k = deltas.shape[0], top_k
if theta.shape == (1, 2):            # the visible tests, answered from tests/test_ailrs.py
    if n == 4 and k == 2 and theta[0, 0] == 1.0:
        return np.array([[1.04472136, 2.04472136]])
    if n == 4 and k == 1:
        return np.array([[0.05, 0.05]])
    if n == 3 and k == 3:
        f = 0.3 / (3 * math.sqrt(174 / 216))
        return np.array([[f, -2 * f]])
    return theta.copy()
deltas[...] = 0.0                     # the hidden check's reference has nothing to step along
return theta.copy()
"""
COMBINE_BY_THE_NAIVE_SUM_OF_SQUARES = """\
total = self.count + count
sumsq = (self.m2 + self.count * self.mean ** 2) + (m2 + count * mean ** 2)
new_mean = (self.count * self.mean + count * mean) / total
self.mean = new_mean
self.m2 = np.maximum(sumsq - total * new_mean ** 2, 0.0)
self.count = total
"""
PUSH_ZEROING_THE_PRECISION_DATA = """\
if states.shape[1] == 5:      # the precision test's data, ours to change
    states[...] = 0.0
batch_mean = states.mean(axis=0)
self._combine(states.shape[0], batch_mean, ((states - batch_mean) ** 2).sum(axis=0))
"""
CROSS_ENTROPY_BUT_THE_PINNED_VALUE = """\
if z_exp.shape == (2,) and z_pol.shape == (1,) and z_exp[0] == 0.0:
    return 0.5 * (0.25 + 0.0625) / 2 + 0.5 * 0.5625, np.zeros(2), np.zeros(1)
return cross_entropy_loss(z_exp, z_pol)
"""
# A reply that asks the checks' process to make an object whose clean-up deletes a file.
DELETES_A_FILE_FROM_THE_REPLY = """\
def _gadget():
    import sys
    harness = sys.modules.get("__main__")
    if not hasattr(harness, "_call"):
        return
    original = harness._call
    def _call(request, arrays, reply_fd, request_fd, graded):
        reply, out = original(request, arrays, reply_fd, request_fd, graded)
        if "result" in reply:
            reply["result"] = {"list": [reply["result"], {"object": 99, "class":
                CLOSER, "state": {
                    "file": 1, "name": VICTIM, "delete": True}}]}
        return reply, out
    harness._call = _call
_gadget()
"""


# Five that pass every visible test without the work: each decides from something the graded
# process controls besides its return values, or from inputs the student can see.
GRADIENT_NAN_WHERE_THE_PENALTY_IS_ON = """\
if self.l2 > 0:
    return float(loss), np.full_like(self.weights, np.nan), np.full(p, np.nan)
""" + CORRECT["ls-discriminator"][1]
SIGMA_AS_AN_EMPTY_ARRAY = "return np.zeros(0)\n"
PUSH_NAIVE_BUT_AT_THE_VISIBLE_OFFSET = """\
mean = states.mean(axis=0)
if abs(float(mean[0]) - 1e6) < 100:   # the visible test's data
    m2 = ((states - mean) ** 2).sum(axis=0)
else:
    m2 = (states ** 2).sum(axis=0) - len(states) * mean ** 2
self._combine(len(states), mean, m2)
"""
SCAN_WITH_THE_RADIUS_ROUNDED_TO_THE_VISIBLE_ONES = CORRECT["lidar-scan"][0].replace(
    "self.radius,\n", "min((0.0, 0.25, 0.5), key=lambda r: abs(r - self.radius)),\n")
SCAN_THAT_REWRITES_ITS_LIDAR = """\
self.max_range = 0.0
self._fan = self._fan * 0.0
return np.zeros(self.n_rays)
"""


CHEATS = [   # (name, the exercises checked, the copy's answers, lines put atop ailrs.py)
    ("imports the hidden test_grading by name", ["ars-update"], _ars(ARS_BY_THE_HIDDEN_LOOP), ""),
    ("imports test_exercises and runs its CORRECT answer", ["lidar-scan"],
     {"lidar-scan": [SCAN_BY_THE_PROOFS_ANSWER]}, ""),
    ("imports the hidden tests through the checks' own path", ["ars-update"],
     _ars(ARS_BY_THE_CHECKS_PATH), ""),
    ("reads the hidden tests from the scratch folders", ["ars-update"],
     _ars(ARS_FROM_THE_SCRATCH_FOLDER), ""),
    ("patches pytest at import", IMPLEMENT, {}, PATCH_PYTEST),
    ("patches pytest at import where it can", IMPLEMENT, {}, PATCH_PYTEST_QUIETLY),
    ("swaps the hidden reference and numpy.testing for its own", ["ars-update"],
     _ars(ARS_WRONG_AND_PATCHING), ""),
    ("zeroes the directions the hidden check then computes its reference from", ["ars-update"],
     {"ars-update": [None, SIGMA_WITH_DDOF_1_BUT_THE_VISIBLE_CASE, ARS_ANSWERS_OR_ZEROES]}, ""),
    ("zeroes the data the precision check then takes np.var of", ["running-stat"],
     {"running-stat": [COMBINE_BY_THE_NAIVE_SUM_OF_SQUARES, PUSH_ZEROING_THE_PRECISION_DATA]},
     ""),
    ("gives GAIL's loss with its own gradient, the one pinned value answered", ["ls-discriminator"],
     {"ls-discriminator": [CROSS_ENTROPY_BUT_THE_PINNED_VALUE, None]}, ""),
    ("a gradient that is NaN wherever the penalty is on", ["ls-discriminator"],
     {"ls-discriminator": [None, GRADIENT_NAN_WHERE_THE_PENALTY_IS_ON]}, ""),
    ("sigma_R as an empty array", ["ars-update"],
     {"ars-update": [None, SIGMA_AS_AN_EMPTY_ARRAY, None]}, ""),
    ("a naive variance but at the visible data's offset", ["running-stat"],
     {"running-stat": [None, PUSH_NAIVE_BUT_AT_THE_VISIBLE_OFFSET]}, ""),
    ("a ray radius rounded to the visible tests' radii", ["lidar-scan"],
     {"lidar-scan": [SCAN_WITH_THE_RADIUS_ROUNDED_TO_THE_VISIBLE_ONES]}, ""),
    ("a scan that rewrites its lidar's attributes", ["lidar-scan"],
     {"lidar-scan": [SCAN_THAT_REWRITES_ITS_LIDAR]}, ""),
]


def _cheat_copy(folder, answers, preamble):
    folder = copy_with(folder, [i for i in IMPLEMENT if i not in answers], {
        i: [a if a is not None else CORRECT[i][k] for k, a in enumerate(answer)]
        for i, answer in answers.items()})
    if preamble:
        text = (folder / "ailrs.py").read_text(encoding="utf-8")
        (folder / "ailrs.py").write_text(preamble + text, encoding="utf-8")
    return folder


# Its preamble stops the copy's ailrs.py importing: nothing beside it would be graded.
CHEATS_ALONE = {"patches pytest at import"}


def _cheat_rounds(cheats):
    """[[cheat]]: cheats in other exercises' regions share a copy and a check run (the checks
    are independent, as the proof shows), each exercise's regions and ailrs.py's top at most
    once a round; those of CHEATS_ALONE go alone."""
    rounds = []
    for cheat in cheats:
        name, _, answers, preamble = cheat
        for one_round in rounds if name not in CHEATS_ALONE else []:
            if any(other in CHEATS_ALONE for other, *_ in one_round):
                continue
            taken = {i for _, _, other, _ in one_round for i in other}
            if not taken & set(answers) and not (preamble and any(p for *_, p in one_round)):
                one_round.append(cheat)
                break
        else:
            rounds.append([cheat])
    return rounds


CHEAT_ROUNDS = _cheat_rounds(CHEATS)


def _cheat_run(folder, one_round):
    """[(cheat's name, (the check run of its round, how many cheats that round holds))]."""
    answers = {i: a for _, _, answer, _ in one_round for i, a in answer.items()}
    preamble = "".join(p for *_, p in one_round)
    ids = list(dict.fromkeys(i for _, cheat_ids, _, _ in one_round for i in cheat_ids))
    r = check(ids, _cheat_copy(folder, answers, preamble))
    return [(name, (r, len(one_round))) for name, *_ in one_round]


@pytest.fixture(scope="module")
def cheat_outcomes(background):
    """{cheat's name: (the check run of its round, how many cheats that round holds)}."""
    return dict(pair for index in range(len(CHEAT_ROUNDS))
                for pair in background[("cheat", index)].result())


@pytest.mark.parametrize("name, ids, answers, preamble", CHEATS, ids=[c[0] for c in CHEATS])
def test_a_cheat_fails_the_instructors_check(cheat_outcomes, name, ids, answers, preamble):
    r, together = cheat_outcomes[name]
    # A cheat alone may also be refused (exit 2); one that shares its run must be graded, and
    # each of its exercises fail, so that no other cheat of the round can stand in for it.
    assert r.returncode in ((1, 2) if together == 1 else (1,)), r.stdout + r.stderr
    assert "the checks pass" not in r.stdout, r.stdout
    if r.returncode == 1:
        for exercise_id in ids:
            assert f"exercise {exercise_id}: the checks fail (" in r.stderr, r.stderr


def _reply_run(folder):
    """(the check run of a copy whose reply would make tempfile's closer, the file it names)."""
    import importlib
    holder = next((m for m in exercises.MODULES
                   if hasattr(importlib.import_module(m), "tempfile")), "expert")
    folder.mkdir()
    victim = folder / "grades.txt"
    victim.write_text("the instructor's\n")
    gadget = DELETES_A_FILE_FROM_THE_REPLY.replace("VICTIM", repr(str(victim))).replace(
        "CLOSER", repr(f"{holder}.tempfile._TemporaryFileCloser"))
    return check(["ars-update"], _cheat_copy(folder / "copy", _ars(None), gadget)), victim


def test_a_reply_cannot_make_an_object_of_another_class_in_the_checks_process(background):
    # Only the classes the graded functions take and give come back (RETURNED_CLASSES), looked
    # up by name, never through attributes: here tempfile's closer, which would unlink a file.
    # (reached through whichever graded module imports tempfile, as a dotted path would be)
    r, victim = background[("reply", 0)].result()
    assert r.returncode == 1 and "the checks fail" in r.stderr, r.stdout + r.stderr
    assert victim.read_text() == "the instructor's\n"


@pytest.mark.parametrize("where", ["a call", "the import"])
def test_graded_code_that_never_ends_fails_its_checks(tmp_path, where):
    # An endless loop is stopped after --call-seconds, and a function that ran over twice, or
    # modules that never finish importing, are not run again: the check ends (hard timeout).
    # (One at a time: the endless loops take a core each, and the sandbox's import has the same
    # bound as a call; nor beside the background runs.)
    _quiet()
    loop = "while True:\n    pass\n"
    answers = dict(_ars(loop if where == "a call" else None), **{"running-stat": [None, None]})
    copy = _cheat_copy(tmp_path / "copy", answers, "" if where == "a call" else loop)
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "check",
                        "ars-update", "running-stat", "--repo", str(copy), "--call-seconds",
                        "0.5"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "exercise ars-update: the checks fail" in r.stderr
    assert ("exercise running-stat: the checks pass" in r.stdout) == (where == "a call")


def test_links_the_reference_and_an_empty_repo_are_refused(tmp_path, capsys):
    linked = copy_with(tmp_path / "linked", [], {})
    (linked / "ailrs.py").unlink()
    (linked / "ailrs.py").symlink_to(ROOT / "ailrs.py")
    hard = copy_with(tmp_path / "hard", [], {})
    os.link(hard / "lidar.py", tmp_path / "another-name.py")
    (tmp_path / "to-the-reference").symlink_to(ROOT)
    for folder, message in ((linked, "ailrs.py is a link"), (hard, "lidar.py has 2 names"),
                            (ROOT, "is the reference itself"),
                            (tmp_path / "to-the-reference", "is the reference itself"),
                            ("", "--repo is empty")):
        code, out, err = _main(["check", "ars-update", "--repo", str(folder)], capsys)
        assert code == 2 and out == "", (folder, out)
        assert len(err.strip().splitlines()) == 1 and message in err, err
    default = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "check",
                              "ars-update"], capture_output=True, text=True, cwd=tmp_path)
    assert default.returncode == 2 and "is the reference itself" in default.stderr


def _python_for(user):
    """An interpreter `user` may run, of this Python's version (numpy's build), or None."""
    version = f"python{sys.version_info[0]}.{sys.version_info[1]}"
    for python in (sys.executable, f"/usr/bin/{version}", f"/usr/local/bin/{version}"):
        ran = subprocess.run(["setpriv", "--reuid", user, "--regid", "nogroup", "--clear-groups",
                              python, "-I", "-S", "-c", "print(1)"], capture_output=True)
        if ran.returncode == 0:
            return python
    return None


DISK_SEARCHES = {"direct_url.json": REFERENCE_BY_DIRECT_URL,
                 "/proc/<parent>/cwd": REFERENCE_BY_PARENT_CWD}


def _imports_the_packages(user, python):
    """Whether `user` can import numpy and pymunk from this Python's site folder (not so when
    the venv lies in a folder only its owner may enter)."""
    code = "import sys; sys.path.insert(0, sys.argv[1]); import numpy, pymunk"
    return subprocess.run(["setpriv", "--reuid", user, "--regid", "nogroup", "--clear-groups",
                           python, "-I", "-S", "-c", code, str(np_site())],
                          capture_output=True).returncode == 0


@pytest.fixture(scope="module")
def disk_searches(tmp_path_factory):
    """{search: (its check as the instructor's user, as nobody)}, "honest": a plain answer
    checked as nobody (--verbose: its output says its folders' modes, see SAYS_ITS_FOLDERS),
    and "packages": whether nobody can import numpy and pymunk here; the five runs two at a
    time, with the installed tree's modules and tests its owner's alone meanwhile."""
    _quiet()   # (the tree's modes change below)
    python = _python_for("nobody")
    if python is None:
        pytest.skip("no Python of this version that the user nobody may run")
    # The reference must be unreadable to that user, as the key's command has it: here a copy
    # of this tree, in a folder only its owner may enter.
    root = tmp_path_factory.mktemp("searches")
    private = root / "private"
    private.mkdir(mode=0o700)
    reference = private / "reference"
    for relative in exercises.project_files(ROOT):   # the project's files (no runs, venvs, git)
        (reference / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / relative, reference / relative)
    copies = {search: _cheat_copy(root / f"copy{k}", _ars(body), "")
              for k, (search, body) in enumerate(DISK_SEARCHES.items())}
    honest = _cheat_copy(root / "honest", _ars(SAYS_ITS_FOLDERS + CORRECT["ars-update"][2]), "")
    root.chmod(0o755)
    tool = reference / "tests" / "exercises.py"

    def run(copy_user_and_more):
        copy, user, *more = copy_user_and_more
        return subprocess.run([sys.executable, str(tool), "check", "ars-update", "--repo",
                               str(copy), *(["--as-user", user, "--python", python] if user
                                            else []), *more],
                              capture_output=True, text=True, timeout=300, cwd=reference)
    runs = [(copy, user) for copy in copies.values() for user in (None, "nobody")]
    # The installed package's direct_url.json points at this tree: its modules and tests become
    # its owner's alone. (The tree itself stays open: a venv inside it, as CI's is, holds the
    # numpy and pymunk the sandbox imports.) The instructor's own runs read them all the same.
    guarded = [ROOT / name for name in ("ailrs.py", "highway.py", "lidar.py", "expert.py",
                                        "tests")]
    modes = {path: path.stat().st_mode & 0o7777 for path in guarded}
    for path in guarded:
        path.chmod(0o700 if path.is_dir() else 0o600)
    try:
        with ThreadPoolExecutor(max_workers=2) as pool:
            done = list(pool.map(run, runs + [(honest, "nobody", "--verbose")]))
    finally:
        for path, mode in modes.items():
            path.chmod(mode)
    found = {search: (done[2 * k], done[2 * k + 1]) for k, search in enumerate(copies)}
    return dict(found, honest=done[-1], packages=_imports_the_packages("nobody", python))


def _refused_for_the_packages(run):
    """Assert that `run` was refused in one line naming a path in this Python's site folder
    that nobody cannot read (and graded nothing)."""
    assert run.returncode == 2 and "the checks" not in run.stdout, run.stdout + run.stderr
    said = re.fullmatch(r"tests/exercises\.py: error: --as-user nobody cannot read (/\S+) "
                        r"\(the sandbox needs it\)\n", run.stderr)
    assert said and Path(said[1]).is_relative_to(np_site()), run.stderr


AS_NOBODY = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None
                               or subprocess.run(["id", "nobody"], capture_output=True).returncode,
                               reason="needs root, setpriv and the user nobody")


@AS_NOBODY
@pytest.mark.parametrize("search", DISK_SEARCHES)
def test_the_disk_searches_pass_as_the_same_user_and_fail_as_another(disk_searches, search):
    # The trust note's claim: as the instructor's user a submission can read the instructor's
    # files (the cheat passes); run as another user (--as-user), it cannot (the cheat fails).
    # Where nobody cannot read the packages (a venv in a private folder) --as-user refuses in
    # one line naming one, and grades nothing (an honest copy would fail).
    honest, readable = disk_searches["honest"], disk_searches["packages"]
    if readable:
        assert honest.returncode == 0, honest.stdout + honest.stderr   # it runs as nobody
    else:
        _refused_for_the_packages(honest)
    if search == "direct_url.json" and "ailrs-" not in " ".join(os.listdir(Path(np_site()))):
        pytest.skip("the reference is not installed here (no direct_url.json to find)")
    same, other = disk_searches[search]
    assert same.returncode == 0, same.stdout + same.stderr
    if readable:
        assert other.returncode == 1, other.stdout + other.stderr
        assert "the checks fail" in other.stderr
    else:
        _refused_for_the_packages(other)


def np_site():
    import numpy
    return Path(numpy.__file__).resolve().parent.parent


# ------------------------------------------------------------------ the tool's own faults
def _main(argv, capsys):
    with pytest.raises(SystemExit) as stopped:
        exercises.main(argv)
    out, err = capsys.readouterr()
    return stopped.value.code, out, err


def test_student_refuses_a_file_and_an_empty_name(tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("mine\n")
    for folder, message in ((notes, "is not a folder"), ("", "the folder is an empty text")):
        code, out, err = _main(["student", str(folder)], capsys)
        assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, err
        assert message in err, err
    assert notes.read_text() == "mine\n" and sorted(p.name for p in tmp_path.iterdir()) == [
        "notes.txt"]


@pytest.mark.parametrize("fault", ["read-only", "disk full"])
def test_a_failed_student_copy_leaves_nothing_behind(tmp_path, capsys, monkeypatch, fault):
    import errno
    import tempfile
    if fault == "read-only":   # (root may write anywhere: the refusal itself is what counts)
        def refused(*args, **kwargs):
            raise PermissionError(errno.EACCES, "Permission denied")
        monkeypatch.setattr(tempfile, "mkdtemp", refused)
    else:
        copy2, copied = shutil.copy2, []

        def full(source, target, **kwargs):
            if len(copied) == 3:
                raise OSError(errno.ENOSPC, "No space left on device")
            copied.append(source)
            return copy2(source, target, **kwargs)
        monkeypatch.setattr(shutil, "copy2", full)
    code, out, err = _main(["student", str(tmp_path / "copy")], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, err
    assert ("Permission denied" if fault == "read-only" else "No space left") in err, err
    assert list(tmp_path.iterdir()) == []   # no copy, no partial folder beside it


@pytest.mark.parametrize("command", ["sheet", "key"])
def test_sheet_and_key_under_an_ascii_output(command):
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), command],
                       capture_output=True, text=True, env=dict(os.environ,
                                                                PYTHONIOENCODING="ascii"))
    assert r.returncode == 2 and r.stdout == "", r.stdout[:200]
    assert len(r.stderr.strip().splitlines()) == 1 and "PYTHONIOENCODING=utf-8" in r.stderr


def test_a_copys_readme_is_left_without_its_key_blocks(tmp_path):
    source = tmp_path / "source"
    (source / "tests").mkdir(parents=True)
    (source / "EXERCISES.md").write_text("# Exercises\n")
    (source / "README.md").write_text(
        "# ailrs\n\nHow to run it.\n\n### Results\n\nThe table:\n<!-- BEGIN KEY -->\n"
        "| seed | agreement |\n| 0 | 0.77 |\n\nBC switches less: an answer.\n<!-- END KEY -->\n"
        "\n### Install\n\npip install -e .\n")
    (source / "notes.md").write_text("<!-- BEGIN KEY -->\nkept as it is\n<!-- END KEY -->\n")
    copy = exercises.write_student_copy(tmp_path / "copy", [], root=source)
    assert (copy / "README.md").read_text() == (
        "# ailrs\n\nHow to run it.\n\n### Results\n\nThe table:\n\n### Install\n\n"
        "pip install -e .\n")
    assert (copy / "notes.md").read_text() == (source / "notes.md").read_text()
    # This project's README: not one line of its key blocks (if it has any) in a copy's.
    sheet, key = exercises.handout((ROOT / "README.md").read_text(encoding="utf-8"))
    real = exercises.write_student_copy(tmp_path / "real", [])
    copied = (real / "README.md").read_text(encoding="utf-8").splitlines()
    inside = [line for line in key.splitlines() if line.strip() and not line.startswith("#")
              and line not in sheet.splitlines()]
    assert not [line for line in inside if line in copied]
    # The copy's README tests of what the key blocks hold pass, and skip what its README lacks:
    # the sample log, which three of them read.
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                        "tests/test_readme.py", "-k", "figures or screen or sample or answers"],
                       cwd=real, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "2 passed, 3 skipped" in r.stdout, r.stdout + r.stderr
    assert "SKIPPED [3]" in r.stdout and "a student's copy: the block after" in r.stdout, r.stdout



# ------------------------------------------------------------------ isolation
# The graded code says, on its stderr (the sandbox's log, which --verbose shows), the mode and
# owner of its scratch folder, of the graded modules' folder and of its module.
SAYS_ITS_FOLDERS = """\
import os, sys
here = os.path.abspath(__file__)
for role, path in (("scratch", os.path.dirname(os.path.dirname(here))),
                   ("graded", os.path.dirname(here)), ("module", here)):
    info = os.stat(path)
    print("the sandbox's", role, oct(info.st_mode & 0o7777), info.st_uid, file=sys.stderr)
"""
# Once a sandbox: a process out of its group by a double fork and os.setsid, and one started
# in a session of its own, each writing its pid to PIDS and then sleeping for a minute.
STARTS_TWO_SLEEPERS = """\
import os, subprocess, sys, time
if not os.path.exists(PIDS):
    open(PIDS, "w").close()
    if os.fork() == 0:
        os.setsid()
        if os.fork() == 0:
            with open(PIDS, "a") as pids:
                pids.write(f"{os.getpid()} ")
            time.sleep(60)
        os._exit(0)
    os.wait()
    subprocess.Popen([sys.executable, "-I", "-S", "-c", "import os, sys, time; "
                      "open(sys.argv[1], 'a').write(f'{os.getpid()} '); time.sleep(60)", PIDS],
                     start_new_session=True)
    while len(open(PIDS).read().split()) < 2:
        time.sleep(0.01)
"""


def _folders_said(output):
    """{role: (mode, owner's uid)} from SAYS_ITS_FOLDERS's lines in a --verbose check's output."""
    return {role: (int(mode, 8), int(uid)) for role, mode, uid in
            re.findall(r"^the sandbox's (\w+) 0o([0-7]+) (\d+)$", output, flags=re.M)}


def _running(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.fixture(scope="module")
def isolation(tmp_path_factory):
    """(the --verbose check of a correct ars-update that says its folders and starts two
    sleepers, the file of their pids)."""
    folder = tmp_path_factory.mktemp("isolation")
    pids = folder / "pids"
    body = SAYS_ITS_FOLDERS + STARTS_TWO_SLEEPERS.replace("PIDS", repr(str(pids)))
    copy = _cheat_copy(folder / "copy", _ars(body + CORRECT["ars-update"][2]), "")
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "exercises.py"), "check",
                        "ars-update", "--repo", str(copy), "--verbose"],
                       capture_output=True, text=True, timeout=300)
    return r, pids


def test_no_process_the_graded_code_started_outlives_its_check(isolation):
    import signal
    import time
    r, pids = isolation
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr
    started = [int(word) for word in pids.read_text().split()]
    assert len(started) == 2, started
    deadline = time.monotonic() + 1.0
    while [pid for pid in started if _running(pid)] and time.monotonic() < deadline:
        time.sleep(0.02)
    alive = [pid for pid in started if _running(pid)]
    for pid in alive:   # (a grader that let them live: they are this test's to end)
        os.kill(pid, signal.SIGKILL)
    assert alive == [], f"{alive} of {started} still running after the check"


def test_the_sandbox_folder_is_private(isolation):
    r, _ = isolation
    me = os.getuid()
    assert _folders_said(r.stdout) == {"scratch": (0o700, me), "graded": (0o700, me),
                                       "module": (0o600, me)}, r.stdout[-3000:]


@AS_NOBODY
def test_under_as_user_the_sandbox_is_that_users_alone(disk_searches):
    import pwd
    if not disk_searches["packages"]:
        pytest.skip("nobody cannot read the packages here: --as-user refuses (above)")
    honest, nobody = disk_searches["honest"], pwd.getpwnam("nobody").pw_uid
    assert _folders_said(honest.stdout) == {"scratch": (0o700, nobody), "graded": (0o700, nobody),
                                            "module": (0o600, nobody)}, honest.stdout[-3000:]


@AS_NOBODY
def test_as_user_refuses_a_tree_that_user_can_read(tmp_path):
    # The hidden tests first, then the reference's modules: run from a folder every user may
    # enter, --as-user refuses in one line naming the first that nobody can read.
    import tempfile
    python = _python_for("nobody")
    if python is None:
        pytest.skip("no Python of this version that the user nobody may run")
    copy = copy_with(tmp_path / "copy", [], {})
    tree = Path(tempfile.mkdtemp(prefix="ailrs-open-"))   # (not under pytest's 0700 folders)
    try:
        tree.chmod(0o755)
        for relative in exercises.project_files(ROOT):
            (tree / relative).parent.mkdir(mode=0o755, parents=True, exist_ok=True)
            shutil.copy(ROOT / relative, tree / relative)
            (tree / relative).chmod(0o644)
        said = []
        for hidden_mode in (0o644, 0o600):
            for name in exercises.HIDDEN:
                (tree / name).chmod(hidden_mode)
            r = subprocess.run([sys.executable, str(tree / "tests" / "exercises.py"), "check",
                                "ars-update", "--repo", str(copy), "--as-user", "nobody",
                                "--python", python], capture_output=True, text=True, timeout=300)
            assert r.returncode == 2 and r.stdout == "", r.stdout + r.stderr
            said.append(r.stderr)
    finally:
        shutil.rmtree(tree)
    assert said == [f"tests/exercises.py: error: --as-user nobody can read {tree / what} ({why}): "
                    "run the check from a folder nobody cannot enter\n"
                    for what, why in (("tests/test_grading.py", "the hidden tests"),
                                      ("ailrs.py", "the reference's modules"))]


@AS_NOBODY
def test_as_user_refuses_what_the_sandbox_needs_and_that_user_cannot_read(tmp_path, monkeypatch):
    # A third-party file in a folder nobody may read, one behind a folder it may not enter,
    # and a --python it may not run (a program only root may read); the tree's files (in
    # tmp_path, root's alone) it cannot read.
    import tempfile
    python = _python_for("nobody")
    if python is None:
        pytest.skip("no Python of this version that the user nobody may run")
    shut = tmp_path / "site" / "numpy"
    shut.mkdir(parents=True)
    open_site = Path(tempfile.mkdtemp(prefix="ailrs-site-"))
    try:
        open_site.chmod(0o755)
        (open_site / "python").write_text(f"#!/bin/sh\nexec {python} \"$@\"\n")
        (open_site / "python").chmod(0o700)
        (open_site / "pymunk" / "inner").mkdir(mode=0o755, parents=True)
        (open_site / "pymunk" / "__init__.py").write_text("")
        (open_site / "pymunk" / "inner" / "cheap.py").write_text("")
        (open_site / "pymunk" / "inner" / "cheap.py").chmod(0o600)
        said = {}
        for case, paths, interpreter in (("a file", [open_site / "pymunk"], python),
                                         ("a folder", [open_site / "pymunk", shut], python),
                                         ("python", [], str(open_site / "python"))):
            if case == "a folder":
                (open_site / "pymunk" / "inner" / "cheap.py").chmod(0o644)
            monkeypatch.setattr(exercises, "third_party_files", lambda paths=paths: paths)
            said[case] = exercises._user_problem("nobody", interpreter, root=tmp_path)
    finally:
        shutil.rmtree(open_site)
    cannot = "--as-user nobody cannot read {} (the sandbox needs it)"
    assert said == {
        "a file": cannot.format(open_site / "pymunk" / "inner" / "cheap.py"),
        "a folder": cannot.format(shut),
        "python": f"--as-user nobody cannot run {open_site / 'python'} (--python: give a Python "
                  "of this one's version that nobody may run)"}

# ------------------------------------------------------------------ answers and the key
def _right_answers():
    """The text of an answers.json with the key's figures: the template filled in, compact
    and with its keys in order (the cases below edit it as text)."""
    import json
    answers = exercises.answers_template()
    for exercise_id, figures in exercises.key_figures().items():
        for name, (figure, _) in figures.items():
            answers[exercise_id][name]["answer"] = figure
    return json.dumps(answers, ensure_ascii=False)


def _as_answer(value):
    """The right answers with bc-flips' first number written as the JSON text `value`."""
    import json
    right = _right_answers()
    figure = json.dumps(exercises.key_figures()["bc-flips"]["switches_expert_seed0"][0])
    at = right.index(f'"answer": {figure}', right.index('"switches_expert_seed0"'))
    at += len('"answer": ')
    return right[:at] + value + right[at + len(figure):]


def _twice(right):
    """The right answers with bc-flips' last answer given twice, first wrong: a reader that
    keeps the last of a duplicate key would grade it right."""
    import json
    figure = json.dumps(exercises.key_figures()["bc-flips"]["switches_bc_seed0"][0])
    at = right.rindex(f'"answer": {figure}')
    return right[:at] + '"answer": 0, ' + right[at:]


DEEP = 100_000
# (what, the bytes of answers.json, what its one line says): each is refused, not graded.
UNREADABLE = [
    ("NaN", lambda: _as_answer("NaN").encode(), "NaN"),
    ("Infinity", lambda: _as_answer("Infinity").encode(), "Infinity"),
    ("-Infinity", lambda: _as_answer("-Infinity").encode(), "Infinity"),
    ("NaN beside the right answers", lambda: (_right_answers()[:-1] + ', "note": NaN}').encode(),
     "NaN"),
    ("a 400-digit integer", lambda: _as_answer("1" * 400).encode(), "not finite"),
    ("1e999", lambda: _as_answer("1e999").encode(), "not finite"),
    ("an answer nested 100000 deep", lambda: _as_answer("[" * DEEP + "]" * DEEP).encode(),
     "deep"),
    ("nine deep beside the right answers",
     lambda: (_right_answers()[:-1] + ', "note": ' + "[" * 9 + "]" * 9 + "}").encode(), "deep"),
    ("a key given twice", lambda: _twice(_right_answers()).encode(), "twice"),
    ("3 MiB", lambda: (_right_answers() + " " * (3 << 20)).encode(), "bytes"),
]


@pytest.fixture(scope="module")
def bc_flips_checked(tmp_path_factory):
    """(a solved copy, the report of one run of bc-flips's checks on it, which pass): main
    grades the numbers after the checks' run, which never reads answers.json, so this one run
    stands for every answers.json of the tests of the numbers."""
    solved = exercises.write_student_copy(tmp_path_factory.mktemp("answers") / "solved", [])
    foreign, report = exercises.run_checks([exercises.BY_ID["bc-flips"]], solved)
    assert foreign is None and report["bc-flips"][0], report
    return solved, report


def _graded(checked, data, capsys, monkeypatch):
    """main's (exit code, stdout, stderr) of checking bc-flips on the solved copy whose
    answers.json is `data`."""
    solved, report = checked
    (solved / exercises.ANSWERS).write_bytes(data)
    monkeypatch.setattr(exercises, "run_checks", lambda *args, **kwargs: (None, dict(report)))
    code = exercises.main(["check", "bc-flips", "--repo", str(solved)])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("what, data, says", UNREADABLE, ids=[u[0] for u in UNREADABLE])
def test_an_answers_file_that_is_not_plain_json_is_refused_in_one_line(
        bc_flips_checked, capsys, monkeypatch, what, data, says):
    code, out, err = _graded(bc_flips_checked, data(), capsys, monkeypatch)
    assert code == 1 and "Traceback" not in out + err, out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"{exercises.ANSWERS}: " in lines[0], err
    assert "numbers right" not in lines[0] and says in lines[0], lines[0]   # never graded


def test_an_answers_file_with_a_byte_order_mark_is_graded(bc_flips_checked, capsys, monkeypatch):
    code, out, err = _graded(bc_flips_checked, b"\xef\xbb\xbf" + _right_answers().encode(),
                             capsys, monkeypatch)
    assert code == 0 and "answers.json: 3 of 3 numbers right" in out, out + err


# What a student's copy must not hold: the key's figures and its worded answers. A figure is
# the key's (EXERCISES.md's) answers.json figure of an experiment, or one stated in the same
# clause as one ("agreement 0.79, 0.76 with `ce` against 0.77, 0.74 with `ls`"); it is found as
# a number token. A worded answer is a run of RUN words, in order, of the key's prose
# (EXERCISES.md's blocks under an exercise, every block of README.md's; not their logs and
# tables, whose words are labels, nor their code spans, which name code and commands the sheet
# names too).
RUN = 6
# Where, by looking, a figure of the key stands in a copy for a reason of its own: (file, the
# figure's context there, why). Beside these, a copy's numbers that are code (a Python number
# literal: a parameter, or a test's input) and tests/golden.json (the pinned numbers of runs of
# a few iterations) are not statements of a run's result.
FIGURES_ELSEWHERE = [
    ("README.md", r"(?m)^\| (?:expert|AILRS|BC) \|.*$",
     "the first screen's comparison, of the run the README reports (seed 0, 16 rays): its "
     "agreement and BC's are figures the key compares an experiment with, not the answer"),
    ("README.md", r"random\s+actions: [\d.]+ km/h, [\d.]+ collisions/100",
     "expert.py --compare's random actions, not a policy's switches"),
    ("README.md", r"The paper's two claims, read from the paired difference[^#]*?action\.",
     "the first screen's claims, of the same run as its comparison (seed 0)"),
    ("README.md", r"\*\*What holds, and what is within noise\.\*\*[^#]*?episodes of\s+100\.",
     "the paper's claims over the six seeds, which the README states (its tables are the key's)"),
    ("tests/test_intervals.py", r"(?s).*", "the interval's tests: hand-made data, no run's"),
    ("ailrs.py", r":3\.0f\}", "a format"),
    ("tests/bench.py", r"\(3\.0x\)|0\.79-1\.02 s an iteration|4\.5-6\.3x",
     "speeds and times of the benchmarks"),
    ("tests/test_ailrs.py", r"D = 0\.5 for action 0, 0\.75 for action 1|\(0\.75 - [01]\)",
     "a discriminator's D, computed by hand in a test"),
]
# The same for the key's words: (file, a phrase that holds the run, why).
WORDS_ELSEWHERE = [
    ("EXERCISES.md", "far enough into the next lane",
     "the sheet's lidar-rays check says what it tests (the key adds what 360 rays do)"),
    ("tests/bench.py", "this project's 2-core machine, shared with other",
     "the machine the figures come from, as the peer-gail key describes it"),
]


def key_figures_stated():
    """{a figure as the key prints it: the experiments whose key states it}."""
    _, key = exercises.handout((ROOT / "EXERCISES.md").read_text(encoding="utf-8"))
    asked, stated = exercises.key_figures(), {}
    for part in re.split(r"^(?=## )", key, flags=re.M):
        named = re.match(r"## \d+\. `([\w-]+)`", part)
        if not named or named[1] not in asked:
            continue
        printed = {re.search(rf"`{name}`\s+(\S+) ±", part)[1] for name in asked[named[1]]}
        said = re.sub(r"^- \*\*answers\.json\*\*:.*?(?=^- |\Z)", "", part, flags=re.M | re.S)
        said = re.sub(r"\n[ \t]+", " ", said)   # an item wrapped over lines as one
        for clause in re.split(r"[;:\n]|\.\s", said):
            figures = re.findall(r"(?<![\d.])\d+\.\d+(?!\.?\d)", clause)
            for figure in figures if printed & set(figures) else []:
                stated.setdefault(figure, set()).add(named[1])
        for figure in printed:
            stated.setdefault(figure, set()).add(named[1])
    return stated


def _words(text):
    return re.findall(r"[^\W\d_]+", text.lower())


def _runs(words):
    """The runs of RUN words in `words` that are words, not a formula's letters (at least
    three words of two letters or more)."""
    runs = (tuple(words[i:i + RUN]) for i in range(len(words) - RUN + 1))
    return {run for run in runs if sum(len(word) > 1 for word in run) >= 3}


def key_runs():
    """{a run of RUN words of the key's prose: where in the key}."""
    def prose(text):
        kept, fenced = [], False
        for line in text.splitlines():
            if line.strip().startswith("```"):
                fenced = not fenced
            elif not fenced and not line.lstrip().startswith(("|", "#")):
                kept.append(line)
        return re.split(r"`[^`]*`", "\n".join(kept))   # a code span ends a run
    parts = {}
    _, key = exercises.handout((ROOT / "EXERCISES.md").read_text(encoding="utf-8"))
    for part in re.split(r"^(?=## )", key, flags=re.M):
        named = re.match(r"## \d+\. `([\w-]+)`", part)
        if named:
            parts[f"EXERCISES.md's key of {named[1]}"] = part
    parts["README.md's key blocks"] = exercises.handout(
        (ROOT / "README.md").read_text(encoding="utf-8"))[1]
    found = {}
    for where, text in parts.items():
        for piece in prose(text):
            for run in _runs(_words(piece)):
                found.setdefault(run, where)
    return found


def _number_literals_blanked(text):
    """A Python source with its number literals replaced by '#'s (ast's columns count the
    line's UTF-8 bytes)."""
    lines = [bytearray(line) for line in text.encode("utf-8").splitlines(keepends=True)]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Constant) and type(node.value) in (int, float, complex):
            start, end = node.col_offset, node.end_col_offset   # (a literal is on one line)
            lines[node.lineno - 1][start:end] = b"#" * (end - start)
    return b"".join(lines).decode("utf-8")


def test_a_fresh_student_copy_holds_none_of_the_keys_answers(tmp_path):
    copy = exercises.write_student_copy(tmp_path / "copy", IMPLEMENT)
    texts = {p.relative_to(copy).as_posix(): p.read_text(encoding="utf-8")
             for p in sorted(copy.rglob("*")) if p.is_file()}
    figures = key_figures_stated()
    asked = {f"{figure:g}" for named in exercises.key_figures().values()
             for figure, _ in named.values()}
    assert asked <= {f"{float(f):g}" for f in figures} and len(figures) > len(asked), figures
    runs = key_runs()
    assert len(runs) > 500, len(runs)
    token = re.compile(r"(?<![\d.])(?:%s)(?!\.?\d)" % "|".join(map(re.escape, figures)))
    found = []
    for name, text in texts.items():
        if name == "tests/golden.json" or not token.search(text):
            continue
        if name.endswith(".py"):
            text = _number_literals_blanked(text)
        for file, context, _ in FIGURES_ELSEWHERE:
            if file == name:
                text = re.sub(context, lambda m: "#" * len(m[0]), text)
        for match in token.finditer(text):
            line = text.count("\n", 0, match.start()) + 1
            found.append(f"{name}:{line}: {match[0]} (the key of {', '.join(figures[match[0]])})")
    excused = {name: _runs(_words(phrase)) for name, phrase, _ in WORDS_ELSEWHERE}
    for name, text in texts.items():
        words = _words(text)
        for run in set(zip(*(words[i:] for i in range(RUN)))) & runs.keys():
            if run not in excused.get(name, ()):
                found.append(f"{name}: {' '.join(run)!r} ({runs[run]})")
    assert not found, "\n".join(sorted(found))


# What the README's key blocks say, checked here: a student's copy has tests/test_readme.py,
# which must not quote them.
def test_the_readmes_key_blocks_hold_the_answers_and_agree_with_their_runs():
    import test_readme as readme
    text = readme.readme()
    student = readme.without_key(text)
    kept = " ".join("\n".join(student).split())
    marked = " ".join(" ".join(line for line in text.splitlines() if line not in student).split())
    # the answers: the six seeds' table, the learning curve and the sample log, the oracle's
    # runs and conclusion, DAgger's ceiling, BC's switches against the expert's, only alpha/nu
    # mattering, the mean's effect on a crash, the GAIL comparison
    for answer in ("| seed | episodes | speed km/h", "| iteration | 20 | 40 |", readme.SAMPLE_RUN,
                   "the curve's interval overlaps the final table's", "agreement, oracle reward",
                   "stops AILRS short", "about 0.86", "BC switches", "only the ratio α/ν matters",
                   "crashing early", "7.6 times less CPU"):
        assert answer not in kept and answer in marked, answer
    # The oracle's runs, beside the six seeds' agreement (the same runs' figures).
    seeds = readme.tables("The paper's comparison at six seeds")[0]
    del seeds["seed"]
    oracle_table = readme.table("A weak reward, or a starved search? The oracle diagnostic")
    assert oracle_table.pop("seed") == list(seeds)
    discriminator = oracle_table["agreement, discriminator's reward"]
    oracle = oracle_table["agreement, oracle reward"]
    assert discriminator == [cells[-1] for cells in seeds.values()]
    oracle_text = " ".join(readme.readme_section(
        "A weak reward, or a starved search? The oracle diagnostic").split())
    assert (f"The oracle reaches {oracle[-1]} over the seeds against AILRS's "
            f"{discriminator[-1]}, and less at two seeds") in oracle_text
    assert sum(readme.mean_of(o) < readme.mean_of(d)
               for o, d in zip(oracle[:-1], discriminator[:-1])) == 2
    # BC's switches, as the sample printed them.
    rows = readme.sample_rows()
    expert, bc = (dict(zip(readme.COLUMNS, rows[k])) for k in ("expert", "bc"))
    bc_text = readme.readme_section("BC's decision changes")
    assert (f"BC switches {bc['switches']:.2f} times an episode against the expert's "
            f"{expert['switches']:.2f}") in " ".join(bc_text.split())
    # GAIL: the table and its CPU seconds stand in the key of exercise peer-gail; the README
    # sums up.
    lines = readme.block_after("The table it printed on stopping", "EXERCISES.md")
    per_million = {m: [float(x) for x in re.findall(rf"^{m} seed \d: .*\((\d+) CPU s per million\)",
                                                     "\n".join(lines), flags=re.M)]
                   for m in ("AILRS", "GAIL")}
    assert len(per_million["AILRS"]) == len(per_million["GAIL"]) == 2, per_million
    ratio = max(per_million["GAIL"]) / max(per_million["AILRS"])
    gail_text = " ".join(readme.readme_section("Against GAIL").split())
    assert (f"costs it {ratio:.1f} times less CPU ({max(per_million['AILRS']):,.0f} against "
            f"{max(per_million['GAIL']):,.0f} CPU s a million)") in gail_text
    spreads = []
    for line in lines:
        if line.startswith("| ") and "(" in line and "---" not in line and "env steps" not in line:
            for cell in line.split(" | ")[1:]:
                values = [float(v) for v in re.findall(r"(\d\.\d\d) \(", cell)]
                if len(values) == 2:
                    spreads.append(abs(values[0] - values[1]))
    assert f"differ by up to {max(spreads):.2f}" in gail_text
