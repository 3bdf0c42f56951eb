"""Tests of the Barrett WAM ball-on-tray task (r3jax.tasks.wam, paper Sec. 4).

Small and CPU-only: every MJX program is compiled once per module (fixtures),
and native MuJoCo (float64) is the reference the float32 MJX physics is held to.
"""

import copy
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from r3jax.learn.rollout import alive_steps
from r3jax.tasks.base import episode_done
from r3jax.tasks.wam import (
    PHYSICS_STEPS_PER_ACTION,
    PITCH,
    PITCH_OFFSET,
    REST_PENETRATION,
    ROLL,
    STABILISING_GAINS,
    Wam,
    WamState,
    load_model,
    model_path,
)

STEPS = 400  # the paper's 4 s episodes
# Rows of the shared batch of episodes (see `episodes`).
STABLE_NOISY, STABLE, OPEN_LOOP, OPEN_LOOP_2 = range(4)

# Barrett's published table (docs/design.md, D15): mass, COM, inertia.
WAM_LINKS = {
    "link1": (10.7677, (-0.00443, 0.12189, -0.00066),
              (0.13488, 0.11328, 0.09046, -0.00213, -0.00012, 0.00069)),
    "link2": (3.8749, (-0.00237, 0.03106, 0.01542),
              (0.02141, 0.01378, 0.01559, 0.00027, 0.00002, -0.00182)),
    "link3": (1.8023, (-0.03826, 0.20751, 0.00003),
              (0.05911, 0.00325, 0.05927, -0.00250, 0.00001, -0.00002)),
    "link4": (2.1727, (0.00553, 0.00007, 0.11928),
              (0.01067, 0.01059, 0.00282, 0.00005, -0.00136, -0.00011)),
    "link5": (0.3566, (0.00005, 0.02886, 0.00148),
              (3.71e-4, 1.94e-4, 3.82e-4, 0.0, 0.0, -1.6e-5)),
    "link6": (0.4092, (-0.00006, -0.01686, 0.02419),
              (5.49e-4, 2.38e-4, 4.51e-4, 0.0, 0.0, -4.4e-5)),
    "link7": (0.0755, (0.00015, 0.00007, -0.00335),
              (3.9e-5, 3.9e-5, 7.6e-5, 0.0, 0.0, 0.0)),
}  # fmt: skip


@pytest.fixture(scope="module")
def task():
    return Wam()


@pytest.fixture(scope="module")
def params(task):
    return task.default_params()


@pytest.fixture(scope="module")
def batched(task):
    """The batched reset and step, jitted once: every test that resets or steps
    a batch calls these same function objects (a batch of 4 shares one compile
    of the step; a second step program would cost another MJX compile)."""
    reset = jax.jit(jax.vmap(task.reset, (0, None)))
    step = jax.jit(jax.vmap(task.step, (0, 0, None)))
    return reset, step


@pytest.fixture(scope="module")
def resets(batched, params):
    """64 initial states from one compiled batched reset."""
    reset, _ = batched
    return reset(jax.random.split(jax.random.key(0), 64), params)


@pytest.fixture(scope="module")
def episodes(batched, params):
    """One batch of 4 episodes of 400 steps, a = k . s + b + sigma eps.

    Rows: hand-written stabilising gains with sigma = 0.05 noise; the same
    gains without noise; open loop (k = 0, b = the initial angle 0.15) from two
    different keys. Returns the initial states and the per-step records.
    The episode steps the shared batched step (the program
    test_step_shapes_no_nan_and_independent_rows checks) from Python.
    """
    reset, step = batched
    gains = np.zeros((4, 2, 3), np.float32)
    gains[:2] = np.asarray(STABILISING_GAINS, np.float32)
    bias = np.zeros((4, 2), np.float32)
    bias[2:] = np.asarray(params.init_angle, np.float32)
    sigma = np.array([0.05, 0.0, 0.0, 0.0], np.float32)[:, None]
    keys = jax.vmap(jax.random.split)(jax.random.split(jax.random.key(7), 4))
    noise = jax.vmap(lambda key: jax.random.normal(key, (STEPS, 2)))(keys[:, 1])
    noise = np.asarray(noise)
    state = start = reset(keys[:, 0], params)
    records = []
    for n in range(STEPS):
        obs = np.asarray(state.obs)
        action = np.sum(gains * obs, -1) + bias + sigma * noise[:, n]
        state = step(state, action, params)
        records.append(
            (action, state.obs, state.reward, state.on_tray, state.data.qpos)
        )
    records = jax.tree.map(lambda *xs: np.stack(xs, axis=1), *records)
    return jax.tree.map(np.asarray, start), records


