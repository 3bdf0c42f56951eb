"""Throughput of closed-loop Barrett WAM rollouts: MJX versus native MuJoCo.

Both sides run the task of ``r3jax.tasks.wam`` on the same compiled model from
the same initial states (``Wam.reset``) with the same closed-loop linear
Gaussian policy per subsystem,

    a_* = k_* . s_* + sigma * eps,   eps ~ N(0, 1),

(``k`` = ``STABILISING_GAINS``, ``sigma = 0.05``), observing through the same
``TrayKinematics`` code and holding each action for 5 physics steps of 2 ms.

* **MJX**: ``jit(vmap(episode))`` over the batch, each episode one ``lax.scan``
  of ``Wam.step`` (itself a ``lax.scan`` of 5 ``mjx.step``), float32. Timed on
  one CPU device and, where the batch splits evenly, sharded over two CPU
  devices (``jax_num_cpu_devices = 2``), one per core.
* **Native**: float64 MuJoCo with 2 threads, two ways; the faster one is the
  baseline. ``rollout``: ``mujoco.rollout.Rollout(nthread=2)`` advances the
  whole batch by one policy step (5 physics steps, open loop within it), then
  NumPy computes every observation and action at once, vectorised over the
  batch. ``threads``: two Python threads each call ``mj_step(nstep=5)`` on
  half of the batch, the main thread computes the policy vectorised in
  between; Python's GIL and the per-environment calls make it the slower
  of the two here.

``--sweep`` instead times MJX alone under the alternative solver settings of
``SWEEP`` at the last batch size. Every MJX row also reports the largest gap
in ball position over the first 100 policy steps of one episode between MJX
and a converged native replay of the same actions (Newton, 100 iterations,
tolerance 1e-12, float64): the accuracy the speed is bought with.

Prints a table and, as the last line, one JSON object with the figures.
Run: ``python benchmarks/arm_rollout.py`` (2 min on 2 cores) or
``python benchmarks/arm_rollout.py --sweep --steps 200`` (2.5 min).
"""

import argparse
import copy
import json
import os
import threading
import time

import r3jax

# The CPU settings of ``r3jax run`` (MJX's flag among them), before JAX starts.
r3jax.configure_cpu()

import jax  # noqa: E402  (the device count precedes JAX's backend)

jax.config.update("jax_num_cpu_devices", 2)

import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import AxisType, NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402
from mujoco import rollout  # noqa: E402

from r3jax.tasks.wam import (  # noqa: E402
    PHYSICS_STEPS_PER_ACTION,
    PITCH,
    ROLL,
    STABILISING_GAINS,
    Wam,
)

SIGMA = 0.05


def mjx_episodes(task: Wam, params, steps: int):
    """Jitted ``keys: [B] -> (on_tray [B], return [B, 2], action [B, T, 2],
    ball [B, T, 3])`` for B episodes of T = ``steps`` policy steps.

    The per-step actions and ball positions (1.2 MB at B = 150) let the native
    side replay an episode; producing them costs nothing measurable.
    """
    gains = jnp.asarray(STABILISING_GAINS)
    ball = slice(task.kinematics.qpos_ball, task.kinematics.qpos_ball + 3)

    def episode(key):
        key_reset, key_noise = jax.random.split(key)
        noise = jax.random.normal(key_noise, (steps, 2))

        def policy_step(state, eps):
            action = jnp.sum(gains * state.obs, -1) + SIGMA * eps
            state = task.step(state, action, params)
            return state, (state.reward, action, state.data.qpos[ball])

        state, (rewards, actions, balls) = jax.lax.scan(
            policy_step, task.reset(key_reset, params), noise
        )
        return state.on_tray, rewards.sum(0), actions, balls

    return jax.jit(jax.vmap(episode))


