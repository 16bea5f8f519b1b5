// The mechanism drawn to scale in orthographic views: the base B and the mobile part A as the
// outlines of their cable anchors, each cable coloured by its tension, the tip P and the force
// arrow with its magnitude, a scale bar and the view's axes. Canvases follow devicePixelRatio.
"use strict";

// Colours about each cable's preload: blue from slack (0 N) up to it, grey at it, red from it up to
// the preload + the scale's range R. A tension never goes below 0 N, so the low end is the slack one.
const LOW = [33, 102, 172], MID = [150, 150, 150], HIGH = [214, 48, 31];
export const SCALE_GRADIENT = `linear-gradient(90deg, rgb(${LOW}), rgb(${MID}), rgb(${HIGH}))`;
const RANGES_N = [0.5, 1, 2, 5, 10, 20, 50, 100]; // ranges above the preload the colour scale snaps to

// Where a tension sits on the scale, -1 (slack) to 1 (preload + range), 0 at the preload.
export function scalePosition(tension, preload, range) {
  if (!Number.isFinite(tension)) return 0;
  const s = tension < preload ? (tension - preload) / Math.max(preload, 1e-9) : (tension - preload) / range;
  return Math.max(-1, Math.min(1, s));
}

export function tensionColour(tension, preload, range) {
  const s = scalePosition(tension, preload, range);
  const [a, b] = s < 0 ? [MID, LOW] : [MID, HIGH];
  const k = Math.abs(s);
  return `rgb(${a.map((v, i) => Math.round(v + (b[i] - v) * k)).join(",")})`;
}

// The colour scale's range above preload: the first of RANGES_N that holds every tension above it.
export function scaleHalfRange(maxDeviation) {
  return RANGES_N.find((r) => r >= maxDeviation) || RANGES_N[RANGES_N.length - 1];
}

export function rotate(q, v) { // quaternion xyzw applied to a 3-vector
  const [x, y, z, w] = q;
  const tx = 2 * (y * v[2] - z * v[1]), ty = 2 * (z * v[0] - x * v[2]), tz = 2 * (x * v[1] - y * v[0]);
  return [v[0] + w * tx + (y * tz - z * ty), v[1] + w * ty + (z * tx - x * tz), v[2] + w * tz + (x * ty - y * tx)];
}

const add = (a, b) => a.map((v, i) => v + b[i]);
const sub = (a, b) => a.map((v, i) => v - b[i]);

function hull(points) { // convex hull, monotone chain, of 2-D points
  const p = [...points].sort((a, b) => a[0] - b[0] || a[1] - b[1]);
  const cross = (o, a, b) => (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  const half = (pts) => pts.reduce((h, q) => {
    while (h.length >= 2 && cross(h[h.length - 2], h[h.length - 1], q) <= 0) h.pop();
    h.push(q);
    return h;
  }, []);
  const lower = half(p), upper = half([...p].reverse());
  return lower.slice(0, -1).concat(upper.slice(0, -1));
}

// A tidy length for the scale bar: about a fifth of the view, in mm.
function scaleBarMm(spanM) {
  const target = (spanM * 1e3) / 5;
  return [1, 2, 5, 10, 20, 50, 100].find((v) => v >= target * 0.7) || 100;
}

// Where each body is in B for a reading: A's anchors and P moved by the reading's pose.
export function pose(mech, r) {
  const q = r.orientation && r.orientation.every(Number.isFinite) ? r.orientation : [0, 0, 0, 1];
  const tip = r.position && r.position.every(Number.isFinite) ? r.position : mech.point_p;
  const origin = sub(tip, rotate(q, mech.point_p));
  return { tip, anchors: mech.mobile.map((m) => add(origin, rotate(q, m))) };
}

// An orthographic camera turned `azimuthDeg` about z from looking along +y, and tilted down by
// `elevationDeg`: 0 and 0 is the side view (x right, z up), 0 and 90 the top view (x right, y up).
function camera(azimuthDeg, elevationDeg) {
  const a = (azimuthDeg * Math.PI) / 180, e = (elevationDeg * Math.PI) / 180;
  const right = [Math.cos(a), Math.sin(a), 0], ahead = [-Math.sin(a), Math.cos(a), 0];
  const up = [ahead[0] * Math.sin(e), ahead[1] * Math.sin(e), Math.cos(e)];
  return { right, up };
}
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];

