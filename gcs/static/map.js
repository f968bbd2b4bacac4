// formation-sitl map: the scene and frames of gcs/livemap.py drawn as SVG, north up.
// World units are metres: x = east, y = -north. Everything is served by the ground station.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const $ = (id) => document.getElementById(id);
const state = {
  scene: null, frame: null, frames: null, index: 0, received: 0, statesSeen: [],
  view: { north: 0, east: 0, mPerPx: 20 }, follow: true, playing: null,
};
window.fsitl = state; // the page's own state, for tests and the console

function el(tag, attrs, parent) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}
function clear(id) { const g = $(id); while (g.firstChild) g.removeChild(g.firstChild); return g; }
const pts = (list) => list.map(([n, e]) => `${e},${-n}`).join(" ");
const fmt = (x, d = 0) => (x === null || x === undefined ? "-" : Number(x).toFixed(d));

function px() { return state.view.mPerPx; } // metres per screen pixel

function applyView() {
  const svg = $("map");
  const w = svg.clientWidth || 800, h = svg.clientHeight || 600, s = 1 / px();
  $("world").setAttribute("transform",
    `translate(${w / 2},${h / 2}) scale(${s}) translate(${-state.view.east},${state.view.north})`);
  const bar = clear("scale-bar");
  let len = 1000;
  while (len / px() > 200) len /= 2;
  while (len / px() < 60) len *= 2;
  el("line", { x1: 10, y1: h - 12, x2: 10 + len / px(), y2: h - 12, stroke: "#000" }, bar);
  el("text", { x: 10, y: h - 16, class: "label", style: "font-size: 12px" }, bar).textContent =
    len >= 1000 ? `${len / 1000} km` : `${len} m`;
}

function drawScene() {
  const sc = state.scene;
  $("name").textContent = sc.name;
  const zones = clear("zones");
  for (const z of sc.nfz) {
    if (z.polygon) el("polygon", { class: "nfz", points: pts(z.polygon) }, zones);
    el("circle", { class: z.polygon ? "nfz-circle" : "nfz", cx: z.east_m, cy: -z.north_m,
                   r: z.radius_m }, zones);
  }
  const radars = clear("radars");
  for (const r of sc.radars) {
    el("circle", { class: `radar-${r.kind}`, "data-radar": r.key, cx: r.east_m, cy: -r.north_m,
                   r: r.range_m }, radars);
  }
  const path = clear("path");
  if (sc.reference.length) el("polyline", { class: "ref-path", points: pts(sc.reference) }, path);
}

function glyph(u, parent) {
  // a triangle pointing along the heading, 14 px long whatever the zoom
  const s = 14 * px(), hd = ((u.heading_deg || 0) * Math.PI) / 180;
  const fwd = [Math.cos(hd), Math.sin(hd)], right = [-Math.sin(hd), Math.cos(hd)];
  const at = (f, r) => [u.north_m + s * (f * fwd[0] + r * right[0]),
                        u.east_m + s * (f * fwd[1] + r * right[1])];
  el("polygon", { class: `uav fsm-${u.fsm}`, "data-uav": u.id,
                  points: pts([at(0.6, 0), at(-0.4, 0.35), at(-0.4, -0.35)]) }, parent);
  const t = el("text", { class: "label", x: u.east_m + 10 * px(), y: -u.north_m - 10 * px(),
                         style: `font-size: ${12 * px()}px` }, parent);
  t.textContent = `UAV${u.id} ${u.fsm}`;
}

function drawFrame() {
  const f = state.frame;
  if (!f) return;
  const placed = f.uavs.filter((u) => u.north_m !== null && u.link !== "LOST");
  if (state.follow && placed.length) {
    state.view.north = placed.reduce((a, u) => a + u.north_m, 0) / placed.length;
    state.view.east = placed.reduce((a, u) => a + u.east_m, 0) / placed.length;
  }
  applyView();
  const byId = new Map(f.uavs.map((u) => [u.id, u]));
  const links = clear("links");
  for (const [i, j, kind] of f.links) {
    const a = byId.get(i), b = byId.get(j);
    el("line", { class: `link-${kind}`, "data-pair": `${i}-${j}`, x1: a.east_m, y1: -a.north_m,
                 x2: b.east_m, y2: -b.north_m }, links);
  }
  const jams = clear("jams");
  for (const [key, uid] of f.jammers) {
    const r = state.scene.radars.find((x) => x.key === key), u = byId.get(uid);
    if (r && u && u.north_m !== null) {
      el("line", { class: "jam", "data-radar": key, "data-uav": uid, x1: u.east_m,
                   y1: -u.north_m, x2: r.east_m, y2: -r.north_m }, jams);
    }
  }
  const plans = clear("plans"), slots = clear("slots"), vehicles = clear("vehicles");
  for (const u of f.uavs) {
    if (u.plan.length) {
      el("polyline", { class: "plan", "data-uav": u.id, "data-points": u.plan.length,
                       points: pts(u.plan) }, plans);
    }
    if (u.desired) {
      el("circle", { class: "slot", "data-uav": u.id, cx: u.desired[1], cy: -u.desired[0],
                     r: 6 * px() }, slots);
      if (u.north_m !== null) {
        el("line", { class: "slot", x1: u.east_m, y1: -u.north_m, x2: u.desired[1],
                     y2: -u.desired[0] }, slots);
      }
    }
    if (u.north_m !== null) glyph(u, vehicles);
  }
  const leader = clear("leader");
  if (f.reference) {
    el("circle", { class: "leader", cx: f.reference[1], cy: -f.reference[0], r: 4 * px() },
       leader);
  }
  drawTable(f);
}

