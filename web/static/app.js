// The live bench: readings over Server-Sent Events (30 Hz), actions over the REST API.
// Every event carries the latest reading with its freshness and the service's health, so the
// state (ENABLED, FAULT, stale) is rendered from each event as it comes; a timer says NO LINK
// when the events themselves stop.
"use strict";

import { ExperimentPlot, TimeChart, clock } from "./charts.js";
import { MechanismView, SCALE_GRADIENT, scaleHalfRange, scalePosition, tensionColour } from "./sketch.js";

const API = "/api/v1";
const STREAM_HZ = 30; // events a second: a state change shows within one event (33 ms) of the service's
const DRAW_HZ = 15; // numbers, charts and views redrawn at most this often (the state: at every event)
const LINK_TIMEOUT_MS = 1000; // no event for this long (30 missed): the service or the network is gone
const FIRST_EVENT_MS = 2000; // a stream opened that brings no event within this: NO LINK
const RETRY_MS = [1000, 10000]; // a stream refused or closed is opened again after 1 s, doubling to 10 s
const $ = (id) => document.getElementById(id);
// Fixed decimals, with no "-0.000": a negative zero (or a value that rounds to zero) is written "0.000".
const fmt = (v, d = 3) => {
  if (v === null || v === undefined || !Number.isFinite(Number(v))) return "–";
  const t = Number(v).toFixed(d);
  return /^-0(\.0*)?$/.test(t) ? t.slice(1) : t;
};
const norm = (v) => (v && v.every(Number.isFinite) ? Math.hypot(...v) : null);
const scaled = (v, k) => (v || [null, null, null]).map((x) => (Number.isFinite(x) ? x * k : null));
// Writes that leave the page alone when nothing changed: no repaint for an unchanged value.
const put = (el, text) => { if (el.textContent !== text) el.textContent = text; };
const setAttr = (el, name, value) => { if (el.getAttribute(name) !== value) el.setAttribute(name, value); };

const live = {
  mech: null,
  charts: null,
  views: [],
  windowS: 10,
  lastSeq: null,
  lastEventAt: 0, // performance.now() of the last event
  eventTimes: [], // of the last second's events, for the stream's rate
  clockOffsetS: 0, // the service's wall clock minus this page's
  last: null, // the last event
  quality: { kind: "", reason: "" },
  halfRange: null, // the tension colour scale's half-width, N
  pending: false, // an event came whose numbers are not shown yet
  dirty: false, // the charts and views are to be drawn again
  drawnAt: 0, // requestAnimationFrame's time of the last drawing
};
// What the browser tests read: how often the page asks for events, how many came, how many it rendered.
// firstFaultEventAt: performance.now() when the first event saying FAULT arrived (the tests reset it to null).
window.miriDashboard = { streamHz: STREAM_HZ, events: 0, stateRenders: 0, firstFaultEventAt: null, streamsOpened: 0 };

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

const localTime = (iso) => (iso ? clock(new Date(iso).getTime() / 1000) : "–");

// ---- state, validity, staleness: from every event ------------------------------------------------
const ESTIMATED = ["force-x", "force-y", "force-z", "force-magnitude", "sigma-x", "sigma-y", "sigma-z", "torque", "tip"];

function setState(text, cls) {
  put($("state"), text);
  setAttr($("state"), "class", `state ${cls || text}`);
}

function banner(text) {
  put($("banner"), text || "");
  if ($("banner").hidden !== !text) $("banner").hidden = !text;
}

const unprefixed = (reason) => reason.replace(/^stale: /, ""); // the REST reason of a stale reading says so first

// "" (valid), "invalid" or "stale", with the reason; a stale reading is also invalid, stale wins.
function qualityOf(fresh) {
  if (fresh.stale) return { kind: "stale", reason: fresh.reason || `${fresh.operating_state}: no fresh sample` };
  if (!fresh.valid) return { kind: "invalid", reason: fresh.reason || "the estimate is not valid" };
  return { kind: "", reason: "" };
}

function markValues(ids, q) {
  ids.forEach((id) => {
    const el = $(id);
    el.classList.toggle("stale", q.kind === "stale");
    el.classList.toggle("invalid", q.kind === "invalid");
    setAttr(el, "title", q.reason);
  });
}

function renderState(fresh, health, hasReading) {
  document.body.classList.remove("nolink");
  const none = { kind: "stale", reason: `no reading yet${health.fault ? `: ${health.fault}` : ""}` };
  const q = hasReading ? qualityOf(fresh) : none;
  live.quality = q;
  setState(fresh.operating_state);
  const age = fmt(fresh.age_s, 1);
  const label = $("valid");
  if (!hasReading) {
    put(label, q.reason);
    setAttr(label, "class", "invalid");
  } else if (q.kind === "stale") {
    put(label, `STALE (${age} s)`);
    setAttr(label, "class", "stale-label");
  } else {
    put(label, q.kind ? `INVALID: ${q.reason}` : "valid");
    setAttr(label, "class", q.kind ? "invalid" : "valid-label");
  }
  setAttr(label, "title", q.reason);
  markValues(ESTIMATED, q);
  $("tensions").classList.toggle("stale", q.kind === "stale");
  const fault = health.fault ? `: ${health.fault}` : "";
  banner(q.kind === "stale" ? `${fresh.operating_state}${fault}: the values shown are STALE (${age} s old)` :
    (fresh.operating_state === "FAULT" ? `FAULT${fault}` : ""));
  window.miriDashboard.stateRenders++;
}

function renderQualityLine(r, fresh) {
  const q = live.quality, el = $("quality");
  setAttr(el, "class", `quality q-${q.kind || "valid"}`);
  if (q.kind === "stale") {
    put(el, `STALE: ${unprefixed(q.reason)}. Last reading #${r.seq} at ${clock(r.t)}, ${fmt(fresh.age_s, 1)} s ago.`);
  } else if (q.kind === "invalid") {
    put(el, `INVALID: ${q.reason}. The numbers are the estimator's, greyed: not a measurement.`);
  } else {
    put(el, `valid · reading #${r.seq} at ${clock(r.t)}, ${fmt(fresh.age_s * 1e3, 0)} ms old`);
  }
}

