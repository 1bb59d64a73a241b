"""The study's inference (machinery/study_stats.py) against independent references: Student t quantiles from the
published tables, a paired t interval and a detectable effect computed by hand, the design effect of layouts on
hand-made data, the one verdict rule on each of its branches, and a simulation showing why a difference must clear
both interval kinds: with 3 seeds and a seed-dependent effect of mean 0, the bootstrap alone over-calls."""
import numpy as np
import pytest

import eval as ev
from machinery import study_stats as ss


@pytest.mark.parametrize("df, q975, q80", [(1, 12.706, 1.376), (2, 4.303, 1.061), (5, 2.571, 0.920),
                                           (10, 2.228, 0.879), (30, 2.042, 0.854)])
def test_t_quantiles_match_the_published_table(df, q975, q80):
    # two-sided 95 % and one-sided 80 % critical values of Student's t (any statistics table, 3 decimals)
    assert ss.t_quantile(0.975, df) == pytest.approx(q975, abs=5e-4)
    assert ss.t_quantile(0.80, df) == pytest.approx(q80, abs=5e-4)
    assert ss.t_cdf(-ss.t_quantile(0.975, df), df) == pytest.approx(0.025, abs=1e-9)


def test_seed_t_interval_by_hand():
    mean, ci, mde = ss.seed_t_interval([0.1, 0.2, 0.3])      # mean 0.2, sd 0.1, se 0.1 / sqrt(3)
    se = 0.1 / 3 ** 0.5
    assert mean == pytest.approx(0.2) and ci == pytest.approx([0.2 - 4.3027 * se, 0.2 + 4.3027 * se], abs=1e-4)
    assert mde == pytest.approx((4.3027 + 1.0607) * se, abs=1e-4)
    assert ss.seed_t_interval([0.3]) == (0.3, None, None)     # one seed: no interval over seeds
    assert ss.seed_t_interval([None, 0.1, 0.3])[0] == pytest.approx(0.2)   # a seed with no value is left out


def test_layout_design_effect_by_hand():
    rec = lambda cfg, x, seed=0: dict(model="m", train_seed=seed, config=cfg, target_id=x)
    fixed = [rec(0, 1)] * 4 + [rec(1, 0)] * 4                 # the outcome is the layout's: ICC 1
    d = ss.layout_design_effect(fixed, "target_id")
    assert d["icc"] == pytest.approx(1.0) and d["design_effect"] == pytest.approx(4.0)
    assert d["effective_trials_per_cell"] == pytest.approx(2.0) and d["extreme_cells"] == 2 and d["cells"] == 2
    mixed = [rec(0, x) for x in (1, 0, 1, 0)] + [rec(1, x) for x in (0, 1, 0, 1)]   # layouts alike: ICC 0
    d = ss.layout_design_effect(mixed, "target_id")
    assert d["icc"] == 0.0 and d["design_effect"] == 1.0 and d["extreme_cells"] == 0
    # sampled layouts that repeat (multicolour: a pair and side per trial): trials cluster by the recorded layout,
    # not by their one-trial-each config names
    same = [dict(rec(f"s{i}", int(i < 4)), cluster="L" if i < 4 else "R") for i in range(8)]
    d = ss.layout_design_effect(same, "target_id")
    assert d["layouts"] == 2 and d["icc"] == pytest.approx(1.0) and d["design_effect"] == pytest.approx(4.0)
    trials = [dict(variant="m", task="pickplace-multicolor", train_seed=0, eval_config=f"s{i}", trial=0,
                   layout=dict(side="L" if i < 4 else "R"), approach=int(i < 4), grasp=0, wrong_cube=0,
                   commanded="red", distractor="blue", side="L" if i < 4 else "R") for i in range(8)]
    assert {r["cluster"] for r in ss.study_records(dict(trials=trials), ev.SPEC)["pickplace-multicolor"]} == \
        {'{"side": "L"}', '{"side": "R"}'}
    # and the bootstrap draws layouts, not trials: one seed, layout L always identified, R never (4 trials each),
    # so a replicate holds 0, 4 or 8 identified trials of 8; drawn as trials it would take every count 0..8
    recs = ss.study_records(dict(trials=trials), ev.SPEC)["pickplace-multicolor"]
    boot = ss.hierarchical_bootstrap(recs, ev.SPEC, reps=400).boot["m"][:, 0]
    assert set(np.round(boot, 6)) <= {0.0, 0.5, 1.0} and 0.5 in set(np.round(boot, 6))
    loose = ss.hierarchical_bootstrap([{k: v for k, v in r.items() if k != "cluster"} for r in recs], ev.SPEC,
                                      reps=400).boot["m"][:, 0]
    assert len(set(np.round(loose, 6))) > 3


