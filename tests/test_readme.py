"""The README agrees with the code: the departures from the paper, the Algorithm 1 line → code
table, the sample output's shape, the stated defaults and flags, and the figures it states twice
(figures from runs of minutes are kept by the command quoted beside them instead). It fits a
screen before it needs scrolling, and reads whole without the blocks it marks as EXERCISES.md
marks its key (the results that answer an exercise). A student's copy has this file but not
those blocks: what they say is checked by the hidden tests/test_exercises.py."""

import ast
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import ailrs

ROOT = Path(__file__).resolve().parent.parent
MARK = "Departure from the paper:"
MODULES = ("ailrs.py", "highway.py", "lidar.py", "expert.py")
# A student's copy (tests/exercises.py student) has no hidden tests, and its README lacks the
# blocks that answer an exercise: a check of what is missing there is skipped, not failed.
STUDENT_COPY = not (ROOT / "tests" / "test_grading.py").exists()


def in_the_key(what):
    """Skip in a student's copy, where `what` was left out with the README's key blocks."""
    if STUDENT_COPY:
        pytest.skip(f"a student's copy: {what} is in the README's key, left out here")


def readme_section(title):
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    if f"### {title}\n" not in text:
        in_the_key(f"the section {title!r}")
    start = text.index(f"### {title}\n")
    end = text.find("\n#", start + 1)
    return text[start:end if end >= 0 else None]


def symbol_span(module, name):
    """(first, last) line of a top-level def, class or assignment in `module`, counting the
    block of comment lines right above it."""
    source = (ROOT / module).read_text(encoding="utf-8")
    lines = source.splitlines()
    for node in ast.parse(source).body:
        names = []
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names = [node.name]
        elif isinstance(node, ast.Assign):
            names = [t.id for t in node.targets if isinstance(t, ast.Name)]
        if name in names:
            first = node.lineno
            while first > 1 and lines[first - 2].lstrip().startswith("#"):
                first -= 1
            return first, node.end_lineno
    raise AssertionError(f"{module} has no top-level {name}")


def marks():
    """[(module, line)] of every departure mark in the project's modules."""
    found = []
    for module in MODULES:
        for number, line in enumerate((ROOT / module).read_text(encoding="utf-8").splitlines(), 1):
            if MARK in line:
                found.append((module, number))
    return found


def test_every_listed_departure_is_marked_where_the_readme_says_and_nowhere_else():
    items = re.findall(r"^\d+\. \*\*(.+?)\*\*.*?\(`(\w+)\.(\w+)`\)",
                       readme_section("Departures from the paper"), flags=re.M | re.S)
    assert len(items) >= 6, items
    expected = {}
    for _, module, name in items:
        expected[(module + ".py", name)] = expected.get((module + ".py", name), 0) + 1
    all_marks = marks()
    placed = 0
    for (module, name), count in expected.items():
        first, last = symbol_span(module, name)
        inside = [line for m, line in all_marks if m == module and first <= line <= last]
        assert len(inside) == count, (module, name, inside, count)
        placed += count
    assert placed == len(all_marks) == len(items), (placed, all_marks)


def test_algorithm_1_table_quotes_code_that_is_in_ailrs():
    table = readme_section("Algorithm 1, line by line")
    rows = [row for row in table.splitlines() if row.startswith("| ") and "---" not in row][1:]
    assert len(rows) >= 9
    source = (ROOT / "ailrs.py").read_text(encoding="utf-8")
    for row in rows:
        code_cell = row.split(" | ")[-1]
        snippets = re.findall(r"`([^`]+)`", code_cell)
        assert snippets, row
        for snippet in snippets:
            assert snippet in source, snippet


# ------------------------------------------------------------------ the figures, kept in step
NUMBER = re.compile(r"[-+]?\d[\d,]*(?:\.\d+)?")
SAMPLE_RUN = "`python ailrs.py --iters 200 --out /tmp/r1` printed"
# A run of seconds that prints every kind of line the sample shows (its expert changes lanes,
# so no "n/a"; its second iteration evaluates theta_t).
TINY = ["--iters", "2", "--eval-every", "2", "--curve-episodes", "2", "--workers", "1",
        "--n-directions", "2", "--top-k", "1", "--demo-episodes", "2", "--eval-episodes", "2",
        "--episode-seconds", "20", "--bc-steps", "50"]


