"""Planners of a tool in use: a knife cutting (``cut``) or stabbing (``stab``) food on a board, a hammer or a
racket striking (``beat``). The label is on the working part, so the hand holds the other end."""
from __future__ import annotations

import math

import numpy as np

from .geometry import UP, azimuth_of, principal_axes, unit
from .meshes import box_mesh
from .placement import wrap_hand
from .viewpoint import choose_view

WOOD = np.array([0.72, 0.55, 0.36])


def _blade_frame(mesh, P):
    """Centre, long axis (handle -> labelled end), edge direction and each vertex's position along the axis."""
    centre, w, E = principal_axes(mesh.vertices)
    long_axis = E[0]
    tpc = (P.mean(0) - centre) @ long_axis
    if tpc < 0:
        long_axis = -long_axis
    t = (mesh.vertices - centre) @ long_axis
    blade = mesh.vertices[t > 0]
    mb = blade.mean(0) if len(blade) else centre
    edge = P.mean(0) - mb
    edge = edge - long_axis * (edge @ long_axis)
    if np.linalg.norm(edge) < 1e-4:
        edge = E[1] if (P.mean(0) - centre) @ E[1] >= 0 else -E[1]
    return centre, long_axis, unit(edge), t


def _turn_to(scene, c, L, e, new_long, new_edge):
    """Re-pose the tool (centre ``c`` to the origin) so its long axis and edge point along the new directions;
    returns the rotation."""
    M = np.stack([L, e, np.cross(L, e)]).T
    N = np.stack([new_long, new_edge, np.cross(new_long, new_edge)]).T
    R = N @ M.T
    scene.repose(R, -R @ c)
    return R


def _hold_handle_end(scene, long_axis, share, prefs):
    """A hand round the end of the tool away from the label (the ``share`` of its samples furthest back)."""
    m = scene.mesh
    tt = (m.samples - m.samples.mean(0)) @ long_axis
    hend = m.samples[tt <= np.percentile(tt, share)]
    cH = hend.mean(0)
    r = float(np.clip(np.median(np.linalg.norm(np.cross(hend - cH, long_axis), axis=1)), 0.006, 0.03))
    hand = wrap_hand(scene.with_contact(hend), cH, long_axis, r, prefs)
    hand.add_to(scene.capsules, scene.look, scene.new_group())
    scene.frame_points.append(hand.keypoints()[0])


