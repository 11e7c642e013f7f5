"""Real-time scheduling for the latency-critical threads, the way navigation and robot control loops are run.

On a busy computer (a browser drawing WebGL in software, other programs) the OS's fair scheduler shares a core
between the tracking thread and everything else, and a frame waits in its run queue: on the 2-core machine with
four software-rendered pages, 41 ms in the run queue in the loop iterations before a dropped frame. A thread in
Linux's SCHED_FIFO class at any real-time priority runs before every ordinary (SCHED_OTHER) thread on its core
the moment it is runnable, so the tracking loop, the device link's reader and heartbeat and the capture thread
keep the camera's rate and the display waits instead.

Who may: root, a process with CAP_SYS_NICE, or one whose RLIMIT_RTPRIO allows the priority. When the request is
refused the thread stays at normal priority and the session says so once (`log_refusals`: why, and how to grant
it); `ThreadPolicy` records what each thread got, for the summary and the benches.

Safety: a SCHED_FIFO thread that never blocks would starve its core. Every loop promoted here blocks: the
tracking loop in the frame source's `read(timeout)` (the camera's own clock), the link's reader in the serial
port's read timeout, its heartbeat in `Event.wait`, the capture thread in the driver. The kernel's real-time
throttling (`/proc/sys/kernel/sched_rt_runtime_us`, 950 ms of every second by default) leaves the rest to
ordinary threads even if one ran away. Python's GIL stays fair: a real-time thread that holds it is asked to
drop it after the switch interval like any other, and a thread waiting for the GIL sleeps, it does not spin.
"""

from __future__ import annotations

import errno
import logging
import os
import threading
from collections.abc import Iterable
from dataclasses import asdict, dataclass

from app.runtime.config import check_int_range

log = logging.getLogger(__name__)

MAX_PRIORITY = 99
"""The highest SCHED_FIFO priority on Linux (`sched_get_priority_max`)."""

_POLICY_NAMES = {
    getattr(os, name): name
    for name in ("SCHED_OTHER", "SCHED_BATCH", "SCHED_IDLE", "SCHED_FIFO", "SCHED_RR")
    if hasattr(os, name)
}

GRANT_HINT = (
    "run as root, give the interpreter CAP_SYS_NICE (setcap cap_sys_nice+ep on the real python binary) or "
    "allow an rtprio limit (/etc/security/limits.conf: 'USER - rtprio 20', or LimitRTPRIO= in a systemd unit); "
    "server.realtime_priority = 0 turns the request off"
)


@dataclass(frozen=True)
class ThreadPolicy:
    """The scheduling a thread got.

    Attributes:
        thread: the thread's name.
        policy: "SCHED_FIFO", "SCHED_RR", "SCHED_OTHER", ... (what the OS reports after the request), or
            "unknown" where the OS has no per-thread policy.
        priority: its real-time priority (0 for the ordinary classes).
        requested: the real-time priority asked for (0: none asked).
        refused: why the request failed ("" when it was granted or not made).
    """

    thread: str
    policy: str
    priority: int
    requested: int = 0
    refused: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


def supported() -> bool:
    """This OS lets one thread of a process ask for its own real-time class (Linux)."""
    return hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO")


def current_policy(tid: int, name: str, *, requested: int = 0, refused: str = "") -> ThreadPolicy:
    """What the OS says thread `tid` (a native thread id, 0: the caller) runs under now."""
    if not supported():
        return ThreadPolicy(name, "unknown", 0, requested, refused)
    try:
        policy = os.sched_getscheduler(tid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        priority = os.sched_getparam(tid).sched_priority
    except OSError:  # the thread has ended
        return ThreadPolicy(name, "unknown", 0, requested, refused)
    return ThreadPolicy(name, _POLICY_NAMES.get(policy, str(policy)), int(priority), requested, refused)


def request(tid: int, name: str, priority: int, *, reset_on_fork: bool = False) -> ThreadPolicy:
    """Ask for SCHED_FIFO at `priority` (1..99) for thread `tid` (native id, 0: the caller); never raises on a
    refusal (EPERM: no privilege; EINVAL: a priority this system does not offer): the thread keeps its policy
    and `refused` says why. `priority` 0 asks for nothing. `reset_on_fork`: threads and processes it starts begin
    in the ordinary class (SCHED_RESET_ON_FORK; e.g. a thread that launches a browser)."""
    check_int_range("priority", priority, 0, MAX_PRIORITY, " (0: none)")
    if priority == 0:
        return current_policy(tid, name)
    if not supported():
        return ThreadPolicy(name, "unknown", 0, priority, "this OS has no per-thread real-time class")
    try:
        flags = getattr(os, "SCHED_RESET_ON_FORK", 0) if reset_on_fork else 0
        os.sched_setscheduler(tid, os.SCHED_FIFO | flags, os.sched_param(priority))
    except OSError as exc:
        why = errno.errorcode.get(exc.errno or 0, "error") + f": {exc.strerror or exc}"
        return current_policy(tid, name, requested=priority, refused=why)
    return current_policy(tid, name, requested=priority)


def ordinary(name: str) -> ThreadPolicy:
    """Put the calling thread back in the ordinary class (SCHED_OTHER) if it is in a real-time one: a thread
    inherits its creator's class, and work started from a real-time loop (an FE model's build, a
    re-segmentation) must not run before everything else. Never raises."""
    if supported():
        try:
            if os.sched_getscheduler(0) in (os.SCHED_FIFO, getattr(os, "SCHED_RR", os.SCHED_FIFO)):
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError as exc:
            log.debug("thread %s: could not leave the real-time class: %s", name, exc)
    return current_policy(0, name)


def promote(threads: Iterable[threading.Thread], priority: int) -> list[ThreadPolicy]:
    """`request` for each live thread of this process; what each got, in order (threads not yet started or
    already ended are left out)."""
    out = []
    for t in threads:
        tid = t.native_id
        if tid is None or not t.is_alive():
            continue
        out.append(request(tid, t.name, priority))
    return out


def log_refusals(policies: Iterable[ThreadPolicy]) -> str | None:
    """One warning naming the threads whose request was refused, why, and how to grant it (None: none was)."""
    refused = [p for p in policies if p.refused]
    if not refused:
        return None
    text = (
        f"real-time scheduling refused ({refused[0].refused}): {', '.join(p.thread for p in refused)} run at "
        f"normal priority and may lag on a busy computer; to grant it, {GRANT_HINT}"
    )
    log.warning("%s", text)
    return text


def table(policies: Iterable[ThreadPolicy]) -> dict[str, dict]:
    """{thread name: {"policy", "priority", "requested", "refused"}} for a summary."""
    return {p.thread: {k: v for k, v in p.as_dict().items() if k != "thread"} for p in policies}


def scheduling_text(summary: dict) -> dict[str, str]:
    """{thread: "SCHED_FIFO 10"} from a session summary's "scheduling" and "world_scheduling" (the simulated
    room's threads marked so); a refused request reads "SCHED_OTHER 0 (asked 10: EPERM: ...)"."""
    rows = dict(summary.get("scheduling") or {})
    rows.update({f"{k} (simulated room)": v for k, v in (summary.get("world_scheduling") or {}).items()})
    out = {}
    for name, p in rows.items():
        text = f"{p['policy']} {p['priority']}"
        out[name] = text + (f" (asked {p['requested']}: {p['refused']})" if p.get("refused") else "")
    return out
