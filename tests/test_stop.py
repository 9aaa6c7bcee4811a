"""Graceful stop: the first SIGINT/SIGTERM sets a flag the loops poll; a second one aborts."""

from __future__ import annotations

import signal

import pytest

from vision_mscp.training.stop import StopRequest, exit_code, stopped_exit_status


@pytest.fixture(autouse=True)
def python_sigint_handler():
    """Python's own SIGINT handler, as in a terminal. A process started in the background by a shell
    without job control inherits SIGINT ignored, and Python then installs no handler of its own."""
    before = signal.getsignal(signal.SIGINT)
    if before is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_first_signal_is_recorded_and_the_handlers_come_back(sig, capsys):
    before = signal.getsignal(sig)
    with StopRequest("pretraining") as stop:
        assert stop.signal is None
        signal.raise_signal(sig)
        assert stop.signal == sig and stop.name == signal.Signals(sig).name
        assert "pretraining stops after this step" in capsys.readouterr().err
        with pytest.raises(KeyboardInterrupt, match="^$"):  # the second one aborts (a bare KeyboardInterrupt)
            signal.raise_signal(sig)
    assert signal.getsignal(sig) is before
    assert exit_code(sig) == 128 + sig


def test_the_default_handlers_rule_outside_the_block():
    with StopRequest():
        pass
    with pytest.raises(KeyboardInterrupt, match="^$"):  # Python's own handler: a bare KeyboardInterrupt
        signal.raise_signal(signal.SIGINT)


def test_a_stopped_run_exits_128_plus_the_signal_and_says_how_to_go_on(capsys):
    assert stopped_exit_status({"steps": 5}, "step 5", "vision-mscp pretrain --out R --resume") == 0
    assert capsys.readouterr().err == ""
    assert stopped_exit_status({"stopped_by": "SIGINT"}, "step 5", "vision-mscp pretrain --out R --resume") == 130
    assert capsys.readouterr().err == "SIGINT: checkpoint written at step 5; continue with vision-mscp pretrain --out R --resume\n"
    assert stopped_exit_status({"stopped_by": "SIGTERM"}, "step 5", "x", announce=False) == 143
    assert capsys.readouterr().err == ""