// ---- the reading's values ------------------------------------------------------------------------
// A planar mechanism has no force along z, no torque about x or y and no tip motion along z: "–" there.
const PLANAR_NONE = { force: [2], sigma: [2], torque: [0, 1], tip: [2] };
function setRow(prefix, v, decimals) {
  const none = (live.mech && live.mech.planar && PLANAR_NONE[prefix]) || [];
  v = [0, 1, 2].map((i) => (none.includes(i) ? null : v[i]));
  ["x", "y", "z"].forEach((a, i) => put($(`${prefix}-${a}`), fmt(v[i], decimals)));
  const m = $(`${prefix}-magnitude`);
  if (m) put(m, fmt(Math.hypot(...v.filter(Number.isFinite)), decimals));
}

function renderReading(r, fresh) {
  renderGravity(r.gravity);
  setRow("force", r.force, 3);
  setRow("sigma", r.sigma_force || [], 4);
  setRow("torque", scaled(r.torque, 1e3), 3);
  setRow("tip", scaled(r.displacement, 1e3), 4);
  renderQualityLine(r, fresh);
  renderTensions(r);
}

// Cables the reason names (a slack cable, a sensor that disagrees); every cable when the sample was unusable.
function suspectCables(reason, names) {
  if (!reason) return new Set();
  if (/unusable/.test(reason)) return new Set(names);
  return new Set(names.filter((n) => new RegExp(`\\b${n}\\b`).test(reason)));
}

function buildTensionRows(mech) {
  $("tensions").innerHTML = mech.cables.map((c, i) => `<tr id="cable-${i}">
    <th scope="row"><span class="swatch" style="background: ${CABLE_COLOURS[i % CABLE_COLOURS.length]}"></span>${i + 1} ${c}</th>
    <td class="t">–</td><td class="d">–</td>
    <td class="barcol"><div class="dbar"><span></span></div></td><td class="e ecol">–</td><td class="z">–</td></tr>`).join("");
}

function renderTensions(r) {
  const mech = live.mech, R = live.halfRange || 1;
  const suspect = live.quality.kind === "invalid" ? suspectCables(live.quality.reason, mech.cables) : new Set();
  mech.cables.forEach((c, i) => {
    const row = $(`cable-${i}`), t = r.tensions[i], p = mech.preload_n[i], d = t - p, ds = fmt(d, 3);
    put(row.querySelector(".t"), fmt(t, 3));
    put(row.querySelector(".d"), `${ds.startsWith("-") || ds === "–" ? "" : "+"}${ds}`);
    put(row.querySelector(".e"), fmt((r.elongations || [])[i] * 1e6, 0));
    // The swatch is the cable's series colour (as in the chart's legend); the bar shows the tension
    // on the colour scale: left from the preload down to slack, right up to the preload + R.
    const colour = tensionColour(t, p, R), pos = scalePosition(t, p, R), frac = Math.abs(pos) * 50;
    const bar = row.querySelector(".dbar span");
    Object.assign(bar.style, { width: `${frac}%`, left: pos >= 0 ? "50%" : `${50 - frac}%`, background: colour });
    row.classList.toggle("slack", t <= 0);
    row.classList.toggle("invalid", suspect.has(c));
    setAttr(row, "title", suspect.has(c) ? live.quality.reason : (t <= 0 ? "slack" : ""));
  });
}

// Two counters a row, each by its name in the REST health; a problem counted is amber.
function renderCounters(counters) {
  const body = $("counters");
  const keys = Object.keys(counters).filter((k) => typeof counters[k] === "number");
  if (body.dataset.keys !== keys.join()) {
    body.dataset.keys = keys.join();
    const pairs = [];
    for (let i = 0; i < keys.length; i += 2) pairs.push(keys.slice(i, i + 2));
    const cell = (k) => `<th scope="row" data-counter="${k}">${k.replaceAll("_", "_<wbr>")}</th><td>0</td>`;
    body.innerHTML = pairs.map((p) => `<tr>${p.map(cell).join("")}</tr>`).join("");
  }
  body.querySelectorAll("th[data-counter]").forEach((th) => {
    const k = th.dataset.counter, td = th.nextElementSibling;
    const problem = !["samples", "frames"].includes(k) && counters[k] > 0;
    put(td, String(counters[k]));
    th.classList.toggle("warn", problem);
    td.classList.toggle("warn", problem);
  });
}

// ---- the event stream ----------------------------------------------------------------------------
let reloading = false;
function onEvent(msg, now = performance.now()) {
  // Another mechanism behind the same address (the service restarted with another): this page is
  // built for the old one; build it again.
  const name = msg.health && msg.health.mechanism;
  if (name && live.mech && name !== live.mech.name) {
    if (!reloading) {
      reloading = true;
      banner(`the service now runs ${name}, not ${live.mech.name}: reloading the page`);
      location.reload();
    }
    return;
  }
  if (link.recheck && !name) { // back after a lost link, from a service whose events do not name it: ask
    link.recheck = false;
    call("GET", "/mechanism").then((m) => {
      if (m.name === live.mech.name || reloading) return;
      reloading = true;
      location.reload();
    })
      .catch(() => { link.recheck = true; });
  }
  if (msg.freshness && msg.freshness.operating_state === "FAULT" && window.miriDashboard.firstFaultEventAt === null) {
    window.miriDashboard.firstFaultEventAt = now;
  }
  live.lastEventAt = now;
  live.eventTimes.push(now);
  live.last = msg;
  window.miriDashboard.events++;
  const r = msg.reading, fresh = msg.freshness, before = live.quality.kind;
  renderState(fresh, msg.health, Boolean(r)); // the state and validity from every event, at once
  if (r) {
    live.clockOffsetS = r.t + (r.age_s || 0) - Date.now() / 1000;
    record(r, fresh);
  }
  [live.pending, live.dirty] = [true, true]; // the numbers and drawings at the next frame...
  if (live.quality.kind !== before && live.mech) renderLatest(); // ...but with a change of validity, at once
}

