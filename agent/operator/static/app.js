// pickcell operator view: one EventSource for everything live; fetch() with the bearer token for the actions.
"use strict";

const $ = (id) => document.getElementById(id);
const ROBOT_MODES = {"-1": "no controller", 0: "disconnected", 1: "confirm safety", 2: "booting", 3: "power off",
  4: "power on", 5: "idle", 6: "backdrive", 7: "running"};
const SAFETY_MODES = {1: "normal", 2: "reduced", 3: "PROTECTIVE STOP", 4: "recovery", 5: "safeguard stop",
  6: "SYSTEM EMERGENCY STOP", 7: "ROBOT EMERGENCY STOP", 8: "violation", 9: "fault"};
const RUNTIME = {0: "stopping", 1: "stopped", 2: "running", 3: "pausing", 4: "paused", 5: "resuming"};

const view = { jobs: new Map(), alarms: new Map(), cell: null, robot: null };

// ---------------------------------------------------------------- helpers

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children) if (c != null) e.append(c);
  return e;
}
function fmtAge(ms) {
  const s = Math.max(0, Math.round(ms / 1000));
  if (s < 60) return `${s} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min`;
  if (s < 86400) return `${Math.floor(s / 3600)} h ${Math.floor((s % 3600) / 60)} min`;
  return `${Math.floor(s / 86400)} d`;
}
function fmtTime(ns) { return ns ? new Date(ns / 1e6).toLocaleTimeString() : "–"; }
function toast(text, bad = false) {
  const t = $("toast");
  t.textContent = text;
  t.className = "show" + (bad ? " bad" : "");
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => { t.className = ""; }, 4000);
}
function chip(id, text, cls) { const c = $(id); c.textContent = text; c.className = "chip " + (cls || ""); }

// ---------------------------------------------------------------- the operator's token

function token() { return sessionStorage.getItem("pickcell_token") || ""; }
function who() { return localStorage.getItem("pickcell_who") || "operator"; }
function saveToken(t) {
  sessionStorage.setItem("pickcell_token", t);
  // For what the browser fetches by itself (events, MJPEG) when the view listens beyond loopback;
  // the actions never accept it (they need the Authorization header).
  document.cookie = `pickcell_token=${encodeURIComponent(t)}; path=/; SameSite=Strict`;
}
function login() {
  $("in-token").value = token();
  $("in-who").value = localStorage.getItem("pickcell_who") || "";
  $("dlg-login").showModal();
}
$("dlg-login").addEventListener("close", () => {
  if ($("dlg-login").returnValue !== "ok") return;
  saveToken($("in-token").value.trim());
  const name = $("in-who").value.trim();
  if (name) localStorage.setItem("pickcell_who", name); else localStorage.removeItem("pickcell_who");
  updateLoginButton();
});
function updateLoginButton() { $("btn-login").textContent = token() ? `Operator: ${who()}` : "Operator…"; }

function confirmAction(title, text) {
  return new Promise((resolve) => {
    const d = $("dlg-confirm");
    $("confirm-title").textContent = title;
    $("confirm-text").textContent = text;
    d.addEventListener("close", () => resolve(d.returnValue === "ok"), { once: true });
    d.showModal();
  });
}

async function act(path, label) {
  const headers = { "Content-Type": "application/json" };
  if (token()) headers.Authorization = `Bearer ${token()}`;
  let r;
  try {
    r = await fetch(`/api/actions/${path}`, { method: "POST", headers, body: JSON.stringify({ who: who() }) });
  } catch (e) { toast(`${label}: the view does not answer`, true); return null; }
  const body = await r.json().catch(() => ({}));
  if (r.status === 401) { toast(`${label}: the operator token is needed`, true); login(); return null; }
  if (r.status === 403) { toast(`${label}: wrong token`, true); login(); return null; }
  const detail = body.detail || "";
  toast(`${label}: ${r.ok ? "done" : "refused"}${detail ? " — " + (typeof detail === "string" ? detail : JSON.stringify(detail)) : ""}`, !r.ok);
  return body;
}