def comparison(diff, ci, t95):
    sig = (ci[0] > 0 or ci[1] < 0) and (t95[0] > 0 or t95[1] < 0)
    return dict(diff=diff, ci95=ci, excludes_0=ci[0] > 0 or ci[1] < 0, t95=t95, significant=sig, mde80=0.05)


def test_one_verdict_rule_on_every_branch():
    null = comparison(0.01, [-0.02, 0.03], [-0.05, 0.04])
    assert ss.claim_verdict(null, 1, None).startswith("cannot test: no positive control")
    assert ss.claim_verdict(null, 1, 0.03).startswith("cannot test: the positive control's lift (3.0")   # 3 < 4
    assert ss.claim_verdict(null, 1, 0.20) == "not reproduced here: effects above 4.0 points excluded"
    assert ss.claim_verdict(null, -1, 0.20) == "not reproduced here: effects above 5.0 points excluded"
    assert ss.claim_verdict(null, 0, 0.20) == "not reproduced here: effects above 5.0 points excluded"
    up = comparison(0.10, [0.05, 0.15], [0.02, 0.18])
    assert ss.claim_verdict(up, 1, None) == "supports the direction"      # a positive finding needs no control
    assert ss.claim_verdict(up, -1, None) == "opposite direction" and ss.claim_verdict(up, 0, None) == "differs"
    boot_only = comparison(0.10, [0.05, 0.15], [-0.02, 0.22])             # the t interval reaches 0
    assert not boot_only["significant"] and ss.claim_verdict(boot_only, 1, None).startswith("cannot test")
    assert ss.claim_verdict(None, 1, 0.2) == "cannot test: not in this study"
    # a fused variant's comparison while G without the answer moves the metric by itself: never read
    assert ss.claim_verdict(up, 1, 0.2, shift=-0.39).startswith("cannot test: G without the answer moves this "
                                                                "metric by -39.0 points")


def test_negative_shift_guards_only_the_comparisons_with_a_fusion():
    """The negative control significantly below control4k (-39 points, both intervals) blocks the fused rows of the
    claims table and leaves implicit - control to the usual rule; a non-significant negative blocks nothing."""
    entry = lambda diff, ci, t95: {m: comparison(diff, ci, t95) for m in ("target_id", "grasp", "grasp_given_id",
                                                                          "final")}
    neg, null, lift = entry(-0.39, [-0.5, -0.3], [-0.55, -0.2]), entry(0.0, [-0.02, 0.02], [-0.03, 0.03]), \
        entry(0.3, [0.2, 0.4], [0.15, 0.45])
    t = {"vs": {"control4k": {"negative-selected": neg, "positive-selected": lift, "explicit-selected": null,
                              "explicit-concat": null},
                "control": {"implicit": null, "explicit-selected": null}},
         "pairs": {"explicit-selected - explicit-concat": null, "explicit-selected - negative-point-selected": null}}
    assert ss.negative_shift(t, "target_id") == pytest.approx(-0.39)
    rows = {r[0]: r[3] for r in ss.claims_table({"cloth-corner-box": t})}
    fused = [c for c, _, task, v, ref, _, _ in ss.CLAIMS if task == "cloth-corner-box" and
             (v.startswith(ss.FUSED) or ref.startswith(ss.FUSED))]
    gated = [c for c in fused if "gate" in c.lower()]                   # not in this table: said so instead
    assert gated and all(rows[c] == "cannot test: not in this study" for c in gated)
    assert len(fused) > 3 and all(rows[c].startswith("cannot test: G without the answer") for c in fused
                                  if c not in gated)
    implicit = next(c for c, _, _, v, ref, _, _ in ss.CLAIMS if (v, ref) == ("implicit", "control"))
    assert rows[implicit] == "not reproduced here: effects above 3.0 points excluded"   # lift 15 >= 3
    t["vs"]["control4k"]["negative-selected"] = null
    assert ss.negative_shift(t, "target_id") is None
    rows = {r[0]: r[3] for r in ss.claims_table({"cloth-corner-box": t})}
    assert not any(r.startswith("cannot test: G without") for r in rows.values())


