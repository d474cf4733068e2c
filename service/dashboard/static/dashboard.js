// The dashboard: polls /v1/stats (rolling server-side figures), streams the chosen session's pose
// over its WebSocket, polls its raw trackers, and draws everything without reloading.
// A subscribe token, when the server has tokens, comes from the page URL: /dashboard?token=…
"use strict";

const params = new URLSearchParams(location.search);
const token = params.get("token");
const STAGES = ["capture_to_assembled", "assembled_to_model_start", "model_start_to_model_end",
  "model_end_to_publish", "end_to_end"];
const state = { // also read by the browser test
  statsUpdates: 0, frames: 0, lastSeq: null, sessionId: params.get("session"), error: null,
  trackers: 0, scenePoints: 0, box: null, gridLines: 0, viewError: null,
};
window.s2dash = state;

const charts = {};
const chartRoot = document.getElementById("charts");
for (const s of STAGES) charts[s] = new LatencyChart(chartRoot, s);
// Without WebGL2 (disabled, blocklisted GPU, lost context) the rest of the page still works: say
// so where the view would be rather than leaving an empty black box.
function viewUnavailable(reason) {
  state.viewError = reason;
  view = null;
  const canvas = document.getElementById("view");
  canvas.hidden = true;
  document.getElementById("view-info").hidden = true;
  const box = document.getElementById("view-error");
  box.textContent = `3D view unavailable: ${reason}. The tables and charts still update.`;
  box.hidden = false;
}

let view = null;
const viewCanvas = document.getElementById("view");
try { view = new View3D(viewCanvas); } catch (e) { viewUnavailable(e.message || String(e)); }
viewCanvas.addEventListener("webglcontextlost", () => viewUnavailable("the WebGL context was lost"));
let parents = null, socket = null, socketFor = null, dirty = false;

async function getJSON(path) {
  const headers = token ? { Authorization: `Bearer ${token}` } : {};
  const r = await fetch(path, { headers });
  if (!r.ok) throw new Error(`${path}: HTTP ${r.status}`);
  return r.json();
}

function cell(row, text, cls) {
  const td = row.insertCell();
  td.textContent = text;
  if (cls) td.className = cls;
  return td;
}

function sum(obj) { return Object.values(obj).reduce((a, b) => a + b, 0); }

function renderSessions(rows) {
  const body = document.querySelector("#sessions tbody");
  body.replaceChildren();
  for (const s of rows) {
    const tr = body.insertRow();
    tr.className = "session" + (s.id === state.sessionId ? " selected" : "");
    tr.dataset.session = s.id;
    tr.onclick = () => select(s.id);
    cell(tr, s.name ? `${s.name} (${s.id})` : s.id);
    cell(tr, s.source);
    cell(tr, s.state + (s.reason ? `: ${s.reason}` : ""), `state state-${s.state}`);
    cell(tr, s.fps.toFixed(1), "num fps");
    cell(tr, String(s.published), "num published");
    const raised = s.stride > s.stride_requested;
    cell(tr, raised ? `${s.stride} (raised from ${s.stride_requested})` : String(s.stride),
      raised ? "num stride state-degraded" : "num stride");
    const drops = Object.entries(s.drops).filter(([, n]) => n).map(([k, n]) => `${k} ${n}`);
    cell(tr, drops.length ? drops.join(", ") : "0", "drops");
    cell(tr, String(s.subscribers), "num subscribers");
    cell(tr, s.connected ? "connected" : "disconnected", s.connected ? "state-live" : "state-degraded");
    const errs = Object.entries(s.errors).filter(([, n]) => n).map(([k, n]) => `${k} ${n}`);
    cell(tr, errs.length ? errs.join(", ") : "0", "errors").title = s.last_error || "";
  }
}

function renderLatency(lat, nowMs) {
  const body = document.querySelector("#latency tbody");
  body.replaceChildren();
  for (const s of STAGES) {
    const v = lat[s];
    const tr = body.insertRow();
    tr.dataset.stage = s;
    cell(tr, s);
    const fmt = (x) => (x === null ? "–" : x.toFixed(2));
    cell(tr, `${fmt(v.p50)} / ${fmt(v.p99)}`, "num value");
    cell(tr, `n=${v.n}`, "num muted");
    charts[s].push(nowMs, v.p50, v.p99);
  }
}

async function pollStats() {
  try {
    const st = await getJSON("/v1/stats");
    const now = Date.now();
    renderSessions(st.sessions);
    renderLatency(st.latency_ms, now);
    if (!state.sessionId && st.sessions.length) select(st.sessions[0].id);
    const untrained = st.sessions.some((s) => s.untrained);
    document.getElementById("untrained").hidden = !untrained;
    state.statsUpdates += 1;
    document.getElementById("conn").textContent = "live";
    document.getElementById("updated").textContent = `updated ${new Date(now).toLocaleTimeString()}`;
  } catch (e) {
    document.getElementById("conn").textContent = `error: ${e.message}`;
  }
}

function select(id) {
  if (state.sessionId === id && socketFor === id) return;
  state.sessionId = id;
  document.getElementById("view-session").textContent = id;
  openPose(id);
  loadScene(id);
}

async function loadScene(id) {
  try {
    const sc = await getJSON(`/v1/sessions/${id}/scene/points?n=6000`);
    // Drop the ceiling (points over 2.2 m above the floor): it would hide the body from above.
    const pts = sc.points.filter((p) => p[1] < sc.floor_height + 2.2);
    if (view) {
      view.setScene(pts);
      view.setFloor(sc.floor_height);
    }
    state.scenePoints = pts.length;
    dirty = true;
  } catch (e) { state.error = String(e); }
}

function openPose(id) {
  if (socket) socket.close();
  const proto = location.protocol === "https:" ? "wss" : "ws";
  // No max_rate: frames leave the model in bursts of a stride, which a rate cap would thin out.
  const q = new URLSearchParams({ format: "json", positions: "1" });
  if (token) q.set("token", token);
  socketFor = id;
  socket = new WebSocket(`${proto}://${location.host}/v1/sessions/${id}/pose?${q}`);
  socket.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "hello") parents = msg.skeleton.parents;
    else if (msg.type === "frame" && msg.joints && parents) {
      state.frames += 1;
      state.lastSeq = msg.seq;
      if (view) view.setSkeleton(msg.joints, parents);
      dirty = true;
    }
  };
  socket.onclose = () => { // reconnect to the same session unless another was chosen
    if (socketFor === id) setTimeout(() => { if (socketFor === id) openPose(id); }, 1000);
  };
}

async function pollTrackers() {
  if (state.sessionId) {
    try {
      const t = await getJSON(`/v1/sessions/${state.sessionId}/trackers`);
      if (view) view.setTrackers(t.trackers);
      state.trackers = t.trackers.length;
      dirty = true;
    } catch (e) { state.error = String(e); }
  }
  setTimeout(pollTrackers, 100);
}

function frame() {
  if (view && dirty) {
    view.render();
    state.box = view.skeletonBox();
    state.gridLines = view.gridLines;
    dirty = false;
  }
  requestAnimationFrame(frame);
}

if (state.sessionId) select(state.sessionId);
pollStats();
setInterval(pollStats, 1000);
pollTrackers();
requestAnimationFrame(frame);
