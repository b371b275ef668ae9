// The ubswarm dashboard page: a snapshot from /api/state, then changes from /api/stream (SSE).
// Plain ES module, hand-written SVG; no libraries, no build step.

const $ = (sel, root = document) => root.querySelector(sel);
const tid = (id, root = document) => root.querySelector(`[data-testid="${id}"]`);
const SVG = "http://www.w3.org/2000/svg";

const view = {
  meta: {}, robots: {}, missions: {}, rounds: [], events: [],
  seq: 0, selected: null, offset: 0, filter: "info", clockAt: 0, rate: null, rateFrom: null,
  features: { flash: {}, kill: "command" }, compare: [], compareSel: null,
};
const ROBOT_FAULTS = { robot: "killed", battery: "battery drained" };  // injected keys that are not devices
const MAX_ROUNDS = 200, MAX_EVENTS = 500;
const dirty = new Set();

function el(tag, attrs = {}, ...children) {
  const e = tag.startsWith("svg:") ? document.createElementNS(SVG, tag.slice(4)) : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c);
  return e;
}

function colour(id) {
  let h = 0;
  for (const ch of String(id)) h = (h * 31 + ch.charCodeAt(0)) >>> 0;
  return `hsl(${(h * 47) % 360} 65% 52%)`;
}

const fmt = (x, d = 2) => (x === null || x === undefined || Number.isNaN(x)) ? "-" : Number(x).toFixed(d);
const serverNow = () => Date.now() / 1000 + view.offset;
// the swarm's mission clock now: the newest status time, moved on at the robots' speed since it came
// (a simulation paced by its driver says no speed: its rate is measured from the clock's samples)
function clockNow(speed = 1) {
  const c = view.meta.clock;
  if (c === null || c === undefined) return null;
  return c + Math.max(0, Date.now() / 1000 - view.clockAt) * (view.rate ?? speed);
}

function sampleRate(meta) {
  const now = Date.now() / 1000, from = view.rateFrom;
  if (meta.clock === null || meta.clock === undefined) return;
  if (!from || meta.clock < from[0]) { view.rateFrom = [meta.clock, now]; return; }
  if (now - from[1] >= 3) {
    view.rate = Math.max(0, (meta.clock - from[0]) / (now - from[1]));
    view.rateFrom = [meta.clock, now];
  }
}

// ---------------------------------------------------------------- data in
function applySnapshot(snap) {
  view.meta = snap.meta; view.robots = snap.robots; view.missions = snap.missions;
  view.rounds = snap.rounds; view.events = snap.events; view.seq = snap.seq;
  view.offset = snap.meta.now - Date.now() / 1000; view.clockAt = Date.now() / 1000;
  ["header", "robots", "map", "missions", "rounds", "events", "drawer"].forEach((p) => dirty.add(p));
  schedule();
}

function applyChange(kind, data) {
  if (kind === "meta") {
    sampleRate(data);
    view.meta = data; view.offset = data.now - Date.now() / 1000; view.clockAt = Date.now() / 1000; dirty.add("header"); dirty.add("missions");
  } else if (kind === "robot") {
    const old = view.robots[data.id];
    const trail = old && old.trail ? old.trail : [];
    const s = data.status;
    if (s && s.x !== null) {
      const last = trail[trail.length - 1];
      if (!last || Math.hypot(s.x - last[0], s.y - last[1]) >= 0.05) trail.push([s.x, s.y]);
      if (trail.length > 200) trail.shift();
    }
    data.trail = trail;
    view.robots[data.id] = data;
    dirty.add("robots"); dirty.add("map");
    if (view.selected === data.id) dirty.add("drawer");
  } else if (kind === "mission") {
    view.missions[data.id] = data; dirty.add("missions"); dirty.add("map"); dirty.add("header");
  } else if (kind === "round") {
    view.rounds.push(data); if (view.rounds.length > MAX_ROUNDS) view.rounds.shift(); dirty.add("rounds");
  } else if (kind === "event") {
    view.events.push(data); if (view.events.length > MAX_EVENTS) view.events.shift(); dirty.add("events");
  }
  schedule();
}

let source = null, buffered = null;
function connect() {
  source = new EventSource("/api/stream");
  buffered = [];
  const take = (kind) => (ev) => {
    const id = Number(ev.lastEventId);
    const data = JSON.parse(ev.data);
    if (buffered) buffered.push([id, kind, data]);
    else if (id > view.seq) { view.seq = id; applyChange(kind, data); }
  };
  for (const kind of ["meta", "robot", "mission", "round", "event"]) source.addEventListener(kind, take(kind));
  source.addEventListener("hello", () => reload());  // every (re)connection starts from a snapshot
  source.addEventListener("resync", () => reload());  // our queue overflowed on the server
  source.onerror = () => {
    tid("live-badge").textContent = "reconnecting"; tid("live-badge").className = "badge stale";
    buffered = [];
  };
}

