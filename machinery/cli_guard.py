"""Machinery, not the thesis: the one top-level handler of every command line (`sys.exit(cli(main, "eval.py"))` in
each script's `if __name__ == "__main__":` block), with data.py's conventions (README "Safety and failure
behaviour", "Command lines"):
- the project's own errors (a bad value, a missing or malformed file, a checkpoint, dataset, safetensors or
  calibration file that cannot be trusted, a bus fault, a safety stop) and an OSError on the user's paths (a
  read-only or full disk, a --out under a file): ONE line on stderr, exit code 2, as every refusal;
- Ctrl-C: one line saying what was kept and how to go on, exit code 130 (128 + SIGINT);
- a reader that went away (`python model.py keys | head -1`): no words, exit code 141 (128 + SIGPIPE, what a shell
  shows for git there).
Anything else is a bug and keeps its traceback. main() itself raises as before, so tests and callers in the same
process see the exceptions.
"""
import os
import sys

from machinery.feetech import BusError
from machinery.so101_arm import SafetyStop

# ValueError covers SafetensorsError, CalibrationError, DatasetError; KeyError CheckpointError; OSError
# FileNotFoundError, FileExistsError and the errors of the user's paths (Errno 13, 20, 28, 30, ...)
USER_ERRORS = (ValueError, KeyError, OSError, BusError, SafetyStop)
PREFIX = {"eval.py": "eval.py", "model.py": "model.py", "bench.py": "bench.py", "reproduce.py": "reproduce.py"}
KEPT = {  # (script, first argument or None) -> what a Ctrl-C leaves and how to go on
    ("eval.py", "sim"): "the trials of the finished groups are kept in --out, the same command with --append runs "
                        "the rest",
    ("train.py", None): "the checkpoints already saved in --out are kept, --resume continues from the last",
    ("distill.py", None): "the checkpoints already saved in --out are kept, --resume continues from the last",
    ("reproduce.py", None): "the finished stages are kept, the same command resumes",
    ("data.py", "generate"): "the finished episodes are kept, the same command resumes"}


def message(e):
    """The one line of a user's error: a KeyError's text without its quotes, an OSError as "[Errno N] why: path"."""
    if isinstance(e, KeyError) and len(e.args) == 1 and type(e).__str__ is KeyError.__str__:
        return str(e.args[0])
    return " ".join(str(e).split()) or type(e).__name__


def cli(main, prog, argv=None):
    """Run main(argv) as the command line of `prog` ("eval.py"): its exit code (an int main returns, else 0)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        code = main(argv)
        sys.stdout.flush()                  # a closed pipe shows here at the latest, while it can still be caught
        return code if isinstance(code, int) and not isinstance(code, bool) else 0
    except KeyboardInterrupt:
        kept = KEPT.get((prog, argv[0] if argv else None)) or KEPT.get((prog, None))
        print("interrupted" + (f"; {kept}" if kept else ""), file=sys.stderr)
        return 130
    except BrokenPipeError:
        try:                                # the interpreter's last flush at exit must not fail a second time
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141
    except USER_ERRORS as e:
        print(f"{PREFIX.get(prog, 'error')}: {message(e)}", file=sys.stderr)
        return 2
