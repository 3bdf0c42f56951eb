"""Pictures of the Barrett WAM ball-on-tray task (paper Sec. 4, Fig. 7).

Renders on the CPU through EGL (Mesa), no display needed:

* ``wam_scene.png``: the start configuration of ``Wam.reset`` (the arm hanging
  from the ceiling, alpha = 0.15 rad on both joints, the ball at rest on the
  tilted tray);
* ``wam_episode_strip.png``: frames of one episode under the linear feedback
  ``a_* = k_* . s_*`` (subsystem rows roll, pitch; columns x, xdot, alpha),
  simulated by the MJX task and drawn by native MuJoCo from its ``qpos``.

The gains default to ``r3jax.tasks.wam.STABILISING_GAINS``; ``--gains FILE``
reads a ``[2, 3]`` array from a ``.npy`` file or from a JSON file (either the
bare nested list or an object with a ``"gains"`` entry); ``--run DIR`` takes
the policy R^3 learned in a Fig. 9 run directory (``final_k`` of
``--scenario``, default R3, and ``--trial``, default 0), and writes the strip
as ``wam_learned_strip.png``. The episode runs the gains' mean action
(no exploration noise).

Run: ``python experiments/render_wam.py [--out experiments/figures]`` and, after
``r3jax run configs/fig9.yaml``, ``python experiments/render_wam.py --run
runs/fig9``.
"""

import os

# Before mujoco is imported: the rendering backend is chosen at import.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from r3jax.tasks.wam import PITCH, ROLL, STABILISING_GAINS, Wam  # noqa: E402

# Free cameras: the whole arm, and a close-up of the tray.
WIDE_VIEW = dict(lookat=(0.15, 0.0, 1.45), distance=2.0, azimuth=125.0, elevation=-8)
TRAY_VIEW = dict(lookat=(0.33, 0.0, 1.17), distance=0.75, azimuth=150.0, elevation=-35)


def load_gains(path: str | None) -> np.ndarray:
    """``[2, 3]`` gains (rows roll, pitch) from ``path``, or the hand-tuned ones."""
    if path is None:
        return np.asarray(STABILISING_GAINS, dtype=np.float64)
    if path.endswith(".npy"):
        gains = np.load(path)
    else:
        with open(path) as f:
            content = json.load(f)
        gains = content["gains"] if isinstance(content, dict) else content
    gains = np.asarray(gains, dtype=np.float64)
    if gains.shape != (2, 3):
        raise ValueError(f"gains must have shape [2, 3], got {gains.shape}")
    return gains


def learned_gains(run: str, scenario: str, trial: int) -> np.ndarray:
    """``final_k`` ``[2, 3]`` of one scenario and trial of a Fig. 9 run."""
    run_dir = Path(run)
    summary = json.loads((run_dir / "summary.json").read_text())
    scenarios = summary["scenarios"]
    if scenario not in scenarios:
        raise SystemExit(f"{run}: no scenario {scenario!r} (has {scenarios})")
    (m,) = summary["M"]
    with np.load(run_dir / "arrays.npz") as arrays:
        final_k = arrays[f"M{m}/final_k"]  # [S, T, A, b]
    return np.asarray(final_k[scenarios.index(scenario), trial], np.float64)


def simulate(task: Wam, gains: np.ndarray, seed: int, steps: int):
    """One MJX episode; returns ``qpos [steps + 1, nq]``, ``obs``, ``on_tray``."""
    params = task.default_params()

    def episode(key):
        state = task.reset(key, params)

        def policy_step(state, _):
            state = task.step(state, jnp.sum(gains * state.obs, -1), params)
            return state, (state.data.qpos, state.obs, state.on_tray)

        _, (qpos, obs, on_tray) = jax.lax.scan(policy_step, state, None, steps)
        first = (state.data.qpos[None], state.obs[None], state.on_tray[None])
        return jax.tree.map(
            lambda a, b: jnp.concatenate([a, b]), first, (qpos, obs, on_tray)
        )

    gains = jnp.asarray(gains, jnp.float32)
    return jax.tree.map(np.asarray, jax.jit(episode)(jax.random.key(seed)))


def render(renderer, model, data, qpos, view) -> np.ndarray:
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    camera = mujoco.MjvCamera()
    camera.lookat[:] = view["lookat"]
    camera.distance = view["distance"]
    camera.azimuth = view["azimuth"]
    camera.elevation = view["elevation"]
    renderer.update_scene(data, camera)
    return renderer.render()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--gains", default=None, help=".npy or .json, shape [2, 3]")
    parser.add_argument("--out", default="experiments/figures")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=400, help="policy steps")
    parser.add_argument("--frames", type=int, default=6)
    parser.add_argument("--run", help="a Fig. 9 run directory: render its policy")
    parser.add_argument("--scenario", default="R3")
    parser.add_argument("--trial", type=int, default=0)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    task = Wam()
    model = task.mj_model
    data = mujoco.MjData(model)
    if args.run:
        gains = learned_gains(args.run, args.scenario, args.trial)
        source = f"{args.scenario}, trial {args.trial} of {args.run}"
        strip_name = "wam_learned_strip.png"
    else:
        gains = load_gains(args.gains)
        source = args.gains or "hand-written STABILISING_GAINS"
        strip_name = "wam_episode_strip.png"
    qpos, obs, on_tray = simulate(task, gains, args.seed, args.steps)
    dt = 0.01  # one policy step

    with mujoco.Renderer(model, height=720, width=960) as renderer:
        scene = render(renderer, model, data, qpos[0], WIDE_VIEW)
        close = render(renderer, model, data, qpos[0], TRAY_VIEW)
    fig, axes = plt.subplots(1, 2, figsize=(14, 5.6), layout="constrained")
    for ax, image, title in zip(
        axes,
        (scene, close),
        ("Barrett WAM hanging from the ceiling", "tray and ball at t = 0"),
        strict=True,
    ):
        ax.imshow(image)
        ax.set_title(title)
        ax.axis("off")
    x_roll, x_pitch = obs[0, ROLL, 0], obs[0, PITCH, 0]
    fig.suptitle(
        f"Start configuration: alpha_roll = alpha_pitch = 0.15 rad, "
        f"ball at x_roll = {x_roll * 1e3:.0f} mm, x_pitch = {x_pitch * 1e3:.0f} mm"
    )
    fig.savefig(out / "wam_scene.png", dpi=100)
    plt.close(fig)

    picks = np.linspace(0, args.steps, args.frames).round().astype(int)
    with mujoco.Renderer(model, height=480, width=560) as renderer:
        frames = [render(renderer, model, data, qpos[n], TRAY_VIEW) for n in picks]
    fig, axes = plt.subplots(
        1, len(picks), figsize=(3.2 * len(picks), 3.5), layout="constrained"
    )
    for ax, frame, n in zip(np.atleast_1d(axes), frames, picks, strict=True):
        ax.imshow(frame)
        status = "" if on_tray[n] else " (off)"
        ax.set_title(
            f"t = {n * dt:.2f} s{status}\n"
            f"x_roll {obs[n, ROLL, 0] * 1e3:+.0f} mm, "
            f"x_pitch {obs[n, PITCH, 0] * 1e3:+.0f} mm",
            fontsize=9,
        )
        ax.axis("off")
    fig.suptitle(f"Episode under a = k . s, k from {source}", fontsize=10)
    fig.savefig(out / strip_name, dpi=100)
    plt.close(fig)
    print(f"wrote {out / 'wam_scene.png'} and {out / strip_name}")


if __name__ == "__main__":
    main()
