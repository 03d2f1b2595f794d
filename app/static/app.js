// ripdash page: plain JS, no build step.
// The 3D scene is viser's client in a SAME-ORIGIN iframe (/viser/ served by our FastAPI,
// pointed at the session's viser websocket). Driving keys are captured here, in the capture
// phase, on this window AND on the iframe's window, so viser's camera hotkeys (W/A/S/D and
// arrows move its camera) never see them while a person has the wheel. The session
// WebSocket and the driving input belong to a Web Worker (input-worker.js): its state
// machine decides which keys count, sends every change at once and a heartbeat from its
// own thread, so a slow 3D frame on this thread cannot let the server's 250 ms release
// drop a held key. This page forwards the key events and the states, and draws.
"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
const TOKEN = params.get("token");
const PAD_HZ = 25; // gamepad polling on this thread (the Gamepad API is not in workers)
const HEARTBEAT_HZ = 10; // input-worker.js resends the held input this often
const DRIVE_KEYS = new Set(["KeyW", "KeyA", "KeyS", "KeyD", "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight"]);
const QUERY_HINT = { window: 30, count: 3 }; // this many queries in this many simulated s: say how to ask less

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
let pilotId = null; // this tab's id on the open session while it holds the control lock (X-Operator)
let st = null; // latest state
let iframePort = null;
let control = "off"; // the input worker's: off | query | on (its messages keep this copy)
// the last key events as this page saw them (unix ms): when the browser created each one and
// when this thread got to handle it; with the worker's send log, the browser tests report
// where a keyup's delay goes
const inputLog = [];
const sentLog = [];
const controlLog = []; // [unix ms, control, why] of the worker's changes of control
const logWaiters = [];
// for the browser tests: await ripdashInput.workerSends() -> [[unix ms, throttle, steer], ...]
window.ripdashInput = { keys: inputLog, sent: sentLog, changes: controlLog, control: () => control, workerSends: () => new Promise((res) => { logWaiters.push(res); worker.postMessage({ op: "log" }); }) };

function log(msg) {
  const d = document.createElement("div");
  d.textContent = new Date().toLocaleTimeString() + " " + msg;
  $("log").prepend(d);
}

async function api(method, path, body) {
  const headers = { "Content-Type": "application/json" };
  if (pilotId) headers["X-Operator"] = pilotId;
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

function sessionLabel(s) { return `${s.id} · ${s.task}${s.kind === "replay" ? " (replay)" : ""}${s.demo ? " (demo)" : ""}`; }

function showEmpty(none) {
  $("empty").classList.toggle("hidden", !none);
  if (none) { st = null; render(null); }
}

async function refreshSessions(select) {
  const list = await api("GET", "/api/sessions");
  const sel = $("session-select");
  sel.innerHTML = "";
  for (const s of list) {
    const o = document.createElement("option");
    o.value = s.id;
    o.textContent = sessionLabel(s);
    sel.appendChild(o);
  }
  sel.dataset.key = "";
  const want = select || (list.some((s) => s.id === sid) && sid) || (list.length && list[list.length - 1].id); // the newest
  if (want) {
    sel.value = want;
    if (want !== sid) openSession(want);
  }
  showEmpty(list.length === 0);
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
    o.textContent = sessionLabel(s);
    sel.appendChild(o);
  }
  if (cur && list.some((s) => s.id === cur)) sel.value = cur;
  if (!list.length && sid) { sid = null; closeSession(); }
  if (!list.length) showEmpty(true);
}

