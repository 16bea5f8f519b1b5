// The live bench: readings over Server-Sent Events (30 Hz), actions over the REST API.
"use strict";

const API = "/api/v1";
const $ = (id) => document.getElementById(id);
const fmt = (v, d = 3) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));
const HISTORY = 300; // points on the force chart: 10 s at 30 Hz
const history = [];
let mech = null;
let calSession = null;
let experiment = null;

function token() { return $("token").value.trim(); }

async function call(method, path, body) {
  const headers = { "Content-Type": "application/json" };
  if (token()) headers.Authorization = `Bearer ${token()}`;
  const r = await fetch(API + path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let data = await r.json().catch(() => null);
  if (!r.ok) {
    const detail = data && data.detail;
    throw new Error(`${r.status}: ${typeof detail === "string" ? detail : JSON.stringify(detail)}`);
  }
  // 202: an average longer than about a second runs as a job; follow it to its result.
  while (r.status === 202 && data.state === "running") {
    await new Promise((ok) => setTimeout(ok, 250));
    data = await (await fetch(data.url)).json();
  }
  if (r.status === 202) {
    if (data.state === "failed") throw new Error(`${data.status}: ${data.error}`);
    return data.result;
  }
  return data;
}

// ---- live view --------------------------------------------------------------------------------
// An event comes every 1/30 s whatever happens; when the samples stop it carries the same reading
// marked stale, with the state. Values are shown struck through and grey when stale, grey when
// invalid; the state is a badge (red for FAULT), and a banner says what is wrong.
const VALUE_IDS = ["force-x", "force-y", "force-z", "force-magnitude", "torque", "tip", "tensions"];
const LINK_TIMEOUT_MS = 2000; // no event for this long: the service itself is gone
let lastSeq = null;
let lastEvent = 0;
let quality = "";

function setState(state, cls) {
  $("state").textContent = state;
  $("state").className = `state ${cls || state}`;
}

function setQuality(q) { // "", "invalid" or "stale"
  quality = q;
  VALUE_IDS.forEach((id) => { $(id).classList.toggle("stale", q === "stale"); $(id).classList.toggle("invalid", q === "invalid"); });
}

function banner(text) {
  $("banner").textContent = text || "";
  $("banner").hidden = !text;
}

function show(msg) {
  lastEvent = Date.now();
  const r = msg.reading, h = msg.health, fresh = msg.freshness;
  const state = fresh.operating_state;
  setState(state);
  $("rate").textContent = fmt(h.sample_rate_hz, 0);
  const c = h.counters;
  $("counters").innerHTML = ["samples", "frames", "bad_frames", "gaps", "invalid_estimates", "unusable_samples",
    "missing_frames", "bus_errors", "reconnects"].map((k) => `<tr><th>${k}</th><td>${c[k]}</td></tr>`).join("");
  if (!r) {
    $("valid").textContent = `no reading yet${h.fault ? `: ${h.fault}` : ""}`;
    $("valid").className = "invalid";
    setQuality("stale");
    banner(state === "FAULT" ? `FAULT: ${h.fault}` : "");
    return;
  }
  const f = r.force;
  $("force-x").textContent = fmt(f[0]);
  $("force-y").textContent = fmt(f[1]);
  $("force-z").textContent = fmt(f[2]);
  $("force-magnitude").textContent = fmt(Math.hypot(...f));
  $("torque").textContent = r.torque.map((v) => fmt(v, 4)).join(" ");
  $("tip").textContent = r.displacement.map((v) => fmt(v * 1e3, 3)).join(" ");
  if (fresh.stale) {
    $("valid").textContent = `STALE (${fmt(fresh.age_s, 1)} s)`; // the reason is in the banner
    $("valid").title = fresh.reason;
    $("valid").className = "stale-label";
    setQuality("stale");
    banner(`${state}${h.fault ? `: ${h.fault}` : ""}: the values shown are STALE (${fmt(fresh.age_s, 1)} s old)`);
  } else {
    $("valid").textContent = fresh.valid ? "valid" : `INVALID: ${fresh.reason}`;
    $("valid").title = "";
    $("valid").className = fresh.valid ? "" : "invalid";
    setQuality(fresh.valid ? "" : "invalid");
    banner("");
  }
  const max = Math.max(...r.tensions, 1);
  $("tensions").innerHTML = r.cables.map((c, i) =>
    `<div>${c} <span class="bar" style="width:${(120 * r.tensions[i]) / max}px"></span> ${fmt(r.tensions[i], 2)}</div>`).join("");
  if (r.seq !== lastSeq && !fresh.stale) { // the chart takes fresh readings once each
    lastSeq = r.seq;
    history.push(f.slice());
    if (history.length > HISTORY) history.shift();
  }
  drawChart();
  drawSketch(r);
}

// The stream itself gone (the service stopped, the network): say so rather than freeze.
setInterval(() => {
  if (lastEvent && Date.now() - lastEvent > LINK_TIMEOUT_MS) {
    setState("NO LINK", "FAULT");
    setQuality("stale");
    $("valid").textContent = `STALE (${fmt((Date.now() - lastEvent) / 1000, 1)} s)`;
    $("valid").className = "stale-label";
    banner("no data from the service: the values shown are STALE");
    drawChart();
  }
}, 500);

function drawChart() {
  const cv = $("force-chart"), g = cv.getContext("2d");
  g.clearRect(0, 0, cv.width, cv.height);
  const all = history.flat();
  const span = Math.max(1, ...all.map(Math.abs));
  const y = (v) => cv.height / 2 - (v / span) * (cv.height / 2 - 6);
  g.strokeStyle = "#ccc";
  g.beginPath(); g.moveTo(0, y(0)); g.lineTo(cv.width, y(0)); g.stroke();
  ["#d0453a", "#3a9d4a", "#3a63d0"].forEach((color, axis) => {
    g.strokeStyle = color;
    g.beginPath();
    history.forEach((f, i) => {
      const x = (i / (HISTORY - 1)) * cv.width;
      if (i === 0) g.moveTo(x, y(f[axis])); else g.lineTo(x, y(f[axis]));
    });
    g.stroke();
  });
  g.fillStyle = "#666";
  g.fillText(`±${fmt(span, 2)} N, last ${HISTORY / 30} s: x red, y green, z blue`, 6, 12);
  if (quality === "stale") {
    g.fillStyle = "#0003"; g.fillRect(0, 0, cv.width, cv.height);
    g.fillStyle = "#c0392b"; g.font = "bold 28px system-ui, sans-serif";
    g.fillText("STALE", cv.width / 2 - 45, cv.height / 2 + 10); g.font = "10px sans-serif";
  }
}

function rotate(q, v) { // quaternion xyzw applied to a 3-vector
  const [x, y, z, w] = q;
  const tx = 2 * (y * v[2] - z * v[1]), ty = 2 * (z * v[0] - x * v[2]), tz = 2 * (x * v[1] - y * v[0]);
  return [v[0] + w * tx + (y * tz - z * ty), v[1] + w * ty + (z * tx - x * tz), v[2] + w * tz + (x * ty - y * tx)];
}

function drawSketch(r) {
  if (!mech) return;
  const cv = $("sketch"), g = cv.getContext("2d");
  g.clearRect(0, 0, cv.width, cv.height);
  // A planar mechanism in its plane; a spatial one seen from the side (x right, z up).
  const view = (p) => (mech.planar ? [p[0], p[1]] : [p[0] + 0.35 * p[1], p[2]]);
  const pts = mech.fixed.concat(mech.mobile).map(view);
  const span = Math.max(...pts.flat().map(Math.abs), 1e-3) * 1.4;
  const s = (p) => { const [a, b] = view(p); return [cv.width / 2 + (a / span) * (cv.width / 2), cv.height / 2 - (b / span) * (cv.height / 2)]; };
  const tip = r.position;
  const pP = rotate(r.orientation, mech.point_p);
  const origin = [tip[0] - pP[0], tip[1] - pP[1], tip[2] - pP[2]];
  const anchors = mech.mobile.map((m) => { const v = rotate(r.orientation, m); return [origin[0] + v[0], origin[1] + v[1], origin[2] + v[2]]; });
  anchors.forEach((a, i) => {
    const heat = Math.min(1, r.tensions[i] / (2 * mech.preload_n[i]));
    g.strokeStyle = quality ? "#aaa" : `rgb(${Math.round(255 * heat)},60,${Math.round(255 * (1 - heat))})`;
    const [x0, y0] = s(a), [x1, y1] = s(mech.fixed[i]);
    g.beginPath(); g.moveTo(x0, y0); g.lineTo(x1, y1); g.stroke();
  });
  g.fillStyle = "#777";
  mech.fixed.forEach((p) => { const [x, y] = s(p); g.fillRect(x - 2, y - 2, 4, 4); });
  g.fillStyle = "#2a8a2a";
  anchors.forEach((p) => { const [x, y] = s(p); g.fillRect(x - 2, y - 2, 4, 4); });
  const [tx, ty] = s(tip);
  const arrow = r.force.map((v) => v * 2e-3); // 2 mm a newton, as in rerun
  const [ax, ay] = s([tip[0] + arrow[0], tip[1] + arrow[1], tip[2] + arrow[2]]);
  g.strokeStyle = "#e07800"; g.lineWidth = 2;
  g.beginPath(); g.moveTo(tx, ty); g.lineTo(ax, ay); g.stroke(); g.lineWidth = 1;
  g.fillStyle = "#e07800"; g.beginPath(); g.arc(tx, ty, 3, 0, 2 * Math.PI); g.fill();
}

// ---- tare -------------------------------------------------------------------------------------
$("tare").onclick = async () => {
  $("tare-result").textContent = "taring…";
  try {
    const t = await call("POST", "/tare", { samples: 500 });
    $("tare-result").textContent = `tared at ${t.taken_at} over ${t.samples} samples`;
  } catch (e) { $("tare-result").textContent = `tare refused: ${e.message}`; }
};

// ---- calibration wizard -----------------------------------------------------------------------
function calMessage(text) { $("cal-status").textContent = text; }
const calForce = () => ["cal-fx", "cal-fy", "cal-fz"].map((id) => parseFloat($(id).value));

$("cal-new").onclick = async () => {
  try { calSession = (await call("POST", "/calibration/sessions")).id; $("cal-points").innerHTML = ""; calMessage(`session ${calSession}`); }
  catch (e) { calMessage(e.message); }
};
$("cal-point").onclick = async () => {
  if (!calSession) return calMessage("start a session first");
  const force = calForce();
  const simulate = $("cal-sim").checked && mech.simulated;
  // The wizard hangs the load itself on the simulator and gives the bench back as it found it.
  const before = simulate ? (await call("GET", "/sim/load")).force : null;
  try {
    if (simulate) {
      await call("POST", "/sim/load", { force });
      await new Promise((ok) => setTimeout(ok, 300));
    }
    calMessage("averaging…");
    const p = await call("POST", `/calibration/sessions/${calSession}/points`, { applied_force: force, samples: 300 });
    $("cal-points").insertAdjacentHTML("beforeend",
      `<tr><td>${p.applied_force.map((v) => fmt(v, 2)).join(" ")}</td><td>${p.estimated_force.map((v) => fmt(v, 3)).join(" ")}</td></tr>`);
    calMessage(`${$("cal-points").rows.length} points`);
  } catch (e) { calMessage(`point refused: ${e.message}`); }
  finally {
    if (simulate) await call("POST", "/sim/load", { force: before }).catch((e) => calMessage(e.message));
  }
};
$("cal-fit").onclick = async () => {
  try {
    const fit = await call("POST", `/calibration/sessions/${calSession}/fit`);
    const loo = fit.residual_rms_n.map((v) => fmt(v, 4)).join(" ");
    $("cal-residuals").textContent = `${fit.kind}: leave-one-out residuals rms (N) ${loo}` +
      (fit.notes && fit.notes.length ? ` — ${fit.notes.join("; ")}` : "");
    calMessage("fitted");
  } catch (e) { calMessage(e.message); }
};
$("cal-apply").onclick = async () => {
  try { await call("POST", `/calibration/sessions/${calSession}/apply`); calMessage(`applied ${calSession}`); }
  catch (e) { calMessage(e.message); }
};
$("cal-rollback").onclick = async () => {
  try { const r = await call("POST", "/calibration/rollback"); calMessage(r.active ? `back to ${r.active.id}` : "no calibration active"); }
  catch (e) { calMessage(e.message); }
};

// ---- experiments ------------------------------------------------------------------------------
$("exp-start").onclick = async () => {
  try {
    experiment = (await call("POST", "/experiments", { protocol: $("exp-protocol").value })).id;
    $("exp-csv").hidden = true;
    pollExperiment();
  } catch (e) { $("exp-status").textContent = e.message; }
};
$("exp-confirm").onclick = async () => {
  const run = await call("GET", `/experiments/${experiment}`);
  try { await call("POST", `/experiments/${experiment}/steps/${run.waiting_for_step}/confirm`, {}); }
  catch (e) { $("exp-status").textContent = e.message; }
};

$("exp-cancel").onclick = async () => {
  try { await call("POST", `/experiments/${experiment}/cancel`); }
  catch (e) { $("exp-status").textContent = e.message; }
};

async function pollExperiment() {
  const run = await call("GET", `/experiments/${experiment}`);
  $("exp-status").textContent = `${run.protocol}: ${run.state} ${run.rows.length}/${run.steps}` +
    (run.waiting_for_step !== null ? ` — hang step ${run.waiting_for_step + 1}'s weight, then confirm` : "") +
    (run.error ? ` — ${run.error}` : "");
  $("exp-confirm").disabled = run.waiting_for_step === null;
  $("exp-cancel").disabled = !["ready", "running"].includes(run.state);
  $("exp-table").innerHTML = "<tr><th>step</th><th>MF N</th><th>CF N</th><th>err %</th><th>CD mm</th></tr>" +
    run.rows.map((r) => `<tr><td>${r.step}</td><td>${fmt(r.mf_magnitude_n, 2)}</td><td>${fmt(r.cf_magnitude_n, 3)}</td>` +
      `<td>${fmt(r.force_error_pct, 3)}</td><td>${fmt(Math.hypot(...r.cd_m) * 1e3, 3)}</td></tr>`).join("");
  drawExperiment(run.rows);
  if (run.rows.length && !["ready", "running"].includes(run.state)) {
    $("exp-csv").href = `${API}/experiments/${experiment}/table.csv`;
    $("exp-csv").hidden = false;
  }
  if (["ready", "running"].includes(run.state)) {
    setTimeout(pollExperiment, 500);
  }
}

function drawExperiment(rows) {
  const cv = $("exp-plot"), g = cv.getContext("2d");
  g.clearRect(0, 0, cv.width, cv.height);
  if (!rows.length) return;
  const max = Math.max(...rows.map((r) => Math.max(r.mf_magnitude_n, r.cf_magnitude_n))) * 1.1;
  const p = (mf, cf) => [20 + (mf / max) * (cv.width - 30), cv.height - 20 - (cf / max) * (cv.height - 30)];
  g.strokeStyle = "#aaa"; g.beginPath(); g.moveTo(...p(0, 0)); g.lineTo(...p(max, max)); g.stroke();
  g.fillStyle = "#3a63d0";
  rows.forEach((r) => { const [x, y] = p(r.mf_magnitude_n, r.cf_magnitude_n); g.beginPath(); g.arc(x, y, 3, 0, 2 * Math.PI); g.fill(); });
  g.fillStyle = "#666"; g.fillText("CF against MF (N); the line is CF = MF", 24, 12);
}

// ---- start ------------------------------------------------------------------------------------
async function start() {
  mech = await call("GET", "/mechanism");
  $("mechanism").textContent = `${mech.name} (${mech.model}, ${mech.planar ? "planar" : "spatial"})`;
  $("exp-protocol").innerHTML = mech.protocols.map((p) => `<option>${p}</option>`).join("");
  $("cal-sim-label").hidden = !mech.simulated;
  const events = new EventSource(`${API}/stream?hz=30`);
  events.onmessage = (e) => show(JSON.parse(e.data));
}
start();