def readme():
    return (ROOT / "README.md").read_text(encoding="utf-8")


def block_after(marker, name="README.md"):
    """The first fenced block after `marker` in the README (or in the document `name`), as lines."""
    text = (ROOT / name).read_text(encoding="utf-8")
    if marker not in text:
        in_the_key(f"the block after {marker!r}")
    start = text.index("```", text.index(marker))
    start = text.index("\n", start) + 1
    return text[start:text.index("\n```", start)].splitlines()


def shape(line):
    """A printed line with its numbers (and bars) and a claim's verdict blanked, spacing
    collapsed."""
    line = re.sub(r"\b(supported|contradicted|undecided)\b", "(verdict)", line)
    return " ".join(re.sub(r"#+", "#", NUMBER.sub("#", line)).split())


def markdown_rows(lines):
    """[[cells]] of the first markdown table in `lines`, its header first."""
    rows = []
    for line in lines:
        if line.startswith("| "):
            if "---" not in line:
                rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif rows:
            break
    return rows


def table(title):
    """{first cell: [cells]} of the first markdown table in the README's section `title`, the
    header's row included."""
    rows = markdown_rows(readme_section(title).splitlines())
    if not rows:
        in_the_key(f"the table of {title!r}")
    return {cells[0]: cells[1:] for cells in rows}


def sample_cells(line):
    """["mean [low, high]", ...] of one row of the comparison table ailrs.py prints."""
    return re.findall(r"-?\d+\.\d+ \[-?\d+\.\d+, -?\d+\.\d+\]", line)


def sample_rows():
    """{policy: [means]} of the comparison table in the README's sample output."""
    rows = {}
    for line in block_after(SAMPLE_RUN):
        words = line.split()
        if words and words[0] in ("expert", "ailrs", "bc"):
            rows[words[0]] = [float(cell.split(" [")[0]) for cell in sample_cells(line)]
    return rows


def without_key(text):
    """The README's lines outside the KEY blocks (its student copy), as EXERCISES.md's sheet is
    cut; AssertionError for a block that is nested or never closed."""
    kept, inside = [], False
    for line in text.splitlines():
        marker = line.strip()
        if marker in (KEY_BEGIN, KEY_END):
            assert inside == (marker == KEY_END), f"{marker} where a block is {'' if inside else 'not '}open"
            inside = not inside
        elif not inside:
            kept.append(line)
    assert not inside, f"a {KEY_BEGIN} block is never closed"
    return kept


KEY_BEGIN, KEY_END = "<!-- BEGIN KEY -->", "<!-- END KEY -->"
SCREEN = 50          # lines: what a reader sees before scrolling
MAX_LINES = 340
# The first screen's comparison, column by column: which column of ailrs.py's printed table.
FIRST_TABLE = {"speed km/h": 0, "lane changes / expert": 2, "lane-change reward": 3,
               "overtakes": 4, "collisions/100": 5, "agreement": 7}
COLUMNS = ("speed", "lane_changes", "normalized", "lane_change_reward", "overtakes",
           "collisions", "return", "agreement", "switches")


def test_the_sample_output_has_the_shape_of_what_ailrs_prints(tmp_path):
    sample = [line for line in block_after(SAMPLE_RUN) if line.strip() and line.strip() != "..."]
    assert sample[0] == "run folder /tmp/r1" and len(sample) >= 8
    out = tmp_path / "r1"
    r = subprocess.run([sys.executable, "ailrs.py", *TINY, "--out", str(out)], cwd=ROOT,
                       capture_output=True, encoding="utf-8", timeout=300,
                       env=dict(os.environ, PYTHONIOENCODING="utf-8"))
    assert r.returncode == 0, r.stderr
    printed = [shape(line.replace(str(out), "/tmp/r1")) for line in r.stdout.splitlines()
               if line.strip()]
    for line in sample:
        assert shape(line) in printed, line
    # in the order ailrs.py prints them
    positions = [printed.index(shape(line)) for line in sample]
    assert positions == sorted(positions), positions


