// ripdash operator page: plain JS, no build step.
// The 3D scene is viser's client in a SAME-ORIGIN iframe (/viser/ served by our FastAPI,
// pointed at the session's viser websocket). Driving keys are captured here, in the capture
// phase, on this window AND on the iframe's window, so viser's camera hotkeys (W/A/S/D and
// arrows move its camera) never see them while a person drives; the keys go over our
// WebSocket at 25 Hz.
"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const TOKEN = params.get("token");
const SEND_HZ = 25;
const DRIVE_KEYS = new Set(["KeyW", "KeyA", "KeyS", "KeyD", "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight"]);

let info = null;
let sid = null;
let ws = null;
let st = null; // latest state
let iframePort = null;
const held = new Set();
let inputLog = "";

function log(msg) {
  const d = document.createElement("div");
  d.textContent = new Date().toLocaleTimeString() + " " + msg;
  $("log").prepend(d);
}

async function api(method, path, body) {
  const headers = { "Content-Type": "application/json" };
  if (TOKEN) headers["Authorization"] = "Bearer " + TOKEN;
  const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const j = await r.json().catch(() => ({}));
  if (!r.ok) {
    const m = typeof j.detail === "string" ? j.detail : JSON.stringify(j.detail);
    log(`${method} ${path}: ${r.status} ${m}`);
    throw new Error(m);
  }
  return j;
}

function fillSelect(el, values, value) {
  el.innerHTML = "";
  for (const v of values) {
    const o = document.createElement("option");
    o.value = o.textContent = v;
    el.appendChild(o);
  }
  if (value !== undefined) el.value = value;
}

async function refreshSessions(select) {
  const list = await api("GET", "/api/sessions");
  const sel = $("session-select");
  sel.innerHTML = "";
  for (const s of list) {
    const o = document.createElement("option");
    o.value = s.id;
    o.textContent = `${s.id} · ${s.task}${s.kind === "replay" ? " (replay)" : ""}`;
    sel.appendChild(o);
  }
  const want = select || sid || (list.length && list[list.length - 1].id); // the newest
  if (want) {
    sel.value = want;
    if (want !== sid) openSession(want);
  }
  $("empty").classList.toggle("hidden", list.length > 0);
}

async function refreshRecordings() {
  const list = await api("GET", "/api/recordings");
  const ul = $("recordings");
  ul.innerHTML = "";
  for (const r of list.slice(-15).reverse()) {
    const li = document.createElement("li");
    li.innerHTML = `${r.name} <span class="small">${r.frames} steps</span> <a href="/api/recordings/${encodeURIComponent(r.name)}/download">zip</a> `;
    const b = document.createElement("button");
    b.textContent = "replay";
    b.onclick = async () => { const s = await api("POST", `/api/recordings/${encodeURIComponent(r.name)}/replay`); refreshSessions(s.id); };
    li.appendChild(b);
    for (const sc of r.scenes || []) {
      const a = document.createElement("a");
      a.href = `/viser/?playbackPath=/api/recordings/${encodeURIComponent(r.name)}/files/${sc}`;
      a.target = "_blank";
      a.textContent = " 3D";
      a.title = "viser's own player: " + sc;
      li.appendChild(a);
    }
    ul.appendChild(li);
  }
}

// a tab names itself (?name=... or a stable random name per tab), so a second tab reads
// "operated by tab-3f2a" instead of a generic name
function tabName() {
  let n = params.get("name") || sessionStorage.getItem("ripdash-tab");
  if (!n) { n = "tab-" + Math.random().toString(16).slice(2, 6); }
  sessionStorage.setItem("ripdash-tab", n);
  return n;
}
document.title = `ripdash · ${tabName()}`;