async function reload() {
  buffered = buffered || [];
  try {
    const snap = await (await fetch("/api/state")).json();
    applySnapshot(snap);
    for (const [id, kind, data] of buffered) if (id > view.seq) { view.seq = id; applyChange(kind, data); }
  } finally {
    buffered = null;
  }
}

// ---------------------------------------------------------------- rendering
let pending = false;
function schedule() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => {
    pending = false;
    const todo = [...dirty]; dirty.clear();
    for (const p of todo) RENDER[p]();
  });
}

function renderHeader() {
  const m = view.meta;
  tid("swarm").textContent = m.swarm ?? "-";
  tid("mode").textContent = m.mode ?? "-";
  tid("operators").textContent = m.operators ?? 0;
  tid("drops").textContent = m.drops ?? 0;
  const speeds = [...new Set(Object.values(view.robots).filter((r) => r.status && !r.silent).map((r) => r.status.speed))];
  let clock = speeds.length ? speeds.map((s) => `x${s}`).join(" ") : "-";
  if (view.rate !== null && speeds.length === 1 && Math.abs(view.rate - speeds[0]) > 0.2 * speeds[0] + 0.5) {
    clock += ` (runs at x${fmt(view.rate, 1)})`;  // a simulation paced by its driver
  }
  tid("clock").textContent = clock;
  const b = tid("live-badge");
  b.textContent = m.live ? "live" : "stale"; b.className = `badge ${m.live ? "live" : "stale"}`;
  document.title = `ubswarm ${m.swarm ?? ""} ${m.live ? "" : "(stale)"}`;
}

function utilityOf(r) {
  const held = (r.status && r.status.held) || [];
  for (const [mid, sid] of held) if (r.utilities[`${mid}/${sid}`] !== undefined) return r.utilities[`${mid}/${sid}`];
  const vals = Object.values(r.utilities || {});
  return vals.length ? Math.max(...vals) : null;
}

function age(r) {
  if (!r.last_seen) return "-";
  const a = Math.max(0, serverNow() - r.last_seen);
  return a < 60 ? `${a.toFixed(1)} s ago` : `${Math.floor(a / 60)} min ago`;
}

// one <tr> per robot and its cells, kept across renders and changed in place only where their content
// changed: a cell rebuilt between a press and its release (each status, and every second for the ages)
// swallowed the click, as the mouse-down and the mouse-up then landed on different nodes
const robotRows = new Map();

// a cell whose content is `key`; `build` gives its children when the key changed
function setCell(td, key, build) {
  if (td.dataset.key === key) return;
  td.dataset.key = key;
  td.replaceChildren(...build());
}
const textCell = (td, text) => { const t = String(text ?? ""); setCell(td, t, () => [t]); };

function robotRow(r) {
  let row = robotRows.get(r.id);
  if (!row) {
    const cells = Array.from({ length: 8 }, () => el("td"));
    cells[2].setAttribute("data-testid", `robot-state-${r.id}`);
    cells[6].setAttribute("data-testid", `robot-mission-${r.id}`);
    cells[7].setAttribute("data-testid", `robot-seen-${r.id}`);
    row = { tr: el("tr", { "data-testid": `robot-row-${r.id}`, onclick: () => select(r.id) }, ...cells), cells };
    robotRows.set(r.id, row);
  }
  return row;
}

function renderRobots() {
  const body = $("tbody", tid("robot-table"));
  const rows = Object.values(view.robots).sort((a, b) => a.id.localeCompare(b.id, undefined, { numeric: true }));
  const trs = rows.map((r) => {
    const s = r.status || {};
    const injected = r.injected || {};
    const faults = r.faults || {};
    const faultDevs = [...new Set([...Object.keys(faults), ...Object.keys(injected)])].sort();
    const nDev = (s.devices || []).length || r.devices.length;
    const devs = `${nDev - Object.keys(faults).length}/${nDev} ok `;
    const held = (s.held || []).map(([m, st]) => `${m}/${st}`).join(" ");
    const { tr, cells } = robotRow(r);
    const cls = [r.silent && "silent", view.selected === r.id && "selected"].filter(Boolean).join(" ");
    if (tr.className !== cls) tr.className = cls;
    textCell(cells[0], r.id);
    textCell(cells[1], r.type);
    textCell(cells[2], s.state ?? "-");
    cells[2].className = `state-${s.state}`;
    textCell(cells[3], s.battery_mah === undefined ? "-" : `${fmt(s.battery_mah, 0)} mAh`);
    textCell(cells[4], fmt(utilityOf(r), 3));
    setCell(cells[5], JSON.stringify([devs, faultDevs, faults, injected, r.removed, r.remove_sent]), () => [
      devs, ...faultDevs.map((n) => el("span", {
        class: "badge fault", "data-testid": `fault-badge-${r.id}-${n}`,
        title: injected[n] ? `injected from the dashboard: ${injected[n]}` : "reported by the robot",
        text: ROBOT_FAULTS[n] && !faults[n] ? ROBOT_FAULTS[n]
          : `${n} ${faults[n] || "ok"}${injected[n] ? ` (${injected[n]})` : ""}`,
      })), membershipBadge(r)].filter((c) => c !== null));
    textCell(cells[6], held || "-");
    textCell(cells[7], age(r));
    return tr;
  });
  // rows are moved only when the order changed (a robot came or went)
  if (trs.length !== body.children.length || trs.some((tr, i) => body.children[i] !== tr)) body.replaceChildren(...trs);
}

