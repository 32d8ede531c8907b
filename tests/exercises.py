"""The classroom exercises of EXERCISES.md: list them, write a student's copy, check one.

    python tests/exercises.py list                      # one line an exercise: id, kind, title
    python tests/exercises.py student DIR [ID ...]      # a copy of the project in DIR with the
                                                        # solutions of these (all) cut out
    python tests/exercises.py check ID [--repo DIR]     # run the exercise's checks on DIR (by
                                                        # default this project); exit 0 if they
                                                        # pass, else 1 with a one-line hint

In the reference code each implement-exercise's solution lies between the comment lines
``### BEGIN SOLUTION <id>`` and ``### END SOLUTION <id>`` (nbgrader's convention, with an id);
a student's copy has each such region replaced by
``raise NotImplementedError("exercise <id>: see EXERCISES.md")`` at the region's indentation,
signatures and docstrings kept. The checks are this project's own tests (copied, so a student
cannot weaken them), run against the copy's modules. Standard library only.
"""

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SKIP = {".git", ".venv", ".venv-ci", "runs", "__pycache__", ".pytest_cache", "build"}
BEGIN = re.compile(r"^(?P<indent>\s*)### BEGIN SOLUTION (?P<id>[\w-]+)\s*$")
END = re.compile(r"^\s*### END SOLUTION (?P<id>[\w-]+)\s*$")


@dataclass
class Exercise:
    id: str
    kind: str                  # "implement" (a region to re-write) or "experiment" (a switch)
    title: str
    checks: list = field(default_factory=list)   # pytest node ids, relative to the project
    hint: str = ""


def _ailrs(*names):
    return [f"tests/test_ailrs.py::{name}" for name in names]


EXERCISES = [   # in the order of EXERCISES.md: from reading the code to research
    Exercise("running-stat", "implement", "mu and Sigma of every state seen, by Welford and Chan",
             _ailrs("test_running_stat_matches_numpy_in_pieces_and_merged",
                    "test_near_zero_variance_coordinate_normalises_to_zero",
                    "test_running_stat_empty_and_bad_input"),
             "combine counts, means and M2 with Chan et al.'s formula; compare with np.var"),
    Exercise("lidar-scan", "implement", "a LIDAR scan from Space.segment_query_first, a query a ray",
             ["tests/test_lidar.py::test_ray_straight_at_a_box_face[scan_reference]",
              "tests/test_lidar.py::test_oblique_ray_hits_face_at_distance_over_cos",
              "tests/test_lidar.py::test_ray_k_points_at_heading_plus_2pi_k_over_n[scan_reference]",
              "tests/test_lidar.py::test_miss_reads_max_range[scan_reference]",
              "tests/test_lidar.py::test_the_carrying_car_is_never_seen[scan_reference]",
              "tests/test_lidar.py::test_random_boxes_against_the_slab_method[scan_reference]",
              "tests/test_lidar.py::test_fast_scan_equals_public_pymunk_api"],
             "one segment_query_first from the sensor to each of ray_ends(); a hit reads "
             "alpha * max_range, a miss max_range"),
    Exercise("ars-update", "implement", "the ARS step of theta: top-K, sigma_R, alpha / (N sigma_R)",
             _ailrs("test_ars_update_hand_computed_with_tie_broken_by_index",
                    "test_ars_update_k_equals_n_all_directions",
                    "test_ars_update_zero_sigma_returns_unchanged_copy",
                    "test_ars_update_against_a_plain_loop_reference", "test_ars_update_bad_input"),
             "keep exactly K by max(r+, r-), ties to the lower index; sigma_R over the 2K kept "
             "returns; divide by N sigma_R, as Algorithm 1 does"),
    Exercise("ls-discriminator", "implement", "the least-squares loss and its gradient, by hand",
             _ailrs("test_discriminator_gradient_matches_finite_differences",
                    "test_loss_derivative_in_the_logits_matches_finite_differences",
                    "test_discriminator_loss_is_least_squares",
                    "test_discriminator_separates_state_action_pairs"),
             "dL/dz = dL/dD * D(1 - D), with the 1/m of each mean; then scatter it to each "
             "pair's own action's row"),
    Exercise("rollout-reward", "experiment", "a rollout's reward as the paper's mean, not a sum",
             _ailrs("test_rollout_reward_mean_is_the_papers_expectation",
                    "test_reward_is_the_sum_over_steps")),
    Exercise("gail-loss", "experiment", "GAIL's cross-entropy loss instead of least squares",
             _ailrs("test_discriminator_gradient_matches_finite_differences",
                    "test_cross_entropy_loss_by_hand")),
    Exercise("lidar-rays", "experiment", "how many LIDAR rays: 16, 32, 360",
             ["tests/test_lidar.py::test_360_rays_work",
              "tests/test_expert.py::test_keeps_right_only_when_it_can_see_far_enough"]),
    Exercise("bc-flips", "experiment", "does BC flip decisions? action switches per episode",
             ["tests/test_cli.py::test_lane_changes_are_normalised_by_the_experts"]),
    Exercise("dagger", "implement", "DAgger with the expert as the oracle",
             ["tests/test_bc.py::test_dagger_against_a_plain_reference",
              "tests/test_bc.py::test_dagger_agrees_with_the_expert_on_its_own_states"],
             "each round: fit BC on everything so far, run it on the round's seeds, label what "
             "it visited with the oracle, add it"),
    Exercise("oracle-reward", "experiment", "a weak reward or a starved search? the oracle reward",
             _ailrs("test_oracle_reward_counts_the_experts_actions")),
    Exercise("search-budget", "experiment", "N, K and the step: what the search needs to climb",
             _ailrs("test_train_imitates_the_expert", "test_workers_give_the_same_result")),
    Exercise("gymnasium", "experiment", "AILRS on a gymnasium classic-control environment",
             _ailrs("test_train_imitates_the_expert", "test_demos_as_an_object")),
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


def project_files(root=ROOT):
    """Every file of the project (relative paths), without caches, virtual envs and runs."""
    files = []
    for folder, subfolders, names in os.walk(root):
        subfolders[:] = sorted(d for d in subfolders
                               if d not in SKIP and not d.startswith(".venv")
                               and not d.endswith(".egg-info"))
        for name in sorted(names):
            if not name.endswith((".pyc", ".npz")):
                files.append(Path(folder, name).relative_to(root))
    return files


def write_student_copy(folder, ids, replacement=None, root=ROOT):
    """Copy the project into `folder` with the regions of `ids` blanked (see `blank`)."""
    folder = Path(folder)
    unknown = sorted(set(ids) - {e.id for e in EXERCISES if e.kind == "implement"})
    if unknown:
        raise ValueError(f"no implement-exercise {unknown}; see: python tests/exercises.py list")
    for relative in project_files(root):
        target = folder / relative
        target.parent.mkdir(parents=True, exist_ok=True)
        source = Path(root, relative)
        if source.suffix == ".py":
            target.write_text(blank(source.read_text(encoding="utf-8"), set(ids), replacement),
                              encoding="utf-8")
        else:
            shutil.copy2(source, target)
    return folder


# ------------------------------------------------------------------ checks
def run_checks(exercise, repo, verbose=False):
    """(passed, summary line): the exercise's checks, this project's tests, on repo's modules."""
    with tempfile.TemporaryDirectory(prefix="ailrs-check-") as scratch:
        scratch = Path(scratch)
        shutil.copytree(ROOT / "tests", scratch / "tests",
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        (scratch / "pytest.ini").write_text("[pytest]\n")
        environment = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(Path(repo).resolve()), str(scratch / "tests")]))
        command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                   "-c", str(scratch / "pytest.ini"), "--rootdir", str(scratch),
                   *exercise.checks]
        result = subprocess.run(command, cwd=scratch, env=environment, capture_output=True,
                                text=True)
    if verbose:
        print(result.stdout + result.stderr)
    last = (result.stdout.strip().splitlines() or ["(no output)"])[-1]
    return result.returncode == 0, last.strip("= ")


