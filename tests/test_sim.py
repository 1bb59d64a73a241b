"""Tests for sim.py: experts solve every task through the emulated driver path, stage scoring on hand-built
outcomes (thesis Sec. 7.1 definitions), camera projection against a hand computation, rendered colours,
cloth physics invariants."""
import math

import numpy as np
import pytest

import robot
import sim


# ---------------------------------------------------------------------------------------------------------
# experts: 20/20 seeded episodes per task (16 training layouts + 4 evaluation layouts)

FULL_MARKS = {"pickplace-orange": dict(acquisition=1, drop=1),
              "pickplace-multicolor": dict(approach=1, grasp=1, wrong_cube=0),
              "cloth-corner-box": dict(target_id=1, grasp=1.0, placement=1),
              "cloth-corner-fold": dict(target_id=1, grasp=1.0, fold=1.0)}


@pytest.mark.parametrize("task", sim.TASKS)
def test_expert_succeeds_on_20_seeded_episodes(task):
    w = sim.World(task, seed=0)
    assert isinstance(w.arm, sim.EmulatedArm)                       # the real driver path, not the shortcut
    layouts = sim.eval_layouts(task)
    fails = []
    for ep in range(20):
        w.reset(seed=1000 + ep)
        cfg = layouts[ep % len(layouts)][0] if ep % 5 == 4 else None
        rec, _ = sim.run_expert_episode(w, config=cfg)
        assert rec["task"] == task and rec["config"] == ("train" if cfg is None else cfg)
        got = {k: rec[k] for k in FULL_MARKS[task]}
        if got != FULL_MARKS[task]:
            fails.append((ep, cfg, got))
    assert not fails, f"{task}: expert failed {len(fails)}/20: {fails}"
    assert w.arm.ctl.stats["bus_failures"] == 0 and w.arm.ctl.stats["ticks"] > 50


# ---------------------------------------------------------------------------------------------------------
# stage scoring on hand-built outcomes

def test_distance_score_thresholds():
    # thesis 7.1.3: 1.0 within 2 cm, 0.5 within 2-5 cm, 0 otherwise
    assert sim.distance_score(0.0) == 1.0 and sim.distance_score(0.019) == 1.0 and sim.distance_score(0.02) == 1.0
    assert sim.distance_score(0.021) == 0.5 and sim.distance_score(0.03) == 0.5 and sim.distance_score(0.05) == 0.5
    assert sim.distance_score(0.051) == 0.0 and sim.distance_score(0.2) == 0.0


def _cloth_world(task):
    w = sim.World(task, seed=0, driver="kinematic")
    w.reset(config=0)
    return w


def test_cloth_box_scoring_hand_built():
    w = _cloth_world("cloth-corner-box")
    cl = w.cloth
    k = w.target_corner
    corners = cl.x[cl.corners].copy()
    C = corners[k]
    # a grasp 3 cm from the target corner (towards the cloth centre), cloth lifted -> grasp 0.5, target id 1
    inward = (cl.x.mean(0) - C)[:2]
    inward /= np.linalg.norm(inward)
    point = np.r_[C[:2] + 0.03 * inward, 0.01]
    w._track.update(attempt=point[:2], cloth_grasp=dict(point=point, particle=0, corners=corners), cloth_lifted=True)
    rec = w.score(model="m", trial=3)
    assert rec["model"] == "m" and rec["trial"] == 3 and rec["config"] == 0 and rec["task"] == "cloth-corner-box"
    assert rec["target_id"] == 1 and rec["grasp"] == 0.5 and rec["placement"] == 0   # cloth still on the table
    # never grasped: no credit for the grasp even when the gripper came down on the corner
    w._track.update(attempt=C[:2].copy(), cloth_grasp=None, cloth_lifted=False)
    rec = w.score()
    assert rec["target_id"] == 1 and rec["grasp"] == 0.0
    # 1 cm away -> 1.0; the cloth moved into the box -> placement 1
    w._track.update(attempt=point[:2], cloth_lifted=True)
    point = np.r_[C[:2] + 0.01 * inward, 0.01]
    w._track.update(cloth_grasp=dict(point=point, particle=0, corners=corners))
    cl.x[:, :2] += np.asarray(w.box.centre) - cl.x[:, :2].mean(0)
    cl.x[:, :2] = w.box.centre + 0.5 * (cl.x[:, :2] - w.box.centre)          # crumpled inside the walls
    assert w.score()["grasp"] == 1.0 and w.score()["placement"] == 1
    # grasped at another corner: wrong target, and grasp scored against the target corner -> 0
    other = corners[(k + 1) % 4]
    w._track.update(attempt=other[:2].copy(), cloth_grasp=dict(point=np.r_[other[:2], 0.01], particle=0,
                                                               corners=corners))
    rec = w.score()
    assert rec["target_id"] == 0 and rec["grasp"] == 0.0
    assert rec["nearest_corner"] == (k + 1) % 4                               # a wrong corner, not a short reach
    assert rec["attempt_to_target_cm"] == pytest.approx(np.linalg.norm(other[:2] - C[:2]) * 100, abs=0.006)