// -- recordings: a row each, with a replay button and one 3D link per recorded episode ------
let recKey = "";
async function refreshRecordings() {
  const list = await api("GET", "/api/recordings");
  const key = list.map((r) => `${r.name}${r.frames}${(r.scenes || []).length}${r.damaged || ""}`).join("|");
  if (key === recKey) return; // unchanged: leave the list (and a hovered link) alone
  recKey = key;
  const ul = document.createDocumentFragment(); // filled, then put in at once
  for (const r of list.slice(-15).reverse()) {
    const li = document.createElement("li");
    const what = [(r.tasks || []).join(", "), r.agent, `${r.episodes} ep`, `${r.frames} steps`].filter(Boolean).join(" · ");
    const span = document.createElement("span");
    span.className = "small";
    span.textContent = r.damaged ? `${what} · damaged: ${r.damaged}` : what; // text, never markup: it is read from files
    li.append(`${r.name} `, span, " ");
    const dl = `/api/recordings/${encodeURIComponent(r.name)}/download`;
    for (const [href, label, title] of [[dl, "zip", "the recording folder"], [dl + "?format=lerobot", "LeRobot", "a LeRobotDataset v3.0 folder"]]) {
      const a = document.createElement("a");
      a.href = href; a.textContent = label; a.title = title;
      li.append(a, " ");
    }
    if (!r.damaged) { // a damaged recording is not replayed (the server refuses it too)
      const b = document.createElement("button");
      b.textContent = "replay";
      b.title = "open it here: its timeline, a slider over its steps";
      b.onclick = async () => { const s = await api("POST", `/api/recordings/${encodeURIComponent(r.name)}/replay`); refreshSessions(s.id); };
      li.appendChild(b);
    }
    const scenes = r.damaged ? [] : r.scenes || []; // a damaged recording's poses cannot be trusted
    if (scenes.length) li.appendChild(document.createTextNode(" 3D:"));
    const poses = scenes.length ? await startPoses(r) : [];
    for (const sc of scenes) {
      const i = Number((sc.match(/episode_(\d+)/) || [])[1]);
      const a = document.createElement("a");
      a.className = "scene-link";
      a.href = playerUrl(r.name, sc, poses[i] || null); // the player looks at the episode's start (its scene is far from the origin)
      a.target = "_blank";
      a.textContent = `ep ${i}`;
      a.title = `episode ${i} in viser's own player, from behind the car at the episode's start (its camera stays there)`;
      a.dataset.episode = i;
      li.appendChild(document.createTextNode(" "));
      li.appendChild(a);
    }
    ul.appendChild(li);
  }
  $("recordings").replaceChildren(ul);
}

// each recorded episode's start pose [x, y, heading], asked once per recording and scene count
const poseCache = new Map();
async function startPoses(r) {
  const n = (r.scenes || []).length, hit = poseCache.get(r.name);
  if (!n) return {};
  if (hit && hit.n === n) return hit.poses;
  const poses = {};
  try {
    const inf = await api("GET", `/api/recordings/${encodeURIComponent(r.name)}`);
    for (const e of inf.episodes || []) if (e.start_pose) poses[e.episode_index] = e.start_pose;
  } catch (e) { /* the player still opens, at its default camera */ }
  poseCache.set(r.name, { n, poses });
  return poses;
}

// viser's own player for a recorded scene; with the episode's start pose [x, y, heading]
// the camera starts behind and above the car, looking along its heading (as the live
// view's follow camera does; scene z up: app/scene.py)
function playerUrl(name, sc, pose) {
  const q = new URLSearchParams({ playbackPath: `/api/recordings/${encodeURIComponent(name)}/files/${sc}`, darkMode: "" });
  if (pose) {
    const [x, y, h] = pose, back = 22, up = 16, ahead = 8;
    q.set("initialCameraPosition", [x - back * Math.cos(h), y - back * Math.sin(h), up].map((v) => v.toFixed(2)).join(","));
    q.set("initialCameraLookAt", [x + ahead * Math.cos(h), y + ahead * Math.sin(h), 0].map((v) => v.toFixed(2)).join(","));
    q.set("initialCameraUp", "0,0,1");
  }
  return `/viser/?${q}`;
}

// a tab names itself (?name=... or a stable random name per tab), so a second tab reads
// "controls: tab-3f2a" instead of a generic name
function tabName() {
  let n = params.get("name") || sessionStorage.getItem("ripdash-tab");
  if (!n) { n = "tab-" + Math.random().toString(16).slice(2, 6); }
  sessionStorage.setItem("ripdash-tab", n);
  return n;
}
document.title = `ripdash · ${tabName()}`;

