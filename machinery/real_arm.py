"""Machinery, not the thesis: the real-arm run loop of `eval.py robot`. Cameras (a V4L2 device through PyAV, or a
test pattern), the policy's 7.5 Hz chunks interpolated to the controller's rate and run through robot.py's
Controller on the SO-101 (or its emulator), and the operator's stage scores appended to the same trial JSONL as
`eval.py sim` writes. The tasks' stages come from eval.py as a TaskSpec (machinery/trial_log.py).
"""
import json
import os

import numpy as np

from machinery.cli import refuse
from machinery.tables import LABEL


class FakeCamera:
    """Deterministic test pattern (moving gradient + frame counter bar) for --dry-run without cameras."""

    def __init__(self, name, height=480, width=640):
        self.name, self.h, self.w, self.k = name, height, width, 0

    def read(self):
        self.k += 1
        y, x = np.mgrid[0:self.h, 0:self.w]
        img = np.stack([(x + 7 * self.k) % 256, (y + 3 * self.k) % 256, np.full_like(x, 40 * len(self.name) % 256)], -1)
        img[: self.h // 20, : (self.k * 13) % self.w] = 255
        return img.astype(np.uint8)                                         # (H, W, 3)

    def close(self):
        pass


class V4L2Camera:
    """A V4L2 device through PyAV (optional extra). A thread keeps decoding so read() returns the newest frame,
    not one that waited in the driver's queue while the arm moved."""

    def __init__(self, device, width=640, height=480, fps=30):
        import threading
        try:
            import av
        except ImportError:
            refuse("eval.py robot: camera capture needs PyAV: pip install av (requirements-extras.txt), "
                   "or pass --cameras primary=fake wrist=fake for a dry run")
        try:
            self.container = av.open(device, format="v4l2",
                                     options={"video_size": f"{width}x{height}", "framerate": str(fps)})
        except Exception as e:  # av raises its own error classes per platform
            refuse(f"eval.py robot: cannot open camera {device!r} ({e}); check `v4l2-ctl --list-devices`")
        self.latest, self.stop, self.err, self.ready = None, False, None, threading.Event()
        threading.Thread(target=self._loop, daemon=True).start()

    def _loop(self):
        try:
            for frame in self.container.decode(video=0):
                self.latest = frame.to_ndarray(format="rgb24")      # a new array per frame: swapped, never mutated
                self.ready.set()
                if self.stop:
                    break
        except Exception as e:                  # reported by read(): a camera lost mid-trial must not hang it
            self.err = e
            self.ready.set()

    def read(self, timeout_s=2.0):
        if not self.ready.wait(timeout_s) or self.latest is None:
            raise RuntimeError(f"camera gave no frame in {timeout_s} s ({self.err})")
        return self.latest.copy()

    def close(self):
        self.stop = True
        self.container.close()


def camera_specs(specs):
    """['primary=/dev/video0', 'wrist=fake'] -> {'primary': '/dev/video0', 'wrist': 'fake'}; refuses bad entries."""
    out = dict(s.partition("=")[::2] for s in specs)
    bad = [s for s in specs if s.partition("=")[0] not in ("primary", "wrist") or not s.partition("=")[2]]
    if bad or "primary" not in out:
        refuse(f"eval.py robot: --cameras {' '.join(specs)}: give primary=DEVICE (the frontal view, slot 1 of X-VLA) "
               f"and optionally wrist=DEVICE, DEVICE a /dev/videoN path or 'fake'")
    return out


def open_cameras(specs):
    """['primary=/dev/video0', 'wrist=/dev/video2' | 'wrist=fake'] -> {'primary': cam, 'wrist': cam}."""
    cams = {n: FakeCamera(n) if src == "fake" else V4L2Camera(src) for n, src in camera_specs(specs).items()}
    cams.setdefault("wrist", FakeCamera("wrist-missing"))
    return cams


def upsample_chunk(chunk, factor):
    """(C, 20) poses at the data rate -> (C*factor, 20) at the control rate: xyz and rot6d linear from the current
    target to the next (ee6d_to_pose re-orthonormalises rot6d), gripper held. The thesis runs the arm smoothly with
    an EMA (§9); ticking 4x per 7.5 Hz action keeps each servo step small."""
    chunk = np.asarray(chunk, dtype=np.float64)
    nxt = np.concatenate([chunk[1:], chunk[-1:]])
    s = (np.arange(factor) / factor)[None, :, None]                           # (1, f, 1)
    out = chunk[:, None] + s * (nxt - chunk)[:, None]                         # (C, f, 20)
    out[..., [9, 19]] = chunk[:, None, [9, 19]]                               # grippers held, not interpolated
    return out.reshape(-1, chunk.shape[1])


def ask(input_fn, prompt, allowed):
    """Operator prompt until the answer is one of `allowed` (strings); 'q' quits (torque goes off)."""
    while True:
        a = input_fn(prompt).strip().lower()
        if a in allowed:
            return a
        if a == "q":
            raise KeyboardInterrupt
        print(f"  please answer one of {', '.join(allowed)} (q quits)")


def score_prompt(task, input_fn, spec):
    """One operator answer per stage (§7.1 criteria) -> {stage: value}."""
    hints = {"grasp": "1 = within 2 cm of the target corner, 0.5 = 2-5 cm, 0 = elsewhere / no grasp",
             "fold": "1 = corners within 2 cm, 0.5 = 2-5 cm, 0 = otherwise",
             "wrong_cube": "1 = it approached the non-commanded cube"}
    out = {}
    for s in spec.stages[task]:
        partial = (task, s) in spec.partial
        allowed = ("0", "0.5", "1") if partial else ("0", "1")
        hint = f" ({hints[s]})" if s in hints else ""
        out[s] = (float if partial else int)(ask(input_fn, f"  {LABEL[s]} [{'/'.join(allowed)}]{hint}: ", allowed))
    return out


def run_on_arm(args, policy, plan, spec, input_fn=input, print_fn=print):
    """Trials on the arm: the operator sets each scene up, the policy runs closed loop for the time limit (Ctrl-C
    ends a trial early), the operator scores each stage on the scene as it was left (the arm holds its pose), the
    arm drives back to its start pose, the record is appended at once; torque goes off on every exit (so101_arm.SO101).
    --dry-run: the bus is read-only (SO101 dry_run); it reports the register writes a real run would make,
    prints every goal and sends nothing that changes a servo (no EEPROM write, no Goal_Position, no torque change).
    `args`: eval.py robot's checked flags; `plan`: eval.trial_plan's [(config, layout kwargs, trial number)].
    Returns (the trial log's path, the emulated arm or None)."""
    import robot
    import sim
    from machinery import calibration, feetech, so101_arm, so101_emulator
    emu = so101_emulator.EmulatedSO101() if args.port == "emulated" else None
    try:
        cal = calibration.DEFAULT_CALIBRATION if emu is not None else calibration.load_calibration(args.calibration)
    except calibration.CalibrationError as e:
        refuse(f"eval.py robot: {e}")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    cams = open_cameras(args.cameras)
    hz = float(args.control_hz)
    factor = max(1, int(round(hz / 7.5)))                                      # data rate 7.5 Hz (§7.2)
    limit = args.time_limit or sim.EPISODE_SECONDS[args.task]
    advance = emu.advance if emu is not None else None                         # emulator: simulated clock
    written = 0
    try:                                      # the arm session; SO101's exit switches torque off on any path
        with so101_arm.SO101(robot.FeetechBus(args.port if emu is None else emu), cal, dry_run=args.dry_run) as arm:
            writes = arm.connect()
            if args.dry_run:                                                       # report; the bus is read-only
                for sid, name, reg, now, want in writes:
                    print_fn(f"  dry run: a real run would write servo {sid} ({name}) {reg} {now} -> {want}")
                print_fn(f"  dry run: {len(writes)} register write(s) differ" if writes else
                         "  dry run: the servos' registers already match the calibration and configuration")
                send = arm.write_goal_raw                                          # clamps only, sends nothing

                def dry_write(raw):
                    raw = send(raw)
                    print_fn(f"    dry-run goal raw {raw.tolist()} (ids 1-6: {', '.join(calibration.MOTOR_NAMES)})")
                    return raw
                arm.write_goal_raw = dry_write
            ctl = robot.Controller(arm, robot.ControlConfig(fps=hz))
            with open(args.out, "a", encoding="utf-8") as f:
                try:
                    for cfg, kw, k in plan:
                        instruction = sim.INSTRUCTIONS[args.task].format(color=kw.get("commanded", "orange"))
                        where = (f"{kw['commanded']} cube on the {kw['side']} (image left = robot's right), "
                                 f"{kw['distractor']} cube on the other side" if "commanded" in kw else f"layout {cfg}")
                        if ask(input_fn, f"trial {k} of config {cfg}: set up {where}; ENTER = run, s = skip: ",
                               ("", "s")) == "s":
                            continue
                        ctl.reset()
                        start = ctl.observe()["ee6d"]
                        t_run, steps = 0.0, 0
                        try:
                            while t_run < limit:
                                state = np.concatenate([ctl.observe()["ee6d"], np.zeros(10)]).astype(np.float32)
                                obs = dict(primary=cams["primary"].read(), wrist=cams["wrist"].read(), state_ee6d=state,
                                           instruction=instruction)
                                chunk = policy.act([None], [obs])[0][:args.replan]                     # (k, 20)
                                ticks = upsample_chunk(chunk, factor)[:max(1, int(round((limit - t_run) * hz)))]
                                res = ctl.run_chunk(ticks[:, :10], advance=advance)
                                t_run += len(res) / hz
                                steps += -(-len(res) // factor)
                        except KeyboardInterrupt:
                            print_fn("  trial stopped by the operator")
                        rec = dict(model=args.name or policy.name, task=args.task, config=cfg, trial=int(k),
                                   **{key: kw[key] for key in ("commanded", "distractor", "side") if key in kw})
                        try:                                          # the arm holds the final scene while it is scored
                            rec.update(score_prompt(args.task, input_fn, spec))
                        finally:                                  # then (also on q) back to the start pose, torque on
                            home = np.repeat(start[None], max(1, int(args.home_seconds * hz)), 0)
                            ctl.run_chunk(home, advance=advance)
                        rec.update(robot=True, dry_run=bool(args.dry_run), seconds=round(t_run, 2), steps=steps,
                                   replan=int(args.replan), controller=dict(ctl.stats))
                        f.write(json.dumps(rec) + "\n")
                        f.flush()
                        written += 1
                except (KeyboardInterrupt, EOFError) as e:
                    print_fn(("operator input ended" if isinstance(e, EOFError) else "stopped by the operator") +
                             "; torque goes off, the trials scored so far are kept")
    except (feetech.BusError, so101_arm.SafetyStop) as e:              # one line, not a traceback
        refuse(f"eval.py robot: the arm stopped ({e}); {written} trial(s) appended to {args.out}")
    finally:
        for c in cams.values():
            c.close()
    print_fn(f"{written} trial(s) appended to {args.out}")
    return args.out, emu