$("btn-login").addEventListener("click", login);
$("btn-pause").addEventListener("click", () => act("pause", "Pause"));
$("btn-resume").addEventListener("click", () => act("resume", "Resume"));
$("btn-unlock").addEventListener("click", async () => {
  if (await confirmAction("Unlock the protective stop?",
    "Inspect the cause of the stop first. After the unlock the arm retreats straight up at reduced speed before the next job.")) {
    act("unlock-protective-stop", "Unlock protective stop");
  }
});

// ---------------------------------------------------------------- renderers

function renderCell(c) {
  view.cell = c;
  $("cell-id").textContent = c.cell_id;
  document.title = `pickcell ${c.cell_id}`;
  chip("chip-intake", c.paused ? "intake PAUSED" : "intake running", c.paused ? "warn" : "ok");
  chip("chip-vision", c.agents.vision ? "vision up" : "vision DOWN", c.agents.vision ? "ok" : "bad");
  chip("chip-robot", c.agents.robot ? "robot up" : "robot DOWN", c.agents.robot ? "ok" : "bad");
  const cal = c.calibration || {};
  chip("chip-calibration", `calibration ${cal.status || "?"}`, cal.status === "passed" ? "ok" : cal.status === "failed" ? "bad" : "warn");
  $("btn-pause").disabled = c.paused;
  $("btn-resume").disabled = !c.paused;
  $("c-status").textContent = cal.status || "–";
  $("c-id").textContent = cal.calibration_id || "–";
  $("c-rms").textContent = cal.residual_rms_m != null ? `${(cal.residual_rms_m * 1000).toFixed(2)} mm` : "–";
  $("c-rot").textContent = cal.residual_rot_rad != null ? `${(cal.residual_rot_rad * 180 / Math.PI).toFixed(3)}°` : "–";
  view.alarms.clear();
  for (const a of c.alarms || []) view.alarms.set(a.alarm_id, a);
  renderAlarms();
}

function bits(n, count) {
  const box = document.createDocumentFragment();
  for (let i = 0; i < count; i++) box.append(el("span", { class: "bit" + ((n >> i) & 1 ? " on" : ""), title: `bit ${i}`, text: String(i) }));
  return box;
}

function renderRobot(r) {
  view.robot = r;
  $("r-connected").textContent = r.connected ? "yes" : "NO";
  $("r-robot-mode").textContent = r.robot_mode != null ? (ROBOT_MODES[r.robot_mode] || r.robot_mode) : "–";
  $("r-safety-mode").textContent = r.safety_mode != null ? (SAFETY_MODES[r.safety_mode] || r.safety_mode) : "–";
  $("r-program").textContent = r.runtime_state != null ? (RUNTIME[r.runtime_state] || r.runtime_state) : "–";
  $("r-job").textContent = r.current_job_id || "none";
  const p = r.tcp_pose_rotvec;
  $("r-tcp").textContent = p ? `${p.slice(0, 3).map((v) => (v * 1000).toFixed(1)).join(", ")} mm · ${p.slice(3).map((v) => v.toFixed(3)).join(", ")} rad` : "–";
  $("r-joints").textContent = r.joints_rad ? r.joints_rad.map((v) => (v * 180 / Math.PI).toFixed(1)).join(", ") : "–";
  $("r-din").replaceChildren(bits(r.digital_in_bits, 18));
  $("r-dout").replaceChildren(bits(r.digital_out_bits, 18));
  $("r-attention").textContent = r.attention || (r.threads_down && r.threads_down.length ? `threads down: ${r.threads_down.join(", ")}` : "none");
  $("robot-info").textContent = `${fmtTime(r.stamp_ns)}${r.paused ? " · paused" : ""}`;
}

function renderDetections(f) {
  const tb = $("detections").tBodies[0];
  const rows = (f.detections || []).slice(0, 8).map((d) => el("tr", {},
    el("td", { text: d.label }),
    el("td", { class: "num", text: d.position_m.map((v) => (v * 1000).toFixed(1)).join(", ") }),
    el("td", { class: "num", text: (d.yaw_rad * 180 / Math.PI).toFixed(1) }),
    el("td", { class: "num", text: d.confidence.toFixed(2) }),
    el("td", { text: d.settled ? "yes" : "no" })));
  if (!rows.length) rows.push(el("tr", {}, el("td", { colspan: "5", class: "muted", text: "no part seen" })));
  tb.replaceChildren(...rows);
  const more = f.detections.length > 8 ? ` · ${f.detections.length - 8} more` : "";
  $("detections-info").textContent = `${f.camera_id} · frame ${f.seq} · ${f.frame_id} frame · ${fmtTime(f.stamp_ns)}${more}`;
}

