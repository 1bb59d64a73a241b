"""Exercise 7: Staged metrics (§8.4.2, §9, Table 18; `eval.py`).

The thesis's point that identification and manipulation are dissociable, in numbers:

Then: the two Grasp | ID intervals overlap. How many trials would it take to separate 39.3% from 66.7%? Read
`hierarchical_bootstrap` and `seed_t_interval` (machinery/study_stats.py), and the seed-and-trial study under the
README's Results for what its seeds and trials could and could not separate.

Run it from any folder: python exercises/07_staged_metrics.py
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # the repository root

from eval import ci_text, summarise, validate_trial, wilson


def model_trials(model, target_id, grasp, placement):                 # per-trial stage scores, 16 trials each
    return [validate_trial(dict(model=model, task="cloth-corner-box", config=1 + i // 4, trial=i % 4,
                                target_id=t, grasp=g, placement=p))
            for i, (t, g, p) in enumerate(zip(target_id, grasp, placement))]


# Table 18's two guidance rows, as trial records: explicit selected-layer 14 IDs, grasp score 5.5, 11 placements;
# implicit 12 IDs, grasp score 8, 12 placements (where in the 16 trials each outcome fell is not given: any order)
trials = model_trials("selected", [1] * 14 + [0] * 2, [1] * 5 + [0.5] + [0] * 10, [1] * 11 + [0] * 5) + \
    model_trials("implicit", [1] * 12 + [0] * 4, [1] * 8 + [0] * 8, [1] * 12 + [0] * 4)
s = summarise(trials)
for m in ("selected", "implicit"):
    box = s[m]["cloth-corner-box"]
    ci = wilson(box["totals"]["grasp"], box["totals"]["target_id"])           # Wilson 95%, as eval.py reports
    print(f"{m}: Target ID {box['rates']['target_id']:.1%}, Grasp | ID {box['grasp_given_id']:.1%}{ci_text(ci)}, "
          f"uncredited placement {box['uncredited_placement']:g}/16")
assert round(s["selected"]["cloth-corner-box"]["grasp_given_id"], 3) == 0.393        # Table 18: 39.3%
assert round(s["implicit"]["cloth-corner-box"]["grasp_given_id"], 3) == 0.667        # Table 18: 66.7%
assert s["implicit"]["cloth-corner-box"]["uncredited_placement"] == 4                 # Table 18: 4/16
