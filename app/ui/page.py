"""The bedside overlay: the part of the page a radiologist reads from two metres.

Drawn by the page itself over viser's 3-D canvas (left of the GUI panel), from a small JSON state the viewer
sends a few times a second (`payload`, through `update_js`):
- the stepper (load/check -> register -> align -> insert -> done) with what to do now, and who runs the case;
- the alert slot (device fault, link down, tracking uncertain or stale, tool or markers lost);
- the targeting card: a big tip-to-lesion distance coloured by state, ALIGNED / NOT ALIGNED, the bullseye
  (the lesion in the plane normal to the needle, with the tip's projected miss, oriented as the needle's-eye
  view) and the depth bar along the needle (skin, tip, lesion);
- the completion card, which stays until the next case: final distance, its normal and along-needle parts,
  the time taken (and, in the demo, the simulator's ground-truth error);
- the sound state ("Sound on" / "Tap to enable sound" / "Muted") and the spoken-cue caption.
Everything in it is display: it has no control that changes the session (the GUI panel has those), so the
observers' pages show it too.
"""

from __future__ import annotations

import json
import time
from typing import Any

from app.report import jsonable
from app.runtime.config import check_frame_cap, check_pixel_ratio
from app.ui import audio, targeting, workflow
from app.ui.guidance import GuidanceConfig