function membershipBadge(r) {
  // the robot's own word (its LEFT / JOINED event) once it came; until then what was asked
  if (r.removed) return el("span", { class: "badge removed", "data-testid": `removed-badge-${r.id}`, text: "removed" });
  if (r.remove_sent) return el("span", { class: "badge removed", "data-testid": `removed-badge-${r.id}`, text: "removing…" });
  return null;
}

function select(rid) {
  view.selected = view.selected === rid ? null : rid;
  ["robots", "map", "drawer"].forEach((p) => dirty.add(p));
  schedule();
}

function renderDrawer() {
  const d = tid("robot-drawer");
  const r = view.robots[view.selected];
  if (!r) { d.hidden = true; return; }
  d.hidden = false;
  tid("drawer-title").textContent = `${r.id} (${r.type})${r.silent ? " silent" : ""}`;
  const s = r.status || {};
  const faults = r.faults || {};
  const devices = r.devices.length ? r.devices : (s.devices || []).map(([name, state]) => ({ name, state, pin: null, kind: "", model: "" }));
  // the device table (its buttons) is rebuilt only when the devices change, and its state cells are
  // updated in place: rebuilt at every status (5 robots at 5 Hz on a busy machine), a button was
  // detached under the pointer before a click could land
  const body = $(".drawer-body", d);
  const devKey = JSON.stringify([r.id, devices.map((dv) => [dv.name, dv.kind, dv.model, dv.pin])]);
  if (body.dataset.key !== devKey) {
    body.dataset.key = devKey;
    const rows = devices.map((dv) => el("tr", { "data-testid": `device-row-${dv.name}` },
      el("td", { text: dv.name }), el("td", { text: dv.kind }), el("td", { text: dv.model }),
      el("td", { text: dv.pin === null || dv.pin < 0 ? "bus" : String(dv.pin) }),
      el("td", { "data-testid": `device-state-${dv.name}` }),
      el("td", {},
        el("button", { "data-testid": `fault-cover-${dv.name}`, onclick: () => fault(r.id, "cover", dv.name), text: "cover" }), " ",
        el("button", { "data-testid": `fault-fail-${dv.name}`, title: "the device fails (reads raise)", onclick: () => fault(r.id, "fail", dv.name), text: "disable" }), " ",
        el("button", { "data-testid": `fault-restore-${dv.name}`, onclick: () => fault(r.id, "restore", dv.name), text: "restore" })),
    ));
    body.replaceChildren(el("div", { class: "drawer-info" }),
      el("table", { "data-testid": "device-table" },
        el("thead", {}, el("tr", {}, ...["device", "class", "model", "pin", "state", "fault injection"].map((h) => el("th", { text: h })))),
        el("tbody", {}, ...rows)));
  }
  for (const dv of devices) {
    const cell = tid(`device-state-${dv.name}`, body);
    const state = faults[dv.name] || "ok";
    cell.className = `dev-${state}`;
    cell.textContent = state;
  }
  const util = Object.entries(r.utilities || {}).map(([k, v]) => `${k} ${fmt(v, 3)}`).join(", ") || "-";
  const services = (s.services || []).map(([n, ms]) => `${n} ${fmt(ms, 1)} ms`).join(", ") || "-";
  $(".drawer-info", body).replaceChildren(
    el("p", {}, `pose (${fmt(s.x)}, ${fmt(s.y)}) m, heading ${fmt(s.theta)} rad, slip ${fmt(s.slip)}, `,
      `scan #${r.scan}, dropped ${s.dropped ?? 0}, clock x${s.speed ?? "-"}`),
    el("p", {}, `utilities: ${util}`), el("p", {}, `response times: ${services}`),
  );
  // the controls keep what the operator typed or chose: rebuilt only when what they offer changes
  const key = JSON.stringify([r.id, Boolean(r.removed || r.remove_sent), view.features.flash[r.id] || null]);
  const controls = $(".drawer-controls", d);
  if (controls.dataset.key === key) return;
  controls.dataset.key = key;
  controls.replaceChildren(
    el("div", { class: "actions" }, el("b", { text: "faults" }),
      el("button", { class: "danger", "data-testid": "fault-kill", onclick: () => fault(r.id, "kill"), text: "kill" }),
      el("button", { class: "danger", "data-testid": "fault-drain", onclick: () => fault(r.id, "drain"), text: "drain battery" }),
      el("label", {}, "to ", el("input", { "data-testid": "drain-mah", type: "number", min: 0, step: 50, value: 0, size: 5, class: "narrow" }), " mAh")),
    el("div", { class: "actions" }, el("b", { text: "service" }),
      r.removed || r.remove_sent
        ? el("button", { "data-testid": "robot-add", onclick: () => membership(r.id, true), text: "add back" })
        : el("button", { class: "danger", "data-testid": "robot-remove", onclick: () => membership(r.id, false), text: "remove" }),
      el("label", {}, el("input", { type: "checkbox", "data-testid": "robot-reassign", checked: true }), " reassign its sub-tasks")),
    ...[firmwareSection(r)].filter(Boolean),
  );
}

