"""The README's map of the code against the code itself: the file tables name every top-level file and every
machinery module, the import order they state holds (each file imports only files before it, so eval.py / bench.py
never reach the trainer; no machinery module imports a teaching file that imports it), the teaching files keep
their size budget, every definition in "Reading the code with the thesis open" exists at the line the README gives,
the course exercises (observe labs) run from another folder, the modify labs show their effect, no text cites a
tracker issue number, and every documented command line parses."""
import argparse
import ast
import contextlib
import io
import os
import re
import runpy
import shlex
import shutil
import subprocess
import sys

from conftest import ROOT

README = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
FILES = sorted(f for f in os.listdir(ROOT) if f.endswith(".py"))
MACHINERY = sorted(f for f in os.listdir(os.path.join(ROOT, "machinery")) if f.endswith(".py") and f != "__init__.py")
TEACHING = ("model.py", "decoder.py", "fusion.py", "policy.py", "train.py", "distill.py", "robot.py", "eval.py",
            "experts.py")


def section(title):
    start = README.index(f"## {title}")
    end = README.find("\n## ", start + 1)
    return README[start:end if end > 0 else None]


def tree(name):
    with open(os.path.join(ROOT, name), encoding="utf-8") as f:
        return ast.parse(f.read())


def imports(name):
    """Project modules imported anywhere in `name` (lazy imports inside functions included): top-level file names
    ("model") and machinery modules ("machinery.hub")."""
    mods = {f[:-3] for f in FILES} | {"machinery." + f[:-3] for f in MACHINERY}
    out = set()
    for n in ast.walk(tree(name)):
        if isinstance(n, ast.Import):
            out |= {a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom) and n.level == 0 and n.module == "machinery":
            out |= {"machinery." + a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom) and n.level == 0:
            out.add(n.module)
    me = name[:-3].replace("/", ".")
    return out & mods - {me}


def definition(module, dotted):
    """(first line, line count) of a top-level function, class or assignment, or a method (`Class.method`)."""
    node = module
    for part in dotted.split("."):
        found = [n for n in node.body if (isinstance(n, (ast.FunctionDef, ast.ClassDef)) and n.name == part) or
                 (isinstance(n, ast.Assign) and any(getattr(t, "id", None) == part for t in n.targets))]
        assert found, f"{dotted} is not defined"
        node = found[0]
    return node.lineno, node.end_lineno - node.lineno + 1


def test_file_tables_list_every_file_teaching_and_machinery_apart():
    text = section("Files")
    teach, rest = text.index("### The teaching files"), text.index("### The other stages")
    mach = text.index("### Machinery")
    row = lambda part: re.findall(r"^\| `([a-z_]+\.py)` \|", part, flags=re.M)
    assert sorted(row(text[teach:rest])) == sorted(TEACHING)               # the teaching files, apart
    assert sorted(row(text[teach:rest]) + row(text[rest:mach])) == FILES   # every top-level file, once
    listed = re.findall(r"^\| `machinery/([a-z_0-9]+\.py)` \|", text[mach:], flags=re.M)
    assert sorted(listed) == MACHINERY
    for f in MACHINERY:                                                    # each says so in its first line
        first = (ast.get_docstring(tree(os.path.join("machinery", f))) or "").splitlines()[0]
        assert first.startswith("Machinery, not the thesis"), (f, first)


def test_imports_follow_the_stated_order():
    text = section("Files")
    order = re.findall(r"`([a-z_]+)`", text[text.index("Imports go one way"):text.index("`eval` and")])
    assert sorted(order) == sorted(f[:-3] for f in FILES)                  # the order names every file once
    for i, m in enumerate(order):
        later = {x for x in imports(m + ".py") if not x.startswith("machinery.")} - set(order[:i])
        assert not later, f"{m}.py imports {sorted(later)}, which the README's order puts after it"
    for m in ("eval", "bench", "reproduce"):                               # eval / bench never reach the trainer
        assert not imports(m + ".py") & {"train", "distill"}