// -- the input worker: the session's WebSocket and the driving input ----------------------
const worker = new Worker("/static/input-worker.js");
let lastSent = "";
worker.onmessage = (e) => {
  const m = e.data;
  if (m.op === "message") {
    const j = m.msg;
    if (j.type === "state") { try { render(j); } finally { worker.postMessage({ op: "rendered" }); } }
    else if (j.type === "error") log(j.message);
    else if (j.type === "hello") {
      pilotId = j.role === "operator" && j.you ? j.you.id : null; // REST control calls name it (X-Operator)
      if (j.locked) log(`the controls of this session are with ${j.operator && j.operator.name}: this tab watches`);
    }
  } else if (m.op === "open") wsOpen = true;
  else if (m.op === "closed") {
    wsOpen = false;
    const id = sid;
    if (m.code === 4410 || m.code === 4404) { // the session was closed (deleted, expired): show what is left
      log(`session ${id} was closed`);
      if (sid === id) { sid = null; refreshSessions().catch(() => {}); }
      return;
    }
    log("connection closed; reconnecting");
    setTimeout(() => { if (sid === id && id) openSession(id); }, 1000);
  } else if (m.op === "control") {
    controlLog.push([performance.timeOrigin + performance.now(), m.control, m.why]);
    if (controlLog.length > 100) controlLog.shift();
    control = m.control;
    document.documentElement.dataset.control = control;
    if (control !== "on") { lastSent = ""; $("input").textContent = "—"; }
    if (st) { renderPrompt(st); renderButtons(st); }
  } else if (m.op === "log") {
    for (const f of logWaiters.splice(0)) f(m.sent);
  } else if (m.op === "sent") {
    sentLog.push({ at: m.at, throttle: m.throttle, steer: m.steer });
    if (sentLog.length > 40) sentLog.shift();
    const t = `throttle ${m.throttle.toFixed(1)}, steer ${m.steer.toFixed(1)}`;
    if (t !== lastSent) { lastSent = t; $("input").textContent = t; }
  }
};
function closeSession() { wsOpen = false; pilotId = null; worker.postMessage({ op: "close" }); }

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

// -- words for who drives -----------------------------------------------------------------
const DRIVER_TEXT = { rip: "RIP drives", person: "a person drives", autopilot: "the autopilot drives", fallback: "braking: waiting for a driver's key" };
const DRIVER_PAST = { rip: "RIP", person: "a person", autopilot: "the autopilot", fallback: "nobody yet (fallback)" };
function driverText(s) {
  if (s.kind === "replay") return `replay: ${DRIVER_PAST[s.driver] || s.driver} drove this step`;
  if (s.done || s.mode === "done") return `episode over (${DRIVER_PAST[s.driver] || s.driver} drove last)`;
  if (s.driver === "person" && control === "on") return "you drive";
  return DRIVER_TEXT[s.driver] || `${s.driver} drives`;
}

// queries in the last QUERY_HINT.window simulated seconds of this episode
function recentQueries(s) {
  const marks = (s.timeline && s.timeline.marks) || [];
  return marks.filter((m) => m.kind === "query" && m.t > s.t - QUERY_HINT.window).length;
}

function adaptText(a) {
  return `AdaRIP's update: fine-tuning ${a.members} member${a.members === 1 ? "" : "s"} on ${a.demonstrations} demonstration${a.demonstrations === 1 ? "" : "s"}${a.replay ? " + Town replay" : ""}, ${a.steps} steps, to model v${a.version} · ${a.seconds.toFixed(0)} s so far${a.resume ? `; the session holds still and goes on (${a.resume}) when it is done` : ""}`;
}

function renderPrompt(s) {
  const p = $("prompt");
  const live = s && s.kind !== "replay";
  if (!live) { p.className = "prompt hidden"; p.textContent = ""; return; }
  const cap = s.speed_cap ? ` Your throttle stops at ${fmt(s.speed_cap, 2)} m/s (this lane's limit ${fmt(s.speed_limit, 2)} + 10 %).` : "";
  const many = recentQueries(s);
  const hint = many >= QUERY_HINT.count ? ` RIP asked ${many} times in the last ${QUERY_HINT.window} s: tau (${fmt(s.tau)}) is a session setting; a higher tau asks less (Session settings → tau, then New session).` : "";
  let text = null, cls = "prompt";
  if (s.adapt_run) { text = adaptText(s.adapt_run); cls = "prompt adapting"; }
  else if (control === "query") text = `RIP is unsure: u = ${fmt(s.u)} > tau = ${fmt(s.tau)}. Press W/A/S/D to take the wheel (it stays yours until Hand back), or Hand back to let RIP drive on.${hint}`;
  else if (control === "on" && (s.driver === "fallback" || s.waiting)) { text = `You have the wheel: press W/A/S/D to drive (the session waits for your first key). Hand back returns it to RIP.${cap}`; cls = "prompt driving"; }
  else if (control === "on") { text = `You are driving — W/S throttle/brake, A/D steer. Hand back when done.${cap}${hint}`; cls = "prompt driving"; }
  else if (s.intervening && s.driver === "autopilot") { text = `The autopilot is driving: RIP asked for help (u > tau) and the autopilot answers; its decisions become demonstrations. ${s.you_operate && s.takeover_allowed ? "Take over to drive yourself." : ""}${hint}`; cls = "prompt autopilot"; }
  else if (s.intervening && s.driver === "person") { text = `A person drives${s.operator ? ` (${s.operator.name})` : ""}.`; cls = "prompt driving"; }
  if (text === null) { p.className = "prompt hidden"; p.textContent = ""; return; }
  p.className = cls;
  p.textContent = text;
}