def test_model_loads_in_mujoco_and_mjx(task):
    assert model_path().name == "wam_tray.xml" and model_path().is_file()
    model = load_model()
    mx = mjx.put_model(model)
    data = mjx.make_data(mx)
    assert data.qpos.shape == (model.nq,)
    assert isinstance(task.mjx_model, mjx.Model)


def test_model_structure(task):
    model = task.mj_model
    # Two hinges (elbow J4, wrist J5) and the ball's free joint; fixed links
    # are fused into their moving parents.
    assert (model.njnt, model.nq, model.nv, model.nu) == (3, 9, 8, 2)
    types = [model.joint(name).type[0] for name in ("elbow", "wrist", "ball")]
    assert types == [mujoco.mjtJoint.mjJNT_HINGE] * 2 + [mujoco.mjtJoint.mjJNT_FREE]
    assert [model.body(i).name for i in range(model.nbody)] == [
        "world",
        "link4",
        "link5",
        "ball",
    ]
    np.testing.assert_allclose(model.joint("elbow").range, [-0.9, 3.1])
    np.testing.assert_allclose(model.joint("wrist").range, [-4.76, 1.24])
    for name in ("elbow", "wrist"):
        actuator = model.actuator(name)
        # tau = kp (ctrl - q) - kv qdot with kp = 20, kv = 1.
        np.testing.assert_allclose(actuator.gainprm[0], 20.0)
        np.testing.assert_allclose(actuator.biasprm[:3], [0.0, -20.0, -1.0])
        np.testing.assert_allclose(actuator.ctrlrange, model.joint(name).range)
    # One contact pair, no other geom can collide.
    assert model.npair == 1
    assert not model.geom_contype.any() and not model.geom_conaffinity.any()
    np.testing.assert_allclose(model.body_gravcomp, [0.0, 1.0, 1.0, 0.0])
    assert model.opt.timestep == 0.002
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert (model.opt.iterations, model.opt.ls_iterations) == (2, 4)
    np.testing.assert_allclose(model.body("ball").mass, 0.1)
    np.testing.assert_allclose(model.geom("ball").size[0], 0.025)
    np.testing.assert_allclose(model.geom("tray").size, [0.15, 0.15, 0.005])


def test_link_inertia_is_the_published_table():
    spec = mujoco.MjSpec.from_file(str(model_path()))
    spec.compiler.fusestatic = False  # keep every link as its own body
    model = spec.compile()
    for name, (mass, com, inertia) in WAM_LINKS.items():
        body = model.body(name)
        assert model.body_gravcomp[body.id] == 1.0
        np.testing.assert_allclose(body.mass, mass, rtol=1e-9)
        np.testing.assert_allclose(body.ipos, com, atol=1e-9)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, body.iquat)
        rot = rot.reshape(3, 3)
        full = rot @ np.diag(body.inertia) @ rot.T
        ixx, iyy, izz, ixy, ixz, iyz = inertia
        table = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        np.testing.assert_allclose(full, table, atol=1e-9)
    np.testing.assert_allclose(model.body("tray").mass, 0.5)
    assert model.body_gravcomp[model.body("ball").id] == 0.0


def test_tray_pose(task):
    kin = task.kinematics
    # Level at alpha = (0, 0): forearm horizontal, normal 0.8 mrad off vertical
    # (J6 is fixed at its published limit 1.57 instead of pi/2).
    origin, mat, _, _ = kin.tray_pose(np, np.array(PITCH_OFFSET), np.array(0.0))
    np.testing.assert_allclose(origin, [0.3451, 0.0, 1.1499], atol=1e-4)
    np.testing.assert_allclose(np.arccos(mat[2, 2]), np.pi / 2 - 1.57, atol=1e-6)
    # Start pose alpha = (0.15, 0.15): both tray axes rise by ~0.15 rad, so
    # gravity pulls the ball towards -x (pitch) and -y (roll).
    origin, mat, _, _ = kin.tray_pose(np, np.array(0.15 + PITCH_OFFSET), np.array(0.15))
    np.testing.assert_allclose(origin, [0.3350, -0.0136, 1.1932], atol=1e-4)
    np.testing.assert_allclose(np.arcsin(mat[2, :2]), [0.1492, 0.1483], atol=1e-4)
    # Mounted on the ceiling: the arm hangs below the base plate at z = 2 m.
    data = mujoco.MjData(task.mj_model)
    data.qpos[:2] = [0.15 + PITCH_OFFSET, 0.15]
    mujoco.mj_kinematics(task.mj_model, data)
    assert (data.xpos[1:3, 2] < 2.0).all()


