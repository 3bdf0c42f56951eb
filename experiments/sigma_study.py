"""Why does the learned exploration ``sigma`` barely shrink on the arm?

Runs the R^3 loop exactly as the runner builds it (R^3's family's static
config and hyper-parameters, ``benchmarks/runner_cell.py``; ``make_task``,
``make_r3``, the trial keys of ``trial_keys``), for a few trials and
iterations, on the arm (configs/fig9.yaml) and on the toy plate
(configs/fig6.yaml, ``M = 5``), then takes the final buffer and the
per-iteration metrics apart:

1. **EM weight contrast** inside every dataset ``D^l``: ``max/min R'(d)``, the
   Kish ESS of ``R'`` over its ``M`` episodes (as a fraction of ``M``), over
   the whole buffer, and the loop's own ``em_ess`` (of ``R' w^nu``).
2. **Per-episode residual energy** under the behaviour policy,
   ``chi_d = rss_d(k_l) / (N_d sigma_l^2)`` (``r3jax.core.stats.residual_sums``),
   its spread (against ``sqrt(2/N_d)`` of a chi-square) and its correlation with
   ``R'(d)`` inside each dataset. On the data of ``D^l`` alone, and before the
   mean moves, the Eq. (6) update of ``sigma^2`` is exactly
   ``sigma^2 (1 + s)`` with ``s = sum c N chi / sum c N - sum N chi / sum N =
   corr_u(R', chi) * CV_u(R') * sd_u(chi)`` (moments weighted by
   ``u_d = N_d / sum N``): contrast times spread times correlation.
3. **Decomposition of every update** ``sigma_L -> sigma_{L+1}`` (Eq. (7), the
   ``nu`` the run used, the buffer ``D^1..D^L``): ``sigma_{L+1}^2/sigma_L^2``;
   the same with flat EM weights (``R' = 1``, same ``w^nu``); the weighted
   residual variance at the *old* mean ``k_L`` and the drop the mean shift
   ``k_L -> k_{L+1}`` buys; and the Eq. (6) update on ``D^L`` alone.
   The recomputed ``sigma_{L+1}`` is checked against the run's.
4. **Counterfactual sharpening**: the ``sigma`` Eq. (7) gives on the final
   buffer (last update's target, ``nu`` and importance weights) with EM weights
   ``R'^p``, ``p in {1, 5, 20, 100}`` (``p = 1`` reproduces the run).
5. The plate, for contrast (``N = 20``; ``--plate-long-steps`` adds the plate
   at ``N = 400``: the plate's return contrast with the arm's episode length).
6. **The floor**: the smallest ``sigma`` seen, and how often it sat at
   ``sigma_floor``.

Besides the runner's scenarios (NIW, IW, R3, ``nu=<value>``), ``RWR`` runs the
loop with ``reuse`` off (Eq. (6) on ``D^L`` alone), to separate what sample
reuse contributes. Eq. (9) and the last Eq. (7) update are re-derived in
float64 numpy from the buffer as an independent check. ``docs/sigma.md``
reports the results.

Usage (defaults finish in a few minutes on 2 CPU cores)::

    PYTHONPATH=. python experiments/sigma_study.py --out sigma_study.json

Prints a compact table and writes every number to ``--out`` as JSON.
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

# The repository root, for benchmarks/runner_cell.py.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from r3jax._xla import ensure_cpu_flags  # noqa: E402

ensure_cpu_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks.runner_cell import r3_hyperparams, r3_static  # noqa: E402
from r3jax.core.aiw import (  # noqa: E402
    effective_sample_size,
    flattened_log_weights,
    normalised_log_weights,
    solve_weighted_stats,
    weighted_stats,
)
from r3jax.core.stats import (  # noqa: E402
    EpisodeStats,
    residual_sums,
    trajectory_log_likelihood,
)
from r3jax.learn.r3 import make_r3  # noqa: E402
from r3jax.runner.cells import make_task, trial_keys  # noqa: E402
from r3jax.runner.config import load  # noqa: E402

SHARPEN = (1.0, 5.0, 20.0, 100.0)
SUBSYSTEMS = {"wam": ("roll", "pitch"), "plate": ("x",)}


# --------------------------------------------------------------------------
# Running the loop as the runner does


#: Our label for plain RWR without sample reuse (Eq. (6) on D^L alone, the
#: loop's ``reuse = False``); the runner has no such scenario, so it runs as
#: ``nu=0.0`` (any nu: the on-policy weights of D^L are 1) with reuse off.
RWR = "RWR"
RWR_AS = "nu=0.0"


def run(config_path, overrides, scenarios):
    """One run of every scenario x trial; returns (config, state, metrics,
    timing, reuse flags). ``scenarios``: runner names, plus ``RWR``."""
    as_config = [RWR_AS if name == RWR else name for name in scenarios]
    overrides = list(overrides) + ["scenarios=[" + ",".join(as_config) + "]"]
    config = load(config_path, tuple(overrides))
    task, task_params = make_task(config, config_path)
    episodes = config.episodes[0]
    loop = make_r3(r3_static(config, task, episodes))
    hp = r3_hyperparams(config, task, task_params)
    reuse = np.asarray([name != RWR for name in scenarios])
    hp = hp._replace(reuse=jnp.asarray(reuse))
    keys = trial_keys(config, episodes)
    program = jax.jit(jax.vmap(jax.vmap(loop.train, (0, None)), (None, 0)))
    start = time.perf_counter()
    compiled = program.lower(keys, hp).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    state, metrics = jax.block_until_ready(compiled(keys, hp))
    run_s = time.perf_counter() - start
    timing = {"compile_s": compile_s, "run_s": run_s}
    return config, state, metrics, timing, reuse


# --------------------------------------------------------------------------
# Measurements of one subsystem of one trial (vmapped over the rest)


def _weighted_fit(stats, log_c, mask, k_old, floor):
    """Eq. (7) for weights ``exp(log_c)`` on ``mask``: the unfloored variance at
    the new mean, the variance at ``k_old``, the floored sigma and the ESS."""
    c = normalised_log_weights(log_c, mask)
    k_new, sigma = solve_weighted_stats(weighted_stats(stats, c), floor)
    steps = jnp.sum(c * stats.steps)
    var_new = jnp.sum(c * residual_sums(stats, k_new)) / steps
    var_old = jnp.sum(c * residual_sums(stats, k_old)) / steps
    return var_new, var_old, sigma, effective_sample_size(log_c, mask)


def update_terms(stats, em, log_p, dataset_id, k, sigma, nu, L, floor, reuse):
    """Item 3 for the update ``theta_L -> theta_{L+1}`` (scalars)."""
    newest = dataset_id == L
    use = jnp.where(reuse, dataset_id <= L, newest)
    log_w = trajectory_log_likelihood(stats, k, sigma) - log_p
    log_iw = flattened_log_weights(log_w, nu)
    log_em = jnp.log(em)
    var0 = sigma**2
    full = _weighted_fit(stats, log_em + log_iw, use, k, floor)
    flat = _weighted_fit(stats, log_iw, use, k, floor)
    rwr = _weighted_fit(stats, log_em, newest, k, floor)
    rwr_flat = _weighted_fit(stats, jnp.zeros_like(log_em), newest, k, floor)
    return {
        "sigma_next": full[2],
        "ratio": full[0] / var0,  # sigma_{L+1}^2 / sigma_L^2 (unfloored)
        "ratio_flat": flat[0] / var0,  # same w^nu, R' = 1
        "at_old_mean": full[1] / var0,  # weighted residual variance at k_L
        "at_old_mean_flat": flat[1] / var0,
        "mean_shift": (full[1] - full[0]) / var0,  # drop bought by k_L -> k_{L+1}
        "rwr_newest": rwr[0] / var0,  # Eq. (6) on D^L alone
        "rwr_newest_flat": rwr_flat[0] / var0,
        "rwr_newest_at_old_mean": rwr[1] / var0,
        "em_ess_frac": full[3] / jnp.sum(use),
    }


def sharpened(stats, em, log_p, k, sigma, nu, floor, p, mask):
    """Item 4: Eq. (7) with EM weights ``R'^p`` (same importance weights)."""
    log_w = trajectory_log_likelihood(stats, k, sigma) - log_p
    log_c = p * jnp.log(em) + flattened_log_weights(log_w, nu)
    var_new, var_old, sigma_new, ess = _weighted_fit(stats, log_c, mask, k, floor)
    return {
        "sigma": sigma_new,
        "ratio_sigma": jnp.sqrt(var_new) / sigma,
        "ratio_sigma_at_old_mean": jnp.sqrt(var_old) / sigma,  # no refit of k
        "em_ess_frac": ess / jnp.sum(mask),
    }