// The last event's numbers: a display refreshed DRAW_HZ times a second, as an instrument's is.
function renderLatest() {
  const { reading: r, freshness: fresh, health: h } = live.last;
  put($("rate"), fmt(h.sample_rate_hz, 0));
  renderCounters(h.counters);
  if (r) renderReading(r, fresh);
}

function record(r, fresh) {
  if (r.seq === live.lastSeq || fresh.stale) return; // the charts take fresh readings once each
  live.lastSeq = r.seq;
  const c = live.charts;
  c.force.push(r.t, [...r.force, norm(r.force)], fresh.valid);
  c.torque.push(r.t, scaled(r.torque, 1e3), fresh.valid);
  c.tip.push(r.t, scaled(r.displacement, 1e3), fresh.valid);
  c.tensions.push(r.t, r.tensions, true); // measured, whatever the estimate
}

const serviceNow = () => Date.now() / 1000 + live.clockOffsetS;
// How old the values shown are: the last event's age of its reading, and the time since that event.
const staleAge = () => ((live.last && live.last.freshness.age_s) || 0) + (performance.now() - live.lastEventAt) / 1000;

// The stream gone: the state says so rather than freezing on the last event.
function noLink(why) {
  link.recheck = true; // the service may come back another: its mechanism is checked at the next event
  const since = (performance.now() - live.lastEventAt) / 1000, age = staleAge();
  live.quality = { kind: "stale", reason: live.lastEventAt ? `no event from the service for ${fmt(since, 1)} s (${why})` :
    `no event from the service yet (${why})` };
  document.body.classList.add("nolink");
  setState("NO LINK", "FAULT");
  markValues(ESTIMATED, live.quality);
  $("tensions").classList.add("stale");
  put($("valid"), live.lastEventAt ? `STALE (${fmt(age, 1)} s)` : "no reading yet");
  setAttr($("valid"), "class", "stale-label");
  setAttr($("quality"), "class", "quality q-stale");
  put($("quality"), `STALE: ${live.quality.reason}; the values are the last ones received.`);
  banner(`NO LINK: ${live.quality.reason}: the values shown are STALE`);
  live.dirty = true;
}

// The event stream: one EventSource at a time. A stream the service refuses (503 with 32 streams
// open, any non-200) or closes is closed for good by the browser: it is opened again after a
// backoff (1 s, doubling to 10 s). A hidden tab closes its stream and opens a new one when shown.
const link = { es: null, openedAt: 0, gotEvent: false, retry: null, backoffMs: RETRY_MS[0], why: "", paused: false };

function watchLink() {
  const now = performance.now();
  while (live.eventTimes.length && now - live.eventTimes[0] > 1000) live.eventTimes.shift();
  if (link.paused) {
    put($("link"), "paused (tab hidden)");
    return;
  }
  if (!link.es) { // refused or closed: waiting to open it again
    put($("link"), "none: retrying");
    noLink(link.why);
    return;
  }
  const since = link.gotEvent ? now - live.lastEventAt : null;
  put($("link"), since === null ? "connecting…" : `${live.eventTimes.length}/s, ${fmt(since, 0)} ms ago`);
  if (since === null && now - link.openedAt > FIRST_EVENT_MS) noLink(`no first event within ${FIRST_EVENT_MS / 1000} s of opening the stream`);
  else if (since !== null && since > LINK_TIMEOUT_MS) noLink("the stream stopped");
}

// Why the browser closed the stream: EventSource does not say, a plain request does (aborted at once if it is 200).
async function refusal(url) {
  const stop = new AbortController();
  try {
    const r = await fetch(url, { signal: stop.signal });
    if (r.ok) return "the stream closed";
    const body = await r.json().catch(() => null);
    return `the service refused the stream: ${r.status}${body && typeof body.detail === "string" ? ` ${body.detail}` : ""}`;
  } catch (e) { return "the service does not answer"; }
  finally { stop.abort(); }
}

function disconnect() {
  clearTimeout(link.retry);
  link.retry = null;
  if (link.es) link.es.close();
  link.es = null;
}

function connect() {
  disconnect();
  const url = `${API}/stream?hz=${STREAM_HZ}`;
  const events = new EventSource(url);
  window.miriDashboard.streamsOpened++;
  Object.assign(link, { es: events, openedAt: performance.now(), gotEvent: false });
  events.onmessage = (e) => {
    const now = performance.now();
    if (events !== link.es) return;
    [link.gotEvent, link.backoffMs] = [true, RETRY_MS[0]];
    onEvent(JSON.parse(e.data), now);
  };
  events.onerror = () => {
    if (events !== link.es) return;
    if (events.readyState === EventSource.CLOSED) { // for good: open another after the backoff
      const wait = link.backoffMs;
      link.backoffMs = Math.min(RETRY_MS[1], 2 * wait);
      link.es = null;
      events.close();
      link.why = `the stream was refused or closed; trying again in ${wait / 1000} s`;
      noLink(link.why);
      link.retry = setTimeout(connect, wait);
      refusal(url).then((why) => {
        if (link.es || link.paused) return;
        link.why = `${why}; trying again in ${wait / 1000} s`;
        noLink(link.why);
      });
    } else if (link.gotEvent) {
      // Dropped (the service killed, the network): at once, not after the timeout; the browser
      // reconnects by itself and the next event puts the state back.
      noLink("the connection dropped");
    }
  };
}