def test_machinery_makes_no_import_circle():
    """Teaching files call machinery; machinery may use a teaching file only if that file (through anything it
    imports) never imports the machinery module back. Checked on the whole import graph, lazy imports included."""
    names = [f[:-3] for f in FILES] + ["machinery." + f[:-3] for f in MACHINERY]
    path = lambda n: n.replace(".", "/") + ".py"
    graph = {n: imports(path(n)) for n in names}

    def reach(start):
        seen, todo = set(), [start]
        while todo:
            for nxt in graph[todo.pop()]:
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return seen
    circles = [n for n in names if n in reach(n)]
    assert not circles, f"import circles through {circles}"


def test_teaching_files_keep_their_budget():
    """The teaching files hold the thesis's ideas (README "Files"): together at most 3,800 lines, none over 850, no
    line over 120 columns, no assignment of five or more separate values in one statement, and model.py's first
    nn.Module within its first 130 lines."""
    counts = {}
    for f in TEACHING:
        lines = open(os.path.join(ROOT, f), encoding="utf-8").read().splitlines()
        counts[f] = len(lines)
        wide = [i + 1 for i, ln in enumerate(lines) if len(ln) > 120]
        assert not wide, f"{f}: lines {wide} are over 120 columns"
        for n in ast.walk(tree(f)):
            if isinstance(n, ast.Assign) and isinstance(n.targets[0], ast.Tuple) and len(n.targets[0].elts) >= 5 \
                    and isinstance(n.value, ast.Tuple):                  # a, b, c, d, e = 1, x, [], {}, None
                raise AssertionError(f"{f}:{n.lineno} packs {len(n.targets[0].elts)} names into one statement")
        assert counts[f] <= 850, (f, counts[f])
    assert sum(counts.values()) <= 3800, counts
    first = min(n.lineno for n in tree("model.py").body if isinstance(n, ast.ClassDef) and any(
        "Module" in ast.unparse(b) or "Sequential" in ast.unparse(b) for b in n.bases))
    assert first < 130, first


def test_no_text_cites_a_tracker_issue_number():
    """A user of the repository cannot open the project's tracker: code, docs and tests cite the README or the
    thesis instead. Recorded raw outputs under results/ stay as written; upstream issues ("lerobot issue #705")
    are sources and keep their '#'."""
    bad = []
    for folder, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in (".git", "results", "__pycache__", "runs", "data_cache", "fixtures")]
        for f in files:
            if f.endswith((".py", ".md", ".txt", ".json", ".toml", ".cfg")) or f == "run":
                text = open(os.path.join(folder, f), encoding="utf-8", errors="replace").read()
                bad += [f"{os.path.relpath(os.path.join(folder, f), ROOT)}: {m}"
                        for m in re.findall(r"[Ii]ssues? \d+(?:\.\d+)?", text)]
    assert not bad, bad


def test_reading_guide_names_existing_definitions_at_their_lines():
    text = section("Reading the code with the thesis open")
    rows = re.findall(r"^\| \d+ \| [^|]+ \| `([a-z_]+\.py)` \| ([^|]+) \|", text, flags=re.M)
    assert len(rows) >= 9
    total, wrong = 0, []
    for f, names in rows:
        module = tree(f)
        for name, line in re.findall(r"`([A-Za-z_.]+)` \((\d+)\)", names):
            start, count = definition(module, name)
            total += count
            if start != int(line):
                wrong.append(f"{f} {name}: the README says line {line}, it starts at {start}")
    assert not wrong, wrong
    claimed = int(re.search(r"come to about ([\d,]+) lines", text).group(1).replace(",", ""))
    assert abs(total - claimed) <= 0.1 * claimed, (total, claimed)        # "about": within 10%
    teaching = int(re.search(r"of the\s+teaching files' ([\d,]+)", text).group(1).replace(",", ""))
    assert teaching == sum(len(open(os.path.join(ROOT, f), encoding="utf-8").read().splitlines()) for f in TEACHING)


