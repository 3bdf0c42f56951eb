"""The tray's and the ball's pose and velocity on the simulated WAM, in closed
form from the joints' positions and velocities (:class:`TrayKinematics`),
shared by the MJX task (:mod:`r3jax.tasks.wam`) and the native MuJoCo
baseline."""

import mujoco
import numpy as np

PITCH_OFFSET = np.pi / 2  # q4 = alpha_pitch + pi/2


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


class TrayKinematics:
    """Closed-form pose and velocity of the tray and the ball from ``qpos, qvel``.

    After ``mj_step`` the derived fields of the data (``xpos``, ``cvel``, ...)
    belong to the state *before* the last integration, 2 ms stale. The tray sits
    at the end of a chain of two hinges, so its exact pose at the current state
    is cheap to recompute: with ``Rot(u, q)`` the rotation by ``q`` about the unit
    axis ``u`` (Rodrigues), MuJoCo's hinge kinematics for a body with rest pose
    ``(p, R)`` in its parent ``(o', R')`` and joint anchor ``j`` is

        R_body = R' R Rot(u, q),   o_body = o' + R' p + R' R j - R_body j,

    and the tray material point at world position ``p`` moves with

        v_tray(p) = q4dot a4 x (p - c4) + q5dot a5 x (p - c5)

    (``a_i, c_i``: world axis and anchor of joint i). The ball's state in the
    tray frame ``(o_s, R_s)`` is ``R_s^T (p_ball - o_s)`` and
    ``R_s^T (v_ball - v_tray(p_ball))``, the time derivative of the former.

    Every method takes an array module ``xp`` (``numpy`` or ``jax.numpy``) so the
    native MuJoCo baseline and the MJX task observe through the same code.
    Leading batch axes are allowed: ``qpos: [..., nq]``, ``qvel: [..., nv]``.
    """

    def __init__(self, model: mujoco.MjModel):
        elbow, wrist = model.joint("elbow"), model.joint("wrist")
        ball = model.joint("ball")
        site = model.site("tray_centre")
        forearm, hand = int(elbow.bodyid[0]), int(wrist.bodyid[0])
        # The formulas assume world -> forearm (elbow) -> hand (wrist, tray).
        if model.body_parentid[forearm] != 0 or model.body_parentid[hand] != forearm:
            raise ValueError("expected world -> elbow body -> wrist body")
        if int(site.bodyid[0]) != hand:
            raise ValueError("the tray_centre site must sit on the wrist body")
        for joint in (elbow, wrist):
            if joint.type[0] != mujoco.mjtJoint.mjJNT_HINGE or joint.qpos0[0] != 0:
                raise ValueError(f"joint {joint.name} must be a hinge with qpos0 = 0")
        self.qpos_elbow, self.qpos_wrist = int(elbow.qposadr[0]), int(wrist.qposadr[0])
        self.qvel_elbow, self.qvel_wrist = int(elbow.dofadr[0]), int(wrist.dofadr[0])
        self.qpos_ball, self.qvel_ball = int(ball.qposadr[0]), int(ball.dofadr[0])
        self.forearm_pos = model.body_pos[forearm].copy()
        self.forearm_mat = _quat_to_mat(model.body_quat[forearm])
        self.hand_pos = model.body_pos[hand].copy()
        self.hand_mat = _quat_to_mat(model.body_quat[hand])
        self.elbow_anchor = elbow.pos.copy()
        self.elbow_axis_skew = _skew(elbow.axis)
        self.wrist_anchor = wrist.pos.copy()
        self.wrist_axis = wrist.axis.copy()
        self.wrist_axis_skew = _skew(wrist.axis)
        self.site_pos = site.pos.copy()
        self.site_mat = _quat_to_mat(site.quat)
        # The forearm's parent is the world, so the elbow's axis and anchor are
        # fixed in space.
        self.elbow_axis_world = self.forearm_mat @ elbow.axis
        self.elbow_anchor_world = self.forearm_pos + self.forearm_mat @ elbow.pos

    @staticmethod
    def _rotation(xp, axis_skew: np.ndarray, angle):
        """Rodrigues: ``I + sin(q) K + (1 - cos(q)) K^2``; ``angle: [...]``."""
        s = xp.sin(angle)[..., None, None]
        c = (1.0 - xp.cos(angle))[..., None, None]
        return np.eye(3) + s * axis_skew + c * (axis_skew @ axis_skew)

    def tray_pose(self, xp, q_elbow, q_wrist):
        """World pose of the tray frame and of the wrist's axis.

        Args:
            q_elbow, q_wrist: ``[...]`` joint angles [rad].

        Returns:
            ``(origin [..., 3], mat [..., 3, 3], wrist_axis [..., 3],
            wrist_anchor [..., 3])``; ``mat``'s columns are the tray's x, y, z.
        """
        mv = lambda mat, vec: xp.einsum("...ij,...j->...i", mat, vec)  # noqa: E731
        forearm_mat = self.forearm_mat @ self._rotation(
            xp, self.elbow_axis_skew, q_elbow
        )
        forearm_pos = self.elbow_anchor_world - mv(forearm_mat, self.elbow_anchor)
        hand_rest_mat = forearm_mat @ self.hand_mat
        wrist_anchor = (
            forearm_pos
            + mv(forearm_mat, self.hand_pos)
            + mv(hand_rest_mat, self.wrist_anchor)
        )
        hand_mat = hand_rest_mat @ self._rotation(xp, self.wrist_axis_skew, q_wrist)
        hand_pos = wrist_anchor - mv(hand_mat, self.wrist_anchor)
        tray_mat = hand_mat @ self.site_mat
        tray_pos = hand_pos + mv(hand_mat, self.site_pos)
        wrist_axis = mv(hand_rest_mat, self.wrist_axis)
        return tray_pos, tray_mat, wrist_axis, wrist_anchor

    def ball_in_tray(self, xp, qpos, qvel):
        """Ball position and velocity relative to the tray, in the tray frame.

        Args:
            qpos: ``[..., nq]``; qvel: ``[..., nv]``.

        Returns:
            ``(position [..., 3], velocity [..., 3])`` [m, m/s], components
            (x, y, z) of the tray frame (x: pitch axis, y: roll axis, z: normal).
        """
        q_elbow, q_wrist = qpos[..., self.qpos_elbow], qpos[..., self.qpos_wrist]
        tray_pos, tray_mat, wrist_axis, wrist_anchor = self.tray_pose(
            xp, q_elbow, q_wrist
        )
        ball_pos = qpos[..., self.qpos_ball : self.qpos_ball + 3]
        # A free joint's linear velocity is the body origin's, in world axes.
        ball_vel = qvel[..., self.qvel_ball : self.qvel_ball + 3]
        tray_vel = qvel[..., self.qvel_elbow, None] * xp.cross(
            self.elbow_axis_world, ball_pos - self.elbow_anchor_world
        ) + qvel[..., self.qvel_wrist, None] * xp.cross(
            wrist_axis, ball_pos - wrist_anchor
        )
        to_tray = lambda vec: xp.einsum("...ji,...j->...i", tray_mat, vec)  # noqa: E731
        return to_tray(ball_pos - tray_pos), to_tray(ball_vel - tray_vel)

    def observe(self, xp, qpos, qvel):
        """The paper's subsystem states and the ball's height above the tray.

        Returns:
            ``obs [..., 2, 3]`` (rows roll, pitch; columns x, xdot, alpha) and
            ``height [...]``, the ball centre's distance from the tray's
            mid-plane along its normal [m].
        """
        pos, vel = self.ball_in_tray(xp, qpos, qvel)
        roll = xp.stack([pos[..., 1], vel[..., 1], qpos[..., self.qpos_wrist]], -1)
        pitch_angle = qpos[..., self.qpos_elbow] - PITCH_OFFSET
        pitch = xp.stack([pos[..., 0], vel[..., 0], pitch_angle], -1)
        return xp.stack([roll, pitch], -2), pos[..., 2]
