"""Guidance sound in the browser: the page keeps its own Web Audio clock and schedules the beeps itself.

Why in the page: a beep played when its message arrives keeps the rhythm only while the page's main thread
is free; a page busy drawing (software WebGL, a slow PC) got its messages late and played them in bursts, and
the quickening rhythm, the point of the proximity cue, was lost. So the server sends the beep *plan*
(`beep_plan`: on or off, the latest tip-to-lesion distance and how fast it is closing, the distance -> rate and
pitch mapping, volume) a few times a second, and the page schedules beeps on its AudioContext timeline up to
`LOOKAHEAD_S` ahead, each beep's interval from the distance extrapolated to its time (no nearer than the
mapping's nearest distance), so the rhythm keeps quickening while the page is blocked. The audio thread plays
them on time whatever the main thread does; a new plan cancels the beeps not yet started and continues the
rhythm from the last one played. The page's mapping is the same closed form as `app.ui.guidance`
(`beep_interval_s`, `beep_pitch_hz`); the browser tests compare the two.
Beeps are scheduled no further than `HOLD_S` past the newest plan (the viewer repeats an unchanged plan every
`KEEPALIVE_S`, so a page blocked at any moment still has `LOOKAHEAD_S` of beeps queued): a page that hears
nothing new for `HOLD_S` falls silent instead of beeping stale news. Nothing is ever replayed: the plan has no history.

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
LOOKAHEAD_S = 3.0  # how far ahead the page schedules beeps (the issue saw pages blocked for 2-2.7 s)
HOLD_S = 3.0  # beeps stop this long after the newest plan (the viewer sends one at least every KEEPALIVE_S)
CLOSING_WINDOW_S = 0.6  # the closing speed is fitted over this much distance history
KEEPALIVE_S = 0.5  # an unchanged plan is sent again this often: a blocked page stays covered for LOOKAHEAD_S
STALE_CUE_S = 2.0  # a spoken cue that arrives later than this is shown, not spoken

AUDIO_JS = r"""
(function () {
  var bn = window.breastnav = window.breastnav || {};
  if (bn.audio && bn.audio.version === 2) { return; }
  bn.log = bn.log || [];
  // at most 500 entries; the oldest beep goes first, so the few spoken cues of a case all stay
  bn.trimLog = function () {
    while (bn.log.length > 500) {
      var i = bn.log.findIndex(function (e) { return e.kind === "beep"; });
      bn.log.splice(i >= 0 ? i : 0, 1);
    }
  };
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

  function audible(p) { return p && p.on && !p.muted && p.volume > 0 && p.distance_mm !== null; }
  // The distance -> interval and pitch mapping of app.ui.guidance (same closed form; the tests compare them).
  function closeness(d, m) {
    d = Math.min(Math.max(d, m.near_mm), m.far_mm);
    return Math.log(m.far_mm / d) / Math.log(m.far_mm / m.near_mm);
  }
  A.intervalAt = function (d, m) {
    return m.slowest_interval_s * Math.pow(m.fastest_interval_s / m.slowest_interval_s, closeness(d, m));
  };
  A.pitchAt = function (d, m) { return m.low_pitch_hz * Math.pow(m.high_pitch_hz / m.low_pitch_hz, closeness(d, m)); };
  // The distance at audio time t, extrapolated from the newest plan at its closing speed (never past near_mm).
  A.distanceAt = function (t) {
    var p = A.plan;
    return Math.max(p.mapping.near_mm, p.distance_mm - Math.max(0, p.closing_mm_s) * Math.max(0, t - A.planD0t));
  };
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
  function schedule(t, interval, pitch) {
    var p = A.plan, ctx = A.ctx, osc = ctx.createOscillator(), g = ctx.createGain();
    osc.type = "sine"; osc.frequency.value = pitch;
    g.gain.setValueAtTime(0.0001, t);
    g.gain.exponentialRampToValueAtTime(Math.max(0.0002, p.volume), t + 0.01);
    g.gain.exponentialRampToValueAtTime(0.0001, t + BEEP_S);
    osc.connect(g); g.connect(A.master);
    osc.start(t); osc.stop(t + BEEP_S + 0.02);
    var entry = {t: t, interval_s: interval, pitch_hz: pitch, cancelled: false};
    A.scheduled.push(entry); if (A.scheduled.length > 5000) { A.scheduled.shift(); }
    A.queue.push({t: t, osc: osc, entry: entry});
    bn.log.push({kind: "beep", t_audio: t, pitch_hz: pitch, interval_s: interval, played: true,
                 unlocked: true, muted: false, t_browser: Date.now()});
    bn.trimLog();
  }
  function pump() {
    if (!A.ctx || A.ctx.state !== "running") { return; }
    var now = A.ctx.currentTime;
    A.queue = A.queue.filter(function (b) { return b.t > now - 2.0; });  // > the slowest interval
    var p = A.plan;
    if (!audible(p)) { return; }
    var horizon = Math.min(now + LOOKAHEAD, A.planAt + HOLD);
    var last = A.queue.length ? A.queue[A.queue.length - 1] : null;  // the rhythm goes on from the last beep
    var next = last === null ? now + LEAD : Math.max(last.t + A.intervalAt(A.distanceAt(last.t), p.mapping), now + LEAD);
    while (next <= horizon) {
      var d = A.distanceAt(next), interval = A.intervalAt(d, p.mapping);
      schedule(next, interval, A.pitchAt(d, p.mapping));
      next += interval;
    }
  }
  A.setPlan = function (p, lateS) {
    var prev = A.plan, now = A.ctx ? A.ctx.currentTime : 0;
    A.plan = p;
    A.planAt = now;
    A.planD0t = now - Math.max(0, lateS || 0);  // the audio time the plan's distance was measured at
    var same = prev && audible(prev) === audible(p) && prev.distance_mm === p.distance_mm &&
      prev.closing_mm_s === p.closing_mm_s && prev.volume === p.volume;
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
    bn.trimLog();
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


def mapping(config: GuidanceConfig) -> dict[str, float]:
    """The distance -> beep interval and pitch mapping as the page receives it (`GuidanceConfig` fields)."""
    return {
        "far_mm": config.far_mm,
        "near_mm": config.near_mm,
        "slowest_interval_s": config.slowest_interval_s,
        "fastest_interval_s": config.fastest_interval_s,
        "low_pitch_hz": config.low_pitch_hz,
        "high_pitch_hz": config.high_pitch_hz,
    }


class ClosingSpeed:
    """How fast the tip-to-lesion distance is shrinking (mm/s, >= 0): a least-squares line through the
    distances of the last `window_s` seconds. A receding or stalled needle gives 0."""

    def __init__(self, window_s: float = CLOSING_WINDOW_S) -> None:
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s: expected > 0 s, got {window_s!r}")
        self.window_s = float(window_s)
        self._samples: list[tuple[float, float]] = []

    def update(self, t: float, distance_mm: float | None) -> float:
        """Add the distance at time `t` (s; None or NaN: no tool or lesion, history cleared); returns mm/s."""
        if distance_mm is None or not math.isfinite(distance_mm):
            self._samples.clear()
            return 0.0
        if not self._samples or t > self._samples[-1][0]:
            self._samples.append((float(t), float(distance_mm)))
        self._samples = [s for s in self._samples if s[0] >= t - self.window_s]
        if len(self._samples) < 3:
            return 0.0
        ts = [s[0] for s in self._samples]
        ds = [s[1] for s in self._samples]
        tm, dm = sum(ts) / len(ts), sum(ds) / len(ds)
        var = sum((x - tm) ** 2 for x in ts)
        if var <= 0:
            return 0.0
        slope = sum((x - tm) * (y - dm) for x, y in zip(ts, ds, strict=True)) / var
        return max(0.0, min(50.0, -slope))


def beep_plan(
    snapshot: Any, params: Any, config: GuidanceConfig, *, done: bool = False, closing_mm_s: float = 0.0
) -> dict[str, Any]:
    """The beep plan for this snapshot: beeping while the button is held in the insertion phase, until the
    target is reached. The page turns the distance (extrapolated at `closing_mm_s`) into interval and pitch
    with `mapping` (the guidance's; `interval_s` and `pitch_hz` are the values at the distance as sent).

    Args:
        snapshot: app.runtime.state.Snapshot (decision, device).
        params: app.runtime.state.Params (volume, muted).
        config: the cue mapping.
        done: the procedure is complete (no beeps).
        closing_mm_s: how fast the distance shrinks (`ClosingSpeed`), mm/s.
    Returns:
        {"on", "distance_mm", "closing_mm_s", "interval_s", "pitch_hz", "mapping", "volume", "muted"}.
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
        "distance_mm": round(d, 2) if (on and d is not None) else None,
        "closing_mm_s": round(float(closing_mm_s), 2) if on else 0.0,
        "interval_s": beep_interval_s(d, config) if on else 0.0,
        "pitch_hz": beep_pitch_hz(d, config) if on else 0.0,
        "mapping": mapping(config),
        "volume": float(params.volume),
        "muted": bool(params.muted),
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
