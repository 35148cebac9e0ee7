// The live map: an SVG whose world group maps map metres to pixels with y flipped (REP 103: y up).
// Pan (drag), zoom (wheel, +/-), pinch (two pointers) and fit-to-view; robots with heading arrow,
// 95 % covariance ellipse, trail and mode colour; the editor hooks into item drags and clicks.
import { covEllipse, fitView, mapBounds, pantryCorners, parseWalls, screenToWorld, zoomAt } from './geometry.js';
import { LEVEL_COLOURS } from './words.js';

const NS = 'http://www.w3.org/2000/svg';
const DEG = 180 / Math.PI;
const ROBOT_RADIUS = 0.25; // m, drawn size of a robot's body

function el(tag, attrs = {}, parent = null) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) if (v != null) e.setAttribute(k, String(v));
  if (parent) parent.appendChild(e);
  return e;
}

// Text must be counter-flipped inside the y-up world group or it reads upside down.
function label(parent, x, y, text, cls) {
  const t = el('text', { class: cls, transform: `translate(${x} ${y}) scale(1 -1)`, 'text-anchor': 'middle', 'dominant-baseline': 'central' }, parent);
  t.textContent = text;
  return t;
}

export class MapView {
  constructor(svg, hooks = {}) {
    this.svg = svg;
    this.hooks = hooks; // {onItemDown(kind, id, world, event) -> bool, onItemDrag, onItemUp, onMapClick(world), onSelect(kind,id)}
    this.view = { scale: 40, tx: 0, ty: 0 };
    this.map = null;
    this.robots = new Map(); // id -> {g, trail: [[x,y]], pose, level}
    this.pointers = new Map();
    this.gesture = null;
    this.userMovedView = false;
    this.world = el('g', { class: 'world' }, svg);
    this.layers = {};
    for (const name of ['walls', 'pantry', 'tags', 'tables', 'problems', 'preview', 'trails', 'robots']) {
      this.layers[name] = el('g', { class: `layer-${name}` }, this.world);
    }
    this.applyView();
    svg.addEventListener('wheel', (e) => this.onWheel(e), { passive: false });
    svg.addEventListener('pointerdown', (e) => this.onPointerDown(e));
    svg.addEventListener('pointermove', (e) => this.onPointerMove(e));
    svg.addEventListener('pointerup', (e) => this.onPointerUp(e));
    svg.addEventListener('pointercancel', (e) => this.onPointerUp(e));
    new ResizeObserver(() => { if (!this.userMovedView && !this.gesture) this.fit(); }).observe(svg);
  }

  size() {
    const r = this.svg.getBoundingClientRect();
    return [r.width || 800, r.height || 600];
  }

  applyView() {
    const { scale, tx, ty } = this.view;
    this.world.setAttribute('transform', `matrix(${scale} 0 0 ${-scale} ${tx} ${ty})`);
    // Labels keep a readable minimum size on screen (≈18 px) however far one zooms out.
    this.svg.style.setProperty('--label-size', `${Math.max(0.42, 18 / scale)}px`);
    this.svg.style.setProperty('--small-label-size', `${Math.max(0.22, 13 / scale)}px`);
    this.svg.style.setProperty('--tag-hit', `${Math.min(0.12, Math.max(0.025, 9 / scale))}px`);
    this.svg.style.setProperty('--robot-scale', `${Math.max(1, 12 / (scale * ROBOT_RADIUS))}`);
    this.svg.dataset.scale = scale.toFixed(3);
    for (const r of this.robots.values()) this.placeRobot(r);
  }

  fit() {
    if (!this.map) return;
    const [w, h] = this.size();
    const box = this.svg.getBoundingClientRect();
    const overlay = this.svg.parentElement?.querySelector('.map-tools');
    const top = overlay ? overlay.getBoundingClientRect().bottom - box.top + 8 : 30;
    // The legend sits over the map's bottom edge; on a narrow screen it wraps to several lines,
    // so the map is fitted above it, not under it.
    const legend = this.svg.parentElement?.querySelector('.legend');
    const shown = legend && !legend.hidden && legend.getClientRects().length > 0;   // CSS may hide it too
    const bottom = shown ? box.bottom - legend.getBoundingClientRect().top + 8 : 30;
    this.view = fitView(mapBounds(this.map), w, h, 30, Math.max(30, top), Math.max(30, bottom));
    this.userMovedView = false;
    this.applyView();
  }

  zoom(factor, sx, sy) {
    const [w, h] = this.size();
    this.view = zoomAt(this.view, factor, sx ?? w / 2, sy ?? h / 2);
    this.userMovedView = true;
    this.applyView();
  }

  eventToWorld(e) {
    const r = this.svg.getBoundingClientRect();
    return screenToWorld(this.view, e.clientX - r.left, e.clientY - r.top);
  }

