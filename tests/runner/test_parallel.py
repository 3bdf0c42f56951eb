"""Sharding trials over devices and processes gives the single-device results.

Each run is a fresh ``python -m r3jax`` process, since the number of CPU
devices and the distributed runtime are fixed when JAX's backend starts.
"""

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).parents[2]
TINY = """\
experiment: fig6
kind: iterated
trials: 3
episodes: [5]
steps: 5
iterations: 3
eval_episodes: 8
nu_grid: [0.0, 0.5, 1.0]
"""


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    path = tmp_path_factory.mktemp("parallel")
    (path / "tiny.yaml").write_text(TINY)
    return path


def _command(workdir, out, *extra):
    return [
        sys.executable,
        "-m",
        "r3jax",
        "run",
        str(workdir / "tiny.yaml"),
        "--out",
        str(workdir / out),
        "--cache-dir",
        str(workdir / "cache"),
        "--quiet",
        *extra,
    ]


def _env():
    return dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")


def _run(workdir, out, *extra):
    result = subprocess.run(
        _command(workdir, out, *extra),
        capture_output=True,
        text=True,
        env=_env(),
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return _arrays(workdir / out)


def _arrays(out):
    with np.load(out / "arrays.npz") as stored:
        return {key: stored[key] for key in stored.files}


@pytest.fixture(scope="module")
def single_device(workdir):
    return _run(workdir, "one", "--devices", "1")


@pytest.fixture(scope="module")
def two_devices(workdir):
    # 3 trials over 2 devices: one padding trial, computed and discarded.
    return _run(workdir, "two", "--devices", "2")


def test_two_devices_match_one_device(single_device, two_devices):
    """Same choices of nu; every array equal up to float32 rounding.

    Not bitwise: XLA vectorises a per-device batch of 2 trials differently
    from a batch of 3, which reorders some float32 sums (measured: at most
    6e-6 absolute in the effective sample sizes, 1e-7 in the returns).
    """
    assert single_device.keys() == two_devices.keys()
    np.testing.assert_array_equal(single_device["M5/nu"], two_devices["M5/nu"])
    for key, value in single_device.items():
        assert value.shape == two_devices[key].shape, key
        np.testing.assert_allclose(
            two_devices[key], value, rtol=1e-5, atol=1e-5, err_msg=key
        )


def test_two_processes_match_one_process(workdir, two_devices):
    """Two local processes on loopback, one CPU device each, run the sweep
    together; process 0 writes; the result is bitwise that of one process
    with the same two-device mesh."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    procs = [
        subprocess.Popen(
            _command(
                workdir,
                "multi",
                "--devices",
                "2",
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(rank),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=_env(),
        )
        for rank in range(2)
    ]
    try:
        outputs = [proc.communicate(timeout=300) for proc in procs]
    finally:
        for proc in procs:
            proc.kill()
    for proc, (_, stderr) in zip(procs, outputs, strict=True):
        assert proc.returncode == 0, stderr[-3000:]
    multi = _arrays(workdir / "multi")
    assert multi.keys() == two_devices.keys()
    for key, value in two_devices.items():
        np.testing.assert_array_equal(multi[key], value, err_msg=key)


def test_more_devices_than_exist_is_a_config_error(workdir):
    # On the CPU r3jax creates the devices asked for, unless the user fixed
    # their number, as here.
    env = _env()
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    result = subprocess.run(
        _command(workdir, "many", "--devices", "3"),
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert result.returncode == 2
    assert "'devices'" in result.stderr and "available" in result.stderr
    assert not (workdir / "many").exists()
