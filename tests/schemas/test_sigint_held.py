"""schemas.cli_exit.sigint_held: a Ctrl-C waits until the calls it covers are done."""

from __future__ import annotations

import os
import signal

import pytest

from schemas.cli_exit import sigint_held


def test_a_ctrl_c_inside_waits_for_the_end_of_the_block() -> None:
    done = []
    with pytest.raises(KeyboardInterrupt), sigint_held():
        os.kill(os.getpid(), signal.SIGINT)
        done.append("after the signal")  # not interrupted here
    assert done == ["after the signal"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_without_a_ctrl_c_nothing_happens() -> None:
    with sigint_held():
        pass
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