def test_a_reach_that_stops_short_is_told_from_a_wrong_corner():
    """6 cm from the target corner toward the cloth centre (over the cloth, past the 5 cm rule): Target ID 0, as for
    a wrong corner, but the record says the nearest corner was the target and how far the attempt stopped."""
    w = _cloth_world("cloth-corner-box")
    cl, k = w.cloth, w.target_corner
    corners = cl.x[cl.corners].copy()
    inward = (cl.x.mean(0) - corners[k])[:2]
    inward /= np.linalg.norm(inward)
    w._track.update(attempt=corners[k, :2] + 0.06 * inward, cloth_grasp=None, cloth_lifted=False)
    rec = w.score()
    assert rec["target_id"] == 0 and rec["nearest_corner"] == rec["target_corner"] == k
    assert rec["attempt_to_target_cm"] == 6.0
    w._track.update(attempt=None, low_xy=None)                                # never came down
    rec = w.score()
    assert rec["target_id"] == 0 and rec["nearest_corner"] is None and rec["attempt_to_target_cm"] is None


def test_cloth_fold_scoring_hand_built():
    w = _cloth_world("cloth-corner-fold")
    cl = w.cloth
    k = w.target_corner
    kc, ko = cl.corners[k], cl.corners[cl.opposite(k)]
    corners = cl.x[cl.corners].copy()
    w._track.update(attempt=corners[k, :2].copy(), cloth_lifted=True,
                    cloth_grasp=dict(point=np.r_[corners[k, :2], 0.01], particle=int(kc), corners=corners))
    for d, want in ((0.01, 1.0), (0.03, 0.5), (0.08, 0.0)):        # corner put d from the opposite corner
        cl.x[kc, :2] = cl.x[ko, :2] + np.array([d, 0.0])
        rec = w.score()
        assert rec["target_id"] == 1 and rec["grasp"] == 1.0 and rec["fold"] == want, (d, rec)


def test_cube_scoring_hand_built():
    w = sim.World("pickplace-multicolor", seed=0, driver="kinematic")
    w.reset(commanded="blue", distractor="orange", side="R", box_side="L")
    assert w.instruction == "Pick up blue cube and place inside white box"          # Table 1 template
    assert w.cubes[0].pos[1] > 0 > w.cubes[1].pos[1]                  # R = +y (image right of the frontal view)
    w._track.update(commit=1)                                           # came down on the distractor first
    rec = w.score()
    assert (rec["commanded"], rec["distractor"], rec["side"]) == ("blue", "orange", "R")
    assert rec["approach"] == 0 and rec["wrong_cube"] == 1 and rec["grasp"] == 0
    w._track.update(commit=0, lifted={0})
    rec = w.score()
    assert rec["approach"] == 1 and rec["wrong_cube"] == 0 and rec["grasp"] == 1
    w = sim.World("pickplace-orange", seed=0, driver="kinematic")
    w.reset(config=2)
    c = w.cubes[0]
    assert np.allclose(c.pos[:2], sim.EVAL_ORANGE_XY[2], atol=0.004)
    assert w.score()["drop"] == 0                                       # still at its position on the table
    c.pos = np.array([w.box.centre[0] + 0.01, w.box.centre[1] - 0.01, 0.002 + sim.CUBE / 2])
    assert w.score()["drop"] == 1 and w.score()["acquisition"] == 0   # in the box, but never lifted