def test_positive_lift_needs_every_positive_control_significant():
    lift = lambda lo, t_lo, sig=True: {"target_id": dict(diff=0.3, ci95=[lo, 0.4], t95=[t_lo, 0.5], significant=sig)}
    t = {"vs": {"control4k": {"positive-selected": lift(0.2, 0.1), "positive-concat": lift(0.25, 0.15),
                              "explicit-concat": lift(-0.1, -0.2, False)}}}
    assert ss.positive_lift(t, "target_id") == pytest.approx(0.1)       # the smallest lower end of both kinds
    t["vs"]["control4k"]["positive-concat"] = lift(0.25, -0.05, False)
    assert ss.positive_lift(t, "target_id") is None
    assert ss.positive_lift({"vs": {"control": {}}}, "target_id") is None


def test_both_intervals_keep_a_seed_dependent_null_effect_near_five_percent():
    """3 seeds x 100 trials, two variants on the same trials (one uniform draw per trial decides both, as shared
    layouts and trial seeds do in the study); the variant's effect is N(0, 8 points) per seed, so its
    mean effect is 0. The percentile bootstrap alone calls it significant far more often than 5 %; requiring the
    seed-level t interval as well brings the rate back to about 5 % (the t interval is exact for normal seeds)."""
    rng = np.random.default_rng(0)
    sims, boot_calls, both_calls = 120, 0, 0
    for _ in range(sims):
        recs = []
        for seed in range(3):
            p = rng.uniform(0.4, 0.8)                                   # each seed's own base rate
            effect = rng.normal(0.0, 0.08)
            u = rng.random(100)                                         # the same trials for both (paired)
            for v, rate in (("control4k", p), ("explicit-selected", np.clip(p + effect, 0, 1))):
                for i in range(100):
                    t = int(u[i] < rate)
                    recs.append(dict(model=v, task="cloth-corner-box", config=i % 4, trial=i // 4, train_seed=seed,
                                     target_id=t, grasp=t * 0.5, placement=t))
        bs = ss.hierarchical_bootstrap(recs, ev.SPEC, reps=400, rng_seed=int(rng.integers(1 << 30)))
        d = ss.differences(bs, "control4k")["explicit-selected"]["target_id"]
        boot_calls += d["excludes_0"]
        both_calls += d["significant"]
    assert boot_calls / sims > 0.10, boot_calls                       # the over-call the rule guards against
    assert both_calls / sims <= 0.10, both_calls                      # ~5 %: 6 of 120 expected


def test_miss_kinds_by_hand():
    """Five cloth trials: a hit, a wrong corner, two short reaches (nearest the target, past 5 cm) and one that never
    came down; a record without the attempt fields (an older study.json) is left out."""
    from machinery.study_stats import miss_kinds
    T = lambda tid, near, cm, v="a": dict(variant=v, target_id=tid, target_corner=2, nearest_corner=near,
                                         attempt_to_target_cm=cm)
    k = miss_kinds([T(1, 2, 1.0), T(0, 0, 20.0), T(0, 2, 6.0), T(0, 2, 7.5), T(0, None, None),
                    dict(variant="a", target_id=0)])
    assert k == {"a": dict(trials=5, misses=4, wrong_corner=1, short_reach=2, no_attempt=1, median_cm=6.75)}
    # a variant that never came down: no distance to take the median of, and no working list left behind
    assert miss_kinds([T(0, None, None, "b")]) == {"b": dict(trials=1, misses=1, wrong_corner=0, short_reach=0,
                                                             no_attempt=1, median_cm=None)}


def test_the_committed_control_pilot_recomputes_from_its_trial_logs():
    """results/pilot-controls/sampled (the README's "Seed-and-trial study" lead): every file holds the same 64
    sampled layouts, and the six-seed paired difference positive - no guidance the README quotes (+7.0 points,
    seed-level t interval [+1.1, +13.0]) and the steering drop (-20.3) follow from the trial logs alone."""
    import json
    import os
    folder = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results", "pilot-controls",
                          "sampled")
    logs = {f[:-6]: [json.loads(x) for x in open(os.path.join(folder, f))] for f in os.listdir(folder)}
    plan = [r["layout"] for r in logs["no-guidance-s0"]]
    assert len(plan) == 64 and len({json.dumps(p, sort_keys=True) for p in plan}) == 64
    assert all([r["layout"] for r in recs] == plan for recs in logs.values())
    tid = lambda name: 100 * np.mean([r["target_id"] for r in logs[name]])
    lift = [tid(f"positive-selected-s{s}") - tid(f"no-guidance-s{s}") for s in range(6)]
    mean, (lo, hi), _ = ss.seed_t_interval(np.array(lift))
    assert (round(mean, 1), round(lo, 1), round(hi, 1)) == (7.0, 1.1, 13.0)
    steer = [tid(f"positive-selected-s{s}-steered") - tid(f"positive-selected-s{s}") for s in range(6)]
    assert round(float(np.mean(steer)), 1) == -20.3 and steer[2] == 0.0
    assert all(r.get("steer") == "oracle-other-corner" for n, recs in logs.items() if n.endswith("-steered")
               for r in recs)


