"""sim.py -- a toy SO-101 tabletop world with the four thesis tasks (thesis Sec. 7.1, Table 1, Figs. 5-7):
cameras, a numpy + pillow polygon renderer, rigid cubes, a position-based-dynamics cloth, scripted experts
and automatic stage scoring that writes trial records (docs/conventions.md "Trial logs"). The arm is robot.py's:
its joints are driven by robot.Controller over robot.EmulatedSO101 (the same packets as the real arm) on a
simulated clock. "facts Sn.n" means a section of docs/facts.md.

Run it:
    python sim.py demo --task pickplace-multicolor --out runs/sim_demo      # expert episode -> filmstrip PNG (~2 s)
    python sim.py demo --task cloth-corner-fold --out runs/sim_demo --image-size 224 --eval-config 0
    python sim.py score --task cloth-corner-box --episodes 20 [--eval]        # expert stage rates (+ --jsonl FILE)
    python sim.py bench                                                       # render / step speed on this CPU

Use it (data.py records demonstrations, eval.py runs policies closed loop):
    w = World("pickplace-multicolor", seed=0, image_size=64); w.reset()          # or reset(config=..., **layout)
    expert = Expert(w)
    while not expert.done and not w.done:
        obs = w.observe()          # primary, wrist (H,W,3) uint8, state_ee6d (20,), joints (6,), instruction,
        w.step(expert.act())       #   annotations {target_px, corners_px, segmentation, objects, ...}
    record = w.score(model="expert", trial=0)                # trial record (docs/conventions.md "Trial logs")
    for config, kwargs in eval_layouts("cloth-corner-box"): w.reset(config=config)

Dimension legend:
    H, W        image height / width in pixels (square, World(image_size=...))
    P           number of polygons in a scene; every polygon is a quad (P, 4, 3) (triangles repeat a vertex)
    N           cloth particles (n x n grid, row-major: index = i * n + j); E distance constraints
    q (5,)      arm joints in URDF radians (robot.JOINT_NAMES); jaw angle separately in radians
    ee6d (20,)  [xyz, rot6d, gripper (1 = closed)] for the arm, then 10 zeros (docs/conventions.md "Actions")
    uv (.., 2)  pixel coordinates x = column, y = row; pixel (c, r) covers [c, c+1) x [r, r+1)

World frame = robot base_link (metres, z up, the arm faces +x); the table top is the plane z = 0.
"Left"/"right" ("L"/"R") are as seen in the primary (frontal) camera image: it faces the robot from +x, so the
image's left is the robot's right (-y). The thesis does not say whose left it means; we fix the viewer's.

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

Departures from the thesis (real arm, real objects) and choices the thesis leaves open, flagged here:
  - geometry (cube edge 4 cm, 13 cm cloth, box sizes, positions) is ours; Figs. 5-7 are photographs without
    coordinates, so the four evaluation positions/configurations below are stand-ins with the same structure;
  - arm links are drawn as boxes along the URDF joint chain (no meshes); the jaw opening is linear in the jaw
    angle through two points (5 mm at 0 rad, 40 mm at 0.46 rad; facts S3.2), capped at 10 cm;
  - physics is kinematic for the arm (no collisions between arm and objects), cubes attach when the jaws close
    around them, the cloth is PBD (distance constraints with long-range attachments, gravity, table/box contact,
    static + kinetic friction, a crude layering rule instead of true self-collision);
  - control runs at 7.5 Hz simulated time (the thesis resamples its 30 fps recordings to 7.5 Hz, Sec. 7.2):
    one controller tick per control step, 2 physics/servo substeps;
  - the scripted experts know the true object state (a human demonstrator's eyes); episodes last ~12-15 s of
    simulated time (Table 1's human demonstrations: 22-30 s);
  - the multicolour expert first moves to a ready pose above the middle of the two cubes, then to the commanded
    one (Expert._waypoints says why: it makes the colour word matter in ~2.5 s of every demonstration).
"""
import argparse
import json
import math
import os
import time
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

import robot

# ==================================================================================================
# 1. Tasks (thesis Table 1) and scene constants
# ==================================================================================================

TASKS = ["pickplace-orange", "pickplace-multicolor", "cloth-corner-box", "cloth-corner-fold"]
# Instruction strings exactly as Table 1 (no trailing period); {color} filled per episode for multicolor.
INSTRUCTIONS = {
    "pickplace-orange": "Pick up orange cube and place inside white box",
    "pickplace-multicolor": "Pick up {color} cube and place inside white box",
    "cloth-corner-box": "Pick the cloth by a visible corner and drop the cloth into the box",
    "cloth-corner-fold": "Pick up a visible corner of the cloth and fold it over to the opposite side",
}
TRAIN_COLOURS = ["orange", "blue", "black"]            # Sec. 7.1 "blue, orange, and black cubes"
# Table 4's six commanded/distractor pairs: K/K, K/U, U/U families, both colours commanded.
EVAL_PAIRS = [("orange", "blue"), ("blue", "orange"), ("orange", "red"), ("red", "orange"),
              ("red", "yellow"), ("yellow", "red")]
COLOURS = {"orange": (255, 115, 10), "blue": (25, 75, 230), "black": (20, 20, 24), "red": (215, 15, 30),
           "yellow": (245, 215, 10)}
TABLE_RGB, BOX_RGB, CLOTH_RGB = (196, 184, 166), (246, 246, 242), (112, 114, 124)
ARM_RGB, JAW_RGB, BACKGROUND_RGB = (232, 232, 224), (96, 98, 108), (60, 64, 72)
# Semantic segmentation labels of the primary view (annotations["segmentation"]), by what a camera sees: object
# kind and, for cubes, colour, never the cube's role in the instruction (the DINOv2 stand-in is built on these).
SEG = {"background": 0, "table": 1, "box": 2, "arm": 3, "cloth": 4, **{f"cube_{c}": 5 + i for i, c in enumerate(COLOURS)}}

CUBE = 0.04                    # cube edge (m); large enough to span ~5 px at 64x64 in the primary view
BOX_WALL_H = 0.045             # box wall height (m)
BOX_INNER = {"cube": 0.10, "cloth": 0.15}      # inner side of the square box (m), per task family
BOX_CENTRE = {"L": (0.13, -0.20), "R": (0.13, 0.20)}   # box centre xy for side L (-y) / R (+y)
CLOTH_SIDE, CLOTH_N = 0.13, 9  # square grey cloth, 9x9 particles (1.6 cm spacing)
CLOTH_T = 0.003                # cloth thickness: contact offset above supports and between layers (m)

# Jaw model in gripper_frame_link coordinates (facts S3.2): z = approach, -x = toward the moving jaw;
# the fixed jaw's inner pad face lies at x = -6 mm; pads 5 mm apart at jaw 0 rad and 40 mm at 0.46 rad.
PAD_X = -0.006
JAW_W0, JAW_DWDQ = 0.005, (0.040 - 0.005) / 0.46     # opening w(q_jaw) = w0 + dw/dq * q_jaw, clipped >= 0
JAW_LEN = 0.05                                        # pad length back from the tip along -z (m)
READY_Z = 0.11                 # multicolour expert's ready pose height above the table (m), between the cubes

# Start/rest pose of every episode ("the robot starts from a resting position", Sec. 7.1): arm folded up
# and back, jaw pointing down-forward, so the workspace is unoccluded in the primary view (chosen with fk()).
SIM_REST_Q = np.array([0.0, -1.4, 0.5, 1.5, 0.0])


def jaw_opening(q_jaw):
    """Pad separation (m) for a jaw angle (rad), linear through the two points of facts S3.2, clipped to 0..10 cm."""
    return min(0.10, max(0.0, JAW_W0 + JAW_DWDQ * float(q_jaw)))


# ==================================================================================================
# 2. Cameras: pinhole, OpenCV axes (x right, y down, z forward)
# ==================================================================================================

