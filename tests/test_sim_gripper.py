"""Grasp execution in the simulator: success, ejection and hand collisions are measured."""

import numpy as np
import pybullet as pb

from graspaudit.sim.gripper import EJECTION_SPEED_MPS, WorldGrasp, execute_grasp, grasp_from_pixel
from graspaudit.sim.scene import build_scene
from graspaudit.sim.spec import spec_from_dict


def _single(seed, kind):
    """A scene with one primitive of ``kind`` (the seed picks the shape)."""
    for s in range(seed, seed + 40):
        scene = build_scene(spec_from_dict({"seed": s, "layout": "single", "objects": 1, "object_set": "primitives"}))
        if scene.of_kind("object")[0].name == kind:
            return scene
        scene.close()
    raise AssertionError(f"no {kind} in 40 seeds")


def _pose(scene, body):
    pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=scene.client)
    lo, hi = pb.getAABB(body, physicsClientId=scene.client)
    return np.array(pos), pb.getEulerFromQuaternion(orn)[2], np.array(lo), np.array(hi)


def test_centred_grasp_on_isolated_block_succeeds():
    with _single(0, "box") as scene:
        body = scene.of_kind("object")[0].body
        pos, yaw, lo, hi = _pose(scene, body)
        outcome = execute_grasp(scene, WorldGrasp(pos[0], pos[1], hi[2] - 0.02, yaw, 0.08))
        assert outcome.success and outcome.held_body == body
        assert not outcome.hand_collision and outcome.ejected == []
        # the scene is restored afterwards
        assert np.allclose(_pose(scene, body)[0], pos, atol=1e-6)


def test_jaw_landing_on_a_block_edge_ejects_it():
    with _single(0, "box") as scene:
        body = scene.of_kind("object")[0].body
        pos, yaw, lo, hi = _pose(scene, body)
        # closing direction along the block's x: offset the grasp so one jaw lands on the block
        d = np.array([np.cos(yaw), np.sin(yaw)])
        x, y = pos[:2] + d * 0.03
        outcome = execute_grasp(scene, WorldGrasp(x, y, hi[2] - 0.02, yaw, 0.04))
        assert not outcome.success
        assert outcome.peak_speed_mps[body] > EJECTION_SPEED_MPS and body in outcome.ejected


def test_off_centre_close_on_a_ball_squeezes_it_out():
    with _single(0, "sphere") as scene:
        body = scene.of_kind("object")[0].body
        pos, _, lo, hi = _pose(scene, body)
        radius = (hi[0] - lo[0]) / 2
        centred = execute_grasp(scene, WorldGrasp(pos[0], pos[1], 0.01, 0.0, 2 * radius + 0.01))
        assert centred.success and centred.ejected == []
        # shifted across the closing direction by more than the radius: the fingers push it away
        off = execute_grasp(scene, WorldGrasp(pos[0], pos[1] + radius + 0.006, 0.01, 0.0, 2 * radius + 0.01))
        assert not off.success and body in off.ejected
        assert off.peak_speed_mps[body] > EJECTION_SPEED_MPS


def test_grasp_next_to_a_hand_reports_the_collision():
    spec = spec_from_dict({"seed": 4, "layout": "single", "objects": 1, "object_set": "primitives",
                           "hands": [{"pose": "flat", "gap_m": 0.01}]})
    with build_scene(spec) as scene:
        obj, hand = scene.of_kind("object")[0].body, scene.of_kind("hand")[0].body
        pos, _, lo, hi = _pose(scene, obj)
        hand_pos = np.array(pb.getBasePositionAndOrientation(hand, physicsClientId=scene.client)[0])
        toward = float(np.arctan2(*(hand_pos[:2] - pos[:2])[::-1]))
        into = execute_grasp(scene, WorldGrasp(pos[0], pos[1], max(hi[2] - 0.02, 0.004), toward, 0.08))
        assert into.hand_collision and into.hand_contacts[0]["hand_body"] == hand
        away = execute_grasp(scene, WorldGrasp(pos[0], pos[1], max(hi[2] - 0.02, 0.004), toward + np.pi / 2, 0.05))
        assert not away.hand_collision


def test_grasp_from_pixel_goes_to_the_object():
    with _single(0, "box") as scene:
        obs = scene.observe()
        body = scene.of_kind("object")[0].body
        rects = obs.ground_truth["rectangles_by_instance"][body + 1]
        corners = rects[len(rects) // 2]
        centre = corners.mean(axis=0)
        length = float(np.linalg.norm(corners[1] - corners[0]))
        from graspaudit.metric import rectangle_angle

        grasp = grasp_from_pixel(scene.camera, obs.depth_m, centre[0], centre[1], rectangle_angle(corners), length)
        pos = _pose(scene, body)[0]
        assert np.hypot(grasp.x - pos[0], grasp.y - pos[1]) < 0.01
        assert execute_grasp(scene, grasp).success
