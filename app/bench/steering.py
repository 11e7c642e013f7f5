"""Steering bench: time of the steering law per call, and the host link over a real pty to the simulator.

Stages (ms): `steering_aim_angles` (geometry only), `steering_step` (full step, skin depth given),
`steering_step_surface` (full step computing the tip depth from a 10k-vertex warped skin mesh, through the per-mesh
`tracking.skin.SkinIndex` the steering state keeps), `steering_tip_depth` (that depth alone, brute force: the whole
mesh every call), `steering_tip_depth_indexed` (the same depth on a prebuilt index), `link_set_rtt` (SET written -> its ACK read, host <-> the firmware
simulator over a pty), `link_step_to_port` (steering step start -> SET bytes written, `stats().last_set_write_t`).
Other keys: `link_heartbeat_hz` (HBT sentences the firmware received per second), `link_reconnect_s` (from the
simulator's port coming back after a `drop` to the host's link being up again).
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np

from app.bench import summary, time_ms
from device.link import HostLink
from device.sim import DeviceSimulator
from device.steering import (
    SteeringConfig,
    SteeringInput,
    SteeringState,
    aim_angles,
    direction,
    rotation,
    step,
)
from tracking.skin import build_skin_index, tip_depth_indexed, tip_depth_mm
from tracking.tool import T_tool_needle0, load_tool


def _dome(n: int = 100, radius: float = 80.0, centre_z: float = 420.0) -> tuple[np.ndarray, np.ndarray]:
    """n x n grid (10k vertices) on the camera-facing cap of a sphere: a breast-like skin patch."""
    u = np.linspace(-0.9, 0.9, n)
    X, Y = np.meshgrid(u * radius, u * radius)
    Z = centre_z - np.sqrt(np.maximum(radius**2 * 1.01 - X**2 - Y**2, 0.0))
    v = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.column_stack([a, a + 1, a + n]), np.column_stack([a + 1, a + n + 1, a + n])])
    return v, faces


def _inputs(rng: np.random.Generator, tool, n: int, surface: tuple[np.ndarray, np.ndarray] | None):
    out = []
    T_cd = np.eye(4)
    T_cd[:3, 3] = (0.0, 0.0, 200.0)
    for k in range(n):
        az0, el0 = rng.uniform(-30, 30), rng.uniform(-20, 20)
        R4 = np.eye(4)
        R4[:3, :3] = rotation(az0, el0)
        T = T_cd @ R4 @ np.linalg.inv(T_tool_needle0(tool))
        lesion = (T_cd @ np.append(direction(rng.uniform(-40, 40), rng.uniform(-30, 30)) * 180.0, 1.0))[:3]
        t = 100.0 + k / 30.0
        kw = {"skin_depth_mm": -5.0} if surface is None else {
            "surface_vertices_mm": surface[0], "surface_faces_or_normals": surface[1]
        }  # fmt: skip
        out.append(
            SteeringInput(
                t_now=t + 0.01,
                result_t_capture=t,
                T_camera_tool=T,
                tool=tool,
                lesion_mm=lesion,
                confidence=1.0,
                device_az_deg=az0,
                device_el_deg=el0,
                button=True,
                link_up=True,
                **kw,
            )  # fmt: skip
        )
    return out


def _time_steps(inputs: list[SteeringInput], config: SteeringConfig) -> np.ndarray:
    state = SteeringState()
    out = np.empty(len(inputs))
    for k, inp in enumerate(inputs):
        t0 = time.perf_counter()
        state, _ = step(state, inp, config)
        out[k] = (time.perf_counter() - t0) * 1e3
    return out


def _link_numbers(tool, repeats: int, seed: int) -> tuple[dict, dict]:
    stages: dict = {}
    extra: dict = {}
    with tempfile.TemporaryDirectory() as d:
        sim = DeviceSimulator(link_path=Path(d) / "dev", button="held", seed=seed)
        sim.start()
        link = HostLink(sim.port).start()
        try:
            if not link.wait_for(lambda lk: lk.link_state == "up" and lk.status().button, 5.0):
                return stages, {"link_error": "simulator link did not come up"}
            # heartbeat rate as the firmware sees it, with a steering loop feeding the link's watchdog at 30 Hz
            # (heartbeats go out only while the loop runs)
            n0, t0 = sim.firmware.received.get("HBT", 0), time.monotonic()
            while time.monotonic() - t0 < 2.0:
                link.feed()
                time.sleep(1 / 30)
            n1, t1 = sim.firmware.received.get("HBT", 0), time.monotonic()
            extra["link_heartbeat_hz"] = round((n1 - n0) / (t1 - t0), 2)
            # SET -> ACK round trip and step -> bytes-on-the-port latency
            config = SteeringConfig()
            rng = np.random.default_rng(seed)
            state = SteeringState()
            to_port = []
            n_set = min(repeats, 100)
            for inp in _inputs(rng, tool, n_set, None):
                st = link.status()
                now = time.monotonic()
                inp = SteeringInput(**{**inp.__dict__, "t_now": now, "result_t_capture": now,
                                       "device_az_deg": st.az_deg, "device_el_deg": st.el_deg})  # fmt: skip
                acks = link.stats().acks
                t_start = time.monotonic()
                state, decision = step(state, inp, config)
                if link.send_target(decision.az_deg, decision.el_deg):
                    to_port.append((link.stats().last_set_write_t - t_start) * 1e3)
                link.wait_for(lambda lk, a=acks: lk.stats().acks > a, 1.0)
            rtts = link.rtt_samples_ms()[-n_set:]
            if rtts:
                stages["link_set_rtt"] = summary(np.asarray(rtts))
            if to_port:
                stages["link_step_to_port"] = summary(np.asarray(to_port))
            # reconnect: port back -> link up
            reconnect = []
            for _ in range(3):
                sim.drop(0.3)
                link.wait_for(lambda lk: lk.link_state == "down", 2.0)
                if not sim.wait_up(5.0):
                    break
                t_back = time.monotonic()
                if link.wait_for(lambda lk: lk.link_state == "up", 5.0):
                    reconnect.append(time.monotonic() - t_back)
            if reconnect:
                extra["link_reconnect_s"] = {
                    "median": float(np.median(reconnect)),
                    "max": float(max(reconnect)),
                }
            s = link.stats()
            extra["link_counters"] = {"sent": s.sent, "received": s.received, "reconnects": s.reconnects,
                                      "checksum_errors": s.checksum_errors, "garbage": s.garbage}  # fmt: skip
        finally:
            link.stop()
            sim.stop()
    return stages, extra


def run(*, repeats: int, seed: int) -> dict:
    """Steering-law timings (`repeats` calls each) and host-link numbers against the firmware simulator."""
    rng = np.random.default_rng(seed)
    tool = load_tool()
    config = SteeringConfig()
    plain = _inputs(rng, tool, repeats, None)
    surface = _dome()
    with_surface = _inputs(rng, tool, repeats, surface)

    k = iter(range(10**9))

    def one_aim() -> None:
        inp = plain[next(k) % len(plain)]
        aim_angles(inp.T_camera_tool, tool, inp.lesion_mm, inp.device_az_deg, inp.device_el_deg)

    tip = np.array([0.0, 0.0, 345.0])
    index = build_skin_index(*surface)
    stages = {
        "steering_aim_angles": summary(time_ms(one_aim, repeats=repeats)),
        "steering_step": summary(_time_steps(plain, config)),
        "steering_step_surface": summary(_time_steps(with_surface, config)),
        "steering_tip_depth": summary(time_ms(lambda: tip_depth_mm(tip, *surface), repeats=repeats)),
        "steering_tip_depth_indexed": summary(
            time_ms(lambda: tip_depth_indexed(tip, surface[0], index), repeats=repeats)
        ),
    }
    link_stages, extra = _link_numbers(tool, repeats, seed)
    stages.update(link_stages)
    return {"stages_ms": stages, **extra, "steering_surface_vertices": int(len(surface[0]))}


if __name__ == "__main__":  # pragma: no cover - manual run
    import json

    r = run(repeats=100, seed=0)
    print(json.dumps(r, indent=1, default=lambda o: None if isinstance(o, float) and math.isnan(o) else o))