function firmwareSection(r) {
  const target = view.features.flash[r.id];
  if (!target) return null;  // no board of its own here (virtual, or the server was not started with --flash)
  return el("div", { class: "actions", "data-testid": "firmware" }, el("b", { text: "firmware" }),
    `${target.board} on ${target.port}: `,
    el("label", {}, el("input", { type: "file", accept: ".hex", "data-testid": "firmware-file" }), " (empty: build its own)"),
    el("button", { class: "danger", "data-testid": "firmware-upload", onclick: () => uploadFirmware(r.id), text: "upload" }),
    el("pre", { "data-testid": "firmware-log", hidden: true }));
}

// the running missions' targets, or the latest mission's when none runs
function mapMissions() {
  const all = Object.values(view.missions);
  const running = all.filter((m) => m.status === "running");
  if (running.length) return running;
  const last = all.filter((m) => m.started_at !== null).sort((a, b) => b.started_at - a.started_at)[0];
  return last ? [last] : [];
}

function bounds() {
  const pts = [];
  let arena = null;
  for (const m of mapMissions()) {
    if (m.scenario && Array.isArray(m.scenario.arena_m)) arena = m.scenario.arena_m;
    for (const st of m.subtasks || []) if (st.location) pts.push(st.location);
  }
  for (const r of Object.values(view.robots)) {
    if (r.status && r.status.x !== null) pts.push([r.status.x, r.status.y]);
    for (const p of r.trail || []) pts.push(p);
  }
  if (arena) pts.push([0, 0], arena);
  if (!pts.length) return [0, 0, 6, 6];
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  for (const [x, y] of pts) { x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); }
  const pad = 0.5;
  return [x0 - pad, y0 - pad, Math.max(x1 - x0 + 2 * pad, 2), Math.max(y1 - y0 + 2 * pad, 2)];
}

function renderMap() {
  const svg = tid("map");
  const [bx, by, bw, bh] = bounds();
  svg.setAttribute("viewBox", `${bx} ${-(by + bh)} ${bw} ${bh}`);  // y up: draw at (x, -y)
  const g = [];
  for (let x = Math.ceil(bx); x <= bx + bw; x++) g.push(el("svg:line", { class: "gridline", x1: x, x2: x, y1: -by, y2: -(by + bh) }));
  for (let y = Math.ceil(by); y <= by + bh; y++) g.push(el("svg:line", { class: "gridline", x1: bx, x2: bx + bw, y1: -y, y2: -y }));
  for (const m of mapMissions()) {
    const sc = m.scenario || {};
    if (Array.isArray(sc.arena_m)) g.push(el("svg:rect", { class: "arena", x: 0, y: -sc.arena_m[1], width: sc.arena_m[0], height: sc.arena_m[1] }));
    const spots = new Map();
    for (const st of m.subtasks || []) {
      if (!st.location) continue;
      const k = st.location.join(",");
      spots.set(k, [...(spots.get(k) || []), st.id]);
    }
    for (const [k, ids] of spots) {
      const [x, y] = k.split(",").map(Number);
      g.push(el("svg:g", { class: "target", "data-testid": `map-target-${m.id}-${ids[0]}` },
        el("svg:rect", { x: x - 0.12, y: -y - 0.12, width: 0.24, height: 0.24 }),
        el("svg:text", { x: x + 0.18, y: -y + 0.3, text: ids.join(", ") })));
    }
    if (Array.isArray(sc.goal)) g.push(el("svg:g", { class: "goal" }, el("svg:circle", { cx: sc.goal[0], cy: -sc.goal[1], r: 0.2 }),
      el("svg:text", { x: sc.goal[0] + 0.25, y: -sc.goal[1], text: "goal" })));
    for (const d of m.detections || []) {
      g.push(el("svg:g", { class: "detection" }, el("svg:path", { d: `M${d.x - 0.1} ${-d.y - 0.1}L${d.x + 0.1} ${-d.y + 0.1}M${d.x - 0.1} ${-d.y + 0.1}L${d.x + 0.1} ${-d.y - 0.1}` })));
    }
  }
  for (const r of Object.values(view.robots)) {
    const c = colour(r.id);
    if ((r.trail || []).length > 1) g.push(el("svg:polyline", { class: "trail", stroke: c, points: r.trail.map(([x, y]) => `${x},${-y}`).join(" ") }));
  }
  for (const r of Object.values(view.robots)) {
    const s = r.status;
    if (!s || s.x === null) continue;
    const th = s.theta || 0;
    g.push(el("svg:g", {
      class: `robot ${r.silent ? "silent" : ""} ${view.selected === r.id ? "selected" : ""}`,
      "data-testid": `map-robot-${r.id}`, onclick: () => select(r.id),
    },
      el("svg:circle", { cx: s.x, cy: -s.y, r: 0.15, fill: colour(r.id) }),
      el("svg:line", { x1: s.x, y1: -s.y, x2: s.x + 0.3 * Math.cos(th), y2: -(s.y + 0.3 * Math.sin(th)) }),
      el("svg:text", { x: s.x + 0.2, y: -s.y - 0.2, text: r.id })));
  }
  svg.replaceChildren(...g);
}

