"""sim.py -- a toy SO-101 tabletop world with the four thesis tasks (thesis Sec. 7.1, Table 1, Figs. 5-7): cameras,
a numpy + pillow polygon renderer, rigid cubes, a position-based-dynamics cloth, scripted experts and automatic
stage scoring into trial records (docs/conventions.md "Trial logs"). The arm is robot.py's: robot.Controller over
EmulatedSO101 (the real arm's packets) on a simulated clock. "facts Sn.n" is a section of docs/facts.md.

Run it:
    python sim.py demo --task pickplace-multicolor --out runs/sim_demo      # expert episode -> filmstrip PNG (~2 s)
    python sim.py demo --task cloth-corner-fold --out runs/sim_demo --image-size 224 --eval-config 0
    python sim.py score --task cloth-corner-box --episodes 20 [--eval]        # expert stage rates (+ --jsonl FILE)
    python sim.py bench                                                       # render / step speed on this CPU

Use it (data.py records demonstrations, eval.py runs policies closed loop):
    w = World("pickplace-multicolor", seed=0, image_size=64)   # already reset; next: w.reset() or reset(config=c)
    expert = Expert(w)                                         # plans this episode: one Expert per reset
    while not expert.done and not w.done:
        obs = w.observe()          # primary, wrist (H,W,3) uint8, state_ee6d (20,), joints (6,), instruction, ...
        w.step(expert.act())
    record = w.score(model="expert", trial=0)                # trial record (docs/conventions.md "Trial logs")

Dimensions: H, W image side (square); P quads in a scene, (P, 4, 3) (triangles repeat a vertex); N cloth particles
(n x n grid, row-major, index = i * n + j), E distance constraints; q (5,) arm joints in URDF radians
(robot.JOINT_NAMES), the jaw angle apart; ee6d (20,) [xyz, rot6d, gripper (1 = closed)], then 10 zeros
(docs/conventions.md "Actions"); uv (.., 2) pixels, x = column, y = row, pixel (c, r) covers [c, c+1) x [r, r+1).
World frame = robot base_link (metres, z up, the arm faces +x), table top z = 0. "Left"/"right" ("L"/"R") are as
seen in the primary (frontal) camera, which faces the robot from +x: the image's left is the robot's right (-y).
The thesis does not say whose left it means; we fix the viewer's.

Stage scoring (thesis Sec. 7.1 success criteria; fields as docs/conventions.md "Trial logs"):
    approach / target_id   the first cube the gripper came down onto (within 3 cm, < 3 cm above its top), or the
                           cloth corner nearest (<= 5 cm) to where the jaws first closed low over the cloth;
                           cloth-corner-box needs the demonstrated corner (visible, closest to the primary camera),
                           cloth-corner-fold any corner ("a visible cloth corner", Sec. 7.1.4)
    wrong_cube             that first cube was the distractor
    acquisition / grasp    cube: lifted >= 3 cm in the jaws; cloth: distance_score(grasp point -> target corner),
                           only if the cloth was lifted (1 within 2 cm, 0.5 within 2-5 cm, else 0)
    drop / placement       cube resting inside the box; >= 50 % of the cloth particles inside the box walls
    fold                   distance_score(folded corner -> opposite corner), horizontal distance

What the teachers' annotations know (experts.py builds the toy oracles from them): SEG labels what a camera sees
(object kind, cube colour), never which cube the instruction names; corners_px holds every visible cloth corner,
never which one the expert demonstrates. target_px (the demonstrated cube / corner) is for contact sheets only.

Departures from the thesis (real arm, real objects) and choices it leaves open:
  - geometry (4 cm cubes, 13 cm cloth, boxes, positions) is ours; Figs. 5-7 are photographs without coordinates,
    so the evaluation layouts are stand-ins with their structure; the cloth ones include folded cloth and a
    demonstrated corner that competes with other visible corners (finding it can fail, as in the thesis);
  - arm links are boxes along the URDF joint chain (no meshes); the jaw opening is linear in the jaw angle through
    5 mm at 0 rad and 40 mm at 0.46 rad (facts S3.2), capped at 10 cm;
  - the arm is kinematic (no arm-object collisions), cubes attach when the jaws close around them, the cloth is PBD
    (distance constraints, long-range attachments, gravity, table/box contact, static + kinetic friction, a crude
    layering rule instead of true self-collision);
  - control at 7.5 Hz simulated time (the thesis resamples its 30 fps recordings to 7.5 Hz, Sec. 7.2): one
    controller tick per control step, 2 physics/servo substeps;
  - the scripted experts know the true object state (a human demonstrator's eyes); episodes last ~12-15 s of
    simulated time (Table 1's human demonstrations: 22-30 s); the multicolour expert first moves to a ready pose
    above the middle of the two cubes (Expert._waypoints says why).
"""
import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

import robot
from machinery.calibration import DEFAULT_CALIBRATION
from machinery.so101_arm import SO101
from machinery.so101_emulator import EmulatedSO101

# === 1. Tasks (thesis Table 1) and scene constants ===============================================================

TASKS = ["pickplace-orange", "pickplace-multicolor", "cloth-corner-box", "cloth-corner-fold"]
INSTRUCTIONS = {                       # exactly as Table 1 (no trailing period); {color} filled per episode
    "pickplace-orange": "Pick up orange cube and place inside white box",
    "pickplace-multicolor": "Pick up {color} cube and place inside white box",
    "cloth-corner-box": "Pick the cloth by a visible corner and drop the cloth into the box",
    "cloth-corner-fold": "Pick up a visible corner of the cloth and fold it over to the opposite side"}
TRAIN_COLOURS = ["orange", "blue", "black"]            # Sec. 7.1 "blue, orange, and black cubes"
# Table 4's six commanded/distractor pairs: K/K, K/U, U/U families, both colours commanded.
EVAL_PAIRS = [("orange", "blue"), ("blue", "orange"), ("orange", "red"), ("red", "orange"), ("red", "yellow"),
              ("yellow", "red")]
COLOURS = {"orange": (255, 115, 10), "blue": (25, 75, 230), "black": (20, 20, 24), "red": (215, 15, 30),
           "yellow": (245, 215, 10)}
TABLE_RGB, BOX_RGB, CLOTH_RGB = (196, 184, 166), (246, 246, 242), (112, 114, 124)
ARM_RGB, JAW_RGB, BACKGROUND_RGB = (232, 232, 224), (96, 98, 108), (60, 64, 72)
# Primary-view segmentation labels (annotations["segmentation"]; the DINOv2 stand-in is built on them): by what a
# camera sees, object kind and cube colour, never the cube's role in the instruction.
SEG = {"background": 0, "table": 1, "box": 2, "arm": 3, "cloth": 4,
       **{f"cube_{c}": 5 + i for i, c in enumerate(COLOURS)}}                 # cube_orange = 5 ... cube_yellow = 9

CUBE = 0.04                    # cube edge (m); large enough to span ~5 px at 64x64 in the primary view
BOX_WALL_H = 0.045             # box wall height (m)
BOX_INNER = {"cube": 0.10, "cloth": 0.15}      # inner side of the square box (m), per task family
BOX_CENTRE = {"L": (0.13, -0.20), "R": (0.13, 0.20)}   # box centre xy for side L (-y) / R (+y)
CLOTH_SIDE, CLOTH_N = 0.13, 9  # square grey cloth, 9x9 particles (1.6 cm spacing)
CLOTH_T = 0.003                # cloth thickness: contact offset above supports and between layers (m)
# Jaw model in gripper_frame_link coordinates (facts S3.2): z = approach, -x = toward the moving jaw.
PAD_X = -0.006                                        # the fixed jaw's inner pad face (m)
JAW_W0, JAW_DWDQ = 0.005, (0.040 - 0.005) / 0.46     # pads 5 mm apart at jaw 0 rad, 40 mm at 0.46 rad (linear)
JAW_LEN = 0.05                                        # pad length back from the tip along -z (m)
READY_Z = 0.11                 # multicolour expert's ready pose height above the table (m), between the cubes
# Rest pose ("the robot starts from a resting position", Sec. 7.1): folded up and back, jaw down-forward, leaving
# the workspace unoccluded in the primary view (chosen with fk()).
SIM_REST_Q = np.array([0.0, -1.4, 0.5, 1.5, 0.0])
JAW_CLOSED_RAD, JAW_OPEN_RAD = robot.GRIPPER_LIMITS_RAD   # calibrated opening 0 -> lower limit, 1 -> upper


def jaw_opening(q_jaw):
    """Pad separation (m) for a jaw angle (rad), linear through the two points of facts S3.2, clipped to 0..10 cm."""
    return min(0.10, max(0.0, JAW_W0 + JAW_DWDQ * float(q_jaw)))


def tcp_local(w):
    """Grasp point between the pads in gripper_frame_link coordinates for opening w (m)."""
    return np.array([PAD_X - w / 2, 0.0, -0.012])


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# === 2. Cameras: pinhole, OpenCV axes (x right, y down, z forward) ===============================================