function openSession(id) {
  sid = id;
  if (ws) { ws.onclose = null; ws.close(); }
  iframePort = null;
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const q = new URLSearchParams({ role: "operator", name: tabName() });
  if (TOKEN) q.set("token", TOKEN);
  ws = new WebSocket(`${proto}://${location.host}/ws/sessions/${id}?${q}`);
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "state") render(m);
    else if (m.type === "error") log(m.message);
    else if (m.type === "hello" && m.locked) log(`session operated by ${m.operator && m.operator.name}: you are a viewer`);
  };
  ws.onclose = () => { log("connection closed; reconnecting"); setTimeout(() => { if (sid === id) openSession(id); }, 1000); };
}

function cmd(action, extra) {
  if (!ws || ws.readyState !== 1) return log("not connected");
  ws.send(JSON.stringify({ type: "cmd", action, ...(extra || {}) }));
}

function fmt(x, d = 3) { return x === null || x === undefined ? "—" : Number(x).toPrecision(d); }

function setIframe(port) {
  if (port === iframePort) return;
  iframePort = port;
  const fr = $("viser");
  const wsUrl = `ws://${location.hostname}:${port}`;
  // extra viser client options from our own URL, e.g. /?viser=fixedDpr%3D0.5 (software WebGL)
  const extra = params.get("viser") ? "&" + params.get("viser") : "";
  fr.src = `/viser/?websocket=${encodeURIComponent(wsUrl)}&hideViserLogo${extra}`;
}

// the person is in control after pressing Take over, or after answering AdaRIP's query with
// a drive key; a pending query is NOT answered by the page on its own (the session waits)
let inControl = false;
let tookAt = 0; // ms: a takeover's first states may predate it
function driving() {
  return inControl && st && st.you_operate && st.intervening && st.kind !== "replay";
}

function render(s) {
  st = s;
  if ((!s.intervening || !s.you_operate) && Date.now() - tookAt > 2000) inControl = false;
  if (s.viser_port) setIframe(s.viser_port);
  $("empty").classList.add("hidden");
  $("s-mode").textContent = s.mode + (s.reason ? ` — ${s.reason}` : "");
  $("s-mode").className = s.mode;
  $("s-driver").textContent = s.driver;
  $("s-driver").className = s.driver;
  $("s-task").textContent = `${s.task} · ${s.seed}`;
  $("s-step").textContent = `${s.step} · ${fmt(s.t, 4)} s`;
  $("s-speed").textContent = `${fmt(s.speed)} m/s`;
  $("s-u").textContent = `${fmt(s.u)} / ${fmt(s.tau)}`;
  $("s-n").textContent = `${s.num_candidates ?? "—"} · ${s.num_members ?? "—"}`;
  $("s-inf").textContent = s.infractions;
  $("s-buffer").textContent = s.kind === "replay" ? "—" : `${s.buffer_size} demonstrations`;
  $("s-version").textContent = s.model_version + (s.adapting ? " (adapting…)" : "");
  $("s-rec").textContent = s.recording || "—";
  const t = s.timings || {};
  $("s-ms").textContent = t.plan_ms !== undefined ? `sim ${t.simulate_ms.toFixed(1)} · plan ${t.plan_ms.toFixed(1)} · draw ${t.draw_ms.toFixed(1)} · rec ${t.record_ms.toFixed(1)}` : "—";
  const lock = $("lock");
  if (s.operator) {
    lock.textContent = s.you_operate ? "you operate" : `operated by ${s.operator.name}`;
    lock.className = "lock " + (s.you_operate ? "mine" : "other");
  } else { lock.textContent = "no operator"; lock.className = "lock"; }
  const live = s.kind !== "replay";
  for (const b of ["btn-takeover", "btn-handback", "btn-adapt"]) $(b).disabled = !live || !s.takeover_allowed || !s.you_operate;
  $("btn-takeover").disabled ||= s.intervening && s.driver === "person";
  $("btn-handback").disabled ||= !s.intervening;
  $("btn-adapt").disabled ||= !s.buffer_size || s.adapting;
  const p = $("prompt");
  if (live && s.mode === "waiting" && s.reason && s.reason.startsWith("AdaRIP")) {
    p.className = "prompt";
    p.textContent = `RIP is unsure: u = ${fmt(s.u)} > tau = ${fmt(s.tau)}. Take the wheel (hold W/A/S/D), or Hand back.`;
  } else if (driving()) {
    p.className = "prompt driving";
    p.textContent = `You are driving (${s.driver}) — W/S throttle/brake, A/D steer. Hand back when done.`;
  } else p.className = "prompt hidden";
  if (!s.picked) $("picked").textContent = "";
  else {
    const ll = s.picked.loglik.map((v) => v.toFixed(2)).join(", ");
    $("picked").innerHTML = `<b>candidate ${s.picked.index}</b>${s.picked.chosen ? " (chosen)" : ""}: log q_k = [${ll}] · score ${fmt(s.picked.score, 4)} · variance ${fmt(s.picked.variance)}`;
  }
  renderEvents(s.events || []);
  drawTimeline(s.timeline, s.inspecting !== undefined && s.inspecting !== null ? null : s.t);
  $("replay").classList.toggle("hidden", live);
  if (!live) { $("scrub").max = s.frames - 1; $("scrub").value = s.frame; $("scrub-label").textContent = `${s.frame}/${s.frames - 1}`; }
}