def test_steering_check_is_its_own_table_and_never_a_lift():
    """A positive control and its steered evaluation on 3 seeds x 8 trials (hand-made outcomes): the steering table
    holds steered - unsteered per seed (seed 0 reads G: 8/8 -> 0/8; seed 1 half: 8/8 -> 4/8; seed 2 ignores it:
    4/8 both), and the steered variant never enters the comparisons with control4k that positive_lift reads."""
    hits = {("positive-selected", 0): 8, ("positive-selected", 1): 8, ("positive-selected", 2): 4,
            ("positive-selected-steered", 0): 0, ("positive-selected-steered", 1): 4,
            ("positive-selected-steered", 2): 4, ("control4k", 0): 4, ("control4k", 1): 4, ("control4k", 2): 4}
    trials = [dict(variant=v, task="cloth-corner-box", train_seed=s, eval_config=i, trial=0, target_id=int(i < k),
                   grasp=0.5 * (i < k), placement=0) for (v, s), k in hits.items() for i in range(8)]
    table = ss.study_table(dict(trials=trials), ev.SPEC, reps=200)["cloth-corner-box"]
    assert ss.study_refs("positive-selected-steered") == ["positive-selected"]
    assert [round(100 * x) for x in ss.per_seed_diffs(table, "positive-selected-steered", "positive-selected")] == \
        [-100, -50, 0]
    d = table["steering"]["positive-selected-steered"]["target_id"]
    assert d["diff"] == pytest.approx((8 - 20) / 24) and d["seed_mean"] == pytest.approx((-1 - 0.5 + 0) / 3)
    assert "positive-selected-steered" not in table["vs"]["control4k"]
    assert set(table["vs"]["control4k"]) == {"positive-selected"}
    md = ss.study_markdown(dict(trials=trials, config={}), {"cloth-corner-box": table})
    assert "Steering check" in md and "-100.0 / -50.0 / +0.0" in md


def test_the_vision_dropout_pilot_recomputes_from_its_trial_logs():
    """results/pilot-controls/vision-dropout (README "Seed-and-trial study", recipe.STUDY_EXPLICIT): the same 64
    layouts as the second pilot; over six seeds the positive control with vision dropout lifts Target ID over the
    no-guidance runs by +21.9 points (t [+17.0, +26.7]) and steering its G costs -90.9 (t [-99.3, -82.5]), every
    seed's steered run below 15%."""
    import json
    import os
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results", "pilot-controls")
    read = lambda sub, name: [json.loads(x) for x in open(os.path.join(root, sub, name + ".jsonl"))]
    plan = [r["layout"] for r in read("sampled", "no-guidance-s0")]
    for f in os.listdir(os.path.join(root, "vision-dropout")):
        assert [r["layout"] for r in read("vision-dropout", f[:-6])] == plan, f
    tid = lambda sub, name: 100 * np.mean([r["target_id"] for r in read(sub, name)])
    lift = [tid("vision-dropout", f"vd25-pos-s{s}") - tid("sampled", f"no-guidance-s{s}") for s in range(6)]
    steer = [tid("vision-dropout", f"vd25-pos-s{s}-steered") - tid("vision-dropout", f"vd25-pos-s{s}")
             for s in range(6)]
    for d, want in ((lift, (21.9, 17.0, 26.7)), (steer, (-90.9, -99.3, -82.5))):
        mean, (lo, hi), _ = ss.seed_t_interval(np.array(d))
        assert (round(mean, 1), round(lo, 1), round(hi, 1)) == want
    assert min(lift) > 10 and max(tid("vision-dropout", f"vd25-pos-s{s}-steered") for s in range(6)) < 15