function renderButtons(s) {
  const has = Boolean(s) && wsOpen;
  for (const el of document.querySelectorAll(".needs-session")) el.disabled = !has;
  if (!s) return;
  const live = s.kind !== "replay";
  const over = live && (s.done || s.mode === "done");
  const mine = s.you_operate;
  $("btn-step").disabled ||= !mine || over || Boolean(s.adapt_run);
  $("btn-run").disabled ||= !mine || over || s.mode === "running";
  $("btn-pause").disabled ||= !mine || (s.mode !== "running" && s.mode !== "waiting");
  $("btn-reset").disabled ||= !mine;
  for (const b of ["btn-takeover", "btn-handback", "btn-adapt"]) $(b).disabled ||= !live || !s.takeover_allowed || !mine;
  $("btn-takeover").disabled ||= over || control === "on";
  $("btn-handback").disabled ||= over || !s.intervening;
  $("btn-adapt").disabled ||= !s.buffer_size || s.adapting;
  $("btn-takeover").title = over ? "the episode is over: Reset for a new one" : "drive the car yourself (t)";
}

function render(s) {
  st = s;
  if (!s) { renderButtons(null); renderPrompt(null); clearShown(); return; }
  const live = s.kind !== "replay";
  worker.postMessage({ op: "state", live, you: Boolean(s.you_operate), done: Boolean(s.done) || s.mode === "done", took: Boolean(s.person_took_over), waiting: Boolean(s.waiting), seq: s.control_seq ?? -1 });
  if (s.viser_port) setIframe(s.viser_port);
  $("empty").classList.add("hidden");
  const reason = s.adapt_run ? "AdaRIP's update is running (see below Adapt now)" : s.reason;
  $("s-mode").textContent = s.mode + (reason ? ` — ${reason}` : "");
  $("s-mode").className = s.mode;
  $("s-driver").textContent = s.driver;
  $("s-driver").className = s.driver;
  $("s-task").textContent = `${s.task} · ${s.seed}`;
  const shownStep = s.inspecting !== undefined && s.inspecting !== null ? s.inspecting : s.step; // a past decision shown: its step and time
  $("s-step").textContent = `${shownStep} · ${fmt(s.t, 4)} s` + (shownStep !== s.step ? ` (now ${s.step})` : "");
  $("s-speed").textContent = `${fmt(s.speed)} m/s` + (s.speed_limit ? ` · limit ${fmt(s.speed_limit, 2)}` : "") + (s.speed_cap ? ` · cap ${fmt(s.speed_cap, 2)} for a person` : "");
  $("s-u").textContent = `${fmt(s.u)} / ${fmt(s.tau)}`;
  $("s-n").textContent = `${s.num_candidates ?? "—"} · ${s.num_members ?? "—"}`;
  $("s-inf").textContent = s.infractions + (s.infractions ? ` (${Object.entries(s.infractions_by_kind || {}).filter(([, n]) => n).map(([k, n]) => `${n} ${k.replace("_", " ")}`).join(", ")})` : "") + (s.kind === "replay" ? " in this episode" : "");
  $("s-end").textContent = endText(s.last_end);
  const crashes = (s.counters && s.counters.crash_labels) || 0;
  $("s-buffer").textContent = s.kind === "replay" ? "—" : `${s.buffer_size} demonstration${s.buffer_size === 1 ? "" : "s"}` + (s.buffer_cap ? ` (cap ${s.buffer_cap}, ${s.buffer_policy === "reservoir" ? "a uniform sample past it" : "oldest out past it"})` : "") + (crashes ? `; ${crashes} left out (they drove into a crash)` : "");
  const sc = Object.entries(s.scores || {});
  $("s-unc").textContent = sc.map(([k, v]) => `${SCORE_NAME[k] || k} ${fmt(v)}`).join(" · ") || "—";
  $("s-unc").title = sc.map(([k]) => `${SCORE_NAME[k] || k}: ${SCORE_MEANING[k] || ""}`).join("\n");
  $("row-unc").classList.toggle("hidden", !sc.length);
  $("s-version").textContent = s.model_version + (s.adapt_run ? ` (making v${s.adapt_run.version}…)` : "");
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
  $("adapt-line").classList.toggle("hidden", !s.adapt_run && !s.adapt_error);
  $("adapt-line").textContent = s.adapt_run ? adaptText(s.adapt_run) : s.adapt_error ? `AdaRIP's update failed: ${s.adapt_error}` : "";
  const lock = $("lock");
  const who = driverText(s);
  if (s.operator) {
    lock.textContent = `${who} · controls: ${s.you_operate ? "this tab" : s.operator.name}`;
    lock.className = "lock " + (s.you_operate ? "mine" : "other");
  } else { lock.textContent = `${who} · no tab has the controls`; lock.className = "lock"; }
  renderButtons(s);
  renderPrompt(s);
  if (!s.picked) $("picked").textContent = "";
  else {
    const ll = s.picked.loglik.map((v) => v.toFixed(2)).join(", ");
    $("picked").innerHTML = `<b>candidate ${s.picked.index}</b>${s.picked.chosen ? " (chosen)" : ""}: log q_k = [${ll}] · score ${fmt(s.picked.score, 4)} · variance ${fmt(s.picked.variance)}`;
  }
  renderDemo(s.demo_tour);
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
    $("scrub").min = first; $("scrub").max = first + n - 1;
    if (!scrubbing) $("scrub").value = s.frame;
    $("scrub-label").textContent = `step ${s.frame - first}/${n - 1}`;
    const eps = Object.keys(s.episode_starts || {});
    const sel = $("replay-ep");
    if (sel.dataset.key !== eps.join(",")) { fillSelect(sel, eps.map((e) => `episode ${e}`)); sel.dataset.key = eps.join(","); }
    sel.value = `episode ${s.episode_index}`;
    sel.classList.toggle("hidden", eps.length < 2);
  }
}