def analyse_one(stats, em, log_p, dataset_id, ks, sigmas, nus, reuse, floor):
    """Everything for one (scenario, trial, subsystem): stats leaves ``[C, ...]``,
    ``ks [L, b]``, ``sigmas, nus [L]``; ``reuse``: the run fitted on the buffer."""
    num_iter = sigmas.shape[0]
    L = jnp.arange(num_iter)
    per_update = jax.vmap(update_terms, (None,) * 4 + (0, 0, 0, 0, None, None))(
        stats, em, log_p, dataset_id, ks, sigmas, nus, L, floor, reuse
    )
    # Per episode, under its own behaviour policy theta_l.
    k_own, s_own = ks[dataset_id], sigmas[dataset_id]
    rss_own = residual_sums(stats, k_own)
    chi = rss_own / (stats.steps * s_own**2)
    logp_check = trajectory_log_likelihood(stats, k_own, s_own) - log_p
    last = num_iter - 1
    everything = jnp.where(reuse, True, dataset_id == last)
    sharp = jax.vmap(sharpened, (None,) * 7 + (0, None))
    sharp_all = sharp(
        stats,
        em,
        log_p,
        ks[last],
        sigmas[last],
        nus[last],
        floor,
        jnp.asarray(SHARPEN),
        everything,
    )
    sharp_new = sharp(
        stats,
        em,
        log_p,
        ks[last],
        sigmas[last],
        jnp.zeros(()),
        floor,
        jnp.asarray(SHARPEN),
        dataset_id == last,
    )
    return {
        "update": per_update,
        "chi": chi,
        "logp_check": jnp.abs(logp_check),
        "sharp_buffer": sharp_all,
        "sharp_newest": sharp_new,
        "buffer_em_ess_frac": effective_sample_size(jnp.log(em)) / dataset_id.shape[0],
    }