def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """Camera-to-world (4, 4) for a camera at eye looking at target (OpenCV axes: z forward, y down)."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x = x if np.linalg.norm(x) > 1e-9 else np.cross(z, (1.0, 0.0, 0.0))  # looking straight along up: any x
    x /= np.linalg.norm(x)
    return robot.make_pose(eye, np.stack([x, np.cross(z, x), z], 1))


@dataclass
class Camera:
    """Pinhole camera: pose T_wc (camera -> world) and intrinsics. u = fx X/Z + cx, v = fy Y/Z + cy."""
    T_wc: np.ndarray
    width: int
    height: int
    fov_deg: float = 60.0

    @property
    def K(self):
        f = 0.5 * self.width / math.tan(math.radians(self.fov_deg) / 2)   # horizontal FOV, square pixels
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])

    def project(self, P):
        """World points (..., 3) -> (uv (..., 2), depth (...)); points behind the camera get nan uv."""
        Pc, K = (np.asarray(P, dtype=np.float64) - self.T_wc[:3, 3]) @ self.T_wc[:3, :3], self.K   # R^T (P - t)
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = np.where(Pc[..., 2] > 1e-6, Pc[..., 2], np.nan)
            uv = np.stack([K[0, 0] * Pc[..., 0] / zs + K[0, 2], K[1, 1] * Pc[..., 1] / zs + K[1, 2]], -1)
        return uv, Pc[..., 2]


PRIMARY_EYE, PRIMARY_TARGET, PRIMARY_FOV = (0.48, 0.0, 0.40), (0.14, 0.0, 0.03), 55.0
# Wrist camera in gripper_frame_link coordinates: behind the fixed jaw, looking along the approach axis (+z), aimed
# a little toward the moving jaw so the grasp point between the pads is near the image centre.
WRIST_EYE_EE, WRIST_TARGET_EE, WRIST_FOV = (0.030, 0.040, -0.110), (-0.025, 0.0, 0.06), 70.0


# === 3. Renderer: depth-sorted, flat-shaded quads drawn with pillow (no per-pixel Python) ========================

@dataclass
class Light:
    """Lighting knobs (the thesis's open robustness questions, Sec. 10): off = neutral white, brightness 1."""
    brightness: float = 1.0
    colour_temp_k: float = 6500.0                   # 6500 K = neutral; lower = warmer (redder), higher = bluer
    direction: tuple = (0.35, 0.25, 1.0)            # toward the light, world frame
    ambient: float = 0.55

    def gain(self):
        """RGB gain of a colour temperature, a smooth stand-in for a black-body white balance (not colorimetric)."""
        d = (self.colour_temp_k - 6500.0) / 6500.0
        return self.brightness * np.clip(np.array([1.0 - 0.45 * d, 1.0 - 0.05 * abs(d), 1.0 + 0.45 * d]), 0.2, 2.0)


class Scene:
    """A bag of quads: vertices (P, 4, 3), outward normals (P, 3), base colours (P, 3), labels (P,), two_sided (P,)
    and layer (P,) (layer 0 is drawn first regardless of depth: the table). Scenes add up with +."""

    def __init__(self, parts=None):
        self.parts = list(parts or [])

    def add(self, V, N, rgb, label, two_sided=False, layer=1):
        V = np.asarray(V, dtype=np.float64).reshape(-1, 4, 3)
        n = len(V)
        self.parts.append((V, np.asarray(N, dtype=np.float64).reshape(n, 3), np.broadcast_to(np.asarray(
            rgb, dtype=np.float64), (n, 3)), np.full(n, label, np.uint8), np.full(n, two_sided), np.full(n, layer)))

    def __add__(self, other):
        return Scene(self.parts + other.parts)

    def arrays(self):
        return tuple(np.concatenate(a) for a in zip(*self.parts))


# Unit cube corners and its 6 faces (vertex order counter-clockwise seen from outside) with outward axes.
_CUBE_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
_CUBE_FACES = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
_CUBE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], dtype=np.float64)


def box_quads(T, half, lo=None):
    """Faces V (6, 4, 3), N (6, 3) (parent frame) of a box: pose T (4, 4), half extents (3,), lo corner or centred."""
    half = np.asarray(half, dtype=np.float64)
    local = (0.0 if lo is None else np.asarray(lo, dtype=np.float64) + half) + _CUBE_CORNERS * half   # (8, 3)
    return (local @ T[:3, :3].T + T[:3, 3])[_CUBE_FACES], _CUBE_NORMALS @ T[:3, :3].T


def _flat_quad(x, y, r, z, rgb, label, scene):
    """A horizontal square of half side r at height z (shadows), drawn just above the table."""
    scene.add([[[x - r, y - r, z], [x + r, y - r, z], [x + r, y + r, z], [x - r, y + r, z]]], [[0, 0, 1]], rgb, label)


def _clip_near(poly, near):
    """Sutherland-Hodgman clip of one camera-space polygon (k, 3) against z >= near (rare, Python is fine)."""
    out = []
    for a, b in zip(poly, np.roll(poly, -1, 0)):
        if a[2] >= near:
            out.append(a)
        if (a[2] >= near) != (b[2] >= near):
            out.append(a + (near - a[2]) / (b[2] - a[2]) * (b - a))
    return np.array(out)


def render(scene_arrays, cam, light, segmentation=False, near=0.01):
    """Draw a scene from a camera. Returns (rgb uint8 (H, W, 3), seg uint8 (H, W) or None).
    Painter's algorithm: quads sorted far to near by mean depth (layer 0 first), flat Lambert shading."""
    V, N, C, L, two, layer = scene_arrays
    W, H, K, R = cam.width, cam.height, cam.K, cam.T_wc[:3, :3]
    Vc = (V - cam.T_wc[:3, 3]) @ R                                     # (P, 4, 3) camera coordinates
    centre_c, z = Vc.mean(1), Vc[..., 2]                               # (P, 3), (P, 4)
    facing = np.einsum("pk,pk->p", N @ R, centre_c)                    # < 0: front face toward the camera
    keep = ((facing < 0) | two) & (z.max(1) > near)
    # shading: Lambert with |n.l| for two-sided quads (flipped toward the viewer), ambient floor
    ldir = np.asarray(light.direction, dtype=np.float64) / np.linalg.norm(light.direction)
    lam = np.clip(np.where((two & (facing > 0))[:, None], -N, N) @ ldir, 0.0, 1.0)
    shade = light.ambient + (1.0 - light.ambient) * lam                # (P,)
    cols = np.clip(C * shade[:, None] * light.gain()[None], 0, 255).astype(np.uint8).tolist()
    idx = np.nonzero(keep)[0]
    order = idx[np.lexsort((-centre_c[idx, 2], layer[idx]))]           # layer first, then far -> near
    # pillow treats integer coordinates as pixel centres; our continuous convention puts centres at +0.5
    to_px = lambda P, Z: np.stack([K[0, 0] * P[..., 0] / Z + K[0, 2], K[1, 1] * P[..., 1] / Z + K[1, 2]], -1) - 0.5
    uv = to_px(Vc, np.maximum(z, near))
    inside = (uv.max(1) >= -1).all(-1) & (uv.min(1) <= (W + 1, H + 1)).all(-1)   # (P,) not wholly off the image
    flat = uv.reshape(-1, 8).tolist()
    img = Image.new("RGB", (W, H), tuple(int(c * g) for c, g in zip(BACKGROUND_RGB, light.gain().clip(0, 1.5))))
    seg = Image.new("L", (W, H), 0) if segmentation else None
    draw, sdraw = ImageDraw.Draw(img), ImageDraw.Draw(seg) if segmentation else None
    for p in order.tolist():
        if z[p].min() < near:                                          # straddles the near plane: clip it
            poly = _clip_near(Vc[p], near)
            if len(poly) < 3:
                continue
            pts = to_px(poly, poly[:, 2]).reshape(-1).tolist()
        elif inside[p]:
            pts = flat[p]
        else:
            continue
        draw.polygon(pts, fill=tuple(cols[p]))
        if segmentation:
            sdraw.polygon(pts, fill=int(L[p]))
    return np.asarray(img), (np.asarray(seg) if segmentation else None)


# === 4. Objects: rigid cubes, the box, a position-based-dynamics cloth ==========================================

@dataclass
class Cube:
    colour: str
    pos: np.ndarray                    # (3,) centre, world
    yaw: float = 0.0
    held: bool = False
    T_rel: np.ndarray = None           # (4, 4) cube pose in the EE frame while held
    vz: float = 0.0                    # falling speed after a release (m/s)

    def pose(self):
        return robot.make_pose(self.pos, _rot_z(self.yaw))


