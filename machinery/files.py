"""Machinery, not the thesis: the project's one file writer (a temporary sibling, fsynced, renamed over the target),
the one output rule every command's output path goes through (check_output_path), and the strict JSON reader behind
every config file and safetensors header. No torch here, so robot.py, sim.py, data.py and eval.py write through it
without importing torch.

The output rule (README "Safety and failure behaviour", Writers): an output is a regular file or an absent path of
the writer's own kind (a folder output: a folder, a symlink to one allowed). Never a device, FIFO, socket or
symlink, and never one of the command's inputs or a path inside an input folder (real paths compared): both refused
even with --force. An existing file of another kind is replaced only with --force; its kind is judged from at most
OWN_PREFIX bytes of it (read_prefix), so a check never reads a device or waits on a FIFO."""
import contextlib
import json
import os
import stat

OWN_PREFIX = 4 << 20          # bytes an output check reads, at most, to tell whether a file is its writer's own
KINDS = ((stat.S_ISLNK, "symbolic link"), (stat.S_ISFIFO, "FIFO (named pipe)"), (stat.S_ISSOCK, "socket"),
         (stat.S_ISCHR, "character device"), (stat.S_ISBLK, "block device"), (stat.S_ISDIR, "folder"),
         (stat.S_ISREG, "file"))


class OutputError(ValueError):
    """An output path the output rule refuses: one line, starting with the flag and the path."""


def path_kind(path):
    """What is at `path` itself, a symlink not followed: None (nothing), "file", "folder", "symbolic link", ..."""
    try:
        mode = os.lstat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return None
    return next((name for test, name in KINDS if test(mode)), "special file")


def read_prefix(path, limit=OWN_PREFIX):
    """At most `limit` bytes from the start of the regular file `path`; None for anything else (nothing there, a
    symlink, a device, a FIFO: opened without following a link and without blocking, then checked again)."""
    if path_kind(path) != "file":
        return None
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError:
        return None
    with os.fdopen(fd, "rb") as f:
        return f.read(limit) if stat.S_ISREG(os.fstat(fd).st_mode) else None


def check_output_path(flag, path, what=None, own=None, force=False, inputs=(), protected=(), folder=False):
    """The one output rule (module docstring), before anything is read or written: raises OutputError naming
    `flag` and `path`. `own(path)` says whether an existing file (folder) is the writer's own kind `what`;
    `inputs` are the command's input files and folders (the output may be none of them nor inside a folder
    of them), `protected` paths the output may not be (the checkout)."""
    kind, where = path_kind(path), f"{flag} {path}"
    if folder and kind == "symbolic link" and os.path.isdir(path):
        kind = "folder"                          # a run folder may be a link: a checkpoint save swaps it at its target
    if kind not in (None, "file", "folder"):
        raise OutputError(f"{where} is a {kind}; an output is only ever a regular file or a new path (refused even "
                          f"with --force): give another path")
    real = os.path.realpath(path)
    if any(real == os.path.realpath(i) for i in (*inputs, *protected) if i):
        raise OutputError(f"{where} is also an input of this command; write the output to another path")
    for i in (i for i in inputs if i and os.path.isdir(i)):
        if real.startswith(os.path.realpath(i).rstrip(os.sep) + os.sep):
            raise OutputError(f"{where} is inside {i}, an input folder of this command (refused even with "
                              f"--force); write the output elsewhere")
    if kind is not None and (kind == "folder") != folder:
        raise OutputError(f"{where} is a {kind}; give a {'folder' if folder else 'file'} path")
    if kind is not None and own is not None and not force and not own(path):
        raise OutputError(f"{where} already holds something other than {what}; pass --force to replace it, or "
                          f"choose another path (nothing was written)")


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
    folder fsynced), so a reader sees the old file or the new one, never a part of either. Only a regular file or
    a new path is replaced: a device, FIFO, socket, symlink or folder is refused (the output rule's last line)."""
    kind = path_kind(path)
    if kind not in (None, "file"):
        raise OutputError(f"{path} is a {kind}, not a regular file; the atomic writer replaces only a regular file "
                          f"(nothing was written)")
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


@contextlib.contextmanager
def folder_lock(folder):
    """One holder at a time across processes: flock on `folder` (the kernel drops it when its process dies; a no-op
    where there is no fcntl). A stale --out lock's takeover (machinery/runs.py) and the Z store's build
    (machinery/zstore.py) go through it."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        with contextlib.suppress(ImportError, OSError):
            import fcntl
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)                                                          # releases the flock


def fsync_dir(folder):
    """Make a rename inside `folder` durable (skipped where directories cannot be opened, e.g. Windows)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
