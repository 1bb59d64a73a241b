"""Machinery, not the thesis: writing outputs and refusing bad input for eval.py, bench.py and reproduce.py. A
refusal is one line on stderr and exit code 2, with nothing written (docs/conventions.md "Errors"); every file
goes through write_atomic (imported late: `eval.py report` needs no torch).
"""
import argparse
import io
import json
import os
import sys

from machinery.trial_log import read_trials


def refuse(msg):
    print(msg, file=sys.stderr)
    raise SystemExit(2)


def refusing(prog, fn, *args):
    """fn(*args) -- loading a checkpoint -- with a checkpoint that cannot be used (ValueError, KeyError,
    FileNotFoundError: each one line naming the file and field) as a refusal."""
    try:
        return fn(*args)
    except (ValueError, KeyError, FileNotFoundError) as e:
        refuse(f"{prog}: {e}")


class OneLineParser(argparse.ArgumentParser):
    def error(self, message):      # argparse prints its usage too; a refusal is one line (exit code 2 either way)
        refuse(f"{self.prog}: {message} (--help lists the flags)")


def write_json_atomic(obj, path):
    """JSON through write_atomic, the project's one file writer."""
    from machinery.files import write_atomic
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, json.dumps(obj, indent=2) + "\n")


def write_png(img, path):
    """A PIL image as PNG through write_atomic (the study plot, the filmstrip)."""
    from machinery.files import write_atomic
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, buf.getvalue())


def read_json(path):
    """The decoded JSON file, or None when it is not UTF-8 JSON."""
    try:
        with open(path, "rb") as f:
            return json.loads(f.read().decode("utf-8"))
    except (OSError, ValueError, RecursionError):
        return None


def is_summary(path, spec):          # `eval.py report --json`: {model: {task: {n, totals, ...}}}
    d = read_json(path)
    return isinstance(d, dict) and bool(d) and all(
        isinstance(v, dict) and v and all(k in spec.stages and isinstance(s, dict) and "totals" in s
                                          for k, s in v.items())
        for v in d.values())


def is_trial_log(path, spec):        # a trial JSONL: empty, or more valid trial lines than bad ones
    trials, problems = read_trials([path], spec)
    return os.path.getsize(path) == 0 or len(trials) > sum(p.endswith("skipped") for p in problems)


def is_png(path):
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n"


def check_output(prog, flag, path, what, own, force=False, inputs=(), folder=False):
    """Refuse to write `path` when it is one of `inputs` (even with --force), a folder where a file is wanted (or the
    reverse), or holds something `own(path)` does not recognise as `what` (unless --force)."""
    if path is None:
        return
    if any(os.path.realpath(path) == os.path.realpath(i) for i in inputs if i):
        refuse(f"{prog}: {flag} {path} is also an input of this command; write the output to another path")
    if os.path.exists(path) and os.path.isdir(path) != folder:
        kinds = ("file", "folder") if folder else ("folder", "file")
        refuse(f"{prog}: {flag} {path} is a {kinds[0]}; give a {kinds[1]} path")
    if os.path.exists(path) and not force and not own(path):
        refuse(f"{prog}: {flag} {path} already holds something other than {what}; pass --force to replace it, "
               f"or choose another path (nothing was written)")