function missionNow(m) {
  if (m.ended_at !== null && m.ended_at !== undefined) return m.ended_at;
  if (m.status !== "running") {  // stopped: the last thing seen of it
    const ts = Object.values(m.lanes || {}).flat().map((s) => s.ts);
    return Math.max(m.started_at ?? 0, ...ts);
  }
  return Math.max(clockNow(m.speed || 1) ?? 0, m.started_at ?? 0);
}

function renderTimeline(m) {
  const lanes = (m.subtasks || []).map((s) => s.id);
  for (const sid of Object.keys(m.lanes || {})) if (!lanes.includes(sid)) lanes.push(sid);
  const W = 900, left = 80, laneH = 22, top = 4, H = top + lanes.length * laneH + 18;
  let t0 = m.started_at, t1 = missionNow(m);
  const all = lanes.flatMap((sid) => (m.lanes[sid] || []).map((s) => s.ts));
  if (t0 === null || t0 === undefined) t0 = all.length ? Math.min(...all) : 0;
  t1 = Math.max(t1, ...all, t0 + 1);
  const x = (t) => left + ((t - t0) / (t1 - t0)) * (W - left - 10);
  const g = [];
  const step = niceStep((t1 - t0) / 8);
  const axis = el("svg:g", { class: "axis" });
  for (let t = 0; t0 + t <= t1; t += step) {
    axis.append(el("svg:line", { x1: x(t0 + t), x2: x(t0 + t), y1: top, y2: H - 16 }),
      el("svg:text", { x: x(t0 + t) - 6, y: H - 4, text: `${Math.round(t)} s` }));
  }
  g.push(axis);
  lanes.forEach((sid, i) => {
    const y = top + i * laneH;
    const lane = el("svg:g", { "data-testid": `lane-${m.id}-${sid}` }, el("svg:text", { x: 4, y: y + 15, text: sid }));
    const segs = m.lanes[sid] || [];
    segs.forEach((s, j) => {
      const end = j + 1 < segs.length ? segs[j + 1].ts : t1;
      const holders = s.holders.join("+") || "-";
      if (s.holders.length && s.state !== "released") {
        lane.append(el("svg:rect", {
          class: `seg ${s.state}`, x: x(s.ts), y: y + 2, width: Math.max(1, x(end) - x(s.ts)), height: laneH - 4,
          fill: colour(s.holders[0]), "data-testid": `seg-${m.id}-${sid}-${j}`,
        }, el("svg:title", { text: `${sid}: ${holders} (epoch ${s.epoch}, ${s.state}) from ${fmt(s.ts - t0, 1)} s` })));
        if (x(end) - x(s.ts) > 24) lane.append(el("svg:text", { x: x(s.ts) + 3, y: y + 15, text: holders }));
      }
      if (s.handover) {
        const hx = x(s.ts);
        lane.append(el("svg:g", { class: "handover-mark", "data-testid": `handover-${m.id}-${sid}-${s.epoch}` },
          el("svg:line", { class: "handover-line", x1: hx, x2: hx, y1: y, y2: y + laneH }),
          el("svg:path", { class: "handover", d: `M${hx - 5} ${y}L${hx + 5} ${y}L${hx} ${y + 7}Z` }),
          el("svg:title", { text: `hand-over at ${fmt(s.ts - t0, 1)} s: ${(s.from || []).join("+")} -> ${holders}${s.reason ? ` (${s.reason}, by ${s.caller})` : ""}` })));
      }
    });
    g.push(lane);
  });
  return el("svg:svg", { class: "timeline", viewBox: `0 0 ${W} ${H}`, "data-testid": `timeline-${m.id}` }, ...g);
}