  // ---- static map layers ------------------------------------------------------------------
  setMap(map, { selected = null, problems = [], editing = false } = {}) {
    const first = !this.map;
    this.map = map;
    // Items are redrawn: keyboard focus on one of them moves to its new element afterwards.
    const focused = this.svg.contains(document.activeElement) ? document.activeElement.closest?.('.item') : null;
    const refocus = focused && { kind: focused.dataset.kind, id: focused.dataset.kind === 'tag' ? focused.dataset.uid : focused.dataset.number };
    for (const name of ['walls', 'pantry', 'tags', 'tables', 'problems']) this.layers[name].replaceChildren();
    for (const line of parseWalls(map.walls)) {
      el('polyline', { class: 'wall', points: line.map((p) => p.join(',')).join(' ') }, this.layers.walls);
    }
    if (map.pantry) {
      const c = pantryCorners(map.pantry);
      const g = el('g', { class: 'pantry item', 'data-kind': 'pantry' }, this.layers.pantry);
      el('polygon', { points: c.map((p) => p.join(',')).join(' ') }, g);
      label(g, map.pantry.x, map.pantry.y, 'Pantry', 'pantry-label');
    }
    for (const tag of map.tags || []) {
      // Keyboard: tags take focus while editing (105 of them in the tab order would bury the rest).
      const g = el('g', { class: 'tag item', 'data-kind': 'tag', 'data-uid': tag.uid, transform: `translate(${tag.x} ${tag.y})`,
                          tabindex: editing ? 0 : null, role: editing ? 'button' : null, 'aria-label': `Tag ${tag.uid}` }, this.layers.tags);
      if (selected?.kind === 'tag' && selected.id === tag.uid) g.classList.add('selected');
      el('circle', { class: 'hit', r: 0.05 }, g); // a finger-sized target around a 2.8 cm tag (CSS grows it)
      el('rect', { x: -0.014, y: -0.014, width: 0.028, height: 0.028 }, g); // 2.8 cm tags
      el('title', {}, g).textContent = `RFID tag ${tag.uid} at (${tag.x.toFixed(2)}, ${tag.y.toFixed(2)}) m`;
    }
    const diameter = map.sign_diameter || 0.3;
    // The selected table is drawn last, so one dragged over another stays visible on top.
    const isSel = (t) => selected?.kind === 'table' && selected.id === t.number;
    const tables = [...(map.tables || [])].sort((a, b) => isSel(a) - isSel(b));
    for (const t of tables) {
      const g = el('g', { class: 'table item', 'data-kind': 'table', 'data-number': t.number, transform: `translate(${t.x} ${t.y})`,
                          tabindex: 0, role: 'button', 'aria-label': `Table ${t.number}` }, this.layers.tables);
      if (selected?.kind === 'table' && selected.id === t.number) g.classList.add('selected');
      el('circle', { class: 'table-top', r: t.radius || 0.4 }, g);
      // The double-sided sign faces along sign_yaw and its opposite: a wedge on the rim for each
      // face, so the direction shows without covering the table number.
      const yaw = t.sign_yaw || 0;
      const rr = t.radius || 0.4;
      const sd = Math.min((t.sign_diameter || diameter) / 2, rr * 0.6);
      const sign = el('g', { class: 'sign', transform: `rotate(${yaw * DEG})` }, g);
      const wedge = (s) => `M ${s * (rr - 0.02)} ${-sd * 0.6} L ${s * (rr + 0.14)} 0 L ${s * (rr - 0.02)} ${sd * 0.6} Z`;
      el('path', { class: 'sign-face', d: `${wedge(1)} ${wedge(-1)}`, fill: t.sign_colour || null }, sign);
      if (editing && selected?.kind === 'table' && selected.id === t.number) {
        const hr = rr + 0.35;
        el('line', { class: 'turn-arm', x1: 0, y1: 0, x2: hr, y2: 0 }, sign);
        el('circle', { class: 'turn-handle item', 'data-kind': 'turn', 'data-number': t.number, cx: hr, cy: 0, r: 0.12 }, sign);
      }
      label(g, 0, 0, String(t.number), 'table-label');
      el('title', {}, g).textContent = `Table ${t.number}: (${t.x.toFixed(2)}, ${t.y.toFixed(2)}) m, sign facing ${Math.round(yaw * DEG)}°`;
    }
    this.showProblems(problems);
    if (refocus) {
      const sel = refocus.kind === 'tag' ? `.tag[data-uid="${CSS.escape(refocus.id)}"]` : `.table[data-number="${CSS.escape(refocus.id)}"]`;
      this.layers[refocus.kind === 'tag' ? 'tags' : 'tables'].querySelector(sel)?.focus({ preventScroll: true });
    }
    // Never under a person's finger or during an edit: the table would run away from the cursor.
    if (first || (!this.userMovedView && !editing && !this.gesture)) this.fit();
  }