def test_going_for_the_distractor_is_scored_as_wrong_cube():
    w = sim.World("pickplace-multicolor", seed=0)
    w.reset(commanded="red", distractor="yellow", side="L", box_side="R")
    w.commanded = 1                                  # the expert (a stand-in for a confused policy) takes the yellow
    e = sim.Expert(w)
    while not e.done:
        w.step(e.act())
    w.commanded = 0
    rec = w.score()
    assert (rec["commanded"], rec["side"]) == ("red", "L")
    assert rec["approach"] == 0 and rec["wrong_cube"] == 1 and rec["grasp"] == 0
    assert w.box.contains(w.cubes[1].pos[:2]) and not w.box.contains(w.cubes[0].pos[:2])


def test_training_layouts_avoid_held_out_positions():
    rng = np.random.default_rng(0)
    xy = np.array([sim.sample_layout("pickplace-orange", rng)["cube_xy"] for _ in range(500)])
    d = np.linalg.norm(xy[:, None] - np.array(sim.EVAL_ORANGE_XY)[None], axis=-1)
    assert d.min() > sim.HELD_OUT_RADIUS
    colours = {sim.sample_layout("pickplace-multicolor", rng)["commanded"] for _ in range(100)}
    assert colours == set(sim.TRAIN_COLOURS)
    pairs = [kw for _, kw in sim.eval_layouts("pickplace-multicolor")]
    assert len(pairs) == 12 and {(p["commanded"], p["distractor"]) for p in pairs} == set(sim.EVAL_PAIRS)
    assert all(len(sim.eval_layouts(t)) == 4 for t in ("pickplace-orange", "cloth-corner-box", "cloth-corner-fold"))


# ---------------------------------------------------------------------------------------------------------
# cameras and rendering

def test_projection_of_known_point():
    # camera 1 m above the origin looking straight down, image "up" = world +x; 100x100 px, 90 deg FOV -> f = 50
    cam = sim.Camera(sim.look_at((0, 0, 1.0), (0, 0, 0), up=(1, 0, 0)), 100, 100, 90.0)
    assert np.allclose(cam.K, [[50, 0, 50], [0, 50, 50], [0, 0, 1]])
    # camera axes: x_c = z x up = -y_world, y_c = z x x_c = -x_world, z_c = -z_world
    # P = (0.1, 0.2, 0): X = -0.2, Y = -0.1, Z = 1 -> u = 50 * -0.2 + 50 = 40, v = 50 * -0.1 + 50 = 45
    uv, z = cam.project(np.array([0.1, 0.2, 0.0]))
    assert np.allclose(uv, [40.0, 45.0]) and math.isclose(z, 1.0)
    # the renderer puts a small quad around that point on those pixels (pixel (c, r) covers [c, c+1) x [r, r+1))
    s = sim.Scene()
    q = 0.01
    s.add([[[0.1 - q, 0.2 - q, 0], [0.1 + q, 0.2 - q, 0], [0.1 + q, 0.2 + q, 0], [0.1 - q, 0.2 + q, 0]]], [[0, 0, 1]],
          (250, 0, 0), 7)
    img, seg = sim.render(s.arrays(), cam, sim.Light(ambient=1.0), segmentation=True)
    assert img[45, 40, 0] > 200 and img[45, 40, 1] < 30 and seg[45, 40] == 7
    assert seg[45, 43] == 0 and seg[41, 40] == 0                         # the quad spans 1 px each way only
    # the world's primary camera: its look-at point projects onto the image centre
    w = sim.World("pickplace-orange", seed=0, image_size=96, driver="kinematic")
    uv, _ = w.primary.project(np.array(sim.PRIMARY_TARGET))
    assert np.allclose(uv, [48.0, 48.0], atol=1e-6)


