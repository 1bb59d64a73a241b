"""Machinery, not the thesis: robot.py's real-arm subcommands (ping, read, calibrate, torque-off) on a serial port
or on the emulated servos (`--port emulated`), and the bounds of its other flags. robot.py parses the command line
(machinery/cli.py's OneLineParser: a usage error is one line, exit code 2), then calls check_command, arm_command.
"""
import math

import numpy as np

from machinery.calibration import DEFAULT_CALIBRATION, load_calibration, raw_to_joints, save_calibration
from machinery.feetech import FeetechBus
from machinery.so101_arm import SO101
from machinery.so101_emulator import EmulatedSO101

# The demo keeps every tick's result (about 2 KB: measured 44 MB for 20,000 ticks) and steps one emulated bus cycle
# per tick (about 1 ms), so 100,000 ticks (55 minutes of motion at 30 Hz) take ~220 MB and ~90 s; more is refused
# before its chunk is allocated (10**8 ticks asked for 3.7 GiB).
MAX_DEMO_TICKS = 100_000


def check_command(args, usage_error):
    """robot.py's flags before any work or allocation; usage_error(message) ends the command line (one line, exit
    code 2). demo: --emulated (it never drives a real arm), 1 <= --ticks <= MAX_DEMO_TICKS, --drop in 0..1; ik: a
    finite --rot-weight >= 0 (m per rad; 0 = position only), also when it would be unused (no --rot6d)."""
    if args.cmd == "demo":
        if not args.emulated:
            usage_error("demo needs --emulated: it runs on the emulated bus and never drives a real arm")
        if not 1 <= args.ticks <= MAX_DEMO_TICKS:
            usage_error(f"demo --ticks {args.ticks} is out of range; give 1 to {MAX_DEMO_TICKS:,} (each tick's result "
                        f"is kept: ~2 KB, ~1 ms)")
        if not 0.0 <= args.drop <= 1.0:
            usage_error(f"demo --drop {args.drop} is out of range; give a fraction from 0 to 1")
    if args.cmd == "ik" and not (0.0 <= args.rot_weight < math.inf):
        usage_error(f"ik --rot-weight {args.rot_weight} must be a finite number >= 0 (m per rad; 0 = position only)")


def arm_command(cmd, port, calibration, usage_error):
    """Run `cmd` ("ping", "read", "calibrate" or "torque-off") on `port` (a serial device, or "emulated": the
    emulated servos, calibrated with DEFAULT_CALIBRATION for read); calibration is the --calibration path (read:
    shown in deg/rad; calibrate: written) or None; usage_error(message) ends the command line. Returns (q (5,) rad,
    gripper opening) for a calibrated read (robot.py prints its pose), else None."""
    cal = load_calibration(calibration) if cmd == "read" and calibration else None
    if port == "emulated":                                           # emulated servos, calibrated with the default
        arm = SO101(FeetechBus(EmulatedSO101()), cal or (DEFAULT_CALIBRATION if cmd == "read" else None))
    else:
        arm = SO101(FeetechBus(port), cal)
    if cmd == "ping":
        for name, v in arm.handshake().items():
            print(f"{name:14s} id {v['id']} model {v['model']} firmware {v['firmware']} "
                  f"{v['voltage_V']:.1f} V status {v['status'] or 'ok'}")
    elif cmd == "torque-off":
        arm.disconnect()
        print("torque off on ids 1..6")
    elif cmd == "read":
        raw = arm.read_raw()
        print("raw", raw.tolist())
        if arm.cal:
            q, g = raw_to_joints(raw, arm.cal)
            print("deg", np.degrees(q), "gripper", round(100 * g, 1))
            print("rad", q)
            return q, g
    elif cmd == "calibrate":
        if not calibration:
            usage_error("calibrate needs --calibration FILE to write the result to")
        from machinery.files import check_output_path
        check_output_path("--calibration", calibration)             # before the arm is moved by hand, not after
        with arm:
            arm.handshake()
            save_calibration(arm.calibrate(), calibration)
            print(f"wrote {calibration}")
    return None
