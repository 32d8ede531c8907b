"""The classroom exercises of EXERCISES.md: list them, write a student's copy, check them.

    python tests/exercises.py list                      # one line an exercise: id, kind, title
    python tests/exercises.py student DIR [ID ...]      # a copy of the project in DIR with the
                                                        # solutions of these (all) cut out
    python tests/exercises.py check ID [ID ...] [--repo DIR]   # run these exercises' checks on
                                                        # DIR (by default this folder, when it
                                                        # is a student's copy), a line each;
                                                        # exit 0 if they pass, 1 (with a hint)
                                                        # if not, 2 if DIR is not a copy
    python tests/exercises.py sheet | key               # print the handout's two parts

In the reference code each implement-exercise's solution lies between the comment lines
``### BEGIN SOLUTION <id>`` and ``### END SOLUTION <id>`` (nbgrader's convention, with an id);
a student's copy has each such region replaced by
``raise NotImplementedError("exercise <id>: see EXERCISES.md")`` at the region's indentation,
signatures and docstrings kept.

Hidden tests, as nbgrader has them: the files of HIDDEN (the checks whose bodies hold a complete
answer, a plain re-implementation used as the reference, and the proof of the checks with its
correct and wrong answers) stay with the instructor; a student's copy has the tests a student
may read, its EXERCISES.md is the student sheet (the handout without its key) and its README.md
has no key blocks either. `check` runs this tree's tests, hidden ones included where this tree
has them, on this tree's modules, with each function that holds a solution region replaced by a
stub that runs the copy's function in a process of its own (see "the sandbox" below and
tests/sandbox.py): the copy's code only ever sends values back, from a private scratch folder,
and no process it starts outlives its check. `--as-user USER` (as root) runs it as USER, and
refuses in one line, before any check, when USER cannot read what the sandbox needs or can read
the hidden tests or the reference's modules. Standard library only.
"""

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SKIP = {".git", ".venv", ".venv-ci", "runs", "__pycache__", ".pytest_cache", "build"}
BEGIN = re.compile(r"^(?P<indent>\s*)### BEGIN SOLUTION (?P<id>[\w-]+)\s*$")
END = re.compile(r"^\s*### END SOLUTION (?P<id>[\w-]+)\s*$")
MODULES = ("ailrs", "highway", "lidar", "expert")   # the project's modules: a copy has them all
# Instructor only, never in a student's copy: tests whose bodies hold a complete answer, and the
# proof of the checks (with a correct and wrong answers to every implement-exercise).
HIDDEN = ("tests/test_grading.py", "tests/test_exercises.py")
GRADING = "tests/test_grading.py"
# The handout's key (answers, reference figures, the instructor's notes) lies between these
# lines of EXERCISES.md, and the README's results that answer an exercise between the same lines
# of README.md; a student's copy has the rest of each.
KEY_BEGIN, KEY_END = "<!-- BEGIN KEY -->", "<!-- END KEY -->"
FOREIGN = 7                             # the checks' exit status: a module came from elsewhere


@dataclass
class Exercise:
    id: str
    kind: str                  # "implement" (a region to re-write) or "experiment" (a switch)
    title: str
    checks: list = field(default_factory=list)   # pytest node ids, relative to the project
    hint: str = ""
    hidden: list = field(default_factory=list)   # node ids in GRADING, run where it exists
    needs: tuple = ()          # implement-exercises whose code an experiment's runs call
    # An experiment's questions, as nbgrader's two kinds of cells: those with a number, which
    # the student writes in the copy's ANSWERS file and `check` compares with the key's figure
    # (within the tolerance the key states beside it), and those that need words, which the
    # instructor reads.
    numbers: tuple = ()        # (name in ANSWERS, the question)
    words: tuple = ()          # the questions for the instructor to read


# Every `python ailrs.py` run trains AILRS: it needs these three written first.
TRAINING = ("running-stat", "ls-discriminator", "ars-update")


def _grading(*names):
    return [f"{GRADING}::{name}" for name in names]


def _ailrs(*names):
    return [f"tests/test_ailrs.py::{name}" for name in names]


