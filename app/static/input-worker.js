// ripdash input worker: owns the session WebSocket and the driving input, off the page's
// main thread.
//
// Why a worker: the 3D scene (viser, a same-origin iframe) renders on the page's main
// thread, and under software WebGL one frame can hold that thread for a long time. The
// server counts a person's keys as released when no control message has come for 250 ms,
// so the heartbeat must not wait for a frame: this worker has its own thread and timers.
//
// The input state machine lives here, in one place:
//   control   "off"   the page does not drive (RIP, the autopilot, a replay, a viewer)
//             "query" AdaRIP asks this page's person to drive and waits for a key
//             "on"    the person has the wheel (Take over, or a key answering a query)
//   held      the drive keys that count: pressed (not auto-repeated) while control is on
//             or answering a query, and not released since
// Rules:
//   - a key counts only while it is physically down and control is "on": a keydown seen
//     before (or an auto-repeat of a key held across a change) does not count;
//   - every change of control (takeover, hand-back, a query, the episode's end, a reset,
//     the connection lost) clears the held set and sends one zero input at once;
//     the tab hidden or the window losing focus releases every key too;
//   - in "query", a drive key answers: control is "on" from that key, and stays on until
//     a state says otherwise (the server keeps an answered query the person's until they
//     hand back); a state older than this page's own takeover, answer or hand-back (the
//     same control_seq) does not undo it.
//
// Page -> worker:  {op: "open", url} | {op: "close"} | {op: "send", text} | {op: "rendered"}
//                  {op: "state", live, you, done, took, waiting, seq}  (each state drawn)
//                  {op: "key", code, down, repeat}  (every drive key event the page sees)
//                  {op: "pad", throttle, steer}     (a gamepad's reading, on change)
//                  {op: "takeover"} | {op: "handback"} | {op: "release"} (hidden or blurred)
//                  {op: "log"}
// Worker -> page:  {op: "open"} | {op: "message", msg} (parsed here) | {op: "closed", code}
//                  (a state only after the page posted {op: "rendered"} for the previous one)
//                  {op: "control", control, why}    (every change)
//                  {op: "sent", throttle, steer, n, at}  (after a control message for a change)
//                  {op: "log", sent: [[unix ms, throttle, steer], ...]}
"use strict";

const HEARTBEAT_MS = 100;
// a takeover, answer or hand-back of this page stands until a state with a newer
// control_seq comes, or this long (a refused command changes nothing on the server)
const PENDING_MS = 10000;
const KEYS = {
  throttle: [["KeyW", "ArrowUp"], ["KeyS", "ArrowDown"]],
  steer: [["KeyA", "ArrowLeft"], ["KeyD", "ArrowRight"]],
};

let ws = null;
let sent = 0;
const sentLog = []; // [unix ms, throttle, steer] of the last control messages (the browser tests read them)

const M = {
  control: "off",
  held: new Set(),
  pad: { throttle: 0, steer: 0 },
  padArmed: true, // a gamepad counts again once it reads neutral after a change
  seq: null, // the newest control_seq seen
  pending: null, // {seq, control, until}: this page's own change, not in a state yet
  last: "", // the last input sent, as text
};

function now() { return performance.timeOrigin + performance.now(); }

function current() {
  if (M.control !== "on") return { throttle: 0, steer: 0 };
  const axis = ([plus, minus]) => (plus.some((k) => M.held.has(k)) ? 1 : 0) - (minus.some((k) => M.held.has(k)) ? 1 : 0);
  let throttle = axis(KEYS.throttle), steer = axis(KEYS.steer);
  if (M.padArmed) {
    if (M.pad.throttle !== 0) throttle = M.pad.throttle;
    if (M.pad.steer !== 0) steer = M.pad.steer;
  }
  return { throttle: Math.max(-1, Math.min(1, throttle)), steer: Math.max(-1, Math.min(1, steer)) };
}

function sendControl(inp, change) {
  if (!ws || ws.readyState !== 1) return;
  ws.send(JSON.stringify({ type: "control", throttle: inp.throttle, steer: inp.steer }));
  sent += 1;
  sentLog.push([now(), inp.throttle, inp.steer]);
  if (sentLog.length > 600) sentLog.shift();
  // the heartbeat's sends are reported only on a change: fewer messages to the page
  if (change) postMessage({ op: "sent", throttle: inp.throttle, steer: inp.steer, n: sent, at: now() });
}