OVERLAY_JS = r"""
(function () {
  var bn = window.breastnav = window.breastnav || {};
  if (bn.overlayVersion === 2) { return; }
  bn.overlayVersion = 2;
  var css = "" +
    "#bn-root{position:fixed;left:0;top:0;z-index:100000;pointer-events:none;font-family:system-ui,sans-serif;" +
    " color:#f2f4f8;max-width:calc(100vw - 430px);padding:10px;box-sizing:border-box}" +
    "#bn-top{display:flex;align-items:center;gap:8px;flex-wrap:wrap}" +
    ".bn-step{padding:6px 12px;border-radius:16px;background:rgba(40,44,52,.85);font:600 18px system-ui;color:#9aa3ad}" +
    ".bn-step.passed{background:rgba(30,120,60,.9);color:#fff}.bn-step.current{background:#1f6fe5;color:#fff;" +
    " box-shadow:0 0 0 2px #9cc2ff}" +
    "#bn-sound{pointer-events:auto;margin-left:8px;padding:6px 12px;border-radius:16px;border:0;" +
    " font:600 16px system-ui;cursor:pointer}" +
    "#bn-note{margin-top:6px;font:600 22px system-ui;padding:4px 10px;border-radius:6px;" +
    " background:rgba(16,18,24,.86);display:inline-block}" +
    "#bn-run{font:500 14px system-ui;color:#c9d1db;padding:2px 10px;background:rgba(16,18,24,.7);display:table}" +
    ".bn-alert{margin-top:6px;padding:6px 12px;border-radius:6px;font:700 20px system-ui;display:inline-block}" +
    ".bn-alert.warning{background:rgba(200,30,30,.92)}.bn-alert.caution{background:rgba(190,120,0,.92)}" +
    ".bn-alert.info{background:rgba(40,60,90,.9)}" +
    "#bn-card,#bn-complete{margin-top:10px;width:300px;padding:12px;border-radius:10px;background:rgba(16,18,24,.86)}" +
    "#bn-distance{font:800 96px/1 system-ui;letter-spacing:-2px}#bn-unit{font:700 28px system-ui;margin-left:6px}" +
    "#bn-sub{font:500 16px system-ui;color:#c9d1db}" +
    "#bn-aligned{margin:8px 0;padding:8px;border-radius:8px;font:800 24px system-ui;text-align:center}" +
    "#bn-complete h2{margin:0 0 6px;font:800 26px system-ui}#bn-complete .big{font:800 64px/1 system-ui}" +
    "#bn-complete div{font:500 18px system-ui;margin-top:4px}" +
    "#bn-view{display:inline-block;margin-left:8px;padding:4px 10px;border-radius:12px;background:#444;font:600 14px system-ui}" +
    "#breastnav-cue{position:fixed;left:50%;bottom:16px;transform:translateX(-50%);z-index:100001;" +
    " background:rgba(20,20,30,.85);color:#fff;font:600 20px system-ui;padding:8px 16px;border-radius:6px;" +
    " pointer-events:none;max-width:60vw;text-align:center;display:none}";
  function el(tag, id, parent, cls) {
    var e = document.createElement(tag);
    if (id) { e.id = id; }
    if (cls) { e.className = cls; }
    (parent || document.body).appendChild(e);
    return e;
  }
  function build() {
    if (document.getElementById("bn-root")) { return; }
    var style = el("style", "bn-style", document.head); style.textContent = css;
    var root = el("div", "bn-root");
    var top = el("div", "bn-top", root);
    el("div", "bn-steps", top).style.cssText = "display:flex;gap:6px";
    var sound = el("button", "bn-sound", top);
    sound.type = "button";
    sound.addEventListener("click", function () { if (bn.audio) { bn.audio.enable(); } });
    el("span", "bn-view", top).style.display = "none";
    el("div", "bn-note", root);
    el("div", "bn-run", root);
    el("div", "bn-alerts", root).setAttribute("role", "alert");
    var card = el("div", "bn-card", root);
    var num = el("div", "", card);
    el("span", "bn-distance", num).textContent = "–";
    el("span", "bn-unit", num).textContent = "mm";
    el("div", "bn-sub", card).textContent = "tip to target";
    el("div", "bn-aligned", card);
    var bull = el("canvas", "bn-bullseye", card); bull.width = 276; bull.height = 276;
    el("div", "bn-miss", card).style.cssText = "font:600 18px system-ui;text-align:center";
    var depth = el("canvas", "bn-depth", card); depth.width = 276; depth.height = 74;
    el("div", "bn-togo", card).style.cssText = "font:700 22px system-ui;text-align:center";
    var done = el("div", "bn-complete", root); done.style.display = "none";
    var cue = el("div", "breastnav-cue"); cue.setAttribute("role", "status"); cue.setAttribute("aria-live", "polite");
  }
  function fmt(x, d) { return (x === null || x === undefined || !isFinite(x)) ? "–" : x.toFixed(d === undefined ? 1 : d); }
  bn.show = function (text, kind) {
    build();
    var e = document.getElementById("breastnav-cue");
    e.textContent = text;
    e.style.background = kind === "warning" ? "rgba(170,30,30,0.9)" :
      (kind === "target_reached" || kind === "aligned") ? "rgba(20,120,60,0.9)" : "rgba(20,20,30,0.85)";
    e.style.display = "block";
    clearTimeout(bn._hide);
    bn._hide = setTimeout(function () { e.style.display = "none"; }, 4000);
  };
  bn.renderSound = function () {
    build();
    var b = document.getElementById("bn-sound"), a = bn.audio, muted = bn.last && bn.last.sound && bn.last.sound.muted;
    var state = !a ? "locked" : a.state;
    var text = state === "unsupported" ? "Sound unavailable" : (state !== "on" ? "\u266A Tap to enable sound" :
      (muted ? "\u266A Muted" : "\u266A Sound on"));
    b.textContent = text;
    b.dataset.state = state === "on" ? (muted ? "muted" : "on") : state;
    b.style.background = state === "on" && !muted ? "#1e7a3c" : "#b4561e";
    b.style.color = "#fff";
  };
  function drawBullseye(c, t) {
    var g = c.getContext("2d"), w = c.width, h = c.height, cx = w / 2, cy = h / 2, R = w / 2 - 14;
    g.clearRect(0, 0, w, h);
    g.fillStyle = "rgba(0,0,0,0.35)"; g.beginPath(); g.arc(cx, cy, R + 10, 0, 2 * Math.PI); g.fill();
    var miss = t && t.miss_mm, m = miss ? Math.hypot(miss[0], miss[1]) : 0;
    var span = Math.max(10, Math.min(40, Math.ceil((Math.max(m * 1.25, (t ? t.radius_mm : 1) * 2)) / 5) * 5));
    var s = R / span;
    g.strokeStyle = "rgba(255,255,255,0.35)"; g.lineWidth = 1; g.font = "12px system-ui"; g.fillStyle = "#c9d1db";
    [0.25, 0.5, 1].forEach(function (f) {
      g.beginPath(); g.arc(cx, cy, R * f, 0, 2 * Math.PI); g.stroke();
      g.fillText((span * f).toFixed(span * f < 10 ? 1 : 0) + " mm", cx + R * f * 0.72 + 2, cy - R * f * 0.72);
    });
    g.beginPath(); g.moveTo(cx - R, cy); g.lineTo(cx + R, cy); g.moveTo(cx, cy - R); g.lineTo(cx, cy + R); g.stroke();
    if (!t) { return; }
    g.fillStyle = "rgba(170,60,220,0.75)"; g.beginPath(); g.arc(cx, cy, Math.max(3, t.radius_mm * s), 0, 2 * Math.PI); g.fill();
    if (t.expected_error_mm) {
      g.setLineDash([4, 4]); g.strokeStyle = "rgba(220,170,255,0.9)";
      g.beginPath(); g.arc(cx, cy, Math.max(4, (t.radius_mm + t.expected_error_mm) * s), 0, 2 * Math.PI); g.stroke();
      g.setLineDash([]);
    }
    if (miss) {
      var x = cx + Math.max(-R, Math.min(R, miss[0] * s)), y = cy - Math.max(-R, Math.min(R, miss[1] * s));
      g.strokeStyle = t.colour; g.lineWidth = 3;
      g.beginPath(); g.moveTo(x - 10, y); g.lineTo(x + 10, y); g.moveTo(x, y - 10); g.lineTo(x, y + 10); g.stroke();
      g.beginPath(); g.arc(x, y, 6, 0, 2 * Math.PI); g.stroke();
    }
  }
  function drawDepth(c, t) {
    var g = c.getContext("2d"), w = c.width, h = c.height, x0 = 16, x1 = w - 16, y = 38;
    g.clearRect(0, 0, w, h);
    g.fillStyle = "rgba(255,255,255,0.15)"; g.fillRect(x0, y - 8, x1 - x0, 16);
    g.fillStyle = "#c9d1db"; g.font = "13px system-ui"; g.fillText("skin", x0 - 4, y + 26);
    if (!t || t.lesion_depth_mm === null || t.lesion_depth_mm === undefined) {
      g.fillText("depth: not known", x0 + 60, y - 14); return;
    }
    var total = Math.max(t.lesion_depth_mm + t.radius_mm + 8, 20), s = (x1 - x0) / total;
    var lx = x0 + t.lesion_depth_mm * s;
    g.fillStyle = "rgba(170,60,220,0.85)"; g.fillRect(lx - t.radius_mm * s, y - 12, 2 * t.radius_mm * s, 24);
    g.fillStyle = "#fff"; g.fillRect(x0 - 1, y - 16, 2, 32);
    g.fillText("lesion", lx - 16, y + 26);
    var tx = x0 + Math.max(-1.5, Math.min(total, t.depth_mm)) * s;
    g.fillStyle = t.colour; g.beginPath(); g.moveTo(tx, y - 2); g.lineTo(tx - 9, y - 20); g.lineTo(tx + 9, y - 20); g.fill();
    g.fillRect(x0, y - 3, Math.max(0, tx - x0), 6);
    var label = t.depth_mm < 0 ? "tip " + fmt(-t.depth_mm, 0) + " mm outside the skin" : "tip " + fmt(t.depth_mm, 0) + " mm deep";
    g.fillText(label, Math.max(2, Math.min(tx - 20, x1 - 150)), y - 24);
  }
  bn.render = function (p) {
    build();
    var steps = document.getElementById("bn-steps");
    steps.innerHTML = "";
    p.steps.forEach(function (s) {
      var e = el("span", "", steps, "bn-step " + s.state);
      e.dataset.step = s.key;
      e.textContent = (s.state === "passed" ? "\u2713 " : "") + s.label;
    });
    document.getElementById("bn-note").textContent = p.note;
    document.getElementById("bn-run").textContent = p.run_text || "";
    var view = document.getElementById("bn-view");
    view.style.display = p.observer ? "inline-block" : "none";
    view.textContent = "VIEW ONLY";
    var al = document.getElementById("bn-alerts");
    al.innerHTML = "";
    p.alerts.forEach(function (a) {
      var e = el("div", "", al, "bn-alert " + a.level); e.dataset.code = a.code; e.textContent = a.text;
      el("br", "", al);
    });
    var t = p.target, card = document.getElementById("bn-card"), done = document.getElementById("bn-complete");
    if (p.complete) {
      var c = p.complete;
      card.style.display = "none"; done.style.display = "block";
      done.style.border = "3px solid " + (c.reached ? "#30d158" : "#ffb020");
      var mins = Math.floor(c.duration_s / 60), secs = Math.round(c.duration_s - 60 * mins);
      done.innerHTML = "<h2>Procedure complete</h2>" +
        "<div class='big' id='bn-final'>" + fmt(c.distance_mm) + "<span style='font-size:26px'> mm</span></div>" +
        "<div>final distance to " + (c.lesion || "the target") + (c.reached ? " (reached)" : " (not reached)") + "</div>" +
        "<div id='bn-final-normal'>normal to the needle: " + fmt(c.normal_mm) + " mm</div>" +
        "<div id='bn-final-along'>along the needle: " + fmt(c.along_mm) + " mm</div>" +
        "<div id='bn-final-time'>time: " + mins + ":" + (secs < 10 ? "0" : "") + secs + "</div>" +
        (c.truth_mm ? "<div id='bn-final-truth' style='color:#c9d1db'>simulator truth: " + fmt(c.truth_mm.norm) +
          " mm (normal " + fmt(c.truth_mm.normal) + ", along " + fmt(c.truth_mm.along) + ")</div>" : "");
    } else {
      card.style.display = "block"; done.style.display = "none";
      var d = document.getElementById("bn-distance");
      d.textContent = fmt(t.distance_mm); d.style.color = t.colour; d.dataset.state = t.state;
      var a = document.getElementById("bn-aligned");
      if (t.aligned === null || t.aligned === undefined) {
        a.textContent = "ALIGNMENT \u2013"; a.style.background = "#3a3f47"; a.dataset.aligned = "unknown";
      } else if (t.aligned) {
        a.textContent = "\u2713 ALIGNED"; a.style.background = "#1e7a3c"; a.dataset.aligned = "yes";
      } else {
        a.textContent = "\u2717 NOT ALIGNED" + (t.error_deg !== null ? " \u00b7 " + fmt(t.error_deg) + "\u00b0" : "");
        a.style.background = "#b4561e"; a.dataset.aligned = "no";
      }
      document.getElementById("bn-miss").textContent = "miss normal to the needle: " + fmt(t.normal_mm) + " mm";
      document.getElementById("bn-togo").textContent = t.along_mm === null ? "depth to go: \u2013" :
        (t.along_mm >= 0 ? fmt(t.along_mm) + " mm to go" : fmt(-t.along_mm) + " mm past the target");
      drawBullseye(document.getElementById("bn-bullseye"), t.distance_mm === null ? null : t);
      drawDepth(document.getElementById("bn-depth"), t.distance_mm === null ? null : t);
    }
    bn.renderSound();
  };
  bn.update = function (p) {
    p.late_ms = p.sent_ms ? (bn.lateMs ? bn.lateMs(p.sent_ms) : 0) : 0;
    bn.last = p; bn.updates = (bn.updates || 0) + 1;
    if (bn.audio && p.beep) { bn.audio.setPlan(p.beep, p.late_ms / 1000); }
    bn.render(p);
  };
  if (document.body) { build(); } else { document.addEventListener("DOMContentLoaded", build); }
})();
"""