def analyse(config, state, metrics, reuse):
    """Vmapped :func:`analyse_one` over scenarios, trials and subsystems."""
    buf = state.buffer
    arrays = metrics.arrays()
    # [S, T, C, A, ...] -> [S, T, A, C, ...]
    sub_first = lambda x: jnp.moveaxis(x, 3, 2)  # noqa: E731
    stats = EpisodeStats(*(sub_first(x) for x in buf.stats))
    em, log_p = sub_first(buf.em_weights), sub_first(buf.log_p_behaviour)
    ks = jnp.moveaxis(arrays["k"], 3, 2)  # [S, T, A, L, b]
    sigmas = jnp.moveaxis(arrays["sigma"], 3, 2)  # [S, T, A, L]
    nus = jnp.moveaxis(arrays["nu"], 3, 2)
    floor = jnp.asarray(config.sigma_floor, sigmas.dtype)
    f = analyse_one
    f = jax.vmap(f, (0, 0, 0, None, 0, 0, 0, None, None))  # subsystems
    f = jax.vmap(f, (0, 0, 0, 0, 0, 0, 0, None, None))  # trials
    f = jax.vmap(f, (0, 0, 0, 0, 0, 0, 0, 0, None))  # scenarios
    out = jax.jit(f)(
        stats, em, log_p, buf.dataset_id, ks, sigmas, nus, jnp.asarray(reuse), floor
    )
    return jax.tree.map(np.asarray, out)


def numpy_check(config, state, metrics, reuse):
    """Eq. (9) and the last update's Eq. (7), re-derived in float64 numpy from
    the buffer's sufficient statistics, against what the run stored/learned."""
    buf = jax.tree.map(lambda x: np.asarray(x, np.float64), state.buffer)
    arr = jax.tree.map(lambda x: np.asarray(x, np.float64), metrics.arrays())
    eq9 = -1.0 / (1e-5 + buf.returns)
    eq9_err = float(np.max(np.abs(buf.em_weights - eq9) / eq9))
    s_count, t_count, num_iter, a_count = arr["sigma"].shape
    last = num_iter - 1
    sigma_err = k_err = 0.0
    for si in range(s_count):
        for ti in range(t_count):
            did = buf.dataset_id[si, ti]
            use = (did >= 0) if reuse[si] else (did == last)
            for ai in range(a_count):
                g = buf.stats.gram[si, ti, :, ai]
                h = buf.stats.cross[si, ti, :, ai]
                u = buf.stats.sq[si, ti, :, ai]
                n = buf.stats.steps[si, ti, :, ai]
                k, sig = arr["k"][si, ti, last, ai], arr["sigma"][si, ti, last, ai]
                nu = arr["nu"][si, ti, last, ai]
                rss = u - 2 * h @ k + np.einsum("b,ebc,c->e", k, g, k)
                ll = -n * (np.log(sig) + 0.5 * np.log(2 * np.pi)) - rss / (2 * sig**2)
                log_w = ll - buf.log_p_behaviour[si, ti, :, ai]
                log_c = np.log(buf.em_weights[si, ti, :, ai]) + (
                    nu * log_w if nu != 0 else 0.0
                )
                log_c = np.where(use, log_c, -np.inf)
                c = np.exp(log_c - log_c.max())
                k_new = np.linalg.solve(np.tensordot(c, g, 1), c @ h)
                rss_new = u - 2 * h @ k_new + np.einsum("b,ebc,c->e", k_new, g, k_new)
                sig_new = max(np.sqrt(c @ rss_new / (c @ n)), config.sigma_floor)
                stored = float(state.policy.sigma[si, ti, ai])
                sigma_err = max(sigma_err, abs(sig_new - stored) / stored)
                k_stored = np.asarray(state.policy.k[si, ti, ai], np.float64)
                k_err = max(
                    k_err,
                    float(np.max(np.abs(k_new - k_stored)) / np.max(np.abs(k_new))),
                )
    return {
        "eq9_max_rel_err": eq9_err,
        "eq7_last_sigma_max_rel_err": sigma_err,
        "eq7_last_k_max_rel_err": k_err,
    }


