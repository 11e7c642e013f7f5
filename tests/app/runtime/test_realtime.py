"""Real-time scheduling of the latency-critical threads (`app.runtime.realtime`, `ServerConfig.realtime_priority`).

Whether the OS grants SCHED_FIFO depends on the machine (root, CAP_SYS_NICE, RLIMIT_RTPRIO): `_permitted()` asks
it once in a throwaway thread, and the tests expect what the OS decided. The refusal path is exercised for real:
a child process gives up CAP_SYS_NICE and its rtprio limit, then asks (the kernel answers EPERM).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from app.runtime import realtime
from app.runtime.config import ServerConfig

pytestmark = pytest.mark.skipif(not realtime.supported(), reason="per-thread real-time class is Linux's")

ROOT = Path(__file__).resolve().parents[3]


def _in_thread(fn):
    out: list = []
    th = threading.Thread(target=lambda: out.append(fn()), name="rt-probe")
    th.start()
    th.join(10.0)
    return out[0] if out else None


def _permitted() -> bool:
    return _in_thread(lambda: realtime.request(0, "probe", 1)).refused == ""


# A child that drops CAP_SYS_NICE from its capability sets (capset: this thread and those it starts) and its
# RLIMIT_RTPRIO to 0, so that the kernel refuses SCHED_FIFO with EPERM even to root; then it runs CODE.
_UNPRIVILEGED = r"""
import ctypes, json, os, resource, sys
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
class Header(ctypes.Structure):
    _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]
class Data(ctypes.Structure):
    _fields_ = [("effective", ctypes.c_uint32), ("permitted", ctypes.c_uint32), ("inheritable", ctypes.c_uint32)]
libc = ctypes.CDLL(None, use_errno=True)
header, data = Header(0x20080522, 0), (Data * 2)()
assert libc.capget(ctypes.byref(header), data) == 0, ctypes.get_errno()
CAP_SYS_NICE = 23
for d in data[:1]:
    d.effective &= ~(1 << CAP_SYS_NICE)
    d.permitted &= ~(1 << CAP_SYS_NICE)
    d.inheritable &= ~(1 << CAP_SYS_NICE)
assert libc.capset(ctypes.byref(header), data) == 0, ctypes.get_errno()
import logging
records = []  # the warnings logged
class Keep(logging.Handler):
    def emit(self, record):
        if record.levelno >= logging.WARNING:
            records.append(record.getMessage())
logging.getLogger().addHandler(Keep())
"""


def _run_unprivileged(code: str, timeout: float = 240.0) -> dict:
    """Run `code` in the child above; returns the JSON object its last line printed."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-c", _UNPRIVILEGED + code],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_a_granted_request_puts_the_thread_in_sched_fifo_and_says_so():
    if not _permitted():
        pytest.skip("this machine refuses SCHED_FIFO (see the refusal tests below)")

    def ask():
        got = realtime.request(0, "worker", 7)
        return got, os.sched_getscheduler(0), os.sched_getparam(0).sched_priority

    got, policy, priority = _in_thread(ask)
    assert (got.policy, got.priority, got.requested, got.refused) == ("SCHED_FIFO", 7, 7, "")
    assert policy == os.SCHED_FIFO and priority == 7  # what the OS says, not only our record


def test_priority_zero_asks_for_nothing_and_reports_the_ordinary_class():
    got = _in_thread(lambda: realtime.request(0, "worker", 0))
    assert (got.policy, got.priority, got.requested, got.refused) == ("SCHED_OTHER", 0, 0, "")


def test_a_thread_started_by_a_real_time_thread_can_go_back_to_the_ordinary_class():
    if not _permitted():
        pytest.skip("this machine refuses SCHED_FIFO")

    def parent():
        realtime.request(0, "loop", 5)
        # a thread inherits its creator's class: the child starts in SCHED_FIFO, then leaves it
        return _in_thread(lambda: (os.sched_getscheduler(0), realtime.ordinary("child")))

    inherited, after = _in_thread(parent)
    assert inherited == os.SCHED_FIFO
    assert (after.policy, after.priority) == ("SCHED_OTHER", 0)


@pytest.mark.parametrize("bad", [-1, 100, 2.5, True, "10"])
def test_bad_priorities_are_named(bad):
    with pytest.raises(
        ValueError, match=r"server\.realtime_priority: expected an integer 0\.\.99 \(0: off\)"
    ):
        ServerConfig(realtime_priority=bad)
    with pytest.raises(ValueError, match=r"priority: expected an integer 0\.\.99"):
        realtime.request(0, "x", bad)


def test_a_refused_request_keeps_normal_priority_and_logs_one_line_with_how_to_grant_it():
    out = _run_unprivileged(
        r"""
import threading
from app.runtime import realtime
stop = threading.Event()
threads = [threading.Thread(target=stop.wait, name=n) for n in ("loop", "reader")]
for t in threads:
    t.start()
got = realtime.promote(threads, 10)
realtime.log_refusals(got)
policies = [os.sched_getscheduler(t.native_id) for t in threads]
stop.set()
print(json.dumps({"got": [p.as_dict() for p in got], "os": policies, "records": records}))
"""
    )
    assert [g["thread"] for g in out["got"]] == ["loop", "reader"]
    for g in out["got"]:
        assert g["policy"] == "SCHED_OTHER" and g["priority"] == 0 and g["requested"] == 10
        assert g["refused"].startswith("EPERM"), g
    assert out["os"] == [os.SCHED_OTHER, os.SCHED_OTHER]
    assert len(out["records"]) == 1, out["records"]  # one line for all the threads refused
    line = out["records"][0]
    assert "loop, reader" in line and "CAP_SYS_NICE" in line and "rtprio" in line
    assert "realtime_priority = 0" in line