def _colour_match(px, rgb, min_cos=0.985):
    px, rgb = np.asarray(px, float), np.asarray(rgb, float)
    return float(px @ rgb / (np.linalg.norm(px) * np.linalg.norm(rgb) + 1e-9)) > min_cos and px.max() > 60


def test_commanded_cube_visible_in_primary_and_wrist_views():
    w = sim.World("pickplace-multicolor", seed=0, image_size=64)
    w.reset(commanded="orange", distractor="blue", side="L", box_side="R")
    obs = w.observe()
    ann = obs["annotations"]
    assert obs["primary"].shape == (64, 64, 3) and obs["wrist"].shape == (64, 64, 3)
    assert obs["primary"].dtype == np.uint8 and obs["state_ee6d"].shape == (20,)
    assert np.all(obs["state_ee6d"][10:] == 0)
    # commanded cube: its centre pixel has the cube's colour and is labelled by that colour; >= 12 pixels at 64 px
    c, r = ann["target_px"].astype(int)
    assert c < 32                                                        # side L: left half of the frontal image
    assert _colour_match(obs["primary"][r, c], sim.COLOURS["orange"]) and ann["segmentation"][r, c] == sim.SEG["cube_orange"]
    assert (ann["segmentation"] == sim.SEG["cube_orange"]).sum() >= 12
    assert (ann["segmentation"] == sim.SEG["cube_blue"]).sum() >= 12
    # state_ee6d is the FK of the present joints (robot.py conventions)
    T = robot.fk(obs["joints"][:5])
    assert np.allclose(obs["state_ee6d"][:3], T[:3, 3], atol=1e-5)
    # run the expert until the gripper hovers above the commanded cube: it fills the wrist image's centre area
    e = sim.Expert(w)
    while True:
        w.step(e.act())
        tcp, cube = w.tcp(), w.cubes[0].pos
        if np.linalg.norm(tcp[:2] - cube[:2]) < 0.01 and tcp[2] < 0.1:
            break
        assert w.t < 60, "the expert never reached the hover pose"
    obs = w.observe()
    wrist = obs["wrist"].reshape(-1, 3).astype(float)
    orange = np.array([_colour_match(p, sim.COLOURS["orange"]) for p in wrist])
    blue = np.array([_colour_match(p, sim.COLOURS["blue"]) for p in wrist])
    assert orange.mean() > 0.05 and blue.mean() < orange.mean() / 4
    uv, z = w.wrist_camera().project(cube)
    assert z > 0 and 0 <= uv[0] < 64 and 0 <= uv[1] < 64


def test_cloth_annotations_corners_and_target():
    w = sim.World("cloth-corner-box", seed=0, image_size=64)
    w.reset(config=0)
    obs = w.observe()
    ann = obs["annotations"]
    cl = w.cloth
    P = cl.x[cl.corners]
    # target = the corner closest to the primary camera (thesis 7.1.3), computed here independently
    k = int(np.argmin(np.linalg.norm(P - np.array(sim.PRIMARY_EYE), axis=1)))
    assert w.target_corner == k and ann["target"] == f"corner{k}"
    uv, _ = w.primary.project(P)
    assert np.allclose(ann["corners_px_all"], uv, atol=1e-4) and np.allclose(ann["target_px"], uv[k], atol=1e-4)
    assert ann["corners_visible"].all() and ann["corners_px"].shape == (4, 2)      # flat cloth, arm at rest
    seg = ann["segmentation"]
    c, r = ann["target_px"].astype(int)
    assert (seg[max(0, r - 1):r + 2, max(0, c - 1):c + 2] == sim.SEG["cloth"]).any()
    assert _colour_match(obs["primary"][int(uv[:, 1].mean()), int(uv[:, 0].mean())], sim.CLOTH_RGB, 0.99)
    assert (seg == sim.SEG["cloth"]).sum() > 40 and (seg == sim.SEG["box"]).sum() > 40
    assert ann["objects"]["cloth_corners"].shape == (4, 3)
    # a corner folded under another layer is no longer visible
    ko = cl.corners[cl.opposite(k)]
    cl.x[cl.corners[k]] = cl.x[ko] + np.array([0.003, 0.0, 2 * sim.CLOTH_T])
    vis = w.observe()["annotations"]["corners_visible"]
    assert vis[k] and not vis[cl.opposite(k)]