document.addEventListener("visibilitychange", () => {
  if (!live.mech) return;
  if (document.hidden) {
    link.paused = true;
    disconnect();
    put($("link"), "paused (tab hidden)");
    banner("paused (tab hidden): no events while the tab is hidden");
  } else {
    link.paused = false;
    link.backoffMs = RETRY_MS[0];
    banner("");
    connect();
  }
});

// ---- numbers and drawings, DRAW_HZ times a second at most ---------------------------------------
function frame(now) {
  requestAnimationFrame(frame);
  if (!live.dirty || !live.mech || now - live.drawnAt < 1000 / DRAW_HZ - 4) return;
  [live.dirty, live.drawnAt] = [false, now];
  if (live.pending) renderLatest();
  live.pending = false;
  const end = serviceNow(), q = live.quality;
  const state = $("state").textContent;
  const staleText = q.kind === "stale" ? `STALE: no fresh reading for ${fmt(staleAge(), 1)} s (${state})` : "";
  Object.values(live.charts).forEach((c) => { c.render(end, live.windowS); c.setStale(staleText); });
  updateColourScale();
  const r = live.last && live.last.reading;
  if (r) {
    const colour = (i) => tensionColour(r.tensions[i], live.mech.preload_n[i], live.halfRange);
    live.views.forEach((v) => v.draw(r, q.kind, colour));
  }
}

// The scale runs from 0 N (slack) to the preload (blue to grey) and from the preload to the preload + R
// (grey to red); R holds the largest tension above preload in the window shown.
function updateColourScale() {
  const { mech, charts } = live, chart = charts.tensions, from = serviceNow() - live.windowS;
  let worst = 0;
  chart.t.forEach((t, k) => {
    if (t >= from) chart.ys.forEach((y, i) => { if (Number.isFinite(y[k])) worst = Math.max(worst, y[k] - mech.preload_n[i]); });
  });
  const R = scaleHalfRange(worst);
  if (R === live.halfRange) return;
  live.halfRange = R;
  const same = mech.preload_n.every((p) => p === mech.preload_n[0]), p = same ? mech.preload_n[0] : 0;
  const d = R < 1 ? 2 : 1;
  $("scale-title").textContent = same ? `tension (N): blue slack to the ${fmt(p, 1)} N preload (grey), red above` :
    "tension (N): blue slack (0) to each cable's preload (grey), red up to preload + R";
  const ticks = same ? [[0, 0], [25, p / 2], [50, p], [75, p + R / 2], [100, p + R]].map(([at, v]) => [at, fmt(Math.max(0, v), d)]) :
    [[0, "0"], [50, "preload"], [100, `+${fmt(R, d)}`]];
  $("scale-ticks").innerHTML = ticks.map(([at, v]) => `<span style="left: ${at}%">${v}</span>`).join("");
}

// ---- tare ----------------------------------------------------------------------------------------
function showZero(t) {
  live.mech.cables.forEach((c, i) => {
    const k = t.cables.indexOf(c);
    $(`cable-${i}`).querySelector(".z").textContent = k < 0 ? "–" : fmt(t.offsets_m[k] * 1e3, 4);
  });
}

function describeTare(t) {
  const spread = Math.max(...t.spread_m) * 1e6;
  const warn = t.warnings && t.warnings.length ? ` — ${t.warnings.join("; ")}` : "";
  return `tared at ${localTime(t.taken_at)} over ${t.samples} samples (spread ≤ ${fmt(spread, 1)} µm); ` +
    `the zero per cable is in the cable table${warn}`;
}

$("tare").onclick = async () => {
  $("tare-result").textContent = "taring…";
  try {
    const t = await call("POST", "/tare", { samples: 500 });
    $("tare-result").textContent = describeTare(t);
    showZero(t);
  } catch (e) { $("tare-result").textContent = `tare refused: ${e.message}`; }
};

async function loadTare() {
  const t = await call("GET", "/tare");
  showZero(t);
  $("tare-result").textContent = t.source === "model" ? "zero: the model's (no tare taken yet)" :
    `zero in use taken at ${localTime(t.taken_at)} over ${t.samples} samples`;
}

// ---- calibration wizard --------------------------------------------------------------------------
let calSession = null;
function calMessage(text) { $("cal-status").textContent = text; }
const calForce = () => (live.mech.planar ? ["cal-fx", "cal-fy"] : ["cal-fx", "cal-fy", "cal-fz"]).map((id) => parseFloat($(id).value));
const calBody = () => $("cal-points").tBodies[0];

const calAxes = (v) => (live.mech.planar ? v.slice(0, 2) : v); // a planar mechanism's table has no z columns
function calRow(p, n) {
  const applied = calAxes(p.applied_force), estimated = calAxes(p.estimated_force);
  const err = Math.hypot(...estimated.map((v, i) => v - applied[i]));
  return `<tr><td>${n}</td>${applied.map((v) => `<td>${fmt(v, 2)}</td>`).join("")}` +
    `${estimated.map((v) => `<td>${fmt(v, 3)}</td>`).join("")}<td>${fmt(err, 3)}</td>` +
    `<td>${fmt(Math.max(...p.spread_force), 4)}</td><td>${p.samples}</td></tr>`;
}

function residualTable(fit) {
  const row = (name, v, d = 4) => (v ? `<tr><th scope="row">${name}</th>${calAxes(v).map((x) => `<td>${fmt(x, d)}</td>`).join("")}</tr>` : "");
  return `<table class="residuals"><thead><tr><th scope="col">residual (N)</th><th scope="col">x</th><th scope="col">y</th>` +
    `${live.mech.planar ? "" : '<th scope="col">z</th>'}</tr></thead><tbody>${row("leave-one-out rms", fit.residual_rms_n)}` +
    `${row("leave-one-out max", fit.residual_max_n)}${row("in-sample rms", fit.fit_residual_rms_n)}</tbody></table>`;
}