export class MechanismView {
  // view: { title, azimuthDeg, elevationDeg }; arrowMmPerN: the force arrow's scale.
  constructor(canvas, mech, view, arrowMmPerN) {
    this.canvas = canvas;
    this.mech = mech;
    this.title = view.title;
    this.cam = camera(view.azimuthDeg, view.elevationDeg);
    this.arrowMmPerN = arrowMmPerN;
    const rest = mech.fixed.concat(mech.mobile, [mech.point_p]).map((p) => this.project(p));
    const xs = rest.map((p) => p[0]), ys = rest.map((p) => p[1]);
    this.centre = [(Math.max(...xs) + Math.min(...xs)) / 2, (Math.max(...ys) + Math.min(...ys)) / 2];
    this.span = Math.max(Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys), 1e-3);
  }

  project(p) { return [dot(p, this.cam.right), dot(p, this.cam.up)]; }

  // Backing store in device pixels, drawing in CSS pixels: sharp at any devicePixelRatio.
  resize() {
    const dpr = window.devicePixelRatio || 1;
    const { width: w, height: h } = this.canvas.getBoundingClientRect(); // fractional CSS px, unlike clientWidth
    const bw = Math.round(w * dpr), bh = Math.round(h * dpr);
    if (this.canvas.width !== bw || this.canvas.height !== bh) [this.canvas.width, this.canvas.height] = [bw, bh];
    const g = this.canvas.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    return { g, w, h };
  }

  // quality: "" (valid), "invalid" or "stale"; colour(i) the colour of cable i; label: the force's.
  draw(r, quality, colour) {
    const { g, w, h } = this.resize();
    if (!w || !h) return;
    g.clearRect(0, 0, w, h);
    // A band at the top for the title, one at the bottom for the axes and the scale bar; the rest
    // geometry fills two thirds of what is left between them.
    const top = 20, bottom = 34, px = (Math.min(w, h - top - bottom) * 0.66) / this.span; // px per m
    const s = (p) => {
      const [a, b] = this.project(p);
      return [w / 2 + (a - this.centre[0]) * px, top + (h - top - bottom) / 2 - (b - this.centre[1]) * px];
    };
    const { tip, anchors } = pose(this.mech, r);
    const dim = quality === "stale";
    const names = [this.drawBody(g, this.mech.fixed.map(s), "#5b6570", 0.3, "B", 14),
      this.drawBody(g, anchors.concat([tip]).map(s), "#3b7dd8", 0.16, "A", -12)];
    g.fillStyle = "#3d454e";
    this.mech.fixed.map(s).forEach(([x, y]) => g.fillRect(x - 3, y - 3, 6, 6)); // anchors on B: squares
    const placed = []; // the cables' number labels so far: the next moves on until it is clear of them
    anchors.forEach((a, i) => this.drawCable(g, s(this.mech.fixed[i]), s(a), i, r.tensions[i], dim ? "#aaa" : colour(i), placed));
    this.drawForce(g, s, tip, r.force, quality, { w, h, top, bottom });
    this.drawGravity(g, w, top, r.gravity);
    // The bodies' names last, on top, each moved until clear of the cables' numbers (and of each other).
    names.forEach((n) => {
      const [x, y] = clearSpot(n.x, n.y, placed, w, h);
      placed.push([x, y]);
      g.font = "bold 11px system-ui, sans-serif";
      g.textAlign = "center";
      g.textBaseline = "middle";
      label(g, n.name, x, y, n.colour);
    });
    this.drawFrame(g, w, h, px);
    if (quality) this.watermark(g, w, h, quality === "stale" ? "STALE" : "INVALID");
  }

  // A body as the outline of its points, named by its top left corner: `inward` px inside it (or
  // outside, negative).
  drawBody(g, pts, colour, alpha, name, inward) {
    const outline = hull(pts);
    g.beginPath();
    outline.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
    g.closePath();
    g.globalAlpha = alpha;
    g.fillStyle = colour;
    g.fill();
    g.globalAlpha = 1;
    g.strokeStyle = colour;
    g.lineWidth = 1.5;
    g.stroke();
    const [cx, cy] = centroid(outline), corner = outline.reduce((a, b) => (b[0] + b[1] < a[0] + a[1] ? b : a));
    const [dx, dy] = [cx - corner[0], cy - corner[1]], len = Math.hypot(dx, dy) || 1;
    // Where its name goes; drawn after the cables (see draw).
    return { name, colour, x: corner[0] + (dx / len) * inward, y: corner[1] + (dy / len) * inward - (len < 1 ? 10 : 0) };
  }

  drawCable(g, [x0, y0], [x1, y1], i, tension, colour, placed) {
    g.strokeStyle = colour;
    g.lineWidth = 3;
    g.setLineDash(tension <= 0 ? [4, 3] : []); // slack: dashed
    g.beginPath(); g.moveTo(x0, y0); g.lineTo(x1, y1); g.stroke();
    g.setLineDash([]);
    g.fillStyle = "#2a2f36";
    g.beginPath(); g.arc(x1, y1, 2.5, 0, 2 * Math.PI); g.fill(); // anchor on A
    // The cable's number, past its anchor on A, away from the view's centre.
    const [dx, dy] = [x1 - x0, y1 - y0], len = Math.hypot(dx, dy) || 1;
    let [lx, ly] = [x1 + (dx / len) * 11, y1 + (dy / len) * 11];
    for (let n = 0; n < 4 && placed.some(([px, py]) => Math.hypot(px - lx, py - ly) < 15); n++) {
      [lx, ly] = [lx + (dx / len) * 15, ly + (dy / len) * 15];
    }
    placed.push([lx, ly]);
    g.fillStyle = "#fff"; g.strokeStyle = colour; g.lineWidth = 1.2;
    g.beginPath(); g.arc(lx, ly, 7, 0, 2 * Math.PI); g.fill(); g.stroke();
    g.fillStyle = "#1d2228"; g.font = "bold 9px system-ui, sans-serif";
    g.textAlign = "center"; g.textBaseline = "middle";
    g.fillText(String(i + 1), lx, ly + 0.5);
  }

  // The arrow is clamped to the view (the geometry band); clamped, it is drawn broken (two slashes
  // before its head) and its magnitude label always stays inside the canvas.
  drawForce(g, s, tip, force, quality, box) {
    const [tx, ty] = s(tip);
    g.fillStyle = "#1d2228";
    g.beginPath(); g.arc(tx, ty, 3.5, 0, 2 * Math.PI); g.fill();
    g.font = "bold 11px system-ui, sans-serif"; g.textAlign = "left"; g.textBaseline = "bottom";
    label(g, "P", tx + 5, ty - 3, "#1d2228");
    if (!force || !force.every(Number.isFinite)) return;
    const k = this.arrowMmPerN * 1e-3;
    let [ax, ay] = s(add(tip, force.map((v) => v * k)));
    const magnitude = Math.hypot(...force);
    const m = 10, [x0, x1, y0, y1] = [m, box.w - m, box.top + 4, box.h - box.bottom];
    let f = 1; // the fraction of the arrow inside the view
    const dx = ax - tx, dy = ay - ty;
    if (dx > 0 && ax > x1) f = Math.min(f, (x1 - tx) / dx);
    if (dx < 0 && ax < x0) f = Math.min(f, (x0 - tx) / dx);
    if (dy > 0 && ay > y1) f = Math.min(f, (y1 - ty) / dy);
    if (dy < 0 && ay < y0) f = Math.min(f, (y0 - ty) / dy);
    f = Math.max(0, f);
    const clamped = f < 1;
    [ax, ay] = [tx + dx * f, ty + dy * f];
    const colour = quality ? "#9a9a9a" : "#e07800";
    g.strokeStyle = colour; g.fillStyle = colour; g.lineWidth = 2.5;
    g.setLineDash(quality === "invalid" ? [5, 3] : []);
    const ang = Math.atan2(dy, dx), inView = Math.hypot(ax - tx, ay - ty);
    const [ux, uy] = [Math.cos(ang), Math.sin(ang)];
    if (clamped && inView > 30) { // broken: a gap with two slashes, 18 px before the head
      const gx = ax - ux * 18, gy = ay - uy * 18;
      g.beginPath(); g.moveTo(tx, ty); g.lineTo(gx - ux * 3, gy - uy * 3); g.moveTo(gx + ux * 3, gy + uy * 3); g.lineTo(ax, ay); g.stroke();
      g.setLineDash([]); g.lineWidth = 1.5;
      [-3, 3].forEach((o) => {
        const [cx, cy] = [gx + ux * o, gy + uy * o];
        g.beginPath(); g.moveTo(cx - uy * 6 - ux * 2, cy + ux * 6 - uy * 2); g.lineTo(cx + uy * 6 + ux * 2, cy - ux * 6 + uy * 2); g.stroke();
      });
    } else {
      g.beginPath(); g.moveTo(tx, ty); g.lineTo(ax, ay); g.stroke();
    }
    g.setLineDash([]);
    if (inView > 6) {
      g.beginPath();
      g.moveTo(ax, ay);
      g.lineTo(ax - 9 * Math.cos(ang - 0.4), ay - 9 * Math.sin(ang - 0.4));
      g.lineTo(ax - 9 * Math.cos(ang + 0.4), ay - 9 * Math.sin(ang + 0.4));
      g.closePath(); g.fill();
    }
    g.font = "bold 12px system-ui, sans-serif";
    g.textAlign = "left"; g.textBaseline = "middle";
    const text = `${magnitude.toFixed(2)} N${clamped ? " (arrow cut)" : ""}`, tw = g.measureText(text).width;
    let lx = ax >= tx ? ax + 6 : ax - 6 - tw, ly = ay;
    lx = Math.max(4, Math.min(box.w - 4 - tw, lx));
    ly = Math.max(box.top + 8, Math.min(box.h - box.bottom - 8, ly));
    label(g, text, lx, ly, colour);
    this.forceLabel = { x: lx, y: ly, width: tw, clamped }; // for the browser tests
  }

  // Gravity's direction in B as this camera sees it (top right): the base's orientation, live. An
  // arrow seen end-on is a dot (gravity along the line of sight).
  drawGravity(g, w, top, gravity) {
    this.gravityArrow = null;
    if (!gravity || !gravity.every(Number.isFinite)) return;
    const n = Math.hypot(...gravity) || 1;
    const [a, b] = this.project(gravity.map((v) => v / n));
    const ox = w - 22, oy = top + 26;
    g.save();
    g.strokeStyle = "#7a4fc4"; g.fillStyle = "#7a4fc4"; g.lineWidth = 1.6;
    if (Math.hypot(a, b) < 0.15) { g.beginPath(); g.arc(ox, oy, 3, 0, 2 * Math.PI); g.fill(); }
    else arrow(g, ox, oy, ox + 18 * a, oy - 18 * b);
    g.font = "10px system-ui, sans-serif"; g.textAlign = "center"; g.textBaseline = "bottom";
    g.fillText("g", ox, top + 6);
    g.restore();
    this.gravityArrow = { dx: a, dy: b }; // for the browser tests
  }

  // The view's name and axes (top left), a scale bar (bottom left).
  drawFrame(g, w, h, px) {
    g.fillStyle = "#2a2f36"; g.font = "600 11px system-ui, sans-serif";
    g.textAlign = "left"; g.textBaseline = "top";
    g.fillText(this.title, 8, 6);
    // B's axes as this camera sees them (an axis seen end-on is left out).
    const ox = 26, oy = h - 8;
    g.strokeStyle = "#2a2f36"; g.fillStyle = "#2a2f36"; g.lineWidth = 1.2;
    g.font = "10px system-ui, sans-serif"; g.textAlign = "center"; g.textBaseline = "middle";
    [[1, 0, 0], [0, 1, 0], [0, 0, 1]].forEach((e, i) => {
      const [a, b] = this.project(e);
      if (Math.hypot(a, b) < 0.25) return;
      arrow(g, ox, oy, ox + 20 * a, oy - 20 * b);
      g.fillText("xyz"[i], ox + 27 * a, oy - 27 * b);
    });
    const mm = scaleBarMm(this.span), len = mm * 1e-3 * px;
    const bx = w - 12 - len, by = h - 8;
    g.strokeStyle = "#2a2f36"; g.lineWidth = 1.5;
    g.beginPath(); g.moveTo(bx, by - 4); g.lineTo(bx, by); g.lineTo(bx + len, by); g.lineTo(bx + len, by - 4); g.stroke();
    g.textAlign = "center"; g.textBaseline = "bottom"; g.font = "10px system-ui, sans-serif";
    g.fillText(`${mm} mm`, bx + len / 2, by - 3);
  }

  watermark(g, w, h, text) {
    g.save();
    g.fillStyle = "rgba(255,255,255,0.55)";
    g.fillRect(0, 0, w, h);
    g.fillStyle = text === "STALE" ? "#c62828" : "#6b6b6b";
    g.font = "bold 22px system-ui, sans-serif"; g.textAlign = "center"; g.textBaseline = "middle";
    g.fillText(text, w / 2, h / 2);
    g.restore();
  }
}