def plan_cut(scene, kind):
    """The knife stood on its edge (tip down for ``stab``) on a cutting board, the blade sinking into a loaf, a
    carrot or a cucumber (``cut``) or an apple (``stab``); the hand holds the handle end."""
    mesh, contact = scene.mesh, scene.contact
    centre, long_axis, edge, t = _blade_frame(mesh, contact)
    if kind == "stab":      # tip down (25 degrees off vertical), edge facing sideways
        newL = unit(np.array([math.sin(math.radians(25)), 0, -math.cos(math.radians(25))]))
        newE = unit(np.cross(newL, np.array([0, 1.0, 0])))
    else:                   # blade level (tip slightly down), edge down
        tilt = math.radians(8)
        newL = unit(np.array([math.cos(tilt), 0, -math.sin(tilt)]))
        newE = unit(np.cross(newL, np.array([0, 1.0, 0])))
        if newE[2] > 0:
            newE = -newE
    R = _turn_to(scene, centre, long_axis, edge, newL, newE)
    mesh, contact = scene.mesh, scene.contact
    Lw = R @ long_axis
    rng = scene.rng
    board_top = 0.0
    if kind == "stab":
        tip = contact[int(np.argmin(contact[:, 2]))]
        rb = 0.04
        scene.repose(np.eye(3), UP * (board_top + rb - (tip[2] + 0.6 * rb)))   # tip 60% of a radius deep
        mesh, contact = scene.mesh, scene.contact
        tip = contact[int(np.argmin(contact[:, 2]))]
        ball_c = np.array([tip[0], tip[1], board_top + rb])
        scene.capsules.ball(ball_c, rb, np.array([0.78, 0.12, 0.1]) if rng.random() < 0.6
                            else np.array([0.55, 0.75, 0.2]), 800, agent=False)
        scene.capsules.add(ball_c + UP * rb * 0.9, ball_c + UP * rb * 1.25 + np.array([0.005, 0, 0]), 0.003, 0.0025,
                           np.array([0.35, 0.22, 0.1]), 801, agent=False)     # the apple's stalk
        item_c = ball_c
    else:
        # item under the middle of the contact region: a loaf, a carrot or a cucumber
        tc = (contact - contact.mean(0)) @ Lw
        mid = contact[np.argsort(np.abs(tc))[: max(5, len(contact) // 10)]]
        edge_pt = mid[int(np.argmin(mid[:, 2]))]
        kind_item = int(rng.integers(3))
        rad = (0.035, 0.016, 0.02)[kind_item]
        col = [np.array([0.78, 0.55, 0.3]), np.array([0.93, 0.5, 0.12]), np.array([0.25, 0.5, 0.2])][kind_item]
        sink = 0.45 * rad
        shift = board_top + 2 * rad - sink - edge_pt[2]
        scene.repose(np.eye(3), UP * shift)
        mesh, contact = scene.mesh, scene.contact
        edge_pt = edge_pt + UP * shift
        across = unit(np.cross(Lw, UP))
        item_c = np.array([edge_pt[0], edge_pt[1], board_top + rad])
        ln = (0.08, 0.07, 0.09)[kind_item]
        scene.capsules.add(item_c - across * ln, item_c + across * ln * 0.7, rad, rad * (1.0, 0.7, 1.0)[kind_item],
                           col, 800, agent=False)
        # a cut slice on the other side
        scene.capsules.add(item_c + across * ln * 0.7 + Lw * 2.2 * rad, item_c + across * ln * 0.7 + Lw * 2.4 * rad,
                           rad * 0.9, rad * 0.9, col * 1.05, 802, agent=False)
    bsize = np.array([max(0.32, np.ptp(mesh.vertices[:, 0]) + 0.06), 0.22, 0.02])
    bc = np.array([item_c[0], item_c[1], board_top - 0.01])
    V, F = box_mesh(bc, bsize)
    scene.props.append((V, F, WOOD))
    scene.floor = board_top - 0.02
    scene.frame_points.append(V)
    across = unit(np.cross(Lw, UP))
    az0 = azimuth_of(across)
    choose_view(scene, az_center=az0 + (0 if scene.view % 2 == 0 else 180), az_span=35, els=(15, 28, 40),
                min_sep=15, weight=lambda az, el: 1.0)
    scene.look_from(scene.view_dir)
    _hold_handle_end(scene, Lw, 25, {"up": 0.8, "noup": 0.0})


def plan_beat(scene):
    """Hand on the handle end; a ball at a flat striking face (rackets), or a compact head brought down on a nail
    standing in a block (hammers, laid horizontal, head down)."""
    mesh, contact = scene.mesh, scene.contact
    centre, long_axis, edge, t = _blade_frame(mesh, contact)
    pc, w, E = principal_axes(contact)
    flat = math.sqrt(w[1]) > 0.025
    if not flat:
        newL = unit(np.array([1.0, 0, -0.12]))
        newE = unit(np.cross(newL, np.array([0, 1.0, 0])))
        newE = -newE if newE[2] > 0 else newE
        _turn_to(scene, centre, long_axis, edge, newL, newE)
        mesh, contact = scene.mesh, scene.contact
        strike = contact[int(np.argmin(contact[:, 2]))]
        grey = np.array([0.62, 0.62, 0.64])
        nail_top = strike - UP * 0.002
        scene.capsules.add(nail_top - UP * 0.001, nail_top - UP * 0.003, 0.007, 0.007, grey, 800, agent=False)
        scene.capsules.add(nail_top - UP * 0.003, nail_top - UP * 0.045, 0.0025, 0.0015, grey, 801, agent=False)
        top = nail_top[2] - 0.03
        V, F = box_mesh(np.array([nail_top[0], nail_top[1], top - 0.04]), np.array([0.16, 0.09, 0.08]))
        scene.props.append((V, F, np.array([0.72, 0.56, 0.36])))
        scene.frame_points.append(V)
        scene.floor = float(top - 0.08)
        choose_view(scene, az_center=-90 if scene.view % 2 == 0 else 90, az_span=40, els=(10, 22, 34), min_sep=20,
                    weight=lambda az, el: 1.0)
        centre, long_axis, edge, t = _blade_frame(mesh, contact)
    else:
        choose_view(scene)
        scene.stand_on_floor()
        n = scene.normal_at(pc)
        rb = 0.033
        scene.capsules.ball(pc + n * (rb + 0.004), rb, np.array([0.8, 0.9, 0.2]), 800, agent=False)
        scene.frame_points.append((pc + n * (rb + 0.004))[None])
    _hold_handle_end(scene, long_axis, 18, {"up": 0.5})
