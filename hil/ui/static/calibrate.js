// The Calibrate page: the wizard's steps, the frames it is given with the board drawn, the
// coverage of the image by the views it kept, its messages; on an arm, its questions to the
// person (Continue, Done) and the joint readings as they come; the views it saved; each
// intrinsics view, hand-eye pose and marker pose with its error and a Drop button, each
// step with a Redo button, a step measured through one done again since shown stale.
"use strict";

const $ = (id) => document.getElementById(id);
let frameSeq = null;
let frameBusy = false;
const ENDED = new Set(["done", "stopped", "failed", "unavailable"]);

// Each step with its state; once the wizard has ended with a calibration file, a Redo
// button on each finished step (Run on one not done) that runs that step again into it.
let stepsShown = "";

function showSteps(steps, restsOn, canChange) {
  const key = JSON.stringify([steps, restsOn, canChange]);
  if (key === stepsShown) return;  // redrawn only when it changes: a click is not lost
  stepsShown = key;
  const body = $("steps-table").querySelector("tbody");
  body.textContent = "";
  for (const [name, state] of Object.entries(steps || {})) {
    const tr = el("tr", {"data-step": name});
    tr.appendChild(el("td", {class: "l"}, name));
    const cls = {done: "success", running: "", stale: "stale"}[state];
    tr.appendChild(el("td", {class: "l " + (cls === undefined ? "muted" : cls)}, state));
    // A stale step's result is kept, but what it was measured through was done again.
    const through = (restsOn || {})[name] || [];
    tr.appendChild(el("td", {class: "l muted why"}, state === "stale" && through.length ?
      "measured through " + through.join(", ") + ", changed since: redo it" : ""));
    const cell = el("td", {class: "l"});
    if (canChange) {
      const button = el("button", {class: "redo", "data-step": name},
                        state === "done" || state === "stale" ? "Redo" : "Run");
      button.addEventListener("click", () => change("/api/calibrate/redo", {step: name}));
      cell.appendChild(button);
    }
    tr.appendChild(cell);
    body.appendChild(tr);
  }
}

// Drop a view or redo a step; the server refuses while the wizard runs.
async function change(path, body) {
  $("error").textContent = "";
  for (const b of document.querySelectorAll("button.redo, button.drop")) b.disabled = true;
  try {
    const got = await post(path, body);
    if (got.dropped) {
      const d = got.dropped;
      $("dropped").textContent = "dropped " + d.view + " (" + d.step + "): RMS " +
        fmt(d.rms_px_before, 1, 3) + " -> " + fmt(d.rms_px, 1, 3) + " px" +
        (d.stale.length ? "; stale now: " + d.stale.join(", ") : "");
    }
  } catch (e) {
    $("error").textContent = e.message;
  }
  viewsShown = "";
  poll();
}

function showCoverage(cov) {
  const canvas = $("coverage");
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!cov) { $("coverage-text").textContent = "no view kept yet"; return; }
  const rows = cov.grid.length, cols = cov.grid[0].length;
  const w = canvas.width / cols, h = canvas.height / rows;
  const top = Math.max(1, ...cov.grid.flat());
  for (let r = 0; r < rows; r++) {
    for (let c = 0; c < cols; c++) {
      const n = cov.grid[r][c];
      ctx.fillStyle = n ? "rgba(27,127,59," + (0.25 + 0.75 * n / top) + ")" : "#f3f3f3";
      ctx.fillRect(c * w + 1, r * h + 1, w - 2, h - 2);
    }
  }
  $("coverage-text").textContent = cov.views + " views, " + fmt(cov.fraction, 100, 0) +
    "% of the cells" + (cov.warnings.length ? "; " + cov.warnings.join("; ") : "");
}

let viewsShown = "";

// One step's views (intrinsics) or poses (hand-eye, marker) in the table `tableId`: each
// with its error, a bar, and a Drop button once the wizard has ended; then those left out.
function errorRows(tableId, step, used, leftOut, canChange) {
  const body = $(tableId).querySelector("tbody");
  body.textContent = "";
  const top = Math.max(1e-9, ...used.map(([, e]) => e));
  for (const [name, err] of used) {
    const tr = el("tr", {"data-view": name});
    tr.appendChild(el("td", {class: "l"}, name));
    tr.appendChild(el("td", {}, fmt(err, 1, 3)));
    const bar = el("td", {class: "l"});
    bar.appendChild(el("span", {style: "display:inline-block;background:#1b7f3b;height:0.7em;" +
                                       "width:" + Math.round(120 * err / top) + "px"}));
    tr.appendChild(bar);
    const cell = el("td", {class: "l"});
    if (canChange) {
      const button = el("button", {class: "drop", "data-view": name, "data-step": step,
                                   title: "calibrate again without this one"}, "Drop");
      button.addEventListener("click",
                              () => change("/api/calibrate/drop", {view: name, step: step}));
      cell.appendChild(button);
    }
    tr.appendChild(cell);
    body.appendChild(tr);
  }
  for (const r of leftOut) {
    const tr = el("tr", {"data-view": r.view});
    tr.appendChild(el("td", {class: "l failure"}, r.view));
    tr.appendChild(el("td", {}, fmt(r.rms_px, 1, 3)));
    tr.appendChild(el("td", {class: "l muted"},
                      (r.reason === "dropped from the page" ? "" : "left out: ") + r.reason));
    body.appendChild(tr);
  }
}

