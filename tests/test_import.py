"""``import r3jax`` changes no global setting; ``r3jax.configure_cpu()`` does.

Each case runs in a fresh Python process with an environment it sets up, since
XLA reads ``XLA_FLAGS`` once per process and jaxlib its log level on import.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).parents[1]
SETTINGS = ("XLA_FLAGS", "TF_CPP_MIN_LOG_LEVEL")


def _env(**settings: str) -> dict[str, str]:
    """This process's environment without the settings under test, plus these."""
    env = {k: v for k, v in os.environ.items() if k not in SETTINGS}
    env["PYTHONPATH"] = str(REPO)
    env.update(settings)
    return env


def _python(code: str, env: dict[str, str]) -> dict:
    """Run ``code`` in a new process; it prints one JSON object last."""
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


# The last line of a subprocess's code: print the settings as JSON.
REPORT = """
import json, os
names = ("XLA_FLAGS", "TF_CPP_MIN_LOG_LEVEL")
print(json.dumps({name: os.environ.get(name) for name in names}))
"""


@pytest.mark.parametrize(
    "given",
    [
        {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"},
        {"TF_CPP_MIN_LOG_LEVEL": "2"},
        {"XLA_FLAGS": "", "TF_CPP_MIN_LOG_LEVEL": "0"},
    ],
)
def test_import_leaves_given_settings_alone(given):
    code = "import r3jax, r3jax.runner.cli\n" + REPORT
    after = _python(code, _env(**given))
    for name, value in given.items():
        assert after[name] == value, name


def test_import_adds_nothing_to_what_jax_itself_sets():
    # ``import jax`` sets TF_CPP_MIN_LOG_LEVEL to its own default when unset.
    plain = _python("import jax\n" + REPORT, _env())
    after = _python("import r3jax, r3jax.runner.cli\n" + REPORT, _env())
    assert after == plain
    assert after["XLA_FLAGS"] is None


def test_import_does_not_start_the_backend():
    code = """
    import json
    import r3jax
    from r3jax._xla import _backend_started
    print(json.dumps(_backend_started()))
    """
    assert _python(code, _env()) is False


def test_configure_cpu_sets_the_flags_and_the_log_level():
    code = """
    import json, os, warnings
    warnings.simplefilter("error")
    import jax
    import r3jax
    from r3jax._xla import _accelerator_plugin_installed
    applied = r3jax.configure_cpu()
    jax.numpy.ones(1).block_until_ready()  # the flags parse
    print(json.dumps({
        "applied": applied,
        "accelerator": _accelerator_plugin_installed(),
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", "").split(),
        "TF_CPP_MIN_LOG_LEVEL": os.environ.get("TF_CPP_MIN_LOG_LEVEL"),
    }))
    """
    out = _python(code, _env())
    cpu_only = not out["accelerator"]
    assert out["applied"] == {
        "no_fusion_emitters": True,
        "llvm_o2": cpu_only,
        "quiet_log": True,
    }
    assert "--xla_cpu_use_fusion_emitters=false" in out["XLA_FLAGS"]
    assert ("--xla_backend_optimization_level=2" in out["XLA_FLAGS"]) == cpu_only
    assert out["TF_CPP_MIN_LOG_LEVEL"] == "3"


def test_configure_cpu_keeps_what_the_user_set():
    given = {
        "XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true "
        "--xla_backend_optimization_level=3",
        "TF_CPP_MIN_LOG_LEVEL": "0",
    }
    code = """
    import warnings
    warnings.simplefilter("error")
    import r3jax
    applied = r3jax.configure_cpu()
    assert not any(applied.values()), applied
    """
    after = _python(textwrap.dedent(code) + REPORT, _env(**given))
    assert after == given


def test_configure_cpu_after_the_backend_started_warns_once():
    code = """
    import json, warnings
    import jax
    import r3jax
    jax.numpy.ones(1).block_until_ready()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first = r3jax.configure_cpu()
        second = r3jax.configure_cpu()
    print(json.dumps({
        "first": first,
        "second": second,
        "messages": [str(w.message) for w in caught],
        "categories": [w.category.__name__ for w in caught],
    }))
    """
    out = _python(code, _env())
    for applied in (out["first"], out["second"]):
        assert not applied["no_fusion_emitters"] and not applied["llvm_o2"]
    assert out["categories"] == ["RuntimeWarning"]
    assert "XLA_FLAGS" in out["messages"][0]
    assert "configure_cpu()" in out["messages"][0]


def test_configure_cpu_quiets_the_cache_load_error(tmp_path):
    """On machines where loading a cached CPU executable logs a spurious error
    (openxla/xla#44565), configure_cpu() hides it even after ``import jax``."""
    code = f"""
    import json, sys
    import jax
    import r3jax
    if sys.argv[1] == "configure":
        r3jax.configure_cpu()
    jax.config.update("jax_compilation_cache_dir", {str(tmp_path)!r})
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    print(json.dumps(float(jax.jit(lambda x: jax.numpy.sin(x) * 2)(1.0))))
    """

    def stderr(mode):
        done = subprocess.run(
            [sys.executable, "-c", textwrap.dedent(code), mode],
            env=_env(),
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        return done.stderr

    stderr("fill")  # compiles and stores the entry
    if "prefer-no-gather" not in stderr("plain"):
        pytest.skip("XLA logs no error on a cache load on this machine")
    assert "prefer-no-gather" not in stderr("configure")


def test_the_runner_modules_do_not_import_optax():
    """A run of R^3's family alone does not pay for importing optax
    (:mod:`r3jax.learn.families.pg` and ``.pgpe`` import their learners
    where they build them; tests/runner/test_learners.py runs those)."""
    code = """
    import json, sys
    from r3jax.learn import family
    from r3jax.runner import cells, cli, kind, plots, stages
    from r3jax.runner.kinds import iterated, one_step
    family.builtin()
    print(json.dumps("optax" in sys.modules))
    """
    assert _python(code, _env()) is False