// -- driving input ---------------------------------------------------------------------
function onKey(ev) {
  if (!DRIVE_KEYS.has(ev.code)) return;
  const tag = (ev.target && ev.target.tagName) || "";
  if (tag === "INPUT" || tag === "SELECT" || tag === "TEXTAREA") return;
  if (!driving() && !(st && st.mode === "waiting")) return; // not in control: viser may use the keys
  ev.preventDefault();
  ev.stopImmediatePropagation();
  if (ev.type === "keydown") { held.add(ev.code); if (st && st.mode === "waiting" && st.you_operate) { inControl = true; tookAt = Date.now(); } }
  else held.delete(ev.code);
  if (!ev.repeat) sendInput(); // every change goes out as it happens (the interval only keeps it alive)
}
function attachKeys(win) {
  win.addEventListener("keydown", onKey, true);
  win.addEventListener("keyup", onKey, true);
  win.addEventListener("blur", () => held.clear());
}
attachKeys(window);
$("viser").addEventListener("load", () => {
  try { attachKeys($("viser").contentWindow); } catch (e) { log("cannot capture keys in the scene: " + e); }
});

function currentInput() {
  let th = (held.has("KeyW") || held.has("ArrowUp") ? 1 : 0) - (held.has("KeyS") || held.has("ArrowDown") ? 1 : 0);
  let steer = (held.has("KeyA") || held.has("ArrowLeft") ? 1 : 0) - (held.has("KeyD") || held.has("ArrowRight") ? 1 : 0);
  for (const g of (navigator.getGamepads ? navigator.getGamepads() : [])) {
    if (!g) continue;
    const ax = g.axes[0] || 0, trig = (g.buttons[7] ? g.buttons[7].value : 0) - (g.buttons[6] ? g.buttons[6].value : 0);
    if (Math.abs(ax) > 0.08) steer = -ax; // stick right -> steer right (negative = right)
    if (Math.abs(trig) > 0.05) th = trig;
  }
  return { throttle: Math.max(-1, Math.min(1, th)), steer: Math.max(-1, Math.min(1, steer)) };
}

// the server counts the keys as released after 250 ms without a message: a held key is
// sent again at SEND_HZ, and every keydown/keyup at once
function sendInput() {
  if (!ws || ws.readyState !== 1 || !(driving() || (st && st.mode === "waiting" && st.you_operate && inControl))) { $("input").textContent = "—"; return; }
  const inp = currentInput();
  ws.send(JSON.stringify({ type: "control", ...inp }));
  $("input").textContent = `throttle ${inp.throttle.toFixed(1)}, steer ${inp.steer.toFixed(1)}`;
}
setInterval(sendInput, 1000 / SEND_HZ);
$("hz").textContent = SEND_HZ;

