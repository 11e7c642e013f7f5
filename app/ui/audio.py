"""Guidance sound in the browser: the page keeps its own Web Audio clock and schedules the beeps itself.

Why in the page: a beep played when its message arrives keeps the rhythm only while the page's main thread
is free; a page busy drawing (software WebGL, a slow PC) got its messages late and played them in bursts, and
the quickening rhythm, the point of the proximity cue, was lost. So the server sends the beep *plan* (on or
off, interval, pitch, volume; `beep_plan`) a few times a second, and the page schedules beeps on its
AudioContext timeline up to `LOOKAHEAD_S` ahead. The audio thread plays them on time whatever the main
thread does; a new plan cancels the beeps not yet started and continues the rhythm from the last one played.
Beeps are scheduled no further than `HOLD_S` past the newest plan: a page that hears nothing new falls silent
instead of beeping stale news. Nothing is ever replayed: the plan has no history.

Spoken cues (aligned, target reached, warnings) are still messages (`cue_js`); a cue that arrives late (the
page was blocked) is shown but not spoken, and a newer one cuts an older one off.

Sound state: browsers start audio only after a user gesture. The page creates its AudioContext on the first
pointerdown/keydown/touchstart, or at once when the user already interacted before this code arrived (sticky
activation: `navigator.userActivation.hasBeenActive`), so an early click never leaves sound locked. The
overlay shows "Sound on" / "Tap to enable sound" / "Muted".

An AudioWorklet on the audio thread records the onset of every beep actually rendered
(`breastnav.audio.onsets`, audio-clock seconds): what the page really played, for the tests and for anyone
checking the rhythm.

viser 1.1.1 has no audio API: the JavaScript goes to each client through viser's private
`RunJavascriptMessage`, per client (`client._websock_connection.queue_message`): a broadcast would be kept in
the server's state and replayed to every client that connects later.
"""

from __future__ import annotations

import json
import math
from typing import Any

from viser import _messages

from app.ui.guidance import GuidanceConfig, beep_interval_s, beep_pitch_hz

BEEP_MS = 90.0  # beep duration
LOOKAHEAD_S = 1.5  # how far ahead the page schedules beeps
HOLD_S = 1.6  # beeps stop this long after the newest plan (the server sends plans at >= 2 Hz)
STALE_CUE_S = 2.0  # a spoken cue that arrives later than this is shown, not spoken