@dataclass
class Box:
    """Open white box on the table: a floor and four walls BOX_WALL_H high (drawn two-sided)."""
    centre: tuple
    inner: float

    def contains(self, xy, margin=0.0):
        """True where xy (..., 2) lies inside the inner footprint shrunk by margin."""
        return np.all(np.abs(np.asarray(xy, dtype=np.float64) - self.centre) <= self.inner / 2 - margin, axis=-1)

    def quads(self):
        (cx, cy), h, a = self.centre, self.inner / 2, BOX_WALL_H
        ring = [(cx - h, cy - h), (cx + h, cy - h), (cx + h, cy + h), (cx - h, cy + h)]   # counter-clockwise
        floor = [[x, y, 0.002] for x, y in ring]
        walls = [[[*p, 0], [*q, 0], [*q, a], [*p, a]] for p, q in zip(ring, ring[1:] + ring[:1])]
        return np.array([floor] + walls), np.array([[0, 0, 1], [0, -1, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0]], float)

    def support(self, xy):
        """Height of the support surface under xy (..., 2): box floor inside, wall top on the walls, else 0."""
        d = np.abs(np.asarray(xy, dtype=np.float64) - self.centre)
        d = np.maximum(d[..., 0], d[..., 1])                            # the larger of |dx|, |dy|
        return np.where(d <= self.inner / 2 - 0.004, 0.002, np.where(d <= self.inner / 2 + 0.004, BOX_WALL_H, 0.0))


class Cloth:
    """n x n particle cloth, position-based dynamics (Mueller et al. 2007 style; module docstring): Jacobi-averaged
    structural/shear/bending constraints, a crude layering repulsion; a grasp pins one particle (inverse mass 0)."""

    def __init__(self, centre, yaw, side=CLOTH_SIDE, n=CLOTH_N):
        self.n, self.spacing = n, side / (n - 1)
        g = (np.arange(n) / (n - 1) - 0.5) * side
        u, v = np.meshgrid(g, g, indexing="ij")                    # (n, n) local coords, row-major
        c, s = math.cos(yaw), math.sin(yaw)
        x = np.stack([centre[0] + c * u - s * v, centre[1] + s * u + c * v, np.full_like(u, CLOTH_T)], -1)
        self.x = x.reshape(-1, 3)                                   # (N, 3)
        self.x_prev = self.x.copy()
        gi = np.stack(np.divmod(np.arange(n * n), n), 1)              # (N, 2) grid row, column
        # edges to the grid neighbour at each offset, with stiffness: structural 1, shear 0.7, bending 0.25
        offsets = {(0, 1): 1.0, (1, 0): 1.0, (1, 1): 0.7, (1, -1): 0.7, (0, 2): 0.25, (2, 0): 0.25}
        a = [np.nonzero(((gi + d >= 0) & (gi + d < n)).all(1))[0] for d in offsets]
        self.pairs = np.concatenate([np.stack([i, i + d[0] * n + d[1]], 1) for i, d in zip(a, offsets)])   # (E, 2)
        self.k = np.concatenate([np.full(len(i), k) for i, k in zip(a, offsets.values())])                 # (E,)
        # cloth buckles freely: shear/bend edges resist stretch, and compression only below a floor (shear cells
        # may not collapse in-plane below 60 % of their diagonal; bending is free down to the layering gap)
        self.stretch_only = self.k < 1.0
        self.rest = np.linalg.norm(self.x[self.pairs[:, 1]] - self.x[self.pairs[:, 0]], axis=1)
        self._ia3, self._ib3 = (self.pairs.T[:, :, None] * 3 + np.arange(3)).reshape(2, -1)   # flat xyz indices
        self._inv_cnt = 1.0 / np.maximum(np.bincount(self.pairs.ravel(), minlength=n * n), 1)[:, None]  # 1 / degree
        self.min_len = np.where(np.isclose(self.k, 0.7), 0.6, 0.0) * self.rest
        self.rest_all = np.linalg.norm(self.x[:, None] - self.x[None], axis=-1)   # (N, N) flat rest distances
        self.far_pair = np.abs(gi[:, None] - gi[None]).max(-1) >= 2  # (N, N) grid-distance >= 2
        self.corners = np.array([0, n - 1, n * n - 1, n * (n - 1)])  # grid corners, going around the square
        self.pinned = None                                          # (index, target xyz) or None
        self._self_contact, self.asleep = np.zeros(n * n, bool), False

    def opposite(self, k):
        """Index into self.corners of the corner diagonally opposite corner k (0..3)."""
        return (k + 2) % 4

    def inward(self, k):
        """Unit xy direction from corner k to its diagonal grid neighbour ('just inside the corner', folded or not)."""
        a, b = divmod(int(self.corners[k]), self.n)
        d = self.x[(a + (1 if a == 0 else -1)) * self.n + b + (1 if b == 0 else -1), :2] - self.x[self.corners[k], :2]
        return d / (np.linalg.norm(d) + 1e-12)

    def fold(self, k, frac, support, dt=1 / 15, steps=30, settle=40):
        """Fold corner k over toward the opposite corner by frac of the diagonal with the cloth's own physics
        (pinned corner carried along a low arc, released, left to settle): the folded / crumpled evaluation
        cloths of thesis Figs. 6-7 (frac ~0.5: a flap on top; ~1: a triangle, the opposite corner covered)."""
        i = self.corners[k]
        C = self.x[i].copy()
        end = C + frac * (self.x[self.corners[self.opposite(k)]] - C)
        M, R = (C + end) / 2, np.linalg.norm(C[:2] - end[:2]) / 2
        for s in range(1, steps + 1):
            p = M + (C - M) * math.cos(math.pi * s / steps)
            p[2] = CLOTH_T + 0.008 + 0.6 * R * math.sin(math.pi * s / steps)
            self.pinned, self.asleep = (i, p), False
            self.step(dt, support)
        self.pinned = None
        for _ in range(settle):
            self.step(dt, support)

    def quads(self):
        """Cloth cells as two-sided quads (V (n-1)^2 x 4 x 3, normals)."""
        X = self.x.reshape(self.n, self.n, 3)
        V = np.stack([X[:-1, :-1], X[1:, :-1], X[1:, 1:], X[:-1, 1:]], 2).reshape(-1, 4, 3)
        Nrm = np.cross(V[:, 2] - V[:, 0], V[:, 3] - V[:, 1])
        return V, Nrm / (np.linalg.norm(Nrm, axis=1, keepdims=True) + 1e-12)

    def step(self, dt, support, iters=10, damping=0.98, mu=0.8, static_slip=0.045):
        """One PBD substep. support(xy (N, 2)) -> surface height (N,). static_slip (m/s): slower creep sticks."""
        if self.asleep and self.pinned is None:
            return
        x, N = self.x, len(self.x)
        v = (x - self.x_prev) * damping
        on = (x[:, 2] <= support(x[:, :2]) + CLOTH_T + 1e-4) | self._self_contact   # on a support or a layer
        v[on, :2] *= (1.0 - mu)                                         # kinetic friction: tangential damping
        self.x_prev = x.copy()
        x = x + v
        x[:, 2] -= 9.81 * dt * dt                                       # gravity
        w = np.ones(N)
        if self.pinned is not None:
            w[self.pinned[0]], x[self.pinned[0]] = 0.0, self.pinned[1]
        a, b = self.pairs[:, 0], self.pairs[:, 1]
        wa, wb = (self.k * w[a] / (w[a] + w[b] + 1e-12)), (self.k * w[b] / (w[a] + w[b] + 1e-12))
        if self.pinned is not None:
            r = self.rest_all[self.pinned[0]] * 1.02                    # (N,) longest allowed reach from the pin
        for it in range(iters):
            d = x.take(b, 0) - x.take(a, 0)                             # (E, 3) = x[b] - x[a], take is ~3x faster
            L = np.sqrt(np.einsum("ec,ec->e", d, d)) + 1e-12
            C = L - self.rest
            C = np.where(self.stretch_only, np.maximum(C, 0.0) + np.minimum(L - self.min_len, 0.0), C)
            f = (C / L)[:, None] * d                                    # (E, 3) full correction along the edge
            dx = (np.bincount(self._ia3, (f * wa[:, None]).ravel(), 3 * N) -
                  np.bincount(self._ib3, (f * wb[:, None]).ravel(), 3 * N)).reshape(N, 3)
            x += 1.8 * dx * self._inv_cnt                               # over-relaxed Jacobi average
            if self.pinned is not None:
                # long-range attachment (Kim et al. 2012): no particle farther from the pinned one than its rest
                # distance, so a lifted cloth drags along instead of stretching (Jacobi alone is slow)
                i = self.pinned[0]
                d = x - x[i]
                L = np.linalg.norm(d, axis=1) + 1e-12
                over = L > r
                x[over] = x[i] + d[over] * (r[over] / L[over])[:, None]
            if it == iters // 2:                                        # layering, once per substep
                # a particle over another layer (within the grid spacing horizontally, not a grid neighbour) is
                # kept 2 thicknesses above it: the upper one is the one that was higher last step
                dx, dy = x[:, None, 0] - x[None, :, 0], x[:, None, 1] - x[None, :, 1]   # (N, N) x_i - x_j, y_i - y_j
                near = (dx * dx + dy * dy < (0.75 * self.spacing) ** 2) & self.far_pair   # (10x faster than (N, N, 2))
                dz = x[:, None, 2] - x[None, :, 2]                       # z_i - z_j
                need = near & (self.x_prev[:, None, 2] >= self.x_prev[None, :, 2]) & (dz < 2 * CLOTH_T)
                self._self_contact = need.any(1)
                if self._self_contact.any():
                    x[:, 2] += np.where(need, 2 * CLOTH_T - dz, 0.0).max(1) * w
            x[:, 2] = np.maximum(x[:, 2], support(x[:, :2]) + CLOTH_T)  # support contact (z only)
        # static friction: a particle resting on a support that would creep less than static_slip stays put
        slip = x[:, :2] - self.x_prev[:, :2]
        stick = on & (w > 0) & (np.einsum("nc,nc->n", slip, slip) < (static_slip * dt) ** 2)
        x[stick, :2] = self.x_prev[stick, :2]
        if self.pinned is not None:
            x[self.pinned[0]] = self.pinned[1]
        self.x = x
        self.asleep = self.pinned is None and float(np.abs(x - self.x_prev).max()) < 2e-5


