// shaketable operator console.  Everything shown comes from the service: telemetry, events and
// status snapshots over /ws, command replies over /api/command.  Messages are buffered as they
// arrive and drawn once per animation frame, so the plots keep up with any telemetry rate.
"use strict";

const G = 9.80665;
const WINDOW_S = 10;               // scrolling window of the live plots [s]
const PLOT_HEIGHT = 215;           // [px] per live plot
const API = {"X-Shaketable": "1"};
const $ = (id) => document.getElementById(id);
// Text from the service or from file names goes into markup only escaped.
const esc = (v) => String(v ?? "").replace(/[&<>"']/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));

const live = {
  status: null, telemetry: null, pending: [], drawnAt: [], trips: [],
  t: [], accDes: [], accMeas: [], dispMm: [], valve: [], forceKn: [],
  gKpD: [], gKpV: [], gKu: [], g0: null,
  nrms: {run: null, sumSq: 0, n: 0, peak: 0}, panelAt: 0,
};
// Telemetry-to-screen latency, read by `shaketable bench console`: the service's publication
// time (time_s) and the bridge's receipt (rx_s) against the next animation frame after the draw.
window.consoleStats = {latency_ms: [], bridge_ms: [], draw_ms: [], frames: 0, samples: 0};
window.consolePages = window.consolePages || [];   // extension pages (server.EXTENSIONS)

// ---- formatting ------------------------------------------------------------------------
// Fixed width, explicit sign, padded with spaces: digits stay in their columns as values change.
const fx = (v, digits, width) => ((v === null || v === undefined || !isFinite(v)) ? "–"
  : (v >= 0 ? "+" : "−") + Math.abs(v).toFixed(digits)).padStart(width || 0);
const fmt = (v, digits) => (v === null || v === undefined || !isFinite(v)) ? "–" : Number(v).toFixed(digits);

function say(text, ok) {
  const m = $("message");
  m.textContent = text;
  m.className = "message " + (ok ? "ok" : "refused");
}

// ---- plots -------------------------------------------------------------------------------
// Scales never collapse to zero width (one sample, or a constant signal), which would leave
// the axis without ticks; the live x axis is a fixed window ending at the newest sample.
function ySafe(u, min, max) {
  if (min === null || max === null || !isFinite(min) || !isFinite(max)) return [-1, 1];
  const span = max - min, pad = span > 1e-9 * Math.max(1, Math.abs(max)) ? 0.08 * span : Math.max(1e-3, 0.1 * Math.abs(max));
  return [min - pad, max + pad];
}
const xWindow = (u, min, max) => (max === null || !isFinite(max)) ? [0, WINDOW_S] : [max - WINDOW_S, max];

function plot(el, title, yLabel, series, extra) {
  const opts = Object.assign({
    title, width: el.clientWidth || 800, height: PLOT_HEIGHT,
    scales: {x: {time: false, range: xWindow}, y: {range: ySafe}},
    legend: {live: false},
    axes: [{label: "time [s]", space: 50}, {label: yLabel, size: 62, space: 24}],
    series: [{label: "time [s]"}].concat(series),
  }, extra || {});
  return new uPlot(opts, [[]].concat(series.map(() => [])), el);
}
const limitSeries = (label) => ({label, stroke: "#d0021b", dash: [6, 4], width: 1, points: {show: false}});

const charts = {};
function makeCharts() {
  charts.acc = plot($("plot-acc"), "Table acceleration", "acceleration [g]",
    [{label: "desired", stroke: "#555", width: 1.5}, {label: "measured", stroke: "#1f77b4", width: 1}]);
  charts.disp = plot($("plot-disp"), "Table displacement", "displacement [mm]",
    [{label: "measured", stroke: "#2a9d8f", width: 1.5}, limitSeries("+stroke limit"), limitSeries("−stroke limit")]);
  charts.valve = plot($("plot-valve"), "Valve command", "command [V]",
    [{label: "valve command", stroke: "#8e44ad", width: 1}, limitSeries("+command limit"), limitSeries("−command limit")]);
  charts.force = plot($("plot-force"), "Actuator force (piston area × ΔP)", "force [kN]",
    [{label: "actuator force", stroke: "#e07a00", width: 1}, limitSeries("+force limit"), limitSeries("−force limit")]);
  charts.gains = plot($("plot-gains"), "Adaptive gains (relative to their start value)", "gain / start value [1]",
    [{label: "K_p displacement", stroke: "#1f77b4"}, {label: "K_p velocity", stroke: "#2ca02c"}, {label: "K_u", stroke: "#d62728"}]);
  window.addEventListener("resize", () => {
    for (const c of Object.values(charts)) c.setSize({width: c.root.parentElement.clientWidth, height: PLOT_HEIGHT});
  });
}

function clearLive() {
  for (const k of ["t", "accDes", "accMeas", "dispMm", "valve", "forceKn", "gKpD", "gKpV", "gKu"]) live[k] = [];
  live.g0 = null;
}

function ingest(d) {
  const t = d.t_s;
  if (t === null) return;
  if (live.t.length && t < live.t[live.t.length - 1]) clearLive();   // a new time base (lockstep restart)
  const lim = (live.status && live.status.limits) || {};
  live.t.push(t);
  live.accDes.push(d.acc_des_m_s2 === null ? null : d.acc_des_m_s2 / G);
  live.accMeas.push(d.acc_meas_m_s2 === null ? null : d.acc_meas_m_s2 / G);
  live.dispMm.push(d.disp_m === null ? null : 1000 * d.disp_m);
  live.valve.push(d.valve_cmd_v);
  live.forceKn.push(d.dp_pa === null || !lim.piston_area_m2 ? null : d.dp_pa * lim.piston_area_m2 / 1000);
  const g = d.gains || {};
  if (live.g0 === null && g.kp_disp_1_s2) live.g0 = {...g};
  const rel = (k) => (live.g0 && g[k] !== undefined && live.g0[k]) ? g[k] / live.g0[k] : null;
  live.gKpD.push(rel("kp_disp_1_s2")); live.gKpV.push(rel("kp_vel_1_s")); live.gKu.push(rel("ku"));
  // Running NRMS over this run's telemetry samples (the report gives the full-rate figure).
  if (d.state === "RUNNING" && d.acc_des_m_s2 !== null && d.acc_meas_m_s2 !== null) {
    const e = d.acc_des_m_s2 - d.acc_meas_m_s2;
    live.nrms.sumSq += e * e; live.nrms.n += 1;
    live.nrms.peak = Math.max(live.nrms.peak, Math.abs(d.acc_des_m_s2));
  }
  live.telemetry = d;
}

function trim() {
  const tEnd = live.t[live.t.length - 1];
  let i = 0;
  while (i < live.t.length && live.t[i] < tEnd - WINDOW_S) i++;
  if (i > 0) for (const k of ["t", "accDes", "accMeas", "dispMm", "valve", "forceKn", "gKpD", "gKpV", "gKu"]) live[k].splice(0, i);
}

function draw() {
  const lim = (live.status && live.status.limits) || {};
  const n = live.t.length, t = live.t;
  const fill = (v) => new Array(n).fill(v === undefined ? null : v);
  const strokeMm = lim.stroke_m ? 1000 * lim.stroke_m : undefined;
  const cmd = lim.command_limit_v, fkN = lim.force_limit_n ? lim.force_limit_n / 1000 : undefined;
  const data = {
    acc: [t, live.accDes, live.accMeas],
    disp: [t, live.dispMm, fill(strokeMm), fill(strokeMm === undefined ? undefined : -strokeMm)],
    valve: [t, live.valve, fill(cmd), fill(cmd === undefined ? undefined : -cmd)],
    force: [t, live.forceKn, fill(fkN), fill(fkN === undefined ? undefined : -fkN)],
    gains: [t, live.gKpD, live.gKpV, live.gKu],
  };
  for (const [name, d] of Object.entries(data)) {
    try { charts[name].setData(d); }
    catch (err) { console.error(`plot ${name}: ${err.message} (n=${n}, t0=${t[0]}, t1=${t[n - 1]})`); }
  }
  $("plots").dataset.points = String(n);
  $("plots").dataset.lastT = n ? String(t[n - 1]) : "";
  $("plots").dataset.lastState = live.telemetry ? live.telemetry.state : "";
}

function frame() {
  const now = performance.timeOrigin + performance.now();
  // Messages drawn in the previous frame are on screen now.
  const st = window.consoleStats;
  for (const m of live.drawnAt) {
    st.latency_ms.push(now - 1000 * m.time_s);
    st.bridge_ms.push(now - 1000 * m.rx_s);
  }
  if (st.latency_ms.length > 20000) { st.latency_ms.splice(0, 10000); st.bridge_ms.splice(0, 10000); }
  live.drawnAt = [];
  if (live.pending.length) {
    const t0 = performance.now();
    for (const m of live.pending) ingest(m.data);
    st.samples += live.pending.length;
    live.drawnAt = live.pending;
    live.pending = [];
    trim();
    draw();
    // The numbers change faster than anyone reads them: the panel (DOM, layout) at 5 Hz.
    if (now - live.panelAt > 200) { panel(); live.panelAt = now; }
    st.frames += 1;
    st.draw_ms.push(performance.now() - t0);
    if (st.draw_ms.length > 20000) st.draw_ms.splice(0, 10000);
  }
  requestAnimationFrame(frame);
}

// ---- numeric panel -------------------------------------------------------------------------
function setState(state) {
  if (!state) return;
  const s = $("state");
  s.textContent = state; s.className = "state " + state;
  $("p-state").textContent = state;
}

function limitRow(name, value, limit, unit, digits, scale) {
  const k = scale || 1;
  const margin = (value === null || !limit) ? null : 100 * (1 - Math.abs(value) / limit);
  const cls = margin === null ? "" : margin < 0 ? "over" : margin < 20 ? "warn" : "";
  return `<tr class="${cls}" data-limit="${name}"><td>${name}</td><td>${fx(value === null ? null : value * k, digits, 8)} ${unit}</td>` +
         `<td>${fmt(limit * k, digits)} ${unit}</td><td>${margin === null ? "–" : margin.toFixed(0).padStart(4) + " %"}</td></tr>`;
}

function panel() {
  const s = live.status || {}, d = live.telemetry || {}, lim = s.limits || {};
  if (d.state) setState(d.state);
  $("p-valve-mode").textContent = s.valve_mode || "–";
  const h = s.hydraulics;
  $("p-hydraulics").textContent = h ? (h.off_output ? "OFF (interlock output)" : String(h.output)) : "–";
  const ld = s.loaded;
  $("p-loaded").textContent = ld ? `${ld.record}, ×${fmt(ld.scale, 2)}, ${fmt(ld.mass_kg, 0)} kg, ${ld.controller}` : "nothing loaded";
  const run = s.run;
  $("p-run").textContent = run ? run.run_id : (s.last_run ? `last: ${s.last_run.run_id} (${s.last_run.end_reason})` : "–");
  const k = d.k || 0, n = d.n_samples || 0, rate = s.rate_hz || 1000;
  const running = d.state === "RUNNING" || d.state === "STOPPING";
  $("p-progress").textContent = running && n ? `${(100 * k / n).toFixed(1).padStart(5)} %` : "–";
  $("p-time-left").textContent = running && n ? `${((n - k) / rate).toFixed(1).padStart(6)} s` : "–";
  const r = live.nrms;
  $("p-nrms").textContent = r.n && r.peak ? `${(100 * Math.sqrt(r.sumSq / r.n) / r.peak).toFixed(2).padStart(6)} %` : "–";
  $("p-disp").textContent = d.disp_m === undefined || d.disp_m === null ? "–" : `${fx(1000 * d.disp_m, 2, 7)} mm`;
  $("p-acc").textContent = d.acc_meas_m_s2 === undefined || d.acc_meas_m_s2 === null ? "–" : `${fx(d.acc_meas_m_s2 / G, 3, 6)} g`;
  if (lim.stroke_m) {
    const force = d.dp_pa === null || d.dp_pa === undefined ? null : d.dp_pa * lim.piston_area_m2;
    $("limits").tBodies[0].innerHTML =
      limitRow("stroke", d.disp_m ?? null, lim.stroke_m, "mm", 1, 1000) +
      limitRow("velocity", d.velocity_m_s ?? null, lim.velocity_limit_m_s, "m/s", 3) +
      limitRow("acceleration", d.acc_meas_m_s2 ?? null, lim.accel_limit_m_s2, "m/s²", 2) +
      limitRow("force", force, lim.force_limit_n, "kN", 1, 0.001) +
      limitRow("valve command", d.valve_cmd_v ?? null, lim.command_limit_v, "V", 2);
  }
  const tm = s.timing || {};
  $("p-overruns").textContent = `${d.overruns ?? tm.overruns ?? "–"}`;
  $("p-period").textContent = tm.period ? `${fmt(tm.period.p99_us, 0)} µs` : "–";
  $("p-compute").textContent = tm.compute ? `${fmt(tm.compute.p99_us, 0)} µs` : "–";
  if (lim.max_consecutive_overruns)
    $("p-overrun-hint").textContent = `An overrun is a cycle that started after its deadline; ${lim.max_consecutive_overruns} in a row trip the interlock.`;
  const latched = (d.safety_latched || (s.safety && s.safety.latched) || []);
  const trips = (s.safety && s.safety.trips) || [];
  const ul = $("trips");
  if (!latched.length) ul.innerHTML = `<li class="none">none</li>`;
  else ul.innerHTML = trips.filter((tr) => latched.includes(tr.cause)).concat(
      latched.filter((c) => !trips.some((tr) => tr.cause === c)).map((c) => ({cause: c, tier: "", message: ""})))
    .map(tripItem).join("");
}

function tripItem(tr) {
  const vals = tr.values ? Object.entries(tr.values).map(([k, v]) => `${k} = ${typeof v === "number" ? v.toPrecision(4) : v}`).join(", ") : "";
  return `<li data-cause="${esc(tr.cause)}"><b>${esc(tr.cause)}</b> ${tr.tier ? `(${esc(tr.tier)})` : ""} ${esc(tr.message)}${vals ? ` [${esc(vals)}]` : ""}</li>`;
}

// ---- websocket -------------------------------------------------------------------------------
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.kind === "telemetry") live.pending.push(m);
    else if (m.kind === "status") { live.status = m.data; setState(m.data.state); panel(); }
    else if (m.kind === "hello") { showLink(m.link); if (m.status) { live.status = m.status; setState(m.status.state); panel(); } }
    else if (m.kind === "link") showLink(m);
    else if (m.kind === "heartbeat") setState(m.data.state);
    else if (m.kind === "event") onEvent(m.data);
  };
  ws.onclose = () => { showLink({up: false, message: "console server connection lost; reconnecting"}); setTimeout(connect, 1000); };
}

