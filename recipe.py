"""The tiny recipe: the numbers behind the README's Results (the toy world on a 2-core CPU), in one place.

Pure data; it imports nothing. `data.py generate --preset tiny` records DATA's episodes for its task, `train.py
--preset tiny` trains TRAIN's row for its regime with the changes TASKS gives for the toy task its --data holds, and
reproduce.py passes these same numbers in its stage commands: so the README's by-hand commands ("Training regimes
on the toy world") train the models reproduce.py trains. The thesis's own numbers are not here (Table 1's episodes:
data.py TABLE1_EPISODES; §7.2's steps and rates: train.py REGIMES); every number below is ours, with the reason
for it, measured on the toy world. A flag given on the command line still overrides the recipe.
"""

SEED = 0                      # data generation and training (reproduce.py's default --seed)

# ---- Datasets: data.py generate --preset tiny (64 px) ----
# The old tiny scale (4% of Table 1: 8/7/3/2 episodes) is too few demonstrations. Cloth: Table 1's own counts.
# Multicolour: with independent scenes the baseline met the learning check on 1 of 5 seeds (the others ignored the
# instruction, e.g. "the cube that is not orange"); each scene recorded twice, naming each cube once (counterparts;
# same steps / schedule): met on 4 of 5 seeds 0-4, 6 of 7 with 5-6, approach 95-100% on all (README).
DATA = {
    "pickplace-orange": dict(episodes=24),
    "pickplace-multicolor": dict(episodes=120, counterparts=True),
    "cloth-corner-box": dict(episodes=70),
    "cloth-corner-fold": dict(episodes=50),
}

# ---- Training: train.py --preset tiny, per regime row (TrainConfig fields; the others keep TrainConfig's) ----
# vlm_lr_mult 1: the tiny VLM starts from scratch, no pretrained representation for X-VLA's 0.1x to protect
# (measured: the multicolour baseline only grounded the colour word with the full lr).
COMMON = dict(batch_size=8, log_every=10, val_every=50, save_every=50, val_batches=8, vlm_lr_mult=1.0, warmup=20,
              seed=SEED)
# Continuations: a fresh AdamW on a trained policy at the thesis's 5e-5 with a warmup (cloth-corner-box, 16 trials:
# from a baseline grasping 15/16, 100 control steps at 5e-4 without warmup gave 3.5/16; at 5e-5 + 20 warmup, 16/16).
# Their lengths keep §7.2's 3K / 4K per 15K baseline steps: 240 / 320 after 1200 (300 / 400 after 1500 before the
# main job's time budget cut the cloth baselines, README "Benchmarks"). Measured (control continuation,
# cloth-corner-box, seeds 0-2, 100 trials each): with 12 demonstrations every continuation (100 or 300 steps at
# 5e-5, 100 at 5e-4) ended *above* its baseline's validation L_act (nothing to learn at a low lr); with 70, 300
# steps at 5e-5 lowered it on every seed (-0.015 / -0.048 / -0.072, seed sd 0.035) and changed 24-93% of the
# trials' outcomes (README).
CONTINUE = dict(COMMON, lr=5e-5, lr_min=5e-5)
TRAIN = {
    "baseline/adapt": dict(COMMON, steps=300, lr=1e-3, lr_min=1e-3, decay_steps=300),    # constant after warmup
    # 1200 steps at batch 16, cosine to 1e-4 over twice that (§7.2: to 1e-5 over 30K, stopped at 15K). Validation
    # every 250 steps, not 50: at 50 it was 5% of the run's CPU, only the last one is reported (val.json's last
    # row), and the weights come out bitwise the same (validation draws from its own loader and noise).
    "baseline/task": dict(COMMON, steps=1200, batch_size=16, lr=1e-3, lr_min=1e-4, decay_steps=2400, val_every=250),
    "implicit/1": dict(COMMON, steps=150, lr=3e-3, lr_min=3e-3, warmup=0),
    "implicit/2": dict(CONTINUE, steps=240),
    "control/implicit": dict(CONTINUE, steps=240),
    "explicit/fusion": dict(CONTINUE, steps=320),
    "explicit/hidden": dict(CONTINUE, steps=320),
    "control/explicit": dict(CONTINUE, steps=320),
}

