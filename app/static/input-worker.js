// ripdash input worker: owns the session WebSocket, off the page's main thread.
//
// Why: the 3D scene (viser, a same-origin iframe) renders on the page's main thread. Under
// software WebGL (SwiftShader, headless Chromium) one frame can take 300-600 ms, and any
// timer on the main thread waits for it. The server counts a person's keys as released when
// no control message has come for 250 ms, so a heartbeat driven from the main thread let a
// held W drop. This worker has its own thread and timers: it sends the current input on
// every change the page posts, and again every HEARTBEAT_MS while the person drives,
// whatever the page is drawing. It also carries the page's commands and forwards the
// server's messages (state, errors) to the page.
//
// Page -> worker:  {op: "open", url} | {op: "close"} | {op: "send", text}
//                  {op: "input", active, throttle, steer}   (every change, and on each state)
// Worker -> page:  {op: "open"} | {op: "message", msg} (parsed here) | {op: "closed", code}
//                  (a state only after the page posted {op: "rendered"} for the previous one)
//                  {op: "sent", throttle, steer, n, at}    (after a control message for a change)
//                  {op: "log", sentAt}                     (asked with {op: "log"})
"use strict";

const HEARTBEAT_MS = 100;
let ws = null;
let active = false;
let input = { throttle: 0, steer: 0 };
let sent = 0;
const sentAt = []; // unix ms of the last control messages sent (the browser test reads the gaps)

function sendControl(change) {
  if (!ws || ws.readyState !== 1 || !active) return;
  ws.send(JSON.stringify({ type: "control", throttle: input.throttle, steer: input.steer }));
  sent += 1;
  sentAt.push(performance.timeOrigin + performance.now());
  if (sentAt.length > 400) sentAt.shift();
  // the heartbeat's sends are reported only when the page asked (a change): fewer messages
  if (change) postMessage({ op: "sent", throttle: input.throttle, steer: input.steer, n: sent, change: true, at: performance.timeOrigin + performance.now() });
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
  sock.onclose = (ev) => { if (ws === sock) { ws = null; pendingState = null; pageBusy = false; postMessage({ op: "closed", code: ev.code }); } };
}

function close() {
  if (!ws) return;
  const sock = ws;
  ws = null;
  sock.onclose = null;
  sock.close();
}

onmessage = (e) => {
  const m = e.data || {};
  if (m.op === "open") open(m.url);
  else if (m.op === "close") { active = false; pendingState = null; pageBusy = false; close(); }
  else if (m.op === "rendered") rendered();
  else if (m.op === "log") postMessage({ op: "log", sentAt: sentAt.slice() });
  else if (m.op === "send") { if (ws && ws.readyState === 1) ws.send(m.text); }
  else if (m.op === "input") {
    const changed = m.throttle !== input.throttle || m.steer !== input.steer || Boolean(m.active) !== active;
    active = Boolean(m.active);
    input = { throttle: m.throttle, steer: m.steer };
    if (changed) sendControl(true); // every change goes out at once (only while driving)
  }
};

setInterval(() => sendControl(false), HEARTBEAT_MS);
