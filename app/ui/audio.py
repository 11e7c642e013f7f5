"""Guidance cues in the browser: Web Audio beeps, speech synthesis, a visible text fallback, a cue log.

viser 1.1.1 has no public audio API, so the viewer sends JavaScript to each client through viser's private
`RunJavascriptMessage`, *per client* (`client._websock_connection.queue_message`): a message broadcast from the
server would be kept in its state buffer and replayed to every client that connects later.

`BOOTSTRAP_JS` defines `window.breastnav = {beep(pitchHz, durMs, volume), say(text), cue(obj), log: []}`.
Browsers only allow audio after a user gesture, so the AudioContext is created/resumed on the first
pointerdown/keydown; before that (and when speech synthesis is missing or muted) the text overlay still shows
the cue. Every cue is appended to `window.breastnav.log` so headless browser tests can assert it.
"""

from __future__ import annotations

import json
import math
from typing import Any

from viser import _messages

BEEP_MS = 90.0  # beep duration
SPOKEN_KINDS = ("aligned", "target_reached", "warning", "info")

BOOTSTRAP_JS = r"""
(function () {
  if (window.breastnav && window.breastnav.version === 1) { return; }
  var bn = { version: 1, log: [], unlocked: false, ctx: null };
  window.breastnav = bn;
  function overlay() {
    var el = document.getElementById("breastnav-cue");
    if (!el) {
      el = document.createElement("div");
      el.id = "breastnav-cue";
      el.setAttribute("role", "status");
      el.setAttribute("aria-live", "polite");
      el.style.cssText = "position:fixed;left:50%;bottom:16px;transform:translateX(-50%);z-index:100000;" +
        "background:rgba(20,20,30,0.85);color:#fff;font:600 16px sans-serif;padding:6px 14px;" +
        "border-radius:6px;pointer-events:none;max-width:70vw;text-align:center;display:none";
      document.body.appendChild(el);
    }
    return el;
  }
  bn.show = function (text, kind) {
    var el = overlay();
    el.textContent = text;
    el.style.background = kind === "warning" ? "rgba(170,30,30,0.9)" :
      (kind === "target_reached" || kind === "aligned") ? "rgba(20,120,60,0.9)" : "rgba(20,20,30,0.85)";
    el.style.display = "block";
    clearTimeout(bn._hide);
    bn._hide = setTimeout(function () { el.style.display = "none"; }, 4000);
  };
  function unlock() {
    try {
      var AC = window.AudioContext || window.webkitAudioContext;
      if (AC && !bn.ctx) { bn.ctx = new AC(); }
      if (bn.ctx && bn.ctx.state === "suspended") { bn.ctx.resume(); }
      bn.unlocked = true;
    } catch (e) { bn.audioError = String(e); }
  }
  window.addEventListener("pointerdown", unlock, true);
  window.addEventListener("keydown", unlock, true);
  bn.beep = function (pitchHz, durMs, volume) {
    if (!bn.ctx || volume <= 0) { return false; }
    try {
      var t0 = bn.ctx.currentTime, osc = bn.ctx.createOscillator(), g = bn.ctx.createGain();
      osc.type = "sine";
      osc.frequency.value = pitchHz;
      g.gain.setValueAtTime(0.0001, t0);
      g.gain.exponentialRampToValueAtTime(Math.max(0.0002, volume), t0 + 0.01);
      g.gain.exponentialRampToValueAtTime(0.0001, t0 + durMs / 1000.0);
      osc.connect(g); g.connect(bn.ctx.destination);
      osc.start(t0); osc.stop(t0 + durMs / 1000.0 + 0.02);
      return true;
    } catch (e) { bn.audioError = String(e); return false; }
  };
  bn.say = function (text, volume) {
    bn.show(text);
    if (!window.speechSynthesis || !window.SpeechSynthesisUtterance || volume <= 0) { return false; }
    try {
      var u = new SpeechSynthesisUtterance(text);
      u.volume = Math.min(1, Math.max(0, volume === undefined ? 1 : volume));
      window.speechSynthesis.speak(u);
      return true;
    } catch (e) { bn.audioError = String(e); return false; }
  };
  bn.cue = function (c) {
    var vol = c.muted ? 0 : c.volume, played = false;
    if (c.kind === "beep") {
      played = bn.beep(c.pitch_hz || 880, c.dur_ms || 90, vol);
      if (c.text) { bn.show(c.text, c.kind); }
    } else {
      played = bn.say(c.text, vol);
      bn.show(c.text, c.kind);
    }
    c.played = played; c.unlocked = bn.unlocked; c.t_browser = Date.now();
    bn.log.push(c);
    if (bn.log.length > 500) { bn.log.shift(); }
    return played;
  };
})();
"""


def cue_payload(cue: Any, *, volume: float, muted: bool) -> dict[str, Any]:
    """The JSON object the browser's `breastnav.cue` receives for a state Cue.

    Args:
        cue: app.runtime.state.Cue (seq, kind, text, pitch_hz).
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
        "dur_ms": BEEP_MS,
        "volume": float(volume),
        "muted": bool(muted),
    }


def cue_js(cue: Any, *, volume: float, muted: bool) -> str:
    """JavaScript that plays one cue (assumes BOOTSTRAP_JS ran first on that client)."""
    payload = json.dumps(cue_payload(cue, volume=volume, muted=muted))
    return f"if (window.breastnav) {{ window.breastnav.cue({payload}); }}"


def run_js(client: Any, source: str) -> None:
    """Run `source` in one client's page (per-client message; never broadcast, see the module docstring)."""
    client._websock_connection.queue_message(_messages.RunJavascriptMessage(source=source))


def install(client: Any) -> None:
    """Define `window.breastnav` in this client's page (idempotent in the browser)."""
    run_js(client, BOOTSTRAP_JS)