# === 5. The arm: joints driven through robot.py's controller over the emulated servo bus =========================

class EmulatedArm:
    """The real driver path, simulated clock: robot.Controller (IK, EMA, step limit, clamp) -> SO101 -> FeetechBus ->
    packets -> EmulatedSO101 (six STS3215 servos); advance(dt) moves the simulated servos."""

    def __init__(self, q0, control_hz):
        self.emu = EmulatedSO101(q=np.asarray(q0, dtype=np.float64), gripper_open=1.0)
        self.so101 = SO101(robot.FeetechBus(self.emu), DEFAULT_CALIBRATION)
        self.so101.connect()
        self.ctl = robot.Controller(self.so101, robot.ControlConfig(fps=control_hz))
        self._cache = None

    def command(self, ee6d):
        self.ctl.tick(ee6d[:10])
        self._cache = None

    def advance(self, dt):
        self.emu.advance(dt)
        self._cache = None

    def read(self):
        """Ground-truth (q (5,), jaw angle rad, gripper state 0..1 (1 = closed)) from the emulated servos."""
        if self._cache is None:
            q, opening = self.emu.true_joints()        # opening: 0 closed .. 1 open (LeRobot's 0..100 range)
            self._cache = (q, float(robot.gripper_open_to_rad(opening)), float(np.clip(1.0 - opening, 0.0, 1.0)))
        q, jaw, g = self._cache
        return q.copy(), jaw, g


class KinematicArm:
    """Ideal servos without the bus: IK on each command, joints slew toward the goal at a fixed speed. Only a
    fallback (driver="kinematic") for speed tests; the default is EmulatedArm."""
    SPEED = 3.0                                                     # rad/s, every joint (STS3215 ~ 4.7 rad/s)

    def __init__(self, q0):
        self.q, self.jaw = np.array(q0, dtype=np.float64), JAW_OPEN_RAD
        self.goal, self.jaw_goal = self.q.copy(), self.jaw

    def command(self, ee6d):
        T, g = robot.ee6d_to_pose(ee6d[:10])
        self.goal, _ = robot.ik(T, self.q, restarts=False, max_iters=30)
        self.jaw_goal = JAW_OPEN_RAD + (JAW_CLOSED_RAD - JAW_OPEN_RAD) * float(np.clip(g, 0, 1))

    def advance(self, dt):
        self.q += np.clip(self.goal - self.q, -self.SPEED * dt, self.SPEED * dt)
        self.jaw += float(np.clip(self.jaw_goal - self.jaw, -2 * self.SPEED * dt, 2 * self.SPEED * dt))

    def read(self):
        g = (self.jaw - JAW_OPEN_RAD) / (JAW_CLOSED_RAD - JAW_OPEN_RAD)
        return self.q.copy(), self.jaw, float(np.clip(g, 0, 1))


# === 6. Layouts: training distributions and the thesis's evaluation layouts (Figs. 5-7) =========================

# Fig. 5a: four held-out orange-cube positions, never sampled for training (exclusion radius below).
EVAL_ORANGE_XY = [(0.170, -0.060), (0.245, -0.035), (0.175, 0.065), (0.240, 0.060)]
HELD_OUT_RADIUS = 0.03
CUBE_SIDE_XY = {"L": (0.21, -0.07), "R": (0.21, 0.07)}           # Fig. 5b: one cube left, one right
# Figs. 6 and 7: four cloth configurations each (layout kwargs), ours in their spirit (Sec. 7.1.3-7.1.4): 0 flat,
# a corner toward the camera (yaw 45 deg); then finding the demonstrated corner (the visible one closest to the
# camera) is hard: 1 edge-on and off-centre, two near corners compete; 2 the nearest corner folded back, two side
# corners compete; 3 a side corner folded across, one covered. fold_rank r folds the flat cloth's r-th corner
# nearest the camera (0 = nearest) by fold_frac of the diagonal.
EVAL_CLOTH = {"cloth-corner-box": [dict(cloth_xy=(0.190, 0.030), cloth_yaw_deg=45.0),
                                   dict(cloth_xy=(0.200, 0.060), cloth_yaw_deg=3.0),
                                   dict(cloth_xy=(0.185, 0.045), cloth_yaw_deg=50.0, fold_rank=0, fold_frac=0.6),
                                   dict(cloth_xy=(0.195, 0.050), cloth_yaw_deg=30.0, fold_rank=1, fold_frac=0.9)],
              "cloth-corner-fold": [dict(cloth_xy=(0.190, 0.000), cloth_yaw_deg=45.0),
                                    dict(cloth_xy=(0.195, -0.030), cloth_yaw_deg=82.0),
                                    dict(cloth_xy=(0.185, 0.010), cloth_yaw_deg=50.0, fold_rank=0, fold_frac=0.55),
                                    dict(cloth_xy=(0.190, -0.015), cloth_yaw_deg=20.0, fold_rank=3, fold_frac=0.6)]}
# training cloths: centre y range (m) and fold fractions (a deep flap on the fold task left the expert's fold short)
CLOTH_Y = {"cloth-corner-box": (-0.01, 0.07), "cloth-corner-fold": (-0.04, 0.04)}
FOLD_FRAC = {"cloth-corner-box": (0.4, 0.9), "cloth-corner-fold": (0.4, 0.65)}


def eval_layouts(task, family="thesis"):
    """The thesis's evaluation layouts, a list of (config, kwargs) for World.reset(config=config) (4 trials each in
    the thesis). family="train-colours" (multicolour, our addition): every ordered pair of TRAIN_COLOURS on both
    sides, 12 layouts; the thesis's pairs never command black, so cannot show all three colours were learned."""
    if family not in ("thesis", "train-colours"):
        raise ValueError(f"unknown layout family {family!r}; expected 'thesis' or 'train-colours' (per-trial layouts: "
                         f"sampled_eval_layouts)")
    if family == "train-colours" and task != "pickplace-multicolor":
        raise ValueError(f"the train-colours layouts are multicolour layouts, not {task} ones")
    if task == "pickplace-orange":
        return [(i, dict(cube_xy=xy, box_side="L")) for i, xy in enumerate(EVAL_ORANGE_XY)]
    if task == "pickplace-multicolor":                              # Table 4: 6 pairs x 2 sides (x 4 trials)
        pairs = EVAL_PAIRS if family == "thesis" else [(c, d) for c in TRAIN_COLOURS for d in TRAIN_COLOURS if c != d]
        return [(f"{c}/{d}-{s}", dict(commanded=c, distractor=d, side=s, box_side="L")) for c, d in pairs for s in "LR"]
    if task in EVAL_CLOTH:
        return [(i, dict(kw)) for i, kw in enumerate(EVAL_CLOTH[task])]
    raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")


def sampled_eval_layouts(task, n, seed=0):
    """n evaluation layouts drawn one per trial (our addition, for the seed-and-trial study): the thesis's 4 cloth
    layouts carry ~7 independent outcomes per 100 trials (an outcome is nearly fixed within a layout). Cloth: the
    training distribution (sample_layout) from a random stream of its own, so no layout is one a demonstration
    saw; multicolour: a thesis pair and side (Table 4, known and unknown colours) with jittered cube positions.
    [(name, kwargs)]; the same (task, n, seed) gives the same plan."""
    if task not in EVAL_CLOTH and task != "pickplace-multicolor":
        raise ValueError(f"sampled evaluation layouts are for the cloth tasks and pickplace-multicolor, not {task}")
    rng = np.random.default_rng([0x5EED_E7A1, int(seed)])                    # never a data-generation stream
    out = []
    for i in range(int(n)):
        if task == "pickplace-multicolor":
            c, d = EVAL_PAIRS[int(rng.integers(len(EVAL_PAIRS)))]
            L = dict(commanded=c, distractor=d, side=str(rng.choice(["L", "R"])), box_side="L", jitter_xy=0.015)
        else:
            L = sample_layout(task, rng)
        out.append((f"s{i:04d}", L))
    return out


