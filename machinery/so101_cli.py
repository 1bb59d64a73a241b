"""Machinery, not the thesis: robot.py's real-arm subcommands (ping, read, calibrate, torque-off) on a serial port
or on the emulated servos (`--port emulated`). robot.py parses the command line and calls arm_command.
"""
import numpy as np

from machinery.calibration import DEFAULT_CALIBRATION, load_calibration, raw_to_joints, save_calibration
from machinery.feetech import FeetechBus
from machinery.so101_arm import SO101
from machinery.so101_emulator import EmulatedSO101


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
        with arm:
            arm.handshake()
            save_calibration(arm.calibrate(), calibration)
            print(f"wrote {calibration}")
    return None
