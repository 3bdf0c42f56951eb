"""Episodic REPS: the weights of reward-weighted regression, tempered by a
bound on the relative entropy of each update (docs/design.md, D25).

Episodic relative entropy policy search (Peters, Muelling and Altun, AAAI
2010; Deisenroth, Neumann and Peters, *A Survey on Policy Search for
Robotics*, 2013, Secs. 2.4.2.2 and 2.4.3) reweights ``E`` episodes of
returns ``R_i`` and sample weights ``q_i`` (``sum_i q_i = 1``: ``1 / E``
without sample reuse, the self-normalised importance weights ``w_i^nu /
sum_j w_j^nu`` with it) by the distribution ``p`` that maximises ``sum_i p_i
R_i`` subject to ``KL(p || q) <= epsilon``,

    p_i = q_i exp(R_i / eta) / sum_j q_j exp(R_j / eta),

whose temperature ``eta > 0`` minimises the dual

    g(eta) = eta epsilon + eta log sum_i q_i exp(R_i / eta).

(``p`` is the survey's ``d``; here ``d`` names an episode.) ``g`` is convex,
with ``g'(eta) = epsilon - KL(p_eta || q)``; the KL falls from ``KL_max =
-log q(best)`` (``q``'s mass on the episodes of largest return) as ``eta ->
0`` to 0 as ``eta -> inf``, so ``eta*`` is where the bound holds with
equality.

Numerics. Every sum is taken in log space with ``max R`` subtracted first:
``g(eta) = eta epsilon + max R + eta log sum_i q_i exp((R_i - max R) /
eta)``, whose exponents are at most 0. ``q`` enters as ``log q``, of any
common scale (normalised here), so unnormalised log importance weights ``nu
log w`` go in as they are. Episodes outside ``mask`` (or with ``q_i = 0``)
take no part: not in ``max R``, the sums, or the weights (``-inf``).

Solver (:func:`reps_temperature`): bisection on the sign of ``g'`` in ``log
eta``, :data:`BISECTION_STEPS` halvings in a ``lax.fori_loop``, from the
bracket ``[eta_hi e^-SPAN, eta_hi]``, ``eta_hi = (max R - min R) / epsilon``
(where ``KL <= (max R - min R) / eta <= epsilon``, so ``g' >= 0``) and
``SPAN`` = :data:`BRACKET_SPAN`. The upper end is returned, so the bound
holds at the returned ``eta`` up to the KL's float error, and ``|log eta -
log eta*| <= SPAN 2^-40 = 2.5e-11``: below float32's resolution, so the
answer is ``eta*`` to float rounding. Two cases have no root, and both the
weights of the limit ``eta -> 0``: with ``epsilon >= KL_max`` the bound
never binds (``g`` increases) and ``eta`` is the bracket's lower end, where
``p`` is ``q`` on the best episodes to float precision; with every return
equal (or one episode) ``p = q`` for any ``eta``, and ``eta = 0``.

Shift and scale: ``R -> a R + c`` (``a > 0``) gives ``eta -> a eta`` and
the same weights, since the bracket scales with the spread of the returns.

Input contract: ``epsilon`` must be positive; a concrete value outside
raises ``ValueError`` naming it, a traced one is not checked (a sweep over
it still compiles), as :mod:`r3jax.core.domains` does.
"""

import math

import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

from r3jax.core.domains import POSITIVE, check_field

#: Halvings of the bisection's bracket in ``log eta``.
BISECTION_STEPS = 40
#: Width of the bracket in ``log eta``: ``eta`` from ``1e-12`` of
#: ``(max R - min R) / epsilon`` to that bound. At its lower end an episode
#: whose return trails the best by float32's resolution of the spread,
#: ``6e-8 (max R - min R)``, weighs ``exp(-6e4 epsilon)`` as much (nothing,
#: for ``epsilon >= 2e-3``), as at ``eta -> 0``.
BRACKET_SPAN = 12 * math.log(10.0)


def check_epsilon(epsilon) -> None:
    """Raise ``ValueError`` unless a concrete ``epsilon`` is positive."""
    check_field("epsilon", epsilon, POSITIVE)


def _prepared(returns: jax.Array, log_q: jax.Array, mask: jax.Array | None):
    """``(support [E], log q normalised [E], R - max R [E], max R [])`` over
    the episodes in ``mask`` with ``q > 0`` (-inf and 0 elsewhere)."""
    returns = jnp.asarray(returns)
    log_q = jnp.asarray(log_q, returns.dtype)
    support = log_q > -jnp.inf
    if mask is not None:
        support &= jnp.asarray(mask, bool)
    top = jnp.max(jnp.where(support, returns, -jnp.inf))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    below = jnp.where(support, returns - top, 0.0)
    total = logsumexp(jnp.where(support, log_q, -jnp.inf), where=support)
    log_q = jnp.where(support, log_q - total, -jnp.inf)
    return support, log_q, below, top


