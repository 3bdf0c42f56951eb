"""The improver that refits every subsystem on the buffer, which R^3
(:mod:`r3jax.learn.r3`) and R^3-basis (:mod:`r3jax.learn.r3_basis`) share.

Per update and subsystem, :func:`subsystem_improver` gathers what a refit
reads (:class:`SubsystemData`): the episodes to fit on (the buffer, ``D^L``
alone, or RWR-best's :func:`best_episodes`), the importance weights ``w =
P(d; theta_L) / P(d; theta_l)`` toward the current policy, the EM weights
``R'(d)``, each dataset's age (:func:`dataset_ages`) and the IWCV folds over
the buffer (:func:`buffer_folds`). The learner's ``fit_subsystem`` then
scores candidates with :func:`iwcv_curve` (K-fold IWCV, Sec. 3.2), each a
flattening ``nu`` or, for R^3-age, one per dataset, ``nu_l = nu0
rho^(L-1-l)`` (:func:`dataset_flattening`; Sec. 3.1's "different for each
``D^l``", docs/design.md, D19); it reports them with
:func:`reported_scores` and refits ``theta_{L+1} = AIW(nu)`` with
:func:`refit` (Eq. (7)).
"""

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from r3jax.core.aiw import (
    effective_sample_size,
    fit_from_stats,
    flattened_log_weights,
    log_em_weights,
)
from r3jax.core.iwcv import (
    blocked_fold_order,
    blocked_stratified_folds,
    iwcv_scores_from_stats,
    stratified_folds,
)
from r3jax.core.policy import GaussianPolicy
from r3jax.core.returns import clamped, score_reference, update_em_weights
from r3jax.core.stats import EpisodeStats, trajectory_log_likelihood
from r3jax.learn.base import LearnerConfig, newest_dataset, per_subsystem
from r3jax.learn.buffer import Buffer
from r3jax.learn.loop import Improver


def dataset_ages(buffer: Buffer) -> jax.Array:
    """R^3-age's exponent of every slot, ``max(L - 1 - l, 0)``: ``[C]`` ints.

    ``L`` is the newest dataset in the buffer. Its own episodes were drawn by
    the current policy ``theta_L``, so their weights are exactly 1 and any
    ``nu`` leaves them alone: the age counts from ``D^{L-1}``, the newest
    off-policy dataset (age 0, like ``D^L``). Empty slots get 0.
    """
    newest = jnp.max(jnp.where(buffer.mask, buffer.dataset_id, -1))
    age = jnp.where(buffer.mask, newest - 1 - buffer.dataset_id, 0)
    return jnp.maximum(age, 0)


def dataset_flattening(nu0: jax.Array, rho: jax.Array, ages: jax.Array) -> jax.Array:
    """R^3-age's per-episode flattening ``nu_l = nu0 rho^(L-1-l)``: ``[..., C]``.

    ``ages``: ``[C]`` from :func:`dataset_ages`. ``nu0`` and ``rho`` are
    scalars or broadcast against ``ages`` (``[G, 1, 1]`` and ``[1, R, 1]``
    give the whole ``[G, R, C]`` grid). ``rho = 1`` is R^3's common ``nu``;
    ``nu0 = 0`` is NIW for every ``rho``.
    """
    rho = jnp.asarray(rho)
    ages = ages.astype(rho.dtype)
    # rho^age as exp(age log rho), the log taken once per rho: a pow per
    # slot, at every iteration of every scenario and trial, was a tenth of
    # the improver's time in a Fig. 6 cell (benchmarks/README.md,
    # "Measurements behind code choices"). rho = 1 gives exactly 1.
    decay = jnp.where(ages == 0, 1.0, jnp.exp(ages * jnp.log(rho)))
    return nu0 * decay