// no session: nothing of the last one stays on the page (its fields, pill, timeline, events)
function clearShown() {
  for (const td of document.querySelectorAll("#state td")) td.textContent = "";
  $("s-end").textContent = "—";
  $("lock").textContent = ""; $("lock").className = "lock";
  $("adapt-line").classList.add("hidden");
  $("demo").classList.add("hidden"); $("demo-end").classList.add("hidden");
  $("replay").classList.add("hidden");
  $("picked").textContent = "";
  renderEvents([]);
  const c = $("timeline"); c.getContext("2d").clearRect(0, 0, c.width, c.height); c.dataset.points = 0; tlKey = ""; TL.data = null;
  $("tl-ep").textContent = "";
}

// -- driving input: every drive key event goes to the worker, which decides what counts ----
function onKey(ev) {
  if (!DRIVE_KEYS.has(ev.code)) return;
  const tag = (ev.target && ev.target.tagName) || "";
  if (tag === "INPUT" || tag === "SELECT" || tag === "TEXTAREA") return;
  const down = ev.type === "keydown";
  worker.postMessage({ op: "key", code: ev.code, down, repeat: Boolean(ev.repeat) });
  if (control === "off") return; // nobody here drives: viser may use the keys for its camera
  ev.preventDefault();
  ev.stopImmediatePropagation();
  const perf = (ev.view && ev.view.performance) || performance; // a key in the scene: the iframe's clock
  inputLog.push({ type: ev.type, code: ev.code, repeat: ev.repeat, created: perf.timeOrigin + ev.timeStamp, handled: performance.timeOrigin + performance.now() });
  if (inputLog.length > 40) inputLog.shift();
}
function attachKeys(win) {
  win.addEventListener("keydown", onKey, true);
  win.addEventListener("keyup", onKey, true);
  win.addEventListener("blur", () => worker.postMessage({ op: "release", why: "blur" }));
}
attachKeys(window);
document.addEventListener("visibilitychange", () => { if (document.hidden) worker.postMessage({ op: "release", why: "hidden" }); });
$("viser").addEventListener("load", () => {
  try { attachKeys($("viser").contentWindow); } catch (e) { log("cannot capture keys in the scene: " + e); }
});

