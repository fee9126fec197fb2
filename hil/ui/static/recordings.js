// The Recordings page: the recordings under the server's runs folder, their episodes,
// plots and diagnosis.
"use strict";

const $ = (id) => document.getElementById(id);
const enc = (name) => name.split("/").map(encodeURIComponent).join("/");

async function showPlot(name, index) {
  $("plot-card").hidden = false;
  $("plot-title").textContent = name + ", episode " + index;
  $("plot-error").textContent = "";
  const response = await fetch("/api/recordings/" + enc(name) + "/episodes/" + index +
                               "/plot.png", {credentials: "same-origin"});
  if (!response.ok) {
    let detail = response.statusText;
    try { detail = (await response.json()).detail; } catch (e) { /* not JSON */ }
    $("plot-error").textContent = detail;
    $("plot").removeAttribute("src");
    return;
  }
  const url = URL.createObjectURL(await response.blob());
  $("plot").onload = () => URL.revokeObjectURL(url);
  $("plot").src = url;
}

async function showRecording(name) {
  const rec = await api("/api/recordings/" + enc(name));
  $("recording-card").hidden = false;
  $("recording-name").textContent = name;
  const s = rec.summary || {};
  $("recording-summary").textContent = (rec.robot || "?") + ", " + (rec.verb || "?") + ": " +
    (s.episodes === undefined ? "no summary (unfinished?)" :
     s.episodes + " episodes, " + s.successes + " succeeded, " +
     (s.safe_stops || []).length + " safe stop(s)") +
    (rec.damage.length ? "; damage: " + rec.damage.join("; ") : "");
  const body = $("episode-table").querySelector("tbody");
  body.textContent = "";
  for (const e of rec.episodes) {
    const tr = el("tr", {"data-index": e.index});
    tr.appendChild(el("td", {}, e.index));
    tr.appendChild(el("td", {class: "l " + (e.success ? "success" : "failure")},
                      e.success ? "success" : e.status));
    tr.appendChild(el("td", {}, e.rows));
    tr.appendChild(el("td", {}, e.steps === null ? "-" : e.steps));
    tr.appendChild(el("td", {}, fmt(e.pos_error_mm, 1, 1)));
    tr.appendChild(el("td", {class: "l muted"}, e.cause || (e.damage || []).join("; ")));
    const td = el("td");
    const b = el("button", {}, "plot");
    b.addEventListener("click", () => showPlot(name, e.index));
    td.appendChild(b);
    tr.appendChild(td);
    body.appendChild(tr);
  }
  $("diagnosis").textContent = "diagnosing ...";
  try {
    const d = await api("/api/recordings/" + enc(name) + "/diagnose");
    const t = d.timing || {}, tool = d.tool || {};
    const lines = ["steps " + d.steps + "; loop " + fmt(t.achieved_hz, 1, 1) + " Hz of " +
                   fmt(t.requested_hz, 1, 0) + " Hz"];
    if (tool.observed) lines.push("tool seen by the camera: median " +
      fmt(tool.position_m.median, 1e3, 1) + " mm from the kinematics");
    for (const j of d.joints || []) {
      lines.push(j.name + ": steady-state error median " +
        fmt(j.steady_state_error.median_abs.deg, 1, 2) + " deg, backlash " +
        fmt(j.backlash.backlash.deg, 1, 2) + " deg");
    }
    $("diagnosis").textContent = "";
    for (const line of lines) $("diagnosis").appendChild(el("div", {}, line));
  } catch (e) {
    $("diagnosis").textContent = "not diagnosed: " + e.message;
  }
}

async function load() {
  const list = await api("/api/recordings");
  const body = $("recordings-table").querySelector("tbody");
  body.textContent = "";
  for (const r of list) {
    const tr = el("tr", {"data-name": r.name});
    const a = el("a", {href: "#" + r.name}, r.name);
    a.addEventListener("click", () => showRecording(r.name));
    const td = el("td", {class: "l"});
    td.appendChild(a);
    tr.appendChild(td);
    tr.appendChild(el("td", {class: "l"}, r.verb || "-"));
    tr.appendChild(el("td", {class: "l"}, r.robot || "-"));
    tr.appendChild(el("td", {}, r.episodes));
    tr.appendChild(el("td", {}, fmt(r.success_rate, 100, 0) + "%"));
    tr.appendChild(el("td", {class: "l"}, r.finished ? "yes" : "no"));
    body.appendChild(tr);
  }
  if (!list.length) body.appendChild(el("tr", {}, "no recordings yet"));
  const hash = decodeURIComponent(location.hash.slice(1));
  if (hash) showRecording(hash);
}

load();
