"""Ball balancing on a tray held by a simulated Barrett WAM (Sec. 4).

The model
---------
``models/wam_tray.xml`` (read through ``importlib.resources`` as package
``r3jax.models``): the 7-DoF WAM from Barrett's published DH and inertia table,
hanging upside down from the ceiling, with a circular tray on its tool plate and
a free ball on the tray. Two joints move; the others are welded at fixed angles
(J1 = J2 = J3 = 0, J6 = 1.57, J7 = 0), which puts the upper arm straight down,
the forearm horizontal at ``alpha_pitch = 0`` and the tray facing up. The XML's
header documents the geometry; the choices in short (each one, and why, in
docs/design.md, D14-D18):

* **Joints.** Pitch is the elbow J4 with ``q4 = alpha_pitch + pi/2`` (the
  paper's footnote: "the angle of elbow alpha_pitch is offset by pi/2"); roll is
  the wrist joint J5, ``q5 = alpha_roll``. J5 turns about the forearm, which is
  horizontal; J7 would turn about the tray's normal (J6 must be near pi/2 for
  the tray to face up) and so could only spin the tray in its own plane.
* **PD loop.** ``<position kp="20" kv="1">``: ``tau = 20 (a - q) - qdot``,
  the stable reading of the paper's PD law, saturated at the published torque
  limits (15 Nm elbow, 5 Nm wrist), with gravity compensation on the arm (not
  the ball). No armature or joint damping (not published). The effective
  inertias at the start pose are 0.170 kg m^2 (elbow) and 0.0086 kg m^2
  (wrist), so the elbow loop is underdamped and the wrist loop overdamped
  (their step responses are in benchmarks/README.md).
* **Tray.** Rim radius ``R = 0.15`` m (not stated in the paper; the initial
  ball lies 0.064-0.106 m from the centre), 10 mm thick, 0.5 kg. Its collision
  geom is a thin box of half-size ``R``: its inscribed circle is the rim.
* **Ball.** Radius 25 mm, 0.1 kg, sliding friction 1 (rolls without slipping
  below 74 deg of tilt), condim 3 (no rolling or torsional friction): the one
  explicit contact pair of the model.
* **Integration.** 2 ms steps (the paper's PD cycle), ``implicitfast`` (the
  PD's velocity gain integrated implicitly), Newton solver with
  ``iterations=2, ls_iterations=4``. One policy step (10 ms) is 5 physics
  steps inside ``lax.scan``.

State, action and reward (per subsystem ``* in (roll, pitch)``, index 0 roll,
1 pitch)
-----------------------------------------------------------------------------
The tray frame (site ``tray_centre``, the tray's centre) has ``x`` along the
forearm, ``y`` along the elbow axis and ``z`` normal to the tray; the pitch
subsystem sees the ball along ``x``, the roll subsystem along ``y``::

    s_* = (x_*, xdot_*, alpha_*)      obs: [2, 3]
    x_*     ball centre minus tray centre, in the tray frame       [m]
    xdot_*  d x_* / dt, the ball's velocity relative to the tray   [m/s]
    alpha_* q5 (roll) or q4 - pi/2 (pitch)                         [rad]

Positive ``alpha_*`` tilts the tray so that gravity accelerates the ball
towards ``-x_*``, the toy plate's sign (Sec. 3.3): positive gains on ``x_*``
and ``xdot_*`` are restoring. The action ``a_*`` is the PD target in the same
coordinates (``q4 = a_pitch + pi/2``), clipped to the joint range when applied;
the reward (Sec. 4) charges the clipped target::

    R_*(s, a, s') = -(x'_*)^2 - (xdot'_*)^2 - a_*^2       reward: [2]

(``state_cost`` and ``action_cost`` in the params weight the terms; the paper's
weights are ones). Both subsystems act in the same episode.

The initial state follows the paper: ``x_* = kappa_*`` with ``kappa_* ~
U[0.045, 0.075]`` independently per axis, ``alpha_* = 0.15`` for both joints,
everything at rest, the ball on the tray's top face at its equilibrium
penetration (``REST_PENETRATION``). The tray then slopes by 0.149 rad along
``x`` and 0.148 rad along ``y``, and the ball starts rolling.

Off the tray
------------
The ball is *off the tray* once its in-plane distance from the centre exceeds
``rim_radius`` or its centre drops below the tray's mid-plane (both tested on
the state after each policy step; a NaN state also counts as off). Off is
absorbing: ``on_tray`` latches to False, the state reports ``done`` (the
task protocol's termination, :mod:`r3jax.tasks.base`), ``obs`` stays frozen
at the last on-tray value, and each remaining step pays ``off_tray_reward``
(default -1, in each subsystem) instead of the quadratic reward. The learning
loop masks the steps after termination out of the regression and the
likelihoods; the return still counts their -1. -1 is more than the
quadratic cost of any state a ball leaving the rim at up to 0.97 m/s with
``|a| <= 0.2`` can have (0.0225 + 0.94 + 0.04), so leaving early never pays.
The physics keeps running (the ball falls freely; no geom but the tray
collides), so shapes stay static under ``jit`` and ``vmap``.

Measured accuracy against native MuJoCo, the PD loops' step responses, the
solver sweep behind the settings above and the throughput are in
benchmarks/README.md.
"""