EXERCISES = [   # in the order of EXERCISES.md: from reading the code to research
    Exercise("running-stat", "implement", "mu and Sigma of every state seen, by Welford and Chan",
             _ailrs("test_running_stat_matches_numpy_in_pieces_and_merged",
                    "test_running_stat_never_changes_an_array_in_place",
                    "test_near_zero_variance_coordinate_normalises_to_zero"),
             "combine counts, means and M2 with Chan et al.'s formula, replacing the arrays "
             "(never changing them in place); compare with np.var",
             _grading("test_running_stat_against_np_var_on_fresh_data_far_from_zero")),
    Exercise("lidar-scan", "implement", "a LIDAR scan from Space.segment_query_first, a query a ray",
             ["tests/test_lidar.py::test_ray_straight_at_a_box_face[scan_reference]",
              "tests/test_lidar.py::test_oblique_ray_hits_face_at_distance_over_cos",
              "tests/test_lidar.py::test_ray_k_points_at_heading_plus_2pi_k_over_n[scan_reference]",
              "tests/test_lidar.py::test_miss_reads_max_range[scan_reference]",
              "tests/test_lidar.py::test_the_carrying_car_is_never_seen[scan_reference]",
              "tests/test_lidar.py::test_a_thick_ray_hits_what_a_thin_one_misses[scan_reference]",
              "tests/test_lidar.py::test_random_boxes_against_the_slab_method[scan_reference]",
              "tests/test_lidar.py::test_fast_scan_equals_public_pymunk_api"],
             "one query of pymunk's public API a ray, from the sensor to that ray's end, as "
             "wide as the lidar and blind to the excluded category; a reading is how far the "
             "ray got before its nearest hit",
             _grading("test_lidar_scan_in_fresh_highway_scenes_where_the_first_hit_is_not_the_"
                      "nearest")),
    Exercise("ars-update", "implement", "the ARS step of theta: top-K, sigma_R, alpha / (N sigma_R)",
             _ailrs("test_ars_update_hand_computed_with_tie_broken_by_index",
                    "test_top_directions_exactly_k_best_first_ties_to_the_lower_index",
                    "test_ars_update_steps_along_the_lower_index_of_a_tie",
                    "test_ars_update_k_equals_n_all_directions",
                    "test_sigma_of_kept_is_the_std_of_the_kept_returns",
                    "test_ars_update_zero_sigma_returns_unchanged_copy"),
             "keep exactly K by max(r+, r-), best first, ties to the lower index (a stable "
             "sort); sigma_R over the 2K kept returns; divide by N sigma_R, as Algorithm 1 does",
             _grading("test_ars_update_against_a_plain_loop_reference",
                      "test_top_directions_against_a_plain_sort",
                      "test_sigma_of_kept_against_the_formula")),
    Exercise("ls-discriminator", "implement", "the least-squares loss and its gradient, by hand",
             _ailrs("test_discriminator_gradient_matches_finite_differences",
                    "test_loss_derivative_in_the_logits_matches_finite_differences",
                    "test_discriminator_loss_is_least_squares",
                    "test_discriminator_separates_state_action_pairs"),
             "the derivative in a logit passes through the sigmoid as well as the square, "
             "and each mean is over its own side's pairs; a pair moves only its own action's "
             "weights and bias; return new arrays and leave phi as it is",
             _grading("test_least_squares_loss_against_a_plain_reference",
                      "test_discriminator_loss_and_gradient_with_the_penalty_on_the_weights_"
                      "alone")),
    Exercise("rollout-reward", "experiment", "a rollout's reward as the paper's mean, not a sum",
             _ailrs("test_rollout_reward_mean_is_the_papers_expectation",
                    "test_reward_is_the_sum_over_steps"), needs=TRAINING,
             numbers=(("crashed_percent_mean_seed0", "percent of the training rollouts that "
                       "crashed (progress.csv's collision, over the run), --rollout-reward mean, "
                       "seed 0"),
                      ("crashed_percent_mean_seed1", "the same percent with --rollout-reward "
                       "mean, seed 1"),
                      ("crashed_percent_sum_seed0", "the same percent with the default "
                       "--rollout-reward sum, seed 0")),
             words=("what does the mean do to collisions, and why (a crash ends the episode)?",)),
    Exercise("gail-loss", "experiment", "GAIL's cross-entropy loss instead of least squares",
             _ailrs("test_discriminator_gradient_matches_finite_differences",
                    "test_cross_entropy_loss_by_hand"), needs=TRAINING,
             numbers=(("agreement_ce_seed0", "AILRS's agreement with --disc-loss ce, seed 0"),
                      ("agreement_ce_seed1", "AILRS's agreement with --disc-loss ce, seed 1")),
             words=("does the least-squares loss matter here, given the spread of two seeds?",)),
    Exercise("lidar-rays", "experiment", "how many LIDAR rays: 16, 32, 360",
             ["tests/test_lidar.py::test_360_rays_work",
              "tests/test_expert.py::test_keeps_right_only_when_it_can_see_far_enough"],
             needs=TRAINING,
             numbers=(("agreement_32_rays_seed0", "AILRS's agreement with --n-rays 32, seed 0"),
                      ("agreement_360_rays_seed0", "AILRS's agreement with --n-rays 360, seed 0"),
                      ("expert_lane_changes_360_rays", "the expert's lane changes an episode "
                       "with 360 rays")),
             words=("why does a finer LIDAR not help the linear policy, and what changes for "
                    "the expert?",)),
    Exercise("bc-flips", "experiment", "does BC flip decisions? action switches per episode",
             ["tests/test_cli.py::test_lane_changes_are_normalised_by_the_experts"],
             needs=TRAINING,
             numbers=(("switches_expert_seed0", "the expert's action switches an episode, seed 0"),
                      ("switches_ailrs_seed0", "AILRS's action switches an episode, seed 0"),
                      ("switches_bc_seed0", "BC's action switches an episode, seed 0")),
             words=("does BC make few lane changes by flipping its decisions, as the paper "
                    "says, or by deciding rarely?",)),
    Exercise("dagger", "implement", "DAgger with the expert as the oracle",
             ["tests/test_bc.py::test_dagger_round_zero_is_bc_and_each_round_adds_its_states",
              "tests/test_bc.py::test_dagger_agrees_with_the_expert_on_its_own_states"],
             "each round: fit BC on everything so far into `policy`, run it on the round's "
             "seeds, label what it visited with the oracle, add it to states and actions",
             _grading("test_dagger_against_a_plain_reference")),
    Exercise("oracle-reward", "experiment", "a weak reward or a starved search? the oracle reward",
             _ailrs("test_oracle_reward_counts_the_experts_actions"), needs=TRAINING,
             numbers=(("agreement_oracle_seed0", "AILRS's agreement with --reward oracle, seed 0"),
                      ("agreement_oracle_seed1", "AILRS's agreement with --reward oracle, "
                       "seed 1")),
             words=("a weak reward or a starved search: which, and from what?",)),
    Exercise("search-budget", "experiment", "N, K and the step: what the search needs to climb",
             _ailrs("test_train_imitates_the_expert", "test_workers_give_the_same_result"),
             needs=TRAINING,
             words=("which N, K and alpha make the search climb in 200 iterations?",
                    "why does K < N hurt, and why does only alpha / nu matter?")),
    Exercise("gymnasium", "experiment", "AILRS on a gymnasium classic-control environment",
             _ailrs("test_train_imitates_the_expert", "test_demos_as_an_object"),
             needs=TRAINING,
             words=("which environment and expert, what did AILRS reach, and why?",)),
    # The peer's packages are never installed for the suite: the checks are what the comparison
    # stands on (AILRS's env steps, GAIL's envs as one HighwayBatch, the same demonstrations).
    Exercise("peer-gail", "experiment", "does GAIL need more data than AILRS? imitation's GAIL",
             _ailrs("test_train_imitates_the_expert")
             + ["tests/test_batch.py::test_each_episode_of_a_batch_is_the_single_env_bit_for_bit",
                "tests/test_expert.py::test_recording_is_deterministic"],
             needs=TRAINING,
             numbers=(("ailrs_agreement_50k_seed0", "AILRS's agreement at the 50,000-step "
                       "budget, seed 0"),
                      ("gail_agreement_50k_seed0", "GAIL's agreement at the 50,000-step budget, "
                       "seed 0")),
             words=tuple(f"question {k} of the sheet" for k in range(1, 7))),
]
BY_ID = {exercise.id: exercise for exercise in EXERCISES}


# ------------------------------------------------------------------ solution regions
def regions(text):
    """[(id, first line, last line)] of the solution regions in a source text (0-based,
    inclusive); ValueError for a region that is not closed, nested, or closed by another id."""
    found, open_region = [], None
    for number, line in enumerate(text.splitlines()):
        begin, end = BEGIN.match(line), END.match(line)
        if begin:
            if open_region is not None:
                raise ValueError(f"line {number + 1}: region {begin['id']} inside {open_region[0]}")
            open_region = (begin["id"], number)
        elif end:
            if open_region is None or open_region[0] != end["id"]:
                raise ValueError(f"line {number + 1}: END SOLUTION {end['id']} without its BEGIN")
            found.append((open_region[0], open_region[1], number))
            open_region = None
    if open_region is not None:
        raise ValueError(f"region {open_region[0]} (line {open_region[1] + 1}) is never closed")
    return found


def blank(text, ids, replacement=None):
    """`text` with the regions of `ids` replaced: by the NotImplementedError line, or by
    replacement(id, k) lines (the k-th region of that id), indented like the region."""
    lines = text.splitlines(keepends=True)
    for exercise_id, first, last in reversed(regions(text)):
        if exercise_id not in ids:
            continue
        indent = BEGIN.match(lines[first])["indent"]
        if replacement is None:
            body = [f'raise NotImplementedError("exercise {exercise_id}: see EXERCISES.md")\n']
        else:
            k = sum(1 for i, f, _ in regions(text) if i == exercise_id and f < first)
            body = replacement(exercise_id, k).splitlines(keepends=True)
        lines[first:last + 1] = [indent + line if line.strip() else line for line in body]
    return "".join(lines)