def test_course_exercises_run_from_another_folder(tmp_path):
    """The observe labs the README lists are the files in exercises/, and each runs to its end (its asserts hold)
    from a folder outside the repository with no PYTHONPATH: one fresh interpreter runs them all in turn."""
    listed = re.findall(r"`(exercises/\d\d_[a-z_]+\.py)`", section("Exercises for a course"))
    files = sorted(os.path.join("exercises", f) for f in os.listdir(os.path.join(ROOT, "exercises"))
                   if f.endswith(".py"))
    assert listed == files and len(files) >= 8
    code = "import runpy, sys\nfor f in sys.argv[1:]:\n    runpy.run_path(f, run_name='__main__')\n"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code] + [os.path.join(ROOT, f) for f in files], cwd=tmp_path,
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]


LAB = re.compile(r"\*\*([A-Z])\. [^*]+\*\* Edit `([a-z_]+\.py)`:\s+`(.+?)`\s+→\s+`(.+?)`.*?then run `(python [^`]+)`",
                 flags=re.S)


def lab_checks(letter, before, after):
    """What each modify lab's text says to look for, checked on the command's output before and after the edit."""
    rows = lambda out: {ln.split()[0]: ln for ln in out.splitlines() if ln.split()}
    moved = lambda ln: float(ln.rsplit("max|out-native|", 1)[1])
    if letter == "A":
        assert "blocks with G [1, 3]" in rows(before)["selected"]
        assert "blocks with G [0, 2]" in rows(after)["selected"] and "blocks with G [0, 2]" in rows(after)["selected-gated"]
    elif letter == "B":
        b, a = rows(before), rows(after)
        assert moved(b["selected-gated"]) != moved(b["selected"])         # the gate at 0.5 does something
        assert moved(a["selected-gated"]) == moved(a["selected"])         # an open gate is no gate
    elif letter == "C":
        assert "flow form x0" in before and "flow form velocity" in after
    elif letter == "D":
        lag = lambda out: float(re.search(r"EMA alpha ([\d.]+): .* by ([\d.]+) mm", out).group(2))
        assert "EMA alpha 0.5" in before and "EMA alpha 1.0" in after
        assert lag(after) < 0.1 * lag(before)                              # no more trailing the target
    else:
        raise AssertionError(f"lab {letter} has no check here")