function jobRow(j) {
  const pic = j.picture
    ? el("img", { class: "thumb", src: j.picture, alt: `picture of ${j.job_id}`, loading: "lazy", onclick: () => openPicture(j) })
    : el("span", { class: "muted", text: "–" });
  const retry = (j.state === "failed" || j.state === "rejected")
    ? el("button", { class: "small", type: "button", text: "Retry", title: "A new attempt of this delivery",
      onclick: () => act(`retry/${encodeURIComponent(j.delivery_id)}`, `Retry ${j.delivery_id}`) })
    : null;
  const attempt = j.attempt > 1 ? el("span", { class: "muted", text: ` · attempt ${j.attempt}` }) : null;
  return el("tr", { id: `job-${j.job_id}`, "data-state": j.state, "data-job": j.job_id },
    el("td", {}, pic),
    el("td", {}, el("span", { class: "mono", text: j.delivery_id }), attempt,
      j.label ? el("div", { class: "muted", text: j.label }) : null),
    el("td", {}, el("span", { class: `state ${j.state}`, text: j.state })),
    el("td", { text: j.step || "" }),
    el("td", { class: "num", text: j.cycle_s != null ? `${j.cycle_s.toFixed(1)} s` : "" }),
    el("td", { class: "num age", "data-created": String(j.created_ns), text: fmtAge(Date.now() - j.created_ns / 1e6) }),
    el("td", { class: "reason", text: j.reason || "" }),
    el("td", {}, retry));
}

function upsertJob(j) {
  view.jobs.set(j.job_id, j);
  const tb = $("jobs").tBodies[0];
  const row = jobRow(j);
  const old = document.getElementById(`job-${j.job_id}`);
  if (old) { old.replaceWith(row); return; }
  // newest first: before the first row created earlier
  const next = [...tb.rows].find((r) => { const o = view.jobs.get(r.dataset.job); return o && o.created_ns < j.created_ns; });
  tb.insertBefore(row, next || null);
  $("jobs-info").textContent = `${view.jobs.size} known`;
}

function renderJobs(list) {
  view.jobs.clear();
  $("jobs").tBodies[0].replaceChildren();
  for (const j of list) upsertJob(j);
}

function openPicture(j) {
  $("pic-title").textContent = `${j.job_id} — ${j.state}${j.attempt > 1 ? ` (attempt ${j.attempt})` : ""}`;
  $("pic-img").src = j.picture;
  $("dlg-picture").showModal();
}

function renderAlarms() {
  const ul = $("alarms");
  const list = [...view.alarms.values()].sort((a, b) => (b.active - a.active) || (b.raised_ns - a.raised_ns));
  const items = list.slice(0, 20).map((a) => el("li", { class: `${a.active ? "active" : "cleared"} ${a.severity}`, id: `alarm-${a.alarm_id}`, "data-kind": a.kind },
    el("span", { class: "text", text: a.text }),
    el("span", { class: "when", text: `raised ${fmtTime(a.raised_ns)}${a.cleared_ns ? ` · cleared ${fmtTime(a.cleared_ns)}` : ""}${a.acked_by ? ` · seen by ${a.acked_by}` : ""}` }),
    a.acked_ns ? null : el("button", { class: "small", type: "button", text: "Ack", onclick: () => act(`ack/${a.alarm_id}`, "Acknowledge") })));
  if (!items.length) items.push(el("li", { class: "muted", text: "none" }));
  ul.replaceChildren(...items);
  $("btn-unlock").hidden = !list.some((a) => a.active && a.kind === "protective-stop");
}

function upsertAlarm(a) { view.alarms.set(a.alarm_id, a); renderAlarms(); }

function renderStats(s) {
  $("s-rate").textContent = s.jobs_per_hour != null ? s.jobs_per_hour.toFixed(0) : "–";
  $("s-success").textContent = s.success_rate != null ? `${(s.success_rate * 100).toFixed(0)} %` : "–";
  $("s-cycle").textContent = s.mean_cycle_s != null ? `${s.mean_cycle_s.toFixed(1)} s` : "–";
  $("s-count").textContent = `${s.loaded}/${s.terminal}`;
  plot(s.cycles || [], s.plot_hours);
}