# The page's 3-D canvas draws at most `max_fps` frames a second. viser's canvas draws on demand, but every pose
# update (`Viewer.rate_hz`) asks for a frame and a quarter-second of frames after it, so while the needle moves
# it draws as often as the browser lets it. Rendering WebGL in software (no GPU: swiftshader), each frame costs a
# CPU core tens to hundreds of milliseconds, taken from tracking on the same machine. The cap wraps the page's
# requestAnimationFrame: callbacks wait for the first animation frame at least 1/max_fps after the last one they
# ran in, and all that are waiting run in it together (three.js, viser's message handling, camera moves all
# step in it); so the scene still shows the newest state, at most 1/max_fps late. The overlay (DOM and 2-D
# canvases) and the sound (its own audio clock) do not wait for it. `bn.renderCap` counts the frames let through.
# A browser without a GPU (its WebGL renderer is SwiftShader or llvmpipe) gets the lower `software_fps`: there a
# frame of our scene costs ~0.08 CPU-s at 1280x800, so 20 frames a second would take 1.6 cores.
# It also draws its 3-D canvas at `software_pixel_ratio` canvas pixels per CSS pixel (never more than the
# screen's devicePixelRatio): a software rasteriser's cost is mostly per pixel (measured in the GPU process with
# one page of our scene at 1280x800: ~110 ms a frame at 1024k pixels, ~70 at 576k, ~32 at 144k, ~13 at 10k),
# and viser's own adaptive resolution never lowers a page that draws 2 frames a second (it takes gaps of
# 500 ms for idleness). The overlay (the numbers a radiologist reads) is DOM and stays sharp. It is set through
# viser's dev settings (`fixedDpr`, what its `?fixedDpr=` URL parameter sets); a page opened with that
# parameter keeps its own value.
RENDER_CAP_JS = r"""
(function (fps, softwareFps, softwarePixelRatio) {
  var bn = window.breastnav = window.breastnav || {};
  bn.maxFps = fps; bn.softwareFps = softwareFps; bn.softwarePixelRatio = softwarePixelRatio;
  if (bn.renderCap) { return; }
  var nativeRaf = window.requestAnimationFrame.bind(window);
  var nativeCancel = window.cancelAnimationFrame.bind(window);
  var cap = bn.renderCap = {frames: 0, last: -Infinity, waiting: new Map(), nextId: 1, raf: 0, timer: 0,
                            software: null, renderer: "", pixelRatio: null};
  // A software-drawn canvas at `bn.softwarePixelRatio` canvas pixels per CSS pixel (viser's `fixedDpr`).
  function lowerResolution() {
    var tp = window.__viserTestpoints, ds = tp && tp.devSettings;
    if (!(bn.softwarePixelRatio > 0) || !ds || typeof ds.get !== "function") { return; }
    var own = new URLSearchParams(window.location.search).get("fixedDpr");
    if (own) { cap.pixelRatio = parseFloat(own); return; }
    cap.pixelRatio = Math.min(window.devicePixelRatio || 1, bn.softwarePixelRatio);
    if (ds.get().fixedDpr !== cap.pixelRatio) { ds.set({fixedDpr: cap.pixelRatio}); }
  }
  // Is the 3-D canvas drawn by a software rasteriser? (known once viser's canvas has its WebGL context)
  function software() {
    if (cap.software !== null) { return cap.software; }
    var m = window.__viserMutable, c = m && m.canvas;
    var gl = c ? (c.getContext("webgl2") || c.getContext("webgl")) : null;
    if (!gl) { return false; }
    var info = gl.getExtension("WEBGL_debug_renderer_info");
    cap.renderer = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    cap.software = /swiftshader|llvmpipe|softpipe|software|basic render/i.test(cap.renderer);
    if (cap.software) { lowerResolution(); }
    return cap.software;
  }
  cap.fps = function () {
    var f = bn.maxFps > 0 ? bn.maxFps : Infinity;
    if (bn.softwareFps > 0 && software()) { f = Math.min(f, bn.softwareFps); }
    return isFinite(f) ? f : 0;
  };
  function period() { var f = cap.fps(); return f > 0 ? 1000 / f : 0; }
  function frame(t) {
    cap.raf = 0;
    // frame times are vsync-aligned: 3 ms of slack lets a 30 fps cap take every second frame of 60 Hz
    if (t - cap.last < period() - 3) { schedule(); return; }
    cap.last = t; cap.frames += 1;
    var run = cap.waiting; cap.waiting = new Map();
    run.forEach(function (cb) {
      try { cb(t); } catch (e) { setTimeout(function () { throw e; }, 0); }
    });
  }
  function schedule() {
    if (cap.raf || cap.timer || cap.waiting.size === 0) { return; }
    var wait = cap.last + period() - performance.now() - 20;  // sleep until about one frame before it is due
    if (wait > 0) {
      cap.timer = setTimeout(function () { cap.timer = 0; schedule(); }, wait);
    } else {
      cap.raf = nativeRaf(frame);
    }
  }
  window.requestAnimationFrame = function (cb) {
    var id = cap.nextId++;
    cap.waiting.set(id, cb);
    schedule();
    return id;
  };
  window.cancelAnimationFrame = function (id) {
    cap.waiting.delete(id);
    if (cap.waiting.size === 0 && cap.raf) { nativeCancel(cap.raf); cap.raf = 0; }
  };
})(__FPS__, __SOFTWARE_FPS__, __SOFTWARE_PIXEL_RATIO__);
"""