$("cal-new").onclick = async () => {
  try {
    calSession = (await call("POST", "/calibration/sessions")).id;
    calBody().innerHTML = "";
    $("cal-residuals").innerHTML = "";
    calMessage(`session ${calSession}`);
  } catch (e) { calMessage(e.message); }
};
$("cal-point").onclick = async () => {
  if (!calSession) return calMessage("start a session first");
  const force = calForce();
  const simulate = $("cal-sim").checked && live.mech.simulated;
  // The wizard hangs the load itself on the simulator and gives the bench back as it found it.
  const before = simulate ? (await call("GET", "/sim/load")).force : null;
  try {
    if (simulate) {
      await call("POST", "/sim/load", { force });
      await new Promise((ok) => setTimeout(ok, 300));
    }
    calMessage("averaging…");
    const p = await call("POST", `/calibration/sessions/${calSession}/points`, { applied_force: force, samples: 300 });
    calBody().insertAdjacentHTML("beforeend", calRow(p, calBody().rows.length + 1));
    calMessage(`${calBody().rows.length} points`);
  } catch (e) { calMessage(`point refused: ${e.message}`); }
  finally {
    if (simulate) await call("POST", "/sim/load", { force: before }).catch((e) => calMessage(e.message));
  }
};
$("cal-fit").onclick = async () => {
  if (!calSession) return calMessage("start a session first");
  try {
    const fit = await call("POST", `/calibration/sessions/${calSession}/fit`);
    const loo = calAxes(fit.residual_rms_n).map((v) => fmt(v, 4)).join(" ");
    const notes = fit.notes && fit.notes.length ? ` — ${fit.notes.join("; ")}` : "";
    const cond = fit.condition ? `, condition ${fmt(fit.condition, 1)}` : "";
    $("cal-residuals").innerHTML = `<p>${fit.kind}: leave-one-out residuals rms (N) ${loo}${cond}${notes}</p>${residualTable(fit)}`;
    calMessage("fitted");
  } catch (e) { calMessage(e.message); }
};
$("cal-apply").onclick = async () => {
  if (!calSession) return calMessage("start a session first");
  try { await call("POST", `/calibration/sessions/${calSession}/apply`); calMessage(`applied ${calSession}`); }
  catch (e) { calMessage(e.message); }
};
$("cal-rollback").onclick = async () => {
  try { const r = await call("POST", "/calibration/rollback"); calMessage(r.active ? `back to ${r.active.id}` : "no calibration active"); }
  catch (e) { calMessage(e.message); }
};

async function loadCalibration() {
  const { active } = await call("GET", "/calibration");
  calMessage(active ? `in use: ${active.id} (${active.fit ? active.fit.kind : "?"}, since ${localTime(active.applied_at)})` :
    "no calibration active");
}

// ---- the motors (a mechanism with motors only) -----------------------------------------------------
const act = { status: null };
const ACTUATION_MS = 500;
async function loadActuation() {
  let d;
  try { d = await call("GET", "/actuation"); }
  catch (e) {
    put($("act-status"), `motors: not known just now (${e.message})`);
    return setTimeout(loadActuation, ACTUATION_MS);
  }
  act.status = d;
  $("motors-card").hidden = false;
  put($("act-state"), d.state + (d.fault ? ` (${d.fault})` : ""));
  put($("act-homed"), d.is_homed ? "homed" : "not homed");
  put($("act-busy"), d.is_busy ? "busy" : "idle");
  put($("act-mode"), d.mode);
  put($("act-goal"), d.setpoint_cp ? d.setpoint_cp.position.map((v) => fmt(v * 1e3, 3)).join(", ") : "–");
  put($("act-drives"), `drives: ${d.drives}; tensions kept within ${d.tension_range_n.join("–")} N; watchdog ${d.watchdog_s} s`);
  const m = d.motors, names = (live.mech && live.mech.cables) || m.position.map((_, i) => `${i + 1}`);
  $("motors-table").tBodies[0].innerHTML = m.position.map((p, i) => `<tr><th scope="row">${names[i]}</th>` +
    `<td>${fmt(p, 4)}</td><td>${fmt(d.setpoint_js.position[i], 4)}</td><td>${fmt(m.velocity[i], 3)}</td>` +
    `<td>${fmt(m.effort[i] * 1e3, 1)}</td></tr>`).join("");
  setTimeout(loadActuation, ACTUATION_MS);
}
async function actuate(command, body, said) {
  try {
    await call("POST", `/actuation/${command}`, body);
    put($("act-status"), said);
  } catch (e) { put($("act-status"), `${command} refused: ${e.message}`); }
}
for (const what of ["enable", "home", "pause", "resume", "disable"]) {
  $(`act-${what}`).onclick = () => actuate("state_command", { command: what }, `${what}: sent`);
}
$("move-go").onclick = async () => {
  // A decimal comma is read as a point: "0,5" is half a millimetre, not nothing.
  const d = ["x", "y", "z"].map((a) => Number($(`move-${a}`).value.trim().replace(",", ".")));
  if (!d.every(Number.isFinite)) return put($("act-status"), "give x, y and z in mm (0 for none)");
  let s;
  try { s = await call("GET", "/actuation"); } catch (e) { return put($("act-status"), `motors: ${e.message}`); }
  if (s.is_busy) return put($("act-status"), "a move is under way: wait for it to end (or Pause)");
  // From P's goal (A's orientation kept), else from P as read, A upright.
  const r = live.last && live.last.reading;
  const from = s.setpoint_cp ? s.setpoint_cp : r && r.valid ? { position: r.position, orientation: [0, 0, 0, 1] } : null;
  if (!from) return put($("act-status"), "P's position is not known yet: enable, home, and wait for a valid reading");
  const goal = from.position.map((v, i) => v + d[i] * 1e-3);
  actuate("move_cp", { position: goal, orientation: from.orientation },
    `move_cp to ${goal.map((v) => fmt(v * 1e3, 3)).join(", ")} mm: sent`);
};