# ------------------------------------------------------------------ the handout's two parts
def handout(text):
    """(sheet, key) of the handout's source text: the sheet is every line outside the
    KEY_BEGIN / KEY_END blocks, the key every block, each under the heading it sits below (the
    exercise's), once. ValueError for a block that is not closed or is nested."""
    sheet, key, heading, heading_in_key, inside = [], [], None, None, False
    for number, line in enumerate(text.splitlines(), 1):
        marker = line.strip()
        if marker == KEY_BEGIN:
            if inside:
                raise ValueError(f"line {number}: {KEY_BEGIN} inside a key block")
            inside = True
            if heading is not None and heading_in_key != heading:
                key += ["", heading, ""] if key else [heading, ""]
                heading_in_key = heading
        elif marker == KEY_END:
            if not inside:
                raise ValueError(f"line {number}: {KEY_END} without its {KEY_BEGIN}")
            inside = False
        elif inside:
            key.append(line)
        else:
            if line.startswith("#"):
                heading = line
            sheet.append(line)
    if inside:
        raise ValueError(f"a {KEY_BEGIN} block is never closed")

    def tidy(lines):   # no run of blank lines where a block was cut
        out = []
        for line in lines:
            if not (line.strip() == "" and (not out or out[-1].strip() == "")):
                out.append(line)
        return "\n".join(out).strip() + "\n"
    return tidy(sheet), tidy(key)


# ------------------------------------------------------------------ an experiment's numbers
ANSWERS = "answers.json"        # in a student's copy: the numbers its experiments ask for
ANSWERS_BYTES = 1 << 20          # its size, at most
ANSWERS_DEPTH = 8               # arrays and objects inside each other in it, at most
FIGURE = re.compile(r"`([a-z0-9_]+)`\s+(-?\d+(?:\.\d+)?)\s+±\s+(\d+(?:\.\d+)?)")


def answers_template():
    """{experiment: {name: {"question", "answer": None}}}: the ANSWERS file of a fresh copy."""
    return {e.id: {name: {"question": question, "answer": None} for name, question in e.numbers}
            for e in EXERCISES if e.numbers}


def key_figures(root=ROOT):
    """{experiment: {name: (figure, tolerance)}} from the key's "answers.json" lines ({} in a
    student's copy, which has no key)."""
    _, key = handout(Path(root, "EXERCISES.md").read_text(encoding="utf-8"))
    figures = {}
    for part in re.split(r"^(?=## )", key, flags=re.M):
        named = re.match(r"## \d+\. `([\w-]+)`", part)
        line = re.search(r"^- \*\*answers\.json\*\*:(.*?)(?=^- |\Z)", part, flags=re.M | re.S)
        if named and line:
            figures[named[1]] = {name: (float(figure), float(tolerance))
                                 for name, figure, tolerance in FIGURE.findall(line[1])}
    return figures


def parse_answers(data):
    """The JSON value of an ANSWERS file's bytes (UTF-8, a byte order mark allowed), read
    strictly: ValueError for what is not plain JSON, a number that is not a finite float (NaN,
    Infinity, 1e999, a 400-digit integer), arrays and objects nested deeper than ANSWERS_DEPTH,
    and a key given twice in one object (which json would settle by keeping the last)."""
    import json
    text = data.decode("utf-8-sig")
    # The depth before parsing (json's parser recurses: a deep file would overflow its stack),
    # counted on the text with its strings left out.
    bare = re.sub(r'"[^"\\]*(?:\\.[^"\\]*)*"', '""', text, flags=re.S)
    depth = deepest = 0
    for bracket in re.findall(r"[][{}]", bare):
        depth += 1 if bracket in "[{" else -1
        deepest = max(deepest, depth)
    if deepest > ANSWERS_DEPTH:
        raise ValueError(f"arrays and objects nest {deepest} deep (at most {ANSWERS_DEPTH})")

    def number(text, kind):
        if abs(float(text)) == float("inf"):   # (a 400-digit integer is past float's range)
            shown = text if len(text) <= 20 else text[:12] + f"... ({len(text)} characters)"
            raise ValueError(f"the number {shown} is not finite as a float")
        return kind(text)

    def constant(name):
        raise ValueError(f"{name} is not a number (JSON has no NaN or Infinity)")

    def unique(pairs):
        seen = set()
        for name, _ in pairs:
            if name in seen:
                raise ValueError(f"the key {name!r} is given twice in one object")
            seen.add(name)
        return dict(pairs)
    return json.loads(text, parse_float=lambda t: number(t, float),
                      parse_int=lambda t: number(t, int), parse_constant=constant,
                      object_pairs_hook=unique)


def read_answers(repo):
    """(the copy's ANSWERS as a dict, None), or (None, why it cannot be read)."""
    path = Path(repo, ANSWERS)
    if not path.exists() and not path.is_symlink():
        return None, f"{ANSWERS} is missing (a fresh copy has one to fill in)"
    try:
        answers = parse_answers(read_module(path, limit=ANSWERS_BYTES))
    except ValueError as error:   # a link, not a file, too large, not UTF-8, not plain JSON
        return None, f"{ANSWERS}: {error}"
    if not isinstance(answers, dict):
        return None, f"{ANSWERS} is not a JSON object"
    return answers, None


def grade_numbers(exercise, answers, figures):
    """(all right, what to say) of an experiment's numbers in `answers` against the key's
    `figures` {name: (figure, tolerance)}; the figures themselves are never said."""
    wrong = []
    for name, _ in exercise.numbers:
        entry = (answers.get(exercise.id) or {}).get(name) if isinstance(
            answers.get(exercise.id), dict) else None
        value = entry.get("answer") if isinstance(entry, dict) else entry
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            wrong.append(f"{name} has no number")
            continue
        figure, tolerance = figures[name]
        if not abs(value - figure) <= tolerance + 1e-12:
            wrong.append(f"{name} is {value}, not within the key's tolerance")
    right = len(exercise.numbers) - len(wrong)
    said = f"{ANSWERS}: {right} of {len(exercise.numbers)} numbers right"
    return not wrong, said + (f" ({'; '.join(wrong)})" if wrong else "")


# ------------------------------------------------------------------ a student's copy
def project_files(root=ROOT):
    """Every file of the project (relative paths), without caches, virtual envs, runs and
    tests/golden-here.json (one machine's own bit-for-bit pin, see tests/test_golden.py)."""
    files = []
    for folder, subfolders, names in os.walk(root):
        subfolders[:] = sorted(d for d in subfolders
                               if d not in SKIP and not d.startswith(".venv")
                               and not d.endswith(".egg-info"))
        for name in sorted(names):   # (a worktree's .git is a file naming the repository)
            if not name.endswith((".pyc", ".npz")) and name not in SKIP | {"golden-here.json"}:
                files.append(Path(folder, name).relative_to(root))
    return files