def best_episodes(em_weights: jax.Array, use: jax.Array, n: jax.Array) -> jax.Array:
    """The ``[C]`` mask of the ``n`` used episodes with the largest ``R'(d)``.

    The selection of RWR-best, the reuse heuristic of PoWER (Kober and
    Peters; the paper's ref. [6]): keep the ``n`` best episodes of the whole
    history and regress on them with their EM weights alone. ``n`` is traced;
    ``n <= 0`` keeps all of ``use``, and so does ``n`` beyond its count. Ties
    in ``R'`` go to the later slot (the newer dataset, the nearer to the
    current policy), so the choice is deterministic.

    Args:
      em_weights: ``[C]`` EM weights ``R'(d)`` of one subsystem, or values in
        their order (the returns, under ``return_transform: exp``).
      use: ``[C]`` booleans, the episodes to choose from.
      n: int, how many to keep.
    """
    slots = em_weights.shape[0]
    score = jnp.where(use, em_weights, -jnp.inf)
    # Largest R' first; among equal R', the latest slot first. Not a sort:
    # one per subsystem, scenario and trial at every iteration was a tenth of
    # a Fig. 6 run (benchmarks/README.md, "Where the run phase goes"), even
    # where n = 0. Instead the n-th largest (R', slot) pair is found bit by
    # bit, counting the slots at or above a candidate, on an unsigned key
    # that orders like the float (NaN last, as a sort puts it; -0 = +0).
    bits = jnp.finfo(score.dtype).bits
    uint = jnp.dtype(f"uint{bits}")
    score = jnp.where(score == 0, jnp.zeros_like(score), score)
    raw = jax.lax.bitcast_convert_type(score, uint)
    top_bit = uint.type(1 << (bits - 1))
    key = jnp.where(raw >= top_bit, ~raw, raw | top_bit)
    key = jnp.where(jnp.isnan(score), uint.type(0), key)
    slot = jnp.arange(slots, dtype=jnp.int32)
    count = jnp.clip(n, 1, slots).astype(jnp.int32)

    def largest_at_least(values, eligible, needed, width, dtype):
        # The largest t with #{eligible & values >= t} >= needed.
        def bit(i, t):
            shift = jnp.asarray(width - 1 - i, dtype)
            candidate = t | jnp.left_shift(dtype.type(1), shift)
            enough = jnp.sum(eligible & (values >= candidate)) >= needed
            return jnp.where(enough, candidate, t)

        return jax.lax.fori_loop(0, width, bit, dtype.type(0))

    threshold = largest_at_least(key, True, count, bits, uint)
    above = key > threshold
    tied = key == threshold
    needed = count - jnp.sum(above, dtype=jnp.int32)
    width = max(1, (slots - 1).bit_length())
    last = largest_at_least(slot, tied, needed, width, jnp.dtype(jnp.int32))
    keep = above | (tied & (slot >= last))
    return use & ((n <= 0) | keep)


class SubsystemData(NamedTuple):
    """One subsystem's buffer as an improvement step reads it: ``[C, ...]`` leaves.

    What every refit of Eq. (7) and every IWCV curve of Sec. 3.2 needs, built
    once per step by :func:`subsystem_improver`.
    """

    stats: EpisodeStats  # gram [C, b, b], cross [C, b], sq [C], steps [C]
    # [C] what IWCV scores: the untransformed returns R(d) less score_offset
    returns: jax.Array
    em_weights: jax.Array  # [C] EM weights R'(d) of this update: the regressions'
    log_p_behaviour: jax.Array  # [C] log P(d; theta_l) of the generating policy
    log_w: jax.Array  # [C] log w(d) = log P(d; theta_L) - log P(d; theta_l)
    use: jax.Array  # [C] bool: the episodes to fit on (hp.reuse, hp.best_n)
    fold_ids: jax.Array  # [C] int: each slot's IWCV fold
    ages: jax.Array  # [C] int: R^3-age's exponents (dataset_ages)
    # [K, C/K] int: the slots of each fold, when the folds are the loop
    # buffer's (blocked_fold_order); IWCV then finds fold maxima by rows.
    fold_order: jax.Array | None = None
    # [] the constant taken off the returns IWCV scores (score_reference):
    # choose on the scores of ``returns``, report them plus this.
    score_offset: jax.Array | float = 0.0
    clamped: jax.Array | float = 0.0  # [] share of D^L's returns Eq. (9) clamped


