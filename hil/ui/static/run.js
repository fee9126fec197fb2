// The Run page: follows the event stream (/api/events, long-polled) and the status.
"use strict";

const HISTORY = 200;          // tick events kept for the plots (20 s at the server's 10 Hz)
const history = [];           // {t, q, command, err}
let lastEvent = 0;
let joints = null;
let frameSeq = null;
let frameBusy = false;
let frameFetchedAt = 0;
let state = "idle";
const ENDED = new Set(["finished", "stopped", "refused", "failed"]);

const $ = (id) => document.getElementById(id);

function setState(s) {
  state = s;
  const badge = $("state");
  badge.textContent = s;
  badge.className = "state " + s;
  const going = !(s === "idle" || ENDED.has(s));
  $("start").disabled = going;
  $("stop").disabled = !going || s === "stopping";
}

function drawLines(canvas, series, options) {
  // series: [{points: [[x, y]...], color, dash}], drawn on a shared scale.
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height, pad = 34;
  ctx.clearRect(0, 0, w, h);
  const xs = [], ys = [];
  for (const s of series) for (const [x, y] of s.points) {
    if (isFinite(x) && isFinite(y)) { xs.push(x); ys.push(y); }
  }
  if (!xs.length) return;
  let x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  if (options && options.zero) y0 = Math.min(0, y0);
  if (x1 - x0 < 1e-9) x1 = x0 + 1;
  if (y1 - y0 < 1e-9) { y0 -= 1; y1 += 1; }
  const X = (x) => pad + (x - x0) / (x1 - x0) * (w - pad - 6);
  const Y = (y) => h - 14 - (y - y0) / (y1 - y0) * (h - 24);
  ctx.strokeStyle = "#ccc"; ctx.fillStyle = "#666"; ctx.font = "10px sans-serif";
  ctx.setLineDash([]);
  ctx.beginPath(); ctx.moveTo(pad, 4); ctx.lineTo(pad, h - 14); ctx.lineTo(w - 4, h - 14);
  ctx.stroke();
  ctx.fillText(y1.toFixed(1), 2, 12); ctx.fillText(y0.toFixed(1), 2, h - 16);
  ctx.fillText((x1 - x0).toFixed(1) + " s", w - 40, h - 2);
  for (const s of series) {
    ctx.strokeStyle = s.color; ctx.setLineDash(s.dash ? [5, 4] : []); ctx.lineWidth = 1.5;
    ctx.beginPath();
    let pen = false;
    for (const [x, y] of s.points) {
      if (!isFinite(x) || !isFinite(y)) { pen = false; continue; }
      if (pen) ctx.lineTo(X(x), Y(y)); else ctx.moveTo(X(x), Y(y));
      pen = true;
    }
    ctx.stroke();
  }
  ctx.setLineDash([]);
}

function toolError(row) {
  const e = row.p_e, g = row.p_g;
  if (!e || !g || e[0] === null || g[0] === null) return null;
  return Math.hypot(e[0] - g[0], e[1] - g[1], e[2] - g[2]);
}

function onTick(row) {
  const deg = (v) => (v || []).map((x) => (x === null ? NaN : x * 180 / Math.PI));
  const err = toolError(row);
  history.push({t: row.t, q: deg(row.q), command: deg(row.command), err: err});
  if (history.length > HISTORY) history.shift();
  $("tool-error").textContent = fmt(err, 1e3, 1);
  $("step").textContent = row.step;
  const n = history[history.length - 1].command.length;
  const series = [];
  for (let j = 0; j < n; j++) {
    const color = COLORS[j % COLORS.length];
    series.push({color: color, points: history.map((h) => [h.t, h.q[j]])});
    series.push({color: color, dash: true, points: history.map((h) => [h.t, h.command[j]])});
  }
  drawLines($("joints"), series);
  drawLines($("error-plot"), [{color: "#d62728",
    points: history.map((h) => [h.t, h.err === null ? NaN : h.err * 1e3])}], {zero: true});
  if (!joints || joints.length !== n) {
    joints = Array.from({length: n}, (_, j) => "joint " + j);
    api("/api/snapshot").then((s) => {
      if (s.joints) { joints = s.joints; legend(); }
    }).catch(() => {});
    legend();
  }
}

function legend() {
  const box = $("joint-legend");
  box.textContent = "";
  joints.forEach((name, j) => {
    box.appendChild(el("span", {style: "color:" + COLORS[j % COLORS.length]}, "\u25A0 " + name));
  });
}

function addEpisode(e) {
  const s = e.summary || {};
  const tr = el("tr", {"data-index": e.index});
  const ok = s.success === true;
  tr.appendChild(el("td", {}, e.index));
  tr.appendChild(el("td", {class: "l " + (ok ? "success" : "failure")},
                    ok ? "success" : e.status === "stopped" ? "stopped" : (s.status || e.status)));
  tr.appendChild(el("td", {}, s.steps === undefined ? "-" : s.steps));
  tr.appendChild(el("td", {}, fmt(s.pos_error, 1e3, 1)));
  tr.appendChild(el("td", {class: "l muted"}, e.cause || ""));
  $("episodes-table").querySelector("tbody").appendChild(tr);
}

