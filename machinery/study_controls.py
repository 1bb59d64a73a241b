"""Machinery, not the thesis: the seed-and-trial study's positive and negative controls, guidance that the world
supplies instead of a visual-thought decoder (reproduce.py --study trains them as `train.py --regime explicit
--guide-source oracle-target | oracle-random-corner | oracle-random-point`; eval.py builds their inputs from the
toy world).

The positive control tells the fusion where the answer is: a CeDiRNet-convention field toward the DEMONSTRATED
corner (cloth) or the commanded cube (multicolour) -- privileged, the honest teachers never know it. The negative
controls carry no answer: a field toward a visible corner picked at random per episode (per trial at evaluation),
whatever the demonstration did (scene information without the answer, as the honest G), and a field toward a
point drawn in the frame without looking at the scene (no information at all, with or without the VLM tokens).
All enter through the same fusion parameters as the honest G; control_guidance says what each token holds.

A study without a positive control cannot tell "guidance does nothing" from "this test cannot see guidance": the
positive control shows the fusion path, the continuation budget and the evaluation can register informative
guidance, and the negative control that the lift is the information, not the extra tokens.
"""
import numpy as np
import torch

import experts

CONTROLS = ("oracle-target", "oracle-random-corner", "oracle-random-point", "oracle-other-corner")
# oracle-random-point: a point drawn uniformly in the frame, fixed per episode (trial), never looking at the scene:
# no information with the VLM tokens or without them (vision dropout). oracle-random-corner names a visible corner,
# so with Z hidden it says where a corner is: the honest CeDiRNet G's analogue, information without the answer.
# oracle-other-corner: G toward the visible corner farthest from the target. Meant for evaluation (no study stage
# trains on it): eval.py sim --steer feeds it to a positive-control checkpoint, a manipulation check (a policy that
# reads G follows it there).


def frame_hw(batch):
    hw = batch["annotation_hw"] if "annotation_hw" in batch else batch["segmentation"].shape[-2:]
    return int(hw[0]), int(hw[1])


def control_points(source, batch):
    """(B, 2) pixel (x, y) each control points to, in the frame of batch["annotation_hw"] (or the segmentation's)."""
    if source == "oracle-target":
        return batch["target_px"].float()                                     # the demonstrated corner / cube
    if source == "oracle-random-point":                                       # one draw per episode, scene unseen
        H, W = frame_hw(batch)
        u = np.stack([np.random.default_rng([7919, int(e)]).random(2) for e in batch["episode_index"].tolist()])
        return torch.tensor(u * np.array([W, H]) - 0.5, dtype=torch.float32)  # (B, 2) pixel centres' frame
    corners = batch["corners_px"].float()                                     # (B, 4, 2), NaN = not visible
    visible = torch.isfinite(corners).all(-1)                                 # (B, 4)
    if source == "oracle-other-corner":                                       # farthest visible from the target
        far = torch.where(visible, (corners - batch["target_px"].float()[:, None]).norm(dim=-1), -1.0)
        return corners[torch.arange(len(corners)), far.argmax(-1)]            # (B, 2)
    start = batch["episode_index"].long() * 7919 % 4                          # a fixed pick per episode / trial
    pick = []
    for b in range(len(corners)):
        order = [(int(start[b]) + k) % 4 for k in range(4)]                   # the first visible from the pick on
        pick.append(next((c for c in order if visible[b, c]), order[0]))
    return corners[torch.arange(len(corners)), torch.tensor(pick)]            # (B, 2)


def control_guidance(source, batch, n_guide, d_guide):
    """(B, M_g, D_g) guidance tokens for a CONTROL, one per cell of the guidance grid: the (sin, cos) direction
    from the cell toward control_points (CeDiRNet's convention), a heat value exp(-d^2 / 2) of the cell's distance d
    to the point in cells (the point is here), and the cell's own (column, row) in [0, 1], so each token says where
    it is; the remaining D_g - 5 channels are zero."""
    H, W = frame_hw(batch)
    side = int(round(n_guide ** 0.5))
    assert side * side == n_guide and d_guide >= 5, f"the guidance grid {n_guide} x {d_guide} cannot hold a control"
    pts = control_points(source, batch).cpu().numpy()                        # (B, 2) pixels
    rows, cols = np.mgrid[0:side, 0:side].astype(np.float32)                 # (side, side) cell indices
    G = torch.zeros(len(pts), n_guide, d_guide)
    G[..., 3] = torch.as_tensor(cols.ravel() / (side - 1))
    G[..., 4] = torch.as_tensor(rows.ravel() / (side - 1))
    for b, p in enumerate(pts):
        if not np.isfinite(p).all():                                          # no point (none visible): no field
            continue
        Y = experts.oracle_direction_targets(p[None], side, side, src_hw=(H, W), ignore_px=0)[0]   # (2, side, side)
        c = (p + 0.5) * np.array([side / W, side / H]) - 0.5                 # the point in cell units
        heat = np.exp(-((cols - c[0]) ** 2 + (rows - c[1]) ** 2) / 2.0)
        G[b, :, :2] = torch.as_tensor(Y.reshape(2, -1).T)
        G[b, :, 2] = torch.as_tensor(heat.ravel())
    return G.to(batch["proprio"].device)                                      # (B, M_g, D_g)


def control_inputs(worlds, observations, device):
    """What control_guidance reads, from toy worlds at evaluation (the same fields a toy dataset's batch holds):
    target_px, corners_px (NaN where not visible), episode_index (the world's seed: one pick per trial) and the
    primary view's size."""
    ann = [w.annotations(None) for w in worlds]                               # no segmentation render needed
    corners = [np.where(a["corners_visible"][:, None], a["corners_px_all"], np.nan) if "corners_px_all" in a
               else np.full((4, 2), np.nan) for a in ann]
    return dict(target_px=torch.tensor(np.stack([a["target_px"] for a in ann]), dtype=torch.float32, device=device),
                corners_px=torch.tensor(np.stack(corners), dtype=torch.float32, device=device),
                episode_index=torch.tensor([w.seed for w in worlds], device=device),
                annotation_hw=observations[0]["primary"].shape[:2])