function plot(points, hours) {
  const svg = $("plot"), W = 600, H = 160, L = 34, B = 18, T = 8, R = 8;
  const ns = "http://www.w3.org/2000/svg";
  const mk = (tag, attrs) => { const e = document.createElementNS(ns, tag); for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v); return e; };
  const now = Date.now();
  const t0 = points.length ? Math.max(now - hours * 3600e3, Math.min(...points.map((p) => p[0])) - 30e3) : now - 3600e3;
  const raw = Math.max(1, ...points.map((p) => p[1])) * 1.1;
  const step = [0.25, 0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300].find((s) => s * 4 >= raw) || Math.ceil(raw / 4);
  const ymax = step * 4;
  const x = (t) => L + (W - L - R) * (t - t0) / Math.max(1, now - t0);
  const y = (v) => H - B - (H - B - T) * v / ymax;
  const kids = [];
  for (let i = 0; i <= 4; i++) {
    const v = ymax * i / 4;
    kids.push(mk("line", { class: "grid", x1: L, x2: W - R, y1: y(v), y2: y(v) }));
    kids.push(Object.assign(mk("text", { x: 2, y: y(v) + 3 }), { textContent: `${step < 1 ? v.toFixed(2) : v.toFixed(0)} s` }));
  }
  kids.push(mk("line", { class: "axis", x1: L, x2: W - R, y1: H - B, y2: H - B }));
  for (let i = 0; i <= 3; i++) {
    const t = t0 + (now - t0) * i / 3;
    const fmt = now - t0 < 15 * 60e3 ? { hour: "2-digit", minute: "2-digit", second: "2-digit" } : { hour: "2-digit", minute: "2-digit" };
    const anchor = i === 0 ? "start" : i === 3 ? "end" : "middle";
    kids.push(Object.assign(mk("text", { x: x(t), y: H - 4, "text-anchor": anchor }), { textContent: new Date(t).toLocaleTimeString([], fmt) }));
  }
  if (points.length > 1) kids.push(mk("polyline", { class: "line", points: points.map((p) => `${x(p[0])},${y(p[1])}`).join(" ") }));
  for (const p of points) kids.push(mk("circle", { class: `pt ${p[2]}`, cx: x(p[0]), cy: y(p[1]), r: 3.5 }));
  svg.replaceChildren(...kids);
  $("plot-info").textContent = points.length ? `cycle time of each job since ${new Date(t0).toLocaleTimeString()} (red: failed)` : "no finished job yet";
}

// ---------------------------------------------------------------- the live link

function preview(p) {
  const img = $("preview");
  if (p && !img.getAttribute("src")) img.src = "/preview.mjpg";
  $("preview-info").textContent = p ? fmtTime(p.stamp_ns) : "";
}
$("preview").addEventListener("load", () => { $("preview-empty").hidden = true; });
$("preview").addEventListener("error", () => {  // the stream ended (view restarted): start it again shortly
  const img = $("preview"); img.removeAttribute("src"); $("preview-empty").hidden = false;
});

function connect() {
  const es = new EventSource("/api/events");
  const on = (kind, fn) => es.addEventListener(kind, (e) => fn(JSON.parse(e.data)));
  es.onopen = () => chip("chip-link", "live", "ok");
  es.onerror = () => chip("chip-link", "reconnecting…", "bad");
  on("snapshot", (s) => {
    renderCell(s.cell);
    if (s.robot) renderRobot(s.robot);
    if (s.detections) renderDetections(s.detections);
    preview(s.preview);
    renderJobs(s.jobs);
    renderStats(s.stats);
  });
  on("cell", renderCell);
  on("robot", renderRobot);
  on("detections", renderDetections);
  on("preview", preview);
  on("job", upsertJob);
  on("jobs", renderJobs);
  on("alarm", upsertAlarm);
  on("stats", renderStats);
}

setInterval(() => {  // ages tick without any traffic
  for (const td of document.querySelectorAll("#jobs td.age")) td.textContent = fmtAge(Date.now() - Number(td.dataset.created) / 1e6);
}, 1000);
updateLoginButton();
connect();