def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """Camera-to-world (4, 4) for a camera at eye looking at target (OpenCV axes: z forward, y down)."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:                                   # looking straight along up: pick any x
        x = np.cross(z, (1.0, 0.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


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

    def to_camera(self, P):
        """World points (..., 3) -> camera coordinates (..., 3)."""
        R, t = self.T_wc[:3, :3], self.T_wc[:3, 3]
        return (np.asarray(P, dtype=np.float64) - t) @ R                 # R^T (P - t), row-vector form

    def project(self, P):
        """World points (..., 3) -> (uv (..., 2), depth (...)); points behind the camera get nan uv."""
        Pc = self.to_camera(P)
        K = self.K
        z = Pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = np.where(z > 1e-6, z, np.nan)
            uv = np.stack([K[0, 0] * Pc[..., 0] / zs + K[0, 2], K[1, 1] * Pc[..., 1] / zs + K[1, 2]], -1)
        return uv, z


PRIMARY_EYE, PRIMARY_TARGET, PRIMARY_FOV = (0.48, 0.0, 0.40), (0.14, 0.0, 0.03), 55.0
# Wrist camera in gripper_frame_link coordinates: behind the fixed jaw, looking along the approach axis (+z),
# aimed a little toward the moving jaw so the grasp point between the pads is near the image centre.
WRIST_EYE_EE, WRIST_TARGET_EE, WRIST_FOV = (0.030, 0.040, -0.110), (-0.025, 0.0, 0.06), 70.0


# ==================================================================================================
# 3. Renderer: depth-sorted, flat-shaded quads drawn with pillow (no per-pixel Python)
# ==================================================================================================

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
    """A bag of quads: vertices (P, 4, 3), outward normals (P, 3), base colours (P, 3), labels (P,),
    two_sided (P,) and layer (P,) (layer 0 is drawn first regardless of depth: the table)."""

    def __init__(self):
        self.V, self.N, self.C, self.L, self.two, self.layer = [], [], [], [], [], []

    def add(self, V, N, rgb, label, two_sided=False, layer=1):
        V = np.asarray(V, dtype=np.float64).reshape(-1, 4, 3)
        n = V.shape[0]
        self.V.append(V)
        self.N.append(np.asarray(N, dtype=np.float64).reshape(n, 3))
        self.C.append(np.broadcast_to(np.asarray(rgb, dtype=np.float64), (n, 3)))
        self.L.append(np.full(n, label, np.uint8))
        self.two.append(np.full(n, two_sided, bool))
        self.layer.append(np.full(n, layer, np.int8))

    def arrays(self):
        return tuple(np.concatenate(a) for a in (self.V, self.N, self.C, self.L, self.two, self.layer))


# Unit cube corners and its 6 faces (vertex order counter-clockwise seen from outside) with outward axes.
_CUBE_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
_CUBE_FACES = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
_CUBE_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], dtype=np.float64)


def box_quads(T, half, lo=None):
    """Faces of an oriented box: pose T (4, 4), half extents (3,) (or explicit lo/hi corners in T's frame).
    Returns V (6, 4, 3), N (6, 3) in the parent frame."""
    half = np.asarray(half, dtype=np.float64)
    centre = np.zeros(3) if lo is None else np.asarray(lo, dtype=np.float64) + half
    local = centre + _CUBE_CORNERS * half                             # (8, 3)
    world = local @ T[:3, :3].T + T[:3, 3]
    return world[_CUBE_FACES], _CUBE_NORMALS @ T[:3, :3].T


def _clip_near(poly, near):
    """Sutherland-Hodgman clip of one camera-space polygon (k, 3) against z >= near (rare, Python is fine)."""
    out = []
    for a, b in zip(poly, np.roll(poly, -1, 0)):
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)


def render(scene_arrays, cam, light, segmentation=False, near=0.01):
    """Draw a scene from a camera. Returns (rgb uint8 (H, W, 3), seg uint8 (H, W) or None).
    Painter's algorithm: quads sorted far to near by mean depth (layer 0 first), flat Lambert shading."""
    V, N, C, L, two, layer = scene_arrays
    W, H = cam.width, cam.height
    K = cam.K
    R, t = cam.T_wc[:3, :3], cam.T_wc[:3, 3]
    Vc = (V - t) @ R                                                   # (P, 4, 3) camera coordinates
    centre_c = Vc.mean(1)                                              # (P, 3)
    Nc = N @ R                                                         # (P, 3) normals in camera axes
    facing = np.einsum("pk,pk->p", Nc, centre_c)                       # < 0: front face toward the camera
    keep = (facing < 0) | two
    z = Vc[..., 2]
    keep &= z.max(1) > near
    # shading: Lambert with |n.l| for two-sided quads (flipped toward the viewer), ambient floor
    ldir = np.asarray(light.direction, dtype=np.float64)
    ldir = ldir / np.linalg.norm(ldir)
    Nv = np.where((two & (facing > 0))[:, None], -N, N)
    lam = np.clip(Nv @ ldir, 0.0, 1.0)
    shade = light.ambient + (1.0 - light.ambient) * lam                # (P,)
    rgb = np.clip(C * shade[:, None] * light.gain()[None], 0, 255).astype(np.uint8)
    idx = np.nonzero(keep)[0]
    order = idx[np.lexsort((-centre_c[idx, 2], layer[idx]))]           # layer first, then far -> near
    zc = np.maximum(z, near)
    uv = np.stack([K[0, 0] * Vc[..., 0] / zc + K[0, 2], K[1, 1] * Vc[..., 1] / zc + K[1, 2]], -1) - 0.5
    # pillow treats integer coordinates as pixel centres; our continuous convention puts centres at +0.5
    mixed = (z.min(1) < near)
    inside = ~((uv[..., 0].max(1) < -1) | (uv[..., 0].min(1) > W + 1) |
               (uv[..., 1].max(1) < -1) | (uv[..., 1].min(1) > H + 1))
    flat = uv.reshape(-1, 8).tolist()
    cols = rgb.tolist()
    img = Image.new("RGB", (W, H), tuple(int(c * g) for c, g in zip(BACKGROUND_RGB, light.gain().clip(0, 1.5))))
    draw = ImageDraw.Draw(img)
    seg = Image.new("L", (W, H), 0) if segmentation else None
    sdraw = ImageDraw.Draw(seg) if segmentation else None
    for p in order.tolist():
        if mixed[p]:                                                   # straddles the near plane: clip it
            poly = _clip_near(Vc[p], near)
            if len(poly) < 3:
                continue
            pts = np.stack([K[0, 0] * poly[:, 0] / poly[:, 2] + K[0, 2],
                            K[1, 1] * poly[:, 1] / poly[:, 2] + K[1, 2]], -1) - 0.5
            pts = pts.reshape(-1).tolist()
        elif inside[p]:
            pts = flat[p]
        else:
            continue
        draw.polygon(pts, fill=tuple(cols[p]))
        if segmentation:
            sdraw.polygon(pts, fill=int(L[p]))
    out = np.asarray(img)
    return out, (np.asarray(seg) if segmentation else None)


# ==================================================================================================
# 4. Objects: rigid cubes, the box, a position-based-dynamics cloth
# ==================================================================================================

@dataclass
class Cube:
    colour: str
    pos: np.ndarray                    # (3,) centre, world
    yaw: float = 0.0
    held: bool = False
    T_rel: np.ndarray = None           # (4, 4) cube pose in the EE frame while held
    vz: float = 0.0                    # falling speed after a release (m/s)

    def pose(self):
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = self.pos
        return T


@dataclass
class Box:
    """Open white box on the table: a floor and four walls (drawn two-sided)."""
    centre: tuple
    inner: float
    wall_h: float = BOX_WALL_H

    def contains(self, xy, margin=0.0):
        """True where xy (..., 2) lies inside the inner footprint shrunk by margin."""
        d = np.abs(np.asarray(xy, dtype=np.float64) - np.asarray(self.centre))
        return np.all(d <= self.inner / 2 - margin, axis=-1)

    def quads(self):
        cx, cy = self.centre
        h, a, z = self.inner / 2, self.wall_h, 0.002
        floor = [[cx - h, cy - h, z], [cx + h, cy - h, z], [cx + h, cy + h, z], [cx - h, cy + h, z]]
        walls = [[[cx - h, cy - h, 0], [cx + h, cy - h, 0], [cx + h, cy - h, a], [cx - h, cy - h, a]],
                 [[cx + h, cy - h, 0], [cx + h, cy + h, 0], [cx + h, cy + h, a], [cx + h, cy - h, a]],
                 [[cx + h, cy + h, 0], [cx - h, cy + h, 0], [cx - h, cy + h, a], [cx + h, cy + h, a]],
                 [[cx - h, cy + h, 0], [cx - h, cy - h, 0], [cx - h, cy - h, a], [cx - h, cy + h, a]]]
        normals = [[0, 0, 1], [0, -1, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0]]
        return np.array([floor] + walls), np.array(normals, dtype=np.float64)

    def support(self, xy):
        """Height of the support surface under xy (..., 2): box floor inside, wall top on the walls, else 0."""
        xy = np.asarray(xy, dtype=np.float64)
        d = np.abs(xy - np.asarray(self.centre)).max(-1)
        return np.where(d <= self.inner / 2 - 0.004, 0.002, np.where(d <= self.inner / 2 + 0.004, self.wall_h, 0.0))


class Cloth:
    """Square cloth as an n x n particle grid with position-based dynamics (Mueller et al. 2007 style):
    Verlet prediction under gravity, then Jacobi-averaged distance-constraint projection (structural, shear,
    bending), support contact with friction, and a crude self-repulsion so folded layers stack.
    A grasp pins one particle to the gripper (inverse mass 0)."""

    def __init__(self, centre, yaw, side=CLOTH_SIDE, n=CLOTH_N):
        self.n, self.side, self.spacing = n, side, side / (n - 1)
        g = (np.arange(n) / (n - 1) - 0.5) * side
        u, v = np.meshgrid(g, g, indexing="ij")                    # (n, n) local coords, row-major
        c, s = math.cos(yaw), math.sin(yaw)
        x = np.stack([centre[0] + c * u - s * v, centre[1] + s * u + c * v, np.full_like(u, CLOTH_T)], -1)
        self.x = x.reshape(-1, 3)                                   # (N, 3)
        self.x_prev = self.x.copy()
        ij = np.arange(n * n).reshape(n, n)
        pairs, stiff = [], []
        for (di, dj), k in (((0, 1), 1.0), ((1, 0), 1.0), ((1, 1), 0.7), ((1, -1), 0.7),
                            ((0, 2), 0.25), ((2, 0), 0.25)):
            a = ij[max(0, -di):n - max(0, di), max(0, -dj):n - max(0, dj)]
            b = ij[max(0, -di) + di:n - max(0, di) + di, max(0, -dj) + dj:n - max(0, dj) + dj]
            pairs.append(np.stack([a.ravel(), b.ravel()], 1))
            stiff.append(np.full(a.size, k))
        self.pairs = np.concatenate(pairs)                          # (E, 2)
        self.k = np.concatenate(stiff)                              # (E,)
        # cloth buckles freely: shear/bend edges resist stretch, and compression only below a floor (shear cells
        # may not collapse in-plane below 60 % of their diagonal; bending is free down to the layering gap)
        self.stretch_only = self.k < 1.0
        self.rest = np.linalg.norm(self.x[self.pairs[:, 1]] - self.x[self.pairs[:, 0]], axis=1)
        a, b = self.pairs[:, 0], self.pairs[:, 1]
        self._ia3, self._ib3 = (a[:, None] * 3 + np.arange(3)).ravel(), (b[:, None] * 3 + np.arange(3)).ravel()
        self._inv_cnt = 1.0 / np.maximum(np.bincount(a, minlength=n * n) + np.bincount(b, minlength=n * n), 1)[:, None]
        self.min_len = np.where(np.isclose(self.k, 0.7), 0.6, 0.0) * self.rest
        self.rest_all = np.linalg.norm(self.x[:, None] - self.x[None], axis=-1)   # (N, N) flat rest distances
        gi = np.stack(np.divmod(np.arange(n * n), n), 1)
        self.far_pair = np.abs(gi[:, None] - gi[None]).max(-1) >= 2  # (N, N) grid-distance >= 2
        self.corners = np.array([0, n - 1, n * n - 1, n * (n - 1)])  # grid corners, going around the square
        self.pinned = None                                          # (index, target xyz) or None
        self._self_contact = np.zeros(n * n, bool)
        self.asleep = False

    def opposite(self, k):
        """Index into self.corners of the corner diagonally opposite corner k (0..3)."""
        return (k + 2) % 4

    def quads(self):
        """Cloth cells as two-sided quads (V (n-1)^2 x 4 x 3, normals)."""
        n = self.n
        X = self.x.reshape(n, n, 3)
        V = np.stack([X[:-1, :-1], X[1:, :-1], X[1:, 1:], X[:-1, 1:]], 2).reshape(-1, 4, 3)
        Nrm = np.cross(V[:, 2] - V[:, 0], V[:, 3] - V[:, 1])
        Nrm /= np.linalg.norm(Nrm, axis=1, keepdims=True) + 1e-12
        return V, Nrm

    def step(self, dt, support, iters=10, damping=0.98, mu=0.8, static_slip=0.045):
        """One PBD substep. support(xy (N, 2)) -> surface height (N,). static_slip (m/s): slower creep sticks."""
        if self.asleep and self.pinned is None:
            return
        x, xp = self.x, self.x_prev
        v = (x - xp) * damping
        on = x[:, 2] <= support(x[:, :2]) + CLOTH_T + 1e-4               # resting on a support last step
        on |= self._self_contact                                        # or on another cloth layer
        v[on, :2] *= (1.0 - mu)                                         # kinetic friction: tangential damping
        self.x_prev = x.copy()
        x = x + v
        x[:, 2] -= 9.81 * dt * dt                                       # gravity
        w = np.ones(len(x))
        if self.pinned is not None:
            i, p = self.pinned
            w[i] = 0.0
            x[i] = p
        a, b = self.pairs[:, 0], self.pairs[:, 1]
        N = len(x)
        wa, wb = (self.k * w[a] / (w[a] + w[b] + 1e-12)), (self.k * w[b] / (w[a] + w[b] + 1e-12))
        for it in range(iters):
            d = x[b] - x[a]                                             # (E, 3)
            L = np.sqrt(np.einsum("ec,ec->e", d, d)) + 1e-12
            C = L - self.rest
            C = np.where(self.stretch_only, np.maximum(C, 0.0) + np.minimum(L - self.min_len, 0.0), C)
            f = (C / L)[:, None] * d                                    # (E, 3) full correction along the edge
            dx = (np.bincount(self._ia3, (f * wa[:, None]).ravel(), 3 * N) -
                  np.bincount(self._ib3, (f * wb[:, None]).ravel(), 3 * N)).reshape(N, 3)
            x += 1.8 * dx * self._inv_cnt                               # over-relaxed Jacobi average
            if self.pinned is not None:
                # long-range attachment (Kim et al. 2012): no particle farther from the pinned one than its
                # rest distance, so a lifted cloth drags along instead of stretching (Jacobi alone is slow)
                i = self.pinned[0]
                d = x - x[i]
                L = np.linalg.norm(d, axis=1) + 1e-12
                r = self.rest_all[i] * 1.02
                over = L > r
                x[over] = x[i] + d[over] * (r[over] / L[over])[:, None]
            if it == iters // 2:                                        # layering, once per substep
                # a particle over another layer (within the grid spacing horizontally, not a grid neighbour)
                # is kept 2 thicknesses above it: the upper one is the one that was higher last step
                dxy = x[:, None, :2] - x[None, :, :2]                    # (N, N, 2)
                near = (np.einsum("ijc,ijc->ij", dxy, dxy) < (0.75 * self.spacing) ** 2) & self.far_pair
                dz = x[:, None, 2] - x[None, :, 2]                       # z_i - z_j
                upper = self.x_prev[:, None, 2] >= self.x_prev[None, :, 2]
                need = near & upper & (dz < 2 * CLOTH_T)
                self._self_contact = need.any(1)
                if self._self_contact.any():
                    lift = np.where(need, 2 * CLOTH_T - dz, 0.0).max(1)
                    x[:, 2] += lift * w
            h = support(x[:, :2]) + CLOTH_T                            # support contact (z only)
            x[:, 2] = np.maximum(x[:, 2], h)
        # static friction: a particle resting on a support that would creep less than static_slip stays put
        slip = x[:, :2] - self.x_prev[:, :2]
        stick = on & (w > 0) & (np.einsum("nc,nc->n", slip, slip) < (static_slip * dt) ** 2)
        x[stick, :2] = self.x_prev[stick, :2]
        if self.pinned is not None:
            x[self.pinned[0]] = self.pinned[1]
        self.x = x
        self.asleep = self.pinned is None and float(np.abs(x - self.x_prev).max()) < 2e-5


# ==================================================================================================
# 5. The arm: joints driven through robot.py's controller over the emulated servo bus
# ==================================================================================================

JAW_CLOSED_RAD, JAW_OPEN_RAD = robot.GRIPPER_LIMITS_RAD   # calibrated opening 0 -> lower limit, 1 -> upper


def opening_to_jaw(opening):
    """robot.py's gripper opening (0 closed .. 1 open, LeRobot 0..100 range) -> jaw angle (rad), linear."""
    return float(robot.gripper_open_to_rad(opening))


class EmulatedArm:
    """The real driver path on a simulated clock: robot.Controller (IK, EMA, step limit, calibrated clamp) ->
    robot.SO101 -> robot.FeetechBus -> packets -> robot.EmulatedSO101 (six emulated STS3215 servos).
    One controller tick per control step; advance(dt) moves the simulated servos."""

    def __init__(self, q0, control_hz):
        self.emu = robot.EmulatedSO101(q=np.asarray(q0, dtype=np.float64), gripper_open=1.0)
        self.so101 = robot.SO101(robot.FeetechBus(self.emu), robot.DEFAULT_CALIBRATION)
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
            q, opening = self.emu.true_joints()
            self._cache = (q, opening_to_jaw(opening), float(np.clip(1.0 - opening, 0.0, 1.0)))
        q, jaw, g = self._cache
        return q.copy(), jaw, g


class KinematicArm:
    """Ideal servos without the bus: IK on each command, joints slew toward the goal at a fixed speed.
    Only a fallback (driver="kinematic") for speed tests; the default is EmulatedArm."""
    SPEED = 3.0                                                     # rad/s, every joint (STS3215 ~ 4.7 rad/s)

    def __init__(self, q0):
        self.q = np.array(q0, dtype=np.float64)
        self.jaw = JAW_OPEN_RAD
        self.goal, self.jaw_goal = self.q.copy(), self.jaw

    def command(self, ee6d):
        T, g = robot.ee6d_to_pose(ee6d[:10])
        self.goal, _ = robot.ik(T, self.q, restarts=False, max_iters=30)
        self.jaw_goal = JAW_OPEN_RAD + (JAW_CLOSED_RAD - JAW_OPEN_RAD) * float(np.clip(g, 0, 1))

    def advance(self, dt):
        step = self.SPEED * dt
        self.q += np.clip(self.goal - self.q, -step, step)
        self.jaw += float(np.clip(self.jaw_goal - self.jaw, -2 * step, 2 * step))

    def read(self):
        """(q (5,), jaw angle rad, gripper state 0..1 (1 = closed))."""
        g = (self.jaw - JAW_OPEN_RAD) / (JAW_CLOSED_RAD - JAW_OPEN_RAD)
        return self.q.copy(), self.jaw, float(np.clip(g, 0, 1))


# ==================================================================================================
# 6. Layouts: training distributions and the thesis's evaluation layouts (Figs. 5-7)
# ==================================================================================================

# Fig. 5a: four held-out orange-cube positions, never sampled for training (exclusion radius below).
EVAL_ORANGE_XY = [(0.170, -0.060), (0.245, -0.035), (0.175, 0.065), (0.240, 0.060)]
HELD_OUT_RADIUS = 0.03
CUBE_SIDE_XY = {"L": (0.21, -0.07), "R": (0.21, 0.07)}           # Fig. 5b: one cube left, one right
# Figs. 6 and 7: four cloth configurations each (centre xy, yaw); yaw 45 deg = one corner toward the camera.
EVAL_CLOTH = {"cloth-corner-box": [((0.190, 0.030), 45.0), ((0.180, 0.045), 25.0), ((0.200, 0.020), 65.0),
                                   ((0.185, 0.010), 35.0)],
              "cloth-corner-fold": [((0.190, 0.000), 45.0), ((0.185, 0.020), 28.0), ((0.195, -0.020), 62.0),
                                    ((0.180, -0.005), 52.0)]}


def eval_layouts(task, family="thesis"):
    """The thesis's evaluation layouts as a list of (config, kwargs); World.reset(config=config, **kwargs)
    sets one up (each is attempted several times: 4 trials per position/configuration in the thesis).
    family="train-colours" (multicolour only, our addition): every ordered pair of TRAIN_COLOURS on both sides,
    12 layouts; the thesis's pairs never command black, so they cannot show that all three training colours
    were learned."""
    if family not in ("thesis", "train-colours"):
        raise ValueError(f"unknown layout family {family!r}; expected 'thesis' or 'train-colours'")
    if family == "train-colours":
        if task != "pickplace-multicolor":
            raise ValueError(f"the train-colours layouts are multicolour layouts, not {task} ones")
        pairs = [(c, d) for c in TRAIN_COLOURS for d in TRAIN_COLOURS if c != d]
        return [(f"{c}/{d}-{s}", dict(commanded=c, distractor=d, side=s, box_side="L")) for c, d in pairs for s in "LR"]
    if task == "pickplace-orange":
        return [(i, dict(cube_xy=xy, box_side="L")) for i, xy in enumerate(EVAL_ORANGE_XY)]
    if task == "pickplace-multicolor":                              # Table 4: 6 pairs x 2 sides (x 4 trials)
        return [(f"{c}/{d}-{s}", dict(commanded=c, distractor=d, side=s, box_side="L"))
                for c, d in EVAL_PAIRS for s in "LR"]
    if task in EVAL_CLOTH:
        return [(i, dict(cloth_xy=xy, cloth_yaw_deg=yaw)) for i, (xy, yaw) in enumerate(EVAL_CLOTH[task])]
    raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")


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
    if task == "cloth-corner-box":
        return dict(cloth_xy=(rng.uniform(0.175, 0.2), rng.uniform(0.0, 0.045)), cloth_yaw_deg=rng.uniform(22, 68))
    if task == "cloth-corner-fold":
        return dict(cloth_xy=(rng.uniform(0.175, 0.2), rng.uniform(-0.025, 0.025)), cloth_yaw_deg=rng.uniform(22, 68))
    raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")


# ==================================================================================================
# 7. The world
# ==================================================================================================

EPISODE_SECONDS = {"pickplace-orange": 22.0, "pickplace-multicolor": 22.0, "cloth-corner-box": 26.0,
                   "cloth-corner-fold": 26.0}                       # time limits (Table 1 average durations)


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tcp_local(w):
    """Grasp point between the pads in gripper_frame_link coordinates for opening w (m)."""
    return np.array([PAD_X - w / 2, 0.0, -0.012])


class World:
    """One task's tabletop: reset() a layout, step() ee6d actions through the arm controller, observe() images,
    state and expert annotations, score() a trial record (docs/conventions.md "Trial logs").

    task           one of TASKS
    seed           episode seeds: the k-th reset after World(seed=s) / reset(seed=s) draws from rng([s, k])
    image_size     primary (and, unless wrist_size, wrist) image side in pixels
    control_hz     control steps per simulated second (one ee6d action and one controller tick each)
    substeps       physics / servo substeps per control step
    light          Light(brightness, colour_temp_k) knob; default neutral
    camera_jitter  std (m) of the primary camera's eye/target jitter drawn at every reset; default 0 (off)
    driver         "emulated" (robot.Controller over robot.EmulatedSO101, default) or "kinematic" (ideal servos,
                   no bus; only for quick physics tests)"""

    def __init__(self, task, seed=0, image_size=128, control_hz=7.5, substeps=2, light=None, camera_jitter=0.0,
                 driver="emulated", wrist_size=None):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
        if int(image_size) < 16 or (wrist_size is not None and int(wrist_size) < 16):
            raise ValueError(f"image_size must be at least 16 pixels, got {image_size} (wrist {wrist_size})")
        if driver not in ("emulated", "kinematic"):
            raise ValueError(f"driver must be 'emulated' or 'kinematic', got {driver!r}")
        self.task, self.image_size, self.control_hz, self.substeps = task, int(image_size), control_hz, substeps
        self.light = light or Light()
        self.camera_jitter, self.driver = float(camera_jitter), driver
        self.wrist_size = int(wrist_size or image_size)
        self.seed, self.episode = int(seed), 0
        self.max_steps = int(EPISODE_SECONDS[task] * control_hz)
        self.reset()

    # ---------------------------------------------------------------- setup
    def reset(self, config=None, split="train", seed=None, **layout):
        """New episode. config: an eval_layouts() name (its kwargs are used unless layout kwargs are given) or
        None for a training layout sampled from the task distribution (split="eval": a random eval layout).
        seed restarts the episode sequence. Returns None; call observe() for the first frame."""
        if seed is not None:
            self.seed, self.episode = int(seed), 0
        self.rng = np.random.default_rng([self.seed, self.episode])
        self.episode += 1
        self.resets = getattr(self, "resets", 0) + 1                 # lets an Expert notice every new episode
        if config is not None and not layout:
            names = {c: kw for c, kw in eval_layouts(self.task)}
            if config not in names:
                raise ValueError(f"config {config!r} is not an evaluation layout of {self.task}; "
                                 f"expected one of {list(names)}")
            layout = names[config]
        if not layout:
            if split == "eval":
                configs = eval_layouts(self.task)
                config, layout = configs[int(self.rng.integers(len(configs)))]
            else:
                layout = sample_layout(self.task, self.rng)
        self.config = "train" if config is None else config
        self.layout = dict(layout)
        self._build(self.layout)
        # cameras (optional pose jitter: a robustness knob the thesis leaves open)
        eye, tgt = np.array(PRIMARY_EYE), np.array(PRIMARY_TARGET)
        if self.camera_jitter > 0:
            eye = eye + self.rng.normal(0, self.camera_jitter, 3)
            tgt = tgt + self.rng.normal(0, self.camera_jitter, 3)
        self.primary = Camera(look_at(eye, tgt), self.image_size, self.image_size, PRIMARY_FOV)
        self._wrist_T_ee = look_at(WRIST_EYE_EE, WRIST_TARGET_EE, up=(1.0, 0.0, 0.0))
        # arm at rest, jaws open
        self.arm = self._make_arm()
        self.t = 0
        self._w_prev = self._opening()
        self._track = dict(commit=None, lifted=set(), attempt=None, cloth_grasp=None, cloth_lifted=False,
                           low_xy=None)
        self._init_target()
        return None

    def _build(self, L):
        rng = self.rng
        self.cubes, self.box, self.cloth = [], None, None
        self.commanded = self.distractor = self.side = None
        if self.task.startswith("pickplace"):
            self.box = Box(BOX_CENTRE[L.get("box_side", "L")], BOX_INNER["cube"])
            j = float(L.get("jitter", 0.003))                       # small placement noise, eval trials too
            if self.task == "pickplace-orange":
                xy = np.array(L["cube_xy"]) + rng.uniform(-j, j, 2)
                self.cubes = [Cube("orange", np.array([xy[0], xy[1], CUBE / 2]), rng.uniform(-0.2, 0.2))]
                self.commanded, self.instruction = 0, INSTRUCTIONS[self.task]
            else:
                c, d, s = L["commanded"], L["distractor"], L["side"]
                for name in (c, d):
                    if name not in COLOURS:
                        raise ValueError(f"unknown cube colour {name!r}; expected one of {list(COLOURS)}")
                if s not in ("L", "R"):
                    raise ValueError(f"side must be 'L' or 'R', got {s!r}")
                jj = max(j, float(L.get("jitter_xy", 0.0)))
                # placement drawn per side, L then R, whatever is commanded: the same scene under another instruction
                place = {sd: (np.array(CUBE_SIDE_XY[sd]) + rng.uniform(-jj, jj, 2), rng.uniform(-0.2, 0.2)) for sd in "LR"}
                for name, sd in ((c, s), (d, "R" if s == "L" else "L")):
                    (x, y), yaw = place[sd]
                    self.cubes.append(Cube(name, np.array([x, y, CUBE / 2]), yaw))
                self.commanded, self.distractor, self.side = 0, 1, s
                self.instruction = INSTRUCTIONS[self.task].format(color=c)
        else:
            if self.task == "cloth-corner-box":
                self.box = Box(BOX_CENTRE["L"], BOX_INNER["cloth"])       # Sec. 7.1.3: box on the left
            xy = np.array(L["cloth_xy"]) + rng.uniform(-0.003, 0.003, 2)
            yaw = math.radians(float(L["cloth_yaw_deg"]) + rng.uniform(-2, 2))
            self.cloth = Cloth(xy, yaw)
            self.instruction = INSTRUCTIONS[self.task]

    def _make_arm(self):
        if self.driver == "kinematic":
            return KinematicArm(SIM_REST_Q)
        return EmulatedArm(SIM_REST_Q, self.control_hz)

    def _init_target(self):
        """Cloth tasks: the target is the visible corner closest to the primary camera (Secs. 7.1.3-7.1.4)."""
        self.target_corner = None
        if self.cloth is not None:
            P = self.cloth.x[self.cloth.corners]
            d = np.linalg.norm(P - self.primary.T_wc[:3, 3], axis=1)
            vis = self._corner_visibility(None)
            d[~vis] = np.inf
            self.target_corner = int(np.argmin(d))

    # ---------------------------------------------------------------- arm helpers
    def joints(self):
        """(q (5,), jaw angle rad, gripper state 0..1)."""
        return self.arm.read()

    def ee_pose(self):
        return robot.fk(self.arm.read()[0])

    def _opening(self):
        w = jaw_opening(self.arm.read()[1])
        held = [c for c in self.cubes if c.held]
        return max(w, CUBE) if held else w

    def tcp(self):
        T = self.ee_pose()
        return T[:3, :3] @ tcp_local(self._opening()) + T[:3, 3]

    def support(self, xy):
        """Support height under xy (..., 2): table 0, or the box floor/walls."""
        xy = np.asarray(xy, dtype=np.float64)
        return self.box.support(xy) if self.box is not None else np.zeros(xy.shape[:-1])

    # ---------------------------------------------------------------- stepping
    @property
    def done(self):
        return self.t >= self.max_steps

    def step(self, action):
        """Apply one ee6d action (20,) or a chunk (K, 20) (executed in order, one per control step)."""
        a = np.asarray(action, dtype=np.float64)
        if a.ndim == 1:
            a = a[None]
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
        closing = w_raw < self._w_prev - 1e-6
        held = next((c for c in self.cubes if c.held), None)
        tcp = R @ tcp_local(max(w_raw, CUBE) if held else w_raw) + p
        tr = self._track
        # -- cubes: grasp when the closing jaws pass the cube's width with the cube between the pads
        for k, c in enumerate(self.cubes):
            if c.held:
                if w_raw > CUBE + 0.006:                            # released: fall from here
                    c.held, c.vz = False, 0.0
                    Tc = T @ c.T_rel
                    c.pos = Tc[:3, 3].copy()
                    c.yaw = math.atan2(Tc[1, 0], Tc[0, 0])
                else:
                    Tc = T @ c.T_rel
                    c.pos = Tc[:3, 3].copy()
                    if c.pos[2] - CUBE / 2 > 0.03:
                        tr["lifted"].add(k)
                continue
            if held is None and closing and w_raw <= CUBE + 0.002 < self._w_prev:
                ce = R.T @ (c.pos - p)                               # cube centre in the EE frame
                gap_lo, gap_hi = PAD_X - self._w_prev - 0.008, PAD_X + 0.008
                if (abs(ce[1]) < 0.02 and -JAW_LEN < ce[2] < CUBE / 2 - 0.006
                        and ce[0] - CUBE / 2 > gap_lo and ce[0] + CUBE / 2 < gap_hi):
                    c.held, held = True, c
                    Tc = c.pose()
                    Tc[:3, 3] = R @ np.array([PAD_X - CUBE / 2, ce[1], ce[2]]) + p   # pushed against the pads
                    yaw_ee = math.atan2(R[1, 0], R[0, 0])
                    dyaw = (c.yaw - yaw_ee + math.pi / 4) % (math.pi / 2) - math.pi / 4
                    Tc[:3, :3] = _rot_z(yaw_ee + dyaw)
                    c.T_rel = np.linalg.inv(T) @ Tc
            if not c.held:                                           # fall onto the table or the box floor
                floor = float(self.support(c.pos[:2])) + CUBE / 2
                if c.pos[2] > floor + 1e-6 or c.vz != 0.0:
                    c.vz -= 9.81 * dt
                    c.pos[2] = max(floor, c.pos[2] + c.vz * dt)
                    if c.pos[2] <= floor:
                        c.vz = 0.0
        # -- stage tracking: first cube the gripper came down onto (target identification / wrong cube)
        if self.cubes and tr["commit"] is None and held is None:
            centre = R @ tcp_local(CUBE) + p                         # where a cube sits when held
            for k, c in enumerate(self.cubes):
                if np.linalg.norm(centre[:2] - c.pos[:2]) < 0.03 and centre[2] < CUBE + 0.03:
                    tr["commit"] = k
                    break
        # -- cloth: a grasp pins the particle nearest the pads; opening releases it
        if self.cloth is not None:
            cl = self.cloth
            tcp = R @ tcp_local(0.0) + p                             # pinch point at the fixed jaw's pad
            if tr["low_xy"] is None and tcp[2] < 0.05:
                tr["low_xy"] = tcp[:2].copy()
            if cl.pinned is None and closing and w_raw < 0.012 <= self._w_prev:
                if tr["attempt"] is None and tcp[2] < 0.05:
                    tr["attempt"] = tcp[:2].copy()
                d = np.linalg.norm(cl.x - tcp, axis=1)
                i = int(np.argmin(d))
                if d[i] < 0.02:
                    cl.pinned = (i, tcp.copy())
                    cl.asleep = False
                    if tr["cloth_grasp"] is None:
                        tr["cloth_grasp"] = dict(point=tcp.copy(), particle=i,
                                                 corners=cl.x[cl.corners].copy())
            elif cl.pinned is not None:
                if w_raw > 0.015:                                    # let go: the cloth is left at rest
                    cl.x_prev[cl.pinned[0]] = cl.x[cl.pinned[0]]
                    cl.pinned = None
                else:
                    cl.pinned = (cl.pinned[0], tcp.copy())
                    if tcp[2] > 0.03:
                        tr["cloth_lifted"] = True
            cl.step(dt, self.support)
        self._w_prev = w_raw

    # ---------------------------------------------------------------- drawing
    def _scene_parts(self, T, w):
        """Quads of the static scene + objects (for both views) and of the arm body / jaws."""
        world, body, jaws = Scene(), Scene(), Scene()
        world.add([[[-0.2, -0.6, 0], [0.8, -0.6, 0], [0.8, 0.6, 0], [-0.2, 0.6, 0]]], [[0, 0, 1]], TABLE_RGB,
                  SEG["table"], layer=0)
        if self.box is not None:                                     # floor under everything, walls depth-sorted
            V, N = self.box.quads()
            world.add(V[:1], N[:1], BOX_RGB, SEG["box"], two_sided=True, layer=1)
            world.add(V[1:], N[1:], BOX_RGB, SEG["box"], two_sided=True)
        for k, c in enumerate(self.cubes):                           # cubes and their contact shadows
            V, N = box_quads(c.pose(), np.full(3, CUBE / 2))
            world.add(V, N, COLOURS[c.colour], SEG[f"cube_{c.colour}"])
            s = CUBE * 0.62
            x, y = c.pos[:2]
            if float(self.support(c.pos[:2])) == 0.0:
                world.add([[[x - s, y - s, 5e-4], [x + s, y - s, 5e-4], [x + s, y + s, 5e-4], [x - s, y + s, 5e-4]]],
                          [[0, 0, 1]], (90, 84, 76), SEG["table"], layer=1)
        if self.cloth is not None:
            V, N = self.cloth.quads()
            world.add(V, N, CLOTH_RGB, SEG["cloth"], two_sided=True)
        # arm: boxes along the joint chain (robot.fk_chain gives the joint origins and axes in base_link)
        q = self.arm.read()[0]
        _, zax, org = robot.fk_chain(q[None])
        zax, org = zax[0], org[0]
        V, N = box_quads(np.eye(4), (0.05, 0.045, 0.03), lo=(-0.012, -0.045, 0.0))
        body.add(V, N, ARM_RGB, SEG["arm"])
        pts = list(org) + [T[:3, :3] @ np.array([0.0, 0.0, -0.07]) + T[:3, 3]]
        for i in range(5):
            a, b = pts[i], pts[i + 1]
            d = b - a
            L = np.linalg.norm(d)
            if L < 1e-4:
                continue
            d = d / L
            u = zax[i] - np.dot(zax[i], d) * d
            if np.linalg.norm(u) < 1e-6:
                u = np.cross(d, (0.0, 0.0, 1.0))
            u /= np.linalg.norm(u)
            Tl = np.eye(4)
            Tl[:3, :3] = np.stack([d, u, np.cross(d, u)], 1)
            Tl[:3, 3] = (a + b) / 2
            V, N = box_quads(Tl, (L / 2 + 0.012, 0.022, 0.018))
            body.add(V, N, ARM_RGB, SEG["arm"])
        V, N = box_quads(T, (0.026, 0.018, 0.026), lo=(-0.040, -0.018, -0.098))   # gripper body
        body.add(V, N, ARM_RGB, SEG["arm"])
        V, N = box_quads(T, (0.005, 0.009, JAW_LEN / 2), lo=(PAD_X, -0.009, -JAW_LEN))   # fixed jaw
        jaws.add(V, N, JAW_RGB, SEG["arm"])
        V, N = box_quads(T, (0.005, 0.009, JAW_LEN / 2 - 0.002), lo=(PAD_X - w - 0.010, -0.009, -JAW_LEN))
        jaws.add(V, N, JAW_RGB, SEG["arm"])                         # moving jaw (translated, not rotated)
        tip = T[:3, 3]                                               # gripper shadow on the table
        sx, sy = tip[:2]
        r = 0.022
        world.add([[[sx - r, sy - r, 4e-4], [sx + r, sy - r, 4e-4], [sx + r, sy + r, 4e-4], [sx - r, sy + r, 4e-4]]],
                  [[0, 0, 1]], (140, 132, 120), SEG["table"], layer=1)
        return world, body, jaws

    @staticmethod
    def _merge(*scenes):
        s = Scene()
        for sc in scenes:
            for attr in ("V", "N", "C", "L", "two", "layer"):
                getattr(s, attr).extend(getattr(sc, attr))
        return s.arrays()

    def wrist_camera(self, T=None):
        T = self.ee_pose() if T is None else T
        return Camera(T @ self._wrist_T_ee, self.wrist_size, self.wrist_size, WRIST_FOV)

    def _corner_visibility(self, seg):
        """Which of the 4 cloth corners are visible in the primary view: inside the image, not under another
        cloth layer, and (when a segmentation is given) showing cloth at their pixel (not hidden by the arm)."""
        cl = self.cloth
        P = cl.x[cl.corners]                                          # (4, 3)
        uv, z = self.primary.project(P)
        S = self.image_size
        vis = np.isfinite(uv).all(1) & (uv >= 0).all(1) & (uv < S).all(1)
        dxy = np.linalg.norm(cl.x[None, :, :2] - P[:, None, :2], axis=-1)   # (4, N)
        above = (dxy < 0.012) & (cl.x[None, :, 2] > P[:, None, 2] + 0.002)
        vis &= ~above.any(1)
        if seg is not None:
            for k in np.nonzero(vis)[0]:
                c, r = int(uv[k, 0]), int(uv[k, 1])
                patch = seg[max(0, r - 1):r + 2, max(0, c - 1):c + 2]
                vis[k] = bool((patch == SEG["cloth"]).any())
        return vis

    def observe(self, annotations=True):
        """Images, robot state and (optionally) expert annotations of the current frame."""
        q, jaw, g = self.arm.read()
        T = robot.fk(q)
        state = np.zeros(20, np.float32)
        state[:10] = robot.pose_to_ee6d(T, g)
        world, body, jaws = self._scene_parts(T, self._opening())
        primary, seg = render(self._merge(world, body, jaws), self.primary, self.light, segmentation=annotations)
        wrist, _ = render(self._merge(world, jaws), self.wrist_camera(T), self.light)
        obs = dict(primary=primary, wrist=wrist, state_ee6d=state,
                   joints=np.concatenate([q, [jaw]]).astype(np.float32), instruction=self.instruction,
                   t=self.t, time_s=self.t / self.control_hz)
        if annotations:
            obs["annotations"] = self.annotations(seg)
        return obs

    def annotations(self, seg):
        """Expert annotations for the teachers (experts.py): target and visible cloth corners in primary-view
        pixels (x = column, y = row), semantic segmentation (SEG labels), object poses."""
        ann = dict(segmentation=seg, seg_labels=dict(SEG))
        objects = dict(ee_pose=self.ee_pose(), tcp=self.tcp())
        if self.cubes:
            objects["cubes"] = [dict(colour=c.colour, pose=c.pose(), held=c.held) for c in self.cubes]
            uv, _ = self.primary.project(self.cubes[self.commanded].pos)
            ann["target_px"] = uv.astype(np.float32)
            ann["target"] = f"cube{self.commanded}"
        if self.cloth is not None:
            cl = self.cloth
            P = cl.x[cl.corners]
            uv, _ = self.primary.project(P)
            vis = self._corner_visibility(seg)
            ann.update(corners_px_all=uv.astype(np.float32), corners_visible=vis,
                       corners_px=uv[vis].astype(np.float32),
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
        rec = dict(model=str(model), task=self.task, config=self.config, trial=int(trial))
        tr = self._track
        if self.task == "pickplace-orange":
            c = self.cubes[0]
            rec.update(acquisition=int(0 in tr["lifted"]), drop=int(self._in_box(c)))
        elif self.task == "pickplace-multicolor":
            rec.update(commanded=self.cubes[0].colour, distractor=self.cubes[1].colour, side=self.side,
                       approach=int(tr["commit"] == 0), grasp=int(0 in tr["lifted"]),
                       wrong_cube=int(tr["commit"] == 1))
        else:
            cl = self.cloth
            g = tr["cloth_grasp"]
            point = tr["attempt"] if tr["attempt"] is not None else tr["low_xy"]
            corners0 = g["corners"] if g is not None else cl.x[cl.corners]
            committed = committed_corner(point, corners0[:, :2])
            if self.task == "cloth-corner-box":                        # "the correct visible cloth corner"
                target = self.target_corner
                rec["target_id"] = int(committed == target)
            else:                                                    # "a visible cloth corner" (Sec. 7.1.4)
                target = committed if committed is not None else self.target_corner
                rec["target_id"] = int(committed is not None)
            grasp = 0.0
            if g is not None and tr["cloth_lifted"]:
                grasp = distance_score(np.linalg.norm(g["point"][:2] - corners0[target, :2]))
            rec["grasp"] = grasp
            if self.task == "cloth-corner-box":
                inside = self.box.contains(cl.x[:, :2]) & (cl.x[:, 2] < BOX_WALL_H + 0.02)
                rec["placement"] = int(cl.pinned is None and inside.mean() >= 0.5)
            else:
                k = cl.corners
                d = np.linalg.norm(cl.x[k[target], :2] - cl.x[k[cl.opposite(target)], :2])
                rec["fold"] = distance_score(d) if cl.pinned is None else 0.0
        return rec

    def _in_box(self, c):
        return (not c.held and bool(self.box.contains(c.pos[:2], margin=CUBE / 2 - 0.005))
                and c.pos[2] < BOX_WALL_H)


def distance_score(d):
    """Thesis grasp / fold score (Secs. 7.1.3-7.1.4): 1 within 2 cm, 0.5 within 2-5 cm, else 0."""
    return 1.0 if d <= 0.02 else 0.5 if d <= 0.05 else 0.0


def committed_corner(point_xy, corners_xy, radius=0.05):
    """Index of the cloth corner the gripper committed to: the nearest corner to where it first came down /
    closed, if within radius (m); None if it never came down near a corner."""
    if point_xy is None:
        return None
    d = np.linalg.norm(np.asarray(corners_xy) - np.asarray(point_xy)[None], axis=1)
    k = int(np.argmin(d))
    return k if d[k] <= radius else None


# ==================================================================================================
# 8. Scripted experts: end-effector waypoints -> IK -> smooth joint-space interpolation -> FK poses
# ==================================================================================================

PAN_AXIS_XY = np.array([0.0388353, 0.0])          # shoulder_pan axis position in base_link (URDF)


def down_rotation(yaw):
    """EE orientation with the approach axis (z) pointing down and the EE x axis at world yaw."""
    x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], 1)


