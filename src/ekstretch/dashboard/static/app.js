// ekstretch dashboard: live run (Server-Sent Events) or recorded dataset (ekstretch view).
// No external libraries: plots and overlays are drawn on canvases.
"use strict";

const $ = (id) => document.getElementById(id);
const WINDOW_S = 60;
const COLORS = { x: "#4fc3f7", y: "#ffb74d", ext: "#ba68c8", v1: "#66bb6a", v2: "#ef5350" };

function fmt(v, digits = 2, unit = "") {
  if (v === null || v === undefined || Number.isNaN(v)) return "–";
  return `${Number(v).toFixed(digits)}${unit ? " " + unit : ""}`;
}

// ---------------------------------------------------------------- plotting
function plot(canvas, t, series, opts = {}) {
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 48, R = 8, T = 8, B = 18;
  ctx.clearRect(0, 0, W, H);
  let ymin = Infinity, ymax = -Infinity;
  for (const s of series) for (const v of s.y) if (v !== null) {
    if (v < ymin) ymin = v; if (v > ymax) ymax = v;
  }
  const tmin = opts.tmin ?? (t.length ? t[0] : 0);
  const tmax = opts.tmax ?? (t.length ? t[t.length - 1] : 1);
  if (!(ymax > ymin)) { ymin = (ymin === Infinity ? 0 : ymin) - 1; ymax = ymin + 2; }
  const pad = 0.05 * (ymax - ymin); ymin -= pad; ymax += pad;
  const sx = (v) => L + (W - L - R) * (v - tmin) / Math.max(tmax - tmin, 1e-9);
  const sy = (v) => T + (H - T - B) * (1 - (v - ymin) / (ymax - ymin));
  ctx.strokeStyle = "#2a313b"; ctx.fillStyle = "#8c96a3"; ctx.font = "11px sans-serif";
  ctx.beginPath(); ctx.moveTo(L, T); ctx.lineTo(L, H - B); ctx.lineTo(W - R, H - B); ctx.stroke();
  ctx.fillText(ymax.toPrecision(3), 2, T + 9); ctx.fillText(ymin.toPrecision(3), 2, H - B);
  ctx.fillText(`${tmin.toFixed(1)} s`, L, H - 4);
  const tl = `${tmax.toFixed(1)} s`; ctx.fillText(tl, W - R - ctx.measureText(tl).width, H - 4);
  if (ymin < 0 && ymax > 0) {
    ctx.setLineDash([3, 3]); ctx.beginPath(); ctx.moveTo(L, sy(0)); ctx.lineTo(W - R, sy(0));
    ctx.stroke(); ctx.setLineDash([]);
  }
  let lx = L + 6;
  for (const s of series) {
    ctx.strokeStyle = s.color; ctx.lineWidth = 1.2; ctx.beginPath();
    let pen = false;
    for (let i = 0; i < t.length; i++) {
      const v = s.y[i];
      if (v === null || t[i] === null || t[i] < tmin) { pen = false; continue; }
      if (pen) ctx.lineTo(sx(t[i]), sy(v)); else ctx.moveTo(sx(t[i]), sy(v));
      pen = true;
    }
    ctx.stroke();
    ctx.fillStyle = s.color; ctx.fillText(s.label, lx, T + 10);
    lx += ctx.measureText(s.label).width + 12;
  }
  if (opts.marker !== undefined && opts.marker !== null) {
    ctx.strokeStyle = "#ffffff88"; ctx.beginPath();
    ctx.moveTo(sx(opts.marker), T); ctx.lineTo(sx(opts.marker), H - B); ctx.stroke();
  }
}

