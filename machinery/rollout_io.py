"""Machinery, not the thesis: around eval.py's closed-loop rollouts, the worker processes that step groups of worlds
in parallel (results do not depend on how many) and the filmstrip PNG of the first trials.
"""
import contextlib

import numpy as np

from machinery.cli import write_png
from machinery.tables import num

_WORKER = {}


def _worker_init(run, make, threads):
    import signal
    import torch
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # Ctrl-C reaches the whole process group: the parent handles it
    torch.set_num_threads(threads)
    _WORKER["run"] = run
    _WORKER["policy"] = make()


def _worker_group(job):
    return _WORKER["run"](*job[:1], _WORKER["policy"], *job[1:])


@contextlib.contextmanager
def group_results(run, policy, jobs, workers=1, make_policy_fn=None):
    """Yields run(task, policy, *rest) for each job (task, *rest), in job order: here with `policy`, or over
    `workers` processes (each builds its own policy with make_policy_fn); the processes end on leaving, at once on an
    exception (Ctrl-C: the workers ignore SIGINT, the parent stops them instead of waiting for the queued groups)."""
    if workers <= 1:
        yield (run(job[0], policy, *job[1:]) for job in jobs)
        return
    import multiprocessing as mp
    import torch
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    pool = ctx.Pool(workers, _worker_init, (run, make_policy_fn, torch.get_num_threads()))
    try:
        yield pool.imap(_worker_group, jobs)
    except BaseException:
        pool.terminate()
        raise
    else:
        pool.close()
    finally:
        pool.join()


def filmstrip(frames, records, path, spec, columns=8):
    """PNG: one row per filmed trial, `columns` frames evenly spread over its episode, captioned with the
    trial's configuration and stage scores (`spec`: eval.SPEC, see machinery/trial_log.py)."""
    from PIL import Image, ImageDraw
    rows = sorted(frames)
    if not rows:
        return
    h, w = frames[rows[0]][0][1].shape[:2]
    cap, columns = 12, min(columns, max(len(frames[i]) for i in rows))
    sheet = Image.new("RGB", (columns * w, len(rows) * (h + cap)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for r, i in enumerate(rows):
        fr = frames[i]
        pick = np.unique(np.linspace(0, len(fr) - 1, min(columns, len(fr))).round().astype(int))
        for c, k in enumerate(pick):
            sheet.paste(Image.fromarray(fr[k][1]), (c * w, r * (h + cap) + cap))
        rec = records[i]
        caption = " ".join(f"{s}={num(rec[s])}" for s in spec.stages[rec["task"]])
        draw.text((2, r * (h + cap)), f"{rec['config']} #{rec['trial']}: {caption}", fill=(0, 0, 0))
    write_png(sheet, path)