// -- buttons ---------------------------------------------------------------------------
function formBody() {
  const b = { task: $("f-task").value, agent: $("f-agent").value, planner: $("f-planner").value, query: $("f-query").value, seed: Number($("f-seed").value || 0) };
  if ($("f-K").value) b.K = Number($("f-K").value);
  if ($("f-tau").value) b.tau = Number($("f-tau").value);
  return b;
}
$("btn-new").onclick = async () => { const s = await api("POST", "/api/sessions", formBody()); log(`session ${s.id} created`); refreshSessions(s.id); };
$("btn-demo").onclick = async () => { const s = await api("POST", "/api/demo"); log(`demo ${s.id} running`); refreshSessions(s.id); };
$("session-select").onchange = (e) => openSession(e.target.value);
$("btn-step").onclick = () => (st && st.kind === "replay" ? api("POST", `/api/sessions/${sid}/step`) : cmd("step"));
$("btn-run").onclick = () => (st && st.kind === "replay" ? api("POST", `/api/sessions/${sid}/run`) : cmd("run"));
$("btn-pause").onclick = () => (st && st.kind === "replay" ? api("POST", `/api/sessions/${sid}/pause`) : cmd("pause"));
$("btn-reset").onclick = () => cmd("reset");
$("btn-delete").onclick = async () => { await api("DELETE", `/api/sessions/${sid}`); sid = null; if (ws) { ws.onclose = null; ws.close(); } $("viser").src = "about:blank"; iframePort = null; refreshSessions(); refreshRecordings(); };
$("btn-takeover").onclick = () => { inControl = true; tookAt = Date.now(); cmd("takeover"); $("btn-takeover").blur(); };
$("btn-handback").onclick = () => cmd("handback");
$("btn-adapt").onclick = () => cmd("adapt");
$("btn-refresh-rec").onclick = refreshRecordings;
$("scrub").oninput = (e) => api("POST", `/api/sessions/${sid}/seek`, { frame: Number(e.target.value) });
for (const b of document.querySelectorAll("button")) b.addEventListener("keydown", (e) => { if (DRIVE_KEYS.has(e.code) || e.code === "Space") e.preventDefault(); });

(async function init() {
  info = await api("GET", "/api/info");
  const d = info.defaults;
  fillSelect($("f-task"), info.tasks, d.task);
  fillSelect($("f-agent"), info.agents, d.agent);
  fillSelect($("f-planner"), info.planners, d.planner);
  fillSelect($("f-query"), info.query_modes, d.query);
  await refreshSessions();
  refreshRecordings();
})();