// a gamepad: stick 0 steers, the triggers are throttle and brake (polled here, counted by the worker)
let padKey = "0|0";
function pollPad() {
  let th = 0, steer = 0;
  for (const g of (navigator.getGamepads ? navigator.getGamepads() : [])) {
    if (!g) continue;
    const ax = g.axes[0] || 0, trig = (g.buttons[7] ? g.buttons[7].value : 0) - (g.buttons[6] ? g.buttons[6].value : 0);
    if (Math.abs(ax) > 0.08) steer = -ax; // stick right -> steer right (negative = right)
    if (Math.abs(trig) > 0.05) th = trig;
  }
  const key = `${th}|${steer}`;
  if (key !== padKey) { padKey = key; worker.postMessage({ op: "pad", throttle: th, steer }); }
}
setInterval(pollPad, 1000 / PAD_HZ);
$("hz").textContent = `${HEARTBEAT_HZ}`;

function takeOver() { worker.postMessage({ op: "takeover" }); cmd("takeover"); }
function handBack() { worker.postMessage({ op: "handback" }); cmd("handback"); }

// -- buttons ---------------------------------------------------------------------------
function formBody() {
  const b = { task: $("f-task").value, agent: $("f-agent").value, planner: $("f-planner").value, query: $("f-query").value, seed: Number($("f-seed").value || 0), keep_crashes: $("f-keep").checked };
  if ($("f-K").value) b.K = Number($("f-K").value);
  if ($("f-tau").value) b.tau = Number($("f-tau").value);
  return b;
}
$("btn-new").onclick = async () => { const s = await api("POST", "/api/sessions", formBody()); log(`session ${s.id} created`); refreshSessions(s.id); };
$("btn-demo").onclick = async () => { const s = await api("POST", "/api/demo"); log(`demo ${s.id} running`); refreshSessions(s.id); };
$("session-select").onchange = (e) => openSession(e.target.value);
// every command goes over this tab's WebSocket (REST control is refused while a tab holds the controls)
$("btn-step").onclick = () => cmd("step");
$("btn-run").onclick = () => cmd("run");
$("btn-pause").onclick = () => cmd("pause");
$("btn-reset").onclick = () => cmd("reset");
$("btn-delete").onclick = async () => { await api("DELETE", `/api/sessions/${sid}`); sid = null; closeSession(); $("viser").src = "about:blank"; iframePort = null; refreshSessions(); refreshRecordings(); };
$("btn-takeover").onclick = () => { takeOver(); $("btn-takeover").blur(); };
$("btn-handback").onclick = () => { handBack(); $("btn-handback").blur(); };
$("btn-adapt").onclick = () => cmd("adapt");
$("btn-refresh-rec").onclick = refreshRecordings;
// the replay's slider: seek as it moves, and move the timeline's cursor with it at once
let scrubbing = false;
$("scrub").oninput = (e) => {
  scrubbing = true;
  const f = Number(e.target.value);
  const tl = TL.data;
  if (tl && tl.frame && tl.frame.length) { // the cursor at the nearest recorded decision at or before the slider
    let i = 0;
    while (i + 1 < tl.frame.length && tl.frame[i + 1] <= f) i++;
    drawTimeline(tl, tl.t[i]);
  }
  cmd("seek", { frame: f });
};
$("scrub").onchange = () => { scrubbing = false; };
$("replay-ep").onchange = (e) => { const ep = e.target.value.split(" ")[1]; if (st && st.episode_starts) cmd("seek", { frame: st.episode_starts[ep] }); };
for (const b of document.querySelectorAll("button")) b.addEventListener("keydown", (e) => { if (DRIVE_KEYS.has(e.code) || e.code === "Space") e.preventDefault(); });
renderButtons(null);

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
const TL = { pad: { l: 52, r: 6, t: 6, b: 4 }, lanes: ["query", "takeover", "intervention", "hand_back", "infraction"], lane: 11, data: null, x: null };
const TL_COLOR = { query: "#ffd166", takeover: "#06d6a0", intervention: "#06d6a0", hand_back: "#74a9ff", infraction: "#ef476f" };
const TL_LANE_NAME = { query: "query", takeover: "takeover", intervention: "expert", hand_back: "hand-back", infraction: "infraction" };
function tlGeom(c, tl) {
  const W = c.width, H = c.height, p = TL.pad;
  const plotH = H - p.t - p.b - TL.lanes.length * TL.lane - 14;
  const ts = tl.t.concat(tl.marks.map((m) => m.t));
  const t0 = 0, t1 = Math.max(1, ...ts);
  const us = tl.u.filter((v) => v > 0).concat(tl.tau.filter((v) => v > 0));
  const lo = Math.log10(Math.max(1e-3, Math.min(...(us.length ? us : [0.01])))) - 0.1, hi = Math.log10(Math.max(...(us.length ? us : [1]))) + 0.1;
  const X = (t) => p.l + ((t - t0) / (t1 - t0)) * (W - p.l - p.r);
  const Y = (u) => p.t + (1 - (Math.log10(Math.max(u, 1e-3)) - lo) / Math.max(hi - lo, 1e-6)) * plotH;
  return { W, H, plotH, X, Y, t0, t1, lo, hi, laneY: (k) => p.t + plotH + 14 + k * TL.lane + TL.lane / 2 };
}
// a power of ten as a short tick label: 0.01 ... 1, 10, 100, 1k ... 100k, 1M ...
function tick(e) {
  if (e < 0) return (10 ** e).toFixed(-e);
  const units = ["", "k", "M", "G"], k = Math.min(Math.floor(e / 3), units.length - 1);
  return String(10 ** (e - 3 * k)) + units[k];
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
  for (let e = Math.ceil(G.lo); e <= Math.floor(G.hi); e++) { const y = G.Y(10 ** e); g.fillText(tick(e), TL.pad.l - 4, y + 3); g.fillRect(TL.pad.l, y, G.W - TL.pad.l - TL.pad.r, 0.5); }
  g.textAlign = "left"; g.fillText(`${G.t1.toFixed(0)} s`, G.W - 28, G.plotH + 16);
  TL.lanes.forEach((k, i) => {
    g.fillStyle = "#2a2f38"; g.fillRect(TL.pad.l, G.laneY(i) - TL.lane / 2 + 1, G.W - TL.pad.l - TL.pad.r, TL.lane - 2);
    g.fillStyle = TL_COLOR[k]; g.font = "9px system-ui"; g.textAlign = "right"; g.fillText(TL_LANE_NAME[k], TL.pad.l - 4, G.laneY(i) + 3);
  });
  g.font = "10px system-ui";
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
  c.dataset.cursor = at === null || at === undefined ? "" : String(at);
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
  const t = tl.t[i], ev_ = tl.marks.filter((m) => Math.abs(m.t - t) < 0.15).map((m) => (TL_LANE_NAME[m.kind] || m.kind.replace("_", "-")) + (m.what ? ` (${m.what})` : ""));
  $("tl-cursor").textContent = `t ${t.toFixed(1)} s · step ${tl.step[i]} · u ${fmt(tl.u[i])} · tau ${fmt(tl.tau[i])}` + (ev_.length ? " · " + ev_.join(", ") : "");
  TL.x = t; drawTimeline(tl, null);
});
$("timeline").addEventListener("mouseleave", () => { TL.x = null; if (st) drawTimeline(TL.data, st.t); });
$("timeline").addEventListener("click", (ev) => {
  const i = tlNearest(ev), tl = TL.data;
  if (i === null || !st) return;
  TL.x = null; // the cursor follows the shown decision from here
  if (st.kind === "replay") cmd("seek", { frame: tl.frame[i] });
  else cmd("inspect", { step: tl.step[i] }); // live: pause and show that decision
});