function histogram(canvas, edges, counts) {
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 48, R = 8, T = 8, B = 18;
  ctx.clearRect(0, 0, W, H);
  const max = Math.max(1, ...counts);
  const n = counts.length, bw = (W - L - R) / n;
  ctx.fillStyle = "#4fc3f7";
  counts.forEach((c, i) => {
    const h = (H - T - B) * c / max;
    ctx.fillRect(L + i * bw + 1, H - B - h, Math.max(bw - 2, 1), h);
  });
  ctx.fillStyle = "#8c96a3"; ctx.font = "11px sans-serif";
  for (let i = 0; i <= n; i += 10) {
    const us = edges[i];
    const label = us >= 1000 ? `${+(us / 1000).toPrecision(2)} ms` : `${Math.round(us)} µs`;
    const w = ctx.measureText(label).width;
    ctx.fillText(label, Math.min(Math.max(L + i * bw - w / 2, 0), W - w), H - 4);
  }
  ctx.fillText(String(max), 2, T + 9);
  ctx.strokeStyle = "#2a313b"; ctx.beginPath(); ctx.moveTo(L, T); ctx.lineTo(L, H - B);
  ctx.lineTo(W - R, H - B); ctx.stroke();
}

// ---------------------------------------------------------------- images
function drawFrame(canvas, bitmap, meta) {
  canvas.width = bitmap.width; canvas.height = bitmap.height;
  const ctx = canvas.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(bitmap, 0, 0);
  const s = Math.max(1, bitmap.width / 150);
  if (meta.stagnation_px) {
    const [sx, sy] = meta.stagnation_px;
    ctx.strokeStyle = "#ffd740"; ctx.lineWidth = s;
    ctx.beginPath(); ctx.moveTo(sx - 4 * s, sy); ctx.lineTo(sx + 4 * s, sy);
    ctx.moveTo(sx, sy - 4 * s); ctx.lineTo(sx, sy + 4 * s); ctx.stroke();
  }
  if (meta.bbox_px) {
    const [x, y, w, h] = meta.bbox_px;
    ctx.strokeStyle = "rgba(0, 220, 255, 0.8)"; ctx.lineWidth = s;
    ctx.strokeRect(x - 0.5, y - 0.5, w + 1, h + 1);
  }
  if (meta.centroid_px) {
    const [cx, cy] = meta.centroid_px.map((v) => v + 0.5); // pixel centres at +0.5 on canvas
    ctx.strokeStyle = "#ff5252"; ctx.lineWidth = 1.5 * s;
    ctx.beginPath(); ctx.moveTo(cx - 7 * s, cy); ctx.lineTo(cx - 2 * s, cy);
    ctx.moveTo(cx + 2 * s, cy); ctx.lineTo(cx + 7 * s, cy);
    ctx.moveTo(cx, cy - 7 * s); ctx.lineTo(cx, cy - 2 * s);
    ctx.moveTo(cx, cy + 2 * s); ctx.lineTo(cx, cy + 7 * s); ctx.stroke();
  }
}

function authHeaders() {
  return live.token ? { "X-Ekstretch-Token": live.token } : {};
}

async function fetchImage(url) {
  const r = await fetch(url, { cache: "no-store", headers: authHeaders() });
  if (!r.ok) return null;
  const meta = JSON.parse(r.headers.get("X-Image-Meta") || "{}");
  const bitmap = await createImageBitmap(await r.blob());
  return { bitmap, meta };
}

// ---------------------------------------------------------------- live mode
const live = {
  token: new URLSearchParams(location.hash.slice(1)).get("token") || "",
  trace: { t_s: [], x_um: [], y_um: [], extension_um: [], V1_V: [], V2_V: [] },
  imageSeq: 0, imageBusy: false, ended: false, last: null, molecules: [],
};

function resetTrace() {
  for (const k of Object.keys(live.trace)) live.trace[k] = [];
}

function mergeTrace(tr) {
  if (!tr || !tr.t_s) return;
  for (const k of Object.keys(live.trace)) live.trace[k].push(...(tr[k] || []));
  const t = live.trace.t_s;
  if (!t.length) return;
  const tEnd = t[t.length - 1];
  let cut = 0;
  while (cut < t.length && t[cut] !== null && t[cut] < tEnd - WINDOW_S) cut++;
  if (cut > 0) for (const k of Object.keys(live.trace)) live.trace[k].splice(0, cut);
}