# --------------------------------------------------------------------------
# Reductions to the reported numbers (numpy, float64)


def _mean_sd(x):
    x = np.asarray(x, np.float64).ravel()
    x = x[np.isfinite(x)]
    sd = float(np.std(x))
    return {
        "mean": float(np.mean(x)),
        "sd": sd,
        "se": sd / math.sqrt(max(x.size, 1)),  # as if independent
        "n": int(x.size),
    }


def dataset_terms(em, chi, steps):
    """Per dataset ``D^l`` (``[..., M]`` arrays): contrast, ESS and the exact
    three-factor form of the on-policy, fixed-mean Eq. (6) change."""
    em, chi, steps = (np.asarray(a, np.float64) for a in (em, chi, steps))
    m = em.shape[-1]
    u = steps / steps.sum(-1, keepdims=True)

    def wmean(x):
        return np.sum(u * x, -1)

    em_mean, chi_mean = wmean(em), wmean(chi)
    cov = wmean((em - em_mean[..., None]) * (chi - chi_mean[..., None]))
    em_sd = np.sqrt(wmean((em - em_mean[..., None]) ** 2))
    chi_sd = np.sqrt(wmean((chi - chi_mean[..., None]) ** 2))
    cv = em_sd / em_mean
    corr = cov / np.maximum(em_sd * chi_sd, 1e-300)
    shift = np.sum(em * steps * chi, -1) / np.sum(em * steps, -1) - chi_mean
    return {
        "em_max_over_min": em.max(-1) / em.min(-1),
        "em_ess_frac": em.sum(-1) ** 2 / np.sum(em**2, -1) / m,
        "em_cv": cv,
        "chi_mean": chi_mean,
        "chi_sd": chi_sd,
        "chi_sd_chisquare": np.sqrt(2.0 / np.mean(steps, -1)),
        "corr_em_chi": corr,
        "rwr_shift": shift,  # = corr * cv * chi_sd, exactly
        "rwr_shift_product": corr * cv * chi_sd,
        "steps_mean": np.mean(steps, -1),
        "terminated_frac": np.mean(steps < steps.max(), -1),
    }