def sample_layout(task, rng):
    """A training layout drawn from the task's distribution (held-out eval positions excluded)."""
    if task == "pickplace-orange":
        while True:
            xy = (rng.uniform(0.15, 0.26), rng.uniform(-0.09, 0.09))
            if min(math.dist(xy, e) for e in EVAL_ORANGE_XY) > HELD_OUT_RADIUS:
                return dict(cube_xy=xy, box_side=str(rng.choice(["L", "R"])))
    if task == "pickplace-multicolor":
        c, d = rng.choice(TRAIN_COLOURS, 2, replace=False)
        return dict(commanded=str(c), distractor=str(d), side=str(rng.choice(["L", "R"])),
                    box_side=str(rng.choice(["L", "R"])), jitter_xy=0.015)
    # cloth: the demonstrations cover the hard cases: every orientation, ~55 % of the cloths folded
    L = dict(cloth_xy=(rng.uniform(0.175, 0.205), rng.uniform(*CLOTH_Y[task])), cloth_yaw_deg=rng.uniform(0, 90))
    r = rng.uniform()
    if r < 0.55:                                                    # ~30 % the nearest corner, ~25 % another one
        L.update(fold_rank=0 if r < 0.3 else int(rng.integers(1, 4)), fold_frac=rng.uniform(*FOLD_FRAC[task]))
    return L


# === 7. The world ================================================================================================

EPISODE_SECONDS = {"pickplace-orange": 22.0, "pickplace-multicolor": 22.0, "cloth-corner-box": 26.0,
                   "cloth-corner-fold": 26.0}                       # time limits (Table 1 average durations)