function showLink(link) {
  const el = $("link");
  el.textContent = link.message;
  el.className = "link" + (link.up ? "" : " down");
}

function onEvent(e) {
  if (e.event === "state_changed") {
    setState(e.to);
    if (e.to === "RUNNING") { live.nrms = {sumSq: 0, n: 0, peak: 0}; live.g0 = null; }
  } else if (e.event === "safety_trip") {
    say(`TRIP: ${e.cause} (${e.tier}) ${e.message || ""}`, false);
    if (live.status) {
      live.status.safety = live.status.safety || {trips: [], latched: []};
      live.status.safety.trips = (live.status.safety.trips || []).concat([e]);
    }
    panel();
  } else if (e.event === "run_ended") {
    say(`run ${e.run_id} ended: ${e.end_reason}`, e.end_reason === "completed" || e.end_reason === "complete");
    if ($("tab-history").classList.contains("active")) loadRuns();
  }
}

// ---- commands --------------------------------------------------------------------------------
async function command(cmd, args) {
  const r = await fetch("/api/command", {method: "POST", headers: {...API, "Content-Type": "application/json"},
                                         body: JSON.stringify({cmd, args: args || {}})});
  if (!r.ok) { say(`${cmd}: console server answered ${r.status}: ${await r.text()}`, false); return null; }
  const reply = await r.json();
  if (reply.ok) say(`${cmd}: ok (state ${reply.state})`, true);
  else say(`${cmd} refused: ${reply.error.code}: ${reply.error.message}` + (reply.state ? ` (state ${reply.state})` : ""), false);
  if (reply.state) setState(reply.state);
  return reply;
}