def test_kinematics_match_mujoco(task):
    """The closed-form tray-frame state equals MuJoCo's at random states."""
    model = task.mj_model
    kin = task.kinematics
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    site, ball = model.site("tray_centre").id, model.body("ball").id
    for _ in range(5):
        data.qpos[:2] = rng.uniform([0.0, -1.0], [3.0, 1.0])
        data.qpos[2:5] = rng.normal([0.3, 0.0, 1.2], 0.1)
        data.qvel[:] = rng.normal(size=model.nv)
        mujoco.mj_forward(model, data)
        pos, vel = kin.ball_in_tray(np, data.qpos, data.qvel)
        rot, origin = data.site_xmat[site].reshape(3, 3), data.site_xpos[site]
        ball_pos = data.xpos[ball]
        np.testing.assert_allclose(pos, rot.T @ (ball_pos - origin), atol=1e-12)
        ball_vel, site_vel = np.zeros(6), np.zeros(6)
        body, site_type = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE
        mujoco.mj_objectVelocity(model, data, body, ball, ball_vel, 0)
        mujoco.mj_objectVelocity(model, data, site_type, site, site_vel, 0)
        # Velocity of the tray's material point under the ball's centre.
        tray_vel = site_vel[3:] + np.cross(site_vel[:3], ball_pos - origin)
        np.testing.assert_allclose(vel, rot.T @ (ball_vel[3:] - tray_vel), atol=1e-12)


def test_reset_is_the_papers_initial_state(resets):
    state = resets
    obs = np.asarray(state.obs)
    assert obs.shape == (64, 2, 3) and state.reward.shape == (64, 2)
    assert (obs[..., 0] >= 0.045).all() and (obs[..., 0] <= 0.075).all()
    # Independent per axis.
    assert not np.allclose(obs[:, ROLL, 0], obs[:, PITCH, 0])
    np.testing.assert_allclose(obs[..., 1], 0.0, atol=1e-7)
    np.testing.assert_allclose(obs[..., 2], 0.15, atol=1e-6)
    assert np.asarray(state.on_tray).all()
    np.testing.assert_array_equal(np.asarray(state.data.qvel), 0.0)


def test_reset_rests_the_ball_in_contact(task, resets):
    """Reset puts the ball at its equilibrium penetration, so that float32 MJX
    detects the contact from the first step (a just-touching ball can show a
    rounding-size gap and drop)."""
    state = jax.tree.map(lambda x: x[1], resets)  # one of the batched resets
    model = task.mj_model
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(state.data.qpos)
    data.ctrl[:] = np.asarray(state.data.ctrl)
    mujoco.mj_forward(model, data)
    assert data.ncon == 1
    np.testing.assert_allclose(data.contact.dist[0], -REST_PENETRATION, atol=1e-7)
    # Holding the start pose, the penetration stays near its initial value.
    depths = []
    for _ in range(100):
        mujoco.mj_step(model, data)
        depths.append(data.contact.dist[0] if data.ncon else np.nan)
    np.testing.assert_allclose(depths, -REST_PENETRATION, atol=3e-5)
    # MJX's first physics step from reset agrees with native's (a dropped ball
    # would be 9.8 mm/s too fast after 2 ms).
    stepped = jax.jit(lambda data: mjx.step(task.mjx_model, data))(state.data)
    native = mujoco.MjData(model)
    native.qpos[:] = np.asarray(state.data.qpos)
    native.ctrl[:] = np.asarray(state.data.ctrl)
    mujoco.mj_step(model, native)
    ball = task.kinematics.qvel_ball
    np.testing.assert_allclose(
        np.asarray(stepped.qvel[ball : ball + 3]), native.qvel[ball : ball + 3],
        atol=1e-4,
    )  # fmt: skip


def test_mjx_matches_native_mujoco(task, episodes):
    """Same initial state and action sequence: ball within 1 mm for 100 steps."""
    start, (actions, _, _, on_tray, qpos) = episodes
    row = STABLE_NOISY
    assert on_tray[row, :100].all()
    model = task.mj_model
    data = mujoco.MjData(model)
    data.qpos[:] = start.data.qpos[row]
    ball = slice(task.kinematics.qpos_ball, task.kinematics.qpos_ball + 3)
    errors = []
    for n in range(100):
        _, ctrl = task.joint_targets(jnp.asarray(actions[row, n]))
        data.ctrl[:] = np.asarray(ctrl)
        mujoco.mj_step(model, data, nstep=PHYSICS_STEPS_PER_ACTION)
        errors.append(np.linalg.norm(data.qpos[ball] - qpos[row, n, ball]))
    # Measured: 7.6e-7 m; native with the same solver settings is the reference.
    assert max(errors) < 1e-3
    np.testing.assert_allclose(data.qpos[:2], qpos[row, 99, :2], atol=1e-4)


