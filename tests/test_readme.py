"""The README's maps of the code agree with the code: the departures from the paper and the
Algorithm 1 line → code table."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MARK = "Departure from the paper:"
MODULES = ("ailrs.py", "highway.py", "lidar.py", "expert.py")


def readme_section(title):
    text = (ROOT / "README.md").read_text(encoding="utf-8")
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