def write_student_copy(folder, ids, replacement=None, root=ROOT):
    """Copy the project into `folder` with the regions of `ids` blanked (see `blank`), without
    the HIDDEN files, and with the student sheet as its EXERCISES.md and the README without its
    key blocks."""
    folder = Path(folder)
    unknown = sorted(set(ids) - {e.id for e in EXERCISES if e.kind == "implement"})
    if unknown:
        raise ValueError(f"no implement-exercise {unknown}; see: python tests/exercises.py list")
    for relative in project_files(root):
        if relative.as_posix() in HIDDEN:
            continue
        target = folder / relative
        target.parent.mkdir(parents=True, exist_ok=True)
        source = Path(root, relative)
        if relative.as_posix() in ("EXERCISES.md", "README.md"):   # the key left out
            text = source.read_text(encoding="utf-8")
            target.write_text(handout(text)[0] if KEY_BEGIN in text else text, encoding="utf-8")
        elif source.suffix == ".py":
            target.write_text(blank(source.read_text(encoding="utf-8"), set(ids), replacement),
                              encoding="utf-8")
        else:
            shutil.copy2(source, target)
    if not (folder / ANSWERS).exists():
        import json
        (folder / ANSWERS).write_text(json.dumps(answers_template(), indent=2, ensure_ascii=False)
                                      + "\n", encoding="utf-8")
    return folder


def make_student_copy(folder, ids):
    """`write_student_copy` built in a temporary folder beside `folder` and renamed to it at
    the end, so that a failure (a read-only place, a full disk) leaves nothing behind;
    ValueError naming what is wrong."""
    if str(folder) == "":
        raise ValueError("the folder is an empty text: give the folder to write the copy to")
    folder = Path(folder)
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise ValueError(f"{folder} is not a folder")
    if folder.exists() and any(folder.iterdir()):
        raise ValueError(f"{folder} is not empty")
    parent = folder.absolute().parent
    if not parent.is_dir():
        raise ValueError(f"{parent} is not a folder")
    try:
        building = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".partial",
                                         dir=parent))
    except OSError as error:
        raise ValueError(f"cannot write in {parent} ({error.strerror})") from None
    try:
        write_student_copy(building, ids)
        mask = os.umask(0)
        os.umask(mask)
        building.chmod(0o777 & ~mask)
        os.rename(building, folder)   # over an empty folder, or where there is none
    except OSError as error:
        shutil.rmtree(building, ignore_errors=True)
        raise ValueError(f"cannot write the copy to {folder} ({error.strerror or error}); "
                         "nothing was left there") from None
    except BaseException:
        shutil.rmtree(building, ignore_errors=True)
        raise


def _seconds(text):
    """--call-seconds: a number of seconds > 0 and <= 3600 (argparse's type)."""
    try:
        seconds = float(text)
    except ValueError:
        seconds = float("nan")
    if not 0 < seconds <= 3600:
        raise argparse.ArgumentTypeError(f"must be a number > 0 and <= 3600; got {text}")
    return seconds


def as_user(uid, gid):
    """The command's start that runs a program as the user (uid, gid), in no other group."""
    return ["setpriv", f"--reuid={uid}", f"--regid={gid}", "--clear-groups", "--"]


# Run as the user of --as-user by its --python (-I -S): the first needed path (a folder walked
# through) it cannot read, and the first forbidden one it can, as JSON; the paths on stdin.
PROBE = """
import json, os, sys
def unreadable(path):
    if not os.access(path, os.R_OK | (os.X_OK if os.path.isdir(path) else 0)):
        return path
    for folder, folders, files in os.walk(path):
        for name in folders + files:
            entry = os.path.join(folder, name)
            if not os.access(entry, os.R_OK | (os.X_OK if name in folders else 0)):
                return entry
    return None
paths = json.load(sys.stdin)
print(json.dumps([next(filter(None, map(unreadable, paths["needed"])), None),
                  next((p for p in paths["forbidden"] if os.access(p, os.R_OK)), None)]))
"""


def _user_problem(user, python, root=ROOT):
    """Why the graded code cannot run as `user` with `python` (a str), or None: no such user,
    not root, no setpriv; or, asked of `user` itself (PROBE), it may read the hidden tests or
    the reference's modules of the tree at `root`, or it cannot run `python` or read a
    third-party file the sandbox links to."""
    import json
    import pwd
    try:
        entry = pwd.getpwnam(user)
    except KeyError:
        return f"--as-user {user}: no such user"
    if os.geteuid() != 0:
        return "--as-user needs root (to start the graded code as another user)"
    if shutil.which("setpriv") is None:
        return "--as-user needs setpriv (util-linux), which is not on PATH"
    root = Path(root)
    forbidden = {str(root / name): "the hidden tests" for name in HIDDEN}
    forbidden.update({str(root / (name + ".py")): "the reference's modules" for name in MODULES})
    paths = {"needed": [str(path) for path in third_party_files()], "forbidden": list(forbidden)}
    try:
        probe = subprocess.run([*as_user(entry.pw_uid, entry.pw_gid), python, "-I", "-S", "-c",
                                PROBE], input=json.dumps(paths), capture_output=True, text=True,
                               cwd="/", env={"PATH": os.environ.get("PATH", "/usr/bin:/bin")},
                               timeout=STARTUP_SECONDS)
        cannot, can = json.loads(probe.stdout)
    except subprocess.TimeoutExpired:
        return f"--as-user {user}: {python} did not answer in {STARTUP_SECONDS} s"
    except ValueError:   # it did not run: no such file, or one that user may not run
        return (f"--as-user {user} cannot run {python} (--python: give a Python of this one's "
                f"version that {user} may run)")
    if can:
        return (f"--as-user {user} can read {can} ({forbidden[can]}): run the check from a "
                f"folder {user} cannot enter")
    if cannot:
        return f"--as-user {user} cannot read {cannot} (the sandbox needs it)"
    return None


def still_cut(repo):
    """The ids of the exercises whose regions are still cut out in the copy at `repo`."""
    cut = set()
    for name in MODULES:
        path = Path(repo, name + ".py")
        if path.is_file():
            cut |= set(re.findall(r'NotImplementedError\("exercise ([\w-]+): see EXERCISES.md"\)',
                                  path.read_text(encoding="utf-8")))
    return cut


# ------------------------------------------------------------------ the sandbox
# The graded modules never run in the checks' process. run_checks writes a scratch folder (see
# `sandbox_folder`) and starts the checks' pytest with this module as a plugin (-p exercises);
# the plugin replaces each function that holds a solution region (`region_functions`) in this
# tree's modules by a stub that runs the graded copy's function in the sandbox process
# (tests/sandbox.py, `python -I -S`: no site, no .pth, no PYTHON* variables) and returns the
# values sent back. Everything else of the checks, their verdicts included, runs here on this
# tree's code. Nothing outlives a check and nothing is shared between checks: each run_checks
# has a new scratch folder, 0700 (and with --as-user that user's alone, never world-readable),
# and the checks' process, a child subreaper, kills every process the graded code started when
# the checks end (`Sandbox.stop`). With --as-user, `_user_problem` first asks that user itself
# whether it can read what the sandbox needs and cannot read the hidden tests or the reference.
SANDBOX_VARIABLE = "AILRS_EXERCISE_SANDBOX"   # set by run_checks: the scratch folder (JSON)
CALL_SECONDS = 60                              # one call of graded code, at most
STARTUP_SECONDS = 120                          # the sandbox's Python, numpy and pymunk, at most
STARTING, IMPORTING = "the sandbox's Python and packages to start", "the copy's modules to import"
MODULE_BYTES = 4 << 20                         # a graded module's size, at most
STOP_SECONDS = 5                               # the sandbox's processes' end, at most
PR_SET_CHILD_SUBREAPER = 36                    # prctl's option (linux/prctl.h)
THIRD_PARTY = ("numpy", "pymunk")              # what the graded modules may import