def tables(title):
    """[{first cell: [cells]}] of every markdown table in the README's section `title`, in order,
    each with its header's row."""
    lines, found = readme_section(title).splitlines(), []
    for k, line in enumerate(lines):
        if line.startswith("| ") and (k == 0 or not lines[k - 1].startswith("| ")):
            found.append({cells[0]: cells[1:] for cells in markdown_rows(lines[k:])})
    if not found:
        in_the_key(f"the tables of {title!r}")
    return found


def mean_of(cell):
    """The mean of a "mean [low, high]" cell (after a verdict word, for a claim's)."""
    return float(re.search(r"[-+]?\d+\.\d+", cell)[0])


def test_the_figures_that_stand_twice_agree():
    rows = sample_rows()
    ailrs_row, expert = (dict(zip(COLUMNS, rows[k])) for k in ("ailrs", "expert"))
    figures, claims, curve = tables("The paper's comparison at six seeds")[:3]
    seeds = [seed for seed in figures if seed.isdigit()]
    assert seeds == ["0", "1", "2", "3", "10", "11"], seeds
    seed_0 = dict(zip(("episodes", "speed", "normalized", "lane_change_reward", "overtakes",
                       "collisions", "switches", "agreement"), figures["0"]))
    for key, cell in seed_0.items():   # the sample is seed 0
        if key != "episodes":
            assert f"{ailrs_row[key]:.2f}" == cell.split(" [")[0], (key, cell, ailrs_row[key])
    # What the prose says of the six seeds, from the claims' verdicts and the figures.
    prose = " ".join(readme_section("The paper's comparison at six seeds").split("<!--")[0]
                     .split())
    verdicts = {column: [claims[seed][k].split()[0] for seed in seeds]
                for k, column in enumerate(claims["seed"])}
    across = {column: claims[f"mean of {len(seeds)} seeds"][k]
              for k, column in enumerate(claims["seed"])}
    for column, claim in (("claim 2, ailrs", "supported at"), ("claim 1, ailrs", "supported at")):
        said = f"{claim} {verdicts[column].count('supported')} of {len(seeds)} seeds"
        assert said in prose, said
    assert f"undecided at {verdicts['claim 1, ailrs'].count('undecided')}" in prose
    assert set(verdicts["claim 1, bc"]) == set(verdicts["claim 2, bc"]) == {"contradicted"}
    assert across["claim 1, ailrs"].startswith("undecided") and "undecided" in prose
    for column in ("claim 1, ailrs", "claim 2, ailrs"):   # the seeds' figure, as quoted
        figure = across[column].split(" ", 1)[1].replace("-", "−").lstrip("+")
        assert figure in prose, (column, figure)
    over_seeds = figures[f"mean of {len(seeds)} seeds"]
    for k, name in ((1, "speed"), (4, "overtakes")):   # beside the expert's, as quoted
        assert f"{over_seeds[k]} " in prose and f"(the expert: {expert[name]:.2f})" in prose, name
    assert over_seeds[5] in prose   # collisions/100 over the seeds
    # The curve's last point and the final table agree within their intervals.
    last, final = (re.findall(r"\d\.\d\d", cell) for cell in
                   curve[f"mean of {len(seeds)} seeds"][-2:])
    assert float(last[1]) <= float(final[2]) and float(final[1]) <= float(last[2]), (last, final)
    assert mean_of(curve[f"mean of {len(seeds)} seeds"][-1]) == pytest.approx(
        mean_of(figures[f"mean of {len(seeds)} seeds"][-1]), abs=0.005)