function confirmThen(text, action) {
  if (!text) return action();
  $("modal-text").textContent = text;
  $("modal").hidden = false;
  $("modal-ok").onclick = () => { $("modal").hidden = true; action(); };
  $("modal-cancel").onclick = () => { $("modal").hidden = true; };
}

function wireControls() {
  // The abort is sent at once: no confirmation, its own thread and socket in the console server.
  $("abort").addEventListener("click", () => command("abort"));
  for (const b of document.querySelectorAll(".controls button[data-cmd]")) {
    b.addEventListener("click", () => {
      let text = b.dataset.confirm;
      const ld = live.status && live.status.loaded;
      if (b.dataset.cmd === "start" && ld) text = `Start the run? ${ld.record} at scale ${ld.scale} with ${ld.mass_kg} kg, controller ${ld.controller}: the table will move.`;
      confirmThen(text, () => command(b.dataset.cmd));
    });
  }
  for (const t of document.querySelectorAll("#tabs button")) t.addEventListener("click", () => showTab(t.dataset.tab));
}

function showTab(name) {
  for (const t of document.querySelectorAll("#tabs button")) t.classList.toggle("active", t.dataset.tab === name);
  for (const s of document.querySelectorAll(".tab")) s.classList.toggle("active", s.id === `tab-${name}`);
  if (name === "load") loadRecords();
  if (name === "history") loadRuns();
}