# ---- Per toy task: changes to TRAIN's rows on that task's data ----
# Multicolour, the first 20 frames (7.5 Hz; the chunks before the arm leaves the ready pose, the only ones that
# depend on the colour word) drawn 4x as often in every row that trains on actions (implicit/1 fits maps, not
# actions; reproduce.py runs it through distill.py). Measured (120 trials, 12 training-colour layouts): with the
# plain frame mix the baseline went to the same side for orange vs black (approach 83% / 80%, 2 seeds); oversampled:
# 94/97/84/79% (seeds 0-3; orange/black still fails). The baseline: with the expert's ready pose above both cubes
# (sim.py), 4000 steps (lr 1e-3 cosine to 1e-4 over 5000): 89/102 approach, 94/102 grasp on known colours
# (learning-check layouts, one run); with the direct approach it went to one side whatever colour was named
# (approach 50%). Now 2500 steps over 3125 (the same 1.25 ratio; the main job's time budget): with counterpart
# scenes on the leaner preset the learning check held on 7 of 7 seeds at 4000 steps and on 7 of 7 at 2500 (grasp
# 75-100% at 2500, 90.8-100% at 4000; README "Learning check over seven training seeds"). Its continuations keep
# 100 steps (the main job's time budget).
EARLY = dict(early_frames=20, early_repeat=4)
TASKS = {
    "pickplace-multicolor": {
        "baseline/adapt": EARLY,
        "baseline/task": dict(EARLY, steps=2500, decay_steps=3125),
        "control/implicit": dict(EARLY, steps=100),
        "implicit/2": dict(EARLY, steps=100),
        "explicit/fusion": EARLY,
        "explicit/hidden": EARLY,
        "control/explicit": EARLY,
    },
}

# ---- The seed-and-trial study (reproduce.py --study): what it changes, on top of the rows above ----
# Seeds: 6 for the claims-table comparisons (3 seeds gave the seed-level t interval 2 degrees of freedom, and the
# bootstrap alone over-called a seed-dependent null effect 15 % of the time); the multicolour lineage on the first 3.
# Trials: one sampled layout each (sim.sampled_eval_layouts), not 100 trials on 4 layouts (intra-layout correlation
# 0.55: ~7 independent outcomes). lambda_guide: the thesis gives none, so implicit runs at 1, 10 and 100 (the guide
# term's share of the cloth stage-2 validation loss in the committed study: 48 / 88 / 99 %). Multicolour
# continuations: 500 steps = 20 % of its 2500-step baseline, the thesis's 3K on 15K share (800 of 4000 before the
# main job's time budget shortened that baseline; the main job keeps 100).
STUDY = dict(seeds=(0, 1, 2, 3, 4, 5), multicolour_seeds=3, trials=64, layouts="sampled",
             lambdas=(10.0, 100.0), multicolour_continuation_steps=500)
# Its explicit stage (every fused run, the hidden control, control4k and the controls alike, on cloth-corner-box and
# for the multicolour positive controls and their control4k; a departure from §8.3.2's 4K steps at 5e-5 from the
# implicit checkpoint; measured on cloth only): from the stage-1 checkpoint, 1000 steps at batch 16, lr 1e-3 cosine
# to 1e-4 over 2000; in the runs that fuse a G, a quarter of the samples hide Z and U from the action transformer
# (vision_dropout), so the fusion must learn to read G (runs without G keep every sample: dropping would only starve
# them). Measured (results/pilot-controls, 64 sampled layouts, Target ID): as a 400-step 5e-5 continuation the
# positive control sat where control4k did (72% vs 72%); at 1500 steps without vision_dropout it lifted six seeds'
# mean +7.0 points, but seeds 2 and 4 ignored their G (steered toward another corner: 0 and -6 points); with
# vision_dropout 0.25 seeds 0-5 all read it (steered: 0-12.5%; unsteered 84-100% vs 70-78% without G); 0.5 read it
# too but halved grasp; 750 steps left seed 2 half-reading (steered 55%). 1000 steps, not 1500, for the study's time
# budget: on the current preset and recipe both positive controls still read G on seeds 0-5 (selected 87.5-100%,
# steered 0-9.4%; concat 78-100%, steered 3-23%; results/pilot-explicit-1000), but in the whole study at 92dff98
# concat's seed 5 did not (46.9%, steered 23.4%; seeds 1 and 2 steered 23-25%), so its claims lost their positive
# control. So the concat runs (positive-concat and explicit-concat alike) hide Z and U from half their samples:
# seeds 1, 2, 5 then read G at 96.9 / 89.1 / 93.8% (steered 21.9 / 7.8 / 3.1%; at 0.35: 85.9 / 84.4 / 92.2%,
# steered 20.3 / 28.1 / 3.1%; results/pilot-concat-dropout); in the study at 44ba446 every seed then read it
# (89.1-96.9%, steered 3.1-21.9%). Validation and checkpoints every 250 steps, not 50 (the last validation is the
# one reported; the weights are the same, machinery.runs.dropout_noise).
STUDY_EXPLICIT = dict(init="distill", steps=1000, lr=1e-3, lr_min=1e-4, decay_steps=2000, warmup=20, batch_size=16,
                      val_every=250, save_every=250, vision_dropout=0.25, vision_dropout_concat=0.5)