def pooled_corr(x, y):
    """Pearson correlation of ``x, y [..., M]`` after centring every dataset."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    x = (x - x.mean(-1, keepdims=True)).ravel()
    y = (y - y.mean(-1, keepdims=True)).ravel()
    return float(np.sum(x * y) / math.sqrt(np.sum(x * x) * np.sum(y * y)))


def summarise(config, state, metrics, out, labels, reuse):
    """Reduce :func:`analyse`'s arrays to per-scenario, per-subsystem numbers."""
    buf = state.buffer
    arrays = jax.tree.map(np.asarray, metrics.arrays())
    m = config.episodes[0]
    num_iter = config.iterations
    s_count, t_count = arrays["sigma"].shape[:2]
    names = SUBSYSTEMS[config.task]
    em_all = np.asarray(buf.em_weights, np.float64)  # [S, T, C, A]
    ret_all = np.asarray(buf.returns, np.float64)
    steps_all = np.asarray(buf.stats.steps, np.float64)
    floor = config.sigma_floor
    result = {}
    for si, scenario in enumerate(labels):
        per_sub = {}
        # Episodes the update saw: D^1..D^L with reuse, D^L alone without.
        seen = m * (np.arange(num_iter) + 1) if reuse[si] else np.full(num_iter, m)
        for ai, sub in enumerate(names):
            shape = (t_count, num_iter, m)
            em = em_all[si, :, :, ai].reshape(shape)
            ret = ret_all[si, :, :, ai].reshape(shape)
            steps = steps_all[si, :, :, ai].reshape(shape)
            chi = out["chi"][si, :, ai].reshape(shape)
            d = dataset_terms(em, chi, steps)
            upd = {k: v[si, :, ai] for k, v in out["update"].items()}  # [T, L]
            sigma = arrays["sigma"][si, :, :, ai]  # [T, L]
            final = np.asarray(state.policy.sigma)[si, :, ai]  # [T]
            traj = np.concatenate([sigma, final[:, None]], 1)  # [T, L + 1]
            recomputed = upd["sigma_next"]  # [T, L]
            repro = np.max(np.abs(recomputed - traj[:, 1:]) / traj[:, 1:])
            ratio = np.asarray(upd["ratio"], np.float64)
            per_update_sigma = float(np.exp(np.mean(np.log(ratio))) ** 0.5)
            sharp_b = {k: v[si, :, ai] for k, v in out["sharp_buffer"].items()}
            sharp_n = {k: v[si, :, ai] for k, v in out["sharp_newest"].items()}
            per_sub[sub] = {
                "return": _mean_sd(ret),
                "steps_per_episode": _mean_sd(steps),
                "terminated_frac": float(np.mean(steps < config.steps)),
                # 1. contrast
                "em_max_over_min_in_dataset": _mean_sd(d["em_max_over_min"]),
                "em_ess_frac_in_dataset": _mean_sd(d["em_ess_frac"]),
                "em_cv_in_dataset": _mean_sd(d["em_cv"]),
                "em_ess_frac_buffer_R_only": _mean_sd(
                    out["buffer_em_ess_frac"][si, :, ai]
                ),
                "em_ess_frac_run_last": _mean_sd(
                    arrays["em_ess"][si, :, -1, ai] / seen[-1]
                ),
                "em_ess_frac_run_all": _mean_sd(arrays["em_ess"][si, :, :, ai] / seen),
                "iw_ess_frac_run_all": _mean_sd(arrays["ess"][si, :, :, ai] / seen),
                "nu_chosen": _mean_sd(arrays["nu"][si, :, :, ai]),
                # 2. residual energy
                "chi_mean": _mean_sd(d["chi_mean"]),
                "chi_sd_in_dataset": _mean_sd(d["chi_sd"]),
                "chi_sd_chisquare": _mean_sd(d["chi_sd_chisquare"]),
                "corr_em_chi_in_dataset": _mean_sd(d["corr_em_chi"]),
                "corr_em_chi_pooled": pooled_corr(em, chi),
                "corr_em_steps_pooled": pooled_corr(em, steps)
                if np.any(steps < config.steps)
                else None,
                "rwr_shift_in_dataset": _mean_sd(d["rwr_shift"]),
                "rwr_shift_identity_error": float(
                    np.max(np.abs(d["rwr_shift"] - d["rwr_shift_product"]))
                ),
                "logp_behaviour_max_abs_err": float(
                    np.max(out["logp_check"][si, :, ai])
                ),
                # 3. decomposition of the updates, over all trials and L
                "update_ratio": _mean_sd(ratio),
                "update_ratio_first": _mean_sd(ratio[:, 0]),
                "update_ratio_later": _mean_sd(ratio[:, 1:]),
                "update_em_effect": _mean_sd(ratio - upd["ratio_flat"]),
                "update_ratio_flat_em": _mean_sd(upd["ratio_flat"]),
                "update_at_old_mean": _mean_sd(upd["at_old_mean"]),
                "update_at_old_mean_flat_em": _mean_sd(upd["at_old_mean_flat"]),
                "update_mean_shift": _mean_sd(upd["mean_shift"]),
                "update_rwr_newest": _mean_sd(upd["rwr_newest"]),
                "update_rwr_newest_flat": _mean_sd(upd["rwr_newest_flat"]),
                "update_rwr_newest_at_old_mean": _mean_sd(
                    upd["rwr_newest_at_old_mean"]
                ),
                "sigma_factor_per_update_geo": per_update_sigma,
                "updates_to_halve_sigma": float(
                    math.log(0.5) / math.log(per_update_sigma)
                )
                if per_update_sigma < 1
                else None,
                "recomputed_sigma_max_rel_err": float(repro),
                "sigma_by_iteration": traj.mean(0).tolist(),
                "ratio_by_update": ratio.mean(0).tolist(),
                "ratio_flat_by_update": np.asarray(upd["ratio_flat"]).mean(0).tolist(),
                "mean_shift_by_update": np.asarray(upd["mean_shift"]).mean(0).tolist(),
                "at_old_mean_by_update": np.asarray(upd["at_old_mean"])
                .mean(0)
                .tolist(),
                # 4. counterfactual sharpening R'^p
                "sharpen_p": list(SHARPEN),
                "sharpen_sigma_buffer": sharp_b["sigma"].mean(0).tolist(),
                "sharpen_ratio_buffer": sharp_b["ratio_sigma"].mean(0).tolist(),
                "sharpen_em_ess_frac_buffer": sharp_b["em_ess_frac"].mean(0).tolist(),
                "sharpen_ratio_newest": sharp_n["ratio_sigma"].mean(0).tolist(),
                "sharpen_ratio_buffer_at_old_mean": sharp_b["ratio_sigma_at_old_mean"]
                .mean(0)
                .tolist(),
                "sharpen_ratio_newest_at_old_mean": sharp_n["ratio_sigma_at_old_mean"]
                .mean(0)
                .tolist(),
                "sharpen_em_ess_frac_newest": sharp_n["em_ess_frac"].mean(0).tolist(),
                "sharpen_p1_reproduces_final": float(
                    np.max(np.abs(sharp_b["sigma"][:, 0] - final) / final)
                ),
                # 6. floor
                "sigma_min": float(traj.min()),
                "at_floor_frac": float(np.mean(traj <= floor * (1 + 1e-6))),
                "sigma_final": _mean_sd(final),
            }
        result[scenario] = per_sub
    return result