class Expert:
    """Scripted demonstrator (Sec. 7.1: rest -> vertical approach -> grasp -> transport -> release -> rest).
    Waypoints are planned in end-effector space from the true object state at reset, solved with robot.ik
    (warm-started along the path), interpolated smoothly in joint space at the control rate, and returned as
    absolute ee6d poses fk(q) so every action is exactly reachable. Small randomisation (timing, heights,
    drop point) makes demonstrations differ."""

    def __init__(self, world, seed=None):
        self.world = world
        self.seed = seed
        self._episode = None
        self.plan = None

    @property
    def done(self):
        self._ensure_plan()
        return self.world.t >= len(self.plan)

    def chunk(self, n=30):
        """The next n ee6d actions (n, 20) from the world's current step (the last pose repeats at the end)."""
        self._ensure_plan()
        idx = np.minimum(np.arange(self.world.t, self.world.t + n), len(self.plan) - 1)
        return self.plan[idx].copy()

    def act(self):
        return self.chunk(1)[0]

    def _ensure_plan(self):
        if self._episode != self.world.resets:
            self._episode = self.world.resets
            self.plan = self._make_plan()

    # ---------------------------------------------------------------- planning
    def _make_plan(self):
        w = self.world
        rng = np.random.default_rng([w.seed, w.episode, 7] if self.seed is None else [self.seed, w.episode])
        q0, _, g0 = w.arm.read()
        hz = w.control_hz
        self._rng = rng
        waypoints = self._waypoints(rng)                           # list of (tcp xyz, yaw, gripper, seconds, w)
        qs, gs = [q0], [float(g0)]
        q = q0.copy()
        for pos, yaw, g, secs, wopen, vertical in waypoints:
            R = down_rotation(yaw)
            p = np.asarray(pos) - R @ tcp_local(wopen)
            q_new, info = robot.ik(robot.make_pose(p, R), q, rot_weight=0.1 if vertical else 0.02,
                                   max_iters=60, restarts=False)
            n = max(1, int(round(secs * hz * rng.uniform(0.92, 1.08))))
            s = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, n + 1) / n)  # cosine ease in/out
            qs.extend(q + s[:, None] * (q_new - q))
            gs.extend([g] * n)
            q = q_new
        qs = np.array(qs)
        T = robot.fk(qs)
        plan = np.zeros((len(qs), 20))
        plan[:, :10] = robot.pose_to_ee6d(T, np.array(gs))
        return plan[1:]

    def _yaw_at(self, xy, face_yaw=None):
        """Natural EE yaw for a vertical grasp at xy (wrist roll near 0), optionally turned by at most 45 deg
        so the jaws close on a pair of faces of an object whose face normal is at face_yaw."""
        phi = math.atan2(xy[1] - PAN_AXIS_XY[1], xy[0] - PAN_AXIS_XY[0])
        a = phi + math.pi
        if face_yaw is not None:
            a += (face_yaw - a + math.pi / 4) % (math.pi / 2) - math.pi / 4
        return a

    def _waypoints(self, rng):
        w = self.world
        u = lambda lo, hi: float(rng.uniform(lo, hi))
        rest_tcp = robot.fk(SIM_REST_Q)
        WOPEN = jaw_opening(JAW_OPEN_RAD)
        if w.cubes:
            c = w.cubes[w.commanded]
            yaw = self._yaw_at(c.pos[:2], c.yaw)
            cx, cy = c.pos[:2]
            hover = CUBE + u(0.035, 0.045)
            bx, by = np.array(w.box.centre) + rng.uniform(-0.012, 0.012, 2)
            byaw = self._yaw_at((bx, by))
            lift = u(0.105, 0.115)
            wc = CUBE
            first = [((cx, cy, hover), yaw, 0.0, u(2.2, 2.6), wc, True)]
            if len(w.cubes) > 1:
                # Multicolour: first to a ready pose above the middle of the two cubes (nothing in the arm's pose
                # says which cube yet), then over the commanded one. Our choice (the thesis shows no trajectory):
                # a direct rest -> cube move reveals the chosen side in the arm's pose within ~0.5 s, so only a
                # few frames per episode need the colour word and a tiny policy never learned it (it picked a
                # side at random); with this shared first leg ~2.5 s of every demonstration need it.
                mx, my = np.mean([k.pos[:2] for k in w.cubes], axis=0)
                first = [((mx, my, READY_Z), self._yaw_at((mx, my)), 0.0, u(2.2, 2.6), wc, True),
                         ((cx, cy, hover), yaw, 0.0, u(1.4, 1.6), wc, True)]
            return first + [
                    ((cx, cy, CUBE / 2 + 0.012), yaw, 0.0, u(1.0, 1.2), wc, True),
                    ((cx, cy, CUBE / 2 + 0.002), yaw, 0.0, 0.6, wc, True),
                    ((cx, cy, CUBE / 2 + 0.002), yaw, 1.0, 1.0, wc, True),
                    ((cx, cy, lift), yaw, 1.0, 1.2, wc, False),
                    ((bx, by, lift + 0.005), byaw, 1.0, u(2.0, 2.4), wc, False),
                    ((bx, by, lift), byaw, 0.0, 0.8, wc, False),
                    (tuple(rest_tcp[:3, 3]), self._yaw_at(rest_tcp[:2, 3]), 0.0, u(2.0, 2.4), WOPEN, False),
                    (tuple(rest_tcp[:3, 3]), self._yaw_at(rest_tcp[:2, 3]), 0.0, 0.6, WOPEN, False)]
        cl = w.cloth
        C = cl.x[cl.corners[w.target_corner]]
        F = cl.x[cl.corners[cl.opposite(w.target_corner)]]
        centre = cl.x.mean(0)
        inward = (centre[:2] - C[:2]) / np.linalg.norm(centre[:2] - C[:2])
        g = C[:2] + inward * u(0.004, 0.008)                       # pinch just inside the corner
        yaw = self._yaw_at(g)
        pinch = (g[0], g[1], CLOTH_T + 0.010)
        # the fixed jaw stays where it is and the moving jaw closes onto it: plan the closed-jaw grasp point
        wp = [((g[0], g[1], 0.07), yaw, 0.0, u(2.2, 2.6), 0.0, True),
              ((g[0], g[1], 0.025), yaw, 0.0, u(1.0, 1.2), 0.0, True),
              (pinch, yaw, 0.0, 0.5, 0.0, True),
              (pinch, yaw, 1.0, 0.9, 0.0, True)]
        if w.task == "cloth-corner-box":
            bx, by = np.array(w.box.centre)
            tx, ty = bx + u(-0.01, 0.01), by - u(0.02, 0.035)
            wp += [((g[0], g[1], u(0.13, 0.14)), yaw, 1.0, 1.4, 0.0, False),
                   ((tx, ty, 0.13), self._yaw_at((tx, ty)), 1.0, u(2.4, 2.8), 0.0, False),
                   ((tx, ty, 0.08), self._yaw_at((tx, ty)), 1.0, 1.0, 0.0, False),
                   ((tx, ty, 0.08), self._yaw_at((tx, ty)), 0.0, 0.8, 0.0, False)]
        else:
            # fold along a half-circle about the midpoint of the diagonal (thesis Sec. 7.1.4: corner onto the
            # opposite corner), low and flat so the lower half is never dragged; stop a little short of the
            # opposite corner because the draped top layer spreads out as it settles
            d = F[:2] - C[:2]
            end = F[:2] - d / np.linalg.norm(d) * u(0.004, 0.008)
            M = (g + end) / 2
            h = u(0.065, 0.075)
            for a in np.linspace(0.0, math.pi, 7)[1:]:
                xy = M + (g - M) * math.cos(a)
                wp.append(((xy[0], xy[1], CLOTH_T + 0.012 + h * math.sin(a)), self._yaw_at(xy), 1.0,
                           u(0.5, 0.6), 0.0, False))
            wp += [((end[0], end[1], 0.014), self._yaw_at(end), 1.0, 0.6, 0.0, True),
                   ((end[0], end[1], 0.014), self._yaw_at(end), 0.0, 0.7, 0.0, True),
                   ((end[0], end[1], 0.06), self._yaw_at(end), 0.0, 0.8, 0.0, False)]
        wp += [(tuple(rest_tcp[:3, 3]), self._yaw_at(rest_tcp[:2, 3]), 0.0, u(2.0, 2.4), WOPEN, False),
               (tuple(rest_tcp[:3, 3]), self._yaw_at(rest_tcp[:2, 3]), 0.0, 0.6, WOPEN, False)]
        return wp