def test_pd_tracks_a_step_in_target(task):
    """A 0.1 rad step of both targets, without payload (the ball's contact off).

    The elbow's loop (inertia 0.170 kg m^2, kp = 20, kd = 1) is underdamped;
    the wrist's (0.0086 kg m^2) is overdamped. Gravity compensation leaves no
    steady-state error.
    """
    model = copy.deepcopy(task.mj_model)
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    data = mujoco.MjData(model)
    start = np.array([0.15 + PITCH_OFFSET, 0.15])
    data.qpos[:2] = start
    data.ctrl[:] = start + 0.1
    mujoco.mj_forward(model, data)
    inertia = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, inertia)
    np.testing.assert_allclose(np.diag(inertia)[:2], [0.170, 0.0086], rtol=0.01)
    angles = np.empty((750, 2))  # 1.5 s
    for n in range(750):
        mujoco.mj_step(model, data)
        angles[n] = data.qpos[:2]
    time = model.opt.timestep * np.arange(1, 751)
    fraction = (angles - start) / 0.1
    # (10-90 % rise time [s], overshoot, settling time into +-5 % [s]), measured.
    expected = [(0.12, 0.41, 0.982), (0.088, 0.003, 0.124)]
    for joint, (rise, overshoot, settle) in enumerate(expected):
        t10 = time[np.argmax(fraction[:, joint] >= 0.1)]
        t90 = time[np.argmax(fraction[:, joint] >= 0.9)]
        np.testing.assert_allclose(t90 - t10, rise, atol=0.005)
        np.testing.assert_allclose(fraction[:, joint].max() - 1, overshoot, atol=0.01)
        outside = np.nonzero(np.abs(fraction[:, joint] - 1) > 0.05)[0]
        np.testing.assert_allclose(time[outside[-1] + 1], settle, atol=0.01)
        assert abs(angles[-100:, joint].mean() - start[joint] - 0.1) < 5e-4


def test_open_loop_ball_leaves_the_tray(episodes, params):
    """Holding the initial tilt, the ball rolls off well within 4 s."""
    _, (_, obs, reward, on_tray, _) = episodes
    alive, completed = alive_steps(~on_tray)
    for row in (OPEN_LOOP, OPEN_LOOP_2):
        assert not on_tray[row, -1] and not completed[row]
        left = int(np.argmin(on_tray[row]))
        # The step that drops the ball is the episode's last decision.
        assert int(np.sum(alive[row])) == left + 1
        assert 50 <= left <= 65  # measured: steps 58 and 57, i.e. after ~0.6 s
        # Off the tray is absorbing: frozen state, constant penalty.
        assert not on_tray[row, left:].any()
        frozen = np.broadcast_to(obs[row, left - 1], obs[row, left:].shape)
        np.testing.assert_array_equal(obs[row, left:], frozen)
        np.testing.assert_array_equal(reward[row, left:], params.off_tray_reward)
        radius = np.hypot(obs[row, left - 1, ROLL, 0], obs[row, left - 1, PITCH, 0])
        assert 0.1 < radius <= params.rim_radius
        # It rolled towards -x, -y first (positive alpha tilts that way).
        assert (obs[row, 20, :, 0] < obs[row, 0, :, 0]).all()


def test_stabilising_feedback_keeps_the_ball_on(episodes):
    _, (_, obs, reward, on_tray, _) = episodes
    for row in (STABLE_NOISY, STABLE):
        assert on_tray[row].all()
        # Measured: at most 0.086 m from the centre.
        assert np.hypot(obs[row, :, ROLL, 0], obs[row, :, PITCH, 0]).max() < 0.1
        assert (reward[row] < 0).all() and (reward[row] > -0.5).all()
    # Without noise the roll axis settles near the centre; pitch keeps an
    # offset of a few cm, where the tray is level under the payload's sag.
    assert abs(obs[STABLE, -1, ROLL, 0]) < 0.005
    assert abs(obs[STABLE, -1, PITCH, 0]) < 0.05


