// ripdash operator page: plain JS, no build step.
// The 3D scene is viser's client in a SAME-ORIGIN iframe (/viser/ served by our FastAPI,
// pointed at the session's viser websocket). Driving keys are captured here, in the capture
// phase, on this window AND on the iframe's window, so viser's camera hotkeys (W/A/S/D and
// arrows move its camera) never see them while a person drives. The session WebSocket is
// owned by a Web Worker (input-worker.js): it sends every key change at once and a
// heartbeat every 100 ms from its own thread, so a slow 3D frame on this thread (software
// WebGL: 300-600 ms) cannot make the server think a held key was released (250 ms).
"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const TOKEN = params.get("token");
const SEND_HZ = 25; // gamepad polling and the key-state check on this thread
const HEARTBEAT_HZ = 10; // input-worker.js resends the held input this often
const DRIVE_KEYS = new Set(["KeyW", "KeyA", "KeyS", "KeyD", "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight"]);

// which WebGL this browser has: software renderers get a cheaper scene (see setIframe)
const WEBGL = (() => {
  try {
    const c = document.createElement("canvas");
    const gl = c.getContext("webgl2") || c.getContext("webgl");
    if (!gl) return { renderer: "none", software: true };
    const ext = gl.getExtension("WEBGL_debug_renderer_info");
    const renderer = String(ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER));
    const lose = gl.getExtension("WEBGL_lose_context");
    if (lose) lose.loseContext();
    return { renderer, software: /swiftshader|llvmpipe|softpipe|software/i.test(renderer) };
  } catch (e) { return { renderer: "unknown", software: false }; }
})();
document.documentElement.dataset.webgl = WEBGL.software ? "software" : "hardware";

let info = null;
let sid = null;
let wsOpen = false;
let operatorId = null; // this tab's operator id on the open session (from the socket's hello)
let st = null; // latest state
let iframePort = null;
const held = new Set();
// the last key events as this page saw them (unix ms): when the browser created each one and
// when this thread got to handle it; with the worker's send times, the browser test reports
// where a keyup's delay goes
const inputLog = [];
const sentLog = [];
const logWaiters = [];
// the worker's send times (unix ms), for the browser test: await ripdashInput.workerSends()
window.ripdashInput = { keys: inputLog, sent: sentLog, workerSends: () => new Promise((res) => { logWaiters.push(res); worker.postMessage({ op: "log" }); }) };

function log(msg) {
  const d = document.createElement("div");
  d.textContent = new Date().toLocaleTimeString() + " " + msg;
  $("log").prepend(d);
}

async function api(method, path, body) {
  const headers = { "Content-Type": "application/json" };
  if (operatorId) headers["X-Operator"] = operatorId;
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

// the session dropdown only (no re-open): names follow the task a demo is on
async function refreshSessionList() {
  const list = await api("GET", "/api/sessions");
  const sel = $("session-select");
  const key = list.map((s) => `${s.id}${s.task}${s.kind}`).join("|");
  if (sel.dataset.key === key) return;
  sel.dataset.key = key;
  const cur = sid;
  sel.innerHTML = "";
  for (const s of list) {
    const o = document.createElement("option");
    o.value = s.id;
    o.textContent = `${s.id} · ${s.task}${s.kind === "replay" ? " (replay)" : ""}${s.demo ? " (demo)" : ""}`;
    sel.appendChild(o);
  }
  if (cur && list.some((s) => s.id === cur)) sel.value = cur;
  $("empty").classList.toggle("hidden", list.length > 0);
}

let recKey = "";
async function refreshRecordings() {
  const list = await api("GET", "/api/recordings");
  const key = list.map((r) => `${r.name}${r.frames}${(r.scenes || []).length}`).join("|");
  if (key === recKey) return; // unchanged: leave the list (and a hovered link) alone
  recKey = key;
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
      a.href = playerUrl(r.name, sc, null);
      a.target = "_blank";
      a.textContent = " 3D";
      a.title = "viser's own player: " + sc;
      a.onclick = async (ev) => { // open the player looking at the episode's start (its scene is far from the origin)
        ev.preventDefault();
        const win = window.open("about:blank", "_blank");
        let pose = null;
        try {
          const inf = await api("GET", `/api/recordings/${encodeURIComponent(r.name)}`);
          const i = Number((sc.match(/episode_(\d+)/) || [])[1]);
          pose = ((inf.episodes || []).find((e) => e.episode_index === i) || {}).start_pose || null;
        } catch (e) { /* the player still opens, at its default camera */ }
        if (win) win.location = playerUrl(r.name, sc, pose); else location.href = playerUrl(r.name, sc, pose);
      };
      li.appendChild(a);
    }
    ul.appendChild(li);
  }
}