function drawTable(f) {
  const body = document.querySelector("#uav-table tbody");
  const rows = f.uavs.map((u) => {
    const tr = document.createElement("tr");
    tr.dataset.uav = u.id;
    const cells = [`UAV${u.id}`, u.fsm, fmt(u.speed_mps, 1), fmt(u.heading_deg, 1),
                   fmt(u.north_m, 1), fmt(u.east_m, 1), u.role, u.link];
    const names = ["id", "fsm", "speed", "heading", "north", "east", "role", "link"];
    cells.forEach((c, k) => {
      const td = document.createElement("td");
      td.className = names[k];
      td.textContent = c;
      tr.appendChild(td);
    });
    tr.querySelector(".fsm").classList.add(`s${u.fsm.slice(1)}`);
    return tr;
  });
  body.replaceChildren(...rows);
  const tl = $("timeline");
  tl.replaceChildren(...f.timeline.map((t) => {
    const li = document.createElement("li");
    li.textContent = `${fmt(t.t_s, 1)} s: ${t.from} \u2192 ${t.to} (${t.event})`;
    return li;
  }));
  $("sim-time").textContent = fmt(f.t_s, 1);
  for (const u of f.uavs) {
    if (!state.statesSeen.includes(u.fsm)) state.statesSeen.push(u.fsm);
  }
  document.body.dataset.t = f.t_s === null ? "" : f.t_s;
  document.body.dataset.frames = state.received;
  document.body.dataset.statesSeen = state.statesSeen.join(" ");
}

function show(frame) {
  state.frame = frame;
  state.received += 1;
  drawFrame();
}

// ------------------------------------------------------------------ pan, zoom, follow
function setFollow(on) {
  state.follow = on;
  $("follow").setAttribute("aria-pressed", String(on));
  drawFrame();
}
function setupInput() {
  const svg = $("map");
  let drag = null;
  svg.addEventListener("pointerdown", (ev) => {
    drag = { x: ev.clientX, y: ev.clientY, n: state.view.north, e: state.view.east };
    svg.setPointerCapture(ev.pointerId);
  });
  svg.addEventListener("pointermove", (ev) => {
    if (!drag) return;
    const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
    if (state.follow && Math.hypot(dx, dy) > 3) setFollow(false);
    state.view.east = drag.e - dx * px();
    state.view.north = drag.n + dy * px();
    drawFrame();
  });
  svg.addEventListener("pointerup", () => { drag = null; });
  svg.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    state.view.mPerPx = Math.min(2000, Math.max(0.5, px() * Math.exp(ev.deltaY * 0.0015)));
    drawFrame();
  }, { passive: false });
  $("follow").addEventListener("click", () => setFollow(!state.follow));
  window.addEventListener("resize", drawFrame);
}

// ------------------------------------------------------------------ live and replay
function startLive() {
  const src = new EventSource("/events");
  src.onopen = () => { $("status").textContent = "live"; };
  src.onmessage = (ev) => { show(JSON.parse(ev.data)); };
  src.onerror = () => { $("status").textContent = "disconnected (retrying)"; };
}

function seek(index) {
  state.index = Math.max(0, Math.min(state.frames.length - 1, index));
  $("slider").value = state.index;
  show(state.frames[state.index]);
}

async function startReplay() {
  state.frames = await (await fetch("/frames.json")).json();
  $("replay").hidden = false;
  $("status").textContent = `replay, ${state.frames.length} samples`;
  const slider = $("slider");
  slider.max = state.frames.length - 1;
  slider.addEventListener("input", () => seek(Number(slider.value)));
  $("play").addEventListener("click", () => {
    if (state.playing) { clearInterval(state.playing); state.playing = null; return; }
    state.playing = setInterval(() => {
      if (state.index >= state.frames.length - 1) { clearInterval(state.playing); state.playing = null; }
      else seek(state.index + 1);
    }, 100);
  });
  // #t=SECONDS opens the replay at that simulated time (the nearest sample)
  const fromHash = () => {
    const m = /t=([0-9.]+)/.exec(location.hash);
    let k = 0;
    if (m) {
      const want = Number(m[1]);
      let best = Infinity;
      state.frames.forEach((f, i) => {
        const d = Math.abs(f.t_s - want);
        if (d < best) { best = d; k = i; }
      });
    }
    seek(k);
  };
  window.addEventListener("hashchange", fromHash);
  fromHash();
}

async function main() {
  state.scene = await (await fetch("/scene.json")).json();
  document.body.dataset.mode = state.scene.mode;
  const svg = $("map");
  // a first view about 15 km across; the wheel zooms
  state.view.mPerPx = 15000 / Math.max(400, svg.clientWidth || 800);
  drawScene();
  setupInput();
  applyView();
  if (state.scene.mode === "replay") await startReplay();
  else startLive();
}

main();