def test_the_committed_study_holds_the_readme_figures():
    """results/study/study.json (README "Seed-and-trial study"): six training seeds, each variant and seed on the
    same 64 layouts of their own (>= 50 distinct); every per-seed Target ID in the README's cloth table and every
    stored seed-level t interval of Target ID and grasp follow from the trials alone (numpy means of the trial
    outcomes, not the stored table), the positive controls' lift over control4k is significant by both interval
    kinds and is the one the prose quotes, the README's claims table is claims_table of the stored table, row for
    row, and the lift holds again on training seeds 6 and 7 (results/study/seeds-6-7)."""
    import json
    import os
    from machinery.tables import markdown_table
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    study = json.load(open(os.path.join(root, "results", "study", "study.json")))
    readme = open(os.path.join(root, "README.md"), encoding="utf-8").read()
    cells = {}
    for r in study["trials"]:
        cells.setdefault((r["task"], r["variant"], r["train_seed"]), []).append(r)
    cloth = {k[1:]: v for k, v in cells.items() if k[0] == "cloth-corner-box"}
    seeds = sorted({s for _, s in cloth})
    assert seeds == [0, 1, 2, 3, 4, 5]
    plan = lambda recs: [json.dumps(r["layout"], sort_keys=True) for r in sorted(recs, key=lambda r: r["eval_config"])]
    one = plan(cloth[("control4k", 0)])
    assert len(one) == 64 and len(set(one)) >= 50
    assert all(plan(recs) == one for recs in cloth.values())
    assert all(len(cloth[(v, s)]) == 64 for v, _ in cloth for s in seeds)
    rate = lambda task, v, s, m: float(np.mean([r[m] for r in cells[(task, v, s)]]))
    for v in {v for v, _ in cloth}:                       # the README's cloth table: "| v | x% B[..] | per seed |"
        per_seed = " / ".join(f"{100 * rate('cloth-corner-box', v, s, 'target_id'):.1f}" for s in seeds)
        assert f"| {v} | {100 * np.mean([rate('cloth-corner-box', v, s, 'target_id') for s in seeds]):.1f}% B[" \
            in readme and f"| {per_seed} |" in readme, v
    table = study["table"]
    for task, t in table.items():                          # every stored t interval, recomputed from the trials
        for ref, comp in t["vs"].items():
            for v, d in comp.items():
                for m in ("target_id", "grasp"):
                    s_ = [s for s in sorted({k[2] for k in cells if k[:2] == (task, v)}) if (task, ref, s) in cells]
                    mean, ci, _ = ss.seed_t_interval(np.array([rate(task, v, s, m) - rate(task, ref, s, m)
                                                               for s in s_]))
                    assert d[m]["seed_mean"] == pytest.approx(mean, abs=1e-9), (task, v, ref, m)
                    assert d[m]["t95"] == pytest.approx(ci, abs=1e-9), (task, v, ref, m)
    lift = {v: d["target_id"] for v, d in table["cloth-corner-box"]["vs"]["control4k"].items()
            if v.startswith(ss.POSITIVE)}
    assert set(lift) == {"positive-concat", "positive-selected"}
    flat = " ".join(readme.split())                       # the prose's headline figures, as the README gives them
    for v, d in lift.items():                             # each lift and whether both intervals exclude 0
        said = f"{ss.pts(d['diff'], True)}{' points' if v == 'positive-selected' else ''} " \
               f"(t [{ss.pts(d['t95'][0], True)}, {ss.pts(d['t95'][1], True)}]" + \
               ("" if d["significant"] else ", not significant") + ")"
        assert said in flat, said
    floor = ss.positive_lift(table["cloth-corner-box"], "target_id")
    if floor is not None:                                 # every positive control lifted: the size it can see
        assert f"The smallest lower end of those lifts, {ss.pts(floor)} points" in flat
    else:                                                 # one did not: the rule reads no null result
        assert "not reproduced" not in " ".join(r[3] for r in ss.claims_table(table))
        assert "so no comparison of this study reads \"not reproduced\"" in flat
    assert markdown_table(["thesis claim (table)", "thesis numbers", "this study (points)", "verdict"],
                          [list(r) for r in ss.claims_table(table)]) in readme
    # the lift checked again on training seeds 6 and 7 (results/study/seeds-6-7), on the same 64 layouts
    more = json.load(open(os.path.join(root, "results", "study", "seeds-6-7", "study.json")))
    extra = {}
    for r in more["trials"]:
        extra.setdefault((r["variant"], r["train_seed"]), []).append(r)
    assert sorted({s for _, s in extra}) == [6, 7] and all(plan(recs) == one for recs in extra.values())
    tid = {k: 100 * float(np.mean([r["target_id"] for r in recs])) for k, recs in extra.items()}
    for v, said in (("positive-selected", "positive-selected identified"), ("positive-concat", "positive-concat")):
        assert all(tid[(v, s)] - tid[("control4k", s)] > 25 for s in (6, 7))
        assert f"{said} {tid[(v, 6)]:.1f}% and {tid[(v, 7)]:.1f}%" in " ".join(readme.split()), v
    assert f"control4k's {tid[('control4k', 6)]:.1f}% and {tid[('control4k', 7)]:.1f}%" in " ".join(readme.split())