  showProblems(problems) {
    this.layers.problems.replaceChildren();
    if (!this.map) return;
    for (const p of problems || []) {
      if (p.table != null) {
        const t = (this.map.tables || []).find((x) => x.number === p.table);
        if (t) el('circle', { class: 'problem-ring', cx: t.x, cy: t.y, r: (t.radius || 0.4) + 0.12 }, this.layers.problems);
      }
      if (p.tag != null) {
        const g = (this.map.tags || []).find((x) => x.uid === p.tag);
        if (g) el('circle', { class: 'problem-ring', cx: g.x, cy: g.y, r: 0.12 }, this.layers.problems);
      }
    }
  }

  // Rings in another colour for items a history diff mentions.
  highlight(numbers = [], uids = []) {
    this.layers.preview.replaceChildren();
    if (!this.map) return;
    for (const t of this.map.tables || []) {
      if (numbers.includes(t.number)) el('circle', { class: 'change-ring', cx: t.x, cy: t.y, r: (t.radius || 0.4) + 0.15 }, this.layers.preview);
    }
    for (const g of this.map.tags || []) {
      if (uids.includes(g.uid)) el('circle', { class: 'change-ring', cx: g.x, cy: g.y, r: 0.06 }, this.layers.preview);
    }
  }

  // `clashing`: indexes of points that land on a tag already on the map (drawn red and larger).
  showPreviewPoints(points, clashing = new Set()) {
    this.layers.preview.replaceChildren();
    (points || []).forEach(([x, y], i) => {
      const clash = clashing.has(i);
      el('circle', { class: clash ? 'preview-tag clash' : 'preview-tag', cx: x, cy: y, r: clash ? 0.07 : 0.05 }, this.layers.preview);
    });
  }

  // ---- robots -------------------------------------------------------------------------------
  ensureRobot(id) {
    let r = this.robots.get(id);
    if (r) return r;
    const trail = el('polyline', { class: 'trail', 'data-robot': id }, this.layers.trails);
    const g = el('g', { class: 'robot', 'data-robot': id }, this.layers.robots);
    const ellipse = el('ellipse', { class: 'cov' }, g);
    const body = el('g', { class: 'robot-body' }, g);
    el('circle', { class: 'robot-disc', r: ROBOT_RADIUS }, body);
    el('path', { class: 'robot-arrow', d: `M ${ROBOT_RADIUS * 1.9} 0 L ${ROBOT_RADIUS * 0.2} ${ROBOT_RADIUS * 0.75} L ${ROBOT_RADIUS * 0.55} 0 L ${ROBOT_RADIUS * 0.2} ${-ROBOT_RADIUS * 0.75} Z` }, body);
    const text = label(g, 0, 0, id, 'robot-label');
    el('title', {}, g).textContent = `Robot ${id}`;
    r = { id, g, trailEl: trail, ellipse, body, text, trail: [], pose: null, level: 'unknown' };
    this.robots.set(id, r);
    return r;
  }

  updateRobot(id, pose, level, { trailSeconds = 60, maxTrail = 600 } = {}) {
    const r = this.ensureRobot(id);
    r.pose = pose;
    r.level = level;
    const now = performance.now() / 1000;
    if (pose && Number.isFinite(pose.x) && Number.isFinite(pose.y)) {
      const last = r.trail[r.trail.length - 1];
      if (!last || Math.hypot(last[0] - pose.x, last[1] - pose.y) > 0.02) r.trail.push([pose.x, pose.y, now]);
      while (r.trail.length > maxTrail || (r.trail.length && now - r.trail[0][2] > trailSeconds)) r.trail.shift();
    }
    this.placeRobot(r);
  }

  removeMissingRobots(ids) {
    for (const [id, r] of this.robots) {
      if (!ids.has(id)) { r.g.remove(); r.trailEl.remove(); this.robots.delete(id); }
    }
  }