# ==================================================================================================
# 9. CLI: demo filmstrip, expert scoring, speed check
# ==================================================================================================

def run_expert_episode(world, config=None, record=False, every=1, **layout):
    """Reset, run the scripted expert to its end, return (trial record, list of observations if record)."""
    world.reset(config=config, **layout)
    expert = Expert(world)
    frames = []
    while not expert.done and not world.done:
        if record and world.t % every == 0:
            frames.append(world.observe(annotations=False))
        world.step(expert.act())
    if record:
        frames.append(world.observe(annotations=False))
    return world.score(), frames


def filmstrip(frames, path, n=8):
    """Write a PNG: n evenly spaced frames, primary view on top, wrist view below."""
    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int)
    top = np.concatenate([frames[i]["primary"] for i in idx], 1)
    bot = np.concatenate([frames[i]["wrist"] for i in idx], 1)
    Image.fromarray(np.concatenate([top, bot], 0)).save(path)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description="Toy SO-101 world (thesis Sec. 7.1 tasks)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("demo", help="run the scripted expert once and write a filmstrip PNG")
    d.add_argument("--task", default="pickplace-multicolor", choices=TASKS)
    d.add_argument("--out", default="runs/sim_demo", help="output folder (created)")
    d.add_argument("--seed", type=int, default=0, help="episode seed (layout and expert randomisation)")
    d.add_argument("--image-size", type=int, default=128, help="square image side in pixels (model: 64 tiny, 224 full)")
    d.add_argument("--eval-config", default=None, help="index/name of an evaluation layout instead of a training one")
    d.add_argument("--frames", type=int, default=8, help="frames in the filmstrip")
    s = sub.add_parser("score", help="run the expert on N episodes and print success rates + JSONL records")
    s.add_argument("--task", default="pickplace-orange", choices=TASKS)
    s.add_argument("--episodes", type=int, default=20, help="number of seeded episodes")
    s.add_argument("--eval", action="store_true", help="cycle through the evaluation layouts instead of training ones")
    s.add_argument("--jsonl", default=None, help="append the trial records to this file")
    b = sub.add_parser("bench", help="render and step speed on this CPU (one core)")
    b.add_argument("--image-size", type=int, default=128)
    args = ap.parse_args(argv)

    if args.cmd == "demo":
        os.makedirs(args.out, exist_ok=True)
        w = World(args.task, seed=args.seed, image_size=args.image_size)
        cfg = None
        if args.eval_config is not None:
            names = [c for c, _ in eval_layouts(args.task)]
            cfg = names[int(args.eval_config)] if args.eval_config.isdigit() else args.eval_config
        rec, frames = run_expert_episode(w, config=cfg, record=True)
        path = filmstrip(frames, os.path.join(args.out, f"{args.task}_seed{args.seed}.png"), args.frames)
        print(f"{args.task}: '{w.instruction}' {len(frames) - 1} steps ({(len(frames) - 1) / w.control_hz:.1f} s "
              f"simulated) -> {path}")
        print(json.dumps(rec))
    elif args.cmd == "score":
        w = World(args.task, seed=0)
        layouts = eval_layouts(args.task)
        recs = []
        for ep in range(args.episodes):
            w.reset(seed=ep)
            cfg = layouts[ep % len(layouts)][0] if args.eval else None
            rec, _ = run_expert_episode(w, config=cfg)
            rec["trial"] = ep
            recs.append(rec)
        keys = [k for k, v in recs[0].items() if k not in ("model", "task", "config", "trial", "commanded",
                                                            "distractor", "side")]
        print(f"{args.task}: {args.episodes} expert episodes: " +
              ", ".join(f"{k} {np.mean([r[k] for r in recs]):.3f}" for k in keys))
        if args.jsonl:
            with open(args.jsonl, "a") as f:
                for r in recs:
                    f.write(json.dumps(r) + "\n")
    elif args.cmd == "bench":
        w = World("cloth-corner-fold", seed=0, image_size=args.image_size)
        e = Expert(w)
        for _ in range(40):
            w.step(e.act())
        obs = w.observe(annotations=False)
        V = w._merge(*w._scene_parts(w.ee_pose(), w._opening()))
        n = 200
        t = time.process_time()
        for _ in range(n):
            render(V, w.primary, w.light)
        dt = (time.process_time() - t) / n
        t = time.process_time()
        for _ in range(20):
            w.observe(annotations=True)
        do = (time.process_time() - t) / 20
        t = time.process_time()
        for _ in range(40):
            w.step(e.act())
        ds = (time.process_time() - t) / 40
        print(f"render {args.image_size}x{args.image_size} ({len(V[0])} quads): {1 / dt:.0f} frames/s; "
              f"observe (2 views + annotations): {1 / do:.0f} /s; control step (cloth held): {ds * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