def test_reward_is_the_papers(task, params, episodes):
    _, (actions, obs, reward, on_tray, _) = episodes
    applied, _ = task.joint_targets(jnp.asarray(actions))
    expected = -(obs[..., 0] ** 2) - obs[..., 1] ** 2 - np.asarray(applied) ** 2
    on = on_tray[..., None]
    np.testing.assert_allclose(
        reward[np.broadcast_to(on, reward.shape)],
        expected[np.broadcast_to(on, reward.shape)],
        rtol=1e-5,
    )


def test_step_shapes_no_nan_and_independent_rows(task, params, batched):
    # A batch of 4, the episodes' shape, so that the compiled step is shared.
    keys = jax.random.split(jax.random.key(3), 4)
    # The second is clipped.
    actions = jnp.array([[0.2, 0.1], [-10.0, 10.0], [0.0, -0.3], [0.5, 0.5]])
    reset, step = batched
    starts = reset(keys, params)
    states = step(starts, actions, params)
    assert isinstance(states, WamState)
    assert states.obs.shape == (4, 2, 3) and states.reward.shape == (4, 2)
    assert states.on_tray.shape == (4,) and states.on_tray.dtype == jnp.bool_
    # The task protocol's termination flag (r3jax.tasks.base) is off-the-tray.
    np.testing.assert_array_equal(episode_done(states), ~states.on_tray)
    states = jax.tree.map(np.asarray, states)
    for leaf in jax.tree.leaves(states):
        if np.issubdtype(leaf.dtype, np.floating):
            assert not np.isnan(leaf).any()
    # The rows are independent: the batch reversed gives its rows reversed,
    # bit for bit (the same compiled step; a second, un-vmapped compile would
    # cost 4 s, and test_mjx_matches_native_mujoco holds the batched physics
    # to native MuJoCo).
    flip = lambda tree: jax.tree.map(lambda x: np.asarray(x)[::-1], tree)  # noqa: E731
    flipped = step(flip(starts), actions[::-1], params)
    for a, b in zip(
        jax.tree.leaves(states), jax.tree.leaves(flip(flipped)), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    # Clipping: the second action's targets sit at the ends of the joint ranges.
    ctrl = np.asarray(states.data.ctrl[1])
    model = task.mj_model
    np.testing.assert_allclose(ctrl[model.actuator("elbow").id], 3.1, rtol=1e-6)
    np.testing.assert_allclose(ctrl[model.actuator("wrist").id], -4.76, rtol=1e-6)


def test_task_is_hashable_and_immutable(task):
    assert hash(task) == hash(Wam()) and task == Wam()
    assert Wam(iterations=4) != task
    with pytest.raises(AttributeError):
        task.rest_height = 0.0


def _python(code: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_importing_the_task_changes_neither_the_environment_nor_stdout():
    """Only building a :class:`Wam` sets the XLA flag, and MJX's "Failed to
    import warp" line never reaches stdout (the import is on first use)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    done = _python(
        """
        import os, sys, warnings
        warnings.simplefilter("error")
        import jax, r3jax  # import jax itself sets TF_CPP_MIN_LOG_LEVEL
        environ, stdout = dict(os.environ), sys.stdout
        import r3jax.tasks.wam as wam
        changed = set(os.environ.items()) ^ set(environ.items())
        assert not changed, changed
        assert sys.stdout is stdout and "mujoco.mjx" not in sys.modules
        wam.Wam()
        assert sys.stdout is stdout and "mujoco.mjx" in sys.modules
        from r3jax._xla import CPU_FLAG
        assert os.environ["XLA_FLAGS"] == CPU_FLAG, os.environ["XLA_FLAGS"]
        print("built")
        """,
        env,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout == "built\n"


def test_xla_flag_is_set_before_the_backend_starts():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    done = _python(
        """
        import os, warnings
        warnings.simplefilter("error")
        import jax
        from r3jax._xla import ensure_cpu_flags, CPU_FLAG
        assert ensure_cpu_flags()
        assert CPU_FLAG in os.environ["XLA_FLAGS"]
        jax.numpy.ones(1).block_until_ready()
        """,
        env,
    )
    assert done.returncode == 0, done.stderr
    late = _python(
        """
        import warnings
        import jax
        jax.numpy.ones(1).block_until_ready()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            # The first call warns, the second stays silent.
            from r3jax._xla import ensure_cpu_flags
            assert not ensure_cpu_flags()
            assert not ensure_cpu_flags()
        assert len(caught) == 1, caught
        assert "XLA_FLAGS" in str(caught[0].message)
        """,
        env,
    )
    assert late.returncode == 0, late.stderr
