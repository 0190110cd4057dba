"""The guards in-process: the directory lock, stop requests, finiteness per member."""

import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmjax.infra.guards import (
    DirectoryLocked,
    StopRequested,
    check_stop,
    exclusive,
    finite_per_member,
    install_stop_handlers,
)


def test_a_held_directory_is_refused_and_released(tmp_path):
    with exclusive(tmp_path / "run") as held:
        assert (held / ".lock").read_text().strip() == str(os.getpid())
        with pytest.raises(DirectoryLocked, match=f"PID {os.getpid()}"):
            with exclusive(tmp_path / "run"):
                pass
    with exclusive(tmp_path / "run"):  # released on exit
        pass


def test_a_signal_becomes_a_stop_request_at_the_next_safe_point():
    uninstall = install_stop_handlers()
    try:
        check_stop()  # nothing asked yet
        os.kill(os.getpid(), signal.SIGTERM)
        with pytest.raises(StopRequested) as stop:
            check_stop()
        assert stop.value.exit_code == 143
    finally:
        uninstall()
    check_stop()  # forgotten: later safe points in this process go on


def test_finite_per_member():
    tree = {
        "a": jnp.array([[1.0, 2.0], [jnp.nan, 0.0], [3.0, 4.0]]),
        "b": jnp.array([1.0, 1.0, jnp.inf]),
    }
    np.testing.assert_array_equal(jax.jit(finite_per_member)(tree), [True, False, False])