class World:
    """One task's tabletop: reset() a layout, step() ee6d actions through the arm controller, observe() images,
    state and expert annotations, score() a trial record (docs/conventions.md "Trial logs"). seed: the k-th reset
    after World(seed=s) / reset(seed=s) draws from rng([s, k]); image_size: side of both views in pixels;
    control_hz: control steps (one ee6d action, one controller tick) per simulated second; substeps: physics /
    servo substeps per control step; light: Light knobs; camera_jitter: std (m) of the primary camera's eye/target
    jitter drawn at every reset (0 = off); driver: "emulated" (robot.Controller over EmulatedSO101) or
    "kinematic" (ideal servos, no bus; only for quick physics tests); config, layout: the first episode's, as
    reset(config, **layout) (World(..., config=c) = World(...) then reset(config=c, seed=seed), one build less)."""

    def __init__(self, task, seed=0, image_size=128, control_hz=7.5, substeps=2, light=None, camera_jitter=0.0,
                 driver="emulated", config=None, layout=None):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
        if int(image_size) < 16:
            raise ValueError(f"image_size must be at least 16 pixels, got {image_size}")
        if driver not in ("emulated", "kinematic"):
            raise ValueError(f"driver must be 'emulated' or 'kinematic', got {driver!r}")
        self.task, self.image_size, self.control_hz, self.substeps = task, int(image_size), control_hz, substeps
        self.light, self.camera_jitter, self.driver = light or Light(), float(camera_jitter), driver
        self.seed, self.episode = int(seed), 0
        self.max_steps = int(EPISODE_SECONDS[task] * control_hz)
        self._wrist_T_ee = look_at(WRIST_EYE_EE, WRIST_TARGET_EE, up=(1.0, 0.0, 0.0))
        self.reset(config, **(layout or {}))

    # ---------------------------------------------------------------- setup
    def reset(self, config=None, seed=None, counterpart=False, **layout):
        """New episode. config: an eval_layouts() name (its kwargs are used unless layout kwargs are given) or None
        for a training layout sampled from the task distribution. seed restarts the episode sequence. counterpart
        (multicolour): the same scene with the instruction naming the other cube -- reset(seed=s) then
        reset(seed=s, counterpart=True) render identical images under the two instructions. Returns None; call
        observe() for the first frame."""
        if counterpart and self.task != "pickplace-multicolor":
            raise ValueError(f"counterpart scenes need two cubes to name (pickplace-multicolor), not {self.task}")
        if seed is not None:
            self.seed, self.episode = int(seed), 0
        self.rng = np.random.default_rng([self.seed, self.episode])
        self.episode += 1
        names = dict(eval_layouts(self.task))
        if config is not None and not layout:
            if config not in names:
                raise ValueError(f"config {config!r} is not an evaluation layout of {self.task}; expected one of "
                                 f"{list(names)}")
            layout = names[config]
        self.config = "train" if config is None else config
        self.layout = dict(layout or sample_layout(self.task, self.rng))
        if counterpart:                  # the other cube is named: same placement (drawn per side), same draws
            L = self.layout
            L.update(commanded=L["distractor"], distractor=L["commanded"], side="R" if L["side"] == "L" else "L")
        self._build(self.layout)
        eye, tgt = np.array(PRIMARY_EYE), np.array(PRIMARY_TARGET)
        if self.camera_jitter > 0:                     # camera pose jitter: a robustness knob the thesis leaves open
            eye, tgt = eye + self.rng.normal(0, self.camera_jitter, 3), tgt + self.rng.normal(0, self.camera_jitter, 3)
        self.primary = Camera(look_at(eye, tgt), self.image_size, self.image_size, PRIMARY_FOV)
        self.arm = KinematicArm(SIM_REST_Q) if self.driver == "kinematic" else EmulatedArm(SIM_REST_Q, self.control_hz)
        self.t, self._w_prev = 0, self._opening()                    # arm at rest, jaws open
        self._track = dict(commit=None, lifted=set(), attempt=None, cloth_grasp=None, cloth_lifted=False, low_xy=None)
        self.target_corner = None
        if self.cloth is not None:    # the visible corner closest to the primary camera (Secs. 7.1.3-7.1.4)
            d = np.linalg.norm(self.cloth.x[self.cloth.corners] - self.primary.T_wc[:3, 3], axis=1)
            self.target_corner = int(np.argmin(np.where(self._corner_visibility(None), d, np.inf)))

    def _build(self, L):
        rng, self.instruction = self.rng, INSTRUCTIONS[self.task]
        self.cubes, self.box, self.cloth, self.side = [], None, None, None
        self.commanded = 0 if self.task.startswith("pickplace") else None     # the named cube: cubes[0]
        if self.task.startswith("pickplace"):
            self.box = Box(BOX_CENTRE[L.get("box_side", "L")], BOX_INNER["cube"])
        elif self.task == "cloth-corner-box":
            self.box = Box(BOX_CENTRE["L"], BOX_INNER["cloth"])       # Sec. 7.1.3: box on the left
        if self.task == "pickplace-orange":
            xy = np.array(L["cube_xy"]) + rng.uniform(-0.003, 0.003, 2)    # small placement noise, eval trials too
            self.cubes = [Cube("orange", np.array([*xy, CUBE / 2]), rng.uniform(-0.2, 0.2))]
        elif self.task == "pickplace-multicolor":
            c, d, s = L["commanded"], L["distractor"], L["side"]
            for name in (n for n in (c, d) if n not in COLOURS):
                raise ValueError(f"unknown cube colour {name!r}; expected one of {list(COLOURS)}")
            if s not in ("L", "R"):
                raise ValueError(f"side must be 'L' or 'R', got {s!r}")
            j = max(0.003, float(L.get("jitter_xy", 0.0)))
            # placement drawn per side, L then R, whatever is commanded: the same scene under another instruction
            place = {sd: (np.array(CUBE_SIDE_XY[sd]) + rng.uniform(-j, j, 2), rng.uniform(-0.2, 0.2)) for sd in "LR"}
            self.cubes = [Cube(name, np.array([*place[sd][0], CUBE / 2]), place[sd][1])
                          for name, sd in ((c, s), (d, "R" if s == "L" else "L"))]
            self.side, self.instruction = s, self.instruction.format(color=c)
        else:
            xy = np.array(L["cloth_xy"]) + rng.uniform(-0.003, 0.003, 2)
            self.cloth = Cloth(xy, math.radians(float(L["cloth_yaw_deg"]) + rng.uniform(-2, 2)))
            if L.get("fold_rank") is not None:       # fold the flat cloth's rank-th corner nearest the camera
                d = np.linalg.norm(self.cloth.x[self.cloth.corners] - np.array(PRIMARY_EYE), axis=1)
                self.cloth.fold(int(np.argsort(d)[int(L["fold_rank"])]),
                                float(L["fold_frac"]) + rng.uniform(-0.03, 0.03), self.support)

    # ---------------------------------------------------------------- arm helpers
    def ee_pose(self):
        return robot.fk(self.arm.read()[0])

    def _opening(self):
        w = jaw_opening(self.arm.read()[1])
        return max(w, CUBE) if any(c.held for c in self.cubes) else w

    def tcp(self):
        T = self.ee_pose()
        return T[:3, :3] @ tcp_local(self._opening()) + T[:3, 3]

    def support(self, xy):
        """Support height under xy (..., 2): table 0, or the box floor/walls."""
        return self.box.support(xy) if self.box is not None else np.zeros(np.shape(xy)[:-1])

    # ---------------------------------------------------------------- stepping
    @property
    def done(self):
        return self.t >= self.max_steps

    def step(self, action):
        """Apply one ee6d action (20,) or a chunk (K, 20) (executed in order, one per control step)."""
        a = np.asarray(action, dtype=np.float64)
        a = a[None] if a.ndim == 1 else a
        if a.ndim != 2 or a.shape[1] not in (10, 20) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be a finite ee6d vector (20,) or chunk (K, 20), got shape {a.shape}")
        dt = 1.0 / (self.control_hz * self.substeps)
        for row in a:
            self.arm.command(row[:10])
            for _ in range(self.substeps):
                self.arm.advance(dt)
                self._physics(dt)
            self.t += 1

    def _physics(self, dt):
        T = self.ee_pose()
        R, p = T[:3, :3], T[:3, 3]
        w_raw = jaw_opening(self.arm.read()[1])
        closing, tr = w_raw < self._w_prev - 1e-6, self._track
        held = next((c for c in self.cubes if c.held), None)
        # -- cubes: grasp when the closing jaws pass the cube's width with the cube between the pads
        for k, c in enumerate(self.cubes):
            if c.held:
                Tc = T @ c.T_rel
                c.pos = Tc[:3, 3].copy()
                if w_raw > CUBE + 0.006:                            # released: fall from here
                    c.held, c.vz, c.yaw = False, 0.0, math.atan2(Tc[1, 0], Tc[0, 0])
                elif c.pos[2] - CUBE / 2 > 0.03:
                    tr["lifted"].add(k)
                continue
            if held is None and closing and w_raw <= CUBE + 0.002 < self._w_prev:
                ce = R.T @ (c.pos - p)                               # cube centre in the EE frame
                if (abs(ce[1]) < 0.02 and -JAW_LEN < ce[2] < CUBE / 2 - 0.006
                        and PAD_X - self._w_prev - 0.008 < ce[0] - CUBE / 2 and ce[0] + CUBE / 2 < PAD_X + 0.008):
                    c.held, held = True, c
                    yaw_ee = math.atan2(R[1, 0], R[0, 0])
                    Tc = robot.make_pose(R @ np.array([PAD_X - CUBE / 2, ce[1], ce[2]]) + p,   # pushed against the pads
                                         _rot_z(yaw_ee + (c.yaw - yaw_ee + math.pi / 4) % (math.pi / 2) - math.pi / 4))
                    c.T_rel = np.linalg.inv(T) @ Tc
            if not c.held:                                           # fall onto the table or the box floor
                floor = float(self.support(c.pos[:2])) + CUBE / 2
                if c.pos[2] > floor + 1e-6 or c.vz != 0.0:
                    c.vz -= 9.81 * dt
                    c.pos[2] = max(floor, c.pos[2] + c.vz * dt)
                    c.vz = 0.0 if c.pos[2] <= floor else c.vz
        # -- stage tracking: first cube the gripper came down onto (target identification / wrong cube)
        if self.cubes and tr["commit"] is None and held is None:
            centre = R @ tcp_local(CUBE) + p                         # where a cube sits when held
            tr["commit"] = next((k for k, c in enumerate(self.cubes) if np.linalg.norm(centre[:2] - c.pos[:2]) < 0.03
                                 and centre[2] < CUBE + 0.03), None)
        # -- cloth: a grasp pins the particle nearest the pads; opening releases it
        if self.cloth is not None:
            cl, tcp = self.cloth, R @ tcp_local(0.0) + p             # pinch point at the fixed jaw's pad
            if tr["low_xy"] is None and tcp[2] < 0.05:
                tr["low_xy"] = tcp[:2].copy()
            if cl.pinned is None and closing and w_raw < 0.012 <= self._w_prev:
                if tr["attempt"] is None and tcp[2] < 0.05:
                    tr["attempt"] = tcp[:2].copy()
                d = np.linalg.norm(cl.x - tcp, axis=1)
                if d.min() < 0.02:
                    i = int(np.argmin(d))
                    cl.pinned, cl.asleep = (i, tcp.copy()), False
                    if tr["cloth_grasp"] is None:
                        tr["cloth_grasp"] = dict(point=tcp.copy(), particle=i, corners=cl.x[cl.corners].copy())
            elif cl.pinned is not None:
                if w_raw > 0.015:                                    # let go: the cloth is left at rest
                    cl.x_prev[cl.pinned[0]] = cl.x[cl.pinned[0]]
                    cl.pinned = None
                else:
                    cl.pinned = (cl.pinned[0], tcp.copy())
                    tr["cloth_lifted"] |= bool(tcp[2] > 0.03)
            cl.step(dt, self.support)
        self._w_prev = w_raw

    # ---------------------------------------------------------------- drawing
    def _scene_parts(self, T, w):
        """Scenes of the table + objects (both views), the arm body (primary view only) and the jaws."""
        world, body, jaws = Scene(), Scene(), Scene()
        world.add([[[-0.2, -0.6, 0], [0.8, -0.6, 0], [0.8, 0.6, 0], [-0.2, 0.6, 0]]], [[0, 0, 1]], TABLE_RGB,
                  SEG["table"], layer=0)
        if self.box is not None:                                     # floor and walls, all depth-sorted
            world.add(*self.box.quads(), BOX_RGB, SEG["box"], two_sided=True)
        for c in self.cubes:                                         # cubes and their contact shadows
            world.add(*box_quads(c.pose(), np.full(3, CUBE / 2)), COLOURS[c.colour], SEG[f"cube_{c.colour}"])
            if float(self.support(c.pos[:2])) == 0.0:
                _flat_quad(c.pos[0], c.pos[1], CUBE * 0.62, 5e-4, (90, 84, 76), SEG["table"], world)
        if self.cloth is not None:
            world.add(*self.cloth.quads(), CLOTH_RGB, SEG["cloth"], two_sided=True)
        # arm: boxes along the joint chain (robot.fk_chain gives the joint origins and axes in base_link)
        _, zax, org = robot.fk_chain(self.arm.read()[0][None])
        body.add(*box_quads(np.eye(4), (0.05, 0.045, 0.03), lo=(-0.012, -0.045, 0.0)), ARM_RGB, SEG["arm"])
        pts = list(org[0]) + [T[:3, :3] @ np.array([0.0, 0.0, -0.07]) + T[:3, 3]]
        for i in range(5):
            d = pts[i + 1] - pts[i]
            L = np.linalg.norm(d)
            if L < 1e-4:
                continue
            d = d / L
            u = zax[0][i] - np.dot(zax[0][i], d) * d
            u = u if np.linalg.norm(u) > 1e-6 else np.cross(d, (0.0, 0.0, 1.0))
            u /= np.linalg.norm(u)
            Tl = robot.make_pose((pts[i] + pts[i + 1]) / 2, np.stack([d, u, np.cross(d, u)], 1))
            body.add(*box_quads(Tl, (L / 2 + 0.012, 0.022, 0.018)), ARM_RGB, SEG["arm"])
        body.add(*box_quads(T, (0.026, 0.018, 0.026), lo=(-0.040, -0.018, -0.098)), ARM_RGB, SEG["arm"])  # gripper
        jaws.add(*box_quads(T, (0.005, 0.009, JAW_LEN / 2), lo=(PAD_X, -0.009, -JAW_LEN)), JAW_RGB, SEG["arm"])  # fixed
        jaws.add(*box_quads(T, (0.005, 0.009, JAW_LEN / 2 - 0.002), lo=(PAD_X - w - 0.010, -0.009, -JAW_LEN)), JAW_RGB,
                 SEG["arm"])                                         # moving jaw (translated, not rotated)
        _flat_quad(T[0, 3], T[1, 3], 0.022, 4e-4, (140, 132, 120), SEG["table"], world)   # gripper shadow
        return world, body, jaws

    def wrist_camera(self, T=None):
        T = self.ee_pose() if T is None else T
        return Camera(T @ self._wrist_T_ee, self.image_size, self.image_size, WRIST_FOV)

    def _corner_visibility(self, seg):
        """Which of the 4 cloth corners are visible in the primary view: inside the image, not under another cloth
        layer, and (when a segmentation is given) showing cloth at their pixel (not hidden by the arm)."""
        cl, S = self.cloth, self.image_size
        P = cl.x[cl.corners]                                          # (4, 3)
        uv, _ = self.primary.project(P)
        vis = np.isfinite(uv).all(1) & (uv >= 0).all(1) & (uv < S).all(1)
        dxy = np.linalg.norm(cl.x[None, :, :2] - P[:, None, :2], axis=-1)   # (4, N)
        vis &= ~((dxy < 0.012) & (cl.x[None, :, 2] > P[:, None, 2] + 0.002)).any(1)
        for k in np.nonzero(vis)[0] if seg is not None else []:
            c, r = int(uv[k, 0]), int(uv[k, 1])
            vis[k] = bool((seg[max(0, r - 1):r + 2, max(0, c - 1):c + 2] == SEG["cloth"]).any())
        return vis

    def observe(self, annotations=True):
        """Images, robot state and (optionally) expert annotations of the current frame."""
        q, jaw, g = self.arm.read()
        T = robot.fk(q)
        state = np.pad(robot.pose_to_ee6d(T, g), (0, 10)).astype(np.float32)     # ee6d (20,), one arm
        world, body, jaws = self._scene_parts(T, self._opening())
        primary, seg = render((world + body + jaws).arrays(), self.primary, self.light, segmentation=annotations)
        wrist, _ = render((world + jaws).arrays(), self.wrist_camera(T), self.light)
        obs = dict(primary=primary, wrist=wrist, state_ee6d=state, joints=np.concatenate([q, [jaw]]).astype(np.float32),
                   instruction=self.instruction, t=self.t, time_s=self.t / self.control_hz)
        if annotations:
            obs["annotations"] = self.annotations(seg)
        return obs

    def annotations(self, seg):
        """Annotations for the teachers (module docstring), primary-view pixels (x = column, y = row): segmentation,
        cloth corners, object poses; target_px / target name the demonstrated cube or corner (no teacher reads them)."""
        ann = dict(segmentation=seg, seg_labels=dict(SEG))
        objects = dict(ee_pose=self.ee_pose(), tcp=self.tcp())
        if self.cubes:
            objects["cubes"] = [dict(colour=c.colour, pose=c.pose(), held=c.held) for c in self.cubes]
            ann.update(target_px=self.primary.project(self.cubes[self.commanded].pos)[0].astype(np.float32),
                       target=f"cube{self.commanded}")
        if self.cloth is not None:
            cl = self.cloth
            P = cl.x[cl.corners]
            uv, vis = self.primary.project(P)[0], self._corner_visibility(seg)
            ann.update(corners_px_all=uv.astype(np.float32), corners_visible=vis, corners_px=uv[vis].astype(np.float32),
                       target_px=uv[self.target_corner].astype(np.float32), target=f"corner{self.target_corner}",
                       target_visible=bool(vis[self.target_corner]))
            objects.update(cloth_particles=cl.x.copy(), cloth_corners=P.copy())
        if self.box is not None:
            objects["box"] = dict(centre=tuple(self.box.centre), inner=self.box.inner)
        ann["objects"] = objects
        return ann

    # ---------------------------------------------------------------- scoring (thesis Sec. 7.1 criteria)
    def score(self, model="expert", trial=0):
        """Stage scores of the episode so far as a trial record (docs/conventions.md "Trial logs"; one JSON line)."""
        rec, tr = dict(model=str(model), task=self.task, config=self.config, trial=int(trial)), self._track
        if self.task == "pickplace-orange":
            c = self.cubes[0]
            rec.update(acquisition=int(0 in tr["lifted"]), drop=int(not c.held and c.pos[2] < BOX_WALL_H and bool(
                self.box.contains(c.pos[:2], margin=CUBE / 2 - 0.005))))
        elif self.task == "pickplace-multicolor":
            rec.update(commanded=self.cubes[0].colour, distractor=self.cubes[1].colour, side=self.side,
                       approach=int(tr["commit"] == 0), grasp=int(0 in tr["lifted"]), wrong_cube=int(tr["commit"] == 1))
        else:
            cl, g = self.cloth, tr["cloth_grasp"]
            corners0 = g["corners"] if g is not None else cl.x[cl.corners]
            # the corner committed to: nearest (<= 5 cm) to where the jaws first closed low, else first came down
            low = tr["attempt"] if tr["attempt"] is not None else tr["low_xy"]
            d = None if low is None else np.linalg.norm(corners0[:, :2] - low, axis=1)   # (4,) m to each corner
            nearest = None if d is None else int(np.argmin(d))
            committed = nearest if nearest is not None and d[nearest] <= 0.05 else None
            # which corner the attempt came nearest and how far it was from the target: tells a wrong corner (an
            # identification error) from a reach that stopped short of the right one (the 5 cm rule, both 0)
            rec.update(target_corner=self.target_corner, nearest_corner=nearest,
                       attempt_to_target_cm=None if d is None else round(float(d[self.target_corner]) * 100, 2))
            if self.task == "cloth-corner-box":                        # "the correct visible cloth corner"
                target, rec["target_id"] = self.target_corner, int(committed == self.target_corner)
            else:                                                    # "a visible cloth corner" (Sec. 7.1.4)
                target = committed if committed is not None else self.target_corner
                rec["target_id"] = int(committed is not None)
            rec["grasp"] = distance_score(np.linalg.norm(g["point"][:2] - corners0[target, :2])) \
                if g is not None and tr["cloth_lifted"] else 0.0
            if self.task == "cloth-corner-box":
                inside = self.box.contains(cl.x[:, :2]) & (cl.x[:, 2] < BOX_WALL_H + 0.02)
                rec["placement"] = int(cl.pinned is None and inside.mean() >= 0.5)
            else:
                d = np.linalg.norm(cl.x[cl.corners[target], :2] - cl.x[cl.corners[cl.opposite(target)], :2])
                rec["fold"] = distance_score(d) if cl.pinned is None else 0.0
        return rec


