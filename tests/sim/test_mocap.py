"""DeepMimic clip reader and the mapping to the MJCF humanoid's joint vector."""

import json

import numpy as np
import pytest

from gpfactors.sim.mocap import (FRAME_SIZE, HINGE_GROUPS, M, frame_to_joint_vector, from_joint_vector, hinge_rotation,
                                 joint_limits, quat_to_matrix, read_clip, replay_targets, shipped_clips)
from gpfactors.sim.humanoid import JOINT_INDEX


def test_reader_parses_every_shipped_clip():
    names = shipped_clips()
    assert len(names) >= 10 and "walk" in names
    lo, hi = joint_limits()
    for name in names:
        clip = read_clip(name)
        assert clip.n_frames >= 2 and clip.loop in ("wrap", "none")
        assert np.all(clip.durations >= 0) and clip.durations.sum() > 0.3
        for joint, values in clip.joints.items():
            if values.ndim == 2:
                assert values.shape == (clip.n_frames, 4)
                assert np.allclose(np.linalg.norm(values, axis=1), 1.0), (name, joint)
            else:
                assert values.shape == (clip.n_frames,)
        Q = clip.to_joint_vector()
        assert Q.shape == (clip.n_frames, 21) and np.all(np.isfinite(Q))
        assert np.all(Q >= lo - 1e-12) and np.all(Q <= hi + 1e-12)
        T = clip.joint_trajectory()
        assert T.shape[1] == 21 and abs(T.shape[0] - clip.durations.sum() * 30) <= 1.5
        assert replay_targets(clip).shape == (T.shape[0] + 10, 21)


def test_walk_clip_layout_is_read_as_documented():
    clip = read_clip("walk")
    Q = clip.to_joint_vector(clip=False)
    # while walking both knees bend (negative angles), the hips swing back and forth
    for side in ("left", "right"):
        assert Q[:, JOINT_INDEX[f"{side}_knee"]].max() < 0.1
        assert Q[:, JOINT_INDEX[f"{side}_knee"]].min() < -0.5
        assert np.ptp(Q[:, JOINT_INDEX[f"{side}_hip_y"]]) > np.radians(30)
    # the root stands ~0.85 m high (y up) and moves forward along x
    assert 0.7 < clip.root_pos[:, 1].mean() < 1.0
    assert clip.root_pos[-1, 0] - clip.root_pos[0, 0] > 0.5


def test_conversion_round_trips_joint_angles():
    lo, hi = joint_limits()
    rng = np.random.default_rng(0)
    Q = lo + (hi - lo) * rng.uniform(0.01, 0.99, size=(100, 21))
    for q in Q:
        frame = from_joint_vector(q)
        assert np.allclose(frame_to_joint_vector(frame, clip=False), q, atol=1e-9)
    # and the other way for the 3-hinge groups: a mocap rotation survives body -> mocap
    clip = read_clip("dance_a")
    frame = {k: v[10] for k, v in clip.joints.items()}
    back = from_joint_vector(frame_to_joint_vector(frame, clip=False))
    for joint in ("right_hip", "left_hip", "chest"):
        assert np.allclose(quat_to_matrix(back[joint]), quat_to_matrix(frame[joint]), atol=1e-9)
    for side in ("right", "left"):
        # 2-hinge shoulders keep the direction of the upper arm (hanging down at rest)
        down = np.array([0.0, -1.0, 0.0])
        assert np.allclose(quat_to_matrix(back[f"{side}_shoulder"]) @ down,
                           quat_to_matrix(frame[f"{side}_shoulder"]) @ down, atol=1e-9)


def test_hinge_model_matches_pybullet_forward_kinematics():
    import pybullet as p

    from gpfactors.sim.trials import shared_world

    world = shared_world()
    c, h = world.client, world.body
    link = {p.getJointInfo(h, j, physicsClientId=c)[12].decode(): j for j in range(p.getNumJoints(h, physicsClientId=c))}

    def orientation(name):
        if name == "torso":
            quat = p.getBasePositionAndOrientation(h, physicsClientId=c)[1]
        else:
            quat = p.getLinkState(h, link[name], computeForwardKinematics=1, physicsClientId=c)[5]
        return np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)

    def set_pose(q):
        for j, qj in zip(world.joint_ids, q):
            p.resetJointState(h, j, float(qj), physicsClientId=c)

    pairs = {"right_hip": ("pelvis", "right_thigh"), "left_hip": ("pelvis", "left_thigh"),
             "right_ankle": ("right_shin", "right_foot"), "left_ankle": ("left_shin", "left_foot"),
             "right_shoulder": ("torso", "right_upper_arm"), "left_shoulder": ("torso", "left_upper_arm"),
             "chest": ("torso", "pelvis")}
    lo, hi = joint_limits()
    rng = np.random.default_rng(1)
    try:
        for group, (parent, child) in pairs.items():
            set_pose(np.zeros(21))
            R0 = orientation(parent).T @ orientation(child)
            for _ in range(3):
                q = rng.uniform(lo, hi)
                set_pose(q)
                R = orientation(parent).T @ orientation(child)
                names, axes = HINGE_GROUPS[group]
                H = hinge_rotation(axes, [q[JOINT_INDEX[n]] for n in names])
                # chest: the file tilts lwaist and pelvis by 0.23 degrees each
                assert np.abs(R0.T @ R - H).max() < (5e-3 if group == "chest" else 1e-6), group
    finally:
        world.reset()


def test_frame_convention_maps_y_up_to_z_up():
    assert np.allclose(M @ [0, 1, 0], [0, 0, 1]) and np.allclose(M @ [0, 0, 1], [0, -1, 0])
    assert np.isclose(np.linalg.det(M), 1.0)


def test_malformed_clips_are_rejected(tmp_path):
    bad = tmp_path / "humanoid3d_bad.txt"
    bad.write_text(json.dumps({"Loop": "none", "Frames": [[0.1] * (FRAME_SIZE - 1)]}))
    with pytest.raises(ValueError, match="44"):
        read_clip(bad)
    bad.write_text("not json")
    with pytest.raises(ValueError, match="JSON"):
        read_clip(bad)
    with pytest.raises(ValueError, match="shipped"):
        read_clip("no_such_clip")