function showViews(intr, poses, canChange) {
  const key = JSON.stringify([intr, poses, canChange]);
  if (key === viewsShown) return;  // redrawn only when it changes: a click is not lost
  viewsShown = key;
  $("rms").textContent = !intr ? "-" : "RMS " + fmt(intr.rms_px, 1, 3) + " px over " +
    Object.keys(intr.views_used || {}).length + " views";
  errorRows("views-table", "intrinsics", Object.entries((intr || {}).views_used || {}),
            (intr || {}).views_rejected || [], canChange);
  for (const step of ["extrinsics", "marker"]) {
    const p = (poses || {})[step];
    $(step + "-poses").hidden = !p;
    if (!p) continue;
    $(step + "-rms").textContent = "RMS " + fmt(p.rms_px, 1, 3) + " px over " +
      Object.keys(p.poses).length + " poses (at least " + p.minimum + " stay)";
    errorRows(step + "-table", step, Object.entries(p.poses), p.skipped, canChange);
  }
}

let questionSeq = null;

function showQuestion(q) {
  const card = $("question-card");
  card.hidden = !q;
  questionSeq = q ? q.seq : null;
  if (!q) return;
  card.dataset.seq = q.seq;
  $("question").textContent = q.text;
  $("done").hidden = !q.choices.includes("done");
  $("continue").disabled = false;
  $("done").disabled = false;
}

function showJoints(j) {
  const body = $("joints-table").querySelector("tbody");
  body.textContent = "";
  $("joints-box").hidden = !j;  // shown once the wizard has read the joints
  if (!j) return;
  j.joints.forEach((name, i) => {
    const tr = el("tr", {"data-joint": name});
    tr.appendChild(el("td", {class: "l"}, name));
    tr.appendChild(el("td", {}, String(j.ticks[i])));
    tr.appendChild(el("td", {}, fmt(j.deg[i], 1, 1)));
    body.appendChild(tr);
  });
  $("joints-text").textContent = "reading " + j.seq + ", " + fmt(j.age_s, 1, 1) + " s ago";
  $("joints-text").dataset.seq = j.seq;
}

let savedShown = "";
let savedVersion = 0;

function showSaved(dir, names) {
  $("views-dir").textContent = dir ? "folder " + dir : "-";
  const key = (names || []).join(",");
  if (key === savedShown) return;
  savedShown = key;
  const box = $("views-saved");
  box.textContent = "";
  savedVersion += 1;  // a dropped view relabels the others: not the cached pictures
  for (const name of names || []) {
    const src = "/api/calibrate/views/" + encodeURIComponent(name) + "?v=" + savedVersion;
    const link = el("a", {href: src, target: "_blank", "data-saved": name});
    const img = el("img", {src: src, alt: name,
                           title: name, style: "width: 160px; margin: 0 0.4em 0.4em 0"});
    link.appendChild(img);
    box.appendChild(link);
  }
}

async function answer(text) {
  if (questionSeq === null) return;
  $("continue").disabled = true;
  $("done").disabled = true;
  try {
    await post("/api/calibrate/answer", {seq: questionSeq, text: text});
  } catch (e) {
    $("error").textContent = e.message;
  }
  poll();
}

async function fetchFrame() {
  if (frameBusy) return;
  frameBusy = true;
  try {
    const response = await fetch("/api/calibrate/frame.jpg", {credentials: "same-origin"});
    if (!response.ok) return;
    const got = response.headers.get("X-Frame-Seq");
    const url = URL.createObjectURL(await response.blob());
    const img = $("camera");
    img.onload = () => { URL.revokeObjectURL(url); img.dataset.seq = got; };
    img.src = url;
    frameSeq = parseInt(got, 10);
  } finally {
    frameBusy = false;
  }
}

async function poll() {
  try {
    const s = await api("/api/calibrate/status");
    const badge = $("state");
    badge.textContent = s.state;
    badge.className = "state " + ({done: "finished", running: "running"}[s.state] || s.state);
    const going = s.state === "running";
    $("start").disabled = going || s.state === "unavailable";
    $("stop").disabled = !going;
    $("error").textContent = s.error || "";
    $("robot").textContent = s.robot || "";
    const canChange = ENDED.has(s.state) && s.state !== "unavailable" && !!s.calibration;
    showSteps(s.steps, s.rests_on, canChange);
    showCoverage(s.coverage);
    showViews(s.intrinsics, s.poses, canChange);
    $("messages").textContent = (s.messages || []).join("\n");
    $("messages").scrollTop = $("messages").scrollHeight;
    if (s.calibration) $("file").textContent = "calibration file " + s.calibration;
    showQuestion(s.question);
    showJoints(s.joints);
    showSaved(s.views_dir, s.views_saved);
    if (s.frame_seq !== null && s.frame_seq !== undefined && s.frame_seq !== frameSeq) {
      fetchFrame();
    }
  } catch (e) {
    $("error").textContent = "server: " + e.message;
  }
}

$("start").addEventListener("click", async () => {
  $("error").textContent = "";
  const steps = Array.from(document.querySelectorAll("input.step:checked")).map((i) => i.value);
  try {
    await post("/api/calibrate", {steps: steps, views: parseInt($("views").value, 10),
                                  extrinsics: $("extrinsics").value});
  } catch (e) {
    $("error").textContent = e.message;
  }
  poll();
});

$("continue").addEventListener("click", () => answer(""));
$("done").addEventListener("click", () => answer("done"));

$("stop").addEventListener("click", async () => {
  $("stop").disabled = true;
  try { await post("/api/calibrate/stop"); } catch (e) { $("error").textContent = e.message; }
  poll();
});

poll();
setInterval(poll, 500);
