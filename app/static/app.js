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
  const want = select || sid || (list[0] && list[0].id);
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

function openSession(id) {
  sid = id;
  if (ws) { ws.onclose = null; ws.close(); }
  iframePort = null;
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const q = new URLSearchParams({ role: "operator", name: "page" });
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
  $("s-buffer").textContent = s.kind === "replay" ? "—" : `${s.buffer_size} demonstrations` + (s.buffer_cap ? ` (cap ${s.buffer_cap}, ${s.buffer_policy === "reservoir" ? "a uniform sample past it" : "oldest out past it"})` : "");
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

setInterval(() => {
  if (!ws || ws.readyState !== 1 || !driving()) { $("input").textContent = "—"; return; }
  const inp = currentInput();
  ws.send(JSON.stringify({ type: "control", ...inp }));
  $("input").textContent = `throttle ${inp.throttle.toFixed(1)}, steer ${inp.steer.toFixed(1)}`;
}, 1000 / SEND_HZ);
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
