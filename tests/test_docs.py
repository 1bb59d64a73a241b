"""The README's map of the code against the code itself: the file table names every top-level file, the import
order it states holds (each file imports only files before it, so eval.py / bench.py never reach the trainer), and
every definition in "Reading the code with the thesis open" exists, with the line count the README gives."""
import ast
import os
import re

from conftest import ROOT

README = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
FILES = sorted(f for f in os.listdir(ROOT) if f.endswith(".py"))


def section(title):
    start = README.index(f"## {title}")
    end = README.find("\n## ", start + 1)
    return README[start:end if end > 0 else None]


def tree(name):
    with open(os.path.join(ROOT, name), encoding="utf-8") as f:
        return ast.parse(f.read())


def imports(name):
    """Top-level project files imported anywhere in `name` (lazy imports inside functions included)."""
    mods, out = {f[:-3] for f in FILES}, set()
    for n in ast.walk(tree(name)):
        if isinstance(n, ast.Import):
            out |= {a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom) and n.level == 0:
            out.add(n.module)
    return out & mods - {name[:-3]}


def definition(module, dotted):
    """Lines spanned by a top-level function, class or assignment, or a method (`Class.method`)."""
    node = module
    for part in dotted.split("."):
        found = [n for n in node.body if (isinstance(n, (ast.FunctionDef, ast.ClassDef)) and n.name == part) or
                 (isinstance(n, ast.Assign) and any(getattr(t, "id", None) == part for t in n.targets))]
        assert found, f"{dotted} is not defined"
        node = found[0]
    return node.end_lineno - node.lineno + 1


def test_file_table_lists_every_top_level_file():
    listed = re.findall(r"^\| `([a-z_]+\.py)` \|", section("Files"), flags=re.M)
    assert sorted(listed) == FILES


def test_imports_follow_the_stated_order():
    text = section("Files")
    order = re.findall(r"`([a-z_]+)`", text[text.index("Imports go one way"):text.index("`eval` and")])
    assert sorted(order) == sorted(f[:-3] for f in FILES)                  # the order names every file once
    for i, m in enumerate(order):
        later = imports(m + ".py") - set(order[:i])
        assert not later, f"{m}.py imports {sorted(later)}, which the README's order puts after it"
    for m in ("eval", "bench", "reproduce"):                               # the issue-13 rule, as a grep would
        assert not imports(m + ".py") & {"train", "distill"}


def test_reading_guide_names_existing_definitions_and_counts_their_lines():
    text = section("Reading the code with the thesis open")
    rows = re.findall(r"^\| \d+ \| [^|]+ \| `([a-z_]+\.py)` \| ([^|]+) \|", text, flags=re.M)
    assert len(rows) >= 9
    total = 0
    for f, names in rows:
        module = tree(f)
        total += sum(definition(module, n) for n in re.findall(r"`([A-Za-z_.]+)`", names))
    claimed = int(re.search(r"come to about ([\d,]+) lines", text).group(1).replace(",", ""))
    assert abs(total - claimed) <= 0.1 * claimed, (total, claimed)        # "about": within 10%