AUDIO_JS = r"""
(function () {
  var bn = window.breastnav = window.breastnav || {};
  if (bn.audio && bn.audio.version === 2) { return; }
  bn.log = bn.log || [];
  var LOOKAHEAD = __LOOKAHEAD__, HOLD = __HOLD__, LEAD = 0.04, STALE_MS = __STALE_MS__, BEEP_S = __BEEP_S__;
  var A = bn.audio = {version: 2, ctx: null, state: "locked", onsets: [], scheduled: [], queue: [], plan: null,
                      planAt: null, worklet: false, error: null};
  var DETECTOR = "class BnOnsets extends AudioWorkletProcessor {" +
    " constructor() { super(); this.quiet = 1e9; }" +
    " process(inputs) { var ch = inputs[0] && inputs[0][0]; if (!ch) { this.quiet += 128; return true; }" +
    "  for (var i = 0; i < ch.length; i++) { if (Math.abs(ch[i]) > 0.004) {" +
    "   if (this.quiet > 0.02 * sampleRate) { this.port.postMessage(currentTime + i / sampleRate); }" +
    "   this.quiet = 0; } else { this.quiet += 1; } }" +
    "  return true; } }" +
    " registerProcessor('breastnav-onsets', BnOnsets);";
  function refresh() {
    A.state = !A.ctx ? (A.state === "unsupported" ? "unsupported" : "locked") :
      (A.ctx.state === "running" ? "on" : "locked");
    if (bn.renderSound) { bn.renderSound(); }
    if (A.state === "on") { pump(); }
  }
  function setupDetector() {
    if (!A.ctx.audioWorklet || !window.AudioWorkletNode) { return; }
    var url = URL.createObjectURL(new Blob([DETECTOR], {type: "application/javascript"}));
    A.ctx.audioWorklet.addModule(url).then(function () {
      var det = new AudioWorkletNode(A.ctx, "breastnav-onsets");
      det.port.onmessage = function (e) { A.onsets.push(e.data); if (A.onsets.length > 5000) { A.onsets.shift(); } };
      var sink = A.ctx.createGain(); sink.gain.value = 0;
      det.connect(sink); sink.connect(A.ctx.destination);
      A.master.connect(det);
      A.worklet = true;
    }).catch(function (e) { A.error = String(e); });
  }
  A.enable = function () {
    try {
      var AC = window.AudioContext || window.webkitAudioContext;
      if (!AC) { A.state = "unsupported"; refresh(); return; }
      if (!A.ctx) {
        A.ctx = new AC();
        A.master = A.ctx.createGain(); A.master.connect(A.ctx.destination);
        A.ctx.onstatechange = refresh;
        setupDetector();
      }
      if (A.ctx.state !== "running") { A.ctx.resume().then(refresh, function (e) { A.error = String(e); refresh(); }); }
    } catch (e) { A.error = String(e); }
    refresh();
  };
  window.addEventListener("pointerdown", A.enable, true);
  window.addEventListener("keydown", A.enable, true);
  window.addEventListener("touchstart", A.enable, true);
  // A click that came before this code did still counts (sticky activation): no second tap needed.
  if (navigator.userActivation && navigator.userActivation.hasBeenActive) { A.enable(); }

  function audible(p) { return p && p.on && !p.muted && p.volume > 0 && p.interval_s > 0; }
  function cancelFuture() {
    var now = A.ctx ? A.ctx.currentTime : 0, keep = [];
    A.queue.forEach(function (b) {
      if (b.t > now + 0.015) {
        try { b.osc.stop(0); b.osc.disconnect(); } catch (e) { /* already gone */ }
        b.entry.cancelled = true;
      } else { keep.push(b); }
    });
    A.queue = keep;
  }
  function schedule(t) {
    var p = A.plan, ctx = A.ctx, osc = ctx.createOscillator(), g = ctx.createGain();
    osc.type = "sine"; osc.frequency.value = p.pitch_hz;
    g.gain.setValueAtTime(0.0001, t);
    g.gain.exponentialRampToValueAtTime(Math.max(0.0002, p.volume), t + 0.01);
    g.gain.exponentialRampToValueAtTime(0.0001, t + BEEP_S);
    osc.connect(g); g.connect(A.master);
    osc.start(t); osc.stop(t + BEEP_S + 0.02);
    var entry = {t: t, interval_s: p.interval_s, pitch_hz: p.pitch_hz, cancelled: false};
    A.scheduled.push(entry); if (A.scheduled.length > 5000) { A.scheduled.shift(); }
    A.queue.push({t: t, osc: osc, entry: entry});
    bn.log.push({kind: "beep", t_audio: t, pitch_hz: p.pitch_hz, interval_s: p.interval_s, played: true,
                 unlocked: true, muted: false, t_browser: Date.now()});
    if (bn.log.length > 500) { bn.log.shift(); }
  }
  function pump() {
    if (!A.ctx || A.ctx.state !== "running") { return; }
    var now = A.ctx.currentTime;
    A.queue = A.queue.filter(function (b) { return b.t > now - 2.0; });  // > the slowest interval
    var p = A.plan;
    if (!audible(p)) { return; }
    var horizon = Math.min(now + LOOKAHEAD, A.planAt + HOLD);
    var last = A.queue.length ? A.queue[A.queue.length - 1].t : null;  // the rhythm goes on from the last beep
    var next = last === null ? now + LEAD : Math.max(last + p.interval_s, now + LEAD);
    while (next <= horizon) { schedule(next); next += p.interval_s; }
  }
  A.setPlan = function (p) {
    var prev = A.plan;
    A.plan = p;
    A.planAt = A.ctx ? A.ctx.currentTime : 0;
    var same = prev && audible(prev) === audible(p) && Math.abs(prev.interval_s - p.interval_s) < 0.005 &&
      Math.abs(prev.pitch_hz - p.pitch_hz) < 1 && prev.volume === p.volume;
    if (!same && A.ctx) { cancelFuture(); }
    pump();
  };
  setInterval(pump, 50);

  bn.say = function (text, volume) {
    if (!window.speechSynthesis || !window.SpeechSynthesisUtterance || !(volume > 0)) { return false; }
    try {
      window.speechSynthesis.cancel();  // a newer cue cuts an older one off: never a queue of stale speech
      var u = new SpeechSynthesisUtterance(text);
      u.volume = Math.min(1, Math.max(0, volume));
      window.speechSynthesis.speak(u);
      return true;
    } catch (e) { A.error = String(e); return false; }
  };
  // Lateness of a message: its delay minus the smallest delay seen (the clocks need not agree).
  bn.lateMs = function (sentMs) {
    var delay = Date.now() - sentMs;
    bn.minDelay = bn.minDelay === undefined ? delay : Math.min(bn.minDelay, delay);
    return delay - bn.minDelay;
  };
  bn.cue = function (c) {
    var late = c.sent_ms ? bn.lateMs(c.sent_ms) : 0, vol = c.muted ? 0 : c.volume, played = false;
    if (late <= STALE_MS) { played = bn.say(c.text, vol); }
    if (bn.show) { bn.show(c.text, c.kind); }
    c.played = played; c.late_ms = late; c.unlocked = A.state === "on"; c.t_browser = Date.now();
    bn.log.push(c);
    if (bn.log.length > 500) { bn.log.shift(); }
    return played;
  };
})();
"""


