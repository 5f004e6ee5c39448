// wpe play: the page side of wpe.play.server's websocket protocol. No dependencies.
"use strict";

const $ = (id) => document.getElementById(id);
// Everything the page knows, also read by tests through the DevTools protocol.
const state = (window.playState = {
  connected: false, frames: 0, t: 0, mode: "keys", paused: true, magnitude: 0, start: null,
  errors: [], saved: null, message: "", bindings: [], simulator: null,
});
const ws = new WebSocket(`ws://${location.host}/ws`);
const send = (msg) => ws.readyState === WebSocket.OPEN && ws.send(JSON.stringify(msg));

let actionKeys = new Set();
const held = new Set();

ws.onopen = () => { state.connected = true; $("connection").textContent = "connected"; $("connection").className = "good"; };
ws.onclose = (e) => {
  state.connected = false;
  $("connection").textContent = `disconnected${e.reason ? ": " + e.reason : ""}`;
  $("connection").className = "bad";
};
ws.onmessage = (event) => {
  const msg = JSON.parse(event.data);
  ({ hello, state: onState, frame, saved, error })[msg.type]?.(msg);
};

function hello(msg) {
  $("run").textContent = msg.run;
  state.bindings = msg.bindings;
  state.simulator = msg.simulator;
  actionKeys = new Set(msg.bindings.flatMap((b) => [b.plus, b.minus]));
  const table = $("bindings");
  for (const b of msg.bindings) {
    const row = table.insertRow();
    row.insertCell().textContent = b.name;
    row.insertCell().innerHTML = `<kbd>${b.plus.toUpperCase()}</kbd>`;
    row.insertCell().innerHTML = `<kbd>${b.minus.toUpperCase()}</kbd>`;
  }
  $("start-seed-label").hidden = $("sim-panel").hidden = $("error-panel").hidden = !msg.simulator;
  $("start-episode-label").hidden = !!msg.simulator;
  for (const id of msg.starts) $("start-episode").add(new Option(id, id));
  $("mode").disabled = !msg.policy;
  $("mode").title = msg.policy ? `T: ${msg.policy}` : "start wpe play with --policy SPEC";
  $("context").max = $("horizon").max = msg.window - 1;
}

function onState(msg) {
  Object.assign(state, { mode: msg.mode, paused: msg.paused, magnitude: msg.magnitude, start: msg.start });
  $("pause").textContent = msg.paused ? "run (P)" : "pause (P)";
  $("paused-name").textContent = msg.paused ? "paused" : "running";
  $("mode").textContent = msg.mode === "policy" ? "take over (T)" : "hand to policy (T)";
  $("mode-name").textContent = msg.mode;
  $("magnitude").textContent = msg.magnitude.toFixed(1);
  if (document.activeElement !== $("context")) $("context").value = msg.context;
  if (document.activeElement !== $("horizon")) $("horizon").value = msg.horizon;
  $("instruction").textContent = msg.instruction ?? "";
  if (state.simulator) { $("sim-seed").textContent = msg.start; $("start-seed").value = msg.start; }
  else $("start-episode").value = msg.start;
}

function frame(msg) {
  state.frames += 1;
  state.t = msg.t;
  if (msg.t === 0) state.errors = [];
  if (msg.error !== null) state.errors.push([msg.t, msg.error]);
  $("wm").src = msg.wm;
  if (msg.sim) $("sim").src = msg.sim;
  $("t").textContent = msg.t;
  if (msg.fps !== null) $("fps").textContent = msg.fps.toFixed(2);
  $("action").textContent = msg.action ? msg.action.map((v) => v.toFixed(2)).join(", ") : "–";
  drawErrors();
}

function saved(msg) {
  state.saved = msg;
  say(`saved ${msg.episode} in ${msg.dataset}, video ${msg.video}`);
}

function error(msg) { say(msg.message); }

function say(text) { state.message = text; $("message").textContent = text; }

function drawErrors() {
  const canvas = $("error"), g = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height, pad = 30;
  g.clearRect(0, 0, w, h);
  g.strokeStyle = "#888";
  g.strokeRect(pad, 5, w - pad - 5, h - pad - 5);
  const pts = state.errors;
  if (!pts.length) return;
  const tMax = Math.max(1, ...pts.map((p) => p[0])), eMax = Math.max(1e-6, ...pts.map((p) => p[1]));
  const x = (t) => pad + (t / tMax) * (w - pad - 10), y = (e) => h - pad - (e / eMax) * (h - pad - 10);
  g.fillStyle = "#444";
  g.font = "11px sans-serif";
  g.fillText(eMax.toPrecision(2), 2, 14);
  g.fillText("0", 18, h - pad);
  g.fillText(`frame ${tMax}`, w - 60, h - 10);
  g.strokeStyle = "#c33";
  g.beginPath();
  pts.forEach(([t, e], i) => (i ? g.lineTo(x(t), y(e)) : g.moveTo(x(t), y(e))));
  g.stroke();
}

// --- keys ----------------------------------------------------------------------------------

const controlKeys = {
  p: () => send({ type: "pause", paused: !state.paused }),
  n: () => send({ type: "step" }),
  t: () => send({ type: "mode", mode: state.mode === "policy" ? "keys" : "policy" }),
  "[": () => send({ type: "magnitude", steps: -1 }),
  "]": () => send({ type: "magnitude", steps: 1 }),
};
const typing = (e) => ["INPUT", "SELECT", "TEXTAREA"].includes(e.target.tagName);

document.addEventListener("keydown", (e) => {
  if (typing(e) || e.ctrlKey || e.metaKey || e.altKey) return;
  const key = e.key.toLowerCase();
  if (actionKeys.has(key)) {
    e.preventDefault();
    if (!held.has(key)) { held.add(key); send({ type: "keys", down: [...held] }); }
  } else if (controlKeys[key] && !e.repeat) {
    e.preventDefault();
    controlKeys[key]();
  }
});
document.addEventListener("keyup", (e) => {
  const key = e.key.toLowerCase();
  if (held.delete(key)) send({ type: "keys", down: [...held] });
});
// Keys released while the page had no focus never send keyup: let go of them all.
window.addEventListener("blur", () => { held.clear(); send({ type: "keys", down: [] }); });

// --- buttons -------------------------------------------------------------------------------

$("pause").onclick = controlKeys.p;
$("step").onclick = controlKeys.n;
$("mode").onclick = controlKeys.t;
$("mag-down").onclick = controlKeys["["];
$("mag-up").onclick = controlKeys["]"];
$("reset").onclick = () => send({
  type: "reset", start: state.simulator ? Number($("start-seed").value) : $("start-episode").value,
});
$("apply-sampler").onclick = () => send({
  type: "sampler", context: Number($("context").value), horizon: Number($("horizon").value),
});
$("save").onclick = () => { say("saving…"); send({ type: "save" }); };
// Buttons keep the focus after a click; give it back so keys drive again.
for (const b of document.querySelectorAll("button")) b.addEventListener("click", () => b.blur());