def distance_score(d):
    """Thesis grasp / fold score (Secs. 7.1.3-7.1.4): 1 within 2 cm, 0.5 within 2-5 cm, else 0."""
    return 1.0 if d <= 0.02 else 0.5 if d <= 0.05 else 0.0


# === 8. Scripted experts: end-effector waypoints -> IK -> smooth joint-space interpolation -> FK poses ==========

PAN_AXIS_XY = np.array([0.0388353, 0.0])          # shoulder_pan axis position in base_link (URDF)


def down_rotation(yaw):
    """EE orientation with the approach axis (z) pointing down and the EE x axis at world yaw."""
    x, z = np.array([math.cos(yaw), math.sin(yaw), 0.0]), np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], 1)


class Expert:
    """Scripted demonstrator (Sec. 7.1: rest -> vertical approach -> grasp -> transport -> release -> rest): EE-space
    waypoints from the true state at reset, solved with warm-started robot.ik, eased in joint space, returned as
    absolute ee6d poses fk(q) (every action reachable); randomised timing, heights and drop point."""

    def __init__(self, world):
        self.world = world                           # just reset: one Expert per episode
        self.plan = self._make_plan()                # (T, 20) ee6d actions

    @property
    def done(self):
        return self.world.t >= len(self.plan)

    def chunk(self, n=30):
        """The next n ee6d actions (n, 20) from the world's current step (the last pose repeats at the end)."""
        return self.plan[np.minimum(np.arange(self.world.t, self.world.t + n), len(self.plan) - 1)].copy()

    def act(self):
        return self.chunk(1)[0]

    def _make_plan(self):
        w = self.world
        rng = np.random.default_rng([w.seed, w.episode, 7])
        q0, _, g0 = w.arm.read()
        qs, gs, q = [q0], [float(g0)], q0.copy()
        for pos, yaw, g, secs, wopen, vertical in self._waypoints(rng):   # tcp xyz, yaw, gripper, s, opening, down
            R = down_rotation(yaw)
            q_new, _ = robot.ik(robot.make_pose(np.asarray(pos) - R @ tcp_local(wopen), R), q,
                                rot_weight=0.1 if vertical else 0.02, max_iters=60, restarts=False)
            n = max(1, int(round(secs * w.control_hz * rng.uniform(0.92, 1.08))))
            s = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, n + 1) / n)  # cosine ease in/out
            qs.extend(q + s[:, None] * (q_new - q))
            gs.extend([g] * n)
            q = q_new
        ee6d = robot.pose_to_ee6d(robot.fk(np.array(qs)), np.array(gs))     # (T + 1, 10), from the start pose
        return np.pad(ee6d, ((0, 0), (0, 10)))[1:]                          # + 10 zeros (one arm), start dropped

    @staticmethod
    def _yaw_at(xy, face_yaw=None):
        """Natural EE yaw for a vertical grasp at xy (wrist roll near 0), turned by <= 45 deg so the jaws close on a
        pair of faces of an object whose face normal is at face_yaw (if given)."""
        a = math.atan2(xy[1] - PAN_AXIS_XY[1], xy[0] - PAN_AXIS_XY[0]) + math.pi
        return a if face_yaw is None else a + (face_yaw - a + math.pi / 4) % (math.pi / 2) - math.pi / 4

    def _waypoints(self, rng):
        """(tcp xyz, yaw, gripper, seconds, jaw opening planned for, vertical?) for the task at hand."""
        w, u = self.world, lambda lo, hi: float(rng.uniform(lo, hi))
        rest, wopen = robot.fk(SIM_REST_Q)[:3, 3], jaw_opening(JAW_OPEN_RAD)
        home = lambda: [(tuple(rest), self._yaw_at(rest[:2]), 0.0, u(2.0, 2.4), wopen, False),   # drawn last
                        (tuple(rest), self._yaw_at(rest[:2]), 0.0, 0.6, wopen, False)]
        if w.cubes:
            c = w.cubes[w.commanded]
            (cx, cy), yaw, wc = c.pos[:2], self._yaw_at(c.pos[:2], c.yaw), CUBE
            hover = CUBE + u(0.035, 0.045)
            bx, by = np.array(w.box.centre) + rng.uniform(-0.012, 0.012, 2)
            byaw, lift = self._yaw_at((bx, by)), u(0.105, 0.115)
            first = [((cx, cy, hover), yaw, 0.0, u(2.2, 2.6), wc, True)]
            if len(w.cubes) > 1:
                # Multicolour: first to a ready pose above the middle of the two cubes (the arm's pose does not tell
                # which cube yet), then over the commanded one. Our choice (the thesis shows no trajectory): a direct
                # rest -> cube move shows the side in the arm's pose within ~0.5 s, so few frames need the colour
                # word and a tiny policy never learned it (it picked a side at random); now ~2.5 s of each do.
                mx, my = np.mean([k.pos[:2] for k in w.cubes], axis=0)
                first = [((mx, my, READY_Z), self._yaw_at((mx, my)), 0.0, u(2.2, 2.6), wc, True),
                         ((cx, cy, hover), yaw, 0.0, u(1.4, 1.6), wc, True)]
            low = (cx, cy, CUBE / 2 + 0.002)
            return first + [((cx, cy, CUBE / 2 + 0.012), yaw, 0.0, u(1.0, 1.2), wc, True),
                            (low, yaw, 0.0, 0.6, wc, True), (low, yaw, 1.0, 1.0, wc, True),     # down, close
                            ((cx, cy, lift), yaw, 1.0, 1.2, wc, False),
                            ((bx, by, lift + 0.005), byaw, 1.0, u(2.0, 2.4), wc, False),
                            ((bx, by, lift), byaw, 0.0, 0.8, wc, False)] + home()
        cl, k = w.cloth, w.target_corner
        C, F = cl.x[cl.corners[k]], cl.x[cl.corners[cl.opposite(k)]]
        g = C[:2] + cl.inward(k) * u(0.004, 0.008)                  # pinch just inside the corner
        yaw, pinch = self._yaw_at(g), (*g, C[2] + 0.010)             # a folded corner lies a layer higher
        # the fixed jaw stays where it is and the moving jaw closes onto it: plan the closed-jaw grasp point
        wp = [((*g, 0.07), yaw, 0.0, u(2.2, 2.6), 0.0, True), ((*g, 0.025), yaw, 0.0, u(1.0, 1.2), 0.0, True),
              (pinch, yaw, 0.0, 0.5, 0.0, True), (pinch, yaw, 1.0, 0.9, 0.0, True)]
        if w.task == "cloth-corner-box":
            bx, by = np.array(w.box.centre)
            tx, ty = bx + u(-0.01, 0.01), by - u(0.02, 0.035)
            ty_yaw = self._yaw_at((tx, ty))
            wp += [((*g, u(0.13, 0.14)), yaw, 1.0, 1.4, 0.0, False),
                   ((tx, ty, 0.13), ty_yaw, 1.0, u(2.4, 2.8), 0.0, False),
                   ((tx, ty, 0.08), ty_yaw, 1.0, 1.0, 0.0, False), ((tx, ty, 0.08), ty_yaw, 0.0, 0.8, 0.0, False)]
            return wp + home()
        # fold along a low, flat half-circle about the diagonal's midpoint (Sec. 7.1.4: corner onto the opposite
        # corner) so the lower half is never dragged; stop a little short: the draped top layer spreads as it settles
        d = F[:2] - C[:2]
        end = F[:2] - d / np.linalg.norm(d) * u(0.004, 0.008)
        M, h = (g + end) / 2, u(0.065, 0.075)
        for a in np.linspace(0.0, math.pi, 7)[1:]:
            xy = M + (g - M) * math.cos(a)
            wp.append(((*xy, CLOTH_T + 0.012 + h * math.sin(a)), self._yaw_at(xy), 1.0, u(0.5, 0.6), 0.0, False))
        ey = self._yaw_at(end)
        return wp + [((*end, 0.014), ey, 1.0, 0.6, 0.0, True), ((*end, 0.014), ey, 0.0, 0.7, 0.0, True),
                     ((*end, 0.06), ey, 0.0, 0.8, 0.0, False)] + home()