def render_cap_js(max_fps: float, software_fps: float = 0.0, software_pixel_ratio: float = 0.0) -> str:
    """JavaScript that caps the page's animation frames (its 3-D canvas) at `max_fps`, and at `software_fps`
    where the browser draws WebGL in software (SwiftShader, llvmpipe: no GPU); 0 = no cap. There the canvas
    is drawn at `software_pixel_ratio` canvas pixels per CSS pixel (0 = viser's own choice)."""
    check_frame_cap("max_fps", max_fps)
    check_frame_cap("software_fps", software_fps)
    check_pixel_ratio("software_pixel_ratio", software_pixel_ratio)
    return (
        RENDER_CAP_JS.replace("__FPS__", repr(float(max_fps)))
        .replace("__SOFTWARE_FPS__", repr(float(software_fps)))
        .replace("__SOFTWARE_PIXEL_RATIO__", repr(float(software_pixel_ratio)))
    )


def install(
    client: Any, *, max_fps: float = 0.0, software_fps: float = 0.0, software_pixel_ratio: float = 0.0
) -> None:
    """Define the sound engine and the overlay in this client's page, and cap its 3-D canvas at `max_fps`
    frames a second, `software_fps` and `software_pixel_ratio` in a browser without a GPU (0 = no cap, the
    browser's own resolution; idempotent in the browser)."""
    audio.run_js(client, render_cap_js(max_fps, software_fps, software_pixel_ratio))
    audio.run_js(client, audio.audio_js())
    audio.run_js(client, OVERLAY_JS)