def test_cloth_eval_layouts_make_finding_the_corner_hard():
    # thesis Figs. 6-7: besides a flat cloth with a corner toward the camera, the evaluation
    # cloths are folded, hide a corner, or offer a second visible corner nearly as close to the camera as the
    # demonstrated one; the demonstrations cover such cloths. Camera distances are computed here independently.
    eye = np.array(sim.PRIMARY_EYE)
    w = sim.World("cloth-corner-box", seed=0, image_size=64, driver="kinematic")
    margins, hidden = [], []
    for cfg, kw in sim.eval_layouts("cloth-corner-box"):
        w.reset(config=cfg)
        P = w.cloth.x[w.cloth.corners]
        vis = w.observe()["annotations"]["corners_visible"]
        d = np.where(vis, np.linalg.norm(P - eye, axis=1), np.inf)
        assert w.target_corner == int(np.argmin(d)) and vis[w.target_corner]
        margins.append(np.sort(d)[1] - np.sort(d)[0])                   # runner-up visible corner: how much farther
        hidden.append(not vis.all())
    assert margins[0] > 0.04 and not hidden[0]                           # config 0: the easy, flat reference
    assert sum(m < 0.03 for m in margins) >= 2                           # a competing corner within 3 cm
    assert any(hidden)                                                   # a corner covered by a fold
    assert sum("fold_rank" in kw for _, kw in sim.eval_layouts("cloth-corner-box")) >= 2
    # folded cloth: the corner nearest the camera before folding is no longer the demonstrated one
    w.reset(config=2)
    fresh = sim.Cloth(np.array(sim.EVAL_CLOTH["cloth-corner-box"][2]["cloth_xy"]),
                      math.radians(sim.EVAL_CLOTH["cloth-corner-box"][2]["cloth_yaw_deg"]))
    nearest_flat = int(np.argmin(np.linalg.norm(fresh.x[fresh.corners] - eye, axis=1)))
    assert w.target_corner != nearest_flat and w.cloth.x[w.cloth.corners[nearest_flat], 2] > 2 * sim.CLOTH_T
    # training layouts cover every orientation and fold about half of the cloths
    rng = np.random.default_rng(0)
    lays = [sim.sample_layout("cloth-corner-box", rng) for _ in range(400)]
    yaw = np.array([L["cloth_yaw_deg"] for L in lays])
    assert yaw.min() < 5 and yaw.max() > 85 and 0.4 < np.mean(["fold_rank" in L for L in lays]) < 0.7


def test_lighting_and_camera_jitter_knobs():
    base = sim.World("pickplace-orange", seed=0, image_size=48, driver="kinematic")
    img0 = base.observe(annotations=False)["primary"].astype(float)
    dim = sim.World("pickplace-orange", seed=0, image_size=48, driver="kinematic", light=sim.Light(brightness=0.5))
    img1 = dim.observe(annotations=False)["primary"].astype(float)
    assert abs(img1.mean() / img0.mean() - 0.5) < 0.05
    warm = sim.World("pickplace-orange", seed=0, image_size=48, driver="kinematic",
                     light=sim.Light(colour_temp_k=3500))
    img2 = warm.observe(annotations=False)["primary"].astype(float)
    assert img2[..., 0].mean() > img0[..., 0].mean() and img2[..., 2].mean() < img0[..., 2].mean()
    jit = sim.World("pickplace-orange", seed=0, image_size=48, driver="kinematic", camera_jitter=0.01)
    assert not np.allclose(jit.primary.T_wc, base.primary.T_wc)


# ---------------------------------------------------------------------------------------------------------
# cloth physics