@pytest.mark.slow
def test_a_refused_session_runs_at_normal_priority_and_its_summary_says_why():
    out = _run_unprivileged(
        r"""
from app.runtime.build import build_demo
from app.runtime.session import SessionOptions
from tests.support import wait_until
session = build_demo(seed=2, options=SessionOptions(headless=True), operator=False)
session.start()
try:
    wait_until(lambda: session.summary()["frames"] >= 3, 120.0, "tracking frames")
finally:
    session.stop()
s = session.summary()
print(json.dumps({"scheduling": s["scheduling"], "world": s["world_scheduling"], "error": s["error"],
                  "frames": s["frames"], "records": [r for r in records if "real-time" in r]}))
"""
    )
    assert out["error"] is None and out["frames"] >= 3  # the session runs on at normal priority
    names = {"breastnav-tracking", "breastnav-link-reader", "breastnav-link-heartbeat"}
    assert set(out["scheduling"]) == names
    for name, p in out["scheduling"].items():
        assert p["policy"] == "SCHED_OTHER" and p["refused"].startswith("EPERM"), (name, p)
    assert out["world"]["device-sim"]["refused"].startswith("EPERM")
    assert len(out["records"]) == 1, out["records"]
    assert all(n in out["records"][0] for n in names)


@pytest.mark.slow
@pytest.mark.parametrize("priority", [10, 0])
def test_the_tracking_thread_reports_the_class_the_os_gave_it(priority):
    from app.runtime.build import build_demo
    from app.runtime.session import SessionOptions
    from tests.support import wait_until

    permitted = _permitted()
    session = build_demo(
        seed=2,
        options=SessionOptions(headless=True, server=ServerConfig(port=0, realtime_priority=priority)),
        operator=False,
    )
    session.start()
    try:
        wait_until(lambda: session.summary()["frames"] >= 3, 60.0, "tracking frames")
        by_name = {t.name: t for t in threading.enumerate()}
        live = {
            name: os.sched_getscheduler(by_name[name].native_id)
            for name in ("breastnav-tracking", "breastnav-link-reader", "breastnav-link-heartbeat")
        }
        # work the tracking thread starts (an FE build, a re-segmentation) runs in the ordinary class: a worker
        # spawned from a thread in the tracking thread's class
        seen: list[int] = []

        def spawn_from_loop_class():
            realtime.request(0, "like-tracking", priority)
            session._spawn(lambda: seen.append(os.sched_getscheduler(0)), "probe")

        _in_thread(spawn_from_loop_class)
        wait_until(lambda: seen, 10.0, "the spawned worker")
    finally:
        session.stop()
    s = session.summary()
    granted = permitted and priority > 0
    want = "SCHED_FIFO" if granted else "SCHED_OTHER"
    assert set(s["scheduling"]) == set(live)
    for name, policy in live.items():
        rec = s["scheduling"][name]
        assert policy == (os.SCHED_FIFO if granted else os.SCHED_OTHER), name
        assert rec["policy"] == want and rec["priority"] == (priority if granted else 0), (name, rec)
        assert rec["requested"] == priority
    # the simulated room stands in for hardware with its own clock: its device simulator gets the same class
    assert s["world_scheduling"]["device-sim"]["policy"] == want
    assert seen == [os.SCHED_OTHER]


@pytest.mark.slow
@pytest.mark.parametrize("priority", [10, 0])
def test_the_display_threads_run_below_tracking_in_the_real_time_class_when_it_is_granted(priority):
    from app.runtime.build import build_demo
    from app.runtime.session import DISPLAY_PRIORITY, SessionOptions
    from tests.support import wait_until

    granted = _permitted() and priority > 0
    session = build_demo(
        seed=2,
        options=SessionOptions(server=ServerConfig(port=0, observe_port=0, realtime_priority=priority)),
        operator=False,
    )
    session.start()
    try:
        wait_until(lambda: session.summary()["frames"] >= 3, 60.0, "tracking frames")
        publishers = [v._thread for v in session.viewers]
        got = [
            (os.sched_getscheduler(t.native_id), os.sched_getparam(t.native_id).sched_priority)
            for t in publishers
        ]
        tracking = next(t for t in threading.enumerate() if t.name == "breastnav-tracking")
        track = (
            os.sched_getscheduler(tracking.native_id),
            os.sched_getparam(tracking.native_id).sched_priority,
        )
    finally:
        session.stop()
    assert len(publishers) == 2
    if granted:
        assert got == [(os.SCHED_FIFO, DISPLAY_PRIORITY)] * 2 and track == (os.SCHED_FIFO, priority)
        assert session.summary()["scheduling"]["viewer-publisher"]["priority"] == DISPLAY_PRIORITY
    else:  # nothing asked (or refused): the publishers stay ordinary, lowered by display_nice
        assert got == [(os.SCHED_OTHER, 0)] * 2 and track == (os.SCHED_OTHER, 0)
        assert "viewer-publisher" not in session.summary()["scheduling"]