  placeRobot(r) {
    const p = r.pose;
    const colour = LEVEL_COLOURS[r.level] || LEVEL_COLOURS.unknown;
    r.g.style.setProperty('--robot-colour', colour);
    r.trailEl.style.setProperty('--robot-colour', colour);
    r.g.dataset.level = r.level;
    if (!p || !Number.isFinite(p.x) || !Number.isFinite(p.y)) { r.g.setAttribute('visibility', 'hidden'); return; }
    r.g.setAttribute('visibility', 'visible');
    r.g.dataset.x = p.x.toFixed(4);
    r.g.dataset.y = p.y.toFixed(4);
    r.g.dataset.yaw = (p.yaw || 0).toFixed(4);
    const grow = Math.max(1, 12 / (this.view.scale * ROBOT_RADIUS));
    r.body.setAttribute('transform', `translate(${p.x} ${p.y}) rotate(${(p.yaw || 0) * DEG}) scale(${grow})`);
    r.text.setAttribute('transform', `translate(${p.x} ${p.y - ROBOT_RADIUS * grow * 2.2}) scale(1 -1)`);
    const e = covEllipse(p.cov);
    if (e && Number.isFinite(e.rx)) {
      r.ellipse.setAttribute('visibility', 'visible');
      r.ellipse.setAttribute('rx', Math.max(e.rx, 1e-4));
      r.ellipse.setAttribute('ry', Math.max(e.ry, 1e-4));
      r.ellipse.setAttribute('transform', `translate(${p.x} ${p.y}) rotate(${e.angle * DEG})`);
      r.g.dataset.ellipseRx = e.rx.toFixed(4);
    } else {
      r.ellipse.setAttribute('visibility', 'hidden');
    }
    r.trailEl.setAttribute('points', r.trail.map(([x, y]) => `${x},${y}`).join(' '));
  }

  // ---- gestures -----------------------------------------------------------------------------
  onWheel(e) {
    e.preventDefault();
    const r = this.svg.getBoundingClientRect();
    // Trackpads send small deltas, mice ~100 per notch; exp keeps both smooth.
    const factor = Math.exp(-e.deltaY * (e.deltaMode === 1 ? 0.05 : 0.0015));
    this.zoom(factor, e.clientX - r.left, e.clientY - r.top);
  }

  onPointerDown(e) {
    this.svg.setPointerCapture?.(e.pointerId);
    const r = this.svg.getBoundingClientRect();
    this.pointers.set(e.pointerId, [e.clientX - r.left, e.clientY - r.top]);
    if (this.pointers.size === 2) {
      // A second finger turns any drag into a pinch.
      if (this.gesture?.kind === 'item') this.hooks.onItemUp?.(this.gesture.item, this.eventToWorld(e), true);
      const [a, b] = [...this.pointers.values()];
      this.gesture = { kind: 'pinch', dist: Math.hypot(a[0] - b[0], a[1] - b[1]), mid: [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2] };
      return;
    }
    const target = e.target.closest?.('.item');
    const world = this.eventToWorld(e);
    const start = [e.clientX, e.clientY];
    if (target) {
      const item = { kind: target.dataset.kind, id: target.dataset.kind === 'tag' ? target.dataset.uid : Number(target.dataset.number) };
      if (this.hooks.onItemDown?.(item, world, e)) {
        this.gesture = { kind: 'item', item, start, moved: false };
        return;
      }
    }
    this.gesture = { kind: 'pan', start, last: [e.clientX, e.clientY], moved: false, item: target ? { kind: target.dataset.kind, id: target.dataset.kind === 'tag' ? target.dataset.uid : Number(target.dataset.number) } : null };
  }

  onPointerMove(e) {
    if (!this.pointers.has(e.pointerId)) return;
    const r = this.svg.getBoundingClientRect();
    this.pointers.set(e.pointerId, [e.clientX - r.left, e.clientY - r.top]);
    const g = this.gesture;
    if (!g) return;
    if (g.kind === 'pinch' && this.pointers.size >= 2) {
      const [a, b] = [...this.pointers.values()];
      const dist = Math.hypot(a[0] - b[0], a[1] - b[1]);
      const mid = [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2];
      this.view = { ...this.view, tx: this.view.tx + mid[0] - g.mid[0], ty: this.view.ty + mid[1] - g.mid[1] };
      this.view = zoomAt(this.view, dist / Math.max(g.dist, 1), mid[0], mid[1]);
      g.dist = dist; g.mid = mid;
      this.userMovedView = true;
      this.applyView();
      return;
    }
    const moved = Math.hypot(e.clientX - g.start[0], e.clientY - g.start[1]) > 4;
    if (moved) g.moved = true;
    if (g.kind === 'item') {
      if (g.moved) this.hooks.onItemDrag?.(g.item, this.eventToWorld(e), e);
    } else if (g.kind === 'pan' && g.moved) {
      this.view = { ...this.view, tx: this.view.tx + e.clientX - g.last[0], ty: this.view.ty + e.clientY - g.last[1] };
      g.last = [e.clientX, e.clientY];
      this.userMovedView = true;
      this.applyView();
    }
  }

  onPointerUp(e) {
    this.pointers.delete(e.pointerId);
    const g = this.gesture;
    if (!g) return;
    if (g.kind === 'pinch') { if (this.pointers.size === 0) this.gesture = null; return; }
    this.gesture = null;
    if (g.kind === 'item') {
      this.hooks.onItemUp?.(g.item, this.eventToWorld(e), false, g.moved);
    } else if (!g.moved) {
      if (g.item) this.hooks.onSelect?.(g.item);
      else this.hooks.onMapClick?.(this.eventToWorld(e));
    }
  }
}