// viser's own player for a recorded scene; with the episode's start pose [x, y, heading]
// the camera starts behind and above the car, looking at it (scene z up: app/scene.py)
function playerUrl(name, sc, pose) {
  const q = new URLSearchParams({ playbackPath: `/api/recordings/${encodeURIComponent(name)}/files/${sc}`, darkMode: "" });
  if (pose) {
    const [x, y, h] = pose, back = 30, up = 25;
    q.set("initialCameraPosition", [x - back * Math.cos(h), y - back * Math.sin(h), up].map((v) => v.toFixed(2)).join(","));
    q.set("initialCameraLookAt", [x, y, 0].map((v) => v.toFixed(2)).join(","));
    q.set("initialCameraUp", "0,0,1");
  }
  return `/viser/?${q}`;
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

const worker = new Worker("/static/input-worker.js");
let lastSent = "";
worker.onmessage = (e) => {
  const m = e.data;
  if (m.op === "message") {
    const j = m.msg;
    if (j.type === "state") { try { render(j); } finally { worker.postMessage({ op: "rendered" }); } }
    else if (j.type === "error") log(j.message);
    else if (j.type === "hello") {
      operatorId = j.role === "operator" && j.you ? j.you.id : null; // REST control calls name it (X-Operator)
      if (j.locked) log(`session operated by ${j.operator && j.operator.name}: you are a viewer`);
    }
  } else if (m.op === "open") wsOpen = true;
  else if (m.op === "closed") {
    wsOpen = false;
    const id = sid;
    log("connection closed; reconnecting");
    setTimeout(() => { if (sid === id && id) openSession(id); }, 1000);
  } else if (m.op === "log") {
    for (const f of logWaiters.splice(0)) f(m.sentAt);
  } else if (m.op === "sent") {
    sentLog.push({ at: m.at, throttle: m.throttle, steer: m.steer, change: m.change });
    if (sentLog.length > 40) sentLog.shift();
    const t = `throttle ${m.throttle.toFixed(1)}, steer ${m.steer.toFixed(1)}`;
    if (t !== lastSent) { lastSent = t; $("input").textContent = t; }
  }
};
function closeSession() { wsOpen = false; operatorId = null; worker.postMessage({ op: "close" }); }

function openSession(id) {
  sid = id;
  closeSession();
  iframePort = null;
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const q = new URLSearchParams({ role: "operator", name: tabName() });
  if (TOKEN) q.set("token", TOKEN);
  worker.postMessage({ op: "open", url: `${proto}://${location.host}/ws/sessions/${id}?${q}` });
}

function cmd(action, extra) {
  if (!wsOpen) return log("not connected");
  worker.postMessage({ op: "send", text: JSON.stringify({ type: "cmd", action, ...(extra || {}) }) });
}

function fmt(x, d = 3) { return x === null || x === undefined ? "—" : Number(x).toPrecision(d); }

function setIframe(port) {
  if (port === iframePort) return;
  iframePort = port;
  const fr = $("viser");
  const wsUrl = `ws://${location.hostname}:${port}`;
  // extra viser client options from our own URL, e.g. /?viser=fixedDpr%3D0.75; without
  // them, software WebGL (SwiftShader, llvmpipe) draws at half resolution (a quarter of
  // the pixels: the frame rate there is fill-bound)
  const extra = params.get("viser") ? "&" + params.get("viser") : (WEBGL.software ? "&fixedDpr=0.5" : "");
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
  // in control: the server says this tab's person took over, or Take over was pressed lately
  // (its state may come late from a busy server); out of control when nobody intervenes
  if (s.person_took_over && s.you_operate) inControl = true;
  else if ((!s.intervening || !s.you_operate) && Date.now() - tookAt > 15000) inControl = false;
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
  $("s-inf").textContent = s.infractions + (s.infractions ? ` (${Object.entries(s.infractions_by_kind || {}).filter(([, n]) => n).map(([k, n]) => `${n} ${k.replace("_", " ")}`).join(", ")})` : "") + (s.kind === "replay" ? " in this episode" : "");
  $("s-end").textContent = endText(s.last_end);
  $("s-buffer").textContent = s.kind === "replay" ? "—" : `${s.buffer_size} demonstrations` + (s.buffer_cap ? ` (cap ${s.buffer_cap}, ${s.buffer_policy === "reservoir" ? "a uniform sample past it" : "oldest out past it"})` : "");
  const sc = Object.entries(s.scores || {});
  $("s-unc").textContent = sc.map(([k, v]) => `${SCORE_NAME[k] || k} ${fmt(v)}`).join(" · ") || "—";
  $("s-unc").title = sc.map(([k]) => `${SCORE_NAME[k] || k}: ${SCORE_MEANING[k] || ""}`).join("\n");
  $("row-unc").classList.toggle("hidden", !sc.length);
  $("s-version").textContent = s.model_version + (s.adapting ? " (adapting…)" : "");
  const ad = s.adaptation;  // u on this scene before and after the last update (null before one)
  $("r-adapted").hidden = !ad;
  if (ad) {
    const m = (x) => (x ? `${x.u_median.toPrecision(3)} (v${x.model_version}, ${x.decisions} decisions)` : "not driven yet");
    $("s-adapted").textContent = `median ${m(ad.before)} → ${m(ad.after)}`;
    $("s-adapted").title = ad.line;
  }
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
  renderDemo(s.demo_tour);
  sendInput(); // the worker learns at once whether this tab drives
  renderEvents(s.events || []);
  drawTimeline(s.timeline, s.inspecting !== undefined && s.inspecting !== null ? null : s.t);
  $("replay").classList.toggle("hidden", live);
  // controls that do nothing in a replay are hidden there; Delete closes the replay
  for (const el of document.querySelectorAll(".live-only")) el.classList.toggle("hidden", !live);
  $("btn-delete").textContent = live ? "Delete" : "Close replay";
  $("btn-delete").title = live ? "end this session (its recording stays)" : "close this replay (the recording stays)";
  if (!live) {
    // the slider and its counter are per episode, as the table's step is
    const first = s.episode_first_frame || 0, n = s.episode_frames || s.frames;
    $("scrub").min = first; $("scrub").max = first + n - 1; $("scrub").value = s.frame;
    $("scrub-label").textContent = `step ${s.frame - first}/${n - 1}`;
    const eps = Object.keys(s.episode_starts || {});
    const sel = $("replay-ep");
    if (sel.dataset.key !== eps.join(",")) { fillSelect(sel, eps.map((e) => `episode ${e}`)); sel.dataset.key = eps.join(","); }
    sel.value = `episode ${s.episode_index}`;
    sel.classList.toggle("hidden", eps.length < 2);
  }
}

// -- driving input ---------------------------------------------------------------------
function onKey(ev) {
  if (!DRIVE_KEYS.has(ev.code)) return;
  const tag = (ev.target && ev.target.tagName) || "";
  if (tag === "INPUT" || tag === "SELECT" || tag === "TEXTAREA") return;
  if (!driving() && !(st && st.mode === "waiting")) return; // not in control: viser may use the keys
  ev.preventDefault();
  ev.stopImmediatePropagation();
  const perf = (ev.view && ev.view.performance) || performance; // a key in the scene: the iframe's clock
  inputLog.push({ type: ev.type, code: ev.code, created: perf.timeOrigin + ev.timeStamp, handled: performance.timeOrigin + performance.now() });
  if (inputLog.length > 40) inputLog.shift();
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

// the server counts the keys as released after 250 ms without a message: the worker sends
// every change at once and the held input again every 1/HEARTBEAT_HZ s, from its own thread.
// Here: post the key state on every change (and the gamepad's, polled at SEND_HZ).
let posted = "";
function sendInput() {
  const active = Boolean(wsOpen && (driving() || (st && st.mode === "waiting" && st.you_operate && inControl)));
  const inp = active ? currentInput() : { throttle: 0, steer: 0 };
  const key = `${active}|${inp.throttle}|${inp.steer}`;
  if (key === posted) return;
  posted = key;
  worker.postMessage({ op: "input", active, ...inp });
  if (!active) { lastSent = ""; $("input").textContent = "—"; }
}
setInterval(sendInput, 1000 / SEND_HZ);
$("hz").textContent = `${HEARTBEAT_HZ}`;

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
// every command goes over this tab's WebSocket (REST control is refused while a tab operates)
$("btn-step").onclick = () => cmd("step");
$("btn-run").onclick = () => cmd("run");
$("btn-pause").onclick = () => cmd("pause");
$("btn-reset").onclick = () => cmd("reset");
$("btn-delete").onclick = async () => { await api("DELETE", `/api/sessions/${sid}`); sid = null; closeSession(); $("viser").src = "about:blank"; iframePort = null; refreshSessions(); refreshRecordings(); };
$("btn-takeover").onclick = () => { inControl = true; tookAt = Date.now(); cmd("takeover"); $("btn-takeover").blur(); };
$("btn-handback").onclick = () => cmd("handback");
$("btn-adapt").onclick = () => cmd("adapt");
$("btn-refresh-rec").onclick = refreshRecordings;
$("scrub").oninput = (e) => cmd("seek", { frame: Number(e.target.value) });
$("replay-ep").onchange = (e) => { const ep = e.target.value.split(" ")[1]; if (st && st.episode_starts) cmd("seek", { frame: st.episode_starts[ep] }); };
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
  // the lists refresh by themselves (new sessions from other tabs, finished recordings)
  setInterval(() => { refreshSessionList().catch(() => {}); refreshRecordings().catch(() => {}); }, 5000);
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
let tlKey = "";
function drawTimeline(tl, cursorT) {
  const c = $("timeline");
  if (!c || !tl) return;
  // redraw only when something on it changed (a busy page draws states at a high rate)
  const key = `${tl.episode}|${tl.t.length}|${tl.marks.length}|${tl.t.length ? tl.t[tl.t.length - 1] : ""}|${TL.x}|${cursorT}|${c.width}`;
  if (key === tlKey && TL.data && TL.data.t.length === tl.t.length) { TL.data = tl; return; }
  tlKey = key;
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
  if (st.kind === "replay") cmd("seek", { frame: tl.frame[i] });
  else cmd("inspect", { step: tl.step[i] }); // live: pause and show that decision
});

// the uncertainty scores beyond u(y*) that a step-table row may carry (app/session.py EXTRA_SCORES)
const SCORE_NAME = { u_cand_max: "u max", u_cand_mean: "u mean", member_spread: "spread m", dim_nll: "DIM NLL" };
const SCORE_MEANING = { u_cand_max: "max over the candidates of Var_k log q_k(y|x)", u_cand_mean: "mean over the candidates of Var_k log q_k(y|x)", member_spread: "metres between the members' own best plans", dim_nll: "-log q(y*|x) under a single DIM model" };
// the Demo's tour: its stages, what each showed, and the summary at the end
function renderDemo(dt) {
  $("demo").classList.toggle("hidden", !dt);
  if (!dt) return;
  const key = JSON.stringify([dt.stage, dt.log.length, dt.summary, dt.adapting]);
  if ($("demo").dataset.key === key) return;
  $("demo").dataset.key = key;
  const ol = $("demo-stages");
  ol.innerHTML = "";
  dt.stages.forEach((stg, i) => {
    const li = document.createElement("li");
    const e = dt.log[i];
    let txt = `${stg.task} (seed ${stg.seed}): ${stg.what}`;
    if (e) txt += ` — median u ${e.u_median === null ? "—" : fmt(e.u_median)} (p90 ${e.u_p90 === null ? "—" : fmt(e.u_p90)}), ${e.queries} ${e.queries === 1 ? "query" : "queries"}, the autopilot drove ${e.expert_steps} steps, ${END_TEXT[e.end] || e.end}${e.note ? "; " + e.note : ""}`;
    else if (i === dt.stage) txt += dt.adapting ? " — AdaRIP is adapting the ensemble on the demonstrations…" : " — now";
    li.textContent = txt;
    li.className = e ? "done" : i === dt.stage ? "now" : "";
    ol.appendChild(li);
  });
  $("demo-summary").textContent = dt.summary ? "Summary: " + dt.summary : "";
  $("btn-demo-again").classList.toggle("hidden", !dt.summary);
}
$("btn-demo-again").onclick = async () => {
  const old = sid;
  closeSession();
  sid = null;
  try { await api("DELETE", `/api/sessions/${old}`); } catch (e) { /* already gone */ }
  const s = await api("POST", "/api/demo");
  log(`demo ${s.id} running (repeated)`);
  refreshSessions(s.id);
};

const END_TEXT = { success: "success: the destination reached", collision: "a collision", offroad: "off the road", timeout: "timeout: the time limit passed", demo_time: "the demo's time on this task was up", reset: "reset by the operator", closed: "the session was closed" };
function endText(e) {
  if (!e) return "—";
  return `episode ${e.episode_index}: ${END_TEXT[e.why] || e.why}, t = ${Number(e.t).toFixed(1)} s, ${e.driver} driving` + (e.task ? ` (${e.task})` : "");
}
const EVENT_TEXT = { query: "RIP asked for help (u > tau)", takeover: "a person took over", intervention: "the expert took the wheel (answering a query)", hand_back: "handed back to RIP", infraction: "infraction", episode_end: "episode ended" };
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
    const what = e.kind === "episode_end" ? END_TEXT[e.what] || e.what : e.what;
    li.textContent = `t ${Number(e.t).toFixed(1)} s · ${EVENT_TEXT[e.kind] || e.kind}${what ? ": " + what : ""} · ${e.driver} driving`;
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
  else if (ev.key === ".") { ev.preventDefault(); if (st.kind === "replay") cmd("seek", { frame: Math.min(st.frame + 1, st.frames - 1) }); else cmd("step"); }
  else if (ev.key === "t" && st.kind !== "replay") { ev.preventDefault(); if (st.intervening && st.driver === "person") cmd("handback"); else { inControl = true; tookAt = Date.now(); cmd("takeover"); } }
}
window.addEventListener("keydown", onCommandKey);
$("viser").addEventListener("load", () => { try { $("viser").contentWindow.addEventListener("keydown", onCommandKey, true); } catch (e) { /* cross-origin: the page's own keys still work */ } });