// ---- gravity and A's mass ------------------------------------------------------------------------
const grav = { tare: null, session: null };
const angleDeg = (a, b) => {
  const c = a.reduce((s, v, i) => s + v * b[i], 0) / (Math.hypot(...a) * Math.hypot(...b) || 1);
  return (Math.acos(Math.min(1, Math.max(-1, c))) * 180) / Math.PI;
};
function renderGravity(g) {
  const ok = g && g.every(Number.isFinite);
  ["x", "y", "z"].forEach((a, i) => put($(`grav-${a}`), ok ? fmt(g[i], 3) : "–"));
  put($("grav-turned"), ok && grav.tare ? fmt(angleDeg(g, grav.tare), 1) : "–");
}
async function loadGravity() {
  const d = await call("GET", "/gravity");
  grav.tare = d.tare_gravity;
  const how = d.source === "arm" ? `the arm's pose on ${d.details.key}` : d.source === "driver" ? "the simulator (or the recording)" : "a fixed gravity";
  put($("grav-source"), `${how}${d.origin === "set" ? ", tilted by hand" : ""}`);
}
// B turned about x, then about y (both the world's axes): q = qy qx, as x y z w.
function tiltQuaternion(xDeg, yDeg) {
  const hx = (xDeg * Math.PI) / 360, hy = (yDeg * Math.PI) / 360;
  const [sx, cx, sy, cy] = [Math.sin(hx), Math.cos(hx), Math.sin(hy), Math.cos(hy)];
  return [cy * sx, sy * cx, -sy * sx, cy * cx];
}
$("tilt-set").onclick = async () => {
  const x = parseFloat($("tilt-x").value), y = parseFloat($("tilt-y").value);
  if (!Number.isFinite(x) || !Number.isFinite(y)) return put($("tilt-status"), "give both angles in degrees");
  try {
    const d = await call("PUT", "/gravity", { rotation: tiltQuaternion(x, y) });
    put($("tilt-status"), `tilted: gravity in B ${d.gravity.map((v) => fmt(v, 3)).join(", ")} m/s²`);
    await loadGravity();
  } catch (e) { put($("tilt-status"), `not tilted: ${e.message}`); }
};
$("tilt-reset").onclick = async () => {
  try { await call("DELETE", "/gravity"); put($("tilt-status"), "upright: the mechanism file's gravity"); await loadGravity(); }
  catch (e) { put($("tilt-status"), e.message); }
};
function massMessage(text) { put($("mass-status"), text); }
const massBody = () => $("mass-points").tBodies[0];
$("mass-new").onclick = async () => {
  try {
    grav.session = (await call("POST", "/calibration/sessions", { kind: "mass" })).id;
    massBody().innerHTML = "";
    $("mass-result").innerHTML = "";
    massMessage(`mass session ${grav.session}: turn the base, nothing hung, add a point at each pose`);
  } catch (e) { massMessage(e.message); }
};
$("mass-point").onclick = async () => {
  if (!grav.session) return massMessage("start a mass session first");
  try {
    massMessage("averaging…");
    const p = await call("POST", `/calibration/sessions/${grav.session}/points`, { samples: 1000 });
    massBody().insertAdjacentHTML("beforeend", `<tr><td>${massBody().rows.length + 1}</td>` +
      `${p.gravity.map((v) => `<td>${fmt(v, 3)}</td>`).join("")}<td>${p.samples}</td></tr>`);
    massMessage(`${massBody().rows.length} poses${massBody().rows.length < 3 ? ": at least 3 to fit" : ""}`);
  } catch (e) { massMessage(`point refused: ${e.message}`); }
};
$("mass-fit").onclick = async () => {
  if (!grav.session) return massMessage("start a mass session first");
  try {
    const f = await call("POST", `/calibration/sessions/${grav.session}/fit`);
    const com = f.com_mm.map((v, i) => `${fmt(v, 3)} ± ${fmt(f.sigma_com_mm[i], 3)}`).join(", ");
    const notes = f.notes.length ? `<p class="note">${f.notes.join("; ")}</p>` : "";
    $("mass-result").innerHTML = `<p data-testid="mass-fit-line">mass <b>${fmt(f.mass_kg * 1e3, 3)} ± ${fmt(f.sigma_mass_kg * 1e3, 3)} g</b>` +
      ` (file ${fmt(f.file_mass_kg * 1e3, 3)} g); centre of mass <b>${com} mm</b> (A frame); residuals rms ` +
      `${fmt(f.rms_force_n * 1e3, 2)} mN, ${fmt(f.rms_torque_nm * 1e6, 2)} µN m; χ² ${fmt(f.chi2, 2)} over ${f.poses} poses</p>${notes}`;
    massMessage("fitted: apply it to use it");
  } catch (e) { massMessage(e.message); }
};
$("mass-apply").onclick = async () => {
  if (!grav.session) return massMessage("start a mass session first");
  try { await call("POST", `/calibration/sessions/${grav.session}/apply`); await loadMass(); }
  catch (e) { massMessage(e.message); }
};
$("mass-rollback").onclick = async () => {
  try { await call("POST", "/calibration/mass/rollback"); await loadMass(); }
  catch (e) { massMessage(e.message); }
};
async function loadMass() {
  const m = await call("GET", "/calibration/mass");
  massMessage(`A's mass in use: ${fmt(m.mass_kg * 1e3, 3)} g, centre of mass ${m.com_mm.map((v) => fmt(v, 3)).join(", ")} mm` +
    (m.active ? ` (calibration ${m.active.id}, since ${localTime(m.active.applied_at)})` : " (the mechanism file's)"));
}

// ---- experiments ---------------------------------------------------------------------------------
const exp = { id: null, plot: null, stepsSeen: -1, stepSince: 0, polling: false };
const LIVE_RUN = ["ready", "running"];