function niceStep(raw) {
  const p = Math.pow(10, Math.floor(Math.log10(Math.max(raw, 1e-3))));
  for (const f of [1, 2, 5, 10]) if (raw <= f * p) return f * p;
  return 10 * p;
}

function renderMissions() {
  const list = tid("mission-list");
  const ms = Object.values(view.missions).sort((a, b) =>
    (a.status === "running" ? 0 : 1) - (b.status === "running" ? 0 : 1) || (b.started_at ?? 0) - (a.started_at ?? 0));
  list.replaceChildren(...ms.map((m) => {
    const subs = m.subtasks || [];
    const done = subs.filter((s) => (m.claims[s.id] || {}).state === "done").length;
    const handovers = Object.values(m.lanes || {}).flat().filter((s) => s.handover).length;
    const elapsed = m.started_at === null || m.started_at === undefined ? null : missionNow(m) - m.started_at;
    return el("div", { class: "mission", "data-testid": `mission-${m.id}` },
      el("div", { class: "mission-head" },
        el("h3", { text: `${m.id}${m.task && m.task !== m.id ? ` (${m.task})` : ""}` }),
        el("span", { class: `status-${m.status}`, "data-testid": `mission-status-${m.id}`, text: m.status }),
        el("span", { text: `${m.mode || "-"}, ${done}/${subs.length} sub-tasks done, ${handovers} hand-over${handovers === 1 ? "" : "s"}` }),
        el("span", { text: elapsed === null ? "" : `t = ${fmt(elapsed, 1)} s` }),
        m.record ? el("span", { class: "badge live", text: "record" }) : null,
        m.robots && m.robots.length ? el("span", { text: `team ${m.robots.join(",")}` }) : null,
        m.status === "running" ? el("button", { class: "danger", "data-testid": `mission-stop-${m.id}`, onclick: () => stopMission(m.id), text: "stop" }) : null),
      renderTimeline(m));
  }));
}

function renderRounds() {
  const body = $("tbody", tid("rounds"));
  const rows = view.rounds.slice(-60).reverse();
  body.replaceChildren(...rows.map((r) => {
    const m = view.missions[r.mission];
    const t = m && m.started_at !== null && m.started_at !== undefined ? r.ts - m.started_at : r.ts;
    const bids = r.bids.map((b) => el("span", { class: b.available ? (b.robot === r.winner ? "winner" : "") : "bid-no", text: `${b.robot} ${b.available ? fmt(b.utility, 3) : "no"} ` }));
    return el("tr", { "data-testid": `round-${r.n}`, "data-reason": r.reason, "data-winner": r.winner },
      el("td", { text: `${fmt(t, 1)} s` }), el("td", { text: `${r.mission}/${r.subtask}` }), el("td", { text: r.reason }),
      el("td", { text: r.caller }), el("td", {}, ...bids, r.timeouts.length ? `(no answer: ${r.timeouts.join(",")})` : ""),
      el("td", { class: "winner", text: r.winner || "none" }), el("td", { text: `${fmt(r.latency_ms, 1)} ms` }));
  }));
}

const RANK = { info: 0, warn: 1, error: 2 };
function renderEvents() {
  const ol = tid("event-log");
  const min = RANK[view.filter];
  const rows = view.events.filter((e) => RANK[e.severity] >= min).slice(-200).reverse();
  ol.replaceChildren(...rows.map((e) => el("li", { class: `sev-${e.severity}`, "data-testid": "event-row", "data-severity": e.severity },
    `${new Date(e.wall * 1000).toLocaleTimeString()} ${e.severity.padEnd(5)} ${e.text}`)));
}