function onEvent(ev) {
  if (ev.kind === "tick") onTick(ev.data);
  else if (ev.kind === "episode_started") $("episode").textContent = ev.data.index;
  else if (ev.kind === "episode_finished") addEpisode(ev.data);
  else if (ev.kind === "state") {
    setState(ev.data.state);
    if (ev.data.state === "starting") {
      $("episodes-table").querySelector("tbody").textContent = "";
      history.length = 0;
      $("summary-card").hidden = true;
    }
  }
}

async function followEvents() {
  for (;;) {
    try {
      const r = await api("/api/events?since=" + lastEvent + "&wait=1");
      for (const ev of r.events) onEvent(ev);
      lastEvent = r.last;
    } catch (e) {
      $("error").textContent = "server: " + e.message;
      await new Promise((ok) => setTimeout(ok, 1000));
    }
  }
}

async function fetchFrame(seq) {
  if (frameBusy) return;
  frameBusy = true;
  try {
    const response = await fetch("/api/frame.jpg", {credentials: "same-origin"});
    if (!response.ok) return;
    const got = response.headers.get("X-Frame-Seq");
    const url = URL.createObjectURL(await response.blob());
    const img = $("camera");
    img.onload = () => {
      URL.revokeObjectURL(url);
      img.dataset.seq = got;
      $("frame-info").textContent = "frame " + got;
    };
    img.src = url;
    frameSeq = seq;
    frameFetchedAt = Date.now();
  } finally {
    frameBusy = false;
  }
}

function showLoop(loop) {
  if (!loop || !loop.ticks) { $("loop").textContent = "-"; return; }
  $("loop").textContent = "requested " + fmt(loop.requested_hz, 1, 0) + " Hz, achieved " +
    fmt(loop.achieved_hz, 1, 1) + " Hz over the last " + loop.ticks + " ticks; jitter p50 " +
    fmt(loop.jitter_p50_s, 1e3, 2) + " ms, p99 " + fmt(loop.jitter_p99_s, 1e3, 2) + " ms";
}

function showSummary(s, status) {
  const box = $("summary");
  box.textContent = "";
  const lines = [
    s.episodes + " episodes, " + s.successes + " succeeded (" +
      fmt(s.success_rate, 100, 0) + "%)",
    "final error (FK) mean " + fmt(s.final_pos_error_fk_m && s.final_pos_error_fk_m.mean, 1e3) +
      " mm",
    "recording " + status.recording,
    "calibration " + (status.calibration || "-"),
  ];
  for (const stop of s.safe_stops || []) lines.push("SAFE STOP: " + stop.cause + " -> " +
                                                    stop.action);
  for (const line of lines) box.appendChild(el("div", {}, line));
  $("summary-card").hidden = false;
}

async function pollStatus() {
  try {
    const s = await api("/api/status");
    setState(s.state);
    $("error").textContent = s.error || "";
    $("rig").textContent = s.rig + (s.robot ? ": " + s.robot : "");
    if (s.episodes_planned) {
      $("progress").textContent = s.episodes_done + " / " + s.episodes_planned +
        " episodes, " + s.successes + " succeeded" +
        (s.stop_requested ? "; stop: " + s.stop_requested : "");
    }
    showLoop(s.loop);
    $("loop-notes").textContent = (s.notes || []).join("; ");
    if (s.summary && ENDED.has(s.state)) showSummary(s.summary, s);
    const stale = Date.now() - frameFetchedAt > 1000 && !ENDED.has(s.state);
    if (s.frame_seq !== null && s.frame_seq !== undefined && (s.frame_seq !== frameSeq || stale)) {
      fetchFrame(s.frame_seq);
    }
  } catch (e) {
    $("error").textContent = "server: " + e.message;
  }
}

async function loadEpisodes() {
  const list = await api("/api/episodes");
  for (const e of list) addEpisode(e);
  const r = await api("/api/events?since=0");
  lastEvent = r.last;   // the episodes so far are shown; follow from here
}

$("start").addEventListener("click", async () => {
  $("error").textContent = "";
  try {
    await post("/api/run", {episodes: parseInt($("episodes").value, 10),
                            wizard_calibration: $("use-cal").checked});
  } catch (e) {
    $("error").textContent = e.message;
  }
  pollStatus();
});

$("stop").addEventListener("click", async () => {
  $("stop").disabled = true;
  try { await post("/api/run/stop"); } catch (e) { $("error").textContent = e.message; }
  pollStatus();
});

loadEpisodes().catch(() => {}).finally(() => { followEvents(); });
pollStatus();
setInterval(pollStatus, 400);
