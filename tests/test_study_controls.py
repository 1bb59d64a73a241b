"""The seed-and-trial study's controls and trial plan (machinery/study_controls.py, sim.sampled_eval_layouts): the
positive control's guidance holds the answer where it is said to (checked against the CeDiRNet field computed
independently at the cell centres), the negative control's pick carries no information about the demonstrated
corner, the sampled evaluation layouts are many, reproducible and never a training layout, and a positive-control
run trains and evaluates end to end (G built from the world's annotations at evaluation)."""
import json
import os

import numpy as np
import pytest
import torch

import data
import eval as ev
import experts
import sim
import train
from machinery.study_controls import control_guidance, control_points
from test_train import FAST, INSTRUCTION, _episode


def batch(target, corners, episode=0, hw=(64, 64)):
    return dict(target_px=torch.tensor(np.asarray([target], np.float32)),
                corners_px=torch.tensor(np.asarray([corners], np.float32)), episode_index=torch.tensor([episode]),
                annotation_hw=hw, proprio=torch.zeros(1, 20))


def test_positive_guidance_points_at_the_target_cell():
    b = batch((10.0, 50.0), [[10.0, 50.0], [60.0, 60.0], [np.nan, np.nan], [5.0, 5.0]])
    G = control_guidance("oracle-target", b, n_guide=64, d_guide=32)[0]          # (64, 32)
    heat = G[:, 2].view(8, 8)
    r, c = divmod(int(heat.argmax()), 8)
    assert (r, c) == (50 // 8, 10 // 8)                                          # the cell holding the target
    # channels 0-1: CeDiRNet's field toward the target, sampled at the 8 x 8 cell centres (pixel-centre aligned)
    Y, _ = experts.cedirnet_targets(np.array([[(10.5 / 8) - 0.5, (50.5 / 8) - 0.5]]), 8, 8, ignore_px=0)
    assert np.allclose(G[:, :2].numpy(), Y.reshape(2, -1).T, atol=1e-6)
    cols, rows = np.meshgrid(np.arange(8) / 7, np.arange(8) / 7)
    assert np.allclose(G[:, 3], cols.ravel()) and np.allclose(G[:, 4], rows.ravel())   # each token's place
    assert G[:, 5:].abs().sum() == 0
    nothing = control_guidance("oracle-target", batch((np.nan, np.nan), [[np.nan] * 2] * 4), 64, 32)[0]
    assert nothing[:, :3].abs().sum() == 0 and torch.allclose(nothing[:, 3], G[:, 3])   # no point, no field


def test_negative_pick_is_a_visible_corner_and_says_nothing_about_the_target():
    rng = np.random.default_rng(0)
    hits, visible_ok = 0, True
    for episode in range(400):
        corners = rng.uniform(0, 64, (4, 2))
        corners[rng.random(4) < 0.2] = np.nan                                   # some corners hidden
        vis = np.flatnonzero(np.isfinite(corners).all(1))
        if len(vis) < 2:
            continue
        target = corners[vis[0]]                                                # e.g. the demonstrated one
        p = control_points("oracle-random-corner", batch(target, corners, episode))[0].numpy()
        visible_ok &= any(np.allclose(p, corners[k]) for k in vis)
        again = control_points("oracle-random-corner", batch(target, corners, episode))[0].numpy()
        visible_ok &= np.allclose(p, again)                                     # one pick per episode
        hits += np.allclose(p, target)
    assert visible_ok
    assert 0.2 < hits / 400 < 0.45                  # chance level for 2-4 visible corners, not the target every time


def test_random_point_negative_never_looks_at_the_scene():
    """oracle-random-point: the same point for every frame of an episode whatever the target and corners (so no
    information, with or without the VLM tokens), a different one per episode, inside the frame; its G is the
    positive control's kind of field, toward that point."""
    a = batch((10.0, 50.0), [[10.0, 50.0], [60.0, 60.0], [np.nan, np.nan], [5.0, 5.0]], episode=3)
    b = batch((60.0, 5.0), [[1.0, 1.0], [np.nan, np.nan], [30.0, 40.0], [60.0, 5.0]], episode=3)
    pa, pb = control_points("oracle-random-point", a), control_points("oracle-random-point", b)
    assert torch.equal(pa, pb)
    others = torch.cat([control_points("oracle-random-point", batch((0.0, 0.0), [[0.0, 0.0]] * 4, episode=e))
                        for e in range(40)])
    assert len({tuple(p.tolist()) for p in others}) == 40
    assert (others >= -0.5).all() and (others < 63.5).all() and others.std(0).min() > 10   # spread over the frame
    G = control_guidance("oracle-random-point", a, n_guide=64, d_guide=32)[0]
    P = control_guidance("oracle-target", dict(a, target_px=pa), n_guide=64, d_guide=32)[0]
    assert torch.allclose(G, P)                                        # the target's field, toward the point


def test_sampled_layouts_are_many_reproducible_and_never_a_training_layout():
    plan = ev.trial_plan("cloth-corner-box", 100, "sampled", seed=0)
    layouts = [json.dumps(kw, sort_keys=True) for _, kw, _ in plan]
    assert len(set(layouts)) == 100 and len({c for c, _, _ in plan}) == 100    # 100 distinct layouts, one each
    assert [kw for _, kw, _ in ev.trial_plan("cloth-corner-box", 100, "sampled", seed=0)] == [kw for _, kw, _ in plan]
    assert plan[0][1] != ev.trial_plan("cloth-corner-box", 100, "sampled", seed=1)[0][1]
    train_layouts = set()
    for seed in range(5):                               # what data.py generate draws: World(seed).reset() layouts
        w = sim.World("cloth-corner-box", seed=seed)
        for _ in range(20):
            w.reset()
            train_layouts.add(json.dumps(w.layout, sort_keys=True))
    assert not set(layouts) & train_layouts
    mc = ev.trial_plan("pickplace-multicolor", 60, "sampled", seed=0)
    assert {(kw["commanded"], kw["distractor"]) for _, kw, _ in mc} <= set(sim.EVAL_PAIRS)
    with pytest.raises(ValueError, match="not pickplace-orange"):
        sim.sampled_eval_layouts("pickplace-orange", 5)


@pytest.fixture(scope="module")
def positive_run(tmp_path_factory):
    """adaptation -> decoder (stage 1) -> explicit selected-layer fusion with the positive control's G, on a toy
    cloth dataset whose frames carry target_px (as data.py generate writes them)."""
    d = tmp_path_factory.mktemp("controls")
    root = str(d / "ccb")
    w = data.ToyWriter(root, "cloth-corner-box", 7.5, (64, 64))
    for e in range(5):
        ep = _episode(12, e)
        ep["annotations.target_px"] = ep["annotations.corners_px"][:, 0].copy()
        w.add(ep, INSTRUCTION, seed=e)
    out = {k: str(d / k) for k in ("adapt", "dist", "pos")}
    train.run(train.parse_args(["--regime", "baseline", "--stage", "adapt", "--init", "scratch", "--data", root,
                                "--out", out["adapt"]] + FAST))
    train.run(train.parse_args(["--regime", "implicit", "--stage", "1", "--init", out["adapt"], "--data", root,
                                "--out", out["dist"]] + FAST))
    train.run(train.parse_args(["--regime", "explicit", "--fusion", "selected", "--guide-source", "oracle-target",
                                "--init", out["dist"], "--data", root, "--out", out["pos"]] + FAST))
    return out


def test_a_positive_control_trains_and_evaluates_with_the_worlds_answer(positive_run, tmp_path):
    conf = json.load(open(os.path.join(positive_run["pos"], "config.json")))
    assert conf["guide_source"] == "oracle-target" and conf["fusion"]["mode"] == "selected"
    policy = ev.CheckpointPolicy(positive_run["pos"])
    seen = []
    real = policy.policy.generate_actions

    def spy(b, **k):
        seen.append({k2: b[k2] for k2 in ("target_px", "corners_px", "episode_index")})
        return real(b, **k)
    policy.policy.generate_actions = spy
    records, _ = ev.rollout("cloth-corner-box", policy, trials=1, seed=0, progress=False, layouts="sampled",
                            time_limit=2.0)
    assert len(records) == 1 and "layout" in records[0] and seen
    world = sim.World("cloth-corner-box", seed=0, image_size=64)          # the same trial's world, rebuilt
    plan = ev.trial_plan("cloth-corner-box", 1, "sampled", seed=0)
    world.reset(config=plan[0][0], seed=0, **plan[0][1])
    assert np.allclose(seen[0]["target_px"][0].numpy(), world.annotations(None)["target_px"])


def test_the_steering_source_points_at_the_visible_corner_farthest_from_the_target():
    corners = [[10.0, 50.0], [60.0, 60.0], [np.nan, np.nan], [5.0, 5.0]]
    p = control_points("oracle-other-corner", batch((10.0, 50.0), corners))[0]
    assert torch.allclose(p, torch.tensor([60.0, 60.0]))                        # |(50, 10)| > |(5, 45)|; 2 hidden
    corners[1] = [np.nan, np.nan]
    assert torch.allclose(control_points("oracle-other-corner", batch((10.0, 50.0), corners))[0],
                          torch.tensor([5.0, 5.0]))


def test_steer_feeds_a_positive_control_another_corner_and_says_so(positive_run, tmp_path):
    """eval.py sim --steer: the positive control's G built toward the farthest visible corner instead of the target
    (the manipulation check), the records marked; a checkpoint without the positive control is refused."""
    policy = ev.CheckpointPolicy(positive_run["pos"], steer=True)
    seen = []
    real = policy.policy.generate_actions

    def spy(b, **k):
        seen.append(policy.policy.guidance({}, b))
        return real(b, **k)
    policy.policy.generate_actions = spy
    records, _ = ev.rollout("cloth-corner-box", policy, trials=1, seed=0, progress=False, layouts="sampled",
                            time_limit=2.0)
    assert records[0]["steer"] == "oracle-other-corner" and "nearest_corner" in records[0]
    world = sim.World("cloth-corner-box", seed=0, image_size=64)
    plan = ev.trial_plan("cloth-corner-box", 1, "sampled", seed=0)
    world.reset(config=plan[0][0], seed=0, **plan[0][1])
    ann = world.annotations(None)
    vis = np.flatnonzero(ann["corners_visible"])
    far = vis[np.argmax(np.linalg.norm(ann["corners_px_all"][vis] - ann["target_px"], axis=1))]
    heat = seen[0][0, :, 2].view(8, 8)
    r, c = divmod(int(heat.argmax()), 8)
    x, y = np.clip(np.round((ann["corners_px_all"][far] + 0.5) * 8 / 64 - 0.5), 0, 7)   # nearest cell centre
    assert (r, c) == (int(y), int(x))                                          # the heat peaks at that corner
    with pytest.raises(ValueError, match="needs a positive-control checkpoint"):
        ev.CheckpointPolicy(positive_run["dist"], steer=True)