// -- the timeline: the episode's whole history, from the state (late viewers get all of it) --
const TL = { pad: { l: 34, r: 6, t: 6, b: 4 }, lanes: ["query", "takeover", "intervention", "hand_back", "infraction"], lane: 11, data: null, x: null };
const TL_COLOR = { query: "#ffd166", takeover: "#06d6a0", intervention: "#06d6a0", hand_back: "#74a9ff", infraction: "#ef476f" };
function tlGeom(c, tl) {
  const W = c.width, H = c.height, p = TL.pad;
  const plotH = H - p.t - p.b - TL.lanes.length * TL.lane - 12;
  const ts = tl.t.concat(tl.marks.map((m) => m.t));
  const t0 = 0, t1 = Math.max(1, ...ts);
  const us = tl.u.filter((v) => v > 0).concat(tl.tau.filter((v) => v > 0));
  const lo = Math.log10(Math.max(1e-3, Math.min(...(us.length ? us : [0.01])))) - 0.1, hi = Math.log10(Math.max(...(us.length ? us : [1]))) + 0.1;
  const X = (t) => p.l + ((t - t0) / (t1 - t0)) * (W - p.l - p.r);
  const Y = (u) => p.t + (1 - (Math.log10(Math.max(u, 1e-3)) - lo) / Math.max(hi - lo, 1e-6)) * plotH;
  return { W, H, plotH, X, Y, t0, t1, lo, hi, laneY: (k) => p.t + plotH + 12 + k * TL.lane + TL.lane / 2 };
}
function drawMark(g, kind, x, y) {
  g.fillStyle = g.strokeStyle = TL_COLOR[kind];
  g.lineWidth = 1.5;
  g.beginPath();
  if (kind === "query") { g.moveTo(x, y - 4.5); g.lineTo(x + 4.5, y + 3.5); g.lineTo(x - 4.5, y + 3.5); g.closePath(); g.fill(); }
  else if (kind === "takeover") g.fillRect(x - 3.5, y - 3.5, 7, 7);
  else if (kind === "intervention") g.strokeRect(x - 3.5, y - 3.5, 7, 7);
  else if (kind === "hand_back") { g.moveTo(x, y - 4.5); g.lineTo(x + 4.5, y); g.lineTo(x, y + 4.5); g.lineTo(x - 4.5, y); g.closePath(); g.fill(); }
  else { g.moveTo(x - 4, y - 4); g.lineTo(x + 4, y + 4); g.moveTo(x + 4, y - 4); g.lineTo(x - 4, y + 4); g.stroke(); }
}
function drawTimeline(tl, cursorT) {
  const c = $("timeline");
  if (!c || !tl) return;
  TL.data = tl;
  c.dataset.points = tl.t.length;
  c.dataset.marks = tl.marks.length;
  c.dataset.tmax = tl.t.length ? tl.t[tl.t.length - 1] : 0;
  c.dataset.episode = tl.episode;
  $("tl-ep").textContent = `(episode ${tl.episode})`;
  const g = c.getContext("2d"), G = tlGeom(c, tl);
  g.clearRect(0, 0, G.W, G.H);
  g.fillStyle = "#8a94a6"; g.font = "10px system-ui"; g.textAlign = "right";
  for (let e = Math.ceil(G.lo); e <= Math.floor(G.hi); e++) { const y = G.Y(10 ** e); g.fillText(e >= 0 ? String(10 ** e) : (10 ** e).toFixed(-e), TL.pad.l - 3, y + 3); g.fillRect(TL.pad.l, y, G.W - TL.pad.l - TL.pad.r, 0.5); }
  g.textAlign = "left"; g.fillText(`${G.t1.toFixed(0)} s`, G.W - 28, G.plotH + 14);
  TL.lanes.forEach((k, i) => { g.fillStyle = "#2a2f38"; g.fillRect(TL.pad.l, G.laneY(i) - TL.lane / 2 + 1, G.W - TL.pad.l - TL.pad.r, TL.lane - 2); });
  // tau (dashed), u (line)
  g.setLineDash([5, 4]); g.strokeStyle = "#f72585"; g.lineWidth = 1; g.beginPath();
  tl.tau.forEach((v, i) => { if (v === null) return; const x = G.X(tl.t[i]), y = G.Y(v); i && tl.tau[i - 1] !== null ? g.lineTo(x, y) : g.moveTo(x, y); });
  g.stroke(); g.setLineDash([]);
  g.strokeStyle = "#4cc9f0"; g.lineWidth = 2; g.beginPath();
  tl.u.forEach((v, i) => { const x = G.X(tl.t[i]), y = G.Y(v); i ? g.lineTo(x, y) : g.moveTo(x, y); });
  g.stroke();
  // events: one lane per kind, so coinciding ones never hide each other
  for (const m of tl.marks) { const k = TL.lanes.indexOf(m.kind); if (k >= 0) drawMark(g, m.kind, G.X(m.t), G.laneY(k)); }
  const at = TL.x !== null ? TL.x : cursorT;
  if (at !== null && at !== undefined) { g.strokeStyle = "#ffffff88"; g.lineWidth = 1; g.beginPath(); g.moveTo(G.X(at), TL.pad.t); g.lineTo(G.X(at), G.H - TL.pad.b); g.stroke(); }
}
function tlNearest(ev) {
  const c = $("timeline"), tl = TL.data;
  if (!tl || !tl.t.length) return null;
  const r = c.getBoundingClientRect(), G = tlGeom(c, tl);
  const px = (ev.clientX - r.left) * (c.width / r.width);
  let best = 0;
  tl.t.forEach((t, i) => { if (Math.abs(G.X(t) - px) < Math.abs(G.X(tl.t[best]) - px)) best = i; });
  return best;
}
$("timeline").addEventListener("mousemove", (ev) => {
  const i = tlNearest(ev), tl = TL.data;
  if (i === null) return;
  const t = tl.t[i], ev_ = tl.marks.filter((m) => Math.abs(m.t - t) < 0.15).map((m) => m.kind.replace("_", "-") + (m.what ? ` (${m.what})` : ""));
  $("tl-cursor").textContent = `t ${t.toFixed(1)} s · step ${tl.step[i]} · u ${fmt(tl.u[i])} · tau ${fmt(tl.tau[i])}` + (ev_.length ? " · " + ev_.join(", ") : "");
  TL.x = t; drawTimeline(tl, null);
});
$("timeline").addEventListener("mouseleave", () => { TL.x = null; if (st) drawTimeline(TL.data, st.t); });
$("timeline").addEventListener("click", (ev) => {
  const i = tlNearest(ev), tl = TL.data;
  if (i === null || !st) return;
  if (st.kind === "replay") api("POST", `/api/sessions/${sid}/seek`, { frame: tl.frame[i] });
  else cmd("inspect", { step: tl.step[i] }); // live: pause and show that decision
});

