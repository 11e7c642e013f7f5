// Runs the firmware checks (tests/device/mpy/firmware_checks.py) under real MicroPython: the WebAssembly port
// from npm, @micropython/micropython-webassembly-pyscript. The firmware sources are copied unchanged into
// MicroPython's in-memory file system as package `device.firmware`, exactly as they would be copied to a board.
//
//   npm ci --prefix tests/device/mpy          # once: installs the pinned MicroPython into tests/device/mpy/node_modules
//   node tests/device/mpy/run_firmware_tests.mjs [path/to/micropython.mjs]
//
// Prints one line per check ("PASS name" / "FAIL name: error") and a last line
// `RESULT {"implementation": ..., "passed": N, "failed": M, "names": [...]}`, then
// `HEAP {"import": bytes, "ticks_1000": bytes, "ticks_3000": bytes, ...}` (the firmware's live heap);
// exit code 0 only if all checks passed.
// Exit code 3: the MicroPython package was not found (the pytest wrapper turns that into a skip with the reason).

import fs from "node:fs";
import path from "node:path";
import { fileURLToPath, pathToFileURL } from "node:url";

const here = path.dirname(fileURLToPath(import.meta.url));
const repo = path.resolve(here, "..", "..", "..");
const PKG = path.join("@micropython", "micropython-webassembly-pyscript", "micropython.mjs");

// `--part=recording` (the checks on RecordingHAL + its heap) or `--part=board` (the checks on the board HAL + the
// board-only checks + the board's loop rate and heap); default both
const flags = process.argv.slice(2).filter((a) => a.startsWith("--"));
const positional = process.argv.slice(2).filter((a) => !a.startsWith("--"));
const part = (flags.find((f) => f.startsWith("--part=")) || "--part=all").slice(7);
const runRecording = part === "all" || part === "recording";
const runBoard = part === "all" || part === "board";

function findMicroPython() {
  const candidates = [];
  if (positional[0]) candidates.push(path.resolve(positional[0]));
  if (process.env.BREASTNAV_MICROPYTHON_MJS) candidates.push(path.resolve(process.env.BREASTNAV_MICROPYTHON_MJS));
  candidates.push(path.join(here, "node_modules", PKG));
  candidates.push(path.join(repo, "node_modules", PKG));
  return candidates.find((p) => fs.existsSync(p));
}

const mjs = findMicroPython();
if (!mjs) {
  console.error(`MicroPython not found: run \`npm ci --prefix ${path.relative(process.cwd(), here) || "."}\` (looked for ${PKG})`);
  process.exit(3);
}

const { loadMicroPython } = await import(pathToFileURL(mjs).href);
const lines = [];
const mp = await loadMicroPython({
  heapsize: 8 * 1024 * 1024,
  stdout: (line) => {
    lines.push(line);
    console.log(line);
  },
  stderr: (line) => console.error(line),
});

// the sources, unchanged, under /bn (as `breastnav device flash` lays them out on the board), plus the checks
function install(m) {
  m.FS.mkdir("/bn");
  m.FS.mkdir("/bn/device");
  m.FS.mkdir("/bn/device/firmware");
  m.FS.mkdir("/bn/device/firmware/boards");
  m.FS.writeFile("/bn/device/__init__.py", fs.readFileSync(path.join(repo, "device", "__init__.py")));
  for (const sub of ["", "boards"]) {
    const dir = path.join(repo, "device", "firmware", sub);
    for (const name of fs.readdirSync(dir).sort()) {
      if (name.endsWith(".py")) {
        m.FS.writeFile(`/bn/device/firmware/${sub ? sub + "/" : ""}${name}`, fs.readFileSync(path.join(dir, name)));
      }
    }
  }
  for (const name of ["firmware_checks.py", "fake_machine.py", "board_rig.py"]) {
    m.FS.writeFile(`/bn/${name}`, fs.readFileSync(path.join(here, name)));
  }
}
install(mp);