def _table(xy):
    return np.zeros(len(xy))


def test_lifted_corner_rises_and_rest_stays_on_table():
    cl = sim.Cloth((0.2, 0.0), math.radians(30))
    k, ko = cl.corners[0], cl.corners[2]
    start = cl.x.copy()
    for s in range(40):                                                  # raise the corner 4 cm over 1.3 s
        cl.pinned = (k, start[k] + np.array([0.0, 0.0, min(0.04, 0.002 * s)]))
        cl.step(1 / 30, _table)
    assert cl.x[k, 2] > 0.04
    assert abs(cl.x[ko, 2] - sim.CLOTH_T) < 1e-3                         # opposite corner still on the table
    assert np.linalg.norm(cl.x[ko] - start[ko]) < 0.01                   # ... and it has not been dragged
    assert (cl.x[:, 2] < sim.CLOTH_T + 1e-3).mean() > 0.6
    stretch = np.linalg.norm(cl.x[cl.pairs[:, 1]] - cl.x[cl.pairs[:, 0]], axis=1) / cl.rest
    assert stretch.max() < 1.3                                           # distance constraints hold


def test_fold_brings_corner_onto_opposite_corner():
    cl = sim.Cloth((0.2, 0.0), math.radians(45))
    k, ko = cl.corners[1], cl.corners[3]
    C, F = cl.x[k].copy(), cl.x[ko].copy()
    n = 60
    for s in range(1, n + 1):                                            # half-circle arc from C over to F
        a = math.pi * s / n
        p = (C + F) / 2 + (C - F) / 2 * math.cos(a)
        p[2] = sim.CLOTH_T + 0.6 * np.linalg.norm(C - F) / 2 * math.sin(a) + 0.01
        cl.pinned = (k, p)
        cl.step(1 / 30, _table)
    cl.pinned = None
    for _ in range(45):
        cl.step(1 / 30, _table)
    assert np.linalg.norm(cl.x[k, :2] - F[:2]) < 0.02
    assert cl.x[k, 2] > cl.x[ko, 2] + 1e-3                               # it lies on top of the bottom layer
    assert np.linalg.norm(cl.x[ko, :2] - F[:2]) < 0.01                   # the bottom layer stayed put


def test_bad_input_errors():
    with pytest.raises(ValueError, match="unknown task"):
        sim.World("fold-laundry")
    w = sim.World("pickplace-orange", seed=0, driver="kinematic")
    with pytest.raises(ValueError, match="action must be"):
        w.step(np.zeros(7))
    with pytest.raises(ValueError, match="not an evaluation layout"):
        w.reset(config=9)
    with pytest.raises(ValueError, match="unknown cube colour"):
        sim.World("pickplace-multicolor", seed=0, driver="kinematic").reset(commanded="green", distractor="blue",
                                                                           side="L")


def test_world_built_on_its_first_layout_equals_a_reset_one():
    """World(..., config=c, layout=L) (eval.py's one build per trial) is World(...) then reset(config=c, seed=s,
    **L): the same layout, cloth, images and expert plan."""
    for task, (config, L) in (("cloth-corner-box", sim.sampled_eval_layouts("cloth-corner-box", 3, seed=1)[2]),
                              ("pickplace-multicolor", sim.eval_layouts("pickplace-multicolor")[3])):
        a = sim.World(task, seed=7, image_size=32, config=config, layout=L)
        b = sim.World(task, seed=7, image_size=32)
        b.reset(config=config, seed=7, **L)
        assert (a.config, a.layout, a.instruction, a.episode) == (b.config, b.layout, b.instruction, b.episode)
        oa, ob = a.observe(), b.observe()
        for k in ("primary", "wrist", "state_ee6d", "joints"):
            assert np.array_equal(oa[k], ob[k]), (task, k)
        assert np.array_equal(sim.Expert(a).plan, sim.Expert(b).plan)
        if a.cloth is not None:
            assert np.array_equal(a.cloth.x, b.cloth.x) and a.target_corner == b.target_corner