from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from r3jax._xla import ensure_cpu_flags
from r3jax.core.domains import NON_NEGATIVE, POSITIVE, Interval, check_fields
from r3jax.tasks.mjx_import import load_mjx
from r3jax.tasks.wam_kinematics import PITCH_OFFSET, TrayKinematics

if TYPE_CHECKING:
    from mujoco import mjx

__all__ = ["PITCH_OFFSET", "TrayKinematics", "Wam", "WamParams", "WamState"]

ROLL, PITCH = 0, 1  # subsystem indices
PHYSICS_STEPS_PER_ACTION = 5  # 10 ms control cycle / 2 ms PD cycle
MODEL_FILE = "wam_tray.xml"
# The ball's equilibrium penetration into the tray under MuJoCo's default soft
# contact (solref 0.02 s, solimp 0.9-0.95): contact.dist settles at -0.374 mm.
# Starting there, instead of just touching, keeps float32 MJX from seeing a gap
# of rounding size and dropping the ball for its first step.
REST_PENETRATION = 3.7e-4  # [m]
# A hand-tuned linear feedback a_* = k_* . s_* (rows roll, pitch; columns x,
# xdot, alpha) that keeps the ball on the tray for the paper's 4 s episodes.
# The pitch loop tolerates little xdot gain: the elbow's PD loop is underdamped.
STABILISING_GAINS = ((0.6, 0.4, 0.0), (1.0, 0.2, 0.0))


def model_path() -> Path:
    """Path of ``wam_tray.xml``: the installed ``r3jax.models``, else the repo."""
    try:
        path = resources.files("r3jax.models") / MODEL_FILE
        if path.is_file():
            return Path(str(path))
    except ModuleNotFoundError:
        pass
    return Path(__file__).resolve().parents[2] / "models" / MODEL_FILE


def load_model() -> mujoco.MjModel:
    """The compiled native model, exactly as the task simulates it."""
    return mujoco.MjModel.from_xml_path(str(model_path()))


class WamParams(NamedTuple):
    """Task numbers (traced). The physics itself lives in the MJCF."""

    init_low: float | jax.Array = 0.045  # kappa_* ~ U[init_low, init_high] [m]
    init_high: float | jax.Array = 0.075
    init_angle: tuple | jax.Array = (0.15, 0.15)  # alpha_* at reset (roll, pitch)
    rim_radius: float | jax.Array = 0.15  # off the tray beyond this [m]
    state_cost: tuple | jax.Array = (1.0, 1.0)  # weights of x'^2, xdot'^2
    action_cost: float | jax.Array = 1.0  # weight of a^2
    off_tray_reward: float | jax.Array = -1.0  # per subsystem, per step off


#: What the fields of :class:`WamParams` may hold (:meth:`Wam.validate_params`;
#: ``init_angle`` must also lie in the joints' ranges, which the model sets).
WAM_DOMAINS = {
    "rim_radius": POSITIVE,
    "state_cost": NON_NEGATIVE,
    "action_cost": NON_NEGATIVE,
}
#: kappa's range: a lower bound above the upper one would start every ball
#: at the lower bound.
WAM_ORDERED = (("init_low", "init_high"),)