# The functions that hold a solution region in the reference (a student's copy has no
# markers left to find them by); test_exercises checks this list against region_functions.
GRADED_FUNCTIONS = (
    ("ailrs", "RunningStat._combine"), ("ailrs", "RunningStat.push_batch"),
    ("ailrs", "least_squares_loss"), ("ailrs", "Discriminator._loss_and_grad"),
    ("ailrs", "top_directions"), ("ailrs", "sigma_of_kept"), ("ailrs", "ars_update"),
    ("ailrs", "dagger"), ("lidar", "Lidar.scan_reference"))


def region_functions(root=ROOT):
    """[(module, qualified name)] of the functions that hold a solution region."""
    import ast
    found = []
    for name in MODULES:
        text = Path(root, name + ".py").read_text(encoding="utf-8")
        lines = [first + 1 for _, first, _ in regions(text)]

        def visit(node, prefix):
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.ClassDef)):
                    qualname = prefix + child.name
                    inner = [line for line in lines if child.lineno <= line <= child.end_lineno]
                    if inner and isinstance(child, ast.FunctionDef):
                        if (name, qualname) not in found:
                            found.append((name, qualname))
                    elif inner:
                        visit(child, qualname + ".")
        visit(ast.parse(text), "")
    return found


def read_module(path, limit=MODULE_BYTES):
    """The bytes of a graded module (or of another file of the copy's: its ANSWERS), read
    through no link (O_NOFOLLOW) from a regular file that has no other name and at most `limit`
    bytes; ValueError naming what is wrong."""
    try:
        # O_NONBLOCK: a fifo in a module's place must not hang the open
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError as error:
        if Path(path).is_symlink():
            raise ValueError(f"{path} is a link: a copy's modules are files of its own") from None
        raise ValueError(f"{path} cannot be read ({error.strerror})") from None
    try:
        info = os.fstat(fd)
        import stat
        if not stat.S_ISREG(info.st_mode):
            raise ValueError(f"{path} is not a regular file")
        if info.st_nlink != 1:
            raise ValueError(f"{path} has {info.st_nlink} names (a hard link): a copy's modules "
                             "are files of its own")
        if info.st_size > limit:
            raise ValueError(f"{path} is {info.st_size} bytes (at most {limit})")
        data = os.read(fd, limit + 1)
        while len(data) < info.st_size:
            chunk = os.read(fd, limit + 1 - len(data))
            if not chunk:
                break
            data += chunk
        return data
    finally:
        os.close(fd)


def third_party_files():
    """The top-level files and folders of THIRD_PARTY and what they require (installed
    distributions), as absolute paths: the sandbox's third-party packages."""
    from importlib import metadata
    names, seen, paths = list(THIRD_PARTY), set(), []
    while names:
        name = names.pop().lower().replace("_", "-")
        if name in seen:
            continue
        seen.add(name)
        try:
            distribution = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue
        for requirement in distribution.requires or []:
            if "extra ==" not in requirement:
                names.append(re.match(r"[A-Za-z0-9._-]+", requirement)[0])
        tops = dict.fromkeys(str(file).replace("\\", "/").split("/")[0]
                             for file in distribution.files or [])
        for top in tops:   # (each top-level name once: a distribution lists thousands of files)
            if top in ("..", "__pycache__") or top.endswith((".dist-info", ".pth")):
                continue
            path = Path(distribution.locate_file(top))
            if path not in paths and path.exists():
                paths.append(path)
    import importlib.util
    for name in THIRD_PARTY:   # a distribution installed without its list of files
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.submodule_search_locations:
            path = Path(list(spec.submodule_search_locations)[0])
            if path not in paths:
                paths.append(path)
    return paths


def sandbox_folder(repo, scratch, owner=None):
    """Write the sandbox's folders in `scratch` (graded/: the copy's four modules, by content;
    helpers/: the toy env; site/: links to the third-party packages alone) and return them.
    The tree is private: its folders 0700 and its files 0600, `owner`'s ((uid, gid): the user
    the graded code runs as) when given, this user's otherwise (the links' targets untouched)."""
    folders = {key: scratch / key for key in ("graded", "helpers", "site")}
    for folder in folders.values():
        folder.mkdir()
    for name in MODULES:
        (folders["graded"] / (name + ".py")).write_bytes(read_module(Path(repo, name + ".py")))
    shutil.copy(ROOT / "tests" / "toy_env.py", folders["helpers"] / "toy_env.py")
    for path in third_party_files():
        (folders["site"] / path.name).symlink_to(path)
    shutil.copy(ROOT / "tests" / "sandbox.py", scratch / "sandbox.py")
    (scratch / "sandbox.log").touch()
    for folder, subfolders, files in os.walk(scratch):   # (into no link)
        for path in [Path(folder)] + [Path(folder, name) for name in subfolders + files]:
            if owner is not None:
                os.chown(path, *owner, follow_symlinks=False)
            if not path.is_symlink():
                path.chmod(0o700 if path.is_dir() else 0o600)
    return {key: str(folder) for key, folder in folders.items()} | {
        "harness": str(scratch / "sandbox.py"), "log": str(scratch / "sandbox.log")}


def become_subreaper():
    """Make this process (the checks') a child subreaper, True if it is one (Linux): every
    orphan among its descendants becomes its child, not init's, however it left the sandbox's
    process group (os.setsid) or lost its parent (a double fork), so that `Sandbox.stop` finds
    each of them among this process's children. (Never the suite's own process, which runs
    other checks beside: only the checks' pytest, where the plugin installs the sandbox.)"""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes
    libc = ctypes.CDLL(None, use_errno=True)
    return libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0


def _children():
    """The pids of this process's children: the processes whose /proc/PID/stat names it as
    their parent (its fourth field, after the command's name in parentheses)."""
    me, found = os.getpid(), []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat", "rb") as stat:
                    fields = stat.read().rsplit(b")", 1)[1].split()
            except (OSError, IndexError):   # it ended meanwhile
                continue
            if int(fields[1]) == me:
                found.append(int(name))
    return found


class GradedCodeError(RuntimeError):
    """The graded code could not be run: it timed out, died, or sent what is not a value."""