// the uncertainty scores beyond u(y*) that a step-table row may carry (app/session/rows.py EXTRA_SCORES)
const SCORE_NAME = { u_cand_max: "u max", u_cand_mean: "u mean", member_spread: "spread m", dim_nll: "DIM NLL" };
const SCORE_MEANING = { u_cand_max: "max over the candidates of Var_k log q_k(y|x)", u_cand_mean: "mean over the candidates of Var_k log q_k(y|x)", member_spread: "metres between the members' own best plans", dim_nll: "-log q(y*|x) under a single DIM model" };
// the Demo's tour: its stages while it runs; at its end a panel of its own with the result
let demoEndClosed = null; // the session whose result panel was closed
function renderDemo(dt) {
  $("demo").classList.toggle("hidden", !dt);
  $("demo-end").classList.toggle("hidden", !dt || !dt.summary || demoEndClosed === sid);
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
    if (e) txt += ` — median u ${e.u_median === null ? "—" : fmt(e.u_median)}, ${e.queries} ${e.queries === 1 ? "query" : "queries"}, ${END_SHORT[e.end] || e.end}`;
    else if (i === dt.stage) txt += dt.adapting ? " — AdaRIP is adapting the ensemble on the demonstrations…" : " — now";
    li.textContent = txt;
    li.className = e ? "done" : i === dt.stage ? "now" : "";
    ol.appendChild(li);
  });
  const tb = $("demo-table");
  tb.innerHTML = "<tr><th>stage</th><th>model</th><th>median u (p90)</th><th>queries</th><th>autopilot drove</th><th>end</th></tr>";
  const STAGE = { town: () => "Town", ood: (t) => `unfamiliar: ${t}`, adapted: (t) => `${t} again, adapted` };
  for (const e of dt.log) {
    const tr = document.createElement("tr");
    const task = e.task.replace("-v0", "");
    const cells = [(STAGE[e.stage] || (() => e.stage))(task), `v${e.model_version}`, `${e.u_median === null ? "—" : fmt(e.u_median)} (${e.u_p90 === null ? "—" : fmt(e.u_p90)})`, String(e.queries), `${(e.expert_steps / 10).toFixed(1)} s`, (END_SHORT[e.end] || e.end) + (e.note ? `; ${e.note}` : "")];
    for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
    tb.appendChild(tr);
  }
  const tau = dt.log.length ? dt.log[dt.log.length - 1].tau : null;
  $("demo-summary").textContent = dt.summary ? `u is how much the ensemble disagrees about the chosen plan; above tau${tau === null ? "" : ` = ${fmt(tau)}`} RIP asks for help and the autopilot drives. The third stage runs after AdaRIP's update on the autopilot's demonstrations (model v1).` : "";
}
$("demo-end-close").onclick = () => { demoEndClosed = sid; $("demo-end").classList.add("hidden"); };
$("btn-demo-again").onclick = async () => {
  const old = sid;
  closeSession();
  sid = null;
  try { await api("DELETE", `/api/sessions/${old}`); } catch (e) { /* already gone */ }
  const s = await api("POST", "/api/demo");
  log(`demo ${s.id} running (repeated)`);
  refreshSessions(s.id);
};