class WamState(NamedTuple):
    obs: jax.Array  # [2, 3]: (x, xdot, alpha) of roll (row 0) and pitch (row 1)
    reward: jax.Array  # [2]: reward of the transition into this state
    on_tray: jax.Array  # []: bool, False once the ball has left the tray
    data: "mjx.Data"  # the full physics state

    @property
    def done(self) -> jax.Array:
        """The task protocol's termination flag: the ball has left the tray."""
        return ~self.on_tray


class Wam:
    """The two-subsystem arm task (``A = 2``: roll, pitch; ``d = 3``).

    Args:
        **option: overrides of ``mjModel.opt`` fields, e.g. ``iterations=1``,
            ``tolerance=1e-8`` or ``integrator=mujoco.mjtIntegrator.mjINT_EULER``
            (for benchmarks; without them the task is the MJCF's, which the tests
            check). They apply to both ``mj_model`` and the MJX model.

    Building one puts ``--xla_cpu_use_fusion_emitters=false`` into
    ``XLA_FLAGS`` (:func:`r3jax._xla.ensure_cpu_flags`), which takes effect
    if JAX's backend has not started yet; importing this module does not.
    """

    num_subsystems = 2
    subsystem_names = ("roll", "pitch")
    obs_dim = 3

    def __init__(self, **option):
        # Before put_model below starts JAX's backend, which reads XLA_FLAGS
        # once: MJX needs the flag on the CPU (r3jax._xla). Too late, it warns.
        ensure_cpu_flags()
        mjx = load_mjx()
        model = load_model()
        for name, value in option.items():
            if not hasattr(model.opt, name):
                raise TypeError(f"mjOption has no field {name!r}")
            setattr(model.opt, name, value)
        kin = TrayKinematics(model)
        elbow_act, wrist_act = model.actuator("elbow").id, model.actuator("wrist").id
        # Subsystem order (roll, pitch) -> actuator order of the model.
        ctrl_order = np.zeros(2, dtype=int)
        ctrl_order[[wrist_act, elbow_act]] = [ROLL, PITCH]
        offset = np.array([0.0, PITCH_OFFSET])
        ctrl_range = model.actuator_ctrlrange[[wrist_act, elbow_act]]
        ball_geom, tray_geom = model.geom("ball"), model.geom("tray")
        fields = dict(
            _key=tuple(sorted((k, float(v)) for k, v in option.items())),
            mj_model=model,  # the native model the MJX one is built from; read only
            kinematics=kin,
            _mx=mjx.put_model(model),
            ctrl_order=ctrl_order,  # [2]: subsystem index of each actuator
            joint_offset=offset,  # [2]: joint angle at alpha_* = 0
            action_low=ctrl_range[:, 0] - offset,  # [2], subsystem coordinates
            action_high=ctrl_range[:, 1] - offset,
            # Ball centre above the tray's mid-plane when it rests on the top face.
            rest_height=float(tray_geom.size[2] + ball_geom.size[0] - REST_PENETRATION),
        )
        for name, value in fields.items():
            object.__setattr__(self, name, value)

    def __setattr__(self, name, value):
        raise AttributeError("Wam is immutable")

    def __hash__(self):
        return hash((type(self), self._key))

    def __eq__(self, other):
        return type(self) is type(other) and self._key == other._key

    def __repr__(self):
        option = ", ".join(f"{k}={v:g}" for k, v in self._key)
        return f"Wam({option})"

    @property
    def mjx_model(self) -> "mjx.Model":
        return self._mx

    def default_params(self) -> WamParams:
        # Field by field: a tuple default is one array, not a pytree of scalars.
        return WamParams(*(jnp.asarray(value) for value in WamParams()))

    def validate_params(self, params: WamParams) -> None:
        """Raise ``ValueError`` naming the first field of concrete ``params``
        outside its domain: :data:`WAM_DOMAINS`, :data:`WAM_ORDERED`, and an
        ``init_angle`` inside the joint ranges (``reset`` would clip it, and
        the episode would start elsewhere than asked)."""
        joint_range = Interval(tuple(self.action_low), tuple(self.action_high))
        check_fields(params, {**WAM_DOMAINS, "init_angle": joint_range}, WAM_ORDERED)

    def joint_targets(self, action: jax.Array, xp=jnp) -> tuple:
        """Clip ``action: [..., 2]`` (roll, pitch) and map it to ``ctrl``.

        Returns ``(applied, ctrl)``: the clipped action in subsystem coordinates
        and the actuator targets in joint coordinates, both ``[..., 2]``.
        ``xp`` is the array module (``numpy`` for a native MuJoCo loop).
        """
        applied = xp.clip(action, self.action_low, self.action_high)
        return applied, (applied + self.joint_offset)[..., self.ctrl_order]

    def reset(self, key: jax.Array, params: WamParams) -> WamState:
        """Draw ``s_1``: ``s_* = (kappa_*, 0, alpha_init_*)``, everything at rest.

        Args:
            key: PRNG key for ``kappa: [2]`` (roll, pitch).
            params: ``WamParams``.

        Returns:
            ``WamState`` with ``obs: [2, 3]``, ``reward = 0: [2]``,
            ``on_tray = True`` and the joints held at the initial angles.
        """
        kin = self.kinematics
        init_angle = jnp.asarray(params.init_angle)
        kappa = jax.random.uniform(
            key, (2,), init_angle.dtype, params.init_low, params.init_high
        )
        applied, ctrl = self.joint_targets(init_angle)
        q_wrist, q_elbow = applied[ROLL], applied[PITCH] + PITCH_OFFSET
        data = load_mjx().make_data(self._mx)
        tray_pos, tray_mat, _, _ = kin.tray_pose(jnp, q_elbow, q_wrist)
        # Tray-frame x is the pitch axis, y the roll axis.
        local = jnp.stack([kappa[PITCH], kappa[ROLL], self.rest_height])
        ball_pos = tray_pos + tray_mat @ local
        qpos = (
            data.qpos.at[kin.qpos_elbow]
            .set(q_elbow)
            .at[kin.qpos_wrist]
            .set(q_wrist)
            .at[kin.qpos_ball : kin.qpos_ball + 3]
            .set(ball_pos)
        )
        data = data.replace(qpos=qpos, ctrl=ctrl)
        obs, _ = kin.observe(jnp, data.qpos, data.qvel)
        return WamState(
            obs=obs,
            reward=jnp.zeros((2,), obs.dtype),
            on_tray=jnp.array(True),
            data=data,
        )

    def step(self, state: WamState, action: jax.Array, params: WamParams) -> WamState:
        """Hold the PD targets for one 10 ms policy step (5 physics steps).

        Args:
            state: the current ``WamState``.
            action: ``[2]`` targets ``(a_roll, a_pitch)`` in subsystem
                coordinates, as sampled; clipped to the joint ranges here.
            params: ``WamParams``.

        Returns:
            The next ``WamState``: ``obs: [2, 3]`` and ``reward: [2]`` as in the
            module docstring (frozen obs and ``off_tray_reward`` once the ball
            has left the tray).
        """
        applied, ctrl = self.joint_targets(action)
        mjx = load_mjx()

        def physics_step(data, _):
            return mjx.step(self._mx, data), None

        data, _ = jax.lax.scan(
            physics_step,
            state.data.replace(ctrl=ctrl),
            None,
            length=PHYSICS_STEPS_PER_ACTION,
        )
        obs, height = self.kinematics.observe(jnp, data.qpos, data.qvel)
        radius = jnp.hypot(obs[ROLL, 0], obs[PITCH, 0])
        # Written so that a NaN state also counts as off the tray.
        on_tray = state.on_tray & (radius <= params.rim_radius) & (height >= 0.0)
        state_cost = jnp.asarray(params.state_cost)
        quadratic = (
            -(state_cost[0] * obs[:, 0] ** 2 + state_cost[1] * obs[:, 1] ** 2)
            - params.action_cost * applied**2
        )
        reward = jnp.where(on_tray, quadratic, params.off_tray_reward)
        return WamState(
            obs=jnp.where(on_tray, obs, state.obs),
            reward=reward.astype(obs.dtype),
            on_tray=on_tray,
            data=data,
        )
