"""Machinery, not the thesis: writing outputs and refusing bad input for eval.py, bench.py and reproduce.py. A
refusal is one line on stderr and exit code 2, with nothing written (docs/conventions.md "Errors"); every file
goes through write_atomic, every output path through the one output rule (check_output; both in machinery/files.py,
which needs no torch: neither does `eval.py report`).
"""
import argparse
import io
import json
import os
import sys

from machinery.files import OWN_PREFIX, OutputError, check_output_path, read_prefix, write_atomic
from machinery.trial_log import validate_trial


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
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, json.dumps(obj, indent=2) + "\n")


def write_png(img, path):
    """A PIL image as PNG through write_atomic (the study plot, the filmstrip)."""
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, buf.getvalue())


def read_json(path, limit=None):
    """The decoded JSON file, or None when it is not UTF-8 JSON (or, with `limit`, longer than `limit` bytes: an
    output check judges a file from a bounded prefix, files.read_prefix)."""
    if limit is not None:
        raw = read_prefix(path, limit + 1)
        if raw is None or len(raw) > limit:
            return None
    try:
        if limit is None:
            with open(path, "rb") as f:
                raw = f.read()
        return json.loads(raw.decode("utf-8"))
    except (OSError, ValueError, RecursionError):
        return None


def own_json(path):
    """An existing output's JSON, read for judging its kind (at most OWN_PREFIX bytes; else None: not ours)."""
    return read_json(path, OWN_PREFIX)


def is_summary(path, spec):          # `eval.py report --json`: {model: {task: {n, totals, ...}}}
    d = own_json(path)
    return isinstance(d, dict) and bool(d) and all(
        isinstance(v, dict) and v and all(k in spec.stages and isinstance(s, dict) and "totals" in s
                                          for k, s in v.items())
        for v in d.values())


def is_trial_log(path, spec):
    """A trial JSONL: empty, or more valid trial lines than bad ones among the complete lines of its first
    OWN_PREFIX bytes (a longer log is judged by its start, never read whole)."""
    raw = read_prefix(path)
    if raw is None:
        return False
    lines = raw.split(b"\n")[:-1] if len(raw) == OWN_PREFIX else raw.split(b"\n")   # the cut last line left out
    good = bad = 0
    for line in (line for line in lines if line.strip()):
        try:
            validate_trial(json.loads(line.decode("utf-8")), spec)
            good += 1
        except (ValueError, RecursionError):
            bad += 1
    return raw == b"" or good > bad


def is_png(path):
    return read_prefix(path, 8) == b"\x89PNG\r\n\x1a\n"


def check_output(prog, flag, path, what, own, force=False, inputs=(), folder=False, protected=()):
    """The one output rule (machinery/files.py check_output_path) as a CLI refusal: one line, exit code 2. `path`
    None (the flag not given) passes."""
    if path is not None:
        try:
            check_output_path(flag, path, what, own, force, inputs, protected, folder)
        except OutputError as e:
            refuse(f"{prog}: {e}")