function renderLive(m) {
  live.last = m;
  $("title").textContent = m.title;
  const st = $("state");
  st.textContent = m.finished ? `finished: ${m.stop_reason}` : m.state;
  st.dataset.state = m.state;
  st.className = "state" + (m.paused ? " paused" : "") + (m.finished ? " finished" : "");
  $("reason").textContent = m.finished ? "outputs at 0 V; the run has ended"
    : (m.state_reason ? `${m.state_reason} (since ${fmt(m.state_since_s, 1, "s")})` : "\u00a0");
  $("stat-t").textContent = fmt(m.t_s, 1, "s");
  $("stat-frames").textContent = m.frames;
  $("stat-dropped").textContent = m.dropped_frames;
  $("stat-molecules").textContent = `${m.molecules} stretched (${m.molecules_recorded} recorded)`;
  $("stat-rate").textContent = m.molecules_per_hour === null ? "–"
    : `${m.molecules_per_hour.toFixed(0)} / h`;
  $("stat-xy").textContent = `${fmt(m.x_um)}, ${fmt(m.y_um)} µm`;
  $("stat-v").textContent = `${fmt(m.V1_V, 1)}, ${fmt(m.V2_V, 1)} V`;
  $("stat-gain").textContent = fmt(m.gain_V_per_um, 3, "V/µm");
  $("stat-voltage").textContent = fmt(m.voltage_V, 1, "V");
  $("stat-paused").textContent = fmt(m.paused_s, 1, "s");
  if (m.limits) {
    const vn = m.limits.voltage_name === "stretch_V" ? "stretch voltage" : "Vs";
    $("stat-voltage-name").textContent = vn;
    $("voltage-label").textContent = `${vn} (V)`;
    $("limits").textContent = `limits: 0 ≤ ${vn} ≤ ${m.limits.v_max_V} V` +
      (m.limits.has_gain ? `, 0 ≤ gain ≤ ${m.limits.gain_max_V_per_um.toPrecision(3)} V/µm`
        : "; this controller has no proportional gain");
    $("gain").disabled = $("set-gain").disabled = !m.limits.has_gain || !m.running;
    $("gain").max = m.limits.gain_max_V_per_um; $("voltage").max = m.limits.v_max_V;
  }
  $("pause").textContent = m.paused ? "Resume" : "Pause";
  for (const id of ["pause", "stop", "voltage", "set-voltage"]) $(id).disabled = !m.running;
  if (!m.running && m.limits) $("gain").disabled = $("set-gain").disabled = true;

  for (const e of m.events || []) {
    const li = document.createElement("li");
    li.textContent = `${fmt(e.t_s, 2)} s  ${e.state}${e.reason ? " — " + e.reason : ""}`;
    $("events").prepend(li);
  }
  for (const r of m.molecule_rows || []) {
    const tr = document.createElement("tr");
    for (const v of [r.molecule_id, r.outcome, r.flags || "–", fmt(r.max_extension_um, 1),
      fmt(r.extension_time_s, 2)]) {
      const td = document.createElement("td"); td.textContent = v; tr.appendChild(td);
    }
    $("live-molecules").tBodies[0].prepend(tr);
  }
  mergeTrace(m.trace);
  const T = live.trace, t = T.t_s;
  const tmax = t.length ? t[t.length - 1] : 1, tmin = Math.max(t.length ? t[0] : 0, tmax - WINDOW_S);
  plot($("plot-xy"), t, [{ y: T.x_um, color: COLORS.x, label: "x (µm)" },
    { y: T.y_um, color: COLORS.y, label: "y (µm)" }], { tmin, tmax });
  plot($("plot-ext"), t, [{ y: T.extension_um, color: COLORS.ext, label: "extension (µm)" }],
    { tmin, tmax });
  plot($("plot-v"), t, [{ y: T.V1_V, color: COLORS.v1, label: "V1 (V)" },
    { y: T.V2_V, color: COLORS.v2, label: "V2 (V)" }], { tmin, tmax });
  histogram($("hist"), m.hist_edges_us, m.hist_counts);
  if (m.image_seq > live.imageSeq && !live.imageBusy) updateImage();
}

async function updateImage() {
  live.imageBusy = true;
  try {
    const img = await fetchImage("/api/image.png");
    if (img) {
      drawFrame($("roi"), img.bitmap, img.meta);
      live.imageSeq = img.meta.seq;
      $("roi").dataset.imageSeq = String(img.meta.seq);
      const [x0, y0, w, h] = img.meta.roi;
      $("imginfo").textContent = `frame ${img.meta.frame} at ${fmt(img.meta.t_s, 2)} s — ` +
        `ROI ${w}×${h} px at (${x0}, ${y0})`;
    }
  } catch (err) {
    $("imginfo").textContent = `image: ${err}`;
  } finally {
    live.imageBusy = false;
  }
}