# --------------------------------------------------------------------------
# Output


ROWS = [
    ("R", "return", "{mean:7.2f}"),
    ("N_d", "steps_per_episode", "{mean:6.1f}"),
    ("R'max/min", "em_max_over_min_in_dataset", "{mean:6.3f}"),
    ("ESS(R')/M", "em_ess_frac_in_dataset", "{mean:6.3f}"),
    ("CV(R')", "em_cv_in_dataset", "{mean:6.3f}"),
    ("ESS buf", "em_ess_frac_run_last", "{mean:6.3f}"),
    ("chi mean", "chi_mean", "{mean:6.3f}"),
    ("chi sd", "chi_sd_in_dataset", "{mean:6.3f}"),
    ("chi2 sd", "chi_sd_chisquare", "{mean:6.3f}"),
    ("corr", "corr_em_chi_in_dataset", "{mean:+.3f}({se:.3f})"),
    ("RWR s", "rwr_shift_in_dataset", "{mean:+.4f}({se:.4f})"),
    ("s2 ratio", "update_ratio", "{mean:7.4f}"),
    ("  first", "update_ratio_first", "{mean:7.4f}"),
    ("  later", "update_ratio_later", "{mean:7.4f}"),
    ("flat", "update_ratio_flat_em", "{mean:7.4f}"),
    ("R' effect", "update_em_effect", "{mean:+.4f}({se:.4f})"),
    ("@k_L", "update_at_old_mean", "{mean:7.4f}"),
    ("shift", "update_mean_shift", "{mean:7.4f}"),
    ("Eq6 D^L", "update_rwr_newest", "{mean:7.4f}"),
    ("flat D^L", "update_rwr_newest_flat", "{mean:7.4f}"),
]


def print_table(label, result, timing, checks):
    print(
        f"\n== {label}  (compile {timing['compile_s']:.1f} s, run "
        f"{timing['run_s']:.1f} s)  checks: "
        + ", ".join(f"{k} {v:.1e}" for k, v in checks.items())
    )
    cols = [(s, sub) for s in result for sub in result[s]]
    print(f"{'':>10} " + " ".join(f"{s + '/' + sub:>15}" for s, sub in cols))
    for name, key, fmt in ROWS:
        cells = [fmt.format(**result[s][sub][key]) for s, sub in cols]
        print(f"{name:>10} " + " ".join(f"{c:>15}" for c in cells))

    def corr_steps(r):
        value = r["corr_em_steps_pooled"]
        return "-" if value is None else f"{value:+.3f}"

    print(
        f"{'corr N_d':>10} "
        + " ".join(f"{corr_steps(result[s][sub]):>15}" for s, sub in cols)
    )
    for p_i, p in enumerate(SHARPEN):
        cells = [
            f"{result[s][sub]['sharpen_ratio_buffer'][p_i]:.3f}"
            f"/{result[s][sub]['sharpen_ratio_newest'][p_i]:.3f}"
            for s, sub in cols
        ]
        print(f"{'p=' + str(int(p)):>10} " + " ".join(f"{c:>15}" for c in cells))
    for name, fn in (
        ("sigma 0", lambda r: f"{r['sigma_by_iteration'][0]:.4f}"),
        ("sigma end", lambda r: f"{r['sigma_by_iteration'][-1]:.4f}"),
        ("per upd", lambda r: f"{r['sigma_factor_per_update_geo']:.4f}"),
        ("sigma min", lambda r: f"{r['sigma_min']:.4f}"),
        ("repro err", lambda r: f"{r['recomputed_sigma_max_rel_err']:.1e}"),
    ):
        print(f"{name:>10} " + " ".join(f"{fn(result[s][sub]):>15}" for s, sub in cols))