async function getJson(url) {
  const r = await fetch(url, {headers: API});
  if (!r.ok) throw new Error(await r.text());
  return r.json();
}

// ---- loading with the feasibility preview ------------------------------------------------------
let previewChart = null, previewTimer = null, previewSeq = 0, previewKey = null;
async function loadRecords() {
  const sel = $("load-record");
  if (sel.options.length) return;
  try {
    const recs = await getJson("/api/records");
    sel.innerHTML = recs.map((r) => `<option value="${esc(r.name)}" ${r.available ? "" : "disabled"}>${esc(r.label)}${r.available ? "" : " — file missing"}</option>`).join("");
    const first = recs.find((r) => r.available);
    if (first) sel.value = first.name;
    if (live.status && live.status.specimen_mass_kg !== undefined) $("load-mass").value = live.status.specimen_mass_kg;
    schedulePreview();
  } catch (err) { say(`records: ${err.message}`, false); }
}

function schedulePreview() { clearTimeout(previewTimer); previewTimer = setTimeout(preview, 250); }

async function preview() {
  const q = new URLSearchParams({record: $("load-record").value, scale: $("load-scale").value, mass_kg: $("load-mass").value});
  // The same inputs as the preview shown (or on its way) would give the same answer.
  if (q.toString() === previewKey) return;
  previewKey = q.toString();
  $("preview-verdict").textContent = "computing the preview…"; $("preview-verdict").className = "verdict";
  // Only the newest request is shown: an older answer arriving late must not replace it.
  const mine = ++previewSeq;
  let p;
  try { p = await getJson(`/api/preview?${q}`); }
  catch (err) {
    if (mine === previewSeq) { $("preview-verdict").textContent = err.message; $("preview-verdict").className = "verdict bad"; previewKey = null; }
    return;
  }
  if (mine !== previewSeq) return;
  const v = $("preview-verdict");
  v.textContent = (p.feasible ? "Feasible: " : "NOT feasible: ") + p.message + (p.enforced ? "" : " (the service does not enforce this check)");
  v.className = "verdict " + (p.feasible ? "ok" : "bad");
  $("preview-max-scale").textContent = fmt(p.max_scale, 3);
  const units = {m: ["mm", 1000, 1], "m/s": ["m/s", 1, 3], N: ["kN", 0.001, 1]};
  $("preview-table").tBodies[0].innerHTML = p.checks.map((c) => {
    const [u, k, dg] = units[c.unit] || [c.unit, 1, 3];
    return `<tr class="${c.ok ? "" : "over"}" data-quantity="${esc(c.quantity)}"><td>${esc(c.quantity)}</td><td>${fmt(c.demand * k, dg)} ${u}</td>` +
           `<td>${fmt(c.allowed * k, dg)} ${u}</td><td>${fmt(c.limit * k, dg)} ${u} (${esc(c.parameter)})</td><td>${c.ok ? "ok" : "EXCEEDED"}</td></tr>`;
  }).join("");
  const el = $("plot-preview");
  if (previewChart) previewChart.destroy();
  const a = p.traces.acc_m_s2, d = p.traces.disp_m;
  const stroke = live.status && live.status.ratings ? 1000 * live.status.ratings.stroke_m : null;
  // Displacement is sampled like acceleration only when both have the same length: keep them apart.
  previewChart = new uPlot({
    title: `Prepared motion: ${p.record} × ${p.scale} (${p.duration_s.toFixed(1)} s at ${p.rate_hz} Hz)`,
    width: el.clientWidth || 900, height: 260, scales: {x: {time: false}, y: {range: ySafe}, mm: {range: ySafe}},
    axes: [{label: "time [s]"}, {label: "acceleration [g]", size: 70}, {label: "displacement [mm]", side: 1, scale: "mm", grid: {show: false}, size: 70}],
    series: [{label: "time [s]"}, {label: "desired acceleration", stroke: "#1f77b4"},
             {label: "table displacement", stroke: "#2a9d8f", scale: "mm"},
             Object.assign(limitSeries("+stroke rating"), {scale: "mm"}),
             Object.assign(limitSeries("−stroke rating"), {scale: "mm"})],
  }, mergeTraces(a, d, stroke), el);
  el.dataset.record = p.record;
  el.dataset.scale = String(p.scale);
}

