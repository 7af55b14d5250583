"""DeepMimic motion-capture clips (pybullet_data ``data/motions/humanoid3d_*.txt``) and
their conversion to the humanoid's joint vector (``gpfactors.sim.humanoid``).

File format (JSON, checked against every shipped clip): ``"Loop"`` ("wrap" or "none"),
``"Frames"``: a list of frames of 44 numbers, some clips also carry ``"RightJoints"`` /
``"LeftJoints"`` (ignored). A frame is::

    [duration (s),
     root position (3, m), root rotation (4: w x y z),
     chest (4), neck (4),
     right hip (4), right knee (1, rad), right ankle (4), right shoulder (4), right elbow (1),
     left hip (4),  left knee (1),       left ankle (4),  left shoulder (4),  left elbow (1)]

Quaternions are w x y z, each the rotation of the joint's child relative to its parent,
in DeepMimic's y-up frame (x forward, y up, z to the character's right); the last frame
usually has duration 0. Several shipped clips store joint quaternions that are not unit
length (norms 0.58-1.42 in ``kick``, ``roll``, ``backflip``, ...): the reader normalises them.

Mapping to the MJCF humanoid's 21 hinge angles (``humanoid.JOINT_NAMES``):

- Frames: a vector v in DeepMimic's frame is ``M v`` in the MJCF frame (x forward, y
  left, z up), ``M = [[1,0,0],[0,0,-1],[0,1,0]]``; a rotation R becomes ``M R M^T``.
- Hips (3 hinges) and chest -> abdomen (3 hinges; the MJCF chain runs torso -> pelvis,
  so its rotation is the inverse of DeepMimic's pelvis -> chest): exact decomposition
  of the rotation into the body's hinge sequence (intrinsic rotations about the hinge
  axes in the file's order; the axes of each group are orthogonal).
- Ankles and shoulders (2 hinges): the same decomposition with the third axis
  ``a1 x a2`` dropped. For the shoulders that axis is the upper arm itself, so the arm's
  direction is kept exactly and only its twist is lost; for the ankles, foot yaw is lost.
  The shoulders also carry a rest-pose offset: DeepMimic's arms hang straight down at
  zero, the MJCF arms point along (1, -+1, -1)/sqrt(3); ``SHOULDER_REST`` rotates one
  into the other.
- Knees: the same angle (both bend negative about the leg's lateral axis).
- Elbows: MJCF elbow = DeepMimic flexion - 109.47 degrees (the MJCF forearm's rest
  pose is already bent by that much).
- Neck and root: no MJCF joint; the root stays in the clip (``root_pos``, ``root_quat``).

Angles outside the MJCF joint limits are clipped by ``to_joint_vector(clip=True)``;
``from_joint_vector`` is the inverse map (joint vector -> DeepMimic rotations), and
``to_joint_vector(from_joint_vector(q)) == q`` for every q within the limits.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gpfactors.sim.humanoid import CONTROL_DT, JOINT_INDEX, JOINT_NAMES, N_JOINTS, STANDING_POSE

#: DeepMimic joints in file order with their number of values (4: quaternion, 1: angle).
MOCAP_JOINTS = (
    ("chest", 4), ("neck", 4),
    ("right_hip", 4), ("right_knee", 1), ("right_ankle", 4), ("right_shoulder", 4), ("right_elbow", 1),
    ("left_hip", 4), ("left_knee", 1), ("left_ankle", 4), ("left_shoulder", 4), ("left_elbow", 1),
)
FRAME_SIZE = 1 + 3 + 4 + sum(n for _, n in MOCAP_JOINTS)  # 44

#: DeepMimic (x fwd, y up, z right) -> MJCF (x fwd, y left, z up)
M = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

#: MJCF hinge groups: DeepMimic joint -> (MJCF joint names, hinge axes in the parent frame)
HINGE_GROUPS = {
    "chest": (("abdomen_z", "abdomen_y", "abdomen_x"), ((0, 0, 1), (0, 1, 0), (1, 0, 0))),
    "right_hip": (("right_hip_x", "right_hip_z", "right_hip_y"), ((1, 0, 0), (0, 0, 1), (0, 1, 0))),
    "left_hip": (("left_hip_x", "left_hip_z", "left_hip_y"), ((-1, 0, 0), (0, 0, -1), (0, 1, 0))),
    "right_ankle": (("right_ankle_y", "right_ankle_x"), ((0, 1, 0), (1, 0, 0.5))),
    "left_ankle": (("left_ankle_y", "left_ankle_x"), ((0, 1, 0), (1, 0, 0.5))),
    "right_shoulder": (("right_shoulder1", "right_shoulder2"), ((2, 1, 1), (0, -1, 1))),
    "left_shoulder": (("left_shoulder1", "left_shoulder2"), ((2, -1, 1), (0, 1, 1))),
}
#: MJCF elbow angle = DeepMimic elbow flexion - ELBOW_OFFSET (rad)
ELBOW_OFFSET = math.acos(-1.0 / 3.0)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def axis_angle_matrix(axis, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (rad) about ``axis`` (3,) (Rodrigues)."""
    a = _unit(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def quat_to_matrix(q) -> np.ndarray:
    """(3, 3) rotation of the quaternion q = (w, x, y, z) (normalised first)."""
    w, x, y, z = _unit(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(R) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) with w >= 0 of the rotation matrix R (3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.array(q)
    return q if q[0] >= 0 else -q


def hinge_rotation(axes, angles) -> np.ndarray:
    """(3, 3) R = R_{a1}(t1) R_{a2}(t2) ... (intrinsic hinge sequence, as MuJoCo/PyBullet chain it)."""
    R = np.eye(3)
    for a, t in zip(axes, angles):
        R = R @ axis_angle_matrix(a, t)
    return R


def decompose_hinges(R, axes) -> np.ndarray:
    """Angles (len(axes),) of the hinge sequence ``axes`` (2 or 3 orthogonal axes) closest to R.

    With 3 axes the decomposition is exact (|t2| < 90 degrees); with 2 axes the rotation
    about a1 x a2, applied last, is dropped.
    """
    a1, a2 = _unit(axes[0]), _unit(axes[1])
    a3 = np.cross(a1, a2)
    sign3 = 1.0
    if len(axes) == 3:
        sign3 = float(np.sign(np.dot(_unit(axes[2]), a3)))
    B = np.stack([a1, a2, a3], axis=1)
    Rp = B.T @ np.asarray(R, dtype=np.float64) @ B  # = Rx(t1) Ry(t2) Rz(t3) in the basis B
    t2 = math.asin(max(-1.0, min(1.0, Rp[0, 2])))
    t1 = math.atan2(-Rp[1, 2], Rp[2, 2])
    t3 = math.atan2(-Rp[0, 1], Rp[0, 0])
    return np.array([t1, t2, sign3 * t3][:len(axes)])


def _rotation_between(u, v) -> np.ndarray:
    u, v = _unit(u), _unit(v)
    axis = np.cross(u, v)
    return axis_angle_matrix(axis, math.acos(max(-1.0, min(1.0, float(np.dot(u, v))))))


#: rotation (MJCF frame) taking the hanging-arm direction (0, 0, -1) to the MJCF arm's rest direction
SHOULDER_REST = {
    "right_shoulder": _rotation_between((0, 0, -1), (1, -1, -1)),
    "left_shoulder": _rotation_between((0, 0, -1), (1, 1, -1)),
}


@dataclass
class MocapClip:
    """A DeepMimic clip. F = number of frames.

    name: clip name (e.g. "walk"); loop: "wrap" or "none"; durations: (F,) s per frame;
    root_pos: (F, 3) m and root_quat: (F, 4) (w x y z), DeepMimic y-up frame;
    joints: DeepMimic joint name -> (F, 4) unit quaternions or (F,) angles (rad).
    """

    name: str
    loop: str
    durations: np.ndarray
    root_pos: np.ndarray
    root_quat: np.ndarray
    joints: dict

    @property
    def n_frames(self) -> int:
        return int(self.durations.shape[0])

    @property
    def times(self) -> np.ndarray:
        """(F,) start time of each frame (s)."""
        return np.concatenate([[0.0], np.cumsum(self.durations[:-1])])

    def to_joint_vector(self, clip: bool = True) -> np.ndarray:
        """(F, 21) the clip as humanoid joint angles (rad); ``clip`` to the joint limits."""
        return frame_to_joint_vector(self.joints, clip=clip)

    def joint_trajectory(self, control_dt: float = CONTROL_DT, clip: bool = True) -> np.ndarray:
        """(T, 21) joint angles resampled (linearly) at the control rate over the clip's duration."""
        Q = self.to_joint_vector(clip=clip)
        t = self.times
        if t[-1] <= 0:
            return Q[:1].copy()
        ts = np.arange(0.0, t[-1] + 1e-9, control_dt)
        return np.stack([np.interp(ts, t, Q[:, j]) for j in range(N_JOINTS)], axis=1)


def _quat_to_matrix_batch(Q) -> np.ndarray:
    Q = np.asarray(Q, dtype=np.float64)
    Q = Q / np.linalg.norm(Q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(Q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _decompose_hinges_batch(R, axes) -> np.ndarray:
    """(F, len(axes)) ``decompose_hinges`` for a batch R (F, 3, 3)."""
    a1, a2 = _unit(axes[0]), _unit(axes[1])
    a3 = np.cross(a1, a2)
    sign3 = float(np.sign(np.dot(_unit(axes[2]), a3))) if len(axes) == 3 else 1.0
    B = np.stack([a1, a2, a3], axis=1)
    Rp = np.einsum("ji,fjk,kl->fil", B, R, B)
    t2 = np.arcsin(np.clip(Rp[:, 0, 2], -1.0, 1.0))
    t1 = np.arctan2(-Rp[:, 1, 2], Rp[:, 2, 2])
    t3 = np.arctan2(-Rp[:, 0, 1], Rp[:, 0, 0])
    return np.stack([t1, t2, sign3 * t3], axis=1)[:, :len(axes)]


def frame_to_joint_vector(joints: dict, clip: bool = True) -> np.ndarray:
    """MJCF joint angles (rad) of DeepMimic rotations.

    joints: DeepMimic joint name -> quaternion (4,) (w x y z) or angle, for one frame; or
    (F, 4) / (F,) arrays for F frames. Returns (21,) for one frame, (F, 21) for F.
    """
    single = np.asarray(joints["right_knee"]).ndim == 0 or np.asarray(joints["chest"]).ndim == 1
    def arr(name, n):
        a = np.asarray(joints[name], dtype=np.float64)
        return a.reshape(1, n) if single else a.reshape(-1, n)
    F = arr("chest", 4).shape[0]
    q = np.zeros((F, N_JOINTS))
    for dm_name, (names, axes) in HINGE_GROUPS.items():
        R = np.einsum("ij,fjk,lk->fil", M, _quat_to_matrix_batch(arr(dm_name, 4)), M)
        if dm_name == "chest":
            R = np.swapaxes(R, 1, 2)
        elif dm_name in SHOULDER_REST:
            R = R @ SHOULDER_REST[dm_name].T
        angles = _decompose_hinges_batch(R, axes)
        for k, n in enumerate(names):
            q[:, JOINT_INDEX[n]] = angles[:, k]
    for side in ("right", "left"):
        q[:, JOINT_INDEX[f"{side}_knee"]] = arr(f"{side}_knee", 1)[:, 0]
        q[:, JOINT_INDEX[f"{side}_elbow"]] = arr(f"{side}_elbow", 1)[:, 0] - ELBOW_OFFSET
    if clip:
        lo, hi = joint_limits()
        q = np.clip(q, lo, hi)
    return q[0] if single else q


def from_joint_vector(q) -> dict:
    """DeepMimic joint rotations (name -> quat (4,) w x y z, or angle) of the joint vector q (21,).

    The neck is the identity. Inverse of ``frame_to_joint_vector`` on the joint limits.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (N_JOINTS,):
        raise ValueError(f"q: expected a ({N_JOINTS},) joint vector, got {q.shape}")
    out = {"neck": np.array([1.0, 0.0, 0.0, 0.0])}
    for dm_name, (names, axes) in HINGE_GROUPS.items():
        R = hinge_rotation(axes, [q[JOINT_INDEX[n]] for n in names])
        if dm_name == "chest":
            R = R.T
        elif dm_name in SHOULDER_REST:
            R = R @ SHOULDER_REST[dm_name]
        out[dm_name] = matrix_to_quat(M.T @ R @ M)
    for side in ("right", "left"):
        out[f"{side}_knee"] = np.array([q[JOINT_INDEX[f"{side}_knee"]]])
        out[f"{side}_elbow"] = np.array([q[JOINT_INDEX[f"{side}_elbow"]] + ELBOW_OFFSET])
    return out


_LIMITS = None


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lower (21,), upper (21,)) joint limits in rad, read from the MJCF file."""
    global _LIMITS
    if _LIMITS is None:
        import xml.etree.ElementTree as ET

        from gpfactors.sim.humanoid import mjcf_path

        lo, hi = np.zeros(N_JOINTS), np.zeros(N_JOINTS)
        for j in ET.parse(mjcf_path()).getroot().iter("joint"):
            name = j.get("name")
            if name in JOINT_INDEX and j.get("range"):
                a, b = (math.radians(float(v)) for v in j.get("range").split())
                lo[JOINT_INDEX[name]], hi[JOINT_INDEX[name]] = a, b
        _LIMITS = (lo, hi)
    return _LIMITS


def motions_dir() -> Path:
    """pybullet_data's ``data/motions`` folder."""
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "data" / "motions"


def shipped_clips() -> list[str]:
    """Names of the humanoid3d clips that ship with pybullet_data (e.g. "walk")."""
    return sorted(p.stem[len("humanoid3d_"):] for p in motions_dir().glob("humanoid3d_*.txt"))


def clip_path(name_or_path) -> Path:
    """The file of a clip given by path, file name, or shipped name ("walk", "humanoid3d_walk")."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    stem = p.stem if p.suffix == ".txt" else p.name
    if not stem.startswith("humanoid3d_"):
        stem = "humanoid3d_" + stem
    candidate = motions_dir() / f"{stem}.txt"
    if candidate.is_file():
        return candidate
    raise ValueError(f"clip: no file {name_or_path!r} and no shipped clip of that name; shipped: {shipped_clips()}")


def read_clip(name_or_path) -> MocapClip:
    """Read a DeepMimic humanoid3d clip (path or shipped name); ValueError on a malformed file."""
    path = clip_path(name_or_path)
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"clip {path}: not JSON ({err})") from err
    if not isinstance(data, dict) or "Frames" not in data:
        raise ValueError(f"clip {path}: expected a JSON object with 'Frames'")
    frames = np.asarray(data["Frames"], dtype=np.float64)
    if frames.ndim != 2 or frames.shape[1] != FRAME_SIZE or frames.shape[0] < 1:
        raise ValueError(f"clip {path}: expected frames of {FRAME_SIZE} numbers, got array of shape {frames.shape}")
    if not np.all(np.isfinite(frames)):
        raise ValueError(f"clip {path}: frames contain NaN or inf")
    joints = {}
    col = 8
    for name, n in MOCAP_JOINTS:
        block = frames[:, col:col + n]
        if n == 4:
            norms = np.linalg.norm(block, axis=1, keepdims=True)
            if np.any(norms < 1e-6):
                raise ValueError(f"clip {path}: zero quaternion for joint {name}")
            block = block / norms
        else:
            block = block[:, 0]
        joints[name] = block
        col += n
    root_quat = frames[:, 4:8] / np.linalg.norm(frames[:, 4:8], axis=1, keepdims=True)
    name = path.stem[len("humanoid3d_"):] if path.stem.startswith("humanoid3d_") else path.stem
    return MocapClip(name=name, loop=str(data.get("Loop", "none")), durations=frames[:, 0].copy(),
                     root_pos=frames[:, 1:4].copy(), root_quat=root_quat, joints=joints)


def replay_targets(clip: MocapClip, blend_steps: int = 10, control_dt: float = CONTROL_DT) -> np.ndarray:
    """(blend_steps + T, 21) targets for kinematic replay: a blend from ``STANDING_POSE`` to the
    clip's first frame, then the clip at the control rate (clipped to the joint limits)."""
    traj = clip.joint_trajectory(control_dt)
    w = (np.arange(1, blend_steps + 1) / blend_steps)[:, None]
    blend = (1 - w) * STANDING_POSE + w * traj[0]
    return np.concatenate([blend, traj], axis=0)


__all__ = [
    "MocapClip", "read_clip", "shipped_clips", "clip_path", "frame_to_joint_vector", "from_joint_vector",
    "replay_targets", "JOINT_NAMES", "HINGE_GROUPS",
]