def iwcv_curve(
    config: LearnerConfig, data: SubsystemData, candidates: jax.Array, sigma_floor
) -> jax.Array:
    """The K-fold IWCV scores ``[G']`` of AIW at each row of ``candidates``.

    ``candidates``: ``[G']`` flattenings, or ``[G', C]`` with one ``nu`` per
    episode (R^3-age). Episodes outside ``data.use`` are neither fitted nor
    validated.
    """
    return iwcv_scores_from_stats(
        data.stats,
        data.em_weights,
        data.returns,
        data.log_p_behaviour,
        data.log_w,
        data.fold_ids,
        candidates,
        num_folds=config.folds,
        normalizer=config.normalizer,
        mask=data.use,
        sigma_floor=sigma_floor,
        fold_order=data.fold_order,
    )


def reported_scores(config: LearnerConfig, data: SubsystemData, scores: jax.Array):
    """IWCV scores of ``data.returns`` as scores of the untransformed returns:
    plus ``data.score_offset`` (under ``exp``; ``paper`` leaves them as
    computed, bit for bit)."""
    if config.return_transform == "exp":
        return scores + data.score_offset
    return scores


def refit(data: SubsystemData, nu: jax.Array, sigma_floor):
    """``theta_{L+1} = AIW(nu)`` on ``data.use``, with the weights' sizes.

    ``nu``: a scalar or ``[C]``. Returns ``(k [b], sigma [], ess [], em_ess
    [])``: the fit of Eq. (7) and the effective sample sizes of the flattened
    weights ``w^nu`` and of the regression weights ``R' w^nu``.
    """
    k, sigma = fit_from_stats(
        data.stats, data.em_weights, data.log_w, nu, data.use, sigma_floor
    )
    ess = effective_sample_size(flattened_log_weights(data.log_w, nu), data.use)
    em_ess = effective_sample_size(
        log_em_weights(data.em_weights, data.log_w, nu), data.use
    )
    return k, sigma, ess, em_ess


def buffer_folds(
    key: jax.Array, buffer: Buffer, config: LearnerConfig
) -> tuple[jax.Array, jax.Array | None]:
    """``stratified_folds(key, buffer.dataset_id, K)`` of the loop's buffer,
    and the slots of each fold ``[K, C/K]`` (``None`` off that layout).

    The loop's layout (:func:`r3jax.learn.buffer.empty_buffer`: slot ``i``
    holds dataset ``i // M``) gives the same fold ids by blocks of ``M``
    (:func:`r3jax.core.iwcv.blocked_stratified_folds`), without a sort.
    """
    slots, m, k = buffer.dataset_id.shape[0], config.episodes, config.folds
    if slots % m:
        return stratified_folds(key, buffer.dataset_id, k), None
    datasets = slots // m
    return (
        blocked_stratified_folds(key, datasets, m, k),
        blocked_fold_order(key, datasets, m, k),
    )


