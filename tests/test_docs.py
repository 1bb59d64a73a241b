"""The README's map of the code against the code itself: the file table names every top-level file, the import
order it states holds (each file imports only files before it, so eval.py / bench.py never reach the trainer),
every definition in "Reading the code with the thesis open" exists, with the line count the README gives, the
course exercises run and their asserts hold, and every documented command line parses."""
import argparse
import ast
import contextlib
import io
import os
import re
import runpy
import shlex
import sys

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


def test_course_exercises_run_as_written(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", section("Exercises for a course"), flags=re.S)
    assert len(blocks) == 8
    monkeypatch.chdir(tmp_path)
    for i, code in enumerate(blocks, 1):
        exec(compile(code, f"README exercise {i}", "exec"), {"__name__": f"exercise{i}"})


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