$("exp-start").onclick = async () => {
  try {
    follow((await call("POST", "/experiments", { protocol: $("exp-protocol").value })).id);
  } catch (e) { $("exp-status").textContent = e.message; }
};
$("exp-confirm").onclick = async () => {
  const run = await call("GET", `/experiments/${exp.id}`);
  try { await call("POST", `/experiments/${exp.id}/steps/${run.waiting_for_step}/confirm`, {}); }
  catch (e) { $("exp-status").textContent = e.message; }
};
$("exp-cancel").onclick = async () => {
  try { await call("POST", `/experiments/${exp.id}/cancel`); }
  catch (e) { $("exp-status").textContent = e.message; }
};

// The force's 1 sigma (largest axis) over the page's readings of the last `seconds`: the settling, seen here.
function recentSpread(seconds) {
  const c = live.charts.force, from = serviceNow() - seconds;
  const idx = c.t.map((t, i) => (t >= from ? i : -1)).filter((i) => i >= 0);
  if (idx.length < 5) return null;
  const axes = c.keep.map((k, i) => (k < 3 ? i : -1)).filter((i) => i >= 0);
  return Math.max(...axes.map((a) => {
    const v = idx.map((i) => c.ys[a][i]).filter(Number.isFinite);
    const m = v.reduce((s, x) => s + x, 0) / v.length;
    return Math.sqrt(v.reduce((s, x) => s + (x - m) ** 2, 0) / v.length);
  }));
}

// What a live run is doing now, from what the REST run says (its rows, its activity, the step
// waiting for the operator). The prefix follows the phase: no "step 1 of n" while the run takes the
// bench or tares; no second "step k" when the activity names its step itself.
function runHint(run) {
  const k = run.rows.length, n = run.steps, act = (run.activity || "").trim();
  if (run.waiting_for_step !== null) {
    return `step ${run.waiting_for_step + 1} of ${n}: hang its weight, then press "Weight hung: confirm step"`;
  }
  if (run.state === "ready" && !act) return "starting: taking the bench for the run";
  if (k >= n) return `all ${n} steps measured: unloading the bench, then writing the table and the plot`;
  if (act) { // the run's own words
    if (/^(taking the bench|taring)/i.test(act)) return `before step 1 of ${n}: ${act}`;
    const named = /^step\s+(\d+)/i.exec(act);
    const text = named ? `${act.replace(/^step\s+\d+/i, `step ${named[1]} of ${n}`)}` : `step ${k + 1} of ${n}: ${act}`;
    const settling = /settling/i.test(act);
    return `${text}${settling ? ". A step that does not settle within the protocol's timeout fails the run." : ""}`;
  }
  if (k !== exp.stepsSeen) [exp.stepsSeen, exp.stepSince] = [k, performance.now()];
  const before = k === 0 ? "the tare (unloaded, if the protocol takes one), then " : "";
  const hung = live.mech.simulated ? "the simulator hangs its load; " : "";
  const spread = recentSpread(1);
  const seen = spread === null ? "" : `; live force spread ${fmt(spread, 4)} N (1σ, last 1 s on this page)`;
  return `${before}step ${k + 1} of ${n}: ${hung}waiting for the reading to hold still, then averaging it. ` +
    `${fmt((performance.now() - exp.stepSince) / 1000, 0)} s in this step${seen}. A step that does not settle ` +
    "within the protocol's timeout (60 s unless it says otherwise) fails the run.";
}

function expRow(r) {
  return `<tr><td>${r.step}</td><td>${fmt(r.mf_magnitude_n, 2)}</td><td>${fmt(r.cf_magnitude_n, 3)}</td>` +
    `<td>${fmt(r.force_error_pct, 3)}</td><td>${fmt(Math.hypot(...r.cd_m) * 1e3, 3)}</td>` +
    `<td>${fmt(Math.max(...r.cf_sigma_n), 4)}</td><td>${r.samples}</td></tr>`;
}

// Follow a run: poll it until it ends; a failed GET is said and tried again, it does not end the polling.
function follow(id) {
  [exp.id, exp.stepsSeen] = [id, -1];
  $("exp-csv").hidden = true;
  if (!exp.polling) pollExperiment();
}

async function pollExperiment() {
  exp.polling = true;
  const id = exp.id;
  let run;
  try { run = await call("GET", `/experiments/${id}`); }
  catch (e) {
    put($("exp-status"), `run ${id}: not known just now (${e.message}); asking again`);
    setTimeout(pollExperiment, 2000);
    return;
  }
  if (id !== exp.id) { setTimeout(pollExperiment, 0); return; } // another run started meanwhile
  const running = LIVE_RUN.includes(run.state);
  $("exp-status").textContent = `${run.protocol}: ${run.state} ${run.rows.length}/${run.steps}` +
    (run.error ? ` — ${run.error}` : "") + (running ? "" : `, ended ${localTime(run.finished_at)}`);
  $("exp-hint").hidden = !running;
  $("exp-hint").textContent = running ? runHint(run) : "";
  $("exp-confirm").disabled = run.waiting_for_step === null;
  $("exp-cancel").disabled = !running;
  $("exp-table").tBodies[0].innerHTML = run.rows.map(expRow).join("");
  exp.plot.show(run.rows);
  if (run.rows.length && !running) {
    $("exp-csv").href = `${API}/experiments/${id}/table.csv`;
    $("exp-csv").hidden = false;
  }
  if (running) setTimeout(pollExperiment, 500);
  else exp.polling = false;
}

// ---- start ---------------------------------------------------------------------------------------
const AXES3 = { stroke: ["#d62728", "#2ca02c", "#1f77b4"], label: ["x", "y", "z"] };
const CABLE_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf",
  "#7f7f7f", "#bcbd22"];