def main(argv=None):
    parser = argparse.ArgumentParser(prog="tests/exercises.py", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("list", help="one line an exercise")
    student = commands.add_parser("student", help="write a student's copy")
    student.add_argument("folder")
    student.add_argument("ids", nargs="*", help="the implement-exercises to cut out (all)")
    check = commands.add_parser("check", help="run an exercise's checks")
    check.add_argument("id")
    check.add_argument("--repo", default=str(ROOT), help="the copy to check (this project)")
    check.add_argument("--verbose", action="store_true", help="show pytest's output")
    args = parser.parse_args(argv)
    if args.command == "list":
        for e in EXERCISES:
            print(f"{e.id:18s} {e.kind:10s} {e.title}")
        return 0
    if args.command == "student":
        implement = [e.id for e in EXERCISES if e.kind == "implement"]
        ids = args.ids or implement
        if Path(args.folder).exists() and any(Path(args.folder).iterdir()):
            parser.exit(2, f"tests/exercises.py: error: {args.folder} is not empty\n")
        try:
            write_student_copy(args.folder, ids)
        except ValueError as error:
            parser.exit(2, f"tests/exercises.py: error: {error}\n")
        print(f"wrote a student's copy of the project to {args.folder}, without the solutions "
              f"of {', '.join(ids)}")
        return 0
    if args.id not in BY_ID:
        parser.exit(2, f"tests/exercises.py: error: no exercise {args.id!r}; see: python "
                       "tests/exercises.py list\n")
    exercise = BY_ID[args.id]
    passed, summary = run_checks(exercise, args.repo, args.verbose)
    if passed:
        print(f"exercise {exercise.id}: the checks pass ({summary})")
        return 0
    print(f"exercise {exercise.id}: the checks fail ({summary}); hint: {exercise.hint or '-'}; "
          f"details: python tests/exercises.py check {exercise.id} --repo {args.repo} "
          "--verbose", file=sys.stderr)
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