// ---------------------------------------------------------------- compare results
const MODES = ["centralized", "decentralized"];
function renderCompare() {
  const box = tid("compare-plots");
  const res = view.compareSel;
  if (!res) return;
  const groups = (res.groups || []).filter((g) => g.status === "ok" || g.status === undefined);
  const teams = [...new Set(groups.map((g) => g.team))];
  const faults = [...new Set(groups.map((g) => g.fault))];
  const rescue = res.scenario !== "mapping";
  const metrics = rescue
    ? [["time", "completion time (s), mean ± sd", (g) => g.completion_time_mean_s, (g) => g.completion_time_sd_s],
       ["utility", "team utility (time-weighted mean)", (g) => g.team_utility_mean, null],
       ["success", "success (%)", (g) => 100 * (g.success_rate ?? 0), null]]
    : [["time", "time to 90 % coverage (s)", (g) => g.time_to_90_mean_s, (g) => g.time_to_90_sd_s],
       ["error", "wall-point error (cm)", (g) => g.wall_error_mean_m == null ? null : 100 * g.wall_error_mean_m, null],
       ["coverage", "coverage (%)", (g) => g.coverage_mean == null ? null : 100 * g.coverage_mean, null]];
  const keyOf = (g) => `${g.team}|${g.fault}|${g.mass_g ?? ""}`;
  const cols = [...new Set(groups.map(keyOf))];
  const figs = metrics.map(([id, label, value, err]) => {
    const W = 420, H = 220, left = 40, bottom = 34, top = 8;
    const vals = groups.map((g) => (value(g) ?? 0) + ((err && err(g)) || 0));
    const ymax = Math.max(1e-9, ...vals) * 1.15;
    const y = (v) => top + (H - top - bottom) * (1 - v / ymax);
    const bw = (W - left - 8) / Math.max(1, cols.length);
    const g = [el("svg:g", { class: "axis" }, ...[0, 0.25, 0.5, 0.75, 1].flatMap((f) => [
      el("svg:line", { x1: left, x2: W, y1: y(f * ymax), y2: y(f * ymax) }),
      el("svg:text", { x: 2, y: y(f * ymax) + 3, text: fmt(f * ymax, ymax > 20 ? 0 : 1) })]))];
    cols.forEach((c, i) => {
      const [team, fault, mass] = c.split("|");
      const x0 = left + i * bw;
      g.push(el("svg:text", { x: x0 + 4, y: H - 20, text: team }),
        el("svg:text", { x: x0 + 4, y: H - 6, text: `${fault === "none" ? "no fault" : fault}${mass ? ` ${mass} g` : ""}` }));
      MODES.forEach((mode, j) => {
        const grp = groups.find((q) => keyOf(q) === c && q.mode === mode);
        if (!grp) return;
        const v = value(grp);
        const bx = x0 + 6 + j * (bw - 12) / 2, w = (bw - 12) / 2 - 3;
        if (v === null || v === undefined) {
          g.push(el("svg:text", { x: bx, y: y(0) - 4, text: "none" }));
          return;
        }
        g.push(el("svg:rect", { class: `bar ${mode}`, x: bx, y: y(v), width: w, height: Math.max(0, y(0) - y(v)),
          "data-testid": `compare-bar-${id}-${grp.team}-${mode}`, "data-value": v },
          el("svg:title", { text: `${grp.team} ${mode} (${grp.fault}): ${fmt(v, 2)}${err && err(grp) ? ` ± ${fmt(err(grp), 2)}` : ""}; ${grp.successes}/${grp.trials} successful` })));
        const e = err && err(grp);
        if (e) g.push(el("svg:line", { class: "err", x1: bx + w / 2, x2: bx + w / 2, y1: y(v + e), y2: y(Math.max(0, v - e)) }));
        g.push(el("svg:text", { x: bx, y: y(v + (e || 0)) - 3, text: fmt(v, v > 20 ? 0 : 2) }));
      });
    });
    return el("figure", {}, el("svg:svg", { viewBox: `0 0 ${W} ${H}`, "data-testid": `compare-plot-${id}` }, ...g),
      el("figcaption", { text: label }));
  });
  box.replaceChildren(
    el("p", { class: "compare-legend", "data-testid": "compare-title" },
      `${res.name}: ${res.scenario}, ${groups.length} groups, faults ${faults.join(", ")} `,
      ...MODES.map((m) => el("span", {}, el("i", { class: `swatch-${m}` }), m))),
    ...figs);
}

async function loadCompare() {
  try {
    const { results } = await (await fetch("/api/compare")).json();
    view.compare = results;
    tid("compare-select").append(...results.map((r, i) => el("option", { value: String(i), text: r.name })));
    if (results.length) { view.compareSel = results[0]; tid("compare-select").value = "0"; dirty.add("compare"); schedule(); }
  } catch { /* the panel still opens a file */ }
}

async function openCompareFile(ev) {
  const file = ev.target.files[0];
  if (!file) return;
  try {
    const doc = JSON.parse(await file.text());
    if (!Array.isArray(doc.groups)) throw new Error("no 'groups' in it");
    view.compareSel = { name: file.name, scenario: (doc.grid || {}).scenario || "rescue", groups: doc.groups };
    dirty.add("compare"); schedule();
  } catch (e) { say(`${file.name} is not a compare.json: ${e.message}`, true); }
}

async function loadFeatures() {
  try { view.features = await (await fetch("/api/features")).json(); dirty.add("drawer"); schedule(); } catch { /* defaults */ }
}

const RENDER = { compare: renderCompare, header: renderHeader, robots: renderRobots, map: renderMap, missions: renderMissions,
  rounds: renderRounds, events: renderEvents, drawer: renderDrawer };

// ---------------------------------------------------------------- commands
function confirmAction(text) {
  const dlg = tid("confirm-dialog");
  tid("confirm-text").textContent = text;
  return new Promise((resolve) => {
    dlg.addEventListener("close", () => resolve(dlg.returnValue === "ok"), { once: true });
    dlg.showModal();
  });
}