const driver = `
import sys
sys.path.insert(0, "/bn")
import json
import firmware_checks
passed = []
failed = []
for name, check in (firmware_checks.all_checks() if ${runRecording ? "True" : "False"} else []):
    try:
        check()
    except Exception as exc:
        failed.append(name)
        print("FAIL %s: %s %s" % (name, type(exc).__name__, exc))
    else:
        passed.append(name)
        print("PASS %s" % name)
impl = "%s %s" % (sys.implementation.name, ".".join(str(v) for v in sys.implementation.version[:3]))
print("RESULT " + json.dumps({"implementation": impl, "passed": len(passed), "failed": len(failed), "names": passed + failed}))
# the same conformance suite on the board HAL + fake machine, then the board-only checks
import board_rig
board_rig.use(firmware_checks)
BOARD_PARTS = (("BOARD", firmware_checks.all_checks()), ("BOARDONLY", board_rig.board_checks()))
for label, items in (BOARD_PARTS if ${runBoard ? "True" : "False"} else ()):
    passed = []
    failed = []
    for name, check in items:
        try:
            check()
        except Exception as exc:
            failed.append(name)
            print("FAIL %s %s: %s %s" % (label, name, type(exc).__name__, exc))
        else:
            passed.append(name)
            print("PASS %s %s" % (label, name))
    print("RESULT_%s " % label + json.dumps({"passed": len(passed), "failed": len(failed), "names": passed + failed}))
`;

try {
  mp.runPython(driver);
} catch (err) {
  console.error(`MicroPython raised: ${err.type || ""} ${err.message || err}`);
  process.exit(1);
}
const result = lines.filter((l) => l.startsWith("RESULT ")).pop();
if (!result) process.exit(1);
const wanted = runBoard ? ["RESULT ", "RESULT_BOARD ", "RESULT_BOARDONLY "] : ["RESULT "];
const failedAny = wanted.some((p) => {
  const r = lines.filter((l) => l.startsWith(p)).pop();
  return !r || JSON.parse(r.slice(p.length)).failed !== 0;
});

// Heap use of the firmware on a fresh interpreter: after import, and live after 1000 and 3000 control ticks
// (this port only frees garbage between runPython calls, so the loop runs in chunks of 100 ticks).
async function heapUse() {
  const m = await loadMicroPython({ heapsize: 256 * 1024, stdout: (l) => lines.push(l), stderr: (l) => console.error(l) });
  install(m);
  m.runPython('import sys, gc\nsys.path.insert(0, "/bn")\ngc.collect()\nBASE = gc.mem_alloc()');
  m.runPython("from device.firmware.controller import Config, Firmware\nfrom device.firmware.hal import RecordingHAL\nfrom device.firmware import nmea");
  m.runPython(`
gc.collect()
HEAP = {"import": gc.mem_alloc() - BASE}
hal = RecordingHAL()
hal.button_raw = True
fw = Firmware(hal, Config())
T = [0]
SEQ = [0]
def send(tag, *fields):
    SEQ[0] += 1
    fw.feed(nmea.encode(tag, [SEQ[0]] + list(fields)))
def run(n):
    t = T[0]
    for _ in range(n):
        if t % 50 == 0:
            send("HBT")
        if t == 200:
            send("SET", 30.0, 10.0)
        fw.tick(t)
        hal.step(0.001)
        hal.output = bytearray()
        t += 1
    T[0] = t
`);
  for (let k = 1; k <= 30; k++) {
    m.runPython("run(100)");
    if (k === 10 || k === 30) m.runPython(`gc.collect()\nHEAP["ticks_%d" % T[0]] = gc.mem_alloc() - BASE`);
  }
  m.runPython('import json\naz, el = fw.measured_angles()\nHEAP["az"] = az\nHEAP["el"] = el\nprint("HEAP " + json.dumps(HEAP))');
}
if (runRecording) await heapUse();
const heap = lines.filter((l) => l.startsWith("HEAP ")).pop();
if (heap) console.log(heap);

// The board: loop rate of pico_w.loop_once (the fake physics excluded) and the live heap, on a fresh interpreter
// with a board-sized heap (the RP2040 port leaves ~190 kB to Python).
async function boardUse() {
  const m = await loadMicroPython({ heapsize: 192 * 1024, stdout: (l) => lines.push(l), stderr: (l) => console.error(l) });
  install(m);
  m.runPython('import sys, gc, time\nsys.path.insert(0, "/bn")\ngc.collect()\nBASE = gc.mem_alloc()');
  m.runPython("import board_rig\nMETER = board_rig.Meter(time)\ngc.collect()\nB = {'after_setup': gc.mem_alloc() - BASE}");
  for (let k = 1; k <= 30; k++) {
    m.runPython("METER.run(100)");
    if (k === 10 || k === 30) m.runPython(`gc.collect()\nB["live_after_%d" % METER.t] = gc.mem_alloc() - BASE`);
  }
  m.runPython('import json\nr = METER.result()\nr.update(B)\nr["heap_total"] = gc.mem_alloc() + gc.mem_free()\nprint("BOARD " + json.dumps(r))');
}
if (runBoard) await boardUse();
const board = lines.filter((l) => l.startsWith("BOARD ")).pop();
if (board) console.log(board);
process.exit(!failedAny && (board || !runBoard) ? 0 : 1);
