"""Regressions in the toolchain that r3jax's results depend on."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest


@pytest.mark.parametrize(("dtype", "rows"), [("float32", 32_769), ("float64", 16_385)])
def test_vmapped_quadratic_form_is_not_miscompiled(dtype, rows):
    """jaxlib 0.10.2 returns wrong sums here on CPU (jax-ml/jax#39103).

    ``jit(vmap(lambda r: sum((A @ r) ** 2)))`` went wrong from 16,385 rows in
    float64 and 32,769 in float32; every residual sum of squares in R^3 has
    this shape. pyproject.toml excludes that release; this test keeps it out.
    Checked against jaxlib 0.10.2: only a 3 x 3 ``A`` shows the bug, and then
    only from row 32,768 (float32) or 16,384 (float64) on, with relative errors
    of 3.45 and 0.98 in the last row; 0.10.1 agrees to 3e-7 and 3e-16.
    """
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 3)).astype(dtype)
    r = rng.normal(size=(rows, 3)).astype(dtype)
    with jax.enable_x64(dtype == "float64"):
        got = jax.jit(jax.vmap(lambda x: jnp.sum((jnp.asarray(a) @ x) ** 2)))(r)
        assert got.dtype == dtype
    expected = np.sum((r.astype(np.float64) @ a.T.astype(np.float64)) ** 2, axis=1)
    np.testing.assert_allclose(got, expected, rtol=1e-4)


def test_installed_jaxlib_is_not_the_miscompiling_release():
    import jaxlib

    assert jaxlib.__version__ != "0.10.2", "jaxlib 0.10.2 miscompiles on CPU"
