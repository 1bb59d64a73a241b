"""recipe.py is the one tiny recipe: the README's by-hand commands ("Training regimes on the toy world" and the
multicolour baseline after it) resolve, through data.py's and train.py's (and distill.py's) own argument handling,
to recipe.py's numbers -- episodes per task; steps, batch, lr, schedule per regime row and task -- and to exactly
what reproduce.py's matching stage resolves to. Then the same sequence runs as written, cut short (one episode
per dataset, two steps, batch 4: flags added for this test only), each run writing its checkpoint.

References: recipe.py's DATA / TRAIN / TASKS read directly, and reproduce.py's tiny plan (its commands resolved
the same way, with the task of each stage from the plan).
"""
import os
import re
import shlex

import pytest

import data
import distill
import recipe
import reproduce
import train
from conftest import ROOT
from machinery.checkpoints import load_checkpoint

CUT = {"data.py": ["--episodes", "1", "--no-progress"],
       "train.py": ["--steps", "2", "--batch-size", "4", "--val-batches", "1"],
       "distill.py": ["--steps", "2", "--batch-size", "4", "--val-batches", "1", "--fig-rows", "1"]}


def readme_commands():
    """[script, arg, ...] of every `python` line in the bash blocks of the README's "Training regimes on the toy
    world" section (up to the next ### heading), continuation lines joined."""
    text = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    start = text.index("### Training regimes on the toy world")
    section = text[start:text.index("\n### ", start + 1)]
    lines = re.sub(r"\\\n", " ", "\n".join(re.findall(r"```bash\n(.*?)```", section, flags=re.S))).splitlines()
    return [shlex.split(line, comments=True)[1:] for line in lines if line.startswith("python ")]


def generate_args(argv):
    """data.py's own parser applied to `generate` argv, without generating anything."""
    seen = []
    real = data.run_generate
    data.run_generate = seen.append
    try:
        assert data.main(argv) in (0, None)
    finally:
        data.run_generate = real
    return seen[0]


def train_args(script, argv):
    """train.py's parsed and checked args for a train.py or distill.py command line -> (args, row key)."""
    args = distill.stage1_args(distill.build_argparser().parse_args(argv))[0] if script == "distill.py" else \
        train.parse_args(argv)
    return args, train.check_args(args)


def resolved(script, argv, task):
    """What a training command trains with on `task`'s data: its TrainConfig and the data flags, as train.py
    resolves them for a new run."""
    args, key = train_args(script, argv)
    tcfg = train.hyperparameters(args, key, task)
    return key, dict(tcfg.to_dict(), early_frames=args.early_frames, early_repeat=args.early_repeat)


def reproduce_stages():
    """(kind, task, regime row) -> resolved numbers of every data / training stage of reproduce.py's tiny plan."""
    plan, _ = reproduce.build_plan(reproduce.ReproConfig.preset("tiny"), "/nonexistent/repro")
    out = {}
    for st in plan:
        task = st.meta.get("task")
        if st.kind == "data":
            episodes, cfg = data.generate_settings(generate_args(st.cmd[2:]))
            out[("data", task)] = (episodes, cfg.counterparts)
        elif st.kind in ("train", "distill"):
            key, numbers = resolved(os.path.basename(st.cmd[1]), st.cmd[2:], task)
            out.setdefault((key, task), numbers)
    return out


def test_the_readme_commands_train_the_recipe_and_what_reproduce_trains():
    commands = readme_commands()
    scripts = [c[0] for c in commands]
    assert scripts.count("data.py") == 3 and scripts.count("train.py") == 11 and scripts.count("distill.py") == 1
    repro = reproduce_stages()
    tasks = {}                                                                # --out of a data command -> its task
    for script, *argv in commands:
        if script == "data.py":
            a = generate_args(argv)
            episodes, cfg = data.generate_settings(a)
            assert episodes == recipe.DATA[a.task]["episodes"], a.task
            assert cfg.counterparts == recipe.DATA[a.task].get("counterparts", False) and cfg.image_size == 64
            assert (episodes, cfg.counterparts) == repro[("data", a.task)]
            tasks[a.out] = a.task
        elif script in ("train.py", "distill.py"):
            args, key = train_args(script, argv)
            task = tasks[args.data]
            key, numbers = resolved(script, argv, task)
            want = dict(recipe.TRAIN[key], **recipe.TASKS.get(task, {}).get(key, {}))
            assert {k: numbers[k] for k in want} == want, (key, task)
            assert numbers == repro[(key, task)], (key, task)           # the same model as reproduce.py trains
    assert set(tasks.values()) == {"pickplace-orange", "cloth-corner-fold", "pickplace-multicolor"}


def test_the_readme_sequence_runs_cut_short(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)                       # the README's relative data_cache/ and runs/ land here
    ran = 0
    for script, *argv in readme_commands():
        if script == "data.py":
            assert data.main(argv + CUT[script]) in (0, None)
            assert data.open_dataset(argv[argv.index("--out") + 1]).num_episodes == 1
        elif script in ("train.py", "distill.py"):
            if script == "train.py":
                train.run(train.parse_args(argv + CUT[script]))
            else:
                distill.main(argv + CUT[script])
            out = argv[argv.index("--out") + 1]
            tensors, config, state = load_checkpoint(out)
            assert state["step"] == 2 and config["step"] == 2 and tensors, out
            ran += 1
    assert ran == 12


@pytest.mark.parametrize("key", list(train.REGIMES))
def test_every_row_has_a_tiny_recipe(key):
    """Each regime row's tiny numbers are recipe.py's (a row without them would fall back to TrainConfig's)."""
    assert train.train_preset("tiny", key) == train.TrainConfig(**recipe.TRAIN[key])
    for task, rows in recipe.TASKS.items():
        assert set(rows) <= set(train.REGIMES) and task in recipe.DATA