const EVENT_TEXT = { query: "RIP asked for help (u > tau)", takeover: "a person took over", intervention: "the autopilot took over", hand_back: "handed back to RIP", infraction: "infraction", episode_end: "episode ended" };
let eventsKey = "";
function renderEvents(evs) {
  const key = evs.map((e) => `${e.kind}${e.step}${e.t}`).join("|");
  if (key === eventsKey) return;
  eventsKey = key;
  const ul = $("events");
  ul.innerHTML = "";
  for (const e of evs.slice().reverse()) {
    const li = document.createElement("li");
    li.className = "ev-" + e.kind;
    li.textContent = `t ${Number(e.t).toFixed(1)} s · ${EVENT_TEXT[e.kind] || e.kind}${e.what ? ": " + e.what : ""} · ${e.driver} driving`;
    ul.appendChild(li);
  }
}

// -- keyboard: ? help, Space run/pause, . step, t take over / hand back --------------------
function toggleHelp(show) { $("help").classList.toggle("hidden", show === undefined ? !$("help").classList.contains("hidden") : !show); }
$("btn-help").onclick = () => toggleHelp();
function onCommandKey(ev) {
  const tag = (ev.target && ev.target.tagName) || "";
  if (tag === "INPUT" || tag === "SELECT" || tag === "TEXTAREA" || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  if (DRIVE_KEYS.has(ev.code)) return;
  if (ev.key === "?") { toggleHelp(); ev.preventDefault(); }
  else if (ev.key === "Escape") toggleHelp(false);
  else if (!st) return;
  else if (ev.code === "Space") { ev.preventDefault(); cmd(st.mode === "running" ? "pause" : "run"); }
  else if (ev.key === ".") { ev.preventDefault(); if (st.kind === "replay") api("POST", `/api/sessions/${sid}/seek`, { frame: Math.min(st.frame + 1, st.frames - 1) }); else cmd("step"); }
  else if (ev.key === "t" && st.kind !== "replay") { ev.preventDefault(); if (st.intervening && st.driver === "person") cmd("handback"); else { inControl = true; tookAt = Date.now(); cmd("takeover"); } }
}
window.addEventListener("keydown", onCommandKey);
$("viser").addEventListener("load", () => { try { $("viser").contentWindow.addEventListener("keydown", onCommandKey, true); } catch (e) { /* cross-origin: the page's own keys still work */ } });