async function control(action, value) {
  const msg = $("msg");
  msg.className = "msg"; msg.textContent = `${action}…`;
  const headers = { "Content-Type": "application/json", ...authHeaders() };
  try {
    const body = value === undefined ? { action } : { action, value };
    const r = await fetch("/api/control", { method: "POST", headers, body: JSON.stringify(body) });
    const data = await r.json();
    if (!r.ok) { msg.className = "msg err"; msg.textContent = data.error || r.statusText; return; }
    msg.className = "msg ok";
    msg.textContent = `${action}${data.value !== null && data.value !== undefined
      ? " " + data.value : ""}: ${data.applied ? "applied" : "queued"}`;
  } catch (err) {
    msg.className = "msg err"; msg.textContent = String(err);
  }
}

function startLive() {
  $("live").hidden = false;
  $("pause").addEventListener("click", () =>
    control(live.last && live.last.paused ? "resume" : "pause"));
  $("stop").addEventListener("click", () => control("stop"));
  // the server validates against the run's limits; here only: a number was typed
  const submitNumber = (action, input) => (ev) => {
    ev.preventDefault();
    const text = $(input).value.trim();
    if (text === "" || !Number.isFinite(Number(text))) {
      $("msg").className = "msg err"; $("msg").textContent = `${action}: enter a number`;
      return;
    }
    control(action, Number(text));
  };
  $("gain-form").addEventListener("submit", submitNumber("gain", "gain"));
  $("voltage-form").addEventListener("submit", submitNumber("voltage", "voltage"));
  const es = new EventSource(
    live.token ? `/api/stream?token=${encodeURIComponent(live.token)}` : "/api/stream");
  let first = true;
  es.addEventListener("open", () => {
    $("conn").textContent = "live"; $("conn").className = "badge ok"; first = true;
  });
  const onMessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (first) {  // each connection starts with the whole history
      resetTrace(); $("events").replaceChildren(); $("live-molecules").tBodies[0].replaceChildren();
      first = false;
      if (m.gain_V_per_um !== null) $("gain").value = m.gain_V_per_um;
      if (m.voltage_V !== null) $("voltage").value = m.voltage_V;
    }
    renderLive(m);
  };
  es.addEventListener("state", onMessage);
  es.addEventListener("end", (ev) => {
    onMessage(ev); live.ended = true; es.close();
    $("conn").textContent = "run ended"; $("conn").className = "badge";
  });
  es.addEventListener("error", () => {
    if (live.ended) return;
    $("conn").textContent = "disconnected — retrying"; $("conn").className = "badge bad";
  });
}

// ---------------------------------------------------------------- view mode
const view = { mol: null, k: 0, timer: null, busy: false, pending: null };

async function getJSON(url) {
  const r = await fetch(url, { cache: "no-store", headers: authHeaders() });
  const data = await r.json();
  if (!r.ok) throw new Error(data.error || r.statusText);
  return data;
}

async function startView() {
  $("view").hidden = false;
  $("conn").textContent = "recorded dataset"; $("conn").className = "badge";
  const run = await getJSON("/api/run");
  const sm = run.summary || {};
  $("run-info").textContent = `${run.root} — seed ${run.seed}, ${run.sessions || 1} session(s)` +
    (sm.molecules !== undefined ? `, ${sm.molecules} stretched, stop: ${sm.stop_reason}` : "");
  const { molecules } = await getJSON("/api/molecules");
  const tbody = $("view-molecules").tBodies[0];
  for (const r of molecules) {
    const tr = document.createElement("tr");
    tr.dataset.id = r.molecule_id;
    for (const v of [r.molecule_id, r.outcome, r.flags || "–", fmt(r.max_extension_um, 1),
      fmt(r.extension_time_s, 2), r.n_frames ?? "–"]) {
      const td = document.createElement("td"); td.textContent = v; tr.appendChild(td);
    }
    tr.addEventListener("click", () => selectMolecule(r.molecule_id));
    tbody.appendChild(tr);
  }
  $("slider").addEventListener("input", () => showFrame(Number($("slider").value)));
  $("play").addEventListener("click", togglePlay);
  if (molecules.length) selectMolecule(molecules[0].molecule_id);
}

