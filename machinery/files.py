"""Machinery, not the thesis: the project's one file writer (a temporary sibling, fsynced, renamed over the target)
and the strict JSON reader behind every config file and safetensors header. No torch here, so robot.py, sim.py,
data.py and eval.py write through it without importing torch."""
import contextlib
import json
import os


def parse_json(raw, path, what, error=ValueError, hook=None):
    """UTF-8 JSON bytes -> a dict, or one `error` line naming `path` (not JSON, nested too deeply, not an object)."""
    try:
        d = json.loads(raw.decode("utf-8"), object_pairs_hook=hook)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:   # RecursionError: nested 200k deep
        why = "nested too deeply" if isinstance(e, RecursionError) else str(e)
        raise error(f"{path}: {what} is not valid UTF-8 JSON ({why})") from None
    if not isinstance(d, dict):
        raise error(f"{path}: {what} holds a JSON {type(d).__name__}, expected an object")
    return d


def write_atomic(path, data):
    """The project's one file writer: `data` (str, bytes, or a list of bytes-like chunks written in order, so a big
    file is never joined in memory) goes to a temporary sibling, is fsynced, then renamed over `path` (and the
    folder fsynced), so a reader sees the old file or the new one, never a part of either."""
    data = data.encode("utf-8") if isinstance(data, str) else data
    folder = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(folder, f".{os.path.basename(path)}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.writelines([data] if isinstance(data, (bytes, bytearray)) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    fsync_dir(folder)


def fsync_dir(folder):
    """Make a rename inside `folder` durable (skipped where directories cannot be opened, e.g. Windows)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
