"""The one guarded call: a slow or failing gate/LFP falls back (with the reason) or raises for the engine,
and the gate and the LFP of one request share one budget."""

from __future__ import annotations

import re
import threading
import time

import pytest
from steer_fakes import FakeLFP
from steer_fakes import obs

from vlasteer.deploy.steering import CallGuard
from vlasteer.deploy.steering import SteerConfig
from vlasteer.deploy.steering import Steerer
from vlasteer.rollouts.language_sources import LanguageSourceError


def _boom() -> None:
    raise ValueError("boom")


def test_without_a_budget_the_call_runs_inline_and_errors_pass_through():
    guard = CallGuard()
    assert guard.remaining_s() is None
    with guard.budget():
        assert guard.remaining_s() is None  # no budget_ms: no limit
        assert guard.call("LFP", lambda: threading.current_thread().name, lambda why: "fb") == (
            threading.current_thread().name
        )
        with pytest.raises(ValueError, match="boom"):  # not wrapped, not swallowed
            guard.call("LFP", _boom, lambda why: "fb")


def test_fallback_answers_a_failure_and_says_why():
    guard = CallGuard(500, fallback=True)
    reasons: list[str] = []
    with guard.budget():
        out = guard.call("LFP", _boom, lambda why: reasons.append(why) or "instruction")
    assert out == "instruction"
    assert reasons == ["ValueError: boom"]


def test_an_overrun_falls_back_fast_and_later_calls_do_not_pile_up():
    guard = CallGuard(50, fallback=True)
    release = threading.Event()
    calls: list[int] = []

    def hang() -> str:
        calls.append(1)
        release.wait(10.0)
        return "late"

    try:
        reasons: list[str] = []
        for _ in range(3):
            t0 = time.perf_counter()
            with guard.budget():
                assert guard.call("LFP", hang, lambda why: reasons.append(why) or "fb") == "fb"
            assert time.perf_counter() - t0 < 0.3
        assert len(calls) == 1  # the hung call keeps the one worker; the next ones fail fast
        # the budget left when the call starts: 50 ms, less what a loaded scheduler took before it
        assert re.fullmatch(r"timeout \(did not answer within [1-5]?\d ms\)", reasons[0])
        assert all(
            r == "timeout (still running an earlier call that overran its budget)" for r in reasons[1:]
        )
    finally:
        release.set()


def test_without_fallback_an_overrun_is_a_language_source_error_naming_the_callee():
    guard = CallGuard(30, fallback=False)
    release = threading.Event()
    try:
        with (
            guard.budget(),
            pytest.raises(LanguageSourceError, match=r"^gate did not answer within [1-3]?\d ms$"),
        ):
            guard.call("gate", lambda: release.wait(10.0), lambda why: None)
    finally:
        release.set()


def test_the_gate_and_the_lfp_share_one_budget_per_request():
    lfp = FakeLFP()
    lfp.hang = threading.Event()

    def slow_gate(observations, tasks):
        time.sleep(0.15)
        return [True] * len(tasks)

    steerer = Steerer(lfp, slow_gate, SteerConfig(variant="NR", budget_ms=400))
    try:
        assert steerer.rewrite(obs([0.0]), ["pick"]) == ["pick"]
        rec = steerer.record(0)
        assert rec.steer is True
        assert rec.gate_ms >= 150
        ((step, why),) = rec.fallbacks
        assert step == 0
        prefix = "LFP failed, instruction used: timeout (did not answer within "
        assert why.startswith(prefix)
        assert float(why[len(prefix) :].split(" ms")[0]) <= 400 - 150  # the LFP got what the gate left
        lfp.hang.set()
        lfp.hang = None
        time.sleep(0.1)  # the abandoned call returns and frees the worker
        assert steerer.rewrite(obs([1.0]), ["pick"]) == ["steer: pick @1"]  # a fresh budget per request
    finally:
        if lfp.hang is not None:
            lfp.hang.set()
        steerer.close()


def test_a_refused_gate_leaves_psi_and_gate_time_unset():
    def failing_gate(observations, tasks):
        raise ValueError("no features")

    steerer = Steerer(FakeLFP(), failing_gate, SteerConfig(variant="NR", budget_ms=500))
    assert steerer.rewrite(obs([0.0]), ["pick"]) == ["pick"]
    rec = steerer.record(0)
    assert (rec.steer, rec.psi, rec.gate_ms) == (False, None, None)
    assert rec.fallbacks == [(0, "gate failed, refusing this episode: ValueError: no features")]
    assert steerer.source.gate_score(0) is None


def test_without_fallback_a_failing_gate_is_reported_as_steered_reports_it():
    def failing_gate(observations, tasks):
        raise ValueError("no features")

    steerer = Steerer(FakeLFP(), failing_gate, SteerConfig(variant="NR", fallback=False))
    with pytest.raises(LanguageSourceError, match=r"^gate failed: ValueError: no features$"):
        steerer.rewrite(obs([0.0]), ["pick"])