# === 9. CLI: demo filmstrip, expert scoring, speed check =========================================================

def run_expert_episode(world, config=None, record=False):
    """Reset, run the scripted expert to its end, return (trial record, list of observations if record)."""
    world.reset(config=config)
    expert, frames = Expert(world), []
    while not expert.done and not world.done:
        if record:
            frames.append(world.observe(annotations=False))
        world.step(expert.act())
    return world.score(), frames + ([world.observe(annotations=False)] if record else [])


def filmstrip(frames, path, n=8):
    """Write a PNG: n evenly spaced frames, primary view on top, wrist view below."""
    import io
    from machinery.files import write_atomic          # the project's one file writer (torch-free)
    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int)
    buf = io.BytesIO()
    Image.fromarray(np.concatenate([np.concatenate([frames[i][v] for i in idx], 1) for v in ("primary", "wrist")],
                                   0)).save(buf, format="PNG")
    write_atomic(path, buf.getvalue())
    return path


def _at_least(lo):
    def parse(text):
        if not text.lstrip("-").isdigit() or int(text) < lo:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number >= {lo}")
        return int(text)
    return parse


def main(argv=None):
    from machinery.cli import OneLineParser                 # a bad flag: one line, exit code 2
    ap = OneLineParser(prog="sim.py", description="Toy SO-101 world (thesis Sec. 7.1 tasks)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("demo", help="run the scripted expert once and write a filmstrip PNG")
    d.add_argument("--task", default="pickplace-multicolor", choices=TASKS)
    d.add_argument("--out", default="runs/sim_demo", help="output folder (created)")
    d.add_argument("--seed", type=_at_least(0), default=0, help="episode seed (layout and expert randomisation)")
    d.add_argument("--image-size", type=_at_least(16), default=128, help="image side in pixels (64 tiny, 224 full)")
    d.add_argument("--eval-config", default=None, help="index/name of an evaluation layout instead of a training one")
    d.add_argument("--frames", type=_at_least(1), default=8, help="frames in the filmstrip")
    s = sub.add_parser("score", help="run the expert on N episodes and print success rates + JSONL records")
    s.add_argument("--task", default="pickplace-orange", choices=TASKS)
    s.add_argument("--episodes", type=_at_least(1), default=20, help="number of seeded episodes")
    s.add_argument("--eval", action="store_true", help="cycle through the evaluation layouts instead of training ones")
    s.add_argument("--jsonl", default=None, help="append the trial records to this file")
    b = sub.add_parser("bench", help="render and step speed on this CPU (one core)")
    b.add_argument("--image-size", type=_at_least(16), default=128)
    args = ap.parse_args(argv)
    try:
        if args.cmd == "demo":
            w, cfg = World(args.task, seed=args.seed, image_size=args.image_size), args.eval_config
            if cfg is not None:
                names = [c for c, _ in eval_layouts(args.task)]
                cfg = names[int(cfg)] if cfg.isdigit() and int(cfg) < len(names) else cfg
            rec, frames = run_expert_episode(w, config=cfg, record=True)
            os.makedirs(args.out, exist_ok=True)
            path = filmstrip(frames, os.path.join(args.out, f"{args.task}_seed{args.seed}.png"), args.frames)
            print(f"{args.task}: '{w.instruction}' {len(frames) - 1} steps ({(len(frames) - 1) / w.control_hz:.1f} s "
                  f"simulated) -> {path}")
            print(json.dumps(rec))
        elif args.cmd == "score":
            if args.jsonl:                               # the one output rule, before any episode runs
                from machinery.files import check_output_path
                check_output_path("--jsonl", args.jsonl)
            w, layouts, recs = World(args.task, seed=0), eval_layouts(args.task), []
            for ep in range(args.episodes):
                w.reset(seed=ep)
                rec, _ = run_expert_episode(w, config=layouts[ep % len(layouts)][0] if args.eval else None)
                recs.append(dict(rec, trial=ep))
            keys = [k for k in recs[0] if k not in "model task config trial commanded distractor side".split()]
            print(f"{args.task}: {args.episodes} expert episodes: " +
                  ", ".join(f"{k} {np.mean([r[k] for r in recs]):.3f}" for k in keys))
            if args.jsonl:                               # appended: the old lines and the new ones, written atomically
                from machinery.files import write_atomic
                old = open(args.jsonl).read() if os.path.exists(args.jsonl) else ""
                write_atomic(args.jsonl, old + "".join(json.dumps(r) + "\n" for r in recs))
        elif args.cmd == "bench":
            w = World("cloth-corner-fold", seed=0, image_size=args.image_size)
            e = Expert(w)
            w.step(e.chunk(40))
            V = sum(w._scene_parts(w.ee_pose(), w._opening()), Scene()).arrays()
            t = time.process_time()
            for _ in range(200):
                render(V, w.primary, w.light)
            dt, t = (time.process_time() - t) / 200, time.process_time()
            for _ in range(20):
                w.observe(annotations=True)
            do, t = (time.process_time() - t) / 20, time.process_time()
            w.step(e.chunk(40))
            ds = (time.process_time() - t) / 40
            print(f"render {args.image_size}x{args.image_size} ({len(V[0])} quads): {1 / dt:.0f} frames/s; "
                  f"observe (2 views + annotations): {1 / do:.0f} /s; control step (cloth held): {ds * 1e3:.1f} ms")
    except (ValueError, OSError) as e:                  # a bad layout name, an unwritable --out: one line, exit 2
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from machinery.cli_guard import cli
    sys.exit(cli(main, "sim.py"))