class Sandbox:
    """The graded modules' process (a process group of its own), started as the checks begin
    and again after a call that failed. A call runs at most folders["seconds"]; a function that
    ran over twice is not run again, and modules that take longer than that to import (after
    the sandbox's Python, numpy and pymunk have) not at all. With `reaper` (this process is a
    child subreaper, see `become_subreaper`) `stop` also ends every child of this process:
    whatever the graded code started, in its group or not."""

    def __init__(self, folders, reaper=False):
        self.folders, self.process, self.foreign, self.reaper = folders, None, None, reaper
        self.seconds = folders.get("seconds", CALL_SECONDS)
        self.over, self.broken, self.ready = {}, None, False

    def launch(self):
        """Start the process, which imports the graded modules meanwhile (while pytest collects
        the checks); `start` waits for it."""
        f = self.folders
        log = open(f["log"], "ab")
        # another user's process: it cannot read the instructor's files
        start = as_user(*f["user"]) if "user" in f else []
        self.process = subprocess.Popen(
            [*start, f["python"], "-I", "-S", "-B", f["harness"], f["graded"], f["helpers"],
             f["site"]],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, cwd=f["graded"],
            start_new_session=True,
            env={"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "OMP_NUM_THREADS": "1",
                 "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})
        log.close()
        self.ready = False

    def start(self):
        """Wait until the launched process says it is ready: its Python and packages within
        STARTUP_SECONDS (a loaded machine's time, not the copy's), then the graded modules'
        import within `seconds`."""
        import sandbox as codec
        if self.process is None:
            self.launch()
        fd = self.process.stdout.fileno()
        try:   # the harness says so once numpy and pymunk, then the graded modules, are imported
            codec.read_frame(fd, self._waiter(time.monotonic() + STARTUP_SECONDS, STARTING,
                                              STARTUP_SECONDS))
            codec.read_frame(fd, self._waiter(time.monotonic() + self.seconds, IMPORTING))
        except (OSError, EOFError, ValueError) as error:
            self.stop()
            raise GradedCodeError(f"the sandbox did not start: {error}") from None
        self.ready = True

    def _waiter(self, deadline, what, seconds=None):
        import select
        seconds = self.seconds if seconds is None else seconds

        def wait():
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.process.stdout.fileno()], [], [], left)[0]:
                self.stop()
                if what in (STARTING, IMPORTING):
                    self.broken = f"{what} took over {seconds:g} s"
                else:
                    self.over[what] = self.over.get(what, 0) + 1
                raise GradedCodeError(f"{what} ran over {seconds:g} s")
        return wait

    def stop(self):
        """Kill the process and its group; as the reaper, then every child of this process
        (SIGKILL, reaped) until none is left, for at most STOP_SECONDS in all."""
        deadline = time.monotonic() + STOP_SECONDS
        if self.process is not None:
            try:
                os.killpg(self.process.pid, signal.SIGKILL)   # and what it started
            except (ProcessLookupError, PermissionError):
                self.process.kill()
            try:
                self.process.wait(timeout=STOP_SECONDS)
            except subprocess.TimeoutExpired:   # (reaped below, as a child like any other)
                pass
            self.process, self.ready = None, False
        # A process the graded code started in a session of its own (setsid) or whose parent
        # died (a double fork) is out of the group: orphaned, it became this process's child.
        # (So would a check's own child be, were one left running when a call fails.)
        while self.reaper and time.monotonic() < deadline:
            children = _children()
            if not children:
                break
            for pid in children:
                try:
                    os.kill(pid, signal.SIGKILL)
                except OSError:
                    pass
            for pid in children:
                try:
                    os.waitpid(pid, os.WNOHANG)
                except ChildProcessError:
                    pass
            time.sleep(0.005)

    def call(self, module, qualname, args, kwargs):
        import sandbox as codec
        where = f"{module}.{qualname}"
        if self.broken:
            raise GradedCodeError(self.broken)
        if self.over.get(where, 0) >= 2:
            raise GradedCodeError(f"{where} ran over {self.seconds:g} s twice: not run again")
        if self.process is not None and self.process.poll() is not None:
            self.stop()   # it ended (a call that failed): a fresh one
        if not self.ready:
            self.start()
        out, back = self.process.stdin.fileno(), self.process.stdout.fileno()
        wait = self._waiter(time.monotonic() + self.seconds, where)

        encode = codec.Encoder(callbacks=True, scenes=SCENES)
        try:
            request = {"call": [module, qualname], "args": encode(tuple(args)),
                       "kwargs": encode(dict(kwargs)), "outputs": OUTPUTS.get(where, ())}
            codec.write_frame(out, request, encode.arrays)
            while True:
                meta, arrays = codec.read_frame(back, wait)
                if "callback" not in meta:
                    break
                args = codec.Decoder(arrays, _class_here)(meta["args"])
                try:   # the check's own function (an oracle, say), run here
                    result, answer = encode.callbacks[meta["callback"]](*args), None
                except Exception as error:
                    answer = {"raised": [type(error).__name__, str(error)]}
                reply = codec.Encoder()
                codec.write_frame(out, answer or {"result": reply(result)}, reply.arrays)
        except (OSError, EOFError, ValueError, KeyError, TypeError) as error:
            self.stop()
            raise GradedCodeError(f"{module}.{qualname}: {error}") from None
        if "foreign" in meta:
            self.foreign = tuple(meta["foreign"])
            raise GradedCodeError(_guard_message([self.foreign]))
        if "raised" in meta:
            import builtins
            name, message = meta["raised"]
            kind = getattr(builtins, name, None)
            if isinstance(kind, type) and issubclass(kind, Exception):
                raise kind(message)
            raise GradedCodeError(f"{name}: {message}")
        return self._receive(where, args, encode, meta, arrays)

    @staticmethod
    def _receive(where, args, encode, meta, arrays):
        """The result, and a method's declared outputs (OUTPUTS) set on its object, the check's
        own, which nothing else changes. An array the check sent that came back changed in
        place fails the call: no graded function may change its inputs (the exercises say so)."""
        import sandbox as codec
        if meta["changed"]:
            raise GradedCodeError(f"{where} changed an array it was given in place; it must "
                                  "leave its inputs as they were and return new arrays")
        held = {("array", i): a for i, a in enumerate(encode.arrays)}
        held.update({("object", i): o for i, o in enumerate(encode.objects)})
        decode = codec.Decoder(arrays, _class_here, held=held)
        try:
            outputs = {name: decode(meta["outputs"][name]) for name in OUTPUTS.get(where, ())}
            result = decode(meta["result"])
        except (ValueError, KeyError, TypeError, IndexError, AttributeError) as error:
            raise GradedCodeError(f"what came back is not a value: {error}") from None
        for name, value in outputs.items():
            setattr(args[0], name, value)
        return result


# What a graded method sets on its object, besides what it returns: these attributes alone come
# back from the sandbox onto the check's object.
OUTPUTS = {"ailrs.RunningStat._combine": ("count", "mean", "m2"),
           "ailrs.RunningStat.push_batch": ("count", "mean", "m2")}
# The highway scenes a check made (`scene`), {id of the space: its recipe}: a space among a
# call's arguments travels as its recipe, and the sandbox makes the same space with the copy's
# highway.py. SCENE_WORLDS keeps each (env, space) alive, so that no id is reused meanwhile.
SCENES, SCENE_WORLDS = {}, []