// Text with a white halo, legible over cables and bodies.
function label(g, text, x, y, colour) {
  g.lineWidth = 3;
  g.strokeStyle = "rgba(255,255,255,0.9)";
  g.lineJoin = "round";
  g.strokeText(text, x, y);
  g.fillStyle = colour;
  g.fillText(text, x, y);
}

// The first spot near (x, y) at least 15 px from every label placed, inside the canvas.
function clearSpot(x, y, placed, w, h) {
  const clear = (px, py) => placed.every(([qx, qy]) => Math.hypot(qx - px, qy - py) >= 15);
  for (let r = 0; r <= 60; r += 8) {
    for (let a = 0; a < 8; a++) {
      const px = x + r * Math.cos((a * Math.PI) / 4), py = y + r * Math.sin((a * Math.PI) / 4);
      if (px > 8 && px < w - 8 && py > 8 && py < h - 8 && clear(px, py)) return [px, py];
      if (r === 0) break;
    }
  }
  return [x, y];
}

function centroid(pts) {
  return [pts.reduce((a, p) => a + p[0], 0) / pts.length, pts.reduce((a, p) => a + p[1], 0) / pts.length];
}

function arrow(g, x0, y0, x1, y1) {
  g.beginPath(); g.moveTo(x0, y0); g.lineTo(x1, y1); g.stroke();
  const ang = Math.atan2(y1 - y0, x1 - x0);
  g.beginPath(); g.moveTo(x1, y1);
  g.lineTo(x1 - 5 * Math.cos(ang - 0.5), y1 - 5 * Math.sin(ang - 0.5));
  g.lineTo(x1 - 5 * Math.cos(ang + 0.5), y1 - 5 * Math.sin(ang + 0.5));
  g.closePath(); g.fill();
}