def test_modify_labs_show_their_effect(tmp_path):
    """Each modify lab: the README's edit applied to a copy of the repository (the old text must occur exactly
    once), the README's command run there from another folder, before and after; lab_checks holds what the text
    says to look for."""
    labs = LAB.findall(section("Exercises for a course"))
    assert [x[0] for x in labs] == ["A", "B", "C", "D"]
    copy = tmp_path / "repo"
    shutil.copytree(ROOT, copy, ignore=shutil.ignore_patterns(".git", "results", "tests", "runs", "data_cache",
                                                                "__pycache__", "docs"))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    def run(cmd):
        words = shlex.split(cmd)
        r = subprocess.run([sys.executable, str(copy / words[1])] + words[2:], cwd=elsewhere, capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, (cmd, r.stderr[-2000:])
        return r.stdout
    for letter, f, old, new, cmd in labs:
        src = (copy / f).read_text(encoding="utf-8")
        assert src.count(old) == 1, (letter, f, old)
        before = run(cmd)
        (copy / f).write_text(src.replace(old, new), encoding="utf-8")
        try:
            lab_checks(letter, before, run(cmd))
        finally:
            (copy / f).write_text(src, encoding="utf-8")


# ---- every documented command line is one its file's parser accepts -------------------------------------------
# Commands are taken from the README (code blocks, and `python ...` spans in its prose) and from each file's
# docstring (lines that start with `python` / `torchrun`). A template line with `...` is left out; an optional
# part in usage brackets (`[--json]`) is checked as given. An all-caps word (DIR, S, INDEX) is a placeholder for a
# value the reader fills in: where a line does not parse as written, it must parse with each one read as 0.

class _Parsed(BaseException):          # not an Exception: train.py's __main__ turns those into exit code 2
    pass


def _commands(lines):
    """[[script.py, arg, ...]] of the `python` / `torchrun` commands in logical lines (shell syntax)."""
    out = []
    for line in lines:
        for part in re.split(r"&&|\|\||;", line):
            try:
                words = shlex.split(part, comments=True)
            except ValueError:                                     # an apostrophe in prose, not a command
                continue
            words = words[:next((i for i, w in enumerate(words) if w.startswith((">", "2>", "|"))), len(words))]
            if not words or words[0] not in ("python", "torchrun"):
                continue
            script = next((i for i, w in enumerate(words) if w.endswith(".py")), None)
            if script is not None and words[script].startswith("exercises/"):
                continue                                           # no parser: test_course_exercises runs them
            if script is not None and (words[0] == "torchrun" or script == 1):
                out.append(words[script:])
    return out


def documented_commands():
    joined = lambda text: re.sub(r"\\\n", " ", text).splitlines()           # shell line continuations
    blocks = re.findall(r"```bash\n(.*?)```", README, flags=re.S)
    spans = [s.replace("\n", " ") for s in re.findall(r"`([^`]+)`", re.sub(r"```.*?```", "", README, flags=re.S))]
    readme = joined("\n".join(blocks)) + [s for s in spans if s.startswith("python ")]
    found = [("README", c) for c in _commands(readme)]
    for f in FILES:
        lines = [ln.strip() for ln in joined(ast.get_docstring(tree(f)) or "")]
        found += [(f, c) for c in _commands(ln for ln in lines if ln.startswith(("python ", "torchrun ")))]
    unbracket = lambda w: w[w.startswith("["):len(w) - w.endswith("]")]
    return [(src, [unbracket(w) for w in c]) for src, c in found if "..." not in c]


def parse_only(script, args):
    """None if `script`'s own argument parser accepts `args` (nothing after parsing runs), else its error."""
    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, argv=None, namespace=None):
        raise _Parsed(original(self, argv, namespace))
    err, old_argv = io.StringIO(), sys.argv
    argparse.ArgumentParser.parse_args, sys.argv = parse_then_stop, [script] + list(args)
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            runpy.run_path(os.path.join(ROOT, script), run_name="__main__")
        return "the file ran without parsing its arguments"
    except _Parsed:
        return None
    except SystemExit:
        return err.getvalue().strip().splitlines()[-1]
    finally:
        argparse.ArgumentParser.parse_args, sys.argv = original, old_argv


def test_every_documented_command_parses(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)                        # nothing a parser might touch lands in the repository
    commands = documented_commands()
    runnable = {f for f in FILES if any(isinstance(n, ast.If) and "__main__" in ast.unparse(n.test)
                                        for n in tree(f).body)}
    assert len(commands) >= 100 and {c[0] for _, c in commands} == runnable   # every runnable file's are found
    bad = []
    for src, (script, *args) in commands:
        why = parse_only(script, args)
        filled = ["0" if re.fullmatch(r"[A-Z][A-Z0-9_]*", a) else a for a in args]    # placeholders read as 0
        if why is not None and parse_only(script, filled) is not None:
            bad.append(f"{src}: {script} {' '.join(args)} -> {why}")
    assert not bad, "\n".join(bad)


def test_safety_section_names_tests_that_exist():
    """Every promise of "Safety and failure behaviour" names the test that shows it, and each named test exists."""
    text = section("Safety and failure behaviour")
    named = set(re.findall(r"`(test_[a-z0-9_]+)`", text))
    defined = set()
    for f in os.listdir(os.path.join(ROOT, "tests")):
        if f.startswith("test_") and f.endswith(".py"):
            defined |= {n.name for n in ast.walk(tree(os.path.join("tests", f)))
                        if isinstance(n, ast.FunctionDef) and n.name.startswith("test_")}
    assert len(named) >= 20 and not named - defined, sorted(named - defined)
    for para in re.split(r"\n(?=- |\*\*)", text)[1:]:                        # each bullet / paragraph names one
        if para.strip() and not para.startswith("**") or para.startswith("**Writers"):
            assert "`test_" in para, para[:80]