function mergeTraces(a, d, strokeMm) {
  // Both traces come from the same sample grid and the same decimation buckets; align on a's time.
  const n = Math.min(a.t_s.length, d.t_s.length);
  const t = a.t_s.slice(0, n);
  return [t, a.y.slice(0, n).map((v) => v / G), d.y.slice(0, n).map((v) => 1000 * v),
          new Array(n).fill(strokeMm), new Array(n).fill(strokeMm === null ? null : -strokeMm)];
}

function wireLoad() {
  for (const id of ["load-record", "load-scale", "load-mass"]) $(id).addEventListener("change", schedulePreview);
  $("btn-preview").addEventListener("click", preview);
  $("btn-load").addEventListener("click", async () => {
    const args = {record: $("load-record").value, scale: Number($("load-scale").value),
                  mass_kg: Number($("load-mass").value), controller: $("load-controller").value};
    say(`load ${args.record}: waiting for the service…`, true);
    await command("load", args);
  });
}

// ---- history ------------------------------------------------------------------------------------
let channelChart = null;
async function loadRuns() {
  try {
    const runs = await getJson("/api/runs");
    $("runs").tBodies[0].innerHTML = runs.map((r) =>
      `<tr data-run="${esc(r.name)}"><td>${esc((r.started_utc || r.modified_utc || "").replace("T", " ").slice(0, 19))}</td><td>${esc(r.record ?? "?")}</td><td>${esc(r.controller ?? "?")}</td>` +
      `<td>${fmt(r.mass_kg, 0)}</td><td>${esc(r.end_reason ?? (r.error || "in progress"))}</td><td>${esc((r.trips || []).map((t) => t.cause).join(", "))}</td></tr>`).join("");
    for (const tr of $("runs").tBodies[0].rows) tr.addEventListener("click", () => openRun(tr.dataset.run));
  } catch (err) { say(`runs: ${err.message}`, false); }
}