async function selectMolecule(id) {
  stopPlay();
  for (const tr of $("view-molecules").tBodies[0].rows)
    tr.classList.toggle("selected", Number(tr.dataset.id) === id);
  const m = await getJSON(`/api/molecule?id=${id}`);
  view.mol = m;
  $("view-heading").textContent = `molecule ${id} — ${m.row.outcome}`;
  const flags = $("flags"); flags.replaceChildren();
  const list = m.flags.length ? m.flags : ["no flags"];
  for (const f of list) {
    const s = document.createElement("span"); s.textContent = f;
    if (!m.flags.length) s.className = "clean";
    flags.appendChild(s);
  }
  $("slider").max = String(Math.max(m.n_frames - 1, 0)); $("slider").value = "0";
  $("slider").disabled = $("play").disabled = m.n_frames === 0;
  if (m.n_frames) showFrame(0);
  else { $("frame-info").textContent = "no video for this molecule"; drawViewPlots(null); }
}

function drawViewPlots(tMark) {
  const tr = view.mol ? view.mol.trajectory : {};
  const t = tr.t_s || [];
  const col = (k) => tr[k] || tr[k.replace(/_V$/, "")] || t.map(() => null);
  plot($("vplot-xy"), t, [{ y: col("x_um"), color: COLORS.x, label: "x (µm)" },
    { y: col("y_um"), color: COLORS.y, label: "y (µm)" }], { marker: tMark });
  plot($("vplot-ext"), t, [{ y: col("extension_um"), color: COLORS.ext, label: "extension (µm)" }],
    { marker: tMark });
  plot($("vplot-v"), t, [{ y: col("V1_V"), color: COLORS.v1, label: "V1 (V)" },
    { y: col("V2_V"), color: COLORS.v2, label: "V2 (V)" }], { marker: tMark });
}

async function showFrame(k) {
  if (!view.mol) return;
  if (view.busy) { view.pending = k; return; }
  view.busy = true;
  try {
    const id = view.mol.row.molecule_id;
    const img = await fetchImage(`/api/frame.png?id=${id}&k=${k}`);
    if (img) {
      drawFrame($("frame"), img.bitmap, img.meta);
      view.k = k; $("frame").dataset.k = String(k); $("slider").value = String(k);
      $("frame-info").textContent = `frame ${k + 1} / ${img.meta.n_frames}` +
        (img.meta.t_s !== undefined ? ` — t = ${fmt(img.meta.t_s, 2)} s, extension ` +
          `${fmt(img.meta.extension_um, 1, "µm")}` : "");
      drawViewPlots(img.meta.t_s ?? null);
    }
  } finally {
    view.busy = false;
    if (view.pending !== null) { const p = view.pending; view.pending = null; showFrame(p); }
  }
}

function togglePlay() {
  if (view.timer) { stopPlay(); return; }
  $("play").textContent = "Pause";
  view.timer = setInterval(() => {
    const n = view.mol ? view.mol.n_frames : 0;
    if (!n) return;
    if (!view.busy) showFrame((view.k + 1) % n);
  }, 100);
}

function stopPlay() {
  if (view.timer) clearInterval(view.timer);
  view.timer = null; $("play").textContent = "Play";
}

// ---------------------------------------------------------------- start
(async () => {
  try {
    const info = await getJSON("/api/info");
    if (info.token_required && !live.token) {
      $("conn").textContent = "open the URL printed at start (it carries the token)";
      $("conn").className = "badge bad";
      return;
    }
    $("title").textContent = info.title;
    $("mode").textContent = info.mode === "live" ? "live run" : "dataset";
    document.title = `${info.title} — ekstretch`;
    if (info.mode === "live") startLive(); else await startView();
  } catch (err) {
    $("conn").textContent = `error: ${err}`; $("conn").className = "badge bad";
  }
})();