def update_js(payload: dict[str, Any]) -> str:
    """JavaScript that hands the page its new state."""
    return f"if (window.breastnav && window.breastnav.update) {{ window.breastnav.update({json.dumps(payload)}); }}"


RUN_TEXT = {
    "manual": "",
    "waiting": "Scripted operator: waiting for Start",
    "running": "Scripted operator: running",
    "paused": "Scripted operator: paused",
    "withdrawing": "Replay: the needle is withdrawn first",
}


def payload(
    snapshot: Any,
    params: Any,
    model: Any,
    *,
    guidance: GuidanceConfig,
    min_confidence: float,
    observer: bool,
    now: float | None = None,
    closing_mm_s: float = 0.0,
) -> dict[str, Any]:
    """The overlay's state for one snapshot (pure apart from the clock; JSON-ready).

    Args:
        snapshot: app.runtime.state.Snapshot (with its `procedure`).
        params: app.runtime.state.Params (selected lesion, volume, mute).
        model: the patient model.
        guidance: the cue mapping (reach distance, beep rate and pitch).
        min_confidence: the steering's labelling-confidence threshold (for the alerts).
        observer: the page is an observer's (shows VIEW ONLY).
        now: time.monotonic() (default: now).
        closing_mm_s: how fast the tip-to-lesion distance shrinks (`app.ui.audio.ClosingSpeed`), mm/s.
    """
    now = time.monotonic() if now is None else now
    proc = snapshot.procedure if snapshot.procedure is not None else workflow.ProcedureState()
    lesion = params.lesion or (model.lesions[0].name if model.lesions else "")
    t = targeting.targeting(snapshot, lesion, model, reach_mm=guidance.reach_mm)
    steps = []
    for key in workflow.STEPS:
        state = "passed" if key in proc.passed else ("current" if key == proc.step else "todo")
        steps.append({"key": key, "label": workflow.STEP_LABELS[key], "state": state})
    comp = proc.completion
    return {
        "v": 2,
        "sent_ms": time.time() * 1e3,
        "observer": observer,
        "steps": steps,
        "step": proc.step,
        "note": proc.note,
        "run": proc.run,
        "run_text": "Case complete: Replay (or New case) runs it again"
        if proc.done and proc.run != "manual"
        else RUN_TEXT.get(proc.run, ""),
        "target": {
            "distance_mm": jsonable(t.distance_mm),
            "along_mm": jsonable(t.along_mm),
            "normal_mm": jsonable(t.normal_mm),
            "miss_mm": None if t.miss_mm is None else [float(t.miss_mm[0]), float(t.miss_mm[1])],
            "aligned": t.aligned,
            "error_deg": jsonable(t.error_deg),
            "depth_mm": jsonable(t.depth_mm),
            "lesion_depth_mm": jsonable(t.lesion_depth_mm),
            "radius_mm": float(t.target_radius_mm),
            "expected_error_mm": jsonable(t.expected_error_mm),
            "state": t.state,
            "colour": targeting.STATE_COLOURS[t.state],
            "lesion": t.lesion,
        },
        "alerts": [
            {"level": a.level, "code": a.code, "text": a.text}
            for a in targeting.alerts(snapshot, now=now, min_confidence=min_confidence)
        ],
        "complete": None
        if comp is None
        else {
            "duration_s": float(comp.duration_s),
            "distance_mm": float(comp.distance_mm),
            "normal_mm": float(comp.normal_mm),
            "along_mm": float(comp.along_mm),
            "reached": bool(comp.reached),
            "lesion": comp.lesion,
            "truth_mm": comp.truth_mm,
        },
        "beep": audio.beep_plan(snapshot, params, guidance, done=comp is not None, closing_mm_s=closing_mm_s),
        "sound": {"muted": bool(params.muted), "volume": float(params.volume)},
    }