async function post(url, body) {
  const resp = await fetch(url, { method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(body ?? {}) });
  const data = await resp.json().catch(() => ({ error: `HTTP ${resp.status}` }));
  if (!resp.ok) throw new Error(data.error || `HTTP ${resp.status}`);
  return data;
}

function say(text, error = false) {
  const m = tid("mission-message");
  m.textContent = text; m.className = `message${error ? " error" : ""}`;
}

async function fault(rid, action, device) {
  const body = { action };
  let question;
  if (action === "kill") question = `Kill ${rid}? It stops at once and says nothing; the others take over its work.`;
  else if (action === "drain") {
    body.mah = Number(tid("drain-mah").value || 0);
    question = `Drain the battery of ${rid} to ${body.mah} mAh?`;
  } else {
    body.device = device;
    question = `${{ cover: "Cover", fail: "Disable", restore: "Restore" }[action]} device ${device} of ${rid}?`;
  }
  if (!(await confirmAction(question))) return;
  try { await post(`/api/robots/${rid}/fault`, body); say(`${action} ${rid}${device ? `/${device}` : ""} sent`); }
  catch (e) { say(e.message, true); }
}

async function membership(rid, add) {
  const reassign = tid("robot-reassign").checked;
  const question = add ? `Add ${rid} back into service?`
    : `Remove ${rid} from service${reassign ? " and reassign its sub-tasks" : " (it finishes what it holds)"}?`;
  if (!(await confirmAction(question))) return;
  try {
    await post(`/api/robots/${rid}/${add ? "add" : "remove"}`, add ? {} : { reassign });
    say(`${add ? "add" : "remove"} ${rid} sent`);
  } catch (e) { say(e.message, true); }
}

async function uploadFirmware(rid) {
  const file = tid("firmware-file").files[0];
  const out = tid("firmware-log");
  try {
    // two steps: the server says what it would flash and returns a one-use code; only the confirmed code flashes
    const prep = await post(`/api/robots/${rid}/firmware/prepare`, file ? { hex: await file.text() } : {});
    if (!(await confirmAction(prep.question))) return;
    out.hidden = false; out.textContent = "flashing…";
    const r = await post(`/api/robots/${rid}/firmware`, { confirm: prep.confirm });
    out.textContent = r.log; say(`${rid} flashed`);
  } catch (e) { out.hidden = false; out.textContent = e.message; say(e.message, true); }
}

async function stopMission(mid) {
  if (!(await confirmAction(`Stop mission ${mid} on every robot?`))) return;
  try { await post(`/api/missions/${mid}/stop`); say(`mission ${mid} stopped`); } catch (e) { say(e.message, true); }
}

async function startMission(ev) {
  ev.preventDefault();
  const file = tid("mission-file").files[0];
  const shipped = tid("mission-select").value;
  const robots = tid("mission-robots").value.split(/[\s,]+/).filter(Boolean);
  const body = { mode: tid("mission-mode").value };
  if (robots.length) body.robots = robots;
  if (file) { body.toml = await file.text(); body.name = file.name; }
  else if (shipped) body.file = shipped;
  else { say("choose a mission file first", true); return; }
  try {
    const r = await post("/api/missions", body);
    say(`mission ${r.mission} started (${r.mode}, clock x${r.speed})`);
  } catch (e) { say(e.message, true); }
}

async function loadFiles() {
  try {
    const { files } = await (await fetch("/api/mission-files")).json();
    tid("mission-select").append(...files.map((f) => el("option", { value: f, text: f })));
  } catch { /* the form still takes an uploaded file */ }
}

function setDark(on) {
  document.body.classList.toggle("dark", on);
  localStorage.setItem("ubswarm-dark", on ? "1" : "0");
}

function init() {
  const saved = localStorage.getItem("ubswarm-dark");
  setDark(saved === null ? window.matchMedia("(prefers-color-scheme: dark)").matches : saved === "1");
  tid("dark-toggle").addEventListener("click", () => setDark(!document.body.classList.contains("dark")));
  tid("drawer-close").addEventListener("click", () => select(view.selected));
  tid("mission-form").addEventListener("submit", startMission);
  tid("event-filter").addEventListener("change", (e) => { view.filter = e.target.value; dirty.add("events"); schedule(); });
  tid("stop-all").addEventListener("click", async () => {
    if (!(await confirmAction("Stop every running mission?"))) return;
    try { const r = await post("/api/stop-all"); say(`stopped: ${r.stopped.join(", ") || "nothing was running"}`); }
    catch (e) { say(e.message, true); }
  });
  setInterval(() => { dirty.add("robots"); schedule(); }, 1000);  // "last seen" ages
  tid("compare-select").addEventListener("change", (e) => {
    view.compareSel = view.compare[Number(e.target.value)] || null; dirty.add("compare"); schedule();
  });
  tid("compare-file").addEventListener("change", openCompareFile);
  loadFiles();
  loadFeatures();
  loadCompare();
  connect();
}

init();
