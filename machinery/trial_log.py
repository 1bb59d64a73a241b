"""Machinery, not the thesis: the trial log format (docs/conventions.md "Trial logs"), one JSON object per line,
each checked field by field, read so that one broken line never loses the rest.

eval.py defines the tasks and their stages from the thesis (§7.1) and hands them here as a TaskSpec (eval.SPEC),
so no machinery module imports eval.py.
"""
import json
import os
from typing import Callable, NamedTuple


class TaskSpec(NamedTuple):
    """The thesis's definitions the machinery needs, as eval.py makes them."""
    stages: dict        # task -> stage fields, in the thesis's column order (eval.STAGES)
    partial: set        # (task, stage) pairs scored 0 / 0.5 / 1 (eval.PARTIAL)
    given: dict         # conditional ratio -> (numerator, condition) (eval.GIVEN)
    wilson: Callable    # (k, n) -> the 95% interval [low, high] (eval.wilson)


def config_id(trial):
    """A configuration's key: its text, so config 1 and "1" are one configuration (see eval.py's docstring)."""
    return str(trial["config"])


def trial_key(trial):
    """A trial's identity: (model, task, config, trial). A report counts each once; --append never records it twice."""
    return trial["model"], trial["task"], config_id(trial), trial["trial"]


def validate_trial(rec, spec):
    """Check one decoded JSON line against the trial format. Returns the cleaned record; raises ValueError."""
    if not isinstance(rec, dict):
        raise ValueError(f"expected a JSON object, got {type(rec).__name__}")
    json.dumps(rec, ensure_ascii=False).encode("utf-8")     # a lone surrogate (\ud800) could not be printed later
    for key in ("model", "task", "config", "trial"):
        if key not in rec:
            raise ValueError(f"missing field '{key}'")
    if not isinstance(rec["model"], str) or not rec["model"]:
        raise ValueError(f"'model' must be a non-empty string, got {rec['model']!r}")
    task = rec["task"]
    if task not in spec.stages:
        raise ValueError(f"unknown task {task!r}; expected one of {', '.join(spec.stages)}")
    for key, types, what in (("config", (str, int), "a string or an integer"), ("trial", int, "an integer")):
        if isinstance(rec[key], bool) or not isinstance(rec[key], types):
            raise ValueError(f"'{key}' must be {what}, got {rec[key]!r}")
    out = dict(rec)
    for s in spec.stages[task]:
        if s not in rec:
            raise ValueError(f"task {task} needs stage field '{s}'")
        partial = (task, s) in spec.partial
        v, allowed = rec[s], ((0, 0.5, 1) if partial else (0, 1))           # true/false count as 1/0
        if not isinstance(v, (int, float)) or v not in allowed:
            raise ValueError(f"stage '{s}' = {rec[s]!r}; expected one of {', '.join(map(str, allowed))}")
        out[s] = float(v) if partial else int(v)
    if task == "pickplace-multicolor":
        for key in ("commanded", "distractor"):
            if not isinstance(rec.get(key), str) or not rec[key]:
                raise ValueError(f"multicolour trials need a colour name in '{key}', got {rec.get(key)!r}")
            out[key] = rec[key].lower()
        if rec.get("side") not in ("L", "R"):
            raise ValueError(f"'side' must be \"L\" or \"R\" (side of the commanded cube), got {rec.get('side')!r}")
    return out


def skip_reason(e):
    """Why a line was skipped, from the error that reading it raised."""
    if isinstance(e, UnicodeDecodeError):
        return f"not UTF-8 text (byte {e.object[e.start]:#04x} at column {e.start + 1})"
    if isinstance(e, json.JSONDecodeError):
        return f"not valid JSON ({e.msg} at column {e.colno})"
    if isinstance(e, RecursionError):
        return "JSON nested too deeply for a trial record"
    return str(e)


def read_trials(paths, spec):
    """Read JSONL trial files. A bad line (not UTF-8, not JSON, nested too deeply, not a trial) is skipped with a
    problem 'FILE:LINE: reason', so one broken line never loses the rest; a trial already read (the same trial_key:
    a file given twice, a run appended twice) is not counted again, also a problem. Returns (trials in file order,
    problems)."""
    trials, problems, seen = [], [], {}
    for path in paths:
        with open(path, "rb") as f:
            for lineno, raw in enumerate(f, 1):
                try:
                    line = raw.decode("utf-8")
                    if not line.strip():
                        continue
                    rec = validate_trial(json.loads(line), spec)
                except (ValueError, RecursionError) as e:    # UnicodeDecodeError, JSONDecodeError are ValueErrors
                    problems.append(f"{path}:{lineno}: {skip_reason(e)}; line skipped")
                    continue
                key = trial_key(rec)
                if key in seen:
                    problems.append(f"{path}:{lineno}: duplicate trial (model, task, config, trial) = {key}; not "
                                    f"counted (the first, {seen[key]}, is)")
                    continue
                seen[key] = f"{path}:{lineno}"
                trials.append(rec)
    return trials, problems


class TrialLog:
    """A trial JSONL written as trials finish: the whole file rewritten atomically each time (write_atomic),
    so an interrupted run keeps every finished group and never leaves a torn line. append=True keeps what the file
    held (a torn last line stays on its own line) and `recorded` maps the trial_key of each trial there (read with
    `spec`) to its record: a trial already there is not written again. `extra` fields are added to every record."""

    def __init__(self, path, append=False, extra=None, spec=None):
        self.path, self.extra, self.lines, self.old, self.recorded = path, dict(extra or {}), [], b"", {}
        if append and os.path.exists(path):
            with open(path, "rb") as f:
                self.old = f.read()
            self.old += b"\n" if self.old and not self.old.endswith(b"\n") else b""
            self.recorded = {trial_key(t): t for t in read_trials([path], spec)[0]} if spec else {}
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)

    @property
    def added(self):                                                          # trials this run wrote
        return len(self.lines)

    def write(self, recs):                                                     # one line per finished trial
        from machinery.files import write_atomic
        for rec in recs:
            if trial_key(rec) in self.recorded:                                # resumed: already in the log
                continue
            rec.update(self.extra)
            self.lines.append(json.dumps(rec) + "\n")
        write_atomic(self.path, self.old + "".join(self.lines).encode("utf-8"))