async function openRun(name) {
  for (const tr of $("runs").tBodies[0].rows) tr.classList.toggle("selected", tr.dataset.run === name);
  $("report-title").textContent = `${name}: computing the report…`;
  let r;
  try { r = await getJson(`/api/runs/${encodeURIComponent(name)}/report`); }
  catch (err) { $("report-title").textContent = `${name}: ${err.message}`; return; }
  $("report-title").textContent = `${r.record}, ${fmt(r.mass_kg, 0)} kg, ${r.controller}: NRMS ${fmt(r.metrics.nrms_time_pct, 2)} %`;
  $("report").dataset.run = name;
  const m = r.metrics;
  const rows = [["time-domain NRMS", `${fmt(m.nrms_time_pct, 3)} %`], ["frequency-domain error", `${Number(m.freq_error).toPrecision(4)} g²/Hz`],
    ["peak error", `${fmt(m.peak_error_pct, 2)} %`], ["convergence time", `${fmt(m.convergence_s, 2)} s`],
    ["peak displacement", `${fmt(1000 * m.peak_disp_m, 1)} mm`], ["peak valve command", `${fmt(m.peak_valve_cmd_v, 2)} V`],
    ["samples", `${m.samples} (${fmt(m.duration_s, 1)} s)`], ["ended", `${m.end_reason}${m.complete ? "" : " (file did not end cleanly)"}`]];
  $("report-metrics").tBodies[0].innerHTML = rows.map(([k, v]) => `<tr><td>${k}</td><td>${esc(v)}</td></tr>`).join("");
  $("report-trips").innerHTML = r.trips.length ? r.trips.map(tripItem).join("") : `<li class="none">none</li>`;
  $("report-figures").innerHTML = r.figures.map((f) => `<img alt="${esc(f)}" src="/api/runs/${encodeURIComponent(name)}/figure/${encodeURIComponent(f)}">`).join("");
  const sel = $("report-channel");
  sel.innerHTML = r.channels.map((c) => `<option>${esc(c)}</option>`).join("");
  sel.value = r.channels.includes("acc_m_s2") ? "acc_m_s2" : r.channels[0];
  sel.onchange = () => plotChannel(name, sel.value);
  plotChannel(name, sel.value);
}

async function plotChannel(name, channel) {
  const c = await getJson(`/api/runs/${encodeURIComponent(name)}/channel?name=${encodeURIComponent(channel)}`);
  const el = $("plot-channel");
  if (channelChart) channelChart.destroy();
  channelChart = new uPlot({
    title: `${c.description} (${channel})`, width: el.clientWidth || 800, height: 240,
    scales: {x: {time: false}, y: {range: ySafe}},
    axes: [{label: "time since the start of the recording [s]"}, {label: `[${c.unit}]`, size: 70}],
    series: [{label: "time [s]"}, {label: channel, stroke: "#1f77b4"}],
  }, [c.t_s, c.y], el);
  el.dataset.channel = channel;
  el.dataset.points = String(c.t_s.length);
}

// ---- extension pages -------------------------------------------------------------------------------
async function loadExtensions() {
  try {
    for (const ext of await getJson("/api/extensions")) {
      const s = document.createElement("script");
      s.src = `/static/${ext.script}`;
      document.body.appendChild(s);
    }
  } catch (err) { /* none */ }
}

makeCharts();
wireControls();
wireLoad();
connect();
loadExtensions();
requestAnimationFrame(frame);