def scene(config, seed, actions=()):
    """(env, space): this tree's `highway.Highway(**config)` reset with `seed` and stepped by
    `actions`, its space registered so that the sandbox looks into the same one (see SCENES)."""
    import sandbox as codec
    recipe = {"config": dict(config), "seed": int(seed), "actions": [int(a) for a in actions]}
    env, space = codec.highway_scene(**recipe)
    SCENES[id(space)] = recipe
    SCENE_WORLDS.append((env, space))
    return env, space


# The classes whose objects may come back from the graded code (as their state): what the
# graded functions take and give. A name is looked up as it is written, never walked through
# attributes, so no other class (one whose clean-up deletes a file, say) is ever made here.
RETURNED_CLASSES = ("ailrs.RunningStat", "ailrs.LinearPolicy", "ailrs.Rollout",
                    "ailrs.Discriminator", "lidar.Lidar", "expert.Demonstrations",
                    "toy_env.ToyEnv", "toy_env.Discrete", "toy_env.Box", "highway.Discrete",
                    "highway.Box")


def _class_here(name):
    import importlib
    if name not in RETURNED_CLASSES:
        raise ValueError(f"no class {name!r} may come back from the graded code")
    module, _, qualname = name.partition(".")
    return getattr(importlib.import_module(module), qualname)


SANDBOX = None   # the plugin's Sandbox, in the checks' process


def install_stubs(folders, reaper=False):
    """Replace every region function of this tree's modules by a stub that calls the graded
    copy's function in the sandbox (whose `stop` ends this process's children, if `reaper`)."""
    import importlib
    global SANDBOX
    SANDBOX = Sandbox(folders, reaper)
    try:   # it imports the graded modules while pytest collects the checks
        SANDBOX.launch()
    except OSError:   # said at the first call, which starts it again
        pass
    for module_name, qualname in GRADED_FUNCTIONS:
        module = importlib.import_module(module_name)
        *owners, name = qualname.split(".")
        owner = module
        for part in owners:
            owner = getattr(owner, part)

        def stub(*args, _where=(module_name, qualname), **kwargs):
            return SANDBOX.call(*_where, args, kwargs)
        stub.__name__, stub.__qualname__ = name, qualname
        setattr(owner, name, stub)


def _guard_message(found):
    name, file = found[0]
    return f"the checks imported {name} from {file}, not from the copy"


def pytest_configure(config):
    folders = os.environ.get(SANDBOX_VARIABLE)
    if folders:
        import json
        install_stubs(json.loads(folders), reaper=become_subreaper())


def pytest_sessionfinish(session, exitstatus):
    if SANDBOX is not None:
        SANDBOX.stop()
        if SANDBOX.foreign:
            print("\nexercises guard: " + _guard_message([SANDBOX.foreign]))
            session.exitstatus = FOREIGN


# ------------------------------------------------------------------ checks
def not_a_copy(repo):
    """Why the folder `repo` is not a copy of the project to grade (a str), or None if it is
    one: no folder, a module missing or a link (or a file with other names), or this tree
    itself when it is the reference (it has the hidden tests)."""
    if str(repo) == "":
        return "--repo is empty: give the folder of a student's copy"
    repo = Path(repo)
    if not repo.is_dir():
        return f"{repo} is not a folder"
    if (ROOT / GRADING).is_file() and repo.resolve() == ROOT:
        return (f"{repo} is the reference itself (it has the hidden tests): give --repo a "
                "student's copy (python tests/exercises.py student DIR)")
    missing = [name + ".py" for name in MODULES if not (repo / (name + ".py")).exists()
               and not (repo / (name + ".py")).is_symlink()]
    if missing:
        return (f"{repo} is not a copy of the project: it has no {', '.join(missing)} (a "
                f"student's copy has {', '.join(m + '.py' for m in MODULES)} at its top)")
    for name in MODULES:
        path = repo / (name + ".py")
        if path.is_symlink():
            return f"{path} is a link: a copy's modules are files of its own"
        info = path.stat()
        if not path.is_file():
            return f"{path} is not a regular file"
        if info.st_nlink != 1:
            return (f"{path} has {info.st_nlink} names (a hard link): a copy's modules are "
                    "files of its own")
    return None


def check_nodes(exercise, root=ROOT):
    """The exercise's pytest node ids: its checks, and its hidden ones where `root` has them."""
    return exercise.checks + (exercise.hidden if (Path(root) / GRADING).is_file() else [])


def _belongs(result_node, node):
    return result_node == node or result_node.startswith(node + "[")


def run_checks(chosen, repo, verbose=False, user=None, python=None, seconds=CALL_SECONDS):
    """The checks of the exercises `chosen`, this tree's tests, on repo's modules, in one pytest
    run whose graded functions run in the sandbox (as `user`, when given): (None, {id: (passed,
    summary)}), or (the guard's message, {}) when a graded module came from outside the copy."""
    import json
    nodes = list(dict.fromkeys(node for e in chosen for node in check_nodes(e)))
    # Two scratch folders apart, new for each run and 0700 (mkdtemp): the sandbox's (the
    # graded modules; `user`'s alone, when given) and the checks' (this tree's tests and
    # modules, the hidden ones included; the instructor's).
    owner = None
    if user is not None:
        import pwd
        entry = pwd.getpwnam(user)
        owner = [entry.pw_uid, entry.pw_gid]
    with tempfile.TemporaryDirectory(prefix="ailrs-sandbox-") as sandbox, \
            tempfile.TemporaryDirectory(prefix="ailrs-check-") as checks:
        sandbox, checks = Path(sandbox), Path(checks)
        folders = sandbox_folder(repo, sandbox, owner)
        folders["python"], folders["seconds"] = python or sys.executable, seconds
        if owner is not None:
            folders["user"] = owner
        shutil.copytree(ROOT / "tests", checks / "tests",
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        (checks / "pytest.ini").write_text("[pytest]\n")
        (checks / "modules").mkdir()   # this tree's modules, the checks' own (nothing else of it)
        for name in MODULES:
            shutil.copy(ROOT / (name + ".py"), checks / "modules" / (name + ".py"))
        environment = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(checks / "modules"), str(checks / "tests")]),
            **{SANDBOX_VARIABLE: json.dumps(folders)})
        environment.pop("PYTHONSTARTUP", None)
        # No plugin of the environment's (one that reorders or reruns tests, say) joins the
        # checks; the exercises plugin is named on the command line. (It also saves the scan.)
        environment["PYTEST_DISABLE_PLUGIN_AUTOLOAD"] = "1"
        # Unless pytest's output is shown (--verbose), its tracebacks are not printed and its
        # asserts are not rewritten to explain themselves: only the outcome of each test is
        # read (an assert passes or fails alike), and formatting a failing copy's tracebacks
        # took most of its check (4 of 5 s for 32 failures), rewriting the asserts of the
        # tests' files a third of a second more.
        command = [sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider",
                   "-p", "exercises", "-c", str(checks / "pytest.ini"), "--rootdir",
                   str(checks), *([] if verbose else ["--tb=no", "--assert=plain"]), *nodes]
        result = subprocess.run(command, cwd=checks, env=environment, capture_output=True,
                                text=True, timeout=1200)
        if verbose and Path(folders["log"]).exists():
            log = Path(folders["log"]).read_text(errors="replace")
            if log.strip():
                print("the graded code's own output (stdout and stderr):\n" + log)
    if verbose:
        print(result.stdout + result.stderr)
    if result.returncode == FOREIGN:
        guard = [line for line in (result.stdout + result.stderr).splitlines()
                 if "exercises guard: " in line]
        return (guard[-1].split("exercises guard: ", 1)[1].strip(" !") if guard
                else "a module came from outside the copy"), {}
    outcomes = re.findall(r"^(PASSED|FAILED|ERROR) (\S+)", result.stdout, flags=re.M)
    last = (result.stdout.strip().splitlines() or ["(no output)"])[-1].strip("= ")
    report = {}
    for exercise in chosen:
        mine = [outcome for outcome, node in outcomes
                if any(_belongs(node, n) for n in check_nodes(exercise))]
        passed, failed = mine.count("PASSED"), len(mine) - mine.count("PASSED")
        if not mine:   # nothing ran: an error while collecting (a copy that does not import)
            report[exercise.id] = (False, last)
        else:
            report[exercise.id] = (failed == 0 and result.returncode in (0, 1),
                                   f"{failed} failed, {passed} passed" if failed
                                   else f"{passed} passed")
    return None, report


