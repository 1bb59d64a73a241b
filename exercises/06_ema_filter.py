"""Exercise 6: The EMA filter on the arm (§9; `robot.py` `Controller.tick`).

A policy's chunk jitters; the EMA on the IK solution trades smoothness for lag. On the emulated bus:

Then: give the arm a moving target (a straight line over the chunk) and measure the lag each alpha costs; the EMA
runs at 30 Hz on chunks a 7.5 Hz policy planned (eval.py interpolates them on the real arm). Which alpha would you
choose, and what else (`max_speed_rad_s`) limits each tick's move?

Run it from any folder: python exercises/06_ema_filter.py
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # the repository root

import numpy as np
from robot import (DEFAULT_CALIBRATION, REST_Q, ControlConfig, Controller, EmulatedSO101, FeetechBus, SO101, fk,
                   pose_to_ee6d)
rng = np.random.default_rng(0)
target = pose_to_ee6d(fk(REST_Q + [0.4, 0.2, -0.2, 0.0, 0.3]), 0.0)     # one pose a few cm from rest, jaws open
chunk = np.repeat(target[None], 60, 0)                                 # 2 s at 30 Hz ...
chunk[:, :3] += rng.normal(0, 0.003, (60, 3))                          # ... with 3 mm of jitter on xyz
jitter = {"chunk": np.linalg.norm(np.diff(chunk[15:, :3], axis=0), axis=1).mean()}   # m per tick, put in
for alpha in (1.0, 0.5, 0.2):                                          # thesis §9: q <- alpha q_ik + (1 - alpha) q
    emu = EmulatedSO101(seed=0)
    with SO101(FeetechBus(emu), DEFAULT_CALIBRATION) as arm:
        arm.connect()
        res = Controller(arm, ControlConfig(ema_alpha=alpha)).run_chunk(chunk, emu.advance)
    ee = np.array([fk(r["q_cmd"])[:3, 3] for r in res[15:]])           # commanded gripper position, settled
    jitter[alpha] = np.linalg.norm(np.diff(ee, axis=0), axis=1).mean()  # m moved per tick while holding still
    print(f"alpha {alpha}: commanded EE moves {jitter[alpha] * 1e3:.2f} mm per tick, mean offset "
          f"{np.linalg.norm(ee.mean(0) - target[:3]) * 1e3:.2f} mm")
print(f"the chunk itself moves {jitter['chunk'] * 1e3:.2f} mm per tick")
assert abs(jitter[1.0] - jitter["chunk"]) < 0.1 * jitter["chunk"]         # alpha 1: the jitter passes through
assert jitter[1.0] > jitter[0.5] > jitter[0.2]                          # a smaller alpha smooths more