def audio_js() -> str:
    """The page's sound engine (defines `window.breastnav.audio`, `.cue`, `.say`; idempotent in the page)."""
    return (
        AUDIO_JS.replace("__LOOKAHEAD__", repr(LOOKAHEAD_S))
        .replace("__HOLD__", repr(HOLD_S))
        .replace("__STALE_MS__", repr(STALE_CUE_S * 1e3))
        .replace("__BEEP_S__", repr(BEEP_MS / 1e3))
    )


def beep_plan(snapshot: Any, params: Any, config: GuidanceConfig, *, done: bool = False) -> dict[str, Any]:
    """The beep plan for this snapshot: beeping while the button is held in the insertion phase, until the
    target is reached; interval and pitch from the tip-to-lesion distance (`app.ui.guidance`).

    Args:
        snapshot: app.runtime.state.Snapshot (decision, device).
        params: app.runtime.state.Params (volume, muted).
        config: the cue mapping.
        done: the procedure is complete (no beeps).
    Returns:
        {"on", "interval_s", "pitch_hz", "volume", "muted", "distance_mm"}.
    """
    dec, dev = snapshot.decision, snapshot.device
    d = None if dec is None else float(dec.distance_mm)
    held = dev is not None and bool(dev.button)
    on = bool(
        not done
        and held
        and dec is not None
        and dec.phase == "insertion"
        and d is not None
        and math.isfinite(d)
        and d > config.reach_mm
    )
    return {
        "on": on,
        "interval_s": beep_interval_s(d, config) if on else 0.0,
        "pitch_hz": beep_pitch_hz(d, config) if on else 0.0,
        "volume": float(params.volume),
        "muted": bool(params.muted),
        "distance_mm": d if (d is not None and math.isfinite(d)) else None,
    }


def cue_payload(cue: Any, *, volume: float, muted: bool) -> dict[str, Any]:
    """The JSON object the browser's `breastnav.cue` receives for a spoken state Cue.

    Args:
        cue: app.runtime.state.Cue (seq, kind, text, wall).
        volume: 0..1 guidance volume.
        muted: no sound (the text is still shown and logged).
    """
    if not (0.0 <= volume <= 1.0) or not math.isfinite(volume):
        raise ValueError(f"volume: expected 0..1, got {volume!r}")
    pitch = cue.pitch_hz
    return {
        "seq": int(cue.seq),
        "kind": str(cue.kind),
        "text": str(cue.text),
        "pitch_hz": None if pitch is None else float(pitch),
        "volume": float(volume),
        "muted": bool(muted),
        "sent_ms": float(cue.wall) * 1e3,
    }


def cue_js(cue: Any, *, volume: float, muted: bool) -> str:
    """JavaScript that shows (and speaks) one cue (the page's sound engine must be installed first)."""
    payload = json.dumps(cue_payload(cue, volume=volume, muted=muted))
    return f"if (window.breastnav && window.breastnav.cue) {{ window.breastnav.cue({payload}); }}"


def run_js(client: Any, source: str) -> None:
    """Run `source` in one client's page (per-client message; never broadcast, see the module docstring)."""
    client._websock_connection.queue_message(_messages.RunJavascriptMessage(source=source))