function axesSeries(withMagnitude, magnitudeLabel) {
  const s = AXES3.label.map((label, i) => ({ label, stroke: AXES3.stroke[i] }));
  return withMagnitude ? [...s, { label: magnitudeLabel, stroke: "#222", width: 1, dash: [5, 3] }] : s;
}

// A planar mechanism's charts leave out what it cannot have: force and tip along z, torque about x and y.
function makeCharts(mech) {
  const chart = (id, opts) => new TimeChart($(id), opts);
  const p = mech.planar;
  return {
    force: chart("chart-force", { unit: "N", series: axesSeries(true, "|F|"), minSpan: 0.05, keep: p ? [0, 1, 3] : null }),
    torque: chart("chart-torque", { unit: "mN·m", series: axesSeries(false), minSpan: 0.5, keep: p ? [2] : null }),
    tip: chart("chart-tip", { unit: "mm", series: axesSeries(false), minSpan: 0.005, keep: p ? [0, 1] : null }),
    tensions: chart("chart-tensions", {
      unit: "N",
      series: mech.cables.map((c, i) => ({ label: `${i + 1} ${c}`, stroke: CABLE_COLOURS[i % CABLE_COLOURS.length], width: 1.2 })),
      minSpan: 0.2,
      invalidGaps: false, // measured, whatever the estimate
    }),
  };
}

// The force arrow's scale: a round number of mm per N that draws 10 N about half the mechanism's size.
function arrowScale(view) {
  const target = (view.span * 1e3 * 0.5) / 10;
  return [0.2, 0.5, 1, 2, 5, 10].find((v) => v >= target * 0.7) || 10;
}

// Planar mechanisms in their plane; spatial ones in a three-quarter view (turned 30 degrees and
// seen 20 degrees from above, so that no two cables hide each other) and from the top.
const VIEWS = {
  plane: { title: "in its plane (x right, y up)", azimuthDeg: 0, elevationDeg: 90 },
  oblique: { title: "3-D (turned 30°, from 20° above)", azimuthDeg: -30, elevationDeg: 20 },
  top: { title: "top (x right, y up)", azimuthDeg: 0, elevationDeg: 90 },
};

function makeViews(mech) {
  const first = new MechanismView($("sketch"), mech, mech.planar ? VIEWS.plane : VIEWS.oblique, 1);
  const mmPerN = arrowScale(first);
  first.arrowMmPerN = mmPerN;
  const views = [first];
  if (!mech.planar) views.push(new MechanismView($("sketch-top"), mech, VIEWS.top, mmPerN));
  $("sketch-top").parentElement.hidden = mech.planar;
  $("sketch-note").textContent = "Drawn to scale (orthographic) at the reading's pose. Grey, its cable anchors " +
    "square: the base B; blue: the mobile part A (each the outline of its anchors); numbered lines: the cables of " +
    `the table, coloured by tension, dashed when slack; orange: the force at P, ${mmPerN} mm per N.`;
  return views;
}

// The mechanism first (the page is built for it), asked again every 2 s while the service does not answer.
async function start() {
  let mech;
  try { mech = await call("GET", "/mechanism"); }
  catch (e) {
    setState("NO LINK", "FAULT");
    banner(`NO LINK: the service does not answer (${e.message}); trying again`);
    setTimeout(start, 2000);
    return;
  }
  banner("");
  live.mech = mech;
  $("mechanism").textContent = `${mech.name} (${mech.model}, ${mech.planar ? "planar" : "spatial"}${mech.simulated ? ", simulated" : ""})`;
  $("mech-kind").textContent = `${mech.cables.length} cables, ${mech.planar ? "planar" : "spatial"}`;
  $("cal-need").textContent = mech.planar ? "4" : "5"; // dim + 2: each point can be left out and C, b still fixed
  $("exp-protocol").innerHTML = mech.protocols.map((p) => `<option>${p}</option>`).join("");
  $("cal-sim-label").hidden = !mech.simulated;
  if (mech.planar) [$("cal-fy").value, $("cal-fz").value, $("cal-fz-label").hidden] = ["-5", "0", true]; // x, y only
  $("scale-bar").style.background = SCALE_GRADIENT;
  buildTensionRows(mech);
  live.charts = makeCharts(mech);
  live.views = makeViews(mech);
  exp.plot = new ExperimentPlot($("exp-plot"));
  document.body.classList.toggle("planar", mech.planar);
  if (mech.planar) document.querySelectorAll("#cal-points th.xyz").forEach((th) => th.setAttribute("colspan", "2"));
  Object.assign(window.miriDashboard, { charts: live.charts, views: live.views, expPlot: exp.plot });
  $("chart-window").onchange = (e) => { live.windowS = Number(e.target.value); live.dirty = true; };
  connect();
  setInterval(watchLink, 250);
  requestAnimationFrame(frame);
  loadTare().catch((e) => put($("tare-result"), `zero in use: not known (${e.message})`));
  loadCalibration().catch((e) => calMessage(`calibration in use: not known (${e.message})`));
  loadMass().catch((e) => massMessage(`A's mass in use: not known (${e.message})`));
  const gravityLoop = () => loadGravity().catch((e) => put($("grav-source"), `not known (${e.message})`)).finally(() => setTimeout(gravityLoop, 1000));
  gravityLoop();
  if (mech.actuated) loadActuation();
  followLiveRun();
}

// A run going (started from another page, REST or the terminal, before or after this page loaded)
// is followed here too: looked for every 3 s while none is followed.
const LOOK_FOR_RUN_MS = 3000;
async function followLiveRun() {
  try {
    if (!exp.polling) {
      const run = (await call("GET", "/experiments")).find((r) => LIVE_RUN.includes(r.state));
      if (run && !exp.polling) follow(run.id);
    }
  } catch (e) {
    if (!exp.polling) put($("exp-status"), `runs: not known just now (${e.message})`);
  }
  setTimeout(followLiveRun, LOOK_FOR_RUN_MS);
}
start();