MARKDOWN_ROWS = [
    # (label, key or None, format, with standard error)
    ("sample return R(d)", "return", "{:.1f}", False),
    ("steps taken N_d (of N)", "steps_per_episode", "{:.0f}", False),
    ("episodes terminated", "terminated_frac", "{:.3f}", False),
    ("corr(R', N_d) in D^l (pooled)", "corr_em_steps_pooled", "{:+.2f}", False),
    ("1. R' max/min in D^l", "em_max_over_min_in_dataset", "{:.2f}", False),
    ("1. Kish ESS(R')/M in D^l", "em_ess_frac_in_dataset", "{:.3f}", False),
    ("1. CV(R') in D^l", "em_cv_in_dataset", "{:.3f}", False),
    ("1. ESS(R')/C, final buffer", "em_ess_frac_buffer_R_only", "{:.3f}", False),
    (
        "1. run's em_ess(R' w^nu)/episodes used, last update",
        "em_ess_frac_run_last",
        "{:.3f}",
        False,
    ),
    ("2. mean chi", "chi_mean", "{:.3f}", False),
    ("2. sd(chi) in D^l", "chi_sd_in_dataset", "{:.3f}", False),
    ("2. sqrt(2/N_d) (chi-square)", "chi_sd_chisquare", "{:.3f}", False),
    ("2. corr(R', chi) in D^l", "corr_em_chi_in_dataset", "{:+.3f}", True),
    (
        "2. s = corr CV sd (Eq. 6 on D^l, fixed mean)",
        "rwr_shift_in_dataset",
        "{:+.4f}",
        True,
    ),
    ("3. sigma_{L+1}^2/sigma_L^2, all updates", "update_ratio", "{:.4f}", False),
    ("3. ... first update", "update_ratio_first", "{:.4f}", False),
    ("3. ... later updates", "update_ratio_later", "{:.4f}", False),
    (
        "3. same with flat EM weights (R' = 1, same w^nu)",
        "update_ratio_flat_em",
        "{:.4f}",
        False,
    ),
    ("3. R' effect (ratio - flat)", "update_em_effect", "{:+.4f}", True),
    (
        "3. weighted residual variance at the old mean k_L",
        "update_at_old_mean",
        "{:.4f}",
        False,
    ),
    (
        "3. drop bought by the mean shift k_L -> k_{L+1}",
        "update_mean_shift",
        "{:.4f}",
        False,
    ),
    ("3. Eq. 6 on D^L alone", "update_rwr_newest", "{:.4f}", False),
    ("3. Eq. 6 on D^L alone, flat", "update_rwr_newest_flat", "{:.4f}", False),
    (
        "sigma factor per update (geometric mean)",
        "sigma_factor_per_update_geo",
        "{:.4f}",
        False,
    ),
    ("updates to halve sigma at that rate", "updates_to_halve_sigma", "{:.0f}", False),
    ("6. sigma_1 -> final sigma (trial mean)", None, None, False),
    ("6. smallest sigma seen (any trial, any L)", "sigma_min", "{:.3f}", False),
    ("6. fraction of sigmas at the floor", "at_floor_frac", "{:.3f}", False),
]
MARKDOWN_LISTS = [
    (
        "4. sigma ratio, R'^p on the final buffer, p = 1/5/20/100",
        "sharpen_ratio_buffer",
    ),
    ("4. same, ESS(R'^p w^nu)/C", "sharpen_em_ess_frac_buffer"),
    ("4. sigma ratio, R'^p on D^L alone (Eq. 6)", "sharpen_ratio_newest"),
    ("4. same, k not refitted (at k_L)", "sharpen_ratio_newest_at_old_mean"),
    ("4. same, ESS(R'^p)/M", "sharpen_em_ess_frac_newest"),
]