const END_SHORT = { success: "success", collision: "collision", offroad: "off the road", timeout: "timeout", demo_time: "time up (still driving)" };
const END_TEXT = { success: "success: the destination reached", collision: "a collision", offroad: "off the road", timeout: "timeout: the time limit passed", demo_time: "the demo's time on this task was up", reset: "reset from the page or the API", closed: "the session was closed" };
function endText(e) {
  if (!e) return "—";
  return `episode ${e.episode_index}: ${END_TEXT[e.why] || e.why}, t = ${Number(e.t).toFixed(1)} s, ${e.driver} driving` + (e.task ? ` (${e.task})` : "");
}
const EVENT_TEXT = { query: "RIP asked for help (u > tau)", takeover: "a person took over", intervention: "the expert took the wheel (answering a query)", hand_back: "handed back to RIP", infraction: "infraction", episode_end: "episode ended", crash_labels: "a crash" };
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
$("help-close").onclick = () => toggleHelp(false);
function onCommandKey(ev) {
  const tag = (ev.target && ev.target.tagName) || "";
  if (tag === "INPUT" || tag === "SELECT" || tag === "TEXTAREA" || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  if (DRIVE_KEYS.has(ev.code)) return;
  if (ev.key === "?") { toggleHelp(); ev.preventDefault(); }
  else if (ev.key === "Escape") toggleHelp(false);
  else if (!st || !wsOpen) return;
  else if (ev.code === "Space") { ev.preventDefault(); cmd(st.mode === "running" ? "pause" : "run"); }
  else if (ev.key === ".") { ev.preventDefault(); if (st.kind === "replay") cmd("seek", { frame: Math.min(st.frame + 1, st.frames - 1) }); else cmd("step"); }
  else if (ev.key === "t" && st.kind !== "replay") { ev.preventDefault(); if (control === "on") handBack(); else if (!$("btn-takeover").disabled) takeOver(); }
}
window.addEventListener("keydown", onCommandKey);
$("viser").addEventListener("load", () => { try { $("viser").contentWindow.addEventListener("keydown", onCommandKey, true); } catch (e) { /* cross-origin: the page's own keys still work */ } });