def subsystem_improver(
    config: LearnerConfig,
    fit_subsystem: Callable[[SubsystemData, Any], tuple[tuple, Any]],
    reads_folds: Callable[[Any], jax.Array] | None = None,
) -> Improver:
    """A stateless improver that refits every subsystem on its own.

    Per step: the episodes to use (the whole buffer, or ``D^L`` alone when
    ``hp.reuse`` is off; then the ``hp.best_n`` of largest ``R'(d)``), one
    draw of stratified folds shared by the subsystems (over the loop's buffer
    layout, slot ``i`` holding dataset ``i // M``), and per subsystem the
    importance weights toward the current policy; then ``fit_subsystem(data,
    hp) -> ((k [b], sigma []), info)`` under ``jax.vmap`` over subsystems, so
    ``info``'s leaves gain a leading ``[A]``. ``hp`` is R^3's
    :class:`r3jax.learn.r3.Hyperparams`. R^3 (:func:`r3jax.learn.r3.r3_improver`)
    and R^3-basis (:mod:`r3jax.learn.r3_basis`) are such improvers.

    The EM weights are ``config.return_transform``'s
    (:func:`r3jax.core.returns.update_em_weights`): under ``exp`` they are
    remade over the episodes the step fits on, per subsystem, RWR-best's
    selection ranks by the returns (which order those weights), and IWCV
    scores the returns less their largest (``data.score_offset``;
    :func:`r3jax.core.returns.score_reference`).

    ``reads_folds(hp)``, a traced bool, says whether ``fit_subsystem`` reads
    the folds this step (``None``: always). Where it is false the folds are
    not drawn, and where ``hp.best_n <= 0`` the selection of the best
    episodes is skipped: both are ``lax.cond`` s, branches wherever ``hp`` is
    not batched (:func:`r3jax.learn.loop.make_scenario_loop`'s
    ``improve_in_turn``), so NIW and IW beside R^3 do not pay for them.
    """

    def draw_folds(key, buffer):
        return buffer_folds(key, buffer, config)

    def no_folds(key, buffer):
        # Zeros shaped like draw_folds' output; nothing reads them.
        shapes = jax.eval_shape(draw_folds, key, buffer)
        return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

    transform = config.return_transform

    def improve(key, buffer: Buffer, policy: GaussianPolicy, learner, hp):
        newest = newest_dataset(buffer)
        use = jnp.where(hp.reuse, buffer.mask, newest)
        if not config.iwcv:
            fold_ids, fold_order = jnp.zeros(buffer.dataset_id.shape, jnp.int32), None
        elif reads_folds is None:
            fold_ids, fold_order = draw_folds(key, buffer)
        else:
            fold_ids, fold_order = jax.lax.cond(
                reads_folds(hp), draw_folds, no_folds, key, buffer
            )
        ages = dataset_ages(buffer)

        def keep_all(em_weights, use, n):
            return use  # what best_episodes gives for n <= 0

        def one_subsystem(k, sigma, stats, returns, collected, log_p_behaviour):
            # RWR-best keeps the episodes of largest R'(d): under exp, whose
            # weights depend on the episodes kept, of largest R(d), the same
            # order.
            ranked = returns if transform == "exp" else collected
            fitted = jax.lax.cond(
                hp.best_n > 0, best_episodes, keep_all, ranked, use, hp.best_n
            )
            offset = score_reference(transform, config.normalizer, returns, fitted)
            if transform == "paper":
                share_clamped = jnp.sum(newest & clamped(returns)) / jnp.maximum(
                    jnp.sum(newest), 1
                )
            else:
                share_clamped = jnp.zeros((), returns.dtype)
            data = SubsystemData(
                stats=stats,
                returns=returns - offset if transform == "exp" else returns,
                em_weights=update_em_weights(transform, returns, fitted, collected),
                log_p_behaviour=log_p_behaviour,
                log_w=trajectory_log_likelihood(stats, k, sigma) - log_p_behaviour,
                use=fitted,
                fold_ids=fold_ids,
                ages=ages,
                fold_order=fold_order,
                score_offset=offset,
                clamped=share_clamped.astype(returns.dtype),
            )
            return fit_subsystem(data, hp)

        per_sub = per_subsystem(
            (buffer.stats, buffer.returns, buffer.em_weights, buffer.log_p_behaviour)
        )
        (k_next, sigma_next), info = jax.vmap(one_subsystem)(
            policy.k, policy.sigma, *per_sub
        )
        return GaussianPolicy(k_next, sigma_next), learner, info

    def init(policy: GaussianPolicy, hp):
        return ()

    return Improver(init, improve)


__all__ = [
    "SubsystemData",
    "best_episodes",
    "buffer_folds",
    "dataset_ages",
    "dataset_flattening",
    "iwcv_curve",
    "refit",
    "reported_scores",
    "subsystem_improver",
]