def replay_error(task: Wam, qpos0, actions, balls, steps: int = 100) -> float:
    """Max ball-position gap [m] between an MJX episode and a converged native
    replay of its actions (Newton, 100 iterations, tolerance 1e-12, float64)."""
    model = copy.deepcopy(task.mj_model)
    model.opt.iterations, model.opt.ls_iterations = 100, 50
    model.opt.tolerance = 1e-12
    data = mujoco.MjData(model)
    data.qpos[:] = qpos0
    ball = slice(task.kinematics.qpos_ball, task.kinematics.qpos_ball + 3)
    gap = 0.0
    for n in range(steps):
        data.ctrl[:] = task.joint_targets(np.asarray(actions[n], np.float64), xp=np)[1]
        mujoco.mj_step(model, data, nstep=PHYSICS_STEPS_PER_ACTION)
        gap = max(gap, float(np.linalg.norm(data.qpos[ball] - balls[n])))
    return gap


def best_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


class NativePolicy:
    """The same observation, off-tray test and policy as the MJX side, in NumPy."""

    def __init__(self, task: Wam, params, batch: int, seed: int):
        self.task = task
        self.gains = np.asarray(STABILISING_GAINS)
        self.rim = float(params.rim_radius)
        self.rng = np.random.default_rng(seed)
        self.on_tray = np.ones(batch, bool)

    def __call__(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """``qpos: [B, nq], qvel: [B, nv] -> ctrl [B, nu]``."""
        obs, height = self.task.kinematics.observe(np, qpos, qvel)
        radius = np.hypot(obs[:, ROLL, 0], obs[:, PITCH, 0])
        self.on_tray &= (radius <= self.rim) & (height >= 0.0)
        noise = self.rng.standard_normal((len(qpos), 2))
        action = np.sum(self.gains * obs, -1) + SIGMA * noise
        return self.task.joint_targets(action, xp=np)[1]


def native_rollout(task, params, qpos0, steps, nthread=2):
    """Closed loop through ``mujoco.rollout``, one policy step per call."""
    model = task.mj_model
    batch = len(qpos0)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = mujoco.MjData(model)
    states = np.zeros((batch, mujoco.mj_stateSize(model, spec)))
    for i, qpos in enumerate(qpos0):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = qpos
        mujoco.mj_getState(model, data, states[i], spec)
    # FULLPHYSICS starts with time, qpos, qvel.
    qpos_slice = slice(1, 1 + model.nq)
    qvel_slice = slice(1 + model.nq, 1 + model.nq + model.nv)
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    policy = NativePolicy(task, params, batch, seed=0)
    out = np.zeros((batch, PHYSICS_STEPS_PER_ACTION, states.shape[1]))
    control = np.zeros((batch, PHYSICS_STEPS_PER_ACTION, model.nu))
    models = [model] * batch  # skip_checks wants every input at full size
    with rollout.Rollout(nthread=nthread) as runner:
        for _ in range(steps):
            control[:] = policy(states[:, qpos_slice], states[:, qvel_slice])[
                :, None, :
            ]
            runner.rollout(
                models,
                datas,
                states,
                control,
                nstep=PHYSICS_STEPS_PER_ACTION,
                state=out,
                skip_checks=True,
            )
            states = np.ascontiguousarray(out[:, -1])
    return policy.on_tray


def native_threads(task, params, qpos0, steps, nthread=2):
    """Closed loop with ``mj_step`` on ``nthread`` Python threads."""
    model = task.mj_model
    batch = len(qpos0)
    datas = [mujoco.MjData(model) for _ in range(batch)]
    for data, qpos in zip(datas, qpos0, strict=True):
        data.qpos[:] = qpos
    policy = NativePolicy(task, params, batch, seed=0)
    qpos, qvel = np.array(qpos0), np.zeros((batch, model.nv))
    shards = np.array_split(np.arange(batch), nthread)
    start_step = threading.Barrier(nthread + 1)
    done_step = threading.Barrier(nthread + 1)

    def worker(indices):
        for _ in range(steps):
            start_step.wait()
            for i in indices:
                mujoco.mj_step(model, datas[i], nstep=PHYSICS_STEPS_PER_ACTION)
            done_step.wait()

    workers = [threading.Thread(target=worker, args=(s,)) for s in shards]
    for thread in workers:
        thread.start()
    for _ in range(steps):
        ctrl = policy(qpos, qvel)
        for data, c in zip(datas, ctrl, strict=True):
            data.ctrl[:] = c
        start_step.wait()
        done_step.wait()
        for i, data in enumerate(datas):
            qpos[i], qvel[i] = data.qpos, data.qvel
    for thread in workers:
        thread.join()
    return policy.on_tray


def initial_qpos(task, params, keys) -> np.ndarray:
    """``qpos [B, nq]`` of ``Wam.reset`` for the reset keys the episodes use."""
    key_resets = jax.vmap(lambda k: jax.random.split(k)[0])(keys)
    states = jax.jit(jax.vmap(task.reset, (0, None)))(key_resets, params)
    return np.asarray(states.data.qpos, np.float64)


def time_mjx(episodes, keys, repeats: int) -> tuple[float, float, tuple]:
    """(compile + first run [s], best run [s], outputs of the first run)."""
    start = time.perf_counter()
    outputs = jax.tree.map(np.asarray, jax.block_until_ready(episodes(keys)))
    compile_s = time.perf_counter() - start
    best = best_time(lambda: jax.block_until_ready(episodes(keys)), repeats)
    return compile_s, best, outputs


def compare(args, option: dict) -> list[dict]:
    """MJX versus native at every batch size of ``args.batch``."""
    task = Wam(**option)
    params = task.default_params()
    episodes = mjx_episodes(task, params, args.steps)
    mesh = jax.make_mesh((2,), ("batch",), axis_types=(AxisType.Auto,))
    rows = []
    for batch in args.batch:
        keys = jax.random.split(jax.random.key(batch), batch)
        physics_steps = batch * args.steps * PHYSICS_STEPS_PER_ACTION
        qpos0 = initial_qpos(task, params, keys)
        compile_s, seconds, (on_tray, _, actions, balls) = time_mjx(
            episodes, keys, args.repeats
        )
        row = {
            "batch": batch,
            "mjx_compile_s": round(compile_s, 1),
            "mjx_steps_per_s": round(physics_steps / seconds),
            "mjx_on_tray": float(np.mean(on_tray)),
            "mjx_vs_native_ball_gap_m": replay_error(
                task, qpos0[0], actions[0], balls[0]
            ),
        }
        if batch % 2 == 0:
            sharded = jax.device_put(keys, NamedSharding(mesh, P("batch")))
            _, seconds, _ = time_mjx(episodes, sharded, args.repeats)
            row["mjx_2dev_steps_per_s"] = round(physics_steps / seconds)
        for name, run in (("rollout", native_rollout), ("threads", native_threads)):
            on_tray = None

            def once(run=run, qpos0=qpos0):
                nonlocal on_tray
                on_tray = run(task, params, qpos0, args.steps)

            seconds = best_time(once, args.repeats)
            row[f"native_{name}_steps_per_s"] = round(physics_steps / seconds)
            row[f"native_{name}_on_tray"] = float(np.mean(on_tray))
        mjx_best = max(row["mjx_steps_per_s"], row.get("mjx_2dev_steps_per_s", 0))
        native_best = max(
            row["native_rollout_steps_per_s"], row["native_threads_steps_per_s"]
        )
        row["ratio_mjx_over_native"] = round(mjx_best / native_best, 3)
        rows.append(row)
        print(f"batch {batch} done", flush=True)

    print(
        f"{'batch':>5} {'mjx 1dev':>10} {'mjx 2dev':>10} {'native':>10} "
        f"{'native':>10} {'mjx/':>6} {'compile':>8} {'on tray':>11} {'ball gap':>9}"
    )
    print(
        f"{'':>5} {'steps/s':>10} {'steps/s':>10} {'rollout':>10} "
        f"{'threads':>10} {'native':>6} {'s':>8} {'mjx/native':>11} {'100 st, m':>9}"
    )
    for row in rows:
        two = row.get("mjx_2dev_steps_per_s")
        two = "-" if two is None else f"{two:,}"
        print(
            f"{row['batch']:>5} {row['mjx_steps_per_s']:>10,} {two:>10} "
            f"{row['native_rollout_steps_per_s']:>10,} "
            f"{row['native_threads_steps_per_s']:>10,} "
            f"{row['ratio_mjx_over_native']:>6.2f} {row['mjx_compile_s']:>8} "
            f"{row['mjx_on_tray']:>5.2f}/{row['native_rollout_on_tray']:<5.2f} "
            f"{row['mjx_vs_native_ball_gap_m']:>9.1e}"
        )
    return rows


# Solver settings tried to narrow the MJX gap; the first is the MJCF's.
SWEEP = (
    {},
    {"tolerance": 1e-6},  # coarser than MuJoCo's default 1e-8
    {"iterations": 1},
    {"iterations": 1, "ls_iterations": 8},
    {"ls_iterations": 2},
    {"integrator": int(mujoco.mjtIntegrator.mjINT_EULER)},
    {"cone": int(mujoco.mjtCone.mjCONE_ELLIPTIC)},
    {"solver": int(mujoco.mjtSolver.mjSOL_CG), "iterations": 4},
)


def sweep(args) -> list[dict]:
    """MJX throughput and accuracy of each ``SWEEP`` setting at one batch size."""
    batch = args.batch[-1]
    keys = jax.random.split(jax.random.key(batch), batch)
    physics_steps = batch * args.steps * PHYSICS_STEPS_PER_ACTION
    rows = []
    for option in SWEEP:
        task = Wam(**option)
        params = task.default_params()
        qpos0 = initial_qpos(task, params, keys)
        episodes = mjx_episodes(task, params, args.steps)
        compile_s, seconds, (on_tray, _, actions, balls) = time_mjx(
            episodes, keys, args.repeats
        )
        rows.append(
            {
                "option": repr(task),
                "batch": batch,
                "mjx_steps_per_s": round(physics_steps / seconds),
                "mjx_compile_s": round(compile_s, 1),
                "mjx_on_tray": float(np.mean(on_tray)),
                "mjx_vs_native_ball_gap_m": replay_error(
                    task, qpos0[0], actions[0], balls[0]
                ),
            }
        )
        print(f"{rows[-1]['option']} done", flush=True)
    base = rows[0]["mjx_steps_per_s"]
    print(f"{'setting (batch ' + str(batch) + ')':<40} {'steps/s':>9} {'x MJCF':>7} "
          f"{'gap, m':>8}")  # fmt: skip
    for row in rows:
        print(
            f"{row['option']:<40} {row['mjx_steps_per_s']:>9,} "
            f"{row['mjx_steps_per_s'] / base:>7.2f} "
            f"{row['mjx_vs_native_ball_gap_m']:>8.1e}"
        )
    return rows


def parse_option(items: list[str]) -> dict:
    option = {}
    for item in items:
        name, _, value = item.partition("=")
        option[name] = float(value) if "." in value or "e" in value else int(value)
    return option


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 16, 64, 150])
    parser.add_argument("--steps", type=int, default=400, help="policy steps")
    parser.add_argument("--repeats", type=int, default=3, help="best of")
    parser.add_argument(
        "--option", nargs="*", default=[], metavar="NAME=VALUE",
        help="mjOption overrides, e.g. iterations=1 tolerance=1e-8",
    )  # fmt: skip
    parser.add_argument(
        "--sweep", action="store_true",
        help="time the SWEEP solver settings at the last batch size, MJX only",
    )  # fmt: skip
    args = parser.parse_args()

    option = parse_option(args.option)
    rows = sweep(args) if args.sweep else compare(args, option)
    model = Wam(**option).mj_model
    summary = {
        "benchmark": "arm_rollout",
        "mode": "sweep" if args.sweep else "compare",
        "device": f"cpu x{os.cpu_count()}",
        "policy_steps": args.steps,
        "physics_steps_per_policy_step": PHYSICS_STEPS_PER_ACTION,
        "solver": {
            "iterations": int(model.opt.iterations),
            "ls_iterations": int(model.opt.ls_iterations),
            "tolerance": float(model.opt.tolerance),
        },
        "rows": rows,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