def test_the_stated_defaults_and_flags_are_the_code_s():
    text = " ".join(readme().split())
    c = ailrs.Config()
    assert (f"(N = {c.n_directions}, K = {c.top_k}, α = {c.step_size}, ν = {c.noise})") in text
    helped = subprocess.run([sys.executable, "ailrs.py", "--help"], cwd=ROOT, capture_output=True,
                            encoding="utf-8", env=dict(os.environ, PYTHONIOENCODING="utf-8"))
    flags = set(re.findall(r"--[a-z][a-z-]*", helped.stdout))
    named = set(re.findall(r"`(--[a-z][a-z-]*)", readme_section("The command line")))
    assert len(named) >= 20 and named <= flags, named - flags


def test_the_threat_models_mechanisms_are_where_it_says():
    section = readme_section("Threat model")
    named = set(re.findall(r"`(ailrs|expert|highway|lidar)\.(\w+)`", section))
    assert {("expert", "write_atomic"), ("expert", "read_npz")} <= named, named
    for module, name in named:
        assert hasattr(importlib.import_module(module), name), f"{module}.{name}"
    for needle, module in [("os.replace", "expert.py"), ("O_NOFOLLOW", "expert.py"),
                           ("allow_pickle=False", "expert.py"), ("fcntl.flock", "ailrs.py"),
                           ("os.mkdir", "ailrs.py")]:
        assert needle in section and needle in (ROOT / module).read_text(encoding="utf-8"), \
            (needle, module)


def test_no_issue_numbers_or_commit_hashes():
    for name in ("README.md", "EXERCISES.md"):
        text = (ROOT / name).read_text(encoding="utf-8")
        assert not re.search(r"(?<![\w&])#\d+\b|\bissues? \d", text), name
        hashes = [h for h in re.findall(r"\b[0-9a-f]{7,40}\b", text)
                  if re.search(r"\d", h) and re.search(r"[a-f]", h)]
        assert hashes == [] or name == "EXERCISES.md" and set(hashes) == {"9a83fefcb62da523"}, hashes



def first_table():
    """{policy: [cells]} of the comparison on the README's first screen."""
    screen = readme().splitlines()[:SCREEN]
    assert "python ailrs.py --iters 200" in "\n".join(screen)
    rows = markdown_rows(screen)
    assert rows and rows[0][1:] == list(FIRST_TABLE), rows
    body = {cells[0].lower(): cells[1:] for cells in rows[1:]}
    assert sorted(body) == ["ailrs", "bc", "expert"], rows
    return body


def test_the_first_screen_holds_the_comparison_and_the_readme_fits_in_340_lines():
    lines = readme().splitlines()
    assert len(lines) <= MAX_LINES, f"README.md has {len(lines)} lines; at most {MAX_LINES}"
    first_table()


def test_the_first_screens_comparison_is_the_sample_runs():
    body = first_table()
    # each cell is the sample run's, as ailrs.py printed it
    printed = {line.split()[0]: sample_cells(line) for line in block_after(SAMPLE_RUN)
               if line.split()[:1] in (["expert"], ["ailrs"], ["bc"])}
    for policy, cells in body.items():
        assert cells == [printed[policy][i] for i in FIRST_TABLE.values()], (policy, cells)


def test_the_answers_to_exercises_are_marked_and_the_rest_reads_whole():
    # (Which answers the key blocks hold, the hidden tests/test_exercises.py checks: a student's
    # copy has this file.) Without them: the blocks well formed, every heading, the commands,
    # the comparison, each question's pointer, and no heading of three #s left without text.
    text = readme()
    student = without_key(text)
    kept = " ".join("\n".join(student).split())
    headings = [line for line in text.splitlines() if line.startswith("#")]
    assert [line for line in student if line.startswith("#")] == headings
    for needed in ("python ailrs.py --iters 200", "| BC |", "`--reward oracle` replaces",
                   "exercise `peer-gail`", "(`bc-flips`)", "exercise `rollout-reward`",
                   "`python ailrs.py --iters 200 --seed S --out runs/sS`", "exercise `bc-flips` asks",
                   "`python ailrs.py --iters 200 --out /tmp/r1` prints"):
        assert needed in kept, needed
    for section in re.split(r"^### .*$", "\n".join(student), flags=re.M)[1:]:
        assert re.sub(r"^#.*$", "", section, flags=re.M).strip(), section