def main(argv=None):
    parser = argparse.ArgumentParser(prog="tests/exercises.py", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("list", help="one line an exercise")
    student = commands.add_parser("student", help="write a student's copy")
    student.add_argument("folder")
    student.add_argument("ids", nargs="*", help="the implement-exercises to cut out (all)")
    check = commands.add_parser("check", help="run exercises' checks (one pytest run)")
    check.add_argument("ids", nargs="+", metavar="ID")
    check.add_argument("--repo", default=str(ROOT), help="the copy to check (this project)")
    check.add_argument("--verbose", action="store_true", help="show pytest's output")
    check.add_argument("--as-user", metavar="USER", help="run the graded code as USER (needs "
                       "root): it cannot read what USER may not")
    check.add_argument("--call-seconds", type=_seconds, default=CALL_SECONDS, metavar="S",
                       help=f"the most one call of the graded code may take ({CALL_SECONDS})")
    check.add_argument("--python", metavar="PATH", help="the graded code's Python (this one): "
                       "with --as-user, one that USER may run, of this Python's version")
    commands.add_parser("sheet", help="print the student sheet (the handout without its key)")
    commands.add_parser("key", help="print the instructor's key (answers, figures, commands)")
    args = parser.parse_args(argv)
    if args.command == "list":
        for e in EXERCISES:
            print(f"{e.id:18s} {e.kind:10s} {e.title}")
        return 0
    if args.command in ("sheet", "key"):
        sheet, key = handout((ROOT / "EXERCISES.md").read_text(encoding="utf-8"))
        if args.command == "key" and not key.strip():
            parser.exit(2, "tests/exercises.py: error: this copy's EXERCISES.md has no key (a "
                           "student's copy has the sheet alone)\n")
        text = sheet if args.command == "sheet" else key
        encoding = getattr(sys.stdout, "encoding", None) or "utf-8"
        try:
            text.encode(encoding)
        except (UnicodeEncodeError, LookupError):
            parser.exit(2, f"tests/exercises.py: error: the {args.command} has characters (the "
                           f"paper's symbols) that this output's encoding, {encoding}, cannot "
                           "show; run with PYTHONIOENCODING=utf-8\n")
        print(text, end="")
        return 0
    if args.command == "student":
        implement = [e.id for e in EXERCISES if e.kind == "implement"]
        ids = args.ids or implement
        try:
            make_student_copy(args.folder, ids)
        except ValueError as error:
            parser.exit(2, f"tests/exercises.py: error: {error}\n")
        print(f"wrote a student's copy of the project to {args.folder}, without the solutions "
              f"of {', '.join(ids)}")
        return 0
    unknown = [i for i in args.ids if i not in BY_ID]
    if unknown:
        parser.exit(2, f"tests/exercises.py: error: no exercise {unknown[0]!r}; see: python "
                       "tests/exercises.py list\n")
    problem = not_a_copy(args.repo)
    if problem:
        parser.exit(2, f"tests/exercises.py: error: {problem}\n")
    chosen = [BY_ID[i] for i in dict.fromkeys(args.ids)]
    cut = still_cut(args.repo)
    for exercise in chosen:
        waiting = [i for i in exercise.needs if i in cut]
        if exercise.kind == "experiment" and waiting:
            print(f"exercise {exercise.id}: note: its runs need {', '.join(waiting)} written "
                  "first (still cut in this copy)", file=sys.stderr)
    if args.as_user is not None:
        problem = _user_problem(args.as_user, args.python or sys.executable)
        if problem:
            parser.exit(2, f"tests/exercises.py: error: {problem}\n")
    try:
        foreign, report = run_checks(chosen, args.repo, args.verbose, user=args.as_user,
                                     python=args.python, seconds=args.call_seconds)
    except ValueError as error:   # a module that changed into a link while it was copied
        parser.exit(2, f"tests/exercises.py: error: {error}\n")
    if foreign:
        parser.exit(2, f"tests/exercises.py: error: {foreign} in {args.repo}: nothing was "
                       "graded\n")
    figures = key_figures()
    answers, unreadable = read_answers(args.repo) if any(e.numbers for e in chosen) else ({}, None)
    for exercise in chosen:
        passed, summary = report[exercise.id]
        scope = ("; the grader also runs hidden checks"
                 if exercise.hidden and not (ROOT / GRADING).is_file() else "")
        if exercise.numbers and exercise.id in figures:   # the instructor's check: the numbers
            right, said = (False, unreadable) if unreadable else grade_numbers(
                exercise, answers, figures[exercise.id])
            passed, summary = passed and right, f"{summary}; {said}"
            report[exercise.id] = (passed, summary)
        elif exercise.numbers:
            scope += f"; the grader compares {ANSWERS}'s numbers with its figures"
        if passed:
            print(f"exercise {exercise.id}: the checks pass ({summary}{scope})")
        else:
            print(f"exercise {exercise.id}: the checks fail ({summary}); hint: "
                  f"{exercise.hint or '-'}; details: python tests/exercises.py check "
                  f"{exercise.id} --repo {args.repo} --verbose", file=sys.stderr)
        if exercise.words and figures:
            for question in exercise.words:
                print(f"  for the instructor to read: {question}")
    return 0 if all(passed for passed, _ in report.values()) else 1


def run(argv=None):
    """main, with an output that cannot be written (a full disk, a closed pipe) said in one
    line, exit 2, not a traceback."""
    try:
        code = main(argv)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # no second error
        return 2
    except OSError as error:
        if error.filename is not None:
            raise
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass
        print(f"tests/exercises.py: error: cannot write the output ({error.strerror})",
              file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(run())