// the input changed (a key, the pad, a change of control): out at once
function changed() {
  const inp = current();
  const text = `${inp.throttle}|${inp.steer}`;
  if (text === M.last) return;
  M.last = text;
  sendControl(inp, true);
}

function setControl(next, why) {
  if (next === M.control) return;
  const was = M.control;
  M.control = next;
  M.held.clear();
  M.padArmed = M.pad.throttle === 0 && M.pad.steer === 0;
  if (was === "on") { M.last = "0|0"; sendControl({ throttle: 0, steer: 0 }, true); } // the server drops the keys now, not 250 ms later
  else M.last = "";
  postMessage({ op: "control", control: next, why });
  if (next === "on") changed();
}

function mine(control) { M.pending = { seq: M.seq, control, until: Date.now() + PENDING_MS }; }

function onState(f) {
  M.seq = f.seq;
  const derived = !f.live || !f.you || f.done ? "off" : f.took ? "on" : f.waiting ? "query" : "off";
  const p = M.pending;
  if (p && f.seq === p.seq && Date.now() < p.until) return; // the server has not acted on the page's own change yet
  M.pending = null;
  setControl(derived, "state");
}

function onKey(code, down, repeat) {
  if (!down) {
    if (M.held.delete(code)) changed();
    return;
  }
  if (repeat) return; // a key held across a change of control counts after it is pressed again
  if (M.control === "query") { mine("on"); setControl("on", "answered"); }
  if (M.control !== "on") return;
  M.held.add(code);
  changed();
}

function onPad(throttle, steer) {
  M.pad = { throttle, steer };
  if (throttle === 0 && steer === 0) M.padArmed = true;
  else if (M.control === "query" && M.padArmed) { mine("on"); setControl("on", "answered"); M.padArmed = true; } // the pad's move is the answer: it counts
  if (M.control === "on") changed();
}

function release(why) {
  M.held.clear();
  M.padArmed = M.pad.throttle === 0 && M.pad.steer === 0;
  if (M.control === "on") changed();
  postMessage({ op: "control", control: M.control, why });
}

// state messages: the page gets the newest one once it has drawn the previous one, so a
// busy page never works through a backlog (errors and the rest go through at once)
let pendingState = null;
let pageBusy = false;
function fromServer(data) {
  let msg;
  try { msg = typeof data === "string" ? JSON.parse(data) : data; } catch (e) { msg = { type: "error", message: "the server sent a message that does not parse" }; }
  if (msg && msg.type === "state") {
    if (pageBusy) { pendingState = msg; return; }
    pageBusy = true;
  }
  postMessage({ op: "message", msg });
}
function rendered() {
  pageBusy = false;
  if (pendingState !== null) { const d = pendingState; pendingState = null; fromServer(d); }
}

function open(url) {
  close();
  const sock = new WebSocket(url);
  ws = sock;
  sock.onopen = () => { if (ws === sock) postMessage({ op: "open" }); };
  sock.onmessage = (ev) => { if (ws === sock) fromServer(ev.data); };
  sock.onclose = (ev) => {
    if (ws !== sock) return;
    ws = null; pendingState = null; pageBusy = false;
    M.pending = null; setControl("off", "closed");
    postMessage({ op: "closed", code: ev.code });
  };
}

function close() {
  M.pending = null;
  setControl("off", "closed"); // (its zero goes out on the old socket first)
  if (!ws) return;
  const sock = ws;
  ws = null;
  sock.onclose = null;
  sock.close();
}

onmessage = (e) => {
  const m = e.data || {};
  if (m.op === "open") open(m.url);
  else if (m.op === "close") { pendingState = null; pageBusy = false; close(); }
  else if (m.op === "rendered") rendered();
  else if (m.op === "log") postMessage({ op: "log", sent: sentLog.slice() });
  else if (m.op === "send") { if (ws && ws.readyState === 1) ws.send(m.text); }
  else if (m.op === "state") onState(m);
  else if (m.op === "key") onKey(m.code, Boolean(m.down), Boolean(m.repeat));
  else if (m.op === "pad") onPad(Number(m.throttle) || 0, Number(m.steer) || 0);
  else if (m.op === "takeover") { mine("on"); setControl("on", "takeover"); }
  else if (m.op === "handback") { mine("off"); setControl("off", "handback"); }
  else if (m.op === "release") release(m.why || "released");
};

// the heartbeat: while the person has the wheel, the input again every HEARTBEAT_MS
setInterval(() => { if (M.control === "on") sendControl(current(), false); }, HEARTBEAT_MS);