def _exponents(eta, below, log_q, support):
    """``log q_i + (R_i - max R) / eta`` (the best episodes' second term 0,
    the others' ``-inf`` at ``eta = 0``: the limit ``eta -> 0``)."""
    tempered = jnp.where(below == 0, 0.0, below / eta)
    return jnp.where(support, log_q + tempered, -jnp.inf)


def _log_weights(eta, below, log_q, support):
    exponents = _exponents(eta, below, log_q, support)
    total = logsumexp(exponents, where=support)
    return jnp.where(support, exponents - total, -jnp.inf)


def _kl(eta, below, log_q, support):
    log_p = _log_weights(eta, below, log_q, support)
    terms = jnp.exp(log_p) * (log_p - log_q)
    return jnp.sum(jnp.where(support & (log_p > -jnp.inf), terms, 0.0))


def reps_dual(
    eta: jax.Array,
    returns: jax.Array,
    log_q: jax.Array,
    epsilon: jax.Array,
    mask: jax.Array | None = None,
) -> jax.Array:
    """The dual ``g(eta) = eta epsilon + eta log sum_i q_i exp(R_i / eta)``: ``[]``.

    Args:
      eta: the temperature, ``>= 0`` (0: the limit ``max R``).
      returns: ``[E]`` returns ``R_i``.
      log_q: ``[E]`` log sample weights, of any common scale (``-inf``: an
        episode left out); zeros are uniform ``q``.
      epsilon: the KL bound, positive.
      mask: optional ``[E]`` booleans; ``False`` leaves an episode out.

    At least one episode must be in.
    """
    check_epsilon(epsilon)
    support, log_q, below, top = _prepared(returns, log_q, mask)
    exponents = _exponents(eta, below, log_q, support)
    return eta * epsilon + top + eta * logsumexp(exponents, where=support)


def reps_kl(
    eta: jax.Array,
    returns: jax.Array,
    log_q: jax.Array,
    mask: jax.Array | None = None,
) -> jax.Array:
    """``KL(p_eta || q) = sum_i p_i log(p_i / q_i)`` of the weights at ``eta``:
    ``[]``; ``epsilon - g'(eta)``. Arguments as :func:`reps_dual`'s."""
    support, log_q, below, _ = _prepared(returns, log_q, mask)
    return _kl(eta, below, log_q, support)


def reps_temperature(
    returns: jax.Array,
    log_q: jax.Array,
    epsilon: jax.Array,
    mask: jax.Array | None = None,
) -> jax.Array:
    """``eta* = argmin_{eta > 0} g(eta)``, by bisection (module doc): ``[]``.

    Arguments as :func:`reps_dual`'s. 0 when the masked-in returns are all
    equal (every ``eta`` then gives ``p = q``); the bracket's lower end when
    the bound cannot bind (``epsilon >= -log q(best)``).
    """
    check_epsilon(epsilon)
    support, log_q, below, _ = _prepared(returns, log_q, mask)
    spread = -jnp.min(below)  # max R - min R over the support
    epsilon = jnp.asarray(epsilon, below.dtype)
    has_spread = spread > 0
    log_high = jnp.log(jnp.where(has_spread, spread, 1.0) / epsilon)

    def halve(_, bracket):
        low, high = bracket
        middle = 0.5 * (low + high)
        # g'(eta) = epsilon - KL < 0: eta* lies above the middle.
        above = _kl(jnp.exp(middle), below, log_q, support) > epsilon
        return jnp.where(above, middle, low), jnp.where(above, high, middle)

    bracket = (log_high - BRACKET_SPAN, log_high)
    _, high = jax.lax.fori_loop(0, BISECTION_STEPS, halve, bracket)
    return jnp.where(has_spread, jnp.exp(high), 0.0)


def reps_log_weights(
    returns: jax.Array,
    log_q: jax.Array,
    eta: jax.Array,
    mask: jax.Array | None = None,
) -> jax.Array:
    """``log p_i = log q_i + R_i / eta - log sum_j q_j exp(R_j / eta)``: ``[E]``.

    Normalised (``sum p = 1``), ``-inf`` for the episodes left out; ``eta =
    0`` gives the limit ``eta -> 0``, ``q`` on the episodes of largest
    return. Arguments as :func:`reps_dual`'s; the log-space fits of
    :mod:`r3jax.core.aiw` take them as they are.
    """
    support, log_q, below, _ = _prepared(returns, log_q, mask)
    return _log_weights(eta, below, log_q, support)


__all__ = [
    "BISECTION_STEPS",
    "BRACKET_SPAN",
    "check_epsilon",
    "reps_dual",
    "reps_kl",
    "reps_log_weights",
    "reps_temperature",
]