def markdown(path):
    """Markdown tables of a JSON this script wrote (``--tables``)."""
    with open(path) as fh:
        report = json.load(fh)
    lines = []
    for label, run_ in report["runs"].items():
        sc = run_["scenarios"]
        cols = [(s, sub) for s in sc for sub in sc[s]]
        lines += [
            "",
            f"**{label}**: {run_['trials']} trials x {run_['iterations']} iterations, "
            f"M = {run_['M']}, N = {run_['N']}, gamma = {run_['gamma']} "
            f"(`{run_['config']}`, {' '.join(run_['overrides'])})",
            "",
            "| quantity | " + " | ".join(f"{s} {sub}" for s, sub in cols) + " |",
            "|---|" + "---:|" * len(cols),
        ]
        for name, key, fmt, with_se in MARKDOWN_ROWS:
            cells = []
            for s, sub in cols:
                d = sc[s][sub]
                if key is None:
                    t = d["sigma_by_iteration"]
                    cells.append(f"{t[0]:.3f} -> {t[-1]:.3f}")
                elif d.get(key) is None:
                    cells.append("-")
                elif isinstance(d[key], dict):
                    cell = fmt.format(d[key]["mean"])
                    if with_se:
                        cell += " ± " + fmt.format(d[key]["se"]).lstrip("+")
                    cells.append(cell)
                else:
                    cells.append(fmt.format(d[key]))
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        for name, key in MARKDOWN_LISTS:
            cells = ["/".join(f"{x:.3f}" for x in sc[s][sub][key]) for s, sub in cols]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        repro = max(sc[s][sub]["recomputed_sigma_max_rel_err"] for s, sub in cols)
        checks = ", ".join(f"{k} {v:.1e}" for k, v in run_["checks"].items())
        lines += [
            "",
            f"Checks: {checks}; every recomputed sigma_(L+1) against the run's: "
            f"max rel. err. {repro:.1e}. Compile {run_['timing']['compile_s']:.1f} s, "
            f"run {run_['timing']['run_s']:.1f} s.",
        ]
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--out", default="sigma_study.json", help="JSON output path")
    parser.add_argument("--trials", type=int, default=4, help="arm trials")
    parser.add_argument("--iterations", type=int, default=8, help="arm iterations")
    parser.add_argument(
        "--eval-episodes",
        type=int,
        default=2,
        help="arm Monte Carlo episodes per J(theta_L) (does not change learning)",
    )
    parser.add_argument(
        "--scenarios",
        default="NIW,R3,RWR",
        help="comma-separated: NIW, IW, R3, nu=<value>, or RWR (no sample reuse)",
    )
    parser.add_argument("--plate-trials", type=int, default=20)
    parser.add_argument("--plate-iterations", type=int, default=30)
    parser.add_argument("--plate-eval-episodes", type=int, default=50)
    parser.add_argument(
        "--plate-long-steps",
        type=int,
        default=400,
        help="also run the plate with this N (0: skip)",
    )
    parser.add_argument("--skip-arm", action="store_true")
    parser.add_argument("--skip-plate", action="store_true")
    parser.add_argument(
        "--tables", metavar="JSON", help="only print markdown tables of a JSON output"
    )
    args = parser.parse_args(argv)
    if args.tables:
        print(markdown(args.tables))
        return
    scenarios = [name.strip() for name in args.scenarios.split(",") if name.strip()]
    runs = []
    if not args.skip_plate:
        plate = [
            f"trials={args.plate_trials}",
            f"iterations={args.plate_iterations}",
            f"eval_episodes={args.plate_eval_episodes}",
            "episodes=[5]",
            "chunk=0",
        ]
        runs.append(("plate N=20", "configs/fig6.yaml", plate))
        if args.plate_long_steps:
            runs.append(
                (
                    f"plate N={args.plate_long_steps}",
                    "configs/fig6.yaml",
                    plate + [f"steps={args.plate_long_steps}"],
                )
            )
    if not args.skip_arm:
        arm = [
            f"trials={args.trials}",
            f"iterations={args.iterations}",
            f"eval_episodes={args.eval_episodes}",
            "chunk=0",
        ]
        runs.append(("arm N=400", "configs/fig9.yaml", arm))
    report = {"argv": vars(args), "jax": jax.__version__, "runs": {}}
    for label, path, overrides in runs:
        config, state, metrics, timing, reuse = run(path, overrides, scenarios)
        out = analyse(config, state, metrics, reuse)
        result = summarise(config, state, metrics, out, scenarios, reuse)
        checks = numpy_check(config, state, metrics, reuse)
        print_table(label, result, timing, checks)
        report["runs"][label] = {
            "config": path,
            "overrides": overrides,
            "timing": timing,
            "M": config.episodes[0],
            "N": config.steps,
            "gamma": config.gamma,
            "iterations": config.iterations,
            "trials": config.trials,
            "sigma_floor": config.sigma_floor,
            "checks": checks,
            "scenarios": result,
        }
        with open(args.out, "w") as fh:
            json.dump(report, fh, indent=1)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
