"""Exercise 8: A regime is a row (§6.3, §7.2; `train.py` `REGIMES`).



Then: which rows train the same parameters, so that their difference is the guidance alone? What does
`explicit/hidden` control for? Run the commands under "Training regimes" above with `--steps 4` and read the
parameter table each run prints.

Run it from any folder: python exercises/08_regime_table.py
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # the repository root

import train
print(train.regime_table())                                  # the table train.py prints at start-up
